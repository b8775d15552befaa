"""Typed, validated, immutable parameters of Pro-OMEGA2 and its HFA controller.

`load(path=None)` reads a TOML file (the packaged `configs/pro_omega2.toml` when
no path is given), validates every value against the schema below and returns a
frozen `Params`. Every later module takes what `load()` returns.

Each TOML value is an inline table ``{value, unit, source, reason}``; the unit
must be the one the schema expects (so a value in the wrong unit is caught),
``source`` is ``"paper"``, ``"paper, interpreted"`` (a paper value whose unit
the paper leaves open, read as the reason says) or ``"assumed"``, and ``reason`` says where the paper
states it or why it was assumed. Bad files raise `ParameterError` (a
`ValueError`) whose message starts with the dotted field name and states the
broken rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from hopopt.fileio import read_toml

__all__ = [
    "ParameterError",
    "Quantity",
    "LegGeometry",
    "RotorGeometry",
    "ActuatorLimits",
    "RobotParams",
    "HFAGains",
    "Params",
    "AttitudeGains",
    "GAIN_UNITS",
    "attitude_gains",
    "with_values",
    "with_gain_reading",
    "scalar_path_value",
    "resolve_path",
    "ParameterPath",
    "load",
    "default_config_path",
    "validate",
]


class ParameterError(ValueError):
    """A parameter file breaks a rule; the message names the field and the rule."""


def default_config_path() -> Path:
    """Path of the packaged default configuration `pro_omega2.toml`."""
    return Path(str(resources.files("hopopt") / "configs" / "pro_omega2.toml"))


def _readonly(values, shape=None) -> np.ndarray:
    array = np.array(values, dtype=float)
    if shape is not None:
        array = array.reshape(shape)
    array.setflags(write=False)
    return array


# --------------------------------------------------------------------------- #
# Parameter objects
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class Quantity:
    """One parameter as written in the file: value, unit, provenance."""

    value: Any
    unit: str
    source: str
    reason: str


@dataclass(frozen=True)
class LegGeometry:
    """3-RSR leg geometry and link masses (body frame B, origin at the CoM).

    Chain i has its hip on the circle of radius `hip_radius` at azimuth
    `chain_azimuths[i]` in the plane z = `hip_height`; its hip axis is
    horizontal and tangential to that circle; `q_i = 0` has the upper link
    horizontal and pointing outward, positive downward.
    """

    hip_radius: float  # m
    hip_height: float  # m, z of the hip plane in B (negative: below the CoM)
    upper_length: float  # m, hip axis to knee centre
    lower_length: float  # m, knee centre to foot point
    chain_azimuths: tuple[float, float, float]  # rad
    upper_link_mass: float  # kg, each
    lower_link_mass: float  # kg, each
    foot_mass: float  # kg, what is left of the leg mass after the six links
    motor_armature: float  # kg m^2, reflected rotor inertia at each hip
    foot_spin_radius: float  # m, rho_s: the foot pad resists spin about the normal with up to mu rho_s f_n


@dataclass(frozen=True)
class RotorGeometry:
    """Tri-rotor layout, rigid on the trunk (body frame B)."""

    arm_radius: float  # m, horizontal distance of each rotor from the CoM axis
    height: float  # m, z of the rotor plane in B
    azimuths: tuple[float, float, float]  # rad
    spin_directions: tuple[float, float, float]  # +1 counter-clockwise seen from above
    drag_torque_ratio: float  # m, reaction torque per newton of thrust
    time_constant: float  # s, first-order thrust lag

    @property
    def positions(self) -> np.ndarray:
        """(3, 3) rotor positions r_i in B, one row per rotor, m."""
        return _readonly(
            [
                [self.arm_radius * math.cos(a), self.arm_radius * math.sin(a), self.height]
                for a in self.azimuths
            ]
        )


@dataclass(frozen=True)
class ActuatorLimits:
    """Actuator and contact limits of Table I, with the derived thrust totals."""

    tau_max: float  # N m, per hip motor
    t_max: float  # N, per rotor
    T_max: float  # N, collective thrust limit (T_max_ratio * m g)
    T_base: float  # N, baseline collective thrust (rho * m g)
    T_max_ratio: float  # -
    rho: float  # -
    mu: float  # -, friction coefficient used by the allocator


@dataclass(frozen=True)
class RobotParams:
    """The robot: masses, centroidal inertia, leg, rotors and limits."""

    mass: float  # kg, total
    leg_mass: float  # kg, the moving leg (links + foot)
    gravity: float  # m/s^2, magnitude; gravity acts along -e_z of W
    inertia: np.ndarray  # (3, 3) kg m^2, centroidal, in B, read-only
    l0: float  # m, nominal leg length ||p_foot||
    leg: LegGeometry
    rotors: RotorGeometry
    limits: ActuatorLimits

    @property
    def weight(self) -> float:
        """m g, N."""
        return self.mass * self.gravity

    @property
    def gravity_vector(self) -> np.ndarray:
        """(3,) gravity in W, m/s^2."""
        return _readonly([0.0, 0.0, -self.gravity])


@dataclass(frozen=True)
class HFAGains:
    """Gains, thresholds and open choices of the HFA controller (paper Sec. III)."""

    rate_hz: float
    h_des: float  # m
    delta_td: float  # m
    k_z: float  # N/m
    b_z: float  # N s/m
    k_E: float  # 1/m
    K_R_stance: float  # N m/rad ("moment") or 1/s^2 ("per_inertia"), see `attitude_gains`
    K_omega_stance: float  # N m s/rad ("moment") or 1/s ("per_inertia")
    tau_rp_max_stance: float  # N m
    K_R_flight: float  # N m/rad or 1/s^2, as gain_units says
    K_omega_flight: float  # N m s/rad or 1/s
    tau_rp_max_flight: float  # N m
    k_v: float  # s
    k_r: float  # s
    touchdown_offset_max: float  # m, Raibert offset clip radius is min(l0, this)
    friction_polygon_sides: int
    joint_kp_flight: float  # N m/rad
    joint_kd_flight: float  # N m s/rad
    residual_regularization: float  # m^2, weighs ||delta_t||^2 against the moment error
    swing_reaction_feedforward: float  # -, fraction of the hip motors' reaction on the trunk the rotors cancel in flight
    gain_units_stance: str  # "moment" or "per_inertia": how Table I's stance attitude gains are read (`attitude_gains`)
    gain_units_flight: str  # the same for the flight attitude gains


@dataclass(frozen=True)
class Params:
    """The whole validated parameter set returned by `load()`."""

    robot: RobotParams
    hfa: HFAGains
    source_path: str
    quantities: dict = field(repr=False, compare=False)  # "section.name" -> Quantity

    def rows(self) -> list[tuple[str, Quantity]]:
        """(dotted name, Quantity) for every value, in file order."""
        return list(self.quantities.items())


# --------------------------------------------------------------------------- #
# Schema: section -> name -> (kind, unit, rule)
#   kind: "float", "int", ("vec", n), ("choice", options)
#   unit: one unit, or a tuple of the units allowed (checked against each other in `_cross_checks`)
#   rule: "positive", "nonnegative", "any", "sign", "fraction"
# --------------------------------------------------------------------------- #

_SCHEMA: dict[str, dict[str, tuple[Any, str, str]]] = {
    "robot": {
        "mass": ("float", "kg", "positive"),
        "leg_mass": ("float", "kg", "positive"),
        "gravity": ("float", "m/s^2", "positive"),
        "inertia_diag": (("vec", 3), "kg m^2", "positive"),
        "inertia_offdiag": (("vec", 3), "kg m^2", "any"),
        "l0": ("float", "m", "positive"),
    },
    "leg": {
        "hip_radius": ("float", "m", "positive"),
        "hip_height": ("float", "m", "any"),
        "upper_length": ("float", "m", "positive"),
        "lower_length": ("float", "m", "positive"),
        "chain_azimuths": (("vec", 3), "deg", "any"),
        "upper_link_mass": ("float", "kg", "positive"),
        "lower_link_mass": ("float", "kg", "positive"),
        "motor_armature": ("float", "kg m^2", "positive"),
        "foot_spin_radius": ("float", "m", "nonnegative"),
    },
    "rotors": {
        "arm_radius": ("float", "m", "positive"),
        "height": ("float", "m", "any"),
        "azimuths": (("vec", 3), "deg", "any"),
        "spin_directions": (("vec", 3), "-", "sign"),
        "drag_torque_ratio": ("float", "m", "nonnegative"),
        "time_constant": ("float", "s", "positive"),
    },
    "limits": {
        "tau_max": ("float", "N m", "positive"),
        "t_max": ("float", "N", "positive"),
        "T_max_ratio": ("float", "-", "positive"),
        "rho": ("float", "-", "nonnegative"),
        "mu": ("float", "-", "positive"),
    },
    "hfa": {
        "rate_hz": ("float", "Hz", "positive"),
        "h_des": ("float", "m", "positive"),
        "delta_td": ("float", "m", "positive"),
        "k_z": ("float", "N/m", "positive"),
        "b_z": ("float", "N s/m", "nonnegative"),
        "k_E": ("float", "1/m", "nonnegative"),
        "K_R_stance": ("float", ("N m/rad", "1/s^2"), "positive"),
        "K_omega_stance": ("float", ("N m s/rad", "1/s"), "nonnegative"),
        "tau_rp_max_stance": ("float", "N m", "positive"),
        "K_R_flight": ("float", ("N m/rad", "1/s^2"), "positive"),
        "K_omega_flight": ("float", ("N m s/rad", "1/s"), "nonnegative"),
        "tau_rp_max_flight": ("float", "N m", "positive"),
        "k_v": ("float", "s", "nonnegative"),
        "k_r": ("float", "s", "nonnegative"),
        "touchdown_offset_max": ("float", "m", "positive"),
        "friction_polygon_sides": ("int", "-", "positive"),
        "joint_kp_flight": ("float", "N m/rad", "positive"),
        "joint_kd_flight": ("float", "N m s/rad", "nonnegative"),
        "residual_regularization": ("float", "m^2", "positive"),
        "swing_reaction_feedforward": ("float", "-", "nonnegative"),
        "gain_units_stance": (("choice", ("moment", "per_inertia")), "-", "any"),
        "gain_units_flight": (("choice", ("moment", "per_inertia")), "-", "any"),
    },
}

# How Table I's attitude gains are read (`hfa.gain_units_stance`,
# `hfa.gain_units_flight`), with the unit each reading gives K_R and K_omega in the file.
GAIN_UNITS: Mapping[str, tuple[str, str]] = MappingProxyType({
    "moment": ("N m/rad", "N m s/rad"),  # moment per rad and per rad/s
    "per_inertia": ("1/s^2", "1/s"),  # angular acceleration per rad and per rad/s, times the inertia
})


_SOURCES = ("paper", "paper, interpreted", "assumed")  # interpreted: a paper value whose units the paper leaves open
_ENTRY_KEYS = {"value", "unit", "source", "reason"}


def _fail(name: str, rule: str) -> None:
    raise ParameterError(f"{name}: {rule}")


def _check_number(name: str, x: Any, integer: bool) -> float:
    # bool is an int subclass in Python: reject it explicitly.
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        _fail(name, f"must be a {'integer' if integer else 'number'} (got {type(x).__name__} {x!r})")
    if integer and not isinstance(x, int):
        _fail(name, f"must be an integer (got {x!r})")
    if not math.isfinite(x):
        _fail(name, f"must be finite (got {x!r})")
    return x


def _check_rule(name: str, x: float, rule: str) -> None:
    if rule == "positive" and not x > 0:
        _fail(name, f"must be positive (got {x!r})")
    if rule == "nonnegative" and not x >= 0:
        _fail(name, f"must be non-negative (got {x!r})")
    if rule == "sign" and x not in (-1, 1):
        _fail(name, f"must be +1 or -1 (got {x!r})")


def _parse_entry(name: str, entry: Any, kind: Any, unit: str, rule: str) -> Quantity:
    if not isinstance(entry, dict):
        _fail(name, "must be an inline table {value, unit, source, reason}")
    unknown = set(entry) - _ENTRY_KEYS
    if unknown:
        _fail(name, f"unknown key(s) {sorted(unknown)}; allowed: {sorted(_ENTRY_KEYS)}")
    missing = _ENTRY_KEYS - set(entry)
    if missing:
        _fail(name, f"missing key(s) {sorted(missing)}")
    if isinstance(unit, tuple):
        if entry["unit"] not in unit:
            _fail(name, f"unit must be one of {unit!r} (got {entry['unit']!r})")
    elif entry["unit"] != unit:
        _fail(name, f"unit must be {unit!r} (got {entry['unit']!r})")
    if entry["source"] not in _SOURCES:
        _fail(name, f"source must be one of {_SOURCES} (got {entry['source']!r})")
    if not isinstance(entry["reason"], str) or not entry["reason"].strip():
        _fail(name, "reason must be a non-empty string")
    raw = entry["value"]
    if isinstance(kind, tuple) and kind[0] == "choice":
        if raw not in kind[1]:
            _fail(name, f"must be one of {list(kind[1])} (got {raw!r})")
        return Quantity(raw, entry["unit"], entry["source"], entry["reason"])
    if isinstance(kind, tuple):
        n = kind[1]
        if not isinstance(raw, list) or len(raw) != n:
            _fail(name, f"must be a list of {n} numbers (got {raw!r})")
        value = tuple(float(_check_number(f"{name}[{i}]", x, False)) for i, x in enumerate(raw))
        for i, x in enumerate(value):
            _check_rule(f"{name}[{i}]", x, rule)
    else:
        value = _check_number(name, raw, kind == "int")
        _check_rule(name, value, rule)
        value = int(value) if kind == "int" else float(value)
    return Quantity(value, entry["unit"], entry["source"], entry["reason"])


def _parse(data: dict) -> dict[str, Quantity]:
    if not isinstance(data, dict):
        raise ParameterError("file: must be a TOML table")
    unknown = set(data) - set(_SCHEMA)
    if unknown:
        _fail(sorted(unknown)[0], f"unknown section; allowed: {sorted(_SCHEMA)}")
    quantities: dict[str, Quantity] = {}
    for section, spec in _SCHEMA.items():
        if section not in data:
            _fail(section, "missing section")
        table = data[section]
        if not isinstance(table, dict):
            _fail(section, "must be a table")
        unknown = set(table) - set(spec)
        if unknown:
            _fail(f"{section}.{sorted(unknown)[0]}", f"unknown key; allowed in [{section}]: {sorted(spec)}")
        for name, (kind, unit, rule) in spec.items():
            dotted = f"{section}.{name}"
            if name not in table:
                _fail(dotted, "missing")
            quantities[dotted] = _parse_entry(dotted, table[name], kind, unit, rule)
    return quantities


def _cross_checks(q: dict[str, Quantity]) -> None:
    """Rules that involve several fields."""
    v = {k: e.value for k, e in q.items()}
    mass, leg_mass = v["robot.mass"], v["robot.leg_mass"]
    if leg_mass >= mass:
        _fail("robot.leg_mass", f"must be below robot.mass ({leg_mass} >= {mass})")
    links = 3.0 * (v["leg.upper_link_mass"] + v["leg.lower_link_mass"])
    if links > leg_mass:
        _fail("leg.upper_link_mass", f"three upper + three lower links ({links:.4g} kg) exceed robot.leg_mass ({leg_mass} kg)")

    inertia = _inertia_matrix(v["robot.inertia_diag"], v["robot.inertia_offdiag"])
    eig = np.linalg.eigvalsh(inertia)
    if eig[0] <= 0:
        _fail("robot.inertia_offdiag", f"inertia must be symmetric positive definite (eigenvalues {eig})")
    a, b, c = eig
    if a + b < c * (1 - 1e-12):
        _fail("robot.inertia_diag", f"principal moments {eig} break the triangle inequality I1 + I2 >= I3")

    g = v["robot.gravity"]
    T_max = v["limits.T_max_ratio"] * mass * g
    T_base = v["limits.rho"] * mass * g
    if T_base > T_max:
        _fail("limits.rho", f"T_base = rho m g = {T_base:.4g} N exceeds T_max = {T_max:.4g} N")
    if T_base / 3.0 > v["limits.t_max"]:
        _fail("limits.rho", f"T_base / 3 = {T_base / 3:.4g} N exceeds limits.t_max")

    l0 = v["robot.l0"]
    z_hip = v["leg.hip_height"]
    if l0 <= -z_hip:
        _fail("robot.l0", f"foot at l0 = {l0} m must be below the hip plane (z = {z_hip} m)")
    # Foot straight below the CoM at l0: chain-plane coordinates of the foot seen
    # from a hip (all chains are identical there). Reachable iff the knee circle
    # of radius L_upper meets the sphere of radius L_lower around the foot.
    radial, vertical = -v["leg.hip_radius"], -l0 - z_hip
    dist = math.hypot(radial, vertical)
    L_u, L_l = v["leg.upper_length"], v["leg.lower_length"]
    if not abs(L_l - L_u) <= dist <= L_l + L_u:
        _fail(
            "leg.lower_length",
            f"the leg cannot reach l0 = {l0} m: hip-to-foot distance {dist:.4f} m is outside "
            f"[|L_lower - L_upper|, L_lower + L_upper] = [{abs(L_l - L_u):.4f}, {L_l + L_u:.4f}] m",
        )
    if v["hfa.delta_td"] >= l0:
        _fail("hfa.delta_td", f"must be below robot.l0 ({v['hfa.delta_td']} >= {l0})")
    if v["hfa.h_des"] <= l0:
        _fail("hfa.h_des", f"apex height must exceed robot.l0 = {l0} m to leave the ground (got {v['hfa.h_des']})")
    for phase in ("stance", "flight"):
        reading = v[f"hfa.gain_units_{phase}"]
        for name, unit in zip((f"hfa.K_R_{phase}", f"hfa.K_omega_{phase}"), GAIN_UNITS[reading]):
            if q[name].unit != unit:
                _fail(name, f"unit must be {unit!r} with hfa.gain_units_{phase} = {reading!r} (got {q[name].unit!r})")
    if v["hfa.friction_polygon_sides"] < 3:
        _fail("hfa.friction_polygon_sides", f"must be at least 3 (got {v['hfa.friction_polygon_sides']})")
    for name in ("leg.chain_azimuths", "rotors.azimuths"):
        ang = np.radians(v[name])
        for i in range(3):
            for j in range(i + 1, 3):
                if abs(math.remainder(ang[i] - ang[j], 2 * math.pi)) < 1e-6:
                    _fail(name, f"azimuths {i} and {j} coincide")


def _inertia_matrix(diag, offdiag) -> np.ndarray:
    xx, yy, zz = diag
    xy, xz, yz = offdiag
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


def _build(q: dict[str, Quantity], source_path: str) -> Params:
    v = {k: e.value for k, e in q.items()}
    mass, g = v["robot.mass"], v["robot.gravity"]
    leg = LegGeometry(
        hip_radius=v["leg.hip_radius"],
        hip_height=v["leg.hip_height"],
        upper_length=v["leg.upper_length"],
        lower_length=v["leg.lower_length"],
        chain_azimuths=tuple(math.radians(a) for a in v["leg.chain_azimuths"]),
        upper_link_mass=v["leg.upper_link_mass"],
        lower_link_mass=v["leg.lower_link_mass"],
        foot_mass=v["robot.leg_mass"] - 3.0 * (v["leg.upper_link_mass"] + v["leg.lower_link_mass"]),
        motor_armature=v["leg.motor_armature"],
        foot_spin_radius=v["leg.foot_spin_radius"],
    )
    rotors = RotorGeometry(
        arm_radius=v["rotors.arm_radius"],
        height=v["rotors.height"],
        azimuths=tuple(math.radians(a) for a in v["rotors.azimuths"]),
        spin_directions=tuple(v["rotors.spin_directions"]),
        drag_torque_ratio=v["rotors.drag_torque_ratio"],
        time_constant=v["rotors.time_constant"],
    )
    limits = ActuatorLimits(
        tau_max=v["limits.tau_max"],
        t_max=v["limits.t_max"],
        T_max=v["limits.T_max_ratio"] * mass * g,
        T_base=v["limits.rho"] * mass * g,
        T_max_ratio=v["limits.T_max_ratio"],
        rho=v["limits.rho"],
        mu=v["limits.mu"],
    )
    robot = RobotParams(
        mass=mass,
        leg_mass=v["robot.leg_mass"],
        gravity=g,
        inertia=_readonly(_inertia_matrix(v["robot.inertia_diag"], v["robot.inertia_offdiag"])),
        l0=v["robot.l0"],
        leg=leg,
        rotors=rotors,
        limits=limits,
    )
    hfa = HFAGains(**{f.name: v[f"hfa.{f.name}"] for f in fields(HFAGains)})
    return Params(robot=robot, hfa=hfa, source_path=source_path, quantities=q)


def validate(data: dict, source_path: str = "<dict>") -> Params:
    """Validate an already parsed TOML mapping and build `Params`."""
    quantities = _parse(data)
    _cross_checks(quantities)
    return _build(quantities, source_path)


def load(path: str | Path | None = None) -> Params:
    """Load and validate a parameter file (the packaged default when `path` is None).

    Raises `ParameterError` naming the file, the field and the rule for a bad
    file (or the file and the reason for a folder, a binary or non-TOML file),
    and `FileNotFoundError` for a missing one.
    """
    path = default_config_path() if path is None else Path(path)
    data = read_toml(path, "parameter file", ParameterError)
    try:
        return validate(data, str(path))
    except ParameterError as err:
        raise ParameterError(f"parameter file {path}: {err}") from None


# --------------------------------------------------------------------------- #
# Readings of Table I's attitude gains
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class AttitudeGains:
    """The (roll, pitch) gains of `eq:pd_attitude` for one phase, as moments.

    K_R (2,) N m/rad and K_omega (2,) N m s/rad about the body x and y axes;
    tau_rp_max N m (Table I's saturation); reading: `hfa.gain_units_<phase>`;
    inertia_rp (2,) kg m^2: the inertia the gains were multiplied with
    ("per_inertia"), or the robot's for reference ("moment").
    """

    phase: str
    K_R: np.ndarray
    K_omega: np.ndarray
    tau_rp_max: float
    reading: str
    inertia_rp: np.ndarray


def attitude_gains(params: Params, phase: str) -> AttitudeGains:
    """Table I's attitude gains of `phase` ("stance" or "flight") as moment gains, by `hfa.gain_units_<phase>`.

    "moment": K_R, K_omega are N m/rad and N m s/rad as written. "per_inertia":
    they are angular-acceleration gains (1/s^2, 1/s) and are multiplied by the
    centroidal roll and pitch inertia `robot.inertia` (diagonal entries, body
    frame), the inertia the paper's SRB design model `eq:srb_rot` uses. The
    controller and the stability analysis both read the gains through this
    function, so they cannot disagree on a reading.
    """
    if phase not in ("stance", "flight"):
        raise ValueError(f"phase must be 'stance' or 'flight' (got {phase!r})")
    gains = params.hfa
    K_R = getattr(gains, f"K_R_{phase}")
    K_omega = getattr(gains, f"K_omega_{phase}")
    inertia_rp = np.array([params.robot.inertia[0, 0], params.robot.inertia[1, 1]])
    reading = getattr(gains, f"gain_units_{phase}")
    scale = inertia_rp if reading == "per_inertia" else np.ones(2)
    return AttitudeGains(
        phase=phase,
        K_R=_readonly(K_R * scale),
        K_omega=_readonly(K_omega * scale),
        tau_rp_max=getattr(gains, f"tau_rp_max_{phase}"),
        reading=reading,
        inertia_rp=_readonly(inertia_rp),
    )


# --------------------------------------------------------------------------- #
# Changed copies (gain and parameter maps)
# --------------------------------------------------------------------------- #


def _split_path(path: str) -> tuple[str, slice | int | None]:
    """"robot.inertia_diag[0:2]" -> ("robot.inertia_diag", slice(0, 2)); "hfa.k_z" -> ("hfa.k_z", None)."""
    if not isinstance(path, str) or not path:
        raise ParameterError(f"parameter path must be a non-empty string like 'hfa.K_omega_flight' (got {path!r})")
    if "[" not in path:
        return path, None
    name, _, rest = path.partition("[")
    if not rest.endswith("]"):
        raise ParameterError(f"{path}: an index must look like [i] or [lo:hi]")
    inner = rest[:-1]
    try:
        if ":" in inner:
            lo, hi = inner.split(":", 1)
            return name, slice(int(lo) if lo else None, int(hi) if hi else None)
        return name, int(inner)
    except ValueError:
        raise ParameterError(f"{path}: an index must look like [i] or [lo:hi] with integers") from None


@dataclass(frozen=True)
class ParameterPath:
    """A dotted parameter path resolved against a parameter set: the parameter's dotted `name`,
    the `entries` it addresses ((0,) for a scalar, the vector indices of an entry or a slice)
    and the parameter's `unit`."""

    name: str
    entries: tuple[int, ...]
    vector: bool
    unit: str


def resolve_path(params: Params, path: str) -> ParameterPath:
    """Check a path (`hfa.k_z`, `robot.inertia_diag[0]`, `robot.inertia_diag[0:2]`) names numeric entries.

    Raises `ParameterError` naming the path: no such parameter, a vector without
    an index, an index outside the vector or an empty slice, an index on a
    scalar, a parameter that is not a number.
    """
    name, index = _split_path(path)
    if name not in params.quantities:
        raise ParameterError(f"{path}: no such parameter (see `hopopt params show`)")
    quantity = params.quantities[name]
    value = quantity.value
    if isinstance(value, tuple):
        if index is None:
            raise ParameterError(f"{path}: is a vector of {len(value)}; address an entry or a slice, e.g. {name}[0]")
        if isinstance(index, int) and not -len(value) <= index < len(value):
            raise ParameterError(f"{path}: index {index} is outside the {len(value)}-vector {name}")
        picked = range(len(value))[index]
        entries = tuple(picked) if isinstance(picked, range) else (picked,)
        if not entries:
            raise ParameterError(f"{path}: the slice selects no entry of the {len(value)}-vector")
        return ParameterPath(name, entries, True, quantity.unit)
    if index is not None:
        raise ParameterError(f"{path}: {name} is a scalar; drop the index")
    if isinstance(value, str) or isinstance(value, bool):
        raise ParameterError(f"{path}: is not a numeric parameter (value {value!r})")
    return ParameterPath(name, (0,), False, quantity.unit)


def scalar_path_value(params: Params, path: str) -> float:
    """The value at a dotted parameter path (a scalar, or the first entry of a vector slice)."""
    resolved = resolve_path(params, path)
    value = params.quantities[resolved.name].value
    return float(value[resolved.entries[0]] if resolved.vector else value)


def _as_data(params: Params) -> dict[str, dict[str, dict]]:
    """The parsed-TOML form of `params` (what `validate` takes), a fresh copy."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params (got {type(params).__name__})")
    data: dict[str, dict[str, dict]] = {}
    for dotted, quantity in params.quantities.items():
        section, name = dotted.split(".", 1)
        value = list(quantity.value) if isinstance(quantity.value, tuple) else quantity.value
        data.setdefault(section, {})[name] = {"value": value, "unit": quantity.unit, "source": quantity.source, "reason": quantity.reason}
    return data


def with_gain_reading(params: Params, phase: str, reading: str) -> Params:
    """A copy of `params` with Table I's `phase` attitude gains read as `reading` ("moment" or
    "per_inertia"): the numbers stay as written, their units and `hfa.gain_units_<phase>` change."""
    if phase not in ("stance", "flight"):
        raise ValueError(f"phase must be 'stance' or 'flight' (got {phase!r})")
    if reading not in GAIN_UNITS:
        raise ValueError(f"reading must be one of {sorted(GAIN_UNITS)} (got {reading!r})")
    data = _as_data(params)
    hfa = data["hfa"]
    hfa[f"gain_units_{phase}"]["value"] = reading
    hfa[f"K_R_{phase}"]["unit"], hfa[f"K_omega_{phase}"]["unit"] = GAIN_UNITS[reading]
    return validate(data, f"{params.source_path} ({phase} gains read as {reading})")


def with_values(params: Params, values: dict[str, float]) -> Params:
    """A validated copy of `params` with scalars changed, by dotted TOML path.

    A path names a scalar (`hfa.K_omega_flight`), one entry of a vector
    (`robot.inertia_diag[0]`) or a slice set to one value
    (`robot.inertia_diag[0:2]`, roll and pitch together). The copy goes through
    the same validation as a file, so a value the loader would reject raises
    `ParameterError` naming the field and the rule. Unit and provenance are
    kept; the reason says the value was changed.
    """
    data = _as_data(params)
    for path, new in values.items():
        resolved = resolve_path(params, path)
        if isinstance(new, bool) or not isinstance(new, (int, float, np.floating, np.integer)):
            raise ParameterError(f"{path}: value must be a number (got {type(new).__name__} {new!r})")
        section, key = resolved.name.split(".", 1)
        entry = data[section][key]
        if resolved.vector:
            for i in resolved.entries:
                entry["value"][i] = float(new)
        else:
            entry["value"] = int(new) if isinstance(entry["value"], int) and float(new).is_integer() else float(new)
        entry["reason"] = f"changed from the file for a parameter map ({entry['reason']})"
    return validate(data, f"{params.source_path} (changed: {', '.join(f'{k}={v!r}' for k, v in values.items())})")
