"""The onboard convex MPC twin (`hopopt codegen --controller mpc`, `--controller mpc-onboard`).

* The Python MPC's QP data come from the `hopopt.mpc.condensed` CasADi
  Functions, equal to the numpy construction they replaced to 1e-12, and the
  export generates C from those very Functions.
* Replay: controller inputs recorded from the Python `ConvexMPCController`
  closed loop (hopping with a mid-run restart and sensor dropouts, and a
  run whose stance QPs are infeasible, solved to max_iter, retried cold and
  replaced by the fallback; and sensor dropouts) fed to the built `mpc_step` with the Python
  run's solve latencies: commanded torques and thrusts equal to 1e-8 over
  more than 500 solves, the same solve / status / fallback / plan sequence.
* The replay driver sees no heap allocation inside mpc_reset / mpc_step.
* Software in the loop on `indoor`: the state trace of `mpc-onboard` matches
  the Python MPC's to 1e-6 over the first second (the two ProxSuite builds,
  Python's AVX-512 and the portable C++ one, agree to about 1e-11 per solve;
  the hopping dynamics amplify that to about 1e-9 in a second).
"""

from __future__ import annotations

import ctypes
import math
import re
import subprocess

import casadi as ca
import numpy as np
import pytest

from hopopt.codegen.mpc_export import (
    MPC_FUNCTION_NAMES,
    MPC_REPLAY_NAME,
    check_supported,
    export_mpc,
    mpc_functions,
)
from hopopt.codegen.mpc_onboard import MPCOutputs, OnboardMPC, OnboardMPCController, ensure_library, mpc_inputs_record
from hopopt.hfa.planner import HFAPlanner
from hopopt.interface import Command, Controller, StateEstimate
from hopopt.mpc.convex import ConvexMPCController, ConvexSRBMPC
from hopopt.mpc.loop import DIAGNOSTIC_KEYS
from hopopt.mpc.settings import load_settings, with_overrides
from hopopt.sim import simulate
from hopopt.timing import ZERO_TIMING, load_timing
from test_mpc_convex import SCENARIO


# Infeasible stance QPs: the normal force bound is beyond what the hip torques allow.
INFEASIBLE = {"constraints.f_z_min": 400.0}


@pytest.fixture(scope="session")
def hop_scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("mpc_scenario") / "hop.toml"
    path.write_text(SCENARIO)  # the MPC tests' hop in place (every run here gives its duration)
    return str(path)


@pytest.fixture(scope="session")
def default_library(params):
    """The library of the packaged settings, built in the user cache (as `--controller mpc-onboard` finds it)."""
    return ensure_library(params, load_settings())


@pytest.fixture(scope="session")
def infeasible_library(params):
    return ensure_library(params, with_overrides(load_settings(), INFEASIBLE))


class _Recorder:
    """Wraps a Python controller: every reset and tick (inputs and actuation) in order."""

    def __init__(self, controller):
        self.controller = controller
        self.events = []  # ("reset", estimate) | ("step", t, estimate, command, actuation)
        self.rate_hz = controller.rate_hz
        self.timing = controller.timing
        self.diagnostic_units = controller.diagnostic_units

    def bind_clock(self, clock):
        self.controller.bind_clock(clock)

    def reset(self, estimate):
        self.events.append(("reset", estimate))
        self.controller.reset(estimate)

    def step(self, t, estimate, command):
        actuation = self.controller.step(t, estimate, command)
        self.events.append(("step", t, estimate, command, actuation))
        return actuation


def _dropout(estimate: StateEstimate) -> StateEstimate:
    return StateEstimate(p=estimate.p, v=np.full(3, np.nan), R=estimate.R, omega=estimate.omega, q=estimate.q, qd=estimate.qd)


def _record_hopping(params, hop_scenario):
    """Python MPC (modeled latencies of the `mpc` model): 3 s, a restart, 2.2 s more (another seed)."""
    recorder = _Recorder(ConvexMPCController(params, load_settings(), load_timing("mpc")))
    simulate(params, hop_scenario, recorder, plant="srb", duration=3.0, progress=False)
    simulate(params, hop_scenario, recorder, plant="srb", duration=2.2, seed=1, progress=False)
    return recorder.events


def _record_infeasible(params, hop_scenario):
    settings = with_overrides(load_settings(), {"loop.solve_deadline_ms": math.inf, **INFEASIBLE})
    recorder = _Recorder(ConvexMPCController(params, settings, ZERO_TIMING))
    simulate(params, hop_scenario, recorder, plant="srb", duration=1.0, progress=False)
    return recorder.events


@pytest.fixture(scope="module")
def hopping_events(params, hop_scenario):
    return _record_hopping(params, hop_scenario)


@pytest.fixture(scope="module")
def infeasible_events(params, hop_scenario):
    return _record_infeasible(params, hop_scenario)


def _replay(library, events, dropouts=()):
    """Feed recorded events to a fresh workspace; return (python actuation, onboard outputs copy) per tick."""
    onboard = OnboardMPC(library)
    pairs = []
    for event in events:
        if event[0] == "reset":
            onboard.reset(mpc_inputs_record(0.0, event[1], Command()))
            continue
        _, t, estimate, command, actuation = event
        d = actuation.diagnostics
        latency = d["solve_latency_s"] if d["solved_this_tick"] else 0.0
        rc, out = onboard.step(mpc_inputs_record(t, estimate, command, latency))
        assert rc == 0, f"mpc_step returned {rc} at t={t}"
        pairs.append((actuation, MPCOutputs.from_buffer_copy(out)))
    return pairs, onboard


def _compare(pairs):
    worst = 0.0
    counts = {"solves": 0, "failed": 0, "fallback_ticks": 0, "late": 0}
    for actuation, out in pairs:
        d = actuation.diagnostics
        worst = max(worst, float(np.max(np.abs(np.array(out.tau_m) - actuation.tau_m))))
        worst = max(worst, float(np.max(np.abs(np.array(out.thrusts) - actuation.thrusts))))
        for key in ("solved_this_tick", "solver_status", "fallback", "plan_arrived", "late_solution", "solver_failed",
                    "n_stance_steps", "fallbacks_total", "solves_total", "torque_saturated", "phase"):  # fmt: skip
            assert int(getattr(out, key)) == int(d[key]), f"{key} differs at t where python has {d[key]}"
        counts["solves"] += int(d["solved_this_tick"])
        counts["failed"] += int(d["solver_failed"])
        counts["fallback_ticks"] += int(d["fallback"])
        counts["late"] += int(d["late_solution"])
    return worst, counts


def test_replay_matches_python_mpc_over_500_solves(default_library, infeasible_library, hopping_events, infeasible_events):
    """Commanded torques and thrusts to 1e-8: warm and cold solves, a restart, infeasible QPs and their fallback."""
    events = list(hopping_events)
    step_indices = [i for i, e in enumerate(events) if e[0] == "step"]
    hop_pairs, _ = _replay(default_library, events)
    hop_worst, hop_counts = _compare(hop_pairs)
    inf_pairs, onboard = _replay(infeasible_library, infeasible_events)
    inf_worst, inf_counts = _compare(inf_pairs)
    assert hop_counts["solves"] + inf_counts["solves"] >= 500, (hop_counts, inf_counts)
    assert sum(e[0] == "reset" for e in events) == 2  # each restart begins cold (fresh ProxSuite state)
    assert inf_counts["failed"] >= 10 and inf_counts["fallback_ticks"] >= inf_counts["failed"], inf_counts
    assert hop_worst <= 1e-8, f"hopping replay: max |difference| {hop_worst:.3e}"
    assert inf_worst <= 1e-8, f"infeasible replay: max |difference| {inf_worst:.3e}"
    assert len(step_indices) == len(hop_pairs)
    assert onboard.memory_stats().heap_fallbacks == 0


def test_replay_of_dropout_ticks_matches(params, default_library, hopping_events):
    """Non-finite estimates (the loop's fallback: zero hip torques, T_base / 3) at the same ticks in both."""
    # The first 0.6 s of recorded inputs through a fresh Python controller, NaN velocity at a few ticks.
    steps = [e for e in hopping_events if e[0] == "step"][:300]
    reset = next(e for e in hopping_events if e[0] == "reset")
    python = ConvexMPCController(params, load_settings(), ZERO_TIMING)
    python.reset(reset[1])
    onboard = OnboardMPC(default_library)
    onboard.reset(mpc_inputs_record(0.0, reset[1], Command()))
    worst, dropped = 0.0, 0
    for k, (_, t, estimate, command, _) in enumerate(steps):
        if k % 37 == 11:
            estimate = _dropout(estimate)
            dropped += 1
        a = python.step(t, estimate, command)
        rc, out = onboard.step(mpc_inputs_record(t, estimate, command, 0.0))
        assert rc == 0
        assert bool(out.fallback) == a.diagnostics["fallback"]
        worst = max(worst, float(np.max(np.abs(np.array(out.tau_m) - a.tau_m))), float(np.max(np.abs(np.array(out.thrusts) - a.thrusts))))
    assert dropped >= 5
    assert worst <= 1e-8, f"max |difference| {worst:.3e}"


def test_no_heap_allocation_after_init(default_library, infeasible_library, hopping_events, infeasible_events, tmp_path):
    """mpc_replay (allocators wrapped): allocations in mpc_init only, none in mpc_reset / mpc_step; its outputs are the library's."""
    for library, events in ((default_library, hopping_events), (infeasible_library, infeasible_events)):
        steps = [e for e in events if e[0] == "step"]
        inputs = tmp_path / "inputs.bin"
        inputs.write_bytes(b"".join(bytes(mpc_inputs_record(t, est, cmd, a.diagnostics["solve_latency_s"])) for _, t, est, cmd, a in steps))
        out = tmp_path / "outputs.bin"
        driver = library.parent / MPC_REPLAY_NAME
        line = subprocess.run([str(driver), str(inputs), str(out)], check=True, capture_output=True, text=True).stdout
        stats = dict(re.findall(r"(\w+)=([-\d.]+)", line))
        assert int(stats["init_allocations"]) > 0, line  # the counters do see ProxSuite's allocations
        assert int(stats["step_allocations"]) == 0, line
        assert int(stats["heap_fallbacks"]) == 0, line
        assert int(stats["errors"]) == 0, line
        assert int(stats["solves"]) > 0
        data = out.read_bytes()
        n = ctypes.sizeof(MPCOutputs)
        assert len(data) == n * len(steps)
        worst = 0.0
        for k in range(len(steps)):  # the driver restarts where t goes back to 0, as the recording did
            rec = MPCOutputs.from_buffer_copy(data, k * n)
            a = steps[k][4]
            worst = max(worst, float(np.max(np.abs(np.array(rec.tau_m) - a.tau_m))), float(np.max(np.abs(np.array(rec.thrusts) - a.thrusts))))
        assert worst <= 1e-8, worst


def test_python_qp_data_unchanged_by_the_functions(params, hopping_events):
    """`qp_data` (the condensed Functions) equals the numpy construction (`qp_data_numpy`) to 1e-12, both layouts."""
    mpc = ConvexSRBMPC(params, load_settings(), compiled=False)
    controller = ConvexMPCController(params, load_settings(), ZERO_TIMING, compiled=False)
    problems = []
    reset = next(e for e in hopping_events if e[0] == "reset")
    controller.reset(reset[1])
    original = controller._solve

    def capture(problem, t):
        problems.append(problem)
        return original(problem, t)

    controller._solve = capture
    for event in [e for e in hopping_events if e[0] == "step"][:400]:
        _, t, estimate, command, _ = event
        controller.step(t, estimate, command)
    assert {p.phase for p in problems} == {0, 1} and len(problems) >= 60
    worst = {}
    for problem in problems:
        a = mpc.qp_data(problem)
        G, c = mpc.workspace(problem.phase).G.copy(), mpc.workspace(problem.phase).c.copy()
        b = mpc.qp_data_numpy(problem)
        ws = mpc.workspace(problem.phase)
        for key in ("H", "g", "C", "l", "u", "l_box", "u_box"):
            x, y = getattr(a, key), getattr(b, key)
            finite = np.isfinite(y)
            assert np.array_equal(np.isfinite(x), finite) and np.array_equal(x[~finite], y[~finite]), key
            err = float(np.max(np.abs(x[finite] - y[finite]) / (1.0 + np.abs(y[finite])))) if finite.any() else 0.0
            worst[key] = max(worst.get(key, 0.0), err)
        worst["G"] = max(worst.get("G", 0.0), float(np.max(np.abs(G - ws.G))))
        worst["c"] = max(worst.get("c", 0.0), float(np.max(np.abs(c - ws.c))))
    assert max(worst.values()) <= 1e-12, worst


def test_export_generates_the_functions_the_python_mpc_evaluates(params):
    """The exported Functions are the Python controller's: identical generated C, Function by Function."""
    settings = load_settings()
    exported = mpc_functions(params, settings)
    assert tuple(exported) == MPC_FUNCTION_NAMES
    mpc = ConvexSRBMPC(params, settings, compiled=False)
    planner = HFAPlanner(params)

    def code(function, name=None):
        g = ca.CodeGenerator("x.c")
        g.add(function)
        text = g.dump()
        return text.replace(function.name(), name) if name else text

    for phase, tag in ((1, "stance"), (0, "flight")):
        assert code(mpc._qp[phase].function) == code(exported[f"mpc_qp_data_{tag}"])
    for name in ("hfa_leg_state", "hfa_foot_target", "hfa_flight_joint_pd", "hfa_vertical_force"):
        assert code(planner.functions[name]) == code(exported[name])


def test_interchanged_dense_products_compute_casadis_numbers_bit_for_bit(params, hopping_events, tmp_path):
    """The exported C (loops of casadi_mtimes_dense interchanged, -ftree-vectorize) equals CasADi's VM exactly."""
    import shutil

    from hopopt.codegen.mpc_export import interchange_dense_products
    from hopopt.models._casadi import BufferedFunction

    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler")
    function = mpc_functions(params)["mpc_qp_data_flight"]
    generator = ca.CodeGenerator("qp.c")
    generator.add(function)
    pristine = generator.dump()
    code = interchange_dense_products(pristine)
    assert code != pristine and "CasADi's loops interchanged" in code
    (tmp_path / "qp.c").write_text(code)
    library = tmp_path / "qp.so"
    subprocess.run([compiler, "-O2", "-ftree-vectorize", "-ffp-contract=off", "-fPIC", "-shared", str(tmp_path / "qp.c"),
                    "-o", str(library), "-lm"], check=True)  # fmt: skip
    compiled = BufferedFunction(ca.external(function.name(), str(library)))
    vm = BufferedFunction(function)
    controller = ConvexMPCController(params, load_settings(), ZERO_TIMING, compiled=False)
    problems = []
    original = controller._solve
    controller._solve = lambda problem, t: (problems.append(problem), original(problem, t))[1]
    controller.reset(hopping_events[0][1])
    for _, t, estimate, command, _ in [e for e in hopping_events if e[0] == "step"][:300]:
        controller.step(t, estimate, command)
    flight = [p for p in problems if p.phase == 0]
    assert len(flight) >= 10
    from hopopt.mpc.convex import _hstack3

    for problem in flight:
        ref, sch = problem.reference, problem.schedule
        args = (ref.p.T, ref.v.T, _hstack3(ref.R), ref.omega.T, ref.f_c.T, ref.thrusts.T, ref.r_c.T, sch.dt[None, :],
                problem.p0, problem.v0, problem.R0, problem.omega0, problem.state_weights.T, problem.p_target.T,
                problem.v_target.T, problem.omega_target.T, problem.input_weights, problem.u_lower.T, problem.u_upper.T,
                _hstack3(problem.torque_rows), problem.tau_bound, problem.friction_rows, problem.thrust_sum_max)  # fmt: skip
        a = [np.array(x) for x in compiled(*args)]
        b = [np.array(x) for x in vm(*args)]
        for x, y, name in zip(a, b, function.name_out()):
            assert np.array_equal(x, y, equal_nan=True), name


def test_software_in_the_loop_indoor_matches_python_mpc(params, default_library):
    """`mpc-onboard` on `indoor` with the MPC's modeled latencies: the state trace matches the Python MPC to 1e-6 over 1 s."""
    timing = load_timing("mpc")  # the same timing model for both, so only the arithmetic can differ
    python_run = simulate(params, "indoor", ConvexMPCController(params, timing=timing), duration=1.0, progress=False)
    onboard_run = simulate(params, "indoor", OnboardMPCController(params, timing=timing), duration=1.0, progress=False)
    for signal in ("p", "v", "R", "omega", "q", "qd"):
        gap = float(np.max(np.abs(python_run.log[signal] - onboard_run.log[signal])))
        assert gap <= 1e-6, f"{signal} differs by {gap:.3e}"
    assert np.array_equal(python_run.log["phase"], onboard_run.log["phase"])
    for key in ("diag_solved_this_tick", "diag_fallback", "diag_solver_status"):
        assert np.array_equal(python_run.log[key], onboard_run.log[key]), key
    assert python_run.log["diag_solved_this_tick"].sum() >= 90


def test_controller_protocol_and_diagnostics(params, default_library, leg):
    from hopopt.codegen.mpc_onboard import MPCInputs

    assert ctypes.sizeof(MPCInputs) == 232  # the record size the exported README states
    controller = OnboardMPCController(params)
    assert isinstance(controller, Controller)
    assert controller.rate_hz == load_settings().loop.rate_hz
    assert controller.timing == load_timing("mpc-onboard")
    estimate = StateEstimate(p=[0, 0, 0.6], v=[0, 0, 0.5], R=np.eye(3), omega=np.zeros(3), q=leg.ik([0, 0, -params.robot.l0]), qd=np.zeros(3))
    controller.reset(estimate)
    a = controller.step(0.0, estimate, Command())
    assert tuple(a.diagnostics) == DIAGNOSTIC_KEYS
    python = ConvexMPCController(params)
    python.reset(estimate)
    b = python.step(0.0, estimate, Command())
    for key in DIAGNOSTIC_KEYS:
        x, y = a.diagnostics[key], b.diagnostics[key]
        if key.startswith("wall_") or key == "solve_latency_s":
            continue
        if isinstance(y, np.ndarray):
            np.testing.assert_allclose(x, y, atol=1e-9, err_msg=key)
        else:
            assert type(x) is type(y) or isinstance(y, (int, float)), key
            assert x == pytest.approx(y, abs=1e-9, nan_ok=True), key
    with pytest.raises(ValueError, match="must not decrease"):
        controller.step(-1.0, estimate, Command())


def test_library_of_other_settings_is_refused_and_unsupported_settings_rejected(params, default_library, tmp_path):
    other = with_overrides(load_settings(), {"weights.height": 21.0})
    with pytest.raises(ValueError, match="fingerprint"):
        ensure_library(params, other, build_dir=default_library.parent)
    with pytest.raises(ValueError, match="shifted_plan"):
        check_supported(with_overrides(load_settings(), {"convex.warm_start": "shifted_plan"}))
    with pytest.raises(ValueError, match="shifted_plan"):
        export_mpc(params, tmp_path / "x", with_overrides(load_settings(), {"convex.warm_start": "shifted_plan"}))


def test_codegen_cli_writes_the_portable_folder(tmp_path, capsys):
    from hopopt.cli import main

    out = tmp_path / "mpc"
    assert main(["codegen", "--controller", "mpc", "--out", str(out), "--no-build"]) == 0
    printed = capsys.readouterr().out
    for name in ("mpc_generated.c", "mpc_config.h", "mpc_runtime.cpp", "build.sh", "CMakeLists.txt", "README.md"):
        assert (out / name).is_file(), name
        assert name in printed or name in ("README.md",)
    assert (out / "third_party" / "proxsuite" / "include" / "proxsuite" / "proxqp" / "dense" / "dense.hpp").is_file()
    build = (out / "build.sh").read_text()
    assert "-ffp-contract=off" in build and str(tmp_path) not in build  # relative paths only


def test_mpc_onboard_is_a_run_controller(params, default_library):
    from hopopt.experiment import CONTROLLERS, ControllerSpec, make_controller

    assert "mpc-onboard" in CONTROLLERS
    spec = ControllerSpec("mpc-onboard", overrides=(("timing.solve.median_ms", 0.3),))
    spec.check()
    controller = make_controller("mpc-onboard", params)
    assert isinstance(controller, OnboardMPCController)
    with pytest.raises(ValueError, match="no-propellers"):
        ControllerSpec("mpc-onboard", propellers_enabled=False)


def test_folder_copied_elsewhere_builds_without_python_and_replays_equal(params, hopping_events, tmp_path):
    """The exported folder, copied to a fresh place, builds with `env -i PATH=/usr/bin:/bin sh build.sh` and replays to 1e-8."""
    import shutil
    import subprocess

    from hopopt.codegen.mpc_export import MPC_LIBRARY_NAME, export_mpc

    exported = tmp_path / "exported"
    export_mpc(params, exported)
    moved = tmp_path / "elsewhere" / "mpc"
    shutil.copytree(exported, moved)
    shutil.rmtree(exported)  # nothing may point back at the export
    done = subprocess.run(["env", "-i", "PATH=/usr/bin:/bin", "sh", "build.sh"], cwd=moved, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    library = moved / MPC_LIBRARY_NAME
    assert library.is_file()
    pairs, _ = _replay(library, hopping_events)
    worst, counts = _compare(pairs)
    assert counts["solves"] > 500 and worst < 1e-8, (worst, counts)
