"""SO(3) helpers: hat/vee, exp/log (incl. near 0 and near pi), ZYX angles, `eq:pd_attitude` error, quaternion order."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hopopt.models import so3

finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
vectors = st.tuples(finite, finite, finite).map(np.array)

# Unit axes from a non-degenerate 3-vector; angles concentrated where Rodrigues
# and its inverse are delicate (theta -> 0 and theta -> pi) plus generic ones.
axes = (
    st.tuples(finite, finite, finite)
    .map(np.array)
    .filter(lambda a: np.linalg.norm(a) > 1e-3)
    .map(lambda a: a / np.linalg.norm(a))
)
near_zero = st.floats(min_value=-14.0, max_value=-2.0).map(lambda e: 10.0**e)
generic = st.floats(min_value=1e-2, max_value=math.pi - 1e-2)
near_pi = st.floats(min_value=-13.0, max_value=-1.0).map(lambda e: math.pi - 10.0**e)
angles = st.one_of(near_zero, generic, near_pi)


def Rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rodrigues_reference(w):
    """exp by the matrix exponential series, an implementation independent of the Rodrigues form."""
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    # Scaling and squaring keeps the series short and accurate.
    k = max(0, int(np.ceil(np.log2(max(np.linalg.norm(w), 1e-300)))) + 4)
    A = W / 2.0**k
    E, term = np.eye(3), np.eye(3)
    for n in range(1, 20):
        term = term @ A / n
        E = E + term
    for _ in range(k):
        E = E @ E
    return E


@settings(max_examples=200, deadline=None, derandomize=True)
@given(vectors, vectors)
def test_hat_vee(w, x):
    W = so3.hat(w)
    np.testing.assert_allclose(so3.vee(W), w, rtol=0, atol=1e-15)
    np.testing.assert_allclose(W @ x, np.cross(w, x), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(W, -W.T)
    np.testing.assert_array_equal(so3.hat_np(w), W)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(axes, angles)
def test_exp_log_round_trip(axis, theta):
    w = theta * axis  # |w| < pi, so log(exp(w)) = w exactly
    R = so3.exp(w)
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(R, rodrigues_reference(w), rtol=0, atol=1e-13)
    np.testing.assert_allclose(so3.log(R), w, rtol=0, atol=1e-10)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(axes, angles)
def test_log_exp_round_trip_on_matrices(axis, theta):
    # From the matrix side: exp(log(R)) = R for any R, including near theta = pi
    # where log has to recover the axis from the symmetric part.
    R = so3.exp_np(theta * axis)
    w = so3.log(R)
    assert np.linalg.norm(w) <= math.pi + 1e-12
    np.testing.assert_allclose(so3.exp(w), R, rtol=0, atol=1e-12)


def test_log_at_pi_is_either_sign():
    for axis in (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25)):
        w = so3.log(so3.exp(math.pi * axis))
        assert min(np.linalg.norm(w - math.pi * axis), np.linalg.norm(w + math.pi * axis)) < 1e-12


@settings(max_examples=200, deadline=None, derandomize=True)
@given(axes, angles)
def test_exp_np_matches_casadi(axis, theta):
    w = theta * axis
    np.testing.assert_allclose(so3.exp_np(w), so3.exp(w), rtol=0, atol=1e-15)


def test_exp_known_rotations():
    for a in (0.3, -1.2, 2.9):
        np.testing.assert_allclose(so3.exp([a, 0, 0]), Rx(a), atol=1e-15)
        np.testing.assert_allclose(so3.exp([0, a, 0]), Ry(a), atol=1e-15)
        np.testing.assert_allclose(so3.exp([0, 0, a]), Rz(a), atol=1e-15)


rpy_angles = st.tuples(
    st.floats(min_value=-3.1, max_value=3.1),
    st.floats(min_value=-1.55, max_value=1.55),
    st.floats(min_value=-3.1, max_value=3.1),
).map(np.array)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(rpy_angles)
def test_rpy_round_trip_and_elementary_product(rpy):
    R = so3.rpy_to_R(rpy)
    np.testing.assert_allclose(R, Rz(rpy[2]) @ Ry(rpy[1]) @ Rx(rpy[0]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(so3.R_to_rpy(R), rpy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(so3.rpy_np(R), rpy, rtol=0, atol=1e-9)


def test_attitude_error_pure_roll():
    # R_des = R_bar, R = R_bar Rx(a): e_R = 1/2 vee(Rx - Rx^T) = (sin a, 0, 0).
    R_bar = Rz(0.7) @ Ry(-0.2)
    for a in (0.1, -0.5, 1.3, 2.5):
        e_R = so3.attitude_error(R_bar, R_bar @ Rx(a))
        np.testing.assert_allclose(e_R, [math.sin(a), 0.0, 0.0], rtol=0, atol=1e-15)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(axes, st.floats(min_value=0.0, max_value=3.1), rpy_angles)
def test_attitude_error_is_sin_theta_axis(axis, theta, rpy):
    # For R_des^T R = exp(theta axis): R_des^T R - R^T R_des = 2 sin(theta) hat(axis).
    R_des = so3.rpy_to_R(rpy)
    R = R_des @ so3.exp_np(theta * axis)
    np.testing.assert_allclose(so3.attitude_error(R_des, R), math.sin(theta) * axis, rtol=0, atol=1e-14)
    np.testing.assert_allclose(so3.attitude_error(R, R_des), -math.sin(theta) * axis, rtol=0, atol=1e-14)


def test_project_to_so3_removes_drift():
    rng = np.random.default_rng(3)
    R = so3.exp_np(rng.normal(size=3))
    noisy = R + 1e-6 * rng.normal(size=(3, 3))
    P = so3.project_to_so3(noisy)
    np.testing.assert_allclose(P.T @ P, np.eye(3), atol=1e-15)
    assert np.linalg.det(P) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(P, R, atol=5e-6)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(axes, generic)
def test_quaternion_order_against_pinocchio(axis, theta):
    q_wxyz = np.concatenate([[math.cos(theta / 2)], math.sin(theta / 2) * axis])
    q_xyzw = so3.quat_wxyz_to_xyzw(q_wxyz)
    np.testing.assert_array_equal(q_xyzw, [*q_wxyz[1:], q_wxyz[0]])
    np.testing.assert_array_equal(so3.quat_xyzw_to_wxyz(q_xyzw), q_wxyz)
    # Pinocchio reads 4-vectors as [x, y, z, w]: the converted quaternion must be
    # the same rotation as the rotation vector theta * axis.
    R_pin = pin.Quaternion(q_xyzw).toRotationMatrix()
    np.testing.assert_allclose(R_pin, so3.exp_np(theta * axis), rtol=0, atol=1e-14)
    back = so3.quat_xyzw_to_wxyz(pin.Quaternion(so3.exp_np(theta * axis)).coeffs())
    assert min(np.abs(back - q_wxyz).max(), np.abs(back + q_wxyz).max()) < 1e-14
