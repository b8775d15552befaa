"""A controller written outside hopopt, named by import path (`user_controllers:SpringHopper`) in the tests.

The README shows the same controller run through `hopopt compare`.
"""

import numpy as np

from hopopt.interface import Actuation
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.models.rotors import Rotors


class SpringHopper:
    """Stance: the leg as a spring (k, plus a push while extending); flight: straight leg; rotors: roll/pitch PD."""

    rate_hz = 500.0

    def __init__(self, params, k=1500.0, push=30.0):
        self.params, self.leg, self.k, self.push = params, Leg3RSR(params), k, push
        self.q_straight = self.leg.ik([0.0, 0.0, -params.robot.l0])
        self.moment_pinv = np.linalg.pinv(Rotors(params).moment_map_body[:2])  # roll/pitch moment -> thrusts

    def reset(self, estimate):
        pass

    def step(self, t, estimate, command):
        p_foot = self.leg.fk(estimate.q)  # body frame, CoM to foot
        l, l0 = np.linalg.norm(p_foot), self.params.robot.l0
        if l < l0 - 0.005:  # stance: force on the body along the leg, away from the foot
            f = (self.k * (l0 - l) + (self.push if estimate.v[2] > 0 else 0.0)) * -p_foot / l
            tau = -self.leg.jacobian(estimate.q).T @ f
        else:
            tau = 8.0 * (self.q_straight - estimate.q) - 0.3 * estimate.qd
        roll_pitch = np.array([np.arctan2(estimate.R[2, 1], estimate.R[2, 2]), -np.arcsin(estimate.R[2, 0])])
        moment = -2.7 * roll_pitch - 1.8 * estimate.omega[:2]  # N m, the HFA's flight gains
        thrusts = self.params.robot.limits.T_base / 3 + self.moment_pinv @ moment
        limits = self.params.robot.limits
        return Actuation(tau_m=np.clip(tau, -limits.tau_max, limits.tau_max), thrusts=np.clip(thrusts, 0.0, limits.t_max))


def make_spring_hopper(params):
    """A factory function (what `module:factory` may also name)."""
    return SpringHopper(params)


def zero_latency_hfa(params):
    """The HFA as a user factory, with zero compute latency (what the stability analysis gives the built-ins)."""
    from hopopt.hfa import HFAController
    from hopopt.timing import ZERO_TIMING

    return HFAController(params, timing=ZERO_TIMING)


def not_a_controller(params):
    return object()
