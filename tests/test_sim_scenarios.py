"""The four paper scenarios with the HFA in the loop: short versions, and the full indoor run."""

from __future__ import annotations

import numpy as np
import pytest

from hopopt.analysis.metrics import SUMMARY_KEYS, summarize
from hopopt.hfa import HFAController
from hopopt.sim import load_scenario, simulate

SHORT = {"indoor": 1.5, "outdoor": 1.5, "push": 1.8, "slope": 1.0}


@pytest.mark.parametrize("name", sorted(SHORT))
def test_short_scenarios_run_with_the_hfa(params, name):
    scenario = load_scenario(name)
    result = simulate(params, scenario, HFAController(params), duration=SHORT[name], progress=False)
    log = result.log
    summary = summarize(log, params)
    assert set(SUMMARY_KEYS) <= set(summary)
    assert summary["scenario"] == name and summary["sensing"] == scenario.sensing == "realistic"
    assert summary["hops"] >= 2, summary
    touchdowns = log.events_named("touchdown")
    assert touchdowns[0].info["patch"] == scenario.terrain.patches[-1 if name != "outdoor" else 0].name
    # The plant's contact mode and the controller's phase are separate signals: the controller
    # sees stance only once the leg is 20 mm short (later on soft ground), and mostly while the
    # foot is on the ground; in the plant's flight it is mostly in flight too.
    t = log["t"]
    plant_contact, controller_stance = log["contact_mode"] != 0, log["phase"] > 0.5
    assert not np.array_equal(plant_contact, controller_stance)
    assert np.mean(plant_contact[controller_stance]) > 0.8
    assert np.mean(~controller_stance[~plant_contact]) > 0.9
    if name == "push":
        # The rotor-arm push at 1.5 s (20 N for 50 ms) kicks the trunk's roll/pitch rate.
        before = np.abs(log["omega"][(t > 1.40) & (t < 1.5), 0:2]).max()
        during = np.abs(log["omega"][(t > 1.5) & (t < 1.6), 0:2]).max()
        assert during > before + 1.0
    if name == "outdoor":
        assert all(e.info["patch"] == "grass" for e in touchdowns)  # the wooden board starts at x = 0.9 m
        assert np.abs(log["F_wind"]).max() > 0.05


def test_slope_without_propellers(params):
    """`--no-propellers`: rotors at zero thrust, the controller leg-only."""
    result = simulate(
        params, "slope", HFAController(params, propellers_enabled=False), duration=1.0, progress=False,
        propellers_enabled=False,
    )  # fmt: skip
    assert np.all(result.log["thrust"] == 0.0)
    assert result.meta["propellers_enabled"] is False
    assert result.log.events_named("touchdown")
