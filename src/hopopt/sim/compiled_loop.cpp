// compiled_loop.cpp -- the SRB plant's sampled-data loop with the onboard HFA twin, whole ticks in C++.
//
// Built and driven by hopopt/sim/compiled_loop.py (read its docstring first).
// Nothing here re-derives a model: the plant's step of every contact mode,
// its contact kinematics and the sensors' measurement are the very CasADi
// Functions the Python engine evaluates (the shared libraries
// hopopt.compiled builds for them, called through their function pointers),
// the controller is the onboard twin's hfa_step (its library and workspace,
// also by pointer), and every number of the model (tolerances, sub-step
// lengths, event tables, terrain, limits) comes from the Python objects
// through cl_config_t. What is written here is the control flow that is
// numpy / Python today, mirrored line by line; each function names the
// Python function it mirrors. The small linear algebra numpy does with BLAS
// and LAPACK (dot, matmul, linalg.solve) goes through numpy_linalg.hpp, which
// calls the very BLAS / LAPACK numpy is linked with, with numpy's arguments:
// the loop then computes the Python engine's numbers bit for bit.
//
// Sections: terrain (contact.py), plant step and resets (plant.py), plastic
// impact (contact.py), integrator (integrator.py), sensing (sensing.py), fall
// detector (loop.py), disturbances and faults, one tick (loop.py simulate),
// the C API.
//
// Memory: everything is allocated in cl_create (std::vector sized once, the
// impact grid a member); cl_start / cl_run allocate nothing (the block
// buffers are the caller's).

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "hfa_runtime.hpp"
#include "numpy_linalg.hpp"

#define CL_API extern "C" __attribute__((visibility("default")))

namespace {

typedef long long casadi_int;
typedef int (*CasadiFn)(const double** arg, double** res, casadi_int* iw, double* w, int mem);
typedef int (*CasadiWork)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
typedef int (*HfaStep)(const hfa_inputs_t*, hfa_outputs_t*, hfa_workspace_t*);

constexpr int NX = 27, NU = 18, NAUX = 10;
constexpr int PATCH_PARAMS = 19, NOISE_K = 4;
constexpr int NC = 19 + PATCH_PARAMS;
constexpr int NZ = NX + NU + NC + 1;  // the step Functions' input (x, u, c, h)
constexpr int N_MODES = 5;
constexpr int FLIGHT = 0, RIGID_STICK = 1, RIGID_SLIP = 2, COMPLIANT_STICK = 3, COMPLIANT_SLIP = 4;
constexpr int MAX_PATCHES = 16;
constexpr int MAX_PUSHES = 32;
constexpr int MAX_FAULTS = 32;
constexpr int MAX_EVENTS = 2 + MAX_PATCHES;  // events of one (mode, patch)
// Event names (hopopt/sim/compiled_loop.py EVENT_NAMES): fixed ones, then per patch.
constexpr int EV_TOUCHDOWN = 0, EV_LIFTOFF = 1, EV_SLIP = 2, EV_STICK = 3, EV_ZENO = 4, EV_PATCH0 = 5;
constexpr int EV_D = 12, EV_I = 8 + MAX_EVENTS;  // event record: doubles, ints

}  // namespace

extern "C" {

// Mirrors CompiledLoopConfig in compiled_loop.py (field for field).
typedef struct cl_config {
  void* step_fn[N_MODES];
  void* step_work[N_MODES];
  void* kin_fn;
  void* kin_work;
  void* meas_fn;  // null: ideal sensing
  void* meas_work;
  void* hfa_step;
  void* hfa_workspace;
  void* blas_ddot;  // numpy's cblas_ddot, cblas_dgemv, cblas_dgemm, dgesv (64-bit ints), or null
  void* blas_dgemv;
  void* blas_dgemm;
  void* lapack_dgesv;
  int64_t n_patches;
  double terrain_params[MAX_PATCHES * PATCH_PARAMS];
  double patch_law[MAX_PATCHES * 5];   // rigid flag, mu, stiffness, damping, exponent
  double patch_rect[MAX_PATCHES * 4];  // x0, x1, y0, y1
  int64_t patch_bounded[MAX_PATCHES];
  double max_step[N_MODES * MAX_PATCHES];  // s, plant.max_step per (mode, patch)
  int64_t mode_rank[N_MODES];
  // Event tables per (mode, patch): count, then (name id, guard index, tol, arm_tol).
  int64_t n_events[N_MODES * MAX_PATCHES];
  int64_t event_name[N_MODES * MAX_PATCHES * MAX_EVENTS];
  int64_t event_index[N_MODES * MAX_PATCHES * MAX_EVENTS];
  double event_tol[N_MODES * MAX_PATCHES * MAX_EVENTS];
  double event_arm_tol[N_MODES * MAX_PATCHES * MAX_EVENTS];
  double slip_regularization;
  // integrator settings
  double time_tol;
  int64_t max_cascade;
  double zeno_window;
  int64_t zeno_max_events;
  int64_t max_root_iterations;
  // loop
  double period;
  int64_t n_ticks;
  int64_t stop_on_fall;
  // actuators
  double tau_max, t_max, T_max;
  int64_t propellers_enabled;
  // sensing
  int64_t kinematic_estimator;
  int64_t latency_enabled;
  double latency_mu, latency_sigma, latency_cap;
  double l0, l_td;  // l0 and l0 - delta_td
  double g[3], half_g[3];
  double attitude_bias[3], gyro_bias[3];
  // compute latency (modeled)
  int64_t tick_lognormal;
  double tick_fixed_s, tick_scale_s, tick_sigma;
  // wind
  int64_t has_wind, has_gusts;
  double wind_mean[3];
  double gust_a, gust_b, drag_coefficient;
  // pushes (DisturbanceModel.pushes: sorted by start): start, end (s), force (N, W), point (m, B)
  int64_t n_pushes;
  double push_start[MAX_PUSHES], push_end[MAX_PUSHES], push_force[3 * MAX_PUSHES], push_point[3 * MAX_PUSHES];
  // faults (FaultModel): stuck rotors (start, end (inf: none), rotor 1-3), latency spikes (start, end, delay s)
  int64_t n_rotor_faults;
  double rotor_start[MAX_FAULTS], rotor_end[MAX_FAULTS];
  int64_t rotor_index[MAX_FAULTS];
  int64_t n_latency_spikes;
  double spike_start[MAX_FAULTS], spike_end[MAX_FAULTS], spike_delay[MAX_FAULTS];
  // sensor faults: encoder freeze / dropout (start, end, dropout flag, joint bitmask), IMU spikes (start, end, omega, attitude)
  int64_t n_encoder_faults;
  double encoder_start[MAX_FAULTS], encoder_end[MAX_FAULTS];
  int64_t encoder_dropout[MAX_FAULTS], encoder_joints[MAX_FAULTS];
  int64_t n_imu_faults;
  double imu_start[MAX_FAULTS], imu_end[MAX_FAULTS], imu_omega[3 * MAX_FAULTS], imu_attitude[3 * MAX_FAULTS];
  // fall detector
  double body_points[21];
  double fall_angle;
  // command
  double h_des_hfa;  // 0: the parameter default
  double h_des_log;  // NaN when the schedule has none
  int64_t profile;   // 1: time the parts of a tick (benchmarks; costs a few clock reads per sub-step)
} cl_config_t;

// One call's block (rows row0..row1 of the caller's arrays).
typedef struct cl_block {
  int64_t row0, row1;
  const double* noise_sensors;  // rows x 12 (null: ideal sensing)
  const double* noise_latency;  // rows (null: no link latency)
  const double* noise_compute;  // rows (null: fixed compute latency)
  const double* noise_wind;     // rows x 3 (null: no gusts)
  const double* v_des;          // rows x 2, m/s
  double* t;
  double* x;    // rows x 27
  double* aux;  // rows x 10
  double* est;  // rows x 24
  double* cmd;  // rows x 3
  double* act;  // rows x 12
  double* misc; // rows x 10
  int8_t* mode;
  int16_t* patch;
  int8_t* est_contact;
  hfa_outputs_t* hfa_out;  // rows
  double* ev_d;   // event capacity x EV_D
  int64_t* ev_i;  // event capacity x EV_I
  double* ev_t;
  int64_t ev_capacity;
  int64_t ev_reserve;  // stop the call before a tick when fewer slots than this are left
} cl_block_t;

// What Python reads back (mirrors CompiledLoopStatus).
typedef struct cl_status {
  int64_t tick;        // ticks done (whole)
  int64_t row;         // next row of the block
  int64_t n_events;    // events written into the block's event buffer by this call
  int64_t stopped;     // 1: fell (and stop_on_fall) or a fatal error
  int64_t fell;
  int64_t fall_code;   // 1 attitude, 2 body point on the ground, 3 non-finite state, 4 leg workspace
  int64_t fall_point;
  double fall_time, fall_roll, fall_pitch;
  int64_t error;       // 0; 1 hfa_step API error (hfa_rc); 2 non-finite actuation; 3 event buffer overflow; 4 casadi error
  int64_t hfa_rc;
  int64_t late_ticks;
  int64_t n_steps, n_root_evaluations, n_zeno;
  int64_t first_fault_tick;  // -1: none
  int64_t first_fault_code;
  int64_t hfa_t_last_valid;
  double hfa_t_last;
  double bad_actuation[6];
  // estimator state (Estimator's fields, after the last tick)
  int64_t est_stance;
  double est_anchor_t, est_t_last;
  double est_anchor_p[3], est_anchor_v[3], est_p[3];
  double wind_gust[3], wind_velocity[3];
  // profile (s, accumulated over the run when config.profile): plant Functions, whole advance, estimator, hfa_step, cl_run
  double prof_plant_s, prof_advance_s, prof_estimator_s, prof_hfa_s, prof_run_s;
  double prof_plant_advance_s;  // the part of prof_plant_s spent inside the integrator (the rest: plant.check)
} cl_status_t;

}  // extern "C"

namespace {

struct Casadi {
  CasadiFn fn = nullptr;
  std::vector<const double*> arg;
  std::vector<double*> res;
  std::vector<casadi_int> iw;
  std::vector<double> w;
  bool init(void* f, void* work) {
    fn = reinterpret_cast<CasadiFn>(f);
    casadi_int n_arg = 0, n_res = 0, n_iw = 0, n_w = 0;
    if (!fn || !work || reinterpret_cast<CasadiWork>(work)(&n_arg, &n_res, &n_iw, &n_w)) return false;
    arg.assign(n_arg > 1 ? n_arg : 1, nullptr);
    res.assign(n_res > 1 ? n_res : 1, nullptr);
    iw.assign(n_iw > 0 ? n_iw : 1, 0);
    w.assign(n_w > 0 ? n_w : 1, 0.0);
    return true;
  }
  int operator()(const double* in, double* out) {
    arg[0] = in;
    res[0] = out;
    return fn(arg.data(), res.data(), iw.data(), w.data(), 0);
  }
};

// Python's min(a, b) / max(a, b) of floats: the first unless the second is strictly smaller / larger (signed zeros
// and NaNs as in Python, unlike fmin / fmax).
double py_min(double a, double b) { return b < a ? b : a; }
double py_max(double a, double b) { return b > a ? b : a; }

struct Frame {
  bool valid = false;
  double anchor[3], normal[3], t1[3], t2[3];
  int patch = 0;
};

struct Event {
  int name, index;
  double tol, arm_tol;
};

class Loop {
 public:
  cl_config_t c;
  Casadi step_fn[N_MODES], kin, meas;
  HfaStep hfa = nullptr;
  hfa_workspace_t* hfa_ws = nullptr;
  // Hybrid state (HybridState)
  double x[NX];
  int mode = FLIGHT, patch = 0;
  Frame frame;
  double s_ref[3] = {0, 0, 0};
  // Plant workspace
  double z[NZ];
  double res[NX + 2 + NAUX];
  double guards[MAX_EVENTS];
  double kin_out[43];
  double meas_in[36], meas_out[23];
  // Integrator (HybridIntegrator)
  Event events[MAX_EVENTS];
  int n_events = 0;
  bool armed[MAX_EVENTS];
  bool key_valid = false;
  int key_mode = -1, key_patch = -1;
  double g[MAX_EVENTS];
  double aux_[NAUX], last_aux[NAUX], start_aux[NAUX];
  bool valid = false;
  std::vector<char> suppressed;
  int cascade = 0;
  double cascade_t = -INFINITY;
  int cascade_min_rank = 0;
  int zeno_target = -1;
  std::vector<double> recent_t;
  std::vector<int> recent_name;
  int recent_start = 0, recent_count = 0;
  std::vector<int> count_scratch;
  // Estimator
  bool stance = false;
  double anchor_t = 0, t_last = 0, anchor_p[3], anchor_v[3], p_est_prev[3];
  // Loop
  double u_prev[NU], u_new[NU];
  double applied_tau[3] = {0, 0, 0}, applied_thrust[3] = {0, 0, 0};
  double gust[3] = {0, 0, 0}, wind_velocity[3] = {0, 0, 0};
  double ground_x = INFINITY, ground_y = INFINITY, ground = 0;
  hfa_inputs_t hin;
  cl_status_t st;
  const cl_block_t* blk = nullptr;
  bool casadi_error = false;

  bool init(const cl_config_t& config) {
    c = config;
    if (c.n_patches < 1 || c.n_patches > MAX_PATCHES) return false;
    for (int m = 0; m < N_MODES; ++m)
      if (!step_fn[m].init(c.step_fn[m], c.step_work[m])) return false;
    if (!kin.init(c.kin_fn, c.kin_work)) return false;
    if (c.kinematic_estimator && !meas.init(c.meas_fn, c.meas_work)) return false;
    set_numpy_blas(c.blas_ddot, c.blas_dgemv, c.blas_dgemm, c.lapack_dgesv);
    hfa = reinterpret_cast<HfaStep>(c.hfa_step);
    hfa_ws = reinterpret_cast<hfa_workspace_t*>(c.hfa_workspace);
    if (!hfa || !hfa_ws) return false;
    suppressed.assign(EV_PATCH0 + 2 * c.n_patches, 0);
    count_scratch.assign(EV_PATCH0 + 2 * c.n_patches, 0);
    recent_t.assign(c.zeno_max_events + 2, 0.0);
    recent_name.assign(c.zeno_max_events + 2, 0);
    std::memset(&st, 0, sizeof st);
    st.first_fault_tick = -1;
    std::memset(z, 0, sizeof z);
    std::memset(u_prev, 0, sizeof u_prev);
    std::memset(u_new, 0, sizeof u_new);
    for (int i = 0; i < 3; ++i) {
      meas_in[30 + i] = c.attitude_bias[i];
      meas_in[33 + i] = c.gyro_bias[i];
    }
    return true;
  }

  // ---------------------------------------------------------------- terrain (contact.py)
  const double* params(int p) const { return c.terrain_params + PATCH_PARAMS * p; }
  // Terrain.patch_index
  int patch_index(double px, double py) const {
    for (int i = 0; i < c.n_patches; ++i) {
      const double* r = c.patch_rect + 4 * i;
      if (r[0] <= px && px < r[1] && r[2] <= py && py < r[3]) return i;
    }
    return (int)c.n_patches - 1;
  }
  // TerrainField.height
  double height(double px, double py, int index) const {
    const double* P = params(index);
    double sn[NOISE_K];
    for (int k = 0; k < NOISE_K; ++k) sn[k] = std::sin(P[3 + NOISE_K + k] * px + P[3 + 2 * NOISE_K + k] * py + P[3 + 3 * NOISE_K + k]);
    return P[0] + P[1] * px + P[2] * py + np_dot(P + 3, sn, NOISE_K);
  }
  // TerrainField.normal (via gradient)
  void normal(double px, double py, int index, double* n) const {
    const double* P = params(index);
    double cc[NOISE_K];
    for (int k = 0; k < NOISE_K; ++k) cc[k] = P[3 + k] * std::cos(P[3 + NOISE_K + k] * px + P[3 + 2 * NOISE_K + k] * py + P[3 + 3 * NOISE_K + k]);
    double gx = P[1] + np_dot(cc, P + 3 + NOISE_K, NOISE_K), gy = P[2] + np_dot(cc, P + 3 + 2 * NOISE_K, NOISE_K);
    n[0] = -gx;
    n[1] = -gy;
    n[2] = 1.0;
    double norm = norm3(n);
    for (int i = 0; i < 3; ++i) n[i] /= norm;
  }
  // Patch.inside_margin
  double inside_margin(int j, double px, double py) const {
    const double* r = c.patch_rect + 4 * j;
    double m = px - r[0];
    m = py_min(m, r[1] - px);
    m = py_min(m, py - r[2]);
    return py_min(m, r[3] - py);
  }
  // ContactFrame.at
  static void frame_at(const double* point, const double* normal_in, int patch_index_, Frame& f) {
    double n[3] = {normal_in[0], normal_in[1], normal_in[2]};
    double nn = norm3(n);
    for (double& v : n) v /= nn;
    double seed[3] = {1.0, 0.0, 0.0};
    if (!(std::fabs(n[0]) < 0.9)) seed[0] = 0.0, seed[1] = 1.0;
    double sn = dot3(seed, n), t1[3];
    for (int i = 0; i < 3; ++i) t1[i] = seed[i] - sn * n[i];
    double tn = norm3(t1);
    for (double& v : t1) v /= tn;
    cross3(n, t1, f.t2);
    for (int i = 0; i < 3; ++i) f.anchor[i] = point[i], f.normal[i] = n[i], f.t1[i] = t1[i];
    f.patch = patch_index_;
    f.valid = true;
  }

  // ---------------------------------------------------------------- plant (plant.py SRBPlant)
  // SRBPlant._fill_contact + step: x, u, c, h into z; the mode's Function; guards (with the patch margins in flight).
  const double* step(const double* u, double h, int* n_guards) {
    std::memcpy(z, x, sizeof x);
    std::memcpy(z + NX, u, NU * sizeof(double));
    double* cc = z + NX + NU;
    if (frame.valid) {
      for (int i = 0; i < 3; ++i) cc[i] = frame.anchor[i], cc[3 + i] = frame.normal[i], cc[6 + i] = frame.t1[i], cc[9 + i] = frame.t2[i];
    }
    const double* law = c.patch_law + 5 * patch;
    for (int i = 0; i < 3; ++i) cc[12 + i] = (mode == RIGID_SLIP || mode == COMPLIANT_SLIP) ? s_ref[i] : 0.0;
    cc[15] = law[1];
    cc[16] = law[2];
    cc[17] = law[3];
    cc[18] = law[4];
    std::memcpy(cc + 19, params(patch), PATCH_PARAMS * sizeof(double));
    z[NZ - 1] = h;
    if (c.profile) {
      auto tic = std::chrono::steady_clock::now();
      if (step_fn[mode](z, res)) casadi_error = true;
      st.prof_plant_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - tic).count();
    } else if (step_fn[mode](z, res)) {
      casadi_error = true;
    }
    guards[0] = res[NX];
    guards[1] = res[NX + 1];
    int n = 2;
    if (mode == FLIGHT && c.n_patches > 1) {  // SRBPlant._patch_guards(aux[3:6], patch)
      double fx = res[NX + 2 + 3], fy = res[NX + 2 + 4];
      n = 1;
      if (c.patch_bounded[patch]) guards[n++] = inside_margin(patch, fx, fy);
      for (int j = 0; j < patch; ++j) guards[n++] = -inside_margin(j, fx, fy);
    }
    *n_guards = n;
    return res;
  }
  const double* step_x() const { return res; }
  const double* step_aux() const { return res + NX + 2; }
  // _ContactResets._update_slip_reference via SRBPlant.accept
  void accept_step() {
    std::memcpy(x, res, sizeof x);
    if (mode == RIGID_SLIP || mode == COMPLIANT_SLIP) {
      const double* u_foot = res + NX + 2 + 6;
      const double* n = frame.normal;
      double un = dot3(u_foot, n), u_t[3];
      for (int i = 0; i < 3; ++i) u_t[i] = u_foot[i] - un * n[i];
      double speed = norm3(u_t);
      if (speed > 10 * c.slip_regularization)
        for (int i = 0; i < 3; ++i) s_ref[i] = u_t[i] / speed;
    }
  }
  const double* kinematics() {
    if (!c.profile) {
      if (kin(x, kin_out)) casadi_error = true;
      return kin_out;
    }
    auto tic = std::chrono::steady_clock::now();
    if (kin(x, kin_out)) casadi_error = true;
    st.prof_plant_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - tic).count();
    return kin_out;
  }
  void apply_impulse(const double* MinvJt, const double* P) {  // _delassus.apply_impulse (MinvJt 9 x 3 row-major)
    double dnu[9];
    np_matvec(MinvJt, 9, 3, P, dnu);
    for (int i = 0; i < 3; ++i) x[3 + i] += dnu[i], x[15 + i] += dnu[3 + i], x[21 + i] += dnu[6 + i];
  }

  // contact.plastic_impact: writes the impulse, returns sliding; painleve flag, slip direction out.
  // The 361-point grid is evaluated as numpy does it on arrays (gemm / gemv), the bisection and the
  // final point as on 0-d arrays (gemv / dot), so every branch sees numpy's values.
  static constexpr int kGrid = 361;
  double grid_theta[kGrid], grid_cos[kGrid], grid_sin[kGrid], grid_dir[3 * kGrid], grid_WD[3 * kGrid], grid_den[kGrid];
  double grid_imp[kGrid], grid_up[3 * kGrid], grid_ut1[kGrid], grid_ut2[kGrid], grid_cross[kGrid];
  bool grid_ok[kGrid];

  bool plastic_impact(const double* W, const double* u_minus, const double* n, double mu, double* impulse, double* slip_dir,
                      bool* painleve) {
    double P[3], Pt[3];
    np_solve(W, u_minus, P, 3);
    for (double& v : P) v = -v;  // P = -np.linalg.solve(W, u_minus)
    double P_n = dot3(P, n);
    for (int i = 0; i < 3; ++i) Pt[i] = P[i] - P_n * n[i];
    *painleve = false;
    if (P_n >= 0 && norm3(Pt) <= mu * P_n) {
      std::memcpy(impulse, P, sizeof P);
      return false;
    }
    Frame f;
    double zero[3] = {0, 0, 0};
    frame_at(zero, n, 0, f);
    const double *t1 = f.t1, *t2 = f.t2;
    double u_n = dot3(u_minus, n);
    struct Sample {
      double cross, impulse_n, s[3], u_plus[3];
      bool ok;
    };
    auto sliding = [&](double theta) {  // sliding(np.array(theta)): 0-d arrays
      Sample r;
      double cs = std::cos(theta), sn = std::sin(theta), direction[3], WD[3];
      for (int i = 0; i < 3; ++i) r.s[i] = cs * t1[i] + sn * t2[i], direction[i] = n[i] - mu * r.s[i];
      matvec3(W, direction, WD);  // direction @ W.T: vector_matrix on the F-contiguous W.T, gemv(ColMajor, Trans) of W's memory
      double denominator = dot3(WD, n);
      r.impulse_n = -u_n / denominator;
      for (int i = 0; i < 3; ++i) r.u_plus[i] = u_minus[i] + r.impulse_n * WD[i];
      double ut1 = dot3(r.u_plus, t1), ut2 = dot3(r.u_plus, t2);
      r.cross = ut1 * sn - ut2 * cs;
      double along = ut1 * cs + ut2 * sn;
      r.ok = denominator > 1e-12 && r.impulse_n >= 0 && along > 0;
      return r;
    };
    // The grid: np.linspace(0, 2 pi, 361) (k * step, the last point exactly 2 pi), then sliding(grid) on arrays.
    const double step = (2 * M_PI) / 360.0;
    for (int k = 0; k < kGrid; ++k) {
      grid_theta[k] = k * step + 0.0;
      grid_cos[k] = std::cos(grid_theta[k]);
      grid_sin[k] = std::sin(grid_theta[k]);
    }
    grid_theta[kGrid - 1] = 2 * M_PI;
    grid_cos[kGrid - 1] = std::cos(grid_theta[kGrid - 1]);
    grid_sin[kGrid - 1] = std::sin(grid_theta[kGrid - 1]);
    for (int k = 0; k < kGrid; ++k)
      for (int i = 0; i < 3; ++i) grid_dir[3 * k + i] = n[i] - mu * (grid_cos[k] * t1[i] + grid_sin[k] * t2[i]);
    np_gemm(grid_dir, W, true, kGrid, 3, 3, grid_WD);  // direction @ W.T (W.T is W's memory, transposed)
    np_matvec(grid_WD, kGrid, 3, n, grid_den);
    for (int k = 0; k < kGrid; ++k) {
      grid_imp[k] = -u_n / grid_den[k];
      for (int i = 0; i < 3; ++i) grid_up[3 * k + i] = u_minus[i] + grid_imp[k] * grid_WD[3 * k + i];
    }
    np_matvec(grid_up, kGrid, 3, t1, grid_ut1);
    np_matvec(grid_up, kGrid, 3, t2, grid_ut2);
    for (int k = 0; k < kGrid; ++k) {
      grid_cross[k] = grid_ut1[k] * grid_sin[k] - grid_ut2[k] * grid_cos[k];
      double along = grid_ut1[k] * grid_cos[k] + grid_ut2[k] * grid_sin[k];
      grid_ok[k] = grid_den[k] > 1e-12 && grid_imp[k] >= 0 && along > 0;
    }
    auto sign = [](double v) { return std::isnan(v) ? NAN : (double)((v > 0) - (v < 0)); };
    auto same_sign = [](double a, double b) { return a == a && b == b && (a > 0) == (b > 0) && (a < 0) == (b < 0); };
    bool have = false;
    double best_loss = 0;
    for (int k = 0; k + 1 < kGrid; ++k) {
      double sa = sign(grid_cross[k]), sb = sign(grid_cross[k + 1]);
      if (!(grid_ok[k] && grid_ok[k + 1] && sa != sb)) continue;  // NaN != NaN, as numpy's sign comparison
      double a = grid_theta[k], b = grid_theta[k + 1], fa = grid_cross[k];
      for (int it = 0; it < 60; ++it) {
        double m = 0.5 * (a + b);
        double fm = sliding(m).cross;
        if (same_sign(fm, fa)) a = m, fa = fm;
        else b = m;
      }
      Sample r = sliding(0.5 * (a + b));
      if (!r.ok) continue;
      double imp[3], half[3], hW[3];
      for (int i = 0; i < 3; ++i) imp[i] = r.impulse_n * (n[i] - mu * r.s[i]);
      for (int i = 0; i < 3; ++i) half[i] = 0.5 * imp[i];
      np_vecmat(half, W, 3, 3, hW);  // ((0.5 * impulse) @ W) @ impulse
      double loss = -(dot3(imp, u_minus) + dot3(hW, imp));
      if (!have || loss > best_loss) {
        have = true;
        best_loss = loss;
        std::memcpy(impulse, imp, sizeof imp);
        std::memcpy(slip_dir, r.s, sizeof r.s);
      }
    }
    if (!have) {
      std::memcpy(impulse, P, sizeof P);
      *painleve = true;
      return false;
    }
    return true;
  }

  // ---------------------------------------------------------------- reset maps (_ContactResets._reset_*)
  // Each fills the event record's info (d: doubles, i: ints from i[8]) as the Python info dict (compiled_loop.py decodes).
  void reset(int name, const double* u, double* d, int64_t* info) {
    if (name == EV_TOUCHDOWN) {  // _reset_touchdown
      const double* k = kinematics();
      double foot[3] = {k[0], k[1], k[2]}, u_foot[3] = {k[3], k[4], k[5]};
      const double* law = c.patch_law + 5 * patch;
      double nrm[3];
      normal(foot[0], foot[1], patch, nrm);
      frame_at(foot, nrm, patch, frame);
      for (int i = 0; i < 3; ++i) d[i] = foot[i], d[3 + i] = u_foot[i];
      info[0] = patch;
      if (law[0] != 0.0) {
        double W[9], MinvJt[27], impulse[3] = {0, 0, 0}, slip_dir[3] = {0, 0, 0};
        std::memcpy(W, k + 6, sizeof W);
        std::memcpy(MinvJt, k + 15, sizeof MinvJt);
        bool painleve = false;
        bool sliding = plastic_impact(W, u_foot, frame.normal, law[1], impulse, slip_dir, &painleve);
        apply_impulse(MinvJt, impulse);
        for (int i = 0; i < 3; ++i) d[6 + i] = impulse[i];
        info[1] = sliding;
        info[2] = painleve;
        info[3] = 1;  // rigid
        if (sliding) {
          mode = RIGID_SLIP;
          std::memcpy(s_ref, slip_dir, sizeof s_ref);
        } else {
          mode = RIGID_STICK;
        }
      } else {
        double un = dot3(u_foot, frame.normal), u_t[3];
        for (int i = 0; i < 3; ++i) u_t[i] = u_foot[i] - un * frame.normal[i];
        double speed = norm3(u_t);
        if (speed > 1e-6) {
          mode = COMPLIANT_SLIP;
          for (int i = 0; i < 3; ++i) s_ref[i] = u_t[i] / speed;
        } else {
          mode = COMPLIANT_STICK;
        }
        info[1] = speed > 1e-6;
        info[3] = 0;
      }
    } else if (name == EV_LIFTOFF) {  // _reset_liftoff
      const double* k = kinematics();
      mode = FLIGHT;
      frame.valid = false;
      patch = patch_index(k[0], k[1]);
    } else if (name == EV_SLIP) {  // _reset_slip
      int ng;
      step(u, 0.0, &ng);
      const double* f_c = step_aux();
      const double* n = frame.normal;
      double fn = dot3(f_c, n), f_t[3];
      for (int i = 0; i < 3; ++i) f_t[i] = f_c[i] - fn * n[i], d[i] = f_c[i];
      double norm = norm3(f_t);
      for (int i = 0; i < 3; ++i) s_ref[i] = norm > 0 ? -f_t[i] / norm : frame.t1[i];
      mode = mode == RIGID_STICK ? RIGID_SLIP : COMPLIANT_SLIP;
    } else if (name == EV_STICK) {  // _reset_stick
      const double* k = kinematics();
      double foot[3] = {k[0], k[1], k[2]}, u_foot[3] = {k[3], k[4], k[5]};
      bool rigid = mode == RIGID_SLIP;
      const double* n = frame.normal;
      double diff[3] = {foot[0] - frame.anchor[0], foot[1] - frame.anchor[1], foot[2] - frame.anchor[2]};
      double off = dot3(diff, n);
      for (int i = 0; i < 3; ++i) frame.anchor[i] = foot[i] - off * n[i];
      const double* k2 = kinematics();  // W at the same state (the anchor does not enter it)
      double W[9], MinvJt[27], P[3];
      std::memcpy(W, k2 + 6, sizeof W);
      std::memcpy(MinvJt, k2 + 15, sizeof MinvJt);
      if (rigid) {  // P = -np.linalg.solve(W, u_foot)
        np_solve(W, u_foot, P, 3);
        for (double& v : P) v = -v;
      } else {  // T = tangents.T; P = -T @ np.linalg.solve(T.T @ W @ T, T.T @ u_foot)
        double tangents[6], TW[6], TWT[4], rhs[2], y[2], minus_tangents[6];
        for (int i = 0; i < 3; ++i) tangents[i] = frame.t1[i], tangents[3 + i] = frame.t2[i];
        np_gemm(tangents, W, false, 2, 3, 3, TW);    // T.T @ W (T.T is the C-contiguous tangents)
        np_gemm(TW, tangents, true, 2, 2, 3, TWT);   // (...) @ T (T: the F-contiguous view tangents.T)
        np_matvec(tangents, 2, 3, u_foot, rhs);      // T.T @ u_foot
        np_solve(TWT, rhs, y, 2);
        for (int i = 0; i < 6; ++i) minus_tangents[i] = -tangents[i];  // -T keeps T's F layout: the memory of -tangents
        np_transposed_matvec(minus_tangents, 2, 3, y, P);              // (-T) @ y
      }
      apply_impulse(MinvJt, P);
      mode = rigid ? RIGID_STICK : COMPLIANT_STICK;
      double un = dot3(u_foot, n), ut[3];
      for (int i = 0; i < 3; ++i) ut[i] = u_foot[i] - un * n[i];
      d[0] = norm3(ut);
    } else {  // _reset_patch
      const double* k = kinematics();
      info[0] = patch;
      patch = patch_index(k[0], k[1]);
      info[1] = patch;
    }
  }

  // ---------------------------------------------------------------- integrator (integrator.py HybridIntegrator)
  bool suppressed_name(int name) const { return suppressed[name] != 0; }

  // HybridIntegrator._refresh
  void refresh() {
    if (key_valid && key_mode == mode && key_patch == patch) return;
    int slot = mode * MAX_PATCHES + patch;
    n_events = (int)c.n_events[slot];
    for (int i = 0; i < n_events; ++i) {
      int j = slot * MAX_EVENTS + i;
      events[i] = {(int)c.event_name[j], (int)c.event_index[j], c.event_tol[j], c.event_arm_tol[j]};
      armed[i] = false;
    }
    key_valid = true;
    key_mode = mode;
    key_patch = patch;
  }

  double overflow_d[EV_D];
  int64_t overflow_i[EV_I];
  int64_t* record(double t, int name, int mode_from, int mode_to, double** d) {
    int64_t k = st.n_events;
    if (k >= blk->ev_capacity) {  // the call stops with the error; the record goes to a scratch slot
      st.error = 3;
      *d = overflow_d;
      return overflow_i;
    }
    st.n_events = k + 1;
    blk->ev_t[k] = t;
    double* dd = blk->ev_d + EV_D * k;
    int64_t* ii = blk->ev_i + EV_I * k;
    for (int i = 0; i < EV_D; ++i) dd[i] = 0.0;
    for (int i = 0; i < EV_I; ++i) ii[i] = 0;
    ii[0] = name;
    ii[1] = mode_from;
    ii[2] = mode_to;
    *d = dd;
    return ii;
  }

  // HybridIntegrator._fire
  void fire(const double* u, double t, int name) {
    int mode_from = mode;
    valid = false;
    double* d;
    int64_t* ii = record(t, name, mode_from, mode_from, &d);
    reset(name, u, d, ii + 8);
    ii[2] = mode;
    key_valid = false;
    refresh();
    if (std::fabs(t - cascade_t) <= 1e-12) {
      cascade += 1;
    } else {
      cascade = 1;
      cascade_t = t;
      cascade_min_rank = (int)c.mode_rank[mode_from];
    }
    if (c.mode_rank[mode] < cascade_min_rank) cascade_min_rank = (int)c.mode_rank[mode];
    if (cascade > c.max_cascade && zeno_target < 0) zeno_target = cascade_min_rank;
    // _recent: append, drop those older than the window, a burst when more than zeno_max_events remain.
    int cap = (int)recent_t.size();
    int pos = (recent_start + recent_count) % cap;
    recent_t[pos] = t;
    recent_name[pos] = name;
    recent_count += 1;
    while (recent_count > 0 && recent_t[recent_start] < t - c.zeno_window) {
      recent_start = (recent_start + 1) % cap;
      recent_count -= 1;
    }
    if (recent_count > c.zeno_max_events) {
      // Counter(...).most_common(1): the largest count, the first seen among equals.
      for (int& v : count_scratch) v = 0;
      int best = -1, best_count = 0;
      for (int i = 0; i < recent_count; ++i) count_scratch[recent_name[(recent_start + i) % cap]] += 1;
      for (int i = 0; i < recent_count; ++i) {
        int nm = recent_name[(recent_start + i) % cap];
        if (count_scratch[nm] > best_count) best = nm, best_count = count_scratch[nm];
      }
      suppressed[best] = 1;
      st.n_zeno += 1;
      double* dz;
      int64_t* iz = record(t, EV_ZENO, mode, mode, &dz);
      iz[8] = 0;  // burst
      iz[9] = best;
      iz[10] = best_count;
      dz[0] = c.zeno_window;
      recent_count = 0;
      recent_start = 0;
    }
  }

  // HybridIntegrator._settle
  void settle(const double* u, double t) {
    while (true) {
      refresh();
      double gl[MAX_EVENTS], al[NAUX];
      if (valid && mode == FLIGHT) {
        std::memcpy(gl, g, sizeof gl);
        std::memcpy(al, aux_, sizeof al);
      } else {
        int ng;
        step(u, 0.0, &ng);
        std::memcpy(gl, guards, sizeof gl);
        std::memcpy(al, step_aux(), sizeof al);
      }
      bool runaway = cascade > 4 * c.max_cascade;
      bool at_target = zeno_target >= 0 && c.mode_rank[mode] <= zeno_target;
      if (at_target || runaway) {
        double* dz;
        int64_t* iz = record(t, EV_ZENO, mode, mode, &dz);
        int nv = 0;
        for (int i = 0; i < n_events; ++i) {
          if (gl[events[i].index] < 0) {
            suppressed[events[i].name] = 1;
            if (nv < MAX_EVENTS) iz[11 + nv] = events[i].name;
            ++nv;
          }
        }
        st.n_zeno += 1;
        iz[8] = 1;  // cascade
        iz[9] = cascade;
        iz[10] = nv;
        zeno_target = -1;
        cascade = 0;
      }
      int immediate = -1;
      for (int i = 0; i < n_events; ++i) {
        if (suppressed_name(events[i].name)) continue;
        double gi = gl[events[i].index];
        if (gi < -events[i].tol || (armed[i] && gi < 0)) {
          immediate = i;
          break;
        }
        if (gi > events[i].arm_tol) armed[i] = true;
      }
      if (immediate < 0) {
        std::memcpy(g, gl, sizeof g);
        std::memcpy(aux_, al, sizeof aux_);
        valid = true;
        std::memcpy(last_aux, al, sizeof last_aux);
        return;
      }
      fire(u, t, events[immediate].name);
      if (st.error) return;
    }
  }

  // HybridIntegrator._locate
  double locate(const double* u, int index, double threshold, double h) {
    double tol = c.time_tol;
    double a = 0.0, fa = g[index] - threshold;
    if (fa < 0) return 0.0;
    double b = h;
    int ng;
    step(u, b, &ng);
    double fb = guards[index] - threshold;
    int side = 0;
    bool have_previous = false;
    double previous = 0.0;
    for (int it = 0; it < c.max_root_iterations; ++it) {
      if (b - a <= tol) break;
      double s = fb != fa ? (a * fb - b * fa) / (fb - fa) : 0.5 * (a + b);
      if (!(a < s && s < b)) s = 0.5 * (a + b);
      if (have_previous && std::fabs(s - previous) < 0.5 * tol) {
        s = side == 1 ? py_min(s + 0.5 * tol, 0.5 * (s + b)) : py_max(s - 0.5 * tol, 0.5 * (a + s));
      }
      previous = s;
      have_previous = true;
      step(u, s, &ng);
      double fs = guards[index] - threshold;
      st.n_root_evaluations += 1;
      if (fs < 0) {
        b = s, fb = fs;
        if (side == -1) fa *= 0.5;
        side = -1;
      } else {
        a = s, fa = fs;
        if (side == 1) fb *= 0.5;
        side = 1;
      }
    }
    return b;
  }

  // HybridIntegrator.advance
  void advance(const double* u, double t0, double t1, double* start_aux_out) {
    settle(u, t0);
    if (st.error) return;
    std::memcpy(start_aux_out, last_aux, sizeof last_aux);
    double t = t0;
    while (t1 - t > 1e-13) {
      double h = c.max_step[mode * MAX_PATCHES + patch];
      if (t + h >= t1 - 1e-12) h = t1 - t;
      int ng;
      step(u, h, &ng);
      st.n_steps += 1;
      double gl[MAX_EVENTS];
      std::memcpy(gl, guards, sizeof gl);
      int crossed[MAX_EVENTS];
      double thresholds[MAX_EVENTS];
      int n_crossed = 0;
      for (int i = 0; i < n_events; ++i) {
        if (suppressed_name(events[i].name)) continue;
        double threshold = armed[i] ? 0.0 : -events[i].tol;
        if (gl[events[i].index] < threshold) crossed[n_crossed] = i, thresholds[n_crossed++] = threshold;
      }
      if (n_crossed == 0) {
        for (int i = 0; i < n_events; ++i)
          if (!armed[i] && gl[events[i].index] > events[i].arm_tol) armed[i] = true;
        std::memcpy(g, gl, sizeof g);
        std::memcpy(aux_, step_aux(), sizeof aux_);
        accept_step();
        valid = true;  // SRBPlant.accept never moves the state off the step's end point
        t += h;
        continue;
      }
      double best_s = 0.0;
      int best = -1;
      for (int j = 0; j < n_crossed; ++j) {
        double s = locate(u, events[crossed[j]].index, thresholds[j], h);
        if (best < 0 || s < best_s) best_s = s, best = crossed[j];
      }
      if (best_s > 0) {
        step(u, best_s, &ng);
        accept_step();
      }
      valid = false;
      t += best_s;
      fire(u, t, events[best].name);
      if (st.error) return;
      settle(u, t);
      if (st.error) return;
    }
    for (char& v : suppressed) v = 0;
  }

  // ---------------------------------------------------------------- sensing (sensing.py Estimator.measure / _estimate)
  bool have_last_meas = false;  // Estimator._last_q_meas is not None
  double last_q_meas[3] = {0, 0, 0}, last_qd_meas[3] = {0, 0, 0};

  // Estimator.measure
  void measure(double t, const double* noise, double* est_row) {
    const double *p = x, *v = x + 3, *R = x + 6, *omega = x + 15, *q = x + 18, *qd = x + 21;
    if (c.n_encoder_faults || c.n_imu_faults) return measure_faulty(t, noise, est_row);
    if (!c.kinematic_estimator) {
      for (int i = 0; i < 3; ++i) est_row[i] = p[i], est_row[3 + i] = v[i], est_row[15 + i] = omega[i];
      for (int i = 0; i < 9; ++i) est_row[6 + i] = R[i];
      for (int i = 0; i < 3; ++i) est_row[18 + i] = q[i], est_row[21 + i] = qd[i];
      return;
    }
    std::memcpy(meas_in, q, 3 * sizeof(double));
    std::memcpy(meas_in + 3, qd, 3 * sizeof(double));
    std::memcpy(meas_in + 6, R, 9 * sizeof(double));
    std::memcpy(meas_in + 15, omega, 3 * sizeof(double));
    std::memcpy(meas_in + 18, noise, 12 * sizeof(double));
    if (meas(meas_in, meas_out)) casadi_error = true;
    estimate(t, meas_out, meas_out, meas_out + 3, true, est_row);
  }

  // Estimator._estimate: the kinematic estimator's update from one measurement r (kinematics false: an encoder dropout).
  void estimate(double t, const double* r, const double* q_meas, const double* qd_meas, bool kinematics, double* est_row) {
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
    for (int i = 0; i < 3; ++i) est_row[i] = p_est[i], est_row[3 + i] = v_est[i], est_row[15 + i] = r[15 + i];
    for (int i = 0; i < 9; ++i) est_row[6 + i] = r[6 + i];
    for (int i = 0; i < 3; ++i) est_row[18 + i] = q_meas[i], est_row[21 + i] = qd_meas[i];
  }

  // so3.exp_np (Rodrigues, numpy's operations): rotation vector w (3,) rad -> R (3, 3) row-major
  static void exp_np(const double* w, double* Rot) {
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
  void measure_faulty(double t, const double* noise, double* est_row) {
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
      for (int i = 0; i < 3; ++i) est_row[i] = p[i], est_row[3 + i] = v[i], est_row[15 + i] = omega_meas[i];
      for (int i = 0; i < 9; ++i) est_row[6 + i] = R_meas[i];
      for (int i = 0; i < 3; ++i) est_row[18 + i] = q_meas[i], est_row[21 + i] = qd_meas[i];
      return;
    }
    std::memcpy(meas_in, q, 3 * sizeof(double));
    std::memcpy(meas_in + 3, qd, 3 * sizeof(double));
    std::memcpy(meas_in + 6, R, 9 * sizeof(double));
    std::memcpy(meas_in + 15, omega, 3 * sizeof(double));
    std::memcpy(meas_in + 18, noise, 12 * sizeof(double));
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
  void remember(const double* q_meas, const double* qd_meas, const bool* dropped) {
    for (int j = 0; j < 3; ++j)
      if (!have_last_meas || !dropped[j]) last_q_meas[j] = q_meas[j], last_qd_meas[j] = qd_meas[j];
    have_last_meas = true;
  }

  // ---------------------------------------------------------------- fall detector (loop.py _FallDetector.__call__, SRBPlant.check)
  bool plant_check() {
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
  bool fall_detect() {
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

  // DisturbanceModel.push_inputs(t, R) applied to u as loop.py does (R: the trunk's current attitude, sv.R).
  // Returns false when no push is active (u is used as it is).
  double u_push[NU];
  bool push_inputs(double t, const double* u, double* out) {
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
  double u_stuck[NU];
  bool stuck_rotors(double t, const double* u, double* out) {
    bool any = false;
    for (int j = 0; j < c.n_rotor_faults; ++j) {
      if (!(c.rotor_start[j] <= t && t < c.rotor_end[j])) continue;
      if (!any) std::memcpy(out, u, NU * sizeof(double));
      any = true;
      out[2 + c.rotor_index[j]] = 0.0;
    }
    return any;
  }

  // ---------------------------------------------------------------- one tick (loop.py simulate, the body of `for k in range(n_ticks)`)
  void tick(int64_t row) {
    const cl_block_t& B = *blk;
    int64_t k = st.tick;
    double period = c.period;
    double t = k * period;
    int64_t r = row;  // the noise arrays have the block's rows
    double* est = B.est + 24 * row;
    // Record the sampled state before the tick changes it.
    B.t[row] = t;
    std::memcpy(B.x + NX * row, x, sizeof x);
    B.mode[row] = (int8_t)mode;
    B.patch[row] = (int16_t)patch;
    auto tic_est = std::chrono::steady_clock::now();
    measure(t, B.noise_sensors ? B.noise_sensors + 12 * r : nullptr, est);
    if (c.profile) st.prof_estimator_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - tic_est).count();
    B.est_contact[row] = stance ? 1 : 0;
    // Controller: OnboardHFAController.step -> hfa_step
    hin.t = t;
    for (int i = 0; i < 3; ++i) hin.p[i] = est[i], hin.v[i] = est[3 + i], hin.omega[i] = est[15 + i], hin.q[i] = est[18 + i],
                                hin.qd[i] = est[21 + i];
    for (int i = 0; i < 9; ++i) hin.R[i] = est[6 + i];
    hin.v_xy_des[0] = B.v_des[2 * row];
    hin.v_xy_des[1] = B.v_des[2 * row + 1];
    hin.h_des = c.h_des_hfa;
    hfa_outputs_t* out = B.hfa_out + row;
    auto tic = std::chrono::steady_clock::now();
    int rc = hfa(&hin, out, hfa_ws);
    double wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - tic).count();
    st.prof_hfa_s += wall_s;
    if (rc < 0) {
      st.error = 1;
      st.hfa_rc = rc;
      return;
    }
    if (rc == HFA_OK || out->fault_code == 5) st.hfa_t_last = t, st.hfa_t_last_valid = 1;
    if (rc == HFA_FAULT && st.first_fault_tick < 0) st.first_fault_tick = k, st.first_fault_code = out->fault_code;
    // ComputeClock.tick_latency (modeled) and LatencyModel.sample
    double compute_latency = c.tick_lognormal ? c.tick_scale_s * std::exp(c.tick_sigma * B.noise_compute[r]) : c.tick_fixed_s;
    double link = c.latency_enabled ? py_min(c.latency_cap, std::exp(c.latency_mu + c.latency_sigma * B.noise_latency[r])) : 0.0;
    if (c.n_latency_spikes) {  // FaultModel.link_delay: the largest active spike replaces the sampled delay
      bool any = false;
      double largest = 0.0;
      for (int j = 0; j < c.n_latency_spikes; ++j)
        if (c.spike_start[j] <= t && t < c.spike_end[j]) {
          if (!any || c.spike_delay[j] > largest) largest = c.spike_delay[j];
          any = true;
        }
      if (any) link = largest;
    }
    double delay = link + compute_latency;
    bool late = delay >= period;
    double* act = B.act + 12 * row;
    if (late) {
      st.late_ticks += 1;
    } else {  // Actuators.apply
      double sum_tau = 0.0, sum_thrust = 0.0;  // sum(tau_list) + sum(thrust_list)
      for (int i = 0; i < 3; ++i) sum_tau += out->tau_m[i], sum_thrust += out->thrusts[i];
      if (!std::isfinite(sum_tau + sum_thrust)) {
        st.error = 2;
        for (int i = 0; i < 3; ++i) st.bad_actuation[i] = out->tau_m[i], st.bad_actuation[3 + i] = out->thrusts[i];
        return;
      }
      for (int i = 0; i < 3; ++i) applied_tau[i] = py_min(c.tau_max, py_max(-c.tau_max, out->tau_m[i]));
      if (c.propellers_enabled) {
        double total = 0.0;
        for (int i = 0; i < 3; ++i) applied_thrust[i] = py_min(c.t_max, py_max(0.0, out->thrusts[i])), total += applied_thrust[i];
        if (total > c.T_max)
          for (int i = 0; i < 3; ++i) applied_thrust[i] = applied_thrust[i] * (c.T_max / total);
      } else {
        applied_thrust[0] = applied_thrust[1] = applied_thrust[2] = 0.0;
      }
    }
    // DisturbanceModel.wind_force / advance_wind
    double F_wind[3] = {0, 0, 0};
    if (c.has_wind) {
      double rel[3] = {wind_velocity[0] - x[3], wind_velocity[1] - x[4], wind_velocity[2] - x[5]};
      double scale = c.drag_coefficient * norm3(rel);
      for (int i = 0; i < 3; ++i) F_wind[i] = scale * rel[i];
      if (c.has_gusts) {
        const double* zw = B.noise_wind + 3 * r;
        for (int i = 0; i < 3; ++i) gust[i] = c.gust_a * gust[i] + c.gust_b * zw[i], wind_velocity[i] = c.wind_mean[i] + gust[i];
      }
    }
    for (int i = 0; i < 3; ++i) act[i] = out->tau_m[i], act[3 + i] = out->thrusts[i], act[6 + i] = applied_tau[i], act[9 + i] = applied_thrust[i];
    double* cmd = B.cmd + 3 * row;
    cmd[0] = hin.v_xy_des[0];
    cmd[1] = hin.v_xy_des[1];
    cmd[2] = c.h_des_log;
    // The zero-order hold: u_prev until t + delay, u_new after.
    double t_next = (k + 1) * period, t_apply = t + delay;
    if (!late) {
      for (int i = 0; i < NU; ++i) u_new[i] = 0.0;
      for (int i = 0; i < 3; ++i) u_new[i] = applied_tau[i], u_new[3 + i] = applied_thrust[i], u_new[6 + i] = F_wind[i];
    } else {
      std::memcpy(u_new, u_prev, sizeof u_new);
      if (c.has_wind)
        for (int i = 0; i < 3; ++i) u_new[6 + i] = F_wind[i];
    }
    if (c.has_wind)
      for (int i = 0; i < 3; ++i) u_prev[6 + i] = F_wind[i];
    int64_t events_before = st.n_events;
    double* aux_row = B.aux + NAUX * row;
    double scratch[NAUX];
    auto tic_adv = std::chrono::steady_clock::now();
    double plant_before = st.prof_plant_s;
    // The input segments: push starts and ends inside the tick split it too (loop.py: breaks, cuts).
    double cuts[3 + 2 * MAX_PUSHES + 2 * MAX_FAULTS];
    int n_cuts = 0, n_breaks = 0;
    for (int j = 0; j < c.n_pushes; ++j)
      for (double sb : {c.push_start[j], c.push_end[j]})
        if (t < sb && sb < t_next) cuts[n_cuts++] = sb, ++n_breaks;
    for (int j = 0; j < c.n_rotor_faults; ++j)  // FaultModel.breakpoints: a stuck rotor's start and end
      for (double sb : {c.rotor_start[j], c.rotor_end[j]})
        if (t < sb && sb < t_next) cuts[n_cuts++] = sb, ++n_breaks;
    if (n_breaks > 0) {
      cuts[n_cuts++] = t;
      cuts[n_cuts++] = t_next;
      if (delay > 0 && !late) cuts[n_cuts++] = t_apply;
      std::sort(cuts, cuts + n_cuts);
      n_cuts = (int)(std::unique(cuts, cuts + n_cuts) - cuts);
    } else if (delay > 0 && !late) {
      cuts[0] = t, cuts[1] = t_apply, cuts[2] = t_next, n_cuts = 3;
    } else {
      cuts[0] = t, cuts[1] = t_next, n_cuts = 2;
    }
    for (int j = 0; j + 1 < n_cuts && !st.error; ++j) {
      double a = cuts[j], b = cuts[j + 1];
      const double* u = a < t_apply ? u_prev : u_new;
      if (c.n_pushes && push_inputs(0.5 * (a + b), u, u_push)) u = u_push;
      if (c.n_rotor_faults && stuck_rotors(0.5 * (a + b), u, u_stuck)) u = u_stuck;
      advance(u, a, b, j == 0 ? aux_row : scratch);
    }
    if (c.profile) {
      st.prof_advance_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - tic_adv).count();
      st.prof_plant_advance_s += st.prof_plant_s - plant_before;
    }
    if (st.error) return;
    if (casadi_error) {
      st.error = 4;
      return;
    }
    bool reason = plant_check();
    std::memcpy(u_prev, u_new, sizeof u_prev);
    double* misc = B.misc + 10 * row;
    misc[0] = wall_s * 1e6;
    misc[1] = delay;
    misc[2] = (double)(st.n_events - events_before);
    for (int i = 0; i < 3; ++i) misc[3 + i] = c.has_wind ? F_wind[i] : 0.0;
    misc[6] = c.has_wind ? wind_velocity[0] : 0.0;
    misc[7] = c.has_wind ? wind_velocity[1] : 0.0;
    misc[8] = compute_latency;
    misc[9] = late ? 1.0 : 0.0;
    st.tick = k + 1;
    st.row = row + 1;
    if (!reason) reason = fall_detect();
    if (reason) {
      st.fell = 1;
      st.fall_time = t_next;
      if (c.stop_on_fall) st.stopped = 1;
    }
  }

  void save_status() {
    st.est_stance = stance;
    st.est_anchor_t = anchor_t;
    st.est_t_last = t_last;
    for (int i = 0; i < 3; ++i) {
      st.est_anchor_p[i] = anchor_p[i], st.est_anchor_v[i] = anchor_v[i], st.est_p[i] = p_est_prev[i];
      st.wind_gust[i] = gust[i], st.wind_velocity[i] = wind_velocity[i];
    }
  }
};

}  // namespace

CL_API int cl_abi_version(void) { return 1; }
CL_API int cl_sizeof_config(void) { return (int)sizeof(cl_config_t); }
CL_API int cl_sizeof_block(void) { return (int)sizeof(cl_block_t); }
CL_API int cl_sizeof_status(void) { return (int)sizeof(cl_status_t); }
CL_API int cl_sizeof_hfa_outputs(void) { return (int)sizeof(hfa_outputs_t); }
CL_API int cl_max_patches(void) { return MAX_PATCHES; }

CL_API void* cl_create(const cl_config_t* config) {
  Loop* loop = new (std::nothrow) Loop();
  if (!loop) return nullptr;
  if (!loop->init(*config)) {
    delete loop;
    return nullptr;
  }
  return loop;
}

CL_API void cl_destroy(void* handle) { delete static_cast<Loop*>(handle); }

// The initial state and the estimator / wind state after the Python-side reset (Estimator.reset + the first measure).
// x (27): the plant's state; patch; est: stance, anchor_t, t_last, anchor_p, anchor_v, p (12); wind: gust, velocity (6).
CL_API int cl_set_state(void* handle, const double* x, int64_t patch, const double* est, const double* wind) {
  Loop* L = static_cast<Loop*>(handle);
  std::memcpy(L->x, x, sizeof L->x);
  L->mode = FLIGHT;
  L->patch = (int)patch;
  L->frame.valid = false;
  L->stance = est[0] != 0.0;
  L->anchor_t = est[1];
  L->t_last = est[2];
  for (int i = 0; i < 3; ++i) L->anchor_p[i] = est[3 + i], L->anchor_v[i] = est[6 + i], L->p_est_prev[i] = est[9 + i];
  for (int i = 0; i < 3; ++i) L->gust[i] = wind[i], L->wind_velocity[i] = wind[3 + i];
  return 0;
}

// The estimator's encoder memory after the Python-side first measurement (Estimator._last_q_meas / _last_qd_meas).
CL_API void cl_set_encoder_memory(void* handle, int64_t have, const double* q, const double* qd) {
  Loop* L = static_cast<Loop*>(handle);
  L->have_last_meas = have != 0;
  for (int i = 0; have && i < 3; ++i) L->last_q_meas[i] = q[i], L->last_qd_meas[i] = qd[i];
}

// integrator.start(state, zero input, 0): settle at t = 0; events into the block's buffer.
CL_API int cl_start(void* handle, const cl_block_t* block, cl_status_t* status) {
  Loop* L = static_cast<Loop*>(handle);
  L->blk = block;
  L->st.n_events = 0;
  L->settle(L->u_prev, 0.0);
  L->save_status();
  *status = L->st;
  return (int)L->st.error;
}

// Run ticks into rows block->row0 .. row1 - 1; stops early on a fall (stop_on_fall), an error, or when the event buffer
// has fewer than ev_reserve free slots. status->row is the next free row.
CL_API int cl_run(void* handle, const cl_block_t* block, cl_status_t* status) {
  Loop* L = static_cast<Loop*>(handle);
  L->blk = block;
  L->st.n_events = 0;
  L->st.row = block->row0;
  auto tic = std::chrono::steady_clock::now();
  for (int64_t row = block->row0; row < block->row1; ++row) {
    if (L->st.tick >= L->c.n_ticks || L->st.stopped) break;
    if (block->ev_capacity - L->st.n_events < block->ev_reserve) break;
    L->tick(row);
    if (L->st.error) {
      L->st.stopped = 1;
      break;
    }
  }
  L->st.prof_run_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - tic).count();
  L->save_status();
  *status = L->st;
  return (int)L->st.error;
}

// Tests only (tests/test_compiled_loop.py): the ported contact.plastic_impact with numpy's BLAS / LAPACK (blas: ddot, dgemv,
// dgemm, dgesv, or nulls). out (8): impulse (3), slip direction (3), sliding, painleve.
CL_API void cl_test_plastic_impact(void* const* blas, const double* W, const double* u, const double* n, double mu, double* out) {
  set_numpy_blas(blas[0], blas[1], blas[2], blas[3]);
  Loop* L = new Loop();
  bool painleve = false;
  double slip[3] = {0, 0, 0};
  bool sliding = L->plastic_impact(W, u, n, mu, out, slip, &painleve);
  for (int i = 0; i < 3; ++i) out[3 + i] = slip[i];
  out[6] = sliding;
  out[7] = painleve;
  delete L;
}
