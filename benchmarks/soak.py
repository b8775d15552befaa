"""Soak: long hopping in place, checked for falls, memory growth, loop closure and drift of the hop statistics.

Default: 10 simulated minutes on the SRB plant with the onboard twin
(`hfa-onboard`, the generated C/C++ HFA) and 1 simulated minute on the
multibody plant with the same controller, indoor scenario (zero velocity
command), its sensing preset, seed 0. Each run keeps every 5th tick (100 Hz:
the apex of a flight is within g dt^2 / 8 = 0.1 mm) and samples the process's
resident memory (RSS, /proc/self/statm) once per simulated second through a
wrapper around the controller, which changes nothing the controller computes.

Per run it reports: fell or not; the RSS growth between the end of the first
simulated minute (half the run if shorter) and the end, and the same minus the bytes of the log rows
kept in that time (what would be a leak); per hop (touchdown to touchdown)
the apex height above the ground and the period, their mean and standard
deviation over the first simulated minute after 3 s of settling from the
initial drop and over the last minute (half of what remains, for shorter
runs), and the drift (last
minus first mean) in units of the pooled standard deviation; on the
multibody plant the largest loop-closure residual. `check(result)` lists the
criteria that failed (no fall; drift of apex and period below one pooled
standard deviation; leak below 20 MB; closure residual below 1e-6 m).

    python benchmarks/soak.py [--minutes-srb 10] [--minutes-multibody 1] [--json benchmarks/results/soak.json]

A reduced version (2 minutes on the SRB plant, 30 s on the multibody plant)
runs in the tests (`tests/test_soak.py`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")

from hopopt.analysis.metrics import flights, hop_touchdowns  # noqa: E402
from hopopt.benchmarking import header_line, machine_block  # noqa: E402
from hopopt.experiment import make_controller  # noqa: E402
from hopopt.params import load  # noqa: E402
from hopopt.sim import simulate  # noqa: E402

LOG_EVERY = 5
LEAK_LIMIT_BYTES = 20e6
SETTLE_S = 3.0  # s: the initial drop and the first hops settle; hop statistics start after it
CLOSURE_LIMIT_M = 1e-6


def _rss_bytes() -> int:
    with open("/proc/self/statm") as stream:
        return int(stream.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _MemorySampler:
    """The controller, unchanged, plus a resident-memory sample every `every` ticks: [(t, rss bytes)]."""

    def __init__(self, inner, every: int = 500):
        self.inner, self.every, self.k = inner, int(every), 0
        self.rate_hz = inner.rate_hz
        self.timing = getattr(inner, "timing", None)
        self.diagnostic_units = getattr(inner, "diagnostic_units", None)
        self.samples: list[tuple[float, int]] = []

    def reset(self, estimate):
        self.inner.reset(estimate)

    def step(self, t, estimate, command):
        if self.k % self.every == 0:
            self.samples.append((t, _rss_bytes()))
        self.k += 1
        return self.inner.step(t, estimate, command)


def _window_stats(values: np.ndarray) -> dict:
    return {"n": int(values.size), "mean": float(np.mean(values)) if values.size else None,
            "std": float(np.std(values, ddof=1)) if values.size > 1 else None}


def _drift(first: dict, last: dict) -> float | None:
    """(last mean - first mean) / pooled standard deviation."""
    if first["std"] is None or last["std"] is None:
        return None
    pooled = math.sqrt(0.5 * (first["std"] ** 2 + last["std"] ** 2))
    return (last["mean"] - first["mean"]) / pooled if pooled > 0 else 0.0


def soak(plant: str = "srb", minutes: float = 10.0, controller: str = "hfa-onboard", seed: int = 0,
         progress: bool = False, params=None) -> dict:
    """One soak run; returns the measured quantities (see the module docstring)."""
    params = load() if params is None else params
    sampler = _MemorySampler(make_controller(controller, params))
    duration = 60.0 * float(minutes)
    result = simulate(params, "indoor", sampler, plant=plant, seed=seed, duration=duration, progress=progress,
                      log_every=LOG_EVERY)
    log = result.log
    t = log["t"]
    ground = log["foot"][:, 2] - log["foot_clearance"]
    apexes, apex_times = [], []
    for t_lo, t_td in flights(log):
        inside = np.flatnonzero((t > t_lo) & (t < t_td))
        if inside.size >= 2:
            j = inside[np.argmax(log["p_z"][inside])]
            apexes.append(float(log["p_z"][j] - ground[j]))
            apex_times.append(float(t[j]))
    apexes, apex_times = np.array(apexes), np.array(apex_times)
    touchdowns = np.array(hop_touchdowns(log))
    periods, period_times = np.diff(touchdowns), touchdowns[1:]
    end = float(result.meta["simulated_s"])
    # Hop statistics from the end of the settling after the initial drop: the first window starts there.
    settle = min(SETTLE_S, end / 4)
    window = min(60.0, (end - settle) / 2)

    def split(values, times):
        first = (times >= settle) & (times < settle + window)
        return _window_stats(values[first]), _window_stats(values[times >= end - window])

    apex_first, apex_last = split(apexes, apex_times)
    period_first, period_last = split(periods, period_times)
    samples = np.array(sampler.samples, dtype=float)
    after_first = samples[samples[:, 0] >= settle + window]  # memory from the end of the first window
    rss_growth = float(after_first[-1, 1] - after_first[0, 1]) if len(after_first) >= 2 else 0.0
    rows_kept = int(np.sum(t >= (after_first[0, 0] if len(after_first) else end)))
    row_bytes = sum(log[name][0].nbytes for name in log.names) if len(log) else 0
    out = {
        "plant": plant, "controller": controller, "seed": seed, "minutes": float(minutes),
        "simulated_s": end, "fell": bool(result.meta["fell"]), "fall_time_s": result.meta["fall_time_s"],
        "hops": int(touchdowns.size), "log_every": LOG_EVERY,
        "rss_first_minute_end_mb": float(after_first[0, 1]) / 1e6 if len(after_first) else None,
        "rss_growth_after_first_minute_mb": rss_growth / 1e6,
        "log_rows_after_first_minute_mb": rows_kept * row_bytes / 1e6,
        "rss_growth_beyond_log_mb": (rss_growth - rows_kept * row_bytes) / 1e6,
        "apex_m": {"first_minute": apex_first, "last_minute": apex_last, "drift_sd": _drift(apex_first, apex_last)},
        "period_s": {"first_minute": period_first, "last_minute": period_last,
                     "drift_sd": _drift(period_first, period_last)},
        "wall_realtime_factor": result.meta["wall_realtime_factor"],
    }  # fmt: skip
    if "closure_residual" in log:
        out["closure_residual_max_m"] = float(np.nanmax(np.abs(log["closure_residual"])))
    return out


def check(result: dict) -> list[str]:
    """The soak criteria that failed (empty: passed)."""
    failed = []
    if result["fell"]:
        failed.append(f"fell at {result['fall_time_s']:.2f} s")
    for key in ("apex_m", "period_s"):
        drift = result[key]["drift_sd"]
        if drift is None or abs(drift) >= 1.0:
            failed.append(f"{key} drift {drift} pooled standard deviations")
    if result["rss_growth_beyond_log_mb"] * 1e6 >= LEAK_LIMIT_BYTES:
        failed.append(f"memory grew {result['rss_growth_beyond_log_mb']:.1f} MB beyond the log")
    if result.get("closure_residual_max_m", 0.0) >= CLOSURE_LIMIT_M:
        failed.append(f"closure residual {result['closure_residual_max_m']:.2e} m")
    return failed


def table(results: list[dict]) -> str:
    lines = ["| plant | minutes | fell | hops | apex first / last (m) | drift (sd) | period first / last (s) | drift (sd) "
             "| RSS growth after min 1 (MB) | of which log (MB) | closure max (m) | realtime |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        a, p = r["apex_m"], r["period_s"]

        def pair(d):
            f, last = d["first_minute"], d["last_minute"]
            if f["mean"] is None or last["mean"] is None:
                return "-"
            return f"{f['mean']:.3f}±{(f['std'] or 0):.3f} / {last['mean']:.3f}±{(last['std'] or 0):.3f}"

        drift = lambda d: "-" if d["drift_sd"] is None else f"{d['drift_sd']:+.2f}"  # noqa: E731
        closure = f"{r['closure_residual_max_m']:.1e}" if "closure_residual_max_m" in r else "-"
        lines.append(f"| {r['plant']} | {r['minutes']:g} | {'yes' if r['fell'] else 'no'} | {r['hops']} | {pair(a)} | "
                     f"{drift(a)} | {pair(p)} | {drift(p)} | {r['rss_growth_after_first_minute_mb']:.1f} | "
                     f"{r['log_rows_after_first_minute_mb']:.1f} | {closure} | {r['wall_realtime_factor']:.1f}x |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes-srb", type=float, default=10.0, help="simulated minutes on the SRB plant (default 10)")
    parser.add_argument("--minutes-multibody", type=float, default=1.0,
                        help="simulated minutes on the multibody plant (default 1; 0 skips it)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    parser.add_argument("--no-progress", action="store_true", help="no progress output")
    args = parser.parse_args(argv)
    machine = machine_block()  # before the runs: the load they start under, the calibration of this machine
    results = []
    for plant, minutes in (("srb", args.minutes_srb), ("multibody", args.minutes_multibody)):
        if minutes > 0:
            results.append(soak(plant, minutes, seed=args.seed, progress=not args.no_progress))
    print(header_line(machine))
    print(table(results))
    for r in results:
        failed = check(r)
        print(f"{r['plant']}: {'passed' if not failed else 'FAILED: ' + '; '.join(failed)}")
    if args.json:
        from hopopt.fileio import write_json_atomically

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomically(Path(args.json), {"results": results, "failed": {r["plant"]: check(r) for r in results},
                                               "machine": machine})
    return 0 if all(not check(r) for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
