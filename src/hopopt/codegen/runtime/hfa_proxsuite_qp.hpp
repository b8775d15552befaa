// hfa_proxsuite_qp.hpp -- the HFA_SOLVER=proxsuite build's QP path: ProxSuite's dense solver and the solution polish.
//
// hopopt.hfa.allocation._DenseQP (init on the first solve, then update +
// warm-started solve, one cold retry, non-finite data refused) and
// hopopt.hfa.polish.polish_qp, step for step: the reference the exact
// solvers of the default build (hfa_disk_qp.hpp, hfa_small_qp.hpp) are
// tested against. Included by hfa_runtime.cpp only when HFA_SOLVER_PROXSUITE
// is defined to 1 (build.sh: HFA_SOLVER=proxsuite; CMake: -DHFA_SOLVER=proxsuite).
// ProxSuite's small solver temporaries are served by the workspace arena
// (hfa_arena.h); the polish uses fixed-size stack storage.
#ifndef HOPOPT_HFA_PROXSUITE_QP_HPP
#define HOPOPT_HFA_PROXSUITE_QP_HPP

#include <algorithm>
#include <cmath>

#include <Eigen/LU>
#include <proxsuite/proxqp/dense/dense.hpp>

#include "hfa_config.h"

namespace hfa_proxsuite {

namespace pq = proxsuite::proxqp;
using RowMat = pq::dense::Mat<double>;  // row-major dynamic (ProxSuite's layout)
using Vec = pq::dense::Vec<double>;

constexpr int kStanceN = 2;
constexpr int kStanceNIn = HFA_STANCE_N_IN;
constexpr int kPropN = 3;
constexpr int kPropNIn = 4;

inline bool all_finite(const double* x, int n) {
  for (int i = 0; i < n; ++i) {
    if (!std::isfinite(x[i])) return false;
  }
  return true;
}

// ---------------------------------------------------------------------------
// Solution polishing: hopopt.hfa.polish.polish_qp / _polish, step for step
// (same working-set rule, candidate order, independence test, drop/add
// decisions and tolerances; see the Python docstring for the why). Only the
// arithmetic of the KKT solve differs (Eigen's PartialPivLU here, LAPACK's
// dgesv there: both LU with partial pivoting), so the two agree to rounding
// times the KKT condition number (<= ~1e5 here). Everything lives in
// fixed-size storage on the stack: no heap allocation.
// ---------------------------------------------------------------------------

constexpr int kMaxN = 3;  // variables of the larger QP (the rotor QP)
constexpr int kMaxRows = kStanceNIn > kPropNIn ? kStanceNIn : kPropNIn;
constexpr int kMaxKkt = 2 * kMaxN;  // n + at most n independent active rows
static_assert(kStanceN <= kMaxN && kPropN <= kMaxN, "polish storage too small");

// = hopopt.hfa.allocation.POLISH_PRIMAL_TOLERANCE / POLISH_DUAL_TOLERANCE /
// POLISH_INDEPENDENCE_TOLERANCE (tests/test_codegen_onboard.py checks them).
constexpr double kPolishPrimalTolerance = 1e-12;
constexpr double kPolishDualTolerance = 1e-12;
constexpr double kPolishIndependenceTolerance = 1e-6;
// = hopopt.hfa.allocation.INFEASIBILITY_TOLERANCE (ProxSuite's eps_primal_inf / eps_dual_inf).
constexpr double kInfeasibilityTolerance = 1e-12;

using KktMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::ColMajor, kMaxKkt, kMaxKkt>;
using KktVector = Eigen::Matrix<double, Eigen::Dynamic, 1, Eigen::ColMajor, kMaxKkt, 1>;

// Orthonormal basis of the working set's row space (modified Gram-Schmidt).
struct RowBasis {
  double q[kMaxN][kMaxN];
  int size = 0;
  int n = 0;

  // _unit_residual: the unit residual of row i of C (norm `norm` > 0) against
  // the basis in `out`; false when it keeps no more than the independence
  // tolerance (dependent).
  bool residual(const RowMat& C, int i, double norm, double* out) const {
    double v[kMaxN];
    for (int j = 0; j < n; ++j) v[j] = C(i, j) / norm;
    for (int b = 0; b < size; ++b) {
      double d = 0.0;
      for (int j = 0; j < n; ++j) d += q[b][j] * v[j];
      for (int j = 0; j < n; ++j) v[j] = v[j] - d * q[b][j];
    }
    double squares = 0.0;
    for (int j = 0; j < n; ++j) squares += v[j] * v[j];
    const double length = std::sqrt(squares);
    if (!(length > kPolishIndependenceTolerance)) return false;
    for (int j = 0; j < n; ++j) out[j] = v[j] / length;
    return true;
  }

  void append(const double* unit) {
    for (int j = 0; j < n; ++j) q[size][j] = unit[j];
    ++size;
  }
};

// polish_qp: exact optimum of min 1/2 x'Hx + g'x s.t. l <= Cx <= u from
// ProxSuite's (x, z). Working-set row i with side s (+1 upper, -1 lower) is
// a_i'x <= b_i with a_i = s C_i and multiplier w_i = s z_i >= 0. Everything
// is stack storage of fixed maximum size.
class Polisher {
 public:
  Polisher(const RowMat& H, const Vec& g, const RowMat& C, const Vec& l, const Vec& u)
      : H_(H), g_(g), C_(C), l_(l), u_(u), n_(static_cast<int>(H.rows())), m_(static_cast<int>(C.rows())) {
    basis_.n = n_;
    for (int i = 0; i < m_; ++i) {
      double squares = 0.0;
      for (int j = 0; j < n_; ++j) squares += C_(i, j) * C_(i, j);
      norms_[i] = std::sqrt(squares);
    }
    double g_max = 1.0;
    for (int j = 0; j < n_; ++j) {
      g_max = std::max(g_max, std::fabs(g_(j)));
      minus_g_[j] = -g_(j);
    }
    dual_tolerance_ = kPolishDualTolerance * g_max;
    budget_ = 4 * (n_ + m_);
  }

  // True with the polished point in x_out when accepted; x_out untouched otherwise.
  bool run(const Vec& x, const Vec& z, double* x_out) {
    // 1. working set by OSQP's rule (slack below the multiplier), largest |z| first
    int candidate_row[kMaxRows], candidate_side[kMaxRows], n_candidates = 0;
    double candidate_key[kMaxRows];
    for (int i = 0; i < m_; ++i) {
      double value = 0.0;
      for (int j = 0; j < n_; ++j) value += C_(i, j) * x(j);
      int side;
      if (u_(i) - value < z(i)) {
        side = 1;
      } else if (value - l_(i) < -z(i)) {
        side = -1;
      } else {
        continue;
      }
      if (!(norms_[i] > 0.0)) continue;
      // insertion sort on (-|z_i|, i): i increases, so equal keys stay in index order
      const double key = -std::fabs(z(i));
      int at = n_candidates;
      while (at > 0 && candidate_key[at - 1] > key) {
        candidate_key[at] = candidate_key[at - 1];
        candidate_row[at] = candidate_row[at - 1];
        candidate_side[at] = candidate_side[at - 1];
        --at;
      }
      candidate_key[at] = key;
      candidate_row[at] = i;
      candidate_side[at] = side;
      ++n_candidates;
    }
    for (int c = 0; c < n_candidates && k_ < n_; ++c) {
      const int i = candidate_row[c];
      double unit[kMaxN];
      if (basis_.residual(C_, i, norms_[i], unit)) {
        basis_.append(unit);
        working_row_[k_] = i;
        working_side_[k_] = candidate_side[c];
        ++k_;
      }
    }

    double x_working[kMaxN], w[kMaxN];
    bool ok = equality_qp(x_working, w);
    while (ok) {
      // 3. the most violated row (first one on ties); none beyond the tolerance: accept
      double violation = -INFINITY;
      int p = -1, side_p = 0;
      for (int i = 0; i < m_; ++i) {
        double value = 0.0;
        for (int j = 0; j < n_; ++j) value += C_(i, j) * x_working[j];
        const double over = value - u_(i), under = l_(i) - value;
        if (over > violation) {
          violation = over;
          p = i;
          side_p = 1;
        }
        if (under > violation) {
          violation = under;
          p = i;
          side_p = -1;
        }
      }
      if (violation <= kPolishPrimalTolerance) {
        for (int j = 0; j < n_; ++j) x_out[j] = x_working[j];
        for (int i = 0; i < m_; ++i) active_[i] = 0;
        for (int j = 0; j < k_; ++j) active_[working_row_[j]] = working_side_[j];
        return true;
      }
      if (!(norms_[p] > 0.0)) return false;  // a constant row out of its bounds
      for (int j = 0; j < k_; ++j) {
        if (working_row_[j] == p) return false;  // a working row out of its bound
      }
      // 4. Goldfarb-Idnani: raise w_p from 0 along the dual path keeping the
      // working rows active; a working multiplier reaching 0 first leaves.
      double a_p[kMaxN], minus_a_p[kMaxN], unit_p[kMaxN], zeros[kMaxN] = {};
      for (int j = 0; j < n_; ++j) {
        a_p[j] = side_p * C_(p, j);
        minus_a_p[j] = -a_p[j];
      }
      bool independent_p = basis_.residual(C_, p, norms_[p], unit_p);
      while (true) {
        if (solves_ >= budget_) return false;
        if (!solve_kkt(minus_a_p, zeros)) return false;
        double d[kMaxN], r[kMaxN];
        for (int j = 0; j < n_; ++j) d[j] = solution_(j);
        for (int j = 0; j < k_; ++j) r[j] = working_side_[j] * solution_(n_ + j);
        double a_d = 0.0;
        for (int j = 0; j < n_; ++j) a_d += a_p[j] * d[j];
        const double curvature = -a_d;  // d'Hd > 0 unless a_p depends on the working rows
        const double t_full = independent_p && curvature > 0.0 ? violation / curvature : INFINITY;
        double t_partial = INFINITY;
        int blocking = -1;
        for (int j = 0; j < k_; ++j) {
          if (r[j] < 0.0) {
            const double t = std::max(w[j], 0.0) / -r[j];
            if (t < t_partial) {
              t_partial = t;
              blocking = j;
            }
          }
        }
        if (t_full == INFINITY && t_partial == INFINITY) return false;  // infeasible
        if (t_partial < t_full) {
          for (int j = 0; j < k_; ++j) w[j] = w[j] + t_partial * r[j];
          violation -= t_partial * curvature;
          remove(blocking, w);
          if (!rebuild_basis()) return false;
          independent_p = basis_.residual(C_, p, norms_[p], unit_p);
          continue;
        }
        working_row_[k_] = p;
        working_side_[k_] = side_p;
        ++k_;
        basis_.append(unit_p);
        break;
      }
      ok = equality_qp(x_working, w);  // the exact point of the new working set
    }
    return false;
  }

  // PolishResult.active of an accepted polish: +1 upper / -1 lower / 0 per row.
  const int* active() const { return active_; }

 private:
  // [H C_W'; C_W 0] [top; bottom unknowns] = [top; bottom] by LU with partial pivoting.
  bool solve_kkt(const double* top, const double* bottom) {
    ++solves_;
    const int size = n_ + k_;
    K_.setZero(size, size);
    rhs_.resize(size);
    for (int a = 0; a < n_; ++a) {
      for (int b = 0; b < n_; ++b) K_(a, b) = H_(a, b);
      rhs_(a) = top[a];
    }
    for (int j = 0; j < k_; ++j) {
      const int i = working_row_[j];
      for (int b = 0; b < n_; ++b) {
        K_(n_ + j, b) = C_(i, b);
        K_(b, n_ + j) = C_(i, b);
      }
      rhs_(n_ + j) = bottom[j];
    }
    const Eigen::PartialPivLU<KktMatrix> lu(K_);
    solution_ = lu.solve(rhs_);
    for (int a = 0; a < size; ++a) {
      if (!std::isfinite(solution_(a))) return false;  // singular (dgesv's info != 0 in Python)
    }
    return true;
  }

  // 2. x and w of the equality-constrained QP on the working set, dropping the
  // most wrong-signed multiplier (per unit row norm) until none is left.
  bool equality_qp(double* x_working, double* w) {
    while (solves_ < budget_) {
      double bounds[kMaxN];
      for (int j = 0; j < k_; ++j) bounds[j] = working_side_[j] > 0 ? u_(working_row_[j]) : l_(working_row_[j]);
      if (!solve_kkt(minus_g_, bounds)) return false;
      double worst = -dual_tolerance_;
      int worst_j = -1;
      for (int j = 0; j < k_; ++j) {
        w[j] = working_side_[j] * solution_(n_ + j);
        if (w[j] * norms_[working_row_[j]] < worst) {
          worst = w[j] * norms_[working_row_[j]];
          worst_j = j;
        }
      }
      if (worst_j < 0) {
        for (int j = 0; j < n_; ++j) x_working[j] = solution_(j);
        return true;
      }
      remove(worst_j, w);
      if (!rebuild_basis()) return false;
    }
    return false;
  }

  void remove(int j_remove, double* w) {
    for (int j = j_remove; j + 1 < k_; ++j) {
      working_row_[j] = working_row_[j + 1];
      working_side_[j] = working_side_[j + 1];
      w[j] = w[j + 1];
    }
    --k_;
  }

  // A subset of independent rows is independent (the residuals only grow):
  // cannot fail but for round-off.
  bool rebuild_basis() {
    basis_.size = 0;
    for (int j = 0; j < k_; ++j) {
      double unit[kMaxN];
      if (!basis_.residual(C_, working_row_[j], norms_[working_row_[j]], unit)) return false;
      basis_.append(unit);
    }
    return true;
  }

  const RowMat& H_;
  const Vec& g_;
  const RowMat& C_;
  const Vec& l_;
  const Vec& u_;
  const int n_, m_;
  double norms_[kMaxRows];
  double minus_g_[kMaxN];
  double dual_tolerance_ = 0.0;
  int budget_ = 0;
  int solves_ = 0;
  int working_row_[kMaxN] = {};
  int active_[kMaxRows] = {};
  int working_side_[kMaxN] = {};
  int k_ = 0;
  RowBasis basis_;
  KktMatrix K_;
  KktVector rhs_, solution_;
};

// active_out (C.rows()): the accepted working set (+1 / -1 / 0 per row), untouched when rejected.
inline bool polish_qp(const RowMat& H, const Vec& g, const RowMat& C, const Vec& l, const Vec& u, const Vec& x, const Vec& z,
                      double* x_out, int* active_out) {
  Polisher polisher(H, g, C, l, u);
  if (!polisher.run(x, z, x_out)) return false;
  for (int i = 0; i < static_cast<int>(C.rows()); ++i) active_out[i] = polisher.active()[i];
  return true;
}

// A ProxSuite dense QP allocated once; init on the first solve, then update +
// warm-started solve, then polish_qp (hopopt.hfa.allocation._DenseQP).
struct DenseQP {
  pq::dense::QP<double> qp;
  RowMat H, C;
  Vec g, l, u;
  bool initialized = false;
  bool polish_failed = false;  // last solve: solved, but the polish was rejected
  bool non_finite = false;     // last solve: the data were not finite (not handed to ProxSuite)
  bool has_active = false;     // last solve: an accepted polish's working set is in `active`
  int active[kMaxRows] = {};
  int n, n_in;

  DenseQP(int n_, int n_in_, double eps_abs, int max_iter)
      : qp(n_, 0, n_in_), H(n_, n_), C(n_in_, n_), g(n_), l(n_in_), u(n_in_), n(n_), n_in(n_in_) {
    qp.settings.eps_abs = eps_abs;
    qp.settings.eps_rel = 0.0;
    qp.settings.max_iter = max_iter;
    qp.settings.initial_guess = pq::InitialGuessStatus::WARM_START_WITH_PREVIOUS_RESULT;
    qp.settings.verbose = false;
    qp.settings.eps_primal_inf = kInfeasibilityTolerance;  // as in Python: feasible by construction
    qp.settings.eps_dual_inf = kInfeasibilityTolerance;
    H.setZero();
    C.setZero();
    g.setZero();
    l.setZero();
    u.setZero();
  }

  void reset() { initialized = false; }

  // CasADi outputs are column-major: transpose into the row-major buffers.
  void load(const double* H_cm, const double* g_, const double* C_cm, const double* l_, const double* u_) {
    for (int j = 0; j < n; ++j) {
      for (int i = 0; i < n; ++i) H(i, j) = H_cm[i + n * j];
      for (int i = 0; i < n_in; ++i) C(i, j) = C_cm[i + n_in * j];
      g(j) = g_[j];
    }
    for (int i = 0; i < n_in; ++i) {
      l(i) = l_[i];
      u(i) = u_[i];
    }
  }

  // Returns true with x in `x_out` on success (polished, or ProxSuite's own x
  // with polish_failed set); status/iterations always set.
  bool solved() const {
    bool ok = qp.results.info.status == pq::QPSolverOutput::PROXQP_SOLVED;
    for (int i = 0; ok && i < n; ++i) ok = std::isfinite(qp.results.x(i));
    return ok;
  }

  void cold_solve(const pq::dense::MatRef<double>& H_ref, const pq::dense::VecRef<double>& g_ref,
                  const pq::dense::MatRef<double>& C_ref, const pq::dense::VecRef<double>& l_ref,
                  const pq::dense::VecRef<double>& u_ref) {
    // A cold start must not depend on what the workspace solved before
    // (reset -> reproducible runs; failure -> no garbage warm start).
    qp.settings.initial_guess = pq::InitialGuessStatus::NO_INITIAL_GUESS;
    qp.init(H_ref, g_ref, proxsuite::nullopt, proxsuite::nullopt, C_ref, l_ref, u_ref);
    qp.solve();
    qp.settings.initial_guess = pq::InitialGuessStatus::WARM_START_WITH_PREVIOUS_RESULT;
    initialized = true;
  }

  bool solve(double* x_out, int* iterations) {
    const pq::dense::MatRef<double> H_ref(H), C_ref(C);
    const pq::dense::VecRef<double> g_ref(g), l_ref(l), u_ref(u);
    polish_failed = false;
    non_finite = false;
    has_active = false;
    if (!(all_finite(H.data(), n * n) && all_finite(g.data(), n) && all_finite(C.data(), n_in * n) &&
          all_finite(l.data(), n_in) && all_finite(u.data(), n_in))) {
      // Non-finite data (an overflowed intermediate): ProxSuite would run to
      // max_iter on it, for seconds; fail at once, as in Python.
      *iterations = 0;
      initialized = false;
      non_finite = true;
      return false;
    }
    const bool warm = initialized;
    if (warm) {
      // The Python controller calls update(H=, g=, C=, l=, u=). ProxSuite's
      // update copies g, l and u through `.eval()`, which makes heap
      // temporaries; writing them into the model directly is exactly what
      // that copy does (dense::update only assigns them), so pass H and C
      // alone (they are assigned without temporaries and still trigger the
      // refactorization, as H and C did).
      qp.model.g = g;
      qp.model.l = l;
      qp.model.u = u;
      qp.update(H_ref, proxsuite::nullopt, proxsuite::nullopt, proxsuite::nullopt, C_ref, proxsuite::nullopt,
                proxsuite::nullopt);
      qp.solve();
    } else {
      cold_solve(H_ref, g_ref, C_ref, l_ref, u_ref);
    }
    *iterations = static_cast<int>(qp.results.info.iter);
    bool ok = solved();
    if (!ok && warm) {
      // ProxSuite sometimes reports a feasible-by-construction QP infeasible
      // from a warm start; one retry from scratch, exactly as in Python.
      cold_solve(H_ref, g_ref, C_ref, l_ref, u_ref);
      *iterations += static_cast<int>(qp.results.info.iter);
      ok = solved();
    }
    if (!ok) {
      initialized = false;  // do not warm-start from a failed solve
      return false;
    }
    // The warm start stays ProxSuite's own iterate (qp.results untouched), as in Python.
    if (polish_qp(H, g, C, l, u, qp.results.x, qp.results.z, x_out, active)) {
      has_active = true;
    } else {
      polish_failed = true;
      for (int i = 0; i < n; ++i) x_out[i] = qp.results.x(i);
    }
    return true;
  }
};


}  // namespace hfa_proxsuite

#endif  // HOPOPT_HFA_PROXSUITE_QP_HPP
