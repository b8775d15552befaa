"""Derivatives of the SRB plant's hybrid flow: step-map Jacobians, reset Jacobians and saltation matrices.

The linearization of a hybrid flow across an event (guard g(x) = 0 crossed
at t*, flow f- before and f+ after in the new mode, reset x+ = R(x-)) is the
saltation matrix

    S = dR/dx + (f+ - dR/dx f-) (dg/dx) / (dg/dx f-)          (`saltation_matrix`)

(the standard form, e.g. Hiskens and Pai, IEEE TCAS-I 47(2), 2000; the paper
does not linearize the orbit). Everything here is for the SRB plant
(`hopopt.sim.plant.SRBPlant`) in the modes the hopping orbit visits, flight
and rigid stick (`SUPPORTED_MODES`), with its touchdown (plastic impact into
stick) and liftoff (stick into flight) events; slip, stick-after-slip, the
compliant modes, patch boundaries and the Zeno guard raise
`UnsupportedHybridEvent`. Every derivative is CasADi's, of the plant's own
SX expressions (`SRBPlant._accelerations_sx`, `_project_rigid_sx`, the
`srb_plant_contact_kinematics` Function); none is a finite difference.

Extended state. In contact the dynamics depend on the anchor a (3,) m (W),
the foot position latched at touchdown (`ContactFrame.anchor`): the stick
mode's Baumgarte term and its end-of-step projection hold the foot there. So
the state whose derivatives are tracked is X = (x (27,), a (3,)) (`N_EXT`,
x in `SRBPlant.pack` order, R row-major); a is constant inside a mode, set
to the foot position by the touchdown reset and unused in flight.

Step-map Jacobian (`PlantDerivatives.step_jacobian`). The plant advances a
mode with one RKMK4 step of length h (`SRBPlant._step_sx`): four stages of
the rates k_i = F(Y_i; R0, u, c), Y = (p, v, theta, omega, q, qd, thrust)
with R = R0 exp(theta), then a final map (R1 = R0 exp(theta_1), one polar
Newton step, the rigid-contact projection, the guards and the auxiliary
outputs at the end point). The derivative of (x_next, guards, aux) with
respect to w = (x (27), u[0:6] = (tau_m, thrust_cmd), a (3), h) is chained
stage by stage: the Jacobian of each stage (21 x 39) and of the final map
(29 x 39) are CasADi's; the RK combination is a handful of sparse matrix
products in one MX Function around them, compiled to C (one call per
sub-step, 75 us in flight and 150 us in stick). That is the exact derivative of the plant's step
(the same expressions in the same order; tested against `ca.jacobian` of the
plant's own step Function to 1e-12) at about a third of the operations of
differentiating the whole step at once (415 k against ~130 k SX operations in
stick), and it compiles in seconds instead of minutes.

A held interval (`interval_jacobian`: one control tick, u held) is replayed
sub-step by sub-step as `HybridIntegrator.advance` took them (`max_step`,
the recorded event times), carrying the tangent d(X now)/d(X(t0), u):

* a sub-step of fixed length: its Jacobian;
* a sub-step ending on an event: its length s* solves g(step(x, u, s)) = 0,
  so ds* = -(dg/dw dw) / (dg/ds); then the reset's Jacobian;
* the tick's last sub-step ends at the fixed t1, so its length moves by
  -dt_event of an earlier event in the tick.

Together that is the saltation matrix of the discrete flow (the classic S
with f+ taken where the tick's last sub-step ends instead of at the event;
the two differ by the RK4 step's commutation error). An event fired at t0
because the new input violates its guard at once (the liftoff when the HFA
switches to flight) keeps its time: only its reset. The section crossing
(v_z = 0) is an event without reset: dx = (I - f dv_z / (dv_z f)) Phi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.models import so3
from hopopt.compiled import BufferedCall, compiled
from hopopt.sim.contact import ContactMode
from hopopt.sim.plant import NC, NU, NX, HybridState, SRBPlant

__all__ = [
    "N_EXT", "N_W", "SUPPORTED_MODES", "SUPPORTED_EVENTS", "UnsupportedHybridEvent", "saltation_matrix",
    "StepJacobian", "ResetJacobian", "Saltation", "PlantDerivatives", "plant_derivatives", "contact_vector",
    "event_saltation", "GuardMargin", "IntervalJacobian", "interval_jacobian",
]  # fmt: skip

N_EXT = NX + 3  # extended state X = (x, anchor)
N_Y = 21  # RK stage variables (p, v, theta, omega, q, qd, thrust)
N_STAGE_IN = N_Y + 9 + 6 + 3  # differentiated stage inputs: Y, R0 (row-major), u[0:6], anchor
N_OUT = NX + 2 + 10  # x_next, guards (2), aux (f_c, foot, foot velocity, height)
N_DIFF = NX + 2  # the rows that are differentiated: x_next and the guards (aux is reported, not differentiated)
# Columns of a step Jacobian: w = (x 0:27, u[0:6] 27:33, anchor 33:36, h 36).
N_W = NX + 6 + 3 + 1
W_U, W_A, W_H = slice(NX, NX + 6), slice(NX + 6, NX + 9), NX + 9
SUPPORTED_MODES = (ContactMode.FLIGHT, ContactMode.RIGID_STICK)
SUPPORTED_EVENTS = ("touchdown", "liftoff")


class UnsupportedHybridEvent(ValueError):
    """An event, reset or contact mode that these derivatives do not cover (slip, stick, compliant, patch, zeno)."""


def saltation_matrix(dR_dx, f_minus, f_plus, dg_dx) -> np.ndarray:
    """S = dR/dx + (f+ - dR/dx f-) (dg/dx) / (dg/dx f-): the first-order map of a deviation across an event.

    dR_dx (n, n): Jacobian of the reset at x-; f_minus (n,), f_plus (n,):
    the flows just before (old mode, at x-) and just after (new mode, at
    x+ = R(x-)); dg_dx (n,): gradient of the guard at x-. Maps a deviation
    dx- taken at the nominal event time to the deviation dx+ at that time.
    Raises ValueError for bad shapes or a grazing crossing (dg/dx f- = 0).
    """
    dR = np.asarray(dR_dx, dtype=float)
    fm, fp, dg = (np.asarray(a, dtype=float).reshape(-1) for a in (f_minus, f_plus, dg_dx))
    n = fm.shape[0]
    if dR.shape != (n, n) or fp.shape != (n,) or dg.shape != (n,):
        raise ValueError(f"saltation_matrix: dR_dx must be ({n}, {n}) and f_plus, dg_dx ({n},) (got {dR.shape}, {fp.shape}, {dg.shape})")
    if not (np.isfinite(dR).all() and np.isfinite(fm).all() and np.isfinite(fp).all() and np.isfinite(dg).all()):
        raise ValueError("saltation_matrix: the arguments must be finite")
    rate = float(dg @ fm)
    if not math.isfinite(rate) or abs(rate) <= 1e-12 * max(1e-300, float(np.linalg.norm(dg) * np.linalg.norm(fm))):
        raise ValueError(f"saltation_matrix: the flow grazes the guard (dg/dx f- = {rate:.3e}); the event time is not differentiable")
    return dR + np.outer(fp - dR @ fm, dg) / rate


@dataclass(frozen=True)
class StepJacobian:
    """One plant step x_next = step(x, u, c, h) and its derivatives.

    x_next (27,), guards (2,), aux (10,) as `SRBPlant.step`; d_dw (29, 37):
    derivative of (x_next, guards) (rows 0:27, 27:29) with respect to w = (x (27), tau_m
    (3) N m, thrust_cmd (3) N, anchor (3) m, h (s)) (`N_W`, slices `W_U`,
    `W_A`, column `W_H`); the other inputs (external wrenches, the contact
    normal and law, terrain) are held.
    """

    x_next: np.ndarray
    guards: np.ndarray
    aux: np.ndarray
    d_dw: np.ndarray

    @property
    def d_dx(self) -> np.ndarray:
        return self.d_dw[:, :NX]

    @property
    def d_du(self) -> np.ndarray:
        return self.d_dw[:, W_U]

    @property
    def d_da(self) -> np.ndarray:
        return self.d_dw[:, W_A]

    @property
    def d_dh(self) -> np.ndarray:
        return self.d_dw[:, W_H]


@dataclass(frozen=True)
class ResetJacobian:
    """An event's reset X+ = R(X-) on the extended state (x, anchor) and its Jacobian.

    name: the event; x_plus (27,); anchor (3,) m (W) after the event (the
    touchdown point; unchanged, and unused, after liftoff); matrix (30, 30)
    dX+/dX-; impulse (3,) N s, W (touchdown: the plastic impact's stick
    impulse; zeros otherwise); stick_margin (N s): mu P_n - |P_t| of that
    impulse (> 0: inside the friction cone; inf for liftoff).
    """

    name: str
    x_plus: np.ndarray
    anchor: np.ndarray
    matrix: np.ndarray
    impulse: np.ndarray
    stick_margin: float


@dataclass(frozen=True)
class Saltation:
    """The saltation matrix of one event of the SRB plant, with its pieces (extended state, 30 entries each).

    matrix (30, 30): S (`saltation_matrix`); reset (30, 30): dR/dX;
    f_minus, f_plus (30,): the mode's vector fields before and after (the
    anchor's rate is zero); guard_gradient (30,): dg/dX at X-; time_gradient
    (30,): dt*/dX- = -dg / (dg f-), the event time's sensitivity (s per unit of X).
    """

    name: str
    matrix: np.ndarray
    reset: np.ndarray
    f_minus: np.ndarray
    f_plus: np.ndarray
    guard_gradient: np.ndarray
    time_gradient: np.ndarray


def contact_vector(plant: SRBPlant, state: HybridState) -> np.ndarray:
    """The contact parameters c (NC,) the plant's step uses in `state` (anchor, normal, tangents, law, patch)."""
    c = np.zeros(NC)
    plant._fill_contact(state, c)  # the plant's own packing, so the derivatives see exactly its inputs
    if state.mode in (ContactMode.RIGID_SLIP, ContactMode.COMPLIANT_SLIP):
        c[12:15] = state.s_ref
    return c


# --------------------------------------------------------------------------- #
# Symbolic pieces (built once per parameter set)
# --------------------------------------------------------------------------- #


def _symbolic_plant(plant: SRBPlant) -> SRBPlant:
    """A private SRBPlant of the same parameters whose SX builders can be called.

    `SRBPlant` creates its leg-kinematics Function (`_leg_kinematics`, used by
    `_accelerations_sx`) only on the instance that fills its Function cache;
    on this private copy it is rebuilt by the plant's own recipe when missing.
    """
    twin = SRBPlant(plant.params, plant.terrain, joint_spring=(plant.joint_spring[0], plant.joint_spring[1]),
                    step_scale=plant.step_scale, spin_friction=plant.spin_friction)  # fmt: skip
    if not hasattr(twin, "_leg_kinematics"):
        qs, qds = ca.SX.sym("q", 3), ca.SX.sym("qd", 3)
        J_s = twin.leg.jacobian_sx(qs)
        twin._leg_kinematics = ca.Function(
            "srb_plant_leg_kinematics", [qs, qds], [twin.leg.fk_sx(qs), J_s, ca.jtimes(J_s @ qds, qs, qds)],
            ["q", "qd"], ["p_foot", "J", "J_dot_qd"],
        )  # fmt: skip
    return twin


def _rowmajor(J) -> ca.SX:
    return ca.vec(ca.densify(J).T)


def _stage_function(twin: SRBPlant, mode: ContactMode) -> ca.Function:
    """[Y, R0, u, c] -> [k (21), dk/d(Y, R0, u[0:6], anchor) (21 x 39, row-major)]: one RKMK4 stage."""
    Y, R0v, u, c = ca.SX.sym("Y", N_Y), ca.SX.sym("R0", 9), ca.SX.sym("u", NU), ca.SX.sym("c", NC)
    R0 = ca.reshape(R0v, 3, 3).T
    p, v, theta, omega, q, qd, thrust = (Y[3 * i : 3 * i + 3] for i in range(7))
    R = R0 @ so3.exp_sx(theta)
    (p_dot, v_dot, omega_dot, q_dot, qd_dot, thrust_dot), _, _ = twin._accelerations_sx(p, v, R, omega, q, qd, thrust, u, c, mode)
    c1 = ca.cross(theta, omega)
    theta_dot = omega + 0.5 * c1 + ca.cross(theta, c1) / 12.0  # as SRBPlant._step_sx (truncated dexp^-1)
    k = ca.vertcat(p_dot, v_dot, theta_dot, omega_dot, q_dot, qd_dot, thrust_dot)
    wrt = ca.vertcat(Y, R0v, u[0:6], c[0:3])
    z = ca.vertcat(Y, R0v, u, c)
    return ca.Function(f"srb_sens_stage_{mode.name.lower()}", [z], [ca.densify(ca.vertcat(k, _rowmajor(ca.jacobian(k, wrt))))],
                       ["Y_R0_u_c"], ["k_dk"])  # fmt: skip


def _final_function(twin: SRBPlant, mode: ContactMode) -> ca.Function:
    """[Y1, R0, u, c] -> [x_next, guards, aux (39), d(x_next, guards)/d(Y1, R0, u[0:6], anchor) (29 x 39, row-major)]."""
    Y, R0v, u, c = ca.SX.sym("Y", N_Y), ca.SX.sym("R0", 9), ca.SX.sym("u", NU), ca.SX.sym("c", NC)
    R0 = ca.reshape(R0v, 3, 3).T
    y1 = [Y[3 * i : 3 * i + 3] for i in range(7)]
    R1 = R0 @ so3.exp_sx(y1[2])
    R1 = 0.5 * R1 @ (3.0 * ca.SX.eye(3) - R1.T @ R1)  # as SRBPlant._step_sx
    if mode in (ContactMode.RIGID_STICK, ContactMode.RIGID_SLIP):
        y1[4], y1[5] = twin._project_rigid_sx(y1[0], y1[1], R1, y1[3], y1[4], y1[5], c, mode)
    _, guards, aux = twin._accelerations_sx(y1[0], y1[1], R1, y1[3], y1[4], y1[5], y1[6], u, c, mode)
    out = ca.vertcat(y1[0], y1[1], ca.reshape(R1.T, 9, 1), y1[3], y1[4], y1[5], y1[6], guards, aux)
    wrt = ca.vertcat(Y, R0v, u[0:6], c[0:3])
    z = ca.vertcat(Y, R0v, u, c)
    return ca.Function(f"srb_sens_final_{mode.name.lower()}", [z], [ca.densify(ca.vertcat(out, _rowmajor(ca.jacobian(out[:N_DIFF], wrt))))],
                       ["Y1_R0_u_c"], ["out_dout"])  # fmt: skip


def _step_jacobian_function(stage: ca.Function, final: ca.Function, mode: ContactMode) -> ca.Function:
    """[x, u, c, h] -> [x_next, guards, aux (39), d(x_next, guards)/dw (29 x 37, row-major)]: RKMK4 over the stage Jacobians.

    An MX graph calling `stage` four times and `final` once (each generated
    once in the C code): Y_i = Y0 + a_i h k_i-1, k_i = F(Y_i), Y1 = Y0 +
    h/6 (k1 + 2 k2 + 2 k3 + k4), with dY_i/dw = E + a_i h dk_i-1 + a_i k_i-1 e_h
    and dk_i = K_i [dY_i; B] (B selects R0, u[0:6], anchor out of w).
    """
    z = ca.MX.sym("x_u_c_h", NX + NU + NC + 1)
    x, u, c, h = z[:NX], z[NX : NX + NU], z[NX + NU : NX + NU + NC], z[-1]
    E = np.zeros((N_Y, N_W))
    for r, col in zip(list(range(0, 6)) + list(range(9, 21)), list(range(0, 6)) + list(range(15, 27))):
        E[r, col] = 1.0
    B = np.zeros((N_STAGE_IN - N_Y, N_W))  # rows: R0 (9), u[0:6], anchor (3) of w
    for r, col in enumerate(list(range(6, 15)) + list(range(NX, NX + 9))):
        B[r, col] = 1.0
    e_h = np.zeros((1, N_W))
    e_h[0, W_H] = 1.0
    E, B, e_h = (ca.sparsify(ca.DM(a)) for a in (E, B, e_h))  # structural zeros: sparse products in the C code
    tail = ca.vertcat(x[6:15], u, c)
    Y0 = ca.vertcat(x[0:6], ca.MX.zeros(3), x[15:27])
    ks, dks = [], []
    for fraction in (0.0, 0.5, 0.5, 1.0):
        Y, dY = Y0, E
        if ks:
            Y = Y0 + (fraction * h) * ks[-1]
            dY = E + (fraction * h) * dks[-1] + fraction * ca.mtimes(ks[-1], e_h)
        res = stage(ca.vertcat(Y, tail))
        K = ca.reshape(res[N_Y:], N_STAGE_IN, N_Y).T
        ks.append(res[:N_Y])
        dks.append(ca.mtimes(K, ca.vertcat(dY, B)))
    k_sum = ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3]
    Y1 = Y0 + h / 6.0 * k_sum
    dY1 = E + (h / 6.0) * (dks[0] + 2 * dks[1] + 2 * dks[2] + dks[3]) + ca.mtimes(k_sum / 6.0, e_h)
    res = final(ca.vertcat(Y1, tail))
    F = ca.reshape(res[N_OUT:], N_STAGE_IN, N_DIFF).T
    D = ca.mtimes(F, ca.vertcat(dY1, B))
    out = ca.vertcat(res[:N_OUT], ca.vec(D.T))
    return ca.Function(f"srb_sens_step_{mode.name.lower()}", [z], [ca.densify(out)], ["x_u_c_h"], ["out_jacobian"])


def _touchdown_function(twin: SRBPlant) -> ca.Function:
    """x -> [x+ (27), foot (3), P (3), dx+/dx (27 x 27), dfoot/dx (3 x 27)]: the plastic impact's stick branch.

    P = -W^-1 u_foot (`plastic_impact` when inside the cone), applied as
    `SRBPlant._delassus` does (twist and joint rates += M^-1 J_c^T P), with
    W, M^-1 J_c^T, foot and u_foot from the plant's `srb_plant_contact_kinematics`.
    """
    x = ca.SX.sym("x", NX)
    kin = twin.functions["symbolic"]["kinematics"](x)
    foot, u_foot = kin[0:3], kin[3:6]
    W = ca.reshape(kin[6:15], 3, 3).T
    MinvJt = ca.reshape(kin[15:42], 3, 9).T
    P = -ca.solve(W, u_foot)
    dnu = MinvJt @ P
    x_plus = ca.vertcat(x[0:3], x[3:6] + dnu[0:3], x[6:15], x[15:18] + dnu[3:6], x[18:21], x[21:24] + dnu[6:9], x[24:27])
    out = ca.vertcat(x_plus, foot, P, _rowmajor(ca.jacobian(x_plus, x)), _rowmajor(ca.jacobian(foot, x)))
    return ca.Function("srb_sens_touchdown", [x], [ca.densify(out)], ["x"], ["reset"])


_CACHE: dict[int, tuple[object, dict]] = {}


def _functions_for(plant: SRBPlant) -> dict:
    """The compiled Functions for the plant's parameter set (built on first use, per mode on first use of the mode)."""
    key = id(plant.functions)  # SRBPlant shares one Function dict per parameter set
    hit = _CACHE.get(key)
    if hit is None or hit[0] is not plant.functions:
        hit = (plant.functions, {"twin": None})
        _CACHE[key] = hit
    return hit[1]


# --------------------------------------------------------------------------- #
# Evaluation
# --------------------------------------------------------------------------- #


class PlantDerivatives:
    """Step, reset and saltation derivatives of one SRB plant (owns its evaluation buffers).

    Built by `plant_derivatives(plant)`; the compiled Functions behind it are
    shared by every instance of the same parameter set (built once, C
    compiled through `hopopt.compiled`, cached on disk).
    """

    def __init__(self, plant: SRBPlant):
        if not isinstance(plant, SRBPlant):
            raise TypeError(f"plant must be an SRBPlant: the derivatives are of its SX model (got {type(plant).__name__})")
        self.plant = plant
        self._shared = _functions_for(plant)
        self._calls: dict[ContactMode, BufferedCall] = {}
        self._touchdown: BufferedCall | None = None

    def _twin(self) -> SRBPlant:
        if self._shared["twin"] is None:
            self._shared["twin"] = _symbolic_plant(self.plant)
        return self._shared["twin"]

    def _mode_call(self, mode: ContactMode) -> BufferedCall:
        call = self._calls.get(mode)
        if call is not None:
            return call
        if mode not in SUPPORTED_MODES:
            raise UnsupportedHybridEvent(f"contact mode {mode.name} is not covered by the analytic derivatives "
                                         f"(supported: {', '.join(m.name for m in SUPPORTED_MODES)})")  # fmt: skip
        if mode not in self._shared:
            twin = self._twin()
            self._shared[mode] = compiled(_step_jacobian_function(_stage_function(twin, mode), _final_function(twin, mode), mode))
        call = BufferedCall(self._shared[mode])
        self._calls[mode] = call
        return call

    def prepare(self, modes=SUPPORTED_MODES) -> None:
        """Build (and compile) the Functions of `modes` and of the touchdown reset now rather than on first use."""
        for mode in modes:
            self._mode_call(mode)
        self._touchdown_call()

    def step_jacobian(self, x, u, c, h: float, mode: ContactMode) -> StepJacobian:
        """`StepJacobian` of the plant's step of length h (s) from x (27,) in `mode`, inputs u (18,), contact c (NC,)."""
        call = self._mode_call(mode)
        arg = call.arg
        arg[:NX] = x
        arg[NX : NX + NU] = u
        arg[NX + NU : NX + NU + NC] = c
        arg[-1] = h
        res = call()
        out = res[:N_OUT].copy()
        return StepJacobian(x_next=out[:NX], guards=out[NX : NX + 2], aux=out[NX + 2 :], d_dw=res[N_OUT:].reshape(N_DIFF, N_W).copy())

    def vector_field(self, x, u, c, mode: ContactMode) -> np.ndarray:
        """The mode's flow at x on the extended state (30,): d step(x, u, c, h) / dh at h = 0 (anchor rate 0)."""
        f = np.zeros(N_EXT)
        f[:NX] = self.step_jacobian(x, u, c, 0.0, mode).d_dh[:NX]
        return f

    def guard_gradient(self, x, u, c, mode: ContactMode, index: int) -> np.ndarray:
        """d guard_index / dX (30,) at x in `mode` (the guard of the plant's step output, at h = 0)."""
        D = self.step_jacobian(x, u, c, 0.0, mode).d_dw
        g = np.zeros(N_EXT)
        g[:NX] = D[NX + index, :NX]
        g[NX:] = D[NX + index, W_A]
        return g

    def _touchdown_call(self) -> BufferedCall:
        if self._touchdown is None:
            if "touchdown" not in self._shared:
                self._shared["touchdown"] = compiled(_touchdown_function(self._twin()))
            self._touchdown = BufferedCall(self._shared["touchdown"])
        return self._touchdown

    def reset_jacobian(self, name: str, x, normal=(0.0, 0.0, 1.0), mu: float = math.inf) -> ResetJacobian:
        """`ResetJacobian` of event `name` ("touchdown" into rigid stick, "liftoff") at the pre-event state x (27,).

        normal (3,) and mu: the contact's (touchdown: to report the impulse's
        friction-cone margin). Raises `UnsupportedHybridEvent` for other events.
        """
        x = np.asarray(x, dtype=float)
        if name == "liftoff":
            return ResetJacobian(name, x.copy(), np.zeros(3), np.eye(N_EXT), np.zeros(3), math.inf)
        if name != "touchdown":
            raise UnsupportedHybridEvent(f"event {name!r} is not covered by the analytic derivatives (supported: {', '.join(SUPPORTED_EVENTS)})")
        call = self._touchdown_call()
        call.arg[:] = x
        res = call()
        x_plus, foot, P = res[0:NX].copy(), res[NX : NX + 3].copy(), res[NX + 3 : NX + 6].copy()
        matrix = np.zeros((N_EXT, N_EXT))
        matrix[:NX, :NX] = res[NX + 6 : NX + 6 + NX * NX].reshape(NX, NX)
        matrix[NX:, :NX] = res[NX + 6 + NX * NX :].reshape(3, NX)
        n = np.asarray(normal, dtype=float)
        P_n = float(P @ n)
        margin = mu * P_n - float(np.linalg.norm(P - P_n * n)) if math.isfinite(mu) else math.inf
        return ResetJacobian(name, x_plus, foot, matrix, P, margin)


def plant_derivatives(plant: SRBPlant) -> PlantDerivatives:
    """A `PlantDerivatives` for `plant` (its own buffers; the compiled Functions are shared per parameter set)."""
    return PlantDerivatives(plant)


def event_saltation(derivatives: PlantDerivatives, state: HybridState, u, name: str) -> Saltation:
    """The saltation matrix of event `name` fired from `state` (on its guard, just before the event) under inputs u (18,).

    The post-event state comes from the plant's own reset (`Event.reset` on a
    copy), its Jacobian from `PlantDerivatives.reset_jacobian` (the two are
    checked to agree to 1e-9); f- is the old mode's flow at x-, f+ the new
    mode's at x+, the guard that of the old mode's event `name`.
    """
    plant = derivatives.plant
    events = {ev.name: ev for ev in plant.events(state.mode, state)}
    if name not in events or name not in SUPPORTED_EVENTS:
        raise UnsupportedHybridEvent(f"event {name!r} of mode {state.mode.name} is not covered (supported: {', '.join(SUPPORTED_EVENTS)})")
    u = np.asarray(u, dtype=float)
    c_minus = contact_vector(plant, state)
    after = state.copy()
    info = events[name].reset(after, u)
    if isinstance(info, dict) and (info.get("sliding") or info.get("painleve")):
        raise UnsupportedHybridEvent(f"{name}: a sliding (or Painleve) impact is not covered; only the stick impact is")
    law = plant.terrain.patches[state.patch].law
    normal = after.frame.normal if after.frame is not None else np.array([0.0, 0.0, 1.0])
    reset = derivatives.reset_jacobian(name, state.x, normal=normal, mu=law.mu)
    if np.max(np.abs(reset.x_plus - after.x)) > 1e-9:
        raise RuntimeError(f"{name}: the CasADi reset disagrees with the plant's ({np.max(np.abs(reset.x_plus - after.x)):.2e})")
    f_minus = derivatives.vector_field(state.x, u, c_minus, state.mode)
    f_plus = derivatives.vector_field(after.x, u, contact_vector(plant, after), after.mode)
    dg = derivatives.guard_gradient(state.x, u, c_minus, state.mode, events[name].index)
    S = saltation_matrix(reset.matrix, f_minus, f_plus, dg)
    return Saltation(name, S, reset.matrix, f_minus, f_plus, dg, -dg / float(dg @ f_minus))


# --------------------------------------------------------------------------- #
# A held interval (one control tick) with its events
# --------------------------------------------------------------------------- #

N_T = N_EXT + 6  # tangent directions of an interval: X at its start (30) and the held u[0:6]


@dataclass(frozen=True)
class GuardMargin:
    """A guard value the interval's derivative relies on keeping its sign (stick-mode guards, events fired at t0).

    where: what it is; value: the guard (its unit); gradient (36,): d value
    / d(X at t0, u[0:6]).
    """

    where: str
    value: float
    gradient: np.ndarray


@dataclass(frozen=True)
class IntervalJacobian:
    """The plant's flow over one held interval [t0, t1] (a control tick), replayed as the integrator stepped it.

    d_dX (30, 30) and d_du (30, 6): derivatives of X(t1) (or of X at the
    section crossing) with respect to X(t0) and the held (tau_m, thrust_cmd);
    events: ((name, "located" | "at start"), ...); margins: `GuardMargin`s;
    n_substeps; replay_error: max |reset value - the plant's reset| (1e-12 expected).
    """

    d_dX: np.ndarray
    d_du: np.ndarray
    events: tuple
    margins: tuple
    n_substeps: int
    replay_error: float


class _Interval:
    """The tangent T = d(X now)/d(X(t0), u) (30, 36) carried across one interval's sub-steps and events."""

    def __init__(self, derivatives: PlantDerivatives, state: HybridState, u):
        self.d, self.plant, self.state, self.u = derivatives, derivatives.plant, state, u
        self.T = np.zeros((N_EXT, N_T))
        self.T[:, :N_EXT] = np.eye(N_EXT)
        self.tau = np.zeros(N_T)  # d(current time)/d(X(t0), u): nonzero after a located event
        self.W = np.zeros((W_H, N_T))  # d(x, u[0:6], anchor)/d(X(t0), u)
        self.W[NX : NX + 6, N_EXT:] = np.eye(6)
        self.c = contact_vector(self.plant, state)
        self.events, self.margins, self.n_substeps, self.replay_error = [], [], 0, 0.0

    def sub_step(self, h: float, dh: str, row: int | None = None) -> None:
        """One sub-step of length h: dh "fixed", "end" (ends at the fixed t1: dh = -tau) or "guard" (ends on guard `row`)."""
        state = self.state
        sj = self.d.step_jacobian(state.x, self.u, self.c, h, state.mode)
        self.n_substeps += 1
        W = self.W
        W[:NX], W[NX + 6 :] = self.T[:NX], self.T[NX:]
        base = sj.d_dw[:, :W_H] @ W
        if dh == "end":
            base -= np.outer(sj.d_dh, self.tau)
            self.tau = np.zeros(N_T)
        elif dh == "guard":
            rate = float(sj.d_dh[row])
            if abs(rate) < 1e-9 * max(1.0, float(np.max(np.abs(base[row])))):
                raise UnsupportedHybridEvent("a grazing event (the flow is tangent to the guard): its time is not differentiable")
            ds = -base[row] / rate
            base += np.outer(sj.d_dh, ds)
            self.tau = self.tau + ds
        if state.mode is ContactMode.RIGID_STICK and dh != "guard":  # a located guard is zero by construction
            for index, name in ((0, "liftoff"), (1, "slip")):
                self.margins.append(GuardMargin(f"stick guard {name}", float(sj.guards[index]), base[NX + index].copy()))
        self.T[:NX] = base[:NX]
        self.plant.accept(state, self.plant.step(state, self.u, h))

    def fire(self, record, how: str) -> None:
        """The plant's reset of the recorded event (value) and its Jacobian (tangent)."""
        state, plant = self.state, self.plant
        info = record.info if isinstance(record.info, dict) else {}
        if record.name not in SUPPORTED_EVENTS or info.get("sliding") or info.get("painleve"):
            raise UnsupportedHybridEvent(f"event {record.name!r}{' (a sliding impact)' if info.get('sliding') else ''} "
                                         f"is not covered (supported: {', '.join(SUPPORTED_EVENTS)}, stick impact)")  # fmt: skip
        event = {ev.name: ev for ev in plant.events(state.mode, state)}[record.name]
        x_minus, mode_minus, c_minus = state.x.copy(), state.mode, self.c
        if how == "at start":  # fired by the new input at once: its time is fixed if the guard stays violated
            sj = self.d.step_jacobian(x_minus, self.u, c_minus, 0.0, mode_minus)
            self.W[:NX], self.W[NX + 6 :] = self.T[:NX], self.T[NX:]
            gradient = sj.d_dw[NX + event.index, :W_H] @ self.W
            self.margins.append(GuardMargin(f"{record.name} at the interval's start", float(sj.guards[event.index]), gradient))
        event.reset(state, self.u)
        if state.mode not in SUPPORTED_MODES:
            raise UnsupportedHybridEvent(f"{record.name} into mode {state.mode.name} is not covered")
        self.c = contact_vector(plant, state)
        normal = state.frame.normal if state.frame is not None else np.array([0.0, 0.0, 1.0])
        reset = self.d.reset_jacobian(record.name, x_minus, normal=normal, mu=plant.terrain.patches[state.patch].law.mu)
        self.replay_error = max(self.replay_error, float(np.max(np.abs(reset.x_plus - state.x))))
        self.T = reset.matrix @ self.T
        self.events.append((record.name, how))


def interval_jacobian(derivatives: PlantDerivatives, state: HybridState, u, t0: float, t1: float, events=(),
                      section_time: float | None = None) -> IntervalJacobian:  # fmt: skip
    """Advance `state` (mutated, as `HybridIntegrator.advance` would) over [t0, t1] with u (18,) held, and differentiate.

    events: the `EventRecord`s the integrator fired in this interval (their
    times locate them; an event at exactly t0 was fired by the new input
    before the first sub-step, at a fixed time). section_time: instead of
    t1, stop at the section crossing (v_z = 0) at that time (s), inside the
    first sub-step whose end has v_z <= 0 (as `HopSimulator._locate_apex`).
    """
    run = _Interval(derivatives, state, np.asarray(u, dtype=float))
    plant = derivatives.plant
    events, i = list(events), 0
    while i < len(events) and events[i].t == t0:
        run.fire(events[i], "at start")
        i += 1
    t = t0
    while t1 - t > 1e-13:
        h = plant.max_step(state)
        final = t + h >= t1 - 1e-12  # HybridIntegrator.advance's sub-step rule
        if final:
            h = t1 - t
        if i < len(events) and events[i].t <= t + h:
            index = {ev.name: ev.index for ev in plant.events(state.mode, state)}.get(events[i].name)
            if index is None:
                raise UnsupportedHybridEvent(f"event {events[i].name!r} in mode {state.mode.name} is not covered")
            te = events[i].t
            run.sub_step(te - t, "guard", NX + index)
            t = te
            while i < len(events) and events[i].t == te:
                run.fire(events[i], "located")
                i += 1
            if t1 - t <= 1e-13:  # its time shift would move the next interval's sub-steps: not modelled
                raise UnsupportedHybridEvent(f"an event located at the interval's end (t1 - t_event = {t1 - t:.1e} s)")
            continue
        if section_time is not None and plant.step(state, run.u, h).x[5] <= 0:
            run.sub_step(section_time - t, "guard", 5)  # v_z = 0: dx = (I - f dv_z / (dv_z f)) Phi
            break
        run.sub_step(h, "end" if final else "fixed")
        t += h
    else:
        if section_time is not None:
            raise RuntimeError("the replay of the section's interval did not cross v_z = 0")
    return IntervalJacobian(run.T[:, :N_EXT].copy(), run.T[:, N_EXT:].copy(), tuple(run.events), tuple(run.margins),
                            run.n_substeps, run.replay_error)  # fmt: skip
