"""The flight swing-reaction feedforward of the HFA (`hfa.planner`, "Swing reaction") against the multibody plant."""

from __future__ import annotations

import numpy as np
import pytest

from hopopt.models.leg3rsr import Leg3RSR
from hopopt.sim.plant import InitialCondition, MultibodyPlant
from hopopt.sim.scenario import load_scenario


@pytest.fixture(scope="module")
def plant_and_state(params):
    terrain = load_scenario("indoor").terrain.realize(np.random.default_rng(0))
    plant = MultibodyPlant(params, terrain)
    q = Leg3RSR(params).ik([0.03, -0.02, -params.robot.l0 + 0.01])
    state = plant.reset(InitialCondition(p=np.array([0.0, 0.0, 2.0]), v=np.zeros(3), R=np.eye(3), omega=np.zeros(3),
                                         q=q, qd=np.zeros(3), thrust=np.zeros(3)))  # fmt: skip
    return plant, state


def _trunk_angular_acceleration(plant, state, tau_m, tau_ext=None, h=1e-6) -> np.ndarray:
    out = plant.step(state, plant.pack_input(tau_m, np.zeros(3), tau_ext=tau_ext), h)
    after = state.copy()
    after.x = out.x.copy()
    return plant.state_vector(after).omega / h  # from rest


@pytest.mark.parametrize("tau_m", [np.array([1.0, -0.5, 0.3]), np.array([-2.0, 0.4, 1.1]), np.array([0.8, -1.2, 0.2])])
def test_feedforward_cancels_most_of_the_hip_torque_reaction_on_the_trunk(params, plant_and_state, tau_m):
    """In flight at rest, hip torques alone spin the multibody trunk (the leg is two thirds of the inertia);
    the controller's feedforward moment, applied on the trunk, removes most of that spin-up."""
    from hopopt.hfa.planner import HFAPlanner

    plant, state = plant_and_state
    residual = HFAPlanner(params).functions["hfa_flight_residual"]
    feedforward = np.asarray(residual(np.zeros(3), tau_m, np.eye(3))).ravel()  # tau_des = 0, upright
    alone = _trunk_angular_acceleration(plant, state, tau_m)
    compensated = _trunk_angular_acceleration(plant, state, tau_m, tau_ext=feedforward)
    # The reaction opposes the motors' torque on the links: alone and the feedforward point opposite ways.
    assert alone[:2] @ feedforward[:2] < 0
    # The rest comes from the hip joint forces and the leg's own inertia, which are not compensated.
    assert np.linalg.norm(compensated[:2]) < 0.35 * np.linalg.norm(alone[:2])


def test_feedforward_zero_restores_the_papers_residual(params):
    from hopopt.hfa.planner import HFAPlanner
    from hopopt.params import with_values

    off = HFAPlanner(with_values(params, {"hfa.swing_reaction_feedforward": 0.0})).functions["hfa_flight_residual"]
    tau_des = np.array([0.3, -0.2, 0.0])
    np.testing.assert_array_equal(np.asarray(off(tau_des, np.array([1.0, 2.0, 3.0]), np.eye(3))).ravel(), tau_des)
