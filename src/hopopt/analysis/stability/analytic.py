"""The apex return map's Jacobian, analytically: HFA controller Jacobians, QP sensitivities, plant sensitivities.

One hop is a product of per-tick maps of the sampled-data loop. At tick k
the controller sees the plant state x_k (ideal sensing) and holds
u_k = U(x_k) over [t_k, t_k+1]; the plant's flow over the tick is
X_k+1 = F(X_k, u_k) on the extended state X = (x, anchor)
(`saltation.N_EXT`). So

    M_k = dF/dX + dF/du dU/dX,      J_hop = dRed/dx  Q_apex  M_K-1 ... M_0  dFull/dx_red,

with Q_apex the last (partial) tick up to the apex and the reduced maps of
`orbit.py` (`to_full` at yaw 0, `to_reduced` with its yaw removal) at the
ends, differentiated by CasADi.

**Controller, dU/dx** (`HFATickModel`, in `tick_jacobian.py`). The HFA step is the chain of its
named CasADi Functions (`controller.functions`, duck-typed: any controller
exposing them, the `HFAController`; the MPC baselines and the onboard twin
do not and are refused). The phase is the one the controller took at that
tick: the phase machine switches at ticks, so on a smooth branch of the map
its derivative is zero. The QPs (`eq:stance_force_qp`, 2 variables;
`eq:prop_residual_lsq`, 3 variables) enter through the sensitivity of their
solution on the active set (`solve_active_set`, `ActiveSetQP.derivative`):
the polished solution is the solution of the equality-constrained QP on the
active set, so differentiating its KKT system [H C_W^T; C_W 0] with respect
to the data (H, g, C, l, u) and chaining with the data Functions' CasADi
Jacobians gives dy/dx. The controller reports its QP solutions only through
its outputs, so the active set is identified from them (y = f_xy / f_cz_cmd,
dt = thrusts - T_base / 3, rows within `ACTIVE_TOLERANCE` of a bound),
solved exactly and checked (primal and dual feasibility, agreement with the
reported point); the chained model is then checked to reproduce the
recorded actuation of every tick. Actuator limits: a clipped entry has
derivative 0, an unclipped one 1 (and the collective scaling above T_max
its own Jacobian).

**Plant, dF/dX and dF/du** (`saltation.interval_jacobian`): the step
map's Jacobian sub-step by sub-step, replaying exactly the sub-steps the
integrator took, with the saltation matrix of the discrete flow at each
event inside the tick (a touchdown located in the flow; a liftoff fired at
the tick's start by the HFA's switch to flight, at a fixed time); the last
tick stops at the apex, dx_apex = (I - f dv_z / (dv_z f)) Phi.

**Trust** (`AnalyticJacobian.issues`). The map is piecewise smooth; the
Jacobian of the branch at x is what the FD stencil sees only if no branch
boundary lies inside it. For every discrete decision the margin to its switch
is compared with its first-order change over the FD stencil (twice the
default steps, as `jacobian_fd`'s check): the phase machine's leg-length
comparisons at every tick, every QP row (slack of an inactive row,
multiplier of an active one), the actuator and joint-PD clips, the attitude
moment saturation, the vertical-force scaling, the foot-target clip, the
stick-mode guards and the guard of an event fired at a tick's start; and a
local check of the vertical-force limit f_cz_max (a max over the motors,
which ties when the hip angles are equal) where the force is scaled to it.
Not checked: kinks inside the CasADi Functions other than those (the
"both" method's FD comparison is the check of last resort). Events other
than touchdown (stick impact) and liftoff, and modes other than flight and
rigid stick, raise `UnsupportedHybridEvent`.

Cost, in-place orbit, 1 worker (264 ticks, 597 sub-steps): 0.18 s (the
recorded hop 0.04 s, controller 0.06 s, plant 0.07 s) against 1.33 s for
`jacobian_fd` without its check (34 hops) and 2.74 s with it (68 hops). The
compiled Functions are built once per parameter set (~20 s of C compilation
the first time, then cached on disk by `hopopt.compiled`).
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from hopopt.analysis.stability.orbit import COORDINATES, FD_STEP_BY_UNIT, UNITS, ReturnMap
from hopopt.analysis.stability.saltation import N_EXT, NX, UnsupportedHybridEvent, interval_jacobian, plant_derivatives
from hopopt.analysis.stability.tick_jacobian import (
    ACTIVE_TOLERANCE,
    ActiveSetQP,
    HFATickModel,
    TickJacobian,
    _rowmajor,
    check_analytic_support,
    solve_active_set,
)
from hopopt.sim.plant import InitialCondition

__all__ = [
    "ActiveSetQP", "solve_active_set", "TickJacobian", "HFATickModel", "check_analytic_support",
    "AnalyticJacobian", "analytic_jacobian", "section_jacobians", "ACTIVE_TOLERANCE",
    "UnsupportedHybridEvent",
]  # fmt: skip

N_RED = len(COORDINATES)


# --------------------------------------------------------------------------- #
# Section maps
# --------------------------------------------------------------------------- #

_SECTION: dict = {}


def section_jacobians(x_reduced, x_full_end) -> tuple[np.ndarray, np.ndarray]:
    """(d to_full / d x_red (27, 17) at x_red, yaw 0; d to_reduced / d x (17, 27) at x_full_end), by CasADi."""
    if not _SECTION:
        r = ca.SX.sym("r", N_RED)
        roll, pitch = r[3], r[4]
        cr, sr, cp, sp = ca.cos(roll), ca.sin(roll), ca.cos(pitch), ca.sin(pitch)
        R_tilt = ca.vertcat(ca.horzcat(cp, sp * sr, sp * cr), ca.horzcat(0, cr, -sr), ca.horzcat(-sp, cp * sr, cp * cr))
        full = ca.vertcat(0, 0, r[0], r[1], r[2], 0, _rowmajor(R_tilt), r[5:17])
        x = ca.SX.sym("x", NX)
        R = ca.reshape(x[6:15], 3, 3).T
        yaw = ca.atan2(R[1, 0], R[0, 0])
        c, s = ca.cos(yaw), ca.sin(yaw)
        reduced = ca.vertcat(x[2], c * x[3] + s * x[4], -s * x[3] + c * x[4], ca.atan2(R[2, 1], R[2, 2]), ca.asin(-R[2, 0]), x[15:27])
        _SECTION["full"] = ca.Function("section_to_full", [r], [full, ca.jacobian(full, r)])
        _SECTION["reduced"] = ca.Function("section_to_reduced", [x], [reduced, ca.jacobian(reduced, x)])
    return np.array(_SECTION["full"](x_reduced)[1]), np.array(_SECTION["reduced"](x_full_end)[1])


# --------------------------------------------------------------------------- #
# The hop, replayed with its derivatives
# --------------------------------------------------------------------------- #

TRUST_RATIO = 1.0  # a margin must exceed its first-order change over the +-2h FD stencil


@dataclass(frozen=True)
class AnalyticJacobian:
    """The analytic Jacobian of the apex return map at x (`analytic_jacobian`).

    matrix (17, 17): dP_i / dx_j in `coordinates` / `units`; trusted: no
    issue; issues: why the Jacobian may not be what a finite difference of the
    map sees (a discrete decision whose switch lies inside the FD stencil, an
    unidentified active set, a fallback, a kink), each naming the tick;
    notes: what was not checked (a limit already active), with the number of
    ticks; margins: {kind: (smallest ratio of a margin to its first-order
    change across the FD stencil, where)} (`TRUST_RATIO` and below is an
    issue); events: the plant events of the hop (name, tick,
    "located" or "at start" (of the tick)); signature: ticks per controller phase;
    model_error: max |controller model - recorded actuation| over the ticks
    (N m, N); replay_error: max |replayed - recorded plant state|;
    tick_jacobians (n_ticks, 30, 30): M_k on the extended state (only with
    keep_ticks=True); timings_s: {"hop", "controller", "plant"}; wall_time_s.
    `switches` is () and `n_evaluations` 1, so `find_orbit` can use it like an `FDJacobian`.
    """

    matrix: np.ndarray
    coordinates: tuple[str, ...]
    units: tuple[str, ...]
    trusted: bool
    issues: tuple[str, ...]
    notes: tuple[str, ...]
    margins: dict
    events: tuple
    signature: object
    n_ticks: int
    n_substeps: int
    model_error: float
    replay_error: float
    wall_time_s: float
    timings_s: dict
    tick_jacobians: np.ndarray | None = field(default=None, repr=False)
    switches: tuple[str, ...] = ()
    n_evaluations: int = 1

    def to_json(self) -> dict:
        return {
            "trusted": self.trusted, "issues": list(self.issues), "notes": list(self.notes),
            "margins": {kind: {"ratio": ratio, "where": where} for kind, (ratio, where) in self.margins.items()},
            "events": [list(e) for e in self.events], "n_ticks": self.n_ticks, "n_substeps": self.n_substeps,
            "model_error": self.model_error, "replay_error": self.replay_error, "wall_time_s": self.wall_time_s,
            "timings_s": dict(self.timings_s),
        }  # fmt: skip


class _Replay:
    """One hop replayed tick by tick with the tangent of the extended state (see the module docstring)."""

    def __init__(self, return_map: ReturnMap, record, steps: np.ndarray):
        self.map, self.record = return_map, record
        sim = return_map.simulator
        self.plant, self.period = sim.plant, sim.period
        self.derivatives = plant_derivatives(self.plant)
        self.model = _tick_model(return_map.controller)
        self.h_des = return_map.params.hfa.h_des
        self.steps2 = 2.0 * steps  # the check stencil of jacobian_fd
        self.by_tick: dict[int, list] = {}
        for tick, rec in zip(record.event_ticks, record.event_records):
            self.by_tick.setdefault(tick, []).append(rec)
        self.issues: list[str] = []
        self.notes: dict[str, int] = {}  # note -> ticks it was made at
        self.margins: dict[str, tuple[float, str]] = {}
        self.events: list = []
        self.n_substeps = 0
        self.replay_error = self.model_error = 0.0
        self.t_controller = self.t_plant = 0.0
        self._kinds: dict[tuple, tuple] = {}

    def _check(self, k: int, names: tuple, values: np.ndarray, G: np.ndarray) -> None:
        """Margins (r,) with gradients G (r, 17) in the hop's start coordinates against the FD stencil; keep the smallest per kind."""
        change = np.max(np.abs(G) * self.steps2, axis=1)
        with np.errstate(divide="ignore"):
            ratio = np.where(change > 0, np.abs(values) / change, math.inf)
        kinds = self._kinds.get(names)
        if kinds is None:  # the same few name lists recur (flight ticks, stance ticks): group their rows by kind once
            labels = [n.split(":")[0] if ":" in n else re.sub(r"(_row)?_\d+$", "", n) for n in names]
            order = sorted(set(labels))
            kinds = self._kinds[names] = (order, np.array([order.index(n) for n in labels], dtype=int))
        order, ids = kinds
        best = np.full(len(order), math.inf)
        np.minimum.at(best, ids, ratio)
        for a in np.flatnonzero(best < np.array([self.margins.get(kind, (math.inf,))[0] for kind in order])):
            rows = np.flatnonzero(ids == a)
            i = rows[int(np.argmin(ratio[rows]))]
            self.margins[order[a]] = (float(ratio[i]), f"tick {k} {names[i]}")
        for i in np.flatnonzero(ratio <= TRUST_RATIO):
            j = int(np.argmax(np.abs(G[i]) * self.steps2))
            self.issues.append(f"tick {k} {names[i]}: margin {values[i]:.3g} moves by {change[i]:.3g} across the FD stencil "
                               f"(along {COORDINATES[j]})")  # fmt: skip

    def run(self, P0: np.ndarray, keep_ticks: bool):
        """The tangent P (30, 17) at the section's crossing, from P0 at the hop's start; every M_k with keep_ticks."""
        rec, plant = self.record, self.plant
        x0 = rec.tick_states[0]
        state = plant.reset(InitialCondition(p=x0[0:3], v=x0[3:6], R=x0[6:15].reshape(3, 3), omega=x0[15:18],
                                             q=x0[18:21], qd=x0[21:24], thrust=x0[24:27]))  # fmt: skip
        P, ticks = P0, ([] if keep_ticks else None)
        dU = np.zeros((6, N_EXT))
        for k in range(rec.n_ticks):
            self.replay_error = max(self.replay_error, float(np.max(np.abs(state.x - rec.tick_states[k]))))
            start = time.perf_counter()
            d = rec.tick_diagnostics[k]
            tick = self.model.jacobian(state.x, int(d["phase"]), rec.tick_actuations[k], d, self.map.v_des, self.h_des)
            self.t_controller += time.perf_counter() - start
            self.model_error = max(self.model_error, tick.model_error)
            self._check(k, tick.margin_names, tick.margin_values, tick.margin_gradients @ P[:NX])
            self.issues.extend(f"tick {k}: {issue}" for issue in tick.issues)
            for note in tick.notes:
                self.notes[note] = self.notes.get(note, 0) + 1
            dU[:, :NX] = tick.du_dx
            u = plant.pack_input(rec.tick_inputs[k][0:3], rec.tick_inputs[k][3:6])
            start = time.perf_counter()
            last = k == rec.n_ticks - 1
            interval = interval_jacobian(self.derivatives, state, u, k * self.period, (k + 1) * self.period,
                                         self.by_tick.get(k, ()), section_time=rec.period_s if last else None)  # fmt: skip
            M = interval.d_dX + interval.d_du @ dU  # M_k = dF/dX + dF/du dU/dX
            self.t_plant += time.perf_counter() - start
            self.n_substeps += interval.n_substeps
            self.replay_error = max(self.replay_error, interval.replay_error)
            self.events.extend((name, k, how) for name, how in interval.events)
            if interval.margins:  # the plant's guards, through X(t_k) and the held u = U(x_k)
                G = np.array([m.gradient[:N_EXT] + m.gradient[N_EXT:] @ dU for m in interval.margins]) @ P
                names = tuple(f"contact_guard: {m.where}" for m in interval.margins)
                self._check(k, names, np.array([m.value for m in interval.margins]), G)
            if ticks is not None:
                ticks.append(M)
            P = M @ P
        self.x_end = state.x.copy()
        self.replay_error = max(self.replay_error, float(np.max(np.abs(self.x_end - rec.x_end))))
        return P, (np.array(ticks) if ticks is not None else None)


_MODELS: dict[int, tuple] = {}


def _tick_model(controller) -> HFATickModel:
    """The controller's `HFATickModel`, kept per controller instance (its Functions do not change)."""
    hit = _MODELS.get(id(controller))
    if hit is None or hit[0] is not controller:
        if len(_MODELS) > 8:
            _MODELS.clear()
        hit = _MODELS[id(controller)] = (controller, HFATickModel(controller))
    return hit[1]


def analytic_jacobian(return_map: ReturnMap, x, steps=None, keep_ticks: bool = False) -> AnalyticJacobian:
    """The analytic Jacobian (17, 17) of `return_map` (a `ReturnMap` of an HFA controller) at the reduced apex state x.

    steps (17,): the FD steps the trust check compares the margins with
    (default: the map's `fd_steps()`); keep_ticks: also return every M_k.
    Raises ValueError for a controller without the HFA's Functions,
    `UnsupportedHybridEvent` for events or modes the derivatives do not
    cover, `HopFailed` if the hop fails.
    """
    if not isinstance(return_map, ReturnMap):
        raise TypeError(f"return_map must be a ReturnMap (got {type(return_map).__name__})")
    check_analytic_support(return_map.controller)
    x = np.asarray(x, dtype=float)
    if x.shape != (N_RED,) or not np.isfinite(x).all():
        raise ValueError(f"x must be a finite reduced apex state of shape ({N_RED},) (got {x.shape})")
    h = np.array([FD_STEP_BY_UNIT[u] for u in UNITS]) if steps is None else np.asarray(steps, dtype=float)
    if h.shape != (N_RED,) or not np.isfinite(h).all() or np.any(h <= 0):
        raise ValueError(f"steps must be {N_RED} positive finite step sizes (got {steps!r})")
    start = time.perf_counter()
    record = return_map.simulator.run(return_map.full_state(x), return_map.v_des, record=True)
    t_hop = time.perf_counter() - start
    replay = _Replay(return_map, record, h)
    d_full, _ = section_jacobians(x, record.x_end)
    P0 = np.zeros((N_EXT, N_RED))
    P0[:NX] = d_full
    P_end, ticks = replay.run(P0, keep_ticks)
    _, d_reduced = section_jacobians(x, replay.x_end)
    matrix = d_reduced @ P_end[:NX]
    matrix.setflags(write=False)
    issues = list(dict.fromkeys(replay.issues))  # ordered, without repeats
    if replay.replay_error > 1e-9:
        issues.append(f"the replay departs from the recorded hop by {replay.replay_error:.2e}")
    if replay.model_error > 1e-9:
        issues.append(f"the controller model departs from the recorded actuation by {replay.model_error:.2e}")
    return AnalyticJacobian(
        matrix=matrix, coordinates=COORDINATES, units=UNITS, trusted=not issues, issues=tuple(issues),
        notes=tuple(f"{note} ({count} ticks)" for note, count in replay.notes.items()),
        margins={k: (float(v[0]), v[1]) for k, v in sorted(replay.margins.items())}, events=tuple(replay.events),
        signature=record.phase_ticks, n_ticks=record.n_ticks, n_substeps=replay.n_substeps, model_error=replay.model_error,
        replay_error=replay.replay_error, wall_time_s=time.perf_counter() - start,
        timings_s={"hop": t_hop, "controller": replay.t_controller, "plant": replay.t_plant}, tick_jacobians=ticks,
    )  # fmt: skip
