"""The hybrid event-driven simulator.

`simulate(params, scenario, controller, plant="srb" | "multibody", ...)` runs a
scenario (`load_scenario`) with any `hopopt.interface.Controller` in the loop
and returns a `SimResult` whose `log` is a `RunLog` indexed by signal name.
The simulator imports no controller.
"""

from hopopt.sim.contact import ContactLaw, ContactMode, Patch, Terrain
from hopopt.sim.integrator import HybridIntegrator, IntegratorSettings
from hopopt.sim.loop import ControllerOff, RunInterrupted, SimResult, simulate
from hopopt.sim.log import EventRecord, RunLog
from hopopt.sim.scenario import Scenario, ScenarioError, load_scenario

__all__ = [
    "simulate",
    "SimResult",
    "RunInterrupted",
    "RunLog",
    "EventRecord",
    "load_scenario",
    "Scenario",
    "ScenarioError",
    "ControllerOff",
    "HybridIntegrator",
    "IntegratorSettings",
    "ContactMode",
    "ContactLaw",
    "Patch",
    "Terrain",
]
