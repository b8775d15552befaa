"""NMPC: its model against the SRB step, the full solve to tolerance, the same problem as the convex MPC, RTI in the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hopopt.analysis.metrics import hop_touchdowns
from hopopt.interface import Command
from hopopt.models import so3
from hopopt.mpc.convex import ConvexSRBMPC, SolverStatus, friction_polygon
from hopopt.mpc.nmpc import NMPC, NMPCController, R_to_quat, _quat_to_R_np
from hopopt.mpc.settings import load_settings, with_overrides
from hopopt.sim import simulate
from hopopt.timing import ZERO_TIMING

from test_mpc_convex import SCENARIO, flight_estimate, stance_estimate

TOLERANCE = 1e-6  # the documented full-solve KKT tolerance (nmpc.full.tolerance)


def _settings(**overrides):
    return with_overrides(load_settings(), {"loop.solve_deadline_ms": math.inf, **overrides})


@pytest.fixture(scope="module")
def rti(params):
    return NMPCController(params, _settings(), mode="rti", timing=ZERO_TIMING)


@pytest.fixture(scope="module")
def full(params):
    return NMPC(params, _settings(), mode="full")


def _problem(ctrl, est, command=Command()):
    ctrl.reset(est)
    return ctrl.build(0.0, est, command, int(ctrl.fsm.phase), ctrl._leg_state(est.q, est.R))


def test_quaternion_model_agrees_with_the_srb_step(params, full):
    """The NMPC's RK4 on (p, v, q, omega) against SRBModel's RKMK4 on SO(3): two integrators of the same dynamics."""
    rng = np.random.default_rng(1)
    model = full.model
    for _ in range(4):
        R = so3.exp(rng.normal(size=3) * 0.3)
        p, v, omega = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3) * 2
        t = np.array([1.0, 4.0, 2.5])
        dt = 0.005
        # Flight (f_c = 0): the same ODE, two fourth-order integrators.
        x = np.concatenate([p, v, R_to_quat(R), omega])
        nxt = np.array(full.dynamics(x, np.concatenate([np.zeros(3), t]), np.zeros(3), dt)).ravel()
        ref = model.step(p, v, R, omega, np.zeros(3), t, np.zeros(3), dt)
        np.testing.assert_allclose(nxt[0:3], ref.p, atol=1e-10)
        np.testing.assert_allclose(nxt[3:6], ref.v, atol=1e-10)
        np.testing.assert_allclose(nxt[10:13], ref.omega, atol=1e-8)
        assert np.linalg.norm(so3.log(ref.R.T @ _quat_to_R_np(nxt[6:10]))) < 1e-9
        # Stance: the NMPC's moment arm follows the CoM (r_c = foot - p); against many small
        # SRB steps with the arm refreshed at each substep's midpoint.
        f_c = np.array([5.0, -3.0, 200.0])
        foot = p + np.array([0.01, -0.02, -0.44])
        nxt = np.array(full.dynamics(x, np.concatenate([f_c, t]), foot, dt)).ravel()
        fixed_arm = model.step(p, v, R, omega, f_c, t, foot - p, dt)
        state, h = (p, v, R, omega), dt / 200
        for _ in range(200):
            s = model.step(*state, f_c, t, foot - (state[0] + 0.5 * h * state[1]), h)
            state = (s.p, s.v, s.R, s.omega)
        np.testing.assert_allclose(nxt[0:3], state[0], atol=1e-9)
        np.testing.assert_allclose(nxt[3:6], state[1], atol=1e-8)
        moving_arm_effect = np.abs(fixed_arm.omega - state[3]).max()
        assert moving_arm_effect > 1e-3  # the arm's motion matters over one interval...
        np.testing.assert_allclose(nxt[10:13], state[3], atol=1e-3 * moving_arm_effect)  # ... and is integrated
        assert np.linalg.norm(so3.log(state[2].T @ _quat_to_R_np(nxt[6:10]))) < 1e-7


@pytest.mark.parametrize("case", ["stance", "flight"])
def test_full_solve_converges_and_meets_every_constraint(params, rti, full, case):
    leg = rti.leg
    est = (
        stance_estimate(leg, params, offset_xy=(0.02, -0.01), rpy=(0.06, -0.04, 0.3), v=(0.2, 0.0, -1.8), omega=(0.5, 0.2, 0.0))
        if case == "stance"
        else flight_estimate(leg, params, z=0.60, rpy=(0.05, 0.03, 0.0), v=(0.1, 0.0, 0.6), omega=(0.3, -0.2, 0.0))
    )
    problem = _problem(rti, est)
    result = full.solve(problem)
    stats = full.layout(problem.phase).solver.stats()
    assert result.status == SolverStatus.SOLVED and stats["success"], stats["return_status"]
    plan = result.plan
    # Continuity of the multiple-shooting solution under the NMPC's own model.
    assert np.abs(full.defects(problem, plan)).max() < 1e-6
    lim = params.robot.limits
    rows = friction_polygon(8, lim.mu)
    for k in range(problem.N):
        f, t = plan.f_c[k], plan.thrusts[k]
        assert np.all(t >= -1e-6) and np.all(t <= lim.t_max + 1e-6)
        if problem.schedule.stance[k]:
            assert f[2] >= -1e-6 and np.all(rows @ f <= 1e-5)
            # eq:leg_mapping with the leg Jacobian by central differences of the FK at the foot the
            # problem predicts for interval k (the measured q for k = 0), not the problem's own rows.
            q_k = est.q if k == 0 else leg.ik(problem.reference.p_foot_body[k])
            eps = 1e-6
            J = np.column_stack([(leg.fk(q_k + eps * e) - leg.fk(q_k - eps * e)) / (2 * eps) for e in np.eye(3)])
            R_k = est.R if k == 0 else plan.R[k]
            tau = -J.T @ R_k.T @ f
            assert np.max(np.abs(tau)) <= problem.tau_bound * (1 + 1e-6) + 1e-6
            assert problem.tau_bound <= lim.tau_max
        else:
            assert np.array_equal(f, np.zeros(3))
    # The first interval's torque with the measured q and R.
    if case == "stance":
        tau0 = -leg.jacobian(est.q).T @ est.R.T @ plan.f_c[0]
        assert np.max(np.abs(tau0)) <= lim.tau_max * (1 + 1e-6)


def test_nmpc_and_convex_mpc_solve_the_same_problem(params, rti, full):
    """Near the reference, the nonlinear and the linearized problem have nearly the same solution."""
    est = flight_estimate(rti.leg, params, z=0.62, rpy=(0.02, -0.01, 0.0), v=(0.0, 0.0, 0.3), omega=(0.1, 0.0, 0.0))
    problem = _problem(rti, est)
    nonlinear = full.solve(problem).plan
    linear = ConvexSRBMPC(params, _settings(**{"convex.eps_abs": 1e-9})).solve(problem).plan
    stance = problem.schedule.stance
    f_scale = np.abs(nonlinear.f_c[stance]).max()
    assert np.abs(nonlinear.f_c - linear.f_c).max() < 0.05 * f_scale
    assert np.abs(nonlinear.thrusts - linear.thrusts).max() < 0.3
    np.testing.assert_allclose(nonlinear.p[:, 2], linear.p[:, 2], atol=5e-3)


def test_repeated_real_time_iterations_converge_to_the_full_solution(params, rti, full):
    est = stance_estimate(rti.leg, params, offset_xy=(0.01, 0.0), rpy=(0.05, 0.0, 0.0), v=(0.0, 0.0, -1.9), omega=(0.4, 0.0, 0.0))
    problem = _problem(rti, est)
    target = full.solve(problem).plan
    plan = None
    steps = []
    for _ in range(15):
        result = rti.nmpc.solve(problem, plan, 0.0)
        assert result.status == SolverStatus.SOLVED and result.iterations == 1
        plan = result.plan
        steps.append(np.abs(plan.f_c[0] - target.f_c[0]).max())
    scale = np.abs(target.f_c[0]).max()
    # Gauss-Newton converges linearly (the residuals are not zero at the optimum): from
    # hundreds of newtons off to within 0.1 % in fifteen steps, every other step smaller.
    assert steps[-1] < 1e-3 * scale, steps
    assert all(steps[k + 2] < steps[k] for k in range(len(steps) - 2)), steps


def test_rti_hops_in_place_on_the_srb_plant(params, tmp_path):
    path = tmp_path / "hop_in_place.toml"
    path.write_text(SCENARIO)
    controller = NMPCController(params, _settings(), mode="rti", timing=ZERO_TIMING)
    result = simulate(params, str(path), controller, plant="srb", duration=1.5, progress=False)
    log = result.log
    assert not result.fell, result.meta.get("fall_reason")
    assert len(hop_touchdowns(log)) >= 2
    late = log["t"] > 1.0
    assert np.degrees(np.abs(log["roll"][late]).max()) < 1.5 and np.degrees(np.abs(log["pitch"][late]).max()) < 1.5
    solved = log["diag_solved_this_tick"] > 0
    assert solved.sum() >= 150  # 100 Hz plus the phase-change solves
    assert np.all(log["diag_solver_iterations"][solved] == 1)
    assert int(log["diag_fallback"].sum()) == 0


def test_bad_mode_is_rejected(params):
    with pytest.raises(ValueError, match="mode"):
        NMPC(params, _settings(), mode="fast")


def test_a_failed_qp_inside_the_rti_step_is_caught_and_falls_back(params):
    """sqpmethod reports its iteration limit either way; a QP stopped after one iteration must not be applied."""
    ctrl = NMPCController(params, _settings(**{"nmpc.rti.qp_max_iter": 1}), mode="rti", timing=ZERO_TIMING)
    est = stance_estimate(ctrl.leg, params, rpy=(0.05, 0.0, 0.0), omega=(0.5, 0.0, 0.0))
    ctrl.reset(est)
    act = ctrl.step(0.0, est, Command())
    diag = act.diagnostics
    assert diag["solver_status"] != SolverStatus.SOLVED and diag["fallback"] and diag["failed_solves_total"] == 1
    assert np.all(np.isfinite(act.tau_m)) and np.all(np.isfinite(act.thrusts))
    # The safe allocation (no previous plan): the HFA vertical law straight up, T_base / 3 per rotor.
    np.testing.assert_allclose(act.thrusts, params.robot.limits.T_base / 3)
    assert diag["f_c_cmd"][0] == 0.0 and diag["f_c_cmd"][1] == 0.0 and diag["f_c_cmd"][2] > 0
