"""Stability report: attitude-loop margins under both readings of Table I, hopping orbits, gain maps.

    python studies/stability_report.py --out runs/stability            # full
    python studies/stability_report.py --out /tmp/s --reduced          # CI: small maps, the in-place HFA orbit only

What it computes (every number in `report.md` is measured in this run):

1. Margins of the flight and stance attitude loops (roll and pitch) for both
   readings of Table I's gains ("moment": N m/rad and N m s/rad as written;
   "per_inertia": angular-acceleration gains times the roll/pitch inertia),
   with Bode and Nyquist figures, and the stance vertical loop.
2. The hopping orbits in place and at a forward command for hfa, mpc and
   nmpc on the SRB plant (ideal sensing): period, apex, Floquet multipliers
   side by side, decay check.
3. Three maps: flight K_R x K_omega (phase margin); robot roll/pitch inertia
   x rotor lag (phase margin, the parameter set's reading); Raibert k_v x k_r
   (spectral radius of the HFA orbit).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from hopopt.fileio import write_json_atomically, write_text_atomically
from hopopt.params import load, with_gain_reading

READINGS = ("moment", "per_inertia")
FULL = {
    "controllers": ("hfa", "mpc", "nmpc"),
    "v_forward": (0.4, 0.0),
    "gain_map": ("hfa.K_R_flight={lo}:{hi}:12", "hfa.K_omega_flight={lo}:{hi}:12"),
    "inertia_lag": ("robot.inertia_diag[0:2]=0.02:0.12:12", "rotors.time_constant=0.005:0.06:12"),
    "raibert": ("hfa.k_v=0.08:0.24:6", "hfa.k_r=0.07:0.21:6"),
}
REDUCED = {
    "controllers": ("hfa",),
    "v_forward": None,
    "gain_map": ("hfa.K_R_flight={lo}:{hi}:3", "hfa.K_omega_flight={lo}:{hi}:3"),
    "inertia_lag": ("robot.inertia_diag[0:2]=0.03:0.09:3", "rotors.time_constant=0.01:0.05:3"),
    "raibert": ("hfa.k_v=0.14:0.18:2", None),
}


def _fmt(x, digits=2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _margin_section(params, out: Path) -> tuple[list[str], dict]:
    from hopopt.analysis.stability.margins import all_margins, save_margin_figures
    from hopopt.analysis.stability.vertical import vertical_loop

    lines = ["## Attitude-loop margins under both readings of Table I", "",
             "| reading (both phases) | phase | axis | K_R (N m/rad) | K_omega (N m s/rad) | GM (dB) | PM (deg) | crossover (Hz) | "
             "-180 deg (Hz) | stable | predicted limit cycle |", "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    record = {}
    for reading in READINGS:
        p = with_gain_reading(with_gain_reading(params, "flight", reading), "stance", reading)
        results = all_margins(p)
        record[reading] = {ph: {ax: m.to_json() for ax, m in by.items()} for ph, by in results.items()}
        for phase, by_axis in results.items():
            for axis, m in by_axis.items():
                lc = m.limit_cycle
                cycle = "none" if lc is None else f"{lc.frequency_hz:.1f} Hz, {lc.amplitude_nm:.2g} N m vs {lc.saturation_nm:.2g} N m"
                lines.append(f"| {reading} | {phase} | {axis} | {m.model.K_R:.3g} | {m.model.K_omega:.3g} | {_fmt(m.gain_margin_db)} | "
                             f"{_fmt(m.phase_margin_deg)} | {_fmt(m.crossover_hz)} | {_fmt(m.phase_crossover_hz)} | "
                             f"{'yes' if m.stable else '**no**'} | {cycle} |")  # fmt: skip
        save_margin_figures(results, out, stem=f"margins_{reading}")
    vertical = vertical_loop(params)
    record["stance_vertical"] = vertical.to_json()
    lines += ["", "Figures: `margins_moment_bode.png`, `margins_per_inertia_bode.png` (and the Nyquist plots).", "",
              f"Stance vertical loop (`eq:push_impedance_energy` linearized): natural frequency "
              f"{vertical.natural_frequency_hz:.2f} Hz, damping ratio {vertical.damping_ratio:.3f}, predicted stance time "
              f"{vertical.predicted_stance_time_s * 1e3:.0f} ms.", ""]  # fmt: skip
    return lines, record


def _orbit_section(params, plan, progress: bool) -> tuple[list[str], dict]:
    from hopopt.analysis.stability.hop import HopFailed
    from hopopt.analysis.stability.floquet import analyse_orbit
    from hopopt.analysis.stability.orbit import OrbitNotFound
    from hopopt.experiment import ControllerFactory

    cases = [(c, (0.0, 0.0)) for c in plan["controllers"]]
    if plan["v_forward"] is not None:
        cases += [(c, plan["v_forward"]) for c in plan["controllers"]]
    lines = ["## Hopping orbits (SRB plant, ideal sensing)", "",
             "The HFA's Jacobian is analytic, checked against central differences (`FD vs analytic`); the baselines' by FD.", "",
             "| controller | v_des (m/s) | period (s) | apex (m) | spectral radius | hops to decay 10x | Newton residual | "
             "decay check (measured / predicted) | FD vs analytic | dominant multipliers |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    record = {}
    for name, v_des in cases:
        key = f"{name}_{v_des[0]:g}_{v_des[1]:g}"
        try:
            say = (lambda message: print(message, flush=True)) if progress else None
            method = "both" if name == "hfa" else "fd"  # the analytic Jacobian is the HFA's; "both" shows it agrees
            result = analyse_orbit(params, ControllerFactory(name), v_des=v_des, method=method, progress=say,
                                   workers=os.cpu_count() or 1).to_json()
        except (OrbitNotFound, HopFailed) as err:
            record[key] = {"error": str(err)}
            lines.append(f"| {name} | ({v_des[0]:g}, {v_des[1]:g}) | no orbit found: {err} | | | | | | | |")
            continue
        record[key] = result
        mults = sorted((complex(*m) for m in result["multipliers"]), key=abs, reverse=True)[:3]
        check = result["decay_check"]
        measured = sum(check["measured"]) / len(check["measured"])
        lines.append(f"| {name} | ({v_des[0]:g}, {v_des[1]:g}) | {result['period_s']:.4f} | {result['apex_height_m']:.4f} | "
                     f"{result['spectral_radius']:.4f} | {_fmt(result['hops_to_decay_10x'], 1)} | {result['newton_residual']:.1e} | "
                     f"{_fmt(measured, 4)} / {_fmt(check.get('predicted'), 4)} | "
                     f"{'n/a' if result['fd_vs_analytic_max_rel'] is None else format(result['fd_vs_analytic_max_rel'], '.1e')} | "
                     + ", ".join(f"{m.real:+.3f}{m.imag:+.3f}j" for m in mults) + " |")  # fmt: skip
    lines.append("")
    return lines, record


def _map_section(params, plan, out: Path, progress: bool, workers) -> tuple[list[str], dict]:
    from hopopt.analysis.stability.maps import parameter_map, parse_axis, save_map_figures
    from hopopt.experiment import ControllerFactory

    g = params.hfa
    lo_r, hi_r = g.K_R_flight / 30, g.K_R_flight * 2
    lo_w, hi_w = g.K_omega_flight / 30, g.K_omega_flight * 2
    gain_x, gain_y = (a.format(lo=lo, hi=hi) for a, lo, hi in zip(plan["gain_map"], (lo_r, lo_w), (hi_r, hi_w)))
    other = "moment" if g.gain_units_flight == "per_inertia" else "per_inertia"
    specs = [
        ("map_flight_gains", gain_x, gain_y, "phase_margin", "flight", params),
        (f"map_inertia_lag_{g.gain_units_flight}", *plan["inertia_lag"], "phase_margin", "flight", params),
        (f"map_inertia_lag_{other}", *plan["inertia_lag"], "phase_margin", "flight", with_gain_reading(params, "flight", other)),
        ("map_raibert", *plan["raibert"], "spectral_radius", None, params),
    ]
    lines = ["## Maps", ""]
    record = {}
    for stem, x, y, quantity, phase, p in specs:
        result = parameter_map(
            p, parse_axis(x, p), None if y is None else parse_axis(y, p), quantity=quantity,
            phase=phase or "flight", controller_factory=ControllerFactory("hfa") if quantity == "spectral_radius" else None,
            controller_name="hfa", workers=workers, progress=progress,
        )  # fmt: skip
        save_map_figures(result, out, stem=stem)
        record[stem] = result.to_json()
        ok = int((result.status == "ok").sum())
        line = (f"- `{stem}.png`: {quantity} over {x}" + (f" x {y}" if y else "") + f" ({ok} of {result.values.size} points computed; "
                f"parameter set at {', '.join(f'{v:g}' for v in result.paper_point)})")  # fmt: skip
        if quantity == "spectral_radius" and ok:
            found = result.values[np.isfinite(result.values)]
            others = np.array(result.extra["non_vertical_spectral_radius"], dtype=float)
            line += (f": spectral radius {found.min():.3f}-{found.max():.3f}; without the vertical flip mode "
                     f"{np.nanmin(others):.3f}-{np.nanmax(others):.3f} (`{stem}_non_vertical.png`)")
            # The flip mode dominates everywhere; the map that the foot placement decides is the other modes'.
            save_map_figures(replace(result, values=others, boundary=others - 1.0), out, stem=f"{stem}_non_vertical")
        lines.append(line + ".")
    lines += ["", "With the per-inertia reading the gains move with `robot.inertia_diag`, so its inertia axis above",
              "only moves the lag's effect. The plant's inertia differing from the one the gains assume",
              "(gains fixed from the parameter set, plant roll inertia varied, `loop_model(..., inertia=)`):", ""]
    lines += _mismatch_table(params)
    lines.append("")
    return lines, record


def _mismatch_table(params) -> list[str]:
    from hopopt.analysis.stability.margins import loop_model, margins

    inertias = (0.02, 0.03, 0.045, 0.06, 0.09, 0.12)
    rows = ["| flight reading | " + " | ".join(f"I = {i:g} kg m^2" for i in inertias) + " |",
            "|---|" + "---|" * len(inertias)]  # fmt: skip
    for reading in READINGS:
        p = with_gain_reading(params, "flight", reading)
        cells = []
        for inertia in inertias:
            m = margins(loop_model(p, "flight", "roll", inertia=inertia))
            cells.append(f"{m.phase_margin_deg:.1f} deg" + ("" if m.stable else " (unstable)"))
        rows.append(f"| {reading} | " + " | ".join(cells) + " |")
    return rows


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/stability")
    parser.add_argument("--reduced", action="store_true", help="3 x 3 margin maps, the in-place HFA orbit, a 2-point Raibert map")
    parser.add_argument("--config", default=None)
    parser.add_argument("--workers", type=int, default=None, help="local processes for the maps (default: all cores)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    params = load(args.config)
    plan = REDUCED if args.reduced else FULL
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress

    sections = ["# Stability report", "", f"Parameters: `{params.source_path}`; Table I read as: stance "
                f"`{params.hfa.gain_units_stance}`, flight `{params.hfa.gain_units_flight}`.", ""]  # fmt: skip
    if args.reduced:
        sections += ["**Reduced run**: small maps and the in-place HFA orbit only; a smoke test of the pipeline.", ""]
    record = {}
    for name, build in (
        ("margins", lambda: _margin_section(params, out)),
        ("orbits", lambda: _orbit_section(params, plan, progress)),
        ("maps", lambda: _map_section(params, plan, out, progress, args.workers)),
    ):
        print(f"=== {name}", flush=True)
        lines, record[name] = build()
        sections += lines
    write_json_atomically(out / "report.json", record)
    write_text_atomically(out / "report.md", "\n".join(sections))
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
