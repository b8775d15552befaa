"""Progress of one simulated run: a tqdm bar on a terminal, a line every few seconds otherwise (logs, CI).

The wall clock read here is for the display only; it never reaches the
control loop's decisions.
"""

from __future__ import annotations

import os
import sys
import time

__all__ = ["RunProgress"]


def _duration(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds // 60:.0f} min {seconds % 60:02.0f} s"
    return f"{seconds // 3600:.0f} h {seconds % 3600 // 60:02.0f} min"


class RunProgress:
    """`update(ticks_done)` from the loop; `close()` at the end. Silent when `enabled` is False.

    On a TTY: a tqdm bar in ticks. Without one: "LABEL: 12.0 / 30.0 s
    simulated (40 %), 2.1x real time, ETA 9 s" on its own line every
    `interval` seconds of wall time (and nothing for runs shorter than that;
    default 5 s, or `$HOPOPT_PROGRESS_INTERVAL`).
    """

    def __init__(self, total_ticks: int, period: float, label: str, enabled: bool = True, stream=None,
                 interval: float | None = None):
        if interval is None:
            try:
                interval = float(os.environ.get("HOPOPT_PROGRESS_INTERVAL", 5.0))
            except ValueError:
                interval = 5.0
        self.total, self.period, self.label = int(total_ticks), float(period), label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = bool(enabled)
        self.interval = float(interval)
        self.started = time.perf_counter()
        self.next_line = self.started + self.interval
        self.done = 0
        self.bar = None
        if self.enabled and bool(getattr(self.stream, "isatty", lambda: False)()):
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit="tick", desc=label, mininterval=0.5, leave=False, file=self.stream)

    def line(self, now: float) -> str:
        elapsed = now - self.started
        simulated = self.done * self.period
        total = self.total * self.period
        factor = simulated / elapsed if elapsed > 0 else float("inf")
        eta = (total - simulated) / factor if factor > 0 else float("inf")
        percent = 100.0 * self.done / self.total if self.total else 100.0
        return (f"{self.label}: {simulated:.1f} / {total:.1f} s simulated ({percent:.0f} %), "
                f"{factor:.1f}x real time, ETA {_duration(eta)}")

    def update(self, ticks_done: int) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(ticks_done - self.done)
            self.done = ticks_done
            return
        self.done = ticks_done
        now = time.perf_counter()
        if now >= self.next_line:
            self.next_line = now + self.interval
            self.stream.write(self.line(now) + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
