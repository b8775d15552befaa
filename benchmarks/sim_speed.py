"""Real-time factor of the simulator on a scenario (default `indoor`): SRB + Python HFA, SRB + onboard twin, multibody, compiled loop.

Targets (the simulator issue): at least 5x on the SRB plant with the Python
HFA, 20x on the SRB plant with the onboard twin (the generated C HFA) in the
loop, 5x on the multibody plant (issue 13; 1x before its compiled step),
100x for `srb_compiled`, the SRB plant with the onboard twin on
`engine="compiled"` (issue 13 item 4; median of at least 5 runs), whose
per-tick cost is also broken down (one extra profiled run, HOPOPT_PROFILE_LOOP=1:
plant Functions, integrator and events, estimator, hfa_step, the rest of the C++
tick, the Python hand-over per block, the log's assembly). The real-time factor is simulated time over
the wall time of the sampled-data loop and the log's assembly (plant and
controller construction excluded; a warm-up run builds and caches the
compiled functions first). A run that falls ends early; its factor is over
the time it simulated, and the table says so. Not a test: nothing is asserted.

    python benchmarks/sim_speed.py [--scenario indoor] [--runs 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")

from hopopt.benchmarking import header_line, machine_block  # noqa: E402
from hopopt.params import load  # noqa: E402
from hopopt.sim import simulate  # noqa: E402

TARGETS = {"srb": 5.0, "srb_onboard": 20.0, "multibody": 5.0, "srb_compiled": 100.0}
MIN_RUNS = {"srb_compiled": 5}  # the issue asks the median of 5 runs


def _controller(kind: str, params):
    if kind in ("srb_onboard", "srb_compiled"):
        from hopopt.codegen.onboard import OnboardHFAController

        return OnboardHFAController(params)
    from hopopt.hfa import HFAController

    return HFAController(params)


def breakdown(scenario: str, params, duration: float | None) -> dict:
    """Per-tick wall time (us) of the compiled loop by part, from one profiled run (HOPOPT_PROFILE_LOOP=1)."""
    os.environ["HOPOPT_PROFILE_LOOP"] = "1"
    try:
        result = simulate(params, scenario, _controller("srb_compiled", params), duration=duration, progress=False, engine="compiled")
    finally:
        del os.environ["HOPOPT_PROFILE_LOOP"]
    prof, ticks = result.meta["compiled_profile"], result.meta["ticks"]
    us = lambda s: 1e6 * s / ticks  # noqa: E731
    parts = {
        "plant_us": us(prof["plant_s"]),
        "integrator_events_us": us(prof["integrator_s"]),
        "estimator_us": us(prof["estimator_s"]),
        "hfa_step_us": us(prof["hfa_step_s"]),
        "rest_of_tick_us": us(prof["rest_of_tick_s"]),
        "handover_us": us(prof["handover_s"]),
        "log_assembly_us": us(result.meta["wall_loop_time_s"] - prof["compiled_total_s"] - prof["handover_s"]),
    }
    parts["total_us"] = us(result.meta["wall_loop_time_s"])
    parts["profiled_realtime_factor"] = float(result.meta["wall_realtime_factor"])
    return parts


def measure(kind: str, scenario: str, runs: int, params, duration: float | None) -> dict:
    plant = "multibody" if kind == "multibody" else "srb"
    engine = "compiled" if kind == "srb_compiled" else "python"
    runs = max(runs, MIN_RUNS.get(kind, 1))
    simulate(params, scenario, _controller(kind, params), plant=plant, duration=0.1, progress=False, engine=engine)  # warm-up
    factors, simulated, fell, step_us = [], [], [], []
    for _ in range(runs):
        result = simulate(params, scenario, _controller(kind, params), plant=plant, duration=duration, progress=False, engine=engine)
        factors.append(float(result.meta["wall_realtime_factor"]))
        simulated.append(float(result.meta["simulated_s"]))
        fell.append(result.meta["fall_time_s"])
        step_us.append(float(np.median(result.log["wall_controller_step_us"])))
    out = {
        "plant": plant,
        "engine": engine,
        "controller": "onboard twin (C)" if kind in ("srb_onboard", "srb_compiled") else "Python HFA",
        "realtime_factor_median": statistics.median(factors),
        "realtime_factors": factors,
        "simulated_s": simulated,
        "fall_time_s": fell,
        "controller_step_us_median": statistics.median(step_us),
        "target": TARGETS[kind],
    }
    if kind == "srb_compiled":
        out["per_tick_us"] = breakdown(scenario, params, duration)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="indoor", help="packaged scenario name or TOML path (default: indoor)")
    parser.add_argument("--runs", type=int, default=3, help="timed runs per configuration (default: 3)")
    parser.add_argument("--duration", type=float, default=None, help="override the scenario duration, s")
    parser.add_argument("--only", choices=sorted(TARGETS), action="append", help="measure only these configurations")
    parser.add_argument("--json", default=None, help="also write the results as JSON to this path")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    machine = machine_block()  # before the runs: the load they start under, the calibration of this machine
    params = load()
    results = {}
    for kind in args.only or list(TARGETS):
        results[kind] = measure(kind, args.scenario, args.runs, params, args.duration)
    header = f"{'configuration':<14} {'controller':<18} {'RTF median':>10} {'target':>7} {'runs':>22} {'simulated s':>12} {'ctrl us':>8}  note"
    print(f"# {args.scenario}, {args.runs} runs each, {platform.processor() or platform.machine()}, {os.cpu_count()} cpus")
    print(header_line(machine))
    print(header)
    print("-" * len(header))
    for kind, r in results.items():
        runs = ", ".join(f"{f:.1f}" for f in r["realtime_factors"])
        falls = [t for t in r["fall_time_s"] if t is not None]
        note = f"fell at {falls[0]:.2f} s" if falls else ""
        met = "ok" if r["realtime_factor_median"] >= r["target"] else "BELOW TARGET"
        print(
            f"{kind:<14} {r['controller']:<18} {r['realtime_factor_median']:>10.2f} {r['target']:>6.0f}x {runs:>22} "
            f"{statistics.median(r['simulated_s']):>12.2f} {r['controller_step_us_median']:>8.0f}  {met} {note}"
        )
    if "srb_compiled" in results:
        parts = results["srb_compiled"]["per_tick_us"]
        print("\nsrb_compiled per tick (us, one profiled run; profiling adds clock reads):")
        for name, value in parts.items():
            print(f"  {name:<26} {value:8.2f}" if name.endswith("_us") else f"  {name:<26} {value:8.1f}")
    if args.json:
        payload = dict(results)
        payload["_meta"] = {
            "scenario": args.scenario,
            "runs": args.runs,
            "python": sys.version.split()[0],
            "machine": platform.platform(),
            "cpus": os.cpu_count(),
        }
        payload["machine"] = machine
        with open(args.json, "w") as stream:
            json.dump(payload, stream, indent=2)
            stream.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
