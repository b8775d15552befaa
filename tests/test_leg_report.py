"""`hopopt leg report`: the numbers are the leg's, the files are written whole."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hopopt.analysis.leg_report import leg_report
from hopopt.cli import main as cli_main
from hopopt.hfa.planner import HFAPlanner


@pytest.fixture(scope="module")
def report(params, tmp_path_factory):
    return leg_report(params, tmp_path_factory.mktemp("leg"))


def test_capacity_covers_touchdown_demand(report, params):
    # Paper/DESIGN: the leg must hold the roughly 260-290 N the vertical law asks at touchdown.
    assert 250 < report.touchdown_force_demand_N < 320
    assert report.min_force_capacity_N > report.touchdown_force_demand_N


def test_touchdown_demand_is_the_vertical_law_by_hand(report, params):
    m, g, h = params.robot.mass, params.robot.gravity, params.hfa.h_des
    p_z = params.robot.l0 - params.hfa.delta_td
    v_z = -math.sqrt(2 * g * (h - p_z))
    by_hand = params.hfa.k_z * (h - p_z) - params.hfa.b_z * v_z + params.hfa.k_E * (m * g * h - 0.5 * m * v_z**2 - m * g * p_z)
    assert report.touchdown_force_demand_N == pytest.approx(by_hand, rel=1e-12)


def test_stance_rows_match_the_kinematics(report, leg, params):
    for row in report.stance:
        q = leg.ik([0, 0, -row.leg_length_m])
        J = leg.jacobian(q)
        assert row.jacobian_condition == pytest.approx(np.linalg.cond(J), rel=1e-12)
        # At the capacity the most loaded motor is exactly at tau_max.
        tau = leg.torques(q, [0, 0, -row.vertical_force_capacity_N])
        assert np.max(np.abs(tau)) == pytest.approx(params.robot.limits.tau_max, rel=1e-12)
        assert row.vertical_law_at_rest_N == pytest.approx(HFAPlanner(params).vertical_force(row.leg_length_m, 0.0).f_cz_des)


def test_raibert_reach_is_the_workspace_edge(report, leg, params):
    l0 = params.robot.l0
    for name, r in report.raibert_reach_m.items():
        a = math.radians(float(name.split()[0]))
        inside, outside = r - 1e-6, r + 1e-6
        on_sphere = lambda x: [x * math.cos(a), x * math.sin(a), -math.sqrt(l0**2 - x**2)]
        assert leg.reachable(on_sphere(inside))
        if outside < l0:
            assert not leg.reachable(on_sphere(outside))


def test_files_are_written(report, tmp_path, capsys):
    assert cli_main(["leg", "report", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "Raibert reach" in out and "cond(J)" in out
    for name in ("leg_report.png", "leg_report.pdf", "leg_report.json"):
        assert (tmp_path / name).stat().st_size > 0
    data = json.loads((tmp_path / "leg_report.json").read_text())
    assert data["touchdown_force_demand_N"] == pytest.approx(report.touchdown_force_demand_N)
