"""Comparison of controllers on identical runs: `compare.json`, `compare.md` and overlay figures.

`compare_runs(results_by_controller, out_dir)` takes, for each controller
name, the runs of that controller (one per seed, same scenario, plant and
sensing for every controller; `SimResult`s of `hopopt.sim.simulate`, or
`RunLog`s, or dicts `{"log": RunLog, "summary": dict}`) and writes into
`out_dir`, each file atomically (written beside, then renamed):

* `compare.json`: a list of rows, one per controller, with the keys of
  `ROW_KEYS` (units in the names);
* `compare.md`: the same table in Markdown;
* `attitude.png`, `velocity.png`: roll/pitch and horizontal velocity (with
  the command) over every seed: per controller the median over the seeds as
  a line and their min-max range as a band (`seed_statistics`; a run that
  fell leaves them at its fall, marked x); the stance shading, pushes and
  faults are the reference run's (the first controller's first seed), as
  the legend says; the same units and pixel-column reduction as `run.png`;
* with `keep_logs=True`, `logs/CONTROLLER_seedN/log.npz`: every run's log.

Every number is measured from the logs of these runs (plant truth for the
motion, the controller's own wall-clock time for the compute figures):

* `runs`, `runs_survived` (no fall), `hops` (total over the runs, plant
  touchdowns after a flight, `hopopt.analysis.metrics`), `hops_per_run`;
* `roll_range_deg`, `pitch_range_deg` ([min, max] over all runs),
  `roll_rms_deg`, `pitch_rms_deg` (RMS over every tick of every run);
* `vel_rmse_mps`: RMS of |v_xy - v_xy_des| over every tick;
* `peak_compression_mm`: largest l0 - l in contact over the runs;
* rotor energy: `thrust_impulse_Ns` = integral of sum_i t_i dt (applied
  thrust), and `rotor_induced_energy_J` = integral of sum_i t_i^1.5 /
  sqrt(2 rho_air A) dt, the ideal induced power of momentum theory, with an
  assumed disk radius `rotor_radius_m` (default 0.0635 m, a 5-inch propeller;
  the paper gives none) and rho_air = 1.225 kg/m^3; both are totals over the
  runs divided by the number of runs (per run);
* `leg_work_J`: integral of sum_i max(tau_i qd_i, 0) dt, positive mechanical
  work of the hip motors (applied torque, true joint rate), per run;
* `timing_mode`: the runs' timing mode (`hopopt.timing`; "mixed" if they differ);
* `compute_latency_us_median`, `compute_latency_us_p99`: the tick latency the
  loop used (modeled, or measured in wallclock mode) over every tick;
  `late_ticks` (actuations dropped for arriving at or after the next tick);
* `solve_latency_ms_median`, `solve_latency_ms_p99`: the MPCs' solve
  latencies (`diag_solve_latency_s` where `diag_solved_this_tick`), None for
  a controller without a solve stage; `late_solutions` (solves abandoned at
  their deadline) and `solver_failures` (as `hopopt.analysis.metrics`);
* `fallback_ticks`: ticks that ran a fallback (as `hopopt.analysis.metrics`),
  over all runs;
* measured on the machine that ran the comparison (`wall_` prefix; not used
  by the loop in modeled mode): `wall_compute_us_median`,
  `wall_compute_us_p99` (wall time of the controller's own `step`),
  `wall_deadline_misses` (ticks above the paper's 2 ms period,
  `DEADLINE_US`), `wall_solve_us_median`, `wall_solve_us_p99`;
* compute per tick of each implementation, measured in the same runs: a
  controller with an onboard twin is run with the twin stepped beside it on
  the same ticks (`hopopt.shadow`), so `wall_python_compute_us_*` (the Python
  `step`) and `wall_onboard_compute_us_*` (the C/C++ step's own clock for
  `hfa-onboard` and `mpc-onboard`; for `nmpc-onboard`, whose problem set-up
  stays in Python, its whole `step`) are over the same ticks, with
  `_median`, `_p99` and `_mean` (the mean is the CPU budget: a predictive
  controller's solve ticks and plan ticks differ by 100x);
  `wall_onboard_call_us_median` is the onboard step as called from Python
  (ctypes included); `wall_onboard_speedup` = Python mean / onboard mean;
  `twin_tau_deviation_max_Nm`, `twin_thrust_deviation_max_N`: the largest
  difference between the two implementations' actuation over the runs; the
  `*_implementation` keys name which is which; a controller without a twin
  (or whose twin was not run, `twin_note` says why) has only its own side.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hopopt.analysis.metrics import hop_touchdowns, timing_counts
from hopopt.fileio import write_bytes_atomically
from hopopt.shadow import NATIVE_TIME_KEYS, ONBOARD, twin_of
from hopopt.sim.log import RunLog

__all__ = [
    "compare_runs", "ROW_KEYS", "compute_table", "COMPUTE_TABLE_INTRO", "DEADLINE_US", "row_for_runs", "markdown_table", "seed_statistics", "SeedStatistics",
    "draw_seed_figure", "FIGURE_PANELS",
]  # fmt: skip

DEADLINE_US = 2000.0  # the paper's 500 Hz period
AIR_DENSITY = 1.225  # kg/m^3

ROW_KEYS = (
    "controller", "runs", "runs_survived", "hops", "hops_per_run",
    "roll_range_deg", "pitch_range_deg", "roll_rms_deg", "pitch_rms_deg", "vel_rmse_mps",
    "peak_compression_mm", "thrust_impulse_Ns", "rotor_induced_energy_J", "leg_work_J",
    "timing_mode", "compute_latency_us_median", "compute_latency_us_p99", "late_ticks",
    "solve_latency_ms_median", "solve_latency_ms_p99", "late_solutions", "solver_failures", "fallback_ticks",
    "wall_compute_us_median", "wall_compute_us_p99", "wall_deadline_misses", "wall_solve_us_median", "wall_solve_us_p99",
    "python_implementation", "wall_python_compute_us_median", "wall_python_compute_us_p99", "wall_python_compute_us_mean",
    "onboard_implementation", "wall_onboard_compute_us_median", "wall_onboard_compute_us_p99", "wall_onboard_compute_us_mean",
    "wall_onboard_call_us_median", "wall_onboard_speedup", "twin_tau_deviation_max_Nm", "twin_thrust_deviation_max_N", "twin_note",
    "fall_reasons", "scenario", "plant", "sensing", "seeds",
)  # fmt: skip


def _log_of(run) -> RunLog:
    if isinstance(run, RunLog):
        return run
    if isinstance(run, dict) and isinstance(run.get("log"), RunLog):
        return run["log"]
    log = getattr(run, "log", None)
    if isinstance(log, RunLog):
        return log
    raise TypeError(f"a run must be a SimResult, a RunLog or a dict with a 'log' RunLog (got {type(run).__name__})")


def _integral(t: np.ndarray, y: np.ndarray) -> float:
    """Zero-order-hold integral of per-tick values (the simulator holds each tick's actuation)."""
    if len(t) < 2:
        return 0.0
    dt = np.diff(t)
    dt = np.append(dt, dt[-1])
    return float(np.sum(y * dt))


def _none_if_nan(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def row_for_runs(name: str, logs: list[RunLog], rotor_radius_m: float = 0.0635) -> dict:
    """One row of the comparison from a controller's run logs (see the module docstring)."""
    if not logs:
        raise ValueError(f"controller {name!r}: no runs")
    disk_area = math.pi * rotor_radius_m**2
    roll_all, pitch_all, verr_all, step_all, solve_all, latency_all, solve_latency_all = [], [], [], [], [], [], []
    implementation_all: dict[str, list[np.ndarray]] = {}  # "python" / "onboard" / "call" -> per-run tick times (us)
    deviation: dict[str, float] = {}
    hops = survived = 0
    counts = {"late_ticks": 0, "late_solutions": 0, "solver_failures": 0, "fallback_ticks": 0}
    modes = set()
    compression = -math.inf
    thrust_impulse = induced = leg_work = 0.0
    roll_min = pitch_min = math.inf
    roll_max = pitch_max = -math.inf
    reasons = []
    for log in logs:
        meta = log.meta
        l0 = float(meta.get("l0", math.nan))
        t = log["t"]
        roll = np.degrees(log["roll"])
        pitch = np.degrees(log["pitch"])
        roll_all.append(roll)
        pitch_all.append(pitch)
        if len(t):
            roll_min, roll_max = min(roll_min, roll.min()), max(roll_max, roll.max())
            pitch_min, pitch_max = min(pitch_min, pitch.min()), max(pitch_max, pitch.max())
        verr_all.append(np.linalg.norm(log["v"][:, 0:2] - log["cmd_v_xy"], axis=1))
        sides = _implementation_times(name, log)
        for side, times in sides.items():
            implementation_all.setdefault(side, []).append(times)
        if "diag_wall_python_step_us" in log:  # shadowed: the loop timed both twins; the controller's own step
            step_all.append(sides["call"] if name in ONBOARD else sides["python"])
        else:
            step_all.append(log["wall_controller_step_us"])
        for key in ("diag_twin_tau_deviation", "diag_twin_thrust_deviation"):
            if key in log and len(log):
                deviation[key] = max(deviation.get(key, 0.0), float(np.max(log[key])))
        latency_all.append(log["compute_latency_s"] * 1e6)
        if "diag_solve_latency_s" in log and "diag_solved_this_tick" in log:
            solved = log["diag_solved_this_tick"] > 0
            solve_latency_all.append(log["diag_solve_latency_s"][solved] * 1e3)
            solve_all.append(log["diag_wall_solve_time_us"][solved])
        run_counts = timing_counts(log)
        for key in counts:
            counts[key] += run_counts[key]
        modes.add(meta.get("timing_mode"))
        fell = bool(meta.get("fell", False))
        survived += not fell
        if fell:
            reasons.append(str(meta.get("fall_reason")))
        hops += len(hop_touchdowns(log))
        contact = log["contact_mode"] != 0
        if contact.any() and math.isfinite(l0):
            compression = max(compression, float(np.max(l0 - log["leg_length"][contact])) * 1e3)
        thrust = np.clip(log["thrust_applied"], 0.0, None)
        thrust_impulse += _integral(t, thrust.sum(axis=1))
        induced += _integral(t, (thrust**1.5).sum(axis=1) / math.sqrt(2.0 * AIR_DENSITY * disk_area))
        power = log["tau_applied"] * log["qd"]
        leg_work += _integral(t, np.clip(power, 0.0, None).sum(axis=1))
    n = len(logs)
    roll_cat = np.concatenate(roll_all)
    pitch_cat = np.concatenate(pitch_all)
    verr = np.concatenate(verr_all)
    steps = np.concatenate(step_all)
    solves = np.concatenate(solve_all) if solve_all else np.zeros(0)
    latency = np.concatenate(latency_all)
    solve_latency = np.concatenate(solve_latency_all) if solve_latency_all else np.zeros(0)
    misses = int(np.sum(steps > DEADLINE_US))
    first = logs[0].meta
    implementation = {side: np.concatenate(times) for side, times in implementation_all.items() if len(times) == n}
    python_mean = float(np.mean(implementation["python"])) if implementation.get("python", np.zeros(0)).size else None
    onboard_mean = float(np.mean(implementation["onboard"])) if implementation.get("onboard", np.zeros(0)).size else None
    python_name, onboard_name = _implementation_names(name)
    return {
        "controller": name,
        "runs": n,
        "runs_survived": survived,
        "hops": hops,
        "hops_per_run": hops / n,
        "roll_range_deg": [float(roll_min), float(roll_max)] if roll_cat.size else None,
        "pitch_range_deg": [float(pitch_min), float(pitch_max)] if pitch_cat.size else None,
        "roll_rms_deg": float(np.sqrt(np.mean(roll_cat**2))) if roll_cat.size else None,
        "pitch_rms_deg": float(np.sqrt(np.mean(pitch_cat**2))) if pitch_cat.size else None,
        "vel_rmse_mps": float(np.sqrt(np.mean(verr**2))) if verr.size else None,
        "peak_compression_mm": _none_if_nan(compression) if math.isfinite(compression) else 0.0,
        "thrust_impulse_Ns": thrust_impulse / n,
        "rotor_induced_energy_J": induced / n,
        "rotor_radius_m": rotor_radius_m,
        "leg_work_J": leg_work / n,
        "timing_mode": modes.pop() if len(modes) == 1 else "mixed",
        "compute_latency_us_median": _quantile(latency, 50),
        "compute_latency_us_p99": _quantile(latency, 99),
        "late_ticks": counts["late_ticks"],
        "solve_latency_ms_median": _quantile(solve_latency, 50),
        "solve_latency_ms_p99": _quantile(solve_latency, 99),
        "late_solutions": counts["late_solutions"],
        "solver_failures": counts["solver_failures"],
        "fallback_ticks": counts["fallback_ticks"],
        "wall_compute_us_median": _quantile(steps, 50),
        "wall_compute_us_p99": _quantile(steps, 99),
        "wall_deadline_misses": misses,
        "wall_solve_us_median": _quantile(solves, 50),
        "wall_solve_us_p99": _quantile(solves, 99),
        "python_implementation": python_name if "python" in implementation else None,
        "wall_python_compute_us_median": _quantile(implementation.get("python", np.zeros(0)), 50),
        "wall_python_compute_us_p99": _quantile(implementation.get("python", np.zeros(0)), 99),
        "wall_python_compute_us_mean": python_mean,
        "onboard_implementation": onboard_name if "onboard" in implementation else None,
        "wall_onboard_compute_us_median": _quantile(implementation.get("onboard", np.zeros(0)), 50),
        "wall_onboard_compute_us_p99": _quantile(implementation.get("onboard", np.zeros(0)), 99),
        "wall_onboard_compute_us_mean": onboard_mean,
        "wall_onboard_call_us_median": _quantile(implementation.get("call", np.zeros(0)), 50),
        "wall_onboard_speedup": python_mean / onboard_mean if python_mean is not None and onboard_mean else None,
        "twin_tau_deviation_max_Nm": deviation.get("diag_twin_tau_deviation"),
        "twin_thrust_deviation_max_N": deviation.get("diag_twin_thrust_deviation"),
        "twin_note": None,
        "fall_reasons": reasons,
        "scenario": first.get("scenario"),
        "plant": first.get("plant"),
        "sensing": first.get("sensing"),
        "seeds": [log.meta.get("seed") for log in logs],
    }


def _implementation_names(name: str) -> tuple[str, str | None]:
    """(Python name, onboard name) of a controller and its twin (`hopopt.shadow.TWINS`); an import path or nmpc-full has no onboard name."""
    if name in ONBOARD:
        return twin_of(name), name
    return name, twin_of(name)


def _implementation_times(name: str, log: RunLog) -> dict[str, np.ndarray]:
    """Per-tick compute (us) of each implementation in one run: "python", "onboard", "call" (see the module docstring).

    A shadowed run (`hopopt.shadow`) has both sides; otherwise the
    controller's own side only: a Python controller's `step`, an onboard
    one's native clock (and its `step` as the call).
    """
    if "diag_wall_python_step_us" in log:
        return {"python": log["diag_wall_python_step_us"], "onboard": log["diag_wall_onboard_step_us"],
                "call": log["diag_wall_onboard_call_us"]}  # fmt: skip
    step = log["wall_controller_step_us"]
    if name in ONBOARD:
        native = f"diag_{NATIVE_TIME_KEYS[name]}" if name in NATIVE_TIME_KEYS else None
        return {"onboard": log[native] if native and native in log else step, "call": step}
    return {"python": step}


def _quantile(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def _fmt(value, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v, digits) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(rows: list[dict]) -> str:
    """The comparison as a Markdown table (one row per controller)."""
    columns = [
        ("controller", "controller", 0), ("survived", "runs_survived", 0), ("runs", "runs", 0), ("hops", "hops", 0),
        ("roll range (deg)", "roll_range_deg", 1), ("roll RMS (deg)", "roll_rms_deg", 2),
        ("pitch range (deg)", "pitch_range_deg", 1), ("pitch RMS (deg)", "pitch_rms_deg", 2),
        ("vel RMSE (m/s)", "vel_rmse_mps", 3), ("peak compr. (mm)", "peak_compression_mm", 1),
        ("thrust impulse / run (N s)", "thrust_impulse_Ns", 1), ("rotor induced energy / run (J)", "rotor_induced_energy_J", 1),
        ("leg work / run (J)", "leg_work_J", 1), ("tick latency median (us)", "compute_latency_us_median", 0),
        ("tick latency p99 (us)", "compute_latency_us_p99", 0), ("solve latency median (ms)", "solve_latency_ms_median", 2),
        ("solve latency p99 (ms)", "solve_latency_ms_p99", 2), ("late solutions", "late_solutions", 0),
        ("solver failures", "solver_failures", 0), ("fallback ticks", "fallback_ticks", 0), ("timing", "timing_mode", 0),
        ("wall compute median (us)", "wall_compute_us_median", 0),
    ]  # fmt: skip
    lines = ["| " + " | ".join(c[0] for c in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row.get(key), digits) for _, key, digits in columns) + " |")
    return "\n".join(lines) + "\n"


COMPUTE_TABLE_INTRO = (
    "## Compute per tick: Python and onboard, measured in the same runs\n\n"
    "Wall-clock time on the machine that ran this comparison, per control tick. A controller with an onboard twin "
    "was run with the twin stepped beside it on the same ticks and the same inputs (`hopopt.shadow`: the named "
    "controller drives the plant, the twin's output is only compared), so both columns are over the same ticks, "
    "under the same load. *Python*: the Python controller's `step` (CasADi calls and ProxSuite through their Python "
    "bindings). *Onboard*: the generated C/C++ step on its own clock (`hfa_step`, `mpc_step`, no ctypes); for "
    "`nmpc-onboard` only the RTI step is C and the problem set-up stays Python, so its column is its whole `step`. "
    "*Call*: the onboard step as called from Python (ctypes and the diagnostics included). The mean is the CPU "
    "budget per tick (a predictive controller's solve ticks cost ~100x its other ticks, which the median hides); "
    "speedup = Python mean / onboard mean. Max deviation: the largest difference between the two implementations' "
    "torques (N m) and thrusts (N) over the runs.\n\n"
)


def compute_table(rows: list[dict], intro: bool = True) -> str:
    """The compute-per-tick table of compare.md (Python beside onboard, one row per controller).

    intro: start with its heading and explanation (`COMPUTE_TABLE_INTRO`);
    a report of several comparisons gives it once.
    """
    columns = [
        ("controller", "controller", 0), ("Python", "python_implementation", 0),
        ("Python median (us)", "wall_python_compute_us_median", 1), ("Python p99 (us)", "wall_python_compute_us_p99", 1),
        ("Python mean (us)", "wall_python_compute_us_mean", 1), ("onboard", "onboard_implementation", 0),
        ("onboard median (us)", "wall_onboard_compute_us_median", 1), ("onboard p99 (us)", "wall_onboard_compute_us_p99", 1),
        ("onboard mean (us)", "wall_onboard_compute_us_mean", 1), ("call median (us)", "wall_onboard_call_us_median", 1),
        ("speedup (mean)", "wall_onboard_speedup", 1), ("max dev. torque (N m)", "twin_tau_deviation_max_Nm", -1),
        ("max dev. thrust (N)", "twin_thrust_deviation_max_N", -1),
    ]  # fmt: skip
    lines = ([COMPUTE_TABLE_INTRO.rstrip("\n") + "\n"] if intro else []) + [
        "| " + " | ".join(c[0] for c in columns) + " |", "|" + "---|" * len(columns)]  # fmt: skip
    for row in rows:
        cells = [f"{row[key]:.1e}" if digits < 0 and row.get(key) is not None else _fmt(row.get(key), max(digits, 0))
                 for _, key, digits in columns]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    notes = [f"* {row['controller']}: {row['twin_note']}" for row in rows if row.get("twin_note")]
    return "\n".join(lines) + "\n" + ("\n" + "\n".join(notes) + "\n" if notes else "")


def seed_statistics(logs: list[RunLog], values) -> SeedStatistics:
    """Median, min and max over the runs of `values(log)` (per-tick (n,) arrays) on the longest run's tick times.

    A run contributes up to its last tick (a run that fell leaves the
    statistics there); `alive` counts the runs at each grid time. The runs of
    one controller tick at the same rate, so every value is a logged one
    (np.interp at the ticks themselves).
    """
    if not logs:
        raise ValueError("seed_statistics needs at least one run")
    grid = np.asarray(max(logs, key=len)["t"], dtype=float)
    stack = np.full((len(logs), grid.size), np.nan)
    for k, log in enumerate(logs):
        t = np.asarray(log["t"], dtype=float)
        y = np.asarray(values(log), dtype=float)
        if y.shape != t.shape:
            raise ValueError(f"values(log) must be one number per tick (got shape {y.shape} for {t.size} ticks)")
        if t.size:
            stack[k] = np.interp(grid, t, y, left=np.nan, right=np.nan)
    alive = np.isfinite(stack).sum(axis=0)
    some = alive > 0
    median = np.full(grid.size, np.nan)
    lo = np.full(grid.size, np.nan)
    hi = np.full(grid.size, np.nan)
    if some.any():
        part = stack[:, some]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            median[some] = np.nanmedian(part, axis=0)
            lo[some] = np.nanmin(part, axis=0)
            hi[some] = np.nanmax(part, axis=0)
    return SeedStatistics(t=grid, median=median, lo=lo, hi=hi, alive=alive)


@dataclass(frozen=True)
class SeedStatistics:
    """Per tick of the longest run: t (s), median, lo (min), hi (max) over the runs still running, alive (count)."""

    t: np.ndarray
    median: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    alive: np.ndarray


FIGURE_PANELS = {  # figure -> [(label, values(log), command(log) or None)]
    "attitude": [
        ("roll [deg]", lambda log: np.degrees(log["roll"]), None),
        ("pitch [deg]", lambda log: np.degrees(log["pitch"]), None),
    ],
    "velocity": [
        ("v_x [m/s]", lambda log: log["v_x"], lambda log: log["cmd_v_x"]),
        ("v_y [m/s]", lambda log: log["v_y"], lambda log: log["cmd_v_y"]),
    ],
}


def draw_seed_figure(logs_by_name: dict[str, list[RunLog]], figure_name: str):
    """One of the comparison figures (`FIGURE_PANELS`: "attitude" or "velocity") as a `matplotlib.figure.Figure`.

    Per controller the median over the seeds (line) and their min-max
    (band), both through the pixel-column reduction of `run.png`. Stance
    shading, pushes and faults are those of the reference run, the first
    controller's first run (seeds and controllers hop at different times, so
    one run's stance is shown, and labelled as such); x marks each run's fall
    at its time, in its controller's colour.
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from hopopt.analysis.run_figures import (
        AXES_LEFT, STANCE_COLOR, _draw_marks, _legend, _shade, _stance_spans, decimate_minmax, pixel_columns,
        pixel_envelope, run_marks,
    )  # fmt: skip

    if figure_name not in FIGURE_PANELS:
        raise ValueError(f"figure_name must be one of {', '.join(FIGURE_PANELS)} (got {figure_name!r})")
    if not logs_by_name or not all(logs_by_name.values()):
        raise ValueError("logs_by_name must map each controller to at least one run")
    reference_name = next(iter(logs_by_name))
    reference = logs_by_name[reference_name][0]
    every = [log for logs in logs_by_name.values() for log in logs if len(log)]
    if not every:
        raise ValueError("every run is empty: nothing to draw")
    t_start = min(float(log["t"][0]) for log in every)
    t_end = max(float(log["t"][-1]) for log in every)
    if t_end <= t_start:
        t_end = t_start + 1e-3
    x_range = (t_start, t_end)
    spans = _stance_spans(reference["t"], reference["contact_mode"] != 0) if len(reference) else []
    marks = [m for m in run_marks(reference.meta) if m.kind != "fall"]
    seeds = [log.meta.get("seed") for log in logs_by_name[reference_name]]
    first = reference.meta
    width, right = 10.0, 0.76
    n_columns = pixel_columns(width, AXES_LEFT, right)
    rows = FIGURE_PANELS[figure_name]
    figure = Figure(figsize=(width, 5.8))
    axes = figure.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    figure.subplots_adjust(left=AXES_LEFT, right=right, bottom=0.13, top=0.92, hspace=0.18)
    for ax, (label, values, command) in zip(axes, rows):
        for k, (name, logs) in enumerate(logs_by_name.items()):
            color = f"C{k % 10}"
            stats = seed_statistics(logs, values)
            lo = pixel_envelope(stats.t, stats.lo, n_columns, x_range).sampled()
            hi = pixel_envelope(stats.t, stats.hi, n_columns, x_range).sampled()
            ax.fill_between(lo.x, lo.lo, hi.hi, step="mid", color=color, alpha=0.2, lw=0, gid=f"range:{name}")
            td, yd = decimate_minmax(stats.t, stats.median, n_columns, x_range)
            ax.plot(td, yd, color=color, lw=1.0, label=f"{name}: median over {len(logs)} seeds", gid=f"median:{name}")
            for log in logs:
                if log.meta.get("fell") and log.meta.get("fall_time_s") is not None:
                    ax.plot([log.meta["fall_time_s"]], [0.04], marker="x", ms=6, mew=1.5, color=color,
                            transform=ax.get_xaxis_transform(), clip_on=False, gid=f"fall:{name}")  # fmt: skip
        if command is not None:
            longest = max(every, key=len)  # the command of the longest run (a run that fell stops early)
            td, yd = decimate_minmax(longest["t"], command(longest), n_columns, x_range)
            ax.plot(td, yd, "k--", lw=0.9, label="command", gid="command")
        _shade(ax, spans, STANCE_COLOR, 0.6, zorder=0.4, gid="stance")
        _draw_marks(ax, marks, t_end, top=ax is axes[0])
        ax.set_ylabel(label)
        ax.set_xlim(t_start, t_end)
        ax.grid(alpha=0.25, lw=0.5)
        ax.tick_params(labelsize=7)
    handles, labels = axes[0].get_legend_handles_labels()
    handles.append(Patch(facecolor="C0", alpha=0.2))
    labels.append("band: min-max over seeds\n(controller's colour)")
    handles.append(Patch(facecolor=STANCE_COLOR, alpha=0.6))
    labels.append(f"stance of {reference_name},\nseed {seeds[0]} (plant contact)")
    if any(log.meta.get("fell") for log in every):
        handles.append(Line2D([], [], color="0.3", marker="x", ls="none", mew=1.5))
        labels.append("fall of one run")
        figure.text(AXES_LEFT, 0.015, "A run that fell (x) leaves the median and the band at its last tick; "
                    "the runs still running make them.", fontsize=7)  # fmt: skip
    if marks:
        handles.append(Patch(facecolor="tab:orange", alpha=0.28))
        labels.append(f"pushes/faults of {reference_name},\nseed {seeds[0]}")
    _legend(axes[0], handles, labels)
    axes[-1].set_xlabel("time [s]")
    figure.suptitle(
        f"{figure_name}: {first.get('scenario')} / {first.get('plant')} plant / {first.get('sensing')} sensing / "
        f"seeds {seeds}: median and range over seeds", fontsize=10, parse_math=False,
    )  # fmt: skip
    return figure


def _seed_figures(logs_by_name: dict[str, list[RunLog]], out_dir: Path) -> list[Path]:
    """Write attitude.png and velocity.png (`draw_seed_figure`) into out_dir, each atomically."""
    from hopopt.analysis.run_figures import PNG_DPI, _save, announce_if_slow

    paths = []
    with announce_if_slow(", ".join(f"{name}.png" for name in FIGURE_PANELS) + f" into {out_dir}"):
        for figure_name in FIGURE_PANELS:
            path = out_dir / f"{figure_name}.png"
            _save(draw_seed_figure(logs_by_name, figure_name), path, dpi=PNG_DPI)
            paths.append(path)
    return paths


def _log_folder_name(name: str, seed, index: int) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "controller"
    return f"{safe}_seed{seed if seed is not None else index}"


def _keep_logs(logs_by_name: dict[str, list[RunLog]], out_dir: Path) -> dict[str, list[str]]:
    """Save every run's log as out_dir/logs/CONTROLLER_seedN/log.npz; return the paths relative to out_dir."""
    used: set[str] = set()
    kept: dict[str, list[str]] = {}
    for name, logs in logs_by_name.items():
        kept[name] = []
        for index, log in enumerate(logs):
            folder = _log_folder_name(name, log.meta.get("seed"), index)
            base, n = folder, 2
            while folder in used:  # two names that sanitize alike ("a:b", "a_b")
                folder, n = f"{base}_{n}", n + 1
            used.add(folder)
            path = log.save(out_dir / "logs" / folder / "log.npz")
            kept[name].append(str(path.relative_to(out_dir)))
    return kept


def compare_runs(
    results_by_controller: dict, out_dir: str | Path, rotor_radius_m: float = 0.0635, keep_logs: bool = False,
    twin_notes: dict | None = None,
) -> list[dict]:
    """Write compare.json, compare.md, attitude.png and velocity.png into out_dir; return the rows.

    keep_logs: also save every run's log as out_dir/logs/CONTROLLER_seedN/log.npz
    (each row then lists them under "logs", relative to out_dir).
    twin_notes: {controller: why its twin was not run beside it, or None}
    (`hopopt.experiment.compare`), copied into the rows' `twin_note`.

    results_by_controller: {controller name: [run, ...]} in the order the
    table should list them; every run of every controller must share the
    scenario, plant and sensing (checked), and each controller must have the
    same seeds (checked), so the comparison is on identical conditions.
    """
    if not isinstance(results_by_controller, dict) or not results_by_controller:
        raise ValueError("results_by_controller must be a non-empty dict {controller name: [runs]}")
    if not (isinstance(rotor_radius_m, (int, float)) and math.isfinite(rotor_radius_m) and rotor_radius_m > 0):
        raise ValueError(f"rotor_radius_m must be a positive number (got {rotor_radius_m!r})")
    logs_by_name: dict[str, list[RunLog]] = {}
    for name, runs in results_by_controller.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"controller names must be non-empty strings (got {name!r})")
        if isinstance(runs, (RunLog, dict)) or not hasattr(runs, "__iter__"):
            raise TypeError(f"controller {name!r}: expected a list of runs (got {type(runs).__name__})")
        logs = [_log_of(run) for run in runs]
        if not logs:
            raise ValueError(f"controller {name!r}: no runs")
        logs_by_name[name] = logs
    reference = None
    for name, logs in logs_by_name.items():
        for log in logs:
            key = tuple(log.meta.get(k) for k in ("scenario", "plant", "sensing"))
            if reference is None:
                reference = key
            elif key != reference:
                raise ValueError(
                    f"controller {name!r}: run (scenario, plant, sensing) = {key} differs from {reference}; "
                    "compare identical conditions only"
                )
    seeds = {name: sorted(log.meta.get("seed") for log in logs) for name, logs in logs_by_name.items()}
    if len({tuple(s) for s in seeds.values()}) > 1:
        raise ValueError(f"controllers were run on different seeds: {seeds}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not isinstance(keep_logs, bool):
        raise ValueError(f"keep_logs must be True or False (got {keep_logs!r})")
    rows = [row_for_runs(name, logs, rotor_radius_m) for name, logs in logs_by_name.items()]
    for row in rows:
        row["twin_note"] = (twin_notes or {}).get(row["controller"])
    if keep_logs:
        kept = _keep_logs(logs_by_name, out)
        for row in rows:
            row["logs"] = kept[row["controller"]]
    write_bytes_atomically(out / "compare.json", (json.dumps(rows, indent=2) + "\n").encode())
    header = (
        f"# Controller comparison: {reference[0]} / {reference[1]} plant / {reference[2]} sensing, "
        f"seeds {seeds[next(iter(seeds))]}\n\n"
        "Every figure is measured in these runs (`hopopt.analysis.compare`). Rotor energy: thrust impulse and the "
        f"ideal induced energy of momentum theory with an assumed {rotor_radius_m} m disk radius. Timing: the tick and "
        "solve latencies the loop used (`hopopt.timing`: seeded draws of each controller's latency model in modeled "
        "mode, so the table is the same on any machine; measured in wallclock mode); fallback ticks ran a fallback "
        "(a failed or late solve, a stance tick before the touchdown plan arrived, a late tick). The wall compute "
        "column is the controller's own `step` measured on the machine that ran this, for information.\n\n"
    )
    text = header + markdown_table(rows) + "\n" + compute_table(rows)
    write_bytes_atomically(out / "compare.md", text.encode())
    _seed_figures(logs_by_name, out)
    return rows
