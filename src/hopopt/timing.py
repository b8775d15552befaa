"""Compute timing of the controllers: how long a tick and a solve take, modeled (seeded) or measured.

On the robot a controller's output arrives some time after the sample it was
computed from. In the simulator that time is a *modeled* quantity by default,
so that a run is the same on any machine and under any load; it is measured
from the wall clock only when asked (`mode = "wallclock"`, for
hardware-in-the-loop style experiments).

Two latencies per controller (`ComputeTiming`):

* ``tick``: from the sample at t_k to the actuation of that tick. The
  simulator applies the actuation at t_k + link delay (the sensing preset's)
  + tick latency; an actuation that would arrive at or after the next tick
  is dropped (the previous one holds through the tick; the log's
  `late_tick`). Every controller has one (the HFA's whole step, the MPCs'
  per-tick plan evaluation).
* ``solve``: from the sample a predictive controller's solve starts from to
  the moment its plan can be used. The MPC baselines run their solver beside
  the 500 Hz loop: the plan from the sample at t_s is used from the first tick
  at or after t_s + solve latency, the previous plan until then; a solve whose
  latency exceeds the deadline (`loop.solve_deadline_ms`) is abandoned at
  the deadline and its plan is never applied (`hopopt.mpc.convex`).
  Controllers without a solve stage (the HFA, whose QPs are inside its tick)
  have none.

Each latency is a `LatencyDistribution`: ``fixed`` (one value) or
``lognormal`` (given by its median and 99th percentile, drawn per tick or per
solve from the run's seed). The packaged values (`configs/timing.toml`) are
the medians and 99th percentiles of `benchmarks/hfa_step.py` and
`benchmarks/mpc_solve.py` on the machine named in each entry's `source`.

`ComputeClock(timing, rng)` is what a run uses: `tick_latency(measured_s)` and
`solve_latency(measured_s)` return the modeled draw (the measurement is
ignored) or, in ``wallclock`` mode, the measurement. The simulator builds the
clock from the run's seed and hands it to a controller that has
`bind_clock(clock)`; ticks and solves draw from separate streams, so the
number of solves does not shift the tick draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from hopopt.fileio import read_toml

__all__ = [
    "TIMING_MODES",
    "LATENCY_MODELS",
    "TimingError",
    "LatencyDistribution",
    "ComputeTiming",
    "ComputeClock",
    "ZERO_TIMING",
    "load_timing",
    "run_timing",
    "timing_table",
    "default_timing_path",
]

TIMING_MODES = ("modeled", "wallclock")
LATENCY_MODELS = ("fixed", "lognormal")
_Z99 = 2.3263478740408408  # standard normal 99th percentile


class TimingError(ValueError):
    """A timing model or file breaks a rule; the message starts with the dotted key."""


def default_timing_path() -> Path:
    """Path of the packaged `configs/timing.toml`."""
    return Path(str(resources.files("hopopt") / "configs" / "timing.toml"))


def _number(key: str, value, rule: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TimingError(f"{key}: must be a number (got {value!r})")
    value = float(value)
    if not math.isfinite(value) or (rule == "positive" and value <= 0) or (rule == "nonnegative" and value < 0):
        raise TimingError(f"{key}: must be a finite {rule} number (got {value!r})")
    return value


@dataclass(frozen=True)
class LatencyDistribution:
    """One compute latency: `fixed` at median_ms, or `lognormal` with median_ms and p99_ms (ms).

    source says where the numbers come from (a benchmark and its machine,
    or why they are assumed).
    """

    model: str = "fixed"
    median_ms: float = 0.0
    p99_ms: float | None = None
    source: str = "assumed"

    def __post_init__(self):
        self.check("latency")

    def check(self, key: str) -> None:
        if self.model not in LATENCY_MODELS:
            raise TimingError(f"{key}.model: must be one of {', '.join(LATENCY_MODELS)} (got {self.model!r})")
        _number(f"{key}.median_ms", self.median_ms, "nonnegative")
        if self.model == "lognormal":
            if self.p99_ms is None:
                raise TimingError(f"{key}.p99_ms: a lognormal latency needs its 99th percentile")
            _number(f"{key}.p99_ms", self.p99_ms, "positive")
            if not self.p99_ms > self.median_ms > 0:
                raise TimingError(f"{key}.p99_ms: must be above median_ms > 0 (got median {self.median_ms}, p99 {self.p99_ms})")
        elif self.p99_ms is not None and self.p99_ms != self.median_ms:
            raise TimingError(f"{key}.p99_ms: a fixed latency has no spread (leave p99_ms out or set model = \"lognormal\")")
        if not isinstance(self.source, str) or not self.source.strip():
            raise TimingError(f"{key}.source: must say where the numbers come from (a non-empty string)")

    @property
    def sigma(self) -> float:
        """Log-normal shape: p99 = median exp(z99 sigma); 0 for a fixed latency."""
        return 0.0 if self.model == "fixed" else math.log(self.p99_ms / self.median_ms) / _Z99

    def sample(self, rng: np.random.Generator) -> float:
        """One draw, in s (a fixed latency draws nothing from rng)."""
        if self.model == "fixed":
            return self.median_ms * 1e-3
        return self.median_ms * 1e-3 * math.exp(self.sigma * float(rng.standard_normal()))

    def quantile(self, p: float) -> float:
        """The p-quantile (0 < p < 1), s."""
        from scipy.stats import norm

        return self.median_ms * 1e-3 * math.exp(self.sigma * float(norm.ppf(p)))

    def to_dict(self) -> dict:
        out = {"model": self.model, "median_ms": self.median_ms, "source": self.source}
        if self.p99_ms is not None:
            out["p99_ms"] = self.p99_ms
        return out


_FIXED_ZERO = LatencyDistribution("fixed", 0.0, None, "zero: compute takes no time (analysis setting)")


@dataclass(frozen=True)
class ComputeTiming:
    """A controller's timing model: mode (`modeled` or `wallclock`), tick latency, solve latency (or None)."""

    mode: str = "modeled"
    tick: LatencyDistribution = _FIXED_ZERO
    solve: LatencyDistribution | None = None

    def __post_init__(self):
        if self.mode not in TIMING_MODES:
            raise TimingError(f"timing.mode: must be one of {', '.join(TIMING_MODES)} (got {self.mode!r})")
        if not isinstance(self.tick, LatencyDistribution):
            raise TimingError(f"timing.tick: must be a LatencyDistribution (got {type(self.tick).__name__})")
        if self.solve is not None and not isinstance(self.solve, LatencyDistribution):
            raise TimingError(f"timing.solve: must be a LatencyDistribution or None (got {type(self.solve).__name__})")

    def with_values(self, values: dict) -> ComputeTiming:
        """A copy with dotted keys replaced: `mode`, `tick.median_ms`, `solve.model`, ... (validated)."""
        timing = self
        for key, value in values.items():
            head, _, field = str(key).partition(".")
            if head == "mode" and not field:
                timing = replace(timing, mode=value)
            elif head in ("tick", "solve") and field in ("model", "median_ms", "p99_ms", "source"):
                current = getattr(timing, head)
                if current is None:
                    raise TimingError(f"timing.{key}: this controller has no solve stage")
                try:
                    latency = replace(current, **{field: value})
                except TimingError as err:
                    raise TimingError(f"timing.{head}{str(err)[len('latency'):]}") from None
                timing = replace(timing, **{head: latency})
            else:
                raise TimingError(
                    f"timing.{key}: unknown key; expected mode or tick.|solve. + model, median_ms, p99_ms, source"
                )
        return timing

    def to_dict(self) -> dict:
        return {"mode": self.mode, "tick": self.tick.to_dict(), "solve": None if self.solve is None else self.solve.to_dict()}


ZERO_TIMING = ComputeTiming()  # modeled, zero tick latency, no solve stage: the stability analysis' setting


def _latency(key: str, table) -> LatencyDistribution:
    if not isinstance(table, dict):
        raise TimingError(f"{key}: must be a table {{ model, median_ms, p99_ms, source }}")
    unknown = set(table) - {"model", "median_ms", "p99_ms", "source"}
    if unknown:
        raise TimingError(f"{key}.{sorted(unknown)[0]}: unknown key (allowed: model, median_ms, p99_ms, source)")
    try:
        return LatencyDistribution(
            model=table.get("model", "fixed"), median_ms=table.get("median_ms", 0.0),
            p99_ms=table.get("p99_ms"), source=table.get("source", ""),
        )  # fmt: skip
    except TimingError as err:
        raise TimingError(f"{key}{str(err)[len('latency'):]}") from None


def timing_table(path: str | Path | None = None) -> dict[str, ComputeTiming]:
    """Every controller's `ComputeTiming` from a timing file (default: the packaged one), by controller name."""
    path = default_timing_path() if path is None else Path(path)
    data = read_toml(path, "timing file", TimingError)
    mode = data.get("mode", "modeled")
    if mode not in TIMING_MODES:
        raise TimingError(f"mode: must be one of {', '.join(TIMING_MODES)} (got {mode!r})")
    table = {}
    for name, entry in data.items():
        if name == "mode":
            continue
        if not isinstance(entry, dict):
            raise TimingError(f"{name}: must be a table with tick (and solve) latencies")
        unknown = set(entry) - {"tick", "solve"}
        if unknown:
            raise TimingError(f"{name}.{sorted(unknown)[0]}: unknown key (allowed: tick, solve)")
        if "tick" not in entry:
            raise TimingError(f"{name}.tick: missing (every controller has a tick latency)")
        solve = _latency(f"{name}.solve", entry["solve"]) if "solve" in entry else None
        table[name] = ComputeTiming(mode=mode, tick=_latency(f"{name}.tick", entry["tick"]), solve=solve)
    return table


def load_timing(controller: str, path: str | Path | None = None) -> ComputeTiming:
    """The `ComputeTiming` of one built-in controller by name (`hfa`, `hfa-onboard`, `mpc`, `nmpc`, `nmpc-full`)."""
    table = timing_table(path)
    if controller not in table:
        raise TimingError(f"{controller}: no timing model in {path or default_timing_path()} (has {', '.join(table)})")
    return table[controller]


class ComputeClock:
    """The compute latencies of one run: modeled draws from a seeded stream, or the wall-clock measurement.

    timing: the controller's `ComputeTiming`; rng: a numpy Generator (the
    run's compute stream); ticks and solves get separate child streams.
    """

    def __init__(self, timing: ComputeTiming, rng: np.random.Generator | None = None):
        if not isinstance(timing, ComputeTiming):
            raise TypeError(f"timing must be a ComputeTiming (got {type(timing).__name__})")
        self.timing = timing
        rng = np.random.default_rng(0) if rng is None else rng
        self._tick_rng, self._solve_rng = rng.spawn(2)

    @property
    def mode(self) -> str:
        return self.timing.mode

    def tick_latency(self, measured_s: float) -> float:
        """Latency (s) of this tick's actuation: a draw of `timing.tick`, or measured_s in wallclock mode."""
        if self.timing.mode == "wallclock":
            return float(measured_s)
        return self.timing.tick.sample(self._tick_rng)

    def tick_normals(self, n: int) -> np.ndarray:
        """The standard normal draws of the next n modeled tick latencies, (n,) (empty for a fixed latency).

        Latency k is `timing.tick.median_ms * 1e-3 * exp(timing.tick.sigma * z[k])`,
        the same values n calls of `tick_latency` would give (one stream,
        drawn in the same order); for an engine that computes them elsewhere.
        """
        if self.timing.tick.model == "fixed":
            return np.zeros(0)
        return self._tick_rng.standard_normal(int(n))

    def solve_latency(self, measured_s: float) -> float:
        """Latency (s) of this solve's plan: a draw of `timing.solve`, or measured_s in wallclock mode."""
        if self.timing.mode == "wallclock":
            return float(measured_s)
        if self.timing.solve is None:
            return 0.0
        return self.timing.solve.sample(self._solve_rng)


def run_timing(controller, mode: str | None = None) -> ComputeTiming:
    """The timing model a run uses for `controller`: its `timing` attribute (none: `ZERO_TIMING`), mode overridden if given."""
    timing = getattr(controller, "timing", None)
    if timing is None:
        timing = ZERO_TIMING
    elif not isinstance(timing, ComputeTiming):
        raise TypeError(f"controller.timing must be a hopopt.timing.ComputeTiming (got {type(timing).__name__})")
    if mode is not None:
        if mode not in TIMING_MODES:
            raise ValueError(f"timing must be one of {', '.join(TIMING_MODES)} (got {mode!r})")
        timing = replace(timing, mode=mode)
    return timing
