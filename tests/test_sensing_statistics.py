"""Sensing and wind statistics over long samples against the configured values (bias, quantization, gusts)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hopopt.models import so3
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.sim.disturbances import DisturbanceModel, Disturbances, Wind
from hopopt.sim.sensing import PRESETS, Estimator, LatencyModel

N = 20_000  # ticks (40 s at 500 Hz): standard errors of 0.7 % of a standard deviation


def _sample(params, sensing, seed, n=N, q=None, R=None, omega=np.array([0.3, -0.2, 0.1])):
    leg = Leg3RSR(params)
    q = leg.ik([0.01, -0.02, -0.44]) if q is None else q
    R = np.asarray(so3.rpy_to_R(np.array([0.1, -0.05, 0.4]))) if R is None else R
    est = Estimator(params, sensing, np.random.default_rng(seed))
    est.reset(0.0, np.array([0.0, 0.0, 0.5]), np.zeros(3), float(np.linalg.norm(leg.fk(q))))
    out = [est.measure(0.002 * k, np.zeros(3), np.zeros(3), R, omega, q, np.zeros(3)) for k in range(n)]
    return est, q, R, omega, out


def test_gyro_and_attitude_bias_and_noise_have_the_configured_statistics(params):
    """omega_meas - omega = b + n: the mean over 40 s is the run's bias, the spread the white noise; biases vary by seed."""
    s = PRESETS["realistic"]
    est, q, R, omega, out = _sample(params, s, seed=3)
    gyro = np.array([o.omega for o in out]) - omega
    # White noise: std per axis within 3 % of the configured 3 mrad/s; lag-1 autocorrelation ~ 0.
    assert gyro.std(axis=0) == pytest.approx([s.gyro_noise] * 3, rel=0.03)
    centred = gyro - gyro.mean(axis=0)
    lag1 = np.sum(centred[1:] * centred[:-1], axis=0) / np.sum(centred**2, axis=0)
    assert np.all(np.abs(lag1) < 4 / math.sqrt(N))
    # The mean is the constant bias of this run, to 4 standard errors.
    np.testing.assert_allclose(gyro.mean(axis=0), est._gyro_bias, atol=4 * s.gyro_noise / math.sqrt(N))
    # Attitude: R_meas = R exp(b_R + n_R): log(R^T R_meas) has mean b_R and std = attitude_noise.
    err = np.array([so3.log(R.T @ o.R) for o in out])
    assert err.std(axis=0) == pytest.approx([s.attitude_noise] * 3, rel=0.03)
    np.testing.assert_allclose(err.mean(axis=0), est._attitude_bias, atol=4 * s.attitude_noise / math.sqrt(N))
    # Across runs the biases are draws with the configured spread (roll/pitch; yaw 3x): 400 seeds.
    biases = np.array([Estimator(params, s, np.random.default_rng(seed))._attitude_bias for seed in range(400)])
    assert biases.std(axis=0) == pytest.approx(s.attitude_bias * np.array([1.0, 1.0, 3.0]), rel=0.12)  # chi, 400 draws: 3.5 sigma
    gyro_biases = np.array([Estimator(params, s, np.random.default_rng(seed))._gyro_bias for seed in range(400)])
    assert gyro_biases.std(axis=0) == pytest.approx([s.gyro_bias] * 3, rel=0.12)


def test_encoders_are_quantized_to_the_resolution(params):
    """Without encoder noise q_meas is q rounded to the 14-bit step; with it, the error is noise plus a uniform step."""
    s = PRESETS["realistic"]
    step = s.encoder_resolution
    assert step == pytest.approx(2 * math.pi / 2**14)
    clean = dataclasses.replace(s, encoder_noise=0.0)
    leg = Leg3RSR(params)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = leg.ik([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), -rng.uniform(0.38, 0.46)])
        _, _, _, _, out = _sample(params, clean, seed=1, n=1, q=q)
        q_meas = out[0].q
        np.testing.assert_allclose(q_meas / step, np.round(q_meas / step), atol=1e-6)  # on the grid
        assert np.all(np.abs(q_meas - q) <= step / 2 + 1e-12)  # the nearest grid point
        np.testing.assert_allclose(q_meas, np.round(q / step) * step, atol=1e-12)
    # With the encoder noise (0.1 mrad, a quarter of the 0.38 mrad step) at a fixed q the reading is
    # grid point k with probability Phi((k + 1/2) step - q) - Phi((k - 1/2) step - q): its mean and
    # mean square error, summed over the grid, against 20 000 readings.
    from scipy.stats import norm

    _, q, _, _, out = _sample(params, s, seed=5)
    e = np.array([o.q for o in out]) - q
    for i in range(3):
        k = np.arange(math.floor(q[i] / step) - 8, math.floor(q[i] / step) + 9)
        prob = norm.cdf(((k + 0.5) * step - q[i]) / s.encoder_noise) - norm.cdf(((k - 0.5) * step - q[i]) / s.encoder_noise)
        mean, square = prob @ (k * step - q[i]), prob @ (k * step - q[i]) ** 2
        sd = math.sqrt(square - mean**2)
        assert abs(e[:, i].mean() - mean) < 4 * sd / math.sqrt(N)
        assert np.mean(e[:, i] ** 2) == pytest.approx(square, rel=0.05)
    qd = np.array([o.qd for o in out])
    assert qd.std(axis=0) == pytest.approx([s.joint_rate_noise] * 3, rel=0.03)


def test_link_latency_has_the_papers_mean_and_99th_percentile():
    """The LCM round trip (paper Sec. II): about 0.2 ms mean, below 0.5 ms for 99 % (model: p99 0.45 ms)."""
    s = PRESETS["realistic"]
    model = LatencyModel(s, np.random.default_rng(0), 0.002)
    delays = np.array([model.sample() for _ in range(200_000)])
    assert delays.mean() == pytest.approx(s.latency_mean, rel=0.01)
    assert np.percentile(delays, 99) == pytest.approx(s.latency_p99, rel=0.02)
    assert np.mean(delays < 0.5e-3) > 0.99 and delays.max() <= 0.9 * 0.002
    assert LatencyModel(PRESETS["ideal"], np.random.default_rng(0), 0.002).sample() == 0.0


def test_wind_gusts_are_an_ou_process_with_the_configured_mean_variance_and_correlation():
    """Exact OU updates: stationary mean, std gust_std per component, autocorrelation exp(-dt / T)."""
    wind = Wind(mean=np.array([2.0, -1.0, 0.0]), gust_std=0.8, gust_time_constant=0.5)
    model = DisturbanceModel(Disturbances(wind=wind), np.random.default_rng(11))
    dt, n = 0.002, 500_000  # 1000 s = 2000 time constants
    samples = np.empty((n, 3))
    for k in range(n):
        model.advance_wind(dt)
        samples[k] = model.wind_velocity
    # Effective sample count of an OU series: n dt / (2 T) = 1000: the mean to 4 / sqrt(1000) gust std.
    np.testing.assert_allclose(samples.mean(axis=0), wind.mean, atol=4 * 0.8 / math.sqrt(1000))
    assert samples.std(axis=0) == pytest.approx([0.8] * 3, rel=0.08)
    lag = int(round(0.25 / dt))  # half a time constant: exp(-0.5)
    g = samples - samples.mean(axis=0)
    rho = np.sum(g[lag:] * g[:-lag], axis=0) / np.sum(g * g, axis=0)
    np.testing.assert_allclose(rho, math.exp(-0.25 / 0.5), atol=0.05)
    # The drag force follows the gusting air velocity: 1/2 rho C_d A |w - v| (w - v).
    F = model.wind_force(np.array([0.5, 0.0, 0.0]))
    relative = model.wind_velocity - np.array([0.5, 0.0, 0.0])
    np.testing.assert_allclose(F, 0.5 * 1.2 * wind.drag_area * np.linalg.norm(relative) * relative, rtol=1e-12)
