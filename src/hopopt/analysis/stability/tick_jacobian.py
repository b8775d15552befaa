"""The HFA's per-tick Jacobian du/dx: its CasADi Functions chained, the QPs through their active-set sensitivity.

The HFA step is the chain of its named CasADi Functions
(`controller.functions`, duck-typed: any controller exposing them, the
`HFAController`; the MPC baselines and the onboard twin do not and are
refused by `check_analytic_support`). The phase is the one the controller
took at that tick: the phase machine switches at ticks, so on a smooth
branch of the return map its derivative is zero. The QPs
(`eq:stance_force_qp`, 2 variables; `eq:prop_residual_lsq`, 3 variables)
enter through the sensitivity of their solution on the active set
(`solve_active_set`, `ActiveSetQP.derivative`): the polished solution solves
the equality-constrained QP on the active set, so differentiating its KKT
system [H C_W^T; C_W 0] with respect to the data (H, g, C, l, u) and
chaining with the data Functions' CasADi Jacobians gives dy/dx. The active
set is identified from the controller's outputs and checked (primal and dual
feasibility, agreement with the reported point); actuator limits: a clipped
entry has derivative 0, an unclipped one 1. The hop assembly is
`hopopt.analysis.stability.analytic`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.analysis.stability.saltation import NX, UnsupportedHybridEvent
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.params import attitude_gains
from hopopt.compiled import BufferedCall, compiled

__all__ = ["ActiveSetQP", "solve_active_set", "TickJacobian", "HFATickModel", "check_analytic_support", "ACTIVE_TOLERANCE"]

ACTIVE_TOLERANCE = 1e-9  # a QP row within this of a bound (its own unit, relative to 1 + |bound|) is active
_QP_SOLVED = 0  # hfa.allocation.QPStatus.SOLVED (the diagnostics' integer)
REQUIRED_FUNCTIONS = ("hfa_leg_state", "hfa_attitude_moment", "hfa_vertical_force", "hfa_stance_qp_data",
                      "hfa_stance_force_output", "hfa_foot_target", "hfa_flight_joint_pd", "hfa_propeller_qp_data",
                      "hfa_propeller_output")  # fmt: skip


# --------------------------------------------------------------------------- #
# QP sensitivity on the active set
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class ActiveSetQP:
    """min 1/2 x^T H x + g^T x s.t. l <= C x <= u solved on an identified active set.

    x (n,) the solution; z (m,) multipliers (ProxSuite's sign: > 0 at an
    upper, < 0 at a lower bound, 0 off the set); active (m,) int (+1 upper,
    -1 lower, 0); kkt: the KKT matrix [H C_W^T; C_W 0]; consistent: the
    solution is primal and dual feasible (1e-10) and agrees with the reported
    point (1e-7); reason: why not, else "".
    """

    x: np.ndarray
    z: np.ndarray
    active: np.ndarray
    H: np.ndarray
    C: np.ndarray
    l: np.ndarray
    u: np.ndarray
    kkt: np.ndarray
    consistent: bool
    reason: str

    def derivative(self, dH, dg, dC, dl, du) -> tuple[np.ndarray, np.ndarray]:
        """(dx (k, n), dz (k, m)) for k data directions dH (k, n, n), dg (k, n), dC (k, m, n), dl, du (k, m).

        The KKT system differentiated on the fixed active set W:
        [H C_W^T; C_W 0] [dx; dz_W] = [-dg - dH x - dC_W^T z_W; db_W - dC_W x].
        """
        n, W = self.x.shape[0], np.flatnonzero(self.active)
        if not len(W):  # the common case: no row active, dx = -H^-1 (dg + dH x)
            return np.linalg.solve(self.H, (-dg - dH @ self.x).T).T, np.zeros((dg.shape[0], self.C.shape[0]))
        side = self.active[W]
        top = -dg - dH @ self.x - np.einsum("kwi,w->ki", dC[:, W, :], self.z[W])
        bound = np.where(side > 0, du[:, W], dl[:, W])
        bottom = bound - dC[:, W, :] @ self.x
        solution = np.linalg.solve(self.kkt, np.hstack([top, bottom]).T).T
        dz = np.zeros((dg.shape[0], self.C.shape[0]))
        dz[:, W] = solution[:, n:]
        return solution[:, :n], dz

    def margins(self, dx, dz, dC, dl, du) -> tuple[np.ndarray, np.ndarray]:
        """Distance of every row to its switch and its derivative (k directions): |z| on the set, the slack off it."""
        rows = self.C @ self.x
        d_rows = dC @ self.x + dx @ self.C.T
        upper, lower = self.u - rows, rows - self.l
        near_upper = upper <= lower
        value = np.where(near_upper, upper, lower)
        grad = np.where(near_upper, du - d_rows, d_rows - dl)
        on = self.active != 0
        value = np.where(on, np.abs(self.z), value)
        grad = np.where(on, np.sign(self.z) * dz, grad)
        return value, grad


def solve_active_set(H, g, C, l, u, x_reported, tol: float = ACTIVE_TOLERANCE) -> ActiveSetQP:
    """The QP's solution on the active set read off the reported solution x_reported (n,) (rows within tol of a bound)."""
    H, C = np.asarray(H, dtype=float), np.asarray(C, dtype=float)
    g, l, u, x0 = (np.asarray(a, dtype=float).reshape(-1) for a in (g, l, u, x_reported))
    n, m = H.shape[0], C.shape[0]
    if H.shape != (n, n) or C.shape != (m, n) or g.shape != (n,) or l.shape != (m,) or u.shape != (m,) or x0.shape != (n,):
        raise ValueError(f"solve_active_set: inconsistent shapes H {H.shape}, g {g.shape}, C {C.shape}, l {l.shape}, u {u.shape}, x {x0.shape}")
    rows = C @ x0
    active = np.zeros(m, dtype=int)
    active[u - rows <= tol * (1 + np.abs(u))] = 1
    active[(rows - l <= tol * (1 + np.abs(l))) & (active == 0)] = -1
    W = np.flatnonzero(active)
    kkt = np.zeros((n + len(W), n + len(W)))
    kkt[:n, :n] = H
    kkt[n:, :n] = C[W]
    kkt[:n, n:] = C[W].T
    rhs = np.concatenate([-g, np.where(active[W] > 0, u[W], l[W])])
    reason = ""
    try:
        solution = np.linalg.solve(kkt, rhs)
    except np.linalg.LinAlgError:
        solution = np.concatenate([x0, np.zeros(len(W))])
        reason = f"singular KKT matrix on the active set {W.tolist()}"
    x, z = solution[:n], np.zeros(m)
    z[W] = solution[n:]
    if not reason:
        r = C @ x
        worst_row = float(np.max(np.maximum(r - u, l - r) / (1 + np.maximum(np.abs(u), np.abs(l)))))
        if worst_row > 1e-10:
            reason = "the active-set solution breaks a row"
        elif len(W) and float(np.min(z[W] * active[W])) < -1e-10 * (1.0 + float(np.max(np.abs(g)))):
            reason = "a multiplier of the identified active set has the wrong sign"
        elif float(np.max(np.abs(x - x0))) > 1e-7 * (1 + float(np.max(np.abs(x0)))):
            reason = f"the active-set solution differs from the reported one by {np.max(np.abs(x - x0)):.1e}"
    return ActiveSetQP(x, z, active, H, C, l, u, kkt, not reason, reason)


def _qp_blocks(values: np.ndarray, jac: np.ndarray, n: int, m: int):
    """(H, g, C, l, u) and their derivatives (k directions first) from a row-major packed data vector and its Jacobian."""
    sizes = (n * n, n, m * n, m, m)
    cuts = np.cumsum((0,) + sizes)
    data = [values[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
    ddata = [jac[a:b].T for a, b in zip(cuts[:-1], cuts[1:])]
    k = jac.shape[1]
    H, g, C, l, u = data[0].reshape(n, n), data[1], data[2].reshape(m, n), data[3], data[4]
    d = (ddata[0].reshape(k, n, n), ddata[1], ddata[2].reshape(k, m, n), ddata[3], ddata[4])
    return (H, g, C, l, u), d


# --------------------------------------------------------------------------- #
# The HFA step as differentiable pieces
# --------------------------------------------------------------------------- #


def check_analytic_support(controller) -> None:
    """ValueError unless the controller exposes the HFA's CasADi Functions (duck typing; MPC, NMPC, onboard twin: no)."""
    functions = getattr(controller, "functions", None)
    missing = [n for n in REQUIRED_FUNCTIONS if not (isinstance(functions, dict) and n in functions)]
    attrs = [a for a in ("params", "roll_pitch_des", "propellers_enabled") if not hasattr(controller, a)]
    if missing or attrs:
        what = ", ".join(missing + attrs) if isinstance(functions, dict) else "a `functions` dict of CasADi Functions"
        raise ValueError(f"the analytic Jacobian supports the HFA controllers only ({type(controller).__name__} does not expose {what}); "
                         "use method='fd'")  # fmt: skip


_N_CMD = 5  # v_xy_des (2) m/s, h_des m, roll_pitch_des (2) rad
_Z = NX + 2 + 3 + _N_CMD  # x, y (stance QP), dt (propeller QP), command


def _packed(name: str, z, smooth, n_wrt: int, discrete) -> ca.Function:
    """z -> [smooth, discrete, d smooth / d z[:n_wrt] (row-major)], one dense input and output (for `BufferedCall`)."""
    smooth, discrete = ca.vertcat(*smooth), ca.vertcat(*discrete)
    J = ca.jacobian(smooth, z[:n_wrt])
    return compiled(ca.Function(name, [z], [ca.densify(ca.vertcat(smooth, discrete, ca.vec(ca.densify(J).T)))], ["z"], ["out"]))


def _rowmajor(M) -> ca.SX:
    return ca.vec(ca.densify(M).T)


class _Packed:
    """A `_packed` Function's buffers: `__call__(z)` -> (smooth (s,), discrete (d,), jacobian (s, n_wrt))."""

    def __init__(self, function: ca.Function, n_smooth: int, n_discrete: int, n_wrt: int):
        self.call = BufferedCall(function)
        self.shape = (n_smooth, n_discrete, n_wrt)

    def __call__(self, z):
        s, d, w = self.shape
        self.call.arg[:] = z
        res = self.call()
        return res[:s].copy(), res[s : s + d].copy(), res[s + d :].reshape(s, w).copy()


def _build_tick_functions(controller) -> dict:
    """The stance and flight pieces: A(x) -> QP data and margins, B(x, y) -> propeller data, C(x, y, dt) -> u_raw."""
    F, params = controller.functions, controller.params
    z = ca.SX.sym("z", _Z)
    x, y, dt, cmd = z[:NX], z[NX : NX + 2], z[NX + 2 : NX + 5], z[NX + 5 :]
    v_des, h_des, rp = cmd[0:2], cmd[2], cmd[3:5]
    R = ca.reshape(x[6:15], 3, 3).T  # x packs R row-major
    v, omega, q, qd = x[3:6], x[15:18], x[18:21], x[21:24]
    p_foot, J, leg_length, r_c, p_z = F["hfa_leg_state"](q, R)
    out = {}
    for phase, name in ((1, "stance"), (0, "flight")):
        tau_b, tau_des, _, _, saturated = F["hfa_attitude_moment"](R, omega, rp, phase)
        sat_margin = attitude_gains(params, name).tau_rp_max - _smooth_norm(tau_b[0:2])
        if phase:
            f_cz_des = F["hfa_vertical_force"](p_z, v[2], h_des)[0]
            H, g, C, lo, up, f_cz_cmd, f_cz_max, _, solve_needed = F["hfa_stance_qp_data"](f_cz_des, tau_des, r_c, R, J)
            data = [_rowmajor(H), g, _rowmajor(C), lo, up]
            margins = [leg_length, sat_margin, _scaling_ratio(controller) * f_cz_max - f_cz_des, f_cz_des, f_cz_cmd]
            out["stance_A"] = (_packed("hfa_an_stance_A", z, data + margins, NX, [f_cz_cmd, solve_needed, saturated]), 55, 3, NX)
            f_c, tau_m, _, tau_res, _, _, _ = F["hfa_stance_force_output"](y, f_cz_cmd, tau_des, r_c, R, J)
        else:
            foot = F["hfa_foot_target"](v[0:2], v_des, R)
            radius = min(params.robot.l0, params.hfa.touchdown_offset_max)
            tau_m = F["hfa_flight_joint_pd"](foot[5], q, qd)
            tau_res = F["hfa_flight_residual"](tau_des, tau_m, R) if "hfa_flight_residual" in F else tau_des
            f_c = ca.DM.zeros(3)
            margins = [leg_length, sat_margin, radius - _smooth_norm(foot[0]), foot[6]]
        Hp, gp, Cp, lp, upp = F["hfa_propeller_qp_data"](tau_res, R)
        prop = [_rowmajor(Hp), gp, _rowmajor(Cp), lp, upp]
        thrusts = F["hfa_propeller_output"](dt, R)[0] if controller.propellers_enabled else ca.DM.zeros(3)
        if phase:
            out["stance_B"] = (_packed("hfa_an_stance_B", z, prop + [f_c], NX + 2, [ca.DM.zeros(1)]), 35, 1, NX + 2)
        else:
            out["flight_A"] = (_packed("hfa_an_flight_A", z, prop + margins, NX, [saturated, foot[4]]), 36, 2, NX)
        out[f"{name}_C"] = (_packed(f"hfa_an_{name}_C", z, [tau_m, thrusts], NX + 5, [ca.DM.zeros(1)]), 6, 1, NX + 5)
    return out


def _smooth_norm(v):
    # |v| with a finite derivative at v = 0 (the in-place orbit has zero moments and velocities)
    return ca.sqrt(ca.sumsqr(v) + 1e-300)


def _scaling_ratio(controller) -> float:
    """The fraction of f_cz_max above which the stance QP data scale f_cz_des, read off the data Function itself."""
    params = controller.params
    leg = Leg3RSR(params)
    q = leg.ik([0.0, 0.0, -params.robot.l0])
    J = np.asarray(leg.jacobian(q))
    out = controller.functions["hfa_stance_qp_data"](1e9, np.zeros(3), [0.0, 0.0, -params.robot.l0], np.eye(3), J)
    return float(out[5]) / float(out[6])


_TICK_CACHE: dict[str, dict] = {}


class _Findings:
    """What a tick's derivative depends on: named margins to a discrete switch (|value| the distance) with gradients
    (27,); issues (the derivative may not be the map's: untrusted); notes (informational)."""

    def __init__(self):
        self.names, self.values, self.gradients = [], [], []
        self.issues: list[str] = []
        self.notes: list[str] = []

    def add(self, name: str, value, gradient) -> None:
        self.names.append(name)
        self.values.append(float(value))
        self.gradients.append(gradient)

    def extend(self, prefix: str, values, gradients) -> None:
        """Rows of a block: gradients (27, r)."""
        self.names.extend(f"{prefix}_{i}" for i in range(len(values)))
        self.values.extend(values.tolist())
        self.gradients.extend(gradients.T)


@dataclass(frozen=True)
class TickJacobian:
    """The controller's derivative at one tick (plant state x (27,), `SRBPlant.pack` order, R row-major).

    phase: 0 flight, 1 stance (as the controller took it); u_raw (6,): the
    model's (tau_m N m, thrusts N) before the actuator limits; du_dx (6, 27):
    d(applied tau_m, clipped thrust command)/dx; du_raw_dx (6, 27): before the
    limits; qps: the `ActiveSetQP`s solved (stance, propeller; None when not
    run); model_error: max |u_raw - the controller's recorded output|;
    margin_names (r,), margin_values (r,), margin_gradients (r, 27): every
    discrete decision of the tick, its distance to the switch (in its own
    unit) and that distance's gradient (see the module docstring); issues:
    why this tick's derivative may not be the map's (a fallback, a polish
    failure, a kink); notes: margins that could not be measured (a limit
    already active).
    """

    phase: int
    u_raw: np.ndarray
    du_dx: np.ndarray
    du_raw_dx: np.ndarray
    qps: tuple
    model_error: float
    margin_names: tuple
    margin_values: np.ndarray
    margin_gradients: np.ndarray
    issues: tuple = ()
    notes: tuple = ()


class HFATickModel:
    """dU/dx of an HFA-type controller at a tick, through the branch it took (owns its buffers; Functions cached).

    controller: exposes `functions` (the HFA's named CasADi Functions),
    `params`, `roll_pitch_des`, `propellers_enabled`; else ValueError.
    """

    def __init__(self, controller):
        check_analytic_support(controller)
        self.controller = controller
        params = controller.params
        key = "".join(f.serialize() for f in controller.functions.values()) + repr(controller.propellers_enabled)
        if key not in _TICK_CACHE:
            _TICK_CACHE.clear()  # one parameter set at a time is the common case; keep memory bounded
            _TICK_CACHE[key] = _build_tick_functions(controller)
        self._pieces = {name: _Packed(*spec) for name, spec in _TICK_CACHE[key].items()}
        limits = params.robot.limits
        self.tau_max, self.t_max, self.T_max, self.T_base = limits.tau_max, limits.t_max, limits.T_max, limits.T_base
        self.l0, self.delta_td = params.robot.l0, params.hfa.delta_td
        self._n_sides = params.hfa.friction_polygon_sides

    def jacobian(self, x, phase: int, actuation, diagnostics: dict, v_des, h_des: float) -> TickJacobian:
        """`TickJacobian` at plant state x (27,) for the tick whose controller output was `actuation` (6,) with `diagnostics`."""
        if diagnostics.get("fault", 0):
            raise UnsupportedHybridEvent(f"the controller faulted at this tick ({diagnostics.get('fault_reason')!r})")
        z = np.zeros(_Z)
        z[:NX] = x
        z[NX + 5 :] = [v_des[0], v_des[1], h_des, *self.controller.roll_pitch_des]
        actuation = np.asarray(actuation, dtype=float)
        found = _Findings()
        if diagnostics.get("polish_failed", 0):
            found.issues.append("a QP polish failed (ProxSuite's unpolished point was applied)")
        if phase == 1:
            stance_qp, dy, prop_values, prop_jac = self._stance(z, diagnostics, found)
        else:
            stance_qp, dy, prop_values, prop_jac = self._flight(z, diagnostics, found)
        ddt, prop_qp = np.zeros((NX, 3)), None
        if self.controller.propellers_enabled and diagnostics.get("propeller_qp_status") == _QP_SOLVED:
            data, ddata = _qp_blocks(prop_values, prop_jac, 3, 4)
            prop_qp = solve_active_set(*data, actuation[3:6] - self.T_base / 3.0)
            ddt = self._qp_derivative("propeller_qp", prop_qp, ddata, found)
            z[NX + 2 : NX + 5] = prop_qp.x
        elif self.controller.propellers_enabled:
            found.issues.append("propeller QP fallback (dt = 0)")
        u_raw, _, JC = self._pieces["stance_C" if phase == 1 else "flight_C"](z)
        du_raw = JC[:, :NX] + JC[:, NX : NX + 2] @ dy.T + JC[:, NX + 2 :] @ ddt.T
        du = self._actuators(u_raw, du_raw, found)
        return TickJacobian(int(phase), u_raw, du, du_raw, (stance_qp, prop_qp), float(np.max(np.abs(u_raw - actuation))),
                            tuple(found.names), np.array(found.values), np.array(found.gradients), tuple(found.issues),
                            tuple(found.notes))  # fmt: skip

    def _stance(self, z, diagnostics, found: _Findings):
        """Stance: the leg QP (on its active set) and the propeller QP data it leads to; returns (qp, dy (27, 2), data, dData)."""
        sA, dA, JA = self._pieces["stance_A"](z)
        f_cz_cmd, solve_needed, saturated = dA
        self._phase_margin(sA[50], JA[50], 1, diagnostics, found)
        if saturated < 0.5:
            found.add("attitude_saturation", sA[51], JA[51])
        found.add("vertical_force_scaling", sA[52], JA[52])
        if sA[53] > 0:
            found.add("vertical_force_positive", sA[53], JA[53])
        else:
            found.notes.append("f_cz_des = 0 (the max(0, .) of eq:push_impedance_energy): its margin is not measured")
        if f_cz_cmd < sA[53] and not self._smooth_at("stance_A", z, 54, JA[54]):
            found.issues.append("f_cz_des is scaled to f_cz_max at a kink of its max over the motors (tied motors, e.g. equal hip "
                         "angles): the derivative is one branch's")  # fmt: skip
        qp, dy = None, np.zeros((NX, 2))
        if solve_needed >= 0.5 and diagnostics.get("stance_qp_status") == _QP_SOLVED:
            f_c = np.asarray(diagnostics["f_c_cmd"], dtype=float)
            data, ddata = _qp_blocks(sA[:50], JA[:50], 2, self._n_sides + 3)
            qp = solve_active_set(*data, f_c[0:2] / float(f_cz_cmd))
            dy = self._qp_derivative("stance_qp", qp, ddata, found)
            z[NX : NX + 2] = qp.x
        elif solve_needed >= 0.5:
            found.issues.append("stance QP fallback (f_xy = 0)")
        sB, _, JB = self._pieces["stance_B"](z)
        return qp, dy, sB[:32], JB[:32, :NX] + JB[:32, NX:] @ dy.T

    def _flight(self, z, diagnostics, found: _Findings):
        """Flight: the propeller QP data of the flight residual; returns (None, dy = 0, data, dData)."""
        sA, dA, JA = self._pieces["flight_A"](z)
        self._phase_margin(sA[32], JA[32], 0, diagnostics, found)
        if dA[0] < 0.5:
            found.add("attitude_saturation", sA[33], JA[33])
        found.add("foot_target_clip", sA[34], JA[34])
        if dA[1] >= 1.0:  # the target was reachable as is (no shrink bisection, which is piecewise constant)
            found.add("foot_target_reach", sA[35], JA[35])
        else:
            found.add("foot_target_reach", 0.0, JA[35])  # the shrink's bisection has no derivative: always an issue
        return None, np.zeros((NX, 2)), sA[:32], JA[:32]

    def _smooth_at(self, piece: str, z, row: int, gradient, eps: float = 1e-7) -> bool:
        """Whether output `row` of `piece` is differentiable at z: central differences along each x agree with its gradient."""
        fd = np.empty(NX)
        for j in range(NX):
            zp, zm = z.copy(), z.copy()
            zp[j] += eps
            zm[j] -= eps
            fd[j] = (self._pieces[piece](zp)[0][row] - self._pieces[piece](zm)[0][row]) / (2 * eps)
        return float(np.max(np.abs(fd - gradient))) <= 1e-4 * max(1.0, float(np.max(np.abs(gradient))))

    def _phase_margin(self, leg_length, gradient, phase, diagnostics, found: _Findings) -> None:
        """The phase machine's comparison at this tick: > 0 keeps the previous phase, <= 0 switches (touchdown / liftoff)."""
        switched = bool(diagnostics.get("touchdown", 0) or diagnostics.get("liftoff", 0))
        previous = (1 - phase) if switched else phase
        if previous == 0:  # flight: touchdown when l <= l0 - delta_td
            found.add("phase_machine", leg_length - (self.l0 - self.delta_td), gradient)
        else:  # stance: liftoff when l >= l0
            found.add("phase_machine", self.l0 - leg_length, -gradient)

    @staticmethod
    def _qp_derivative(name: str, qp: ActiveSetQP, ddata, found: _Findings) -> np.ndarray:
        """dx/d(state) (27, n) of a QP solved on its active set; its rows' margins go to `found`."""
        if not qp.consistent:
            raise UnsupportedHybridEvent(f"{name}: the active set could not be identified ({qp.reason})")
        dx, dz = qp.derivative(*ddata)
        value, grad = qp.margins(dx, dz, *ddata[2:])
        found.extend(f"{name}_row", value, grad)
        return dx

    def _actuators(self, u_raw, du_raw, found: _Findings) -> np.ndarray:
        """The `Actuators.apply` limits' Jacobian: 0 on a clipped entry, 1 otherwise; the collective scaling above T_max."""
        du = du_raw.copy()
        for i in range(3):
            if abs(u_raw[i]) >= self.tau_max:  # clipped (or at the joint PD's own clip): the distance is not known
                du[i] = 0.0
                found.notes.append(f"hip torque {i} at its limit: its margin is not measured")
            else:
                found.add(f"torque_clip_{i}", self.tau_max - abs(u_raw[i]), -np.sign(u_raw[i]) * du_raw[i])
        if not self.controller.propellers_enabled:
            du[3:6] = 0.0
            return du
        t = u_raw[3:6]
        for i in range(3):
            low, high = t[i], self.t_max - t[i]
            if not 0.0 < t[i] < self.t_max:  # clipped (or on a bound the propeller QP holds it at)
                du[3 + i] = 0.0
                found.notes.append(f"thrust {i} at its limit: its margin is not measured")
            else:
                found.add(f"thrust_clip_{i}", min(low, high), du_raw[3 + i] if low <= high else -du_raw[3 + i])
        clipped = np.clip(t, 0.0, self.t_max)
        total = float(clipped.sum())
        found.add("collective_limit", self.T_max - total, -du[3:6].sum(axis=0))
        if total > self.T_max:
            d_total = du[3:6].sum(axis=0)
            du[3:6] = (self.T_max / total) * du[3:6] - np.outer(clipped * self.T_max / total**2, d_total)
        return du
