"""The paper's Hierarchical Force Allocation (HFA) controller, Section III, section by section.

* `fsm`: stance/flight phase machine with the leg-length hysteresis;
* `planner`: vertical energy push, SO(3) PD moment, Raibert foot placement;
* `allocation`: stance leg QP, propeller residual QP, flight allocation (ProxSuite);
* `disk`: the exact friction-disk solve of the stance QP (`solve_disk_qp`);
* `polish`: the active-set polish of ProxSuite's solutions;
* `controller`: `HFAController`, the `Controller` protocol over the above.

`functions(params)` returns every CasADi Function an `HFAController` step
evaluates, by name: the set the onboard code generation exports.
"""

from __future__ import annotations

import casadi as ca

from hopopt.hfa.allocation import (
    FlightAllocationResult,
    PropellerAllocator,
    PropellerResult,
    QPStatus,
    StanceAllocator,
    StanceForceResult,
    flight_allocation,
    propeller_residual,
    stance_leg_force,
)
from hopopt.hfa.controller import DIAGNOSTIC_KEYS, HFAController
from hopopt.hfa.fsm import Phase, PhaseMachine, PhaseUpdate
from hopopt.hfa.planner import BufferedFunction, HFAPlanner
from hopopt.params import Params

__all__ = [
    "HFAController",
    "DIAGNOSTIC_KEYS",
    "Phase",
    "PhaseMachine",
    "PhaseUpdate",
    "HFAPlanner",
    "BufferedFunction",
    "StanceAllocator",
    "PropellerAllocator",
    "StanceForceResult",
    "PropellerResult",
    "FlightAllocationResult",
    "QPStatus",
    "stance_leg_force",
    "propeller_residual",
    "flight_allocation",
    "functions",
]


def functions(params: Params) -> dict[str, ca.Function]:
    """Every CasADi Function an `HFAController` step evaluates, by name (for code generation; SX, nothing compiled)."""
    return HFAController(params, compiled=False).functions
