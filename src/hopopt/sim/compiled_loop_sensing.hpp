// compiled_loop_sensing.hpp -- the Loop's sensing (sensing.py Estimator): the measurement, the kinematic estimator,
// the encoder and IMU faults at the sensors.
//
// Part of compiled_loop.cpp (one translation unit: included by it, after compiled_loop.hpp, which declares Loop).

#pragma once

#include "compiled_loop.hpp"

namespace {

// One row of the log's estimate block (est_p, est_v, est_R row-major, est_omega, est_q, est_qd: 24 doubles).
inline void write_estimate_row(const double* p, const double* v, const double* R, const double* omega, const double* q,
                               const double* qd, double* est_row) {
  for (int i = 0; i < 3; ++i) est_row[i] = p[i], est_row[3 + i] = v[i], est_row[15 + i] = omega[i];
  for (int i = 0; i < 9; ++i) est_row[6 + i] = R[i];
  for (int i = 0; i < 3; ++i) est_row[18 + i] = q[i], est_row[21 + i] = qd[i];
}

// The measurement Function's input (sim_sensing_measurement): q, qd, R, omega of the plant, then the tick's 12 noise draws.
inline void pack_measurement_input(const double* q, const double* qd, const double* R, const double* omega,
                                   const double* noise, double* in) {
  std::memcpy(in, q, 3 * sizeof(double));
  std::memcpy(in + 3, qd, 3 * sizeof(double));
  std::memcpy(in + 6, R, 9 * sizeof(double));
  std::memcpy(in + 15, omega, 3 * sizeof(double));
  std::memcpy(in + 18, noise, 12 * sizeof(double));
}

// ---------------------------------------------------------------- sensing (sensing.py Estimator.measure / _estimate)
// Estimator.measure
inline void Loop::measure(double t, const double* noise, double* est_row) {
  const double *p = x, *v = x + 3, *R = x + 6, *omega = x + 15, *q = x + 18, *qd = x + 21;
  if (c.n_encoder_faults || c.n_imu_faults) return measure_faulty(t, noise, est_row);
  if (!c.kinematic_estimator) {
    write_estimate_row(p, v, R, omega, q, qd, est_row);
    return;
  }
  pack_measurement_input(q, qd, R, omega, noise, meas_in);
  if (meas(meas_in, meas_out)) casadi_error = true;
  estimate(t, meas_out, meas_out, meas_out + 3, true, est_row);
}

// Estimator._estimate: the kinematic estimator's update from one measurement r (kinematics false: an encoder dropout).
inline void Loop::estimate(double t, const double* r, const double* q_meas, const double* qd_meas, bool kinematics, double* est_row) {
  if (kinematics) {
    double leg_length = r[18];
    if (stance && leg_length >= c.l0) stance = false;
    else if (!stance && leg_length <= c.l_td) stance = true;
  }
  double dt = t - t_last;
  t_last = t;
  double v_est[3], p_est[3];
  if (stance) {
    if (kinematics) {
      for (int i = 0; i < 3; ++i) v_est[i] = r[19 + i], p_est[i] = p_est_prev[i] + dt * v_est[i];
      p_est[2] = r[22];
    } else {  // coast at the last stance velocity, p_z held
      for (int i = 0; i < 3; ++i) v_est[i] = anchor_v[i], p_est[i] = p_est_prev[i] + dt * v_est[i];
      p_est[2] = p_est_prev[2];
    }
    anchor_t = t;
    std::memcpy(anchor_p, p_est, sizeof p_est);
    std::memcpy(anchor_v, v_est, sizeof v_est);
  } else {
    double tau = t - anchor_t;
    for (int i = 0; i < 3; ++i) {
      v_est[i] = anchor_v[i] + c.g[i] * tau;
      p_est[i] = anchor_p[i] + anchor_v[i] * tau + c.half_g[i] * tau * tau;
    }
  }
  std::memcpy(p_est_prev, p_est, sizeof p_est);
  write_estimate_row(p_est, v_est, r + 6, r + 15, q_meas, qd_meas, est_row);
}

// so3.exp_np (Rodrigues, numpy's operations): rotation vector w (3,) rad -> R (3, 3) row-major
inline void Loop::exp_np(const double* w, double* Rot) {
  double theta_sq = np_dot(w, w, 3), a, b;
  if (theta_sq < 1e-8) {  // so3._SMALL_ANGLE_SQ
    a = 1 - theta_sq / 6 + std::pow(theta_sq, 2.0) / 120;
    b = 0.5 - theta_sq / 24 + std::pow(theta_sq, 2.0) / 720;
  } else {
    double theta = std::sqrt(theta_sq);
    a = std::sin(theta) / theta;
    b = (1 - std::cos(theta)) / theta_sq;
  }
  double W[9] = {0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0}, WW[9];
  np_gemm(W, W, false, 3, 3, 3, WW);
  for (int i = 0; i < 9; ++i) Rot[i] = ((i % 4 == 0) ? 1.0 : 0.0) + a * W[i] + b * WW[i];
}

// Estimator._measure_faulty (the encoder and IMU faults of hopopt.sim.faults at the sensors); the draws are the fault-free run's.
inline void Loop::measure_faulty(double t, const double* noise, double* est_row) {
  const double *p = x, *v = x + 3, *R = x + 6, *omega = x + 15, *q = x + 18, *qd = x + 21;
  bool frozen[3] = {false, false, false}, dropped[3] = {false, false, false};  // FaultModel.encoders_at
  for (int f = 0; f < c.n_encoder_faults; ++f) {
    if (!(c.encoder_start[f] <= t && t < c.encoder_end[f])) continue;
    for (int j = 0; j < 3; ++j)
      if (c.encoder_joints[f] & (1 << j)) (c.encoder_dropout[f] ? dropped : frozen)[j] = true;
  }
  bool any_dropped = false;
  for (int j = 0; j < 3; ++j) frozen[j] = frozen[j] && !dropped[j], any_dropped = any_dropped || dropped[j];
  bool imu = false;  // FaultModel.imu_at: np.sum over the active spikes (the first, then each added)
  double imu_w[3] = {0, 0, 0}, imu_a[3] = {0, 0, 0};
  for (int f = 0; f < c.n_imu_faults; ++f) {
    if (!(c.imu_start[f] <= t && t < c.imu_end[f])) continue;
    for (int i = 0; i < 3; ++i) {
      imu_w[i] = imu ? imu_w[i] + c.imu_omega[3 * f + i] : c.imu_omega[3 * f + i];
      imu_a[i] = imu ? imu_a[i] + c.imu_attitude[3 * f + i] : c.imu_attitude[3 * f + i];
    }
    imu = true;
  }
  bool hold[3];
  for (int j = 0; j < 3; ++j) hold[j] = frozen[j] && have_last_meas;
  double q_meas[3], qd_meas[3];
  if (!c.kinematic_estimator) {
    for (int j = 0; j < 3; ++j) q_meas[j] = hold[j] ? last_q_meas[j] : q[j], qd_meas[j] = hold[j] ? last_qd_meas[j] : qd[j];
    double R_meas[9], omega_meas[3];
    std::memcpy(R_meas, R, sizeof R_meas);
    std::memcpy(omega_meas, omega, sizeof omega_meas);
    if (imu) {
      for (int i = 0; i < 3; ++i) omega_meas[i] = omega[i] + imu_w[i];
      double Rot[9];
      exp_np(imu_a, Rot);
      np_gemm(R, Rot, false, 3, 3, 3, R_meas);  // R @ attitude_rotation(imu[1])
    }
    remember(q_meas, qd_meas, dropped);
    for (int j = 0; j < 3; ++j)
      if (dropped[j]) q_meas[j] = qd_meas[j] = NAN;
    write_estimate_row(p, v, R_meas, omega_meas, q_meas, qd_meas, est_row);
    return;
  }
  pack_measurement_input(q, qd, R, omega, noise, meas_in);
  for (int j = 0; j < 3; ++j)
    if (hold[j]) {  // the held reading, without new encoder noise
      meas_in[j] = last_q_meas[j], meas_in[3 + j] = last_qd_meas[j];
      meas_in[18 + j] = meas_in[18 + 3 + j] = 0.0;
    }
  if (imu)
    for (int i = 0; i < 3; ++i) meas_in[30 + i] = c.attitude_bias[i] + imu_a[i], meas_in[33 + i] = c.gyro_bias[i] + imu_w[i];
  if (meas(meas_in, meas_out)) casadi_error = true;
  for (int i = 0; i < 3; ++i) meas_in[30 + i] = c.attitude_bias[i], meas_in[33 + i] = c.gyro_bias[i];
  for (int j = 0; j < 3; ++j)
    q_meas[j] = hold[j] ? last_q_meas[j] : meas_out[j], qd_meas[j] = hold[j] ? last_qd_meas[j] : meas_out[3 + j];
  remember(q_meas, qd_meas, dropped);
  for (int j = 0; j < 3; ++j)
    if (dropped[j]) q_meas[j] = qd_meas[j] = NAN;
  estimate(t, meas_out, q_meas, qd_meas, !any_dropped, est_row);
}

// Estimator._remember: the readings a freeze would hold (a dropped joint keeps its last received one)
inline void Loop::remember(const double* q_meas, const double* qd_meas, const bool* dropped) {
  for (int j = 0; j < 3; ++j)
    if (!have_last_meas || !dropped[j]) last_q_meas[j] = q_meas[j], last_qd_meas[j] = qd_meas[j];
  have_last_meas = true;
}

}  // namespace
