"""Stance/flight phase machine of the HFA controller (paper Sec. III-A, leg-length hysteresis).

The controller's own contact estimate, driven only by the leg length
`l = ||p_foot||` (CoM to foot, body frame, from the encoders through the 3-RSR
forward kinematics):

* in flight, **touchdown** is detected when `l <= l0 - Delta_td`;
* in stance, **liftoff** is detected when `l >= l0`;
* otherwise the phase is kept. Between `l0 - Delta_td` and `l0` both phases are
  consistent, which is the hysteresis band of width `Delta_td` (Table I,
  0.020 m) that keeps the machine from chattering while the compressed leg
  passes back and forth through one threshold.

Both comparisons are inclusive, exactly as the paper writes them (`<=` and
`>=`). The transition is one named CasADi SX Function, `hfa_phase_transition`
(so the onboard code runs the same comparisons); `PhaseMachine` keeps the only
state (current phase, time it was entered) and calls that Function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca

from hopopt.hfa.planner import BufferedFunction
from hopopt.params import Params

__all__ = ["Phase", "PhaseUpdate", "PhaseMachine", "phase_transition_sx", "build_functions"]


class Phase(IntEnum):
    """Controller phase; the integer value is what the diagnostics log (0 flight, 1 stance)."""

    FLIGHT = 0
    STANCE = 1


def phase_transition_sx(phase, leg_length, l0: float, delta_td: float):
    """Next phase (SX, 0 or 1), touchdown and liftoff flags (SX, 0 or 1).

    phase: previous phase, 0 (flight) or 1 (stance); anything >= 0.5 counts as
    stance so that a float round trip through generated code cannot flip it.
    leg_length: l = ||p_foot|| in m.
    """
    in_stance = phase >= 0.5
    touchdown = ca.logic_and(ca.logic_not(in_stance), leg_length <= l0 - delta_td)
    liftoff = ca.logic_and(in_stance, leg_length >= l0)
    next_phase = ca.if_else(in_stance, ca.if_else(liftoff, 0, 1), ca.if_else(touchdown, 1, 0))
    return next_phase, touchdown, liftoff


def build_functions(params: Params) -> dict[str, ca.Function]:
    """The phase machine's CasADi Function, `hfa_phase_transition(phase, l) -> phase_next, touchdown, liftoff`.

    l0 and Delta_td are baked in from `params` (robot.l0, hfa.delta_td).
    """
    phase = ca.SX.sym("phase")
    leg_length = ca.SX.sym("l")
    next_phase, touchdown, liftoff = phase_transition_sx(phase, leg_length, params.robot.l0, params.hfa.delta_td)
    return {
        "hfa_phase_transition": ca.Function(
            "hfa_phase_transition",
            [phase, leg_length],
            [next_phase, touchdown, liftoff],
            ["phase", "l"],
            ["phase_next", "touchdown", "liftoff"],
        )
    }


@dataclass(frozen=True)
class PhaseUpdate:
    """Result of one `PhaseMachine.update`: phase after the tick, time in it (s), events this tick."""

    phase: Phase
    time_in_phase: float  # s, t minus the time the current phase was entered
    touchdown: bool
    liftoff: bool


class PhaseMachine:
    """Touchdown/liftoff detection with the paper's leg-length hysteresis.

    `update(t, l)` advances the machine with the measured leg length `l` (m) at
    time `t` (s) and returns a `PhaseUpdate`. `phase` and `time_in_phase(t)`
    expose the state. The time in phase is measured from the first tick of the
    phase (that tick reports 0), or from the first update after `reset`.
    """

    def __init__(self, params: Params, initial_phase: Phase = Phase.FLIGHT):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        self.l0: float = params.robot.l0
        self.delta_td: float = params.hfa.delta_td
        self.functions: dict[str, ca.Function] = build_functions(params)
        self._transition = self.functions["hfa_phase_transition"]
        self._buffered = BufferedFunction(self._transition)
        self.reset(phase=initial_phase)

    def initial_phase_for(self, leg_length: float) -> Phase:
        """Phase to start in for a leg length: stance when already compressed past the touchdown threshold."""
        return Phase.STANCE if leg_length <= self.l0 - self.delta_td else Phase.FLIGHT

    def reset(self, phase: Phase | int | None = None, leg_length: float | None = None) -> None:
        """Restart in `phase`, or in the phase `leg_length` implies, or in flight; the clock restarts at the next update."""
        if phase is not None:
            phase = Phase(int(phase))
        elif leg_length is not None:
            if not math.isfinite(leg_length):
                raise ValueError(f"leg_length must be finite (got {leg_length!r})")
            phase = self.initial_phase_for(float(leg_length))
        else:
            phase = Phase.FLIGHT
        self._phase = phase
        self._t_entered: float | None = None
        self._t_last: float | None = None

    @property
    def phase(self) -> Phase:
        """Current phase."""
        return self._phase

    @property
    def t_entered(self) -> float | None:
        """Time (s) the current phase was entered, None before the first update after a reset."""
        return self._t_entered

    def time_in_phase(self, t: float) -> float:
        """Time (s) spent in the current phase at time `t`; 0 before the first update."""
        return 0.0 if self._t_entered is None else max(0.0, float(t) - self._t_entered)

    def update(self, t: float, leg_length: float) -> PhaseUpdate:
        """Advance with the leg length `l` (m) measured at time `t` (s).

        Raises ValueError for a non-finite `t` or `l`, or a time earlier than
        the previous update.
        """
        t = float(t)
        leg_length = float(leg_length)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite (got {t!r})")
        if not math.isfinite(leg_length):
            raise ValueError(f"leg_length must be finite (got {leg_length!r})")
        if self._t_last is not None and t < self._t_last:
            raise ValueError(f"t must not decrease (got {t} after {self._t_last})")
        next_phase, touchdown, liftoff = self._buffered(float(self._phase), leg_length)
        new_phase = Phase.STANCE if next_phase >= 0.5 else Phase.FLIGHT
        if self._t_entered is None or new_phase != self._phase:
            self._t_entered = t
        self._phase = new_phase
        self._t_last = t
        return PhaseUpdate(
            phase=new_phase,
            time_in_phase=t - self._t_entered,
            touchdown=bool(touchdown >= 0.5),
            liftoff=bool(liftoff >= 0.5),
        )
