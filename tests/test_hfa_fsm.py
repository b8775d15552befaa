"""Phase machine: the paper's leg-length hysteresis on scripted traces, and its CasADi Function."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hopopt import params as hopopt_params
from hopopt.hfa.fsm import Phase, PhaseMachine, build_functions


@pytest.fixture(scope="module")
def params():
    return hopopt_params.load()


@pytest.fixture()
def machine(params):
    return PhaseMachine(params)


def test_scripted_trace_hysteresis(params, machine):
    l0, delta = params.robot.l0, params.hfa.delta_td
    dt = 0.002
    # (leg length, expected phase after the tick, touchdown, liftoff)
    script = [
        (l0, Phase.FLIGHT, False, False),
        (l0 - 0.5 * delta, Phase.FLIGHT, False, False),  # inside the band from flight: stays in flight
        (l0 - 0.99 * delta, Phase.FLIGHT, False, False),
        (l0 - delta, Phase.STANCE, True, False),  # touchdown at l <= l0 - Delta_td (inclusive)
        (l0 - 3 * delta, Phase.STANCE, False, False),
        (l0 - 0.5 * delta, Phase.STANCE, False, False),  # back inside the band from stance: stays in stance
        (l0 - 1e-9, Phase.STANCE, False, False),
        (l0, Phase.FLIGHT, False, True),  # liftoff at l >= l0 (inclusive)
        (l0 - 0.5 * delta, Phase.FLIGHT, False, False),  # same length as above, other phase: hysteresis
        (l0 + 0.01, Phase.FLIGHT, False, False),
        (l0 - 1.5 * delta, Phase.STANCE, True, False),
        (l0 + 0.01, Phase.FLIGHT, False, True),
    ]
    entered = 0.0
    previous = Phase.FLIGHT
    for k, (length, phase, touchdown, liftoff) in enumerate(script):
        t = k * dt
        update = machine.update(t, length)
        assert update.phase == phase, f"tick {k}, l = {length}"
        assert update.touchdown == touchdown and update.liftoff == liftoff, f"tick {k}"
        if phase != previous:
            entered = t
        assert update.time_in_phase == pytest.approx(t - entered, abs=1e-15)
        assert machine.phase == phase
        assert machine.time_in_phase(t + 0.5) == pytest.approx(t + 0.5 - entered, abs=1e-15)
        previous = phase


def test_band_never_switches_either_phase(params, machine):
    """Inside (l0 - Delta_td, l0) the phase is kept, whatever it is."""
    l0, delta = params.robot.l0, params.hfa.delta_td
    rng = np.random.default_rng(3)
    band = l0 - delta + delta * rng.uniform(1e-6, 1 - 1e-6, 200)
    for start in (Phase.FLIGHT, Phase.STANCE):
        machine.reset(phase=start)
        for k, length in enumerate(band):
            assert machine.update(0.002 * k, length).phase == start


def test_chattering_trace_switches_once_per_crossing(params, machine):
    """A noisy compression/extension switches exactly once each way when the noise is narrower than the band."""
    l0, delta = params.robot.l0, params.hfa.delta_td
    t = np.arange(0.0, 0.5, 0.002)
    stance_window = (t > 0.1) & (t < 0.3)
    clean = np.where(stance_window, l0 - 0.06 * np.sin(np.pi * (t - 0.1) / 0.2), l0 + 0.002)
    rng = np.random.default_rng(0)
    noisy = clean + rng.uniform(-0.4 * delta, 0.4 * delta, t.size)
    phases = np.array([machine.update(tk, lk).phase for tk, lk in zip(t, noisy)])
    switches = np.flatnonzero(np.diff(phases))
    assert len(switches) == 2
    assert phases[switches[0] + 1] == Phase.STANCE and phases[switches[1] + 1] == Phase.FLIGHT
    # The touchdown tick is the first with l <= l0 - Delta_td, the liftoff tick the first after it with l >= l0.
    first_td = np.flatnonzero(noisy <= l0 - delta)[0]
    assert switches[0] + 1 == first_td
    assert switches[1] + 1 == first_td + np.flatnonzero(noisy[first_td:] >= l0)[0]


def test_reset_infers_phase_and_restarts_clock(params, machine):
    l0, delta = params.robot.l0, params.hfa.delta_td
    machine.reset(leg_length=l0 - delta)
    assert machine.phase == Phase.STANCE
    machine.reset(leg_length=l0 - 0.5 * delta)
    assert machine.phase == Phase.FLIGHT
    machine.reset(phase=1)
    assert machine.phase == Phase.STANCE and machine.t_entered is None
    update = machine.update(5.0, l0 - 0.5 * delta)
    assert update.phase == Phase.STANCE and update.time_in_phase == 0.0
    assert machine.update(5.1, l0 - 0.5 * delta).time_in_phase == pytest.approx(0.1)


def test_function_matches_machine_and_is_named_sx(params):
    fn = build_functions(params)["hfa_phase_transition"]
    assert fn.is_a("SXFunction") and fn.name() == "hfa_phase_transition"
    assert fn.name_in() == ["phase", "l"] and fn.name_out() == ["phase_next", "touchdown", "liftoff"]
    l0, delta = params.robot.l0, params.hfa.delta_td
    for phase in (0.0, 1.0):
        for length in np.linspace(l0 - 2 * delta, l0 + delta, 61):
            nxt, td, lo = (float(v) for v in fn(phase, length))
            if phase == 0.0:
                assert nxt == float(length <= l0 - delta) and td == nxt and lo == 0.0
            else:
                assert nxt == float(length < l0) and lo == 1.0 - nxt and td == 0.0


def test_bad_input_raises(params, machine):
    with pytest.raises(ValueError, match="leg_length"):
        machine.update(0.0, math.nan)
    with pytest.raises(ValueError, match="t must be finite"):
        machine.update(math.inf, params.robot.l0)
    machine.update(1.0, params.robot.l0)
    with pytest.raises(ValueError, match="must not decrease"):
        machine.update(0.5, params.robot.l0)
    with pytest.raises(TypeError, match="params"):
        PhaseMachine({"l0": 0.464})
