"""Onboard twin of the HFA controller: C export of its CasADi Functions, a C++ runtime on ProxSuite, the build, a ctypes wrapper.

* `export_onboard(params, out_dir) -> ExportResult`: generated C of the 10
  Functions an `HFAController` step evaluates, the constants, the runtime
  sources (`hopopt.codegen.export`);
* `build_onboard(out_dir) -> BuildResult`: `libhfa_onboard.so` and the
  `hfa_replay` driver with the system compiler, commands recorded
  (`hopopt.codegen.build`);
* `OnboardHFAController(params, build_dir=None, propellers_enabled=True)`:
  the `Controller` protocol over the built `hfa_step` (`hopopt.codegen.onboard`);
* `codegen_main(out_dir, build=True)`: `hopopt codegen --out DIR`.

The C API for firmware is documented at the top of `runtime/hfa_runtime.hpp`.
"""

from __future__ import annotations

from pathlib import Path

from hopopt.codegen.build import BuildError, BuildResult, IncludeDirs, build_commands, build_onboard, find_include_dirs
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
]


def codegen_main(out_dir, build: bool = True, params: Params | None = None) -> int:
    """`hopopt codegen --out DIR`: export (and build) the onboard HFA into `out_dir`, printing files and commands.

    params: the parameter set (default: the packaged one). Returns the exit
    code (0); a failing compile raises BuildError with the compiler output.
    """
    if not isinstance(build, bool):
        raise TypeError(f"build must be a bool (got {type(build).__name__})")
    params = load() if params is None else params
    exported = export_onboard(params, out_dir)
    print(f"exported the HFA controller for {Path(params.source_path).name} to {exported.out_dir}")
    print(f"fingerprint {exported.fingerprint}")
    for path in exported.files:
        print(f"  wrote {path}")
    if build:
        result = build_onboard(exported.out_dir)
        print(f"built in {result.elapsed_s:.1f} s (commands also in {result.out_dir / 'build.sh'}):")
        for command in result.commands:
            print(f"  {command}")
        print(f"library: {result.library}")
        if result.replay is not None:
            print(f"replay driver: {result.replay}")
    else:
        print(f"to build, run in {exported.out_dir}:")
        for command in build_commands(exported.out_dir):
            print(f"  {command}")
    return 0
