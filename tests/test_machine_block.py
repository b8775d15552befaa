"""The `machine` block of the benchmark results (`hopopt.benchmarking`) and its place in every benchmark's JSON.

Nothing here asserts a time: the tests check the block's structure and the
invariants of its calibration (the Python loop's checksum is its closed
form, the compiled kernel computes what numpy does), that bad input is
refused, and that each script in `benchmarks/` prints the header line and
stores the block beside its existing keys. The benchmarks' own measurements
are replaced by stand-ins there (except the HFA step, run for 0.1 s), so no
benchmark is run for real.
"""

from __future__ import annotations

import json
import os
import runpy
import shutil
import statistics
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import hopopt
from hopopt import benchmarking as bm
from hopopt.compiled import BufferedCall, compiled

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def small_block():
    """A block measured with small counts (the defaults take about a second)."""
    return bm.machine_block(iterations=2000, repeats=3, calls=20)


# --------------------------------------------------------------------------- #
# Calibration (a): the Python loop
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("n", [0, 1, 2, 3, 10, 1000, 123_457])
def test_python_loop_checksum_is_the_closed_form(n):
    assert bm.python_loop(n) == bm.python_loop_checksum(n) == sum(i * i for i in range(n))


def test_python_loop_closed_form_at_the_default_count():
    n = bm.LOOP_ITERATIONS
    assert bm.python_loop_checksum(n) == (n - 1) * n * (2 * n - 1) // 6 == 2_666_664_666_667_000_000


@pytest.mark.parametrize("bad", [-1, 1.5, True, "10", None])
def test_python_loop_rejects_bad_counts(bad):
    with pytest.raises(ValueError):
        bm.python_loop(bad)
    with pytest.raises(ValueError):
        bm.python_loop_checksum(bad)


def test_python_loop_calibration_structure():
    loop = bm.calibrate_python_loop(iterations=500, repeats=5)
    assert set(loop) == set(bm.PYTHON_LOOP_FIELDS)
    assert loop["checksum"] == bm.python_loop_checksum(500)
    assert len(loop["runs_ns_per_iter"]) == loop["repeats"] == 5
    assert loop["ns_per_iter"] == statistics.median(loop["runs_ns_per_iter"])
    assert loop["ns_per_iter_min"] == min(loop["runs_ns_per_iter"]) > 0


# --------------------------------------------------------------------------- #
# Calibration (b): the compiled kernel
# --------------------------------------------------------------------------- #


def test_kernel_input_is_a_rotation():
    R = bm.kernel_input()
    assert R.shape == (3, 3)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-15)
    # its powers stay bounded: every entry of the 101st power is at most 1 in magnitude
    assert np.max(np.abs(bm.numpy_kernel(R))) <= 1.0 + 1e-12


@pytest.mark.parametrize("products", [1, 7, bm.KERNEL_PRODUCTS])
def test_compiled_kernel_equals_numpy(products):
    kernel_sx, identity_sx = bm.kernel_functions(products)
    matrix = bm.kernel_input()
    rng = np.random.default_rng(products)
    for M in (matrix, matrix * 0.99 + 0.01 * rng.standard_normal((3, 3))):
        kernel, identity = BufferedCall(compiled(kernel_sx)), BufferedCall(compiled(identity_sx))
        kernel.arg[:] = M.reshape(-1, order="F")
        identity.arg[:] = kernel.arg
        result = kernel().reshape(3, 3, order="F")
        reference = bm.numpy_kernel(M, products)
        assert np.max(np.abs(result - reference)) <= 1e-12
        np.testing.assert_array_equal(identity(), M.reshape(-1, order="F"))
        # the SX Function (CasADi's virtual machine) computes the same
        sx = np.asarray(kernel_sx(M.reshape(-1, order="F"))).reshape(3, 3, order="F")
        assert np.max(np.abs(sx - reference)) <= 1e-12


def test_kernel_calibration_structure():
    kernel = bm.calibrate_compiled_kernel(products=5, calls=10, repeats=3)
    assert set(kernel) == set(bm.KERNEL_FIELDS)
    assert kernel["max_abs_error_vs_numpy"] <= 1e-12
    assert len(kernel["runs_call_ns"]) == len(kernel["runs_call_overhead_ns"]) == kernel["repeats"] == 3
    assert kernel["call_ns"] == statistics.median(kernel["runs_call_ns"])
    assert kernel["call_overhead_ns"] == statistics.median(kernel["runs_call_overhead_ns"])
    assert kernel["kernel_ns"] == max(kernel["call_ns"] - kernel["call_overhead_ns"], 0.0)
    assert kernel["ns_per_product"] == pytest.approx(kernel["kernel_ns"] / 5)
    assert kernel["kernel_ns_min"] >= 0.0


@pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler")
def test_kernel_goes_through_the_package_compiler(monkeypatch):
    monkeypatch.delenv("HOPOPT_NO_JIT", raising=False)
    assert bm.calibrate_compiled_kernel(products=3, calls=5, repeats=1)["compiled"] is True


def test_kernel_without_jit_says_so(monkeypatch):
    monkeypatch.setenv("HOPOPT_NO_JIT", "1")
    kernel = bm.calibrate_compiled_kernel(products=3, calls=5, repeats=1)
    assert kernel["compiled"] is False
    assert kernel["max_abs_error_vs_numpy"] <= 1e-12


@pytest.mark.parametrize("kwargs", [{"products": 0}, {"calls": -1}, {"repeats": 1.5}, {"products": True}])
def test_kernel_rejects_bad_counts(kwargs):
    with pytest.raises(ValueError):
        bm.calibrate_compiled_kernel(**kwargs)


def test_numpy_kernel_rejects_bad_input():
    for bad in (np.eye(2), np.full((3, 3), np.nan), [[1, 2, 3]]):
        with pytest.raises(ValueError):
            bm.numpy_kernel(bad)
    with pytest.raises(ValueError):
        bm.numpy_kernel(np.eye(3), products=0)
    with pytest.raises(ValueError):
        bm.kernel_functions(0)


# --------------------------------------------------------------------------- #
# The machine and the block
# --------------------------------------------------------------------------- #


def test_cpu_model_from_cpuinfo_text():
    x86 = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Processor\n\nprocessor\t: 1\nmodel name\t: other\n"
    assert bm.cpu_model(x86) == "Intel(R) Xeon(R) Processor"
    arm = "processor\t: 0\nBogoMIPS\t: 108.00\nCPU part\t: 0xd08\n\nHardware\t: BCM2835\n"
    assert bm.cpu_model(arm) == "BCM2835"
    old_arm = "Processor\t: ARMv7 Processor rev 4 (v7l)\nprocessor\t: 0\n"
    assert bm.cpu_model(old_arm) == "ARMv7 Processor rev 4 (v7l)"
    assert isinstance(bm.cpu_model(""), str) and bm.cpu_model("")  # falls back to the platform's name
    with pytest.raises(ValueError):
        bm.cpu_model(b"model name : x")


def test_block_has_every_field_and_is_json(small_block):
    block = small_block
    assert set(block) == set(bm.FIELDS)
    assert set(block["python_loop"]) == set(bm.PYTHON_LOOP_FIELDS)
    assert set(block["compiled_kernel"]) == set(bm.KERNEL_FIELDS)
    assert json.loads(json.dumps(block, allow_nan=False)) == block  # plain JSON, no NaN, round-trips exactly
    assert block["schema"] == bm.SCHEMA
    assert block["logical_cores"] == os.cpu_count()
    if hasattr(os, "sched_getaffinity"):
        assert block["affinity_cores"] == len(os.sched_getaffinity(0)) <= block["logical_cores"]
    assert block["python"] == ".".join(map(str, sys.version_info[:3]))
    assert block["cpu_model"] == bm.cpu_model()
    assert set(block["libraries"]) == set(bm.LIBRARIES.values())
    assert block["libraries"]["hopopt"] == hopopt.__version__
    assert block["libraries"]["numpy"] == np.__version__
    import casadi

    assert block["libraries"]["casadi"] == casadi.__version__
    assert set(block["thread_env"]) == set(bm.THREAD_VARIABLES)
    load = block["load_average_start"]
    assert load is None or (len(load) == 3 and all(x >= 0 for x in load))
    assert block["python_loop"]["checksum"] == bm.python_loop_checksum(block["python_loop"]["iterations"])
    assert block["python_loop"]["iterations"] == 2000 and block["compiled_kernel"]["calls"] == 20
    assert block["compiled_kernel"]["products"] == bm.KERNEL_PRODUCTS
    assert block["compiled_kernel"]["max_abs_error_vs_numpy"] <= 1e-12
    assert block["summary"] == bm.header_line(block)


def test_default_counts_are_the_fixed_calibration():
    import inspect

    defaults = {k: p.default for k, p in inspect.signature(bm.machine_block).parameters.items()}
    assert defaults == {"iterations": 2_000_000, "repeats": 7, "calls": 5000, "products": 100}


@pytest.mark.parametrize("kwargs", [{"iterations": 0}, {"repeats": -3}, {"calls": 2.5}, {"products": False},
                                    {"iterations": "2e6"}])  # fmt: skip
def test_block_rejects_bad_counts(kwargs):
    with pytest.raises(ValueError):
        bm.machine_block(**kwargs)


def test_header_line(small_block):
    line = bm.header_line(small_block)
    assert line.startswith(f"machine: {small_block['cpu_model']}, ")
    assert "\n" not in line
    assert f"python loop {small_block['python_loop']['ns_per_iter']:.1f} ns/iter" in line
    assert f"3x3 kernel {small_block['compiled_kernel']['kernel_ns']:.0f} ns" in line
    narrowed = {**small_block, "logical_cores": 4, "affinity_cores": 1}
    assert ", 1 of 4 cores, " in bm.header_line(narrowed)
    vm = {**small_block, "compiled_kernel": {**small_block["compiled_kernel"], "compiled": False}}
    assert "CasADi-VM" in bm.header_line(vm)
    no_load = {**small_block, "load_average_start": None}
    assert "load n/a" in bm.header_line(no_load)
    with pytest.raises(ValueError):
        bm.header_line({k: v for k, v in small_block.items() if k != "python_loop"})
    with pytest.raises(ValueError):
        bm.header_line({**small_block, "compiled_kernel": {}})
    with pytest.raises(ValueError):
        bm.header_line("machine")


def test_machine_script_prints_the_block(tmp_path):
    out = tmp_path / "machine.json"
    command = [sys.executable, str(BENCHMARKS / "machine.py"), "--iterations", "1000", "--repeats", "3",
               "--calls", "10", "--json", str(out)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, check=True, timeout=300)
    block = json.loads(done.stdout)
    assert set(block) == set(bm.FIELDS)
    assert json.loads(out.read_text()) == block
    assert block["summary"] in done.stderr
    bad = subprocess.run([sys.executable, str(BENCHMARKS / "machine.py"), "--repeats", "0"],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert bad.returncode == 2 and "repeats must be a positive integer" in bad.stderr


# --------------------------------------------------------------------------- #
# Every benchmark stores the block (measurements replaced by stand-ins)
# --------------------------------------------------------------------------- #


def _load_script(name: str, block: dict) -> dict:
    """The script's globals (as `main` sees them), with `machine_block` returning `block`."""
    namespace = runpy.run_path(str(BENCHMARKS / name))
    scope = namespace["main"].__globals__
    scope["machine_block"] = lambda: json.loads(json.dumps(block))
    return scope


def _check_output(path: Path, expected_keys: set, block: dict, stdout: str) -> dict:
    data = json.loads(path.read_text())
    assert set(data) == expected_keys | {"machine"}
    assert data["machine"] == block
    assert bm.header_line(block) in stdout.splitlines() or any(
        line.startswith(bm.header_line(block)) for line in stdout.splitlines()
    )
    return data


@pytest.fixture
def script_env(monkeypatch):
    # the scripts set these with os.environ.setdefault at import: restore them afterwards
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", os.environ.get("OPENBLAS_NUM_THREADS", "1"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    return monkeypatch


def test_hfa_step_json_carries_the_block(small_block, tmp_path, capsys, script_env):
    scope = _load_script("hfa_step.py", small_block)
    out = tmp_path / "hfa_step.json"
    assert scope["main"](["--duration", "0.1", "--warmup", "0", "--no-onboard", "--json", str(out)]) == 0
    keys = {"python_step_us", "stance_qp_us", "propeller_qp_us", "onboard_step_us", "onboard_replay_step_us",
            "onboard_call_us", "onboard_stance_qp_us", "onboard_propeller_qp_us", "onboard_proxsuite_step_us",
            "onboard_proxsuite_replay_step_us", "meta"}  # fmt: skip
    data = _check_output(out, keys, small_block, capsys.readouterr().out)
    assert data["meta"]["machine"] == small_block["arch"]  # the old meta keys are unchanged


def test_mpc_solve_json_carries_the_block(small_block, tmp_path, capsys, script_env):
    scope = _load_script("mpc_solve.py", small_block)
    row = {"median_ms": 1.0, "p99_ms": 2.0, "max_ms": 3.0, "horizon_s": 0.7, "horizon_min_s": 0.6, "horizon_max_s": 0.8,
           "solves": 10, "solves_not_solved": 0, "tick_median_ms": 0.1, "tick_p99_ms": 0.2, "ticks_over_2ms": 0,
           "hold_tick_median_ms": 0.1, "hold_tick_p99_ms": 0.2, "ticks": 50, "iterations_median": 1.0, "fell": False,
           "simulated_s": 0.1}  # fmt: skip
    samples = {"_solve_ms": [1.0], "_tick_ms": [0.1], "_hold_ms": [0.1], "_hold_compute_ms": [0.05]}  # pooled over runs
    scope["measure"] = lambda key, *args: {**row, **{k: np.asarray(v) for k, v in samples.items()}}
    out = tmp_path / "mpc_solve.json"
    assert scope["main"](["--only", "convex,nmpc_rti", "--repeats", "2", "--json", str(out)]) == 0
    data = _check_output(out, {"convex", "nmpc_rti"}, small_block, capsys.readouterr().out)
    # Two runs pooled: the quantiles of the pooled samples, the per-run medians beside, no private samples written.
    assert data["convex"]["median_ms"] == 1.0 and data["convex"]["median_ms_runs"] == [1.0, 1.0]
    assert data["convex"]["runs"] == 2 and data["convex"]["solves"] == 2 and data["convex"]["ticks"] == 2
    assert not [k for k in data["convex"] if k.startswith("_")]


def test_sim_speed_json_carries_the_block(small_block, tmp_path, capsys, script_env):
    scope = _load_script("sim_speed.py", small_block)
    row = {"plant": "srb", "controller": "Python HFA", "realtime_factor_median": 8.0, "realtime_factors": [8.0],
           "simulated_s": [0.1], "fall_time_s": [None], "controller_step_us_median": 100.0, "target": 5.0}  # fmt: skip
    scope["measure"] = lambda kind, *args: dict(row)
    out = tmp_path / "sim_speed.json"
    assert scope["main"](["--only", "srb", "--runs", "1", "--json", str(out)]) == 0
    data = _check_output(out, {"srb", "_meta"}, small_block, capsys.readouterr().out)
    assert set(data["_meta"]) == {"scenario", "runs", "python", "machine", "cpus"}


def test_stability_json_carries_the_block(small_block, tmp_path, capsys, script_env):
    from hopopt.analysis.stability import analytic, orbit

    scope = _load_script("stability.py", small_block)
    work = lambda *args, **kwargs: sum(range(100))  # noqa: E731
    scope["analyse_orbit"] = work
    scope["parameter_map"] = work
    script_env.setattr(analytic, "analytic_jacobian", work)
    script_env.setattr(orbit, "jacobian_fd", work)
    script_env.setattr(orbit, "ReturnMap", lambda *args: object())
    script_env.setattr(orbit, "find_orbit", lambda return_map: SimpleNamespace(fixed_point=np.zeros(3)))
    out = tmp_path / "stability.json"
    assert scope["main"](["--repeats", "1", "--map-size", "2", "--json", str(out)]) == 0
    keys = {"orbit_fd_s", "orbit_fd_runs_s", "orbit_analytic_s", "orbit_analytic_runs_s", "orbit_analytic_note",
            "analytic_speedup", "jacobian_fd_s", "jacobian_analytic_s", "jacobian_speedup", "map_12x12_s", "map_size",
            "map_workers"}  # fmt: skip
    _check_output(out, keys, small_block, capsys.readouterr().out)


def test_sweep_throughput_json_carries_the_block(small_block, tmp_path, capsys, script_env):
    scope = _load_script("sweep_throughput.py", small_block)
    Timing = scope["Timing"]
    scope["loop_time"] = lambda points: (Timing(2.5, 2.5), Timing(2.0, 2.0))
    scope["sweep_time"] = lambda points, workers: (Timing(3.0 / workers, 2.6), Timing(2.1 / workers, 2.2))
    out = tmp_path / "sweep_throughput.json"
    assert scope["main"](["--repeats", "1", "--json", str(out)]) == 0
    keys = {"runs", "simulated_s_per_run", "loop_s", "sweep_1_worker_s", "sweep_2_workers_s", "runs_per_min_loop",
            "runs_per_min_1", "runs_per_min_2", "scaling_2_over_1", "engine_overhead_fraction",
            "engine_overhead_ms_per_run", "engine_overhead_fraction_cpu", "scaling_2_over_1_cold",
            "engine_overhead_fraction_cold", "cpu_loop_s", "cpu_sweep_1_worker_s", "targets", "repeats",
            "load_average_1min_before_after", "timings_s"}  # fmt: skip
    data = _check_output(out, keys, small_block, capsys.readouterr().out)
    assert data["scaling_2_over_1"] == pytest.approx(2.0)


def test_soak_json_carries_the_block(small_block, tmp_path, capsys, script_env):
    scope = _load_script("soak.py", small_block)
    window = {"n": 20, "mean": 0.74, "std": 0.01}
    result = {"plant": "srb", "controller": "hfa-onboard", "seed": 0, "minutes": 0.1, "simulated_s": 6.0, "fell": False,
              "fall_time_s": None, "hops": 11, "log_every": 5, "rss_first_minute_end_mb": 1.0,
              "rss_growth_after_first_minute_mb": 0.0, "log_rows_after_first_minute_mb": 0.0,
              "rss_growth_beyond_log_mb": 0.0,
              "apex_m": {"first_minute": window, "last_minute": window, "drift_sd": 0.0},
              "period_s": {"first_minute": window, "last_minute": window, "drift_sd": 0.0},
              "wall_realtime_factor": 5.0}  # fmt: skip
    scope["soak"] = lambda plant, minutes, **kwargs: dict(result, plant=plant, minutes=minutes)  # no simulation
    out = tmp_path / "soak.json"
    assert scope["main"](["--minutes-srb", "0.1", "--minutes-multibody", "0", "--no-progress", "--json", str(out)]) == 0
    data = _check_output(out, {"results", "failed"}, small_block, capsys.readouterr().out)
    assert data["failed"] == {"srb": []}
