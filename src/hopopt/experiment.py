"""Wiring of controllers, plants and scenarios: what `hopopt run`, `hopopt compare` and the studies share.

This module and the studies are the only places that import both a controller
package (`hopopt.hfa`, `hopopt.mpc`, `hopopt.codegen`) and the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hopopt.fileio import write_json_atomically
from hopopt.interface import Controller
from hopopt.params import Params

CONTROLLERS = ("hfa", "hfa-onboard", "mpc", "nmpc", "nmpc-full")  # "nmpc" runs one SQP step per solve (RTI)
PLANTS = ("srb", "multibody")
SENSING = ("ideal", "realistic")


def make_controller(name: str, params: Params, propellers_enabled: bool = True) -> Controller:
    """A fresh controller by name (see `CONTROLLERS`); each owns its own workspace."""
    if name == "hfa":
        from hopopt.hfa import HFAController

        return HFAController(params, propellers_enabled=propellers_enabled)
    if name == "hfa-onboard":
        from hopopt.codegen.onboard import OnboardHFAController

        return OnboardHFAController(params, propellers_enabled=propellers_enabled)
    if name in ("mpc", "nmpc", "nmpc-full"):
        if not propellers_enabled:
            raise ValueError(f"--no-propellers is only supported by the HFA controllers (got {name!r})")
        from hopopt.mpc import make_controller as make_baseline

        return make_baseline(name.replace("-", "_"), params)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")


STABILITY_CONTROLLERS = ("hfa", "hfa-onboard", "mpc", "nmpc")  # what the orbit analysis can use


@dataclass(frozen=True)
class ControllerFactory:
    """A picklable `Callable[[Params], Controller]` by name, for the stability analysis and its maps.

    The MPC baselines decide from the wall clock whether a solve was late
    (`loop.solve_deadline_ms`); a return map has to be a function of the
    state, so here the deadline is off (every solve is applied) unless
    `wallclock_deadlines` is set.
    """

    name: str
    wallclock_deadlines: bool = False

    def __post_init__(self):
        if self.name not in STABILITY_CONTROLLERS:
            raise ValueError(f"controller {self.name!r} cannot be used by the stability analysis; choose one of {', '.join(STABILITY_CONTROLLERS)}")

    def __call__(self, params: Params) -> Controller:
        if self.name in ("mpc", "nmpc") and not self.wallclock_deadlines:
            from hopopt.mpc import load_settings, make_controller as make_baseline, with_overrides

            settings = with_overrides(load_settings(), {"loop.solve_deadline_ms": float("inf")})
            return make_baseline(self.name, params, settings)
        return make_controller(self.name, params)


@dataclass(frozen=True)
class RunRequest:
    """One closed-loop run: scenario name or path, controller, plant, sensing, seed, duration (s)."""

    scenario: str
    controller: str = "hfa"
    plant: str = "srb"
    sensing: str | None = None  # None: the scenario's preset
    seed: int | None = None  # None: the scenario's seed
    duration: float | None = None  # None: the scenario's duration
    propellers_enabled: bool = True

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS} (got {self.controller!r})")
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS} (got {self.plant!r})")
        if self.sensing is not None and self.sensing not in SENSING:
            raise ValueError(f"sensing must be one of {SENSING} (got {self.sensing!r})")
        if self.duration is not None and not self.duration > 0:
            raise ValueError(f"duration must be positive seconds (got {self.duration!r})")
        if self.seed is not None and (not isinstance(self.seed, int) or self.seed < 0):
            raise ValueError(f"seed must be a non-negative integer (got {self.seed!r})")


def simulate_request(request: RunRequest, params: Params, progress: bool = True):
    """Run one request and return the simulator's `SimResult`."""
    from hopopt.sim import simulate

    controller = make_controller(request.controller, params, request.propellers_enabled)
    result = simulate(
        params,
        request.scenario,
        controller,
        plant=request.plant,
        sensing=request.sensing,
        seed=request.seed,
        duration=request.duration,
        progress=progress,
        propellers_enabled=request.propellers_enabled,
    )
    # The simulator records the class; runs are named by the CLI's controller name.
    for meta in (result.meta, result.log.meta):
        meta["controller_class"] = meta.get("controller")
        meta["controller"] = request.controller
    return result


def run(request: RunRequest, params: Params, out_dir: str | Path, progress: bool = True, figures: bool = True):
    """Run one request and write `log.npz`, `summary.json`, `params.json` and the figures into out_dir."""
    from hopopt.analysis.run_figures import save_run

    result = simulate_request(request, params, progress=progress)
    out = Path(out_dir)
    outputs = save_run(result, params, out, figures=figures)
    write_json_atomically(out / "params.json", params_record(params))
    return outputs


def params_record(params: Params) -> dict:
    """The full parameter set as JSON-able rows, saved beside every run for reproducibility."""
    return {
        "source": params.source_path,
        "values": {
            name: {"value": list(q.value) if isinstance(q.value, tuple) else q.value, "unit": q.unit, "source": q.source}
            for name, q in params.rows()
        },
    }


def parse_seeds(text: str) -> list[int]:
    """"0-4" -> [0, 1, 2, 3, 4]; "0,2,5" -> [0, 2, 5]; "3" -> [3]."""
    seeds: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise ValueError(f"seeds must look like '0-4' or '0,2,5' (got {text!r})") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct non-negative integers (got {text!r})")
    return seeds


def compare(
    scenario: str,
    controllers: list[str],
    params: Params,
    out_dir: str | Path,
    plant: str = "srb",
    sensing: str | None = None,
    seeds: list[int] = (0,),
    duration: float | None = None,
    progress: bool = True,
) -> list[dict]:
    """Run every controller on identical scenario, plant, sensing and seeds; write compare.json/.md and figures."""
    from hopopt.analysis.compare import compare_runs

    if not controllers:
        raise ValueError("controllers must name at least one controller")
    for name in controllers:
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
    results: dict[str, list] = {}
    for name in controllers:
        results[name] = []
        for seed in seeds:
            request = RunRequest(scenario, name, plant, sensing=sensing, seed=seed, duration=duration)
            if progress:
                print(f"== {name}, seed {seed}", flush=True)
            results[name].append(simulate_request(request, params, progress=progress))
    out = Path(out_dir)
    rows = compare_runs(results, out)
    write_json_atomically(out / "params.json", params_record(params))
    return rows
