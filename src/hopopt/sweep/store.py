"""The results of a sweep on disk: a Parquet dataset written as runs finish, nothing lost on a crash.

Layout of the output folder ``DIR``::

    DIR/sweep.json             the spec as run (axes, controllers, seeds, nominal point) and the totals
    DIR/rows/part-*.parquet    one small file per batch of finished runs (written beside, then renamed)
    DIR/results.parquet        every run of the spec, one row each, in the spec's order (rewritten at the end)
    DIR/logs/<key>.npz         per-run logs with --keep-logs
    DIR/sweep.md, *.png        `hopopt sweep report DIR`

A row is one run (`hopopt.sweep.point.run_point`): its task key, the spec's
axis values, the status (``ok``, ``fell``, ``error`` with the exception text)
and every summary metric. ``rows/`` is the source of truth: `--resume` skips
the keys that have an ``ok`` or ``fell`` row there (an ``error`` row is run
again), and when a key has several rows the newest file wins.
``results.parquet`` is what a pandas user opens
(``pandas.read_parquet("DIR/results.parquet")``); ``pyarrow.dataset`` can
read ``rows/`` too (its files may differ in columns: use
``read_rows``/``read_table`` here, which unify them).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from hopopt.fileio import mkstemp_public, write_bytes_atomically, write_json_atomically

__all__ = ["ResultStore", "rows_to_table", "DONE_STATUSES"]

DONE_STATUSES = ("ok", "fell")
_FIRST = ("key", "point", "controller", "seed")


def rows_to_table(rows: list[dict], first: tuple[str, ...] = _FIRST) -> pa.Table:
    """Rows (dicts, possibly with different keys) as one table: the union of the columns, `first`
    ones first, then in the order they are first seen; a column whose values do not share a type
    is stored as strings."""
    columns: dict[str, None] = {c: None for c in first if any(c in r for r in rows)}
    for row in rows:
        for name in row:
            columns.setdefault(name, None)
    arrays = {}
    for name in columns:
        values = [row.get(name) for row in rows]
        try:
            arrays[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            arrays[name] = pa.array([None if v is None else str(v) for v in values], type=pa.string())
    return pa.table(arrays) if arrays else pa.table({})


def _write_table_atomically(table: pa.Table, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = mkstemp_public(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


class ResultStore:
    """The Parquet dataset of one sweep in `out_dir` (see the module docstring)."""

    def __init__(self, out_dir: str | Path):
        self.dir = Path(out_dir)
        self.rows_dir = self.dir / "rows"
        self.results_path = self.dir / "results.parquet"
        self.manifest_path = self.dir / "sweep.json"
        self._sequence = 0

    # ------------------------------------------------------------------ writing

    def write_rows(self, rows: list[dict]) -> Path | None:
        """Write finished rows as one new part file, whole or not at all; None for no rows."""
        if not rows:
            return None
        self._sequence += 1
        name = f"part-{time.time_ns():020d}-{os.getpid()}-{self._sequence:06d}.parquet"
        return _write_table_atomically(rows_to_table(rows), self.rows_dir / name)

    def write_log(self, key: str, data: bytes) -> Path:
        """A run's `log.npz` as `logs/<key>.npz`, atomically."""
        return write_bytes_atomically(self.dir / "logs" / f"{key}.npz", data)

    def write_manifest(self, payload: dict) -> Path:
        return write_json_atomically(self.manifest_path, payload)

    def write_results(self, rows: list[dict]) -> Path:
        """`results.parquet`: the given rows (one per run of the spec, in its order), atomically."""
        return _write_table_atomically(rows_to_table(rows), self.results_path)

    # ------------------------------------------------------------------ reading

    def part_files(self) -> list[Path]:
        """Finished part files, oldest first (temporary files of an interrupted write are not listed)."""
        if not self.rows_dir.is_dir():
            return []
        return sorted(p for p in self.rows_dir.glob("part-*.parquet") if p.is_file())

    def has_rows(self) -> bool:
        return bool(self.part_files())

    def read_rows(self) -> dict[str, dict]:
        """key -> row, the newest row of every key in `rows/`."""
        latest: dict[str, dict] = {}
        for path in self.part_files():
            for row in pq.read_table(path).to_pylist():
                latest[row["key"]] = {k: v for k, v in row.items() if v is not None or k in ("error",)}
        return latest

    def done_keys(self) -> set[str]:
        """Keys with a row of status ok or fell (what `--resume` does not run again)."""
        return {key for key, row in self.read_rows().items() if row.get("status") in DONE_STATUSES}

    def read_results(self) -> list[dict]:
        """The rows of `results.parquet` (what the report reads)."""
        if not self.results_path.is_file():
            raise FileNotFoundError(f"{self.results_path}: no results (run `hopopt sweep SPEC --out {self.dir}` first)")
        return pq.read_table(self.results_path).to_pylist()
