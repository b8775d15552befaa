"""SRB model: `eq:srb_wrench`, `eq:srb_trans`, `eq:srb_rot`, the RKMK4 step on SO(3) and its linearizations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hopopt.models import so3
from hopopt.models.srb import INPUT_NAMES, STATE_NAMES, SRBModel, SRBStepper

E3 = np.array([0.0, 0.0, 1.0])


def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


# Independent SO(3) maps (scipy) for the finite differences.
def exp_ref(w):
    return Rotation.from_rotvec(w).as_matrix()


def log_ref(R):
    return Rotation.from_matrix(R).as_rotvec()


@pytest.fixture(scope="module")
def model(params):
    return SRBModel(params)


@pytest.fixture(scope="module")
def plant(params):
    return SRBModel(params, propeller_drag=True)


# Distinct principal moments (0.030, 0.042, 0.055) kg m^2 on tilted principal axes.
TILTED_INERTIA = so3.exp_np(np.array([0.3, -0.5, 0.2])) @ np.diag([0.030, 0.042, 0.055]) @ so3.exp_np(
    np.array([0.3, -0.5, 0.2])
).T


@pytest.fixture(scope="module")
def tilted(params):
    return SRBModel(params, inertia=TILTED_INERTIA)


def rollout(model, p, v, R, omega, f_c, t, r_c, dt, n_steps, chunk=1000):
    """Apply `srb_step` n_steps times (compiled loop via mapaccum); arrays of the n_steps + 1 states."""
    chunk = min(chunk, n_steps)
    if n_steps % chunk:
        raise ValueError("n_steps must be a multiple of chunk")
    step_n = model.functions["srb_step"].mapaccum("rollout", chunk, 4, {})
    P, V, Rs, W = [np.asarray(p, float)], [np.asarray(v, float)], [np.asarray(R, float)], [np.asarray(omega, float)]
    state = [P[0], V[0], Rs[0], W[0]]
    for _ in range(n_steps // chunk):
        out = step_n(*state, f_c, t, r_c, dt)
        p_k, v_k, w_k = (np.asarray(out[i]).T for i in (0, 1, 3))
        R_k = np.asarray(out[2]).reshape(3, chunk, 3).transpose(1, 0, 2)
        P.append(p_k), V.append(v_k), Rs.append(R_k), W.append(w_k)
        state = [p_k[-1], v_k[-1], R_k[-1], w_k[-1]]
    stack = lambda parts, shape: np.concatenate([np.reshape(parts[0], (1, *shape)), *parts[1:]])  # noqa: E731
    return stack(P, (3,)), stack(V, (3,)), stack(Rs, (3, 3)), stack(W, (3,))


def random_point(rng):
    """A generic state and input: stance-like contact force below the CoM, thrusts in [0, 10] N."""
    return dict(
        p=rng.normal(size=3),
        v=rng.normal(size=3),
        R=so3.exp_np(rng.normal(size=3)),
        omega=2.0 * rng.normal(size=3),
        f_c=np.array([*rng.normal(scale=15.0, size=2), rng.uniform(10.0, 150.0)]),
        t=rng.uniform(0.0, 10.0, 3),
        r_c=np.array([*rng.normal(scale=0.1, size=2), -0.45]),
    )


# --------------------------------------------------------------------------- #
# Wrench map and continuous dynamics
# --------------------------------------------------------------------------- #


def test_wrench_hand_computed(model, params):
    # R = I, f_c = (1, 2, 30) N at r_c = (0, 0, -0.464) m, t = (1, 2, 3) N.
    # Rotor moment: sum_i t_i (r sin a_i, -r cos a_i, 0) with r = 0.22 m, a = 30/150/270 deg:
    #   x = 0.22 (0.5 + 1.0 - 3.0) = -0.33, y = -0.22 (0.866 - 1.732 + 0) = 0.22 sqrt(3)/2.
    # Contact moment: r_c x f_c = (0.464 * 2, -0.464 * 1, 0).
    assert params.robot.rotors.arm_radius == 0.22
    out = model.wrench(np.eye(3), [1.0, 2.0, 30.0], [0.0, 0.0, -0.464], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(out.F_net, [1.0, 2.0, 36.0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(out.tau_net, [0.928 - 0.33, -0.464 + 0.11 * math.sqrt(3), 0.0], rtol=0, atol=1e-14)
    # The plant's map adds the reaction torque -kappa (t1 - t2 + t3) e_3.
    kappa = params.robot.rotors.drag_torque_ratio
    with_drag = model.wrench(np.eye(3), [1.0, 2.0, 30.0], [0.0, 0.0, -0.464], [1.0, 2.0, 3.0], with_drag=True)
    np.testing.assert_allclose(with_drag.tau_net - out.tau_net, [0.0, 0.0, -2.0 * kappa], rtol=0, atol=1e-15)


def test_wrench_rotated_against_cross_products(model, params):
    rng = np.random.default_rng(2)
    for _ in range(10):
        x = random_point(rng)
        d_t = x["R"] @ E3
        out = model.wrench(x["R"], x["f_c"], x["r_c"], x["t"])
        np.testing.assert_allclose(out.F_net, x["f_c"] + x["t"].sum() * d_t, rtol=1e-14, atol=1e-13)
        tau = np.cross(x["r_c"], x["f_c"]) + sum(
            np.cross(x["R"] @ r_i, t_i * d_t) for r_i, t_i in zip(params.robot.rotors.positions, x["t"])
        )
        np.testing.assert_allclose(out.tau_net, tau, rtol=1e-14, atol=1e-13)


@pytest.mark.parametrize("which", ["model", "plant", "tilted"])
def test_newton_euler_momentum_balance(which, request, params):
    # eq:srb_trans: d/dt (m v) = F_net + m g; eq:srb_rot is Euler's equation in B,
    # equivalent to d/dt (R I omega) = tau_net in W (R_dot from the model itself).
    m = request.getfixturevalue(which)
    rng = np.random.default_rng(7)
    for _ in range(10):
        x = random_point(rng)
        d = m.dynamics(**x)
        w = m.wrench(x["R"], x["f_c"], x["r_c"], x["t"], with_drag=m.propeller_drag)
        np.testing.assert_allclose(d.p_dot, x["v"], rtol=0, atol=0)
        np.testing.assert_allclose(m.mass * d.v_dot, w.F_net + m.mass * params.robot.gravity_vector, rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(d.R_dot, x["R"] @ skew(x["omega"]), rtol=0, atol=1e-14)
        L_dot = d.R_dot @ m.inertia @ x["omega"] + x["R"] @ m.inertia @ d.omega_dot
        np.testing.assert_allclose(L_dot, w.tau_net, rtol=1e-12, atol=1e-12)


def test_hover_is_an_equilibrium(model, params):
    # Equal thrusts summing to m g with R = I balance gravity and give no moment.
    t = np.full(3, params.robot.weight / 3)
    d = model.dynamics(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), t, np.zeros(3))
    np.testing.assert_allclose(d.v_dot, np.zeros(3), atol=1e-14)
    np.testing.assert_allclose(d.omega_dot, np.zeros(3), atol=1e-13)


def test_plant_drag_gives_yaw_acceleration(plant, params):
    # Same hover with drag: omega_dot_z = -kappa (s . t) / I_zz, s = (1, -1, 1).
    t = np.full(3, params.robot.weight / 3)
    d = plant.dynamics(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), t, np.zeros(3))
    kappa, I_zz = params.robot.rotors.drag_torque_ratio, params.robot.inertia[2, 2]
    np.testing.assert_allclose(d.omega_dot, [0.0, 0.0, -kappa * t[0] / I_zz], rtol=1e-14, atol=1e-12)


def test_external_wrench_equals_contact_force(model):
    # A contact force f_c at r_c is the same as F_ext = f_c, tau_ext = r_c x f_c.
    rng = np.random.default_rng(4)
    x = random_point(rng)
    f_c, r_c = x.pop("f_c"), x.pop("r_c")
    zero = np.zeros(3)
    a = model.step(**x, f_c=f_c, r_c=r_c, dt=0.01)
    b = model.step(**x, f_c=zero, r_c=zero, dt=0.01, F_ext=f_c, tau_ext=np.cross(r_c, f_c))
    for name in ("p", "v", "R", "omega"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-14, atol=1e-14)
    d = model.dynamics(**x, f_c=zero, r_c=zero, F_ext=f_c)
    d0 = model.dynamics(**x, f_c=zero, r_c=zero)
    np.testing.assert_allclose(model.mass * (d.v_dot - d0.v_dot), f_c, rtol=1e-13)


def test_inertia_override_equals_params_replace(params, tilted):
    robot = dataclasses.replace(params.robot, inertia=TILTED_INERTIA)
    other = SRBModel(dataclasses.replace(params, robot=robot))
    x = random_point(np.random.default_rng(9))
    np.testing.assert_array_equal(other.dynamics(**x).omega_dot, tilted.dynamics(**x).omega_dot)


# --------------------------------------------------------------------------- #
# Discrete step
# --------------------------------------------------------------------------- #


def test_free_fall_is_exact(model, params):
    # No contact, no thrust: p(T) = p0 + v0 T + g T^2 / 2 whatever the body spins
    # (RK4 is exact on this quadratic).
    p0, v0 = np.array([0.1, -0.2, 1.0]), np.array([0.5, 0.3, 2.0])
    P, V, Rs, _ = rollout(
        model, p0, v0, so3.exp_np(np.array([0.2, 0.1, -0.3])), [3.0, -2.0, 5.0], np.zeros(3), np.zeros(3), np.zeros(3), 0.002, 500
    )
    T = np.arange(501) * 0.002
    g = params.robot.gravity_vector
    np.testing.assert_allclose(P, p0 + np.outer(T, v0) + 0.5 * np.outer(T**2, g), rtol=0, atol=1e-12)
    np.testing.assert_allclose(V, v0 + np.outer(T, g), rtol=0, atol=1e-12)


@pytest.mark.parametrize("which", ["model", "tilted"])
def test_torque_free_rotation_conserves_energy_and_momentum(which, request):
    # 10 s at dt = 1e-4 (10^5 steps): R stays orthonormal, kinetic energy and the
    # world angular momentum R I omega are conserved.
    m = request.getfixturevalue(which)
    omega0 = np.array([2.0, -1.0, 3.0])
    R0 = so3.exp_np(np.array([0.4, -0.3, 1.2]))
    zero = np.zeros(3)
    _, V, Rs, W = rollout(m, zero, zero, R0, omega0, zero, zero, zero, 1e-4, 100_000)
    I = m.inertia
    energy = 0.5 * np.einsum("ki,ij,kj->k", W, I, W)
    momentum = np.einsum("kab,bc,kc->ka", Rs, I, W)
    # Not trivially constant: the body really tumbles.
    assert np.ptp(W, axis=0).max() > 0.5
    orthonormality = np.abs(np.einsum("kba,kbc->kac", Rs, Rs) - np.eye(3)).max()
    assert orthonormality < 1e-12
    assert np.abs(np.linalg.det(Rs[-1]) - 1) < 1e-12
    assert np.abs(energy / energy[0] - 1).max() < 1e-9
    assert np.linalg.norm(momentum - momentum[0], axis=1).max() < 1e-9 * np.linalg.norm(momentum[0])


def test_axisymmetric_torque_free_against_analytic(model, params):
    # Default inertia diag(I1, I1, I3): omega precesses about e_3 in B at
    # Omega = (I3 - I1) / I1 omega_z, and R(t) = exp(t hat(L) / I1) R0 exp(c t hat(e_3))
    # with L = R0 I omega0 and c = (1 / I3 - 1 / I1) I3 omega_z.
    I1, I3 = params.robot.inertia[0, 0], params.robot.inertia[2, 2]
    assert params.robot.inertia[1, 1] == I1 and I1 != I3
    omega0, R0 = np.array([1.5, -0.7, 4.0]), so3.exp_np(np.array([0.3, 0.8, -0.2]))
    zero = np.zeros(3)
    n, dt = 20_000, 5e-4
    _, _, Rs, W = rollout(model, zero, zero, R0, omega0, zero, zero, zero, dt, n)
    T = n * dt
    Omega = (I3 - I1) / I1 * omega0[2]
    c, s = math.cos(Omega * T), math.sin(Omega * T)
    omega_T = np.array([c * omega0[0] - s * omega0[1], s * omega0[0] + c * omega0[1], omega0[2]])
    np.testing.assert_allclose(W[-1], omega_T, rtol=0, atol=1e-9)
    L = R0 @ params.robot.inertia @ omega0
    R_T = exp_ref(T * L / I1) @ R0 @ exp_ref((1 / I3 - 1 / I1) * I3 * omega0[2] * T * E3)
    np.testing.assert_allclose(Rs[-1], R_T, rtol=0, atol=1e-9)


def test_step_is_fourth_order(plant):
    # Driven tumbling with contact and thrust: global error ~ dt^4, i.e. it falls
    # by about 16 each time dt halves, for the rotation and for everything else.
    x = random_point(np.random.default_rng(21))
    x["omega"] = np.array([4.0, -3.0, 5.0])
    T = 0.2

    def final(dt):
        n = round(T / dt)
        P, V, Rs, W = rollout(plant, x["p"], x["v"], x["R"], x["omega"], x["f_c"], x["t"], x["r_c"], dt, n, chunk=n)
        return P[-1], V[-1], Rs[-1], W[-1]

    ref = final(T / 800)
    errors = []
    for n in (25, 50, 100):
        p, v, R, w = final(T / n)
        errors.append([np.linalg.norm(log_ref(ref[2].T @ R)), np.linalg.norm(w - ref[3]), np.linalg.norm(v - ref[1])])
    errors = np.array(errors)
    assert (errors[0] > 1e-8).all()  # far above round-off, so the ratios mean something
    ratios = errors[:-1] / errors[1:]
    assert ((ratios > 12) & (ratios < 20)).all(), ratios


def test_momentum_over_steps_with_contact_force(model, params):
    # Thrust off, f_c held constant at r_c: linear momentum changes by (f_c + m g) T
    # exactly, and the world angular momentum about the CoM by (r_c x f_c) T.
    rng = np.random.default_rng(8)
    x = random_point(rng)
    zero = np.zeros(3)
    n, dt = 1000, 1e-4
    _, V, Rs, W = rollout(model, x["p"], x["v"], x["R"], x["omega"], x["f_c"], zero, x["r_c"], dt, n)
    m, T = model.mass, n * dt
    np.testing.assert_allclose(m * (V[-1] - V[0]), (x["f_c"] + m * params.robot.gravity_vector) * T, rtol=1e-12)
    L = np.einsum("kab,bc,kc->ka", Rs, model.inertia, W)
    dL = np.cross(x["r_c"], x["f_c"]) * T
    assert np.linalg.norm(dL) > 0.5
    np.testing.assert_allclose(L[-1] - L[0], dL, rtol=1e-9, atol=1e-9 * np.linalg.norm(dL))


def test_stepper_matches_step(plant):
    stepper = plant.create_stepper()
    assert isinstance(stepper, SRBStepper)
    rng = np.random.default_rng(13)
    for _ in range(5):
        x = random_point(rng)
        F_ext, tau_ext = rng.normal(size=3), rng.normal(size=3)
        ref = plant.step(**x, dt=0.002, F_ext=F_ext, tau_ext=tau_ext)
        packed = stepper.step(
            stepper.pack_state(x["p"], x["v"], x["R"], x["omega"]),
            stepper.pack_input(x["f_c"], x["t"], x["r_c"], F_ext, tau_ext),
            0.002,
        )
        out = stepper.unpack_state(packed)
        for name in ("p", "v", "R", "omega"):
            np.testing.assert_allclose(getattr(out, name), getattr(ref, name), rtol=1e-15, atol=1e-15)


# --------------------------------------------------------------------------- #
# Linearizations against central finite differences
# --------------------------------------------------------------------------- #


def perturbed(x, dx, du):
    """The SO(3) perturbation of the linearization: R = R_bar exp(dtheta), others additive."""
    return dict(
        p=x["p"] + dx[0:3],
        v=x["v"] + dx[3:6],
        R=x["R"] @ exp_ref(dx[6:9]),
        omega=x["omega"] + dx[9:12],
        f_c=x["f_c"] + du[0:3],
        t=x["t"] + du[3:6],
        r_c=x["r_c"],
    )


def central_differences(g, eps=1e-6):
    columns = []
    for i in range(18):
        e = np.zeros(18)
        e[i] = eps
        columns.append((g(e[:12], e[12:]) - g(-e[:12], -e[12:])) / (2 * eps))
    J = np.array(columns).T
    return J[:, :12], J[:, 12:]


def assert_close_relative(actual, expected, rtol=1e-6):
    scale = np.abs(expected).max()
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=rtol * scale)


@pytest.mark.parametrize("which", ["model", "plant", "tilted"])
def test_continuous_linearization_against_finite_differences(which, request):
    m = request.getfixturevalue(which)
    rng = np.random.default_rng(31)
    for _ in range(4):
        x = random_point(rng)

        def error_rate(dx, du):
            y = perturbed(x, dx, du)
            d = m.dynamics(**y)
            # Body rate relative to the nominal attitude carried along with omega_bar.
            dtheta_dot = y["omega"] - exp_ref(dx[6:9]).T @ x["omega"]
            return np.concatenate([d.p_dot, d.v_dot, dtheta_dot, d.omega_dot])

        lin = m.linearize(**x)
        assert lin.A.shape == (len(STATE_NAMES), len(STATE_NAMES)) and lin.B.shape == (12, len(INPUT_NAMES))
        assert lin.dt is None
        A_fd, B_fd = central_differences(error_rate)
        assert_close_relative(lin.A, A_fd)
        assert_close_relative(lin.B, B_fd)
        # Entries by hand.
        T = x["t"].sum()
        np.testing.assert_array_equal(lin.A[0:3, 3:6], np.eye(3))
        np.testing.assert_allclose(lin.A[3:6, 6:9], -T / m.mass * x["R"] @ skew(E3), atol=1e-14)
        np.testing.assert_allclose(lin.A[6:9, 6:9], -skew(x["omega"]), atol=1e-15)
        np.testing.assert_array_equal(lin.A[6:9, 9:12], np.eye(3))
        np.testing.assert_allclose(lin.B[3:6, 0:3], np.eye(3) / m.mass, atol=1e-15)
        np.testing.assert_allclose(lin.B[3:6, 3:6], np.outer(x["R"] @ E3, np.ones(3)) / m.mass, atol=1e-15)


@pytest.mark.parametrize("which", ["model", "plant"])
def test_step_linearization_against_finite_differences(which, request):
    m = request.getfixturevalue(which)
    rng = np.random.default_rng(41)
    dt = 0.02  # an MPC-like step
    for _ in range(4):
        x = random_point(rng)
        nominal = m.step(**x, dt=dt)

        def error_next(dx, du):
            s = m.step(**perturbed(x, dx, du), dt=dt)
            return np.concatenate(
                [s.p - nominal.p, s.v - nominal.v, log_ref(nominal.R.T @ s.R), s.omega - nominal.omega]
            )

        lin = m.linearize_step(**x, dt=dt)
        assert lin.dt == dt
        A_fd, B_fd = central_differences(error_next)
        assert_close_relative(lin.A, A_fd)
        assert_close_relative(lin.B, B_fd)


def test_step_linearization_tends_to_continuous(model):
    # x_next = x + dt (A_c x + B_c u) + O(dt^2): the two linearizations agree.
    x = random_point(np.random.default_rng(51))
    cont = model.linearize(**x)
    for dt in (1e-4, 1e-5):
        disc = model.linearize_step(**x, dt=dt)
        err_A = np.abs((disc.A - np.eye(12)) / dt - cont.A).max() / np.abs(cont.A).max()
        err_B = np.abs(disc.B / dt - cont.B).max() / np.abs(cont.B).max()
        assert err_A < 50 * dt and err_B < 50 * dt, (dt, err_A, err_B)


# --------------------------------------------------------------------------- #
# Bad input
# --------------------------------------------------------------------------- #


def test_bad_input_is_rejected(model, params):
    x = random_point(np.random.default_rng(1))
    with pytest.raises(ValueError, match="omega"):
        model.step(**{**x, "omega": np.zeros(4)}, dt=0.01)
    with pytest.raises(ValueError, match="R"):
        model.dynamics(**{**x, "R": np.eye(4)})
    with pytest.raises(ValueError, match="rotation"):
        model.step(**{**x, "R": 1.01 * x["R"]}, dt=0.01)
    with pytest.raises(ValueError, match="rotation"):
        model.linearize(**{**x, "R": -x["R"]})
    with pytest.raises(ValueError, match="f_c"):
        model.dynamics(**{**x, "f_c": [0.0, np.nan, 1.0]})
    with pytest.raises(ValueError, match="dt"):
        model.step(**x, dt=0.0)
    with pytest.raises(TypeError, match="dt"):
        model.step(**x, dt="0.01")
    with pytest.raises(ValueError, match="positive definite"):
        SRBModel(params, inertia=np.diag([0.04, 0.04, -0.01]))
    with pytest.raises(ValueError, match="symmetric"):
        SRBModel(params, inertia=np.array([[0.04, 0.01, 0], [0, 0.04, 0], [0, 0, 0.03]]))
    with pytest.raises(ValueError, match="triangle"):
        SRBModel(params, inertia=np.diag([0.01, 0.01, 0.05]))
    with pytest.raises(TypeError, match="params"):
        SRBModel(params.robot)
    stepper = model.create_stepper()
    with pytest.raises(ValueError, match="shape"):
        stepper.step(np.zeros(17), np.zeros(15), 0.01)
    bad_state = stepper.pack_state(x["p"], x["v"], x["R"], [np.inf, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        stepper.step(bad_state, np.zeros(15), 0.01)
