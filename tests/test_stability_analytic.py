"""The analytic return-map Jacobian (SRB plant + HFA) against finite differences, piece by piece and whole.

Pieces: the staged step-map Jacobian against CasADi's Jacobian of the
plant's own step Function; the saltation matrix of one touchdown against
central differences of the flow map across it; the active-set QP
sensitivity against differences of the polished QP solution (both HFA QPs,
random data with active rows); the per-tick controller Jacobian against
differences of `HFAController.step` in flight and in stance; the section
maps. Whole: the in-place HFA orbit with the default parameters
(`analyse_orbit(method="both")`): measured max relative difference 1.9e-5
over the 185 entries above 1e-3, in d qd_3 / d q_1 = 1.1e-3, where the FD's
own error dominates (with twice the default steps that entry agrees to 9e-7;
the largest absolute difference over all entries is 2e-7 against |J| <= 4.8).
Cold compile cache: ~53 s for this file (most of it compiling the plant's and
the derivatives' C code once); warm: ~20 s.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math

import casadi as ca
import numpy as np
import proxsuite
import pytest

from hopopt.analysis.stability.analytic import (
    HFATickModel,
    analytic_jacobian,
    section_jacobians,
    solve_active_set,
)
from hopopt.analysis.stability.floquet import analyse_orbit, compare_jacobians
from hopopt.analysis.stability.orbit import COORDINATES, ReturnMap, jacobian_fd, to_full, to_reduced
from hopopt.analysis.stability.saltation import (
    N_EXT,
    UnsupportedHybridEvent,
    contact_vector,
    event_saltation,
    plant_derivatives,
    saltation_matrix,
)
from hopopt.experiment import make_controller
from hopopt.hfa import HFAController
from hopopt.hfa.allocation import QPStatus, build_functions, polish_qp
from hopopt.interface import Command, StateEstimate
from hopopt.models import so3
from hopopt.sim.actuators import Actuators
from hopopt.sim.contact import ContactFrame, ContactMode
from hopopt.sim.integrator import HybridIntegrator, IntegratorSettings
from hopopt.sim.loop import ControllerOff
from hopopt.sim.plant import NC, NU, NX, HybridState, InitialCondition

HFA = functools.partial(make_controller, "hfa")


@pytest.fixture(scope="module")
def analysis(params):
    """The in-place orbit with the analytic Jacobian for Newton and the multipliers, and FD beside it (~10 s)."""
    return analyse_orbit(params, HFA, method="both")


@pytest.fixture(scope="module")
def hop(analysis, params):
    """(return map, the orbit's hop recorded tick by tick)."""
    return_map = ReturnMap(params, HFA)
    x = analysis.orbit.fixed_point
    return return_map, return_map.simulator.run(return_map.full_state(x), return_map.v_des, record=True)


def _state(plant, x) -> HybridState:
    return plant.reset(InitialCondition(p=x[0:3], v=x[3:6], R=x[6:15].reshape(3, 3), omega=x[15:18], q=x[18:21],
                                        qd=x[21:24], thrust=x[24:27]))  # fmt: skip


def _tangent_basis(x) -> np.ndarray:
    """(27, 21): p, v, a body rotation R hat(e_a), omega, q, qd, thrust (the plant state's tangent space)."""
    R = x[6:15].reshape(3, 3)
    V = np.zeros((NX, 21))
    for c, i in enumerate(list(range(0, 6)) + list(range(15, 27))):
        V[i, c if c < 6 else c + 3] = 1.0
    for a in range(3):
        V[6:15, 6 + a] = (R @ so3.hat(np.eye(3)[a])).ravel()
    return V


def _perturbed(x, dx, amount) -> np.ndarray:
    """x moved by amount * dx (21,) in the tangent coordinates of `_tangent_basis` (R by the exponential map)."""
    out = x.copy()
    out[0:6] += amount * dx[0:6]
    out[15:27] += amount * dx[9:21]
    out[6:15] = (x[6:15].reshape(3, 3) @ so3.exp(amount * dx[6:9])).ravel()
    return out


def _max_rel(A, B, threshold=1e-3) -> float:
    mask = np.abs(B) > threshold
    return float(np.max(np.abs(A - B)[mask] / np.abs(B)[mask]))


# --------------------------------------------------------------------------- #
# The whole return map
# --------------------------------------------------------------------------- #


def test_analytic_return_map_jacobian_matches_fd_on_the_in_place_orbit(analysis):
    """Every entry above 1e-3 within 1e-4 relative of the central differences (two step sizes agreeing to 6e-8)."""
    assert analysis.method == "analytic" and analysis.requested_method == "both"
    assert analysis.analytic_fallback_reason is None
    an, fd = analysis.analytic, analysis.jacobian
    assert an.trusted and an.issues == ()
    assert fd.consistent and fd.switches == ()
    assert analysis.fd_vs_analytic_max_rel < 1e-4  # measured 1.9e-5 (qd_3 / q_1, an entry of 1.1e-3)
    assert compare_jacobians(an, fd)[0] == analysis.fd_vs_analytic_max_rel
    # What the analytic Jacobian is made of, on this orbit: one located touchdown, one liftoff at a tick start.
    assert [(name, how) for name, _, how in an.events] == [("touchdown", "located"), ("liftoff", "at start")]
    assert an.model_error < 1e-9 and an.replay_error < 1e-12
    # The multipliers from either Jacobian agree; the vertical flip multiplier dominates.
    fd_values = np.sort_complex(np.linalg.eigvals(fd.matrix))
    an_values = np.sort_complex(analysis.floquet.multipliers)
    assert np.max(np.abs(fd_values - an_values)) < 1e-3
    assert analysis.floquet.multipliers[0].real < -1.5
    assert analysis.decay_check.rel_error < 0.05


def test_analytic_matches_fd_on_a_forward_orbit(params):
    """At 0.4 m/s forward the Raibert offset, the swing-reaction feedforward (`hfa_flight_residual`)
    and the non-symmetric QP rows are all nonzero, which the in-place orbit cannot exercise."""
    forward = analyse_orbit(params, HFA, v_des=(0.4, 0.0), method="both")
    assert forward.method == "analytic" and forward.analytic_fallback_reason is None
    assert forward.orbit.newton_residual < 1e-8
    assert abs(forward.orbit.fixed_point[COORDINATES.index("v_x")]) > 0.3  # a genuinely forward orbit
    assert forward.fd_vs_analytic_max_rel < 1e-4  # measured 8.6e-5 (z / q_2)


def test_analysis_json_reports_both_jacobians(analysis):
    record = json.loads(json.dumps(analysis.to_json(), allow_nan=False))
    assert record["method"] == "analytic" and record["requested_method"] == "both"
    assert record["analytic_fallback_reason"] is None
    assert record["fd_vs_analytic_max_rel"] == pytest.approx(analysis.fd_vs_analytic_max_rel)
    assert set(record["fd_vs_analytic_entry"]) <= set(COORDINATES)
    assert record["analytic"]["trusted"] and record["analytic"]["issues"] == []
    assert record["fd_consistent"] is True


def test_wide_fd_steps_are_reported_as_untrusted(hop, analysis):
    """With 3 mm of apex height the touchdown detection moves by a tick inside the stencil: the trust check says so."""
    return_map, _ = hop
    steps = return_map.fd_steps()
    steps[COORDINATES.index("z")] = 3e-3
    wide = analytic_jacobian(return_map, analysis.orbit.fixed_point, steps=steps)
    assert not wide.trusted
    assert any("phase_machine" in issue and "along z" in issue for issue in wide.issues)
    assert np.array_equal(wide.matrix, analysis.analytic.matrix)  # the derivative itself does not depend on the steps
    assert jacobian_fd(return_map, analysis.orbit.fixed_point, steps=steps, check=False).switches != ()


def test_per_tick_jacobians_compose_to_the_hop(hop, analysis):
    """The kept M_k (30 x 30) chained with the section maps give the same matrix."""
    return_map, record = hop
    an = analytic_jacobian(return_map, analysis.orbit.fixed_point, keep_ticks=True)
    assert an.tick_jacobians.shape == (record.n_ticks, N_EXT, N_EXT)
    d_full, d_reduced = section_jacobians(analysis.orbit.fixed_point, record.x_end)
    P = np.vstack([d_full, np.zeros((3, len(COORDINATES)))])
    for M in an.tick_jacobians:
        P = M @ P
    assert np.allclose(d_reduced @ P[:NX], an.matrix, rtol=0, atol=1e-10 * np.max(np.abs(an.matrix)))


def test_analytic_refuses_controllers_without_the_hfa_functions(params):
    off = ReturnMap(params, lambda p: ControllerOff(p.hfa.rate_hz))
    with pytest.raises(ValueError, match="supports the HFA controllers only"):
        analytic_jacobian(off, off.initial_guess())
    with pytest.raises(ValueError, match="supports the HFA controllers only"):
        analyse_orbit(params, lambda p: ControllerOff(p.hfa.rate_hz), method="analytic")
    with pytest.raises(ValueError, match="method"):
        analyse_orbit(params, HFA, method="exact")
    with pytest.raises(TypeError, match="ReturnMap"):
        analytic_jacobian(lambda x: x, np.zeros(17))


# --------------------------------------------------------------------------- #
# Plant: step Jacobian, saltation
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("mode", [ContactMode.FLIGHT, ContactMode.RIGID_STICK])
def test_step_jacobian_is_casadis_jacobian_of_the_plant_step(hop, mode):
    """The stage-by-stage chain equals ca.jacobian of the plant's own step Function (and its value the plant's step)."""
    return_map, record = hop
    plant = return_map.simulator.plant
    k = 50 if mode is ContactMode.FLIGHT else 130
    x = record.tick_states[k]
    state = HybridState(x=x.copy(), mode=mode, frame=None, patch=0)
    if mode is ContactMode.RIGID_STICK:
        foot, _ = plant._foot_kinematics(state)
        state.frame = ContactFrame.at(foot + np.array([1e-3, -2e-3, 5e-4]), np.array([0.0, 0.0, 1.0]), 0)
    c = contact_vector(plant, state)
    u = plant.pack_input(np.array([5.0, 6.0, 7.0]), np.array([0.3, 0.2, 0.25]))
    h = 4e-4
    step = plant_derivatives(plant).step_jacobian(x, u, c, h, mode)
    out = plant.step(state, u, h)
    assert np.array_equal(step.x_next, out.x) and np.array_equal(step.guards, out.guards)
    function = plant.functions["symbolic"][mode]
    z = ca.SX.sym("z", function.nnz_in(0))
    J = np.array(ca.Function("J", [z], [ca.jacobian(function(z)[: NX + 2], z)])(np.concatenate([x, u, c, [h]])))
    reference = np.hstack([J[:, :NX], J[:, NX : NX + 6], J[:, NX + NU : NX + NU + 3], J[:, -1:]])
    assert np.max(np.abs(step.d_dw - reference)) < 1e-12 * max(1.0, np.max(np.abs(reference)))


def test_saltation_matrix_of_a_bouncing_ball():
    """z, v with the guard z and the reset v+ = -e v-: S = [[-e, 0], [-(1 + e) g / v-, -e]]."""
    e, g, v = 0.7, 9.81, -2.0
    S = saltation_matrix(np.diag([1.0, -e]), [v, -g], [-e * v, -g], [1.0, 0.0])
    assert np.allclose(S, [[-e, 0.0], [-(1 + e) * g / v, -e]])
    with pytest.raises(ValueError, match="grazes"):
        saltation_matrix(np.eye(2), [0.0, -g], [0.0, -g], [1.0, 0.0])


def test_saltation_matrix_through_a_touchdown_matches_fd(hop):
    """d x(t_end) / d x(t_start) across the orbit's touchdown (held input): Phi_after S Phi_before against FD, 1e-5."""
    return_map, record = hop
    plant = return_map.simulator.plant
    derivatives = plant_derivatives(plant)
    k = record.event_ticks[[r.name for r in record.event_records].index("touchdown")]
    u = plant.pack_input(record.tick_inputs[k][0:3], record.tick_inputs[k][3:6])
    start = _state(plant, record.tick_states[k])
    plant.accept(start, plant.step(start, u, 1e-3))  # ~0.14 ms before the touchdown
    x_start, T = start.x.copy(), 3e-4  # one flight sub-step to the event, one stick sub-step after it

    def flow(x):
        state, events = _state(plant, x), []
        integrator = HybridIntegrator(plant, IntegratorSettings(time_tol=1e-15))
        integrator.start(state, u, 0.0, events)
        integrator.advance(state, u, 0.0, T, events)
        assert [r.name for r in events] == ["touchdown"]
        return state.x.copy(), events[0].t

    _, t_event = flow(x_start)
    before = derivatives.step_jacobian(x_start, u, contact_vector(plant, start), t_event, ContactMode.FLIGHT)
    pre = _state(plant, x_start)
    plant.accept(pre, plant.step(pre, u, t_event))
    S = event_saltation(derivatives, pre, u, "touchdown")
    post = pre.copy()
    next(ev for ev in plant.events(pre.mode, pre) if ev.name == "touchdown").reset(post, u)
    after = derivatives.step_jacobian(post.x, u, contact_vector(plant, post), T - t_event, post.mode)
    phi_before = np.vstack([before.d_dx[:NX], np.zeros((3, NX))])  # the anchor is set by the event
    phi_after = np.hstack([after.d_dx[:NX], after.d_da[:NX]])  # the stick step depends on it
    V = _tangent_basis(x_start)
    analytic = phi_after @ S.matrix @ phi_before @ V
    eps = 1e-6
    fd = np.column_stack([(flow(_perturbed(x_start, e, eps))[0] - flow(_perturbed(x_start, e, -eps))[0]) / (2 * eps)
                          for e in np.eye(21)])  # fmt: skip
    assert _max_rel(analytic, fd) < 1e-5  # measured 1.4e-6
    assert S.time_gradient @ S.f_minus == pytest.approx(-1.0)


def test_unsupported_events_and_modes_are_refused(hop):
    return_map, record = hop
    derivatives = plant_derivatives(return_map.simulator.plant)
    with pytest.raises(UnsupportedHybridEvent, match="slip"):
        derivatives.reset_jacobian("slip", record.tick_states[0])
    with pytest.raises(UnsupportedHybridEvent, match="RIGID_SLIP"):
        derivatives.step_jacobian(record.tick_states[0], np.zeros(NU), np.zeros(NC), 1e-3, ContactMode.RIGID_SLIP)


# --------------------------------------------------------------------------- #
# Controller: QP sensitivity, per-tick Jacobian
# --------------------------------------------------------------------------- #


def _polished(H, g, C, l, u) -> np.ndarray:
    qp = proxsuite.proxqp.dense.QP(H.shape[0], 0, C.shape[0])
    qp.settings.eps_abs, qp.settings.eps_rel, qp.settings.verbose = 1e-11, 0.0, False
    qp.init(H, g, None, None, C, l, u)
    qp.solve()
    result = polish_qp(H, g, C, l, u, qp.results.x, qp.results.z)
    assert result.accepted
    return result.x


def _random_qp_data(params, leg, which: str, rng):
    """The HFA's own QP data at a random state that loads the bounds (large moment demands)."""
    functions = build_functions(params)
    R = so3.exp(rng.normal(scale=0.2, size=3))
    if which == "propeller":
        out = functions["hfa_propeller_qp_data"](rng.normal(scale=3.0, size=3), R)
        n, m = 3, 4
    else:
        r_c = np.array([rng.normal(scale=0.05), rng.normal(scale=0.05), -0.44])
        J = np.asarray(leg.jacobian(leg.ik(R.T @ r_c)))
        out = functions["hfa_stance_qp_data"](rng.uniform(50, 300), rng.normal(scale=15.0, size=3), r_c, R, J)[:5]
        n, m = 2, params.hfa.friction_polygon_sides + 3
    H, g, C, l, u = (np.array(a) for a in out)
    return H.reshape(n, n), g.reshape(n), C.reshape(m, n), l.reshape(m), u.reshape(m)


@pytest.mark.parametrize("which", ["stance", "propeller"])
def test_qp_sensitivity_matches_fd_of_the_polished_solution(params, leg, which):
    """dx/d(H, g, C, l, u) on the active set against central differences of ProxSuite + polish_qp, random directions."""
    rng = np.random.default_rng(7 if which == "stance" else 3)
    checked = with_active = 0
    for _ in range(40):
        H, g, C, l, u = _random_qp_data(params, leg, which, rng)
        qp = solve_active_set(H, g, C, l, u, _polished(H, g, C, l, u))
        assert qp.consistent, qp.reason
        n, m = H.shape[0], C.shape[0]
        A = rng.normal(size=(n, n))
        direction = (A + A.T, rng.normal(size=n), rng.normal(size=(m, n)), rng.normal(size=m), rng.normal(size=m))
        dx, dz = qp.derivative(*(d[None] for d in direction))
        value, grad = qp.margins(dx, dz, *(d[None] for d in direction[2:]))
        eps = 1e-7
        if np.any(value < 100 * eps * (1 + np.abs(grad[0]))):
            continue  # the active set changes within the difference: not a derivative
        plus = _polished(*(a + eps * d for a, d in zip((H, g, C, l, u), direction)))
        minus = _polished(*(a - eps * d for a, d in zip((H, g, C, l, u), direction)))
        fd = (plus - minus) / (2 * eps)
        assert np.max(np.abs(dx[0] - fd)) < 1e-6 * max(1.0, np.max(np.abs(fd)))
        checked += 1
        with_active += int(np.any(qp.active != 0))
    assert checked >= 20 and with_active >= 5


def _controller_output(controller, actuators, x):
    estimate = StateEstimate(p=x[0:3], v=x[3:6], R=x[6:15].reshape(3, 3), omega=x[15:18], q=x[18:21], qd=x[21:24])
    controller.reset(estimate)  # cold QPs, the phase from the leg length: a pure function of x
    actuation = controller.step(0.0, estimate, Command(v_xy_des=np.zeros(2)))
    applied = actuators.apply(actuation.tau_m, actuation.thrusts)
    return np.concatenate([applied.tau_m, applied.thrust_cmd]), actuation


@pytest.mark.parametrize("phase", [0, 1])
def test_controller_jacobian_matches_fd_of_the_hfa_step(params, hop, phase):
    """du/dx of the applied (tau_m, thrust_cmd) at an orbit tick moved off the symmetric orbit, against FD of step()."""
    _, record = hop
    k = 40 if phase == 0 else 130
    rng = np.random.default_rng(phase)
    # Off the symmetric orbit (equal hip angles make the motors tie in the max of f_cz_max, a kink).
    x = _perturbed(record.tick_states[k], np.concatenate([[0, 0, 0], rng.normal(scale=0.3, size=3), rng.normal(scale=0.05, size=3),
                                                          rng.normal(scale=0.5, size=3), rng.normal(scale=0.02, size=3),
                                                          rng.normal(scale=0.5, size=3), np.zeros(3)]), 1.0)  # fmt: skip
    controller, actuators = HFAController(params), Actuators(params)
    _, actuation = _controller_output(controller, actuators, x)
    diagnostics = actuation.diagnostics
    assert diagnostics["phase"] == phase and diagnostics["propeller_qp_status"] == QPStatus.SOLVED == 0
    tick = HFATickModel(controller).jacobian(x, phase, np.concatenate([actuation.tau_m, actuation.thrusts]), diagnostics,
                                             np.zeros(2), params.hfa.h_des)  # fmt: skip
    assert tick.model_error < 1e-12
    eps = 1e-6
    fd = np.column_stack([(_controller_output(controller, actuators, x + eps * e)[0]
                           - _controller_output(controller, actuators, x - eps * e)[0]) / (2 * eps) for e in np.eye(NX)])  # fmt: skip
    assert np.max(np.abs(tick.du_dx - fd)) < 1e-6 * np.max(np.abs(fd))
    assert np.max(np.abs(fd)) > 1.0  # a genuine dependence was checked


def test_section_jacobians_match_fd():
    rng = np.random.default_rng(1)
    x_red = np.concatenate([[0.7], rng.normal(scale=0.3, size=2), rng.normal(scale=0.2, size=2), rng.normal(size=12)])
    x_full = to_full(x_red, yaw=0.4, position_xy=(0.3, -0.2))
    d_full, d_reduced = section_jacobians(x_red, x_full)
    eps = 1e-6
    fd_full = np.column_stack([(to_full(x_red + eps * e) - to_full(x_red - eps * e)) / (2 * eps) for e in np.eye(17)])
    fd_reduced = np.column_stack([(to_reduced(x_full + eps * e) - to_reduced(x_full - eps * e)) / (2 * eps) for e in np.eye(NX)])
    assert np.max(np.abs(d_full - fd_full)) < 1e-9 and np.max(np.abs(d_reduced - fd_reduced)) < 1e-9
    assert math.isclose(float(d_reduced[1, 3]), math.cos(0.4), abs_tol=1e-12)  # v_x of the heading frame sees v_x cos(yaw)


def test_a_kink_of_the_vertical_force_limit_is_an_issue(params, hop):
    """With equal hip angles the motors tie in f_cz_max's max: where f_cz_des is scaled to it, the tick is flagged."""
    _, record = hop
    rng = np.random.default_rng(1)
    x = _perturbed(record.tick_states[130], np.concatenate([[0, 0, 0], rng.normal(scale=0.3, size=3), rng.normal(scale=0.05, size=3),
                                                            rng.normal(scale=0.5, size=3), np.zeros(3), rng.normal(scale=0.5, size=3),
                                                            np.zeros(3)]), 1.0)  # fmt: skip
    controller, actuators = HFAController(params), Actuators(params)
    _, actuation = _controller_output(controller, actuators, x)
    assert actuation.diagnostics["f_cz_scaled"] == 1
    tick = HFATickModel(controller).jacobian(x, 1, np.concatenate([actuation.tau_m, actuation.thrusts]), actuation.diagnostics,
                                             np.zeros(2), params.hfa.h_des)  # fmt: skip
    assert any("kink" in issue for issue in tick.issues)
    assert any("at its limit" in note for note in tick.notes)  # hip torques on their bound: noted, not an issue


@pytest.mark.parametrize("failure", ["untrusted", "not covered"])
def test_analyse_orbit_falls_back_to_fd_and_says_why(params, analysis, monkeypatch, failure):
    """method="analytic" where the analytic Jacobian cannot be used: FD gives the multipliers, the JSON says why."""
    import hopopt.analysis.stability.floquet as floquet_module

    real = floquet_module.analytic_jacobian

    def forced(return_map, x, **kwargs):
        if failure == "not covered":
            raise UnsupportedHybridEvent("event 'slip' is not covered")
        return dataclasses.replace(real(return_map, x, **kwargs), trusted=False, issues=("tick 7 forced: margin 0",))

    monkeypatch.setattr(floquet_module, "analytic_jacobian", forced)
    result = analyse_orbit(params, HFA, method="analytic", x0=analysis.orbit.fixed_point, decay_hops=1)
    record = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert result.method == record["method"] == "fd" and record["requested_method"] == "analytic"
    assert ("forced" if failure == "untrusted" else "not covered") in record["analytic_fallback_reason"]
    assert result.jacobian is not None and result.jacobian.consistent
    assert (result.analytic is None) == (failure == "not covered")
    assert np.allclose(result.floquet.multipliers, analysis.floquet.multipliers, atol=1e-3)


def test_analytic_method_alone_uses_no_finite_differences(params, analysis):
    result = analyse_orbit(params, HFA, method="analytic", x0=analysis.orbit.fixed_point, decay_hops=1)
    record = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert result.method == "analytic" and result.jacobian is None and record["fd_steps"] is None
    assert record["fd_vs_analytic_max_rel"] is None and record["analytic"]["trusted"]
    assert np.allclose(result.floquet.multipliers, analysis.floquet.multipliers, atol=1e-8)
