"""3-RSR kinematics: IK/FK inverse pair, Jacobian against finite differences, force map, workspace errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hopopt.models.leg3rsr import Leg3RSR, WorkspaceError, chain_frames
from hopopt.params import load


@pytest.fixture(scope="module")
def leg() -> Leg3RSR:
    return Leg3RSR(load())


def sample_workspace(leg: Leg3RSR, n: int, seed: int = 0) -> np.ndarray:
    """n reachable foot positions: leg lengths 0.33..0.53 m, up to 35 deg from vertical."""
    rng = np.random.default_rng(seed)
    points = []
    while len(points) < n:
        length = rng.uniform(0.33, 0.53)
        tilt = rng.uniform(0, np.radians(35))
        azimuth = rng.uniform(0, 2 * np.pi)
        p = length * np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
        if leg._ik(p)["reach_margin"] > 1e-3:
            points.append(p)
    return np.array(points)


def test_nominal_configuration_matches_design(leg):
    q = leg.ik([0, 0, -leg.l0])
    # All chains identical at the symmetric pose, about 33 deg below horizontal (the assumed link lengths of configs/pro_omega2.toml).
    np.testing.assert_allclose(q, q[0], atol=1e-14)
    assert 30 < np.degrees(q[0]) < 36
    knees = leg.knees(q)
    dist = np.linalg.norm(knees - np.array([0, 0, -leg.l0]), axis=1)
    np.testing.assert_allclose(dist, leg.geometry.lower_length, atol=1e-14)


def test_fk_of_ik_is_identity_on_1000_workspace_points(leg):
    points = sample_workspace(leg, 1000)
    worst = max(np.linalg.norm(leg.fk(leg.ik(p)) - p) for p in points)
    assert worst < 1e-10


def test_ik_of_fk_is_identity_on_1000_joint_samples(leg):
    rng = np.random.default_rng(1)
    q_nominal = leg.ik([0, 0, -leg.l0])
    checked = 0
    while checked < 1000:
        q = q_nominal + rng.uniform(-0.5, 0.5, 3)
        p = leg.fk(q)
        if not leg.reachable(p):
            continue
        np.testing.assert_allclose(leg.ik(p), q, atol=1e-10)
        checked += 1


def test_sphere_constraints_hold_at_fk(leg):
    for p in sample_workspace(leg, 50, seed=2):
        q = leg.ik(p)
        np.testing.assert_allclose(np.linalg.norm(leg.knees(q) - p, axis=1), leg.geometry.lower_length, atol=1e-12)


def test_jacobian_matches_central_finite_differences(leg):
    h = 1e-6
    for p in sample_workspace(leg, 100, seed=3):
        q = leg.ik(p)
        J = leg.jacobian(q)
        J_fd = np.stack([(leg.fk(q + h * e) - leg.fk(q - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        assert np.linalg.norm(J - J_fd) <= 1e-6 * np.linalg.norm(J)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(st.floats(-50, 50), min_size=3, max_size=3), st.integers(0, 999))
def test_torques_are_jacobian_transpose_and_do_virtual_work(leg, f, index):
    # tau . q_dot = f_leg . p_dot for every q_dot: the force map is the dual of J (eq:leg_mapping).
    p = sample_workspace(leg, 1, seed=index)[0]
    q = leg.ik(p)
    f_leg = np.array(f)
    tau = leg.torques(q, f_leg)
    # Virtual work against finite-difference foot displacements (FK only, not the Jacobian):
    # tau . dq = f_leg . (fk(q + eps dq) - fk(q - eps dq)) / (2 eps) for any joint motion dq.
    eps = 1e-6
    for dq in (np.array([0.3, -0.7, 1.1]), *np.eye(3)):
        dp = (leg.fk(q + eps * dq) - leg.fk(q - eps * dq)) / (2 * eps)
        assert tau @ dq == pytest.approx(f_leg @ dp, rel=1e-7, abs=1e-8 * (1 + np.abs(f_leg).sum()))


def test_force_capacity_covers_touchdown_demand(leg):
    # The assumed leg geometry gives about 390 N at l0, enough for the roughly 260-290 N the vertical law asks at touchdown.
    for length in np.linspace(leg.l0 - 0.07, leg.l0, 8):
        assert leg.vertical_force_capacity([0, 0, -length]) > 290.0


def test_workspace_error_names_the_point_and_the_range(leg):
    with pytest.raises(WorkspaceError) as info:
        leg.ik([0.0, 0.0, -0.8])
    message = str(info.value)
    assert "[ 0.   0.  -0.8]" in message and "reachable leg length" in message
    l_min, l_max = leg.leg_length_range([0, 0, -1])
    assert f"{l_max:.4f}" in message
    # The reported range is the real boundary: just inside is reachable, just outside is not.
    assert leg.reachable([0, 0, -(l_max - 1e-6)]) and not leg.reachable([0, 0, -(l_max + 1e-6)])
    assert leg.reachable([0, 0, -(l_min + 1e-6)]) and not leg.reachable([0, 0, -(l_min - 1e-6)])
    with pytest.raises(WorkspaceError):
        leg.ik([0.0, 0.0, 0.1])  # above the hip plane
    with pytest.raises(ValueError, match="finite 3-vector"):
        leg.ik([0.0, np.nan, -0.4])


def test_ik_function_clamps_instead_of_nan(leg):
    # The CasADi IK (what generated code runs) never returns NaN; it flags the reach margin instead.
    out = leg._ik(np.array([0.0, 0.0, -0.9]))
    assert np.all(np.isfinite(out["q"])) and out["reach_margin"] < 0


def test_chain_frames_are_orthonormal_and_symmetric():
    frames = chain_frames(load().robot.leg)
    np.testing.assert_allclose(np.einsum("ij,ij->i", frames.radial, frames.axes), 0, atol=1e-15)
    np.testing.assert_allclose(frames.hips.sum(axis=0)[:2], 0, atol=1e-15)  # 120 deg symmetry
