// Real-time iteration of the NMPC baseline in C++: CasADi's sqpmethod step with its PIQP interface, replicated.
//
// Written for hopopt.codegen.nmpc_export, which generates, per horizon layout
// L (flight = 0, stance = 1), the C of the two Functions sqpmethod evaluates
// (`nlp_jac_fg`: f, grad f, g, jac g; `nlp_hess_l`: the Gauss-Newton
// Hessian), renamed nmpc_rti_<layout>_jac_fg / nmpc_rti_<layout>_hess, and
// compiles them with this file into one shared library.
//
// One call of nmpc_rti_solve is what `nlpsol("...", "sqpmethod", ...)` with
// qpsol "piqp", max_iter_ls = 0 and the NMPC's options does in CasADi 3.8
// (casadi/solvers/sqpmethod.cpp, casadi/interfaces/piqp/piqp_interface.cpp):
//
//   loop: evaluate jac_fg at z; stop if converged (inf-norms of the primal
//         violation and the Lagrangian gradient below tol_pr / tol_du) or at
//         max_iter SQP steps, or if the last step was below min_step_size;
//         evaluate the Hessian (lam_f = 1, lam_g = the current multipliers);
//         QP in the step dx: min 1/2 dx' H dx + gf' dx subject to
//         lbx - x <= dx <= ubx - x, lbg - g <= J dx <= ubg - g, solved by
//         PIQP's sparse solver (KKT solver sparse_ldlt, CasADi's default):
//         rows with equal bounds are PIQP equalities A dx = b, the others
//         double-sided inequalities, in their original order;
//         full step x += dx, multipliers = the QP's.
//
// The arithmetic is the same IEEE operations in the same order (the
// generated code performs the CasADi VM's operations; the QP is the same
// PIQP template code on the same data, compiled without fused multiply-add),
// so on the same inputs the result is the Python RTI's to the last bit when
// this file is built with the PIQP and Eigen headers CasADi was built with
// (the ones in the casadi wheel). Like CasADi's interface, every QP gets a
// new PIQP solver (setup, solve): PIQP's update() path (set up once, then
// update the data) was tried and is not equivalent (on some of the recorded
// indoor QPs it returned a different, wrong step), so it is not offered.
//
// A status (nmpc_rti_info_t.status): NMPC_RTI_MAX_ITER (sqpmethod's
// "Maximum_Iterations_Exceeded", the normal RTI exit), NMPC_RTI_CONVERGED
// ("Solve_Succeeded"), NMPC_RTI_SMALL_STEP ("Search_Direction_Becomes_Too_Small"),
// NMPC_RTI_NON_REGULAR ("Non_Regular_Sensitivities": a NaN or Inf in an
// evaluation of jac_fg; x is the iterate it was evaluated at), NMPC_RTI_ERROR
// (the Hessian was not finite, or an exception). As in sqpmethod without
// elastic mode, a QP that did not converge does not stop the iteration: its
// PIQP status is reported in qp_status.

#include <piqp/piqp.hpp>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <new>
#include <vector>

#ifndef casadi_int
#define casadi_int long long int
#endif

#define NMPC_RTI_ABI_VERSION 1
#ifndef NMPC_RTI_FINGERPRINT
#define NMPC_RTI_FINGERPRINT "unknown"  // set by the build (-DNMPC_RTI_FINGERPRINT=...)
#endif
#define NMPC_RTI_API extern "C" __attribute__((visibility("default")))

enum {
    NMPC_RTI_MAX_ITER = 0,
    NMPC_RTI_CONVERGED = 1,
    NMPC_RTI_SMALL_STEP = 2,
    NMPC_RTI_NON_REGULAR = -1,
    NMPC_RTI_ERROR = -2,
};

extern "C" {
typedef int (*nmpc_eval_t)(const double** arg, double** res, casadi_int* iw, double* w, int mem);
typedef int (*nmpc_work_t)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
typedef const casadi_int* (*nmpc_sparsity_t)(casadi_int i);

#define NMPC_DECLARE(L)                                                                            \
    int nmpc_rti_##L##_jac_fg(const double**, double**, casadi_int*, double*, int);                \
    int nmpc_rti_##L##_jac_fg_work(casadi_int*, casadi_int*, casadi_int*, casadi_int*);           \
    const casadi_int* nmpc_rti_##L##_jac_fg_sparsity_in(casadi_int);                              \
    const casadi_int* nmpc_rti_##L##_jac_fg_sparsity_out(casadi_int);                             \
    int nmpc_rti_##L##_hess(const double**, double**, casadi_int*, double*, int);                  \
    int nmpc_rti_##L##_hess_work(casadi_int*, casadi_int*, casadi_int*, casadi_int*);             \
    const casadi_int* nmpc_rti_##L##_hess_sparsity_out(casadi_int);
NMPC_DECLARE(flight)
NMPC_DECLARE(stance)
}

typedef struct {
    double eps_abs;        // PIQP eps_abs (nmpc.rti.qp_tolerance)
    double eps_rel;        // PIQP eps_rel (the NMPC passes the same tolerance)
    int qp_max_iter;       // PIQP max_iter (nmpc.rti.qp_max_iter)
    int max_iter;          // SQP steps (nmpc.rti.iterations)
    double tol_pr;         // sqpmethod tol_pr (the NMPC: 1e-12)
    double tol_du;         // sqpmethod tol_du (the NMPC: 1e-12)
    double min_step_size;  // sqpmethod min_step_size (default 1e-10)
} nmpc_rti_options_t;

typedef struct {
    int status;      // NMPC_RTI_* above
    int iterations;  // SQP steps taken (sqpmethod's iter_count)
    int qp_status;   // piqp::Status of the last QP (1 solved, -1 max iter, ...; 0: no QP)
    int qp_iterations;  // PIQP iterations of the last QP
} nmpc_rti_info_t;

namespace {

struct Layout {
    nmpc_eval_t jac_fg, hess;
    nmpc_work_t jac_fg_work, hess_work;
    nmpc_sparsity_t jac_fg_sparsity_in, jac_fg_sparsity_out, hess_sparsity_out;
};

const Layout kLayouts[2] = {
#define NMPC_LAYOUT(L)                                                                             \
    {nmpc_rti_##L##_jac_fg, nmpc_rti_##L##_hess, nmpc_rti_##L##_jac_fg_work, nmpc_rti_##L##_hess_work, \
     nmpc_rti_##L##_jac_fg_sparsity_in, nmpc_rti_##L##_jac_fg_sparsity_out, nmpc_rti_##L##_hess_sparsity_out}
    NMPC_LAYOUT(flight),
    NMPC_LAYOUT(stance),
};

struct Call {
    nmpc_eval_t eval = nullptr;
    std::vector<const double*> arg;
    std::vector<double*> res;
    std::vector<casadi_int> iw;
    std::vector<double> w;
    void init(nmpc_eval_t e, nmpc_work_t work) {
        eval = e;
        casadi_int a = 0, r = 0, i = 0, n = 0;
        work(&a, &r, &i, &n);
        arg.assign(static_cast<size_t>(a), nullptr);
        res.assign(static_cast<size_t>(r), nullptr);
        iw.assign(static_cast<size_t>(i), 0);
        w.assign(static_cast<size_t>(n), 0.0);
    }
    int operator()() { return eval(arg.data(), res.data(), iw.data(), w.data(), 0); }
};

using SpMat = Eigen::SparseMatrix<double, Eigen::ColMajor, int>;
using Vec = Eigen::VectorXd;

// A CSC matrix of CasADi's sparsity format {nrow, ncol, colind[ncol+1], row[nnz]} as an Eigen matrix (values 0).
SpMat from_casadi(const casadi_int* sp) {
    const int nrow = static_cast<int>(sp[0]), ncol = static_cast<int>(sp[1]);
    const casadi_int* colind = sp + 2;
    const casadi_int* row = sp + 2 + ncol + 1;
    std::vector<Eigen::Triplet<double, int>> t;
    t.reserve(static_cast<size_t>(colind[ncol]));
    for (int c = 0; c < ncol; ++c)
        for (casadi_int k = colind[c]; k < colind[c + 1]; ++k) t.emplace_back(static_cast<int>(row[k]), c, 0.0);
    SpMat m(nrow, ncol);
    m.setFromTriplets(t.begin(), t.end());
    m.makeCompressed();
    return m;
}

bool all_finite(const double* v, size_t n) {
    for (size_t i = 0; i < n; ++i)
        if (!std::isfinite(v[i])) return false;
    return true;
}

struct Workspace {
    int layout = 0;
    nmpc_rti_options_t options{};
    int nx = 0, ng = 0, np = 0;
    const casadi_int* sp_a = nullptr;  // jac_g sparsity
    Call jac_fg, hess;
    double f = 0.0;
    std::vector<double> gf, g, jk, bk, lam, dx, glag, lbdz, ubdz;
    SpMat H;  // the Hessian's full pattern (CasADi's)
    // Equality / inequality split of the constraint rows and the matching A (equalities), G (inequalities).
    std::vector<char> is_eq;
    std::vector<int> new_row;
    std::vector<char> nz_is_eq;  // per nonzero of jac_g: goes to A (1) or G (0)
    SpMat A, G;
    Vec c, b, h_l, h_u, x_l, x_u;
    bool split_ready = false;

    void init(int which, const nmpc_rti_options_t& opts) {
        layout = which;
        options = opts;
        const Layout& L = kLayouts[which];
        nx = static_cast<int>(L.jac_fg_sparsity_in(0)[0]);
        np = static_cast<int>(L.jac_fg_sparsity_in(1)[0]);
        sp_a = L.jac_fg_sparsity_out(3);
        ng = static_cast<int>(sp_a[0]);
        jac_fg.init(L.jac_fg, L.jac_fg_work);
        hess.init(L.hess, L.hess_work);
        const casadi_int* sp_h = L.hess_sparsity_out(0);
        H = from_casadi(sp_h);
        gf.assign(nx, 0.0);
        g.assign(ng, 0.0);
        jk.assign(static_cast<size_t>(sp_a[2 + sp_a[1]]), 0.0);
        bk.assign(static_cast<size_t>(sp_h[2 + sp_h[1]]), 0.0);
        lam.assign(static_cast<size_t>(nx + ng), 0.0);
        dx.assign(nx, 0.0);
        glag.assign(nx, 0.0);
        lbdz.assign(static_cast<size_t>(nx + ng), 0.0);
        ubdz.assign(static_cast<size_t>(nx + ng), 0.0);
        is_eq.assign(ng, 2);  // 2: not set yet
        new_row.assign(ng, 0);
        c.resize(nx);
        x_l.resize(nx);
        x_u.resize(nx);
    }

    // The row split of CasADi's PIQP interface (lba == uba: equality); rebuilt only when it changes.
    void split(const double* lba, const double* uba) {
        bool same = split_ready;
        for (int k = 0; k < ng && same; ++k) same = is_eq[k] == static_cast<char>(lba[k] == uba[k]);
        if (same) return;
        int n_eq = 0, n_in = 0;
        for (int k = 0; k < ng; ++k) {
            is_eq[k] = static_cast<char>(lba[k] == uba[k]);
            new_row[k] = is_eq[k] ? n_eq++ : n_in++;
        }
        const int ncol = static_cast<int>(sp_a[1]);
        const casadi_int* colind = sp_a + 2;
        const casadi_int* row = sp_a + 2 + ncol + 1;
        std::vector<Eigen::Triplet<double, int>> ta, tg;
        nz_is_eq.assign(static_cast<size_t>(colind[ncol]), 0);
        for (int cc = 0; cc < ncol; ++cc)
            for (casadi_int k = colind[cc]; k < colind[cc + 1]; ++k) {
                const int r = static_cast<int>(row[k]);
                nz_is_eq[k] = is_eq[r];
                (is_eq[r] ? ta : tg).emplace_back(new_row[r], cc, 0.0);
            }
        A = SpMat(n_eq, nx);
        A.setFromTriplets(ta.begin(), ta.end());
        A.makeCompressed();
        G = SpMat(n_in, nx);
        G.setFromTriplets(tg.begin(), tg.end());
        G.makeCompressed();
        b.resize(n_eq);
        h_l.resize(n_in);
        h_u.resize(n_in);
        split_ready = true;
    }

    // One QP of sqpmethod::solve_QP through CasADi's PIQP interface; dx and lam get the solution.
    void solve_qp(nmpc_rti_info_t* info) {
        const double* lba = lbdz.data() + nx;
        const double* uba = ubdz.data() + nx;
        split(lba, uba);
        // Values in CasADi's column-major order; within a column the rows keep their order, so the
        // nonzeros of A and G are those of jac_g in sequence.
        std::memcpy(H.valuePtr(), bk.data(), bk.size() * sizeof(double));
        double* va = A.valuePtr();
        double* vg = G.valuePtr();
        for (size_t k = 0; k < jk.size(); ++k) *(nz_is_eq[k] ? va++ : vg++) = jk[k];
        for (int i = 0; i < nx; ++i) {
            c[i] = gf[i];
            x_l[i] = lbdz[i];
            x_u[i] = ubdz[i];
        }
        for (int k = 0; k < ng; ++k) {
            if (is_eq[k]) {
                b[new_row[k]] = lba[k];
            } else {
                h_l[new_row[k]] = lba[k];
                h_u[new_row[k]] = uba[k];
            }
        }
        // A new solver per QP, as CasADi's interface (setup analyses the pattern and scales the data).
        piqp::SparseSolver<double> solver;
        piqp::Settings<double>& s = solver.settings();
        s.kkt_solver = piqp::KKTSolver::sparse_ldlt;
        s.eps_abs = options.eps_abs;
        s.eps_rel = options.eps_rel;
        s.max_iter = options.qp_max_iter;
        solver.setup(H, c, A, b, G, h_l, h_u, x_l, x_u);
        const piqp::Status status = solver.solve();
        const auto& r = solver.result();
        for (int i = 0; i < nx; ++i) {
            dx[i] = r.x[i];
            lam[i] = r.z_bu[i] - r.z_bl[i];
        }
        for (int k = 0; k < ng; ++k)
            lam[nx + k] = is_eq[k] ? r.y[new_row[k]] : r.z_u[new_row[k]] - r.z_l[new_row[k]];
        info->qp_status = static_cast<int>(status);
        info->qp_iterations = static_cast<int>(r.info.iter);
    }

    // sqpmethod::solve with max_iter_ls = 0, no second-order corrections, no elastic mode, exact (given) Hessian.
    int solve(double* x, const double* p, const double* lbx, const double* ubx, const double* lbg,
              const double* ubg, double* f_out, double* g_out, nmpc_rti_info_t* info) {
        info->status = NMPC_RTI_ERROR;
        info->iterations = 0;
        info->qp_status = 0;
        info->qp_iterations = 0;
        std::fill(lam.begin(), lam.end(), 0.0);
        std::fill(dx.begin(), dx.end(), 0.0);
        const double one = 1.0;
        while (true) {
            jac_fg.arg[0] = x;
            jac_fg.arg[1] = p;
            jac_fg.res[0] = &f;
            jac_fg.res[1] = gf.data();
            jac_fg.res[2] = g.data();
            jac_fg.res[3] = jk.data();
            if (jac_fg()) return -1;
            *f_out = f;
            if (g_out) std::memcpy(g_out, g.data(), g.size() * sizeof(double));
            if (!std::isfinite(f) || !all_finite(gf.data(), gf.size()) || !all_finite(g.data(), g.size()) ||
                !all_finite(jk.data(), jk.size())) {
                info->status = NMPC_RTI_NON_REGULAR;
                return 0;
            }
            // gLag = gf + J' lam_g + lam_x (casadi_mv transposed, then axpy)
            std::memcpy(glag.data(), gf.data(), gf.size() * sizeof(double));
            {
                const int ncol = static_cast<int>(sp_a[1]);
                const casadi_int* colind = sp_a + 2;
                const casadi_int* row = sp_a + 2 + ncol + 1;
                for (int cc = 0; cc < ncol; ++cc)
                    for (casadi_int k = colind[cc]; k < colind[cc + 1]; ++k) glag[cc] += lam[nx + row[k]] * jk[k];
            }
            for (int i = 0; i < nx; ++i) glag[i] += 1. * lam[i];
            double pr_inf = 0.0;
            for (int i = 0; i < nx + ng; ++i) {
                const double zi = i < nx ? x[i] : g[i - nx];
                const double lb = i < nx ? lbx[i] : lbg[i - nx];
                const double ub = i < nx ? ubx[i] : ubg[i - nx];
                pr_inf = std::fmax(pr_inf, std::fmax(zi - ub, 0.0));
                pr_inf = std::fmax(pr_inf, std::fmax(lb - zi, 0.0));
            }
            double du_inf = 0.0, dx_inf = 0.0;
            for (int i = 0; i < nx; ++i) {
                du_inf = std::fmax(du_inf, std::fabs(glag[i]));
                dx_inf = std::fmax(dx_inf, std::fabs(dx[i]));
            }
            if (pr_inf < options.tol_pr && du_inf < options.tol_du) {
                info->status = NMPC_RTI_CONVERGED;
                return 0;
            }
            if (info->iterations >= options.max_iter) {
                info->status = NMPC_RTI_MAX_ITER;
                return 0;
            }
            if (info->iterations >= 1 && dx_inf <= options.min_step_size) {
                info->status = NMPC_RTI_SMALL_STEP;
                return 0;
            }
            hess.arg[0] = x;
            hess.arg[1] = p;
            hess.arg[2] = &one;
            hess.arg[3] = lam.data() + nx;
            hess.res[0] = bk.data();
            if (hess() || !all_finite(bk.data(), bk.size())) {
                info->status = NMPC_RTI_ERROR;
                return 0;
            }
            for (int i = 0; i < nx + ng; ++i) {
                const double zi = i < nx ? x[i] : g[i - nx];
                lbdz[i] = (i < nx ? lbx[i] : lbg[i - nx]) + -1. * zi;
                ubdz[i] = (i < nx ? ubx[i] : ubg[i - nx]) + -1. * zi;
            }
            info->iterations += 1;
            solve_qp(info);
            for (int i = 0; i < nx; ++i) x[i] += 1. * dx[i];
        }
    }
};

}  // namespace

NMPC_RTI_API int nmpc_rti_abi_version(void) { return NMPC_RTI_ABI_VERSION; }

// SHA-256 of the sources this library was built from (hopopt.codegen.nmpc_export.render_sources).
NMPC_RTI_API const char* nmpc_rti_fingerprint(void) { return NMPC_RTI_FINGERPRINT; }

NMPC_RTI_API int nmpc_rti_sizeof_options(void) { return static_cast<int>(sizeof(nmpc_rti_options_t)); }

NMPC_RTI_API int nmpc_rti_sizeof_info(void) { return static_cast<int>(sizeof(nmpc_rti_info_t)); }

// Sizes of a layout (0 flight, 1 stance): decision variables, parameters, constraints. Returns 0, or -1 for a bad layout.
NMPC_RTI_API int nmpc_rti_dimensions(int layout, int* n_w, int* n_p, int* n_g) {
    if (layout < 0 || layout > 1 || !n_w || !n_p || !n_g) return -1;
    const Layout& L = kLayouts[layout];
    *n_w = static_cast<int>(L.jac_fg_sparsity_in(0)[0]);
    *n_p = static_cast<int>(L.jac_fg_sparsity_in(1)[0]);
    *n_g = static_cast<int>(L.jac_fg_sparsity_out(3)[0]);
    return 0;
}

// A workspace for one layout, or NULL (bad layout or options, allocation failure).
NMPC_RTI_API void* nmpc_rti_new(int layout, const nmpc_rti_options_t* options) {
    if (layout < 0 || layout > 1 || !options) return nullptr;
    if (!(options->eps_abs >= 0) || !(options->eps_rel >= 0) || options->qp_max_iter < 1 || options->max_iter < 0)
        return nullptr;
    try {
        Workspace* ws = new Workspace();
        ws->init(layout, *options);
        return ws;
    } catch (...) {
        return nullptr;
    }
}

NMPC_RTI_API void nmpc_rti_free(void* workspace) { delete static_cast<Workspace*>(workspace); }

// One solve: x holds the initial guess on entry and the result on exit (n_w); p (n_p); bounds lbx, ubx (n_w),
// lbg, ubg (n_g); f_out: objective at the result; g_out (n_g, may be NULL): constraints at the result.
// Returns 0 (see info->status) or -1 (null argument, evaluation error, exception).
NMPC_RTI_API int nmpc_rti_solve(void* workspace, double* x, const double* p, const double* lbx, const double* ubx,
                                const double* lbg, const double* ubg, double* f_out, double* g_out,
                                nmpc_rti_info_t* info) {
    if (!workspace || !x || !p || !lbx || !ubx || !lbg || !ubg || !f_out || !info) return -1;
    try {
        return static_cast<Workspace*>(workspace)->solve(x, p, lbx, ubx, lbg, ubg, f_out, g_out, info);
    } catch (...) {
        info->status = NMPC_RTI_ERROR;
        return -1;
    }
}
