"""Scenarios: one TOML file per experiment (terrain, command schedule, disturbances, faults, duration, start).

`load_scenario(name_or_path)` resolves a packaged name (`indoor`, `outdoor`,
`push`, `slope`: `hopopt/configs/scenarios/NAME.toml`) or a path, validates
every field (unknown keys are rejected; errors raise `ScenarioError`, a
ValueError, whose message starts with the dotted field name) and returns a
frozen `Scenario`. File layout (units are in the key names):

    name = "indoor"               # optional, defaults to the file name
    description = "..."
    duration_s = 9.4
    seed = 0
    sensing = "realistic"         # "ideal" | "realistic"

    [initial]                     # dropped from rest at the apex by default
    apex_height_m = 0.664         # CoM height above the ground under it (default: hfa.h_des)
    position_xy_m = [0.0, 0.0]
    velocity_mps = [0.0, 0.0, 0.0]
    rpy_deg = [0.0, 0.0, 0.0]
    omega_radps = [0.0, 0.0, 0.0]

    [command]                     # piecewise linear in time, held after the last point
    t_s = [0.0, 1.0]
    v_x_mps = [0.0, 0.3]
    v_y_mps = [0.0, 0.0]
    h_des_m = 0.664               # optional apex command; omitted: the controller's h_des

    [[terrain]]                   # patches, first match wins; the last one covers the plane
    name = "floor"
    law = "rigid"                 # or "compliant" (stiffness_Npm, damping_Nspm, exponent)
    mu = 0.8
    x_range_m = [0.0, 5.0]        # optional (default: unbounded)
    height_m = 0.0
    slope_deg = 0.0
    slope_azimuth_deg = 0.0
    noise_amplitude_m = 0.0       # RMS of the smooth height noise
    noise_wavelength_m = 1.0

    [[push]]
    start_s = 1.5
    duration_s = 0.05
    force_N = [0.0, 0.0, -30.0]   # world frame
    point = "rotor_1"             # "trunk", "rotor_1".."rotor_3", or point_m = [x, y, z] in B

    [wind]
    mean_mps = [1.0, 0.0, 0.0]
    gust_std_mps = 0.3
    gust_time_constant_s = 1.0
    drag_area_m2 = 0.05

    [[fault]]                     # hopopt.sim.faults: each acts on [start_s, end_s), unknown to the controller
    kind = "rotor_stuck"          # rotor_stuck | encoder_freeze | encoder_dropout | imu_spike | latency_spike
    start_s = 2.0
    end_s = 2.5                   # optional (default: to the end of the run)
    rotor = 1                     # rotor_stuck: 1-3 (thrust command 0 at the plant input)
    # joints = [1, 2, 3]          # encoder_freeze / encoder_dropout: hip joints 1-3 (default all three)
    # omega_radps = [2.0, 0.0, 0.0]        # imu_spike: added gyro rate, body frame
    # attitude_error_deg = [5.0, 0.0, 0.0] # imu_spike: attitude error, rotation vector in the body frame
    # delay_s = 0.003             # latency_spike: the link delay in the window

Compliant stiffness is in N/m^exponent ("stiffness_Npm") and damping in
N s/m^(exponent+1) ("damping_Nspm"), the units of `hunt_crossley_sx`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from hopopt.fileio import read_toml
from hopopt.interface import Command
from hopopt.sim.contact import ContactLaw, HeightNoise, Patch, Terrain
from hopopt.sim.disturbances import Disturbances, Push, Wind
from hopopt.sim.faults import FAULT_KINDS, N_JOINTS, N_ROTORS, EncoderDropout, EncoderFreeze, ImuSpike, LatencySpike, RotorStuck
from hopopt.sim.sensing import PRESETS

__all__ = [
    "ScenarioError",
    "Scenario",
    "InitialSpec",
    "CommandSchedule",
    "PushSpec",
    "load_scenario",
    "scenario_path",
    "SCENARIO_NAMES",
    "scenario_data",
    "scenario_from_data",
    "apply_scenario_values",
    "scenario_with_values",
]

SCENARIO_NAMES = ("indoor", "outdoor", "push", "slope")
POINT_NAMES = ("trunk", "rotor_1", "rotor_2", "rotor_3")


class ScenarioError(ValueError):
    """A scenario file breaks a rule; the message names the field."""


def scenario_path(name: str) -> Path:
    """Path of a packaged scenario file."""
    return Path(str(resources.files("hopopt") / "configs" / "scenarios" / f"{name}.toml"))


# --------------------------------------------------------------------------- #
# Dataclasses
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class InitialSpec:
    """Start: CoM apex_height (m) above the ground under it (None: the controller's h_des), at rest by default."""

    apex_height: float | None
    position_xy: tuple[float, float]
    velocity: tuple[float, float, float]
    rpy: tuple[float, float, float]  # rad
    omega: tuple[float, float, float]  # rad/s, body frame


@dataclass(frozen=True)
class CommandSchedule:
    """Piecewise-linear velocity command v_xy_des(t) (m/s, W) and an optional constant h_des (m)."""

    t: tuple[float, ...]
    v_x: tuple[float, ...]
    v_y: tuple[float, ...]
    h_des: float | None = None

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        if len(t) < 1 or len(self.v_x) != len(t) or len(self.v_y) != len(t):
            raise ScenarioError("command: t_s, v_x_mps and v_y_mps must be non-empty lists of equal length")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0):
            raise ScenarioError(f"command.t_s: must start at 0 and strictly increase (got {list(self.t)})")

    def velocity(self, t: float) -> np.ndarray:
        """Commanded (v_x, v_y) at time t (linear interpolation, held beyond the last point)."""
        return np.array([np.interp(t, self.t, self.v_x), np.interp(t, self.t, self.v_y)])

    def command(self, t: float) -> Command:
        return Command(v_xy_des=self.velocity(t), h_des=self.h_des)


@dataclass(frozen=True)
class PushSpec:
    """A push as written in the file; `point` is a body point (3,) m or a name resolved with the params."""

    start: float
    duration: float
    force: tuple[float, float, float]
    point: str | tuple[float, float, float]

    def resolve(self, params) -> Push:
        if isinstance(self.point, str):
            if self.point == "trunk":
                point = np.zeros(3)
            else:
                point = np.array(params.robot.rotors.positions[int(self.point[-1]) - 1])
            label = f"push@{self.point}"
        else:
            point = np.array(self.point)
            label = "push@point"
        return Push(self.start, self.duration, np.array(self.force), point, label)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario (see the module docstring for the file layout)."""

    name: str
    description: str
    duration: float  # s
    seed: int
    sensing: str
    initial: InitialSpec
    command: CommandSchedule
    terrain: Terrain
    pushes: tuple[PushSpec, ...]
    wind: Wind | None
    source_path: str
    faults: tuple = ()  # hopopt.sim.faults objects (RotorStuck, EncoderFreeze, ...), in file order

    def disturbances(self, params) -> Disturbances:
        """The disturbances with body points resolved for a parameter set."""
        return Disturbances(pushes=tuple(p.resolve(params) for p in self.pushes), wind=self.wind)


# --------------------------------------------------------------------------- #
# Parsing
# --------------------------------------------------------------------------- #


def _fail(name: str, rule: str):
    raise ScenarioError(f"{name}: {rule}")


def _keys(name: str, table, allowed: set[str], required: set[str] = frozenset()) -> None:
    if not isinstance(table, dict):
        _fail(name, "must be a table")
    unknown = set(table) - allowed
    if unknown:
        _fail(f"{name}.{sorted(unknown)[0]}" if name else sorted(unknown)[0], f"unknown key; allowed: {sorted(allowed)}")
    missing = required - set(table)
    if missing:
        _fail(f"{name}.{sorted(missing)[0]}" if name else sorted(missing)[0], "missing")


def _number(name: str, x, rule: str = "any") -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        _fail(name, f"must be a number (got {type(x).__name__} {x!r})")
    x = float(x)
    if math.isnan(x) or (math.isinf(x) and rule != "range"):
        _fail(name, f"must be finite (got {x!r})")
    if rule == "positive" and not x > 0:
        _fail(name, f"must be positive (got {x!r})")
    if rule == "nonnegative" and not x >= 0:
        _fail(name, f"must be non-negative (got {x!r})")
    return x


def _vector(name: str, x, n: int, rule: str = "any") -> tuple[float, ...]:
    if not isinstance(x, list) or len(x) != n:
        _fail(name, f"must be a list of {n} numbers (got {x!r})")
    return tuple(_number(f"{name}[{i}]", v, rule) for i, v in enumerate(x))


def _numbers(name: str, x) -> tuple[float, ...]:
    if not isinstance(x, list) or not x:
        _fail(name, f"must be a non-empty list of numbers (got {x!r})")
    return tuple(_number(f"{name}[{i}]", v) for i, v in enumerate(x))


_TOP = {"name", "description", "duration_s", "seed", "sensing", "initial", "command", "terrain", "push", "wind", "fault"}
_INITIAL = {"apex_height_m", "position_xy_m", "velocity_mps", "rpy_deg", "omega_radps"}
_COMMAND = {"t_s", "v_x_mps", "v_y_mps", "h_des_m"}
_PATCH = {
    "name", "law", "mu", "x_range_m", "y_range_m", "height_m", "slope_deg", "slope_azimuth_deg",
    "stiffness_Npm", "damping_Nspm", "exponent", "noise_amplitude_m", "noise_wavelength_m",
}  # fmt: skip
_PUSH = {"start_s", "duration_s", "force_N", "point", "point_m"}
_WIND = {"mean_mps", "gust_std_mps", "gust_time_constant_s", "drag_area_m2"}
_FAULT_COMMON = {"kind", "start_s", "end_s"}
_FAULT_KEYS = {
    "rotor_stuck": ({"rotor"}, {"rotor"}),  # (allowed, required) besides kind, start_s, end_s
    "encoder_freeze": ({"joints"}, set()),
    "encoder_dropout": ({"joints"}, set()),
    "imu_spike": ({"omega_radps", "attitude_error_deg"}, set()),
    "latency_spike": ({"delay_s"}, {"delay_s"}),
}


def _integer(name: str, x, low: int, high: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not low <= x <= high:
        _fail(name, f"must be an integer from {low} to {high} (got {x!r})")
    return x


def _parse_fault(name: str, table, duration: float):
    """One [[fault]] table -> a `hopopt.sim.faults` object (every rule checked here, naming the field)."""
    if not isinstance(table, dict):
        _fail(name, "must be a table")
    kind = table.get("kind")
    if kind is None:
        _fail(f"{name}.kind", f"missing; one of {list(FAULT_KINDS)}")
    if kind not in FAULT_KINDS:
        _fail(f"{name}.kind", f"must be one of {list(FAULT_KINDS)} (got {kind!r})")
    allowed, required = _FAULT_KEYS[kind]
    _keys(name, table, _FAULT_COMMON | allowed, {"start_s"} | required)
    start = _number(f"{name}.start_s", table["start_s"], "nonnegative")
    if start >= duration:
        _fail(f"{name}.start_s", f"must be before the end of the run ({duration} s)")
    end = None
    if "end_s" in table:
        end = _number(f"{name}.end_s", table["end_s"])
        if not end > start:
            _fail(f"{name}.end_s", f"must be after start_s = {start} s (got {end!r})")
    if kind == "rotor_stuck":
        return RotorStuck(rotor=_integer(f"{name}.rotor", table["rotor"], 1, N_ROTORS), start=start, end=end)
    if kind in ("encoder_freeze", "encoder_dropout"):
        joints = table.get("joints", [1, 2, 3])
        if not isinstance(joints, list) or not joints:
            _fail(f"{name}.joints", f"must be a non-empty list of hip joints 1-{N_JOINTS} (got {joints!r})")
        joints = tuple(_integer(f"{name}.joints[{i}]", j, 1, N_JOINTS) for i, j in enumerate(joints))
        if len(set(joints)) != len(joints):
            _fail(f"{name}.joints", f"lists a joint twice (got {list(joints)})")
        cls = EncoderFreeze if kind == "encoder_freeze" else EncoderDropout
        return cls(start=start, end=end, joints=joints)
    if kind == "imu_spike":
        if "omega_radps" not in table and "attitude_error_deg" not in table:
            _fail(name, "an imu_spike needs omega_radps and/or attitude_error_deg")
        omega = _vector(f"{name}.omega_radps", table.get("omega_radps", [0.0, 0.0, 0.0]), 3)
        attitude_deg = _vector(f"{name}.attitude_error_deg", table.get("attitude_error_deg", [0.0, 0.0, 0.0]), 3)
        if not (any(omega) or any(attitude_deg)):
            _fail(name, "an imu_spike needs a non-zero omega_radps or attitude_error_deg")
        if math.sqrt(sum(a * a for a in attitude_deg)) >= 180.0:
            _fail(f"{name}.attitude_error_deg", f"the rotation vector must be shorter than 180 deg (got {list(attitude_deg)})")
        return ImuSpike(start=start, end=end, omega=omega, attitude=tuple(math.radians(a) for a in attitude_deg))
    return LatencySpike(start=start, end=end, delay=_number(f"{name}.delay_s", table["delay_s"], "positive"))


def _parse_patch(name: str, table) -> Patch:
    _keys(name, table, _PATCH, {"name", "law", "mu"})
    law_kind = table["law"]
    if law_kind not in ("rigid", "compliant"):
        _fail(f"{name}.law", f"must be 'rigid' or 'compliant' (got {law_kind!r})")
    if law_kind == "compliant":
        for key in ("stiffness_Npm", "damping_Nspm"):
            if key not in table:
                _fail(f"{name}.{key}", "required for a compliant patch")
    else:
        for key in ("stiffness_Npm", "damping_Nspm", "exponent"):
            if key in table:
                _fail(f"{name}.{key}", "only allowed for a compliant patch")
    try:
        law = ContactLaw(
            kind=law_kind,
            mu=_number(f"{name}.mu", table["mu"], "positive"),
            stiffness=_number(f"{name}.stiffness_Npm", table.get("stiffness_Npm", 0.0), "nonnegative"),
            damping=_number(f"{name}.damping_Nspm", table.get("damping_Nspm", 0.0), "nonnegative"),
            exponent=_number(f"{name}.exponent", table.get("exponent", 1.0), "positive"),
        )
    except ValueError as err:
        if isinstance(err, ScenarioError):
            raise
        _fail(name, str(err))
    ranges = {}
    for key in ("x_range_m", "y_range_m"):
        ranges[key] = _vector(f"{name}.{key}", table[key], 2, "range") if key in table else (-math.inf, math.inf)
    noise = None
    if "noise_amplitude_m" in table or "noise_wavelength_m" in table:
        noise = HeightNoise(
            amplitude=_number(f"{name}.noise_amplitude_m", table.get("noise_amplitude_m", 0.0), "nonnegative"),
            wavelength=_number(f"{name}.noise_wavelength_m", table.get("noise_wavelength_m", 1.0), "positive"),
        )
    patch_name = table["name"]
    if not isinstance(patch_name, str) or not patch_name:
        _fail(f"{name}.name", "must be a non-empty string")
    try:
        return Patch(
            name=patch_name,
            law=law,
            x_range=ranges["x_range_m"],
            y_range=ranges["y_range_m"],
            height=_number(f"{name}.height_m", table.get("height_m", 0.0)),
            slope=math.radians(_number(f"{name}.slope_deg", table.get("slope_deg", 0.0), "nonnegative")),
            slope_azimuth=math.radians(_number(f"{name}.slope_azimuth_deg", table.get("slope_azimuth_deg", 0.0))),
            noise=noise,
        )
    except ValueError as err:
        if isinstance(err, ScenarioError):
            raise
        _fail(name, str(err))


def _parse(data: dict, default_name: str, source: str) -> Scenario:
    _keys("", data, _TOP, {"duration_s", "command", "terrain"})
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        _fail("name", "must be a non-empty string")
    description = data.get("description", "")
    if not isinstance(description, str):
        _fail("description", "must be a string")
    duration = _number("duration_s", data["duration_s"], "positive")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        _fail("seed", f"must be a non-negative integer (got {seed!r})")
    sensing = data.get("sensing", "ideal")
    if sensing not in PRESETS:
        _fail("sensing", f"must be one of {sorted(PRESETS)} (got {sensing!r})")

    init = data.get("initial", {})
    _keys("initial", init, _INITIAL)
    apex = init.get("apex_height_m")
    initial = InitialSpec(
        apex_height=None if apex is None else _number("initial.apex_height_m", apex, "positive"),
        position_xy=_vector("initial.position_xy_m", init.get("position_xy_m", [0.0, 0.0]), 2),
        velocity=_vector("initial.velocity_mps", init.get("velocity_mps", [0.0, 0.0, 0.0]), 3),
        rpy=tuple(math.radians(a) for a in _vector("initial.rpy_deg", init.get("rpy_deg", [0.0, 0.0, 0.0]), 3)),
        omega=_vector("initial.omega_radps", init.get("omega_radps", [0.0, 0.0, 0.0]), 3),
    )
    for i, angle in enumerate(initial.rpy[:2]):
        if abs(angle) >= math.radians(60):
            _fail(f"initial.rpy_deg[{i}]", "roll and pitch must be below 60 deg (the fall threshold)")

    cmd = data["command"]
    _keys("command", cmd, _COMMAND, {"t_s", "v_x_mps", "v_y_mps"})
    t = _numbers("command.t_s", cmd["t_s"])
    v_x = _numbers("command.v_x_mps", cmd["v_x_mps"])
    v_y = _numbers("command.v_y_mps", cmd["v_y_mps"])
    if not (len(t) == len(v_x) == len(v_y)):
        _fail("command", f"t_s, v_x_mps, v_y_mps must have equal lengths (got {len(t)}, {len(v_x)}, {len(v_y)})")
    if t[0] != 0.0 or any(b <= a for a, b in zip(t, t[1:])):
        _fail("command.t_s", f"must start at 0 and strictly increase (got {list(t)})")
    h_des = cmd.get("h_des_m")
    command = CommandSchedule(t, v_x, v_y, None if h_des is None else _number("command.h_des_m", h_des, "positive"))

    terrain_list = data["terrain"]
    if not isinstance(terrain_list, list) or not terrain_list:
        _fail("terrain", "must be a non-empty array of tables ([[terrain]])")
    patches = tuple(_parse_patch(f"terrain[{i}]", p) for i, p in enumerate(terrain_list))
    try:
        terrain = Terrain(patches)
    except ValueError as err:
        _fail("terrain", str(err))

    pushes = []
    push_list = data.get("push", [])
    if not isinstance(push_list, list):
        _fail("push", "must be an array of tables ([[push]])")
    for i, table in enumerate(push_list):
        name_i = f"push[{i}]"
        _keys(name_i, table, _PUSH, {"start_s", "duration_s", "force_N"})
        if ("point" in table) == ("point_m" in table):
            _fail(name_i, "give exactly one of point (a name) or point_m (a body point)")
        if "point" in table:
            point = table["point"]
            if point not in POINT_NAMES:
                _fail(f"{name_i}.point", f"must be one of {POINT_NAMES} (got {point!r})")
        else:
            point = _vector(f"{name_i}.point_m", table["point_m"], 3)
        start = _number(f"{name_i}.start_s", table["start_s"], "nonnegative")
        duration_i = _number(f"{name_i}.duration_s", table["duration_s"], "positive")
        if start >= duration:
            _fail(f"{name_i}.start_s", f"must be before the end of the run ({duration} s)")
        pushes.append(PushSpec(start, duration_i, _vector(f"{name_i}.force_N", table["force_N"], 3), point))

    wind = None
    if "wind" in data:
        w = data["wind"]
        _keys("wind", w, _WIND, {"mean_mps"})
        wind = Wind(
            mean=np.array(_vector("wind.mean_mps", w["mean_mps"], 3)),
            gust_std=_number("wind.gust_std_mps", w.get("gust_std_mps", 0.0), "nonnegative"),
            gust_time_constant=_number("wind.gust_time_constant_s", w.get("gust_time_constant_s", 1.0), "positive"),
            drag_area=_number("wind.drag_area_m2", w.get("drag_area_m2", 0.05), "nonnegative"),
        )
    fault_list = data.get("fault", [])
    if not isinstance(fault_list, list):
        _fail("fault", "must be an array of tables ([[fault]])")
    faults = tuple(_parse_fault(f"fault[{i}]", table, duration) for i, table in enumerate(fault_list))
    return Scenario(
        name=name, description=description, duration=duration, seed=seed, sensing=sensing, initial=initial,
        command=command, terrain=terrain, pushes=tuple(pushes), wind=wind, source_path=source, faults=faults,
    )  # fmt: skip


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a packaged scenario by name (`indoor`, `outdoor`, `push`, `slope`) or a TOML file by path."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    if not isinstance(name_or_path, (str, Path)):
        raise TypeError(f"scenario must be a name or a path (got {type(name_or_path).__name__})")
    data, path = scenario_data(name_or_path)
    try:
        return _parse(data, path.stem, str(path))
    except ScenarioError as err:  # name the file: `hopopt run FILE.toml` prints this line
        raise ScenarioError(f"scenario file {path}: {err}") from None


# --------------------------------------------------------------------------- #
# Changed copies (parameter sweeps)
# --------------------------------------------------------------------------- #


def scenario_data(name_or_path: str | Path) -> tuple[dict, Path]:
    """The raw parsed TOML of a packaged scenario (by name) or a file, and its path (nothing validated yet)."""
    if not isinstance(name_or_path, (str, Path)):
        raise TypeError(f"scenario must be a name or a path (got {type(name_or_path).__name__})")
    text = str(name_or_path)
    if text in SCENARIO_NAMES:
        path = scenario_path(text)
    else:
        path = Path(text)
        if not path.exists():
            raise FileNotFoundError(
                f"scenario {text!r} is neither a packaged scenario ({', '.join(SCENARIO_NAMES)}) nor a file"
            )
    return read_toml(path, "scenario file", ScenarioError), path


def scenario_from_data(data: dict, default_name: str = "scenario", source: str = "<dict>") -> Scenario:
    """Validate an already parsed scenario mapping (the file layout of the module docstring)."""
    return _parse(data, default_name, source)


def _split_scenario_path(path: str) -> list[str | int]:
    """"push[0].force_N[1]" -> ["push", 0, "force_N", 1]; raises ScenarioError naming the path."""
    if not isinstance(path, str) or not path:
        raise ScenarioError(f"scenario path must be a non-empty string like 'terrain[0].mu' (got {path!r})")
    parts: list[str | int] = []
    for piece in path.split("."):
        name, bracket, rest = piece.partition("[")
        if not name:
            raise ScenarioError(f"{path}: every dotted part needs a key name")
        parts.append(name)
        while bracket:
            index, closing, rest = rest.partition("]")
            if not closing or (rest and not rest.startswith("[")):
                raise ScenarioError(f"{path}: an index must look like [i]")
            try:
                parts.append(int(index))
            except ValueError:
                raise ScenarioError(f"{path}: an index must be an integer (got [{index}])") from None
            bracket, rest = ("[", rest[1:]) if rest else ("", "")
    return parts


def apply_scenario_values(data: dict, values: dict[str, object]) -> dict:
    """A deep copy of raw scenario data with dotted paths set (`push[0].force_N[0]`, `terrain[0].mu`,
    `push[0].start_s`, `duration_s`, `wind.mean_mps[1]`).

    Every table and list on the way must exist; the last key of a table may be
    new (e.g. `terrain[0].slope_deg`), and an unknown one is then rejected by
    `scenario_from_data`. Raises `ScenarioError` naming the path.
    """
    import copy

    out = copy.deepcopy(data)
    for path, value in values.items():
        parts = _split_scenario_path(path)
        node = out
        where = path
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            if isinstance(part, int):
                if not isinstance(node, list):
                    raise ScenarioError(f"{where}: {_join_scenario_path(parts[:depth])} is not a list")
                if not -len(node) <= part < len(node):
                    raise ScenarioError(f"{where}: index {part} is outside the {len(node)} entries of {_join_scenario_path(parts[:depth])}")
            else:
                if not isinstance(node, dict):
                    raise ScenarioError(f"{where}: {_join_scenario_path(parts[:depth])} is not a table")
                if not last and part not in node:
                    raise ScenarioError(f"{where}: not in the scenario (only its last key may be new)")
            if last:
                node[part] = copy.deepcopy(value)
            else:
                node = node[part]
    return out


def _join_scenario_path(parts: list[str | int]) -> str:
    text = ""
    for part in parts:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else part)
    return text


def scenario_with_values(name_or_path: str | Path, values: dict[str, object]) -> Scenario:
    """A scenario with dotted fields changed (see `apply_scenario_values`), validated like a file:
    a value the loader would reject raises `ScenarioError` naming the field."""
    data, path = scenario_data(name_or_path)
    changed = ", ".join(f"{k}={v!r}" for k, v in values.items())
    return scenario_from_data(apply_scenario_values(data, values), path.stem, f"{path} (changed: {changed})" if values else str(path))
