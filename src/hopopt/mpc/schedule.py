"""Predicted contact schedule and horizon reference of the MPC baselines (stance/flight over the horizon).

From the controller's current phase (the HFA phase machine `hopopt.hfa.fsm`),
the CoM height above the ground and its vertical velocity, the schedule
predicts the next phases and their timing, and lays the shooting grid on them.
It is rebuilt at every solve.

* **Stance** (current or future): the vertical template of the HFA, the 1-D
  law `eq:push_impedance_energy` (`hopopt.hfa.planner.vertical_force_sx`, not
  re-derived here) driving m z'' = f_cz_des(z, z') + T_base - m g, is integrated
  with RK4 (`schedule.template_dt`, `schedule.template_steps` steps) from the
  current (or predicted touchdown) height and rate. Liftoff is predicted at the
  first sample where the CoM height reaches the leg-at-l0 height with z' > 0
  (the phase machine's `l >= l0`), interpolated linearly between samples.
  `T_base` is in the template when `schedule.thrust_in_template` (the MPC's
  reference thrust is T_base / 3 per rotor).
* **Flight**: ballistic with the reference collective thrust, vertical
  acceleration -(g - T_base / m): apex at v / g_eff, touchdown when the CoM
  comes down to the touchdown height. Touchdown is where the phase machine will
  see it, leg length `l0 - Delta_td` along the foot target (the controller can
  only push once its phase machine says stance), not the first contact.
* Heights are CoM heights above the ground, z (m). Above the stance foot this
  is the HFA's `p_z = -(R p_foot)_z`; in flight it is the estimated world
  height minus the ground height anchored at the last stance.

**Horizon grid.** Three predicted phases: the rest of the current one and the
two after it (flight-stance-flight or stance-flight-stance), so the horizon
always covers at least one full hop ahead (a stance and a flight). Each stance
gets `schedule.stance_steps` shooting intervals of equal length inside it and
each flight `schedule.flight_steps`, so N is fixed for each starting phase
(2 n_s + n_f from stance, n_s + 2 n_f from flight; the QP and NLP of each case
are allocated once) while the step lengths follow the predicted durations:
phase boundaries (touchdown, liftoff) fall exactly on grid nodes. With `schedule.split_flight_at_apex` a
flight still before its apex gets half its steps before and half after it, so
the apex is a node too (where the apex-height cost acts). A phase predicted
shorter than `schedule.min_phase_duration` is given that duration.

`HorizonReference` completes the schedule into the reference trajectory that
both baselines linearize about (convex) or track (NMPC): CoM position and
velocity, attitude, body rates, reference inputs and the contact point at each
node; see `build_reference`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca
import numpy as np

from hopopt.compiled import built, canonical_key, params_key
from hopopt.compiled import compiled as compile_function
from hopopt.hfa.planner import vertical_force_sx
from hopopt.models._casadi import BufferedFunction
from hopopt.mpc.settings import MPCSettings, ScheduleSettings
from hopopt.params import Params

__all__ = [
    "PhaseKind",
    "PhaseSegment",
    "ContactSchedule",
    "SchedulePredictor",
    "HorizonReference",
    "ReferenceInputs",
    "build_reference",
    "build_template_function",
]


class PhaseKind(IntEnum):
    """Phase of a predicted segment; same integers as `hopopt.hfa.fsm.Phase` (0 flight, 1 stance)."""

    FLIGHT = 0
    STANCE = 1


@dataclass(frozen=True)
class PhaseSegment:
    """One predicted phase: kind, start and end (s from the solve), heights (m above ground) and rates (m/s) at both ends.

    For a flight, `t_apex` is the apex time (s from the solve; equal to
    `t_start` when the apex is already behind) and `z_apex` the apex height.
    For a stance, `t_apex` and `z_apex` are NaN.
    """

    kind: PhaseKind
    t_start: float
    t_end: float
    z_start: float
    v_start: float
    z_end: float
    v_end: float
    t_apex: float
    z_apex: float

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start


@dataclass(frozen=True)
class ContactSchedule:
    """The predicted schedule on the shooting grid (all times in s from the solve, heights in m above the ground).

    dt (N,): interval lengths; t_nodes (N+1,): node times, t_nodes[0] = 0;
    stance (N,) bool: interval k is in stance; segment_of_step (N,) int: index
    of the segment holding interval k; segments: the three predicted phases;
    z_ref, v_z_ref (N+1,): the vertical template at the nodes (m, m/s);
    f_z_ref (N,): the template's vertical force averaged over each stance
    interval (N, 0 in flight); apex_nodes, liftoff_nodes, touchdown_nodes:
    node indices of the predicted events inside the horizon;
    apex_heights (len(apex_nodes),): predicted apex heights;
    liftoff_heights (len(liftoff_nodes),): CoM height of the leg at l0 at
    each predicted liftoff; stance_ends_predicted: False when a stance
    template never reached liftoff inside its window (the stance was capped).
    """

    dt: np.ndarray
    t_nodes: np.ndarray
    stance: np.ndarray
    segment_of_step: np.ndarray
    segments: tuple[PhaseSegment, ...]
    z_ref: np.ndarray
    v_z_ref: np.ndarray
    f_z_ref: np.ndarray
    apex_nodes: tuple[int, ...]
    apex_heights: np.ndarray
    liftoff_nodes: tuple[int, ...]
    liftoff_heights: np.ndarray
    touchdown_nodes: tuple[int, ...]
    stance_ends_predicted: bool

    @property
    def N(self) -> int:
        return int(self.dt.shape[0])

    @property
    def horizon_s(self) -> float:
        """Length of the horizon, s."""
        return float(self.t_nodes[-1])

    def time_to_next_event(self) -> float:
        """Time (s) until the current phase is predicted to end."""
        return float(self.segments[0].t_end)


def build_template_function(params: Params, settings: ScheduleSettings) -> ca.Function:
    """`mpc_stance_template(z0, v0, h_des, thrust) -> z, v, f`: the HFA vertical law integrated in stance.

    RK4 with step `settings.template_dt` for `settings.template_steps` steps of
    m z'' = f_cz_des(z, z') + thrust - m g, `eq:push_impedance_energy` with the
    gains of Table I. Outputs are rows (1, steps + 1): height (m above the
    ground), rate (m/s) and the law's force f_cz_des (N) at each sample. SX,
    unrolled, so it can be generated to C.
    """
    robot, gains = params.robot, params.hfa
    mass, g = robot.mass, robot.gravity
    z0 = ca.SX.sym("z0")
    v0 = ca.SX.sym("v0")
    h_des = ca.SX.sym("h_des")
    thrust = ca.SX.sym("thrust")
    h = settings.template_dt

    def law(z, v):
        return vertical_force_sx(z, v, h_des, mass, g, gains.k_z, gains.b_z, gains.k_E)[0]

    def rate(z, v):
        return v, (law(z, v) + thrust) / mass - g

    zs, vs, fs = [z0], [v0], [law(z0, v0)]
    z, v = z0, v0
    for _ in range(settings.template_steps):
        k1 = rate(z, v)
        k2 = rate(z + 0.5 * h * k1[0], v + 0.5 * h * k1[1])
        k3 = rate(z + 0.5 * h * k2[0], v + 0.5 * h * k2[1])
        k4 = rate(z + h * k3[0], v + h * k3[1])
        z = z + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        zs.append(z)
        vs.append(v)
        fs.append(law(z, v))
    return ca.Function(
        "mpc_stance_template",
        [z0, v0, h_des, thrust],
        [ca.horzcat(*zs), ca.horzcat(*vs), ca.horzcat(*fs)],
        ["z0", "v0", "h_des", "thrust"],
        ["z", "v", "f"],
        {"cse": True},
    )


def _check_finite(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"{name} must be a real number (got {type(value).__name__})")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite (got {value!r})")
    return value


def _cumulative_integral(t: np.ndarray, f: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Integral from t[0] to x of the linear interpolant of samples (t, f) on a uniform grid (x clipped to [t0, t_end])."""
    h = t[1] - t[0]
    x = np.clip(x, t[0], t[-1])
    cumulative = np.concatenate([[0.0], np.cumsum(0.5 * h * (f[1:] + f[:-1]))])
    i = np.minimum(((x - t[0]) / h).astype(int), t.size - 2)
    s = x - t[i]
    return cumulative[i] + f[i] * s + 0.5 * (f[i + 1] - f[i]) * s**2 / h


@dataclass(frozen=True)
class _StanceTemplate:
    t: np.ndarray  # (M,) s from the segment start
    z: np.ndarray
    v: np.ndarray
    f: np.ndarray
    t_end: float  # predicted liftoff, s from the segment start
    ended: bool


class SchedulePredictor:
    """Predicts the contact schedule for one parameter set; owns its template workspace.

    `predict(phase, z, v_z, ...)` returns a `ContactSchedule` (see the module
    docstring for the model). The reference collective thrust is T_base
    (`params.robot.limits.T_base`) when `settings.schedule.thrust_in_template`.
    The template Function is built once per parameter set and schedule
    settings in a process (`hopopt.compiled.built`); `compiled=True`
    evaluates it compiled to C (`hopopt.compiled.compiled`).
    """

    def __init__(self, params: Params, settings: MPCSettings, compiled: bool = False):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not isinstance(settings, MPCSettings):
            raise TypeError(f"settings must be MPCSettings (got {type(settings).__name__})")
        self.params = params
        self.settings = settings.schedule
        self.mass = params.robot.mass
        self.gravity = params.robot.gravity
        self.thrust_ref = params.robot.limits.T_base if self.settings.thrust_in_template else 0.0
        self.g_eff = self.gravity - self.thrust_ref / self.mass
        self.steps = {PhaseKind.STANCE: self.settings.stance_steps, PhaseKind.FLIGHT: self.settings.flight_steps}
        key = params_key(params) + canonical_key(self.settings)
        self.template_function = built("mpc_stance_template", key, lambda: build_template_function(params, self.settings))
        self._template = BufferedFunction(compile_function(self.template_function, compiled))
        n = self.settings.template_steps
        self._t_template = np.arange(n + 1) * self.settings.template_dt

    # ------------------------------------------------------------------ #

    def stance_template(self, z0: float, v0: float, h_des: float, liftoff_height: float) -> _StanceTemplate:
        """Integrate the stance template from (z0, v0) and locate liftoff at `liftoff_height` (m)."""
        z, v, f = (np.array(a).ravel() for a in self._template(z0, v0, h_des, self.thrust_ref))
        t = self._t_template
        above = (z >= liftoff_height) & (v > 0)
        above[0] = False  # liftoff needs a crossing after the start (handled below when already above)
        if z0 >= liftoff_height and v0 > 0:
            return _StanceTemplate(t, z, v, f, 0.0, True)
        idx = np.flatnonzero(above)
        if idx.size == 0:
            return _StanceTemplate(t, z, v, f, float(t[-1]), False)
        i = int(idx[0])
        # Linear interpolation of the crossing between samples i - 1 and i.
        dz = z[i] - z[i - 1]
        frac = 1.0 if dz <= 0 else float(np.clip((liftoff_height - z[i - 1]) / dz, 0.0, 1.0))
        return _StanceTemplate(t, z, v, f, float(t[i - 1] + frac * (t[i] - t[i - 1])), True)

    def predict(
        self,
        phase: int,
        z: float,
        v_z: float,
        h_des: float,
        liftoff_height_now: float,
        touchdown_height: float,
        liftoff_height_next: float,
    ) -> ContactSchedule:
        """Schedule of the next three phases from the current phase and vertical state.

        phase: 1 stance, 0 flight (the controller's phase machine); z (m): CoM
        height above the ground; v_z (m/s): world vertical velocity; h_des
        (m): apex height above the ground; liftoff_height_now (m): CoM height
        with the leg at l0 in the current stance; touchdown_height (m): CoM
        height at the predicted touchdown (leg at l0 - Delta_td along the
        foot target); liftoff_height_next (m): leg-at-l0 height of the later
        stances.
        """
        if int(phase) not in (0, 1) or isinstance(phase, bool):
            raise ValueError(f"phase must be 0 (flight) or 1 (stance) (got {phase!r})")
        z = _check_finite("z", z)
        v_z = _check_finite("v_z", v_z)
        h_des = _check_finite("h_des", h_des)
        heights = {
            "liftoff_height_now": _check_finite("liftoff_height_now", liftoff_height_now),
            "touchdown_height": _check_finite("touchdown_height", touchdown_height),
            "liftoff_height_next": _check_finite("liftoff_height_next", liftoff_height_next),
        }
        for name, value in heights.items():
            if value <= 0:
                raise ValueError(f"{name} must be positive (got {value})")
        s = self.settings
        kind = PhaseKind(int(phase))
        t0, z0, v0 = 0.0, z, v_z
        segments: list[PhaseSegment] = []
        templates: list[_StanceTemplate | None] = []
        ended_all = True
        for index in range(3):
            if kind == PhaseKind.STANCE:
                lo = heights["liftoff_height_now"] if index == 0 else heights["liftoff_height_next"]
                tpl = self.stance_template(z0, v0, h_des, lo)
                ended_all &= tpl.ended
                duration = max(tpl.t_end, s.min_phase_duration)
                z1 = float(np.interp(duration, tpl.t, tpl.z))
                v1 = float(np.interp(duration, tpl.t, tpl.v))
                if tpl.ended:
                    z1 = max(z1, lo)
                segments.append(PhaseSegment(kind, t0, t0 + duration, z0, v0, z1, v1, math.nan, math.nan))
                templates.append(tpl)
                kind = PhaseKind.FLIGHT
            else:
                g = self.g_eff
                t_up = max(v0, 0.0) / g
                z_apex = z0 + max(v0, 0.0) * t_up - 0.5 * g * t_up**2
                # First time z0 + v0 t - g t^2 / 2 comes down to the touchdown height
                # (0 when already below it: touchdown is imminent).
                drop = z0 - heights["touchdown_height"]
                disc = v0**2 + 2.0 * g * drop
                t_td = (v0 + math.sqrt(disc)) / g if disc >= 0 and (drop > 0 or v0 > 0) else 0.0
                duration = min(max(t_td, s.min_phase_duration), s.max_flight_duration)
                t_up = min(t_up, duration)
                z1 = z0 + v0 * duration - 0.5 * g * duration**2
                v1 = v0 - g * duration
                segments.append(PhaseSegment(kind, t0, t0 + duration, z0, v0, z1, v1, t0 + t_up, z_apex))
                templates.append(None)
                kind = PhaseKind.STANCE
            t0, z0, v0 = segments[-1].t_end, segments[-1].z_end, segments[-1].v_end
        return self._grid(segments, templates, ended_all, heights)

    # ------------------------------------------------------------------ #

    def _grid(self, segments, templates, ended_all, heights) -> ContactSchedule:
        nodes = [0.0]
        stance, seg_of_step = [], []
        apex_nodes, touchdown_nodes, liftoff_nodes, apex_heights, liftoff_heights = [], [], [], [], []
        for index, seg in enumerate(segments):
            n = self.steps[seg.kind]
            if seg.kind == PhaseKind.FLIGHT and self.settings.split_flight_at_apex and seg.t_start < seg.t_apex < seg.t_end:
                half = n // 2
                inner = list(np.linspace(seg.t_start, seg.t_apex, half + 1)[1:]) + list(
                    np.linspace(seg.t_apex, seg.t_end, n - half + 1)[1:]
                )
                nodes.extend(inner)
                apex_nodes.append(len(nodes) - 1 - (n - half))
                apex_heights.append(seg.z_apex)
            else:
                nodes.extend(np.linspace(seg.t_start, seg.t_end, n + 1)[1:])
                if seg.kind == PhaseKind.FLIGHT and seg.t_apex >= seg.t_end:
                    apex_nodes.append(len(nodes) - 1)
                    apex_heights.append(seg.z_apex)
            stance.extend([seg.kind == PhaseKind.STANCE] * n)
            seg_of_step.extend([index] * n)
            if seg.kind == PhaseKind.STANCE:
                liftoff_nodes.append(len(nodes) - 1)
                liftoff_heights.append(heights["liftoff_height_now"] if index == 0 else heights["liftoff_height_next"])
            else:
                touchdown_nodes.append(len(nodes) - 1)
        t_nodes = np.asarray(nodes)
        dt = np.diff(t_nodes)
        z_ref = np.empty(t_nodes.shape)
        v_ref = np.empty(t_nodes.shape)
        f_ref = np.zeros(dt.shape)
        seg_of_node = np.empty(t_nodes.shape, dtype=int)
        seg_of_node[0] = 0
        seg_of_node[1:] = seg_of_step
        for index, (seg, tpl) in enumerate(zip(segments, templates)):
            mask = seg_of_node == index
            if index == 0:
                mask[0] = True
            tau = t_nodes[mask] - seg.t_start
            if tpl is None:
                g = self.g_eff
                z_ref[mask] = seg.z_start + seg.v_start * tau - 0.5 * g * tau**2
                v_ref[mask] = seg.v_start - g * tau
            else:
                z_ref[mask] = np.interp(tau, tpl.t, tpl.z)
                v_ref[mask] = np.interp(tau, tpl.t, tpl.v)
                # Mean of the template force over each interval: exact integral of its
                # piecewise-linear interpolant (what np.interp evaluates), vectorized.
                steps = np.flatnonzero(np.asarray(seg_of_step) == index)
                a = t_nodes[steps] - seg.t_start
                b = t_nodes[steps + 1] - seg.t_start
                integral = _cumulative_integral(tpl.t, tpl.f, b) - _cumulative_integral(tpl.t, tpl.f, a)
                f_ref[steps] = np.where(b > a, integral / np.maximum(b - a, 1e-15), np.interp(a, tpl.t, tpl.f))
        for array in (dt, t_nodes, z_ref, v_ref, f_ref):
            array.setflags(write=False)
        return ContactSchedule(
            dt=dt,
            t_nodes=t_nodes,
            stance=np.asarray(stance, dtype=bool),
            segment_of_step=np.asarray(seg_of_step, dtype=int),
            segments=tuple(segments),
            z_ref=z_ref,
            v_z_ref=v_ref,
            f_z_ref=f_ref,
            apex_nodes=tuple(apex_nodes),
            apex_heights=np.asarray(apex_heights, dtype=float),
            liftoff_nodes=tuple(liftoff_nodes),
            liftoff_heights=np.asarray(liftoff_heights, dtype=float),
            touchdown_nodes=tuple(touchdown_nodes),
            stance_ends_predicted=bool(ended_all),
        )


# --------------------------------------------------------------------------- #
# The reference along the horizon
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class ReferenceInputs:
    """What the controller knows at a solve, beyond the schedule, to build the reference.

    p0 (3,) m, v0 (3,) m/s: CoM position and velocity (W); yaw0 (rad) and
    yaw_rate0 (rad/s, about world z): current heading and its rate;
    v_xy_des (2,) m/s: command; ground_height (m, world z of the ground);
    foot_now (3,) m: world position of the stance foot (only used when the
    current phase is stance); p_foot_td_now (3,) m: body-frame foot target of
    the next touchdown (the flight foot placement now); p_foot_td_later (3,)
    m: body-frame foot target of later touchdowns (Raibert at the command).
    """

    p0: np.ndarray
    v0: np.ndarray
    yaw0: float
    yaw_rate0: float
    v_xy_des: np.ndarray
    ground_height: float
    foot_now: np.ndarray
    p_foot_td_now: np.ndarray
    p_foot_td_later: np.ndarray


@dataclass(frozen=True)
class HorizonReference:
    """Reference along the horizon, nodes k = 0..N (states) and intervals k = 0..N-1 (inputs).

    p (N+1, 3) m, v (N+1, 3) m/s in W; R (N+1, 3, 3) body to world (upright,
    heading turning at the current yaw rate, `R_des` of `eq:pd_attitude`
    along the horizon); omega (N+1, 3) rad/s in B; f_c (N, 3) N in W (the
    template force in stance, 0 in flight); thrusts (N, 3) N (T_base / 3);
    r_c (N, 3) m in W: CoM to the (predicted) stance foot at the start of each
    interval (0 in flight); foot (N, 3) m in W: the stance foot of each
    interval (NaN-free: the CoM's ground projection in flight); p_foot_body
    (N, 3) m: that foot in the reference body frame (the vertical l0 foot in
    flight); v_xy_target (N+1, 2) m/s: the velocity the cost tracks (the
    command); z_target_abs: world heights the apex and liftoff costs aim at,
    (len(apex_nodes),) and (len(liftoff_nodes),).
    """

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    f_c: np.ndarray
    thrusts: np.ndarray
    r_c: np.ndarray
    foot: np.ndarray
    p_foot_body: np.ndarray
    v_xy_target: np.ndarray
    apex_z_target: np.ndarray
    liftoff_z_target: np.ndarray


def build_reference(schedule: ContactSchedule, inputs: ReferenceInputs, params: Params, h_des: float) -> HorizonReference:
    """Complete the schedule into the reference trajectory (see `HorizonReference`).

    Horizontal motion: the current horizontal velocity through the current
    phase (what the robot will do until it can act on the ground again), the
    command after it; positions integrate that velocity exactly on the grid.
    Vertical motion: the schedule's template. Attitude: upright with the
    current heading, turning at the current yaw rate (yaw is uncontrolled; the
    SRB model keeps a torque-free yaw rate), body rates (0, 0, yaw rate).
    Stance feet: the measured one for the current stance; for each later
    stance, the foot target (body frame, upright at the touchdown heading)
    placed at the reference CoM at the predicted touchdown. Inputs: the
    template force (world vertical) in stance, T_base / 3 per rotor.
    """
    N = schedule.N
    t = schedule.t_nodes
    first = schedule.segments[0]
    # Node k's velocity: the current one before the first phase ends, the command from then on;
    # interval k moves with the velocity of its start node.
    in_first = t < first.t_end - 1e-12
    v_xy = np.where(in_first[:, None], inputs.v0[None, :2], inputs.v_xy_des[None, :])
    p_xy = inputs.p0[:2] + np.concatenate([np.zeros((1, 2)), np.cumsum(schedule.dt[:, None] * v_xy[:N], axis=0)])
    p = np.column_stack([p_xy, inputs.ground_height + schedule.z_ref])
    p[0, 2] = inputs.p0[2]  # the reference starts at the estimate (zero initial height error)
    v = np.column_stack([v_xy, schedule.v_z_ref])
    v[0, 2] = inputs.v0[2]
    yaw = inputs.yaw0 + inputs.yaw_rate0 * t
    R = np.zeros((N + 1, 3, 3))
    R[:, 0, 0] = R[:, 1, 1] = np.cos(yaw)
    R[:, 1, 0] = np.sin(yaw)
    R[:, 0, 1] = -R[:, 1, 0]
    R[:, 2, 2] = 1.0
    omega = np.zeros((N + 1, 3))
    omega[:, 2] = inputs.yaw_rate0
    f_c = np.zeros((N, 3))
    f_c[:, 2] = np.where(schedule.stance, schedule.f_z_ref, 0.0)
    thrusts = np.full((N, 3), params.robot.limits.T_base / 3.0)

    foot = np.empty((N, 3))
    for index, seg in enumerate(schedule.segments):
        steps = np.flatnonzero(schedule.segment_of_step == index)
        if seg.kind == PhaseKind.FLIGHT:
            foot[steps] = np.column_stack([p[steps, :2], np.full(steps.size, inputs.ground_height)])
            continue
        if index == 0:
            foot_w = np.asarray(inputs.foot_now, dtype=float)
        else:
            k_td = steps[0]
            target = inputs.p_foot_td_now if index == 1 else inputs.p_foot_td_later
            foot_w = p[k_td] + R[k_td] @ target
            foot_w[2] = inputs.ground_height
        foot[steps] = foot_w
    stance = schedule.stance
    r_c = np.where(stance[:, None], foot - p[:N], 0.0)
    p_foot_body = np.einsum("kji,kj->ki", R[:N], foot - p[:N])
    p_foot_body[~stance] = (0.0, 0.0, -params.robot.l0)
    apex_z = np.full(len(schedule.apex_nodes), inputs.ground_height + h_des)
    liftoff_z = inputs.ground_height + schedule.liftoff_heights
    return HorizonReference(
        p=p, v=v, R=R, omega=omega, f_c=f_c, thrusts=thrusts, r_c=r_c, foot=foot,
        p_foot_body=p_foot_body, v_xy_target=np.repeat(inputs.v_xy_des[None, :], N + 1, axis=0),
        apex_z_target=apex_z, liftoff_z_target=liftoff_z,
    )  # fmt: skip
