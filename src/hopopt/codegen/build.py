"""Compile an exported folder into `libhfa_onboard.so` (and the `hfa_replay` test driver) by running its `build.sh`.

There is one build description: the folder's `build.sh` (written by
`export_onboard` from `hopopt.codegen.bundle.BUILD_STEPS`, relative paths
only, headers from the folder's `third_party/`). `build_onboard` runs it with
`sh` in the folder, with the tools and flags passed as its environment
variables, so a copy of the folder built elsewhere without Python
(`sh build.sh`, or the CMakeLists.txt of the same flags) is the same build.
The commands, with the tools resolved, are (see `hopopt.codegen.bundle` for
why each flag):

    gcc -std=c99 -O2 -ffp-contract=off -fPIC -c hfa_generated.c -o hfa_generated.o
    g++ -std=c++17 -O2 -ffp-contract=off -fPIC [-DHFA_SOLVER_PROXSUITE=1] -DNDEBUG -fvisibility=hidden -fvisibility-inlines-hidden -I. \\
        -isystem third_party/proxsuite/include -isystem third_party/eigen/include -c hfa_runtime.cpp -o hfa_runtime_raw.o
    objcopy --redefine-sym malloc=hfa_rt_malloc ... hfa_runtime_raw.o hfa_runtime.o   (REDIRECTED_SYMBOLS)
    g++ -std=c++17 -O2 -ffp-contract=off -fPIC -fvisibility=hidden -I. -c hfa_arena.cpp -o hfa_arena.o
    g++ -shared -o libhfa_onboard.so.part hfa_runtime.o hfa_arena.o hfa_generated.o -lm
    mv -f libhfa_onboard.so.part libhfa_onboard.so
    g++ -std=c++17 -O2 -I. -c hfa_replay.cpp -o hfa_replay.o
    g++ -o hfa_replay.part hfa_replay.o hfa_runtime.o hfa_arena.o hfa_generated.o -lm -Wl,--wrap=malloc,...
    mv -f hfa_replay.part hfa_replay

(the products are linked under a temporary name and renamed into place, so a
failed or interrupted build never leaves a half-written library.)

The default build ("exact") solves both QPs with the small exact solvers of
`runtime/hfa_disk_qp.hpp` / `hfa_small_qp.hpp` (no ProxSuite code compiled:
a few seconds); `solver="proxsuite"` (build.sh's HFA_SOLVER=proxsuite)
compiles the Python controller's own sequence instead (ProxSuite, the
active-set polish, the disk finish). Either matches the Python controller
to rounding (about 1e-12); `native=True` adds `-march=native` (wider
Eigen vectors: faster on this CPU, not portable). The runtime object is
compiled once and linked twice (the replay driver adds the
allocation-counting `--wrap` options), because compiling the ProxSuite
headers is the slow part (20-30 s here). Tools: g++ / gcc / objcopy
(binutils), overridable by $CXX / $CC / $OBJCOPY or the arguments.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hopopt.codegen.bundle import (
    BUILD_SCRIPT_NAME,
    DEFAULT_SOLVER,
    SOLVERS,
    check_solver,
    CONFIG_NAME,
    EIGEN_INCLUDE,
    GENERATED_NAME,
    LIBRARY_NAME,
    PROXSUITE_INCLUDE,
    REDIRECTED_SYMBOLS,
    REPLAY_NAME,
    RUNTIME_SOURCES,
    WRAPPED_ALLOCATORS,
    resolve_commands,
)
from hopopt.codegen.vendor import IncludeDirs, find_include_dirs

__all__ = [
    "REDIRECTED_SYMBOLS",
    "WRAPPED_ALLOCATORS",
    "IncludeDirs",
    "BuildResult",
    "BuildError",
    "find_include_dirs",
    "build_commands",
    "build_onboard",
    "LIBRARY_NAME",
    "REPLAY_NAME",
    "SOLVERS",
    "DEFAULT_SOLVER",
]


class BuildError(RuntimeError):
    """A build step failed; the message holds the step, build.sh's output and the compiler's."""


@dataclass(frozen=True)
class BuildResult:
    """A finished build: the shared library, the replay driver (or None), the commands run, the headers, the wall time (s)."""

    out_dir: Path
    library: Path
    replay: Path | None
    commands: tuple[str, ...]
    include_dirs: IncludeDirs  # the folder's third_party copies (proxsuite_version from its config.hpp)
    elapsed_s: float
    solver: str = DEFAULT_SOLVER  # the QP solvers compiled in ("exact" or "proxsuite")


def _tool(explicit: str | None, environment: str, default: str) -> str:
    if explicit is not None and (not isinstance(explicit, str) or not explicit.strip()):
        raise ValueError(f"{environment.lower()} must be a non-empty tool name (got {explicit!r})")
    name = explicit or os.environ.get(environment) or default
    words = shlex.split(name)
    if not words or shutil.which(words[0]) is None:
        raise FileNotFoundError(f"build tool {name!r} not found (set {environment} or pass it explicitly)")
    return name


def _tools(cxx, cc, objcopy) -> dict[str, str]:
    return {"CXX": _tool(cxx, "CXX", "g++"), "CC": _tool(cc, "CC", "gcc"), "OBJCOPY": _tool(objcopy, "OBJCOPY", "objcopy")}


def _exported_folder(out_dir) -> Path:
    if not isinstance(out_dir, (str, Path)):
        raise TypeError(f"out_dir must be a path (got {type(out_dir).__name__})")
    out = Path(out_dir).resolve()
    needed = [
        f"{GENERATED_NAME}.c", f"{GENERATED_NAME}.h", CONFIG_NAME, *RUNTIME_SOURCES, BUILD_SCRIPT_NAME,
        f"{PROXSUITE_INCLUDE}/proxsuite/proxqp/dense/dense.hpp", f"{EIGEN_INCLUDE}/Eigen/Core",
    ]
    missing = [name for name in needed if not (out / name).is_file()]
    if missing:
        raise ValueError(f"out_dir {str(out)!r} is not an exported folder (missing {', '.join(missing)}); run export_onboard first")
    return out


def _folder_includes(out: Path) -> IncludeDirs:
    config = (out / PROXSUITE_INCLUDE / "proxsuite" / "config.hpp").read_text(encoding="utf-8", errors="replace")
    version = next((line.split('"')[1] for line in config.splitlines() if line.startswith("#define PROXSUITE_VERSION ")), "")
    return IncludeDirs(proxsuite=out / PROXSUITE_INCLUDE, eigen=out / EIGEN_INCLUDE, proxsuite_version=version)


def _check_flags(native, with_replay, verbose) -> None:
    for name, value in (("native", native), ("with_replay", with_replay), ("verbose", verbose)):
        if not isinstance(value, bool):
            raise TypeError(f"{name} must be a bool (got {type(value).__name__})")


def build_commands(
    out_dir,
    *,
    cxx: str | None = None,
    cc: str | None = None,
    objcopy: str | None = None,
    native: bool = False,
    with_replay: bool = True,
    solver: str = DEFAULT_SOLVER,
) -> tuple[str, ...]:
    """The shell commands `build_onboard` would have the folder's build.sh run (nothing is compiled)."""
    _check_flags(native, with_replay, False)
    check_solver(solver)
    _exported_folder(out_dir)
    arch = ("-march=native",) if native else ()
    return tuple(shlex.join(c) for c in resolve_commands(_tools(cxx, cc, objcopy), arch, with_replay, solver))


def build_onboard(
    out_dir,
    *,
    cxx: str | None = None,
    cc: str | None = None,
    objcopy: str | None = None,
    native: bool = False,
    with_replay: bool = True,
    verbose: bool = False,
    solver: str = DEFAULT_SOLVER,
) -> BuildResult:
    """Build the folder `export_onboard` wrote into `libhfa_onboard.so` (+ `hfa_replay` when `with_replay`) with its build.sh.

    cxx / cc / objcopy: tools (default $CXX / $CC / $OBJCOPY, else g++ /
    gcc / objcopy; always for this machine: $CROSS_COMPILE is cleared);
    native: add `-march=native` (not portable); verbose: pass build.sh's
    output (a line before each step, then the compiler's messages) to stdout
    as it comes, flushed; solver: the QP solvers compiled in, "exact" (the
    default: the small exact solvers) or "proxsuite" (ProxSuite + polish +
    disk finish, the Python controller's sequence), build.sh's $HFA_SOLVER.
    Raises ValueError for a folder that was not exported or an unknown solver, FileNotFoundError for a missing tool, BuildError when a step
    fails (with the output).
    """
    _check_flags(native, with_replay, verbose)
    check_solver(solver)
    out = _exported_folder(out_dir)
    tools = _tools(cxx, cc, objcopy)
    arch = ("-march=native",) if native else ()
    commands = tuple(shlex.join(c) for c in resolve_commands(tools, arch, with_replay, solver))
    environment = {
        **os.environ, **tools, "CROSS_COMPILE": "", "HFA_ARCH_FLAGS": " ".join(arch), "HFA_REPLAY": "1" if with_replay else "0",
        "HFA_SOLVER": solver,
    }
    shell = shutil.which("sh")
    if shell is None:
        raise FileNotFoundError("no POSIX shell `sh` on PATH (it runs build.sh)")
    start = time.perf_counter()
    output: list[str] = []
    with subprocess.Popen(
        [shell, BUILD_SCRIPT_NAME], cwd=out, env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        errors="replace",
    ) as process:
        for line in process.stdout:
            output.append(line)
            if verbose:
                sys.stdout.write(line)
                sys.stdout.flush()
    elapsed = time.perf_counter() - start
    if process.returncode != 0:
        steps = [line.strip() for line in output if line.startswith("build.sh: [")]
        where = steps[-1] if steps else "before the first step"
        raise BuildError(f"{out / BUILD_SCRIPT_NAME} failed (exit {process.returncode}) at {where!r}:\n{''.join(output)}")
    return BuildResult(
        out_dir=out,
        library=out / LIBRARY_NAME,
        replay=(out / REPLAY_NAME) if with_replay else None,
        commands=commands,
        include_dirs=_folder_includes(out),
        elapsed_s=elapsed,
        solver=solver,
    )
