"""The sampled-data loop shared by the MPC baselines (`MPCControllerBase`): phase machine, solves, plans, fallbacks."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from hopopt.compiled import built, compile_workspaces, params_key
from hopopt.compiled import compiled as compile_function
from hopopt.hfa.fsm import Phase, PhaseMachine
from hopopt.hfa.planner import HFAPlanner
from hopopt.interface import Actuation, Command, StateEstimate
from hopopt.models._casadi import BufferedFunction
from hopopt.models.rotors import Rotors
from hopopt.mpc.problem import NU, MPCPlan, MPCProblem, SolveResult, SolverStatus, build_problem, leg_jacobians_function
from hopopt.mpc.schedule import ReferenceInputs, SchedulePredictor, build_reference
from hopopt.mpc.settings import MPCSettings
from hopopt.params import Params
from hopopt.timing import ComputeClock, ComputeTiming, load_timing

__all__ = ["MPCControllerBase", "DIAGNOSTIC_KEYS", "DIAGNOSTIC_UNITS"]

# Keys of `Actuation.diagnostics`, identical on every tick.
DIAGNOSTIC_KEYS = (
    "phase", "solved_this_tick", "solve_latency_s", "plan_arrived", "solve_pending",
    "wall_solve_time_us", "wall_build_time_us", "wall_solver_time_us", "solver_iterations",
    "solver_status", "objective",
    "fallback", "fallbacks_total", "solver_failed", "late_solution", "late_solutions_total", "failed_solves_total",
    "solves_total", "wall_compute_time_us",
    "f_c_cmd", "tau_des", "thrust_cmd", "torque_saturated", "horizon_s", "n_stance_steps",
    "time_to_phase_end_s", "predicted_apex_height", "ground_height", "plan_age_s",
)  # fmt: skip

# Units of the diagnostics as logged (`hopopt.sim.units`).
DIAGNOSTIC_UNITS = {
    "phase": "code", "solved_this_tick": "flag", "solve_latency_s": "s", "plan_arrived": "flag", "solve_pending": "flag",
    "wall_solve_time_us": "us", "wall_build_time_us": "us", "wall_solver_time_us": "us", "solver_iterations": "count",
    "solver_status": "code", "objective": "1", "fallback": "flag", "fallbacks_total": "count", "solver_failed": "flag",
    "late_solution": "flag", "late_solutions_total": "count", "failed_solves_total": "count", "solves_total": "count",
    "wall_compute_time_us": "us", "f_c_cmd": "N", "tau_des": "N m", "thrust_cmd": "N", "torque_saturated": "flag",
    "horizon_s": "s", "n_stance_steps": "count", "time_to_phase_end_s": "s", "predicted_apex_height": "m",
    "ground_height": "m", "plan_age_s": "s",
}  # fmt: skip


class MPCControllerBase:
    """The sampled-data loop of the MPC baselines (`Controller` protocol): phase machine, solves, fallbacks.

    `step(t, estimate, command)` runs at `rate_hz` (`loop.rate_hz`). A solve
    is due on the first tick, then every 1 / `loop.solve_rate_hz` s, on the
    tick where the phase machine switches (`loop.solve_on_phase_change`) and
    whenever the held plan's phase at `t` disagrees with the phase machine (a
    schedule mismatch). Between solves the held plan's interval at `t` is
    applied (its contact force re-mapped through the current Jacobian).

    Timing (`hopopt.timing`): the solver runs beside the loop. A solve
    started on the tick at t_s from that tick's estimate takes the latency
    the controller's `ComputeClock` gives (a seeded draw of `timing.solve` in
    `modeled` mode, the measured wall time in `wallclock` mode); its plan is
    used from the first tick at or after t_s + latency, the previous plan
    until then. One solve at a time: a solve that falls due while another is
    running starts on the first tick after that one has finished. Deadline
    policy: a solve whose latency exceeds `loop.solve_deadline_ms` is
    abandoned at t_s + deadline, its plan is never applied (`late_solution`
    on that tick, a fallback), and the next solve may start from then; its
    iterate still warm-starts the next solve. With zero latency (the
    stability analysis' `ZERO_TIMING`) a plan is used on the tick it was
    solved, as a synchronous loop would.

    Actuation:

    * stance (phase machine): tau_m = -J(q)^T R^T f_c (`eq:leg_mapping`) from
      the plan's contact force, the force scaled down whole if a torque would
      exceed tau_max (reported in `torque_saturated`; the QP's first-interval
      torque rows use the same measured J and R, so this only acts on held or
      fallback plans);
    * flight: the HFA's flight foot placement (`eq:s2s_raibert` target, IK,
      joint PD; `hopopt.hfa.planner`);
    * thrusts: the plan's, clipped to [0, t_max] (the QP bounds them already).

    Fallback: a failed solve (status other than solved, or non-finite) or a
    late one (latency above `loop.solve_deadline_ms`) is not applied: the
    previous plan's interval at `t` is ("the previous solution's next step");
    without a previous plan, the safe allocation: the HFA vertical law
    `eq:push_impedance_energy` straight up in stance, T_base / 3 per rotor.
    Each such tick sets `fallback` and is counted in `fallbacks_total`. So
    does a stance tick whose held plan still says flight while the touchdown
    solve is running (the safe allocation then). A non-finite estimate gives
    zero hip torques and T_base / 3, also as a fallback.

    Diagnostics (`DIAGNOSTIC_KEYS`, the same keys on every tick): `phase` (1
    stance, 0 flight); `solved_this_tick` (a solve started); `solve_latency_s`
    (its latency from the clock, 0 on other ticks); `plan_arrived` (a plan
    became the held plan on this tick); `solve_pending` (a solve is running
    after this tick); `solver_iterations`; `solver_status` (`SolverStatus`
    codes, -1 on ticks that did not solve); `objective`; `fallback`,
    `fallbacks_total`; `solver_failed` (a solve started on this tick failed),
    `failed_solves_total`; `late_solution` (a solve was abandoned at its
    deadline on this tick), `late_solutions_total`; `solves_total`; the
    measured wall times, which are not used by the loop in `modeled` mode and
    differ from machine to machine: `wall_solve_time_us` (the whole MPC
    update of this tick: schedule, reference, linearization, QP or NLP, plan;
    0 on ticks that did not solve), split into `wall_build_time_us` and
    `wall_solver_time_us`, and `wall_compute_time_us` (this step());
    `f_c_cmd` (3,) N W (zero in flight), `tau_des` (3,) N m W (the
    applied first interval's moment about the CoM, r_c x f_c + M_t t),
    `thrust_cmd` (3,) N; `torque_saturated`; `horizon_s`, `n_stance_steps`,
    `time_to_phase_end_s`, `predicted_apex_height` (m above ground) of the
    last schedule; `ground_height` (m); `plan_age_s`.

    Subclasses implement `_solve(problem, t) -> SolveResult` and set `name`
    and `timing_name` (the entry of `configs/timing.toml`).

    `compiled` (default True): the CasADi Functions evaluated numerically in
    the loop (the HFA planner's and phase machine's, the schedule template,
    the leg Jacobians, the convex MPC's horizon linearization) run compiled
    to C (`hopopt.compiled`; the same numbers, in a fraction of the time);
    False, no C compiler, or `HOPOPT_NO_JIT=1`: CasADi's interpreter. Their
    graphs are built once per parameter set and settings in a process.
    """

    name = "mpc"
    timing_name = "mpc"
    diagnostic_units = DIAGNOSTIC_UNITS

    def __init__(
        self, params: Params, settings: MPCSettings | None = None, timing: ComputeTiming | None = None, compiled: bool = True
    ):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not isinstance(compiled, bool):
            raise TypeError(f"compiled must be a bool (got {type(compiled).__name__})")
        self.compiled = compiled
        if settings is None:
            from hopopt.mpc.settings import load_settings

            settings = load_settings()
        if not isinstance(settings, MPCSettings):
            raise TypeError(f"settings must be MPCSettings (got {type(settings).__name__})")
        if settings.loop.plan_foot_placement:
            raise ValueError(
                "loop.plan_foot_placement: the MPC baselines do not plan foot placement; "
                "set it to false (flight foot placement is the HFA's eq:s2s_raibert rule)"
            )
        self.params = params
        self.settings = settings
        self.timing = load_timing(self.timing_name) if timing is None else timing
        if not isinstance(self.timing, ComputeTiming):
            raise TypeError(f"timing must be a hopopt.timing.ComputeTiming (got {type(self.timing).__name__})")
        self.clock = ComputeClock(self.timing)  # the simulator binds the run's clock (bind_clock)
        self.rate_hz: float = settings.loop.rate_hz
        self.solve_period = 1.0 / settings.loop.solve_rate_hz
        self.planner = HFAPlanner(params, compiled=compiled)
        self.leg = self.planner.leg
        self.fsm = PhaseMachine(params)
        compile_workspaces(self.fsm, compiled)
        self.predictor = SchedulePredictor(params, settings, compiled=compiled)
        self._leg_jacobians = {}
        for phase in (0, 1):
            N = settings.horizon_steps(phase)
            function = built("mpc_leg_jacobians", f"{params_key(params)}|{N}", lambda N=N: leg_jacobians_function(self.leg, N))
            self._leg_jacobians[phase] = BufferedFunction(compile_function(function, compiled))
        self._leg_state = self.planner.buffered("hfa_leg_state")
        self._foot_target = self.planner.buffered("hfa_foot_target")
        self._joint_pd = self.planner.buffered("hfa_flight_joint_pd")
        self._vertical = self.planner.buffered("hfa_vertical_force")
        self.rotors = Rotors(params)
        self.reset_counters()
        self.ground_height = settings.loop.initial_ground_height
        self.last_problem: MPCProblem | None = None

    # ------------------------------------------------------------------ #

    def reset_counters(self) -> None:
        self.plan: MPCPlan | None = None
        self.warm: MPCPlan | None = None
        self.next_solve_time = -math.inf
        self.counts = {"fallbacks": 0, "late": 0, "failed": 0, "solves": 0}
        self._last_phase: int | None = None
        self._last_attempt_failed = False
        self._pending: _PendingSolve | None = None  # the solve running beside the loop
        self._solve_wanted = False  # a solve fell due while another was running

    def bind_clock(self, clock: ComputeClock) -> None:
        """Use this run's `ComputeClock` for the solve latencies (the simulator calls it before `reset`)."""
        if not isinstance(clock, ComputeClock):
            raise TypeError(f"clock must be a hopopt.timing.ComputeClock (got {type(clock).__name__})")
        self.clock = clock

    def reset(self, estimate: StateEstimate) -> None:
        """Restart: phase from the leg length, counters and warm starts cleared, ground height from the foot if in stance."""
        self.reset_counters()
        self._reset_solver()
        self.ground_height = self.settings.loop.initial_ground_height
        if estimate.is_finite():
            out = self._leg_state(estimate.q, estimate.R)
            self.fsm.reset(leg_length=float(out[2]))
            if self.fsm.phase == Phase.STANCE:
                self.ground_height = float(estimate.p[2] - out[4])
        else:
            self.fsm.reset()

    # ------------------------------------------------------------------ #

    def _h_des(self, command: Command) -> float:
        return self.params.hfa.h_des if command.h_des is None else float(command.h_des)

    def build(self, t: float, estimate: StateEstimate, command: Command, phase: int, leg_out) -> MPCProblem:
        """The problem of a solve at time t from the estimate (public so tests and benchmarks can call it)."""
        params = self.params
        l0, delta_td = params.robot.l0, params.hfa.delta_td
        p_foot, J_now, r_c, z_above_foot = (np.array(leg_out[i]) for i in (0, 1, 3, 4))
        h_des = self._h_des(command)
        R = estimate.R
        yaw = math.atan2(R[1, 0], R[0, 0])
        # World yaw rate of a body rate omega: e_z . (R omega).
        yaw_rate = float((R @ estimate.omega)[2])
        v_des = command.v_xy_des
        target_now = self._foot_target(estimate.v[:2], v_des, R)
        p_td_now = np.array(target_now[3])
        target_later = self._foot_target(v_des, v_des, _rz(yaw))
        p_td_later = np.array(target_later[3])

        def heights(p_target, R_td):
            """CoM heights at the phase machine's touchdown (leg at l0 - Delta_td along the target, attitude R_td) and at liftoff (l0)."""
            r = R_td @ p_target  # CoM to foot, world frame, leg at l0
            offset = float(np.hypot(r[0], r[1]))
            return (
                max(-r[2] * (l0 - delta_td) / l0, 1e-3),
                math.sqrt(max(l0**2 - offset**2, 1e-6)),
            )

        if phase == Phase.STANCE:
            z = float(z_above_foot)
            offset_now = float(np.hypot(r_c[0], r_c[1]))
            lo_now = math.sqrt(max(l0**2 - offset_now**2, 1e-6))
            foot_now = estimate.p + r_c
        else:
            z = float(estimate.p[2] - self.ground_height)
            lo_now = l0
            foot_now = np.array([estimate.p[0], estimate.p[1], self.ground_height])
        # The next touchdown: in flight, the foot target now at the current attitude
        # (a tilted trunk lands lower); from stance, the command's target upright.
        td_height, lo_next = heights(p_td_now, R) if phase == Phase.FLIGHT else heights(p_td_later, _rz(yaw))
        schedule = self.predictor.predict(int(phase), z, float(estimate.v[2]), h_des, lo_now, td_height, lo_next)
        inputs = ReferenceInputs(
            p0=estimate.p, v0=estimate.v, yaw0=yaw, yaw_rate0=yaw_rate, v_xy_des=np.asarray(v_des, float),
            ground_height=self.ground_height, foot_now=foot_now, p_foot_td_now=p_td_now, p_foot_td_later=p_td_later,
        )  # fmt: skip
        reference = build_reference(schedule, inputs, params, h_des)
        N = schedule.N
        J_out = self._leg_jacobians[int(phase)](reference.p_foot_body.T)
        J_pred = np.asarray(J_out[0]).reshape(3, N, 3).transpose(1, 0, 2).copy()
        bad = (np.asarray(J_out[1]).ravel() < 0) | ~np.isfinite(J_pred).all(axis=(1, 2))
        if bad.any():
            # A predicted foot outside the workspace (the reference CoM has moved far
            # from the foot): its IK is clamped and J may be singular. Use the leg
            # straight below at the same length instead, a bound that stays finite.
            feet = reference.p_foot_body.copy()
            lengths = np.clip(np.linalg.norm(feet[bad], axis=1), 0.6 * l0, l0)
            feet[bad] = np.column_stack([np.zeros((bad.sum(), 2)), -lengths])
            J_out = self._leg_jacobians[int(phase)](feet.T)
            J_pred = np.asarray(J_out[0]).reshape(3, N, 3).transpose(1, 0, 2).copy()
        return build_problem(params, self.settings, schedule, reference, int(phase), estimate, J_now, J_pred, h_des)

    def _solve(self, problem: MPCProblem, t: float) -> SolveResult:
        raise NotImplementedError

    def _reset_solver(self) -> None:
        """Drop the solver's warm-start state (subclasses)."""

    def _safe_inputs(self, phase: int, leg_out, estimate: StateEstimate, command: Command) -> np.ndarray:
        u = np.zeros(NU)
        u[3:] = self.params.robot.limits.T_base / 3.0
        if phase == Phase.STANCE:
            f = self._vertical(float(leg_out[4]), float(estimate.v[2]), self._h_des(command))
            u[2] = float(f[0])
        return u

    def _start_solve(self, t: float, estimate: StateEstimate, command: Command, phase: int, leg_out, diag: dict) -> None:
        """Build and solve from this tick's estimate; the outcome is used at t + the clock's latency (`_collect`)."""
        wall_start = time.perf_counter()
        problem = self.build(t, estimate, command, phase, leg_out)
        build_us = (time.perf_counter() - wall_start) * 1e6
        self.last_problem = problem
        result = self._solve(problem, t)
        # The whole MPC update: schedule, reference, linearization, QP/NLP, plan.
        solve_us = (time.perf_counter() - wall_start) * 1e6
        latency = self.clock.solve_latency(solve_us * 1e-6)
        deadline = 1e-3 * self.settings.loop.solve_deadline_ms
        self.counts["solves"] += 1
        self.next_solve_time = t + self.solve_period
        ok = result.plan is not None and result.status == SolverStatus.SOLVED
        if result.plan is not None:
            self.warm = result.plan  # the next solve starts after this one ends, from its iterate
        if not ok:
            self.counts["failed"] += 1
        late = latency > deadline
        self._pending = _PendingSolve(result.plan if ok else None, ok, late, t + (deadline if late else latency))
        diag.update(
            solved_this_tick=True, solve_latency_s=latency, wall_solve_time_us=solve_us, wall_build_time_us=build_us,
            wall_solver_time_us=result.solve_time_us, solver_iterations=result.iterations, solver_status=result.status,
            objective=result.objective, solver_failed=not ok,
            horizon_s=problem.schedule.horizon_s, n_stance_steps=int(problem.schedule.stance.sum()),
            time_to_phase_end_s=problem.schedule.time_to_next_event(),
            predicted_apex_height=float(problem.schedule.apex_heights[0]) if problem.schedule.apex_heights.size else math.nan,
        )  # fmt: skip

    def _collect(self, t: float, diag: dict) -> bool:
        """Take the running solve's outcome if it is ready at t; True when it cannot be used (a fallback tick)."""
        pending = self._pending
        if pending is None or t < pending.t_ready - 1e-12:
            return False
        self._pending = None
        self._last_attempt_failed = not pending.ok
        if pending.late:
            self.counts["late"] += 1
            diag["late_solution"] = True
            return True
        if not pending.ok:
            return True
        self.plan = pending.plan
        diag["plan_arrived"] = True
        return False

    def step(self, t: float, estimate: StateEstimate, command: Command) -> Actuation:
        """One control tick (see the class docstring)."""
        tick_start = time.perf_counter()
        limits = self.params.robot.limits
        diag = {key: 0 for key in DIAGNOSTIC_KEYS}
        if not isinstance(estimate, StateEstimate):
            raise TypeError(f"estimate must be a StateEstimate (got {type(estimate).__name__})")
        if not isinstance(command, Command):
            raise TypeError(f"command must be a Command (got {type(command).__name__})")
        if not estimate.is_finite() or not math.isfinite(t):
            self.counts["fallbacks"] += 1
            thrusts = np.full(3, limits.T_base / 3.0)
            diag.update(phase=int(self.fsm.phase), fallback=True, solver_status=SolverStatus.NOT_SOLVED_THIS_TICK)
            return self._finish(np.zeros(3), thrusts, np.zeros(3), np.zeros(3), diag, tick_start)
        leg_out = self._leg_state(estimate.q, estimate.R)
        update = self.fsm.update(t, float(leg_out[2]))
        phase = int(update.phase)
        if phase == Phase.STANCE:
            # The stance foot is on the ground: anchor the ground height there.
            self.ground_height = float(estimate.p[2] - leg_out[4])
        phase_changed = self._last_phase is not None and phase != self._last_phase
        self._last_phase = phase
        fallback = self._collect(t, diag)  # a solve that finished by t replaces the held plan first
        mismatch = self.plan is not None and bool(self.plan.stance[self.plan.index_at(t)]) != (phase == Phase.STANCE)
        due = (
            t >= self.next_solve_time - 1e-9
            or (phase_changed and self.settings.loop.solve_on_phase_change)
            # A schedule mismatch re-solves at once, unless the last attempt failed
            # (then the periodic solve retries: a failure is not retried every tick).
            or (mismatch and not self._last_attempt_failed)
        )
        diag.update(
            solver_status=SolverStatus.NOT_SOLVED_THIS_TICK, solver_iterations=0, solve_latency_s=0.0,
            wall_solve_time_us=0.0, wall_build_time_us=0.0, wall_solver_time_us=0.0,
        )  # fmt: skip
        self._solve_wanted = self._solve_wanted or due
        if self._solve_wanted and self._pending is None:
            self._solve_wanted = False
            self._start_solve(t, estimate, command, phase, leg_out, diag)
            fallback = self._collect(t, diag) or fallback  # a zero-latency plan is used on its own tick
        elif self.last_problem is not None:
            sch = self.last_problem.schedule
            diag.update(
                horizon_s=sch.horizon_s, n_stance_steps=int(sch.stance.sum()), time_to_phase_end_s=sch.time_to_next_event(),
                predicted_apex_height=float(sch.apex_heights[0]) if sch.apex_heights.size else math.nan,
            )  # fmt: skip
        diag["solve_pending"] = self._pending is not None
        plan_matches = self.plan is not None and bool(self.plan.stance[self.plan.index_at(t)]) == (phase == Phase.STANCE)
        if self.plan is not None and (plan_matches or phase == Phase.FLIGHT):
            u = self.plan.inputs_at(t)
            diag["plan_age_s"] = t - self.plan.t_solve
        else:
            u = self._safe_inputs(phase, leg_out, estimate, command)
            fallback = True
            diag["plan_age_s"] = math.nan
        if fallback:
            self.counts["fallbacks"] += 1
        J_now, r_c = np.array(leg_out[1]), np.array(leg_out[3])
        if phase == Phase.STANCE:
            f_c = u[:3].copy()
            tau = -J_now.T @ (estimate.R.T @ f_c)
            # Beyond the QP's tolerance only for a fresh solve (its first interval's rows
            # use this J and R); a held or fallback plan may ask more. The force is then
            # scaled down whole, keeping its direction (clipping each torque alone would
            # turn the force and add a moment nobody planned).
            excess = float(np.max(np.abs(tau))) / limits.tau_max
            saturated = excess > 1.0 + 1e-6
            if excess > 1.0:
                f_c /= excess
                tau /= excess
        else:
            f_c = np.zeros(3)
            target = self._foot_target(estimate.v[:2], command.v_xy_des, estimate.R)
            tau = np.array(self._joint_pd(np.array(target[5]), estimate.q, estimate.qd)[0])
            saturated = False
        thrusts = np.clip(u[3:], 0.0, limits.t_max)
        # The first interval's moment about the CoM (eq:srb_wrench, world frame): what the plan asks of leg and rotors.
        tau_des = np.cross(r_c, f_c) + (estimate.R @ self.rotors.moment_map_body) @ thrusts
        diag.update(phase=phase, fallback=fallback, torque_saturated=saturated, ground_height=self.ground_height)
        return self._finish(tau, thrusts, f_c, tau_des, diag, tick_start)

    def _finish(self, tau, thrusts, f_c, tau_des, diag, tick_start) -> Actuation:
        diag.update(
            f_c_cmd=np.asarray(f_c, dtype=float).copy(), tau_des=np.asarray(tau_des, dtype=float), thrust_cmd=thrusts.copy(),
            fallbacks_total=self.counts["fallbacks"], late_solutions_total=self.counts["late"],
            failed_solves_total=self.counts["failed"], solves_total=self.counts["solves"],
            wall_compute_time_us=(time.perf_counter() - tick_start) * 1e6,
        )  # fmt: skip
        for key in ("solved_this_tick", "plan_arrived", "solve_pending", "solver_failed", "late_solution", "fallback", "torque_saturated"):
            diag[key] = bool(diag[key])
        return Actuation(tau_m=np.asarray(tau, dtype=float), thrusts=np.asarray(thrusts, dtype=float), diagnostics=diag)


@dataclass(frozen=True)
class _PendingSolve:
    """A solve running beside the loop: its plan (None when failed), outcome, and when it is ready (s)."""

    plan: MPCPlan | None
    ok: bool
    late: bool  # latency above the deadline: abandoned at t_ready = t_solve + deadline
    t_ready: float


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

