"""The multibody plant's compiled step is its Python reference path (`MultibodyPlant(..., reference=True)`).

Equality tests only (the speed is measured by benchmarks/sim_speed.py).
The compiled step (`hopopt.sim.multibody_kernel`) and the reference path
call the same Pinocchio library; they differ by rounding (the closed-loop
response to a foot force from the factorization at hand instead of three
more constraintDynamics calls, Eigen's small solves and products instead of
numpy's). Compared here: single steps from random states in every contact
mode (with and without external forces, on a sloped, noisy, two-patch
terrain), step sequences that exercise the kernel's kept accelerations, the
sample / log / workspace check, and one closed-loop second of `indoor` with
the HFA controller.

On the closed loop: an event is located to the integrator's bracket
(`IntegratorSettings.time_tol`, 1e-10 s by default), and where in the
bracket the root finder stops depends on the last bits of the guard. Any
rounding-level change (even a 1-ulp change of the initial height in the
reference path alone) moves the second touchdown of `indoor` by ~5e-11 s and
the trace after it by ~2e-8 N in the contact force and ~2e-9 rad/s in the
hip rates. The 1e-9 comparison is therefore made with the events located to
1e-13 s; at the default settings the events must agree to 1e-9 s (what the
integrator guarantees) and the trace to 1e-7 of each signal's range.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import pytest

from hopopt.hfa import HFAController
from hopopt.models import so3
from hopopt.models.multibody import MultibodyRobot
from hopopt.sim import ContactLaw, ContactMode, Patch, Terrain, simulate
from hopopt.sim.contact import ContactFrame, HeightNoise
from hopopt.sim.integrator import IntegratorSettings
from hopopt.sim.plant import InitialCondition, MultibodyPlant, make_plant

RIGID = ContactLaw("rigid", mu=0.8)
SOFT = ContactLaw("compliant", mu=0.6, stiffness=3e4, damping=80.0, exponent=1.5)
CONTACT_MODES = (ContactMode.RIGID_STICK, ContactMode.RIGID_SLIP, ContactMode.COMPLIANT_STICK, ContactMode.COMPLIANT_SLIP)


def _terrain():
    """A sloped, noisy compliant pad on a noisy rigid floor (two patches: flight has patch guards too)."""
    pad = Patch("pad", SOFT, x_range=(-0.05, 0.4), y_range=(-0.3, 0.3), height=0.01, slope=0.08, slope_azimuth=0.7,
                noise=HeightNoise(0.003, 0.25))  # fmt: skip
    floor = Patch("floor", RIGID, noise=HeightNoise(0.002, 0.4))
    return Terrain((pad, floor)).realize(np.random.default_rng(3))


@pytest.fixture(scope="module")
def plants(params):
    terrain = _terrain()
    robot = MultibodyRobot(params)
    fast = MultibodyPlant(params, terrain, robot=robot)
    if fast.kernel_unavailable is not None:
        reason = f"the compiled step is unavailable: {fast.kernel_unavailable}"
        if os.environ.get("CI"):
            pytest.fail(f"{reason} (CI has g++ and the pin wheel's headers)")
        pytest.skip(reason)
    return fast, MultibodyPlant(params, terrain, robot=robot, reference=True)


def _random_state(plant, rng):
    """A closed-loop flight state (assembled and projected by `reset`) with random pose, twist, leg and thrusts."""
    leg = plant.leg
    q = leg.ik(np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), rng.uniform(-0.46, -0.36)]))
    initial = InitialCondition(
        p=np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 1.0]), v=rng.normal(0.0, 0.8, 3),
        R=np.asarray(so3.rpy_to_R(rng.normal(0.0, 0.2, 3))), omega=rng.normal(0.0, 1.5, 3), q=q,
        qd=rng.normal(0.0, 3.0, 3), thrust=rng.uniform(0.0, 5.0, 3),
    )  # fmt: skip
    return plant.reset(initial)


def _random_input(plant, rng, external: bool):
    tau_m, thrust_cmd = rng.normal(0.0, 1.5, 3), rng.uniform(0.0, 6.0, 3)
    if not external:
        return plant.pack_input(tau_m, thrust_cmd)
    return plant.pack_input(tau_m, thrust_cmd, F_ext=rng.normal(0.0, 3.0, 3), tau_ext=rng.normal(0.0, 0.2, 3),
                            F_point=rng.normal(0.0, 5.0, 3), r_point=rng.normal(0.0, 0.1, 3))  # fmt: skip


def _in_contact(plant, state, mode, rng):
    """The state in `mode`, its frame latched near the foot (compliant: the foot 2 mm into the pad)."""
    foot, _ = plant._foot_kinematics(state)
    compliant = mode in (ContactMode.COMPLIANT_STICK, ContactMode.COMPLIANT_SLIP)
    patch = 0 if compliant else 1
    normal = np.array([rng.normal(0.0, 0.1), rng.normal(0.0, 0.1), 1.0])
    normal /= np.linalg.norm(normal)
    anchor = foot + (0.002 * normal if compliant else rng.normal(0.0, 1e-4, 3))
    state.mode, state.patch = mode, patch
    state.frame = ContactFrame.at(anchor, normal, patch)
    s_ref = np.cross(normal, rng.normal(size=3))
    state.s_ref = s_ref / np.linalg.norm(s_ref)
    return state


def _assert_same_output(a, b, what):
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-12, err_msg=f"{what}: x")
    np.testing.assert_allclose(a.guards, b.guards, rtol=1e-9, atol=1e-9, err_msg=f"{what}: guards")
    np.testing.assert_allclose(a.aux, b.aux, rtol=1e-9, atol=1e-9, err_msg=f"{what}: aux")


@pytest.mark.parametrize("mode", (ContactMode.FLIGHT, *CONTACT_MODES), ids=lambda m: m.name.lower())
@pytest.mark.parametrize("external", (False, True), ids=("rotors", "external"))
def test_compiled_step_is_the_reference_step_from_random_states(plants, mode, external):
    fast, ref = plants
    rng = np.random.default_rng(100 * int(mode) + external)
    for trial in range(8):
        state = _random_state(ref, rng)
        if mode is not ContactMode.FLIGHT:
            state = _in_contact(ref, state, mode, rng)
        u = _random_input(ref, rng, external)
        for h in (0.0, ref.max_step(state), 0.37 * ref.max_step(state)):
            a, b = fast.step(state, u, h), ref.step(state, u, h)
            assert a.guards.shape == b.guards.shape and a.aux.shape == b.aux.shape
            _assert_same_output(a, b, f"{mode.name} trial {trial} h={h}")
        assert np.array_equal(fast._contact_force(state, u), fast.step(state, u, 0.0).aux[0:3])


@pytest.mark.parametrize("mode", (ContactMode.FLIGHT, *CONTACT_MODES), ids=lambda m: m.name.lower())
def test_step_sequences_with_changing_inputs_and_in_place_edits(plants, mode):
    """Accepted steps (the kernel reuses the end point's accelerations), new inputs, an in-place velocity edit."""
    fast, ref = plants
    rng = np.random.default_rng(7 + int(mode))
    state = _random_state(ref, rng)
    if mode is not ContactMode.FLIGHT:
        state = _in_contact(ref, state, mode, rng)
    inputs = [_random_input(ref, rng, external=i % 3 == 2) for i in range(4)]
    for k in range(24):
        u = inputs[(k // 3) % len(inputs)]
        if k == 11:
            state.x[ref.nq : ref.nq + ref.nv] += rng.normal(0.0, 1e-3, ref.nv)  # as an impulse does, in place
        h = ref.max_step(state) * (0.5 if k % 5 == 4 else 1.0)
        a, b = fast.step(state, u, h), ref.step(state, u, h)
        _assert_same_output(a, b, f"{mode.name} step {k}")
        ref.accept(state, b)  # both continue from the reference path's end point


def test_sample_log_and_workspace_check_are_the_reference_paths(plants):
    fast, ref = plants
    rng = np.random.default_rng(11)
    for _ in range(10):
        state = _random_state(ref, rng)
        a, b = fast.state_vector(state), ref.state_vector(state)
        for name in ("p", "v", "R", "omega", "q", "qd"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-14, err_msg=name)
        np.testing.assert_allclose(fast.log_vector(state), ref.log_vector(state), rtol=0, atol=1e-13)
        assert fast.check(state) == ref.check(state) is None
        ta, tb = fast.true_state(state), ref.true_state(state)
        for name in ("p", "v", "R", "omega", "q", "qd", "thrust", "p_foot", "foot", "foot_velocity", "f_c"):
            np.testing.assert_allclose(getattr(ta, name), getattr(tb, name), rtol=0, atol=1e-12, err_msg=name)
        # The sample follows in-place edits of the state (it is kept by value, not by identity).
        state.x[0] += 0.25
        assert fast.state_vector(state).p[0] == pytest.approx(ref.state_vector(state).p[0], abs=1e-15)
    # Outside the workspace and non-finite, both say so.
    state = _random_state(ref, rng)
    nq = ref.nq
    state.x[ref.hip_q] = [2.5, 2.5, 2.5]  # all three upper links up: the loops cannot close below the hips
    assert fast.check(state) == ref.check(state)
    state.x[nq + 1] = math.nan
    assert fast.check(state) == ref.check(state) == "plant: non-finite state"


def _run(params, reference: bool, settings: IntegratorSettings | None = None):
    return simulate(params, "indoor", HFAController(params), plant="multibody", duration=1.0, progress=False,
                    plant_options={"reference": reference}, integrator_settings=settings)  # fmt: skip


def _range(values: np.ndarray) -> float:
    finite = np.abs(values[np.isfinite(values)])
    return max(1.0, float(finite.max()) if finite.size else 0.0)


def _compare_runs(fast, ref, event_tol: float, signal_tol):
    assert [(e.name, e.mode_from, e.mode_to) for e in fast.events] == [(e.name, e.mode_from, e.mode_to) for e in ref.events]
    assert len(ref.events) >= 4  # two hops: touchdown, liftoff, touchdown, liftoff
    for ea, eb in zip(fast.events, ref.events):
        assert abs(ea.t - eb.t) <= event_tol, (ea, eb)
    names = ref.log.reproducible_names
    assert fast.log.reproducible_names == names
    for name in names:
        a, b = fast.log[name], ref.log[name]
        assert a.shape == b.shape, name
        if a.dtype.kind != "f":
            assert np.array_equal(a, b), name
            continue
        tol = signal_tol(b)
        np.testing.assert_allclose(a, b, rtol=0, atol=tol, equal_nan=True, err_msg=name)


def test_closed_loop_second_is_the_reference_paths_to_1e9(params, plants):
    """One second of `indoor` with the HFA controller, events located to 1e-13 s: every signal to 1e-9."""
    fast = _run(params, reference=False, settings=IntegratorSettings(time_tol=1e-13))
    ref = _run(params, reference=True, settings=IntegratorSettings(time_tol=1e-13))
    _compare_runs(fast, ref, event_tol=1e-12, signal_tol=lambda b: 1e-9)


def test_closed_loop_second_at_the_default_settings(params, plants):
    """The same second at the default event bracket (1e-10 s): events to 1e-9 s, signals to 1e-7 of their range."""
    fast = _run(params, reference=False)
    ref = _run(params, reference=True)
    assert fast.meta["integrator"]["steps"] == ref.meta["integrator"]["steps"]
    _compare_runs(fast, ref, event_tol=1e-9, signal_tol=lambda b: 1e-7 * _range(b))


def test_reference_option_and_the_fallback(params, monkeypatch):
    terrain = _terrain()
    with pytest.raises(TypeError, match="reference must be a bool"):
        MultibodyPlant(params, terrain, reference=1)
    assert make_plant("multibody", params, terrain, reference=True)._kernel is None
    # Without the compiled step (HOPOPT_NO_JIT, as without a compiler) the plant warns and runs the reference path.
    import hopopt.sim.multibody_plant as module

    monkeypatch.setenv("HOPOPT_NO_JIT", "1")
    monkeypatch.setattr(module, "_warned_unavailable", False)
    with pytest.warns(UserWarning, match="compiled step is unavailable"):
        plant = MultibodyPlant(params, terrain)
    assert plant._kernel is None and "HOPOPT_NO_JIT" in plant.kernel_unavailable
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MultibodyPlant(params, terrain)  # warned once per process
