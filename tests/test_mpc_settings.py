"""MPC settings: the packaged file, every rejection rule of `hopopt.mpc.settings`, overrides."""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib

import pytest

from hopopt.mpc import settings as ms


@pytest.fixture(scope="module")
def raw() -> dict:
    return tomllib.loads(ms.default_settings_path().read_text())


def _rejects(data: dict, field: str, words: str) -> None:
    with pytest.raises(ms.SettingsError) as info:
        ms.settings_from_dict(data)
    message = str(info.value)
    assert message.startswith(field), message
    assert words in message, message


def _leaves(cls, prefix=""):
    for f in dataclasses.fields(cls):
        if f.name == "source_path":
            continue
        tp = ms._field_type(cls, f)
        if dataclasses.is_dataclass(tp):
            yield from _leaves(tp, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f


def test_packaged_file_lists_every_field_and_matches_the_defaults(raw):
    # No silent defaults: every field of the dataclass tree is written in the file...
    for dotted, _ in _leaves(ms.MPCSettings):
        node = raw
        for part in dotted.split("."):
            assert part in node, f"{dotted} missing from configs/mpc.toml"
            node = node[part]
    # ... and every field carries a unit and a documentation string.
    for dotted, f in _leaves(ms.MPCSettings):
        assert f.metadata.get("unit") and f.metadata.get("doc"), dotted
    loaded = ms.load_settings()
    assert loaded == ms.MPCSettings()
    assert loaded.horizon_steps(1) == 2 * loaded.schedule.stance_steps + loaded.schedule.flight_steps
    assert loaded.horizon_steps(0) == loaded.schedule.stance_steps + 2 * loaded.schedule.flight_steps


def test_settings_are_frozen():
    s = ms.MPCSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.weights.attitude = 1.0  # type: ignore[misc]


def test_unknown_keys_are_rejected_with_the_field_named(raw):
    data = copy.deepcopy(raw)
    data["weights"]["attitud"] = 1.0
    _rejects(data, "weights.attitud", "unknown key")
    data = copy.deepcopy(raw)
    data["nmpc"]["full"]["tol"] = 1e-6
    _rejects(data, "nmpc.full.tol", "unknown key")
    data = copy.deepcopy(raw)
    data["solver"] = {}
    _rejects(data, "solver", "unknown key")


@pytest.mark.parametrize(
    "dotted, value, words",
    [
        ("weights.attitude", -1.0, "non-negative"),
        ("weights.attitude", True, "must be a number"),
        ("weights.attitude", "big", "must be a number"),
        ("weights.attitude", math.inf, "finite"),
        ("schedule.stance_steps", 8.5, "integer"),
        ("schedule.stance_steps", 0, "positive"),
        ("loop.rate_hz", 0.0, "positive"),
        ("loop.solve_on_phase_change", 1, "true or false"),
        ("convex.warm_start", "maybe", "must be one of"),
        ("nmpc.full.solver", "snopt", "must be one of"),
        ("nmpc.transcription", 3, "string"),
        ("constraints.mu", math.nan, "NaN"),
    ],
)
def test_bad_values_are_rejected(raw, dotted, value, words):
    data = copy.deepcopy(raw)
    node = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node[part]
    node[parts[-1]] = value
    _rejects(data, dotted, words)


def test_cross_field_rules(raw):
    data = copy.deepcopy(raw)
    data["loop"]["solve_rate_hz"] = 1000.0
    _rejects(data, "loop.solve_rate_hz", "must not exceed loop.rate_hz")
    data = copy.deepcopy(raw)
    data["schedule"]["flight_steps"] = 5
    _rejects(data, "schedule.flight_steps", "even")
    data = copy.deepcopy(raw)
    data["constraints"]["torque_margin"] = 1.5
    _rejects(data, "constraints.torque_margin", "at most 1")
    data = copy.deepcopy(raw)
    data["constraints"]["friction_polygon_sides"] = 2
    _rejects(data, "constraints.friction_polygon_sides", "at least 3")


def test_deadline_may_be_infinite_and_missing_keys_take_defaults():
    s = ms.settings_from_dict({"loop": {"solve_deadline_ms": math.inf}})
    assert math.isinf(s.loop.solve_deadline_ms)
    assert s.weights == ms.CostWeights()


def test_overrides_are_validated_like_a_file():
    s = ms.with_overrides(ms.load_settings(), {"nmpc.full.solver": "sqpmethod", "weights.apex_height": 10})
    assert s.nmpc.full.solver == "sqpmethod" and s.weights.apex_height == 10.0
    with pytest.raises(ms.SettingsError, match="^weights.apex: unknown key"):
        ms.with_overrides(s, {"weights.apex": 1.0})
    with pytest.raises(ms.SettingsError, match="^nmpc.rti.qpsol: must be one of"):
        ms.with_overrides(s, {"nmpc.rti.qpsol": "gurobi"})
    with pytest.raises(TypeError):
        ms.with_overrides({"loop": {}}, {})  # type: ignore[arg-type]


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(FileNotFoundError):
        ms.load_settings(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop\nrate_hz = 1")
    with pytest.raises(ms.SettingsError, match="not valid TOML"):
        ms.load_settings(bad)
