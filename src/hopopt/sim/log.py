"""The run log: one row per control tick for every signal, the event list and the run's metadata.

`RunLog` is indexed by signal name (`log["roll"]`, `log["t"]`, `log["f_c"]`);
arrays have the tick as their first axis. `save(path)` writes one `.npz`
whole or not at all (a temporary file in the same folder, then an atomic
rename); `load(path)` reads it back. Events are `EventRecord`s (time, name,
contact mode before and after, details); the metadata is a JSON-serializable
dict (scenario, plant, controller, seed, mode and phase names, ...).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hopopt.fileio import mkstemp_public

__all__ = ["EventRecord", "RunLog", "LogBuilder"]

_SIGNAL_PREFIX = "signal__"


@dataclass(frozen=True)
class EventRecord:
    """One plant event: t (s), name, contact modes (ints of `ContactMode`) before and after, details."""

    t: float
    name: str
    mode_from: int
    mode_to: int
    info: dict = field(default_factory=dict)


class RunLog:
    """Signals by name (arrays, first axis = control tick), events and metadata of one run."""

    def __init__(self, signals: dict[str, np.ndarray], events: list[EventRecord], meta: dict):
        lengths = {name: len(a) for name, a in signals.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"all signals must have the same number of ticks (got {lengths})")
        self._signals = {name: np.asarray(a) for name, a in signals.items()}
        self.events: list[EventRecord] = list(events)
        self.meta: dict = dict(meta)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self._signals[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; signals: {', '.join(sorted(self._signals))}") from None

    def __contains__(self, name: str) -> bool:
        return name in self._signals

    def __len__(self) -> int:
        return len(self._signals["t"]) if "t" in self._signals else 0

    @property
    def names(self) -> list[str]:
        return sorted(self._signals)

    @property
    def reproducible_names(self) -> list[str]:
        """Every signal except the measured wall-clock ones (`wall_` in the name, e.g. `diag_wall_step_time_us`).

        These are a function of the run's inputs and seed alone: identical for
        the same run on any machine and under any load in modeled timing.
        """
        return [name for name in self.names if "wall_" not in name]

    def events_named(self, name: str) -> list[EventRecord]:
        return [e for e in self.events if e.name == name]

    def save(self, path: str | Path) -> Path:
        """Write the log to `path` (a `.npz` file, or a folder that gets `log.npz`) atomically."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path / "log.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {_SIGNAL_PREFIX + name: a for name, a in self._signals.items()}
        arrays["meta_json"] = np.array(json.dumps(self.meta, default=_json_default))
        arrays["events_json"] = np.array(json.dumps([asdict(e) for e in self.events], default=_json_default))
        descriptor, temporary = mkstemp_public(prefix=".log.", suffix=".npz", dir=path.parent)
        try:
            with os.fdopen(descriptor, "wb") as stream:
                np.savez_compressed(stream, **arrays)
            os.replace(temporary, path)
        except BaseException:
            if os.path.exists(temporary):
                os.unlink(temporary)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path) -> "RunLog":
        """Read a log written by `save` (a `.npz` file or a folder holding `log.npz`)."""
        path = Path(path)
        if path.is_dir():
            path = path / "log.npz"
        with np.load(path, allow_pickle=False) as data:
            signals = {k[len(_SIGNAL_PREFIX) :]: data[k] for k in data.files if k.startswith(_SIGNAL_PREFIX)}
            meta = json.loads(str(data["meta_json"]))
            events = [EventRecord(**e) for e in json.loads(str(data["events_json"]))]
        return cls(signals, events, meta)


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


class LogBuilder:
    """Preallocated per-tick storage (the sampled-data loop writes rows; `finish` trims them)."""

    def __init__(self, n_ticks: int):
        self.n_ticks = int(n_ticks)
        self.arrays: dict[str, np.ndarray] = {}
        self.count = 0

    def channel(self, name: str, shape=(), dtype=float) -> np.ndarray:
        """The (n_ticks, *shape) array of a signal, created filled with NaN (or zeros for ints)."""
        if name not in self.arrays:
            fill = np.nan if np.issubdtype(np.dtype(dtype), np.floating) else 0
            self.arrays[name] = np.full((self.n_ticks, *shape), fill, dtype=dtype)
        return self.arrays[name]

    def finish(self) -> dict[str, np.ndarray]:
        return {name: a[: self.count] for name, a in self.arrays.items()}
