"""Settings of the SRB-MPC and NMPC baselines: frozen dataclasses and a validated TOML loader.

`load_settings(path=None)` reads a TOML file (the packaged `configs/mpc.toml`
when no path is given) and returns a frozen `MPCSettings`; `settings_from_dict`
validates an already parsed mapping and `with_overrides(settings, {...})`
returns a copy with dotted fields replaced (`{"nmpc.solver": "ipopt"}`), through
the same validation. Every field is documented below with its unit; the TOML
file repeats the documentation beside each value.

The file is a tree of tables, one per dataclass (`[loop]`, `[schedule]`,
`[weights]`, `[constraints]`, `[convex]`, `[nmpc]`, `[nmpc.full]`,
`[nmpc.rti]`), plain `key = value` entries. A missing key takes the dataclass
default. Bad input raises `SettingsError` (a `ValueError`) whose message
starts with the dotted field name: unknown keys (with the allowed ones
listed), wrong types (a bool is not a number, an int is accepted for a
float), values breaking their rule (positive, non-negative, one of a fixed
set of choices), and the cross-field rules of `_cross_checks`.

Problem, transcription and solver of the NMPC are three separate choices
(`nmpc.problem`, `nmpc.transcription`, `nmpc.full.solver` /
`nmpc.rti.qpsol`), in the style of rockit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from hopopt.fileio import read_toml

__all__ = [
    "SettingsError",
    "LoopSettings",
    "ScheduleSettings",
    "CostWeights",
    "ConstraintSettings",
    "ConvexSolverSettings",
    "NMPCFullSettings",
    "NMPCRTISettings",
    "NMPCSettings",
    "MPCSettings",
    "load_settings",
    "settings_from_dict",
    "settings_to_dict",
    "with_overrides",
    "default_settings_path",
]


class SettingsError(ValueError):
    """A settings file breaks a rule; the message starts with the dotted field name."""


def default_settings_path() -> Path:
    """Path of the packaged default settings `configs/mpc.toml`."""
    return Path(str(resources.files("hopopt") / "configs" / "mpc.toml"))


def _f(default, unit: str, rule: str = "positive", doc: str = "", choices: tuple | None = None):
    """A dataclass field carrying its unit, validation rule and documentation."""
    return field(default=default, metadata={"unit": unit, "rule": rule, "doc": doc, "choices": choices})


# --------------------------------------------------------------------------- #
# The settings tree
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class LoopSettings:
    """Sampled-data loop: tick rate, solve rate, deadlines, fallback policy."""

    rate_hz: float = _f(500.0, "Hz", doc="rate of step(): the simulator's zero-order hold; the paper's 500 Hz loop")
    solve_rate_hz: float = _f(100.0, "Hz", doc="MPC solve rate; between solves the plan's current step is applied")
    solve_on_phase_change: bool = _f(True, "-", "any", doc="also solve on the tick where the phase machine switches")
    solve_deadline_ms: float = _f(
        10.0, "ms", doc="a solve whose latency (hopopt.timing) exceeds this is abandoned at the deadline: its plan is never applied (fallback)"
    )
    plan_foot_placement: bool = _f(
        False, "-", "any", doc="False: flight foot target from the HFA Raibert rule (eq:s2s_raibert); True: see convex.py"
    )
    initial_ground_height: float = _f(0.0, "m", "any", doc="ground height assumed before the first touchdown")


@dataclass(frozen=True)
class ScheduleSettings:
    """Predicted contact schedule and horizon grid (`hopopt.mpc.schedule`)."""

    stance_steps: int = _f(8, "-", doc="shooting intervals per predicted stance (current or future)")
    flight_steps: int = _f(6, "-", doc="shooting intervals per predicted flight; even when split at the apex")
    template_dt: float = _f(0.002, "s", doc="integration step of the stance vertical template (RK4)")
    template_steps: int = _f(200, "-", doc="steps of the stance template: it covers template_dt * template_steps s")
    min_phase_duration: float = _f(0.004, "s", doc="floor on a predicted (remaining) phase duration")
    max_flight_duration: float = _f(1.0, "s", doc="cap on a predicted flight duration")
    split_flight_at_apex: bool = _f(True, "-", "any", doc="put a grid node exactly at each predicted apex")
    thrust_in_template: bool = _f(True, "-", "any", doc="include the baseline collective thrust T_base in the vertical template")


@dataclass(frozen=True)
class CostWeights:
    """Named cost terms shared by the convex MPC and the NMPC (same problem, same weights).

    Each term is a weighted squared residual summed over the horizon nodes
    k = 1..N (inputs over k = 0..N-1); units of the weights make each term
    dimensionless per node.
    """

    attitude: float = _f(400.0, "1/rad^2", "nonnegative", doc="roll/pitch error against R_des (upright, current yaw)")
    angular_velocity: float = _f(4.0, "s^2/rad^2", "nonnegative", doc="roll/pitch rate omega_x, omega_y")
    yaw_rate: float = _f(0.0, "s^2/rad^2", "nonnegative", doc="yaw rate omega_z (yaw is uncontrolled on this robot)")
    velocity: float = _f(20.0, "s^2/m^2", "nonnegative", doc="horizontal velocity against the command v_xy_des")
    height: float = _f(20.0, "1/m^2", "nonnegative", doc="CoM height against the vertical template, every node")
    vertical_velocity: float = _f(1.0, "s^2/m^2", "nonnegative", doc="vertical velocity against the template, every node")
    apex_height: float = _f(2000.0, "1/m^2", "nonnegative", doc="CoM height at each predicted apex against h_des")
    liftoff_height: float = _f(
        2000.0, "1/m^2", "nonnegative", doc="CoM height at each predicted liftoff against the leg-at-l0 height (schedule consistency)"
    )
    force_horizontal: float = _f(1e-4, "1/N^2", "nonnegative", doc="effort: horizontal contact force")
    force_vertical: float = _f(1e-5, "1/N^2", "nonnegative", doc="effort: vertical contact force against the template force")
    thrust: float = _f(5e-2, "1/N^2", "nonnegative", doc="effort: each rotor thrust against T_base / 3")
    terminal_factor: float = _f(3.0, "-", "nonnegative", doc="state weights at the last node are multiplied by this")


@dataclass(frozen=True)
class ConstraintSettings:
    """Constraints of both baselines (inputs only: unilateral contact, friction, torque, thrust)."""

    friction_polygon_sides: int = _f(8, "-", doc="inscribed friction polygon; radius loss 1 - cos(pi / sides)")
    mu: float = _f(0.0, "-", "nonnegative", doc="friction coefficient; 0 takes params.robot.limits.mu (0.4, Table I)")
    f_z_min: float = _f(0.0, "N", "nonnegative", doc="lower bound of the normal force in stance (unilateral: >= 0)")
    thrust_min: float = _f(0.0, "N", "nonnegative", doc="lower bound of each rotor thrust (upper: params t_max)")
    torque_margin: float = _f(1.0, "-", doc="hip torque bound is torque_margin * tau_max (<= 1)")


@dataclass(frozen=True)
class ConvexSolverSettings:
    """ProxSuite dense QP of the convex SRB-MPC (`hopopt.mpc.convex`)."""

    eps_abs: float = _f(1e-6, "-", doc="ProxSuite absolute primal/dual residual tolerance (QP units: N and N m scale)")
    eps_rel: float = _f(0.0, "-", "nonnegative", doc="ProxSuite relative tolerance")
    max_iter: int = _f(200, "-", doc="ProxSuite outer iteration cap; hitting it is a failed solve")
    warm_start: str = _f(
        "previous_result", "-", "any", doc="ProxSuite initial guess: its previous primal-dual result, the previous plan shifted in time, or none",
        choices=("previous_result", "shifted_plan", "none"),
    )
    update_preconditioner: bool = _f(False, "-", "any", doc="recompute ProxSuite's Ruiz scaling every solve (else: once per layout)")
    discretization: str = _f(
        "zoh", "-", "any", doc="zoh: exact ZOH of the continuous linearization; exact: Jacobian of the RKMK4 step",
        choices=("zoh", "exact"),
    )


@dataclass(frozen=True)
class NMPCFullSettings:
    """Full NLP solve of the NMPC (mode "full")."""

    solver: str = _f("ipopt", "-", "any", doc="CasADi NLP plugin for the full solve", choices=("ipopt", "fatrop", "sqpmethod"))
    tolerance: float = _f(1e-6, "-", doc="optimality (KKT) tolerance passed to the solver")
    constraint_tolerance: float = _f(1e-7, "-", doc="constraint violation tolerance passed to the solver")
    max_iter: int = _f(100, "-", doc="iteration cap of the full solve")
    qpsol: str = _f("piqp", "-", "any", doc="QP plugin when solver = sqpmethod", choices=("qrqp", "osqp", "proxqp", "hpipm", "piqp", "daqp"))


@dataclass(frozen=True)
class NMPCRTISettings:
    """Real-time iteration (mode "rti"): one Gauss-Newton SQP step per solve."""

    qpsol: str = _f("piqp", "-", "any", doc="QP plugin of the SQP step", choices=("qrqp", "osqp", "proxqp", "hpipm", "piqp", "daqp"))
    qp_tolerance: float = _f(1e-6, "-", doc="tolerance of the QP solver (where it has one)")
    qp_max_iter: int = _f(500, "-", doc="iteration cap of the QP solver")
    iterations: int = _f(1, "-", doc="SQP steps per solve (1 is RTI)")


@dataclass(frozen=True)
class NMPCSettings:
    """Nonlinear SRB NMPC (`hopopt.mpc.nmpc`): problem, transcription and solver as separate choices."""

    problem: str = _f("srb_quaternion", "-", "any", doc="nonlinear SRB with a unit-quaternion attitude", choices=("srb_quaternion",))
    transcription: str = _f(
        "multiple_shooting", "-", "any", doc="shooting transcription", choices=("multiple_shooting", "single_shooting")
    )
    integrator: str = _f("rk4", "-", "any", doc="integrator of each shooting interval", choices=("rk4",))
    integrator_substeps: int = _f(1, "-", doc="RK4 substeps per shooting interval")
    hessian: str = _f("gauss_newton", "-", "any", doc="Hessian of the SQP methods", choices=("gauss_newton", "exact"))
    hessian_regularization: float = _f(1e-6, "-", "nonnegative", doc="added to the Gauss-Newton Hessian diagonal (Levenberg-Marquardt)")
    full: NMPCFullSettings = field(default_factory=NMPCFullSettings)
    rti: NMPCRTISettings = field(default_factory=NMPCRTISettings)


@dataclass(frozen=True)
class MPCSettings:
    """All settings of the two baselines; `load_settings()` returns one."""

    loop: LoopSettings = field(default_factory=LoopSettings)
    schedule: ScheduleSettings = field(default_factory=ScheduleSettings)
    weights: CostWeights = field(default_factory=CostWeights)
    constraints: ConstraintSettings = field(default_factory=ConstraintSettings)
    convex: ConvexSolverSettings = field(default_factory=ConvexSolverSettings)
    nmpc: NMPCSettings = field(default_factory=NMPCSettings)
    source_path: str = field(default="<defaults>", compare=False)

    def horizon_steps(self, first_phase: int) -> int:
        """N, the shooting intervals of the horizon starting in `first_phase` (1 stance: S-F-S, 0 flight: F-S-F)."""
        n_s, n_f = self.schedule.stance_steps, self.schedule.flight_steps
        return 2 * n_s + n_f if int(first_phase) == 1 else n_s + 2 * n_f


# --------------------------------------------------------------------------- #
# Validation
# --------------------------------------------------------------------------- #


def _fail(name: str, rule: str):
    raise SettingsError(f"{name}: {rule}")


def _is_settings_class(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _field_type(cls, f) -> Any:
    # `from __future__ import annotations` makes f.type a string; resolve it here.
    resolved = {
        "float": float, "int": int, "bool": bool, "str": str,
        **{c.__name__: c for c in (LoopSettings, ScheduleSettings, CostWeights, ConstraintSettings,
                                   ConvexSolverSettings, NMPCFullSettings, NMPCRTISettings, NMPCSettings)},
    }  # fmt: skip
    return resolved[f.type] if isinstance(f.type, str) else f.type


def _check_value(name: str, value: Any, tp, meta) -> Any:
    if tp is bool:
        if not isinstance(value, bool):
            _fail(name, f"must be true or false (got {type(value).__name__} {value!r})")
        return value
    if tp is str:
        if not isinstance(value, str):
            _fail(name, f"must be a string (got {type(value).__name__} {value!r})")
        choices = meta.get("choices")
        if choices and value not in choices:
            _fail(name, f"must be one of {list(choices)} (got {value!r})")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(name, f"must be a {'integer' if tp is int else 'number'} (got {type(value).__name__} {value!r})")
    if tp is int and not isinstance(value, int):
        _fail(name, f"must be an integer (got {value!r})")
    if isinstance(value, float) and math.isnan(value):
        _fail(name, "must not be NaN")
    rule = meta.get("rule", "any")
    if rule == "positive" and not value > 0:
        _fail(name, f"must be positive (got {value!r})")
    if rule == "nonnegative" and not value >= 0:
        _fail(name, f"must be non-negative (got {value!r})")
    # Infinity is allowed only where it means "never" (a deadline); elsewhere it is a typo.
    if math.isinf(value) and not name.endswith("deadline_ms"):
        _fail(name, f"must be finite (got {value!r})")
    return int(value) if tp is int else float(value)


def _build(cls, data: Any, prefix: str):
    if not isinstance(data, dict):
        _fail(prefix or "file", f"must be a table (got {type(data).__name__})")
    names = {f.name: f for f in fields(cls) if f.name != "source_path"}
    unknown = sorted(set(data) - set(names))
    if unknown:
        where = f"[{prefix}]" if prefix else "the top level"
        _fail(f"{prefix + '.' if prefix else ''}{unknown[0]}", f"unknown key; allowed in {where}: {sorted(names)}")
    kwargs = {}
    for name, f in names.items():
        dotted = f"{prefix}.{name}" if prefix else name
        if name not in data:
            continue
        tp = _field_type(cls, f)
        if _is_settings_class(tp):
            kwargs[name] = _build(tp, data[name], dotted)
        else:
            kwargs[name] = _check_value(dotted, data[name], tp, f.metadata)
    return cls(**kwargs)


def _cross_checks(s: MPCSettings) -> None:
    if s.loop.solve_rate_hz > s.loop.rate_hz:
        _fail("loop.solve_rate_hz", f"must not exceed loop.rate_hz ({s.loop.solve_rate_hz} > {s.loop.rate_hz})")
    if s.constraints.friction_polygon_sides < 3:
        _fail("constraints.friction_polygon_sides", f"must be at least 3 (got {s.constraints.friction_polygon_sides})")
    if s.constraints.torque_margin > 1:
        _fail("constraints.torque_margin", f"must be at most 1 (got {s.constraints.torque_margin})")
    if s.schedule.split_flight_at_apex and s.schedule.flight_steps % 2:
        _fail("schedule.flight_steps", f"must be even when schedule.split_flight_at_apex is true (got {s.schedule.flight_steps})")
    for name in ("stance_steps", "flight_steps"):
        if getattr(s.schedule, name) < 2:
            _fail(f"schedule.{name}", f"must be at least 2 (got {getattr(s.schedule, name)})")
    if s.schedule.min_phase_duration >= s.schedule.max_flight_duration:
        _fail("schedule.min_phase_duration", "must be below schedule.max_flight_duration")


def settings_from_dict(data: dict, source_path: str = "<dict>") -> MPCSettings:
    """Validate a parsed TOML mapping and build `MPCSettings` (missing keys take the defaults)."""
    settings = _build(MPCSettings, data, "")
    settings = dataclasses.replace(settings, source_path=source_path)
    _cross_checks(settings)
    return settings


def settings_to_dict(settings: MPCSettings) -> dict:
    """Nested plain dict of the settings (for saving beside a run's outputs)."""
    out = dataclasses.asdict(settings)
    out.pop("source_path", None)
    return out


def with_overrides(settings: MPCSettings, overrides: dict[str, Any]) -> MPCSettings:
    """Copy of `settings` with dotted fields replaced, validated like a file (`{"loop.solve_rate_hz": 50}`)."""
    if not isinstance(settings, MPCSettings):
        raise TypeError(f"settings must be MPCSettings (got {type(settings).__name__})")
    data = settings_to_dict(settings)
    for dotted, value in overrides.items():
        if not isinstance(dotted, str) or not dotted:
            raise SettingsError(f"{dotted!r}: override keys must be dotted field names")
        node = data
        parts = dotted.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                _fail(dotted, f"unknown section {part!r}")
            node = node[part]
        if parts[-1] not in node:
            _fail(dotted, f"unknown key; allowed: {sorted(node)}")
        node[parts[-1]] = value
    return settings_from_dict(data, source_path=f"{settings.source_path} + overrides")


def load_settings(path: str | Path | None = None) -> MPCSettings:
    """Load and validate an MPC settings file (the packaged `configs/mpc.toml` when `path` is None)."""
    path = default_settings_path() if path is None else Path(path)
    data = read_toml(path, "MPC settings file", SettingsError)
    return settings_from_dict(data, str(path))
