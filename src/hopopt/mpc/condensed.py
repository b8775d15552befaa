"""The condensed QP of the convex SRB-MPC as named CasADi Functions: one description for Python and the onboard twin.

`ConvexSRBMPC.qp_data` evaluates these Functions, and `hopopt codegen
--controller mpc` exports the same Functions to C for the onboard twin
(`hopopt.codegen.mpc_export`), so the linearization, the discretization, the
condensing, the constraint rows and the scaling exist once.

* `interval_model_function(model, exact)` -> `mpc_interval_model` (SX, one
  interval): the discrete error dynamics x_{k+1} = A_k x_k + B_k u_k + e_k
  about the reference, A_k, B_k the exact zero-order hold of the continuous
  `srb_linearization` (Taylor series of order `ZOH_ORDER`, as
  `hopopt.mpc.convex.zoh_discretize`) or, with `exact`, the Jacobians of the
  RKMK4 `srb_step`; entries below `FLUSH_BELOW` in magnitude set to zero (the
  exp/log series leave 1e-60 where a Jacobian is structurally zero; chained
  over the horizon they reach the subnormal range); e_k = d_k - B_k u_ref_k
  with d_k the nonlinear step's defect in the error coordinates of node k+1.
* `qp_data_function(model, stance, n_sides, collective_rows, force_scale,
  exact)` -> `mpc_qp_data_stance` / `mpc_qp_data_flight` (MX, one per
  horizon layout): the inputs are the fields of `MPCProblem` (reference,
  schedule steps, state, weights, targets, bounds, constraint rows); the
  outputs are the QP exactly as ProxSuite receives it (`QPData`: H, g, C, l,
  u, l_box, u_box in the scaled variables) and, for the plan's predicted
  states, the transposed condensed state map GT (n x 12 (N+1), column block k
  = G_k^T) and the free response c (12 x (N+1)): x_k = G_k U + c_k in the
  unscaled inputs.

Condensing (states eliminated): with G_k = dx_k/dU (forward: G_{k+1} = [A_k
G_k, B_k E_k], kept as G_k^T), c_k the free response, W_k the diagonal state weights and
r_k the targets in error coordinates,

    H = sum_k G_k^T W_k G_k + W_u,  g = sum_k G_k^T W_k (c_k - r_k) - W_u u_ref,

computed by the backward recursions P_N = W_N, P_k = W_k + A_k^T P_{k+1}
A_k and lambda_k = W_k (c_k - r_k) + A_k^T lambda_{k+1}: the column block of
interval j is H[:m_j, j] = G_{j+1}^T P_{j+1} B_j E_j (the blocks above the
diagonal; the rest by symmetry, H exactly symmetric) and g_j = E_j^T B_j^T
lambda_{j+1}. That is a third of the products of summing G_k^T W_k G_k
node by node (the numpy implementation `ConvexSRBMPC.condense` keeps as the
reference; they agree to rounding, tests/test_codegen_mpc.py). Every product
is a dense MX product (a loop in the generated C, not unrolled), so the
generated code stays small.

Variable layout (as `_QPWorkspace`): for each interval k, f_c (3) if k is
in stance, then the thrusts (3). Rows: for each stance interval the
friction polygon (n_sides) and the hip torques (3); for every interval the
collective thrust (1) when `collective_rows`.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from hopopt.models import so3
from hopopt.models.srb import SRBModel

__all__ = [
    "ZOH_ORDER",
    "FLUSH_BELOW",
    "QP_INPUT_NAMES",
    "QP_OUTPUT_NAMES",
    "interval_model_function",
    "qp_data_function",
    "qp_function_name",
    "layout_of",
]

ZOH_ORDER = 5  # Taylor order of the zero-order hold (`ConvexSRBMPC.linearize`)
FLUSH_BELOW = 1e-12  # |A_ij|, |B_ij| below this are set to zero (`ConvexSRBMPC.linearize`)
NX, NU = 12, 6

QP_INPUT_NAMES: tuple[str, ...] = (
    "p_ref", "v_ref", "R_ref", "omega_ref", "f_c_ref", "thrusts_ref", "r_c", "dt",
    "p0", "v0", "R0", "omega0",
    "state_weights", "p_target", "v_target", "omega_target", "input_weights",
    "u_lower", "u_upper", "torque_rows", "tau_bound", "friction_rows", "thrust_sum_max",
)  # fmt: skip
QP_OUTPUT_NAMES: tuple[str, ...] = ("H", "g", "C", "l", "u", "l_box", "u_box", "GT", "c")


def qp_function_name(first_phase: int) -> str:
    """`mpc_qp_data_stance` (horizon starting in stance, phase 1) or `mpc_qp_data_flight` (0)."""
    return "mpc_qp_data_stance" if int(first_phase) == 1 else "mpc_qp_data_flight"


def layout_of(stance) -> dict:
    """Column and row layout of one horizon: per interval its first column, column count, first row, row count."""
    stance = np.asarray(stance, dtype=bool)
    col_start, n_cols = [], []
    start = 0
    for s in stance:
        col_start.append(start)
        n_cols.append(6 if s else 3)
        start += 6 if s else 3
    return {"col_start": col_start, "n_cols": n_cols, "n": start}


def interval_model_function(model: SRBModel, exact: bool = False) -> ca.Function:
    """`mpc_interval_model`: (A_d (12, 12), B_d (12, 6), e (12)) of one interval (see the module docstring).

    Inputs: p, v, R, omega (reference node k), f_c, t, r_c (reference inputs
    and moment arm of interval k), dt (s), p_next, v_next, R_next, omega_next
    (reference node k+1).
    """
    step = model.functions["srb_step"]
    p, v, omega, f_c, t, r_c = (ca.SX.sym(n, 3) for n in ("p", "v", "omega", "f_c", "t", "r_c"))
    R = ca.SX.sym("R", 3, 3)
    dt = ca.SX.sym("dt")
    p1, v1, omega1 = (ca.SX.sym(n, 3) for n in ("p_next", "v_next", "omega_next"))
    R1 = ca.SX.sym("R_next", 3, 3)
    if exact:
        A, B = model.functions["srb_step_linearization"](p, v, R, omega, f_c, t, r_c, dt)
    else:
        A_c, B_c = model.functions["srb_linearization"](p, v, R, omega, f_c, t, r_c)
        # zoh_discretize: the Taylor series of exp([A_c B_c; 0 0] dt), term by term in numpy's order.
        M = A_c * dt
        term = ca.SX.eye(NX)
        A = ca.SX.eye(NX)
        S = ca.SX.eye(NX)
        for j in range(1, ZOH_ORDER + 1):
            term = (term @ M) / j
            A = A + term
            S = S + term / (j + 1)
        B = (S * dt) @ B_c
    A = ca.if_else(ca.fabs(A) < FLUSH_BELOW, 0, A)
    B = ca.if_else(ca.fabs(B) < FLUSH_BELOW, 0, B)
    p_s, v_s, R_s, omega_s = step(p, v, R, omega, f_c, t, r_c, dt)
    d = ca.vertcat(p_s - p1, v_s - v1, so3.log_sx(R1.T @ R_s), omega_s - omega1)
    e = d - B @ ca.vertcat(f_c, t)
    names = ["p", "v", "R", "omega", "f_c", "t", "r_c", "dt", "p_next", "v_next", "R_next", "omega_next"]
    return ca.Function(
        "mpc_interval_model",
        [p, v, R, omega, f_c, t, r_c, dt, p1, v1, R1, omega1],
        [ca.densify(A), ca.densify(B), ca.densify(e)],
        names,
        ["A", "B", "e"],
        {"cse": True},
    )


def _initial_error_function() -> ca.Function:
    """`mpc_initial_error(p0, v0, R0, omega0, p_ref, v_ref, R_ref, omega_ref) -> x0 (12)` (`ConvexSRBMPC.initial_error`)."""
    p0, v0, omega0, pr, vr, wr = (ca.SX.sym(n, 3) for n in ("p0", "v0", "omega0", "p_ref", "v_ref", "omega_ref"))
    R0, Rr = ca.SX.sym("R0", 3, 3), ca.SX.sym("R_ref", 3, 3)
    x0 = ca.vertcat(p0 - pr, v0 - vr, so3.log_sx(Rr.T @ R0), omega0 - wr)
    return ca.Function("mpc_initial_error", [p0, v0, R0, omega0, pr, vr, Rr, wr], [x0], {"cse": True})


def qp_data_function(
    model: SRBModel,
    stance,
    n_sides: int,
    collective_rows: bool,
    force_scale: float,
    exact: bool = False,
) -> ca.Function:
    """`mpc_qp_data_stance` / `mpc_qp_data_flight`: the scaled condensed QP of one horizon layout (module docstring).

    stance (N,) bool: the layout's stance pattern (interval k in stance);
    n_sides: friction polygon rows; collective_rows: a sum-of-thrusts row per
    interval; force_scale: contact forces are scaled by it (the robot's
    weight m g, N), thrusts by 1. Inputs `QP_INPUT_NAMES` with the shapes of
    `MPCProblem` stacked horizontally over nodes / intervals (p_ref (3, N+1),
    R_ref (3, 3 (N+1)), f_c_ref (3, N), dt (1, N), state_weights (12, N+1),
    input_weights (6, 1), u_lower / u_upper (6, N), torque_rows (3, 3 N):
    interval k's 3 x 3 rows in columns 3k..3k+2, friction_rows (n_sides, 3)).
    """
    stance = [bool(s) for s in np.asarray(stance, dtype=bool)]
    N = len(stance)
    lay = layout_of(stance)
    n, col_start, n_cols = lay["n"], lay["col_start"], lay["n_cols"]
    interval = interval_model_function(model, exact)
    sym = ca.MX.sym
    p_ref, v_ref, omega_ref = sym("p_ref", 3, N + 1), sym("v_ref", 3, N + 1), sym("omega_ref", 3, N + 1)
    R_ref = sym("R_ref", 3, 3 * (N + 1))
    f_ref, t_ref, r_c, dt = sym("f_c_ref", 3, N), sym("thrusts_ref", 3, N), sym("r_c", 3, N), sym("dt", 1, N)
    p0, v0, R0, omega0 = sym("p0", 3), sym("v0", 3), sym("R0", 3, 3), sym("omega0", 3)
    Wx = sym("state_weights", NX, N + 1)
    p_tg, v_tg, w_tg = sym("p_target", 3, N + 1), sym("v_target", 3, N + 1), sym("omega_target", 3, N + 1)
    w_u = sym("input_weights", NU)
    u_lo, u_hi = sym("u_lower", NU, N), sym("u_upper", NU, N)
    torque_rows = sym("torque_rows", 3, 3 * N)
    tau_bound, friction, thrust_sum_max = sym("tau_bound"), sym("friction_rows", n_sides, 3), sym("thrust_sum_max")
    inputs = [p_ref, v_ref, R_ref, omega_ref, f_ref, t_ref, r_c, dt, p0, v0, R0, omega0,
              Wx, p_tg, v_tg, w_tg, w_u, u_lo, u_hi, torque_rows, tau_bound, friction, thrust_sum_max]  # fmt: skip

    # Discrete dynamics of every interval (one serial map: a loop in the generated code).
    mapped = interval.map(N, "serial")
    A_all, B_all, e_all = mapped(
        p_ref[:, :N], v_ref[:, :N], R_ref[:, : 3 * N], omega_ref[:, :N], f_ref, t_ref, r_c, dt,
        p_ref[:, 1:], v_ref[:, 1:], R_ref[:, 3:], omega_ref[:, 1:],
    )  # fmt: skip
    A = [A_all[:, NX * k : NX * (k + 1)] for k in range(N)]
    # The columns of B feeding interval k's variables: all six in stance, the thrusts in flight.
    Bsel = [B_all[:, NU * k : NU * (k + 1)] if stance[k] else B_all[:, NU * k + 3 : NU * (k + 1)] for k in range(N)]
    x0 = _initial_error_function()(p0, v0, R0, omega0, p_ref[:, 0], v_ref[:, 0], R_ref[:, 0:3], omega_ref[:, 0])
    # Targets in the error coordinates (attitude target: the reference itself).
    r = ca.vertcat(p_tg - p_ref, v_tg - v_ref, ca.MX.zeros(3, N + 1), w_tg - omega_ref)

    # Forward: free response c_k and GT_k = G_k^T (m_k x 12, m_k = columns of intervals < k), kept
    # transposed so that no product below needs a transposed copy of it.
    AT = [A[k].T for k in range(N)]
    BT = [Bsel[k].T for k in range(N)]
    c = [x0]
    GT = [None]
    for k in range(N):
        c.append(A[k] @ c[k] + e_all[:, k])
        GT.append(BT[k] if k == 0 else ca.vertcat(GT[k] @ AT[k], BT[k]))
    # Backward: P_k and lambda_k (node N down to 1).
    P = [None] * (N + 1)
    lam = [None] * (N + 1)
    P[N] = ca.densify(ca.diag(Wx[:, N]))
    lam[N] = Wx[:, N] * (c[N] - r[:, N])
    for k in range(N - 1, 0, -1):
        P[k] = ca.densify(ca.diag(Wx[:, k])) + AT[k] @ (P[k + 1] @ A[k])
        lam[k] = Wx[:, k] * (c[k] - r[:, k]) + AT[k] @ lam[k + 1]
    # Column blocks: H[:m_{j+1}, cols_j] = G_{j+1}^T P_{j+1} B_j E_j; g_j = (B_j E_j)^T lambda_{j+1}.
    upper_blocks, diag_blocks, g_blocks = [], [], []
    for j in range(N):
        column = GT[j + 1] @ (P[j + 1] @ Bsel[j])  # (m_{j+1}, n_cols_j): the blocks of intervals 0..j
        m0 = col_start[j]
        upper_blocks.append(ca.vertcat(column[:m0, :], ca.MX(n - m0, n_cols[j])) if m0 else ca.MX(n, n_cols[j]))
        D = column[m0:, :]
        diag_blocks.append(0.5 * (D + D.T))
        g_blocks.append(BT[j] @ lam[j + 1])
    S = ca.horzcat(*upper_blocks)  # strictly above the diagonal blocks
    H = S + S.T + ca.diagcat(*diag_blocks)
    u_ref = ca.vertcat(f_ref, t_ref)  # (6, N)
    slot = [i for k in range(N) for i in (range(6) if stance[k] else range(3, 6))]
    full_index = [NU * k + i for k in range(N) for i in (range(6) if stance[k] else range(3, 6))]
    u_ref_sel = ca.vec(u_ref)[full_index]
    w_sel = w_u[slot]
    H = H + ca.diag(w_sel)
    g = ca.vertcat(*g_blocks) - w_sel * u_ref_sel

    # Inequality rows and boxes (`ConvexSRBMPC.constraints`).
    row_blocks, l_parts, u_parts = [], [], []
    inf = ca.inf
    for k in range(N):
        c0, nc = col_start[k], n_cols[k]
        if stance[k]:
            for block, lo, hi in (
                (friction, ca.DM.ones(n_sides, 1) * -inf, ca.DM.zeros(n_sides, 1)),
                (torque_rows[:, 3 * k : 3 * k + 3], -tau_bound * ca.DM.ones(3, 1), tau_bound * ca.DM.ones(3, 1)),
            ):
                rows = block.shape[0]
                row_blocks.append(ca.horzcat(ca.MX(rows, c0), block, ca.MX(rows, n - c0 - 3)))
                l_parts.append(lo)
                u_parts.append(hi)
        if collective_rows:
            row_blocks.append(ca.horzcat(ca.MX(1, c0 + nc - 3), ca.DM.ones(1, 3), ca.MX(1, n - c0 - nc)))
            l_parts.append(ca.DM(-inf))
            u_parts.append(thrust_sum_max)
    C = ca.vertcat(*row_blocks) if row_blocks else ca.MX(0, n)
    l = ca.vertcat(*l_parts) if l_parts else ca.MX(0, 1)
    u = ca.vertcat(*u_parts) if u_parts else ca.MX(0, 1)
    l_box = ca.vec(u_lo)[full_index]
    u_box = ca.vec(u_hi)[full_index]

    # Scaling (`ConvexSRBMPC.qp_data`): u = scale * u_scaled, contact forces in units of force_scale.
    # Elementwise, in numpy's order: (sc_i H_ij) sc_j, C_ij sc_j.
    scale = np.array([force_scale if i < 3 else 1.0 for i in slot])
    sc = ca.DM(scale)
    rows_sc = ca.DM(np.repeat(scale[:, None], n, axis=1))
    cols_sc = ca.DM(np.repeat(scale[None, :], n, axis=0))
    H_s = (rows_sc * ca.densify(H)) * cols_sc
    outputs = [
        H_s,
        ca.densify(sc * g),
        ca.densify(C) * ca.DM(np.repeat(scale[None, :], C.shape[0], axis=0)) if C.shape[0] else ca.MX(0, n),
        ca.densify(l),
        ca.densify(u),
        ca.densify(l_box / sc),
        ca.densify(u_box / sc),
        ca.densify(ca.horzcat(ca.MX(n, NX), *[ca.vertcat(GT[k], ca.MX(n - GT[k].shape[0], NX)) for k in range(1, N + 1)])),
        ca.densify(ca.horzcat(*c)),
    ]
    name = "mpc_qp_data_stance" if stance[0] else "mpc_qp_data_flight"
    return ca.Function(name, inputs, outputs, list(QP_INPUT_NAMES), list(QP_OUTPUT_NAMES))
