"""`engine = "compiled"` in a sweep spec: the same rows as the Python engine, a key of its own, refusals up front."""

from __future__ import annotations

import math

import pytest

from hopopt.sweep import run_points, spec_from_dict
from hopopt.sweep.spec import SpecError

SPEC = {
    "scenario": "indoor", "controllers": ["hfa-onboard"], "plant": "srb", "sensing": "realistic", "seeds": "0-1",
    "duration_s": 1.2, "axes": {"robot.mass": [3.5, 3.9]},
}  # fmt: skip


def _rows(engine: str) -> list[dict]:
    spec = spec_from_dict({**SPEC, "engine": engine}, default_name=f"compiled_{engine}")
    return sorted(run_points(spec.points(), workers=0, progress=False), key=lambda r: (r["robot.mass"], r["seed"]))


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def test_the_compiled_engine_gives_the_python_engine_rows():
    python, compiled = _rows("python"), _rows("compiled")
    assert len(python) == len(compiled) == 4 and all(r["status"] == "ok" for r in python + compiled)
    for a, b in zip(python, compiled):
        # Every measured quantity of the run (not the wall-clock ones, nor the key) is the same: the engines run
        # the same computation (hopopt.sim.compiled_loop), and the mass axis moved the plant in both.
        keys = [k for k in a if not k.startswith("wall_") and k not in ("key", "elapsed_s", "runtime_s")]
        different = [k for k in keys if not _same(a[k], b.get(k))]
        assert not different, {k: (a[k], b.get(k)) for k in different}
        assert a["key"] != b["key"]  # a store keeps the two engines' rows apart
    # The mass axis reached the plant on both engines: the heavier robot compresses its leg further.
    assert python[-1]["peak_compression_mm"] > python[0]["peak_compression_mm"]
    assert all(r["plant_param.robot.mass"] == r["robot.mass"] for r in compiled)


def test_the_python_engine_keeps_the_keys_it_had():
    default = spec_from_dict(dict(SPEC), default_name="default").points()
    explicit = spec_from_dict({**SPEC, "engine": "python"}, default_name="explicit").points()
    assert [p.key for p in default] == [p.key for p in explicit]
    assert "engine" not in default[0].key_payload()


@pytest.mark.parametrize("change, message", [
    ({"engine": "fast"}, "engine: must be 'python' or 'compiled'"),
    ({"engine": "compiled", "controllers": ["hfa"]}, "onboard HFA twin only"),
    ({"engine": "compiled", "plant": "multibody"}, "SRB plant only"),
])  # fmt: skip
def test_what_the_compiled_engine_cannot_run_is_refused_before_any_run(change, message):
    with pytest.raises(SpecError, match=message):
        spec_from_dict({**SPEC, **change}, default_name="bad")


def test_cli_sweep_takes_engine():
    from hopopt.cli import build_parser

    assert build_parser().parse_args(["sweep", "push_map", "--out", "x", "--engine", "compiled"]).engine == "compiled"
    assert build_parser().parse_args(["sweep", "push_map", "--out", "x"]).engine is None
