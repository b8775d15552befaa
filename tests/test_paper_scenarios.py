"""The paper's experiments (Sec. IV, Figs. exp1-exp3 and Fig. 1) at full length on the SRB plant with the HFA.

Each test asserts the paper's qualitative outcome (keeps hopping, recovers,
falls without propellers) and the numbers the paper gives, with the
tolerance stated beside each. Runs: seed 0, realistic sensing, modeled
timing (so the outcome is the same on any machine). Where the simulation
does not reproduce a claim, the test is `xfail(strict=True)` naming issue 15
and the README's "Results" table; the day it starts passing the suite says so.

One run per scenario is shared by the tests of that scenario (module fixtures).
"""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

from hopopt.analysis.metrics import hop_touchdowns, summarize
from hopopt.hfa import HFAController
from hopopt.sim import load_scenario, simulate

pytestmark = pytest.mark.slow

NOT_REPRODUCED = "issue 15 / README 'Results': paper claim not reproduced on the SRB plant (seed 0, modeled timing)"

# Tolerances (the paper reports one trial per experiment, read off its figures):
HOPS_TOLERANCE = 2  # hops per window: +-2 of the paper's count is +-12 % of the hop rate, the spread of
#                     the simulated hop period over seeds (16-17 hops indoor, README)
COMPRESSION_TOLERANCE_MM = 10.0  # the vertical law is the paper's; leg stiffness and impact losses of the
#                                   robot are not modeled exactly (15 % of the 67.3 mm)
ATTITUDE_TOLERANCE_DEG = 3.0  # about the paper's stated precision ("approximately") plus the 0.3 deg IMU bias
STD_TOLERANCE_DEG = 1.0


def _run(params, name, propellers=True):
    result = simulate(params, name, HFAController(params, propellers_enabled=propellers), progress=False,
                      propellers_enabled=propellers)  # fmt: skip
    return result, summarize(result.log, params)


@pytest.fixture(scope="module")
def indoor(params):
    return _run(params, "indoor")


@pytest.fixture(scope="module")
def outdoor(params):
    return _run(params, "outdoor")


@pytest.fixture(scope="module")
def push(params):
    return _run(params, "push")


def _keeps_hopping(result, summary, window_s):
    """Not fallen, the whole window simulated, hops to the end (the last touchdown in the final second)."""
    log = result.log
    assert not summary["fell"], f"fell at {summary['fall_time_s']} s: {summary['fall_reason']}"
    assert summary["duration_s"] == pytest.approx(window_s)
    touchdowns = hop_touchdowns(log)
    assert touchdowns[-1] > log["t"][-1] - 1.0 and np.diff(touchdowns).max() < 1.0
    # Hops counted independently from the plant's contact signal: a contact that begins after at
    # least 20 ms without contact is a hop (the MIN_FLIGHT of the metrics), the first contact too.
    contact = log["contact_mode"] != 0
    t = log["t"]
    starts = np.flatnonzero(contact[1:] & ~contact[:-1]) + 1
    ends = np.flatnonzero(~contact[1:] & contact[:-1]) + 1
    hops = 1 if contact[: starts[0]].sum() == 0 else 0
    hops += sum(1 for s in starts[1:] if t[s] - t[ends[ends < s][-1]] >= 0.02 - 0.004)
    assert abs(hops - summary["hops"]) <= 1  # tick sampling of the 20 ms rule


# --------------------------------------------------------------------------- #
# Indoor (Fig. exp1): 9.4 s, 17 hops, 67.3 mm, roll [-15.8, 3.1], pitch [-3.3, 5.6]
# --------------------------------------------------------------------------- #


def test_indoor_keeps_hopping_with_the_papers_hop_count_and_compression(params, indoor):
    result, summary = indoor
    _keeps_hopping(result, summary, 9.4)
    assert abs(summary["hops"] - 17) <= HOPS_TOLERANCE, summary["hops"]
    # Peak compression recomputed from the log: l0 - ||p_foot|| over the contact ticks.
    log = result.log
    contact = log["contact_mode"] != 0
    compression = 1e3 * (params.robot.l0 - np.linalg.norm(log["p_foot"][contact], axis=1)).max()
    assert compression == pytest.approx(summary["peak_compression_mm"], rel=1e-12)
    assert abs(compression - 67.3) <= COMPRESSION_TOLERANCE_MM, compression
    # The attitude stays within the paper's envelope (its largest |roll| 15.8 deg, |pitch| 5.6 deg).
    roll, pitch = np.degrees(np.abs(log["roll"])).max(), np.degrees(np.abs(log["pitch"])).max()
    assert roll <= 15.8 + ATTITUDE_TOLERANCE_DEG and pitch <= 5.6 + ATTITUDE_TOLERANCE_DEG, (roll, pitch)


@pytest.mark.xfail(strict=True, reason=NOT_REPRODUCED + ": indoor roll reaches +12.4 deg (paper's range [-15.8, +3.1])")
def test_indoor_roll_range_is_the_papers(indoor):
    _, summary = indoor
    low, high = summary["roll_range_deg"]
    assert -15.8 - ATTITUDE_TOLERANCE_DEG <= low and high <= 3.1 + ATTITUDE_TOLERANCE_DEG, (low, high)


# --------------------------------------------------------------------------- #
# Outdoor (Fig. exp2): 13 s across grass to wood, 23 hops, sigma roll 2.1 / pitch 1.0 deg
# --------------------------------------------------------------------------- #


def test_outdoor_keeps_hopping_across_the_grass_to_wood_transition(params, outdoor):
    result, summary = outdoor
    _keeps_hopping(result, summary, 13.0)
    assert abs(summary["hops"] - 23) <= HOPS_TOLERANCE, summary["hops"]
    # The robot did cross: touchdowns on both patches.
    patches = {e.info["patch"] for e in result.log.events_named("touchdown")}
    assert patches == {"grass", "wood"}, patches
    roll = np.degrees(result.log["roll"])
    assert np.std(roll) == pytest.approx(summary["roll_std_deg"], rel=1e-12)
    assert np.std(roll) <= 2.1 + STD_TOLERANCE_DEG


@pytest.mark.xfail(strict=True, reason=NOT_REPRODUCED + ": outdoor pitch std 2.3 deg, range [-10.2, +8.3] deg (paper 1.0, [-2.2, 2.8])")
def test_outdoor_pitch_is_the_papers(outdoor):
    _, summary = outdoor
    low, high = summary["pitch_range_deg"]
    assert abs(summary["pitch_std_deg"] - 1.0) <= STD_TOLERANCE_DEG
    assert -2.2 - ATTITUDE_TOLERANCE_DEG <= low and high <= 2.8 + ATTITUDE_TOLERANCE_DEG


# --------------------------------------------------------------------------- #
# Push (Fig. exp3): 9.6 s, 17 hops; rotor-arm push at 1.5 s, trunk push at 4.9 s
# --------------------------------------------------------------------------- #


def _push_recovery(result, params):
    study = runpy.run_path(str(Path(__file__).resolve().parents[1] / "studies" / "paper_experiments.py"), run_name="study")
    return study["push_recovery"](result.log, load_scenario("push"), params)


def test_push_keeps_hopping_and_the_trunk_push_is_recovered_within_two_hops(params, push):
    result, summary = push
    _keeps_hopping(result, summary, 9.6)
    assert abs(summary["hops"] - 17) <= HOPS_TOLERANCE, summary["hops"]
    arm, trunk = _push_recovery(result, params)
    assert (arm["point"], trunk["point"]) == ("rotor_1", "trunk")
    # Each push disturbs the robot: the rotor-arm push tilts it by more than 10 deg.
    assert arm["peak_tilt_deg"] > 10.0
    # Paper: attitude back to the hopping cycle within 1 to 2 hops.
    assert trunk["attitude_recovery_hops"] is not None and trunk["attitude_recovery_hops"] <= 2


@pytest.mark.xfail(strict=True, reason=NOT_REPRODUCED + ": attitude back after 4 hops after the rotor-arm push (paper: 1-2)")
def test_rotor_arm_push_attitude_recovers_within_two_hops(params, push):
    arm, _ = _push_recovery(push[0], params)
    assert arm["attitude_recovery_hops"] is not None and arm["attitude_recovery_hops"] <= 2


@pytest.mark.xfail(strict=True, reason=NOT_REPRODUCED + ": the velocity is not back within the run after either push (paper: within 3 hops)")
def test_trunk_push_velocity_recovers_within_three_hops(params, push):
    _, trunk = _push_recovery(push[0], params)
    assert trunk["velocity_recovery_hops"] is not None and trunk["velocity_recovery_hops"] <= 3


# --------------------------------------------------------------------------- #
# Slope (Fig. 1): 30 deg grass; upright with propeller assistance, unstable without
# --------------------------------------------------------------------------- #


def test_slope_without_propellers_falls(params):
    result, summary = _run(params, "slope", propellers=False)
    assert np.all(result.log["thrust"] == 0.0)
    assert summary["fell"] and summary["fall_time_s"] < 2.0, summary["fall_time_s"]
    # It tips over: the trunk tilt passes 30 deg before the run stops.
    tilt = np.degrees(np.maximum(np.abs(result.log["roll"]), np.abs(result.log["pitch"])))
    assert tilt.max() > 30.0


@pytest.mark.xfail(strict=True, reason=NOT_REPRODUCED + ": slope with propellers falls at 1.66 s (paper: stays upright)")
def test_slope_with_propellers_stays_upright(params):
    result, summary = _run(params, "slope")
    assert not summary["fell"], f"fell at {summary['fall_time_s']} s: {summary['fall_reason']}"
