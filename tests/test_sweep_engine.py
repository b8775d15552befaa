"""The sweep engine on real Dask clusters: same rows on 1 and 2 workers and by calling `simulate`
directly, a killed worker, error rows, model error through the recorded parameters of plant and controller."""

from __future__ import annotations

import os
import signal

import pytest

from hopopt.analysis.metrics import summarize
from hopopt.experiment import ControllerSpec
from hopopt.params import load, with_values
from hopopt.sim import simulate
from hopopt.sim.scenario import scenario_with_values
from hopopt.sim.sensing import PRESETS
from hopopt.sweep import ResultStore, run_points, run_sweep, spec_from_dict
from hopopt.sweep.point import MEASURED_PREFIX, flatten_summary, params_digest

DURATION = 0.4  # s simulated: one touchdown and liftoff after the drop
PUSH = {"start_s": 0.25, "duration_s": 0.05, "point": "trunk"}


def _deterministic(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith(MEASURED_PREFIX)}


def _spec(**extra):
    data = {
        "scenario": "indoor", "controllers": ["hfa"], "plant": "srb", "sensing": "realistic", "seeds": "0-1",
        "duration_s": DURATION, "push": PUSH,
        "axes": {"plant.robot.mass": [3.5, 4.0], "push.magnitude_N": [0.0, 60.0]},
    }  # fmt: skip
    data.update(extra)
    return spec_from_dict({k: v for k, v in data.items() if v is not None})


@pytest.fixture(scope="module")
def points():
    return _spec().points()


@pytest.fixture(scope="module")
def rows_two_workers(points, tmp_path_factory):
    out = tmp_path_factory.mktemp("two")
    outcome = run_sweep(points, out, workers=2, progress=False)
    assert (outcome.total, outcome.computed, outcome.reused, outcome.failed) == (8, 8, 0, 0) and not outcome.interrupted
    return ResultStore(out).read_results()


def test_two_workers_one_worker_and_direct_simulate_give_the_same_rows(points, rows_two_workers, tmp_path):
    one = tmp_path / "one"
    run_sweep(points, one, workers=1, progress=False)
    rows_one = ResultStore(one).read_results()
    assert [r["key"] for r in rows_two_workers] == [p.key for p in points]  # the spec's order, whoever finished first
    assert [_deterministic(r) for r in rows_two_workers] == [_deterministic(r) for r in rows_one]
    assert {r["status"] for r in rows_one} <= {"ok", "fell"}
    assert any(k.startswith(MEASURED_PREFIX) for k in rows_one[0])  # measured columns exist, and say so

    # The same runs by hand: parameters, scenario, controller, simulate, summarize.
    nominal = load()
    for point, row in zip(points, rows_one):
        values = dict(point.axis_values)
        plant_params = with_values(nominal, {"robot.mass": values["plant.robot.mass"]})
        scenario = scenario_with_values("indoor", {"duration_s": DURATION, "push": [{**PUSH, "force_N": [values["push.magnitude_N"], 0.0, 0.0]}]})
        result = simulate(plant_params, scenario, ControllerSpec("hfa")(nominal), plant="srb", sensing=PRESETS["realistic"],
                          seed=point.seed, duration=DURATION, progress=False)  # fmt: skip
        direct = flatten_summary(summarize(result.log, plant_params))
        compared = {k: v for k, v in direct.items() if not k.startswith(MEASURED_PREFIX) and k != "controller"}
        assert compared == {k: row.get(k) for k in compared}, f"point {point.index}"
        assert row["status"] == ("fell" if direct["fell"] else "ok")


def test_model_error_changes_the_plant_and_not_the_controller(rows_two_workers):
    nominal = load()
    for row in rows_two_workers:
        mass = row["plant.robot.mass"]
        # Recorded from the objects the run used: the plant's Params and the controller's own copy.
        assert row["plant_param.robot.mass"] == mass and row["controller_param.robot.mass"] == nominal.robot.mass == 3.75
        assert row["plant_params_sha256"] == params_digest(with_values(nominal, {"robot.mass": mass}))
        assert row["controller_params_sha256"] == params_digest(nominal)
    both = run_points(_spec(axes={"robot.mass": [3.5]}, seeds="0", push=None).points(), workers=0)
    assert both[0]["plant_param.robot.mass"] == both[0]["controller_param.robot.mass"] == 3.5
    assert both[0]["plant_params_sha256"] == both[0]["controller_params_sha256"]


def test_killing_a_worker_mid_sweep_still_gives_every_row(points, rows_two_workers, tmp_path):
    from dask.distributed import Client, LocalCluster

    killed = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, Client(cluster) as client:
        pids = sorted(client.run(os.getpid).values())

        def kill_one(point, row):
            if not killed:  # both workers are busy with the next runs now
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])

        outcome = run_sweep(points, tmp_path, client=client, progress=False, on_row=kill_one)
    assert killed and outcome.computed == len(points) and outcome.failed == 0
    rows = ResultStore(tmp_path).read_results()
    assert [r["key"] for r in rows] == [p.key for p in points]
    assert [_deterministic(r) for r in rows] == [_deterministic(r) for r in rows_two_workers]


def test_a_run_that_raises_is_an_error_row_not_the_end_of_the_sweep(tmp_path):
    spec = _spec(controllers=["hfa", "sweep_helpers:raising_controller"], seeds="0", axes={"plant.robot.mass": [3.5]}, push=None)
    outcome = run_sweep(spec.points(), tmp_path, workers=0, progress=False)
    assert (outcome.total, outcome.computed, outcome.failed) == (2, 2, 1)
    ok, bad = ResultStore(tmp_path).read_results()
    assert ok["status"] == "ok" and ok["error"] is None
    assert bad["status"] == "error" and "RuntimeError: this factory always fails" in bad["error"]
    # A push whose hop never comes in the run: an error row naming why.
    late = _spec(seeds="0", axes={"push.magnitude_N": [10.0]}, push={"phase": "stance", "hop": 5})
    row = run_points(late.points(), workers=0)[0]
    assert row["status"] == "error" and "push.phase" in row["error"] and "hop 5" in row["error"]


def test_resume_runs_only_missing_and_error_keys_and_refuses_a_used_folder(points, rows_two_workers, tmp_path):
    store = ResultStore(tmp_path)
    kept = [r for r in rows_two_workers[:3]]
    store.write_rows([{**kept[0], "status": "error", "error": "RuntimeError: transient"}, *kept[1:]])
    with pytest.raises(ValueError, match="already holds a sweep"):
        run_sweep(points, tmp_path, workers=0, progress=False)
    outcome = run_sweep(points, tmp_path, workers=0, resume=True, progress=False)
    assert (outcome.computed, outcome.reused) == (len(points) - 2, 2)  # the error row ran again
    rows = store.read_results()
    assert [_deterministic(r) for r in rows] == [_deterministic(r) for r in rows_two_workers]


def test_keep_logs_stores_each_runs_log_by_key(tmp_path):
    from hopopt.sim import RunLog

    points = _spec(seeds="0", axes={"plant.robot.mass": [3.5]}, push=None).points(keep_logs=True)
    run_sweep(points, tmp_path, workers=0, progress=False)
    log = RunLog.load(tmp_path / "logs" / f"{points[0].key}.npz")
    row = ResultStore(tmp_path).read_results()[0]
    assert "_log_npz" not in row and len(log.events_named("touchdown")) == row["events_touchdown"]
    in_memory = run_points(points, workers=0)[0]
    assert isinstance(in_memory["log"], RunLog) and in_memory["hops"] == row["hops"]
