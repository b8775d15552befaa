"""Nonlinear SRB NMPC baseline: multiple shooting, CasADi NLP, full solves or real-time iterations.

The same optimal control problem as the convex SRB-MPC (`hopopt.mpc.convex`,
`MPCProblem`: same grid and contact schedule, decision variables, constraints
and named cost terms), without the linearization. Problem, transcription and
solver are separate choices (`[nmpc]` of `configs/mpc.toml`):

* **Problem** ("srb_quaternion"): state x = (p (3) m W, v (3) m/s W, q (4)
  unit quaternion [w, x, y, z] body to world, omega (3) rad/s B), 13
  numbers; input u = (f_c (3) N W, t (3) N). The dynamics are `SRBModel`'s
  `eq:srb_trans` / `eq:srb_rot` (`SRBModel.dynamics_sx`, no propeller drag)
  with R = R(q / |q|) and the quaternion kinematics q_dot = q (x) (0, omega) / 2.
  The moment arm is the true one, r_c = foot - p (state dependent; the convex
  MPC fixes it at the reference). A quaternion rather than a rotation matrix
  keeps the state minimal up to one redundant coordinate without chart
  switching; the RK4 step does not keep |q| = 1 exactly (the drift over one
  interval is O(dt^5)), which is harmless because R(q / |q|) is a rotation for
  any q and q is re-measured every solve.
* **Transcription**: "multiple_shooting" (states at every node are decision
  variables, continuity x_{k+1} = F(x_k, u_k) as equality constraints, F = RK4
  with `nmpc.integrator_substeps` substeps) or "single_shooting" (states
  eliminated by forward simulation).
* **Solver**: mode "full" solves the NLP with `nmpc.full.solver` (ipopt by
  default; sqpmethod; fatrop is wired with its structure detection but raises
  on this NLP with casadi 3.8.2) to `nmpc.full.tolerance` (KKT, 1e-6) and
  `nmpc.full.constraint_tolerance` (1e-7); mode "rti" (real-time iteration) takes
  `nmpc.rti.iterations` (1) Gauss-Newton SQP steps of CasADi's `sqpmethod`
  with the QP plugin `nmpc.rti.qpsol` (PIQP, tolerance 1e-6), no line search,
  from the previous solution shifted in time (primal only). sqpmethod reports
  its iteration limit whether or not the QP converged, so a step whose first
  interval breaks a constraint is treated as failed (`first_step_feasible`). The Gauss-Newton Hessian (sum of J_r^T W J_r over
  the least-squares residuals r) is passed as the Lagrangian Hessian
  (`hess_lag`), so every QP is convex.

Variables: the inputs of every interval (flight intervals have only the three
thrusts: f_c = 0 there exactly) and, in multiple shooting, the states of nodes
1..N; x_0 is the measured state, a parameter (no variable is fixed by equal
bounds, which interior-point QP solvers cannot take). Constraints, per
interval as in the convex MPC: f_z >= f_z_min, the inscribed friction polygon, |J_k^T R(q_k)^T f_c| <= tau_max
(J_k at the reference foot position, the measured one for k = 0; R from the
state), thrust bounds, the collective limit when it can bind.

`NMPCController(params, settings, mode="full" | "rti")` is the `Controller`;
the loop (phase machine, flight foot placement, fallbacks, diagnostics) is
`MPCControllerBase`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.compiled import built, compiled_nlpsol, params_key
from hopopt.hfa.fsm import Phase
from hopopt.models import so3
from hopopt.models.srb import SRBModel
from hopopt.mpc.loop import MPCControllerBase
from hopopt.mpc.problem import NU, MPCPlan, MPCProblem, SolveResult, SolverStatus, friction_polygon
from hopopt.mpc.settings import MPCSettings
from hopopt.params import Params
from hopopt.timing import ComputeTiming

__all__ = ["NMPC", "NMPCController", "NX_Q", "quat_to_R_sx", "quat_mul_sx", "R_to_quat", "first_step_feasible"]

NX_Q = 13  # p, v, q (4), omega
_N_NODE_PAR = 3 + 3 + 4 + 3 + 12  # p_target, v_target, q_ref, omega_target, weights
_N_STEP_PAR = 1 + 6 + 3 + 9  # dt, u_ref, foot, J (column-major)


def quat_to_R_sx(q):
    """Rotation matrix of q / |q| ([w, x, y, z]): a rotation for any nonzero q."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n
    return ca.vertcat(
        ca.horzcat(1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)),
        ca.horzcat(s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)),
        ca.horzcat(s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)),
    )


def quat_mul_sx(a, b):
    """Hamilton product a (x) b, [w, x, y, z]."""
    return ca.vertcat(
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    )


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _quat_to_R_np(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


@dataclass
class _NLP:
    """One horizon layout's NLP: solver, bounds templates and index maps."""

    N: int
    stance: np.ndarray
    solver: ca.Function
    n_w: int
    n_g: int
    x_index: np.ndarray  # (N+1, 13) positions of the states in w (-1: not a variable)
    u_index: np.ndarray  # (N, 6) positions of the inputs in w (-1: f_c of a flight interval, fixed at 0)
    lbg: np.ndarray
    ubg: np.ndarray
    torque_rows: list  # g slices of the torque rows per interval (None in flight)


class NMPC:
    """The nonlinear SRB OCP of `MPCProblem` as CasADi NLPs, one per horizon layout, built once.

    `solve(problem, warm=None, t_solve=0) -> SolveResult`; `mode` "full" or "rti".
    `compile_nlp=True` creates each solver with the NLP's own functions
    (objective, constraints, their derivatives) compiled to C
    (`hopopt.compiled.compiled_nlpsol`: the same iterates; the first use of
    a problem compiles for a minute or two per layout, then it is cached).
    """

    def __init__(self, params: Params, settings: MPCSettings, mode: str = "full", compile_nlp: bool = False):
        if not isinstance(params, Params):
            raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
        if not isinstance(settings, MPCSettings):
            raise TypeError(f"settings must be MPCSettings (got {type(settings).__name__})")
        if mode not in ("full", "rti"):
            raise ValueError(f"mode must be 'full' or 'rti' (got {mode!r})")
        if not isinstance(compile_nlp, bool):
            raise TypeError(f"compile_nlp must be a bool (got {type(compile_nlp).__name__})")
        self.params = params
        self.compile_nlp = compile_nlp
        self.settings = settings
        self.mode = mode
        self.model = built("srb_model_no_drag", params_key(params), lambda: SRBModel(params, propeller_drag=False))
        limits = params.robot.limits
        self.collective_rows = 3.0 * limits.t_max > limits.T_max
        self.n_sides = settings.constraints.friction_polygon_sides
        self.mu = settings.constraints.mu if settings.constraints.mu > 0 else limits.mu
        self.dynamics = self._dynamics_function()
        n_s, n_f = settings.schedule.stance_steps, settings.schedule.flight_steps
        layouts = {
            int(Phase.STANCE): [True] * n_s + [False] * n_f + [True] * n_s,
            int(Phase.FLIGHT): [False] * n_f + [True] * n_s + [False] * n_f,
        }
        self._nlp = {phase: self._build(np.array(stance)) for phase, stance in layouts.items()}

    # ------------------------------------------------------------------ #
    # Model
    # ------------------------------------------------------------------ #

    def _dynamics_function(self) -> ca.Function:
        """`nmpc_interval(x, u, foot, dt) -> x_next`: RK4 of the quaternion SRB over one shooting interval."""
        x = ca.SX.sym("x", NX_Q)
        u = ca.SX.sym("u", NU)
        foot = ca.SX.sym("foot", 3)
        dt = ca.SX.sym("dt")

        def rate(xs):
            p, v, q, omega = xs[0:3], xs[3:6], xs[6:10], xs[10:13]
            R = quat_to_R_sx(q)
            _, v_dot, _, omega_dot = self.model.dynamics_sx(v, R, omega, u[0:3], u[3:6], foot - p)
            q_dot = 0.5 * quat_mul_sx(q, ca.vertcat(0, omega))
            return ca.vertcat(v, v_dot, q_dot, omega_dot)

        substeps = self.settings.nmpc.integrator_substeps
        h = dt / substeps
        xs = x
        for _ in range(substeps):
            k1 = rate(xs)
            k2 = rate(xs + 0.5 * h * k1)
            k3 = rate(xs + 0.5 * h * k2)
            k4 = rate(xs + h * k3)
            xs = xs + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("nmpc_interval", [x, u, foot, dt], [xs], ["x", "u", "foot", "dt"], ["x_next"])

    def _build(self, stance: np.ndarray) -> _NLP:
        s = self.settings
        N = stance.size
        multiple = s.nmpc.transcription == "multiple_shooting"
        x_init = ca.SX.sym("x_init", NX_Q)
        node_par = ca.SX.sym("node_par", _N_NODE_PAR, N + 1)
        step_par = ca.SX.sym("step_par", _N_STEP_PAR, N)
        # Square roots of the weights are the parameters: sqrt has no derivative at a zero weight.
        sqrt_wu = ca.SX.sym("sqrt_input_weights", NU)
        tau_bound = ca.SX.sym("tau_bound")
        P = ca.vertcat(x_init, ca.vec(node_par), ca.vec(step_par), sqrt_wu, tau_bound)

        w, g, lbg, ubg = [], [], [], []
        x_index = np.zeros((N + 1, NX_Q), dtype=int)
        u_index = np.zeros((N, NU), dtype=int)
        residuals = []
        torque_rows = []
        friction = ca.DM(friction_polygon(self.n_sides, self.mu))
        count = 0

        def new_var(name, n):
            nonlocal count
            var = ca.SX.sym(name, n)
            w.append(var)
            idx = np.arange(count, count + n)
            count += n
            return var, idx

        # x_0 is the measured state, a parameter, not a variable (stage 0 has no
        # state, nx_0 = 0); flight intervals have no contact-force variables
        # (f_c = 0 exactly). No variable is fixed by equal bounds, which the
        # interior-point QP solvers (HPIPM, PIQP) cannot take.
        xk = x_init
        x_index[0] = -1
        states = [xk]
        for k in range(N):
            if stance[k]:
                uk, u_index[k] = new_var(f"u_{k}", NU)
            else:
                thrust, idx = new_var(f"t_{k}", 3)
                uk = ca.vertcat(ca.SX.zeros(3), thrust)
                u_index[k] = np.concatenate([[-1, -1, -1], idx])
            dt_k = step_par[0, k]
            u_ref = step_par[1:7, k]
            foot = step_par[7:10, k]
            J = ca.reshape(step_par[10:19, k], 3, 3)
            residuals.append(sqrt_wu * (uk - u_ref))
            x_next = self.dynamics(xk, uk, foot, dt_k)
            # Stage-wise order [gap_k, path_k] with the gap as F(x_k, u_k) - x_{k+1}
            # (the layout HPIPM and fatrop expect).
            if multiple:
                x_new, x_index[k + 1] = new_var(f"x_{k + 1}", NX_Q)
                g.append(x_next - x_new)
                lbg += [0.0] * NX_Q
                ubg += [0.0] * NX_Q
            else:
                x_new = x_next
                x_index[k + 1] = -1
            if stance[k]:
                g.append(friction @ uk[0:3])
                lbg += [-np.inf] * self.n_sides
                ubg += [0.0] * self.n_sides
                R_k = quat_to_R_sx(xk[6:10])
                start = sum(int(gi.numel()) for gi in g)
                g.append(-J.T @ (R_k.T @ uk[0:3]) / tau_bound)
                torque_rows.append(slice(start, start + 3))
                lbg += [-1.0] * 3
                ubg += [1.0] * 3
            else:
                torque_rows.append(None)
            if self.collective_rows:
                g.append(ca.sum1(uk[3:6]))
                lbg.append(-np.inf)
                ubg.append(self.params.robot.limits.T_max)
            xk = x_new
            states.append(xk)
            residuals.append(self._node_residual(xk, node_par[:, k + 1]))
        # w is stage-wise [x0, u0, x1, u1, ..., xN].
        W = ca.vertcat(*w)
        G = ca.vertcat(*g)
        r = ca.vertcat(*residuals)
        f = ca.dot(r, r)
        nlp = {"x": W, "p": P, "f": f, "g": G}
        self._single_shooting_states = None if multiple else ca.Function("nmpc_states", [W, P], [ca.horzcat(*states)])
        opts = self._solver_options(W, P, r, G, [a == b for a, b in zip(lbg, ubg)])
        solver_name = "sqpmethod" if self.mode == "rti" else s.nmpc.full.solver
        solver = compiled_nlpsol(f"nmpc_{'stance' if stance[0] else 'flight'}", solver_name, nlp, opts, self.compile_nlp)
        return _NLP(
            N=N, stance=stance, solver=solver, n_w=int(W.numel()), n_g=int(G.numel()), x_index=x_index,
            u_index=u_index, lbg=np.array(lbg, dtype=float), ubg=np.array(ubg, dtype=float), torque_rows=torque_rows,
        )  # fmt: skip

    def _node_residual(self, x, par):
        """sqrt(W) * (p - p_t, v - v_t, e_R, omega - omega_t) at one node; e_R = (R_ref^T R - R^T R_ref)^vee / 2 (B)."""
        p_t, v_t, q_ref, omega_t, sqrt_weights = par[0:3], par[3:6], par[6:10], par[10:13], par[13:25]
        R = quat_to_R_sx(x[6:10])
        R_ref = quat_to_R_sx(q_ref)
        # e_R of eq:pd_attitude, = dtheta of the convex MPC's R = R_ref exp(dtheta) to first order.
        e_R = so3.attitude_error_sx(R_ref, R)
        err = ca.vertcat(x[0:3] - p_t, x[3:6] - v_t, e_R, x[10:13] - omega_t)
        return sqrt_weights * err

    def _solver_options(self, W, P, r, G, equality: list[bool]) -> dict:
        s = self.settings.nmpc
        base = {"print_time": False, "error_on_fail": False}
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", G.numel())
        J_r = ca.jacobian(r, W)
        # Levenberg-Marquardt term: the residuals do not see the quaternion norm,
        # the horizontal position or the yaw, so J_r^T J_r is singular there; the
        # interior-point QP solvers break down on that without it.
        H_gn = lam_f * 2.0 * (J_r.T @ J_r) + s.hessian_regularization * ca.SX.eye(W.numel())
        # sqpmethod wants the full symmetric matrix, ipopt its upper triangle.
        triangular = self.mode == "full" and s.full.solver == "ipopt"
        gauss_newton = ca.Function(
            "nmpc_gauss_newton_hessian", [W, P, lam_f, lam_g], [ca.triu(H_gn) if triangular else H_gn],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x" if triangular else "hess_gamma_x_x"],
        )  # fmt: skip
        if self.mode == "rti":
            qpsol, tol, max_iter = s.rti.qpsol, s.rti.qp_tolerance, s.rti.qp_max_iter
            options = {
                **base, "qpsol": qpsol, "qpsol_options": _qp_options(qpsol, tol, max_iter),
                "max_iter": s.rti.iterations, "max_iter_ls": 0, "print_header": False, "print_iteration": False,
                "print_status": False, "tol_pr": 1e-12, "tol_du": 1e-12,
            }  # fmt: skip
            if s.hessian == "gauss_newton":
                options["hess_lag"] = gauss_newton
            return options
        solver = s.full.solver
        if solver == "ipopt":
            options = {
                **base,
                "ipopt": {
                    "tol": s.full.tolerance, "constr_viol_tol": s.full.constraint_tolerance,
                    "dual_inf_tol": s.full.tolerance, "compl_inf_tol": s.full.tolerance,
                    "acceptable_iter": 0, "max_iter": s.full.max_iter, "print_level": 0, "sb": "yes",
                    "mu_strategy": "adaptive", "warm_start_init_point": "no",
                },
            }  # fmt: skip
            if s.hessian == "gauss_newton":
                options["hess_lag"] = gauss_newton
            return options
        if solver == "fatrop":
            return {
                **base, "structure_detection": "auto", "expand": True, "equality": equality,
                "fatrop": {"tol": s.full.tolerance, "constr_viol_tol": s.full.constraint_tolerance,
                           "max_iter": s.full.max_iter, "print_level": 0},
            }  # fmt: skip
        qpsol = s.full.qpsol
        options = {
            **base, "qpsol": qpsol, "qpsol_options": _qp_options(qpsol, 1e-10, 1000),
            "max_iter": s.full.max_iter, "tol_pr": s.full.constraint_tolerance, "tol_du": s.full.tolerance,
            "print_header": False, "print_iteration": False, "print_status": False,
        }  # fmt: skip
        if s.hessian == "gauss_newton":
            options["hess_lag"] = gauss_newton
        return options

    # ------------------------------------------------------------------ #
    # Solve
    # ------------------------------------------------------------------ #

    def layout(self, phase: int) -> _NLP:
        return self._nlp[int(phase)]

    def reset(self) -> None:
        """Nothing to forget: the only warm start is the plan passed to `solve` (runs are reproducible)."""

    def parameters(self, problem: MPCProblem) -> np.ndarray:
        """The NLP parameter vector of a problem (see `_build` for the layout)."""
        N = problem.N
        ref = problem.reference
        x_init = np.concatenate([problem.p0, problem.v0, R_to_quat(problem.R0), problem.omega0])
        node = np.zeros((_N_NODE_PAR, N + 1))
        node[0:3] = problem.p_target.T
        node[3:6] = problem.v_target.T
        node[6:10] = np.stack([R_to_quat(R) for R in ref.R]).T
        node[10:13] = problem.omega_target.T
        node[13:25] = np.sqrt(problem.state_weights).T
        step = np.zeros((_N_STEP_PAR, N))
        step[0] = problem.schedule.dt
        step[1:4] = ref.f_c.T
        step[4:7] = ref.thrusts.T
        step[7:10] = ref.foot.T
        # J_k with tau = -J^T R^T f: recover J from torque_rows = -J^T R_ref^T (R_ref^T known).
        for k in range(N):
            R_k = problem.R0 if k == 0 else ref.R[k]
            J = -(problem.torque_rows[k] @ R_k).T
            step[10:19, k] = J.reshape(-1, order="F")
        return np.concatenate([x_init, node.reshape(-1, order="F"), step.reshape(-1, order="F"), np.sqrt(problem.input_weights), [problem.tau_bound]])

    def initial_guess(self, problem: MPCProblem, warm: MPCPlan | None, t_solve: float, nlp: _NLP) -> np.ndarray:
        """Primal guess: the previous plan at the new node times (shift), else the reference."""
        N = problem.N
        ref = problem.reference
        w0 = np.zeros(nlp.n_w)
        times = t_solve + problem.schedule.t_nodes
        if warm is None:
            X = np.column_stack([ref.p, ref.v, np.stack([R_to_quat(R) for R in ref.R]), ref.omega])
            U = np.column_stack([ref.f_c, ref.thrusts])
        else:
            tw = warm.t_solve + warm.t_nodes
            X = np.empty((N + 1, NX_Q))
            for j in range(3):
                X[:, j] = np.interp(times, tw, warm.p[:, j])
                X[:, 3 + j] = np.interp(times, tw, warm.v[:, j])
                X[:, 10 + j] = np.interp(times, tw, warm.omega[:, j])
            idx = np.clip(np.searchsorted(tw, times, side="right") - 1, 0, tw.size - 1)
            quats = np.stack([R_to_quat(R) for R in warm.R])
            X[:, 6:10] = quats[idx]
            U = np.empty((N, NU))
            mids = 0.5 * (times[:-1] + times[1:])
            for k, t_mid in enumerate(mids):
                j = warm.index_at(t_mid)
                U[k, 3:] = warm.thrusts[j]
                U[k, :3] = warm.f_c[j] if (problem.schedule.stance[k] and warm.stance[j]) else ref.f_c[k]
        X[0] = np.concatenate([problem.p0, problem.v0, R_to_quat(problem.R0), problem.omega0])
        U = np.clip(U, problem.u_lower, problem.u_upper)
        xi = nlp.x_index.reshape(-1)
        ui = nlp.u_index.reshape(-1)
        w0[xi[xi >= 0]] = X.reshape(-1)[xi >= 0]
        w0[ui[ui >= 0]] = U.reshape(-1)[ui >= 0]
        return w0

    def bounds(self, problem: MPCProblem, nlp: _NLP):
        lbw = np.full(nlp.n_w, -np.inf)
        ubw = np.full(nlp.n_w, np.inf)
        ui = nlp.u_index.reshape(-1)
        lbw[ui[ui >= 0]] = problem.u_lower.reshape(-1)[ui >= 0]
        ubw[ui[ui >= 0]] = problem.u_upper.reshape(-1)[ui >= 0]
        return lbw, ubw

    def solve(self, problem: MPCProblem, warm: MPCPlan | None = None, t_solve: float = 0.0) -> SolveResult:
        start = time.perf_counter()
        nlp = self.layout(problem.phase)
        if not np.array_equal(problem.schedule.stance, nlp.stance):
            raise ValueError("problem layout does not match the NLP")
        P = self.parameters(problem)
        lbw, ubw = self.bounds(problem, nlp)
        w0 = self.initial_guess(problem, warm, t_solve, nlp)
        # Primal warm start only: the Gauss-Newton Hessian does not depend on the
        # multipliers, and stale ones (another schedule) only disturb the QP solver.
        args = {"x0": w0, "p": P, "lbx": lbw, "ubx": ubw, "lbg": nlp.lbg, "ubg": nlp.ubg}
        try:
            sol = nlp.solver(**args)
        except RuntimeError as err:
            self.last_message = str(err).splitlines()[-1]
            return SolveResult(None, SolverStatus.ERROR, 0, (time.perf_counter() - start) * 1e6, math.nan)
        stats = nlp.solver.stats()
        self.last_message = str(stats.get("return_status", ""))
        w = np.array(sol["x"]).ravel()
        status = self._status(stats, w)
        iterations = int(stats.get("iter_count", 0))
        plan = self._plan(problem, nlp, w, P, t_solve) if status == SolverStatus.SOLVED else None
        if plan is not None and not first_step_feasible(problem, plan, self.mu, self.n_sides):
            # sqpmethod reports its iteration limit whether or not the QP inside
            # converged; the first interval's constraints are linear in u_0 (x_0 is
            # fixed), so a first step that breaks them means a failed QP.
            status, plan = SolverStatus.INFEASIBLE, None
            self.last_message += " (first step infeasible)"
        return SolveResult(plan, status, iterations, (time.perf_counter() - start) * 1e6, float(sol["f"]))

    def _status(self, stats: dict, w: np.ndarray) -> int:
        if not np.isfinite(w).all():
            return SolverStatus.NON_FINITE
        status = str(stats.get("return_status", ""))
        if self.mode == "rti":
            # One SQP step is the design: "maximum iterations" is its normal exit; a failed QP is not.
            if status in ("Solve_Succeeded", "Maximum_Iterations_Exceeded"):
                return SolverStatus.SOLVED
            return SolverStatus.INFEASIBLE if "nfeasib" in status else SolverStatus.ERROR
        if stats.get("success", False) or status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            return SolverStatus.SOLVED
        if "Maximum_Iterations" in status or "max_iter" in status.lower():
            return SolverStatus.MAX_ITER
        if "nfeasib" in status:
            return SolverStatus.INFEASIBLE
        return SolverStatus.ERROR

    def _plan(self, problem: MPCProblem, nlp: _NLP, w: np.ndarray, P: np.ndarray, t_solve: float) -> MPCPlan:
        if nlp.x_index[1, 0] >= 0:
            X = np.empty((nlp.N + 1, NX_Q))
            X[0] = P[:NX_Q]
            X[1:] = w[nlp.x_index[1:]]
        else:
            X = np.array(self._single_shooting_states(w, P)).T
        U = np.where(nlp.u_index >= 0, w[np.maximum(nlp.u_index, 0)], 0.0)
        R = np.stack([_quat_to_R_np(q) for q in X[:, 6:10]])
        return MPCPlan(
            t_solve=t_solve, t_nodes=problem.schedule.t_nodes, stance=problem.schedule.stance,
            f_c=U[:, :3].copy(), thrusts=U[:, 3:].copy(), p=X[:, 0:3].copy(), v=X[:, 3:6].copy(), R=R,
            omega=X[:, 10:13].copy(),
        )  # fmt: skip

    def defects(self, problem: MPCProblem, plan: MPCPlan) -> np.ndarray:
        """(N, 13) continuity defects x_{k+1} - F(x_k, u_k) of a plan under the NMPC's own model."""
        ref = problem.reference
        out = np.zeros((problem.N, NX_Q))
        for k in range(problem.N):
            xk = np.concatenate([plan.p[k], plan.v[k], R_to_quat(plan.R[k]), plan.omega[k]])
            x1 = np.concatenate([plan.p[k + 1], plan.v[k + 1], R_to_quat(plan.R[k + 1]), plan.omega[k + 1]])
            uk = np.concatenate([plan.f_c[k], plan.thrusts[k]])
            nxt = np.array(self.dynamics(xk, uk, ref.foot[k], problem.schedule.dt[k])).ravel()
            # The quaternion sign is free: compare the rotation part by the sign-aligned quaternion.
            if np.dot(nxt[6:10], x1[6:10]) < 0:
                x1[6:10] *= -1
            out[k] = x1 - nxt
        return out


def first_step_feasible(problem: MPCProblem, plan: MPCPlan, mu: float, sides: int, tol: float = 1e-4) -> bool:
    """Whether the plan's first interval meets every constraint of `MPCProblem` (relative tolerance tol)."""
    f, t = plan.f_c[0], plan.thrusts[0]
    if not (np.isfinite(f).all() and np.isfinite(t).all()):
        return False
    lo, hi = problem.u_lower[0], problem.u_upper[0]
    u = np.concatenate([f, t])
    slack = tol * np.maximum(1.0, np.abs(np.where(np.isfinite(hi), hi, 0.0)))
    if np.any(u < lo - slack) or np.any(u > hi + slack):
        return False
    if problem.thrust_sum_max < np.inf and t.sum() > problem.thrust_sum_max * (1 + tol):
        return False
    if problem.schedule.stance[0]:
        scale = max(1.0, abs(f[2]))
        if np.any(friction_polygon(sides, mu) @ f > tol * scale):
            return False
        if np.max(np.abs(problem.torque_rows[0] @ f)) > problem.tau_bound * (1 + tol):
            return False
    return True


def _qp_options(qpsol: str, tol: float, max_iter: int) -> dict:
    """Tolerance and iteration cap in each CasADi QP plugin's own option names; output silenced."""
    common = {"error_on_fail": False}
    if qpsol == "qrqp":
        return {**common, "print_iter": False, "print_header": False, "print_info": False,
                "max_iter": max_iter, "constr_viol_tol": tol, "dual_inf_tol": tol}  # fmt: skip
    if qpsol == "osqp":
        return {**common, "osqp": {"verbose": False, "eps_abs": tol, "eps_rel": tol, "max_iter": max_iter}}
    if qpsol == "proxqp":
        return {**common, "proxqp": {"eps_abs": tol, "max_iter": max_iter}}
    if qpsol == "piqp":
        return {**common, "piqp": {"eps_abs": tol, "eps_rel": tol, "max_iter": max_iter}}
    return common  # daqp, hpipm: their defaults


class NMPCController(MPCControllerBase):
    """The NMPC as a `Controller`: `NMPCController(params, settings, mode="full" | "rti")`; see `NMPC` and `MPCControllerBase`.

    `compiled` (default True) is `MPCControllerBase`'s (the loop's Functions);
    `compile_nlp` (default False) is `NMPC`'s: the solver's NLP functions
    compiled to C, off by default because the first use of each problem
    variant compiles for a minute or two per horizon layout.
    """

    def __init__(
        self, params: Params, settings: MPCSettings | None = None, mode: str = "rti", timing: ComputeTiming | None = None,
        compiled: bool = True, compile_nlp: bool = False,
    ):
        self.timing_name = "nmpc" if mode == "rti" else "nmpc-full"
        super().__init__(params, settings, timing, compiled)
        self.mode = mode
        self.name = f"nmpc_{mode}"
        self.nmpc = NMPC(params, self.settings, mode=mode, compile_nlp=compile_nlp)

    def _solve(self, problem: MPCProblem, t: float) -> SolveResult:
        return self.nmpc.solve(problem, self.warm, t)

    def _reset_solver(self) -> None:
        if hasattr(self, "nmpc"):
            self.nmpc.reset()
