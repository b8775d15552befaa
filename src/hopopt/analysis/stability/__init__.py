"""Linearized stability analysis of the HFA and its baselines: loop margins, the hopping orbit, gain maps.

Modules: `loops`, `margins` and `vertical` (linear loop models built from `Params`, their margins),
`hop`, `orbit`, `floquet` (the apex return map, Newton shooting, multipliers,
`analyse_orbit`), `saltation`, `tick_jacobian`, `analytic` (the return map's
Jacobian analytically), `vertical_hopper` (1D reference), `maps` (parameter
maps). The margin names are re-exported here; `margins` itself is not, so the
submodule of that name stays importable.
"""

# `margins(model)` itself is not re-exported: as a package attribute it would shadow the
# submodule `margins` (`import hopopt.analysis.stability.margins as m` would give the function).
from hopopt.analysis.stability.margins import (
    AXES,
    PHASES,
    LimitCycle,
    LoopMargins,
    LoopModel,
    all_margins,
    frequency_grid_hz,
    loop_frequency_response,
    loop_model,
    loop_transfer,
    rotor_moment_bounds,
    saturation_describing_function,
    save_margin_figures,
)
from hopopt.analysis.stability.vertical import VerticalLoop, vertical_loop

__all__ = [
    "AXES", "PHASES", "LimitCycle", "LoopMargins", "LoopModel", "all_margins", "frequency_grid_hz",
    "loop_frequency_response", "loop_model", "loop_transfer", "rotor_moment_bounds",
    "saturation_describing_function", "save_margin_figures", "VerticalLoop", "vertical_loop",
]  # fmt: skip
