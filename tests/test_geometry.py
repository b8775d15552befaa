"""The shared geometry model: every link drawn where the kinematics put it, dimensions from Params."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hopopt.models.geometry import LINK_OF_JOINT, robot_geometry, rotor_disc_radius
from hopopt.models.multibody import FOOT_RADIUS, LINK_RADIUS, MultibodyRobot
from hopopt.params import load

from export_helpers import config_with


@pytest.fixture(scope="module")
def robot(params):
    return MultibodyRobot(params)


def _world_shapes(robot, q):
    geometry = robot_geometry(robot)
    visual = geometry.pinocchio_geometry_model(robot.model)
    data, vdata = robot.model.createData(), visual.createData()
    pin.forwardKinematics(robot.model, data, q)
    pin.updateGeometryPlacements(robot.model, data, visual, vdata)
    return {s.name: (s, vdata.oMg[k]) for k, s in enumerate(geometry.shapes)}


def _ends(shape, M):
    """World end points of a cylinder (axis local z, centred)."""
    half = 0.5 * shape.length * M.rotation[:, 2]
    return M.translation - half, M.translation + half


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.12, -0.08, 0.05), (-0.1, 0.15, -0.02)])
def test_links_join_hips_knees_and_foot_of_the_3rsr_kinematics(robot, offset):
    q_hip = robot.hip_reference + np.array(offset)
    R = pin.exp3(np.array([0.1, -0.2, 0.3]))
    p = np.array([0.3, -0.2, 0.7])
    shapes = _world_shapes(robot, robot.assemble(q_hip, base_position=p, base_rotation=R))
    leg = robot.leg
    knees = p + leg.knees(q_hip) @ R.T
    foot = p + R @ leg.fk(q_hip)
    hips = p + leg.frames.hips @ R.T
    for i in range(3):
        a, b = _ends(*shapes[f"upper_{i + 1}"])
        assert np.allclose(a, hips[i], atol=1e-12) and np.allclose(b, knees[i], atol=1e-12)
        a, b = _ends(*shapes[f"lower_{i + 1}"])
        # Lower link 1 runs knee -> foot, links 2 and 3 foot -> knee (their frames start at the distal joint).
        ends = {tuple(np.round(a, 9)), tuple(np.round(b, 9))}
        assert ends == {tuple(np.round(knees[i], 9)), tuple(np.round(foot, 9))}
        assert np.allclose(shapes[f"knee_{i + 1}"][1].translation, knees[i], atol=1e-12)
    assert np.allclose(shapes["foot"][1].translation, foot, atol=1e-12)


def test_dimensions_come_from_params(robot, params):
    geometry = robot_geometry(robot)
    by_name = {s.name: s for s in geometry.shapes}
    leg = params.robot.leg
    for i in (1, 2, 3):
        assert by_name[f"upper_{i}"].length == pytest.approx(leg.upper_length, abs=1e-12)
        assert by_name[f"lower_{i}"].length == pytest.approx(leg.lower_length, abs=1e-12)
        assert by_name[f"upper_{i}"].radius == LINK_RADIUS
        rotor = by_name[f"rotor_{i}"]
        assert rotor.radius == rotor_disc_radius(params)
        assert np.allclose(rotor.placement[:2, 3], params.robot.rotors.positions[i - 1][:2])
    assert by_name["foot"].radius == FOOT_RADIUS and by_name["hub"].radius == leg.hip_radius
    gaps = np.linalg.norm(params.robot.rotors.positions[0] - params.robot.rotors.positions[1])
    assert 2 * rotor_disc_radius(params) < gaps  # the propellers do not overlap
    assert {s.joint for s in geometry.shapes} == set(LINK_OF_JOINT)
    assert len({s.name for s in geometry.shapes}) == len(geometry.shapes)


def test_a_changed_link_length_changes_the_geometry(tmp_path):
    params = load(config_with(tmp_path, "lower_length", 0.42))
    geometry = robot_geometry(params)
    assert {s.name: s for s in geometry.shapes}["lower_2"].length == pytest.approx(0.42, abs=1e-12)


def test_bad_input_is_rejected(robot):
    with pytest.raises(TypeError, match="MultibodyRobot or Params"):
        robot_geometry("pro_omega2")
    other = pin.Model()
    with pytest.raises(ValueError, match="does not have"):
        robot_geometry(robot).pinocchio_geometry_model(other)
