"""Timing of the HFA controller step and of its two QP solves (not a test; prints a table, optionally writes JSON).

The controller runs on a scripted hopping trace (kinematics, not physics): a
sine compression of the leg in stance with the foot offset and the trunk
rocking in roll and pitch (0.10 and 0.07 rad), the leg held at l0 + 1 mm in flight, a constant
forward velocity command. This exercises both phases, the touchdown/liftoff
transitions, friction- and torque-limited stance QPs and saturated rotors,
with the warm starts a real run sees.

Measured (wall clock, `time.perf_counter`):

* `python_step_us`: one `HFAController.step()` call, as the simulator sees it;
* `stance_qp_us`: ProxSuite update + solve of the stance QP, ticks where it ran;
* `propeller_qp_us`: the same for the propeller QP;
* `onboard_step_us`: the generated C/C++ step, null until it exists.

Each as `median` and `p99` (us). Usage:

    python benchmarks/hfa_step.py [--duration 20] [--json results.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from hopopt import params as hopopt_params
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


def run(duration: float, warmup: float) -> dict:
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
            stance_qp_us.append(d["stance_qp_time_us"])
        if d["propeller_qp_status"] in (QPStatus.SOLVED, QPStatus.FAILED):
            propeller_qp_us.append(d["propeller_qp_time_us"])
    stance_statuses = np.array(stance_statuses)
    return {
        "python_step_us": stats(step_us),
        "python_step_stance_us": stats(stance_step_us),
        "python_step_flight_us": stats(flight_step_us),
        "stance_qp_us": stats(stance_qp_us),
        "propeller_qp_us": stats(propeller_qp_us),
        "onboard_step_us": None,
        "meta": {
            "ticks": len(step_us),
            "stance_ticks": int(stance_statuses.size),
            "stance_qp_solved_fraction": float(np.mean(stance_statuses == QPStatus.SOLVED)) if stance_statuses.size else None,
            "machine": platform.machine(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "target_python_step_median_us": 250.0,
            "control_period_us": 1e6 / params.hfa.rate_hz,
        },
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of scripted hopping timed (default 20)")
    parser.add_argument("--warmup", type=float, default=1.0, help="seconds run before timing starts (default 1)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the results as JSON")
    args = parser.parse_args(argv)
    if not (args.duration > 0 and args.warmup >= 0):
        parser.error("--duration must be positive and --warmup non-negative")
    results = run(args.duration, args.warmup)
    rows = [
        ("python step (all ticks)", results["python_step_us"]),
        ("python step (stance)", results["python_step_stance_us"]),
        ("python step (flight)", results["python_step_flight_us"]),
        ("stance QP update+solve", results["stance_qp_us"]),
        ("propeller QP update+solve", results["propeller_qp_us"]),
    ]
    print(f"{'quantity':<28}{'median us':>12}{'p99 us':>12}{'n':>8}")
    for name, row in rows:
        median = "-" if row["median"] is None else f"{row['median']:.1f}"
        p99 = "-" if row["p99"] is None else f"{row['p99']:.1f}"
        print(f"{name:<28}{median:>12}{p99:>12}{row['n']:>8}")
    print(f"{'onboard step':<28}{'n/a':>12}{'n/a':>12}{'-':>8}")
    meta = results["meta"]
    print(f"stance ticks with a solved QP: {meta['stance_qp_solved_fraction']:.2f}; {meta['cpu_count']} CPUs, {meta['machine']}, Python {meta['python']}")
    if args.json is not None:
        public = {key: results[key] for key in ("python_step_us", "stance_qp_us", "propeller_qp_us", "onboard_step_us")}
        public = {k: (None if v is None else {"median": v["median"], "p99": v["p99"]}) for k, v in public.items()}
        public["meta"] = meta
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(public, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
