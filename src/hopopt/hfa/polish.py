"""Active-set polish of a dense QP's approximate solution: the exact optimum on the identified active set.

`polish_qp(H, g, C, l, u, x, z)` for `min 1/2 x^T H x + g^T x  s.t.  l <= C x
<= u` (ProxSuite's form) from the solver's primal-dual point: both HFA QPs
(`hopopt.hfa.allocation`, `eq:stance_force_qp` and `eq:prop_residual_lsq`)
are polished with it, and the onboard C++ runtime mirrors it, so the result
does not depend on the solver's tolerance or build.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dgesv as _dgesv

__all__ = ["PolishResult", "polish_qp", "POLISH_PRIMAL_TOLERANCE", "POLISH_DUAL_TOLERANCE", "POLISH_INDEPENDENCE_TOLERANCE"]

# A polished point is accepted only if every row is within this of its bounds
# (in the row's own unit: dimensionless for the scaled stance QP, N for the
# rotor QP, whose bounds are <= 30 N, so this is ~300 ulp of the largest).
POLISH_PRIMAL_TOLERANCE = 1e-12
# ... and if every working-set multiplier has the right sign up to this,
# relative to max(1, ||g||_inf) and per unit row norm (ProxSuite's sign
# convention: z_i >= 0 at an upper bound, z_i <= 0 at a lower one). Above the
# round-off of the multipliers (~1e-15 relative); a wrong-signed multiplier
# this small could only come from a bound whose exact slack is tiny, and it
# moves the rotor QP's collective by at most ~tolerance * ||g|| / (2 lambda),
# i.e. < 1e-5 N, in that degenerate case.
POLISH_DUAL_TOLERANCE = 1e-12
# A row joins the working set only if its unit normal keeps this much norm
# after projecting out the rows already in it (sin of the angle to their span).
POLISH_INDEPENDENCE_TOLERANCE = 1e-6


@dataclass(frozen=True)
class PolishResult:
    """Outcome of `polish_qp`.

    x (n,): the polished solution when `accepted`, else the solver's x
    unchanged. z (m,): multipliers in ProxSuite's convention (z_i > 0 at an
    upper bound, < 0 at a lower one, 0 off the working set) when accepted,
    else the solver's z. active (m,) int: +1 upper / -1 lower bound in the
    final working set, 0 otherwise. iterations: KKT solves made.
    """

    x: np.ndarray
    z: np.ndarray
    accepted: bool
    active: np.ndarray
    iterations: int


def _unit_residual(basis: list[list[float]], row: list[float], norm: float) -> list[float] | None:
    """Unit residual of `row` (norm `norm` > 0) against the orthonormal `basis` (modified Gram-Schmidt); None when dependent."""
    v = [c / norm for c in row]
    for q in basis:
        d = 0.0
        for qj, vj in zip(q, v):
            d += qj * vj
        v = [vj - d * qj for vj, qj in zip(v, q)]
    squares = 0.0
    for vj in v:
        squares += vj * vj
    residual = math.sqrt(squares)
    return [vj / residual for vj in v] if residual > POLISH_INDEPENDENCE_TOLERANCE else None


def polish_qp(H, g, C, l, u, x, z) -> PolishResult:
    """Exact optimum of `min 1/2 x^T H x + g^T x  s.t.  l <= C x <= u` from an approximate primal-dual point (x, z).

    Why. ProxSuite stops once its primal and dual residuals are below
    eps_abs, so a direction of small curvature c is only known to about
    eps_abs / c: the rotor QP's collective direction (1, 1, 1) has
    c = 2 lambda = 2e-6 (the residual regularization), so eps_abs = 1e-9
    leaves ~5e-4 N of collective thrust to where the iterations happened to
    stop, which depends on floating-point details (ProxSuite's AVX512 build
    and its portable one differ by 2e-4 N). Its stopping test does not look
    at complementarity either, so at a loose eps_abs a row can carry a
    multiplier while its slack is not zero. Polishing (as OSQP does)
    replaces the approximate point by the exact solution of the
    equality-constrained QP on the active set, a deterministic function of
    the data and that set, equal in every implementation to rounding (times
    the KKT condition number, <= ~1e5 here).

    Algorithm (H positive definite, every row two-sided with l < u; n <= 3
    and m <= 11 here; z in ProxSuite's convention, z_i > 0 at an upper and
    < 0 at a lower bound):

    1. Working set from (x, z) by OSQP's rule: row i at its upper bound if
       u_i - C_i x < z_i, at its lower bound if C_i x - l_i < -z_i (slack
       smaller than the multiplier); candidates by decreasing |z_i| (ties
       by index), each kept only if linearly independent of those kept
       before (`POLISH_INDEPENDENCE_TOLERANCE` on the unit row normals,
       modified Gram-Schmidt), so at most n rows and a nonsingular KKT
       matrix; rows that are all zero are never active.
    2. Solve the KKT system [H C_W^T; C_W 0] [x; z_W] = [-g; b_W] (b_W the
       working bounds) by LU with partial pivoting, no regularization. While
       a multiplier has the wrong sign beyond `POLISH_DUAL_TOLERANCE` *
       max(1, ||g||_inf) (per unit row norm), drop the worst row and solve
       again.
    3. If no row violates a bound by more than `POLISH_PRIMAL_TOLERANCE`,
       accept. Otherwise take the most violated row p and
    4. add it as Goldfarb and Idnani's dual active-set method does: raise its
       multiplier along the dual path that keeps the working rows active; a
       working multiplier that reaches zero first leaves the set (partial
       step), else p joins (full step); back to 2.

    With ProxSuite's point the set of step 1 is almost always already right
    (one KKT solve); steps 2-4 make the result independent of how well the
    solver identified it (the rotor QP at eps_abs = 1e-6 has a collective
    error of ~0.5 N, enough to misread a bound), and in exact arithmetic the
    dual method terminates at the optimum from any start. At most 4 (n + m)
    KKT solves.

    Accepted, the point satisfies the KKT conditions to rounding: primal
    feasible within `POLISH_PRIMAL_TOLERANCE`, multipliers of the right sign
    within the dual tolerance, complementary (z_i != 0 only on rows at their
    bound) and stationary to the LU's rounding; for a strictly convex QP
    that is the unique optimum. Not accepted (a singular or non-finite
    solve, a violated row that the working rows cannot accommodate -- an
    infeasible problem --, or the budget spent: only degenerate problems),
    the solver's (x, z) come back unchanged with `accepted` False; the
    allocators then flag `polish_failed` and use the solver's solution,
    which is still optimal to the solver's tolerance. `hfa_runtime.cpp`
    (`polish_qp`) is the same algorithm in C++ (Eigen's PartialPivLU on
    fixed-size storage).
    """
    H = np.asarray(H, dtype=float)
    n = H.shape[0] if H.ndim == 2 else -1
    g, l, u, x, z = (np.asarray(a, dtype=float).reshape(-1) for a in (g, l, u, x, z))
    C = np.asarray(C, dtype=float)
    m = C.shape[0] if C.ndim == 2 else -1
    if n < 1 or H.shape != (n, n) or C.shape != (m, n) or g.shape != (n,) or l.shape != (m,) or u.shape != (m,) or x.shape != (n,) or z.shape != (m,):
        raise ValueError(
            f"polish_qp: inconsistent shapes H {H.shape}, g {g.shape}, C {C.shape}, l {l.shape}, u {u.shape}, x {x.shape}, z {z.shape}"
        )
    arrays = {"H": H, "g": g, "C": C, "l": l, "u": u, "x": x, "z": z}
    bad = [name for name, a in arrays.items() if not np.isfinite(a).all()]
    if bad:
        raise ValueError(f"polish_qp: {', '.join(bad)} must be finite")
    if not np.all(l < u):
        raise ValueError("polish_qp: every row needs l < u (two-sided, non-degenerate bounds)")
    return _polish(H, g, C, l, u, x, z)


def _polish(H: np.ndarray, g: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray, x: np.ndarray, z: np.ndarray) -> PolishResult:
    """`polish_qp` on checked float arrays (H (n, n), C (m, n), the rest 1-D); the allocators' hot path.

    Plain Python floats for the O(m) bookkeeping (faster than numpy calls on
    arrays this small); every KKT system goes to LAPACK dgesv (LU with
    partial pivoting). Internally a working-set row i with side s (+1 upper,
    -1 lower) is the constraint a_i' x <= b_i with a_i = s C_i, b_i = s u_i
    or s l_i, and multiplier w_i = s z_i >= 0.
    """
    n, m = H.shape[0], C.shape[0]
    H_rows, C_rows, lower_bounds, upper_bounds, z_list = H.tolist(), C.tolist(), l.tolist(), u.tolist(), z.tolist()
    norms = [math.hypot(*row) for row in C_rows]
    minus_g = [-v for v in g.tolist()]
    dual_tolerance = POLISH_DUAL_TOLERANCE * max(1.0, max(map(abs, minus_g)))
    budget = 4 * (n + m)
    solves = 0
    working: list[tuple[int, int]] = []  # (row, side)
    basis: list[list[float]] = []  # orthonormal basis of the working rows

    def rejected() -> PolishResult:
        return PolishResult(x=x.copy(), z=z.copy(), accepted=False, active=np.zeros(m, dtype=int), iterations=solves)

    def rebuild_basis() -> bool:
        # A subset of independent rows is independent (the residuals only grow):
        # cannot fail but for round-off.
        basis.clear()
        for i, _ in working:
            q = _unit_residual(basis, C_rows[i], norms[i])
            if q is None:
                return False
            basis.append(q)
        return True

    def solve_kkt(top: list[float], bottom: list[float]) -> list[float] | None:
        # [H C_W'; C_W 0] [top unknowns; bottom unknowns] = [top; bottom]
        # (assembled as nested lists: one numpy call instead of five on a <= 6 x 6 matrix)
        nonlocal solves
        solves += 1
        rows = [C_rows[i] for i, _ in working]
        zeros = [0.0] * len(rows)
        K = [H_rows[a] + [row[a] for row in rows] for a in range(n)] + [row + zeros for row in rows]
        _, _, solution, info = _dgesv(np.array(K), np.array(top + bottom))
        solution = solution.tolist()
        if info != 0 or not all(map(math.isfinite, solution)):
            return None
        return solution

    def equality_qp() -> tuple[list[float], list[float]] | None:
        # Step 2: x and w of the equality-constrained QP on the working set,
        # dropping the most wrong-signed multiplier (per unit row norm) until
        # none is left; None when a solve fails or the budget is spent.
        while solves < budget:
            solution = solve_kkt(minus_g, [upper_bounds[i] if side > 0 else lower_bounds[i] for i, side in working])
            if solution is None:
                return None
            w = [side * solution[n + j] for j, (_, side) in enumerate(working)]
            worst, worst_j = -dual_tolerance, -1
            for j, (i, _) in enumerate(working):
                if w[j] * norms[i] < worst:
                    worst, worst_j = w[j] * norms[i], j
            if worst_j < 0:
                return solution[:n], w
            del working[worst_j]
            if not rebuild_basis():
                return None
        return None

    # Step 1: working set by OSQP's rule (slack below the multiplier), largest |z| first.
    row_values = (C @ x).tolist()
    candidates = []
    for i in range(m):
        zi, ri = z_list[i], row_values[i]
        if upper_bounds[i] - ri < zi:
            side = 1
        elif ri - lower_bounds[i] < -zi:
            side = -1
        else:
            continue
        if norms[i] > 0.0:
            candidates.append((-abs(zi), i, side))
    candidates.sort()
    for _, i, side in candidates:
        if len(working) == n:
            break
        q = _unit_residual(basis, C_rows[i], norms[i])
        if q is not None:
            basis.append(q)
            working.append((i, side))

    state = equality_qp()
    while state is not None:
        x_working, w = state
        # Step 3: the most violated row (first one on ties); none beyond the tolerance: accept.
        row_values = (C @ np.array(x_working)).tolist()
        violation, p, side_p = -math.inf, -1, 0
        for i in range(m):
            over, under = row_values[i] - upper_bounds[i], lower_bounds[i] - row_values[i]
            if over > violation:
                violation, p, side_p = over, i, 1
            if under > violation:
                violation, p, side_p = under, i, -1
        if violation <= POLISH_PRIMAL_TOLERANCE:
            z_polished = np.zeros(m)
            active = np.zeros(m, dtype=int)
            for j, (i, side) in enumerate(working):
                z_polished[i] = side * w[j]
                active[i] = side
            return PolishResult(x=np.array(x_working), z=z_polished, accepted=True, active=active, iterations=solves)
        if norms[p] == 0.0 or any(i == p for i, _ in working):
            return rejected()  # a constant row or a working row out of its bound: nothing to add
        # Step 4 (Goldfarb-Idnani): move along the dual path that raises w_p from 0 while keeping
        # the working rows active; a working multiplier that reaches 0 first leaves the set.
        a_p = [side_p * c for c in C_rows[p]]
        minus_a_p = [-c for c in a_p]
        q_p = _unit_residual(basis, C_rows[p], norms[p])
        while True:
            if solves >= budget:
                return rejected()
            direction = solve_kkt(minus_a_p, [0.0] * len(working))
            if direction is None:
                return rejected()
            d = direction[:n]
            r = [side * direction[n + j] for j, (_, side) in enumerate(working)]
            a_d = 0.0
            for a, b in zip(a_p, d):
                a_d += a * b
            curvature = -a_d  # d' H d > 0 unless a_p depends on the working rows
            t_full = violation / curvature if q_p is not None and curvature > 0.0 else math.inf
            t_partial, blocking = math.inf, -1
            for j in range(len(working)):
                if r[j] < 0.0:
                    t = max(w[j], 0.0) / -r[j]
                    if t < t_partial:
                        t_partial, blocking = t, j
            if t_full == math.inf and t_partial == math.inf:
                return rejected()  # row p cannot be met with the working rows: infeasible
            if t_partial < t_full:
                w = [a + t_partial * b for a, b in zip(w, r)]
                violation -= t_partial * curvature
                del working[blocking]
                del w[blocking]
                if not rebuild_basis():
                    return rejected()
                q_p = _unit_residual(basis, C_rows[p], norms[p])
                continue
            working.append((p, side_p))
            basis.append(q_p)
            break
        state = equality_qp()  # the exact point of the new working set
    return rejected()
