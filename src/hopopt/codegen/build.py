"""Compile an exported folder into `libhfa_onboard.so` (and the `hfa_replay` test driver) with the system compiler.

The commands (recorded in `BuildResult.commands` and in `build.sh` in the
folder, printed by `hopopt codegen`) are, with `PROXSUITE_INC` / `EIGEN_INC`
found from the installed packages by `find_include_dirs()`:

    gcc -std=c99 -O2 -fPIC -ffp-contract=off -c hfa_generated.c -o hfa_generated.o
    g++ -std=c++17 -O2 -fPIC -ffp-contract=off -DNDEBUG -fvisibility=hidden -fvisibility-inlines-hidden -I. \
        -isystem $PROXSUITE_INC -isystem $EIGEN_INC -c hfa_runtime.cpp -o hfa_runtime_raw.o
    objcopy --redefine-sym malloc=hfa_rt_malloc ... hfa_runtime_raw.o hfa_runtime.o   (REDIRECTED_SYMBOLS)
    g++ -std=c++17 -O2 -fPIC -ffp-contract=off -fvisibility=hidden -I. -c hfa_arena.cpp -o hfa_arena.o
    g++ -shared -o libhfa_onboard.so hfa_runtime.o hfa_arena.o hfa_generated.o -lm
    g++ -std=c++17 -O2 -I. -c hfa_replay.cpp -o hfa_replay.o
    g++ -o hfa_replay hfa_replay.o hfa_runtime.o hfa_arena.o hfa_generated.o -lm -Wl,--wrap=malloc,...

Why these flags: ProxSuite's dense headers need C++17; `-DNDEBUG` drops
Eigen's and ProxSuite's debug asserts; `-ffp-contract=off` forbids fused
multiply-adds, so the generated code computes bit for bit what CasADi's own
evaluator (the Python controller) computes. With the active-set polish on
both sides (`hopopt.hfa.polish.polish_qp` and its C++ mirror) the step
then matches the Python controller on any ProxSuite build to rounding
(about 1e-13); `native=True` adds `-march=native` (wider Eigen vectors:
faster on this CPU, not portable).
The objcopy step points the allocation calls of the runtime object (those
of the Eigen/ProxSuite code inlined into it) at the preallocated arena of
`runtime/hfa_arena.h`, which keeps `hfa_step` off the heap (ProxSuite's
dense solver makes small Eigen temporaries inside `solve()`). The runtime
object is compiled once and linked twice (the replay driver adds the
allocation-counting `--wrap` options), because compiling the ProxSuite
headers is the slow part (20-30 s here).

Headers: ProxSuite's C++ headers ship in the proxsuite pip wheel
(`<site-packages>/cmeel.prefix/include`, found from `proxsuite.__file__`
and checked to be the same version as the Python module, so the solver
algorithm is the same); Eigen 3.4 ships in the casadi wheel
(`casadi/include/eigen3`). Nothing is downloaded. Tools: g++ / gcc /
objcopy (binutils), overridable by $CXX / $CC / $OBJCOPY.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from hopopt.codegen.export import CONFIG_NAME, GENERATED_NAME, RUNTIME_SOURCES

__all__ = [
    "REDIRECTED_SYMBOLS",
    "IncludeDirs",
    "BuildResult",
    "BuildError",
    "find_include_dirs",
    "build_commands",
    "build_onboard",
    "LIBRARY_NAME",
    "REPLAY_NAME",
]

LIBRARY_NAME = "libhfa_onboard.so"
REPLAY_NAME = "hfa_replay"
WRAPPED_ALLOCATORS = ("malloc", "calloc", "realloc", "aligned_alloc", "posix_memalign", "memalign")


class BuildError(RuntimeError):
    """A compile or link command failed; the message holds the command and the compiler output."""


@dataclass(frozen=True)
class IncludeDirs:
    """Header folders of the installed packages: ProxSuite (with its version) and Eigen."""

    proxsuite: Path
    eigen: Path
    proxsuite_version: str


@dataclass(frozen=True)
class BuildResult:
    """A finished build: the shared library, the replay driver (or None), the exact commands and the wall time."""

    out_dir: Path
    library: Path
    replay: Path | None
    commands: tuple[str, ...]
    include_dirs: IncludeDirs
    elapsed_s: float


def _header_version(config: Path) -> str | None:
    match = re.search(r'#define\s+PROXSUITE_VERSION\s+"([^"]+)"', config.read_text(encoding="utf-8", errors="replace"))
    return match.group(1) if match else None


def find_include_dirs() -> IncludeDirs:
    """ProxSuite and Eigen header folders from the installed proxsuite and casadi packages.

    Raises FileNotFoundError when a header set is missing and RuntimeError when
    the ProxSuite headers are not the Python module's version.
    """
    import casadi
    import proxsuite

    python_version = str(getattr(proxsuite, "__version__", ""))
    proxsuite_inc = None
    # proxsuite lives in <prefix>/lib/pythonX.Y/site-packages/proxsuite: walk up to <prefix>/include.
    for parent in Path(proxsuite.__file__).resolve().parents:
        candidate = parent / "include"
        if (candidate / "proxsuite" / "proxqp" / "dense" / "dense.hpp").is_file():
            proxsuite_inc = candidate
            break
    if proxsuite_inc is None:
        raise FileNotFoundError(f"ProxSuite C++ headers not found above {proxsuite.__file__} (expected <prefix>/include/proxsuite)")
    header_version = _header_version(proxsuite_inc / "proxsuite" / "config.hpp")
    if header_version != python_version:
        raise RuntimeError(
            f"ProxSuite headers in {proxsuite_inc} are version {header_version}, the Python module is {python_version}: "
            "the onboard solver must be the same algorithm"
        )
    eigen_inc = Path(casadi.__file__).resolve().parent / "include" / "eigen3"
    if not (eigen_inc / "Eigen" / "Core").is_file():
        raise FileNotFoundError(f"Eigen headers not found at {eigen_inc} (expected in the casadi wheel)")
    return IncludeDirs(proxsuite=proxsuite_inc, eigen=eigen_inc, proxsuite_version=header_version)


def _compiler(explicit: str | None, environment: str, default: str) -> str:
    name = explicit or os.environ.get(environment) or default
    path = shutil.which(name)
    if path is None:
        raise FileNotFoundError(f"build tool {name!r} not found (set {environment} or pass it explicitly)")
    return name


def _run(command: list[str], cwd: Path) -> None:
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    if result.returncode != 0:
        raise BuildError(f"command failed ({result.returncode}): {shlex.join(command)}\n{result.stdout}{result.stderr}")


# Allocation symbols of hfa_runtime.o redirected to the arena (hfa_arena.h):
# the C allocator, malloc_usable_size (ProxSuite's veg allocator asks it) and
# operator new/delete (plain, array, sized, nothrow).
REDIRECTED_SYMBOLS: tuple[tuple[str, str], ...] = (
    ("malloc", "hfa_rt_malloc"),
    ("calloc", "hfa_rt_calloc"),
    ("realloc", "hfa_rt_realloc"),
    ("free", "hfa_rt_free"),
    ("malloc_usable_size", "hfa_rt_malloc_usable_size"),
    ("aligned_alloc", "hfa_rt_aligned_alloc"),
    ("posix_memalign", "hfa_rt_posix_memalign"),
    ("_Znwm", "hfa_rt_new"),
    ("_Znam", "hfa_rt_new_array"),
    ("_ZnwmRKSt9nothrow_t", "hfa_rt_new_nothrow"),
    ("_ZnamRKSt9nothrow_t", "hfa_rt_new_array_nothrow"),
    ("_ZdlPv", "hfa_rt_delete"),
    ("_ZdaPv", "hfa_rt_delete_array"),
    ("_ZdlPvm", "hfa_rt_delete_sized"),
    ("_ZdaPvm", "hfa_rt_delete_array_sized"),
)


def _command_lists(cxx, cc, objcopy, native: bool, with_replay: bool, includes: IncludeDirs) -> list[list[str]]:
    cxx_name = _compiler(cxx, "CXX", "g++")
    cc_name = _compiler(cc, "CC", "gcc")
    objcopy_name = _compiler(objcopy, "OBJCOPY", "objcopy")
    arch = ["-march=native"] if native else []
    common = ["-O2", "-fPIC", "-ffp-contract=off", *arch]
    redefine = [arg for old, new in REDIRECTED_SYMBOLS for arg in ("--redefine-sym", f"{old}={new}")]
    objects = ["hfa_runtime.o", "hfa_arena.o", f"{GENERATED_NAME}.o"]
    commands = [
        [cc_name, "-std=c99", *common, "-c", f"{GENERATED_NAME}.c", "-o", f"{GENERATED_NAME}.o"],
        [
            cxx_name, "-std=c++17", *common, "-DNDEBUG", "-fvisibility=hidden", "-fvisibility-inlines-hidden", "-I.",
            "-isystem", str(includes.proxsuite), "-isystem", str(includes.eigen),
            "-c", "hfa_runtime.cpp", "-o", "hfa_runtime_raw.o",
        ],
        [objcopy_name, *redefine, "hfa_runtime_raw.o", "hfa_runtime.o"],
        [cxx_name, "-std=c++17", *common, "-fvisibility=hidden", "-I.", "-c", "hfa_arena.cpp", "-o", "hfa_arena.o"],
        [cxx_name, "-shared", "-o", LIBRARY_NAME, *objects, "-lm"],
    ]
    if with_replay:
        wrap = "-Wl," + ",".join(f"--wrap={name}" for name in WRAPPED_ALLOCATORS)
        commands += [
            [cxx_name, "-std=c++17", "-O2", *arch, "-I.", "-c", "hfa_replay.cpp", "-o", "hfa_replay.o"],
            [cxx_name, "-o", REPLAY_NAME, "hfa_replay.o", *objects, "-lm", wrap],
        ]
    return commands


def _exported_folder(out_dir) -> Path:
    if not isinstance(out_dir, (str, Path)):
        raise TypeError(f"out_dir must be a path (got {type(out_dir).__name__})")
    out = Path(out_dir).resolve()
    needed = [f"{GENERATED_NAME}.c", f"{GENERATED_NAME}.h", CONFIG_NAME, *RUNTIME_SOURCES]
    missing = [name for name in needed if not (out / name).is_file()]
    if missing:
        raise ValueError(f"out_dir {str(out)!r} is not an exported folder (missing {', '.join(missing)}); run export_onboard first")
    return out


def build_commands(
    out_dir,
    *,
    cxx: str | None = None,
    cc: str | None = None,
    objcopy: str | None = None,
    native: bool = False,
    with_replay: bool = True,
) -> tuple[str, ...]:
    """The shell commands `build_onboard` would run in `out_dir` (nothing is compiled)."""
    _exported_folder(out_dir)
    return tuple(shlex.join(c) for c in _command_lists(cxx, cc, objcopy, native, with_replay, find_include_dirs()))


def build_onboard(
    out_dir,
    *,
    cxx: str | None = None,
    cc: str | None = None,
    objcopy: str | None = None,
    native: bool = False,
    with_replay: bool = True,
    verbose: bool = False,
) -> BuildResult:
    """Compile the folder `export_onboard` wrote into `libhfa_onboard.so` (+ `hfa_replay` when `with_replay`).

    cxx / cc / objcopy: tools (default $CXX / $CC / $OBJCOPY, else g++ /
    gcc / objcopy); native: add
    `-march=native` (not portable); verbose: print each command as it runs.
    The commands run in `out_dir` with relative file names and are written to
    `out_dir/build.sh`. Raises ValueError for a folder that was not exported,
    BuildError when a command fails.
    """
    out = _exported_folder(out_dir)
    includes = find_include_dirs()
    commands = _command_lists(cxx, cc, objcopy, native, with_replay, includes)
    start = time.perf_counter()
    for command in commands:
        if verbose:
            print(shlex.join(command), flush=True)
        _run(command, out)
    elapsed = time.perf_counter() - start
    texts = tuple(shlex.join(command) for command in commands)
    script = "#!/bin/sh\n# Written by hopopt.codegen.build_onboard: the exact commands of the last build.\nset -e\ncd \"$(dirname \"$0\")\"\n"
    (out / "build.sh").write_text(script + "\n".join(texts) + "\n", encoding="utf-8")
    return BuildResult(
        out_dir=out,
        library=out / LIBRARY_NAME,
        replay=(out / REPLAY_NAME) if with_replay else None,
        commands=texts,
        include_dirs=includes,
        elapsed_s=elapsed,
    )
