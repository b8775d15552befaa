// hfa_runtime.cpp -- the onboard HFA step: glue around the generated CasADi
// Functions, the phase machine state and the two allocation QPs.
//
// This file mirrors hopopt/hfa/controller.py (HFAController.step/_fault/reset),
// hopopt/hfa/fsm.py (PhaseMachine.update) and hopopt/hfa/allocation.py
// (StanceAllocator/PropellerAllocator.solve_unchecked) line by line: every
// number comes from a generated Function, every branch reads the same flag
// with the same `>= 0.5` test, and the QPs see the same data. The API is
// documented in hfa_runtime.hpp.
//
// The QPs (a compile-time choice, HFA_SOLVER_PROXSUITE):
//   default ("exact"): the stance QP on the friction disk by hfa_disk_qp.hpp,
//     the propeller QP by hfa_small_qp.hpp -- exact active-set enumerations
//     with a fixed worst-case work bound, warm-started from the previous
//     tick's active set; no ProxSuite, no solver temporaries;
//   HFA_SOLVER_PROXSUITE=1 ("proxsuite"): Python's own sequence
//     (hfa_proxsuite_qp.hpp): ProxSuite dense QPs with the Python settings,
//     call sequence and warm starts, the solution polish, and for the stance
//     QP the same disk finish (hfa_disk_qp.hpp) with the polished active set
//     as its first candidate.
//
// No heap allocation after hfa_init: all buffers below are fixed-size members
// of the workspace (sizes from hfa_config.h, checked against the generated
// sparsity patterns at init), the CasADi work arrays are allocated once from
// the *_work sizes; in the proxsuite build the QP data reach ProxSuite as
// Eigen::Ref views of preallocated row-major matrices, and the small Eigen
// temporaries ProxSuite's own solver code makes are served by the
// workspace's preallocated arena (hfa_arena.h).

#include "hfa_runtime.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <new>

#include "hfa_arena.h"
#include "hfa_config.h"
#include "hfa_disk_qp.hpp"
#include "hfa_generated.h"
#include "hfa_small_qp.hpp"

#if defined(HFA_SOLVER_PROXSUITE) && HFA_SOLVER_PROXSUITE
#include "hfa_proxsuite_qp.hpp"
#define HFA_SOLVER_NAME "proxsuite"
#else
#define HFA_SOLVER_PROXSUITE 0
#define HFA_SOLVER_NAME "exact"
#endif

#define HFA_API extern "C" __attribute__((visibility("default")))

namespace {

using Clock = std::chrono::steady_clock;

typedef int (*GeneratedFunction)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*GeneratedWork)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
typedef const casadi_int* (*GeneratedSparsity)(casadi_int);

constexpr int kStanceN = 2;
constexpr int kStanceNIn = HFA_STANCE_N_IN;
constexpr int kPropN = 3;
constexpr int kPropNIn = 4;

double elapsed_us(Clock::time_point start) {
  return std::chrono::duration<double, std::micro>(Clock::now() - start).count();
}

bool all_finite(const double* x, int n) {
  for (int i = 0; i < n; ++i) {
    if (!std::isfinite(x[i])) return false;
  }
  return true;
}

void copy3(double* dst, const double* src) {
  dst[0] = src[0];
  dst[1] = src[1];
  dst[2] = src[2];
}

void zero3(double* dst) { dst[0] = dst[1] = dst[2] = 0.0; }

// ---------------------------------------------------------------------------
// The two allocation QPs (StanceAllocator / PropellerAllocator's solve step)
// ---------------------------------------------------------------------------

constexpr int kStanceSides = kStanceNIn - 3;  // polygon rows before the 3 torque rows
static_assert(kStanceSides >= 3, "HFA_STANCE_N_IN: polygon sides + 3 torque rows");

// Outcome of one QP solve: the status for the diagnostics and the point.
struct QPOutcome {
  bool ok = false;             // a point in x (else the caller's fallback)
  int iterations = 0;          // ProxSuite iterations (proxsuite) / KKT candidates (exact)
  bool polish_failed = false;  // proxsuite build: solved, but the polish was rejected
};

// StanceAllocator: the exact disk optimum of eq:stance_force_qp in y = f_xy / f_cz. Data column-major
// (hfa_stance_qp_data): H (2 x 2), g, C (kStanceNIn x 2; the torque rows after the polygon), l, u.
struct StanceSolver {
  double mu;
#if HFA_SOLVER_PROXSUITE
  hfa_proxsuite::DenseQP qp;
  explicit StanceSolver(const hfa_options_t& o) : mu(HFA_MU), qp(kStanceN, kStanceNIn, o.eps_abs, o.max_iter) {}
  void reset() { qp.reset(); }
#else
  hfa_disk::ActiveSet warm;  // the previous tick's active set: tried first
  bool has_warm = false;
  explicit StanceSolver(const hfa_options_t&) : mu(HFA_MU) {}
  void reset() { has_warm = false; }
#endif

  QPOutcome solve(const double* H, const double* g, const double* C, const double* l, const double* u, double* y) {
    QPOutcome outcome;
    hfa_disk::Result disk;
#if HFA_SOLVER_PROXSUITE
    // ProxSuite on the circumscribed polygon, its polish; then the disk finish (_hint of allocation.py).
    qp.load(H, g, C, l, u);
    double x[kStanceN];
    const bool solved = qp.solve(x, &outcome.iterations);
    outcome.polish_failed = qp.polish_failed;
    if (qp.non_finite) return outcome;
    hfa_disk::ActiveSet hint;
    const bool use_hint = solved && qp.has_active && hfa_disk::hint_from_polygon(qp.active, kStanceSides, &hint);
    hfa_disk::solve_disk_qp(H, g, C + kStanceSides, kStanceNIn, l + kStanceSides, u + kStanceSides, 3, mu,
                            use_hint ? &hint : nullptr, &disk);
#else
    if (!(all_finite(H, kStanceN * kStanceN) && all_finite(g, kStanceN) && all_finite(C, kStanceNIn * kStanceN) &&
          all_finite(l, kStanceNIn) && all_finite(u, kStanceNIn))) {
      has_warm = false;  // NON_FINITE_DATA, as in Python
      return outcome;
    }
    hfa_disk::solve_disk_qp(H, g, C + kStanceSides, kStanceNIn, l + kStanceSides, u + kStanceSides, 3, mu,
                            has_warm ? &warm : nullptr, &disk);
    outcome.iterations = disk.candidates;
    has_warm = disk.status == hfa_disk::kDiskSolved;
    if (has_warm) warm = disk.active;
#endif
    if (disk.status != hfa_disk::kDiskSolved) return outcome;
    y[0] = disk.y[0];
    y[1] = disk.y[1];
    outcome.ok = true;
    return outcome;
  }
};

// PropellerAllocator: eq:prop_residual_lsq in dt (N). Data column-major (hfa_propeller_qp_data): H (3 x 3), g,
// C (4 x 3), l, u.
struct PropellerSolver {
#if HFA_SOLVER_PROXSUITE
  hfa_proxsuite::DenseQP qp;
  explicit PropellerSolver(const hfa_options_t& o) : qp(kPropN, kPropNIn, o.eps_abs, o.max_iter) {}
  void reset() { qp.reset(); }
#else
  hfa_small::ActiveSet warm;  // the previous tick's working set: tried first
  bool has_warm = false;
  explicit PropellerSolver(const hfa_options_t&) {}
  void reset() { has_warm = false; }
#endif

  QPOutcome solve(const double* H, const double* g, const double* C, const double* l, const double* u, double* x) {
    QPOutcome outcome;
#if HFA_SOLVER_PROXSUITE
    qp.load(H, g, C, l, u);
    outcome.ok = qp.solve(x, &outcome.iterations);
    outcome.polish_failed = qp.polish_failed;
#else
    if (!(all_finite(H, kPropN * kPropN) && all_finite(g, kPropN) && all_finite(C, kPropNIn * kPropN) &&
          all_finite(l, kPropNIn) && all_finite(u, kPropNIn))) {
      has_warm = false;
      return outcome;
    }
    hfa_small::Result result;
    hfa_small::solve_small_qp(kPropN, kPropNIn, H, g, C, l, u, has_warm ? &warm : nullptr, &result);
    outcome.iterations = result.candidates;
    has_warm = result.status == hfa_small::kSmallSolved;
    if (!has_warm) return outcome;
    warm = result.active;
    for (int i = 0; i < kPropN; ++i) x[i] = result.x[i];
    outcome.ok = true;
#endif
    return outcome;
  }
};

struct Generated {
  const char* name;
  GeneratedFunction f;
  GeneratedWork work;
};

const Generated kFunctions[] = {
    {"hfa_phase_transition", hfa_phase_transition, hfa_phase_transition_work},
    {"hfa_leg_state", hfa_leg_state, hfa_leg_state_work},
    {"hfa_vertical_force", hfa_vertical_force, hfa_vertical_force_work},
    {"hfa_attitude_moment", hfa_attitude_moment, hfa_attitude_moment_work},
    {"hfa_foot_target", hfa_foot_target, hfa_foot_target_work},
    {"hfa_flight_joint_pd", hfa_flight_joint_pd, hfa_flight_joint_pd_work},
    {"hfa_flight_residual", hfa_flight_residual, hfa_flight_residual_work},
    {"hfa_stance_qp_data", hfa_stance_qp_data, hfa_stance_qp_data_work},
    {"hfa_stance_force_output", hfa_stance_force_output, hfa_stance_force_output_work},
    {"hfa_propeller_qp_data", hfa_propeller_qp_data, hfa_propeller_qp_data_work},
    {"hfa_propeller_output", hfa_propeller_output, hfa_propeller_output_work},
};

// Dense (rows x cols) pattern check of a generated output: the runtime's
// fixed buffer sizes must be the generated code's.
bool dense_shape(const casadi_int* sp, casadi_int rows, casadi_int cols) {
  if (sp == nullptr || sp[0] != rows || sp[1] != cols) return false;
  // CasADi's compressed column storage: colind[cols] == nnz; dense iff nnz == rows*cols.
  if (sp[2] == 1) return true;  // compact dense flag
  return sp[2 + cols] == rows * cols;
}

}  // namespace

struct hfa_workspace {
  hfa_options_t options;
  double safe_thrusts[3];

  // phase machine (hopopt.hfa.fsm.PhaseMachine)
  int phase = HFA_PHASE_FLIGHT;
  bool has_t_entered = false;
  double t_entered = 0.0;
  bool has_t_last = false;
  double t_last = 0.0;
  bool needs_reset = true;
  double p_foot_des[3];
  double q_des[3];

  // CasADi work arrays (sized from the generated *_work functions)
  const casadi_real** arg = nullptr;
  casadi_real** res = nullptr;
  casadi_int* iw = nullptr;
  casadi_real* w = nullptr;

  // Function buffers (column-major where matrices)
  double R_cm[9];
  double p_foot[3], J[9], leg_length, r_c[3], p_z;
  double phase_next, touchdown, liftoff;
  double tau_b_des[3], tau_des[3], e_R[3], R_des[9], saturated;
  double f_cz_des, f_cz_des_expanded, E_sys, E_des;
  double sH[kStanceN * kStanceN], sg[kStanceN], sC[kStanceNIn * kStanceN], sl[kStanceNIn], su[kStanceNIn];
  double f_cz_cmd, f_cz_max, f_cz_scaled, solve_needed;
  double y[kStanceN];
  double f_c[3], tau_m[3], tau_leg_alloc[3], tau_res[3], stance_alpha, friction_active, torque_active;
  double r_td_xy[2], r_td_xy_clipped[2], p_foot_des_paper[3], foot_p_des[3], shrink, foot_q_des[3], reach_margin;
  double pH[kPropN * kPropN], pg[kPropN], pC[kPropNIn * kPropN], pl[kPropNIn], pu[kPropNIn];
  double delta_t[kPropN];
  double thrusts[3], delta_t_cmd[3], tau_rotor[3], prop_alpha, thrust_active;
  double zeros[3] = {0.0, 0.0, 0.0};

  StanceSolver stance;
  PropellerSolver propeller;
  hfa_arena_t arena = {nullptr, 0, 0, static_cast<size_t>(-1), 0, 0};

  explicit hfa_workspace(const hfa_options_t& o)
      : options(o),
        stance(o),
        propeller(o) {
    const double base = o.propellers_enabled ? HFA_T_BASE_PER_ROTOR : 0.0;
    safe_thrusts[0] = safe_thrusts[1] = safe_thrusts[2] = base;
    set_nominal_targets();
  }

  ~hfa_workspace() {
    hfa_arena_destroy(&arena);
    delete[] arg;
    delete[] res;
    delete[] iw;
    delete[] w;
  }

  void set_nominal_targets() {
    const double p_nominal[3] = HFA_P_FOOT_NOMINAL;
    const double q_nominal[3] = HFA_Q_NOMINAL;
    copy3(p_foot_des, p_nominal);
    copy3(q_des, q_nominal);
  }

  // Evaluate generated Function `f` on pointer lists (no allocation:
  // initializer lists live on the stack).
  void call(GeneratedFunction f, std::initializer_list<const double*> in, std::initializer_list<double*> out) {
    int i = 0;
    for (const double* p : in) arg[i++] = p;
    i = 0;
    for (double* p : out) res[i++] = p;
    // SX Functions have no run-time failure mode (a NaN propagates), as in Python.
    f(arg, res, iw, w, 0);
  }

  void load_R(const double* R_row_major) {
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) R_cm[i + 3 * j] = R_row_major[3 * i + j];
  }

  void leg_state(const double* q) { call(hfa_leg_state, {q, R_cm}, {p_foot, J, &leg_length, r_c, &p_z}); }
};

namespace {

// The workspace's arena is the calling thread's allocator for the scope.
struct ArenaScope {
  hfa_arena_t* previous;
  explicit ArenaScope(hfa_arena_t* arena) : previous(hfa_arena_activate(arena)) {}
  ~ArenaScope() { hfa_arena_activate(previous); }
  ArenaScope(const ArenaScope&) = delete;
  ArenaScope& operator=(const ArenaScope&) = delete;
};

// HFAController's ORTHONORMAL_TOLERANCE and JACOBIAN_LIMIT (hopopt/hfa/controller.py, "Fault path").
constexpr double kOrthonormalTolerance = 1e-4;
constexpr double kJacobianLimit = 1e6;  // m/rad

// _is_rotation: every |(R^T R - I)_ij| (i <= j) within the tolerance and
// det R > 0, in the Python code's operation order (the same decision); NaN
// and overflow fail. R row-major.
bool is_rotation(const double* r) {
  for (int i = 0; i < 3; ++i) {
    for (int j = i; j < 3; ++j) {
      const double g = r[i] * r[j] + r[3 + i] * r[3 + j] + r[6 + i] * r[6 + j] - (i == j ? 1.0 : 0.0);
      if (!(std::fabs(g) <= kOrthonormalTolerance)) return false;
    }
  }
  const double det = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6]) + r[2] * (r[3] * r[7] - r[4] * r[6]);
  return det > 0.0;
}

// Every |x_i| <= limit (false for NaN and inf).
bool all_bounded(const double* x, int n, double limit) {
  for (int i = 0; i < n; ++i) {
    if (!(std::fabs(x[i]) <= limit)) return false;
  }
  return true;
}

bool estimate_is_finite(const hfa_inputs_t* in) {
  return all_finite(in->p, 3) && all_finite(in->v, 3) && all_finite(in->R, 9) && all_finite(in->omega, 3) &&
         all_finite(in->q, 3) && all_finite(in->qd, 3);
}

void reset_workspace(hfa_workspace* ws, const hfa_inputs_t* in) {
  // HFAController.reset: phase from the leg length (stance when already
  // compressed past the touchdown threshold), flight without a finite one.
  int phase = HFA_PHASE_FLIGHT;
  if (in != nullptr && estimate_is_finite(in)) {
    ws->load_R(in->R);
    ws->leg_state(in->q);
    if (std::isfinite(ws->leg_length)) {
      // PhaseMachine.initial_phase_for(l) is `l <= l0 - delta_td`, exactly the
      // flight -> stance test of hfa_phase_transition.
      double previous = HFA_PHASE_FLIGHT;
      ws->call(hfa_phase_transition, {&previous, &ws->leg_length}, {&ws->phase_next, &ws->touchdown, &ws->liftoff});
      phase = ws->phase_next >= 0.5 ? HFA_PHASE_STANCE : HFA_PHASE_FLIGHT;
    }
  }
  ws->phase = phase;
  ws->has_t_entered = false;
  ws->has_t_last = false;
  ws->stance.reset();
  ws->propeller.reset();
  ws->set_nominal_targets();
  ws->needs_reset = false;
}

// HFAController._fault: zero hip torques, baseline thrust (zero when disabled).
int fault(hfa_workspace* ws, hfa_outputs_t* out, double t, int code, Clock::time_point start, int rc) {
  if (out == nullptr) return rc;
  zero3(out->tau_m);
  copy3(out->thrusts, ws->safe_thrusts);
  out->phase = ws->phase;
  double time_in_phase = 0.0;
  if (std::isfinite(t) && ws->has_t_entered) time_in_phase = std::max(0.0, t - ws->t_entered);
  out->time_in_phase = time_in_phase;
  out->touchdown = 0;
  out->liftoff = 0;
  out->leg_length = 0.0;
  out->p_z = 0.0;
  out->E_sys = 0.0;
  out->f_cz_des = 0.0;
  out->f_cz_cmd = 0.0;
  zero3(out->f_c_cmd);
  zero3(out->tau_des);
  zero3(out->tau_b_des);
  zero3(out->e_R);
  zero3(out->tau_leg_alloc);
  zero3(out->tau_res);
  zero3(out->tau_rotor);
  zero3(out->p_foot);
  copy3(out->p_foot_des, ws->p_foot_des);
  copy3(out->q_des, ws->q_des);
  out->foot_target_shrink = 1.0;
  out->stance_qp_status = HFA_QP_NOT_RUN;
  out->stance_qp_iterations = 0;
  out->propeller_qp_status = ws->options.propellers_enabled ? HFA_QP_NOT_RUN : HFA_QP_DISABLED;
  out->propeller_qp_iterations = 0;
  out->torque_bound_active = 0;
  out->friction_bound_active = 0;
  out->thrust_bound_active = 0;
  out->moment_saturated = 0;
  out->f_cz_scaled = 0;
  out->fault = 1;
  out->fault_code = code;
  out->fallback = 0;
  out->heap_allocations = 0;
  out->polish_failed = 0;
  out->solve_time_us = 0.0;
  out->stance_qp_time_us = 0.0;
  out->propeller_qp_time_us = 0.0;
  out->step_time_us = elapsed_us(start);
  return rc;
}

int step(const hfa_inputs_t* in, hfa_outputs_t* out, hfa_workspace* ws) {
  const Clock::time_point start = Clock::now();
  const double t = in->t;
  if (!std::isfinite(t)) return fault(ws, out, t, HFA_FAULT_TIME, start, HFA_FAULT);
  if (!estimate_is_finite(in)) return fault(ws, out, t, HFA_FAULT_ESTIMATE, start, HFA_FAULT);
  if (!all_finite(in->v_xy_des, 2)) return fault(ws, out, t, HFA_FAULT_COMMAND, start, HFA_FAULT);
  // h_des: 0 is the Python Command(h_des=None); a negative or non-finite
  // height is what Command rejects with ValueError, here a fault.
  if (!(in->h_des == 0.0 || (std::isfinite(in->h_des) && in->h_des > 0.0)))
    return fault(ws, out, t, HFA_FAULT_COMMAND_HEIGHT, start, HFA_FAULT);
  if (!is_rotation(in->R)) return fault(ws, out, t, HFA_FAULT_ATTITUDE, start, HFA_FAULT);
  if (ws->needs_reset) reset_workspace(ws, in);

  // 1. kinematic feedback
  ws->load_R(in->R);
  ws->leg_state(in->q);
  // Undefined or singular: encoder angles that do not assemble the leg give |J| >= 1e14 m/rad.
  if (!(std::isfinite(ws->leg_length) && all_bounded(ws->J, 9, kJacobianLimit)))
    return fault(ws, out, t, HFA_FAULT_LEG_KINEMATICS, start, HFA_FAULT);

  // 2. phase machine (PhaseMachine.update)
  if (ws->has_t_last && t < ws->t_last) return fault(ws, out, t, HFA_FAULT_TIME_DECREASED, start, HFA_ERROR_TIME_DECREASED);
  const double previous_phase = static_cast<double>(ws->phase);
  ws->call(hfa_phase_transition, {&previous_phase, &ws->leg_length}, {&ws->phase_next, &ws->touchdown, &ws->liftoff});
  const int new_phase = ws->phase_next >= 0.5 ? HFA_PHASE_STANCE : HFA_PHASE_FLIGHT;
  if (!ws->has_t_entered || new_phase != ws->phase) {
    ws->t_entered = t;
    ws->has_t_entered = true;
  }
  ws->phase = new_phase;
  ws->t_last = t;
  ws->has_t_last = true;
  const double time_in_phase = t - ws->t_entered;
  const bool stance = new_phase == HFA_PHASE_STANCE;

  // 3. attitude moment
  const double phase_value = static_cast<double>(new_phase);
  ws->call(hfa_attitude_moment, {ws->R_cm, in->omega, ws->options.roll_pitch_des, &phase_value},
           {ws->tau_b_des, ws->tau_des, ws->e_R, ws->R_des, &ws->saturated});

  int stance_status = HFA_QP_NOT_RUN, stance_iterations = 0;
  double stance_time_us = 0.0, propeller_time_us = 0.0;
  bool polish_failed = false;
  bool fallback = false, f_cz_scaled = false, torque_active = false, friction_active = false;
  double p_z = 0.0, E_sys = 0.0, f_cz_des = 0.0, f_cz_cmd = 0.0, shrink = 1.0;
  const double* tau_m;
  const double* f_c;
  const double* tau_leg_alloc;
  const double* tau_res;
  const double* p_foot_des = ws->p_foot_des;  // held in stance; the new target in flight
  const double* q_des = ws->q_des;

  if (stance) {
    // 4a. vertical push, leg-first force QP, hip torques, residual
    const double h_des = in->h_des == 0.0 ? HFA_H_DES_DEFAULT : in->h_des;
    p_z = ws->p_z;
    ws->call(hfa_vertical_force, {&ws->p_z, &in->v[2], &h_des},
             {&ws->f_cz_des, &ws->f_cz_des_expanded, &ws->E_sys, &ws->E_des});
    f_cz_des = ws->f_cz_des;
    E_sys = ws->E_sys;
    ws->call(hfa_stance_qp_data, {&ws->f_cz_des, ws->tau_des, ws->r_c, ws->R_cm, ws->J},
             {ws->sH, ws->sg, ws->sC, ws->sl, ws->su, &ws->f_cz_cmd, &ws->f_cz_max, &ws->f_cz_scaled, &ws->solve_needed});
    ws->y[0] = ws->y[1] = 0.0;
    stance_status = HFA_QP_SKIPPED;
    if (ws->solve_needed >= 0.5) {
      const Clock::time_point qp_start = Clock::now();
      double x[kStanceN];
      const QPOutcome outcome = ws->stance.solve(ws->sH, ws->sg, ws->sC, ws->sl, ws->su, x);
      stance_time_us = elapsed_us(qp_start);
      stance_iterations = outcome.iterations;
      polish_failed = outcome.polish_failed;
      if (outcome.ok) {
        stance_status = HFA_QP_SOLVED;
        ws->y[0] = x[0];
        ws->y[1] = x[1];
      } else {
        stance_status = HFA_QP_FAILED;
        fallback = true;
      }
    }
    ws->call(hfa_stance_force_output, {ws->y, &ws->f_cz_cmd, ws->tau_des, ws->r_c, ws->R_cm, ws->J},
             {ws->f_c, ws->tau_m, ws->tau_leg_alloc, ws->tau_res, &ws->stance_alpha, &ws->friction_active,
              &ws->torque_active});
    f_cz_cmd = ws->f_cz_cmd;
    f_cz_scaled = ws->f_cz_scaled >= 0.5;
    torque_active = ws->torque_active >= 0.5;
    friction_active = ws->friction_active >= 0.5;
    tau_m = ws->tau_m;
    f_c = ws->f_c;
    tau_leg_alloc = ws->tau_leg_alloc;
    tau_res = ws->tau_res;
  } else {
    // 4b. flight: Raibert target -> IK -> joint PD; rotors take tau_des and the swing reaction
    ws->call(hfa_foot_target, {&in->v[0], in->v_xy_des, ws->R_cm},
             {ws->r_td_xy, ws->r_td_xy_clipped, ws->p_foot_des_paper, ws->foot_p_des, &ws->shrink, ws->foot_q_des,
              &ws->reach_margin});
    // held from here on once this tick passes the guard below
    p_foot_des = ws->foot_p_des;
    q_des = ws->foot_q_des;
    shrink = ws->shrink;
    ws->call(hfa_flight_joint_pd, {q_des, in->q, in->qd}, {ws->tau_m});
    const double largest = std::max(std::fabs(ws->tau_m[0]), std::max(std::fabs(ws->tau_m[1]), std::fabs(ws->tau_m[2])));
    torque_active = largest >= HFA_TAU_MAX;
    tau_m = ws->tau_m;
    f_c = ws->zeros;
    tau_leg_alloc = ws->zeros;
    // tau_des plus the moment that cancels the hip torques' reaction on the trunk.
    ws->call(hfa_flight_residual, {ws->tau_des, ws->tau_m, ws->R_cm}, {ws->tau_res});
    tau_res = ws->tau_res;
  }

  // 5. propeller residual QP
  int propeller_status = HFA_QP_DISABLED, propeller_iterations = 0;
  bool thrust_active = false;
  const double* thrusts = ws->zeros;
  const double* tau_rotor = ws->zeros;
  if (ws->options.propellers_enabled) {
    ws->call(hfa_propeller_qp_data, {tau_res, ws->R_cm}, {ws->pH, ws->pg, ws->pC, ws->pl, ws->pu});
    const Clock::time_point qp_start = Clock::now();
    double x[kPropN];
    const QPOutcome outcome = ws->propeller.solve(ws->pH, ws->pg, ws->pC, ws->pl, ws->pu, x);
    propeller_time_us = elapsed_us(qp_start);
    propeller_iterations = outcome.iterations;
    if (outcome.ok) {
      propeller_status = HFA_QP_SOLVED;
      polish_failed = polish_failed || outcome.polish_failed;
      copy3(ws->delta_t, x);
    } else {
      propeller_status = HFA_QP_FAILED;
      fallback = true;
      zero3(ws->delta_t);
    }
    ws->call(hfa_propeller_output, {ws->delta_t, ws->R_cm},
             {ws->thrusts, ws->delta_t_cmd, ws->tau_rotor, &ws->prop_alpha, &ws->thrust_active});
    thrust_active = ws->thrust_active >= 0.5;
    thrusts = ws->thrusts;
    tau_rotor = ws->tau_rotor;
  }

  // The last guard covers every number sent or reported (finite inputs so large that a
  // product overflows); the held targets change only on a tick that passes it.
  const double scalars[] = {ws->leg_length, p_z, E_sys, f_cz_des, f_cz_cmd, shrink, time_in_phase};
  if (!(all_finite(scalars, 7) && all_finite(tau_m, 3) && all_finite(thrusts, 3) && all_finite(ws->tau_des, 3) &&
        all_finite(ws->tau_b_des, 3) && all_finite(ws->e_R, 3) && all_finite(f_c, 3) && all_finite(tau_leg_alloc, 3) &&
        all_finite(tau_res, 3) && all_finite(tau_rotor, 3) && all_finite(ws->p_foot, 3) && all_finite(p_foot_des, 3) &&
        all_finite(q_des, 3)))
    return fault(ws, out, t, HFA_FAULT_INTERMEDIATE, start, HFA_FAULT);
  copy3(ws->p_foot_des, p_foot_des);
  copy3(ws->q_des, q_des);

  copy3(out->tau_m, tau_m);
  copy3(out->thrusts, thrusts);
  out->phase = new_phase;
  out->time_in_phase = time_in_phase;
  out->touchdown = ws->touchdown >= 0.5;
  out->liftoff = ws->liftoff >= 0.5;
  out->leg_length = ws->leg_length;
  out->p_z = p_z;
  out->E_sys = E_sys;
  out->f_cz_des = f_cz_des;
  out->f_cz_cmd = f_cz_cmd;
  copy3(out->f_c_cmd, f_c);
  copy3(out->tau_des, ws->tau_des);
  copy3(out->tau_b_des, ws->tau_b_des);
  copy3(out->e_R, ws->e_R);
  copy3(out->tau_leg_alloc, tau_leg_alloc);
  copy3(out->tau_res, tau_res);
  copy3(out->tau_rotor, tau_rotor);
  copy3(out->p_foot, ws->p_foot);
  copy3(out->p_foot_des, ws->p_foot_des);
  copy3(out->q_des, ws->q_des);
  out->foot_target_shrink = shrink;
  out->stance_qp_status = stance_status;
  out->stance_qp_iterations = stance_iterations;
  out->propeller_qp_status = propeller_status;
  out->propeller_qp_iterations = propeller_iterations;
  out->torque_bound_active = torque_active;
  out->friction_bound_active = friction_active;
  out->thrust_bound_active = thrust_active;
  out->moment_saturated = ws->saturated >= 0.5;
  out->f_cz_scaled = f_cz_scaled;
  out->fault = 0;
  out->fault_code = HFA_FAULT_NONE;
  out->fallback = fallback;
  out->heap_allocations = 0;
  out->polish_failed = polish_failed;
  out->solve_time_us = stance_time_us + propeller_time_us;
  out->stance_qp_time_us = stance_time_us;
  out->propeller_qp_time_us = propeller_time_us;
  out->step_time_us = elapsed_us(start);
  return HFA_OK;
}

bool options_valid(const hfa_options_t& o) {
  const double half_pi = 1.5707963267948966;
  if (o.propellers_enabled != 0 && o.propellers_enabled != 1) return false;
  for (double a : o.roll_pitch_des) {
    if (!std::isfinite(a) || std::fabs(a) >= half_pi) return false;
  }
  return std::isfinite(o.eps_abs) && o.eps_abs > 0.0 && o.max_iter >= 1;
}

bool generated_code_matches() {
  // The fixed buffers above must have the generated shapes.
  return dense_shape(hfa_stance_qp_data_sparsity_out(0), kStanceN, kStanceN) &&
         dense_shape(hfa_stance_qp_data_sparsity_out(2), kStanceNIn, kStanceN) &&
         dense_shape(hfa_stance_qp_data_sparsity_out(3), kStanceNIn, 1) &&
         dense_shape(hfa_propeller_qp_data_sparsity_out(0), kPropN, kPropN) &&
         dense_shape(hfa_propeller_qp_data_sparsity_out(2), kPropNIn, kPropN) &&
         dense_shape(hfa_leg_state_sparsity_out(1), 3, 3) && dense_shape(hfa_foot_target_sparsity_out(5), 3, 1) &&
         hfa_leg_state_n_out() == 5 && hfa_stance_qp_data_n_out() == 9 && hfa_stance_force_output_n_out() == 7 &&
         hfa_foot_target_n_out() == 7 && hfa_propeller_output_n_out() == 5 && hfa_attitude_moment_n_out() == 5 &&
         hfa_flight_residual_n_out() == 1;
}

}  // namespace

HFA_API void hfa_default_options(hfa_options_t* options) {
  if (options == nullptr) return;
  options->propellers_enabled = 1;
  options->roll_pitch_des[0] = 0.0;
  options->roll_pitch_des[1] = 0.0;
  options->eps_abs = HFA_EPS_ABS_DEFAULT;
  options->max_iter = HFA_MAX_ITER_DEFAULT;
}

HFA_API int hfa_init(hfa_workspace_t** workspace, const hfa_options_t* options) {
  if (workspace == nullptr) return HFA_ERROR_NULL;
  *workspace = nullptr;
  hfa_options_t o;
  if (options == nullptr) {
    hfa_default_options(&o);
  } else {
    o = *options;
  }
  if (!options_valid(o)) return HFA_ERROR_OPTIONS;
  if (!generated_code_matches()) return HFA_ERROR_GENERATED_CODE;
  hfa_workspace* ws = nullptr;
  try {
    ws = new hfa_workspace(o);
    casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
    for (const Generated& g : kFunctions) {
      casadi_int a = 0, r = 0, i = 0, w = 0;
      if (g.work(&a, &r, &i, &w) != 0) {
        delete ws;
        return HFA_ERROR_GENERATED_CODE;
      }
      sz_arg = std::max(sz_arg, a);
      sz_res = std::max(sz_res, r);
      sz_iw = std::max(sz_iw, i);
      sz_w = std::max(sz_w, w);
    }
    ws->arg = new const casadi_real*[static_cast<std::size_t>(sz_arg) + 1];
    ws->res = new casadi_real*[static_cast<std::size_t>(sz_res) + 1];
    ws->iw = new casadi_int[static_cast<std::size_t>(sz_iw) + 1];
    ws->w = new casadi_real[static_cast<std::size_t>(sz_w) + 1];
    if (hfa_arena_create(&ws->arena, HFA_ARENA_BYTES) != 0) {
      delete ws;
      return HFA_ERROR_ALLOCATION;
    }
    // Reach the thread-local arena pointer once here (it is initial-exec TLS
    // and never allocates, but this keeps the first step identical to the rest).
    hfa_arena_activate(hfa_arena_activate(nullptr));
  } catch (const std::bad_alloc&) {
    delete ws;
    return HFA_ERROR_ALLOCATION;
  } catch (...) {
    delete ws;
    return HFA_ERROR_EXCEPTION;
  }
  *workspace = ws;
  return HFA_OK;
}

HFA_API int hfa_reset(hfa_workspace_t* workspace, const hfa_inputs_t* inputs) {
  if (workspace == nullptr) return HFA_ERROR_NULL;
  ArenaScope scope(&workspace->arena);
  try {
    reset_workspace(workspace, inputs);
  } catch (...) {
    return HFA_ERROR_EXCEPTION;
  }
  return HFA_OK;
}

HFA_API int hfa_step(const hfa_inputs_t* inputs, hfa_outputs_t* outputs, hfa_workspace_t* workspace) {
  if (workspace == nullptr) return HFA_ERROR_NULL;
  if (inputs == nullptr || outputs == nullptr) {
    return fault(workspace, outputs, NAN, HFA_FAULT_NONE, Clock::now(), HFA_ERROR_NULL);
  }
  ArenaScope scope(&workspace->arena);
  const long before = workspace->arena.fallbacks;
  int rc;
  try {
    rc = step(inputs, outputs, workspace);
  } catch (...) {
    rc = fault(workspace, outputs, inputs->t, HFA_FAULT_INTERMEDIATE, Clock::now(), HFA_ERROR_EXCEPTION);
  }
  outputs->heap_allocations = static_cast<int>(workspace->arena.fallbacks - before);
  return rc;
}

HFA_API int hfa_memory_stats(const hfa_workspace_t* workspace, hfa_memory_stats_t* stats) {
  if (workspace == nullptr || stats == nullptr) return HFA_ERROR_NULL;
  stats->arena_capacity_bytes = static_cast<long long>(workspace->arena.size);
  stats->arena_high_water_bytes = static_cast<long long>(workspace->arena.high_water);
  stats->arena_in_use_bytes = static_cast<long long>(workspace->arena.top);
  stats->heap_fallbacks = workspace->arena.fallbacks;
  return HFA_OK;
}

HFA_API void hfa_free(hfa_workspace_t* workspace) { delete workspace; }

HFA_API const char* hfa_fault_reason(int fault_code) {
  switch (fault_code) {
    case HFA_FAULT_NONE: return "";
    case HFA_FAULT_TIME: return "non-finite time";
    case HFA_FAULT_ESTIMATE: return "non-finite state estimate";
    case HFA_FAULT_COMMAND: return "non-finite command velocity";
    case HFA_FAULT_LEG_KINEMATICS: return "non-finite leg kinematics";
    case HFA_FAULT_INTERMEDIATE: return "non-finite intermediate result";
    case HFA_FAULT_COMMAND_HEIGHT: return "invalid command height";
    case HFA_FAULT_TIME_DECREASED: return "time decreased";
    case HFA_FAULT_ATTITUDE: return "non-orthonormal attitude estimate";
    default: return "unknown";
  }
}

HFA_API const char* hfa_fingerprint(void) { return HFA_FINGERPRINT; }
HFA_API const char* hfa_solver(void) { return HFA_SOLVER_NAME; }
HFA_API int hfa_abi_version(void) { return HFA_ABI_VERSION; }
HFA_API int hfa_sizeof_inputs(void) { return static_cast<int>(sizeof(hfa_inputs_t)); }
HFA_API int hfa_sizeof_outputs(void) { return static_cast<int>(sizeof(hfa_outputs_t)); }
HFA_API int hfa_sizeof_options(void) { return static_cast<int>(sizeof(hfa_options_t)); }
