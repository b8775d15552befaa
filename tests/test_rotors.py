"""Tri-rotor maps: thrust direction d_t = R e_3, moment map M_t (`eq:prop_residual_lsq`), drag torque, rotor wrench."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hopopt.models import so3
from hopopt.models.rotors import Rotors


def Rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def with_rotors(params, **changes):
    rotors = dataclasses.replace(params.robot.rotors, **changes)
    return dataclasses.replace(params, robot=dataclasses.replace(params.robot, rotors=rotors))


@pytest.fixture(scope="module")
def rotors(params):
    return Rotors(params)


def test_default_layout_moment_map_numbers(params, rotors):
    # Default Y layout: arms 0.22 m at 30, 150, 270 deg. Rotor at azimuth a, arm r
    # (any height h): r_i x e_3 = (r sin a, -r cos a, 0) in B, so at R = I
    g = params.robot.rotors
    assert g.arm_radius == 0.22 and np.allclose(np.degrees(g.azimuths), [30, 150, 270])
    expected = np.array(
        [
            [0.11, 0.11, -0.22],
            [-0.22 * math.sqrt(3) / 2, 0.22 * math.sqrt(3) / 2, 0.0],
            [0.0, 0.0, 0.0],
        ]
    )
    np.testing.assert_allclose(rotors.moment_map(np.eye(3)), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("phi", [0.0, 0.3, -1.1])
def test_moment_map_rotated_by_roll(params, rotors, phi):
    # R = Rx(phi) maps (x, y, 0) to (x, y cos phi, y sin phi).
    g = params.robot.rotors
    r = g.arm_radius
    expected = np.array(
        [[r * math.sin(a), -r * math.cos(a) * math.cos(phi), -r * math.cos(a) * math.sin(phi)] for a in g.azimuths]
    ).T
    np.testing.assert_allclose(rotors.moment_map(Rx(phi)), expected, rtol=0, atol=1e-15)


def test_moment_map_is_world_cross_product(params, rotors):
    # Column i is r_i x d_t with both vectors rotated to the world frame.
    rng = np.random.default_rng(11)
    for _ in range(20):
        R = so3.exp_np(rng.normal(size=3) * 2)
        d_t = R @ np.array([0.0, 0.0, 1.0])
        expected = np.array([np.cross(R @ r_i, d_t) for r_i in params.robot.rotors.positions]).T
        np.testing.assert_allclose(rotors.moment_map(R), expected, rtol=0, atol=1e-15)


def test_rotor_height_does_not_change_moment_map(params, rotors):
    # The height offset lies along the thrust line, so it has no moment arm.
    R = so3.rpy_to_R([0.4, -0.2, 1.0])
    lifted = Rotors(with_rotors(params, height=params.robot.rotors.height + 0.3))
    np.testing.assert_allclose(lifted.moment_map(R), rotors.moment_map(R), rtol=0, atol=1e-15)
    assert not np.allclose(lifted.positions_body, rotors.positions_body)


@pytest.mark.parametrize("pitch", [0.0, 0.25, -0.9])
def test_thrust_direction(rotors, pitch):
    np.testing.assert_allclose(rotors.thrust_direction(Ry(pitch)), [math.sin(pitch), 0.0, math.cos(pitch)], atol=1e-15)
    R = so3.rpy_to_R([0.3, pitch, -2.0])
    np.testing.assert_allclose(rotors.thrust_direction(R), R[:, 2], atol=1e-15)


def test_drag_torque_sign_and_size(params, rotors):
    # Spins (+1, -1, +1): net yaw torque -kappa (t1 - t2 + t3) along d_t.
    kappa = params.robot.rotors.drag_torque_ratio
    assert params.robot.rotors.spin_directions == (1.0, -1.0, 1.0)
    R = so3.rpy_to_R([0.2, -0.1, 0.5])
    d_t = R[:, 2]
    np.testing.assert_allclose(rotors.drag_torque(R, [1.0, 2.0, 3.0]), -kappa * 2.0 * d_t, atol=1e-15)
    np.testing.assert_allclose(rotors.drag_torque(R, [1.0, 2.0, 1.0]), np.zeros(3), atol=1e-15)
    np.testing.assert_allclose(rotors.drag_torque(R, [0.0, 4.0, 0.0]), kappa * 4.0 * d_t, atol=1e-15)
    # All counter-clockwise: the body is pushed clockwise about d_t by kappa * total thrust.
    ccw = Rotors(with_rotors(params, spin_directions=(1.0, 1.0, 1.0)))
    np.testing.assert_allclose(ccw.drag_torque(R, [1.0, 2.0, 3.0]), -kappa * 6.0 * d_t, atol=1e-15)


def test_rotor_wrench(params, rotors):
    rng = np.random.default_rng(5)
    kappa = params.robot.rotors.drag_torque_ratio
    s = np.array(params.robot.rotors.spin_directions)
    for _ in range(20):
        R = so3.exp_np(rng.normal(size=3))
        t = rng.uniform(0.0, 10.0, 3)
        d_t = R[:, 2]
        out = rotors.wrench(R, t)
        np.testing.assert_allclose(out["F_rotor"], t.sum() * d_t, rtol=0, atol=1e-13)
        moment = sum(np.cross(R @ r_i, t_i * d_t) for r_i, t_i in zip(params.robot.rotors.positions, t))
        np.testing.assert_allclose(out["tau_rotor"], moment - kappa * (s @ t) * d_t, rtol=0, atol=1e-13)
        # The drag is about d_t only: the roll/pitch part (orthogonal to d_t) is M_t t.
        np.testing.assert_allclose(out["tau_rotor"] - (out["tau_rotor"] @ d_t) * d_t, moment, atol=1e-13)


def test_equal_thrusts_give_no_moment(rotors):
    # Three rotors 120 deg apart at one radius: equal thrusts balance about the CoM.
    R = so3.rpy_to_R([0.5, 0.3, -1.0])
    np.testing.assert_allclose(rotors.moment_map(R) @ np.full(3, 4.0), np.zeros(3), atol=1e-14)
