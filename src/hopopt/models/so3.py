"""Rotation helpers on SO(3): hat/vee, exp/log, ZYX roll-pitch-yaw, attitude error of `eq:pd_attitude`.

Each operation is a named CasADi `Function` (SX, C-exportable) built once at
import, with a numpy call beside it (`hat`, `exp`, ... take and return numpy
arrays). Conventions (README, "Conventions"): `R` maps body vectors to world, roll/pitch/yaw
are ZYX (`R = Rz(yaw) Ry(pitch) Rx(roll)`), angles in rad.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from hopopt.models._casadi import numpy_call

# Below this squared angle the Rodrigues coefficients use their Taylor series:
# the closed forms divide 0 by 0 at theta = 0 and lose digits just above it.
_SMALL_ANGLE_SQ = 1e-8


def hat_sx(w):
    """(3,) -> (3, 3) skew matrix with hat(w) @ x = w x x."""
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]),
        ca.horzcat(w[2], 0, -w[0]),
        ca.horzcat(-w[1], w[0], 0),
    )


def vee_sx(S):
    """(3, 3) skew -> (3,); the antisymmetric part is taken, so vee(hat(w)) = w."""
    return 0.5 * ca.vertcat(S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1])


def exp_sx(w):
    """Rodrigues: rotation vector (3,) rad -> R in SO(3)."""
    theta_sq = ca.dot(w, w)
    theta = ca.sqrt(theta_sq + 1e-300)  # the offset keeps the derivative finite at 0
    small = theta_sq < _SMALL_ANGLE_SQ
    a = ca.if_else(small, 1 - theta_sq / 6 + theta_sq**2 / 120, ca.sin(theta) / theta)
    b = ca.if_else(small, 0.5 - theta_sq / 24 + theta_sq**2 / 720, (1 - ca.cos(theta)) / theta_sq)
    W = hat_sx(w)
    return ca.SX.eye(3) + a * W + b * (W @ W)


def log_sx(R):
    """R in SO(3) -> rotation vector (3,) rad, |w| in [0, pi].

    theta = atan2(|v|, cos theta) with v = vee(R) = sin(theta) axis is well
    conditioned at every angle (acos is not near 0 and pi). Near theta = pi the
    antisymmetric part vanishes; the axis is then read from the symmetric part,
    axis axis^T = ((R + R^T) / 2 - cos(theta) I) / (1 - cos(theta)) (its largest
    diagonal column), with its sign fixed by the small antisymmetric part left.
    """
    cos_theta = ca.fmin(1, ca.fmax(-1, (ca.trace(R) - 1) / 2))
    v = vee_sx(R)  # = sin(theta) * axis
    sin_theta = ca.sqrt(ca.dot(v, v) + 1e-300)
    theta = ca.atan2(sin_theta, cos_theta)
    small = (1 - cos_theta) < _SMALL_ANGLE_SQ / 2
    near_pi = cos_theta < -0.99
    generic = theta / sin_theta * v
    series = (1 + (1 - cos_theta) / 3) * v  # theta / sin(theta) ~ 1 + theta^2 / 6
    B = ((R + R.T) / 2 - cos_theta * ca.SX.eye(3)) / ca.fmax(1 - cos_theta, 1e-300)  # = axis axis^T
    col = ca.if_else(
        ca.logic_and(B[0, 0] >= B[1, 1], B[0, 0] >= B[2, 2]),
        B[:, 0],
        ca.if_else(B[1, 1] >= B[2, 2], B[:, 1], B[:, 2]),
    )
    sign = ca.if_else(ca.dot(col, v) < 0, -1, 1)
    axis_pi = sign * col / ca.norm_2(col)
    return ca.if_else(small, series, ca.if_else(near_pi, theta * axis_pi, generic))


def rpy_to_R_sx(rpy):
    """ZYX angles (roll, pitch, yaw) rad -> R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = ca.cos(rpy[0]), ca.sin(rpy[0])
    cp, sp = ca.cos(rpy[1]), ca.sin(rpy[1])
    cy, sy = ca.cos(rpy[2]), ca.sin(rpy[2])
    return ca.vertcat(
        ca.horzcat(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        ca.horzcat(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        ca.horzcat(-sp, cp * sr, cp * cr),
    )


def R_to_rpy_sx(R):
    """R -> ZYX (roll, pitch, yaw) rad, pitch in [-pi/2, pi/2]."""
    roll = ca.atan2(R[2, 1], R[2, 2])
    pitch = ca.asin(ca.fmin(1, ca.fmax(-1, -R[2, 0])))
    yaw = ca.atan2(R[1, 0], R[0, 0])
    return ca.vertcat(roll, pitch, yaw)


def attitude_error_sx(R_des, R):
    """e_R = 1/2 (R_des^T R - R^T R_des)^vee of `eq:pd_attitude`, body frame."""
    # vee_sx already halves the antisymmetric part; the paper's 1/2 is applied on top.
    return 0.5 * vee_sx(R_des.T @ R - R.T @ R_des)


def _build():
    w = ca.SX.sym("w", 3)
    S = ca.SX.sym("S", 3, 3)
    R = ca.SX.sym("R", 3, 3)
    R_des = ca.SX.sym("R_des", 3, 3)
    rpy = ca.SX.sym("rpy", 3)
    return {
        "hat": ca.Function("so3_hat", [w], [hat_sx(w)], ["w"], ["W"]),
        "vee": ca.Function("so3_vee", [S], [vee_sx(S)], ["S"], ["w"]),
        "exp": ca.Function("so3_exp", [w], [exp_sx(w)], ["w"], ["R"]),
        "log": ca.Function("so3_log", [R], [log_sx(R)], ["R"], ["w"]),
        "rpy_to_R": ca.Function("so3_rpy_to_R", [rpy], [rpy_to_R_sx(rpy)], ["rpy"], ["R"]),
        "R_to_rpy": ca.Function("so3_R_to_rpy", [R], [R_to_rpy_sx(R)], ["R"], ["rpy"]),
        "attitude_error": ca.Function(
            "so3_attitude_error", [R_des, R], [attitude_error_sx(R_des, R)], ["R_des", "R"], ["e_R"]
        ),
    }


FUNCTIONS: dict[str, ca.Function] = _build()

hat = numpy_call(FUNCTIONS["hat"])
vee = numpy_call(FUNCTIONS["vee"])
exp = numpy_call(FUNCTIONS["exp"])
log = numpy_call(FUNCTIONS["log"])
rpy_to_R = numpy_call(FUNCTIONS["rpy_to_R"])
R_to_rpy = numpy_call(FUNCTIONS["R_to_rpy"])
attitude_error = numpy_call(FUNCTIONS["attitude_error"])


# --- plain numpy versions for hot loops (the simulator's integrator) -------- #
# These are an independent implementation; tests check them against the
# CasADi Functions above.


def hat_np(w: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) skew matrix (numpy, no CasADi call overhead)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_np(w: np.ndarray) -> np.ndarray:
    """Rodrigues formula in numpy: rotation vector (3,) rad -> (3, 3) R."""
    theta_sq = float(w @ w)
    if theta_sq < _SMALL_ANGLE_SQ:
        a = 1 - theta_sq / 6 + theta_sq**2 / 120
        b = 0.5 - theta_sq / 24 + theta_sq**2 / 720
    else:
        theta = np.sqrt(theta_sq)
        a = np.sin(theta) / theta
        b = (1 - np.cos(theta)) / theta_sq
    W = hat_np(w)
    return np.eye(3) + a * W + b * (W @ W)


def rpy_np(R: np.ndarray) -> np.ndarray:
    """R -> ZYX (roll, pitch, yaw) rad in numpy."""
    return np.array(
        [np.arctan2(R[2, 1], R[2, 2]), np.arcsin(np.clip(-R[2, 0], -1, 1)), np.arctan2(R[1, 0], R[0, 0])]
    )


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (polar decomposition by SVD); removes round-off drift."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """The one place where quaternion order changes: [w, x, y, z] -> Pinocchio's [x, y, z, w]."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.array([q[1], q[2], q[3], q[0]])


def quat_xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Pinocchio's [x, y, z, w] -> hopopt's [w, x, y, z]."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.array([q[3], q[0], q[1], q[2]])
