"""Export and build of the onboard convex SRB-MPC twin: C of its CasADi Functions, the C++ runtime, a portable folder.

`export_mpc(params, out_dir, settings=None)` writes a folder in the layout of
the HFA export (`hopopt.codegen.export`): it builds with only a C99/C++17
compiler and GNU binutils, no Python (`sh build.sh`, or CMakeLists.txt):

* `mpc_generated.c/.h`: `ca.CodeGenerator` C of every Function the Python
  `ConvexMPCController` step evaluates (`MPC_FUNCTION_NAMES`): the HFA
  planner's and phase machine's (leg state, foot target, flight joint PD,
  vertical law, phase transition), the schedule's `mpc_stance_template`, the
  leg Jacobians at the predicted feet of each horizon layout and the
  condensed QP data `mpc_qp_data_stance` / `mpc_qp_data_flight`
  (`hopopt.mpc.condensed`; the QP is the *condensed* one, states
  eliminated, dense: the formulation the Python MPC solves, so that the two
  run the same ProxSuite iterations);
  The one edit to CasADi's output: the loops of its dense product helper
  are interchanged (`interchange_dense_products`: the same IEEE operations
  in the same order for every output entry, so bit for bit CasADi's
  results, in a form the compiler vectorizes; compiled with
  `-ftree-vectorize`, which never reassociates floating-point sums);
* `mpc_config.h`: the settings (`configs/mpc.toml`) and parameters the glue
  needs, each float written with `repr` (the C double is the Python double);
* the runtime `mpc_runtime.hpp/.cpp` (glue, schedule, plan, ProxSuite QPs),
  the allocation arena `hfa_arena.h/.cpp` (shared with the HFA twin) and the
  replay driver `mpc_replay.cpp`;
* `build.sh`, `CMakeLists.txt`, `cmake/aarch64-linux-gnu.cmake`,
  `third_party/` (ProxSuite and Eigen headers with their licenses,
  `hopopt.codegen.vendor`), `README.md`, `mpc_manifest.json`.

The library is `libmpc_onboard.so`; its symbols are only the `mpc_*` C API
(the generated Functions and the arena are hidden), so it loads beside the
HFA library. The build has the HFA build's flags (`-O2 -ffp-contract=off`,
the objcopy step that points the runtime object's allocation calls at the
arena); `build_mpc(out_dir)` runs the folder's build.sh.

The fingerprint is the SHA-256 of the generated code, the constants, the
runtime sources and the build files; `OnboardMPCController` refuses a library
whose fingerprint is not the one its parameters and settings produce.

Supported settings: every field of `configs/mpc.toml` the convex MPC reads,
except `convex.warm_start = "shifted_plan"` (the previous plan's inputs as a
primal guess) and `loop.plan_foot_placement = true` (rejected by the Python
controller too): `export_mpc` raises ValueError for them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from hopopt.codegen.build import BuildError
from hopopt.codegen.bundle import REDIRECTED_SYMBOLS, WRAPPED_ALLOCATORS, render_toolchain
from hopopt.codegen.vendor import THIRD_PARTY, collect_headers, write_third_party
from hopopt.fileio import write_text_atomically
from hopopt.hfa.fsm import PhaseMachine
from hopopt.hfa.planner import HFAPlanner
from hopopt.models.rotors import Rotors
from hopopt.models.srb import SRBModel
from hopopt.mpc.condensed import layout_of, qp_data_function
from hopopt.mpc.problem import friction_polygon, leg_jacobians_function
from hopopt.mpc.schedule import build_template_function
from hopopt.mpc.settings import MPCSettings, load_settings, settings_to_dict
from hopopt.params import Params

__all__ = [
    "MPC_FUNCTION_NAMES",
    "MPC_GENERATED_NAME",
    "MPC_CONFIG_NAME",
    "MPC_LIBRARY_NAME",
    "MPC_REPLAY_NAME",
    "MPC_RUNTIME_SOURCES",
    "MPCExportResult",
    "MPCBuildResult",
    "MPCBuildError",
    "mpc_functions",
    "render_mpc_sources",
    "mpc_fingerprint",
    "export_mpc",
    "build_mpc",
    "check_supported",
    "codegen_mpc_main",
    "interchange_dense_products",
]

MPC_GENERATED_NAME = "mpc_generated"
MPC_CONFIG_NAME = "mpc_config.h"
MPC_MANIFEST_NAME = "mpc_manifest.json"
MPC_LIBRARY_NAME = "libmpc_onboard.so"
MPC_REPLAY_NAME = "mpc_replay"
MPC_RUNTIME_SOURCES: tuple[str, ...] = ("mpc_runtime.hpp", "mpc_runtime.cpp", "hfa_arena.h", "hfa_arena.cpp", "mpc_replay.cpp", "replay_support.hpp")
MPC_FUNCTION_NAMES: tuple[str, ...] = (
    "hfa_phase_transition",
    "hfa_leg_state",
    "hfa_foot_target",
    "hfa_flight_joint_pd",
    "hfa_vertical_force",
    "mpc_stance_template",
    "mpc_leg_jacobians_stance",
    "mpc_leg_jacobians_flight",
    "mpc_qp_data_stance",
    "mpc_qp_data_flight",
)
ARENA_BYTES = 8 * 1024 * 1024  # MPC_ARENA_BYTES: ProxSuite's temporaries of the 114-variable QP (high water in the tests: see README)
PROXSUITE_INCLUDE = "third_party/proxsuite/include"
EIGEN_INCLUDE = "third_party/eigen/include"
BUILD_SCRIPT_NAME = "build.sh"
CMAKE_NAME = "CMakeLists.txt"
TOOLCHAIN_NAME = "cmake/aarch64-linux-gnu.cmake"
README_NAME = "README.md"


class MPCBuildError(BuildError):
    """A build step of the MPC folder failed; the message holds the step and the compiler's output."""


@dataclass(frozen=True)
class MPCExportResult:
    out_dir: Path
    files: tuple[Path, ...]
    functions: tuple[str, ...]
    fingerprint: str
    third_party: tuple[Path, ...] = ()
    n_bytes: int = 0
    proxsuite_version: str = ""
    eigen_version: str = ""


@dataclass(frozen=True)
class MPCBuildResult:
    out_dir: Path
    library: Path
    replay: Path | None
    commands: tuple[str, ...]
    elapsed_s: float


def check_arguments(params, settings) -> tuple[Params, MPCSettings]:
    """(params, settings) checked for an MPC export or twin: types, the packaged settings for None, `check_supported`."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    settings = load_settings() if settings is None else settings
    if not isinstance(settings, MPCSettings):
        raise TypeError(f"settings must be MPCSettings (got {type(settings).__name__})")
    check_supported(settings)
    return params, settings


def check_supported(settings: MPCSettings) -> None:
    """ValueError for the settings the onboard twin does not implement (module docstring)."""
    if settings.convex.warm_start == "shifted_plan":
        raise ValueError(
            "convex.warm_start = 'shifted_plan' is not implemented by the onboard MPC twin; "
            "use 'previous_result' (the default) or 'none'"
        )
    if settings.loop.plan_foot_placement:
        raise ValueError("loop.plan_foot_placement: the MPC baselines do not plan foot placement; set it to false")


# CasADi's dense product z += x y (casadi_mtimes_dense, non-transposed) runs its inner loop over k:
# one accumulator per output element, a chain of dependent adds the compiler cannot vectorize
# without reassociating. The interchange below runs the same loop with k outside and the output
# rows inside: every z[j + i nrow_x] still receives x[j + k nrow_x] * y[k + i ncol_x] for k = 0, 1,
# ... in that order, one IEEE multiply and one add each (-ffp-contract=off), so the results are
# bit for bit CasADi's (tests/test_codegen_mpc.py: equal to the CasADi VM), but the inner loop is an
# axpy over contiguous rows that -ftree-vectorize turns into SIMD adds and multiplies (about 10 %
# of a solve here). The transposed branch keeps CasADi's order with a register accumulator.
_CASADI_MTIMES_DENSE = """void casadi_mtimes_dense(const casadi_real* x, casadi_int nrow_x, casadi_int ncol_x,
    const casadi_real* y, casadi_int ncol_y, casadi_real* z, casadi_int tr) {
  casadi_int i, j, k;
  if (tr) {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<ncol_x; ++j) {
        for (k=0; k<nrow_x; ++k) {
          z[j + i*ncol_x] += x[k + j*nrow_x] * y[k + i*nrow_x];
        }
      }
    }
  } else {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<nrow_x; ++j) {
        for (k=0; k<ncol_x; ++k) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }
  }
}
"""
_INTERCHANGED_MTIMES_DENSE = """void casadi_mtimes_dense(const casadi_real* x, casadi_int nrow_x, casadi_int ncol_x,
    const casadi_real* y, casadi_int ncol_y, casadi_real* z, casadi_int tr) {
  /* hopopt.codegen.mpc_export: CasADi's loops interchanged, the same operations in the same order per z entry */
  casadi_int i, j, k;
  if (tr) {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<ncol_x; ++j) {
        casadi_real acc = z[j + i*ncol_x];
        for (k=0; k<nrow_x; ++k) acc += x[k + j*nrow_x] * y[k + i*nrow_x];
        z[j + i*ncol_x] = acc;
      }
    }
  } else {
    for (i=0; i<ncol_y; ++i) {
      casadi_real* zi = z + i*nrow_x;
      for (k=0; k<ncol_x; ++k) {
        const casadi_real yk = y[k + i*ncol_x];
        const casadi_real* xk = x + k*nrow_x;
        for (j=0; j<nrow_x; ++j) zi[j] += xk[j] * yk;
      }
    }
  }
}
"""


def interchange_dense_products(code: str) -> str:
    """The generated C with CasADi's `casadi_mtimes_dense` loops interchanged (see above); unchanged if CasADi's text differs."""
    return code.replace(_CASADI_MTIMES_DENSE, _INTERCHANGED_MTIMES_DENSE) if code.count(_CASADI_MTIMES_DENSE) == 1 else code


def _renamed(function: ca.Function, name: str) -> ca.Function:
    """The same SX expressions under another name (two horizons' leg Jacobians in one generated file)."""
    args = function.sx_in()
    return ca.Function(name, args, function.call(args), function.name_in(), function.name_out())


def _layouts(settings: MPCSettings) -> dict[int, list[bool]]:
    n_s, n_f = settings.schedule.stance_steps, settings.schedule.flight_steps
    return {1: [True] * n_s + [False] * n_f + [True] * n_s, 0: [False] * n_f + [True] * n_s + [False] * n_f}


def mpc_functions(params: Params, settings: MPCSettings | None = None) -> dict[str, ca.Function]:
    """The SX / MX Functions the Python convex MPC evaluates, by exported name (built as the controller builds them)."""
    params, settings = check_arguments(params, settings)
    planner = HFAPlanner(params)
    functions = {name: planner.functions[name] for name in MPC_FUNCTION_NAMES[1:5]}
    functions["hfa_phase_transition"] = PhaseMachine(params).functions["hfa_phase_transition"]
    functions["mpc_stance_template"] = build_template_function(params, settings.schedule)
    model = SRBModel(params, propeller_drag=False)
    limits = params.robot.limits
    exact = settings.convex.discretization == "exact"
    for phase, stance in _layouts(settings).items():
        tag = "stance" if phase == 1 else "flight"
        functions[f"mpc_leg_jacobians_{tag}"] = _renamed(leg_jacobians_function(planner.leg, len(stance)), f"mpc_leg_jacobians_{tag}")
        functions[f"mpc_qp_data_{tag}"] = qp_data_function(
            model, stance, settings.constraints.friction_polygon_sides, 3.0 * limits.t_max > limits.T_max, params.robot.weight, exact
        )
    return {name: functions[name] for name in MPC_FUNCTION_NAMES}


def _c_double(value: float) -> str:
    value = float(value)
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    if not math.isfinite(value):
        raise ValueError(f"cannot write the constant {value!r} to C")
    text = repr(value)
    return text if any(c in text for c in ".eE") else text + ".0"


def _c_array(values) -> str:
    return "{" + ", ".join(_c_double(v) for v in np.asarray(values, dtype=float).ravel()) + "}"


def _c_ints(values) -> str:
    return "{" + ", ".join(str(int(v)) for v in values) + "}"


def _config_body(params: Params, settings: MPCSettings) -> str:
    limits = params.robot.limits
    sch, w, c, cv, loop = settings.schedule, settings.weights, settings.constraints, settings.convex, settings.loop
    thrust_ref = limits.T_base if sch.thrust_in_template else 0.0
    g_eff = params.robot.gravity - thrust_ref / params.robot.mass  # SchedulePredictor.g_eff
    mu = c.mu if c.mu > 0 else limits.mu
    layouts = _layouts(settings)
    sizes = {}
    for phase, stance in layouts.items():
        n = layout_of(stance)["n"]
        n_in = sum(stance) * (c.friction_polygon_sides + 3) + (len(stance) if 3.0 * limits.t_max > limits.T_max else 0)
        sizes[phase] = (n, n_in)
    lines = [
        "/* Constants of one parameter set and MPC settings for the onboard MPC runtime; written by hopopt.codegen.mpc_export. */",
        "#ifndef HOPOPT_MPC_CONFIG_H",
        "#define HOPOPT_MPC_CONFIG_H",
        "#include <math.h>",
        f"/* parameter file: {Path(params.source_path).name}; settings: {Path(settings.source_path).name} */",
        f"#define MPC_RATE_HZ {_c_double(loop.rate_hz)}",
        f"#define MPC_SOLVE_PERIOD {_c_double(1.0 / loop.solve_rate_hz)}  /* s, 1 / loop.solve_rate_hz */",
        f"#define MPC_SOLVE_ON_PHASE_CHANGE {int(loop.solve_on_phase_change)}",
        f"#define MPC_SOLVE_DEADLINE_S {_c_double(1e-3 * loop.solve_deadline_ms)}",
        f"#define MPC_INITIAL_GROUND_HEIGHT {_c_double(loop.initial_ground_height)}",
        f"#define MPC_L0 {_c_double(params.robot.l0)}",
        f"#define MPC_DELTA_TD {_c_double(params.hfa.delta_td)}",
        f"#define MPC_H_DES_DEFAULT {_c_double(params.hfa.h_des)}",
        f"#define MPC_T_BASE_PER_ROTOR {_c_double(limits.T_base / 3.0)}",
        f"#define MPC_T_MAX_ROTOR {_c_double(limits.t_max)}",
        f"#define MPC_TAU_MAX {_c_double(limits.tau_max)}",
        f"#define MPC_THRUST_REF {_c_double(thrust_ref)}  /* N, collective thrust of the stance template */",
        f"#define MPC_G_EFF {_c_double(g_eff)}  /* m/s^2, ballistic flights under the reference thrust */",
        f"#define MPC_TEMPLATE_DT {_c_double(sch.template_dt)}",
        f"#define MPC_TEMPLATE_STEPS {int(sch.template_steps)}",
        f"#define MPC_MIN_PHASE_DURATION {_c_double(sch.min_phase_duration)}",
        f"#define MPC_MAX_FLIGHT_DURATION {_c_double(sch.max_flight_duration)}",
        f"#define MPC_SPLIT_FLIGHT_AT_APEX {int(sch.split_flight_at_apex)}",
        f"#define MPC_STANCE_STEPS {int(sch.stance_steps)}",
        f"#define MPC_FLIGHT_STEPS {int(sch.flight_steps)}",
        f"#define MPC_N_STANCE_LAYOUT {len(layouts[1])}",
        f"#define MPC_N_FLIGHT_LAYOUT {len(layouts[0])}",
        f"#define MPC_N_MAX {max(len(layouts[0]), len(layouts[1]))}",
        f"#define MPC_STANCE_LAYOUT {_c_ints(layouts[1])}",
        f"#define MPC_FLIGHT_LAYOUT {_c_ints(layouts[0])}",
        f"#define MPC_NVAR_STANCE {sizes[1][0]}",
        f"#define MPC_NIN_STANCE {sizes[1][1]}",
        f"#define MPC_NVAR_FLIGHT {sizes[0][0]}",
        f"#define MPC_NIN_FLIGHT {sizes[0][1]}",
        f"#define MPC_W_HEIGHT {_c_double(w.height)}",
        f"#define MPC_W_VELOCITY {_c_double(w.velocity)}",
        f"#define MPC_W_VERTICAL_VELOCITY {_c_double(w.vertical_velocity)}",
        f"#define MPC_W_ATTITUDE {_c_double(w.attitude)}",
        f"#define MPC_W_ANGULAR_VELOCITY {_c_double(w.angular_velocity)}",
        f"#define MPC_W_YAW_RATE {_c_double(w.yaw_rate)}",
        f"#define MPC_W_APEX_HEIGHT {_c_double(w.apex_height)}",
        f"#define MPC_W_LIFTOFF_HEIGHT {_c_double(w.liftoff_height)}",
        f"#define MPC_W_TERMINAL_FACTOR {_c_double(w.terminal_factor)}",
        f"#define MPC_INPUT_WEIGHTS {_c_array([w.force_horizontal, w.force_horizontal, w.force_vertical, w.thrust, w.thrust, w.thrust])}",
        f"#define MPC_N_SIDES {int(c.friction_polygon_sides)}",
        f"#define MPC_FRICTION_ROWS {_c_array(friction_polygon(c.friction_polygon_sides, mu))}  /* row-major (sides x 3) */",
        f"#define MPC_F_Z_MIN {_c_double(c.f_z_min)}",
        f"#define MPC_F_Z_CAP {_c_double(50.0 * params.robot.weight)}",
        f"#define MPC_THRUST_MIN {_c_double(c.thrust_min)}",
        f"#define MPC_TAU_BOUND {_c_double(c.torque_margin * limits.tau_max)}",
        f"#define MPC_THRUST_SUM_MAX {_c_double(limits.T_max)}",
        f"#define MPC_FORCE_SCALE {_c_double(params.robot.weight)}  /* N, contact forces in the QP in units of m g */",
        f"#define MPC_MOMENT_MAP_BODY {_c_array(Rotors(params).moment_map_body)}  /* row-major */",
        f"#define MPC_EPS_ABS {_c_double(cv.eps_abs)}",
        f"#define MPC_EPS_REL {_c_double(cv.eps_rel)}",
        f"#define MPC_MAX_ITER {int(cv.max_iter)}",
        f"#define MPC_WARM_START {int(cv.warm_start == 'previous_result')}  /* 1 previous_result, 0 none */",
        f"#define MPC_UPDATE_PRECONDITIONER {int(cv.update_preconditioner)}",
        "#ifndef MPC_ARENA_BYTES",
        f"#define MPC_ARENA_BYTES ({ARENA_BYTES})",
        "#endif",
    ]
    return "\n".join(lines) + "\n"


def _runtime_text(name: str) -> str:
    return (resources.files("hopopt.codegen") / "runtime" / name).read_text(encoding="utf-8")


# ---------------------------------------------------------------------------
# Build description (one list of steps, written as build.sh and CMakeLists.txt)
# ---------------------------------------------------------------------------

_OPT = ("-O2", "-ffp-contract=off")
_REDEFINE = tuple(arg for old, new in REDIRECTED_SYMBOLS for arg in ("--redefine-sym", f"{old}={new}"))
_WRAP = "-Wl," + ",".join(f"--wrap={name}" for name in WRAPPED_ALLOCATORS)
_OBJECTS = ("mpc_runtime.o", "hfa_arena.o", f"{MPC_GENERATED_NAME}.o")
# (label, words, replay-only, product); $CC / $CXX / $OBJCOPY / $MPC_ARCH_FLAGS as in build.sh
_STEPS: tuple[tuple[str, tuple[str, ...], bool, str | None], ...] = (
    (
        f"compiling {MPC_GENERATED_NAME}.c (CasADi C code of the MPC Functions, 10-40 s)",
        ("$CC", "-std=c99", *_OPT, "-ftree-vectorize", "-fPIC", "$MPC_ARCH_FLAGS", "-fvisibility=hidden", "-DCASADI_SYMBOL_EXPORT=",
         "-c", f"{MPC_GENERATED_NAME}.c", "-o", f"{MPC_GENERATED_NAME}.o"),
        False, None,
    ),
    (
        "compiling mpc_runtime.cpp (glue and ProxSuite QPs: the slow step, 20-60 s)",
        ("$CXX", "-std=c++17", *_OPT, "-fPIC", "$MPC_ARCH_FLAGS", "-DNDEBUG", "-fvisibility=hidden", "-fvisibility-inlines-hidden",
         "-DCASADI_SYMBOL_EXPORT=", "-I.", "-isystem", PROXSUITE_INCLUDE, "-isystem", EIGEN_INCLUDE,
         "-c", "mpc_runtime.cpp", "-o", "mpc_runtime_raw.o"),
        False, None,
    ),
    ("redirecting the allocation calls of mpc_runtime.o to the arena (objcopy)", ("$OBJCOPY", *_REDEFINE, "mpc_runtime_raw.o", "mpc_runtime.o"), False, None),
    (
        "compiling hfa_arena.cpp (the allocation arena)",
        ("$CXX", "-std=c++17", *_OPT, "-fPIC", "$MPC_ARCH_FLAGS", "-fvisibility=hidden", "-I.", "-c", "hfa_arena.cpp", "-o", "hfa_arena.o"),
        False, None,
    ),
    (f"linking {MPC_LIBRARY_NAME}", ("$CXX", "-shared", "-o", f"{MPC_LIBRARY_NAME}.part", *_OBJECTS, "-lm"), False, MPC_LIBRARY_NAME),
    ("compiling mpc_replay.cpp (the replay test driver)", ("$CXX", "-std=c++17", "-O2", "$MPC_ARCH_FLAGS", "-I.", "-c", "mpc_replay.cpp", "-o", "mpc_replay.o"), True, None),
    (f"linking {MPC_REPLAY_NAME}", ("$CXX", "-o", f"{MPC_REPLAY_NAME}.part", "mpc_replay.o", *_OBJECTS, "-lm", _WRAP), True, MPC_REPLAY_NAME),
)  # fmt: skip
_OUTPUTS = (f"{MPC_GENERATED_NAME}.o", "mpc_runtime_raw.o", "mpc_runtime.o", "hfa_arena.o", "mpc_replay.o", MPC_LIBRARY_NAME,
            MPC_REPLAY_NAME, f"{MPC_LIBRARY_NAME}.part", f"{MPC_REPLAY_NAME}.part")  # fmt: skip
_VARIABLES = ("$CC", "$CXX", "$OBJCOPY", "$MPC_ARCH_FLAGS")


def _shell(words) -> str:
    return " ".join(w if w in _VARIABLES else shlex.quote(w) for w in words)


def render_build_script() -> str:
    """`build.sh` of the MPC folder: POSIX sh, relative paths, one progress line per step."""
    n_lib = sum(not replay for _, _, replay, _ in _STEPS)
    lines = [
        "#!/bin/sh",
        "# Build the onboard convex MPC in this folder (written by `hopopt codegen --controller mpc`; see README.md).",
        "# Needs a C99 and a C++17 compiler and GNU binutils (objcopy); no Python. Paths are relative to this folder.",
        "#   sh build.sh          libmpc_onboard.so and the mpc_replay test driver",
        "#   sh build.sh clean    remove what the build wrote",
        "# Environment (optional): CROSS_COMPILE, CC, CXX, OBJCOPY; MPC_ARCH_FLAGS (e.g. -march=native: faster,",
        "# not portable; CFLAGS/CXXFLAGS are ignored on purpose: -ffp-contract=off is part of the match with Python);",
        "# MPC_REPLAY=0 builds the library only.",
        "set -eu",
        'cd "$(dirname "$0")"',
        'if [ "${1:-}" = clean ]; then',
        f"  rm -f {' '.join(_OUTPUTS)}",
        "  exit 0",
        "fi",
        'CROSS_COMPILE="${CROSS_COMPILE:-}"',
        'CC="${CC:-${CROSS_COMPILE}gcc}"',
        'CXX="${CXX:-${CROSS_COMPILE}g++}"',
        'OBJCOPY="${OBJCOPY:-${CROSS_COMPILE}objcopy}"',
        'MPC_ARCH_FLAGS="${MPC_ARCH_FLAGS:-}"',
        'MPC_REPLAY="${MPC_REPLAY:-1}"',
        'case "$MPC_REPLAY" in',
        f"  0) total={n_lib} ;;",
        f"  1) total={len(_STEPS)} ;;",
        '  *) echo "build.sh: MPC_REPLAY must be 0 or 1 (got $MPC_REPLAY)" >&2; exit 2 ;;',
        "esac",
        "n=0",
        'step() { n=$((n + 1)); echo "build.sh: [$n/$total] $* ..."; }',
    ]
    for label, words, replay, product in _STEPS:
        body = f"step {shlex.quote(label)}\n{_shell(words)}"
        if product:
            body += f"\nmv -f {product}.part {product}"
        if replay:
            body = 'if [ "$MPC_REPLAY" = 1 ]; then\n' + "\n".join("  " + line for line in body.split("\n")) + "\nfi"
        lines.append(body)
    lines.append(f'echo "build.sh: built {MPC_LIBRARY_NAME}"')
    return "\n".join(lines) + "\n"


def render_cmakelists() -> str:
    """`CMakeLists.txt` with the flags of build.sh (CMake >= 3.13)."""
    symbols = "\n".join(f"    --redefine-sym {old}={new}" for old, new in REDIRECTED_SYMBOLS)
    return f"""\
# Build the onboard convex MPC in this folder (the flags of build.sh; see README.md).
#   cmake -S . -B build && cmake --build build
#   cross: cmake -S . -B build-aarch64 -DCMAKE_TOOLCHAIN_FILE={TOOLCHAIN_NAME} && cmake --build build-aarch64
# Leave CMAKE_BUILD_TYPE empty: -ffp-contract=off is part of the match with the Python controller.
cmake_minimum_required(VERSION 3.13)
project(mpc_onboard LANGUAGES C CXX)
option(MPC_REPLAY "also build the mpc_replay test driver" ON)
set(MPC_ARCH_FLAGS "" CACHE STRING "extra flags for every compile, e.g. -march=native")
separate_arguments(MPC_ARCH_LIST UNIX_COMMAND "${{MPC_ARCH_FLAGS}}")
if(NOT CMAKE_OBJCOPY)
  message(FATAL_ERROR "objcopy not found: pass -DCMAKE_OBJCOPY=<the target's objcopy>")
endif()
set(MPC_OPTIMIZE {' '.join(_OPT)} ${{MPC_ARCH_LIST}})
add_library(mpc_generated OBJECT {MPC_GENERATED_NAME}.c)
target_compile_options(mpc_generated PRIVATE -std=c99 ${{MPC_OPTIMIZE}} -ftree-vectorize -fvisibility=hidden -DCASADI_SYMBOL_EXPORT=)
set_target_properties(mpc_generated PROPERTIES POSITION_INDEPENDENT_CODE ON)
add_library(mpc_runtime_raw OBJECT mpc_runtime.cpp)
target_compile_options(mpc_runtime_raw PRIVATE -std=c++17 ${{MPC_OPTIMIZE}} -DNDEBUG -fvisibility=hidden -fvisibility-inlines-hidden -DCASADI_SYMBOL_EXPORT=)
target_include_directories(mpc_runtime_raw PRIVATE ${{CMAKE_CURRENT_SOURCE_DIR}})
target_include_directories(mpc_runtime_raw SYSTEM PRIVATE
  ${{CMAKE_CURRENT_SOURCE_DIR}}/{PROXSUITE_INCLUDE} ${{CMAKE_CURRENT_SOURCE_DIR}}/{EIGEN_INCLUDE})
set_target_properties(mpc_runtime_raw PROPERTIES POSITION_INDEPENDENT_CODE ON)
add_library(mpc_arena OBJECT hfa_arena.cpp)
target_compile_options(mpc_arena PRIVATE -std=c++17 ${{MPC_OPTIMIZE}} -fvisibility=hidden)
target_include_directories(mpc_arena PRIVATE ${{CMAKE_CURRENT_SOURCE_DIR}})
set_target_properties(mpc_arena PROPERTIES POSITION_INDEPENDENT_CODE ON)
set(MPC_RUNTIME_OBJECT ${{CMAKE_CURRENT_BINARY_DIR}}/mpc_runtime.o)
add_custom_command(OUTPUT ${{MPC_RUNTIME_OBJECT}}
  COMMAND ${{CMAKE_OBJCOPY}}
{symbols}
    $<TARGET_OBJECTS:mpc_runtime_raw> ${{MPC_RUNTIME_OBJECT}}
  DEPENDS mpc_runtime_raw $<TARGET_OBJECTS:mpc_runtime_raw>
  COMMENT "redirecting the allocation calls of mpc_runtime.o to the arena (objcopy)"
  VERBATIM)
add_custom_target(mpc_runtime_object DEPENDS ${{MPC_RUNTIME_OBJECT}})
set_source_files_properties(${{MPC_RUNTIME_OBJECT}} PROPERTIES EXTERNAL_OBJECT TRUE GENERATED TRUE)
set(MPC_OBJECTS ${{MPC_RUNTIME_OBJECT}} $<TARGET_OBJECTS:mpc_arena> $<TARGET_OBJECTS:mpc_generated>)
add_library(mpc_onboard SHARED ${{MPC_OBJECTS}})
set_target_properties(mpc_onboard PROPERTIES LINKER_LANGUAGE CXX)
target_link_libraries(mpc_onboard PRIVATE m)
add_dependencies(mpc_onboard mpc_runtime_object)
if(MPC_REPLAY)
  add_executable({MPC_REPLAY_NAME} mpc_replay.cpp ${{MPC_OBJECTS}})
  target_compile_options({MPC_REPLAY_NAME} PRIVATE -std=c++17 -O2 ${{MPC_ARCH_LIST}})
  target_include_directories({MPC_REPLAY_NAME} PRIVATE ${{CMAKE_CURRENT_SOURCE_DIR}})
  target_link_libraries({MPC_REPLAY_NAME} PRIVATE m)
  target_link_options({MPC_REPLAY_NAME} PRIVATE "{_WRAP}")
  add_dependencies({MPC_REPLAY_NAME} mpc_runtime_object)
endif()
"""


def build_commands(tools: dict[str, str] | None = None, arch: str = "", with_replay: bool = True) -> tuple[str, ...]:
    """The commands build.sh runs, with the tools resolved (default gcc / g++ / objcopy)."""
    tools = {"$CC": "gcc", "$CXX": "g++", "$OBJCOPY": "objcopy", **(tools or {})}
    out = []
    for _, words, replay, product in _STEPS:
        if replay and not with_replay:
            continue
        resolved = []
        for word in words:
            if word == "$MPC_ARCH_FLAGS":
                resolved += shlex.split(arch)
            elif word in tools:
                resolved += shlex.split(tools[word])
            else:
                resolved.append(word)
        out.append(shlex.join(resolved))
        if product:
            out.append(f"mv -f {product}.part {product}")
    return tuple(out)


def _readme(params: Params, settings: MPCSettings, fingerprint: str, versions: tuple[str, str]) -> str:
    n_s, n_f = settings.horizon_steps(1), settings.horizon_steps(0)
    return f"""# Onboard convex SRB-MPC (written by `hopopt codegen --controller mpc`)

The convex SRB-MPC baseline of hopopt (`hopopt.mpc.convex.ConvexMPCController`) as a C API,
one `mpc_step` per {1e3 / settings.loop.rate_hz:g} ms tick: phase machine, predicted contact schedule,
reference, condensed QP (states eliminated; {layout_of(_layouts(settings)[1])['n']} variables for the horizon of
{n_s} intervals starting in stance, {layout_of(_layouts(settings)[0])['n']} for the {n_f} starting in flight), ProxSuite
{versions[0]} dense solve with box constraints and warm starts, the plan held between solves, the deadline
and fallback policy. Parameters: `{Path(params.source_path).name}`; settings: `{Path(settings.source_path).name}`
(baked into `mpc_config.h`). Fingerprint `{fingerprint}`.

The API, its inputs and outputs (SI units, frames, return codes, real-time properties) are documented
at the top of `mpc_runtime.hpp`.

## Build (no Python)

    sh build.sh                      # libmpc_onboard.so and mpc_replay
    cmake -S . -B build && cmake --build build
    CROSS_COMPILE=aarch64-linux-gnu- sh build.sh      # cross

The commands of build.sh:

    {chr(10).join('    ' + c for c in build_commands()).strip()}

`-ffp-contract=off` keeps the compiler from fusing multiply-adds, so the generated code computes what
CasADi's own evaluator (the Python controller) computes. ProxSuite and Eigen {versions[1]} headers are in
`third_party/` with their licenses.

## Replay driver

    ./mpc_replay INPUTS OUTPUTS [--repeat R]

INPUTS are raw `mpc_inputs_t` records (native layout: 29 doubles, 232 bytes each), OUTPUTS the raw
`mpc_outputs_t` records it writes (`-` for none). A record whose t is below the previous one
starts a new run (mpc_reset with it first). It prints `steps=... solves=... init_allocations=...
step_allocations=... median_us=... p99_us=... solve_median_us=... arena_high_water_bytes=...`:
`step_allocations` counts the calls to malloc, calloc, realloc, aligned_alloc, posix_memalign,
memalign and operator new made inside mpc_reset / mpc_step (0: no heap use after mpc_init).
"""


@dataclass(frozen=True)
class _Rendered:
    files: dict[str, str]
    fingerprint: str


def render_mpc_sources(params: Params, settings: MPCSettings | None = None) -> _Rendered:
    """Every exported file but the README and the copied headers, as text, with the fingerprint."""
    params, settings = check_arguments(params, settings)
    functions = mpc_functions(params, settings)
    generator = ca.CodeGenerator(f"{MPC_GENERATED_NAME}.c", {"with_header": True})
    for name in MPC_FUNCTION_NAMES:
        generator.add(functions[name])
    with tempfile.TemporaryDirectory(prefix="hopopt_mpc_codegen_") as tmp:
        generator.generate(tmp + "/")
        generated_c = interchange_dense_products((Path(tmp) / f"{MPC_GENERATED_NAME}.c").read_text(encoding="utf-8"))
        generated_h = (Path(tmp) / f"{MPC_GENERATED_NAME}.h").read_text(encoding="utf-8")
    body = _config_body(params, settings)
    runtime = {name: _runtime_text(name) for name in MPC_RUNTIME_SOURCES}
    build = {BUILD_SCRIPT_NAME: render_build_script(), CMAKE_NAME: render_cmakelists()}
    digest = hashlib.sha256()
    for text in (generated_c, generated_h, body, *runtime.values(), *build.values()):
        digest.update(text.encode("utf-8"))
        digest.update(b"\0")
    fp = digest.hexdigest()
    config = body.replace("#define HOPOPT_MPC_CONFIG_H\n", f'#define HOPOPT_MPC_CONFIG_H\n#define MPC_FINGERPRINT "{fp}"\n', 1)
    config += "#endif /* HOPOPT_MPC_CONFIG_H */\n"
    files = {
        f"{MPC_GENERATED_NAME}.c": generated_c,
        f"{MPC_GENERATED_NAME}.h": generated_h,
        MPC_CONFIG_NAME: config,
        **runtime,
        **build,
        TOOLCHAIN_NAME: render_toolchain(),
    }
    return _Rendered(files=files, fingerprint=fp)


def mpc_fingerprint(params: Params, settings: MPCSettings | None = None) -> str:
    """Fingerprint of what `export_mpc(params, ..., settings)` would write (nothing written)."""
    return render_mpc_sources(params, settings).fingerprint


def _say(verbose: bool):
    return (lambda line: print(line, flush=True)) if verbose else (lambda line: None)


def export_mpc(params: Params, out_dir, settings: MPCSettings | None = None, *, verbose: bool = False) -> MPCExportResult:
    """Write the self-contained onboard MPC folder into `out_dir` (created if needed; module docstring)."""
    params, settings = check_arguments(params, settings)
    if not isinstance(verbose, bool):
        raise TypeError(f"verbose must be a bool (got {type(verbose).__name__})")
    if not isinstance(out_dir, (str, Path)):
        raise TypeError(f"out_dir must be a path (got {type(out_dir).__name__})")
    say = _say(verbose)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {str(out)!r} exists and is not a folder")
    tp = out / THIRD_PARTY
    if tp.is_symlink() or (tp.exists() and not tp.is_dir()):
        raise ValueError(f"{tp} exists and is not a folder; remove it to export here")
    say(f"generating the C code of the {len(MPC_FUNCTION_NAMES)} CasADi Functions of the convex MPC ...")
    rendered = render_mpc_sources(params, settings)
    say("finding the ProxSuite and Eigen headers the runtime includes ...")
    vendored = collect_headers({name: rendered.files[name] for name in MPC_RUNTIME_SOURCES})
    out.mkdir(parents=True, exist_ok=True)
    texts = {**rendered.files, README_NAME: _readme(params, settings, rendered.fingerprint, (vendored.proxsuite_version, vendored.eigen_version))}
    say(f"writing the sources, build.sh, CMakeLists.txt and README.md to {out} ...")
    written = [write_text_atomically(out / name, text) for name, text in texts.items()]
    say(f"copying {len(vendored.headers)} headers (ProxSuite {vendored.proxsuite_version}, Eigen {vendored.eigen_version}) into {tp} ...")
    third_party = write_third_party(out, vendored)
    manifest = {
        "fingerprint": rendered.fingerprint,
        "functions": list(MPC_FUNCTION_NAMES),
        "parameter_file": Path(params.source_path).name,
        "settings": settings_to_dict(settings),
        "casadi_version": ca.__version__,
        "proxsuite_version": vendored.proxsuite_version,
        "eigen_version": vendored.eigen_version,
        "files": sorted(texts),
    }
    written.append(write_text_atomically(out / MPC_MANIFEST_NAME, json.dumps(manifest, indent=2, default=str) + "\n"))
    n_bytes = sum(path.stat().st_size for path in (*written, *third_party))
    return MPCExportResult(out, tuple(written), MPC_FUNCTION_NAMES, rendered.fingerprint, third_party, n_bytes,
                           vendored.proxsuite_version, vendored.eigen_version)  # fmt: skip


def build_mpc(out_dir, *, native: bool = False, with_replay: bool = True, verbose: bool = False) -> MPCBuildResult:
    """Run the exported folder's build.sh: `libmpc_onboard.so` (+ `mpc_replay`). MPCBuildError with the output on failure."""
    for name, value in (("native", native), ("with_replay", with_replay), ("verbose", verbose)):
        if not isinstance(value, bool):
            raise TypeError(f"{name} must be a bool (got {type(value).__name__})")
    if not isinstance(out_dir, (str, Path)):
        raise TypeError(f"out_dir must be a path (got {type(out_dir).__name__})")
    out = Path(out_dir).resolve()
    needed = [f"{MPC_GENERATED_NAME}.c", MPC_CONFIG_NAME, *MPC_RUNTIME_SOURCES, BUILD_SCRIPT_NAME, f"{PROXSUITE_INCLUDE}/proxsuite/proxqp/dense/dense.hpp"]
    missing = [name for name in needed if not (out / name).is_file()]
    if missing:
        raise ValueError(f"out_dir {str(out)!r} is not an exported MPC folder (missing {', '.join(missing)}); run export_mpc first")
    shell = shutil.which("sh")
    if shell is None:
        raise FileNotFoundError("no POSIX shell `sh` on PATH (it runs build.sh)")
    arch = "-march=native" if native else ""
    environment = {**os.environ, "CROSS_COMPILE": "", "MPC_ARCH_FLAGS": arch, "MPC_REPLAY": "1" if with_replay else "0"}
    start = time.perf_counter()
    output: list[str] = []
    with subprocess.Popen([shell, BUILD_SCRIPT_NAME], cwd=out, env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, errors="replace") as process:  # fmt: skip
        for line in process.stdout:
            output.append(line)
            if verbose:
                sys.stdout.write(line)
                sys.stdout.flush()
    if process.returncode != 0:
        steps = [line.strip() for line in output if line.startswith("build.sh: [")]
        where = steps[-1] if steps else "before the first step"
        raise MPCBuildError(f"{out / BUILD_SCRIPT_NAME} failed (exit {process.returncode}) at {where!r}:\n{''.join(output)}")
    return MPCBuildResult(out, out / MPC_LIBRARY_NAME, (out / MPC_REPLAY_NAME) if with_replay else None,
                          build_commands(arch=arch, with_replay=with_replay), time.perf_counter() - start)  # fmt: skip


def codegen_mpc_main(out_dir, build: bool = True, params: Params | None = None, settings: MPCSettings | None = None) -> int:
    """`hopopt codegen --controller mpc --out DIR`: export (and build) the onboard convex MPC folder."""
    from hopopt.params import load

    params = load() if params is None else params
    settings = load_settings() if settings is None else settings
    print(f"exporting the convex MPC for {Path(params.source_path).name} and {Path(settings.source_path).name} to {out_dir}", flush=True)
    exported = export_mpc(params, out_dir, settings, verbose=True)
    print(f"fingerprint {exported.fingerprint}", flush=True)
    for path in exported.files:
        print(f"  wrote {path}", flush=True)
    print(f"  wrote {exported.out_dir / THIRD_PARTY}/ ({len(exported.third_party)} files)", flush=True)
    if build:
        print(f"building {MPC_LIBRARY_NAME} and {MPC_REPLAY_NAME} in {exported.out_dir} with build.sh (about a minute) ...", flush=True)
        result = build_mpc(exported.out_dir, verbose=True)
        print(f"built in {result.elapsed_s:.1f} s; the commands (from {result.out_dir / BUILD_SCRIPT_NAME}):", flush=True)
        for command in result.commands:
            print(f"  {command}", flush=True)
        print(f"library: {result.library}", flush=True)
        if result.replay is not None:
            print(f"replay driver: {result.replay}", flush=True)
    else:
        print(f"to build, run `sh build.sh` in {exported.out_dir} (no Python needed); its commands:", flush=True)
        for command in build_commands():
            print(f"  {command}", flush=True)
    return 0
