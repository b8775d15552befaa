"""HFA template planner (paper Sec. III-A/B): vertical energy push, SO(3) PD moment, Raibert foot placement.

Implements `eq:system_energy`, `eq:push_impedance_energy`, `eq:pd_attitude` and
`eq:s2s_raibert` with the paper's 3D foot target, plus the two pieces the paper
leaves to the implementation: the kinematic feedback that feeds them (foot
position, Jacobian, CoM height above the foot) and the flight joint PD that
tracks the foot target. Every piece is a named CasADi SX Function (built once
per parameter set, parameters baked in as constants, exportable to C) with a
numpy call on `HFAPlanner` that returns a dataclass.

Choices the paper leaves open, made here (each repeated where it is coded):

* **Height feedback.** `p_z` of `eq:system_energy` is the CoM height above the
  stance foot, `p_z = -(R p_foot)_z`, from the encoders (FK) and the IMU
  attitude, refreshed every tick. The paper re-anchors `p_z` geometrically at
  each touchdown so it cannot drift; refreshing the anchor every tick is the
  limit of that and needs no ground height (unknown to the controller on
  slopes and steps). `p_z_dot` is the estimator's world vertical velocity.
* **Attitude gains.** K_R and K_omega are diag(k_roll, k_pitch, 0) in N m/rad and
  N m s/rad, read from Table I by `hfa.gain_units_stance|flight` (`hopopt.params.attitude_gains`:
  as written, or per unit roll/pitch inertia); the yaw gains are
  zero (yaw is uncontrolled, `R_des` keeps the current yaw), so the body-frame
  moment `tau_b_des` has no z component. `omega_des = 0`.
* **Moment saturation.** The (roll, pitch) moment is saturated on its
  Euclidean norm (direction kept) at `tau_rp_max` of the phase (stance 30 N m,
  flight 25 N m): clipping each axis alone would turn the restoring moment
  away from the error.
* **Touchdown offset clip (departure from the text).** The paper clips the
  offset to the disk of radius l0 (reachability only). Here the radius is
  `min(l0, hfa.touchdown_offset_max)`; the default 0.100 m keeps the leg axis
  at touchdown (flat ground, level trunk) at 60 % of the allocator's friction
  polygon, `|f_t| / f_n = 0.6 mu cos(pi / N) = 0.22`, so the moment-free
  (axial) stance force is feasible for `eq:stance_force_qp` with room left
  for the attitude moment. With the paper's clip, stopping from 1.3 m/s
  lateral put the foot 0.21 m out; the QP had to give up about 12 N m of
  roll moment for friction, against about 2 N m of rotor authority, and the
  robot tipped. At the polygon's edge (0.161 m) there was no room left for
  the attitude moment and the indoor run still fell on 4 of 24 seeds; 0.100 m
  fell on none of 48. Set `touchdown_offset_max = l0` for the paper's clip.
* **Raibert frame.** The body-aligned horizontal frame H is the world frame
  turned by the current yaw; world velocities are rotated into it by
  `Rz(yaw)^T`. The clipped H-frame offset is put into the body-frame target
  exactly as the paper writes `p_foot_des` (no trunk-tilt compensation).
* **Unreachable targets.** The paper's target lies on the sphere `||p|| = l0`;
  where the 3-RSR cannot reach it, the horizontal offset is shrunk by a fixed
  number of bisection steps (`FOOT_TARGET_BISECTIONS`) along the same
  azimuth, staying on the sphere, to the largest reachable fraction (the
  vertical foot `(0, 0, -l0)` is reachable for every valid parameter set).
  This is a closed-form, branch-free SX expression, so the onboard code
  shrinks exactly the same way and never meets a `WorkspaceError`.
* **Swing reaction (departure from the text).** In flight the paper's rotors
  track tau_des alone. Here they also cancel the reaction of the commanded hip
  torques on the trunk: tau_res = tau_des + c R sum_i tau_m,i a_i (a_i the
  hip axes in B, c = `hfa.swing_reaction_feedforward`, 1 by default, 0 for the
  paper's law). The 0.35 kg leg carries about two thirds of the roll/pitch
  inertia; swinging it to the Raibert target tilted the multibody trunk by
  2.5 deg per 7 cm of foot travel within 50 ms, which the SRB design model
  does not see (its leg is massless). With the flight gains read per unit
  inertia, the multibody plant fell indoors on 4 of 4 seeds without the
  feedforward and on 1 of 6 with it. Hip joint forces and the rotor lag are
  not compensated.
* **Flight joint PD.** `tau_m = clip(Kp (q_des - q) - Kd q_dot, +-tau_max)`,
  gains `params.hfa.joint_kp_flight` and `joint_kd_flight` (12 N m/rad,
  0.54 N m s/rad by default: about 12 Hz on the 0.002 kg m^2 reflected hip
  inertia, damping ratio 1.7, stable at 500 Hz since Kd dt / I = 0.54 < 2).
  The stiffness is chosen for the state machine: the foot-space vertical
  stiffness is about 124 kp N/m at l0, so the robot's weight alone deflects
  the flight leg by more than `delta_td` and every landing crosses the
  touchdown threshold. At 60 N m/rad, landings at an angle or on a soft
  floor stayed under 20 mm: the whole stance ran on the flight PD, with no
  force allocation, and tipped the robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.checks import finite_matrix, finite_vector
from hopopt.compiled import built, params_key
from hopopt.compiled import compiled as compile_function
from hopopt.models._casadi import BufferedFunction
from hopopt.models.leg3rsr import Leg3RSR, chain_frames
from hopopt.models.so3 import attitude_error_sx, rpy_to_R_sx
from hopopt.params import Params, attitude_gains

__all__ = [
    "BufferedFunction",
    "HFAPlanner",
    "LegState",
    "VerticalForce",
    "AttitudeMoment",
    "FootTarget",
    "FOOT_TARGET_BISECTIONS",
    "vertical_force_sx",
    "attitude_moment_sx",
    "raibert_offset_sx",
    "lift_to_sphere_sx",
]

# Bisection steps of the foot-target shrink: the reachable fraction of the
# offset is found to 2^-20 (below a micrometre of the 0.46 m offset range).
FOOT_TARGET_BISECTIONS = 20

# Denominator floor for norms that may be zero (zero offset, zero moment).
_TINY = 1e-12

_FUNCTION_OPTIONS = {"cse": True}


# --------------------------------------------------------------------------- #
# Result dataclasses of the numpy calls
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class LegState:
    """Kinematic feedback from the encoders and the attitude.

    p_foot (3,) m, body frame (FK); J (3, 3) m/rad, body frame; l = ||p_foot||
    (m); r_c = R p_foot (3,) m, world frame (CoM to foot); p_z = -r_c[2] (m),
    CoM height above the foot.
    """

    p_foot: np.ndarray
    J: np.ndarray
    l: float
    r_c: np.ndarray
    p_z: float


@dataclass(frozen=True)
class VerticalForce:
    """`eq:push_impedance_energy` in both forms (N), with `eq:system_energy` E_sys and E_des = m g h_des (J)."""

    f_cz_des: float  # N, first (energy) form, max(0, .) applied
    f_cz_des_expanded: float  # N, second (expanded stiffness) form, max(0, .) applied
    E_sys: float  # J
    E_des: float  # J


@dataclass(frozen=True)
class AttitudeMoment:
    """`eq:pd_attitude`: tau_b_des (3,) N m body frame, tau_des = R tau_b_des (3,) N m world frame."""

    tau_b_des: np.ndarray
    tau_des: np.ndarray
    e_R: np.ndarray  # (3,) rad, body frame
    R_des: np.ndarray  # (3, 3)
    saturated: bool  # the (roll, pitch) norm hit tau_rp_max of the phase


@dataclass(frozen=True)
class FootTarget:
    """`eq:s2s_raibert` and the 3D foot target, in the body-aligned horizontal frame / body frame.

    r_td_xy (2,) m raw offset; r_td_xy_clipped (2,) m after the clip to the
    disk of radius min(l0, touchdown_offset_max); p_foot_des_paper (3,) m the
    paper's 3D target built from the clipped offset (the paper's own when
    touchdown_offset_max >= l0); p_foot_des (3,) m the reachable target
    actually tracked (equal to p_foot_des_paper unless the shrink acted); shrink in (0, 1] the kept fraction of
    the clipped offset; q_des (3,) rad the IK of p_foot_des; reach_margin the
    IK margin of p_foot_des (>= 0: reachable).
    """

    r_td_xy: np.ndarray
    r_td_xy_clipped: np.ndarray
    p_foot_des_paper: np.ndarray
    p_foot_des: np.ndarray
    shrink: float
    q_des: np.ndarray
    reach_margin: float


# --------------------------------------------------------------------------- #
# Symbolic pieces (SX), reusable by the controller and by codegen
# --------------------------------------------------------------------------- #


def vertical_force_sx(p_z, v_z, h_des, mass: float, gravity: float, k_z: float, b_z: float, k_E: float):
    """`eq:system_energy` and both forms of `eq:push_impedance_energy`.

    p_z (m): CoM height above the ground; v_z (m/s): its rate; h_des (m):
    apex CoM height. Returns (f_cz_des, f_cz_des_expanded, E_sys, E_des), the
    forces in N with the paper's max(0, .) (the leg can only push).
    """
    weight = mass * gravity
    E_sys = 0.5 * mass * v_z**2 + weight * p_z
    E_des = weight * h_des
    energy_form = k_z * (h_des - p_z) - b_z * v_z + k_E * (E_des - E_sys)
    expanded_form = (k_z + k_E * weight) * (h_des - p_z) - b_z * v_z - 0.5 * k_E * mass * v_z**2
    return ca.fmax(0, energy_form), ca.fmax(0, expanded_form), E_sys, E_des


def yaw_of_sx(R):
    """ZYX yaw (rad) of R: the heading kept by `R_des` and used for the body-aligned horizontal frame."""
    return ca.atan2(R[1, 0], R[0, 0])


def attitude_moment_sx(R, omega, roll_pitch_des, K_R, K_omega, tau_rp_max):
    """`eq:pd_attitude` with yaw left free and the (roll, pitch) moment norm saturated.

    R (3, 3) body to world; omega (3,) rad/s body; roll_pitch_des (2,) rad;
    K_R (N m/rad), K_omega (N m s/rad): scalars or (2,) roll and pitch gains
    (the yaw gains are zero); tau_rp_max (N m) scalar. Returns (tau_b_des, tau_des, e_R,
    R_des, saturated).
    """
    yaw = yaw_of_sx(R)
    R_des = rpy_to_R_sx(ca.vertcat(roll_pitch_des[0], roll_pitch_des[1], yaw))
    e_R = attitude_error_sx(R_des, R)
    # omega_des = 0; diag(k, k, 0) gains: only the (roll, pitch) rows.
    tau_rp = -K_R * e_R[0:2] - K_omega * omega[0:2]
    norm = ca.norm_2(tau_rp)
    scale = ca.fmin(1, tau_rp_max / ca.fmax(norm, _TINY))
    tau_b_des = ca.vertcat(scale * tau_rp, 0)
    tau_des = R @ tau_b_des
    return tau_b_des, tau_des, e_R, R_des, norm > tau_rp_max


def raibert_offset_sx(v_xy_world, v_xy_des_world, R, k_v: float, k_r: float, radius: float):
    """`eq:s2s_raibert` in the body-aligned horizontal frame, and its clip to the disk of `radius`.

    v_xy_world, v_xy_des_world (2,) m/s in W; radius m (the paper's is l0,
    `HFAPlanner` uses min(l0, touchdown_offset_max)). Returns
    (r_td_xy, r_td_xy_clipped), m.
    """
    yaw = yaw_of_sx(R)
    c, s = ca.cos(yaw), ca.sin(yaw)

    def to_horizontal(v):  # Rz(yaw)^T restricted to the horizontal plane
        return ca.vertcat(c * v[0] + s * v[1], -s * v[0] + c * v[1])

    r_td = k_v * to_horizontal(v_xy_world) - k_r * to_horizontal(v_xy_des_world)
    norm = ca.norm_2(r_td)
    return r_td, ca.fmin(1, radius / ca.fmax(norm, _TINY)) * r_td


def lift_to_sphere_sx(r_xy, l0: float):
    """The paper's 3D target [x, y, -sqrt(l0^2 - x^2 - y^2)] for a horizontal offset inside the l0 disk."""
    return ca.vertcat(r_xy[0], r_xy[1], -ca.sqrt(ca.fmax(0, l0**2 - ca.dot(r_xy, r_xy))))


# --------------------------------------------------------------------------- #
# The planner: Functions + numpy calls
# --------------------------------------------------------------------------- #


def _scalar(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"{name} must be a real number (got {type(value).__name__})")
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite (got {value!r})")
    return value


class HFAPlanner:
    """The planner's CasADi Functions for one parameter set, with numpy calls returning dataclasses.

    Functions (in `functions`, all SX, named inputs/outputs, parameters baked in):

    * `hfa_leg_state(q, R) -> p_foot, J, l, r_c, p_z`
    * `hfa_vertical_force(p_z, v_z, h_des) -> f_cz_des, f_cz_des_expanded, E_sys, E_des`
    * `hfa_attitude_moment(R, omega, roll_pitch_des, phase) -> tau_b_des, tau_des, e_R, R_des, saturated`
      (phase 1 stance gains, 0 flight gains of Table I)
    * `hfa_foot_target(v_xy, v_xy_des, R) -> r_td_xy, r_td_xy_clipped, p_foot_des_paper, p_foot_des, shrink, q_des, reach_margin`
    * `hfa_flight_joint_pd(q_des, q, qd) -> tau_m`
    * `hfa_flight_residual(tau_des, tau_m, R) -> tau_res` (world frame, N m; see "Swing reaction")

    The instance owns one `BufferedFunction` workspace per Function
    (`buffered(name)`), used by its numpy calls and by the controller that
    owns the planner. With `compiled=True` the workspaces evaluate the
    Functions compiled to C (`hopopt.compiled.compiled`: same results, a
    few times faster; the interpreter when no compiler is found or
    `HOPOPT_NO_JIT=1`); `functions` are the SX Functions either way. The
    Functions are built once per parameter set in a process
    (`hopopt.compiled.built`, keyed by every value of `params.robot` and
    `params.hfa`) and shared by the planners of equal parameters.
    """

    def __init__(self, params: Params, compiled: bool = False):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not isinstance(compiled, bool):
            raise TypeError(f"compiled must be a bool (got {type(compiled).__name__})")
        self.params = params
        key = params_key(params)
        self.leg = built("leg3rsr", key, lambda: Leg3RSR(params))  # stateless: shared by equal parameter sets
        if not self.leg.reachable([0.0, 0.0, -params.robot.l0]):
            raise ValueError("robot.l0: the vertical foot (0, 0, -l0) must be reachable (the foot-target shrink needs it)")
        self.functions: dict[str, ca.Function] = dict(built("hfa_planner", key, self._build_functions))
        self._buffered = {name: BufferedFunction(compile_function(f, compiled)) for name, f in self.functions.items()}

    def buffered(self, name: str) -> BufferedFunction:
        """This planner's preallocated evaluator of Function `name`."""
        return self._buffered[name]

    # ------------------------------------------------------------------ #

    def _foot_target_sx(self, v_xy, v_xy_des, R):
        robot, gains = self.params.robot, self.params.hfa
        l0, z_hip = robot.l0, robot.leg.hip_height
        radius = min(l0, gains.touchdown_offset_max)
        r_td, r_clipped = raibert_offset_sx(v_xy, v_xy_des, R, gains.k_v, gains.k_r, radius)
        p_paper = lift_to_sphere_sx(r_clipped, l0)

        def reachable(p):
            _, margin = self.leg.ik_sx(p)
            return ca.logic_and(margin >= 0, p[2] < z_hip)

        # Bisection on the kept fraction s of the offset: s_lo stays reachable
        # (s = 0 is the vertical foot), s_hi stays unreachable.
        s_lo, s_hi = ca.SX(0), ca.SX(1)
        for _ in range(FOOT_TARGET_BISECTIONS):
            mid = 0.5 * (s_lo + s_hi)
            ok = reachable(lift_to_sphere_sx(mid * r_clipped, l0))
            s_lo = ca.if_else(ok, mid, s_lo)
            s_hi = ca.if_else(ok, s_hi, mid)
        shrink = ca.if_else(reachable(p_paper), 1, s_lo)
        p_des = lift_to_sphere_sx(shrink * r_clipped, l0)
        q_des, margin = self.leg.ik_sx(p_des)
        return r_td, r_clipped, p_paper, p_des, shrink, q_des, margin

    def _build_functions(self) -> dict[str, ca.Function]:
        robot, gains = self.params.robot, self.params.hfa
        tau_max = robot.limits.tau_max
        q = ca.SX.sym("q", 3)
        qd = ca.SX.sym("qd", 3)
        q_des = ca.SX.sym("q_des", 3)
        R = ca.SX.sym("R", 3, 3)
        omega = ca.SX.sym("omega", 3)
        roll_pitch_des = ca.SX.sym("roll_pitch_des", 2)
        phase = ca.SX.sym("phase")
        p_z = ca.SX.sym("p_z")
        v_z = ca.SX.sym("v_z")
        h_des = ca.SX.sym("h_des")
        v_xy = ca.SX.sym("v_xy", 2)
        v_xy_des = ca.SX.sym("v_xy_des", 2)

        p_foot = self.leg.fk_sx(q)
        J = self.leg.jacobian_sx(q)
        r_c = R @ p_foot
        leg_state = ca.Function(
            "hfa_leg_state",
            [q, R],
            [p_foot, J, ca.norm_2(p_foot), r_c, -r_c[2]],
            ["q", "R"],
            ["p_foot", "J", "l", "r_c", "p_z"],
            _FUNCTION_OPTIONS,
        )

        vertical = ca.Function(
            "hfa_vertical_force",
            [p_z, v_z, h_des],
            list(vertical_force_sx(p_z, v_z, h_des, robot.mass, robot.gravity, gains.k_z, gains.b_z, gains.k_E)),
            ["p_z", "v_z", "h_des"],
            ["f_cz_des", "f_cz_des_expanded", "E_sys", "E_des"],
            _FUNCTION_OPTIONS,
        )

        stance = phase >= 0.5
        # Table I's gains as moments, by the readings `hfa.gain_units_<phase>` (one function for
        # the controller and the stability analysis); (2,) per axis, roll and pitch.
        gains_stance, gains_flight = attitude_gains(self.params, "stance"), attitude_gains(self.params, "flight")
        K_R = ca.if_else(stance, ca.DM(gains_stance.K_R), ca.DM(gains_flight.K_R))
        K_omega = ca.if_else(stance, ca.DM(gains_stance.K_omega), ca.DM(gains_flight.K_omega))
        tau_rp_max = ca.if_else(stance, gains_stance.tau_rp_max, gains_flight.tau_rp_max)
        attitude = ca.Function(
            "hfa_attitude_moment",
            [R, omega, roll_pitch_des, phase],
            list(attitude_moment_sx(R, omega, roll_pitch_des, K_R, K_omega, tau_rp_max)),
            ["R", "omega", "roll_pitch_des", "phase"],
            ["tau_b_des", "tau_des", "e_R", "R_des", "saturated"],
            _FUNCTION_OPTIONS,
        )

        foot = ca.Function(
            "hfa_foot_target",
            [v_xy, v_xy_des, R],
            list(self._foot_target_sx(v_xy, v_xy_des, R)),
            ["v_xy", "v_xy_des", "R"],
            ["r_td_xy", "r_td_xy_clipped", "p_foot_des_paper", "p_foot_des", "shrink", "q_des", "reach_margin"],
            _FUNCTION_OPTIONS,
        )

        tau_pd = gains.joint_kp_flight * (q_des - q) - gains.joint_kd_flight * qd
        joint_pd = ca.Function(
            "hfa_flight_joint_pd",
            [q_des, q, qd],
            [ca.fmin(tau_max, ca.fmax(-tau_max, tau_pd))],
            ["q_des", "q", "qd"],
            ["tau_m"],
            _FUNCTION_OPTIONS,
        )
        # Flight residual for the rotors: tau_des plus the moment that cancels the hip motors'
        # reaction on the trunk (the motors push the upper links with +tau_i a_i, the trunk with
        # -tau_i a_i); `hfa.swing_reaction_feedforward` scales it (0: the paper's tau_res = tau_des).
        tau_m = ca.SX.sym("tau_m", 3)
        tau_des = ca.SX.sym("tau_des", 3)
        hip_axes = ca.DM(np.asarray(chain_frames(robot.leg).axes))  # (3, 3), row i = a_i in B
        reaction_b = hip_axes.T @ tau_m
        flight_residual = ca.Function(
            "hfa_flight_residual",
            [tau_des, tau_m, R],
            [tau_des + gains.swing_reaction_feedforward * (R @ reaction_b)],
            ["tau_des", "tau_m", "R"],
            ["tau_res"],
            _FUNCTION_OPTIONS,
        )
        return {f.name(): f for f in (leg_state, vertical, attitude, foot, joint_pd, flight_residual)}

    # ------------------------------------------------------------------ #
    # numpy calls
    # ------------------------------------------------------------------ #

    def leg_state(self, q, R) -> LegState:
        """Foot position, Jacobian, leg length, world moment arm r_c and CoM height above the foot."""
        out = self._buffered["hfa_leg_state"](finite_vector("q", q, 3), finite_matrix("R", R))
        return LegState(p_foot=out[0].copy(), J=out[1].copy(), l=float(out[2]), r_c=out[3].copy(), p_z=float(out[4]))

    def vertical_force(self, p_z, v_z, h_des=None) -> VerticalForce:
        """`eq:push_impedance_energy` for CoM height p_z (m) above the ground and rate v_z (m/s).

        h_des (m) defaults to `params.hfa.h_des`.
        """
        h = self.params.hfa.h_des if h_des is None else _scalar("h_des", h_des)
        if h <= 0:
            raise ValueError(f"h_des must be positive (got {h})")
        out = self._buffered["hfa_vertical_force"](_scalar("p_z", p_z), _scalar("v_z", v_z), h)
        return VerticalForce(float(out[0]), float(out[1]), float(out[2]), float(out[3]))

    def attitude_moment(self, R, omega, phase, roll_pitch_des=(0.0, 0.0)) -> AttitudeMoment:
        """`eq:pd_attitude` with the gains and saturation of `phase` (1 stance, 0 flight)."""
        if isinstance(phase, bool) or phase not in (0, 1):
            raise ValueError(f"phase must be 0 (flight) or 1 (stance) (got {phase!r})")
        out = self._buffered["hfa_attitude_moment"](
            finite_matrix("R", R), finite_vector("omega", omega, 3), finite_vector("roll_pitch_des", roll_pitch_des, 2), float(int(phase))
        )
        return AttitudeMoment(
            tau_b_des=out[0].copy(), tau_des=out[1].copy(), e_R=out[2].copy(), R_des=out[3].copy(), saturated=bool(out[4] >= 0.5)
        )

    def foot_target(self, v_xy, v_xy_des, R) -> FootTarget:
        """`eq:s2s_raibert` from world-frame horizontal velocities (m/s), the 3D target and its IK."""
        out = self._buffered["hfa_foot_target"](finite_vector("v_xy", v_xy, 2), finite_vector("v_xy_des", v_xy_des, 2), finite_matrix("R", R))
        return FootTarget(
            r_td_xy=out[0].copy(),
            r_td_xy_clipped=out[1].copy(),
            p_foot_des_paper=out[2].copy(),
            p_foot_des=out[3].copy(),
            shrink=float(out[4]),
            q_des=out[5].copy(),
            reach_margin=float(out[6]),
        )

    def flight_joint_torques(self, q_des, q, qd) -> np.ndarray:
        """Flight joint PD toward q_des (rad): (3,) N m, clipped to +-tau_max."""
        out = self._buffered["hfa_flight_joint_pd"](finite_vector("q_des", q_des, 3), finite_vector("q", q, 3), finite_vector("qd", qd, 3))
        return out[0].copy()
