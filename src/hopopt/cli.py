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

from hopopt.fileio import check_output_dir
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
    except (ValueError, FileNotFoundError) as err:  # ParameterError (naming the file), bad arguments
        message = str(err) if str(args.file) in str(err) else f"{args.file}: {err}"
        print(f"error: {message}", file=sys.stderr)
        return 1
    print(f"ok: {params.source_path}")
    return 0


def _leg_report(args) -> int:
    check_output_dir(args.out, create_parents=False)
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
        log_every=args.log_every,
        engine=args.engine,
    )
    out = Path(args.out or f"runs/{Path(args.scenario).stem}_{args.controller}_{args.plant}")
    check_output_dir(out, create_parents=args.out is None)  # before any controller or simulation
    from hopopt.interrupts import exit_status, stop_on_signals

    with stop_on_signals():
        outputs = run(request, load(args.config), out, progress=not args.no_progress, figures=not args.no_figures)
        s = outputs.summary_data
        _print_run(s)
        if s.get("interrupted"):
            print(f"interrupted by {s['interrupt_signal']} at {s['duration_s']:.3f} s simulated: wrote what was computed "
                  f"to {out}/ (log.npz, summary.json with \"interrupted\": true, params.json, figures)", file=sys.stderr)
            return exit_status(s["interrupt_signal"])
        print(f"wrote {out}/ (log.npz, summary.json, params.json{', figures' if not args.no_figures else ''})")
        if args.animate:
            from hopopt.cli_viewer import animate

            print(f"wrote {animate(out)}")
    return 0


def _range(values, unit: str) -> str:
    return "n/a" if values is None else f"{values[0]:+.1f}..{values[1]:+.1f} {unit}"


def _print_run(s: dict) -> None:
    """The run's few key numbers on stdout (summary.json has them all)."""
    print(f"{s['scenario']}: {s['controller']} on the {s['plant']} plant, {s['sensing']} sensing, seed {s['seed']}")
    fell = f"fell at {s['fall_time_s']:.3f} s" if s["fell"] else "did not fall"
    print(f"  {s['duration_s']:.2f} s simulated, {s['hops']} hops, {fell}")
    if s["roll_std_deg"] is None:  # interrupted before the first tick
        return
    print(f"  roll {_range(s['roll_range_deg'], 'deg')} (std {s['roll_std_deg']:.1f}), "
          f"pitch {_range(s['pitch_range_deg'], 'deg')} (std {s['pitch_std_deg']:.1f})")
    latency = s["compute_latency_ms"]
    print(f"  peak compression {s['peak_compression_mm']:.1f} mm; {s['timing_mode']} timing, tick latency "
          f"{latency['median']:.3f} ms median ({latency['p99']:.3f} p99); wall realtime factor {s['wall_realtime_factor']:.1f}x")
    _warn_fallbacks(s)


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
    check_output_dir(out, create_parents=args.out is None)  # before any controller or simulation
    from hopopt.experiment import ComparisonInterrupted
    from hopopt.interrupts import exit_status, stop_on_signals

    with stop_on_signals() as signals:
        try:
            rows = compare(args.scenario, controllers, load(args.config), out, plant=args.plant, sensing=args.sensing,
                           seeds=parse_seeds(args.seeds), duration=args.duration, progress=not args.no_progress,
                           timing=args.timing, workers=args.workers, scheduler=args.scheduler, keep_logs=args.keep_logs,
                           twin_timing=not args.no_twin_timing)
        except ComparisonInterrupted as stop:
            name = signals["received"] or "SIGINT"
            print(f"interrupted by {name} after {stop.finished} of {stop.total} runs: wrote the finished runs to "
                  f"{out}/logs/ and {out}/interrupted.json (compare.json/.md over the seeds every controller finished)",
                  file=sys.stderr)
            return exit_status(name)
    print((out / "compare.md").read_text())
    kept = ", logs/CONTROLLER_seedN/log.npz" if args.keep_logs else ""
    print(f"wrote {out}/ (compare.json, compare.md, figures{kept}) with {len(rows)} rows")
    return 0


def _codegen(args) -> int:
    if args.out is None:
        args.out = "mpc_onboard" if args.controller == "mpc" else "hfa_onboard"
    check_output_dir(args.out, create_parents=False)
    from hopopt.codegen import codegen_main

    if args.controller == "mpc":
        from hopopt.codegen.mpc_export import codegen_mpc_main

        return codegen_mpc_main(args.out, build=not args.no_build, params=load(args.config))
    return codegen_main(args.out, build=not args.no_build, params=load(args.config), solver=args.solver)


DESCRIPTION = """\
hopopt: the Pro-OMEGA2 propeller-assisted 3D hopping robot (a 3-RSR parallel
leg under a tri-rotor) in a hybrid event-driven simulator, with the paper's
Hierarchical Force Allocation (HFA) controller beside SRB-MPC and NMPC
baselines. It runs scenarios closed loop on a single-rigid-body or multibody
plant, compares controllers over seeds, runs resumable Monte Carlo sweeps on
Dask, analyses the hopping cycle's linearized stability, replays runs as HTML
or video, exports the robot to MJCF/URDF and generates the HFA as C/C++ for
the robot. Parameter files, scenarios and sweep specs are TOML; the packaged
ones are used by default."""

EPILOG = """\
examples:
  hopopt run indoor                           the paper's indoor experiment, HFA on the SRB plant
  hopopt compare indoor --controllers hfa,mpc,nmpc --seeds 0-4
  hopopt sweep push_map --out push_map --workers 2   resumable; then `hopopt sweep report push_map`
  hopopt animate runs/indoor_hfa_srb          replay.html of that run
  hopopt params show                          every parameter with its unit and source

`hopopt COMMAND --help` (e.g. `hopopt stability orbit --help`) lists a command's options.
Errors are one line `error: ...` with exit code 1."""

CONTROLLERS_EPILOG = """\
controllers (each built-in one with its compute-latency model from configs/timing.toml):
  hfa          the paper's Hierarchical Force Allocation (Python): vertical energy push,
               Raibert foot placement and SO(3) attitude PD; the leg's QP first in stance,
               the rotors take the residual (ProxSuite QPs)
  hfa-onboard  the same HFA computed by the generated C/C++ library (`hopopt codegen`);
               compiled and cached on first use
  mpc          convex SRB-MPC: the single rigid body linearized along the predicted
               reference, one ProxSuite QP per solve
  mpc-onboard  the same convex MPC computed by the generated C/C++ library
               (`hopopt codegen --controller mpc`); compiled and cached on first use
  nmpc         nonlinear SRB NMPC (multiple shooting, CasADi) as a real-time iteration:
               ONE Gauss-Newton SQP step per solve, warm-started from the previous
               solution shifted in time ([nmpc.rti] of configs/mpc.toml)
  nmpc-onboard the same real-time iteration with its SQP step in generated C (the
               Jacobians and Gauss-Newton Hessian as CasADi C, PIQP from the casadi
               wheel): bit-identical to nmpc, compiled and cached on first use
  nmpc-full    the same NMPC problem solved to convergence at every solve (IPOPT by
               default, or sqpmethod: [nmpc.full] of configs/mpc.toml); slower, the
               reference for what the real-time iteration gives up
  package.module:factory
               your own controller: a callable taking Params and returning an object
               with rate_hz, reset(estimate) and step(t, estimate, command)"""


class _CommandListFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written; the command list one line per command (argparse measures the
    command names without their indent, which pushes the help of the longest one to a second line)."""

    def add_argument(self, action):
        super().add_argument(action)
        if isinstance(action, argparse._SubParsersAction) and action.choices:
            longest = max(len(name) for name in action.choices)
            self._action_max_length = max(self._action_max_length, longest + self._current_indent + 2)


def package_version() -> str:
    """The installed distribution's version, else `hopopt.__version__` (a source tree that is not installed)."""
    from importlib import metadata

    try:
        return metadata.version("hopopt")
    except metadata.PackageNotFoundError:
        from hopopt import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hopopt", description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=_CommandListFormatter)  # fmt: skip
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}",
                        help="print the installed hopopt version and exit")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True, title="commands", metavar="COMMAND")

    p_params = sub.add_parser("params", help="show or check a parameter file")
    p_sub = p_params.add_subparsers(dest="action", required=True, title="actions", metavar="ACTION")
    show = p_sub.add_parser("show", help="print every parameter with unit and source")
    show.add_argument("file", nargs="?", default=None, help="TOML file (default: the packaged pro_omega2.toml)")
    show.set_defaults(func=_params_show)
    check = p_sub.add_parser("check", help="validate a parameter file (exit 1 on a bad one)")
    check.add_argument("file", metavar="FILE", help="the parameter TOML file to validate (copy configs/pro_omega2.toml to start)")
    check.set_defaults(func=_params_check)

    p_leg = sub.add_parser("leg", help="3-RSR leg report: workspace, conditioning, force capacity")
    l_sub = p_leg.add_subparsers(dest="action", required=True, title="actions", metavar="ACTION")
    report = l_sub.add_parser("report", help="workspace, conditioning, force capacity, reach")
    report.add_argument("--out", default="leg_report", metavar="DIR",
                        help="output folder, made if missing in an existing folder (default: ./leg_report)")
    report.add_argument("--config", default=None, metavar="FILE", help="parameter TOML file (default: the packaged pro_omega2.toml)")
    report.set_defaults(func=_leg_report)

    from hopopt.experiment import CONTROLLERS, PLANTS, SENSING
    from hopopt.timing import TIMING_MODES

    p_run = sub.add_parser("run", help="run a scenario closed loop: log, summary, figures",
                           description="Run one scenario closed loop with one controller; write log.npz, summary.json,\n"
                                       "params.json and the figures to --out.",
                           epilog=CONTROLLERS_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p_run.add_argument("scenario", help="packaged scenario (indoor, outdoor, push, slope) or a TOML path")
    p_run.add_argument("--controller", default="hfa", metavar="NAME",
                       help=f"{', '.join(CONTROLLERS)} or package.module:factory (default: hfa)")
    p_run.add_argument("--plant", default="srb", choices=PLANTS,
                       help="srb: single rigid body with a massless leg (default); multibody: Pinocchio with the leg's closed loops")
    p_run.add_argument("--sensing", default=None, choices=SENSING,
                       help="ideal (the true state, no delay) or realistic (IMU/encoder noise, the estimator, link latency); default: the scenario's preset")
    p_run.add_argument("--seed", type=int, default=None, metavar="N", help="seed of every random stream: terrain, sensors, latencies (default: the scenario's)")
    p_run.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds (default: the scenario's)")
    p_run.add_argument("--out", default=None, metavar="DIR",
                       help="output folder, made if missing in an existing folder (default: runs/SCENARIO_CONTROLLER_PLANT)")
    p_run.add_argument("--no-propellers", action="store_true", help="rotors at zero thrust, controller leg-only")
    p_run.add_argument("--no-progress", action="store_true", help="no progress bar")
    p_run.add_argument("--no-figures", action="store_true", help="write log.npz, summary.json and params.json only (no run.png/pdf)")
    p_run.add_argument("--log-every", type=int, default=1, metavar="N",
                       help="keep every N-th control tick in log.npz (default 1: every tick); events and the "
                            "summary's metrics still use every tick. Memory grows with the ticks kept")
    p_run.add_argument("--timing", default=None, choices=TIMING_MODES,
                       help="compute latencies: modeled (seeded, the default) or wallclock (measured on this machine)")
    p_run.add_argument("--engine", default="python", choices=("python", "compiled"),
                       help="python (default): ticks in the Python loop; compiled: whole ticks in C++, the SRB plant with "
                            "--controller hfa-onboard only (--timing wallclock is refused)")
    p_run.add_argument("--config", default=None, metavar="FILE", help="parameter TOML file (default: the packaged pro_omega2.toml)")
    p_run.add_argument("--animate", action="store_true", help="also write OUT/replay.html (see `hopopt animate`)")
    p_run.set_defaults(func=_run)

    p_cmp = sub.add_parser("compare", help="several controllers on identical scenario, plant and seeds",
                           description="Run several controllers on the identical scenario, plant, sensing, seeds and\n"
                                       "timing; write compare.json, compare.md and overlay figures to --out.",
                           epilog=CONTROLLERS_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p_cmp.add_argument("scenario", help="packaged scenario (indoor, outdoor, push, slope) or a TOML path")
    p_cmp.add_argument("--controllers", default="hfa,mpc,nmpc",
                       help="comma-separated built-in names or package.module:factory (default: hfa,mpc,nmpc)")
    p_cmp.add_argument("--plant", default="srb", choices=PLANTS, help="srb (default) or multibody, as for `hopopt run`")
    p_cmp.add_argument("--sensing", default=None, choices=SENSING,
                       help="ideal or realistic, the same for every run (default: the scenario's preset)")
    p_cmp.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,5 (default: 0-4)")
    p_cmp.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds (default: the scenario's)")
    p_cmp.add_argument("--out", default=None, metavar="DIR",
                       help="output folder, made if missing in an existing folder (default: runs/compare_SCENARIO_PLANT)")
    p_cmp.add_argument("--no-progress", action="store_true", help="no progress bar")
    p_cmp.add_argument("--timing", default=None, choices=TIMING_MODES, help="modeled (default) or wallclock")
    p_cmp.add_argument("--workers", type=int, default=0,
                       help="local Dask worker processes for the runs (default 0: one after another in this process)")
    p_cmp.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a running Dask scheduler instead")
    p_cmp.add_argument("--keep-logs", action="store_true",
                       help="also keep every run's log as OUT/logs/CONTROLLER_seedN/log.npz (for `hopopt animate` and re-plotting)")
    p_cmp.add_argument("--no-twin-timing", action="store_true",
                       help="do not step each controller's onboard (or Python) twin beside it; by default hfa, mpc, nmpc "
                            "and their -onboard builds are timed in both implementations on the same ticks")
    p_cmp.add_argument("--config", default=None, metavar="FILE", help="parameter TOML file (default: the packaged pro_omega2.toml)")
    p_cmp.set_defaults(func=_compare)

    p_gen = sub.add_parser("codegen", help="export the HFA (or the convex MPC) to C/C++ for the robot and build it")
    p_gen.add_argument("--controller", default="hfa", choices=("hfa", "mpc"),
                       help="hfa (default): the HFA controller; mpc: the convex SRB-MPC (settings of configs/mpc.toml)")
    p_gen.add_argument("--out", default=None, metavar="DIR",
                       help="output folder, made if missing in an existing folder (default: ./hfa_onboard, ./mpc_onboard)")
    p_gen.add_argument("--no-build", action="store_true", help="only write the sources and print the build commands")
    p_gen.add_argument("--solver", default="exact", choices=("exact", "proxsuite"),
                       help="HFA QP solvers: exact (default, the small exact solvers) or proxsuite (ProxSuite + polish)")
    p_gen.add_argument("--config", default=None, metavar="FILE", help="parameter TOML file (default: the packaged pro_omega2.toml)")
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
    except RuntimeError as err:
        from hopopt.codegen.build import BuildError

        if not isinstance(err, BuildError):
            raise
        first, _, rest = str(err).partition("\n")  # the failing step, then build.sh's and the compiler's output
        print(f"error: {first}", file=sys.stderr)
        if rest.strip():
            print(rest.rstrip(), file=sys.stderr)
        return 1
    except KeyboardInterrupt as interrupt:  # before a run started or outside one: nothing was computed to keep
        from hopopt.interrupts import exit_status

        name = getattr(interrupt, "signal_name", "SIGINT")
        print(f"interrupted by {name} before any result was computed; nothing written", file=sys.stderr)
        return exit_status(name)


if __name__ == "__main__":
    sys.exit(main())
