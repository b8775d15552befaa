"""Floquet multipliers and the generic map machinery: known matrices, linear maps, the 1D vertical hopper.

The vertical hopper is checked against an independent integration written
here (fixed-step RK4 with its own liftoff location by bisection, the
multiplier by its own central difference). The sampled 500 Hz variant of the
hopper reproduces the full robot's vertical flip multiplier (~ -2.1), which
the continuous law (+0.53) does not: the tick-quantized liftoff is what makes
the in-place orbit unstable.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hopopt.analysis.stability.floquet import decay_check, floquet, label_vector
from hopopt.analysis.stability.hop import HopFailed
from hopopt.analysis.stability.orbit import PoincareMap, find_orbit, jacobian_fd
from hopopt.analysis.stability.vertical_hopper import VerticalHopperMap


class _AffineMap:
    """x -> A (x - x_star) + x_star: a PoincareMap without `evaluate` (the generic path)."""

    def __init__(self, A, x_star, coordinates):
        self.A, self.x_star = np.asarray(A, float), np.asarray(x_star, float)
        self.coordinates = tuple(coordinates)
        self.units = ("-",) * len(coordinates)

    def __call__(self, x):
        return self.A @ (np.asarray(x) - self.x_star) + self.x_star


def _rotation_scaling(modulus, angle):
    c, s = math.cos(angle), math.sin(angle)
    return modulus * np.array([[c, -s], [s, c]])


def _known_matrix():
    """Eigenvalues 0.9 (along z), 0.5 e^{+-0.7i} (roll/omega_x plane), -0.2 (v_x); mixed by a fixed basis."""
    D = np.zeros((4, 4))
    D[0:2, 0:2] = _rotation_scaling(0.5, 0.7)
    D[2, 2], D[3, 3] = 0.9, -0.2
    return D


# --------------------------------------------------------------------------- #
# floquet
# --------------------------------------------------------------------------- #


def test_floquet_of_a_known_matrix():
    coordinates = ("roll", "omega_x", "z", "v_x")
    result = floquet(_known_matrix(), coordinates)
    assert result.multipliers[0] == pytest.approx(0.9)
    assert result.multipliers[1] == pytest.approx(0.5 * np.exp(0.7j))
    assert result.multipliers[2] == pytest.approx(0.5 * np.exp(-0.7j))
    assert result.multipliers[3] == pytest.approx(-0.2)
    assert result.spectral_radius == pytest.approx(0.9)
    assert result.hops_to_decay_10x == pytest.approx(math.log(0.1) / math.log(0.9))
    assert result.labels[0] == "1.00 z" and result.labels[3] == "1.00 v_x"
    assert set(result.labels[1].split(" + ")) == {"|0.71| roll", "|0.71| omega_x"}  # equal moduli: either order
    assert result.multiplier_of("z") == pytest.approx(0.9)
    # Unit eigenvectors with their largest entry real and positive; left eigenvectors are their dual basis.
    V = result.eigenvectors
    assert np.allclose(np.linalg.norm(V, axis=0), 1.0)
    assert np.allclose(result.left_eigenvectors @ V, np.eye(4), atol=1e-12)
    assert np.allclose(_known_matrix() @ V, V * result.multipliers, atol=1e-12)


def test_eigenvector_labels_name_the_largest_components():
    v = np.zeros(6)
    v[[1, 4]] = [0.70, 0.71]
    assert label_vector(v / np.linalg.norm(v), ("z", "omega_x", "q_1", "q_2", "roll", "v_x")) == "0.71 roll + 0.70 omega_x"
    w = np.array([0.6, -0.8, 0.0])
    assert label_vector(w, ("a", "b", "c")) == "-0.80 b + 0.60 a"
    # A matrix with the eigenvector 0.6 roll + 0.8 omega_x for its dominant multiplier.
    basis = np.array([[0.6, 1.0], [0.8, 0.0]])
    J = basis @ np.diag([1.2, 0.3]) @ np.linalg.inv(basis)
    result = floquet(J, ("roll", "omega_x"))
    assert result.labels[0] == "0.80 omega_x + 0.60 roll"
    assert math.isinf(result.hops_to_decay_10x)
    record = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert record["hops_to_decay_10x"] is None and record["multipliers"][0] == pytest.approx([1.2, 0.0])
    assert record["eigenvectors"][0]["components"]["roll"] == pytest.approx([0.6, 0.0])


def test_floquet_bad_input():
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        floquet(np.eye(3), ("a", "b"))
    with pytest.raises(ValueError, match="finite"):
        floquet(np.full((2, 2), np.nan), ("a", "b"))
    with pytest.raises(ValueError, match="unknown coordinate"):
        floquet(np.eye(2), ("a", "b")).multiplier_of("c")


# --------------------------------------------------------------------------- #
# The generic machinery on linear maps
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("dominant", ["complex", "flip"])
def test_orbit_fd_and_decay_check_on_a_linear_map(dominant):
    """Newton finds the fixed point of an affine map at once; FD is exact; |c_k| follows |lambda| per hop."""
    A = _known_matrix()
    if dominant == "flip":
        A[2, 2] = -1.7
    else:
        A[0:2, 0:2] = _rotation_scaling(1.3, 0.7)
    mixing = np.array([[1.0, 0.2, 0.0, 0.1], [0.0, 1.0, 0.3, 0.0], [0.1, 0.0, 1.0, 0.2], [0.0, 0.4, 0.0, 1.0]])
    A = mixing @ A @ np.linalg.inv(mixing)
    the_map = _AffineMap(A, [0.3, -0.1, 0.7, 0.05], ("roll", "omega_x", "z", "v_x"))
    assert isinstance(the_map, PoincareMap)
    orbit = find_orbit(the_map, x0=np.zeros(4), pre_iterations=0)
    assert orbit.iterations == 1 and orbit.newton_residual < 1e-9  # one step; the FD round-off is what is left
    assert np.allclose(orbit.fixed_point, the_map.x_star, atol=1e-10)
    jac = jacobian_fd(the_map, orbit.fixed_point, steps=np.full(4, 1e-4))
    assert jac.consistent and np.allclose(jac.matrix, A, atol=1e-9)
    result = floquet(jac, the_map.coordinates)
    check = decay_check(the_map, orbit, result, hops=5, amplitude=1e-3)
    assert check.predicted == pytest.approx(1.7 if dominant == "flip" else 1.3, rel=1e-8)
    assert check.rel_error < 1e-6


# --------------------------------------------------------------------------- #
# The 1D vertical hopper, against an independent integration
# --------------------------------------------------------------------------- #


def _reference_apex_map(params, z_apex, rk4_step=1e-5):
    """Apex height -> next apex of the hopper, integrated here: fixed-step RK4, liftoff by bisection on the step length."""
    m, g, l0 = params.robot.mass, params.robot.gravity, params.robot.l0
    k_z, b_z, k_E, h_des, delta = params.hfa.k_z, params.hfa.b_z, params.hfa.k_E, params.hfa.h_des, params.hfa.delta_td

    def acceleration(z, v):
        # The expanded form of eq:push_impedance_energy (the tool uses the energy form).
        force = (k_z + k_E * m * g) * (h_des - z) - b_z * v - 0.5 * k_E * m * v * v
        return max(0.0, force) / m - g

    def rk4(z, v, h):
        a1 = acceleration(z, v)
        a2 = acceleration(z + 0.5 * h * v, v + 0.5 * h * a1)
        a3 = acceleration(z + 0.5 * h * (v + 0.5 * h * a1), v + 0.5 * h * a2)
        a4 = acceleration(z + h * (v + 0.5 * h * a2), v + h * a3)
        v2, v3, v4 = v + 0.5 * h * a1, v + 0.5 * h * a2, v + h * a3
        return z + h / 6 * (v + 2 * v2 + 2 * v3 + v4), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)

    z, v = l0 - delta, -math.sqrt(2 * g * (z_apex - (l0 - delta)))
    while True:
        z1, v1 = rk4(z, v, rk4_step)
        if z1 >= l0 and v1 > 0:
            lo, hi = 0.0, rk4_step
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if rk4(z, v, mid)[0] < l0 else (lo, mid)
            return l0 + rk4(z, v, hi)[1] ** 2 / (2 * g)
        z, v = z1, v1


def test_vertical_hopper_multiplier_against_an_independent_integration(params):
    tool_map = VerticalHopperMap(params)
    orbit = find_orbit(tool_map, pre_iterations=0)
    tool = floquet(jacobian_fd(tool_map, orbit.fixed_point), tool_map.coordinates).multipliers[0].real
    # Reference fixed point by the secant method on P(z) - z, multiplier by a central difference.
    z0, z1 = 0.75, 0.85
    f0, f1 = _reference_apex_map(params, z0) - z0, _reference_apex_map(params, z1) - z1
    for _ in range(30):
        if abs(f1) < 1e-12:
            break
        z0, z1, f0 = z1, z1 - f1 * (z1 - z0) / (f1 - f0), f1
        f1 = _reference_apex_map(params, z1) - z1
    h = 1e-5
    reference = (_reference_apex_map(params, z1 + h) - _reference_apex_map(params, z1 - h)) / (2 * h)
    assert orbit.fixed_point[0] == pytest.approx(z1, abs=1e-8)  # 0.8042 m
    assert tool == pytest.approx(reference, rel=1e-4)  # 0.533
    assert 0 < tool < 1 and orbit.period_s > orbit.stance_time_s > 0


def test_vertical_law_without_the_hysteresis_only_dissipates(params):
    """With the law over the whole stance (z < l0) there is no hopping orbit: every apex above l0 decays."""
    no_band = VerticalHopperMap(params, touchdown_threshold=0.0)
    for z in np.linspace(params.robot.l0 + 0.01, 1.2, 8):
        assert no_band([z])[0] < z


def test_sampled_vertical_hopper_has_a_flip_multiplier_and_switch_detection(params):
    """At 500 Hz (ZOH, switches at ticks) the branch multiplier is ~ -2.16, as the full orbit's vertical one (~ -2.09)."""
    sampled = VerticalHopperMap(params, rate_hz=params.hfa.rate_hz)
    orbit = find_orbit(sampled, x0=[0.84], pre_iterations=0)
    jac = jacobian_fd(sampled, orbit.fixed_point)
    assert jac.consistent and jac.switches == ()
    assert -2.5 < jac.matrix[0, 0] < -1.8
    # A step wider than a branch (~4 mm of apex height per tick of touchdown detection) is reported.
    wide = jacobian_fd(sampled, orbit.fixed_point, steps=[3e-3])
    assert wide.switches == ("z",) and not wide.consistent


def test_vertical_hopper_bad_input(params):
    with pytest.raises(ValueError, match="touchdown_threshold"):
        VerticalHopperMap(params, touchdown_threshold=-0.01)
    with pytest.raises(ValueError, match="rate_hz"):
        VerticalHopperMap(params, rate_hz=0.0)
    hopper = VerticalHopperMap(params)
    with pytest.raises(ValueError, match=r"\[z\]"):
        hopper([0.7, 0.1])
    with pytest.raises(ValueError, match=r"\[z\]"):
        hopper([math.inf])
    with pytest.raises(HopFailed, match="not above"):
        hopper([0.3])
    with pytest.raises(ValueError, match="hops"):
        orbit = find_orbit(hopper, pre_iterations=0)
        decay_check(hopper, orbit, floquet(np.eye(1) * 0.5, hopper.coordinates), hops=0)
