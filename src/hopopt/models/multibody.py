"""Pinocchio model of the whole Pro-OMEGA2: free-flyer trunk, three RSR chains, two loop closures.

The numeric ground truth for the leg's mass and closed-loop kinematics (README, "Layout"); the CasADi 3-RSR kinematics (`Leg3RSR`, `eq:leg_mapping`)
must agree with it, and the SRB inertia of `eq:srb_rot` is measured on it
(`CentroidalInertiaReport`).

Kinematic tree (body frame B of the trunk at the whole-robot CoM of the
reference pose; chain i has hip h_i, radial u_i, hip axis t_i from
`chain_frames`, and R_i = [u_i, t_i, e_z]):

    root (free flyer, trunk: hub + rigid rotors)
      hip_1 (revolute about t_1) -> upper_1 -> knee_1 (spherical) -> lower_1
            -> distal_1 (revolute) -> foot -> distal_2 (revolute) -> lower_2
                                         -> distal_3 (revolute) -> lower_3
      hip_2 (revolute about t_2) -> upper_2
      hip_3 (revolute about t_3) -> upper_3

15 tree DoF (6 trunk + 3 hips + 3 knee 1 + 3 distal). The loops are cut at the
spherical knees 2 and 3, each closed by a 3D point coincidence (a spherical
joint *is* a point coincidence) between the upper-link tip and the lower-link
knee end: 15 - 6 = 9 = 6 trunk + 3 leg DoF.

Joint conventions:

* Hip i: joint frame SE3(R_i, h_i) on the trunk, `JointModelRY` (local y = t_i).
  The Pinocchio angle *is* the paper's q_i: k_i(q_i) = h_i + L_upper (cos q_i u_i - sin q_i e_z).
* Distal revolute axes (a choice; the paper only says they "meet at a common
  point"): axis i passes through the foot point and, at the reference pose,
  is horizontal and parallel to the hip axis t_i; it is fixed in the foot
  link, w_i = R_foot t_i. Each lower link is then perpendicular to its distal
  axis for every pose ((k_i - p) . w_i = 0: the link turns about w_i in the
  plane normal to it), which is 3 orientation conditions on the foot link
  besides the 3 sphere conditions ||p - k_i|| = L_lower on the foot point. The
  foot position is therefore exactly `Leg3RSR.fk(q)`, the mechanism has
  mobility 3 (checked: loop-closure Jacobian of rank 6 with a 3-dimensional
  leg null space), and the foot link orientation R_foot changes with the foot
  position (it is solved for in `assemble`).
* Reference configuration `q_reference`: foot straight below the CoM at l0
  (the extended flight pose), all passive joints at zero (spherical knee at
  the identity): the joint placements are built so that this pose is the
  assembled one, with the foot frame aligned with B.

Mass model (documented choices):

* Upper and lower links are uniform solid cylinders of radius
  `LINK_RADIUS` (slender rods, m L^2 / 12 across, plus a small m r^2 / 2 about
  the axis so that no mass matrix block is singular); the foot is a solid
  sphere of radius `FOOT_RADIUS` carrying `foot_mass` at the foot point.
* The trunk (mass m - leg_mass: hub, electronics and the rigid rotors) has its
  own CoM placed so that the whole-robot CoM at the reference pose is the
  origin of B, and its rotational inertia about its CoM chosen such that the
  whole-robot centroidal inertia at the reference pose equals
  `params.robot.inertia` exactly: I_trunk = I_params - I_leg(ref, about 0) -
  m_trunk (|c_T|^2 I - c_T c_T^T). A parameter set for which this is not a
  physical inertia (not positive definite or breaking the triangle
  inequality) is rejected with a ValueError.
* The hip motors' reflected rotor inertia `motor_armature` goes into
  `model.armature` at the three hip velocity indices (Pinocchio adds it to the
  mass-matrix diagonal; the rotor's reaction on the trunk is neglected, which
  leaves the free-floating momentum balance exact because the trunk rows of
  the mass matrix are untouched).

Pinocchio conventions at this boundary. Joints are numbered depth first
(root 1, hip_1 2, knee_1 3, distal_1..3 4..6, hip_2 7, hip_3 8): Pinocchio's
CRBA and constraint Cholesky need every subtree on a contiguous index range
(breadth-first numbering gives a silently wrong mass matrix). Hence
q = [base (x, y, z, qx, qy, qz, qw), q_1, knee-1 quaternion (qx, qy, qz, qw),
distal 1..3, q_2, q_3] (nq = 17) and v = [base linear and angular velocity in
the trunk frame (LOCAL), q_1 rate, knee-1 angular velocity (knee frame),
distal rates, q_2 rate, q_3 rate] (nv = 15); use `layout` rather than numbers.
Gravity is the model's (0, 0, -g). Constraint dynamics: see
`MultibodyRobot.constraint_models`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hopopt.checks import finite_vector
from hopopt.models.leg3rsr import Leg3RSR, WorkspaceError, chain_frames
from hopopt.params import Params

__all__ = [
    "MultibodyRobot",
    "ConfigurationLayout",
    "ManifoldProjection",
    "CentroidalInertiaReport",
    "LINK_RADIUS",
    "FOOT_RADIUS",
    "PEAK_STANCE_COMPRESSION",
]

LINK_RADIUS = 0.006  # m, radius of the cylinder standing in for each carbon link (assumed)
FOOT_RADIUS = 0.015  # m, radius of the solid sphere standing in for the foot (assumed)
PEAK_STANCE_COMPRESSION = 0.0673  # m, Sec. IV: peak stance compression relative to l0

_ASSEMBLY_TOL = 1e-12  # m, loop-closure residual that assemble() must reach
_ASSEMBLY_MAX_ITER = 20
# Condition number of the passive-joint block of the loop-closure Jacobian
# beyond which the pose is treated as a constraint singularity.
_SINGULAR_COND = 1e10


# --------------------------------------------------------------------------- #
# Result and layout dataclasses
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class ConfigurationLayout:
    """Where each coordinate lives in Pinocchio's q (nq = 17) and v (nv = 15).

    Index tuples are into q or v; `*_joint_ids` are Pinocchio joint indices.
    The base quaternion is q[3:7] = (qx, qy, qz, qw) (Pinocchio order), the base
    twist v[0:6] = (linear, angular) in the trunk frame.
    """

    nq: int
    nv: int
    base_position_q: tuple[int, ...]  # q indices of the base position, m, world frame
    base_quaternion_q: tuple[int, ...]  # q indices of (qx, qy, qz, qw), trunk to world
    base_v: tuple[int, ...]  # v indices of the trunk twist (LOCAL: linear, angular)
    hip_joint_ids: tuple[int, int, int]
    hip_q: tuple[int, int, int]  # rad, the paper's q_1, q_2, q_3
    hip_v: tuple[int, int, int]
    knee_joint_id: int  # the spherical knee of chain 1
    knee_quaternion_q: tuple[int, ...]
    knee_v: tuple[int, ...]
    distal_joint_ids: tuple[int, int, int]
    distal_q: tuple[int, int, int]
    distal_v: tuple[int, int, int]
    leg_v: tuple[int, ...]  # the 9 leg velocity indices (hips + passive)
    passive_v: tuple[int, ...]  # the 6 passive velocity indices (knee 1 + distal)


@dataclass(frozen=True)
class ManifoldProjection:
    """A configuration (and velocity) projected onto the loop-closure manifold.

    q (nq,), v (nv,) or None; residual: largest knee-coincidence error after
    the projection, m; velocity_residual: largest relative knee velocity, m/s
    (0 when no velocity was given); iterations: Newton steps taken.
    """

    q: np.ndarray
    v: np.ndarray | None
    residual: float
    velocity_residual: float
    iterations: int


@dataclass(frozen=True)
class CentroidalInertiaReport:
    """Whole-robot centroidal inertia at the flight and the compressed stance pose.

    Inertias (3, 3) kg m^2 about the whole-robot CoM, trunk frame B; CoM
    offsets (3,) m from the origin of B, in B; principal moments (3,) kg m^2,
    ascending; relative_variation (3,) = (stance - flight) / flight of each
    principal moment (same ordering); compression: stance leg shortening, m.
    """

    compression: float
    foot_flight: np.ndarray
    foot_stance: np.ndarray
    inertia_flight: np.ndarray
    inertia_stance: np.ndarray
    com_offset_flight: np.ndarray
    com_offset_stance: np.ndarray
    principal_flight: np.ndarray
    principal_stance: np.ndarray
    relative_variation: np.ndarray

    @property
    def max_relative_variation(self) -> float:
        """Largest |relative variation| of a principal moment, -."""
        return float(np.max(np.abs(self.relative_variation)))

    def summary(self) -> str:
        """Human-readable table of the numbers."""
        rows = [
            f"compression {self.compression * 1e3:.1f} mm "
            f"(foot z {self.foot_flight[2]:.4f} -> {self.foot_stance[2]:.4f} m)",
            "principal moments [kg m^2]  flight: "
            + np.array2string(self.principal_flight, precision=6)
            + "  stance: "
            + np.array2string(self.principal_stance, precision=6),
            "relative variation [%]: " + np.array2string(100 * self.relative_variation, precision=3),
            "CoM offset in B [mm]  flight: "
            + np.array2string(1e3 * self.com_offset_flight, precision=3)
            + "  stance: "
            + np.array2string(1e3 * self.com_offset_stance, precision=3),
        ]
        return "\n".join(rows)


# --------------------------------------------------------------------------- #
# Geometry helpers
# --------------------------------------------------------------------------- #


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rod_inertia(mass: float, start: np.ndarray, end: np.ndarray, radius: float) -> pin.Inertia:
    """Uniform solid cylinder from `start` to `end` (joint frame), as a Pinocchio spatial inertia."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    d = axis / length
    transverse = mass * (3 * radius**2 + length**2) / 12
    axial = mass * radius**2 / 2
    rotational = transverse * (np.eye(3) - np.outer(d, d)) + axial * np.outer(d, d)
    return pin.Inertia(mass, 0.5 * (start + end), rotational)


def _shift_to_point(mass: float, com: np.ndarray, inertia_com: np.ndarray) -> np.ndarray:
    """Parallel-axis theorem: rotational inertia about the origin of the frame of `com`."""
    return inertia_com + mass * (float(com @ com) * np.eye(3) - np.outer(com, com))


def _check_rotation(name: str, value) -> np.ndarray:
    R = np.asarray(value, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"{name} must be a finite (3, 3) rotation matrix (got shape {R.shape})")
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-9 or np.linalg.det(R) < 0:
        raise ValueError(f"{name} must be a rotation matrix (orthonormal, det +1)")
    return R


# --------------------------------------------------------------------------- #
# The model
# --------------------------------------------------------------------------- #


class MultibodyRobot:
    """Pinocchio model of Pro-OMEGA2 with the two 3-RSR loop closures.

    Built once from `Params`; immutable afterwards (attributes cannot be
    rebound; `model` is shared and must not be mutated: copy it with
    `pinocchio.Model(robot.model)` to change it). Every consumer creates its
    own workspaces: `create_data()`, `constraint_models` (a fresh copy on each
    access) and `create_constraint_datas(models)`. The convenience methods
    below use a private scratch `Data` (not thread safe).

    Frames (operational, names): "trunk" (B), "rotor_1..3" (at
    `params.robot.rotors.positions`), "hip_1..3" (hip joint frames, y = t_i),
    "knee_1..3" (knee centres on the upper links), "knee_1..3_lower" (the
    knee ends of the lower links), "foot" (foot point, foot link orientation,
    aligned with B at the reference pose).
    """

    def __init__(self, params: Params):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        robot = params.robot
        geometry = robot.leg
        self.params: Params = params
        self.leg: Leg3RSR = Leg3RSR(params)
        self.mass: float = robot.mass
        self.leg_mass: float = robot.leg_mass
        self.trunk_mass: float = robot.mass - robot.leg_mass
        frames = chain_frames(geometry)
        L_u, L_l = geometry.upper_length, geometry.lower_length
        e_x = np.array([1.0, 0.0, 0.0])
        e_z = np.array([0.0, 0.0, 1.0])

        # Reference pose: foot straight below at l0, all chains identical.
        p_ref = np.array([0.0, 0.0, -robot.l0])
        q_hip_ref = self.leg.ik(p_ref)
        knees_ref = self.leg.knees(q_hip_ref)
        chain_R = [np.column_stack([frames.radial[i], frames.axes[i], e_z]) for i in range(3)]
        # Knee vector seen from the foot, in distal frame i at the reference: (a, 0, c).
        knee_in_distal = [chain_R[i].T @ (knees_ref[i] - p_ref) for i in range(3)]

        model = pin.Model()
        model.name = "pro_omega2"
        model.gravity = pin.Motion(np.array([0.0, 0.0, -robot.gravity]), np.zeros(3))
        root = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
        # Placeholder trunk inertia; replaced once the leg's inertia is known.
        model.appendBodyToJoint(root, pin.Inertia(self.trunk_mass, np.zeros(3), np.eye(3) * 1e-3), pin.SE3.Identity())

        # Joints are added depth first (hip 1 and its whole subtree, then hips 2
        # and 3): Pinocchio's CRBA and constraint Cholesky assume each joint's
        # subtree occupies a contiguous index range, and silently return a
        # wrong mass matrix otherwise.
        def add_hip(i):
            hip = model.addJoint(root, pin.JointModelRY(), pin.SE3(chain_R[i], frames.hips[i]), f"hip_{i + 1}")
            model.appendBodyToJoint(
                hip, _rod_inertia(geometry.upper_link_mass, np.zeros(3), L_u * e_x, LINK_RADIUS), pin.SE3.Identity()
            )
            return hip

        hip_ids = [add_hip(0)]
        # Knee 1: frame x along knee -> foot at the reference, y = t_1.
        d1 = (p_ref - knees_ref[0]) / L_l
        lower1_ref_R = np.column_stack([d1, frames.axes[0], np.cross(d1, frames.axes[0])])
        upper1_ref_R = chain_R[0] @ _rot_y(q_hip_ref[0])
        knee_placement = pin.SE3(upper1_ref_R.T @ lower1_ref_R, L_u * e_x)
        knee = model.addJoint(hip_ids[0], pin.JointModelSpherical(), knee_placement, "knee_1")
        model.appendBodyToJoint(
            knee, _rod_inertia(geometry.lower_link_mass, np.zeros(3), L_l * e_x, LINK_RADIUS), pin.SE3.Identity()
        )
        lower1_ref = pin.SE3(lower1_ref_R, knees_ref[0])
        distal1_placement = lower1_ref.inverse() * pin.SE3(chain_R[0], p_ref)
        distal_ids = [model.addJoint(knee, pin.JointModelRY(), distal1_placement, "distal_1")]
        sphere = 2.0 / 5.0 * geometry.foot_mass * FOOT_RADIUS**2
        model.appendBodyToJoint(
            distal_ids[0], pin.Inertia(geometry.foot_mass, np.zeros(3), sphere * np.eye(3)), pin.SE3.Identity()
        )
        for i in (1, 2):
            distal = model.addJoint(
                distal_ids[0], pin.JointModelRY(), pin.SE3(chain_R[0].T @ chain_R[i], np.zeros(3)), f"distal_{i + 1}"
            )
            model.appendBodyToJoint(
                distal,
                _rod_inertia(geometry.lower_link_mass, np.zeros(3), knee_in_distal[i], LINK_RADIUS),
                pin.SE3.Identity(),
            )
            distal_ids.append(distal)
        hip_ids += [add_hip(1), add_hip(2)]

        for hip in hip_ids:
            model.armature[model.joints[hip].idx_v] = geometry.motor_armature

        # Operational frames.
        def add_frame(name, joint, placement):
            return model.addFrame(pin.Frame(name, joint, placement, pin.FrameType.OP_FRAME), False)

        add_frame("trunk", root, pin.SE3.Identity())
        for i, r in enumerate(robot.rotors.positions):
            add_frame(f"rotor_{i + 1}", root, pin.SE3(np.eye(3), np.array(r)))
        for i, hip in enumerate(hip_ids):
            add_frame(f"hip_{i + 1}", hip, pin.SE3.Identity())
            add_frame(f"knee_{i + 1}", hip, pin.SE3(np.eye(3), L_u * e_x))
        add_frame("knee_1_lower", knee, pin.SE3.Identity())
        for i in (1, 2):
            add_frame(f"knee_{i + 1}_lower", distal_ids[i], pin.SE3(np.eye(3), knee_in_distal[i]))
        add_frame("foot", distal_ids[0], pin.SE3(chain_R[0].T, np.zeros(3)))

        # Reference configuration (assembled by construction).
        q_ref = pin.neutral(model)
        for i, hip in enumerate(hip_ids):
            q_ref[model.joints[hip].idx_q] = q_hip_ref[i]

        # Trunk inertia: whole-robot CoM at 0 and centroidal inertia = params at q_ref.
        data = model.createData()
        pin.forwardKinematics(model, data, q_ref)
        leg_total = pin.Inertia.Zero()
        for j in range(2, model.njoints):
            leg_total += data.oMi[j].act(model.inertias[j])
        m_leg, c_leg = leg_total.mass, np.array(leg_total.lever)
        if abs(m_leg - robot.leg_mass) > 1e-12 * robot.leg_mass:
            raise ValueError(f"leg bodies sum to {m_leg} kg, not robot.leg_mass = {robot.leg_mass} kg")
        c_trunk = -m_leg * c_leg / self.trunk_mass
        I_leg_origin = _shift_to_point(m_leg, c_leg, np.array(leg_total.inertia))
        I_trunk = np.array(robot.inertia) - I_leg_origin - (
            _shift_to_point(self.trunk_mass, c_trunk, np.zeros((3, 3)))
        )
        I_trunk = 0.5 * (I_trunk + I_trunk.T)
        eig = np.linalg.eigvalsh(I_trunk)
        if eig[0] <= 0 or eig[0] + eig[1] < eig[2] * (1 - 1e-12):
            raise ValueError(
                f"robot.inertia: no physical trunk inertia reproduces it with this leg; the trunk's "
                f"principal moments would be {eig} kg m^2 (must be positive and obey I1 + I2 >= I3)"
            )
        model.inertias[root] = pin.Inertia(self.trunk_mass, c_trunk, I_trunk)
        self.trunk_com: np.ndarray = c_trunk  # m, in B
        self.trunk_inertia: np.ndarray = I_trunk  # kg m^2, about the trunk's own CoM, in B
        for array in (self.trunk_com, self.trunk_inertia):
            array.setflags(write=False)

        self.model: pin.Model = model
        self.q_reference: np.ndarray = q_ref
        self.q_reference.setflags(write=False)
        self.hip_reference: np.ndarray = np.array(q_hip_ref)
        self.hip_reference.setflags(write=False)

        # Layout.
        def q_idx(j):
            jm = model.joints[j]
            return tuple(range(jm.idx_q, jm.idx_q + jm.nq))

        def v_idx(j):
            jm = model.joints[j]
            return tuple(range(jm.idx_v, jm.idx_v + jm.nv))

        hip_v = tuple(model.joints[j].idx_v for j in hip_ids)
        distal_v = tuple(model.joints[j].idx_v for j in distal_ids)
        self.layout = ConfigurationLayout(
            nq=model.nq,
            nv=model.nv,
            base_position_q=q_idx(root)[:3],
            base_quaternion_q=q_idx(root)[3:],
            base_v=v_idx(root),
            hip_joint_ids=tuple(hip_ids),
            hip_q=tuple(model.joints[j].idx_q for j in hip_ids),
            hip_v=hip_v,
            knee_joint_id=knee,
            knee_quaternion_q=q_idx(knee),
            knee_v=v_idx(knee),
            distal_joint_ids=tuple(distal_ids),
            distal_q=tuple(model.joints[j].idx_q for j in distal_ids),
            distal_v=distal_v,
            leg_v=tuple(range(6, model.nv)),
            passive_v=v_idx(knee) + distal_v,
        )

        # Loop closures: knee centre on upper link i (joint 1) = knee end of lower link i (joint 2).
        self._closure_specs = tuple(
            (hip_ids[i], pin.SE3(np.eye(3), L_u * e_x), distal_ids[i], pin.SE3(np.eye(3), knee_in_distal[i]))
            for i in (1, 2)
        )
        self._frame_ids = {frame.name: k for k, frame in enumerate(model.frames)}
        self._knee_frames = tuple(
            (self._frame_ids[f"knee_{i}"], self._frame_ids[f"knee_{i}_lower"]) for i in (2, 3)
        )
        self._foot_frame = self._frame_ids["foot"]
        self._trunk_frame = self._frame_ids["trunk"]
        self._chain_R = tuple(chain_R)
        self._knee_in_distal = tuple(knee_in_distal)
        self._knee_placement = knee_placement
        self._distal1_placement = distal1_placement
        self._data = model.createData()
        self._frozen = True

    def __setattr__(self, name, value):
        if getattr(self, "_frozen", False):
            raise AttributeError(f"MultibodyRobot is immutable (cannot set {name!r})")
        object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ #
    # Workspaces and constraint models
    # ------------------------------------------------------------------ #

    def create_data(self) -> pin.Data:
        """A fresh Pinocchio `Data` workspace for `model`."""
        return self.model.createData()

    @property
    def constraint_models(self) -> pin.StdVec_RigidConstraintModel:
        """The two loop closures as a fresh `StdVec_RigidConstraintModel` (a new copy per access).

        Each is `RigidConstraintModel(CONTACT_3D, model, hip_i, SE3(I, L_upper e_x),
        distal_i, SE3(I, knee end), LOCAL)` for i = 2, 3, named
        "knee_2_closure", "knee_3_closure". Its 3 Jacobian rows are
        d/dt (p_upper - p_lower) of the knee points, expressed in the hip-i
        joint frame; `data.lambda_c` (6,) is then the force the lower link
        exerts on the upper link at each knee, in that frame:
        M a + b = tau + J_c^T lambda_c. Baumgarte gains start at zero; set them
        on your copy with
        `cm.setBaumgarteCorrectorParameters(pin.BaumgarteCorrectorParameters(Kp, Kd))`,
        which imposes gap'' = -Kp gap - Kd gap' on the knee gap.

        Use (Pinocchio 4.1, checked by the tests)::

            models = robot.constraint_models
            datas = robot.create_constraint_datas(models)
            data = robot.create_data()
            pin.initConstraintDynamics(model, data, models, datas)  # once per data
            settings = pin.ProximalSettings(1e-12, 0.0, 1)          # mu = 0: one exact KKT solve
            a = pin.constraintDynamics(model, data, q, v, tau, models, datas, settings)

        `constraintDynamics` takes only `RigidConstraintModel`s (the new
        `PointAnchorConstraintModel` is for the ADMM/PGS solvers; note its
        Jacobian has the opposite sign; `pin.convertToRigidConstraintModel`
        converts). `pin.getConstraintsJacobian` reads the frames placed by
        `cm.calc(model, data, cd)` (or by `constraintDynamics`): call one first.
        """
        models = pin.StdVec_RigidConstraintModel()
        for k, (j1, M1, j2, M2) in enumerate(self._closure_specs):
            cm = pin.RigidConstraintModel(pin.ContactType.CONTACT_3D, self.model, j1, M1, j2, M2, pin.ReferenceFrame.LOCAL)
            cm.name = f"knee_{k + 2}_closure"
            models.append(cm)
        return models

    @staticmethod
    def create_constraint_datas(constraint_models) -> pin.StdVec_RigidConstraintData:
        """Matching `StdVec_RigidConstraintData` for a list of constraint models."""
        datas = pin.StdVec_RigidConstraintData()
        for cm in constraint_models:
            datas.append(cm.createData())
        return datas

    def frame_id(self, name: str) -> int:
        """Pinocchio frame index of a named operational frame (KeyError lists the names)."""
        try:
            return self._frame_ids[name]
        except KeyError:
            raise KeyError(f"no frame {name!r}; frames: {sorted(self._frame_ids)}") from None

    # ------------------------------------------------------------------ #
    # Configuration helpers
    # ------------------------------------------------------------------ #

    def _check_q(self, q) -> np.ndarray:
        q = finite_vector("q_pin", q, self.model.nq)
        for name, idx in (("base", self.layout.base_quaternion_q), ("knee_1", self.layout.knee_quaternion_q)):
            norm = np.linalg.norm(q[list(idx)])
            if abs(norm - 1) > 1e-6:
                raise ValueError(f"q_pin: the {name} quaternion must be unit (norm {norm})")
        return q

    def _check_v(self, v) -> np.ndarray:
        return finite_vector("v_pin", v, self.model.nv)

    def hip_angles(self, q_pin) -> np.ndarray:
        """The paper's q (3,) rad from a Pinocchio configuration."""
        q = self._check_q(q_pin)
        return q[list(self.layout.hip_q)].copy()

    def base_pose(self, q_pin) -> pin.SE3:
        """Trunk pose (B in W) from a Pinocchio configuration."""
        q = self._check_q(q_pin)
        return pin.XYZQUATToSE3(q[:7])

    # ------------------------------------------------------------------ #
    # Loop-closure residual and Jacobian (world frame)
    # ------------------------------------------------------------------ #

    def _closure_residual(self, data: pin.Data) -> np.ndarray:
        """(6,) knee coincidence errors (upper tip - lower end), world frame, m; needs frame placements."""
        return np.concatenate(
            [data.oMf[up].translation - data.oMf[low].translation for up, low in self._knee_frames]
        )

    def _closure_jacobian(self, data: pin.Data) -> np.ndarray:
        """(6, nv) derivative of `_closure_residual`; needs computeJointJacobians + frame placements."""
        rows = []
        for up, low in self._knee_frames:
            J_up = pin.getFrameJacobian(self.model, data, up, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            J_low = pin.getFrameJacobian(self.model, data, low, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            rows.append(J_up - J_low)
        return np.vstack(rows)

    def _kinematics(self, q: np.ndarray, data: pin.Data) -> None:
        pin.computeJointJacobians(self.model, data, q)  # also runs forward kinematics
        pin.updateFramePlacements(self.model, data)

    def closure_residual(self, q_pin) -> np.ndarray:
        """(6,) loop-closure residual (knee 2, knee 3 coincidence errors), world frame, m."""
        q = self._check_q(q_pin)
        pin.framesForwardKinematics(self.model, self._data, q)
        return self._closure_residual(self._data)

    def closure_jacobian(self, q_pin) -> np.ndarray:
        """(6, nv) Jacobian of `closure_residual` w.r.t. v (world-frame rows)."""
        q = self._check_q(q_pin)
        self._kinematics(q, self._data)
        return self._closure_jacobian(self._data)

    # ------------------------------------------------------------------ #
    # Assembly and projection
    # ------------------------------------------------------------------ #

    def _foot_orientation(self, p: np.ndarray, knees: np.ndarray) -> np.ndarray:
        """Foot-link rotation R_F (in B) with (R_F t_i) . (k_i - p) = 0, Newton from the identity."""
        axes = self.leg.frames.axes
        R = np.eye(3)
        for _ in range(_ASSEMBLY_MAX_ITER):
            w = (R @ axes.T).T
            d = knees - p
            g = np.einsum("ij,ij->i", w, d)
            if np.max(np.abs(g)) < 1e-14:  # m; assemble's Newton polishes the rest
                return R
            # d g_i / d theta = (w_i x d_i)^T for R <- exp(theta) R.
            A = np.cross(w, d)
            if np.linalg.cond(A) > _SINGULAR_COND:
                break
            theta = -np.linalg.solve(A, g)
            R = pin.exp3(theta) @ R
            if np.linalg.norm(theta) < 1e-15:
                return R
        raise ValueError("assemble: the foot-link orientation did not converge (constraint singularity)")

    def _analytic_guess(self, q_hip: np.ndarray) -> np.ndarray:
        """Closed-form assembly in B (trunk at the origin, identity attitude)."""
        leg, lay = self.leg, self.layout
        p = leg.fk(q_hip)
        knees = leg.knees(q_hip)
        R_F = self._foot_orientation(p, knees)
        q = np.array(self.q_reference)
        q[list(lay.hip_q)] = q_hip
        phi = []
        for i in range(3):
            e = (R_F @ self._chain_R[i]).T @ (knees[i] - p)
            b = self._knee_in_distal[i]
            phi.append(math.atan2(e[0], e[2]) - math.atan2(b[0], b[2]))
        # Chain 1's distal joint goes lower link -> foot, so its angle is the opposite.
        q[lay.distal_q[0]] = -phi[0]
        q[lay.distal_q[1]] = phi[1]
        q[lay.distal_q[2]] = phi[2]
        # Knee 1: lower-1 frame = (foot-side distal frame 1) Ry(phi_1) (distal-1 placement)^-1.
        S1 = pin.SE3(R_F @ self._chain_R[0], p)
        lower1 = S1 * pin.SE3(_rot_y(phi[0]), np.zeros(3)) * self._distal1_placement.inverse()
        upper1 = pin.SE3(self._chain_R[0] @ _rot_y(q_hip[0]), self.leg.frames.hips[0]) * self._knee_placement
        Q = upper1.rotation.T @ lower1.rotation
        q[list(lay.knee_quaternion_q)] = pin.Quaternion(Q).normalized().coeffs()
        return q

    def assemble(self, q_hip, base_position=(0.0, 0.0, 0.0), base_rotation=None) -> np.ndarray:
        """Closed-loop configuration q_pin (nq,) from the hip angles q_hip (3,) rad and a base pose.

        base_position (3,) m in W, base_rotation (3, 3) trunk to world
        (identity by default). The passive joints come from the closed-form
        construction (`Leg3RSR.fk` and `.knees`, the foot-link orientation
        solved on SO(3)) and are then polished by Newton on the loop-closure
        residual with hips and base fixed, to below 1e-12 m.
        Raises `WorkspaceError` (a ValueError) when q_hip is outside the 3-RSR
        workspace (foot not reachable, or not on the knee-outward branch that
        `Leg3RSR.ik` returns), ValueError when Newton fails.
        """
        q_hip = finite_vector("q_hip", q_hip, 3)
        position = finite_vector("base_position", base_position, 3)
        rotation = np.eye(3) if base_rotation is None else _check_rotation("base_rotation", base_rotation)
        leg = self.leg
        knees = leg.knees(q_hip)
        p = leg.fk(q_hip)
        reach = np.linalg.norm(knees - p, axis=1)
        if np.max(np.abs(reach - leg.geometry.lower_length)) > 1e-9 or not leg.reachable(p):
            raise WorkspaceError(
                f"q_hip = {np.array2string(q_hip, precision=4)} rad is outside the 3-RSR workspace "
                f"(the lower links cannot meet at a foot point below the hips)"
            )
        if np.max(np.abs(leg.ik(p) - q_hip)) > 1e-8:
            raise WorkspaceError(
                f"q_hip = {np.array2string(q_hip, precision=4)} rad puts a knee on the inward branch; "
                f"the model (like Leg3RSR.ik) covers the knee-outward branch only"
            )
        q = self._analytic_guess(q_hip)
        q[:7] = pin.SE3ToXYZQUAT(pin.SE3(rotation, position))
        return self._newton_passive(q)

    def _newton_passive(self, q: np.ndarray) -> np.ndarray:
        passive = list(self.layout.passive_v)
        data = self._data
        residual = math.inf
        for _ in range(_ASSEMBLY_MAX_ITER):
            self._kinematics(q, data)
            r = self._closure_residual(data)
            residual = float(np.max(np.abs(r)))
            if residual < _ASSEMBLY_TOL:
                return q
            J_p = self._closure_jacobian(data)[:, passive]
            if np.linalg.cond(J_p) > _SINGULAR_COND:
                raise ValueError("assemble: the loop-closure Jacobian is singular at this pose (constraint singularity)")
            dv = np.zeros(self.model.nv)
            dv[passive] = -np.linalg.solve(J_p, r)
            q = pin.integrate(self.model, q, dv)
        raise ValueError(f"assemble: Newton did not converge (loop-closure residual {residual:.3e} m)")

    def project(self, q_pin, v_pin=None, *, tol: float = 1e-12, max_iter: int = 20) -> ManifoldProjection:
        """Mass-weighted projection of (q, v) onto the loop-closure manifold.

        Position: Newton steps dq = -M^-1 J^T (J M^-1 J^T)^-1 r (the smallest
        correction in the kinetic-energy metric; hips and trunk move too)
        until max|r| < tol m. Velocity (if given): v <- v - M^-1 J^T (J M^-1 J^T)^-1 J v,
        the M-orthogonal projection onto J v = 0, which leaves the total linear
        and angular momentum unchanged (the closure impulses are internal).
        Raises ValueError if the position Newton does not reach tol.
        """
        q = self._check_q(q_pin).copy()
        v = None if v_pin is None else self._check_v(v_pin).copy()
        if not (tol > 0):
            raise ValueError(f"tol must be positive (got {tol})")
        model, data = self.model, self._data
        residual = math.inf
        iterations = 0
        for iterations in range(max_iter + 1):
            self._kinematics(q, data)
            r = self._closure_residual(data)
            residual = float(np.max(np.abs(r)))
            if residual < tol:
                break
            if iterations == max_iter:
                raise ValueError(f"project: residual {residual:.3e} m after {max_iter} Newton steps (tol {tol})")
            J = self._closure_jacobian(data)
            M = pin.crba(model, data, q)
            M = np.triu(M) + np.triu(M, 1).T
            MinvJt = np.linalg.solve(M, J.T)
            q = pin.integrate(model, q, -MinvJt @ np.linalg.solve(J @ MinvJt, r))
            q[3:7] /= np.linalg.norm(q[3:7])
            idx = list(self.layout.knee_quaternion_q)
            q[idx] /= np.linalg.norm(q[idx])
        velocity_residual = 0.0
        if v is not None:
            J = self._closure_jacobian(data)
            M = pin.crba(model, data, q)
            M = np.triu(M) + np.triu(M, 1).T
            MinvJt = np.linalg.solve(M, J.T)
            v = v - MinvJt @ np.linalg.solve(J @ MinvJt, J @ v)
            velocity_residual = float(np.max(np.abs(J @ v)))
        return ManifoldProjection(q=q, v=v, residual=residual, velocity_residual=velocity_residual, iterations=iterations)

    # ------------------------------------------------------------------ #
    # Foot kinematics
    # ------------------------------------------------------------------ #

    def foot_position(self, q_pin) -> np.ndarray:
        """p_foot (3,) m: the foot point in the trunk frame B."""
        q = self._check_q(q_pin)
        data = self._data
        pin.framesForwardKinematics(self.model, data, q)
        return data.oMf[self._trunk_frame].actInv(data.oMf[self._foot_frame].translation)

    def passive_velocity_map(self, q_pin) -> np.ndarray:
        """(6, 3) S with v_passive = S q_dot_hip on the loop-closure manifold, trunk held fixed."""
        q = self._check_q(q_pin)
        self._kinematics(q, self._data)
        return self._passive_map(self._data)

    def _passive_map(self, data: pin.Data) -> np.ndarray:
        J = self._closure_jacobian(data)
        J_p = J[:, list(self.layout.passive_v)]
        J_h = J[:, list(self.layout.hip_v)]
        if np.linalg.cond(J_p) > _SINGULAR_COND:
            raise ValueError("the loop-closure Jacobian is singular at this pose (constraint singularity)")
        return -np.linalg.solve(J_p, J_h)

    def foot_jacobian(self, q_pin) -> np.ndarray:
        """(3, 3) constrained foot Jacobian d p_foot / d q_hip, trunk frame, m/rad (`eq:leg_mapping`).

        Trunk held fixed: the passive rates follow from the loop-closure
        velocity constraint, v_passive = -J_p^-1 J_hip q_dot_hip; the foot
        point's velocity is then rotated into B.
        """
        q = self._check_q(q_pin)
        data = self._data
        self._kinematics(q, data)
        S = self._passive_map(data)
        J_foot = pin.getFrameJacobian(self.model, data, self._foot_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        J = J_foot[:, list(self.layout.hip_v)] + J_foot[:, list(self.layout.passive_v)] @ S
        return data.oMf[self._trunk_frame].rotation.T @ J

    # ------------------------------------------------------------------ #
    # Centroidal quantities
    # ------------------------------------------------------------------ #

    def com_offset(self, q_pin) -> np.ndarray:
        """Whole-robot CoM (3,) m relative to the trunk origin, in B."""
        q = self._check_q(q_pin)
        data = self._data
        com = pin.centerOfMass(self.model, data, q)
        return data.oMi[1].actInv(com)

    def centroidal_inertia(self, q_pin) -> np.ndarray:
        """(3, 3) kg m^2: whole-robot rotational inertia about its CoM, trunk frame B (Pinocchio CCRBA)."""
        q = self._check_q(q_pin)
        data = self._data
        pin.ccrba(self.model, data, q, np.zeros(self.model.nv))
        I_world = np.array(data.Ig.inertia)  # about the CoM, world-aligned axes
        R = data.oMi[1].rotation
        I_body = R.T @ I_world @ R
        return 0.5 * (I_body + I_body.T)

    def centroidal_inertia_report(self, compression: float = PEAK_STANCE_COMPRESSION) -> CentroidalInertiaReport:
        """Centroidal inertia and CoM offset: flight pose (foot at l0 straight below) vs stance (l0 - compression)."""
        if not (isinstance(compression, (int, float)) and math.isfinite(compression) and compression >= 0):
            raise ValueError(f"compression must be a finite non-negative length in m (got {compression!r})")
        l0 = self.params.robot.l0
        foot_flight = np.array([0.0, 0.0, -l0])
        foot_stance = np.array([0.0, 0.0, -(l0 - compression)])
        q_flight = self.assemble(self.leg.ik(foot_flight))
        q_stance = self.assemble(self.leg.ik(foot_stance))
        I_f, I_s = self.centroidal_inertia(q_flight), self.centroidal_inertia(q_stance)
        eig_f, eig_s = np.linalg.eigvalsh(I_f), np.linalg.eigvalsh(I_s)
        return CentroidalInertiaReport(
            compression=float(compression),
            foot_flight=foot_flight,
            foot_stance=foot_stance,
            inertia_flight=I_f,
            inertia_stance=I_s,
            com_offset_flight=self.com_offset(q_flight),
            com_offset_stance=self.com_offset(q_stance),
            principal_flight=eig_f,
            principal_stance=eig_s,
            relative_variation=(eig_s - eig_f) / eig_f,
        )
