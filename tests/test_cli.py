"""`hopopt run` and `hopopt compare` end to end on short runs, and their argument checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hopopt.cli import main as cli_main
from hopopt.experiment import RunRequest, parse_seeds
from hopopt.sim import RunLog


def test_run_writes_log_summary_params_and_figures(tmp_path, capsys, params):
    assert cli_main(["run", "indoor", "--duration", "0.8", "--out", str(tmp_path), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["scenario"] == "indoor" and summary["controller"] == "hfa" and summary["plant"] == "srb"
    assert summary["duration_s"] == pytest.approx(0.8, abs=2e-3)
    log = RunLog.load(tmp_path / "log.npz")
    # The log is the run: its touchdown count is the summary's, its attitude range the summary's.
    assert len(log.events_named("touchdown")) >= summary["hops"] >= 1
    assert np.degrees(log["roll"]).min() == pytest.approx(summary["roll_range_deg"][0])
    saved = json.loads((tmp_path / "params.json").read_text())
    assert saved["values"]["robot.mass"]["value"] == params.robot.mass
    assert any(p.suffix == ".png" for p in tmp_path.iterdir()) and any(p.suffix == ".pdf" for p in tmp_path.iterdir())
    assert "hops" in capsys.readouterr().out


def test_compare_two_seeds_writes_both_files_with_three_rows(tmp_path):
    code = cli_main(["compare", "indoor", "--controllers", "hfa,mpc,nmpc", "--seeds", "0-1", "--duration", "0.5",
                     "--out", str(tmp_path), "--no-progress"])  # fmt: skip  (modeled timing: no deadline to pin)
    assert code == 0
    rows = json.loads((tmp_path / "compare.json").read_text())
    assert [r["controller"] for r in rows] == ["hfa", "mpc", "nmpc"]
    table = (tmp_path / "compare.md").read_text()
    assert all(f"| {name} |" in table for name in ("hfa", "mpc", "nmpc"))
    # Modeled timing: the rows are a function of the seeds. The same runs made directly give the
    # same outcome (every controller survives the drop and the first stance) and the same figures.
    from hopopt.analysis.metrics import hop_touchdowns
    from hopopt.experiment import make_controller
    from hopopt.params import load
    from hopopt.sim import simulate

    params = load()
    for row in rows:
        logs = [simulate(params, "indoor", make_controller(row["controller"], params), seed=seed, duration=0.5,
                         progress=False).log for seed in (0, 1)]  # fmt: skip
        assert row["runs"] == 2 and row["runs_survived"] == 2 == sum(not log.meta["fell"] for log in logs)
        assert row["hops"] == sum(len(hop_touchdowns(log)) for log in logs) >= 2
        roll = np.degrees(np.concatenate([log["roll"] for log in logs]))
        assert row["roll_range_deg"] == pytest.approx([roll.min(), roll.max()], rel=1e-9)
        impulse = np.mean([np.sum(log["thrust_applied"]) / log.meta["controller_rate_hz"] for log in logs])
        assert row["thrust_impulse_Ns"] == pytest.approx(impulse, rel=1e-9)


@pytest.mark.parametrize("text, seeds", [("0-4", [0, 1, 2, 3, 4]), ("3", [3]), ("0,2,5", [0, 2, 5])])
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["4-0", "a", "1,1", "-1", ""])
def test_bad_seeds_are_rejected(text):
    with pytest.raises(ValueError, match="seeds"):
        parse_seeds(text)


def test_bad_run_arguments_name_what_is_wrong(capsys):
    with pytest.raises(ValueError, match="plant"):
        RunRequest("indoor", plant="rigid")
    with pytest.raises(ValueError, match="duration"):
        RunRequest("indoor", duration=-1.0)
    assert cli_main(["run", "no_such_scenario", "--no-progress"]) == 1
    assert "no_such_scenario" in capsys.readouterr().err
    assert cli_main(["run", "indoor", "--controller", "mpc", "--no-propellers", "--no-progress"]) == 1
    assert "only supported by the HFA" in capsys.readouterr().err


def test_run_warns_when_the_fallback_ran_more_than_one_percent_of_the_ticks(tmp_path, capsys):
    """NMPC with full solves: its modeled solves (33 ms median) never meet the 10 ms deadline, so it runs the fallback."""
    out = tmp_path / "full"
    assert cli_main(["run", "indoor", "--controller", "nmpc-full", "--duration", "0.3", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["timing_mode"] == "modeled"
    assert summary["late_solutions"] >= 5 and summary["fallback_fraction"] > 0.9
    log = RunLog.load(out / "log.npz")
    assert summary["fallback_ticks"] == int(np.sum(log["diag_fallback"] > 0))
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "ran a fallback" in err and f"{summary['late_solutions']} late solutions" in err
    # The HFA on the same run: no fallback, no warning.
    assert cli_main(["run", "indoor", "--duration", "0.3", "--out", str(tmp_path / "hfa"), "--no-progress"]) == 0
    assert "warning:" not in capsys.readouterr().err


def test_wallclock_timing_says_so_in_the_summary(tmp_path):
    assert cli_main(["run", "indoor", "--duration", "0.1", "--timing", "wallclock", "--out", str(tmp_path), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["timing_mode"] == "wallclock"
    log = RunLog.load(tmp_path / "log.npz")
    np.testing.assert_allclose(log["compute_latency_s"], 1e-6 * log["wall_controller_step_us"], rtol=1e-12)


def test_run_with_a_controller_named_by_import_path(tmp_path, monkeypatch):
    """A controller from outside the package (tests/user_controllers.py) runs like a built-in one."""
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    from hopopt.sim import simulate
    from user_controllers import SpringHopper

    assert cli_main(["run", "indoor", "--controller", "user_controllers:SpringHopper", "--duration", "0.4",
                     "--out", str(tmp_path), "--no-progress"]) == 0  # fmt: skip
    log = RunLog.load(tmp_path / "log.npz")
    from hopopt.params import load

    params = load()
    direct = simulate(params, "indoor", SpringHopper(params), duration=0.4, progress=False).log
    for name in log.reproducible_names:
        np.testing.assert_array_equal(log[name], direct[name], err_msg=name)
    assert np.all(log["compute_latency_s"] == 0.0)  # it declares no timing model: zero compute latency


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("user_controllers:not_a_controller", "not a Controller"),
        ("user_controllers:nothing_here", "has no attribute 'nothing_here'"),
        ("no_such_module_xyz:make", "cannot import 'no_such_module_xyz'"),
        ("hfa2", "unknown controller 'hfa2'"),
        ("user_controllers:SpringHopper.x", "unknown controller"),
    ],
)
def test_bad_controller_names_are_one_line_errors(name, message, tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    assert cli_main(["run", "indoor", "--controller", name, "--duration", "0.1", "--out", str(tmp_path / "x"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_compare_a_user_controller_on_two_workers_equals_in_process(tmp_path, monkeypatch):
    """`hopopt compare` with tests/user_controllers.py:SpringHopper beside the HFA, on a 2-process Dask cluster."""
    tests_dir = str(Path(__file__).parent)
    monkeypatch.syspath_prepend(tests_dir)
    monkeypatch.setenv("PYTHONPATH", tests_dir)  # the Dask workers are fresh processes
    argv = ["compare", "indoor", "--controllers", "hfa,user_controllers:SpringHopper", "--seeds", "0-1",
            "--duration", "0.4", "--no-progress"]  # fmt: skip
    assert cli_main([*argv, "--workers", "2", "--out", str(tmp_path / "two")]) == 0
    assert cli_main([*argv, "--out", str(tmp_path / "here")]) == 0
    two = json.loads((tmp_path / "two" / "compare.json").read_text())
    here = json.loads((tmp_path / "here" / "compare.json").read_text())
    assert [r["controller"] for r in two] == ["hfa", "user_controllers:SpringHopper"]
    for a, b in zip(two, here):
        assert {k: v for k, v in a.items() if "wall_" not in k} == {k: v for k, v in b.items() if "wall_" not in k}
    # The user controller's row is its runs': the thrust impulse of a direct simulation of seed 0 and 1.
    from hopopt.params import load
    from hopopt.sim import simulate
    from user_controllers import SpringHopper

    params = load()
    impulses = []
    for seed in (0, 1):
        log = simulate(params, "indoor", SpringHopper(params), seed=seed, duration=0.4, progress=False).log
        thrust = np.clip(log["thrust_applied"], 0.0, None).sum(axis=1)
        impulses.append(float(np.sum(thrust) * 0.002))  # each tick's applied thrust held for its 2 ms
    assert two[1]["thrust_impulse_Ns"] == pytest.approx(np.mean(impulses), rel=1e-9)
    assert two[1]["compute_latency_us_median"] == 0.0  # it declares no timing model


def test_every_file_of_a_run_gets_the_same_permissions(tmp_path):
    """log.npz and params.json are written through temporary files too: they get a new file's mode, like the rest."""
    import os
    import stat

    assert cli_main(["run", "indoor", "--duration", "0.1", "--out", str(tmp_path), "--no-progress"]) == 0
    umask = os.umask(0o022)
    os.umask(umask)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir() if p.is_file()}
    assert {"log.npz", "params.json", "summary.json"} <= set(modes)
    assert set(modes.values()) == {0o666 & ~umask}, modes
