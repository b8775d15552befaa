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
import operator
import os
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from hopopt.fileio import mkstemp_public

__all__ = ["EventRecord", "RunLog", "LogBuilder", "DiagnosticCodes", "DiagnosticsLogger"]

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

    def unit(self, name: str) -> str:
        """The unit of signal `name` ("rad", "N m", "flag", ...; see `hopopt.sim.units`), "unknown" in a log without units."""
        self[name]  # a KeyError listing the signals for a wrong name
        return str(self.meta.get("units", {}).get(name, "unknown"))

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
    """Per-row storage of the sampled-data loop, grown in chunks as rows are written (memory follows what is logged).

    `channel(name, shape, dtype)` creates a (capacity, *shape) array; the loop
    writes row `count` of each and calls `grow()` when `count == capacity`
    (every array then doubles, at least by `chunk` rows; channel references
    taken before must be fetched again), up to `limit` rows if given.
    `reset()` empties it for reuse (the arrays keep their size, refilled).
    `finish()` returns the arrays trimmed to `count` rows. `row_bytes` is the memory of one row of every
    channel created so far.
    """

    def __init__(self, capacity: int = 4096, chunk: int = 4096, limit: int | None = None):
        if int(chunk) < 1:
            raise ValueError(f"chunk must be at least one row (got {chunk!r})")
        self.limit = None if limit is None else max(1, int(limit))
        self.capacity = max(1, int(capacity) if self.limit is None else min(int(capacity), self.limit))
        self.chunk = int(chunk)
        self.arrays: dict[str, np.ndarray] = {}
        self.count = 0

    def channel(self, name: str, shape=(), dtype=float) -> np.ndarray:
        """The (capacity, *shape) array of a signal, created filled with NaN (or zeros for ints)."""
        if name not in self.arrays:
            self.arrays[name] = self._filled((self.capacity, *shape), np.dtype(dtype))
        return self.arrays[name]

    @staticmethod
    def _filled(shape, dtype: np.dtype) -> np.ndarray:
        fill = np.nan if np.issubdtype(dtype, np.floating) else 0
        return np.full(shape, fill, dtype=dtype)

    @property
    def row_bytes(self) -> int:
        return sum(a[0].nbytes for a in self.arrays.values())

    def grow(self, rows: int | None = None) -> None:
        """Make room for at least `rows` rows (default: one more than the capacity)."""
        needed = self.capacity + 1 if rows is None else int(rows)
        if needed <= self.capacity:
            return
        capacity = max(needed, 2 * self.capacity, self.capacity + self.chunk)
        if self.limit is not None:
            capacity = max(needed, min(capacity, self.limit))  # never more rows than the run can log
        for name, a in self.arrays.items():
            grown = self._filled((capacity, *a.shape[1:]), a.dtype)
            grown[: self.capacity] = a
            self.arrays[name] = grown
        self.capacity = capacity

    def reset(self) -> None:
        for a in self.arrays.values():
            a.fill(np.nan if np.issubdtype(a.dtype, np.floating) else 0)
        self.count = 0

    def finish(self) -> dict[str, np.ndarray]:
        return {name: a[: self.count] for name, a in self.arrays.items()}


class DiagnosticCodes:
    """Maps the string values of a diagnostic to stable integer codes (in order of first appearance)."""

    def __init__(self):
        self.codes: dict[str, dict[str, int]] = {}

    def code(self, key: str, value: str) -> int:
        table = self.codes.setdefault(key, {})
        if value not in table:
            table[value] = len(table)
        return table[value]


class DiagnosticsLogger:
    """Writes a controller's diagnostics dicts into per-key channels of a `LogBuilder` (numbers, small arrays, string codes).

    The channel of each key is set up at its first appearance (float for
    numbers and booleans, the value's shape for arrays up to 64 entries, an
    integer code for strings and enums); values of another type later are
    skipped and listed in the run's metadata. Writers keep channel names, not
    arrays, so the builder may grow between calls.
    """

    def __init__(self, builder: LogBuilder, codes: DiagnosticCodes, skipped: set):
        self.builder, self.codes, self.skipped = builder, codes, skipped
        self.keys = None
        self.writers: list = []  # (key, channel name, coded)

    def _setup(self, diagnostics: dict) -> None:
        known = {w[0] for w in self.writers}
        for key, value in diagnostics.items():
            if key in known or key in self.skipped:
                continue
            name = "phase" if key == "phase" else f"diag_{key}"
            if isinstance(value, Enum):
                value = value.value
            if isinstance(value, str):
                self.builder.channel(name, (), np.int16)
                self.writers.append((key, name, True))
            elif isinstance(value, (bool, np.bool_, int, float, np.integer, np.floating)):
                self.builder.channel(name, (), float)
                self.writers.append((key, name, False))
            else:
                try:
                    array = np.asarray(value, dtype=float)
                except (TypeError, ValueError):
                    self.skipped.add(key)
                    continue
                if array.size > 64:
                    self.skipped.add(key)
                    continue
                self.builder.channel(name, array.shape, float)
                self.writers.append((key, name, False))
        self.keys = set(diagnostics.keys())

    def log_all(self, diagnostics_log: list[dict], first_row: int = 0) -> None:
        """Write the diagnostics of rows first_row, first_row + 1, ... (the builder must hold them).

        Runs of rows with the same keys share their writers. A numeric
        column is converted by one `np.asarray` when that gives the channel's
        shape (a missing value, None, becomes NaN there, the channel's fill:
        the same as skipping it); otherwise (an array of another shape, a
        value that does not convert) it is written row by row. String codes
        are assigned row by row, in order of appearance.
        """
        start = 0
        while start < len(diagnostics_log):
            first = diagnostics_log[start]
            if self.keys is None or first.keys() != self.keys:
                self._setup(first)
            stop = start + 1
            while stop < len(diagnostics_log) and diagnostics_log[stop].keys() == self.keys:
                stop += 1
            run = diagnostics_log[start:stop]
            # Writers of keys this run lacks have nothing to write (a missing value is skipped).
            writers = [(key, self.builder.arrays[name], coded) for key, name, coded in self.writers if key in self.keys]
            if writers:
                # One pass over the dicts (a tuple of values per row), then one column per key.
                getter = operator.itemgetter(*(key for key, _, _ in writers))
                rows = [getter(d) for d in run]
                columns = list(zip(*rows)) if len(writers) > 1 else [rows]
                coded = []
                row0 = first_row + start
                for (key, channel, is_coded), column in zip(writers, columns):
                    if is_coded:
                        coded.append((key, channel, column))
                    else:
                        self._write_column(row0, key, channel, column)
                for i in range(len(run)):
                    for key, channel, column in coded:
                        self._write(row0 + i, key, channel, True, column[i])
            start = stop

    def _write_column(self, start: int, key: str, channel: np.ndarray, values) -> None:
        rows = channel[start : start + len(values)]
        try:
            column = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            column = None
        if column is not None and column.shape == rows.shape:
            rows[...] = column
            return
        for k, value in enumerate(values, start):
            self._write(k, key, channel, False, value)

    def _write(self, k: int, key: str, channel: np.ndarray, coded: bool, value) -> None:
        if value is None:
            return
        try:
            if coded:
                channel[k] = self.codes.code(key, str(value.value if isinstance(value, Enum) else value))
            else:
                channel[k] = value
        except (TypeError, ValueError):
            self.skipped.add(key)
