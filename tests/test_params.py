"""Parameter loading: the default file, and every rejection rule of `hopopt.params`."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from hopopt import params as hp
from hopopt.cli import main as cli_main


@pytest.fixture(scope="module")
def raw() -> dict:
    return tomllib.loads(hp.default_config_path().read_text())


def _with(raw: dict, dotted: str, value, key: str = "value") -> dict:
    data = copy.deepcopy(raw)
    section, name = dotted.split(".")
    data[section][name][key] = value
    return data


def _rejects(data: dict, field: str, words: str) -> None:
    with pytest.raises(hp.ParameterError) as info:
        hp.validate(data)
    message = str(info.value)
    assert message.startswith(field), message
    assert words in message, message


def test_default_file_values_and_derived_quantities():
    p = hp.load()
    assert p.robot.mass == 3.75 and p.robot.leg_mass == 0.35 and p.robot.l0 == 0.464
    lim = p.robot.limits
    assert math.isclose(lim.T_max, 0.82 * 3.75 * 9.81) and math.isclose(lim.T_base, 0.02 * 3.75 * 9.81)
    assert p.hfa.k_z == 1100 and p.hfa.k_E == 12 and p.hfa.k_v == 0.16 and p.hfa.k_r == 0.14
    assert math.isclose(p.robot.leg.foot_mass, 0.35 - 3 * (0.04 + 0.06))
    # Rotors sit between the chains, at 30, 150 and 270 deg.
    np.testing.assert_allclose(np.degrees(p.robot.rotors.azimuths), [30, 150, 270])
    assert np.allclose(p.robot.inertia, p.robot.inertia.T)


def test_every_value_has_provenance(raw):
    p = hp.load()
    for name, q in p.rows():
        assert q.source in ("paper", "paper, interpreted", "assumed"), name
        assert q.reason.strip(), name
    # Table I's attitude gains have no units in the paper: their reading is an interpretation.
    for name in ("K_R_stance", "K_omega_stance", "K_R_flight", "K_omega_flight"):
        assert p.quantities[f"hfa.{name}"].source == "paper, interpreted", name
    table_i = {"robot.mass", "robot.l0", "hfa.h_des", "hfa.delta_td", "limits.tau_max", "limits.t_max",
               "limits.T_max_ratio", "limits.rho", "limits.mu", "hfa.k_z", "hfa.b_z", "hfa.k_E"}
    assert all(p.quantities[n].source == "paper" for n in table_i)
    assert p.quantities["robot.inertia_diag"].source == "assumed"


def test_parameters_are_immutable():
    p = hp.load()
    with pytest.raises(AttributeError):
        p.robot.mass = 4.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        p.robot.inertia[0, 0] = 1.0


def test_unknown_keys_are_rejected(raw):
    data = copy.deepcopy(raw)
    data["robot"]["masss"] = {"value": 1.0, "unit": "kg", "source": "assumed", "reason": "typo"}
    _rejects(data, "robot.masss", "unknown key")
    data = copy.deepcopy(raw)
    data["robott"] = {}
    _rejects(data, "robott", "unknown section")
    _rejects(_with(raw, "robot.mass", "x", key="comment"), "robot.mass", "unknown key")


def test_missing_key_is_rejected(raw):
    data = copy.deepcopy(raw)
    del data["limits"]["tau_max"]
    _rejects(data, "limits.tau_max", "missing")


@pytest.mark.parametrize(
    "field, value",
    [("robot.mass", "3.75"), ("robot.mass", True), ("hfa.friction_polygon_sides", 8.5), ("robot.inertia_diag", [0.04, 0.04]),
     ("leg.chain_azimuths", 90.0)],
)
def test_wrong_types_are_rejected(raw, field, value):
    _rejects(_with(raw, field, value), field, "must be")


def test_wrong_unit_is_rejected(raw):
    _rejects(_with(raw, "robot.l0", "mm", key="unit"), "robot.l0", "unit must be 'm'")


def test_bad_source_is_rejected(raw):
    _rejects(_with(raw, "robot.l0", "guess", key="source"), "robot.l0", "source must be")


@pytest.mark.parametrize(
    "field", ["robot.mass", "robot.leg_mass", "limits.tau_max", "limits.t_max", "leg.upper_length", "leg.lower_length",
              "robot.l0", "rotors.arm_radius", "hfa.rate_hz", "hfa.touchdown_offset_max"]
)
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_masses_limits_lengths_are_rejected(raw, field, value):
    _rejects(_with(raw, field, value), field, "must be positive")


def test_foot_spin_radius_may_be_zero_but_not_negative(raw):
    _rejects(_with(raw, "leg.foot_spin_radius", -0.001), "leg.foot_spin_radius", "must be non-negative")
    assert hp.validate(_with(raw, "leg.foot_spin_radius", 0.0)).robot.leg.foot_spin_radius == 0.0  # no spin friction


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("field", ["robot.mass", "hfa.k_z", "robot.inertia_offdiag", "rotors.height"])
def test_nan_and_inf_are_rejected(raw, field, value):
    data = _with(raw, field, [0.0, value, 0.0] if field == "robot.inertia_offdiag" else value)
    _rejects(data, field, "must be finite")


def test_inertia_not_positive_definite_is_rejected(raw):
    _rejects(_with(raw, "robot.inertia_offdiag", [0.05, 0.0, 0.0]), "robot.inertia_offdiag", "positive definite")


def test_inertia_breaking_triangle_inequality_is_rejected(raw):
    _rejects(_with(raw, "robot.inertia_diag", [0.01, 0.01, 0.03]), "robot.inertia_diag", "triangle inequality")


def test_T_base_above_T_max_is_rejected(raw):
    _rejects(_with(raw, "limits.rho", 0.9), "limits.rho", "exceeds T_max")


def test_leg_that_cannot_reach_l0_is_rejected(raw):
    _rejects(_with(raw, "leg.lower_length", 0.25), "leg.lower_length", "cannot reach l0")
    _rejects(_with(raw, "robot.l0", 0.02), "robot.l0", "below the hip plane")


def test_leg_mass_consistency_is_checked(raw):
    _rejects(_with(raw, "robot.leg_mass", 4.0), "robot.leg_mass", "below robot.mass")
    _rejects(_with(raw, "leg.lower_link_mass", 0.2), "leg.upper_link_mass", "exceed robot.leg_mass")


def test_spin_directions_must_be_signs(raw):
    _rejects(_with(raw, "rotors.spin_directions", [1.0, 0.5, 1.0]), "rotors.spin_directions[1]", "+1 or -1")


def test_load_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(FileNotFoundError):
        hp.load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nmass = 1")
    with pytest.raises(hp.ParameterError, match="not valid TOML"):
        hp.load(bad)


def test_cli_params_check_exit_codes(tmp_path, raw, capsys):
    assert cli_main(["params", "check", str(hp.default_config_path())]) == 0
    text = hp.default_config_path().read_text().replace("value = 20.0, unit = \"N m\"", "value = -20.0, unit = \"N m\"")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    assert cli_main(["params", "check", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "limits.tau_max" in err and "must be positive" in err


def test_cli_params_show_lists_every_value(capsys):
    assert cli_main(["params", "show"]) == 0
    out = capsys.readouterr().out
    for name, q in hp.load().rows():
        assert name in out
    assert "assumed" in out and "paper" in out


def test_console_script_is_installed():
    # The entry point resolves from any folder after `pip install .`.
    result = subprocess.run([sys.executable, "-m", "hopopt.cli", "params", "check", str(hp.default_config_path())],
                            capture_output=True, text=True, cwd="/")
    assert result.returncode == 0, result.stderr


# --------------------------------------------------------------------------- #
# Readings of Table I's attitude gains, changed copies by dotted path
# --------------------------------------------------------------------------- #


def _per_inertia(raw: dict, phase: str) -> dict:
    data = _with(raw, f"hfa.gain_units_{phase}", "per_inertia")
    data = _with(data, f"hfa.K_R_{phase}", "1/s^2", key="unit")
    return _with(data, f"hfa.K_omega_{phase}", "1/s", key="unit")


def test_attitude_gains_moment_reading_is_table_one_as_written(raw):
    p = hp.with_gain_reading(hp.with_gain_reading(hp.validate(raw), "flight", "moment"), "stance", "moment")
    for phase, (k_r, k_w) in {"stance": (100.0, 1.0), "flight": (60.0, 40.0)}.items():
        gains = hp.attitude_gains(p, phase)
        assert gains.reading == "moment"
        np.testing.assert_array_equal(gains.K_R, [k_r, k_r])
        np.testing.assert_array_equal(gains.K_omega, [k_w, k_w])


def test_attitude_gains_per_inertia_multiply_by_each_axis_inertia(raw):
    # Unequal roll and pitch inertia: each axis is scaled with its own moment.
    data = _with(_per_inertia(raw, "flight"), "robot.inertia_diag", [0.04, 0.05, 0.03])
    p = hp.with_gain_reading(hp.validate(data), "stance", "moment")
    flight, stance = hp.attitude_gains(p, "flight"), hp.attitude_gains(p, "stance")
    np.testing.assert_allclose(flight.K_R, [60 * 0.04, 60 * 0.05], rtol=1e-15)
    np.testing.assert_allclose(flight.K_omega, [40 * 0.04, 40 * 0.05], rtol=1e-15)
    np.testing.assert_array_equal(stance.K_R, [100.0, 100.0])  # the other phase keeps its own reading
    # The moment PD on I is the per-inertia PD on 1: K / I is what was written.
    np.testing.assert_allclose(flight.K_R / flight.inertia_rp, 60.0)


def test_gain_units_must_match_the_units_written(raw):
    _rejects(_with(raw, "hfa.gain_units_flight", "moment"), "hfa.K_R_flight", "'N m/rad'")
    _rejects(_with(raw, "hfa.gain_units_stance", "per_inertia"), "hfa.K_R_stance", "'1/s^2'")
    _rejects(_with(raw, "hfa.K_omega_stance", "1/s", key="unit"), "hfa.K_omega_stance", "'N m s/rad'")
    _rejects(_with(raw, "hfa.gain_units_stance", "per_mass"), "hfa.gain_units_stance", "must be one of")
    with pytest.raises(ValueError, match="phase"):
        hp.attitude_gains(hp.validate(raw), "hover")


def test_with_values_changes_scalars_entries_and_slices_and_validates(params):
    changed = hp.with_values(params, {"hfa.K_omega_flight": 1.8, "robot.inertia_diag[0:2]": 0.06, "robot.inertia_offdiag[2]": 0.001})
    assert changed.hfa.K_omega_flight == 1.8 and params.hfa.K_omega_flight == 40.0  # the original is untouched
    np.testing.assert_array_equal(np.diag(changed.robot.inertia), [0.06, 0.06, 0.03])
    assert changed.robot.inertia[1, 2] == 0.001 and changed.robot.inertia[2, 1] == 0.001
    assert hp.scalar_path_value(changed, "robot.inertia_diag[1]") == 0.06
    # Everything not named is the same parameter set.
    same = hp.with_values(params, {})
    assert same.hfa == params.hfa
    assert {k: q.value for k, q in same.quantities.items()} == {k: q.value for k, q in params.quantities.items()}
    assert hp.with_values(params, {"hfa.friction_polygon_sides": 12}).hfa.friction_polygon_sides == 12


@pytest.mark.parametrize(
    "values, words",
    [
        ({"hfa.nope": 1.0}, "hfa.nope: no such parameter"),
        ({"robot.inertia_diag": 0.05}, "is a vector of 3"),
        ({"hfa.k_z[0]": 5.0}, "is a scalar"),
        ({"hfa.gain_units_flight": 1.0}, "is not a numeric parameter"),
        ({"hfa.k_z": -1.0}, "hfa.k_z: must be positive"),
        ({"robot.inertia_diag[0:2]": 0.001}, "triangle inequality"),  # the loader's cross-checks run too
        ({"hfa.k_z": "big"}, "must be a number"),
        ({"robot.inertia_diag[x]": 1.0}, "index must look like"),
    ],
)
def test_with_values_rejects_what_the_loader_would(params, values, words):
    with pytest.raises(hp.ParameterError, match=words.replace("[", r"\[")):
        hp.with_values(params, values)


def test_with_gain_reading_keeps_the_numbers_and_changes_their_meaning(params):
    params = hp.with_gain_reading(params, "flight", "moment")
    flight = hp.with_gain_reading(params, "flight", "per_inertia")
    assert flight.hfa.K_R_flight == params.hfa.K_R_flight and flight.hfa.gain_units_flight == "per_inertia"
    assert flight.quantities["hfa.K_omega_flight"].unit == "1/s"
    np.testing.assert_allclose(hp.attitude_gains(flight, "flight").K_omega, 40.0 * 0.045)
    back = hp.with_gain_reading(flight, "flight", "moment")
    assert back.hfa == params.hfa
    with pytest.raises(ValueError, match="reading"):
        hp.with_gain_reading(params, "flight", "per_mass")
