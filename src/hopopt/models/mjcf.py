"""MJCF (MuJoCo) export of Pro-OMEGA2: the Pinocchio tree, its two loop closures as `equality/connect`.

`mjcf_string(params)` writes the robot that `MultibodyRobot` builds, body by
body from the Pinocchio model itself, so geometry and inertias are identical
(every number printed with 17 significant digits):

* **Tree**: the Pinocchio joints become nested bodies in the same depth-first
  order (trunk -> upper_1 -> lower_1 -> foot -> lower_2, lower_3; trunk ->
  upper_2, upper_3; link names from `hopopt.models.geometry.LINK_OF_JOINT`),
  each body frame being its Pinocchio joint frame; joint names are
  Pinocchio's (`root` free joint, `hip_1..3` and `distal_1..3` hinges about
  local y, `knee_1` ball). Each body's `<inertial>` is the Pinocchio body
  inertia (mass, CoM, `fullinertia` about the CoM in the body frame);
  `inertiafromgeom="false"`, so the visual geoms add no mass.
* **Reference pose**: the hinges carry `ref` = their angle at
  `MultibodyRobot.q_reference` (foot at l0 straight below the CoM, passive
  joints at zero), so MuJoCo's `qpos0` is the assembled closed loop; a
  keyframe `reference` holds the same pose. MuJoCo hinge angles equal the
  Pinocchio angles (the paper's q_i for the hips).
* **Loop closures** (where `models/multibody.py` cuts the loops): two
  `<connect>` equalities, `knee_2_closure` and `knee_3_closure`, between the
  sites `knee_i_upper` (upper link tip, L_upper e_x in `upper_i`) and
  `knee_i_lower` (the knee end of `lower_i`). MuJoCo's constraints are soft;
  `closure_solref(timestep)` / `CLOSURE_SOLIMP` make them as stiff as MuJoCo allows
  (impedance 0.9999, time constant `2 x timestep`: the drift stays below
  1e-9 m in flight at 0.1 ms steps).
* **Actuators**: `hip_1..3` motors on the hip hinges with
  ctrlrange = +-`limits.tau_max` (N m) and `armature` = `leg.motor_armature`
  (kg m^2) on those joints; `rotor_1..3` site actuators at the rotor sites
  (frames aligned with the trunk, so along body z) with
  gear = (0, 0, 1, 0, 0, -s_i kappa): thrust along z and the propeller drag
  torque -s_i kappa t_i about z, as `hopopt.models.rotors`; first-order
  thrust lag (`dyntype="filter"`, `rotors.time_constant`), ctrlrange
  [0, `limits.t_max`] N. The actuator activations (`data.act`) are the
  actual thrusts.
* **Ground** (only with a `Ground`): a plane with the patch's height and
  slope, and a contact sphere of radius `FOOT_CONTACT_RADIUS` at the foot
  point (the simulator's foot is a point); `condim="4"`: sliding friction mu
  and torsional friction mu rho_s (`leg.foot_spin_radius`, the foot pad's
  spin resistance). Contact parameters are stiff (`CONTACT_SOLREF`: 2 ms
  time constant, critically damped; `CONTACT_SOLIMP`: impedance 0.95 to 0.99
  over 1 mm), i.e. a near-rigid floor, not the scenario's Hunt-Crossley law.
  Only the foot collides (visual geoms have contype = conaffinity = 0).
* **Option**: timestep `DEFAULT_TIMESTEP` (0.5 ms, the plant's stance step),
  `implicitfast` integrator, gravity (0, 0, -`robot.gravity`).

`mujoco_state` / `pinocchio_state` convert states between the two models:
quaternions are (w, x, y, z) in MuJoCo and (x, y, z, w) in Pinocchio; the
free joint's linear velocity is in the world frame in MuJoCo and in the trunk
frame (LOCAL) in Pinocchio; angular velocities are local in both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from hopopt.fileio import write_text_atomically
from hopopt.models import so3
from hopopt.models.geometry import LINK_OF_JOINT, robot_geometry
from hopopt.models.multibody import MultibodyRobot
from hopopt.params import Params

__all__ = [
    "Ground",
    "MujocoState",
    "mjcf_string",
    "write_mjcf",
    "mujoco_state",
    "pinocchio_state",
    "DEFAULT_TIMESTEP",
    "closure_solref",
    "CLOSURE_SOLIMP",
    "CONTACT_SOLREF",
    "CONTACT_SOLIMP",
    "FOOT_CONTACT_RADIUS",
]

DEFAULT_TIMESTEP = 0.0005  # s
CLOSURE_SOLIMP = (0.9999, 0.9999, 0.001)  # (d0, dwidth, width m): the stiffest impedance MuJoCo accepts
CLOSURE_SOLREF_FACTOR = 2.0  # the closure time constant is this x timestep (MuJoCo's lower bound)
CONTACT_SOLREF = (0.002, 1.0)  # (time constant s, damping ratio): a stiff, critically damped floor
CONTACT_SOLIMP = (0.95, 0.99, 0.001)  # (d0, dwidth, width m)
FOOT_CONTACT_RADIUS = 0.002  # m, contact sphere at the foot point (a point foot in the simulator)


def closure_solref(timestep: float = DEFAULT_TIMESTEP) -> tuple[float, float]:
    """(time constant s, damping ratio) of the loop closures for a timestep: (2 timestep, 1)."""
    return (CLOSURE_SOLREF_FACTOR * timestep, 1.0)


@dataclass(frozen=True)
class Ground:
    """A floor for the MJCF export: friction mu (-), spin radius rho_s (m), plane height (m), slope (rad) rising along slope_azimuth (rad)."""

    mu: float
    spin_radius: float = 0.0
    height: float = 0.0
    slope: float = 0.0
    slope_azimuth: float = 0.0
    name: str = "floor"

    def __post_init__(self):
        for field in ("mu", "spin_radius", "height", "slope", "slope_azimuth"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"ground.{field} must be a finite number (got {value!r})")
        if not self.mu > 0:
            raise ValueError(f"ground.mu must be positive (got {self.mu})")
        if self.spin_radius < 0:
            raise ValueError(f"ground.spin_radius must be non-negative (got {self.spin_radius})")
        if not 0 <= self.slope < math.radians(80):
            raise ValueError(f"ground.slope must be in [0, 80) deg (got {math.degrees(self.slope):.3g} deg)")

    @property
    def normal(self) -> np.ndarray:
        """Unit upward normal (3,) of the plane, world frame."""
        g = math.tan(self.slope) * np.array([math.cos(self.slope_azimuth), math.sin(self.slope_azimuth)])
        n = np.array([-g[0], -g[1], 1.0])
        return n / np.linalg.norm(n)


@dataclass(frozen=True)
class MujocoState:
    """A MuJoCo state of the exported model: qpos (nq,), qvel (nv,), act (3,) rotor thrusts N."""

    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray


# --------------------------------------------------------------------------- #
# Formatting helpers
# --------------------------------------------------------------------------- #


def _f(x) -> str:
    """A float with 17 significant digits (round-trips exactly), -0 printed as 0."""
    x = float(x)
    if x == 0.0:
        return "0"
    return repr(x)


def _v(values) -> str:
    return " ".join(_f(x) for x in np.asarray(values, dtype=float).ravel())


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    return so3.quat_xyzw_to_wxyz(pin.Quaternion(np.asarray(R, dtype=float)).normalized().coeffs())


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rgba(rgba) -> str:
    return " ".join(f"{float(c):.3g}" for c in rgba)


def _look_at_xyaxes(eye: np.ndarray, target: np.ndarray) -> str:
    forward = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(forward, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return _v(np.concatenate([x, y]))


# --------------------------------------------------------------------------- #
# Writer
# --------------------------------------------------------------------------- #


def _check_inputs(params, ground, timestep):
    if not isinstance(params, (Params, MultibodyRobot)):
        raise TypeError(f"params must be hopopt.params.Params or a MultibodyRobot (got {type(params).__name__})")
    if ground is not None and not isinstance(ground, Ground):
        raise TypeError(f"ground must be a hopopt.models.mjcf.Ground or None (got {type(ground).__name__})")
    if isinstance(timestep, bool) or not isinstance(timestep, (int, float)) or not (math.isfinite(timestep) and timestep > 0):
        raise ValueError(f"timestep must be a positive number of seconds (got {timestep!r})")


def mjcf_string(params: Params | MultibodyRobot, ground: Ground | None = None, timestep: float = DEFAULT_TIMESTEP) -> str:
    """The MJCF text of the robot (see the module docstring); `ground` adds a floor."""
    _check_inputs(params, ground, timestep)
    robot = params if isinstance(params, MultibodyRobot) else MultibodyRobot(params)
    params = robot.params
    model = robot.model
    geometry = robot_geometry(robot)
    leg, rotors, limits = params.robot.leg, params.robot.rotors, params.robot.limits
    q_ref = np.array(robot.q_reference)
    hip_names = {f"hip_{i}" for i in (1, 2, 3)}

    base_z = 0.0
    if ground is not None:
        base_z = ground.height + params.robot.l0 + 0.1  # dropped from 10 cm above the floor
    children: dict[int, list[int]] = {j: [] for j in range(model.njoints)}
    for j in range(1, model.njoints):
        children[model.parents[j]].append(j)

    sites_on: dict[int, list[tuple[str, np.ndarray]]] = {j: [] for j in range(model.njoints)}
    for frame in model.frames:
        if frame.type != pin.FrameType.OP_FRAME:
            continue
        name = frame.name
        if name.startswith("rotor_") or name in ("trunk", "foot"):
            sites_on[frame.parentJoint].append((name, frame.placement))
        elif name.startswith("knee_") and name.endswith("_lower") and name != "knee_1_lower":
            sites_on[frame.parentJoint].append((name, frame.placement))
        elif name.startswith("knee_") and name in ("knee_2", "knee_3"):
            sites_on[frame.parentJoint].append((f"{name}_upper", frame.placement))

    lines: list[str] = []
    out = lines.append
    out('<?xml version="1.0" encoding="utf-8"?>')
    out("<!--")
    out(f"  Pro-OMEGA2 exported by hopopt from {params.source_path}.")
    out("  Tree and inertias identical to hopopt.models.multibody.MultibodyRobot (the Pinocchio model);")
    out("  the loops are closed at knees 2 and 3 by the equality/connect constraints knee_2_closure and")
    out("  knee_3_closure. Units SI, angles rad, quaternions w x y z. See hopopt.models.mjcf for every choice.")
    out("-->")
    out(f'<mujoco model="{model.name}">')
    out('  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>')
    out(f'  <option timestep="{_f(timestep)}" integrator="implicitfast" gravity="0 0 {_f(-params.robot.gravity)}"/>')
    out("  <default>")
    out('    <default class="visual"><geom contype="0" conaffinity="0" group="1" density="0"/></default>')
    out("  </default>")
    if ground is not None:
        out("  <asset>")
        out('    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.80" rgb2="0.70 0.70 0.68" width="512" height="512"/>')
        out('    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>')
        out("  </asset>")
    out("  <worldbody>")
    out('    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true"/>')
    if ground is not None:
        normal = ground.normal
        quat = _quat_wxyz(pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), normal).toRotationMatrix())
        friction = _v([ground.mu, ground.mu * ground.spin_radius, 0.0001])
        out(f'    <geom name="floor" type="plane" size="0 0 0.05" pos="0 0 {_f(ground.height)}" quat="{_v(quat)}" '
            f'material="grid" condim="4" friction="{friction}" solref="{_v(CONTACT_SOLREF)}" solimp="{_v(CONTACT_SOLIMP)}"/>')  # fmt: skip
    eye = np.array([1.4, -1.4, base_z + 0.3])
    out(f'    <camera name="track" mode="trackcom" pos="{_v(eye)}" xyaxes="{_look_at_xyaxes(eye, np.array([0.0, 0.0, base_z - 0.15]))}"/>')

    def write_body(j: int, depth: int):
        pad = "  " * depth
        joint_name = model.names[j]
        link = LINK_OF_JOINT[joint_name]
        placement = model.jointPlacements[j]
        kind = model.joints[j].shortname()
        rotation = np.array(placement.rotation)
        position = np.array(placement.translation)
        ref = None
        if kind == "JointModelFreeFlyer":
            position = np.array([0.0, 0.0, base_z])
        elif kind == "JointModelRY":
            ref = float(q_ref[model.joints[j].idx_q])
            rotation = rotation @ _rot_y(ref)  # the body frame at qpos0 = ref
        out(f'{pad}<body name="{link}" pos="{_v(position)}" quat="{_v(_quat_wxyz(rotation))}">')
        if kind == "JointModelFreeFlyer":
            out(f'{pad}  <freejoint name="{joint_name}"/>')
        elif kind == "JointModelRY":
            extra = f' armature="{_f(leg.motor_armature)}"' if joint_name in hip_names else ""
            out(f'{pad}  <joint name="{joint_name}" type="hinge" axis="0 1 0" ref="{_f(ref)}" limited="false"{extra}/>')
        elif kind == "JointModelSpherical":
            out(f'{pad}  <joint name="{joint_name}" type="ball" limited="false"/>')
        else:  # pragma: no cover - the model has only these three kinds
            raise ValueError(f"mjcf: joint {joint_name!r} of kind {kind} has no MJCF counterpart here")
        inertia = model.inertias[j]
        I = np.array(inertia.inertia)
        full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        out(f'{pad}  <inertial pos="{_v(inertia.lever)}" mass="{_f(inertia.mass)}" fullinertia="{_v(full)}"/>')
        for shape in geometry.by_joint(joint_name):
            T = shape.placement
            if shape.kind == "cylinder":
                size = _v([shape.radius, 0.5 * shape.length])
            else:
                size = _f(shape.radius)
            out(f'{pad}  <geom name="{shape.name}" class="visual" type="{shape.kind}" size="{size}" '
                f'pos="{_v(T[:3, 3])}" quat="{_v(_quat_wxyz(T[:3, :3]))}" rgba="{_rgba(shape.rgba)}"/>')  # fmt: skip
        if joint_name == "distal_1":
            friction = _v([ground.mu, ground.mu * ground.spin_radius, 0.0001]) if ground is not None else "1 0.005 0.0001"
            out(f'{pad}  <geom name="foot_contact" type="sphere" size="{_f(FOOT_CONTACT_RADIUS)}" group="3" condim="4" '
                f'friction="{friction}" solref="{_v(CONTACT_SOLREF)}" solimp="{_v(CONTACT_SOLIMP)}"/>')  # fmt: skip
        for name, frame_placement in sites_on[j]:
            out(f'{pad}  <site name="{name}" pos="{_v(frame_placement.translation)}" quat="{_v(_quat_wxyz(frame_placement.rotation))}" size="0.004"/>')
        for child in children[j]:
            write_body(child, depth + 1)
        out(f"{pad}</body>")

    write_body(1, 2)
    out("  </worldbody>")
    solref = _v(closure_solref(timestep))
    out("  <equality>")
    for i in (2, 3):
        out(f'    <connect name="knee_{i}_closure" site1="knee_{i}_upper" site2="knee_{i}_lower" solref="{solref}" solimp="{_v(CLOSURE_SOLIMP)}"/>')
    out("  </equality>")
    out("  <actuator>")
    for i in (1, 2, 3):
        out(f'    <motor name="hip_{i}" joint="hip_{i}" gear="1" ctrlrange="{_v([-limits.tau_max, limits.tau_max])}"/>')
    for i in (1, 2, 3):
        drag = -rotors.spin_directions[i - 1] * rotors.drag_torque_ratio
        out(f'    <general name="rotor_{i}" site="rotor_{i}" gear="{_v([0, 0, 1, 0, 0, drag])}" dyntype="filter" '
            f'dynprm="{_f(rotors.time_constant)}" gaintype="fixed" gainprm="1" biastype="none" ctrlrange="0 {_f(limits.t_max)}"/>')  # fmt: skip
    out("  </actuator>")
    out("  <sensor>")
    for i in (1, 2, 3):
        out(f'    <jointpos name="q_{i}" joint="hip_{i}"/>')
    out('    <framequat name="trunk_quat" objtype="site" objname="trunk"/>')
    out('    <gyro name="trunk_gyro" site="trunk"/>')
    out("  </sensor>")
    reference = np.array(q_ref)
    reference[2] = base_z
    qpos_key = _pin_to_mujoco_qpos(model, reference)
    out("  <keyframe>")
    out(f'    <key name="reference" qpos="{_v(qpos_key)}" act="0 0 0"/>')
    out("  </keyframe>")
    out("</mujoco>")
    return "\n".join(lines) + "\n"


def write_mjcf(path: str | Path, params: Params | MultibodyRobot, ground: Ground | None = None, timestep: float = DEFAULT_TIMESTEP) -> Path:
    """Write `mjcf_string(params, ground, timestep)` to `path` atomically; returns the path."""
    text = mjcf_string(params, ground, timestep)
    return write_text_atomically(path, text)


# --------------------------------------------------------------------------- #
# State conversion
# --------------------------------------------------------------------------- #


def _pin_to_mujoco_qpos(model, q: np.ndarray) -> np.ndarray:
    """MuJoCo qpos in the exported order (the Pinocchio joint order), quaternions reordered."""
    parts = []
    for j in range(1, model.njoints):
        joint = model.joints[j]
        values = q[joint.idx_q : joint.idx_q + joint.nq]
        kind = joint.shortname()
        if kind == "JointModelFreeFlyer":
            parts += [values[:3], so3.quat_xyzw_to_wxyz(values[3:7])]
        elif kind == "JointModelSpherical":
            parts.append(so3.quat_xyzw_to_wxyz(values))
        else:
            parts.append(values)
    return np.concatenate(parts)


def mujoco_state(mj_model, robot: MultibodyRobot, q_pin, v_pin, thrust=None) -> MujocoState:
    """The MuJoCo state of a Pinocchio state (q_pin (17,), v_pin (15,)) and rotor thrusts (3,) N.

    mj_model: a `mujoco.MjModel` compiled from `mjcf_string`; joints are
    matched by name, so the result does not depend on MuJoCo's ordering.
    """
    model = robot.model
    q = np.asarray(q_pin, dtype=float)
    v = np.asarray(v_pin, dtype=float)
    if q.shape != (model.nq,) or v.shape != (model.nv,):
        raise ValueError(f"q_pin must be ({model.nq},) and v_pin ({model.nv},) (got {q.shape} and {v.shape})")
    qpos = np.zeros(mj_model.nq)
    qvel = np.zeros(mj_model.nv)
    for j in range(1, model.njoints):
        joint = model.joints[j]
        mj_joint = mj_model.joint(model.names[j])
        qa, va = int(mj_joint.qposadr[0]), int(mj_joint.dofadr[0])
        qj = q[joint.idx_q : joint.idx_q + joint.nq]
        vj = v[joint.idx_v : joint.idx_v + joint.nv]
        kind = joint.shortname()
        if kind == "JointModelFreeFlyer":
            qpos[qa : qa + 3] = qj[:3]
            qpos[qa + 3 : qa + 7] = so3.quat_xyzw_to_wxyz(qj[3:7])
            R = pin.Quaternion(qj[3:7]).toRotationMatrix()
            qvel[va : va + 3] = R @ vj[:3]  # MuJoCo: world-frame linear velocity
            qvel[va + 3 : va + 6] = vj[3:6]  # both: angular velocity in the body frame
        elif kind == "JointModelSpherical":
            qpos[qa : qa + 4] = so3.quat_xyzw_to_wxyz(qj)
            qvel[va : va + 3] = vj
        else:
            qpos[qa] = qj[0]
            qvel[va] = vj[0]
    act = np.zeros(3) if thrust is None else np.asarray(thrust, dtype=float).reshape(3)
    return MujocoState(qpos=qpos, qvel=qvel, act=act)


def pinocchio_state(mj_model, robot: MultibodyRobot, qpos, qvel) -> tuple[np.ndarray, np.ndarray]:
    """(q_pin (17,), v_pin (15,)) of a MuJoCo state of the exported model (inverse of `mujoco_state`)."""
    model = robot.model
    qpos = np.asarray(qpos, dtype=float)
    qvel = np.asarray(qvel, dtype=float)
    q = np.zeros(model.nq)
    v = np.zeros(model.nv)
    for j in range(1, model.njoints):
        joint = model.joints[j]
        mj_joint = mj_model.joint(model.names[j])
        qa, va = int(mj_joint.qposadr[0]), int(mj_joint.dofadr[0])
        kind = joint.shortname()
        iq, iv = joint.idx_q, joint.idx_v
        if kind == "JointModelFreeFlyer":
            q[iq : iq + 3] = qpos[qa : qa + 3]
            q[iq + 3 : iq + 7] = so3.quat_wxyz_to_xyzw(qpos[qa + 3 : qa + 7])
            R = pin.Quaternion(q[iq + 3 : iq + 7]).toRotationMatrix()
            v[iv : iv + 3] = R.T @ qvel[va : va + 3]
            v[iv + 3 : iv + 6] = qvel[va + 3 : va + 6]
        elif kind == "JointModelSpherical":
            q[iq : iq + 4] = so3.quat_wxyz_to_xyzw(qpos[qa : qa + 4])
            v[iv : iv + 3] = qvel[va : va + 3]
        else:
            q[iq] = qpos[qa]
            v[iv] = qvel[va]
    return q, v
