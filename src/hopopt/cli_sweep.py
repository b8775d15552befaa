"""`hopopt sweep SPEC --out DIR` and `hopopt sweep report DIR`: Monte Carlo sweeps on Dask.

    hopopt sweep SPEC.toml --out DIR [--workers N | --scheduler tcp://HOST:PORT] [--resume]
                 [--seeds A-B] [--duration S] [--controllers a,b] [--keep-logs] [--json PATH]
    hopopt sweep report DIR [--metric NAME ...] [--axis PATH ...]

SPEC is a file or a packaged spec name (`push_map`, `model_error`,
`friction_lag`; `hopopt.sweep.spec` documents the layout). The spec is
expanded and every run resolved before anything runs: a bad key exits 1
naming it. `--json PATH` writes ``{"total", "computed", "reused", "failed",
"dataset", "interrupted"}``. Ctrl-C stops the sweep keeping every finished
run (exit 130; SIGTERM the same, exit 143); `--resume` then runs only the missing ones.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from hopopt.fileio import write_json_atomically


def _run(args) -> int:
    from hopopt.cli_stability import _check_outputs

    if args.out is None:
        raise ValueError("--out DIR is required to run a sweep (hopopt sweep SPEC --out DIR)")
    if args.workers is not None and args.workers < 0:
        raise ValueError(f"--workers must be a non-negative integer (got {args.workers})")
    if args.retries < 0:
        raise ValueError(f"--retries must be a non-negative integer (got {args.retries})")
    _check_outputs(args)
    from hopopt.sweep.engine import default_workers, run_sweep
    from hopopt.sweep.spec import load_spec
    from hopopt.sweep.store import ResultStore

    if ResultStore(args.out).has_rows() and not args.resume:
        raise ValueError(f"--out {args.out}: already holds a sweep; pass --resume to continue it, or choose another folder")
    spec = load_spec(args.spec, seeds=args.seeds, duration=args.duration, controllers=args.controllers, engine=args.engine)
    points = spec.points(keep_logs=args.keep_logs)
    where = (f"the Dask scheduler at {args.scheduler}" if args.scheduler else
             "this process" if args.workers == 0 else f"a LocalCluster of {args.workers or default_workers()} worker processes")
    print(f"sweep {spec.name}: {len(points)} runs ({len(points) // max(1, len(spec.controllers) * len(spec.seeds))} points x "
          f"{len(spec.controllers)} controllers x {len(spec.seeds)} seeds) on {where}", file=sys.stderr, flush=True)
    from hopopt.interrupts import exit_status, stop_on_signals

    with stop_on_signals() as signals:  # SIGTERM stops it like SIGINT: finished rows are kept
        outcome = run_sweep(points, args.out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                            progress=not args.no_progress, retries=args.retries, manifest=spec.to_json())
    payload = outcome.to_json()
    if args.json:
        write_json_atomically(Path(args.json), payload)
    state = "interrupted" if outcome.interrupted else "done"
    print(f"sweep {spec.name} {state}: {outcome.total} runs, {outcome.computed} computed, {outcome.reused} reused, "
          f"{outcome.failed} failed; wrote {outcome.dataset}")
    if outcome.failed:
        print(f"warning: {outcome.failed} runs raised (status 'error' rows; `hopopt sweep report {args.out}` lists them)", file=sys.stderr)
    if outcome.interrupted:
        print(f"interrupted by {signals['received'] or 'SIGINT'}: resume with "
              f"`hopopt sweep {args.spec} --out {args.out} --resume`", file=sys.stderr)
        return exit_status(signals["received"] or "SIGINT")
    return 0


def _report(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    if not args.target:
        raise ValueError("usage: hopopt sweep report DIR")
    from hopopt.sweep.report import make_report

    outputs = make_report(args.target, metrics=tuple(args.metric or ()), axes=tuple(args.axis or ()))
    print(f"wrote {outputs.markdown} and {len(outputs.figures)} figures")
    return 0


def _dispatch(args) -> int:
    try:
        if args.spec == "report":
            return _report(args)
        if args.target is not None:
            raise ValueError(f"unexpected argument {args.target!r} (hopopt sweep SPEC --out DIR, or hopopt sweep report DIR)")
        return _run(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def add_parser(sub) -> None:
    """Add `sweep` (run a spec, or `sweep report DIR`) to the top-level sub-parser set."""
    p = sub.add_parser(
        "sweep", help="Monte Carlo sweeps on Dask, resumable; `sweep report DIR`",
        usage="hopopt sweep SPEC --out DIR [options]\n       hopopt sweep report DIR [--metric NAME] [--axis PATH]",
        description=__doc__.splitlines()[0],
    )  # fmt: skip
    p.add_argument("spec", metavar="SPEC", help="spec TOML file or packaged name (push_map, model_error, friction_lag), or `report`")
    p.add_argument("target", nargs="?", default=None, metavar="DIR", help="with `report`: the sweep's output folder")
    p.add_argument("--out", default=None, help="output folder of the Parquet dataset (required to run)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core; 0: in this process)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out: run only the missing keys")
    p.add_argument("--seeds", default=None, help="override the spec's seeds, e.g. 0-1 or 0,3")
    p.add_argument("--duration", type=float, default=None, help="override the spec's simulated seconds")
    p.add_argument("--controllers", default=None, help="override the spec's controllers, comma-separated")
    p.add_argument("--engine", default=None, choices=("python", "compiled"),
                   help="override the spec's engine: compiled runs whole ticks in C++ (SRB plant, hfa-onboard only; "
                        "the same runs as the Python engine, about 10x faster)")
    p.add_argument("--keep-logs", action="store_true", help="also keep every run's log as DIR/logs/<key>.npz")
    p.add_argument("--retries", type=int, default=2, help="Dask retries per run (default: 2)")
    p.add_argument("--json", default=None, help="write {total, computed, reused, failed, dataset} to this path")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.add_argument("--metric", action="append", default=None, help="report: a metric column to plot against the axes (repeatable)")
    p.add_argument("--axis", action="append", default=None, help="report: the axes of the metric plots (repeatable; default: all)")
    p.set_defaults(func=_dispatch)
