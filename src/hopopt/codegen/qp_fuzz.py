"""The seeded QP-level comparison of the onboard twin's exact solvers with its ProxSuite reference (`runtime/hfa_qp_fuzz.cpp`).

The onboard HFA ("Propeller-Assisted Robust 3D Hopping Robot with
Hierarchical Force Allocation", Sec. III-C) solves its two QPs,
`eq:stance_force_qp` on the friction disk and `eq:prop_residual_lsq`, by
default with small exact solvers (`runtime/hfa_disk_qp.hpp`,
`runtime/hfa_small_qp.hpp`); the `HFA_SOLVER=proxsuite` build runs the Python
controller's sequence instead (ProxSuite dense, the active-set polish, the
disk finish). The harness draws plausible, infeasible and degenerate QPs of
both kinds, solves each both ways in one process and counts the
disagreements (outcome, or points farther apart than `tolerance` times
max(1, |x|_inf)); it also counts the branch each exact result took and the
largest work (candidates, Newton steps) against the documented bounds.

* `build_qp_harness(folder) -> Path`: compile it against an exported folder
  (its `hfa_config.h`, the solver headers and `third_party/`), cached by
  source hash in the folder;
* `run_qp_harness(harness, count=..., seed=...) -> dict`: run it, the JSON
  counts it prints (plus `wall_s`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import subprocess
import tempfile
import time
from pathlib import Path

from hopopt.codegen.bundle import CONFIG_NAME, EIGEN_INCLUDE, PROXSUITE_INCLUDE

__all__ = ["QP_HARNESS_SOURCE", "QPFuzzError", "build_qp_harness", "run_qp_harness"]

QP_HARNESS_SOURCE = Path(__file__).resolve().parent / "runtime" / "hfa_qp_fuzz.cpp"
_HEADERS = ("hfa_disk_qp.hpp", "hfa_small_qp.hpp", "hfa_proxsuite_qp.hpp", CONFIG_NAME)


class QPFuzzError(RuntimeError):
    """Compiling or running the QP harness failed; the message holds the command and its output."""


def build_qp_harness(folder, *, cxx: str | None = None) -> Path:
    """Compile `runtime/hfa_qp_fuzz.cpp` against the exported folder `folder`; returns the executable `hfa_qp_fuzz-<hash>` there.

    The flags are the runtime's (-O2 -ffp-contract=off -DNDEBUG). Raises
    FileNotFoundError when `folder` is not an exported folder (a header
    missing), QPFuzzError when compiling fails.
    """
    if not isinstance(folder, (str, Path)):
        raise TypeError(f"folder must be a path (got {type(folder).__name__})")
    folder = Path(folder).resolve()
    missing = [name for name in (*_HEADERS, f"{PROXSUITE_INCLUDE}/proxsuite/proxqp/dense/dense.hpp") if not (folder / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{folder} is not an exported onboard folder (missing {', '.join(missing)}); run export_onboard first")
    digest = hashlib.sha256(QP_HARNESS_SOURCE.read_bytes())
    for name in _HEADERS:
        digest.update((folder / name).read_bytes())
    target = folder / f"hfa_qp_fuzz-{digest.hexdigest()[:16]}"
    if target.is_file():
        return target
    compiler = cxx or os.environ.get("CXX") or "g++"
    with tempfile.TemporaryDirectory(dir=folder, prefix=".hfa_qp_fuzz.") as staging:
        staged = Path(staging) / "hfa_qp_fuzz"
        command = [
            *shlex.split(compiler), "-std=c++17", "-O2", "-ffp-contract=off", "-DNDEBUG", "-Wall", "-Wextra", f"-I{folder}",
            "-isystem", str(folder / PROXSUITE_INCLUDE), "-isystem", str(folder / EIGEN_INCLUDE),
            str(QP_HARNESS_SOURCE), "-o", str(staged), "-lm",
        ]
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            raise QPFuzzError(f"command failed ({result.returncode}): {shlex.join(command)}\n{result.stdout}{result.stderr}")
        os.replace(staged, target)  # atomic: concurrent builds never run a half-written file
    return target


def run_qp_harness(
    harness, *, count: int = 50_000, seed: int = 1, tolerance: float = 1e-9, max_iter: int = 200, corrupt: bool = False,
    timeout: float | None = 900.0,
) -> dict:
    """Run the QP harness on `count` stance and `count` propeller cases; returns its JSON counts plus `wall_s` (s).

    tolerance: the agreement bound (times max(1, |x|_inf)); max_iter:
    ProxSuite's in the reference; corrupt: perturb every 100th exact point
    by 1e-6 (tests of the harness). Raises ValueError for bad arguments.
    """
    if not isinstance(harness, (str, Path)) or not Path(harness).is_file():
        raise FileNotFoundError(f"QP harness {harness!r} not found (build it with build_qp_harness)")
    for name, value in (("count", count), ("seed", seed), ("max_iter", max_iter)):
        if isinstance(value, bool) or not isinstance(value, int) or value < (0 if name == "seed" else 1):
            raise ValueError(f"{name} must be a {'non-negative' if name == 'seed' else 'positive'} integer (got {value!r})")
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not tolerance > 0:
        raise ValueError(f"tolerance must be a positive number (got {tolerance!r})")
    if not isinstance(corrupt, bool):
        raise TypeError(f"corrupt must be a bool (got {type(corrupt).__name__})")
    command = [str(harness), "--count", str(count), "--seed", str(seed), "--tolerance", repr(float(tolerance)), "--max-iter", str(max_iter)]
    if corrupt:
        command.append("--corrupt")
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise QPFuzzError(f"command failed ({result.returncode}): {shlex.join(command)}\n{result.stdout}{result.stderr}")
    counts = json.loads(result.stdout)
    counts["wall_s"] = wall
    return counts
