"""The hopping orbit of the HFA: one hop against `simulate`, section coordinates, Newton shooting, FD Jacobian, decay.

The in-place orbit uses the default parameters (`configs/pro_omega2.toml`,
flight gains read per unit inertia): it is a genuine fixed point of the
re-synchronised return map (thrusts at T_base / 3 on it), with a stable
horizontal block (|lambda| ~ 0.59) and a vertical flip multiplier ~ -2.09
(the 500 Hz phase switches, see `test_stability_floquet.py`).
"""

from __future__ import annotations

import functools
import json
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hopopt.analysis.stability.floquet import analyse_orbit
from hopopt.analysis.stability.hop import HopFailed, HopSimulator
from hopopt.analysis.stability.orbit import (
    COORDINATES,
    ReturnMap,
    evaluate,
    find_orbit,
    heading,
    jacobian_fd,
    to_full,
    to_reduced,
)
from hopopt.experiment import make_controller
from hopopt.timing import ZERO_TIMING
from hopopt.sim import simulate
from hopopt.sim.integrator import IntegratorSettings

# Zero compute latency: the orbit analysis' setting (HopSimulator applies none).
HFA = functools.partial(make_controller, "hfa", timing=ZERO_TIMING)
IN_PLACE = (
    'name = "in_place"\nduration_s = 0.6\nseed = 0\nsensing = "ideal"\n'
    "[initial]\nposition_xy_m = [0.0, 0.0]\nvelocity_mps = [0.0, 0.0, 0.0]\nrpy_deg = [0.0, 0.0, 0.0]\n"
    "[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n"
    '[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8\n'
)


@pytest.fixture(scope="module")
def analysis(params):
    """The whole in-place analysis (Newton from the initial guess, FD Jacobian with two steps, decay check): ~13 s."""
    return analyse_orbit(params, HFA)


@pytest.fixture(scope="module")
def return_map(params):
    return ReturnMap(params, HFA)


def _index(name: str) -> int:
    return COORDINATES.index(name)


# --------------------------------------------------------------------------- #
# One hop
# --------------------------------------------------------------------------- #


def test_hop_reproduces_simulate_ticks_bit_for_bit(params, tmp_path):
    """From simulate's own initial apex, the hop's per-tick states are simulate's, bit for bit, up to the next apex."""
    path = tmp_path / "in_place.toml"
    path.write_text(IN_PLACE)
    log = simulate(params, str(path), HFA(params), progress=False).log
    X = np.column_stack([log["p"], log["v"], log["R"].reshape(-1, 9), log["omega"], log["q"], log["qd"], log["thrust"]])
    hop = HopSimulator(params, HFA(params), integrator_settings=IntegratorSettings()).run(X[0], (0.0, 0.0), record=True)
    assert hop.tick_states.shape == (hop.n_ticks, 27)
    assert np.array_equal(hop.tick_states, X[: hop.n_ticks])
    # The apex lies inside the last tick, v_z = 0 there, after one touchdown and one liftoff.
    assert (hop.n_ticks - 1) * 0.002 < hop.period_s <= hop.n_ticks * 0.002
    assert abs(hop.x_end[5]) < 1e-9
    assert [name for _, name in hop.events] == ["touchdown", "liftoff"]
    assert hop.stance_time_s == pytest.approx(hop.liftoff_time_s - hop.touchdown_time_s)
    assert hop.apex_height_m == pytest.approx(hop.x_end[2])
    assert sum(count for _, count in hop.phase_ticks) == hop.n_ticks


def test_hop_failures_are_reported(params, return_map):
    tilted = return_map.initial_guess()
    tilted[_index("roll")] = 0.9
    with pytest.raises(HopFailed, match="attitude"):
        return_map(tilted)
    short = ReturnMap(params, HFA, max_hop_time=0.1)
    with pytest.raises(HopFailed, match="no apex"):
        short(short.initial_guess())


def test_return_map_is_deterministic_and_picklable(return_map):
    """A hop is a pure function of the apex state (controller reset, fresh integrator): repeatable, also after pickling."""
    x = return_map.initial_guess()
    first = return_map(x)
    return_map(x + 1e-3)
    assert np.array_equal(return_map(x), first)
    assert np.array_equal(pickle.loads(pickle.dumps(return_map))(x), first)


# --------------------------------------------------------------------------- #
# Section coordinates
# --------------------------------------------------------------------------- #

_angle = st.floats(-1.4, 1.4)
_small = st.floats(-3.0, 3.0)


@st.composite
def _apex_states(draw):
    """Full SRB states on the section (v_z = 0) with any heading, position and tilt below 80 deg."""
    reduced = np.array([draw(st.floats(0.5, 1.0)), draw(_small), draw(_small), draw(_angle), draw(_angle)]
                       + [draw(_small) for _ in range(12)])  # fmt: skip
    yaw = draw(st.floats(-math.pi, math.pi))
    return to_full(reduced, yaw=yaw, position_xy=(draw(st.floats(-50, 50)), draw(st.floats(-50, 50))))


@settings(max_examples=200, deadline=None)
@given(_apex_states())
def test_round_trip_full_reduced_full_is_identity(x_full):
    back = to_full(to_reduced(x_full), yaw=heading(x_full), position_xy=x_full[0:2])
    assert np.max(np.abs(back - x_full)) < 1e-12
    reduced = to_reduced(x_full)
    assert np.max(np.abs(to_reduced(to_full(reduced)) - reduced)) < 1e-12


@settings(max_examples=200, deadline=None)
@given(_apex_states(), st.floats(-math.pi, math.pi))
def test_yaw_rotation_of_an_apex_state_gives_the_same_reduced_state(x_full, angle):
    c, s = math.cos(angle), math.sin(angle)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rotated = x_full.copy()
    rotated[0:3] = Rz @ x_full[0:3]
    rotated[3:6] = Rz @ x_full[3:6]
    rotated[6:15] = (Rz @ x_full[6:15].reshape(3, 3)).ravel()
    assert np.max(np.abs(to_reduced(rotated) - to_reduced(x_full))) < 1e-12


def test_closed_loop_is_yaw_and_translation_equivariant(params, analysis):
    """Yaw removal is checked, not assumed: a hop from a rotated, shifted, perturbed apex reduces to the same state."""
    simulator = HopSimulator(params, HFA(params), integrator_settings=IntegratorSettings(time_tol=1e-13))
    x = analysis.orbit.fixed_point.copy()
    x[_index("roll")] += 1e-3
    x[_index("v_y")] += 0.02
    base = to_reduced(simulator.run(to_full(x), (0.0, 0.0)).x_end)
    for yaw, xy in ((2 * math.pi / 3, (1.3, -0.7)), (-2.5, (-4.0, 2.0))):
        moved = to_reduced(simulator.run(to_full(x, yaw=yaw, position_xy=xy), (0.0, 0.0)).x_end)
        assert np.max(np.abs(moved - base)) < 1e-11  # measured 5e-15


# --------------------------------------------------------------------------- #
# The in-place orbit
# --------------------------------------------------------------------------- #


def test_newton_converges_on_the_in_place_orbit(analysis, return_map):
    orbit = analysis.orbit
    assert orbit.newton_residual < 1e-8
    independent = return_map(orbit.fixed_point)  # a fresh evaluation by another map instance
    assert np.max(np.abs(independent - orbit.fixed_point)) < 1e-8
    assert 0.68 < orbit.apex_height_m < 0.76 and orbit.apex_height_m == pytest.approx(orbit.fixed_point[0], abs=1e-8)
    assert 0.45 < orbit.period_s < 0.6 and 0.05 < orbit.stance_time_s < 0.09
    assert orbit.signature == return_map.evaluate(orbit.fixed_point).signature


def test_in_place_orbit_is_upright_by_threefold_symmetry(analysis, params):
    """The robot is 3-fold symmetric about its z axis; the only horizontal vector a 120 deg turn keeps is 0.

    So the in-place fixed point has exactly zero tilt, horizontal velocity
    and roll/pitch rates, three equal hip angles, rates and thrusts; what is
    left is round-off (measured ~1e-15): the yaw rate is the only nonzero
    rotational state (unbalanced propeller drag against the foot's spin friction).
    """
    x = analysis.orbit.fixed_point
    for name in ("v_x", "v_y", "roll", "pitch", "omega_x", "omega_y"):
        assert abs(x[_index(name)]) < 1e-12, name
    for group in (("q_1", "q_2", "q_3"), ("qd_1", "qd_2", "qd_3"), ("thrust_1", "thrust_2", "thrust_3")):
        values = [x[_index(name)] for name in group]
        assert max(values) - min(values) < 1e-12, group
    assert x[_index("thrust_1")] == pytest.approx(params.robot.limits.T_base / 3, abs=1e-9)  # no flight ringing on the orbit
    assert -0.1 < x[_index("omega_z")] < 0.0


def test_fd_jacobian_two_step_sizes_agree(analysis):
    jac = analysis.jacobian
    assert jac.consistent and jac.switches == ()
    assert jac.difference < 1e-6  # measured 9e-8 (5e-5 with the simulator's 1e-10 s event bracket)
    assert np.array_equal(jac.check_steps, 2 * jac.steps)
    assert jac.steps[_index("z")] == 1e-6 and jac.steps[_index("v_x")] == 1e-5 and jac.steps[_index("thrust_1")] == 1e-5


def test_parallel_fd_gives_the_same_jacobian(analysis, return_map):
    serial = analysis.jacobian.matrix  # workers=1, steps h (the check's second pass does not change it)
    parallel = jacobian_fd(return_map, analysis.orbit.fixed_point, workers=2, check=False)
    assert np.array_equal(parallel.matrix, serial)


def test_decay_check_matches_the_dominant_multiplier(analysis):
    check = analysis.decay_check
    assert check.predicted == pytest.approx(analysis.floquet.spectral_radius)
    assert len(check.measured) == 4
    assert check.rel_error < 0.05  # measured 7e-6
    assert all(abs(r / check.predicted - 1) < 0.05 for r in check.measured)


def test_multipliers_vertical_flip_and_stable_horizontal(analysis):
    """Dominant: the vertical multiplier, real and below -1 (the orbit is unstable); the horizontal block contracts."""
    result = analysis.floquet
    dominant = result.multipliers[0]
    assert abs(dominant.imag) < 1e-12 and dominant.real < -1.5
    assert result.multiplier_of("z") == dominant and result.labels[0].split(" + ")[0].endswith(" z")
    assert math.isinf(result.hops_to_decay_10x)
    horizontal = [abs(result.multiplier_of(name)) for name in ("v_x", "v_y")]
    assert max(horizontal) < 0.8


def test_analysis_json(analysis):
    record = json.loads(json.dumps(analysis.to_json(), allow_nan=False))
    required = {"coordinates", "units", "fixed_point", "period_s", "apex_height_m", "stance_time_s", "multipliers",
                "eigenvectors", "spectral_radius", "hops_to_decay_10x", "method", "newton_residual", "fd_steps",
                "decay_check", "controller", "v_des"}  # fmt: skip
    assert required <= set(record)
    assert record["controller"] == "hfa" and record["method"] == "fd" and record["v_des"] == [0.0, 0.0]
    assert record["hops_to_decay_10x"] is None  # infinite: rho >= 1
    assert len(record["multipliers"]) == 17 and all(len(m) == 2 for m in record["multipliers"])
    assert set(record["decay_check"]) >= {"predicted", "measured", "rel_error"}


# --------------------------------------------------------------------------- #
# Bad input
# --------------------------------------------------------------------------- #


def test_bad_input_is_rejected_with_clear_errors(params, return_map):
    with pytest.raises(TypeError, match="must return a hopopt.interface.Controller"):
        ReturnMap(params, lambda p: object())
    with pytest.raises(TypeError, match="controller_factory"):
        ReturnMap(params, "hfa")
    with pytest.raises(ValueError, match="not supported by the orbit tool yet"):
        ReturnMap(params, HFA, plant="multibody")
    for bad in ((0.0, 0.0, 0.0), (0.5,), "fast", (math.nan, 0.0)):
        with pytest.raises(ValueError, match="v_des"):
            ReturnMap(params, HFA, v_des=bad)
    x = return_map.initial_guess()
    x[_index("omega_x")] = math.nan
    with pytest.raises(ValueError, match="omega_x"):
        return_map(x)
    with pytest.raises(ValueError, match="shape"):
        return_map(x[:5])
    with pytest.raises(ValueError, match="shape"):
        to_reduced(np.zeros(26))
    with pytest.raises(ValueError, match="method"):
        analyse_orbit(params, HFA, method="exact")
    with pytest.raises(TypeError, match="PoincareMap"):
        find_orbit(lambda x: x)
    with pytest.raises(ValueError, match="workers"):
        jacobian_fd(return_map, return_map.initial_guess(), workers=0)
    with pytest.raises(ValueError, match="rotation"):
        return_map.simulator.run(np.zeros(27), (0.0, 0.0))
    assert isinstance(evaluate(return_map, return_map.initial_guess()).record.period_s, float)
