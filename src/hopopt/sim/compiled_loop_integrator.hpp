// compiled_loop_integrator.hpp -- the Loop's hybrid integrator (integrator.py HybridIntegrator): event tables,
// the event records, firing (cascades and Zeno bursts), settling, root location, advancing over an input segment.
//
// Part of compiled_loop.cpp (one translation unit: included by it, after compiled_loop.hpp, which declares Loop).

#pragma once

#include "compiled_loop.hpp"

namespace {

// ---------------------------------------------------------------- integrator (integrator.py HybridIntegrator)
// HybridIntegrator._refresh
inline void Loop::refresh() {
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

inline int64_t* Loop::record(double t, int name, int mode_from, int mode_to, double** d) {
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
inline void Loop::fire(const double* u, double t, int name) {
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
inline void Loop::settle(const double* u, double t) {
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
inline double Loop::locate(const double* u, int index, double threshold, double h) {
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
inline void Loop::advance(const double* u, double t0, double t1, double* start_aux_out) {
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

}  // namespace
