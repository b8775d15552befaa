"""Pinocchio multibody model: masses, reference CoM/inertia, mobility, assembly vs Leg3RSR, constraint dynamics."""

from __future__ import annotations

import tomllib

import numpy as np
import pinocchio as pin
import pytest

from hopopt.models.leg3rsr import WorkspaceError
from hopopt.models.multibody import PEAK_STANCE_COMPRESSION, MultibodyRobot
from hopopt.params import default_config_path, load, validate

# Rank decisions: a singular value counts as zero below this fraction of the
# largest one. The loop-closure Jacobians have singular values of order
# 0.1..2 m/rad, so genuine zeros (~1e-16) and genuine non-zeros are 14
# orders of magnitude apart.
RANK_RTOL = 1e-9


@pytest.fixture(scope="module")
def robot() -> MultibodyRobot:
    return MultibodyRobot(load())


def random_rotation(rng) -> np.ndarray:
    return pin.exp3(rng.uniform(-np.pi, np.pi, 3) * rng.uniform(0, 1))


def sample_hips(robot: MultibodyRobot, n: int, seed: int) -> np.ndarray:
    """Hip angles of n foot positions in a safe region: leg length 0.34..0.52 m, up to 30 deg tilt."""
    rng = np.random.default_rng(seed)
    leg = robot.leg
    hips = []
    while len(hips) < n:
        length = rng.uniform(0.34, 0.52)
        tilt = rng.uniform(0, np.radians(30))
        azimuth = rng.uniform(0, 2 * np.pi)
        p = length * np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
        if leg._ik(p)["reach_margin"] > 1e-2:
            hips.append(leg.ik(p))
    return np.array(hips)


def random_assembled(robot: MultibodyRobot, n: int, seed: int):
    rng = np.random.default_rng(seed)
    for q_hip in sample_hips(robot, n, seed):
        yield q_hip, robot.assemble(q_hip, rng.uniform(-1, 1, 3), random_rotation(rng))


def constraint_jacobian(robot: MultibodyRobot, q: np.ndarray) -> np.ndarray:
    """(6, nv) Jacobian of the robot's own RigidConstraintModels, through Pinocchio's constraint API."""
    model, data = robot.model, robot.create_data()
    models = robot.constraint_models
    datas = robot.create_constraint_datas(models)
    pin.computeJointJacobians(model, data, q)
    for cm, cd in zip(models, datas):
        cm.calc(model, data, cd)  # getConstraintsJacobian reads the frames placed by calc
    return pin.getConstraintsJacobian(model, data, models, datas)


def closure_acceleration(robot: MultibodyRobot, q, v, a) -> np.ndarray:
    """(6,) relative acceleration of the knee points (upper tip - lower end), world frame, from frame kinematics."""
    model, data = robot.model, robot.create_data()
    pin.forwardKinematics(model, data, q, v, a)
    pin.updateFramePlacements(model, data)
    rows = []
    for k in (2, 3):
        up, low = robot.frame_id(f"knee_{k}"), robot.frame_id(f"knee_{k}_lower")
        frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        rows.append(
            pin.getFrameClassicalAcceleration(model, data, up, frame).linear
            - pin.getFrameClassicalAcceleration(model, data, low, frame).linear
        )
    return np.concatenate(rows)


# --------------------------------------------------------------------------- #
# Mass model and the reference pose
# --------------------------------------------------------------------------- #


def test_masses_add_up(robot):
    params = load()
    geometry = params.robot.leg
    model = robot.model
    assert pin.computeTotalMass(model) == pytest.approx(params.robot.mass, abs=1e-12)
    leg_bodies = [model.inertias[j].mass for j in range(2, model.njoints)]
    assert sum(leg_bodies) == pytest.approx(params.robot.leg_mass, abs=1e-12)
    uppers = [model.inertias[j].mass for j in robot.layout.hip_joint_ids]
    np.testing.assert_allclose(uppers, geometry.upper_link_mass, atol=1e-15)
    lowers = [model.inertias[robot.layout.knee_joint_id].mass] + [
        model.inertias[j].mass for j in robot.layout.distal_joint_ids[1:]
    ]
    np.testing.assert_allclose(lowers, geometry.lower_link_mass, atol=1e-15)
    assert model.inertias[robot.layout.distal_joint_ids[0]].mass == pytest.approx(geometry.foot_mass, abs=1e-15)
    assert model.inertias[1].mass == pytest.approx(params.robot.mass - params.robot.leg_mass, abs=1e-12)


def test_reference_pose_com_at_trunk_origin_and_inertia_equals_params(robot):
    params = load()
    q = robot.q_reference
    assert np.max(np.abs(robot.closure_residual(q))) < 1e-15
    np.testing.assert_allclose(robot.foot_position(q), [0, 0, -params.robot.l0], atol=1e-14)
    assert np.linalg.norm(robot.com_offset(q)) < 1e-12
    np.testing.assert_allclose(robot.centroidal_inertia(q), params.robot.inertia, atol=1e-10, rtol=0)
    # The same in the trunk frame with the trunk anywhere in the world.
    rng = np.random.default_rng(3)
    R = random_rotation(rng)
    q_moved = robot.assemble(robot.hip_reference, [0.4, -1.2, 2.0], R)
    np.testing.assert_allclose(robot.centroidal_inertia(q_moved), params.robot.inertia, atol=1e-10, rtol=0)
    assert np.linalg.norm(robot.com_offset(q_moved)) < 1e-12
    data = robot.create_data()
    com_world = pin.centerOfMass(robot.model, data, q_moved)
    np.testing.assert_allclose(com_world, [0.4, -1.2, 2.0], atol=1e-12)


def test_frames_sit_where_the_geometry_says(robot):
    params = load()
    model, data = robot.model, robot.create_data()
    q_hip = sample_hips(robot, 1, seed=11)[0]
    q = robot.assemble(q_hip, [0.1, 0.2, 0.3], pin.exp3(np.array([0.2, -0.1, 0.4])))
    pin.framesForwardKinematics(model, data, q)
    trunk = data.oMf[robot.frame_id("trunk")]
    for i, r in enumerate(params.robot.rotors.positions):
        np.testing.assert_allclose(trunk.actInv(data.oMf[robot.frame_id(f"rotor_{i + 1}")].translation), r, atol=1e-14)
    knees = robot.leg.knees(q_hip)
    hips = robot.leg.frames.hips
    for i in range(3):
        np.testing.assert_allclose(trunk.actInv(data.oMf[robot.frame_id(f"hip_{i + 1}")].translation), hips[i], atol=1e-14)
        np.testing.assert_allclose(trunk.actInv(data.oMf[robot.frame_id(f"knee_{i + 1}")].translation), knees[i], atol=1e-12)
        lower_end = trunk.actInv(data.oMf[robot.frame_id(f"knee_{i + 1}_lower")].translation)
        np.testing.assert_allclose(lower_end, knees[i], atol=1e-12)
        # Hip frame y axis is the hip axis t_i.
        y_axis = trunk.rotation.T @ data.oMf[robot.frame_id(f"hip_{i + 1}")].rotation[:, 1]
        np.testing.assert_allclose(y_axis, robot.leg.frames.axes[i], atol=1e-14)


# --------------------------------------------------------------------------- #
# Loop closures: mobility, assembly, foot kinematics
# --------------------------------------------------------------------------- #


def test_mobility_is_three_at_assembled_configurations(robot):
    layout = robot.layout
    for _, q in random_assembled(robot, 12, seed=5):
        J = constraint_jacobian(robot, q)
        assert J.shape == (6, robot.model.nv)
        # Internal constraints: a rigid motion of the whole robot does not open the loops.
        assert np.max(np.abs(J[:, list(layout.base_v)])) < 1e-12
        s_full = np.linalg.svd(J, compute_uv=False)
        assert np.sum(s_full > RANK_RTOL * s_full[0]) == 6  # full row rank
        J_leg = J[:, list(layout.leg_v)]
        s_leg = np.linalg.svd(J_leg, compute_uv=False)
        rank_leg = int(np.sum(s_leg > RANK_RTOL * s_leg[0]))
        assert rank_leg == 6 and J_leg.shape[1] - rank_leg == 3
        assert s_leg[-1] > 1e-3  # well away from a constraint singularity
        # The null space is parametrised by the hip rates: [I; S] with v_passive = S q_dot.
        S = robot.passive_velocity_map(q)
        J_h, J_p = J[:, list(layout.hip_v)], J[:, list(layout.passive_v)]
        assert np.max(np.abs(J_h + J_p @ S)) < 1e-12


def test_constraint_model_jacobian_is_the_derivative_of_the_knee_gap(robot):
    """The RigidConstraintModel rows = (upper tip - lower end) velocity in the hip-i frame; checked by central differences."""
    model = robot.model
    _, q = next(random_assembled(robot, 1, seed=8))
    J = constraint_jacobian(robot, q)
    data = robot.create_data()
    pin.forwardKinematics(model, data, q)
    rotation = np.zeros((6, 6))
    for k, hip in enumerate(robot.layout.hip_joint_ids[1:]):
        rotation[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = data.oMi[hip].rotation.T
    h = 1e-6
    J_fd = np.zeros_like(J)
    for k in range(model.nv):
        dv = np.zeros(model.nv)
        dv[k] = h
        r_plus = robot.closure_residual(pin.integrate(model, q, dv))
        r_minus = robot.closure_residual(pin.integrate(model, q, -dv))
        J_fd[:, k] = rotation @ (r_plus - r_minus) / (2 * h)
    np.testing.assert_allclose(J, J_fd, atol=1e-8, rtol=0)


def test_assembled_foot_equals_leg3rsr_fk_on_60_random_poses(robot):
    leg = robot.leg
    rng = np.random.default_rng(21)
    for q_hip in sample_hips(robot, 60, seed=21):
        position, R = rng.uniform(-2, 2, 3), random_rotation(rng)
        q = robot.assemble(q_hip, position, R)
        assert np.max(np.abs(robot.closure_residual(q))) < 1e-12
        np.testing.assert_array_equal(robot.hip_angles(q), q_hip)
        base = robot.base_pose(q)
        np.testing.assert_allclose(base.translation, position, atol=1e-15)
        np.testing.assert_allclose(base.rotation, R, atol=1e-14)
        np.testing.assert_allclose(robot.foot_position(q), leg.fk(q_hip), atol=1e-10, rtol=0)


def test_constrained_foot_jacobian_equals_leg3rsr_and_finite_differences(robot):
    leg = robot.leg
    for q_hip, q in random_assembled(robot, 25, seed=31):
        J = robot.foot_jacobian(q)
        np.testing.assert_allclose(J, leg.jacobian(q_hip), atol=1e-8, rtol=0)
    # Independent of Leg3RSR: differentiate assemble() + foot_position() numerically.
    h = 1e-6
    for q_hip, q in random_assembled(robot, 3, seed=32):
        J_fd = np.column_stack(
            [
                (robot.foot_position(robot.assemble(q_hip + h * e)) - robot.foot_position(robot.assemble(q_hip - h * e)))
                / (2 * h)
                for e in np.eye(3)
            ]
        )
        np.testing.assert_allclose(robot.foot_jacobian(q), J_fd, atol=1e-8, rtol=0)


def test_assemble_rejects_bad_input(robot):
    # Knee 3 swung far up and in: the knee triangle's circumradius exceeds L_lower.
    with pytest.raises(WorkspaceError, match="outside the 3-RSR workspace"):
        robot.assemble([0.5, 0.5, 2.6])
    # The spheres meet, but on the knee-inward branch that Leg3RSR.ik never returns.
    for q_hip in ([2.0, 2.0, 2.0], [-2.0, -2.0, -2.0], [0.5, 0.5, 3.0]):
        with pytest.raises(WorkspaceError, match="inward branch"):
            robot.assemble(q_hip)
    robot.assemble([1.4, 1.4, 1.4])  # upper links nearly hanging down: still outward, fine
    with pytest.raises(ValueError, match="q_hip must have shape"):
        robot.assemble([0.5, 0.5])
    with pytest.raises(ValueError, match="q_hip must be finite"):
        robot.assemble([0.5, np.nan, 0.5])
    with pytest.raises(ValueError, match="base_rotation must be a rotation"):
        robot.assemble(robot.hip_reference, base_rotation=2 * np.eye(3))
    with pytest.raises(ValueError, match="q_pin must have shape"):
        robot.foot_jacobian(np.zeros(7))
    with pytest.raises(ValueError, match="quaternion must be unit"):
        robot.foot_position(np.zeros(robot.model.nq))


def test_projection_restores_closure_and_preserves_momentum(robot):
    model = robot.model
    rng = np.random.default_rng(41)
    for _, q in random_assembled(robot, 5, seed=41):
        q_bad = pin.integrate(model, q, 1e-3 * rng.normal(size=model.nv))
        v_bad = rng.normal(size=model.nv)
        assert np.max(np.abs(robot.closure_residual(q_bad))) > 1e-5
        out = robot.project(q_bad, v_bad)
        assert out.residual < 1e-12
        assert np.max(np.abs(robot.closure_residual(out.q))) < 1e-12
        J = robot.closure_jacobian(out.q)
        assert np.max(np.abs(J @ out.v)) < 1e-12 and out.velocity_residual < 1e-12
        # The M-orthogonal velocity projection applies internal impulses only: centroidal momentum unchanged.
        data = robot.create_data()
        pin.ccrba(model, data, out.q, v_bad)
        h_before = np.array(data.hg.vector)
        pin.ccrba(model, data, out.q, out.v)
        np.testing.assert_allclose(data.hg.vector, h_before, atol=1e-12)
        # A consistent state is a fixed point.
        again = robot.project(out.q, out.v)
        assert again.iterations == 0
        np.testing.assert_allclose(again.v, out.v, atol=1e-12)


# --------------------------------------------------------------------------- #
# Constraint dynamics with the loop-closure models
# --------------------------------------------------------------------------- #


def test_free_floating_constraint_dynamics(robot):
    """Zero or random hip torques, gravity, free-floating: CoM falls at g, no moment about the CoM, loops stay closed."""
    model = robot.model
    data = robot.create_data()
    models = robot.constraint_models
    datas = robot.create_constraint_datas(models)
    pin.initConstraintDynamics(model, data, models, datas)
    settings = pin.ProximalSettings(1e-12, 0.0, 1)  # mu = 0: one exact KKT solve (equality constraints, full rank)
    rng = np.random.default_rng(51)
    g = robot.params.robot.gravity
    for k, (_, q) in enumerate(random_assembled(robot, 4, seed=51)):
        N = np.linalg.svd(robot.closure_jacobian(q))[2][6:].T  # consistent velocities
        v = N @ rng.normal(size=9) * (0 if k == 0 else 2.0)
        tau = np.zeros(model.nv)
        if k > 1:
            tau[list(robot.layout.hip_v)] = rng.uniform(-20, 20, 3)
        a = pin.constraintDynamics(model, data, q, v, tau, models, datas, settings)
        check = robot.create_data()
        pin.centerOfMass(model, check, q, v, a)
        np.testing.assert_allclose(check.acom[0], [0, 0, -g], atol=1e-8)
        pin.computeCentroidalMomentumTimeVariation(model, check, q, v, a)
        np.testing.assert_allclose(check.dhg.angular, np.zeros(3), atol=1e-8)
        assert np.max(np.abs(closure_acceleration(robot, q, v, a))) < 1e-8
        # Independent KKT solve: M a - J^T lambda = tau - b, J a = -(closure acceleration at a = 0).
        M = pin.crba(model, check, q)
        M = np.triu(M) + np.triu(M, 1).T
        b = pin.nonLinearEffects(model, check, q, v)
        J = robot.closure_jacobian(q)
        drift = closure_acceleration(robot, q, v, np.zeros(model.nv))
        KKT = np.block([[M, -J.T], [J, np.zeros((6, 6))]])
        a_ref = np.linalg.solve(KKT, np.concatenate([tau - b, -drift]))[: model.nv]
        np.testing.assert_allclose(a, a_ref, atol=1e-8)


def test_baumgarte_correction_drives_the_knee_gap_to_zero(robot):
    """With Baumgarte gains (Kp, Kd), constraintDynamics imposes gap'' = -Kp gap - Kd gap' (world: upper - lower)."""
    model = robot.model
    rng = np.random.default_rng(61)
    _, q = next(random_assembled(robot, 1, seed=61))
    q = pin.integrate(model, q, 1e-4 * rng.normal(size=model.nv))
    v = rng.normal(size=model.nv)
    Kp, Kd = 400.0, 40.0
    models = robot.constraint_models
    for cm in models:
        cm.setBaumgarteCorrectorParameters(pin.BaumgarteCorrectorParameters(Kp, Kd))
    datas = robot.create_constraint_datas(models)
    data = robot.create_data()
    pin.initConstraintDynamics(model, data, models, datas)
    a = pin.constraintDynamics(model, data, q, v, np.zeros(model.nv), models, datas, pin.ProximalSettings(1e-12, 0.0, 1))
    gap = robot.closure_residual(q)
    gap_rate = robot.closure_jacobian(q) @ v
    np.testing.assert_allclose(closure_acceleration(robot, q, v, a), -Kp * gap - Kd * gap_rate, atol=1e-8)
    # Independently of Pinocchio's constraint acceleration: the gap's second derivative by central
    # differences along q(t) = integrate(q, t v + t^2 a / 2), which has velocity v and acceleration a at t = 0.
    h = 1e-4
    gap_at = lambda t: robot.closure_residual(pin.integrate(model, q, t * v + 0.5 * t * t * a))  # noqa: E731
    gap_fd = (gap_at(h) - 2 * gap_at(0.0) + gap_at(-h)) / h**2
    rate_fd = (gap_at(h) - gap_at(-h)) / (2 * h)
    np.testing.assert_allclose(rate_fd, gap_rate, rtol=1e-5, atol=1e-7)  # O(h^2) truncation
    np.testing.assert_allclose(gap_fd, -Kp * gap - Kd * gap_rate, atol=1e-4 * (1 + np.abs(Kd * gap_rate).max()))
    # The property returns fresh copies: the gains set above did not leak into the robot.
    fresh = robot.constraint_models
    datas = robot.create_constraint_datas(fresh)
    pin.initConstraintDynamics(model, data, fresh, datas)
    a0 = pin.constraintDynamics(model, data, q, v, np.zeros(model.nv), fresh, datas, pin.ProximalSettings(1e-12, 0.0, 1))
    np.testing.assert_allclose(closure_acceleration(robot, q, v, a0), np.zeros(6), atol=1e-8)


# --------------------------------------------------------------------------- #
# Centroidal inertia report, construction checks
# --------------------------------------------------------------------------- #


def composite_inertia_about_com(robot: MultibodyRobot, q) -> tuple[np.ndarray, np.ndarray]:
    """Independent of CCRBA: sum the body inertias by the parallel-axis theorem in the trunk frame."""
    model, data = robot.model, robot.create_data()
    pin.forwardKinematics(model, data, q)
    trunk = data.oMi[1]
    masses, coms, inertias = [], [], []
    for j in range(1, model.njoints):
        body = trunk.actInv(data.oMi[j])
        Y = model.inertias[j]
        masses.append(Y.mass)
        coms.append(body.act(Y.lever))
        inertias.append(body.rotation @ Y.inertia @ body.rotation.T)
    masses, coms = np.array(masses), np.array(coms)
    com = masses @ coms / masses.sum()
    total = np.zeros((3, 3))
    for m, c, I in zip(masses, coms, inertias):
        d = c - com
        total += I + m * (d @ d * np.eye(3) - np.outer(d, d))
    return total, com


def test_centroidal_inertia_report(robot):
    params = load()
    report = robot.centroidal_inertia_report()
    assert report.compression == PEAK_STANCE_COMPRESSION
    np.testing.assert_allclose(report.inertia_flight, params.robot.inertia, atol=1e-10, rtol=0)
    assert np.linalg.norm(report.com_offset_flight) < 1e-12
    q_stance = robot.assemble(robot.leg.ik(report.foot_stance))
    I_ref, com_ref = composite_inertia_about_com(robot, q_stance)
    np.testing.assert_allclose(report.inertia_stance, I_ref, atol=1e-12)
    np.testing.assert_allclose(report.com_offset_stance, com_ref, atol=1e-12)
    # Three-fold symmetry about z survives the vertical compression.
    np.testing.assert_allclose(report.com_offset_stance[:2], 0, atol=1e-12)
    np.testing.assert_allclose(report.inertia_stance[0, 0], report.inertia_stance[1, 1], rtol=1e-12)
    # The foot and lower links move up toward the CoM: the CoM rises, roll/pitch inertia falls.
    assert report.com_offset_stance[2] > 0
    assert report.principal_stance[2] < report.principal_flight[2]
    np.testing.assert_allclose(
        report.relative_variation, (report.principal_stance - report.principal_flight) / report.principal_flight
    )


def test_unphysical_trunk_inertia_is_rejected():
    data = tomllib.loads(default_config_path().read_text())
    data["robot"]["inertia_diag"]["value"] = [0.02, 0.02, 0.03]  # the leg alone needs more roll inertia
    with pytest.raises(ValueError, match="robot.inertia: no physical trunk inertia"):
        MultibodyRobot(validate(data))
    with pytest.raises(TypeError, match="params must be"):
        MultibodyRobot(data)


def test_knees_too_far_apart_for_the_lower_links_is_outside_the_workspace():
    data = tomllib.loads(default_config_path().read_text())
    data["leg"]["lower_length"]["value"] = 0.15  # shorter than the knee circumradius at q = 0 (0.20 m)
    data["robot"]["l0"]["value"] = 0.20
    data["hfa"]["delta_td"]["value"] = 0.01
    short = MultibodyRobot(validate(data))
    with pytest.raises(WorkspaceError, match="outside the 3-RSR workspace"):
        short.assemble([0.0, 0.0, 0.0])
    q = short.assemble(short.hip_reference + 0.05)
    np.testing.assert_allclose(short.foot_position(q), short.leg.fk(short.hip_reference + 0.05), atol=1e-10)


def test_crba_mass_matrix_matches_rnea_columns(robot):
    """Guards the depth-first joint numbering: CRBA is wrong when a subtree is not contiguous."""
    model, data = robot.model, robot.create_data()
    for _, q in random_assembled(robot, 2, seed=71):
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        zero = np.zeros(model.nv)
        g = pin.rnea(model, data, q, zero, zero)
        M_rnea = np.column_stack([pin.rnea(model, data, q, zero, e) - g for e in np.eye(model.nv)])
        np.testing.assert_allclose(M, M_rnea, atol=1e-12)
        assert np.all(model.armature[list(robot.layout.hip_v)] == robot.params.robot.leg.motor_armature)


def test_robot_is_immutable(robot):
    with pytest.raises(AttributeError, match="immutable"):
        robot.mass = 1.0
    with pytest.raises(ValueError):
        robot.q_reference[0] = 1.0
