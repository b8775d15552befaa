"""The four paper scenarios with the HFA in the loop: short versions, and the full indoor run."""

from __future__ import annotations

import numpy as np
import pytest

from hopopt.analysis.metrics import SUMMARY_KEYS, hop_touchdowns, summarize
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
    """`--no-propellers` on the 30 deg slope: the robot falls (the paper's Fig. 1: unstable), with propellers it
    is still upright when the leg-only robot has long fallen (the full-length claim is in test_paper_scenarios)."""
    off = simulate(
        params, "slope", HFAController(params, propellers_enabled=False), duration=1.5, progress=False,
        propellers_enabled=False,
    )  # fmt: skip
    assert np.all(off.log["thrust"] == 0.0)
    assert off.meta["propellers_enabled"] is False
    assert off.log.events_named("touchdown")
    assert off.fell and off.meta["fall_time_s"] < 1.0, off.meta["fall_time_s"]
    # It tips down the slope: the tilt grows past 30 deg before the run stops.
    tilt = np.degrees(np.maximum(np.abs(off.log["roll"]), np.abs(off.log["pitch"])))
    assert tilt.max() > 30.0
    on = simulate(params, "slope", HFAController(params), duration=1.5, progress=False)
    assert not on.fell and len(hop_touchdowns(on.log)) >= 2
    assert np.degrees(np.maximum(np.abs(on.log["roll"]), np.abs(on.log["pitch"]))).max() < 30.0


def test_full_indoor_run_keeps_hopping(params):
    """The paper's indoor run (9.4 s, piecewise forward and lateral commands) on the SRB plant with the HFA.

    The closed loop is sensitive: trajectories from 1e-13 apart (the onboard
    twin) separate within seconds. With zero compute latency none of seeds
    0-47 fell; with the modeled timing 7 of seeds 0-7 keep hopping (README),
    so this one run (seed 0) is one sample of that sweep.
    """
    result = simulate(params, "indoor", HFAController(params), progress=False)
    log, summary = result.log, summarize(result.log, params)
    assert not summary["fell"], f"fell at {summary['fall_time_s']} s: {summary['fall_reason']}"
    # Hopping to the end: regular hops, the last touchdown in the final second.
    touchdowns = hop_touchdowns(log)
    assert summary["hops"] >= 12
    assert touchdowns[-1] > log["t"][-1] - 1.0
    assert np.diff(touchdowns).max() < 1.0
    # The state machine saw every stance: each plant contact longer than 20 ms
    # has controller stance ticks (a missed touchdown runs a whole stance on the
    # flight joint PD, with no force allocation).
    t, contact, stance = log["t"], log["contact_mode"] != 0, log["phase"] > 0.5
    change = np.diff(np.concatenate([[0], contact.astype(int), [0]]))
    for start, stop in zip(np.flatnonzero(change == 1), np.flatnonzero(change == -1)):
        if t[stop - 1] - t[start] > 0.02:
            assert stance[start:stop].any(), f"stance at {t[start]:.3f} s missed by the state machine"
    # The lateral command's two segments (peaks 1.6 and 0.94 m/s) are followed in sign and roughly in size.
    v_y = log["v_y"]
    assert v_y[(t > 4.1) & (t < 5.9)].max() > 0.8
    assert v_y[(t > 6.3) & (t < 8.1)].max() > 0.4
