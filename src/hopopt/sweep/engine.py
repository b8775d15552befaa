"""Running the points of a sweep on Dask distributed (or in this process), rows stored as they finish.

* No scheduler address: a `LocalCluster` of `workers` single-threaded worker
  processes on this machine (default: one per core). ``scheduler="tcp://HOST:PORT"``:
  an existing cluster (``dask scheduler`` and ``dask worker`` on machines with
  hopopt installed). ``workers=0``: every run in this process, one after the
  other, without Dask (what a small `hopopt compare` wants).
* Every run is one task, `run_point(point)`, submitted with Dask `retries`;
  at most about two tasks per worker thread are in flight, so an interrupt
  stops quickly and a cluster that grows is used. A task whose worker dies
  is rescheduled by Dask on another worker; one that kills its workers every
  time (Dask's ``KilledWorker``) becomes an ``error`` row.
* Results are handed to the client as they complete (`as_completed`) and
  written to the `ResultStore` in small batches (at least once a second), so
  an interrupted or crashed sweep keeps what it did. SIGINT (Ctrl-C) stops
  submitting, cancels what is queued, writes what finished and returns with
  ``interrupted=True`` (the CLI exits 130); ``resume=True`` runs only the keys
  without an ``ok``/``fell`` row.
* Progress on stderr: runs done / total, reused, failures, rate and ETA; a
  line that rewrites itself on a terminal, one line every few seconds otherwise.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from hopopt.sweep.point import RunPoint, run_point
from hopopt.sweep.store import ResultStore

__all__ = ["SweepOutcome", "run_sweep", "run_points", "Progress", "default_workers"]


# The LocalCluster's workers run long CPU-bound tasks: no statistical profiler (it samples the
# task's stack every 10 ms), and the memory and system monitors at a slower pace. An idle worker
# then costs about 3.5 % of a core instead of 6 % (benchmarks/sweep_throughput.py).
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.admin.system-monitor.gil.enabled": False,
}


def default_workers() -> int:
    """Local worker processes when none is given: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class SweepOutcome:
    """What one `run_sweep` call did: runs in the spec (`total`), run now (`computed`), taken from
    an earlier call (`reused`), rows with status error among the computed (`failed`); wall_s in s."""

    total: int
    computed: int
    reused: int
    failed: int
    interrupted: bool
    dataset: str  # results.parquet
    wall_s: float

    def to_json(self) -> dict:
        return {"total": self.total, "computed": self.computed, "reused": self.reused, "failed": self.failed,
                "dataset": self.dataset, "interrupted": self.interrupted}


class Progress:
    """Runs done / total, failures, rate and ETA, printed every `interval` s (and rewritten in place on a TTY)."""

    def __init__(self, total: int, reused: int = 0, stream=None, interval: float = 3.0, label: str = "sweep"):
        self.total, self.reused, self.done, self.failed = total, reused, 0, 0
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval
        self.label = label
        self.started = time.perf_counter()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> "Progress":
        self._print()
        self._thread.start()
        return self

    def update(self, row: dict) -> None:
        with self._lock:
            self.done += 1
            self.failed += row.get("status") == "error"

    def line(self) -> str:
        elapsed = time.perf_counter() - self.started
        finished = self.reused + self.done
        rate = self.done / elapsed * 60 if elapsed > 0 and self.done else None
        left = self.total - finished
        eta = "?" if rate is None else _duration(left / rate * 60)
        width = 24
        filled = int(width * finished / self.total) if self.total else width
        bar = "#" * filled + "-" * (width - filled)
        rate_text = "" if rate is None else f", {rate:.1f} runs/min"
        return (f"{self.label} [{bar}] {finished}/{self.total} runs ({self.reused} reused), {self.failed} failed"
                f"{rate_text}, elapsed {_duration(elapsed)}, ETA {eta if left else '0s'}")

    def _print(self, final: bool = False) -> None:
        with self._lock:
            text = self.line()
        if self.tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            self._print()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self._print(final=True)


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class _BatchWriter:
    """Rows into the store in small batches: at least every `interval` s or `size` rows."""

    def __init__(self, store: ResultStore, interval: float = 1.0, size: int = 64):
        self.store, self.interval, self.size = store, interval, size
        self.buffer: list[dict] = []
        self.last = time.perf_counter()

    def add(self, row: dict) -> None:
        log = row.pop("_log_npz", None)
        if log is not None:
            self.store.write_log(row["key"], log)
        self.buffer.append(row)
        if len(self.buffer) >= self.size or time.perf_counter() - self.last >= self.interval:
            self.flush()

    def flush(self) -> None:
        # The buffer is emptied only once its file is in place: an interrupt mid-write leaves it for the next flush.
        if self.buffer:
            self.store.write_rows(self.buffer)
            self.buffer = []
        self.last = time.perf_counter()


def _error_row(point: RunPoint, err: BaseException) -> dict:
    return {"key": point.key, "status": "error", "error": f"{type(err).__name__}: {err}", "wall_run_s": None, "wall_worker": None}


@dataclass
class _Cluster:
    client: object
    cluster: object | None
    owned: bool

    def close(self) -> None:
        if not self.owned:
            return
        try:
            self.client.close(timeout=10)
        finally:
            if self.cluster is not None:
                self.cluster.close(timeout=10)


def _connect(workers: int | None, scheduler: str | None, client=None) -> _Cluster:
    from dask.distributed import Client, LocalCluster

    if client is not None:
        return _Cluster(client, None, False)
    if scheduler:
        try:
            return _Cluster(Client(scheduler, timeout=30), None, True)
        except (OSError, TimeoutError) as err:
            raise ValueError(f"--scheduler {scheduler}: cannot connect ({err})") from None
    import dask

    n = default_workers() if workers is None else workers
    with dask.config.set(LOCAL_CLUSTER_CONFIG):  # shipped to the worker processes by their nannies
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
    return _Cluster(Client(cluster), cluster, True)


def _execute(points: list[RunPoint], on_row: Callable[[RunPoint, dict], None], workers: int | None,
             scheduler: str | None, client, retries: int) -> bool:
    """Run every point, calling on_row(point, row) on the client as each finishes; True if interrupted."""
    if not points:
        return False
    if workers == 0 and scheduler is None and client is None:
        try:
            for point in points:
                on_row(point, run_point(point))
        except KeyboardInterrupt:
            return True
        return False
    from dask.distributed import as_completed

    connection = _connect(workers, scheduler, client)
    session = uuid.uuid4().hex[:8]
    futures: dict = {}
    try:
        dask_client = connection.client
        queue = iter(points)

        def submit() -> bool:
            point = next(queue, None)
            if point is None:
                return False
            future = dask_client.submit(run_point, point, key=f"hopopt-run-{point.key[:24]}-{session}", retries=retries)
            futures[future] = point
            ac.add(future)
            return True

        def window() -> int:
            return max(4, 2 * sum(dask_client.nthreads().values()))

        ac = as_completed()
        for _ in range(window()):
            if not submit():
                break
        finished = 0
        for future in ac:
            point = futures.pop(future)
            try:
                row = future.result()
            except Exception as err:  # KilledWorker, a worker that cannot unpickle, ...
                row = _error_row(point, err)
            future.release()
            on_row(point, row)
            finished += 1
            n_target = window() if finished % 32 == 0 else None
            submit()
            while n_target is not None and len(futures) < n_target and submit():
                pass
        return False
    except KeyboardInterrupt:
        try:
            connection.client.cancel(list(futures), force=True)
        except Exception:  # the cluster may be going down with us
            pass
        return True
    finally:
        connection.close()


def run_sweep(points: list[RunPoint], out_dir: str | Path, workers: int | None = None, scheduler: str | None = None,
              client=None, resume: bool = False, progress: bool = True, retries: int = 2, manifest: dict | None = None,
              on_row: Callable[[RunPoint, dict], None] | None = None) -> SweepOutcome:
    """Run the points into the Parquet dataset in `out_dir` and write `results.parquet` (spec order).

    workers: local worker processes (None: one per core; 0: in this process, no Dask);
    scheduler: a Dask scheduler address (then `workers` is unused); client: an existing
    `dask.distributed.Client` (tests, notebooks); resume: run only the keys without an ok/fell
    row in `out_dir` (without it, a folder that already holds rows is refused); retries: Dask
    retries per task; manifest: written as `sweep.json` with the outcome; on_row(point, row):
    called on the client after each finished run is stored.
    """
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be a non-negative integer (got {workers})")
    store = ResultStore(out_dir)
    if store.has_rows() and not resume:
        raise ValueError(f"--out {out_dir}: already holds a sweep; pass --resume to continue it, or choose another folder")
    started = time.perf_counter()
    done = store.done_keys() if resume else set()
    unique: dict[str, RunPoint] = {}
    for point in points:
        if point.key not in done:
            unique.setdefault(point.key, point)
    todo = list(unique.values())
    reused = sum(point.key in done for point in points)
    if manifest is not None:
        store.write_manifest({**manifest, "status": "running", "total": len(points)})
    bar = Progress(len(points), reused).start() if progress else None
    writer = _BatchWriter(store)
    counts = {"computed": 0, "failed": 0}
    repeats: dict[str, int] = {}
    for point in points:
        if point.key in unique:
            repeats[point.key] = repeats.get(point.key, 0) + 1

    def handle(point: RunPoint, row: dict) -> None:
        writer.add(row)
        n = repeats.get(point.key, 1)
        counts["computed"] += n
        counts["failed"] += n * (row.get("status") == "error")
        if bar is not None:
            for _ in range(n):
                bar.update(row)
        if on_row is not None:
            on_row(point, row)

    interrupted = False
    try:
        interrupted = _execute(todo, handle, workers, scheduler, client, retries)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        writer.flush()
        if bar is not None:
            bar.close()
    stored = store.read_rows()
    rows = [{**stored[p.key], **p.labels()} for p in points if p.key in stored]
    dataset = store.write_results(rows)
    outcome = SweepOutcome(total=len(points), computed=counts["computed"], reused=reused, failed=counts["failed"],
                           interrupted=interrupted, dataset=str(dataset), wall_s=time.perf_counter() - started)
    if manifest is not None:
        status = "interrupted" if interrupted else "complete"
        store.write_manifest({**manifest, "status": status, "total": len(points), "outcome": outcome.to_json()})
    return outcome


def run_points(points: Iterable[RunPoint], workers: int | None = 0, scheduler: str | None = None, client=None,
               retries: int = 2, progress: bool = False) -> list[dict]:
    """Rows of the points, in their order, without a store (for `hopopt compare` and notebooks).

    workers=0 (default): in this process, no Dask; N: a LocalCluster of N processes;
    scheduler/client: an existing cluster. A point built with `keep_log=True` gets its
    `RunLog` as ``row["log"]``. Raises `RunsInterrupted` (a KeyboardInterrupt holding the
    finished rows) if interrupted.
    """
    points = list(points)
    rows: dict[str, dict] = {}
    bar = Progress(len(points), label="runs").start() if progress else None

    def handle(point: RunPoint, row: dict) -> None:
        data = row.pop("_log_npz", None)
        if data is not None:
            row["log"] = _log_from_bytes(data)
        rows[point.key] = row
        if bar is not None:
            bar.update(row)

    unique = list({p.key: p for p in points}.values())
    try:
        interrupted = _execute(unique, handle, workers, scheduler, client, retries)
    finally:
        if bar is not None:
            bar.close()
    if interrupted:
        raise RunsInterrupted([{**rows[p.key], **p.labels()} for p in points if p.key in rows], len(points))
    return [{**rows[p.key], **p.labels()} for p in points]


class RunsInterrupted(KeyboardInterrupt):
    """`run_points` was interrupted: `rows` are the runs that finished (in the points' order), of `total`."""

    def __init__(self, rows: list[dict], total: int):
        super().__init__(f"interrupted after {len(rows)} of {total} runs")
        self.rows, self.total = rows, total


def _log_from_bytes(data: bytes):
    import tempfile

    from hopopt.sim.log import RunLog

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.npz"
        path.write_bytes(data)
        return RunLog.load(path)
