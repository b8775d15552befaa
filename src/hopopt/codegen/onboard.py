"""ctypes wrapper of the built onboard HFA step, and `OnboardHFAController` behind the `Controller` protocol.

* `OnboardHFA(library, ...)`: one workspace of `libhfa_onboard.so`
  (`hfa_init` / `hfa_reset` / `hfa_step` / `hfa_free`), with the C structs
  `HFAInputs` / `HFAOutputs` mirrored as ctypes Structures (layout checked
  against the library's `hfa_sizeof_*` and ABI version at load).
* `OnboardHFAController(params, build_dir=None, propellers_enabled=True)`:
  drop-in for `hopopt.hfa.HFAController` (same constructor options, same
  `Actuation` and diagnostics keys, same fault warning and the same
  ValueError when time goes backwards), every tick computed by the built
  `hfa_step`. The library is found or built on construction: in `build_dir`
  when given (exported and built there if it holds no library; a library
  built from other sources is refused with ValueError), else in a per-user
  cache folder keyed by the sources' fingerprint (`$HOPOPT_CACHE_DIR`, else
  `$XDG_CACHE_HOME/hopopt`, else `~/.cache/hopopt`, then `codegen/<fingerprint>`),
  so the first construction compiles (a few seconds for the default exact
  solvers, a few tens with `solver="proxsuite"`; saying so in one line to
  stderr: "compiling the onboard HFA library (first use, cached in PATH)
  ...") and later ones load at once, silently. The proxsuite build is
  cached beside the default one (`<fingerprint>-proxsuite`). The cached
  folder is a complete exported folder (`hopopt codegen` output, with
  `hfa_replay`).

The estimate crosses as `HFAInputs` with R row-major (`R[3 i + j] = R_ij`);
`Command.h_des = None` crosses as 0 (the C side's "parameter default").
"""

from __future__ import annotations

import ctypes
import functools
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hopopt.codegen.build import LIBRARY_NAME, build_onboard
from hopopt.codegen.bundle import DEFAULT_SOLVER, SOLVERS, check_solver
from hopopt.codegen.export import export_onboard, fingerprint
from hopopt.hfa.allocation import EPS_ABS, MAX_ITER
from hopopt.hfa.controller import DIAGNOSTIC_KEYS, DIAGNOSTIC_UNITS, check_controller_options, check_timing
from hopopt.interface import Actuation, Command, StateEstimate
from hopopt.params import Params

__all__ = [
    "HFAInputs",
    "HFAOutputs",
    "HFAOptions",
    "HFAMemoryStats",
    "OnboardHFA",
    "OnboardHFAController",
    "OnboardError",
    "ABI_VERSION",
    "FAULT_REASONS",
    "default_cache_dir",
    "cache_folder",
    "SOLVERS",
    "inputs_record",
    "outputs_diagnostics",
    "write_inputs_file",
    "read_outputs_file",
]

ABI_VERSION = 2  # HFA_ABI_VERSION of hfa_runtime.hpp

HFA_OK, HFA_FAULT = 0, 1
HFA_ERROR_TIME_DECREASED = -2
_ERRORS = {-1: "null pointer", -2: "time decreased", -3: "invalid options", -4: "allocation failed",
           -5: "generated code does not match the runtime", -6: "C++ exception"}

# fault_code -> the Python controller's fault_reason
FAULT_REASONS: dict[int, str] = {
    0: "",
    1: "non-finite time",
    2: "non-finite state estimate",
    3: "non-finite command velocity",
    4: "non-finite leg kinematics",
    5: "non-finite intermediate result",
    6: "invalid command height",
    7: "time decreased",
    8: "non-orthonormal attitude estimate",
}

_V3 = ctypes.c_double * 3


class OnboardError(RuntimeError):
    """The onboard library reported an API error (not a controller fault)."""


class HFAOptions(ctypes.Structure):
    """`hfa_options_t`."""

    _fields_ = [
        ("propellers_enabled", ctypes.c_int),
        ("roll_pitch_des", ctypes.c_double * 2),
        ("eps_abs", ctypes.c_double),
        ("max_iter", ctypes.c_int),
    ]


class HFAMemoryStats(ctypes.Structure):
    """`hfa_memory_stats_t`: the workspace arena's capacity, high-water mark and use (bytes), heap fallbacks."""

    _fields_ = [
        ("arena_capacity_bytes", ctypes.c_longlong),
        ("arena_high_water_bytes", ctypes.c_longlong),
        ("arena_in_use_bytes", ctypes.c_longlong),
        ("heap_fallbacks", ctypes.c_longlong),
    ]


class HFAInputs(ctypes.Structure):
    """`hfa_inputs_t`: t (s), p, v (W), R (row-major), omega (B), q, qd, v_xy_des (W), h_des (0: default)."""

    _fields_ = [
        ("t", ctypes.c_double),
        ("p", _V3),
        ("v", _V3),
        ("R", ctypes.c_double * 9),
        ("omega", _V3),
        ("q", _V3),
        ("qd", _V3),
        ("v_xy_des", ctypes.c_double * 2),
        ("h_des", ctypes.c_double),
    ]


_OUTPUT_INTS = (
    "phase", "touchdown", "liftoff", "stance_qp_status", "stance_qp_iterations", "propeller_qp_status",
    "propeller_qp_iterations", "torque_bound_active", "friction_bound_active", "thrust_bound_active",
    "moment_saturated", "f_cz_scaled", "fault", "fault_code", "fallback", "heap_allocations", "polish_failed",
)
_OUTPUT_SCALARS = ("time_in_phase", "leg_length", "p_z", "E_sys", "f_cz_des", "f_cz_cmd", "foot_target_shrink")
_OUTPUT_VECTORS = (
    "f_c_cmd", "tau_des", "tau_b_des", "e_R", "tau_leg_alloc", "tau_res", "tau_rotor", "p_foot", "p_foot_des", "q_des",
)
# The C struct's *_time_us fields, named as the diagnostics (wall_ prefix: measured, not modeled).
_OUTPUT_TIMES = ("wall_solve_time_us", "wall_stance_qp_time_us", "wall_propeller_qp_time_us", "wall_step_time_us")


class HFAOutputs(ctypes.Structure):
    """`hfa_outputs_t`: tau_m (N m), thrusts (N) and the diagnostics (see hfa_runtime.hpp)."""

    _fields_ = (
        [("tau_m", _V3), ("thrusts", _V3)]
        + [(name, ctypes.c_int) for name in _OUTPUT_INTS]
        + [(name, ctypes.c_double) for name in _OUTPUT_SCALARS]
        + [(name, _V3) for name in _OUTPUT_VECTORS]
        + [(name, ctypes.c_double) for name in _OUTPUT_TIMES]
    )


def inputs_record(t: float, estimate: StateEstimate, command: Command) -> HFAInputs:
    """The C inputs of one tick (no checks beyond the dataclasses' own)."""
    record = HFAInputs()
    _fill_inputs(np.frombuffer(record, dtype=np.float64), t, estimate, command)
    return record


def _fill_inputs(buffer: np.ndarray, t: float, estimate: StateEstimate, command: Command) -> None:
    buffer[0] = t
    # p, v, R (row-major whatever the array's memory order), omega, q, qd, v_xy_des: buffer[1:27] in one copy
    np.concatenate(
        (estimate.p, estimate.v, estimate.R.reshape(9), estimate.omega, estimate.q, estimate.qd, command.v_xy_des),
        out=buffer[1:27],
    )
    buffer[27] = 0.0 if command.h_des is None else float(command.h_des)


class _DiagnosticsLayout(NamedTuple):
    """Where each diagnostic lives in `HFAOutputs`: keys by kind and their indices in int32 / float64 views."""

    int_keys: tuple[str, ...]
    int_index: np.ndarray
    float_keys: tuple[str, ...]
    float_index: np.ndarray
    vector_keys: tuple[str, ...]
    vector_index: np.ndarray  # (n, 3)
    fault_code_index: int
    template: dict  # DIAGNOSTIC_KEYS -> None, copied for every tick's dict (keeps the key order)


def _field_index(name: str, itemsize: int) -> int:
    """Index of an `HFAOutputs` field in a view of the struct with items of `itemsize` bytes."""
    offset = getattr(HFAOutputs, name).offset  # AttributeError for a diagnostic the C outputs lack
    if offset % itemsize:
        raise OnboardError(f"hfa_outputs_t.{name} is not aligned to {itemsize} bytes")
    return offset // itemsize


@functools.lru_cache(maxsize=1)
def _diagnostics_layout() -> _DiagnosticsLayout:
    int_keys = tuple(k for k in DIAGNOSTIC_KEYS if k in _OUTPUT_INTS)
    vector_keys = tuple(k for k in DIAGNOSTIC_KEYS if k in _OUTPUT_VECTORS)
    float_keys = tuple(k for k in DIAGNOSTIC_KEYS if k not in _OUTPUT_INTS + _OUTPUT_VECTORS + ("fault_reason",))
    return _DiagnosticsLayout(
        int_keys=int_keys,
        int_index=np.array([_field_index(k, 4) for k in int_keys], dtype=np.intp),
        float_keys=float_keys,
        float_index=np.array([_field_index(k, 8) for k in float_keys], dtype=np.intp),
        vector_keys=vector_keys,
        vector_index=np.array([[_field_index(k, 8) + i for i in range(3)] for k in vector_keys], dtype=np.intp).reshape(-1, 3),
        fault_code_index=_field_index("fault_code", 4),
        template=dict.fromkeys(DIAGNOSTIC_KEYS),
    )


class _DiagnosticsReader:
    """Reads the diagnostics dict out of one `HFAOutputs` (float64 / int32 views of its memory).

    Every call builds a fresh dict with the keys of `DIAGNOSTIC_KEYS` in
    order and the Python controller's types (ints, floats, (3,) float arrays
    and the `fault_reason` string), from three gathers on the views instead of
    one ctypes attribute read per key.
    """

    def __init__(self, out: HFAOutputs):
        self._layout = _diagnostics_layout()
        self._f64 = np.frombuffer(out, dtype=np.float64)
        self._i32 = np.frombuffer(out, dtype=np.int32)

    def __call__(self) -> dict:
        layout = self._layout
        d = layout.template.copy()
        d.update(zip(layout.int_keys, self._i32[layout.int_index].tolist()))
        d.update(zip(layout.float_keys, self._f64[layout.float_index].tolist()))
        d.update(zip(layout.vector_keys, self._f64[layout.vector_index]))  # the rows of one fresh (n, 3) copy
        if "fault_reason" in d:
            d["fault_reason"] = FAULT_REASONS.get(int(self._i32[layout.fault_code_index]), "unknown")
        return d


def outputs_diagnostics(out: HFAOutputs) -> dict:
    """The Python controller's diagnostics dict (same keys, types and units) from C outputs."""
    return _DiagnosticsReader(out)()


def write_inputs_file(path, records) -> int:
    """Write `HFAInputs` records as raw bytes (the `hfa_replay` input format); returns the count."""
    records = list(records)
    if not all(isinstance(r, HFAInputs) for r in records):
        raise TypeError("records must be HFAInputs")
    with open(path, "wb") as f:
        for record in records:
            f.write(bytes(record))
    return len(records)


def read_outputs_file(path) -> list[HFAOutputs]:
    """Read the raw `HFAOutputs` records `hfa_replay` wrote."""
    data = Path(path).read_bytes()
    size = ctypes.sizeof(HFAOutputs)
    if len(data) % size:
        raise ValueError(f"{path}: {len(data)} bytes is not a whole number of hfa_outputs_t records ({size} bytes)")
    return [HFAOutputs.from_buffer_copy(data, k * size) for k in range(len(data) // size)]


def _load_library(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    lib.hfa_fingerprint.restype = ctypes.c_char_p
    lib.hfa_fingerprint.argtypes = []
    lib.hfa_solver.restype = ctypes.c_char_p
    lib.hfa_solver.argtypes = []
    for name in ("hfa_abi_version", "hfa_sizeof_inputs", "hfa_sizeof_outputs", "hfa_sizeof_options"):
        getattr(lib, name).restype = ctypes.c_int
        getattr(lib, name).argtypes = []
    lib.hfa_default_options.argtypes = [ctypes.POINTER(HFAOptions)]
    lib.hfa_default_options.restype = None
    lib.hfa_init.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(HFAOptions)]
    lib.hfa_init.restype = ctypes.c_int
    lib.hfa_reset.argtypes = [ctypes.c_void_p, ctypes.POINTER(HFAInputs)]
    lib.hfa_reset.restype = ctypes.c_int
    lib.hfa_step.argtypes = [ctypes.POINTER(HFAInputs), ctypes.POINTER(HFAOutputs), ctypes.c_void_p]
    lib.hfa_step.restype = ctypes.c_int
    lib.hfa_free.argtypes = [ctypes.c_void_p]
    lib.hfa_free.restype = None
    lib.hfa_memory_stats.argtypes = [ctypes.c_void_p, ctypes.POINTER(HFAMemoryStats)]
    lib.hfa_memory_stats.restype = ctypes.c_int
    lib.hfa_fault_reason.argtypes = [ctypes.c_int]
    lib.hfa_fault_reason.restype = ctypes.c_char_p
    layout = {
        "hfa_abi_version": (lib.hfa_abi_version(), ABI_VERSION),
        "hfa_sizeof_inputs": (lib.hfa_sizeof_inputs(), ctypes.sizeof(HFAInputs)),
        "hfa_sizeof_outputs": (lib.hfa_sizeof_outputs(), ctypes.sizeof(HFAOutputs)),
        "hfa_sizeof_options": (lib.hfa_sizeof_options(), ctypes.sizeof(HFAOptions)),
    }
    wrong = {k: v for k, v in layout.items() if v[0] != v[1]}
    if wrong:
        raise OnboardError(f"{path}: library layout does not match this wrapper (library, wrapper): {wrong}")
    return lib


class OnboardHFA:
    """One workspace of the built onboard library.

    Args:
        library: path of `libhfa_onboard.so`.
        propellers_enabled, roll_pitch_des, eps_abs, max_iter: `hfa_options_t`
            (the `HFAController` constructor options; eps_abs and max_iter are
            ProxSuite's and only act in a `solver="proxsuite"` build).

    `reset(inputs | None)`, `step(inputs) -> (return code, outputs)`; the
    outputs Structure is reused by the next step (copy what must be kept).
    """

    def __init__(self, library, *, propellers_enabled=True, roll_pitch_des=(0.0, 0.0), eps_abs=EPS_ABS, max_iter=MAX_ITER):
        if not isinstance(library, (str, Path)):
            raise TypeError(f"library must be a path (got {type(library).__name__})")
        path = Path(library)
        if not path.is_file():
            raise FileNotFoundError(f"onboard library {str(path)!r} not found (build it with hopopt.codegen.build_onboard)")
        propellers_enabled, rp, eps_abs, max_iter = check_controller_options(propellers_enabled, roll_pitch_des, eps_abs, max_iter)
        self.library_path = path
        self._lib = _load_library(path)
        self.fingerprint: str = self._lib.hfa_fingerprint().decode()
        self.solver: str = self._lib.hfa_solver().decode()  # "exact" or "proxsuite" (the build's HFA_SOLVER)
        options = HFAOptions()
        options.propellers_enabled = int(propellers_enabled)
        options.roll_pitch_des[0], options.roll_pitch_des[1] = float(rp[0]), float(rp[1])
        options.eps_abs = eps_abs
        options.max_iter = max_iter
        self.options = options
        handle = ctypes.c_void_p()
        rc = self._lib.hfa_init(ctypes.byref(handle), ctypes.byref(options))
        if rc != HFA_OK or not handle.value:
            raise OnboardError(f"hfa_init failed: {_ERRORS.get(rc, rc)}")
        self._handle = handle
        self.outputs = HFAOutputs()
        self._outputs_ref = ctypes.byref(self.outputs)

    def reset(self, inputs: HFAInputs | None) -> None:
        """`hfa_reset`: phase from the leg length of `inputs` (None: flight), cold QPs."""
        if inputs is not None and not isinstance(inputs, HFAInputs):
            raise TypeError(f"inputs must be HFAInputs or None (got {type(inputs).__name__})")
        rc = self._lib.hfa_reset(self._require_handle(), None if inputs is None else ctypes.byref(inputs))
        if rc != HFA_OK:
            raise OnboardError(f"hfa_reset failed: {_ERRORS.get(rc, rc)}")

    def step(self, inputs: HFAInputs) -> tuple[int, HFAOutputs]:
        """`hfa_step`: return code (HFA_OK, HFA_FAULT or negative) and the (reused) outputs."""
        if not isinstance(inputs, HFAInputs):
            raise TypeError(f"inputs must be HFAInputs (got {type(inputs).__name__})")
        rc = self._lib.hfa_step(ctypes.byref(inputs), self._outputs_ref, self._require_handle())
        return rc, self.outputs

    @property
    def c_step_address(self) -> int:
        """Address of the library's `hfa_step` (for compiled code that steps this workspace itself)."""
        return ctypes.cast(self._lib.hfa_step, ctypes.c_void_p).value

    @property
    def c_workspace_address(self) -> int:
        """Address of this workspace (`hfa_workspace_t*`); valid until `close`."""
        return int(self._require_handle().value)

    def memory_stats(self) -> HFAMemoryStats:
        """`hfa_memory_stats`: arena capacity, high-water mark, bytes in use, heap fallbacks since init."""
        stats = HFAMemoryStats()
        rc = self._lib.hfa_memory_stats(self._require_handle(), ctypes.byref(stats))
        if rc != HFA_OK:
            raise OnboardError(f"hfa_memory_stats failed: {_ERRORS.get(rc, rc)}")
        return stats

    def _require_handle(self):
        if self._handle is None:
            raise OnboardError("the workspace was closed")
        return self._handle

    def close(self) -> None:
        """Free the workspace (`hfa_free`); further calls raise OnboardError."""
        handle, self._handle = getattr(self, "_handle", None), None
        if handle is not None and handle.value:
            self._lib.hfa_free(handle)

    def __del__(self):
        self.close()


def default_cache_dir() -> Path:
    """Folder of the cached onboard builds: $HOPOPT_CACHE_DIR, else $XDG_CACHE_HOME/hopopt, else ~/.cache/hopopt."""
    root = os.environ.get("HOPOPT_CACHE_DIR")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hopopt"


def _library_identity(library: Path) -> tuple[str, str]:
    lib = _load_library(library)
    return lib.hfa_fingerprint().decode(), lib.hfa_solver().decode()


def _announce(line: str) -> None:
    """One line to stderr before a wait of tens of seconds (stdout may carry a program's output)."""
    print(line, file=sys.stderr, flush=True)


def cache_folder(params: Params, solver: str = DEFAULT_SOLVER) -> Path:
    """The cached build of `params` with `solver`: `codegen/<fingerprint>` (exact) or `codegen/<fingerprint>-proxsuite`."""
    check_solver(solver)
    expected = fingerprint(params)
    name = expected if solver == DEFAULT_SOLVER else f"{expected}-{solver}"
    return default_cache_dir() / "codegen" / name


def _ensure_library(params: Params, build_dir, solver: str = DEFAULT_SOLVER) -> Path:
    check_solver(solver)
    expected = fingerprint(params)
    if build_dir is not None:
        if not isinstance(build_dir, (str, Path)):
            raise TypeError(f"build_dir must be a path or None (got {type(build_dir).__name__})")
        folder = Path(build_dir)
        library = folder / LIBRARY_NAME
        if not library.is_file():
            which = "" if solver == DEFAULT_SOLVER else f" (HFA_SOLVER={solver})"
            _announce(f"compiling the onboard HFA library{which} into {folder} (no {LIBRARY_NAME} there yet) ...")
            export_onboard(params, folder)
            build_onboard(folder, solver=solver)
        found, found_solver = _library_identity(library)
        if found != expected:
            raise ValueError(
                f"build_dir {str(folder)!r} holds a library built from other sources or parameters "
                f"(fingerprint {found[:12]}..., these parameters give {expected[:12]}...); "
                "re-export and rebuild it (hopopt codegen --out DIR) or pass another build_dir"
            )
        if found_solver != solver:
            raise ValueError(
                f"build_dir {str(folder)!r} holds a library built with solver={found_solver!r}, not {solver!r}; "
                f"rebuild it (HFA_SOLVER={solver} sh build.sh) or pass another build_dir"
            )
        return library
    folder = cache_folder(params, solver)
    library = folder / LIBRARY_NAME
    if not library.is_file():
        # Build beside the final folder and rename it into place, so concurrent
        # first runs never load a half-written library.
        folder.parent.mkdir(parents=True, exist_ok=True)
        which = "" if solver == DEFAULT_SOLVER else f"HFA_SOLVER={solver}; "
        _announce(f"compiling the onboard HFA library ({which}first use, cached in {folder}) ...")
        staging = Path(tempfile.mkdtemp(prefix=f"{expected[:12]}.", dir=folder.parent))
        try:
            export_onboard(params, staging)
            build_onboard(staging, solver=solver)
            try:
                os.rename(staging, folder)
            except OSError:
                if not library.is_file():
                    raise
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)
    found, found_solver = _library_identity(library)
    if found != expected or found_solver != solver:
        raise ValueError(
            f"cached onboard library {str(library)!r} has fingerprint {found[:12]}... and solver {found_solver!r}, "
            f"expected {expected[:12]}... and {solver!r}; delete the folder"
        )
    return library


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)


class OnboardHFAController:
    """The HFA controller computed by the built C/C++ `hfa_step`; implements `hopopt.interface.Controller`.

    Args:
        params: what `hopopt.params.load()` returns (baked into the build).
        build_dir: folder of the build (see the module docstring); None: the cache.
        propellers_enabled, roll_pitch_des, eps_abs, max_iter: as `HFAController`
            (eps_abs and max_iter are ProxSuite's: they act only with solver="proxsuite").
        solver: the QP solvers of the build, "exact" (default: the small exact
            solvers, `runtime/hfa_disk_qp.hpp` and `hfa_small_qp.hpp`) or
            "proxsuite" (ProxSuite + polish + disk finish, the Python
            controller's own sequence); each is cached separately.

    `step(t, estimate, command) -> Actuation` with `tau_m` (3,) N m,
    `thrusts` (3,) N and the diagnostics of `HFAController` (same keys;
    the times are the C++ step's own).
    """

    diagnostic_units = DIAGNOSTIC_UNITS  # of the logged diagnostics (hopopt.sim.units)

    def __init__(
        self,
        params: Params,
        build_dir=None,
        propellers_enabled: bool = True,
        roll_pitch_des=(0.0, 0.0),
        eps_abs: float = EPS_ABS,
        max_iter: int = MAX_ITER,
        timing=None,
        solver: str = DEFAULT_SOLVER,
    ):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        self.solver = check_solver(solver)
        propellers_enabled, rp, eps_abs, max_iter = check_controller_options(propellers_enabled, roll_pitch_des, eps_abs, max_iter)
        self.params = params
        self.timing = check_timing(timing, "hfa-onboard")
        self.rate_hz: float = params.hfa.rate_hz
        self.propellers_enabled = propellers_enabled
        self.roll_pitch_des = rp
        self.library_path = _ensure_library(params, build_dir, self.solver)
        self.onboard = OnboardHFA(
            self.library_path, propellers_enabled=propellers_enabled, roll_pitch_des=rp, eps_abs=eps_abs, max_iter=max_iter
        )
        self._inputs = HFAInputs()
        self._buffer = np.frombuffer(self._inputs, dtype=np.float64)
        self._diagnostics = _DiagnosticsReader(self.onboard.outputs)
        self._outputs_f64 = np.frombuffer(self.onboard.outputs, dtype=np.float64)
        if (_field_index("tau_m", 8), _field_index("thrusts", 8)) != (0, 3):
            raise OnboardError("hfa_outputs_t must start with tau_m and thrusts")
        self._warned = False
        self._t_last: float | None = None

    def reset(self, estimate: StateEstimate) -> None:
        """Start from `estimate`: phase from its leg length, cold QPs, nominal held targets."""
        if not isinstance(estimate, StateEstimate):
            raise TypeError(f"estimate must be a StateEstimate (got {type(estimate).__name__})")
        _fill_inputs(self._buffer, 0.0, estimate, Command())
        self.onboard.reset(self._inputs)
        self._t_last = None

    def note_external_ticks(self, t_last: float | None, fault_t: float | None, fault_reason: str) -> None:
        """Bookkeeping after compiled code stepped this workspace's `hfa_step` itself (`hopopt.sim.compiled_loop`).

        t_last (s): the last tick time the phase machine accepted (None: none);
        fault_t (s): the first tick that sent the safe actuation (None: none),
        warned about once like `step` does, with its fault_reason.
        """
        if t_last is not None:
            self._t_last = float(t_last)
        if fault_t is not None and not self._warned:
            warnings.warn(
                f"OnboardHFAController: {fault_reason} at t={fault_t!r}; sending the safe actuation "
                "(zero hip torques, baseline thrust). Further faults are reported in the diagnostics only.",
                RuntimeWarning,
                stacklevel=3,
            )
            self._warned = True

    def step(self, t: float, estimate: StateEstimate, command: Command) -> Actuation:
        """One control tick at time t (s): hip torques (3,) N m, thrusts (3,) N and diagnostics."""
        if not _is_real(t):
            raise TypeError(f"t must be a real number in s (got {type(t).__name__})")
        if not isinstance(estimate, StateEstimate):
            raise TypeError(f"estimate must be a StateEstimate (got {type(estimate).__name__})")
        if not isinstance(command, Command):
            raise TypeError(f"command must be a Command (got {type(command).__name__})")
        _fill_inputs(self._buffer, float(t), estimate, command)
        rc, out = self.onboard.step(self._inputs)
        if rc == HFA_ERROR_TIME_DECREASED:
            raise ValueError(f"t must not decrease (got {float(t)} after {self._t_last})")
        if rc < 0:
            raise OnboardError(f"hfa_step failed: {_ERRORS.get(rc, rc)}")
        if rc == HFA_OK or out.fault_code == 5:  # the phase machine advanced (the error message quotes it)
            self._t_last = float(t)
        diagnostics = self._diagnostics()
        if rc == HFA_FAULT and not self._warned:
            warnings.warn(
                f"OnboardHFAController: {diagnostics['fault_reason']} at t={t!r}; sending the safe actuation "
                "(zero hip torques, baseline thrust). Further faults are reported in the diagnostics only.",
                RuntimeWarning,
                stacklevel=2,
            )
            self._warned = True
        actuation = self._outputs_f64[0:6].copy()  # tau_m, thrusts: the first six doubles of hfa_outputs_t
        return Actuation(tau_m=actuation[0:3], thrusts=actuation[3:6], diagnostics=diagnostics)
