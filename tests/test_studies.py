"""The reduced versions of the study scripts run and write complete reports."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

STUDIES = Path(__file__).resolve().parents[1] / "studies"


def _run_study(name: str, argv: list[str]) -> None:
    old = sys.argv
    sys.argv = [name, *argv]
    try:
        with pytest.raises(SystemExit) as done:
            runpy.run_path(str(STUDIES / name), run_name="__main__")
        assert done.value.code == 0
    finally:
        sys.argv = old


def test_paper_experiments_reduced(tmp_path):
    _run_study("paper_experiments.py", ["--out", str(tmp_path), "--reduced", "--no-progress"])
    report = (tmp_path / "report.md").read_text()
    results = json.loads((tmp_path / "report.json").read_text())
    # Four scenarios on two plants plus the leg-only slope on each.
    assert len(results) == 10
    assert {r["case"]["plant"] for r in results.values()} == {"srb", "multibody"}
    from hopopt.analysis.metrics import hop_touchdowns
    from hopopt.params import load
    from hopopt.sim import RunLog

    l0 = load().robot.l0
    for label, r in results.items():
        s = r["summary"]
        assert (tmp_path / label / "summary.json").is_file()
        # Every reported number recomputed from that run's own saved log.
        log = RunLog.load(tmp_path / label / "log.npz")
        assert s["duration_s"] == pytest.approx(log.meta["simulated_s"]) and s["duration_s"] > 0
        assert s["fell"] == log.meta["fell"]
        assert s["hops"] == len(hop_touchdowns(log))
        roll = np.degrees(log["roll"])
        assert s["roll_range_deg"] == pytest.approx([roll.min(), roll.max()])
        contact = log["contact_mode"] != 0
        if contact.any():
            assert s["peak_compression_mm"] == pytest.approx(1e3 * np.max(l0 - np.linalg.norm(log["p_foot"][contact], axis=1)))
        assert f"{s['hops']} in {s['duration_s']:.1f} s" in report or r["case"]["scenario"] == "slope"
    # Known outcomes of the reduced runs (modeled timing, seed 0): without propellers the slope run
    # falls within a second on both plants; indoor keeps hopping on both.
    for plant in ("srb", "multibody"):
        assert results[f"slope_{plant}_no_propellers"]["summary"]["fell"]
        assert results[f"slope_{plant}_no_propellers"]["summary"]["fall_time_s"] < 1.0
        assert not results[f"indoor_{plant}"]["summary"]["fell"] and results[f"indoor_{plant}"]["summary"]["hops"] >= 2
    # The push run lasts past the first push, so its recovery is measured.
    assert results["push_srb"]["push_recovery"] and "push 1 at 1.5 s" in report
    assert results["push_srb"]["push_recovery"][0]["peak_tilt_deg"] > 10.0
    for paper_number in ("67.3", "[-15.8, +3.1]", "[-7.7, +2.2]", "upright", "unstable"):
        assert paper_number in report


def test_compare_hfa_mpc_reduced(tmp_path):
    _run_study("compare_hfa_mpc.py", ["--out", str(tmp_path), "--reduced", "--no-progress"])
    report = (tmp_path / "report.md").read_text()
    results = json.loads((tmp_path / "report.json").read_text())
    assert set(results) == {"indoor_srb", "outdoor_srb", "push_srb", "slope_srb"}
    for rows in results.values():
        assert [r["controller"] for r in rows] == ["hfa", "mpc", "nmpc"]
        for row in rows:
            # Internal consistency of each row: survivors and fall reasons, hops per run.
            assert row["runs_survived"] == row["runs"] - len(row["fall_reasons"])
            assert row["hops_per_run"] == pytest.approx(row["hops"] / row["runs"])
            assert row["timing_mode"] == "modeled"
    assert report.count("| hfa | hfa |") == 4  # the compute table of each scenario: Python beside onboard
    assert report.count("| hfa |") == 8 and report.count("## Compute per tick") == 1
    # Known outcomes of the reduced runs (modeled timing: the same on any machine).
    by_name = {name: {r["controller"]: r for r in rows} for name, rows in results.items()}
    assert by_name["indoor_srb"]["hfa"]["runs_survived"] == by_name["indoor_srb"]["hfa"]["runs"]
    assert by_name["indoor_srb"]["mpc"]["runs_survived"] == by_name["indoor_srb"]["mpc"]["runs"]


def test_stability_report_reduced(tmp_path):
    _run_study("stability_report.py", ["--out", str(tmp_path), "--reduced", "--no-progress", "--workers", "2"])
    report = (tmp_path / "report.md").read_text()
    results = json.loads((tmp_path / "report.json").read_text())
    margins = results["margins"]
    # Table I's flight gains: no phase margin read as N m/rad, a stable loop read per unit inertia.
    assert margins["moment"]["flight"]["roll"]["stable"] is False and margins["moment"]["flight"]["roll"]["phase_margin_deg"] < 0
    assert margins["per_inertia"]["flight"]["roll"]["stable"] is True and margins["per_inertia"]["flight"]["roll"]["phase_margin_deg"] > 30
    orbit = results["orbits"]["hfa_0_0"]
    moduli = [abs(complex(*m)) for m in orbit["multipliers"]]
    assert orbit["spectral_radius"] == max(moduli) and orbit["newton_residual"] < 1e-8
    assert orbit["decay_check"]["rel_error"] < 0.05
    maps = results["maps"]
    assert len(maps["map_flight_gains"]["values"]) == 3 and maps["map_flight_gains"]["paper_point"] == [60.0, 40.0]
    raibert = maps["map_raibert"]
    assert raibert["status"] == [["ok", "ok"]] and raibert["quantity"] == "spectral_radius"
    for stem in ("map_flight_gains", "map_inertia_lag_per_inertia", "map_inertia_lag_moment", "map_raibert",
                 "map_raibert_non_vertical", "margins_moment_bode", "margins_per_inertia_nyquist"):
        assert (tmp_path / f"{stem}.png").is_file() and (tmp_path / f"{stem}.pdf").is_file()
    assert "| hfa | (0, 0) |" in report and "FD vs analytic" in report and "Reduced run" in report
    # The moment reading's flight loop is unstable on the assumed inertia, the per-inertia one is not.
    lines = report.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| flight reading |"))
    rows = {line.split("|")[1].strip(): line for line in lines[start + 2 : start + 4]}
    assert "(unstable)" in rows["moment"].split("|")[4]  # I = 0.045 kg m^2
    assert "(unstable)" not in rows["per_inertia"]
