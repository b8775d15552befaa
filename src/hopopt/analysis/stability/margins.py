"""Linearized attitude-loop margins of the HFA controller (`eq:pd_attitude`), built from `Params`.

For one phase ("flight", "stance") and one axis ("roll", "pitch") the loop
is modelled as the controller and the SRB plant close it in the simulator
(`hopopt.sim.loop.simulate`), in its linear region:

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
The model itself (`LoopModel`, its state space) is `hopopt.analysis.stability.loops`;
`hopopt.analysis.stability.vertical` linearizes `eq:push_impedance_energy`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import brentq

from hopopt.analysis.stability.loops import (
    AXES,
    PHASES,
    LoopModel,
    _AXIS_INDEX,
    _DiscreteLoop,
    _choice,
    _discretize,
    _json_number,
    _positive,
    _wrap_deg,
    loop_frequency_response,
    loop_model,
    loop_transfer,
    rotor_moment_bounds,
)
from hopopt.params import Params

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

_POINTS_PER_DECADE = 400
# The grid starts this far below the slowest loop frequency, where the phase is on the
# double integrator's -180 deg asymptote to well under a degree.
_GRID_START_FRACTION = 1e-3
# The grid ends this far below Nyquist: at z = -1 exactly the response is real, and
# whether a phase of -180 there "crosses" is decided separately (`_phase_crossover`).
_NYQUIST_GAP = 1e-7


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

