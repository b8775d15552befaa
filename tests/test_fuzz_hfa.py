"""Fuzzing the HFA controller (issue 11, item 5): the seeded C harness over the onboard `hfa_step`, the seeded Python loop, hypothesis.

Contract (`hopopt.codegen.fuzz`): no non-finite output; |tau_m| <= tau_max,
0 <= thrust <= t_max, sum <= T_max (`params.robot.limits`); the fault path
(zero hip torques, T_base / 3 per rotor, `fault = 1`) exactly when the input
is invalid -- a non-finite field, an R that is not a rotation, hip angles
that do not assemble the 3-RSR leg (judged by an independent closed-form
test), on the onboard side also a negative h_des -- plus the documented
overflow guard for finite inputs near 1e308. The controllers are stateful:
both fuzzers run sequences of 16 ticks, each starting with `reset(first
estimate)` (documented in `hopopt.codegen.fuzz`).

Counts: 10^6 vectors through the onboard harness (17 s of C on this
machine, 42 s with the 2 cores shared with other jobs), and 10^5 through the
Python controller, in lockstep with the onboard twin (same fault decisions,
torques and thrusts within 1e-8; 39 s here, 122 s on the loaded cores),
plus the hypothesis properties. `benchmarks/fuzz.py` records the same
counts as JSON. Each checker is
shown to fail: a deliberately wrong limit or tolerance, corrupted outputs,
flipped fault labels, a controller with its attitude check removed.

Regression tests of what the fuzzing found (each failed before the fix):
non-orthonormal R was accepted; encoder angles that do not assemble the leg
faulted only when the clamped FK's singular Jacobian happened to come out
inf (a fifth of them), the rest ran on |J| ~ 1e15 m/rad; |v_z| > 1e154 m/s
gave an infinite E_sys in a normal tick; non-finite QP data were handed to
ProxSuite, which iterated for seconds (2.5 s onboard, 6 s in Python, for
one tick); a faulted flight tick overwrote the held foot target.
"""

from __future__ import annotations

import ctypes
import json
import math
import re
import subprocess
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hopopt.codegen.fuzz import (
    CLASSES,
    FAULT_CODES,
    HARNESS_SOURCE,
    VIOLATIONS,
    FuzzError,
    assembly_margin,
    build_harness,
    harness_arguments,
    orthonormality_error,
    python_fuzz,
    run_harness,
)
from hopopt.codegen.onboard import HFAInputs, OnboardHFA, OnboardHFAController
from hopopt.hfa import HFAController
from hopopt.hfa import controller as controller_module
from hopopt.hfa.allocation import NON_FINITE_DATA, PropellerAllocator, QPStatus, StanceAllocator
from hopopt.hfa.controller import JACOBIAN_LIMIT, ORTHONORMAL_TOLERANCE
from hopopt.interface import Command, StateEstimate
from hopopt.models.so3 import rpy_to_R

ONBOARD_COUNT = 1_000_000
PYTHON_COUNT = 100_000

PROPERTY = settings(
    max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)


# --------------------------------------------------------------------------- #
# Fixtures
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="module")
def library(params):
    """The built onboard library, default build: the exact QP solvers (the per-user cache of OnboardHFAController)."""
    return OnboardHFAController(params).library_path


@pytest.fixture(scope="module")
def harness(library, tmp_path_factory):
    return build_harness(library, tmp_path_factory.mktemp("fuzz"))


@pytest.fixture(scope="module")
def proxsuite_harness(params, tmp_path_factory):
    """The harness against the HFA_SOLVER=proxsuite build (ProxSuite + polish + disk finish; cached beside the default)."""
    return build_harness(OnboardHFAController(params, solver="proxsuite").library_path, tmp_path_factory.mktemp("fuzz_proxsuite"))


def _zero_violations(counts):
    assert counts["total_violations"] == 0, (counts["violations"], counts["examples"])
    assert set(counts["violations"]) <= set(VIOLATIONS)


def _estimate(fields) -> StateEstimate:
    return StateEstimate(**{n: fields[n] for n in ("p", "v", "R", "omega", "q", "qd")})


# --------------------------------------------------------------------------- #
# The onboard harness: 10^6 vectors
# --------------------------------------------------------------------------- #


def test_onboard_fuzz_million_vectors(harness, params):
    """10^6 seeded vectors through hfa_step: no violation, every class, phase and fault code exercised."""
    counts = run_harness(harness, params, count=ONBOARD_COUNT, seed=1)
    _zero_violations(counts)
    assert counts["vectors"] == counts["steps"] == ONBOARD_COUNT
    assert counts["resets"] == ONBOARD_COUNT // 16
    classes = counts["classes"]
    assert sum(c["vectors"] for c in classes.values()) == ONBOARD_COUNT
    assert set(classes) == set(CLASSES)
    for name, c in classes.items():
        assert c["vectors"] > 10_000, name
    # Invalid inputs always fault, plausible ones never; the far class only on unassembled legs.
    for name in ("bad_attitude", "non_finite", "bad_height"):
        assert classes[name]["faults"] == classes[name]["vectors"], name
    assert classes["inside"]["faults"] == 0
    assert 0 < classes["far"]["faults"] < classes["far"]["vectors"] // 5
    codes = counts["fault_codes"]
    for name in ("time", "estimate", "command", "leg_kinematics", "intermediate", "command_height", "attitude"):
        assert codes[name] > 100, name
    assert codes["time_decreased"] == 0 and codes["unknown"] == 0
    # Both phases, many transitions, every QP outcome but the failure (max_iter below).
    assert counts["phases"]["flight"] > 100_000 and counts["phases"]["stance"] > 100_000
    assert counts["touchdowns"] > 50_000 and counts["liftoffs"] > 50_000
    assert counts["stance_qp"]["solved"] > 100_000 and counts["stance_qp"]["skipped"] > 10_000
    assert counts["propeller_qp"]["solved"] > 500_000
    # The bounds were reached, not just respected.
    limits = params.robot.limits
    assert counts["max_abs_tau"] == limits.tau_max and counts["max_thrust"] == limits.t_max and counts["min_thrust"] == 0.0
    assert counts["heap_fallbacks"] == 0
    assert counts["ambiguous"] < 10  # assembly within rounding of the singular boundary: essentially never


@pytest.mark.parametrize(
    "solver, options",
    [("exact", {"propellers_enabled": False}), ("proxsuite", {}), ("proxsuite", {"max_iter": 1})],
    ids=["no-assist", "proxsuite", "proxsuite-max-iter-1"],
)
def test_onboard_fuzz_other_modes(request, params, solver, options):
    """No-assist mode (thrusts 0), the proxsuite build, and it at one ProxSuite iteration (rotor QP failures, fallbacks): the same contract."""
    harness = request.getfixturevalue("harness" if solver == "exact" else "proxsuite_harness")
    counts = run_harness(harness, params, count=100_000, seed=2, **options)
    _zero_violations(counts)
    assert counts["heap_fallbacks"] == 0
    if options.get("propellers_enabled") is False:
        assert counts["propeller_qp"]["disabled"] > 50_000 and counts["max_thrust"] == 0.0
    elif options.get("max_iter") == 1:
        # The stance force does not depend on ProxSuite (the disk finish is exact without it); the rotor QP falls back.
        assert counts["fallbacks"] > 1000
        assert counts["stance_qp"]["failed"] == 0 and counts["propeller_qp"]["failed"] > 1000
    else:
        assert counts["stance_qp"]["solved"] > 10_000 and counts["propeller_qp"]["solved"] > 50_000


def test_harness_is_deterministic_by_seed(harness, params):
    def stable(counts):
        return {k: v for k, v in counts.items() if not k.startswith(("elapsed", "step_us", "slow", "wall"))}

    a, b = (run_harness(harness, params, count=5000, seed=7) for _ in range(2))
    c = run_harness(harness, params, count=5000, seed=8)
    assert stable(a) == stable(b)
    assert stable(a)["classes"] != stable(c)["classes"]


# --------------------------------------------------------------------------- #
# The harness's checks can fail
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(
    "limit, counter",
    [({"tau_max": 1.0}, "tau_out_of_bounds"), ({"t_max": 1.0}, "thrust_out_of_bounds"), ({"T_max": 1.0}, "collective_out_of_bounds")],
)
def test_harness_counts_out_of_range_limits(harness, params, limit, counter):
    """Told a tighter limit than the controller's, the harness counts the ticks that break it."""
    counts = run_harness(harness, params, count=4000, seed=3, **limit)
    assert counts["violations"][counter] > 100
    assert counts["total_violations"] == sum(counts["violations"].values())


def test_harness_counts_corrupted_outputs_and_labels(harness, params):
    n = 5000
    nan = run_harness(harness, params, count=n, seed=4, corrupt="nan-output")
    assert nan["violations"]["non_finite_output"] == n // 10  # every 10th tick
    assert nan["violations"]["tau_out_of_bounds"] == n // 10  # NaN is not within the bound either
    flipped = run_harness(harness, params, count=n, seed=4, corrupt="fault-label")
    wrong = flipped["violations"]["fault_missed"] + flipped["violations"]["fault_spurious"]
    assert 0.95 * n / 10 <= wrong <= n / 10  # (an accepted overflow fault or an ambiguous tick is not flagged)
    assert flipped["violations"]["fault_missed"] > 0 and flipped["violations"]["fault_spurious"] > 0


def test_harness_counts_a_wrong_tolerance(harness, params):
    """An oracle tolerance other than the controller's 1e-4 is caught both ways: missed faults (1e-9), spurious ones (10)."""
    strict = run_harness(harness, params, count=10_000, seed=5, orthonormal_tolerance=1e-9)
    assert strict["violations"]["fault_missed"] > 50 and strict["violations"]["fault_spurious"] == 0
    loose = run_harness(harness, params, count=10_000, seed=5, orthonormal_tolerance=10.0)
    assert loose["violations"]["fault_spurious"] > 50 and loose["violations"]["fault_missed"] == 0


def test_harness_rejects_bad_arguments(harness, params, tmp_path):
    result = subprocess.run([str(harness), "--count", "10"], capture_output=True, text=True)
    assert result.returncode == 2 and "missing" in result.stderr
    args = harness_arguments(params, count=10, seed=0)
    result = subprocess.run([str(harness), *args, "--bogus"], capture_output=True, text=True)
    assert result.returncode == 2 and "unknown argument --bogus" in result.stderr
    with pytest.raises(ValueError, match="count"):
        harness_arguments(params, count=0, seed=0)
    with pytest.raises(ValueError, match="seed"):
        harness_arguments(params, count=1, seed=-1)
    with pytest.raises(ValueError, match="corrupt"):
        harness_arguments(params, count=1, seed=0, corrupt="everything")
    with pytest.raises(TypeError, match="params"):
        harness_arguments("params", count=1, seed=0)
    with pytest.raises(FileNotFoundError, match="not found"):
        build_harness(tmp_path / "libhfa_onboard.so")
    broken = tmp_path / "broken"
    broken.write_text("#!/bin/sh\nexit 3\n")
    broken.chmod(0o755)
    with pytest.raises(FuzzError, match="failed"):
        run_harness(broken, params, count=1, seed=0)


def test_harness_dumps_violating_inputs(harness, library, params, tmp_path):
    """--dump writes the violating ticks' inputs; replayed through the library they break the (wrong) limit again."""
    path = tmp_path / "violations.bin"
    counts = run_harness(harness, params, count=2000, seed=6, tau_max=5.0, dump=path)
    records = np.fromfile(path, dtype=np.float64).reshape(-1, 28)
    assert len(records) == min(100, counts["violating_ticks"]) > 0
    # Replayed alone from a reset (without their sequences' history), most still exceed 5 N m.
    onboard, again = OnboardHFA(library), 0
    for row in records:
        record = HFAInputs.from_buffer_copy(row.tobytes())
        onboard.reset(record)
        _, out = onboard.step(record)
        again += max(abs(x) for x in out.tau_m) > 5.0
    assert again > len(records) // 2


# --------------------------------------------------------------------------- #
# The Python loop: 10^5 vectors, in lockstep with the onboard twin
# --------------------------------------------------------------------------- #


def test_python_fuzz_with_onboard_lockstep(params, library):
    """10^5 seeded vectors through HFAController and hfa_step: no violation, the same fault codes, torques and thrusts to 1e-8."""
    counts = python_fuzz(params, count=PYTHON_COUNT, seed=1, onboard=OnboardHFA(library))
    _zero_violations(counts)
    assert counts["steps"] == PYTHON_COUNT
    lockstep = counts["lockstep"]
    assert lockstep["compared"] == PYTHON_COUNT and lockstep["mismatches"] == 0, counts["examples"]
    assert lockstep["max_difference"] <= 1e-8
    classes = counts["classes"]
    for name in ("bad_attitude", "non_finite"):
        assert classes[name]["faults"] == classes[name]["vectors"] > PYTHON_COUNT // 40, name
    assert classes["inside"]["faults"] == 0 and classes["inside"]["vectors"] > PYTHON_COUNT // 2
    reasons = counts["fault_codes"]
    assert set(reasons) == set(FAULT_CODES) - {"invalid command height", "time decreased", ""} | {"none"}
    assert counts["phases"]["flight"] > PYTHON_COUNT // 10 and counts["phases"]["stance"] > PYTHON_COUNT // 2
    assert counts["touchdowns"] > PYTHON_COUNT // 20 and counts["liftoffs"] > PYTHON_COUNT // 40


def test_python_fuzz_checks_can_fail(params, monkeypatch):
    """A tighter torque bound is counted; a controller without its attitude check misses the bad-R faults."""
    counts = python_fuzz(params, count=1500, seed=3, tau_max=1.0)
    assert counts["violations"]["tau_out_of_bounds"] > 50
    monkeypatch.setattr(controller_module, "_is_rotation", lambda R: True)
    counts = python_fuzz(params, count=800, seed=3)  # (slow: without the check, R of 1e6 reach ProxSuite)
    assert counts["violations"]["fault_missed"] > 20 and counts["classes"]["bad_attitude"]["faults"] < counts["classes"]["bad_attitude"]["vectors"]


def test_python_fuzz_rejects_bad_arguments(params):
    with pytest.raises(ValueError, match="count"):
        python_fuzz(params, count=0)
    with pytest.raises(ValueError, match="sequence_length"):
        python_fuzz(params, count=1, sequence_length=0)
    with pytest.raises(TypeError, match="params"):
        python_fuzz("params", count=1)


# --------------------------------------------------------------------------- #
# Hypothesis: the same contract on drawn inputs
# --------------------------------------------------------------------------- #

def _finite(bound):
    return st.floats(-bound, bound, allow_nan=False, allow_infinity=False)


_any_float = st.one_of(_finite(10.0), _finite(1e6), st.floats(allow_nan=True, allow_infinity=True))


@st.composite
def rotation(draw):
    """A rotation (from a quaternion), a near-rotation (1e-9 off), or any 3 x 3 matrix."""
    kind = draw(st.sampled_from(["rotation", "near", "any"]))
    if kind == "any":
        return np.array(draw(st.lists(_any_float, min_size=9, max_size=9))).reshape(3, 3)
    quat = np.array(draw(st.lists(_finite(1.0), min_size=4, max_size=4)))
    if np.linalg.norm(quat) < 1e-3:
        quat = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = quat / np.linalg.norm(quat)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return R + (1e-9 if kind == "near" else 0.0) * np.arange(9).reshape(3, 3)


@st.composite
def tick(draw):
    """(t, fields) of one tick: plausible or extreme values in every field, NaN/inf allowed."""
    vec = lambda n, elements: np.array(draw(st.lists(elements, min_size=n, max_size=n)))  # noqa: E731
    plausible = draw(st.booleans())
    small = st.one_of(_finite(3.0), st.just(0.0))
    fields = {
        "p": vec(3, small if plausible else _any_float),
        "v": vec(3, small if plausible else _any_float),
        "R": draw(rotation()) if not plausible else rpy_to_R(vec(3, _finite(0.5))),
        "omega": vec(3, small if plausible else _any_float),
        "q": vec(3, st.floats(-0.15, 0.8)) if plausible else vec(3, _any_float),
        "qd": vec(3, small if plausible else _any_float),
        "v_xy_des": vec(2, small if plausible else _any_float),
        "h_des": draw(st.one_of(st.none(), st.floats(1e-3, 1e6))),
    }
    t = draw(st.one_of(st.floats(0.0, 1e3), st.sampled_from([math.nan, math.inf, -math.inf])))
    return t, fields


def _expected_fault(params, t, fields):
    """The contract's fault decision: 0 none, else the fault_code; None when either is right (boundary rounding)."""
    if not math.isfinite(t):
        return 1
    if not all(np.isfinite(fields[n]).all() for n in ("p", "v", "R", "omega", "q", "qd")):
        return 2
    if not np.isfinite(fields["v_xy_des"]).all():
        return 3
    error, det = orthonormality_error(fields["R"])
    if not (error <= ORTHONORMAL_TOLERANCE and det > 0):
        return 8
    margin = float(assembly_margin(params, fields["q"]))
    if not margin >= -1e-12:
        return None if math.isnan(margin) else 4
    return None if margin < 1e-9 else 0


def _check(params, actuation, expected, safe_thrust, finite_inputs_huge):
    limits = params.robot.limits
    tau, thrusts, d = actuation.tau_m, actuation.thrusts, actuation.diagnostics
    assert np.isfinite(tau).all() and np.isfinite(thrusts).all()
    for key, value in d.items():
        if not isinstance(value, str):
            assert np.isfinite(value).all(), key
    assert np.all(np.abs(tau) <= limits.tau_max)
    assert np.all((thrusts >= 0) & (thrusts <= limits.t_max)) and thrusts.sum() <= limits.T_max
    code = FAULT_CODES[d["fault_reason"]]
    assert d["fault"] == int(code > 0)
    if expected is not None and not (finite_inputs_huge and code == 5):
        assert code == expected, (d["fault_reason"], expected)
    if d["fault"]:
        assert np.all(tau == 0.0) and np.all(thrusts == safe_thrust)


@pytest.fixture(scope="module")
def controllers(params):
    """One HFAController per propellers_enabled, reset before every drawn example."""
    return {True: HFAController(params), False: HFAController(params, propellers_enabled=False)}


def _huge(fields) -> bool:
    """Some finite input beyond 1e150: a product of two may overflow (the documented intermediate fault)."""
    values = [np.nan_to_num(fields[n], nan=0.0, posinf=0.0, neginf=0.0) for n in ("p", "v", "omega", "q", "qd", "v_xy_des")]
    return any(np.any(np.abs(v) > 1e150) for v in values) or (fields["h_des"] or 0.0) > 1e150


@PROPERTY
@given(tick())
def test_property_single_tick_from_reset(params, controllers, case):
    t, fields = case
    controller = controllers[True]
    estimate, command = _estimate(fields), Command(v_xy_des=fields["v_xy_des"], h_des=fields["h_des"])
    controller.reset(estimate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        actuation = controller.step(t, estimate, command)
    _check(params, actuation, _expected_fault(params, t, fields), params.robot.limits.T_base / 3.0, _huge(fields))


@PROPERTY
@given(st.lists(tick(), min_size=2, max_size=12), st.booleans())
def test_property_sequences(params, controllers, ticks, propellers):
    """Stateful: a sequence of drawn ticks (clock made non-decreasing), reset once; every tick keeps the contract."""
    controller = controllers[propellers]
    clock = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k, (t, fields) in enumerate(ticks):
            if math.isfinite(t):
                clock += abs(t) * 1e-3  # non-decreasing
                t = clock
            estimate, command = _estimate(fields), Command(v_xy_des=fields["v_xy_des"], h_des=fields["h_des"])
            if k == 0:
                controller.reset(estimate)
            actuation = controller.step(t, estimate, command)
            safe = params.robot.limits.T_base / 3.0 if propellers else 0.0
            _check(params, actuation, _expected_fault(params, t, fields), safe, _huge(fields))


@PROPERTY
@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True).filter(lambda h: not (math.isfinite(h) and h > 0)), st.just(math.nan)))
def test_property_python_command_refuses_invalid_height(h_des):
    """The onboard bad_height class has no Python twin: `Command` raises ValueError for it instead."""
    with pytest.raises(ValueError, match="h_des"):
        Command(h_des=h_des)


# --------------------------------------------------------------------------- #
# Regression tests of the bugs found, both implementations
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="module")
def twins(params, library):
    """The Python controller and its onboard twin (each test resets them before use)."""
    return HFAController(params), OnboardHFAController(params, build_dir=library.parent)


def _both(twins, t, estimate, command=None):
    """One tick from a reset through both controllers: (python, onboard) actuations."""
    command = command or Command()
    out = []
    for controller in twins:
        controller.reset(estimate)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out.append(controller.step(t, estimate, command))
    return out


def _plain(params, **changes):
    from hopopt.models.leg3rsr import Leg3RSR

    q = Leg3RSR(params).ik(np.array([0.0, 0.0, -(params.robot.l0 - 0.03)]))
    fields = dict(p=np.zeros(3), v=np.array([0.0, 0.0, -0.5]), R=rpy_to_R([0.05, -0.03, 0.4]), omega=np.array([0.2, -0.1, 0.0]), q=q, qd=np.zeros(3))
    fields.update(changes)
    return StateEstimate(**fields)


@pytest.mark.parametrize(
    "R, fault",
    [
        (1.01 * rpy_to_R([0.1, 0.2, 0.3]), True),  # scaled
        (-rpy_to_R([0.1, 0.2, 0.3]), True),  # reflection (orthogonal, det -1)
        (rpy_to_R([0.1, 0.2, 0.3]) @ np.diag([1.0, -1.0, 1.0]), True),  # reflection
        (rpy_to_R([0.1, 0.2, 0.3]) + 1e-3 * np.triu(np.ones((3, 3))), True),  # sheared
        (np.zeros((3, 3)), True),
        (1e200 * rpy_to_R([0.1, 0.2, 0.3]), True),  # R^T R overflows
        (rpy_to_R([0.1, 0.2, 0.3]) + 1e-7 * np.ones((3, 3)), False),  # float32-estimator rounding: accepted
        (rpy_to_R([math.pi, 0.0, 0.5]), False),  # upside down is a rotation
    ],
    ids=["scaled", "negated", "mirrored", "sheared", "zero", "huge", "near", "upside-down"],
)
def test_attitude_that_is_not_a_rotation_faults(params, twins, R, fault):
    """Found: any finite R was used as a rotation (one of 1e200 cost 2.5 s onboard). Now refused, not projected."""
    python, onboard = _both(twins, 0.0, _plain(params, R=R))
    for actuation in (python, onboard):
        assert actuation.diagnostics["fault"] == int(fault)
    assert python.diagnostics["fault_reason"] == ("non-orthonormal attitude estimate" if fault else "")
    # (fault_code 8 through the wrapper: its reason string is the C library's own, below)
    np.testing.assert_allclose(python.tau_m, onboard.tau_m, atol=1e-8)
    np.testing.assert_allclose(python.thrusts, onboard.thrusts, atol=1e-8)


def test_fault_reason_strings_are_the_libraries(library):
    lib = ctypes.CDLL(str(library))
    lib.hfa_fault_reason.restype = ctypes.c_char_p
    lib.hfa_fault_reason.argtypes = [ctypes.c_int]
    for reason, code in FAULT_CODES.items():
        assert lib.hfa_fault_reason(code).decode() == reason


def test_unassembled_hip_angles_always_fault(params, twins):
    """Found: of hip angles that do not assemble the 3-RSR, 4 in 5 ran with the clamped FK's |J| ~ 1e15 m/rad and no fault."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-math.pi, math.pi, (4000, 3))
    margin = assembly_margin(params, q)
    unassembled = q[margin < -1e-6][:60]
    assembled = q[margin > 1e-3][:60]
    assert len(unassembled) == 60 and len(assembled) == 60
    planner = HFAController(params).planner
    finite_but_huge = 0
    for angles in unassembled:
        J = planner.leg_state(angles, np.eye(3)).J
        finite_but_huge += bool(np.isfinite(J).all())
        assert not np.max(np.abs(J)) <= 1e13  # singular: >= 1e14 or inf
        python, onboard = _both(twins, 0.0, _plain(params, q=angles))
        assert python.diagnostics["fault_reason"] == onboard.diagnostics["fault_reason"] == "non-finite leg kinematics"
    assert finite_but_huge > 30  # what the old isfinite(J) test let through
    for angles in assembled:
        J = planner.leg_state(angles, np.eye(3)).J
        assert np.max(np.abs(J)) < JACOBIAN_LIMIT
        python, onboard = _both(twins, 0.0, _plain(params, q=angles))
        assert python.diagnostics["fault"] == onboard.diagnostics["fault"] == 0


def test_overflowing_energy_faults_instead_of_reporting_inf(params, twins):
    """Found: |v_z| > 1e154 m/s in stance gave E_sys = inf (and no push) in a normal tick."""
    python, onboard = _both(twins, 0.0, _plain(params, v=np.array([0.0, 0.0, 1e200])))
    for actuation in (python, onboard):
        assert actuation.diagnostics["fault_reason"] == "non-finite intermediate result"
        assert np.isfinite(actuation.diagnostics["E_sys"])
    python, onboard = _both(twins, 0.0, _plain(params, v=np.array([0.0, 0.0, 1e100])))  # large, representable
    assert python.diagnostics["fault"] == onboard.diagnostics["fault"] == 0
    assert python.diagnostics["phase"] == 1 and 1e199 < python.diagnostics["E_sys"] < math.inf


@pytest.mark.parametrize("allocator", ["stance", "propeller"])
def test_non_finite_qp_data_is_not_handed_to_proxsuite(params, allocator):
    """Found: a NaN residual made ProxSuite iterate to max_iter for seconds (6 s in Python for one tick); now it fails at once."""
    R = rpy_to_R([0.1, 0.0, 0.0])
    if allocator == "propeller":
        qp = PropellerAllocator(params)
        result = qp.solve_unchecked(np.array([np.nan, 0.0, 0.0]), R)
    else:
        qp = StanceAllocator(params)
        J = HFAController(params).planner.leg_state(_plain(params).q, R).J
        result = qp.solve_unchecked(50.0, np.array([np.inf, 0.0, 0.0]), np.array([0.0, 0.0, -0.4]), R, J)
    assert result.status == QPStatus.FAILED and result.fallback
    assert result.solver_status == NON_FINITE_DATA and result.iterations == 0


def test_intermediate_fault_keeps_the_held_foot_target(params, twins):
    """Found: a flight tick that faulted on an overflow still overwrote the held foot target with its own."""
    from hopopt.models.leg3rsr import Leg3RSR

    q_flight = Leg3RSR(params).ik(np.array([0.0, 0.0, -(params.robot.l0 + 0.005)]))
    first = _plain(params, q=q_flight, v=np.array([0.4, -0.2, 1.0]))
    bad = _plain(params, q=q_flight, v=np.array([-1.5, 1.0, 1.0]), omega=np.array([1.7e308, 0.0, 0.0]))
    for controller in twins:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            controller.reset(first)
            held = controller.step(0.0, first, Command()).diagnostics["p_foot_des"].copy()
            d = controller.step(0.002, bad, Command()).diagnostics
            assert d["fault_reason"] == "non-finite intermediate result"
            np.testing.assert_array_equal(d["p_foot_des"], held)
            after = controller.step(0.004, first, Command()).diagnostics
            assert after["fault"] == 0 and np.allclose(after["p_foot_des"], held, atol=1e-12)


def test_runtime_constants_are_the_python_ones():
    """hfa_runtime.cpp's attitude tolerance and Jacobian limit are hopopt.hfa.controller's."""
    source = (HARNESS_SOURCE.parent / "hfa_runtime.cpp").read_text()

    def constant(name):
        return float(re.search(rf"constexpr double {name} = (\S+);", source).group(1))

    assert constant("kOrthonormalTolerance") == ORTHONORMAL_TOLERANCE
    assert constant("kJacobianLimit") == JACOBIAN_LIMIT
    header = (HARNESS_SOURCE.parent / "hfa_runtime.hpp").read_text()
    assert re.search(r"#define HFA_FAULT_ATTITUDE 8\b", header)


def test_harness_prints_one_json_object(harness, library, params):
    """The harness prints exactly one JSON object (what benchmarks/fuzz.py stores), naming the library it ran."""
    result = subprocess.run([str(harness), *harness_arguments(params, count=100, seed=0)], capture_output=True, text=True, check=True)
    counts = json.loads(result.stdout)
    assert counts["harness"] == "hfa_fuzz" and counts["vectors"] == 100
    assert counts["fingerprint"] == OnboardHFA(library).fingerprint
    assert counts["solver"] == OnboardHFA(library).solver == "exact"
