"""Fault injection (`hopopt.sim.faults`, `[[fault]]` scenario entries): each fault's effect on the physics or the
estimate, checked against the truth, an analytic response or a fault-free twin run; the validation of the entries;
the metadata (`meta["faults"]`, `meta["pushes"]`) and the `fault_active` bits."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from hopopt.hfa import HFAController
from hopopt.interface import Actuation
from hopopt.models import so3
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.sim import RunLog, ScenarioError, load_scenario, simulate
from hopopt.sim.faults import (
    FAULT_BITS,
    EncoderDropout,
    EncoderFreeze,
    FaultModel,
    ImuSpike,
    LatencySpike,
    RotorStuck,
)
from hopopt.sim.scenario import scenario_path, scenario_with_values
from hopopt.sim.sensing import PRESETS, Estimator, SensingPreset

FLOOR = '[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8\n'
STILL = "[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n"
T = 0.002  # s, the test controllers' period (500 Hz)


def _scenario(tmp_path, body: str, faults: str = "", name="case", sensing="ideal", duration=0.2, apex=3.0) -> str:
    """A drop from `apex` m (flight for the whole run at 3 m; None: from h_des) with the given [[fault]] tables."""
    initial = "" if apex is None else f"[initial]\napex_height_m = {apex}\n"
    text = f'duration_s = {duration}\nsensing = "{sensing}"\n' + initial + STILL + FLOOR + body + faults
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return str(path)


def _fault(**fields) -> str:
    def value(v):
        return f'"{v}"' if isinstance(v, str) else ("[" + ", ".join(map(str, v)) + "]" if isinstance(v, list) else str(v))

    return "[[fault]]\n" + "".join(f"{k} = {value(v)}\n" for k, v in fields.items())


class _Constant:
    """Constant hip torques (N m) and thrusts (N); no timing model, so zero compute latency (test-only)."""

    rate_hz = 500.0

    def __init__(self, tau=(0.0, 0.0, 0.0), thrusts=(0.0, 0.0, 0.0)):
        self.tau, self.thrusts = np.array(tau, float), np.array(thrusts, float)
        self.estimates = []

    def reset(self, estimate):
        self.estimates = []

    def step(self, t, estimate, command):
        self.estimates.append(estimate)
        return Actuation(tau_m=self.tau.copy(), thrusts=self.thrusts.copy(), diagnostics={})


class _TorqueStep(_Constant):
    """Zero until tick k0, then constant hip torques (the estimate is only recorded, never used)."""

    def __init__(self, k0, tau):
        super().__init__()
        self.k0, self.step_tau = k0, np.array(tau, float)

    def step(self, t, estimate, command):
        self.tau = self.step_tau if len(self.estimates) >= self.k0 else np.zeros(3)
        return super().step(t, estimate, command)


def _in(t, start, end):
    return (t >= start) & (t < end)


# --------------------------------------------------------------------------- rotor stuck at zero thrust


def test_rotor_stuck_zeroes_the_plant_input_exactly_from_its_start(params, tmp_path):
    """3 N on every rotor in flight; rotor 1 stuck on [51, 121) ms, mid-tick (the ticks are 2 ms apart).

    The controller's command never changes; the lag's input is 0 from exactly t_s, so the plant's
    thrust (first-order lag, T_r = 30 ms) is 3 (1 - exp(-t_s / T_r)) exp(-(t - t_s) / T_r) in the
    window and relaxes back to 3 N after it. The two runs differ by the missing thrust
    D(t) = 3 (1 - exp(-(t - t_s) / T_r)) of rotor 1 only: the vertical velocity by -int D / m, the
    body angular momentum by int r_1 x (-D e_z) (roll and pitch; small angles over 0.12 s).
    """
    t_s, t_e = 0.051, 0.121
    control = _Constant(thrusts=(3.0, 3.0, 3.0))
    faulty = simulate(params, _scenario(tmp_path, "", _fault(kind="rotor_stuck", rotor=1, start_s=t_s, end_s=t_e)),
                      control, progress=False).log  # fmt: skip
    nominal = simulate(params, _scenario(tmp_path, "", name="nominal"), _Constant(thrusts=(3.0, 3.0, 3.0)), progress=False).log
    t, T_r = faulty["t"], params.robot.rotors.time_constant
    assert np.all(faulty["thrust_cmd"] == 3.0)  # the controller does not know
    window = _in(t, t_s, t_e)  # no link delay (ideal sensing): each tick's actuation lands at t_k
    assert np.all(faulty["thrust_applied"][window, 0] == 0.0) and window.sum() == 35
    assert np.all(faulty["thrust_applied"][~window] == 3.0) and np.all(faulty["thrust_applied"][:, 1:] == 3.0)
    thrust = faulty["thrust"][:, 0]
    inside = (t > t_s) & (t <= t_e)
    expected = 3.0 * (1 - math.exp(-t_s / T_r)) * np.exp(-(t[inside] - t_s) / T_r)
    assert thrust[inside] == pytest.approx(expected, rel=1e-6)
    after = t > t_e
    at_end = 3.0 * (1 - math.exp(-t_s / T_r)) * math.exp(-(t_e - t_s) / T_r)
    assert thrust[after] == pytest.approx(3.0 + (at_end - 3.0) * np.exp(-(t[after] - t_e) / T_r), rel=1e-6)
    assert thrust[t <= t_s] == pytest.approx(nominal["thrust"][t <= t_s, 0], rel=1e-9)
    assert faulty["thrust"][:, 1:] == pytest.approx(nominal["thrust"][:, 1:], rel=1e-9)  # the others untouched
    # Net force and moment: the missing impulse of rotor 1 up to each tick in the window.
    k = np.flatnonzero(inside)[-1]
    tau_k = t[k] - t_s
    missing = 3.0 * (tau_k - T_r * (1 - math.exp(-tau_k / T_r)))  # N s, int_{t_s}^{t_k} D dt
    m = params.robot.mass
    assert faulty["v_z"][k] - nominal["v_z"][k] == pytest.approx(-missing / m, rel=2e-3)
    r_1 = np.array(params.robot.rotors.positions[0])
    dL = np.array(params.robot.inertia) @ (faulty["omega"][k] - nominal["omega"][k])
    expected_dL = np.cross(r_1, [0.0, 0.0, -missing])
    assert dL[0:2] == pytest.approx(expected_dL[0:2], rel=0.02)
    assert faulty.meta["faults"] == [
        {"kind": "rotor_stuck", "t_start_s": t_s, "t_end_s": t_e, "detail": "rotor 1 stuck at zero thrust from 0.051 s to 0.121 s"}
    ]
    assert np.array_equal(faulty["fault_active"], np.where(window, FAULT_BITS["rotor_stuck"], 0).astype(np.int8))
    assert faulty["fault_active"].dtype == np.int8 and np.all(nominal["fault_active"] == 0)


def test_rotor_stuck_to_the_end_of_the_run(params, tmp_path):
    """No end time: the thrust decays for the rest of the run; the record's t_end_s is None."""
    path = _scenario(tmp_path, "", _fault(kind="rotor_stuck", rotor=3, start_s=0.1), duration=0.16)
    log = simulate(params, path, _Constant(thrusts=(2.0, 2.0, 2.0)), progress=False).log
    t = log["t"]
    assert np.all(log["thrust_applied"][t >= 0.1, 2] == 0.0) and np.all(log["thrust_applied"][t < 0.1, 2] == 2.0)
    assert log["thrust"][-1, 2] < log["thrust"][t == 0.1, 2][0] * math.exp(-0.05 / 0.03) * 1.01
    assert log.meta["faults"][0]["t_end_s"] is None


# --------------------------------------------------------------------------- encoders


@pytest.mark.parametrize("sensing", ["ideal", "realistic"])
def test_encoder_freeze_holds_the_last_reading_while_the_joints_move(params, tmp_path, sensing):
    """Hip torque step in flight (the joints accelerate); joints 1 and 2 frozen on [41, 81) ms.

    The controller ignores the estimate, so the true motion and (realistic sensing) every noise draw
    are the fault-free twin's: outside the window the two estimates are identical.
    """
    path = _scenario(tmp_path, "", _fault(kind="encoder_freeze", start_s=0.041, end_s=0.081, joints=[1, 2]),
                     sensing=sensing, duration=0.12)  # fmt: skip
    twin = _scenario(tmp_path, "", name="twin", sensing=sensing, duration=0.12)
    tau = (0.01, -0.02, 0.005)
    log = simulate(params, path, _TorqueStep(5, tau), progress=False).log
    ref = simulate(params, twin, _TorqueStep(5, tau), progress=False).log
    t = log["t"]
    window = _in(t, 0.041, 0.081)
    before = np.flatnonzero(window)[0] - 1
    assert np.array_equal(log["q"], ref["q"])  # the same motion
    for name in ("est_q", "est_qd"):
        frozen = log[name][window, 0:2]
        assert np.all(frozen == log[name][before, 0:2]), name  # held exactly
        assert np.array_equal(log[name][~window], ref[name][~window]), name
        assert np.array_equal(log[name][:, 2], ref[name][:, 2]), name  # joint 3 reads on
    moved = np.ptp(log["q"][window, 0:2], axis=0)
    assert np.all(moved > 0.005)  # rad: the truth moved by far more than the encoder resolution
    assert np.all(np.abs(log["est_q"][window, 0:2] - log["q"][window, 0:2]).max(axis=0) > 0.004)
    assert np.all(log["fault_active"][window] == FAULT_BITS["encoder_freeze"]) and np.all(log["fault_active"][~window] == 0)


@pytest.mark.parametrize("sensing", ["ideal", "realistic"])
def test_encoder_dropout_sends_nan_exactly_in_the_window(params, tmp_path, sensing):
    """Joint 2 drops out on [40, 60) ms: the controller receives NaN in q[1] and qd[1] on exactly those ticks,
    finite values everywhere else; the estimator's memory stays finite, so it recovers (the twin's values)."""
    path = _scenario(tmp_path, "", _fault(kind="encoder_dropout", start_s=0.04, end_s=0.06, joints=[2]),
                     sensing=sensing, duration=0.1)  # fmt: skip
    controller = _TorqueStep(5, (0.01, -0.02, 0.005))
    log = simulate(params, path, controller, progress=False).log
    twin = _TorqueStep(5, (0.01, -0.02, 0.005))
    ref = simulate(params, _scenario(tmp_path, "", name="twin", sensing=sensing, duration=0.1), twin, progress=False).log
    t = log["t"]
    received = controller.estimates  # one per tick, t = k T
    assert len(received) == len(t)
    window = _in(t, 0.04, 0.06)
    missing = np.array([not np.isfinite(e.q[1]) and not np.isfinite(e.qd[1]) for e in received])
    assert np.array_equal(missing, window) and window.sum() == 10
    for e in received:
        assert np.isfinite(e.q[[0, 2]]).all() and np.isfinite(e.qd[[0, 2]]).all()
        assert np.isfinite(e.p).all() and np.isfinite(e.v).all() and np.isfinite(e.R).all() and np.isfinite(e.omega).all()
    assert np.all(np.isnan(log["est_q"][window, 1]))
    # In flight the estimate needs no leg kinematics: everything but the dropped readings is the twin's.
    for name in ("est_p", "est_v", "est_omega", "est_R"):
        assert np.array_equal(log[name], ref[name]), name
    assert np.array_equal(log["est_q"][~window], ref["est_q"][~window])


def test_encoder_dropout_in_stance_coasts_the_estimator(params):
    """Estimator alone, in stance: during a dropout the contact flag holds, v is the last stance velocity,
    p_xy advances with it and p_z holds; the readings return afterwards."""
    leg = Leg3RSR(params)
    faults = FaultModel([EncoderDropout(start=0.01, end=0.02)])
    est = Estimator(params, PRESETS["realistic"], np.random.default_rng(0), faults=faults)
    q0 = leg.ik([0.0, 0.0, -(params.robot.l0 - 0.04)])
    est.reset(0.0, np.array([0.0, 0.0, params.robot.l0 - 0.04]), np.zeros(3), params.robot.l0 - 0.04)
    assert est.stance
    outputs = []
    for k in range(15):
        t = k * T
        qd = np.array([0.3, -0.2, 0.1])
        q = q0 + qd * t
        outputs.append(est.measure(t, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), q, qd))
        assert est.stance
    last = outputs[4]  # t = 8 ms, the last tick before the window
    for k in range(5, 10):  # 10 .. 18 ms
        e = outputs[k]
        assert np.isnan(e.q).all() and np.isnan(e.qd).all()
        assert np.array_equal(e.v, last.v)
        assert e.p[2] == last.p[2]
        assert e.p[0:2] == pytest.approx(last.p[0:2] + (k - 4) * T * last.v[0:2], abs=1e-15)
    assert all(np.isfinite(e.q).all() and np.isfinite(e.v).all() for e in outputs[10:])


def test_encoder_dropout_with_the_hfa_gives_finite_outputs_or_a_fall(params, tmp_path):
    """The HFA in the loop with all encoders missing for 20 ms of the first stance (about 216-270 ms without
    the fault; its fault path is its own: only finite actuations, or a fall, are required here)."""
    path = _scenario(tmp_path, "", _fault(kind="encoder_dropout", start_s=0.23, end_s=0.25), sensing="realistic",
                     duration=0.6, apex=None)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        result = simulate(params, path, HFAController(params), progress=False)
    log = result.log
    assert np.isfinite(log["tau_cmd"]).all() and np.isfinite(log["thrust_cmd"]).all()
    assert np.abs(log["tau_applied"]).max() <= params.robot.limits.tau_max
    window = _in(log["t"], 0.23, 0.25)
    if window.any():
        assert np.isnan(log["est_q"][window]).all() and np.isfinite(log["est_q"][~window]).all()
        assert np.isfinite(log["est_p"]).all() and np.isfinite(log["est_v"]).all()
        assert np.all(log["est_contact"][window] == log["est_contact"][np.flatnonzero(window)[0] - 1])


# --------------------------------------------------------------------------- IMU spike


def test_imu_spike_offsets_the_estimate_exactly_in_the_window(params, tmp_path):
    """Ideal sensing: est_omega - omega is the spike on the ticks in [30, 50) ms and 0 elsewhere;
    est_R = R exp(e) there and R elsewhere."""
    omega, attitude_deg = [1.0, -2.0, 0.5], [3.0, 0.0, -2.0]
    fault = _fault(kind="imu_spike", start_s=0.03, end_s=0.05, omega_radps=omega, attitude_error_deg=attitude_deg)
    log = simulate(params, _scenario(tmp_path, "", fault, duration=0.08), _TorqueStep(3, (0.01, 0.0, 0.0)), progress=False).log
    window = _in(log["t"], 0.03, 0.05)
    assert window.sum() == 10
    error = log["est_omega"] - log["omega"]
    assert error[window] == pytest.approx(np.broadcast_to(omega, error[window].shape), abs=1e-12)
    assert np.all(error[~window] == 0.0)
    E = so3.exp_np(np.radians(attitude_deg))
    assert log["est_R"][window] == pytest.approx(log["R"][window] @ E, abs=1e-14)
    assert np.array_equal(log["est_R"][~window], log["R"][~window])
    assert np.all(log["fault_active"][window] == FAULT_BITS["imu_spike"])


def test_imu_spike_with_realistic_sensing_adds_to_noise_and_bias(params):
    """Two estimators on one seed, one with the spike: the gyro readings differ by the spike exactly in the
    window (the same noise draws), and the attitude by a rotation of the spike's angle."""
    spike = ImuSpike(start=0.004, end=0.01, omega=(0.5, 0.0, -1.0), attitude=(0.0, math.radians(4.0), 0.0))
    a = Estimator(params, PRESETS["realistic"], np.random.default_rng(5))
    b = Estimator(params, PRESETS["realistic"], np.random.default_rng(5), faults=FaultModel([spike]))
    q = Leg3RSR(params).ik([0.0, 0.0, -params.robot.l0])
    R = so3.exp_np(np.array([0.05, -0.02, 0.3]))
    for est in (a, b):
        est.reset(0.0, np.array([0.0, 0.0, 0.7]), np.zeros(3), params.robot.l0)
    for k in range(8):
        t = k * T
        ea = a.measure(t, np.zeros(3), np.zeros(3), R, np.array([0.1, 0.2, 0.3]), q, np.zeros(3))
        eb = b.measure(t, np.zeros(3), np.zeros(3), R, np.array([0.1, 0.2, 0.3]), q, np.zeros(3))
        if 0.004 <= t < 0.01:
            assert eb.omega - ea.omega == pytest.approx(spike.omega, abs=1e-12)
            angle = math.acos(min(1.0, (np.trace(ea.R.T @ eb.R) - 1) / 2))
            assert angle == pytest.approx(math.radians(4.0), rel=0.02)
        else:
            assert np.array_equal(eb.omega, ea.omega) and np.array_equal(eb.R, ea.R)
        assert np.array_equal(eb.q, ea.q)


# --------------------------------------------------------------------------- latency spike

DELAYED = SensingPreset(name="true_state_with_latency", kinematic_estimator=False, latency=True)


def test_latency_spike_below_the_period_delays_the_actuation(params, tmp_path):
    """delay_s = 1.5 ms on the ticks in [19.5, 30.5) ms (k = 10..15): the delay signal is exactly the spike
    there (the controller has no compute latency) and a torque step at k0 = 12 lands 1.5 ms into its tick:
    J_m qd jumps by tau (T - 1.5 ms) over it (the zero-order hold, as in test_sim_loop)."""
    spike, k0, tau = 1.5e-3, 12, np.array([0.01, -0.02, 0.005])
    path = _scenario(tmp_path, "", _fault(kind="latency_spike", start_s=0.0195, end_s=0.0305, delay_s=spike), duration=0.06)
    log = simulate(params, path, _TorqueStep(k0, tau), sensing=DELAYED, seed=3, progress=False).log
    window = _in(log["t"], 0.0195, 0.0305)
    assert np.flatnonzero(window).tolist() == [10, 11, 12, 13, 14, 15]
    delay = log["delay_s"]
    assert np.all(delay[window] == spike)
    assert np.all((delay[~window] > 0) & (delay[~window] < 1e-3))
    J_m = params.robot.leg.motor_armature
    qd = log["qd"]
    assert np.all(qd[: k0 + 1] == 0.0)
    assert qd[k0 + 1] == pytest.approx(tau / J_m * (T - spike), rel=1e-9, abs=1e-12)
    assert np.all(log["fault_active"][window] == FAULT_BITS["latency_spike"]) and not log["late_tick"].any()


def test_latency_spike_above_the_period_drops_the_ticks(params, tmp_path):
    """delay_s = 3 ms > T: every actuation of k = 10..15 arrives after the next tick and is dropped (the zero
    torque holds), so the step sent from k0 = 12 first acts from tick 16, at t_16 + its sampled delay."""
    k0, tau = 12, np.array([0.01, -0.02, 0.005])
    path = _scenario(tmp_path, "", _fault(kind="latency_spike", start_s=0.0195, end_s=0.0305, delay_s=0.003), duration=0.06)
    result = simulate(params, path, _TorqueStep(k0, tau), sensing=DELAYED, seed=3, progress=False)
    log = result.log
    window = _in(log["t"], 0.0195, 0.0305)
    assert np.array_equal(log["late_tick"], window) and result.meta["late_ticks"] == 6
    J_m, qd = params.robot.leg.motor_armature, log["qd"]
    assert np.all(qd[:17] == 0.0)
    assert qd[17] == pytest.approx(tau / J_m * (T - log["delay_s"][16]), rel=1e-9, abs=1e-12)


# --------------------------------------------------------------------------- metadata, bits, validation


def test_meta_lists_the_faults_and_pushes_as_they_acted(params, tmp_path):
    """`meta["pushes"]`: the pushes that acted, their end clipped to the run; `meta["faults"]`: t_end_s None
    when still active at the end; both survive a save and load; overlapping faults set their bits together."""
    pushes = (
        '[[push]]\nstart_s = 0.02\nduration_s = 0.03\nforce_N = [0.0, 0.0, -20.0]\npoint = "rotor_1"\n'
        '[[push]]\nstart_s = 0.15\nduration_s = 0.1\nforce_N = [5.0, 0.0, 0.0]\npoint = "trunk"\n'
    )
    faults = (_fault(kind="latency_spike", start_s=0.01, end_s=0.05, delay_s=0.001)
              + _fault(kind="imu_spike", start_s=0.04, end_s=0.5, omega_radps=[0.0, 0.0, 1.0])
              + _fault(kind="encoder_freeze", start_s=0.19))  # fmt: skip
    text = 'duration_s = 0.8\nsensing = "ideal"\n[initial]\napex_height_m = 3.0\n' + STILL + FLOOR + pushes + faults
    text += '[[push]]\nstart_s = 0.5\nduration_s = 0.01\nforce_N = [1.0, 0.0, 0.0]\npoint = "trunk"\n'
    path = tmp_path / "meta.toml"
    path.write_text(text)
    result = simulate(params, str(path), _Constant(), duration=0.2, progress=False)
    meta = result.meta
    assert [(p["t_start_s"], p["t_end_s"]) for p in meta["pushes"]] == [(0.02, 0.05), (0.15, pytest.approx(0.2))]
    assert meta["pushes"][0]["detail"].startswith("push@rotor_1: [0, 0, -20] N (W) for 30 ms")
    assert [(f["kind"], f["t_start_s"], f["t_end_s"]) for f in meta["faults"]] == [
        ("latency_spike", 0.01, 0.05), ("imu_spike", 0.04, None), ("encoder_freeze", 0.19, None),
    ]  # fmt: skip
    assert all(set(f) == {"kind", "t_start_s", "t_end_s", "detail"} and f["detail"] for f in meta["faults"])
    t, bits = result.log["t"], result.log["fault_active"]
    both = FAULT_BITS["latency_spike"] | FAULT_BITS["imu_spike"]
    assert np.all(bits[_in(t, 0.04, 0.05)] == both)
    assert np.all(bits[_in(t, 0.19, 1.0)] == FAULT_BITS["imu_spike"] | FAULT_BITS["encoder_freeze"])
    assert np.all(bits[t < 0.01] == 0)
    assert meta["fault_bits"] == FAULT_BITS and result.log.unit("fault_active") == "code"
    loaded = RunLog.load(result.log.save(tmp_path / "run"))
    assert loaded.meta["faults"] == meta["faults"] and loaded.meta["pushes"] == meta["pushes"]
    assert np.array_equal(loaded["fault_active"], bits)


def test_packaged_scenarios_have_no_faults_and_list_their_pushes(params):
    assert load_scenario("push").faults == () and load_scenario("indoor").faults == ()
    model = FaultModel(())
    assert not model and not model.rotors and not model.sensors and not model.links
    assert model.link_delay(1.0, 2e-4) == 2e-4 and model.breakpoints(0.0, 1.0) == []


BASE = 'duration_s = 2.0\n' + STILL + FLOOR


@pytest.mark.parametrize("fault, message", [
    ({"kind": "explode", "start_s": 0.5}, r"fault\[0\]\.kind: must be one of \['rotor_stuck'"),
    ({"start_s": 0.5, "rotor": 1}, r"fault\[0\]\.kind: missing"),
    ({"kind": "rotor_stuck", "start_s": -0.1, "rotor": 1}, r"fault\[0\]\.start_s: must be non-negative"),
    ({"kind": "rotor_stuck", "start_s": 2.5, "rotor": 1}, r"fault\[0\]\.start_s: must be before the end of the run"),
    ({"kind": "rotor_stuck", "start_s": 0.5, "rotor": 4}, r"fault\[0\]\.rotor: must be an integer from 1 to 3 \(got 4\)"),
    ({"kind": "rotor_stuck", "start_s": 0.5, "rotor": 0}, r"fault\[0\]\.rotor: must be an integer from 1 to 3"),
    ({"kind": "rotor_stuck", "start_s": 0.5, "rotor": 1.5}, r"fault\[0\]\.rotor: must be an integer"),
    ({"kind": "rotor_stuck", "start_s": 0.5}, r"fault\[0\]\.rotor: missing"),
    ({"kind": "rotor_stuck", "start_s": 0.5, "end_s": 0.4, "rotor": 1}, r"fault\[0\]\.end_s: must be after start_s = 0\.5 s"),
    ({"kind": "rotor_stuck", "start_s": 0.5, "end_s": 0.5, "rotor": 1}, r"fault\[0\]\.end_s: must be after start_s"),
    ({"kind": "encoder_freeze", "start_s": 0.5, "rotor": 1}, r"fault\[0\]\.rotor: unknown key"),
    ({"kind": "encoder_dropout", "start_s": 0.5, "joints": [0]}, r"fault\[0\]\.joints\[0\]: must be an integer from 1 to 3"),
    ({"kind": "encoder_dropout", "start_s": 0.5, "joints": [2, 2]}, r"fault\[0\]\.joints: lists a joint twice"),
    ({"kind": "encoder_freeze", "start_s": 0.5, "joints": []}, r"fault\[0\]\.joints: must be a non-empty list"),
    ({"kind": "imu_spike", "start_s": 0.5}, r"fault\[0\]: an imu_spike needs omega_radps and/or attitude_error_deg"),
    ({"kind": "imu_spike", "start_s": 0.5, "omega_radps": [1.0, 0.0]}, r"fault\[0\]\.omega_radps: must be a list of 3"),
    ({"kind": "imu_spike", "start_s": 0.5, "attitude_error_deg": [200.0, 0.0, 0.0]}, r"fault\[0\]\.attitude_error_deg: the rotation"),
    ({"kind": "latency_spike", "start_s": 0.5}, r"fault\[0\]\.delay_s: missing"),
    ({"kind": "latency_spike", "start_s": 0.5, "delay_s": 0.0}, r"fault\[0\]\.delay_s: must be positive"),
    ({"kind": "latency_spike", "start_s": "soon", "delay_s": 0.001}, r"fault\[0\]\.start_s: must be a number"),
])  # fmt: skip
def test_fault_entries_are_validated_naming_file_entry_and_field(tmp_path, fault, message):
    path = tmp_path / "bad.toml"
    path.write_text(BASE + _fault(**fault))
    with pytest.raises(ScenarioError, match=message) as err:
        load_scenario(str(path))
    assert str(path) in str(err.value)


def test_fault_validation_names_the_entry_index_and_the_table_shape(tmp_path):
    good = _fault(kind="encoder_freeze", start_s=0.5)
    path = tmp_path / "second.toml"
    path.write_text(BASE + good + _fault(kind="latency_spike", start_s=1.0, end_s=0.2, delay_s=0.002))
    with pytest.raises(ScenarioError, match=r"fault\[1\]\.end_s"):
        load_scenario(str(path))
    path.write_text("fault = 3\n" + BASE)
    with pytest.raises(ScenarioError, match=r"fault: must be an array of tables"):
        load_scenario(str(path))
    path.write_text(BASE + good)
    (freeze,) = load_scenario(str(path)).faults
    assert freeze == EncoderFreeze(start=0.5, end=None, joints=(1, 2, 3))


def test_fault_objects_check_their_fields():
    with pytest.raises(ValueError, match="rotor_stuck.rotor"):
        RotorStuck(rotor=4, start=0.0)
    with pytest.raises(ValueError, match="latency_spike.end"):
        LatencySpike(start=1.0, end=0.5, delay=0.001)
    with pytest.raises(ValueError, match="latency_spike.delay"):
        LatencySpike(start=1.0, delay=-0.001)
    with pytest.raises(ValueError, match="encoder_dropout.start"):
        EncoderDropout(start=math.nan)
    with pytest.raises(ValueError, match="imu_spike"):
        ImuSpike(start=0.0)
    with pytest.raises(TypeError, match="fault objects"):
        FaultModel(["rotor_stuck"])


EXAMPLES = {"fault_rotor_stuck": RotorStuck, "fault_encoder_freeze": EncoderFreeze, "fault_encoder_dropout": EncoderDropout,
            "fault_imu_spike": ImuSpike, "fault_latency_spike": LatencySpike}  # fmt: skip


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_example_fault_scenarios_are_indoor_plus_one_fault(name):
    """The packaged examples (`configs/scenarios/fault_*.toml`, run by path) differ from indoor.toml only by
    their name, description and one [[fault]] at 2.0 s."""
    example, indoor = load_scenario(str(scenario_path(name))), load_scenario("indoor")
    for field in ("duration", "seed", "sensing", "initial", "command", "terrain", "pushes", "wind"):
        assert getattr(example, field) == getattr(indoor, field), field
    (fault,) = example.faults
    assert type(fault) is EXAMPLES[name] and fault.start == 2.0


def test_changed_fault_values_are_validated_naming_the_key():
    path = str(scenario_path("fault_rotor_stuck"))
    assert scenario_with_values(path, {"fault[0].end_s": 2.5}).faults == (RotorStuck(rotor=1, start=2.0, end=2.5),)
    with pytest.raises(ScenarioError, match=r"^fault\[0\]\.rotor: must be an integer from 1 to 3"):
        scenario_with_values(path, {"fault[0].rotor": 5})
    with pytest.raises(ScenarioError, match=r"^fault\[0\]\.end_s: must be after start_s"):
        scenario_with_values(path, {"fault[0].end_s": 1.0})
