"""Robustness of the HFA against the convex SRB-MPC and the NMPC: pushes, model error, friction x rotor lag.

    python studies/robustness.py --out runs/robustness                            # full: three sweeps, 5 seeds per point
    python studies/robustness.py --out runs/robustness --scheduler tcp://HOST:8786  # on an existing Dask cluster
    python studies/robustness.py --out runs/robustness --resume                   # continue an interrupted study
    python studies/robustness.py --out /tmp/r --reduced                           # CI: a few short runs per part

The three parts are the packaged sweep specs (`hopopt/configs/sweeps/`), each
run by the sweep engine (`hopopt.sweep`) into its own folder, with its
`sweep.md`, `results.parquet` and figures (`hopopt sweep report`):

* (a) `push_map`: a trunk push of magnitude x direction, during flight and
  during stance, hopping in place;
* (b) `model_error`: the plant's trunk mass +-20 % x roll/pitch inertia
  +-50 %, the controllers on the nominal model;
* (c) `friction_lag`: floor friction 0.2-0.8 x the plant's rotor lag 10-80 ms.

`report.md` gathers the survival maps and a table of the **survival region's
area** per controller: over each two-axis map (per push phase in part a), the
area of the cells whose survival probability over the seeds is at least 0.5,
in the axes' own units (N^2 in the push plane, the polar cell areas; kg x
kg m^2 for model error; 1 x s for friction x lag), and as a share of the
map's area, with the mean survival probability over the map. Cells are the
grid's Voronoi cells (edges half-way between levels, the outer levels' cells
as wide as their inner half). Every number is measured in these runs.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

from hopopt.fileio import write_json_atomically, write_text_atomically

PARTS = (
    ("push_map", ("push.direction_deg", "push.magnitude_N"), "push.phase"),
    ("model_error", ("plant.robot.mass", "plant.robot.inertia_diag[0:2]"), None),
    ("friction_lag", ("scenario.terrain[0].mu", "plant.rotors.time_constant"), None),
)
SURVIVAL_THRESHOLD = 0.5

# The reduced version (CI): two levels per axis at the ends of each range, one seed, short runs.
REDUCED_SEEDS = "0"
REDUCED_DURATION_S = 1.2
REDUCED_AXES = {
    "push_map": {"push.magnitude_N": [0.0, 300.0], "push.direction_deg": [0.0, 180.0], "push.phase": ["flight", "stance"]},
    "model_error": {"plant.robot.mass": [3.0, 4.5], "plant.robot.inertia_diag[0:2]": [0.0225, 0.0675]},
    "friction_lag": {"scenario.terrain[0].mu": [0.2, 0.8], "plant.rotors.time_constant": [0.01, 0.08]},
}


def _cell_edges(levels: np.ndarray) -> np.ndarray:
    """Edges of the 1-D Voronoi cells of sorted levels (outer cells as wide as their inner half)."""
    if levels.size == 1:
        return np.array([levels[0] - 0.5, levels[0] + 0.5])
    mid = 0.5 * (levels[1:] + levels[:-1])
    return np.concatenate([[levels[0] - (mid[0] - levels[0])], mid, [levels[-1] + (levels[-1] - mid[-1])]])


def cell_areas(x_levels, y_levels, polar: bool) -> np.ndarray:
    """(len(x), len(y)) areas of the grid's cells; polar: x is the angle in deg, y the radius (area in y units^2)."""
    x_levels, y_levels = np.asarray(x_levels, float), np.asarray(y_levels, float)
    if polar:
        # Directions cover the circle: each direction's cell is its share of 360 deg.
        dtheta = np.full(x_levels.size, 2 * math.pi / x_levels.size)
        r = np.clip(_cell_edges(y_levels), 0.0, None)
        ring = 0.5 * (r[1:] ** 2 - r[:-1] ** 2)
        return np.outer(dtheta, ring)
    return np.outer(np.diff(_cell_edges(x_levels)), np.diff(_cell_edges(y_levels)))


def survival_grid(rows: list[dict], controller: str, x: str, y: str, facet: tuple[str, object] | None):
    """Levels of x and y and the (nx, ny) survival probability over the seeds (NaN where no run)."""
    selected = [r for r in rows if r["controller"] == controller and r["status"] in ("ok", "fell")
                and (facet is None or r.get(facet[0]) == facet[1])]  # fmt: skip
    xs = np.array(sorted({float(r[x]) for r in selected}))
    ys = np.array(sorted({float(r[y]) for r in selected}))
    alive = np.zeros((xs.size, ys.size))
    runs = np.zeros((xs.size, ys.size))
    for r in selected:
        i, j = np.searchsorted(xs, float(r[x])), np.searchsorted(ys, float(r[y]))
        runs[i, j] += 1
        alive[i, j] += r["status"] == "ok"
    with np.errstate(invalid="ignore", divide="ignore"):
        return xs, ys, np.where(runs > 0, alive / runs, np.nan), runs


def region_table(rows: list[dict], x: str, y: str, facet_axis: str | None) -> list[dict]:
    """Survival region's area, share and mean survival per controller (and facet value)."""
    polar = (x, y) == ("push.direction_deg", "push.magnitude_N")
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    facets = [None] if facet_axis is None else [(facet_axis, v) for v in dict.fromkeys(r.get(facet_axis) for r in rows)]
    out = []
    for facet in facets:
        for controller in controllers:
            xs, ys, p, runs = survival_grid(rows, controller, x, y, facet)
            if p.size == 0:
                continue
            areas = cell_areas(xs, ys, polar)
            known = ~np.isnan(p)
            inside = known & (p >= SURVIVAL_THRESHOLD)
            out.append({
                "controller": controller, "facet": None if facet is None else f"{facet[0]} = {facet[1]}",
                "x": x, "y": y, "polar": polar, "cells": int(known.sum()), "runs": int(runs.sum()),
                "area": float(areas[inside].sum()), "map_area": float(areas[known].sum()),
                "share": float(areas[inside].sum() / areas[known].sum()) if known.any() else None,
                "mean_survival": float(np.nanmean(p)) if known.any() else None,
            })  # fmt: skip
    return out


def _area_unit(x: str, y: str, polar: bool) -> str:
    if polar:
        return "N^2"
    units = {"plant.robot.mass": "kg", "plant.robot.inertia_diag[0:2]": "kg m^2", "scenario.terrain[0].mu": "1",
             "plant.rotors.time_constant": "s"}  # fmt: skip
    return f"{units.get(x, x)} x {units.get(y, y)}"


def _reduced_spec(name: str, args):
    """The packaged spec with `REDUCED_AXES`, seed and duration (validated like the file itself)."""
    import tomllib
    from importlib import resources

    from hopopt.sweep.spec import spec_from_dict

    path = Path(str(resources.files("hopopt") / "configs" / "sweeps" / f"{name}.toml"))
    data = tomllib.loads(path.read_text())
    data.update(axes=REDUCED_AXES[name], seeds=REDUCED_SEEDS, duration_s=REDUCED_DURATION_S)
    if args.controllers:
        data["controllers"] = args.controllers
    return spec_from_dict(data, default_name=name, source=str(path), base_dir=path.parent)


def run_part(name: str, out: Path, args) -> dict:
    """Run one sweep into out/name (resumable) and write its report; returns its outcome and rows."""
    from hopopt.sweep.engine import run_sweep
    from hopopt.sweep.report import make_report
    from hopopt.sweep.spec import load_spec
    from hopopt.sweep.store import ResultStore

    if args.reduced:
        spec = _reduced_spec(name, args)
    else:
        spec = load_spec(name, seeds=args.seeds, duration=args.duration, controllers=args.controllers)
    points = spec.points()
    folder = out / name
    print(f"=== part {name}: {len(points)} runs into {folder}", flush=True)
    outcome = run_sweep(points, folder, workers=args.workers, scheduler=args.scheduler, resume=True,
                        progress=not args.no_progress, manifest=spec.to_json())  # fmt: skip
    if outcome.interrupted:
        raise KeyboardInterrupt
    make_report(folder)
    return {"outcome": outcome.to_json(), "rows": ResultStore(folder).read_results()}


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/robustness")
    parser.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a running Dask scheduler (default: local processes)")
    parser.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    parser.add_argument("--parts", default=",".join(p[0] for p in PARTS), help="comma-separated subset of the parts")
    parser.add_argument("--seeds", default=None, help="override the specs' seeds, e.g. 0-2")
    parser.add_argument("--duration", type=float, default=None, help="override the specs' duration (s)")
    parser.add_argument("--controllers", default=None, help="override the specs' controllers, e.g. hfa,mpc")
    parser.add_argument("--reduced", action="store_true", help=f"two levels per axis, seed {REDUCED_SEEDS}, {REDUCED_DURATION_S} s runs")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    args.controllers = [c.strip() for c in args.controllers.split(",") if c.strip()] if args.controllers else None
    known = {p[0]: p for p in PARTS}
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    for name in parts:
        if name not in known:
            print(f"error: --parts {name}: unknown part; choose from {', '.join(known)}", file=sys.stderr)
            return 1
    out = Path(args.out)

    sections = ["# Robustness: HFA vs SRB-MPC vs NMPC", ""]
    if args.reduced:
        sections += [f"**Reduced run** (two levels per axis, seed {REDUCED_SEEDS}, {REDUCED_DURATION_S} s): a smoke test, not a result.", ""]
    sections += [
        "Survival region: the cells of each two-axis map whose survival probability over the seeds is at least "
        f"{SURVIVAL_THRESHOLD}; area in the axes' units and as a share of the map; mean survival over the map's cells. "
        "Every number is measured in these runs (each part's `sweep.md` has the Wilson 95 % intervals per axis value).",
        "",
        "| part | map | panel | controller | survival area | share | mean survival | runs |",
        "| --- | --- | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    everything = {}
    figures = []
    try:
        for name in parts:
            _, (x, y), facet = known[name]
            result = run_part(name, out, args)
            table = region_table(result["rows"], x, y, facet)
            everything[name] = {"outcome": result["outcome"], "regions": table}
            for r in table:
                unit = _area_unit(r["x"], r["y"], r["polar"])
                sections.append(
                    f"| {name} | `{x}` x `{y}` | {r['facet'] or '-'} | {r['controller']} | {r['area']:.4g} {unit} | "
                    f"{100 * r['share']:.0f} % | {r['mean_survival']:.2f} | {r['runs']} |"
                )
            figures += [f"{name}/{p.name}" for p in sorted((out / name).glob("map_*.png"))]
    except KeyboardInterrupt:
        print(f"interrupted: what finished is in {out}; run again with the same arguments to resume", file=sys.stderr)
        return 130
    sections += ["", "## Maps", ""] + [f"![{f}]({f})" for f in figures] + [""]
    sections += ["Each part's own report: " + ", ".join(f"`{n}/sweep.md`" for n in parts), ""]
    write_json_atomically(out / "report.json", everything)
    write_text_atomically(out / "report.md", "\n".join(sections))
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
