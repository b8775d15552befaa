// hfa_small_qp.hpp -- exact solver of the propeller QP eq:prop_residual_lsq (header-only, C++17).
//
//     min 1/2 x'Hx + g'x   s.t.   l_i <= C_i x <= u_i   (n <= 3 variables, m <= 4 two-sided rows)
//
// with H symmetric positive definite: in the HFA the 3 thrust deviations dt
// (N) with H = 2 (M'M + lambda I), the box -T_base/3 <= dt_i <= t_max -
// T_base/3 (C rows e_i) and the collective 1'dt <= T_max - T_base (row 1'),
// the data of hfa_propeller_qp_data. The Python controller solves the same
// QP with ProxSuite and hopopt.hfa.polish.polish_qp (the exact optimum on the
// identified active set); this solver returns that optimum directly.
//
// Method, in two stages, each ending at the first working set W (rows at
// their upper or lower bound) whose equality-constrained QP
//   [H C_W'; C_W 0] [x; z_W] = [-g; b_W]
// (Gaussian elimination with partial pivoting: the polish's LU) passes the
// KKT test: every row within kSmallPrimalTolerance of its bounds and every
// multiplier with the sign of its side (z_i >= 0 at an upper bound, <= 0 at
// a lower one, to kSmallDualTolerance * max(1, ||g||_inf) per unit row norm:
// the polish's tolerances). Such a W gives the optimum (KKT conditions are
// sufficient for a convex QP; it is unique as H is positive definite).
//  1. The walk: from the caller's warm set (the previous tick's) or the
//     empty one, drop the most wrong-signed multiplier, else add the most
//     violated row, at most kSmallWalkSteps KKT solves. One solve when the
//     active set did not change since the last tick, a few when it did; it
//     may cycle, hence the cap.
//  2. The enumeration, if the walk found nothing: every admissible W (at
//     most n rows, linearly independent by the polish's Gram-Schmidt test,
//     zero rows never) by size 0, 1, 2, 3, within a size by the base-3 code
//     of the sides (row 0 the lowest digit; digit 1 upper, 2 lower). If
//     round-off lets no set pass (a degenerate optimum with a zero
//     multiplier), the primal-feasible candidate of least objective is
//     returned (kkt_verified false); if none is primal feasible the problem
//     is infeasible (kSmallInfeasible: the caller falls back to dt = 0, as
//     on a ProxSuite failure).
// H not positive definite (Cholesky fails) or non-finite data: kSmallNotConvex.
//
// Work bound (real time): at most kSmallMaxCandidates = 8 + 65 KKT solves
// for n = 3, m = 4 (the walk, then 1 + 4*2 + 6*4 + 4*8 working sets), each
// one (n + |W|) <= 6 square solve (~100 flops) and m row checks. No heap, no exceptions: fixed-size
// stack arrays of at most 6 x 7 doubles.
#ifndef HOPOPT_HFA_SMALL_QP_HPP
#define HOPOPT_HFA_SMALL_QP_HPP

#include <cmath>

namespace hfa_small {

constexpr int kSmallMaxN = 3;
constexpr int kSmallMaxRows = 4;
constexpr int kSmallMaxKkt = 2 * kSmallMaxN;
// = hopopt.hfa.polish.POLISH_PRIMAL_TOLERANCE / POLISH_DUAL_TOLERANCE / POLISH_INDEPENDENCE_TOLERANCE.
constexpr double kSmallPrimalTolerance = 1e-12;
constexpr double kSmallDualTolerance = 1e-12;
constexpr double kSmallIndependenceTolerance = 1e-6;
constexpr int kSmallMaxCodes = 81;  // 3^kSmallMaxRows
constexpr int kSmallWalkSteps = 8;  // stage 1: KKT solves of the active-set walk
constexpr int kSmallMaxCandidates = kSmallWalkSteps + 1 + 4 * 2 + 6 * 4 + 4 * 8;  // + stage 2: every working set

constexpr int kSmallSolved = 0;
constexpr int kSmallInfeasible = 1;
constexpr int kSmallNotConvex = 2;

// A working set: side[i] = +1 (upper bound), -1 (lower bound) or 0.
struct ActiveSet {
  int side[kSmallMaxRows] = {0, 0, 0, 0};
};

struct Result {
  double x[kSmallMaxN] = {0.0, 0.0, 0.0};
  double z[kSmallMaxRows] = {0.0, 0.0, 0.0, 0.0};  // ProxSuite's convention: H x + g + C'z = 0
  int status = kSmallNotConvex;
  ActiveSet active;
  bool kkt_verified = false;
  int candidates = 0;  // working sets whose KKT system was solved
  int stage = 0;       // where the point came from: 1 the walk, 2 the enumeration (0: none)
  double objective = 0.0;
};

namespace detail {

// Solve the (size x size) system K s = r in place by Gaussian elimination with partial pivoting; false when singular.
inline bool solve_square(double K[kSmallMaxKkt][kSmallMaxKkt], double* r, int size) {
  for (int c = 0; c < size; ++c) {
    int pivot = c;
    double largest = std::fabs(K[c][c]);
    for (int i = c + 1; i < size; ++i) {
      if (std::fabs(K[i][c]) > largest) {
        largest = std::fabs(K[i][c]);
        pivot = i;
      }
    }
    if (!(largest > 0.0)) return false;
    if (pivot != c) {
      for (int j = 0; j < size; ++j) {
        const double t = K[c][j];
        K[c][j] = K[pivot][j];
        K[pivot][j] = t;
      }
      const double t = r[c];
      r[c] = r[pivot];
      r[pivot] = t;
    }
    for (int i = c + 1; i < size; ++i) {
      const double f = K[i][c] / K[c][c];
      if (f == 0.0) continue;
      for (int j = c; j < size; ++j) K[i][j] -= f * K[c][j];
      r[i] -= f * r[c];
    }
  }
  for (int i = size - 1; i >= 0; --i) {
    double s = r[i];
    for (int j = i + 1; j < size; ++j) s -= K[i][j] * r[j];
    r[i] = s / K[i][i];
    if (!std::isfinite(r[i])) return false;
  }
  return true;
}

class Problem {
 public:
  // H (n x n) and C (m x n) column-major (CasADi's layout).
  Problem(int n, int m, const double* H, const double* g, const double* C, const double* l, const double* u)
      : n_(n), m_(m) {
    for (int a = 0; a < n; ++a) {
      for (int b = 0; b < n; ++b) H_[a][b] = H[a + n * b];
      g_[a] = g[a];
    }
    for (int i = 0; i < m; ++i) {
      double squares = 0.0;
      for (int j = 0; j < n; ++j) {
        C_[i][j] = C[i + m * j];
        squares += C_[i][j] * C_[i][j];
      }
      norms_[i] = std::sqrt(squares);
      l_[i] = l[i];
      u_[i] = u[i];
    }
    double g_max = 1.0;
    for (int a = 0; a < n; ++a) g_max = std::fabs(g_[a]) > g_max ? std::fabs(g_[a]) : g_max;
    dual_tolerance_ = kSmallDualTolerance * g_max;
  }

  // Finite data and H positive definite (Cholesky succeeds).
  bool convex() const {
    for (int a = 0; a < n_; ++a) {
      if (!std::isfinite(g_[a])) return false;
      for (int b = 0; b < n_; ++b) {
        if (!std::isfinite(H_[a][b])) return false;
      }
    }
    for (int i = 0; i < m_; ++i) {
      if (!(std::isfinite(l_[i]) && std::isfinite(u_[i]) && std::isfinite(norms_[i]))) return false;
    }
    double L[kSmallMaxN][kSmallMaxN] = {};
    for (int j = 0; j < n_; ++j) {
      double d = H_[j][j];
      for (int k = 0; k < j; ++k) d -= L[j][k] * L[j][k];
      if (!(d > 0.0)) return false;
      L[j][j] = std::sqrt(d);
      for (int i = j + 1; i < n_; ++i) {
        double s = 0.5 * (H_[i][j] + H_[j][i]);
        for (int k = 0; k < j; ++k) s -= L[i][k] * L[j][k];
        L[i][j] = s / L[j][j];
      }
    }
    return true;
  }

  // The rows of a working set, or false when it is not admissible (too many, a zero row, dependent rows).
  bool rows(const ActiveSet& w, int* row, int* side, int* k) const {
    *k = 0;
    double basis[kSmallMaxN][kSmallMaxN];
    for (int i = 0; i < m_; ++i) {
      if (w.side[i] == 0) continue;
      if (*k >= n_ || !(norms_[i] > 0.0)) return false;
      // Gram-Schmidt residual of the unit row against the rows before (the polish's independence test).
      double v[kSmallMaxN];
      for (int j = 0; j < n_; ++j) v[j] = C_[i][j] / norms_[i];
      for (int b = 0; b < *k; ++b) {
        double d = 0.0;
        for (int j = 0; j < n_; ++j) d += basis[b][j] * v[j];
        for (int j = 0; j < n_; ++j) v[j] -= d * basis[b][j];
      }
      double squares = 0.0;
      for (int j = 0; j < n_; ++j) squares += v[j] * v[j];
      const double length = std::sqrt(squares);
      if (!(length > kSmallIndependenceTolerance)) return false;
      for (int j = 0; j < n_; ++j) basis[*k][j] = v[j] / length;
      row[*k] = i;
      side[*k] = w.side[i];
      ++*k;
    }
    for (int i = 0; i < m_; ++i) {
      if (w.side[i] != 0 && !(w.side[i] == 1 || w.side[i] == -1)) return false;
    }
    return true;
  }

  // The equality-constrained QP of a working set: x and z (full length m); false when singular.
  bool equality_qp(const int* row, const int* side, int k, double* x, double* z) const {
    const int size = n_ + k;
    double K[kSmallMaxKkt][kSmallMaxKkt] = {};
    double r[kSmallMaxKkt] = {};
    for (int a = 0; a < n_; ++a) {
      for (int b = 0; b < n_; ++b) K[a][b] = H_[a][b];
      r[a] = -g_[a];
    }
    for (int j = 0; j < k; ++j) {
      for (int b = 0; b < n_; ++b) {
        K[n_ + j][b] = C_[row[j]][b];
        K[b][n_ + j] = C_[row[j]][b];
      }
      r[n_ + j] = side[j] > 0 ? u_[row[j]] : l_[row[j]];
    }
    if (!solve_square(K, r, size)) return false;
    for (int a = 0; a < n_; ++a) x[a] = r[a];
    for (int i = 0; i < m_; ++i) z[i] = 0.0;
    for (int j = 0; j < k; ++j) z[row[j]] = r[n_ + j];
    return true;
  }

  bool primal_feasible(const double* x) const {
    for (int i = 0; i < m_; ++i) {
      double value = 0.0;
      for (int j = 0; j < n_; ++j) value += C_[i][j] * x[j];
      if (value - u_[i] > kSmallPrimalTolerance || l_[i] - value > kSmallPrimalTolerance) return false;
    }
    return true;
  }

  // The working row with the most wrong-signed multiplier (per unit row norm), -1 when none is below -tol.
  int worst_multiplier(const ActiveSet& w, const double* z) const {
    int worst = -1;
    double value = -dual_tolerance_;
    for (int i = 0; i < m_; ++i) {
      if (w.side[i] == 0) continue;
      const double signed_norm = w.side[i] * z[i] * norms_[i];
      if (signed_norm < value) {
        value = signed_norm;
        worst = i;
      }
    }
    return worst;
  }

  // The most violated row off the working set and the side it breaks, -1 when all hold to the tolerance.
  int worst_violation(const ActiveSet& w, const double* x, int* side) const {
    int worst = -1;
    double value = kSmallPrimalTolerance;
    for (int i = 0; i < m_; ++i) {
      if (w.side[i] != 0) continue;
      double r = 0.0;
      for (int j = 0; j < n_; ++j) r += C_[i][j] * x[j];
      if (r - u_[i] > value) {
        value = r - u_[i];
        worst = i;
        *side = 1;
      }
      if (l_[i] - r > value) {
        value = l_[i] - r;
        worst = i;
        *side = -1;
      }
    }
    return worst;
  }

  bool dual_feasible(const ActiveSet& w, const double* z) const {
    for (int i = 0; i < m_; ++i) {
      if (w.side[i] != 0 && w.side[i] * z[i] * norms_[i] < -dual_tolerance_) return false;
    }
    return true;
  }

  double objective(const double* x) const {
    double value = 0.0;
    for (int a = 0; a < n_; ++a) {
      double hx = 0.0;
      for (int b = 0; b < n_; ++b) hx += H_[a][b] * x[b];
      value += x[a] * (0.5 * hx + g_[a]);
    }
    return value;
  }

  int m() const { return m_; }

 private:
  int n_, m_;
  double H_[kSmallMaxN][kSmallMaxN] = {};
  double g_[kSmallMaxN] = {};
  double C_[kSmallMaxRows][kSmallMaxN] = {};
  double l_[kSmallMaxRows] = {}, u_[kSmallMaxRows] = {}, norms_[kSmallMaxRows] = {};
  double dual_tolerance_ = 0.0;
};

inline ActiveSet decode(int code, int m, int* size) {
  ActiveSet w;
  *size = 0;
  for (int i = 0; i < m; ++i) {
    const int digit = code % 3;
    code /= 3;
    w.side[i] = digit == 0 ? 0 : (digit == 1 ? 1 : -1);
    *size += digit != 0;
  }
  return w;
}

}  // namespace detail

// solve_small_qp: n <= 3 variables, m <= 4 rows; H (n x n) and C (m x n) column-major; warm (may be NULL): the
// walk's first working set (a wrong one costs steps, never the result). Fills *out; returns out->status.
inline int solve_small_qp(int n, int m, const double* H, const double* g, const double* C, const double* l, const double* u,
                          const ActiveSet* warm, Result* out) {
  out->status = kSmallNotConvex;
  out->kkt_verified = false;
  out->candidates = 0;
  out->stage = 0;
  out->objective = 0.0;
  for (int a = 0; a < kSmallMaxN; ++a) out->x[a] = 0.0;
  for (int i = 0; i < kSmallMaxRows; ++i) out->z[i] = 0.0;
  out->active = ActiveSet();
  if (n < 1 || n > kSmallMaxN || m < 0 || m > kSmallMaxRows) return out->status;
  const detail::Problem problem(n, m, H, g, C, l, u);
  if (!problem.convex()) return out->status;
  // Stage 1, the walk: from the warm set (else the empty one), drop the most wrong-signed multiplier or
  // add the most violated row, at most kSmallWalkSteps KKT solves; a KKT point ends it (the optimum).
  {
    ActiveSet w = warm != nullptr ? *warm : ActiveSet();
    for (int step = 0; step < kSmallWalkSteps; ++step) {
      int row[kSmallMaxN], side[kSmallMaxN], k = 0;
      if (!problem.rows(w, row, side, &k)) break;
      double x[kSmallMaxN], z[kSmallMaxRows];
      ++out->candidates;
      if (!problem.equality_qp(row, side, k, x, z)) break;
      const int drop = problem.worst_multiplier(w, z);
      int add_side = 0;
      const int add = drop < 0 ? problem.worst_violation(w, x, &add_side) : -1;
      if (drop < 0 && add < 0) {
        for (int a = 0; a < n; ++a) out->x[a] = x[a];
        for (int i = 0; i < m; ++i) out->z[i] = z[i];
        out->active = w;
        out->kkt_verified = true;
        out->stage = 1;
        out->objective = problem.objective(x);
        out->status = kSmallSolved;
        return out->status;
      }
      if (drop >= 0) {
        w.side[drop] = 0;
      } else if (k < n) {
        w.side[add] = add_side;
      } else {
        break;  // full working set and a violated row: leave it to the enumeration
      }
    }
  }
  // Stage 2, the enumeration (exact whatever the walk did).
  int codes = 1;
  for (int i = 0; i < m; ++i) codes *= 3;
  bool have_best = false;
  double best_value = 0.0, best_x[kSmallMaxN] = {}, best_z[kSmallMaxRows] = {};
  ActiveSet best_set;
  // Working sets of size 0, 1, ..., n in code order.
  for (int pass = 0; pass <= n; ++pass) {
    for (int code = 0; code < codes; ++code) {
      int size = 0;
      const ActiveSet w = detail::decode(code, m, &size);
      if (size != pass) continue;
      int row[kSmallMaxN], side[kSmallMaxN], k = 0;
      if (!problem.rows(w, row, side, &k)) continue;
      double x[kSmallMaxN], z[kSmallMaxRows];
      ++out->candidates;
      if (!problem.equality_qp(row, side, k, x, z)) continue;
      if (!problem.primal_feasible(x)) continue;
      if (problem.dual_feasible(w, z)) {
        for (int a = 0; a < n; ++a) out->x[a] = x[a];
        for (int i = 0; i < m; ++i) out->z[i] = z[i];
        out->active = w;
        out->kkt_verified = true;
        out->stage = 2;
        out->objective = problem.objective(x);
        out->status = kSmallSolved;
        return out->status;
      }
      const double value = problem.objective(x);
      if (!have_best || value < best_value) {
        have_best = true;
        best_value = value;
        for (int a = 0; a < n; ++a) best_x[a] = x[a];
        for (int i = 0; i < m; ++i) best_z[i] = z[i];
        best_set = w;
      }
    }
  }
  if (!have_best) {
    out->status = kSmallInfeasible;
    return out->status;
  }
  for (int a = 0; a < n; ++a) out->x[a] = best_x[a];
  for (int i = 0; i < m; ++i) out->z[i] = best_z[i];
  out->active = best_set;
  out->objective = best_value;
  out->stage = 2;
  out->status = kSmallSolved;
  return out->status;
}

}  // namespace hfa_small

#endif  // HOPOPT_HFA_SMALL_QP_HPP
