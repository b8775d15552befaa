"""`hopopt stability margins|map|orbit`: outputs agree with the library, and every bad input is a one-line error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hopopt.analysis.stability.maps import MapAxis, parameter_map, parse_axis
from hopopt.analysis.stability.margins import loop_model, margins
from hopopt.cli import main as cli_main
from hopopt.params import with_gain_reading


def _error_line(capsys) -> str:
    # A first-use compile (a new parameter set) says so on its own line; the error is the one other line.
    lines = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("compiling ")]
    err = "\n".join(lines)
    assert "Traceback" not in err
    assert err.count("\n") == 0, err
    return err


def test_margins_json_matches_the_library_and_the_readings_differ(tmp_path, params, capsys):
    assert cli_main(["stability", "margins", "--out", str(tmp_path), "--json", str(tmp_path / "m.json")]) == 0
    data = json.loads((tmp_path / "m.json").read_text())
    assert data == json.loads((tmp_path / "margins.json").read_text())
    for phase in ("flight", "stance"):
        for axis in ("roll", "pitch"):
            row = data[phase][axis]
            assert set(row) >= {"gain_margin_db", "phase_margin_deg", "crossover_hz", "phase_crossover_hz", "stable", "model"}
            direct = margins(loop_model(params, phase, axis, sensing="realistic"))
            assert row["phase_margin_deg"] == pytest.approx(direct.phase_margin_deg, abs=1e-9)
            poles = np.array([complex(*p) for p in row["closed_loop_poles"]])
            assert row["stable"] == bool(np.all(np.abs(poles) < 1.0))
    for ext in ("png", "pdf"):
        assert any(p.suffix == f".{ext}" for p in tmp_path.iterdir())
    # The reading decides flight stability: read as N m/rad, Table I's flight loop has no phase margin.
    moment = margins(loop_model(with_gain_reading(params, "flight", "moment"), "flight", "roll", sensing="realistic"))
    per_inertia = margins(loop_model(with_gain_reading(params, "flight", "per_inertia"), "flight", "roll", sensing="realistic"))
    assert not moment.stable and moment.phase_margin_deg < 0
    assert per_inertia.stable and per_inertia.phase_margin_deg > 30


def test_phase_margin_map_points_are_the_loops_of_their_parameters(tmp_path, params):
    x = parse_axis("hfa.K_omega_flight=5:60:4", params)
    result = parameter_map(params, x, quantity="phase_margin", phase="flight", workers=1)
    assert result.x.unit == "1/s" and result.paper_point == (40.0,)
    for value, pm, boundary in zip(x.values, result.values[0], result.boundary[0]):
        from hopopt.params import with_values

        direct = margins(loop_model(with_values(params, {"hfa.K_omega_flight": float(value)}), "flight", "roll"))
        assert pm == pytest.approx(direct.phase_margin_deg, abs=1e-9)
        assert (boundary < 0) == direct.stable  # dominant |z| - 1 < 0 exactly when the loop is stable
    # Two processes give the same grid as one.
    pooled = parameter_map(params, x, quantity="phase_margin", phase="flight", workers=2)
    np.testing.assert_array_equal(pooled.values, result.values)


def test_map_cli_writes_figure_and_json(tmp_path, capsys):
    argv = ["stability", "map", "--x", "hfa.K_R_flight=20:100:3", "--y", "robot.inertia_diag[0:2]=0.03:0.06:2",
            "--out", str(tmp_path), "--workers", "1", "--no-progress"]  # fmt: skip
    assert cli_main(argv) == 0
    data = json.loads((tmp_path / "map_phase_margin.json").read_text())
    assert np.array(data["values"]).shape == (2, 3)
    assert data["y"]["path"] == "robot.inertia_diag[0:2]" and data["y"]["unit"] == "kg m^2"
    assert (tmp_path / "map_phase_margin.png").is_file() and (tmp_path / "map_phase_margin.pdf").is_file()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["map", "--x", "hfa.not_a_gain=1:2:3"], "hfa.not_a_gain: no such parameter"),
        (["map", "--x", "robot.inertia_diag=0.01:0.1:3"], "is a vector of 3"),
        (["map", "--x", "hfa.gain_units_flight=1:2:3"], "is not a numeric parameter"),
        (["map", "--x", "hfa.K_R_flight=1:100:1"], "N must be at least 2"),
        (["map", "--x", "hfa.K_R_flight=100:1:3"], "LO must be below HI"),
        (["map", "--x", "hfa.K_R_flight=a:b:3"], "must be numbers"),
        (["map", "--x", "hfa.K_R_flight"], "PATH=LO:HI:N"),
        (["map", "--x", "hfa.k_z=-10:10:3"], "grid point (hfa.k_z = -10): hfa.k_z: must be positive"),
        (["orbit", "--plant", "multibody"], "SRB plant only"),
        (["orbit", "--v-des", "fast", "0"], "--v-des takes two numbers"),
        (["orbit", "--v-des", "nan", "0"], "--v-des must be finite"),
    ],
)
def test_bad_input_is_one_line_error(tmp_path, capsys, argv, words):
    assert cli_main(["stability", *argv, "--out", str(tmp_path)]) != 0
    assert words in _error_line(capsys)


def test_unknown_controller_is_a_one_line_error(tmp_path, capsys):
    assert cli_main(["stability", "orbit", "--controller", "nmpc-full", "--out", str(tmp_path)]) == 1
    assert "cannot be used by the stability analysis" in _error_line(capsys)
    assert cli_main(["stability", "orbit", "--controller", "no_such_module_q:make", "--out", str(tmp_path)]) == 1
    assert "cannot import 'no_such_module_q'" in _error_line(capsys)


def test_orbit_of_a_controller_named_by_import_path(tmp_path, monkeypatch):
    """The HFA built by a user factory (tests/user_controllers.py) has the built-in HFA's orbit and multipliers."""
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    results = {}
    for name in ("hfa", "user_controllers:zero_latency_hfa"):
        out = tmp_path / name.replace(":", "_")
        assert cli_main(["stability", "orbit", "--controller", name, "--workers", "2", "--out", str(out), "--no-progress"]) == 0
        results[name] = json.loads((out / "orbit.json").read_text())
    builtin, user = results["hfa"], results["user_controllers:zero_latency_hfa"]
    assert user["controller"] == "user_controllers:zero_latency_hfa"
    assert user["period_s"] == pytest.approx(builtin["period_s"], abs=1e-12)
    assert user["spectral_radius"] == pytest.approx(builtin["spectral_radius"], rel=1e-9)


def test_map_axis_rejects_what_parse_axis_would(params):
    with pytest.raises(TypeError):
        parameter_map(params, "hfa.k_z=1:2:3")
    with pytest.raises(ValueError, match="quantity"):
        parameter_map(params, MapAxis("hfa.k_z", 1.0, 2.0, 2), quantity="gain")
    with pytest.raises(ValueError, match="controller_factory"):
        parameter_map(params, MapAxis("hfa.k_v", 0.1, 0.2, 2), quantity="spectral_radius")


def test_orbit_that_newton_cannot_find_exits_non_zero_without_traceback(tmp_path, capsys):
    """A vertical law too weak to leave the ground: no apex follows the first stance."""
    from hopopt.params import default_config_path

    text = default_config_path().read_text()
    weak = text.replace("k_z = { value = 1100.0", "k_z = { value = 1.0").replace("k_E = { value = 12.0", "k_E = { value = 0.0")
    assert weak != text
    config = tmp_path / "weak.toml"
    config.write_text(weak)
    code = cli_main(["stability", "orbit", "--config", str(config), "--out", str(tmp_path / "out"), "--no-progress", "--workers", "1"])
    assert code == 2
    line = _error_line(capsys)
    assert "no orbit found" in line and "last residual" in line
    assert not (tmp_path / "out" / "orbit.json").exists()  # nothing half-written


@pytest.mark.parametrize("command", [["margins"], ["orbit"], ["map", "--x", "hfa.K_R_flight=10:100:2"]])
def test_out_that_is_a_file_is_rejected_before_computing(tmp_path, capsys, command):
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    assert cli_main(["stability", *command, "--out", str(afile)]) == 1
    assert "exists and is not a folder" in _error_line(capsys)
    assert afile.read_text() == "keep me"


def test_same_parameter_on_both_axes_and_bad_indices_are_rejected(tmp_path, capsys):
    argv = ["stability", "map", "--x", "robot.inertia_diag[0:2]=0.03:0.05:2", "--y", "robot.inertia_diag[1]=0.03:0.05:2",
            "--out", str(tmp_path)]  # fmt: skip
    assert cli_main(argv) == 1
    assert "set the same parameter entry" in _error_line(capsys)
    assert cli_main(["stability", "map", "--x", "robot.inertia_diag[5]=0.03:0.05:2", "--out", str(tmp_path)]) == 1
    assert "outside the 3-vector" in _error_line(capsys)
    assert cli_main(["stability", "orbit", "--workers", "0", "--out", str(tmp_path)]) == 1
    assert "--workers must be a positive integer" in _error_line(capsys)
