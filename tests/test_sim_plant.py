"""SRB plant physics: energy conservation, a slow independent reference (scipy), actuators, disturbances."""

from __future__ import annotations

import dataclasses

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hopopt.models import so3
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.sim import ContactLaw, ContactMode, ControllerOff, Terrain, simulate
from hopopt.sim.actuators import Actuators, thrust_lag_exact
from hopopt.sim.contact import ContactFrame
from hopopt.sim.plant import SLIP_REGULARIZATION, SPIN_REGULARIZATION, InitialCondition, SRBPlant


def _flat(law):
    return Terrain.flat(law).realize(np.random.default_rng(0))


def _initial(params, leg, z=0.6, v=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), qd=(0.0, 0.0, 0.0)):
    return InitialCondition(
        p=np.array([0.0, 0.0, z]), v=np.array(v), R=np.asarray(so3.rpy_to_R(np.array(rpy))), omega=np.array(omega),
        q=leg.ik([0.0, 0.0, -0.464]), qd=np.array(qd), thrust=np.zeros(3),
    )  # fmt: skip


# --------------------------------------------------------------------------- #
# Energy: 5 s of bouncing on an undamped compliant floor, controller off
# --------------------------------------------------------------------------- #


def test_energy_conserved_bouncing_on_undamped_floor(params, tmp_path):
    """Controller off (zero torques and thrusts), frictionless undamped Hunt-Crossley floor, a passive joint spring.

    The leg is massless with armature; the spring (a stand-in for a motor
    holding position, continuous in time so that it is conservative) keeps
    it from folding. The robot starts tilted and spinning, so the trunk's 3D
    rotation, the legs' armature and the contact all exchange energy.
    """
    leg = Leg3RSR(params)
    q0 = leg.ik([0.0, 0.0, -params.robot.l0])
    path = tmp_path / "bounce.toml"
    path.write_text(
        'duration_s = 5.0\nsensing = "ideal"\n[initial]\napex_height_m = 0.6\nrpy_deg = [3.0, -2.0, 0.0]\n'
        "omega_radps = [0.2, -0.3, 0.1]\n[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n"
        '[[terrain]]\nname = "frictionless"\nlaw = "compliant"\nmu = 1e-12\nstiffness_Npm = 20000.0\n'
        "damping_Nspm = 0.0\nexponent = 1.0\n"
    )
    # The passive robot tips over (an inverted pendulum); only the foot touches the
    # ground in this model, so the bouncing goes on: do not stop at the "fall".
    result = simulate(
        params, str(path), ControllerOff(), progress=False, stop_on_fall=False,
        plant_options={"joint_spring": (100.0, q0), "step_scale": 0.1},
    )  # fmt: skip
    log = result.log
    m, g, I, J_m = params.robot.mass, params.robot.gravity, params.robot.inertia, params.robot.leg.motor_armature
    v, omega, qd, q = log["v"], log["omega"], log["qd"], log["q"]
    penetration = np.where(log["contact_mode"] != 0, np.maximum(0.0, -log["foot_clearance"]), 0.0)
    energy = (
        0.5 * m * np.sum(v * v, axis=1) + 0.5 * np.einsum("ni,ij,nj->n", omega, I, omega)
        + 0.5 * J_m * np.sum(qd * qd, axis=1) + m * g * log["p_z"]
        + 0.5 * 100.0 * np.sum((q - q0) ** 2, axis=1) + 20000.0 * penetration**2 / 2
    )  # fmt: skip
    touchdowns = log.events_named("touchdown")
    assert len(touchdowns) >= 10
    assert log["t"][-1] == pytest.approx(5.0 - 0.002)
    relative = np.max(np.abs(energy - energy[0])) / energy[0]
    assert relative < 1e-6, relative


# --------------------------------------------------------------------------- #
# Independent slow reference: the same model in plain numpy, scipy solve_ivp
# --------------------------------------------------------------------------- #


class _Reference:
    """The SRB plant equations written out directly (numpy, paper's eq:srb_wrench/trans/rot, KKT contact)."""

    def __init__(self, params, u, mode, frame=None, law=None, joint_spring=(0.0, np.zeros(3)), s_ref=None):
        r = params.robot
        self.leg = Leg3RSR(params)
        self.m, self.g, self.I, self.J_m = r.mass, r.gravity, np.array(r.inertia), r.leg.motor_armature
        self.rotors = np.array(r.rotors.positions)
        self.spins = np.array(r.rotors.spin_directions)
        self.kappa = r.rotors.drag_torque_ratio
        self.rho_spin = r.leg.foot_spin_radius
        self.tau_t = r.rotors.time_constant
        self.u, self.mode, self.frame, self.law = u, mode, frame, law
        self.k_spring, self.q_rest = joint_spring
        self.s_ref = None if s_ref is None else np.asarray(s_ref, dtype=float)

    def foot(self, y):
        """Foot position (W): p + R p_foot(q)."""
        return y[0:3] + y[6:15].reshape(3, 3) @ self.leg.fk(y[18:21])

    def foot_velocity(self, y):
        """Foot velocity (W): v + R (omega x p_foot + dp_foot/dq qd), the Jacobian by central differences of FK."""
        R, w, q, qd = y[6:15].reshape(3, 3), y[15:18], y[18:21], y[21:24]
        eps = 1e-6
        J = np.column_stack([(self.leg.fk(q + eps * e) - self.leg.fk(q - eps * e)) / (2 * eps) for e in np.eye(3)])
        return y[3:6] + R @ (np.cross(w, self.leg.fk(q)) + J @ qd)

    def _slip_direction(self, u_t):
        """Unit slip direction; with s_ref given, regularized as the plant documents ((u_t + eps s_ref) / |.|)."""
        if self.s_ref is not None:
            u_t = u_t + SLIP_REGULARIZATION * self.s_ref
        return u_t / np.linalg.norm(u_t)

    def contact_force(self, y):
        p, v, R, w, q, qd, thrust = y[0:3], y[3:6], y[6:15].reshape(3, 3), y[15:18], y[18:21], y[21:24], y[24:27]
        tau, t_cmd, F_ext, tau_ext = self.u[0:3], self.u[3:6], self.u[6:9], self.u[9:12]
        leg = self.leg
        p_f, J = leg.fk(q), leg.jacobian(q)
        eps = 1e-6
        Jd_qd = (leg.jacobian(q + eps * qd) - leg.jacobian(q - eps * qd)) / (2 * eps) @ qd
        d_t = R[:, 2]
        F_rot = d_t * thrust.sum()
        tau_rot = sum(np.cross(R @ self.rotors[i], d_t) * thrust[i] for i in range(3)) - self.kappa * (self.spins @ thrust) * d_t
        M = np.zeros((9, 9))
        M[0:3, 0:3] = self.m * np.eye(3)
        M[3:6, 3:6] = self.I
        M[6:9, 6:9] = self.J_m * np.eye(3)
        h0 = np.concatenate([
            F_rot + F_ext + self.m * np.array([0.0, 0.0, -self.g]),
            R.T @ (tau_rot + tau_ext) - np.cross(w, self.I @ w),
            tau - self.k_spring * (q - self.q_rest),
        ])  # fmt: skip
        Jc = np.hstack([np.eye(3), -R @ so3.hat_np(p_f), R @ J])
        c = R @ (np.cross(w, np.cross(w, p_f)) + 2 * np.cross(w, J @ qd) + Jd_qd)
        G = Jc.T.copy()
        if self.mode is not ContactMode.FLIGHT:
            n = self.frame.normal
            spin = self.rho_spin * self.law.mu * math.tanh(n @ (R @ w) / SPIN_REGULARIZATION)
            G[3:6] += R.T @ (-spin * np.outer(n, n))  # torsional friction, linear in f through f_n
        Minv = np.linalg.inv(M)
        a0 = Jc @ Minv @ h0 + c
        W = Jc @ Minv @ G
        foot, u_foot = p + R @ p_f, Jc @ np.concatenate([v, w, qd])
        if self.mode is ContactMode.FLIGHT:
            f = np.zeros(3)
        elif self.mode is ContactMode.RIGID_STICK:
            e = foot - self.frame.anchor
            f = np.linalg.solve(W, -200.0 * u_foot - 1e4 * e - a0)  # the plant's Baumgarte rate, 100 rad/s
        elif self.mode is ContactMode.RIGID_SLIP:
            # Normal constraint with the same Baumgarte law, f = f_n (n - mu s): solve n . a_foot for f_n.
            n = self.frame.normal
            e = foot - self.frame.anchor
            u_t = u_foot - (u_foot @ n) * n
            d = n - self.law.mu * self._slip_direction(u_t)
            f_n = (-200.0 * (n @ u_foot) - 1e4 * (n @ e) - n @ a0) / (n @ W @ d)
            f = f_n * d
        elif self.mode is ContactMode.COMPLIANT_STICK:
            # Hunt-Crossley normal force, tangential constraint (Baumgarte) for the two tangential components.
            n, T = self.frame.normal, self.frame.tangents.T
            e = foot - self.frame.anchor
            d = -(n @ e)
            d_dot = -n @ u_foot
            f_n = max(0.0, self.law.stiffness * max(d, 0.0) + self.law.damping * max(d, 0.0) * d_dot)
            rhs = -200.0 * (T.T @ u_foot) - 1e4 * (T.T @ e) - T.T @ (a0 + W @ (f_n * n))
            f = f_n * n + T @ np.linalg.solve(T.T @ W @ T, rhs)
        elif self.mode is ContactMode.COMPLIANT_SLIP:
            n = self.frame.normal
            d = n @ (self.frame.anchor - foot)
            d_dot = -n @ u_foot
            f_n = max(0.0, self.law.stiffness * max(d, 0.0) + self.law.damping * max(d, 0.0) * d_dot)
            u_t = u_foot - (u_foot @ n) * n
            f = f_n * (n - self.law.mu * u_t / np.linalg.norm(u_t))
        else:
            raise NotImplementedError(self.mode)
        return f, Minv @ (h0 + G @ f)

    def rhs(self, _t, y):
        R, w, qd, thrust = y[6:15].reshape(3, 3), y[15:18], y[21:24], y[24:27]
        _, nu_dot = self.contact_force(y)
        return np.concatenate([
            y[3:6], nu_dot[0:3], (R @ so3.hat_np(w)).ravel(), nu_dot[3:6], qd, nu_dot[6:9],
            (self.u[3:6] - thrust) / self.tau_t,
        ])  # fmt: skip


def _run_plant(plant, state, u, duration, h):
    for _ in range(int(round(duration / h))):
        out = plant.step(state, u, h)
        plant.accept(state, out)
    return state.x.copy()


def _reference(params, x0, u, mode, duration, frame=None, law=None, joint_spring=(0.0, np.zeros(3)), s_ref=None):
    ref = _Reference(params, u, mode, frame, law, joint_spring, s_ref)
    sol = solve_ivp(ref.rhs, (0.0, duration), x0, method="DOP853", rtol=1e-11, atol=1e-12)
    return sol.y[:, -1], ref


def test_flight_matches_independent_reference(params):
    """Flight with hip torques, rotor lag and drag, an external wrench: fast path vs scipy DOP853."""
    plant = SRBPlant(params, _flat(ContactLaw("rigid", mu=0.8)))
    state = plant.reset(_initial(params, plant.leg, z=2.0, v=(0.3, -0.2, 1.0), rpy=(0.1, -0.05, 0.3), omega=(0.5, -0.8, 1.2), qd=(1.0, -2.0, 0.5)))
    x0 = state.x.copy()
    x0[24:27] = [1.0, 2.0, 3.0]
    state.x[24:27] = x0[24:27]
    u = plant.pack_input(np.array([0.02, -0.01, 0.015]), np.array([4.0, 1.0, 6.0]), F_ext=np.array([1.0, -2.0, 0.5]), tau_ext=np.array([0.1, 0.0, -0.05]))
    x_ref, _ = _reference(params, x0, u, ContactMode.FLIGHT, 0.2)
    x_fast = _run_plant(plant, state, u, 0.2, 1e-3)
    assert np.max(np.abs(x_fast - x_ref)) < 1e-8
    R = x_fast[6:15].reshape(3, 3)
    assert np.max(np.abs(R.T @ R - np.eye(3))) < 1e-14  # RKMK4 stays on SO(3)


def _stance_state(plant, params, law, mode, v, omega):
    state = plant.reset(_initial(params, plant.leg, z=0.7, rpy=(0.05, -0.04, 0.2), omega=omega, v=v))
    foot = plant.true_state(state).foot
    # Put the contact where the foot is: an anchor at the foot, the floor plane through it.
    state.mode = mode
    state.frame = ContactFrame.at(foot + (np.array([0.0, 0.0, 0.002]) if not law.rigid else 0.0), np.array([0.0, 0.0, 1.0]), 0)
    return state


def test_rigid_stick_matches_reference(params):
    """Rigid stick: the Delassus/KKT contact force of the fast path vs an explicit numpy KKT, integrated by scipy."""
    law = ContactLaw("rigid", mu=0.8)
    plant = SRBPlant(params, _flat(law))
    state = _stance_state(plant, params, law, ContactMode.RIGID_STICK, v=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0))
    # A foot at rest on its anchor (consistent initial condition): zero foot velocity.
    W_state = plant.true_state(state)
    assert np.linalg.norm(W_state.foot_velocity) < 1e-12
    u = plant.pack_input(np.array([6.0, 5.0, 7.0]), np.array([2.0, 2.0, 2.0]))
    x0 = state.x.copy()
    x_ref, ref = _reference(params, x0, u, ContactMode.RIGID_STICK, 0.03, frame=state.frame, law=law)
    f_ref, _ = ref.contact_force(x0)
    f_fast = plant.step(state, u, 0.0).aux[0:3]
    assert f_fast == pytest.approx(f_ref, rel=1e-9, abs=1e-8)
    x_fast = _run_plant(plant, state, u, 0.03, 5e-4)
    assert np.max(np.abs(x_fast - x_ref)) < 1e-7


@pytest.mark.parametrize("rho", [0.0, 0.005, 0.012])
def test_foot_spin_friction_decelerates_yaw_by_mu_rho_f_n(params, rho):
    """A level trunk spinning on a stuck foot right below the CoM: I_zz d(omega_z)/dt = -mu rho_s f_n.

    The foot is on the CoM's vertical, so the contact force has no moment
    about it; rotors are off; omega = (0, 0, 2) rad/s is far into the
    saturated part of the regularized Coulomb law (tanh(40) = 1 - 4e-35).
    """
    leg = dataclasses.replace(params.robot.leg, foot_spin_radius=rho)
    p = dataclasses.replace(params, robot=dataclasses.replace(params.robot, leg=leg))
    law = ContactLaw("rigid", mu=0.8)
    plant = SRBPlant(p, _flat(law))
    state = plant.reset(_initial(p, plant.leg, z=0.7, omega=(0.0, 0.0, 2.0)))
    foot = plant.true_state(state).foot  # in flight, before the mode changes
    state.mode = ContactMode.RIGID_STICK
    state.frame = ContactFrame.at(foot, np.array([0.0, 0.0, 1.0]), 0)
    u = plant.pack_input(np.array([6.0, 6.0, 6.0]), np.zeros(3))
    f_n = float(plant.step(state, u, 0.0).aux[2])
    assert f_n > 50.0
    h = 1e-6
    omega_z0 = float(state.x[17])
    omega_z1 = float(_run_plant(plant, state, u, h, h)[17])
    expected = -law.mu * rho * f_n / p.robot.inertia[2, 2]
    assert (omega_z1 - omega_z0) / h == pytest.approx(expected, rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("step_scale, tolerance", [(1.0, 1e-5), (0.25, 1e-7)])
def test_compliant_slip_matches_reference(params, step_scale, tolerance):
    """Compliant slip with Hunt-Crossley damping and friction, while the foot keeps sliding.

    The default sub-step resolves the foot's contact oscillation with omega h
    = 0.25; the error (in the joint rates, the stiffest coordinates) is 4e-6
    rad/s there and falls with the fourth power of the step.
    """
    law = ContactLaw("compliant", mu=0.05, stiffness=2e4, damping=5e3, exponent=1.0)
    plant = SRBPlant(params, _flat(law), step_scale=step_scale)
    state = _stance_state(plant, params, law, ContactMode.COMPLIANT_SLIP, v=(0.4, 0.2, -0.5), omega=(0.3, 0.1, 0.4))
    u_foot = plant.true_state(state).foot_velocity
    state.s_ref = np.array([u_foot[0], u_foot[1], 0.0]) / np.linalg.norm(u_foot[0:2])
    u = plant.pack_input(np.array([3.0, 2.0, 4.0]), np.zeros(3))
    x0 = state.x.copy()
    duration = 0.004
    x_ref, ref = _reference(params, x0, u, ContactMode.COMPLIANT_SLIP, duration, frame=state.frame, law=law)
    h = plant.max_step(state)
    x_fast = _run_plant(plant, state, u, duration, duration / math.ceil(duration / h))
    assert np.linalg.norm(plant.true_state(state).foot_velocity[0:2]) > 0.05  # still sliding: the comparison is smooth
    assert plant.step(state, u, 0.0).aux[2] > 10.0  # and loaded
    assert np.max(np.abs(x_fast - x_ref)) < tolerance


@pytest.mark.parametrize("h, tolerance", [(5e-4, 1e-5), (1.25e-4, 1e-7)])
def test_rigid_slip_matches_reference(params, h, tolerance):
    """Rigid slip: normal constraint (Baumgarte) and Coulomb friction -mu f_n s, fast path vs the numpy reference.

    The foot starts on its anchor with no normal velocity (a consistent state:
    the plant's end-of-step projection onto the contact then changes nothing
    the reference would not do) and slides at about 0.45 m/s, so the
    direction is smooth over the 5 ms compared. At the plant's 0.5 ms sub-step
    the error (joint rates) is 3e-6 rad/s; it falls with the fourth power of the step.
    """
    law = ContactLaw("rigid", mu=0.3)
    plant = SRBPlant(params, _flat(law))
    state = _stance_state(plant, params, law, ContactMode.RIGID_SLIP, v=(0.4, 0.2, 0.0), omega=(0.3, 0.1, 0.4))
    # Hip torques that hold f = 40 N (n - mu s) statically (J_m qdd ~ 0): the leg stays near its pose.
    R0, n0 = state.x[6:15].reshape(3, 3), state.frame.normal
    u_t0 = _Reference(params, np.zeros(18), ContactMode.RIGID_SLIP, state.frame, law).foot_velocity(state.x)
    s0 = (u_t0 - (u_t0 @ n0) * n0) / np.linalg.norm(u_t0 - (u_t0 @ n0) * n0)
    tau = -plant.leg.jacobian(state.x[18:21]).T @ R0.T @ (40.0 * (n0 - law.mu * s0))
    u = plant.pack_input(tau, np.array([1.0, 2.0, 0.5]))
    # The state's own foot velocity (the reference's kinematics: the plant's step at h = 0 would
    # report it after its projection onto the contact): remove its normal part through v.
    ref = _Reference(params, u, ContactMode.RIGID_SLIP, state.frame, law)
    u_foot = ref.foot_velocity(state.x)
    state.x[3:6] -= (u_foot @ state.frame.normal) * state.frame.normal
    u_foot = ref.foot_velocity(state.x)
    assert abs(u_foot @ state.frame.normal) < 1e-9
    np.testing.assert_allclose(plant.true_state(state).foot_velocity, u_foot, atol=1e-9)  # consistent: no projection
    state.s_ref = np.array([u_foot[0], u_foot[1], 0.0]) / np.linalg.norm(u_foot[0:2])
    x0 = state.x.copy()
    x_ref, ref = _reference(params, x0, u, ContactMode.RIGID_SLIP, 0.005, frame=state.frame, law=law, s_ref=state.s_ref)
    f_ref, _ = ref.contact_force(x0)
    f_fast = plant.step(state, u, 0.0).aux[0:3]
    assert f_fast == pytest.approx(f_ref, rel=1e-9, abs=1e-8)
    assert f_ref[2] > 10.0 and np.linalg.norm(f_ref[:2]) == pytest.approx(law.mu * f_ref[2], rel=1e-6)  # on the cone
    x_fast = _run_plant(plant, state, u, 0.005, h)
    assert np.linalg.norm(plant.true_state(state).foot_velocity[0:2]) > 0.1  # still sliding
    assert np.max(np.abs(x_fast - x_ref)) < tolerance


def test_compliant_stick_matches_reference(params):
    """Compliant stick: Hunt-Crossley normal force, tangential constraint, fast path vs the reference."""
    law = ContactLaw("compliant", mu=0.9, stiffness=2e4, damping=5e3, exponent=1.0)
    plant = SRBPlant(params, _flat(law), step_scale=0.25)
    state = _stance_state(plant, params, law, ContactMode.COMPLIANT_STICK, v=(0.0, 0.0, -0.5), omega=(0.2, -0.1, 0.0))
    u = plant.pack_input(np.array([3.0, 2.0, 4.0]), np.array([1.0, 1.0, 1.0]))
    x0 = state.x.copy()
    duration = 0.004
    x_ref, ref = _reference(params, x0, u, ContactMode.COMPLIANT_STICK, duration, frame=state.frame, law=law)
    f_ref, _ = ref.contact_force(x0)
    f_fast = plant.step(state, u, 0.0).aux[0:3]
    assert f_fast == pytest.approx(f_ref, rel=1e-9, abs=1e-8)
    h = plant.max_step(state)
    x_fast = _run_plant(plant, state, u, duration, duration / math.ceil(duration / h))
    f_end = plant.step(state, u, 0.0).aux[0:3]
    assert f_end[2] > 10.0 and np.linalg.norm(f_end[:2]) < law.mu * f_end[2]  # loaded, inside the cone: still stuck
    assert np.max(np.abs(x_fast - x_ref)) < 1e-7


# --------------------------------------------------------------------------- #
# Actuators and disturbances
# --------------------------------------------------------------------------- #


def test_actuator_limits(params):
    act = Actuators(params)
    out = act.apply([25.0, -30.0, 5.0], [12.0, -1.0, 4.0])
    assert out.tau_m == pytest.approx([20.0, -20.0, 5.0]) and out.torque_saturated
    assert out.thrust_cmd == pytest.approx([10.0, 0.0, 4.0]) and out.thrust_clipped
    off = Actuators(params, propellers_enabled=False).apply([0.0, 0.0, 0.0], [5.0, 5.0, 5.0])
    assert off.thrust_cmd == pytest.approx([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        act.apply([np.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="shape|\\(3,\\)"):
        act.apply([0.0, 0.0], [0.0, 0.0, 0.0])


class _ConstantController:
    """Constant actuation (test-only), rate 500 Hz."""

    rate_hz = 500.0

    def __init__(self, tau, thrusts):
        self.tau, self.thrusts = np.array(tau, float), np.array(thrusts, float)

    def reset(self, estimate):
        pass

    def step(self, t, estimate, command):
        from hopopt.interface import Actuation

        return Actuation(tau_m=self.tau.copy(), thrusts=self.thrusts.copy(), diagnostics={"phase": 0})


def _high_flight(tmp_path, extra="", duration=0.3):
    path = tmp_path / "flight.toml"
    path.write_text(
        f'duration_s = {duration}\nsensing = "ideal"\n[initial]\napex_height_m = 3.0\n'
        '[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8\n'
        + extra
    )
    return str(path)


def test_thrust_lag_and_yaw_drift(params, tmp_path):
    """Rotor lag is first order toward the clipped command; the unbalanced spins torque the trunk in yaw."""
    result = simulate(params, _high_flight(tmp_path), _ConstantController([0, 0, 0], [3.0, 3.0, 3.0]), progress=False)
    log = result.log
    tau = params.robot.rotors.time_constant
    for k in (1, 10, 100):
        # RK4 with 1 ms sub-steps against the exact exponential: global error ~ (h / tau)^4 / 120 t_max, 1e-8 N.
        assert log["thrust"][k] == pytest.approx(thrust_lag_exact(np.zeros(3), [3.0] * 3, tau, log["t"][k]), abs=5e-8)
    # Yaw: I_zz omega_z_dot = -kappa (s . t) (level trunk, equal thrusts give no roll/pitch moment).
    t = log["t"]
    s = np.array(params.robot.rotors.spin_directions)
    kappa = params.robot.rotors.drag_torque_ratio
    thrust_integral = 3.0 * (t - tau * (1 - np.exp(-t / tau)))  # integral of one rotor's lagged thrust
    expected = -kappa * s.sum() * thrust_integral / params.robot.inertia[2, 2]
    assert log["omega"][:, 2] == pytest.approx(expected, abs=1e-8)
    assert abs(log["roll"]).max() < 1e-12 and abs(log["pitch"]).max() < 1e-12
    # Clipping: a command above t_max acts as t_max.
    clipped = simulate(params, _high_flight(tmp_path, duration=0.05), _ConstantController([0, 0, 0], [15.0, 15.0, 15.0]), progress=False)
    assert clipped.log["thrust"][-1] == pytest.approx(thrust_lag_exact(np.zeros(3), [10.0] * 3, tau, clipped.log["t"][-1]), abs=1e-7)
    # --no-propellers: zero thrust whatever the controller asks.
    off = simulate(params, _high_flight(tmp_path, duration=0.05), _ConstantController([0, 0, 0], [3.0, 3.0, 3.0]), progress=False, propellers_enabled=False)
    assert np.all(off.log["thrust"] == 0.0)


def test_push_impulse_on_a_rotor_arm(params, tmp_path):
    """A push on rotor 1 in flight: linear impulse F d / m, angular impulse (R r_1 x F) d through I."""
    extra = '[[push]]\nstart_s = 0.0503\nduration_s = 0.0371\nforce_N = [0.0, 0.0, -20.0]\npoint = "rotor_1"\n'
    result = simulate(params, _high_flight(tmp_path, extra, duration=0.2), ControllerOff(), progress=False)
    log = result.log
    m, g = params.robot.mass, params.robot.gravity
    t_end = log["t"][-1]
    dv = log["v"][-1] - np.array([0.0, 0.0, -g * t_end])
    assert dv == pytest.approx([0.0, 0.0, -20.0 * 0.0371 / m], abs=1e-9)
    # Angular: the body-fixed point turns during the push, so integrate the trunk's free rotation
    # under the torque (R r_1) x F over the push window (scipy) and compare.
    r1 = np.array(params.robot.rotors.positions[0])
    I = np.array(params.robot.inertia)
    F = np.array([0.0, 0.0, -20.0])

    def rotation(_t, y):
        R, w = y[:9].reshape(3, 3), y[9:]
        return np.concatenate([(R @ so3.hat_np(w)).ravel(), np.linalg.solve(I, np.cross(r1, R.T @ F) - np.cross(w, I @ w))])

    sol = solve_ivp(rotation, (0.0, 0.0371), np.concatenate([np.eye(3).ravel(), np.zeros(3)]), rtol=1e-12, atol=1e-13)
    assert log["omega"][-1] == pytest.approx(sol.y[9:, -1], abs=1e-7)
    # Pushes split the control intervals: the start is exact (no omega before it).
    k0 = int(0.05 / 0.002)
    assert np.all(log["omega"][: k0 + 1] == 0.0)


def test_wind_drag(params, tmp_path):
    """Steady wind on a still trunk: quadratic drag 1/2 rho C_d A |w - v| (w - v) at the CoM."""
    extra = "[wind]\nmean_mps = [4.0, 0.0, 0.0]\ngust_std_mps = 0.0\ndrag_area_m2 = 0.05\n"
    result = simulate(params, _high_flight(tmp_path, extra, duration=0.01), ControllerOff(), progress=False)
    assert result.log["F_wind"][0] == pytest.approx([0.5 * 1.2 * 0.05 * 16.0, 0.0, 0.0])


def test_contact_mode_without_a_frame_is_an_error(params):
    """A contact mode needs the frame latched at touchdown; without one the plant refuses instead of using a zero normal."""
    plant = SRBPlant(params, _flat(ContactLaw("rigid", mu=0.8)))
    state = plant.reset(_initial(params, plant.leg, z=0.7))
    state.mode = ContactMode.RIGID_STICK
    with pytest.raises(ValueError, match="state.frame is None"):
        plant.step(state, plant.zero_input, 0.0)


def test_pack_input_rejects_wrong_shapes(params):
    plant = SRBPlant(params, _flat(ContactLaw("rigid", mu=0.8)))
    u = plant.pack_input(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]), r_point=np.array([7.0, 8.0, 9.0]))
    np.testing.assert_array_equal(u[[0, 1, 2, 3, 4, 5, 15, 16, 17]], np.arange(1.0, 10.0))
    assert not u[6:15].any()
    with pytest.raises(ValueError, match=r"tau_m must have shape \(3,\)"):
        plant.pack_input(1.0, np.zeros(3))
    with pytest.raises(ValueError, match="F_ext"):
        plant.pack_input(np.zeros(3), np.zeros(3), F_ext=np.zeros(2))
