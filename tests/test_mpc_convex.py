"""Convex SRB-MPC: its linearization against finite differences, QP optimality, first-step feasibility, closed loop."""

from __future__ import annotations

import math

import numpy as np
import proxsuite
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hopopt.analysis.metrics import hop_touchdowns
from hopopt.interface import Command, StateEstimate
from hopopt.models import so3
from hopopt.mpc.convex import (
    DIAGNOSTIC_KEYS,
    ConvexMPCController,
    ConvexSRBMPC,
    SolverStatus,
    friction_polygon,
    zoh_discretize,
)
from hopopt.mpc.settings import MPCSettings, load_settings, with_overrides
from hopopt.sim import simulate
from hopopt.timing import ZERO_TIMING

SCENARIO = """
name = "hop_in_place"
description = "flat rigid floor, zero command, no disturbance, a small initial tilt"
duration_s = 2.0
seed = 0
sensing = "ideal"

[initial]
position_xy_m = [0.0, 0.0]
velocity_mps = [0.0, 0.0, 0.0]
rpy_deg = [4.0, -3.0, 0.0]

[command]
t_s = [0.0]
v_x_mps = [0.0]
v_y_mps = [0.0]

[[terrain]]
name = "floor"
law = "rigid"
mu = 0.8
"""


def _test_settings(**overrides) -> MPCSettings:
    # Tests must not depend on the machine's speed: no solve is ever "late".
    return with_overrides(load_settings(), {"loop.solve_deadline_ms": math.inf, **overrides})


@pytest.fixture(scope="module")
def controller(params):
    return ConvexMPCController(params, _test_settings(), ZERO_TIMING)  # synchronous: these test the solves, not the timing


def stance_estimate(leg, params, offset_xy=(0.0, 0.0), length=None, rpy=(0.0, 0.0, 0.0), v=(0.0, 0.0, -1.5), omega=(0.0, 0.0, 0.0)):
    """A state in stance: foot on the ground (z = 0), leg of `length` at a body-frame horizontal offset."""
    length = params.robot.l0 - 0.03 if length is None else length
    dx, dy = offset_xy
    p_foot = np.array([dx, dy, -math.sqrt(length**2 - dx**2 - dy**2)])
    R = so3.rpy_to_R(np.array(rpy))
    p = -R @ p_foot
    return StateEstimate(p=p, v=np.array(v), R=R, omega=np.array(omega), q=leg.ik(p_foot), qd=np.zeros(3))


def flight_estimate(leg, params, z=0.60, rpy=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.5), omega=(0.0, 0.0, 0.0)):
    q = leg.ik([0.0, 0.0, -params.robot.l0])
    return StateEstimate(p=np.array([0.0, 0.0, z]), v=np.array(v), R=so3.rpy_to_R(np.array(rpy)), omega=np.array(omega), q=q, qd=np.zeros(3))


def _problem(ctrl, estimate, command=Command()):
    ctrl.reset(estimate)
    phase = int(ctrl.fsm.phase)
    return ctrl.build(0.0, estimate, command, phase, ctrl._leg_state(estimate.q, estimate.R))


def _fd_step_jacobian(model, p, v, R, omega, f_c, t, r_c, dt, eps=1e-6):
    """Central differences of the nonlinear RKMK4 step in the error coordinates (dp, dv, dtheta, domega)."""
    nominal = model.step(p, v, R, omega, f_c, t, r_c, dt)

    def error(x, u):
        out = model.step(p + x[0:3], v + x[3:6], R @ so3.exp_np(x[6:9]), omega + x[9:12], f_c + u[0:3], t + u[3:6], r_c, dt)
        return np.concatenate([out.p - nominal.p, out.v - nominal.v, so3.log(nominal.R.T @ out.R), out.omega - nominal.omega])

    A = np.zeros((12, 12))
    B = np.zeros((12, 6))
    for i in range(12):
        dx = np.zeros(12)
        dx[i] = eps
        A[:, i] = (error(dx, np.zeros(6)) - error(-dx, np.zeros(6))) / (2 * eps)
    for i in range(6):
        du = np.zeros(6)
        du[i] = eps
        B[:, i] = (error(np.zeros(12), du) - error(np.zeros(12), -du)) / (2 * eps)
    return A, B, nominal


@pytest.mark.parametrize("case", ["stance", "flight"])
def test_exact_linearization_matches_finite_differences_of_the_nonlinear_step(params, controller, case):
    leg = controller.leg
    est = (
        stance_estimate(leg, params, offset_xy=(0.03, -0.02), rpy=(0.05, -0.03, 0.4), omega=(0.5, -0.3, 0.2))
        if case == "stance"
        else flight_estimate(leg, params, rpy=(0.04, 0.02, -0.3), omega=(0.3, 0.4, 0.1))
    )
    problem = _problem(controller, est)
    mpc = ConvexSRBMPC(params, _test_settings(**{"convex.discretization": "exact"}))
    A, B, d = mpc.linearize(problem)
    ref, dt = problem.reference, problem.schedule.dt
    for k in (0, 3, problem.N - 1):
        A_fd, B_fd, nominal = _fd_step_jacobian(
            mpc.model, ref.p[k], ref.v[k], ref.R[k], ref.omega[k], ref.f_c[k], ref.thrusts[k], ref.r_c[k], dt[k]
        )
        np.testing.assert_allclose(A[k], A_fd, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(B[k], B_fd, rtol=1e-6, atol=1e-9)
        # The defect is the nonlinear step from the reference node, measured against the next node.
        np.testing.assert_allclose(d[k][0:3], nominal.p - ref.p[k + 1], atol=1e-12)
        np.testing.assert_allclose(d[k][3:6], nominal.v - ref.v[k + 1], atol=1e-10)
        np.testing.assert_allclose(d[k][6:9], so3.log(ref.R[k + 1].T @ nominal.R), atol=1e-12)


def test_zoh_linearization_converges_to_the_step_jacobian_at_second_order(params, controller):
    """The default discretization (exact ZOH of the continuous linearization) differs from the RKMK4 Jacobian by O(dt^2) per step."""
    est = stance_estimate(controller.leg, params, offset_xy=(0.02, 0.01), rpy=(0.05, -0.03, 0.0), omega=(0.8, -0.5, 0.1))
    problem = _problem(controller, est)
    ref, dt0 = problem.reference, problem.schedule.dt[0]
    k = 0
    lin = controller.mpc.model.linearize(ref.p[k], ref.v[k], ref.R[k], ref.omega[k], ref.f_c[k], ref.thrusts[k], ref.r_c[k])
    absolute, relative = [], []
    for dt in (dt0, dt0 / 2, dt0 / 4):
        A, B = zoh_discretize(lin.A[None], lin.B[None], np.array([dt]))
        A_fd, B_fd, _ = _fd_step_jacobian(controller.mpc.model, ref.p[k], ref.v[k], ref.R[k], ref.omega[k], ref.f_c[k], ref.thrusts[k], ref.r_c[k], dt)
        absolute.append((np.abs(A[0] - A_fd).max(), np.abs(B[0] - B_fd).max()))
        relative.append(max(np.abs(A[0] - A_fd).max() / np.abs(A_fd - np.eye(12)).max(), np.abs(B[0] - B_fd).max() / np.abs(B_fd).max()))
    # Within 1 % of the per-step change at the default stance step...
    assert relative[0] < 0.01, relative
    # ... and at least second order: halving dt divides the error by four or more (a wrong
    # continuous Jacobian would leave an O(dt) error: a ratio of two).
    for j in range(2):
        for i in range(2):
            ratio = absolute[j][i] / absolute[j + 1][i]
            assert ratio > 3.5, (absolute, ratio)


def test_qp_solution_satisfies_the_kkt_conditions(params, controller):
    est = stance_estimate(controller.leg, params, offset_xy=(0.02, 0.0), rpy=(0.08, 0.0, 0.0), omega=(1.0, 0.0, 0.0))
    problem = _problem(controller, est)
    mpc = ConvexSRBMPC(params, _test_settings(**{"convex.eps_abs": 1e-9}))
    result = mpc.solve(problem)
    assert result.status == SolverStatus.SOLVED
    ws = mpc.workspace(problem.phase)
    x, z = ws.qp.results.x, ws.qp.results.z
    data = mpc.qp_data(problem)  # exactly what ProxSuite was given
    # The plan's inputs are the scaled solution (forces in units of m g).
    np.testing.assert_allclose(data.scale * x, np.concatenate([result.plan.f_c, result.plan.thrusts], axis=1).reshape(-1)[ws.full_index])
    # Stationarity H x + g + C^T z_in + z_box = 0 (ProxSuite stacks box multipliers after the rows).
    z_in, z_box = z[: ws.n_in], z[ws.n_in :]
    scale = np.abs(data.g).max()
    assert np.abs(data.H @ x + data.g + data.C.T @ z_in + z_box).max() < 1e-6 * scale
    # Primal feasibility and complementarity (z > 0 on an active upper bound, < 0 on a lower one).
    Cx = data.C @ x
    assert np.all(Cx <= data.u + 1e-7) and np.all(Cx >= data.l - 1e-7)
    assert np.all(x <= data.u_box + 1e-7) and np.all(x >= data.l_box - 1e-7)
    for value, lo, hi, mult in ((Cx, data.l, data.u, z_in), (x, data.l_box, data.u_box, z_box)):
        # A multiplier that is not numerically zero sits on its bound (never on an infinite one).
        active = np.abs(mult) > 1e-9 * scale
        gap = np.where(mult > 0, hi - value, value - lo)
        assert np.all(np.isfinite(gap[active]))
        assert np.all(np.abs(mult[active] * gap[active]) < 1e-5 * scale)


stance_states = st.fixed_dictionaries(
    {
        "offset": st.tuples(st.floats(-0.06, 0.06), st.floats(-0.06, 0.06)),
        "length": st.floats(0.40, 0.442),
        "rpy": st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-math.pi, math.pi)),
        "v": st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-2.5, 2.5)),
        "omega": st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-1, 1)),
    }
)


def _check_first_step(params, ctrl, est, act, stance: bool):
    lim = params.robot.limits
    diag = act.diagnostics
    assert set(diag) == set(DIAGNOSTIC_KEYS)
    assert diag["solver_status"] == SolverStatus.SOLVED and not diag["fallback"]
    t = act.thrusts
    assert np.all(np.isfinite(t)) and np.all(t >= -1e-6) and np.all(t <= lim.t_max + 1e-6)
    assert t.sum() <= lim.T_max + 1e-6
    # Applied directly (clipped only at the QP tolerance).
    np.testing.assert_allclose(t, ctrl.plan.thrusts[0], atol=1e-6)
    f = diag["f_c_cmd"]
    if stance:
        assert f[2] >= -1e-6
        # Inside the inscribed friction polygon, hence inside the friction cone.
        rows = friction_polygon(MPCSettings().constraints.friction_polygon_sides, lim.mu)
        assert np.all(rows @ f <= 1e-6 * max(1.0, f[2]))
        assert math.hypot(f[0], f[1]) <= lim.mu * f[2] + 1e-6
        # eq:leg_mapping with the measured q and R, within the torque bound, applied as is.
        J = ctrl.leg.jacobian(est.q)
        tau = -J.T @ est.R.T @ f
        assert np.max(np.abs(tau)) <= lim.tau_max * (1 + 1e-6)
        np.testing.assert_allclose(act.tau_m, np.clip(tau, -lim.tau_max, lim.tau_max), rtol=1e-9, atol=1e-9)
        assert not diag["torque_saturated"]
    else:
        np.testing.assert_array_equal(f, np.zeros(3))
        assert np.max(np.abs(act.tau_m)) <= lim.tau_max


@settings(max_examples=25, deadline=None, derandomize=True)
@given(state=stance_states)
def test_first_step_satisfies_every_constraint_in_stance(params, controller, state):
    est = stance_estimate(
        controller.leg, params, offset_xy=state["offset"], length=state["length"], rpy=state["rpy"], v=state["v"], omega=state["omega"]
    )
    controller.reset(est)
    act = controller.step(0.0, est, Command(v_xy_des=np.array([0.3, -0.2])))
    assert int(act.diagnostics["phase"]) == 1
    _check_first_step(params, controller, est, act, stance=True)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(
    z=st.floats(0.50, 0.80),
    vz=st.floats(-2.0, 2.0),
    rpy=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-math.pi, math.pi)),
    omega=st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-1, 1)),
)
def test_first_step_satisfies_every_constraint_in_flight(params, controller, z, vz, rpy, omega):
    est = flight_estimate(controller.leg, params, z=z, rpy=rpy, v=(0.2, 0.0, vz), omega=omega)
    controller.reset(est)
    act = controller.step(0.0, est, Command())
    assert int(act.diagnostics["phase"]) == 0
    _check_first_step(params, controller, est, act, stance=False)


def test_failed_and_late_solves_fall_back_and_are_counted(params):
    # Every solve late (any modeled solve takes longer than a nanosecond): never applied.
    late = ConvexMPCController(params, with_overrides(load_settings(), {"loop.solve_deadline_ms": 1e-6}))
    leg_est = stance_estimate(late.leg, params)
    late.reset(leg_est)
    for k in range(12):
        act = late.step(0.002 * k, leg_est, Command())
        assert np.all(np.isfinite(act.tau_m)) and np.all(np.isfinite(act.thrusts))
        assert act.diagnostics["fallback"]
    assert act.diagnostics["late_solutions_total"] == act.diagnostics["solves_total"] >= 2
    assert act.diagnostics["fallbacks_total"] == 12
    # Without a previous plan the safe allocation is applied: the HFA vertical law straight up, T_base / 3.
    f_safe = late.planner.vertical_force(float(late._leg_state(leg_est.q, leg_est.R)[4]), leg_est.v[2]).f_cz_des
    np.testing.assert_allclose(act.diagnostics["f_c_cmd"], [0.0, 0.0, f_safe])
    np.testing.assert_allclose(act.thrusts, params.robot.limits.T_base / 3)
    # A failed solve after a good one keeps the previous plan's interval at t.
    ctrl = ConvexMPCController(params, _test_settings(), ZERO_TIMING)
    ctrl.reset(leg_est)
    good = ctrl.step(0.0, leg_est, Command())
    plan = ctrl.plan
    # From now on ProxSuite may take one iteration to an unreachable tolerance: every solve
    # fails (the cold retry in a fresh workspace included).
    starved = with_overrides(ctrl.settings, {"convex.max_iter": 1, "convex.eps_abs": 1e-14})
    ctrl.mpc.settings = starved
    for ws in (ctrl.mpc.workspace(0), ctrl.mpc.workspace(1)):
        ws.solver_settings = starved.convex
        ws.qp.settings.max_iter = 1
        ws.qp.settings.eps_abs = 1e-14
        ws.qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
    bad = ctrl.step(0.012, leg_est, Command())
    assert bad.diagnostics["solver_status"] == SolverStatus.MAX_ITER and bad.diagnostics["fallback"]
    assert ctrl.plan is plan and bad.diagnostics["failed_solves_total"] == 1
    np.testing.assert_allclose(bad.thrusts, plan.inputs_at(0.012)[3:])
    assert good.diagnostics["fallbacks_total"] == 0 and bad.diagnostics["fallbacks_total"] == 1


def test_non_finite_estimate_gives_a_finite_safe_actuation(params, controller):
    est = flight_estimate(controller.leg, params)
    controller.reset(est)
    bad = StateEstimate(p=np.array([0.0, 0.0, math.nan]), v=est.v, R=est.R, omega=est.omega, q=est.q, qd=est.qd)
    act = controller.step(0.0, bad, Command())
    assert np.all(np.isfinite(act.tau_m)) and np.all(np.isfinite(act.thrusts))
    assert act.diagnostics["fallback"] and set(act.diagnostics) == set(DIAGNOSTIC_KEYS)
    with pytest.raises(TypeError):
        controller.step(0.0, "state", Command())
    with pytest.raises(ValueError, match="plan_foot_placement"):
        ConvexMPCController(params, with_overrides(load_settings(), {"loop.plan_foot_placement": True}))


def test_hops_in_place_on_the_srb_plant(params, tmp_path):
    """No disturbance, zero command, a 4/-3 deg initial tilt: the MPC hops in place and levels the trunk."""
    path = tmp_path / "hop_in_place.toml"
    path.write_text(SCENARIO)
    result = simulate(params, str(path), ConvexMPCController(params), plant="srb", progress=False)  # modeled timing
    log = result.log
    assert not result.fell, result.meta.get("fall_reason")
    assert len(hop_touchdowns(log)) >= 3
    late = log["t"] > 1.0
    assert np.degrees(np.abs(log["roll"][late]).max()) < 1.0
    assert np.degrees(np.abs(log["pitch"][late]).max()) < 1.0
    assert np.abs(log["v"][:, 0:2]).max() < 0.1
    # Apexes of the complete flights near h_des (0.664 m above the floor).
    from hopopt.analysis.metrics import flights

    apexes = [log["p_z"][(log["t"] > a) & (log["t"] < b)].max() for a, b in flights(log)]
    assert apexes and all(abs(z - params.hfa.h_des) < 0.03 for z in apexes), apexes
    # The only fallback ticks are stance ticks right after touchdown while the touchdown
    # solve is still running (the held plan says flight): the modeled solve latency.
    fallback = np.flatnonzero(log["diag_fallback"] > 0)
    assert fallback[0] == 0  # no plan before the first solve arrives: the safe allocation
    fallback = fallback[1:]
    assert np.all(log["diag_solve_pending"][fallback - 1] > 0) and np.all(log["phase"][fallback] == 1)
    assert len(fallback) <= 2 * len(hop_touchdowns(log))
    assert not log["diag_late_solution"].any() and not log["diag_solver_failed"].any()
    assert np.all(log["diag_solver_status"][log["diag_solved_this_tick"] > 0] == SolverStatus.SOLVED)


def test_a_controller_reused_across_runs_gives_identical_runs(params, tmp_path):
    """reset() drops every warm start, so one instance can run several seeds reproducibly (as hopopt compare does)."""
    path = tmp_path / "hop_in_place.toml"
    path.write_text(SCENARIO)
    ctrl = ConvexMPCController(params, _test_settings(), ZERO_TIMING)
    first = simulate(params, str(path), ctrl, plant="srb", duration=0.5, progress=False).log
    other = simulate(params, "indoor", ctrl, plant="srb", duration=0.3, progress=False)  # leaves warm starts behind
    assert not other.fell
    again = simulate(params, str(path), ctrl, plant="srb", duration=0.5, progress=False).log
    # Equal to round-off: even two fresh controllers differ in the last bits (BLAS and ProxSuite
    # arithmetic), whereas a kept warm start shows up at the 1e-8 level within a few ticks.
    for name in ("p", "v", "R", "omega", "thrust_cmd", "tau_cmd", "diag_f_c_cmd"):
        np.testing.assert_allclose(first[name], again[name], rtol=1e-10, atol=1e-12, err_msg=name)
    np.testing.assert_array_equal(first["diag_solver_iterations"], again["diag_solver_iterations"])
