"""SRB-MPC and NMPC baselines with the same `Controller` interface as the HFA (the paper's future work).

* `ConvexMPCController(params, settings)`: the SRB linearized along the
  predicted reference, one ProxSuite QP per solve (`hopopt.mpc.convex`);
* `NMPCController(params, settings, mode="full" | "rti")`: the nonlinear SRB,
  multiple shooting, CasADi NLP (`hopopt.mpc.nmpc`);
* both over the predicted contact schedule of `hopopt.mpc.schedule`, with
  settings from `configs/mpc.toml` (`hopopt.mpc.settings.load_settings`).

Leg and rotors share one optimization (no hierarchy): the coupled alternative
the paper's HFA is contrasted with.
"""

from hopopt.mpc.convex import ConvexMPCController, ConvexSRBMPC
from hopopt.mpc.loop import DIAGNOSTIC_KEYS, MPCControllerBase
from hopopt.mpc.problem import SolverStatus
from hopopt.mpc.nmpc import NMPC, NMPCController
from hopopt.mpc.schedule import ContactSchedule, SchedulePredictor
from hopopt.mpc.settings import MPCSettings, SettingsError, load_settings, with_overrides

__all__ = [
    "ConvexMPCController",
    "NMPCController",
    "ConvexSRBMPC",
    "NMPC",
    "MPCControllerBase",
    "SolverStatus",
    "DIAGNOSTIC_KEYS",
    "ContactSchedule",
    "SchedulePredictor",
    "MPCSettings",
    "SettingsError",
    "load_settings",
    "with_overrides",
    "make_controller",
]


def make_controller(name: str, params, settings: MPCSettings | None = None, timing=None, compiled: bool = True):
    """The baseline called `name`: "mpc" (convex), "nmpc" / "nmpc_rti" (RTI) or "nmpc_full" (full solves).

    timing: a `hopopt.timing.ComputeTiming` (default: the controller's entry of `configs/timing.toml`).
    compiled: evaluate the loop's CasADi Functions compiled to C (`MPCControllerBase`).
    """
    if name == "mpc":
        return ConvexMPCController(params, settings, timing, compiled=compiled)
    if name in ("nmpc", "nmpc_rti"):
        return NMPCController(params, settings, mode="rti", timing=timing, compiled=compiled)
    if name == "nmpc_full":
        return NMPCController(params, settings, mode="full", timing=timing, compiled=compiled)
    raise ValueError(f"unknown MPC baseline {name!r}; expected one of 'mpc', 'nmpc', 'nmpc_rti', 'nmpc_full'")
