"""engine="compiled" (hopopt.sim.compiled_loop) against the Python engine: same events, states, log and metadata; refusals."""

import math
import os
from pathlib import Path

import numpy as np
import pytest

import hopopt
from hopopt.analysis.metrics import hop_touchdowns
from hopopt.params import load
from hopopt.sim import simulate
from hopopt.sim.loop import ControllerOff
from hopopt.sim.scenario import load_scenario

SCENARIOS = Path(hopopt.__file__).parent / "configs" / "scenarios"


def _skip_unless_ci(reason: str) -> None:
    """Skip on a machine that lacks what the test needs; under CI=1 (which installs it) fail instead."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI=1: the CI machine must have it)")
    pytest.skip(reason)


@pytest.fixture(scope="module", autouse=True)
def compiled_loop_library():
    """The loop's library, built once; without a C++ compiler the module is skipped (the engine says why when used)."""
    from hopopt.sim.compiled_loop import LoopUnavailable, load_library

    try:
        return load_library()
    except LoopUnavailable as err:
        _skip_unless_ci(f"compiled loop unavailable: {err}")


@pytest.fixture(scope="module")
def params():
    return load()


def _twin(params):
    from hopopt.codegen.onboard import OnboardHFAController

    return OnboardHFAController(params)


def _run(params, scenario, engine, **kwargs):
    kwargs.setdefault("progress", False)
    return simulate(params, scenario, _twin(params), engine=engine, **kwargs)


def _reproducible(value):
    """A metadata value without its measured wall-clock entries (nested dicts too)."""
    if isinstance(value, dict):
        return {k: _reproducible(v) for k, v in value.items() if "wall" not in k}
    return value


def _assert_same_run(a, b, tol=1e-9):
    """Same event sequence (names, times within tol s), states within tol, every reproducible signal, the metadata."""
    assert [e.name for e in a.events] == [e.name for e in b.events]
    for x, y in zip(a.events, b.events):
        assert abs(x.t - y.t) <= tol, (x, y)
        assert (x.mode_from, x.mode_to) == (y.mode_from, y.mode_to)
        assert x.info.keys() == y.info.keys()
        if tol == 0.0:
            assert x.info == y.info, (x, y)
    assert a.log.names == b.log.names
    for name in a.log.reproducible_names:
        x, y = a.log[name], b.log[name]
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(y, x, rtol=0, atol=tol, equal_nan=True, err_msg=name)
        else:
            np.testing.assert_array_equal(y, x, err_msg=name)
    for key, value in a.meta.items():
        if "wall" in key or key == "engine":
            continue
        assert _reproducible(b.meta[key]) == _reproducible(value), key
    assert (a.meta["engine"], b.meta["engine"]) == ("python", "compiled")


def test_indoor_first_second_matches_python(params):
    a = _run(params, "indoor", "python", duration=1.0)
    b = _run(params, "indoor", "compiled", duration=1.0)
    assert len(a.events) >= 4  # two hops: touchdown, plastic impact, liftoff twice
    _assert_same_run(a, b)


def test_outdoor_first_second_matches_python(params):
    a = _run(params, "outdoor", "python", duration=1.0)
    b = _run(params, "outdoor", "compiled", duration=1.0)
    assert {"touchdown", "stick", "liftoff"} <= {e.name for e in a.events}  # compliant grass, wind, height noise
    _assert_same_run(a, b)


def test_ideal_sensing_log_every_and_outdoor_patch_crossing(params):
    # Start on the grass 1 cm before the board: the first hops cross the patch boundary (patch events, the wood's law).
    scenario = load_scenario("outdoor")
    from dataclasses import replace

    scenario = replace(scenario, initial=replace(scenario.initial, position_xy=(0.89, 0.0), velocity=(0.3, 0.0, 0.0)))
    a = _run(params, scenario, "python", duration=1.0, sensing="ideal", log_every=3)
    b = _run(params, scenario, "compiled", duration=1.0, sensing="ideal", log_every=3)
    assert any(e.name.startswith("patch_") for e in a.events)
    _assert_same_run(a, b)
    assert "tick_statistics" in b.meta


def _numpy_exact() -> bool:
    from hopopt.sim.compiled_loop import numpy_blas

    return numpy_blas() is not None


FAULTS = ["fault_rotor_stuck", "fault_latency_spike", "fault_encoder_freeze", "fault_encoder_dropout", "fault_imu_spike"]


@pytest.mark.filterwarnings("ignore:OnboardHFAController")
@pytest.mark.parametrize("scenario", ["indoor", "outdoor", "push", "slope", *FAULTS])
def test_whole_scenario_is_the_same_run(params, scenario):
    # With numpy's own BLAS / LAPACK in the ported resets, every operation is the Python engine's: the whole
    # scenario (9.4 s indoor with its Zeno events, 13 s outdoor across grass and wood, the pushes, a rotor stuck
    # until the fall, a latency spike with late ticks, frozen and missing encoders, an IMU spike) is the same run.
    if not _numpy_exact():
        _skip_unless_ci("numpy's BLAS is not one the compiled loop can call: the engines agree to rounding only")
    if scenario.startswith("fault_"):
        scenario = SCENARIOS / f"{scenario}.toml"
    a = _run(params, scenario, "python")
    b = _run(params, scenario, "compiled")
    _assert_same_run(a, b, tol=0.0)
    if "fault" in str(scenario):
        assert b.meta["faults"] and (b["fault_active"] > 0).any()
    if "latency" in str(scenario):
        assert b.meta["late_ticks"] > 0


@pytest.mark.parametrize("scenario", ["indoor", "outdoor"])
def test_seeds_agree_on_hops_and_survival(params, scenario):
    # Bit for bit with numpy's BLAS; otherwise the states part at the level the event location leaves open
    # (brackets of 1e-10 s, amplified by each impact) and the check is statistical: survival and hops within one.
    exact = _numpy_exact()
    for seed in range(1, 7):
        a = _run(params, scenario, "python", duration=3.0, seed=seed)
        b = _run(params, scenario, "compiled", duration=3.0, seed=seed)
        assert a.fell == b.fell, seed
        if exact:
            _assert_same_run(a, b, tol=0.0)
        else:
            assert abs(len(hop_touchdowns(a.log)) - len(hop_touchdowns(b.log))) <= 1, seed


@pytest.mark.filterwarnings("ignore:OnboardHFAController")
@pytest.mark.parametrize("scenario", ["fault_encoder_freeze", "fault_encoder_dropout", "fault_imu_spike"])
def test_sensor_faults_with_ideal_sensing(params, scenario):
    # The ideal preset's fault path (held and missing readings, the IMU spike's rotation exp(e) on the true attitude).
    a = _run(params, SCENARIOS / f"{scenario}.toml", "python", duration=3.0, sensing="ideal")
    b = _run(params, SCENARIOS / f"{scenario}.toml", "compiled", duration=3.0, sensing="ideal")
    _assert_same_run(a, b, tol=0.0 if _numpy_exact() else 1e-9)


def test_fault_warning_is_the_twins(params):
    with pytest.warns(RuntimeWarning, match="non-finite state estimate at t=2.0"):
        _run(params, SCENARIOS / "fault_encoder_dropout.toml", "compiled", duration=2.1)


def test_plant_options_are_the_plants(params):
    # step_scale, spin_friction and joint_spring live in the plant's Functions and sub-steps, which both engines use.
    options = {"step_scale": 0.5, "spin_friction": False, "joint_spring": (0.5, np.zeros(3))}
    a = _run(params, "outdoor", "python", duration=1.5, plant_options=options)
    b = _run(params, "outdoor", "compiled", duration=1.5, plant_options=options)
    _assert_same_run(a, b, tol=0.0 if _numpy_exact() else 1e-9)
    assert b.meta["integrator"]["steps"] > _run(params, "outdoor", "compiled", duration=1.5).meta["integrator"]["steps"]


def test_overlapping_pushes_on_a_rigid_floor(params):
    # Three pushes, two of them at once on rotor arms (the lumped CoM force and moment), one starting
    # mid-tick, during indoor hopping: the pushes' start and end split the ticks in both engines alike.
    from dataclasses import replace

    from hopopt.sim.scenario import PushSpec

    scenario = replace(load_scenario("indoor"), pushes=(
        PushSpec(0.4013, 0.05, (0.0, 0.0, -20.0), "rotor_1"),
        PushSpec(0.42, 0.03, (5.0, -3.0, 0.0), "rotor_2"),
        PushSpec(0.9, 0.1, (30.0, 0.0, 0.0), "trunk"),
    ))  # fmt: skip
    a = _run(params, scenario, "python", duration=1.5)
    b = _run(params, scenario, "compiled", duration=1.5)
    _assert_same_run(a, b, tol=0.0 if _numpy_exact() else 1e-9)
    assert len(b.meta["pushes"]) == 3


def test_ported_plastic_impact_is_numpy_bit_for_bit():
    import ctypes

    from hopopt.sim.compiled_loop import load_library, numpy_blas
    from hopopt.sim.contact import plastic_impact

    blas = numpy_blas()
    if blas is None:
        _skip_unless_ci("numpy's BLAS is not one the compiled loop can call")
    lib = load_library()
    pointers = (ctypes.c_void_p * 4)(*blas)
    rng = np.random.default_rng(7)
    kinds = {"stick": 0, "sliding": 0, "painleve": 0}
    for k in range(600):
        M = rng.standard_normal((3, 3))
        W = M @ M.T + 0.05 * np.eye(3) + (0.3 * rng.standard_normal((3, 3)) if k % 3 == 0 else 0.0)
        n = rng.standard_normal(3)
        n[2] = abs(n[2]) + 1.0
        n /= np.linalg.norm(n)
        u = rng.standard_normal(3)
        u -= (2.0 + abs(u @ n)) * rng.uniform(0.1, 1.0) * n
        mu = rng.uniform(0.05, 1.0)
        ref = plastic_impact(W, u, n, mu)
        out = np.zeros(8)
        lib.cl_test_plastic_impact(pointers, W.ctypes.data, u.ctypes.data, n.ctypes.data, mu, out.ctypes.data)
        np.testing.assert_array_equal(out[:3], ref.impulse)
        assert (bool(out[6]), bool(out[7])) == (ref.sliding, ref.painleve)
        if ref.sliding:
            np.testing.assert_array_equal(out[3:6], ref.slip_direction)
        kinds["painleve" if ref.painleve else "sliding" if ref.sliding else "stick"] += 1
    assert min(kinds.values()) > 20  # every branch exercised


def test_refusals_name_the_feature(params):
    twin = _twin(params)
    with pytest.raises(ValueError, match="SRB plant only"):
        simulate(params, "indoor", twin, plant="multibody", engine="compiled", progress=False, duration=0.01)
    with pytest.raises(ValueError, match="onboard HFA twin"):
        simulate(params, "indoor", ControllerOff(), engine="compiled", progress=False, duration=0.01)
    with pytest.raises(ValueError, match="modeled compute timing"):
        simulate(params, "indoor", twin, engine="compiled", timing="wallclock", progress=False, duration=0.01)
    with pytest.raises(ValueError, match="engine must be"):
        simulate(params, "indoor", twin, engine="fast", progress=False, duration=0.01)


def test_no_jit_is_refused(params, monkeypatch):
    twin = _twin(params)
    monkeypatch.setenv("HOPOPT_NO_JIT", "1")
    with pytest.raises(ValueError, match="HOPOPT_NO_JIT"):
        simulate(params, "indoor", twin, engine="compiled", progress=False, duration=0.01)


def test_stop_on_fall_false_and_fall_reason(params):
    # Leg-only twin with the propellers forced off, tipped 30 deg: it falls; both engines say when and why.
    from dataclasses import replace

    from hopopt.codegen.onboard import OnboardHFAController

    scenario = load_scenario("indoor")
    scenario = replace(scenario, initial=replace(scenario.initial, rpy=(math.radians(40.0), 0.0, 0.0)))
    runs = [
        simulate(params, scenario, OnboardHFAController(params, propellers_enabled=False), engine=engine, duration=1.5,
                 progress=False, propellers_enabled=False, sensing="ideal")  # fmt: skip
        for engine in ("python", "compiled")
    ]
    a, b = runs
    assert a.fell and b.fell
    assert (a.meta["fall_time_s"], a.meta["fall_reason"]) == (b.meta["fall_time_s"], b.meta["fall_reason"])
    assert len(a.log) == len(b.log)


def test_interrupt_keeps_the_blocks_handed_over(params, monkeypatch):
    from hopopt.sim.loop import LOG_BLOCK_TICKS, RunInterrupted
    from hopopt.sim.progress import RunProgress

    def interrupt(self, ticks):
        raise KeyboardInterrupt

    monkeypatch.setattr(RunProgress, "update", interrupt)
    with pytest.raises(RunInterrupted) as caught:
        _run(params, "indoor", "compiled", duration=5.0)
    result = caught.value.result
    assert result.meta["interrupted"] and result.meta["ticks"] == LOG_BLOCK_TICKS == len(result.log)
    assert all(e.t <= LOG_BLOCK_TICKS * result.meta["duration_s"] / 2500 + 1e-12 for e in result.events)
    assert np.isfinite(result.log["p"]).all() and np.isfinite(result.log["diag_leg_length"]).all()


def test_cli_engine_flag(tmp_path, capsys):
    from hopopt.cli import main as cli_main
    from hopopt.sim.log import RunLog

    common = ["--controller", "hfa-onboard", "--duration", "0.6", "--no-progress", "--no-figures"]
    assert cli_main(["run", "indoor", *common, "--out", str(tmp_path / "py")]) == 0
    assert cli_main(["run", "indoor", *common, "--engine", "compiled", "--out", str(tmp_path / "c")]) == 0
    a, b = RunLog.load(tmp_path / "py"), RunLog.load(tmp_path / "c")
    assert (a.meta["engine"], b.meta["engine"]) == ("python", "compiled")
    for name in a.reproducible_names:
        np.testing.assert_allclose(b[name], a[name], rtol=0, atol=0 if _numpy_exact() else 1e-9, equal_nan=True, err_msg=name)
    capsys.readouterr()
    assert cli_main(["run", "indoor", "--engine", "compiled", "--duration", "0.1", "--no-progress", "--out", str(tmp_path / "x")]) == 1
    assert "onboard HFA twin" in capsys.readouterr().err


def test_event_buffer_hand_over_mid_block(params, monkeypatch):
    # A small event buffer makes every call stop early, mid-block, and hand its events over: the same run.
    import hopopt.sim.compiled_loop as compiled_loop

    monkeypatch.setattr(compiled_loop, "EVENT_CAPACITY", 24)
    monkeypatch.setattr(compiled_loop, "EVENT_RESERVE", 12)
    a = _run(params, "outdoor", "python", duration=5.0)
    b = _run(params, "outdoor", "compiled", duration=5.0)
    assert len(b.events) > 24
    _assert_same_run(a, b, tol=0.0 if _numpy_exact() else 1e-9)


@pytest.mark.parametrize("scenario", ["indoor", "outdoor"])
def test_without_numpy_blas_the_runs_agree_to_rounding(params, scenario, monkeypatch):
    # Another BLAS build: the ported resets use their own loops. The first second still agrees within 1e-9
    # (the scenario's seed; other seeds can part earlier, at an impact whose event bracket the rounding moves).
    import hopopt.sim.compiled_loop as compiled_loop

    monkeypatch.setitem(compiled_loop._loaded, "blas", None)
    a = _run(params, scenario, "python", duration=1.0)
    b = _run(params, scenario, "compiled", duration=1.0)
    _assert_same_run(a, b, tol=1e-9)
    a = _run(params, scenario, "python", duration=3.0, seed=3)
    b = _run(params, scenario, "compiled", duration=3.0, seed=3)
    assert a.fell == b.fell and abs(len(hop_touchdowns(a.log)) - len(hop_touchdowns(b.log))) <= 1
