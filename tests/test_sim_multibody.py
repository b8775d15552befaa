"""Multibody plant (Pinocchio, loop closures, link masses): drop time, momentum, closure drift, SRB limit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hopopt.hfa import HFAController
from hopopt.interface import Actuation
from hopopt.sim import ControllerOff, simulate

FLOOR = '[[terrain]]\nname = "floor"\nlaw = "rigid"\nmu = 0.8\n'
STILL = "[command]\nt_s = [0.0]\nv_x_mps = [0.0]\nv_y_mps = [0.0]\n"


def _scenario(tmp_path, text, name="case"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return str(path)


def test_multibody_drop_touchdown_time(params, tmp_path):
    apex = 0.6123
    path = _scenario(tmp_path, f'duration_s = 0.25\nsensing = "ideal"\n[initial]\napex_height_m = {apex}\n' + STILL + FLOOR)
    result = simulate(params, path, ControllerOff(), plant="multibody", progress=False)
    touchdown = result.log.events_named("touchdown")[0]
    assert abs(touchdown.t - math.sqrt(2 * (apex - params.robot.l0) / params.robot.gravity)) < 1e-9
    assert result.log["closure_residual"].max() < 1e-6


class _SwingingLeg:
    """Sinusoidal hip torques (ZOH at 500 Hz), rotors off: the leg swings in flight (test-only controller)."""

    rate_hz = 500.0

    def reset(self, estimate):
        pass

    def step(self, t, estimate, command):
        tau = 0.08 * np.array([math.sin(9 * t), math.sin(13 * t + 1.0), math.cos(7 * t)])
        return Actuation(tau_m=tau, thrusts=np.zeros(3), diagnostics={})


def test_angular_momentum_conserved_in_flight_while_the_leg_moves(params, tmp_path):
    path = _scenario(
        tmp_path,
        'duration_s = 0.4\nsensing = "ideal"\n[initial]\napex_height_m = 3.0\nvelocity_mps = [0.3, -0.2, 1.0]\n'
        "omega_radps = [0.4, -0.3, 0.6]\nrpy_deg = [5.0, -3.0, 20.0]\n" + STILL + FLOOR,
    )
    result = simulate(params, path, _SwingingLeg(), plant="multibody", progress=False)
    log = result.log
    assert not log.events  # in flight all the time
    assert np.ptp(log["q"], axis=0).min() > 0.1  # every hip swung by more than 0.1 rad
    h = log["h_ang"]  # about the whole-robot CoM, world frame
    assert np.linalg.norm(h[0]) > 1e-3
    assert np.max(np.linalg.norm(h - h[0], axis=1)) < 1e-9
    # The CoM is ballistic, the trunk origin is not (the leg's mass moves relative to the trunk).
    t = log["t"]
    com = log["com"]
    acc = (com[2:] - 2 * com[1:-1] + com[:-2]) / np.diff(t)[0] ** 2  # exact for a parabola
    assert acc == pytest.approx(np.broadcast_to([0.0, 0.0, -params.robot.gravity], acc.shape), abs=1e-6)
    trunk_offset = log["p"] - com
    assert np.ptp(np.linalg.norm(trunk_offset, axis=1)) > 1e-4
    assert log["closure_residual"].max() < 1e-6


def _nearly_massless(params, mass):
    leg = dataclasses.replace(params.robot.leg, upper_link_mass=mass, lower_link_mass=mass, foot_mass=4 * mass)
    return dataclasses.replace(params, robot=dataclasses.replace(params.robot, leg=leg, leg_mass=10 * mass))


def test_nearly_massless_leg_tracks_the_srb_plant(params, tmp_path):
    """Links of 1e-6 kg: over one hop the multibody plant follows the SRB plant (massless leg, armature).

    Both run the leg-only HFA (rotors off: the flight attitude loop's thrust
    chatter would amplify any difference between the plants) and no spin
    friction (the multibody foot link spins relative to the trunk, the SRB
    plant has no foot link); the hop starts tilted, sliding and spinning, so
    it is genuinely 3D. The remaining difference is the leg's 1e-6 kg moving
    relative to the trunk and the integrators'.
    """
    path = _scenario(
        tmp_path,
        'duration_s = 0.74\nsensing = "ideal"\n[initial]\nvelocity_mps = [0.15, -0.1, 0.0]\n'
        "rpy_deg = [1.0, -0.5, 10.0]\nomega_radps = [0.05, 0.05, -0.2]\n" + STILL + FLOOR,
    )
    options = {"spin_friction": False}

    def run(p, plant):
        controller = HFAController(params, propellers_enabled=False)
        return simulate(p, path, controller, plant=plant, progress=False, propellers_enabled=False, plant_options=options).log

    srb = run(params, "srb")
    multibody = run(_nearly_massless(params, 1e-6), "multibody")
    events_srb = [(e.name, e.t) for e in srb.events]
    events_mb = [(e.name, e.t) for e in multibody.events]
    assert [n for n, _ in events_srb] == [n for n, _ in events_mb] == ["touchdown", "liftoff", "touchdown"]
    difference = {name: float(np.max(np.abs(srb[name] - multibody[name]))) for name in ("p", "v", "rpy", "omega", "q", "qd")}
    print("multibody (1e-6 kg links) - SRB, max over one hop:", difference)
    assert difference["p"] < 2e-5 and difference["v"] < 2e-4
    assert difference["rpy"] < 1e-4 and difference["omega"] < 5e-3
    assert difference["q"] < 2e-4 and difference["qd"] < 2e-2
    assert max(abs(a - b) for (_, a), (_, b) in zip(events_srb, events_mb)) < 1e-4
    assert np.ptp(srb["rpy"][:, 0]) > 1e-2 and np.ptp(srb["p_x"]) > 0.02  # the hop is genuinely 3D


def test_hopping_keeps_the_loops_closed(params, tmp_path):
    path = _scenario(tmp_path, 'duration_s = 1.5\nsensing = "ideal"\n' + STILL + FLOOR)
    result = simulate(params, path, HFAController(params), plant="multibody", progress=False)
    log = result.log
    assert len(log.events_named("touchdown")) >= 3 and not result.fell
    assert log["closure_residual"].max() < 1e-6
    # Link masses change the stance: the leg compresses, as on the SRB plant, by tens of mm.
    contact = log["contact_mode"] != 0
    assert 0.01 < float(np.max(params.robot.l0 - log["leg_length"][contact])) < 0.08
