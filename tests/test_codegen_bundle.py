"""The exported onboard folder is portable: it builds without Python, natively and for aarch64, and replays like Python.

One `hopopt codegen --out DIR` (a subprocess, its stdout a pipe) exports and
builds the folder; a copy of its sources is built again in a fresh folder
with an empty environment (`env -i PATH=/usr/bin:/bin bash build.sh`) and
another is cross-compiled for aarch64 with Debian's `aarch64-linux-gnu-g++`
through the folder's CMakeLists.txt and toolchain file; both replay drivers
(the aarch64 one under `qemu-aarch64`) replay the inputs the Python
`HFAController` saw in a short closed-loop run and must give its torques
and thrusts to 1e-9. Alongside the codegen run, a second subprocess builds
the onboard library into an empty cache (`OnboardHFAController` on first
use), which must say so in one line on stderr, and nothing the second time.

The compiles dominate (four of hfa_runtime.cpp, ~20-30 s each), so they run
two at a time, once per module. The aarch64 test needs the cross compiler,
QEMU user mode, cmake and make: it skips without them, except under CI=1
(`.ci/run` installs them), where it fails.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hopopt.codegen import OnboardHFA
from hopopt.codegen.bundle import BUILD_OUTPUTS, BUILD_STEPS, LIBRARY_NAME, REPLAY_NAME, TOOLCHAIN_NAME
from hopopt.codegen.onboard import HFAInputs, HFAOutputs, inputs_record, outputs_diagnostics, read_outputs_file, write_inputs_file
from hopopt.codegen.readme import parse_struct, struct_size
from hopopt.hfa import DIAGNOSTIC_KEYS, HFAController

TOLERANCE = 1e-9  # N m and N
CLEAN_PATH = "/usr/bin:/bin"
CROSS_TOOLS = ("aarch64-linux-gnu-gcc", "aarch64-linux-gnu-g++", "aarch64-linux-gnu-objcopy", "qemu-aarch64", "cmake", "make")
AARCH64_SYSROOT = Path("/usr/aarch64-linux-gnu")
EM_AARCH64 = 183  # ELF e_machine
DISCRETE_KEYS = (
    "phase", "touchdown", "liftoff", "stance_qp_status", "propeller_qp_status", "torque_bound_active",
    "friction_bound_active", "thrust_bound_active", "moment_saturated", "f_cz_scaled", "fault", "fault_reason", "fallback",
    "polish_failed",
)


def _missing_cross_tools() -> list[str]:
    missing = [tool for tool in CROSS_TOOLS if shutil.which(tool, path=CLEAN_PATH) is None]
    if not (AARCH64_SYSROOT / "lib").is_dir():
        missing.append(str(AARCH64_SYSROOT / "lib"))
    return missing


# --------------------------------------------------------------------------- #
# Fixtures: the recorded inputs, the codegen and first-use runs, the two clean builds
# --------------------------------------------------------------------------- #


class _Recorder:
    """Controller wrapper that records the step inputs the simulator hands the Python controller."""

    def __init__(self, controller):
        self.controller = controller
        self.rate_hz = controller.rate_hz
        self.steps = []

    def reset(self, estimate):
        self.controller.reset(estimate)

    def step(self, t, estimate, command):
        self.steps.append((t, estimate, command))
        return self.controller.step(t, estimate, command)


@pytest.fixture(scope="module")
def recorded(params, tmp_path_factory):
    """A short closed loop (indoor, SRB plant, 1.5 s): its inputs file and the Python controller's outputs on it.

    The reference is a fresh `HFAController` driven as `hfa_replay` drives
    the C step: reset from the first record, then every record in order.
    """
    from hopopt.sim import simulate

    recorder = _Recorder(HFAController(params))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        simulate(params, "indoor", recorder, duration=1.5, progress=False)
    steps = recorder.steps
    python = HFAController(params)
    python.reset(steps[0][1])
    outputs = []
    for t, estimate, command in steps:
        actuation = python.step(t, estimate, command)
        outputs.append((actuation.tau_m, actuation.thrusts, actuation.diagnostics))
    path = tmp_path_factory.mktemp("replay") / "inputs.bin"
    assert write_inputs_file(path, [inputs_record(t, e, c) for t, e, c in steps]) == len(steps)
    phases = {d["phase"] for _, _, d in outputs}
    assert phases == {0, 1}, "the run must cover flight and stance"
    return SimpleNamespace(path=path, outputs=outputs)


def _no_tty_environment(**extra) -> dict:
    environment = {k: v for k, v in os.environ.items() if k not in ("HOPOPT_CACHE_DIR", "XDG_CACHE_HOME")}
    environment.update(extra)
    return environment


_FIRST_USE = "from hopopt.codegen import OnboardHFAController; from hopopt.params import load; OnboardHFAController(load())"


@pytest.fixture(scope="module")
def codegen_run(tmp_path_factory, request):
    """`hopopt codegen --out DIR` and a first-use OnboardHFAController, both subprocesses with pipes (no TTY), at once.

    Each codegen stdout line is stored with what existed in DIR when it was
    read: a step line that arrives before its step's output exists was
    flushed before the step ran. While both compile, the closed loop is
    recorded here.
    """
    root = tmp_path_factory.mktemp("codegen")
    out, cache = root / "bundle", root / "cache"
    codegen = subprocess.Popen(
        [sys.executable, "-m", "hopopt.cli", "codegen", "--out", str(out)],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_no_tty_environment(),
    )
    first_use = subprocess.Popen(
        [sys.executable, "-c", _FIRST_USE],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=_no_tty_environment(HOPOPT_CACHE_DIR=str(cache)),
    )
    lines: list[tuple[str, set[str]]] = []

    def read():
        for line in codegen.stdout:
            present = {name for name in ("hfa_runtime_raw.o", LIBRARY_NAME) if (out / name).exists()}
            lines.append((line.rstrip("\n"), present))

    reader = threading.Thread(target=read)
    reader.start()
    try:
        request.getfixturevalue("recorded")  # overlaps the compiles
    finally:
        reader.join()
        codegen_stderr = codegen.stderr.read()
        codegen.wait()
        first_stdout, first_stderr = first_use.communicate()
    assert codegen.returncode == 0, codegen_stderr
    assert first_use.returncode == 0, first_stderr
    second = subprocess.run(
        [sys.executable, "-c", _FIRST_USE], stdin=subprocess.DEVNULL, capture_output=True, text=True,
        env=_no_tty_environment(HOPOPT_CACHE_DIR=str(cache)),
    )
    assert second.returncode == 0, second.stderr
    return SimpleNamespace(
        out=out, lines=lines, cache=cache, first_stdout=first_stdout, first_stderr=first_stderr, second=second,
    )


def _copy_sources(bundle: Path, target: Path) -> Path:
    """The exported folder without anything a build wrote (what a user would copy to the robot)."""
    shutil.copytree(bundle, target, ignore=shutil.ignore_patterns(*BUILD_OUTPUTS))
    assert not any((target / name).exists() for name in BUILD_OUTPUTS)
    return target


@pytest.fixture(scope="module")
def clean_builds(codegen_run, tmp_path_factory):
    """The folder copied twice to fresh places and built there without Python: natively by build.sh, for aarch64 by CMake.

    Both builds run at once with an empty environment (`env -i
    PATH=/usr/bin:/bin`). The aarch64 build is skipped (None, with the reason)
    when its tools are missing.
    """
    root = tmp_path_factory.mktemp("clean")
    native = _copy_sources(codegen_run.out, root / "native")
    missing = _missing_cross_tools()
    clean = ["env", "-i", f"PATH={CLEAN_PATH}"]
    start = time.perf_counter()
    native_build = subprocess.Popen(
        [*clean, "bash", "build.sh"], cwd=native, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )
    cross = cross_build = None
    if not missing:
        cross = _copy_sources(codegen_run.out, root / "aarch64")
        script = f"cmake -S . -B build -DCMAKE_TOOLCHAIN_FILE={TOOLCHAIN_NAME} && cmake --build build"
        cross_build = subprocess.Popen(
            [*clean, "sh", "-c", script], cwd=cross, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True,
        )
    logs, seconds = {}, {}

    def finish(name, process):
        logs[name] = process.communicate()[0]
        seconds[name] = time.perf_counter() - start  # reported, not asserted

    waiters = [threading.Thread(target=finish, args=(name, process)) for name, process in (("native", native_build), ("aarch64", cross_build)) if process]
    for waiter in waiters:
        waiter.start()
    for waiter in waiters:
        waiter.join()
    assert native_build.returncode == 0, logs["native"]
    if cross_build is not None:
        assert cross_build.returncode == 0, logs["aarch64"]
    print("clean builds (concurrent, wall s): " + ", ".join(f"{name} {value:.0f}" for name, value in seconds.items()))
    return SimpleNamespace(native=native, native_log=logs["native"], cross=cross, cross_log=logs.get("aarch64", ""), missing=missing)


def _replay(command: list[str], recorded, out_path: Path) -> list[HFAOutputs]:
    result = subprocess.run([*command, str(recorded.path), str(out_path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    stats = dict(item.split("=") for item in result.stdout.split())
    assert int(stats["steps"]) == len(recorded.outputs) and int(stats["errors"]) == 0
    assert int(stats["step_allocations"]) == 0, result.stdout
    return read_outputs_file(out_path)


def _assert_matches_python(replayed: list[HFAOutputs], recorded, label: str) -> float:
    assert len(replayed) == len(recorded.outputs)
    worst = 0.0
    for k, (out, (tau, thrusts, d_py)) in enumerate(zip(replayed, recorded.outputs)):
        d_c = outputs_diagnostics(out)
        worst = max(worst, float(np.max(np.abs(np.array(out.tau_m[:]) - tau))), float(np.max(np.abs(np.array(out.thrusts[:]) - thrusts))))
        for key in DISCRETE_KEYS:
            assert d_c[key] == d_py[key], f"{label} tick {k}: {key} {d_c[key]!r} != {d_py[key]!r}"
        for key in DIAGNOSTIC_KEYS:
            if key in DISCRETE_KEYS or key.startswith("wall_") or key.endswith("iterations"):
                continue
            a, b = np.asarray(d_py[key], dtype=float), np.asarray(d_c[key], dtype=float)
            assert np.all(np.abs(a - b) <= TOLERANCE * max(1.0, float(np.max(np.abs(a))))), f"{label} tick {k}: {key} {a} != {b}"
    assert worst <= TOLERANCE, f"{label}: largest torque/thrust difference {worst:.3e}"
    return worst


# --------------------------------------------------------------------------- #
# A. The portable folder
# --------------------------------------------------------------------------- #


def test_bundle_holds_its_headers_licenses_and_relative_build(codegen_run):
    out = codegen_run.out
    for name in ("build.sh", "CMakeLists.txt", TOOLCHAIN_NAME, "README.md", "hfa_manifest.json"):
        assert (out / name).is_file(), name
    third = out / "third_party"
    assert (third / "proxsuite/include/proxsuite/proxqp/dense/dense.hpp").is_file()
    assert (third / "eigen/include/Eigen/Core").is_file()
    # Every architecture's Eigen packet math came along (the folder cross-compiles), not only this machine's.
    for arch in ("SSE", "AVX", "NEON", "AltiVec"):
        assert (third / f"eigen/include/Eigen/src/Core/arch/{arch}/PacketMath.h").is_file(), arch
    assert "BSD 2-Clause" in (third / "proxsuite/LICENSE").read_text()
    assert (third / "eigen/COPYING.MPL2").read_text().startswith("Mozilla Public License Version 2.0")
    notice = (third / "eigen/NOTICE.md").read_text()
    if "LGPL-2.1" in notice:
        assert "GNU LESSER GENERAL PUBLIC LICENSE" in (third / "eigen/COPYING.LGPL").read_text()
    if "Apache-2.0" in notice:
        assert "Apache License" in (third / "eigen/COPYING.APACHE").read_text()
    # Relative paths only: nothing points back into this machine's Python environment or the export folder.
    forbidden = [str(out), str(out.resolve()), sys.prefix, "site-packages", str(Path.home())]
    for name in ("build.sh", "CMakeLists.txt", TOOLCHAIN_NAME, "README.md", "hfa_manifest.json", "hfa_config.h"):
        text = (out / name).read_text()
        for word in forbidden:
            assert word not in text, f"{name} mentions {word}"
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file() and p.name not in BUILD_OUTPUTS)
    headers = sum(1 for p in third.glob("*/include/**/*") if p.is_file())
    print(f"bundle: {size / 1e6:.1f} MB of sources and headers, {headers} header files in third_party")
    assert size < 20e6


def test_export_replaces_third_party_whole_and_refuses_a_file_there(params, tmp_path):
    """A second export into the same folder swaps third_party/ as one folder (no leftovers); a file in its place is refused."""
    from hopopt.codegen import export_onboard

    folder = tmp_path / "bundle"
    first = export_onboard(params, folder)
    stale = folder / "third_party" / "eigen" / "include" / "stale.h"
    stale.write_text("/* from an older export */\n")
    second = export_onboard(params, folder)
    assert not stale.exists() and len(second.third_party) == len(first.third_party)
    assert sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) == []
    assert all(path.is_file() for path in (*second.files, *second.third_party))
    other = tmp_path / "other"
    other.mkdir()
    (other / "third_party").write_text("not a folder")
    with pytest.raises(ValueError, match="third_party exists and is not a folder"):
        export_onboard(params, other)


def test_readme_documents_the_structs_the_library_has(codegen_run):
    """README.md's tables come from the exported header; their offsets and sizes are the ctypes mirror's (and the library's)."""
    readme = (codegen_run.out / "README.md").read_text()
    header = (codegen_run.out / "hfa_runtime.hpp").read_text()
    for tag, structure in (("hfa_inputs", HFAInputs), ("hfa_outputs", HFAOutputs)):
        fields = parse_struct(header, tag)
        # (the wrapper names the C *_time_us members as the diagnostics: wall_*_time_us)
        assert [f.name for f in fields] == [name.removeprefix("wall_") for name, _ in structure._fields_]
        assert [f.offset for f in fields] == [getattr(structure, name).offset for name, _ in structure._fields_]
        assert struct_size(fields) == ctypes.sizeof(structure)
        assert f"`{tag}_t` ({ctypes.sizeof(structure)} bytes" in readme
        for f in fields:
            assert re.search(rf"^\| `{f.name}` \| `{f.ctype}` \| [^|]+ \| {f.offset} \|", readme, re.M), f.name
    for words in ("row-major", "body frame", "world frame", "hfa_replay INPUTS OUTPUTS", "N m", "fault_code"):
        assert words in readme, words


def test_clean_native_build_from_a_copy_replays_like_python(clean_builds, recorded, tmp_path):
    """A copy built by build.sh under `env -i PATH=/usr/bin:/bin` gives the Python controller's outputs to 1e-9."""
    log = clean_builds.native_log
    labels = [line for line in log.splitlines() if line.startswith("build.sh: [")]
    assert len(labels) == len(BUILD_STEPS)
    replayed = _replay([str(clean_builds.native / REPLAY_NAME)], recorded, tmp_path / "native.bin")
    worst = _assert_matches_python(replayed, recorded, "native")
    print(f"native clean build: {len(replayed)} ticks, largest torque/thrust difference {worst:.2e}")


def test_aarch64_cross_build_replays_like_python_under_qemu(clean_builds, recorded, tmp_path):
    """The same folder cross-compiled with aarch64-linux-gnu-g++ (CMake toolchain file), run by qemu-aarch64: 1e-9 again."""
    if clean_builds.missing:
        reason = f"cross tools missing: {', '.join(clean_builds.missing)} (apt-get install -y g++-aarch64-linux-gnu qemu-user cmake make)"
        if os.environ.get("CI"):
            pytest.fail(f"{reason}; .ci/run installs them")
        print(f"skipping: {reason}")
        pytest.skip(reason)
    replay = clean_builds.cross / "build" / REPLAY_NAME
    library = clean_builds.cross / "build" / LIBRARY_NAME
    for binary in (replay, library):
        header = binary.read_bytes()[:20]
        assert header[:4] == b"\x7fELF" and int.from_bytes(header[18:20], "little") == EM_AARCH64, f"{binary} is not aarch64"
    replayed = _replay(["qemu-aarch64", "-L", str(AARCH64_SYSROOT), str(replay)], recorded, tmp_path / "aarch64.bin")
    worst = _assert_matches_python(replayed, recorded, "aarch64")
    print(f"aarch64 cross build under qemu: {len(replayed)} ticks, largest torque/thrust difference {worst:.2e}")


# --------------------------------------------------------------------------- #
# B. Nothing silent
# --------------------------------------------------------------------------- #


def test_codegen_announces_each_step_before_it_runs_without_a_tty(codegen_run):
    """Every step line reaches a pipe before the step's product exists: printed first and flushed."""
    lines = codegen_run.lines
    text = [line for line, _ in lines]

    def index(fragment):
        found = [k for k, line in enumerate(text) if fragment in line]
        assert found, f"no line with {fragment!r} in:\n" + "\n".join(text)
        return found[0]

    generating = index("generating the C code")
    assert index("copying") > generating
    # The slow step (tens of seconds): its line was in the pipe long before its object file existed.
    # (The short steps' windows are too brief to check this way on a loaded machine; they use the same code.)
    runtime = index("compiling hfa_runtime.cpp")
    assert "hfa_runtime_raw.o" not in lines[runtime][1]
    order = [index(step.label) for step in BUILD_STEPS]
    assert order == sorted(order) and order[0] > index("copying")
    assert index("library:") > order[-1]


def test_first_use_compile_says_so_once_on_stderr(codegen_run):
    lines = [line for line in codegen_run.first_stderr.splitlines() if line.strip()]
    announced = [line for line in lines if line.startswith("compiling the onboard HFA library")]
    assert len(announced) == 1, codegen_run.first_stderr
    match = re.fullmatch(r"compiling the onboard HFA library \(first use, cached in (.+)\) \.\.\.", announced[0])
    assert match, announced[0]
    folder = Path(match.group(1))
    # The cache folder of these sources: <cache>/codegen/<fingerprint>, holding the library that reports it.
    assert folder.parent == codegen_run.cache / "codegen" and re.fullmatch(r"[0-9a-f]{64}", folder.name)
    assert OnboardHFA(folder / LIBRARY_NAME).fingerprint == folder.name
    assert (folder / REPLAY_NAME).is_file() and (folder / "build.sh").is_file()
    assert codegen_run.first_stdout == ""
    # Cached: nothing at all.
    assert codegen_run.second.stderr == "" and codegen_run.second.stdout == ""


def test_build_selects_the_qp_solvers_and_refuses_unknown_ones(codegen_run, tmp_path):
    """HFA_SOLVER of build.sh (exact by default, or proxsuite) and of CMake; an unknown name stops before any compile."""
    folder = _copy_sources(codegen_run.out, tmp_path / "copy")
    result = subprocess.run(["sh", "build.sh"], cwd=folder, env={"PATH": CLEAN_PATH, "HFA_SOLVER": "osqp"}, capture_output=True, text=True)
    assert result.returncode == 2 and "HFA_SOLVER must be exact or proxsuite (got osqp)" in result.stderr
    assert not any((folder / name).exists() for name in BUILD_OUTPUTS)
    script = (folder / "build.sh").read_text()
    assert 'HFA_SOLVER="${HFA_SOLVER:-exact}"' in script and "proxsuite) HFA_SOLVER_FLAGS=-DHFA_SOLVER_PROXSUITE=1" in script
    cmake = (folder / "CMakeLists.txt").read_text()
    assert 'set(HFA_SOLVER "exact" CACHE STRING' in cmake and "target_compile_definitions(hfa_runtime_raw PRIVATE HFA_SOLVER_PROXSUITE=1)" in cmake
    if shutil.which("cmake", path=CLEAN_PATH) is not None:
        configured = subprocess.run(
            ["cmake", "-S", ".", "-B", "build-bad", "-DHFA_SOLVER=osqp"], cwd=folder, env={"PATH": CLEAN_PATH},
            capture_output=True, text=True,
        )
        assert configured.returncode != 0 and "HFA_SOLVER must be exact or proxsuite (got osqp)" in configured.stderr
    # The library hopopt codegen built (default) says which solvers it has.
    assert OnboardHFA(codegen_run.out / LIBRARY_NAME).solver == "exact"
