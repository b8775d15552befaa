"""Bounded and interrupt-safe runs: the log grows with what it keeps, --log-every, interruption keeps the ticks so far.

Every check is on the real simulator and the real controllers: the decimated
log is the full log's every N-th row bit for bit, the summary's per-tick
metrics of a decimated run equal those of the full log, an interrupted run
equals the uninterrupted one up to where it stopped, and memory measured
with tracemalloc follows the number of kept rows.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hopopt.analysis.metrics import summarize
from hopopt.experiment import make_controller
from hopopt.params import load
from hopopt.sim import RunInterrupted, RunLog, simulate
from hopopt.sim.log import LogBuilder
from hopopt.sim.loop import check_log_memory
from hopopt.sim.statistics import LogHistogram, StreamingMoments
from hopopt.sim.units import UNKNOWN


@pytest.fixture(scope="module")
def params():
    return load()


def _run(params, controller="hfa", duration=5.0, **kw):
    return simulate(params, "indoor", make_controller(controller, params), duration=duration, progress=False, **kw)


@pytest.fixture(scope="module")
def full_and_decimated(params):
    # 2500 ticks: more than one 2048-tick block, and 2048 is not a multiple of 7 (the offset across blocks).
    return _run(params, log_every=1), _run(params, log_every=7)


def test_decimated_log_is_every_nth_row_of_the_full_log(full_and_decimated):
    full, every7 = full_and_decimated
    assert len(full.log) == 2500 and len(every7.log) == math.ceil(2500 / 7)
    for name in full.log.reproducible_names:
        np.testing.assert_array_equal(every7.log[name], full.log[name][::7], err_msg=name)
    assert [(e.t, e.name) for e in every7.events] == [(e.t, e.name) for e in full.events]  # events: all of them
    np.testing.assert_array_equal(every7.log["t"], np.arange(0, 2500, 7) * (1 / 500.0))


def test_decimated_run_summary_uses_every_tick(full_and_decimated, params):
    full, every7 = full_and_decimated
    reference = summarize(full.log, params)  # from every row of the full log
    decimated = summarize(every7.log, params)  # from the loop's running statistics
    assert decimated["log_every"] == 7 and every7.log.meta["tick_statistics"]["ticks"] == 2500
    for key in ("roll_range_deg", "pitch_range_deg", "roll_std_deg", "pitch_std_deg", "peak_compression_mm",
                "apex_height_mean_m", "stance_fraction", "yaw_drift_deg", "max_horizontal_speed_mps",
                "late_ticks", "fallback_ticks", "fallback_fraction", "solver_failures", "hops", "events"):
        np.testing.assert_allclose(np.array(decimated[key], dtype=float) if not isinstance(decimated[key], dict) else
                                   np.array(list(decimated[key].values()), dtype=float),
                                   np.array(reference[key], dtype=float) if not isinstance(reference[key], dict) else
                                   np.array(list(reference[key].values()), dtype=float), rtol=1e-9, atol=1e-12, err_msg=key)
    for axis in ("x", "y"):
        assert decimated["vel_rmse_mps"][axis] == pytest.approx(reference["vel_rmse_mps"][axis], rel=1e-9)
    for q in ("median", "p99"):  # histogram quantiles: 0.1 % bins
        assert decimated["compute_latency_ms"][q] == pytest.approx(reference["compute_latency_ms"][q], rel=2e-3)
    # The decimated log alone would give other numbers (the statistics are not read off the kept rows).
    assert summarize(RunLog({n: every7.log[n] for n in every7.log.names}, every7.events,
                            {k: v for k, v in every7.log.meta.items() if k != "tick_statistics"}), params)[
        "peak_compression_mm"] != pytest.approx(reference["peak_compression_mm"], rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(rows=st.integers(1, 3000), capacity=st.integers(1, 700), chunk=st.integers(1, 900), width=st.integers(1, 4))
def test_log_builder_grows_without_losing_rows(rows, capacity, chunk, width):
    builder = LogBuilder(capacity, chunk=chunk, limit=rows)
    builder.channel("a", (width,))
    builder.channel("b", (), np.int16)
    for k in range(rows):
        if builder.count == builder.capacity:
            builder.grow()
        builder.arrays["a"][k] = k
        builder.arrays["b"][k] = k % 1000
        builder.count = k + 1
    assert builder.capacity <= max(rows, capacity)
    out = builder.finish()
    np.testing.assert_array_equal(out["a"], np.repeat(np.arange(rows, dtype=float)[:, None], width, axis=1))
    np.testing.assert_array_equal(out["b"], np.arange(rows) % 1000)


@settings(max_examples=40, deadline=None)
@given(data=st.lists(st.lists(st.floats(-1e3, 1e3), min_size=0, max_size=40), min_size=1, max_size=12))
def test_streaming_moments_equal_the_batch(data):
    moments = StreamingMoments()
    for block in data:
        moments.update(np.array(block))
    flat = np.concatenate([np.array(b, dtype=float) for b in data])
    if flat.size == 0:
        assert moments.n == 0
        return
    assert moments.std == pytest.approx(np.std(flat), rel=1e-9, abs=1e-9)
    assert (moments.min, moments.max) == (flat.min(), flat.max())


@pytest.mark.parametrize("seed", range(3))
def test_histogram_quantiles_within_their_resolution(seed):
    rng = np.random.default_rng(seed)
    x = rng.lognormal(mean=-2.0, sigma=0.8, size=20000)
    histogram = LogHistogram(1e-9, 1e3)
    for block in np.array_split(x, 7):
        histogram.update(block)
    for q in (0.5, 0.99):
        assert histogram.quantile(q) == pytest.approx(np.percentile(x, 100 * q), rel=2e-3)
    constant = LogHistogram()
    constant.update(np.full(100, 0.123456))
    assert constant.quantile(0.5) == 0.123456  # exact when every value is the same


def test_too_short_duration_is_refused_with_the_tick(params):
    with pytest.raises(ValueError, match=r"shorter than one control tick \(2 ms at 500 Hz\)"):
        _run(params, duration=0.001)


def test_log_that_cannot_fit_is_refused_before_the_controller_runs(params):
    class Untouchable:
        rate_hz = 500.0

        def reset(self, estimate):
            raise RuntimeError("the run started")

        def step(self, t, estimate, command):
            raise RuntimeError("the run started")

    with pytest.raises(ValueError, match=r"--log-every N.*N >= \d+"):
        simulate(params, "indoor", Untouchable(), duration=1e9, progress=False)
    check_log_memory(10, 1, 1000, 0.02, 500.0)  # a small log passes
    with pytest.raises(ValueError, match="log_every"):
        _run(params, duration=0.1, log_every=0)


class _StopAt:
    """The HFA, with a KeyboardInterrupt raised inside step() at tick `k_stop` (as SIGINT would)."""

    def __init__(self, inner, k_stop):
        self.inner, self.k_stop, self.k = inner, k_stop, 0
        self.rate_hz, self.timing = inner.rate_hz, inner.timing

    def reset(self, estimate):
        self.inner.reset(estimate)

    def step(self, t, estimate, command):
        if self.k == self.k_stop:
            raise KeyboardInterrupt
        self.k += 1
        return self.inner.step(t, estimate, command)


def test_interrupted_run_keeps_every_whole_tick(params):
    reference = _run(params, duration=5.0)
    with pytest.raises(RunInterrupted) as caught:
        simulate(params, "indoor", _StopAt(make_controller("hfa", params), 2100), duration=5.0, progress=False)
    partial = caught.value.result
    assert partial.meta["interrupted"] and partial.meta["interrupt_signal"] == "SIGINT"
    assert len(partial.log) == 2100 and partial.meta["simulated_s"] == pytest.approx(2100 / 500)
    for name in ("t", "p", "v", "R", "q", "tau_applied", "thrust_applied", "f_c", "contact_mode"):
        np.testing.assert_array_equal(partial.log[name], reference.log[name][:2100], err_msg=name)
    assert [e.t for e in partial.events] == [e.t for e in reference.events if e.t <= 2100 / 500]


def test_every_signal_has_a_unit_and_angles_are_radians(params, tmp_path):
    for controller, plant in (("hfa", "srb"), ("mpc", "srb"), ("hfa", "multibody")):
        result = simulate(params, "indoor", make_controller(controller, params), plant=plant, duration=0.06,
                          progress=False)
        units = {name: result.log.unit(name) for name in result.log.names}
        assert [n for n, u in units.items() if u == UNKNOWN] == [], (controller, plant)
        for name in ("roll", "pitch", "yaw", "est_roll", "q", "rpy"):
            assert units[name] == "rad"
        R = result.log["R"]
        np.testing.assert_allclose(result.log["roll"], np.arctan2(R[:, 2, 1], R[:, 2, 2]), atol=1e-12)
    path = result.log.save(tmp_path / "log.npz")
    assert RunLog.load(path).unit("f_z") == "N" and RunLog.load(path).unit("diag_tau_b_des") == "N m"
    with pytest.raises(KeyError, match="no signal"):
        RunLog.load(path).unit("roll_deg")


_PEAK_RSS = """
import os, sys
from hopopt.experiment import make_controller
from hopopt.params import load
from hopopt.sim import simulate

def rss():
    with open("/proc/self/statm") as stream:
        return int(stream.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

class Sampled:  # the controller unchanged, plus the resident memory every 200 ticks
    def __init__(self, inner):
        self.inner, self.rate_hz, self.timing, self.k, self.samples = inner, inner.rate_hz, inner.timing, 0, []
    def reset(self, estimate):
        self.inner.reset(estimate)
    def step(self, t, estimate, command):
        if self.k % 200 == 0:
            self.samples.append(rss())
        self.k += 1
        return self.inner.step(t, estimate, command)

params = load()
controller = Sampled(make_controller("hfa-onboard", params))
simulate(params, "indoor", controller, duration=0.2, progress=False)  # imports, compiled functions, first buffers
controller.samples.clear()
start = rss()
result = simulate(params, "indoor", controller, duration=float(sys.argv[1]), progress=False, log_every=int(sys.argv[2]))
peak = max(controller.samples + [rss()])  # during the loop, and with the finished log held
print(len(result.log), peak - start)
"""


def _peak_rss_growth(duration, log_every, extra_env=None):
    """(rows kept, largest growth of the resident memory in bytes, sampled during the run and after it) in a fresh process.

    Sampled from /proc/self/statm, not the process's lifetime peak, so the
    first-use compilation of the warm-up run does not mask the run's own growth.
    """
    # A fixed mmap threshold: glibc otherwise raises it after the warm-up frees large blocks, and the
    # run's arrays then reuse resident heap pages instead of showing up as growth.
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "131072", **(extra_env or {})}
    done = subprocess.run([sys.executable, "-c", _PEAK_RSS, str(duration), str(log_every)], capture_output=True,
                          text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr
    rows, growth = done.stdout.split()
    return int(rows), int(growth)


def test_memory_grows_with_the_rows_kept():
    rows_short, short = _peak_rss_growth(8.0, 1)  # 4000 rows
    rows_decimated, decimated = _peak_rss_growth(80.0, 10)  # 4000 rows of 40000 ticks
    rows_long, long = _peak_rss_growth(80.0, 1)  # 40000 rows
    assert rows_short == rows_decimated == 4000 and rows_long == 40000
    # Ten times the simulated time at the same kept rows: about the same memory (within 20 MB) ...
    assert decimated < short + 20e6, (short, decimated)
    # ... while keeping every tick costs per row what a row holds (its arrays, about 1.3 kB, a few times over).
    per_row = (long - decimated) / (rows_long - rows_decimated)
    assert 300 < per_row < 10_000, per_row


def _hopopt(*args, **popen):
    env = {**os.environ, "HOPOPT_PROGRESS_INTERVAL": "0.3", "MPLBACKEND": "Agg"}
    return subprocess.Popen([sys.executable, "-m", "hopopt.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **popen)


def _wait_for_progress(process, seconds=240):
    """Read stderr until the first progress line (the run is in its loop); return what was read."""
    lines = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line:
            break
        lines.append(line)
        if "s simulated" in line:
            return "".join(lines)
    process.kill()
    raise AssertionError("no progress line: " + "".join(lines))


@pytest.mark.parametrize("signum, status, figures", [(signal.SIGINT, 130, False), (signal.SIGTERM, 143, True)])
def test_signal_during_a_run_writes_what_was_computed(tmp_path, signum, status, figures):
    out = tmp_path / "run"
    process = _hopopt("run", "indoor", "--duration", "1000", "--out", str(out), *([] if figures else ["--no-figures"]))
    progress = _wait_for_progress(process)
    assert "x real time" in progress and "ETA" in progress  # printed without a TTY
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=240)
    assert process.returncode == status, stderr
    assert f"interrupted by {signal.Signals(signum).name}" in stderr and str(out) in stderr
    assert "Traceback" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["interrupt_signal"] == signal.Signals(signum).name
    log = RunLog.load(out)
    assert 0 < summary["duration_s"] < 1000 and len(log) == round(summary["duration_s"] * 500)
    assert (out / "params.json").exists()
    assert (out / "run.png").exists() == figures


def test_no_tty_progress_and_too_short_duration_on_the_command_line(tmp_path):
    process = _hopopt("run", "indoor", "--duration", "0.001", "--out", str(tmp_path / "short"))
    _, stderr = process.communicate(timeout=240)
    assert process.returncode == 1 and "shorter than one control tick" in stderr and "Traceback" not in stderr
    assert not (tmp_path / "short").exists()


def test_signal_during_a_comparison_keeps_the_finished_runs(tmp_path):
    out = tmp_path / "compare"
    process = _hopopt("compare", "indoor", "--controllers", "hfa", "--seeds", "0-40", "--duration", "1", "--out", str(out))
    deadline = time.monotonic() + 240
    seen = []
    while time.monotonic() < deadline:  # until the engine's progress line reports two finished runs
        line = process.stderr.readline()
        seen.append(line)
        if not line or any(f" {n}/41 runs" in line for n in range(2, 41)):
            break
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=240)
    assert process.returncode == 130, "".join(seen) + stderr
    assert "interrupted by SIGINT after" in stderr and "Traceback" not in stderr
    record = json.loads((out / "interrupted.json").read_text())
    assert record["interrupted"] and 2 <= record["runs_finished"] < 41 and record["runs_total"] == 41
    assert len(record["logs"]) == record["runs_finished"]
    for relative in record["logs"]:
        log = RunLog.load(out / relative)
        assert len(log) == 500 and not log.meta["interrupted"]  # whole runs only
    table = json.loads((out / "compare.json").read_text())
    assert table  # the comparison over the finished seeds


def test_first_use_compilation_says_what_it_does_without_a_tty(tmp_path):
    env = {**os.environ, "HOPOPT_CACHE_DIR": str(tmp_path / "cache"), "MPLBACKEND": "Agg"}
    code = ("from hopopt.params import load; from hopopt.sim import ControllerOff, simulate; "
            "simulate(load(), 'indoor', ControllerOff(), duration=0.002, progress=False)")
    first = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert first.returncode == 0, first.stderr
    assert "compiling " in first.stderr and "(first use, cached in " in first.stderr and str(tmp_path) in first.stderr
    again = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0 and "compiling" not in again.stderr  # cached: silent


def test_a_signal_during_a_finalizer_is_not_lost():
    """A SIGINT that lands inside a __del__ (a twin's workspace freed by the garbage collector) still stops the run."""
    import os
    import signal
    import time

    from hopopt.interrupts import SignalInterrupt, stop_on_signals

    seen = []

    class FreedByTheCollector:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)  # the handler runs at the next bytecode, inside this __del__
            for _ in range(1000):
                seen.append(None)
            seen.clear()

    with stop_on_signals() as state:
        with pytest.raises(SignalInterrupt) as stop:
            FreedByTheCollector()  # dropped at once: __del__ runs here
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:  # the run goes on; the signal must arrive again, outside __del__
                time.sleep(0.001)
    assert stop.value.signal_name == "SIGINT" and state["received"] == "SIGINT"
