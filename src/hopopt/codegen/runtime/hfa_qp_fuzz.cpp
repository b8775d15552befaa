// hfa_qp_fuzz.cpp -- seeded comparison of the exact QP solvers with the ProxSuite reference (test driver, not needed onboard).
//
// The default onboard build solves the two HFA QPs with the exact small
// solvers (hfa_disk_qp.hpp: eq:stance_force_qp on the friction disk;
// hfa_small_qp.hpp: eq:prop_residual_lsq), the HFA_SOLVER=proxsuite build
// with the Python controller's sequence (hfa_proxsuite_qp.hpp: ProxSuite
// dense + the active-set polish, + the disk finish for the stance QP). This
// driver draws random QPs of both kinds -- plausible ones shaped like the
// controller's scaled data, infeasible ones and degenerate ones -- solves each
// both ways and counts every disagreement:
//
//   hfa_qp_fuzz [--count N] [--seed S] [--tolerance X] [--max-iter N] [--corrupt]
//
// (--count N: N stance and N propeller cases; --max-iter: ProxSuite's in the
// reference, default 200: feasible cases take < 50 iterations, infeasible
// ones run to the cap, so it bounds their cost.)
//
// Stance cases (y in R^2, radius mu, 3 two-sided torque rows; ProxSuite sees
// them with the circumscribed polygon of HFA_STANCE_N_IN - 3 sides, rows
// n_k y <= mu, as hfa_stance_qp_data poses them):
//   plausible   H = 2 A'A / s-like (random, condition up to 1e4), a feasible set around a random point of the disk
//   infeasible  one torque half-plane beyond the disk (every point violates it)
//   degenerate  parallel rows, a zero row, an equality row (l = u), a line tangent to the circle (or only its
//               tangent point feasible), g = 0,
//               tiny curvature (H ~ 1e-10: the QP at f_cz ~ 0), the optimum on a vertex
// Propeller cases (dt in R^3, box + collective):
//   plausible   H = 2 (M'M + lambda I) with random M (2 x 3) and lambda in {1e-6, 1e-3, 1}, the box and the collective
//               of the robot's scale (N), residuals up to 3x the authority
//   infeasible  collective upper bound below the sum of the lower bounds
//   degenerate  a fixed thrust (l_i = u_i), g = 0, the unconstrained optimum exactly on a bound
//
// A pair agrees when both report the same outcome (solved / not) and, when
// solved, the points differ by at most --tolerance (default 1e-9) times
// max(1, |x|_inf) (dimensionless y; N for dt). A propeller QP the exact
// solver solves but ProxSuite gives up on (max_iter, or a false
// PRIMAL_INFEASIBLE on ill-conditioned data) is retried with ProxSuite's
// infeasibility tests off and 100 times the iterations (counted:
// reference_retried) before it counts as a disagreement. The exact solvers
// are warm-started as onboard, from the previous case's active set (an
// unrelated case: mostly a wrong start, so the walk and the enumeration
// after it both run). Reference cases whose polish
// was rejected (ProxSuite's own point, good to eps_abs only) are counted and
// not compared. Also counted: the branch of each exact result (interior,
// disk, one plane, disk + plane, two planes, least-objective fallback,
// infeasible, not convex; for the small solver the working-set size), so a
// test can see every branch taken. --corrupt perturbs every 100th exact
// point by 1e-6 before the comparison (a test of the driver itself). Prints
// one JSON object.
//
// Generator: splitmix64 (deterministic for a seed on every platform).

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include "hfa_config.h"
#include "hfa_disk_qp.hpp"
#include "hfa_proxsuite_qp.hpp"
#include "hfa_small_qp.hpp"

namespace {

struct Rng {
  uint64_t state;
  explicit Rng(uint64_t seed) : state(seed) {}
  uint64_t next() {
    uint64_t z = (state += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
  }
  double uniform() { return static_cast<double>(next() >> 11) * 0x1.0p-53; }
  double range(double a, double b) { return a + (b - a) * uniform(); }
  int below(int n) { return static_cast<int>(next() % static_cast<uint64_t>(n)); }
  double normal() {
    double u = uniform();
    while (u <= 0.0) u = uniform();
    return std::sqrt(-2.0 * std::log(u)) * std::cos(6.283185307179586 * uniform());
  }
};

constexpr int kSides = HFA_STANCE_N_IN - 3;
constexpr int kNIn = HFA_STANCE_N_IN;
constexpr double kPi = 3.141592653589793;

struct Counts {
  long long cases = 0, compared = 0, mismatches = 0, status_mismatches = 0, reference_polish_failed = 0, reference_retried = 0;
  long long solved = 0, infeasible = 0, not_convex = 0, unverified = 0;
  long long classes[3] = {0, 0, 0};
  double max_difference = 0.0;
};

// Stance data, column-major as hfa_stance_qp_data writes them: H (2 x 2), g, C (kNIn x 2), l, u.
struct StanceCase {
  double H[4], g[2], C[kNIn * 2], l[kNIn], u[kNIn];
};

void random_pd2(Rng& rng, double scale, double* H) {
  // A'A with A = diag(1, c) rotated: condition c^2 up to 1e4.
  const double c = std::pow(10.0, rng.range(-2.0, 0.0)), angle = rng.range(0.0, kPi);
  const double ca = std::cos(angle), sa = std::sin(angle);
  const double d0 = scale, d1 = scale * c * c;
  H[0] = d0 * ca * ca + d1 * sa * sa;
  H[1] = H[2] = (d0 - d1) * ca * sa;
  H[3] = d0 * sa * sa + d1 * ca * ca;
}

void stance_case(Rng& rng, int cls, StanceCase* c) {
  const double mu = HFA_MU;
  random_pd2(rng, std::pow(10.0, rng.range(-1.0, 1.0)), c->H);
  c->g[0] = rng.normal() * std::pow(10.0, rng.range(-1.0, 1.0));
  c->g[1] = rng.normal() * std::pow(10.0, rng.range(-1.0, 1.0));
  for (int k = 0; k < kSides; ++k) {
    const double angle = (2 * k + 1) * kPi / kSides;
    c->C[k] = std::cos(angle);
    c->C[k + kNIn] = std::sin(angle);
    c->l[k] = -(mu + 1.0);
    c->u[k] = mu;
  }
  // A feasible point of the disk, rows through a box around it.
  const double r = mu * std::sqrt(rng.uniform()), phi = rng.range(-kPi, kPi);
  const double p0 = r * std::cos(phi), p1 = r * std::sin(phi);
  for (int j = 0; j < 3; ++j) {
    const int i = kSides + j;
    const double G0 = rng.normal() * 3.0, G1 = rng.normal() * 3.0;
    c->C[i] = G0;
    c->C[i + kNIn] = G1;
    const double center = G0 * p0 + G1 * p1;
    c->l[i] = center - rng.range(0.0, 1.0) * std::fabs(rng.normal());
    c->u[i] = center + rng.range(0.0, 1.0) * std::fabs(rng.normal());
  }
  if (cls == 1) {
    // Infeasible: row j's lower bound beyond the disk's reach (mu |G_j|).
    const int i = kSides + rng.below(3);
    const double reach = mu * std::sqrt(c->C[i] * c->C[i] + c->C[i + kNIn] * c->C[i + kNIn]);
    c->l[i] = reach * rng.range(1.001, 2.0) + 1e-9;
    c->u[i] = c->l[i] + rng.uniform();
  } else if (cls == 2) {
    const int i = kSides + rng.below(3), i2 = kSides + (i - kSides + 1) % 3;
    switch (rng.below(7)) {
      case 0: {  // parallel rows (row i2 a multiple of row i, bounds kept feasible at the point)
        const double f = rng.range(-3.0, 3.0);
        c->C[i2] = f * c->C[i];
        c->C[i2 + kNIn] = f * c->C[i + kNIn];
        const double center = c->C[i2] * p0 + c->C[i2 + kNIn] * p1;
        c->l[i2] = center - rng.uniform();
        c->u[i2] = center + rng.uniform();
        break;
      }
      case 1:  // a zero row with bounds around 0
        c->C[i] = c->C[i + kNIn] = 0.0;
        c->l[i] = -rng.uniform();
        c->u[i] = rng.uniform();
        break;
      case 2: {  // an equality row through the feasible point
        const double center = c->C[i] * p0 + c->C[i + kNIn] * p1;
        c->l[i] = c->u[i] = center;
        break;
      }
      case 3: {  // a line tangent to the circle: the disk on its inner side, or (half the time) the single
                 // tangent point left feasible (multipliers not unique: the least-objective fallback)
        const double norm = std::sqrt(c->C[i] * c->C[i] + c->C[i + kNIn] * c->C[i + kNIn]);
        if (rng.uniform() < 0.5) {
          c->u[i] = mu * norm;
          c->l[i] = -mu * norm - 1.0;
        } else {
          c->l[i] = mu * norm;
          c->u[i] = mu * norm + 1.0;
          for (int j2 = 0; j2 < 3; ++j2) {  // the other rows wide open
            if (kSides + j2 == i) continue;
            c->l[kSides + j2] = -1e3;
            c->u[kSides + j2] = 1e3;
          }
        }
        break;
      }
      case 4:  // no gradient: the optimum is the interior point 0 whenever feasible
        c->g[0] = c->g[1] = 0.0;
        break;
      case 5:  // tiny curvature (a stance QP near f_cz = 0: the disk decides)
        for (double& h : c->H) h *= 1e-10;
        break;
      default: {  // two rows active at a vertex inside the disk, the unconstrained optimum beyond it
        const double y0 = 0.5 * p0, y1 = 0.5 * p1;
        c->u[i] = c->C[i] * y0 + c->C[i + kNIn] * y1;
        c->u[i2] = c->C[i2] * y0 + c->C[i2 + kNIn] * y1;
        // gradient pushing into both rows
        c->g[0] = -(c->C[i] + c->C[i2]) * 10.0 - (c->H[0] * y0 + c->H[2] * y1);
        c->g[1] = -(c->C[i + kNIn] + c->C[i2 + kNIn]) * 10.0 - (c->H[1] * y0 + c->H[3] * y1);
        break;
      }
    }
  }
}

// Propeller data, column-major: H (3 x 3), g, C (4 x 3), l, u.
struct PropellerCase {
  double H[9], g[3], C[12], l[4], u[4];
};

void propeller_case(Rng& rng, int cls, PropellerCase* c) {
  double M[6];
  for (double& m : M) m = rng.normal() * 0.2;  // m: moment arms (M is 2 x 3, row-major here)
  const double lambdas[3] = {1e-6, 1e-3, 1.0};
  const double lam = lambdas[rng.below(3)];
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) c->H[a + 3 * b] = 2.0 * (M[a] * M[b] + M[3 + a] * M[3 + b] + (a == b ? lam : 0.0));
  const double tau0 = rng.normal() * 3.0, tau1 = rng.normal() * 3.0;  // N m: b = -tau, g = 2 M' b
  for (int a = 0; a < 3; ++a) c->g[a] = -2.0 * (M[a] * tau0 + M[3 + a] * tau1) / (0.04 + lam);
  const double base = rng.range(0.5, 4.0), t_max = rng.range(5.0, 12.0), T_max = rng.range(0.5, 1.0) * 3 * t_max;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 3; ++j) c->C[i + 4 * j] = i == 3 ? 1.0 : (i == j ? 1.0 : 0.0);
  for (int i = 0; i < 3; ++i) {
    c->l[i] = -base;
    c->u[i] = t_max - base;
  }
  c->l[3] = -3.0 * base;
  c->u[3] = T_max - 3.0 * base;
  if (cls == 1) {
    c->u[3] = -3.0 * base - rng.range(0.01, 1.0);  // below the sum of the lower bounds
    c->l[3] = c->u[3] - 1.0;
  } else if (cls == 2) {
    switch (rng.below(3)) {
      case 0: {  // one thrust fixed
        const int i = rng.below(3);
        c->l[i] = c->u[i] = rng.range(-base, t_max - base);
        break;
      }
      case 1:
        c->g[0] = c->g[1] = c->g[2] = 0.0;
        break;
      default: {  // the unconstrained optimum x = -H^{-1} g lies exactly on a bound: move the bound there
        // (solve by Cramer's rule on the 3 x 3)
        const double* H = c->H;
        const double det = H[0] * (H[4] * H[8] - H[7] * H[5]) - H[3] * (H[1] * H[8] - H[7] * H[2]) + H[6] * (H[1] * H[5] - H[4] * H[2]);
        const double b0 = -c->g[0], b1 = -c->g[1], b2 = -c->g[2];
        const double x0 = (b0 * (H[4] * H[8] - H[7] * H[5]) - H[3] * (b1 * H[8] - H[7] * b2) + H[6] * (b1 * H[5] - H[4] * b2)) / det;
        if (std::isfinite(x0) && std::fabs(x0) < 50.0) c->u[0] = x0 > c->l[0] ? x0 : c->u[0];
        break;
      }
    }
  }
}

struct Options {
  long long count = 100000;
  uint64_t seed = 1;
  double tolerance = 1e-9;
  int max_iter = 200;  // ProxSuite's, in the reference: a feasible case takes < 50, an infeasible one runs to it
  bool corrupt = false;
};

bool parse(int argc, char** argv, Options* o) {
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&](const char* name) -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "hfa_qp_fuzz: %s needs a value\n", name);
        std::exit(2);
      }
      return argv[++i];
    };
    char* end = nullptr;
    if (a == "--count") {
      o->count = std::strtoll(value("--count"), &end, 10);
      if (*end || o->count < 1) return false;
    } else if (a == "--seed") {
      o->seed = std::strtoull(value("--seed"), &end, 10);
      if (*end) return false;
    } else if (a == "--tolerance") {
      o->tolerance = std::strtod(value("--tolerance"), &end);
      if (*end || !(o->tolerance > 0.0)) return false;
    } else if (a == "--max-iter") {
      o->max_iter = static_cast<int>(std::strtol(value("--max-iter"), &end, 10));
      if (*end || o->max_iter < 1) return false;
    } else if (a == "--corrupt") {
      o->corrupt = true;
    } else {
      std::fprintf(stderr, "hfa_qp_fuzz: unknown argument %s\n", a.c_str());
      return false;
    }
  }
  return true;
}

void print_counts(const char* name, const Counts& c, bool last_comma) {
  std::printf(
      "\"%s\": {\"cases\": %lld, \"compared\": %lld, \"mismatches\": %lld, \"status_mismatches\": %lld, "
      "\"reference_polish_failed\": %lld, \"reference_retried\": %lld, \"solved\": %lld, \"infeasible\": %lld, \"not_convex\": %lld, "
      "\"unverified\": %lld, \"plausible\": %lld, \"infeasible_class\": %lld, \"degenerate_class\": %lld, "
      "\"max_difference\": %.17g}%s\n",
      name, c.cases, c.compared, c.mismatches, c.status_mismatches, c.reference_polish_failed, c.reference_retried, c.solved, c.infeasible,
      c.not_convex, c.unverified, c.classes[0], c.classes[1], c.classes[2], c.max_difference, last_comma ? "," : "");
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  if (!parse(argc, argv, &o)) {
    std::fprintf(stderr, "usage: hfa_qp_fuzz [--count N] [--seed S] [--tolerance X] [--max-iter N] [--corrupt]\n");
    return 2;
  }
  Rng rng(o.seed);
  Counts stance, propeller;
  // Branches of the exact results: disk (interior, disk, plane, disk_plane, planes), small (working-set size 0..3).
  long long disk_branch[5] = {0, 0, 0, 0, 0}, small_size[4] = {0, 0, 0, 0}, small_stage[3] = {0, 0, 0};
  long long disk_max_candidates = 0, disk_max_newton = 0, small_max_candidates = 0;
  const long long per_kind = o.count;
  hfa_proxsuite::DenseQP stance_qp(2, kNIn, 1e-9, o.max_iter), propeller_qp(3, 4, 1e-9, o.max_iter);
  hfa_disk::ActiveSet disk_warm;
  hfa_small::ActiveSet small_warm;
  bool have_disk_warm = false, have_small_warm = false;
  for (long long n = 0; n < per_kind; ++n) {
    // ---- stance ----
    {
      const int cls = n % 10 < 7 ? 0 : (n % 10 < 8 ? 1 : 2);
      StanceCase c;
      stance_case(rng, cls, &c);
      ++stance.cases;
      ++stance.classes[cls];
      hfa_disk::Result exact;
      // Warm-started as onboard, from the previous case's active set (unrelated: mostly a wrong hint).
      hfa_disk::solve_disk_qp(c.H, c.g, c.C + kSides, kNIn, c.l + kSides, c.u + kSides, 3, HFA_MU,
                              have_disk_warm ? &disk_warm : nullptr, &exact);
      have_disk_warm = exact.status == hfa_disk::kDiskSolved;
      disk_warm = exact.active;
      if (exact.candidates > disk_max_candidates) disk_max_candidates = exact.candidates;
      if (exact.newton_iterations > disk_max_newton) disk_max_newton = exact.newton_iterations;
      // Reference: a cold ProxSuite solve (as after a reset), the polish, the disk finish with its hint.
      hfa_proxsuite::DenseQP& qp = stance_qp;
      qp.reset();
      qp.load(c.H, c.g, c.C, c.l, c.u);
      double x[2];
      int iterations = 0;
      const bool solved = qp.solve(x, &iterations);
      if (qp.polish_failed) ++stance.reference_polish_failed;
      hfa_disk::ActiveSet hint;
      const bool use_hint = solved && qp.has_active && hfa_disk::hint_from_polygon(qp.active, kSides, &hint);
      hfa_disk::Result reference;
      hfa_disk::solve_disk_qp(c.H, c.g, c.C + kSides, kNIn, c.l + kSides, c.u + kSides, 3, HFA_MU, use_hint ? &hint : nullptr,
                              &reference);
      if (exact.status == hfa_disk::kDiskSolved) {
        ++stance.solved;
        if (!exact.kkt_verified) ++stance.unverified;
        const hfa_disk::ActiveSet& a = exact.active;
        const int branch = !a.disk && a.n_planes == 0 ? 0 : (a.disk && a.n_planes == 0 ? 1 : (!a.disk && a.n_planes == 1 ? 2 : (a.disk ? 3 : 4)));
        ++disk_branch[branch];
      } else if (exact.status == hfa_disk::kDiskInfeasible) {
        ++stance.infeasible;
      } else {
        ++stance.not_convex;
      }
      if (o.corrupt && n % 100 == 0) exact.y[0] += 1e-6;
      if (exact.status != reference.status) {
        ++stance.status_mismatches;
        ++stance.mismatches;
      } else if (exact.status == hfa_disk::kDiskSolved) {
        ++stance.compared;
        double scale = 1.0, diff = 0.0;
        for (int i = 0; i < 2; ++i) {
          scale = std::fmax(scale, std::fabs(reference.y[i]));
          diff = std::fmax(diff, std::fabs(exact.y[i] - reference.y[i]));
        }
        stance.max_difference = std::fmax(stance.max_difference, diff / scale);
        if (!(diff <= o.tolerance * scale)) ++stance.mismatches;
      }
    }
    // ---- propeller ----
    {
      const int cls = n % 10 < 7 ? 0 : (n % 10 < 8 ? 1 : 2);
      PropellerCase c;
      propeller_case(rng, cls, &c);
      ++propeller.cases;
      ++propeller.classes[cls];
      hfa_small::Result exact;
      hfa_small::solve_small_qp(3, 4, c.H, c.g, c.C, c.l, c.u, have_small_warm ? &small_warm : nullptr, &exact);
      have_small_warm = exact.status == hfa_small::kSmallSolved;
      small_warm = exact.active;
      if (exact.candidates > small_max_candidates) small_max_candidates = exact.candidates;
      hfa_proxsuite::DenseQP& qp = propeller_qp;
      qp.reset();
      qp.load(c.H, c.g, c.C, c.l, c.u);
      double x[3];
      int iterations = 0;
      bool solved = qp.solve(x, &iterations);
      const bool exact_solved = exact.status == hfa_small::kSmallSolved;
      if (exact_solved && !solved) {
        // ProxSuite gave up on a QP the exact solver solved: seen on ill-conditioned ones (lambda = 1e-6, the
        // unconstrained optimum ~1e7 N away), reported PRIMAL_INFEASIBLE after ~10 iterations although the
        // exact point is feasible and KKT-verified. Retry the reference with its infeasibility tests off and
        // 100 times the iterations before calling it a disagreement.
        ++propeller.reference_retried;
        hfa_proxsuite::DenseQP patient(3, 4, 1e-9, 100 * o.max_iter);
        patient.qp.settings.eps_primal_inf = 0.0;
        patient.qp.settings.eps_dual_inf = 0.0;
        patient.load(c.H, c.g, c.C, c.l, c.u);
        solved = patient.solve(x, &iterations);
        if (solved && patient.polish_failed) qp.polish_failed = true;
      }
      if (exact_solved) {
        ++propeller.solved;
        if (!exact.kkt_verified) ++propeller.unverified;
        int size = 0;
        for (int i = 0; i < 4; ++i) size += exact.active.side[i] != 0;
        ++small_size[size];
        ++small_stage[exact.stage];
      } else if (exact.status == hfa_small::kSmallInfeasible) {
        ++propeller.infeasible;
      } else {
        ++propeller.not_convex;
      }
      if (o.corrupt && n % 100 == 0) exact.x[0] += 1e-6;
      if (solved && qp.polish_failed) {
        ++propeller.reference_polish_failed;  // ProxSuite's own point: not exact, not compared
      } else if (exact_solved != solved) {
        ++propeller.status_mismatches;
        ++propeller.mismatches;
      } else if (exact_solved) {
        ++propeller.compared;
        double scale = 1.0, diff = 0.0;
        for (int i = 0; i < 3; ++i) {
          scale = std::fmax(scale, std::fabs(x[i]));
          diff = std::fmax(diff, std::fabs(exact.x[i] - x[i]));
        }
        propeller.max_difference = std::fmax(propeller.max_difference, diff / scale);
        if (!(diff <= o.tolerance * scale)) ++propeller.mismatches;
      }
    }
  }
  std::printf("{\"harness\": \"hfa_qp_fuzz\", \"count\": %lld, \"seed\": %llu, \"tolerance\": %.17g,\n", o.count,
              static_cast<unsigned long long>(o.seed), o.tolerance);
  print_counts("stance", stance, true);
  print_counts("propeller", propeller, true);
  std::printf(
      "\"disk_branches\": {\"interior\": %lld, \"disk\": %lld, \"plane\": %lld, \"disk_plane\": %lld, \"planes\": %lld},\n",
      disk_branch[0], disk_branch[1], disk_branch[2], disk_branch[3], disk_branch[4]);
  std::printf("\"small_working_set_sizes\": [%lld, %lld, %lld, %lld],\n", small_size[0], small_size[1], small_size[2],
              small_size[3]);
  std::printf("\"small_stages\": {\"walk\": %lld, \"enumeration\": %lld},\n", small_stage[1], small_stage[2]);
  std::printf(
      "\"disk_max_candidates\": %lld, \"disk_max_newton_iterations\": %lld, \"small_max_candidates\": %lld,\n"
      "\"disk_candidate_bound\": %d, \"disk_newton_bound\": %d, \"small_candidate_bound\": %d}\n",
      disk_max_candidates, disk_max_newton, small_max_candidates, hfa_disk::kDiskMaxCandidates,
      2 * hfa_disk::kDiskNewtonMaxIterations, hfa_small::kSmallMaxCandidates);
  return 0;
}
