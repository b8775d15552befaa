"""URDF export of Pro-OMEGA2 (the open tree) and hopopt's reader that restores the two loop closures.

`urdf_string(params)` writes the tree of `MultibodyRobot` (the Pinocchio
model) link by link: each link frame is its Pinocchio joint frame, each
`<inertial>` the Pinocchio body inertia (mass, CoM, inertia about the CoM in
the link frame), each `<visual>` a shape of `hopopt.models.geometry`. Links
are named by `LINK_OF_JOINT` (trunk, upper_i, lower_i, foot), joints as in
Pinocchio (hip_i, distal_i revolute about local y with limits +-pi; the
effort limit of the hips is `limits.tau_max`, of the passive joints 0). The
floating base is not in the file: load it with a free flyer
(`pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer())`).

URDF has no spherical joint and no closed loops, so two things are written
differently, and documented in the file:

* the spherical knee of chain 1 is three revolute joints `knee_1_x`,
  `knee_1_y`, `knee_1_z` (R = Rx Ry Rz, all zero at the reference pose)
  through two massless links `lower_1_x`, `lower_1_y`;
* everything URDF cannot say is in one extra element, `<hopopt:closed_loop>`
  (namespace `NAMESPACE`; URDF parsers, Pinocchio's included, ignore it):

      <hopopt:closed_loop version="1">
        <hopopt:loop_closure name="knee_2_closure" type="point">   (x2: knees 2, 3)
          <hopopt:point link="upper_2" xyz="..."/>                 a point on each link, in its frame, m
          <hopopt:point link="lower_2" xyz="..."/>                 that must coincide
        </hopopt:loop_closure>
        <hopopt:actuated joint="hip_1" armature="..." effort="..."/>  (x3) kg m^2, N m
        <hopopt:reference joint="hip_1" value="..."/>               (x3) rad, the assembled reference pose
        <hopopt:spherical name="knee_1" joints="knee_1_x knee_1_y knee_1_z"/>
        <hopopt:foot link="foot"/>                                  the foot point is this link's origin
      </hopopt:closed_loop>

`load_urdf(path)` builds the Pinocchio model from the file with a free
flyer (joint "root"), sets the armature, adds operational frames at the
closure points and returns a `ClosedLoopURDF`: the two closures as
`RigidConstraintModel`s (CONTACT_3D, as `MultibodyRobot.constraint_models`),
`assemble(q_hip)` (Newton on the passive joints) and `foot_jacobian(q)`,
the constrained foot Jacobian d p_foot / d q_hip (trunk frame, m/rad) of
`eq:leg_mapping`, computed from the restored closures alone.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from hopopt.fileio import write_text_atomically
from hopopt.models.geometry import LINK_OF_JOINT, robot_geometry
from hopopt.models.multibody import MultibodyRobot
from hopopt.params import Params

__all__ = ["NAMESPACE", "urdf_string", "write_urdf", "load_urdf", "ClosedLoopURDF", "URDFError"]

NAMESPACE = "urn:hopopt:closed-loop:1"
_NS = {"hopopt": NAMESPACE}
_NEWTON_TOL = 1e-12  # m, closure residual assemble() reaches
_NEWTON_MAX_ITER = 30


class URDFError(ValueError):
    """A URDF file hopopt cannot read as a closed-loop Pro-OMEGA2 (the message names what is missing)."""


def _f(x) -> str:
    x = float(x)
    return "0" if x == 0.0 else repr(x)


def _v(values) -> str:
    return " ".join(_f(x) for x in np.asarray(values, dtype=float).ravel())


def _rpy(R) -> np.ndarray:
    return np.array(pin.rpy.matrixToRpy(np.asarray(R, dtype=float)))


def _origin(R, p) -> str:
    return f'<origin xyz="{_v(p)}" rpy="{_v(_rpy(R))}"/>'


def urdf_string(params: Params | MultibodyRobot) -> str:
    """The URDF text of the open tree plus the `<hopopt:closed_loop>` element (see the module docstring)."""
    if not isinstance(params, (Params, MultibodyRobot)):
        raise TypeError(f"params must be hopopt.params.Params or a MultibodyRobot (got {type(params).__name__})")
    robot = params if isinstance(params, MultibodyRobot) else MultibodyRobot(params)
    params = robot.params
    model = robot.model
    geometry = robot_geometry(robot)
    limits, leg = params.robot.limits, params.robot.leg
    lines: list[str] = []
    out = lines.append
    out('<?xml version="1.0" encoding="utf-8"?>')
    out("<!--")
    out(f"  Pro-OMEGA2 exported by hopopt from {params.source_path}: the open kinematic tree of")
    out("  hopopt.models.multibody (link frames = Pinocchio joint frames, identical inertias), without the")
    out("  floating base (add a free flyer when loading). The spherical knee of chain 1 is the revolute")
    out("  triple knee_1_x, knee_1_y, knee_1_z. The two loop closures (knees 2 and 3), the hip armature and the")
    out("  reference pose are in <hopopt:closed_loop> at the end, which hopopt.models.urdf.load_urdf reads back.")
    out("-->")
    out(f'<robot name="{model.name}" xmlns:hopopt="{NAMESPACE}">')
    colours: dict[tuple, str] = {}
    for shape in geometry.shapes:
        colours.setdefault(tuple(shape.rgba), f"colour_{len(colours)}")
    for rgba, name in colours.items():
        out(f'  <material name="{name}"><color rgba="{_v(rgba)}"/></material>')

    def write_link(link: str, joint_name: str | None, inertia: pin.Inertia | None):
        out(f'  <link name="{link}">')
        if inertia is not None:
            I = np.array(inertia.inertia)
            out("    <inertial>")
            out(f'      <origin xyz="{_v(inertia.lever)}" rpy="0 0 0"/>')
            out(f'      <mass value="{_f(inertia.mass)}"/>')
            out(f'      <inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" iyy="{_f(I[1, 1])}" iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/>')
            out("    </inertial>")
        if joint_name is not None:
            for shape in geometry.by_joint(joint_name):
                T = shape.placement
                if shape.kind == "cylinder":
                    element = f'<cylinder radius="{_f(shape.radius)}" length="{_f(shape.length)}"/>'
                else:
                    element = f'<sphere radius="{_f(shape.radius)}"/>'
                out(f'    <visual name="{shape.name}">{_origin(T[:3, :3], T[:3, 3])}<geometry>{element}</geometry>'
                    f'<material name="{colours[tuple(shape.rgba)]}"/></visual>')  # fmt: skip
        out("  </link>")

    def write_joint(name, parent, child, R, p, axis, effort):
        out(f'  <joint name="{name}" type="revolute">')
        out(f'    <parent link="{parent}"/><child link="{child}"/>')
        out(f"    {_origin(R, p)}")
        out(f'    <axis xyz="{_v(axis)}"/>')
        out(f'    <limit lower="{_f(-math.pi)}" upper="{_f(math.pi)}" effort="{_f(effort)}" velocity="100"/>')
        out("  </joint>")

    hip_names = ("hip_1", "hip_2", "hip_3")
    for j in range(1, model.njoints):
        name = model.names[j]
        link = LINK_OF_JOINT[name]
        write_link(link, name, model.inertias[j])
        if j == 1:
            continue
        parent = LINK_OF_JOINT[model.names[model.parents[j]]]
        M = model.jointPlacements[j]
        kind = model.joints[j].shortname()
        if kind == "JointModelRY":
            effort = limits.tau_max if name in hip_names else 0.0
            write_joint(name, parent, link, M.rotation, M.translation, (0, 1, 0), effort)
        elif kind == "JointModelSpherical":
            write_link(f"{link}_x", None, None)
            write_link(f"{link}_y", None, None)
            write_joint(f"{name}_x", parent, f"{link}_x", M.rotation, M.translation, (1, 0, 0), 0.0)
            write_joint(f"{name}_y", f"{link}_x", f"{link}_y", np.eye(3), np.zeros(3), (0, 1, 0), 0.0)
            write_joint(f"{name}_z", f"{link}_y", link, np.eye(3), np.zeros(3), (0, 0, 1), 0.0)
        else:  # pragma: no cover - the model has only these kinds below the root
            raise ValueError(f"urdf: joint {name!r} of kind {kind} has no URDF counterpart here")

    out('  <hopopt:closed_loop version="1">')
    for i in (2, 3):
        upper = model.frames[robot.frame_id(f"knee_{i}")]
        lower = model.frames[robot.frame_id(f"knee_{i}_lower")]
        out(f'    <hopopt:loop_closure name="knee_{i}_closure" type="point">')
        out(f'      <hopopt:point link="upper_{i}" xyz="{_v(upper.placement.translation)}"/>')
        out(f'      <hopopt:point link="lower_{i}" xyz="{_v(lower.placement.translation)}"/>')
        out("    </hopopt:loop_closure>")
    for name in hip_names:
        out(f'    <hopopt:actuated joint="{name}" armature="{_f(leg.motor_armature)}" effort="{_f(limits.tau_max)}"/>')
    for i, name in enumerate(hip_names):
        out(f'    <hopopt:reference joint="{name}" value="{_f(robot.hip_reference[i])}"/>')
    out('    <hopopt:spherical name="knee_1" joints="knee_1_x knee_1_y knee_1_z"/>')
    out('    <hopopt:foot link="foot"/>')
    out("  </hopopt:closed_loop>")
    out("</robot>")
    return "\n".join(lines) + "\n"


def write_urdf(path: str | Path, params: Params | MultibodyRobot) -> Path:
    """Write `urdf_string(params)` to `path` atomically; returns the path."""
    return write_text_atomically(path, urdf_string(params))


# --------------------------------------------------------------------------- #
# Reader
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class _Closure:
    name: str
    links: tuple[str, str]
    points: tuple[np.ndarray, np.ndarray]  # m, in each link's frame


class ClosedLoopURDF:
    """A Pro-OMEGA2 URDF loaded with its loop closures restored (`load_urdf`).

    model: the Pinocchio model (free flyer "root" + the URDF tree, hip
    armature set, operational frames "<closure>_1" / "<closure>_2" at the two
    points of each closure); hip_q, hip_v: q and v indices of the actuated
    hips; passive_v: the v indices of the other leg joints; q_reference: the
    assembled reference pose (base at the origin, identity attitude).
    """

    def __init__(self, model: pin.Model, closures: tuple[_Closure, ...], hips: tuple[str, ...], reference: np.ndarray, foot_link: str):
        self.model = model
        self.closures = closures
        self.hip_joint_ids = tuple(model.getJointId(n) for n in hips)
        self.hip_q = tuple(model.joints[j].idx_q for j in self.hip_joint_ids)
        self.hip_v = tuple(model.joints[j].idx_v for j in self.hip_joint_ids)
        self.passive_v = tuple(k for k in range(6, model.nv) if k not in self.hip_v)
        self._points = []
        for c in closures:
            ids = []
            for k, (link, point) in enumerate(zip(c.links, c.points)):
                parent = model.frames[model.getFrameId(link, pin.FrameType.BODY)]
                placement = parent.placement * pin.SE3(np.eye(3), point)
                ids.append(model.addFrame(pin.Frame(f"{c.name}_{k + 1}", parent.parentJoint, placement, pin.FrameType.OP_FRAME), False))
            self._points.append(tuple(ids))
        self.foot_frame = model.getFrameId(foot_link, pin.FrameType.BODY)
        self.trunk_frame = model.getFrameId("trunk", pin.FrameType.BODY)
        self._data = model.createData()
        q = pin.neutral(model)
        q[list(self.hip_q)] = reference
        self.q_reference = q
        residual = np.max(np.abs(self.closure_residual(q)))
        if residual > 1e-9:
            raise URDFError(f"the reference pose does not close the loops (residual {residual:.3e} m): not a hopopt export?")

    @property
    def constraint_models(self) -> pin.StdVec_RigidConstraintModel:
        """The closures as CONTACT_3D `RigidConstraintModel`s (LOCAL), a fresh copy per access."""
        models = pin.StdVec_RigidConstraintModel()
        for c, (a, b) in zip(self.closures, self._points):
            fa, fb = self.model.frames[a], self.model.frames[b]
            cm = pin.RigidConstraintModel(pin.ContactType.CONTACT_3D, self.model, fa.parentJoint, fa.placement,
                                          fb.parentJoint, fb.placement, pin.ReferenceFrame.LOCAL)  # fmt: skip
            cm.name = c.name
            models.append(cm)
        return models

    def closure_residual(self, q) -> np.ndarray:
        """(3 n_closures,) point coincidence errors, world frame, m."""
        pin.framesForwardKinematics(self.model, self._data, np.asarray(q, dtype=float))
        d = self._data
        return np.concatenate([d.oMf[a].translation - d.oMf[b].translation for a, b in self._points])

    def _closure_jacobian(self) -> np.ndarray:
        rows = []
        for a, b in self._points:
            Ja = pin.getFrameJacobian(self.model, self._data, a, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            Jb = pin.getFrameJacobian(self.model, self._data, b, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            rows.append(Ja - Jb)
        return np.vstack(rows)

    def _kinematics(self, q) -> None:
        pin.computeJointJacobians(self.model, self._data, q)
        pin.updateFramePlacements(self.model, self._data)

    def assemble(self, q_hip, steps: int = 4) -> np.ndarray:
        """Closed-loop q (nq,) with the hips at q_hip (3,) rad, base at the origin: Newton on the passive joints.

        Continuation from the reference pose in `steps` equal hip increments;
        raises ValueError when Newton fails (a pose outside the workspace).
        """
        target = np.asarray(q_hip, dtype=float).reshape(3)
        q = self.q_reference.copy()
        start = q[list(self.hip_q)].copy()
        passive = list(self.passive_v)
        for s in range(1, steps + 1):
            q[list(self.hip_q)] = start + (target - start) * s / steps
            for _ in range(_NEWTON_MAX_ITER):
                self._kinematics(q)
                d = self._data
                r = np.concatenate([d.oMf[a].translation - d.oMf[b].translation for a, b in self._points])
                if np.max(np.abs(r)) < _NEWTON_TOL:
                    break
                J = self._closure_jacobian()[:, passive]
                dv = np.zeros(self.model.nv)
                dv[passive] = -np.linalg.lstsq(J, r, rcond=None)[0]
                q = pin.integrate(self.model, q, dv)
            else:
                raise ValueError(f"assemble: the loops do not close at q_hip = {np.array2string(target, precision=4)} rad")
        return q

    def foot_position(self, q) -> np.ndarray:
        """p_foot (3,) m, the foot point in the trunk frame."""
        pin.framesForwardKinematics(self.model, self._data, np.asarray(q, dtype=float))
        return self._data.oMf[self.trunk_frame].actInv(self._data.oMf[self.foot_frame].translation)

    def foot_jacobian(self, q) -> np.ndarray:
        """(3, 3) d p_foot / d q_hip, trunk frame, m/rad, trunk fixed, passive rates from the closures (`eq:leg_mapping`)."""
        self._kinematics(np.asarray(q, dtype=float))
        J_c = self._closure_jacobian()
        hips, passive = list(self.hip_v), list(self.passive_v)
        S = -np.linalg.lstsq(J_c[:, passive], J_c[:, hips], rcond=None)[0]
        J_foot = pin.getFrameJacobian(self.model, self._data, self.foot_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        J = J_foot[:, hips] + J_foot[:, passive] @ S
        return self._data.oMf[self.trunk_frame].rotation.T @ J


def _floats(text: str | None, n: int, what: str) -> np.ndarray:
    try:
        values = np.array([float(x) for x in (text or "").split()])
    except ValueError:
        raise URDFError(f"{what}: not a list of numbers ({text!r})") from None
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise URDFError(f"{what}: expected {n} finite numbers (got {text!r})")
    return values


def load_urdf(path: str | Path) -> ClosedLoopURDF:
    """Read a URDF written by `write_urdf`: Pinocchio model with a free flyer, closures, armature restored.

    Raises FileNotFoundError for a missing file and `URDFError` (a
    ValueError) naming the missing or malformed `<hopopt:...>` element.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise URDFError(f"{path}: not valid XML ({err})") from None
    extra = root.find("hopopt:closed_loop", _NS)
    if extra is None:
        raise URDFError(f"{path}: no <hopopt:closed_loop> element (namespace {NAMESPACE}); the loop closures are unknown")
    closures = []
    for element in extra.findall("hopopt:loop_closure", _NS):
        points = element.findall("hopopt:point", _NS)
        name = element.get("name", "")
        if len(points) != 2 or element.get("type") != "point":
            raise URDFError(f"{path}: loop_closure {name!r} must be type=\"point\" with two <hopopt:point> children")
        closures.append(_Closure(
            name=name,
            links=(points[0].get("link", ""), points[1].get("link", "")),
            points=tuple(_floats(p.get("xyz"), 3, f"loop_closure {name!r} point xyz") for p in points),
        ))  # fmt: skip
    if len(closures) != 2:
        raise URDFError(f"{path}: expected 2 loop closures, found {len(closures)}")
    actuated = extra.findall("hopopt:actuated", _NS)
    references = {e.get("joint"): e.get("value") for e in extra.findall("hopopt:reference", _NS)}
    hips = tuple(e.get("joint", "") for e in actuated)
    if len(hips) != 3 or set(references) != set(hips):
        raise URDFError(f"{path}: expected 3 <hopopt:actuated> joints with a <hopopt:reference> each (got {hips}, {sorted(references)})")
    foot = extra.find("hopopt:foot", _NS)
    if foot is None:
        raise URDFError(f"{path}: no <hopopt:foot link=...> element")
    model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer(), "root")
    for element in actuated:
        name = element.get("joint")
        if not model.existJointName(name):
            raise URDFError(f"{path}: actuated joint {name!r} is not in the tree")
        model.armature[model.joints[model.getJointId(name)].idx_v] = _floats(element.get("armature"), 1, f"armature of {name}")[0]
    for c in closures:
        for link in c.links:
            if not model.existFrame(link, pin.FrameType.BODY):
                raise URDFError(f"{path}: loop closure {c.name!r} names link {link!r}, which the tree does not have")
    reference = np.array([_floats(references[h], 1, f"reference of {h}")[0] for h in hips])
    return ClosedLoopURDF(model, tuple(closures), hips, reference, foot.get("link", "foot"))
