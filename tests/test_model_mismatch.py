"""Model mismatch at the simulate level: the plant 10 % heavier than the controller's model (issue 15, item 11).

The sweep engine's `plant.` axes cover this statistically; here one run checks
that each side really uses its own parameter set: the plant's dynamics follow
its mass (ballistic flight, the touchdown impulse), the controller's law
follows the controller's (`eq:push_impedance_energy` with m = 3.75 kg), and
the two recorded parameter sets (`params_record`) say so.
"""

from __future__ import annotations

import numpy as np
import pytest

from hopopt.experiment import params_record
from hopopt.hfa import HFAController
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.params import with_values
from hopopt.sim import simulate


@pytest.fixture(scope="module")
def heavy(params):
    return with_values(params, {"robot.mass": 1.1 * params.robot.mass})


@pytest.fixture(scope="module")
def run(params, heavy):
    controller = HFAController(params)
    return controller, simulate(heavy, "indoor", controller, sensing="ideal", duration=1.2, progress=False).log


def test_both_parameter_sets_are_recorded_with_their_masses(params, heavy, run):
    controller, _ = run
    plant_record, controller_record = params_record(heavy), params_record(controller.params)
    assert plant_record["values"]["robot.mass"]["value"] == pytest.approx(1.1 * 3.75)
    assert controller_record["values"]["robot.mass"]["value"] == 3.75
    differing = {k for k in plant_record["values"] if plant_record["values"][k] != controller_record["values"][k]}
    assert differing == {"robot.mass"}


def test_the_plant_moves_with_its_own_mass(params, heavy, run):
    """In flight m_plant a = sum t d_t + m_plant g: with the logged thrusts, only the plant's mass fits the CoM."""
    _, log = run
    t, v, R, thrust = log["t"], log["v"], log["R"], log["thrust"]
    flight = np.flatnonzero((log["contact_mode"][:-1] == 0) & (log["contact_mode"][1:] == 0))
    flight = flight[: min(len(flight), 80)]
    dt = t[1] - t[0]
    a = (v[flight + 1] - v[flight]) / dt
    # Thrust along d_t = R e3, averaged over the tick (the rotors lag: trapezoid of the two samples).
    force = 0.5 * sum(np.einsum("ni,n->ni", R[k, :, 2], thrust[k].sum(axis=1)) for k in (flight, flight + 1))
    g = np.array([0.0, 0.0, -params.robot.gravity])
    for m, expected in ((heavy.robot.mass, True), (params.robot.mass, False)):
        residual = np.abs(a - (force / m + g)).max()
        # 3e-4 m/s^2 with the plant's mass; 1.8e-2 (the 10 % of the thrust acceleration) with the controller's.
        assert bool(residual < 2e-3) is expected, (m, residual)


def test_the_controller_pushes_with_its_own_mass(params, run):
    """In stance f_cz_des is eq:push_impedance_energy with the controller's m = 3.75 kg, from its estimate."""
    controller, log = run
    stance = np.flatnonzero(log["phase"] > 0.5)
    assert stance.size > 10
    leg = Leg3RSR(params)
    m, g, gains = params.robot.mass, params.robot.gravity, params.hfa
    for k in stance[::5]:
        R, q, v_z = log["est_R"][k], log["est_q"][k], log["est_v"][k, 2]
        p_z = -(R @ leg.fk(q))[2]
        expected = max(0.0, gains.k_z * (gains.h_des - p_z) - gains.b_z * v_z
                       + gains.k_E * (m * g * gains.h_des - 0.5 * m * v_z**2 - m * g * p_z))  # fmt: skip
        f = log["diag_f_cz_des"][k]
        assert f == pytest.approx(expected, rel=1e-9, abs=1e-9)
        # With the plant's mass it would differ by k_E (0.1 m) (g h_des - v_z^2 / 2 - g p_z): detectably.
