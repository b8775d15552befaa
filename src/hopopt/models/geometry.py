"""Visual shapes of Pro-OMEGA2 (hub, Y arms, rotors, hip motors, links, knees, foot): one description of its look.

Shared by the replay viewer (`hopopt.viz`), the MJCF writer
(`hopopt.models.mjcf`) and the URDF writer (`hopopt.models.urdf`), so the
robot looks the same everywhere. The shapes are collision-free (visual only)
cylinders and spheres, each rigidly attached to one body of the Pinocchio
model (`hopopt.models.multibody.MultibodyRobot`), named by that body's joint.

Bodies (Pinocchio joint -> link name used by the exporters, `LINK_OF_JOINT`):
root -> trunk, hip_i -> upper_i, knee_1 -> lower_1, distal_1 -> foot,
distal_2 -> lower_2, distal_3 -> lower_3.

Dimensions (m; from `Params` where the parameter set has them, otherwise a
documented constant):

* hub: vertical cylinder of radius `leg.hip_radius` (the hip motors sit on its
  rim) from `leg.hip_height - HIP_MOTOR_RADIUS` up to the rotor plane
  `rotors.height`;
* Y arms: cylinders of radius `ARM_RADIUS` from the hub axis at the rotor
  plane to each rotor position `rotors.positions`;
* rotors: a motor pod (`MOTOR_RADIUS`, `MOTOR_LENGTH`) at each rotor position
  and a translucent propeller disc of radius `rotor_disc_radius(params)` =
  min(`PROPELLER_RADIUS` (a 7-inch propeller), 0.45 x the distance between
  neighbouring rotors) and thickness `DISC_THICKNESS`, `DISC_LIFT` above the
  rotor point; blue when the rotor spins counter-clockwise seen from above
  (`rotors.spin_directions` = +1), orange otherwise;
* hip motors: cylinders of radius `HIP_MOTOR_RADIUS`, length
  `HIP_MOTOR_LENGTH` along each hip axis t_i, centred on the hip h_i;
* links: cylinders of radius `LINK_RADIUS` (the mass model's rod radius),
  upper link i from the hip to its knee (length `leg.upper_length`), lower
  link i from its knee to the foot point (`leg.lower_length`); tinted per
  chain (1 red, 2 green, 3 blue) so a chain can be followed by eye;
* knees: spheres of radius `KNEE_RADIUS` on the upper-link tips;
* foot: sphere of radius `FOOT_RADIUS` (the mass model's) at the foot point.

Each shape's `placement` (4, 4) maps the shape frame to its body's joint
frame; a cylinder's axis is its local z, centred on the shape frame origin
(the coal / MJCF / URDF convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hopopt.models.multibody import FOOT_RADIUS, LINK_RADIUS, MultibodyRobot
from hopopt.params import Params

__all__ = [
    "VisualShape",
    "RobotGeometry",
    "robot_geometry",
    "rotor_disc_radius",
    "LINK_OF_JOINT",
    "ARM_RADIUS",
    "PROPELLER_RADIUS",
    "DISC_THICKNESS",
    "DISC_LIFT",
    "MOTOR_RADIUS",
    "MOTOR_LENGTH",
    "HIP_MOTOR_RADIUS",
    "HIP_MOTOR_LENGTH",
    "KNEE_RADIUS",
]

ARM_RADIUS = 0.008  # m, carbon tube of the Y arms (assumed)
PROPELLER_RADIUS = 0.0889  # m, a 7-inch propeller (assumed; shrunk when the rotors are closer)
DISC_THICKNESS = 0.004  # m, drawn thickness of the propeller disc
DISC_LIFT = 0.025  # m, propeller plane above the rotor point (the motor's height)
MOTOR_RADIUS = 0.014  # m, rotor motor pod (assumed)
MOTOR_LENGTH = 0.025  # m
HIP_MOTOR_RADIUS = 0.022  # m, hip motor can along the hip axis (assumed)
HIP_MOTOR_LENGTH = 0.032  # m
KNEE_RADIUS = 1.6 * LINK_RADIUS  # m, knee ball drawn on the upper-link tip

LINK_OF_JOINT = {
    "root": "trunk",
    "hip_1": "upper_1",
    "hip_2": "upper_2",
    "hip_3": "upper_3",
    "knee_1": "lower_1",
    "distal_1": "foot",
    "distal_2": "lower_2",
    "distal_3": "lower_3",
}

_CHAIN_RGBA = ((0.80, 0.25, 0.22, 1.0), (0.22, 0.62, 0.30, 1.0), (0.22, 0.40, 0.80, 1.0))
_TRUNK_RGBA = (0.30, 0.31, 0.34, 1.0)
_ARM_RGBA = (0.12, 0.12, 0.13, 1.0)
_MOTOR_RGBA = (0.55, 0.56, 0.60, 1.0)
_FOOT_RGBA = (0.08, 0.08, 0.08, 1.0)
_CCW_RGBA = (0.30, 0.55, 0.95, 0.45)
_CW_RGBA = (0.95, 0.60, 0.20, 0.45)


@dataclass(frozen=True)
class VisualShape:
    """One visual shape, rigidly attached to a body of the Pinocchio model.

    name: unique shape name; joint: the Pinocchio joint name of the body
    ("root", "hip_1", ...; `LINK_OF_JOINT` gives the link name); kind:
    "cylinder" or "sphere"; radius, length: m (length 0 for spheres; a
    cylinder's axis is its local z, centred); placement (4, 4): shape frame in
    the joint frame (homogeneous, m); rgba: colour and opacity in [0, 1];
    role: "hub", "arm", "motor", "rotor", "hip_motor", "upper", "lower",
    "knee", "foot" (for legends and per-role styling).
    """

    name: str
    joint: str
    kind: str
    radius: float
    length: float
    placement: np.ndarray
    rgba: tuple[float, float, float, float]
    role: str

    @property
    def link(self) -> str:
        """The exporters' link name of the body the shape is on."""
        return LINK_OF_JOINT[self.joint]


@dataclass(frozen=True)
class RobotGeometry:
    """All visual shapes of the robot; `pinocchio_geometry_model(model)` turns them into a `pin.GeometryModel`."""

    shapes: tuple[VisualShape, ...]

    def by_joint(self, joint: str) -> tuple[VisualShape, ...]:
        """The shapes attached to the body of Pinocchio joint `joint`."""
        return tuple(s for s in self.shapes if s.joint == joint)

    def pinocchio_geometry_model(self, model):
        """A `pinocchio.GeometryModel` of coal cylinders and spheres on `model`'s joints (same names)."""
        import coal
        import pinocchio as pin

        geometry_model = pin.GeometryModel()
        for shape in self.shapes:
            if not model.existJointName(shape.joint):
                raise ValueError(f"geometry: shape {shape.name!r} is on joint {shape.joint!r}, which the model does not have")
            joint_id = model.getJointId(shape.joint)
            if shape.kind == "cylinder":
                collision_geometry = coal.Cylinder(shape.radius, shape.length)
            else:
                collision_geometry = coal.Sphere(shape.radius)
            placement = pin.SE3(shape.placement[:3, :3].copy(), shape.placement[:3, 3].copy())
            obj = pin.GeometryObject(shape.name, joint_id, placement, collision_geometry)
            obj.meshColor = np.array(shape.rgba, dtype=float)
            geometry_model.addGeometryObject(obj)
        return geometry_model


def rotor_disc_radius(params: Params) -> float:
    """Propeller disc radius (m): min(PROPELLER_RADIUS, 0.45 x the smallest distance between two rotors)."""
    positions = np.asarray(params.robot.rotors.positions)
    gaps = [float(np.linalg.norm(positions[i] - positions[j])) for i in range(3) for j in range(i + 1, 3)]
    return min(PROPELLER_RADIUS, 0.45 * min(gaps))


def _frame_along(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(4, 4) frame centred between start and end with local z along end - start."""
    axis = np.asarray(end, float) - np.asarray(start, float)
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = 0.5 * (np.asarray(start, float) + np.asarray(end, float))
    return T


def _at(point) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = point
    return T


def _readonly(T: np.ndarray) -> np.ndarray:
    T = np.array(T, dtype=float)
    T.setflags(write=False)
    return T


def robot_geometry(robot: MultibodyRobot | Params) -> RobotGeometry:
    """The visual shapes of the robot (see the module docstring for every dimension).

    robot: a `MultibodyRobot` (its joint frames place the links) or `Params`
    (a `MultibodyRobot` is built from them).
    """
    if isinstance(robot, Params):
        robot = MultibodyRobot(robot)
    if not isinstance(robot, MultibodyRobot):
        raise TypeError(f"robot must be a MultibodyRobot or Params (got {type(robot).__name__})")
    params = robot.params
    leg, rotors = params.robot.leg, params.robot.rotors
    model = robot.model
    shapes: list[VisualShape] = []

    def add(name, joint, kind, radius, length, placement, rgba, role):
        shapes.append(VisualShape(name, joint, kind, float(radius), float(length), _readonly(placement), tuple(rgba), role))

    # Trunk: hub, Y arms, rotor pods and discs, hip motor cans (all on the free-flyer body).
    z_bottom = min(leg.hip_height - HIP_MOTOR_RADIUS, rotors.height)
    z_top = max(leg.hip_height + HIP_MOTOR_RADIUS, rotors.height)
    add("hub", "root", "cylinder", leg.hip_radius, z_top - z_bottom, _at([0.0, 0.0, 0.5 * (z_bottom + z_top)]), _TRUNK_RGBA, "hub")
    disc = rotor_disc_radius(params)
    for i, r in enumerate(np.asarray(rotors.positions)):
        add(f"arm_{i + 1}", "root", "cylinder", ARM_RADIUS, float(np.linalg.norm(r[:2])), _frame_along([0.0, 0.0, r[2]], r), _ARM_RGBA, "arm")
        add(f"motor_{i + 1}", "root", "cylinder", MOTOR_RADIUS, MOTOR_LENGTH, _at(r + [0.0, 0.0, 0.5 * MOTOR_LENGTH]), _MOTOR_RGBA, "motor")
        rgba = _CCW_RGBA if rotors.spin_directions[i] > 0 else _CW_RGBA
        add(f"rotor_{i + 1}", "root", "cylinder", disc, DISC_THICKNESS, _at(r + [0.0, 0.0, DISC_LIFT]), rgba, "rotor")
    frames = robot.leg.frames
    for i in range(3):
        h, t = frames.hips[i], frames.axes[i]
        add(f"hip_motor_{i + 1}", "root", "cylinder", HIP_MOTOR_RADIUS, HIP_MOTOR_LENGTH,
            _frame_along(h - 0.5 * HIP_MOTOR_LENGTH * t, h + 0.5 * HIP_MOTOR_LENGTH * t), _MOTOR_RGBA, "hip_motor")  # fmt: skip

    # Links: upper link i from its hip joint frame origin along x to the knee.
    e_x = np.array([1.0, 0.0, 0.0])
    for i in range(3):
        knee = leg.upper_length * e_x
        add(f"upper_{i + 1}", f"hip_{i + 1}", "cylinder", LINK_RADIUS, leg.upper_length,
            _frame_along(np.zeros(3), knee), _CHAIN_RGBA[i], "upper")  # fmt: skip
        add(f"knee_{i + 1}", f"hip_{i + 1}", "sphere", KNEE_RADIUS, 0.0, _at(knee), _CHAIN_RGBA[i], "knee")
    # Lower link 1 lies along x of the knee-1 frame; lower links 2, 3 run from the
    # foot point (their distal joint frame origin) to their knee end.
    add("lower_1", "knee_1", "cylinder", LINK_RADIUS, leg.lower_length,
        _frame_along(np.zeros(3), leg.lower_length * e_x), _CHAIN_RGBA[0], "lower")  # fmt: skip
    for i in (1, 2):
        knee_end = np.array(model.frames[robot.frame_id(f"knee_{i + 1}_lower")].placement.translation)
        add(f"lower_{i + 1}", f"distal_{i + 1}", "cylinder", LINK_RADIUS, float(np.linalg.norm(knee_end)),
            _frame_along(np.zeros(3), knee_end), _CHAIN_RGBA[i], "lower")  # fmt: skip
    add("foot", "distal_1", "sphere", FOOT_RADIUS, 0.0, np.eye(4), _FOOT_RGBA, "foot")
    return RobotGeometry(shapes=tuple(shapes))

