// mpc_runtime.cpp -- the onboard convex SRB-MPC step: glue around the generated
// CasADi Functions, the schedule, the plan and one ProxSuite dense QP per
// horizon layout. API and properties: mpc_runtime.hpp.
//
// This file mirrors, line by line (names in brackets):
//   hopopt/mpc/loop.py      MPCControllerBase.step / _collect / _start_solve / build / _safe_inputs / reset
//   hopopt/mpc/schedule.py  SchedulePredictor.predict / stance_template / _grid, _cumulative_integral, build_reference
//   hopopt/mpc/problem.py   build_problem, MPCPlan.index_at
//   hopopt/mpc/convex.py    ConvexSRBMPC.solve / _plan, _QPWorkspace.allocate / solved_once, _proxsuite_status
//   hopopt/hfa/fsm.py       PhaseMachine.update / reset
// and numpy's interp and linspace where the Python calls them. The QP data
// (linearization, discretization, condensing, rows, scaling) are the
// generated mpc_qp_data_* Functions (hopopt.mpc.condensed), the same
// Functions the Python controller evaluates.

#include "mpc_runtime.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <cstring>
#include <initializer_list>
#include <new>

#include <proxsuite/proxqp/dense/dense.hpp>

#include "hfa_arena.h"
#include "mpc_config.h"
#include "mpc_generated.h"

#define MPC_API extern "C" __attribute__((visibility("default")))

namespace {

namespace pq = proxsuite::proxqp;
using RowMat = pq::dense::Mat<double>;
using Vec = pq::dense::Vec<double>;
using Clock = std::chrono::steady_clock;

typedef int (*GeneratedFunction)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*GeneratedWork)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);

constexpr int kNMax = MPC_N_MAX;
constexpr int kM = MPC_TEMPLATE_STEPS + 1;  // template samples
constexpr int kSides = MPC_N_SIDES;

double elapsed_us(Clock::time_point start) { return std::chrono::duration<double, std::micro>(Clock::now() - start).count(); }

bool all_finite(const double* x, int n) {
  for (int i = 0; i < n; ++i)
    if (!std::isfinite(x[i])) return false;
  return true;
}

// numpy.clip / min / max with NaN passing through, Python max(a, b) / min(a, b)
double py_max(double a, double b) { return b > a ? b : a; }
double py_min(double a, double b) { return b < a ? b : a; }
double np_clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

// numpy.interp(x, xp, fp) for one x (numpy/_core/src/multiarray/compiled_base.c, arr_interp)
double np_interp(double x, const double* xp, const double* fp, int n) {
  if (std::isnan(x)) return x;
  if (x < xp[0]) return fp[0];
  if (x > xp[n - 1]) return fp[n - 1];
  const int j = static_cast<int>(std::upper_bound(xp, xp + n, x) - xp) - 1;
  if (j >= n - 1) return fp[n - 1];
  if (xp[j] == x) return fp[j];
  const double slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
  double r = slope * (x - xp[j]) + fp[j];
  if (std::isnan(r)) {
    r = slope * (x - xp[j + 1]) + fp[j + 1];
    if (std::isnan(r) && fp[j] == fp[j + 1]) r = fp[j];
  }
  return r;
}

// numpy.linspace(a, b, n + 1)[1:] (numpy/_core/function_base.py)
void linspace_tail(double a, double b, int n, double* out) {
  const double delta = b - a;
  const double step = delta / static_cast<double>(n);
  for (int i = 1; i <= n; ++i) {
    const double y = step == 0.0 ? (static_cast<double>(i) / static_cast<double>(n)) * delta : static_cast<double>(i) * step;
    out[i - 1] = y + a;
  }
  out[n - 1] = b;
}

// Row-major 3x3 helpers (the estimate's R is row-major).
void matvec3(const double* M, const double* x, double* y) {
  for (int i = 0; i < 3; ++i) y[i] = M[3 * i] * x[0] + M[3 * i + 1] * x[1] + M[3 * i + 2] * x[2];
}
void matTvec3(const double* M, const double* x, double* y) {  // M^T x
  for (int i = 0; i < 3; ++i) y[i] = M[i] * x[0] + M[3 + i] * x[1] + M[6 + i] * x[2];
}

struct Segment {
  int kind;  // 1 stance, 0 flight
  double t_start, t_end, z_start, v_start, z_end, v_end, t_apex, z_apex;
};

struct Template {
  double z[kM], v[kM], f[kM];
  double t_end;
  bool ended;
};

struct Schedule {
  int N = 0;
  double dt[kNMax];
  double t_nodes[kNMax + 1];
  int stance[kNMax];
  int seg_of_step[kNMax];
  Segment seg[3];
  double z_ref[kNMax + 1], v_z_ref[kNMax + 1], f_z_ref[kNMax];
  int apex_nodes[3], n_apex = 0;
  double apex_heights[3];
  int liftoff_nodes[3], n_liftoff = 0;
  double liftoff_heights[3];
  int n_touchdown = 0;
};

struct Plan {
  double t_solve = 0.0;
  int N = 0;
  double t_nodes[kNMax + 1];
  int stance[kNMax];
  double u[kNMax][6];

  // MPCPlan.index_at: interval holding absolute time t (the last one after the horizon).
  int index_at(double t) const {
    const double x = t - t_solve;
    // searchsorted(t_nodes, x, side="right") - 1
    const int k = static_cast<int>(std::upper_bound(t_nodes, t_nodes + N + 1, x) - t_nodes) - 1;
    return std::min(std::max(k, 0), N - 1);
  }
};

// One horizon layout: its QP (ProxSuite dense, box constraints) and buffers.
struct Layout {
  int N, n, n_in;
  int stance[kNMax];
  int var_slot[6 * kNMax];   // per QP variable: its input slot (0..5)
  int var_full[6 * kNMax];   // per QP variable: its index in the (N, 6) inputs
  double scale[6 * kNMax];
  GeneratedFunction qp_data;
  GeneratedFunction leg_jacobians;
  pq::dense::QP<double> qp;
  RowMat H, C;
  Vec g, l, u, l_box, u_box;
  double* H_cm = nullptr;  // generated outputs (column-major)
  double* C_cm = nullptr;
  double x[6 * kNMax];
  bool initialized = false;

  Layout(int N_, const int* stance_, GeneratedFunction qp_fn, GeneratedFunction jac_fn, int n_, int n_in_)
      : N(N_), n(n_), n_in(n_in_), qp_data(qp_fn), leg_jacobians(jac_fn), qp(n_, 0, n_in_, true), H(n_, n_), C(n_in_, n_),
        g(n_), l(n_in_), u(n_in_), l_box(n_), u_box(n_) {
    int v = 0;
    for (int k = 0; k < N; ++k) {
      stance[k] = stance_[k];
      for (int i = stance[k] ? 0 : 3; i < 6; ++i) {
        var_slot[v] = i;
        var_full[v] = 6 * k + i;
        scale[v] = i < 3 ? MPC_FORCE_SCALE : 1.0;
        ++v;
      }
    }
    H.setZero();
    C.setZero();
    g.setZero();
    l.setZero();
    u.setZero();
    l_box.setZero();
    u_box.setZero();
    allocate();
  }

  ~Layout() {
    delete[] H_cm;
    delete[] C_cm;
  }

  void set_settings() {
    qp.settings.eps_abs = MPC_EPS_ABS;
    qp.settings.eps_rel = MPC_EPS_REL;
    qp.settings.max_iter = MPC_MAX_ITER;
    qp.settings.verbose = false;
    qp.settings.eps_primal_inf = 1e-12;
    qp.settings.eps_dual_inf = 1e-12;
    qp.settings.initial_guess = pq::InitialGuessStatus::EQUALITY_CONSTRAINED_INITIAL_GUESS;
  }

  // _QPWorkspace.allocate: a new QP of this layout. Python builds a new object; ProxSuite's
  // cleanup() restores the state a new object starts from (results, proximal parameters,
  // workspace; init() recomputes the model, the equilibration and the factorization).
  void allocate() {
    qp.cleanup();
    set_settings();
    initialized = false;
  }

  void solved_once() {
    qp.settings.initial_guess =
        MPC_WARM_START ? pq::InitialGuessStatus::WARM_START_WITH_PREVIOUS_RESULT : pq::InitialGuessStatus::NO_INITIAL_GUESS;
  }
};

int proxsuite_status(pq::QPSolverOutput status) {
  switch (status) {
    case pq::QPSolverOutput::PROXQP_SOLVED: return MPC_STATUS_SOLVED;
    case pq::QPSolverOutput::PROXQP_MAX_ITER_REACHED: return MPC_STATUS_MAX_ITER;
    case pq::QPSolverOutput::PROXQP_PRIMAL_INFEASIBLE:
    case pq::QPSolverOutput::PROXQP_DUAL_INFEASIBLE:
    case pq::QPSolverOutput::PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: return MPC_STATUS_INFEASIBLE;
    default: return MPC_STATUS_ERROR;
  }
}

struct Generated {
  GeneratedFunction f;
  GeneratedWork work;
};

const Generated kFunctions[] = {
    {hfa_phase_transition, hfa_phase_transition_work},
    {hfa_leg_state, hfa_leg_state_work},
    {hfa_foot_target, hfa_foot_target_work},
    {hfa_flight_joint_pd, hfa_flight_joint_pd_work},
    {hfa_vertical_force, hfa_vertical_force_work},
    {mpc_stance_template, mpc_stance_template_work},
    {mpc_leg_jacobians_stance, mpc_leg_jacobians_stance_work},
    {mpc_leg_jacobians_flight, mpc_leg_jacobians_flight_work},
    {mpc_qp_data_stance, mpc_qp_data_stance_work},
    {mpc_qp_data_flight, mpc_qp_data_flight_work},
};

}  // namespace

struct mpc_workspace {
  // phase machine (PhaseMachine)
  int phase = MPC_PHASE_FLIGHT;
  bool has_t_entered = false;
  double t_entered = 0.0;
  bool has_t_last = false;
  double t_last = 0.0;

  // loop state (MPCControllerBase.reset_counters)
  bool has_plan = false;
  Plan plan;
  double next_solve_time = -INFINITY;
  long fallbacks = 0, late = 0, failed = 0, solves = 0;
  bool has_last_phase = false;
  int last_phase = 0;
  bool last_attempt_failed = false;
  bool pending = false;  // a solve running beside the loop
  bool pending_has_plan = false, pending_ok = false, pending_late = false;
  double pending_t_ready = 0.0;
  Plan pending_plan;
  bool solve_wanted = false;
  double ground_height = MPC_INITIAL_GROUND_HEIGHT;
  // the last problem's schedule, for the diagnostics of ticks without a solve (last_problem)
  bool has_last_problem = false;
  double last_horizon_s = 0.0, last_time_to_phase_end = 0.0, last_apex_height = 0.0;
  int last_n_stance = 0;

  // CasADi work arrays
  const casadi_real** arg = nullptr;
  casadi_real** res = nullptr;
  casadi_int* iw = nullptr;
  casadi_real* w = nullptr;

  // per tick
  double R_cm[9];
  double p_foot[3], J[9], leg_length, r_c[3], z_above_foot;

  // schedule and problem buffers (CasADi input layouts: column-major, stacked over nodes)
  Schedule sch;
  Template tpl[3];
  double t_template[kM];
  double ref_p[3 * (kNMax + 1)], ref_v[3 * (kNMax + 1)], ref_R[9 * (kNMax + 1)], ref_omega[3 * (kNMax + 1)];
  double ref_f[3 * kNMax], ref_t[3 * kNMax], ref_rc[3 * kNMax], foot[3 * kNMax], p_foot_body[3 * kNMax];
  double apex_z_target[3], liftoff_z_target[3];
  double Rrow[9 * (kNMax + 1)];  // the reference attitudes row-major (for the glue's products)
  double J_out[9 * kNMax], margin[kNMax], feet[3 * kNMax];
  double W[12 * (kNMax + 1)], p_target[3 * (kNMax + 1)], v_target[3 * (kNMax + 1)], omega_target[3 * (kNMax + 1)];
  double input_weights[6];
  double u_lower[6 * kNMax], u_upper[6 * kNMax], torque_rows[9 * kNMax];
  double tau_bound = MPC_TAU_BOUND, thrust_sum_max = MPC_THRUST_SUM_MAX;
  double friction_rows[kSides * 3];  // column-major (sides x 3)

  Layout* layouts[2] = {nullptr, nullptr};  // [0] from flight, [1] from stance
  hfa_arena_t arena = {nullptr, 0, 0, static_cast<size_t>(-1), 0, 0};

  ~mpc_workspace() {
    hfa_arena_destroy(&arena);
    delete layouts[0];
    delete layouts[1];
    delete[] arg;
    delete[] res;
    delete[] iw;
    delete[] w;
  }

  void call(GeneratedFunction f, std::initializer_list<const double*> in, std::initializer_list<double*> out) {
    int i = 0;
    for (const double* p : in) arg[i++] = p;
    i = 0;
    for (double* p : out) res[i++] = p;
    f(arg, res, iw, w, 0);
  }

  void load_R(const double* R) {
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) R_cm[i + 3 * j] = R[3 * i + j];
  }
};

namespace {

struct ArenaScope {
  hfa_arena_t* previous;
  explicit ArenaScope(hfa_arena_t* arena) : previous(hfa_arena_activate(arena)) {}
  ~ArenaScope() { hfa_arena_activate(previous); }
};

bool estimate_is_finite(const mpc_inputs_t* in) {
  return all_finite(in->p, 3) && all_finite(in->v, 3) && all_finite(in->R, 9) && all_finite(in->omega, 3) &&
         all_finite(in->q, 3) && all_finite(in->qd, 3);
}

double h_des_of(const mpc_inputs_t* in) { return in->h_des == 0.0 ? MPC_H_DES_DEFAULT : in->h_des; }

void reset_counters(mpc_workspace* ws) {
  ws->has_plan = false;
  ws->next_solve_time = -INFINITY;
  ws->fallbacks = ws->late = ws->failed = ws->solves = 0;
  ws->has_last_phase = false;
  ws->last_attempt_failed = false;
  ws->pending = false;
  ws->solve_wanted = false;
}

// PhaseMachine.reset(leg_length=...) / reset()
void fsm_reset(mpc_workspace* ws, int phase) {
  ws->phase = phase;
  ws->has_t_entered = false;
  ws->has_t_last = false;
}

// ---------------------------------------------------------------------------
// Schedule (SchedulePredictor)
// ---------------------------------------------------------------------------

void stance_template(mpc_workspace* ws, double z0, double v0, double h_des, double liftoff_height, Template& out) {
  const double thrust = MPC_THRUST_REF;
  ws->call(mpc_stance_template, {&z0, &v0, &h_des, &thrust}, {out.z, out.v, out.f});
  const double* t = ws->t_template;
  if (z0 >= liftoff_height && v0 > 0) {
    out.t_end = 0.0;
    out.ended = true;
    return;
  }
  int i = -1;
  for (int k = 1; k < kM; ++k) {
    if (out.z[k] >= liftoff_height && out.v[k] > 0) {
      i = k;
      break;
    }
  }
  if (i < 0) {
    out.t_end = t[kM - 1];
    out.ended = false;
    return;
  }
  const double dz = out.z[i] - out.z[i - 1];
  const double frac = dz <= 0 ? 1.0 : np_clip((liftoff_height - out.z[i - 1]) / dz, 0.0, 1.0);
  out.t_end = t[i - 1] + frac * (t[i] - t[i - 1]);
  out.ended = true;
}

// _cumulative_integral for one x: integral from t[0] to x of the linear interpolant of (t, f).
double cumulative_integral(const double* t, const double* f, const double* cumulative, double x) {
  const double h = t[1] - t[0];
  x = np_clip(x, t[0], t[kM - 1]);
  long i = static_cast<long>((x - t[0]) / h);  // astype(int): truncation
  if (i > kM - 2) i = kM - 2;
  const double s = x - t[i];
  return cumulative[i] + f[i] * s + 0.5 * (f[i + 1] - f[i]) * (s * s) / h;
}

void grid(mpc_workspace* ws, double lo_now, double lo_next) {
  Schedule& s = ws->sch;
  int n_nodes = 1;
  s.t_nodes[0] = 0.0;
  s.n_apex = s.n_liftoff = s.n_touchdown = 0;
  int n_steps = 0;
  for (int index = 0; index < 3; ++index) {
    const Segment& seg = s.seg[index];
    const int n = seg.kind == 1 ? MPC_STANCE_STEPS : MPC_FLIGHT_STEPS;
    if (seg.kind == 0 && MPC_SPLIT_FLIGHT_AT_APEX && seg.t_start < seg.t_apex && seg.t_apex < seg.t_end) {
      const int half = n / 2;
      linspace_tail(seg.t_start, seg.t_apex, half, s.t_nodes + n_nodes);
      linspace_tail(seg.t_apex, seg.t_end, n - half, s.t_nodes + n_nodes + half);
      n_nodes += n;
      s.apex_nodes[s.n_apex] = n_nodes - 1 - (n - half);
      s.apex_heights[s.n_apex++] = seg.z_apex;
    } else {
      linspace_tail(seg.t_start, seg.t_end, n, s.t_nodes + n_nodes);
      n_nodes += n;
      if (seg.kind == 0 && seg.t_apex >= seg.t_end) {
        s.apex_nodes[s.n_apex] = n_nodes - 1;
        s.apex_heights[s.n_apex++] = seg.z_apex;
      }
    }
    for (int k = 0; k < n; ++k) {
      s.stance[n_steps + k] = seg.kind == 1;
      s.seg_of_step[n_steps + k] = index;
    }
    n_steps += n;
    if (seg.kind == 1) {
      s.liftoff_nodes[s.n_liftoff] = n_nodes - 1;
      s.liftoff_heights[s.n_liftoff++] = index == 0 ? lo_now : lo_next;
    } else {
      ++s.n_touchdown;
    }
  }
  s.N = n_steps;
  const int N = n_steps;
  for (int k = 0; k < N; ++k) s.dt[k] = s.t_nodes[k + 1] - s.t_nodes[k];
  for (int k = 0; k < N; ++k) s.f_z_ref[k] = 0.0;
  for (int index = 0; index < 3; ++index) {
    const Segment& seg = s.seg[index];
    for (int node = 0; node <= N; ++node) {
      const int seg_of_node = node == 0 ? 0 : s.seg_of_step[node - 1];
      if (seg_of_node != index) continue;
      const double tau = s.t_nodes[node] - seg.t_start;
      if (seg.kind == 0) {
        const double g = MPC_G_EFF;
        s.z_ref[node] = seg.z_start + seg.v_start * tau - 0.5 * g * (tau * tau);
        s.v_z_ref[node] = seg.v_start - g * tau;
      } else {
        const Template& tp = ws->tpl[index];
        s.z_ref[node] = np_interp(tau, ws->t_template, tp.z, kM);
        s.v_z_ref[node] = np_interp(tau, ws->t_template, tp.v, kM);
      }
    }
    if (seg.kind == 1) {
      const Template& tp = ws->tpl[index];
      const double* t = ws->t_template;
      const double h = t[1] - t[0];
      double cumulative[kM];
      cumulative[0] = 0.0;
      for (int k = 0; k + 1 < kM; ++k) cumulative[k + 1] = cumulative[k] + (0.5 * h) * (tp.f[k + 1] + tp.f[k]);
      for (int k = 0; k < N; ++k) {
        if (s.seg_of_step[k] != index) continue;
        const double a = s.t_nodes[k] - seg.t_start;
        const double b = s.t_nodes[k + 1] - seg.t_start;
        const double integral = cumulative_integral(t, tp.f, cumulative, b) - cumulative_integral(t, tp.f, cumulative, a);
        s.f_z_ref[k] = b > a ? integral / py_max(b - a, 1e-15) : np_interp(a, t, tp.f, kM);
      }
    }
  }
}

void predict(mpc_workspace* ws, int phase, double z, double v_z, double h_des, double lo_now, double td_height, double lo_next) {
  Schedule& s = ws->sch;
  int kind = phase;
  double t0 = 0.0, z0 = z, v0 = v_z;
  for (int index = 0; index < 3; ++index) {
    Segment& seg = s.seg[index];
    if (kind == 1) {
      const double lo = index == 0 ? lo_now : lo_next;
      Template& tp = ws->tpl[index];
      stance_template(ws, z0, v0, h_des, lo, tp);
      const double duration = py_max(tp.t_end, MPC_MIN_PHASE_DURATION);
      double z1 = np_interp(duration, ws->t_template, tp.z, kM);
      const double v1 = np_interp(duration, ws->t_template, tp.v, kM);
      if (tp.ended) z1 = py_max(z1, lo);
      seg = {1, t0, t0 + duration, z0, v0, z1, v1, NAN, NAN};
      kind = 0;
    } else {
      const double g = MPC_G_EFF;
      double t_up = py_max(v0, 0.0) / g;
      const double z_apex = z0 + py_max(v0, 0.0) * t_up - 0.5 * g * (t_up * t_up);
      const double drop = z0 - td_height;
      const double disc = v0 * v0 + 2.0 * g * drop;
      const double t_td = (disc >= 0 && (drop > 0 || v0 > 0)) ? (v0 + std::sqrt(disc)) / g : 0.0;
      const double duration = py_min(py_max(t_td, MPC_MIN_PHASE_DURATION), MPC_MAX_FLIGHT_DURATION);
      t_up = py_min(t_up, duration);
      const double z1 = z0 + v0 * duration - 0.5 * g * (duration * duration);
      const double v1 = v0 - g * duration;
      seg = {0, t0, t0 + duration, z0, v0, z1, v1, t0 + t_up, z_apex};
      kind = 1;
    }
    t0 = seg.t_end;
    z0 = seg.z_end;
    v0 = seg.v_end;
  }
  grid(ws, lo_now, lo_next);
}

// build_reference (HorizonReference), into the CasADi input layouts.
void build_reference(mpc_workspace* ws, const mpc_inputs_t* in, double yaw0, double yaw_rate0, const double* foot_now,
                     const double* p_td_now, const double* p_td_later, double h_des) {
  const Schedule& s = ws->sch;
  const int N = s.N;
  const double ground = ws->ground_height;
  const double first_end = s.seg[0].t_end;
  double cum[2] = {0.0, 0.0};
  for (int k = 0; k <= N; ++k) {
    const bool in_first = s.t_nodes[k] < first_end - 1e-12;
    const double vx = in_first ? in->v[0] : in->v_xy_des[0];
    const double vy = in_first ? in->v[1] : in->v_xy_des[1];
    double* p = ws->ref_p + 3 * k;
    double* v = ws->ref_v + 3 * k;
    // p_xy = p0 + [0, cumsum(dt * v_xy[:N])]
    p[0] = in->p[0] + cum[0];
    p[1] = in->p[1] + cum[1];
    if (k < N) {
      const double a0 = s.dt[k] * vx, a1 = s.dt[k] * vy;
      cum[0] = k == 0 ? a0 : cum[0] + a0;
      cum[1] = k == 0 ? a1 : cum[1] + a1;
    }
    p[2] = k == 0 ? in->p[2] : ground + s.z_ref[k];
    v[0] = vx;
    v[1] = vy;
    v[2] = k == 0 ? in->v[2] : s.v_z_ref[k];
    const double yaw = yaw0 + yaw_rate0 * s.t_nodes[k];
    const double c = std::cos(yaw), sn = std::sin(yaw);
    double* Rr = ws->Rrow + 9 * k;
    Rr[0] = c;
    Rr[1] = -sn;
    Rr[2] = 0.0;
    Rr[3] = sn;
    Rr[4] = c;
    Rr[5] = 0.0;
    Rr[6] = 0.0;
    Rr[7] = 0.0;
    Rr[8] = 1.0;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) ws->ref_R[9 * k + i + 3 * j] = Rr[3 * i + j];
    double* w = ws->ref_omega + 3 * k;
    w[0] = 0.0;
    w[1] = 0.0;
    w[2] = yaw_rate0;
  }
  for (int k = 0; k < N; ++k) {
    ws->ref_f[3 * k] = 0.0;
    ws->ref_f[3 * k + 1] = 0.0;
    ws->ref_f[3 * k + 2] = s.stance[k] ? s.f_z_ref[k] : 0.0;
    for (int i = 0; i < 3; ++i) ws->ref_t[3 * k + i] = MPC_T_BASE_PER_ROTOR;
  }
  for (int index = 0; index < 3; ++index) {
    const Segment& seg = s.seg[index];
    int k_first = -1;
    double foot_w[3] = {0.0, 0.0, 0.0};
    for (int k = 0; k < N; ++k) {
      if (s.seg_of_step[k] != index) continue;
      if (k_first < 0) {
        k_first = k;
        if (seg.kind == 1) {
          if (index == 0) {
            for (int i = 0; i < 3; ++i) foot_w[i] = foot_now[i];
          } else {
            const double* target = index == 1 ? p_td_now : p_td_later;
            double Rt[3];
            matvec3(ws->Rrow + 9 * k, target, Rt);
            for (int i = 0; i < 3; ++i) foot_w[i] = ws->ref_p[3 * k + i] + Rt[i];
            foot_w[2] = ground;
          }
        }
      }
      double* f = ws->foot + 3 * k;
      if (seg.kind == 0) {
        f[0] = ws->ref_p[3 * k];
        f[1] = ws->ref_p[3 * k + 1];
        f[2] = ground;
      } else {
        f[0] = foot_w[0];
        f[1] = foot_w[1];
        f[2] = foot_w[2];
      }
    }
  }
  for (int k = 0; k < N; ++k) {
    double d[3];
    for (int i = 0; i < 3; ++i) d[i] = ws->foot[3 * k + i] - ws->ref_p[3 * k + i];
    for (int i = 0; i < 3; ++i) ws->ref_rc[3 * k + i] = s.stance[k] ? d[i] : 0.0;
    if (s.stance[k]) {
      matTvec3(ws->Rrow + 9 * k, d, ws->p_foot_body + 3 * k);
    } else {
      ws->p_foot_body[3 * k] = 0.0;
      ws->p_foot_body[3 * k + 1] = 0.0;
      ws->p_foot_body[3 * k + 2] = -MPC_L0;
    }
  }
  for (int i = 0; i < s.n_apex; ++i) ws->apex_z_target[i] = ground + h_des;
  for (int i = 0; i < s.n_liftoff; ++i) ws->liftoff_z_target[i] = ground + s.liftoff_heights[i];
}

// build_problem: weights, targets, bounds, torque rows (the QP Function's inputs).
void build_problem(mpc_workspace* ws, int phase, const mpc_inputs_t* in, const double* J_pred_cm) {
  const Schedule& s = ws->sch;
  const int N = s.N;
  double* W = ws->W;
  for (int k = 0; k <= N; ++k) {
    double* Wk = W + 12 * k;
    for (int i = 0; i < 12; ++i) Wk[i] = 0.0;
    Wk[2] = MPC_W_HEIGHT;
    Wk[3] = Wk[4] = MPC_W_VELOCITY;
    Wk[5] = MPC_W_VERTICAL_VELOCITY;
    Wk[6] = Wk[7] = MPC_W_ATTITUDE;
    Wk[9] = Wk[10] = MPC_W_ANGULAR_VELOCITY;
    Wk[11] = MPC_W_YAW_RATE;
  }
  double z_target[kNMax + 1];
  for (int k = 0; k <= N; ++k) z_target[k] = ws->ref_p[3 * k + 2];
  for (int pass = 0; pass < 2; ++pass) {
    const int count = pass == 0 ? s.n_apex : s.n_liftoff;
    const int* nodes = pass == 0 ? s.apex_nodes : s.liftoff_nodes;
    const double* targets = pass == 0 ? ws->apex_z_target : ws->liftoff_z_target;
    const double weight = pass == 0 ? MPC_W_APEX_HEIGHT : MPC_W_LIFTOFF_HEIGHT;
    for (int i = 0; i < count; ++i) {
      const int k = nodes[i];
      const double total = W[12 * k + 2] + weight;
      if (total > 0) z_target[k] = (W[12 * k + 2] * z_target[k] + weight * targets[i]) / total;
      W[12 * k + 2] = total;
    }
  }
  for (int i = 0; i < 12; ++i) W[12 * N + i] *= MPC_W_TERMINAL_FACTOR;
  for (int i = 0; i < 12; ++i) W[i] = 0.0;
  for (int k = 0; k <= N; ++k) {
    for (int i = 0; i < 3; ++i) {
      ws->p_target[3 * k + i] = ws->ref_p[3 * k + i];
      ws->v_target[3 * k + i] = ws->ref_v[3 * k + i];
      ws->omega_target[3 * k + i] = ws->ref_omega[3 * k + i];
    }
    ws->p_target[3 * k + 2] = z_target[k];
    ws->v_target[3 * k] = in->v_xy_des[0];
    ws->v_target[3 * k + 1] = in->v_xy_des[1];
    ws->omega_target[3 * k] = 0.0;
    ws->omega_target[3 * k + 1] = 0.0;
  }
  const double iw[6] = MPC_INPUT_WEIGHTS;
  for (int i = 0; i < 6; ++i) ws->input_weights[i] = iw[i];
  for (int k = 0; k < N; ++k) {
    double* lo = ws->u_lower + 6 * k;
    double* hi = ws->u_upper + 6 * k;
    for (int i = 0; i < 6; ++i) lo[i] = hi[i] = 0.0;
    if (s.stance[k]) {
      lo[0] = lo[1] = -INFINITY;
      hi[0] = hi[1] = INFINITY;
      lo[2] = MPC_F_Z_MIN;
      hi[2] = MPC_F_Z_CAP;
    }
    for (int i = 3; i < 6; ++i) {
      lo[i] = MPC_THRUST_MIN;
      hi[i] = MPC_T_MAX_ROTOR;
    }
  }
  // tau_m = -J^T R^T f_c: torque_rows[k][i][l] = -sum_j J[k][j][i] R[k][l][j]; interval 0 with the measured q and R.
  for (int k = 0; k < N; ++k) {
    double* T = ws->torque_rows + 9 * k;  // column-major 3x3 block: T[i + 3 l]
    if (!s.stance[k]) {
      for (int i = 0; i < 9; ++i) T[i] = 0.0;
      continue;
    }
    const bool now = k == 0 && phase == MPC_PHASE_STANCE;
    const double* Rk = now ? in->R : ws->Rrow + 9 * k;  // row-major
    for (int i = 0; i < 3; ++i) {
      for (int l = 0; l < 3; ++l) {
        double sum = 0.0;
        for (int j = 0; j < 3; ++j) {
          const double Jji = now ? ws->J[j + 3 * i] : J_pred_cm[9 * k + j + 3 * i];
          sum = j == 0 ? Jji * Rk[3 * l + j] : sum + Jji * Rk[3 * l + j];
        }
        T[i + 3 * l] = -sum;
      }
    }
  }
}

// MPCControllerBase.build: the problem of a solve at t (schedule, reference, Jacobians, weights).
void build(mpc_workspace* ws, const mpc_inputs_t* in, int phase) {
  const double l0 = MPC_L0, delta_td = MPC_DELTA_TD;
  const double h_des = h_des_of(in);
  const double* R = in->R;
  const double yaw = std::atan2(R[3], R[0]);
  double Rw[3];
  matvec3(R, in->omega, Rw);
  const double yaw_rate = Rw[2];
  double r_td_xy[2], r_td_xy_clipped[2], p_paper[3], p_td_now[3], shrink, q_td[3], reach;
  ws->call(hfa_foot_target, {in->v, in->v_xy_des, ws->R_cm}, {r_td_xy, r_td_xy_clipped, p_paper, p_td_now, &shrink, q_td, &reach});
  const double c = std::cos(yaw), sn = std::sin(yaw);
  const double Rz_cm[9] = {c, sn, 0.0, -sn, c, 0.0, 0.0, 0.0, 1.0};
  const double Rz_row[9] = {c, -sn, 0.0, sn, c, 0.0, 0.0, 0.0, 1.0};
  double p_td_later[3];
  ws->call(hfa_foot_target, {in->v_xy_des, in->v_xy_des, Rz_cm}, {r_td_xy, r_td_xy_clipped, p_paper, p_td_later, &shrink, q_td, &reach});
  auto heights = [&](const double* p_target, const double* R_td_row, double* td, double* lo) {
    double r[3];
    matvec3(R_td_row, p_target, r);
    const double offset = std::hypot(r[0], r[1]);
    *td = py_max(-r[2] * (l0 - delta_td) / l0, 1e-3);
    *lo = std::sqrt(py_max(l0 * l0 - offset * offset, 1e-6));
  };
  double z, lo_now, foot_now[3];
  if (phase == MPC_PHASE_STANCE) {
    z = ws->z_above_foot;
    const double offset_now = std::hypot(ws->r_c[0], ws->r_c[1]);
    lo_now = std::sqrt(py_max(l0 * l0 - offset_now * offset_now, 1e-6));
    for (int i = 0; i < 3; ++i) foot_now[i] = in->p[i] + ws->r_c[i];
  } else {
    z = in->p[2] - ws->ground_height;
    lo_now = l0;
    foot_now[0] = in->p[0];
    foot_now[1] = in->p[1];
    foot_now[2] = ws->ground_height;
  }
  double td_height, lo_next;
  if (phase == MPC_PHASE_FLIGHT) {
    heights(p_td_now, R, &td_height, &lo_next);
  } else {
    heights(p_td_later, Rz_row, &td_height, &lo_next);
  }
  predict(ws, phase, z, in->v[2], h_des, lo_now, td_height, lo_next);
  build_reference(ws, in, yaw, yaw_rate, foot_now, p_td_now, p_td_later, h_des);
  Layout* lay = ws->layouts[phase];
  const int N = ws->sch.N;
  ws->call(lay->leg_jacobians, {ws->p_foot_body}, {ws->J_out, ws->margin});
  bool any_bad = false;
  bool bad[kNMax];
  for (int k = 0; k < N; ++k) {
    bad[k] = ws->margin[k] < 0 || !all_finite(ws->J_out + 9 * k, 9);
    any_bad = any_bad || bad[k];
  }
  if (any_bad) {
    // A predicted foot outside the workspace: the leg straight below at the same length instead.
    for (int k = 0; k < 3 * N; ++k) ws->feet[k] = ws->p_foot_body[k];
    for (int k = 0; k < N; ++k) {
      if (!bad[k]) continue;
      const double* f = ws->feet + 3 * k;
      const double length = np_clip(std::sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]), 0.6 * l0, l0);
      ws->feet[3 * k] = 0.0;
      ws->feet[3 * k + 1] = 0.0;
      ws->feet[3 * k + 2] = -length;
    }
    ws->call(lay->leg_jacobians, {ws->feet}, {ws->J_out, ws->margin});
  }
  build_problem(ws, phase, in, ws->J_out);
}

// ConvexSRBMPC.solve: QP data, ProxSuite (init / update, warm start, one cold retry), the plan.
int solve(mpc_workspace* ws, const mpc_inputs_t* in, int phase, double t, Plan& plan, int* iterations, double* objective) {
  Layout& L = *ws->layouts[phase];
  const int n = L.n, n_in = L.n_in;
  *iterations = 0;
  *objective = NAN;
  ws->call(L.qp_data,
           {ws->ref_p, ws->ref_v, ws->ref_R, ws->ref_omega, ws->ref_f, ws->ref_t, ws->ref_rc, ws->sch.dt, in->p, in->v,
            ws->R_cm, in->omega, ws->W, ws->p_target, ws->v_target, ws->omega_target, ws->input_weights, ws->u_lower,
            ws->u_upper, ws->torque_rows, &ws->tau_bound, ws->friction_rows, &ws->thrust_sum_max},
           {L.H_cm, L.g.data(), L.C_cm, L.l.data(), L.u.data(), L.l_box.data(), L.u_box.data(), nullptr, nullptr});
  // H is symmetric (column-major = row-major); C into ProxSuite's row-major buffer.
  std::memcpy(L.H.data(), L.H_cm, sizeof(double) * static_cast<std::size_t>(n) * n);
  for (int j = 0; j < n; ++j)
    for (int i = 0; i < n_in; ++i) L.C(i, j) = L.C_cm[i + n_in * j];
  if (!(all_finite(L.H.data(), n * n) && all_finite(L.g.data(), n) && all_finite(L.C.data(), n * n_in)))
    return MPC_STATUS_NON_FINITE;
  const pq::dense::MatRef<double> H_ref(L.H), C_ref(L.C);
  const pq::dense::VecRef<double> g_ref(L.g), l_ref(L.l), u_ref(L.u), lb_ref(L.l_box), ub_ref(L.u_box);
  int status;
  try {
    if (!L.initialized) {
      L.qp.init(H_ref, g_ref, proxsuite::nullopt, proxsuite::nullopt, C_ref, l_ref, u_ref, lb_ref, ub_ref);
      L.initialized = true;
    } else {
      L.qp.update(H_ref, g_ref, proxsuite::nullopt, proxsuite::nullopt, C_ref, l_ref, u_ref, lb_ref, ub_ref,
                  MPC_UPDATE_PRECONDITIONER != 0);
    }
    L.qp.solve();
    L.solved_once();
    status = proxsuite_status(L.qp.results.info.status);
    *iterations = static_cast<int>(L.qp.results.info.iter);
    if (status != MPC_STATUS_SOLVED && MPC_WARM_START) {
      // One cold retry from a fresh solver state (convex.py: a new QP object).
      L.allocate();
      L.qp.init(H_ref, g_ref, proxsuite::nullopt, proxsuite::nullopt, C_ref, l_ref, u_ref, lb_ref, ub_ref);
      L.initialized = true;
      L.qp.solve();
      L.solved_once();
      status = proxsuite_status(L.qp.results.info.status);
      *iterations += static_cast<int>(L.qp.results.info.iter);
    }
  } catch (...) {
    *iterations = 0;  // convex.py: RuntimeError -> SolveResult(None, ERROR, 0, ..., nan)
    return MPC_STATUS_ERROR;
  }
  for (int i = 0; i < n; ++i) L.x[i] = L.scale[i] * L.qp.results.x(i);
  *objective = L.qp.results.info.objValue;
  if (!all_finite(L.x, n)) status = MPC_STATUS_NON_FINITE;
  if (status != MPC_STATUS_SOLVED) return status;
  plan.t_solve = t;
  plan.N = L.N;
  for (int k = 0; k <= L.N; ++k) plan.t_nodes[k] = ws->sch.t_nodes[k];
  for (int k = 0; k < L.N; ++k) {
    plan.stance[k] = ws->sch.stance[k];
    for (int i = 0; i < 6; ++i) plan.u[k][i] = 0.0;
  }
  for (int v = 0; v < n; ++v) plan.u[L.var_full[v] / 6][L.var_full[v] % 6] = L.x[v];
  return status;
}

void zero_outputs(mpc_outputs_t* out) { std::memset(out, 0, sizeof(*out)); }

// _finish: the commanded quantities and the counters.
void finish(mpc_workspace* ws, mpc_outputs_t* out, const double* tau, const double* thrusts, const double* f_c,
            const double* tau_des, Clock::time_point start) {
  for (int i = 0; i < 3; ++i) {
    out->tau_m[i] = tau[i];
    out->thrusts[i] = thrusts[i];
    out->f_c_cmd[i] = f_c[i];
    out->tau_des[i] = tau_des[i];
    out->thrust_cmd[i] = thrusts[i];
  }
  out->fallbacks_total = static_cast<int>(ws->fallbacks);
  out->late_solutions_total = static_cast<int>(ws->late);
  out->failed_solves_total = static_cast<int>(ws->failed);
  out->solves_total = static_cast<int>(ws->solves);
  out->wall_compute_time_us = elapsed_us(start);
}

// _collect: take the running solve's outcome if it is ready at t; true when it cannot be used.
bool collect(mpc_workspace* ws, double t, mpc_outputs_t* out) {
  if (!ws->pending || t < ws->pending_t_ready - 1e-12) return false;
  ws->pending = false;
  ws->last_attempt_failed = !ws->pending_ok;
  if (ws->pending_late) {
    ++ws->late;
    out->late_solution = 1;
    return true;
  }
  if (!ws->pending_ok) return true;
  ws->plan = ws->pending_plan;
  ws->has_plan = true;
  out->plan_arrived = 1;
  return false;
}

void start_solve(mpc_workspace* ws, const mpc_inputs_t* in, int phase, double t, mpc_outputs_t* out) {
  const Clock::time_point wall_start = Clock::now();
  build(ws, in, phase);
  const double build_us = elapsed_us(wall_start);
  const Schedule& s = ws->sch;
  ws->has_last_problem = true;
  ws->last_horizon_s = s.t_nodes[s.N];
  int n_stance = 0;
  for (int k = 0; k < s.N; ++k) n_stance += s.stance[k];
  ws->last_n_stance = n_stance;
  ws->last_time_to_phase_end = s.seg[0].t_end;
  ws->last_apex_height = s.n_apex ? s.apex_heights[0] : NAN;
  const Clock::time_point solver_start = Clock::now();
  int iterations = 0;
  double objective = NAN;
  const int status = solve(ws, in, phase, t, ws->pending_plan, &iterations, &objective);
  const double solver_us = elapsed_us(solver_start);
  const double solve_us = elapsed_us(wall_start);
  const double latency = in->solve_latency_s >= 0.0 ? in->solve_latency_s : solve_us * 1e-6;
  const double deadline = MPC_SOLVE_DEADLINE_S;
  ++ws->solves;
  ws->next_solve_time = t + MPC_SOLVE_PERIOD;
  const bool ok = status == MPC_STATUS_SOLVED;
  if (!ok) ++ws->failed;
  const bool late = latency > deadline;
  ws->pending = true;
  ws->pending_ok = ok;
  ws->pending_late = late;
  ws->pending_t_ready = t + (late ? deadline : latency);
  out->solved_this_tick = 1;
  out->solve_latency_s = latency;
  out->wall_solve_time_us = solve_us;
  out->wall_build_time_us = build_us;
  out->wall_solver_time_us = solver_us;
  out->solver_iterations = iterations;
  out->solver_status = status;
  out->objective = objective;
  out->solver_failed = !ok;
  out->horizon_s = ws->last_horizon_s;
  out->n_stance_steps = ws->last_n_stance;
  out->time_to_phase_end_s = ws->last_time_to_phase_end;
  out->predicted_apex_height = ws->last_apex_height;
}

int step(const mpc_inputs_t* in, mpc_outputs_t* out, mpc_workspace* ws) {
  const Clock::time_point tick_start = Clock::now();
  const double t = in->t;
  zero_outputs(out);
  static const double zeros[3] = {0.0, 0.0, 0.0};
  if (!estimate_is_finite(in) || !std::isfinite(t)) {
    ++ws->fallbacks;
    const double thrusts[3] = {MPC_T_BASE_PER_ROTOR, MPC_T_BASE_PER_ROTOR, MPC_T_BASE_PER_ROTOR};
    out->phase = ws->phase;
    out->fallback = 1;
    out->solver_status = MPC_STATUS_HELD;
    finish(ws, out, zeros, thrusts, zeros, zeros, tick_start);
    return MPC_OK;
  }
  ws->load_R(in->R);
  ws->call(hfa_leg_state, {in->q, ws->R_cm}, {ws->p_foot, ws->J, &ws->leg_length, ws->r_c, &ws->z_above_foot});
  // PhaseMachine.update
  if (!std::isfinite(ws->leg_length)) return MPC_ERROR_LEG_LENGTH;
  if (ws->has_t_last && t < ws->t_last) return MPC_ERROR_TIME_DECREASED;
  const double previous = static_cast<double>(ws->phase);
  double next_phase, touchdown, liftoff;
  ws->call(hfa_phase_transition, {&previous, &ws->leg_length}, {&next_phase, &touchdown, &liftoff});
  const int phase = next_phase >= 0.5 ? MPC_PHASE_STANCE : MPC_PHASE_FLIGHT;
  if (!ws->has_t_entered || phase != ws->phase) {
    ws->t_entered = t;
    ws->has_t_entered = true;
  }
  ws->phase = phase;
  ws->t_last = t;
  ws->has_t_last = true;

  if (phase == MPC_PHASE_STANCE) ws->ground_height = in->p[2] - ws->z_above_foot;
  const bool phase_changed = ws->has_last_phase && phase != ws->last_phase;
  ws->last_phase = phase;
  ws->has_last_phase = true;
  bool fallback = collect(ws, t, out);
  const bool mismatch = ws->has_plan && (ws->plan.stance[ws->plan.index_at(t)] != 0) != (phase == MPC_PHASE_STANCE);
  const bool due = t >= ws->next_solve_time - 1e-9 || (phase_changed && MPC_SOLVE_ON_PHASE_CHANGE) ||
                   (mismatch && !ws->last_attempt_failed);
  out->solver_status = MPC_STATUS_HELD;
  ws->solve_wanted = ws->solve_wanted || due;
  if (ws->solve_wanted && !ws->pending) {
    ws->solve_wanted = false;
    start_solve(ws, in, phase, t, out);
    fallback = collect(ws, t, out) || fallback;
  } else if (ws->has_last_problem) {
    out->horizon_s = ws->last_horizon_s;
    out->n_stance_steps = ws->last_n_stance;
    out->time_to_phase_end_s = ws->last_time_to_phase_end;
    out->predicted_apex_height = ws->last_apex_height;
  }
  out->solve_pending = ws->pending;
  const bool plan_matches = ws->has_plan && (ws->plan.stance[ws->plan.index_at(t)] != 0) == (phase == MPC_PHASE_STANCE);
  double u[6];
  if (ws->has_plan && (plan_matches || phase == MPC_PHASE_FLIGHT)) {
    const int k = ws->plan.index_at(t);
    for (int i = 0; i < 6; ++i) u[i] = ws->plan.u[k][i];
    out->plan_age_s = t - ws->plan.t_solve;
  } else {
    // _safe_inputs: the HFA vertical law straight up in stance, T_base / 3 per rotor.
    for (int i = 0; i < 6; ++i) u[i] = i < 3 ? 0.0 : MPC_T_BASE_PER_ROTOR;
    if (phase == MPC_PHASE_STANCE) {
      const double h_des = h_des_of(in);
      double f[4];
      ws->call(hfa_vertical_force, {&ws->z_above_foot, &in->v[2], &h_des}, {&f[0], &f[1], &f[2], &f[3]});
      u[2] = f[0];
    }
    fallback = true;
    out->plan_age_s = NAN;
  }
  if (fallback) ++ws->fallbacks;
  double f_c[3], tau[3];
  bool saturated = false;
  if (phase == MPC_PHASE_STANCE) {
    for (int i = 0; i < 3; ++i) f_c[i] = u[i];
    double b[3];
    matTvec3(in->R, f_c, b);  // R^T f_c
    for (int i = 0; i < 3; ++i) {
      // -J^T b: J column-major, (J^T)_{ij} = J_{ji} = J[j + 3 i]
      tau[i] = -ws->J[3 * i] * b[0] + -ws->J[1 + 3 * i] * b[1] + -ws->J[2 + 3 * i] * b[2];
    }
    double largest = std::fabs(tau[0]);
    for (int i = 1; i < 3; ++i) {
      const double a = std::fabs(tau[i]);
      if (a > largest || std::isnan(a)) largest = a;
    }
    const double excess = largest / MPC_TAU_MAX;
    saturated = excess > 1.0 + 1e-6;
    if (excess > 1.0) {
      for (int i = 0; i < 3; ++i) {
        f_c[i] /= excess;
        tau[i] /= excess;
      }
    }
  } else {
    for (int i = 0; i < 3; ++i) f_c[i] = 0.0;
    double r_td_xy[2], r_td_xy_clipped[2], p_paper[3], p_td[3], shrink, q_des[3], reach;
    ws->call(hfa_foot_target, {in->v, in->v_xy_des, ws->R_cm}, {r_td_xy, r_td_xy_clipped, p_paper, p_td, &shrink, q_des, &reach});
    ws->call(hfa_flight_joint_pd, {q_des, in->q, in->qd}, {tau});
  }
  double thrusts[3];
  for (int i = 0; i < 3; ++i) thrusts[i] = np_clip(u[3 + i], 0.0, MPC_T_MAX_ROTOR);
  // tau_des = r_c x f_c + (R M_body) thrusts
  const double* r = ws->r_c;
  const double cross[3] = {r[1] * f_c[2] - r[2] * f_c[1], r[2] * f_c[0] - r[0] * f_c[2], r[0] * f_c[1] - r[1] * f_c[0]};
  static const double M[9] = MPC_MOMENT_MAP_BODY;  // row-major
  double RM[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) RM[3 * i + j] = in->R[3 * i] * M[j] + in->R[3 * i + 1] * M[3 + j] + in->R[3 * i + 2] * M[6 + j];
  double moment[3];
  matvec3(RM, thrusts, moment);
  const double tau_des[3] = {cross[0] + moment[0], cross[1] + moment[1], cross[2] + moment[2]};
  out->phase = phase;
  out->fallback = fallback;
  out->torque_saturated = saturated;
  out->ground_height = ws->ground_height;
  finish(ws, out, tau, thrusts, f_c, tau_des, tick_start);
  return MPC_OK;
}

void reset_workspace(mpc_workspace* ws, const mpc_inputs_t* in) {
  reset_counters(ws);
  for (Layout* L : ws->layouts) L->allocate();
  ws->ground_height = MPC_INITIAL_GROUND_HEIGHT;
  if (in != nullptr && estimate_is_finite(in)) {
    ws->load_R(in->R);
    ws->call(hfa_leg_state, {in->q, ws->R_cm}, {ws->p_foot, ws->J, &ws->leg_length, ws->r_c, &ws->z_above_foot});
    if (!std::isfinite(ws->leg_length)) {
      fsm_reset(ws, MPC_PHASE_FLIGHT);
      return;
    }
    fsm_reset(ws, ws->leg_length <= MPC_L0 - MPC_DELTA_TD ? MPC_PHASE_STANCE : MPC_PHASE_FLIGHT);
    if (ws->phase == MPC_PHASE_STANCE) ws->ground_height = in->p[2] - ws->z_above_foot;
  } else {
    fsm_reset(ws, MPC_PHASE_FLIGHT);
  }
}

bool dense_in(const casadi_int* sp, casadi_int rows, casadi_int cols) {
  if (sp == nullptr || sp[0] != rows || sp[1] != cols) return false;
  return sp[2] == 1 || sp[2 + cols] == rows * cols;
}

bool generated_code_matches() {
  const int Ns = MPC_N_STANCE_LAYOUT, Nf = MPC_N_FLIGHT_LAYOUT;
  return dense_in(mpc_qp_data_stance_sparsity_out(0), MPC_NVAR_STANCE, MPC_NVAR_STANCE) &&
         dense_in(mpc_qp_data_stance_sparsity_out(2), MPC_NIN_STANCE, MPC_NVAR_STANCE) &&
         dense_in(mpc_qp_data_flight_sparsity_out(0), MPC_NVAR_FLIGHT, MPC_NVAR_FLIGHT) &&
         dense_in(mpc_qp_data_flight_sparsity_out(2), MPC_NIN_FLIGHT, MPC_NVAR_FLIGHT) &&
         dense_in(mpc_qp_data_stance_sparsity_in(0), 3, Ns + 1) && dense_in(mpc_qp_data_flight_sparsity_in(0), 3, Nf + 1) &&
         dense_in(mpc_qp_data_stance_sparsity_in(21), kSides, 3) && dense_in(mpc_leg_jacobians_stance_sparsity_out(0), 3, 3 * Ns) &&
         dense_in(mpc_leg_jacobians_flight_sparsity_out(0), 3, 3 * Nf) && dense_in(mpc_stance_template_sparsity_out(0), 1, kM) &&
         mpc_qp_data_stance_n_in() == 23 && mpc_qp_data_stance_n_out() == 9 && hfa_foot_target_n_out() == 7 &&
         hfa_leg_state_n_out() == 5 && Ns <= kNMax && Nf <= kNMax;
}

}  // namespace

MPC_API int mpc_init(mpc_workspace_t** workspace) {
  if (workspace == nullptr) return MPC_ERROR_NULL;
  *workspace = nullptr;
  if (!generated_code_matches()) return MPC_ERROR_GENERATED_CODE;
  mpc_workspace* ws = nullptr;
  try {
    ws = new mpc_workspace();
    for (int k = 0; k < kM; ++k) ws->t_template[k] = static_cast<double>(k) * MPC_TEMPLATE_DT;
    const double rows[kSides * 3] = MPC_FRICTION_ROWS;  // row-major (sides x 3)
    for (int i = 0; i < kSides; ++i)
      for (int j = 0; j < 3; ++j) ws->friction_rows[i + kSides * j] = rows[3 * i + j];
    const int stance_layout[MPC_N_STANCE_LAYOUT] = MPC_STANCE_LAYOUT;
    const int flight_layout[MPC_N_FLIGHT_LAYOUT] = MPC_FLIGHT_LAYOUT;
    ws->layouts[MPC_PHASE_FLIGHT] = new Layout(MPC_N_FLIGHT_LAYOUT, flight_layout, mpc_qp_data_flight, mpc_leg_jacobians_flight,
                                               MPC_NVAR_FLIGHT, MPC_NIN_FLIGHT);
    ws->layouts[MPC_PHASE_STANCE] = new Layout(MPC_N_STANCE_LAYOUT, stance_layout, mpc_qp_data_stance, mpc_leg_jacobians_stance,
                                               MPC_NVAR_STANCE, MPC_NIN_STANCE);
    for (Layout* L : ws->layouts) {
      L->H_cm = new double[static_cast<std::size_t>(L->n) * L->n];
      L->C_cm = new double[static_cast<std::size_t>(L->n_in) * L->n + 1];
    }
    casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
    for (const Generated& g : kFunctions) {
      casadi_int a = 0, r = 0, i = 0, w = 0;
      if (g.work(&a, &r, &i, &w) != 0) {
        delete ws;
        return MPC_ERROR_GENERATED_CODE;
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
    if (hfa_arena_create(&ws->arena, MPC_ARENA_BYTES) != 0) {
      delete ws;
      return MPC_ERROR_ALLOCATION;
    }
    hfa_arena_activate(hfa_arena_activate(nullptr));
  } catch (const std::bad_alloc&) {
    delete ws;
    return MPC_ERROR_ALLOCATION;
  } catch (...) {
    delete ws;
    return MPC_ERROR_EXCEPTION;
  }
  *workspace = ws;
  return MPC_OK;
}

MPC_API int mpc_reset(mpc_workspace_t* workspace, const mpc_inputs_t* inputs) {
  if (workspace == nullptr) return MPC_ERROR_NULL;
  ArenaScope scope(&workspace->arena);
  try {
    reset_workspace(workspace, inputs);
  } catch (...) {
    return MPC_ERROR_EXCEPTION;
  }
  return MPC_OK;
}

MPC_API int mpc_step(const mpc_inputs_t* inputs, mpc_outputs_t* outputs, mpc_workspace_t* workspace) {
  if (workspace == nullptr || inputs == nullptr || outputs == nullptr) return MPC_ERROR_NULL;
  ArenaScope scope(&workspace->arena);
  const long before = workspace->arena.fallbacks;
  int rc;
  try {
    rc = step(inputs, outputs, workspace);
  } catch (...) {
    rc = MPC_ERROR_EXCEPTION;
  }
  outputs->heap_allocations = static_cast<int>(workspace->arena.fallbacks - before);
  return rc;
}

MPC_API int mpc_memory_stats(const mpc_workspace_t* workspace, mpc_memory_stats_t* stats) {
  if (workspace == nullptr || stats == nullptr) return MPC_ERROR_NULL;
  stats->arena_capacity_bytes = static_cast<long long>(workspace->arena.size);
  stats->arena_high_water_bytes = static_cast<long long>(workspace->arena.high_water);
  stats->arena_in_use_bytes = static_cast<long long>(workspace->arena.top);
  stats->heap_fallbacks = workspace->arena.fallbacks;
  return MPC_OK;
}

MPC_API int mpc_qp_size(int layout, int* n, int* n_in) {
  if (layout != 0 && layout != 1) return MPC_ERROR_NULL;
  if (n != nullptr) *n = layout ? MPC_NVAR_STANCE : MPC_NVAR_FLIGHT;
  if (n_in != nullptr) *n_in = layout ? MPC_NIN_STANCE : MPC_NIN_FLIGHT;
  return MPC_OK;
}

MPC_API int mpc_last_qp(const mpc_workspace_t* workspace, int layout, double* H, double* g, double* C, double* l, double* u,
                        double* l_box, double* u_box, double* x) {
  if (workspace == nullptr || (layout != 0 && layout != 1)) return MPC_ERROR_NULL;
  const Layout& L = *workspace->layouts[layout];
  const std::size_t n = static_cast<std::size_t>(L.n), m = static_cast<std::size_t>(L.n_in);
  if (H != nullptr) std::memcpy(H, L.H.data(), sizeof(double) * n * n);
  if (g != nullptr) std::memcpy(g, L.g.data(), sizeof(double) * n);
  if (C != nullptr) std::memcpy(C, L.C.data(), sizeof(double) * m * n);  // row-major
  if (l != nullptr) std::memcpy(l, L.l.data(), sizeof(double) * m);
  if (u != nullptr) std::memcpy(u, L.u.data(), sizeof(double) * m);
  if (l_box != nullptr) std::memcpy(l_box, L.l_box.data(), sizeof(double) * n);
  if (u_box != nullptr) std::memcpy(u_box, L.u_box.data(), sizeof(double) * n);
  if (x != nullptr)
    for (std::size_t i = 0; i < n; ++i) x[i] = L.qp.results.x(static_cast<long>(i));
  return MPC_OK;
}

MPC_API void mpc_free(mpc_workspace_t* workspace) { delete workspace; }
MPC_API const char* mpc_fingerprint(void) { return MPC_FINGERPRINT; }
MPC_API int mpc_abi_version(void) { return MPC_ABI_VERSION; }
MPC_API int mpc_sizeof_inputs(void) { return static_cast<int>(sizeof(mpc_inputs_t)); }
MPC_API int mpc_sizeof_outputs(void) { return static_cast<int>(sizeof(mpc_outputs_t)); }
