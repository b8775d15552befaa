"""hopopt.compiled: the package's one compiled-function cache (C code of CasADi Functions, and built Functions per parameter set).

Equality is math, not timing: every Function family the loops evaluate
(plant steps, HFA planner / phase / allocation data, MPC schedule template,
leg Jacobians and horizon linearization) gives the same numbers compiled and
interpreted on random inputs (to 1e-12; bit for bit where the flags allow,
which is what `-ffp-contract=off` is for), and a closed-loop HFA run is the
same with either.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import subprocess
import sys
import warnings

import casadi as ca
import numpy as np
import pytest

import hopopt.compiled as hc
from hopopt import params as hopopt_params
from hopopt.hfa import HFAController
from hopopt.hfa.planner import HFAPlanner
from hopopt.models._casadi import BufferedFunction
from hopopt.mpc import ConvexMPCController, NMPCController, load_settings
from hopopt.sim import Terrain, simulate
from hopopt.sim.contact import ContactLaw, ContactMode
from hopopt.sim.plant import SRBPlant

HAVE_CC = hc.compiler() is not None
needs_cc = pytest.mark.skipif(not HAVE_CC, reason="no C compiler")

_PARAMS = hopopt_params.load()


@pytest.fixture(autouse=True)
def _jit_on(monkeypatch):
    monkeypatch.delenv("HOPOPT_NO_JIT", raising=False)


def _random_args(function: ca.Function, rng: np.random.Generator, scale: float = 1.0) -> list[ca.DM]:
    return [ca.DM(scale * rng.standard_normal(function.sparsity_in(i).shape)) for i in range(function.n_in())]


def _max_difference(reference: ca.Function, other: ca.Function, rng: np.random.Generator, samples: int, scale: float = 1.0):
    """(max |a - b| / max(1, |a|) over the finite outputs, every NaN/inf where the other has it)."""
    worst, same_pattern = 0.0, True
    for _ in range(samples):
        args = _random_args(reference, rng, scale)
        for a, b in zip(reference.call(args), other.call(args)):
            a, b = np.asarray(a), np.asarray(b)
            same_pattern &= np.array_equal(np.isfinite(a), np.isfinite(b)) and np.array_equal(np.isnan(a), np.isnan(b))
            finite = np.isfinite(a)
            if finite.any():
                worst = max(worst, float(np.max(np.abs(a[finite] - b[finite]) / np.maximum(1.0, np.abs(a[finite])))))
    return worst, same_pattern


def _assert_equal_compiled(function: ca.Function, samples: int, scale: float = 1.0, seed: int = 0):
    fast = hc.compiled(function)
    assert fast is not function and fast.class_name() != function.class_name()
    assert fast.name_in() == function.name_in() and fast.name_out() == function.name_out()
    for i in range(function.n_out()):
        assert fast.sparsity_out(i) == function.sparsity_out(i)
    worst, same_pattern = _max_difference(function, fast, np.random.default_rng(seed), samples, scale)
    assert same_pattern
    assert worst <= 1e-12


# --------------------------------------------------------------------------- #
# Equality, family by family
# --------------------------------------------------------------------------- #


@needs_cc
def test_hfa_functions_compiled_equal_interpreted():
    controller = HFAController(_PARAMS, compiled=False)
    for name, function in controller.functions.items():
        _assert_equal_compiled(function, samples=100, seed=hash(name) % 1000)


@needs_cc
@pytest.mark.parametrize("mode", ["flight", "rigid_stick", "compliant_slip"])
def test_plant_step_functions_compiled_equal_interpreted(mode):
    plant = SRBPlant(_PARAMS, Terrain.flat(ContactLaw("rigid", mu=0.8)).realize(np.random.default_rng(0)))
    symbolic, fast = plant.functions["symbolic"], plant.functions["compiled"]
    key = ContactMode[mode.upper()]
    # The plant's own compiled Function is the one `compiled()` returns for its SX Function.
    assert hc.compiled(symbolic[key]).name() == fast[key].name()
    worst, same_pattern = _max_difference(symbolic[key], fast[key], np.random.default_rng(1), samples=50, scale=0.3)
    assert same_pattern and worst <= 1e-12
    worst, same_pattern = _max_difference(symbolic["kinematics"], fast["kinematics"], np.random.default_rng(2), samples=50, scale=0.3)
    assert same_pattern and worst <= 1e-12


@needs_cc
def test_mpc_problem_data_functions_compiled_equal_interpreted():
    slow = ConvexMPCController(_PARAMS, load_settings(), compiled=False)
    fast = ConvexMPCController(_PARAMS, load_settings())
    _assert_equal_compiled(slow.predictor.template_function, samples=20, scale=0.5)
    for phase in (0, 1):
        # Leg Jacobians at feet near the workspace (and beyond it: clamped IK).
        _assert_equal_compiled(slow._leg_jacobians[phase].function, samples=20, scale=0.2, seed=phase)
        # The horizon linearization: the expanded SX Function against the map of the compiled interval.
        reference, mapped = slow.mpc._lin[phase].function, fast.mpc._lin[phase].function
        assert reference.class_name() == "SXFunction" and mapped.name_in() == reference.name_in()
        worst, same_pattern = _max_difference(reference, mapped, np.random.default_rng(10 + phase), samples=10)
        assert same_pattern and worst <= 1e-12
        # The condensed QP data of the layout (hopopt.mpc.condensed), when the convex MPC evaluates it.
        qp = getattr(slow.mpc, "_qp", {})
        if phase in qp:
            _assert_equal_compiled(qp[phase].function, samples=5, scale=0.3, seed=20 + phase)


# --------------------------------------------------------------------------- #
# The controllers use them
# --------------------------------------------------------------------------- #


def _workspaces(controller) -> list[BufferedFunction]:
    parts = [controller.planner, controller.phase_machine, controller.stance_allocator, controller.propeller_allocator]
    out = [w for part in parts for w in vars(part).values() if isinstance(w, BufferedFunction)]
    return out + list(controller.planner._buffered.values())


@needs_cc
def test_hfa_controller_evaluates_compiled_functions_and_keeps_sx_functions():
    fast, slow = HFAController(_PARAMS), HFAController(_PARAMS, compiled=False)
    assert fast.compiled and not slow.compiled
    assert all(w.function.class_name() == "External" for w in _workspaces(fast))
    assert all(w.function.class_name() == "SXFunction" for w in _workspaces(slow))
    # `functions` (exported, differentiated) are the SX Functions either way, shared per parameter set.
    assert all(f.class_name() == "SXFunction" for f in fast.functions.values())
    assert fast.functions.keys() == slow.functions.keys()


@needs_cc
def test_mpc_controllers_evaluate_compiled_functions():
    settings = load_settings()
    convex = ConvexMPCController(_PARAMS, settings)
    assert convex.compiled
    for buffered in (*convex._leg_jacobians.values(), convex.predictor._template, convex.fsm._buffered):
        assert buffered.function.class_name() == "External"
    for buffered in convex.mpc._lin.values():  # a map of the compiled single interval
        assert buffered.function.class_name() == "MXFunction"
        assert any(buffered.function.instruction_MX(i).is_call() for i in range(buffered.function.n_instructions()))
    slow = ConvexMPCController(_PARAMS, settings, compiled=False)
    for buffered in (*slow._leg_jacobians.values(), *slow.mpc._lin.values(), slow.predictor._template, slow.fsm._buffered):
        assert buffered.function.class_name() == "SXFunction"
    nmpc = NMPCController(_PARAMS, settings, mode="rti")
    assert nmpc.predictor._template.function.class_name() == "External"
    assert not nmpc.nmpc.compile_nlp  # the NLP's own functions: opt-in (compile_nlp=True)


def test_no_jit_environment_turns_every_controller_to_the_interpreter(monkeypatch):
    monkeypatch.setenv("HOPOPT_NO_JIT", "1")
    assert hc.jit_disabled()
    controller = HFAController(_PARAMS)
    assert all(w.function.class_name() == "SXFunction" for w in _workspaces(controller))
    convex = ConvexMPCController(_PARAMS, load_settings())
    assert all(b.function.class_name() == "SXFunction" for b in convex.mpc._lin.values())
    f = controller.functions["hfa_leg_state"]
    assert hc.compiled(f) is f


@pytest.mark.parametrize("bad", [1, None, "yes"])
def test_compiled_option_must_be_a_bool(bad):
    with pytest.raises(TypeError, match="compiled must be a bool"):
        HFAController(_PARAMS, compiled=bad)
    with pytest.raises(TypeError, match="compiled must be a bool"):
        ConvexMPCController(_PARAMS, load_settings(), compiled=bad)


@needs_cc
def test_hfa_closed_loop_is_the_same_compiled_and_interpreted():
    """A short indoor run on the SRB plant: every reproducible signal equal (bit for bit on x86-64 with these flags)."""
    runs = [simulate(_PARAMS, "indoor", HFAController(_PARAMS, compiled=flag), plant="srb", duration=0.6, progress=False) for flag in (False, True)]
    a, b = runs[0].log, runs[1].log
    assert a.reproducible_names == b.reproducible_names
    for name in a.reproducible_names:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        if x.dtype.kind == "f":
            np.testing.assert_allclose(y, x, rtol=0, atol=1e-12, err_msg=name)
        else:
            np.testing.assert_array_equal(y, x, err_msg=name)


# --------------------------------------------------------------------------- #
# The cache itself
# --------------------------------------------------------------------------- #


def _tiny(name="hopopt_test_tiny", c=1.0):
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.sin(x) * c + ca.dot(x, x)], ["x"], ["y"])


@needs_cc
def test_compiled_is_memoized_and_cached_on_disk(tmp_path, monkeypatch, capfd):
    monkeypatch.setenv("HOPOPT_CACHE_DIR", str(tmp_path))
    f = _tiny(c=0.123456789)
    fast = hc.compiled(f)
    assert "compiling hopopt_test_tiny (first use, cached in" in capfd.readouterr().err
    libraries = list((tmp_path / "compiled").glob("hopopt_test_tiny_*.so"))
    assert len(libraries) == 1 and hc.cache_dir() == tmp_path / "compiled"
    assert hc.compiled(f) is fast  # in memory: no code generation
    # An equal Function built again: loaded from disk, silently.
    again = hc.compiled(_tiny(c=0.123456789))
    assert again is not fast and capfd.readouterr().err == ""
    np.testing.assert_array_equal(np.asarray(again([0.1, 0.2, 0.3])), np.asarray(f([0.1, 0.2, 0.3])))
    # Another process finds the library on disk and compiles nothing.
    code = "import casadi as ca, hopopt.compiled as hc\nx = ca.SX.sym('x', 3)\n" \
           "f = ca.Function('hopopt_test_tiny', [x], [ca.sin(x) * 0.123456789 + ca.dot(x, x)], ['x'], ['y'])\n" \
           "print(hc.compiled(f).class_name())"  # fmt: skip
    env = {**os.environ, "HOPOPT_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "External" and "compiling" not in out.stderr


def test_no_compiler_falls_back_with_one_warning(monkeypatch):
    monkeypatch.setattr(hc, "compiler", lambda: None)
    monkeypatch.setattr(hc, "_warned", False)
    f, g = _tiny("hopopt_test_no_cc_a"), _tiny("hopopt_test_no_cc_b")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert hc.compiled(f) is f and hc.compiled(g) is g
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and "no C compiler found" in messages[0] and "\n" not in messages[0]


@needs_cc
def test_failed_compilation_falls_back(monkeypatch, tmp_path):
    monkeypatch.setenv("HOPOPT_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(hc, "compiler", lambda: "false")  # a "compiler" that always fails
    monkeypatch.setattr(hc, "_warned", False)
    f = _tiny("hopopt_test_failing", c=0.5)
    with pytest.warns(RuntimeWarning, match="compiling hopopt_test_failing failed"):
        assert hc.compiled(f) is f
    assert not list((tmp_path / "compiled").glob("*.so"))


def test_disabled_returns_the_function_itself():
    f = _tiny("hopopt_test_disabled")
    assert hc.compiled(f, enabled=False) is f
    with pytest.raises(TypeError):
        hc.compiled("not a function")


# --------------------------------------------------------------------------- #
# Built Functions per parameter set
# --------------------------------------------------------------------------- #


def test_params_key_is_exact_and_ignores_the_file_rows():
    reloaded = hopopt_params.load()
    assert hc.params_key(reloaded) == hc.params_key(_PARAMS)
    nudged = dataclasses.replace(_PARAMS, hfa=dataclasses.replace(_PARAMS.hfa, k_z=math.nextafter(_PARAMS.hfa.k_z, math.inf)))
    assert hc.params_key(nudged) != hc.params_key(_PARAMS)
    inertia = np.array(_PARAMS.robot.inertia)
    inertia[0, 0] *= 1 + 1e-15
    other = dataclasses.replace(_PARAMS, robot=dataclasses.replace(_PARAMS.robot, inertia=inertia))
    assert hc.params_key(other) != hc.params_key(_PARAMS)
    assert hc.params_key(dataclasses.replace(_PARAMS, source_path="elsewhere.toml")) == hc.params_key(_PARAMS)


def test_built_functions_are_shared_by_equal_parameters_only():
    a, b = HFAPlanner(_PARAMS), HFAPlanner(hopopt_params.load())
    assert all(a.functions[name] is b.functions[name] for name in a.functions)
    assert a.functions is not b.functions  # each planner its own dict (and its own workspaces)
    assert a.buffered("hfa_leg_state") is not b.buffered("hfa_leg_state")
    gains = dataclasses.replace(_PARAMS.hfa, joint_kp_flight=2 * _PARAMS.hfa.joint_kp_flight)
    c = HFAPlanner(dataclasses.replace(_PARAMS, hfa=gains))
    assert c.functions["hfa_flight_joint_pd"] is not a.functions["hfa_flight_joint_pd"]
    q_des, q, qd = np.full(3, 0.1), np.zeros(3), np.zeros(3)
    np.testing.assert_allclose(c.flight_joint_torques(q_des, q, qd), np.minimum(2 * a.flight_joint_torques(q_des, q, qd), _PARAMS.robot.limits.tau_max))


def test_built_runs_the_build_once_per_key():
    calls = []

    def build():
        calls.append(1)
        return object()

    first = hc.built("test_kind", "key-1", build)
    assert hc.built("test_kind", "key-1", build) is first and len(calls) == 1
    assert hc.built("test_kind", "key-2", build) is not first and len(calls) == 2


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc")
def test_flags_match_the_onboard_export():
    # No fused multiply-add: the compiled code does the interpreter's IEEE operations (as hopopt.codegen's build).
    assert "-ffp-contract=off" in hc.FLAGS
