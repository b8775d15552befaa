"""A controller with its twin computed beside it: Python and onboard compute timed on the same ticks.

Each built-in controller has a Python implementation and a generated onboard
one (`TWINS`: `hfa` / `hfa-onboard`, `mpc` / `mpc-onboard`, `nmpc` /
`nmpc-onboard`). Timing one run of each sets two different runs against each
other and, worse, C against Python: what `hopopt compare` wants to show is
how the *methods* cost, so it runs every controller that has a twin as a
`ShadowedController`: the named controller (the *driver*) drives the plant,
and on every tick its twin (the *shadow*) is stepped on the same estimate and
command, its output compared and discarded. Both are timed on the same
ticks, on the same machine, under the same load.

Per tick, the driver's diagnostics gain (`SHADOW_KEYS`, all in us except the
deviation):

* `wall_python_step_us`: `step` of the Python implementation (perf_counter
  around the call);
* `wall_onboard_step_us`: the onboard implementation's compute: the C/C++
  step's own clock (`NATIVE_TIME_KEYS`: `hfa_step`, `mpc_step`) where it has
  one, else the whole `step` as called from Python (`nmpc-onboard`, whose
  problem set-up stays in Python and only the RTI step is C);
* `wall_onboard_call_us`: the onboard `step` as called from Python (ctypes
  and the diagnostics dict included);
* `twin_tau_deviation` (N m) and `twin_thrust_deviation` (N): max over the
  three hip torques and over the three thrusts of |driver - shadow|; the
  twins agree to ~1e-9 on the same inputs, so a large value says the
  shadow's timing is of a different computation.

The shadow's compute clock is a copy of the driver's (the same seeded solve
latencies, so the MPC twins receive their plans at the same ticks), and the
shadow never acts on the plant. In `wallclock` timing mode the loop's
latency would include the shadow's compute, so a shadow is refused there.
"""

from __future__ import annotations

import copy
import time

import numpy as np

from hopopt.interface import Actuation, Command, Controller, StateEstimate

__all__ = ["ShadowedController", "TWINS", "ONBOARD", "NATIVE_TIME_KEYS", "SHADOW_KEYS", "SHADOW_UNITS", "twin_of"]

TWINS = {"hfa": "hfa-onboard", "mpc": "mpc-onboard", "nmpc": "nmpc-onboard"}
ONBOARD = frozenset(TWINS.values())
# The onboard step's own clock, in its diagnostics (us): the C/C++ step alone, without ctypes.
NATIVE_TIME_KEYS = {"hfa-onboard": "wall_step_time_us", "mpc-onboard": "wall_compute_time_us"}
SHADOW_KEYS = ("wall_python_step_us", "wall_onboard_step_us", "wall_onboard_call_us", "twin_tau_deviation", "twin_thrust_deviation")
SHADOW_UNITS = {
    "wall_python_step_us": "us", "wall_onboard_step_us": "us", "wall_onboard_call_us": "us",
    "twin_tau_deviation": "N m", "twin_thrust_deviation": "N",
}  # fmt: skip


def twin_of(name: str) -> str | None:
    """The other implementation of built-in controller `name` (`hfa` <-> `hfa-onboard`, ...), None if it has none."""
    if name in TWINS:
        return TWINS[name]
    for python_name, onboard_name in TWINS.items():
        if name == onboard_name:
            return python_name
    return None


class ShadowedController:
    """`driver` drives the plant; `shadow`, its twin, is stepped beside it on the same inputs and timed (module docstring).

    driver_name, shadow_name: their `TWINS` names, one Python and one
    onboard. Implements `hopopt.interface.Controller` with the driver's rate,
    timing, reset state and actuation; diagnostics: the driver's plus
    `SHADOW_KEYS`.
    """

    def __init__(self, driver: Controller, driver_name: str, shadow: Controller, shadow_name: str):
        if twin_of(driver_name) != shadow_name or shadow_name is None:
            raise ValueError(f"{shadow_name!r} is not the twin of {driver_name!r} (twins: {TWINS})")
        for label, controller in (("driver", driver), ("shadow", shadow)):
            if not isinstance(controller, Controller):
                raise TypeError(f"{label} must be a Controller (got {type(controller).__name__})")
        if driver.rate_hz != shadow.rate_hz:
            raise ValueError(f"the twins tick at different rates ({driver_name} {driver.rate_hz} Hz, {shadow_name} {shadow.rate_hz} Hz)")
        self.driver, self.shadow = driver, shadow
        self.driver_name, self.shadow_name = driver_name, shadow_name
        self.onboard_name = shadow_name if shadow_name in ONBOARD else driver_name
        self._driver_is_python = driver_name not in ONBOARD
        self._native_key = NATIVE_TIME_KEYS.get(self.onboard_name)
        self.rate_hz = driver.rate_hz
        self.timing = getattr(driver, "timing", None)
        self.params = getattr(driver, "params", None)
        self.diagnostic_units = {**(getattr(driver, "diagnostic_units", None) or {}), **SHADOW_UNITS}

    def bind_clock(self, clock) -> None:
        """The driver gets the run's clock; the shadow a copy (the same seeded draws, its own stream state)."""
        if clock.mode == "wallclock":
            raise ValueError(
                f"a shadowed {self.driver_name} cannot run in wallclock timing mode: the loop would count the "
                f"shadow's ({self.shadow_name}) compute in the tick latency"
            )
        shadow_clock = copy.deepcopy(clock)
        if callable(getattr(self.driver, "bind_clock", None)):
            self.driver.bind_clock(clock)
        if callable(getattr(self.shadow, "bind_clock", None)):
            self.shadow.bind_clock(shadow_clock)

    def reset(self, estimate: StateEstimate) -> None:
        self.driver.reset(estimate)
        self.shadow.reset(estimate)

    def step(self, t: float, estimate: StateEstimate, command: Command) -> Actuation:
        """The driver's actuation of this tick, its diagnostics plus the twins' compute times and deviation."""
        start = time.perf_counter()
        actuation = self.driver.step(t, estimate, command)
        middle = time.perf_counter()
        try:
            twin = self.shadow.step(t, estimate, command)
        except Exception as err:  # name the shadow: the user asked for the driver, not for it
            raise RuntimeError(f"the shadow twin {self.shadow_name} of {self.driver_name} failed at t={t!r} s: {err}") from err
        stop = time.perf_counter()
        driver_us, shadow_us = (middle - start) * 1e6, (stop - middle) * 1e6
        python_us, call_us = (driver_us, shadow_us) if self._driver_is_python else (shadow_us, driver_us)
        onboard = twin if self._driver_is_python else actuation
        onboard_us = float(onboard.diagnostics[self._native_key]) if self._native_key else call_us
        diagnostics = dict(actuation.diagnostics)
        diagnostics.update(
            wall_python_step_us=python_us, wall_onboard_step_us=onboard_us, wall_onboard_call_us=call_us,
            twin_tau_deviation=float(np.max(np.abs(np.asarray(actuation.tau_m) - np.asarray(twin.tau_m)))),
            twin_thrust_deviation=float(np.max(np.abs(np.asarray(actuation.thrusts) - np.asarray(twin.thrusts)))),
        )  # fmt: skip
        return Actuation(tau_m=actuation.tau_m, thrusts=actuation.thrusts, diagnostics=diagnostics)
