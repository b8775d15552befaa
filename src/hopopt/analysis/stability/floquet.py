"""Floquet multipliers of the hopping orbit, a nonlinear decay check, and the whole analysis (`analyse_orbit`).

`floquet(J, coordinates)`: the eigenvalues of the return map's Jacobian at
its fixed point (the orbit's nontrivial Floquet multipliers; the trivial ones
of the neutral directions x, y, yaw and time were removed with the section
coordinates, `orbit.py`), sorted by modulus, with their eigenvectors
labelled by the largest named components. `decay_check` perturbs the fixed
point along the dominant eigenvector and runs the nonlinear map (full hops
of the simulator) to see whether the deviation shrinks or grows per hop as
the dominant multiplier says. `analyse_orbit` ties orbit, FD Jacobian,
multipliers and the decay check together for one controller and command,
with the Jacobian by finite differences ("fd"), analytically ("analytic":
`analytic.py`, for the HFA controllers; it falls back to FD on an orbit
where it cannot be trusted and says why) or both ("both": the analytic one
is used and compared with FD entry by entry).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hopopt.analysis.stability.analytic import AnalyticJacobian, UnsupportedHybridEvent, analytic_jacobian, check_analytic_support
from hopopt.analysis.stability.hop import HopFailed
from hopopt.analysis.stability.orbit import FDJacobian, Orbit, ReturnMap, _check_map, evaluate, find_orbit, jacobian_fd
from hopopt.interface import Controller
from hopopt.params import Params

__all__ = ["FloquetResult", "floquet", "label_vector", "DecayCheck", "decay_check", "OrbitAnalysis", "analyse_orbit", "METHODS",
           "compare_jacobians"]

METHODS = ("fd", "analytic", "both")
COMPARE_THRESHOLD = 1e-3  # fd_vs_analytic_max_rel compares the entries with |J_fd| above this
LABEL_SHARE = 0.95  # a label lists the largest components until they hold this share of |v|^2 (at most 4)


def label_vector(v: np.ndarray, coordinates) -> str:
    """"0.71 roll + 0.70 omega_x": the largest components of a unit vector, by name.

    Real vectors (or complex ones rotated so that the largest entry is real)
    show signed real parts; a genuinely complex vector shows moduli, "|0.71| roll + ...".
    """
    v = np.asarray(v)
    order = np.argsort(-np.abs(v), kind="stable")
    is_real = bool(np.max(np.abs(np.imag(v))) <= 1e-9 * max(1e-300, float(np.max(np.abs(v)))))
    parts, share = [], 0.0
    for i in order[:4]:
        value = float(np.real(v[i])) if is_real else float(np.abs(v[i]))
        text = f"{abs(value):.2f}" if is_real else f"|{value:.2f}|"
        sign = "-" if is_real and value < 0 else "+"
        parts.append((sign, f"{text} {coordinates[i]}"))
        share += float(np.abs(v[i]) ** 2)
        if share >= LABEL_SHARE:
            break
    first_sign, first = parts[0]
    label = ("-" if first_sign == "-" else "") + first
    for sign, part in parts[1:]:
        label += f" {sign} {part}"
    return label


@dataclass(frozen=True)
class FloquetResult:
    """Multipliers of a return map's Jacobian at its fixed point.

    multipliers (n,) complex, by decreasing modulus; eigenvectors (n, n)
    complex, column k for multiplier k, unit 2-norm in the coordinates' own
    units, rotated so that the largest entry is real and positive;
    left_eigenvectors (n, n): rows of inv(eigenvectors) (row k picks the
    component of a deviation along eigenvector k); labels (n,): e.g. "0.71
    roll + 0.70 omega_x"; spectral_radius: max |multiplier|;
    hops_to_decay_10x: log(0.1) / log(rho) hops (inf if rho >= 1).
    """

    multipliers: np.ndarray
    eigenvectors: np.ndarray
    left_eigenvectors: np.ndarray
    labels: tuple[str, ...]
    coordinates: tuple[str, ...]
    spectral_radius: float
    hops_to_decay_10x: float

    def multiplier_of(self, coordinate: str) -> complex:
        """The multiplier whose eigenvector has the largest share on `coordinate` (e.g. "z": the vertical one)."""
        if coordinate not in self.coordinates:
            raise ValueError(f"unknown coordinate {coordinate!r}; the coordinates are {self.coordinates}")
        i = self.coordinates.index(coordinate)
        return complex(self.multipliers[int(np.argmax(np.abs(self.eigenvectors[i, :])))])

    def to_json(self) -> dict:
        """multipliers [[re, im], ...], moduli, eigenvectors (labelled, components {name: [re, im]}), rho, hops (None if inf)."""
        return {
            "multipliers": [[float(m.real), float(m.imag)] for m in self.multipliers],
            "moduli": np.abs(self.multipliers).tolist(),
            "eigenvectors": [
                {"multiplier": [float(m.real), float(m.imag)], "modulus": float(abs(m)), "label": label,
                 "components": {c: [float(v.real), float(v.imag)] for c, v in zip(self.coordinates, self.eigenvectors[:, k])}}
                for k, (m, label) in enumerate(zip(self.multipliers, self.labels))
            ],
            "spectral_radius": self.spectral_radius,
            "hops_to_decay_10x": self.hops_to_decay_10x if math.isfinite(self.hops_to_decay_10x) else None,
        }  # fmt: skip


def floquet(J, coordinates) -> FloquetResult:
    """Floquet multipliers and labelled eigenvectors of a return-map Jacobian J (n, n) (`FDJacobian`, `AnalyticJacobian` or an array)."""
    matrix = J.matrix if isinstance(J, (FDJacobian, AnalyticJacobian)) else np.asarray(J, dtype=float)
    coordinates = tuple(coordinates)
    n = len(coordinates)
    if matrix.shape != (n, n):
        raise ValueError(f"J must be ({n}, {n}) for {n} coordinates (got {matrix.shape})")
    if not np.isfinite(matrix).all():
        raise ValueError("J must be finite")
    values, vectors = np.linalg.eig(matrix)
    order = np.lexsort((-values.imag, -np.abs(values)))  # by modulus, then the + imaginary part of a pair first
    values, vectors = values[order], vectors[:, order]
    for k in range(n):
        v = vectors[:, k] / np.linalg.norm(vectors[:, k])
        big = v[int(np.argmax(np.abs(v)))]
        vectors[:, k] = v * (abs(big) / big)  # largest entry real and positive
    left = np.linalg.inv(vectors)
    rho = float(np.max(np.abs(values)))
    hops = math.log(0.1) / math.log(rho) if 0 < rho < 1 else (0.0 if rho == 0 else math.inf)
    for a in (values, vectors, left):
        a.setflags(write=False)
    labels = tuple(label_vector(vectors[:, k], coordinates) for k in range(n))
    return FloquetResult(values, vectors, left, labels, coordinates, rho, hops)


# --------------------------------------------------------------------------- #
# Decay check
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class DecayCheck:
    """The nonlinear map against the dominant multiplier.

    The fixed point is perturbed by `amplitude` (2-norm, coordinates' units)
    along the dominant eigenvector (its real part for a complex pair) and
    `hops` full hops are run. c_k = w^H (x_k - x*), with w the dominant
    left eigenvector, is the deviation's coordinate along the mode; it
    obeys c_k+1 = lambda c_k to first order, also for a complex pair (where
    c is complex and |c| follows |lambda| exactly while the real deviation
    rotates in the 2D invariant plane). predicted: |lambda|; multiplier:
    lambda; measured (hops,): |c_k+1| / |c_k| per hop; measured_norm
    (hops,): the ratio of the deviation's 2-norm per hop (for information:
    the other modes and, for a complex pair, the rotation make it oscillate);
    rel_error: max over hops of |measured / predicted - 1|.
    """

    predicted: float
    multiplier: complex
    label: str
    measured: tuple[float, ...]
    measured_norm: tuple[float, ...]
    rel_error: float
    amplitude: float
    hops: int

    def to_json(self) -> dict:
        return {
            "predicted": self.predicted, "multiplier": [self.multiplier.real, self.multiplier.imag], "label": self.label,
            "measured": list(self.measured), "measured_norm": list(self.measured_norm), "rel_error": self.rel_error,
            "amplitude": self.amplitude, "hops": self.hops,
        }  # fmt: skip


def decay_check(return_map, orbit: Orbit, floquet_result: FloquetResult, hops: int = 4, amplitude: float = 1e-6,
                mode: int = 0) -> DecayCheck:  # fmt: skip
    """Perturb the fixed point along eigenvector `mode` (0: the dominant), run `hops` hops, compare per-hop ratios.

    amplitude: perturbation size (2-norm in the coordinates' units); small
    enough that amplitude * rho^hops stays in the linear range of the map
    (and on the fixed point's smooth branch). Raises `HopFailed` if a hop fails.
    """
    n = _check_map(return_map)
    if not isinstance(orbit, Orbit) or not isinstance(floquet_result, FloquetResult):
        raise TypeError("decay_check takes an Orbit and a FloquetResult")
    if len(floquet_result.multipliers) != n or orbit.fixed_point.shape != (n,):
        raise ValueError(f"orbit and floquet_result must have the map's {n} coordinates")
    if isinstance(hops, bool) or not isinstance(hops, (int, np.integer)) or hops < 1:
        raise ValueError(f"hops must be a positive integer (got {hops!r})")
    if not (isinstance(amplitude, (int, float)) and math.isfinite(amplitude) and amplitude > 0):
        raise ValueError(f"amplitude must be a positive number (got {amplitude!r})")
    if isinstance(mode, bool) or not isinstance(mode, (int, np.integer)) or not 0 <= mode < n:
        raise ValueError(f"mode must be an index in [0, {n}) (got {mode!r})")
    lam = complex(floquet_result.multipliers[mode])
    direction = np.real(floquet_result.eigenvectors[:, mode])
    direction = direction / np.linalg.norm(direction)
    w = floquet_result.left_eigenvectors[mode]
    x_star = orbit.fixed_point
    x = x_star + amplitude * direction
    c, size = complex(w @ (x - x_star)), float(np.linalg.norm(x - x_star))
    ratios, norm_ratios = [], []
    for _ in range(hops):
        x = evaluate(return_map, x).x_next
        c_next, size_next = complex(w @ (x - x_star)), float(np.linalg.norm(x - x_star))
        ratios.append(abs(c_next) / abs(c))
        norm_ratios.append(size_next / size)
        c, size = c_next, size_next
    predicted = abs(lam)
    rel_error = max(abs(r / predicted - 1.0) for r in ratios) if predicted > 0 else math.inf
    return DecayCheck(predicted, lam, floquet_result.labels[mode], tuple(ratios), tuple(norm_ratios), float(rel_error),
                      float(amplitude), int(hops))  # fmt: skip


def compare_jacobians(analytic, fd, threshold: float = 1e-3) -> tuple[float, tuple[int, int]]:
    """max over entries with |J_fd| > threshold of |J_an - J_fd| / |J_fd|, and the (row, column) where it occurs."""
    A = analytic.matrix if hasattr(analytic, "matrix") else np.asarray(analytic, dtype=float)
    B = fd.matrix if hasattr(fd, "matrix") else np.asarray(fd, dtype=float)
    if A.shape != B.shape:
        raise ValueError(f"the Jacobians must have the same shape (got {A.shape} and {B.shape})")
    mask = np.abs(B) > threshold
    if not mask.any():
        return 0.0, (-1, -1)
    rel = np.where(mask, np.abs(A - B) / np.where(mask, np.abs(B), 1.0), 0.0)
    i, j = np.unravel_index(int(np.argmax(rel)), rel.shape)
    return float(rel[i, j]), (int(i), int(j))


# --------------------------------------------------------------------------- #
# The whole analysis
# --------------------------------------------------------------------------- #


def _controller_label(factory, controller) -> str:
    # The CLI and the studies pass a factory with a `name` (hopopt.experiment.ControllerFactory);
    # functools.partial(make_controller, "hfa") works too. Otherwise the controller's class.
    name = getattr(factory, "name", None)
    if isinstance(name, str):
        return name
    if isinstance(factory, functools.partial) and factory.args and isinstance(factory.args[0], str):
        return factory.args[0]
    return type(controller).__name__


@dataclass(frozen=True)
class OrbitAnalysis:
    """Orbit, Jacobian(s), multipliers and decay check of one closed loop (`analyse_orbit`).

    method: the Jacobian the multipliers come from ("fd" or "analytic");
    requested_method: what was asked ("fd", "analytic", "both"); jacobian:
    the `FDJacobian` (None when only the analytic one was computed);
    analytic: the `AnalyticJacobian` (None for "fd" or when it failed);
    fd_vs_analytic_max_rel / fd_vs_analytic_entry: with both, max over the
    entries with |J_fd| > 1e-3 of |J_an - J_fd| / |J_fd| and where (row,
    column names); analytic_fallback_reason: why the analytic Jacobian was
    not used for an analytic or both request (None when it was).
    """

    orbit: Orbit
    jacobian: FDJacobian | None
    floquet: FloquetResult
    decay_check: DecayCheck
    method: str
    controller: str
    v_des: tuple[float, float]
    wall_time_s: float
    requested_method: str = "fd"
    analytic: AnalyticJacobian | None = None
    fd_vs_analytic_max_rel: float | None = None
    fd_vs_analytic_entry: tuple[str, str] | None = None
    analytic_fallback_reason: str | None = None

    def to_json(self) -> dict:
        o, f, fd = self.orbit, self.floquet.to_json(), self.jacobian
        return {
            "coordinates": list(o.coordinates), "units": list(o.units), "fixed_point": o.fixed_point.tolist(),
            "period_s": o.period_s, "apex_height_m": o.apex_height_m, "stance_time_s": o.stance_time_s,
            "multipliers": f["multipliers"], "eigenvectors": f["eigenvectors"], "spectral_radius": f["spectral_radius"],
            "hops_to_decay_10x": f["hops_to_decay_10x"], "method": self.method, "requested_method": self.requested_method,
            "newton_residual": o.newton_residual,
            "fd_steps": dict(zip(o.coordinates, fd.steps.tolist())) if fd is not None else None,
            "fd_difference": fd.difference if fd is not None else None,
            "fd_consistent": fd.consistent if fd is not None else None,
            "fd_switches": list(fd.switches) if fd is not None else None,
            "analytic": self.analytic.to_json() if self.analytic is not None else None,
            "fd_vs_analytic_max_rel": self.fd_vs_analytic_max_rel,
            "fd_vs_analytic_entry": list(self.fd_vs_analytic_entry) if self.fd_vs_analytic_entry is not None else None,
            "analytic_fallback_reason": self.analytic_fallback_reason,
            "decay_check": self.decay_check.to_json(), "controller": self.controller, "v_des": list(self.v_des),
            "wall_time_s": self.wall_time_s,
        }  # fmt: skip


def analyse_orbit(params: Params, controller_factory: Callable[[Params], Controller], v_des=(0.0, 0.0), method: str = "fd",
                  progress=None, workers: int = 1, plant: str = "srb", x0=None, decay_hops: int = 4) -> OrbitAnalysis:  # fmt: skip
    """Find the hopping orbit of a controller (factory) at v_des (2,) m/s and its multipliers; see the module docstring.

    method: "fd" (central finite differences of the return map, two step
    sizes), "analytic" (`analytic.analytic_jacobian`, HFA controllers only,
    ValueError otherwise: for Newton and the multipliers; where it cannot be
    trusted on the orbit, FD is used and `analytic_fallback_reason` says
    why) or "both" (as "analytic", plus FD and their comparison);
    progress: callable taking a str per step, or None; workers: local
    processes for the FD hops; x0: Newton's start (default: the map's
    initial guess).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS} (got {method!r})")
    start = time.perf_counter()
    say = progress if callable(progress) else (lambda message: None)
    return_map = ReturnMap(params, controller_factory, v_des=v_des, plant=plant)
    if method != "fd":
        check_analytic_support(return_map.controller)
    newton = None if method == "fd" else functools.partial(_newton_jacobian, workers=workers)
    orbit = find_orbit(return_map, x0=x0, progress=progress, workers=workers, jacobian=newton)
    analytic, fd, reason = None, None, None
    if method != "fd":
        say(f"orbit: fixed point found (residual {orbit.newton_residual:.2e}); analytic Jacobian")
        analytic, reason = _analytic_at(return_map, orbit.fixed_point)
        if reason is not None:
            say(f"orbit: the analytic Jacobian is not used ({reason}); FD instead")
    if method in ("fd", "both") or reason is not None:
        say(f"orbit: FD Jacobian with two steps (residual {orbit.newton_residual:.2e})")
        fd = jacobian_fd(return_map, orbit.fixed_point, workers=workers, check=True, center=orbit.evaluation)
    used, used_name = (analytic, "analytic") if analytic is not None and reason is None else (fd, "fd")
    max_rel = entry = None
    if analytic is not None and fd is not None:
        max_rel, (i, j) = compare_jacobians(analytic, fd, COMPARE_THRESHOLD)
        entry = (return_map.coordinates[i], return_map.coordinates[j]) if i >= 0 else None
    result = floquet(used, return_map.coordinates)
    say(f"orbit: spectral radius {result.spectral_radius:.4g} ({result.labels[0]}); decay check")
    try:
        check = decay_check(return_map, orbit, result, hops=decay_hops)
    except HopFailed as err:
        raise HopFailed(f"decay check: {err.reason}", err.time_s) from None
    return OrbitAnalysis(orbit, fd, result, check, used_name, _controller_label(controller_factory, return_map.controller),
                         (float(return_map.v_des[0]), float(return_map.v_des[1])), time.perf_counter() - start,
                         requested_method=method, analytic=analytic, fd_vs_analytic_max_rel=max_rel, fd_vs_analytic_entry=entry,
                         analytic_fallback_reason=reason)  # fmt: skip


def _analytic_at(return_map: ReturnMap, x) -> tuple[AnalyticJacobian | None, str | None]:
    """The analytic Jacobian at x and, when it cannot be used there, why (None if it can)."""
    try:
        analytic = analytic_jacobian(return_map, x)
    except UnsupportedHybridEvent as err:
        return None, f"not covered by the analytic derivatives: {err}"
    if analytic.trusted:
        return analytic, None
    more = f" (+{len(analytic.issues) - 3} more)" if len(analytic.issues) > 3 else ""
    return analytic, "; ".join(analytic.issues[:3]) + more


def _newton_jacobian(return_map, x, evaluation, workers: int = 1):
    """Newton's Jacobian for the analytic methods: the analytic one, or FD where the hop is not covered."""
    try:
        return analytic_jacobian(return_map, x)
    except UnsupportedHybridEvent:
        return jacobian_fd(return_map, x, workers=workers, check=False, center=evaluation)
