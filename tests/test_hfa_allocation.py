"""HFA allocation: eq:stance_force_qp and eq:prop_residual_lsq invariants, leg first, scipy cross-checks, and the solution polish."""

from __future__ import annotations

import itertools
import math

import numpy as np
import proxsuite
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, minimize

from hopopt import params as hopopt_params
from hopopt.hfa.allocation import (
    EPS_ABS,
    INFEASIBILITY_TOLERANCE,
    POLISH_PRIMAL_TOLERANCE,
    PropellerAllocator,
    QPStatus,
    StanceAllocator,
    SCALED_FORCE_MARGIN,
    build_functions,
    flight_allocation,
    friction_polygon,
    polish_qp,
    propeller_residual,
    stance_leg_force,
)
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.models.rotors import Rotors
from hopopt.models.so3 import rpy_to_R

PROPERTY = settings(max_examples=500, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# Tolerance on "a bound holds": the outputs are made exactly feasible, so only round-off remains.
ROUND_OFF = 1e-9


@pytest.fixture(scope="module")
def params():
    return hopopt_params.load()


@pytest.fixture(scope="module")
def leg(params):
    return Leg3RSR(params)


@pytest.fixture(scope="module")
def rotors(params):
    return Rotors(params)


# --------------------------------------------------------------------------- #
# Random stance situations over the workspace
# --------------------------------------------------------------------------- #

_PARAMS = hopopt_params.load()
_LEG = Leg3RSR(_PARAMS)


@st.composite
def stance_case(draw, max_moment=30.0, max_force=600.0, zero_force=True):
    """(f_cz_des, tau_des, r_c, R, J): a reachable compressed foot, a tilted trunk, a saturated-PD-sized moment."""
    l0 = _PARAMS.robot.l0
    length = draw(st.floats(l0 - 0.10, l0))
    tilt = draw(st.floats(0.0, math.radians(30)))
    azimuth = draw(st.floats(-math.pi, math.pi))
    p_foot = length * np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), -math.cos(tilt)])
    assume(_LEG.reachable(p_foot))
    R = rpy_to_R([draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5)), draw(st.floats(-math.pi, math.pi))])
    q = _LEG.ik(p_foot)
    J = _LEG.jacobian(q)
    tau_b = np.array([draw(st.floats(-max_moment, max_moment)), draw(st.floats(-max_moment, max_moment)), 0.0])
    f_cz = draw(st.one_of(st.just(0.0), st.floats(0.0, max_force)) if zero_force else st.floats(0.0, max_force))
    return f_cz, R @ tau_b, R @ p_foot, R, J


def qp_terms(f_cz, tau_des, r_c, R, J):
    """Independent numpy form of eq:stance_force_qp: objective A f_xy + b, torque rows G f_xy + h."""
    P = R[:, :2].T  # (roll, pitch): body x and y components of a world moment
    r_hat = np.array([[0, -r_c[2], r_c[1]], [r_c[2], 0, -r_c[0]], [-r_c[1], r_c[0], 0]])
    A = P @ r_hat[:, :2]
    b = P @ r_hat[:, 2] * f_cz - P @ tau_des
    JtRt = J.T @ R.T
    return A, b, -JtRt[:, :2], -JtRt[:, 2] * f_cz, P


def leg_torques(f_c, R, J):
    return J.T @ (-R.T @ f_c)  # eq:leg_mapping


# --------------------------------------------------------------------------- #
# Stance QP
# --------------------------------------------------------------------------- #


def test_stance_force_respects_friction_disk_and_torque_bound(params):
    ran = []

    @PROPERTY
    @given(case=stance_case())
    def example(case):
        ran.append(1)
        f_cz_des, tau_des, r_c, R, J = case
        result = stance_leg_force(f_cz_des, tau_des, r_c, R, J, params)
        mu, tau_max = params.robot.limits.mu, params.robot.limits.tau_max
        normals, _ = friction_polygon(params.hfa.friction_polygon_sides)
        f_c = result.f_c
        assert result.status in (QPStatus.SOLVED, QPStatus.SKIPPED) and not result.fallback
        assert f_c[2] == result.f_cz_cmd <= f_cz_des
        assert np.linalg.norm(f_c[:2]) <= mu * f_c[2] * (1 + 1e-12)  # the exact disk of eq:stance_force_qp
        assert result.friction_bound_active == bool(f_c[2] > 1e-9 and np.linalg.norm(f_c[:2]) >= mu * f_c[2] - 1e-6)
        tau_m = leg_torques(f_c, R, J)
        assert np.max(np.abs(tau_m)) <= tau_max + ROUND_OFF
        np.testing.assert_allclose(result.tau_m, tau_m, atol=1e-12)
        assert np.max(np.abs(result.tau_m)) <= tau_max
        # An upper bound on the largest vertical force the leg can hold with any horizontal force in the
        # disk: the LP (scipy HiGHS) over the circumscribed polygon (it contains the disk),
        # max f_z s.t. |J^T R^T f| <= tau_max, normals . f_xy <= mu f_z.
        JtRt = J.T @ R.T
        A_ub = np.vstack([JtRt, -JtRt, np.hstack([normals, -mu * np.ones((len(normals), 1))])])
        b_ub = np.concatenate([np.full(6, tau_max), np.zeros(len(normals))])
        lp = linprog([0.0, 0.0, -1.0], A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * 2 + [(0, None)], method="highs")
        assert lp.status == 0
        f_z_lp = -lp.fun
        # The allocator's f_cz_max is a force it can prove feasible: at least the f_xy = 0 bound
        # (tau_max / max |(J^T R^T)_z|), at most the LP optimum. (The commanded f_cz has the feasible f_c above.)
        assert tau_max / np.max(np.abs(JtRt[:, 2])) * (1 - 1e-12) <= result.f_cz_max <= f_z_lp * (1 + 1e-9)
        # The documented choice (README, "Choices the paper leaves open"): scaled to 99 % of the largest
        # vertical force with a known feasible f_xy, only when f_cz_des is above that.
        if f_cz_des > 0.99 * result.f_cz_max:
            assert result.f_cz_scaled and result.f_cz_cmd == pytest.approx(0.99 * result.f_cz_max, rel=1e-12)
            assert result.status == QPStatus.SOLVED
            # The QP still tracks the moment: no worse than the moment-free f_xy = 0 if that is feasible.
            A, b, *_ = qp_terms(result.f_cz_cmd, tau_des, r_c, R, J)
            if np.max(np.abs(JtRt[:, 2] * result.f_cz_cmd)) <= tau_max:
                assert np.linalg.norm(A @ f_c[:2] + b) <= np.linalg.norm(b) + 1e-6
        else:
            assert not result.f_cz_scaled and result.f_cz_cmd == f_cz_des
        if f_cz_des > f_z_lp * (1 + 1e-9):
            assert result.f_cz_scaled  # beyond what any horizontal force allows: it must be scaled
        # eq:tau_residual, with tau_leg_alloc = r_c x f_c
        np.testing.assert_allclose(result.tau_leg_alloc, np.cross(r_c, f_c), atol=1e-12)
        np.testing.assert_allclose(result.tau_res, tau_des - result.tau_leg_alloc, atol=1e-12)
        # Thrusts for that residual respect their bounds.
        rotor = propeller_residual(result.tau_res, R, params)
        limits = params.robot.limits
        assert np.all(rotor.thrusts >= 0) and np.all(rotor.thrusts <= limits.t_max)
        assert rotor.thrusts.sum() <= limits.T_max + ROUND_OFF

    example()
    assert len(ran) >= 450, len(ran)  # examples that passed assume(): hypothesis may stop early (filter_too_much is suppressed)


def test_leg_first_when_unconstrained_optimum_is_feasible(params):
    """A demand the leg can meet inside its limits is met by the leg alone; the rotors stay at T_base / 3."""
    ran = []

    @PROPERTY
    @given(
        case=stance_case(),
        load=st.floats(0.01, 0.9),
        z_moment=st.floats(-5, 5),
        fraction=st.floats(0, 0.95),
        angle=st.floats(-math.pi, math.pi),
    )
    def example(case, load, z_moment, fraction, angle):
        _, _, r_c, R, J = case
        limits = params.robot.limits
        f_cz = load * limits.tau_max / np.max(np.abs((J.T @ R.T)[:, 2]))  # a fraction of the torque-limited force
        f_xy = fraction * limits.mu * f_cz * np.array([math.cos(angle), math.sin(angle)])  # inside the disk
        f_target = np.array([f_xy[0], f_xy[1], f_cz])
        assume(np.max(np.abs(leg_torques(f_target, R, J))) < limits.tau_max - 1e-3)
        ran.append(1)
        # tau_des whose roll/pitch part f_target realizes exactly, plus any body-z (yaw) part.
        tau_des = np.cross(r_c, f_target) + z_moment * R[:, 2]
        A, b, *_ = qp_terms(f_cz, tau_des, r_c, R, J)
        np.testing.assert_allclose(np.linalg.solve(A, -b), f_xy, atol=1e-8)  # it is the unconstrained optimum
        result = stance_leg_force(f_cz, tau_des, r_c, R, J, params)
        assert result.status == QPStatus.SOLVED and not result.friction_bound_active and not result.torque_bound_active
        np.testing.assert_allclose(result.f_c, f_target, atol=1e-6)
        P = R[:, :2].T
        np.testing.assert_allclose(P @ result.tau_leg_alloc, P @ tau_des, atol=1e-6)
        np.testing.assert_allclose(P @ result.tau_res, 0.0, atol=1e-6)
        rotor = propeller_residual(result.tau_res, R, params)
        np.testing.assert_allclose(rotor.thrusts, limits.T_base / 3, atol=1e-6)

    example()
    assert len(ran) >= 450, len(ran)  # examples that passed assume(): hypothesis may stop early (filter_too_much is suppressed)


def _disk_optimum(f_cz, tau_des, r_c, R, J, mu, tau_max, starts):
    """Exact friction disk, eq:stance_force_qp, by scipy SLSQP.

    Posed in the unit disk, f_xy = mu f_cz y, with the objective and the
    torque rows normalized, so SLSQP's absolute tolerances mean the same at
    every vertical force.
    """
    A, b, G, h, _ = qp_terms(f_cz, tau_des, r_c, R, J)
    radius = mu * f_cz
    scale = (radius * np.linalg.norm(A) + np.linalg.norm(b)) ** 2

    def objective(y):
        r = A @ (radius * y) + b
        return r @ r / scale, 2 * radius * (A.T @ r) / scale

    constraints = [
        {"type": "ineq", "fun": lambda y: 1.0 - y @ y, "jac": lambda y: -2 * y},
        {"type": "ineq", "fun": lambda y: (tau_max - (G @ (radius * y) + h)) / tau_max, "jac": lambda y: -radius * G / tau_max},
        {"type": "ineq", "fun": lambda y: (tau_max + (G @ (radius * y) + h)) / tau_max, "jac": lambda y: radius * G / tau_max},
    ]
    best = None
    for x0 in starts:
        res = minimize(objective, x0 / radius, jac=True, constraints=constraints, method="SLSQP", options={"ftol": 1e-15, "maxiter": 1000})
        x = radius * res.x
        feasible = (np.linalg.norm(res.x) <= 1 + 1e-9) and np.max(np.abs(G @ x + h)) <= tau_max * (1 + 1e-9)
        if feasible and (best is None or np.linalg.norm(A @ x + b) < np.linalg.norm(A @ best + b)):
            best = x
    return best, A, b


def test_stance_optimum_matches_scipy_on_exact_disk(params):
    """The allocator's moment error equals SLSQP's on the exact disk (never worse; SLSQP good to ~1e-6)."""
    ran = []

    @PROPERTY
    @given(case=stance_case(max_force=400.0, zero_force=False))
    def example(case):
        f_cz_des, tau_des, r_c, R, J = case
        limits = params.robot.limits
        result = stance_leg_force(f_cz_des, tau_des, r_c, R, J, params)
        assume(result.status == QPStatus.SOLVED)
        f_cz = result.f_cz_cmd
        ran.append(1)
        x_disk, A, b = _disk_optimum(f_cz, tau_des, r_c, R, J, limits.mu, limits.tau_max, [np.zeros(2), result.f_c[:2]])
        assert x_disk is not None
        err = np.linalg.norm(A @ result.f_c[:2] + b)  # ||(r_c x f_c)_rp - (tau_des)_rp||
        err_slsqp = np.linalg.norm(A @ x_disk + b)
        # SLSQP's point may lie up to its 1e-9 feasibility tolerance outside the constraints (worth ~1e-9 of
        # the error); the strict comparison is the Clarabel one of tests/test_hfa_disk.py.
        assert err <= err_slsqp + 1e-8 * max(1.0, err_slsqp)
        assert err >= err_slsqp - 1e-6

    example()
    assert len(ran) >= 450, len(ran)  # examples that passed assume(): hypothesis may stop early (filter_too_much is suppressed)


def test_friction_limited_demand_reaches_the_full_disk_in_every_direction(params):
    """A demand ten times the friction limit, along a polygon edge normal or a vertex azimuth: ||f_xy|| = mu f_cz exactly.

    (The inscribed octagon of the earlier allocator lost 1 - cos(pi/8) = 7.6 % of the radius along the edge normals.)
    """
    limits, sides = params.robot.limits, params.hfa.friction_polygon_sides
    normals, _ = friction_polygon(sides)
    R = np.eye(3)
    q = _LEG.ik([0, 0, -0.44])
    J = _LEG.jacobian(q)
    r_c = np.array([0.0, 0.0, -0.44])
    f_cz = 50.0  # small: the torque rows are far away
    for azimuth in (math.atan2(normals[0, 1], normals[0, 0]), 0.0, 2 * math.pi / sides, 1.0):
        direction = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        tau_des = np.cross(r_c, 10 * limits.mu * f_cz * direction)
        result = stance_leg_force(f_cz, tau_des, r_c, R, J, params)
        assert result.friction_bound_active and not result.torque_bound_active
        np.testing.assert_allclose(result.f_c[:2], limits.mu * f_cz * direction[:2], rtol=0, atol=1e-9 * f_cz)
        assert np.linalg.norm(result.f_c[:2]) <= limits.mu * f_cz * (1 + 1e-12)
        assert result.disk.active.disk and not result.disk.active.planes and result.disk.kkt_verified


def test_torque_infeasible_vertical_force_is_scaled_and_still_allocated(params):
    """Above f_cz_max the vertical force is scaled 1 % below it and the QP still runs (not f_xy = 0).

    The case is a tilted trunk with the foot 9 cm off-centre: a purely vertical force there has a
    large moment about the CoM, which the scaled-and-allocated force must not exceed.
    """
    R = rpy_to_R([0.2, -0.1, 0.4])
    p_foot = np.array([0.08, -0.05, -0.40])
    J = _LEG.jacobian(_LEG.ik(p_foot))
    r_c = R @ p_foot
    tau_max, mu = params.robot.limits.tau_max, params.robot.limits.mu
    tau_des = R @ [10.0, -5.0, 0.0]
    probe = stance_leg_force(1.0, tau_des, r_c, R, J, params)
    f_cz_max = probe.f_cz_max
    assert f_cz_max > tau_max / np.max(np.abs((J.T @ R.T)[:, 2]))  # the axial force holds more than f_xy = 0
    result = stance_leg_force(3 * f_cz_max, tau_des, r_c, R, J, params)
    assert result.f_cz_scaled and result.status == QPStatus.SOLVED and not result.fallback
    assert result.f_cz_cmd == pytest.approx((1 - SCALED_FORCE_MARGIN) * f_cz_max, rel=1e-14)
    assert np.max(np.abs(result.tau_m)) <= tau_max and np.linalg.norm(result.f_c[:2]) <= mu * result.f_c[2]
    # The moment error is far below that of the purely vertical force the issue text asked for.
    A, b, *_ = qp_terms(result.f_cz_cmd, tau_des, r_c, R, J)
    assert np.linalg.norm(A @ result.f_c[:2] + b) < 0.5 * np.linalg.norm(b)
    # Just below the margin the force is not scaled.
    below = stance_leg_force(0.98 * f_cz_max, tau_des, r_c, R, J, params)
    assert not below.f_cz_scaled and below.status == QPStatus.SOLVED


def test_zero_vertical_force_gives_zero_contact_force(params):
    R = np.eye(3)
    J = _LEG.jacobian(_LEG.ik([0, 0, -0.45]))
    tau_des = np.array([3.0, -2.0, 0.0])
    result = stance_leg_force(0.0, tau_des, [0, 0, -0.45], R, J, params)
    assert result.status == QPStatus.SKIPPED and np.all(result.f_c == 0) and not result.friction_bound_active
    np.testing.assert_allclose(result.tau_res, tau_des, atol=0)


def test_proxsuite_failure_does_not_change_the_stance_force(params):
    """ProxSuite stopped after one iteration: the disk finish is exact without its hint, so f_c is unchanged (solver_status says it)."""
    R = rpy_to_R([0.1, 0.1, 0.0])
    p_foot = np.array([0.05, 0.02, -0.42])
    J = _LEG.jacobian(_LEG.ik(p_foot))
    args = (150.0, R @ [25.0, -20.0, 0.0], R @ p_foot, R, J)
    good = StanceAllocator(params).solve(*args)
    assert good.status == QPStatus.SOLVED and good.iterations > 1 and np.linalg.norm(good.f_c[:2]) > 1
    stopped = StanceAllocator(params, max_iter=1).solve(*args)
    assert stopped.solver_status == "PROXQP_MAX_ITER_REACHED"
    assert stopped.status == QPStatus.SOLVED and not stopped.fallback
    np.testing.assert_allclose(stopped.f_c, good.f_c, rtol=0, atol=1e-12 * 150.0)
    rotor_failed = PropellerAllocator(params, max_iter=1).solve(R @ [-30.0, 12.0, 0.0], R)
    assert rotor_failed.status == QPStatus.FAILED and rotor_failed.fallback
    np.testing.assert_allclose(rotor_failed.thrusts, params.robot.limits.T_base / 3, atol=0)


def test_infeasible_disk_qp_falls_back_to_the_anchor(params, monkeypatch):
    """The documented fallback when solve_disk_qp reports INFEASIBLE (never posed: see the anchor): f_xy = 0 here."""
    from hopopt.hfa import allocation as allocation_module
    from hopopt.hfa.disk import DiskActiveSet, DiskQPResult, DiskStatus

    def infeasible(*args):
        return DiskQPResult(np.zeros(2), DiskStatus.INFEASIBLE, DiskActiveSet(False), 0.0, np.zeros(6), False, 36, 0, 0.0)

    monkeypatch.setattr(allocation_module, "_solve_disk", infeasible)
    R = rpy_to_R([0.1, 0.1, 0.0])
    p_foot = np.array([0.05, 0.02, -0.42])
    J = _LEG.jacobian(_LEG.ik(p_foot))
    result = StanceAllocator(params).solve(150.0, R @ [25.0, -20.0, 0.0], R @ p_foot, R, J)
    assert result.status == QPStatus.FAILED and result.fallback and result.disk.status == DiskStatus.INFEASIBLE
    np.testing.assert_allclose(result.f_c, [0.0, 0.0, 150.0], atol=0)  # f_xy = 0 is feasible at 150 N here
    np.testing.assert_allclose(result.tau_m, leg_torques(result.f_c, R, J), atol=1e-12)


def test_warm_started_allocator_matches_fresh_solver(params):
    allocator = StanceAllocator(params)
    rng = np.random.default_rng(7)
    for _ in range(30):
        R = rpy_to_R(rng.uniform(-0.3, 0.3, 3))
        p_foot = np.array([*rng.uniform(-0.05, 0.05, 2), -rng.uniform(0.38, 0.46)])
        J = _LEG.jacobian(_LEG.ik(p_foot))
        args = (rng.uniform(50, 300), R @ [*rng.uniform(-30, 30, 2), 0.0], R @ p_foot, R, J)
        np.testing.assert_allclose(allocator.solve(*args).f_c, stance_leg_force(*args, params).f_c, atol=1e-6)


# --------------------------------------------------------------------------- #
# Propeller residual QP
# --------------------------------------------------------------------------- #


@st.composite
def residual_case(draw, max_moment=40.0):
    R = rpy_to_R([draw(st.floats(-0.6, 0.6)), draw(st.floats(-0.6, 0.6)), draw(st.floats(-math.pi, math.pi))])
    tau = np.array([draw(st.floats(-max_moment, max_moment)) for _ in range(3)])
    return tau, R


def _propeller_scipy(tau_res, R, params, rotors, start):
    limits = params.robot.limits
    M = rotors.moment_map_body[:2, :]
    target = (R.T @ tau_res)[:2]
    lam = params.hfa.residual_regularization
    T3 = limits.T_base / 3

    def objective(dt):
        r = M @ dt - target
        return r @ r + lam * dt @ dt, 2 * M.T @ r + 2 * lam * dt

    res = minimize(
        objective,
        start,
        jac=True,
        method="SLSQP",
        bounds=[(-T3, limits.t_max - T3)] * 3,
        constraints=[{"type": "ineq", "fun": lambda dt: limits.T_max - limits.T_base - dt.sum(), "jac": lambda dt: -np.ones(3)}],
        options={"ftol": 1e-16, "maxiter": 500},
    )
    return res.x, objective(res.x)[0]


@PROPERTY
@given(case=residual_case())
def test_propeller_thrusts_within_bounds_and_optimal(params, rotors, case):
    tau_res, R = case
    limits = params.robot.limits
    result = propeller_residual(tau_res, R, params)
    assert result.status == QPStatus.SOLVED
    t = result.thrusts
    assert np.all(t >= 0) and np.all(t <= limits.t_max) and t.sum() <= limits.T_max + ROUND_OFF
    np.testing.assert_allclose(t, limits.T_base / 3 + result.delta_t, atol=1e-12)
    np.testing.assert_allclose(result.tau_rotor, rotors.moment_map(R) @ t, atol=1e-12)
    # Same optimum as an independent solver (the regularized objective is strictly convex).
    M = rotors.moment_map_body[:2, :]
    target = (R.T @ tau_res)[:2]
    lam = params.hfa.residual_regularization
    ours = np.sum((M @ result.delta_t - target) ** 2) + lam * result.delta_t @ result.delta_t
    _, theirs = _propeller_scipy(tau_res, R, params, rotors, result.delta_t)
    _, theirs_cold = _propeller_scipy(tau_res, R, params, rotors, np.zeros(3))
    assert ours <= min(theirs, theirs_cold) + 1e-7 * max(1.0, ours)


@PROPERTY
@given(case=residual_case(max_moment=0.05))
def test_small_residual_is_realized_without_collective_change(params, rotors, case):
    """Inside the thrust bounds the rotors realize (tau_res)_rp, and the regularization keeps sum(dt) = 0."""
    tau_res, R = case
    limits = params.robot.limits
    result = propeller_residual(tau_res, R, params)
    assert not result.thrust_bound_active
    P = R[:, :2].T
    lam = params.hfa.residual_regularization
    sigma_min = np.linalg.svd(rotors.moment_map_body[:2, :], compute_uv=False)[-1]
    np.testing.assert_allclose(P @ result.tau_rotor, P @ tau_res, rtol=0, atol=2 * lam / sigma_min**2 * np.linalg.norm(P @ tau_res) + 1e-9)
    assert abs(result.delta_t.sum()) <= 1e-9
    assert result.thrusts.sum() == pytest.approx(limits.T_base, abs=1e-9)


def test_zero_residual_keeps_baseline_thrust(params):
    result = propeller_residual(np.zeros(3), rpy_to_R([0.3, -0.2, 1.0]), params)
    np.testing.assert_allclose(result.thrusts, params.robot.limits.T_base / 3, atol=1e-12)


def test_flight_allocation_gives_all_to_rotors(params):
    R = rpy_to_R([0.1, -0.2, 0.3])
    tau_des = R @ np.array([1.5, -0.7, 0.0])
    flight = flight_allocation(tau_des, R, params)
    np.testing.assert_array_equal(flight.f_c, 0.0)
    np.testing.assert_array_equal(flight.tau_leg_alloc, 0.0)
    np.testing.assert_array_equal(flight.tau_res, tau_des)
    # eq:prop_residual_lsq solved independently (scipy SLSQP) with M_t written from the rotor
    # positions: column i = (R r_i) x (R e3); (.)_rp = body x and y components.
    limits = params.robot.limits
    r = np.array(params.robot.rotors.positions)
    M_t = np.column_stack([np.cross(R @ r[i], R[:, 2]) for i in range(3)])
    P = R[:, :2].T
    base = limits.T_base / 3
    reg = params.hfa.residual_regularization

    def objective(dt):
        e = P @ (M_t @ dt) - P @ tau_des
        return e @ e + reg * dt @ dt

    res = minimize(objective, np.zeros(3), method="SLSQP", bounds=[(-base, limits.t_max - base)] * 3,
                   constraints=[{"type": "ineq", "fun": lambda dt: limits.T_max - limits.T_base - dt.sum()}],
                   options={"ftol": 1e-15, "maxiter": 500})  # fmt: skip
    np.testing.assert_allclose(flight.propeller.thrusts, base + res.x, atol=1e-6)
    # 1.7 N m is within reach of the rotors: it is realized (up to the regularization bias).
    np.testing.assert_allclose(P @ (M_t @ flight.propeller.thrusts), P @ tau_des, atol=1e-3)
    np.testing.assert_allclose(P @ flight.propeller.tau_rotor, P @ tau_des, atol=1e-3)


# --------------------------------------------------------------------------- #
# Solution polish (polish_qp): exact KKT points of both QPs
# --------------------------------------------------------------------------- #

POLISH_PROPERTY = settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
KKT_TOLERANCE = 1e-10
_FUNCTIONS = build_functions(_PARAMS)


def _proxsuite(H, g, C, l, u, eps_abs):
    """A fresh ProxSuite dense solve (no warm start, the allocator's settings): x, z (ProxSuite's signs), status."""
    qp = proxsuite.proxqp.dense.QP(H.shape[0], 0, C.shape[0])
    qp.settings.eps_abs = eps_abs
    qp.settings.eps_rel = 0.0
    qp.settings.eps_primal_inf = INFEASIBILITY_TOLERANCE
    qp.settings.eps_dual_inf = INFEASIBILITY_TOLERANCE
    qp.init(H, g, None, None, C, l, u)
    qp.solve()
    return qp.results.x.copy(), qp.results.z.copy(), qp.results.info.status


def _stance_qp(case):
    f_cz_des, tau_des, r_c, R, J = case
    out = _FUNCTIONS["hfa_stance_qp_data"](f_cz_des, tau_des, r_c, R, J)
    H, g, C, l, u = (np.array(v, dtype=float) for v in out[:5])
    return H, g.ravel(), C, l.ravel(), u.ravel(), float(out[5]), bool(float(out[8]) >= 0.5)


def _propeller_qp(tau_res, R):
    H, g, C, l, u = (np.array(v, dtype=float) for v in _FUNCTIONS["hfa_propeller_qp_data"](tau_res, R))
    return H, g.ravel(), C, l.ravel(), u.ravel()


def _assert_kkt(H, g, C, l, u, x, z, tol=KKT_TOLERANCE):
    """KKT conditions of min 1/2 x'Hx + g'x s.t. l <= Cx <= u, checked from scratch (z > 0: upper, z < 0: lower bound)."""
    r = C @ x
    np.testing.assert_array_less(np.abs(H @ x + g + C.T @ z), tol)  # stationarity
    assert np.all(r <= u + tol) and np.all(r >= l - tol)  # primal feasibility
    # Dual feasibility + complementarity of the two-sided rows: a positive
    # multiplier only at the upper bound, a negative one only at the lower
    # bound (u - l >= 1 here, so a wrong sign gives a gap of |z| at least).
    assert np.all(np.maximum(z, 0.0) * (u - r) <= tol)
    assert np.all(np.maximum(-z, 0.0) * (r - l) <= tol)


def _error_bound_holds(H, g, C, l, u, x_hat, z_hat, x_star, z_star):
    """The a-posteriori bound of ProxSuite's point (x_hat, z_hat) against the exact optimum (x_star, z_star).

    With e = x_hat - x_star and the dual residual r_d = H x_hat + g + C' z_hat,
    H e = r_d - C'(z_hat - z_star), so
    e'He = e'r_d - (Ce)'z_hat + (Ce)'z_star. The optimum's multipliers sit on
    active bounds with the right sign, so (Ce)'z_star <= sum |z_star_i| viol_i(x_hat)
    (ProxSuite's primal residual), and x_star is feasible, so
    -(Ce)'z_hat <= sum |z_hat_i| slack_i(x_hat) on z_hat's side (the
    complementarity gap, which ProxSuite's eps_abs does not control). Hence
    e'He <= e'r_d + viol . |z_star| + gap: an error of curvature lambda is
    bounded by sqrt(rhs / lambda), small in the well-conditioned directions.
    """
    e = x_hat - x_star
    r = C @ x_hat
    r_d = H @ x_hat + g + C.T @ z_hat
    violation = np.maximum(np.maximum(r - u, l - r), 0.0)
    gap = np.where(z_hat > 0, z_hat * (u - r), np.where(z_hat < 0, -z_hat * (r - l), 0.0))
    rhs = e @ r_d + violation @ np.abs(z_star) + gap.sum()
    lhs = e @ H @ e
    return lhs <= rhs + 1e-15 * (1.0 + abs(rhs)), lhs, rhs


@st.composite
def propeller_case(draw):
    """(tau_res, R): small (interior), medium and saturating residual moments at a tilted attitude."""
    scale = draw(st.sampled_from([0.05, 2.0, 40.0]))
    return draw(residual_case(max_moment=scale))


def test_polished_stance_qp_satisfies_kkt():
    """The polished polygon QP (friction usage y) is an exact KKT point, ProxSuite's own y obeys the error bound to it, and the disk finish is above it."""
    ran = []

    @POLISH_PROPERTY
    @given(case=stance_case(zero_force=False))
    def example(case):
        H, g, C, l, u, f_cz_cmd, solve_needed = _stance_qp(case)
        assume(solve_needed)
        ran.append(1)
        x_hat, z_hat, status = _proxsuite(H, g, C, l, u, EPS_ABS)
        assert status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        polished = polish_qp(H, g, C, l, u, x_hat, z_hat)
        assert polished.accepted
        _assert_kkt(H, g, C, l, u, polished.x, polished.z)
        assert np.all(polished.z[polished.active == 0] == 0) and np.count_nonzero(polished.active) <= 2
        assert np.all(np.abs(C @ polished.x - np.where(polished.active > 0, u, l))[polished.active != 0] <= POLISH_PRIMAL_TOLERANCE)
        ok, lhs, rhs = _error_bound_holds(H, g, C, l, u, x_hat, z_hat, polished.x, polished.z)
        assert ok, (lhs, rhs)
        # H's condition number is below ~2 here (only its scale varies with the demand), so every direction is
        # well conditioned: ProxSuite's y is within sqrt(bound / lambda_min) of the polished one.
        eigenvalues = np.linalg.eigvalsh(H)
        assert eigenvalues[-1] <= 10.0 * eigenvalues[0]
        assert np.max(np.abs(x_hat - polished.x)) <= math.sqrt(max(rhs, 0.0) / eigenvalues[0]) + 1e-12
        # The allocator returns the exact disk optimum: the polygon QP is its relaxation (circumscribed), so
        # its polished objective is a lower bound, attained when the polished point lies inside the disk.
        result = stance_leg_force(*case, _PARAMS)
        assert result.status == QPStatus.SOLVED and not result.polish_failed
        y = result.disk.y
        objective = lambda x: 0.5 * x @ H @ x + g @ x  # noqa: E731
        scale = max(1.0, abs(objective(polished.x)))
        assert objective(y) >= objective(polished.x) - 1e-12 * scale
        if np.linalg.norm(polished.x) <= _PARAMS.robot.limits.mu:
            np.testing.assert_allclose(y, polished.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(result.f_c[:2], f_cz_cmd * y, rtol=0, atol=1e-9 * max(1.0, f_cz_cmd))

    example()
    assert len(ran) >= 270, len(ran)  # examples that passed assume(): hypothesis may stop early (filter_too_much is suppressed)


@POLISH_PROPERTY
@given(case=propeller_case())
def test_polished_propeller_qp_satisfies_kkt_and_ignores_eps_abs(params, case):
    """eq:prop_residual_lsq polished: exact KKT point, the same at eps_abs 1e-6 and 1e-9, and the error bound of ProxSuite's dt."""
    H, g, C, l, u = _propeller_qp(*case)
    polished = {}
    for eps_abs in (1e-6, 1e-9):
        x_hat, z_hat, status = _proxsuite(H, g, C, l, u, eps_abs)
        assert status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        result = polish_qp(H, g, C, l, u, x_hat, z_hat)
        assert result.accepted
        _assert_kkt(H, g, C, l, u, result.x, result.z)
        ok, lhs, rhs = _error_bound_holds(H, g, C, l, u, x_hat, z_hat, result.x, result.z)
        assert ok, (eps_abs, lhs, rhs)
        polished[eps_abs] = (result, x_hat, rhs)
    (coarse, _, _), (fine, x_fine, rhs_fine) = polished[1e-6], polished[1e-9]
    np.testing.assert_allclose(coarse.x, fine.x, rtol=0, atol=1e-10)  # the polish removes the eps_abs dependence
    # Well-conditioned directions (the roll/pitch moment M dt, curvature 2 sigma^2 ~ 0.15): ProxSuite at 1e-9
    # is close; the collective (1,1,1) direction (curvature 2 lambda = 2e-6) is what the polish pins down.
    lam = params.hfa.residual_regularization
    eigenvalues, vectors = np.linalg.eigh(H)
    assert eigenvalues[0] == pytest.approx(2 * lam, rel=1e-6)
    along = np.abs(vectors.T @ (x_fine - fine.x))
    assert np.all(along <= np.sqrt(max(rhs_fine, 0.0) / eigenvalues) + 1e-12)
    # The allocator returns the polished point.
    allocated = propeller_residual(*case, params)
    assert allocated.status == QPStatus.SOLVED and not allocated.polish_failed
    np.testing.assert_allclose(allocated.delta_t, fine.x, rtol=0, atol=1e-9)


def _enumerated_optimum(H, g, C, l, u):
    """Exact optimum by trying every active set (each row free, at l or at u): the feasible KKT point of least objective."""
    n, m = H.shape[0], C.shape[0]
    best = None
    for sides in itertools.product((0, -1, 1), repeat=m):
        rows = [i for i in range(m) if sides[i]]
        if len(rows) > n:
            continue
        C_W = C[rows]
        if rows and np.linalg.matrix_rank(C_W) < len(rows):
            continue
        K = np.block([[H, C_W.T], [C_W, np.zeros((len(rows), len(rows)))]])
        b = np.array([u[i] if sides[i] > 0 else l[i] for i in rows])
        x = np.linalg.solve(K, np.concatenate([-g, b]))[:n]
        r = C @ x
        if np.all(r <= u + 1e-9) and np.all(r >= l - 1e-9):
            value = 0.5 * x @ H @ x + g @ x
            if best is None or value < best[1]:
                best = (x, value)
    return best[0]


@POLISH_PROPERTY
@given(case=propeller_case(), guess=st.sampled_from(["zero", "box_corner", "random"]), seed=st.integers(0, 2**16))
def test_polish_corrects_a_wrong_active_set(case, guess, seed):
    """From a poor guess (all rows free, every box row at a bound, a random point) the active-set loop still reaches the optimum."""
    H, g, C, l, u = _propeller_qp(*case)
    rng = np.random.default_rng(seed)
    if guess == "zero":
        x0, z0 = np.zeros(3), np.zeros(4)
    elif guess == "box_corner":
        x0, z0 = u[:3].copy(), np.array([1.0, 1.0, 1.0, 0.0])
    else:
        x0, z0 = rng.uniform(l[:3], u[:3]), rng.normal(0.0, 1.0, 4)
    result = polish_qp(H, g, C, l, u, x0, z0)
    assert result.accepted
    _assert_kkt(H, g, C, l, u, result.x, result.z)
    np.testing.assert_allclose(result.x, _enumerated_optimum(H, g, C, l, u), rtol=0, atol=1e-9)


def test_polish_drops_dependent_rows():
    """A constraint given twice (and scaled) is active once in the working set: well-posed KKT, the exact projection."""
    H = np.diag([2.0, 4.0])
    g = np.array([-8.0, -4.0])  # unconstrained optimum (4, 1)
    C = np.array([[1.0, 1.0], [2.0, 2.0], [1.0, -1.0]])
    l = np.array([-10.0, -20.0, -10.0])
    u = np.array([3.0, 6.0, 10.0])  # x1 + x2 <= 3 twice
    result = polish_qp(H, g, C, l, u, np.array([2.3, 0.7]), np.array([1.0, 1.0, 0.0]))
    assert result.accepted and np.count_nonzero(result.active) == 1
    # min (x1-4)^2 + 2 (x2-1)^2 on x1 + x2 = 3: 2 (x1 - 4) = 4 (x2 - 1), so x = (8/3, 1/3)
    np.testing.assert_allclose(result.x, [8.0 / 3.0, 1.0 / 3.0], rtol=0, atol=1e-14)
    _assert_kkt(H, g, C, l, u, result.x, result.z, tol=1e-13)


def test_polish_rejects_an_infeasible_problem_and_keeps_the_guess():
    """No point meets both rows: the loop runs out of independent rows, the guess comes back unchanged and not accepted."""
    H, g = np.array([[1.0]]), np.array([0.0])
    C = np.array([[1.0], [1.0]])
    l, u = np.array([-10.0, 2.0]), np.array([1.0, 10.0])  # x <= 1 and x >= 2
    x0, z0 = np.array([0.5]), np.array([0.0, -0.5])
    result = polish_qp(H, g, C, l, u, x0, z0)
    assert not result.accepted and result.iterations >= 1
    np.testing.assert_array_equal(result.x, x0)
    np.testing.assert_array_equal(result.z, z0)
    with pytest.raises(ValueError, match="shapes"):
        polish_qp(H, g, C, l, u, np.zeros(2), z0)
    with pytest.raises(ValueError, match="finite"):
        polish_qp(H, [np.nan], C, l, u, x0, z0)
    with pytest.raises(ValueError, match="l < u"):
        polish_qp(H, g, C, np.array([1.0, 2.0]), np.array([1.0, 10.0]), x0, z0)


# --------------------------------------------------------------------------- #
# Functions and input checks
# --------------------------------------------------------------------------- #


def test_functions_are_named_dense_sx(params):
    functions = build_functions(params)
    assert set(functions) == {"hfa_stance_qp_data", "hfa_stance_force_output", "hfa_propeller_qp_data", "hfa_propeller_output"}
    for name, fn in functions.items():
        assert fn.name() == name and fn.is_a("SXFunction")
        assert all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out()))
    assert functions["hfa_stance_qp_data"].name_in() == ["f_cz_des", "tau_des", "r_c", "R", "J"]
    assert functions["hfa_stance_qp_data"].name_out()[:5] == ["H", "g", "C", "l", "u"]
    sides = params.hfa.friction_polygon_sides
    assert functions["hfa_stance_qp_data"].size_out("C") == (sides + 3, 2)


def test_bad_input_raises(params):
    J = _LEG.jacobian(_LEG.ik([0, 0, -0.45]))
    with pytest.raises(ValueError, match="f_cz_des"):
        stance_leg_force(-1.0, np.zeros(3), [0, 0, -0.45], np.eye(3), J, params)
    with pytest.raises(ValueError, match="tau_des"):
        stance_leg_force(100.0, [0, np.nan, 0], [0, 0, -0.45], np.eye(3), J, params)
    with pytest.raises(ValueError, match="J must have shape"):
        stance_leg_force(100.0, np.zeros(3), [0, 0, -0.45], np.eye(3), J[:2], params)
    with pytest.raises(TypeError, match="params"):
        stance_leg_force(100.0, np.zeros(3), [0, 0, -0.45], np.eye(3), J, {"mu": 0.4})
    with pytest.raises(ValueError, match="tau_res"):
        propeller_residual([1.0, 2.0], np.eye(3), params)
    with pytest.raises(ValueError, match="sides"):
        friction_polygon(2)
