"""Events of the real plants against independent references: touchdown impacts, liftoff, slip -> stick, the Zeno guard.

* the SRB touchdown impulse against a hand-built M, J_c (finite-difference leg
  Jacobian) and the stick / Coulomb-slide impulse written from them;
* the multibody touchdown impulse against one KKT solve with the mass matrix
  (`pinocchio.crba`) and the loop-closure Jacobians, not `constraintDynamics`;
* `plastic_impact` on the cone edge and on a Coulomb slide worked out by hand;
* liftoff of a rigid-legged robot from an undamped linear floor: a mass on a
  spring, closed form;
* the slip -> stick event of the SRB plant against scipy on the reference
  equations of `test_sim_plant` with an event function;
* the Zeno guard on the SRB plant's own touchdown / liftoff chain.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hopopt.models import so3
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.sim import ContactLaw, ContactMode, ControllerOff, Terrain, simulate
from hopopt.sim.contact import ContactFrame, plastic_impact
from hopopt.sim.integrator import HybridIntegrator, IntegratorSettings
from hopopt.sim.plant import InitialCondition, MultibodyPlant, SRBPlant

from test_sim_plant import _Reference

E_Z = np.array([0.0, 0.0, 1.0])


def _flat(law):
    return Terrain.flat(law).realize(np.random.default_rng(0))


def _fd_jacobian(leg, q, eps=1e-6):
    """dp_foot/dq by central differences of the forward kinematics (not `Leg3RSR.jacobian`)."""
    return np.column_stack([(leg.fk(q + eps * e) - leg.fk(q - eps * e)) / (2 * eps) for e in np.eye(3)])


def _srb_at_touchdown(params, law, v, omega, qd, rpy, foot_xy=(0.03, -0.02)):
    """An SRB plant and a flight state whose foot is exactly on the floor (z = 0), moving as given."""
    plant = SRBPlant(params, _flat(law))
    leg = plant.leg
    R = np.asarray(so3.rpy_to_R(np.array(rpy)))
    q = leg.ik([foot_xy[0], foot_xy[1], -0.45])
    state = plant.reset(InitialCondition(p=np.array([0.0, 0.0, 1.0]), v=np.array(v), R=R, omega=np.array(omega), q=q,
                                         qd=np.array(qd), thrust=np.zeros(3)))  # fmt: skip
    state.x[0:3] = -R @ leg.fk(q)  # foot at the world origin
    return plant, state


def _hand_contact_model(params, x):
    """M (9, 9), J_c (3, 9), nu (9,) of the SRB plant written out: nu = (v W, omega B, qd), J_c nu = foot velocity."""
    r = params.robot
    leg = Leg3RSR(params)
    R, q = x[6:15].reshape(3, 3), x[18:21]
    p_foot = leg.fk(q)
    M = np.diag(np.r_[[r.mass] * 3, np.zeros(3), [r.leg.motor_armature] * 3])
    M[3:6, 3:6] = r.inertia
    J_c = np.hstack([np.eye(3), -R @ so3.hat_np(p_foot), R @ _fd_jacobian(leg, q)])
    nu = np.concatenate([x[3:6], x[15:18], x[21:24]])
    return M, J_c, nu, R, p_foot


def test_srb_touchdown_impact_is_the_hand_computed_stick_impulse(params):
    """Plastic stick impact: P = -(J_c M^-1 J_c^T)^-1 u_minus; zero foot velocity after; momenta jump by P."""
    law = ContactLaw("rigid", mu=0.8)
    plant, state = _srb_at_touchdown(params, law, v=(0.3, -0.2, -1.5), omega=(0.5, -0.3, 0.2), qd=(1.0, -2.0, 0.5),
                                     rpy=(0.06, -0.04, 0.3))  # fmt: skip
    x_minus = state.x.copy()
    M, J_c, nu, R, p_foot = _hand_contact_model(params, x_minus)
    u_minus = J_c @ nu
    np.testing.assert_allclose(plant.true_state(state).foot_velocity, u_minus, atol=1e-8)
    W = J_c @ np.linalg.solve(M, J_c.T)
    P_hand = -np.linalg.solve(W, u_minus)
    assert P_hand[2] > 0 and np.linalg.norm(P_hand[:2]) < law.mu * P_hand[2]  # inside the cone: a stick impact
    info = plant._reset_touchdown(state, plant.zero_input)
    P = np.array(info["impulse"])
    assert not info["sliding"] and not info["painleve"] and state.mode is ContactMode.RIGID_STICK
    np.testing.assert_allclose(P, P_hand, rtol=1e-7, atol=1e-9)
    # Plastic: the foot is at rest after the impact.
    assert np.linalg.norm(plant.true_state(state).foot_velocity) < 1e-9
    # Momentum jumps equal to the impulse: linear m dv = P; angular (body) I d omega = p_foot x R^T P;
    # each armature J_m d qd = (J^T R^T P)_i, the impulsive joint torque.
    x = state.x
    m, I, J_m = params.robot.mass, params.robot.inertia, params.robot.leg.motor_armature
    np.testing.assert_allclose(m * (x[3:6] - x_minus[3:6]), P, atol=1e-9)
    np.testing.assert_allclose(I @ (x[15:18] - x_minus[15:18]), np.cross(p_foot, R.T @ P), atol=1e-9)
    np.testing.assert_allclose(J_m * (x[21:24] - x_minus[21:24]), _fd_jacobian(plant.leg, x[18:21]).T @ R.T @ P, atol=1e-8)
    # Energy is lost, by exactly the kinetic energy of the foot's relative motion: -1/2 u^T W^-1 u.
    T = lambda xx: 0.5 * np.concatenate([xx[3:6], xx[15:18], xx[21:24]]) @ M @ np.concatenate([xx[3:6], xx[15:18], xx[21:24]])  # noqa: E731
    assert T(x) - T(x_minus) == pytest.approx(-0.5 * u_minus @ np.linalg.solve(W, u_minus), rel=1e-7)


def test_srb_touchdown_on_slippery_ground_is_a_coulomb_slide(params):
    """Low friction: the impulse lies on the cone, opposes the post-impact slip; the normal velocity is removed."""
    law = ContactLaw("rigid", mu=0.1)
    plant, state = _srb_at_touchdown(params, law, v=(0.8, 0.3, -1.2), omega=(0.2, 0.4, 0.0), qd=(0.5, 0.5, -1.0),
                                     rpy=(0.1, 0.05, -0.2))  # fmt: skip
    M, J_c, nu, _, _ = _hand_contact_model(params, state.x)
    W = J_c @ np.linalg.solve(M, J_c.T)
    u_minus = J_c @ nu
    info = plant._reset_touchdown(state, plant.zero_input)
    assert info["sliding"] and not info["painleve"] and state.mode is ContactMode.RIGID_SLIP
    P = np.array(info["impulse"])
    P_n, P_t = P[2], P[:2]
    assert P_n > 0 and np.linalg.norm(P_t) == pytest.approx(law.mu * P_n, rel=1e-9)
    u_plus = plant.true_state(state).foot_velocity
    np.testing.assert_allclose(u_plus, u_minus + W @ P, atol=1e-8)  # the hand Delassus matrix
    assert abs(u_plus[2]) < 1e-9
    s = u_plus[:2] / np.linalg.norm(u_plus[:2])
    np.testing.assert_allclose(P_t, -law.mu * P_n * s, atol=1e-8)  # friction against the slip
    np.testing.assert_allclose(state.s_ref[:2], s, atol=1e-8)
    # The stick impulse was not admissible here (outside the cone).
    stick = -np.linalg.solve(W, u_minus)
    assert np.linalg.norm(stick[:2]) > law.mu * stick[2]


def test_plastic_impact_on_the_cone_edge_and_a_worked_slide():
    """Two impacts worked out by hand (W with the y axis decoupled, u_y = 0, so the slide is along +-x).

    W = [[1, 0, 0.8], [0, 1, 0], [0.8, 0, 1]], u = (-0.5, 0, -1), mu = 0.5: the
    stick impulse -W^-1 u = (-5/6, 0, 5/3) lies exactly on the cone edge
    (|P_t| = mu P_n). The foot must stop (plastic) with that impulse, whether
    it is reported as a stick or, through the round-off of the cone test, as
    Painleve's case (the flag then only means "no strictly sliding solution":
    for a positive definite W an impact solution always exists).
    Same W, u = (1, 0, -1), mu = 0.2: the stick impulse (-5, 0, 5) is outside the
    cone; the slide along +x has P_n = 1 / (W_nn - mu W_nx) = 1 / 0.84 and leaves
    u_plus,x = 1 + P_n (0.8 - 0.2).
    """
    W = np.array([[1.0, 0.0, 0.8], [0.0, 1.0, 0.0], [0.8, 0.0, 1.0]])
    edge = plastic_impact(W, np.array([-0.5, 0.0, -1.0]), E_Z, 0.5)
    np.testing.assert_allclose(edge.impulse, [-5 / 6, 0.0, 5 / 3], rtol=1e-12)
    np.testing.assert_allclose(edge.u_plus, 0.0, atol=1e-12)
    assert not edge.sliding
    u_minus = np.array([1.0, 0.0, -1.0])
    stick = -np.linalg.solve(W, u_minus)
    assert np.linalg.norm(stick[:2]) > 0.2 * stick[2]
    slide = plastic_impact(W, u_minus, E_Z, 0.2)
    P_n = 1 / (1.0 - 0.2 * 0.8)
    assert slide.sliding and not slide.painleve
    np.testing.assert_allclose(slide.impulse, P_n * np.array([-0.2, 0.0, 1.0]), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(slide.u_plus, [1 + P_n * (0.8 - 0.2), 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(slide.slip_direction, [1.0, 0.0, 0.0], atol=1e-9)


# --------------------------------------------------------------------------- #
# Multibody touchdown against one KKT solve
# --------------------------------------------------------------------------- #


def test_multibody_touchdown_impulse_matches_an_independent_kkt_solve(params):
    """[M, -G^T, -J_f^T; G, 0, 0; J_f, 0, 0] (dv, lambda, P) = (0, 0, -J_f v): the loops stay closed, the foot stops."""
    import pinocchio as pin

    law = ContactLaw("rigid", mu=0.8)
    plant = MultibodyPlant(params, _flat(law))
    leg = plant.leg
    R = np.asarray(so3.rpy_to_R(np.array([0.05, -0.03, 0.2])))
    state = plant.reset(InitialCondition(p=np.array([0.0, 0.0, 1.0]), v=np.array([0.2, -0.1, -1.4]), R=R,
                                         omega=np.array([0.3, -0.4, 0.1]), q=leg.ik([0.02, 0.01, -0.45]),
                                         qd=np.array([0.8, -1.0, 0.4]), thrust=np.zeros(3)))  # fmt: skip
    nq, nv = plant.nq, plant.nv
    foot, _ = plant._foot_kinematics(state)
    state.x[2] -= foot[2]  # the foot on the floor
    foot, _ = plant._foot_kinematics(state)
    assert abs(foot[2]) < 1e-12
    q, v = state.x[:nq].copy(), state.x[nq : nq + nv].copy()
    model = plant.model
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T  # the armature is in model.armature
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    lin = lambda frame: pin.getFrameJacobian(model, data, frame, LWA)[:3]  # noqa: E731
    G = np.vstack([lin(a) - lin(b) for a, b in plant.knee_frames])  # knee point coincidences
    J_f = lin(plant.foot_id)
    assert np.abs(G @ v).max() < 1e-8  # the loops are closed before the impact
    n_c = G.shape[0]
    K = np.zeros((nv + n_c + 3, nv + n_c + 3))
    K[:nv, :nv] = M
    K[:nv, nv : nv + n_c] = -G.T
    K[:nv, nv + n_c :] = -J_f.T
    K[nv : nv + n_c, :nv] = G
    K[nv + n_c :, :nv] = J_f
    rhs = np.concatenate([np.zeros(nv + n_c), -J_f @ v])
    solution = np.linalg.lstsq(K, rhs, rcond=None)[0]
    dv, P_kkt = solution[:nv], solution[nv + n_c :]
    assert P_kkt[2] > 0 and np.linalg.norm(P_kkt[:2]) < law.mu * P_kkt[2]  # a stick impact
    h_before = pin.computeCentroidalMomentum(model, data, q, v)
    linear_before, angular_before = h_before.linear.copy(), h_before.angular.copy()
    com = pin.centerOfMass(model, data, q).copy()
    info = plant._reset_touchdown(state, plant.zero_input)
    assert not info["sliding"] and not info["painleve"]
    np.testing.assert_allclose(info["impulse"], P_kkt, rtol=1e-6, atol=1e-8)
    v_plus = state.x[nq : nq + nv]
    np.testing.assert_allclose(v_plus, v + dv, atol=1e-7 * max(1.0, np.abs(dv).max()))
    _, u_foot = plant._foot_kinematics(state)
    assert np.linalg.norm(u_foot) < 1e-8
    # Centroidal momentum jumps by the impulse (and its moment about the CoM).
    h_after = pin.computeCentroidalMomentum(model, data, q, v_plus)
    np.testing.assert_allclose(h_after.linear - linear_before, P_kkt, atol=1e-7)
    np.testing.assert_allclose(h_after.angular - angular_before, np.cross(foot - com, P_kkt), atol=1e-7)


# --------------------------------------------------------------------------- #
# Liftoff from an undamped linear floor: a mass on a spring
# --------------------------------------------------------------------------- #


def test_liftoff_time_of_a_rigid_leg_on_a_linear_floor(params, tmp_path):
    """A rigid-legged, level robot (hip armature 1e9 kg m^2: the joints cannot move) dropped onto f = k d.

    Foot straight below the CoM, so the trunk does not turn: a point mass m on
    a spring. Touching down at v0 = sqrt(2 g h), it oscillates about
    d_eq = m g / k with amplitude A = sqrt(d_eq^2 + (v0 / w)^2), w = sqrt(k / m),
    and leaves the floor (d = 0) after (pi + 2 asin(d_eq / A)) / w.
    """
    leg = dataclasses.replace(params.robot.leg, motor_armature=1e9)
    rigid = dataclasses.replace(params, robot=dataclasses.replace(params.robot, leg=leg))
    k, apex = 2.0e4, 0.6123
    path = tmp_path / "spring.toml"
    path.write_text(
        f'duration_s = 0.4\nsensing = "ideal"\n[initial]\napex_height_m = {apex}\n[command]\nt_s = [0.0]\n'
        f'v_x_mps = [0.0]\nv_y_mps = [0.0]\n[[terrain]]\nname = "spring"\nlaw = "compliant"\nmu = 0.8\n'
        f"stiffness_Npm = {k}\ndamping_Nspm = 0.0\nexponent = 1.0\n"
    )
    log = simulate(rigid, str(path), ControllerOff(), progress=False).log
    m, g = params.robot.mass, params.robot.gravity
    h = apex - params.robot.l0
    t_td, v0 = math.sqrt(2 * h / g), math.sqrt(2 * g * h)
    w = math.sqrt(k / m)
    d_eq = m * g / k
    A = math.hypot(d_eq, v0 / w)
    t_lo = t_td + (math.pi + 2 * math.asin(d_eq / A)) / w
    touchdown, liftoff = log.events_named("touchdown")[0], log.events_named("liftoff")[0]
    assert abs(touchdown.t - t_td) < 1e-9
    assert abs(liftoff.t - t_lo) < 1e-8, liftoff.t - t_lo
    # Elastic: the CoM leaves with the touchdown speed (sampled at the next tick, gravity since).
    k_after = np.flatnonzero(log["t"] > liftoff.t)[0]
    assert log["v_z"][k_after] == pytest.approx(v0 - g * (log["t"][k_after] - liftoff.t), abs=1e-6)
    # Not a multiple of the tick: the event was located inside a step.
    assert abs(t_lo / 0.002 - round(t_lo / 0.002)) > 0.01


# --------------------------------------------------------------------------- #
# Slip -> stick against the reference with an event function
# --------------------------------------------------------------------------- #


@pytest.mark.xfail(strict=True, reason="issue 15, bug in src (reported): in RIGID_SLIP the plant never locates the stick "
                   "event when friction stops the light foot within a sub-step (reference: stops after 71 us; the plant "
                   "keeps sliding at 0.05 m/s over 50 ms with 0.5 ms sub-steps, and stalls at 0.8 mm/s with 10 us steps)")
def test_slip_to_stick_event_matches_the_reference(params):
    """A foot sliding at 5 cm/s on rigid ground (mu = 0.4) is stopped by friction; the stick event, the re-anchoring."""
    law = ContactLaw("rigid", mu=0.4)
    plant = SRBPlant(params, _flat(law))
    state = plant.reset(InitialCondition(p=np.array([0.0, 0.0, 0.7]), v=np.zeros(3), R=np.eye(3), omega=np.zeros(3),
                                         q=plant.leg.ik([0.0, 0.0, -0.44]), qd=np.zeros(3), thrust=np.zeros(3)))  # fmt: skip
    foot = plant.true_state(state).foot
    state.x[3:6] = [0.05, 0.02, 0.0]  # the trunk (and with qd = 0 the foot) slides
    state.mode = ContactMode.RIGID_SLIP
    state.frame = ContactFrame.at(foot, E_Z, 0)
    u_foot = plant.true_state(state).foot_velocity
    s0 = np.array([u_foot[0], u_foot[1], 0.0]) / np.linalg.norm(u_foot[:2])
    state.s_ref = s0.copy()
    u = plant.pack_input(np.array([3.0, 3.0, 3.0]), np.zeros(3))  # hips push the foot down: loaded
    ref = _Reference(params, u, ContactMode.RIGID_SLIP, state.frame, law, s_ref=s0)

    def stopped(_t, y):
        w = ref.foot_velocity(y)
        return w[:2] @ s0[:2]

    stopped.terminal, stopped.direction = True, -1
    sol = solve_ivp(ref.rhs, (0.0, 0.05), state.x.copy(), method="DOP853", rtol=1e-11, atol=1e-12, events=stopped)
    assert sol.t_events[0].size == 1
    t_stick = float(sol.t_events[0][0])
    assert 2e-5 < t_stick < 0.05  # friction on the light foot (hip armature) stops it within 0.1 ms
    integrator = HybridIntegrator(plant)
    records, t = [], 0.0
    while t < 0.05 and not any(r.name == "stick" for r in records):
        integrator.advance(state, u, t, t + 0.002, records)
        t += 0.002
    stick = [r for r in records if r.name == "stick"]
    assert stick and records[0].name == "stick", [r.name for r in records]
    assert abs(stick[0].t - t_stick) < 1e-6, stick[0].t - t_stick
    assert stick[0].info["slip_speed"] < 1e-6
    # Friction stopped the foot where the reference stopped it, and the foot is held there now.
    y = sol.y_events[0][0]
    held = plant.true_state(state)
    np.testing.assert_allclose(state.frame.anchor[:2], ref.foot(y)[:2], atol=1e-6)
    assert np.linalg.norm(held.foot_velocity) < 1e-6 and state.mode in (ContactMode.RIGID_STICK, ContactMode.RIGID_SLIP)


# --------------------------------------------------------------------------- #
# Zeno guard on the SRB plant's own event chain
# --------------------------------------------------------------------------- #


def test_zeno_guard_on_the_srb_plant_bouncing_like_a_ball(params):
    """The rigid-legged SRB robot bouncing on an undamped floor: a burst of touchdown / liftoff events.

    With the burst threshold lowered to 5 events in 0.5 s the guard must
    report the burst, suppress the most frequent event for the rest of the
    input segment (the robot stays in its mode) and keep advancing; events
    resume in the next segment.
    """
    leg = dataclasses.replace(params.robot.leg, motor_armature=1e9)
    rigid = dataclasses.replace(params, robot=dataclasses.replace(params.robot, leg=leg))
    law = ContactLaw("compliant", mu=0.8, stiffness=2e4, damping=0.0, exponent=1.0)
    plant = SRBPlant(rigid, _flat(law))
    state = plant.reset(InitialCondition(p=np.array([0.0, 0.0, rigid.robot.l0 + 0.01]), v=np.zeros(3), R=np.eye(3),
                                         omega=np.zeros(3), q=plant.leg.ik([0.0, 0.0, -rigid.robot.l0]), qd=np.zeros(3),
                                         thrust=np.zeros(3)))  # fmt: skip
    integrator = HybridIntegrator(plant, IntegratorSettings(zeno_window=0.5, zeno_max_events=5))
    records, t, segment = [], 0.0, 0.02
    while t < 1.0 - 1e-12:
        integrator.advance(state, plant.zero_input, t, t + segment, records)
        t += segment
    assert t == pytest.approx(1.0)
    zeno = [r for r in records if r.name == "zeno"]
    assert zeno and zeno[0].info["kind"] == "burst", [r.name for r in records]
    first = zeno[0]
    suppressed = first.info["event"]
    assert suppressed in ("touchdown", "liftoff") and first.info["count"] >= 3
    # Suppressed until the end of the segment it was detected in, not longer.
    segment_end = (math.floor(first.t / segment + 1e-9) + 1) * segment
    later = [r for r in records if r.t > first.t and r.name == suppressed]
    assert later and later[0].t >= segment_end - 1e-9
    # Before the guard acted the bounces were the mass-on-spring ones: the contact lasts
    # (pi + 2 asin(d_eq / A)) / w for the 1 cm drop.
    m, g = rigid.robot.mass, rigid.robot.gravity
    w, d_eq, v0 = math.sqrt(2e4 / m), m * g / 2e4, math.sqrt(2 * g * 0.01)
    contact = (math.pi + 2 * math.asin(d_eq / math.hypot(d_eq, v0 / w))) / w
    td = [r.t for r in records if r.name == "touchdown"]
    lo = [r.t for r in records if r.name == "liftoff"]
    assert lo[0] - td[0] == pytest.approx(contact, abs=1e-8)
