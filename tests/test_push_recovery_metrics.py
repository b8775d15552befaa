"""`push_recovery` (studies/paper_experiments.py) on hand-built logs whose answers are known by construction."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

from hopopt.sim.scenario import load_scenario
from hopopt.sim.log import EventRecord

STUDY = runpy.run_path(str(Path(__file__).resolve().parents[1] / "studies" / "paper_experiments.py"), run_name="study")
push_recovery = STUDY["push_recovery"]


class _Log:
    """The part of `RunLog` push_recovery reads: signals by name and the event list."""

    def __init__(self, signals, events):
        self.signals, self.events = signals, events

    def __getitem__(self, name):
        return self.signals[name]


class _Scenario:
    def __init__(self, pushes):
        self.pushes = pushes


def _hand_log(tilt_per_hop, speed_per_hop, hop=0.5, t_push=2.0, dt=0.002, base_tilt=1.0):
    """Hops of `hop` s (touchdown at k hop, liftoff 0.1 s later); before t_push a 1 deg roll and zero velocity error;
    after it the k-th hop (counted from the first touchdown after the push) has roll amplitude tilt_per_hop[k] deg and a
    velocity error speed_per_hop[k] m/s, then 1 deg and 0 again."""
    t = np.arange(0.0, 10.0, dt)
    roll = np.full(t.size, np.radians(base_tilt))
    v = np.zeros((t.size, 3))
    first = np.ceil(t_push / hop + 1e-9) * hop  # first touchdown after the push
    for k, tilt in enumerate(tilt_per_hop):
        inside = (t >= first + k * hop) & (t < first + (k + 1) * hop)
        roll[inside] = np.radians(tilt) * np.sin(2 * np.pi * (t[inside] - first) / hop)
    for k, speed in enumerate(speed_per_hop):
        inside = (t >= first + k * hop) & (t < first + (k + 1) * hop)
        v[inside, 0] = speed
    # The push itself: a short spike between the push and the first touchdown.
    spike = (t >= t_push) & (t < first)
    v[spike, 0] = 1.4
    roll[spike] = np.radians(tilt_per_hop[0]) if tilt_per_hop else roll[spike]
    events = []
    for k in range(int(10.0 / hop)):
        events.append(EventRecord(k * hop, "touchdown", 0, 1, {}))
        events.append(EventRecord(k * hop + 0.1, "liftoff", 1, 0, {}))
    signals = {"t": t, "roll": roll, "pitch": np.zeros(t.size), "v": v, "cmd_v_xy": np.zeros((t.size, 2))}
    return _Log(signals, events)


def _push(t=2.0):
    """The push scenario's rotor-arm push, moved to t."""
    import dataclasses

    arm = [p for p in load_scenario("push").pushes if p.point == "rotor_1"][0]
    return dataclasses.replace(arm, start=t)


def test_attitude_back_on_the_first_hop_inside_the_band():
    """Band = the largest |tilt| in the second before the push (1 deg) + 2 deg: hops of 10, 5, 2.5 deg, then 1 deg."""
    log = _hand_log([10.0, 5.0, 2.5], [0.5, 0.3, 0.1])
    (rec,) = push_recovery(log, _Scenario([_push()]), None)
    assert rec["attitude_band_deg"] == pytest.approx(3.0)
    assert rec["attitude_recovery_hops"] == 3  # 2.5 deg < 3 deg: the third hop
    assert rec["peak_tilt_deg"] == pytest.approx(10.0, rel=1e-3)
    # Velocity back when |v - v_des| stays below 0.25 m/s over a hop: the third (0.1 m/s).
    assert rec["velocity_recovery_hops"] == 3
    assert rec["horizontal_speed_peak_mps"] == pytest.approx(1.4)


def test_recovery_counts_whole_hops_and_none_when_never_back():
    # A hop exactly at the band edge counts (<=), a velocity error at 0.26 m/s does not.
    log = _hand_log([6.0, 3.0], [0.26] * 20)  # past the end of the log
    (rec,) = push_recovery(log, _Scenario([_push()]), None)
    assert rec["attitude_recovery_hops"] == 2
    assert rec["velocity_recovery_hops"] is None
    # Back at once: the first hop after the push is already inside the band.
    log = _hand_log([2.0], [0.0])
    (rec,) = push_recovery(log, _Scenario([_push()]), None)
    assert rec["attitude_recovery_hops"] == 1 and rec["velocity_recovery_hops"] == 1


def test_pushes_without_a_second_before_them_are_skipped():
    log = _hand_log([10.0], [0.5])
    assert push_recovery(log, _Scenario([_push(t=0.0)]), None) == []
    two = push_recovery(log, _Scenario([_push(2.0), _push(6.0)]), None)
    assert [r["push_time_s"] for r in two] == [2.0, 6.0]
    assert two[1]["attitude_recovery_hops"] == 1  # nothing happened at 6 s: back on the first hop
