"""URDF export: Pinocchio loads it with the built model's inertias; hopopt's reader restores the loop closures."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hopopt.cli import main as cli_main
from hopopt.models.geometry import LINK_OF_JOINT
from hopopt.models.multibody import MultibodyRobot
from hopopt.models.urdf import URDFError, load_urdf, write_urdf

from export_helpers import config_with


@pytest.fixture(scope="module")
def robot(params):
    return MultibodyRobot(params)


@pytest.fixture(scope="module")
def urdf_path(robot, tmp_path_factory):
    return write_urdf(tmp_path_factory.mktemp("urdf") / "pro_omega2.urdf", robot)


def test_pinocchio_loads_the_urdf_with_identical_masses_and_inertias(robot, urdf_path):
    model = pin.buildModelFromUrdf(str(urdf_path), pin.JointModelFreeFlyer())
    assert model.nv == robot.model.nv  # 6 + 3 hips + knee (3 revolutes) + 3 distal
    total = sum(model.inertias[j].mass for j in range(model.njoints))
    assert total == pytest.approx(robot.mass, abs=1e-12)
    for j in range(1, robot.model.njoints):
        link = LINK_OF_JOINT[robot.model.names[j]]
        joint = model.frames[model.getFrameId(link, pin.FrameType.BODY)].parentJoint
        a, b = model.inertias[joint], robot.model.inertias[j]
        assert a.mass == pytest.approx(b.mass, abs=1e-15)
        assert np.allclose(a.lever, b.lever, atol=1e-15) and np.allclose(a.inertia, b.inertia, atol=1e-15)
        if j > 1:  # the joint frames too (the spherical knee is the revolute triple knee_1_x, _y, _z)
            name = "knee_1_x" if robot.model.names[j] == "knee_1" else robot.model.names[j]
            placement = model.jointPlacements[model.getJointId(name)]
            assert np.allclose(placement.homogeneous, robot.model.jointPlacements[j].homogeneous, atol=1e-12)


def test_reader_restores_closures_armature_and_the_foot_jacobian_of_leg3rsr(robot, urdf_path, params):
    loaded = load_urdf(urdf_path)
    assert [cm.name for cm in loaded.constraint_models] == ["knee_2_closure", "knee_3_closure"]
    assert np.allclose(loaded.model.armature[list(loaded.hip_v)], params.robot.leg.motor_armature)
    assert np.max(np.abs(loaded.closure_residual(loaded.q_reference))) < 1e-12
    rng = np.random.default_rng(3)
    for _ in range(4):
        q_hip = robot.hip_reference + rng.uniform(-0.15, 0.15, 3)
        q = loaded.assemble(q_hip)
        assert np.max(np.abs(loaded.closure_residual(q))) < 1e-11
        assert np.allclose(loaded.foot_position(q), robot.leg.fk(q_hip), atol=1e-10)
        assert np.max(np.abs(loaded.foot_jacobian(q) - robot.leg.jacobian(q_hip))) < 1e-8
    # The restored closures drive Pinocchio's constraint dynamics like MultibodyRobot's own.
    models = loaded.constraint_models
    datas = pin.StdVec_RigidConstraintData()
    for cm in models:
        datas.append(cm.createData())
    data = loaded.model.createData()
    pin.initConstraintDynamics(loaded.model, data, models, datas)
    q = loaded.assemble(robot.hip_reference + [0.05, -0.03, 0.02])
    v = np.zeros(loaded.model.nv)
    a = pin.constraintDynamics(loaded.model, data, q, v, np.zeros(loaded.model.nv), models, datas, pin.ProximalSettings(1e-12, 0.0, 1))
    pin.centerOfMass(loaded.model, data, q, v, a)  # free fall at rest: the CoM falls at g, the leg does not move
    assert np.allclose(data.acom[0], [0.0, 0.0, -params.robot.gravity], atol=1e-9)
    assert np.max(np.abs(a[6:])) < 1e-8


def test_changed_link_length_in_a_config_file_changes_the_urdf(tmp_path):
    config = config_with(tmp_path, "lower_length", 0.42)
    out = tmp_path / "robot.urdf"
    assert cli_main(["export", "urdf", "--config", str(config), "--out", str(out)]) == 0
    loaded = load_urdf(out)
    lower_2 = [c for c in loaded.closures if c.name == "knee_2_closure"][0].points[1]
    assert np.linalg.norm(lower_2) == pytest.approx(0.42, abs=1e-12)


def test_reader_rejects_a_urdf_without_the_closures(tmp_path, urdf_path):
    text = urdf_path.read_text()
    start, end = text.index("  <hopopt:closed_loop version"), text.index("  </hopopt:closed_loop>") + len("  </hopopt:closed_loop>")
    plain = tmp_path / "plain.urdf"
    plain.write_text(text[:start] + text[end:])
    with pytest.raises(URDFError, match="no <hopopt:closed_loop>"):
        load_urdf(plain)
    with pytest.raises(FileNotFoundError):
        load_urdf(tmp_path / "missing.urdf")
