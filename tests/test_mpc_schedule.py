"""Contact schedule of the MPC baselines: ballistic flight, the stance template against an independent integration, the grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad, solve_ivp

from hopopt.hfa.planner import HFAPlanner
from hopopt.mpc.schedule import PhaseKind, SchedulePredictor
from hopopt.mpc.settings import MPCSettings


@pytest.fixture(scope="module")
def predictor(params):
    return SchedulePredictor(params, MPCSettings())


@pytest.fixture(scope="module")
def heights(params):
    l0, delta = params.robot.l0, params.hfa.delta_td
    return {"liftoff_height_now": l0, "touchdown_height": l0 - delta, "liftoff_height_next": l0}


def test_flight_is_ballistic_with_the_baseline_thrust(params, predictor, heights):
    g_eff = params.robot.gravity - params.robot.limits.T_base / params.robot.mass
    z0, v0 = 0.55, 1.2
    s = predictor.predict(0, z0, v0, params.hfa.h_des, **heights)
    flight = s.segments[0]
    assert flight.kind == PhaseKind.FLIGHT
    # Analytic apex and touchdown of z0 + v0 t - g_eff t^2 / 2.
    t_apex = v0 / g_eff
    z_apex = z0 + v0**2 / (2 * g_eff)
    t_td = (v0 + math.sqrt(v0**2 + 2 * g_eff * (z0 - heights["touchdown_height"]))) / g_eff
    assert flight.t_apex == pytest.approx(t_apex, rel=1e-12)
    assert flight.z_apex == pytest.approx(z_apex, rel=1e-12)
    assert flight.t_end == pytest.approx(t_td, rel=1e-12)
    assert flight.v_end == pytest.approx(v0 - g_eff * t_td, rel=1e-12)
    assert flight.z_end == pytest.approx(heights["touchdown_height"], abs=1e-12)
    # The apex is a grid node, half the flight's steps on each side.
    k = s.apex_nodes[0]
    assert s.t_nodes[k] == pytest.approx(t_apex, rel=1e-12)
    assert k == MPCSettings().schedule.flight_steps // 2
    assert s.z_ref[k] == pytest.approx(z_apex, rel=1e-12)
    assert s.apex_heights[0] == pytest.approx(z_apex)


def test_falling_flight_has_no_apex_node_ahead(params, predictor, heights):
    s = predictor.predict(0, 0.60, -1.0, params.hfa.h_des, **heights)
    assert s.segments[0].t_apex == 0.0
    assert all(s.t_nodes[k] > s.segments[0].t_end for k in s.apex_nodes)


def test_stance_template_matches_an_independent_integration_of_the_hfa_law(params, predictor, heights):
    """The schedule's stance (CasADi RK4 of eq:push_impedance_energy) against scipy's RK45 on the HFA planner's numpy law."""
    planner = HFAPlanner(params)
    m, g = params.robot.mass, params.robot.gravity
    T = params.robot.limits.T_base
    h_des = params.hfa.h_des
    z0, v0 = heights["touchdown_height"], -2.1
    z_lo = heights["liftoff_height_now"]

    def rhs(_, y):
        return [y[1], (planner.vertical_force(y[0], y[1], h_des).f_cz_des + T) / m - g]

    def liftoff(_, y):
        return y[0] - z_lo

    liftoff.terminal = True
    liftoff.direction = 1
    ref = solve_ivp(rhs, (0.0, 0.4), [z0, v0], events=liftoff, rtol=1e-10, atol=1e-12, max_step=1e-3)
    t_lo = ref.t_events[0][0]
    v_lo = ref.y_events[0][0][1]
    s = predictor.predict(1, z0, v0, h_des, **heights)
    stance = s.segments[0]
    assert stance.kind == PhaseKind.STANCE
    # Linear interpolation of the crossing between 2 ms samples: O(dt^2) in time.
    assert stance.t_end == pytest.approx(t_lo, abs=2e-5)
    assert stance.v_end == pytest.approx(v_lo, rel=2e-3)
    # Mean template force over each stance interval against quadrature of the law along the reference.
    sol = solve_ivp(rhs, (0.0, t_lo), [z0, v0], dense_output=True, rtol=1e-10, atol=1e-12, max_step=1e-3)
    for k in np.flatnonzero(s.stance & (s.segment_of_step == 0)):
        a, b = s.t_nodes[k], s.t_nodes[k + 1]
        mean = quad(lambda t: planner.vertical_force(*sol.sol(t), h_des).f_cz_des, a, b, limit=200)[0] / (b - a)
        assert s.f_z_ref[k] == pytest.approx(mean, rel=5e-3, abs=0.5)
    # The flight after it starts where the stance ends.
    assert s.segments[1].t_start == stance.t_end
    assert s.segments[1].v_start == pytest.approx(stance.v_end)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    phase=st.sampled_from([0, 1]),
    z=st.floats(0.40, 0.80),
    v=st.floats(-2.5, 2.5),
)
def test_grid_covers_a_full_hop_with_events_on_nodes(params, predictor, heights, phase, z, v):
    if phase == 1:
        z = min(z, 0.46)
    s = predictor.predict(phase, z, v, params.hfa.h_des, **heights)
    cfg = MPCSettings().schedule
    assert s.N == MPCSettings().horizon_steps(phase)
    assert np.all(s.dt > 0) and s.t_nodes[0] == 0.0
    assert np.allclose(np.cumsum(s.dt), s.t_nodes[1:])
    kinds = [seg.kind for seg in s.segments]
    assert kinds[0] == phase and kinds[1] != kinds[0] and kinds[2] == kinds[0]
    # The horizon holds the rest of this phase plus one whole stance and one whole flight.
    full = s.segments[1].duration + s.segments[2].duration
    assert s.horizon_s >= full - 1e-12
    for seg in s.segments:
        steps = s.segment_of_step == s.segments.index(seg)
        n = cfg.stance_steps if seg.kind == PhaseKind.STANCE else cfg.flight_steps
        assert steps.sum() == n
        assert np.all(s.stance[steps] == (seg.kind == PhaseKind.STANCE))
        # Phase boundaries are nodes.
        assert np.any(np.isclose(s.t_nodes, seg.t_end, rtol=0, atol=1e-12))
        assert seg.duration >= cfg.min_phase_duration - 1e-12
    assert np.all(s.f_z_ref[~s.stance] == 0) and np.all(s.f_z_ref >= 0)
    assert len(s.liftoff_nodes) == sum(k == PhaseKind.STANCE for k in kinds)


def test_bad_inputs_raise(params, predictor, heights):
    with pytest.raises(ValueError, match="phase"):
        predictor.predict(2, 0.5, 0.0, 0.664, **heights)
    with pytest.raises(ValueError, match="z must be finite"):
        predictor.predict(0, math.nan, 0.0, 0.664, **heights)
    with pytest.raises(ValueError, match="touchdown_height must be positive"):
        predictor.predict(0, 0.5, 0.0, 0.664, 0.46, -0.1, 0.46)
    with pytest.raises(TypeError):
        predictor.predict(0, "0.5", 0.0, 0.664, **heights)
