"""Fuzzing the HFA controller: the seeded C harness of the onboard `hfa_step` and a seeded loop over the Python `HFAController`.

Issue 11, item 5. The controller is the paper's Hierarchical Force
Allocation ("Propeller-Assisted Robust 3D Hopping Robot with Hierarchical
Force Allocation", Sec. III); its fault path is this package's (documented
in `hopopt.hfa.controller`, "Fault path"). Both fuzzers draw input vectors
from the same classes and check the same output contract on every tick:

* no non-finite output (torques, thrusts, every diagnostic);
* every hip torque within `tau_max` (N m), every rotor thrust within
  [0, `t_max`] (N) and their sum within `T_max` (N) (`params.robot.limits`);
* the fault path -- zero hip torques, `T_base / 3` per rotor (0 with the
  propellers disabled), `fault = 1` and a reason -- taken exactly when the
  input is invalid: a non-finite field (t, estimate, command velocity), an
  attitude `R` that is not a rotation (`ORTHONORMAL_TOLERANCE`, det > 0), or
  hip angles that do not assemble the 3-RSR leg (checked against an
  independent closed-form assembly test, `assembly_margin`). The onboard
  twin also faults on a negative or non-finite `h_des` (the Python `Command`
  raises ValueError instead). Finite inputs so large that an intermediate
  overflows (|x| up to 1.8e308, class "overflow" only) may take the documented
  "non-finite intermediate result" fault.

Input classes: inside (plausible states of both phases), far (hip angles up
to 1e6 rad, any attitude including upside down, velocities and rates up to
1e6), near_orthonormal (R off SO(3) by < 1e-6: no fault), bad_attitude
(scaled, reflected, sheared, random, zero, huge R: fault), non_finite (NaN /
+inf / -inf in one field, sometimes several), bad_height (onboard only) and
overflow.

State: the controllers are stateful (phase machine, QP warm starts). Vectors
come in sequences of `sequence_length` ticks (16 by default); each sequence
starts with `reset(first estimate)` and then steps with a clock advancing by
0 to 10 ms per tick. Half the sequences are hops (hip angles swept between
the extended and the compressed leg: touchdowns and liftoffs), half draw every
tick independently.

* `build_harness(library) -> Path`: compile `runtime/hfa_fuzz.cpp` against a
  built `libhfa_onboard.so` (only its C API; cached by source hash next to
  the library);
* `run_harness(harness, params, count=..., seed=...) -> dict`: run it, the
  counts it prints as JSON;
* `python_fuzz(params, count=..., seed=..., onboard=None) -> dict`: the
  Python loop, optionally in lockstep with an `OnboardHFA` workspace
  (fault decisions must agree, torques and thrusts to `LOCKSTEP_TOLERANCE`).

The tests (tests/test_fuzz_hfa.py) run 10^6 onboard vectors (17 s here)
and 10^5 Python ones in lockstep (39 s here; 122 s when the two cores were
shared with other jobs); `benchmarks/fuzz.py` runs the same counts and
writes them as JSON.

Besides the contract the harness reports (never as a violation: wall time
is the machine's) the step time (mean, max, ticks above `--slow-us`,
default 2000 us = one control period) and the QP iterations per tick and
class (deterministic; ProxSuite's in a `solver="proxsuite"` build, the exact
solvers' candidate active sets in the default one). The QP-level comparison
of the two solver builds is `hopopt.codegen.qp_fuzz`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import subprocess
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from hopopt.hfa.controller import JACOBIAN_LIMIT, ORTHONORMAL_TOLERANCE
from hopopt.interface import Command, StateEstimate
from hopopt.params import Params

__all__ = [
    "HARNESS_SOURCE",
    "FAULT_CODES",
    "VIOLATIONS",
    "CLASSES",
    "LOCKSTEP_TOLERANCE",
    "FuzzError",
    "harness_arguments",
    "build_harness",
    "run_harness",
    "python_fuzz",
    "assembly_margin",
    "orthonormality_error",
]

HARNESS_SOURCE = Path(__file__).resolve().parent / "runtime" / "hfa_fuzz.cpp"

# fault_code of hfa_runtime.hpp by the Python controller's fault_reason.
FAULT_CODES: dict[str, int] = {
    "": 0,
    "non-finite time": 1,
    "non-finite state estimate": 2,
    "non-finite command velocity": 3,
    "non-finite leg kinematics": 4,
    "non-finite intermediate result": 5,
    "invalid command height": 6,
    "time decreased": 7,
    "non-orthonormal attitude estimate": 8,
}

VIOLATIONS: tuple[str, ...] = (
    "api_error",
    "non_finite_output",
    "tau_out_of_bounds",
    "thrust_out_of_bounds",
    "collective_out_of_bounds",
    "fault_missed",
    "fault_spurious",
    "fault_code_wrong",
    "unsafe_fault_actuation",
    "phase_changed_on_fault",
    "heap_allocations",
    "bad_enum",
)

CLASSES: tuple[str, ...] = ("inside", "far", "near_orthonormal", "bad_attitude", "non_finite", "bad_height", "overflow")
_WEIGHTS = np.array([300, 250, 60, 80, 200, 30, 80], dtype=float)  # per mille, as the C harness

# Python against the onboard twin on the same vector: N m and N (the equality tests' bound).
LOCKSTEP_TOLERANCE = 1e-8

# Assembly margin band (m^2) within which either decision is right (rounding at the singular boundary;
# at 1e-9 m^2 the Jacobian is ~1e4 m/rad, far below JACOBIAN_LIMIT, and unassembled angles give >= 1e14).
_MARGIN_BAND = (-1e-12, 1e-9)


class FuzzError(RuntimeError):
    """The harness could not be built or run (the message holds the command and its output)."""


# --------------------------------------------------------------------------- #
# Oracles (independent of the controller's code)
# --------------------------------------------------------------------------- #


def assembly_margin(params: Params, q) -> np.ndarray:
    """L_lower^2 - |k_1 - c|^2 (m^2) for hip angles q (..., 3) rad; NaN for collinear knees.

    c is the circumcentre of the three knee centres; the 3-RSR assembles (a
    foot point at distance L_lower from all three knees exists) iff the
    margin is >= 0. Written out from the geometry (`hopopt.models.leg3rsr`'s
    model), not through the controller's Functions.
    """
    g = params.robot.leg
    q = np.asarray(q, dtype=float)
    a = np.asarray(g.chain_azimuths, dtype=float)
    radial = g.hip_radius + g.upper_length * np.cos(q)  # (..., 3)
    knees = np.stack([radial * np.cos(a), radial * np.sin(a), g.hip_height - g.upper_length * np.sin(q)], axis=-1)
    u, w = knees[..., 0, :] - knees[..., 2, :], knees[..., 1, :] - knees[..., 2, :]
    n = np.cross(u, w)
    n2 = np.einsum("...i,...i->...", n, n)
    uu, ww = np.einsum("...i,...i->...", u, u), np.einsum("...i,...i->...", w, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.cross(uu[..., None] * w - ww[..., None] * u, n) / (2 * n2[..., None])
        r = knees[..., 2, :] + d - knees[..., 0, :]
        margin = g.lower_length**2 - np.einsum("...i,...i->...", r, r)
    return np.where(n2 > 1e-24, margin, np.nan)


def _assembly_margin_scalar(geometry, q) -> float:
    """`assembly_margin` of one (3,) q in Python floats (the loop's per-tick oracle; the harness's arithmetic)."""
    k = []
    for i in range(3):
        a = geometry.chain_azimuths[i]
        radial = geometry.hip_radius + geometry.upper_length * math.cos(q[i])
        k.append((radial * math.cos(a), radial * math.sin(a), geometry.hip_height - geometry.upper_length * math.sin(q[i])))
    a = [k[0][j] - k[2][j] for j in range(3)]
    b = [k[1][j] - k[2][j] for j in range(3)]
    n = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2]
    if not n2 > 1e-24:
        return math.nan
    aa, bb = sum(x * x for x in a), sum(x * x for x in b)
    w = [aa * b[j] - bb * a[j] for j in range(3)]
    d = ((w[1] * n[2] - w[2] * n[1]) / (2 * n2), (w[2] * n[0] - w[0] * n[2]) / (2 * n2), (w[0] * n[1] - w[1] * n[0]) / (2 * n2))
    r2 = sum((k[2][j] + d[j] - k[0][j]) ** 2 for j in range(3))
    return geometry.lower_length**2 - r2


def orthonormality_error(R) -> tuple[float, float]:
    """(max_ij |(R^T R - I)_ij|, det R) of a (3, 3) matrix; NaN-propagating."""
    R = np.asarray(R, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        error = float(np.max(np.abs(R.T @ R - np.eye(3))))
        det = float(np.linalg.det(R)) if np.isfinite(R).all() else math.nan
    return error, det


# --------------------------------------------------------------------------- #
# The C harness
# --------------------------------------------------------------------------- #


def _hop_angles(params: Params) -> tuple[float, float, float, float]:
    """(q_extended, q_compressed, box_lo, box_hi) rad: the vertical leg at l0 + 5 mm and l0 - 80 mm, and the inside box."""
    from hopopt.models.leg3rsr import Leg3RSR

    leg, l0 = Leg3RSR(params), params.robot.l0
    q_ext = float(leg.ik(np.array([0.0, 0.0, -(l0 + 0.005)]))[0])
    q_comp = float(leg.ik(np.array([0.0, 0.0, -(l0 - 0.08)]))[0])
    lo, hi = min(q_ext, q_comp), max(q_ext, q_comp)
    return q_ext, q_comp, lo - 0.2, hi + 0.2


def harness_arguments(
    params: Params,
    *,
    count: int,
    seed: int,
    sequence_length: int = 16,
    propellers_enabled: bool = True,
    max_iter: int | None = None,
    tau_max: float | None = None,
    t_max: float | None = None,
    T_max: float | None = None,
    orthonormal_tolerance: float = ORTHONORMAL_TOLERANCE,
    corrupt: str | None = None,
    dump=None,
) -> list[str]:
    """The harness's command-line arguments for a parameter set (limits overridable, to test the checker)."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    for name, value in (("count", count), ("seed", seed), ("sequence_length", sequence_length)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < (0 if name == "seed" else 1):
            raise ValueError(f"{name} must be a {'non-negative' if name == 'seed' else 'positive'} integer (got {value!r})")
    if corrupt not in (None, "nan-output", "fault-label"):
        raise ValueError(f"corrupt must be None, 'nan-output' or 'fault-label' (got {corrupt!r})")
    limits, g = params.robot.limits, params.robot.leg
    q_ext, q_comp, lo, hi = _hop_angles(params)
    number = lambda x: repr(float(x))  # noqa: E731  (round-trip exact)
    args = [
        "--tau-max", number(limits.tau_max if tau_max is None else tau_max),
        "--t-max", number(limits.t_max if t_max is None else t_max),
        "--T-max", number(limits.T_max if T_max is None else T_max),
        "--t-base", number(limits.T_base),
        "--geometry", *map(number, (g.hip_radius, g.hip_height, g.upper_length, g.lower_length, *g.chain_azimuths)),
        "--q-extended", number(q_ext), "--q-compressed", number(q_comp), "--q-box", number(lo), number(hi),
        "--orthonormal-tolerance", number(orthonormal_tolerance),
        "--count", str(int(count)), "--seed", str(int(seed)), "--sequence-length", str(int(sequence_length)),
    ]
    if not propellers_enabled:
        args.append("--no-propellers")
    if max_iter is not None:
        args += ["--max-iter", str(int(max_iter))]
    if corrupt is not None:
        args += ["--corrupt", corrupt]
    if dump is not None:
        args += ["--dump", str(dump)]
    return args


def build_harness(library, out_dir=None, *, cxx: str | None = None) -> Path:
    """Compile `runtime/hfa_fuzz.cpp` against the built `libhfa_onboard.so` at `library`; returns the executable.

    The harness calls the C API only (hfa_runtime.hpp, taken from the
    library's exported folder) and links the shared library by path with an
    rpath. The executable is `hfa_fuzz-<hash>` in `out_dir` (default: the
    library's folder), the hash covering the harness source, the header and
    the library, so an unchanged harness is not recompiled. Raises
    FileNotFoundError for a missing library, FuzzError when compiling fails.
    """
    if not isinstance(library, (str, Path)):
        raise TypeError(f"library must be a path (got {type(library).__name__})")
    library = Path(library).resolve()
    if not library.is_file():
        raise FileNotFoundError(f"onboard library {str(library)!r} not found (build it with hopopt.codegen.build_onboard)")
    folder = library.parent
    header = folder / "hfa_runtime.hpp"
    if not header.is_file():
        raise FileNotFoundError(f"{header} not found: the library must sit in its exported folder")
    out = Path(out_dir) if out_dir is not None else folder
    out.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    for path in (HARNESS_SOURCE, header, library):
        digest.update(path.read_bytes())
    target = out / f"hfa_fuzz-{digest.hexdigest()[:16]}"
    if target.is_file():
        return target
    compiler = cxx or os.environ.get("CXX") or "g++"
    with tempfile.TemporaryDirectory(dir=out, prefix=".hfa_fuzz.") as staging:
        staged = Path(staging) / "hfa_fuzz"
        command = [
            compiler, "-std=c++17", "-O2", "-Wall", "-Wextra", f"-I{folder}", str(HARNESS_SOURCE), "-o", str(staged),
            str(library), f"-Wl,-rpath,{folder}", "-lm",
        ]
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            raise FuzzError(f"command failed ({result.returncode}): {shlex.join(command)}\n{result.stdout}{result.stderr}")
        os.replace(staged, target)  # atomic: concurrent builds never run a half-written file
    return target


def run_harness(harness, params: Params, *, timeout: float | None = 600.0, **options) -> dict:
    """Run the harness (options: those of `harness_arguments`); returns its JSON counts plus `wall_s` (s)."""
    if not isinstance(harness, (str, Path)) or not Path(harness).is_file():
        raise FileNotFoundError(f"harness {harness!r} not found (build it with build_harness)")
    command = [str(harness), *harness_arguments(params, **options)]
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise FuzzError(f"command failed ({result.returncode}): {shlex.join(command)}\n{result.stdout}{result.stderr}")
    counts = json.loads(result.stdout)
    counts["wall_s"] = wall
    return counts


# --------------------------------------------------------------------------- #
# The Python loop
# --------------------------------------------------------------------------- #


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3): upside down as often as upright."""
    quat = rng.normal(size=4)
    w, x, y, z = quat / np.linalg.norm(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _tilted(rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    phi, angle = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, max_tilt)
    axis = np.array([math.cos(phi), math.sin(phi), 0.0])
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return _rot_z(rng.uniform(-math.pi, math.pi)) @ (np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K)


def _log_signed(rng: np.random.Generator, lo: float, hi: float, size=None):
    return rng.choice([-1.0, 1.0], size=size) * 10.0 ** rng.uniform(lo, hi, size=size)


class _Generator:
    """The Python loop's input vectors: t (s), the estimate's fields and the command, by class."""

    def __init__(self, params: Params, rng: np.random.Generator):
        self.rng = rng
        self.q_ext, self.q_comp, self.q_lo, self.q_hi = _hop_angles(params)

    def plausible(self) -> dict:
        r = self.rng
        return {
            "p": r.normal(size=3), "v": 1.5 * r.normal(size=3), "R": _tilted(r, 0.6), "omega": 3.0 * r.normal(size=3),
            "q": r.uniform(self.q_lo, self.q_hi, 3), "qd": 10.0 * r.normal(size=3),
            "v_xy_des": r.uniform(-2.0, 2.0, 2), "h_des": None if r.random() < 0.5 else float(r.uniform(0.4, 1.0)),
        }

    def far(self) -> dict:
        r = self.rng
        kind = r.integers(3)
        q = r.uniform(-math.pi, math.pi, 3) if kind == 0 else r.uniform(-1e6, 1e6, 3) if kind == 1 else _log_signed(r, -3, 6, 3)
        R = _rot_z(r.uniform(-math.pi, math.pi)) @ np.diag([1.0, -1.0, -1.0]) if r.random() < 0.2 else _rotation(r)
        h_kind = r.integers(4)
        h_des = None if h_kind == 0 else float(10.0 ** r.uniform(-300, -3)) if h_kind == 1 else float(10.0 ** r.uniform(-3, 6))
        return {
            "p": _log_signed(r, -3, 6, 3), "v": _log_signed(r, -3, 6, 3), "R": R, "omega": _log_signed(r, -3, 6, 3),
            "q": q, "qd": _log_signed(r, -3, 6, 3), "v_xy_des": _log_signed(r, -3, 6, 2), "h_des": h_des,
        }

    def bad_attitude(self) -> np.ndarray:
        r = self.rng
        base = _rotation(r)
        kind = r.integers(8)
        if kind == 0:
            return base + 10.0 ** r.uniform(-3, 6) * r.normal(size=(3, 3))
        if kind == 1:
            s = 10.0 ** r.uniform(-6, math.log10(0.99)) if r.random() < 0.5 else 10.0 ** r.uniform(math.log10(1.01), 6)
            return s * base
        if kind == 2:
            return -base
        if kind == 3:
            return base * np.array([1.0, -1.0, 1.0])
        if kind == 4:
            return r.normal(size=(3, 3))
        if kind == 5:
            return np.zeros((3, 3))
        if kind == 6:
            out = base.copy()
            out[:, 2] = out[:, 0]
            return out
        return base * 1e200

    def vector(self, cls: str, t: float) -> tuple[float, dict]:
        r = self.rng
        fields = self.far() if cls == "far" or (cls != "inside" and r.random() < 0.3) else self.plausible()
        if cls == "near_orthonormal":
            fields["R"] = _rotation(r) + 10.0 ** r.uniform(-16, -7) * r.normal(size=(3, 3))
        elif cls == "bad_attitude":
            fields["R"] = self.bad_attitude()
        elif cls == "non_finite":
            # one field of the 27 floats of t, the estimate and v_xy_des (h_des: Command rejects it)
            names = ["t"] + [f"{n}{i}" for n, k in (("p", 3), ("v", 3), ("R", 9), ("omega", 3), ("q", 3), ("qd", 3), ("v_xy_des", 2)) for i in range(k)]
            for _ in range(1 if r.random() < 0.8 else int(r.integers(1, 6))):
                name = names[r.integers(len(names))]
                value = (math.nan, math.inf, -math.inf)[r.integers(3)]
                if name == "t":
                    t = value
                else:
                    base = name.rstrip("0123456789")
                    array = np.array(fields[base], dtype=float)
                    array.reshape(-1)[int(name[len(base):])] = value
                    fields[base] = array
        elif cls == "overflow":
            slots = [("p", 3), ("v", 3), ("omega", 3), ("q", 3), ("qd", 3), ("v_xy_des", 2)]
            for _ in range(int(r.integers(1, 5))):
                name, size = slots[r.integers(len(slots))]
                array = np.array(fields[name], dtype=float)
                array[r.integers(size)] = _log_signed(r, 6, 308.25)
                fields[name] = array
            if r.random() < 0.2:
                fields["h_des"] = float(10.0 ** r.uniform(6, 308.25))
        return t, fields

    def hop(self, s: float, dsdt: float, offsets: np.ndarray) -> dict:
        fields = self.plausible()
        span = self.q_comp - self.q_ext
        fields["q"] = self.q_ext + span * s + offsets
        fields["qd"] = span * dsdt + self.rng.normal(size=3)
        fields["v"] = np.array([fields["v"][0], fields["v"][1], -0.3 * dsdt + 0.2 * self.rng.normal()])
        return fields


def _expected_code(params: Params, t: float, fields: dict, tolerance: float) -> tuple[int, bool]:
    """(expected fault code, ambiguous) of one vector, by the contract (not the controller's code)."""
    if not math.isfinite(t):
        return 1, False
    if not all(np.isfinite(fields[n]).all() for n in ("p", "v", "R", "omega", "q", "qd")):
        return 2, False
    if not np.isfinite(fields["v_xy_des"]).all():
        return 3, False
    r = fields["R"].ravel().tolist()
    gram = [abs(r[i] * r[j] + r[3 + i] * r[3 + j] + r[6 + i] * r[6 + j] - (i == j)) for i in range(3) for j in range(3)]
    error = math.nan if any(math.isnan(x) for x in gram) else max(gram)
    det = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6]) + r[2] * (r[3] * r[7] - r[4] * r[6])
    if not (error <= tolerance and det > 0):
        return 8, abs(error - tolerance) < 1e-12
    margin = _assembly_margin_scalar(params.robot.leg, fields["q"].tolist())
    if not margin >= _MARGIN_BAND[0]:
        return 4, math.isnan(margin)
    if margin < _MARGIN_BAND[1]:
        return 4, True
    return 0, False


def python_fuzz(
    params: Params,
    *,
    count: int = 100_000,
    seed: int = 1,
    sequence_length: int = 16,
    propellers_enabled: bool = True,
    onboard=None,
    tau_max: float | None = None,
) -> dict:
    """The seeded Python loop: `count` vectors through `HFAController.step` (and `onboard` in lockstep).

    onboard: an `hopopt.codegen.OnboardHFA` built for `params` with the same
    `propellers_enabled`, or None; when given, every vector also goes
    through `hfa_step` and the fault codes must agree and torques and thrusts
    to `LOCKSTEP_TOLERANCE` (counted in `lockstep_mismatches`).
    tau_max: the torque bound (N m) to check (default the parameter's; a
    smaller one tests the checker).
    Returns the counts (the C harness's keys where they apply) and `wall_s`.
    """
    from hopopt.codegen.onboard import inputs_record
    from hopopt.hfa.controller import HFAController

    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    for name, value in (("count", count), ("seed", seed), ("sequence_length", sequence_length)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < (0 if name == "seed" else 1):
            raise ValueError(f"{name} must be a {'non-negative' if name == 'seed' else 'positive'} integer (got {value!r})")
    limits = params.robot.limits
    bound_tau = limits.tau_max if tau_max is None else float(tau_max)
    safe = limits.T_base / 3.0 if propellers_enabled else 0.0
    controller = HFAController(params, propellers_enabled=propellers_enabled)
    rng = np.random.default_rng(seed)
    gen = _Generator(params, rng)
    classes = [c for c in CLASSES if c != "bad_height"]
    weights = np.array([w for c, w in zip(CLASSES, _WEIGHTS) if c != "bad_height"])
    weights /= weights.sum()

    violations = dict.fromkeys(VIOLATIONS, 0)
    violations.pop("heap_allocations")
    by_class = {c: {"vectors": 0, "faults": 0, "stance": 0, "violations": 0} for c in classes}
    fault_codes: dict[str, int] = {}
    phases = {"flight": 0, "stance": 0}
    counts = dict(touchdowns=0, liftoffs=0, fallbacks=0, polish_failed=0, ambiguous=0, resets=0, steps=0)
    lockstep = {"compared": 0, "mismatches": 0, "max_difference": 0.0}
    examples: list[str] = []
    step_seconds = 0.0
    start = time.perf_counter()
    k = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the one fault warning per controller
        while k < count:
            hop = rng.random() < 0.5
            length = min(sequence_length, count - k)
            t = 0.0 if rng.random() < 0.5 else float(rng.uniform(0.0, 1e3))
            offsets = 0.08 * rng.normal(size=3)
            cycles = float(rng.uniform(0.5, 3.0))
            known_phase = None
            for i in range(length):
                if hop and rng.random() < 0.85:
                    cls = "inside"
                    x = math.pi * cycles * (i + 0.5) / length
                    s, dsdt = math.sin(x) ** 2, 2 * math.sin(x) * math.cos(x) * math.pi * cycles / (length * 0.002)
                    step_t, fields = t, gen.hop(s, dsdt, offsets)
                else:
                    cls = classes[rng.choice(len(classes), p=weights)]
                    step_t, fields = gen.vector(cls, t)
                if cls == "non_finite" and rng.random() < 0.1:
                    step_t = (math.nan, math.inf, -math.inf)[rng.integers(3)]
                estimate = StateEstimate(**{n: fields[n] for n in ("p", "v", "R", "omega", "q", "qd")})
                command = Command(v_xy_des=fields["v_xy_des"], h_des=fields["h_des"])
                if i == 0:
                    controller.reset(estimate)
                    if onboard is not None:
                        onboard.reset(inputs_record(0.0, estimate, command))
                    counts["resets"] += 1
                code, ambiguous = _expected_code(params, step_t, fields, ORTHONORMAL_TOLERANCE)
                tick = time.perf_counter()
                actuation = controller.step(step_t, estimate, command)
                step_seconds += time.perf_counter() - tick
                counts["steps"] += 1
                tau, thrusts, d = actuation.tau_m, actuation.thrusts, actuation.diagnostics
                flagged = set()
                finite = np.isfinite(tau).all() and np.isfinite(thrusts).all()
                for key, value in d.items():
                    if isinstance(value, np.ndarray):
                        finite = finite and bool(np.isfinite(value).all())
                    elif not isinstance(value, str):
                        finite = finite and math.isfinite(value)
                if not finite:
                    flagged.add("non_finite_output")
                if not np.all(np.abs(tau) <= bound_tau):
                    flagged.add("tau_out_of_bounds")
                if not np.all((thrusts >= 0.0) & (thrusts <= limits.t_max)):
                    flagged.add("thrust_out_of_bounds")
                if not float(np.sum(thrusts)) <= limits.T_max:
                    flagged.add("collective_out_of_bounds")
                faulted = bool(d["fault"])
                got = FAULT_CODES.get(d["fault_reason"], -1)
                if faulted != (got > 0):
                    flagged.add("fault_code_wrong")
                if cls == "overflow" and got == 5:
                    pass
                elif code == 0:
                    if faulted:
                        flagged.add("fault_spurious")
                elif not faulted:
                    if not ambiguous:
                        flagged.add("fault_missed")
                elif got != code:
                    flagged.add("fault_code_wrong")
                counts["ambiguous"] += ambiguous
                if faulted:
                    if np.any(tau != 0.0) or np.any(thrusts != safe):
                        flagged.add("unsafe_fault_actuation")
                    if got != 5 and known_phase is not None and d["phase"] != known_phase:
                        flagged.add("phase_changed_on_fault")
                for key in ("phase", "touchdown", "liftoff", "fault", "fallback", "polish_failed"):
                    if d[key] not in (0, 1):
                        flagged.add("bad_enum")
                if not faulted or got == 5:
                    known_phase = d["phase"]
                if not faulted:
                    phases["stance" if d["phase"] else "flight"] += 1
                    by_class[cls]["stance"] += d["phase"] == 1
                    counts["touchdowns"] += d["touchdown"]
                    counts["liftoffs"] += d["liftoff"]
                    counts["fallbacks"] += d["fallback"]
                    counts["polish_failed"] += d["polish_failed"]
                reason = d["fault_reason"] or "none"
                fault_codes[reason] = fault_codes.get(reason, 0) + 1
                if onboard is not None:
                    rc, out = onboard.step(inputs_record(step_t, estimate, command))
                    lockstep["compared"] += 1
                    gap = max(float(np.max(np.abs(np.array(out.tau_m[:]) - tau))), float(np.max(np.abs(np.array(out.thrusts[:]) - thrusts))))
                    lockstep["max_difference"] = max(lockstep["max_difference"], gap)
                    if rc < 0 or out.fault_code != got or not gap <= LOCKSTEP_TOLERANCE:
                        lockstep["mismatches"] += 1
                        if len(examples) < 20:
                            examples.append(f"tick {k} ({cls}): onboard rc {rc} fault_code {out.fault_code}, python {got}, gap {gap:.3e}")
                by_class[cls]["vectors"] += 1
                by_class[cls]["faults"] += faulted
                if flagged:
                    by_class[cls]["violations"] += 1
                    for name in flagged:
                        violations[name] += 1
                    if len(examples) < 20:
                        examples.append(f"tick {k} ({cls}, sequence tick {i}): {sorted(flagged)}, reason {d['fault_reason']!r}, expected {code}")
                t += 0.002 if rng.random() < 0.8 else (0.0 if rng.random() < 0.3 else float(rng.uniform(0.0, 0.01)))
                k += 1
    wall = time.perf_counter() - start
    return {
        "harness": "python_fuzz",
        "seed": seed,
        "vectors": count,
        "sequence_length": sequence_length,
        "propellers_enabled": propellers_enabled,
        "violations": violations,
        "total_violations": sum(violations.values()),
        "classes": by_class,
        "fault_codes": fault_codes,
        "phases": phases,
        **counts,
        "lockstep": lockstep if onboard is not None else None,
        "jacobian_limit": JACOBIAN_LIMIT,
        "orthonormal_tolerance": ORTHONORMAL_TOLERANCE,
        "step_us_mean": 1e6 * step_seconds / max(1, counts["steps"]),
        "wall_s": wall,
        "examples": examples,
    }
