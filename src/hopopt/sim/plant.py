"""Plants of the hybrid simulator: the interface, the SRB plant and the multibody plant.

(The multibody plant, `MultibodyPlant`, is defined in `hopopt.sim.multibody_plant`
and re-exported here; this module holds the interface, the contact resets
both plants share and the SRB plant.)

Both plants take the applied hip torques tau_m (3,) N m, the clipped rotor
thrust commands (3,) N and an external wrench, advance their continuous
state in one contact mode over a step of given length (`step`, no event
handling), and expose, per mode, the guard functions and reset maps of their
events (`events`, `reset`) for the integrator, which owns root finding
(`hopopt.sim.integrator`). `true_state` returns the hidden true state that
the simulator logs. Packed inputs u (18,) = (tau_m, thrust_cmd, F_ext (W, N,
at the CoM), tau_ext (W, N m, about the CoM), F_point (W, N) at the body
point r_point (B, m)): the last pair is a push, whose moment arm turns with
the trunk inside a step.

SRB plant (`SRBPlant`): model and choices
------------------------------------------
Generalized coordinates: the trunk pose (p, R) with twist (v, omega) (the
`hopopt.models.srb` conventions) and the three hip angles q with rates qd; the
rotor thrusts t (3,) are states of their first-order lag. The trunk is one
rigid body with the robot's total mass m and centroidal inertia I (the SRB of
the paper, `eq:srb_trans`, `eq:srb_rot`, evaluated by `SRBModel` with the
propeller drag torque). The leg links and the foot are massless; each hip
motor has its reflected rotor inertia J_m (`leg.motor_armature`), so the
kinetic energy is 1/2 m |v|^2 + 1/2 omega^T I omega + 1/2 J_m |qd|^2 and the
joint equations are

    J_m qdd = tau_m + J(q)^T R^T f_c,                  (massless links)

where f_c (W) is the ground force on the foot and the foot point is the FK of
q, foot = p + R p_foot(q) (`Leg3RSR.fk`). The rotor's gyroscopic coupling with
the trunk is neglected (the standard reflected-inertia model), so in flight
J_m qdd = tau_m and the trunk feels no reaction torque; the foot follows the
FK of q. In stance the foot is held by the contact and f_c is the constraint
(or compliant) force; with J_m -> 0 the joint equation becomes the paper's
static map tau_m = J^T f_leg, f_leg = -R^T f_c (`eq:leg_mapping`). Keeping
J_m (rather than solving the static leg) is what makes every contact mode a
well-posed ODE: the contact force follows from the foot acceleration

    a_foot = a_0 + W f_c,  W = J_c M^-1 J_c^T  (3, 3), J_c = [I, -R hat(p_foot), R J],

the Delassus matrix of the foot (obtained by CasADi differentiation of the
trunk and joint accelerations, so no map is re-derived by hand). Modes
(`ContactMode`): flight (f_c = 0); rigid stick (a_foot = Baumgarte
stabilization of foot = anchor); rigid slip (normal constraint, friction
-mu f_n s_hat); compliant stick (Hunt-Crossley normal force plus a
tangential constraint); compliant slip. In every contact mode the foot's
pad adds a torsional friction moment about the normal (`robot.leg.foot_spin_radius`).
With no external forces, zero torques, no spin and an undamped compliant
floor the model conserves its energy (`mechanical_energy`) exactly, up to the
integrator's error (tested: 1e-7 relative over 5 s with step_scale 0.1).

Integration: one Runge-Kutta-Munthe-Kaas step of order 4 (as in
`SRBModel.step_sx`: R = R_0 exp(theta), truncated dexp^-1), so R stays on
SO(3); sub-steps of 1 ms in flight, 0.5 ms on rigid ground and omega h =
0.25 for the foot's contact oscillation on compliant ground. In the rigid
modes the end point is projected back onto the contact constraint (the
massless leg's joints are the only coordinates that move: closed-form IK in
stick, one Newton step along the normal in slip), so the foot does not drift
into or off the ground. Each mode's step, its guards at the end point and
the auxiliary outputs are one CasADi SX Function compiled to C
(`hopopt.compiled`, a few microseconds per call).

Rigid impact: at touchdown on a rigid patch `plastic_impact` (friction-cone
respecting, W from `srb_plant_contact_kinematics`) changes the twist and the
joint rates by M^-1 J_c^T P; with the massless leg most of the impulse goes
into the armature (an effective foot mass of ~0.2 kg at l0).

Guards (all fire when they go from positive to negative):

* flight: `touchdown` foot height above the patch surface; `patch_*`
  rectangle margins of the patches (numpy, from the foot position);
* rigid stick: `liftoff` normal force f_n, `slip` mu f_n - |f_t|;
* rigid slip: `liftoff` f_n, `stick` u_t . s_ref (slip velocity along the
  slip direction at the start of the sub-step);
* compliant stick: `liftoff` penetration d, `slip` mu f_n - |f_t|;
* compliant slip: `liftoff` d, `stick` u_t . s_ref.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import casadi as ca
import numpy as np

from hopopt.models import so3
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.models.srb import SRBModel
from hopopt.params import Params
from hopopt.compiled import BufferedCall, compiled
from hopopt.sim.actuators import thrust_rate_sx
from hopopt.sim.contact import (
    PATCH_PARAMS,
    ContactFrame,
    ContactMode,
    TerrainField,
    hunt_crossley_sx,
    patch_height_sx,
    plastic_impact,
)

__all__ = [
    "Plant",
    "Event",
    "HybridState",
    "StepOutput",
    "TrueState",
    "InitialCondition",
    "SRBPlant",
    "MultibodyPlant",
    "PlantError",
    "make_plant",
]

NX = 27  # p 3, v 3, R 9 (row-major), omega 3, q 3, qd 3, thrust 3
NU = 18  # tau_m 3, thrust_cmd 3, F_ext 3 (W, at the CoM), tau_ext 3 (W), F_point 3 (W), r_point 3 (B)
NC = 19 + PATCH_PARAMS  # anchor 3, normal 3, t1 3, t2 3, s_ref 3, mu, k, c, exponent, patch params
NAUX = 10  # f_c 3, foot 3, foot velocity 3, height / penetration 1
BAUMGARTE_RATE = 100.0  # rad/s; critically damped drift correction of the held-foot constraints
SLIP_REGULARIZATION = 1e-6  # m/s; slip direction (u_t + eps s_ref) / |.| is defined at u_t = 0
# The foot is a point for forces, but its rubber pad touches the ground on a patch
# of a few millimetres, so the ground resists the foot's spin about the normal
# with up to mu rho_s f_n, rho_s = `params.robot.leg.foot_spin_radius` (5 mm
# by default). Without it nothing but the rotors acts on yaw and the unbalanced
# propeller drag spins the robot up without bound. The law is Coulomb,
# regularized as tanh(spin / SPIN_REGULARIZATION): spin friction is not an event.
SPIN_REGULARIZATION = 0.05  # rad/s
_SLIP_MODES = frozenset({ContactMode.RIGID_SLIP, ContactMode.COMPLIANT_SLIP})
_RIGID_MODES = frozenset({ContactMode.RIGID_STICK, ContactMode.RIGID_SLIP})


class PlantError(RuntimeError):
    """The plant left its domain (leg outside its workspace, non-finite state)."""


@dataclass(frozen=True)
class Event:
    """A witness function of one contact mode (Drake style).

    name: event name (logged); index: position of its guard in the plant's
    guard vector for that mode; direction: "falling" (fires when the guard goes
    from positive to negative, the only direction used here); tol: guard value
    below which the event is violated outright (units of the guard); arm_tol:
    the guard must exceed this once after a mode entry before the event fires
    at zero (so a guard that starts on its boundary, like the foot height right
    after liftoff, does not re-fire); reset: the reset map, called by the
    integrator as reset(state, u) and mutating the `HybridState`.
    """

    name: str
    index: int
    direction: str
    tol: float
    arm_tol: float
    reset: Callable


@dataclass
class HybridState:
    """The plant's hybrid state (mutable, owned by the integrator).

    x: continuous state (plant-specific packing); mode: `ContactMode`; frame:
    contact geometry latched at touchdown (None in flight); patch: terrain
    patch under the foot (flight) or latched (contact); s_ref (3,): slip
    direction (W) at the start of the current sub-step in slip modes.
    """

    x: np.ndarray
    mode: ContactMode
    frame: ContactFrame | None
    patch: int
    s_ref: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> "HybridState":
        return HybridState(self.x.copy(), self.mode, self.frame, self.patch, self.s_ref.copy())


@dataclass
class StepOutput:
    """Result of one step: x (end state), guards (this mode's guard vector at x), aux (plant-specific)."""

    x: np.ndarray
    guards: np.ndarray
    aux: np.ndarray


@dataclass(frozen=True)
class TrueState:
    """The hidden true state (world W, body B, SI units).

    p, v (3,) CoM in W; R (3, 3) B to W; omega (3,) in B; q, qd (3,) hip
    angles and rates; thrust (3,) actual rotor thrusts, N; p_foot (3,) foot in
    B; foot (3,) foot in W; foot_velocity (3,) W; f_c (3,) ground force on the
    robot, W, N (zero in flight); mode: contact mode.
    """

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    thrust: np.ndarray
    p_foot: np.ndarray
    foot: np.ndarray
    foot_velocity: np.ndarray
    f_c: np.ndarray
    mode: ContactMode

    @property
    def leg_length(self) -> float:
        return float(np.linalg.norm(self.p_foot))


@dataclass(frozen=True)
class InitialCondition:
    """Initial continuous state: p, v (3,) W; R (3, 3); omega (3,) B; q, qd (3,); thrust (3,) N."""

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    thrust: np.ndarray


@runtime_checkable
class Plant(Protocol):
    """What the integrator and the sampled-data loop need from a plant (both plants implement it).

    Stepping: `step(state, u, h)` advances the continuous state of the current
    mode by h seconds with u held and returns the end point, the mode's guard
    vector there and auxiliary outputs (f_c, foot, foot velocity, clearance);
    `accept` makes that end point current. Events: `events(mode, state)` lists
    the mode's witness functions (`Event`: name, guard index, direction,
    tolerances, reset map); the integrator locates their zeros and calls the
    resets. Sensing and logging: `state_vector` (what the sensors sample),
    `true_state`, `log_vector` / `log_signals` (the hidden truth, per tick),
    `check` (domain violations). `pack_input` builds u (`NU`,).
    """

    name: str
    terrain: TerrainField
    log_size: int

    def reset(self, initial: InitialCondition) -> HybridState: ...

    def step(self, state: HybridState, u: np.ndarray, h: float) -> StepOutput: ...

    def accept(self, state: HybridState, out: StepOutput) -> bool: ...

    def events(self, mode: ContactMode, state: HybridState | None = None) -> tuple[Event, ...]: ...

    def max_step(self, state: HybridState) -> float: ...

    def mode_rank(self, mode: ContactMode) -> int: ...

    def state_vector(self, state: HybridState) -> "KinematicSample": ...

    def true_state(self, state: HybridState, u: np.ndarray | None = None) -> TrueState: ...

    def log_vector(self, state: HybridState) -> np.ndarray: ...

    def log_signals(self, x: np.ndarray, aux: np.ndarray) -> dict: ...

    def check(self, state: HybridState) -> str | None: ...

    def pack_input(self, tau_m, thrust_cmd, F_ext=None, tau_ext=None, F_point=None, r_point=None) -> np.ndarray: ...


# --------------------------------------------------------------------------- #
# Shared reset logic (both plants)
# --------------------------------------------------------------------------- #


def _check_plant_arguments(params, terrain, step_scale) -> None:
    """The constructor arguments both plants share: types, and step_scale in (0, 4]."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    if not isinstance(terrain, TerrainField):
        raise TypeError(f"terrain must be a TerrainField (got {type(terrain).__name__})")
    if not (math.isfinite(step_scale) and 0 < step_scale <= 4):
        raise ValueError(f"step_scale must be in (0, 4] (got {step_scale})")


class _ContactResets:
    """Event lists and reset maps common to both plants; subclasses provide the kinematics.

    Required from the subclass: `terrain`, `_foot_kinematics(state) -> (foot,
    u_foot)`, `_delassus(state) -> (W (3, 3), apply_impulse callable(P))`,
    `_contact_force(state, u) -> f_c (3,)`, `_contact_mobility(state) -> W (3, 3)`
    (for the compliant sub-step), `_guard_count_flight`, `mass`, `gravity`,
    `step_scale`, `_max_step_compliant` (a dict).
    """

    @staticmethod
    def _update_slip_reference(state: HybridState, out: StepOutput) -> None:
        """In slip, keep the sliding direction of the foot (tangent part of its velocity, aux[6:9])."""
        if state.mode in _SLIP_MODES:
            u_foot = out.aux[6:9]
            n = state.frame.normal
            u_t = u_foot - (u_foot @ n) * n
            speed = float(np.linalg.norm(u_t))
            if speed > 10 * SLIP_REGULARIZATION:
                state.s_ref = u_t / speed

    def max_step(self, state: HybridState) -> float:
        """Largest sub-step (s) for the current mode: 1 ms in flight, 0.5 ms on rigid ground, less on stiff compliant ground."""
        if state.mode is ContactMode.FLIGHT:
            return 1e-3 * self.step_scale
        if state.mode in _RIGID_MODES:
            return 5e-4 * self.step_scale
        patch = state.patch
        if patch not in self._max_step_compliant:  # computed once per patch
            law = self.terrain.patches[patch].law
            self._max_step_compliant[patch] = self._compliant_step(law, self._contact_mobility(state))
        return self._max_step_compliant[patch] * self.step_scale

    def _compliant_step(self, law, W: np.ndarray) -> float:
        """Sub-step resolving the foot's contact oscillation: omega h <= 0.25 at 8 m g of normal force."""
        force = 8 * self.mass * self.gravity
        d = (force / law.stiffness) ** (1.0 / law.exponent)
        k_eff = law.exponent * force / d
        omega = math.sqrt(k_eff * float(np.max(np.linalg.eigvalsh(0.5 * (W + W.T)))))
        return min(5e-4, 0.25 / omega)

    terrain: TerrainField

    def _build_events(self):
        R = self._reset_touchdown
        self._events = {
            ContactMode.FLIGHT: (Event("touchdown", 0, "falling", 1e-5, 1e-9, R),),
            ContactMode.RIGID_STICK: (
                Event("liftoff", 0, "falling", 1e-6, 1e-6, self._reset_liftoff),
                Event("slip", 1, "falling", 1e-6, 1e-6, self._reset_slip),
            ),
            ContactMode.RIGID_SLIP: (
                Event("liftoff", 0, "falling", 1e-6, 1e-6, self._reset_liftoff),
                Event("stick", 1, "falling", 1e-6, 1e-6, self._reset_stick),
            ),
            ContactMode.COMPLIANT_STICK: (
                Event("liftoff", 0, "falling", 1e-5, 1e-10, self._reset_liftoff),
                Event("slip", 1, "falling", 1e-6, 1e-6, self._reset_slip),
            ),
            ContactMode.COMPLIANT_SLIP: (
                Event("liftoff", 0, "falling", 1e-5, 1e-10, self._reset_liftoff),
                Event("stick", 1, "falling", 1e-6, 1e-6, self._reset_stick),
            ),
        }
        # Patch boundaries (flight only): leave the current patch, or enter one listed before it.
        self._patch_events: dict[int, tuple[Event, ...]] = {}
        n = len(self.terrain.patches)
        for current in range(n):
            events = []
            if not self.terrain.patches[current].unbounded:
                events.append(Event(f"patch_leave:{self.terrain.patches[current].name}", 1, "falling", 1e-9, 1e-9, self._reset_patch))
            for j in range(current):
                events.append(Event(f"patch_enter:{self.terrain.patches[j].name}", 1 + len(events), "falling", 1e-9, 1e-9, self._reset_patch))
            self._patch_events[current] = tuple(events)

    def events(self, mode: ContactMode, state: HybridState | None = None) -> tuple[Event, ...]:
        """Events of a mode; in flight also the patch-boundary events of the patch `state.patch`."""
        if mode is ContactMode.FLIGHT and state is not None and len(self.terrain.patches) > 1:
            return self._events[mode] + self._patch_events[state.patch]
        return self._events[mode]

    def mode_rank(self, mode: ContactMode) -> int:
        """How constrained a mode is (flight 0 < slip 1 < stick 2): the Zeno guard falls back to the lowest."""
        return {ContactMode.FLIGHT: 0, ContactMode.RIGID_SLIP: 1, ContactMode.COMPLIANT_SLIP: 1}.get(mode, 2)

    def _patch_guards(self, foot: np.ndarray, patch: int) -> list[float]:
        """Rectangle margins as falling guards: leaving `patch`, entering each patch listed before it."""
        patches = self.terrain.patches
        x, y = float(foot[0]), float(foot[1])
        guards = []
        if not patches[patch].unbounded:
            guards.append(patches[patch].inside_margin(x, y))
        for j in range(patch):
            guards.append(-patches[j].inside_margin(x, y))
        return guards

    # --- reset maps ------------------------------------------------------- #

    def _reset_patch(self, state: HybridState, u: np.ndarray) -> dict:
        foot, _ = self._foot_kinematics(state)
        old = state.patch
        state.patch = self.terrain.patch_index(float(foot[0]), float(foot[1]))
        return {"from_patch": self.terrain.patches[old].name, "to_patch": self.terrain.patches[state.patch].name}

    def _reset_touchdown(self, state: HybridState, u: np.ndarray) -> dict:
        foot, u_foot = self._foot_kinematics(state)
        patch = state.patch
        law = self.terrain.patches[patch].law
        normal = self.terrain.normal(float(foot[0]), float(foot[1]), patch)
        frame = ContactFrame.at(foot, normal, patch)
        state.frame = frame
        info = {"patch": self.terrain.patches[patch].name, "foot": foot.tolist(), "foot_velocity": u_foot.tolist()}
        if law.rigid:
            W, apply_impulse = self._delassus(state)
            impact = plastic_impact(W, u_foot, frame.normal, law.mu)
            apply_impulse(impact.impulse)
            info.update(impulse=impact.impulse.tolist(), sliding=impact.sliding, painleve=impact.painleve)
            if impact.sliding:
                state.mode = ContactMode.RIGID_SLIP
                state.s_ref = impact.slip_direction.copy()
            else:
                state.mode = ContactMode.RIGID_STICK
        else:
            u_t = u_foot - (u_foot @ frame.normal) * frame.normal
            speed = float(np.linalg.norm(u_t))
            if speed > 1e-6:
                state.mode = ContactMode.COMPLIANT_SLIP
                state.s_ref = u_t / speed
            else:
                state.mode = ContactMode.COMPLIANT_STICK
            info.update(sliding=speed > 1e-6)
        return info

    def _reset_liftoff(self, state: HybridState, u: np.ndarray) -> dict:
        foot, _ = self._foot_kinematics(state)
        state.mode = ContactMode.FLIGHT
        state.frame = None
        state.patch = self.terrain.patch_index(float(foot[0]), float(foot[1]))
        return {}

    def _reset_slip(self, state: HybridState, u: np.ndarray) -> dict:
        f_c = self._contact_force(state, u)
        n = state.frame.normal
        f_t = f_c - (f_c @ n) * n
        norm = float(np.linalg.norm(f_t))
        # The foot starts to slide against the tangential force it was held with.
        state.s_ref = -f_t / norm if norm > 0 else state.frame.tangents[0].copy()
        state.mode = ContactMode.RIGID_SLIP if state.mode is ContactMode.RIGID_STICK else ContactMode.COMPLIANT_SLIP
        return {"f_c": f_c.tolist()}

    def _reset_stick(self, state: HybridState, u: np.ndarray) -> dict:
        foot, u_foot = self._foot_kinematics(state)
        rigid = state.mode is ContactMode.RIGID_SLIP
        frame = state.frame
        # Re-anchor where the foot stopped (on the contact plane) and remove the
        # residual slip velocity left by the root tolerance (a tiny impulse).
        anchor = foot - ((foot - frame.anchor) @ frame.normal) * frame.normal
        state.frame = ContactFrame(anchor, frame.normal, frame.tangents, frame.patch)
        W, apply_impulse = self._delassus(state)
        if rigid:
            P = -np.linalg.solve(W, u_foot)
        else:
            T = frame.tangents.T  # (3, 2)
            P = -T @ np.linalg.solve(T.T @ W @ T, T.T @ u_foot)
        apply_impulse(P)
        state.mode = ContactMode.RIGID_STICK if rigid else ContactMode.COMPLIANT_STICK
        return {"slip_speed": float(np.linalg.norm(u_foot - (u_foot @ frame.normal) * frame.normal))}


# --------------------------------------------------------------------------- #
# SRB plant
# --------------------------------------------------------------------------- #


def _params_key(params: Params, extra) -> str:
    r = params.robot
    return repr(
        (r.mass, r.gravity, r.inertia.tolist(), r.leg, r.rotors, r.limits, extra)
    )


_FUNCTION_CACHE: dict[str, dict] = {}


class SRBPlant(_ContactResets):
    """SRB plant: rigid trunk (total mass, centroidal inertia), massless leg with hip armature, point foot.

    Parameters
    ----------
    params : the robot (`hopopt.params.load()`); never tuned here.
    terrain : `TerrainField` (the scenario's terrain with its noise drawn).
    joint_spring : optional (stiffness N m/rad, q_rest (3,) rad) passive
        joint spring tau = -k (q - q_rest) inside the continuous dynamics. The
        robot has none (default None); tests use it as a conservative stand-in
        for a controller so that energy conservation can be checked exactly.
    step_scale : multiplies every maximum sub-step (default 1; tests use < 1
        to check convergence).
    spin_friction : the foot pad's torsional friction (default True; see
        `robot.leg.foot_spin_radius`). The SRB plant has no foot link, so the spin
        it resists is the trunk's about the contact normal.
    """

    name = "srb"

    def __init__(
        self, params: Params, terrain: TerrainField, joint_spring=None, step_scale: float = 1.0, spin_friction: bool = True
    ):
        _check_plant_arguments(params, terrain, step_scale)
        self.params = params
        self.terrain = terrain
        self.leg = Leg3RSR(params)
        self.mass = params.robot.mass
        self.gravity = params.robot.gravity
        self.inertia = np.array(params.robot.inertia)
        self.armature = params.robot.leg.motor_armature
        if joint_spring is None:
            self.joint_spring = (0.0, np.zeros(3))
        else:
            k, q_rest = joint_spring
            q_rest = np.asarray(q_rest, dtype=float)
            if not (math.isfinite(k) and k >= 0) or q_rest.shape != (3,):
                raise ValueError("joint_spring must be (stiffness >= 0 N m/rad, q_rest (3,) rad)")
            self.joint_spring = (float(k), q_rest)
        self.step_scale = float(step_scale)
        if not isinstance(spin_friction, bool):
            raise TypeError(f"spin_friction must be a bool (got {type(spin_friction).__name__})")
        self.spin_friction = spin_friction
        self.foot_spin_radius = params.robot.leg.foot_spin_radius  # m, rho_s
        self.srb = SRBModel(params, propeller_drag=True)
        key = _params_key(params, (self.joint_spring[0], self.joint_spring[1].tolist(), spin_friction))
        if key not in _FUNCTION_CACHE:
            _FUNCTION_CACHE[key] = self._build_functions()
        self.functions = _FUNCTION_CACHE[key]
        # One workspace per plant instance.
        self._calls = {mode: BufferedCall(self.functions["compiled"][mode]) for mode in ContactMode}
        self._kinematics = BufferedCall(self.functions["compiled"]["kinematics"])
        self._filled = {mode: [None, None, -1] for mode in ContactMode}  # last (u, frame, patch) copied
        # Per mode: the workspace, the views of its result that `step` returns (x, guards, aux), the
        # last inputs copied, whether the slip direction is an input, whether the patch margins are guards.
        patch_boundaries = len(terrain.patches) > 1
        self._workspaces = {
            mode: (
                call, call.arg, call.res[:NX], call.res[NX : NX + 2], call.res[NX + 2 :], self._filled[mode],
                mode in _SLIP_MODES, mode is ContactMode.FLIGHT and patch_boundaries,
            )
            for mode, call in self._calls.items()
        }  # fmt: skip
        self._sample_x, self._sample = None, None  # the last `state_vector` and the array it views
        self._max_step_compliant = {}
        self._build_events()
        self.zero_input = np.zeros(NU)

    # ------------------------------------------------------------------ #
    # Symbolic model
    # ------------------------------------------------------------------ #

    def _accelerations_sx(self, p, v, R, omega, q, qd, thrust, u, c, mode: ContactMode):
        """Trunk, joint and thrust rates plus (f_c, guards, foot, u_foot, height) for one mode (SX)."""
        tau, thrust_cmd = u[0:3], u[3:6]
        # A force at a body-fixed point (a push): its moment arm turns with the trunk inside the step.
        F_point, r_point = u[12:15], u[15:18]
        F_ext = u[6:9] + F_point
        tau_ext = u[9:12] + ca.cross(R @ r_point, F_point)
        anchor, normal, t1, t2, s_ref = c[0:3], c[3:6], c[6:9], c[9:12], c[12:15]
        mu, stiffness, damping, exponent = c[15], c[16], c[17], c[18]
        patch = c[19 : 19 + PATCH_PARAMS]
        J_m = self.armature
        k_spring, q_rest = self.joint_spring

        p_foot, J, J_dot_qd = self._leg_kinematics(q, qd)
        p_foot_dot = J @ qd
        r_c = R @ p_foot
        foot = p + r_c
        u_foot = v + R @ (ca.cross(omega, p_foot) + p_foot_dot)
        tau_joint = tau - k_spring * (q - ca.DM(q_rest))

        f = ca.SX.sym("f_c", 3)
        tau_body = tau_ext
        if mode is not ContactMode.FLIGHT and self.spin_friction:
            # Torsional (spin) friction of the foot's contact patch about the normal,
            # mu rho_s f_n at most, regularized near zero spin (see robot.leg.foot_spin_radius).
            spin = ca.dot(normal, R @ omega)
            tau_body = tau_ext - self.foot_spin_radius * mu * ca.tanh(spin / SPIN_REGULARIZATION) * ca.dot(normal, f) * normal
        _, v_dot, _, omega_dot = self.srb.dynamics_sx(v, R, omega, f, thrust, r_c, F_ext, tau_body)
        q_ddot = (tau_joint + J.T @ (R.T @ f)) / J_m
        a_foot = v_dot + R @ (
            ca.cross(omega_dot, p_foot) + ca.cross(omega, ca.cross(omega, p_foot)) + 2 * ca.cross(omega, p_foot_dot)
            + J @ q_ddot + J_dot_qd
        )  # fmt: skip
        W = ca.jacobian(a_foot, f)  # Delassus matrix (a_foot is affine in f)
        a_0 = ca.substitute(a_foot, f, ca.DM.zeros(3))
        kp, kd = BAUMGARTE_RATE**2, 2 * BAUMGARTE_RATE
        e = foot - anchor
        one = ca.DM.ones(1)
        if mode is ContactMode.FLIGHT:
            f_c = ca.DM.zeros(3)
            height = foot[2] - patch_height_sx(foot[0], foot[1], patch)
            guards = ca.vertcat(height, one)
        elif mode is ContactMode.RIGID_STICK:
            f_c = ca.solve(W, -kd * u_foot - kp * e - a_0)
            f_n = ca.dot(f_c, normal)
            f_t = f_c - f_n * normal
            height = ca.dot(e, normal)
            guards = ca.vertcat(f_n, mu * f_n - ca.norm_2(f_t))
        elif mode is ContactMode.RIGID_SLIP:
            u_n = ca.dot(u_foot, normal)
            u_t = u_foot - u_n * normal
            s = u_t + SLIP_REGULARIZATION * s_ref
            s = s / ca.norm_2(s)
            direction = normal - mu * s
            f_n = (-kd * u_n - kp * ca.dot(e, normal) - ca.dot(normal, a_0)) / ca.dot(normal, W @ direction)
            f_c = f_n * direction
            height = ca.dot(e, normal)
            guards = ca.vertcat(f_n, ca.dot(u_t, s_ref))
        else:
            d = -ca.dot(e, normal)
            d_dot = -ca.dot(u_foot, normal)
            f_n = hunt_crossley_sx(d, d_dot, stiffness, damping, exponent)
            height = -d
            if mode is ContactMode.COMPLIANT_STICK:
                T = ca.horzcat(t1, t2)
                rhs = -kd * (T.T @ u_foot) - kp * (T.T @ e) - T.T @ (a_0 + W @ (f_n * normal))
                f_t = ca.solve(T.T @ W @ T, rhs)
                f_c = f_n * normal + T @ f_t
                guards = ca.vertcat(d, mu * f_n - ca.norm_2(f_t))
            else:
                u_t = u_foot - ca.dot(u_foot, normal) * normal
                s = u_t + SLIP_REGULARIZATION * s_ref
                s = s / ca.norm_2(s)
                f_c = f_n * (normal - mu * s)
                guards = ca.vertcat(d, ca.dot(u_t, s_ref))
        v_dot, omega_dot, q_ddot = (ca.substitute(expr, f, f_c) for expr in (v_dot, omega_dot, q_ddot))
        thrust_dot = thrust_rate_sx(thrust, thrust_cmd, self.params.robot.rotors.time_constant)
        aux = ca.vertcat(f_c, foot, u_foot, height)
        return (v, v_dot, omega_dot, qd, q_ddot, thrust_dot), guards, aux

    def _step_sx(self, x, u, c, h, mode):
        """RKMK4 step of length h (x packed); returns (x_next, guards(x_next), aux(x_next))."""
        p0, v0 = x[0:3], x[3:6]
        R0 = ca.reshape(x[6:15], 3, 3).T  # row-major packing, CasADi reshapes column-major
        omega0, q0, qd0, thrust0 = x[15:18], x[18:21], x[21:24], x[24:27]

        def rates(p, v, theta, omega, q, qd, thrust):
            R = R0 @ so3.exp_sx(theta)
            (p_dot, v_dot, omega_dot, q_dot, qd_dot, thrust_dot), _, _ = self._accelerations_sx(
                p, v, R, omega, q, qd, thrust, u, c, mode
            )
            c1 = ca.cross(theta, omega)
            theta_dot = omega + 0.5 * c1 + ca.cross(theta, c1) / 12.0  # truncated dexp^-1 (RKMK4)
            return [p_dot, v_dot, theta_dot, omega_dot, q_dot, qd_dot, thrust_dot]

        y0 = [p0, v0, ca.SX.zeros(3), omega0, q0, qd0, thrust0]
        k1 = rates(*y0)
        k2 = rates(*[y + 0.5 * h * k for y, k in zip(y0, k1)])
        k3 = rates(*[y + 0.5 * h * k for y, k in zip(y0, k2)])
        k4 = rates(*[y + h * k for y, k in zip(y0, k3)])
        y1 = [y + h / 6.0 * (a + 2 * b + 2 * cc + d) for y, a, b, cc, d in zip(y0, k1, k2, k3, k4)]
        R1 = R0 @ so3.exp_sx(y1[2])
        R1 = 0.5 * R1 @ (3.0 * ca.SX.eye(3) - R1.T @ R1)  # polar Newton step: no round-off drift off SO(3)
        if mode in (ContactMode.RIGID_STICK, ContactMode.RIGID_SLIP):
            y1[4], y1[5] = self._project_rigid_sx(y1[0], y1[1], R1, y1[3], y1[4], y1[5], c, mode)
        _, guards, aux = self._accelerations_sx(y1[0], y1[1], R1, y1[3], y1[4], y1[5], y1[6], u, c, mode)
        x1 = ca.vertcat(y1[0], y1[1], ca.reshape(R1.T, 9, 1), y1[3], y1[4], y1[5], y1[6])
        return x1, guards, aux

    def _project_rigid_sx(self, p, v, R, omega, q, qd, c, mode):
        """Projection of (q, qd) onto the rigid contact constraint at the end of a step.

        The leg is massless, so its joints are the only coordinates the
        projection moves: stick puts the foot exactly on the anchor
        (closed-form IK) with zero velocity; slip removes the normal offset and
        the normal foot velocity (one Newton step, exact to second order in a
        drift of ~1e-9 m). Baumgarte stabilization inside the step keeps the
        drift that small in the first place.
        """
        anchor, normal = c[0:3], c[3:6]
        if mode is ContactMode.RIGID_STICK:
            q_new, _ = self.leg.ik_sx(R.T @ (anchor - p))
            p_foot, J, _ = self._leg_kinematics(q_new, qd)
            qd_new = ca.solve(J, -R.T @ v - ca.cross(omega, p_foot))
            return q_new, qd_new
        p_foot, J, _ = self._leg_kinematics(q, qd)
        n_body = R.T @ normal
        dq = ca.solve(J, n_body)  # joint motion that moves the foot along the normal
        offset = ca.dot(p + R @ p_foot - anchor, normal)
        q_new = q - offset * dq
        p_foot, J, _ = self._leg_kinematics(q_new, qd)
        u_n = ca.dot(v + R @ (ca.cross(omega, p_foot) + J @ qd), normal)
        return q_new, qd - u_n * ca.solve(J, n_body)

    def _build_functions(self) -> dict:
        qs, qds = ca.SX.sym("q", 3), ca.SX.sym("qd", 3)
        J_s = self.leg.jacobian_sx(qs)
        self._leg_kinematics = ca.Function(
            "srb_plant_leg_kinematics", [qs, qds],
            [self.leg.fk_sx(qs), J_s, ca.jtimes(J_s @ qds, qs, qds)],  # J_dot qd = d(J qd)/dq qd
            ["q", "qd"], ["p_foot", "J", "J_dot_qd"],
        )  # fmt: skip
        z = ca.SX.sym("z", NX + NU + NC + 1)
        x, u, c, h = z[:NX], z[NX : NX + NU], z[NX + NU : NX + NU + NC], z[-1]
        symbolic, fast = {}, {}
        for mode in ContactMode:
            x1, guards, aux = self._step_sx(x, u, c, h, mode)
            name = f"srb_plant_step_{mode.name.lower()}"
            function = ca.Function(name, [z], [ca.densify(ca.vertcat(x1, guards, aux))], ["x_u_c_h"], ["x_next_guards_aux"])
            symbolic[mode] = function
            fast[mode] = compiled(function)
        # Contact kinematics for impacts: foot, u_foot, W (row-major), M^-1 J_c^T (9 x 3 row-major).
        xs = ca.SX.sym("x", NX)
        R = ca.reshape(xs[6:15], 3, 3).T
        v, omega, q, qd = xs[3:6], xs[15:18], xs[18:21], xs[21:24]
        p_foot = self.leg.fk_sx(q)
        J = self.leg.jacobian_sx(q)
        foot = xs[0:3] + R @ p_foot
        u_foot = v + R @ (ca.cross(omega, p_foot) + J @ qd)
        J_c = ca.horzcat(ca.SX.eye(3), -R @ so3.hat_sx(p_foot), R @ J)
        M_inv = ca.diagcat(ca.SX.eye(3) / self.mass, ca.DM(np.linalg.inv(self.inertia)), ca.SX.eye(3) / self.armature)
        MinvJt = M_inv @ J_c.T
        W = J_c @ MinvJt
        _, reach_margin = self.leg.ik_sx(p_foot)
        kin = ca.Function(
            "srb_plant_contact_kinematics",
            [xs],
            [ca.densify(ca.vertcat(foot, u_foot, ca.reshape(ca.densify(W).T, 9, 1), ca.reshape(ca.densify(MinvJt).T, 27, 1), reach_margin))],
            ["x"],
            ["foot_u_W_MinvJt_margin"],
        )
        symbolic["kinematics"] = kin
        fast["kinematics"] = compiled(kin)
        return {"symbolic": symbolic, "compiled": fast}

    # ------------------------------------------------------------------ #
    # State packing
    # ------------------------------------------------------------------ #

    @staticmethod
    def pack(p, v, R, omega, q, qd, thrust) -> np.ndarray:
        return np.concatenate([p, v, np.asarray(R).ravel(), omega, q, qd, thrust]).astype(float)

    @staticmethod
    def pack_input(tau_m, thrust_cmd, F_ext=None, tau_ext=None, F_point=None, r_point=None) -> np.ndarray:
        """u (18,): hip torques, thrust commands, F_ext / tau_ext (W, about the CoM), a force F_point (W) at r_point (B).

        Each given part must have shape (3,) (no broadcasting of scalars).
        """
        u = np.zeros(NU)
        parts = (("tau_m", tau_m), ("thrust_cmd", thrust_cmd), ("F_ext", F_ext), ("tau_ext", tau_ext),
                 ("F_point", F_point), ("r_point", r_point))  # fmt: skip
        for k, (name, part) in enumerate(parts):
            if part is None:
                continue
            if np.shape(part) != (3,):
                raise ValueError(f"{name} must have shape (3,) (got {np.shape(part)})")
            u[3 * k : 3 * k + 3] = part
        return u

    def reset(self, initial: InitialCondition) -> HybridState:
        """Hybrid state at t = 0 from an initial condition; the foot must be above the ground."""
        x = self.pack(initial.p, initial.v, initial.R, initial.omega, initial.q, initial.qd, initial.thrust)
        if x.shape != (NX,) or not np.isfinite(x).all():
            raise ValueError("initial condition must be finite with the documented shapes")
        state = HybridState(x=x, mode=ContactMode.FLIGHT, frame=None, patch=0)
        foot, _ = self._foot_kinematics(state)
        state.patch = self.terrain.patch_index(float(foot[0]), float(foot[1]))
        height = foot[2] - self.terrain.height(float(foot[0]), float(foot[1]), state.patch)
        if height <= 0:
            raise ValueError(f"initial condition: the foot starts {-height:.4g} m below the ground; start in flight")
        return state

    # ------------------------------------------------------------------ #
    # Stepping
    # ------------------------------------------------------------------ #

    def _fill_contact(self, state: HybridState, c: np.ndarray) -> None:
        frame = state.frame
        if frame is None and state.mode is not ContactMode.FLIGHT:
            # Without a frame the contact terms would use a zero anchor and normal, silently.
            raise ValueError(f"state.mode is {state.mode.name} but state.frame is None: contact modes need the frame latched at touchdown")
        if frame is not None:
            c[0:3] = frame.anchor
            c[3:6] = frame.normal
            c[6:9] = frame.tangents[0]
            c[9:12] = frame.tangents[1]
        law = self.terrain.patches[state.patch].law
        c[15] = law.mu
        c[16] = law.stiffness
        c[17] = law.damping
        c[18] = law.exponent
        c[19:] = self.terrain.params[state.patch]

    def step(self, state: HybridState, u: np.ndarray, h: float) -> StepOutput:
        """Advance `state` by h seconds in its mode with inputs u held (state is not modified).

        The returned arrays are views of this plant's workspace, valid until
        its next call. u must not be modified in place between calls (the
        plant keeps track of the last array it copied).
        """
        mode = state.mode
        call, arg, x, guards, aux, filled, slip, patch_guards = self._workspaces[mode]
        arg[:NX] = state.x
        if filled[0] is not u:
            arg[NX : NX + NU] = u
            filled[0] = u
        if filled[1] is not state.frame or filled[2] != state.patch:
            self._fill_contact(state, arg[NX + NU : NX + NU + NC])
            filled[1], filled[2] = state.frame, state.patch
        if slip:
            arg[NX + NU + 12 : NX + NU + 15] = state.s_ref
        arg[-1] = h
        call()  # fills x, guards and aux (views of the workspace)
        if patch_guards:
            guards = np.concatenate([guards[0:1], self._patch_guards(aux[3:6], state.patch)])
        return StepOutput(x=x, guards=guards, aux=aux)

    def accept(self, state: HybridState, out: StepOutput) -> bool:
        """Make a step's end point the current state (copies) and update the slip reference direction.

        Returns False: the state is exactly the step's end point (the integrator may reuse its guards).
        """
        state.x[:] = out.x
        self._update_slip_reference(state, out)
        return False

    def _contact_mobility(self, state: HybridState) -> np.ndarray:
        """The foot's contact mobility W (3, 3) at the nominal stance (foot at l0 below the CoM)."""
        q = self.leg.ik([0.0, 0.0, -self.params.robot.l0])
        x = self.pack(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), q, np.zeros(3), np.zeros(3))
        self._kinematics.arg[:] = x
        res = self._kinematics()
        return res[6:15].reshape(3, 3)

    # ------------------------------------------------------------------ #
    # Kinematics for resets and logging
    # ------------------------------------------------------------------ #

    def _foot_kinematics(self, state: HybridState):
        self._kinematics.arg[:] = state.x
        res = self._kinematics()
        return res[0:3].copy(), res[3:6].copy()

    def _delassus(self, state: HybridState):
        self._kinematics.arg[:] = state.x
        res = self._kinematics()
        W = res[6:15].reshape(3, 3).copy()
        MinvJt = res[15:42].reshape(9, 3).copy()
        x = state.x

        def apply_impulse(P):
            dnu = MinvJt @ P
            x[3:6] += dnu[0:3]
            x[15:18] += dnu[3:6]
            x[21:24] += dnu[6:9]

        return W, apply_impulse

    def _contact_force(self, state: HybridState, u: np.ndarray) -> np.ndarray:
        return self.step(state, u, 0.0).aux[0:3].copy()

    def true_state(self, state: HybridState, u: np.ndarray | None = None) -> TrueState:
        """The hidden true state; f_c is the contact force with inputs u (zero inputs if None)."""
        aux = self.step(state, self.zero_input if u is None else u, 0.0).aux
        x = state.x
        R = x[6:15].reshape(3, 3).copy()
        foot = aux[3:6].copy()
        return TrueState(
            p=x[0:3].copy(), v=x[3:6].copy(), R=R, omega=x[15:18].copy(), q=x[18:21].copy(),
            qd=x[21:24].copy(), thrust=x[24:27].copy(), p_foot=R.T @ (foot - x[0:3]), foot=foot,
            foot_velocity=aux[6:9].copy(), f_c=aux[0:3].copy(), mode=state.mode,
        )  # fmt: skip

    def mechanical_energy(self, state: HybridState) -> float:
        """Kinetic + gravitational + joint-spring + compliant-contact energy (J); rotor work is not included."""
        x = state.x
        v, omega, q, qd = x[3:6], x[15:18], x[18:21], x[21:24]
        energy = 0.5 * self.mass * v @ v + 0.5 * omega @ self.inertia @ omega + 0.5 * self.armature * qd @ qd
        energy += self.mass * self.gravity * x[2]
        k, q_rest = self.joint_spring
        energy += 0.5 * k * float((q - q_rest) @ (q - q_rest))
        if state.mode in (ContactMode.COMPLIANT_STICK, ContactMode.COMPLIANT_SLIP):
            law = self.terrain.patches[state.patch].law
            foot, _ = self._foot_kinematics(state)
            d = max(0.0, float((state.frame.anchor - foot) @ state.frame.normal))
            energy += law.stiffness * d ** (law.exponent + 1) / (law.exponent + 1)
        return float(energy)

    def check(self, state: HybridState) -> str | None:
        """Why the state is outside the plant's domain (non-finite, leg outside its workspace), or None."""
        x = state.x
        if not np.isfinite(x).all():
            return "plant: non-finite state"
        self._kinematics.arg[:] = x
        if self._kinematics()[42] < 0:
            return "plant: the foot left the 3-RSR workspace"
        return None

    # ------------------------------------------------------------------ #
    # Logging
    # ------------------------------------------------------------------ #

    log_size = NX

    def state_vector(self, state: HybridState) -> "KinematicSample":
        """Views of the sampled rigid-body and joint state (what the sensors see).

        The views follow `state.x` as it advances (it is updated in place), so
        the sample of the last state is reused while its array is the same.
        """
        x = state.x
        if self._sample_x is not x:
            self._sample_x = x
            self._sample = KinematicSample(x[0:3], x[3:6], x[6:15].reshape(3, 3), x[15:18], x[18:21], x[21:24])
        return self._sample

    def log_vector(self, state: HybridState) -> np.ndarray:
        return state.x

    def log_signals(self, x: np.ndarray, aux: np.ndarray) -> dict[str, np.ndarray]:
        """Named true-state signals from the per-tick log rows (x: (N, 27), aux: (N, 10))."""
        return _state_signals(
            p=x[:, 0:3], v=x[:, 3:6], R=x[:, 6:15].reshape(-1, 3, 3), omega=x[:, 15:18], q=x[:, 18:21],
            qd=x[:, 21:24], thrust=x[:, 24:27], aux=aux,
        )  # fmt: skip


@dataclass(frozen=True)
class KinematicSample:
    """Sampled true state as the sensors see it: p, v (W), R, omega (B), q, qd."""

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    q: np.ndarray
    qd: np.ndarray


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for two 3-vectors (np.cross costs ~30 us per call on small arrays)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _state_signals(p, v, R, omega, q, qd, thrust, aux) -> dict[str, np.ndarray]:
    """The true-state signal set both plants log (arrays with the tick as first axis)."""
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = np.arcsin(np.clip(-R[:, 2, 0], -1, 1))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    foot = aux[:, 3:6]
    p_foot = np.einsum("nji,nj->ni", R, foot - p)  # R^T (foot - p)
    return {
        "p": p, "p_x": p[:, 0], "p_y": p[:, 1], "p_z": p[:, 2],
        "v": v, "v_x": v[:, 0], "v_y": v[:, 1], "v_z": v[:, 2],
        "R": R, "roll": roll, "pitch": pitch, "yaw": yaw, "rpy": np.stack([roll, pitch, yaw], axis=1),
        "omega": omega, "q": q, "qd": qd, "thrust": thrust,
        "f_c": aux[:, 0:3], "f_x": aux[:, 0], "f_y": aux[:, 1], "f_z": aux[:, 2],
        "foot": foot, "foot_velocity": aux[:, 6:9], "p_foot": p_foot,
        "leg_length": np.linalg.norm(p_foot, axis=1), "foot_clearance": aux[:, 9],
    }  # fmt: skip


def make_plant(kind: str, params: Params, terrain: TerrainField, **options):
    """Build the plant named `kind` ("srb" or "multibody")."""
    if kind == "srb":
        return SRBPlant(params, terrain, **options)
    if kind == "multibody":
        return MultibodyPlant(params, terrain, **options)
    raise ValueError(f"plant must be 'srb' or 'multibody' (got {kind!r})")


# The multibody plant lives in its own module (it imports the shared pieces above).
from hopopt.sim.multibody_plant import MultibodyPlant  # noqa: E402
