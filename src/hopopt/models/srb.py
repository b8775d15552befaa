"""Single-rigid-body (SRB) model: the wrench map `eq:srb_wrench`, Newton-Euler `eq:srb_trans` / `eq:srb_rot`.

State (README, "Conventions"): CoM position `p` (3,) m and velocity `v` (3,)
m/s in the world frame W (z up), orientation `R` (3, 3) mapping body B to W,
body angular velocity `omega` (3,) rad/s in B. Inputs: ground reaction force
on the body `f_c` (3,) N in W, rotor thrusts `t` (3,) N (each along
`d_t = R e_3`), and the world-frame moment arm `r_c` (3,) m from the CoM to the
contact point.

* `eq:srb_wrench`: F_net = f_c + sum_i d_t t_i,
  tau_net = r_c x f_c + sum_i r_i x d_t t_i (= r_c x f_c + M_t t), both in W,
  tau_net about the CoM. The rotor part (d_t, M_t, drag) comes from
  `hopopt.models.rotors.Rotors`; it is not re-derived here.
* `eq:srb_trans`: m a = F_net + m g, g = (0, 0, -g).
* `eq:srb_rot`: omega_dot = I^-1 (R^T tau_net - omega x I omega), and
  R_dot = R hat(omega).

Propeller drag torque: the paper's map has none, and the controllers' model
must not have it (`propeller_drag=False`, the default). The plant adds it
(`propeller_drag=True`): the net reaction torque `Rotors.drag_torque_sx` is
added to tau_net in every dynamics, step and linearization Function of that
model. `srb_wrench` is always the paper's map; `srb_wrench_with_drag` always
includes drag.

Discrete step `srb_step`: Runge-Kutta-Munthe-Kaas of order 4 (RKMK4) on
SO(3) x R^9 with the inputs (and `r_c`) held constant over `dt`. The
rotation is written R(s) = R_0 exp(theta(s)) with the body-frame local
coordinate ODE theta_dot = dexp^-1_theta(omega) = J_r(theta)^-1 omega,
truncated to omega + 1/2 theta x omega + 1/12 theta x (theta x omega) (exact
to the order RK4 needs, since theta = O(dt)); the classical RK4 tableau runs on
(p, v, theta, omega) and the new rotation is R_0 exp(theta). Every stage
rotation is an exp map of a rotation vector, so R stays on SO(3) up to the
round-off of one product; one Newton step of the polar decomposition,
R (3 I - R^T R) / 2, then squares that orthonormality error, so round-off does
not accumulate over 10^5 steps (it is the identity to first order on SO(3)'s
tangent space, so it changes neither the accuracy nor the linearization).
Measured: 4th-order global convergence, |R^T R - I| ~ 5e-16 after 10^5 steps.

Linearization (for the convex MPC): error state
x = (delta_p, delta_v, delta_theta, delta_omega) in R^12 with the body-frame
perturbation R = R_bar exp(delta_theta), input u = (f_c, t) in R^6, r_c a
parameter. Errors are measured against the nominal solution through the
linearization point (R_bar moving with omega_bar), so

* continuous: x_dot = A_c x + B_c u with the rotation rows
  delta_theta_dot = delta_omega - omega_bar x delta_theta, obtained as the
  Jacobian at 0 of delta_theta_dot = J_r^-1(delta_theta)(omega - exp(delta_theta)^T omega_bar);
* discrete: x_{k+1} = A_d x_k + B_d u_k, the Jacobian at 0 of `srb_step` with
  the next rotation error read as (R_bar_next^T R_next)'s log (to first order
  the vee of its antisymmetric part, which is what is differentiated: it has
  no branches and the same Jacobian at 0 as log).

External wrench (disturbances such as wind or a sustained push):
`srb_dynamics_disturbed` and `srb_step_disturbed` take two extra inputs,
`F_ext` (3,) N in W and `tau_ext` (3,) N m in W about the CoM, added to
(F_net, tau_net). A moment arm r from the CoM to the application point of a
force F gives tau_ext = r x F.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.models import so3
from hopopt.models.rotors import Rotors
from hopopt.params import Params

__all__ = [
    "SRBModel",
    "SRBWrench",
    "SRBState",
    "SRBStateDerivative",
    "SRBLinearization",
    "SRBStepper",
    "STATE_NAMES",
    "INPUT_NAMES",
]

# Order of the 12 error-state and 6 input coordinates of the linearization.
STATE_NAMES: tuple[str, ...] = (
    "p_x", "p_y", "p_z",
    "v_x", "v_y", "v_z",
    "dtheta_x", "dtheta_y", "dtheta_z",
    "omega_x", "omega_y", "omega_z",
)  # fmt: skip
INPUT_NAMES: tuple[str, ...] = ("f_c_x", "f_c_y", "f_c_z", "t_1", "t_2", "t_3")


@dataclass(frozen=True)
class SRBWrench:
    """Net wrench of `eq:srb_wrench` about the CoM, world frame: F_net (3,) N, tau_net (3,) N m."""

    F_net: np.ndarray
    tau_net: np.ndarray


@dataclass(frozen=True)
class SRBState:
    """SRB state: p (3,) m and v (3,) m/s in W, R (3, 3) body to world, omega (3,) rad/s in B."""

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    omega: np.ndarray


@dataclass(frozen=True)
class SRBStateDerivative:
    """Time derivative of the SRB state.

    p_dot = v (3,) m/s and v_dot (3,) m/s^2 in W; R_dot = R hat(omega) (3, 3);
    omega_dot (3,) rad/s^2 in B.
    """

    p_dot: np.ndarray
    v_dot: np.ndarray
    R_dot: np.ndarray
    omega_dot: np.ndarray


@dataclass(frozen=True)
class SRBLinearization:
    """Linearized SRB dynamics in the error coordinates of `STATE_NAMES` / `INPUT_NAMES`.

    A (12, 12), B (12, 6). `dt` is None for the continuous-time pair
    (x_dot = A x + B u) and the step length in s for the discrete pair of
    `srb_step` (x_next = A x + B u).
    """

    A: np.ndarray
    B: np.ndarray
    dt: float | None


def _as_vector(name: str, value, n: int = 3) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) (got {array.shape})")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite (got {array})")
    return array


def _as_rotation(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3) (got {array.shape})")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite (got {array})")
    # Loose on purpose: a rotation carried through many steps or a filter is
    # orthonormal only to round-off; anything further off is not a rotation.
    drift = np.abs(array.T @ array - np.eye(3)).max()
    if drift > 1e-6 or np.linalg.det(array) < 0:
        raise ValueError(f"{name} must be a rotation matrix (|R^T R - I| = {drift:.2e}, det = {np.linalg.det(array):.3g})")
    return array


def _as_dt(dt) -> float:
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating, np.integer)):
        raise TypeError(f"dt must be a number of seconds (got {type(dt).__name__})")
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive and finite (got {dt})")
    return dt


def _check_inertia(inertia) -> np.ndarray:
    array = np.asarray(inertia, dtype=float)
    if array.shape != (3, 3):
        raise ValueError(f"inertia must have shape (3, 3) (got {array.shape})")
    if not np.isfinite(array).all():
        raise ValueError("inertia must be finite")
    if not np.allclose(array, array.T, rtol=0, atol=1e-12 * np.abs(array).max()):
        raise ValueError(f"inertia must be symmetric (got {array.tolist()})")
    eig = np.linalg.eigvalsh(array)
    if eig[0] <= 0:
        raise ValueError(f"inertia must be positive definite (eigenvalues {eig})")
    if eig[0] + eig[1] < eig[2] * (1 - 1e-12):
        raise ValueError(f"inertia principal moments {eig} break the triangle inequality I1 + I2 >= I3")
    out = array.copy()
    out.setflags(write=False)
    return out


class SRBModel:
    """SRB dynamics of Pro-OMEGA2 for one parameter set (immutable after construction).

    Parameters
    ----------
    params : the loaded `Params`; mass is `params.robot.mass` (trunk + leg, kg),
        gravity `params.robot.gravity_vector`, rotor geometry from `params.robot.rotors`.
    inertia : optional (3, 3) centroidal inertia in B, kg m^2, overriding
        `params.robot.inertia` (symmetric positive definite, triangle inequality).
    propeller_drag : add the propeller reaction torque (`Rotors.drag_torque_sx`)
        to tau_net in the dynamics, step and linearizations. False (the
        paper's `eq:srb_wrench`) for controllers, True for the plant.

    CasADi SX Functions in `functions` (names = keys; all C-exportable):

    * `srb_wrench(R, f_c, r_c, t) -> (F_net, tau_net)` `eq:srb_wrench`, no drag.
    * `srb_wrench_with_drag(R, f_c, r_c, t) -> (F_net, tau_net)` plus drag.
    * `srb_dynamics(p, v, R, omega, f_c, t, r_c) -> (p_dot, v_dot, R_dot, omega_dot)`
      `eq:srb_trans`, `eq:srb_rot`.
    * `srb_dynamics_disturbed(p, v, R, omega, f_c, t, r_c, F_ext, tau_ext) -> (same)`.
    * `srb_step(p, v, R, omega, f_c, t, r_c, dt) -> (p_next, v_next, R_next, omega_next)` RKMK4.
    * `srb_step_disturbed(p, v, R, omega, f_c, t, r_c, F_ext, tau_ext, dt) -> (same)`.
    * `srb_step_packed(x, u, dt) -> x_next`, the disturbed step on packed vectors
      (layouts in `SRBStepper`), for the simulator's hot loop and C export.
    * `srb_linearization(p, v, R, omega, f_c, t, r_c) -> (A_c, B_c)`.
    * `srb_step_linearization(p, v, R, omega, f_c, t, r_c, dt) -> (A_d, B_d)`.

    Numpy calls: `wrench`, `dynamics`, `step`, `linearize`, `linearize_step`
    (they check shapes and finiteness and return dataclasses; about 125 us per
    `step` call, mostly DM conversion). `create_stepper()` returns an
    `SRBStepper` workspace that steps packed arrays in about 5 us.
    """

    def __init__(self, params: Params, inertia=None, propeller_drag: bool = False):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not isinstance(propeller_drag, bool):
            raise TypeError(f"propeller_drag must be a bool (got {type(propeller_drag).__name__})")
        self.mass: float = params.robot.mass
        self.gravity_vector: np.ndarray = params.robot.gravity_vector
        self.inertia: np.ndarray = _check_inertia(params.robot.inertia if inertia is None else inertia)
        inertia_inv = np.linalg.inv(self.inertia)
        inertia_inv.setflags(write=False)
        self.inertia_inv: np.ndarray = inertia_inv
        self.propeller_drag: bool = propeller_drag
        self.rotors = Rotors(params)
        self.functions: dict[str, ca.Function] = self._build_functions()

    # ------------------------------------------------------------------ #
    # Symbolic pieces (SX in, SX out); other modules may compose them
    # ------------------------------------------------------------------ #

    def wrench_sx(self, R, f_c, r_c, t, with_drag: bool = False):
        """`eq:srb_wrench`: (F_net (3,) N, tau_net (3,) N m), world frame, torque about the CoM."""
        F_rotor, tau_rotor = self.rotors.wrench_sx(R, t, with_drag=with_drag)
        return f_c + F_rotor, ca.cross(r_c, f_c) + tau_rotor

    def dynamics_sx(self, v, R, omega, f_c, t, r_c, F_ext=None, tau_ext=None):
        """`eq:srb_trans`, `eq:srb_rot`: (p_dot, v_dot, R_dot, omega_dot); p does not enter."""
        F_net, tau_net = self.wrench_sx(R, f_c, r_c, t, with_drag=self.propeller_drag)
        if F_ext is not None:
            F_net = F_net + F_ext
        if tau_ext is not None:
            tau_net = tau_net + tau_ext
        v_dot = F_net / self.mass + ca.DM(self.gravity_vector)
        I = ca.DM(self.inertia)
        omega_dot = ca.DM(self.inertia_inv) @ (R.T @ tau_net - ca.cross(omega, I @ omega))
        return v, v_dot, R @ so3.hat_sx(omega), omega_dot

    def step_sx(self, p, v, R, omega, f_c, t, r_c, dt, F_ext=None, tau_ext=None):
        """One RKMK4 step of length dt (s), inputs held constant: (p, v, R, omega) at t + dt."""

        def rates(v_s, R_s, omega_s, theta_s):
            _, v_dot, _, omega_dot = self.dynamics_sx(v_s, R_s, omega_s, f_c, t, r_c, F_ext, tau_ext)
            # theta_dot = J_r(theta)^-1 omega, truncated after the theta^2 term (RKMK4).
            c1 = ca.cross(theta_s, omega_s)
            theta_dot = omega_s + 0.5 * c1 + ca.cross(theta_s, c1) / 12.0
            return v_s, v_dot, theta_dot, omega_dot

        zero = ca.SX.zeros(3)
        k1 = rates(v, R, omega, zero)
        stages = [k1]
        for fraction in (0.5, 0.5, 1.0):
            k = stages[-1]
            h = fraction * dt
            theta_s = h * k[2]
            stages.append(rates(v + h * k[1], R @ so3.exp_sx(theta_s), omega + h * k[3], theta_s))
        k1, k2, k3, k4 = stages
        combine = [dt / 6.0 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]) for j in range(4)]
        R_next = R @ so3.exp_sx(combine[2])
        # One Newton step of the polar decomposition, R (3 I - R^T R) / 2: it maps an
        # orthonormality error e to O(e^2), so round-off of the products cannot
        # accumulate over many steps, and it is the identity to first order on
        # the tangent space of SO(3) (the linearization is unchanged).
        R_next = 0.5 * R_next @ (3.0 * ca.SX.eye(3) - R_next.T @ R_next)
        return p + combine[0], v + combine[1], R_next, omega + combine[3]

    def _linearization_sx(self, p, v, R, omega, f_c, t, r_c):
        """(A_c, B_c) at (p, v, R, omega, f_c, t) in the error coordinates of the module docstring."""
        dx = ca.SX.sym("dx", 12)
        du = ca.SX.sym("du", 6)
        R_pert = R @ so3.exp_sx(dx[6:9])
        omega_pert = omega + dx[9:12]
        p_dot, v_dot, _, omega_dot = self.dynamics_sx(
            v + dx[3:6], R_pert, omega_pert, f_c + du[0:3], t + du[3:6], r_c
        )
        # Body rate of the perturbed attitude relative to the nominal one carried
        # along: R = R_bar exp(dtheta) with R_bar_dot = R_bar hat(omega_bar) gives
        # dtheta_dot = J_r^-1(dtheta) (omega - exp(dtheta)^T omega_bar); the J_r^-1
        # factor multiplies a quantity that is zero at the expansion point, so it
        # does not enter the Jacobian there.
        dtheta_dot = omega_pert - so3.exp_sx(dx[6:9]).T @ omega
        x_dot = ca.vertcat(p_dot, v_dot, dtheta_dot, omega_dot)
        return self._jacobians_at_zero(x_dot, dx, du)

    def _step_linearization_sx(self, p, v, R, omega, f_c, t, r_c, dt):
        """(A_d, B_d) of `step_sx` at (p, v, R, omega, f_c, t, dt)."""
        dx = ca.SX.sym("dx", 12)
        du = ca.SX.sym("du", 6)
        p_bar, v_bar, R_bar, omega_bar = self.step_sx(p, v, R, omega, f_c, t, r_c, dt)
        p_n, v_n, R_n, omega_n = self.step_sx(
            p + dx[0:3], v + dx[3:6], R @ so3.exp_sx(dx[6:9]), omega + dx[9:12], f_c + du[0:3], t + du[3:6], r_c, dt
        )
        # log(R_bar^T R_n) to first order: no branches to differentiate through.
        dtheta_n = so3.vee_sx(R_bar.T @ R_n)
        x_next = ca.vertcat(p_n - p_bar, v_n - v_bar, dtheta_n, omega_n - omega_bar)
        return self._jacobians_at_zero(x_next, dx, du)

    @staticmethod
    def _jacobians_at_zero(expr, dx, du):
        A = ca.jacobian(expr, dx)
        B = ca.jacobian(expr, du)
        zeros = ca.SX.zeros(dx.numel() + du.numel())
        A, B = ca.substitute([A, B], [ca.vertcat(dx, du)], [zeros])
        return A, B

    # ------------------------------------------------------------------ #
    # Functions
    # ------------------------------------------------------------------ #

    def _build_functions(self) -> dict[str, ca.Function]:
        p = ca.SX.sym("p", 3)
        v = ca.SX.sym("v", 3)
        R = ca.SX.sym("R", 3, 3)
        omega = ca.SX.sym("omega", 3)
        f_c = ca.SX.sym("f_c", 3)
        t = ca.SX.sym("t", 3)
        r_c = ca.SX.sym("r_c", 3)
        F_ext = ca.SX.sym("F_ext", 3)
        tau_ext = ca.SX.sym("tau_ext", 3)
        dt = ca.SX.sym("dt")
        state = [p, v, R, omega]
        state_names = ["p", "v", "R", "omega"]
        inputs = [f_c, t, r_c]
        input_names = ["f_c", "t", "r_c"]
        next_names = ["p_next", "v_next", "R_next", "omega_next"]
        dot_names = ["p_dot", "v_dot", "R_dot", "omega_dot"]
        functions = {}
        for name, drag in (("srb_wrench", False), ("srb_wrench_with_drag", True)):
            functions[name] = ca.Function(
                name, [R, f_c, r_c, t], list(self.wrench_sx(R, f_c, r_c, t, with_drag=drag)),
                ["R", "f_c", "r_c", "t"], ["F_net", "tau_net"],
            )  # fmt: skip
        functions["srb_dynamics"] = ca.Function(
            "srb_dynamics", state + inputs, list(self.dynamics_sx(v, R, omega, f_c, t, r_c)),
            state_names + input_names, dot_names,
        )  # fmt: skip
        functions["srb_dynamics_disturbed"] = ca.Function(
            "srb_dynamics_disturbed", state + inputs + [F_ext, tau_ext],
            list(self.dynamics_sx(v, R, omega, f_c, t, r_c, F_ext, tau_ext)),
            state_names + input_names + ["F_ext", "tau_ext"], dot_names,
        )  # fmt: skip
        functions["srb_step"] = ca.Function(
            "srb_step", state + inputs + [dt], list(self.step_sx(p, v, R, omega, f_c, t, r_c, dt)),
            state_names + input_names + ["dt"], next_names,
        )  # fmt: skip
        functions["srb_step_disturbed"] = ca.Function(
            "srb_step_disturbed", state + inputs + [F_ext, tau_ext, dt],
            list(self.step_sx(p, v, R, omega, f_c, t, r_c, dt, F_ext, tau_ext)),
            state_names + input_names + ["F_ext", "tau_ext", "dt"], next_names,
        )  # fmt: skip
        # Packed form for the simulator's hot loop (and C export): x = (p, v,
        # R row-major, omega) (18,), u = (f_c, t, r_c, F_ext, tau_ext) (15,).
        x = ca.SX.sym("x", 18)
        u = ca.SX.sym("u", 15)
        R_x = ca.reshape(x[6:15], 3, 3).T  # CasADi reshapes column-major
        p_n, v_n, R_n, omega_n = self.step_sx(
            x[0:3], x[3:6], R_x, x[15:18], u[0:3], u[3:6], u[6:9], dt, u[9:12], u[12:15]
        )
        functions["srb_step_packed"] = ca.Function(
            "srb_step_packed", [x, u, dt], [ca.vertcat(p_n, v_n, ca.reshape(R_n.T, 9, 1), omega_n)],
            ["x", "u", "dt"], ["x_next"],
        )  # fmt: skip
        functions["srb_linearization"] = ca.Function(
            "srb_linearization", state + inputs, list(self._linearization_sx(p, v, R, omega, f_c, t, r_c)),
            state_names + input_names, ["A_c", "B_c"],
        )  # fmt: skip
        functions["srb_step_linearization"] = ca.Function(
            "srb_step_linearization", state + inputs + [dt],
            list(self._step_linearization_sx(p, v, R, omega, f_c, t, r_c, dt)),
            state_names + input_names + ["dt"], ["A_d", "B_d"],
        )  # fmt: skip
        return functions

    # ------------------------------------------------------------------ #
    # Numpy calls
    # ------------------------------------------------------------------ #

    @staticmethod
    def _state_args(p, v, R, omega):
        return [_as_vector("p", p), _as_vector("v", v), _as_rotation("R", R), _as_vector("omega", omega)]

    @staticmethod
    def _input_args(f_c, t, r_c):
        return [_as_vector("f_c", f_c), _as_vector("t", t), _as_vector("r_c", r_c)]

    @staticmethod
    def _disturbance_args(F_ext, tau_ext):
        if F_ext is None and tau_ext is None:
            return None
        return [
            np.zeros(3) if F_ext is None else _as_vector("F_ext", F_ext),
            np.zeros(3) if tau_ext is None else _as_vector("tau_ext", tau_ext),
        ]

    def wrench(self, R, f_c, r_c, t, with_drag: bool = False) -> SRBWrench:
        """`eq:srb_wrench` in W (about the CoM); `with_drag` adds the propeller reaction torque."""
        name = "srb_wrench_with_drag" if with_drag else "srb_wrench"
        F_net, tau_net = self.functions[name](
            _as_rotation("R", R), _as_vector("f_c", f_c), _as_vector("r_c", r_c), _as_vector("t", t)
        )
        return SRBWrench(F_net=F_net.full()[:, 0], tau_net=tau_net.full()[:, 0])

    def dynamics(self, p, v, R, omega, f_c, t, r_c, F_ext=None, tau_ext=None) -> SRBStateDerivative:
        """Continuous-time state derivative; optional external wrench F_ext (N), tau_ext (N m), both W."""
        args = self._state_args(p, v, R, omega) + self._input_args(f_c, t, r_c)
        extra = self._disturbance_args(F_ext, tau_ext)
        if extra is None:
            out = self.functions["srb_dynamics"](*args)
        else:
            out = self.functions["srb_dynamics_disturbed"](*args, *extra)
        p_dot, v_dot, R_dot, omega_dot = (o.full() for o in out)
        return SRBStateDerivative(p_dot=p_dot[:, 0], v_dot=v_dot[:, 0], R_dot=R_dot, omega_dot=omega_dot[:, 0])

    def step(self, p, v, R, omega, f_c, t, r_c, dt, F_ext=None, tau_ext=None) -> SRBState:
        """One RKMK4 step of dt seconds with inputs held constant; optional external wrench (W)."""
        args = self._state_args(p, v, R, omega) + self._input_args(f_c, t, r_c)
        dt = _as_dt(dt)
        extra = self._disturbance_args(F_ext, tau_ext)
        if extra is None:
            out = self.functions["srb_step"](*args, dt)
        else:
            out = self.functions["srb_step_disturbed"](*args, *extra, dt)
        p_n, v_n, R_n, omega_n = (o.full() for o in out)
        return SRBState(p=p_n[:, 0], v=v_n[:, 0], R=R_n, omega=omega_n[:, 0])

    def create_stepper(self) -> "SRBStepper":
        """A workspace that evaluates `srb_step_packed` in place (a few microseconds per step)."""
        return SRBStepper(self)

    def linearize(self, p, v, R, omega, f_c, t, r_c) -> SRBLinearization:
        """Continuous-time (A_c, B_c) about the given state and input (see module docstring)."""
        args = self._state_args(p, v, R, omega) + self._input_args(f_c, t, r_c)
        A, B = self.functions["srb_linearization"](*args)
        return SRBLinearization(A=A.full(), B=B.full(), dt=None)

    def linearize_step(self, p, v, R, omega, f_c, t, r_c, dt) -> SRBLinearization:
        """Discrete (A_d, B_d) of `srb_step` of length dt about the given state and input."""
        args = self._state_args(p, v, R, omega) + self._input_args(f_c, t, r_c)
        dt = _as_dt(dt)
        A, B = self.functions["srb_step_linearization"](*args, dt)
        return SRBLinearization(A=A.full(), B=B.full(), dt=dt)


class SRBStepper:
    """Fast in-place RKMK4 step for one consumer (the simulator): owns its buffers.

    Wraps `srb_step_packed` with a CasADi `FunctionBuffer` bound to numpy
    arrays allocated once, so a step costs one virtual-machine evaluation and
    a few copies instead of the DM conversions of `SRBModel.step`. Packed
    layouts (SI, frames as in `SRBModel`):

    * x (18,) = (p, v, R.ravel() (row-major, numpy's default order), omega)
    * u (15,) = (f_c, t, r_c, F_ext, tau_ext)

    Not thread-safe (one workspace per thread). Inputs are not checked here
    beyond shape, for speed; the result is checked for finiteness.
    """

    def __init__(self, model: SRBModel):
        self.model = model
        self.function = model.functions["srb_step_packed"]
        self._x = np.zeros(18)
        self._u = np.zeros(15)
        self._dt = np.zeros(1)
        self._x_next = np.zeros(18)
        self._buffer, self._evaluate = self.function.buffer()
        self._buffer.set_arg(0, memoryview(self._x))
        self._buffer.set_arg(1, memoryview(self._u))
        self._buffer.set_arg(2, memoryview(self._dt))
        self._buffer.set_res(0, memoryview(self._x_next))

    @staticmethod
    def pack_state(p, v, R, omega) -> np.ndarray:
        """(p, v, R, omega) -> x (18,)."""
        parts = (np.asarray(p, float), np.asarray(v, float), np.asarray(R, float).ravel(), np.asarray(omega, float))
        return np.concatenate(parts)

    @staticmethod
    def unpack_state(x) -> SRBState:
        """x (18,) -> `SRBState` (copies)."""
        x = np.asarray(x, dtype=float)
        return SRBState(p=x[0:3].copy(), v=x[3:6].copy(), R=x[6:15].reshape(3, 3).copy(), omega=x[15:18].copy())

    @staticmethod
    def pack_input(f_c, t, r_c, F_ext=None, tau_ext=None) -> np.ndarray:
        """(f_c, t, r_c[, F_ext, tau_ext]) -> u (15,); missing disturbances are zero."""
        zero = np.zeros(3)
        parts = [f_c, t, r_c, zero if F_ext is None else F_ext, zero if tau_ext is None else tau_ext]
        return np.concatenate([np.asarray(a, dtype=float) for a in parts])

    def step(self, x, u, dt: float) -> np.ndarray:
        """x_next (18,) (a new array) after dt seconds with u held constant."""
        if np.shape(x) != (18,) or np.shape(u) != (15,):
            raise ValueError(f"x must have shape (18,) and u shape (15,) (got {np.shape(x)}, {np.shape(u)})")
        self._x[:] = x
        self._u[:] = u
        self._dt[0] = _as_dt(dt)
        self._evaluate()
        if not np.isfinite(self._x_next).all():
            raise ValueError("srb step produced a non-finite state (non-finite x or u?)")
        return self._x_next.copy()
