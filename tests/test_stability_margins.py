"""Attitude-loop margins (`hopopt.analysis.stability.margins`): hand-solved loops, python-control, the simulator, physics."""

from __future__ import annotations

import json
import math
import warnings

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import hopopt.analysis.stability.margins as M
import hopopt.analysis.stability.vertical as VL
from hopopt import params as params_module
from hopopt.hfa import HFAController
from hopopt.timing import ZERO_TIMING  # the loop models carry the link delay, not a compute latency
from hopopt.sim import simulate
from hopopt.sim.sensing import SensingPreset


def _model(**changes) -> M.LoopModel:
    """A stance-like loop built directly: leg actuator, gain 1, no lag, 500 Hz, no delay."""
    fields = dict(
        phase="stance", axis="roll", inertia_kg_m2=0.045, K_R=100.0, K_omega=1.0, tau_rp_max=30.0,
        actuator="leg", actuator_gain=1.0, rotor_time_constant_s=None, rate_hz=500.0, delay_s=0.0,
        extra_delay_samples=0, reading="moment", sensing="custom", contact="foot sticking (test)",
    )  # fmt: skip
    fields.update(changes)
    return M.LoopModel(**fields)


def _rotor_model(**changes) -> M.LoopModel:
    """A flight-like loop: rotors with a 30 ms lag, the per-inertia reading of Table I's flight gains."""
    fields = dict(phase="flight", K_R=2.7, K_omega=1.8, tau_rp_max=25.0, actuator="rotors", rotor_time_constant_s=0.03, delay_s=2e-4)
    fields.update(changes)
    return _model(**fields)


def _read_as(params, reading):
    """Both phases' Table I attitude gains read as `reading` ("moment" or "per_inertia")."""
    return params_module.with_gain_reading(params_module.with_gain_reading(params, "flight", reading), "stance", reading)


# --------------------------------------------------------------------------- #
# 1. Textbook loops solved by hand
# --------------------------------------------------------------------------- #


def test_double_integrator_pd_one_sample_delay_matches_closed_form():
    """L(z) = z^-1 [K_R T^2 (z+1)/2 + K_w T (z-1)] / (I (z-1)^2): crossover, PM and GM by brentq on the formula."""
    K_R, K_w, I, T = 100.0, 1.0, 0.045, 0.002
    model = _model(extra_delay_samples=1)

    def L(w):
        z = np.exp(1j * w * T)
        return (K_R * T**2 * (z + 1) / 2 + K_w * T * (z - 1)) / (I * (z - 1) ** 2) / z

    w_c = brentq(lambda w: abs(L(w)) - 1.0, 1.0, 500.0, xtol=1e-14)
    pm = 180.0 + math.degrees(np.angle(L(w_c)))
    # The phase rises from -180 deg (lead), then the delay pulls it through -180 again (angle wraps to +180).
    w_pc = brentq(lambda w: np.angle(L(w)) - math.pi * np.sign(np.angle(L(w))), 1.2 * w_c, 0.999 * math.pi / T, xtol=1e-14)
    gm = -20 * math.log10(abs(L(w_pc)))

    result = M.margins(model)
    assert result.crossover_hz * 2 * math.pi == pytest.approx(w_c, rel=1e-6)
    assert result.phase_margin_deg == pytest.approx(pm, abs=1e-6)
    assert result.phase_crossover_hz * 2 * math.pi == pytest.approx(w_pc, rel=1e-6)
    assert result.gain_margin_db == pytest.approx(gm, abs=1e-6)
    # The state-space model is the same transfer function.
    f = np.array([0.3, 3.0, 30.0, 200.0])
    assert M.loop_frequency_response(model, f) == pytest.approx(L(2 * np.pi * f), rel=1e-9)


@pytest.mark.parametrize("delay", [0.0, 0.31234e-3, 1.7e-3])
def test_continuous_limit_matches_pd_double_integrator_formula(delay):
    """T = 1e-5: omega_c^2 = (K_w^2 + sqrt(K_w^4 + 4 I^2 K_R^2)) / (2 I^2), PM = atan(K_w w_c / K_R) - w_c (d + T/2)."""
    K_R, K_w, I, T = 100.0, 1.0, 0.045, 1e-5
    result = M.margins(_model(rate_hz=1.0 / T, delay_s=delay))
    w_c = math.sqrt((K_w**2 + math.sqrt(K_w**4 + 4 * I**2 * K_R**2)) / (2 * I**2))
    pm = math.degrees(math.atan(K_w * w_c / K_R) - w_c * (delay + T / 2))
    assert result.crossover_hz * 2 * math.pi == pytest.approx(w_c, rel=1e-5)
    assert result.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert result.stable


def test_fractional_delay_is_exact_between_whole_samples():
    """A delay of exactly one period equals one extra sample; a fraction lies strictly between."""
    T = 0.002
    one_period = M.margins(_model(delay_s=T))
    one_sample = M.margins(_model(extra_delay_samples=1))
    assert one_period.phase_margin_deg == pytest.approx(one_sample.phase_margin_deg, abs=1e-9)
    assert np.sort_complex(one_period.closed_loop_poles) == pytest.approx(np.sort_complex(one_sample.closed_loop_poles), abs=1e-12)
    half = M.margins(_model(delay_s=0.5 * T))
    assert one_sample.phase_margin_deg < half.phase_margin_deg < M.margins(_model()).phase_margin_deg
    # 1.5 periods = one whole sample + a half-period fraction.
    assert M.margins(_model(delay_s=1.5 * T)).phase_margin_deg == pytest.approx(
        M.margins(_model(delay_s=0.5 * T, extra_delay_samples=1)).phase_margin_deg, abs=1e-9
    )


# --------------------------------------------------------------------------- #
# 2. python-control on the same state-space model
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("gains", [dict(K_R=2.7, K_omega=1.8), dict(K_R=60.0, K_omega=40.0)])
def test_against_python_control(gains):
    """With the rotor lag: PM, crossover and the (non-spurious) phase crossover agree; closed-loop poles agree."""
    model = _rotor_model(**gains)
    result = M.margins(model)
    L = M.loop_transfer(model)
    assert L.dt == pytest.approx(0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # python-control warns about the poles on the unit circle
        gm, pm, _, w_pc, w_gc, _ = control.stability_margins(L, returnall=True)
    assert result.phase_margin_deg == pytest.approx(pm[-1], abs=1e-5)
    assert result.crossover_hz * 2 * math.pi == pytest.approx(w_gc[-1], rel=1e-7)
    # python-control also lists "phase crossovers" near w = 0 (the double integrator's -180 deg
    # asymptote, with gain margins of ~1e-11): why margins() does not use it. Compare the real one.
    real = w_pc > 1.0
    assert result.phase_crossover_hz * 2 * math.pi == pytest.approx(w_pc[real][0], rel=1e-7)
    assert result.gain_margin_db == pytest.approx(20 * math.log10(gm[real][0]), abs=1e-5)
    closed = control.feedback(L, 1).poles()
    assert np.sort_complex(result.closed_loop_poles) == pytest.approx(np.sort_complex(closed), abs=1e-10)
    f = np.geomspace(0.1, 249.0, 7)
    assert M.loop_frequency_response(model, f) == pytest.approx(L(np.exp(2j * np.pi * f * 0.002)).ravel(), rel=1e-8)


# --------------------------------------------------------------------------- #
# 3. The loop model reproduces the simulator
# --------------------------------------------------------------------------- #

ROLL_STEP = """name = "roll_step"
duration_s = 0.7
seed = 0
sensing = "ideal"
[initial]
apex_height_m = 3.0
rpy_deg = [0.3, 0.0, 0.0]
[command]
t_s = [0.0]
v_x_mps = [0.0]
v_y_mps = [0.0]
[[terrain]]
name = "floor"
law = "rigid"
mu = 0.8
"""


def _small_flight_gains(params, K_R, K_omega):
    """params with the flight gains giving K_R (N m/rad), K_omega (N m s/rad), whatever the reading."""
    gains = params_module.attitude_gains(params, "flight")
    scale = gains.K_R[0] / params.hfa.K_R_flight  # 1 ("moment") or the roll inertia ("per_inertia")
    # The swing-reaction feedforward adds the (tiny) hip PD torques' reaction moment, a path the
    # loop model leaves out; off here so that the trace compares the attitude loop alone.
    changed = params_module.with_values(params, {"hfa.K_R_flight": K_R / scale, "hfa.K_omega_flight": K_omega / scale,
                                                 "hfa.swing_reaction_feedforward": 0.0})
    assert params_module.attitude_gains(changed, "flight").K_R == pytest.approx([K_R, K_R])
    return changed


def _linear_roll(model: M.LoopModel, n: int, roll0: float) -> np.ndarray:
    """Closed-loop theta_k of the analysis model from theta_0 = roll0, everything else at rest."""
    L = M.loop_transfer(model)
    A_cl = np.asarray(L.A) - np.asarray(L.B) @ np.asarray(L.C)
    x = np.zeros(A_cl.shape[0])
    x[0] = roll0
    out = np.empty(n)
    for k in range(n):
        out[k], x = x[0], A_cl @ x
    return out


@pytest.mark.parametrize("latency", [None, 1.5e-3])
def test_flight_roll_step_in_the_simulator_decays_at_the_dominant_pole(params, tmp_path, latency):
    """HFAController + SRB plant, 0.3 deg roll step at a 3 m apex, propellers unsaturated: the roll follows the model.

    K_R = 6 N m/rad, K_omega = 1.2 N m s/rad keep the moment demand below
    0.032 N m, inside the rotors' min-norm region (no thrust bound touched).
    `latency` None: ideal sensing; a number: true state with a constant link
    delay (log-normal with p99 = mean), which the model must carry to match.
    """
    changed = _small_flight_gains(params, 6.0, 1.2)
    scenario = tmp_path / "roll_step.toml"
    scenario.write_text(ROLL_STEP)
    sensing = "ideal"
    if latency is not None:  # p99 = mean: the log-normal collapses to a constant delay
        sensing = SensingPreset("constant_latency", False, True, latency_mean=latency, latency_p99=latency)
    log = simulate(changed, str(scenario), HFAController(changed, timing=ZERO_TIMING), sensing=sensing, progress=False).log
    assert not log["in_contact"].any() and not np.any(log["diag_thrust_bound_active"])
    t, roll = log["t"], log["roll"]
    roll0 = math.radians(0.3)

    model = M.loop_model(changed, "flight", "roll", sensing=sensing)
    result = M.margins(model)
    assert result.stable and result.dominant_pole.imag == 0.0  # a real dominant pole: log|roll| is a line
    window = (t >= 0.35) & (t <= 0.7)
    rate = np.polyfit(t[window], np.log(np.abs(roll[window])), 1)[0]
    assert rate == pytest.approx(result.dominant_rate_per_s, rel=0.10)
    # Stronger: the whole trace is the model's, to 1e-4 of the step (sin(e_R) and RK4 are the rest) ...
    assert np.max(np.abs(_linear_roll(model, len(t), roll0) - roll)) < 1e-4 * roll0
    if latency is not None:
        # ... and only with the delay in the model: without it the trace is 50x further off.
        no_delay = M.loop_model(changed, "flight", "roll", sensing="ideal")
        assert np.max(np.abs(_linear_roll(no_delay, len(t), roll0) - roll)) > 2e-3 * roll0


def test_flight_limit_cycle_in_the_simulator_matches_the_describing_function(params, tmp_path):
    """Table I's flight gains as N m/rad, realistic sensing: the thrusts ring between 0 and t_max at the predicted cycle."""
    moment = params_module.with_gain_reading(params, "flight", "moment")
    scenario = tmp_path / "long_drop.toml"
    scenario.write_text(
        ROLL_STEP.replace("duration_s = 0.7", "duration_s = 1.35")
        .replace("apex_height_m = 3.0", "apex_height_m = 10.0")
        .replace("rpy_deg = [0.3, 0.0, 0.0]", "rpy_deg = [2.0, 0.0, 0.0]")
    )  # fmt: skip
    log = simulate(moment, str(scenario), HFAController(moment, timing=ZERO_TIMING), sensing="realistic", progress=False).log
    assert not log["in_contact"].any()
    cycle = M.margins(M.loop_model(moment, "flight", "roll")).limit_cycle
    settled = log["t"] > 0.6
    demand = log["diag_tau_b_des"][settled, 0]
    spectrum = np.abs(np.fft.rfft((demand - demand.mean()) * np.hanning(len(demand)), 8 * len(demand)))
    frequency = np.fft.rfftfreq(8 * len(demand), 1.0 / moment.hfa.rate_hz)[np.argmax(spectrum)]
    assert frequency == pytest.approx(cycle.frequency_hz, rel=0.05)
    assert np.ptp(demand) / 2 == pytest.approx(cycle.amplitude_nm, rel=0.15)
    thrusts = log["thrust_cmd"][settled]
    assert thrusts.min() == 0.0 and thrusts.max() == pytest.approx(moment.robot.limits.t_max)


# --------------------------------------------------------------------------- #
# 4. Physics and properties
# --------------------------------------------------------------------------- #


def test_scaling_gains_and_inertia_together_leaves_the_loop_unchanged():
    base, scaled = M.margins(_rotor_model()), M.margins(_rotor_model(K_R=2.7 * 3.7, K_omega=1.8 * 3.7, inertia_kg_m2=0.045 * 3.7))
    for name in ("gain_margin_db", "phase_margin_deg", "crossover_hz", "phase_crossover_hz", "dominant_rate_per_s"):
        assert getattr(scaled, name) == pytest.approx(getattr(base, name), rel=1e-9)


def test_per_inertia_reading_is_independent_of_the_robot_inertia(params):
    """Per unit inertia, K/I is what the loop sees: doubling the robot's roll/pitch inertia changes nothing."""
    per_inertia = _read_as(params, "per_inertia")
    heavier = params_module.with_values(per_inertia, {"robot.inertia_diag[0:2]": 0.09})
    a, b = M.all_margins(per_inertia), M.all_margins(heavier)
    for phase in M.PHASES:
        for axis in M.AXES:
            assert b[phase][axis].phase_margin_deg == pytest.approx(a[phase][axis].phase_margin_deg, abs=1e-9)
            assert b[phase][axis].model.K_R == pytest.approx(2 * a[phase][axis].model.K_R)
    # ... while with the moment reading it does change (the loop gain halves).
    moment = _read_as(params, "moment")
    heavier_moment = params_module.with_values(moment, {"robot.inertia_diag[0:2]": 0.09})
    assert M.all_margins(heavier_moment, phases="stance")["stance"]["roll"].crossover_hz < (
        M.all_margins(moment, phases="stance")["stance"]["roll"].crossover_hz
    )


def test_phase_margin_falls_monotonically_with_delay():
    delays = np.linspace(0.0, 3.9e-3, 14)
    pm = [M.margins(_rotor_model(delay_s=d)).phase_margin_deg for d in delays]
    assert np.all(np.diff(pm) < 0)
    whole = [M.margins(_model(extra_delay_samples=n)).phase_margin_deg for n in range(4)]
    assert np.all(np.diff(whole) < 0)


def test_table_I_stance_loop_damping_ratio_in_the_continuous_limit():
    """K_R = 100 N m/rad, K_omega = 1 N m s/rad on 0.045 kg m^2: zeta = K_w / (2 sqrt(K_R I)) = 0.236."""
    T = 1e-5
    result = M.margins(_model(rate_hz=1.0 / T))
    s = np.log(result.dominant_pole) / T
    zeta = -s.real / abs(s)
    assert zeta == pytest.approx(1.0 / (2 * math.sqrt(100.0 * 0.045)), abs=1e-3)
    assert zeta == pytest.approx(0.24, abs=0.01)
    assert result.dominant_rate_per_s == pytest.approx(s.real, rel=1e-9)
    assert result.dominant_frequency_hz == pytest.approx(s.imag / (2 * math.pi), rel=1e-9)


def test_loop_model_from_params(params):
    """Gains through attitude_gains, realized rotor fraction just below 1, the link latency, the contact record."""
    flight = M.loop_model(params, "flight", "pitch")
    gains = params_module.attitude_gains(params, "flight")
    assert (flight.K_R, flight.K_omega) == (gains.K_R[1], gains.K_omega[1])
    assert flight.rotor_time_constant_s == params.robot.rotors.time_constant
    assert 1 - 1e-4 < flight.actuator_gain < 1.0
    assert flight.delay_s == pytest.approx(0.2e-3)
    assert M.loop_model(params, "flight", "pitch", sensing="ideal").delay_s == 0.0
    stance = M.loop_model(params, "stance", "roll", inertia=0.06)
    assert stance.actuator == "leg" and stance.actuator_gain == 1.0 and stance.rotor_time_constant_s is None
    assert stance.inertia_kg_m2 == 0.06 and "foot sticking" in stance.contact and stance.rotor_authority_nm is None


def test_rotor_authority_is_the_box_bound_of_the_symmetric_Y(params):
    """For the symmetric Y the pure-axis optimum is the box optimum sum_i max(a_i lo, a_i hi) (the other axis cancels)."""
    limits = params.robot.limits
    lo, hi = -limits.T_base / 3, limits.t_max - limits.T_base / 3
    r = params.robot.rotors.positions
    arms = {"roll": r[:, 1], "pitch": -r[:, 0]}  # (r_i x e_z)_x = y_i, (r_i x e_z)_y = -x_i
    for axis, a in arms.items():
        negative, positive = M.rotor_moment_bounds(params, axis)
        assert positive == pytest.approx(np.sum(np.maximum(a * lo, a * hi)), rel=1e-9)
        assert negative == pytest.approx(np.sum(np.minimum(a * lo, a * hi)), rel=1e-9)
    assert M.rotor_moment_bounds(params, "roll")[1] == pytest.approx(params.robot.rotors.arm_radius * limits.t_max)


def test_unstable_flight_loop_predicts_a_limit_cycle_at_the_rotor_authority(params):
    """Table I's flight gains read as N m/rad: unstable through the rotor lag; N(A) |L(w_pc)| = 1 at the phase crossover."""
    result = M.all_margins(_read_as(params, "moment"), phases="flight")["flight"]["roll"]
    assert not result.stable and result.phase_margin_deg < 0 and result.gain_margin_db < 0
    assert result.dominant_rate_per_s > 0
    cycle = result.limit_cycle
    assert cycle.saturation_nm == pytest.approx(result.rotor_authority_nm) and cycle.amplitude_nm > cycle.saturation_nm
    assert 20.0 < cycle.frequency_hz < 30.0 and cycle.frequency_hz == pytest.approx(result.phase_crossover_hz)
    gain = abs(M.loop_frequency_response(result.model, cycle.frequency_hz))
    assert M.saturation_describing_function(cycle.amplitude_nm, cycle.saturation_nm) * gain == pytest.approx(1.0, rel=1e-9)
    assert M.margins(_rotor_model()).limit_cycle is None


def test_describing_function_of_the_saturation():
    assert M.saturation_describing_function(0.5, 1.0) == 1.0
    # Large amplitude: N(A) -> 4 a / (pi A).
    assert M.saturation_describing_function(1e4, 1.0) == pytest.approx(4 / (math.pi * 1e4), rel=1e-6)
    # Against the fundamental of a clipped sine computed numerically.
    theta = np.linspace(0, 2 * np.pi, 200001)
    clipped = np.clip(2.5 * np.sin(theta), -1.0, 1.0)
    fundamental = 2 * np.trapezoid(clipped * np.sin(theta), theta) / (2 * np.pi)
    assert M.saturation_describing_function(2.5, 1.0) == pytest.approx(fundamental / 2.5, rel=1e-6)


def test_vertical_loop_linearization(params):
    v = VL.vertical_loop(params)
    m, g, hfa = params.robot.mass, params.robot.gravity, params.hfa
    k = hfa.k_z + hfa.k_E * m * g
    assert v.stiffness_n_per_m == pytest.approx(k) and v.damping_n_s_per_m == pytest.approx(hfa.b_z)
    assert v.touchdown_velocity_m_s == pytest.approx(math.sqrt(2 * g * (hfa.h_des - params.robot.l0)))
    assert v.natural_frequency_hz == pytest.approx(math.sqrt(k / m) / (2 * math.pi))
    assert v.damping_ratio == pytest.approx(hfa.b_z / (2 * math.sqrt(k * m)))
    spread = hfa.k_E * m * v.touchdown_velocity_m_s  # k_E m |pdot_z| at touchdown and liftoff
    assert v.damping_range_n_s_per_m == pytest.approx((hfa.b_z - spread, hfa.b_z + spread))

    def rates(_, y):  # the linear law without max(0, .), about pdot = 0
        return [y[1], (k * (hfa.h_des - y[0]) - hfa.b_z * y[1]) / m - g]

    back_up = lambda _, y: y[0] - params.robot.l0  # noqa: E731
    back_up.direction = 1.0
    sol = solve_ivp(rates, (0, 1), [params.robot.l0, -v.touchdown_velocity_m_s], events=back_up, rtol=1e-11, atol=1e-12)
    assert v.predicted_stance_time_s == pytest.approx(sol.t_events[0][0], rel=1e-6)
    slower = VL.vertical_loop(params, touchdown_velocity=3.0)
    assert slower.predicted_compression_m > v.predicted_compression_m


# --------------------------------------------------------------------------- #
# Records and figures
# --------------------------------------------------------------------------- #


def test_json_records_are_strict_json(params):
    results = M.all_margins(_read_as(params, "moment"))
    for by_axis in results.values():
        for result in by_axis.values():
            record = json.loads(json.dumps(result.to_json(), allow_nan=False))
            assert record["model"]["phase"] == result.model.phase and isinstance(record["stable"], bool)
            assert len(record["closed_loop_poles"]) == len(result.closed_loop_poles)
    assert results["flight"]["roll"].to_json()["limit_cycle"]["frequency_hz"] > 0
    no_crossing = M.margins(_model(K_omega=0.0, extra_delay_samples=0)).to_json()
    json.dumps(no_crossing, allow_nan=False)
    json.dumps(VL.vertical_loop(params).to_json(), allow_nan=False)


def test_figures_written_whole_or_not_at_all(params, tmp_path, monkeypatch):
    results = M.all_margins(params)
    paths = M.save_margin_figures(results, tmp_path / "fig", stem="m")
    assert sorted(p.name for p in paths) == ["m_bode.pdf", "m_bode.png", "m_nyquist.pdf", "m_nyquist.png"]
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == sorted(p.name for p in paths)
    assert all(p.stat().st_size > 1000 for p in paths)

    from matplotlib.figure import Figure

    calls = []

    def failing_savefig(self, *args, **kwargs):
        calls.append(args)
        if len(calls) == 3:
            raise OSError("disk full")
        return original(self, *args, **kwargs)

    original = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", failing_savefig)
    with pytest.raises(OSError, match="disk full"):
        M.save_margin_figures(results, tmp_path / "broken")
    assert list((tmp_path / "broken").iterdir()) == []


# --------------------------------------------------------------------------- #
# 5. Bad input
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda p: M.loop_model(p, "hover", "roll"), "phase"),
        (lambda p: M.loop_model(p, "flight", "yaw"), "axis"),
        (lambda p: M.loop_model(p, "stance", "roll", inertia=-0.01), "inertia"),
        (lambda p: M.loop_model(p, "stance", "roll", inertia=float("nan")), "inertia"),
        (lambda p: M.loop_model(p, "stance", "roll", extra_delay_samples=-1), "extra_delay_samples"),
        (lambda p: M.loop_model(p, "stance", "roll", sensing="perfect"), "sensing"),
        (lambda p: M.all_margins(p, phases=("flight", "swing")), "phases"),
        (lambda p: M.all_margins(p, inertia={"landing": 0.05}), "inertia"),
        (lambda p: VL.vertical_loop(p, touchdown_velocity=float("inf")), "touchdown_velocity"),
        (lambda p: _model(K_R=float("nan")), "K_R"),
        (lambda p: _model(delay_s=-1e-3), "delay_s"),
        (lambda p: _model(inertia_kg_m2=0.0), "inertia_kg_m2"),
        (lambda p: _model(actuator="jets"), "actuator"),
        (lambda p: _model(rotor_time_constant_s=0.03), "rotor_time_constant_s"),
        (lambda p: _rotor_model(rotor_time_constant_s=None), "rotor_time_constant_s"),
    ],
)
def test_bad_input_raises_value_error_naming_it(params, call, match):
    with pytest.raises(ValueError, match=match):
        call(params)


def test_wrong_types_raise_type_error(params):
    with pytest.raises(TypeError, match="params"):
        M.loop_model({"robot": None}, "flight", "roll")
    with pytest.raises(TypeError, match="model"):
        M.margins("flight")
    with pytest.raises(TypeError, match="K_omega"):
        _model(K_omega=True)
    with pytest.raises(TypeError, match="results"):
        M.save_margin_figures({"flight": {"roll": 1.0}}, "/tmp/unused")


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_rotor_path_gain_is_what_the_propeller_allocator_realizes(params, axis):
    """The closed-form realized fraction of the regularized propeller QP against the controller's own allocator."""
    from hopopt.hfa.allocation import propeller_residual

    i = {"roll": 0, "pitch": 1}[axis]
    tau = np.zeros(3)
    tau[i] = 0.02  # N m, inside the min-norm region (no thrust bound touched)
    realized = propeller_residual(tau, np.eye(3), params).tau_rotor[i] - propeller_residual(np.zeros(3), np.eye(3), params).tau_rotor[i]
    gain = M.loop_model(params, "flight", axis).actuator_gain
    assert realized / tau[i] == pytest.approx(gain, abs=1e-9)
    assert 1 - gain == pytest.approx(1.4e-5, rel=0.1)  # lambda / sigma^2 of the 1e-6 regularization
