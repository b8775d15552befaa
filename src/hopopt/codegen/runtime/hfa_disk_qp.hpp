// hfa_disk_qp.hpp -- exact solver of the stance QP eq:stance_force_qp on the friction disk (header-only, C++17).
//
// The C++ twin of hopopt/hfa/disk.py (solve_disk_qp), step for step: the same
// candidates in the same order, the same arithmetic in the same operation
// order, the same tolerances, so the two return the same point to rounding
// (bit for bit under -ffp-contract=off, as far as libm's sqrt is correctly
// rounded, which IEEE requires). See the Python module for the derivation;
// in short, it minimizes
//
//     1/2 y'Hy + g'y   s.t.   ||y||_2 <= radius,   l_j <= G_j y <= u_j  (j < m <= 3)
//
// with H (2 x 2) symmetric positive definite, by enumerating the active sets
// of the 2-variable problem. Half-plane k: k = 2j is G_j y <= u_j, k = 2j + 1
// is -G_j y <= -l_j. Candidates, in this order after the optional hint:
//   1. interior  y = -H^{-1} g;
//   2. disk alone: (H + lambda I) y = -g, ||y|| = radius, lambda > 0 (when
//      the interior point is outside the disk): Newton on
//      1/||y(lambda)|| - 1/radius from lambda = 0 (increasing and concave:
//      monotone from below), kept inside the bracket [0, ||g|| / radius] by
//      bisection, at most kDiskNewtonMaxIterations steps;
//   3. one half-plane k (k ascending): the minimizer on its line (from its foot point);
//   4. the disk and half-plane k (k ascending): the line-circle points, + then -;
//   5. two half-planes k < m: their vertex (none for parallel lines).
// The first candidate that is primal feasible (kDiskPrimalTolerance) and
// whose multipliers from H y + g + lambda y + sum_k w_k a_k = 0 are
// non-negative (kDiskDualTolerance) is the optimum (KKT, convex problem).
// If none verifies (degenerate: a zero multiplier, a tangent line), the
// feasible candidate of least objective is returned (kkt_verified = false).
//
// Policy (as in Python): H not positive definite or data not finite ->
// kDiskNotConvex; no candidate feasible -> kDiskInfeasible (the caller falls
// back); zero rows are never candidates; parallel rows form no vertex; a
// line within the primal tolerance of tangency gives its touching point.
//
// Work bound (real time): at most kDiskMaxCandidates = 36 candidates (1 + 1 +
// 6 + 12 + 15, + the hint), each O(1) flops (a 2 x 2 solve and <= 6 row
// checks), plus at most kDiskNewtonMaxIterations = 64 Newton steps per disk
// candidate (two with a disk hint), each a 2 x 2 solve. No heap, no
// exceptions, no recursion: a few hundred bytes of stack.
#ifndef HOPOPT_HFA_DISK_QP_HPP
#define HOPOPT_HFA_DISK_QP_HPP

#include <cmath>

namespace hfa_disk {

// = hopopt.hfa.disk.DISK_PRIMAL_TOLERANCE / DISK_DUAL_TOLERANCE / DISK_PARALLEL_TOLERANCE /
// DISK_NEWTON_MAX_ITERATIONS / DISK_MAX_ROWS / DISK_MAX_CANDIDATES (tests/test_hfa_disk.py checks them).
constexpr double kDiskPrimalTolerance = 1e-12;
constexpr double kDiskDualTolerance = 1e-12;
constexpr double kDiskParallelTolerance = 1e-12;
constexpr int kDiskNewtonMaxIterations = 64;
constexpr int kDiskMaxRows = 3;
constexpr int kDiskMaxPlanes = 2 * kDiskMaxRows;
constexpr int kDiskMaxCandidates = 1 + 1 + kDiskMaxPlanes + 2 * kDiskMaxPlanes + kDiskMaxPlanes * (kDiskMaxPlanes - 1) / 2 + 1;

// hopopt.hfa.disk.DiskStatus
constexpr int kDiskSolved = 0;
constexpr int kDiskInfeasible = 1;
constexpr int kDiskNotConvex = 2;

// DiskActiveSet: the disk and up to two half-planes (ascending; none with the disk when two).
struct ActiveSet {
  bool disk = false;
  int n_planes = 0;
  int planes[2] = {-1, -1};
};

// The disk problem's active set read off the polygon QP's polished working set (_hint of allocation.py):
// `active` holds the `sides` polygon rows, then the three torque rows (+1 upper, -1 lower, 0 inactive).
// A polygon row active means the disk; a torque row its upper (2 j) or lower (2 j + 1) half-plane. Returns
// false (no hint) for a set the disk problem cannot have: more than two planes, or the disk with more than one.
inline bool hint_from_polygon(const int* active, int sides, ActiveSet* hint) {
  *hint = ActiveSet();
  for (int i = 0; i < sides; ++i) hint->disk = hint->disk || active[i] != 0;
  for (int j = 0; j < 3; ++j) {
    const int side = active[sides + j];
    if (side == 0) continue;
    if (hint->n_planes == 2) return false;
    hint->planes[hint->n_planes++] = 2 * j + (side > 0 ? 0 : 1);
  }
  return !(hint->disk && hint->n_planes > 1);
}

// DiskQPResult (multipliers zero unless kkt_verified).
struct Result {
  double y[2] = {0.0, 0.0};
  int status = kDiskNotConvex;
  ActiveSet active;
  double disk_multiplier = 0.0;
  double plane_multipliers[kDiskMaxPlanes] = {};
  int n_planes = 0;
  bool kkt_verified = false;
  int candidates = 0;
  int newton_iterations = 0;
  double objective = 0.0;
};

namespace detail {

constexpr double kEps = 2.220446049250313e-16;

// One candidate point with its multipliers (lambda, up to two w_k) and whether they are meaningful.
struct Point {
  double y0, y1, lambda;
  int n_w;
  int w_index[2];
  double w[2];
  bool verifiable;
};

class Problem {
 public:
  // H, G column-major (CasADi's layout): H[i + 2 j]; G_j = (G[j], G[j + ld]) for the row j of a column-major
  // matrix with leading dimension ld.
  Problem(const double* H, const double* g, const double* G, int ld, const double* l, const double* u, int m, double radius)
      : n_planes_(2 * m), radius_(radius) {
    h00_ = H[0];
    h01_ = 0.5 * (H[2] + H[1]);  // Python: 0.5 * (H[0][1] + H[1][0])
    h11_ = H[3];
    g0_ = g[0];
    g1_ = g[1];
    for (int j = 0; j < m; ++j) {
      const double G0 = G[j], G1 = G[j + ld];
      a0_[2 * j] = G0;
      a1_[2 * j] = G1;
      a0_[2 * j + 1] = -G0;
      a1_[2 * j + 1] = -G1;
      b_[2 * j] = u[j];
      b_[2 * j + 1] = -l[j];
    }
    for (int k = 0; k < n_planes_; ++k) norm_a_[k] = std::sqrt(a0_[k] * a0_[k] + a1_[k] * a1_[k]);
    det_ = h00_ * h11_ - h01_ * h01_;
    double g_max = 1.0;
    if (std::fabs(g0_) > g_max) g_max = std::fabs(g0_);
    if (std::fabs(g1_) > g_max) g_max = std::fabs(g1_);
    dual_tolerance_ = kDiskDualTolerance * g_max;
  }

  int n_planes() const { return n_planes_; }
  int newton_iterations() const { return newton_iterations_; }

  bool convex() const {
    bool finite = std::isfinite(h00_) && std::isfinite(h01_) && std::isfinite(h11_) && std::isfinite(g0_) &&
                  std::isfinite(g1_) && std::isfinite(radius_);
    for (int k = 0; k < n_planes_; ++k) finite = finite && std::isfinite(b_[k]) && std::isfinite(a0_[k]) && std::isfinite(a1_[k]);
    return finite && h00_ > 0.0 && det_ > 0.0 && radius_ > 0.0;
  }

  double objective(double y0, double y1) const {
    return 0.5 * (h00_ * y0 * y0 + 2.0 * h01_ * y0 * y1 + h11_ * y1 * y1) + g0_ * y0 + g1_ * y1;
  }

  bool feasible(double y0, double y1) const {
    if (std::sqrt(y0 * y0 + y1 * y1) - radius_ > kDiskPrimalTolerance) return false;
    for (int k = 0; k < n_planes_; ++k) {
      if (a0_[k] * y0 + a1_[k] * y1 - b_[k] > kDiskPrimalTolerance) return false;
    }
    return true;
  }

  bool dual_feasible(const Point& p) const {
    if (p.lambda * std::sqrt(p.y0 * p.y0 + p.y1 * p.y1) < -dual_tolerance_) return false;
    for (int i = 0; i < p.n_w; ++i) {
      if (!(p.w[i] * norm_a_[p.w_index[i]] >= -dual_tolerance_)) return false;
    }
    return true;
  }

  // The candidate points of an active set (0, 1 or 2 of them) into out[]; returns how many.
  int candidates(const ActiveSet& active, Point* out) {
    if (!active.disk && active.n_planes == 0) return interior(out);
    if (active.disk && active.n_planes == 0) return disk(out);
    if (!active.disk && active.n_planes == 1) return plane(active.planes[0], out);
    if (active.disk && active.n_planes == 1) return disk_plane(active.planes[0], out);
    if (!active.disk && active.n_planes == 2) return planes(active.planes[0], active.planes[1], out);
    return 0;
  }

 private:
  void h_inv(double v0, double v1, double* x0, double* x1) const {
    *x0 = (h11_ * v0 - h01_ * v1) / det_;
    *x1 = (h00_ * v1 - h01_ * v0) / det_;
  }

  void minus_gradient(double y0, double y1, double* r0, double* r1) const {
    *r0 = -(h00_ * y0 + h01_ * y1 + g0_);
    *r1 = -(h01_ * y0 + h11_ * y1 + g1_);
  }

  static Point point(double y0, double y1, double lambda, bool verifiable) {
    Point p;
    p.y0 = y0;
    p.y1 = y1;
    p.lambda = lambda;
    p.n_w = 0;
    p.w_index[0] = p.w_index[1] = -1;
    p.w[0] = p.w[1] = 0.0;
    p.verifiable = verifiable;
    return p;
  }

  int interior(Point* out) const {
    double y0, y1;
    h_inv(-g0_, -g1_, &y0, &y1);
    out[0] = point(y0, y1, 0.0, true);
    return 1;
  }

  int disk(Point* out) {
    double y0, y1;
    h_inv(-g0_, -g1_, &y0, &y1);
    if (!(std::sqrt(y0 * y0 + y1 * y1) > radius_)) return 0;  // inside: no lambda > 0 reaches the circle
    const double rho = radius_;
    double lo = 0.0, hi = std::sqrt(g0_ * g0_ + g1_ * g1_) / rho;  // ||y(hi)|| <= ||g|| / hi = rho
    double lam = 0.0;
    for (int it = 0; it < kDiskNewtonMaxIterations; ++it) {
      ++newton_iterations_;
      const double a = h00_ + lam, c = h11_ + lam, b = h01_;
      const double det = a * c - b * b;
      y0 = -(c * g0_ - b * g1_) / det;
      y1 = -(a * g1_ - b * g0_) / det;
      const double n2 = y0 * y0 + y1 * y1;
      const double n = std::sqrt(n2);
      if (n > rho) {
        lo = lam;
      } else {
        hi = lam;
      }
      const double w0 = (c * y0 - b * y1) / det;
      const double w1 = (a * y1 - b * y0) / det;
      // Newton on 1/||y|| - 1/rho: d/dlambda (1/||y||) = y'(H + lambda I)^{-1} y / ||y||^3.
      const double step = n2 * (n - rho) / (rho * (y0 * w0 + y1 * w1));
      if (std::fabs(step) <= 4.0 * kEps * lam) break;  // converged: the step is below the rounding of lambda
      double following = lam + step;
      if (!(lo < following && following < hi)) following = 0.5 * (lo + hi);  // safeguard: bisect the bracket
      if (hi - lo <= 4.0 * kEps * hi) break;
      lam = following;
    }
    out[0] = point(y0, y1, lam, true);
    return 1;
  }

  int plane(int k, Point* out) const {
    // Minimized along the line from its foot point p = a b / |a|^2 (not from -H^{-1} g, which can lie
    // 1e8 away when H is small: the difference would cancel to ~1e-8).
    const double a0 = a0_[k], a1 = a1_[k];
    const double norm2 = a0 * a0 + a1 * a1;
    if (!(norm_a_[k] > 0.0)) return 0;
    const double p0 = a0 * b_[k] / norm2, p1 = a1 * b_[k] / norm2;
    const double d0 = -a1, d1 = a0;
    double r0, r1;
    minus_gradient(p0, p1, &r0, &r1);
    const double curvature = h00_ * d0 * d0 + 2.0 * h01_ * d0 * d1 + h11_ * d1 * d1;
    const double s = (d0 * r0 + d1 * r1) / curvature;
    const double y0 = p0 + s * d0, y1 = p1 + s * d1;
    minus_gradient(y0, y1, &r0, &r1);
    out[0] = point(y0, y1, 0.0, true);
    out[0].n_w = 1;
    out[0].w_index[0] = k;
    out[0].w[0] = (a0 * r0 + a1 * r1) / norm2;  // H y + g + w a = 0 along a
    return 1;
  }

  int disk_plane(int k, Point* out) const {
    const double a0 = a0_[k], a1 = a1_[k];
    const double norm = norm_a_[k];
    if (!(norm > 0.0)) return 0;
    const double distance = b_[k] / norm;  // signed distance of the line from the origin
    const double rho = radius_;
    if (std::fabs(distance) > rho + kDiskPrimalTolerance) return 0;
    const double chord2 = (rho - distance) * (rho + distance);
    const double half_chord = std::sqrt(chord2 > 0.0 ? chord2 : 0.0);
    const double p0 = a0 / norm * distance, p1 = a1 / norm * distance;
    const double t0 = -a1 / norm, t1 = a0 / norm;
    int count = 0;
    for (int s = 0; s < 2; ++s) {
      const double sign = s == 0 ? 1.0 : -1.0;
      const double y0 = p0 + sign * half_chord * t0, y1 = p1 + sign * half_chord * t1;
      double r0, r1;
      minus_gradient(y0, y1, &r0, &r1);
      const double det = y0 * a1 - a0 * y1;  // [y a] [lambda; w] = -(H y + g)
      if (std::fabs(det) <= kDiskParallelTolerance * std::sqrt(y0 * y0 + y1 * y1) * norm) {
        out[count++] = point(y0, y1, 0.0, false);  // tangent: multipliers not unique
      } else {
        out[count] = point(y0, y1, (r0 * a1 - a0 * r1) / det, true);
        out[count].n_w = 1;
        out[count].w_index[0] = k;
        out[count].w[0] = (y0 * r1 - y1 * r0) / det;
        ++count;
      }
      if (half_chord == 0.0) break;
    }
    return count;
  }

  int planes(int k, int m, Point* out) const {
    const double ak0 = a0_[k], ak1 = a1_[k], am0 = a0_[m], am1 = a1_[m];
    const double det = ak0 * am1 - ak1 * am0;
    if (!(std::fabs(det) > kDiskParallelTolerance * norm_a_[k] * norm_a_[m])) return 0;
    const double bk = b_[k], bm = b_[m];
    const double y0 = (bk * am1 - ak1 * bm) / det;
    const double y1 = (ak0 * bm - bk * am0) / det;
    double r0, r1;
    minus_gradient(y0, y1, &r0, &r1);
    out[0] = point(y0, y1, 0.0, true);
    out[0].n_w = 2;
    out[0].w_index[0] = k;
    out[0].w[0] = (r0 * am1 - am0 * r1) / det;
    out[0].w_index[1] = m;
    out[0].w[1] = (ak0 * r1 - ak1 * r0) / det;
    return 1;
  }

  int n_planes_;
  double radius_;
  double h00_ = 0.0, h01_ = 0.0, h11_ = 0.0, g0_ = 0.0, g1_ = 0.0, det_ = 0.0, dual_tolerance_ = 0.0;
  double a0_[kDiskMaxPlanes] = {}, a1_[kDiskMaxPlanes] = {}, b_[kDiskMaxPlanes] = {}, norm_a_[kDiskMaxPlanes] = {};
  int newton_iterations_ = 0;
};

// The fixed order after the hint: interior, disk, lines, disk-lines, vertices (hopopt.hfa.disk._order).
inline ActiveSet order_entry(int index, int n_planes) {
  ActiveSet a;
  if (index == 0) return a;
  if (index == 1) {
    a.disk = true;
    return a;
  }
  index -= 2;
  if (index < n_planes) {
    a.n_planes = 1;
    a.planes[0] = index;
    return a;
  }
  index -= n_planes;
  if (index < n_planes) {
    a.disk = true;
    a.n_planes = 1;
    a.planes[0] = index;
    return a;
  }
  index -= n_planes;
  for (int k = 0; k < n_planes; ++k) {
    for (int m = k + 1; m < n_planes; ++m) {
      if (index == 0) {
        a.n_planes = 2;
        a.planes[0] = k;
        a.planes[1] = m;
        return a;
      }
      --index;
    }
  }
  a.n_planes = -1;  // past the end
  return a;
}

inline void finish(const Problem& problem, Result* out, int status, const ActiveSet& active, const Point* p, bool verified,
                   int evaluated) {
  out->status = status;
  out->active = active;
  out->n_planes = problem.n_planes();
  out->kkt_verified = verified;
  out->candidates = evaluated;
  out->newton_iterations = problem.newton_iterations();
  out->disk_multiplier = 0.0;
  for (int k = 0; k < kDiskMaxPlanes; ++k) out->plane_multipliers[k] = 0.0;
  if (p == nullptr) {
    out->y[0] = out->y[1] = 0.0;
    out->objective = 0.0;
    return;
  }
  out->y[0] = p->y0;
  out->y[1] = p->y1;
  out->objective = problem.objective(p->y0, p->y1);
  if (verified) {
    out->disk_multiplier = p->lambda;
    for (int i = 0; i < p->n_w; ++i) out->plane_multipliers[p->w_index[i]] = p->w[i];
  }
}

}  // namespace detail

// solve_disk_qp: H (2 x 2, column-major), g (2), the m <= 3 rows G_j = (G[j], G[j + ld]) of a column-major
// matrix with leading dimension ld, bounds l[j] <= G_j y <= u[j], radius > 0; hint (may be NULL): the
// active set to try first. Fills *out; returns out->status.
inline int solve_disk_qp(const double* H, const double* g, const double* G, int ld, const double* l, const double* u, int m,
                         double radius, const ActiveSet* hint, Result* out) {
  using detail::Point;
  if (m < 0 || m > kDiskMaxRows) m = 0;
  detail::Problem problem(H, g, G, ld, l, u, m, radius);
  const ActiveSet none;
  if (!problem.convex()) {
    detail::finish(problem, out, kDiskNotConvex, none, nullptr, false, 0);
    return out->status;
  }
  const int n_planes = problem.n_planes();
  bool have_best = false;
  double best_value = 0.0;
  Point best{};
  ActiveSet best_active;
  int evaluated = 0;
  for (int index = hint != nullptr ? -1 : 0;; ++index) {
    const ActiveSet active = index < 0 ? *hint : detail::order_entry(index, n_planes);
    if (active.n_planes < 0) break;
    Point points[2];
    const int count = problem.candidates(active, points);
    for (int c = 0; c < count; ++c) {
      const Point& p = points[c];
      ++evaluated;
      if (!problem.feasible(p.y0, p.y1)) continue;
      if (p.verifiable && problem.dual_feasible(p)) {
        detail::finish(problem, out, kDiskSolved, active, &p, true, evaluated);
        return out->status;
      }
      const double value = problem.objective(p.y0, p.y1);
      if (!have_best || value < best_value) {
        have_best = true;
        best_value = value;
        best = p;
        best_active = active;
      }
    }
  }
  if (!have_best) {
    detail::finish(problem, out, kDiskInfeasible, none, nullptr, false, evaluated);
  } else {
    detail::finish(problem, out, kDiskSolved, best_active, &best, false, evaluated);
  }
  return out->status;
}

}  // namespace hfa_disk

#endif  // HOPOPT_HFA_DISK_QP_HPP
