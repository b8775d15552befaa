"""Throughput of `hopopt sweep`: runs per minute of a fixed 32-run sweep on 1 and 2 Dask workers,
and the engine's overhead against calling `simulate` in a loop.

The sweep: the indoor scenario hopping in place, HFA on the SRB plant with realistic sensing,
plant mass (4 values) x floor friction (4 values) x seeds 0-1, 1.0 s simulated per run.
Timed: `run_sweep` from the first submission to `results.parquet` written (scheduling, transfer,
Parquet writes included); not timed: starting the LocalCluster and one warm-up run per worker
(imports, compiled plant functions), the same warm-up the loop gets. Each configuration runs the
32 runs twice: the first pass (`*_cold`) also pays each process's first use of every parameter
set's compiled functions (loaded from the disk cache, or compiled), which a long sweep pays once
per worker; the second pass (new keys' folder, same processes) is the steady state that the
headline numbers use. `engine_overhead_fraction`
is (1-worker sweep time - loop time) / loop time, where the loop builds each run's parameters,
scenario and controller and calls `simulate` + `summarize` in this process; the fastest of
`--repeats` interleaved timings of each is used. `engine_overhead_fraction_cpu` is the same in
CPU time, summed over every process of the cluster (scheduler and client, nanny, worker), which
a busy shared machine disturbs less than wall time. Targets (issue 10):
scaling_2_over_1 >= 1.7, engine_overhead_fraction <= 0.05 on a 2-core machine. Not a test:
nothing is asserted.

    python benchmarks/sweep_throughput.py [--repeats 3] [--json benchmarks/results/sweep_throughput.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from dataclasses import dataclass

os.environ.setdefault("MPLBACKEND", "Agg")

from hopopt.benchmarking import header_line, machine_block  # noqa: E402
from hopopt.fileio import write_json_atomically  # noqa: E402
from hopopt.sweep import run_sweep, spec_from_dict  # noqa: E402

TARGETS = {"scaling_2_over_1": 1.7, "engine_overhead_fraction": 0.05}
SPEC = {
    "name": "throughput",
    "scenario": "indoor",
    "controllers": ["hfa"],
    "plant": "srb",
    "sensing": "realistic",
    "seeds": "0-1",
    "duration_s": 1.0,
    "fixed": {"scenario.command.t_s": [0.0], "scenario.command.v_x_mps": [0.0], "scenario.command.v_y_mps": [0.0]},
    "axes": {"plant.robot.mass": "3.3:4.2:4", "scenario.terrain[0].mu": "0.4:0.8:4"},
}


def _warm_up() -> None:
    from hopopt.experiment import ControllerSpec
    from hopopt.params import load
    from hopopt.sim import simulate

    params = load()
    simulate(params, "indoor", ControllerSpec("hfa")(params), sensing="realistic", duration=0.2, progress=False)


@dataclass(frozen=True)
class Timing:
    """Wall time (s) and CPU time (s, user + system of this process and every process it started)."""

    wall: float
    cpu: float


def _tree_cpu() -> float:
    import psutil

    total = 0.0
    me = psutil.Process()
    for proc in [me, *me.children(recursive=True)]:
        try:
            t = proc.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def loop_time(points) -> Timing:
    """Seconds to run the points one after the other with plain `simulate` calls in this process."""
    import json as _json

    from hopopt.analysis.metrics import summarize
    from hopopt.experiment import ControllerSpec
    from hopopt.params import validate
    from hopopt.sim import simulate
    from hopopt.sim.scenario import scenario_from_data
    from hopopt.sim.sensing import SensingPreset

    _warm_up()
    passes = []
    for _ in range(2):  # cold, then warm (the steady state)
        cpu = _tree_cpu()
        start = time.perf_counter()
        for p in points:
            plant = validate(_json.loads(p.plant_params))
            model = validate(_json.loads(p.controller_params))
            scenario = scenario_from_data(_json.loads(p.scenario), p.scenario_name, p.scenario_source)
            result = simulate(plant, scenario, ControllerSpec(p.controller)(model), plant=p.plant,
                              sensing=SensingPreset(**dict(p.sensing)), seed=p.seed, duration=p.duration, progress=False)
            summarize(result.log, plant)
        passes.append(Timing(time.perf_counter() - start, _tree_cpu() - cpu))
    return tuple(passes)


def sweep_time(points, workers: int) -> Timing:
    """Seconds of `run_sweep` on a warmed-up LocalCluster of `workers` processes (configured as `run_sweep` does)."""
    import logging

    from dask.distributed import Client, LocalCluster

    import dask

    from hopopt.sweep.engine import LOCAL_CLUSTER_CONFIG

    with dask.config.set(LOCAL_CLUSTER_CONFIG), LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=logging.ERROR
    ) as cluster, Client(cluster) as client:
        client.run(_warm_up)
        passes = []
        for _ in range(2):  # cold, then warm: a fresh folder each time, so every run is computed again
            with tempfile.TemporaryDirectory() as out:
                cpu = _tree_cpu()
                start = time.perf_counter()
                outcome = run_sweep(points, out, client=client, progress=False)
                passes.append(Timing(time.perf_counter() - start, _tree_cpu() - cpu))
            if outcome.computed != len(points) or outcome.failed:
                raise RuntimeError(f"the benchmark sweep did not complete: {outcome}")
    return tuple(passes)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timings of each configuration; the fastest is kept (default: 3)")
    parser.add_argument("--json", default=None, help="also write the results as JSON to this path")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    machine = machine_block()  # before the runs: the load they start under, the calibration of this machine
    points = spec_from_dict(SPEC).points()
    n = len(points)
    # Interleaved, so that a slow spell of a shared machine does not land on one configuration only.
    load_before = os.getloadavg()
    timings: dict[str, list[Timing]] = {k: [] for k in ("loop", "one", "two", "loop_cold", "one_cold", "two_cold")}
    for _ in range(args.repeats):
        for key, measure in (("loop", lambda: loop_time(points)), ("one", lambda: sweep_time(points, 1)),
                             ("two", lambda: sweep_time(points, 2))):  # fmt: skip
            cold, warm = measure()
            timings[f"{key}_cold"].append(cold)
            timings[key].append(warm)
    loop, one, two = (min(t.wall for t in timings[k]) for k in ("loop", "one", "two"))
    loop_cold, one_cold, two_cold = (min(t.wall for t in timings[k]) for k in ("loop_cold", "one_cold", "two_cold"))
    cpu_loop, cpu_one = (min(t.cpu for t in timings[k]) for k in ("loop", "one"))
    results = {
        "runs": n,
        "simulated_s_per_run": SPEC["duration_s"],
        "loop_s": loop,
        "sweep_1_worker_s": one,
        "sweep_2_workers_s": two,
        "runs_per_min_loop": n / loop * 60,
        "runs_per_min_1": n / one * 60,
        "runs_per_min_2": n / two * 60,
        "scaling_2_over_1": one / two,
        "engine_overhead_fraction": (one - loop) / loop,
        "engine_overhead_ms_per_run": (one - loop) / n * 1e3,
        "engine_overhead_fraction_cpu": (cpu_one - cpu_loop) / cpu_loop,
        "scaling_2_over_1_cold": one_cold / two_cold,
        "engine_overhead_fraction_cold": (one_cold - loop_cold) / loop_cold,
        "cpu_loop_s": cpu_loop,
        "cpu_sweep_1_worker_s": cpu_one,
        "targets": TARGETS,
        "machine": machine,  # was the string "<processor>, <n> cpus": cpu_model and logical_cores now
        "repeats": args.repeats,
        "load_average_1min_before_after": [load_before[0], os.getloadavg()[0]],  # > 0.5: someone else shares the cores
        "timings_s": {k: [{"wall": t.wall, "cpu": t.cpu} for t in v] for k, v in timings.items()},
    }
    print(f"# sweep throughput: {n} runs of {SPEC['duration_s']} s (HFA, SRB, realistic sensing), "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, best of {args.repeats}")
    print(header_line(machine))
    print(f"{'configuration':<22} {'wall s':>8} {'runs/min':>9}")
    print(f"{'simulate loop':<22} {loop:8.2f} {results['runs_per_min_loop']:9.1f}")
    print(f"{'sweep, 1 worker':<22} {one:8.2f} {results['runs_per_min_1']:9.1f}")
    print(f"{'sweep, 2 workers':<22} {two:8.2f} {results['runs_per_min_2']:9.1f}")
    print(f"scaling 2 over 1: {results['scaling_2_over_1']:.2f}x (target >= {TARGETS['scaling_2_over_1']}x); "
          f"engine overhead: {100 * results['engine_overhead_fraction']:+.1f} % "
          f"({results['engine_overhead_ms_per_run']:+.1f} ms per run; target <= {100 * TARGETS['engine_overhead_fraction']:.0f} %); "
          f"in CPU time (every process of the cluster): {100 * results['engine_overhead_fraction_cpu']:+.1f} %")
    print(f"first pass (cold processes): scaling {results['scaling_2_over_1_cold']:.2f}x, "
          f"engine overhead {100 * results['engine_overhead_fraction_cold']:+.1f} %")
    if args.json:
        print(f"wrote {write_json_atomically(args.json, results)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
