"""The 1D vertical hopper under `eq:push_impedance_energy` alone: its apex-to-apex map (a `PoincareMap`).

A point mass m (`robot.mass`) on a massless leg of rest length l0
(`robot.l0`) over flat ground, z the CoM height (m) above the foot. Flight:
ballistic (closed form). Stance: the paper's vertical law with the CoM
height above the foot p_z = z and its rate v_z = z_dot,

    m z'' = -m g + max(0, k_z (h_des - z) - b_z z' + k_E (E_des - E_sys)),
    E_sys = m z'^2 / 2 + m g z,  E_des = m g h_des              (Table I gains),

integrated with scipy's `solve_ivp` (DOP853, tight tolerances) up to the
liftoff event (the leg back at l0, z rising). Touchdown and stance start: the
law acts from z <= l0 - touchdown_threshold, the HFA's touchdown detection
(`hfa.fsm`, Delta_td = 0.020 m), until z returns to l0, its liftoff
detection; in between, during compression, the massless leg carries no force
(the controller is still in flight). The hysteresis is what lets this law
sustain hopping: the preloaded impedance k_z (h_des - z) is conservative
over [z_min, l0 - Delta_td] and pushes over the extra band [l0 - Delta_td,
l0] on the way up only, ~6.5 J a hop with Table I's gains, which balances
the damping b_z. With touchdown_threshold = 0 (law over the whole stance
z < l0) the vertical law only dissipates: P(z) < z for every apex above l0
and the hopping dies out (there is no orbit to analyse).

What it leaves out of the robot: the 500 Hz sampling of the law and of the
phase switches, the tri-rotor's baseline thrust, the leg's joint PD and
impact in the first Delta_td of compression, the trunk's rotation. It gives
the vertical multiplier of the continuous-time law, to compare with the
vertical multiplier of the full orbit (`floquet.FloquetResult.multiplier_of("z")`).
State on the apex section: the apex height z (m); coordinates ("z",).

Sampled variant (`rate_hz` given): the law and the two phase switches are
evaluated only at the controller's ticks t_k = k / rate_hz from the apex
(the clock re-synchronised there, as in `hop.py`) and the force is held
over each tick (zero-order hold), so every tick is a constant-acceleration
arc in closed form; the massless leg keeps pushing past l0 until the tick
that sees z >= l0. Its map is piecewise smooth (the signature is the ticks
per phase), which isolates the effect of the sampling on the vertical multiplier.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from hopopt.analysis.stability.hop import HopFailed
from hopopt.analysis.stability.orbit import MapEvaluation
from hopopt.params import Params

__all__ = ["VerticalHopperMap"]


class VerticalHopperMap:
    """Apex height (m) -> next apex height of the 1D hopper (a `PoincareMap` with coordinates ("z",)).

    params: the robot and Table I's vertical gains (k_z, b_z, k_E, h_des);
    touchdown_threshold (m): where the law starts below l0 (default
    `hfa.delta_td`); h_des (m): target apex height of the law (default
    `hfa.h_des`); rtol, atol: `solve_ivp` tolerances; max_stance_time (s);
    rate_hz: None for the continuous law, or the controller rate (e.g.
    `hfa.rate_hz`, 500 Hz) for the sampled variant.
    """

    coordinates = ("z",)
    units = ("m",)

    def __init__(self, params: Params, touchdown_threshold: float | None = None, h_des: float | None = None,
                 rtol: float = 1e-12, atol: float = 1e-13, max_stance_time: float = 1.0, rate_hz: float | None = None):  # fmt: skip
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        robot, gains = params.robot, params.hfa
        self.mass, self.gravity, self.l0 = robot.mass, robot.gravity, robot.l0
        self.k_z, self.b_z, self.k_E = gains.k_z, gains.b_z, gains.k_E
        self.h_des = _number("h_des", gains.h_des if h_des is None else h_des, positive=True)
        delta = _number("touchdown_threshold", gains.delta_td if touchdown_threshold is None else touchdown_threshold)
        if not 0 <= delta < self.l0:
            raise ValueError(f"touchdown_threshold must be in [0, l0 = {self.l0}) m (got {delta!r})")
        self.touchdown_threshold = delta
        self.rtol, self.atol = _number("rtol", rtol, positive=True), _number("atol", atol, positive=True)
        self.max_stance_time = _number("max_stance_time", max_stance_time, positive=True)
        self.rate_hz = None if rate_hz is None else _number("rate_hz", rate_hz, positive=True)

    def force(self, z: float, v: float) -> float:
        """`eq:push_impedance_energy` (energy form) at height z (m) and rate v (m/s): f_cz_des (N) >= 0."""
        m, g = self.mass, self.gravity
        energy = 0.5 * m * v * v + m * g * z
        return max(0.0, self.k_z * (self.h_des - z) - self.b_z * v + self.k_E * (m * g * self.h_des - energy))

    def evaluate(self, x) -> MapEvaluation:
        """One hop from the apex height x = [z] (m): `MapEvaluation` with period, stance time (law on), next apex."""
        z_apex = _apex(x)
        if self.rate_hz is not None:
            return self._evaluate_sampled(z_apex)
        g, l0 = self.gravity, self.l0
        z_on = l0 - self.touchdown_threshold
        if z_apex <= z_on:
            raise HopFailed(f"apex {z_apex:.6g} m is not above the stance height l0 - Delta_td = {z_on:.6g} m")
        t_fall = math.sqrt(2.0 * (z_apex - z_on) / g)

        def liftoff(t, y):
            return y[0] - l0

        liftoff.terminal, liftoff.direction = True, 1.0
        stance = solve_ivp(
            lambda t, y: (y[1], self.force(y[0], y[1]) / self.mass - g), (0.0, self.max_stance_time),
            (z_on, -g * t_fall), method="DOP853", events=liftoff, rtol=self.rtol, atol=self.atol,
        )  # fmt: skip
        if stance.status != 1 or len(stance.t_events[0]) == 0:
            raise HopFailed(f"no liftoff within {self.max_stance_time} s of stance ({stance.message})")
        t_stance = float(stance.t_events[0][0])
        v_liftoff = float(stance.y_events[0][0][1])
        if not v_liftoff > 0:
            raise HopFailed(f"liftoff without upward velocity ({v_liftoff:.3g} m/s)")
        z_next = l0 + v_liftoff**2 / (2.0 * g)
        return MapEvaluation(x_next=np.array([z_next]), period_s=t_fall + t_stance + v_liftoff / g,
                             apex_height_m=z_next, stance_time_s=t_stance)  # fmt: skip

    def _evaluate_sampled(self, z_apex: float) -> MapEvaluation:
        """One hop with the law and the phase switches at the ticks (ZOH), each tick in closed form."""
        g, l0, period = self.gravity, self.l0, 1.0 / self.rate_hz
        z_on = l0 - self.touchdown_threshold
        if z_apex <= l0:
            raise HopFailed(f"apex {z_apex:.6g} m is not above the leg length l0 = {l0:.6g} m")
        z, v, stance, ticks = z_apex, 0.0, False, [0, 0, 0]  # ticks before, in and after the stance
        for k in range(int(math.ceil((2 * math.sqrt(2 * z_apex / g) + self.max_stance_time) / period))):
            if not stance and ticks[1] == 0 and z <= z_on:
                stance = True
            elif stance and z >= l0:
                stance = False
            a = (self.force(z, v) if stance else 0.0) / self.mass - g
            ticks[0 if ticks[1] == 0 and not stance else (1 if stance else 2)] += 1
            if ticks[1] > 0 and not stance and v > 0 >= v + a * period:  # the apex, in this flight tick
                t = v / g
                top = z + 0.5 * v * t
                return MapEvaluation(x_next=np.array([top]), period_s=k * period + t, apex_height_m=top,
                                     stance_time_s=ticks[1] * period, signature=tuple(ticks[:2]))  # fmt: skip
            z, v = z + v * period + 0.5 * a * period * period, v + a * period
        raise HopFailed("no apex after a stance within the time limit")

    def __call__(self, x) -> np.ndarray:
        return self.evaluate(x).x_next

    def initial_guess(self) -> np.ndarray:
        """The law's target apex h_des (m)."""
        return np.array([self.h_des])

    def fd_steps(self) -> np.ndarray:
        """1e-6 m."""
        return np.array([1e-6])


def _number(name: str, value, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number (got {value!r})")
    if positive and not value > 0:
        raise ValueError(f"{name} must be positive (got {value!r})")
    return float(value)


def _apex(x) -> float:
    a = np.asarray(x, dtype=float).reshape(-1) if np.ndim(x) <= 1 else np.asarray(x)
    if a.shape != (1,) or not np.isfinite(a).all():
        raise ValueError(f"the vertical hopper's state is [z] (1,) m, finite (got {x!r})")
    return float(a[0])
