"""HFAController: protocol, actuator bounds on random states, stance/flight math, fault path, no-assist mode."""

from __future__ import annotations

import math
import subprocess
import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from hopopt import params as hopopt_params
from hopopt.hfa import DIAGNOSTIC_KEYS, HFAController, Phase, QPStatus, stance_leg_force
from hopopt.interface import Command, Controller, StateEstimate
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.models.rotors import Rotors
from hopopt.models.so3 import rpy_to_R
from hopopt.params import attitude_gains

PROPERTY = settings(max_examples=500, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

_PARAMS = hopopt_params.load()
_LEG = Leg3RSR(_PARAMS)
_ROTORS = Rotors(_PARAMS)


@pytest.fixture(scope="module")
def params():
    return _PARAMS


@pytest.fixture(scope="module")
def controller(params):
    return HFAController(params)


def make_estimate(p_foot, rpy, v=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), qd=(0.0, 0.0, 0.0), height=0.45):
    q = _LEG.ik(np.asarray(p_foot, dtype=float))
    return StateEstimate(p=np.array([0.0, 0.0, height]), v=np.asarray(v, float), R=rpy_to_R(rpy), omega=np.asarray(omega, float), q=q, qd=np.asarray(qd, float))


def check_actuation(actuation, params):
    limits = params.robot.limits
    tau, t = actuation.tau_m, actuation.thrusts
    assert tau.shape == (3,) and t.shape == (3,)
    assert np.all(np.isfinite(tau)) and np.all(np.isfinite(t))
    assert np.max(np.abs(tau)) <= limits.tau_max
    assert np.all(t >= 0) and np.all(t <= limits.t_max) and t.sum() <= limits.T_max + 1e-9
    d = actuation.diagnostics
    assert tuple(d) == DIAGNOSTIC_KEYS
    for key, value in d.items():
        if isinstance(value, np.ndarray):
            assert value.shape == (3,) and np.all(np.isfinite(value)), key
        elif isinstance(value, str):
            assert key == "fault_reason"
        else:
            assert isinstance(value, (int, float)) and math.isfinite(value), key


@st.composite
def situation(draw):
    """A state around either phase: flight near full extension, stance compressed; plausible rates."""
    l0 = _PARAMS.robot.l0
    phase = draw(st.sampled_from([Phase.FLIGHT, Phase.STANCE]))
    if phase == Phase.FLIGHT:
        length = draw(st.floats(l0 - 0.03, l0 + 0.01))  # some of these touch down this tick
    else:
        length = draw(st.floats(l0 - 0.09, l0 + 0.005))  # some of these lift off this tick
    tilt = draw(st.floats(0.0, math.radians(30)))
    azimuth = draw(st.floats(-math.pi, math.pi))
    p_foot = length * np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), -math.cos(tilt)])
    assume(_LEG.reachable(p_foot))
    rpy = [draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5)), draw(st.floats(-math.pi, math.pi))]
    vec = lambda bound: [draw(st.floats(-bound, bound)) for _ in range(3)]  # noqa: E731
    estimate = make_estimate(p_foot, rpy, v=vec(2.5), omega=vec(6.0), qd=vec(15.0))
    h_des = draw(st.one_of(st.none(), st.floats(0.5, 1.0)))
    command = Command(v_xy_des=np.array([draw(st.floats(-2, 2)), draw(st.floats(-2, 2))]), h_des=h_des)
    return estimate, command, phase


@PROPERTY
@given(case=situation())
def test_random_states_respect_bounds_and_paper_math(controller, params, case):
    estimate, command, phase = case
    controller.reset(estimate)
    controller.phase_machine.reset(phase=phase)
    l = np.linalg.norm(_LEG.fk(estimate.q))
    out = controller.step(0.0, estimate, command)
    check_actuation(out, params)
    d = out.diagnostics
    assert d["fault"] == 0 and d["fallback"] == 0
    # The phase machine's hysteresis decided the phase of this tick.
    if phase == Phase.FLIGHT:
        expected = Phase.STANCE if l <= params.robot.l0 - params.hfa.delta_td else Phase.FLIGHT
    else:
        expected = Phase.FLIGHT if l >= params.robot.l0 else Phase.STANCE
    assert d["phase"] == expected
    planner = controller.planner
    R = estimate.R
    # eq:pd_attitude written out: R_des = Rz(yaw) (zero desired roll and pitch, current yaw),
    # e_R = 1/2 vee(R_des^T R - R^T R_des), tau_b = -K_R e_R - K_omega omega on roll/pitch, the
    # (roll, pitch) norm saturated at tau_rp_max of the phase, tau_des = R tau_b.
    gains = attitude_gains(params, "stance" if expected == Phase.STANCE else "flight")
    yaw = math.atan2(R[1, 0], R[0, 0])
    R_des = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    E = 0.5 * (R_des.T @ R - R.T @ R_des)
    e_R = np.array([E[2, 1], E[0, 2], E[1, 0]])
    tau_rp = -gains.K_R * e_R[:2] - gains.K_omega * estimate.omega[:2]
    tau_rp *= min(1.0, gains.tau_rp_max / max(np.linalg.norm(tau_rp), 1e-300))
    np.testing.assert_allclose(d["tau_des"], R @ np.r_[tau_rp, 0.0], atol=1e-9)
    if expected == Phase.STANCE:
        # eq:system_energy and eq:push_impedance_energy with p_z = -(R fk(q))_z, the height above the foot.
        m, g = params.robot.mass, params.robot.gravity
        h_des = params.hfa.h_des if command.h_des is None else command.h_des
        p_z, v_z = -(R @ _LEG.fk(estimate.q))[2], estimate.v[2]
        E_sys = 0.5 * m * v_z**2 + m * g * p_z
        f_cz_des = max(0.0, params.hfa.k_z * (h_des - p_z) - params.hfa.b_z * v_z + params.hfa.k_E * (m * g * h_des - E_sys))
        assert d["f_cz_des"] == pytest.approx(f_cz_des, rel=1e-9, abs=1e-9)
        leg_state = planner.leg_state(estimate.q, R)
        attitude = planner.attitude_moment(estimate.R, estimate.omega, int(expected))
        # eq:leg_mapping on the commanded force.
        np.testing.assert_allclose(out.tau_m, _LEG.torques(estimate.q, -R.T @ d["f_c_cmd"]), atol=1e-9)
        # Same allocation as the standalone QP on a fresh solver.
        reference = stance_leg_force(f_cz_des, attitude.tau_des, leg_state.r_c, R, leg_state.J, params)
        np.testing.assert_allclose(d["f_c_cmd"], reference.f_c, atol=1e-5 * max(1.0, reference.f_c[2] / 100))
        np.testing.assert_allclose(d["tau_res"], d["tau_des"] - d["tau_leg_alloc"], atol=1e-12)  # eq:tau_residual
    else:
        np.testing.assert_array_equal(d["f_c_cmd"], 0.0)
        # tau_des plus the moment that cancels the hip torques' reaction on the trunk, hip axes
        # written from the chain azimuths (tangential to the hip circle).
        azimuths = np.asarray(params.robot.leg.chain_azimuths)
        hip_axes = np.stack([-np.sin(azimuths), np.cos(azimuths), np.zeros(3)], axis=1)
        feedforward = params.hfa.swing_reaction_feedforward * R @ (hip_axes.T @ out.tau_m)
        np.testing.assert_allclose(d["tau_res"], d["tau_des"] + feedforward, atol=1e-12)
        target = planner.foot_target(estimate.v[:2], command.v_xy_des, R)
        np.testing.assert_allclose(d["p_foot_des"], target.p_foot_des, atol=1e-15)
        pd = params.hfa.joint_kp_flight * (target.q_des - estimate.q) - params.hfa.joint_kd_flight * estimate.qd
        limit = params.robot.limits.tau_max
        np.testing.assert_allclose(out.tau_m, np.clip(pd, -limit, limit), atol=1e-12)
    # The commanded thrusts produce the moment the diagnostics report (allocator model, no drag).
    np.testing.assert_allclose(d["tau_rotor"], _ROTORS.moment_map(R) @ out.thrusts, atol=1e-12)


def hop_trace(params, duration=1.5, dt=0.002):
    """A scripted hop (not physics): sine compression in stance, leg at l0 + 1 mm in flight, rocking trunk."""
    l0, stance, flight, depth = params.robot.l0, 0.16, 0.30, 0.06
    period = stance + flight
    ticks = []
    for k in range(int(round(duration / dt))):
        t = k * dt
        phase_time = t % period
        rpy = [0.08 * math.sin(2 * math.pi * t / 0.7), 0.05 * math.cos(2 * math.pi * t / 0.9), 0.3 * t]
        R = rpy_to_R(rpy)
        if phase_time < stance:
            z = l0 - depth * math.sin(math.pi * phase_time / stance)
            vz = -depth * math.pi / stance * math.cos(math.pi * phase_time / stance)
            p_foot = R.T @ np.array([0.02, -0.01, -z])
        else:
            s = phase_time - stance
            vz = 9.81 * flight / 2 - 9.81 * s
            p_foot = np.array([0.0, 0.0, -(l0 + 0.001)])
        estimate = StateEstimate(
            p=np.array([0.3 * t, 0.0, 0.45]), v=np.array([0.3, 0.1, vz]), R=R, omega=np.array([0.5, -0.3, 0.3]), q=_LEG.ik(p_foot), qd=np.zeros(3)
        )
        ticks.append((t, estimate, np.linalg.norm(p_foot)))
    return ticks


def test_scripted_hop_cycles_phases_and_logs_rectangular(params):
    controller = HFAController(params)
    assert isinstance(controller, Controller) and controller.rate_hz == params.hfa.rate_hz
    command = Command(v_xy_des=np.array([0.3, 0.0]))
    l0, delta = params.robot.l0, params.hfa.delta_td
    phase, entered = Phase.FLIGHT, 0.0
    touchdowns = liftoffs = 0
    for t, estimate, length in hop_trace(params):
        out = controller.step(t, estimate, command)
        check_actuation(out, params)
        d = out.diagnostics
        new = (Phase.STANCE if length <= l0 - delta else Phase.FLIGHT) if phase == Phase.FLIGHT else (Phase.FLIGHT if length >= l0 else Phase.STANCE)
        if new != phase:
            entered = t
            touchdowns += new == Phase.STANCE
            liftoffs += new == Phase.FLIGHT
        assert d["touchdown"] == int(new == Phase.STANCE and phase == Phase.FLIGHT)
        assert d["liftoff"] == int(new == Phase.FLIGHT and phase == Phase.STANCE)
        phase = new
        assert d["phase"] == phase and d["time_in_phase"] == pytest.approx(t - entered, abs=1e-12)
        if phase == Phase.STANCE:
            assert d["stance_qp_status"] in (QPStatus.SOLVED, QPStatus.SKIPPED)
        else:
            assert d["stance_qp_status"] == QPStatus.NOT_RUN and d["f_cz_des"] == 0.0
        assert d["propeller_qp_status"] == QPStatus.SOLVED
    assert touchdowns == 4 and liftoffs == 3


def test_reset_makes_runs_reproducible(params):
    command = Command(v_xy_des=np.array([0.2, -0.1]))
    trace = hop_trace(params, duration=0.6)
    a, b = HFAController(params), HFAController(params)
    first = [a.step(t, e, command) for t, e, _ in trace]
    second = [b.step(t, e, command) for t, e, _ in trace]
    a.reset(trace[0][1])
    again = [a.step(t, e, command) for t, e, _ in trace]
    for x, y, z in zip(first, second, again):
        np.testing.assert_array_equal(x.tau_m, y.tau_m)
        np.testing.assert_array_equal(x.tau_m, z.tau_m)
        np.testing.assert_array_equal(x.thrusts, z.thrusts)


def test_commanded_apex_height_overrides_parameter(params):
    controller = HFAController(params)
    estimate = make_estimate([0.0, 0.0, -0.44], [0.0, 0.0, 0.0], v=(0, 0, -0.5))
    controller.reset(estimate)
    low = controller.step(0.0, estimate, Command(h_des=0.60)).diagnostics
    high = controller.step(0.002, estimate, Command(h_des=0.65)).diagnostics
    assert low["phase"] == high["phase"] == Phase.STANCE
    m, g, gains = params.robot.mass, params.robot.gravity, params.hfa
    # d f_cz / d h_des = k_z + k_E m g (second form of eq:push_impedance_energy), when neither is scaled.
    assert not low["f_cz_scaled"] and not high["f_cz_scaled"]
    assert high["f_cz_des"] - low["f_cz_des"] == pytest.approx(0.05 * (gains.k_z + gains.k_E * m * g), rel=1e-12)
    assert high["f_cz_cmd"] == high["f_cz_des"]
    # Without a command the parameter's h_des (0.664 m) is used.
    default = controller.step(0.004, estimate, Command()).diagnostics
    assert default["f_cz_des"] - low["f_cz_des"] == pytest.approx((gains.h_des - 0.60) * (gains.k_z + gains.k_E * m * g), rel=1e-12)


def test_fault_path_on_non_finite_estimate(params):
    controller = HFAController(params)
    good = make_estimate([0.01, 0.0, -0.45], [0.05, 0.0, 0.0])
    controller.step(0.0, good, Command())
    bad = StateEstimate(p=good.p, v=good.v, R=good.R, omega=np.array([np.nan, 0.0, 0.0]), q=good.q, qd=good.qd)
    with pytest.warns(RuntimeWarning, match="non-finite state estimate"):
        out = controller.step(0.002, bad, Command())
    check_actuation(out, params)
    np.testing.assert_array_equal(out.tau_m, 0.0)
    np.testing.assert_allclose(out.thrusts, params.robot.limits.T_base / 3, rtol=0, atol=0)
    assert out.diagnostics["fault"] == 1 and out.diagnostics["fault_reason"] == "non-finite state estimate"
    # Warned once: further faults (other inputs too) are silent, still safe.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inf_q = StateEstimate(p=good.p, v=good.v, R=good.R, omega=good.omega, q=np.array([np.inf, 0.5, 0.5]), qd=good.qd)
        for t, estimate, command in (
            (0.004, inf_q, Command()),
            (math.nan, good, Command()),
            (0.006, good, Command(v_xy_des=np.array([np.nan, 0.0]))),
        ):
            out = controller.step(t, estimate, command)
            check_actuation(out, params)
            assert out.diagnostics["fault"] == 1
            np.testing.assert_array_equal(out.tau_m, 0.0)
    # It recovers as soon as the input is finite again.
    out = controller.step(0.008, good, Command())
    assert out.diagnostics["fault"] == 0 and np.any(out.tau_m != 0)


def test_no_assist_mode_reports_but_does_not_apply_residual(params):
    assisted, bare = HFAController(params), HFAController(params, propellers_enabled=False)
    estimate = make_estimate([0.03, -0.02, -0.41], [0.25, -0.2, 0.3], v=(0.2, 0.0, -0.8), omega=(1.0, -1.0, 0.0))
    a = assisted.step(0.0, estimate, Command())
    b = bare.step(0.0, estimate, Command())
    assert a.diagnostics["phase"] == b.diagnostics["phase"] == Phase.STANCE
    np.testing.assert_array_equal(b.thrusts, 0.0)
    assert np.any(a.thrusts > params.robot.limits.T_base / 3)
    np.testing.assert_allclose(b.diagnostics["tau_res"], a.diagnostics["tau_res"], atol=1e-9)
    assert np.linalg.norm(b.diagnostics["tau_res"]) > 1.0
    assert b.diagnostics["propeller_qp_status"] == QPStatus.DISABLED
    np.testing.assert_allclose(b.tau_m, a.tau_m, atol=1e-9)  # the leg does not depend on the rotors
    bad = StateEstimate(p=estimate.p, v=estimate.v, R=estimate.R, omega=estimate.omega, q=estimate.q, qd=np.full(3, np.nan))
    with pytest.warns(RuntimeWarning):
        out = bare.step(0.002, bad, Command())
    np.testing.assert_array_equal(out.thrusts, 0.0)


def test_bad_arguments_raise(params, controller):
    estimate = make_estimate([0.0, 0.0, -0.45], [0.0, 0.0, 0.0])
    with pytest.raises(TypeError, match="t must be"):
        controller.step("0.0", estimate, Command())
    with pytest.raises(TypeError, match="estimate"):
        controller.step(0.0, {"p": np.zeros(3)}, Command())
    with pytest.raises(TypeError, match="command"):
        controller.step(0.0, estimate, np.zeros(2))
    with pytest.raises(ValueError, match="roll_pitch_des"):
        HFAController(params, roll_pitch_des=(0.0, 2.0))
    with pytest.raises(TypeError, match="propellers_enabled"):
        HFAController(params, propellers_enabled=1)


def test_functions_cover_the_step_and_generate_c(params, controller, tmp_path):
    functions = controller.functions
    assert set(functions) == {
        "hfa_phase_transition",
        "hfa_leg_state",
        "hfa_vertical_force",
        "hfa_attitude_moment",
        "hfa_foot_target",
        "hfa_flight_joint_pd",
        "hfa_flight_residual",
        "hfa_stance_qp_data",
        "hfa_stance_force_output",
        "hfa_propeller_qp_data",
        "hfa_propeller_output",
    }
    generator = ca.CodeGenerator("hfa_functions.c", {"with_header": True})
    for fn in functions.values():
        assert fn.is_a("SXFunction")
        generator.add(fn)
    generator.generate(str(tmp_path) + "/")
    source = tmp_path / "hfa_functions.c"
    compiled = subprocess.run(["gcc", "-std=c99", "-c", "-O0", str(source), "-o", str(tmp_path / "hfa.o")], capture_output=True, text=True)
    assert compiled.returncode == 0, compiled.stderr
