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
// Sections, one header each, all in this one translation unit: compiled_loop.hpp (sizes, the C structs, the Loop
// class), compiled_loop_contact.hpp (terrain (contact.py), plant step and resets (plant.py), plastic impact
// (contact.py)), compiled_loop_integrator.hpp (integrator.py), compiled_loop_sensing.hpp (sensing.py),
// compiled_loop_disturbances.hpp (fall detector (loop.py), disturbances and faults); here: init, one tick
// (loop.py simulate), the C API.
//
// Memory: everything is allocated in cl_create (std::vector sized once, the
// impact grid a member); cl_start / cl_run allocate nothing (the block
// buffers are the caller's).

#include "compiled_loop.hpp"
#include "compiled_loop_contact.hpp"
#include "compiled_loop_disturbances.hpp"
#include "compiled_loop_integrator.hpp"
#include "compiled_loop_sensing.hpp"

#define CL_API extern "C" __attribute__((visibility("default")))

namespace {

inline bool Loop::init(const cl_config_t& config) {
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

// ---------------------------------------------------------------- one tick (loop.py simulate, the body of `for k in range(n_ticks)`)
inline void Loop::tick(int64_t row) {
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

inline void Loop::save_status() {
  st.est_stance = stance;
  st.est_anchor_t = anchor_t;
  st.est_t_last = t_last;
  for (int i = 0; i < 3; ++i) {
    st.est_anchor_p[i] = anchor_p[i], st.est_anchor_v[i] = anchor_v[i], st.est_p[i] = p_est_prev[i];
    st.wind_gust[i] = gust[i], st.wind_velocity[i] = wind_velocity[i];
  }
}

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
