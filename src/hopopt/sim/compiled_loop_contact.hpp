// compiled_loop_contact.hpp -- the Loop's contact: terrain (contact.py), the plant's step and its resets (plant.py
// SRBPlant, _ContactResets), the plastic impact (contact.py plastic_impact).
//
// Part of compiled_loop.cpp (one translation unit: included by it, after compiled_loop.hpp, which declares Loop).

#pragma once

#include "compiled_loop.hpp"

namespace {

// ---------------------------------------------------------------- terrain (contact.py)
// Terrain.patch_index
inline int Loop::patch_index(double px, double py) const {
  for (int i = 0; i < c.n_patches; ++i) {
    const double* r = c.patch_rect + 4 * i;
    if (r[0] <= px && px < r[1] && r[2] <= py && py < r[3]) return i;
  }
  return (int)c.n_patches - 1;
}
// TerrainField.height
inline double Loop::height(double px, double py, int index) const {
  const double* P = params(index);
  double sn[NOISE_K];
  for (int k = 0; k < NOISE_K; ++k) sn[k] = std::sin(P[3 + NOISE_K + k] * px + P[3 + 2 * NOISE_K + k] * py + P[3 + 3 * NOISE_K + k]);
  return P[0] + P[1] * px + P[2] * py + np_dot(P + 3, sn, NOISE_K);
}
// TerrainField.normal (via gradient)
inline void Loop::normal(double px, double py, int index, double* n) const {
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
inline double Loop::inside_margin(int j, double px, double py) const {
  const double* r = c.patch_rect + 4 * j;
  double m = px - r[0];
  m = py_min(m, r[1] - px);
  m = py_min(m, py - r[2]);
  return py_min(m, r[3] - py);
}
// ContactFrame.at
inline void Loop::frame_at(const double* point, const double* normal_in, int patch_index_, Frame& f) {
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
inline const double* Loop::step(const double* u, double h, int* n_guards) {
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
// _ContactResets._update_slip_reference via SRBPlant.accept
inline void Loop::accept_step() {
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
inline const double* Loop::kinematics() {
  if (!c.profile) {
    if (kin(x, kin_out)) casadi_error = true;
    return kin_out;
  }
  auto tic = std::chrono::steady_clock::now();
  if (kin(x, kin_out)) casadi_error = true;
  st.prof_plant_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - tic).count();
  return kin_out;
}
inline void Loop::apply_impulse(const double* MinvJt, const double* P) {  // _delassus.apply_impulse (MinvJt 9 x 3 row-major)
  double dnu[9];
  np_matvec(MinvJt, 9, 3, P, dnu);
  for (int i = 0; i < 3; ++i) x[3 + i] += dnu[i], x[15 + i] += dnu[3 + i], x[21 + i] += dnu[6 + i];
}

// contact.plastic_impact: writes the impulse, returns sliding; painleve flag, slip direction out.
// The 361-point grid is evaluated as numpy does it on arrays (gemm / gemv), the bisection and the
// final point as on 0-d arrays (gemv / dot), so every branch sees numpy's values.
inline bool Loop::plastic_impact(const double* W, const double* u_minus, const double* n, double mu, double* impulse,
                                double* slip_dir, bool* painleve) {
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
inline void Loop::reset(int name, const double* u, double* d, int64_t* info) {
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

}  // namespace
