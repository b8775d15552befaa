"""`hopopt leg report`: the numbers are the leg's, the files are written whole."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hopopt.analysis.leg_report import leg_report
from hopopt.cli import main as cli_main


@pytest.fixture(scope="module")
def report(params, tmp_path_factory):
    return leg_report(params, tmp_path_factory.mktemp("leg"))


def test_capacity_covers_touchdown_demand(report, params):
    # Paper and the assumed leg geometry: the leg must hold the roughly 260-290 N the vertical law asks at touchdown.
    assert 250 < report.touchdown_force_demand_N < 320
    assert report.min_force_capacity_N > report.touchdown_force_demand_N


def test_touchdown_demand_is_the_vertical_law_by_hand(report, params):
    m, g, h = params.robot.mass, params.robot.gravity, params.hfa.h_des
    p_z = params.robot.l0 - params.hfa.delta_td
    v_z = -math.sqrt(2 * g * (h - p_z))
    by_hand = params.hfa.k_z * (h - p_z) - params.hfa.b_z * v_z + params.hfa.k_E * (m * g * h - 0.5 * m * v_z**2 - m * g * p_z)
    assert report.touchdown_force_demand_N == pytest.approx(by_hand, rel=1e-12)


def test_stance_rows_match_the_kinematics(report, leg, params):
    """Each row against references built from the FK alone and the paper's vertical law written out."""
    m, g, tau_max = params.robot.mass, params.robot.gravity, params.robot.limits.tau_max
    k_z, k_E, h = params.hfa.k_z, params.hfa.k_E, params.hfa.h_des  # b_z multiplies v_z = 0 here
    eps = 1e-6
    for row in report.stance:
        q = leg.ik([0, 0, -row.leg_length_m])
        assert np.linalg.norm(leg.fk(q)) == pytest.approx(row.leg_length_m, abs=1e-12)
        J = np.column_stack([(leg.fk(q + eps * e) - leg.fk(q - eps * e)) / (2 * eps) for e in np.eye(3)])
        assert row.jacobian_condition == pytest.approx(np.linalg.cond(J), rel=1e-6)
        # eq:leg_mapping with a vertical ground force F (level trunk): tau = J^T (0, 0, -F), linear in F,
        # so the capacity is tau_max over the most loaded motor's torque per newton.
        assert row.vertical_force_capacity_N == pytest.approx(tau_max / np.max(np.abs(J[2])), rel=1e-6)
        # eq:push_impedance_energy at rest (v_z = 0) with p_z = l (foot below the CoM, level trunk).
        by_hand = max(0.0, k_z * (h - row.leg_length_m) + k_E * (m * g * h - m * g * row.leg_length_m))
        assert row.vertical_law_at_rest_N == pytest.approx(by_hand, rel=1e-12)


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
