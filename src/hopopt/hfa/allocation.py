"""Hierarchical force allocation (paper Sec. III-C): stance leg QP, propeller residual QP, flight allocation.

Implements `eq:stance_force_qp` (leg first), `eq:leg_mapping`,
`tau_leg_alloc = r_c x f_c_cmd`, `eq:tau_residual` and `eq:prop_residual_lsq`,
solved with ProxSuite dense QPs that each allocator allocates once and
warm-starts, each solution then polished to the exact optimum
(`polish_qp`, in `hopopt.hfa.polish`), and the stance QP finished on the
exact friction disk (`solve_disk_qp`, in `hopopt.hfa.disk`). All QP data (H, g, C, l, u in ProxSuite's form
`min 1/2 x^T H x + g^T x  s.t.  l <= C x <= u`) and all post-processing come
from named CasADi SX Functions, so the generated C code is the same math:

* `hfa_stance_qp_data(f_cz_des, tau_des, r_c, R, J) -> H, g, C, l, u, f_cz_cmd, f_cz_max, f_cz_scaled, solve_needed`
* `hfa_stance_force_output(y, f_cz_cmd, tau_des, r_c, R, J) -> f_c_cmd, tau_m, tau_leg_alloc, tau_res, alpha, friction_bound_active, torque_bound_active`
* `hfa_propeller_qp_data(tau_res, R) -> H, g, C, l, u`
* `hfa_propeller_output(delta_t, R) -> thrusts, delta_t_cmd, tau_rotor, alpha, thrust_bound_active`

Choices the paper leaves open (each repeated where it is coded):

* **(roll, pitch) extraction `(.)_rp`.** The components of a world-frame
  moment along the body x and y axes, `(tau)_rp = [R e_x, R e_y]^T tau`,
  i.e. everything but the component about the body z axis. The attitude law
  has zero yaw gains, so `tau_des` has no body-z part; the rotors cannot make
  any moment about `d_t = R e_3` (no drag in the allocator model, as in the
  paper), so `(M_t dt)_rp = (M_t^B dt)_xy` is exact and the body-z part is the
  uncontrolled yaw. The same projection is used in the leg QP, in the
  residual and in the rotor QP.
* **Friction disk, exactly.** `||f_xy||_2 <= mu f_cz` is enforced as the
  disk it is (to rounding: the output is pulled inside it exactly, see
  "Exact feasibility"). ProxSuite first solves the QP with the disk relaxed
  to the regular N-gon *circumscribed* about it (N =
  `params.hfa.friction_polygon_sides`, rows `n_k . y <= mu`, normals at the
  world azimuths (2k + 1) pi / N): a linear QP that contains the disk, so it
  is feasible whenever the disk QP is, and whose polished solution names the
  active torque rows. `solve_disk_qp` (`hopopt.hfa.disk`) then returns the
  exact disk optimum by enumerating the active sets of the 2-variable
  problem (interior; disk alone, a secular equation solved by Newton;
  one torque half-plane; disk and one half-plane, the circle-line points;
  two half-planes, a vertex), trying ProxSuite's active set first: it is
  exact whatever ProxSuite returned, even when ProxSuite failed (then
  without the hint), and the onboard twin's default build runs the same
  enumeration without ProxSuite (`runtime/hfa_disk_qp.hpp`). The polygon
  rows' lower bounds are redundant (`-(mu + 1)`), so every row is finite
  and two-sided (no infinities in the generated C). `friction_bound_active`
  means the disk: `||f_xy|| >= mu f_cz - ACTIVE_TOLERANCE`.
* **Torque-infeasible vertical force.** Before the QP is posed, `f_cz_des`
  is checked against `f_cz_max`, the largest vertical force for which a
  feasible f_xy is known in closed form: f_xy = 0 (limit
  `tau_max / max_j |(J^T R^T e_z)_j|`) or the force along the leg axis, from
  the foot through the CoM, clipped to 99 % of the friction disk (no moment
  about the CoM; limit `tau_max / max_j |(J^T R^T [y_axial; 1])_j|`). If `f_cz_des`
  exceeds `(1 - SCALED_FORCE_MARGIN) f_cz_max` (1 %), it is scaled to that and
  `f_cz_scaled` says so; the QP is then still solved at the scaled force.
  **This departs from the issue text**, which asks for f_xy = 0 after the
  scaling: with the foot a few cm off-centre a purely vertical 300-400 N
  force has a 7-13 N m moment about the CoM that the rotors (about 2 N m of
  authority) cannot cancel, and in closed loop the robot pitched over within
  50 ms of such a stance tick (indoor scenario, t = 1.65 s). The solver's
  point is afterwards pulled toward the known feasible point (0 or the axial
  force) until every row and the disk hold exactly. With `f_cz_cmd = 0` (the
  paper's max(0, .) active) the disk is a point and no QP is solved. The
  solvers are never handed an infeasible QP.
* **Stance QP scaling.** The objective is `||A f_xy + b||^2` with
  A = P hat(r_c) [e_x e_y] (2 x 2). The QP handed to ProxSuite is posed in
  the friction usage `y = f_xy / f_cz_cmd` (dimensionless: the disk
  `||y|| <= mu` and the polygon rows `n_k . y <= mu` of fixed size), with the objective divided by
  `s = f_cz (f_cz |A|_F^2 + |A|_F |b|)` and the torque rows divided by
  tau_max, so H, g and the rows are O(1) at any vertical force. Posed in
  newtons, a stance with a few millinewtons of vertical force (start and end
  of stance) has a friction disk 1e-4 the size of the torque rows and
  ProxSuite declares it infeasible or stops far from the optimum; scaled, it
  solves at every force. The optimum is the same (positive scalings).
* **Stance QP conditioning.** A is singular only when r_c is horizontal,
  which the 3-RSR cannot reach with the foot below the hips, so H is positive
  definite in stance and needs no regularization (so "leg first" is exact: a
  feasible unconstrained optimum realizes the roll/pitch demand to solver
  precision).
* **Propeller regularization.** `(M_t dt)_rp` has rank 2 in 3 variables (the
  collective direction is free), so the objective adds
  `lambda ||dt||^2` with lambda = `params.hfa.residual_regularization`
  (1e-6 by default; it weighs N^2 against the (N m)^2 of the moment error,
  so its unit is m^2, not the 1/N^2 the parameter file states). It picks the
  minimum-norm deviation,
  i.e. no collective change: with a zero residual the rotors stay at
  T_base / 3 each. It shrinks the realized moment by about
  lambda / sigma_min(M)^2 (2e-5 relative by default).
* **Baseline moment.** As in the paper the rotor QP allocates `dt` only; the
  baseline `T_base / 3` on each rotor produces no moment for a symmetric Y
  layout (sum r_i parallel to e_3), which the default geometry is.
* **Exact feasibility of the output.** ProxSuite meets its constraints to
  `eps_abs`, the polished and the disk points to 1e-12. The output Functions
  scale the QP solution toward the anchor (always feasible) by the largest
  `alpha` in [0, 1] that satisfies every row and the disk (a quadratic in
  alpha) exactly, and clip hip torques and thrusts to their
  limits (a round-off guard), so the commands never break a bound.
* **Solution polish.** Every solved QP is polished (`polish_qp`): the exact
  optimum of the equality-constrained QP on the active set ProxSuite
  identified (corrected by a few dual active-set steps if it misread it),
  accepted only if primal feasible to `POLISH_PRIMAL_TOLERANCE` and dual
  feasible. ProxSuite alone leaves the rotor QP's collective direction
  (curvature 2 lambda) undetermined to ~eps_abs / (2 lambda) = 5e-4 N,
  which made the result depend on the ProxSuite build; polished, the
  solution is a deterministic function of the QP data (the onboard twin
  matches it to ~1e-14). A rejected polish keeps ProxSuite's solution and
  sets `polish_failed`. The warm start stays ProxSuite's own iterate.
* **Solver failure.** Stance: the disk finish runs whatever ProxSuite
  returned (its status stays in `solver_status`, its iterations in
  `iterations`); only a disk QP that `solve_disk_qp` reports infeasible or
  not convex (never posed by this module: see the anchor above) falls back
  to f_xy = 0, pulled to the anchor by the output Function. Rotors: a
  ProxSuite status other than solved, or a non-finite solution, falls back
  to dt = 0 (rotors at T_base / 3). The result says `fallback` and the next
  ProxSuite solve starts cold. QP data that are
  not finite (an overflowed intermediate) are not handed to ProxSuite (it
  iterated to max_iter on them, seconds per solve): that solve fails at once
  (`solver_status` "NON_FINITE_DATA", 0 iterations).
* **Activity flags.** A bound counts as active within `ACTIVE_TOLERANCE`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca
import numpy as np
import proxsuite

from hopopt.checks import finite_matrix, finite_vector
from hopopt.hfa.disk import DiskActiveSet, DiskQPResult, DiskStatus
from hopopt.hfa.disk import _solve as _solve_disk
from hopopt.hfa.planner import BufferedFunction
from hopopt.hfa.polish import (  # noqa: F401  (re-exported: part of this module's API)
    POLISH_DUAL_TOLERANCE,
    POLISH_INDEPENDENCE_TOLERANCE,
    POLISH_PRIMAL_TOLERANCE,
    PolishResult,
    _polish,
    polish_qp,
)
from hopopt.models.rotors import Rotors
from hopopt.models.so3 import hat_sx
from hopopt.params import Params

__all__ = [
    "QPStatus",
    "StanceForceResult",
    "PropellerResult",
    "FlightAllocationResult",
    "StanceAllocator",
    "PropellerAllocator",
    "stance_leg_force",
    "propeller_residual",
    "flight_allocation",
    "friction_polygon",
    "rp_projection_sx",
    "build_functions",
    "ACTIVE_TOLERANCE",
    "ZERO_FORCE",
    "PolishResult",
    "polish_qp",
    "POLISH_PRIMAL_TOLERANCE",
    "POLISH_DUAL_TOLERANCE",
    "POLISH_INDEPENDENCE_TOLERANCE",
    "NON_FINITE_DATA",
]

# A bound counts as active when the slack is below this (N for forces and
# thrusts, N m for torques): far above the solver's 1e-9, far below any
# physically meaningful margin.
ACTIVE_TOLERANCE = 1e-6

# Below this vertical force (N) the friction disk is a point: f_xy = 0, no QP.
ZERO_FORCE = 1e-9

# ProxSuite's primal/dual infeasibility thresholds for the HFA QPs (see _DenseQP).
INFEASIBILITY_TOLERANCE = 1e-12

# Solver settings: a tight absolute tolerance (the QPs are 2- and 3-variable
# problems with O(1..100) data, so this costs few iterations) and an iteration
# cap far above the few tens the warm-started solves take.
EPS_ABS = 1e-9
MAX_ITER = 1000


class QPStatus(IntEnum):
    """Outcome of one allocation QP; the integer is what the diagnostics log."""

    SOLVED = 0  # ProxSuite returned PROXQP_SOLVED
    FAILED = 1  # any other solver outcome or a non-finite solution: fallback used
    SKIPPED = 2  # no QP needed (vertical force zero)
    NOT_RUN = 3  # not this phase's QP, or the step faulted before it
    DISABLED = 4  # propellers disabled by the controller


# --------------------------------------------------------------------------- #
# Geometry helpers
# --------------------------------------------------------------------------- #


def friction_polygon(sides: int) -> tuple[np.ndarray, float]:
    """Outward unit normals (sides, 2) of a regular polygon with edge normals at the azimuths (2k + 1) pi / sides, and cos(pi / sides).

    The rows `normals @ y <= mu` are the polygon *circumscribed* about the
    disk ||y|| <= mu (ProxSuite's relaxation in `StanceAllocator`; its
    vertices lie at radius mu / cos(pi / sides), azimuths 2 pi k / sides).
    """
    if isinstance(sides, bool) or not isinstance(sides, (int, np.integer)) or sides < 3:
        raise ValueError(f"sides must be an integer >= 3 (got {sides!r})")
    angles = (2 * np.arange(sides) + 1) * np.pi / sides
    return np.stack([np.cos(angles), np.sin(angles)], axis=1), math.cos(math.pi / sides)


def rp_projection_sx(R):
    """(2, 3) P = [R e_x, R e_y]^T: (roll, pitch) components of a world-frame moment (body x, y axes)."""
    return R[:, 0:2].T


def _row_scale_sx(slopes, lower, upper):
    """Largest alpha in [0, 1] with lower <= alpha * slopes <= upper on every row the full step breaks.

    The origin (the anchor) is feasible; rows the full step (alpha = 1)
    satisfies do not limit alpha, so a solver point that sits exactly on a
    bound the anchor also touches is kept (a round-off slope there would
    otherwise pull it all the way back to the anchor).
    """
    alpha = ca.SX(1)
    for j in range(slopes.shape[0]):
        s = slopes[j]
        limit = ca.if_else(
            s > upper[j], upper[j] / s, ca.if_else(s < lower[j], lower[j] / s, 2)
        )
        alpha = ca.fmin(alpha, limit)
    return ca.fmax(0, alpha)


# --------------------------------------------------------------------------- #
# CasADi Functions
# --------------------------------------------------------------------------- #


def _disk_scale_sx(anchor, step, radius):
    """Largest alpha in [0, 1] with ||anchor + alpha step|| <= radius, when the full step leaves the disk (else 1).

    The anchor is inside (||anchor|| < radius): the positive root of
    ||step||^2 alpha^2 + 2 (anchor . step) alpha + ||anchor||^2 - radius^2,
    each branch in the form without cancellation.
    """
    ss = ca.dot(step, step)
    a_s = ca.dot(anchor, step)
    c = ca.dot(anchor, anchor) - radius**2  # <= 0
    end = anchor + step
    root = ca.sqrt(ca.fmax(0, a_s**2 - ss * c))
    alpha = ca.if_else(a_s >= 0, -c / ca.fmax(a_s + root, 1e-300), (root - a_s) / ca.fmax(ss, 1e-300))
    return ca.if_else(ca.dot(end, end) > radius**2, ca.fmin(1, ca.fmax(0, alpha)), 1)


def _stance_rows_sx(f_cz, R, J, normals, mu, tau_max):
    """Physical constraint rows of ProxSuite's stance QP in f_xy (N): C (N+3, 2), l, u, and J^T R^T.

    Rows: the circumscribed polygon n_k . f_xy <= mu f_cz (lower bound the
    redundant -(mu f_cz + 1 N)); torque -tau_max <= (-J^T R^T [f_xy; f_cz])_j <= tau_max.
    """
    JtRt = J.T @ R.T  # tau_m = -J^T R^T f_c
    G = -JtRt[:, 0:2]
    torque_offset = -JtRt[:, 2] * f_cz
    sides = normals.shape[0]
    C = ca.vertcat(ca.DM(normals), G)
    polygon_upper = ca.repmat(mu * f_cz, sides, 1)
    polygon_lower = ca.repmat(-(mu * f_cz + 1.0), sides, 1)
    lower = ca.vertcat(polygon_lower, -tau_max - torque_offset)
    upper = ca.vertcat(polygon_upper, tau_max - torque_offset)
    return C, lower, upper, JtRt


# The vertical force is kept this fraction below f_cz_max, so the QP posed on
# it always has a feasible set with an interior (ProxSuite reported false
# infeasibility on the sliver left at 0.1 % below the limit).
SCALED_FORCE_MARGIN = 1e-2


def _stance_anchor_sx(r_c, JtRt, mu, tau_max):
    """The force direction the leg can push hardest along without a moment, and the vertical limits.

    Returns (y_axial, f_cz_max_zero, f_cz_max): y_axial (2,) is f_xy / f_cz of
    the force along the leg axis (foot to CoM, zero moment about the CoM),
    clipped to 99 % of the friction disk radius mu; f_cz_max_zero (N) is the
    largest vertical force with f_xy = 0 inside the torque bound, f_cz_max (N)
    the larger of that and the largest along y_axial. For every f_cz <=
    f_cz_max the stance QP is feasible: f_xy = 0 is a feasible point up to
    f_cz_max_zero, f_cz y_axial beyond it (strictly inside the disk).
    """
    d = -r_c  # from the foot to the CoM: the force on the body with no moment about the CoM
    y_axial = d[0:2] / ca.fmax(d[2], 1e-6)
    reach = ca.norm_2(y_axial)
    cap = (1 - SCALED_FORCE_MARGIN) * mu  # strictly inside the disk
    y_axial = y_axial * ca.fmin(1, cap / ca.fmax(reach, 1e-12))

    def vertical_limit(y):
        gain = ca.mmax(ca.fabs(JtRt @ ca.vertcat(y, 1)))
        return tau_max / ca.fmax(gain, 1e-12)

    f_cz_max_zero = vertical_limit(ca.DM.zeros(2))
    f_cz_max = ca.fmax(f_cz_max_zero, vertical_limit(y_axial))
    return y_axial, f_cz_max_zero, f_cz_max


def _stance_anchor_point_sx(f_cz, y_axial, f_cz_max_zero):
    """A torque- and friction-feasible f_xy (N) at f_cz <= f_cz_max: 0, or along the leg axis beyond f_cz_max_zero."""
    return ca.if_else(f_cz <= f_cz_max_zero, ca.DM.zeros(2), f_cz * y_axial)


def build_functions(params: Params) -> dict[str, ca.Function]:
    """The allocation Functions for one parameter set (limits, mu, polygon sides, rotor geometry baked in)."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    limits, gains = params.robot.limits, params.hfa
    tau_max, mu = limits.tau_max, limits.mu
    normals, _ = friction_polygon(gains.friction_polygon_sides)
    sides = normals.shape[0]
    options = {"cse": True}

    f_cz_des = ca.SX.sym("f_cz_des")
    f_cz_cmd = ca.SX.sym("f_cz_cmd")
    y = ca.SX.sym("y", 2)
    tau_des = ca.SX.sym("tau_des", 3)
    tau_res = ca.SX.sym("tau_res", 3)
    r_c = ca.SX.sym("r_c", 3)
    R = ca.SX.sym("R", 3, 3)
    J = ca.SX.sym("J", 3, 3)
    delta_t = ca.SX.sym("delta_t", 3)
    P = rp_projection_sx(R)
    r_hat = hat_sx(r_c)

    # --- stance QP data ------------------------------------------------ #
    JtRt = J.T @ R.T
    # The QP at f_cz is feasible iff some f_xy in the disk keeps every motor
    # within tau_max; f_cz_max (closed form, see _stance_anchor_sx) guarantees one.
    _, _, f_cz_max = _stance_anchor_sx(r_c, JtRt, mu, tau_max)
    f_cz_scaled = f_cz_des > (1 - SCALED_FORCE_MARGIN) * f_cz_max
    f_cz = ca.if_else(f_cz_scaled, (1 - SCALED_FORCE_MARGIN) * f_cz_max, f_cz_des)
    # (r_c x f_c)_rp - (tau_des)_rp = A f_xy + b
    A = P @ r_hat[:, 0:2]
    b = P @ r_hat[:, 2] * f_cz - P @ tau_des
    # Scaled QP (see the module docstring): y = f_xy / f_cz, objective divided by
    # s = f_cz (f_cz |A|^2 + |A| |b|), torque rows divided by tau_max.
    f_safe = ca.fmax(f_cz, ZERO_FORCE)
    norm_A = ca.norm_fro(A)
    s = ca.fmax(f_safe * (f_safe * norm_A**2 + norm_A * ca.norm_2(b)), 1e-300)
    C_phys, lower_phys, upper_phys, _ = _stance_rows_sx(f_cz, R, J, normals, mu, tau_max)
    G = C_phys[sides:, :]
    C = ca.vertcat(ca.DM(normals), f_safe * G / tau_max)
    lower = ca.vertcat(ca.DM.ones(sides, 1) * -(mu + 1.0), lower_phys[sides:] / tau_max)
    upper = ca.vertcat(ca.DM.ones(sides, 1) * mu, upper_phys[sides:] / tau_max)
    H = 2 * f_safe**2 * (A.T @ A) / s
    g = 2 * f_safe * (A.T @ b) / s
    solve_needed = f_cz > ZERO_FORCE
    stance_data = ca.Function(
        "hfa_stance_qp_data",
        [f_cz_des, tau_des, r_c, R, J],
        [ca.densify(x) for x in (H, g, C, lower, upper, f_cz, f_cz_max, f_cz_scaled, solve_needed)],
        ["f_cz_des", "tau_des", "r_c", "R", "J"],
        ["H", "g", "C", "l", "u", "f_cz_cmd", "f_cz_max", "f_cz_scaled", "solve_needed"],
        options,
    )

    # --- stance output: exact feasibility, eq:leg_mapping, tau_leg_alloc, eq:tau_residual
    C_phys, lower_phys, upper_phys, JtRt = _stance_rows_sx(f_cz_cmd, R, J, normals, mu, tau_max)
    y_axial, f_cz_max_zero, _ = _stance_anchor_sx(r_c, JtRt, mu, tau_max)
    anchor = _stance_anchor_point_sx(f_cz_cmd, y_axial, f_cz_max_zero)
    # Pull the solver's point toward the feasible anchor until the torque rows and the
    # disk hold exactly (the polygon rows are ProxSuite's relaxation: not enforced here).
    step = f_cz_cmd * y - anchor
    G_phys = C_phys[sides:, :]
    alpha_rows = _row_scale_sx(G_phys @ step, lower_phys[sides:] - G_phys @ anchor, upper_phys[sides:] - G_phys @ anchor)
    alpha = ca.fmin(alpha_rows, _disk_scale_sx(anchor, step, mu * f_cz_cmd))
    f_c = ca.vertcat(anchor + alpha * step, f_cz_cmd)
    tau_m_raw = -JtRt @ f_c
    tau_m = ca.fmin(tau_max, ca.fmax(-tau_max, tau_m_raw))
    tau_leg_alloc = ca.cross(r_c, f_c)
    friction_slack = ca.norm_2(f_c[0:2]) - mu * f_cz_cmd  # N, the disk of eq:stance_force_qp
    friction_active = ca.logic_and(f_cz_cmd > ZERO_FORCE, friction_slack >= -ACTIVE_TOLERANCE)
    torque_active = ca.mmax(ca.fabs(tau_m_raw)) >= tau_max - ACTIVE_TOLERANCE
    stance_output = ca.Function(
        "hfa_stance_force_output",
        [y, f_cz_cmd, tau_des, r_c, R, J],
        [ca.densify(x) for x in (f_c, tau_m, tau_leg_alloc, tau_des - tau_leg_alloc, alpha, friction_active, torque_active)],
        ["y", "f_cz_cmd", "tau_des", "r_c", "R", "J"],
        ["f_c_cmd", "tau_m", "tau_leg_alloc", "tau_res", "alpha", "friction_bound_active", "torque_bound_active"],
        options,
    )

    # --- propeller QP data --------------------------------------------- #
    rotors = Rotors(params)
    M = ca.DM(rotors.moment_map_body[0:2, :])  # (M_t dt)_rp = R[:, :2]^T R M_t^B dt = (M_t^B dt)_xy
    lam = gains.residual_regularization
    T_base, t_max, T_max = limits.T_base, limits.t_max, limits.T_max
    b_res = -P @ tau_res
    C_prop = ca.DM(np.vstack([np.eye(3), np.ones((1, 3))]))
    lower_prop = ca.DM([-T_base / 3] * 3 + [-T_base])
    upper_prop = ca.DM([t_max - T_base / 3] * 3 + [T_max - T_base])
    H_prop = 2 * (M.T @ M + lam * ca.DM.eye(3))
    propeller_data = ca.Function(
        "hfa_propeller_qp_data",
        [tau_res, R],
        [ca.densify(ca.SX(x)) for x in (H_prop, 2 * M.T @ b_res, C_prop, lower_prop, upper_prop)],
        ["tau_res", "R"],
        ["H", "g", "C", "l", "u"],
        options,
    )

    # --- propeller output ---------------------------------------------- #
    alpha_t = _row_scale_sx(C_prop @ delta_t, lower_prop, upper_prop)
    dt_cmd = alpha_t * delta_t
    thrusts = ca.fmin(t_max, ca.fmax(0, T_base / 3 + dt_cmd))
    tau_rotor = R @ ca.DM(rotors.moment_map_body) @ thrusts
    thrust_active = ca.logic_or(
        ca.logic_or(ca.mmax(thrusts) >= t_max - ACTIVE_TOLERANCE, ca.mmin(thrusts) <= ACTIVE_TOLERANCE),
        ca.sum1(thrusts) >= T_max - ACTIVE_TOLERANCE,
    )
    propeller_output = ca.Function(
        "hfa_propeller_output",
        [delta_t, R],
        [ca.densify(x) for x in (thrusts, dt_cmd, tau_rotor, alpha_t, thrust_active)],
        ["delta_t", "R"],
        ["thrusts", "delta_t_cmd", "tau_rotor", "alpha", "thrust_bound_active"],
        options,
    )
    return {f.name(): f for f in (stance_data, stance_output, propeller_data, propeller_output)}


# --------------------------------------------------------------------------- #
# Result dataclasses
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class StanceForceResult:
    """`eq:stance_force_qp` outcome.

    f_c (3,) N world frame: the feasible contact force on the body,
    [f_xy_cmd; f_cz_cmd]. tau_m (3,) N m: hip torques J^T (-R^T f_c)
    (`eq:leg_mapping`). tau_leg_alloc = r_c x f_c and tau_res = tau_des -
    tau_leg_alloc (`eq:tau_residual`), (3,) N m world frame.
    """

    f_c: np.ndarray
    tau_m: np.ndarray
    tau_leg_alloc: np.ndarray
    tau_res: np.ndarray
    f_cz_des: float  # N, as requested
    f_cz_cmd: float  # N, after the torque-limit scaling
    f_cz_max: float  # N, largest vertical force with a known torque- and friction-feasible f_xy (0 or axial)
    f_cz_scaled: bool  # f_cz_des was above f_cz_max and was scaled (the QP still ran)
    status: QPStatus  # SOLVED: the exact disk optimum; FAILED: disk QP infeasible / not convex / non-finite data
    solver_status: str  # ProxSuite's status name (its polygon step), or "" when no QP was solved
    iterations: int  # ProxSuite's iterations
    friction_bound_active: bool  # ||f_xy|| >= mu f_cz - ACTIVE_TOLERANCE (the disk)
    torque_bound_active: bool
    fallback: bool  # the solver failed and f_xy = 0 was used
    alpha: float  # the exact-feasibility scale applied to the solver's f_xy (1: none)
    solve_time_us: float  # ProxSuite update + solve + polish + disk finish wall time, us (0 when no QP)
    polish_failed: bool  # ProxSuite solved, but `polish_qp` rejected its point: the disk finish ran without a hint
    disk: DiskQPResult | None = None  # the exact disk solve (`solve_disk_qp`): active set, multipliers; None when not run


@dataclass(frozen=True)
class PropellerResult:
    """`eq:prop_residual_lsq` outcome.

    thrusts (3,) N: t_cmd = T_base/3 1 + dt_cmd. delta_t (3,) N: dt_cmd.
    tau_rotor (3,) N m world frame: M_t t_cmd, the moment of the commanded
    thrusts in the allocator's model (no drag).
    """

    thrusts: np.ndarray
    delta_t: np.ndarray
    tau_rotor: np.ndarray
    status: QPStatus
    solver_status: str
    iterations: int
    thrust_bound_active: bool  # a per-rotor bound or the collective limit is active
    fallback: bool  # the solver failed and dt = 0 was used
    alpha: float
    solve_time_us: float  # update + solve + polish wall time, us
    polish_failed: bool  # solved, but `polish_qp` rejected its point: ProxSuite's own dt was used


@dataclass(frozen=True)
class FlightAllocationResult:
    """Flight allocation: f_c = 0, the rotors track (tau_des)_rp around T_base."""

    f_c: np.ndarray  # (3,) zeros
    tau_leg_alloc: np.ndarray  # (3,) zeros
    tau_res: np.ndarray  # (3,) = tau_des
    propeller: PropellerResult


# --------------------------------------------------------------------------- #
# Allocators (each owns its ProxSuite workspace)
# --------------------------------------------------------------------------- #


_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_NO_GUESS = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
_WARM_START = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT


@dataclass(frozen=True)
class _QPOutcome:
    """One `_DenseQP.solve`: the solution (None on failure), ProxSuite's status name and iterations, the wall time, the polish."""

    x: np.ndarray | None
    solver_status: str
    iterations: int
    time_us: float
    polish_failed: bool  # solved, but the polish was rejected: x is ProxSuite's own solution
    active: np.ndarray | None = None  # the accepted polish's working set (+1 upper / -1 lower / 0 per row), else None


# `solver_status` of a QP not handed to ProxSuite because its data were not finite (status FAILED).
NON_FINITE_DATA = "NON_FINITE_DATA"


class _DenseQP:
    """A ProxSuite dense QP allocated once: init on the first solve, then update + warm-started solve, then `polish_qp`."""

    def __init__(self, n: int, n_in: int, eps_abs: float, max_iter: int):
        if not (isinstance(max_iter, (int, np.integer)) and not isinstance(max_iter, bool) and max_iter >= 1):
            raise ValueError(f"max_iter must be a positive integer (got {max_iter!r})")
        if not (np.isfinite(eps_abs) and eps_abs > 0):
            raise ValueError(f"eps_abs must be positive (got {eps_abs!r})")
        self.qp = proxsuite.proxqp.dense.QP(n, 0, n_in)
        self.qp.settings.eps_abs = float(eps_abs)
        self.qp.settings.eps_rel = 0.0
        self.qp.settings.max_iter = int(max_iter)
        self.qp.settings.initial_guess = _WARM_START
        self.qp.settings.verbose = False
        # Both QPs are feasible by construction (the stance QP through its anchor,
        # the propeller QP at delta_t = 0): ProxSuite's infeasibility tests (1e-4
        # by default) only misfire on them, on thin feasible sets near the limits.
        self.qp.settings.eps_primal_inf = INFEASIBILITY_TOLERANCE
        self.qp.settings.eps_dual_inf = INFEASIBILITY_TOLERANCE
        self.initialized = False

    def reset(self) -> None:
        """Forget the warm start: the next solve re-initializes (cold start)."""
        self.initialized = False

    def solve(self, H, g, C, l, u) -> _QPOutcome:
        """Solve, then polish a solved QP (`polish_qp`); the time covers update + solve + polish, in us.

        The warm start of the next solve is ProxSuite's own last iterate (its
        results are not overwritten by the polished point), as before the
        polish existed.
        """
        start = time.perf_counter()
        if not (np.isfinite(H).all() and np.isfinite(g).all() and np.isfinite(C).all() and np.isfinite(l).all() and np.isfinite(u).all()):
            # Non-finite data (inputs so large that an intermediate overflowed): ProxSuite
            # would run to max_iter on it, for seconds; fail at once, as the onboard twin does.
            self.initialized = False
            return _QPOutcome(x=None, solver_status=NON_FINITE_DATA, iterations=0, time_us=(time.perf_counter() - start) * 1e6, polish_failed=False)
        warm = self.initialized
        if warm:
            self.qp.update(H=H, g=g, C=C, l=l, u=u)
            self.qp.solve()
        else:
            self._cold_solve(H, g, C, l, u)
        results = self.qp.results
        iterations = int(results.info.iter)
        ok = results.info.status == _SOLVED and bool(np.isfinite(results.x).all())
        if not ok and warm:
            # ProxSuite sometimes reports a feasible-by-construction QP infeasible
            # from a warm start (carried-over proximal parameters); one retry from
            # scratch, as the onboard twin does, before falling back.
            self._cold_solve(H, g, C, l, u)
            results = self.qp.results
            iterations += int(results.info.iter)
            ok = results.info.status == _SOLVED and bool(np.isfinite(results.x).all())
        info = results.info
        x = results.x
        polish_failed = False
        active = None
        if ok:
            polished = _polish(H, g, C, l, u, x, results.z)
            polish_failed = not polished.accepted
            x = polished.x if polished.accepted else x.copy()
            active = polished.active if polished.accepted else None
        else:
            self.initialized = False  # do not warm-start from a failed solve
            x = None
        elapsed_us = (time.perf_counter() - start) * 1e6
        return _QPOutcome(
            x=x, solver_status=info.status.name, iterations=iterations, time_us=elapsed_us, polish_failed=polish_failed, active=active
        )

    def _cold_solve(self, H, g, C, l, u) -> None:
        # A cold start must not depend on what the workspace solved before
        # (reset -> reproducible runs; failure -> no garbage warm start).
        self.qp.settings.initial_guess = _NO_GUESS
        self.qp.init(H, g, None, None, C, l, u)
        self.qp.solve()
        self.qp.settings.initial_guess = _WARM_START
        self.initialized = True


def _get_functions(params: Params) -> dict[str, ca.Function]:
    # Building the Functions takes milliseconds; standalone calls (one solver
    # per call) reuse them per parameter object. Params are immutable.
    key = id(params)
    hit = _FUNCTION_CACHE.get(key)
    if hit is not None and hit[0] is params:
        return hit[1]
    if len(_FUNCTION_CACHE) > 8:
        _FUNCTION_CACHE.clear()
    functions = build_functions(params)
    _FUNCTION_CACHE[key] = (params, functions)
    return functions


_FUNCTION_CACHE: dict[int, tuple[Params, dict[str, ca.Function]]] = {}


def _check_params(params) -> Params:
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params, as returned by hopopt.params.load() (got {type(params).__name__})")
    return params


class StanceAllocator:
    """Leg-first stance allocation `eq:stance_force_qp` on the exact friction disk, with its own preallocated ProxSuite QP.

    `solve(f_cz_des, tau_des, r_c, R, J) -> StanceForceResult`. One instance
    per consumer (the controller owns one); consecutive ProxSuite solves are
    warm-started from the previous solution. Each solve: ProxSuite on the
    circumscribed-polygon relaxation, its polish, then `solve_disk_qp` on the
    disk with the polished active set as the first candidate (see the module
    docstring, "Friction disk, exactly").
    """

    def __init__(self, params: Params, eps_abs: float = EPS_ABS, max_iter: int = MAX_ITER):
        self.params = _check_params(params)
        functions = _get_functions(params)
        self.functions = {name: functions[name] for name in ("hfa_stance_qp_data", "hfa_stance_force_output")}
        self._data = BufferedFunction(self.functions["hfa_stance_qp_data"])
        self._output = BufferedFunction(self.functions["hfa_stance_force_output"])
        self.sides = params.hfa.friction_polygon_sides
        self.mu = float(params.robot.limits.mu)
        self._qp = _DenseQP(2, self.sides + 3, eps_abs, max_iter)
        self._zero_xy = np.zeros(2)

    def reset(self) -> None:
        """Drop the warm start (deterministic restart)."""
        self._qp.reset()

    def solve(self, f_cz_des, tau_des, r_c, R, J) -> StanceForceResult:
        """Allocate the stance contact force.

        f_cz_des (N, >= 0): vertical force of `eq:push_impedance_energy`;
        tau_des (3,) N m and r_c (3,) m: world frame; R (3, 3) body to world;
        J (3, 3) m/rad: leg Jacobian (body frame).
        """
        if isinstance(f_cz_des, bool) or not isinstance(f_cz_des, (int, float, np.floating, np.integer)):
            raise TypeError(f"f_cz_des must be a real number in N (got {type(f_cz_des).__name__})")
        if not (math.isfinite(f_cz_des) and f_cz_des >= 0):
            raise ValueError(f"f_cz_des must be finite and non-negative (got {f_cz_des!r})")
        return self.solve_unchecked(
            float(f_cz_des),
            finite_vector("tau_des", tau_des, 3),
            finite_vector("r_c", r_c, 3),
            finite_matrix("R", R),
            finite_matrix("J", J),
        )

    def _hint(self, active: np.ndarray | None) -> DiskActiveSet | None:
        """The disk active set named by the polished polygon QP's working set (None without one)."""
        if active is None:
            return None
        disk = bool(np.any(active[: self.sides] != 0))
        planes = tuple(2 * j + (0 if side > 0 else 1) for j, side in enumerate(active[self.sides :]) if side != 0)
        if len(planes) > 2 or (disk and len(planes) > 1):
            return None
        return DiskActiveSet(disk, planes)

    def solve_unchecked(self, f_cz_des: float, tau_des, r_c, R, J) -> StanceForceResult:
        """`solve` without the input checks (the controller's hot path; inputs come from its own Functions)."""
        H, g, C, l, u, f_cz_cmd, f_cz_max, f_cz_scaled, solve_needed = self._data(f_cz_des, tau_des, r_c, R, J)
        f_cz_cmd = float(f_cz_cmd)
        y = self._zero_xy
        status, solver_status, iterations, solve_time_us, fallback, polish_failed = QPStatus.SKIPPED, "", 0, 0.0, False, False
        disk = None
        if solve_needed >= 0.5:
            start = time.perf_counter()
            outcome = self._qp.solve(H, g, C, l, u)
            solver_status, iterations, polish_failed = outcome.solver_status, outcome.iterations, outcome.polish_failed
            if outcome.solver_status == NON_FINITE_DATA:
                status, fallback = QPStatus.FAILED, True
            else:
                sides = self.sides
                disk = _solve_disk(
                    H.tolist(), g.ravel().tolist(), C[sides:].tolist(), l.ravel()[sides:].tolist(), u.ravel()[sides:].tolist(),
                    self.mu, self._hint(outcome.active),
                )
                if disk.status == DiskStatus.SOLVED:
                    status, y = QPStatus.SOLVED, disk.y
                else:
                    status, fallback = QPStatus.FAILED, True
            solve_time_us = (time.perf_counter() - start) * 1e6
        f_c, tau_m, tau_leg_alloc, tau_res, alpha, friction_active, torque_active = self._output(
            y, f_cz_cmd, tau_des, r_c, R, J
        )
        return StanceForceResult(
            f_c=f_c.copy(),
            tau_m=tau_m.copy(),
            tau_leg_alloc=tau_leg_alloc.copy(),
            tau_res=tau_res.copy(),
            f_cz_des=f_cz_des,
            f_cz_cmd=f_cz_cmd,
            f_cz_max=float(f_cz_max),
            f_cz_scaled=bool(f_cz_scaled >= 0.5),
            status=status,
            solver_status=solver_status,
            iterations=iterations,
            friction_bound_active=bool(friction_active >= 0.5),
            torque_bound_active=bool(torque_active >= 0.5),
            fallback=fallback,
            alpha=float(alpha),
            solve_time_us=solve_time_us,
            polish_failed=polish_failed,
            disk=disk,
        )


class PropellerAllocator:
    """Residual propeller allocation `eq:prop_residual_lsq` with its own preallocated ProxSuite QP.

    `solve(tau_res, R) -> PropellerResult`; warm-started like `StanceAllocator`.
    """

    def __init__(self, params: Params, eps_abs: float = EPS_ABS, max_iter: int = MAX_ITER):
        self.params = _check_params(params)
        functions = _get_functions(params)
        self.functions = {name: functions[name] for name in ("hfa_propeller_qp_data", "hfa_propeller_output")}
        self._data = BufferedFunction(self.functions["hfa_propeller_qp_data"])
        self._output = BufferedFunction(self.functions["hfa_propeller_output"])
        self._qp = _DenseQP(3, 4, eps_abs, max_iter)
        self._zero_t = np.zeros(3)

    def reset(self) -> None:
        """Drop the warm start (deterministic restart)."""
        self._qp.reset()

    def solve(self, tau_res, R) -> PropellerResult:
        """Thrusts for the residual moment tau_res (3,) N m (world frame) at attitude R (3, 3)."""
        return self.solve_unchecked(finite_vector("tau_res", tau_res, 3), finite_matrix("R", R))

    def solve_unchecked(self, tau_res, R) -> PropellerResult:
        """`solve` without the input checks (the controller's hot path)."""
        H, g, C, l, u = self._data(tau_res, R)
        outcome = self._qp.solve(H, g, C, l, u)
        if outcome.x is None:
            status, fallback, delta_t = QPStatus.FAILED, True, self._zero_t
        else:
            status, fallback, delta_t = QPStatus.SOLVED, False, outcome.x
        thrusts, dt_cmd, tau_rotor, alpha, thrust_active = self._output(delta_t, R)
        return PropellerResult(
            thrusts=thrusts.copy(),
            delta_t=dt_cmd.copy(),
            tau_rotor=tau_rotor.copy(),
            status=status,
            solver_status=outcome.solver_status,
            iterations=outcome.iterations,
            thrust_bound_active=bool(thrust_active >= 0.5),
            fallback=fallback,
            alpha=float(alpha),
            solve_time_us=outcome.time_us,
            polish_failed=outcome.polish_failed,
        )


# --------------------------------------------------------------------------- #
# Standalone calls (one solver per call; convenient for tests and scripts)
# --------------------------------------------------------------------------- #


def stance_leg_force(f_cz_des, tau_des, r_c, R, J, params: Params) -> StanceForceResult:
    """`eq:stance_force_qp` on a fresh solver (see `StanceAllocator.solve` for the arguments)."""
    return StanceAllocator(_check_params(params)).solve(f_cz_des, tau_des, r_c, R, J)


def propeller_residual(tau_res, R, params: Params) -> PropellerResult:
    """`eq:prop_residual_lsq` on a fresh solver: thrusts for tau_res (3,) N m world frame at attitude R."""
    return PropellerAllocator(_check_params(params)).solve(tau_res, R)


def flight_allocation(tau_des, R, params: Params) -> FlightAllocationResult:
    """Flight: f_c = 0, so tau_leg_alloc = 0 and the rotors take tau_res = tau_des around T_base.

    This is the paper's flight allocation with the leg still (no hip torques).
    `HFAController` adds the moment that cancels its hip torques' reaction
    (`hfa_flight_residual`, "Swing reaction" in `hfa.planner`) before the
    same propeller QP.
    """
    tau_des = finite_vector("tau_des", tau_des, 3)
    propeller = PropellerAllocator(_check_params(params)).solve(tau_des, R)
    return FlightAllocationResult(f_c=np.zeros(3), tau_leg_alloc=np.zeros(3), tau_res=tau_des.copy(), propeller=propeller)
