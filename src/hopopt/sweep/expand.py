"""Expansion of a `SweepSpec` into `RunPoint`s: samples of the axes, and each sample resolved.

`samples(spec)` lists the axis values of every sample (grid product, or a
Latin hypercube crossed with the list axes; uniform draws and the hypercube
come from `spec.sampling_seed`). `expand(spec)` resolves every sample once
(the `[fixed]` values, then the sample's, applied in order to the base
parameters, the scenario data, the spec's push, the sensing preset and the
controller settings) and multiplies it by the controllers and seeds. Every
resolution goes through the loaders' own validation (`hopopt.params.with_values`,
`hopopt.sim.scenario.scenario_from_data`, `ControllerSpec.check`), so a value
they would reject raises `SpecError` naming the axis and its value, before
anything runs. `with_nominals(spec)` fills each axis's nominal point.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import numpy as np

from hopopt.sweep.point import PushTrigger, RunPoint, canonical_json, controller_resolution, controller_spec, params_data
from hopopt.sweep.spec import NOISE_FIELDS, PARAM_SECTIONS, PUSH_FIELDS, PUSH_PHASES, PUSH_POINTS, PushTemplate, SpecError, SweepSpec

__all__ = ["samples", "expand", "with_nominals"]


# --------------------------------------------------------------------------- #
# Expansion
# --------------------------------------------------------------------------- #


def samples(spec: SweepSpec) -> list[dict]:
    """The axis values of every sample, in a fixed order (the first axis varies slowest)."""
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(spec.sampling_seed).spawn(max(1, len(spec.axes)))]
    if spec.combine == "grid":
        columns = []
        for axis, rng in zip(spec.axes, streams):
            if axis.kind == "uniform":
                columns.append([float(v) for v in rng.uniform(axis.lo, axis.hi, axis.count)])
            else:
                columns.append(list(axis.values))
        combos = [[]]
        for col in columns:
            combos = [c + [v] for c in combos for v in col]
        return [dict(zip((a.path for a in spec.axes), combo)) for combo in combos]
    n = spec.samples
    cube: dict[str, list] = {}
    for axis, rng in zip(spec.axes, streams):
        if axis.is_range:
            u = (rng.permutation(n) + rng.random(n)) / n
            cube[axis.path] = [float(axis.lo + x * (axis.hi - axis.lo)) for x in u]
    rows = [{p: cube[p][i] for p in cube} for i in range(n)]
    for axis in spec.axes:
        if not axis.is_range:
            rows = [{**r, axis.path: v} for r in rows for v in axis.values]
    return [{a.path: r[a.path] for a in spec.axes} for r in rows]


@dataclass
class _Resolved:
    plant_params: str
    controller_params: str
    scenario: str
    scenario_name: str
    scenario_source: str
    sensing: tuple
    trigger: PushTrigger | None
    overrides: tuple


def _base(spec: SweepSpec):
    from hopopt.params import load
    from hopopt.sim.scenario import scenario_data

    params = spec.base_params if spec.base_params is not None else load(spec.config)
    data, path = scenario_data(spec.scenario)
    return params, data, path


def _resolve(spec: SweepSpec, values: list[tuple[str, object]], base) -> _Resolved:
    """Apply (path, value) pairs in order to the base parameters, scenario, push, sensing and settings."""
    from hopopt.params import with_values
    from hopopt.sim.scenario import apply_scenario_values, scenario_from_data
    from hopopt.sim.sensing import preset

    params, data, scenario_path = base
    both: dict[str, object] = {}
    plant_only: dict[str, object] = {}
    scenario_values: dict[str, object] = {}
    push = spec.push
    sensing_name = spec.sensing or data.get("sensing", "ideal")
    sensing_fields: dict[str, float] = {}
    noise_scale = None
    overrides: dict[str, object] = {}
    for path, value in values:
        head, _, rest = path.partition(".")
        head = head.split("[", 1)[0]
        if head in PARAM_SECTIONS:
            both[path] = value
        elif head == "plant":
            plant_only[rest] = value
        elif head == "scenario":
            scenario_values[rest] = value
        elif head == "push":
            push = _push_value(path, push, rest, value)
        elif head == "sensing":
            if rest == "preset":
                sensing_name = value
            elif rest == "noise_scale":
                noise_scale = value
            else:
                sensing_fields[rest] = value
        elif head == "controller":
            overrides[rest] = value
    try:
        controller_params = with_values(params, both) if both else params
        plant_params = with_values(controller_params, plant_only) if plant_only else controller_params
    except ValueError as err:
        raise SpecError(_label(values, err)) from None

    # The spec's duration is the run's (RunPoint.duration, given to simulate), as `hopopt run
    # --duration` is: the scenario keeps its own, so a scenario push after the end of a short
    # run is simply not reached rather than an error.
    data = dict(data)
    trigger = None
    try:
        data = apply_scenario_values(data, scenario_values)
        if push is not None:
            pushes = list(data.get("push", []))
            trigger = _push_entry(push, len(pushes), pushes)
            data["push"] = pushes
        data["sensing"] = data.get("sensing", "ideal")
        scenario = scenario_from_data(data, scenario_path.stem, str(scenario_path))
    except ValueError as err:
        raise SpecError(_label(values, err, prefix="scenario.")) from None

    try:
        sensing = preset(sensing_name)
    except ValueError as err:
        raise SpecError(_label(values, err)) from None
    known = {f.name for f in dataclasses.fields(sensing)} - {"name", "kinematic_estimator", "latency"}
    for name, value in sensing_fields.items():
        if name not in known:
            raise SpecError(f"sensing.{name}: not a sensing field; choose from noise_scale, preset, {', '.join(sorted(known))}")
        if isinstance(value, str) or not value >= 0:
            raise SpecError(f"sensing.{name} = {value!r}: must be a non-negative number")
    sensing = dataclasses.replace(sensing, **sensing_fields)
    if noise_scale is not None:
        if isinstance(noise_scale, str) or not noise_scale >= 0:
            raise SpecError(f"sensing.noise_scale = {noise_scale!r}: must be a non-negative number")
        if not sensing.kinematic_estimator:
            raise SpecError(f"sensing.noise_scale: the {sensing.name!r} preset has no noise; use sensing = \"realistic\"")
        sensing = dataclasses.replace(sensing, **{f: getattr(sensing, f) * float(noise_scale) for f in NOISE_FIELDS})
    try:
        from hopopt.sim.sensing import LatencyModel

        if sensing.latency:
            LatencyModel(sensing, np.random.default_rng(0), 1.0 / params.hfa.rate_hz)
    except ValueError as err:
        raise SpecError(_label(values, err, prefix="sensing.")) from None
    del scenario
    return _Resolved(
        plant_params=canonical_json(params_data(plant_params)), controller_params=canonical_json(params_data(controller_params)),
        scenario=canonical_json(data), scenario_name=scenario_path.stem, scenario_source=str(scenario_path),
        sensing=tuple(dataclasses.asdict(sensing).items()), trigger=trigger, overrides=tuple(overrides.items()),
    )  # fmt: skip


def _label(values, err, prefix: str = "") -> str:
    """The failing key with the point's values: 'axes.plant.robot.mass = -1.0: robot.mass: must be positive'."""
    text = str(err)
    for path, value in values:
        tail = path.split(".", 1)[1] if path.split(".", 1)[0] in ("plant", "scenario") else path
        if text.startswith(tail) or text.startswith(prefix + tail):
            return f"axes.{path} = {value!r}: {text}"
    shown = ", ".join(f"{p} = {v!r}" for p, v in values)
    return f"{text} (at {shown})" if shown else text


def _push_value(path: str, push: PushTemplate, name: str, value) -> PushTemplate:
    kind = PUSH_FIELDS[name]
    if kind == "number" and (isinstance(value, (str, bool)) or not math.isfinite(value)):
        raise SpecError(f"axes.{path} = {value!r}: must be a number")
    if name == "phase" and value not in PUSH_PHASES:
        raise SpecError(f"axes.{path} = {value!r}: must be one of {PUSH_PHASES}")
    if name == "point" and value not in PUSH_POINTS:
        raise SpecError(f"axes.{path} = {value!r}: must be one of {PUSH_POINTS}")
    if name == "hop" and (isinstance(value, (str, bool)) or value < 1 or float(value) != int(value)):
        raise SpecError(f"axes.{path} = {value!r}: must be an integer >= 1")
    if name == "duration_s" and not value > 0:
        raise SpecError(f"axes.{path} = {value!r}: must be positive seconds")
    if name == "delay_s":
        if value < 0:
            raise SpecError(f"axes.{path} = {value!r}: must be non-negative seconds")
        return dataclasses.replace(push, delay_s=tuple((p, float(value)) for p in PUSH_PHASES))
    if name == "hop":
        value = int(value)
    return dataclasses.replace(push, **{name: value})


def _push_entry(push: PushTemplate, index: int, pushes: list) -> PushTrigger | None:
    """Append the spec's push to the scenario's push tables; the trigger when it starts by phase."""
    az, el = math.radians(push.direction_deg), math.radians(push.elevation_deg)
    force = [push.magnitude_N * math.cos(el) * math.cos(az), push.magnitude_N * math.cos(el) * math.sin(az), push.magnitude_N * math.sin(el)]
    entry = {"start_s": 0.0 if push.phase is not None else push.start_s, "duration_s": push.duration_s, "force_N": force}
    if isinstance(push.point, str):
        entry["point"] = push.point
    else:
        entry["point_m"] = list(push.point)
    pushes.append(entry)
    if push.phase is None:
        return None
    return PushTrigger(index, push.phase, push.hop, dict(push.delay_s)[push.phase])


def expand(spec: SweepSpec) -> list[RunPoint]:
    """Every run of the spec: samples x controllers x seeds, each resolved and checked."""
    import hopopt

    base = _base(spec)
    recorded = tuple(dict.fromkeys(
        a.path.split(".", 1)[1] if a.path.startswith("plant.") else a.path
        for a in spec.axes if a.path.split(".", 1)[0].split("[", 1)[0] in ("plant", *PARAM_SECTIONS)
    ))  # fmt: skip
    settings = dict(spec.controller_settings)
    checked: dict = {}
    points: list[RunPoint] = []
    for sample in samples(spec):
        values = list(spec.fixed) + list(sample.items())
        resolved = _resolve(spec, values, base)
        for name in spec.controllers:
            overrides = tuple(settings.get(name, ())) + resolved.overrides
            if (name, overrides) not in checked:
                try:
                    controller_spec(name, overrides).check()
                except ValueError as err:
                    key = "controllers" if not overrides else f"controller ({name})"
                    raise SpecError(f"{key}: {err}" + (f" (at {', '.join(f'{p} = {v!r}' for p, v in values)})" if values else "")) from None
                checked[(name, overrides)] = controller_resolution(name, overrides)
            for seed in spec.seeds:
                points.append(RunPoint(
                    index=len(points), controller=name, controller_overrides=overrides, plant=spec.plant,
                    sensing=resolved.sensing, seed=seed, duration=spec.duration or _scenario_duration(resolved.scenario),
                    plant_params=resolved.plant_params, controller_params=resolved.controller_params,
                    scenario=resolved.scenario, scenario_name=resolved.scenario_name, scenario_source=resolved.scenario_source,
                    push_trigger=resolved.trigger, axis_values=tuple(sample.items()), recorded_paths=recorded,
                    version=hopopt.__version__, controller_resolved=checked[(name, overrides)], engine=spec.engine,
                ))  # fmt: skip
    return points


def _scenario_duration(scenario_json: str) -> float:
    return float(json.loads(scenario_json)["duration_s"])


def with_nominals(spec: SweepSpec) -> SweepSpec:
    """Fill each axis's nominal value from the base (unless the spec's [nominal] gave one)."""
    from hopopt.params import scalar_path_value

    if all(a.nominal is not None for a in spec.axes):
        return spec
    params, data, _ = _base(spec)
    axes = []
    for axis in spec.axes:
        nominal = axis.nominal
        head, _, rest = axis.path.partition(".")
        head = head.split("[", 1)[0]
        try:
            if nominal is not None:
                pass
            elif head in PARAM_SECTIONS:
                nominal = scalar_path_value(params, axis.path)
            elif head == "plant":
                nominal = scalar_path_value(params, rest)
            elif head == "scenario":
                nominal = _scenario_value(data, rest)
            elif axis.path == "push.magnitude_N":
                nominal = 0.0
            elif axis.path == "sensing.noise_scale":
                nominal = 1.0
            elif head == "controller":
                nominal = _settings_value(rest)
        except ValueError as err:
            raise SpecError(f"axes.{axis.path}: {err}") from None
        axes.append(dataclasses.replace(axis, nominal=nominal))
    return dataclasses.replace(spec, axes=tuple(axes))


def _scenario_value(data: dict, path: str):
    from hopopt.sim.scenario import _split_scenario_path

    node = data
    for part in _split_scenario_path(path):
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return None
    return node if isinstance(node, (int, float, str)) and not isinstance(node, bool) else None


def _settings_value(path: str):
    try:
        from hopopt.mpc import load_settings
        from hopopt.mpc.settings import settings_to_dict

        node = settings_to_dict(load_settings())
        for part in path.split("."):
            node = node[part]
        return node if isinstance(node, (int, float, str)) and not isinstance(node, bool) else None
    except (KeyError, TypeError, ImportError):
        return None
