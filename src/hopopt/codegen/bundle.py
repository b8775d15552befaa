"""The one build description of an exported folder, written out as `build.sh`, `CMakeLists.txt` and a cross toolchain file.

An exported folder (`hopopt codegen --out DIR`) builds on a machine with only
a C99/C++17 compiler and GNU binutils (no Python, no pip packages): the
ProxSuite and Eigen headers are copied into `DIR/third_party`
(`hopopt.codegen.vendor`) and every path below is relative to `DIR`.

`BUILD_STEPS` is the build: each `BuildStep` has the line `build.sh`
prints before it runs the step and the command, with the tools and the
optional architecture flags as placeholders (`CC`, `CXX`, `OBJCOPY`, `ARCH`).
`render_build_script()` writes them as a POSIX shell script (tools from
`$CC` / `$CXX` / `$OBJCOPY`, defaulting to `${CROSS_COMPILE}gcc` /
`${CROSS_COMPILE}g++` / `${CROSS_COMPILE}objcopy`), `resolve_commands()` as
the argument lists `build_onboard` reports, and `render_cmakelists()` the
same flags as CMake targets (the objcopy step as a custom command). The
flags: C99 / C++17, `-O2`, `-fPIC` for the library objects,
`-ffp-contract=off` (no fused multiply-add: the generated code computes bit
for bit what CasADi's own evaluator computes, the premise of the match with
the Python controller), `-DNDEBUG` and hidden visibility for the runtime, and
the objcopy step that points the runtime object's allocation calls at the
preallocated arena (`runtime/hfa_arena.h`).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass

__all__ = [
    "GENERATED_NAME",
    "CONFIG_NAME",
    "MANIFEST_NAME",
    "RUNTIME_SOURCES",
    "SOLVERS",
    "DEFAULT_SOLVER",
    "SOLVER_DEFINES",
    "check_solver",
    "LIBRARY_NAME",
    "REPLAY_NAME",
    "BUILD_SCRIPT_NAME",
    "CMAKE_NAME",
    "TOOLCHAIN_NAME",
    "PROXSUITE_INCLUDE",
    "EIGEN_INCLUDE",
    "REDIRECTED_SYMBOLS",
    "WRAPPED_ALLOCATORS",
    "BuildStep",
    "BUILD_STEPS",
    "BUILD_OUTPUTS",
    "build_steps",
    "resolve_commands",
    "render_build_script",
    "render_cmakelists",
    "render_toolchain",
]

GENERATED_NAME = "hfa_generated"
CONFIG_NAME = "hfa_config.h"
MANIFEST_NAME = "hfa_manifest.json"
RUNTIME_SOURCES: tuple[str, ...] = (
    "hfa_runtime.hpp", "hfa_runtime.cpp", "hfa_disk_qp.hpp", "hfa_small_qp.hpp", "hfa_proxsuite_qp.hpp",
    "hfa_arena.h", "hfa_arena.cpp", "hfa_replay.cpp", "replay_support.hpp",
)
# The QP solvers of a build (HFA_SOLVER of build.sh / CMake): the exact small solvers (default) or
# ProxSuite + polish + the disk finish (the Python controller's own sequence), see hfa_runtime.cpp.
SOLVERS: tuple[str, ...] = ("exact", "proxsuite")
DEFAULT_SOLVER = "exact"
# The compile definitions of each solver (for the runtime object only).
SOLVER_DEFINES: dict[str, tuple[str, ...]] = {"exact": (), "proxsuite": ("-DHFA_SOLVER_PROXSUITE=1",)}
LIBRARY_NAME = "libhfa_onboard.so"
REPLAY_NAME = "hfa_replay"
BUILD_SCRIPT_NAME = "build.sh"
CMAKE_NAME = "CMakeLists.txt"
TOOLCHAIN_NAME = "cmake/aarch64-linux-gnu.cmake"

# Header folders inside the exported folder (hopopt.codegen.vendor fills them).
PROXSUITE_INCLUDE = "third_party/proxsuite/include"
EIGEN_INCLUDE = "third_party/eigen/include"

# Allocation symbols of hfa_runtime.o redirected to the arena (hfa_arena.h):
# the C allocator, malloc_usable_size (ProxSuite's veg allocator asks it) and
# operator new/delete (plain, array, sized, nothrow; Itanium C++ ABI names, LP64).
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
# Allocators the replay driver counts (GNU ld --wrap; hfa_replay.cpp).
WRAPPED_ALLOCATORS: tuple[str, ...] = ("malloc", "calloc", "realloc", "aligned_alloc", "posix_memalign", "memalign")

# Placeholders in BuildStep.command: the tools, the optional architecture flags and the solver's definitions.
CC, CXX, OBJCOPY, ARCH, SOLVER = "<CC>", "<CXX>", "<OBJCOPY>", "<ARCH>", "<SOLVER>"
_TOOLS = {CC: "CC", CXX: "CXX", OBJCOPY: "OBJCOPY"}

_OPTIMIZE = ("-O2", "-ffp-contract=off")
_RUNTIME_FLAGS = ("-DNDEBUG", "-fvisibility=hidden", "-fvisibility-inlines-hidden")
_ARENA_FLAGS = ("-fvisibility=hidden",)
_OBJECTS = ("hfa_runtime.o", "hfa_arena.o", f"{GENERATED_NAME}.o")
_REDEFINE = tuple(arg for old, new in REDIRECTED_SYMBOLS for arg in ("--redefine-sym", f"{old}={new}"))
_WRAP = "-Wl," + ",".join(f"--wrap={name}" for name in WRAPPED_ALLOCATORS)


@dataclass(frozen=True)
class BuildStep:
    """One build command: what `build.sh` prints before it, the words (with placeholders), replay-only or not."""

    label: str
    command: tuple[str, ...]
    replay: bool = False
    product: str | None = None  # written as `<product>.part`, then renamed: never a half-written library or driver


BUILD_STEPS: tuple[BuildStep, ...] = (
    BuildStep(
        f"compiling {GENERATED_NAME}.c (CasADi C code of the HFA Functions)",
        (CC, "-std=c99", *_OPTIMIZE, "-fPIC", ARCH, "-c", f"{GENERATED_NAME}.c", "-o", f"{GENERATED_NAME}.o"),
    ),
    BuildStep(
        "compiling hfa_runtime.cpp (glue and QP solvers; with HFA_SOLVER=proxsuite the slow step, 20-60 s)",
        (
            CXX, "-std=c++17", *_OPTIMIZE, "-fPIC", ARCH, SOLVER, *_RUNTIME_FLAGS, "-I.",
            "-isystem", PROXSUITE_INCLUDE, "-isystem", EIGEN_INCLUDE, "-c", "hfa_runtime.cpp", "-o", "hfa_runtime_raw.o",
        ),
    ),
    BuildStep(
        "redirecting the allocation calls of hfa_runtime.o to the arena (objcopy)",
        (OBJCOPY, *_REDEFINE, "hfa_runtime_raw.o", "hfa_runtime.o"),
    ),
    BuildStep(
        "compiling hfa_arena.cpp (the allocation arena)",
        (CXX, "-std=c++17", *_OPTIMIZE, "-fPIC", ARCH, *_ARENA_FLAGS, "-I.", "-c", "hfa_arena.cpp", "-o", "hfa_arena.o"),
    ),
    BuildStep(f"linking {LIBRARY_NAME}", (CXX, "-shared", "-o", f"{LIBRARY_NAME}.part", *_OBJECTS, "-lm"), product=LIBRARY_NAME),
    BuildStep(
        "compiling hfa_replay.cpp (the replay test driver)",
        (CXX, "-std=c++17", "-O2", ARCH, "-I.", "-c", "hfa_replay.cpp", "-o", "hfa_replay.o"),
        replay=True,
    ),
    BuildStep(
        f"linking {REPLAY_NAME}",
        (CXX, "-o", f"{REPLAY_NAME}.part", "hfa_replay.o", *_OBJECTS, "-lm", _WRAP),
        replay=True,
        product=REPLAY_NAME,
    ),
)

# Everything the build writes into the folder (removed by `sh build.sh clean`, skipped when copying sources).
BUILD_OUTPUTS: tuple[str, ...] = (
    f"{GENERATED_NAME}.o", "hfa_runtime_raw.o", "hfa_runtime.o", "hfa_arena.o", "hfa_replay.o", LIBRARY_NAME, REPLAY_NAME,
    f"{LIBRARY_NAME}.part", f"{REPLAY_NAME}.part",
)


def build_steps(with_replay: bool = True) -> tuple[BuildStep, ...]:
    """The steps of one build: all of `BUILD_STEPS`, or without the replay driver's two."""
    if not isinstance(with_replay, bool):
        raise TypeError(f"with_replay must be a bool (got {type(with_replay).__name__})")
    return tuple(step for step in BUILD_STEPS if with_replay or not step.replay)


def check_solver(solver) -> str:
    """`solver` if it is one of `SOLVERS`, else ValueError naming them."""
    if not isinstance(solver, str) or solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(repr(s) for s in SOLVERS)} (got {solver!r})")
    return solver


def resolve_commands(
    tools: dict[str, str], arch_flags: tuple[str, ...], with_replay: bool = True, solver: str = DEFAULT_SOLVER
) -> tuple[tuple[str, ...], ...]:
    """The argument lists of a build with `tools` ({"CC": ..., "CXX": ..., "OBJCOPY": ...}), `arch_flags` and `solver`.

    A tool given as several words (e.g. "ccache g++") is split as the shell
    splits the unquoted `$CXX` of build.sh.
    """
    defines = SOLVER_DEFINES[check_solver(solver)]
    missing = sorted(set(_TOOLS.values()) - set(tools))
    if missing:
        raise ValueError(f"tools must name CC, CXX and OBJCOPY (missing {', '.join(missing)})")
    commands = []
    for step in build_steps(with_replay):
        words: list[str] = []
        for word in step.command:
            if word in _TOOLS:
                words += shlex.split(tools[_TOOLS[word]])
            elif word == ARCH:
                words += list(arch_flags)
            elif word == SOLVER:
                words += list(defines)
            else:
                words.append(word)
        commands.append(tuple(words))
        if step.product is not None:
            commands.append(("mv", "-f", f"{step.product}.part", step.product))
    return tuple(commands)


def _shell_words(step: BuildStep) -> str:
    parts = []
    for word in step.command:
        if word in _TOOLS:
            parts.append(f"${_TOOLS[word]}")  # unquoted: "ccache g++" works, as in make
        elif word == ARCH:
            parts.append("$HFA_ARCH_FLAGS")
        elif word == SOLVER:
            parts.append("$HFA_SOLVER_FLAGS")
        else:
            parts.append(shlex.quote(word))
    return " ".join(parts)


def render_build_script() -> str:
    """`build.sh`: POSIX sh, relative paths only, one progress line per step (flushed: each is its own write)."""
    n_library = sum(not step.replay for step in BUILD_STEPS)
    lines = [
        "#!/bin/sh",
        "# Build the onboard HFA controller in this folder (written by `hopopt codegen`; see README.md).",
        "# Needs a C99 and a C++17 compiler and GNU binutils (objcopy); no Python. Paths are relative to this folder.",
        "#",
        "#   sh build.sh          libhfa_onboard.so and the hfa_replay test driver",
        "#   sh build.sh clean    remove what the build wrote",
        "#",
        "# Environment (all optional):",
        "#   CROSS_COMPILE   tool prefix for a cross build, e.g. aarch64-linux-gnu-",
        "#   CC, CXX, OBJCOPY  the tools (default ${CROSS_COMPILE}gcc, ${CROSS_COMPILE}g++, ${CROSS_COMPILE}objcopy)",
        "#   HFA_ARCH_FLAGS  extra flags for every compile, e.g. -march=native (faster here, not portable);",
        "#                   CFLAGS / CXXFLAGS are ignored on purpose: the flags below are part of the match",
        "#                   with the Python controller (-ffp-contract=off above all)",
        "#   HFA_REPLAY      1 (default): also build hfa_replay; 0: the library only",
        "#   HFA_SOLVER      exact (default): the exact small QP solvers (hfa_disk_qp.hpp, hfa_small_qp.hpp);",
        "#                   proxsuite: ProxSuite + polish + disk finish, the Python controller's own sequence",
        "set -eu",
        'cd "$(dirname "$0")"',
        'if [ "${1:-}" = clean ]; then',
        f"  rm -f {' '.join(BUILD_OUTPUTS)}",
        "  exit 0",
        "fi",
        'CROSS_COMPILE="${CROSS_COMPILE:-}"',
        'CC="${CC:-${CROSS_COMPILE}gcc}"',
        'CXX="${CXX:-${CROSS_COMPILE}g++}"',
        'OBJCOPY="${OBJCOPY:-${CROSS_COMPILE}objcopy}"',
        'HFA_ARCH_FLAGS="${HFA_ARCH_FLAGS:-}"',
        'HFA_REPLAY="${HFA_REPLAY:-1}"',
        f'HFA_SOLVER="${{HFA_SOLVER:-{DEFAULT_SOLVER}}}"',
        'case "$HFA_SOLVER" in',
        *(f"  {name}) HFA_SOLVER_FLAGS={shlex.quote(' '.join(flags))} ;;" for name, flags in SOLVER_DEFINES.items()),
        f'  *) echo "build.sh: HFA_SOLVER must be {" or ".join(SOLVERS)} (got $HFA_SOLVER)" >&2; exit 2 ;;',
        "esac",
        'case "$HFA_REPLAY" in',
        f"  0) total={n_library} ;;",
        f"  1) total={len(BUILD_STEPS)} ;;",
        '  *) echo "build.sh: HFA_REPLAY must be 0 or 1 (got $HFA_REPLAY)" >&2; exit 2 ;;',
        "esac",
        f"LIBRARY={LIBRARY_NAME}",
        f"REPLAY={REPLAY_NAME}",
        "n=0",
        'step() { n=$((n + 1)); echo "build.sh: [$n/$total] $* ..."; }',
    ]
    for step in BUILD_STEPS:
        body = f"step {shlex.quote(step.label)}\n{_shell_words(step)}"
        if step.product is not None:
            body += f"\nmv -f {step.product}.part {step.product}"
        if step.replay:
            body = 'if [ "$HFA_REPLAY" = 1 ]; then\n' + "\n".join("  " + line for line in body.split("\n")) + "\nfi"
        lines.append(body)
    lines += ['if [ "$HFA_REPLAY" = 1 ]; then built="$LIBRARY and $REPLAY"; else built="$LIBRARY"; fi', 'echo "build.sh: built $built"']
    return "\n".join(lines) + "\n"


def _cmake_list(words) -> str:
    return " ".join(words)


def _cmake_solver() -> str:
    """The CMake lines that turn HFA_SOLVER into the runtime's compile definitions (and reject other values)."""
    lines = []
    for k, (name, flags) in enumerate(SOLVER_DEFINES.items()):
        keyword = "if" if k == 0 else "elseif"
        lines.append(f'{keyword}(HFA_SOLVER STREQUAL "{name}")')
        if flags:
            lines.append(f"  target_compile_definitions(hfa_runtime_raw PRIVATE {' '.join(f.removeprefix('-D') for f in flags)})")
    lines += ["else()", f'  message(FATAL_ERROR "HFA_SOLVER must be {" or ".join(SOLVERS)} (got ${{HFA_SOLVER}})")', "endif()"]
    return "\n".join(lines)


def render_cmakelists() -> str:
    """`CMakeLists.txt`: the targets of `BUILD_STEPS` with the same flags (CMake >= 3.13, any generator)."""
    # The flags are the tuples BUILD_STEPS is made of, so the two descriptions cannot drift apart.
    symbols = "\n".join(f"    --redefine-sym {old}={new}" for old, new in REDIRECTED_SYMBOLS)
    return f"""\
# Build the onboard HFA controller in this folder (written by `hopopt codegen`; the same flags as build.sh, see README.md).
#
#   cmake -S . -B build && cmake --build build
#   cross: cmake -S . -B build-aarch64 -DCMAKE_TOOLCHAIN_FILE={TOOLCHAIN_NAME} && cmake --build build-aarch64
#
# Options: -DHFA_REPLAY=OFF (library only), -DHFA_ARCH_FLAGS="-march=native" (faster here, not portable),
# -DHFA_SOLVER=proxsuite (ProxSuite + polish + disk finish instead of the exact small QP solvers, the default).
# Leave CMAKE_BUILD_TYPE empty: the flags below (-ffp-contract=off above all) are part of the match with the
# Python controller. Needs objcopy (CMAKE_OBJCOPY, found next to the compiler) and GNU ld for hfa_replay.
cmake_minimum_required(VERSION 3.13)
project(hfa_onboard LANGUAGES C CXX)

option(HFA_REPLAY "also build the hfa_replay test driver" ON)
set(HFA_ARCH_FLAGS "" CACHE STRING "extra flags for every compile, e.g. -march=native")
set(HFA_SOLVER "{DEFAULT_SOLVER}" CACHE STRING "QP solvers: {' or '.join(SOLVERS)}")
set_property(CACHE HFA_SOLVER PROPERTY STRINGS {' '.join(SOLVERS)})
separate_arguments(HFA_ARCH_LIST UNIX_COMMAND "${{HFA_ARCH_FLAGS}}")
if(NOT CMAKE_OBJCOPY)
  message(FATAL_ERROR "objcopy not found: pass -DCMAKE_OBJCOPY=<the target's objcopy>")
endif()
set(HFA_OPTIMIZE {_cmake_list(_OPTIMIZE)} ${{HFA_ARCH_LIST}})

add_library(hfa_generated OBJECT {GENERATED_NAME}.c)
target_compile_options(hfa_generated PRIVATE -std=c99 ${{HFA_OPTIMIZE}})
set_target_properties(hfa_generated PROPERTIES POSITION_INDEPENDENT_CODE ON)

add_library(hfa_runtime_raw OBJECT hfa_runtime.cpp)
target_compile_options(hfa_runtime_raw PRIVATE -std=c++17 ${{HFA_OPTIMIZE}} {_cmake_list(_RUNTIME_FLAGS)})
{_cmake_solver()}
target_include_directories(hfa_runtime_raw PRIVATE ${{CMAKE_CURRENT_SOURCE_DIR}})
target_include_directories(hfa_runtime_raw SYSTEM PRIVATE
  ${{CMAKE_CURRENT_SOURCE_DIR}}/{PROXSUITE_INCLUDE} ${{CMAKE_CURRENT_SOURCE_DIR}}/{EIGEN_INCLUDE})
set_target_properties(hfa_runtime_raw PROPERTIES POSITION_INDEPENDENT_CODE ON)

add_library(hfa_arena OBJECT hfa_arena.cpp)
target_compile_options(hfa_arena PRIVATE -std=c++17 ${{HFA_OPTIMIZE}} {_cmake_list(_ARENA_FLAGS)})
target_include_directories(hfa_arena PRIVATE ${{CMAKE_CURRENT_SOURCE_DIR}})
set_target_properties(hfa_arena PROPERTIES POSITION_INDEPENDENT_CODE ON)

# The allocation calls of the runtime object go to the workspace's arena (hfa_arena.h).
set(HFA_RUNTIME_OBJECT ${{CMAKE_CURRENT_BINARY_DIR}}/hfa_runtime.o)
add_custom_command(OUTPUT ${{HFA_RUNTIME_OBJECT}}
  COMMAND ${{CMAKE_OBJCOPY}}
{symbols}
    $<TARGET_OBJECTS:hfa_runtime_raw> ${{HFA_RUNTIME_OBJECT}}
  DEPENDS hfa_runtime_raw $<TARGET_OBJECTS:hfa_runtime_raw>
  COMMENT "redirecting the allocation calls of hfa_runtime.o to the arena (objcopy)"
  VERBATIM)
add_custom_target(hfa_runtime_object DEPENDS ${{HFA_RUNTIME_OBJECT}})
set_source_files_properties(${{HFA_RUNTIME_OBJECT}} PROPERTIES EXTERNAL_OBJECT TRUE GENERATED TRUE)
set(HFA_OBJECTS ${{HFA_RUNTIME_OBJECT}} $<TARGET_OBJECTS:hfa_arena> $<TARGET_OBJECTS:hfa_generated>)

add_library(hfa_onboard SHARED ${{HFA_OBJECTS}})
set_target_properties(hfa_onboard PROPERTIES LINKER_LANGUAGE CXX)
target_link_libraries(hfa_onboard PRIVATE m)
add_dependencies(hfa_onboard hfa_runtime_object)

if(HFA_REPLAY)
  add_executable({REPLAY_NAME} hfa_replay.cpp ${{HFA_OBJECTS}})
  target_compile_options({REPLAY_NAME} PRIVATE -std=c++17 -O2 ${{HFA_ARCH_LIST}})
  target_include_directories({REPLAY_NAME} PRIVATE ${{CMAKE_CURRENT_SOURCE_DIR}})
  target_link_libraries({REPLAY_NAME} PRIVATE m)
  target_link_options({REPLAY_NAME} PRIVATE "{_WRAP}")
  add_dependencies({REPLAY_NAME} hfa_runtime_object)
endif()
"""


def render_toolchain() -> str:
    """`cmake/aarch64-linux-gnu.cmake`: an example CMake toolchain file (Debian's aarch64 cross compiler)."""
    return """\
# CMake toolchain for Debian's aarch64 cross compiler (apt-get install g++-aarch64-linux-gnu):
#   cmake -S . -B build-aarch64 -DCMAKE_TOOLCHAIN_FILE=cmake/aarch64-linux-gnu.cmake && cmake --build build-aarch64
# Copy and edit it for another target (its compilers, objcopy and sysroot).
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)
set(CMAKE_C_COMPILER aarch64-linux-gnu-gcc)
set(CMAKE_CXX_COMPILER aarch64-linux-gnu-g++)
set(CMAKE_OBJCOPY aarch64-linux-gnu-objcopy CACHE FILEPATH "objcopy of the target")
# Runs target programs on this machine (apt-get install qemu-user), e.g. the replay driver.
set(CMAKE_CROSSCOMPILING_EMULATOR qemu-aarch64 -L /usr/aarch64-linux-gnu)
"""
