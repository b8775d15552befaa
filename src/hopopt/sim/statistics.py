"""Per-tick statistics of a run, accumulated block by block: the summary's metrics without keeping every tick.

`TickStatistics(l0)` takes the named signals of consecutive blocks of ticks
(`update(signals, events)`, the same signal names as the run log) and the
plant's events so far, and returns the per-tick metrics of the summary
(`to_dict()`: ranges, standard deviations, peak compression, apex heights,
velocity RMS error, latency quantiles, fallback counts). The simulator
feeds it every tick when the log keeps only every N-th one
(`simulate(..., log_every=N)`), so those metrics still see every tick;
`hopopt.analysis.metrics.summarize` computes the same from a full log (the
two agree to rounding on a run logged at every tick, as tested).

Quantiles (`compute_latency_ms`, `wall_controller_step_us`) come from a
log-spaced histogram of 1e-3 relative bin width between 1 ns and 1000 s,
with the exact minimum and maximum kept: within 0.1 % of the exact order
statistic (exact when every value is the same).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["TickStatistics", "StreamingMoments", "LogHistogram"]


class StreamingMoments:
    """Count, mean, M2 (sum of squared deviations), min and max of a stream of arrays (Chan et al. merge)."""

    def __init__(self):
        self.n, self.mean, self.m2 = 0, 0.0, 0.0
        self.min, self.max = math.inf, -math.inf

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=float).ravel()
        if x.size == 0:
            return
        n_b, mean_b = x.size, float(np.mean(x))
        m2_b = float(np.sum((x - mean_b) ** 2))
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean += delta * n_b / n
        self.m2 += m2_b + delta * delta * self.n * n_b / n
        self.n = n
        self.min, self.max = min(self.min, float(np.min(x))), max(self.max, float(np.max(x)))

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / self.n) if self.n else math.nan  # population std, as np.std


class LogHistogram:
    """Counts in log-spaced bins (relative width `resolution`) over [lo, hi], plus the exact min, max and zeros."""

    def __init__(self, lo: float = 1e-9, hi: float = 1e3, resolution: float = 1e-3):
        self.lo, self.hi = float(lo), float(hi)
        self.step = math.log1p(resolution)
        self.n_bins = int(math.ceil(math.log(self.hi / self.lo) / self.step)) + 1
        self.counts = np.zeros(self.n_bins, dtype=np.int64)
        self.n_zero = 0
        self.n = 0
        self.min, self.max = math.inf, -math.inf

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=float).ravel()
        x = x[np.isfinite(x)]
        if x.size == 0:
            return
        self.n += x.size
        self.min, self.max = min(self.min, float(x.min())), max(self.max, float(x.max()))
        positive = x[x > 0]
        self.n_zero += x.size - positive.size
        index = np.floor(np.log(np.clip(positive, self.lo, self.hi) / self.lo) / self.step).astype(np.int64)
        np.add.at(self.counts, np.minimum(index, self.n_bins - 1), 1)

    def quantile(self, q: float) -> float | None:
        """The q-quantile (0..1): the value of rank q (n - 1), as numpy's linear percentile at bin resolution."""
        if self.n == 0:
            return None
        if self.min == self.max:
            return self.min
        rank = q * (self.n - 1)
        if rank < self.n_zero:
            return 0.0
        cumulative = self.n_zero + np.cumsum(self.counts)
        k = int(np.searchsorted(cumulative, rank, side="right"))
        value = self.lo * math.exp((k + 0.5) * self.step)  # the bin's geometric centre
        return min(max(value, self.min), self.max)


class TickStatistics:
    """The summary's per-tick metrics from consecutive blocks of signals (see the module docstring).

    l0: the nominal leg length, m (compression is l0 - ||p_foot|| in contact).
    """

    def __init__(self, l0: float):
        self.l0 = float(l0)
        self.roll, self.pitch = StreamingMoments(), StreamingMoments()
        self.n = 0
        self.n_contact = 0
        self.peak_compression_mm = -math.inf  # 0 when the foot never touched
        self.v_err_sq = np.zeros(2)
        self.max_horizontal_speed = -math.inf
        self.yaw_first = self.yaw_last = None
        self.latency_ms, self.step_us = LogHistogram(1e-9, 1e6), LogHistogram(1e-6, 1e9)
        self.late_ticks = self.fallback_ticks = self.solver_failures = self.late_solutions = 0
        # Apex of each complete flight: the CoM's highest tick strictly between liftoff and touchdown.
        self.apexes: list[float] = []
        self._flight = None  # [t_liftoff, best p_z, apex at best, ticks inside] of the flight in progress
        self._next_event = 0

    def update(self, signals: dict, events: list) -> None:
        """Add a block of ticks (signals by log name, first axis = tick); events: every plant event so far, in time order."""
        t = np.asarray(signals["t"], dtype=float)
        if t.size == 0:
            return
        self.n += t.size
        self.roll.update(np.degrees(signals["roll"]))
        self.pitch.update(np.degrees(signals["pitch"]))
        contact = np.asarray(signals["contact_mode"]) != 0
        self.n_contact += int(contact.sum())
        if contact.any():
            compression = (self.l0 - np.asarray(signals["leg_length"])[contact]) * 1e3
            self.peak_compression_mm = max(self.peak_compression_mm, float(compression.max()))
        v = np.asarray(signals["v"])
        v_err = v[:, 0:2] - np.asarray(signals["cmd_v_xy"])
        self.v_err_sq += np.sum(v_err**2, axis=0)
        self.max_horizontal_speed = max(self.max_horizontal_speed, float(np.max(np.linalg.norm(v[:, 0:2], axis=1))))
        yaw = np.asarray(signals["yaw"])
        if self.yaw_first is None:
            self.yaw_first = float(yaw[0])
        self.yaw_last = float(yaw[-1])
        self.latency_ms.update(np.asarray(signals["compute_latency_s"]) * 1e3)
        self.step_us.update(signals["wall_controller_step_us"])
        self._count_fallbacks(signals)
        ground_under_foot = np.asarray(signals["foot"])[:, 2] - np.asarray(signals["foot_clearance"])
        self._apexes(t, np.asarray(signals["p_z"]), ground_under_foot, events)

    def _count_fallbacks(self, signals: dict) -> None:
        late = np.asarray(signals["late_tick"]).astype(bool)
        fallback = late.copy()
        for key in ("diag_fallback", "diag_fault"):
            if key in signals:
                fallback |= np.asarray(signals[key]) > 0
        failed_key = "diag_solver_failed" if "diag_solver_failed" in signals else "diag_fallback"
        if failed_key in signals:
            self.solver_failures += int(np.sum(np.asarray(signals[failed_key]) > 0))
        if "diag_late_solution" in signals:
            self.late_solutions += int(np.sum(np.asarray(signals["diag_late_solution"]) > 0))
        self.late_ticks += int(late.sum())
        self.fallback_ticks += int(fallback.sum())

    def _feed_flight(self, t, p_z, ground, lo: int, hi: int) -> None:
        """Ticks lo:hi lie before the next event; those after the flight's liftoff count for its apex."""
        if self._flight is None or hi <= lo:
            return
        t_liftoff = self._flight[0]
        lo = max(lo, int(np.searchsorted(t, t_liftoff, side="right")))
        if hi <= lo:
            return
        j = lo + int(np.argmax(p_z[lo:hi]))
        if p_z[j] > self._flight[1]:
            self._flight[1], self._flight[2] = float(p_z[j]), float(p_z[j] - ground[j])
        self._flight[3] += hi - lo

    def _apexes(self, t, p_z, ground, events) -> None:
        start = 0
        while self._next_event < len(events) and events[self._next_event].t <= t[-1]:
            event = events[self._next_event]
            self._next_event += 1
            stop = int(np.searchsorted(t, event.t, side="left"))  # ticks strictly before the event
            self._feed_flight(t, p_z, ground, start, stop)
            start = max(start, stop)
            self._event(event)
        self._feed_flight(t, p_z, ground, start, t.size)

    def _event(self, event) -> None:
        if event.name == "liftoff":
            self._flight = [event.t, -math.inf, math.nan, 0]
        elif event.name == "touchdown" and self._flight is not None:
            if self._flight[3] >= 2:
                self.apexes.append(self._flight[2])
            self._flight = None

    def finish(self, events: list) -> None:
        """Process the events after the last tick (a touchdown there still closes its flight)."""
        for event in events[self._next_event:]:
            self._event(event)
        self._next_event = len(events)

    def to_dict(self) -> dict:
        """The metrics in the summary's format (`hopopt.analysis.metrics.summarize`); None where there was no tick."""
        n = self.n
        if n == 0:
            return {}
        rmse = np.sqrt(self.v_err_sq / n)
        return {
            "roll_range_deg": [self.roll.min, self.roll.max],
            "pitch_range_deg": [self.pitch.min, self.pitch.max],
            "roll_std_deg": self.roll.std,
            "pitch_std_deg": self.pitch.std,
            "peak_compression_mm": self.peak_compression_mm if self.n_contact else 0.0,
            "apex_height_mean_m": float(np.mean(self.apexes)) if self.apexes else None,
            "vel_rmse_mps": {"x": float(rmse[0]), "y": float(rmse[1])},
            "compute_latency_ms": {"median": self.latency_ms.quantile(0.5), "p99": self.latency_ms.quantile(0.99)},
            "solver_failures": self.solver_failures,
            "late_solutions": self.late_solutions,
            "late_ticks": self.late_ticks,
            "fallback_ticks": self.fallback_ticks,
            "fallback_fraction": self.fallback_ticks / n,
            "stance_fraction": self.n_contact / n,
            "yaw_drift_deg": math.degrees(self.yaw_last - self.yaw_first),
            "max_horizontal_speed_mps": self.max_horizontal_speed,
            "wall_controller_step_us": {"median": self.step_us.quantile(0.5), "p99": self.step_us.quantile(0.99)},
            "ticks": n,
        }
