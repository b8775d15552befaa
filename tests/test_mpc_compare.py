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
    table = (tmp_path / "compare.md").read_text().split("## Compute per tick")[0]  # the first table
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


def test_seed_statistics_are_the_median_and_range_over_the_seeds(runs):
    from hopopt.analysis.compare import seed_statistics

    logs = [r.log for r in runs["hfa"]]
    stats = seed_statistics(logs, lambda log: np.degrees(log["roll"]))
    n = min(len(log) for log in logs)
    stack = np.degrees(np.stack([log["roll"][:n] for log in logs]))  # the runs tick together: row k is tick k of each
    np.testing.assert_allclose(stats.median[:n], np.median(stack, axis=0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(stats.lo[:n], stack.min(axis=0))
    np.testing.assert_array_equal(stats.hi[:n], stack.max(axis=0))
    assert np.all(stats.alive[:n] == len(logs))
    # A run that stops early (a fall) leaves the statistics at its last tick; the others make them after it.
    short = logs[0]
    cut = type(short)({name: short[name][: n // 2] for name in short.names}, short.events, short.meta)
    partial = seed_statistics([cut, logs[1]], lambda log: log["v_x"])
    np.testing.assert_array_equal(partial.alive[: n // 2], 2)
    np.testing.assert_array_equal(partial.alive[n // 2 : n], 1)
    np.testing.assert_array_equal(partial.median[n // 2 : n], logs[1]["v_x"][n // 2 : n])


def test_compare_figures_draw_every_seed_and_keep_the_logs(runs, tmp_path):
    from hopopt.analysis.compare import draw_seed_figure, seed_statistics
    from hopopt.analysis.run_figures import PNG_DPI, pixel_envelope
    from hopopt.sim.log import RunLog

    rows = compare_runs(runs, tmp_path, keep_logs=True)
    logs_by_name = {name: [r.log for r in results] for name, results in runs.items()}
    for row in rows:  # every run's log, as it was
        results = runs[row["controller"]]
        assert row["logs"] == [f"logs/{row['controller']}_seed{r.log.meta['seed']}/log.npz" for r in results]
        for path, result in zip(row["logs"], results):
            kept = RunLog.load(tmp_path / path)
            np.testing.assert_array_equal(kept["roll"], result.log["roll"])
            assert kept.meta["seed"] == result.log.meta["seed"]
    figure = draw_seed_figure(logs_by_name, "velocity")
    assert "seeds [0, 1]" in figure._suptitle.get_text()
    box = figure.axes[0].get_position()
    n_columns = int(round(figure.get_figwidth() * (box.x1 - box.x0) * PNG_DPI))
    reference = logs_by_name["hfa"][0]
    contact = reference["contact_mode"] != 0
    for ax, signal in zip(figure.axes, ("v_x", "v_y")):
        assert ax.get_ylabel() == f"{signal} [m/s]"  # the unit style of run.png
        (stance,) = [c for c in ax.collections if c.get_gid() == "stance"]  # the reference run's: hfa seed 0
        assert len(stance.get_paths()) == int(contact[0]) + int(np.sum(contact[1:] & ~contact[:-1]))
        for name, logs in logs_by_name.items():
            stats = seed_statistics(logs, lambda log: log[signal])
            (median,) = [line for line in ax.lines if line.get_gid() == f"median:{name}"]
            t0, t1 = ax.get_xlim()
            drawn = pixel_envelope(median.get_xdata(), median.get_ydata(), n_columns, (t0, t1))
            exact = pixel_envelope(stats.t, stats.median, n_columns, (t0, t1))
            np.testing.assert_array_equal(drawn.lo, exact.lo)
            np.testing.assert_array_equal(drawn.hi, exact.hi)
            (band,) = [c for c in ax.collections if c.get_gid() == f"range:{name}"]
            y = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
            assert y.min() == pytest.approx(np.nanmin(stats.lo)) and y.max() == pytest.approx(np.nanmax(stats.hi))
    legend = figure.axes[0].get_legend()
    figure.draw_without_rendering()
    assert legend.get_window_extent().x0 >= figure.axes[0].get_window_extent().x1  # outside the data
    assert "stance of hfa" in " ".join(t.get_text() for t in legend.get_texts())
    with pytest.raises(ValueError, match="figure_name"):
        draw_seed_figure(logs_by_name, "thrust")


def test_cli_compare_takes_keep_logs():
    from hopopt.cli import build_parser

    assert build_parser().parse_args(["compare", "indoor", "--keep-logs"]).keep_logs is True
    assert build_parser().parse_args(["compare", "indoor"]).keep_logs is False
