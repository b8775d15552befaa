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

CONTROLLERS = ("hfa", "hfa-onboard", "mpc", "mpc-onboard", "nmpc", "nmpc-onboard", "nmpc-full")  # "nmpc" runs one SQP step per solve (RTI)
PLANTS = ("srb", "multibody")
SENSING = ("ideal", "realistic")
TIMING_PREFIX = "timing."
SHADOW_TWIN = "shadow_twin"  # override: run the controller's twin beside it, both timed (hopopt.shadow)


def _is_import_path(name: str) -> bool:
    module, sep, attr = name.partition(":")
    return bool(sep) and all(part.isidentifier() for part in module.split(".")) and attr.isidentifier()


@dataclass(frozen=True)
class ControllerSpec:
    """A controller by name, with settings overrides: picklable, checked before anything runs, called with `Params`.

    name: a built-in controller (`CONTROLLERS`) or an import path
    `package.module:factory` naming a callable that takes `Params` and returns
    an object with the `Controller` protocol (rate_hz, reset, step; a
    `timing` attribute for its compute latency, see `hopopt.timing`, else
    zero). overrides: `(dotted_path, value)` pairs: `timing.<key>` for the
    built-ins' timing models (`timing.mode`, `timing.solve.median_ms`, ...),
    and for the MPC baselines any `configs/mpc.toml` field
    (`loop.solve_rate_hz`); `shadow_twin` (True/False) for a built-in with an
    onboard twin (`hopopt.shadow.TWINS`): the twin is stepped beside it on
    the same ticks and both are timed (`ShadowedController`, what `hopopt
    compare` uses). propellers_enabled=False builds the HFA leg-only.
    `check()` raises ValueError naming the bad key or the bad import path.
    """

    name: str
    overrides: tuple = ()
    propellers_enabled: bool = True

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"controller must be a name or package.module:factory (got {self.name!r})")
        if self.name not in CONTROLLERS and not _is_import_path(self.name):
            raise ValueError(
                f"unknown controller {self.name!r}; choose one of {', '.join(CONTROLLERS)} or give an import path package.module:factory"
            )
        items = tuple(self.overrides.items()) if isinstance(self.overrides, dict) else tuple(self.overrides)
        for item in items:
            if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)):
                raise ValueError(f"controller overrides must be (dotted_path, value) pairs (got {item!r})")
        object.__setattr__(self, "overrides", items)
        if not self.propellers_enabled and self.name in ("mpc", "mpc-onboard", "nmpc", "nmpc-onboard", "nmpc-full"):
            raise ValueError(f"--no-propellers is only supported by the HFA controllers (got {self.name!r})")

    @property
    def builtin(self) -> bool:
        return self.name in CONTROLLERS

    def _split(self) -> tuple[dict, dict]:
        timing = {k[len(TIMING_PREFIX):]: v for k, v in self.overrides if k.startswith(TIMING_PREFIX)}
        settings = {k: v for k, v in self.overrides if not k.startswith(TIMING_PREFIX) and k != SHADOW_TWIN}
        return timing, settings

    @property
    def shadow_twin(self) -> str | None:
        """The twin to step beside this controller (the `shadow_twin` override), None without one.

        Raises ValueError for a value that is not True/False, or for a
        controller without a twin.
        """
        from hopopt.shadow import twin_of

        values = [v for k, v in self.overrides if k == SHADOW_TWIN]
        if not values:
            return None
        value = values[-1]
        if not isinstance(value, bool):
            raise ValueError(f"controller {self.name}: {SHADOW_TWIN} must be true or false (got {value!r})")
        if not value:
            return None
        twin = twin_of(self.name)
        if twin is None:
            raise ValueError(f"controller {self.name}: {SHADOW_TWIN}: it has no onboard twin (twins: hfa, mpc, nmpc and their -onboard builds)")
        return twin

    def timing(self):
        """The built-in controller's `ComputeTiming` with the timing overrides applied (None for an import path)."""
        if not self.builtin:
            return None
        from hopopt.timing import TimingError, load_timing

        timing_values, _ = self._split()
        try:
            return load_timing(self.name).with_values(timing_values)
        except TimingError as err:
            raise ValueError(f"controller {self.name}: {err}") from None

    def settings(self):
        """The MPC baselines' `MPCSettings` with the overrides applied (None for the others)."""
        _, values = self._split()
        if self.name not in ("mpc", "mpc-onboard", "nmpc", "nmpc-onboard", "nmpc-full"):
            if values:
                key = next(iter(values))
                what = "the HFA's settings are parameters (hfa.* paths of the parameter file)" if self.builtin else "an imported controller takes only Params"
                raise ValueError(f"controller {self.name}: {key}: unknown setting; {what}")
            return None
        from hopopt.mpc import load_settings, with_overrides

        return with_overrides(load_settings(), values) if values else load_settings()

    def factory(self):
        """The imported factory (import paths only), checked to be callable."""
        import importlib

        module_name, _, attr = self.name.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            raise ValueError(f"controller {self.name}: cannot import {module_name!r} ({err})") from None
        factory = getattr(module, attr, None)
        if factory is None:
            raise ValueError(f"controller {self.name}: module {module_name!r} has no attribute {attr!r}")
        if not callable(factory):
            raise ValueError(f"controller {self.name}: {attr!r} is not callable (a factory taking Params is expected)")
        return factory

    def check(self) -> None:
        """Validate the name, the import path and every override without building the controller."""
        if self.builtin:
            self.timing()
            self.settings()
            self.shadow_twin
        else:
            if any(k == SHADOW_TWIN for k, _ in self.overrides):
                raise ValueError(f"controller {self.name}: {SHADOW_TWIN} is only for the built-in controllers with a twin")
            self.settings()
            self.factory()

    def __call__(self, params: Params) -> Controller:
        if self.builtin:
            settings, timing = self.settings(), self.timing()
            controller = make_controller(self.name, params, self.propellers_enabled, settings=settings, timing=timing)
            twin = self.shadow_twin
            if twin is None:
                return controller
            from hopopt.shadow import ShadowedController

            # The twin with the driver's settings and timing: the same solve-latency model, so
            # its plans arrive at the same ticks (its clock is a copy of the driver's).
            shadow = make_controller(twin, params, self.propellers_enabled, settings=settings, timing=timing)
            return ShadowedController(controller, self.name, shadow, twin)
        controller = self.factory()(params)
        if not isinstance(controller, Controller):
            raise ValueError(
                f"controller {self.name}: the factory returned a {type(controller).__name__}, "
                "not a Controller (it needs rate_hz, reset(estimate) and step(t, estimate, command))"
            )
        return controller


def make_controller(name: str, params: Params, propellers_enabled: bool = True, settings=None, timing=None) -> Controller:
    """A fresh built-in controller by name (see `CONTROLLERS`); each owns its own workspace.

    settings: `MPCSettings` of the MPC baselines (default: the packaged);
    timing: its `hopopt.timing.ComputeTiming` (default: its entry of `configs/timing.toml`).
    """
    if name == "hfa":
        from hopopt.hfa import HFAController

        return HFAController(params, propellers_enabled=propellers_enabled, timing=timing)
    if name == "hfa-onboard":
        from hopopt.codegen.onboard import OnboardHFAController

        return OnboardHFAController(params, propellers_enabled=propellers_enabled, timing=timing)
    if name == "mpc-onboard":
        if not propellers_enabled:
            raise ValueError(f"--no-propellers is only supported by the HFA controllers (got {name!r})")
        from hopopt.codegen.mpc_onboard import OnboardMPCController

        return OnboardMPCController(params, settings, timing=timing)
    if name == "nmpc-onboard":
        if not propellers_enabled:
            raise ValueError(f"--no-propellers is only supported by the HFA controllers (got {name!r})")
        from hopopt.codegen.nmpc_export import OnboardNMPCController
        from hopopt.timing import load_timing

        return OnboardNMPCController(params, settings, timing=load_timing("nmpc-onboard") if timing is None else timing)
    if name in ("mpc", "nmpc", "nmpc-full"):
        if not propellers_enabled:
            raise ValueError(f"--no-propellers is only supported by the HFA controllers (got {name!r})")
        from hopopt.mpc import make_controller as make_baseline

        return make_baseline(name.replace("-", "_"), params, settings, timing)
    if _is_import_path(str(name)):
        return ControllerSpec(name)(params)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)} or give package.module:factory")


STABILITY_CONTROLLERS = ("hfa", "hfa-onboard", "mpc", "nmpc")  # what the orbit analysis can use


@dataclass(frozen=True)
class ControllerFactory:
    """A picklable `Callable[[Params], Controller]` by name, for the stability analysis and its maps.

    A return map has to be a function of the state, so the built-in
    controllers get `hopopt.timing.ZERO_TIMING` (no compute latency: every
    plan is used on the tick it was solved from, no solve is late) unless
    `wallclock_deadlines` is set (then the MPCs' solve latencies are measured,
    as `timing = "wallclock"`). An import path `package.module:factory` is
    built as given.
    """

    name: str
    wallclock_deadlines: bool = False

    def __post_init__(self):
        if self.name not in STABILITY_CONTROLLERS and not _is_import_path(self.name):
            raise ValueError(
                f"controller {self.name!r} cannot be used by the stability analysis; choose one of "
                f"{', '.join(STABILITY_CONTROLLERS)} or give an import path package.module:factory"
            )

    def __call__(self, params: Params) -> Controller:
        if self.name not in STABILITY_CONTROLLERS:
            return ControllerSpec(self.name)(params)
        from hopopt.timing import ZERO_TIMING, load_timing

        timing = ZERO_TIMING
        if self.wallclock_deadlines:
            timing = load_timing(self.name).with_values({"mode": "wallclock"})
        return make_controller(self.name, params, timing=timing)


@dataclass(frozen=True)
class RunRequest:
    """One closed-loop run: scenario name or path, controller, plant, sensing, seed, duration (s), timing mode.

    controller: a built-in name or `package.module:factory` (`ControllerSpec`);
    timing: None (the controller's timing model, "modeled" for the built-ins),
    "modeled" or "wallclock" (`hopopt.timing`).
    """

    scenario: str
    controller: str = "hfa"
    plant: str = "srb"
    sensing: str | None = None  # None: the scenario's preset
    seed: int | None = None  # None: the scenario's seed
    duration: float | None = None  # None: the scenario's duration
    propellers_enabled: bool = True
    timing: str | None = None
    log_every: int = 1  # keep every N-th tick in the log (`simulate`)
    engine: str = "python"  # "compiled": whole ticks in C++ (`hopopt.sim.compiled_loop`; SRB plant, hfa-onboard)

    def __post_init__(self):
        ControllerSpec(self.controller, propellers_enabled=self.propellers_enabled)  # raises naming the controller
        if isinstance(self.log_every, bool) or not isinstance(self.log_every, int) or self.log_every < 1:
            raise ValueError(f"log_every must be a positive integer number of ticks (got {self.log_every!r})")
        from hopopt.timing import TIMING_MODES

        if self.timing is not None and self.timing not in TIMING_MODES:
            raise ValueError(f"timing must be one of {', '.join(TIMING_MODES)} (got {self.timing!r})")
        if self.engine not in ("python", "compiled"):
            raise ValueError(f"engine must be 'python' or 'compiled' (got {self.engine!r})")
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

    spec = ControllerSpec(request.controller, propellers_enabled=request.propellers_enabled)
    spec.check()
    controller = spec(params)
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
        timing=request.timing,
        log_every=request.log_every,
        engine=request.engine,
    )
    return _named(result, request)


def _named(result, request: RunRequest):
    # The simulator records the class; runs are named by the CLI's controller name.
    for meta in (result.meta, result.log.meta):
        meta["controller_class"] = meta.get("controller")
        meta["controller"] = request.controller
    return result


def run(request: RunRequest, params: Params, out_dir: str | Path, progress: bool = True, figures: bool = True):
    """Run one request and write `log.npz`, `summary.json`, `params.json` and the figures into out_dir.

    Interrupted (SIGINT, or SIGTERM under `hopopt.interrupts.stop_on_signals`),
    the ticks so far are written the same way and returned, with
    `summary["interrupted"]` true, `interrupt_signal` and `duration_s` the
    time reached: nothing computed is lost.
    """
    import time

    from hopopt.analysis.run_figures import save_run
    from hopopt.sim import RunInterrupted

    started = time.perf_counter()  # summary.json's wall_run_time_s: controller build, simulation, log, figures
    try:
        result = simulate_request(request, params, progress=progress)
    except RunInterrupted as stop:
        result = _named(stop.result, request)
    out = Path(out_dir)
    outputs = save_run(result, params, out, figures=figures, run_started=started)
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
    timing: str | None = None,
    workers: int = 0,
    scheduler: str | None = None,
    keep_logs: bool = False,
    twin_timing: bool = True,
) -> list[dict]:
    """Run every controller on identical scenario, plant, sensing, seeds and timing mode; write compare.json/.md and figures.

    keep_logs: also keep every run's log as out_dir/logs/CONTROLLER_seedN/log.npz (`compare_runs`).
    twin_timing: run every controller that has a twin (`hopopt.shadow.TWINS`)
    with the twin stepped beside it on the same ticks, so that each row has
    the Python and the onboard compute measured in the same run (not in
    wallclock timing mode, where the shadow would count in the latency). A
    twin that cannot be built here (no compiler, an unsupported setting) is
    left out with a one-line note, and its row says why (`twin_note`).

    The runs go through the sweep engine (`hopopt.sweep`): the seeds are a
    one-axis sweep per controller. workers=0 runs them in this process; N > 0
    on a local Dask cluster of N processes; scheduler: an existing Dask
    cluster's address. A run that raises ends the comparison with a
    ValueError naming the controller, the seed and the exception.
    Interrupted (SIGINT; SIGTERM under `hopopt.interrupts.stop_on_signals`),
    every finished run's log and summary are written to
    out_dir/logs/CONTROLLER_seedN/, the comparison over the seeds that every
    controller finished to compare.json/.md, `interrupted.json` says how
    many ran, and `ComparisonInterrupted` is raised.
    """
    from hopopt.analysis.compare import compare_runs
    from hopopt.sweep.engine import RunsInterrupted, run_points
    from hopopt.sweep.spec import spec_from_dict

    if not controllers:
        raise ValueError("controllers must name at least one controller")
    for name in controllers:
        ControllerSpec(name).check()  # every name and import path before the first run
    data = {"scenario": str(scenario), "controllers": list(controllers), "plant": plant, "seeds": list(seeds), "axes": {}}
    if sensing is not None:
        data["sensing"] = sensing
    if duration is not None:
        data["duration_s"] = float(duration)
    if timing is not None:
        data["fixed"] = {"controller.timing.mode": timing}
    if not isinstance(twin_timing, bool):
        raise ValueError(f"twin_timing must be True or False (got {twin_timing!r})")
    twin_notes = _shadow_twins(controllers, params, timing) if twin_timing else {}
    shadowed = [name for name, note in twin_notes.items() if note is None]
    if shadowed:
        data["controller_settings"] = {name: {SHADOW_TWIN: True} for name in shadowed}
    points = spec_from_dict(data, default_name="compare", params=params).points(keep_logs=True)
    try:
        rows = run_points(points, workers=workers, scheduler=scheduler, progress=progress)
    except RunsInterrupted as stop:
        _save_interrupted_comparison(stop, controllers, params, Path(out_dir))
        raise ComparisonInterrupted(len(stop.rows), stop.total, Path(out_dir)) from None
    results: dict[str, list] = {name: [] for name in controllers}
    for row in rows:
        if row["status"] == "error":
            raise ValueError(f"{row['controller']}, seed {row['seed']}: the run failed: {row.get('error')}")
        results[row["controller"]].append(row["log"])
    out = Path(out_dir)
    table = compare_runs(results, out, keep_logs=keep_logs, twin_notes=twin_notes)
    write_json_atomically(out / "params.json", params_record(params))
    return table


def _shadow_twins(controllers: list[str], params: Params, timing: str | None) -> dict[str, str | None]:
    """{controller: None if its twin will be stepped beside it, else why not} for the controllers with a twin.

    Each twin is built once here, before any run, so that a build failure
    is a note rather than a failed comparison, and the compile cache is warm
    for every run (and worker).
    """
    import sys

    from hopopt.shadow import twin_of

    notes: dict[str, str | None] = {}
    for name in controllers:
        twin = twin_of(name)
        if twin is None:
            continue
        spec = ControllerSpec(name)
        mode = timing if timing is not None else spec.timing().mode
        if mode == "wallclock":
            notes[name] = f"{twin} not timed beside it: wallclock timing mode (its compute would count in the loop's latency)"
            continue
        try:
            make_controller(twin, params, settings=spec.settings(), timing=spec.timing())
        except (RuntimeError, ValueError, OSError) as err:  # BuildError, OnboardError, a refused setting
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            notes[name] = f"{twin} not timed beside it: it could not be built here ({first})"
        else:
            notes[name] = None
        if notes[name] is not None:
            print(f"compare: {name}: {notes[name]}", file=sys.stderr, flush=True)
    return notes


class ComparisonInterrupted(KeyboardInterrupt):
    """`compare` was interrupted after `finished` of `total` runs; what finished is in `out` (see `compare`)."""

    def __init__(self, finished: int, total: int, out: Path):
        super().__init__(f"comparison interrupted after {finished} of {total} runs")
        self.finished, self.total, self.out = finished, total, out


def _save_interrupted_comparison(stop, controllers: list[str], params: Params, out: Path) -> None:
    """Every finished run's log under out/logs/, and the comparison over the seeds every controller finished."""
    from hopopt.analysis.compare import compare_runs
    from hopopt.analysis.metrics import summarize

    finished = [row for row in stop.rows if row.get("status") != "error" and row.get("log") is not None]
    for row in finished:
        folder = out / "logs" / f"{row['controller'].replace(':', '_').replace('/', '_')}_seed{row['seed']}"
        row["log"].save(folder / "log.npz")
        write_json_atomically(folder / "summary.json", summarize(row["log"], params))
    seeds_done = [{row["seed"] for row in finished if row["controller"] == name} for name in controllers]
    complete = sorted(set.intersection(*seeds_done)) if seeds_done else []
    if complete:
        results = {name: [row["log"] for row in finished if row["controller"] == name and row["seed"] in complete]
                   for name in controllers}
        compare_runs(results, out)
    write_json_atomically(out / "interrupted.json", {
        "interrupted": True, "runs_finished": len(finished), "runs_total": stop.total,
        "seeds_compared": complete, "logs": sorted(str(p.relative_to(out)) for p in (out / "logs").glob("*/log.npz")),
    })  # fmt: skip
    write_json_atomically(out / "params.json", params_record(params))
