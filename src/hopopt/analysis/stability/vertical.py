"""The stance vertical loop of `eq:push_impedance_energy`, linearized about the stance trajectory."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

from hopopt.analysis.stability.loops import _json_number, _positive
from hopopt.params import Params

__all__ = ["VerticalLoop", "vertical_loop"]


@dataclass(frozen=True)
class VerticalLoop:
    """`eq:push_impedance_energy` (second form) linearized about the stance trajectory (SI units).

    stiffness k_z + k_E m g (N/m); damping b_z + k_E m pdot_z at mid-stance
    (pdot_z = 0), N s/m; natural_frequency_hz sqrt(k / m) / 2 pi; damping_ratio
    b / (2 sqrt(k m)); predicted_stance_time_s: the linear spring-damper
    m pddot = k (h_des - p) - b pdot - m g started at the touchdown height
    (l0) with -v_td, until it comes back up to it (inf if it does not);
    touchdown_velocity_m_s: v_td (speed, > 0). Over the stance the
    linearized damping b_z + k_E m pdot_z runs from touchdown (pdot_z = -v_td)
    to liftoff (+v_td): damping_range_n_s_per_m and damping_ratio_range
    (touchdown, liftoff). equilibrium_height_m: h_des - m g / k;
    predicted_compression_m: l0 minus the lowest height of that trajectory.
    """

    stiffness_n_per_m: float
    damping_n_s_per_m: float
    natural_frequency_hz: float
    damping_ratio: float
    predicted_stance_time_s: float
    touchdown_velocity_m_s: float
    mass_kg: float
    damping_range_n_s_per_m: tuple[float, float]
    damping_ratio_range: tuple[float, float]
    equilibrium_height_m: float
    touchdown_height_m: float
    predicted_compression_m: float

    def to_json(self) -> dict:
        out = {}
        for key, value in asdict(self).items():
            out[key] = [_json_number(v) for v in value] if isinstance(value, tuple) else _json_number(value)
        return out


def _return_time(A: np.ndarray, y0: np.ndarray, period: float) -> tuple[float, float]:
    """(first t > 0 with y(t)[0] back at y0[0], min y[0] before it) for y' = A y; (inf, min over the window) if none."""
    t = np.linspace(0.0, 4.0 * period, 4001)[1:]
    states = expm(A[None, :, :] * t[:, None, None]) @ y0
    offset = states[:, 0] - y0[0]
    back = np.nonzero((offset[:-1] < 0) & (offset[1:] >= 0))[0]
    if len(back) == 0:
        return math.inf, float(states[:, 0].min())
    i = back[0]
    t_back = brentq(lambda s: float((expm(A * s) @ y0)[0] - y0[0]), t[i], t[i + 1], xtol=1e-13)
    return t_back, float(states[: i + 2, 0].min())


def vertical_loop(params: Params, touchdown_velocity=None) -> VerticalLoop:
    """Linearize `eq:push_impedance_energy` about the stance: stiffness, damping, frequency, stance time.

    touchdown_velocity: the CoM's downward speed at touchdown (m/s, > 0);
    default sqrt(2 g (h_des - l0)), a drop from the apex. Approximate: the
    law's force offset k (h_des - p_z) is large at touchdown (the equilibrium
    h_des - m g / k lies above l0, so the linear spring is pre-compressed),
    its -1/2 k_E m pdot^2 term is replaced by its tangent at pdot = 0, the
    max(0, .) (the leg only pushes) is dropped, and the controller's stance
    starts only at l <= l0 - Delta_td (the flight joint PD holds the leg
    before), while the model starts at the contact, p_z = l0, vertical leg.
    """
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    robot, hfa = params.robot, params.hfa
    m, g, l0 = robot.mass, robot.gravity, robot.l0
    if touchdown_velocity is None:
        v_td = math.sqrt(2 * g * (hfa.h_des - l0))  # dropped from the apex
    else:
        v_td = _positive("touchdown_velocity", touchdown_velocity)
    k = hfa.k_z + hfa.k_E * m * g
    b = hfa.b_z
    b_range = (hfa.b_z - hfa.k_E * m * v_td, hfa.b_z + hfa.k_E * m * v_td)
    critical = 2 * math.sqrt(k * m)
    omega_n = math.sqrt(k / m)
    equilibrium = hfa.h_des - m * g / k
    A = np.array([[0.0, 1.0], [-k / m, -b / m]])
    stance_time, lowest = _return_time(A, np.array([l0 - equilibrium, -v_td]), 2 * math.pi / omega_n)
    return VerticalLoop(
        stiffness_n_per_m=k,
        damping_n_s_per_m=b,
        natural_frequency_hz=omega_n / (2 * math.pi),
        damping_ratio=b / critical,
        predicted_stance_time_s=stance_time,
        touchdown_velocity_m_s=v_td,
        mass_kg=m,
        damping_range_n_s_per_m=b_range,
        damping_ratio_range=(b_range[0] / critical, b_range[1] / critical),
        equilibrium_height_m=equilibrium,
        touchdown_height_m=l0,
        predicted_compression_m=l0 - (lowest + equilibrium),
    )
