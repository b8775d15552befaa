"""The attitude loop of one phase and axis as a model: `LoopModel` from `Params`, its discrete state space.

`loop_model(params, phase, axis, sensing)` records everything the loop is
built from (gains through `hopopt.params.attitude_gains`, the inertia, the
actuator path, the rate and the delays of the sensing preset);
`loop_transfer` and `loop_frequency_response` give the sampled loop exactly
(zero-order hold, fractional delay by the modified z-transform). The
margins of such a model are `hopopt.analysis.stability.margins`; the
modelling choices are in that module's docstring.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import control
import numpy as np
from scipy.linalg import expm
from scipy.optimize import linprog

from hopopt.models.rotors import Rotors
from hopopt.params import Params, attitude_gains
from hopopt.sim.sensing import SensingPreset, preset

PHASES = ("flight", "stance")
AXES = ("roll", "pitch")
_AXIS_INDEX = {"roll": 0, "pitch": 1}
_ACTUATORS = ("rotors", "leg")
_CONTACT = {
    "flight": "none (ballistic flight, the leg swings without reaction on the trunk in the SRB plant)",
    "stance": "foot sticking, leg force realized instantly; moment about the CoM",
}

# --------------------------------------------------------------------------- #
# Input checks and JSON helpers
# --------------------------------------------------------------------------- #


def _real(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number (got {type(value).__name__} {value!r})")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite (got {value!r})")
    return value


def _positive(name: str, value) -> float:
    value = _real(name, value)
    if not value > 0:
        raise ValueError(f"{name} must be positive (got {value!r})")
    return value


def _choice(name: str, value, options) -> str:
    if value not in options:
        raise ValueError(f"{name} must be one of {list(options)} (got {value!r})")
    return value


def _wrap_deg(x: float) -> float:
    """x (deg) moved by whole turns into (-180, 180]."""
    return x - 360.0 * math.ceil((x - 180.0) / 360.0)


def _json_number(x):
    """JSON has no inf/NaN: NaN -> None, +-inf -> "inf" / "-inf", else a float."""
    x = float(x)
    if math.isnan(x):
        return None
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


# --------------------------------------------------------------------------- #
# The loop model
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class LoopModel:
    """Everything one attitude loop is built from (SI units; one axis, body frame).

    inertia_kg_m2: plant inertia about the CoM; K_R (N m/rad), K_omega
    (N m s/rad): the `eq:pd_attitude` gains of this axis as moments;
    tau_rp_max (N m): the controller's moment clamp (not in the linear model);
    actuator: "rotors" (flight, first-order thrust lag rotor_time_constant_s)
    or "leg" (stance, static, rotor_time_constant_s None); actuator_gain: the
    fraction of the commanded moment the allocation realizes; rate_hz: the
    controller rate (ZOH period T = 1 / rate_hz); delay_s: actuation delay
    after the sample (s, any >= 0: whole periods become registers);
    extra_delay_samples: further whole-period delays; reading: how Table I's
    gains were read (`AttitudeGains.reading`);
    sensing: the preset's name; contact: the contact assumption.
    rotor_authority_nm: the symmetric rotor moment saturation of this axis
    (the smaller of the two directions, N m) and rotor_authority_bounds_nm
    (most negative, most positive) N m; None when the actuator is the leg.
    """

    phase: str
    axis: str
    inertia_kg_m2: float
    K_R: float
    K_omega: float
    tau_rp_max: float
    actuator: str
    actuator_gain: float
    rotor_time_constant_s: float | None
    rate_hz: float
    delay_s: float
    extra_delay_samples: int
    reading: str
    sensing: str
    contact: str
    rotor_authority_nm: float | None = None
    rotor_authority_bounds_nm: tuple[float, float] | None = None

    def __post_init__(self):
        _choice("phase", self.phase, PHASES)
        _choice("axis", self.axis, AXES)
        _choice("actuator", self.actuator, _ACTUATORS)
        for name in ("inertia_kg_m2", "K_R", "tau_rp_max", "actuator_gain", "rate_hz"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("K_omega", "delay_s"):
            value = _real(name, getattr(self, name))
            if value < 0:
                raise ValueError(f"{name} must be non-negative (got {value!r})")
            object.__setattr__(self, name, value)
        n = self.extra_delay_samples
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"extra_delay_samples must be a non-negative integer (got {n!r})")
        object.__setattr__(self, "extra_delay_samples", int(n))
        if self.actuator == "rotors":
            if self.rotor_time_constant_s is None:
                raise ValueError("rotor_time_constant_s must be a positive time constant (s) with actuator 'rotors' (got None)")
            object.__setattr__(self, "rotor_time_constant_s", _positive("rotor_time_constant_s", self.rotor_time_constant_s))
        elif self.rotor_time_constant_s is not None:
            raise ValueError(f"rotor_time_constant_s must be None with actuator 'leg' (got {self.rotor_time_constant_s!r})")
        for name in ("reading", "sensing", "contact"):
            if not isinstance(getattr(self, name), str):
                raise TypeError(f"{name} must be a string (got {type(getattr(self, name)).__name__})")
        if self.rotor_authority_nm is not None:
            object.__setattr__(self, "rotor_authority_nm", _positive("rotor_authority_nm", self.rotor_authority_nm))

    @property
    def period_s(self) -> float:
        """T = 1 / rate_hz, s."""
        return 1.0 / self.rate_hz

    def to_json(self) -> dict:
        """The fields as a JSON-ready dict (None stays None)."""
        out = asdict(self)
        if self.rotor_authority_bounds_nm is not None:
            out["rotor_authority_bounds_nm"] = [float(b) for b in self.rotor_authority_bounds_nm]
        return out


def _sensing_delay(sensing) -> tuple[str, float]:
    """(preset name, actuation delay s): the link latency's mean, as `LatencyModel` draws it."""
    if not isinstance(sensing, (str, SensingPreset)):
        raise TypeError(f"sensing must be a preset name or a SensingPreset (got {type(sensing).__name__})")
    chosen = preset(sensing)
    return chosen.name, (chosen.latency_mean if chosen.latency else 0.0)


def _realized_fraction(params: Params, axis: str) -> float:
    """Incremental (roll or pitch) moment the propeller QP realizes per N m commanded, upright (R = I).

    Inside the thrust bounds `eq:prop_residual_lsq` with its regularization
    lambda (`hfa.residual_regularization`) is min ||A dt - tau||^2 + lambda
    ||dt||^2, A = the roll/pitch rows of the body moment map M_t
    (`hopopt.models.rotors.Rotors`), so dt = (A^T A + lambda I)^-1 A^T tau
    and the realized moment is A (A^T A + lambda I)^-1 A^T tau: the fraction
    is that matrix's diagonal entry of the axis (1 - 1.4e-5 by default).
    """
    A = np.asarray(Rotors(params).moment_map_body)[0:2, :]
    lam = params.hfa.residual_regularization
    realized = A @ np.linalg.solve(A.T @ A + lam * np.eye(3), A.T)
    i = _AXIS_INDEX[axis]
    return float(realized[i, i])


def rotor_moment_bounds(params: Params, axis: str) -> tuple[float, float]:
    """(most negative, most positive) body `axis` moment (N m) the rotors can add within `eq:prop_residual_lsq`'s bounds.

    A small LP over the thrust deviations dt (3,) N: -T_base/3 <= dt_i <=
    t_max - T_base/3, -T_base <= sum dt <= T_max - T_base, with the other
    axis' moment held at zero (a pure roll or pitch demand; the QP would
    trade some of it for the other axis otherwise). Relative to the
    baseline T_base/3 per rotor; the body moment map M_t^B holds at any
    attitude.
    """
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    i = _AXIS_INDEX[_choice("axis", axis, AXES)]
    from hopopt.models.rotors import Rotors

    M = np.asarray(Rotors(params).moment_map_body)[0:2, :]
    limits = params.robot.limits
    low, high = -limits.T_base / 3.0, limits.t_max - limits.T_base / 3.0
    collective = dict(A_ub=np.vstack([np.ones(3), -np.ones(3)]), b_ub=[limits.T_max - limits.T_base, limits.T_base])
    extremes = []
    for sign in (-1.0, 1.0):
        result = linprog(-sign * M[i], A_eq=M[1 - i : 2 - i], b_eq=[0.0], bounds=[(low, high)] * 3, method="highs", **collective)
        if result.status != 0:
            raise RuntimeError(f"rotor moment LP failed ({result.message}); dt = 0 is feasible, so this is a solver fault")
        extremes.append(float(M[i] @ result.x))
    return extremes[0], extremes[1]


def _check_inertia(inertia) -> float | None:
    return None if inertia is None else _positive("inertia", inertia)


def loop_model(params: Params, phase: str, axis: str, sensing="realistic", inertia=None, extra_delay_samples: int = 0) -> LoopModel:
    """The attitude loop of `phase` and `axis` as the HFA controller and the SRB plant close it.

    params: `hopopt.params.load()`; phase "flight" | "stance"; axis "roll" |
    "pitch"; sensing: a `hopopt.sim.sensing` preset name or `SensingPreset`
    (its mean link latency is the delay); inertia: plant inertia override
    (kg m^2, this axis; default the diagonal of `robot.inertia`);
    extra_delay_samples: whole controller periods of delay to add.
    """
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    _choice("phase", phase, PHASES)
    i = _AXIS_INDEX[_choice("axis", axis, AXES)]
    inertia = _check_inertia(inertia)
    sensing_name, delay = _sensing_delay(sensing)
    gains = attitude_gains(params, phase)
    flight = phase == "flight"
    bounds = rotor_moment_bounds(params, axis) if flight else None
    return LoopModel(
        phase=phase,
        axis=axis,
        inertia_kg_m2=float(params.robot.inertia[i, i]) if inertia is None else inertia,
        K_R=float(gains.K_R[i]),
        K_omega=float(gains.K_omega[i]),
        tau_rp_max=float(gains.tau_rp_max),
        actuator="rotors" if flight else "leg",
        actuator_gain=_realized_fraction(params, axis) if flight else 1.0,
        rotor_time_constant_s=params.robot.rotors.time_constant if flight else None,
        rate_hz=float(params.hfa.rate_hz),
        delay_s=delay,
        extra_delay_samples=extra_delay_samples,
        reading=gains.reading,
        sensing=sensing_name,
        contact=_CONTACT[phase],
        rotor_authority_nm=min(-bounds[0], bounds[1]) if flight else None,
        rotor_authority_bounds_nm=bounds,
    )


# --------------------------------------------------------------------------- #
# Discretization (ZOH + fractional delay, modified z-transform)
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class _DiscreteLoop:
    """x_{k+1} = Phi x_k + Gamma0 u_{k-n} + Gamma1 u_{k-n-1}, y_k = C x_k (loop return, N m).

    x = (theta rad, omega rad/s[, realized rotor moment N m]); u the moment
    command (N m); n whole-period delays. Phi is upper triangular (each
    state drives only the ones above it), which `response` uses for accuracy.
    """

    Phi: np.ndarray
    Gamma0: np.ndarray
    Gamma1: np.ndarray
    C: np.ndarray
    rates: np.ndarray  # diagonal of the continuous A (1/s): Phi_ii = exp(rates_i T)
    n_whole: int
    fractional: bool
    T: float

    def response(self, omega) -> np.ndarray:
        """L(e^{j omega T}) at omega (rad/s, array), complex."""
        w = np.atleast_1d(np.asarray(omega, dtype=float))
        z = np.exp(1j * w * self.T)
        # z - Phi_ii without cancellation: (e^{jwT} - 1) - (e^{aT} - 1), both computed directly.
        z_minus_1 = 2j * np.sin(0.5 * w * self.T) * np.exp(0.5j * w * self.T)
        M = np.broadcast_to(-self.Phi.astype(complex), (len(w),) + self.Phi.shape).copy()
        diag = z_minus_1[:, None] - np.expm1(self.rates * self.T)[None, :]
        idx = np.arange(len(self.rates))
        M[:, idx, idx] = diag
        rhs = self.Gamma0[None, :] + self.Gamma1[None, :] / z[:, None]
        x = np.linalg.solve(M, rhs[..., None])[..., 0]
        return (x @ self.C) * z ** (-self.n_whole)

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) of the augmented state (x, u_{k-1}, ..., u_{k-m}), m = n + (1 if a fraction)."""
        nx = len(self.C)
        m = self.n_whole + (1 if self.fractional else 0)
        A = np.zeros((nx + m, nx + m))
        B = np.zeros(nx + m)
        A[:nx, :nx] = self.Phi
        if m == 0:
            B[:nx] = self.Gamma0
        else:
            B[nx] = 1.0  # u_{k-1} <- u_k
            for j in range(1, m):
                A[nx + j, nx + j - 1] = 1.0  # u_{k-j-1} <- u_{k-j}
            # u_{k-n} is the input itself (n = 0) or register n.
            if self.n_whole == 0:
                B[:nx] = self.Gamma0
            else:
                A[:nx, nx + self.n_whole - 1] = self.Gamma0
            if self.fractional:
                A[:nx, nx + self.n_whole] = self.Gamma1
        C = np.concatenate([self.C, np.zeros(m)])
        return A, B, C


def _continuous_plant(model: LoopModel) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of theta'' = tau / I with tau the realized moment (lagged for rotors)."""
    g, I = model.actuator_gain, model.inertia_kg_m2
    if model.actuator == "leg":
        return np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([0.0, g / I])
    tau_r = model.rotor_time_constant_s
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0 / I], [0.0, 0.0, -1.0 / tau_r]])
    return A, np.array([0.0, 0.0, g / tau_r])


def _held_input(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A h}, int_0^h e^{A s} ds B) from one exponential of the augmented matrix."""
    n = len(B)
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n] = A, B
    E = expm(aug * h)
    return E[:n, :n], E[:n, n]


def _delay_split(model: LoopModel) -> tuple[int, float]:
    """(whole periods, fraction d in [0, T)) of the total delay."""
    T = model.period_s
    ratio = model.delay_s / T
    whole = math.floor(ratio + 1e-12)  # a delay of exactly k T (up to round-off) is k whole periods
    fraction = max(0.0, model.delay_s - whole * T)
    if fraction < 1e-12 * T:
        fraction = 0.0
    return whole + model.extra_delay_samples, fraction


def _discretize(model: LoopModel) -> _DiscreteLoop:
    A, B = _continuous_plant(model)
    T = model.period_s
    n_whole, d = _delay_split(model)
    Phi, _ = _held_input(A, B, T)
    E0, Gamma0 = _held_input(A, B, T - d)
    _, Gamma_d = _held_input(A, B, d) if d > 0 else (None, np.zeros(len(B)))
    C = np.zeros(len(B))
    C[0], C[1] = model.K_R, model.K_omega
    return _DiscreteLoop(Phi, Gamma0, E0 @ Gamma_d, C, np.diag(A).copy(), n_whole, d > 0, T)


def loop_transfer(model: LoopModel) -> control.StateSpace:
    """The discrete loop L (dt = 1 / rate_hz), broken at the moment command.

    Input "tau_cmd" (N m, the moment command into the actuator path), output
    "tau_return" = K_R theta + K_omega omega (N m); the controller closes the
    loop as tau_cmd = -tau_return, so the closed loop is
    `control.feedback(L, 1)` (negative feedback). States: theta (rad), omega
    (rad/s), the realized rotor moment (N m, flight only) and the delayed
    commands u_{k-1}, ... (N m).
    """
    if not isinstance(model, LoopModel):
        raise TypeError(f"model must be a LoopModel (got {type(model).__name__})")
    loop = _discretize(model)
    A, B, C = loop.state_space()
    names = ["theta", "omega", "tau_rotor"][: len(loop.C)]
    names += [f"u_prev_{j}" for j in range(1, A.shape[0] - len(names) + 1)]
    return control.ss(
        A, B[:, None], C[None, :], np.zeros((1, 1)), loop.T, inputs=["tau_cmd"], outputs=["tau_return"], states=names
    )


def loop_frequency_response(model: LoopModel, frequency_hz) -> np.ndarray:
    """Exact L(e^{j 2 pi f T}) (complex, same shape as frequency_hz) of `loop_transfer(model)`."""
    if not isinstance(model, LoopModel):
        raise TypeError(f"model must be a LoopModel (got {type(model).__name__})")
    f = np.asarray(frequency_hz, dtype=float)
    return _discretize(model).response(2 * np.pi * f.ravel()).reshape(f.shape)
