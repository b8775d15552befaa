// compiled_loop.hpp -- the compiled loop's declarations: sizes, the C structs shared with compiled_loop.py
// (cl_config_t, cl_block_t, cl_status_t), the small helpers and the Loop class (its state and its methods).
//
// Part of compiled_loop.cpp (one translation unit; read its header comment first). The methods are defined by
// concept, each naming the Python function it mirrors: compiled_loop_contact.hpp (terrain, plant step, resets,
// plastic impact), compiled_loop_integrator.hpp, compiled_loop_sensing.hpp, compiled_loop_disturbances.hpp (fall
// detector, pushes, stuck rotors); compiled_loop.cpp holds init, one tick and the C API.

#pragma once

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "hfa_runtime.hpp"
#include "numpy_linalg.hpp"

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

  bool init(const cl_config_t& config);

  // ---------------------------------------------------------------- terrain, plant, resets, impact: compiled_loop_contact.hpp
  const double* params(int p) const { return c.terrain_params + PATCH_PARAMS * p; }
  int patch_index(double px, double py) const;
  double height(double px, double py, int index) const;
  void normal(double px, double py, int index, double* n) const;
  double inside_margin(int j, double px, double py) const;
  static void frame_at(const double* point, const double* normal_in, int patch_index_, Frame& f);
  const double* step(const double* u, double h, int* n_guards);
  const double* step_x() const { return res; }
  const double* step_aux() const { return res + NX + 2; }
  void accept_step();
  const double* kinematics();
  void apply_impulse(const double* MinvJt, const double* P);
  // contact.plastic_impact's 361-point grid (np.linspace(0, 2 pi, 361)) and its values, a member: nothing allocated per call
  static constexpr int kGrid = 361;
  double grid_theta[kGrid], grid_cos[kGrid], grid_sin[kGrid], grid_dir[3 * kGrid], grid_WD[3 * kGrid], grid_den[kGrid];
  double grid_imp[kGrid], grid_up[3 * kGrid], grid_ut1[kGrid], grid_ut2[kGrid], grid_cross[kGrid];
  bool grid_ok[kGrid];
  bool plastic_impact(const double* W, const double* u_minus, const double* n, double mu, double* impulse, double* slip_dir,
                      bool* painleve);
  void reset(int name, const double* u, double* d, int64_t* info);

  // ---------------------------------------------------------------- integrator: compiled_loop_integrator.hpp
  bool suppressed_name(int name) const { return suppressed[name] != 0; }
  void refresh();
  // record's scratch slot when the event buffer is full
  double overflow_d[EV_D];
  int64_t overflow_i[EV_I];
  int64_t* record(double t, int name, int mode_from, int mode_to, double** d);
  void fire(const double* u, double t, int name);
  void settle(const double* u, double t);
  double locate(const double* u, int index, double threshold, double h);
  void advance(const double* u, double t0, double t1, double* start_aux_out);

  // ---------------------------------------------------------------- sensing: compiled_loop_sensing.hpp
  bool have_last_meas = false;  // Estimator._last_q_meas is not None
  double last_q_meas[3] = {0, 0, 0}, last_qd_meas[3] = {0, 0, 0};
  void measure(double t, const double* noise, double* est_row);
  void estimate(double t, const double* r, const double* q_meas, const double* qd_meas, bool kinematics, double* est_row);
  static void exp_np(const double* w, double* Rot);
  void measure_faulty(double t, const double* noise, double* est_row);
  void remember(const double* q_meas, const double* qd_meas, const bool* dropped);

  // ---------------------------------------------------------------- fall detector, pushes, stuck rotors: compiled_loop_disturbances.hpp
  bool plant_check();
  bool fall_detect();
  // push_inputs' and stuck_rotors' outputs (u with the pushes / with the stuck rotors' thrusts at 0)
  double u_push[NU];
  bool push_inputs(double t, const double* u, double* out);
  double u_stuck[NU];
  bool stuck_rotors(double t, const double* u, double* out);

  // ---------------------------------------------------------------- one tick, the status: compiled_loop.cpp
  void tick(int64_t row);
  void save_status();
};

}  // namespace
