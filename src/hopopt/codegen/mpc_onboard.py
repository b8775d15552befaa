"""ctypes wrapper of the built onboard convex MPC, and `OnboardMPCController` behind the `Controller` protocol.

* `OnboardMPC(library)`: one workspace of `libmpc_onboard.so` (`mpc_init` /
  `mpc_reset` / `mpc_step` / `mpc_free`), the C structs mirrored as ctypes
  Structures (layout checked against the library's `mpc_sizeof_*` and ABI
  version at load).
* `OnboardMPCController(params, settings=None, timing=None, build_dir=None)`:
  drop-in for `hopopt.mpc.ConvexMPCController` (same settings, same
  `Actuation`, the same diagnostics keys `hopopt.mpc.loop.DIAGNOSTIC_KEYS`,
  the same ValueError when time goes backwards), every tick computed by the
  built `mpc_step`. Timing: the `mpc-onboard` entry of `configs/timing.toml`
  by default; the solve latencies come from the run's `ComputeClock` exactly
  as in Python (one draw of `timing.solve` per solve, in the same order, so a
  modeled run sees the same latencies; in `wallclock` mode the measured wall
  time of the C++ solve). The library is found or built on construction: in
  `build_dir` when given (exported and built there if it holds none; one
  built from other sources, parameters or settings is refused with
  ValueError), else in the cache folder `default_cache_dir()/codegen-mpc/<fingerprint>`
  (first use compiles for a minute or two, saying so on stderr).
"""

from __future__ import annotations

import ctypes
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from hopopt.codegen.mpc_export import MPC_LIBRARY_NAME, build_mpc, check_arguments, export_mpc, mpc_fingerprint
from hopopt.codegen.onboard import _announce, default_cache_dir
from hopopt.interface import Actuation, Command, StateEstimate
from hopopt.mpc.loop import DIAGNOSTIC_KEYS, DIAGNOSTIC_UNITS
from hopopt.mpc.settings import MPCSettings
from hopopt.params import Params
from hopopt.timing import ComputeClock, ComputeTiming, load_timing

__all__ = ["MPCInputs", "MPCOutputs", "MPCMemoryStats", "OnboardMPC", "OnboardMPCController", "MPC_ABI_VERSION", "mpc_inputs_record"]

MPC_ABI_VERSION = 1
MPC_OK = 0
_ERRORS = {-1: "null pointer", -2: "time decreased", -3: "non-finite leg length", -4: "allocation failed",
           -5: "generated code does not match the runtime", -6: "C++ exception"}  # fmt: skip
_V3 = ctypes.c_double * 3


class MPCInputs(ctypes.Structure):
    """`mpc_inputs_t`: t (s), p, v (W), R (row-major), omega (B), q, qd, v_xy_des (W), h_des (0: default), solve_latency_s."""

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
        ("solve_latency_s", ctypes.c_double),
    ]


_INTS = (
    "phase", "solved_this_tick", "plan_arrived", "solve_pending", "solver_iterations", "solver_status", "fallback",
    "fallbacks_total", "solver_failed", "late_solution", "late_solutions_total", "failed_solves_total", "solves_total",
    "torque_saturated", "n_stance_steps", "heap_allocations",
)  # fmt: skip
_FLOATS = (
    "solve_latency_s", "wall_solve_time_us", "wall_build_time_us", "wall_solver_time_us", "objective", "wall_compute_time_us",
    "horizon_s", "time_to_phase_end_s", "predicted_apex_height", "ground_height", "plan_age_s",
)  # fmt: skip
_VECTORS = ("f_c_cmd", "tau_des", "thrust_cmd")
_FLAGS = ("solved_this_tick", "plan_arrived", "solve_pending", "solver_failed", "late_solution", "fallback", "torque_saturated")


class MPCOutputs(ctypes.Structure):
    """`mpc_outputs_t`: tau_m (N m), thrusts (N) and the diagnostics (see mpc_runtime.hpp)."""

    _fields_ = (
        [("tau_m", _V3), ("thrusts", _V3)]
        + [(name, ctypes.c_int) for name in _INTS]
        + [(name, ctypes.c_double) for name in _FLOATS]
        + [(name, _V3) for name in _VECTORS]
    )


class MPCMemoryStats(ctypes.Structure):
    """`mpc_memory_stats_t`: arena capacity, high-water mark, bytes in use, heap fallbacks since init."""

    _fields_ = [(name, ctypes.c_longlong) for name in ("arena_capacity_bytes", "arena_high_water_bytes", "arena_in_use_bytes", "heap_fallbacks")]


def mpc_inputs_record(t: float, estimate: StateEstimate, command: Command, solve_latency_s: float = 0.0) -> MPCInputs:
    """The C inputs of one tick (R row-major; h_des None crosses as 0)."""
    record = MPCInputs()
    _fill(np.frombuffer(record, dtype=np.float64), t, estimate, command, solve_latency_s)
    return record


def _fill(buffer: np.ndarray, t, estimate: StateEstimate, command: Command, latency: float) -> None:
    buffer[0] = t
    np.concatenate(
        (estimate.p, estimate.v, estimate.R.reshape(9), estimate.omega, estimate.q, estimate.qd, command.v_xy_des), out=buffer[1:27]
    )
    buffer[27] = 0.0 if command.h_des is None else float(command.h_des)
    buffer[28] = latency


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    lib.mpc_fingerprint.restype = ctypes.c_char_p
    lib.mpc_fingerprint.argtypes = []
    for name in ("mpc_abi_version", "mpc_sizeof_inputs", "mpc_sizeof_outputs"):
        getattr(lib, name).restype = ctypes.c_int
        getattr(lib, name).argtypes = []
    lib.mpc_init.argtypes = [ctypes.POINTER(ctypes.c_void_p)]
    lib.mpc_init.restype = ctypes.c_int
    lib.mpc_reset.argtypes = [ctypes.c_void_p, ctypes.POINTER(MPCInputs)]
    lib.mpc_reset.restype = ctypes.c_int
    lib.mpc_step.argtypes = [ctypes.POINTER(MPCInputs), ctypes.POINTER(MPCOutputs), ctypes.c_void_p]
    lib.mpc_step.restype = ctypes.c_int
    lib.mpc_free.argtypes = [ctypes.c_void_p]
    lib.mpc_free.restype = None
    lib.mpc_memory_stats.argtypes = [ctypes.c_void_p, ctypes.POINTER(MPCMemoryStats)]
    lib.mpc_memory_stats.restype = ctypes.c_int
    lib.mpc_qp_size.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int)]
    lib.mpc_qp_size.restype = ctypes.c_int
    dp = ctypes.POINTER(ctypes.c_double)
    lib.mpc_last_qp.argtypes = [ctypes.c_void_p, ctypes.c_int, dp, dp, dp, dp, dp, dp, dp, dp]
    lib.mpc_last_qp.restype = ctypes.c_int
    layout = {
        "mpc_abi_version": (lib.mpc_abi_version(), MPC_ABI_VERSION),
        "mpc_sizeof_inputs": (lib.mpc_sizeof_inputs(), ctypes.sizeof(MPCInputs)),
        "mpc_sizeof_outputs": (lib.mpc_sizeof_outputs(), ctypes.sizeof(MPCOutputs)),
    }
    wrong = {k: v for k, v in layout.items() if v[0] != v[1]}
    if wrong:
        raise RuntimeError(f"{path}: library layout does not match this wrapper (library, wrapper): {wrong}")
    return lib


class OnboardMPC:
    """One workspace of the built library: `reset(inputs | None)`, `step(inputs) -> (rc, outputs)` (outputs reused)."""

    def __init__(self, library):
        if not isinstance(library, (str, Path)):
            raise TypeError(f"library must be a path (got {type(library).__name__})")
        path = Path(library)
        if not path.is_file():
            raise FileNotFoundError(f"onboard MPC library {str(path)!r} not found (build it with hopopt.codegen.mpc_export.build_mpc)")
        self.library_path = path
        self._lib = _load(path)
        self.fingerprint: str = self._lib.mpc_fingerprint().decode()
        handle = ctypes.c_void_p()
        rc = self._lib.mpc_init(ctypes.byref(handle))
        if rc != MPC_OK or not handle.value:
            raise RuntimeError(f"mpc_init failed: {_ERRORS.get(rc, rc)}")
        self._handle = handle
        self.outputs = MPCOutputs()
        self._outputs_ref = ctypes.byref(self.outputs)

    def _require(self):
        if self._handle is None:
            raise RuntimeError("the workspace was closed")
        return self._handle

    def reset(self, inputs: MPCInputs | None) -> None:
        rc = self._lib.mpc_reset(self._require(), None if inputs is None else ctypes.byref(inputs))
        if rc != MPC_OK:
            raise RuntimeError(f"mpc_reset failed: {_ERRORS.get(rc, rc)}")

    def step(self, inputs: MPCInputs) -> tuple[int, MPCOutputs]:
        rc = self._lib.mpc_step(ctypes.byref(inputs), self._outputs_ref, self._require())
        return rc, self.outputs

    def memory_stats(self) -> MPCMemoryStats:
        stats = MPCMemoryStats()
        rc = self._lib.mpc_memory_stats(self._require(), ctypes.byref(stats))
        if rc != MPC_OK:
            raise RuntimeError(f"mpc_memory_stats failed: {_ERRORS.get(rc, rc)}")
        return stats

    def last_qp(self, layout: int) -> dict[str, np.ndarray]:
        """The last QP of a layout (1 from stance, 0 from flight) as ProxSuite received it, and its solution x (scaled)."""
        n, m = ctypes.c_int(), ctypes.c_int()
        self._lib.mpc_qp_size(int(layout), ctypes.byref(n), ctypes.byref(m))
        n, m = n.value, m.value
        out = {"H": np.zeros((n, n)), "g": np.zeros(n), "C": np.zeros((m, n)), "l": np.zeros(m), "u": np.zeros(m),
               "l_box": np.zeros(n), "u_box": np.zeros(n), "x": np.zeros(n)}  # fmt: skip
        ptr = [a.ctypes.data_as(ctypes.POINTER(ctypes.c_double)) for a in out.values()]
        self._lib.mpc_last_qp(self._require(), int(layout), *ptr)
        return out

    def close(self) -> None:
        handle, self._handle = getattr(self, "_handle", None), None
        if handle is not None and handle.value:
            self._lib.mpc_free(handle)

    def __del__(self):
        self.close()


def _library_fingerprint(library: Path) -> str:
    return _load(library).mpc_fingerprint().decode()


def ensure_library(params: Params, settings: MPCSettings, build_dir=None) -> Path:
    """The built library of (params, settings): in `build_dir`, or the per-user cache (built on first use)."""
    expected = mpc_fingerprint(params, settings)
    if build_dir is not None:
        if not isinstance(build_dir, (str, Path)):
            raise TypeError(f"build_dir must be a path or None (got {type(build_dir).__name__})")
        folder = Path(build_dir)
        library = folder / MPC_LIBRARY_NAME
        if not library.is_file():
            _announce(f"compiling the onboard MPC library into {folder} (no {MPC_LIBRARY_NAME} there yet) ...")
            export_mpc(params, folder, settings)
            build_mpc(folder)
        found = _library_fingerprint(library)
        if found != expected:
            raise ValueError(
                f"build_dir {str(folder)!r} holds a library built from other sources, parameters or settings "
                f"(fingerprint {found[:12]}..., these give {expected[:12]}...); re-export it "
                "(hopopt codegen --controller mpc --out DIR) or pass another build_dir"
            )
        return library
    folder = default_cache_dir() / "codegen-mpc" / expected
    library = folder / MPC_LIBRARY_NAME
    if not library.is_file():
        folder.parent.mkdir(parents=True, exist_ok=True)
        _announce(f"compiling the onboard MPC library (first use, cached in {folder}) ...")
        staging = Path(tempfile.mkdtemp(prefix=f"{expected[:12]}.", dir=folder.parent))
        try:
            export_mpc(params, staging, settings)
            build_mpc(staging)
            try:
                os.rename(staging, folder)
            except OSError:
                if not library.is_file():
                    raise
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)
    found = _library_fingerprint(library)
    if found != expected:
        raise ValueError(f"cached onboard MPC library {str(library)!r} has fingerprint {found[:12]}..., expected {expected[:12]}...; delete the folder")
    return library


class OnboardMPCController:
    """The convex SRB-MPC computed by the built C/C++ `mpc_step`; implements `hopopt.interface.Controller`.

    Args:
        params: what `hopopt.params.load()` returns; settings: `MPCSettings`
            (default: the packaged `configs/mpc.toml`); both are baked into the build.
        timing: `ComputeTiming` (default: the `mpc-onboard` entry of `configs/timing.toml`).
        build_dir: folder of the build (module docstring); None: the cache.
    """

    name = "mpc-onboard"
    timing_name = "mpc-onboard"
    diagnostic_units = DIAGNOSTIC_UNITS

    def __init__(self, params: Params, settings: MPCSettings | None = None, timing: ComputeTiming | None = None, build_dir=None):
        params, settings = check_arguments(params, settings)
        self.params = params
        self.settings = settings
        self.timing = load_timing(self.timing_name) if timing is None else timing
        if not isinstance(self.timing, ComputeTiming):
            raise TypeError(f"timing must be a hopopt.timing.ComputeTiming (got {type(self.timing).__name__})")
        self.clock = ComputeClock(self.timing)
        self.rate_hz: float = settings.loop.rate_hz
        self.library_path = ensure_library(params, settings, build_dir)
        self.onboard = OnboardMPC(self.library_path)
        self._inputs = MPCInputs()
        self._buffer = np.frombuffer(self._inputs, dtype=np.float64)
        out = self.onboard.outputs
        self._f64 = np.frombuffer(out, dtype=np.float64)
        self._i32 = np.frombuffer(out, dtype=np.int32)
        self._int_index = [(k, getattr(MPCOutputs, k).offset // 4) for k in _INTS if k in DIAGNOSTIC_KEYS]
        self._float_index = [(k, getattr(MPCOutputs, k).offset // 8) for k in _FLOATS]
        self._vector_index = [(k, getattr(MPCOutputs, k).offset // 8) for k in _VECTORS]
        self._next_latency: float | None = None
        self._t_last: float | None = None

    def bind_clock(self, clock: ComputeClock) -> None:
        """Use this run's `ComputeClock` for the solve latencies (the simulator calls it before `reset`)."""
        if not isinstance(clock, ComputeClock):
            raise TypeError(f"clock must be a hopopt.timing.ComputeClock (got {type(clock).__name__})")
        self.clock = clock
        self._next_latency = None

    def reset(self, estimate: StateEstimate) -> None:
        """Restart: phase from the leg length, counters and warm starts cleared (as `ConvexMPCController.reset`)."""
        if not isinstance(estimate, StateEstimate):
            raise TypeError(f"estimate must be a StateEstimate (got {type(estimate).__name__})")
        _fill(self._buffer, 0.0, estimate, Command(), 0.0)
        self.onboard.reset(self._inputs)
        self._t_last = None

    def _latency(self) -> float:
        # The Python loop draws one latency per solve, when it solves; here the next solve's
        # draw is taken ahead (the solve stream is used by solves only: the same sequence).
        if self.clock.mode == "wallclock":
            return -1.0
        if self._next_latency is None:
            self._next_latency = float(self.clock.solve_latency(0.0))
        return self._next_latency

    def step(self, t: float, estimate: StateEstimate, command: Command) -> Actuation:
        """One control tick at time t (s): hip torques (3,) N m, thrusts (3,) N and the diagnostics."""
        if not isinstance(estimate, StateEstimate):
            raise TypeError(f"estimate must be a StateEstimate (got {type(estimate).__name__})")
        if not isinstance(command, Command):
            raise TypeError(f"command must be a Command (got {type(command).__name__})")
        _fill(self._buffer, float(t), estimate, command, self._latency())
        rc, out = self.onboard.step(self._inputs)
        if rc == -2:
            raise ValueError(f"t must not decrease (got {float(t)} after {self._t_last})")
        if rc == -3:
            raise ValueError("leg_length must be finite (got nan)")
        if rc != MPC_OK:
            raise RuntimeError(f"mpc_step failed: {_ERRORS.get(rc, rc)}")
        if math.isfinite(float(t)) and estimate.is_finite():
            self._t_last = float(t)
        if out.solved_this_tick:
            self._next_latency = None
        d = dict.fromkeys(DIAGNOSTIC_KEYS)
        i32, f64 = self._i32, self._f64
        for key, index in self._int_index:
            d[key] = bool(i32[index]) if key in _FLAGS else int(i32[index])
        for key, index in self._float_index:
            d[key] = float(f64[index])
        for key, index in self._vector_index:
            d[key] = f64[index : index + 3].copy()
        actuation = f64[0:6].copy()
        return Actuation(tau_m=actuation[0:3], thrusts=actuation[3:6], diagnostics=d)

    def memory_stats(self) -> MPCMemoryStats:
        return self.onboard.memory_stats()
