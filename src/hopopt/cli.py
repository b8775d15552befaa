"""`hopopt` command-line entry point.

Sub-commands (the CLI, `hopopt.experiment` and the studies are the only places
that wire controllers and the simulator together): `params show|check`,
`leg report`, `run`, `codegen`, `compare`, `stability margins|orbit|map`
(in `hopopt.cli_stability`).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hopopt.params import ParameterError, load


def _params_show(args) -> int:
    params = load(args.file)
    rows = [("name", "value", "unit", "source", "reason")]
    for name, q in params.rows():
        if isinstance(q.value, tuple):
            value = ", ".join(f"{x:g}" for x in q.value)
        else:
            value = q.value if isinstance(q.value, str) else f"{q.value:g}"
        rows.append((name, value, q.unit, q.source, q.reason))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    print(f"# {params.source_path}")
    for i, r in enumerate(rows):
        print("  ".join(r[k].ljust(widths[k]) for k in range(4)) + "  " + r[4])
        if i == 0:
            print("  ".join("-" * w for w in widths) + "  " + "-" * 6)
    lim = params.robot.limits
    print(f"\nderived: m g = {params.robot.weight:.4f} N, T_max = {lim.T_max:.4f} N, "
          f"T_base = {lim.T_base:.4f} N, foot mass = {params.robot.leg.foot_mass:.4f} kg")
    n_paper = sum(q.source.startswith("paper") for _, q in params.rows())
    print(f"{n_paper} values from the paper, {len(params.rows()) - n_paper} assumed")
    return 0


def _params_check(args) -> int:
    try:
        params = load(args.file)
    except (ValueError, FileNotFoundError) as err:  # ParameterError, ScenarioError, bad arguments
        print(f"error: {args.file}: {err}", file=sys.stderr)
        return 1
    print(f"ok: {params.source_path}")
    return 0


def _leg_report(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from hopopt.analysis.leg_report import leg_report

    report = leg_report(load(args.config), Path(args.out))
    print(report.table())
    print(f"\nfigure: {report.figure_path}")
    return 0


def _run(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from hopopt.experiment import RunRequest, run

    request = RunRequest(
        scenario=args.scenario,
        controller=args.controller,
        plant=args.plant,
        sensing=args.sensing,
        seed=args.seed,
        duration=args.duration,
        propellers_enabled=not args.no_propellers,
        timing=args.timing,
    )
    out = Path(args.out or f"runs/{Path(args.scenario).stem}_{args.controller}_{args.plant}")
    outputs = run(request, load(args.config), out, progress=not args.no_progress)
    s = outputs.summary_data
    print(f"{s['scenario']}: {s['controller']} on the {s['plant']} plant, {s['sensing']} sensing, seed {s['seed']}")
    fell = f"fell at {s['fall_time_s']:.3f} s" if s["fell"] else "did not fall"
    print(f"  {s['duration_s']:.2f} s simulated, {s['hops']} hops, {fell}")
    print(f"  roll {s['roll_range_deg'][0]:+.1f}..{s['roll_range_deg'][1]:+.1f} deg (std {s['roll_std_deg']:.1f}), "
          f"pitch {s['pitch_range_deg'][0]:+.1f}..{s['pitch_range_deg'][1]:+.1f} deg (std {s['pitch_std_deg']:.1f})")
    latency = s["compute_latency_ms"]
    print(f"  peak compression {s['peak_compression_mm']:.1f} mm; {s['timing_mode']} timing, tick latency "
          f"{latency['median']:.3f} ms median ({latency['p99']:.3f} p99); wall realtime factor {s['wall_realtime_factor']:.1f}x")
    _warn_fallbacks(s)
    print(f"wrote {out}/ (log.npz, summary.json, params.json, figures)")
    if args.animate:
        from hopopt.cli_viewer import animate

        print(f"wrote {animate(out)}")
    return 0


FALLBACK_WARNING_FRACTION = 0.01


def _warn_fallbacks(summary: dict) -> None:
    """One warning line when more than 1 % of the ticks ran a fallback (the run measured the fallback, not the controller)."""
    if summary["fallback_fraction"] > FALLBACK_WARNING_FRACTION:
        print(
            f"warning: {summary['controller']}: {summary['fallback_ticks']} of the ticks "
            f"({100 * summary['fallback_fraction']:.1f} %) ran a fallback ({summary['solver_failures']} solver failures, "
            f"{summary['late_solutions']} late solutions, {summary['late_ticks']} late ticks; {summary['timing_mode']} timing)",
            file=sys.stderr,
        )


def _compare(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from hopopt.experiment import compare, parse_seeds

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    out = Path(args.out or f"runs/compare_{Path(args.scenario).stem}_{args.plant}")
    rows = compare(args.scenario, controllers, load(args.config), out, plant=args.plant, sensing=args.sensing,
                   seeds=parse_seeds(args.seeds), duration=args.duration, progress=not args.no_progress, timing=args.timing,
                   workers=args.workers, scheduler=args.scheduler)
    print((out / "compare.md").read_text())
    print(f"wrote {out}/ (compare.json, compare.md, figures) with {len(rows)} rows")
    return 0


def _codegen(args) -> int:
    from hopopt.codegen import codegen_main

    return codegen_main(args.out, build=not args.no_build, params=load(args.config))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hopopt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p_params = sub.add_parser("params", help="show or check a parameter file")
    p_sub = p_params.add_subparsers(dest="action", required=True)
    show = p_sub.add_parser("show", help="print every parameter with unit and source")
    show.add_argument("file", nargs="?", default=None, help="TOML file (default: the packaged pro_omega2.toml)")
    show.set_defaults(func=_params_show)
    check = p_sub.add_parser("check", help="validate a parameter file (exit 1 on a bad one)")
    check.add_argument("file")
    check.set_defaults(func=_params_check)

    p_leg = sub.add_parser("leg", help="3-RSR leg analysis")
    l_sub = p_leg.add_subparsers(dest="action", required=True)
    report = l_sub.add_parser("report", help="workspace, conditioning, force capacity, reach")
    report.add_argument("--out", default="leg_report", help="output folder (default: ./leg_report)")
    report.add_argument("--config", default=None, help="parameter file (default: packaged)")
    report.set_defaults(func=_leg_report)

    from hopopt.experiment import CONTROLLERS, PLANTS, SENSING
    from hopopt.timing import TIMING_MODES

    p_run = sub.add_parser("run", help="run a scenario closed loop and write log, summary and figures")
    p_run.add_argument("scenario", help="packaged scenario (indoor, outdoor, push, slope) or a TOML path")
    p_run.add_argument("--controller", default="hfa", metavar="NAME",
                       help=f"{', '.join(CONTROLLERS)} or package.module:factory (default: hfa)")
    p_run.add_argument("--plant", default="srb", choices=PLANTS)
    p_run.add_argument("--sensing", default=None, choices=SENSING, help="default: the scenario's preset")
    p_run.add_argument("--seed", type=int, default=None, help="default: the scenario's seed")
    p_run.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scenario's)")
    p_run.add_argument("--out", default=None, help="output folder (default: runs/SCENARIO_CONTROLLER_PLANT)")
    p_run.add_argument("--no-propellers", action="store_true", help="rotors at zero thrust, controller leg-only")
    p_run.add_argument("--no-progress", action="store_true", help="no progress bar")
    p_run.add_argument("--timing", default=None, choices=TIMING_MODES,
                       help="compute latencies: modeled (seeded, the default) or wallclock (measured on this machine)")
    p_run.add_argument("--config", default=None, help="parameter file (default: packaged)")
    p_run.add_argument("--animate", action="store_true", help="also write OUT/replay.html (see `hopopt animate`)")
    p_run.set_defaults(func=_run)

    p_cmp = sub.add_parser("compare", help="run several controllers on identical scenario, plant, sensing and seeds")
    p_cmp.add_argument("scenario")
    p_cmp.add_argument("--controllers", default="hfa,mpc,nmpc",
                       help="comma-separated built-in names or package.module:factory (default: hfa,mpc,nmpc)")
    p_cmp.add_argument("--plant", default="srb", choices=PLANTS)
    p_cmp.add_argument("--sensing", default=None, choices=SENSING)
    p_cmp.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,5 (default: 0-4)")
    p_cmp.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scenario's)")
    p_cmp.add_argument("--out", default=None, help="output folder (default: runs/compare_SCENARIO_PLANT)")
    p_cmp.add_argument("--no-progress", action="store_true")
    p_cmp.add_argument("--timing", default=None, choices=TIMING_MODES, help="modeled (default) or wallclock")
    p_cmp.add_argument("--workers", type=int, default=0,
                       help="local Dask worker processes for the runs (default 0: one after another in this process)")
    p_cmp.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a running Dask scheduler instead")
    p_cmp.add_argument("--config", default=None, help="parameter file (default: packaged)")
    p_cmp.set_defaults(func=_compare)

    p_gen = sub.add_parser("codegen", help="export the HFA to C/C++ for the robot and build it")
    p_gen.add_argument("--out", default="hfa_onboard", help="output folder (default: ./hfa_onboard)")
    p_gen.add_argument("--no-build", action="store_true", help="only write the sources and print the build commands")
    p_gen.add_argument("--config", default=None, help="parameter file (default: packaged)")
    p_gen.set_defaults(func=_codegen)

    from hopopt.cli_export import add_parser as add_export
    from hopopt.cli_stability import add_parser as add_stability
    from hopopt.cli_sweep import add_parser as add_sweep
    from hopopt.cli_viewer import add_parser as add_animate

    add_stability(sub)
    add_animate(sub)
    add_export(sub)
    add_sweep(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as err:  # ParameterError, ScenarioError, bad arguments
        print(f"error: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # a file that could not be written: one line, not a traceback
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
