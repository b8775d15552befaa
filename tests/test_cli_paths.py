"""CLI paths not covered elsewhere: `--controller hfa-onboard`, `--plant multibody`, `hopopt codegen` with a build,
each checked against the same run made through the library (not only that files appear)."""

from __future__ import annotations

import ctypes
import json

import numpy as np

from hopopt.cli import main as cli_main
from hopopt.sim import RunLog


def test_run_with_the_onboard_controller_is_the_python_hfa(tmp_path, params):
    """`hopopt run indoor --controller hfa-onboard`: the C++ twin; its trace matches the Python HFA's (same timing)."""
    out = tmp_path / "onboard"
    assert cli_main(["run", "indoor", "--controller", "hfa-onboard", "--duration", "0.6", "--sensing", "ideal", "--out",
                     str(out), "--no-progress"]) == 0  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "hfa-onboard" and summary["hops"] >= 1 and not summary["fell"]
    onboard = RunLog.load(out / "log.npz")
    assert onboard.meta["controller_class"] == "OnboardHFAController"
    from hopopt.hfa import HFAController
    from hopopt.sim import simulate
    from hopopt.timing import load_timing

    # The Python HFA with the onboard controller's timing model, so only the arithmetic differs.
    python = simulate(params, "indoor", HFAController(params, timing=load_timing("hfa-onboard")), duration=0.6,
                      sensing="ideal", progress=False).log  # fmt: skip
    for name in ("p", "v", "R", "omega", "q", "qd"):
        assert np.max(np.abs(onboard[name] - python[name])) < 1e-6, name
    assert np.array_equal(onboard["phase"], python["phase"])


def test_run_on_the_multibody_plant_logs_the_closed_loops(tmp_path, params):
    """`--plant multibody`: the log is the multibody plant's (loop-closure residual, centroidal momentum); the drop is ballistic."""
    out = tmp_path / "mb"
    assert cli_main(["run", "indoor", "--plant", "multibody", "--duration", "0.4", "--sensing", "ideal", "--out", str(out),
                     "--no-progress"]) == 0  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plant"] == "multibody"
    log = RunLog.load(out / "log.npz")
    assert log.meta["plant"] == "multibody" and log["closure_residual"].max() < 1e-6
    # Before touchdown only gravity and the rotors act: the whole-robot CoM's vertical acceleration
    # (second differences over the ticks) is sum(t) (R e3)_z / m - g, whatever the swinging leg does.
    t, com, dt = log["t"], log["com"], log["t"][1] - log["t"][0]
    k = np.flatnonzero(t < log.events_named("touchdown")[0].t - 0.004)
    acceleration = (com[k[2:], 2] - 2 * com[k[1:-1], 2] + com[k[:-2], 2]) / dt**2
    thrust_z = log["R"][k[1:-1], 2, 2] * log["thrust"][k[1:-1]].sum(axis=1)
    np.testing.assert_allclose(acceleration, thrust_z / params.robot.mass - params.robot.gravity, atol=5e-4)


def test_codegen_builds_a_library_that_runs_a_step(tmp_path, capsys, params):
    """`hopopt codegen --out DIR` (with the build): the shared library loads and exports `hfa_step`; the controller built from it runs."""
    out = tmp_path / "onboard"
    assert cli_main(["codegen", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    libraries = list(out.glob("*.so"))
    assert libraries, printed
    lib = ctypes.CDLL(str(libraries[0]))
    assert hasattr(lib, "hfa_step")
    from hopopt.codegen.onboard import OnboardHFAController
    from hopopt.hfa import HFAController
    from hopopt.interface import Command, StateEstimate
    from hopopt.models.leg3rsr import Leg3RSR

    leg = Leg3RSR(params)
    q = leg.ik([0.01, -0.02, -0.43])
    estimate = StateEstimate(p=np.array([0.0, 0.0, 0.43]), v=np.array([0.1, 0.0, -1.0]), R=np.eye(3),
                             omega=np.array([0.2, -0.1, 0.0]), q=q, qd=np.zeros(3))  # fmt: skip
    onboard, python = OnboardHFAController(params, build_dir=out), HFAController(params)
    for controller in (onboard, python):
        controller.reset(estimate)
    a, b = onboard.step(0.0, estimate, Command()), python.step(0.0, estimate, Command())
    np.testing.assert_allclose(a.tau_m, b.tau_m, atol=1e-9)
    np.testing.assert_allclose(a.thrusts, b.thrusts, atol=1e-9)
    assert int(a.diagnostics["phase"]) == 1  # 34 mm short of l0: stance
