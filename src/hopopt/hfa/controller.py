"""HFAController: the paper's Hierarchical Force Allocation controller (Sec. III) behind the `Controller` protocol.

One `step()` per 2 ms tick (500 Hz):

1. kinematic feedback `hfa_leg_state`: p_foot = FK(q), J(q), l = ||p_foot||,
   r_c = R p_foot (world), p_z = -(r_c)_z (CoM height above the foot);
2. phase machine (`hfa.fsm`, leg-length hysteresis);
3. SO(3) PD moment `eq:pd_attitude` with the phase's gains, tau_des = R tau_b_des;
4. stance: vertical push `eq:push_impedance_energy`, leg-first force QP
   `eq:stance_force_qp`, hip torques `eq:leg_mapping`, residual
   `eq:tau_residual`, propeller QP `eq:prop_residual_lsq`;
   flight: f_c = 0, Raibert target `eq:s2s_raibert` -> IK -> joint PD, and the
   rotors track (tau_res)_rp around T_base, tau_res = tau_des plus the moment
   that cancels the hip torques' reaction on the trunk (`hfa.planner`, "Swing
   reaction"; a departure, `hfa.swing_reaction_feedforward = 0` restores
   tau_res = tau_des).

Every number the step computes comes from the named CasADi Functions listed by
`functions` (evaluated on preallocated buffers, compiled to C by default:
`compiled`, `hopopt.compiled`), and the two QPs are the
controller's own warm-started ProxSuite workspaces, so the generated onboard
code is the same math. Choices the paper leaves open are documented in
`hfa.planner` and `hfa.allocation`; those made here:

* **Fault path.** An invalid input gives the safe actuation: zero hip
  torques and the baseline thrust T_base / 3 per rotor (zero with the
  propellers disabled), `fault = 1` and a reason in the diagnostics, and one
  `RuntimeWarning` per controller. Invalid, in the order checked (reason in
  brackets): a non-finite `t` ("non-finite time"), a non-finite estimate
  field ("non-finite state estimate"), a non-finite command velocity
  ("non-finite command velocity"), an attitude `R` that is not a rotation,
  max_ij |(R^T R - I)_ij| > `ORTHONORMAL_TOLERANCE` (1e-4) or det R <= 0
  ("non-orthonormal attitude estimate": a corrupted estimate is not
  projected onto SO(3), it is refused, like a NaN; 1e-4 admits a float32
  estimator's rounding), hip angles whose leg kinematics is undefined or
  singular, a Jacobian entry above `JACOBIAN_LIMIT` (1e6 m/rad) or not
  finite ("non-finite leg kinematics": encoder angles that do not assemble
  the 3-RSR leg give the clamped forward kinematics' singular Jacobian,
  |J| >= 1e14 m/rad; assembled configurations exceed the limit only within
  a few nanoradians of the singular boundary), and, as a last guard, any
  non-finite number among the commands and the diagnostics ("non-finite
  intermediate result": finite inputs so large that a product overflows,
  e.g. |v_z| > 1e154 m/s makes E_sys infinite). The input checks come
  before the phase machine, which is then left untouched; the onboard twin
  makes the same checks in the same order (`fault_code` 1, 2, 3, 8, 4, 5)
  and, after the command velocity, also refuses a negative or non-finite
  h_des (6; `Command` raises ValueError for it here).
* **Held targets.** In stance `p_foot_des` and `q_des` report the last
  flight target (the one the foot touched down with); before the first
  flight they are the vertical foot (0, 0, -l0). A faulted tick leaves them
  unchanged (its diagnostics report the held ones).
* **No-assist mode.** With `propellers_enabled=False` (the paper's slope
  comparison) the thrust commands are zero, the rotor QP is not run
  (status DISABLED) and `tau_res` is reported but not applied.
* **Start.** `reset(estimate)` (called by the first `step` if needed) picks the
  phase from the leg length (stance when already compressed past the
  touchdown threshold) and drops the QP warm starts, so a run is
  reproducible from its first tick.

Onboard twin: the glue around the Functions is, per tick,
`hfa_leg_state(q, R)`; `hfa_phase_transition(phase, l)` (keep phase and the
time it was entered); `hfa_attitude_moment(R, omega, roll_pitch_des, phase)`;
in stance `hfa_vertical_force(p_z, v_z, h_des)`, `hfa_stance_qp_data(...)`,
the stance QP only if `solve_needed` (y = 0 if not run or failed),
`hfa_stance_force_output(y, f_cz_cmd, ...)`; in flight
`hfa_foot_target(v_xy, v_xy_des, R)`, `hfa_flight_joint_pd(q_des, q, qd)` and
`hfa_flight_residual(tau_des, tau_m, R)` (tau_des plus the hip torques'
reaction); then `hfa_propeller_qp_data(tau_res, R)`, the
propeller QP (dt = 0 if failed) and `hfa_propeller_output(dt, R)`. QPs:
ProxSuite dense, n = 2 / 3 variables, N + 3 / 4 inequality rows (the stance
QP's polygon circumscribes the friction disk), eps_abs 1e-9, eps_rel 0, warm
start from the previous result (ProxSuite's own iterate), cold start (no
initial guess) after a reset or a failure; every solved QP is then polished
(`hfa.polish.polish_qp`: the exact optimum on the identified active set), a
rejected polish keeps ProxSuite's solution and sets `polish_failed`; the
stance QP is then finished on the exact disk (`hfa.disk.solve_disk_qp`, the
polished active set tried first). The twin's default build solves both QPs
with its exact small solvers instead (`runtime/hfa_disk_qp.hpp`,
`hfa_small_qp.hpp`), its `HFA_SOLVER=proxsuite` build as here.

Diagnostics: a flat dict with the same keys in every tick (`DIAGNOSTIC_KEYS`):
ints for phase, flags and statuses (`QPStatus` values), floats, (3,) arrays
(copies) and one string (`fault_reason`, empty when no fault).
"""

from __future__ import annotations

import math
import time
import warnings

import casadi as ca
import numpy as np

from hopopt.compiled import compile_workspaces
from hopopt.hfa.allocation import EPS_ABS, MAX_ITER, PropellerAllocator, QPStatus, StanceAllocator
from hopopt.hfa.fsm import Phase, PhaseMachine
from hopopt.hfa.planner import HFAPlanner
from hopopt.interface import Actuation, Command, StateEstimate
from hopopt.params import Params
from hopopt.timing import ComputeTiming, load_timing

__all__ = ["HFAController", "DIAGNOSTIC_KEYS", "DIAGNOSTIC_UNITS", "ORTHONORMAL_TOLERANCE", "JACOBIAN_LIMIT"]

DIAGNOSTIC_KEYS: tuple[str, ...] = (
    "phase",  # int, 0 flight, 1 stance
    "time_in_phase",  # s
    "touchdown",  # int, 1 on the tick a touchdown was detected
    "liftoff",  # int, 1 on the tick a liftoff was detected
    "leg_length",  # m, l = ||p_foot||
    "p_z",  # m, CoM height above the foot (stance; 0 in flight)
    "E_sys",  # J, eq:system_energy (stance; 0 in flight)
    "f_cz_des",  # N, eq:push_impedance_energy (0 in flight)
    "f_cz_cmd",  # N, after the torque-limit scaling
    "f_c_cmd",  # (3,) N world, commanded contact force on the body
    "tau_des",  # (3,) N m world, R tau_b_des
    "tau_b_des",  # (3,) N m body, eq:pd_attitude after saturation
    "e_R",  # (3,) rad body, attitude error
    "tau_leg_alloc",  # (3,) N m world, r_c x f_c_cmd
    "tau_res",  # (3,) N m world, eq:tau_residual
    "tau_rotor",  # (3,) N m world, M_t t_cmd (0 when disabled)
    "p_foot",  # (3,) m body, FK of the encoders
    "p_foot_des",  # (3,) m body, foot target (held in stance)
    "q_des",  # (3,) rad, IK of p_foot_des (held in stance)
    "foot_target_shrink",  # fraction of the Raibert offset kept to stay reachable
    "stance_qp_status",  # int QPStatus
    "stance_qp_iterations",  # int
    "propeller_qp_status",  # int QPStatus
    "propeller_qp_iterations",  # int
    "torque_bound_active",  # int
    "friction_bound_active",  # int
    "thrust_bound_active",  # int
    "moment_saturated",  # int, |tau_rp| hit tau_rp_max
    "f_cz_scaled",  # int, f_cz_des alone broke the torque bound
    "fault",  # int, safe actuation sent
    "fault_reason",  # str, "" without fault
    "fallback",  # int, a QP failed and its documented fallback was used
    "wall_solve_time_us",  # us, QP update + solve + polish wall time of this tick (both QPs)
    "wall_stance_qp_time_us",  # us, of the stance QP (0 when not run)
    "wall_propeller_qp_time_us",  # us, of the propeller QP (0 when not run)
    "wall_step_time_us",  # us, wall time of step() up to the diagnostics
    "polish_failed",  # int, a solved QP's polish was rejected: ProxSuite's own solution was used
)

# Units of the diagnostics as logged (`hopopt.sim.units`): flags are 0/1, codes are QPStatus / phase / reason codes.
DIAGNOSTIC_UNITS: dict[str, str] = {
    "phase": "code", "time_in_phase": "s", "touchdown": "flag", "liftoff": "flag", "leg_length": "m", "p_z": "m",
    "E_sys": "J", "f_cz_des": "N", "f_cz_cmd": "N", "f_c_cmd": "N", "tau_des": "N m", "tau_b_des": "N m",
    "e_R": "rad", "tau_leg_alloc": "N m", "tau_res": "N m", "tau_rotor": "N m", "p_foot": "m", "p_foot_des": "m",
    "q_des": "rad", "foot_target_shrink": "1", "stance_qp_status": "code", "stance_qp_iterations": "count",
    "propeller_qp_status": "code", "propeller_qp_iterations": "count", "torque_bound_active": "flag",
    "friction_bound_active": "flag", "thrust_bound_active": "flag", "moment_saturated": "flag",
    "f_cz_scaled": "flag", "fault": "flag", "fault_reason": "code", "fallback": "flag", "wall_solve_time_us": "us",
    "wall_stance_qp_time_us": "us", "wall_propeller_qp_time_us": "us", "wall_step_time_us": "us",
    "polish_failed": "flag",
}  # fmt: skip


# Attitude estimates: the largest |(R^T R - I)_ij| accepted (and det R > 0); see "Fault path".
ORTHONORMAL_TOLERANCE = 1e-4
# Leg kinematics: the largest |J_ij| (m/rad) accepted; see "Fault path".
JACOBIAN_LIMIT = 1e6


def _is_rotation(R: np.ndarray) -> bool:
    """R (3, 3) is a rotation to `ORTHONORMAL_TOLERANCE`: every |(R^T R - I)_ij| within it and det R > 0.

    Python floats in the operation order of hfa_runtime.cpp's `is_rotation`
    (the same IEEE double arithmetic: the same decision); NaN or an overflow
    to inf fails.
    """
    r = R.ravel().tolist()  # row-major
    for i in range(3):
        for j in range(i, 3):
            g = r[i] * r[j] + r[3 + i] * r[3 + j] + r[6 + i] * r[6 + j] - (1.0 if i == j else 0.0)
            if not abs(g) <= ORTHONORMAL_TOLERANCE:
                return False
    det = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6]) + r[2] * (r[3] * r[7] - r[4] * r[6])
    return det > 0.0


def _estimate_is_finite(estimate: StateEstimate) -> bool:
    # StateEstimate.is_finite() with the cheaper ndarray method (this runs every tick).
    return bool(
        np.isfinite(estimate.p).all()
        and np.isfinite(estimate.v).all()
        and np.isfinite(estimate.R).all()
        and np.isfinite(estimate.omega).all()
        and np.isfinite(estimate.q).all()
        and np.isfinite(estimate.qd).all()
    )


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)


def check_controller_options(propellers_enabled, roll_pitch_des, eps_abs, max_iter) -> tuple[bool, np.ndarray, float, int]:
    """The `HFAController` constructor options (shared with the onboard twin), checked and normalized.

    Returns (propellers_enabled, roll_pitch_des (2,) rad, eps_abs, max_iter).
    """
    if not isinstance(propellers_enabled, bool):
        raise TypeError(f"propellers_enabled must be a bool (got {type(propellers_enabled).__name__})")
    rp = np.asarray(roll_pitch_des, dtype=float)
    if rp.shape != (2,) or not np.all(np.isfinite(rp)) or np.any(np.abs(rp) >= math.pi / 2):
        raise ValueError(f"roll_pitch_des must be two finite angles in (-pi/2, pi/2) rad (got {roll_pitch_des!r})")
    if isinstance(eps_abs, bool) or not isinstance(eps_abs, (int, float, np.floating)) or not (math.isfinite(eps_abs) and eps_abs > 0):
        raise ValueError(f"eps_abs must be positive (got {eps_abs!r})")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer (got {max_iter!r})")
    return propellers_enabled, rp, float(eps_abs), int(max_iter)


def check_timing(timing, default_name: str) -> ComputeTiming:
    """The controller's `ComputeTiming`: the given one, or the `default_name` entry of `configs/timing.toml`."""
    if timing is None:
        return load_timing(default_name)
    if not isinstance(timing, ComputeTiming):
        raise TypeError(f"timing must be a hopopt.timing.ComputeTiming (got {type(timing).__name__})")
    return timing


class HFAController:
    """The HFA controller; implements `hopopt.interface.Controller`.

    Args:
        params: what `hopopt.params.load()` returns.
        propellers_enabled: False for the no-assist comparison (thrusts zero).
        roll_pitch_des: (2,) rad desired roll and pitch of `R_des` (upright by default).
        eps_abs, max_iter: ProxSuite settings of both QPs.
        timing: its `hopopt.timing.ComputeTiming` (default: the `hfa` entry of
            `configs/timing.toml`); the simulator reads it to delay each tick's
            actuation by the modeled compute latency.
        compiled: evaluate the Functions compiled to C (`hopopt.compiled`;
            the same numbers, bit for bit on the tested inputs, in a fraction
            of the time) rather than in CasADi's interpreter. `functions` are
            the SX Functions either way; without a C compiler, or with
            `HOPOPT_NO_JIT=1`, the interpreter is used.

    `step(t, estimate, command) -> Actuation` with `tau_m` (3,) N m, `thrusts`
    (3,) N and the diagnostics described in the module docstring.
    """

    diagnostic_units = DIAGNOSTIC_UNITS  # of the logged diagnostics (hopopt.sim.units)

    def __init__(
        self,
        params: Params,
        propellers_enabled: bool = True,
        roll_pitch_des=(0.0, 0.0),
        eps_abs: float = EPS_ABS,
        max_iter: int = MAX_ITER,
        timing: ComputeTiming | None = None,
        compiled: bool = True,
    ):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        propellers_enabled, rp, eps_abs, max_iter = check_controller_options(propellers_enabled, roll_pitch_des, eps_abs, max_iter)
        if not isinstance(compiled, bool):
            raise TypeError(f"compiled must be a bool (got {type(compiled).__name__})")
        self.params = params
        self.compiled = compiled
        self.timing = check_timing(timing, "hfa")
        self.rate_hz: float = params.hfa.rate_hz
        self.propellers_enabled = propellers_enabled
        self.roll_pitch_des = rp
        limits = params.robot.limits
        self._safe_thrusts = np.full(3, limits.T_base / 3.0) if propellers_enabled else np.zeros(3)

        self.planner = HFAPlanner(params, compiled=compiled)
        self.phase_machine = PhaseMachine(params)
        self.stance_allocator = StanceAllocator(params, eps_abs=eps_abs, max_iter=max_iter)
        self.propeller_allocator = PropellerAllocator(params, eps_abs=eps_abs, max_iter=max_iter)
        # The parts built elsewhere keep their SX `functions`; their evaluation workspaces move to C.
        for part in (self.phase_machine, self.stance_allocator, self.propeller_allocator):
            compile_workspaces(part, compiled)
        self._leg_state = self.planner.buffered("hfa_leg_state")
        self._vertical = self.planner.buffered("hfa_vertical_force")
        self._attitude = self.planner.buffered("hfa_attitude_moment")
        self._foot = self.planner.buffered("hfa_foot_target")
        self._joint_pd = self.planner.buffered("hfa_flight_joint_pd")
        self._flight_residual = self.planner.buffered("hfa_flight_residual")

        self._p_foot_nominal = np.array([0.0, 0.0, -params.robot.l0])
        self._q_nominal = self.planner.leg.ik(self._p_foot_nominal)
        self._zeros = np.zeros(3)
        self._warned = False
        self._needs_reset = True
        self._p_foot_des = self._p_foot_nominal.copy()
        self._q_des = self._q_nominal.copy()

    # ------------------------------------------------------------------ #

    @property
    def functions(self) -> dict[str, ca.Function]:
        """Every CasADi Function the step evaluates, by name."""
        out: dict[str, ca.Function] = {}
        for group in (
            self.phase_machine.functions,
            self.planner.functions,
            self.stance_allocator.functions,
            self.propeller_allocator.functions,
        ):
            out.update(group)
        return out

    @property
    def phase(self) -> Phase:
        """The phase machine's current phase."""
        return self.phase_machine.phase

    def reset(self, estimate: StateEstimate) -> None:
        """Start from `estimate`: phase from its leg length, cold QPs, nominal held targets."""
        if not isinstance(estimate, StateEstimate):
            raise TypeError(f"estimate must be a StateEstimate (got {type(estimate).__name__})")
        leg_length = None
        if estimate.is_finite():
            value = float(self._leg_state(estimate.q, estimate.R)[2])
            leg_length = value if math.isfinite(value) else None
        if leg_length is None:
            self.phase_machine.reset(phase=Phase.FLIGHT)
        else:
            self.phase_machine.reset(leg_length=leg_length)
        self.stance_allocator.reset()
        self.propeller_allocator.reset()
        self._p_foot_des = self._p_foot_nominal.copy()
        self._q_des = self._q_nominal.copy()
        self._needs_reset = False

    # ------------------------------------------------------------------ #

    def step(self, t: float, estimate: StateEstimate, command: Command) -> Actuation:
        """One control tick at time t (s): hip torques (3,) N m, thrusts (3,) N and diagnostics."""
        start = time.perf_counter()
        if not _is_real(t):
            raise TypeError(f"t must be a real number in s (got {type(t).__name__})")
        if not isinstance(estimate, StateEstimate):
            raise TypeError(f"estimate must be a StateEstimate (got {type(estimate).__name__})")
        if not isinstance(command, Command):
            raise TypeError(f"command must be a Command (got {type(command).__name__})")
        if not math.isfinite(t):
            return self._fault(t, "non-finite time", start)
        if not _estimate_is_finite(estimate):
            return self._fault(t, "non-finite state estimate", start)
        if not np.isfinite(command.v_xy_des).all():
            return self._fault(t, "non-finite command velocity", start)
        if not _is_rotation(estimate.R):
            return self._fault(t, "non-orthonormal attitude estimate", start)
        if self._needs_reset:
            self.reset(estimate)

        R, q = estimate.R, estimate.q
        p_foot, J, leg_length, r_c, p_z = self._leg_state(q, R)
        leg_length = float(leg_length)
        # (the bound also fails for NaN and inf)
        if not (math.isfinite(leg_length) and float(np.max(np.abs(J))) <= JACOBIAN_LIMIT):
            return self._fault(t, "non-finite leg kinematics", start)
        update = self.phase_machine.update(t, leg_length)
        stance = update.phase == Phase.STANCE
        tau_b_des, tau_des, e_R, _, saturated = self._attitude(R, estimate.omega, self.roll_pitch_des, float(update.phase))

        stance_status, stance_iterations, stance_time_us, propeller_time_us, fallback = QPStatus.NOT_RUN, 0, 0.0, 0.0, False
        polish_failed = False
        if stance:
            h_des = self.params.hfa.h_des if command.h_des is None else float(command.h_des)
            p_z = float(p_z)
            f_cz_des, _, E_sys, _ = self._vertical(p_z, estimate.v[2], h_des)
            f_cz_des, E_sys = float(f_cz_des), float(E_sys)
            leg = self.stance_allocator.solve_unchecked(f_cz_des, tau_des, r_c, R, J)
            tau_m, f_c, tau_leg_alloc, tau_res = leg.tau_m, leg.f_c, leg.tau_leg_alloc, leg.tau_res
            f_cz_cmd, f_cz_scaled = leg.f_cz_cmd, leg.f_cz_scaled
            torque_active, friction_active = leg.torque_bound_active, leg.friction_bound_active
            stance_status, stance_iterations = leg.status, leg.iterations
            stance_time_us = leg.solve_time_us
            fallback = leg.fallback
            polish_failed = leg.polish_failed
            shrink = 1.0
            p_foot_des, q_des = self._p_foot_des, self._q_des  # held
        else:
            p_z, E_sys, f_cz_des, f_cz_cmd, f_cz_scaled = 0.0, 0.0, 0.0, 0.0, False
            torque_active = friction_active = False
            foot = self._foot(estimate.v[0:2], command.v_xy_des, R)
            p_foot_des, q_des = foot[3].copy(), foot[5].copy()  # held from here on once this tick passes the guard
            shrink = float(foot[4])
            tau_m = self._joint_pd(q_des, q, estimate.qd)[0].copy()
            torque_active = bool(np.max(np.abs(tau_m)) >= self.params.robot.limits.tau_max)
            f_c = self._zeros.copy()
            tau_leg_alloc = self._zeros.copy()
            tau_res = self._flight_residual(tau_des, tau_m, R)[0].copy()

        if self.propellers_enabled:
            rotor = self.propeller_allocator.solve_unchecked(tau_res, R)
            thrusts, tau_rotor = rotor.thrusts, rotor.tau_rotor
            propeller_status, propeller_iterations = rotor.status, rotor.iterations
            thrust_active = rotor.thrust_bound_active
            propeller_time_us = rotor.solve_time_us
            fallback = fallback or rotor.fallback
            polish_failed = polish_failed or rotor.polish_failed
        else:
            thrusts, tau_rotor = np.zeros(3), np.zeros(3)
            propeller_status, propeller_iterations, thrust_active = QPStatus.DISABLED, 0, False

        # The last guard covers every number sent or reported (finite inputs so large that a
        # product overflows); the held targets change only on a tick that passes it.
        scalars = (leg_length, p_z, E_sys, f_cz_des, f_cz_cmd, shrink, update.time_in_phase)
        vectors = (tau_m, thrusts, tau_des, tau_b_des, e_R, f_c, tau_leg_alloc, tau_res, tau_rotor, p_foot, p_foot_des, q_des)
        if not (all(math.isfinite(x) for x in scalars) and np.isfinite(np.concatenate(vectors)).all()):
            return self._fault(t, "non-finite intermediate result", start)
        self._p_foot_des, self._q_des = p_foot_des, q_des

        diagnostics = {
            "phase": int(update.phase),
            "time_in_phase": float(update.time_in_phase),
            "touchdown": int(update.touchdown),
            "liftoff": int(update.liftoff),
            "leg_length": leg_length,
            "p_z": p_z,
            "E_sys": E_sys,
            "f_cz_des": f_cz_des,
            "f_cz_cmd": f_cz_cmd,
            "f_c_cmd": f_c,
            "tau_des": tau_des.copy(),
            "tau_b_des": tau_b_des.copy(),
            "e_R": e_R.copy(),
            "tau_leg_alloc": tau_leg_alloc,
            "tau_res": tau_res,
            "tau_rotor": tau_rotor,
            "p_foot": p_foot.copy(),
            "p_foot_des": self._p_foot_des.copy(),
            "q_des": self._q_des.copy(),
            "foot_target_shrink": shrink,
            "stance_qp_status": int(stance_status),
            "stance_qp_iterations": int(stance_iterations),
            "propeller_qp_status": int(propeller_status),
            "propeller_qp_iterations": int(propeller_iterations),
            "torque_bound_active": int(torque_active),
            "friction_bound_active": int(friction_active),
            "thrust_bound_active": int(thrust_active),
            "moment_saturated": int(saturated >= 0.5),
            "f_cz_scaled": int(f_cz_scaled),
            "fault": 0,
            "fault_reason": "",
            "fallback": int(fallback),
            "wall_solve_time_us": stance_time_us + propeller_time_us,
            "wall_stance_qp_time_us": stance_time_us,
            "wall_propeller_qp_time_us": propeller_time_us,
            "wall_step_time_us": (time.perf_counter() - start) * 1e6,
            "polish_failed": int(polish_failed),
        }
        return Actuation(tau_m=tau_m, thrusts=thrusts, diagnostics=diagnostics)

    # ------------------------------------------------------------------ #

    def _fault(self, t, reason: str, start: float) -> Actuation:
        """Safe actuation: zero hip torques, baseline thrust (or zero when disabled)."""
        if not self._warned:
            warnings.warn(
                f"HFAController: {reason} at t={t!r}; sending the safe actuation "
                "(zero hip torques, baseline thrust). Further faults are reported in the diagnostics only.",
                RuntimeWarning,
                stacklevel=3,
            )
            self._warned = True
        zeros = np.zeros(3)
        time_in_phase = self.phase_machine.time_in_phase(t) if math.isfinite(t) else 0.0
        diagnostics = {
            "phase": int(self.phase_machine.phase),
            "time_in_phase": float(time_in_phase),
            "touchdown": 0,
            "liftoff": 0,
            "leg_length": 0.0,
            "p_z": 0.0,
            "E_sys": 0.0,
            "f_cz_des": 0.0,
            "f_cz_cmd": 0.0,
            "f_c_cmd": zeros.copy(),
            "tau_des": zeros.copy(),
            "tau_b_des": zeros.copy(),
            "e_R": zeros.copy(),
            "tau_leg_alloc": zeros.copy(),
            "tau_res": zeros.copy(),
            "tau_rotor": zeros.copy(),
            "p_foot": zeros.copy(),
            "p_foot_des": self._p_foot_des.copy(),
            "q_des": self._q_des.copy(),
            "foot_target_shrink": 1.0,
            "stance_qp_status": int(QPStatus.NOT_RUN),
            "stance_qp_iterations": 0,
            "propeller_qp_status": int(QPStatus.NOT_RUN if self.propellers_enabled else QPStatus.DISABLED),
            "propeller_qp_iterations": 0,
            "torque_bound_active": 0,
            "friction_bound_active": 0,
            "thrust_bound_active": 0,
            "moment_saturated": 0,
            "f_cz_scaled": 0,
            "fault": 1,
            "fault_reason": reason,
            "fallback": 0,
            "wall_solve_time_us": 0.0,
            "wall_stance_qp_time_us": 0.0,
            "wall_propeller_qp_time_us": 0.0,
            "wall_step_time_us": (time.perf_counter() - start) * 1e6,
            "polish_failed": 0,
        }
        return Actuation(tau_m=zeros, thrusts=self._safe_thrusts.copy(), diagnostics=diagnostics)
