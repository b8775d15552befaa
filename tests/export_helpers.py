"""Helpers shared by the export and viewer tests: a parameter file with one changed length, short run folders."""

from __future__ import annotations

import re
from pathlib import Path

from hopopt.params import default_config_path, load


def config_with(tmp_path: Path, name: str, value: float) -> Path:
    """A copy of the packaged parameter file with `leg.<name>` set to `value` (m)."""
    text = default_config_path().read_text()
    changed, count = re.subn(rf"^({name}\s*=\s*\{{\s*value\s*=\s*)[-0-9.eE+]+", rf"\g<1>{value!r}", text, flags=re.M)
    assert count == 1, f"{name} not found once in the packaged config"
    path = tmp_path / f"{name}_{value}.toml"
    path.write_text(changed)
    assert getattr(load(path).robot.leg, name) == value
    return path


def short_run(out: Path, scenario: str = "indoor", plant: str = "srb", duration: float = 1.0) -> Path:
    """Run `scenario` closed loop (HFA) for `duration` s and return the run folder (log.npz, params.json)."""
    from hopopt.experiment import RunRequest, run

    request = RunRequest(scenario=scenario, controller="hfa", plant=plant, duration=duration)
    run(request, load(), out, progress=False, figures=False)
    return out
