"""Summary metrics of one simulated run (`summarize`), from its `RunLog` only.

Every number is computed from the plant's true state and events in the log
(the hidden truth, not the estimate), except the controller timing and the
`wall_` quantities. `DEFINITIONS` gives each key a one-line definition with
its unit; `save_run` writes it into `summary.json` as its "definitions" block
(it is not part of `summarize`'s dict, so the sweep's rows stay numbers).

Hops and touchdown events: `events["touchdown"]` counts every touchdown event
of the plant, `hops` only those that end a flight of at least `MIN_FLIGHT`
(20 ms; the first touchdown of a run always counts). The others are
`re_contacts`: `same_instant` ones (a touchdown at the very instant of a
liftoff: the integrator's event cascade when the foot leaves the ground with
its height guard on the boundary, liftoff/touchdown alternating until the
Zeno guard ends it with a `zeno` event) and `bounce` ones (a flight of
0 < dt < 20 ms, the foot rebounding off the ground after an impact). So
`events["touchdown"] = hops + re_contacts["same_instant"] + re_contacts["bounce"]`.

Measured wall-clock quantities, which differ from machine to machine and run
to run (everything else is a function of the run's inputs and seed), carry a
`wall_` prefix. `wall_realtime_factor` is the simulated time over the whole
run's wall time `wall_run_time_s` (for `hopopt run`: from the start of
`experiment.run`, controller build, simulation, log and figures; a log
summarized on its own has only the `simulate` call, `wall_run_time_basis`
says which); `wall_loop_realtime_factor` is the simulated time over the
sampled-data loop alone (what `wall_realtime_factor` was before).
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from hopopt.sim.log import RunLog

__all__ = [
    "summarize", "timing_counts", "hop_touchdowns", "touchdown_kinds", "flights", "MIN_FLIGHT", "SUMMARY_KEYS",
    "DEFINITIONS", "definitions_for",
]  # fmt: skip

MIN_FLIGHT = 0.02  # s

SUMMARY_KEYS = (
    "scenario", "controller", "plant", "sensing", "seed", "duration_s", "hops", "fell", "fall_time_s",
    "roll_range_deg", "pitch_range_deg", "roll_std_deg", "pitch_std_deg", "peak_compression_mm",
    "apex_height_mean_m", "hop_period_mean_s", "vel_rmse_mps", "timing_mode", "compute_latency_ms",
    "solver_failures", "late_solutions", "late_ticks", "fallback_ticks", "fallback_fraction",
    "events", "re_contacts", "wall_controller_step_us", "wall_time_s", "wall_loop_time_s", "wall_run_time_s",
    "wall_run_time_basis", "wall_realtime_factor", "wall_loop_realtime_factor",
)  # fmt: skip

# One line per summary key (nested keys as "key.sub"), with the unit in brackets.
DEFINITIONS = {
    "scenario": "scenario name (packaged, or the stem of a TOML path) [-]",
    "controller": "controller as named on the command line (built-in name or package.module:factory) [-]",
    "controller_class": "Python class of the controller object [-]",
    "plant": "plant model that simulated the robot: srb or multibody [-]",
    "sensing": "sensing preset (ideal: true state; realistic: noise, bias and latency) [-]",
    "seed": "seed of every random stream of the run (terrain, sensors, latency, wind, compute) [-]",
    "duration_s": "simulated time, up to the fall if the robot fell [s]",
    "requested_duration_s": "simulated time asked for (the scenario's or --duration) [s]",
    "propellers_enabled": "false for a leg-only run (rotors held at zero thrust) [-]",
    "log_every": "the log keeps every N-th control tick; the per-tick metrics still see every tick (meta tick_statistics) [ticks]",
    "interrupted": "the run was stopped by a signal; the metrics cover the ticks up to duration_s [-]",
    "interrupt_signal": "the signal that stopped the run (SIGINT, SIGTERM), null if it ran to the end [-]",
    "hops": f"plant touchdowns ending a flight of at least {MIN_FLIGHT * 1e3:.0f} ms, plus the run's first touchdown [count]",
    "re_contacts.same_instant": "touchdown events at the instant of a liftoff (event cascade at liftoff, ended by a zeno event); not hops [count]",
    "re_contacts.bounce": f"touchdown events after a flight shorter than {MIN_FLIGHT * 1e3:.0f} ms (rebound after an impact); not hops [count]",
    "fell": "the run ended in a fall: trunk or a rotor on the ground, |roll| or |pitch| above 60 deg, or the plant out of its domain (e.g. the leg out of its workspace) [-]",
    "fall_time_s": "simulated time of the fall, null without one [s]",
    "fall_reason": "what the fall detector saw, null without a fall [-]",
    "roll_range_deg": "[min, max] of the true roll (ZYX) over every tick [deg]",
    "pitch_range_deg": "[min, max] of the true pitch (ZYX) over every tick [deg]",
    "roll_std_deg": "standard deviation of the true roll over every tick [deg]",
    "pitch_std_deg": "standard deviation of the true pitch over every tick [deg]",
    "peak_compression_mm": "largest l0 - l over the ticks in contact, l = ||p_foot|| (CoM to foot) [mm]",
    "apex_height_mean_m": "mean over complete flights of the highest CoM height above the ground under the foot [m]",
    "hop_period_mean_s": "mean time between successive hops' touchdowns [s]",
    "vel_rmse_mps.x": "RMS over every tick of v_x - v_x,des (true velocity, world frame) [m/s]",
    "vel_rmse_mps.y": "RMS over every tick of v_y - v_y,des (true velocity, world frame) [m/s]",
    "timing_mode": "modeled (latencies drawn from the run's seed, reproducible) or wallclock (measured on this machine) [-]",
    "compute_latency_ms.median": "median of the tick latency the loop used (controller compute delay) [ms]",
    "compute_latency_ms.p99": "99th percentile of the tick latency the loop used [ms]",
    "solver_failures": "solves that failed (diag_solver_failed; the HFA: ticks whose QP failed and used its fallback) [count]",
    "late_solutions": "solves abandoned at their deadline (diag_late_solution) [count]",
    "late_ticks": "ticks whose actuation arrived at or after the next tick and was dropped [count]",
    "fallback_ticks": "ticks that ran a fallback: diag_fallback, diag_fault (the HFA's safe actuation) or a late tick [count]",
    "fallback_fraction": "fallback_ticks over all ticks [-]",
    "events": "count of every plant event by name: touchdown and liftoff (every contact change, re-contacts included), slip and stick (stick-slip transitions in stance), zeno (event cascades or bursts the integrator cut short) [count]",
    "stance_fraction": "fraction of the ticks with the plant's foot in contact [-]",
    "yaw_drift_deg": "true yaw at the last tick minus at the first (yaw is not controlled) [deg]",
    "max_horizontal_speed_mps": "largest |v_xy| of the true CoM velocity over every tick [m/s]",
    "wall_controller_step_us.median": "median wall time of controller.step on this machine [us]",
    "wall_controller_step_us.p99": "99th percentile wall time of controller.step on this machine [us]",
    "wall_time_s": "wall time of the simulate() call: setup, sampled-data loop, log assembly [s]",
    "wall_loop_time_s": "wall time of the sampled-data loop and the log's assembly alone [s]",
    "wall_run_time_s": "wall time of the whole run: from the start of experiment.run (controller build, simulation, log, figures) to the summary; the simulate() call if the run was not timed (see wall_run_time_basis) [s]",
    "wall_run_time_basis": "what wall_run_time_s covers: experiment.run (the whole run) or simulate (a log summarized on its own) [-]",
    "wall_realtime_factor": "duration_s over wall_run_time_s: simulated seconds per wall second of the whole run [-]",
    "wall_loop_realtime_factor": "duration_s over wall_loop_time_s: simulated seconds per wall second of the loop alone [-]",
}  # fmt: skip


def definitions_for(summary: dict) -> dict:
    """The `DEFINITIONS` of the keys present in `summary` (nested keys as "key.sub"), in the summary's order."""
    out = {}
    for key, value in summary.items():
        if isinstance(value, dict) and key != "events":
            subs = [f"{key}.{sub}" for sub in value]
            if all(sub in DEFINITIONS for sub in subs):
                out.update({sub: DEFINITIONS[sub] for sub in subs})
                continue
        if key in DEFINITIONS:
            out[key] = DEFINITIONS[key]
    return out


def _finite_or_none(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _ratio(simulated_s: float, wall_s: float | None) -> float | None:
    return simulated_s / wall_s if wall_s is not None and wall_s > 0 else None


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


def touchdown_kinds(log: RunLog, min_flight: float = MIN_FLIGHT) -> list[tuple[float, str]]:
    """(time s, kind) of every touchdown event: "hop", "same_instant" or "bounce" (module docstring).

    A hop ends a flight of at least `min_flight` (the run's first touchdown is
    one too); "same_instant": the flight before it lasted 0 s (a touchdown at
    the instant of a liftoff); "bounce": 0 < flight < `min_flight`.
    """
    if not (isinstance(min_flight, (int, float)) and math.isfinite(min_flight) and min_flight >= 0):
        raise ValueError(f"min_flight must be a non-negative number of seconds (got {min_flight!r})")
    kinds = []
    last_liftoff = None
    for event in log.events:
        if event.name == "liftoff":
            last_liftoff = event.t
        elif event.name == "touchdown":
            if last_liftoff is None:
                # No flight before it: the first contact of the run, else a repeat without a liftoff (counted as a bounce).
                kinds.append((event.t, "hop" if not kinds else "bounce"))
            else:
                flight = event.t - last_liftoff
                kinds.append((event.t, "hop" if flight >= min_flight else ("same_instant" if flight <= 0.0 else "bounce")))
            last_liftoff = None
    return kinds


def hop_touchdowns(log: RunLog, min_flight: float = MIN_FLIGHT) -> list[float]:
    """Touchdown times (s) that end a flight of at least `min_flight` (the first touchdown counts)."""
    return [t for t, kind in touchdown_kinds(log, min_flight) if kind == "hop"]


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


def summarize(log: RunLog, params, extra: dict | None = None, run_wall_time_s: float | None = None) -> dict:
    """The summary dict of a run (keys `SUMMARY_KEYS` plus a few more); JSON-serializable.

    params: the `Params` of the run (for l0); extra: entries merged in last;
    run_wall_time_s: wall time of the whole run (s), when the caller timed it
    (`experiment.run`); else the `simulate` call's (`wall_run_time_basis`).
    """
    if run_wall_time_s is not None and not (
        isinstance(run_wall_time_s, (int, float)) and math.isfinite(run_wall_time_s) and run_wall_time_s >= 0
    ):
        raise ValueError(f"run_wall_time_s must be a non-negative number of seconds or None (got {run_wall_time_s!r})")
    meta = log.meta
    t = log["t"]
    l0 = params.robot.l0
    roll = np.degrees(log["roll"])
    pitch = np.degrees(log["pitch"])
    contact = log["contact_mode"] != 0
    leg_length = log["leg_length"]
    compression = (l0 - leg_length[contact]) * 1e3
    kinds = touchdown_kinds(log)
    touchdowns = [t_td for t_td, kind in kinds if kind == "hop"]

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
    kind_counts = Counter(kind for _, kind in kinds)
    simulated_s = float(meta.get("simulated_s", t[-1] if len(t) else 0.0))
    simulate_wall = _finite_or_none(meta.get("wall_time_s", math.nan))
    loop_wall = _finite_or_none(meta.get("wall_loop_time_s", math.nan))
    run_wall = float(run_wall_time_s) if run_wall_time_s is not None else simulate_wall
    summary = {
        "scenario": meta.get("scenario"),
        "controller": meta.get("controller"),
        "plant": meta.get("plant"),
        "sensing": meta.get("sensing"),
        "seed": meta.get("seed"),
        "duration_s": simulated_s,
        "requested_duration_s": meta.get("duration_s"),
        "propellers_enabled": meta.get("propellers_enabled"),
        "log_every": int(meta.get("log_every", 1)),
        "interrupted": bool(meta.get("interrupted", False)),
        "interrupt_signal": meta.get("interrupt_signal"),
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
        "re_contacts": {"same_instant": kind_counts["same_instant"], "bounce": kind_counts["bounce"]},
        "stance_fraction": float(contact.mean()) if len(t) else None,
        "yaw_drift_deg": float(np.degrees(log["yaw"][-1] - log["yaw"][0])) if len(t) else None,
        "max_horizontal_speed_mps": float(np.max(np.linalg.norm(log["v"][:, 0:2], axis=1))) if len(t) else None,
        "wall_controller_step_us": {
            "median": float(np.median(step_us)) if n else None,
            "p99": float(np.percentile(step_us, 99)) if n else None,
        },
        "wall_time_s": simulate_wall,
        "wall_loop_time_s": loop_wall,
        "wall_run_time_s": run_wall,
        "wall_run_time_basis": "experiment.run" if run_wall_time_s is not None else "simulate",
        "wall_realtime_factor": _ratio(simulated_s, run_wall),
        "wall_loop_realtime_factor": _ratio(simulated_s, loop_wall)
        if loop_wall is not None
        else _finite_or_none(meta.get("wall_realtime_factor", math.nan)),  # an older log: the loop's factor
    }
    # A log that kept every N-th tick (simulate(log_every=N)): the per-tick metrics the loop accumulated over every tick.
    summary.update({k: v for k, v in meta.get("tick_statistics", {}).items() if k in summary})
    summary["log_every"] = int(meta.get("log_every", 1))
    for key in ("interrupted", "interrupt_signal"):
        if key in meta:
            summary[key] = meta[key]
    # A log that keeps every N-th tick (simulate(log_every=N)): the simulator's statistics saw every tick.
    statistics = meta.get("tick_statistics") or {}
    summary.update({key: value for key, value in statistics.items() if key in summary})
    if extra:
        summary.update(extra)
    return summary
