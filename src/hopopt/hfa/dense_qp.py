"""The dense ProxSuite QP of the HFA allocators: allocated once, warm-started, each solution polished.

`_DenseQP(n, n_in, eps_abs, max_iter)` owns one `proxsuite.proxqp.dense.QP`
with n variables, no equalities and n_in two-sided inequality rows, in
ProxSuite's form `min 1/2 x^T H x + g^T x  s.t.  l <= C x <= u`: H (n, n),
g (n,), C (n_in, n), l, u (n_in,), all finite (no infinite bounds). The HFA
uses two: the stance QP (n = 2, the friction usage y = f_xy / f_cz,
dimensionless; n_in = polygon sides + 3) and the propeller QP (n = 3, the
thrust deviations delta_t in N; n_in = 4), whose data come from
`hopopt.hfa.allocation_functions`. `solve` returns a `_QPOutcome`: x (n,)
or None on failure, ProxSuite's status name and iterations, the wall time
in us, whether the polish was rejected, and the accepted polish's working set.

* **Warm start.** The first solve (and any after `reset` or a failure)
  initializes the workspace cold (`NO_INITIAL_GUESS`, reproducible whatever
  it solved before); later ones update the data and warm-start from
  ProxSuite's own previous iterate (never from the polished point). A
  warm-started solve that fails is retried once cold, as the onboard twin
  does, before the failure is reported.
* **Solution polish.** Every solved QP is polished (`polish_qp`, in
  `hopopt.hfa.polish`) to the exact optimum on the active set ProxSuite
  identified; a rejected polish keeps ProxSuite's solution and sets
  `polish_failed`.
* **Infeasibility tests.** Both HFA QPs are feasible by construction, so
  ProxSuite's primal/dual infeasibility thresholds are set to
  `INFEASIBILITY_TOLERANCE` (its 1e-4 default misfired on thin feasible sets).
* **Non-finite data.** QP data that are not finite (an overflowed
  intermediate) are not handed to ProxSuite (it iterated to max_iter on them,
  seconds per solve): that solve fails at once, `solver_status`
  `NON_FINITE_DATA`, 0 iterations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import proxsuite

from hopopt.hfa.polish import _polish

__all__ = ["EPS_ABS", "MAX_ITER", "INFEASIBILITY_TOLERANCE", "NON_FINITE_DATA"]

# ProxSuite's primal/dual infeasibility thresholds for the HFA QPs (see _DenseQP).
INFEASIBILITY_TOLERANCE = 1e-12

# Solver settings: a tight absolute tolerance (the QPs are 2- and 3-variable
# problems with O(1..100) data, so this costs few iterations) and an iteration
# cap far above the few tens the warm-started solves take.
EPS_ABS = 1e-9
MAX_ITER = 1000

_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_NO_GUESS = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
_WARM_START = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT


@dataclass(frozen=True)
class _QPOutcome:
    """One `_DenseQP.solve`: the solution (None on failure), ProxSuite's status name and iterations, the wall time, the polish."""

    x: np.ndarray | None
    solver_status: str
    iterations: int
    time_us: float
    polish_failed: bool  # solved, but the polish was rejected: x is ProxSuite's own solution
    active: np.ndarray | None = None  # the accepted polish's working set (+1 upper / -1 lower / 0 per row), else None


# `solver_status` of a QP not handed to ProxSuite because its data were not finite (status FAILED).
NON_FINITE_DATA = "NON_FINITE_DATA"


class _DenseQP:
    """A ProxSuite dense QP allocated once: init on the first solve, then update + warm-started solve, then `polish_qp`."""

    def __init__(self, n: int, n_in: int, eps_abs: float, max_iter: int):
        if not (isinstance(max_iter, (int, np.integer)) and not isinstance(max_iter, bool) and max_iter >= 1):
            raise ValueError(f"max_iter must be a positive integer (got {max_iter!r})")
        if not (np.isfinite(eps_abs) and eps_abs > 0):
            raise ValueError(f"eps_abs must be positive (got {eps_abs!r})")
        self.qp = proxsuite.proxqp.dense.QP(n, 0, n_in)
        self.qp.settings.eps_abs = float(eps_abs)
        self.qp.settings.eps_rel = 0.0
        self.qp.settings.max_iter = int(max_iter)
        self.qp.settings.initial_guess = _WARM_START
        self.qp.settings.verbose = False
        # Both QPs are feasible by construction (the stance QP through its anchor,
        # the propeller QP at delta_t = 0): ProxSuite's infeasibility tests (1e-4
        # by default) only misfire on them, on thin feasible sets near the limits.
        self.qp.settings.eps_primal_inf = INFEASIBILITY_TOLERANCE
        self.qp.settings.eps_dual_inf = INFEASIBILITY_TOLERANCE
        self.initialized = False

    def reset(self) -> None:
        """Forget the warm start: the next solve re-initializes (cold start)."""
        self.initialized = False

    def solve(self, H, g, C, l, u) -> _QPOutcome:
        """Solve, then polish a solved QP (`polish_qp`); the time covers update + solve + polish, in us.

        The warm start of the next solve is ProxSuite's own last iterate (its
        results are not overwritten by the polished point), as before the
        polish existed.
        """
        start = time.perf_counter()
        if not (np.isfinite(H).all() and np.isfinite(g).all() and np.isfinite(C).all() and np.isfinite(l).all() and np.isfinite(u).all()):
            # Non-finite data (inputs so large that an intermediate overflowed): ProxSuite
            # would run to max_iter on it, for seconds; fail at once, as the onboard twin does.
            self.initialized = False
            return _QPOutcome(x=None, solver_status=NON_FINITE_DATA, iterations=0, time_us=(time.perf_counter() - start) * 1e6, polish_failed=False)
        warm = self.initialized
        if warm:
            self.qp.update(H=H, g=g, C=C, l=l, u=u)
            self.qp.solve()
        else:
            self._cold_solve(H, g, C, l, u)
        results = self.qp.results
        iterations = int(results.info.iter)
        ok = results.info.status == _SOLVED and bool(np.isfinite(results.x).all())
        if not ok and warm:
            # ProxSuite sometimes reports a feasible-by-construction QP infeasible
            # from a warm start (carried-over proximal parameters); one retry from
            # scratch, as the onboard twin does, before falling back.
            self._cold_solve(H, g, C, l, u)
            results = self.qp.results
            iterations += int(results.info.iter)
            ok = results.info.status == _SOLVED and bool(np.isfinite(results.x).all())
        info = results.info
        x = results.x
        polish_failed = False
        active = None
        if ok:
            polished = _polish(H, g, C, l, u, x, results.z)
            polish_failed = not polished.accepted
            x = polished.x if polished.accepted else x.copy()
            active = polished.active if polished.accepted else None
        else:
            self.initialized = False  # do not warm-start from a failed solve
            x = None
        elapsed_us = (time.perf_counter() - start) * 1e6
        return _QPOutcome(
            x=x, solver_status=info.status.name, iterations=iterations, time_us=elapsed_us, polish_failed=polish_failed, active=active
        )

    def _cold_solve(self, H, g, C, l, u) -> None:
        # A cold start must not depend on what the workspace solved before
        # (reset -> reproducible runs; failure -> no garbage warm start).
        self.qp.settings.initial_guess = _NO_GUESS
        self.qp.init(H, g, None, None, C, l, u)
        self.qp.solve()
        self.qp.settings.initial_guess = _WARM_START
        self.initialized = True
