"""The sampled-data loop: zero-order hold and latency, sensing, seeds, the run log, metrics and figures."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from hopopt.analysis.metrics import SUMMARY_KEYS, hop_touchdowns, summarize
from hopopt.analysis.run_figures import save_run
from hopopt.hfa import HFAController
from hopopt.interface import Actuation
from hopopt.sim import ControllerOff, RunLog, simulate
from hopopt.timing import ZERO_TIMING
from hopopt.sim.sensing import PRESETS, LatencyModel, SensingPreset

FLOOR = '[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8\n'
STILL = "[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n"


def _scenario(tmp_path, text, name="case"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return str(path)


class _TorqueStep:
    """Zero until tick k0, then a constant hip torque (test-only controller)."""

    rate_hz = 500.0

    def __init__(self, k0, tau):
        self.k0, self.tau, self.k = k0, np.array(tau, float), 0

    def reset(self, estimate):
        self.k = 0

    def step(self, t, estimate, command):
        out = self.tau.copy() if self.k >= self.k0 else np.zeros(3)
        self.k += 1
        return Actuation(tau_m=out, thrusts=np.zeros(3), diagnostics={"phase": "flight", "count": self.k})


def test_zero_order_hold_with_latency(params, tmp_path):
    """Flight, torque step at tick k0: J_m qd jumps by tau (T - delay_k0) over that tick, tau T afterwards."""
    path = _scenario(tmp_path, 'duration_s = 0.1\nsensing = "ideal"\n[initial]\napex_height_m = 3.0\n' + STILL + FLOOR)
    delayed = SensingPreset(name="true_state_with_latency", kinematic_estimator=False, latency=True)
    k0, tau = 10, np.array([0.01, -0.02, 0.005])
    result = simulate(params, path, _TorqueStep(k0, tau), sensing=delayed, seed=3, progress=False)
    log = result.log
    J_m, T = params.robot.leg.motor_armature, 0.002
    delay = log["delay_s"]
    assert np.all(delay > 0) and np.all(delay < 1e-3)
    qd = log["qd"]
    assert np.all(qd[: k0 + 1] == 0.0)
    assert qd[k0 + 1] == pytest.approx(tau / J_m * (T - delay[k0]), rel=1e-9, abs=1e-12)
    assert qd[k0 + 5] - qd[k0 + 4] == pytest.approx(tau / J_m * T, rel=1e-9)
    # String diagnostics become integer codes, numbers become signals.
    assert log.meta["diagnostic_codes"]["phase"] == {"flight": 0}
    assert log["diag_count"][:3] == pytest.approx([1, 2, 3])


def test_latency_distribution():
    rng = np.random.default_rng(0)
    model = LatencyModel(PRESETS["realistic"], rng, 0.002)
    samples = np.array([model.sample() for _ in range(20000)])
    assert samples.mean() == pytest.approx(0.2e-3, rel=0.03)
    assert np.percentile(samples, 99) < 0.5e-3
    assert LatencyModel(PRESETS["ideal"], rng, 0.002).sample() == 0.0


def _hop_scenario(tmp_path, duration=1.2):
    return _scenario(tmp_path, f'duration_s = {duration}\nsensing = "realistic"\n' + STILL + FLOOR, "hop")


def _comparable(log):
    # Wall-clock timings are the only signals allowed to differ between identical runs.
    return {name: log[name] for name in log.reproducible_names}


def test_same_seed_same_log_different_seed_differs(params, tmp_path):
    path = _hop_scenario(tmp_path, duration=0.6)
    a = simulate(params, path, HFAController(params), seed=7, progress=False).log
    b = simulate(params, path, HFAController(params), seed=7, progress=False).log
    c = simulate(params, path, HFAController(params), seed=8, progress=False).log
    sa, sb = _comparable(a), _comparable(b)
    assert sa.keys() == sb.keys()
    for name in sa:
        assert np.array_equal(sa[name], sb[name], equal_nan=True), name
    assert [(e.t, e.name) for e in a.events] == [(e.t, e.name) for e in b.events]
    assert not np.array_equal(a["est_omega"], c["est_omega"])
    assert not np.array_equal(a["delay_s"], c["delay_s"])
    # Ideal sensing and zero compute latency have no randomness at all: the seed does not matter.
    d = simulate(params, path, HFAController(params, timing=ZERO_TIMING), sensing="ideal", seed=1, progress=False).log
    e = simulate(params, path, HFAController(params, timing=ZERO_TIMING), sensing="ideal", seed=2, progress=False).log
    assert np.array_equal(d["p"], e["p"])
    # The modeled compute latency is the seed's only randomness under ideal sensing.
    f = simulate(params, path, HFAController(params), sensing="ideal", seed=1, progress=False).log
    g = simulate(params, path, HFAController(params), sensing="ideal", seed=2, progress=False).log
    assert not np.array_equal(f["compute_latency_s"], g["compute_latency_s"])
    assert np.array_equal(f["delay_s"], f["compute_latency_s"])


def test_kinematic_estimator_without_noise(params, tmp_path):
    """Noise-free `realistic` estimator: exact in stance (foot fixed), ballistic in flight (zero thrust)."""
    clean = replace(PRESETS["realistic"], name="clean", attitude_noise=0.0, attitude_bias=0.0, gyro_noise=0.0,
                    gyro_bias=0.0, encoder_resolution=0.0, encoder_noise=0.0, joint_rate_noise=0.0, latency=False)  # fmt: skip
    result = simulate(params, _hop_scenario(tmp_path), HFAController(params, propellers_enabled=False), sensing=clean,
                      propellers_enabled=False, progress=False)  # fmt: skip
    log = result.log
    stance = (log["contact_mode"] == 1) & (log["est_contact"] == 1)
    assert stance.sum() > 20
    assert log["est_v"][stance] == pytest.approx(log["v"][stance], abs=1e-9)
    assert log["est_p"][stance, 2] == pytest.approx(log["p_z"][stance], abs=1e-9)  # re-anchored on the floor, z = 0
    # Flight (both agree): the estimate is the ballistic prediction from the last stance sample, so its
    # error is constant over each flight (the truth is ballistic too, with no thrust).
    flight = (log["contact_mode"] == 0) & (log["est_contact"] == 0) & (log["t"] > 0.3)
    error = log["est_v"][flight] - log["v"][flight]
    runs = np.split(error, np.flatnonzero(np.diff(np.flatnonzero(flight)) > 1) + 1)
    assert len(runs) >= 2
    for run in runs:
        assert run == pytest.approx(np.broadcast_to(run[0], run.shape), abs=1e-9)


def test_realistic_estimate_is_noisy_but_close(params, tmp_path):
    result = simulate(params, _hop_scenario(tmp_path, 0.8), HFAController(params), progress=False)
    log = result.log
    roll_error = np.degrees(log["est_roll"] - log["roll"])
    assert 0.005 < np.std(roll_error) < 1.0
    assert np.max(np.abs(log["est_q"] - log["q"])) < 1e-3
    assert np.max(np.abs(log["est_omega"] - log["omega"])) < 0.05


def test_run_log_roundtrip_and_atomic_save(params, tmp_path):
    path = _scenario(tmp_path, 'duration_s = 0.3\nsensing = "ideal"\n' + STILL + FLOOR)
    result = simulate(params, path, ControllerOff(), progress=False)
    out = result.log.save(tmp_path / "run")
    assert out.name == "log.npz"
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["log.npz"]  # no temporary left behind
    loaded = RunLog.load(tmp_path / "run")
    assert loaded.names == result.log.names
    for name in loaded.names:
        assert np.array_equal(loaded[name], result.log[name], equal_nan=True)
    assert [(e.t, e.name, e.mode_from, e.mode_to) for e in loaded.events] == [
        (e.t, e.name, e.mode_from, e.mode_to) for e in result.events
    ]
    assert loaded.meta["scenario"] == "case" and loaded.meta["plant"] == "srb"
    with pytest.raises(KeyError, match="no signal 'rol'"):
        loaded["rol"]


def test_summary_and_figures(params, tmp_path):
    result = simulate(params, _hop_scenario(tmp_path, 2.2), HFAController(params), progress=False)
    outputs = save_run(result, params, tmp_path / "out")
    summary = json.loads(outputs.summary.read_text())
    for key in SUMMARY_KEYS:
        assert key in summary, key
    log = result.log
    touchdowns = hop_touchdowns(log)
    assert summary["hops"] == len(touchdowns) >= 3
    contact = log["contact_mode"] != 0
    assert summary["peak_compression_mm"] == pytest.approx(1e3 * np.max(params.robot.l0 - log["leg_length"][contact]))
    assert summary["hop_period_mean_s"] == pytest.approx(np.mean(np.diff(touchdowns)))
    assert summary["vel_rmse_mps"]["x"] == pytest.approx(math.sqrt(np.mean(log["v_x"] ** 2)))
    # Attitude metrics recomputed from the logged rotation matrices (ZYX roll/pitch from R, not the log's angles).
    R = log["R"]
    roll, pitch = np.degrees(np.arctan2(R[:, 2, 1], R[:, 2, 2])), np.degrees(-np.arcsin(R[:, 2, 0]))
    assert summary["roll_range_deg"] == pytest.approx([roll.min(), roll.max()], abs=1e-9)
    assert summary["pitch_range_deg"] == pytest.approx([pitch.min(), pitch.max()], abs=1e-9)
    assert summary["roll_std_deg"] == pytest.approx(np.std(roll), abs=1e-9)
    # Apex: the highest CoM between each liftoff and the next touchdown, above the flat floor (z = 0).
    events = [(e.t, e.name) for e in log.events if e.name in ("touchdown", "liftoff")]
    apexes = [log["p_z"][(log["t"] > a) & (log["t"] < b)].max()
              for (a, na), (b, nb) in zip(events, events[1:]) if na == "liftoff" and nb == "touchdown"]  # fmt: skip
    assert len(apexes) >= 2 and summary["apex_height_mean_m"] == pytest.approx(np.mean(apexes), rel=1e-12)
    assert abs(summary["apex_height_mean_m"] - params.hfa.h_des) < 0.15  # the vertical law aims at h_des
    assert summary["fell"] is False and summary["fall_time_s"] is None
    assert summary["events"]["touchdown"] == len(log.events_named("touchdown"))
    assert summary["timing_mode"] == "modeled"
    assert summary["compute_latency_ms"]["median"] == pytest.approx(1e3 * np.median(log["compute_latency_s"]))
    assert summary["fallback_ticks"] == summary["solver_failures"] == summary["late_ticks"] == 0
    for path in (outputs.figures.png, outputs.figures.pdf):
        assert path.stat().st_size > 10_000
    assert outputs.log.is_file()


def test_fall_is_detected_and_stops_the_run(params, tmp_path):
    """Controller off with a tilted start: the passive robot tips over; the run ends at the fall."""
    path = _scenario(tmp_path, 'duration_s = 3.0\nsensing = "ideal"\n[initial]\nrpy_deg = [20.0, 0.0, 0.0]\n' + STILL + FLOOR)
    result = simulate(params, path, ControllerOff(), progress=False)
    summary = summarize(result.log, params)
    assert summary["fell"] and summary["fall_time_s"] < 3.0
    assert result.log["t"][-1] < 3.0
    R = result.log["R"][-1]
    last = summary["fall_reason"]
    assert "roll" in last or "touched the ground" in last or "workspace" in last, last
    assert abs(math.degrees(math.atan2(R[2, 1], R[2, 2]))) > 20.0


def test_simulate_rejects_bad_arguments(params, tmp_path):
    path = _scenario(tmp_path, 'duration_s = 0.1\n' + STILL + FLOOR)
    with pytest.raises(ValueError, match="plant"):
        simulate(params, path, ControllerOff(), plant="rigid_body", progress=False)
    with pytest.raises(TypeError, match="Controller protocol"):
        simulate(params, path, object(), progress=False)
    with pytest.raises(ValueError, match="seed"):
        simulate(params, path, ControllerOff(), seed=-1, progress=False)
    with pytest.raises(ValueError, match="sensing"):
        simulate(params, path, ControllerOff(), sensing="perfect", progress=False)
    with pytest.raises(ValueError, match="duration"):
        simulate(params, path, ControllerOff(), duration=0.0, progress=False)
