"""The onboard twin (`hopopt.codegen`): export + build once, then the built `hfa_step` against the Python `HFAController`.

The library is built once per session (ProxSuite's headers take ~30 s to
compile). The main check replays > 4000 controller inputs -- random states
of both phases (a warm-started chain and independent cold starts), a hop
recorded from the simulator, fault inputs, QP failures (max_iter = 1), the
no-assist mode and a tilted R_des -- through the Python controller and the
built binary and bounds every difference of torques and thrusts by 1e-8.

Two builds: the default one ("exact": the small exact solvers of
runtime/hfa_disk_qp.hpp and hfa_small_qp.hpp) and the HFA_SOLVER=proxsuite
one (the Python controller's own sequence: ProxSuite, the polish, the disk
finish). The Python controller runs in this process on the ProxSuite build
its package selects for the CPU (AVX512 / AVX2 / portable); the onboard
library is compiled portable (no FMA). ProxSuite's iterates differ between
its builds (the rotor QP's collective thrust, curvature 2 lambda = 2e-6,
differed by 2e-4 N before the polish), so agreement to 1e-8 rests on exact
QP solutions on every side -- the polish and the disk finish in Python and
the proxsuite build, the exact solvers in the default build -- a
deterministic function of the QP data, which are bit-identical (generated
code, no FMA). The ProxSuite-specific runs (one iteration: failures and
fallbacks; eps_abs = 1: the polish's corrections) use the proxsuite build;
the two builds agree with each other to 1e-9 on the whole replay suite.
"""

from __future__ import annotations

import math
import re
import shlex
import subprocess
import warnings

import numpy as np
import proxsuite
import pytest

from hopopt import params as params_module
from hopopt.codegen import (
    FUNCTION_NAMES,
    BuildResult,
    OnboardHFA,
    OnboardHFAController,
    build_onboard,
    codegen_main,
    export_onboard,
    fingerprint,
)
from hopopt.codegen.onboard import inputs_record, read_outputs_file, write_inputs_file
from hopopt.hfa import DIAGNOSTIC_KEYS, HFAController, HFAPlanner, QPStatus
from hopopt.hfa.allocation import (
    EPS_ABS,
    POLISH_DUAL_TOLERANCE,
    POLISH_INDEPENDENCE_TOLERANCE,
    INFEASIBILITY_TOLERANCE,
    POLISH_PRIMAL_TOLERANCE,
)
from hopopt.interface import Command, Controller, StateEstimate
from hopopt.models.so3 import exp_np, rpy_to_R

TOLERANCE = 1e-8  # N m and N: the acceptance bound on torques and thrusts

DISCRETE_KEYS = (
    "phase", "touchdown", "liftoff", "stance_qp_status", "propeller_qp_status", "torque_bound_active",
    "friction_bound_active", "thrust_bound_active", "moment_saturated", "f_cz_scaled", "fault", "fault_reason", "fallback",
    "polish_failed",
)
TIME_KEYS = ("wall_solve_time_us", "wall_stance_qp_time_us", "wall_propeller_qp_time_us", "wall_step_time_us")

# --------------------------------------------------------------------------- #
# Fixtures: the build and the input sequences
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="session")
def onboard_build(tmp_path_factory, params) -> BuildResult:
    """The default build (the exact QP solvers)."""
    folder = tmp_path_factory.mktemp("onboard")
    exported = export_onboard(params, folder)
    assert exported.functions == FUNCTION_NAMES
    return build_onboard(folder)


@pytest.fixture(scope="session")
def proxsuite_build(tmp_path_factory, params) -> BuildResult:
    """The HFA_SOLVER=proxsuite build (ProxSuite + polish + disk finish)."""
    folder = tmp_path_factory.mktemp("onboard_proxsuite")
    export_onboard(params, folder)
    return build_onboard(folder, solver="proxsuite")


def _random_estimate(rng, leg, l0, stance: bool) -> StateEstimate:
    """A plausible estimate: compressed leg (stance) or just extended (flight), tilted trunk, random rates."""
    while True:
        length = rng.uniform(l0 - 0.085, l0 - 0.022) if stance else rng.uniform(l0 + 0.0005, l0 + 0.01)
        direction = np.array([*rng.normal(0.0, 0.12, 2), -1.0])
        p_foot = length * direction / np.linalg.norm(direction)
        if leg.reachable(p_foot):
            break
    tilt = rng.choice([0.05, 0.2, 0.5])
    R = rpy_to_R([0.0, 0.0, rng.uniform(-math.pi, math.pi)]) @ exp_np(np.array([*rng.normal(0.0, tilt, 2), 0.0]))
    # In stance, half the ticks rise fast (late stance): mid-stance pushes mostly hit the torque limit (no QP).
    if stance:
        v_z = rng.uniform(1.2, 3.0) if rng.random() < 0.5 else rng.uniform(-2.5, 2.5)
    else:
        v_z = rng.uniform(-3.0, 3.0)
    return StateEstimate(
        p=rng.normal(0.0, 1.0, 3),
        v=np.array([*rng.normal(0.0, 0.8, 2), v_z]),
        R=R,
        omega=rng.normal(0.0, 1.5, 3),
        q=leg.ik(p_foot),
        qd=rng.normal(0.0, 2.0, 3),
    )


def _random_command(rng) -> Command:
    return Command(v_xy_des=rng.uniform(-1.5, 1.5, 2), h_des=None if rng.random() < 0.5 else rng.uniform(0.55, 0.85))


@pytest.fixture(scope="module")
def random_events(params, leg):
    """1200 random ticks in blocks of 25 alternating compressed / extended legs (warm-started chain)."""
    rng = np.random.default_rng(7)
    l0 = params.robot.l0
    events = []
    for k in range(1200):
        events.append(("step", 0.002 * (k + 1), _random_estimate(rng, leg, l0, stance=(k // 25) % 2 == 1), _random_command(rng)))
    return events


@pytest.fixture(scope="module")
def cold_events(params, leg):
    """600 independent random ticks, each from a reset (cold QPs, phase from the leg length)."""
    rng = np.random.default_rng(11)
    l0 = params.robot.l0
    events = []
    for k in range(600):
        estimate = _random_estimate(rng, leg, l0, stance=bool(rng.random() < 0.6))
        events += [("reset", estimate), ("step", 0.002 * (k + 1), estimate, _random_command(rng))]
    return events


class _Recorder:
    """Controller wrapper that records what the simulator hands the controller."""

    def __init__(self, controller):
        self.controller = controller
        self.rate_hz = controller.rate_hz
        self.events = []

    def reset(self, estimate):
        self.events.append(("reset", estimate))
        self.controller.reset(estimate)

    def step(self, t, estimate, command):
        self.events.append(("step", t, estimate, command))
        return self.controller.step(t, estimate, command)


@pytest.fixture(scope="module")
def hop_events(params):
    """The inputs the Python HFA sees along a simulated run (indoor scenario, SRB plant, realistic sensing)."""
    from hopopt.sim import load_scenario, simulate

    recorder = _Recorder(HFAController(params))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        simulate(params, load_scenario("indoor"), recorder, duration=2.5, progress=False)
    return recorder.events


@pytest.fixture(scope="module")
def fault_events(params, leg):
    """Normal ticks interleaved with every fault input of the Python controller."""
    rng = np.random.default_rng(3)
    l0 = params.robot.l0
    # A joint configuration whose forward kinematics is not finite (collinear knees).
    search = np.random.default_rng(0)
    planner = HFAPlanner(params)
    for _ in range(20000):
        q_bad = search.uniform(-4.0, 4.0, 3)
        state = planner.leg_state(q_bad, np.eye(3))
        if not (np.isfinite(state.l) and np.isfinite(state.J).all()):
            break
    else:
        raise AssertionError("no joint configuration with non-finite leg kinematics found")
    events, t = [], 0.0

    def normal(stance):
        nonlocal t
        t += 0.002
        events.append(("step", t, _random_estimate(rng, leg, l0, stance), _random_command(rng)))

    def faulty(**changes):
        nonlocal t
        t += 0.002
        base = _random_estimate(rng, leg, l0, stance=bool(rng.random() < 0.5))
        fields = {name: getattr(base, name) for name in ("p", "v", "R", "omega", "q", "qd")}
        step_t = changes.pop("t", t)
        command = changes.pop("command", _random_command(rng))
        for name, value in changes.items():
            fields[name] = value
        events.append(("step", step_t, StateEstimate(**fields), command))

    for _ in range(3):
        normal(True)
    bad = np.array([np.nan, 0.0, 0.0])
    for kind in range(12):
        if kind == 0:
            faulty(t=math.nan)
        elif kind == 1:
            faulty(t=math.inf)
        elif kind in (2, 3, 4, 5, 6, 7):
            name = ("p", "v", "R", "omega", "q", "qd")[kind - 2]
            faulty(**{name: np.full((3, 3), np.nan) if name == "R" else bad})
        elif kind == 8:
            faulty(command=Command(v_xy_des=np.array([math.inf, 0.0])))
        elif kind == 9:
            faulty(q=q_bad)
        elif kind == 10:
            # Finite but overflowing rates: the flight attitude law gives inf/NaN moments.
            flight = _random_estimate(rng, leg, l0, stance=False)
            t += 0.002
            events.append(("step", t, StateEstimate(p=flight.p, v=flight.v, R=flight.R, omega=np.full(3, 1e308), q=flight.q, qd=flight.qd), Command()))
        else:
            faulty(v=np.array([0.0, math.inf, 0.0]))
        for _ in range(4):
            normal(bool(kind % 2))
    return events


def _replay(controller, events):
    outputs = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for event in events:
            if event[0] == "reset":
                controller.reset(event[1])
            else:
                a = controller.step(*event[1:])
                outputs.append((a.tau_m, a.thrusts, a.diagnostics))
    return outputs, sum(issubclass(w.category, RuntimeWarning) for w in caught)


def _compare(python_outputs, onboard_outputs, label):
    """Largest torque/thrust difference; discrete diagnostics must agree, continuous ones to 1e-8 relative."""
    assert len(python_outputs) == len(onboard_outputs)
    worst = 0.0
    for k, ((tau_py, t_py, d_py), (tau_ob, t_ob, d_ob)) in enumerate(zip(python_outputs, onboard_outputs)):
        assert set(d_ob) == set(DIAGNOSTIC_KEYS)
        worst = max(worst, float(np.max(np.abs(tau_py - tau_ob))), float(np.max(np.abs(t_py - t_ob))))
        for key in DISCRETE_KEYS:
            assert d_py[key] == d_ob[key], f"{label} tick {k}: {key} {d_py[key]!r} != {d_ob[key]!r}"
        for key in DIAGNOSTIC_KEYS:
            if key in DISCRETE_KEYS or key in TIME_KEYS or key.endswith("iterations"):
                continue
            a, b = np.asarray(d_py[key], dtype=float), np.asarray(d_ob[key], dtype=float)
            scale = max(1.0, float(np.max(np.abs(a))))
            assert np.all(np.abs(a - b) <= TOLERANCE * scale), f"{label} tick {k}: {key} {a} != {b}"
    return worst


# --------------------------------------------------------------------------- #
# Equivalence
# --------------------------------------------------------------------------- #


def test_onboard_step_matches_python_controller(
    onboard_build, proxsuite_build, params, random_events, cold_events, hop_events, fault_events
):
    """> 4000 ticks through HFAController (default ProxSuite build) and both built hfa_step: torques and thrusts within 1e-8."""
    runs = [
        (onboard_build, {}, random_events),
        (onboard_build, {}, cold_events),
        (onboard_build, {}, hop_events),
        (onboard_build, {}, fault_events),
        # One ProxSuite iteration: propeller QPs fail -> fallbacks, cold restarts (the stance stays exact).
        (proxsuite_build, {"max_iter": 1}, random_events[:400]),
        (onboard_build, {"propellers_enabled": False}, hop_events[:500]),
        (onboard_build, {"roll_pitch_des": (0.05, -0.03)}, random_events[400:800]),
        (proxsuite_build, {}, random_events[800:]),
    ]
    total, worst = 0, 0.0
    statuses, onboard_statuses = [], []
    for build, options, events in runs:
        python_outputs, python_warnings = _replay(HFAController(params, **options), events)
        controller = OnboardHFAController(params, build_dir=build.out_dir, solver=build.solver, **options)
        onboard_outputs, onboard_warnings = _replay(controller, events)
        label = f"run {build.solver} {options or 'default'}"
        worst = max(worst, _compare(python_outputs, onboard_outputs, label))
        assert python_warnings == onboard_warnings  # one RuntimeWarning per controller on its first fault
        total += len(onboard_outputs)
        statuses += [d for _, _, d in python_outputs]
        onboard_statuses += [d for _, _, d in onboard_outputs]
    assert total >= 4000
    assert worst <= TOLERANCE, f"largest torque/thrust difference {worst:.3e} (ProxSuite module {proxsuite.proxqp.dense.QP.__module__})"
    # Every solved QP was polished on both sides (the agreement rests on it).
    assert not any(d["polish_failed"] for d in statuses + onboard_statuses)
    # The sequences exercise every branch: both phases and events, every QP outcome, every bound, every fault.
    count = lambda key, value: sum(d[key] == value for d in statuses)  # noqa: E731
    assert count("phase", 1) > 800 and count("phase", 0) > 800
    assert count("touchdown", 1) > 20 and count("liftoff", 1) > 20
    # (SKIPPED: zero vertical force only; a scaled vertical force is still allocated by the QP.)
    assert count("stance_qp_status", QPStatus.SOLVED) > 200 and count("stance_qp_status", QPStatus.SKIPPED) >= 1
    assert count("f_cz_scaled", 1) > 50
    # The stance QP no longer fails with ProxSuite (the disk finish is exact without it): only the rotor QP does.
    assert count("stance_qp_status", QPStatus.FAILED) == 0 and count("propeller_qp_status", QPStatus.FAILED) > 10
    assert count("propeller_qp_status", QPStatus.DISABLED) > 100
    for key in ("torque_bound_active", "friction_bound_active", "thrust_bound_active", "moment_saturated", "f_cz_scaled", "fallback"):
        assert count(key, 1) > 5, key
    reasons = {d["fault_reason"] for d in statuses}
    assert reasons >= {
        "non-finite time", "non-finite state estimate", "non-finite command velocity",
        "non-finite leg kinematics", "non-finite intermediate result",
    }


def test_exact_and_proxsuite_builds_agree_on_the_replay_suite(
    onboard_build, proxsuite_build, params, random_events, cold_events, hop_events, fault_events
):
    """The default build's exact solvers against the ProxSuite + polish (+ disk finish) build: every output to 1e-9."""
    assert OnboardHFA(onboard_build.library).solver == "exact" and OnboardHFA(proxsuite_build.library).solver == "proxsuite"
    worst = 0.0
    for options in ({}, {"propellers_enabled": False}):
        for events in (random_events, cold_events, hop_events, fault_events):
            exact, _ = _replay(OnboardHFAController(params, build_dir=onboard_build.out_dir, **options), events)
            reference, _ = _replay(OnboardHFAController(params, build_dir=proxsuite_build.out_dir, solver="proxsuite", **options), events)
            for (tau_a, t_a, d_a), (tau_b, t_b, d_b) in zip(exact, reference):
                worst = max(worst, float(np.max(np.abs(tau_a - tau_b))), float(np.max(np.abs(t_a - t_b))))
                for key in DISCRETE_KEYS:
                    assert d_a[key] == d_b[key], key
                for key in ("f_c_cmd", "tau_leg_alloc", "tau_res", "tau_rotor"):
                    assert np.max(np.abs(d_a[key] - d_b[key])) <= 1e-9 * max(1.0, float(np.max(np.abs(d_b[key])))), key
    assert worst <= 1e-9, worst


def test_fault_ticks_send_the_safe_actuation(onboard_build, params, fault_events):
    """A fault tick sends zero hip torques and T_base / 3 per rotor (0 without assist), and the machine recovers."""
    for propellers in (True, False):
        controller = OnboardHFAController(params, build_dir=onboard_build.out_dir, propellers_enabled=propellers)
        outputs, warned = _replay(controller, fault_events)
        faults = [(tau, thrust, d) for tau, thrust, d in outputs if d["fault"]]
        assert len(faults) == 12 and warned == 1
        safe = params.robot.limits.T_base / 3.0 if propellers else 0.0
        for tau, thrust, d in faults:
            np.testing.assert_array_equal(tau, np.zeros(3))
            np.testing.assert_array_equal(thrust, np.full(3, safe))
            assert d["stance_qp_status"] == QPStatus.NOT_RUN
        # Normal ticks after the faults act again (non-zero torques somewhere).
        assert any(np.abs(tau).max() > 0 for tau, _, d in outputs[-4:] if not d["fault"])


def test_polished_twin_does_not_depend_on_the_solver_tolerance(proxsuite_build, params, cold_events):
    """The proxsuite twin at eps_abs = 1 (ProxSuite stops far from the optimum) against Python at the default 1e-9, 600 cold ticks.

    Without the polish the rotor QP's collective alone would be off by up to
    eps_abs / (2 lambda); polished, both give the exact optimum, so torques
    and thrusts agree to the same 1e-8. At this tolerance ProxSuite often
    misreads the active set, so this runs the polish's correction steps
    (dropping wrong-signed rows, Goldfarb-Idnani additions) and the disk
    finish's wrong-hint path in C++.
    """
    python = HFAController(params)
    onboard = OnboardHFAController(params, build_dir=proxsuite_build.out_dir, solver="proxsuite", eps_abs=1.0)
    python_outputs, _ = _replay(python, cold_events)
    onboard_outputs, _ = _replay(onboard, cold_events)
    solved = sum(d["stance_qp_status"] == QPStatus.SOLVED for _, _, d in onboard_outputs)
    assert solved > 50
    assert _compare(python_outputs, onboard_outputs, "eps_abs 1 vs 1e-9") <= TOLERANCE


def test_polish_constants_are_the_python_ones(proxsuite_build):
    """hfa_proxsuite_qp.hpp's polish tolerances and hfa_small_qp.hpp's are hopopt.hfa.allocation's."""
    source = (proxsuite_build.out_dir / "hfa_proxsuite_qp.hpp").read_text()
    small = (proxsuite_build.out_dir / "hfa_small_qp.hpp").read_text()

    def constant(name, text=source):
        return float(re.search(rf"constexpr double {name} = (\S+);", text).group(1))

    assert constant("kPolishPrimalTolerance") == POLISH_PRIMAL_TOLERANCE == constant("kSmallPrimalTolerance", small)
    assert constant("kPolishDualTolerance") == POLISH_DUAL_TOLERANCE == constant("kSmallDualTolerance", small)
    assert constant("kPolishIndependenceTolerance") == POLISH_INDEPENDENCE_TOLERANCE == constant("kSmallIndependenceTolerance", small)
    assert constant("kInfeasibilityTolerance") == INFEASIBILITY_TOLERANCE


def test_time_going_backwards_raises_like_python(onboard_build, params, random_events):
    python = HFAController(params)
    onboard = OnboardHFAController(params, build_dir=onboard_build.out_dir)
    _, t, estimate, command = random_events[0]
    for controller in (python, onboard):
        controller.step(t, estimate, command)
        controller.step(t, estimate, command)  # equal times are fine
        with pytest.raises(ValueError, match="must not decrease"):
            controller.step(t - 0.002, estimate, command)


# --------------------------------------------------------------------------- #
# Real-time properties: no heap allocation after init
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("solver", ["exact", "proxsuite"])
def test_no_heap_allocation_after_init(request, solver, tmp_path, random_events, hop_events, fault_events):
    """hfa_replay counts every malloc/calloc/realloc/aligned_alloc/posix_memalign/operator new during hfa_step/hfa_reset."""
    build = request.getfixturevalue("onboard_build" if solver == "exact" else "proxsuite_build")
    records = [inputs_record(*event[1:]) for event in random_events + hop_events + fault_events if event[0] == "step"]
    for k, record in enumerate(records):  # one increasing clock over the concatenated sequences
        record.t = 0.002 * (k + 1) if math.isfinite(record.t) else record.t
    source = tmp_path / "inputs.bin"
    write_inputs_file(source, records)
    # --eps-abs 1: ProxSuite stops early and the polish takes its correction steps (proxsuite build).
    for extra in ([], ["--reset-every", "97"], ["--max-iter", "1"], ["--eps-abs", "1.0"], ["--no-propellers"]):
        target = tmp_path / "outputs.bin"
        result = subprocess.run([str(build.replay), str(source), str(target), *extra], capture_output=True, text=True)
        assert result.returncode == 0, result.stderr
        stats = dict(item.split("=") for item in result.stdout.split())
        assert int(stats["steps"]) == len(records)
        assert int(stats["init_allocations"]) > 0  # the counters see the workspace's allocations at init
        assert int(stats["step_allocations"]) == 0, (extra, result.stdout)
        assert int(stats["errors"]) == 0
        outputs = read_outputs_file(target)
        assert all(o.heap_allocations == 0 for o in outputs)
    # The standalone driver computes what the library computes (same objects, no Python in between).
    library = OnboardHFA(build.library, propellers_enabled=False)
    library.reset(records[0])
    for record, replayed in zip(records, outputs):
        _, out = library.step(record)
        assert out.tau_m[:] == replayed.tau_m[:] and out.thrusts[:] == replayed.thrusts[:]
        assert out.stance_qp_iterations == replayed.stance_qp_iterations
    stats = library.memory_stats()
    assert stats.arena_in_use_bytes == 0 and stats.heap_fallbacks == 0
    if solver == "proxsuite":
        # ProxSuite's solver temporaries went to the arena: used, released after each step, never overflowed.
        assert 0 < stats.arena_high_water_bytes < stats.arena_capacity_bytes
    else:
        assert stats.arena_high_water_bytes == 0  # the exact solvers make no temporaries at all


# --------------------------------------------------------------------------- #
# API, export and build
# --------------------------------------------------------------------------- #


def test_controller_protocol_and_diagnostics(onboard_build, params, hop_events):
    controller = OnboardHFAController(params, build_dir=onboard_build.out_dir)
    assert isinstance(controller, Controller) and controller.rate_hz == params.hfa.rate_hz
    event = next(e for e in hop_events if e[0] == "step")
    actuation = controller.step(*event[1:])
    assert tuple(actuation.diagnostics) == DIAGNOSTIC_KEYS
    limits = params.robot.limits
    assert np.all(np.abs(actuation.tau_m) <= limits.tau_max) and np.all((actuation.thrusts >= 0) & (actuation.thrusts <= limits.t_max))
    assert isinstance(actuation.diagnostics["phase"], int) and isinstance(actuation.diagnostics["fault_reason"], str)
    assert actuation.diagnostics["wall_step_time_us"] > 0


def test_constructor_rejects_bad_arguments(onboard_build, params):
    folder = onboard_build.out_dir
    with pytest.raises(TypeError, match="params"):
        OnboardHFAController("params", build_dir=folder)
    with pytest.raises(TypeError, match="propellers_enabled"):
        OnboardHFAController(params, build_dir=folder, propellers_enabled=1)
    with pytest.raises(ValueError, match="roll_pitch_des"):
        OnboardHFAController(params, build_dir=folder, roll_pitch_des=(2.0, 0.0))
    with pytest.raises(ValueError, match="eps_abs"):
        OnboardHFAController(params, build_dir=folder, eps_abs=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        OnboardHFAController(params, build_dir=folder, max_iter=0)
    with pytest.raises(ValueError, match="solver must be one of 'exact', 'proxsuite'"):
        OnboardHFAController(params, build_dir=folder, solver="osqp")
    # A folder built with the other solver is refused, naming both.
    with pytest.raises(ValueError, match="solver='exact', not 'proxsuite'"):
        OnboardHFAController(params, build_dir=folder, solver="proxsuite")
    with pytest.raises(ValueError, match="solver must be one of"):
        build_onboard(folder, solver="fast")
    controller = OnboardHFAController(params, build_dir=folder)
    with pytest.raises(TypeError, match="estimate"):
        controller.step(0.0, "estimate", Command())
    with pytest.raises(TypeError, match="t must be"):
        controller.step(True, StateEstimate(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3)), Command())


def test_library_from_other_parameters_is_refused(onboard_build, params, tmp_path):
    """The fingerprint covers the baked-in parameters: a library built for other values is not loaded."""
    text = params_module.default_config_path().read_text()
    changed, n = re.subn(r"tau_max = \{ value = 20\.0", "tau_max = { value = 19.0", text)
    assert n == 1
    path = tmp_path / "other.toml"
    path.write_text(changed)
    other = params_module.load(path)
    assert other.robot.limits.tau_max == 19.0
    assert fingerprint(other) != fingerprint(params) == OnboardHFA(onboard_build.library).fingerprint
    with pytest.raises(ValueError, match="other sources or parameters"):
        OnboardHFAController(other, build_dir=onboard_build.out_dir)


def test_exported_constants_are_the_parameters(onboard_build, params):
    config = (onboard_build.out_dir / "hfa_config.h").read_text()

    def constant(name):
        return float(re.search(rf"#define {name} (\S+)", config).group(1))

    limits = params.robot.limits
    assert constant("HFA_TAU_MAX") == limits.tau_max
    assert constant("HFA_T_BASE_PER_ROTOR") == limits.T_base / 3.0  # exact round trip of the double
    assert constant("HFA_H_DES_DEFAULT") == params.hfa.h_des
    assert constant("HFA_STANCE_N_IN") == params.hfa.friction_polygon_sides + 3
    assert constant("HFA_EPS_ABS_DEFAULT") == EPS_ABS
    assert constant("HFA_MU") == limits.mu
    # build.sh is what build_onboard ran: its command lines are the reported commands (tools and arch flags aside).
    script = (onboard_build.out_dir / "build.sh").read_text()
    lines = [shlex.split(line) for line in script.splitlines() if line.strip().startswith(("$", "mv "))]
    assert [[w for w in words[1:] if w not in ("$HFA_ARCH_FLAGS", "$HFA_SOLVER_FLAGS")] for words in lines] == [
        shlex.split(command)[1:] for command in onboard_build.commands
    ]
    assert "-std=c++17" in script and "-ffp-contract=off" in script and "--redefine-sym malloc=hfa_rt_malloc" in script


def test_codegen_main_prints_files_and_commands(tmp_path, capsys, params):
    assert codegen_main(tmp_path / "out", build=False, params=params) == 0
    printed = capsys.readouterr().out
    for name in ("hfa_generated.c", "hfa_generated.h", "hfa_config.h", "hfa_runtime.hpp", "hfa_runtime.cpp", "hfa_arena.cpp"):
        assert name in printed and (tmp_path / "out" / name).is_file()
    assert "g++ -std=c++17" in printed and "objcopy" in printed
    generated = (tmp_path / "out" / "hfa_generated.c").read_text()
    assert all(f"int {name}(const casadi_real** arg" in generated for name in FUNCTION_NAMES)


def test_build_and_export_reject_bad_folders(tmp_path, params):
    with pytest.raises(ValueError, match="not an exported folder"):
        build_onboard(tmp_path)
    with pytest.raises(TypeError, match="params"):
        export_onboard("params", tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        export_onboard(params, tmp_path / "file")


def test_software_in_the_loop_indoor_matches_python_hfa(onboard_build, params):
    """`--controller hfa-onboard` on `indoor`: the state trace matches the Python HFA's to 1e-6 over 2 s."""
    from hopopt.analysis.metrics import summarize
    from hopopt.hfa import HFAController
    from hopopt.sim import simulate

    # The same compute timing for both (the packaged models differ: C++ is faster), so that only
    # the controllers' arithmetic can differ; zero latency, the setting this bound was set in.
    from hopopt.timing import ZERO_TIMING as timing
    python_run = simulate(params, "indoor", HFAController(params, timing=timing), duration=2.0, progress=False)
    onboard_run = simulate(
        params, "indoor", OnboardHFAController(params, build_dir=onboard_build.out_dir, timing=timing), duration=2.0,
        progress=False,
    )
    for signal in ("p", "v", "R", "omega", "q", "qd"):
        gap = np.max(np.abs(python_run.log[signal] - onboard_run.log[signal]))
        assert gap <= 1e-6, f"{signal} differs by {gap:.3e}"
    assert np.array_equal(python_run.log["phase"], onboard_run.log["phase"])
    a, b = summarize(python_run.log, params), summarize(onboard_run.log, params)
    for key in ("hops", "fell", "events"):
        assert a[key] == b[key], key
    for key in ("peak_compression_mm", "roll_std_deg", "pitch_std_deg", "apex_height_mean_m"):
        assert a[key] == pytest.approx(b[key], abs=1e-6), key
