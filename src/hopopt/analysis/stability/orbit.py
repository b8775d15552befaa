"""The hopping orbit: apex section, reduced coordinates, the return map, Newton shooting and its FD Jacobian.

Poincare section: the apex, v_z = 0 in flight (after a stance). The full SRB
plant state there (27 numbers, `SRBPlant.pack`) has neutral directions that
the reduced state removes:

* horizontal position x, y: on flat uniform ground the closed loop does not
  depend on them (the controller sees them but uses only velocities and the
  leg kinematics);
* yaw: uncontrolled (`R_des` keeps the current yaw). The full state is
  rotated about the world z axis into the heading frame at each section
  (yaw = 0), and the commanded velocity is kept fixed in the heading frame:
  every hop starts at yaw 0, where the world and heading frames agree, with
  v_des as given (within a hop it is held in that frame while the robot's yaw
  drifts by omega_z times the period, about 1 deg). A rotation of the whole
  state about world z is a symmetry of the plant (gravity along z, isotropic
  rigid contact) and of the HFA (yaw-free attitude error, Raibert offset in
  the heading frame) except for the friction polygon, whose edges are fixed
  in the world (`hfa.allocation.friction_polygon`, active only at the
  friction limit), and round-off. The robot itself is only 3-fold symmetric
  about its own z axis (three chains, three rotors, unbalanced spins), so
  turning the robot relative to its heading is not a symmetry; yaw is
  treated as an approximate symmetry and its removal is checked, not
  assumed (measured: hops
  from yaw-rotated and translated copies of one apex state agree to 5e-15 in
  the reduced coordinates, `tests/test_stability_orbit.py`);
* time: the section itself (and the controller clock is re-synchronised
  there, `hopopt.analysis.stability.hop`).

Reduced state (`COORDINATES`, `UNITS`, 17 numbers): z (m, CoM height above the
ground), v_x, v_y (m/s, heading frame), roll, pitch (rad, ZYX: invariant to
the yaw rotation), omega_x, omega_y, omega_z (rad/s, body), q_1..3 (rad, hip
angles), qd_1..3 (rad/s), thrust_1..3 (N, the rotor lag states). v_z is 0 on
the section and is dropped. Every continuous state of the SRB plant is there
except the neutral ones; the HFA keeps no state across the section (see hop.py).

The map is piecewise smooth: the controller's phase switches happen at
ticks, so where a perturbation moves the touchdown or liftoff detection by
one tick the map jumps (for the HFA at 500 Hz the next apex height jumps
by ~1 cm at branch edges ~4.5 mm of apex height apart: a sawtooth). Each branch (fixed ticks per
phase, `MapEvaluation.signature`) is smooth and may or may not hold its own
fixed point; `find_orbit` moves between branches, `jacobian_fd` reports
the coordinates whose perturbations crossed a branch boundary.

The generic machinery (`find_orbit`, `jacobian_fd`, and `floquet` in
floquet.py) works on any `PoincareMap`: an object with `coordinates`,
`units` and `__call__(x (n,)) -> (n,)`; optionally `evaluate(x) ->
MapEvaluation` (the next state plus the period and a discrete `signature`
used to detect phase switches that moved by a tick), `initial_guess()` and
`fd_steps()`. `ReturnMap` is the hopping robot's; `vertical_hopper.py` has a
1D one.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from hopopt.analysis.stability.hop import SUPPORTED_PLANTS, HopFailed, HopRecord, HopSimulator
from hopopt.interface import Controller
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.params import Params
from hopopt.sim.integrator import IntegratorSettings
from hopopt.sim.plant import NX

__all__ = [
    "COORDINATES", "UNITS", "FD_STEP_BY_UNIT", "ORBIT_INTEGRATOR_SETTINGS", "to_reduced", "to_full", "heading",
    "PoincareMap", "MapEvaluation", "ReturnMap", "Orbit", "OrbitNotFound", "find_orbit",
    "FDJacobian", "jacobian_fd", "evaluate",
]  # fmt: skip

COORDINATES: tuple[str, ...] = (
    "z", "v_x", "v_y", "roll", "pitch", "omega_x", "omega_y", "omega_z",
    "q_1", "q_2", "q_3", "qd_1", "qd_2", "qd_3", "thrust_1", "thrust_2", "thrust_3",
)  # fmt: skip
UNITS: tuple[str, ...] = ("m", "m/s", "m/s", "rad", "rad", "rad/s", "rad/s", "rad/s",
                          "rad", "rad", "rad", "rad/s", "rad/s", "rad/s", "N", "N", "N")  # fmt: skip
# Central-difference step per unit: 1e-6 of a typical scale (1 m, 1 rad, 10 m/s, 10 rad/s, 10 N).
# Small enough that a perturbation rarely moves a controller phase switch by a tick (it
# moves the crossing times by ~1e-6 s against a 2 ms tick), large enough that the
# round-off of a hop (~1e-15 relative) stays ~1e-9 of the difference.
FD_STEP_BY_UNIT: dict[str, float] = {"m": 1e-6, "rad": 1e-6, "m/s": 1e-5, "rad/s": 1e-5, "N": 1e-5}
N_REDUCED = len(COORDINATES)
# The return map locates the plant's events to 1e-13 s instead of the simulator's 1e-10 s:
# the touchdown time's bracket is the noise floor of the map (1e-10 s of touchdown moves the
# next apex by ~1e-10 m), and of its finite differences (~5e-5 relative with 1e-6 steps;
# ~1e-7 with 1e-13 s, at the same cost). Trajectories agree with `simulate`'s to that bracket.
ORBIT_INTEGRATOR_SETTINGS = IntegratorSettings(time_tol=1e-13)


# --------------------------------------------------------------------------- #
# Section coordinates
# --------------------------------------------------------------------------- #


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _full_array(x_full) -> np.ndarray:
    x = np.asarray(x_full, dtype=float)
    if x.shape != (NX,):
        raise ValueError(f"full state must have the SRB plant's shape ({NX},) (got {x.shape})")
    if not np.isfinite(x).all():
        raise ValueError("full state must be finite")
    return x


def heading(x_full) -> float:
    """ZYX yaw (rad) of a full state (27,): the heading frame's angle about world z."""
    R = _full_array(x_full)[6:15].reshape(3, 3)
    return math.atan2(R[1, 0], R[0, 0])


def to_reduced(x_full) -> np.ndarray:
    """Full SRB state (27,) at the section -> reduced state (17,) (`COORDINATES`); drops x, y, yaw and v_z."""
    x = _full_array(x_full)
    R = x[6:15].reshape(3, 3)
    Rz = _rot_z(heading(x))
    v_heading = Rz.T @ x[3:6]
    # Row 2 of R is that of Rz(yaw)^T R: roll and pitch do not see the yaw removal.
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    return np.concatenate([[x[2], v_heading[0], v_heading[1], roll, pitch], x[15:18], x[18:21], x[21:24], x[24:27]])


def to_full(x_reduced, yaw: float = 0.0, position_xy=(0.0, 0.0)) -> np.ndarray:
    """Reduced state (17,) -> full SRB state (27,) at the section, v_z = 0, with the given yaw (rad) and x, y (m)."""
    x = _reduced_array(x_reduced)
    if not math.isfinite(yaw):
        raise ValueError(f"yaw must be finite (got {yaw!r})")
    xy = np.asarray(position_xy, dtype=float)
    if xy.shape != (2,) or not np.isfinite(xy).all():
        raise ValueError(f"position_xy must be two finite numbers in m (got {position_xy!r})")
    z, v_x, v_y, roll, pitch = x[0:5]
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    R_tilt = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])  # Ry(pitch) Rx(roll)
    Rz = _rot_z(yaw)
    R = Rz @ R_tilt
    v = Rz @ np.array([v_x, v_y, 0.0])
    return np.concatenate([[xy[0], xy[1], z], v, R.ravel(), x[5:8], x[8:11], x[11:14], x[14:17]])


def _reduced_array(x_reduced) -> np.ndarray:
    x = np.asarray(x_reduced, dtype=float)
    if x.shape != (N_REDUCED,):
        raise ValueError(f"reduced state must have shape ({N_REDUCED},) = {COORDINATES} (got {x.shape})")
    if not np.isfinite(x).all():
        raise ValueError(f"reduced state must be finite (non-finite: {[c for c, v in zip(COORDINATES, x) if not math.isfinite(v)]})")
    if abs(x[3]) >= math.pi / 2 or abs(x[4]) >= math.pi / 2:
        raise ValueError(f"roll and pitch must be inside (-pi/2, pi/2) rad (got {x[3]!r}, {x[4]!r})")
    return x


# --------------------------------------------------------------------------- #
# Return maps
# --------------------------------------------------------------------------- #


@runtime_checkable
class PoincareMap(Protocol):
    """A return map R^n -> R^n with named coordinates (what `find_orbit`, `jacobian_fd`, `floquet` need).

    coordinates (n,) names and units (n,) of the state; `__call__(x (n,)) ->
    x_next (n,)`. Optional, used when present: `evaluate(x) -> MapEvaluation`,
    `initial_guess() -> (n,)`, `fd_steps() -> (n,)` (central-difference steps,
    in the coordinates' units). A map raises `HopFailed` where it is not defined.
    """

    coordinates: tuple[str, ...]
    units: tuple[str, ...]

    def __call__(self, x: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class MapEvaluation:
    """One evaluation of a return map at x: the next state x_next (n,) and what the hop was.

    period_s (s), apex_height_m (m), stance_time_s (s): NaN when the map does
    not say; signature: a hashable summary of the evaluation's discrete
    structure (the HFA's ticks per controller phase); two evaluations on one
    smooth branch of a piecewise-smooth map have equal signatures (None: the
    map has no discrete structure); record: the map's own record (`HopRecord`).
    """

    x_next: np.ndarray
    period_s: float = math.nan
    apex_height_m: float = math.nan
    stance_time_s: float = math.nan
    signature: object = None
    record: object = None


def evaluate(return_map, x) -> MapEvaluation:
    """`return_map.evaluate(x)` if the map has it, else a `MapEvaluation` of `return_map(x)`."""
    if hasattr(return_map, "evaluate"):
        return return_map.evaluate(x)
    return MapEvaluation(x_next=np.asarray(return_map(x), dtype=float))


def _check_map(return_map) -> int:
    if not isinstance(return_map, PoincareMap):
        raise TypeError(f"return_map must be a PoincareMap (coordinates, units, __call__); got {type(return_map).__name__}")
    n = len(return_map.coordinates)
    if n == 0 or len(return_map.units) != n:
        raise ValueError(f"return_map must name n >= 1 coordinates with one unit each (got {n} names, {len(return_map.units)} units)")
    return n


class ReturnMap:
    """The apex-to-apex return map of the HFA-type closed loop on flat ground (a `PoincareMap` of `COORDINATES`).

    params: the robot; controller_factory: `Callable[[Params], Controller]`
    (e.g. `functools.partial(hopopt.experiment.make_controller, "hfa")`,
    picklable, which the parallel FD needs); v_des (2,) m/s: commanded
    velocity in the heading frame; plant: "srb" only (the multibody plant is
    not supported by the orbit tool yet: its state has the leg's passive
    joints and loop closures, which these coordinates do not describe);
    max_hop_time (s): a hop's time limit; integrator_settings: event location
    (default `ORBIT_INTEGRATOR_SETTINGS`, events to 1e-13 s).

    `map(x)` -> next reduced state (17,); `map.evaluate(x)` -> `MapEvaluation`
    with the `HopRecord`; `map.full_state(x)`: the apex state a hop starts from.
    """

    coordinates = COORDINATES
    units = UNITS

    def __init__(self, params: Params, controller_factory: Callable[[Params], Controller], v_des=(0.0, 0.0),
                 plant: str = "srb", max_hop_time: float = 2.0, integrator_settings: IntegratorSettings | None = None):  # fmt: skip
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not callable(controller_factory):
            raise TypeError(f"controller_factory must be a callable Params -> Controller (got {type(controller_factory).__name__})")
        v = np.asarray(v_des, dtype=float) if not isinstance(v_des, str) else np.asarray([])
        if v.shape != (2,) or not np.isfinite(v).all():
            raise ValueError(f"v_des must be two finite numbers (v_x, v_y) in m/s, heading frame (got {v_des!r})")
        if plant not in SUPPORTED_PLANTS:
            raise ValueError(
                f"plant {plant!r} is not supported by the orbit tool yet (supported: {', '.join(SUPPORTED_PLANTS)}); "
                "the reduced coordinates are the SRB plant's state"
            )
        controller = controller_factory(params)
        if not isinstance(controller, Controller):
            raise TypeError(
                f"controller_factory must return a hopopt.interface.Controller (rate_hz, reset, step); "
                f"got {type(controller).__name__}"
            )
        if integrator_settings is None:
            integrator_settings = ORBIT_INTEGRATOR_SETTINGS
        if not isinstance(integrator_settings, IntegratorSettings):
            raise TypeError(f"integrator_settings must be IntegratorSettings (got {type(integrator_settings).__name__})")
        self.params, self.controller_factory, self.plant, self.max_hop_time = params, controller_factory, plant, max_hop_time
        self.integrator_settings = integrator_settings
        self.v_des = v
        self.v_des.setflags(write=False)
        self.controller = controller
        self.simulator = HopSimulator(params, controller, plant=plant, max_time=max_hop_time, integrator_settings=integrator_settings)
        self.n_evaluations = 0

    # Pickled as its arguments: each process builds its own plant and controller workspaces.
    def __getstate__(self):
        return (self.params, self.controller_factory, tuple(self.v_des.tolist()), self.plant, self.max_hop_time,
                self.integrator_settings)

    def __setstate__(self, state):
        self.__init__(*state)

    @property
    def controller_name(self) -> str:
        """The controller's class name (what `analyse_orbit` reports)."""
        return type(self.controller).__name__

    def full_state(self, x_reduced) -> np.ndarray:
        """The apex state (27,) a hop starts from: yaw 0 (heading frame = world), at the origin, v_z = 0."""
        return to_full(x_reduced)

    def evaluate(self, x_reduced) -> MapEvaluation:
        """One hop from the reduced apex state (17,): `MapEvaluation` (x_next (17,), period, signature = phase ticks)."""
        record: HopRecord = self.simulator.run(self.full_state(x_reduced), self.v_des)
        self.n_evaluations += 1
        return MapEvaluation(
            x_next=to_reduced(record.x_end), period_s=record.period_s, apex_height_m=record.apex_height_m,
            stance_time_s=record.stance_time_s, signature=record.phase_ticks, record=record,
        )  # fmt: skip

    def __call__(self, x_reduced) -> np.ndarray:
        return self.evaluate(x_reduced).x_next

    def initial_guess(self) -> np.ndarray:
        """Upright apex at h_des with the commanded velocity, the leg at the IK of the vertical foot, thrusts T_base / 3."""
        p = self.params
        q = Leg3RSR(p).ik([0.0, 0.0, -p.robot.l0])
        thrust = p.robot.limits.T_base / 3.0
        return np.concatenate([[p.hfa.h_des, self.v_des[0], self.v_des[1], 0.0, 0.0], np.zeros(3), q, np.zeros(3), np.full(3, thrust)])

    def fd_steps(self) -> np.ndarray:
        """Central-difference step of each coordinate (`FD_STEP_BY_UNIT`)."""
        return np.array([FD_STEP_BY_UNIT[u] for u in self.units])


# --------------------------------------------------------------------------- #
# Parallel evaluation (deterministic: each evaluation is a pure function of its point)
# --------------------------------------------------------------------------- #

_WORKER_MAP = None  # the map of a worker process (set once by the pool's initializer)


def _worker_init(return_map) -> None:
    global _WORKER_MAP
    _WORKER_MAP = return_map


def _worker_evaluate(x: np.ndarray):
    try:
        return evaluate(_WORKER_MAP, x)
    except HopFailed as err:
        return err


def _evaluate_many(return_map, points: list, workers: int) -> list:
    """MapEvaluation (or the HopFailed it raised) of each point, in order; `workers` > 1 uses local processes."""
    if workers == 1:
        out = []
        for x in points:
            try:
                out.append(evaluate(return_map, x))
            except HopFailed as err:
                out.append(err)
        return out
    with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(return_map,)) as pool:
        return list(pool.map(_worker_evaluate, points, chunksize=max(1, len(points) // (4 * workers))))


def _check_workers(workers) -> int:
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer (got {workers!r})")
    return int(workers)


# --------------------------------------------------------------------------- #
# Finite-difference Jacobian
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class FDJacobian:
    """Central-difference Jacobian of a return map at x.

    matrix (n, n): dP_i / dx_j with `steps` (n,) (the coordinates' units);
    check_steps (n,): the second step sizes (2 steps) when a check was run,
    else None; difference: max |J(h) - J(2h)| relative to max |J(h)|, both in
    step-scaled coordinates (entry (i, j) times steps_j / steps_i, so that
    mixed units compare), NaN without a check; richardson_error: the same
    difference / 3 (the O(h^2) error estimate of J(h)); consistent: the two
    agree to `CONSISTENCY_RTOL` and no switch moved (False without a check); switches: the
    coordinates whose +h / -h (or 2h) evaluations had different discrete
    signatures than the center's (a controller phase switch moved by a
    tick: that column is not a derivative); n_evaluations, wall_time_s.
    """

    matrix: np.ndarray
    steps: np.ndarray
    coordinates: tuple[str, ...]
    check_steps: np.ndarray | None
    difference: float
    richardson_error: float
    consistent: bool
    switches: tuple[str, ...]
    n_evaluations: int
    wall_time_s: float

    def to_json(self) -> dict:
        return {
            "steps": dict(zip(self.coordinates, self.steps.tolist())), "difference": self.difference,
            "richardson_error": self.richardson_error, "consistent": self.consistent,
            "switches": list(self.switches), "n_evaluations": self.n_evaluations, "wall_time_s": self.wall_time_s,
        }  # fmt: skip


CONSISTENCY_RTOL = 1e-4


def _steps_for(return_map, x: np.ndarray, steps) -> np.ndarray:
    n = len(x)
    if steps is None:
        steps = return_map.fd_steps() if hasattr(return_map, "fd_steps") else 1e-6 * np.maximum(1.0, np.abs(x))
    h = np.array(steps, dtype=float)  # a copy: it is made read-only in the result
    if h.shape != (n,) or not np.isfinite(h).all() or np.any(h <= 0):
        raise ValueError(f"steps must be {n} positive finite step sizes (got {steps!r})")
    return h


def _central(evals: list, h: np.ndarray, n: int, coordinates, center_signature, switches: set) -> np.ndarray:
    J = np.empty((n, n))
    for j in range(n):
        plus, minus = evals[2 * j], evals[2 * j + 1]
        for e in (plus, minus):
            if isinstance(e, HopFailed):
                raise HopFailed(f"finite difference along {coordinates[j]}: {e.reason}", e.time_s)
        if center_signature is not None and not (plus.signature == minus.signature == center_signature):
            switches.add(coordinates[j])
        J[:, j] = (plus.x_next - minus.x_next) / (2 * h[j])
    return J


def jacobian_fd(return_map, x, steps=None, workers: int = 1, check: bool = True, center=None) -> FDJacobian:
    """Central-difference Jacobian of `return_map` (a `PoincareMap`) at x (n,).

    steps (n,): per-coordinate steps in the coordinates' units (default: the
    map's `fd_steps()`, e.g. `FD_STEP_BY_UNIT`); check: also differentiate
    with twice the steps and report the agreement (2n more evaluations);
    workers: local processes for the evaluations (1: in this process; the
    result is the same bit for bit either way); center: the `MapEvaluation`
    at x if already known (its signature is the reference for switches).
    Raises `HopFailed` if a perturbed evaluation fails.
    """
    n = _check_map(return_map)
    x = np.asarray(x, dtype=float)
    if x.shape != (n,) or not np.isfinite(x).all():
        raise ValueError(f"x must be a finite point of shape ({n},) (got shape {x.shape})")
    workers = _check_workers(workers)
    h = _steps_for(return_map, x, steps)
    start = time.perf_counter()
    scales = [h, 2 * h] if check else [h]
    points = []
    for s in scales:
        for j in range(n):
            for sign in (1.0, -1.0):
                p = x.copy()
                p[j] += sign * s[j]
                points.append(p)
    if center is None:
        points.append(x.copy())
    evals = _evaluate_many(return_map, points, workers)
    if center is None:
        center = evals.pop()
        if isinstance(center, HopFailed):
            raise center
    switches: set[str] = set()
    coordinates = tuple(return_map.coordinates)
    J = _central(evals[: 2 * n], h, n, coordinates, center.signature, switches)
    difference = richardson = math.nan
    if check:
        J2 = _central(evals[2 * n :], 2 * h, n, coordinates, center.signature, switches)
        scale = h[None, :] / h[:, None]
        size = float(np.max(np.abs(J * scale)))
        difference = float(np.max(np.abs((J - J2) * scale))) / size if size > 0 else 0.0
        richardson = difference / 3.0
    ordered = tuple(c for c in coordinates if c in switches)
    consistent = bool(check and difference <= CONSISTENCY_RTOL and not ordered)
    J.setflags(write=False)
    h.setflags(write=False)
    check_steps = None
    if check:
        check_steps = 2 * h
        check_steps.setflags(write=False)
    return FDJacobian(J, h, coordinates, check_steps, difference, richardson, consistent, ordered, len(points), time.perf_counter() - start)


# --------------------------------------------------------------------------- #
# Newton shooting
# --------------------------------------------------------------------------- #


class OrbitNotFound(RuntimeError):
    """Newton shooting did not converge; `residual` is the last max-norm of P(x) - x, `x` the last iterate."""

    def __init__(self, message: str, residual: float, x: np.ndarray):
        super().__init__(message, residual, x)
        self.message, self.residual, self.x = message, residual, x

    def __str__(self) -> str:
        return f"{self.message} (last residual max|P(x) - x| = {self.residual:.3e})"


@dataclass(frozen=True)
class Orbit:
    """A fixed point of a return map (a periodic orbit of the hopper).

    fixed_point (n,) in `coordinates` / `units`; period_s, apex_height_m,
    stance_time_s: of the hop from it (NaN when the map does not say);
    newton_residual: max-norm of P(x) - x at the fixed point (mixed units, as
    the coordinates); iterations: Newton iterations; jacobian: the last
    Jacobian Newton used (`FDJacobian`, or what `find_orbit`'s `jacobian`
    returned; None if x0 was already a fixed point); residual_history: the
    residual after the plain iterations and each Newton step; signature: the
    discrete structure of the hop (ticks per controller phase); switches:
    coordinates along which a Jacobian of the solve saw a phase switch move
    by a tick; n_evaluations, wall_time_s; evaluation: the `MapEvaluation`
    at the fixed point.
    """

    fixed_point: np.ndarray
    coordinates: tuple[str, ...]
    units: tuple[str, ...]
    period_s: float
    apex_height_m: float
    stance_time_s: float
    newton_residual: float
    iterations: int
    jacobian: FDJacobian | None
    residual_history: tuple[float, ...]
    signature: object
    switches: tuple[str, ...]
    n_evaluations: int
    wall_time_s: float
    evaluation: MapEvaluation = field(repr=False, default=None)

    def to_json(self) -> dict:
        return {
            "coordinates": list(self.coordinates), "units": list(self.units),
            "fixed_point": self.fixed_point.tolist(), "period_s": self.period_s, "apex_height_m": self.apex_height_m,
            "stance_time_s": self.stance_time_s, "newton_residual": self.newton_residual, "iterations": self.iterations,
            "residual_history": list(self.residual_history), "signature": _jsonable(self.signature),
            "switches": list(self.switches), "n_evaluations": self.n_evaluations, "wall_time_s": self.wall_time_s,
        }  # fmt: skip


def _jsonable(value):
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    return value


def _check_tol(tol, max_iter, pre_iterations) -> None:
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number (got {tol!r})")
    for name, value, low in (("max_iter", max_iter, 1), ("pre_iterations", pre_iterations, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be an integer >= {low} (got {value!r})")


def _start(return_map, x0, n: int) -> np.ndarray:
    if x0 is None:
        if not hasattr(return_map, "initial_guess"):
            raise ValueError("x0 is required: the return map has no initial_guess()")
        x0 = return_map.initial_guess()
    x = np.array(x0, dtype=float)
    if x.shape != (n,) or not np.isfinite(x).all():
        raise ValueError(f"x0 must be a finite point of shape ({n},) (got {np.shape(x0)})")
    return x


def _try(return_map, x, counter: list):
    """(evaluation, residual) at x, or None if the hop fails or a Newton trial left the section's domain."""
    counter[0] += 1
    names = tuple(return_map.coordinates)
    tilts = [x[names.index(name)] for name in ("roll", "pitch") if name in names]
    if not (np.isfinite(x).all() and all(abs(angle) < math.pi / 2 for angle in tilts)):
        return None  # a tilt past 90 deg has no ZYX roll/pitch (and is a fall anyway)
    try:
        ev = evaluate(return_map, x)
    except HopFailed:
        return None
    return ev, float(np.max(np.abs(ev.x_next - x)))


NEW_BRANCH_GROWTH = 2.0  # a step onto an unvisited branch may raise the residual by at most this factor


def _newton_step(return_map, x, dx, ev, residual, visited: set, counter: list):
    """The accepted Newton step (x, evaluation, residual, changed_branch) or None.

    The full step is taken if it lowers the residual, or if it lands on a
    branch (signature) not visited yet with a residual below
    `NEW_BRANCH_GROWTH` times the current one: the map is piecewise smooth, and a
    branch whose smooth extension has its fixed point beyond the branch's
    edge has no fixed point, so the step moves on to the branch the
    linearization points into. Otherwise backtrack (x + dx / 2, ... 5 more).
    """
    full = _try(return_map, x + dx, counter)
    if full is not None:
        changed = full[0].signature != ev.signature
        new_branch = changed and full[0].signature not in visited
        # A new branch is explored only while the residual stays within NEW_BRANCH_GROWTH of the
        # current one: further, the linearization no longer points anywhere useful (seen diverging).
        if full[1] < (1.0 - 1e-3) * residual or (new_branch and full[1] < NEW_BRANCH_GROWTH * residual):
            return x + dx, full[0], full[1], changed
    alpha = 0.5
    for _ in range(5):
        trial = _try(return_map, x + alpha * dx, counter)
        if trial is not None and trial[1] < (1.0 - 1e-3 * alpha) * residual:
            return x + alpha * dx, trial[0], trial[1], trial[0].signature != ev.signature
        alpha *= 0.5
    return None


def find_orbit(return_map, x0=None, tol: float = 1e-9, max_iter: int = 20, progress=None, pre_iterations: int = 3,
               workers: int = 1, steps=None, jacobian=None) -> Orbit:  # fmt: skip
    """Fixed point of `return_map` (a `PoincareMap`) by Newton shooting with the FD (or a given) Jacobian.

    x0 (n,): start (default: the map's `initial_guess()`), followed by
    `pre_iterations` plain iterations x <- P(x) (they help when the orbit
    attracts; they do no harm when it does not). Newton: solve (J - I) dx =
    -(P(x) - x) with the central-difference J (`jacobian_fd`, `steps`,
    `workers`). The map is piecewise smooth (a controller phase switch that
    moves by a tick changes the branch, `MapEvaluation.signature`), so a step
    is taken if it lowers the max-norm residual or lands on a branch not
    visited yet (see `_newton_step`), else it is halved up to 5 times. The
    Jacobian is reused (chord iterations) while the residual falls by 4x per
    step on one branch, refreshed otherwise. tol: max-norm of P(x) - x to
    stop at (coordinates' units). progress: callable taking a one-line str
    per step (e.g. print), or None. jacobian: None (central differences) or
    a callable (return_map, x, evaluation) -> an object with `matrix` (n, n),
    `switches` and `n_evaluations` (e.g. the analytic Jacobian of
    `analytic.py`), used instead of `jacobian_fd`. Raises `OrbitNotFound`
    (with the last residual) after `max_iter` Newton steps, when no step is
    accepted with a fresh Jacobian, or when a hop fails before Newton starts.
    """
    if jacobian is not None and not callable(jacobian):
        raise TypeError(f"jacobian must be None or a callable (return_map, x, evaluation) -> Jacobian (got {type(jacobian).__name__})")
    n = _check_map(return_map)
    _check_tol(tol, max_iter, pre_iterations)
    workers = _check_workers(workers)
    say = progress if callable(progress) else (lambda message: None)
    start, counter = time.perf_counter(), [0]
    x, ev = _plain_iterations(return_map, _start(return_map, x0, n), pre_iterations, counter)
    residual = float(np.max(np.abs(ev.x_next - x)))
    history = [residual]
    say(f"orbit: after {pre_iterations} plain iterations, residual {residual:.3e}")
    jac, used, fresh, switches, visited = None, None, False, set(), {ev.signature}
    while residual > tol:
        if len(history) > max_iter:
            raise OrbitNotFound(f"Newton did not converge in {max_iter} iterations", residual, x)
        if jac is None:
            jac, fresh = _fresh_jacobian(return_map, x, ev, residual, steps, workers, counter, jacobian), True
            switches.update(jac.switches)
        used = jac
        try:
            dx = np.linalg.solve(jac.matrix - np.eye(n), -(ev.x_next - x))
        except np.linalg.LinAlgError:
            raise OrbitNotFound("J - I is singular (a multiplier at 1: the fixed point is not isolated)", residual, x) from None
        step = _newton_step(return_map, x, dx, ev, residual, visited, counter)
        if step is None:
            if fresh:
                raise OrbitNotFound("no Newton step lowers the residual or reaches a new branch", residual, x)
            jac = None  # stale chord Jacobian: refresh and retry from the same point
            continue
        rate = step[2] / residual
        x, ev, residual, changed = step
        visited.add(ev.signature)
        history.append(residual)
        note = f" (new branch {ev.signature!r})" if changed else ""
        say(f"orbit: Newton {len(history) - 1}, residual {residual:.3e} (x{rate:.2g}){' (fresh J)' if fresh else ''}{note}")
        fresh = False
        if rate > 0.25 or changed:
            jac = None
    return Orbit(
        fixed_point=_readonly(x), coordinates=tuple(return_map.coordinates), units=tuple(return_map.units),
        period_s=float(ev.period_s), apex_height_m=float(ev.apex_height_m), stance_time_s=float(ev.stance_time_s),
        newton_residual=residual, iterations=len(history) - 1, jacobian=used, residual_history=tuple(history),
        signature=ev.signature, switches=tuple(c for c in return_map.coordinates if c in switches),
        n_evaluations=counter[0], wall_time_s=time.perf_counter() - start, evaluation=ev,
    )  # fmt: skip


def _plain_iterations(return_map, x: np.ndarray, count: int, counter: list):
    """(x, evaluation at x) after `count` plain iterations x <- P(x)."""
    try:
        for _ in range(count):
            x = evaluate(return_map, x).x_next
            counter[0] += 1
        counter[0] += 1
        return x, evaluate(return_map, x)
    except HopFailed as err:
        raise OrbitNotFound(f"a hop of the initial iterations failed: {err}", math.inf, x) from None


def _fresh_jacobian(return_map, x, ev, residual, steps, workers, counter, jacobian=None):
    try:
        if jacobian is not None:
            jac = jacobian(return_map, x, ev)
        else:
            jac = jacobian_fd(return_map, x, steps=steps, workers=workers, check=False, center=ev)
    except HopFailed as err:
        kind = "finite-difference" if jacobian is None else "Jacobian"
        raise OrbitNotFound(f"a {kind} hop failed: {err}", residual, x) from None
    counter[0] += jac.n_evaluations
    return jac


def _readonly(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=float)
    x.setflags(write=False)
    return x
