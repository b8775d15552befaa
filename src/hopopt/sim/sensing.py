"""Sensing: what the controller sees (`StateEstimate`), and the link latency of the sampled-data loop.

Presets (`PRESETS`, `preset(name)`):

* ``ideal``: the estimate is the true state (p, v, R, omega, q, qd), no latency.
* ``realistic``: IMU and encoder noise, the paper's estimator, and the link
  latency. Every random draw comes from the run's seed (one stream each for
  sensors and latency).

The realistic estimator (paper Sec. III-A; the sensing parameters the paper leaves open are assumed in `configs/pro_omega2.toml`):

* encoders: q_meas = q + n_q rounded to the encoder resolution; qd_meas =
  qd + n_qd (the motor driver's velocity estimate);
* IMU: the attitude estimate R_meas = R exp(b_R + n_R) (a constant
  per-run misalignment b_R plus white noise, body frame), the gyro
  omega_meas = omega + b_omega + n_omega;
* the estimator's own contact flag from the leg length l = ||fk(q_meas)|| with
  the controller's hysteresis (stance when l <= l0 - Delta_td, flight when
  l >= l0): the robot has no contact sensor;
* stance: the foot is taken as fixed, so v = -R_meas (omega_meas x p_foot +
  J(q_meas) qd_meas) (leg kinematics), and p_z = -(R_meas p_foot)_z, the
  height above the foothold: p_z is re-anchored geometrically from the leg
  and the attitude rather than integrated, so it does not drift across hops
  (the ground under the foot is the estimator's z = 0; on slopes and steps it
  is the current foothold);
* flight: ballistic prediction from the last stance estimate (v = v_lo + g
  (t - t_lo), p = p_lo + v_lo (t - t_lo) + g (t - t_lo)^2 / 2), gravity only;
* p_xy is dead-reckoned from the velocity estimate (it drifts, as on the robot).

Sensor faults (`hopopt.sim.faults`, the scenario's `[[fault]]` entries, passed
as `Estimator(..., faults=model)`): an encoder freeze feeds the held readings
through the same kinematics; an encoder dropout gives NaN readings (the
controller sees them) and skips the kinematics that tick (the contact flag
holds, stance coasts at the last stance velocity, flight stays ballistic);
an IMU spike adds to the gyro and turns the attitude estimate in B. With
the ideal preset the estimate is the true state with the same faulty readings.
The random draws are the fault-free run's in every case.

Latency (`LatencyModel`): a log-normal delay with mean 0.2 ms and 99th
percentile 0.45 ms, i.e. the paper's measured LCM round trip (about 0.2 ms on
average, below 0.5 ms for 99 % of cycles). The actuation computed from the
sample at t_k is applied at t_k + delay; the previous one holds until then.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.interface import StateEstimate
from hopopt.models import so3
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.params import Params
from hopopt.compiled import BufferedCall, compiled

__all__ = ["SensingPreset", "PRESETS", "preset", "Estimator", "LatencyModel"]


@dataclass(frozen=True)
class SensingPreset:
    """Sensor and estimator settings (SI units; all noises are standard deviations).

    kinematic_estimator: False gives the true state (noise fields unused).
    latency: apply the link latency (`LatencyModel`).
    """

    name: str
    kinematic_estimator: bool
    latency: bool
    attitude_noise: float = 0.0  # rad, white, per axis
    attitude_bias: float = 0.0  # rad, constant per run, per axis (roll, pitch; yaw x3)
    gyro_noise: float = 0.0  # rad/s, white
    gyro_bias: float = 0.0  # rad/s, constant per run
    encoder_resolution: float = 0.0  # rad, quantization step (0: none)
    encoder_noise: float = 0.0  # rad
    joint_rate_noise: float = 0.0  # rad/s
    latency_mean: float = 0.2e-3  # s
    latency_p99: float = 0.45e-3  # s


PRESETS: dict[str, SensingPreset] = {
    "ideal": SensingPreset(name="ideal", kinematic_estimator=False, latency=False),
    # Assumed values (the paper gives none): the flight controller's filtered
    # MEMS gyro (ICM-42688 class: 2.8 mdeg/s/sqrt(Hz) is 1 mrad/s at 500 Hz;
    # 3 mrad/s with propeller vibration) and its AHRS attitude (0.05 deg
    # white, 0.3 deg misalignment, 3x that in yaw); 14-bit hip encoders and the
    # motor driver's velocity estimate (0.05 rad/s).
    "realistic": SensingPreset(
        name="realistic",
        kinematic_estimator=True,
        latency=True,
        attitude_noise=math.radians(0.05),
        attitude_bias=math.radians(0.3),
        gyro_noise=0.003,
        gyro_bias=0.002,
        encoder_resolution=2 * math.pi / 2**14,
        encoder_noise=1e-4,
        joint_rate_noise=0.05,
    ),
}


def preset(name_or_preset) -> SensingPreset:
    """A preset by name ("ideal", "realistic") or a `SensingPreset` passed through."""
    if isinstance(name_or_preset, SensingPreset):
        return name_or_preset
    try:
        return PRESETS[name_or_preset]
    except (KeyError, TypeError):
        raise ValueError(f"sensing must be one of {sorted(PRESETS)} (got {name_or_preset!r})") from None


class LatencyModel:
    """Log-normal link delay (s) with the preset's mean and 99th percentile, capped below the period."""

    def __init__(self, sensing: SensingPreset, rng: np.random.Generator, period: float):
        self.enabled = sensing.latency
        self.rng = rng
        self.cap = 0.9 * period
        if self.enabled:
            # mean = exp(m + s^2/2), p99 = exp(m + z s), z = 2.3263: solve for s, then m.
            z = 2.3263478740408408
            gap = math.log(sensing.latency_p99 / sensing.latency_mean)
            disc = z * z - 2 * gap
            if disc < 0:
                raise ValueError("latency_p99 is too far above latency_mean for a log-normal delay")
            self.sigma = z - math.sqrt(disc)
            self.mu = math.log(sensing.latency_mean) - self.sigma**2 / 2

    def sample(self) -> float:
        if not self.enabled:
            return 0.0
        return min(self.cap, float(math.exp(self.mu + self.sigma * self.rng.standard_normal())))


def _measurement_function(leg: Leg3RSR, sensing: SensingPreset) -> ca.Function:
    """The sensors and the stance kinematics of one tick as one SX Function (compiled; called every tick).

    Input z (36,): q, qd (3 each), R (9, row-major), omega (3), twelve unit
    normal draws (encoders, joint rates, attitude, gyro), attitude and gyro
    biases (3 each). Output (21,): q_meas, qd_meas, R_meas (row-major),
    omega_meas, leg length l, the stance velocity -R (omega x p_foot +
    J qd) and the stance height -(R p_foot)_z.
    """
    z = ca.SX.sym("z", 36)
    q, qd, omega = z[0:3], z[3:6], z[15:18]
    R = ca.reshape(z[6:15], 3, 3).T
    noise, attitude_bias, gyro_bias = z[18:30], z[30:33], z[33:36]
    q_meas = q + sensing.encoder_noise * noise[0:3]
    if sensing.encoder_resolution > 0:
        q_meas = ca.floor(q_meas / sensing.encoder_resolution + 0.5) * sensing.encoder_resolution
    qd_meas = qd + sensing.joint_rate_noise * noise[3:6]
    R_meas = R @ so3.exp_sx(attitude_bias + sensing.attitude_noise * noise[6:9])
    omega_meas = omega + gyro_bias + sensing.gyro_noise * noise[9:12]
    p_foot = leg.fk_sx(q_meas)
    p_foot_dot = leg.jacobian_sx(q_meas) @ qd_meas
    v_stance = -R_meas @ (ca.cross(omega_meas, p_foot) + p_foot_dot)
    height = -ca.dot(R_meas[2, :].T, p_foot)
    out = ca.vertcat(q_meas, qd_meas, ca.reshape(R_meas.T, 9, 1), omega_meas, ca.norm_2(p_foot), v_stance, height)
    return ca.Function("sim_sensing_measurement", [z], [ca.densify(out)], ["z"], ["measurement"])


_MEASUREMENT_FUNCTIONS: dict[str, ca.Function] = {}


class Estimator:
    """The state estimate the controller sees, for one run (owns its random stream and memory)."""

    def __init__(self, params: Params, sensing: SensingPreset, rng: np.random.Generator, faults=None):
        """faults: a `hopopt.sim.faults.FaultModel` whose encoder and IMU faults corrupt the readings (None: none)."""
        self.params = params
        self.sensing = sensing
        self.rng = rng
        self._faults = faults if faults is not None and faults.sensors else None
        self._last_q_meas: np.ndarray | None = None  # the last encoder readings (rad, rad/s): what a freeze holds
        self._last_qd_meas: np.ndarray | None = None
        self.l0 = params.robot.l0
        self.delta_td = params.hfa.delta_td
        self.g = np.array(params.robot.gravity_vector)
        # The flight prediction runs on floats (3 components; numpy's per-call cost dominates at n = 3).
        self._g, self._half_g = self.g.tolist(), (0.5 * self.g).tolist()
        if sensing.kinematic_estimator:
            key = repr((params.robot.leg, sensing))
            if key not in _MEASUREMENT_FUNCTIONS:
                _MEASUREMENT_FUNCTIONS[key] = compiled(_measurement_function(Leg3RSR(params), sensing))
            self._measurement = BufferedCall(_MEASUREMENT_FUNCTIONS[key])
        self.stance = False
        self._anchor_t = 0.0
        self._anchor_p = [0.0, 0.0, 0.0]  # floats, see `measure`
        self._anchor_v = [0.0, 0.0, 0.0]
        self._p = np.zeros(3)
        self._t_last = 0.0
        s = sensing
        self._attitude_bias = np.zeros(3)
        self._gyro_bias = np.zeros(3)
        if s.kinematic_estimator:
            self._attitude_bias = s.attitude_bias * rng.standard_normal(3) * np.array([1.0, 1.0, 3.0])
            self._gyro_bias = s.gyro_bias * rng.standard_normal(3)
            # The measurement input: the sampled state and the noise draws change every tick, the
            # biases are constant for the run (written once).
            arg = self._measurement.arg
            self._arg_state, self._arg_noise = arg[0:18], arg[18:30]
            arg[30:33] = self._attitude_bias
            arg[33:36] = self._gyro_bias

    def reset(self, t: float, p: np.ndarray, v: np.ndarray, leg_length: float) -> None:
        """Start from a known pose (the robot is placed): p, v (3,) in W at time t."""
        self.stance = leg_length <= self.l0 - self.delta_td
        self._anchor_t, self._t_last = t, t
        self._anchor_p = np.array(p, dtype=float).tolist()
        self._anchor_v = np.array(v, dtype=float).tolist()
        self._p = np.array(p, dtype=float)

    def bookkeeping(self) -> dict:
        """The estimator's memory between ticks, for an engine that continues it elsewhere (`hopopt.sim.compiled_loop`).

        stance (bool); anchor_t, t_last (s); anchor_p, anchor_v, p (3,) W (m, m/s):
        the last stance estimate the flight prediction starts from and the
        last position estimate; attitude_bias (3,) rad and gyro_bias (3,)
        rad/s, the run's constant sensor biases (B); last_q_meas,
        last_qd_meas (3,) rad, rad/s or None: the encoder readings a freeze
        holds (sensor faults only).
        """
        return {
            "stance": bool(self.stance), "anchor_t": float(self._anchor_t), "t_last": float(self._t_last),
            "anchor_p": list(self._anchor_p), "anchor_v": list(self._anchor_v), "p": np.array(self._p, dtype=float),
            "attitude_bias": self._attitude_bias.copy(), "gyro_bias": self._gyro_bias.copy(),
            "last_q_meas": None if self._last_q_meas is None else self._last_q_meas.copy(),
            "last_qd_meas": None if self._last_qd_meas is None else self._last_qd_meas.copy(),
        }  # fmt: skip

    def measure(self, t: float, p, v, R, omega, q, qd) -> StateEstimate:
        """Estimate at time t from the true state (the sensors sample it; only they see it)."""
        s = self.sensing
        if self._faults is not None:
            return self._measure_faulty(t, p, v, R, omega, q, qd)
        if not s.kinematic_estimator:
            return StateEstimate(p=p.copy(), v=v.copy(), R=R.copy(), omega=omega.copy(), q=q.copy(), qd=qd.copy())
        np.concatenate((q, qd, R.ravel(), omega), out=self._arg_state)
        self.rng.standard_normal(out=self._arg_noise)  # one draw per tick: encoders, joint rates, attitude, gyro
        res = self._measurement().copy()
        return self._estimate(t, res, res[0:3], res[3:6], True)

    def _estimate(self, t: float, res: np.ndarray, q_meas, qd_meas, kinematics: bool) -> StateEstimate:
        """The kinematic estimator's update from one measurement `res` (see `_measurement_function`).

        kinematics=False (an encoder dropout): no leg kinematics this tick;
        the contact flag holds, stance coasts at the last stance velocity.
        """
        R_meas, omega_meas = res[6:15].reshape(3, 3), res[15:18]
        if kinematics:
            leg_length = float(res[18])
            if self.stance and leg_length >= self.l0:
                self.stance = False
            elif not self.stance and leg_length <= self.l0 - self.delta_td:
                self.stance = True
        dt = t - self._t_last
        self._t_last = t
        if self.stance:
            if kinematics:
                v_est = res[19:22]
                p_est = self._p + dt * v_est
                p_est[2] = res[22]
            else:
                v_est = np.array(self._anchor_v)
                p_est = self._p + dt * v_est
                p_est[2] = self._p[2]
            self._anchor_t, self._anchor_p, self._anchor_v = t, p_est.tolist(), v_est.tolist()
        else:
            # v_lo + g tau and p_lo + v_lo tau + (g / 2) tau tau, component by component (the
            # same floating-point operations in the same order as on arrays).
            tau = t - self._anchor_t
            v_est = np.array([v + g * tau for v, g in zip(self._anchor_v, self._g)])
            p_est = np.array([p + v * tau + hg * tau * tau for p, v, hg in zip(self._anchor_p, self._anchor_v, self._half_g)])
        self._p = p_est
        return StateEstimate(p=p_est, v=v_est, R=R_meas, omega=omega_meas, q=q_meas, qd=qd_meas)

    def _measure_faulty(self, t: float, p, v, R, omega, q, qd) -> StateEstimate:
        """`measure` with the run's encoder and IMU faults (`hopopt.sim.faults`) applied at the sensors.

        The random draws are the fault-free run's. A frozen joint's reading
        is the last one (fed through the estimator's kinematics); a dropped
        joint's q and qd are NaN and the leg kinematics are skipped; an IMU
        spike adds to the gyro and turns the attitude estimate in B.
        """
        frozen, dropped = self._faults.encoders_at(t)
        imu = self._faults.imu_at(t)
        last_q, last_qd = self._last_q_meas, self._last_qd_meas
        hold = frozen if last_q is not None else ()  # a freeze from the first sample holds that sample
        if not self.sensing.kinematic_estimator:
            q_meas, qd_meas = q.copy(), qd.copy()
            for j in hold:
                q_meas[j], qd_meas[j] = last_q[j], last_qd[j]
            R_meas, omega_meas = R.copy(), omega.copy()
            if imu is not None:
                omega_meas = omega + imu[0]
                R_meas = R @ self._faults.attitude_rotation(imu[1])
            self._remember(q_meas, qd_meas, dropped)
            for j in dropped:
                q_meas[j] = qd_meas[j] = math.nan
            return StateEstimate(p=p.copy(), v=v.copy(), R=R_meas, omega=omega_meas, q=q_meas, qd=qd_meas)
        np.concatenate((q, qd, R.ravel(), omega), out=self._arg_state)
        self.rng.standard_normal(out=self._arg_noise)
        arg = self._measurement.arg
        for j in hold:  # the held reading, without new encoder noise (re-quantizing it changes nothing)
            arg[j], arg[3 + j] = last_q[j], last_qd[j]
            self._arg_noise[j] = self._arg_noise[3 + j] = 0.0
        if imu is not None:
            arg[30:33] = self._attitude_bias + imu[1]
            arg[33:36] = self._gyro_bias + imu[0]
        res = self._measurement().copy()
        if imu is not None:
            arg[30:33] = self._attitude_bias
            arg[33:36] = self._gyro_bias
        q_meas, qd_meas = res[0:3].copy(), res[3:6].copy()
        for j in hold:
            q_meas[j], qd_meas[j] = last_q[j], last_qd[j]
        self._remember(q_meas, qd_meas, dropped)
        for j in dropped:
            q_meas[j] = qd_meas[j] = math.nan
        return self._estimate(t, res, q_meas, qd_meas, not dropped)

    def _remember(self, q_meas: np.ndarray, qd_meas: np.ndarray, dropped) -> None:
        """Keep the readings a freeze would hold (a dropped joint keeps its last received one)."""
        if self._last_q_meas is None:
            self._last_q_meas, self._last_qd_meas = q_meas.copy(), qd_meas.copy()
            return
        for j in range(3):
            if j not in dropped:
                self._last_q_meas[j], self._last_qd_meas[j] = q_meas[j], qd_meas[j]
