"""Compute timing (`hopopt.timing`): the latency models, the clock, and how the loop and the MPCs apply them.

Analytic checks: a fixed tick latency shifts a torque step by exactly that
time (the joint rate after the step tick is tau / J_m (T - latency)); an
actuation that can never arrive in its tick leaves the robot exactly as
without a controller; a fixed solve latency makes each MPC plan arrive on the
first tick at or after it; a latency above the deadline means no plan is ever
applied. And the point of modeled timing: the same run is bit-identical on
an idle process and while other processes load the CPU.
"""

from __future__ import annotations

import math
import multiprocessing

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hopopt.interface import Actuation
from hopopt.sim import ControllerOff, simulate
from hopopt.timing import (
    ZERO_TIMING,
    ComputeClock,
    ComputeTiming,
    LatencyDistribution,
    TimingError,
    load_timing,
    run_timing,
    timing_table,
)

FLOOR = '[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8\n'
STILL = "[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n"
PERIOD = 0.002


def _scenario(tmp_path, text, name="case"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return str(path)


def _fixed(ms: float) -> LatencyDistribution:
    return LatencyDistribution("fixed", ms, None, "test")


# --------------------------------------------------------------------------- #
# The latency models
# --------------------------------------------------------------------------- #


def test_lognormal_draws_have_the_given_median_and_p99():
    latency = LatencyDistribution("lognormal", 1.58, 2.60, "test")
    rng = np.random.default_rng(1)
    draws = np.array([latency.sample(rng) for _ in range(40000)])
    assert np.median(draws) == pytest.approx(1.58e-3, rel=0.01)
    assert np.percentile(draws, 99) == pytest.approx(2.60e-3, rel=0.03)
    assert latency.quantile(0.5) == pytest.approx(1.58e-3, rel=1e-12)
    assert latency.quantile(0.99) == pytest.approx(2.60e-3, rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(median=st.floats(1e-3, 50.0), ratio=st.floats(1.01, 20.0), p=st.floats(0.01, 0.99))
def test_quantiles_are_monotone_and_pass_through_median_and_p99(median, ratio, p):
    latency = LatencyDistribution("lognormal", median, median * ratio, "test")
    assert latency.quantile(0.5) == pytest.approx(median * 1e-3, rel=1e-9)
    assert latency.quantile(0.99) == pytest.approx(median * ratio * 1e-3, rel=1e-9)
    assert latency.quantile(min(p + 0.005, 0.999)) > latency.quantile(p) > 0


def test_fixed_latency_draws_nothing_from_the_stream():
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    assert _fixed(0.4).sample(rng) == pytest.approx(0.4e-3)
    assert rng.bit_generator.state == before


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"model": "gamma"}, "latency.model"),
        ({"model": "lognormal", "median_ms": 1.0}, "latency.p99_ms"),
        ({"model": "lognormal", "median_ms": 2.0, "p99_ms": 1.0}, "latency.p99_ms"),
        ({"median_ms": -1.0}, "latency.median_ms"),
        ({"median_ms": math.nan}, "latency.median_ms"),
        ({"median_ms": True}, "latency.median_ms"),
        ({"median_ms": 1.0, "p99_ms": 2.0}, "latency.p99_ms"),
        ({"source": " "}, "latency.source"),
    ],
)
def test_bad_latency_is_rejected_naming_the_key(kwargs, key):
    with pytest.raises(TimingError, match=f"^{key}"):
        LatencyDistribution(**{"source": "test", **kwargs})


def test_with_values_names_the_key_and_validates():
    timing = load_timing("mpc")
    faster = timing.with_values({"solve.median_ms": 1.0, "mode": "wallclock"})
    assert faster.solve.median_ms == 1.0 and faster.mode == "wallclock" and faster.tick == timing.tick
    with pytest.raises(TimingError, match=r"^timing.solve.p99_ms"):
        timing.with_values({"solve.median_ms": 5.0})  # above its p99
    with pytest.raises(TimingError, match=r"^timing.tick.speed"):
        timing.with_values({"tick.speed": 1.0})
    with pytest.raises(TimingError, match=r"^timing.mode"):
        timing.with_values({"mode": "realtime"})
    with pytest.raises(TimingError, match="no solve stage"):
        load_timing("hfa").with_values({"solve.median_ms": 1.0})


def test_packaged_table_has_every_builtin_controller_with_sources():
    from hopopt.experiment import CONTROLLERS

    table = timing_table()
    assert set(table) == set(CONTROLLERS)
    for name, timing in table.items():
        assert timing.mode == "modeled"
        assert "benchmarks/" in timing.tick.source, name
        assert (timing.solve is None) == name.startswith("hfa"), name


def test_bad_timing_file_names_the_key(tmp_path):
    path = tmp_path / "timing.toml"
    path.write_text('[hfa]\ntick = { model = "fixed", median_ms = 0.1, source = "x" }\nsolve = { median_ms = -1, source = "x" }\n')
    with pytest.raises(TimingError, match=r"^hfa.solve.median_ms"):
        timing_table(path)
    path.write_text('[hfa]\ntick = { model = "fixed", median_ms = 0.1, source = "x", jitter = 2 }\n')
    with pytest.raises(TimingError, match=r"^hfa.tick.jitter"):
        timing_table(path)
    path.write_text("[hfa]\n")
    with pytest.raises(TimingError, match=r"^hfa.tick"):
        timing_table(path)


def test_clock_streams_are_separate_and_wallclock_returns_the_measurement():
    timing = ComputeTiming(tick=LatencyDistribution("lognormal", 0.1, 0.3, "t"), solve=LatencyDistribution("lognormal", 2.0, 3.0, "t"))
    a, b = ComputeClock(timing, np.random.default_rng(3)), ComputeClock(timing, np.random.default_rng(3))
    ticks_a = [a.tick_latency(99.0) for _ in range(20)]
    ticks_b = []
    for _ in range(20):
        b.solve_latency(99.0)  # solves in between do not shift the tick draws
        ticks_b.append(b.tick_latency(99.0))
    assert ticks_a == ticks_b and max(ticks_a) < 1e-3
    wall = ComputeClock(timing.with_values({"mode": "wallclock"}), np.random.default_rng(3))
    assert wall.tick_latency(0.0123) == 0.0123 and wall.solve_latency(0.0456) == 0.0456
    assert ComputeClock(ZERO_TIMING).solve_latency(1.0) == 0.0


def test_run_timing_defaults_and_overrides():
    assert run_timing(ControllerOff()) == ZERO_TIMING  # declares none: zero compute latency
    assert run_timing(ControllerOff(), "wallclock").mode == "wallclock"
    with pytest.raises(ValueError, match="timing must be one of"):
        run_timing(ControllerOff(), "fast")


# --------------------------------------------------------------------------- #
# The loop applies the tick latency
# --------------------------------------------------------------------------- #


class _TorqueStep:
    """Zero until tick k0, then a constant hip torque; a fixed modeled tick latency."""

    rate_hz = 500.0

    def __init__(self, k0, tau, latency_ms):
        self.k0, self.tau, self.k = k0, np.array(tau, float), 0
        self.timing = ComputeTiming(tick=_fixed(latency_ms))

    def reset(self, estimate):
        self.k = 0

    def step(self, t, estimate, command):
        out = self.tau.copy() if self.k >= self.k0 else np.zeros(3)
        self.k += 1
        return Actuation(tau_m=out, thrusts=np.zeros(3), diagnostics={})


def test_fixed_tick_latency_delays_the_actuation_by_exactly_that(params, tmp_path):
    """Flight, torque step at tick k0 with a 0.7 ms compute latency: J_m qd gains tau (T - 0.7 ms) over that tick."""
    path = _scenario(tmp_path, 'duration_s = 0.05\nsensing = "ideal"\n[initial]\napex_height_m = 3.0\n' + STILL + FLOOR)
    k0, tau = 5, np.array([0.01, -0.02, 0.005])
    log = simulate(params, path, _TorqueStep(k0, tau, 0.7), progress=False).log
    J_m = params.robot.leg.motor_armature
    assert np.all(log["compute_latency_s"] == pytest.approx(0.7e-3)) and np.all(log["delay_s"] == log["compute_latency_s"])
    assert np.all(log["qd"][: k0 + 1] == 0.0)
    assert log["qd"][k0 + 1] == pytest.approx(tau / J_m * (PERIOD - 0.7e-3), rel=1e-9)
    assert log["qd"][k0 + 3] - log["qd"][k0 + 2] == pytest.approx(tau / J_m * PERIOD, rel=1e-9)
    assert not log["late_tick"].any() and log.meta["timing"]["tick"]["median_ms"] == 0.7


def test_an_actuation_that_never_arrives_in_its_tick_is_no_actuation(params, tmp_path):
    """Latency of one period: every tick is late and dropped, so the robot moves exactly as with no controller."""
    path = _scenario(tmp_path, 'duration_s = 0.3\nsensing = "ideal"\n[initial]\nrpy_deg = [3.0, 0.0, 0.0]\n' + STILL + FLOOR)
    late = simulate(params, path, _TorqueStep(0, [0.5, -0.5, 0.2], 2.0), progress=False).log
    off = simulate(params, path, ControllerOff(), progress=False).log
    assert late["late_tick"].all()
    for name in ("p", "v", "R", "omega", "q", "qd", "tau_applied"):
        assert np.array_equal(late[name], off[name]), name
    from hopopt.analysis.metrics import timing_counts

    counts = timing_counts(late)
    assert counts["late_ticks"] == counts["fallback_ticks"] == len(late) and counts["fallback_fraction"] == 1.0


# --------------------------------------------------------------------------- #
# The MPCs: plans arrive after the solve latency, late ones never
# --------------------------------------------------------------------------- #


def _mpc(params, solve_ms, deadline_ms=10.0):
    from hopopt.mpc import ConvexMPCController, load_settings, with_overrides

    timing = ComputeTiming(tick=_fixed(0.0), solve=_fixed(solve_ms))
    return ConvexMPCController(params, with_overrides(load_settings(), {"loop.solve_deadline_ms": deadline_ms}), timing)


def test_mpc_plan_arrives_on_the_first_tick_after_its_latency(params):
    log = simulate(params, "indoor", _mpc(params, 3.1), duration=0.4, sensing="ideal", progress=False).log
    started = np.flatnonzero(log["diag_solved_this_tick"] > 0)
    arrived = np.flatnonzero(log["diag_plan_arrived"] > 0)
    assert len(started) >= 20
    lag = math.ceil(3.1e-3 / PERIOD - 1e-9)  # 2 ticks
    assert np.array_equal(arrived, started[: len(arrived)] + lag)
    assert len(started) - len(arrived) <= 1  # only the last one may still be running
    assert np.all(log["diag_solve_latency_s"][started] == pytest.approx(3.1e-3))
    # One solve at a time: none starts while another runs.
    pending = log["diag_solve_pending"] > 0
    assert not np.any(np.diff(started) < lag)
    assert np.all(pending[started][: len(arrived)])
    assert log.meta["late_ticks"] == 0 and not log["diag_late_solution"].any()


def test_mpc_solves_over_the_deadline_are_never_applied(params):
    log = simulate(params, "indoor", _mpc(params, 4.0, deadline_ms=3.0), duration=0.3, sensing="ideal", progress=False).log
    from hopopt.analysis.metrics import timing_counts

    started = np.flatnonzero(log["diag_solved_this_tick"] > 0)
    late = np.flatnonzero(log["diag_late_solution"] > 0)
    assert not log["diag_plan_arrived"].any()
    # Abandoned at the deadline: 3 ms = 1.5 ticks, so found on the 2nd tick after the start.
    assert np.array_equal(late, started[: len(late)] + 2)
    counts = timing_counts(log)
    assert counts["late_solutions"] == len(late) >= 10
    assert counts["fallback_ticks"] == len(log)  # no plan ever: the safe allocation on every tick


def test_wallclock_mode_uses_the_measured_solve_time(params):
    from hopopt.mpc import ConvexMPCController

    log = simulate(params, "indoor", ConvexMPCController(params), duration=0.2, sensing="ideal", progress=False,
                   timing="wallclock").log  # fmt: skip
    started = log["diag_solved_this_tick"] > 0
    assert log.meta["timing_mode"] == "wallclock"
    assert np.allclose(log["diag_solve_latency_s"][started], 1e-6 * log["diag_wall_solve_time_us"][started], rtol=1e-12)
    assert np.allclose(log["compute_latency_s"], 1e-6 * log["wall_controller_step_us"], rtol=1e-12)


# --------------------------------------------------------------------------- #
# Modeled timing: the same run under load is the same run
# --------------------------------------------------------------------------- #


def _burn(stop):
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2**31


def _reproducible(log) -> dict:
    return {name: np.asarray(log[name]) for name in log.reproducible_names}


@pytest.mark.slow
def test_modeled_runs_are_bit_identical_under_cpu_load(params):
    from hopopt.experiment import make_controller

    def runs():
        return {name: simulate(params, "indoor", make_controller(name, params), duration=0.5, progress=False).log
                for name in ("hfa", "mpc", "nmpc")}  # fmt: skip

    idle = runs()
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    burners = [ctx.Process(target=_burn, args=(stop,), daemon=True) for _ in range(2)]
    for process in burners:
        process.start()
    try:
        loaded = runs()
    finally:
        stop.set()
        for process in burners:
            process.join(10)
    for name in idle:
        a, b = _reproducible(idle[name]), _reproducible(loaded[name])
        assert a.keys() == b.keys()
        for key in a:
            assert np.array_equal(a[key], b[key], equal_nan=True), (name, key)
        assert [(e.t, e.name) for e in idle[name].events] == [(e.t, e.name) for e in loaded[name].events]
        assert idle[name]["compute_latency_s"].min() > 0  # the latencies are modeled, not zero
    # The wall-clock diagnostics did differ (they are measured), which is why they are kept apart.
    assert not np.array_equal(idle["mpc"]["wall_controller_step_us"], loaded["mpc"]["wall_controller_step_us"])
