// compiled_loop_disturbances.hpp -- the Loop's fall detector (loop.py _FallDetector, SRBPlant.check), pushes
// (DisturbanceModel.push_inputs) and stuck rotors (FaultModel.plant_input).
//
// Part of compiled_loop.cpp (one translation unit: included by it, after compiled_loop.hpp, which declares Loop).

#pragma once

#include "compiled_loop.hpp"

namespace {

// ---------------------------------------------------------------- fall detector (loop.py _FallDetector.__call__, SRBPlant.check)
inline bool Loop::plant_check() {
  for (int i = 0; i < NX; ++i)
    if (!std::isfinite(x[i])) {
      st.fall_code = 3;
      return true;
    }
  if (kinematics()[42] < 0) {
    st.fall_code = 4;
    return true;
  }
  return false;
}
inline bool Loop::fall_detect() {
  const double* R = x + 6;
  double r20 = R[6], r21 = R[7], r22 = R[8];
  double px = x[0], py = x[1], pz = x[2];
  double roll = std::atan2(r21, r22);
  double pitch = std::asin(py_max(-1.0, py_min(1.0, -r20)));
  if (std::fabs(roll) > c.fall_angle || std::fabs(pitch) > c.fall_angle) {
    st.fall_code = 1;
    st.fall_roll = roll;
    st.fall_pitch = pitch;
    return true;
  }
  if (std::fabs(px - ground_x) + std::fabs(py - ground_y) > 0.05) {
    ground_x = px, ground_y = py;
    ground = height(px, py, patch_index(px, py));
  }
  double lowest = 0.0;  // min(r20 b0 + r21 b1 + r22 b2 for b in points): the first point's, then each smaller one
  for (int j = 0; j < 7; ++j) {
    const double* b = c.body_points + 3 * j;
    double h = r20 * b[0] + r21 * b[1] + r22 * b[2];
    lowest = j == 0 ? h : py_min(lowest, h);
  }
  if (pz + lowest - ground > 0.3) return false;
  double arms[21];
  np_gemm(c.body_points, R, true, 7, 3, 3, arms);  // body_points @ R.T
  for (int j = 0; j < 7; ++j) {
    double pt[3];
    for (int i = 0; i < 3; ++i) pt[i] = x[i] + arms[3 * j + i];
    if (pt[2] <= height(pt[0], pt[1], patch_index(pt[0], pt[1]))) {
      st.fall_code = 2;
      st.fall_point = j;
      return true;
    }
  }
  return false;
}

// ---------------------------------------------------------------- disturbances and faults (disturbances.py DisturbanceModel, faults.py FaultModel)
// DisturbanceModel.push_inputs(t, R) applied to u as loop.py does (R: the trunk's current attitude, sv.R).
// Returns false when no push is active (u is used as it is).
inline bool Loop::push_inputs(double t, const double* u, double* out) {
  double F_point[3] = {0, 0, 0}, r_point[3] = {0, 0, 0}, F_extra[3] = {0, 0, 0}, tau_extra[3] = {0, 0, 0};
  bool first = true;
  for (int j = 0; j < c.n_pushes; ++j) {
    if (!(c.push_start[j] <= t && t < c.push_end[j])) continue;
    const double *force = c.push_force + 3 * j, *point = c.push_point + 3 * j;
    if (first) {
      for (int i = 0; i < 3; ++i) F_point[i] = force[i], r_point[i] = point[i];
      first = false;
    } else {
      double Rp[3], m[3];
      matvec3(x + 6, point, Rp);  // R @ push.point
      cross3(Rp, force, m);
      for (int i = 0; i < 3; ++i) F_extra[i] = F_extra[i] + force[i], tau_extra[i] = tau_extra[i] + m[i];
    }
  }
  bool active = false;
  for (int i = 0; i < 3; ++i) active = active || F_point[i] != 0.0 || F_extra[i] != 0.0;
  if (!active) return false;
  std::memcpy(out, u, NU * sizeof(double));
  for (int i = 0; i < 3; ++i) {
    out[6 + i] += F_extra[i];
    out[9 + i] += tau_extra[i];
    out[12 + i] = F_point[i];
    out[15 + i] = r_point[i];
  }
  return true;
}

// FaultModel.plant_input: a stuck rotor's thrust command is 0 at the plant input (false: none stuck at t).
inline bool Loop::stuck_rotors(double t, const double* u, double* out) {
  bool any = false;
  for (int j = 0; j < c.n_rotor_faults; ++j) {
    if (!(c.rotor_start[j] <= t && t < c.rotor_end[j])) continue;
    if (!any) std::memcpy(out, u, NU * sizeof(double));
    any = true;
    out[2 + c.rotor_index[j]] = 0.0;
  }
  return any;
}

}  // namespace
