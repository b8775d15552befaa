"""Units of the run log's signals: what `RunLog.unit(name)` answers and what `log.npz` stores in its metadata.

Vocabulary: SI with `N m` for torques and `us` for microseconds; `rad` for
every angle (the log holds no degrees: `roll`, `est_rpy`, `q`, `e_R` are all
rad); `1` a dimensionless number (a rotation-matrix entry, a fraction);
`flag` a 0/1 value; `count` a non-negative integer; `code` an integer whose
meaning is in the metadata (`contact_modes`, `patches`, `diagnostic_codes`)
or in the controller's documentation (QP and solver status codes).

The loop's and the plants' signals are listed in `SIGNAL_UNITS`. A
controller's diagnostic `key` is logged as `diag_key` (`phase` as `phase`);
its unit is the controller's `diagnostic_units[key]` (the built-ins declare
every key), else read from the key's suffix (`_us`, `_s`), else `unknown`.
Frames are those of the design conventions: `p`, `v`, `f_c`, `F_wind` world;
`omega`, `est_omega` body; `p_foot` body (CoM to foot).
"""

from __future__ import annotations

__all__ = ["SIGNAL_UNITS", "UNKNOWN", "signal_units"]

UNKNOWN = "unknown"

SIGNAL_UNITS: dict[str, str] = {
    # time, command, timing
    "t": "s", "cmd_v_xy": "m/s", "cmd_v_x": "m/s", "cmd_v_y": "m/s", "cmd_h_des": "m",
    "delay_s": "s", "compute_latency_s": "s", "late_tick": "flag", "wall_controller_step_us": "us",
    "events_in_tick": "count", "contact_mode": "code", "in_contact": "flag", "patch": "code", "phase": "code",
    "fault_active": "code",
    # true state of the plant
    "p": "m", "p_x": "m", "p_y": "m", "p_z": "m", "v": "m/s", "v_x": "m/s", "v_y": "m/s", "v_z": "m/s",
    "R": "1", "rpy": "rad", "roll": "rad", "pitch": "rad", "yaw": "rad", "omega": "rad/s",
    "q": "rad", "qd": "rad/s", "p_foot": "m", "foot": "m", "foot_velocity": "m/s", "foot_clearance": "m",
    "leg_length": "m", "f_c": "N", "f_x": "N", "f_y": "N", "f_z": "N", "thrust": "N",
    "com": "m", "h_ang": "kg m^2/s", "closure_residual": "m",
    # estimate
    "est_p": "m", "est_v": "m/s", "est_v_x": "m/s", "est_v_y": "m/s", "est_R": "1", "est_rpy": "rad",
    "est_roll": "rad", "est_pitch": "rad", "est_yaw": "rad", "est_omega": "rad/s", "est_q": "rad",
    "est_qd": "rad/s", "est_contact": "flag",
    # actuation and disturbances
    "tau_cmd": "N m", "thrust_cmd": "N", "tau_applied": "N m", "thrust_applied": "N",
    "F_wind": "N", "wind_xy": "m/s",
}  # fmt: skip


def _from_suffix(key: str) -> str:
    if key.endswith("_us"):
        return "us"
    if key.endswith("_s"):
        return "s"
    return UNKNOWN


def signal_units(names, diagnostic_units: dict | None = None) -> dict[str, str]:
    """{signal name: unit} for the given log signal names (see the module docstring)."""
    declared = dict(diagnostic_units or {})
    units = {}
    for name in names:
        if name in SIGNAL_UNITS:
            units[name] = SIGNAL_UNITS[name]
        elif name.startswith("diag_"):
            key = name[len("diag_"):]
            units[name] = str(declared.get(key, _from_suffix(key)))
        else:
            units[name] = _from_suffix(name)
    return units
