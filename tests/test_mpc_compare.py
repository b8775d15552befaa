"""`compare_runs`: HFA, convex MPC and NMPC on one short scenario, two seeds; the table's figures against the logs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hopopt.analysis.compare import DEADLINE_US, ROW_KEYS, compare_runs
from hopopt.hfa.controller import HFAController
from hopopt.mpc import make_controller
from hopopt.sim import simulate

DURATION = 0.7  # s: the drop from the apex, a stance and the start of the next flight


@pytest.fixture(scope="module")
def runs(params):
    makers = {  # modeled timing (the packaged latencies): the same rows on any machine
        "hfa": lambda: HFAController(params),
        "mpc": lambda: make_controller("mpc", params),
        "nmpc": lambda: make_controller("nmpc", params),
    }
    out = {}
    for name, make in makers.items():
        controller = make()
        out[name] = [
            simulate(params, "indoor", controller, plant="srb", sensing="realistic", seed=seed, duration=DURATION, progress=False)
            for seed in (0, 1)
        ]
    return out


def test_compare_writes_both_files_with_all_three_rows(runs, tmp_path):
    rows = compare_runs(runs, tmp_path)
    assert [r["controller"] for r in rows] == ["hfa", "mpc", "nmpc"]
    on_disk = json.loads((tmp_path / "compare.json").read_text())
    assert on_disk == json.loads(json.dumps(rows))
    for row in on_disk:
        assert set(ROW_KEYS) <= set(row)
        # Modeled timing, 0.7 s (drop, stance, next flight): every controller survives both seeds.
        assert row["runs"] == 2 and row["runs_survived"] == 2
        assert row["seeds"] == [0, 1] and row["scenario"] == "indoor" and row["plant"] == "srb"
    # The table's rows are the runs': hops and the survivors counted from the logs themselves.
    from hopopt.analysis.metrics import hop_touchdowns

    for row in on_disk:
        results = runs[row["controller"]]
        assert row["hops"] == sum(len(hop_touchdowns(r.log)) for r in results) >= 2
        assert row["runs_survived"] == sum(not r.log.meta["fell"] for r in results)
    table = (tmp_path / "compare.md").read_text()
    lines = [line for line in table.splitlines() if line.startswith("| ")]
    assert len(lines) == 1 + 3  # header + one row per controller
    for name in ("hfa", "mpc", "nmpc"):
        assert any(line.startswith(f"| {name} |") for line in lines)
    for figure in ("attitude.png", "velocity.png"):
        assert (tmp_path / figure).stat().st_size > 10_000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_figures_are_measured_from_the_logs(runs, tmp_path):
    rows = {r["controller"]: r for r in compare_runs(runs, tmp_path)}
    for name, results in runs.items():
        row = rows[name]
        logs = [r.log for r in results]
        # Independent recomputation: trapezoid-free ZOH sums with the tick period.
        period = 1.0 / logs[0].meta["controller_rate_hz"]
        impulse = np.mean([np.sum(np.clip(log["thrust_applied"], 0, None)) * period for log in logs])
        assert row["thrust_impulse_Ns"] == pytest.approx(impulse, rel=1e-9)
        work = np.mean([np.sum(np.clip(log["tau_applied"] * log["qd"], 0, None)) * period for log in logs])
        assert row["leg_work_J"] == pytest.approx(work, rel=1e-9)
        steps = np.concatenate([log["wall_controller_step_us"] for log in logs])
        assert row["wall_compute_us_median"] == pytest.approx(np.median(steps))
        assert row["wall_deadline_misses"] == int(np.sum(steps > DEADLINE_US))
        latency = np.concatenate([log["compute_latency_s"] for log in logs]) * 1e6
        assert row["compute_latency_us_p99"] == pytest.approx(np.percentile(latency, 99))
        assert row["timing_mode"] == "modeled"
        assert row["fallback_ticks"] == sum(int(np.sum(log["diag_fallback"] > 0)) for log in logs)
        roll = np.degrees(np.concatenate([log["roll"] for log in logs]))
        assert row["roll_rms_deg"] == pytest.approx(math.sqrt(np.mean(roll**2)))
        assert row["roll_range_deg"] == pytest.approx([roll.min(), roll.max()])
        assert row["runs_survived"] == sum(not r.fell for r in results)
        assert row["thrust_impulse_Ns"] > 0 and row["rotor_induced_energy_J"] > 0
    # The MPCs report their solve latencies (modeled: the packaged medians); the HFA has no solve stage.
    from hopopt.timing import load_timing

    assert rows["hfa"]["solve_latency_ms_median"] is None and rows["hfa"]["wall_solve_us_median"] is None
    for name in ("mpc", "nmpc"):
        model = load_timing(name).solve
        assert model.quantile(0.05) * 1e3 < rows[name]["solve_latency_ms_median"] < model.quantile(0.95) * 1e3
        assert rows[name]["wall_solve_us_median"] > 0


def test_compare_refuses_unequal_conditions(runs, tmp_path):
    with pytest.raises(ValueError, match="different seeds"):
        compare_runs({"hfa": runs["hfa"], "mpc": runs["mpc"][:1]}, tmp_path)
    with pytest.raises(ValueError, match="non-empty"):
        compare_runs({}, tmp_path)
    with pytest.raises(TypeError):
        compare_runs({"hfa": [object()]}, tmp_path)
