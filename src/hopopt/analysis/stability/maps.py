"""Gain and parameter maps: phase margin or spectral radius over one or two parameters of `Params`.

A map axis is a dotted TOML path with a range, `PATH=LO:HI:N` (e.g.
`hfa.K_omega_flight=1:60:12`, or `robot.inertia_diag[0:2]=0.03:0.09:7`, which
sets roll and pitch inertia together). Each grid point is a validated copy of
the parameters (`hopopt.params.with_values`), so a value the loader would
reject is reported with its grid point before anything is computed. The
points are evaluated in parallel over local processes (`workers`), in a
deterministic order of results.

Quantities:

* ``phase_margin`` (deg): the attitude loop of one phase and axis
  (`hopopt.analysis.stability.margins`); the stability boundary drawn is
  where the dominant closed-loop pole crosses the unit circle.
* ``spectral_radius`` (-): of the hopping orbit's return map
  (`hopopt.analysis.stability.orbit`, finite differences), for the
  controller the factory builds; a point where Newton finds no orbit (or the
  robot falls) is "no orbit found" (NaN in the grid, its reason in
  `status`). The boundary is rho = 1.

The paper's point (the values of the given parameter set) is marked on the
figures.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from hopopt.analysis.stability.orbit import _check_workers
from hopopt.fileio import mkstemp_public, write_json_atomically
from hopopt.params import ParameterError, Params, resolve_path, scalar_path_value, with_values

__all__ = ["MapAxis", "MapResult", "QUANTITIES", "parse_axis", "parameter_map", "save_map_figures"]

QUANTITIES = ("phase_margin", "spectral_radius")


@dataclass(frozen=True)
class MapAxis:
    """One axis of a map: a dotted parameter path and n values from lo to hi (linear)."""

    path: str
    lo: float
    hi: float
    n: int
    unit: str = ""  # the parameter's unit (filled by `parameter_map`)

    @property
    def values(self) -> np.ndarray:
        return np.linspace(self.lo, self.hi, self.n)

    def to_json(self) -> dict:
        return {"path": self.path, "unit": self.unit, "lo": self.lo, "hi": self.hi, "n": self.n, "values": self.values.tolist()}


def parse_axis(text: str, params: Params | None = None) -> MapAxis:
    """`"hfa.K_R_flight=1:100:12"` -> MapAxis; with `params`, the path must name a numeric parameter."""
    if not isinstance(text, str) or "=" not in text:
        raise ValueError(f"a map axis must look like PATH=LO:HI:N, e.g. hfa.K_R_flight=1:100:12 (got {text!r})")
    path, _, spec = text.partition("=")
    parts = spec.split(":")
    if len(parts) != 3:
        raise ValueError(f"{text}: the range must be LO:HI:N")
    try:
        lo, hi = float(parts[0]), float(parts[1])
        n = int(parts[2])
    except ValueError:
        raise ValueError(f"{text}: LO and HI must be numbers and N an integer") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{text}: LO and HI must be finite")
    if n < 2:
        raise ValueError(f"{text}: N must be at least 2 (got {n})")
    if not lo < hi:
        raise ValueError(f"{text}: LO must be below HI (got {lo} >= {hi})")
    path = path.strip()
    if params is not None:
        resolve_path(params, path)  # a ParameterError (ValueError) names a path that is not a scalar
    return MapAxis(path, lo, hi, n)


def _json_grid(values) -> list[list[float | None]]:
    """A 2D grid as JSON rows, NaN (nothing found) as None."""
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in np.asarray(values, dtype=float)]


@dataclass(frozen=True)
class MapResult:
    """A computed map. values: (ny, nx) (ny = 1 for a 1D map), NaN where nothing was found;
    status: (ny, nx) strings ("ok" or why not); boundary: the grid whose zero level is the
    stability boundary (dominant |z| - 1 for margins, rho - 1 for orbits); paper_point:
    the parameter set's own values on each axis."""

    quantity: str
    phase: str | None
    axis_name: str | None
    x: MapAxis
    y: MapAxis | None
    values: np.ndarray
    boundary: np.ndarray
    status: np.ndarray
    paper_point: tuple[float, ...]
    controller: str | None = None
    extra: dict = field(default_factory=dict)

    @property
    def unit(self) -> str:
        return "deg" if self.quantity == "phase_margin" else "-"

    def to_json(self) -> dict:
        return {
            "quantity": self.quantity,
            "unit": self.unit,
            "phase": self.phase,
            "axis": self.axis_name,
            "controller": self.controller,
            "x": self.x.to_json(),
            "y": None if self.y is None else self.y.to_json(),
            "values": _json_grid(self.values),
            "boundary": _json_grid(self.boundary),
            "status": self.status.tolist(),
            "paper_point": list(self.paper_point),
            **self.extra,
        }


# --------------------------------------------------------------------------- #
# Point evaluations (module level: they run in worker processes)
# --------------------------------------------------------------------------- #


def _margin_point(params: Params, phase: str, axis: str, sensing: str) -> tuple[float, float, str, float]:
    from hopopt.analysis.stability.margins import loop_model, margins

    result = margins(loop_model(params, phase, axis, sensing=sensing))
    return float(result.phase_margin_deg), float(abs(result.dominant_pole)) - 1.0, "ok", math.nan


def _orbit_point(params: Params, controller_factory: Callable, v_des: tuple[float, float]) -> tuple[float, float, str, float]:
    """(rho, rho - 1, status, rho of the modes that are not mostly vertical) of the orbit at one grid point.

    The analytic Jacobian where the controller supports it (it falls back to
    finite differences by itself where it cannot be trusted), else FD.
    """
    from hopopt.analysis.stability.floquet import analyse_orbit
    from hopopt.analysis.stability.hop import HopFailed
    from hopopt.analysis.stability.orbit import OrbitNotFound
    from hopopt.analysis.stability.tick_jacobian import check_analytic_support

    try:
        check_analytic_support(controller_factory(params))
        method = "analytic"
    except ValueError:
        method = "fd"
    try:
        result = analyse_orbit(params, controller_factory, v_des=v_des, method=method, decay_hops=1).to_json()
    except (OrbitNotFound, HopFailed) as err:
        return math.nan, math.nan, f"no orbit found: {err}", math.nan
    rho = float(result["spectral_radius"])
    # The vertical mode (apex height and the leg rates) flips at 500 Hz whatever the Raibert gains;
    # the largest multiplier of the other modes is what the foot placement decides.
    others = [v["modulus"] for v in result["eigenvectors"] if abs(complex(*v["components"]["z"])) < 0.5]
    return rho, rho - 1.0, "ok", float(max(others)) if others else math.nan


def _evaluate(index: tuple[int, int], params: Params, evaluate: Callable) -> tuple[tuple[int, int], tuple[float, float, str]]:
    return index, evaluate(params)


# --------------------------------------------------------------------------- #


def parameter_map(
    params: Params,
    x: MapAxis,
    y: MapAxis | None = None,
    quantity: str = "phase_margin",
    phase: str = "flight",
    axis: str = "roll",
    sensing: str = "realistic",
    controller_factory: Callable | None = None,
    controller_name: str | None = None,
    v_des=(0.0, 0.0),
    workers: int | None = None,
    progress: bool = False,
) -> MapResult:
    """Compute a 1D (y None) or 2D map of `quantity` over the grid of `x` (and `y`).

    phase/axis/sensing: the loop of a phase_margin map; controller_factory
    (`Callable[[Params], Controller]`) and v_des (2,) m/s: the orbit of a
    spectral_radius map. workers: local processes (default: all cores; 1
    runs in this process). Raises ValueError naming the grid point whose
    values the parameter loader rejects.
    """
    if quantity not in QUANTITIES:
        raise ValueError(f"quantity must be one of {QUANTITIES} (got {quantity!r})")
    if not isinstance(x, MapAxis) or (y is not None and not isinstance(y, MapAxis)):
        raise TypeError("x and y must be MapAxis (see parse_axis)")
    x_path = resolve_path(params, x.path)
    y_path = None if y is None else resolve_path(params, y.path)
    if y_path is not None and x_path.name == y_path.name and set(x_path.entries) & set(y_path.entries):
        raise ValueError(f"x ({x.path}) and y ({y.path}) set the same parameter entry; a map needs two different ones")
    x = replace(x, unit=x_path.unit)
    y = None if y is None else replace(y, unit=y_path.unit)
    if quantity == "phase_margin":
        if phase not in ("flight", "stance"):
            raise ValueError(f"phase must be 'flight' or 'stance' (got {phase!r})")
        if axis not in ("roll", "pitch"):
            raise ValueError(f"axis must be 'roll' or 'pitch' (got {axis!r})")
        evaluate = partial(_margin_point, phase=phase, axis=axis, sensing=sensing)
    else:
        if controller_factory is None or not callable(controller_factory):
            raise ValueError("a spectral_radius map needs a controller_factory (Callable[[Params], Controller])")
        v = np.asarray(v_des, dtype=float)
        if v.shape != (2,) or not np.isfinite(v).all():
            raise ValueError(f"v_des must be two finite velocities in m/s (got {v_des!r})")
        evaluate = partial(_orbit_point, controller_factory=controller_factory, v_des=(float(v[0]), float(v[1])))

    ys = [None] if y is None else list(y.values)
    points: dict[tuple[int, int], Params] = {}
    for j, yv in enumerate(ys):
        for i, xv in enumerate(x.values):
            values = {x.path: float(xv)} if yv is None else {x.path: float(xv), y.path: float(yv)}
            try:
                points[(j, i)] = with_values(params, values)
            except ParameterError as err:
                where = ", ".join(f"{k} = {v:.6g}" for k, v in values.items())
                raise ValueError(f"grid point ({where}): {err}") from None

    shape = (len(ys), x.n)
    values_grid = np.full(shape, np.nan)
    boundary = np.full(shape, np.nan)
    status = np.full(shape, "", dtype=object)
    secondary = np.full(shape, np.nan)
    workers = (os.cpu_count() or 1) if workers is None else _check_workers(workers)
    bar = _progress_bar(len(points), quantity) if progress else None

    def record(index, outcome):
        values_grid[index], boundary[index], status[index], secondary[index] = outcome
        if bar is not None:
            bar.update(1)

    if workers == 1:
        for index, point in points.items():
            record(index, evaluate(point))
    else:
        import multiprocessing

        # spawn: CasADi, ProxSuite and BLAS threads do not survive a fork reliably.
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_evaluate, index, point, evaluate) for index, point in points.items()]
            for future in as_completed(futures):
                record(*future.result())
    if bar is not None:
        bar.close()
    paper = tuple(scalar_path_value(params, a.path) for a in (x, y) if a is not None)
    return MapResult(
        quantity=quantity,
        phase=phase if quantity == "phase_margin" else None,
        axis_name=axis if quantity == "phase_margin" else None,
        x=x, y=y, values=values_grid, boundary=boundary, status=status.astype(str), paper_point=paper,
        controller=controller_name,
        extra={"sensing": sensing} if quantity == "phase_margin" else {
            "v_des": [float(v) for v in v_des],
            "non_vertical_spectral_radius": _json_grid(secondary),
        },
    )  # fmt: skip


def _progress_bar(total: int, quantity: str):
    import sys

    from tqdm import tqdm

    return tqdm(total=total, unit="point", desc=f"map {quantity}", disable=not sys.stderr.isatty(), leave=False)


# --------------------------------------------------------------------------- #
# Figures
# --------------------------------------------------------------------------- #


def _label(axis: MapAxis) -> str:
    return f"{axis.path} [{axis.unit}]" if axis.unit else axis.path


def save_map_figures(result: MapResult, out_dir, stem: str = "map") -> list[Path]:
    """The map as PNG + PDF (and its JSON beside them): colour = the quantity, black line = the
    stability boundary, red star = the parameter set's own point. Written whole or not at all."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = "phase margin (deg)" if result.quantity == "phase_margin" else "spectral radius of the return map (-)"
    title = f"{name}" + (f", {result.phase} {result.axis_name} loop" if result.phase else f", {result.controller} orbit")
    fig, ax = plt.subplots(figsize=(6.4, 4.8), constrained_layout=True)
    xs = result.x.values
    if result.y is None:
        ax.plot(xs, result.values[0], "o-", color="tab:blue")
        reference = 0.0 if result.quantity == "phase_margin" else 1.0
        ax.axhline(reference, color="k", lw=1, label="stability boundary")
        ax.axvline(result.paper_point[0], color="tab:red", ls="--", label="parameter set")
        ax.set_ylabel(name)
        ax.legend()
    else:
        ys = result.y.values
        X, Y = np.meshgrid(xs, ys)
        values = np.ma.masked_invalid(result.values)
        mesh = ax.pcolormesh(X, Y, values, shading="nearest", cmap="RdYlGn" if result.quantity == "phase_margin" else "RdYlGn_r")
        fig.colorbar(mesh, ax=ax, label=name)
        finite = np.isfinite(result.boundary)
        if finite.sum() >= 4 and np.nanmin(result.boundary) < 0 < np.nanmax(result.boundary):
            ax.contour(X, Y, np.where(finite, result.boundary, np.nan), levels=[0.0], colors="k", linewidths=1.5)
        missing = ~np.isfinite(result.values)
        if missing.any():
            ax.plot(X[missing], Y[missing], "x", color="0.3", label="no orbit found")
        ax.plot(*result.paper_point, marker="*", color="tab:red", ms=14, mec="k", ls="none", label="parameter set")
        ax.set_ylabel(_label(result.y))
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel(_label(result.x))
    ax.set_title(title + "\nblack: stability boundary", fontsize=9)
    # Both figures are drawn to temporary names first and renamed only when both exist.
    staged = []
    try:
        for ext in ("png", "pdf"):
            fd, tmp = mkstemp_public(dir=out, prefix=f".{stem}.", suffix=f".{ext}")
            os.close(fd)
            staged.append((Path(tmp), out / f"{stem}.{ext}"))
            fig.savefig(tmp, dpi=150, format=ext)
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    finally:
        plt.close(fig)
    paths = []
    for tmp, final in staged:
        os.replace(tmp, final)
        paths.append(final)
    paths.append(write_json_atomically(out / f"{stem}.json", result.to_json()))
    return paths
