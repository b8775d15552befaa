"""Tri-rotor geometry: rotor positions r_i, thrust direction d_t, moment map M_t, propeller drag torque.

Implements the rotor part of `eq:srb_wrench` and the world-frame moment map
`M_t = [r_1 x d_t, r_2 x d_t, r_3 x d_t]` of `eq:prop_residual_lsq`. The rotors
are rigid on the trunk, so their body-frame positions are constant
(`RotorGeometry.positions`, one row per rotor).

Propeller drag: rotor i spins with direction s_i (+1 counter-clockwise seen
from above, i.e. about +d_t) and exerts on the body the reaction torque
`-s_i * kappa * t_i * d_t` (kappa = `drag_torque_ratio`, m). With three rotors
the spins cannot be balanced, so any collective thrust leaves a net yaw torque:
yaw is uncontrolled on this robot (the paper's R_des keeps the current yaw), and
the plant models this drift instead of dropping it. The allocator's model
(`eq:srb_wrench`) has no drag term, as in the paper.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from hopopt.models._casadi import numpy_call
from hopopt.params import Params

__all__ = ["Rotors"]


class Rotors:
    """Rotor maps for one parameter set; CasADi Functions in `functions`, numpy calls as methods.

    Shapes: `R` (3, 3) body to world; thrusts `t` (3,) N; outputs in W.
    """

    def __init__(self, params: Params):
        g = params.robot.rotors
        self.positions_body: np.ndarray = g.positions  # (3, 3) rows r_i in B, m
        self.spin_directions = np.array(g.spin_directions)
        self.drag_torque_ratio = g.drag_torque_ratio
        self.moment_map_body: np.ndarray = np.cross(self.positions_body, [0.0, 0.0, 1.0]).T
        self.moment_map_body.setflags(write=False)  # (3, 3) columns r_i x e_3 in B
        self.functions = self._build_functions()
        self.thrust_direction = numpy_call(self.functions["rotor_thrust_direction"])
        self.moment_map = numpy_call(self.functions["rotor_moment_map"])
        self.drag_torque = numpy_call(self.functions["rotor_drag_torque"])
        self.wrench = numpy_call(self.functions["rotor_wrench"])

    def thrust_direction_sx(self, R):
        """d_t = R e_3 (3,), world frame."""
        return R[:, 2]

    def moment_map_sx(self, R):
        """M_t (3, 3) world frame: column i is r_i x d_t with r_i = R r_i^B (m)."""
        # r_i x d_t = R (r_i^B x e_3): the map rotates with the body.
        return R @ ca.DM(self.moment_map_body)

    def drag_torque_sx(self, R, t):
        """Net propeller reaction torque (3,) N m, world frame."""
        s = ca.DM(self.spin_directions)
        return -self.drag_torque_ratio * ca.dot(s, t) * R[:, 2]

    def wrench_sx(self, R, t, with_drag=True):
        """Rotor force (3,) N and moment about the CoM (3,) N m, world frame."""
        force = R[:, 2] * ca.sum1(t)
        moment = self.moment_map_sx(R) @ t
        if with_drag:
            moment = moment + self.drag_torque_sx(R, t)
        return force, moment

    def _build_functions(self) -> dict[str, ca.Function]:
        R = ca.SX.sym("R", 3, 3)
        t = ca.SX.sym("t", 3)
        force, moment = self.wrench_sx(R, t, with_drag=True)
        return {
            "rotor_thrust_direction": ca.Function("rotor_thrust_direction", [R], [self.thrust_direction_sx(R)], ["R"], ["d_t"]),
            "rotor_moment_map": ca.Function("rotor_moment_map", [R], [self.moment_map_sx(R)], ["R"], ["M_t"]),
            "rotor_drag_torque": ca.Function("rotor_drag_torque", [R, t], [self.drag_torque_sx(R, t)], ["R", "t"], ["tau_drag"]),
            "rotor_wrench": ca.Function("rotor_wrench", [R, t], [force, moment], ["R", "t"], ["F_rotor", "tau_rotor"]),
        }
