"""Benchmark: solve time of the MPC baselines per control tick (convex MPC, NMPC full solve, NMPC RTI).

Each baseline runs closed loop on the SRB plant (hopping in place from a small
tilt, ideal sensing, the default settings of `configs/mpc.toml`, zero
modeled compute latency and the late-solve check disabled so that timing
cannot change the run), and the wall time of every solve is read from its
diagnostics (`wall_solve_time_us` on the ticks that solved; at 100 Hz that is
every fifth 500 Hz tick plus the phase changes), of every tick from
`wall_controller_step_us` (the ticks without a solve: `hold_tick_*`). These
medians and 99th percentiles are the packaged latency models of
`configs/timing.toml`.
Printed: the grid (steps per stance / flight, N per starting phase), the
horizon lengths met, and per baseline the median and 99th percentile of the
solve time and of the whole `step()` (every tick). With `--json PATH` the
numbers are written as JSON with the keys `convex`, `convex_onboard` (the
convex MPC's C/C++ twin, `hopopt codegen --controller mpc`; with
`speedup_vs_convex`, the ratio of the two medians of this run), `nmpc_full`,
`nmpc_rti`, `nmpc_rti_onboard` (`nmpc-onboard`: the RTI step generated to C
from the same `sqpmethod`, the problem set-up still in Python; with
`speedup_vs_nmpc_rti`), each holding `median_ms`, `p99_ms` (per solve) and `horizon_s`
(median horizon of the solves) plus the per-tick figures.

Targets on the 2-core machine (horizon covering one full hop): convex MPC
median <= 2 ms, its onboard twin <= 0.5 ms on an idle machine and >= 3x
faster than the Python convex MPC of the same run, NMPC RTI median <= 10 ms. The script reports, it does not
assert.

OpenBLAS is limited to one thread (`OPENBLAS_NUM_THREADS=1`, set before numpy
is imported unless already set): on two shared cores its threads contend and
make small dense products many times slower. Run as

    python benchmarks/mpc_solve.py [--duration 2.0] [--repeats 3] [--json mpc_solve.json]

Each variant runs `--repeats` times, interleaved (the order reversed every
other round); the figures are over the pooled solves of its runs
(`median_ms_runs` lists the per-run medians), a speedup is the median of the
per-round ratios (`speedup_vs_*_rounds` lists them).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hopopt import params as hopopt_params  # noqa: E402
from hopopt.benchmarking import header_line, machine_block  # noqa: E402
from hopopt.mpc import make_controller  # noqa: E402
from hopopt.mpc.settings import load_settings, with_overrides  # noqa: E402
from hopopt.sim import simulate  # noqa: E402
from hopopt.timing import ZERO_TIMING  # noqa: E402

SCENARIO = """
name = "benchmark_hop_in_place"
description = "flat rigid floor, zero command, 4 / -3 deg initial roll / pitch"
duration_s = 2.0
seed = 0
sensing = "ideal"

[initial]
position_xy_m = [0.0, 0.0]
velocity_mps = [0.0, 0.0, 0.0]
rpy_deg = [4.0, -3.0, 0.0]

[command]
t_s = [0.0]
v_x_mps = [0.0]
v_y_mps = [0.0]

[[terrain]]
name = "floor"
law = "rigid"
mu = 0.8
"""

VARIANTS = {"convex": "mpc", "convex_onboard": "mpc-onboard", "nmpc_full": "nmpc_full", "nmpc_rti": "nmpc_rti",
            "nmpc_rti_onboard": "nmpc-onboard"}  # fmt: skip


def measure(key: str, params, settings, scenario: Path, duration: float) -> dict:
    """One closed-loop run of variant `key`: its per-solve and per-tick times (the keys of the JSON entries)."""
    # Synchronous (zero modeled latency): every plan is used on the tick it was solved, as measured here.
    if key == "convex_onboard":
        # The convex MPC's C/C++ twin (hopopt codegen --controller mpc), built for these settings on first use.
        from hopopt.codegen.mpc_onboard import OnboardMPCController

        controller = OnboardMPCController(params, settings, timing=ZERO_TIMING)
    elif key == "nmpc_rti_onboard":
        # The NMPC whose RTI step is the generated C (hopopt.codegen.nmpc_export), built on first use.
        from hopopt.codegen.nmpc_export import OnboardNMPCController

        controller = OnboardNMPCController(params, settings, timing=ZERO_TIMING)
    else:
        controller = make_controller(VARIANTS[key], params, settings, timing=ZERO_TIMING)
    result = simulate(params, str(scenario), controller, plant="srb", duration=duration, progress=False)
    log = result.log
    solved = log["diag_solved_this_tick"] > 0
    solve_ms = log["diag_wall_solve_time_us"][solved] / 1e3
    tick_ms = log["wall_controller_step_us"] / 1e3
    hold_ms = tick_ms[~solved]  # the ticks that only evaluate the held plan: the MPCs' tick latency
    horizon = log["diag_horizon_s"][solved]
    status = log["diag_solver_status"][solved]
    return {
        "median_ms": float(np.median(solve_ms)),
        "p99_ms": float(np.percentile(solve_ms, 99)),
        "max_ms": float(np.max(solve_ms)),
        "horizon_s": float(np.median(horizon)),
        "horizon_min_s": float(np.min(horizon)),
        "horizon_max_s": float(np.max(horizon)),
        "solves": int(solved.sum()),
        "solves_not_solved": int(np.sum(status != 0)),
        "tick_median_ms": float(np.median(tick_ms)),
        "tick_p99_ms": float(np.percentile(tick_ms, 99)),
        "ticks_over_2ms": int(np.sum(tick_ms > 2.0)),
        "hold_tick_median_ms": float(np.median(hold_ms)),
        "hold_tick_p99_ms": float(np.percentile(hold_ms, 99)),
        # The controller's own time on those ticks (its wall_compute_time_us; for convex_onboard the C++ step
        # without the ctypes wrapper: the onboard tick latency).
        "hold_compute_median_ms": float(np.median(log["diag_wall_compute_time_us"][~solved] / 1e3)),
        "hold_compute_p99_ms": float(np.percentile(log["diag_wall_compute_time_us"][~solved] / 1e3, 99)),
        "ticks": int(len(tick_ms)),
        "iterations_median": float(np.median(log["diag_solver_iterations"][solved])),
        "fell": bool(result.fell),
        "simulated_s": float(result.meta.get("simulated_s", duration)),
        # the samples, for pooling over repeated runs (`pooled`; not written)
        "_solve_ms": solve_ms, "_tick_ms": tick_ms, "_hold_ms": hold_ms,
        "_hold_compute_ms": log["diag_wall_compute_time_us"][~solved] / 1e3,
    }


def pooled(runs: list[dict]) -> dict:
    """The runs of one variant as one entry: quantiles over every solve and tick of every run, the per-run medians beside."""
    solve = np.concatenate([r.pop("_solve_ms") for r in runs])
    tick = np.concatenate([r.pop("_tick_ms") for r in runs])
    hold = np.concatenate([r.pop("_hold_ms") for r in runs])
    hold_compute = np.concatenate([r.pop("_hold_compute_ms") for r in runs])
    out = dict(runs[0])
    out.update({
        "median_ms": float(np.median(solve)), "p99_ms": float(np.percentile(solve, 99)), "max_ms": float(np.max(solve)),
        "median_ms_runs": [r["median_ms"] for r in runs], "runs": len(runs),
        "solves": int(solve.size), "solves_not_solved": sum(r["solves_not_solved"] for r in runs),
        "tick_median_ms": float(np.median(tick)), "tick_p99_ms": float(np.percentile(tick, 99)),
        "ticks_over_2ms": int(np.sum(tick > 2.0)), "ticks": int(tick.size),
        "hold_tick_median_ms": float(np.median(hold)), "hold_tick_p99_ms": float(np.percentile(hold, 99)),
        "hold_compute_median_ms": float(np.median(hold_compute)), "hold_compute_p99_ms": float(np.percentile(hold_compute, 99)),
        "fell": any(r["fell"] for r in runs),
    })  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="simulated seconds per baseline (default 2)")
    parser.add_argument("--only", default=",".join(VARIANTS), help="comma-separated subset of " + ",".join(VARIANTS))
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs per variant, interleaved (default 3): the figures are over the pooled solves, "
                             "the speedups the median of the per-round ratios")
    parser.add_argument("--json", default=None, help="write the numbers to this JSON file")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1 (got {args.repeats})")
    keys = [k.strip() for k in args.only.split(",") if k.strip()]
    unknown = [k for k in keys if k not in VARIANTS]
    if unknown:
        parser.error(f"unknown variant(s) {unknown}; choose from {list(VARIANTS)}")
    machine = machine_block()  # before the runs: the load they start under, the calibration of this machine
    params = hopopt_params.load()
    settings = with_overrides(load_settings(), {"loop.solve_deadline_ms": math.inf})
    sch = settings.schedule
    print(f"{header_line(machine)}; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    print(f"grid: {sch.stance_steps} steps per stance, {sch.flight_steps} per flight (split at the apex); "
          f"N = {settings.horizon_steps(1)} from stance (S-F-S), {settings.horizon_steps(0)} from flight (F-S-F); "
          f"solves at {settings.loop.solve_rate_hz:g} Hz in a {settings.loop.rate_hz:g} Hz loop")
    print(f"NMPC: {settings.nmpc.transcription}, full = {settings.nmpc.full.solver} (tol {settings.nmpc.full.tolerance:g}), "
          f"RTI = sqpmethod + {settings.nmpc.rti.qpsol}, {settings.nmpc.rti.iterations} SQP step")
    rounds: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        scenario = Path(tmp) / "benchmark.toml"
        scenario.write_text(SCENARIO)
        for round_index in range(args.repeats):
            # Interleaved, the order turned each round: a load spike or a warm cache does not favour one variant.
            order = keys if round_index % 2 == 0 else keys[::-1]
            rounds.append({key: measure(key, params, settings, scenario, args.duration) for key in order})
    results = {key: pooled([r[key] for r in rounds]) for key in keys}
    header = f"{'baseline':<16} {'solves':>6} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'tick med':>9} {'tick p99':>9} {'>2ms':>6} {'horizon s (min-max)':>22} {'iters':>6}"
    print(header)
    print("-" * len(header))
    for key, r in results.items():
        print(f"{key:<16} {r['solves']:>6} {r['median_ms']:>10.3f} {r['p99_ms']:>8.3f} {r['max_ms']:>8.2f} "
              f"{r['tick_median_ms']:>9.3f} {r['tick_p99_ms']:>9.3f} {r['ticks_over_2ms']:>6} "
              f"{r['horizon_s']:>8.3f} ({r['horizon_min_s']:.3f}-{r['horizon_max_s']:.3f}) {r['iterations_median']:>6.0f}"
              + ("  FELL" if r["fell"] else ""))  # fmt: skip
    targets = {"convex": 2.0, "convex_onboard": 0.5, "nmpc_rti": 10.0}
    for onboard, python, target in (("convex_onboard", "convex", " (target >= 3x)"), ("nmpc_rti_onboard", "nmpc_rti", "")):
        if python in results and onboard in results:
            # Measured in this run, round by round on the same machine and load.
            ratios = [r[python]["median_ms"] / r[onboard]["median_ms"] for r in rounds]
            results[onboard][f"speedup_vs_{python}"] = float(np.median(ratios))
            results[onboard][f"speedup_vs_{python}_rounds"] = ratios
            print(f"{onboard}: median solve {np.median(ratios):.2f}x faster than {python} in this run "
                  f"(median of {len(ratios)} rounds: {', '.join(f'{x:.2f}' for x in ratios)}){target}")
    print(f"{'':<16} hold ticks (no solve): " + ", ".join(
        f"{k} {r['hold_tick_median_ms']:.3f} / {r['hold_tick_p99_ms']:.3f} ms" for k, r in results.items()) + " (median / p99)")
    for key, target in targets.items():
        if key in results:
            verdict = "met" if results[key]["median_ms"] <= target else "MISSED"
            print(f"target {key} median <= {target} ms: {verdict} ({results[key]['median_ms']:.3f} ms)")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**results, "machine": machine}, indent=2) + "\n")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
