"""Onboard twin of the HFA controller: C export of its CasADi Functions, a C++ runtime on ProxSuite, the build, a ctypes wrapper.

* `export_onboard(params, out_dir) -> ExportResult`: a folder that builds
  with only a C99/C++17 compiler (no Python): generated C of the Functions an
  `HFAController` step evaluates, the constants, the runtime sources, the
  ProxSuite and Eigen headers with their licenses (`third_party/`), build.sh,
  CMakeLists.txt and a README.md of the C API and the replay format
  (`hopopt.codegen.export`, `.bundle`, `.vendor`, `.readme`);
* `build_onboard(out_dir) -> BuildResult`: `libhfa_onboard.so` and the
  `hfa_replay` driver by the folder's own build.sh (`hopopt.codegen.build`);
* `OnboardHFAController(params, build_dir=None, propellers_enabled=True)`:
  the `Controller` protocol over the built `hfa_step` (`hopopt.codegen.onboard`);
* `codegen_main(out_dir, build=True)`: `hopopt codegen --out DIR`.

The convex SRB-MPC has the same kind of twin (`hopopt codegen --controller
mpc`): `export_mpc` / `build_mpc` (`hopopt.codegen.mpc_export`: the
generated C of the `hopopt.mpc.condensed` QP Functions and the other
Functions the Python MPC evaluates, the C++ runtime `runtime/mpc_runtime.*`)
and `OnboardMPCController(params, settings=None, timing=None, build_dir=None)`
(`hopopt.codegen.mpc_onboard`), `--controller mpc-onboard` in run / compare.

The C API for firmware is documented at the top of `runtime/hfa_runtime.hpp`
and in the exported folder's README.md.
"""

from __future__ import annotations

from pathlib import Path

from hopopt.codegen.build import (
    LIBRARY_NAME,
    REPLAY_NAME,
    BuildError,
    BuildResult,
    IncludeDirs,
    build_commands,
    build_onboard,
    find_include_dirs,
)
from hopopt.codegen.bundle import SOLVERS, check_solver
from hopopt.codegen.export import FUNCTION_NAMES, ExportResult, export_onboard, fingerprint
from hopopt.codegen.onboard import (
    HFAInputs,
    HFAOptions,
    HFAOutputs,
    OnboardError,
    OnboardHFA,
    OnboardHFAController,
    default_cache_dir,
)
from hopopt.codegen.mpc_export import MPCBuildError, build_mpc, codegen_mpc_main, export_mpc, mpc_fingerprint
from hopopt.codegen.mpc_onboard import OnboardMPC, OnboardMPCController
from hopopt.codegen.vendor import THIRD_PARTY
from hopopt.params import Params, load

__all__ = [
    "FUNCTION_NAMES",
    "ExportResult",
    "BuildResult",
    "BuildError",
    "IncludeDirs",
    "export_onboard",
    "build_onboard",
    "build_commands",
    "find_include_dirs",
    "fingerprint",
    "OnboardHFA",
    "OnboardHFAController",
    "OnboardError",
    "HFAInputs",
    "HFAOutputs",
    "HFAOptions",
    "default_cache_dir",
    "codegen_main",
    "export_mpc",
    "build_mpc",
    "mpc_fingerprint",
    "codegen_mpc_main",
    "MPCBuildError",
    "OnboardMPC",
    "OnboardMPCController",
]


def _say(line: str) -> None:
    print(line, flush=True)  # each step announced before it starts, also into a pipe


def codegen_main(out_dir, build: bool = True, params: Params | None = None, solver: str = "exact") -> int:
    """`hopopt codegen --out DIR [--solver exact|proxsuite]`: export (and build) the self-contained onboard HFA folder `out_dir`.

    Prints a line to stdout (flushed) before each step -- generating the C,
    copying the headers, each compile and link of build.sh -- then the files,
    the commands and the products. params: the parameter set (default: the
    packaged one); solver: the QP solvers built ("exact", the default, or
    "proxsuite": build.sh's HFA_SOLVER; the folder itself is the same).
    Returns the exit code (0); a failing compile raises BuildError with the
    compiler output.
    """
    if not isinstance(build, bool):
        raise TypeError(f"build must be a bool (got {type(build).__name__})")
    check_solver(solver)
    params = load() if params is None else params
    _say(f"exporting the HFA controller for {Path(params.source_path).name} to {out_dir}")
    exported = export_onboard(params, out_dir, verbose=True)
    _say(f"fingerprint {exported.fingerprint}")
    for path in exported.files:
        _say(f"  wrote {path}")
    _say(
        f"  wrote {exported.out_dir / THIRD_PARTY}/ ({len(exported.third_party)} files: ProxSuite {exported.proxsuite_version} "
        f"and Eigen {exported.eigen_version} headers, licenses)"
    )
    _say(f"folder size {exported.n_bytes / 1e6:.1f} MB; it builds without Python: sh build.sh, or cmake (see README.md)")
    if build:
        duration = "about 30 s" if solver == "proxsuite" else "a few seconds"
        _say(f"building {LIBRARY_NAME} and {REPLAY_NAME} in {exported.out_dir} with build.sh, HFA_SOLVER={solver} ({duration}) ...")
        result = build_onboard(exported.out_dir, verbose=True, solver=solver)
        _say(f"built in {result.elapsed_s:.1f} s; the commands (from {result.out_dir / 'build.sh'}):")
        for command in result.commands:
            _say(f"  {command}")
        _say(f"library: {result.library}")
        if result.replay is not None:
            _say(f"replay driver: {result.replay}")
    else:
        _say(f"to build, run `HFA_SOLVER={solver} sh build.sh` in {exported.out_dir} (no Python needed); its commands:")
        for command in build_commands(exported.out_dir, solver=solver):
            _say(f"  {command}")
    return 0
