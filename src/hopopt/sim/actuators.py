"""Actuator models: hip torque saturation, rotor thrust lag and bounds, propeller drag torque.

* Hip motors: the commanded torque of each motor is clipped to
  [-tau_max, tau_max] (Table I, 20 N m); the motor is otherwise ideal (torque
  source), its rotor inertia is the plant's armature.
* Rotors: each thrust command is clipped to [0, t_max] (Table I, 10 N), the
  collective to T_max (scaled down uniformly if above), and the actual thrust
  follows the clipped command through a first-order lag
  t_dot = (t_cmd - t) / time_constant (`params.robot.rotors.time_constant`).
  The lag is part of the plant's continuous state (`thrust_rate_sx`); its
  exact solution over a held command, `thrust_lag_exact`, checks it.
* Propeller drag: the reaction torque -s_i kappa t_i d_t of every rotor
  (spin directions s_i, ratio kappa, `hopopt.models.rotors.Rotors`); the three
  spins do not balance, so the collective thrust leaves a yaw torque and yaw
  drifts as on the robot. The plant adds it through `SRBModel(...,
  propeller_drag=True)`.
* `propellers_enabled=False` (the CLI's `--no-propellers`) forces every thrust
  command to zero.
* A stuck rotor (`hopopt.sim.faults.RotorStuck`, a scenario's `[[fault]]`) is
  not a limit of these actuators: the loop zeroes that rotor's thrust command
  at the plant input, exactly from the fault's start, after `apply`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hopopt.params import Params

__all__ = ["Actuators", "AppliedCommand", "thrust_rate_sx", "thrust_lag_exact"]


@dataclass(frozen=True)
class AppliedCommand:
    """What reaches the plant after the actuator limits.

    tau_m (3,) N m applied hip torques; thrust_cmd (3,) N clipped thrust
    commands (the lag's input); torque_saturated / thrust_clipped: whether a
    limit was active this tick.
    """

    tau_m: np.ndarray
    thrust_cmd: np.ndarray
    torque_saturated: bool
    thrust_clipped: bool


class Actuators:
    """Limits of one robot; `apply(tau_m, thrusts)` returns the `AppliedCommand`."""

    def __init__(self, params: Params, propellers_enabled: bool = True):
        if not isinstance(propellers_enabled, bool):
            raise TypeError(f"propellers_enabled must be a bool (got {type(propellers_enabled).__name__})")
        limits = params.robot.limits
        self.tau_max: float = limits.tau_max
        self.t_max: float = limits.t_max
        self.T_max: float = limits.T_max
        self.time_constant: float = params.robot.rotors.time_constant
        self.propellers_enabled = propellers_enabled

    def apply(self, tau_m, thrusts) -> AppliedCommand:
        """Saturate a controller's output. Non-finite values raise ValueError (a controller fault)."""
        tau = np.asarray(tau_m, dtype=float)
        thrust = np.asarray(thrusts, dtype=float)
        if tau.shape != (3,) or thrust.shape != (3,):
            raise ValueError(f"actuation must have tau_m (3,) and thrusts (3,) (got {tau.shape}, {thrust.shape})")
        # Plain float arithmetic: this runs every control tick (numpy's per-call cost dominates at n = 3).
        tau_list = tau.tolist()
        thrust_list = thrust.tolist()
        total_in = sum(tau_list) + sum(thrust_list)
        if not math.isfinite(total_in):  # any NaN or infinity makes the sum non-finite
            raise ValueError(f"controller returned a non-finite actuation: tau_m={tau}, thrusts={thrust}")
        limit = self.tau_max
        tau_out = [min(limit, max(-limit, x)) for x in tau_list]
        if self.propellers_enabled:
            thrust_out = [min(self.t_max, max(0.0, x)) for x in thrust_list]
            total = sum(thrust_out)
            if total > self.T_max:
                thrust_out = [x * (self.T_max / total) for x in thrust_out]
        else:
            thrust_out = [0.0, 0.0, 0.0]
        # Equal lists clip nothing: the 1e-12 comparison only runs when a limit changed a thrust.
        thrust_clipped = thrust_out != thrust_list and any(abs(a - b) > 1e-12 for a, b in zip(thrust_out, thrust_list))
        return AppliedCommand(
            tau_m=np.array(tau_out),
            thrust_cmd=np.array(thrust_out),
            torque_saturated=tau_out != tau_list,
            thrust_clipped=thrust_clipped,
        )


def thrust_rate_sx(thrust, thrust_cmd, time_constant: float):
    """First-order rotor lag (SX or numpy): d t / d t = (t_cmd - t) / time_constant, N/s."""
    return (thrust_cmd - thrust) / time_constant


def thrust_lag_exact(thrust0, thrust_cmd, time_constant: float, dt: float) -> np.ndarray:
    """Exact lag response after dt seconds with the command held: t_cmd + (t0 - t_cmd) exp(-dt / T)."""
    thrust0 = np.asarray(thrust0, dtype=float)
    thrust_cmd = np.asarray(thrust_cmd, dtype=float)
    return thrust_cmd + (thrust0 - thrust_cmd) * math.exp(-dt / time_constant)
