"""Summary metrics of one simulated run (`summarize`), from its `RunLog` only.

Every number is computed from the plant's true state and events in the log
(the hidden truth, not the estimate), except the controller timing. Definitions:

* `hops`: plant touchdowns after a flight of at least `MIN_FLIGHT` (a foot
  that bounces off the ground within 20 ms is one touchdown, not several);
* `fell`, `fall_time_s`, `fall_reason`: from the run (trunk or a rotor on the
  ground, or |roll| or |pitch| above 60 deg; the run stops there);
* `roll_range_deg`, `pitch_range_deg` ([min, max]), `roll_std_deg`,
  `pitch_std_deg`: over every logged tick;
* `peak_compression_mm`: largest l0 - l while the plant is in contact,
  l = ||p_foot|| (CoM to foot);
* `apex_height_mean_m`: mean over complete flights of the CoM's highest point
  above the ground under the foot;
* `hop_period_mean_s`: mean time between successive hops' touchdowns;
* `vel_rmse_mps`: RMS of v - v_des in x and y over every tick;
* `timing_mode`: "modeled" (compute latencies drawn from the run's seed) or
  "wallclock" (measured on the machine that ran it; `hopopt.timing`);
* `compute_latency_ms`: median and 99th percentile of the tick latency the
  loop used (modeled, or measured in wallclock mode);
* `solver_failures`: solves that failed (`diag_solver_failed`; for a
  controller without that key, e.g. the HFA, ticks whose `diag_fallback`
  says a QP failed and its documented fallback was used);
* `late_solutions`: solves abandoned at their deadline (`diag_late_solution`);
* `late_ticks`: ticks whose actuation arrived at or after the next tick and
  was dropped (`late_tick`);
* `fallback_ticks`: ticks that ran a fallback: `diag_fallback`, `diag_fault`
  (the HFA's safe actuation) or a late tick; `fallback_fraction` of all ticks;
* `events`: count of every plant event by name.

Measured wall-clock quantities, which differ from machine to machine and run
to run (everything else is a function of the run's inputs and seed), carry a
`wall_` prefix: `wall_controller_step_us` (median and 99th percentile of the
wall time of `controller.step`), `wall_time_s`, `wall_realtime_factor`.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from hopopt.sim.log import RunLog

__all__ = ["summarize", "timing_counts", "hop_touchdowns", "flights", "MIN_FLIGHT", "SUMMARY_KEYS"]

MIN_FLIGHT = 0.02  # s

SUMMARY_KEYS = (
    "scenario", "controller", "plant", "sensing", "seed", "duration_s", "hops", "fell", "fall_time_s",
    "roll_range_deg", "pitch_range_deg", "roll_std_deg", "pitch_std_deg", "peak_compression_mm",
    "apex_height_mean_m", "hop_period_mean_s", "vel_rmse_mps", "timing_mode", "compute_latency_ms",
    "solver_failures", "late_solutions", "late_ticks", "fallback_ticks", "fallback_fraction",
    "events", "wall_controller_step_us", "wall_time_s", "wall_realtime_factor",
)  # fmt: skip


def _finite_or_none(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def flights(log: RunLog) -> list[tuple[float, float]]:
    """(liftoff time, next touchdown time) of every complete flight, s (from the plant's events)."""
    out = []
    last_liftoff = None
    for event in log.events:
        if event.name == "liftoff":
            last_liftoff = event.t
        elif event.name == "touchdown" and last_liftoff is not None:
            out.append((last_liftoff, event.t))
            last_liftoff = None
    return out


def hop_touchdowns(log: RunLog, min_flight: float = MIN_FLIGHT) -> list[float]:
    """Touchdown times (s) that end a flight of at least `min_flight` (the first touchdown counts)."""
    times = []
    last_liftoff = None
    for event in log.events:
        if event.name == "liftoff":
            last_liftoff = event.t
        elif event.name == "touchdown":
            if last_liftoff is None and not times:
                times.append(event.t)
            elif last_liftoff is not None and event.t - last_liftoff >= min_flight:
                times.append(event.t)
            last_liftoff = None
    return times


def timing_counts(log: RunLog) -> dict:
    """`solver_failures`, `late_solutions`, `late_ticks`, `fallback_ticks` and `fallback_fraction` of a run (module docstring)."""
    late_tick = log["late_tick"].astype(bool)
    fallback_tick = late_tick.copy()
    for key in ("diag_fallback", "diag_fault"):
        if key in log:
            fallback_tick |= log[key] > 0
    failed_key = "diag_solver_failed" if "diag_solver_failed" in log else "diag_fallback"
    return {
        "solver_failures": int(np.sum(log[failed_key] > 0)) if failed_key in log else 0,
        "late_solutions": int(np.sum(log["diag_late_solution"] > 0)) if "diag_late_solution" in log else 0,
        "late_ticks": int(late_tick.sum()),
        "fallback_ticks": int(fallback_tick.sum()),
        "fallback_fraction": float(fallback_tick.mean()) if late_tick.size else 0.0,
    }


def summarize(log: RunLog, params, extra: dict | None = None) -> dict:
    """The summary dict of a run (keys `SUMMARY_KEYS` plus a few more); JSON-serializable.

    params: the `Params` of the run (for l0); extra: entries merged in last.
    """
    meta = log.meta
    t = log["t"]
    l0 = params.robot.l0
    roll = np.degrees(log["roll"])
    pitch = np.degrees(log["pitch"])
    contact = log["contact_mode"] != 0
    leg_length = log["leg_length"]
    compression = (l0 - leg_length[contact]) * 1e3
    touchdowns = hop_touchdowns(log)

    apexes = []
    ground_under_foot = log["foot"][:, 2] - log["foot_clearance"]
    for t_lo, t_td in flights(log):
        inside = (t > t_lo) & (t < t_td)
        if inside.sum() >= 2:
            k = np.flatnonzero(inside)
            j = k[np.argmax(log["p_z"][k])]
            apexes.append(float(log["p_z"][j] - ground_under_foot[j]))

    v_err = log["v"][:, 0:2] - log["cmd_v_xy"]
    step_us = log["wall_controller_step_us"]
    latency_ms = log["compute_latency_s"] * 1e3
    n = len(t)
    counts = Counter(e.name for e in log.events)
    summary = {
        "scenario": meta.get("scenario"),
        "controller": meta.get("controller"),
        "plant": meta.get("plant"),
        "sensing": meta.get("sensing"),
        "seed": meta.get("seed"),
        "duration_s": float(meta.get("simulated_s", t[-1] if len(t) else 0.0)),
        "requested_duration_s": meta.get("duration_s"),
        "propellers_enabled": meta.get("propellers_enabled"),
        "hops": len(touchdowns),
        "fell": bool(meta.get("fell", False)),
        "fall_time_s": meta.get("fall_time_s"),
        "fall_reason": meta.get("fall_reason"),
        "roll_range_deg": [float(roll.min()), float(roll.max())] if len(t) else None,
        "pitch_range_deg": [float(pitch.min()), float(pitch.max())] if len(t) else None,
        "roll_std_deg": float(np.std(roll)) if len(t) else None,
        "pitch_std_deg": float(np.std(pitch)) if len(t) else None,
        "peak_compression_mm": float(compression.max()) if compression.size else 0.0,
        "apex_height_mean_m": float(np.mean(apexes)) if apexes else None,
        "hop_period_mean_s": float(np.mean(np.diff(touchdowns))) if len(touchdowns) >= 2 else None,
        "vel_rmse_mps": {
            "x": float(np.sqrt(np.mean(v_err[:, 0] ** 2))) if len(t) else None,
            "y": float(np.sqrt(np.mean(v_err[:, 1] ** 2))) if len(t) else None,
        },
        "timing_mode": meta.get("timing_mode"),
        "compute_latency_ms": {
            "median": float(np.median(latency_ms)) if n else None,
            "p99": float(np.percentile(latency_ms, 99)) if n else None,
        },
        **timing_counts(log),
        "events": dict(sorted(counts.items())),
        "stance_fraction": float(contact.mean()) if len(t) else None,
        "yaw_drift_deg": float(np.degrees(log["yaw"][-1] - log["yaw"][0])) if len(t) else None,
        "max_horizontal_speed_mps": float(np.max(np.linalg.norm(log["v"][:, 0:2], axis=1))) if len(t) else None,
        "wall_controller_step_us": {
            "median": float(np.median(step_us)) if n else None,
            "p99": float(np.percentile(step_us, 99)) if n else None,
        },
        "wall_time_s": _finite_or_none(meta.get("wall_time_s", math.nan)),
        "wall_realtime_factor": _finite_or_none(meta.get("wall_realtime_factor", math.nan)),
    }
    if extra:
        summary.update(extra)
    return summary
