"""`hopopt run` and `hopopt compare` end to end on short runs, and their argument checks."""

from __future__ import annotations

import json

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
                     "--out", str(tmp_path), "--no-progress"])  # fmt: skip
    assert code == 0
    rows = json.loads((tmp_path / "compare.json").read_text())
    assert [r["controller"] for r in rows] == ["hfa", "mpc", "nmpc"]
    assert all(r["runs"] == 2 and 0 <= r["runs_survived"] <= 2 for r in rows)
    table = (tmp_path / "compare.md").read_text()
    assert all(f"| {name} |" in table for name in ("hfa", "mpc", "nmpc"))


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
