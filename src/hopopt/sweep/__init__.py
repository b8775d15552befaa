"""Monte Carlo sweeps on Dask distributed with resumable Parquet results (`hopopt sweep`).

* `spec`: the TOML spec (axes over parameters, plant-only model error,
  scenario fields, a push by magnitude/direction/phase, sensing noise,
  controller settings; grid or Latin hypercube);
* `expand`: the spec's samples, each resolved and checked, times controllers and seeds;
* `point`: one run, `RunPoint` (frozen, picklable, keyed by a hash of what
  defines it) and `run_point(point) -> row`;
* `store`: the Parquet dataset of rows, written as runs finish;
* `engine`: `run_sweep` (LocalCluster, a scheduler address, or in-process)
  and `run_points` (rows in memory, for `hopopt compare`);
* `report`: `sweep.md` and figures with Wilson intervals.

Like `hopopt.experiment`, this package wires controllers and the simulator;
nothing below it imports it.
"""

from hopopt.sweep.engine import SweepOutcome, run_points, run_sweep
from hopopt.sweep.point import RunPoint, run_point
from hopopt.sweep.spec import Axis, SpecError, SweepSpec, load_spec, spec_from_dict
from hopopt.sweep.store import ResultStore

__all__ = [
    "Axis", "SpecError", "SweepSpec", "load_spec", "spec_from_dict", "RunPoint", "run_point",
    "ResultStore", "SweepOutcome", "run_sweep", "run_points",
]
