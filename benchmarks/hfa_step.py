"""Timing of the HFA controller step and of its two QP solves (not a test; prints a table, optionally writes JSON).

The controller runs on a scripted hopping trace (kinematics, not physics): a
sine compression of the leg in stance with the foot offset and the trunk
rocking in roll and pitch (0.10 and 0.07 rad), the leg held at l0 + 1 mm in flight, a constant
forward velocity command. This exercises both phases, the touchdown/liftoff
transitions, friction- and torque-limited stance QPs and saturated rotors,
with the warm starts a real run sees.

Measured (wall clock, `time.perf_counter`):

* `python_step_us`: one `HFAController.step()` call, as the simulator sees it;
* `stance_qp_us`: ProxSuite update + solve + polish + disk finish of the stance QP, ticks where it ran;
* `propeller_qp_us`: the same for the propeller QP;
* `onboard_step_us`: the generated C/C++ `hfa_step` (`hopopt.codegen`) on
  the same trace, default build (the exact small QP solvers,
  `runtime/hfa_disk_qp.hpp` and `hfa_small_qp.hpp`), timed inside the
  library (steady_clock around the whole step, as `wall_step_time_us`
  reports it) while called through ctypes;
* `onboard_proxsuite_step_us`: the same for the `HFA_SOLVER=proxsuite` build
  (ProxSuite + polish + disk finish, the Python controller's sequence),
  measured in the same run right after the default build
  (`onboard_proxsuite_replay_step_us`, extra: by the C++ driver; the ratio of
  the medians is `meta.onboard_speedup_vs_proxsuite`);
* `onboard_replay_step_us` (extra): the same step timed by the standalone
  C++ driver `hfa_replay` (a plain C++ loop over the recorded inputs, no
  Python in between; 3 passes);
* `onboard_call_us` (extra): one ctypes `hfa_step` call as Python sees it;
* `onboard_stance_qp_us`, `onboard_propeller_qp_us` (extra): update + solve
  of each QP inside the onboard step, ticks where it ran.

Each as `median` and `p99` (us). The onboard libraries are built on first
use (a few seconds for the default build, about 30 s for the proxsuite one)
into `--build-dir` (the proxsuite build into `DIR-proxsuite`), or the per-user
cache of `hopopt.codegen.OnboardHFAController`. Usage:

    python benchmarks/hfa_step.py [--duration 20] [--json results.json] [--build-dir DIR] [--no-onboard]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from hopopt import params as hopopt_params
from hopopt.benchmarking import header_line, machine_block
from hopopt.codegen import OnboardHFA, OnboardHFAController
from hopopt.codegen.onboard import inputs_record, write_inputs_file
from hopopt.hfa import HFAController, Phase, QPStatus
from hopopt.interface import Command, StateEstimate
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.models.so3 import rpy_to_R


def hop_trace(params, leg: Leg3RSR, duration: float, seed: int = 0) -> list[tuple[float, StateEstimate]]:
    """Scripted estimates at the controller rate.

    Stance 0.10 s with a 67 mm sine compression (the paper's peak), so the
    touchdown speed (2.1 m/s) matches the 0.2 m drop from h_des to l0; flight
    0.42 s, the matching ballistic time.
    """
    dt = 1.0 / params.hfa.rate_hz
    l0 = params.robot.l0
    stance, flight, depth = 0.10, 0.42, 0.067
    period = stance + flight
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(-0.04, 0.04, (int(duration / period) + 2, 2))  # foot offset of each stance
    trace = []
    for k in range(int(round(duration / dt))):
        t = k * dt
        hop, phase_time = divmod(t, period)
        rpy = [0.10 * math.sin(2 * math.pi * t / 0.7), 0.07 * math.cos(2 * math.pi * t / 0.9), 0.3 * t]
        R = rpy_to_R(rpy)
        omega = np.array([0.10 * 2 * math.pi / 0.7 * math.cos(2 * math.pi * t / 0.7), -0.07 * 2 * math.pi / 0.9 * math.sin(2 * math.pi * t / 0.9), 0.3])
        if phase_time < stance:
            z = l0 - depth * math.sin(math.pi * phase_time / stance)
            vz = -depth * math.pi / stance * math.cos(math.pi * phase_time / stance)
            dx, dy = offsets[int(hop)]
            p_foot = R.T @ np.array([dx, dy, -z])
        else:
            vz = 9.81 * flight / 2 - 9.81 * (phase_time - stance)
            p_foot = np.array([0.0, 0.0, -(l0 + 0.001)])
        estimate = StateEstimate(
            p=np.array([0.5 * t, 0.0, 0.45]), v=np.array([0.5, 0.1 * math.sin(t), vz]), R=R, omega=omega, q=leg.ik(p_foot), qd=np.zeros(3)
        )
        trace.append((t, estimate))
    return trace


def stats(samples) -> dict:
    samples = np.asarray(samples, dtype=float)
    if samples.size == 0:
        return {"median": None, "p99": None, "n": 0}
    return {"median": float(np.median(samples)), "p99": float(np.percentile(samples, 99)), "n": int(samples.size)}


def _replay_stats(replay: Path, records, repeat: int = 3) -> dict:
    """Median / p99 of hfa_step measured by the standalone C++ driver over `records`."""
    with tempfile.TemporaryDirectory(prefix="hfa_bench_") as tmp:
        source = Path(tmp) / "inputs.bin"
        write_inputs_file(source, records)
        result = subprocess.run([str(replay), str(source), "-", "--repeat", str(repeat)], capture_output=True, text=True, check=True)
    values = dict(item.split("=") for item in result.stdout.split())
    if int(values["step_allocations"]) != 0:
        raise RuntimeError(f"hfa_replay counted heap allocations during steps: {result.stdout}")
    return {"median": float(values["median_us"]), "p99": float(values["p99_us"]), "n": int(values["steps"])}


def run_onboard(params, trace, command, n_warm: int, build_dir, solver: str = "exact") -> dict:
    """Time the built hfa_step of the `solver` build on the same trace (see the module docstring)."""
    controller = OnboardHFAController(params, build_dir=build_dir, solver=solver)  # builds on first use
    onboard = OnboardHFA(controller.library_path)
    records = [inputs_record(t, estimate, command) for t, estimate in trace]
    inside_us, call_us, stance_us, propeller_us = [], [], [], []
    ran = (int(QPStatus.SOLVED), int(QPStatus.FAILED))
    for k, record in enumerate(records):
        start = time.perf_counter()
        _, out = onboard.step(record)
        elapsed = (time.perf_counter() - start) * 1e6
        if k >= n_warm:
            inside_us.append(out.wall_step_time_us)
            call_us.append(elapsed)
            if out.stance_qp_status in ran:
                stance_us.append(out.wall_stance_qp_time_us)
            if out.propeller_qp_status in ran:
                propeller_us.append(out.wall_propeller_qp_time_us)
    replay = controller.library_path.parent / "hfa_replay"
    replay_stats = _replay_stats(replay, records[n_warm:]) if replay.is_file() else {"median": None, "p99": None, "n": 0}
    memory = onboard.memory_stats()
    return {
        "step_us": stats(inside_us),
        "replay_step_us": replay_stats,
        "call_us": stats(call_us),
        "stance_qp_us": stats(stance_us),
        "propeller_qp_us": stats(propeller_us),
        "library": str(controller.library_path),
        "arena_high_water_bytes": int(memory.arena_high_water_bytes),
        "heap_fallbacks": int(memory.heap_fallbacks),
    }


def run(duration: float, warmup: float, onboard: bool = True, build_dir=None) -> dict:
    params = hopopt_params.load()
    leg = Leg3RSR(params)
    controller = HFAController(params)
    command = Command(v_xy_des=np.array([0.5, 0.0]))
    trace = hop_trace(params, leg, duration + warmup)
    n_warm = int(round(warmup * params.hfa.rate_hz))
    step_us, stance_step_us, flight_step_us, stance_qp_us, propeller_qp_us = [], [], [], [], []
    stance_statuses = []
    for k, (t, estimate) in enumerate(trace):
        start = time.perf_counter()
        actuation = controller.step(t, estimate, command)
        elapsed = (time.perf_counter() - start) * 1e6
        if k < n_warm:
            continue
        d = actuation.diagnostics
        step_us.append(elapsed)
        (stance_step_us if d["phase"] == Phase.STANCE else flight_step_us).append(elapsed)
        if d["phase"] == Phase.STANCE:
            stance_statuses.append(d["stance_qp_status"])
        if d["stance_qp_status"] in (QPStatus.SOLVED, QPStatus.FAILED):
            stance_qp_us.append(d["wall_stance_qp_time_us"])
        if d["propeller_qp_status"] in (QPStatus.SOLVED, QPStatus.FAILED):
            propeller_qp_us.append(d["wall_propeller_qp_time_us"])
    stance_statuses = np.array(stance_statuses)
    exact = run_onboard(params, trace, command, n_warm, build_dir) if onboard else {}
    proxsuite_dir = None if build_dir is None else Path(f"{build_dir}-proxsuite")
    reference = run_onboard(params, trace, command, n_warm, proxsuite_dir, "proxsuite") if onboard else {}
    speedup = None
    if exact and reference and exact["step_us"]["median"]:
        speedup = reference["step_us"]["median"] / exact["step_us"]["median"]
    return {
        "python_step_us": stats(step_us),
        "python_step_stance_us": stats(stance_step_us),
        "python_step_flight_us": stats(flight_step_us),
        "stance_qp_us": stats(stance_qp_us),
        "propeller_qp_us": stats(propeller_qp_us),
        "onboard_step_us": exact.get("step_us"),
        "onboard_replay_step_us": exact.get("replay_step_us"),
        "onboard_call_us": exact.get("call_us"),
        "onboard_stance_qp_us": exact.get("stance_qp_us"),
        "onboard_propeller_qp_us": exact.get("propeller_qp_us"),
        "onboard_proxsuite_step_us": reference.get("step_us"),
        "onboard_proxsuite_replay_step_us": reference.get("replay_step_us"),
        "onboard_proxsuite_stance_qp_us": reference.get("stance_qp_us"),
        "onboard_proxsuite_propeller_qp_us": reference.get("propeller_qp_us"),
        "meta": {
            "ticks": len(step_us),
            "stance_ticks": int(stance_statuses.size),
            "stance_qp_solved_fraction": float(np.mean(stance_statuses == QPStatus.SOLVED)) if stance_statuses.size else None,
            "machine": platform.machine(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "target_python_step_median_us": 250.0,
            "target_onboard_step_median_us": 2.0,
            "target_onboard_step_p99_us": 6.0,
            "target_onboard_speedup_vs_proxsuite": 3.0,
            "onboard_speedup_vs_proxsuite": speedup,
            "onboard_library": exact.get("library"),
            "onboard_arena_high_water_bytes": exact.get("arena_high_water_bytes"),
            "onboard_heap_fallbacks": exact.get("heap_fallbacks"),
            "onboard_proxsuite_library": reference.get("library"),
            "onboard_proxsuite_arena_high_water_bytes": reference.get("arena_high_water_bytes"),
            "onboard_proxsuite_heap_fallbacks": reference.get("heap_fallbacks"),
            "control_period_us": 1e6 / params.hfa.rate_hz,
        },
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of scripted hopping timed (default 20)")
    parser.add_argument("--warmup", type=float, default=1.0, help="seconds run before timing starts (default 1)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the results as JSON")
    parser.add_argument("--build-dir", type=Path, default=None, metavar="DIR", help="onboard build folder (default: the per-user cache)")
    parser.add_argument("--no-onboard", action="store_true", help="skip the onboard step (no compiler needed)")
    args = parser.parse_args(argv)
    if not (args.duration > 0 and args.warmup >= 0):
        parser.error("--duration must be positive and --warmup non-negative")
    machine = machine_block()  # before the run: the load it starts under, the calibration of this machine
    results = run(args.duration, args.warmup, onboard=not args.no_onboard, build_dir=args.build_dir)
    rows = [
        ("python step (all ticks)", results["python_step_us"]),
        ("python step (stance)", results["python_step_stance_us"]),
        ("python step (flight)", results["python_step_flight_us"]),
        ("stance QP update+solve", results["stance_qp_us"]),
        ("propeller QP update+solve", results["propeller_qp_us"]),
    ]
    print(header_line(machine))
    print(f"{'quantity':<28}{'median us':>12}{'p99 us':>12}{'n':>8}")
    for name, row in rows:
        median = "-" if row["median"] is None else f"{row['median']:.1f}"
        p99 = "-" if row["p99"] is None else f"{row['p99']:.1f}"
        print(f"{name:<28}{median:>12}{p99:>12}{row['n']:>8}")
    onboard_rows = [
        ("onboard step (in library)", results["onboard_step_us"]),
        ("onboard step (C++ driver)", results["onboard_replay_step_us"]),
        ("onboard ctypes call", results["onboard_call_us"]),
        ("onboard stance QP", results["onboard_stance_qp_us"]),
        ("onboard propeller QP", results["onboard_propeller_qp_us"]),
        ("proxsuite build step", results["onboard_proxsuite_step_us"]),
        ("proxsuite build (driver)", results["onboard_proxsuite_replay_step_us"]),
        ("proxsuite build stance QP", results["onboard_proxsuite_stance_qp_us"]),
        ("proxsuite build prop. QP", results["onboard_proxsuite_propeller_qp_us"]),
    ]
    for name, row in onboard_rows:
        if row is None or row["median"] is None:
            print(f"{name:<28}{'n/a':>12}{'n/a':>12}{'-':>8}")
        else:
            print(f"{name:<28}{row['median']:>12.1f}{row['p99']:>12.1f}{row['n']:>8}")
    meta = results["meta"]
    print(f"stance ticks with a solved QP: {meta['stance_qp_solved_fraction']:.2f}; {meta['cpu_count']} CPUs, {meta['machine']}, Python {meta['python']}")
    if meta["onboard_speedup_vs_proxsuite"] is not None:
        print(f"onboard step: {meta['onboard_speedup_vs_proxsuite']:.1f}x faster than the proxsuite build (medians; target >= 3x)")
    if args.json is not None:
        keys = (
            "python_step_us", "stance_qp_us", "propeller_qp_us", "onboard_step_us",
            "onboard_replay_step_us", "onboard_call_us", "onboard_stance_qp_us", "onboard_propeller_qp_us",
            "onboard_proxsuite_step_us", "onboard_proxsuite_replay_step_us",
        )
        public = {key: results[key] for key in keys}
        public = {k: (None if v is None else {"median": v["median"], "p99": v["p99"]}) for k, v in public.items()}
        public["meta"] = meta
        public["machine"] = machine
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(public, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
