"""The README.md of an exported folder: the C API's inputs and outputs, the build, the replay driver and its file format.

The field tables are read from the exported `hfa_runtime.hpp` itself (the
struct members in order, their C types and the comment beside each), so the
README cannot disagree with the header it ships with; the byte offsets follow
the C layout rules of the LP64 targets the runtime is built for (x86-64,
aarch64: double and long long 8-byte aligned, int 4), which the Python
wrapper (`hopopt.codegen.onboard`) checks against the built library.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from hopopt.codegen.bundle import (
    BUILD_SCRIPT_NAME,
    CMAKE_NAME,
    CONFIG_NAME,
    GENERATED_NAME,
    LIBRARY_NAME,
    MANIFEST_NAME,
    REPLAY_NAME,
    TOOLCHAIN_NAME,
    build_steps,
)
from hopopt.params import Params

__all__ = ["README_NAME", "StructField", "parse_struct", "struct_size", "render_readme"]

README_NAME = "README.md"

_SIZES = {"double": 8, "int": 4, "long long": 8}
_FIELD = re.compile(r"^\s*(double|int|long long)\s+(\w+)(?:\[(\d+)\])?\s*;\s*(?:/\*(.*?)\*/)?\s*$")

# Meaning of the members hfa_runtime.hpp leaves without a comment (the Python diagnostic of the same name).
_UNCOMMENTED = {
    "stance_qp_iterations": "stance QP work: candidate active sets (exact build) or ProxSuite iterations (proxsuite build); 0 when not run",
    "propeller_qp_iterations": "propeller QP work: KKT solves (exact build) or ProxSuite iterations (proxsuite build); 0 when not run",
    "torque_bound_active": "1: a hip torque bound is active in the stance allocation",
    "friction_bound_active": "1: a friction-polygon row is active in the stance allocation",
    "thrust_bound_active": "1: a per-rotor thrust bound or the collective limit is active",
    "moment_saturated": "1: the roll/pitch moment hit its saturation (tau_rp_max)",
    "f_cz_scaled": "1: f_cz_des alone broke the torque bound and was scaled",
    "stance_qp_time_us": "us, wall time of the stance QP (0 when not run)",
    "propeller_qp_time_us": "us, wall time of the propeller QP (0 when not run)",
}


@dataclass(frozen=True)
class StructField:
    """One struct member: name, C type, element count (1 for a scalar), byte offset, the header's comment."""

    name: str
    ctype: str
    count: int
    offset: int
    comment: str


def parse_struct(header: str, tag: str) -> tuple[StructField, ...]:
    """The members of `typedef struct <tag> { ... } <tag>_t;` in `header`, with LP64 offsets.

    Raises ValueError when the struct is missing or holds a member this
    parser does not know (a type other than double / int / long long).
    """
    match = re.search(rf"typedef struct {tag} \{{(.*?)\}} {tag}_t;", header, re.DOTALL)
    if match is None:
        raise ValueError(f"hfa_runtime.hpp has no `typedef struct {tag} {{ ... }} {tag}_t;`")
    fields, offset = [], 0
    for line in match.group(1).splitlines():
        if not line.strip():
            continue
        member = _FIELD.match(line)
        if member is None:
            raise ValueError(f"hfa_runtime.hpp: cannot read the member line {line.strip()!r} of {tag}_t")
        ctype, name, count, comment = member.groups()
        size = _SIZES[ctype]
        offset = -(-offset // size) * size  # natural alignment
        fields.append(StructField(name, ctype, int(count or 1), offset, (comment or "").strip()))
        offset += size * int(count or 1)
    return tuple(fields)


def struct_size(fields: tuple[StructField, ...]) -> int:
    """sizeof of the struct: the end of its last member rounded up to its largest alignment."""
    end = fields[-1].offset + _SIZES[fields[-1].ctype] * fields[-1].count
    align = max(_SIZES[f.ctype] for f in fields)
    return -(-end // align) * align


def _table(fields: tuple[StructField, ...]) -> str:
    rows = ["| member | C type | shape | offset (bytes) | unit, frame, meaning |", "|---|---|---|---|---|"]
    for f in fields:
        shape = "scalar" if f.count == 1 else f"[{f.count}]"
        meaning = (f.comment or _UNCOMMENTED.get(f.name, "")).replace("|", "\\|")  # a pipe would end the cell
        rows.append(f"| `{f.name}` | `{f.ctype}` | {shape} | {f.offset} | {meaning} |")
    return "\n".join(rows)


def _codes(header: str, pattern: str) -> str:
    """The `#define HFA_... value /* comment */` lines of `header` whose name matches `pattern`, as a list."""
    rows = []
    for name, value, comment in re.findall(r"#define (HFA_\w+) \(?(-?\d+)\)?[ \t]*(?:/\*(.*?)\*/)?", header):
        if re.fullmatch(pattern, name):
            rows.append(f"- `{name}` = {value}" + (f": {comment.strip()}" if comment and comment.strip() else ""))
    if not rows:
        raise ValueError(f"hfa_runtime.hpp defines no {pattern} codes")
    return "\n".join(rows)


def render_readme(
    *, params: Params, fingerprint: str, runtime_header: str, proxsuite_version: str, eigen_version: str
) -> str:
    """README.md of the folder exported for `params` (the exported `hfa_runtime.hpp` text gives the structs)."""
    inputs = parse_struct(runtime_header, "hfa_inputs")
    outputs = parse_struct(runtime_header, "hfa_outputs")
    options = parse_struct(runtime_header, "hfa_options")
    size_in, size_out = struct_size(inputs), struct_size(outputs)
    rate = params.hfa.rate_hz
    steps = "\n".join(f"{k}. {step.label}" for k, step in enumerate(build_steps(True), start=1))
    return_codes = _codes(runtime_header, r"HFA_OK|HFA_FAULT|HFA_ERROR_\w+")
    fault_codes = _codes(runtime_header, r"HFA_FAULT_\w+")
    qp_codes = _codes(runtime_header, r"HFA_QP_\w+")
    phase_codes = _codes(runtime_header, r"HFA_PHASE_\w+")
    return f"""\
# Onboard HFA controller: `hfa_step` in C/C++

Written by `hopopt codegen` (the Python package `hopopt`) for the parameter file
`{Path(params.source_path).name}`; fingerprint `{fingerprint}` (the built library reports it:
`hfa_fingerprint()`). This folder builds on a machine with only a C99/C++17 compiler and GNU
binutils: no Python, no pip packages, no network.

It is the Hierarchical Force Allocation controller of "Propeller-Assisted Robust 3D Hopping
Robot with Hierarchical Force Allocation" (Sec. III: phase machine, vertical energy push, SO(3)
PD attitude moment, Raibert foot placement, leg-first stance force QP, residual propeller QP) as
one C call per control tick ({rate:g} Hz, every {1000.0 / rate:g} ms). The numeric core is CasADi's
generated C code of the very Functions the Python `hopopt.hfa.HFAController` evaluates, with the
parameters baked in as constants. The two QPs are solved, by default, by small exact solvers
written for them: the stance QP on the exact friction disk ||f_xy|| <= mu f_cz with the torque
half-planes (`hfa_disk_qp.hpp`) and the propeller QP with its box and collective rows
(`hfa_small_qp.hpp`), active-set enumerations with a fixed worst-case work bound, no heap.
`HFA_SOLVER=proxsuite sh build.sh` (CMake: `-DHFA_SOLVER=proxsuite`) builds the Python
controller's own sequence instead (`hfa_proxsuite_qp.hpp`: ProxSuite's dense solver, the
active-set polish, the disk finish); `hfa_solver()` names the build's. Either way `hfa_step`
matches the Python controller to rounding (differences of order 1e-12 N and N m in the tests, on
x86-64 and aarch64). The full API text is at the top of `hfa_runtime.hpp`.

## Files

| file | what |
|---|---|
| `{GENERATED_NAME}.c`, `{GENERATED_NAME}.h` | CasADi C code of the HFA Functions (C99) |
| `{CONFIG_NAME}` | constants of the parameter set (limits, defaults, sizes, fingerprint) |
| `hfa_runtime.hpp` | the C API (valid C and C++) |
| `hfa_runtime.cpp` | the runtime: glue, phase machine state, the two QPs |
| `hfa_disk_qp.hpp`, `hfa_small_qp.hpp` | the exact QP solvers of the default build (stance: friction disk; propeller: box + collective) |
| `hfa_proxsuite_qp.hpp` | the `HFA_SOLVER=proxsuite` path: ProxSuite dense QPs and the solution polish |
| `hfa_arena.h`, `hfa_arena.cpp` | the preallocated arena that keeps `hfa_step` off the heap |
| `hfa_replay.cpp`, `replay_support.hpp` | test driver: replays recorded inputs, counts heap allocations (not needed onboard) |
| `{BUILD_SCRIPT_NAME}`, `{CMAKE_NAME}`, `{TOOLCHAIN_NAME}` | the build (same flags in both) and a cross toolchain example |
| `third_party/` | ProxSuite {proxsuite_version} and Eigen {eigen_version} headers with their licenses (`third_party/README.md`) |
| `{MANIFEST_NAME}` | fingerprint, Function names, versions |

## Build

    sh {BUILD_SCRIPT_NAME}                               # -> {LIBRARY_NAME} and {REPLAY_NAME}
    CROSS_COMPILE=aarch64-linux-gnu- sh {BUILD_SCRIPT_NAME}   # cross: aarch64-linux-gnu-gcc, -g++, -objcopy
    CXX=clang++ CC=clang sh {BUILD_SCRIPT_NAME}             # any tools ($CC, $CXX, $OBJCOPY)
    HFA_REPLAY=0 sh {BUILD_SCRIPT_NAME}                     # the library only
    HFA_SOLVER=proxsuite sh {BUILD_SCRIPT_NAME}             # ProxSuite + polish instead of the exact QP solvers
    sh {BUILD_SCRIPT_NAME} clean

or with CMake (3.13 or later):

    cmake -S . -B build && cmake --build build
    cmake -S . -B build-aarch64 -DCMAKE_TOOLCHAIN_FILE={TOOLCHAIN_NAME} && cmake --build build-aarch64

`{BUILD_SCRIPT_NAME}` prints one line before each step:

{steps}

The flags are part of the match with the Python controller: `-ffp-contract=off` keeps the compiler
from fusing `a*b + c` into FMA instructions, so the generated code computes bit for bit what
CasADi's own evaluator computes (the QP data above all, on which the polished solutions alone
depend); `-DNDEBUG` drops Eigen's and ProxSuite's debug asserts. `CFLAGS` / `CXXFLAGS` are ignored;
`HFA_ARCH_FLAGS` (CMake: `-DHFA_ARCH_FLAGS=...`) adds flags to every compile, e.g.
`-march=native` (wider Eigen vectors, not portable). The objcopy step renames the allocation
calls of `hfa_runtime.o` (those of the Eigen/ProxSuite code inlined into it) to the arena of
`hfa_arena.h`, which serves ProxSuite's small temporaries inside `hfa_step` (proxsuite build; the
exact solvers make none); keep it when you compile these sources into a firmware image, or give
ProxSuite a real-time allocator. The replay
driver's link counts allocations with GNU ld's `--wrap`.

## Calling it

    hfa_options_t opt;  hfa_default_options(&opt);        /* propellers on, upright, Python's solver settings */
    hfa_workspace_t *ws = NULL;
    if (hfa_init(&ws, &opt) != HFA_OK) {{ ... }}           /* the only heap allocation */
    hfa_reset(ws, &first_inputs);                         /* optional: phase from the leg length, cold QPs */
    every {1000.0 / rate:g} ms:  rc = hfa_step(&in, &out, ws);   /* HFA_OK or HFA_FAULT: send out.tau_m, out.thrusts */
    hfa_free(ws);

Frames: W is the world frame (z up, gravity along -z); B is the body frame, fixed to the trunk at
its centre of mass. `R` is the rotation from B to W, stored row-major: `R[3*i + j]` = R_ij, so `R[0..2]` is
its first row. Hip angles `q` are those of the three 3-RSR leg motors; leg-foot vectors
(`p_foot`, `p_foot_des`) are in B. All units SI (angles in rad, times in s unless named `_us`).

### Inputs: `hfa_inputs_t` ({size_in} bytes, all doubles)

{_table(inputs)}

`h_des` = 0 selects the parameter default ({params.hfa.h_des:g} m; Python's `Command(h_des=None)`);
a negative `h_des` is a fault. `t` must not decrease between calls (`HFA_ERROR_TIME_DECREASED`).

### Outputs: `hfa_outputs_t` ({size_out} bytes)

Send `tau_m` (N m, to the hip motors) and `thrusts` (N, rotor thrust commands); the rest are the
Python controller's diagnostics (same names as `hopopt.hfa.controller.DIAGNOSTIC_KEYS`; the
`*_time_us` members are its `wall_*_time_us`).

{_table(outputs)}

### Options: `hfa_options_t`

{_table(options)}

### Codes

Return codes of `hfa_step` (and of `hfa_init` / `hfa_reset`, which return `HFA_OK` or an error):

{return_codes}

On `HFA_FAULT` the safe actuation was sent (zero hip torques, T_base/3 =
{params.robot.limits.T_base / 3.0:g} N per rotor, zero with the propellers disabled) because an
input or an intermediate was not finite, `h_des` was negative, the attitude estimate was not a
rotation (|R^T R - I| above 1e-4 or det R <= 0) or the hip angles do not assemble the leg
(`fault_code` says which); a negative code is API misuse
(`out`, if not NULL, still holds the safe actuation; the state is unchanged).

`fault_code` (`hfa_fault_reason(code)` gives the Python `fault_reason` string):

{fault_codes}

`stance_qp_status`, `propeller_qp_status` (`hopopt.hfa.QPStatus`):

{qp_codes}

`phase`:

{phase_codes}

## Replay driver and its file format

    ./{REPLAY_NAME} INPUTS OUTPUTS [--no-propellers] [--eps-abs X] [--max-iter N] [--reset-every K] [--repeat R]

runs `hfa_init` (default options changed by the flags), `hfa_reset` with the first record, then
`hfa_step` on every record in order (`--reset-every K`: `hfa_reset` again before every K-th;
`--repeat R`: the whole sequence R times, each from a reset), and prints one line

    steps=N init_allocations=A step_allocations=0 errors=0 median_us=... p99_us=... max_us=...

(`steps` counts every call over the repetitions; `step_allocations` the heap allocations inside
`hfa_reset` / `hfa_step`, 0 expected; `errors` the steps that returned a negative code; times of
the `hfa_step` calls, steady clock). Exit status 0, 1 when a file cannot be read or written or
`hfa_init` fails, 2 for bad arguments.

- `INPUTS`: `hfa_inputs_t` records back to back, no header: {size_in} bytes each (28 doubles, in
  the member order above), the target's native byte order (little-endian on x86-64 and aarch64).
  A trailing partial record is ignored.
- `OUTPUTS` (`-` for none): the `hfa_outputs_t` records ({size_out} bytes each, offsets above,
  ints 4 bytes, doubles 8, native byte order) of the last repetition, one per input record.

The layouts are those of x86-64 and aarch64 alike, so a file recorded on a PC replays on the
robot and back. From Python (`hopopt`): `hopopt.codegen.onboard.inputs_record(t, estimate,
command)` makes a record from the controller's arguments, `write_inputs_file(path, records)`
writes a file, `read_outputs_file(path)` reads the driver's output, `outputs_diagnostics(out)`
turns a record into the Python controller's diagnostics dict.

## Licenses

ProxSuite: BSD-2-Clause (`third_party/proxsuite/LICENSE`). Eigen: MPL-2.0, with a few files under
other terms listed in `third_party/eigen/NOTICE.md` (texts beside it).
"""
