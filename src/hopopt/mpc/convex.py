"""Convex SRB-MPC baseline: the SRB linearized along the predicted reference, one ProxSuite QP per solve.

This is the *coupled* alternative the paper argues against (`eq:stance_force_qp`
and `eq:prop_residual_lsq` are a hierarchy; here leg and rotors share one
optimization): contact force and rotor thrusts of every step of the horizon
are decided together and the first step is applied directly.

Problem (shared with the NMPC, built by `build_problem`):

* **Grid and schedule**: `hopopt.mpc.schedule` (three predicted phases,
  `schedule.stance_steps` intervals per stance and `flight_steps` per flight,
  N = 22 from stance and 20 from flight by default; phase boundaries on nodes).
* **Dynamics**: `SRBModel` (`eq:srb_wrench`, `eq:srb_trans`, `eq:srb_rot`, no
  propeller drag, as in the paper), linearized about the reference of
  `build_reference` at each interval (in the style of convex MPC for legged
  robots): error state x = (dp, dv, dtheta, domega) (R = R_ref exp(dtheta)),
  x_{k+1} = A_k x_k + B_k (u_k - u_ref_k) + d_k, with the defect d_k of the
  nonlinear RKMK4 `srb_step` from the reference (the reference need not be
  dynamically consistent). (A_k, B_k) is the exact zero-order-hold
  discretization of `srb_linearization` by default, or the Jacobian of
  `srb_step` itself (`convex.discretization`, see `ConvexSRBMPC`). The moment
  arm r_c is the reference one (CoM to the predicted stance foot), a
  parameter of the linearization.
* **Decision variables**: the contact force f_c (3,) N in W (on the body) in
  every predicted stance interval and the rotor thrusts t (3,) N in every
  interval; f_c is identically zero in predicted flight (no variable), so each
  horizon layout has a fixed size (114 variables from stance, 84 from flight).
* **Constraints** (per interval, inputs only): unilateral contact
  f_z >= f_z_min; the friction disk as an inscribed polygon of
  `constraints.friction_polygon_sides` sides (radius lost 1 - cos(pi / n),
  7.6 % for 8), about the world vertical (the controller knows no terrain
  normal); hip torques |J^T R^T f_c|_inf <= tau_max through the 3-RSR Jacobian
  at the predicted foot position (`eq:leg_mapping`; for the first interval
  the measured q and R, so the applied torque satisfies it to the QP
  tolerance); thrust bounds thrust_min <= t_i <= t_max; the collective limit
  sum t_i <= T_max when it can bind (3 t_max > T_max; with Table I's numbers,
  30 N < 30.17 N, it cannot and is left out).
* **Cost** (named terms, weights in `[weights]` of `configs/mpc.toml`):
  attitude (roll/pitch of dtheta), angular_velocity, yaw_rate, velocity
  (horizontal, against the command), height and vertical_velocity (against the
  vertical template), apex_height (at each predicted apex, against h_des),
  liftoff_height (at each predicted liftoff, the leg-at-l0 height: keeps the
  plan consistent with the schedule), effort (force_horizontal,
  force_vertical against the template force, thrust against T_base / 3);
  state weights at the last node scaled by terminal_factor.

The QP is condensed (states eliminated by the linear recursion), dense, its
variables scaled (forces in units of m g), solved by ProxSuite's dense backend
with box constraints; one workspace per horizon layout, allocated once and
warm-started from its previous solution. The QP data (H, g, C, l, u, boxes)
are the CasADi Functions of `hopopt.mpc.condensed`, which the onboard twin
(`hopopt codegen --controller mpc`) exports to C; `ConvexSRBMPC.qp_data_numpy`
keeps the numpy construction as the reference. Tolerances: `convex.eps_abs`
(default 1e-6, in the scaled variables) and `convex.eps_rel` (0).

`ConvexMPCController` wraps it into the `Controller` protocol; the sampled
loop, the phase machine, flight foot placement and fallbacks are in
`MPCControllerBase` (`hopopt.mpc.loop`), shared with the NMPC; the problem's
data and `build_problem` are in `hopopt.mpc.problem` (re-exported here).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import proxsuite

from hopopt.compiled import built, params_key
from hopopt.compiled import compiled as compile_function
from hopopt.hfa.fsm import Phase
from hopopt.models import so3
from hopopt.models._casadi import BufferedFunction
from hopopt.models.srb import SRBModel
from hopopt.mpc.loop import DIAGNOSTIC_KEYS, MPCControllerBase
from hopopt.mpc.condensed import qp_data_function
from hopopt.mpc.problem import (
    NU,
    NX,
    MPCPlan,
    MPCProblem,
    SolveResult,
    SolverStatus,
    build_problem,
    friction_polygon,
)
from hopopt.mpc.settings import ConvexSolverSettings, MPCSettings
from hopopt.params import Params
from hopopt.timing import ComputeTiming

__all__ = [
    "SolverStatus",
    "MPCProblem",
    "MPCPlan",
    "SolveResult",
    "QPData",
    "ConvexSRBMPC",
    "zoh_discretize",
    "MPCControllerBase",
    "ConvexMPCController",
    "build_problem",
    "friction_polygon",
    "horizon_linearization_function",
    "interval_linearization_function",
    "DIAGNOSTIC_KEYS",
]

# Error-state layout (as `hopopt.models.srb.STATE_NAMES`).
_P, _V, _TH, _W = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def horizon_linearization_function(model: SRBModel, N: int, exact: bool = False) -> ca.Function:
    """`mpc_horizon_linearization`: linearization and defects of the SRB at N reference intervals, one call.

    Inputs, stacked horizontally over k: p, v, omega, f_c, t, r_c (3, N); R
    (3, 3N); dt (1, N); and the next reference nodes p_next, v_next,
    omega_next (3, N), R_next (3, 3N). Outputs A (12, 12N), B (12, 6N): with
    `exact`, the Jacobians of `srb_step` (discrete); otherwise the continuous
    `srb_linearization` at node k (to be discretized, `zoh_discretize`). d
    (12, N): the nonlinear `srb_step` from reference node k with the
    reference input, in the error coordinates of node k+1 (rotation part
    log(R_next^T R_step)).
    """
    single = interval_linearization_function(model, exact)
    names = single.name_in()
    # A serial map of the single-interval Function: evaluated in a loop, not inlined N times.
    mapped = single.map(N, "serial")
    args = mapped.mx_in()
    # Expanded to one SX Function: no MX call overhead per evaluation, C-exportable as is.
    return ca.Function("mpc_horizon_linearization", args, mapped.call(args), names, ["A", "B", "d"]).expand()


def interval_linearization_function(model: SRBModel, exact: bool = False) -> ca.Function:
    """`mpc_interval_linearization`: one interval of `horizon_linearization_function` (inputs (3, 1), (3, 3), scalar dt)."""
    step = model.functions["srb_step"]
    lin = model.functions["srb_step_linearization" if exact else "srb_linearization"]
    p, v, omega, f_c, t, r_c = (ca.SX.sym(n, 3) for n in ("p", "v", "omega", "f_c", "t", "r_c"))
    R = ca.SX.sym("R", 3, 3)
    dt = ca.SX.sym("dt")
    p1, v1, omega1 = (ca.SX.sym(n, 3) for n in ("p_next", "v_next", "omega_next"))
    R1 = ca.SX.sym("R_next", 3, 3)
    A, B = lin(p, v, R, omega, f_c, t, r_c, dt) if exact else lin(p, v, R, omega, f_c, t, r_c)
    p_s, v_s, R_s, omega_s = step(p, v, R, omega, f_c, t, r_c, dt)
    d = ca.vertcat(p_s - p1, v_s - v1, so3.log_sx(R1.T @ R_s), omega_s - omega1)
    names = ["p", "v", "R", "omega", "f_c", "t", "r_c", "dt", "p_next", "v_next", "R_next", "omega_next"]
    single = ca.Function(
        "mpc_interval_linearization",
        [p, v, R, omega, f_c, t, r_c, dt, p1, v1, R1, omega1],
        [ca.densify(A), ca.densify(B), ca.densify(d)],
        names,
        ["A", "B", "d"],
        {"cse": True},
    )
    return single


def _mapped_horizon_linearization(single: ca.Function, N: int) -> ca.Function:
    """`mpc_horizon_linearization` as a serial map of a (compiled) single-interval Function, not expanded.

    For the compiled evaluation: the same numbers as the expanded SX
    Function (the same operations per interval), the compiler sees one
    interval (about 1 s to compile instead of 20-30 s for the N-fold
    expansion) and the map's loop runs in CasADi's C++ (about 2.5x the
    expanded C's time, a seventh of the interpreter's).
    """
    mapped = single.map(N, "serial")
    args = mapped.mx_in()
    return ca.Function("mpc_horizon_linearization", args, mapped.call(args), single.name_in(), ["A", "B", "d"])


def _hstack3(M: np.ndarray) -> np.ndarray:
    """(K, 3, 3) -> (3, 3K) horizontal stack."""
    return M.transpose(1, 0, 2).reshape(3, -1)


# --------------------------------------------------------------------------- #
# The convex MPC
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class QPData:
    """One QP as passed to ProxSuite: min 1/2 x^T H x + g^T x, l <= C x <= u, l_box <= x <= u_box; u_qp = scale * x."""

    H: np.ndarray
    g: np.ndarray
    C: np.ndarray
    l: np.ndarray
    u: np.ndarray
    l_box: np.ndarray
    u_box: np.ndarray
    scale: np.ndarray


class _QPWorkspace:
    """The ProxSuite QP and buffers of one horizon layout (one starting phase), allocated once.

    Variable layout: for each interval k, f_c (3) if the interval is in
    stance, then the thrusts (3). Inequality rows: for each stance interval,
    the friction polygon (sides) and the hip torques (3); for every interval
    the collective thrust (1) when 3 t_max > T_max (otherwise implied by the
    per-rotor bounds and left out).
    """

    def __init__(self, stance: np.ndarray, n_sides: int, collective_rows: bool, solver: ConvexSolverSettings, force_scale: float):
        self.stance = np.asarray(stance, dtype=bool)
        self.N = N = self.stance.size
        self.n_sides = n_sides
        self.collective_rows = collective_rows
        cols, sel, start = [], [], 0
        for k in range(N):
            mask = np.array([True] * 6) if self.stance[k] else np.array([False, False, False, True, True, True])
            cols.append(np.arange(start, start + int(mask.sum())))
            sel.append(mask)
            start += int(mask.sum())
        self.cols, self.sel = cols, sel
        self.col_end = np.array([c[-1] + 1 for c in cols])
        self.col_start = np.array([c[0] for c in cols])
        # Columns of B feeding interval k's variables: all six in stance, the thrusts in flight.
        self.b_cols = [slice(0, 6) if self.stance[k] else slice(3, 6) for k in range(N)]
        self.n = start
        self.diag = np.diag_indices(self.n)
        # Full (N * 6) index of every QP variable, to scatter the solution back.
        self.full_index = np.concatenate([NU * k + np.flatnonzero(sel[k]) for k in range(N)])
        rows, r = [], 0
        for k in range(N):
            entry = {}
            if self.stance[k]:
                entry["friction"] = slice(r, r + n_sides)
                entry["torque"] = slice(r + n_sides, r + n_sides + 3)
                r += n_sides + 3
            if collective_rows:
                entry["collective"] = r
                r += 1
            rows.append(entry)
        self.rows = rows
        self.n_in = r
        self.G = np.zeros((N + 1, NX, self.n))
        self.L = np.zeros((N, NX, self.n))
        self.res = np.zeros((N, NX))
        # Node groups [first, last) for the blocked Hessian products (see `ConvexSRBMPC.condense`).
        groups, first = [], 0
        while first < N:
            last = first + 1
            while last < N and (last + 1 - first) * NX * self.col_end[last] ** 2 < 2**18:
                last += 1
            groups.append((first, last))
            first = last
        self.groups = groups
        self.c = np.zeros((N + 1, NX))
        self.H = np.zeros((self.n, self.n))
        self.g = np.zeros(self.n)
        self.C = np.zeros((self.n_in, self.n))
        self.l = np.zeros(self.n_in)
        self.u = np.zeros(self.n_in)
        self._input_slot = np.concatenate([np.flatnonzero(sel[k]) for k in range(N)])
        self.scale = np.where(self._input_slot < 3, force_scale, 1.0)
        self.solver_settings = solver
        self.initial_guess = {
            "none": proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS,
            "previous_result": proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT,
            "shifted_plan": proxsuite.proxqp.InitialGuess.WARM_START,
        }[solver.warm_start]
        self.allocate()

    def allocate(self) -> None:
        """A new ProxSuite QP of this layout (at construction, and on a controller reset: a run
        must not start from the previous run's solver state)."""
        qp = proxsuite.proxqp.dense.QP(self.n, 0, self.n_in, True)
        qp.settings.eps_abs = self.solver_settings.eps_abs
        qp.settings.eps_rel = self.solver_settings.eps_rel
        qp.settings.max_iter = self.solver_settings.max_iter
        qp.settings.verbose = False
        # The QP is feasible by construction (f_c = 0 and any thrust in its box meet
        # every row) and strictly convex: ProxSuite's infeasibility tests (1e-4 by
        # default) can only misfire, as they did on stiff stance problems; 1e-12
        # keeps them from ending a solve early.
        qp.settings.eps_primal_inf = 1e-12
        qp.settings.eps_dual_inf = 1e-12
        # The first solve of a new workspace has no previous result to start from.
        qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
        self.qp = qp
        self.initialized = False

    def solved_once(self) -> None:
        """After the first solve: switch to the configured warm start."""
        self.qp.settings.initial_guess = self.initial_guess

    def input_weight_index_map(self, weights: np.ndarray) -> np.ndarray:
        """The (6,) input weights spread over the QP variables."""
        return weights[self._input_slot]


class ConvexSRBMPC:
    """The condensed QP of the convex SRB-MPC for one parameter set and settings; owns its ProxSuite workspaces.

    `solve(problem, warm=None, t_solve=0) -> SolveResult`. One ProxSuite dense
    QP with box constraints per horizon layout (the horizon starting in
    stance or in flight have different, fixed, variable counts), allocated in
    the constructor and re-used; each solve updates its data and warm-starts
    it (`convex.warm_start`: "previous_result" is ProxSuite's own previous
    primal-dual solution, "shifted_plan" the previous plan's inputs at the new
    intervals' times, "none" a cold start).

    Discretization (`convex.discretization`): "zoh" takes the continuous
    linearization `srb_linearization` at each reference node and discretizes
    it exactly for a zero-order hold (matrix exponential of the augmented
    system, Taylor series of order 5: A_c is nearly nilpotent (the chain
    omega -> theta -> v -> p), the terms left out are below 1e-7); it differs
    from the Jacobian of the nonlinear RKMK4 step by O(dt^2) per step (the
    reference state moves within the step), about 0.3 % of the per-step
    change (A_d - I, B_d) at the 7 ms stance steps (the defects d_k still come
    from the nonlinear step). "exact" differentiates `srb_step` itself
    (`srb_step_linearization`), exact to round-off but about 10x slower to
    evaluate (17.6k CasADi operations per interval).

    The linearization Functions are built once per parameter set and horizon
    in a process (`hopopt.compiled.built`) and, with `compiled=True`,
    evaluated compiled to C (`hopopt.compiled.compiled`).
    """

    def __init__(self, params: Params, settings: MPCSettings, compiled: bool = False):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not isinstance(settings, MPCSettings):
            raise TypeError(f"settings must be MPCSettings (got {type(settings).__name__})")
        self.params = params
        self.settings = settings
        key = params_key(params)
        self.model = built("srb_model_no_drag", key, lambda: SRBModel(params, propeller_drag=False))
        limits = params.robot.limits
        self.collective_rows = 3.0 * limits.t_max > limits.T_max
        self.n_sides = settings.constraints.friction_polygon_sides
        self.exact = settings.convex.discretization == "exact"
        self._lin: dict[int, BufferedFunction] = {}
        self._work: dict[int, _QPWorkspace] = {}
        self._qp: dict[int, BufferedFunction] = {}
        n_s, n_f = settings.schedule.stance_steps, settings.schedule.flight_steps
        layouts = {
            int(Phase.STANCE): [True] * n_s + [False] * n_f + [True] * n_s,
            int(Phase.FLIGHT): [False] * n_f + [True] * n_s + [False] * n_f,
        }
        for phase, stance in layouts.items():
            N = len(stance)
            self._lin[phase] = BufferedFunction(self._linearization_function(key, N, compiled))
            self._work[phase] = _QPWorkspace(
                np.array(stance), self.n_sides, self.collective_rows, settings.convex, force_scale=params.robot.weight
            )
            # The condensed QP data as one CasADi Function (hopopt.mpc.condensed), shared with the onboard twin.
            self._qp[phase] = BufferedFunction(compile_function(built(
                "mpc_qp_data", f"{key}|{tuple(stance)}|{self.n_sides}|{self.collective_rows}|{self.exact}",
                lambda stance=stance: qp_data_function(
                    self.model, stance, self.n_sides, self.collective_rows, params.robot.weight, self.exact
                ),
            ), compiled))  # fmt: skip

    def _linearization_function(self, key: str, N: int, compiled: bool) -> ca.Function:
        """The horizon linearization this instance evaluates: the map of the compiled interval, else the expanded SX."""
        if compiled:
            single = built("mpc_interval_linearization", f"{key}|{self.exact}", lambda: interval_linearization_function(self.model, self.exact))
            fast = compile_function(single)
            if fast is not single:
                return _mapped_horizon_linearization(fast, N)
        return built("mpc_horizon_linearization", f"{key}|{N}|{self.exact}", lambda: horizon_linearization_function(self.model, N, exact=self.exact))

    def workspace(self, phase: int) -> _QPWorkspace:
        return self._work[int(phase)]

    def reset(self) -> None:
        """Forget every warm start: the next solve of each layout starts from ProxSuite's init (runs are reproducible)."""
        for ws in self._work.values():
            ws.allocate()

    # ------------------------------------------------------------------ #

    def linearize(self, problem: MPCProblem):
        """(A (N, 12, 12), B (N, 12, 6), d (N, 12)) along the problem's reference (discrete, one per interval)."""
        ref, sch = problem.reference, problem.schedule
        N = sch.N
        out = self._lin[problem.phase](
            ref.p[:N].T, ref.v[:N].T, _hstack3(ref.R[:N]), ref.omega[:N].T, ref.f_c.T, ref.thrusts.T, ref.r_c.T,
            sch.dt[None, :], ref.p[1:].T, ref.v[1:].T, _hstack3(ref.R[1:]), ref.omega[1:].T,
        )  # fmt: skip
        A = np.asarray(out[0]).reshape(NX, N, NX).transpose(1, 0, 2)
        B = np.asarray(out[1]).reshape(NX, N, NU).transpose(1, 0, 2)
        d = np.asarray(out[2]).T.copy()
        if not self.exact:
            A, B = zoh_discretize(A, B, sch.dt, order=5)
        # Series of the exp/log maps leave entries of order 1e-60 where a
        # Jacobian is structurally zero; chained over the horizon they reach
        # the subnormal range and slow the condensing a hundredfold. Flush them.
        A = np.where(np.abs(A) < 1e-12, 0.0, A)
        B = np.where(np.abs(B) < 1e-12, 0.0, B)
        return A, B, d

    def initial_error(self, problem: MPCProblem) -> np.ndarray:
        """x0 (12,) of the estimate against reference node 0."""
        ref = problem.reference
        x0 = np.empty(NX)
        x0[_P] = problem.p0 - ref.p[0]
        x0[_V] = problem.v0 - ref.v[0]
        x0[_TH] = so3.log(ref.R[0].T @ problem.R0)
        x0[_W] = problem.omega0 - ref.omega[0]
        return x0

    def condense(self, problem: MPCProblem, A, B, d, x0):
        """Condensed cost (H, g) over the QP variables: states eliminated by the linear recursion.

        H = sum_k G_k^T W_k G_k + W_u, accumulated node by node (each product
        only over the columns of the intervals before node k), which costs a
        third of one dense product and keeps every BLAS call below OpenBLAS's
        threading threshold (threads fighting over two shared cores give the
        one big product a 99th percentile of milliseconds).
        """
        ws = self.workspace(problem.phase)
        N = ws.N
        ref = problem.reference
        u_ref = np.concatenate([ref.f_c, ref.thrusts], axis=1)  # (N, 6)
        G, c, H, g = ws.G, ws.c, ws.H, ws.g
        G[1:] = 0.0
        c[0] = x0
        e = d - np.einsum("kij,kj->ki", B, u_ref)
        sqrt_w = np.sqrt(problem.state_weights)
        r = np.zeros((N + 1, NX))
        r[:, _P] = problem.p_target - ref.p
        r[:, _V] = problem.v_target - ref.v
        r[:, _W] = problem.omega_target - ref.omega
        # States of nodes 1..N as functions of the inputs, weighted: L_k = sqrt(W_k) G_k (12 x n,
        # nonzero in the first col_end[k-1] columns), and the weighted constant residual.
        L, res = ws.L, ws.res
        for k in range(N):
            m0, m1 = ws.col_start[k], ws.col_end[k]
            Gk1 = G[k + 1]
            if m0:
                np.matmul(A[k], G[k, :, :m0], out=Gk1[:, :m0])
            Gk1[:, m0:m1] = B[k][:, ws.b_cols[k]]
            c[k + 1] = A[k] @ c[k] + e[k]
        np.multiply(sqrt_w[1:, :, None], G[1:], out=L)
        np.multiply(sqrt_w[1:], c[1:] - r[1:], out=res)
        # H = sum_k L_k^T L_k in groups of nodes sized so that each product stays below
        # OpenBLAS's threading threshold (rows * m^2 < 2^18).
        H[:] = 0.0
        for first, last in ws.groups:
            m1 = ws.col_end[last - 1]
            block = L[first:last, :, :m1].reshape(-1, m1)
            H[:m1, :m1] += block.T @ block
        g[:] = L.reshape(-1, ws.n).T @ res.reshape(-1)
        H[ws.diag] += ws.input_weight_index_map(problem.input_weights)
        g -= ws.input_weight_index_map(problem.input_weights) * u_ref.reshape(-1)[ws.full_index]
        return H, g

    def constraints(self, problem: MPCProblem):
        """Inequality rows (C, l, u) and boxes (l_box, u_box) of the workspace layout."""
        ws = self.workspace(problem.phase)
        C, l, u = ws.C, ws.l, ws.u
        for k in range(ws.N):
            rows = ws.rows[k]
            cols = ws.cols[k]
            if "friction" in rows:
                C[rows["friction"], cols[0] : cols[0] + 3] = problem.friction_rows
                l[rows["friction"]] = -np.inf
                u[rows["friction"]] = 0.0
                C[rows["torque"], cols[0] : cols[0] + 3] = problem.torque_rows[k]
                l[rows["torque"]] = -problem.tau_bound
                u[rows["torque"]] = problem.tau_bound
            if "collective" in rows:
                C[rows["collective"], cols[-3:]] = 1.0
                l[rows["collective"]] = -np.inf
                u[rows["collective"]] = problem.thrust_sum_max
        l_box = problem.u_lower.reshape(-1)[ws.full_index]
        u_box = problem.u_upper.reshape(-1)[ws.full_index]
        return C, l, u, l_box, u_box

    def shifted_guess(self, problem: MPCProblem, warm: MPCPlan | None, t_solve: float) -> np.ndarray | None:
        """The previous plan's inputs at the new intervals' mid-times (f_c from the reference where the phase differs)."""
        if warm is None:
            return None
        sch, ref = problem.schedule, problem.reference
        mids = t_solve + 0.5 * (sch.t_nodes[:-1] + sch.t_nodes[1:])
        x = np.empty((sch.N, NU))
        for k, t_mid in enumerate(mids):
            j = warm.index_at(t_mid)
            x[k, 3:] = warm.thrusts[j]
            x[k, :3] = warm.f_c[j] if (sch.stance[k] and warm.stance[j]) else ref.f_c[k]
        x = np.clip(x, problem.u_lower, problem.u_upper).reshape(-1)
        return x[self.workspace(problem.phase).full_index]

    def qp_data(self, problem: MPCProblem) -> QPData:
        """The QP exactly as ProxSuite receives it, from the `mpc_qp_data_*` Function of the layout (`hopopt.mpc.condensed`).

        The same numbers as `qp_data_numpy` to rounding (tests/test_codegen_mpc.py);
        also fills the workspace's condensed state map (G, c) for `_plan`.
        """
        ws = self.workspace(problem.phase)
        if not np.array_equal(problem.schedule.stance, ws.stance):
            raise ValueError(f"problem layout (stance pattern {problem.schedule.stance.astype(int)}) does not match the workspace")
        ref, sch = problem.reference, problem.schedule
        out = self._qp[problem.phase](
            ref.p.T, ref.v.T, _hstack3(ref.R), ref.omega.T, ref.f_c.T, ref.thrusts.T, ref.r_c.T, sch.dt[None, :],
            problem.p0, problem.v0, problem.R0, problem.omega0, problem.state_weights.T, problem.p_target.T,
            problem.v_target.T, problem.omega_target.T, problem.input_weights, problem.u_lower.T, problem.u_upper.T,
            _hstack3(problem.torque_rows), problem.tau_bound, problem.friction_rows, problem.thrust_sum_max,
        )  # fmt: skip
        H, g, C, l, u, l_box, u_box, GT, c = out
        ws.G[...] = GT.T.reshape(ws.N + 1, 12, ws.n)
        ws.c[...] = c.T
        return QPData(
            H=np.array(H), g=np.array(g), C=np.array(C), l=np.array(l), u=np.array(u),
            l_box=np.array(l_box), u_box=np.array(u_box), scale=ws.scale,
        )  # fmt: skip

    def qp_data_numpy(self, problem: MPCProblem) -> QPData:
        """`qp_data` computed with numpy (`linearize`, `condense`, `constraints`): the reference the Functions are tested against.

        The QP exactly as ProxSuite receives it: condensed, constrained, and scaled.

        Variables are scaled to comparable magnitudes, contact forces in units
        of the robot's weight m g and thrusts in N (u = scale * u_scaled):
        unscaled, the Hessian's diagonal spans six decades and ProxSuite's Ruiz
        equilibration can stall on (or misreport as infeasible) QPs that are
        always feasible (f_c = 0 meets every row).
        """
        ws = self.workspace(problem.phase)
        if not np.array_equal(problem.schedule.stance, ws.stance):
            raise ValueError(f"problem layout (stance pattern {problem.schedule.stance.astype(int)}) does not match the workspace")
        A, B, d = self.linearize(problem)
        H, g = self.condense(problem, A, B, d, self.initial_error(problem))
        C, l, u, l_box, u_box = self.constraints(problem)
        sc = ws.scale
        return QPData(
            H=sc[:, None] * H * sc[None, :], g=sc * g, C=C * sc[None, :], l=l.copy(), u=u.copy(),
            l_box=l_box / sc, u_box=u_box / sc, scale=sc,
        )  # fmt: skip

    def solve(self, problem: MPCProblem, warm: MPCPlan | None = None, t_solve: float = 0.0) -> SolveResult:
        """Build and solve the QP; the plan's predicted states come from the linear model."""
        start = time.perf_counter()
        ws = self.workspace(problem.phase)
        try:
            data = self.qp_data(problem)
            H, g, C, l, u, l_box, u_box = data.H, data.g, data.C, data.l, data.u, data.l_box, data.u_box
            if not (np.isfinite(H).all() and np.isfinite(g).all() and np.isfinite(C).all()):
                return SolveResult(None, SolverStatus.NON_FINITE, 0, (time.perf_counter() - start) * 1e6, math.nan)
            if not ws.initialized:
                ws.qp.init(H, g, None, None, C, l, u, l_box, u_box)
                ws.initialized = True
            else:
                ws.qp.update(
                    H=H, g=g, C=C, l=l, u=u, l_box=l_box, u_box=u_box,
                    update_preconditioner=self.settings.convex.update_preconditioner,
                )  # fmt: skip
            guess = self.shifted_guess(problem, warm, t_solve) if self.settings.convex.warm_start == "shifted_plan" else None
            if guess is not None:
                guess = guess / ws.scale
            if guess is not None:
                ws.qp.solve(guess, None, None)
            else:
                ws.qp.solve()
            ws.solved_once()
            info = ws.qp.results.info
            status = _proxsuite_status(info.status)
            iterations = int(info.iter)
            if status != SolverStatus.SOLVED and self.settings.convex.warm_start != "none":
                # A warm start from a very different problem (the previous stance, a
                # disturbance since) can stall ProxSuite; the QP is always feasible
                # (f_c = 0 meets every row), so one cold retry is worth its time.
                # A fresh workspace, not just a cold start or a re-init: a stalled run
                # leaves ProxSuite state behind that init() does not clear (measured:
                # the same QP fails there and solves in 30 iterations in a new object).
                # The only allocation after construction, and only on a failure.
                ws.allocate()
                ws.qp.init(H, g, None, None, C, l, u, l_box, u_box)
                ws.initialized = True
                ws.qp.solve()
                ws.solved_once()
                info = ws.qp.results.info
                status = _proxsuite_status(info.status)
                iterations += int(info.iter)
            U = ws.scale * np.array(ws.qp.results.x)
        except (RuntimeError, np.linalg.LinAlgError):
            return SolveResult(None, SolverStatus.ERROR, 0, (time.perf_counter() - start) * 1e6, math.nan)
        if not np.isfinite(U).all():
            status = SolverStatus.NON_FINITE
        plan = self._plan(problem, U, t_solve) if status == SolverStatus.SOLVED else None
        return SolveResult(plan, status, iterations, (time.perf_counter() - start) * 1e6, float(info.objValue))

    def _plan(self, problem: MPCProblem, U: np.ndarray, t_solve: float) -> MPCPlan:
        ws = self.workspace(problem.phase)
        N = ws.N
        full = np.zeros(N * NU)
        full[ws.full_index] = U
        Uk = full.reshape(N, NU)
        X = (ws.G.reshape(-1, ws.n) @ U).reshape(N + 1, NX) + ws.c
        ref = problem.reference
        R = ref.R @ _exp_batch(X[:, _TH])
        return MPCPlan(
            t_solve=t_solve, t_nodes=problem.schedule.t_nodes, stance=problem.schedule.stance,
            f_c=Uk[:, :3].copy(), thrusts=Uk[:, 3:].copy(),
            p=ref.p + X[:, _P], v=ref.v + X[:, _V], R=R, omega=ref.omega + X[:, _W],
        )  # fmt: skip


def _exp_batch(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for K rotation vectors (K, 3) at once -> (K, 3, 3) (series below 1e-4 rad)."""
    theta_sq = np.einsum("ki,ki->k", w, w)
    theta = np.sqrt(theta_sq)
    small = theta_sq < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1 - theta_sq / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta_sq / 24, (1 - np.cos(safe)) / np.where(small, 1.0, theta_sq))
    W = np.zeros((w.shape[0], 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + a[:, None, None] * W + b[:, None, None] * (W @ W)


def zoh_discretize(A_c: np.ndarray, B_c: np.ndarray, dt: np.ndarray, order: int = 8):
    """Exact zero-order-hold discretization of (A_c (K, n, n), B_c (K, n, m)) over steps dt (K,), batched.

    A_d = exp(A_c dt), B_d = int_0^dt exp(A_c s) ds B_c, both from the Taylor
    series of the exponential to `order` (the truncation error is below
    ||A_c dt||^(order+1) / (order+1)!, negligible for ||A_c dt|| < 1).
    """
    K, n, _ = A_c.shape
    M = A_c * dt[:, None, None]
    term = np.broadcast_to(np.eye(n), (K, n, n)).copy()
    A_d = term.copy()
    S = term.copy()  # sum_j M^j / (j + 1)!
    for j in range(1, order + 1):
        term = term @ M / j
        A_d += term
        S += term / (j + 1)
    return A_d, (S * dt[:, None, None]) @ B_c


def _proxsuite_status(status) -> int:
    out = proxsuite.proxqp.QPSolverOutput
    if status == out.PROXQP_SOLVED:
        return SolverStatus.SOLVED
    if status == out.PROXQP_MAX_ITER_REACHED:
        return SolverStatus.MAX_ITER
    if status in (out.PROXQP_PRIMAL_INFEASIBLE, out.PROXQP_DUAL_INFEASIBLE, out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE):
        return SolverStatus.INFEASIBLE
    return SolverStatus.ERROR



class ConvexMPCController(MPCControllerBase):
    """The convex SRB-MPC as a `Controller`: `ConvexMPCController(params, settings)`; see `ConvexSRBMPC` and `MPCControllerBase`."""

    name = "mpc"
    timing_name = "mpc"

    def __init__(
        self, params: Params, settings: MPCSettings | None = None, timing: ComputeTiming | None = None, compiled: bool = True
    ):
        super().__init__(params, settings, timing, compiled)
        self.mpc = ConvexSRBMPC(params, self.settings, compiled=compiled)

    def _solve(self, problem: MPCProblem, t: float) -> SolveResult:
        return self.mpc.solve(problem, self.warm, t)

    def _reset_solver(self) -> None:
        if hasattr(self, "mpc"):
            self.mpc.reset()
