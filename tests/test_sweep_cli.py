"""`hopopt sweep` end to end: SIGINT then --resume, a real `dask scheduler` + `dask worker` pair,
the report, and argument errors that name the key before any run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from hopopt.cli import main as cli_main
from hopopt.sweep import ResultStore, load_spec
from hopopt.sweep.point import MEASURED_PREFIX
from hopopt.sweep.report import wilson_interval

SPEC = """
name = "cli_test"
scenario = "indoor"
controllers = ["hfa"]
sensing = "ideal"
seeds = "0-1"
duration_s = 0.5

[fixed]
"scenario.command.t_s" = [0.0]
"scenario.command.v_x_mps" = [0.0]
"scenario.command.v_y_mps" = [0.0]

[push]
duration_s = 0.05
phase = "stance"

[axes]
"push.magnitude_N" = "0:60:3"
"push.direction_deg" = "0:270:4"
"plant.robot.mass" = [3.75]
"""


@pytest.fixture()
def spec_path(tmp_path) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC)
    return path


def _table(path: Path) -> list[dict]:
    rows = pq.read_table(path).to_pylist()
    return [{k: v for k, v in r.items() if not k.startswith(MEASURED_PREFIX)} for r in rows]


def _wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_sigint_then_resume_computes_only_the_missing_runs(spec_path, tmp_path):
    out, first_json = tmp_path / "interrupted", tmp_path / "first.json"
    total = len(load_spec(spec_path).points())
    proc = subprocess.Popen(
        [sys.executable, "-m", "hopopt.cli", "sweep", str(spec_path), "--out", str(out), "--workers", "2",
         "--json", str(first_json), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _wait_for(lambda: ResultStore(out).has_rows() or proc.poll() is not None, 120, "the first stored rows")
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    first = json.loads(first_json.read_text())
    assert first["interrupted"] and 0 < first["computed"] < total and first["total"] == total
    # What finished is kept: one row per run of the spec whose key has a stored row (the 0 N pushes
    # of every direction are one run, one key).
    keys = set(ResultStore(out).read_rows())
    stored = len(pq.read_table(out / "results.parquet"))
    assert stored >= 1 and stored == sum(p.key in keys for p in load_spec(spec_path).points())

    resume_json = tmp_path / "resume.json"
    assert cli_main(["sweep", str(spec_path), "--out", str(out), "--resume", "--workers", "0", "--json", str(resume_json), "--no-progress"]) == 0
    resumed = json.loads(resume_json.read_text())
    assert resumed["reused"] == stored and resumed["computed"] == total - stored and resumed["failed"] == 0
    assert resumed["total"] == total and not resumed["interrupted"]

    whole = tmp_path / "whole"
    assert cli_main(["sweep", str(spec_path), "--out", str(whole), "--workers", "0", "--no-progress"]) == 0
    assert _table(out / "results.parquet") == _table(whole / "results.parquet")


def test_sweep_on_a_dask_scheduler_and_worker_started_as_processes(spec_path, tmp_path):
    scheduler_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(scheduler_file)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    worker = None
    try:
        _wait_for(lambda: scheduler_file.is_file() and scheduler_file.stat().st_size > 0, 60, "the scheduler file")
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen(["dask", "worker", "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                                   "--nworkers", "1", "--no-dashboard", "--host", "127.0.0.1"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        out, out_json = tmp_path / "remote", tmp_path / "remote.json"
        code = cli_main(["sweep", str(spec_path), "--out", str(out), "--scheduler", address, "--seeds", "0",
                         "--controllers", "hfa", "--json", str(out_json), "--no-progress"])  # fmt: skip
        assert code == 0
        payload = json.loads(out_json.read_text())
        assert payload["total"] == payload["computed"] == 12 and payload["failed"] == 0
        rows = pq.read_table(out / "results.parquet").to_pylist()
        assert len(rows) == 12 and {r["status"] for r in rows} <= {"ok", "fell"}
        # The runs ran in the worker process, not in this one.
        assert all(r["wall_worker"].rsplit(":", 1)[1] != str(os.getpid()) for r in rows)
    finally:
        for proc in (worker, scheduler):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()


def test_report_writes_markdown_with_wilson_intervals_and_a_polar_map(spec_path, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert cli_main(["sweep", str(spec_path), "--out", str(out), "--workers", "0", "--seeds", "0", "--no-progress"]) == 0
    assert cli_main(["sweep", "report", str(out), "--metric", "pitch_std_deg", "--axis", "push.magnitude_N"]) == 0
    text = (out / "sweep.md").read_text()
    n = 12
    survived = sum(r["status"] == "ok" for r in pq.read_table(out / "results.parquet").to_pylist())
    lo, hi = wilson_interval(survived, n)
    assert f"| hfa | {n} | {survived} | {survived / n:.3f} | [{lo:.3f}, {hi:.3f}] |" in text
    assert "### by `push.direction_deg`" in text and "0 (nominal)" in text  # 0 N, no push, is the nominal point
    assert (out / "map_push_direction_deg__push_magnitude_N.png").is_file()  # the polar map
    assert (out / "survival_push_magnitude_N.png").is_file()
    assert (out / "metric_pitch_std_deg__push_magnitude_N.png").is_file()
    assert not (out / "metric_pitch_std_deg__push_direction_deg.png").exists()
    assert "figures" in capsys.readouterr().out
    assert cli_main(["sweep", "report", str(out), "--metric", "no_such_metric"]) == 1
    assert "--metric no_such_metric: not a column" in capsys.readouterr().err


def test_wilson_interval_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


@pytest.mark.parametrize("args, message", [
    (["--controllers", "hfa,pid"], "controllers: unknown controller 'pid'"),
    (["--seeds", "3-1"], "seeds:"),
    (["--duration", "-1"], "duration_s: must be positive"),
    (["--workers", "-2"], "--workers must be a non-negative integer"),
])  # fmt: skip
def test_bad_arguments_exit_1_naming_the_key_before_any_run(spec_path, tmp_path, capsys, args, message):
    out = tmp_path / "never"
    assert cli_main(["sweep", str(spec_path), "--out", str(out), "--no-progress", *args]) == 1
    assert message in capsys.readouterr().err
    assert not ResultStore(out).has_rows()


def test_bad_spec_file_and_used_folder_are_refused(spec_path, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SPEC.replace('"plant.robot.mass" = [3.75]', '"plant.robot.mass" = [3.75, -2.0]'))
    assert cli_main(["sweep", str(bad), "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    assert "axes.plant.robot.mass = -2.0: robot.mass: must be positive" in capsys.readouterr().err
    out = tmp_path / "used"
    ResultStore(out).write_rows([{"key": "k", "status": "ok"}])
    assert cli_main(["sweep", str(spec_path), "--out", str(out), "--no-progress"]) == 1
    assert "pass --resume" in capsys.readouterr().err
    assert cli_main(["sweep", str(spec_path), "--no-progress"]) == 1
    assert "--out DIR is required" in capsys.readouterr().err
