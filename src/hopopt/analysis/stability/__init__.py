"""Linearized stability analysis: attitude-loop margins (and, from other modules, the hopping limit cycle)."""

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
