"""One run of a sweep: a frozen, picklable `RunPoint`, its task key, and `run_point(point) -> row`.

A `RunPoint` carries everything that defines the run, already resolved on
the client (nothing on a worker depends on that worker's configuration
files): the parameter data of the plant and of the controller (they differ
under model error: `plant.` paths change the plant only), the raw scenario
data (with the spec's push and scenario values applied), the controller name
and its settings overrides, the plant, the sensing preset's fields, the seed,
the simulated duration (s) and the package version.

`RunPoint.key` is the sha256 of a canonical JSON of exactly those (parameter
values with their units, the scenario, controller + overrides, plant, sensing
fields, seed, duration, push trigger, version). The axis values are labels of
the point, not part of the key: the same run reached from two specs is one
result.

`run_point(point)` never raises: a run that raises gives a row with status
``"error"`` and the exception text; otherwise the status is ``"fell"`` or
``"ok"``. The row holds the summary metrics (`hopopt.analysis.metrics.summarize`),
flattened into scalar columns (``roll_range_deg_min``, ``vel_rmse_mps_x``,
``events_touchdown``...). Columns whose names start with ``wall_`` are
measured on the machine (wall time, real-time factor, controller step time)
or name the worker; every other column is a deterministic function of the key.

Push triggers: a spec push with ``phase = "flight" | "stance"`` starts
``delay_s`` after the liftoff (flight) or at the touchdown (stance) of the
``hop``-th hop. The time is found by a pilot run of the same point without
that push: up to the push's start the two runs are the same computation
(same seed, same inputs), so this is an event-triggered push. Pilots are
cached per worker process (one per controller, seed and non-push values).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import socket
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "RunPoint",
    "PushTrigger",
    "run_point",
    "controller_spec",
    "params_data",
    "flatten_summary",
    "canonical_json",
    "controller_resolution",
    "params_digest",
    "KEY_FORMAT",
    "MEASURED_PREFIX",
]

KEY_FORMAT = 1  # bump when the key's content changes meaning
MEASURED_PREFIX = "wall_"
# Summary keys measured on the machine under older names; prefixed with `wall_` in the row.
_MEASURED_KEYS = ("controller_step_us", "realtime_factor", "time_s")


def canonical_json(payload) -> str:
    """Sorted keys, no whitespace, floats by repr: the same content gives the same text everywhere."""
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON-serializable: {type(x).__name__}")


def params_data(params) -> dict:
    """`Params` as the parsed-TOML mapping `hopopt.params.validate` takes (value, unit, source, reason)."""
    data: dict[str, dict[str, dict]] = {}
    for dotted, quantity in params.rows():
        section, name = dotted.split(".", 1)
        value = list(quantity.value) if isinstance(quantity.value, tuple) else quantity.value
        data.setdefault(section, {})[name] = {"value": value, "unit": quantity.unit, "source": quantity.source, "reason": quantity.reason}
    return data


def _values_units(data: dict) -> dict:
    """The part of parameter data that defines a run: value and unit of every entry (not provenance text)."""
    return {section: {name: [entry["value"], entry["unit"]] for name, entry in table.items()} for section, table in data.items()}


def params_digest(params) -> str:
    """sha256 (hex) of the values and units of a `Params`: equal digests, equal models."""
    return hashlib.sha256(canonical_json(_values_units(params_data(params))).encode()).hexdigest()


@dataclass(frozen=True)
class PushTrigger:
    """Start the push at index `push_index` of the scenario's pushes `delay_s` (s) after the liftoff
    (phase "flight") or the touchdown (phase "stance") of hop number `hop` (1-based)."""

    push_index: int
    phase: str
    hop: int
    delay_s: float

    def to_json(self) -> dict:
        return {"push_index": self.push_index, "phase": self.phase, "hop": self.hop, "delay_s": self.delay_s}


@dataclass(frozen=True)
class RunPoint:
    """One run, fully resolved. Parameter and scenario data are canonical JSON strings (small,
    picklable, the same on every worker); `axis_values` ((path, value), ...) label the point."""

    index: int  # position in the spec's order
    controller: str  # built-in name or `package.module:factory`
    controller_overrides: tuple[tuple[str, object], ...]  # (dotted settings path, value)
    plant: str  # "srb" | "multibody"
    sensing: tuple[tuple[str, object], ...]  # every `SensingPreset` field, (name, value)
    seed: int
    duration: float  # s, simulated
    plant_params: str  # canonical JSON of the plant's parameter data (`params_data`)
    controller_params: str  # canonical JSON of the controller's parameter data
    scenario: str  # canonical JSON of the raw scenario data
    scenario_name: str
    scenario_source: str
    push_trigger: PushTrigger | None = None
    axis_values: tuple[tuple[str, object], ...] = ()
    recorded_paths: tuple[str, ...] = ()  # parameter paths whose plant and controller values go into the row
    version: str = ""
    controller_resolved: str = ""  # canonical JSON of the controller's resolved settings and timing (`controller_resolution`)
    engine: str = "python"  # simulate's engine; in the key only when not "python" (the keys of existing stores stay)
    keep_log: bool = False
    _key: str = field(default="", compare=False, repr=False)

    def key_payload(self) -> dict:
        """What the key hashes: everything that defines the run (not its labels)."""
        return {
            "key_format": KEY_FORMAT,
            "version": self.version,
            "controller": {"name": self.controller, "overrides": sorted([list(o) for o in self.controller_overrides], key=lambda o: o[0]),
                           "resolved": json.loads(self.controller_resolved) if self.controller_resolved else None},
            "plant": self.plant,
            **({"engine": self.engine} if self.engine != "python" else {}),
            "sensing": dict(self.sensing),
            "seed": self.seed,
            "duration_s": self.duration,
            "plant_params": _values_units(json.loads(self.plant_params)),
            "controller_params": _values_units(json.loads(self.controller_params)),
            "scenario": json.loads(self.scenario),
            "push_trigger": None if self.push_trigger is None else self.push_trigger.to_json(),
        }

    @property
    def key(self) -> str:
        """sha256 (hex) of `key_payload()`."""
        if not self._key:
            object.__setattr__(self, "_key", hashlib.sha256(canonical_json(self.key_payload()).encode()).hexdigest())
        return self._key

    def labels(self) -> dict:
        """The identity columns of this point's row: key, index, controller, seed, axis values."""
        out = {"key": self.key, "point": self.index, "controller": self.controller, "seed": self.seed}
        for path, value in self.axis_values:
            out[path] = value
        return out


# --------------------------------------------------------------------------- #
# Controllers: the one place that builds them
# --------------------------------------------------------------------------- #


def controller_spec(name: str, overrides: tuple[tuple[str, object], ...] = ()):
    """The picklable controller recipe of a run: `hopopt.experiment.ControllerSpec` (`.check()`
    raises ValueError naming the bad key; `(params) -> Controller`)."""
    from hopopt.experiment import ControllerSpec

    return ControllerSpec(name, tuple(overrides))


def _as_json_tree(x):
    import dataclasses

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _as_json_tree(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, dict):
        return {str(k): _as_json_tree(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_as_json_tree(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, np.generic):
        return x.item()
    return repr(x)


def controller_resolution(name: str, overrides: tuple[tuple[str, object], ...] = ()) -> str:
    """Canonical JSON of what the controller will be built with besides `Params`: the name, the
    resolved settings (MPC) and compute timing, as this installation resolves them."""
    spec = controller_spec(name, overrides)
    payload = {"name": name, "settings": _as_json_tree(spec.settings()), "timing": _as_json_tree(spec.timing())}
    return canonical_json(payload)


@functools.lru_cache(maxsize=32)
def _cached_resolution(name: str, overrides: tuple) -> str:
    return controller_resolution(name, overrides)


def _resolution_here(name: str, overrides: tuple) -> str:
    """`controller_resolution` as this process sees it, cached (the config files are read once per process)."""
    try:
        return _cached_resolution(name, overrides)
    except TypeError:  # an unhashable override value
        return controller_resolution(name, overrides)


# --------------------------------------------------------------------------- #
# Rows
# --------------------------------------------------------------------------- #


def flatten_summary(summary: dict) -> dict:
    """Nested summary values as scalar columns: dicts `key_sub`, `[min, max]` ranges `key_min`/`key_max`,
    other lists `key_0`, `key_1`...; measured quantities get the `wall_` prefix."""
    out: dict = {}

    def put(name: str, value):
        if isinstance(value, dict):
            for sub, v in value.items():
                put(f"{name}_{sub}", v)
        elif isinstance(value, (list, tuple)):
            if "range" in name and len(value) == 2:
                put(f"{name}_min", value[0])
                put(f"{name}_max", value[1])
            else:
                for i, v in enumerate(value):
                    put(f"{name}_{i}", v)
        else:
            if isinstance(value, np.generic):
                value = value.item()
            if isinstance(value, float) and not math.isfinite(value):
                value = None
            out[name] = value

    for key, value in summary.items():
        name = key
        if not key.startswith(MEASURED_PREFIX) and any(key == m or key.startswith(m + "_") for m in _MEASURED_KEYS):
            name = MEASURED_PREFIX + key
        put(name, value)
    return out


def _trigger_time(events: list[tuple[str, float]], trigger: PushTrigger) -> float | None:
    """Start time (s) of a triggered push from a pilot run's events, or None when the hop never came."""
    from hopopt.analysis.metrics import MIN_FLIGHT

    touchdowns, last_liftoff = [], None
    for name, t in events:  # the hops of `hop_touchdowns`: a touchdown ending a flight of at least MIN_FLIGHT
        if name == "liftoff":
            last_liftoff = t
        elif name == "touchdown":
            if (last_liftoff is None and not touchdowns) or (last_liftoff is not None and t - last_liftoff >= MIN_FLIGHT):
                touchdowns.append(t)
            last_liftoff = None
    if len(touchdowns) < trigger.hop:
        return None
    t_td = touchdowns[trigger.hop - 1]
    if trigger.phase == "stance":
        return t_td + trigger.delay_s
    liftoffs = [t for name, t in events if name == "liftoff" and t > t_td]
    return liftoffs[0] + trigger.delay_s if liftoffs else None


@functools.lru_cache(maxsize=64)
def _pilot_events(pilot_json: str) -> tuple[tuple[tuple[str, float], ...], str]:
    """Events of the pilot run (the point without its triggered push) and how it ended; cached per process."""
    spec = json.loads(pilot_json)
    point = RunPoint(**{**spec, "sensing": tuple(map(tuple, spec["sensing"])),
                        "controller_overrides": tuple(map(tuple, spec["controller_overrides"])), "push_trigger": None})
    result = _simulate(point).result
    ended = f"fell at {result.meta['fall_time_s']:.3f} s" if result.meta.get("fell") else "did not fall"
    return tuple((e.name, float(e.t)) for e in result.log.events), ended


def _pilot_json(point: RunPoint) -> str:
    data = json.loads(point.scenario)
    pushes = list(data.get("push", []))
    del pushes[point.push_trigger.push_index]
    data["push"] = pushes
    return canonical_json({
        "index": 0, "controller": point.controller, "controller_overrides": point.controller_overrides, "plant": point.plant,
        "sensing": point.sensing, "seed": point.seed, "duration": point.duration, "plant_params": point.plant_params,
        "controller_params": point.controller_params, "scenario": canonical_json(data), "scenario_name": point.scenario_name,
        "scenario_source": point.scenario_source, "version": point.version,
    })  # fmt: skip


def _resolved_scenario(point: RunPoint):
    """The point's `Scenario`; a triggered push gets its start time from the pilot run."""
    from hopopt.sim.scenario import ScenarioError, scenario_from_data

    data = json.loads(point.scenario)
    start = None
    if point.push_trigger is not None:
        trigger = point.push_trigger
        events, ended = _pilot_events(_pilot_json(point))
        start = _trigger_time(list(events), trigger)
        if start is None:
            what = "touchdown" if trigger.phase == "stance" else "liftoff"
            raise ScenarioError(f"push.phase: the run without the push has no {what} of hop {trigger.hop} "
                                f"within {point.duration:g} s ({ended})")
        data["push"][trigger.push_index]["start_s"] = start
    return scenario_from_data(data, point.scenario_name, point.scenario_source), start


@dataclass(frozen=True)
class _Simulated:
    result: object  # SimResult
    plant_params: object  # Params
    controller: object  # Controller
    controller_params: object  # the Params the controller was built from


def _simulate(point: RunPoint, scenario=None) -> _Simulated:
    """Build both parameter sets, the controller and the sensing preset, and simulate."""
    from hopopt.params import validate
    from hopopt.sim import simulate
    from hopopt.sim.scenario import scenario_from_data
    from hopopt.sim.sensing import SensingPreset

    plant_params = validate(json.loads(point.plant_params), "sweep point (plant)")
    controller_params = validate(json.loads(point.controller_params), "sweep point (controller)")
    if scenario is None:
        scenario = scenario_from_data(json.loads(point.scenario), point.scenario_name, point.scenario_source)
    if point.controller_resolved and _resolution_here(point.controller, point.controller_overrides) != point.controller_resolved:
        raise RuntimeError(f"this worker resolves the settings or timing of {point.controller!r} differently from the client "
                           "that planned the sweep (a different hopopt installation or config files?)")
    controller = controller_spec(point.controller, point.controller_overrides)(controller_params)
    result = simulate(plant_params, scenario, controller, plant=point.plant, sensing=SensingPreset(**dict(point.sensing)),
                      seed=point.seed, duration=point.duration, progress=False, engine=point.engine)
    return _Simulated(result, plant_params, controller, controller_params)


def run_point(point: RunPoint) -> dict:
    """Run one point and return its row (see the module docstring); never raises for a failed run."""
    from hopopt.analysis.metrics import summarize
    from hopopt.params import Params, scalar_path_value

    started = time.perf_counter()
    row: dict = {"key": point.key, "status": "error", "error": None}
    try:
        scenario, push_start = _resolved_scenario(point)
        run = _simulate(point, scenario)
        result, plant_params, controller, built_from = run.result, run.plant_params, run.controller, run.controller_params
        summary = summarize(result.log, plant_params)
        summary["controller_class"] = type(controller).__name__
        summary["controller"] = point.controller
        row.update(flatten_summary(summary))
        row["key"], row["error"] = point.key, None
        row["status"] = "fell" if summary.get("fell") else "ok"
        if push_start is not None:
            row["push_start_s"] = push_start
        # What the plant and the controller were really built with: the controller's own copy when it keeps one.
        used = getattr(controller, "params", None)
        controller_params = used if isinstance(used, Params) else built_from
        row["plant_params_sha256"] = params_digest(plant_params)
        row["controller_params_sha256"] = params_digest(controller_params)
        for path in point.recorded_paths:
            row[f"plant_param.{path}"] = scalar_path_value(plant_params, path)
            row[f"controller_param.{path}"] = scalar_path_value(controller_params, path)
        if point.keep_log:
            with tempfile.TemporaryDirectory() as tmp:
                row["_log_npz"] = result.log.save(Path(tmp) / "log.npz").read_bytes()
    except Exception as err:  # a failed run is a row, never the end of the sweep
        row["status"] = "error"
        row["error"] = f"{type(err).__name__}: {err}"
    row["wall_run_s"] = time.perf_counter() - started
    row["wall_worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row
