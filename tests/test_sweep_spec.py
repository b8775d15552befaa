"""Sweep specs: parsing, validation before any run (errors name the key), expansion, task keys; scenario overrides."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hopopt.sim.scenario import ScenarioError, apply_scenario_values, scenario_data, scenario_with_values
from hopopt.sweep.point import RunPoint, flatten_summary
from hopopt.sweep.spec import SpecError, load_spec, packaged_specs, spec_from_dict

HOP_IN_PLACE = {"scenario.command.t_s": [0.0], "scenario.command.v_x_mps": [0.0], "scenario.command.v_y_mps": [0.0]}


def _spec(axes, **extra):
    data = {"scenario": "indoor", "controllers": ["hfa"], "sensing": "ideal", "seeds": "0-1", "duration_s": 0.4, "axes": axes}
    data.update(extra)
    return spec_from_dict(data)


# --------------------------------------------------------------------------- scenario overrides


def test_scenario_with_values_sets_dotted_fields_and_validates():
    scenario = scenario_with_values("push", {"terrain[0].mu": 0.3, "push[1].force_N[0]": 10.0, "push[0].start_s": 1.0,
                                             "wind.mean_mps[1]": 2.0, "duration_s": 6.0})  # fmt: skip
    assert scenario.terrain.patches[0].law.mu == 0.3
    assert scenario.pushes[1].force == (10.0, 0.0, 0.0) and scenario.pushes[0].start == 1.0
    assert scenario.wind.mean[1] == 2.0 and scenario.duration == 6.0
    data, _ = scenario_data("push")
    assert apply_scenario_values(data, {"terrain[0].mu": 0.1}) is not data and data["terrain"][0]["mu"] == 0.7  # a copy


@pytest.mark.parametrize("values, key", [
    ({"terrain[0].mu": -0.1}, "terrain[0].mu"),
    ({"terrain[4].mu": 0.5}, "terrain[4].mu"),
    ({"terrain[0].friction": 0.5}, "terrain[0].friction"),
    ({"wind.mean_mps[0]": 1.0}, "wind.mean_mps[0]"),
    ({"push[0].start_s": 99.0}, "push[0].start_s"),
])  # fmt: skip
def test_scenario_with_values_errors_name_the_key(values, key):
    with pytest.raises(ScenarioError, match=r"^" + key.replace("[", r"\[").replace("]", r"\]")):
        scenario_with_values("indoor" if "wind" in key else "push", values)


# --------------------------------------------------------------------------- rejected before any run


@pytest.mark.parametrize("axes, extra, key", [
    ({"robot.masss": [3.0]}, {}, "axes.robot.masss: robot.masss: no such parameter"),
    ({"plant.robot.mass": [3.5, -1.0]}, {}, "axes.plant.robot.mass = -1.0: robot.mass: must be positive"),
    ({"scenario.terrain[0].mu": "0:0.8:3"}, {}, "axes.scenario.terrain[0].mu = 0.0: terrain[0].mu: must be positive"),
    ({"plant.robot.mass": []}, {}, "axes.plant.robot.mass: empty axis"),
    ({"plant.robot.mass": "3:4:0"}, {}, "axes.plant.robot.mass: empty axis"),
    ({"robots.mass": [3.0]}, {}, "axes.robots.mass: unknown namespace"),
    ({"push.magnitude_N": [1.0]}, {}, "axes.push.magnitude_N: a push.* axis needs a [push] table"),
    ({"push.force": [1.0]}, {"push": {}}, "axes.push.force: unknown push field"),
    ({"push.phase": ["flight", "landing"]}, {"push": {}}, "axes.push.phase = 'landing'"),
    ({"sensing.noise_scale": [1.0, 2.0]}, {}, "sensing.noise_scale: the 'ideal' preset has no noise"),
    ({"controller.loop.solve_rate_hz": [50.0]}, {}, "controller (hfa)"),
    ({"plant.robot.mass": "3:4:2"}, {"controllers": ["hfa", "pid"]}, "controllers: unknown controller 'pid'"),
    ({"plant.robot.mass": "3:4:2"}, {"controllers": ["no_such_module:make"]}, "controllers: controller no_such_module:make"),
    ({"plant.robot.mass": "3:4:2"}, {"combine": "sobol"}, "combine: must be 'grid' or 'latin_hypercube'"),
    ({"plant.robot.mass": "3:4:2"}, {"combine": "latin_hypercube"}, "samples: required"),
    ({"plant.robot.mass": "uniform(3, 4)"}, {}, "axes.plant.robot.mass: a uniform axis needs a count"),
    ({"plant.robot.mass": "3:4:2"}, {"seeds": "4-1"}, "seeds:"),
    ({"plant.robot.mass": "3:4:2"}, {"plant": "mujoco"}, "plant: must be one of"),
    ({"plant.robot.mass": "3:4:2"}, {"nominal": {"robot.mass": 3.0}}, "nominal.robot.mass: is not an axis"),
    ({"plant.robot.mass": "3:4:2"}, {"colour": "red"}, "colour: unknown key"),
])  # fmt: skip
def test_bad_specs_are_rejected_before_any_run_naming_the_key(axes, extra, key):
    with pytest.raises(SpecError) as info:
        _spec(axes, **extra).points()
    assert key in str(info.value)
    assert isinstance(info.value, ValueError)


def test_missing_scenario_file_and_missing_keys_are_named(tmp_path):
    with pytest.raises(SpecError, match="^scenario: 'nowhere.toml' is not a file"):
        spec_from_dict({"scenario": "nowhere.toml", "controllers": ["hfa"], "axes": {}})
    with pytest.raises(SpecError, match="^axes: missing"):
        spec_from_dict({"scenario": "indoor", "controllers": ["hfa"]})
    bad = tmp_path / "bad.toml"
    bad.write_text("scenario = \n")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_spec(bad)


# --------------------------------------------------------------------------- expansion


def test_grid_expands_samples_times_controllers_times_seeds_with_distinct_stable_keys():
    spec = _spec({"plant.robot.mass": "3.0:4.5:4", "scenario.terrain[0].mu": [0.4, 0.8]}, fixed=HOP_IN_PLACE)
    points = spec.points()
    assert len(points) == 4 * 2 * 2
    assert [p.index for p in points] == list(range(16))
    assert points[0].axis_values == (("plant.robot.mass", 3.0), ("scenario.terrain[0].mu", 0.4)) and points[0].seed == 0
    assert points[1].seed == 1 and points[2].axis_values[1] == ("scenario.terrain[0].mu", 0.8)
    keys = [p.key for p in points]
    assert len(set(keys)) == len(keys) and all(len(k) == 64 for k in keys)
    again = _spec({"plant.robot.mass": "3.0:4.5:4", "scenario.terrain[0].mu": [0.4, 0.8]}, fixed=HOP_IN_PLACE).points()
    assert [p.key for p in again] == keys  # a hash of the content, the same in every process
    # The key follows the content, not the labels: the same run by another path has the same key.
    data = json.loads(points[0].scenario)
    assert data["terrain"][0]["mu"] == 0.4 and data["command"]["v_x_mps"] == [0.0]
    # The spec's duration is the run's; the scenario keeps its own (a later push is not reached, not an error).
    assert data["duration_s"] == 9.4 and points[0].duration == 0.4
    plant = json.loads(points[0].plant_params)["robot"]["mass"]["value"]
    controller = json.loads(points[0].controller_params)["robot"]["mass"]["value"]
    assert (plant, controller) == (3.0, 3.75)


def test_key_changes_with_everything_that_defines_the_run():
    base = _spec({"plant.robot.mass": [3.5]}).points()[0]
    others = [
        _spec({"plant.robot.mass": [3.6]}).points()[0],
        _spec({"robot.mass": [3.5]}).points()[0],  # both models, not the plant only
        _spec({"plant.robot.mass": [3.5]}, duration_s=0.5).points()[0],
        _spec({"plant.robot.mass": [3.5]}, sensing="realistic").points()[0],
        _spec({"plant.robot.mass": [3.5]}, seeds="2").points()[0],
        _spec({"plant.robot.mass": [3.5]}, plant="multibody").points()[0],
        _spec({"plant.robot.mass": [3.5]}, controllers=["mpc"]).points()[0],
        _spec({"plant.robot.mass": [3.5]}, controllers=["mpc"], controller_settings={"mpc": {"loop.solve_rate_hz": 50.0}}).points()[0],
        _spec({"plant.robot.mass": [3.5]}, fixed={"scenario.terrain[0].mu": 0.5}).points()[0],
    ]
    keys = {p.key for p in others} | {base.key}
    assert len(keys) == len(others) + 1
    import dataclasses

    assert dataclasses.replace(base, version="9.9", _key="").key != base.key
    assert dataclasses.replace(base, index=7, axis_values=(("x.y", 1.0),), _key="").key == base.key  # labels are not content


def test_uniform_and_latin_hypercube_are_seeded_and_stratified():
    axes = {"plant.robot.mass": {"uniform": [3.0, 4.5], "count": 5}, "scenario.terrain[0].mu": "uniform(0.2, 0.8)"}
    a = _spec(axes, samples=3, seeds="0").points()
    b = _spec(axes, samples=3, seeds="0").points()
    assert len(a) == 15 and [p.key for p in a] == [p.key for p in b]
    masses = sorted({dict(p.axis_values)["plant.robot.mass"] for p in a})
    assert len(masses) == 5 and all(3.0 <= m <= 4.5 for m in masses)
    c = _spec(axes, samples=3, seeds="0", sampling_seed=1).points()
    assert {p.key for p in c} != {p.key for p in a}

    lhs = _spec({"plant.robot.mass": "3.0:4.5:2", "scenario.terrain[0].mu": "uniform(0.2, 0.8)", "push.phase": ["flight", "stance"]},
                combine="latin_hypercube", samples=10, seeds="0", push={}).points()  # fmt: skip
    assert len(lhs) == 10 * 2  # list axes are crossed with the hypercube
    masses = np.array([dict(p.axis_values)["plant.robot.mass"] for p in lhs[::2]])
    mus = np.array([dict(p.axis_values)["scenario.terrain[0].mu"] for p in lhs[::2]])
    # One draw in each tenth of every range axis.
    assert sorted(np.floor((masses - 3.0) / 0.15).astype(int)) == list(range(10))
    assert sorted(np.floor((mus - 0.2) / 0.06).astype(int)) == list(range(10))


def test_push_axes_build_the_force_and_the_trigger():
    spec = _spec({"push.magnitude_N": [20.0], "push.direction_deg": [90.0], "push.phase": ["flight", "stance"]},
                 push={"point": "rotor_2", "duration_s": 0.04, "hop": 2, "delay_s": {"flight": 0.1}}, seeds="0")  # fmt: skip
    flight, stance = spec.points()
    push = json.loads(flight.scenario)["push"][-1]
    assert push["force_N"][0] == pytest.approx(0.0, abs=1e-12) and push["force_N"][1] == pytest.approx(20.0)
    assert push["point"] == "rotor_2" and push["duration_s"] == 0.04
    assert (flight.push_trigger.phase, flight.push_trigger.hop, flight.push_trigger.delay_s) == ("flight", 2, 0.1)
    assert (stance.push_trigger.phase, stance.push_trigger.delay_s) == ("stance", 0.0)
    fixed = _spec({"push.start_s": [0.1, 0.2]}, push={"start_s": 0.1}, seeds="0").points()
    assert fixed[1].push_trigger is None and json.loads(fixed[1].scenario)["push"][-1]["start_s"] == 0.2
    with pytest.raises(SpecError, match="^push: give either phase"):
        _spec({"push.magnitude_N": [1.0]}, push={"phase": "flight", "start_s": 0.1})


def test_sensing_noise_scale_scales_every_noise_field():
    points = _spec({"sensing.noise_scale": [0.0, 2.0]}, sensing="realistic", seeds="0").points()
    from hopopt.sim.sensing import PRESETS

    quiet, loud = (dict(p.sensing) for p in points)
    ref = PRESETS["realistic"]
    assert quiet["gyro_noise"] == 0.0 and loud["gyro_noise"] == 2 * ref.gyro_noise and loud["attitude_bias"] == 2 * ref.attitude_bias
    assert loud["encoder_resolution"] == ref.encoder_resolution and loud["latency_mean"] == ref.latency_mean


def test_nominal_values_and_overrides_of_the_packaged_specs():
    assert {"push_map", "model_error", "friction_lag"} <= set(packaged_specs())
    spec = load_spec("model_error", seeds="0-1", duration=1.0, controllers="hfa")
    assert spec.controllers == ("hfa",) and spec.seeds == (0, 1) and spec.duration == 1.0
    assert [a.nominal for a in spec.axes] == [3.75, 0.045]
    full = load_spec("friction_lag")
    assert len(full.seeds) >= 5 and [a.nominal for a in full.axes] == [0.8, 0.03]
    push = load_spec("push_map")
    assert len(push.seeds) >= 5 and push.axes[0].nominal == 0.0
    assert len(push.points()) == 9 * 8 * 2 * 3 * 5


def test_flatten_summary_names_nested_values_and_prefixes_measured_ones():
    flat = flatten_summary({"roll_range_deg": [-1.0, 2.0], "vel_rmse_mps": {"x": 0.1, "y": 0.2}, "events": {"touchdown": 3},
                            "controller_step_us": {"median": 5.0}, "realtime_factor": 3.0, "wall_time_s": 1.0,
                            "fall_time_s": None, "x": math.nan})  # fmt: skip
    assert flat == {"roll_range_deg_min": -1.0, "roll_range_deg_max": 2.0, "vel_rmse_mps_x": 0.1, "vel_rmse_mps_y": 0.2,
                    "events_touchdown": 3, "wall_controller_step_us_median": 5.0, "wall_realtime_factor": 3.0,
                    "wall_time_s": 1.0, "fall_time_s": None, "x": None}  # fmt: skip


def test_points_are_picklable():
    import pickle

    point = _spec({"plant.robot.mass": [3.5]}, push={}).points()[0]
    clone = pickle.loads(pickle.dumps(point))
    assert isinstance(clone, RunPoint) and clone == point and clone.key == point.key
