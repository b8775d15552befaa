"""Linearized attitude-loop margins of the HFA controller (`eq:pd_attitude`), built from `Params`.

For one phase ("flight", "stance") and one axis ("roll", "pitch") the loop
is modelled as the controller and the SRB plant close it in the simulator
(`hopopt.sim.integrator.simulate`), in its linear region:

* **Controller**: the PD of `eq:pd_attitude` about upright,
  u_k = -K_R theta_k - K_omega omega_k (N m), gains from
  `hopopt.params.attitude_gains` only; omega is the gyro's (measured, not a
  differentiated angle). Sampled at `hfa.rate_hz` with a zero-order hold.
  The moment clamp `tau_rp_max` is outside the linear region (reported).
* **Delay**: the actuation computed from the sample at t_k is applied at
  t_k + delay (`hopopt.sim.sensing.LatencyModel`): 0 with the "ideal"
  preset, `latency_mean` (0.2 ms) with "realistic" (the per-tick log-normal
  jitter is replaced by its mean). The controller's compute time is not a
  delay in the simulator. A fractional delay 0 <= d < T is exact in
  discrete time (modified z-transform: x_{k+1} = Phi x_k + Gamma0 u_k +
  Gamma1 u_{k-1}); whole samples (d >= T, or `extra_delay_samples`) are
  z^-1 registers.
* **Actuator**: flight: the rotors; the propeller QP `eq:prop_residual_lsq`
  realizes the commanded (roll, pitch) moment (`actuator_gain`, the
  incremental fraction the allocator realizes at the upright hover
  attitude: 1 - lambda / sigma^2 of its 1e-6 regularization, i.e. 1 - 1.4e-5)
  and each thrust follows the first-order lag `rotors.time_constant`
  (`hopopt.sim.actuators`), so the realized moment does too. Stance: the
  leg QP `eq:stance_force_qp` realizes the moment through the contact force
  in the same tick (torque-source hip motors, massless leg links, foot
  sticking), so the actuator path is a static gain of 1 and the residual to
  the rotors is zero in the linear region. Neglected there: the hip
  armature's own (fast) dynamics, which the SRB plant keeps.
* **Plant**: I s^2 theta = tau about the CoM, I the centroidal roll or pitch
  inertia (`robot.inertia` diagonal): the inertia the SRB plant's trunk
  rotates with in both phases (in stance the foot is a point contact that
  only supplies the force). `inertia=` overrides it (e.g. the multibody
  plant's stance inertia); the controller's gains do not change with it.

Margins (`margins`) come from the exact discrete frequency response on a
dense log grid up to the Nyquist frequency, crossings refined with brentq;
the closed-loop poles decide `stable`. `control.margin` is not used: the
double integrator's phase is -180 deg as w -> 0, which it reports as a phase
crossover. Flight loops also get the rotor moment authority (the largest
roll or pitch moment within the thrust bounds of `eq:prop_residual_lsq`) and,
when unstable, the describing-function limit cycle of that saturation.
`hopopt.analysis.stability.vertical` linearizes `eq:push_impedance_energy`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import control
import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq, linprog

from hopopt.models.rotors import Rotors
from hopopt.params import Params, attitude_gains
from hopopt.sim.sensing import SensingPreset, preset

__all__ = [
    "PHASES",
    "AXES",
    "LoopModel",
    "loop_model",
    "loop_transfer",
    "loop_frequency_response",
    "frequency_grid_hz",
    "LimitCycle",
    "LoopMargins",
    "margins",
    "all_margins",
    "save_margin_figures",
    "rotor_moment_bounds",
    "saturation_describing_function",
]

PHASES = ("flight", "stance")
AXES = ("roll", "pitch")
_AXIS_INDEX = {"roll": 0, "pitch": 1}
_ACTUATORS = ("rotors", "leg")
_CONTACT = {
    "flight": "none (ballistic flight, the leg swings without reaction on the trunk in the SRB plant)",
    "stance": "foot sticking, leg force realized instantly; moment about the CoM",
}
_POINTS_PER_DECADE = 400
# The grid starts this far below the slowest loop frequency, where the phase is on the
# double integrator's -180 deg asymptote to well under a degree.
_GRID_START_FRACTION = 1e-3
# The grid ends this far below Nyquist: at z = -1 exactly the response is real, and
# whether a phase of -180 there "crosses" is decided separately (`_phase_crossover`).
_NYQUIST_GAP = 1e-7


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


# --------------------------------------------------------------------------- #
# Margins
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class LimitCycle:
    """Describing-function prediction of a saturated unstable loop.

    saturation_nm: the symmetric saturation level (N m) of the moment
    command; frequency_hz: the phase crossover; amplitude_nm: amplitude of
    the commanded moment (the saturation's input) where N(A) |L| = 1.
    """

    saturation_nm: float
    frequency_hz: float
    amplitude_nm: float

    def to_json(self) -> dict:
        return {k: _json_number(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class LoopMargins:
    """Margins, closed-loop poles and the saturation behaviour of one `LoopModel`.

    gain_margin_db: -20 log10 |L| at the phase crossover (+inf: none; -inf:
    the phase is below -180 deg from the lowest frequency on, so no gain
    reduction stabilizes the loop); phase_margin_deg: 180 + phase at the
    (highest) gain crossover, in (-180, 180] (NaN: |L| never crosses 1 below
    Nyquist); crossover_hz (NaN: none), phase_crossover_hz (+inf: none; 0: the
    -inf case above). stable: every closed-loop pole (z-plane, complex array)
    inside the unit circle. dominant_pole: the one of largest |z| (upper half
    plane of a pair); dominant_rate_per_s = ln|z| / T (envelope growth > 0,
    decay < 0); dominant_frequency_hz = angle(z) / (2 pi T).
    rotor_authority_nm: the model's symmetric rotor saturation (None: leg);
    limit_cycle: the describing-function prediction (None when stable or
    when no amplitude balances the loop).
    """

    model: LoopModel
    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float
    phase_crossover_hz: float
    stable: bool
    closed_loop_poles: np.ndarray
    dominant_pole: complex
    dominant_rate_per_s: float
    dominant_frequency_hz: float
    rotor_authority_nm: float | None
    limit_cycle: LimitCycle | None

    def to_json(self) -> dict:
        """JSON-ready: NaN -> None, +-inf -> "inf" / "-inf"; poles as [[re, im], ...]."""
        return {
            "gain_margin_db": _json_number(self.gain_margin_db),
            "phase_margin_deg": _json_number(self.phase_margin_deg),
            "crossover_hz": _json_number(self.crossover_hz),
            "phase_crossover_hz": _json_number(self.phase_crossover_hz),
            "stable": bool(self.stable),
            "model": self.model.to_json(),
            "closed_loop_poles": [[float(p.real), float(p.imag)] for p in self.closed_loop_poles],
            "dominant_rate_per_s": _json_number(self.dominant_rate_per_s),
            "dominant_frequency_hz": _json_number(self.dominant_frequency_hz),
            "rotor_authority_nm": None if self.rotor_authority_nm is None else float(self.rotor_authority_nm),
            "limit_cycle": None if self.limit_cycle is None else self.limit_cycle.to_json(),
        }


def _frequency_grid(model: LoopModel) -> np.ndarray:
    """Log grid (rad/s) from well below the loop's slowest frequency to just below Nyquist."""
    g_over_I = model.actuator_gain / model.inertia_kg_m2
    scales = [math.sqrt(model.K_R * g_over_I)]
    if model.K_omega > 0:
        scales.append(model.K_omega * g_over_I)
    if model.rotor_time_constant_s is not None:
        scales.append(1.0 / model.rotor_time_constant_s)
    nyquist = math.pi * model.rate_hz
    top = nyquist * (1 - _NYQUIST_GAP)
    bottom = min(_GRID_START_FRACTION * min(scales), 1e-3 * nyquist)
    n = int(math.ceil(_POINTS_PER_DECADE * math.log10(top / bottom))) + 1
    return np.geomspace(bottom, top, n)


def frequency_grid_hz(model: LoopModel) -> np.ndarray:
    """The log frequency grid (Hz) `margins` evaluates `model` on: 400 points a decade up to just below Nyquist."""
    if not isinstance(model, LoopModel):
        raise TypeError(f"model must be a LoopModel (got {type(model).__name__})")
    return _frequency_grid(model) / (2 * math.pi)


def _unwrapped_phase_deg(L: np.ndarray) -> np.ndarray:
    """Unwrapped phase, shifted by whole turns so it starts on the -180 deg double-integrator asymptote."""
    phase = np.degrees(np.unwrap(np.angle(L)))
    return phase - 360.0 * np.round((phase[0] + 180.0) / 360.0)


def _gain_crossover(loop: _DiscreteLoop, w: np.ndarray, magnitude: np.ndarray) -> float:
    """Highest omega (rad/s) where |L| crosses 1 (brentq on log|L|), NaN if none."""
    log_mag = np.log(magnitude)
    hits = np.nonzero(np.sign(log_mag[:-1]) != np.sign(log_mag[1:]))[0]
    if len(hits) == 0:
        return math.nan
    i = hits[-1]
    return brentq(lambda x: math.log(abs(loop.response(x)[0])), w[i], w[i + 1], xtol=1e-14 * w[i], rtol=1e-15)


def _phase_crossover(loop: _DiscreteLoop, w: np.ndarray, phase: np.ndarray) -> float:
    """Lowest omega (rad/s) where the phase falls through -180 deg (mod 360) above the low-frequency asymptote.

    0 if the phase starts below -180 (lags beat the PD lead at w -> 0), inf
    if it never falls through. Falling onto -180 exactly at Nyquist (the
    response is real there) counts as a crossing at Nyquist.
    """
    if phase[0] < -180.0:
        return 0.0
    level = np.floor((phase + 180.0) / 360.0)
    hits = np.nonzero(level[1:] < level[:-1])[0]
    if len(hits) == 0:
        nyquist = math.pi / loop.T
        at_nyquist = 180.0 * round(phase[-1] / 180.0)
        if (at_nyquist + 180.0) % 360.0 == 0.0 and phase[-1] > at_nyquist:
            return nyquist
        return math.inf
    i = hits[0]
    target = -180.0 + 360.0 * level[i]

    def above(x):  # phase - target, continuous across the bracket (wrapped near 0)
        return (math.degrees(np.angle(loop.response(x)[0])) - target + 180.0) % 360.0 - 180.0

    return brentq(above, w[i], w[i + 1], xtol=1e-14 * w[i], rtol=1e-15)


def _poles(loop: _DiscreteLoop) -> np.ndarray:
    A, B, C = loop.state_space()
    poles = np.linalg.eigvals(A - np.outer(B, C))  # u = -y = -C x
    ordered = poles[np.lexsort((-poles.imag, -np.abs(poles)))]  # largest |z| first
    ordered.setflags(write=False)
    return ordered


def _dominant(poles: np.ndarray) -> complex:
    radius = np.abs(poles)
    candidates = poles[radius >= radius.max() * (1 - 1e-12)]
    return complex(candidates[np.argmax(candidates.imag)])


def saturation_describing_function(amplitude, level) -> float:
    """N(A) of a symmetric saturation at +-level for a sine of amplitude A (both N m): 1 for A <= level."""
    amplitude, level = _positive("amplitude", amplitude), _positive("level", level)
    if amplitude <= level:
        return 1.0
    r = level / amplitude
    return (2.0 / math.pi) * (math.asin(r) + r * math.sqrt(1.0 - r * r))


def _limit_cycle(model: LoopModel, loop: _DiscreteLoop, w_pc: float) -> LimitCycle | None:
    """Harmonic balance N(A) |L(w_pc)| = 1 for the moment saturation of the actuator path.

    The saturation is the rotor authority in flight (its symmetric part, the
    smaller direction, if the bounds are asymmetric) capped by tau_rp_max; in
    stance the controller's tau_rp_max (the leg's own friction and torque
    bounds depend on the vertical force and are not modelled).
    """
    if not (0.0 < w_pc < math.inf):
        return None
    gain = abs(loop.response(w_pc)[0])
    if gain <= 1.0:
        return None
    level = model.tau_rp_max if model.rotor_authority_nm is None else min(model.tau_rp_max, model.rotor_authority_nm)
    target = 1.0 / gain
    upper = level
    while saturation_describing_function(upper, level) > target:
        upper *= 2.0
    amplitude = brentq(lambda a: saturation_describing_function(a, level) - target, level, upper, rtol=1e-13)
    return LimitCycle(saturation_nm=level, frequency_hz=w_pc / (2 * math.pi), amplitude_nm=amplitude)


def margins(model: LoopModel) -> LoopMargins:
    """Gain and phase margins, crossovers, closed-loop poles and the limit cycle of `model` (see `LoopMargins`)."""
    if not isinstance(model, LoopModel):
        raise TypeError(f"model must be a LoopModel (got {type(model).__name__})")
    loop = _discretize(model)
    w = _frequency_grid(model)
    L = loop.response(w)
    phase = _unwrapped_phase_deg(L)
    w_c = _gain_crossover(loop, w, np.abs(L))
    if math.isnan(w_c):
        pm = math.nan
    else:
        pm = _wrap_deg(180.0 + math.degrees(np.angle(loop.response(w_c)[0])))
    w_pc = _phase_crossover(loop, w, phase)
    if w_pc == 0.0:
        gm = -math.inf
    elif math.isinf(w_pc):
        gm = math.inf
    else:
        gm = -20.0 * math.log10(abs(loop.response(w_pc)[0]))
    poles = _poles(loop)
    stable = bool(np.all(np.abs(poles) < 1.0))
    z_dom = _dominant(poles)
    T = loop.T
    return LoopMargins(
        model=model,
        gain_margin_db=gm,
        phase_margin_deg=pm,
        crossover_hz=w_c / (2 * math.pi),
        phase_crossover_hz=w_pc / (2 * math.pi),
        stable=stable,
        closed_loop_poles=poles,
        dominant_pole=z_dom,
        dominant_rate_per_s=math.log(abs(z_dom)) / T if abs(z_dom) > 0 else -math.inf,
        dominant_frequency_hz=math.atan2(z_dom.imag, z_dom.real) / (2 * math.pi * T),
        rotor_authority_nm=model.rotor_authority_nm,
        limit_cycle=None if stable else _limit_cycle(model, loop, w_pc),
    )


def _inertia_for(inertia, phase: str, axis: str) -> float | None:
    """The override for one loop: None, a number (both axes), a (roll, pitch) pair, or a mapping by phase of those."""
    if isinstance(inertia, dict):
        unknown = set(inertia) - set(PHASES)
        if unknown:
            raise ValueError(f"inertia: unknown phase key(s) {sorted(unknown)}; allowed {list(PHASES)}")
        inertia = inertia.get(phase)
    if inertia is None or isinstance(inertia, (int, float, np.integer, np.floating)):
        return inertia
    try:
        pair = np.asarray(inertia, dtype=float)
    except (TypeError, ValueError):
        pair = np.zeros(0)
    if pair.shape != (2,):
        raise ValueError(f"inertia must be a number, a (roll, pitch) pair or a dict by phase (got {inertia!r})")
    return float(pair[_AXIS_INDEX[axis]])


def all_margins(params: Params, phases=PHASES, sensing="realistic", inertia=None) -> dict[str, dict[str, LoopMargins]]:
    """`margins(loop_model(...))` for every phase in `phases` and both axes: result[phase][axis].

    inertia: None (the robot's), a number (kg m^2, both axes and phases), a
    (roll, pitch) pair, or a dict {phase: number | pair} (phases left out
    keep the robot's).
    """
    if isinstance(phases, str):
        phases = (phases,)
    for phase in phases:
        _choice("phases entry", phase, PHASES)
    return {
        phase: {axis: margins(loop_model(params, phase, axis, sensing, _inertia_for(inertia, phase, axis))) for axis in AXES}
        for phase in phases
    }


def save_margin_figures(results: dict, out_dir, stem: str = "margins") -> list:
    """Bode and Nyquist figures of `all_margins`' result, PNG and PDF, all written or none.

    See `hopopt.analysis.stability.margin_figures.save_margin_figures` (the
    drawing lives there; imported on call because it imports this module).
    """
    from hopopt.analysis.stability.margin_figures import save_margin_figures as save

    return save(results, out_dir, stem)

