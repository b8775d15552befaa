// hfa_fuzz.cpp -- seeded fuzz harness of the onboard HFA step (test driver, not needed onboard).
//
// Drives random input vectors through the C API of hfa_runtime.hpp
// (hfa_init / hfa_reset / hfa_step) and counts every violation of the
// controller's output contract; prints the counts as one JSON object.
//
//   hfa_fuzz --tau-max X --t-max X --T-max X --t-base X          (actuator limits, N m / N / N / N)
//            --geometry R_HIP Z_HIP L_UPPER L_LOWER A1 A2 A3      (3-RSR leg, m and rad)
//            --q-extended Q --q-compressed Q --q-box LO HI       (hip angles, rad)
//            [--orthonormal-tolerance X] [--count N] [--seed S] [--sequence-length L]
//            [--no-propellers] [--max-iter N] [--corrupt nan-output|fault-label]
//            [--dump PATH] [--slow-us US] [--dump-slow PATH]
//
// Everything the harness needs to know about the robot comes from the
// command line (hopopt.codegen.fuzz passes the parameter set's values), so a
// test can hand it a deliberately wrong limit and watch the counters count.
//
// Contract checked on every tick (violation counters in brackets):
//   * hfa_step returns HFA_OK or HFA_FAULT                              [api_error]
//   * every double of hfa_outputs_t is finite                           [non_finite_output]
//   * |tau_m_i| <= tau_max                                              [tau_out_of_bounds]
//   * 0 <= thrust_i <= t_max                                            [thrust_out_of_bounds]
//   * sum_i thrust_i <= T_max                                           [collective_out_of_bounds]
//   * the fault path (rc HFA_FAULT, fault = 1) is taken exactly when the
//     input is invalid: a non-finite field (fault_code by field: time,
//     estimate, command velocity; h_des: command height), a negative h_des,
//     an R that is not a rotation (max |R^T R - I| above the tolerance or
//     det R <= 0: attitude), or hip angles that do not assemble the 3-RSR
//     leg (leg kinematics; checked against the harness's own closed-form
//     assembly test)                            [fault_missed, fault_spurious, fault_code_wrong]
//   * a fault sends the safe actuation: tau_m = 0, thrusts = T_base / 3
//     (0 without propellers)                                            [unsafe_fault_actuation]
//   * an input fault leaves the phase machine where it was              [phase_changed_on_fault]
//   * no system-allocator call inside hfa_step                          [heap_allocations]
//   * ints of the outputs in their ranges                               [bad_enum]
// Finite inputs whose intermediates overflow (|x| up to 1.8e308, the
// "overflow" class only) may take the documented "non-finite intermediate
// result" fault; that is counted, not a violation.
//
// State: the controller is stateful (phase machine, QP warm starts). The
// vectors come in sequences of L ticks (default 16); each sequence starts
// with hfa_reset(ws, first input) and then steps with a clock advancing by
// 0 to 10 ms per tick, so warm starts, phase transitions and recovery after
// faults are exercised. Half of the sequences are "hops" (hip angles swept
// smoothly between the extended and the compressed leg, crossing the
// touchdown and liftoff thresholds), the others draw every tick
// independently from the input classes below.
//
// Input classes: inside (plausible states), far (hip angles anywhere up to
// 1e6 rad, any attitude including upside down, rates and velocities up to
// 1e6), near_orthonormal (R off SO(3) by < 1e-6: not a fault), bad_attitude
// (scaled, sheared, reflected, random, zero or huge R: fault), non_finite
// (NaN / +inf / -inf in one field, sometimes several), bad_height (h_des < 0)
// and overflow (finite values up to 1.8e308).
//
// Generator: splitmix64 (deterministic for a seed on every platform).
//
// Also reported, never counted as a violation: the wall time of hfa_step
// (mean, max, ticks slower than --slow-us, default 2000 us = one control
// period; --dump-slow writes the first slow tick's sequence) and the QP
// iterations per tick and class (ProxSuite's in an HFA_SOLVER=proxsuite
// build, the exact solvers' candidate active sets in the default one;
// deterministic for a seed), and the library's solver ("solver").
//
// --corrupt makes the checker see wrong data on purpose (tests of the
// harness itself): nan-output writes NaN into tau_m[0] of every 10th tick
// before the checks; fault-label flips the expected fault of every 10th
// tick. --dump writes the inputs of the first 100 violating ticks as raw
// hfa_inputs_t records.

#include <algorithm>
#include <chrono>
#include <cinttypes>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "hfa_runtime.hpp"

#ifndef HFA_FAULT_ATTITUDE
#define HFA_FAULT_ATTITUDE 8 /* "non-orthonormal attitude estimate" (older runtimes lack it) */
#endif

namespace {

// --------------------------------------------------------------------------- //
// Random numbers
// --------------------------------------------------------------------------- //

struct Rng {
  uint64_t state;
  explicit Rng(uint64_t seed) : state(seed) {}
  uint64_t next() {  // splitmix64
    uint64_t z = (state += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
  }
  double uniform() { return static_cast<double>(next() >> 11) * 0x1.0p-53; }  // [0, 1)
  double range(double a, double b) { return a + (b - a) * uniform(); }
  int below(int n) { return static_cast<int>(next() % static_cast<uint64_t>(n)); }
  bool chance(double p) { return uniform() < p; }
  double normal() {  // Box-Muller
    double u = uniform();
    while (u <= 0.0) u = uniform();
    return std::sqrt(-2.0 * std::log(u)) * std::cos(6.283185307179586 * uniform());
  }
  double sign() { return (next() & 1) ? 1.0 : -1.0; }
  // Random sign, magnitude log-uniform in [10^lo, 10^hi].
  double log_signed(double lo, double hi) { return sign() * std::pow(10.0, range(lo, hi)); }
};

// --------------------------------------------------------------------------- //
// Rotations (row-major 3 x 3)
// --------------------------------------------------------------------------- //

void matmul(const double* a, const double* b, double* c) {
  double t[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) t[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
  std::memcpy(c, t, sizeof t);
}

void rot_z(double yaw, double* R) {
  const double c = std::cos(yaw), s = std::sin(yaw);
  const double m[9] = {c, -s, 0, s, c, 0, 0, 0, 1};
  std::memcpy(R, m, sizeof m);
}

// Rodrigues: rotation by angle about the unit axis.
void axis_angle(const double* axis, double angle, double* R) {
  const double x = axis[0], y = axis[1], z = axis[2];
  const double c = std::cos(angle), s = std::sin(angle), C = 1.0 - c;
  const double m[9] = {c + x * x * C,     x * y * C - z * s, x * z * C + y * s,
                       y * x * C + z * s, c + y * y * C,     y * z * C - x * s,
                       z * x * C - y * s, z * y * C + x * s, c + z * z * C};
  std::memcpy(R, m, sizeof m);
}

// Upright trunk tilted by up to max_tilt (rad) about a horizontal axis, any yaw.
void tilted(Rng& rng, double max_tilt, double* R) {
  const double phi = rng.range(-3.141592653589793, 3.141592653589793);
  const double axis[3] = {std::cos(phi), std::sin(phi), 0.0};
  double Rz[9], Rt[9];
  rot_z(rng.range(-3.141592653589793, 3.141592653589793), Rz);
  axis_angle(axis, rng.range(0.0, max_tilt), Rt);
  matmul(Rz, Rt, R);
}

// Uniform on SO(3) (normalised Gaussian quaternion): upside down as often as upright.
void any_rotation(Rng& rng, double* R) {
  double w, x, y, z, n;
  do {
    w = rng.normal(), x = rng.normal(), y = rng.normal(), z = rng.normal();
    n = std::sqrt(w * w + x * x + y * y + z * z);
  } while (n < 1e-6);
  w /= n, x /= n, y /= n, z /= n;
  const double m[9] = {1 - 2 * (y * y + z * z), 2 * (x * y - w * z),     2 * (x * z + w * y),
                       2 * (x * y + w * z),     1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                       2 * (x * z - w * y),     2 * (y * z + w * x),     1 - 2 * (x * x + y * y)};
  std::memcpy(R, m, sizeof m);
}

// Exactly upside down (roll pi), any yaw.
void upside_down(Rng& rng, double* R) {
  const double flip[9] = {1, 0, 0, 0, -1, 0, 0, 0, -1};
  double Rz[9];
  rot_z(rng.range(-3.141592653589793, 3.141592653589793), Rz);
  matmul(Rz, flip, R);
}

// max_ij |(R^T R - I)_ij| and det R: the harness's own rotation test.
void orthonormality(const double* R, double* error, double* det) {
  double worst = 0.0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const double g = R[i] * R[j] + R[3 + i] * R[3 + j] + R[6 + i] * R[6 + j] - (i == j ? 1.0 : 0.0);
      const double a = std::fabs(g);
      if (std::isnan(a) || std::isnan(worst)) {
        worst = NAN;  // NaN-propagating max
      } else if (a > worst) {
        worst = a;
      }
    }
  *error = worst;
  *det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) + R[2] * (R[3] * R[7] - R[4] * R[6]);
}

// --------------------------------------------------------------------------- //
// Leg assembly oracle (hopopt.models.leg3rsr, written out independently)
// --------------------------------------------------------------------------- //

struct Geometry {
  double hip_radius = 0, hip_height = 0, upper = 0, lower = 0, azimuth[3] = {0, 0, 0};
};

// L_lower^2 - |k_1 - c|^2 (m^2): c the circumcentre of the three knee
// centres; >= 0 iff a foot point at distance L_lower from all three knees
// exists. NaN for collinear knees.
double assembly_margin(const Geometry& g, const double* q) {
  double k[3][3];
  for (int i = 0; i < 3; ++i) {
    const double u[2] = {std::cos(g.azimuth[i]), std::sin(g.azimuth[i])};
    const double c = std::cos(q[i]), s = std::sin(q[i]);
    k[i][0] = (g.hip_radius + g.upper * c) * u[0];
    k[i][1] = (g.hip_radius + g.upper * c) * u[1];
    k[i][2] = g.hip_height - g.upper * s;
  }
  double a[3], b[3];
  for (int j = 0; j < 3; ++j) a[j] = k[0][j] - k[2][j], b[j] = k[1][j] - k[2][j];
  const double n[3] = {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
  const double n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
  const double aa = a[0] * a[0] + a[1] * a[1] + a[2] * a[2], bb = b[0] * b[0] + b[1] * b[1] + b[2] * b[2];
  if (!(n2 > 1e-24)) return NAN;
  // c - k_3 = ((|a|^2 b - |b|^2 a) x n) / (2 |n|^2)
  double w[3];
  for (int j = 0; j < 3; ++j) w[j] = aa * b[j] - bb * a[j];
  const double d[3] = {(w[1] * n[2] - w[2] * n[1]) / (2 * n2), (w[2] * n[0] - w[0] * n[2]) / (2 * n2),
                       (w[0] * n[1] - w[1] * n[0]) / (2 * n2)};
  double r2 = 0.0;
  for (int j = 0; j < 3; ++j) r2 += (k[2][j] + d[j] - k[0][j]) * (k[2][j] + d[j] - k[0][j]);
  return g.lower * g.lower - r2;
}

// --------------------------------------------------------------------------- //
// Input classes
// --------------------------------------------------------------------------- //

enum Class { INSIDE, FAR, NEAR_ORTHONORMAL, BAD_ATTITUDE, NON_FINITE, BAD_HEIGHT, OVERFLOW, N_CLASSES };
const char* kClassNames[N_CLASSES] = {"inside", "far", "near_orthonormal", "bad_attitude", "non_finite", "bad_height", "overflow"};
// Mixture of the independent ticks (per mille).
const int kClassWeights[N_CLASSES] = {300, 250, 60, 80, 200, 30, 80};

const int kFaultCodes = 9;  // HFA_FAULT_NONE .. HFA_FAULT_ATTITUDE
const char* kFaultNames[kFaultCodes] = {"none",         "time",           "estimate",       "command", "leg_kinematics",
                                        "intermediate", "command_height", "time_decreased", "attitude"};

struct Config {
  double tau_max = NAN, t_max = NAN, T_max = NAN, t_base = NAN;
  Geometry geometry;
  bool have_geometry = false;
  double q_extended = NAN, q_compressed = NAN, q_box_lo = NAN, q_box_hi = NAN;
  double orthonormal_tolerance = 1e-4;
  long count = 1000000;
  uint64_t seed = 1;
  int sequence_length = 16;
  bool propellers = true;
  int max_iter = -1;
  std::string corrupt;
  std::string dump;
  std::string dump_slow;
  double slow_us = 2000.0;
};

struct Vector {
  hfa_inputs_t in;
  Class cls;
};

void plausible(Rng& rng, const Config& c, hfa_inputs_t* in) {
  for (int j = 0; j < 3; ++j) {
    in->p[j] = rng.normal();
    in->v[j] = 1.5 * rng.normal();
    in->omega[j] = 3.0 * rng.normal();
    in->q[j] = rng.range(c.q_box_lo, c.q_box_hi);
    in->qd[j] = 10.0 * rng.normal();
  }
  tilted(rng, 0.6, in->R);
  in->v_xy_des[0] = rng.range(-2.0, 2.0);
  in->v_xy_des[1] = rng.range(-2.0, 2.0);
  in->h_des = rng.chance(0.5) ? 0.0 : rng.range(0.4, 1.0);
}

void far(Rng& rng, hfa_inputs_t* in) {
  for (int j = 0; j < 3; ++j) {
    in->p[j] = rng.log_signed(-3, 6);
    in->v[j] = rng.log_signed(-3, 6);
    in->omega[j] = rng.log_signed(-3, 6);
    in->qd[j] = rng.log_signed(-3, 6);
  }
  const int q_kind = rng.below(3);
  for (int j = 0; j < 3; ++j) {
    in->q[j] = q_kind == 0 ? rng.range(-3.141592653589793, 3.141592653589793)
               : q_kind == 1 ? rng.range(-1e6, 1e6)
                             : rng.log_signed(-3, 6);
  }
  if (rng.chance(0.2)) {
    upside_down(rng, in->R);
  } else {
    any_rotation(rng, in->R);
  }
  in->v_xy_des[0] = rng.log_signed(-3, 6);
  in->v_xy_des[1] = rng.log_signed(-3, 6);
  const int h_kind = rng.below(4);
  in->h_des = h_kind == 0 ? 0.0 : h_kind == 1 ? std::pow(10.0, rng.range(-300, -3)) : std::pow(10.0, rng.range(-3, 6));
}

void bad_attitude(Rng& rng, double* R) {
  double base[9];
  any_rotation(rng, base);
  switch (rng.below(8)) {
    case 0:  // rotation plus a perturbation of 1e-3 .. 1e6
    {
      const double size = std::pow(10.0, rng.range(-3, 6));
      for (int k = 0; k < 9; ++k) R[k] = base[k] + size * rng.normal();
      break;
    }
    case 1:  // scaled rotation, factor 1e-6 .. 0.99 or 1.01 .. 1e6
    {
      const double s = rng.chance(0.5) ? std::pow(10.0, rng.range(-6, std::log10(0.99))) : std::pow(10.0, rng.range(std::log10(1.01), 6));
      for (int k = 0; k < 9; ++k) R[k] = s * base[k];
      break;
    }
    case 2:  // reflection: orthogonal, det -1
      for (int k = 0; k < 9; ++k) R[k] = -base[k];
      break;
    case 3:  // one column negated (reflection)
      for (int k = 0; k < 9; ++k) R[k] = (k % 3 == 1) ? -base[k] : base[k];
      break;
    case 4:  // Gaussian matrix
      for (int k = 0; k < 9; ++k) R[k] = rng.normal();
      break;
    case 5:  // zero matrix
      for (int k = 0; k < 9; ++k) R[k] = 0.0;
      break;
    case 6:  // rank-deficient: two equal columns
      for (int k = 0; k < 9; ++k) R[k] = base[k];
      for (int i = 0; i < 3; ++i) R[3 * i + 2] = R[3 * i];
      break;
    default:  // huge finite entries (R^T R overflows)
      for (int k = 0; k < 9; ++k) R[k] = base[k] * 1e200;
      break;
  }
}

void near_orthonormal(Rng& rng, double* R) {
  any_rotation(rng, R);
  const double size = std::pow(10.0, rng.range(-16, -7));
  for (int k = 0; k < 9; ++k) R[k] += size * rng.normal();
}

// Index of the k-th double of hfa_inputs_t (t, p, v, R, omega, q, qd, v_xy_des, h_des: 28).
double* field(hfa_inputs_t* in, int k) { return reinterpret_cast<double*>(in) + k; }
static_assert(sizeof(hfa_inputs_t) == 28 * sizeof(double), "hfa_inputs_t must be 28 doubles");

void non_finite(Rng& rng, hfa_inputs_t* in) {
  const double values[3] = {NAN, INFINITY, -INFINITY};
  const int n = rng.chance(0.8) ? 1 : 1 + rng.below(5);
  for (int i = 0; i < n; ++i) *field(in, rng.below(28)) = values[rng.below(3)];
}

void overflow(Rng& rng, hfa_inputs_t* in) {
  const int n = 1 + rng.below(4);
  for (int i = 0; i < n; ++i) {
    const int k = 1 + rng.below(26);  // p .. v_xy_des (not t, not h_des)
    if (k >= 7 && k < 16) continue;   // R stays a rotation (bad R is its own class)
    *field(in, k) = rng.log_signed(6, 308.25);
  }
  if (rng.chance(0.2)) in->h_des = std::pow(10.0, rng.range(6, 308.25));
}

Class draw_class(Rng& rng) {
  int r = rng.below(1000);
  for (int c = 0; c < N_CLASSES; ++c) {
    if (r < kClassWeights[c]) return static_cast<Class>(c);
    r -= kClassWeights[c];
  }
  return INSIDE;
}

void draw(Rng& rng, const Config& c, Class cls, hfa_inputs_t* in) {
  const double t = in->t;
  if (cls == FAR || (cls != INSIDE && rng.chance(0.3))) {
    far(rng, in);
  } else {
    plausible(rng, c, in);
  }
  in->t = t;
  switch (cls) {
    case NEAR_ORTHONORMAL: near_orthonormal(rng, in->R); break;
    case BAD_ATTITUDE: bad_attitude(rng, in->R); break;
    case NON_FINITE: non_finite(rng, in); break;
    case BAD_HEIGHT: in->h_des = -std::pow(10.0, rng.range(-300, 6)); break;
    case OVERFLOW: overflow(rng, in); break;
    default: break;
  }
}

// One tick of a hop: hip angles between extended (s = 0) and compressed
// (s = 1), each chain offset a little (a tilted foot); plausible rest.
void hop_tick(Rng& rng, const Config& c, double s, double dsdt, hfa_inputs_t* in, const double* offsets) {
  const double t = in->t;
  plausible(rng, c, in);
  in->t = t;
  for (int j = 0; j < 3; ++j) {
    in->q[j] = c.q_extended + (c.q_compressed - c.q_extended) * s + offsets[j];
    in->qd[j] = (c.q_compressed - c.q_extended) * dsdt + rng.normal();
  }
  in->v[2] = -0.3 * dsdt + 0.2 * rng.normal();
}

// --------------------------------------------------------------------------- //
// Expected fault (the contract's reading of an input)
// --------------------------------------------------------------------------- //

struct Expectation {
  int code;          // expected fault_code
  bool ambiguous;    // either `code` or HFA_FAULT_NONE is correct (assembly within rounding of the boundary)
  bool may_overflow; // HFA_FAULT_INTERMEDIATE is also accepted
};

bool all_finite(const double* x, int n) {
  for (int i = 0; i < n; ++i)
    if (!std::isfinite(x[i])) return false;
  return true;
}

Expectation expect(const Config& c, const hfa_inputs_t& in, Class cls) {
  Expectation e{HFA_FAULT_NONE, false, cls == OVERFLOW};
  if (!std::isfinite(in.t)) return e.code = HFA_FAULT_TIME, e;
  if (!(all_finite(in.p, 3) && all_finite(in.v, 3) && all_finite(in.R, 9) && all_finite(in.omega, 3) &&
        all_finite(in.q, 3) && all_finite(in.qd, 3)))
    return e.code = HFA_FAULT_ESTIMATE, e;
  if (!all_finite(in.v_xy_des, 2)) return e.code = HFA_FAULT_COMMAND, e;
  if (!(in.h_des == 0.0 || (std::isfinite(in.h_des) && in.h_des > 0.0))) return e.code = HFA_FAULT_COMMAND_HEIGHT, e;
  double error, det;
  orthonormality(in.R, &error, &det);
  if (!(error <= c.orthonormal_tolerance && det > 0.0)) {
    e.code = HFA_FAULT_ATTITUDE;
    // Within rounding of the tolerance the runtime's own sum may fall either side.
    e.ambiguous = std::fabs(error - c.orthonormal_tolerance) < 1e-12;
    return e;
  }
  const double margin = assembly_margin(c.geometry, in.q);
  if (!(margin >= -1e-12)) {
    e.code = HFA_FAULT_LEG_KINEMATICS;  // the knees are too far apart for any foot point (or collinear)
    e.ambiguous = std::isnan(margin);
  } else if (margin < 1e-9) {
    e.code = HFA_FAULT_LEG_KINEMATICS;  // on the singular boundary: |J| of any size
    e.ambiguous = true;
  }
  return e;
}

// --------------------------------------------------------------------------- //
// Counters and JSON
// --------------------------------------------------------------------------- //

enum Violation {
  API_ERROR, NON_FINITE_OUTPUT, TAU_OUT, THRUST_OUT, COLLECTIVE_OUT, FAULT_MISSED, FAULT_SPURIOUS, FAULT_CODE_WRONG,
  UNSAFE_FAULT_ACTUATION, PHASE_CHANGED_ON_FAULT, HEAP_ALLOCATIONS, BAD_ENUM, N_VIOLATIONS
};
const char* kViolationNames[N_VIOLATIONS] = {
    "api_error", "non_finite_output", "tau_out_of_bounds", "thrust_out_of_bounds", "collective_out_of_bounds",
    "fault_missed", "fault_spurious", "fault_code_wrong", "unsafe_fault_actuation", "phase_changed_on_fault",
    "heap_allocations", "bad_enum"};

struct ClassStats {
  long vectors = 0, faults = 0, violations = 0, stance = 0;
  int max_qp_iterations = 0;  // stance + propeller ProxSuite iterations of one tick
};

struct Stats {
  long violations[N_VIOLATIONS] = {};
  long violating_ticks = 0;
  ClassStats classes[N_CLASSES];
  long fault_codes[kFaultCodes + 1] = {};  // last: unknown
  long phases[2] = {};
  long touchdowns = 0, liftoffs = 0, ambiguous = 0, resets = 0, steps = 0;
  long stance_qp[5] = {}, propeller_qp[5] = {};
  long fallbacks = 0, polish_failed = 0;
  double max_abs_tau = 0, max_thrust = 0, min_thrust = INFINITY, max_collective = 0;
  std::vector<std::string> examples;
  double max_step_s = 0.0;
  long slowest_tick = -1;
  long slow_ticks = 0;
  int max_stance_iterations = 0, max_propeller_iterations = 0;
  long max_stance_iterations_tick = -1, long_stance_solves = 0;
  int max_stance_iterations_class = 0;
  int slowest_class = 0;
};

const char* kQpNames[5] = {"solved", "failed", "skipped", "not_run", "disabled"};

void json_counts(std::FILE* f, const char* name, const long* counts, const char* const* names, int n, bool comma) {
  std::fprintf(f, "\"%s\": {", name);
  for (int i = 0; i < n; ++i) std::fprintf(f, "%s\"%s\": %ld", i ? ", " : "", names[i], counts[i]);
  std::fprintf(f, "}%s", comma ? ", " : "");
}


int usage(const char* why) {
  std::fprintf(stderr,
               "hfa_fuzz: %s\nusage: hfa_fuzz --tau-max X --t-max X --T-max X --t-base X --geometry RH ZH LU LL A1 A2 A3 "
               "--q-extended Q --q-compressed Q --q-box LO HI [--orthonormal-tolerance X] [--count N] [--seed S] "
               "[--sequence-length L] [--no-propellers] [--max-iter N] [--corrupt nan-output|fault-label] [--dump PATH] "
               "[--slow-us US] [--dump-slow PATH]\n",
               why);
  return 2;
}

bool parse(int argc, char** argv, Config* c, std::string* error) {
  auto number = [&](int& i, double* out) {
    if (i + 1 >= argc) return false;
    char* end = nullptr;
    *out = std::strtod(argv[++i], &end);
    return end != argv[i] && *end == '\0';
  };
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    double x;
    bool ok = true;
    if (!std::strcmp(a, "--tau-max")) ok = number(i, &c->tau_max);
    else if (!std::strcmp(a, "--t-max")) ok = number(i, &c->t_max);
    else if (!std::strcmp(a, "--T-max")) ok = number(i, &c->T_max);
    else if (!std::strcmp(a, "--t-base")) ok = number(i, &c->t_base);
    else if (!std::strcmp(a, "--q-extended")) ok = number(i, &c->q_extended);
    else if (!std::strcmp(a, "--q-compressed")) ok = number(i, &c->q_compressed);
    else if (!std::strcmp(a, "--q-box")) ok = number(i, &c->q_box_lo) && number(i, &c->q_box_hi);
    else if (!std::strcmp(a, "--orthonormal-tolerance")) ok = number(i, &c->orthonormal_tolerance);
    else if (!std::strcmp(a, "--geometry")) {
      Geometry& g = c->geometry;
      ok = number(i, &g.hip_radius) && number(i, &g.hip_height) && number(i, &g.upper) && number(i, &g.lower) &&
           number(i, &g.azimuth[0]) && number(i, &g.azimuth[1]) && number(i, &g.azimuth[2]);
      c->have_geometry = ok;
    } else if (!std::strcmp(a, "--count")) {
      ok = number(i, &x) && x >= 1 && x <= 1e12 && x == std::floor(x);
      c->count = static_cast<long>(x);
    } else if (!std::strcmp(a, "--seed")) {
      ok = i + 1 < argc;
      if (ok) c->seed = std::strtoull(argv[++i], nullptr, 10);
    } else if (!std::strcmp(a, "--sequence-length")) {
      ok = number(i, &x) && x >= 1 && x <= 1e6 && x == std::floor(x);
      c->sequence_length = static_cast<int>(x);
    } else if (!std::strcmp(a, "--max-iter")) {
      ok = number(i, &x) && x >= 1 && x <= 1e9 && x == std::floor(x);
      c->max_iter = static_cast<int>(x);
    } else if (!std::strcmp(a, "--no-propellers")) c->propellers = false;
    else if (!std::strcmp(a, "--corrupt")) {
      ok = i + 1 < argc;
      if (ok) c->corrupt = argv[++i];
      ok = ok && (c->corrupt == "nan-output" || c->corrupt == "fault-label");
    } else if (!std::strcmp(a, "--dump-slow")) {
      ok = i + 1 < argc;
      if (ok) c->dump_slow = argv[++i];
    } else if (!std::strcmp(a, "--slow-us")) {
      ok = number(i, &c->slow_us) && c->slow_us > 0;
    } else if (!std::strcmp(a, "--dump")) {
      ok = i + 1 < argc;
      if (ok) c->dump = argv[++i];
    } else {
      *error = std::string("unknown argument ") + a;
      return false;
    }
    if (!ok) {
      *error = std::string("bad value for ") + a;
      return false;
    }
  }
  const double needed[] = {c->tau_max, c->t_max, c->T_max, c->t_base, c->q_extended, c->q_compressed, c->q_box_lo, c->q_box_hi};
  for (double v : needed) {
    if (!std::isfinite(v)) {
      *error = "missing or non-finite limit / hip angle argument";
      return false;
    }
  }
  if (!c->have_geometry) {
    *error = "missing --geometry";
    return false;
  }
  if (!(c->q_box_lo < c->q_box_hi) || !(c->orthonormal_tolerance > 0)) {
    *error = "--q-box needs LO < HI and --orthonormal-tolerance must be positive";
    return false;
  }
  return true;
}

}  // namespace

int main(int argc, char** argv) {
  Config c;
  std::string error;
  if (!parse(argc, argv, &c, &error)) return usage(error.c_str());

  hfa_options_t options;
  hfa_default_options(&options);
  options.propellers_enabled = c.propellers ? 1 : 0;
  if (c.max_iter > 0) options.max_iter = c.max_iter;
  hfa_workspace_t* ws = nullptr;
  const int init_rc = hfa_init(&ws, &options);
  if (init_rc != HFA_OK) {
    std::fprintf(stderr, "hfa_fuzz: hfa_init failed (%d)\n", init_rc);
    return 1;
  }
  std::FILE* dump = c.dump.empty() ? nullptr : std::fopen(c.dump.c_str(), "wb");
  long dumped = 0;

  Rng rng(c.seed);
  Stats s;
  const double safe_thrust = c.propellers ? c.t_base / 3.0 : 0.0;
  const auto start = std::chrono::steady_clock::now();
  double step_seconds = 0.0;
  hfa_outputs_t out;
  Vector v;
  std::vector<hfa_inputs_t> sequence_inputs;
  sequence_inputs.reserve(static_cast<std::size_t>(c.sequence_length));
  bool slow_dumped = false;
  long k = 0;
  while (k < c.count) {
    // A new sequence: reset from its first input, a fresh clock.
    const bool hop = rng.chance(0.5);
    const int length = static_cast<int>(std::min<long>(c.sequence_length, c.count - k));
    double t = rng.chance(0.5) ? 0.0 : rng.range(0.0, 1e3);
    double offsets[3];
    for (double& o : offsets) o = 0.08 * rng.normal();
    const double cycles = rng.range(0.5, 3.0);
    int known_phase = -1;
    sequence_inputs.clear();  // the phase machine's phase when known (after a normal tick)
    for (int i = 0; i < length; ++i, ++k) {
      v.in.t = t;
      if (hop) {
        // Mostly clean hop ticks, now and then a tick of another class (faults mid-hop).
        const double x = 3.141592653589793 * cycles * (i + 0.5) / length;
        const double sv = std::sin(x) * std::sin(x);
        const double dsdt = 2.0 * std::sin(x) * std::cos(x) * 3.141592653589793 * cycles / (length * 0.002);
        if (rng.chance(0.85)) {
          v.cls = INSIDE;
          hop_tick(rng, c, sv, dsdt, &v.in, offsets);
        } else {
          v.cls = draw_class(rng);
          draw(rng, c, v.cls, &v.in);
        }
      } else {
        v.cls = draw_class(rng);
        draw(rng, c, v.cls, &v.in);
      }
      if (v.cls == NON_FINITE && rng.chance(0.1)) v.in.t = rng.chance(0.5) ? NAN : (rng.chance(0.5) ? INFINITY : -INFINITY);
      if (i == 0) {
        hfa_reset(ws, &v.in);
        ++s.resets;
      }
      Expectation e = expect(c, v.in, v.cls);
      const bool corrupt_tick = (k % 10) == 9;
      if (c.corrupt == "fault-label" && corrupt_tick) e.code = e.code == HFA_FAULT_NONE ? HFA_FAULT_ESTIMATE : HFA_FAULT_NONE, e.ambiguous = false;

      const auto t0 = std::chrono::steady_clock::now();
      const int rc = hfa_step(&v.in, &out, ws);
      const double tick_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      step_seconds += tick_seconds;
      sequence_inputs.push_back(v.in);
      if (1e6 * tick_seconds > c.slow_us) {
        ++s.slow_ticks;
        if (!c.dump_slow.empty() && !slow_dumped) {
          // the sequence from its reset to the slow tick, raw hfa_inputs_t
          std::FILE* g = std::fopen(c.dump_slow.c_str(), "wb");
          if (g != nullptr) {
            std::fwrite(sequence_inputs.data(), sizeof(hfa_inputs_t), sequence_inputs.size(), g);
            std::fclose(g);
          }
          slow_dumped = true;
        }
      }
      if (tick_seconds > s.max_step_s) {
        s.max_step_s = tick_seconds;
        s.slowest_tick = k;
        s.slowest_class = v.cls;
      }
      ++s.steps;
      if (c.corrupt == "nan-output" && corrupt_tick) out.tau_m[0] = NAN;

      long flagged[N_VIOLATIONS] = {};
      if (rc != HFA_OK && rc != HFA_FAULT) flagged[API_ERROR] = 1;
      // every double of the outputs
      const double* doubles = &out.time_in_phase;
      const int n_doubles = static_cast<int>((reinterpret_cast<const char*>(&out + 1) - reinterpret_cast<const char*>(doubles)) / sizeof(double));
      if (!all_finite(out.tau_m, 3) || !all_finite(out.thrusts, 3) || !all_finite(doubles, n_doubles)) flagged[NON_FINITE_OUTPUT] = 1;
      double collective = 0.0;
      for (int j = 0; j < 3; ++j) {
        if (!(std::fabs(out.tau_m[j]) <= c.tau_max)) flagged[TAU_OUT] = 1;
        if (!(out.thrusts[j] >= 0.0 && out.thrusts[j] <= c.t_max)) flagged[THRUST_OUT] = 1;
        collective += out.thrusts[j];
        if (std::fabs(out.tau_m[j]) > s.max_abs_tau) s.max_abs_tau = std::fabs(out.tau_m[j]);
        if (out.thrusts[j] > s.max_thrust) s.max_thrust = out.thrusts[j];
        if (out.thrusts[j] < s.min_thrust) s.min_thrust = out.thrusts[j];
      }
      if (!(collective <= c.T_max)) flagged[COLLECTIVE_OUT] = 1;
      if (collective > s.max_collective) s.max_collective = collective;

      const bool faulted = rc == HFA_FAULT;
      if (faulted != (out.fault == 1) || (faulted != (out.fault_code != HFA_FAULT_NONE))) flagged[FAULT_CODE_WRONG] = 1;
      const bool overflow_fault = e.may_overflow && out.fault_code == HFA_FAULT_INTERMEDIATE;
      if (overflow_fault) {
        // accepted: a finite input whose intermediates overflowed
      } else if (e.code == HFA_FAULT_NONE) {
        if (faulted) flagged[FAULT_SPURIOUS] = 1;
      } else if (!faulted) {
        if (!e.ambiguous) flagged[FAULT_MISSED] = 1;
      } else if (out.fault_code != e.code) {
        flagged[FAULT_CODE_WRONG] = 1;
      }
      if (e.ambiguous) ++s.ambiguous;
      if (faulted) {
        for (int j = 0; j < 3; ++j)
          if (out.tau_m[j] != 0.0 || out.thrusts[j] != safe_thrust) flagged[UNSAFE_FAULT_ACTUATION] = 1;
        // Input faults (everything before the phase machine) leave it untouched.
        if (out.fault_code != HFA_FAULT_INTERMEDIATE && known_phase >= 0 && out.phase != known_phase) flagged[PHASE_CHANGED_ON_FAULT] = 1;
      }
      if (out.heap_allocations != 0) flagged[HEAP_ALLOCATIONS] = 1;
      const int enums[] = {out.phase, out.touchdown, out.liftoff, out.torque_bound_active, out.friction_bound_active,
                           out.thrust_bound_active, out.moment_saturated, out.f_cz_scaled, out.fault, out.fallback,
                           out.polish_failed};
      for (int x : enums)
        if (x != 0 && x != 1) flagged[BAD_ENUM] = 1;
      if (out.stance_qp_status < 0 || out.stance_qp_status > 4 || out.propeller_qp_status < 0 || out.propeller_qp_status > 4 ||
          out.fault_code < 0 || out.fault_code >= kFaultCodes)
        flagged[BAD_ENUM] = 1;

      // statistics
      ClassStats& cs = s.classes[v.cls];
      ++cs.vectors;
      cs.faults += faulted;
      if (out.stance_qp_iterations + out.propeller_qp_iterations > cs.max_qp_iterations)
        cs.max_qp_iterations = out.stance_qp_iterations + out.propeller_qp_iterations;
      if (!faulted || out.fault_code == HFA_FAULT_INTERMEDIATE) known_phase = out.phase;
      if (!faulted) {
        if (out.phase == 0 || out.phase == 1) ++s.phases[out.phase];
        cs.stance += out.phase == 1;
        s.touchdowns += out.touchdown == 1;
        s.liftoffs += out.liftoff == 1;
        s.fallbacks += out.fallback == 1;
        s.polish_failed += out.polish_failed == 1;
      }
      if (out.stance_qp_iterations > s.max_stance_iterations) {
        s.max_stance_iterations = out.stance_qp_iterations;
        s.max_stance_iterations_tick = k;
        s.max_stance_iterations_class = v.cls;
      }
      if (out.stance_qp_iterations > 100) ++s.long_stance_solves;
      if (out.propeller_qp_iterations > s.max_propeller_iterations) s.max_propeller_iterations = out.propeller_qp_iterations;
      if (out.stance_qp_status >= 0 && out.stance_qp_status < 5) ++s.stance_qp[out.stance_qp_status];
      if (out.propeller_qp_status >= 0 && out.propeller_qp_status < 5) ++s.propeller_qp[out.propeller_qp_status];
      ++s.fault_codes[(out.fault_code >= 0 && out.fault_code < kFaultCodes) ? out.fault_code : kFaultCodes];
      bool any = false;
      for (int j = 0; j < N_VIOLATIONS; ++j) {
        s.violations[j] += flagged[j];
        if (flagged[j] && s.examples.size() < 20) {
          char line[256];
          std::snprintf(line, sizeof line, "tick %ld (%s, sequence tick %d): %s, rc %d, fault_code %d, expected %d%s", k,
                        kClassNames[v.cls], i, kViolationNames[j], rc, out.fault_code, e.code, e.ambiguous ? " (ambiguous)" : "");
          s.examples.push_back(line);
        }
        any = any || flagged[j];
      }
      if (any) {
        ++s.violating_ticks;
        ++cs.violations;
        if (dump != nullptr && dumped < 100 && std::fwrite(&v.in, sizeof v.in, 1, dump) == 1) ++dumped;
      }
      // the clock: non-decreasing, 0 .. 10 ms per tick (usually the 2 ms tick)
      t += rng.chance(0.8) ? 0.002 : (rng.chance(0.3) ? 0.0 : rng.range(0.0, 0.01));
    }
  }
  const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  hfa_memory_stats_t memory;
  hfa_memory_stats(ws, &memory);
  hfa_free(ws);
  if (dump != nullptr) std::fclose(dump);

  long total = 0;
  for (long x : s.violations) total += x;
  std::FILE* f = stdout;
  std::fprintf(f, "{\"harness\": \"hfa_fuzz\", \"fingerprint\": \"%s\", \"solver\": \"%s\", \"seed\": %" PRIu64 ", \"vectors\": %ld, ",
               hfa_fingerprint(), hfa_solver(), c.seed, c.count);
  std::fprintf(f, "\"sequence_length\": %d, \"resets\": %ld, \"steps\": %ld, \"propellers_enabled\": %s, ", c.sequence_length,
               s.resets, s.steps, c.propellers ? "true" : "false");
  std::fprintf(f, "\"limits\": {\"tau_max\": %.17g, \"t_max\": %.17g, \"T_max\": %.17g, \"t_base\": %.17g}, ", c.tau_max, c.t_max,
               c.T_max, c.t_base);
  std::fprintf(f, "\"orthonormal_tolerance\": %.17g, \"corrupt\": \"%s\", ", c.orthonormal_tolerance, c.corrupt.c_str());
  json_counts(f, "violations", s.violations, kViolationNames, N_VIOLATIONS, true);
  std::fprintf(f, "\"total_violations\": %ld, \"violating_ticks\": %ld, ", total, s.violating_ticks);
  std::fprintf(f, "\"classes\": {");
  for (int i = 0; i < N_CLASSES; ++i) {
    const ClassStats& cs = s.classes[i];
    std::fprintf(f, "%s\"%s\": {\"vectors\": %ld, \"faults\": %ld, \"stance\": %ld, \"violations\": %ld, \"max_qp_iterations\": %d}",
                 i ? ", " : "", kClassNames[i], cs.vectors, cs.faults, cs.stance, cs.violations, cs.max_qp_iterations);
  }
  std::fprintf(f, "}, ");
  long codes[kFaultCodes + 1];
  const char* code_names[kFaultCodes + 1];
  for (int i = 0; i <= kFaultCodes; ++i) codes[i] = s.fault_codes[i], code_names[i] = i < kFaultCodes ? kFaultNames[i] : "unknown";
  json_counts(f, "fault_codes", codes, code_names, kFaultCodes + 1, true);
  const char* phase_names[2] = {"flight", "stance"};
  json_counts(f, "phases", s.phases, phase_names, 2, true);
  std::fprintf(f, "\"touchdowns\": %ld, \"liftoffs\": %ld, \"fallbacks\": %ld, \"polish_failed\": %ld, \"ambiguous\": %ld, ",
               s.touchdowns, s.liftoffs, s.fallbacks, s.polish_failed, s.ambiguous);
  json_counts(f, "stance_qp", s.stance_qp, kQpNames, 5, true);
  json_counts(f, "propeller_qp", s.propeller_qp, kQpNames, 5, true);
  std::fprintf(f, "\"max_abs_tau\": %.17g, \"max_thrust\": %.17g, \"min_thrust\": %.17g, \"max_collective\": %.17g, ",
               s.max_abs_tau, s.max_thrust, s.min_thrust, s.max_collective);
  std::fprintf(f, "\"max_stance_qp_iterations\": %d, \"max_stance_qp_iterations_tick\": %ld, \"max_stance_qp_iterations_class\": \"%s\", "
               "\"stance_solves_over_100_iterations\": %ld, \"max_propeller_qp_iterations\": %d, ", s.max_stance_iterations,
               s.max_stance_iterations_tick, kClassNames[s.max_stance_iterations_class], s.long_stance_solves, s.max_propeller_iterations);
  std::fprintf(f, "\"arena_high_water_bytes\": %lld, \"heap_fallbacks\": %lld, ", memory.arena_high_water_bytes, memory.heap_fallbacks);
  std::fprintf(f, "\"elapsed_s\": %.6f, \"step_us_mean\": %.4f, \"step_us_max\": %.3f, \"slowest_tick\": %ld, \"slowest_class\": \"%s\", \"slow_us\": %.17g, \"slow_ticks\": %ld, \"examples\": [",
               elapsed, 1e6 * step_seconds / static_cast<double>(s.steps), 1e6 * s.max_step_s, s.slowest_tick, kClassNames[s.slowest_class],
               c.slow_us, s.slow_ticks);
  for (std::size_t i = 0; i < s.examples.size(); ++i) std::fprintf(f, "%s\"%s\"", i ? ", " : "", s.examples[i].c_str());
  std::fprintf(f, "]}\n");
  return 0;
}
