"""The `machine` block of the benchmark results: what ran them, and how fast it was in the same run.

Every script in `benchmarks/` stores `"machine": machine_block()` in its JSON
and prints `header_line(block)` above its table, so that figures from two
machines (or from one machine under different load) can be compared. The
block holds:

* the CPU model (`/proc/cpuinfo` "model name", else the platform's
  processor string), the architecture, the logical core count
  (`os.cpu_count()`) and the cores this process may run on
  (`os.sched_getaffinity`), the OS, the Python version;
* the versions of numpy, scipy, casadi, proxsuite, pin (pinocchio), dask and
  hopopt (installed distributions; `None` if one is missing), and the
  thread-count environment variables that change BLAS timings;
* the load average (1, 5, 15 min) when the block was measured, i.e. at the
  start of the benchmark;
* two calibration figures, both the median of `repeats` (default 7) timings
  with `time.perf_counter_ns`:

  - `python_loop`: a fixed pure-Python loop, `total += i * i` for i below
    `iterations` (default 2 000 000), in ns per iteration; its `checksum` is
    the closed form (n - 1) n (2n - 1) / 6;
  - `compiled_kernel`: 100 chained 3x3 matrix products (the 101st power of a
    fixed rotation matrix) written as a CasADi SX Function and compiled to C
    by the package's own `hopopt.compiled.compiled` (gcc `-O1`, the
    compiled plant's flags, cached on disk), called in place through
    `BufferedCall` `calls` times (default 5000) per timing. `call_ns` is one
    call as Python sees it, `call_overhead_ns` the same for a compiled
    identity Function of the same size, `kernel_ns` their difference (the
    100 products themselves) and `ns_per_product` a hundredth of it.
    `compiled` is False when `compiled()` fell back to CasADi's virtual
    machine (no C compiler, or `HOPOPT_NO_JIT=1`): the figures then time the
    virtual machine. `max_abs_error_vs_numpy` compares its result with the
    same chain of products in numpy.

  Each also keeps every timing (`runs_*`) and the fastest (`*_min`; for the
  kernel, the fastest call less the fastest identity call): on a shared
  machine the median says how fast it was during this run, the minimum
  comes closer to what the hardware can do.

The block takes about a second (plus a one-time compilation of the two
kernels, a few seconds, on a machine's first use).

    python benchmarks/machine.py [--json PATH]
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from importlib import metadata

__all__ = [
    "FIELDS",
    "LIBRARIES",
    "calibrate_compiled_kernel",
    "calibrate_python_loop",
    "cpu_model",
    "header_line",
    "kernel_functions",
    "kernel_input",
    "machine_block",
    "numpy_kernel",
    "python_loop",
    "python_loop_checksum",
]

SCHEMA = 1
LOOP_ITERATIONS = 2_000_000
REPEATS = 7
KERNEL_PRODUCTS = 100
KERNEL_CALLS = 5000
# Distribution name -> key in the block (pinocchio is distributed as "pin").
LIBRARIES = {"numpy": "numpy", "scipy": "scipy", "casadi": "casadi", "proxsuite": "proxsuite",
             "pin": "pinocchio", "dask": "dask", "hopopt": "hopopt"}  # fmt: skip
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# Every key of the block and of its two calibration entries (the tests check them).
FIELDS = ("schema", "measured_at_utc", "cpu_model", "arch", "logical_cores", "affinity_cores", "os", "python",
          "python_implementation", "libraries", "thread_env", "load_average_start", "python_loop",
          "compiled_kernel", "summary")  # fmt: skip
PYTHON_LOOP_FIELDS = ("ns_per_iter", "ns_per_iter_min", "runs_ns_per_iter", "iterations", "repeats", "checksum",
                      "statement")
KERNEL_FIELDS = ("call_ns", "call_overhead_ns", "kernel_ns", "kernel_ns_min", "ns_per_product", "runs_call_ns",
                 "runs_call_overhead_ns", "products", "calls", "repeats", "compiled", "max_abs_error_vs_numpy",
                 "description")  # fmt: skip


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


# --------------------------------------------------------------------------- #
# The machine
# --------------------------------------------------------------------------- #


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's "model name" from `/proc/cpuinfo` (or from the text `cpuinfo`), else the platform's name for it.

    Falls back to the "Hardware" or "Processor" lines (some ARM kernels),
    then `platform.processor()`, then `platform.machine()`.
    """
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as stream:
                cpuinfo = stream.read()
        except OSError:
            cpuinfo = ""
    elif not isinstance(cpuinfo, str):
        raise ValueError(f"cpuinfo must be the text of /proc/cpuinfo, got {type(cpuinfo).__name__}")
    found = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        key, value = key.strip().lower(), value.strip()
        if sep and value and key not in found:
            found[key] = value
    for key in ("model name", "hardware", "processor"):
        value = found.get(key)
        if value and not value.isdigit():  # x86's "processor : 0" is an index, not a name
            return value
    return platform.processor() or platform.machine() or "unknown"


def _library_versions() -> dict:
    versions = {}
    for distribution, key in LIBRARIES.items():
        try:
            versions[key] = metadata.version(distribution)
        except metadata.PackageNotFoundError:
            versions[key] = None
    return versions


def _affinity_cores() -> int | None:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on macOS / Windows
        return None


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


# --------------------------------------------------------------------------- #
# Calibration (a): a fixed pure-Python loop
# --------------------------------------------------------------------------- #


def python_loop(iterations: int) -> int:
    """The calibration loop: the sum of i * i for i in range(iterations)."""
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer, got {iterations!r}")
    total = 0
    for i in range(iterations):
        total += i * i
    return total


def python_loop_checksum(iterations: int) -> int:
    """Closed form of `python_loop(iterations)`: (n - 1) n (2n - 1) / 6."""
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer, got {iterations!r}")
    n = iterations
    return (n - 1) * n * (2 * n - 1) // 6


def calibrate_python_loop(iterations: int = LOOP_ITERATIONS, repeats: int = REPEATS) -> dict:
    """Median over `repeats` of the ns per iteration of `python_loop(iterations)`."""
    _positive_int(iterations, "iterations")
    _positive_int(repeats, "repeats")
    runs, checksum = [], None
    for _ in range(repeats):
        start = time.perf_counter_ns()
        checksum = python_loop(iterations)
        runs.append((time.perf_counter_ns() - start) / iterations)
    if checksum != python_loop_checksum(iterations):  # cannot happen; a broken interpreter would say so here
        raise RuntimeError(f"python loop checksum {checksum} != closed form {python_loop_checksum(iterations)}")
    return {
        "ns_per_iter": statistics.median(runs),
        "ns_per_iter_min": min(runs),
        "runs_ns_per_iter": runs,
        "iterations": iterations,
        "repeats": repeats,
        "checksum": checksum,
        "statement": "total += i * i for i in range(iterations)",
    }


# --------------------------------------------------------------------------- #
# Calibration (b): a fixed compiled kernel
# --------------------------------------------------------------------------- #


def kernel_input():
    """The fixed 3x3 input matrix: the rotation Rz(0.3) Ry(0.2) Rx(0.1) (its powers stay bounded)."""
    import numpy as np

    def axis(k, angle):
        c, s = math.cos(angle), math.sin(angle)
        i, j = [(1, 2), (2, 0), (0, 1)][k]
        R = np.eye(3)
        R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
        return R

    return axis(2, 0.3) @ axis(1, 0.2) @ axis(0, 0.1)


def numpy_kernel(matrix, products: int = KERNEL_PRODUCTS):
    """The kernel in numpy: P = M, then `products` times P = P @ M (M to the power products + 1)."""
    import numpy as np

    _positive_int(products, "products")
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        raise ValueError(f"the kernel's input must be a finite 3x3 matrix, got shape {matrix.shape}")
    P = matrix.copy()
    for _ in range(products):
        P = P @ matrix
    return P


def kernel_functions(products: int = KERNEL_PRODUCTS):
    """(kernel, identity): CasADi SX Functions of one 9-vector (a 3x3 matrix, column-major) to another.

    `kernel` computes `numpy_kernel`'s chain of `products` 3x3 products;
    `identity` returns its input (the same call, no work: the call overhead).
    """
    import casadi as ca

    _positive_int(products, "products")
    x = ca.SX.sym("m", 9)
    M = ca.reshape(x, 3, 3)
    P = M
    for _ in range(products):
        P = ca.mtimes(P, M)
    kernel = ca.Function(f"hopopt_calib_mat3_chain{products}", [x], [ca.reshape(P, 9, 1)])
    identity = ca.Function("hopopt_calib_identity9", [x], [x * 1])
    return kernel, identity


def _time_calls(call, calls: int, repeats: int) -> list[float]:
    runs = []
    for _ in range(repeats):
        start = time.perf_counter_ns()
        for _ in range(calls):
            call()
        runs.append((time.perf_counter_ns() - start) / calls)
    return runs


def calibrate_compiled_kernel(products: int = KERNEL_PRODUCTS, calls: int = KERNEL_CALLS, repeats: int = REPEATS) -> dict:
    """The kernel compiled by `hopopt.compiled.compiled`, timed through `BufferedCall` (see the module docstring)."""
    import numpy as np

    from hopopt.compiled import BufferedCall, compiled

    _positive_int(products, "products")
    _positive_int(calls, "calls")
    _positive_int(repeats, "repeats")
    kernel_sx, identity_sx = kernel_functions(products)
    kernel_fn, identity_fn = compiled(kernel_sx), compiled(identity_sx)
    is_compiled = kernel_fn is not kernel_sx and identity_fn is not identity_sx
    kernel, identity = BufferedCall(kernel_fn), BufferedCall(identity_fn)
    matrix = kernel_input()
    kernel.arg[:] = matrix.reshape(-1, order="F")
    identity.arg[:] = kernel.arg
    result = kernel().reshape(3, 3, order="F").copy()
    error = float(np.max(np.abs(result - numpy_kernel(matrix, products))))
    identity()
    call_runs, overhead_runs = [], []
    # Interleaved, so that a slow spell of a shared machine lands on both.
    for _ in range(repeats):
        call_runs += _time_calls(kernel, calls, 1)
        overhead_runs += _time_calls(identity, calls, 1)
    call_ns, overhead_ns = statistics.median(call_runs), statistics.median(overhead_runs)
    kernel_ns = max(call_ns - overhead_ns, 0.0)
    return {
        "call_ns": call_ns,
        "call_overhead_ns": overhead_ns,
        "kernel_ns": kernel_ns,
        "kernel_ns_min": max(min(call_runs) - min(overhead_runs), 0.0),
        "ns_per_product": kernel_ns / products,
        "runs_call_ns": call_runs,
        "runs_call_overhead_ns": overhead_runs,
        "products": products,
        "calls": calls,
        "repeats": repeats,
        "compiled": bool(is_compiled),
        "max_abs_error_vs_numpy": error,
        "description": f"{products} chained 3x3 products (CasADi SX -> C via hopopt.compiled.compiled, "
                       "gcc -O1) called through BufferedCall; kernel_ns = call_ns - call_overhead_ns (identity)",
    }  # fmt: skip


# --------------------------------------------------------------------------- #
# The block
# --------------------------------------------------------------------------- #


def machine_block(iterations: int = LOOP_ITERATIONS, repeats: int = REPEATS, calls: int = KERNEL_CALLS,
                  products: int = KERNEL_PRODUCTS) -> dict:  # fmt: skip
    """The `machine` block (see the module docstring); JSON-serializable. Call it at the start of a benchmark."""
    for value, name in ((iterations, "iterations"), (repeats, "repeats"), (calls, "calls"), (products, "products")):
        _positive_int(value, name)
    load = _load_average()  # first: the load the benchmark starts under, before the calibration adds to it
    block = {
        "schema": SCHEMA,
        "measured_at_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "cpu_model": cpu_model(),
        "arch": platform.machine(),
        "logical_cores": os.cpu_count(),
        "affinity_cores": _affinity_cores(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "libraries": _library_versions(),
        "thread_env": {name: os.environ.get(name) for name in THREAD_VARIABLES},
        "load_average_start": load,
        "python_loop": calibrate_python_loop(iterations, repeats),
        "compiled_kernel": calibrate_compiled_kernel(products, calls, repeats),
    }
    block["summary"] = header_line(block)
    return block


def header_line(block: dict) -> str:
    """One line for a benchmark's printed header: CPU, cores, the two calibration figures, the load at start."""
    if not isinstance(block, dict):
        raise ValueError(f"expected a machine block (dict), got {type(block).__name__}")
    try:
        loop, kernel = block["python_loop"], block["compiled_kernel"]
        cores, affinity, cpu = block["logical_cores"], block["affinity_cores"], block["cpu_model"]
        loop_ns, kernel_ns, overhead_ns = loop["ns_per_iter"], kernel["kernel_ns"], kernel["call_overhead_ns"]
        products, is_compiled, load = kernel["products"], kernel["compiled"], block["load_average_start"]
    except (KeyError, TypeError) as err:
        raise ValueError(f"not a machine block: missing {err}") from None
    used = f"{affinity} of {cores}" if affinity is not None and affinity != cores else f"{cores}"
    kind = "compiled" if is_compiled else "CasADi-VM (no compiler)"
    load_text = "n/a" if not load else f"{load[0]:.2f}"
    return (f"machine: {cpu}, {used} cores, python loop {loop_ns:.1f} ns/iter, {kind} 3x3 kernel {kernel_ns:.0f} ns "
            f"({products} products, + {overhead_ns:.0f} ns per call), load {load_text} at start")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description="Print the machine block of the benchmark results (JSON).")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the block to this JSON file")
    parser.add_argument("--iterations", type=int, default=LOOP_ITERATIONS,
                        help=f"python loop iterations (default {LOOP_ITERATIONS}; keep it to compare machines)")
    parser.add_argument("--repeats", type=int, default=REPEATS, help=f"timings per figure, median kept (default {REPEATS})")
    parser.add_argument("--calls", type=int, default=KERNEL_CALLS, help=f"kernel calls per timing (default {KERNEL_CALLS})")
    args = parser.parse_args(argv)
    try:
        block = machine_block(iterations=args.iterations, repeats=args.repeats, calls=args.calls)
    except ValueError as err:
        parser.error(str(err))
    print(block["summary"], file=sys.stderr)
    print(json.dumps(block, indent=2))
    if args.json:
        from hopopt.fileio import write_json_atomically

        print(f"wrote {write_json_atomically(args.json, block)}", file=sys.stderr)
    return 0
