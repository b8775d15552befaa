// numpy_linalg.hpp -- numpy's small linear algebra (dot, matmul, linalg.solve), operation for operation.
//
// Part of compiled_loop.cpp (included once, inside its anonymous namespace). When the configuration
// carries the BLAS / LAPACK functions numpy itself is linked with (cl_config_t.blas_*, found and checked
// by compiled_loop.py numpy_blas), these call them with the arguments numpy's matmul / dot / linalg.solve
// pass (numpy/_core/src/umath/matmul.c.src: DOUBLE_dot, DOUBLE_gemv, DOUBLE_matmul_matrixmatrix;
// umath_linalg.cpp: solve1 on the Fortran-ordered copy), so the ported resets give numpy's results bit for
// bit. Without them (another BLAS build), plain loops: equal to rounding. The pointers are process-wide
// (every loop of the process is configured with the same ones).

#pragma once

#include <atomic>
#include <cmath>
#include <cstdint>
#include <utility>

namespace {

typedef double (*DdotFn)(int64_t n, const double* x, int64_t incx, const double* y, int64_t incy);
typedef void (*DgemvFn)(int order, int trans, int64_t m, int64_t n, double alpha, const double* a, int64_t lda, const double* x,
                        int64_t incx, double beta, double* y, int64_t incy);
typedef void (*DgemmFn)(int order, int ta, int tb, int64_t m, int64_t n, int64_t k, double alpha, const double* a, int64_t lda,
                        const double* b, int64_t ldb, double beta, double* c, int64_t ldc);
typedef void (*DgesvFn)(const int64_t* n, const int64_t* nrhs, double* a, const int64_t* lda, int64_t* ipiv, double* b,
                        const int64_t* ldb, int64_t* info);
constexpr int kRowMajor = 101, kColMajor = 102, kNoTrans = 111, kTrans = 112;
// Atomic: loops of several threads (a threaded sweep) configure them concurrently, with the same values.
std::atomic<DdotFn> g_ddot{nullptr};
std::atomic<DgemvFn> g_dgemv{nullptr};
std::atomic<DgemmFn> g_dgemm{nullptr};
std::atomic<DgesvFn> g_dgesv{nullptr};

// All four or none: numpy's BLAS is used only as a whole.
void set_numpy_blas(void* ddot, void* dgemv, void* dgemm, void* dgesv) {
  bool all = ddot && dgemv && dgemm && dgesv;
  g_ddot.store(all ? reinterpret_cast<DdotFn>(ddot) : nullptr, std::memory_order_relaxed);
  g_dgemv.store(all ? reinterpret_cast<DgemvFn>(dgemv) : nullptr, std::memory_order_relaxed);
  g_dgemm.store(all ? reinterpret_cast<DgemmFn>(dgemm) : nullptr, std::memory_order_relaxed);
  g_dgesv.store(all ? reinterpret_cast<DgesvFn>(dgesv) : nullptr, std::memory_order_relaxed);
}

// a @ b, 1-D (numpy DOUBLE_dot -> cblas_ddot)
double np_dot(const double* a, const double* b, int n = 3) {
  if (DdotFn f = g_ddot.load(std::memory_order_relaxed)) return f(n, a, 1, b, 1);
  double s = 0.0;
  for (int i = 0; i < n; ++i) s += a[i] * b[i];
  return s;
}
double dot3(const double* a, const double* b) { return np_dot(a, b, 3); }
// np.linalg.norm of a 1-D array: sqrt(x.dot(x))
double norm3(const double* a) { return std::sqrt(np_dot(a, a, 3)); }
// A @ x, A (m, n) C-contiguous: matmul's matrix_vector, gemv(ColMajor, Trans, n, m, A, lda n)
void np_matvec(const double* A, int m, int n, const double* x, double* y) {
  if (DgemvFn f = g_dgemv.load(std::memory_order_relaxed)) return f(kColMajor, kTrans, n, m, 1.0, A, n, x, 1, 0.0, y, 1);
  for (int i = 0; i < m; ++i) y[i] = np_dot(A + n * i, x, n);
}
void matvec3(const double* M, const double* x, double* y) { np_matvec(M, 3, 3, x, y); }
// x @ A, A (m, n) C-contiguous, n > 1: matmul's vector_matrix, gemv(RowMajor, Trans, m, n, A, lda n)
void np_vecmat(const double* x, const double* A, int m, int n, double* y) {
  if (DgemvFn f = g_dgemv.load(std::memory_order_relaxed)) return f(kRowMajor, kTrans, m, n, 1.0, A, n, x, 1, 0.0, y, 1);
  for (int j = 0; j < n; ++j) {
    double s = 0.0;
    for (int i = 0; i < m; ++i) s += x[i] * A[n * i + j];
    y[j] = s;
  }
}
// A^T y for A (m, n) C-contiguous, given as the F-contiguous view A.T (m > 1): gemv(RowMajor, Trans, m, n, A, lda n)
void np_transposed_matvec(const double* A, int m, int n, const double* x, double* y) { np_vecmat(x, A, m, n, y); }
// C = A @ B (RowMajor, A (m, k) C-contiguous, B (k, n) C-contiguous or, trans_b, B given as (n, k) C-contiguous)
void np_gemm(const double* A, const double* B, bool trans_b, int m, int n, int k, double* C) {
  if (DgemmFn f = g_dgemm.load(std::memory_order_relaxed))
    return f(kRowMajor, kNoTrans, trans_b ? kTrans : kNoTrans, m, n, k, 1.0, A, k, B, trans_b ? k : n, 0.0, C, n);
  for (int i = 0; i < m; ++i)
    for (int j = 0; j < n; ++j) {
      double s = 0.0;
      for (int l = 0; l < k; ++l) s += A[k * i + l] * (trans_b ? B[k * j + l] : B[n * l + j]);
      C[n * i + j] = s;
    }
}
// np.linalg.solve(A, b), A (n, n) C-contiguous, n <= 3: dgesv on the Fortran-ordered copy (umath_linalg's linearize)
void np_solve(const double* A_in, const double* b_in, double* x, int n) {
  double A[9], b[3];
  for (int i = 0; i < n; ++i) {
    b[i] = b_in[i];
    for (int j = 0; j < n; ++j) A[i + n * j] = A_in[n * i + j];  // column-major
  }
  if (DgesvFn f = g_dgesv.load(std::memory_order_relaxed)) {
    int64_t N = n, nrhs = 1, ipiv[3], info = 0;
    f(&N, &nrhs, A, &N, ipiv, b, &N, &info);
    for (int i = 0; i < n; ++i) x[i] = b[i];
    return;
  }
  // Gaussian elimination with partial pivoting on the column-major copy.
  for (int k = 0; k < n; ++k) {
    int p = k;
    for (int i = k + 1; i < n; ++i)
      if (std::fabs(A[i + n * k]) > std::fabs(A[p + n * k])) p = i;
    if (p != k) {
      for (int j = 0; j < n; ++j) std::swap(A[k + n * j], A[p + n * j]);
      std::swap(b[k], b[p]);
    }
    for (int i = k + 1; i < n; ++i) {
      double f = A[i + n * k] / A[k + n * k];
      for (int j = k; j < n; ++j) A[i + n * j] -= f * A[k + n * j];
      b[i] -= f * b[k];
    }
  }
  for (int i = n - 1; i >= 0; --i) {
    double s = b[i];
    for (int j = i + 1; j < n; ++j) s -= A[i + n * j] * x[j];
    x[i] = s / A[i + n * i];
  }
}
void cross3(const double* a, const double* b, double* c) {  // np.cross: a1 b2 - a2 b1, ...
  c[0] = a[1] * b[2] - a[2] * b[1];
  c[1] = a[2] * b[0] - a[0] * b[2];
  c[2] = a[0] * b[1] - a[1] * b[0];
}

}  // namespace
