"""The MPC baselines in closed loop: the held plan through a late solve, the late-tick counters,
`nmpc-full`, and both baselines on the multibody plant (modeled timing: deterministic outcomes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hopopt.analysis.metrics import hop_touchdowns, summarize, timing_counts
from hopopt.hfa import HFAController
from hopopt.interface import Command
from hopopt.mpc import ConvexMPCController, load_settings, make_controller, with_overrides
from hopopt.sim import simulate
from hopopt.timing import ComputeClock, ComputeTiming, LatencyDistribution

from test_mpc_convex import SCENARIO, stance_estimate

PERIOD = 0.002


class _ScriptedClock(ComputeClock):
    """Solve latencies from a list (s), in order; zero tick latency."""

    def __init__(self, solve_latencies):
        super().__init__(ComputeTiming(solve=LatencyDistribution("fixed", 1.0, None, "test")))
        self.latencies = list(solve_latencies)

    def tick_latency(self, measured_s):
        return 0.0

    def solve_latency(self, measured_s):
        return self.latencies.pop(0)


def test_a_late_solve_keeps_the_last_plan_and_is_counted(params):
    """Solve 1 (1 ms) arrives on the next tick; solve 2 (50 ms > the 10 ms deadline) is abandoned at +10 ms.

    Meanwhile, and on the abandonment tick (a fallback), the actuation is the
    first plan's interval at t; the next solve starts right after and its plan
    replaces the held one when it arrives.
    """
    ctrl = ConvexMPCController(params, with_overrides(load_settings(), {"loop.solve_deadline_ms": 10.0}))
    ctrl.bind_clock(_ScriptedClock([1e-3, 50e-3, 1e-3, 1e-3, 1e-3]))
    est = stance_estimate(ctrl.leg, params)
    ctrl.reset(est)
    acts, plans = [], []
    for k in range(12):
        acts.append(ctrl.step(PERIOD * k, est, Command()))
        plans.append(ctrl.plan)
    d = [a.diagnostics for a in acts]
    assert d[0]["solved_this_tick"] and d[0]["fallback"] and not d[0]["plan_arrived"]  # no plan yet: the safe allocation
    assert d[1]["plan_arrived"]
    started = [k for k in range(12) if d[k]["solved_this_tick"]]
    solve_period = 1.0 / ctrl.settings.loop.solve_rate_hz
    k_late = started[1]
    assert PERIOD * k_late >= solve_period - 1e-9  # the periodic solve
    k_abandon = k_late + math.ceil(10e-3 / PERIOD - 1e-9)
    assert [k for k in range(12) if d[k]["late_solution"]] == [k_abandon]
    # Every tick from the first arrival to the abandonment applies the first plan: its thrusts at t.
    for k in range(2, k_abandon + 1):
        assert not d[k]["plan_arrived"]
        assert d[k]["plan_age_s"] == pytest.approx(PERIOD * k)  # solved at t = 0: the same plan, older
        assert plans[k] is plans[1]
        np.testing.assert_allclose(acts[k].thrusts, np.clip(plans[1].inputs_at(PERIOD * k)[3:], 0, params.robot.limits.t_max))
    assert d[k_abandon]["fallback"] and d[k_abandon]["late_solutions_total"] == 1
    assert not any(d[k]["fallback"] for k in range(1, k_abandon))
    # The solve after the abandoned one starts on the abandonment tick and its plan arrives on the next.
    assert d[k_abandon]["solved_this_tick"] and d[k_abandon + 1]["plan_arrived"]
    assert d[k_abandon + 1]["plan_age_s"] == pytest.approx(PERIOD)
    assert d[-1]["solves_total"] == len(started) and d[-1]["fallbacks_total"] == 2  # tick 0 and the abandonment


def test_late_ticks_are_the_ticks_whose_latency_reaches_the_period(params):
    """A lognormal tick latency with its 99th percentile past the period: late ticks counted, dropped, summarized."""
    timing = ComputeTiming(tick=LatencyDistribution("lognormal", 1.2, 2.5, "test"))
    ctrl = HFAController(params)
    ctrl.timing = timing
    log = simulate(params, "indoor", ctrl, duration=0.6, progress=False).log
    late = log["late_tick"].astype(bool)
    # Independent recount from the logged delays: the link delay plus the tick latency at or past 2 ms.
    assert np.array_equal(late, log["delay_s"] >= PERIOD)
    # The fraction against the lognormal model (median 1.2 ms, p99 2.5 ms, link delay about 0.2 ms):
    sigma = math.log(2.5 / 1.2) / 2.3263478740408408
    from scipy.stats import norm

    p_late = 1 - norm.cdf(math.log((PERIOD - 0.2e-3) / 1.2e-3) / sigma)
    n = len(late)
    assert abs(late.mean() - p_late) < 4 * math.sqrt(p_late * (1 - p_late) / n) + 0.01
    counts = timing_counts(log)
    assert counts["late_ticks"] == late.sum() == log.meta["late_ticks"] > 0
    summary = summarize(log, params)
    assert summary["late_ticks"] == counts["late_ticks"] and summary["fallback_ticks"] >= summary["late_ticks"]
    # A dropped tick leaves the previous actuation applied: tau_applied does not change on it.
    k = np.flatnonzero(late[1:])[0] + 1
    assert np.array_equal(log["tau_applied"][k], log["tau_applied"][k - 1])


def test_nmpc_full_hops_in_place_in_closed_loop(params, tmp_path):
    """Full NMPC solves (ipopt) with zero solve latency and no deadline: every plan applied, the robot hops and levels."""
    path = tmp_path / "hop_in_place.toml"
    path.write_text(SCENARIO)
    settings = with_overrides(load_settings(), {"loop.solve_deadline_ms": math.inf})
    zero_solve = ComputeTiming(tick=LatencyDistribution("fixed", 0.0, None, "test"), solve=LatencyDistribution("fixed", 0.0, None, "test"))
    ctrl = make_controller("nmpc_full", params, settings=settings, timing=zero_solve)
    result = simulate(params, str(path), ctrl, duration=0.9, progress=False)
    log = result.log
    assert not result.fell
    assert len(hop_touchdowns(log)) >= 2
    assert not log["diag_solver_failed"].any() and not log["diag_late_solution"].any()
    # Apex of the complete flight near h_des (the NMPC's apex cost), attitude levelled from the 4 / -3 deg start.
    from hopopt.analysis.metrics import flights

    apexes = [log["p_z"][(log["t"] > a) & (log["t"] < b)].max() for a, b in flights(log)]
    assert apexes and all(abs(z - params.hfa.h_des) < 0.05 for z in apexes), apexes
    assert np.degrees(np.abs(log["roll"][-50:])).max() < 4.0


@pytest.mark.parametrize("name", ["mpc", "nmpc"])
def test_baselines_hop_on_the_multibody_plant(params, name):
    """Convex MPC and NMPC (RTI), packaged modeled timing, on the multibody plant: the first hops, no fall."""
    result = simulate(params, "indoor", make_controller(name, params), plant="multibody", duration=1.2, progress=False)
    log = result.log
    assert not result.fell, result.meta.get("fall_reason")
    assert len(hop_touchdowns(log)) >= 2 and log.events_named("liftoff")
    assert log["closure_residual"].max() < 1e-6
    # In stance the applied hip torques are eq:leg_mapping of the commanded force through the measured leg.
    stance = (log["phase"] > 0.5) & (log["diag_fallback"] == 0) & (log["late_tick"] == 0)
    assert stance.sum() > 20
    assert np.all(np.abs(log["tau_cmd"][stance]) <= params.robot.limits.tau_max + 1e-9)
    # Modeled timing: the run is a function of its seed.
    again = simulate(params, "indoor", make_controller(name, params), plant="multibody", duration=0.4, progress=False).log
    # (to round-off: two fresh controllers differ in the last bits of BLAS and solver arithmetic)
    np.testing.assert_allclose(again["p"], log["p"][: len(again["p"])], rtol=1e-12, atol=1e-15)
