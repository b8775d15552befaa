"""Sweep specifications: a validated TOML file that expands into `RunPoint`s.

File layout (every key is checked; errors raise `SpecError`, a ValueError
whose message starts with the dotted key, e.g. ``axes.plant.robot.mass``)::

    name = "model_error"
    description = "..."
    scenario = "indoor"              # packaged name or a path (relative to this file)
    config = "my_robot.toml"         # optional parameter file (default: the packaged one)
    controllers = ["hfa", "mpc"]     # built-in names or package.module:factory
    plant = "srb"                    # "srb" | "multibody"
    sensing = "ideal"                # "ideal" | "realistic" (default: the scenario's)
    seeds = "0-4"                    # "A-B", "0,2,5" or a list of integers
    duration_s = 3.0                 # simulated s (default: the scenario's)
    combine = "grid"                 # "grid" (product of the axes) | "latin_hypercube"
    samples = 32                     # uniform axes' draws; the hypercube's size
    sampling_seed = 0                # seeds uniform draws and the hypercube
    engine = "python"                # "python" | "compiled" (whole ticks in C++: SRB plant, hfa-onboard only)

    [fixed]                          # single values, any axis path (not columns of the rows)
    "scenario.command.v_x_mps" = [0.0]

    [controller_settings.mpc]        # settings overrides of one controller (mpc.toml paths)
    "loop.solve_rate_hz" = 100.0

    [push]                           # optional: one push added to the scenario, target of push.* axes
    point = "trunk"                  # "trunk", "rotor_1".."rotor_3", or point_m = [x, y, z] (m, body)
    duration_s = 0.05
    magnitude_N = 0.0                # |F|, N
    direction_deg = 0.0              # azimuth of F in the world x-y plane, from +x towards +y
    elevation_deg = 0.0              # above the horizontal plane
    phase = "flight"                 # "flight" | "stance" (event-triggered) ... or start_s = 1.2 (fixed time)
    hop = 1                          # the hop whose flight or stance is pushed (1-based)
    delay_s = {flight = 0.1, stance = 0.0}   # after that hop's liftoff (flight) or touchdown (stance)

    [axes]                           # path = values; the order of the axes is the order of the columns
    "plant.robot.mass" = "3.0:4.5:7"                 # LO:HI:N, a linear grid
    "robot.inertia_diag[0:2]" = [0.03, 0.045, 0.06]  # a list (numbers, or strings where a name is expected)
    "scenario.terrain[0].mu" = {uniform = [0.2, 0.8], count = 8}   # seeded uniform draws
    "sensing.noise_scale" = "uniform(0.5, 2.0)"      # count = samples

    [nominal]                        # optional: the operating point marked on the figures
    "plant.robot.mass" = 3.75

Axis paths (the namespace is the first part):

* ``robot.``, ``leg.``, ``rotors.``, ``limits.``, ``hfa.`` (`hopopt params show`):
  the parameter in the plant AND in the controller's model;
* ``plant.<parameter path>``: the plant's only -- MODEL ERROR, the controller keeps
  the nominal value (a plain path on the same parameter sets what it believes);
* ``scenario.<path>``: a field of the scenario file (`hopopt.sim.scenario`):
  ``scenario.terrain[0].mu``, ``scenario.terrain[0].stiffness_Npm``,
  ``scenario.terrain[0].slope_deg``, ``scenario.push[0].force_N[0]``,
  ``scenario.wind.mean_mps[0]``...;
* ``push.magnitude_N``, ``push.direction_deg``, ``push.elevation_deg``,
  ``push.duration_s``, ``push.start_s``, ``push.phase``, ``push.hop``,
  ``push.delay_s``, ``push.point``: the spec's ``[push]`` (the force is
  magnitude x (cos el cos dir, cos el sin dir, sin el) in the world frame);
* ``sensing.noise_scale`` (multiplies every noise and bias standard deviation
  of the preset; not the encoder resolution nor the link latency),
  ``sensing.<SensingPreset field>`` (e.g. ``sensing.latency_mean``, s),
  ``sensing.preset`` (``["ideal", "realistic"]``);
* ``controller.<settings path>``: the controller settings of every controller
  of the spec (`mpc.toml` paths for the MPCs, ``timing.`` paths).

``combine = "grid"`` takes the product of all axes (a uniform axis gives its
draws). ``combine = "latin_hypercube"`` draws ``samples`` points, stratified
on every range axis (LO:HI:N and uniform axes, over [LO, HI]); list axes are
crossed with the hypercube. Every point times every controller times every
seed is one run. Every point is resolved (parameters validated, scenario
parsed, controller settings checked) when the spec is expanded, before any run.

The nominal value of an axis (marked on the figures) is the base value of its
parameter, scenario field or sensing field, 0 N for ``push.magnitude_N``,
1 for ``sensing.noise_scale``, unless ``[nominal]`` says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hopopt.fileio import read_toml
from hopopt.sweep.point import RunPoint

__all__ = ["SpecError", "Axis", "PushTemplate", "SweepSpec", "load_spec", "spec_from_dict", "NOISE_FIELDS", "PARAM_SECTIONS"]

PARAM_SECTIONS = ("robot", "leg", "rotors", "limits", "hfa")
NAMESPACES = ("plant", *PARAM_SECTIONS, "scenario", "push", "sensing", "controller")
NOISE_FIELDS = ("attitude_noise", "attitude_bias", "gyro_noise", "gyro_bias", "encoder_noise", "joint_rate_noise")
PUSH_FIELDS = {
    "magnitude_N": "number", "direction_deg": "number", "elevation_deg": "number", "duration_s": "number",
    "start_s": "number", "phase": "choice", "hop": "int", "delay_s": "number", "point": "choice",
}  # fmt: skip
PUSH_PHASES = ("flight", "stance")
PUSH_POINTS = ("trunk", "rotor_1", "rotor_2", "rotor_3")
_TOP = {
    "name", "description", "scenario", "config", "controllers", "plant", "sensing", "seeds", "duration_s", "engine",
    "combine", "samples", "sampling_seed", "fixed", "controller_settings", "push", "axes", "nominal",
}  # fmt: skip
_PUSH_KEYS = {"point", "point_m", "duration_s", "magnitude_N", "direction_deg", "elevation_deg", "phase", "start_s", "hop", "delay_s"}
_GRID = re.compile(r"^\s*([^:]+):([^:]+):([^:]+)\s*$")
_UNIFORM = re.compile(r"^\s*uniform\(\s*([^,]+),\s*([^)]+)\)\s*$")


class SpecError(ValueError):
    """A sweep spec breaks a rule; the message starts with the dotted key."""


def _fail(key: str, rule: str):
    raise SpecError(f"{key}: {rule}")


def _number(key: str, x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        _fail(key, f"must be a number (got {type(x).__name__} {x!r})")
    if not math.isfinite(float(x)):
        _fail(key, f"must be finite (got {x!r})")
    return float(x)


def _int(key: str, x, minimum: int = 0) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < minimum:
        _fail(key, f"must be an integer >= {minimum} (got {x!r})")
    return int(x)


# --------------------------------------------------------------------------- #
# Dataclasses
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class Axis:
    """One axis: a dotted `path` and its values. kind "list" and "grid" have `values`; kind
    "uniform" has `lo`, `hi` and a `count` of seeded draws; `nominal` is the operating point."""

    path: str
    kind: str  # "list" | "grid" | "uniform"
    values: tuple = ()
    lo: float | None = None
    hi: float | None = None
    count: int | None = None
    nominal: object = None

    @property
    def is_range(self) -> bool:
        """A continuous range (what a Latin hypercube samples)."""
        return self.kind in ("grid", "uniform")

    def to_json(self) -> dict:
        return {"path": self.path, "kind": self.kind, "values": list(self.values), "lo": self.lo, "hi": self.hi,
                "count": self.count, "nominal": self.nominal}


@dataclass(frozen=True)
class PushTemplate:
    """The spec's `[push]`: the base values of the push.* axes (units in the names)."""

    point: str | tuple[float, float, float] = "trunk"
    duration_s: float = 0.05
    magnitude_N: float = 0.0
    direction_deg: float = 0.0
    elevation_deg: float = 0.0
    phase: str | None = None  # None: at the fixed start_s
    start_s: float | None = None
    hop: int = 1
    delay_s: tuple[tuple[str, float], ...] = (("flight", 0.0), ("stance", 0.0))  # per phase


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec (see the module docstring); `points()` expands and resolves it."""

    name: str
    description: str
    source_path: str
    scenario: str
    config: str | None
    controllers: tuple[str, ...]
    controller_settings: tuple[tuple[str, tuple[tuple[str, object], ...]], ...]
    plant: str
    sensing: str | None
    seeds: tuple[int, ...]
    duration: float | None
    combine: str
    samples: int | None
    sampling_seed: int
    fixed: tuple[tuple[str, object], ...]
    axes: tuple[Axis, ...]
    push: PushTemplate | None
    engine: str = "python"  # simulate's engine for every run: "python" or "compiled" (SRB plant, hfa-onboard only)
    base_params: object = field(default=None, compare=False, repr=False)  # a Params used instead of `config`
    _points: list = field(default_factory=list, compare=False, repr=False)

    def points(self, keep_logs: bool = False) -> list[RunPoint]:
        """Every run: samples x controllers x seeds, in that order, each resolved and checked.

        Raises `SpecError` naming the key (and the value) of the first point the
        loaders reject, before anything runs.
        """
        from hopopt.sweep.expand import expand

        if not self._points:
            self._points.extend(expand(self))
        if keep_logs:
            return [dataclasses.replace(p, keep_log=True, _key=p.key) for p in self._points]
        return list(self._points)

    def samples_table(self) -> list[dict]:
        """The axis values of every sample (one dict per combination, before controllers and seeds)."""
        from hopopt.sweep.expand import samples

        return samples(self)

    def to_json(self) -> dict:
        """The manifest written beside the results (`sweep.json`)."""
        return {
            "name": self.name, "description": self.description, "source_path": self.source_path,
            "scenario": self.scenario, "config": self.config, "controllers": list(self.controllers),
            "controller_settings": {n: dict(o) for n, o in self.controller_settings}, "plant": self.plant,
            "sensing": self.sensing, "seeds": list(self.seeds), "duration_s": self.duration, "combine": self.combine,
            "samples": self.samples, "sampling_seed": self.sampling_seed, "fixed": dict(self.fixed), "engine": self.engine,
            "axes": [a.to_json() for a in self.axes], "push": None if self.push is None else dataclasses.asdict(self.push),
        }  # fmt: skip


# --------------------------------------------------------------------------- #
# Loading
# --------------------------------------------------------------------------- #


def load_spec(path: str | Path, seeds=None, duration: float | None = None, controllers=None, engine: str | None = None) -> SweepSpec:
    """Load and validate a spec file; `seeds` ("A-B", "0,2" or a list), `duration` (s),
    `controllers` (a list or "a,b") and `engine` ("python" or "compiled") override the file's
    values. Packaged specs are found by name (`push_map`, `model_error`, `friction_lag`)."""
    path = _spec_path(path)
    data = read_toml(path, "sweep spec", SpecError)
    if engine is not None:
        data["engine"] = engine
    if seeds is not None:
        data["seeds"] = seeds
    if duration is not None:
        data["duration_s"] = duration
    if controllers is not None:
        data["controllers"] = [c.strip() for c in controllers.split(",") if c.strip()] if isinstance(controllers, str) else list(controllers)
    return spec_from_dict(data, path.stem, str(path), base_dir=path.parent)


def _spec_path(path: str | Path) -> Path:
    from importlib import resources

    p = Path(path)
    if p.is_file():
        return p
    packaged = Path(str(resources.files("hopopt") / "configs" / "sweeps" / f"{path}.toml"))
    if p.suffix == "" and packaged.is_file():
        return packaged
    if p.exists():  # a folder or unreadable: `read_toml` says which
        return p
    raise FileNotFoundError(f"sweep spec {str(path)!r} is neither a file nor a packaged spec ({', '.join(packaged_specs())})")


def packaged_specs() -> list[str]:
    """Names of the specs shipped in `hopopt/configs/sweeps/`."""
    from importlib import resources

    folder = Path(str(resources.files("hopopt") / "configs" / "sweeps"))
    return sorted(p.stem for p in folder.glob("*.toml"))


def spec_from_dict(data: dict, default_name: str = "sweep", source: str = "<dict>", base_dir: Path | None = None,
                   params=None) -> SweepSpec:
    """Validate a parsed spec mapping (the file layout of the module docstring); `params` (a `Params`)
    replaces the `config` file as the base parameter set (e.g. `hopopt compare`'s)."""
    from hopopt.experiment import PLANTS, SENSING, parse_seeds

    if not isinstance(data, dict):
        _fail("file", "must be a TOML table")
    unknown = sorted(set(data) - _TOP)
    if unknown:
        _fail(unknown[0], f"unknown key; allowed: {sorted(_TOP)}")
    for key in ("scenario", "controllers", "axes"):
        if key not in data:
            _fail(key, "missing")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        _fail("name", "must be a non-empty string")
    description = data.get("description", "")
    if not isinstance(description, str):
        _fail("description", "must be a string")
    scenario = _relative_file("scenario", data["scenario"], base_dir, packaged=True)
    config = None if data.get("config") is None else _relative_file("config", data["config"], base_dir, packaged=False)

    controllers = data["controllers"]
    if isinstance(controllers, str):
        controllers = [controllers]
    if not isinstance(controllers, list) or not controllers or not all(isinstance(c, str) and c for c in controllers):
        _fail("controllers", f"must be a non-empty list of controller names (got {controllers!r})")
    if len(set(controllers)) != len(controllers):
        _fail("controllers", f"names a controller twice (got {controllers!r})")
    settings_table = data.get("controller_settings", {})
    if not isinstance(settings_table, dict):
        _fail("controller_settings", "must be a table of tables, one per controller")
    for cname, table in settings_table.items():
        if cname not in controllers:
            _fail(f"controller_settings.{cname}", f"is not one of the spec's controllers {controllers}")
        if not isinstance(table, dict):
            _fail(f"controller_settings.{cname}", "must be a table of dotted settings paths")
    controller_settings = tuple((c, tuple(settings_table.get(c, {}).items())) for c in controllers)

    plant = data.get("plant", "srb")
    if plant not in PLANTS:
        _fail("plant", f"must be one of {PLANTS} (got {plant!r})")
    sensing = data.get("sensing")
    if sensing is not None and sensing not in SENSING:
        _fail("sensing", f"must be one of {SENSING} (got {sensing!r})")
    seeds_value = data.get("seeds", [0])
    try:
        if isinstance(seeds_value, list):
            if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds_value):
                raise ValueError
            seeds = parse_seeds(",".join(str(s) for s in seeds_value))
        elif isinstance(seeds_value, (str, int)) and not isinstance(seeds_value, bool):
            seeds = parse_seeds(str(seeds_value))
        else:
            raise ValueError
    except ValueError:
        _fail("seeds", f"must be 'A-B', '0,2,5' or a list of distinct non-negative integers (got {seeds_value!r})")
    duration = None
    if data.get("duration_s") is not None:
        duration = _number("duration_s", data["duration_s"])
        if not duration > 0:
            _fail("duration_s", f"must be positive seconds (got {duration!r})")
    combine = data.get("combine", "grid")
    if combine not in ("grid", "latin_hypercube"):
        _fail("combine", f"must be 'grid' or 'latin_hypercube' (got {combine!r})")
    samples = None if data.get("samples") is None else _int("samples", data["samples"], 1)
    if combine == "latin_hypercube" and samples is None:
        _fail("samples", "required with combine = 'latin_hypercube'")
    sampling_seed = _int("sampling_seed", data.get("sampling_seed", 0))
    engine = data.get("engine", "python")
    if engine not in ("python", "compiled"):
        _fail("engine", f"must be 'python' or 'compiled' (got {engine!r})")
    if engine == "compiled":
        # What the compiled loop runs (hopopt.sim.compiled_loop): refused here, before any run, not per point.
        if plant != "srb":
            _fail("engine", f"'compiled' runs the SRB plant only (the spec's plant is {plant!r})")
        others = [c for c in controllers if c != "hfa-onboard"]
        if others:
            _fail("engine", f"'compiled' runs the onboard HFA twin only (controllers {others} need engine = 'python')")

    fixed = data.get("fixed", {})
    if not isinstance(fixed, dict):
        _fail("fixed", "must be a table of path = value")
    for path in fixed:
        _namespace(f"fixed.{path}", path)
    push = _parse_push(data["push"]) if "push" in data else None

    axes_table = data["axes"]
    if not isinstance(axes_table, dict):
        _fail("axes", "must be a table of path = values")
    nominal = data.get("nominal", {})
    if not isinstance(nominal, dict):
        _fail("nominal", "must be a table of axis path = value")
    for path in nominal:
        if path not in axes_table:
            _fail(f"nominal.{path}", "is not an axis of this spec")
    axes = []
    for path, spec in axes_table.items():
        axis = _parse_axis(path, spec, samples, combine)
        if axis.path.startswith("push.") and push is None:
            _fail(f"axes.{path}", "a push.* axis needs a [push] table")
        if path in nominal:
            axis = dataclasses.replace(axis, nominal=nominal[path])
        axes.append(axis)
    if combine == "latin_hypercube" and not any(a.is_range for a in axes):
        _fail("combine", "a Latin hypercube needs at least one range axis (LO:HI:N or uniform)")
    if push is not None:
        paths = {a.path for a in axes} | set(fixed)
        if push.phase is not None and "push.start_s" in paths:
            _fail("axes.push.start_s", "the [push] is triggered by phase; give start_s instead of phase for fixed times")
        if "push.phase" in paths and push.phase is None and push.start_s is not None:
            _fail("axes.push.phase", "the [push] has a fixed start_s; remove it to trigger the push by phase")

    spec = SweepSpec(
        name=name, description=description, source_path=source, scenario=scenario, config=config,
        controllers=tuple(controllers), controller_settings=controller_settings, plant=plant, sensing=sensing,
        seeds=tuple(seeds), duration=duration, combine=combine, samples=samples, sampling_seed=sampling_seed,
        fixed=tuple(fixed.items()), axes=tuple(axes), push=push, engine=engine, base_params=params,
    )  # fmt: skip
    from hopopt.sweep.expand import with_nominals

    return with_nominals(spec)


def _relative_file(key: str, value, base_dir: Path | None, packaged: bool) -> str:
    from hopopt.sim.scenario import SCENARIO_NAMES

    if not isinstance(value, str) or not value:
        _fail(key, f"must be a name or a path (got {value!r})")
    if packaged and value in SCENARIO_NAMES:
        return value
    path = Path(value)
    if not path.is_absolute() and base_dir is not None and (base_dir / path).is_file():
        path = base_dir / path
    if not path.is_file():
        hint = f" nor a packaged scenario ({', '.join(SCENARIO_NAMES)})" if packaged else ""
        _fail(key, f"{value!r} is not a file{hint}")
    return str(path.resolve())


def _parse_push(table) -> PushTemplate:
    if not isinstance(table, dict):
        _fail("push", "must be a table")
    unknown = sorted(set(table) - _PUSH_KEYS)
    if unknown:
        _fail(f"push.{unknown[0]}", f"unknown key; allowed: {sorted(_PUSH_KEYS)}")
    if "point" in table and "point_m" in table:
        _fail("push", "give at most one of point (a name) or point_m (a body point)")
    point: str | tuple = table.get("point", "trunk")
    if "point_m" in table:
        pm = table["point_m"]
        if not isinstance(pm, list) or len(pm) != 3:
            _fail("push.point_m", f"must be a list of 3 numbers (got {pm!r})")
        point = tuple(_number(f"push.point_m[{i}]", v) for i, v in enumerate(pm))
    elif point not in PUSH_POINTS:
        _fail("push.point", f"must be one of {PUSH_POINTS} (got {point!r})")
    if "phase" in table and "start_s" in table:
        _fail("push", "give either phase (event-triggered) or start_s (a fixed time), not both")
    phase = table.get("phase")
    start = None
    if "start_s" in table:
        start = _number("push.start_s", table["start_s"])
    elif phase is None:
        phase = "flight"
    if phase is not None and phase not in PUSH_PHASES:
        _fail("push.phase", f"must be one of {PUSH_PHASES} (got {phase!r})")
    delay = table.get("delay_s", 0.0)
    if isinstance(delay, dict):
        unknown = sorted(set(delay) - set(PUSH_PHASES))
        if unknown:
            _fail(f"push.delay_s.{unknown[0]}", f"unknown phase; allowed: {PUSH_PHASES}")
        delays = tuple((p, _number(f"push.delay_s.{p}", delay.get(p, 0.0))) for p in PUSH_PHASES)
    else:
        d = _number("push.delay_s", delay)
        delays = tuple((p, d) for p in PUSH_PHASES)
    for p, d in delays:
        if d < 0:
            _fail("push.delay_s", f"must be non-negative seconds (got {d!r} for {p})")
    return PushTemplate(
        point=point,
        duration_s=_number("push.duration_s", table.get("duration_s", 0.05)),
        magnitude_N=_number("push.magnitude_N", table.get("magnitude_N", 0.0)),
        direction_deg=_number("push.direction_deg", table.get("direction_deg", 0.0)),
        elevation_deg=_number("push.elevation_deg", table.get("elevation_deg", 0.0)),
        phase=phase, start_s=start, hop=_int("push.hop", table.get("hop", 1), 1), delay_s=delays,
    )  # fmt: skip


def _namespace(key: str, path) -> str:
    if not isinstance(path, str) or "." not in path:
        _fail(key, f"an axis path looks like namespace.name, with namespace one of {', '.join(NAMESPACES)}")
    head = path.split(".", 1)[0].split("[", 1)[0]
    if head not in NAMESPACES:
        _fail(key, f"unknown namespace {head!r}; a path starts with one of {', '.join(n + '.' for n in NAMESPACES)}")
    if head == "push":
        name = path.split(".", 1)[1]
        if name not in PUSH_FIELDS:
            _fail(key, f"unknown push field {name!r}; choose from {', '.join(PUSH_FIELDS)}")
    return head


def _parse_axis(path: str, spec, samples: int | None, combine: str) -> Axis:
    key = f"axes.{path}"
    _namespace(key, path)
    if isinstance(spec, list):
        if not spec:
            _fail(key, "empty axis: give at least one value")
        values = []
        for i, v in enumerate(spec):
            if isinstance(v, bool) or not isinstance(v, (int, float, str)):
                _fail(f"{key}[{i}]", f"must be a number or a name (got {v!r})")
            if isinstance(v, float) and not math.isfinite(v):
                _fail(f"{key}[{i}]", f"must be finite (got {v!r})")
            values.append(v if isinstance(v, str) or path == "push.hop" else float(v))
        if len(set(values)) != len(values):
            _fail(key, f"repeats a value (got {spec!r})")
        return Axis(path, "list", tuple(values))
    if isinstance(spec, dict):
        if set(spec) - {"uniform", "count"} or "uniform" not in spec:
            _fail(key, "a table axis looks like {uniform = [LO, HI], count = N}")
        bounds = spec["uniform"]
        if not isinstance(bounds, list) or len(bounds) != 2:
            _fail(f"{key}.uniform", f"must be [LO, HI] (got {bounds!r})")
        lo, hi = _number(f"{key}.uniform[0]", bounds[0]), _number(f"{key}.uniform[1]", bounds[1])
        count = _int(f"{key}.count", spec["count"], 1) if "count" in spec else None
        return _uniform(key, path, lo, hi, count, samples, combine)
    if isinstance(spec, str):
        m = _GRID.match(spec)
        if m:
            try:
                lo, hi, n = float(m.group(1)), float(m.group(2)), int(m.group(3))
            except ValueError:
                _fail(key, f"a grid looks like 'LO:HI:N' with numbers LO, HI and an integer N (got {spec!r})")
            if not (math.isfinite(lo) and math.isfinite(hi)):
                _fail(key, f"LO and HI must be finite (got {spec!r})")
            if n < 1:
                _fail(key, f"empty axis: N must be at least 1 (got {spec!r})")
            if n > 1 and lo == hi:
                _fail(key, f"LO and HI must differ (got {spec!r})")
            return Axis(path, "grid", tuple(float(v) for v in np.linspace(lo, hi, n)), lo=lo, hi=hi, count=n)
        m = _UNIFORM.match(spec)
        if m:
            try:
                lo, hi = float(m.group(1)), float(m.group(2))
            except ValueError:
                _fail(key, f"uniform(LO, HI) takes two numbers (got {spec!r})")
            return _uniform(key, path, lo, hi, None, samples, combine)
        _fail(key, f"values must be a list, 'LO:HI:N', 'uniform(LO, HI)' or {{uniform = [LO, HI], count = N}} (got {spec!r})")
    _fail(key, f"values must be a list, 'LO:HI:N' or a uniform range (got {spec!r})")


def _uniform(key, path, lo, hi, count, samples, combine) -> Axis:
    if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
        _fail(key, f"uniform needs finite LO < HI (got {lo!r}, {hi!r})")
    if combine == "latin_hypercube":
        if count is not None and count != samples:
            _fail(f"{key}.count", f"a Latin hypercube draws `samples` = {samples} values on every range axis")
        count = samples
    count = count if count is not None else samples
    if count is None:
        _fail(key, "a uniform axis needs a count ({uniform = [LO, HI], count = N}) or the spec's samples")
    return Axis(path, "uniform", (), lo=lo, hi=hi, count=count)
