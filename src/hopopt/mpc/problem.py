"""The problem both MPC baselines solve: its data (`MPCProblem`), plan (`MPCPlan`), solve outcome and status codes.

`build_problem` turns the predicted schedule and reference (`hopopt.mpc.schedule`)
and the measured state into an `MPCProblem`; `ConvexSRBMPC` (`hopopt.mpc.convex`)
and `NMPC` (`hopopt.mpc.nmpc`) solve it and return a `SolveResult`.
`friction_polygon` is the inscribed friction polygon of both;
`leg_jacobians_function` the 3-RSR Jacobians at the predicted feet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from hopopt.hfa.fsm import Phase
from hopopt.interface import StateEstimate
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.mpc.schedule import ContactSchedule, HorizonReference
from hopopt.mpc.settings import MPCSettings
from hopopt.params import Params

__all__ = ["NX", "NU", "SolverStatus", "MPCProblem", "MPCPlan", "SolveResult", "friction_polygon", "build_problem", "leg_jacobians_function"]

NX, NU = 12, 6  # error state (dp, dv, dtheta, domega) and input (f_c, t) sizes


class SolverStatus:
    """Integer status codes written to the diagnostics (`solver_status`)."""

    NOT_SOLVED_THIS_TICK = -1
    SOLVED = 0
    MAX_ITER = 1
    INFEASIBLE = 2
    NON_FINITE = 3
    ERROR = 4
    NAMES = {-1: "held", 0: "solved", 1: "max_iter", 2: "infeasible", 3: "non_finite", 4: "error"}


# --------------------------------------------------------------------------- #
# Problem data shared by the convex MPC and the NMPC
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class MPCProblem:
    """One solve's optimal control problem (same for both baselines).

    State now: p0, v0 (3,) W; R0 (3, 3); omega0 (3,) B; phase (1 stance, 0
    flight). schedule, reference: `hopopt.mpc.schedule`. Cost, per node
    k = 0..N (node 0 is fixed, its weight unused): state_weights (N+1, 12) in
    the error coordinates (dp, dv, dtheta, domega), with targets p_target,
    v_target (N+1, 3) in W and omega_target (N+1, 3) in B (attitude target:
    reference.R); input_weights (6,) with targets reference.f_c / thrusts.
    Constraints per interval: u_lower, u_upper (N, 6) boxes (f_c = 0 in
    flight); torque_rows (N, 3, 3): tau_m = torque_rows[k] @ f_c (= -J^T R^T),
    |tau_m| <= tau_bound; friction_rows (n_sides, 3): friction_rows @ f_c <= 0
    in stance; thrust_sum_max (N): sum t <= thrust_sum_max.
    """

    phase: int
    p0: np.ndarray
    v0: np.ndarray
    R0: np.ndarray
    omega0: np.ndarray
    schedule: ContactSchedule
    reference: HorizonReference
    state_weights: np.ndarray
    p_target: np.ndarray
    v_target: np.ndarray
    omega_target: np.ndarray
    input_weights: np.ndarray
    u_lower: np.ndarray
    u_upper: np.ndarray
    torque_rows: np.ndarray
    tau_bound: float
    friction_rows: np.ndarray
    thrust_sum_max: float
    h_des: float

    @property
    def N(self) -> int:
        return self.schedule.N


@dataclass(frozen=True)
class MPCPlan:
    """A solved plan: inputs per interval and predicted states per node, times absolute (s).

    t_solve: time of the solve; t_nodes (N+1,) s after t_solve; stance (N,);
    f_c (N, 3) N W; thrusts (N, 3) N; p, v (N+1, 3) W; R (N+1, 3, 3);
    omega (N+1, 3) B (the model's prediction: linear for the convex MPC,
    nonlinear for the NMPC).
    """

    t_solve: float
    t_nodes: np.ndarray
    stance: np.ndarray
    f_c: np.ndarray
    thrusts: np.ndarray
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    omega: np.ndarray

    def index_at(self, t: float) -> int:
        """Interval holding absolute time t (the last one after the horizon)."""
        k = int(np.searchsorted(self.t_nodes, t - self.t_solve, side="right")) - 1
        return min(max(k, 0), self.t_nodes.size - 2)

    def inputs_at(self, t: float) -> np.ndarray:
        """u = (f_c, t) (6,) of the interval holding absolute time t."""
        k = self.index_at(t)
        return np.concatenate([self.f_c[k], self.thrusts[k]])


@dataclass(frozen=True)
class SolveResult:
    """Outcome of one solve: plan (None when no usable solution), status code, iterations, wall time (us), objective."""

    plan: MPCPlan | None
    status: int
    iterations: int
    solve_time_us: float
    objective: float


def friction_polygon(sides: int, mu: float) -> np.ndarray:
    """(sides, 3) rows a_j with a_j @ f <= 0 <=> f inside the polygon inscribed in the disk |f_xy| <= mu f_z.

    Edge j has outward normal angle (2j + 1) pi / sides and lies at distance
    mu f_z cos(pi / sides) from the axis.
    """
    angles = (2 * np.arange(sides) + 1) * math.pi / sides
    rows = np.column_stack([np.cos(angles), np.sin(angles), np.full(sides, -mu * math.cos(math.pi / sides))])
    rows.setflags(write=False)
    return rows


def build_problem(
    params: Params,
    settings: MPCSettings,
    schedule: ContactSchedule,
    reference: HorizonReference,
    phase: int,
    estimate: StateEstimate,
    J_now: np.ndarray,
    J_pred: np.ndarray,
    h_des: float,
) -> MPCProblem:
    """Assemble the costs and constraints of `MPCProblem` from the schedule and the reference.

    J_now (3, 3): leg Jacobian at the measured q (body frame); J_pred
    (N, 3, 3): leg Jacobians at the reference body-frame foot positions.
    """
    w = settings.weights
    c = settings.constraints
    limits = params.robot.limits
    N = schedule.N
    W = np.zeros((N + 1, NX))
    W[:, 2] = w.height
    W[:, 3:5] = w.velocity
    W[:, 5] = w.vertical_velocity
    W[:, 6:8] = w.attitude
    W[:, 9:11] = w.angular_velocity
    W[:, 11] = w.yaw_rate
    z_target = reference.p[:, 2].copy()
    # Apex and liftoff heights: extra weight on p_z at those nodes; the weighted
    # mean of the targets (same minimizer up to a constant).
    for nodes, targets, weight in (
        (schedule.apex_nodes, reference.apex_z_target, w.apex_height),
        (schedule.liftoff_nodes, reference.liftoff_z_target, w.liftoff_height),
    ):
        for k, target in zip(nodes, targets):
            total = W[k, 2] + weight
            if total > 0:
                z_target[k] = (W[k, 2] * z_target[k] + weight * target) / total
            W[k, 2] = total
    W[N] *= w.terminal_factor
    W[0] = 0.0
    p_target = reference.p.copy()
    p_target[:, 2] = z_target
    v_target = reference.v.copy()
    v_target[:, :2] = reference.v_xy_target
    omega_target = reference.omega.copy()
    omega_target[:, :2] = 0.0
    input_weights = np.array([w.force_horizontal, w.force_horizontal, w.force_vertical, w.thrust, w.thrust, w.thrust])

    mu = c.mu if c.mu > 0 else limits.mu
    stance = schedule.stance
    # f_x, f_y are bounded by the friction rows only; f_z's cap is far above what
    # the torque rows allow (it only keeps the box finite).
    big = np.inf
    f_z_cap = 50.0 * params.robot.weight
    u_lower = np.zeros((N, NU))
    u_upper = np.zeros((N, NU))
    u_lower[stance, 0:2] = -big
    u_upper[stance, 0:2] = big
    u_lower[stance, 2] = c.f_z_min
    u_upper[stance, 2] = f_z_cap
    u_lower[:, 3:6] = c.thrust_min
    u_upper[:, 3:6] = limits.t_max
    # tau_m = -J^T R^T f_c (eq:leg_mapping); interval 0 with the measured q and R.
    torque_rows = -np.einsum("kji,klj->kil", J_pred, reference.R[:N])
    if phase == Phase.STANCE:
        torque_rows[0] = -J_now.T @ estimate.R.T
    torque_rows[~stance] = 0.0
    return MPCProblem(
        phase=int(phase),
        p0=estimate.p, v0=estimate.v, R0=estimate.R, omega0=estimate.omega,
        schedule=schedule, reference=reference, state_weights=W,
        p_target=p_target, v_target=v_target, omega_target=omega_target,
        input_weights=input_weights, u_lower=u_lower, u_upper=u_upper,
        torque_rows=torque_rows, tau_bound=c.torque_margin * limits.tau_max,
        friction_rows=friction_polygon(c.friction_polygon_sides, mu),
        thrust_sum_max=limits.T_max, h_des=h_des,
    )  # fmt: skip


# --------------------------------------------------------------------------- #
# CasADi pieces of the convex MPC
# --------------------------------------------------------------------------- #



def leg_jacobians_function(leg: Leg3RSR, N: int) -> ca.Function:
    """`mpc_leg_jacobians(p_foot (3, N)) -> J (3, 3N), reach_margin (1, N)`: J(IK(p_foot)) at N body-frame foot positions.

    Out-of-reach feet get the IK's clamped angles (finite), with a negative margin.
    """
    p = ca.SX.sym("p_foot", 3)
    q, margin = leg.ik_sx(p)
    q_sym = ca.SX.sym("q", 3)
    J = ca.substitute(leg.jacobian_sx(q_sym), q_sym, q)
    single = ca.Function(
        "mpc_leg_jacobian", [p], [ca.densify(J), ca.densify(margin)], ["p_foot"], ["J", "reach_margin"], {"cse": True}
    )
    mapped = single.map(N, "serial")
    args = mapped.mx_in()
    return ca.Function("mpc_leg_jacobians", args, mapped.call(args), ["p_foot"], ["J", "reach_margin"]).expand()


