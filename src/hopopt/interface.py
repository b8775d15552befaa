"""The controller interface shared by controllers and the simulator (README, "Layout" and "Conventions").

Controllers (`hopopt.hfa`, `hopopt.mpc`) and the simulator (`hopopt.sim`) both
import this module and never each other. Frames and units: world W z-up, body
B at the CoM, `R` maps B to W, `omega` in B, SI units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["StateEstimate", "Command", "Actuation", "Controller"]


def _vector(name: str, value, n: int) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) (got {array.shape})")
    return array


@dataclass(frozen=True)
class StateEstimate:
    """What the robot knows: the estimator's body pose and twist and the encoders.

    p (3,) m and v (3,) m/s: CoM position and velocity in W; R (3, 3): body to
    world; omega (3,) rad/s in B; q (3,) rad and qd (3,) rad/s: hip angles and
    rates. Never the plant's hidden state (that is what the simulator logs).
    Values are not checked for finiteness here: a controller must handle a
    non-finite estimate itself (it is a sensor fault, not a programming error).
    """

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    q: np.ndarray
    qd: np.ndarray

    def __post_init__(self):
        for name, n in (("p", 3), ("v", 3), ("omega", 3), ("q", 3), ("qd", 3)):
            object.__setattr__(self, name, _vector(name, getattr(self, name), n))
        R = np.asarray(self.R, dtype=float)
        if R.shape != (3, 3):
            raise ValueError(f"R must have shape (3, 3) (got {R.shape})")
        object.__setattr__(self, "R", R)

    def is_finite(self) -> bool:
        return all(np.isfinite(getattr(self, n)).all() for n in ("p", "v", "R", "omega", "q", "qd"))


@dataclass(frozen=True)
class Command:
    """The gamepad: desired horizontal CoM velocity in W (m/s) and an optional apex height (m)."""

    v_xy_des: np.ndarray = field(default_factory=lambda: np.zeros(2))
    h_des: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "v_xy_des", _vector("v_xy_des", self.v_xy_des, 2))
        if self.h_des is not None and not (np.isfinite(self.h_des) and self.h_des > 0):
            raise ValueError(f"h_des must be a positive finite height in m (got {self.h_des!r})")


@dataclass
class Actuation:
    """What a controller sends: hip torques tau_m (3,) N m, rotor thrusts (3,) N, diagnostics."""

    tau_m: np.ndarray
    thrusts: np.ndarray
    diagnostics: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """Every controller: a rate, a reset and one step verb."""

    rate_hz: float

    def reset(self, estimate: StateEstimate) -> None: ...

    def step(self, t: float, estimate: StateEstimate, command: Command) -> Actuation: ...
