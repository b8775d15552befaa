"""External disturbances: impulsive pushes at a point of the body, and wind (steady plus gusts).

* `Push`: a constant world-frame force `force` (N) applied for `duration` (s)
  from `start` (s) at a body-fixed point `point` (m, in B: the trunk's CoM
  (0, 0, 0), a rotor hub `params.robot.rotors.positions[i]`, or any point).
  On the SRB it is the wrench (F, (R point) x F) about the CoM, the arm
  turning with the trunk. The push's
  start and end are exact time events of the integrator (it splits the
  control interval there), so the impulse is exactly force * duration.
* `Wind`: air velocity w(t) = mean + gust(t), each gust component an
  Ornstein-Uhlenbeck process with standard deviation `gust_std` (m/s) and
  correlation time `gust_time_constant` (s), drawn from the run's seed and
  sampled once per control tick (exact OU update over the tick). The force on
  the robot is quadratic drag at the CoM,
  F = 1/2 rho C_d A |w - v| (w - v), with `drag_area` = C_d A (m^2). It is
  held over each control tick (zero-order hold): gusts have time constants of
  hundreds of milliseconds, so a 2 ms hold changes nothing measurable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Push", "Wind", "Disturbances", "DisturbanceModel", "PushInputs", "AIR_DENSITY"]

AIR_DENSITY = 1.2  # kg/m^3, sea level at 20 C


def _vector3(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (3,) or not np.isfinite(array).all():
        raise ValueError(f"{name} must be a finite 3-vector (got {value!r})")
    array = array.copy()
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Push:
    """Rectangular force pulse: start (s), duration (s), force (3,) N in W, point (3,) m in B."""

    start: float
    duration: float
    force: np.ndarray
    point: np.ndarray
    label: str = "push"

    def __post_init__(self):
        if not (math.isfinite(self.start) and self.start >= 0):
            raise ValueError(f"push.start must be a finite time >= 0 s (got {self.start!r})")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"push.duration must be a positive finite time in s (got {self.duration!r})")
        object.__setattr__(self, "force", _vector3("push.force", self.force))
        object.__setattr__(self, "point", _vector3("push.point", self.point))

    @property
    def end(self) -> float:
        return self.start + self.duration

    @property
    def impulse(self) -> np.ndarray:
        """Linear impulse (3,) N s."""
        return self.force * self.duration


@dataclass(frozen=True)
class Wind:
    """Steady wind plus Ornstein-Uhlenbeck gusts (world frame)."""

    mean: np.ndarray  # (3,) m/s
    gust_std: float = 0.0  # m/s, per component
    gust_time_constant: float = 1.0  # s
    drag_area: float = 0.05  # m^2, C_d A of the robot

    def __post_init__(self):
        object.__setattr__(self, "mean", _vector3("wind.mean", self.mean))
        for name in ("gust_std", "drag_area"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"wind.{name} must be finite and non-negative (got {value!r})")
        if not (math.isfinite(self.gust_time_constant) and self.gust_time_constant > 0):
            raise ValueError(f"wind.gust_time_constant must be positive (got {self.gust_time_constant!r})")


@dataclass(frozen=True)
class PushInputs:
    """Pushes active at one instant, as plant inputs.

    F_point (3,) N, W, applied at the body point r_point (3,) m, B (the first
    active push); F_extra (3,) N at the CoM and tau_extra (3,) N m, W, the
    rest lumped (with the moment arm at the attitude given).
    """

    F_point: np.ndarray
    r_point: np.ndarray
    F_extra: np.ndarray
    tau_extra: np.ndarray

    @property
    def active(self) -> bool:
        return bool(self.F_point.any() or self.F_extra.any())


@dataclass(frozen=True)
class Disturbances:
    """All disturbances of a scenario."""

    pushes: tuple[Push, ...] = ()
    wind: Wind | None = None


class DisturbanceModel:
    """Evaluates a `Disturbances` set during one run (owns the gust state and its random stream)."""

    def __init__(self, disturbances: Disturbances, rng: np.random.Generator):
        self.disturbances = disturbances
        self.rng = rng
        self.pushes = tuple(sorted(disturbances.pushes, key=lambda p: p.start))
        self._gust = np.zeros(3)
        self._wind_velocity = np.zeros(3) if disturbances.wind is None else np.array(disturbances.wind.mean)
        wind = disturbances.wind
        if wind is not None and wind.gust_std > 0:
            self._gust = wind.gust_std * rng.standard_normal(3)  # stationary start
            self._wind_velocity = wind.mean + self._gust

    def breakpoints(self, t0: float, t1: float) -> list[float]:
        """Push start/end times strictly inside (t0, t1), sorted."""
        times = []
        for push in self.pushes:
            for s in (push.start, push.end):
                if t0 < s < t1:
                    times.append(s)
        return sorted(set(times))

    def advance_wind(self, dt: float) -> None:
        """Exact OU update of the gusts over one tick of dt seconds."""
        wind = self.disturbances.wind
        if wind is None or wind.gust_std == 0:
            return
        a = math.exp(-dt / wind.gust_time_constant)
        self._gust = a * self._gust + wind.gust_std * math.sqrt(1 - a * a) * self.rng.standard_normal(3)
        self._wind_velocity = wind.mean + self._gust

    @property
    def gust(self) -> np.ndarray:
        """Current gust (3,) m/s in W (the Ornstein-Uhlenbeck state; wind_velocity = mean + gust)."""
        return self._gust

    @property
    def wind_velocity(self) -> np.ndarray:
        """Current air velocity (3,) m/s in W."""
        return self._wind_velocity

    def push_inputs(self, t: float, R: np.ndarray) -> PushInputs:
        """Pushes active at time t as plant inputs (`PushInputs`).

        The first active push is a force at a body point (the plant turns its
        moment arm with the trunk); further simultaneous pushes, if any, are
        lumped into a CoM force and a moment with the arm at attitude R.
        A push is active on [start, end); the integrator evaluates this at the
        midpoint of each segment between breakpoints.
        """
        F_point, r_point = np.zeros(3), np.zeros(3)
        F_extra, tau_extra = np.zeros(3), np.zeros(3)
        first = True
        for push in self.pushes:
            if push.start <= t < push.end:
                if first:
                    F_point, r_point, first = push.force, push.point, False
                else:
                    F_extra = F_extra + push.force
                    tau_extra = tau_extra + np.cross(R @ push.point, push.force)
        return PushInputs(np.asarray(F_point, float), np.asarray(r_point, float), F_extra, tau_extra)

    def acted_pushes(self, t_end: float) -> list[dict]:
        """The pushes that acted before t_end (s, the simulated end), for the run metadata (`meta["pushes"]`).

        Each: {"t_start_s", "t_end_s" (the push's end, or t_end if the run
        stopped during it), "detail" (human-readable: point, force in W,
        duration, impulse)}, in order of start. The times are the ones the
        run used (a push triggered by a phase has its resolved start time).
        """
        out = []
        for push in self.pushes:
            if push.start >= t_end:
                continue
            force = ", ".join(f"{f:g}" for f in push.force)
            detail = (f"{push.label}: [{force}] N (W) for {push.duration * 1e3:g} ms, "
                      f"impulse {float(np.linalg.norm(push.impulse)):.3g} N s")  # fmt: skip
            out.append({"t_start_s": float(push.start), "t_end_s": float(min(push.end, t_end)), "detail": detail})
        return out

    def wind_force(self, v: np.ndarray) -> np.ndarray:
        """Quadratic drag force (3,) N in W at the CoM for CoM velocity v (m/s)."""
        wind = self.disturbances.wind
        if wind is None:
            return np.zeros(3)
        relative = self._wind_velocity - v
        return 0.5 * AIR_DENSITY * wind.drag_area * np.linalg.norm(relative) * relative
