"""MJCF export: MuJoCo compiles it, its mass properties are the Pinocchio model's, and its flight is `MultibodyPlant`'s.

Flight agreement tolerance, 1e-7 rad on the hip angles and the trunk attitude
after 0.3 s: `MultibodyPlant` integrates with RKMK4 at 1 ms (its flight step)
and hard closures (`constraintDynamics`, Baumgarte, projection below 1e-9 m);
MuJoCo with RK4 at 0.1 ms and soft `connect` closures (impedance 0.9999, time
constant 0.2 ms, residual below 1e-9 m). Both are fourth-order methods on the
same equations; measured on this profile: 8e-12 rad with zero torques,
1.1e-9 rad with the torque and thrust profile, changing by less than a
factor 2 when either step is halved (so the difference is the integrators'
truncation plus the closures' softness). 1e-7 rad leaves two orders of
magnitude of margin for other BLAS / compilers and is 100x the issue's 1e-5.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

mujoco = pytest.importorskip("mujoco")

from hopopt.cli import main as cli_main  # noqa: E402
from hopopt.models import so3  # noqa: E402
from hopopt.models.mjcf import Ground, mjcf_string, mujoco_state, pinocchio_state, write_mjcf  # noqa: E402
from hopopt.models.multibody import MultibodyRobot  # noqa: E402
from hopopt.params import load  # noqa: E402
from hopopt.sim.contact import ContactLaw, Terrain  # noqa: E402
from hopopt.sim.plant import InitialCondition, MultibodyPlant  # noqa: E402

from export_helpers import config_with  # noqa: E402

FLIGHT_TOLERANCE = 1e-7  # rad, see the module docstring
PLANT_STEP = 1e-3  # s
MUJOCO_STEP = 1e-4  # s


@pytest.fixture(scope="module")
def robot(params):
    return MultibodyRobot(params)


def _compile(robot, **kwargs):
    return mujoco.MjModel.from_xml_string(mjcf_string(robot, **kwargs))


def _mass_properties(m, d):
    """Total mass, CoM (W) and centroidal inertia (W) of a MuJoCo model at its current state."""
    mass = float(m.body_mass[1:].sum())
    com = d.subtree_com[1].copy()
    inertia = np.zeros((3, 3))
    for b in range(1, m.nbody):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        inertia += R @ np.diag(m.body_inertia[b]) @ R.T + m.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
    return mass, com, inertia


def test_mujoco_mass_com_and_centroidal_inertia_equal_pinocchio(robot, params):
    m = _compile(robot)
    d = mujoco.MjData(m)
    assert (m.nq, m.nv, m.nu, m.na, m.neq) == (17, 15, 6, 3, 2)
    state = mujoco_state(m, robot, robot.q_reference, np.zeros(robot.model.nv))
    assert np.allclose(state.qpos, m.qpos0, atol=1e-15)  # qpos0 is the assembled reference pose
    d.qpos[:] = state.qpos
    mujoco.mj_forward(m, d)
    mass, com, inertia = _mass_properties(m, d)
    assert mass == pytest.approx(robot.mass, abs=1e-9)
    pin_data = robot.model.createData()
    assert np.allclose(com, pin.centerOfMass(robot.model, pin_data, robot.q_reference), atol=1e-9)
    assert np.max(np.abs(inertia - robot.centroidal_inertia(robot.q_reference))) < 1e-9
    assert np.max(np.abs(inertia - params.robot.inertia)) < 1e-9
    # The closures hold at qpos0: MuJoCo's equality residuals are zero there.
    assert np.max(np.abs(d.efc_pos[: 6])) < 1e-12
    # Actuators: hip torque limits, rotor thrust range and lag.
    assert np.allclose(m.actuator_ctrlrange[:3], [[-params.robot.limits.tau_max, params.robot.limits.tau_max]] * 3)
    assert np.allclose(m.actuator_ctrlrange[3:], [[0.0, params.robot.limits.t_max]] * 3)
    assert np.allclose(m.actuator_dynprm[3:, 0], params.robot.rotors.time_constant)
    hip_dofs = [m.joint(f"hip_{i}").dofadr[0] for i in (1, 2, 3)]
    assert np.allclose(m.dof_armature[hip_dofs], params.robot.leg.motor_armature)


def _flight(robot, params, torque, thrust_cmd):
    """0.3 s of flight from the same state in MultibodyPlant and in MuJoCo; returns both end states (q_pin)."""
    terrain = Terrain.flat(ContactLaw("rigid", 0.8), height=-50.0).realize(np.random.default_rng(0))
    plant = MultibodyPlant(params, terrain, robot=robot)
    initial = InitialCondition(
        p=np.array([0.0, 0.0, 1.0]), v=np.array([0.3, -0.2, 1.0]), R=so3.exp_np(np.array([0.05, -0.08, 0.3])),
        omega=np.array([0.8, -0.5, 0.3]), q=robot.hip_reference + np.array([0.05, -0.1, 0.08]),
        qd=np.array([0.5, -0.4, 0.3]), thrust=np.zeros(3),
    )  # fmt: skip
    state = plant.reset(initial)
    nq, nv = plant.nq, plant.nv
    m = _compile(robot, timestep=MUJOCO_STEP)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    d = mujoco.MjData(m)
    start = mujoco_state(m, robot, state.x[:nq], state.x[nq : nq + nv])
    d.qpos[:], d.qvel[:], d.act[:] = start.qpos, start.qvel, start.act
    substeps = int(round(PLANT_STEP / MUJOCO_STEP))
    for k in range(int(round(0.3 / PLANT_STEP))):
        tau = torque(k * PLANT_STEP)  # held over the step in both (zero-order hold)
        u = plant.pack_input(tau, thrust_cmd)
        plant.accept(state, plant.step(state, u, PLANT_STEP))
        d.ctrl[:3], d.ctrl[3:] = tau, thrust_cmd
        for _ in range(substeps):
            mujoco.mj_step(m, d)
    q_mujoco, _ = pinocchio_state(m, robot, d.qpos, d.qvel)
    return state.x[:nq].copy(), q_mujoco, state.x[nq + nv :].copy(), d.act.copy()


@pytest.mark.parametrize("case", ["zero torques", "torque profile"])
def test_flight_in_mujoco_matches_multibody_plant(robot, params, case):
    if case == "zero torques":
        torque, thrust_cmd = (lambda t: np.zeros(3)), np.zeros(3)
    else:
        def torque(t):
            return np.array([0.05 * np.sin(2 * np.pi * 5 * t), -0.04 * np.sin(2 * np.pi * 3 * t + 0.5), 0.03 * np.sin(2 * np.pi * 4 * t + 1.0)])

        thrust_cmd = np.array([1.0, 0.5, 1.5])  # N: exercises the site actuators, their drag torque and lag
    q_plant, q_mujoco, thrust_plant, thrust_mujoco = _flight(robot, params, torque, thrust_cmd)
    hips = list(robot.layout.hip_q)
    R_plant = pin.Quaternion(q_plant[3:7]).toRotationMatrix()
    R_mujoco = pin.Quaternion(q_mujoco[3:7]).toRotationMatrix()
    assert np.max(np.abs(q_plant[hips] - q_mujoco[hips])) < FLIGHT_TOLERANCE
    assert np.linalg.norm(pin.log3(R_plant.T @ R_mujoco)) < FLIGHT_TOLERANCE
    assert np.allclose(thrust_plant, thrust_mujoco, atol=1e-9)
    # Not a trivial agreement: the leg and the trunk moved, and the leg stayed in its workspace.
    assert np.max(np.abs(q_plant[hips] - (robot.hip_reference + [0.05, -0.1, 0.08]))) > 0.05
    assert robot.leg.reachable(robot.foot_position(q_plant))


def test_ground_has_the_scenario_friction_and_holds_the_foot(robot, params):
    m = _compile(robot, ground=Ground(mu=0.7, spin_radius=params.robot.leg.foot_spin_radius))
    assert np.allclose(m.geom("floor").friction, [0.7, 0.7 * params.robot.leg.foot_spin_radius, 1e-4])
    assert m.geom("foot_contact").contype == 1 and m.geom("hub").contype == 0
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("reference").id)
    lowest = np.inf
    for _ in range(int(0.4 / m.opt.timestep)):  # dropped from 10 cm: lands on the foot
        mujoco.mj_step(m, d)
        lowest = min(lowest, d.site("foot").xpos[2])
    assert -0.005 < lowest < 0.01


def test_changed_link_length_in_a_config_file_changes_the_export(tmp_path):
    config = config_with(tmp_path, "lower_length", 0.42)
    out = tmp_path / "robot.xml"
    assert cli_main(["export", "mjcf", "--config", str(config), "--out", str(out)]) == 0
    m = mujoco.MjModel.from_xml_path(str(out))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for i in (2, 3):
        assert np.linalg.norm(d.site(f"knee_{i}_lower").xpos - d.site("foot").xpos) == pytest.approx(0.42, abs=1e-12)


def test_cli_export_writes_a_file_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "floor.xml"
    assert cli_main(["export", "mjcf", "--ground", "outdoor", "--out", str(out)]) == 0
    assert "equality" in out.read_text() and not list(tmp_path.glob(".*tmp"))
    assert cli_main(["export", "urdf", "--ground", "indoor", "--out", str(tmp_path / "x.urdf")]) == 1
    assert "error: --ground is for mjcf only" in capsys.readouterr().err
    assert cli_main(["export", "mjcf", "--config", str(tmp_path / "missing.toml"), "--out", str(out)]) == 1
    assert capsys.readouterr().err.startswith("error: ")
    with pytest.raises(ValueError, match="ground.mu"):
        Ground(mu=0.0)
    with pytest.raises(ValueError, match="timestep"):
        write_mjcf(tmp_path / "y.xml", load(), timestep=-1.0)
