"""The symbolic data of the HFA allocation QPs: named CasADi SX Functions (`eq:stance_force_qp`, `eq:prop_residual_lsq`).

`build_functions(params)` returns the four Functions that pose both QPs of
`hopopt.hfa.allocation` in ProxSuite's dense form
`min 1/2 x^T H x + g^T x  s.t.  l <= C x <= u` and post-process their
solutions; `hopopt.codegen` exports the same Functions to C, so the onboard
code is the same math. Limits, mu, the polygon sides and the rotor geometry
are baked in per parameter set.

* `hfa_stance_qp_data(f_cz_des, tau_des, r_c, R, J) -> H, g, C, l, u, f_cz_cmd, f_cz_max, f_cz_scaled, solve_needed`
* `hfa_stance_force_output(y, f_cz_cmd, tau_des, r_c, R, J) -> f_c_cmd, tau_m, tau_leg_alloc, tau_res, alpha, friction_bound_active, torque_bound_active`
* `hfa_propeller_qp_data(tau_res, R) -> H, g, C, l, u`
* `hfa_propeller_output(delta_t, R) -> thrusts, delta_t_cmd, tau_rotor, alpha, thrust_bound_active`

Units, frames and shapes: f_cz_des, f_cz_cmd, f_cz_max (N, scalars);
tau_des, tau_res, tau_leg_alloc, tau_rotor (3,) N m and r_c (3,) m (CoM to
foot), world frame; R (3, 3) body to world; J (3, 3) m/rad, the leg Jacobian
in the body frame; tau_m (3,) N m hip torques; f_c_cmd (3,) N, world frame,
the contact force on the body. Stance QP: the variable y (2,) = f_xy /
f_cz_cmd (dimensionless friction usage), H (2, 2), g (2,), C (N + 3, 2)
(N = `params.hfa.friction_polygon_sides` circumscribed-polygon rows, then the
three torque rows divided by tau_max), l, u (N + 3,). Propeller QP: the
variable delta_t (3,) N (thrust deviations from T_base / 3), H (3, 3), g (3,),
C (4, 3) (the three rotors, then the collective), l, u (4,); thrusts (3,) N.
Flags and `solve_needed` are 0/1 doubles; alpha in [0, 1] is the
exact-feasibility scale toward the anchor.

The modelling choices (the `(.)_rp` projection, the circumscribed polygon and
the disk, the torque-limit scaling of f_cz and its anchor, the scaling of the
stance QP, the propeller regularization, the exact feasibility of the output)
are documented in `hopopt.hfa.allocation`'s docstring.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from hopopt.models.rotors import Rotors
from hopopt.models.so3 import hat_sx
from hopopt.params import Params

__all__ = [
    "friction_polygon",
    "rp_projection_sx",
    "build_functions",
    "ACTIVE_TOLERANCE",
    "ZERO_FORCE",
    "SCALED_FORCE_MARGIN",
]

# A bound counts as active when the slack is below this (N for forces and
# thrusts, N m for torques): far above the solver's 1e-9, far below any
# physically meaningful margin.
ACTIVE_TOLERANCE = 1e-6

# Below this vertical force (N) the friction disk is a point: f_xy = 0, no QP.
ZERO_FORCE = 1e-9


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
    # Scaled QP (see `hopopt.hfa.allocation`, "Stance QP scaling"): y = f_xy / f_cz, objective divided by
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
