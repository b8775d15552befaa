"""3-RSR parallel leg kinematics: closed-form IK, FK, Jacobian J(q) and J^T force map (`eq:leg_mapping`).

Geometry (body frame B, origin at the CoM; see `hopopt.params.LegGeometry`):
chain i has radial unit u_i = (cos a_i, sin a_i, 0) and tangential unit
t_i = (-sin a_i, cos a_i, 0); its hip is at h_i = r_h u_i + z_h e_z and its
hip axis is t_i. The knee centre is

    k_i(q_i) = h_i + L_upper (cos q_i u_i - sin q_i e_z),

so q_i = 0 has the upper link horizontal and outward and q_i > 0 swings it
down (a positive rotation about t_i). The distal revolute axes meet at the
foot point, which therefore stays at distance L_lower from every knee centre:
||p_foot - k_i(q_i)|| = L_lower. Everything below follows from these three
sphere constraints:

* IK, per chain: with d = p - h_i, the constraint reads
  A cos q + B sin q = K, A = d.u_i, B = -d_z, K = (|d|^2 + L_u^2 - L_l^2) / (2 L_u),
  so q = atan2(B, A) - acos(K / sqrt(A^2 + B^2)) (the knee-outward branch).
  Reachable iff |K| <= sqrt(A^2 + B^2) for all three chains.
* FK: the foot is equidistant (L_lower) from the three knees, so it lies on
  the normal through the knees' circumcentre c: p = c + s n with
  s = sqrt(L_l^2 - |k_1 - c|^2), n the unit normal pointing down.
* Jacobian: differentiating the constraints gives A_J p_dot = D q_dot with
  rows (p - k_i)^T of A_J and D = diag((p - k_i) . k_i'(q_i)), so
  J = dp_foot/dq = A_J^{-1} D (body frame, m/rad).

Every map is a named CasADi SX `Function` (exportable to C) with a numpy call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.models._casadi import numpy_call
from hopopt.params import LegGeometry, Params

__all__ = ["Leg3RSR", "WorkspaceError", "ChainFrames"]


class WorkspaceError(ValueError):
    """A foot position the 3-RSR leg cannot reach."""


@dataclass(frozen=True)
class ChainFrames:
    """(3, 3) arrays, one row per chain, body frame: hip centres, radial and axis units."""

    hips: np.ndarray  # m
    radial: np.ndarray  # u_i
    axes: np.ndarray  # t_i, the hip revolute axes


def chain_frames(leg: LegGeometry) -> ChainFrames:
    """Hip centres h_i, radial units u_i and hip axes t_i of the three chains."""
    a = np.asarray(leg.chain_azimuths)
    radial = np.stack([np.cos(a), np.sin(a), np.zeros(3)], axis=1)
    axes = np.stack([-np.sin(a), np.cos(a), np.zeros(3)], axis=1)
    hips = leg.hip_radius * radial + np.array([0.0, 0.0, leg.hip_height])
    for array in (radial, axes, hips):
        array.setflags(write=False)
    return ChainFrames(hips=hips, radial=radial, axes=axes)


class Leg3RSR:
    """Kinematics of the 3-RSR leg, built from the loaded parameters.

    Numpy calls (all body frame, SI): `ik(p_foot) -> q` (rad, (3,)),
    `fk(q) -> p_foot` (m, (3,)), `jacobian(q) -> J` ((3, 3), m/rad),
    `torques(q, f_leg) -> tau_m = J^T f_leg` (N m; `f_leg` is the force the
    leg exerts on the ground, `f_leg = -R^T f_c`, `eq:leg_mapping`).
    The CasADi Functions are in `functions` (`leg_ik`, `leg_fk`,
    `leg_jacobian`, `leg_torques`, `leg_knees`).
    """

    def __init__(self, params: Params):
        self.geometry: LegGeometry = params.robot.leg
        self.l0: float = params.robot.l0
        self.tau_max: float = params.robot.limits.tau_max
        self.frames = chain_frames(self.geometry)
        self.functions: dict[str, ca.Function] = self._build_functions()
        self._ik = numpy_call(self.functions["leg_ik"])
        self.fk = numpy_call(self.functions["leg_fk"])
        self.jacobian = numpy_call(self.functions["leg_jacobian"])
        self.torques = numpy_call(self.functions["leg_torques"])
        self.knees = numpy_call(self.functions["leg_knees"])

    # ------------------------------------------------------------------ #
    # Symbolic construction
    # ------------------------------------------------------------------ #

    def knee_sx(self, q):
        """(3,) hip angles -> (3, 3) knee centres k_i as rows, and their dk_i/dq_i rows."""
        g, fr = self.geometry, self.frames
        e_z = ca.DM([0.0, 0.0, 1.0])
        knees, dknees = [], []
        for i in range(3):
            u = ca.DM(fr.radial[i])
            h = ca.DM(fr.hips[i])
            knees.append((h + g.upper_length * (ca.cos(q[i]) * u - ca.sin(q[i]) * e_z)).T)
            dknees.append((g.upper_length * (-ca.sin(q[i]) * u - ca.cos(q[i]) * e_z)).T)
        return ca.vertcat(*knees), ca.vertcat(*dknees)

    def ik_sx(self, p):
        """Closed-form IK; returns q (3,) and the reach margin min_i(1 - |K_i| / rho_i).

        A negative margin means the point is out of reach; q is then computed
        with K/rho clamped to [-1, 1] (the closest reachable angle per chain),
        so generated code never produces NaN.
        """
        g, fr = self.geometry, self.frames
        q, margins = [], []
        for i in range(3):
            d = p - ca.DM(fr.hips[i])
            A = ca.dot(d, ca.DM(fr.radial[i]))
            B = -d[2]
            K = (ca.dot(d, d) + g.upper_length**2 - g.lower_length**2) / (2 * g.upper_length)
            rho = ca.sqrt(A**2 + B**2)
            ratio = K / rho
            margins.append(1 - ca.fabs(ratio))
            q.append(ca.atan2(B, A) - ca.acos(ca.fmin(1, ca.fmax(-1, ratio))))
        margin = ca.fmin(margins[0], ca.fmin(margins[1], margins[2]))
        return ca.vertcat(*q), margin

    def fk_sx(self, q):
        """Closed-form FK: the foot point below the knees' circumcentre."""
        knees, _ = self.knee_sx(q)
        k1, k2, k3 = knees[0, :].T, knees[1, :].T, knees[2, :].T
        a, b = k1 - k3, k2 - k3
        axb = ca.cross(a, b)
        axb_sq = ca.dot(axb, axb)
        centre = k3 + ca.cross(ca.dot(a, a) * b - ca.dot(b, b) * a, axb) / (2 * axb_sq)
        normal = axb / ca.sqrt(axb_sq)
        normal = -ca.sign(normal[2]) * normal  # the branch with the foot below the knees
        r_sq = ca.dot(k1 - centre, k1 - centre)
        height = ca.sqrt(ca.fmax(0, self.geometry.lower_length**2 - r_sq))
        return centre + height * normal

    def jacobian_sx(self, q):
        """J = dp_foot/dq by implicit differentiation of the sphere constraints."""
        p = self.fk_sx(q)
        knees, dknees = self.knee_sx(q)
        rows = [p.T - knees[i, :] for i in range(3)]
        A_J = ca.vertcat(*rows)
        D = ca.diag(ca.vertcat(*[ca.dot(rows[i], dknees[i, :]) for i in range(3)]))
        return ca.solve(A_J, D)

    def _build_functions(self) -> dict[str, ca.Function]:
        q = ca.SX.sym("q", 3)
        p = ca.SX.sym("p_foot", 3)
        f_leg = ca.SX.sym("f_leg", 3)
        q_ik, margin = self.ik_sx(p)
        J = self.jacobian_sx(q)
        knees, _ = self.knee_sx(q)
        return {
            "leg_ik": ca.Function("leg_ik", [p], [q_ik, margin], ["p_foot"], ["q", "reach_margin"]),
            "leg_fk": ca.Function("leg_fk", [q], [self.fk_sx(q)], ["q"], ["p_foot"]),
            "leg_jacobian": ca.Function("leg_jacobian", [q], [J], ["q"], ["J"]),
            "leg_torques": ca.Function("leg_torques", [q, f_leg], [J.T @ f_leg], ["q", "f_leg"], ["tau_m"]),
            "leg_knees": ca.Function("leg_knees", [q], [knees], ["q"], ["knees"]),
        }

    # ------------------------------------------------------------------ #
    # Numeric API
    # ------------------------------------------------------------------ #

    def ik(self, p_foot) -> np.ndarray:
        """Hip angles (3,) rad for a foot position (3,) m in B; `WorkspaceError` if unreachable."""
        p = np.asarray(p_foot, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"p_foot must be a finite 3-vector (got {p_foot!r})")
        out = self._ik(p)
        if out["reach_margin"] < 0 or p[2] >= self.geometry.hip_height:
            l_min, l_max = self.leg_length_range(p)
            raise WorkspaceError(
                f"foot position {np.array2string(p, precision=4)} m (leg length {np.linalg.norm(p):.4f} m) "
                f"is outside the 3-RSR workspace; along this direction the reachable leg length is "
                f"[{l_min:.4f}, {l_max:.4f}] m"
            )
        return out["q"]

    def reachable(self, p_foot) -> bool:
        """True when the foot position (3,) m in B is inside the workspace."""
        p = np.asarray(p_foot, dtype=float)
        return bool(self._ik(p)["reach_margin"] >= 0 and p[2] < self.geometry.hip_height)

    def leg_length_range(self, direction, l_max_search: float | None = None) -> tuple[float, float]:
        """Reachable leg lengths [l_min, l_max] (m) along a body-frame direction (bisection).

        Returns (nan, nan) if no length along that direction is reachable.
        """
        d = np.asarray(direction, dtype=float)
        d = d / np.linalg.norm(d)
        g = self.geometry
        top = l_max_search or (abs(g.hip_height) + g.hip_radius + g.upper_length + g.lower_length)
        grid = np.linspace(1e-3, top, 400)
        ok = np.array([self.reachable(l * d) for l in grid])
        if not ok.any():
            return (math.nan, math.nan)
        i_lo, i_hi = np.argmax(ok), len(ok) - 1 - np.argmax(ok[::-1])

        def refine(a, b):  # a reachable, b not
            for _ in range(60):
                m = 0.5 * (a + b)
                a, b = (m, b) if self.reachable(m * d) else (a, m)
            return a

        l_lo = grid[i_lo] if i_lo == 0 else refine(grid[i_lo], grid[i_lo - 1])
        l_hi = grid[i_hi] if i_hi == len(grid) - 1 else refine(grid[i_hi], grid[i_hi + 1])
        return (float(l_lo), float(l_hi))

    def vertical_force_capacity(self, p_foot) -> float:
        """Largest vertical ground force F (N) with ||J^T (0, 0, -F)||_inf <= tau_max, trunk level."""
        J = self.jacobian(self.ik(p_foot))
        return float(self.tau_max / np.max(np.abs(J[2, :])))
