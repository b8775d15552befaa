"""`hopopt.shadow`: a controller with its twin stepped beside it, both timed on the same ticks.

What must hold for the compare table's Python-vs-onboard compute to mean
anything: the shadow never acts on the plant (the run is bit for bit the
unshadowed one), the twin computes the same thing on the same inputs (its
actuation within 1e-9 on every tick, plans of the MPC arriving at the same
ticks), and the table's figures are the logged per-tick times.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from hopopt.analysis.compare import compare_runs
from hopopt.experiment import ControllerSpec, compare, make_controller
from hopopt.shadow import SHADOW_KEYS, ShadowedController, twin_of
from hopopt.sim import simulate

DURATION = 0.6  # s: the drop from the apex, a stance and the start of the next flight
PLANT_SIGNALS = ("p", "v", "R", "omega", "q", "qd", "tau_applied", "thrust_applied", "contact_mode", "compute_latency_s")


def _run(params, controller, duration=DURATION, **kwargs):
    return simulate(params, "indoor", controller, plant="srb", sensing="realistic", seed=3, duration=duration,
                    progress=False, **kwargs).log  # fmt: skip


@pytest.fixture(scope="module")
def shadowed_logs(params):
    """For hfa and mpc: the plain run and the run with the twin beside it."""
    out = {}
    for name in ("hfa", "mpc"):
        plain = _run(params, make_controller(name, params))
        shadowed = _run(params, ControllerSpec(name, (("shadow_twin", True),))(params))
        out[name] = (plain, shadowed)
    return out


@pytest.mark.parametrize("name", ["hfa", "mpc"])
def test_the_shadow_never_acts_on_the_plant(shadowed_logs, name):
    plain, shadowed = shadowed_logs[name]
    assert len(plain) == len(shadowed) == round(DURATION * 500)
    for signal in PLANT_SIGNALS:
        np.testing.assert_array_equal(shadowed[signal], plain[signal], err_msg=signal)
    assert [(e.name, e.t) for e in shadowed.events] == [(e.name, e.t) for e in plain.events]
    assert len(plain.events_named("touchdown")) >= 1  # the window holds a stance


@pytest.mark.parametrize("name", ["hfa", "mpc"])
def test_the_twin_computes_the_same_actuation_on_every_tick(shadowed_logs, name):
    _, log = shadowed_logs[name]
    for key in SHADOW_KEYS:
        assert f"diag_{key}" in log
    # The twins agree to ~1e-11 on the same inputs; an MPC plan arriving one tick apart
    # would differ by newtons, so this also says the shadow's solve latencies are the driver's.
    assert np.max(log["diag_twin_tau_deviation"]) < 1e-9
    assert np.max(log["diag_twin_thrust_deviation"]) < 1e-9
    assert np.all(log["diag_wall_python_step_us"] > 0) and np.all(log["diag_wall_onboard_call_us"] > 0)
    assert log.unit("diag_twin_tau_deviation") == "N m" and log.unit("diag_wall_onboard_step_us") == "us"
    if name == "mpc":
        solved = log["diag_solved_this_tick"] > 0
        assert solved.sum() >= 10 and (~solved).sum() >= 10


def test_an_onboard_driver_with_its_python_shadow(params):
    plain = _run(params, make_controller("hfa-onboard", params), duration=0.3)
    shadowed = _run(params, ControllerSpec("hfa-onboard", (("shadow_twin", True),))(params), duration=0.3)
    for signal in PLANT_SIGNALS:
        np.testing.assert_array_equal(shadowed[signal], plain[signal], err_msg=signal)
    # The onboard column is the C step's own clock (the call column, the ctypes call around it, is a wall-clock
    # figure and is not compared here: timing belongs in benchmarks/).
    np.testing.assert_array_equal(shadowed["diag_wall_onboard_step_us"], shadowed["diag_wall_step_time_us"])
    assert np.all(np.isfinite(shadowed["diag_wall_onboard_call_us"]))
    assert np.max(shadowed["diag_twin_tau_deviation"]) < 1e-9


def test_the_compare_row_is_the_logged_times(shadowed_logs, tmp_path):
    results = {name: [logs[1]] for name, logs in shadowed_logs.items()}
    rows = {row["controller"]: row for row in compare_runs(results, tmp_path)}
    for name, row in rows.items():
        log = results[name][0]
        python, onboard = log["diag_wall_python_step_us"], log["diag_wall_onboard_step_us"]
        assert row["python_implementation"] == name and row["onboard_implementation"] == f"{name}-onboard"
        assert row["wall_python_compute_us_median"] == pytest.approx(np.median(python), rel=1e-12)
        assert row["wall_onboard_compute_us_p99"] == pytest.approx(np.percentile(onboard, 99), rel=1e-12)
        assert row["wall_onboard_speedup"] == pytest.approx(np.mean(python) / np.mean(onboard), rel=1e-12)
        assert row["twin_tau_deviation_max_Nm"] == pytest.approx(np.max(log["diag_twin_tau_deviation"]))
        # The row's own wall compute is the driver's step, not the driver plus its shadow.
        assert row["wall_compute_us_median"] == pytest.approx(np.median(python), rel=1e-12)
    text = (tmp_path / "compare.md").read_text()
    assert "## Compute per tick: Python and onboard, measured in the same runs" in text
    assert "| hfa | hfa |" in text and "| mpc | mpc |" in text


def test_an_unshadowed_row_has_only_its_own_side(params, tmp_path):
    logs = {"hfa-onboard": [_run(params, make_controller("hfa-onboard", params), duration=0.1)]}
    row = compare_runs(logs, tmp_path)[0]
    log = logs["hfa-onboard"][0]
    assert row["wall_python_compute_us_median"] is None and row["wall_onboard_speedup"] is None
    assert row["wall_onboard_compute_us_median"] == pytest.approx(np.median(log["diag_wall_step_time_us"]), rel=1e-12)
    assert row["wall_onboard_call_us_median"] == pytest.approx(np.median(log["wall_controller_step_us"]), rel=1e-12)


def test_compare_times_both_implementations_and_says_when_it_cannot(params, tmp_path):
    rows = compare("indoor", ["hfa", "nmpc"], params, tmp_path / "modeled", seeds=[0], duration=0.3, progress=False)
    for row in rows:
        assert row["wall_onboard_compute_us_median"] is not None and row["wall_python_compute_us_median"] is not None
        assert row["twin_note"] is None
    nmpc = next(row for row in rows if row["controller"] == "nmpc")
    # nmpc-onboard's RTI step is bit-identical to the Python RTI on the same inputs.
    assert nmpc["twin_tau_deviation_max_Nm"] == 0.0 and nmpc["twin_thrust_deviation_max_N"] == 0.0
    stored = json.loads((tmp_path / "modeled" / "compare.json").read_text())
    assert stored[0]["onboard_implementation"] == "hfa-onboard"
    # Wallclock mode: the shadow would count in the loop's latency, so it is left out, and the row says why.
    rows = compare("indoor", ["hfa"], params, tmp_path / "wall", seeds=[0], duration=0.1, progress=False, timing="wallclock")
    assert rows[0]["wall_onboard_compute_us_median"] is None and "wallclock" in rows[0]["twin_note"]
    assert "wallclock timing mode" in (tmp_path / "wall" / "compare.md").read_text()
    rows = compare("indoor", ["hfa"], params, tmp_path / "off", seeds=[0], duration=0.1, progress=False, twin_timing=False)
    assert rows[0]["wall_onboard_compute_us_median"] is None and rows[0]["twin_note"] is None


def test_bad_pairings_and_settings_are_refused(params):
    assert twin_of("hfa") == "hfa-onboard" and twin_of("nmpc-onboard") == "nmpc" and twin_of("nmpc-full") is None
    hfa = make_controller("hfa", params)
    with pytest.raises(ValueError, match="not the twin"):
        ShadowedController(hfa, "hfa", make_controller("mpc", params), "mpc")
    with pytest.raises(TypeError, match="shadow must be a Controller"):
        ShadowedController(hfa, "hfa", object(), "hfa-onboard")
    with pytest.raises(ValueError, match="no onboard twin"):
        ControllerSpec("nmpc-full", (("shadow_twin", True),)).check()
    with pytest.raises(ValueError, match="true or false"):
        ControllerSpec("hfa", (("shadow_twin", "yes"),)).check()
    with pytest.raises(ValueError, match="built-in"):
        ControllerSpec("user_controllers:make_spring_hopper", (("shadow_twin", True),)).check()
    ControllerSpec("hfa", (("shadow_twin", False),)).check()
    shadowed = ControllerSpec("hfa", (("shadow_twin", True),))(params)
    with pytest.raises(ValueError, match="wallclock"):
        _run(params, shadowed, duration=0.01, timing="wallclock")


def test_cli_compare_takes_no_twin_timing():
    from hopopt.cli import build_parser

    assert build_parser().parse_args(["compare", "indoor", "--no-twin-timing"]).no_twin_timing is True
    assert build_parser().parse_args(["compare", "indoor"]).no_twin_timing is False


def test_a_failing_shadow_is_named(params):
    from hopopt.interface import Command, StateEstimate

    shadowed = ControllerSpec("hfa", (("shadow_twin", True),))(params)
    estimate = StateEstimate(p=[0, 0, 0.7], v=np.zeros(3), R=np.eye(3), omega=np.zeros(3), q=np.zeros(3), qd=np.zeros(3))
    shadowed.reset(estimate)
    shadowed.step(0.01, estimate, Command())
    shadowed.driver.reset(estimate)  # the driver may go back in time now, the shadow may not
    with pytest.raises(RuntimeError, match="shadow twin hfa-onboard of hfa failed at t=0.0 s: t must not decrease"):
        shadowed.step(0.0, estimate, Command())
