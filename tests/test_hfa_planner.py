"""HFA planner: eq:push_impedance_energy (both forms), eq:pd_attitude by hand, eq:s2s_raibert clip and 3D target, joint PD."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hopopt import params as hopopt_params
from hopopt.hfa.planner import FOOT_TARGET_BISECTIONS, HFAPlanner
from hopopt.params import with_gain_reading
from test_so3 import Rx, Ry, Rz  # hand-written elementary rotations, independent of hopopt.models.so3

PROPERTY = settings(max_examples=500, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def params():
    return hopopt_params.load()


@pytest.fixture(scope="module")
def planner(params):
    return HFAPlanner(params)




# --------------------------------------------------------------------------- #
# Vertical force
# --------------------------------------------------------------------------- #


@PROPERTY
@given(
    p_z=st.floats(0.2, 0.8),
    v_z=st.floats(-4.0, 4.0),
    h_des=st.floats(0.5, 1.0),
)
def test_both_forms_of_push_impedance_energy_agree(planner, params, p_z, v_z, h_des):
    out = planner.vertical_force(p_z, v_z, h_des)
    assert abs(out.f_cz_des - out.f_cz_des_expanded) <= 1e-12  # N, absolute
    # Independent re-implementation of eq:system_energy and the first form.
    g, m, gains = params.robot.gravity, params.robot.mass, params.hfa
    E_sys = 0.5 * m * v_z**2 + m * g * p_z
    raw = gains.k_z * (h_des - p_z) - gains.b_z * v_z + gains.k_E * (m * g * h_des - E_sys)
    assert out.E_sys == pytest.approx(E_sys, rel=1e-14)
    assert out.E_des == pytest.approx(m * g * h_des, rel=1e-14)
    assert out.f_cz_des == pytest.approx(max(0.0, raw), rel=1e-12, abs=1e-10)


def test_vertical_force_hand_value_and_clip(planner, params):
    m, g = params.robot.mass, params.robot.gravity
    # At touchdown: p_z = l0 - Delta_td, falling at 1 m/s.
    p_z, v_z, h = 0.444, -1.0, 0.664
    expected = 1100 * (h - p_z) + 20 * 1.0 + 12 * (m * g * h - (0.5 * m * 1.0 + m * g * p_z))
    out = planner.vertical_force(p_z, v_z)  # h_des from params (0.664)
    assert out.f_cz_des == pytest.approx(expected, rel=1e-13)
    assert out.f_cz_des == pytest.approx(242.0 + 20.0 + 12 * (m * g * 0.22 - 0.5 * m), rel=1e-13)
    # Above the apex target and rising fast: the law would pull, max(0, .) keeps it at zero.
    out = planner.vertical_force(0.7, 3.0)
    assert out.f_cz_des == 0.0 and out.f_cz_des_expanded == 0.0
    # A commanded h_des overrides the parameter.
    assert planner.vertical_force(p_z, v_z, 0.7).f_cz_des > planner.vertical_force(p_z, v_z).f_cz_des


# --------------------------------------------------------------------------- #
# SO(3) PD moment
# --------------------------------------------------------------------------- #


def test_attitude_error_and_moment_by_hand(planner, params):
    roll, pitch, yaw = 0.1, -0.2, 0.7
    R = Rz(yaw) @ Ry(pitch) @ Rx(roll)
    omega = np.array([0.3, -0.4, 2.0])
    # Hand: R_des^T R = Ry(pitch) Rx(roll) =
    #   [[cp, sp sr, sp cr], [0, cr, -sr], [-sp, cp sr, cp cr]]
    # e_R = vee of its antisymmetric part = 1/2 [(cp + 1) sr, (cr + 1) sp, -sp sr]
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    e_R = 0.5 * np.array([(cp + 1) * sr, (cr + 1) * sp, -sp * sr])
    gains = params.hfa

    def as_moment(phase_name, value):  # Table I's number, times the roll inertia when read per unit inertia
        per_inertia = getattr(gains, f"gain_units_{phase_name}") == "per_inertia"
        return value * (params.robot.inertia[0, 0] if per_inertia else 1.0)

    for phase, K_R, K_w, limit in ((1, as_moment("stance", gains.K_R_stance), as_moment("stance", gains.K_omega_stance), gains.tau_rp_max_stance),
                                   (0, as_moment("flight", gains.K_R_flight), as_moment("flight", gains.K_omega_flight), gains.tau_rp_max_flight)):
        out = planner.attitude_moment(R, omega, phase)
        np.testing.assert_allclose(out.e_R, e_R, atol=1e-15)
        np.testing.assert_allclose(out.R_des, Rz(yaw), atol=1e-15)
        tau_rp = np.array([-K_R * e_R[0] - K_w * omega[0], -K_R * e_R[1] - K_w * omega[1]])
        scale = min(1.0, limit / np.linalg.norm(tau_rp))
        tau_b = np.array([scale * tau_rp[0], scale * tau_rp[1], 0.0])  # yaw gain zero: no body-z moment
        np.testing.assert_allclose(out.tau_b_des, tau_b, atol=1e-13)
        np.testing.assert_allclose(out.tau_des, R @ tau_b, atol=1e-13)
        assert out.saturated == (np.linalg.norm(tau_rp) > limit)
    # Stance numbers (read as moments): K_R = 100, K_omega = 1.
    out = planner.attitude_moment(R, omega, 1)
    np.testing.assert_allclose(out.tau_b_des[:2], [-100 * e_R[0] - 0.3, -100 * e_R[1] + 0.4], atol=1e-13)
    # Flight numbers (read per unit inertia, 0.045 kg m^2): K_R = 60 * 0.045, K_omega = 40 * 0.045.
    out = planner.attitude_moment(R, omega, 0)
    np.testing.assert_allclose(out.tau_b_des[:2], [-2.7 * e_R[0] - 1.8 * 0.3, -2.7 * e_R[1] + 1.8 * 0.4], atol=1e-13)


def test_attitude_saturation_keeps_direction(params):
    # Flight gains read as moments (60 N m/rad): 0.6 rad roll and 0.3 rad pitch error at rest
    # ask |K_R e_R| ~ 40 N m > 25 N m.
    params = with_gain_reading(params, "flight", "moment")
    planner = HFAPlanner(params)
    R = Rz(-1.2) @ Ry(0.3) @ Rx(0.6)
    out = planner.attitude_moment(R, np.zeros(3), 0)
    assert out.saturated
    assert np.linalg.norm(out.tau_b_des[:2]) == pytest.approx(params.hfa.tau_rp_max_flight, rel=1e-14)
    unsaturated = -params.hfa.K_R_flight * out.e_R[:2]
    cos_angle = out.tau_b_des[:2] @ unsaturated / (np.linalg.norm(out.tau_b_des[:2]) * np.linalg.norm(unsaturated))
    assert cos_angle == pytest.approx(1.0, abs=1e-14)
    # In stance the bound is 30 N m.
    out = planner.attitude_moment(Rz(0.4) @ Rx(0.8), np.zeros(3), 1)
    assert np.linalg.norm(out.tau_b_des[:2]) == pytest.approx(params.hfa.tau_rp_max_stance, rel=1e-14)


@PROPERTY
@given(
    roll=st.floats(-0.6, 0.6),
    pitch=st.floats(-0.6, 0.6),
    yaw=st.floats(-math.pi, math.pi),
    yaw2=st.floats(-math.pi, math.pi),
    wx=st.floats(-5, 5),
    wy=st.floats(-5, 5),
    wz=st.floats(-5, 5),
)
def test_attitude_moment_is_yaw_free(planner, roll, pitch, yaw, yaw2, wx, wy, wz):
    """Yaw is uncontrolled: the body moment depends on roll, pitch and omega only, never on yaw or yaw rate."""
    omega = np.array([wx, wy, wz])
    a = planner.attitude_moment(Rz(yaw) @ Ry(pitch) @ Rx(roll), omega, 1)
    b = planner.attitude_moment(Rz(yaw2) @ Ry(pitch) @ Rx(roll), omega * [1, 1, -3], 1)
    np.testing.assert_allclose(a.tau_b_des, b.tau_b_des, atol=1e-11)
    assert a.tau_b_des[2] == 0.0
    # The world moment is R tau_b.
    np.testing.assert_allclose(a.tau_des, Rz(yaw) @ Ry(pitch) @ Rx(roll) @ a.tau_b_des, atol=1e-12)


# --------------------------------------------------------------------------- #
# Raibert foot placement
# --------------------------------------------------------------------------- #


def test_raibert_offset_in_body_aligned_frame_by_hand(planner, params):
    k_v, k_r, l0 = params.hfa.k_v, params.hfa.k_r, params.robot.l0
    # Heading 90 deg: world +x is the body-aligned frame's -y.
    R = Rz(math.pi / 2) @ Rx(0.05)
    out = planner.foot_target([1.0, 0.0], [0.5, 0.2], R)
    v_h, v_des_h = np.array([0.0, -1.0]), np.array([0.2, -0.5])
    r = k_v * v_h - k_r * v_des_h
    np.testing.assert_allclose(out.r_td_xy, r, atol=1e-15)
    np.testing.assert_allclose(out.r_td_xy, [-0.028, -0.09], atol=1e-15)
    np.testing.assert_allclose(out.r_td_xy_clipped, r, atol=0)
    expected = np.array([r[0], r[1], -math.sqrt(l0**2 - r @ r)])
    np.testing.assert_allclose(out.p_foot_des_paper, expected, atol=1e-15)
    np.testing.assert_allclose(out.p_foot_des, expected, atol=1e-15)
    assert out.shrink == 1.0
    np.testing.assert_allclose(np.linalg.norm(out.p_foot_des), l0, rtol=1e-14)
    np.testing.assert_allclose(planner.leg.fk(out.q_des), expected, atol=1e-12)
    np.testing.assert_allclose(out.q_des, planner.leg.ik(expected), atol=1e-14)


def _with_hfa(params, **changes):
    return dataclasses.replace(params, hfa=dataclasses.replace(params.hfa, **changes))


def test_default_touchdown_clip_keeps_the_axial_force_inside_the_friction_polygon(planner, params):
    """At the clip radius the leg axis (foot -> CoM, flat ground, level trunk) uses 60 % of the allocator's friction polygon."""
    mu_polygon = params.robot.limits.mu * math.cos(math.pi / params.hfa.friction_polygon_sides)
    radius, l0 = params.hfa.touchdown_offset_max, params.robot.l0
    assert radius < l0
    out = planner.foot_target([5.0, -3.0], [0.0, 0.0], np.eye(3))
    np.testing.assert_allclose(np.linalg.norm(out.r_td_xy_clipped), radius, rtol=1e-14)
    np.testing.assert_allclose(out.r_td_xy_clipped / radius, out.r_td_xy / np.linalg.norm(out.r_td_xy), rtol=1e-14)
    assert out.shrink == 1.0  # reachable: the clip, not the workspace, limits the target
    p = out.p_foot_des
    tangential_over_normal = np.linalg.norm(p[:2]) / -p[2]
    assert tangential_over_normal == pytest.approx(radius / math.sqrt(l0**2 - radius**2), rel=1e-12)
    assert tangential_over_normal == pytest.approx(0.6 * mu_polygon, rel=5e-3)
    # Inside the clip the offset is the paper's, untouched.
    small = planner.foot_target([0.3, 0.1], [0.0, 0.0], np.eye(3))
    np.testing.assert_array_equal(small.r_td_xy_clipped, small.r_td_xy)


def test_raibert_clip_to_l0_disk_and_reachable_shrink(params):
    """The paper's clip (touchdown_offset_max = l0) and the reachable shrink along the same azimuth."""
    l0 = params.robot.l0
    planner = HFAPlanner(_with_hfa(params, touchdown_offset_max=l0))
    R = Rz(0.3)
    # 8 m/s: k_v v = 1.28 m, far outside the l0 disk.
    out = planner.foot_target([8.0, 0.0], [0.0, 0.0], R)
    direction = np.array([math.cos(-0.3), math.sin(-0.3)])
    np.testing.assert_allclose(out.r_td_xy, params.hfa.k_v * 8.0 * direction, atol=1e-14)
    np.testing.assert_allclose(out.r_td_xy_clipped, l0 * direction, atol=1e-14)
    # The paper's 3D target at the disk edge: horizontal leg (z = 0 up to the sqrt of round-off), not reachable.
    np.testing.assert_allclose(out.p_foot_des_paper, [l0 * direction[0], l0 * direction[1], 0.0], atol=1e-7)
    assert not planner.leg.reachable(out.p_foot_des_paper)
    # The tracked target: same azimuth, on the sphere, reachable, and at the workspace edge.
    assert 0 < out.shrink < 1
    p = out.p_foot_des
    np.testing.assert_allclose(p[:2], out.shrink * out.r_td_xy_clipped, atol=1e-15)
    assert np.linalg.norm(p) == pytest.approx(l0, rel=1e-14)
    assert planner.leg.reachable(p) and out.reach_margin >= 0
    step = 2.0 ** -(FOOT_TARGET_BISECTIONS - 1)
    r_out = (out.shrink + step) * out.r_td_xy_clipped
    assert not planner.leg.reachable([r_out[0], r_out[1], -math.sqrt(l0**2 - r_out @ r_out)])
    np.testing.assert_allclose(planner.leg.fk(out.q_des), p, atol=1e-9)


@PROPERTY
@given(
    vx=st.floats(-6, 6),
    vy=st.floats(-6, 6),
    dx=st.floats(-2, 2),
    dy=st.floats(-2, 2),
    roll=st.floats(-0.4, 0.4),
    pitch=st.floats(-0.4, 0.4),
    yaw=st.floats(-math.pi, math.pi),
)
def test_foot_target_always_reachable_on_l0_sphere(planner, params, vx, vy, dx, dy, roll, pitch, yaw):
    l0 = params.robot.l0
    out = planner.foot_target([vx, vy], [dx, dy], Rz(yaw) @ Ry(pitch) @ Rx(roll))
    assert np.linalg.norm(out.r_td_xy_clipped) <= min(l0, params.hfa.touchdown_offset_max) * (1 + 1e-15)
    assert np.linalg.norm(out.p_foot_des) == pytest.approx(l0, rel=1e-13)
    assert planner.leg.reachable(out.p_foot_des)
    np.testing.assert_allclose(planner.leg.fk(out.q_des), out.p_foot_des, atol=1e-9)
    if planner.leg.reachable(out.p_foot_des_paper):
        assert out.shrink == 1.0


def test_flight_joint_pd_by_hand(planner, params):
    kp, kd, tau_max = params.hfa.joint_kp_flight, params.hfa.joint_kd_flight, params.robot.limits.tau_max
    q_des, q, qd = np.array([0.6, 0.5, 0.55]), np.array([0.58, 0.52, 0.55]), np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(planner.flight_joint_torques(q_des, q, qd), kp * (q_des - q) - kd * qd, atol=1e-14)
    # A large error saturates each motor at +-tau_max.
    tau = planner.flight_joint_torques([2.5, -1.5, 0.55], [0.5, 0.5, 0.55], [0, 0, 0])
    np.testing.assert_allclose(tau, [tau_max, -tau_max, 0.0], atol=0)


def test_leg_state_matches_leg_model(planner):
    R = Rz(0.5) @ Ry(0.1) @ Rx(-0.2)
    q = planner.leg.ik([0.03, -0.02, -0.43])
    out = planner.leg_state(q, R)
    np.testing.assert_allclose(out.p_foot, [0.03, -0.02, -0.43], atol=1e-12)
    # The Jacobian against central differences of the foot position the planner itself reports.
    eps = 1e-6
    J_fd = np.column_stack([(planner.leg_state(q + eps * e, R).p_foot - planner.leg_state(q - eps * e, R).p_foot) / (2 * eps)
                            for e in np.eye(3)])  # fmt: skip
    np.testing.assert_allclose(out.J, J_fd, atol=1e-8)
    # p_foot satisfies the 3-RSR closure: |p_foot - k_i(q_i)| = L_lower for each chain's knee centre.
    leg_params = planner.params.robot.leg
    for i, azimuth in enumerate(leg_params.chain_azimuths):
        radial = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        hip = leg_params.hip_radius * radial + np.array([0.0, 0.0, leg_params.hip_height])
        knee = hip + leg_params.upper_length * (np.cos(q[i]) * radial - np.sin(q[i]) * np.array([0.0, 0.0, 1.0]))
        assert np.linalg.norm(out.p_foot - knee) == pytest.approx(leg_params.lower_length, abs=1e-12)
    np.testing.assert_allclose(out.r_c, R @ out.p_foot, atol=1e-15)
    assert out.l == pytest.approx(np.linalg.norm(out.p_foot), rel=1e-15)
    assert out.p_z == pytest.approx(-(R @ out.p_foot)[2], rel=1e-15)


def test_functions_are_named_sx(planner):
    expected = {"hfa_leg_state", "hfa_vertical_force", "hfa_attitude_moment", "hfa_foot_target", "hfa_flight_joint_pd",
                "hfa_flight_residual"}
    assert set(planner.functions) == expected
    for name, fn in planner.functions.items():
        assert fn.name() == name and fn.is_a("SXFunction")
        assert all(n and not n.startswith("i") for n in fn.name_in())
        assert all(n and not n.startswith("o") for n in fn.name_out())


def test_bad_input_raises(planner):
    with pytest.raises(ValueError, match="omega"):
        planner.attitude_moment(np.eye(3), [0.0, np.nan, 0.0], 1)
    with pytest.raises(ValueError, match="phase"):
        planner.attitude_moment(np.eye(3), np.zeros(3), 2)
    with pytest.raises(ValueError, match="R must have shape"):
        planner.foot_target([0, 0], [0, 0], np.eye(2))
    with pytest.raises(TypeError, match="p_z"):
        planner.vertical_force("0.4", 0.0)
    with pytest.raises(ValueError, match="h_des"):
        planner.vertical_force(0.4, 0.0, -1.0)
    with pytest.raises(TypeError, match="params"):
        HFAPlanner(None)
