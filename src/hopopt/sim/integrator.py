"""Event-driven hybrid integration and the sampled-data loop (`simulate`).

`HybridIntegrator.advance(state, u, t0, t1)` integrates a plant's current
mode with the inputs held, in sub-steps of at most `plant.max_step(state)`,
and after every sub-step checks the mode's witness functions (`Event`s, all
"falling": they fire when the guard goes from positive to negative). A
crossing is located by the Illinois method on the guard of the step map,
s -> guard(step(state, u, s)), to a bracket below `time_tol` (1e-10 s, so
every event is within 1e-9 s), the state is advanced to the end of the
bracket (just past the crossing), the event's reset map is applied and
integration continues in the new mode. After every reset and at the start
of every input segment the new mode's guards are evaluated at once; a guard
already violated fires immediately (an event cascade at one instant, e.g.
touchdown into a stick mode whose normal force is already negative). Arming:
a guard that starts on its boundary (|g| below `arm_tol`, like the foot
height right after liftoff) fires at zero only after it has left the
boundary once; until then only a clear violation (g < -tol) fires it.

Zeno guard: more than `max_cascade` events at one instant, or more than
`zeno_max_events` inside `zeno_window` seconds, is reported as an event
named "zeno" and resolved: the cascade is run to the least constrained mode
it visited (`plant.mode_rank`: flight < slip < stick) and the events that
would leave that mode are suppressed until the end of the current input
segment (at most one control period); a burst suppresses its most frequent
event the same way. Integration therefore always advances.

The sampled-data loop that drives it is `hopopt.sim.loop.simulate`.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from hopopt.sim.contact import ContactMode
from hopopt.sim.log import EventRecord
from hopopt.sim.plant import Event, HybridState

__all__ = ["IntegratorSettings", "HybridIntegrator"]


@dataclass(frozen=True)
class IntegratorSettings:
    """time_tol (s): event bracket width; max_cascade: events at one instant before the Zeno guard acts;
    zeno_window (s) / zeno_max_events: burst detection; max_root_iterations per event."""

    time_tol: float = 1e-10
    max_cascade: int = 8
    zeno_window: float = 1e-3
    zeno_max_events: int = 40
    max_root_iterations: int = 100


class HybridIntegrator:
    """Event location, resets and the Zeno guard for one plant (owns its bookkeeping)."""

    def __init__(self, plant, settings: IntegratorSettings | None = None):
        self.plant = plant
        self.settings = settings or IntegratorSettings()
        self._events: tuple[Event, ...] = ()
        self._armed: list[bool] = []
        self._key = None
        self._g: list[float] = []  # guards of the current state (floats: cheaper to compare than numpy scalars)
        self._suppressed: set[str] = set()
        self._cascade = 0
        self._cascade_t = -math.inf
        self._cascade_modes: list[ContactMode] = []
        self._zeno_target: int | None = None
        self._recent: deque = deque()
        self.last_aux = np.zeros(0)
        self._aux = np.zeros(0)
        self._valid = False  # _g and _aux hold the guards / aux of the current state
        self.n_steps = 0
        self.n_root_evaluations = 0
        self.n_zeno = 0

    # --- bookkeeping -------------------------------------------------------- #

    def _refresh(self, state: HybridState) -> None:
        key = (state.mode, state.patch)
        if key != self._key:
            self._events = tuple(self.plant.events(state.mode, state))
            self._armed = [False] * len(self._events)
            self._key = key

    def _fire(self, state: HybridState, u: np.ndarray, t: float, event: Event, records: list) -> None:
        mode_from = state.mode
        self._valid = False
        info = event.reset(state, u)
        records.append(EventRecord(float(t), event.name, int(mode_from), int(state.mode), info))
        self._key = None
        self._refresh(state)
        s = self.settings
        if abs(t - self._cascade_t) <= 1e-12:
            self._cascade += 1
        else:
            self._cascade, self._cascade_t, self._cascade_modes = 1, t, [mode_from]
        self._cascade_modes.append(state.mode)
        if self._cascade > s.max_cascade and self._zeno_target is None:
            self._zeno_target = min(self.plant.mode_rank(m) for m in self._cascade_modes)
        self._recent.append((t, event.name))
        while self._recent and self._recent[0][0] < t - s.zeno_window:
            self._recent.popleft()
        if len(self._recent) > s.zeno_max_events:
            name, count = Counter(n for _, n in self._recent).most_common(1)[0]
            self._suppressed.add(name)
            self.n_zeno += 1
            records.append(EventRecord(float(t), "zeno", int(state.mode), int(state.mode),
                                       {"kind": "burst", "event": name, "count": count, "window_s": s.zeno_window}))
            self._recent.clear()

    def _settle(self, state: HybridState, u: np.ndarray, t: float, records: list) -> None:
        """Fire every event whose guard is violated at this instant (the cascade), then store the guards."""
        while True:
            self._refresh(state)
            if self._valid and state.mode is ContactMode.FLIGHT:
                # Flight guards (foot height, patch margins) do not depend on the inputs:
                # the last accepted step's end values are this state's.
                g, aux = self._g, self._aux
            else:
                out = self.plant.step(state, u, 0.0)
                g, aux = out.guards.tolist(), out.aux.copy()
            runaway = self._cascade > 4 * self.settings.max_cascade
            at_target = self._zeno_target is not None and self.plant.mode_rank(state.mode) <= self._zeno_target
            if at_target or runaway:
                # Zeno guard: stay in this (least constrained) mode for the rest of the segment.
                violated = [ev.name for ev in self._events if g[ev.index] < 0]
                self._suppressed.update(violated)
                self.n_zeno += 1
                records.append(EventRecord(float(t), "zeno", int(state.mode), int(state.mode),
                                           {"kind": "cascade", "events": self._cascade, "suppressed": violated}))
                self._zeno_target = None
                self._cascade = 0
            immediate = None
            for i, ev in enumerate(self._events):
                if ev.name in self._suppressed:
                    continue
                gi = g[ev.index]
                if gi < -ev.tol or (self._armed[i] and gi < 0):
                    immediate = ev
                    break
                if gi > ev.arm_tol:
                    self._armed[i] = True
            if immediate is None:
                self._g, self._aux, self._valid = g, aux, True
                self.last_aux = aux
                return
            self._fire(state, u, t, immediate, records)

    def _locate(self, state: HybridState, u: np.ndarray, index: int, threshold: float, h: float) -> float:
        """Smallest s in (0, h] with guard(step(state, u, s)) < threshold (Illinois, bracket < time_tol)."""
        plant, tol = self.plant, self.settings.time_tol
        a, fa = 0.0, float(self._g[index]) - threshold
        if fa < 0:
            return 0.0
        b = h
        fb = float(plant.step(state, u, b).guards[index]) - threshold
        side = 0
        previous = None
        for _ in range(self.settings.max_root_iterations):
            if b - a <= tol:
                break
            s = (a * fb - b * fa) / (fb - fa) if fb != fa else 0.5 * (a + b)
            if not (a < s < b):
                s = 0.5 * (a + b)
            if previous is not None and abs(s - previous) < 0.5 * tol:
                # The secant estimate has converged: probe just beyond it to close the bracket.
                s = min(s + 0.5 * tol, 0.5 * (s + b)) if side == 1 else max(s - 0.5 * tol, 0.5 * (a + s))
            previous = s
            fs = float(plant.step(state, u, s).guards[index]) - threshold
            self.n_root_evaluations += 1
            if fs < 0:
                b, fb = s, fs
                if side == -1:
                    fa *= 0.5
                side = -1
            else:
                a, fa = s, fs
                if side == 1:
                    fb *= 0.5
                side = 1
        return b

    # --- integration ----------------------------------------------------------- #

    def start(self, state: HybridState, u: np.ndarray, t: float, records: list) -> None:
        """Settle the state at t under inputs u (immediate events) without advancing time."""
        self._settle(state, u, t, records)

    def advance(self, state: HybridState, u: np.ndarray, t0: float, t1: float, records: list) -> None:
        """Integrate from t0 to t1 with u held, locating and applying events; appends `EventRecord`s."""
        plant = self.plant
        self._settle(state, u, t0, records)
        self.start_aux = self.last_aux
        t = t0
        while t1 - t > 1e-13:
            h = plant.max_step(state)
            if t + h >= t1 - 1e-12:
                h = t1 - t
            out = plant.step(state, u, h)
            self.n_steps += 1
            g = out.guards.tolist()
            events, armed, suppressed = self._events, self._armed, self._suppressed
            crossed = None
            for i, ev in enumerate(events):
                if ev.name in suppressed:
                    continue
                threshold = 0.0 if armed[i] else -ev.tol
                if g[ev.index] < threshold:
                    if crossed is None:
                        crossed = []
                    crossed.append((ev, threshold))
            if crossed is None:
                for i, ev in enumerate(events):
                    if not armed[i] and g[ev.index] > ev.arm_tol:
                        armed[i] = True
                self._g, self._aux = g, out.aux.copy()
                # accept() returns True when it moved the state off the step's end point (a projection).
                self._valid = not plant.accept(state, out)
                t += h
                continue
            best = None
            for ev, threshold in crossed:
                s = self._locate(state, u, ev.index, threshold, h)
                if best is None or s < best[0]:
                    best = (s, ev)
            s, ev = best
            if s > 0:
                plant.accept(state, plant.step(state, u, s))
            self._valid = False
            t += s
            self._fire(state, u, t, ev, records)
            self._settle(state, u, t, records)
        self._suppressed.clear()


# --------------------------------------------------------------------------- #
# Sampled-data loop
# --------------------------------------------------------------------------- #


