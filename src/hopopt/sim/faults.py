"""Fault injection: a stuck rotor, a frozen or missing encoder, an IMU spike and a link latency spike, for a window.

A scenario lists its faults as `[[fault]]` tables (parsed and validated by
`hopopt.sim.scenario`); `simulate` builds one `FaultModel` per run from them.
Every fault acts on [start, end) in simulated time (s; end None: to the end
of the run) and nobody tells the controller: it sees only what the faulty
sensor or link delivers, or the consequences of the missing thrust. Kinds and
their bit in the per-tick log signal `fault_active` (int8, a bitmask; the run
metadata has the same table as `meta["fault_bits"]`):

* ``rotor_stuck`` (bit 0, value 1): rotor `rotor` (1-3, the order of
  `params.robot.rotors.positions`, as the push points `rotor_1`..`rotor_3`)
  gives no thrust: its thrust command at the plant input (the rotor lag's
  input) is 0 N while the fault is active, whatever the controller sends. It
  is exact in continuous time (the fault's start and end split the control
  interval, as a push's do). The thrust itself, a state of the plant, then
  decays through the first-order lag (`params.robot.rotors.time_constant`):
  the propeller spins down, and the net force and moment lose that rotor's
  share. The logged `thrust_applied` of that rotor is 0 on every tick whose
  actuation lands (t_k + delay) in the window; `thrust_cmd` stays the
  controller's.
* ``encoder_freeze`` (bit 1): the measured angle and rate of each listed hip
  joint (`joints`, 1-3; default all three) hold the value of the last tick
  before the window; the estimator's leg kinematics (contact flag, stance
  velocity and height) use the held values too.
* ``encoder_dropout`` (bit 2): the listed joints' readings are missing: the
  controller receives NaN in their q (rad) and qd (rad/s). The estimator
  cannot run its leg kinematics on such a tick: it holds its contact flag;
  in flight it predicts ballistically as always; in stance it coasts (the
  last stance velocity held, p_xy advanced with it, p_z held). Its memory
  stays finite, so the estimate recovers when the readings return.
* ``imu_spike`` (bit 3): the gyro reads omega + `omega_radps` (rad/s, body
  frame B) and the attitude estimate is R exp(b_R + n_R + e) with e =
  `attitude_error_deg` (a rotation vector in B, given in deg; with ideal
  sensing R exp(e)), on top of the preset's noise and biases.
* ``latency_spike`` (bit 4): the link delay of each tick in the window is
  `delay_s` (s) instead of the sampled one (the controller's compute latency
  still adds). At or above the control period the actuation arrives after
  the next tick and is dropped, the previous one holding (`late_tick`), as
  for any late tick.

Sensor and link faults act on the control ticks t_k with start <= t_k < end
(the sensors sample at the ticks); so does the `fault_active` bit of every
kind. Overlaps: two IMU spikes add; of two latency spikes the larger delay
holds; a dropout wins over a freeze of the same joint; a freeze that follows
a dropout holds the last reading before the dropout. Every random draw of the
run is made as without the fault (the noise streams stay aligned), so a
faulty run and its fault-free twin are the same computation up to the
fault's start.

This is issue 11, item 5 ("Fault injection"). The paper ("Propeller-Assisted
Robust 3D Hopping Robot with Hierarchical Force Allocation") tests pushes and
terrain, not component faults; these are stress tests of the same loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from hopopt.models import so3

__all__ = [
    "FAULT_KINDS",
    "FAULT_BITS",
    "RotorStuck",
    "EncoderFreeze",
    "EncoderDropout",
    "ImuSpike",
    "LatencySpike",
    "FaultModel",
    "N_ROTORS",
    "N_JOINTS",
]

FAULT_KINDS = ("rotor_stuck", "encoder_freeze", "encoder_dropout", "imu_spike", "latency_spike")
FAULT_BITS = {kind: 1 << i for i, kind in enumerate(FAULT_KINDS)}  # the bits of the `fault_active` signal
N_ROTORS = 3  # Pro-OMEGA2's three rotors
N_JOINTS = 3  # the 3-RSR leg's three hip joints


def _check_window(kind: str, start, end) -> None:
    if isinstance(start, bool) or not isinstance(start, (int, float)) or not (math.isfinite(start) and start >= 0):
        raise ValueError(f"{kind}.start must be a finite time >= 0 s (got {start!r})")
    if end is not None and (isinstance(end, bool) or not isinstance(end, (int, float)) or not (math.isfinite(end) and end > start)):
        raise ValueError(f"{kind}.end must be None or a finite time after start = {start!r} s (got {end!r})")


def _window_text(start: float, end: float | None) -> str:
    return f"from {start:g} s" + ("" if end is None else f" to {end:g} s")


def _index(kind: str, name: str, value, n: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= n:
        raise ValueError(f"{kind}.{name} must be an integer from 1 to {n} (got {value!r})")
    return int(value)


def _joints(kind: str, joints) -> tuple[int, ...]:
    joints = tuple(joints)
    if not joints or len(set(joints)) != len(joints):
        raise ValueError(f"{kind}.joints must be a non-empty list of distinct joints 1-{N_JOINTS} (got {list(joints)})")
    return tuple(sorted(_index(kind, "joints", j, N_JOINTS) for j in joints))


def _vector3(kind: str, name: str, value) -> tuple[float, float, float]:
    array = np.asarray(value, dtype=float)
    if array.shape != (3,) or not np.isfinite(array).all():
        raise ValueError(f"{kind}.{name} must be a finite 3-vector (got {value!r})")
    return tuple(float(x) for x in array)


@dataclass(frozen=True)
class RotorStuck:
    """Rotor `rotor` (1-3) at zero thrust command on [start, end) s (end None: to the end of the run)."""

    rotor: int
    start: float
    end: float | None = None
    kind: ClassVar[str] = "rotor_stuck"

    def __post_init__(self):
        _check_window(self.kind, self.start, self.end)
        object.__setattr__(self, "rotor", _index(self.kind, "rotor", self.rotor, N_ROTORS))

    def detail(self) -> str:
        return f"rotor {self.rotor} stuck at zero thrust {_window_text(self.start, self.end)}"


@dataclass(frozen=True)
class EncoderFreeze:
    """The readings of hip joints `joints` (1-3) hold their last value on [start, end) s."""

    start: float
    end: float | None = None
    joints: tuple[int, ...] = (1, 2, 3)
    kind: ClassVar[str] = "encoder_freeze"

    def __post_init__(self):
        _check_window(self.kind, self.start, self.end)
        object.__setattr__(self, "joints", _joints(self.kind, self.joints))

    def detail(self) -> str:
        return f"encoders of joints {', '.join(map(str, self.joints))} frozen {_window_text(self.start, self.end)}"


@dataclass(frozen=True)
class EncoderDropout:
    """The readings of hip joints `joints` (1-3) are missing (NaN reaches the controller) on [start, end) s."""

    start: float
    end: float | None = None
    joints: tuple[int, ...] = (1, 2, 3)
    kind: ClassVar[str] = "encoder_dropout"

    def __post_init__(self):
        _check_window(self.kind, self.start, self.end)
        object.__setattr__(self, "joints", _joints(self.kind, self.joints))

    def detail(self) -> str:
        return f"encoders of joints {', '.join(map(str, self.joints))} drop out (NaN) {_window_text(self.start, self.end)}"


@dataclass(frozen=True)
class ImuSpike:
    """Added gyro rate `omega` (3,) rad/s in B and attitude error `attitude` (3,) rad (rotation vector in B) on [start, end) s."""

    start: float
    end: float | None = None
    omega: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    kind: ClassVar[str] = "imu_spike"

    def __post_init__(self):
        _check_window(self.kind, self.start, self.end)
        object.__setattr__(self, "omega", _vector3(self.kind, "omega", self.omega))
        object.__setattr__(self, "attitude", _vector3(self.kind, "attitude", self.attitude))
        if not (any(self.omega) or any(self.attitude)):
            raise ValueError(f"{self.kind}: give a non-zero omega or attitude error")
        if float(np.linalg.norm(self.attitude)) >= math.pi:
            raise ValueError(f"{self.kind}.attitude must be a rotation vector shorter than pi rad (got {self.attitude!r})")

    def detail(self) -> str:
        parts = []
        if any(self.omega):
            parts.append("gyro +[" + ", ".join(f"{w:g}" for w in self.omega) + "] rad/s (B)")
        if any(self.attitude):
            parts.append("attitude error [" + ", ".join(f"{math.degrees(a):g}" for a in self.attitude) + "] deg (B)")
        return "IMU spike: " + ", ".join(parts) + f" {_window_text(self.start, self.end)}"


@dataclass(frozen=True)
class LatencySpike:
    """Link delay `delay` (s) instead of the sampled one on the ticks in [start, end) s."""

    start: float
    end: float | None = None
    delay: float = 0.0
    kind: ClassVar[str] = "latency_spike"

    def __post_init__(self):
        _check_window(self.kind, self.start, self.end)
        if isinstance(self.delay, bool) or not isinstance(self.delay, (int, float)) or not (math.isfinite(self.delay) and self.delay > 0):
            raise ValueError(f"{self.kind}.delay must be a positive finite delay in s (got {self.delay!r})")

    def detail(self) -> str:
        return f"link delay {self.delay * 1e3:g} ms {_window_text(self.start, self.end)}"


FAULT_TYPES = {cls.kind: cls for cls in (RotorStuck, EncoderFreeze, EncoderDropout, ImuSpike, LatencySpike)}


def _active(fault, t: float) -> bool:
    return fault.start <= t and (fault.end is None or t < fault.end)


class FaultModel:
    """The faults of one run, queried by the loop, the estimator and the log (stateless: every query is by time).

    Attributes the loop tests before calling (so a run without a fault of a
    kind pays nothing for it): `rotors` (any stuck rotor), `sensors` (any
    encoder or IMU fault), `links` (any latency spike).
    """

    def __init__(self, faults=()):
        faults = tuple(faults)
        for fault in faults:
            if type(fault) not in FAULT_TYPES.values():
                raise TypeError(f"faults must be hopopt.sim.faults fault objects (got {type(fault).__name__})")
        self.faults = tuple(sorted(faults, key=lambda f: f.start))
        self._rotor = tuple(f for f in self.faults if isinstance(f, RotorStuck))
        self._encoder = tuple(f for f in self.faults if isinstance(f, (EncoderFreeze, EncoderDropout)))
        self._imu = tuple(f for f in self.faults if isinstance(f, ImuSpike))
        self._latency = tuple(f for f in self.faults if isinstance(f, LatencySpike))
        self.rotors = bool(self._rotor)
        self.sensors = bool(self._encoder or self._imu)
        self.links = bool(self._latency)

    def __bool__(self) -> bool:
        return bool(self.faults)

    # -------------------------------------------------------------- sensors

    def encoders_at(self, t: float) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(frozen, dropped) hip joints at tick time t (s), 0-based indices; a dropped joint is not listed as frozen."""
        frozen, dropped = set(), set()
        for fault in self._encoder:
            if _active(fault, t):
                (dropped if isinstance(fault, EncoderDropout) else frozen).update(j - 1 for j in fault.joints)
        return tuple(sorted(frozen - dropped)), tuple(sorted(dropped))

    def imu_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(added gyro rate (3,) rad/s in B, attitude error rotation vector (3,) rad in B) at t, or None."""
        active = [f for f in self._imu if _active(f, t)]
        if not active:
            return None
        return np.sum([f.omega for f in active], axis=0), np.sum([f.attitude for f in active], axis=0)

    @staticmethod
    def attitude_rotation(attitude: np.ndarray) -> np.ndarray:
        """exp(attitude) (3, 3): the IMU spike's rotation, applied on the right (body frame)."""
        return so3.exp_np(np.asarray(attitude, dtype=float))

    # -------------------------------------------------------------- link

    def link_delay(self, t: float, sampled: float) -> float:
        """The link delay (s) of the tick at t: the sampled one, or the largest active spike's."""
        if not self._latency:
            return sampled
        spikes = [f.delay for f in self._latency if _active(f, t)]
        return max(spikes) if spikes else sampled

    # -------------------------------------------------------------- plant input

    def breakpoints(self, t0: float, t1: float) -> list[float]:
        """Stuck-rotor start and end times strictly inside (t0, t1), sorted (the loop splits the interval there)."""
        times = set()
        for fault in self._rotor:
            for s in (fault.start, fault.end):
                if s is not None and t0 < s < t1:
                    times.add(s)
        return sorted(times)

    def plant_input(self, t: float, u: np.ndarray) -> np.ndarray:
        """The plant input u (`Plant.pack_input` layout: thrust commands in u[3:6], N) with stuck rotors at 0 at time t.

        Returns u itself when no rotor is stuck at t, else a changed copy.
        """
        stuck = [f.rotor for f in self._rotor if _active(f, t)]
        if not stuck:
            return u
        u = u.copy()
        for rotor in stuck:
            u[2 + rotor] = 0.0
        return u

    # -------------------------------------------------------------- log

    def bits(self, times: np.ndarray) -> np.ndarray:
        """The `fault_active` bitmask (int8, bits `FAULT_BITS`) at each tick time (s)."""
        times = np.asarray(times, dtype=float)
        out = np.zeros(times.shape, dtype=np.int8)
        for fault in self.faults:
            end = math.inf if fault.end is None else fault.end
            out[(times >= fault.start) & (times < end)] |= np.int8(FAULT_BITS[fault.kind])
        return out

    def log_signals(self, signals: dict) -> None:
        """Add `fault_active` to a run's signals and zero a stuck rotor's `thrust_applied` where its actuation landed.

        signals: the loop's named signals (`t`, `delay_s`, `late_tick`,
        `thrust_applied` (N, 3) N); changed in place. A tick's actuation lands
        at t_k + delay (a late tick's at t_k: the held one).
        """
        t = signals["t"]
        signals["fault_active"] = self.bits(t)
        if self._rotor and "thrust_applied" in signals:
            landing = t + np.where(signals["late_tick"], 0.0, signals["delay_s"])
            applied = signals["thrust_applied"]
            for fault in self._rotor:
                end = math.inf if fault.end is None else fault.end
                applied[(landing >= fault.start) & (landing < end), fault.rotor - 1] = 0.0

    def records(self, t_end: float) -> list[dict]:
        """The faults that acted before t_end (s, the simulated end) for the run metadata (`meta["faults"]`).

        Each: {"kind", "t_start_s", "t_end_s" (None: still active at the end
        of the run), "detail" (human-readable, with the window as written)}.
        """
        out = []
        for fault in self.faults:
            if fault.start >= t_end:
                continue
            end = None if fault.end is None or fault.end >= t_end else float(fault.end)
            out.append({"kind": fault.kind, "t_start_s": float(fault.start), "t_end_s": end, "detail": fault.detail()})
        return out
