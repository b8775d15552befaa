"""Exact solver of the stance QP `eq:stance_force_qp` on the friction disk: two variables, one disk, a few half-planes.

`solve_disk_qp(H, g, G, l, u, radius, hint=None) -> DiskQPResult` returns the
exact minimizer of

    1/2 y^T H y + g^T y   s.t.   ||y||_2 <= radius,   l_j <= G_j y <= u_j   (j < m),

with H (2, 2) symmetric positive definite. In the HFA stance allocation
(`hopopt.hfa.allocation.StanceAllocator`) y = f_xy / f_cz is the friction
usage (dimensionless, world x and y), radius = mu (so the disk is the paper's
||f_xy||_2 <= mu f_cz), and the m = 3 two-sided rows are the motor-torque
bounds divided by tau_max (`hfa_stance_qp_data`). The onboard twin carries the
same algorithm, step for step, in `codegen/runtime/hfa_disk_qp.hpp`.

Method: enumeration of the active sets of a 2-variable problem. Every
two-sided row j gives two half-planes a_k^T y <= b_k: k = 2j (a = G_j,
b = u_j) and k = 2j + 1 (a = -G_j, b = -l_j). The optimum y* has some set
of active constraints, and y* is then one of these candidates:

1. interior: y = -H^{-1} g;
2. disk alone: (H + lambda I) y = -g with ||y|| = radius, lambda > 0 (only when
   the interior point is outside the disk): a 1-D secular equation in the disk
   multiplier lambda, solved by Newton on phi(lambda) = 1/||y(lambda)|| -
   1/radius (increasing and concave, so Newton from lambda = 0 approaches the
   root from below; kept inside a bisection bracket [0, ||g|| / radius] all
   the same) to machine precision, at most `DISK_NEWTON_MAX_ITERATIONS` steps;
3. one half-plane: the minimizer on its line (closed form, along the line
   from its foot point);
4. the disk and one half-plane: the (at most two) points where the line
   meets the circle;
5. two half-planes: their vertex (skipped for parallel lines: two coincident
   active lines are covered by 3).

With three or more active constraints in the plane the point is already a
candidate of 4 or 5. A candidate that is primal feasible (`DISK_PRIMAL_TOLERANCE`)
and whose multipliers -- from stationarity H y + g + lambda y + sum_k w_k a_k
= 0 -- have the right signs (lambda, w_k >= -`DISK_DUAL_TOLERANCE`) is the
optimum (the KKT conditions are sufficient for this convex problem); the
first such candidate is returned. Candidates are tried in the order 1, 2,
3 (k ascending), 4 (k ascending, the + then the - point), 5 (pairs in
lexicographic order), after the optional `hint` (the active set a previous
solve found: the ProxSuite polygon step in Python, the previous tick
onboard), so the work is one or two candidates in the common cases and at
most `DISK_MAX_CANDIDATES` in all. Should round-off leave no candidate
KKT-verified (a degenerate optimum: a multiplier at zero, a tangent line),
the primal-feasible candidate of least objective is returned: the optimum is
among the candidates, so this is still the optimum (to the objective's
rounding); `kkt_verified` then says False.

Policy for bad or degenerate problems (the same onboard):

* H not positive definite (H_00 <= 0 or det H <= 0, or non-finite data):
  `status` NOT_CONVEX, no point (the HFA's stance rows make H positive
  definite whenever the foot is below the hips; the caller falls back);
* no candidate primal feasible (the torque half-planes do not meet the disk,
  or a zero row whose bounds exclude 0): `status` INFEASIBLE, no point (the
  HFA never poses one: the vertical force is scaled until a known point is
  feasible; the caller falls back to f_xy = 0 pulled to that point);
* f_cz ~ 0: `StanceAllocator` solves nothing below `ZERO_FORCE` (the disk is
  a point, f_xy = 0); above it the scaled QP's H shrinks like f_cz (down to
  ~1e-10 of g), the interior point lies far outside the disk, and the
  secular Newton still converges to the circle (tested);
* a zero row (G_j = 0) within its bounds constrains nothing and is never a
  candidate; parallel rows never form a vertex; a line tangent to the circle
  gives its one touching point (half-chord clamped to 0 within
  `DISK_PRIMAL_TOLERANCE`), whose multipliers are not unique (not verified).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

__all__ = [
    "DiskStatus",
    "DiskActiveSet",
    "DiskQPResult",
    "solve_disk_qp",
    "DISK_PRIMAL_TOLERANCE",
    "DISK_DUAL_TOLERANCE",
    "DISK_PARALLEL_TOLERANCE",
    "DISK_NEWTON_MAX_ITERATIONS",
    "DISK_MAX_ROWS",
    "DISK_MAX_CANDIDATES",
]

# A candidate is feasible when every half-plane holds to this and its norm is
# within this of the radius (the rows' own unit: dimensionless in the scaled
# stance QP, where rows and radius are O(1)); = POLISH_PRIMAL_TOLERANCE.
DISK_PRIMAL_TOLERANCE = 1e-12
# Multipliers count as non-negative above -this times max(1, ||g||_inf), per
# unit constraint-gradient norm (as the polish's dual test).
DISK_DUAL_TOLERANCE = 1e-12
# Two lines are parallel (no vertex) when |det [a_k a_m]| <= this |a_k| |a_m|
# (the sine of their angle); a disk-line point's multipliers are not unique
# when |det [y a]| <= this |y| |a| (a tangent line).
DISK_PARALLEL_TOLERANCE = 1e-12
# Newton steps of the secular equation: quadratic convergence takes 5-10 from
# lambda = 0; a step leaving the bracket is replaced by bisection, and 64
# bisections shrink the bracket to rounding.
DISK_NEWTON_MAX_ITERATIONS = 64
# Two-sided rows the solver (and its C++ twin's fixed storage) takes.
DISK_MAX_ROWS = 3
# 1 interior + 1 disk + 6 lines + 12 disk-line points + 15 vertices, + the hint.
DISK_MAX_CANDIDATES = 1 + 1 + 2 * DISK_MAX_ROWS + 4 * DISK_MAX_ROWS + (2 * DISK_MAX_ROWS) * (2 * DISK_MAX_ROWS - 1) // 2 + 1

_EPS = 2.220446049250313e-16


class DiskStatus(IntEnum):
    """Outcome of `solve_disk_qp`."""

    SOLVED = 0
    INFEASIBLE = 1  # no candidate is feasible: the half-planes do not meet the disk
    NOT_CONVEX = 2  # H not positive definite, or non-finite data


@dataclass(frozen=True)
class DiskActiveSet:
    """An active set: the disk (bool) and up to two half-planes (indices k: 2 j upper row j, 2 j + 1 lower row j)."""

    disk: bool
    planes: tuple[int, ...] = ()


@dataclass(frozen=True)
class DiskQPResult:
    """`solve_disk_qp` outcome.

    y (2,): the minimizer (zeros unless SOLVED). active: its active set.
    disk_multiplier: lambda >= 0 of 1/2 (||y||^2 - radius^2) <= 0.
    plane_multipliers (2 m,): w_k >= 0 of the half-planes a_k^T y <= b_k,
    so H y + g + lambda y + sum_k w_k a_k = 0 (zeros when not verified).
    kkt_verified: the point passed the KKT test (else: least objective of the
    feasible candidates, see the module docstring). candidates: candidates
    evaluated (the work done); newton_iterations: secular-equation steps.
    objective: 1/2 y^T H y + g^T y.
    """

    y: np.ndarray
    status: DiskStatus
    active: DiskActiveSet
    disk_multiplier: float
    plane_multipliers: np.ndarray
    kkt_verified: bool
    candidates: int
    newton_iterations: int
    objective: float


class _Problem:
    """The data as floats, the half-planes, H^{-1} and the interior point (shared by every candidate)."""

    def __init__(self, H, g, G, l, u, radius):
        self.h00, self.h01, self.h11 = float(H[0][0]), 0.5 * (float(H[0][1]) + float(H[1][0])), float(H[1][1])
        self.g0, self.g1 = float(g[0]), float(g[1])
        self.radius = float(radius)
        self.a: list[tuple[float, float]] = []
        self.b: list[float] = []
        for j in range(len(l)):
            G0, G1 = float(G[j][0]), float(G[j][1])
            self.a += [(G0, G1), (-G0, -G1)]
            self.b += [float(u[j]), -float(l[j])]
        self.norm_a = [math.sqrt(a0 * a0 + a1 * a1) for a0, a1 in self.a]
        self.det = self.h00 * self.h11 - self.h01 * self.h01
        g_max = max(1.0, abs(self.g0), abs(self.g1))
        self.dual_tolerance = DISK_DUAL_TOLERANCE * g_max
        self.newton_iterations = 0

    def convex(self) -> bool:
        values = (self.h00, self.h01, self.h11, self.g0, self.g1, self.radius, *self.b, *(c for a in self.a for c in a))
        return all(math.isfinite(v) for v in values) and self.h00 > 0.0 and self.det > 0.0 and self.radius > 0.0

    def h_inv(self, v0: float, v1: float) -> tuple[float, float]:
        """H^{-1} v (2 x 2, by the adjugate)."""
        return (self.h11 * v0 - self.h01 * v1) / self.det, (self.h00 * v1 - self.h01 * v0) / self.det

    def objective(self, y0: float, y1: float) -> float:
        return 0.5 * (self.h00 * y0 * y0 + 2.0 * self.h01 * y0 * y1 + self.h11 * y1 * y1) + self.g0 * y0 + self.g1 * y1

    def feasible(self, y0: float, y1: float) -> bool:
        if math.sqrt(y0 * y0 + y1 * y1) - self.radius > DISK_PRIMAL_TOLERANCE:
            return False
        for (a0, a1), b in zip(self.a, self.b):
            if a0 * y0 + a1 * y1 - b > DISK_PRIMAL_TOLERANCE:
                return False
        return True

    def minus_gradient(self, y0: float, y1: float) -> tuple[float, float]:
        return -(self.h00 * y0 + self.h01 * y1 + self.g0), -(self.h01 * y0 + self.h11 * y1 + self.g1)

    # --- the candidates: each returns a list of (y0, y1, lambda, {k: w_k}, verifiable) -----------
    def interior(self):
        y0, y1 = self.h_inv(-self.g0, -self.g1)
        return [(y0, y1, 0.0, {}, True)]

    def disk(self):
        y0, y1 = self.h_inv(-self.g0, -self.g1)
        if not (math.sqrt(y0 * y0 + y1 * y1) > self.radius):
            return []  # the unconstrained point is inside: no lambda > 0 puts y on the circle
        rho = self.radius
        lo, hi = 0.0, math.sqrt(self.g0 * self.g0 + self.g1 * self.g1) / rho  # ||y(hi)|| <= ||g|| / hi = rho
        lam = 0.0
        for _ in range(DISK_NEWTON_MAX_ITERATIONS):
            self.newton_iterations += 1
            a, c, b = self.h00 + lam, self.h11 + lam, self.h01
            det = a * c - b * b
            y0 = -(c * self.g0 - b * self.g1) / det
            y1 = -(a * self.g1 - b * self.g0) / det
            n2 = y0 * y0 + y1 * y1
            n = math.sqrt(n2)
            if n > rho:
                lo = lam
            else:
                hi = lam
            w0 = (c * y0 - b * y1) / det
            w1 = (a * y1 - b * y0) / det
            # Newton on 1/||y|| - 1/rho: d/dlambda (1/||y||) = y^T (H + lambda I)^{-1} y / ||y||^3.
            step = n2 * (n - rho) / (rho * (y0 * w0 + y1 * w1))
            if abs(step) <= 4.0 * _EPS * lam:
                break  # converged: the Newton step is below the rounding of lambda
            following = lam + step
            if not (lo < following < hi):
                following = 0.5 * (lo + hi)  # safeguard: bisect the bracket
            if hi - lo <= 4.0 * _EPS * hi:
                break
            lam = following
        return [(y0, y1, lam, {}, True)]

    def plane(self, k: int):
        # Minimized along the line from its foot point p = a b / |a|^2 (not from -H^{-1} g, which can lie
        # 1e8 away when H is small: the difference would cancel to ~1e-8).
        a0, a1 = self.a[k]
        norm2 = a0 * a0 + a1 * a1
        if not (self.norm_a[k] > 0.0):
            return []
        p0, p1 = a0 * self.b[k] / norm2, a1 * self.b[k] / norm2
        d0, d1 = -a1, a0
        r0, r1 = self.minus_gradient(p0, p1)
        curvature = self.h00 * d0 * d0 + 2.0 * self.h01 * d0 * d1 + self.h11 * d1 * d1
        s = (d0 * r0 + d1 * r1) / curvature
        y0, y1 = p0 + s * d0, p1 + s * d1
        r0, r1 = self.minus_gradient(y0, y1)
        return [(y0, y1, 0.0, {k: (a0 * r0 + a1 * r1) / norm2}, True)]  # H y + g + w a = 0 along a

    def disk_plane(self, k: int):
        a0, a1 = self.a[k]
        norm = self.norm_a[k]
        if not (norm > 0.0):
            return []
        distance = self.b[k] / norm  # signed distance of the line from the origin
        rho = self.radius
        if abs(distance) > rho + DISK_PRIMAL_TOLERANCE:
            return []
        half_chord = math.sqrt(max(0.0, (rho - distance) * (rho + distance)))
        p0, p1 = a0 / norm * distance, a1 / norm * distance
        t0, t1 = -a1 / norm, a0 / norm
        out = []
        for sign in (1.0, -1.0):
            y0, y1 = p0 + sign * half_chord * t0, p1 + sign * half_chord * t1
            r0, r1 = self.minus_gradient(y0, y1)
            det = y0 * a1 - a0 * y1  # [y a] [lambda; w] = -(H y + g)
            if abs(det) <= DISK_PARALLEL_TOLERANCE * math.sqrt(y0 * y0 + y1 * y1) * norm:
                out.append((y0, y1, 0.0, {}, False))  # tangent: multipliers not unique
            else:
                out.append((y0, y1, (r0 * a1 - a0 * r1) / det, {k: (y0 * r1 - y1 * r0) / det}, True))
            if half_chord == 0.0:
                break
        return out

    def planes(self, k: int, m: int):
        (ak0, ak1), (am0, am1) = self.a[k], self.a[m]
        det = ak0 * am1 - ak1 * am0
        if not (abs(det) > DISK_PARALLEL_TOLERANCE * self.norm_a[k] * self.norm_a[m]):
            return []
        bk, bm = self.b[k], self.b[m]
        y0 = (bk * am1 - ak1 * bm) / det
        y1 = (ak0 * bm - bk * am0) / det
        r0, r1 = self.minus_gradient(y0, y1)
        return [(y0, y1, 0.0, {k: (r0 * am1 - am0 * r1) / det, m: (ak0 * r1 - ak1 * r0) / det}, True)]

    def candidates(self, active: DiskActiveSet):
        planes = active.planes
        if not active.disk and not planes:
            return self.interior()
        if active.disk and not planes:
            return self.disk()
        if not active.disk and len(planes) == 1:
            return self.plane(planes[0])
        if active.disk and len(planes) == 1:
            return self.disk_plane(planes[0])
        if not active.disk and len(planes) == 2:
            return self.planes(*planes)
        return []

    def dual_feasible(self, y0: float, y1: float, lam: float, w: dict) -> bool:
        if lam * math.sqrt(y0 * y0 + y1 * y1) < -self.dual_tolerance:
            return False
        return all(value * self.norm_a[k] >= -self.dual_tolerance for k, value in w.items())


def _order(n_planes: int) -> list[DiskActiveSet]:
    """The fixed candidate order of the module docstring (without the hint)."""
    order = [DiskActiveSet(False), DiskActiveSet(True)]
    order += [DiskActiveSet(False, (k,)) for k in range(n_planes)]
    order += [DiskActiveSet(True, (k,)) for k in range(n_planes)]
    order += [DiskActiveSet(False, (k, m)) for k in range(n_planes) for m in range(k + 1, n_planes)]
    return order


def _check_hint(hint, n_planes: int) -> DiskActiveSet | None:
    if hint is None:
        return None
    if not isinstance(hint, DiskActiveSet):
        raise TypeError(f"hint must be a DiskActiveSet or None (got {type(hint).__name__})")
    planes = hint.planes
    if len(planes) > 2 or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < n_planes for k in planes):
        raise ValueError(f"hint planes must be at most two indices in [0, {n_planes}) (got {planes!r})")
    if len(planes) == 2 and (hint.disk or planes[0] >= planes[1]):
        raise ValueError(f"a two-plane hint has no disk and ascending indices (got {hint!r})")
    return DiskActiveSet(bool(hint.disk), tuple(int(k) for k in planes))


def solve_disk_qp(H, g, G, l, u, radius, hint: DiskActiveSet | None = None) -> DiskQPResult:
    """Exact minimizer of 1/2 y^T H y + g^T y on ||y|| <= radius, l <= G y <= u (see the module docstring).

    H (2, 2) symmetric positive definite; g (2,); G (m, 2), l (m,), u (m,)
    with m <= `DISK_MAX_ROWS` (l <= u); radius > 0 (the units are the
    caller's: the scaled stance QP is dimensionless). hint: an active set to
    try first (a wrong hint costs one candidate, never the result). Raises
    ValueError for wrong shapes or a non-positive radius; non-finite data
    give status NOT_CONVEX.
    """
    H = np.asarray(H, dtype=float)
    g = np.asarray(g, dtype=float).reshape(-1)
    G = np.asarray(G, dtype=float)
    l = np.asarray(l, dtype=float).reshape(-1)
    u = np.asarray(u, dtype=float).reshape(-1)
    if H.shape != (2, 2) or g.shape != (2,):
        raise ValueError(f"H must be (2, 2) and g (2,) (got {H.shape} and {g.shape})")
    m = l.shape[0]
    if G.shape != (m, 2) or u.shape != (m,) or m > DISK_MAX_ROWS:
        raise ValueError(f"G must be (m, 2) with l, u (m,), m <= {DISK_MAX_ROWS} (got G {G.shape}, l {l.shape}, u {u.shape})")
    if isinstance(radius, bool) or not isinstance(radius, (int, float, np.floating, np.integer)) or not radius > 0:
        raise ValueError(f"radius must be a positive number (got {radius!r})")
    return _solve(H.tolist(), g.tolist(), G.tolist(), l.tolist(), u.tolist(), float(radius), _check_hint(hint, 2 * m))


def _solve(H, g, G, l, u, radius: float, hint: DiskActiveSet | None) -> DiskQPResult:
    """`solve_disk_qp` on checked data (lists of floats): the hot path of `StanceAllocator`."""
    problem = _Problem(H, g, G, l, u, radius)
    n_planes = len(problem.a)
    if not problem.convex():
        return _result(problem, None, DiskStatus.NOT_CONVEX, DiskActiveSet(False), 0.0, {}, False, 0)
    order = _order(n_planes)
    if hint is not None:
        order.insert(0, hint)
    best = None
    evaluated = 0
    for active in order:
        for y0, y1, lam, w, verifiable in problem.candidates(active):
            evaluated += 1
            if not problem.feasible(y0, y1):
                continue
            if verifiable and problem.dual_feasible(y0, y1, lam, w):
                return _result(problem, (y0, y1), DiskStatus.SOLVED, active, lam, w, True, evaluated)
            value = problem.objective(y0, y1)
            if best is None or value < best[0]:
                best = (value, y0, y1, active)
    if best is None:
        return _result(problem, None, DiskStatus.INFEASIBLE, DiskActiveSet(False), 0.0, {}, False, evaluated)
    _, y0, y1, active = best
    return _result(problem, (y0, y1), DiskStatus.SOLVED, active, 0.0, {}, False, evaluated)


def _result(problem: _Problem, y, status, active, lam, w, verified, evaluated) -> DiskQPResult:
    multipliers = np.zeros(len(problem.a))
    for k, value in w.items():
        multipliers[k] = value
    point = np.zeros(2) if y is None else np.array(y)
    return DiskQPResult(
        y=point,
        status=status,
        active=active,
        disk_multiplier=float(lam) if verified else 0.0,
        plane_multipliers=multipliers if verified else np.zeros(len(problem.a)),
        kkt_verified=verified,
        candidates=evaluated,
        newton_iterations=problem.newton_iterations,
        objective=problem.objective(*point) if y is not None else 0.0,
    )
