"""`hopopt sweep report DIR`: `sweep.md` and figures of a finished (or interrupted) sweep.

Reads `DIR/results.parquet` and `DIR/sweep.json` (`hopopt.sweep.store`) and writes, each file
atomically:

* ``sweep.md``: what ran (spec, scenario, controllers, seeds, duration, totals by status), the
  survival of every controller overall and per axis value, with Wilson 95 % intervals, the
  survival-region share of every two-axis map, and the errors;
* ``survival_<axis>.png``: survival probability against each axis, one line per controller,
  Wilson 95 % intervals as error bars, the other axes and the seeds pooled;
* ``map_<x>__<y>.png``: two-axis survival maps, one panel per controller (and per value of a
  remaining list axis with at most 4 values, e.g. ``push.phase``); a polar map (direction as the
  angle, magnitude as the radius) for ``push.direction_deg`` x ``push.magnitude_N``;
* ``metric_<metric>__<axis>.png``: any metric column against any axis (mean and the 10-90 %
  band over the runs that did not error), per controller.

Survival: a run survives when its status is ``ok`` (it did not fall); ``error`` runs are not
counted (they are listed). Axes with more than 12 distinct values (uniform draws, Latin
hypercubes) are binned into 8 equal bins. The nominal operating point of every axis (the base
parameter set's, or the spec's ``[nominal]``) is marked: a dashed line, a star on maps.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hopopt.fileio import mkstemp_public, write_text_atomically
from hopopt.sweep.store import ResultStore

__all__ = ["wilson_interval", "make_report", "ReportOutputs", "DEFAULT_METRICS", "MAX_LEVELS"]

DEFAULT_METRICS = ("roll_std_deg", "pitch_std_deg", "peak_compression_mm", "fall_time_s")
MAX_LEVELS = 12
BINS = 8
POLAR = ("push.direction_deg", "push.magnitude_N")


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a binomial proportion; (0, 1) for n = 0. Default: 95 %."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, center - half), min(1.0, center + half)


@dataclass(frozen=True)
class ReportOutputs:
    """Files written by `make_report`."""

    markdown: Path
    figures: tuple[Path, ...]


@dataclass(frozen=True)
class _Levels:
    """The levels of an axis: discrete values, or bin centers with edges; `index[i]` per row (-1: none)."""

    path: str
    values: tuple
    index: np.ndarray
    numeric: bool
    binned: bool
    nominal: object


def _levels(path: str, column: list, nominal) -> _Levels:
    present = [v for v in column if v is not None]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present)
    unique = sorted(set(present)) if numeric else list(dict.fromkeys(present))
    if numeric and len(unique) > MAX_LEVELS:
        lo, hi = min(unique), max(unique)
        edges = np.linspace(lo, hi, BINS + 1)
        centers = tuple(float(c) for c in 0.5 * (edges[:-1] + edges[1:]))
        index = np.array([-1 if v is None else min(BINS - 1, int(np.searchsorted(edges, v, side="right") - 1)) for v in column])
        return _Levels(path, centers, index, True, True, nominal)
    lookup = {v: i for i, v in enumerate(unique)}
    index = np.array([lookup.get(v, -1) if v is not None else -1 for v in column])
    return _Levels(path, tuple(unique), index, numeric, False, nominal)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = mkstemp_public(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=130, format=path.suffix[1:])
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _survival(status: np.ndarray, mask: np.ndarray) -> tuple[int, int]:
    """(survived, counted) over the rows in mask; error rows are not counted."""
    counted = mask & (status != "error")
    return int(np.sum(counted & (status == "ok"))), int(np.sum(counted))


def make_report(out_dir: str | Path, metrics: tuple[str, ...] | None = None, axes: tuple[str, ...] | None = None) -> ReportOutputs:
    """Write `sweep.md` and the figures into `out_dir` from its results (see the module docstring).

    metrics: metric columns to plot against the axes (default: those of `DEFAULT_METRICS` present);
    axes: the axes of those plots (default: every axis). Raises ValueError naming an unknown one.
    """
    os.environ.setdefault("MPLBACKEND", "Agg")
    store = ResultStore(out_dir)
    rows = store.read_results()
    manifest = json.loads(store.manifest_path.read_text()) if store.manifest_path.is_file() else {}
    axis_specs = manifest.get("axes", [])
    axis_paths = [a["path"] for a in axis_specs] or [c for c in (rows[0] if rows else {}) if "." in c and not c.split(".")[0].endswith("_param")]
    nominals = {a["path"]: a.get("nominal") for a in axis_specs}
    columns = list(dict.fromkeys(c for r in rows for c in r))
    for name in metrics or ():
        if name not in columns:
            raise ValueError(f"--metric {name}: not a column of the results; numeric columns: "
                             f"{', '.join(c for c in columns if _numeric_column(rows, c))}")
    for name in axes or ():
        if name not in axis_paths:
            raise ValueError(f"--axis {name}: not an axis of this sweep ({', '.join(axis_paths) or 'none'})")
    metrics = tuple(metrics) if metrics else tuple(m for m in DEFAULT_METRICS if m in columns and _numeric_column(rows, m))
    plot_axes = tuple(axes) if axes else tuple(axis_paths)

    status = np.array([r.get("status") for r in rows], dtype=object)
    controllers = list(dict.fromkeys(r.get("controller") for r in rows))
    ctrl = np.array([r.get("controller") for r in rows], dtype=object)
    levels = {p: _levels(p, [r.get(p) for r in rows], nominals.get(p)) for p in axis_paths}
    out = Path(out_dir)
    figures: list[Path] = []
    md: list[str] = []

    name = manifest.get("name", out.name)
    md.append(f"# Sweep `{name}`\n")
    if manifest.get("description"):
        md.append(manifest["description"] + "\n")
    md.append(f"- scenario: `{manifest.get('scenario')}`; plant `{manifest.get('plant')}`; sensing `{manifest.get('sensing') or 'the scenario s'}`; "
              f"duration {manifest.get('duration_s')} s; seeds {_seed_text(manifest.get('seeds'))}; combine `{manifest.get('combine')}`")
    counts = {s: int(np.sum(status == s)) for s in ("ok", "fell", "error")}
    total = manifest.get("total", len(rows))
    md.append(f"- runs: {len(rows)} of {total} in the results ({counts['ok']} ok, {counts['fell']} fell, {counts['error']} error); "
              f"status `{manifest.get('status', '?')}`")
    md.append("- axes: " + (", ".join(f"`{p}` ({len(levels[p].values)} {'bins' if levels[p].binned else 'values'}, nominal {_fmt(nominals.get(p))})"
                                       for p in axis_paths) or "none"))
    md.append("")
    md.append("## Survival (did not fall), Wilson 95 % intervals\n")
    md.append("| controller | runs | survived | p | 95 % interval |")
    md.append("| --- | ---: | ---: | ---: | --- |")
    for c in controllers:
        k, n = _survival(status, ctrl == c)
        lo, hi = wilson_interval(k, n)
        md.append(f"| {c} | {n} | {k} | {k / n if n else float('nan'):.3f} | [{lo:.3f}, {hi:.3f}] |")
    md.append("")

    for p in axis_paths:
        lv = levels[p]
        md.append(f"### by `{p}`" + (" (binned)" if lv.binned else "") + "\n")
        md.append("| " + p + " | " + " | ".join(controllers) + " |")
        md.append("| ---: | " + " | ".join("---" for _ in controllers) + " |")
        for i, value in enumerate(lv.values):
            cells = []
            for c in controllers:
                k, n = _survival(status, (ctrl == c) & (lv.index == i))
                lo, hi = wilson_interval(k, n)
                cells.append(f"{k}/{n} [{lo:.2f}, {hi:.2f}]" if n else "-")
            mark = " (nominal)" if _is_nominal(value, lv) else ""
            md.append(f"| {_fmt(value)}{mark} | " + " | ".join(cells) + " |")
        md.append("")
        figures.append(_survival_figure(out, lv, status, ctrl, controllers))

    map_lines = []
    for x, y, facets in _map_pairs(axis_paths, levels):
        path, shares = _map_figure(out, levels[x], levels[y], [levels[f] for f in facets], status, ctrl, controllers)
        figures.append(path)
        for label, share in shares:
            map_lines.append(f"| `{x}` x `{y}` | {label} | {share * 100:.0f} % |")
    if map_lines:
        md.append("## Survival region of the two-axis maps\n")
        md.append("Share of the map's cells (levels of both axes) where the survival probability is at least 0.5.\n")
        md.append("| map | panel | survival region |")
        md.append("| --- | --- | ---: |")
        md.extend(map_lines)
        md.append("")

    for m in metrics:
        for p in plot_axes:
            figures.append(_metric_figure(out, m, levels[p], rows, status, ctrl, controllers))

    errors = [r for r in rows if r.get("status") == "error"]
    if errors:
        md.append("## Errors\n")
        shown = dict.fromkeys(r.get("error") for r in errors)
        for text in list(shown)[:10]:
            n = sum(r.get("error") == text for r in errors)
            md.append(f"- {n} x `{text}`")
        md.append("")
    md.append("## Figures\n")
    md.extend(f"- ![{f.stem}]({f.name})" for f in figures)
    md.append("")
    markdown = write_text_atomically(out / "sweep.md", "\n".join(md))
    return ReportOutputs(markdown, tuple(figures))


def _seed_text(seeds) -> str:
    if not seeds:
        return "?"
    if len(seeds) > 1 and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]} ({len(seeds)})"
    return ", ".join(map(str, seeds))


def _numeric_column(rows: list[dict], name: str) -> bool:
    values = [r.get(name) for r in rows if r.get(name) is not None]
    return bool(values) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _is_nominal(value, lv: _Levels) -> bool:
    if lv.nominal is None:
        return False
    if lv.numeric and isinstance(lv.nominal, (int, float)):
        if lv.binned:
            step = (lv.values[1] - lv.values[0]) if len(lv.values) > 1 else 1.0
            return abs(value - lv.nominal) <= step / 2
        return math.isclose(value, lv.nominal, rel_tol=1e-9, abs_tol=1e-12)
    return value == lv.nominal


def _survival_figure(out: Path, lv: _Levels, status, ctrl, controllers) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    x_positions = np.array(lv.values, dtype=float) if lv.numeric else np.arange(len(lv.values), dtype=float)
    width = (np.ptp(x_positions) if len(x_positions) > 1 else 1.0) * 0.01
    for j, c in enumerate(controllers):
        p, lo, hi = [], [], []
        for i in range(len(lv.values)):
            k, n = _survival(status, (ctrl == c) & (lv.index == i))
            a, b = wilson_interval(k, n)
            p.append(k / n if n else np.nan)
            lo.append(a)
            hi.append(b)
        p, lo, hi = np.array(p), np.array(lo), np.array(hi)
        xs = x_positions + (j - (len(controllers) - 1) / 2) * width
        ax.errorbar(xs, p, yerr=[np.clip(p - lo, 0, None), np.clip(hi - p, 0, None)], marker="o", capsize=3, label=c)
    ax.set_ylim(-0.03, 1.03)
    return _finish_1d(fig, ax, lv, x_positions, "survival probability", f"survival vs {lv.path} (Wilson 95 % intervals)",
                      out / f"survival_{_slug(lv.path)}.png")


def _finish_1d(fig, ax, lv: _Levels, x_positions, ylabel: str, title: str, path: Path) -> Path:
    """The nominal mark, labels, categorical ticks, grid and legend of a one-axis figure; saved to path."""
    _mark_nominal_1d(ax, lv, x_positions)
    ax.set_xlabel(lv.path + (" (bin centers)" if lv.binned else ""))
    ax.set_ylabel(ylabel)
    if not lv.numeric:
        ax.set_xticks(x_positions, [str(v) for v in lv.values])
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)


def _mark_nominal_1d(ax, lv: _Levels, x_positions) -> None:
    if lv.nominal is None:
        return
    if lv.numeric and isinstance(lv.nominal, (int, float)):
        ax.axvline(float(lv.nominal), color="k", ls="--", lw=1, label="nominal")
    elif lv.nominal in lv.values:
        ax.axvline(x_positions[lv.values.index(lv.nominal)], color="k", ls="--", lw=1, label="nominal")


def _map_pairs(paths: list[str], levels: dict[str, _Levels]) -> list[tuple[str, str, list[str]]]:
    """(x, y, facet axes) for the maps: the polar pair if present, else pairs of the first three
    numeric axes with at least 2 levels; a list axis of 2-4 names (e.g. push.phase) is the facet."""
    numeric = [p for p in paths if levels[p].numeric and len(levels[p].values) >= 2]
    if all(p in numeric for p in POLAR):
        pairs = [POLAR]
    else:
        first = numeric[:3]
        pairs = [(first[i], first[j]) for i in range(len(first)) for j in range(i + 1, len(first))]
    out = []
    for x, y in pairs:
        facets = [p for p in paths if p not in (x, y) and not levels[p].numeric and 2 <= len(levels[p].values) <= 4]
        out.append((x, y, facets[:1]))
    return out


def _map_figure(out: Path, lx: _Levels, ly: _Levels, facets: list[_Levels], status, ctrl, controllers):
    import matplotlib.pyplot as plt

    facet = facets[0] if facets else None
    facet_values = list(facet.values) if facet else [None]
    polar = (lx.path, ly.path) == POLAR
    n_rows, n_cols = len(facet_values), len(controllers)
    fig = plt.figure(figsize=(3.6 * n_cols + 1.2, 3.3 * n_rows + 0.6))
    shares = []
    mesh = None
    for r, fv in enumerate(facet_values):
        for c_i, c in enumerate(controllers):
            ax = fig.add_subplot(n_rows, n_cols, r * n_cols + c_i + 1, projection="polar" if polar else None)
            grid = np.full((len(ly.values), len(lx.values)), np.nan)
            base = ctrl == c
            if facet is not None:
                base = base & (facet.index == r)
            for i in range(len(lx.values)):
                for j in range(len(ly.values)):
                    k, n = _survival(status, base & (lx.index == i) & (ly.index == j))
                    grid[j, i] = k / n if n else np.nan
            cells = np.isfinite(grid)
            share = float(np.sum(grid[cells] >= 0.5) / np.sum(cells)) if np.any(cells) else float("nan")
            label = c if facet is None else f"{c}, {facet.path} = {fv}"
            shares.append((label, share))
            mesh = _draw_map(ax, lx, ly, grid, polar)
            ax.set_title(label, fontsize=9)
    fig.suptitle(f"survival probability over {lx.path} x {ly.path} (star: nominal)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.9, 0.95))
    if mesh is not None:
        cax = fig.add_axes((0.92, 0.15, 0.015, 0.7))
        fig.colorbar(mesh, cax=cax, label="survival probability")
    return _save(fig, out / f"map_{_slug(lx.path)}__{_slug(ly.path)}.png"), shares


def _edges(lv: _Levels) -> np.ndarray:
    v = np.array(lv.values, dtype=float)
    if len(v) == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _draw_map(ax, lx: _Levels, ly: _Levels, grid, polar: bool):
    if polar:
        theta = np.radians(_edges(lx))
        radius = np.clip(_edges(ly), 0.0, None)
        mesh = ax.pcolormesh(theta, radius, grid, vmin=0, vmax=1, cmap="RdYlGn", shading="flat")
        ax.set_theta_zero_location("E")
        ax.set_xlabel("direction (deg from +x)", fontsize=8)
        ax.text(0.0, float(radius[-1]) * 1.05, "N", fontsize=7)
        if ly.nominal is not None:
            ax.plot([0.0], [float(ly.nominal)], marker="*", color="k", ms=10)
        return mesh
    mesh = ax.pcolormesh(_edges(lx), _edges(ly), grid, vmin=0, vmax=1, cmap="RdYlGn", shading="flat")
    ax.set_xlabel(lx.path, fontsize=8)
    ax.set_ylabel(ly.path, fontsize=8)
    if isinstance(lx.nominal, (int, float)) and isinstance(ly.nominal, (int, float)):
        ax.plot([float(lx.nominal)], [float(ly.nominal)], marker="*", color="k", ms=12, mfc="w")
    return mesh


def _metric_figure(out: Path, metric: str, lv: _Levels, rows, status, ctrl, controllers) -> Path:
    import matplotlib.pyplot as plt

    values = np.array([np.nan if r.get(metric) is None else float(r.get(metric)) for r in rows])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    x_positions = np.array(lv.values, dtype=float) if lv.numeric else np.arange(len(lv.values), dtype=float)
    for c in controllers:
        mean, lo, hi = [], [], []
        for i in range(len(lv.values)):
            sel = values[(ctrl == c) & (lv.index == i) & (status != "error")]
            sel = sel[np.isfinite(sel)]
            mean.append(np.mean(sel) if sel.size else np.nan)
            lo.append(np.percentile(sel, 10) if sel.size else np.nan)
            hi.append(np.percentile(sel, 90) if sel.size else np.nan)
        line = ax.plot(x_positions, mean, marker="o", label=c)[0]
        ax.fill_between(x_positions, lo, hi, color=line.get_color(), alpha=0.2)
    return _finish_1d(fig, ax, lv, x_positions, metric, f"{metric} vs {lv.path} (mean, 10-90 % band)",
                      out / f"metric_{_slug(metric)}__{_slug(lv.path)}.png")
