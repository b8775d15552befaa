"""The exact friction-disk stance QP (`hopopt.hfa.disk.solve_disk_qp`, `eq:stance_force_qp`) against an independent SOCP solver.

* 1200 random stance situations through `StanceAllocator` (ProxSuite on the
  circumscribed polygon + the disk finish, the Python reference) against
  Clarabel's interior-point SOCP solve of the same problem in newtons:
  objectives equal to 1e-8 of the objective scale, the disk held to 1e-9
  relative (in fact to rounding);
* the KKT conditions of the disk problem at the returned point: stationarity
  with the disk and half-plane multipliers, their signs, complementarity;
* every branch of the solver, each from a constructed case (interior, disk,
  line, disk + line, vertex, tangent line, parallel / zero / equality rows,
  infeasible, not convex, the least-objective fallback, a wrong hint);
* hypothesis-drawn general problems (any H, g, rows) against Clarabel;
* the C++ twin's constants are the Python ones.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import clarabel
import numpy as np
import pytest
import scipy.sparse as sparse
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hopopt import params as hopopt_params
from hopopt.hfa import disk as disk_module
from hopopt.hfa.allocation import QPStatus, StanceAllocator, build_functions
from hopopt.hfa.disk import DiskActiveSet, DiskStatus, solve_disk_qp
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.models.so3 import rpy_to_R

RUNTIME = Path(disk_module.__file__).resolve().parents[1] / "codegen" / "runtime"
OBJECTIVE_TOLERANCE = 1e-8  # relative to the objective scale
DISK_TOLERANCE = 1e-9  # relative to mu f_cz
KKT_TOLERANCE = 1e-9

_PARAMS = hopopt_params.load()
_LEG = Leg3RSR(_PARAMS)
_FUNCTIONS = build_functions(_PARAMS)


# --------------------------------------------------------------------------- #
# The independent reference: Clarabel on the second-order cone
# --------------------------------------------------------------------------- #


def clarabel_disk_qp(H, g, G, l, u, radius):
    """min 1/2 y'Hy + g'y s.t. ||y|| <= radius, l <= G y <= u by Clarabel (interior point, tight tolerances): (y, solved)."""
    P = sparse.csc_matrix(np.triu(H))
    A = sparse.csc_matrix(np.vstack([[0.0, 0.0], [-1.0, 0.0], [0.0, -1.0], G, -G]))
    b = np.concatenate([[radius, 0.0, 0.0], u, -l])
    cones = [clarabel.SecondOrderConeT(3), clarabel.NonnegativeConeT(2 * len(l))]
    options = clarabel.DefaultSettings()
    options.verbose = False
    options.tol_gap_abs = options.tol_gap_rel = options.tol_feas = 1e-12
    options.tol_ktratio = 1e-10
    solution = clarabel.DefaultSolver(P, np.asarray(g, float), A, b, cones, options).solve()
    status = str(solution.status)
    return np.array(solution.x), status in ("Solved", "AlmostSolved")


def _stance_situation(rng):
    """(f_cz_des, tau_des, r_c, R, J): a reachable compressed foot, a tilted trunk, demands up to the saturated PD moment."""
    l0 = _PARAMS.robot.l0
    while True:
        length = rng.uniform(l0 - 0.10, l0 - 0.005)
        tilt, azimuth = rng.uniform(0.0, math.radians(30)), rng.uniform(-math.pi, math.pi)
        p_foot = length * np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), -math.cos(tilt)])
        if _LEG.reachable(p_foot):
            break
    R = rpy_to_R([*rng.uniform(-0.5, 0.5, 2), rng.uniform(-math.pi, math.pi)])
    J = _LEG.jacobian(_LEG.ik(p_foot))
    scale = rng.choice([1.0, 10.0, 40.0])  # N m: inside, at and far beyond the friction / torque limits
    tau_b = np.array([*rng.uniform(-scale, scale, 2), 0.0])
    f_cz = float(rng.choice([rng.uniform(0.01, 5.0), rng.uniform(5.0, 200.0), rng.uniform(200.0, 800.0)]))
    return f_cz, R @ tau_b, R @ p_foot, R, J


def _physical_terms(f_cz, tau_des, r_c, R, J):
    """eq:stance_force_qp in newtons: ||A f_xy + b||^2, torque rows G f_xy + h (numpy, independent of the allocator)."""
    P = R[:, :2].T
    r_hat = np.array([[0, -r_c[2], r_c[1]], [r_c[2], 0, -r_c[0]], [-r_c[1], r_c[0], 0]])
    A = P @ r_hat[:, :2]
    b = P @ r_hat[:, 2] * f_cz - P @ tau_des
    JtRt = J.T @ R.T
    return A, b, -JtRt[:, :2], -JtRt[:, 2] * f_cz


# --------------------------------------------------------------------------- #
# (a) 1200 stance situations against Clarabel
# --------------------------------------------------------------------------- #


def test_stance_allocation_matches_clarabel_on_the_exact_disk():
    rng = np.random.default_rng(2024)
    limits = _PARAMS.robot.limits
    mu, tau_max = limits.mu, limits.tau_max
    allocator = StanceAllocator(_PARAMS)
    compared = friction_active = torque_active = both_active = scaled = 0
    worst_objective = worst_disk = 0.0
    for _ in range(1200):
        f_cz_des, tau_des, r_c, R, J = _stance_situation(rng)
        result = allocator.solve(f_cz_des, tau_des, r_c, R, J)
        assert result.status == QPStatus.SOLVED and not result.fallback
        f_cz = result.f_cz_cmd
        A, b, G, h = _physical_terms(f_cz, tau_des, r_c, R, J)
        # Clarabel on the same problem in y = f_xy / f_cz with the objective and rows normalized (so its absolute
        # tolerances mean the same at every force); the objective compared is the physical one.
        objective_scale = (mu * f_cz * np.linalg.norm(A, 2) + np.linalg.norm(b)) ** 2
        Hy = 2 * f_cz**2 * A.T @ A / objective_scale
        gy = 2 * f_cz * A.T @ b / objective_scale
        y_ref, solved = clarabel_disk_qp(Hy, gy, f_cz * G / tau_max, (-tau_max - h) / tau_max, (tau_max - h) / tau_max, mu)
        assert solved
        f_ref = f_cz * y_ref
        err = lambda f: float(np.sum((A @ f + b) ** 2))  # noqa: E731  (N m)^2: the objective of eq:stance_force_qp
        difference = abs(err(result.f_c[:2]) - err(f_ref)) / objective_scale
        worst_objective = max(worst_objective, difference)
        assert difference <= OBJECTIVE_TOLERANCE, (difference, result.disk.active)
        # The disk holds to rounding; the torque bound exactly (the output is clipped / pulled inside).
        overshoot = (np.linalg.norm(result.f_c[:2]) - mu * f_cz) / (mu * f_cz)
        worst_disk = max(worst_disk, overshoot)
        assert overshoot <= DISK_TOLERANCE
        assert np.max(np.abs(G @ result.f_c[:2] + h)) <= tau_max * (1 + 1e-12)
        compared += 1
        friction_active += result.friction_bound_active
        torque_active += result.torque_bound_active
        both_active += result.friction_bound_active and result.torque_bound_active
        scaled += result.f_cz_scaled
    assert compared == 1200
    # The situations reach every regime: friction-limited, torque-limited, both, scaled vertical force.
    assert friction_active > 100 and torque_active > 100 and both_active > 10 and scaled > 20, (friction_active, torque_active, both_active, scaled)
    assert worst_objective <= OBJECTIVE_TOLERANCE and worst_disk <= DISK_TOLERANCE


# --------------------------------------------------------------------------- #
# (b) KKT conditions at the returned point
# --------------------------------------------------------------------------- #


def _assert_disk_kkt(H, g, G, l, u, radius, result, tol=KKT_TOLERANCE):
    """Stationarity H y + g + lambda y + sum_k w_k a_k = 0, lambda, w >= 0, complementarity, primal feasibility; from scratch."""
    y = result.y
    a = np.vstack([r for j in range(len(l)) for r in (G[j], -G[j])]) if len(l) else np.zeros((0, 2))
    bounds = np.array([c for j in range(len(l)) for c in (u[j], -l[j])])
    lam, w = result.disk_multiplier, result.plane_multipliers
    scale = max(1.0, np.max(np.abs(g)), np.max(np.abs(H)) * radius)
    residual = H @ y + g + lam * y + a.T @ w
    assert np.max(np.abs(residual)) <= tol * scale, residual
    assert lam >= -tol * scale and np.all(w >= -tol * scale), (lam, w)
    assert np.linalg.norm(y) <= radius * (1 + 1e-12)
    assert np.all(a @ y - bounds <= 1e-12)
    assert abs(lam * (radius**2 - y @ y)) <= tol * scale  # complementarity of the disk
    assert np.all(np.abs(w * (bounds - a @ y)) <= tol * scale)  # ... and of every half-plane


def test_disk_kkt_conditions_hold_at_the_allocator_point():
    """The allocator's own QP data (scaled, y = f_xy / f_cz): the multipliers it returns certify optimality."""
    rng = np.random.default_rng(5)
    allocator = StanceAllocator(_PARAMS)
    sides = _PARAMS.hfa.friction_polygon_sides
    kinds = set()
    for _ in range(600):
        case = _stance_situation(rng)
        result = allocator.solve(*case)
        H, g, C, l, u = (np.array(v, dtype=float) for v in _FUNCTIONS["hfa_stance_qp_data"](*case)[:5])
        disk = result.disk
        assert disk.status == DiskStatus.SOLVED and disk.kkt_verified
        _assert_disk_kkt(H, g.ravel(), C[sides:], l.ravel()[sides:], u.ravel()[sides:], _PARAMS.robot.limits.mu, disk)
        kinds.add((disk.active.disk, len(disk.active.planes)))
    assert kinds >= {(False, 0), (True, 0), (False, 1), (True, 1)}, kinds


# --------------------------------------------------------------------------- #
# (d) every branch, from constructed cases
# --------------------------------------------------------------------------- #

I2 = np.eye(2)
ROWS = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
WIDE = (np.full(3, -10.0), np.full(3, 10.0))


def _solve(H, g, G=ROWS, l=WIDE[0], u=WIDE[1], radius=1.0, hint=None):
    result = solve_disk_qp(H, g, G, l, u, radius, hint)
    return result


def test_branch_interior():
    r = _solve(I2, [-0.2, 0.1])
    assert r.status == DiskStatus.SOLVED and r.active == DiskActiveSet(False) and r.kkt_verified and r.candidates == 1
    np.testing.assert_allclose(r.y, [0.2, -0.1], atol=1e-15)


def test_branch_disk_alone_secular_newton():
    H = np.array([[4.0, 1.0], [1.0, 0.5]])  # ill-shaped: y(lambda) curves
    r = _solve(H, [-30.0, 20.0])
    assert r.active == DiskActiveSet(True) and r.kkt_verified and 2 <= r.newton_iterations <= 20
    assert abs(np.linalg.norm(r.y) - 1.0) <= 4e-16
    np.testing.assert_allclose((H + r.disk_multiplier * I2) @ r.y, [30.0, -20.0], rtol=1e-13)  # the secular equation
    _assert_disk_kkt(H, np.array([-30.0, 20.0]), ROWS, *WIDE, 1.0, r)
    # Tiny curvature (the QP at f_cz ~ 0): H^{-1} g is 1e10 away, Newton still converges to the circle.
    r = _solve(1e-10 * H, [-3.0, 2.0])
    assert r.active == DiskActiveSet(True) and abs(np.linalg.norm(r.y) - 1.0) <= 4e-16 and r.newton_iterations < 64
    np.testing.assert_allclose(r.y, np.array([3.0, -2.0]) / math.hypot(3.0, 2.0), atol=1e-9)


def test_branch_one_half_plane_and_its_lower_side():
    r = _solve(I2, [-0.8, 0.0], u=[0.3, 10.0, 10.0])  # y0 <= 0.3 (k = 0)
    assert r.active == DiskActiveSet(False, (0,)) and r.kkt_verified
    np.testing.assert_allclose(r.y, [0.3, 0.0], atol=1e-15)
    assert r.plane_multipliers[0] == pytest.approx(0.5, rel=1e-14)
    r = _solve(I2, [0.8, 0.0], l=[-0.3, -10.0, -10.0])  # -y0 <= 0.3 (k = 1)
    assert r.active == DiskActiveSet(False, (1,)) and r.plane_multipliers[1] == pytest.approx(0.5, rel=1e-14)


def test_branch_disk_and_half_plane_both_points():
    # y1 <= 0.6 cuts the circle at (+-0.8, 0.6); the demand pulls up and to either side.
    for sign in (1.0, -1.0):
        r = _solve(I2, [-3.0 * sign, -3.0], u=[10.0, 0.6, 10.0])
        assert r.active == DiskActiveSet(True, (2,)) and r.kkt_verified
        np.testing.assert_allclose(r.y, [0.8 * sign, 0.6], atol=1e-15)
        assert r.disk_multiplier > 0 and r.plane_multipliers[2] > 0
        _assert_disk_kkt(I2, np.array([-3.0 * sign, -3.0]), ROWS, WIDE[0], np.array([10.0, 0.6, 10.0]), 1.0, r)


def test_branch_vertex_of_two_half_planes():
    r = _solve(I2, [-1.0, -1.0], u=[0.2, 0.3, 10.0])
    assert r.active == DiskActiveSet(False, (0, 2)) and r.kkt_verified
    np.testing.assert_allclose(r.y, [0.2, 0.3], atol=1e-15)
    np.testing.assert_allclose(r.plane_multipliers[[0, 2]], [0.8, 0.7], rtol=1e-14)


def test_tangent_line_single_feasible_point_uses_the_least_objective_fallback():
    # y0 >= 1 (lower bound of row 0 at the radius): the feasible set is the single point (1, 0), a tangent
    # point whose multipliers are not unique: not KKT-verified, returned as the least-objective feasible candidate.
    r = _solve(I2, [0.5, -0.5], l=[1.0, -10.0, -10.0])
    assert r.status == DiskStatus.SOLVED and not r.kkt_verified
    assert r.active == DiskActiveSet(True, (1,))
    np.testing.assert_allclose(r.y, [1.0, 0.0], atol=1e-15)
    assert 10 < r.candidates <= 36  # no early exit: every active set was tried (points produced, <= the bound)
    y_ref, solved = clarabel_disk_qp(I2, np.array([0.5, -0.5]), ROWS, np.array([1.0, -10.0, -10.0]), WIDE[1], 1.0)
    np.testing.assert_allclose(r.y, y_ref, atol=1e-5)  # Clarabel on a one-point set: interior point to ~1e-6


def test_parallel_zero_and_equality_rows():
    # Rows 0 and 2 parallel (no vertex between them), row 1 zero (constrains nothing when 0 is within its bounds).
    G = np.array([[1.0, 0.0], [0.0, 0.0], [2.0, 0.0]])
    r = solve_disk_qp(I2, [-0.9, 0.0], G, [-1.0, -1.0, -1.0], [0.5, 1.0, 0.6], 1.0)
    assert r.active == DiskActiveSet(False, (4,)) and r.kkt_verified  # 2 y0 <= 0.6 is the tighter one
    np.testing.assert_allclose(r.y, [0.3, 0.0], atol=1e-15)
    # The zero row with bounds excluding 0: nothing is feasible.
    r = solve_disk_qp(I2, [-0.9, 0.0], G, [-1.0, 0.5, -1.0], [0.5, 1.0, 0.6], 1.0)
    assert r.status == DiskStatus.INFEASIBLE and np.all(r.y == 0)
    # An equality row (l = u) and two coincident lines: the optimum on the line.
    r = solve_disk_qp(I2, [0.0, -2.0], np.array([[1.0, -1.0], [2.0, -2.0], [0.0, 1.0]]), [0.1, 0.2, -5.0], [0.1, 0.2, 5.0], 1.0)
    assert r.status == DiskStatus.SOLVED and r.kkt_verified
    assert r.y[0] - r.y[1] == pytest.approx(0.1, abs=1e-15)
    y_ref, _ = clarabel_disk_qp(I2, np.array([0.0, -2.0]), np.array([[1.0, -1.0], [2.0, -2.0], [0.0, 1.0]]),
                                np.array([0.1, 0.2, -5.0]), np.array([0.1, 0.2, 5.0]), 1.0)  # fmt: skip
    np.testing.assert_allclose(r.y, y_ref, atol=1e-7)


def test_infeasible_and_not_convex_policies():
    r = _solve(I2, [0.0, 0.0], l=[1.5, -10.0, -10.0])  # y0 >= 1.5 misses the unit disk
    assert r.status == DiskStatus.INFEASIBLE and not r.kkt_verified and r.candidates > 0
    for H in (np.zeros((2, 2)), np.array([[1.0, 2.0], [2.0, 1.0]]), np.array([[np.nan, 0.0], [0.0, 1.0]])):
        r = _solve(H, [1.0, 0.0])
        assert r.status == DiskStatus.NOT_CONVEX and r.candidates == 0
    r = _solve(I2, [np.inf, 0.0])
    assert r.status == DiskStatus.NOT_CONVEX


def test_a_wrong_hint_costs_one_candidate_never_the_result():
    base = _solve(I2, [-3.0, -3.0], u=[10.0, 0.6, 10.0])
    for hint in (DiskActiveSet(False), DiskActiveSet(True), DiskActiveSet(False, (0, 3)), DiskActiveSet(True, (5,)), base.active):
        r = _solve(I2, [-3.0, -3.0], u=[10.0, 0.6, 10.0], hint=hint)
        np.testing.assert_array_equal(r.y, base.y)
        assert r.active == base.active
    right = _solve(I2, [-3.0, -3.0], u=[10.0, 0.6, 10.0], hint=base.active)
    assert right.candidates <= 2 < base.candidates  # (a disk-line set has two points)


def test_bad_arguments_raise_value_errors_naming_them():
    with pytest.raises(ValueError, match="H must be"):
        solve_disk_qp(np.eye(3), [0, 0], ROWS, *WIDE, 1.0)
    with pytest.raises(ValueError, match="G must be"):
        solve_disk_qp(I2, [0, 0], ROWS[:2], *WIDE, 1.0)
    with pytest.raises(ValueError, match="m <= 3"):
        solve_disk_qp(I2, [0, 0], np.zeros((4, 2)), np.zeros(4), np.ones(4), 1.0)
    with pytest.raises(ValueError, match="radius"):
        solve_disk_qp(I2, [0, 0], ROWS, *WIDE, 0.0)
    with pytest.raises(ValueError, match="hint planes"):
        solve_disk_qp(I2, [0, 0], ROWS, *WIDE, 1.0, DiskActiveSet(False, (6,)))
    with pytest.raises(ValueError, match="two-plane hint"):
        solve_disk_qp(I2, [0, 0], ROWS, *WIDE, 1.0, DiskActiveSet(True, (0, 1)))
    with pytest.raises(TypeError, match="hint"):
        solve_disk_qp(I2, [0, 0], ROWS, *WIDE, 1.0, (True, ()))


# --------------------------------------------------------------------------- #
# General problems drawn by hypothesis, against Clarabel
# --------------------------------------------------------------------------- #

_finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)


@st.composite
def general_problem(draw):
    """Any H = L L' + eps I (condition up to ~1e6), g, three rows with bounds (possibly empty), a radius."""
    L = np.array([[draw(_finite), 0.0], [draw(_finite), draw(_finite)]])
    H = L @ L.T + draw(st.sampled_from([1e-6, 1e-3, 1.0])) * I2
    g = np.array([draw(_finite), draw(_finite)]) * draw(st.sampled_from([0.01, 1.0, 100.0]))
    G = np.array([[draw(_finite), draw(_finite)] for _ in range(3)])
    center = np.array([draw(_finite) for _ in range(3)])
    width = np.array([draw(st.floats(0.0, 2.0)) for _ in range(3)])
    return H, g, G, center - width, center + width, draw(st.floats(0.05, 2.0))


@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(problem=general_problem())
def test_property_general_problems_match_clarabel(problem):
    H, g, G, l, u, radius = problem
    result = solve_disk_qp(H, g, G, l, u, radius)
    y_ref, solved = clarabel_disk_qp(H, g, G, l, u, radius)
    objective = lambda y: 0.5 * y @ H @ y + g @ y  # noqa: E731
    scale = max(1.0, np.max(np.abs(g)) * radius + np.max(np.abs(H)) * radius**2)
    if result.status == DiskStatus.SOLVED:
        assert np.linalg.norm(result.y) <= radius * (1 + 1e-12) + 1e-12
        assert np.all(G @ result.y <= u + 1e-12) and np.all(G @ result.y >= l - 1e-12)
        if result.kkt_verified:
            _assert_disk_kkt(H, g, G, l, u, radius, result)
        if solved:
            # Never worse than the interior point's answer beyond its own tolerance; equal to 1e-8 of the scale.
            assert abs(objective(result.y) - objective(y_ref)) <= OBJECTIVE_TOLERANCE * scale
    else:
        assert result.status == DiskStatus.INFEASIBLE
        # Clarabel must not find a point feasible beyond rounding.
        if solved:
            feasible = np.linalg.norm(y_ref) <= radius * (1 + 1e-7) and np.all(G @ y_ref <= u + 1e-7) and np.all(G @ y_ref >= l - 1e-7)
            assert not feasible, y_ref


# --------------------------------------------------------------------------- #
# The C++ twin carries the same constants
# --------------------------------------------------------------------------- #


def test_cpp_disk_solver_constants_are_the_python_ones():
    source = (RUNTIME / "hfa_disk_qp.hpp").read_text()

    def constant(name, kind=float):
        return kind(re.search(rf"constexpr (?:double|int) {name} = ([^;]+);", source).group(1))

    assert constant("kDiskPrimalTolerance") == disk_module.DISK_PRIMAL_TOLERANCE
    assert constant("kDiskDualTolerance") == disk_module.DISK_DUAL_TOLERANCE
    assert constant("kDiskParallelTolerance") == disk_module.DISK_PARALLEL_TOLERANCE
    assert constant("kDiskNewtonMaxIterations", int) == disk_module.DISK_NEWTON_MAX_ITERATIONS
    assert constant("kDiskMaxRows", int) == disk_module.DISK_MAX_ROWS
    assert disk_module.DISK_MAX_CANDIDATES == 36
