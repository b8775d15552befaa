"""The compiled engine of `simulate(..., engine="compiled")`: whole ticks of the SRB loop with the onboard HFA twin in C++.

`simulate` sets a run up in Python exactly as for `engine="python"` (random
streams, terrain, `SRBPlant`, `Estimator`, latency and compute clocks,
`DisturbanceModel`, the controller's reset) and hands the ticks to
`compiled_loop.cpp`, which advances them block by block (the recorder's
2048-tick blocks) and returns to Python only to hand over each block's rows
and events; the log, events, metadata and summary are then built by the same
code as for the Python engine (`_Recorder`, `_signals`), so everything
downstream sees the same `SimResult`.

One description of each model: the C++ loop calls the very shared libraries
`hopopt.compiled` builds for `SRBPlant`'s step Functions (one per contact
mode, with its guards), its contact kinematics and the `Estimator`'s
measurement Function (`hopopt.compiled.compiled_library`, called through
their function pointers), and the controller's own `hfa_step` on its own
workspace (`OnboardHFA.c_step_address`). The numbers (event tables and
tolerances, sub-step lengths, mode ranks, terrain, limits, latencies, wind)
are read from the Python objects into `CompiledLoopConfig`. What the C++
writes by hand is the control flow that is numpy today (integrator, resets,
plastic impact, estimator bookkeeping, actuator limits, wind, fall
detector), each function naming the Python one it mirrors.

Random numbers: each stream is a separate numpy Generator with a fixed
number of draws per tick (sensors 12, link latency 1, compute latency 1 when
log-normal, gusts 3), so each block's draws are made here in Python, in the
same order, and passed in: the values are those of the Python engine.

Supported: the SRB plant, the onboard twin (`OnboardHFAController`, any
build options), ideal or realistic sensing (any `SensingPreset`), modeled
compute timing, rigid and compliant patches with height noise and patch
events, wind, pushes (up to `MAX_PUSHES`, overlapping ones included), the
faults (`SUPPORTED_FAULTS`: every kind of `hopopt.sim.faults`: stuck rotors,
encoder freezes and dropouts, IMU spikes, latency spikes with their late
ticks), the SRB plant's options (joint_spring, step_scale, spin_friction:
they live in its Functions and sub-step lengths, read from the plant), any
integrator settings, log_every, stop_on_fall, propellers_enabled, progress,
interrupts (whole blocks are handed over, so an interrupt stops at the end
of the block running, at most 2048 ticks later). Refused before the run
starts, with ValueError naming the feature (`check_supported`): the
multibody plant, any other controller (a Python controller, a shadowed
twin, a subclass with its own step),
wallclock timing, more than `MAX_PATCHES` patches, `HOPOPT_NO_JIT`.

Equality with the Python engine: the plant's Functions and `hfa_step` are
the same machine code, the random draws the same values, the scalar
arithmetic the same operations in the same order, and the small linear
algebra of the resets (plastic impact, re-anchoring, slip directions, terrain
normals) calls the BLAS / LAPACK numpy is linked with, with the arguments
numpy's matmul / dot / linalg.solve pass (`numpy_blas`, checked against numpy
when loaded). Runs are then the Python engine's bit for bit (whole indoor,
outdoor and push scenarios, `tests/test_compiled_loop.py`). Where numpy's
BLAS cannot be called (another BLAS build), plain loops are used and the
states agree to rounding; the hybrid dynamics then amplify that (each
impact, through the 1e-10 s event brackets) and long runs part, so only
statistics (hops, survival) agree.

Profiling (benchmarks): with `HOPOPT_PROFILE_LOOP=1` in the environment the
C++ loop times its parts and `meta["compiled_profile"]` holds them (s).
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hopopt.sim.contact import PATCH_PARAMS, ContactMode
from hopopt.sim.log import EventRecord

__all__ = ["check_supported", "CompiledLoop", "LoopUnavailable", "load_library", "MAX_PATCHES", "EVENT_FIXED"]

SOURCE = Path(__file__).with_name("compiled_loop.cpp")
# Included by SOURCE (one translation unit; quoted includes, found next to it in the package folder or an installed
# wheel, package-data sim/*.hpp); all enter the build cache key.
HEADERS = tuple(Path(__file__).with_name(name) for name in (
    "compiled_loop.hpp", "compiled_loop_contact.hpp", "compiled_loop_integrator.hpp", "compiled_loop_sensing.hpp",
    "compiled_loop_disturbances.hpp", "numpy_linalg.hpp",
))  # fmt: skip
RUNTIME = Path(__file__).resolve().parent.parent / "codegen" / "runtime"  # hfa_runtime.hpp: the twin's C structs
_FLAGS = ("-std=c++17", "-O2", "-ffp-contract=off", "-fPIC", "-shared", "-fvisibility=hidden")

MAX_PATCHES = 16  # compiled_loop.hpp MAX_PATCHES
MAX_PUSHES = 32  # compiled_loop.hpp MAX_PUSHES
MAX_FAULTS = 32  # compiled_loop.hpp MAX_FAULTS (per kind)
SUPPORTED_FAULTS = ("rotor_stuck", "encoder_freeze", "encoder_dropout", "imu_spike", "latency_spike")
_MAX_EVENTS = 2 + MAX_PATCHES
_N_MODES = 5
_EV_D, _EV_I = 12, 8 + _MAX_EVENTS
EVENT_FIXED = ("touchdown", "liftoff", "slip", "stick", "zeno")  # name ids 0..4; then patch_leave:*, patch_enter:*
EVENT_CAPACITY = 8192  # events per call's buffer
EVENT_RESERVE = 1024  # a call stops before a tick when fewer free slots are left (a Zeno burst is < 100 per tick)
_FALL_POINTS = ("trunk", "hip_1", "hip_2", "hip_3", "rotor_1", "rotor_2", "rotor_3")  # loop._FallDetector.NAMES

_P = ctypes.c_void_p
_D = ctypes.c_double
_I = ctypes.c_int64


class LoopUnavailable(RuntimeError):
    """The compiled loop cannot be built or loaded here (the message says why)."""


class CompiledLoopConfig(ctypes.Structure):
    """`cl_config_t` of compiled_loop.hpp (field for field)."""

    _fields_ = [
        ("step_fn", _P * _N_MODES), ("step_work", _P * _N_MODES), ("kin_fn", _P), ("kin_work", _P),
        ("meas_fn", _P), ("meas_work", _P), ("hfa_step", _P), ("hfa_workspace", _P),
        ("blas_ddot", _P), ("blas_dgemv", _P), ("blas_dgemm", _P), ("lapack_dgesv", _P),
        ("n_patches", _I), ("terrain_params", _D * (MAX_PATCHES * PATCH_PARAMS)), ("patch_law", _D * (MAX_PATCHES * 5)),
        ("patch_rect", _D * (MAX_PATCHES * 4)), ("patch_bounded", _I * MAX_PATCHES), ("max_step", _D * (_N_MODES * MAX_PATCHES)),
        ("mode_rank", _I * _N_MODES), ("n_events", _I * (_N_MODES * MAX_PATCHES)),
        ("event_name", _I * (_N_MODES * MAX_PATCHES * _MAX_EVENTS)), ("event_index", _I * (_N_MODES * MAX_PATCHES * _MAX_EVENTS)),
        ("event_tol", _D * (_N_MODES * MAX_PATCHES * _MAX_EVENTS)), ("event_arm_tol", _D * (_N_MODES * MAX_PATCHES * _MAX_EVENTS)),
        ("slip_regularization", _D),
        ("time_tol", _D), ("max_cascade", _I), ("zeno_window", _D), ("zeno_max_events", _I), ("max_root_iterations", _I),
        ("period", _D), ("n_ticks", _I), ("stop_on_fall", _I),
        ("tau_max", _D), ("t_max", _D), ("T_max", _D), ("propellers_enabled", _I),
        ("kinematic_estimator", _I), ("latency_enabled", _I), ("latency_mu", _D), ("latency_sigma", _D), ("latency_cap", _D),
        ("l0", _D), ("l_td", _D), ("g", _D * 3), ("half_g", _D * 3), ("attitude_bias", _D * 3), ("gyro_bias", _D * 3),
        ("tick_lognormal", _I), ("tick_fixed_s", _D), ("tick_scale_s", _D), ("tick_sigma", _D),
        ("has_wind", _I), ("has_gusts", _I), ("wind_mean", _D * 3), ("gust_a", _D), ("gust_b", _D), ("drag_coefficient", _D),
        ("n_pushes", _I), ("push_start", _D * MAX_PUSHES), ("push_end", _D * MAX_PUSHES), ("push_force", _D * (3 * MAX_PUSHES)),
        ("push_point", _D * (3 * MAX_PUSHES)), ("n_rotor_faults", _I), ("rotor_start", _D * MAX_FAULTS),
        ("rotor_end", _D * MAX_FAULTS), ("rotor_index", _I * MAX_FAULTS), ("n_latency_spikes", _I), ("spike_start", _D * MAX_FAULTS),
        ("spike_end", _D * MAX_FAULTS), ("spike_delay", _D * MAX_FAULTS), ("n_encoder_faults", _I),
        ("encoder_start", _D * MAX_FAULTS), ("encoder_end", _D * MAX_FAULTS), ("encoder_dropout", _I * MAX_FAULTS),
        ("encoder_joints", _I * MAX_FAULTS), ("n_imu_faults", _I), ("imu_start", _D * MAX_FAULTS), ("imu_end", _D * MAX_FAULTS),
        ("imu_omega", _D * (3 * MAX_FAULTS)), ("imu_attitude", _D * (3 * MAX_FAULTS)),
        ("body_points", _D * 21), ("fall_angle", _D), ("h_des_hfa", _D), ("h_des_log", _D), ("profile", _I),
    ]  # fmt: skip


class CompiledLoopBlock(ctypes.Structure):
    """`cl_block_t`: one call's rows and the buffers it writes."""

    _fields_ = [
        ("row0", _I), ("row1", _I), ("noise_sensors", _P), ("noise_latency", _P), ("noise_compute", _P), ("noise_wind", _P),
        ("v_des", _P), ("t", _P), ("x", _P), ("aux", _P), ("est", _P), ("cmd", _P), ("act", _P), ("misc", _P), ("mode", _P),
        ("patch", _P), ("est_contact", _P), ("hfa_out", _P), ("ev_d", _P), ("ev_i", _P), ("ev_t", _P), ("ev_capacity", _I),
        ("ev_reserve", _I),
    ]  # fmt: skip


class CompiledLoopStatus(ctypes.Structure):
    """`cl_status_t`: where the run is, why it stopped, counters and the profile."""

    _fields_ = [
        ("tick", _I), ("row", _I), ("n_events", _I), ("stopped", _I), ("fell", _I), ("fall_code", _I), ("fall_point", _I),
        ("fall_time", _D), ("fall_roll", _D), ("fall_pitch", _D), ("error", _I), ("hfa_rc", _I), ("late_ticks", _I),
        ("n_steps", _I), ("n_root_evaluations", _I), ("n_zeno", _I), ("first_fault_tick", _I), ("first_fault_code", _I),
        ("hfa_t_last_valid", _I), ("hfa_t_last", _D), ("bad_actuation", _D * 6), ("est_stance", _I), ("est_anchor_t", _D),
        ("est_t_last", _D), ("est_anchor_p", _D * 3), ("est_anchor_v", _D * 3), ("est_p", _D * 3), ("wind_gust", _D * 3),
        ("wind_velocity", _D * 3), ("prof_plant_s", _D), ("prof_advance_s", _D), ("prof_estimator_s", _D), ("prof_hfa_s", _D),
        ("prof_run_s", _D), ("prof_plant_advance_s", _D),
    ]  # fmt: skip


# --------------------------------------------------------------------------- #
# What the engine supports
# --------------------------------------------------------------------------- #


def check_supported(params, scenario, controller, plant: str, plant_options, timing_model, terrain_patches: int) -> None:
    """Raise ValueError naming the first feature of this run the compiled engine does not support (before the run)."""
    from hopopt.codegen.onboard import OnboardHFAController

    if plant != "srb":
        raise ValueError(f"engine='compiled' supports the SRB plant only (got plant={plant!r}); use engine='python'")
    if not isinstance(controller, OnboardHFAController) or type(controller).step is not OnboardHFAController.step:
        raise ValueError(
            "engine='compiled' needs the onboard HFA twin (OnboardHFAController, `--controller hfa-onboard`) "
            f"in the loop (got {type(controller).__name__}): a Python controller cannot run inside the compiled loop"
        )
    unsupported = sorted({f.kind for f in scenario.faults} - set(SUPPORTED_FAULTS))
    if unsupported:
        raise ValueError(
            f"engine='compiled' does not support the fault kinds {', '.join(unsupported)} (it runs "
            f"{', '.join(SUPPORTED_FAULTS)}); use engine='python'"
        )
    for kind in SUPPORTED_FAULTS:
        count = sum(f.kind == kind for f in scenario.faults)
        if count > MAX_FAULTS:
            raise ValueError(f"engine='compiled' supports at most {MAX_FAULTS} {kind} faults (got {count})")
    if len(scenario.disturbances(params).pushes) > MAX_PUSHES:
        raise ValueError(f"engine='compiled' supports at most {MAX_PUSHES} pushes (got {len(scenario.disturbances(params).pushes)})")
    if timing_model.mode != "modeled":
        raise ValueError(f"engine='compiled' supports modeled compute timing only (got timing mode {timing_model.mode!r})")
    if terrain_patches > MAX_PATCHES:
        raise ValueError(f"engine='compiled' supports at most {MAX_PATCHES} terrain patches (got {terrain_patches})")
    if os.environ.get("HOPOPT_NO_JIT", "") not in ("", "0"):
        raise ValueError("engine='compiled' needs compiled code, but HOPOPT_NO_JIT is set")


# --------------------------------------------------------------------------- #
# Build (as hopopt.sim.multibody_kernel: a hash of source, flags and compiler, cached, atomic)
# --------------------------------------------------------------------------- #

_loaded: dict[str, object] = {}


def _compiler() -> str:
    cxx = next((name for name in (os.environ.get("CXX"), "g++", "c++", "clang++") if name and shutil.which(name)), None)
    if cxx is None:
        raise LoopUnavailable("no C++ compiler found (set CXX)")
    return cxx


def load_library() -> ctypes.CDLL:
    """The compiled loop's library (built on first use into `hopopt.compiled.cache_dir()`); raises `LoopUnavailable`."""
    if "lib" in _loaded:
        return _loaded["lib"]
    from hopopt.compiled import cache_dir
    from hopopt.sim.multibody_kernel import _compiler_id

    cxx = _compiler()
    header = RUNTIME / "hfa_runtime.hpp"
    command = lambda src, out: [cxx, *_FLAGS, f"-I{RUNTIME}", str(src), "-o", str(out)]  # noqa: E731
    key_text = "\n".join([SOURCE.read_text(), *(h.read_text() for h in (*HEADERS, header)), " ".join(command("src", "out")),
                          _compiler_id(cxx)])  # fmt: skip
    library = cache_dir() / f"compiled_loop_{hashlib.sha256(key_text.encode()).hexdigest()[:20]}.so"
    if not library.is_file():
        print(f"compiling the compiled sim loop (first use, a few seconds, cached in {library.parent}) ...", file=sys.stderr, flush=True)
        library.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            partial = Path(tmp) / library.name
            try:
                subprocess.run(command(SOURCE, partial), check=True, capture_output=True, text=True, timeout=600)
            except subprocess.CalledProcessError as err:
                raise LoopUnavailable(f"compiling {SOURCE.name} failed:\n" + "\n".join((err.stderr or "").splitlines()[-20:])) from err
            except (OSError, subprocess.SubprocessError) as err:
                raise LoopUnavailable(f"compiling {SOURCE.name} failed ({err})") from err
            staged = library.parent / f".{library.name}.{os.getpid()}"
            shutil.copyfile(partial, staged)
            os.replace(staged, library)
    lib = ctypes.CDLL(str(library))
    lib.cl_create.restype = _P
    lib.cl_create.argtypes = [ctypes.POINTER(CompiledLoopConfig)]
    lib.cl_destroy.restype = None
    lib.cl_destroy.argtypes = [_P]
    lib.cl_set_state.restype = ctypes.c_int
    lib.cl_set_state.argtypes = [_P, _P, _I, _P, _P]
    lib.cl_set_encoder_memory.restype = None
    lib.cl_set_encoder_memory.argtypes = [_P, _I, _P, _P]
    for name in ("cl_start", "cl_run"):
        getattr(lib, name).restype = ctypes.c_int
        getattr(lib, name).argtypes = [_P, ctypes.POINTER(CompiledLoopBlock), ctypes.POINTER(CompiledLoopStatus)]
    lib.cl_test_plastic_impact.restype = None
    lib.cl_test_plastic_impact.argtypes = [_P, _P, _P, _P, _D, _P]
    from hopopt.codegen.onboard import HFAOutputs

    sizes = {
        "cl_sizeof_config": (CompiledLoopConfig, lib.cl_sizeof_config()), "cl_sizeof_block": (CompiledLoopBlock, lib.cl_sizeof_block()),
        "cl_sizeof_status": (CompiledLoopStatus, lib.cl_sizeof_status()), "cl_sizeof_hfa_outputs": (HFAOutputs, lib.cl_sizeof_hfa_outputs()),
    }  # fmt: skip
    wrong = {k: (n, ctypes.sizeof(t)) for k, (t, n) in sizes.items() if n != ctypes.sizeof(t)}
    if wrong or lib.cl_max_patches() != MAX_PATCHES:
        raise LoopUnavailable(f"compiled_loop.cpp and compiled_loop.py disagree on the struct layout (C, Python): {wrong}")
    _loaded["lib"] = lib
    return lib


_BLAS_NAMES = ("scipy_cblas_ddot64_", "scipy_cblas_dgemv64_", "scipy_cblas_dgemm64_", "scipy_dgesv_64_")  # ILP64 scipy-openblas


def _blas_candidates() -> list[Path]:
    """numpy's bundled OpenBLAS (wheels: numpy.libs/), else any OpenBLAS this process has loaded (/proc/self/maps)."""
    import numpy

    found = sorted(Path(numpy.__file__).resolve().parent.parent.glob("numpy.libs/libscipy_openblas*.so*"))
    try:
        with open("/proc/self/maps") as maps:
            found += sorted({Path(line.split()[-1]) for line in maps if "openblas" in line.lower() and "/" in line})
    except OSError:
        pass
    return found


def numpy_blas() -> tuple[int, int, int, int] | None:
    """Addresses of the cblas_ddot, cblas_dgemv, cblas_dgemm and dgesv numpy computes with, or None.

    Used only when they reproduce numpy's own results on a few random
    products and solves (checked here), so the C++ resets compute what the
    Python resets compute, bit for bit. None (another BLAS, a 32-bit-int
    build): the C++ loops are used, equal to rounding.
    """
    if "blas" in _loaded:
        return _loaded["blas"]
    import numpy.linalg  # noqa: F401  (loads numpy's BLAS into the process)

    result = None
    for path in _blas_candidates():
        try:
            lib = ctypes.CDLL(str(path))
            fns = [getattr(lib, name) for name in _BLAS_NAMES]
        except (OSError, AttributeError):
            continue
        ddot, dgemv, dgemm, dgesv = fns
        ddot.restype, ddot.argtypes = _D, [_I, _P, _I, _P, _I]
        dgemv.restype, dgemv.argtypes = None, [ctypes.c_int, ctypes.c_int, _I, _I, _D, _P, _I, _P, _I, _D, _P, _I]
        dgemm.restype = None
        dgemm.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, _I, _I, _I, _D, _P, _I, _P, _I, _D, _P, _I]
        dgesv.restype, dgesv.argtypes = None, [_P] * 8
        rng = np.random.default_rng(12345)
        same = True
        for _ in range(50):
            x, y, A, b = rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal((9, 3)), rng.standard_normal(3)
            W = rng.standard_normal((3, 3))
            out, C = np.zeros(9), np.zeros((2, 3))
            dgemv(102, 112, 3, 9, 1.0, A.ctypes.data, 3, x.ctypes.data, 1, 0.0, out.ctypes.data, 1)
            dgemm(101, 111, 111, 2, 3, 3, 1.0, A.ctypes.data, 3, W.ctypes.data, 3, 0.0, C.ctypes.data, 3)
            F, B = np.array(W, order="F"), b.copy()
            n, one, info, ipiv = ctypes.c_int64(3), ctypes.c_int64(1), ctypes.c_int64(0), np.zeros(3, np.int64)
            dgesv(ctypes.byref(n), ctypes.byref(one), F.ctypes.data, ctypes.byref(n), ipiv.ctypes.data, B.ctypes.data,
                  ctypes.byref(n), ctypes.byref(info))  # fmt: skip
            same = same and ddot(3, x.ctypes.data, 1, y.ctypes.data, 1) == x @ y and np.array_equal(out, A @ x)
            same = same and np.array_equal(C, A[:2] @ W) and np.array_equal(B, np.linalg.solve(W, b))
        if same:
            result = tuple(ctypes.cast(f, _P).value for f in fns)
            _loaded["blas_lib"] = lib
            break
    _loaded["blas"] = result
    return result


def _casadi_symbols(function) -> tuple[int, int, ctypes.CDLL]:
    """(function address, work-size address, library) of the shared library `hopopt.compiled` built for `function`."""
    from hopopt.compiled import compiled_library

    path = compiled_library(function)
    if path is None:
        raise LoopUnavailable(f"{function.name()} could not be compiled (no C compiler, or compilation failed)")
    lib = ctypes.CDLL(str(path))
    name = function.name()
    return ctypes.cast(getattr(lib, name), _P).value, ctypes.cast(getattr(lib, f"{name}_work"), _P).value, lib


# --------------------------------------------------------------------------- #
# The engine
# --------------------------------------------------------------------------- #


class CompiledLoop:
    """One run's compiled loop: the configuration read from the Python objects, then `start` and `run`.

    plant: the run's `SRBPlant` (its state already reset, `state`);
    controller: the `OnboardHFAController` (already reset); estimator,
    latency, clock, disturbances, actuators: the run's `Estimator` (after
    its reset and first measurement), `LatencyModel`, `ComputeClock`,
    `DisturbanceModel`, `FaultModel` (stuck rotors and latency spikes only),
    `Actuators`; schedule: the scenario's command;
    settings: `IntegratorSettings`; body_points (7, 3) m, B: the fall
    detector's trunk points; fall_angle (rad); n_ticks, period (s).
    """

    def __init__(self, *, plant, state, controller, estimator, latency, clock, disturbances, faults, actuators, schedule,
                 settings, body_points, fall_angle, n_ticks, period, stop_on_fall, profile=False):  # fmt: skip
        from hopopt.sim.plant import SLIP_REGULARIZATION, HybridState

        self.lib = load_library()
        self.plant, self.controller, self.estimator = plant, controller, estimator
        self.latency, self.clock, self.disturbances, self.schedule = latency, clock, disturbances, schedule
        self.n_ticks, self.period = int(n_ticks), float(period)
        terrain = plant.terrain
        patches = terrain.patches
        n = len(patches)
        self.event_names = [*EVENT_FIXED, *(f"patch_leave:{p.name}" for p in patches), *(f"patch_enter:{p.name}" for p in patches)]
        name_id = {name: i for i, name in enumerate(self.event_names)}
        cfg = CompiledLoopConfig()
        self._keep = []  # the CDLLs whose function pointers the loop holds
        for mode in ContactMode:
            fn, work, lib = _casadi_symbols(plant.functions["symbolic"][mode])
            cfg.step_fn[int(mode)], cfg.step_work[int(mode)] = fn, work
            self._keep.append(lib)
        cfg.kin_fn, cfg.kin_work, lib = _casadi_symbols(plant.functions["symbolic"]["kinematics"])
        self._keep.append(lib)
        sensing = estimator.sensing
        if sensing.kinematic_estimator:
            from hopopt.models.leg3rsr import Leg3RSR
            from hopopt.sim.sensing import _measurement_function

            # The same SX Function the Estimator compiled (same source, so the same cached library).
            cfg.meas_fn, cfg.meas_work, lib = _casadi_symbols(_measurement_function(Leg3RSR(plant.params), sensing))
            self._keep.append(lib)
        onboard = controller.onboard
        cfg.hfa_step, cfg.hfa_workspace = onboard.c_step_address, onboard.c_workspace_address
        blas = numpy_blas()
        self.numpy_exact = blas is not None  # the ported resets use numpy's own BLAS / LAPACK (bit for bit)
        if blas is not None:
            cfg.blas_ddot, cfg.blas_dgemv, cfg.blas_dgemm, cfg.lapack_dgesv = blas
        # Terrain and the per-(mode, patch) tables, from the plant's own objects.
        cfg.n_patches = n
        flat = np.asarray(terrain.params, dtype=float).ravel()
        cfg.terrain_params[: flat.size] = flat.tolist()
        for j, patch in enumerate(patches):
            law = patch.law
            cfg.patch_law[5 * j : 5 * j + 5] = [1.0 if law.rigid else 0.0, law.mu, law.stiffness, law.damping, law.exponent]
            cfg.patch_rect[4 * j : 4 * j + 4] = [*patch.x_range, *patch.y_range]
            cfg.patch_bounded[j] = 0 if patch.unbounded else 1
        x0 = state.x.copy()
        for mode in ContactMode:
            cfg.mode_rank[int(mode)] = plant.mode_rank(mode)
            for j, patch in enumerate(patches):
                slot = int(mode) * MAX_PATCHES + j
                reachable = mode is ContactMode.FLIGHT or (mode in (ContactMode.RIGID_STICK, ContactMode.RIGID_SLIP)) == patch.law.rigid
                if reachable:
                    cfg.max_step[slot] = plant.max_step(HybridState(x0, mode, None, j))
                events = plant.events(mode, HybridState(x0, mode, None, j))
                cfg.n_events[slot] = len(events)
                for e, ev in enumerate(events):
                    k = slot * _MAX_EVENTS + e
                    if ev.direction != "falling" or ev.name not in name_id:
                        raise LoopUnavailable(f"event {ev.name} ({ev.direction}): the compiled loop ports falling guards of "
                                              f"{', '.join(EVENT_FIXED[:4])} and the patch boundaries only")  # fmt: skip
                    cfg.event_name[k], cfg.event_index[k] = name_id[ev.name], ev.index
                    cfg.event_tol[k], cfg.event_arm_tol[k] = ev.tol, ev.arm_tol
        cfg.slip_regularization = SLIP_REGULARIZATION
        cfg.time_tol, cfg.max_cascade, cfg.zeno_window = settings.time_tol, settings.max_cascade, settings.zeno_window
        cfg.zeno_max_events, cfg.max_root_iterations = settings.zeno_max_events, settings.max_root_iterations
        cfg.period, cfg.n_ticks, cfg.stop_on_fall = self.period, self.n_ticks, int(bool(stop_on_fall))
        cfg.tau_max, cfg.t_max, cfg.T_max = actuators.tau_max, actuators.t_max, actuators.T_max
        cfg.propellers_enabled = int(actuators.propellers_enabled)
        book = estimator.bookkeeping()
        cfg.kinematic_estimator = int(sensing.kinematic_estimator)
        cfg.latency_enabled = int(latency.enabled)
        if latency.enabled:
            cfg.latency_mu, cfg.latency_sigma = latency.mu, latency.sigma
        cfg.latency_cap = latency.cap
        cfg.l0, cfg.l_td = estimator.l0, estimator.l0 - estimator.delta_td
        cfg.g[:] = estimator.g.tolist()
        cfg.half_g[:] = (0.5 * estimator.g).tolist()  # Estimator._half_g
        cfg.attitude_bias[:] = book["attitude_bias"].tolist()
        cfg.gyro_bias[:] = book["gyro_bias"].tolist()
        tick = clock.timing.tick
        cfg.tick_lognormal = int(tick.model != "fixed")
        cfg.tick_fixed_s = tick.median_ms * 1e-3
        cfg.tick_scale_s, cfg.tick_sigma = tick.median_ms * 1e-3, tick.sigma  # LatencyDistribution.sample
        wind = disturbances.disturbances.wind
        self.has_wind = wind is not None
        self.has_gusts = wind is not None and wind.gust_std > 0
        if wind is not None:
            from hopopt.sim.disturbances import AIR_DENSITY

            cfg.has_wind, cfg.has_gusts = 1, int(self.has_gusts)
            cfg.wind_mean[:] = np.asarray(wind.mean, float).tolist()
            a = math.exp(-self.period / wind.gust_time_constant)  # DisturbanceModel.advance_wind(period)
            cfg.gust_a, cfg.gust_b = a, wind.gust_std * math.sqrt(1 - a * a)
            cfg.drag_coefficient = 0.5 * AIR_DENSITY * wind.drag_area  # wind_force: 0.5 rho C_d A |w - v| (w - v)
        pushes = disturbances.pushes  # sorted by start, as DisturbanceModel evaluates them
        cfg.n_pushes = len(pushes)
        for j, push in enumerate(pushes):
            cfg.push_start[j], cfg.push_end[j] = push.start, push.end
            cfg.push_force[3 * j : 3 * j + 3] = np.asarray(push.force, float).tolist()
            cfg.push_point[3 * j : 3 * j + 3] = np.asarray(push.point, float).tolist()
        # Faults (FaultModel, in its order: sorted by start); an open end is +inf (active to the end of the run).
        from hopopt.sim.faults import EncoderDropout, EncoderFreeze, ImuSpike, LatencySpike, RotorStuck

        end = lambda f: math.inf if f.end is None else f.end  # noqa: E731
        for j, f in enumerate(f for f in faults.faults if isinstance(f, RotorStuck)):
            cfg.rotor_start[j], cfg.rotor_end[j], cfg.rotor_index[j] = f.start, end(f), f.rotor
            cfg.n_rotor_faults = j + 1
        for j, f in enumerate(f for f in faults.faults if isinstance(f, LatencySpike)):
            cfg.spike_start[j], cfg.spike_end[j], cfg.spike_delay[j] = f.start, end(f), f.delay
            cfg.n_latency_spikes = j + 1
        if faults.sensors:  # Estimator(..., faults) measures through _measure_faulty only then
            for j, f in enumerate(f for f in faults.faults if isinstance(f, (EncoderFreeze, EncoderDropout))):
                cfg.encoder_start[j], cfg.encoder_end[j] = f.start, end(f)
                cfg.encoder_dropout[j] = int(isinstance(f, EncoderDropout))
                cfg.encoder_joints[j] = sum(1 << (joint - 1) for joint in f.joints)
                cfg.n_encoder_faults = j + 1
            for j, f in enumerate(f for f in faults.faults if isinstance(f, ImuSpike)):
                cfg.imu_start[j], cfg.imu_end[j] = f.start, end(f)
                cfg.imu_omega[3 * j : 3 * j + 3] = [float(w) for w in f.omega]
                cfg.imu_attitude[3 * j : 3 * j + 3] = [float(a) for a in f.attitude]
                cfg.n_imu_faults = j + 1
        cfg.body_points[:] = np.asarray(body_points, float).ravel().tolist()
        cfg.fall_angle = fall_angle
        cfg.h_des_hfa = 0.0 if schedule.h_des is None else float(schedule.h_des)  # OnboardHFAController: None crosses as 0
        cfg.h_des_log = math.nan if schedule.h_des is None else schedule.h_des
        cfg.profile = int(bool(profile))
        self.config = cfg
        handle = self.lib.cl_create(ctypes.byref(cfg))
        if not handle:
            raise LoopUnavailable("cl_create refused the configuration (a CasADi Function's work sizes or the twin's pointers)")
        self._handle = handle
        est = np.array([float(book["stance"]), book["anchor_t"], book["t_last"], *book["anchor_p"], *book["anchor_v"], *book["p"]])
        gust = np.concatenate([np.asarray(disturbances.gust, float), np.asarray(disturbances.wind_velocity, float)])
        self.lib.cl_set_state(handle, state.x.ctypes.data, int(state.patch), est.ctypes.data, gust.ctypes.data)
        last_q, last_qd = book["last_q_meas"], book["last_qd_meas"]
        have = last_q is not None
        q_mem = np.array(last_q if have else np.zeros(3), dtype=float)
        qd_mem = np.array(last_qd if have else np.zeros(3), dtype=float)
        self.lib.cl_set_encoder_memory(handle, int(have), q_mem.ctypes.data, qd_mem.ctypes.data)
        self.status = CompiledLoopStatus()
        self.block = CompiledLoopBlock()
        self._ev_t = np.zeros(EVENT_CAPACITY)
        self._ev_d = np.zeros((EVENT_CAPACITY, _EV_D))
        self._ev_i = np.zeros((EVENT_CAPACITY, _EV_I), dtype=np.int64)
        self.block.ev_t, self.block.ev_d, self.block.ev_i = self._ev_t.ctypes.data, self._ev_d.ctypes.data, self._ev_i.ctypes.data
        self.block.ev_capacity, self.block.ev_reserve = EVENT_CAPACITY, EVENT_RESERVE
        self.handover_s = 0.0  # wall time of the Python side between calls (draws, conversions, events)

    def __del__(self):
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self.lib.cl_destroy(handle)

    # ------------------------------------------------------------------ events

    def _drain_events(self, records: list) -> None:
        """The call's events as `EventRecord`s with the Python resets' info dicts (integrator._fire)."""
        st = self.status
        names = self.event_names
        patches = self.plant.terrain.patches
        for k in range(st.n_events):
            i = self._ev_i[k].tolist()
            d = self._ev_d[k]
            name = names[i[0]]
            if i[0] == 0:  # touchdown
                info = {"patch": patches[i[8]].name, "foot": d[0:3].tolist(), "foot_velocity": d[3:6].tolist()}
                if i[11]:
                    info.update(impulse=d[6:9].tolist(), sliding=bool(i[9]), painleve=bool(i[10]))
                else:
                    info.update(sliding=bool(i[9]))
            elif i[0] == 1:
                info = {}
            elif i[0] == 2:
                info = {"f_c": d[0:3].tolist()}
            elif i[0] == 3:
                info = {"slip_speed": float(d[0])}
            elif i[0] == 4:
                if i[8] == 0:
                    info = {"kind": "burst", "event": names[i[9]], "count": int(i[10]), "window_s": float(d[0])}
                else:
                    info = {"kind": "cascade", "events": int(i[9]), "suppressed": [names[j] for j in i[11 : 11 + i[10]]]}
            else:
                info = {"from_patch": patches[i[8]].name, "to_patch": patches[i[9]].name}
            records.append(EventRecord(float(self._ev_t[k]), name, int(i[1]), int(i[2]), info))
        st.n_events = 0

    def _check_error(self) -> None:
        st = self.status
        if st.error == 0:
            return
        if st.error == 1:
            from hopopt.codegen.onboard import _ERRORS, OnboardError

            raise OnboardError(f"hfa_step failed: {_ERRORS.get(st.hfa_rc, st.hfa_rc)}")
        if st.error == 2:
            bad = list(st.bad_actuation)
            raise ValueError(f"controller returned a non-finite actuation: tau_m={np.array(bad[:3])}, thrusts={np.array(bad[3:])}")
        if st.error == 3:
            raise RuntimeError("compiled loop: the event buffer overflowed within one tick (a Zeno burst the guard did not stop)")
        raise RuntimeError("compiled loop: a CasADi Function returned an error")

    def start(self, records: list) -> None:
        """integrator.start(state, zero input, 0): settle at t = 0 (immediate events, if any)."""
        self.lib.cl_start(self._handle, ctypes.byref(self.block), ctypes.byref(self.status))
        self._check_error()
        self._drain_events(records)

    # ------------------------------------------------------------------ ticks

    def _diagnostic_channels(self, recorder) -> list:
        """The diagnostics' block channels, created in the order DiagnosticsLogger creates them for the twin's dicts."""
        from hopopt.codegen.onboard import _OUTPUT_VECTORS
        from hopopt.hfa.controller import DIAGNOSTIC_KEYS

        channels = []
        for key in DIAGNOSTIC_KEYS:
            name = "phase" if key == "phase" else f"diag_{key}"
            if key == "fault_reason":
                recorder.block.channel(name, (), np.int16)
            elif key in _OUTPUT_VECTORS:
                recorder.block.channel(name, (3,), float)
            else:
                recorder.block.channel(name, (), float)
            channels.append((key, name))
        return channels

    def _write_diagnostics(self, recorder, channels, raw: np.ndarray, rows: slice) -> None:
        """Rows of the block's diagnostics channels from the raw `hfa_outputs_t` records (what `_DiagnosticsReader` reads)."""
        from hopopt.codegen.onboard import FAULT_REASONS

        arrays = recorder.block.arrays
        part = raw[rows]
        for key, name in channels:
            if key == "fault_reason":
                codes = part["fault_code"]
                column = np.empty(len(codes), dtype=np.int16)
                values, first = np.unique(codes, return_index=True)
                for code in values[np.argsort(first)].tolist():  # codes assigned in order of first appearance
                    column[codes == code] = recorder.codes.code(key, FAULT_REASONS.get(int(code), "unknown"))
                arrays[name][rows] = column
            else:
                arrays[name][rows] = part[key]

    def run(self, recorder, records: list, bar, no_wind: bool) -> None:
        """Run every tick (or to the fall / an error), block by block, flushing each full block into the recorder."""
        from hopopt.codegen.onboard import HFAOutputs

        st, blk = self.status, self.block
        capacity = recorder.capacity
        channels = self._diagnostic_channels(recorder)
        raw = np.zeros(capacity, dtype=np.dtype(HFAOutputs))
        self._channels, self._raw = channels, raw
        schedule, period = self.schedule, self.period
        sensing = self.estimator.sensing
        noise_sensors = np.zeros((capacity, 12)) if sensing.kinematic_estimator else None
        noise_latency = np.zeros(capacity) if self.latency.enabled else None
        lognormal = self.clock.timing.tick.model != "fixed"
        noise_compute = np.zeros(capacity) if lognormal else None
        noise_wind = np.zeros((capacity, 3)) if self.has_gusts else None
        address = lambda a: None if a is None else a.ctypes.data  # noqa: E731
        blk.noise_sensors, blk.noise_latency = address(noise_sensors), address(noise_latency)
        blk.noise_compute, blk.noise_wind = address(noise_compute), address(noise_wind)
        blk.hfa_out = raw.ctypes.data
        self.rows_converted = 0
        while st.tick < self.n_ticks and not st.stopped:
            tic = time.perf_counter()
            block = recorder.block.arrays
            for name in ("t", "_x", "_aux", "_est", "_cmd", "_act", "_misc", "contact_mode", "patch", "est_contact"):
                if not block[name].flags.c_contiguous:
                    raise LoopUnavailable(f"block channel {name} is not contiguous")
            blk.t, blk.x, blk.aux, blk.est = (block[n].ctypes.data for n in ("t", "_x", "_aux", "_est"))
            blk.cmd, blk.act, blk.misc = (block[n].ctypes.data for n in ("_cmd", "_act", "_misc"))
            blk.mode, blk.patch, blk.est_contact = (block[n].ctypes.data for n in ("contact_mode", "patch", "est_contact"))
            rows = min(capacity, self.n_ticks - st.tick)
            # Each stream's draws for the block's ticks, in the Python engine's order (one Generator per stream).
            if noise_sensors is not None:
                self.estimator.rng.standard_normal(out=noise_sensors[:rows])
            if noise_latency is not None:
                noise_latency[:rows] = self.latency.rng.standard_normal(rows)
            if noise_compute is not None:
                noise_compute[:rows] = self.clock.tick_normals(rows)
            if noise_wind is not None:
                noise_wind[:rows] = self.disturbances.rng.standard_normal((rows, 3))
            block_times = (recorder.first_tick + np.arange(capacity)) * period
            v_des = np.ascontiguousarray(np.column_stack([np.interp(block_times, schedule.t, schedule.v_x),
                                                          np.interp(block_times, schedule.t, schedule.v_y)]))  # fmt: skip
            blk.v_des = v_des.ctypes.data
            row = 0
            self.rows_converted = 0
            self.handover_s += time.perf_counter() - tic
            while row < rows:
                blk.row0, blk.row1 = row, rows
                self.lib.cl_run(self._handle, ctypes.byref(blk), ctypes.byref(st))
                tic = time.perf_counter()
                self.collect(recorder, records, channels, raw)
                self.handover_s += time.perf_counter() - tic
                self._check_error()
                row = st.row
                if st.stopped:
                    break
            tic = time.perf_counter()
            if row == capacity:
                recorder.flush(row, records, no_wind)
                self.rows_converted = 0
            bar.update(st.tick)
            self.handover_s += time.perf_counter() - tic

    def collect(self, recorder, records: list, channels=None, raw=None) -> None:
        """Hand over what the last call wrote: its events and the diagnostics of its rows (idempotent)."""
        channels = self._channels if channels is None else channels
        raw = self._raw if raw is None else raw
        self._drain_events(records)
        if self.status.row > self.rows_converted:
            self._write_diagnostics(recorder, channels, raw, slice(self.rows_converted, self.status.row))
            self.rows_converted = self.status.row

    def finish(self) -> dict:
        """After the run: the controller's bookkeeping (last time, the first fault's warning); the outcome."""
        st = self.status
        fault_t = st.first_fault_tick * self.period if st.first_fault_tick >= 0 else None
        from hopopt.codegen.onboard import FAULT_REASONS

        self.controller.note_external_ticks(st.hfa_t_last if st.hfa_t_last_valid else None, fault_t,
                                            FAULT_REASONS.get(int(st.first_fault_code), "unknown"))  # fmt: skip
        reason = None
        if st.fell:
            if st.fall_code == 1:
                reason = f"attitude: roll {math.degrees(st.fall_roll):.1f} deg, pitch {math.degrees(st.fall_pitch):.1f} deg"
            elif st.fall_code == 2:
                reason = f"contact: {_FALL_POINTS[st.fall_point]} touched the ground"
            elif st.fall_code == 3:
                reason = "plant: non-finite state"
            else:
                reason = "plant: the foot left the 3-RSR workspace"
        return {
            "ticks_done": int(st.tick), "fell": bool(st.fell), "fall_time": float(st.fall_time) if st.fell else None,
            "fall_reason": reason, "late_ticks": int(st.late_ticks),
            "integrator": {"steps": int(st.n_steps), "root_evaluations": int(st.n_root_evaluations), "zeno": int(st.n_zeno)},
        }  # fmt: skip

    def profile(self) -> dict:
        """Wall time (s) by part over the run (config.profile): plant Functions (steps, kinematics), the integrator
        and resets without them, estimator, hfa_step, the rest of the C++ ticks, the Python hand-over between calls,
        and the C++ total."""
        st = self.status
        plant_outside = st.prof_plant_s - st.prof_plant_advance_s  # plant.check's kinematics
        return {
            "plant_s": st.prof_plant_s, "integrator_s": st.prof_advance_s - st.prof_plant_advance_s,
            "estimator_s": st.prof_estimator_s, "hfa_step_s": st.prof_hfa_s,
            "rest_of_tick_s": st.prof_run_s - st.prof_advance_s - st.prof_estimator_s - st.prof_hfa_s - plant_outside,
            "compiled_total_s": st.prof_run_s, "handover_s": self.handover_s,
        }  # fmt: skip
