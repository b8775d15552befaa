"""Benchmark: wall time of the stability analysis (the in-place HFA orbit, and a 12 x 12 map).

    python benchmarks/stability.py [--repeats 3] [--map-size 12] [--json PATH]

Measured: the in-place HFA orbit on the SRB plant (Newton shooting, the
return-map Jacobian by finite differences, Floquet multipliers and the decay
check: `analyse_orbit`), median of `--repeats` runs (`orbit_fd_s`); the same
with the analytic Jacobian (`orbit_analytic_s`); the Jacobian alone at the
fixed point both ways (`jacobian_fd_s`, central differences without the
two-step check, and `jacobian_analytic_s`); a `--map-size` squared phase-margin map of
the flight loop over K_R x K_omega on all local cores (`map_12x12_s`, the
key keeps its name whatever the size, and `map_size` says it). Target: the
analytic Jacobian at least 5x faster than finite differences. The script
reports; it asserts nothing.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

from hopopt.analysis.stability.maps import parameter_map, parse_axis  # noqa: E402
from hopopt.analysis.stability.floquet import analyse_orbit  # noqa: E402
from hopopt.benchmarking import header_line, machine_block  # noqa: E402
from hopopt.experiment import ControllerFactory  # noqa: E402
from hopopt.fileio import write_json_atomically  # noqa: E402
from hopopt.params import load  # noqa: E402


def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--map-size", type=int, default=12)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    params = load()
    factory = ControllerFactory("hfa")
    machine = machine_block()  # before the runs: the load they start under, the calibration of this machine
    print(header_line(machine))

    fd_s, fd_all = _median_time(lambda: analyse_orbit(params, factory, method="fd"), args.repeats)
    try:
        analytic_s, analytic_all = _median_time(lambda: analyse_orbit(params, factory, method="analytic"), args.repeats)
        analytic_note = None
    except ValueError as err:  # the method is not available: say so instead of a number
        analytic_s, analytic_all, analytic_note = None, [], str(err)

    # The Jacobians alone, at the fixed point (one process each; FD without its two-step check).
    from hopopt.analysis.stability.analytic import analytic_jacobian
    from hopopt.analysis.stability.orbit import ReturnMap, find_orbit, jacobian_fd

    return_map = ReturnMap(params, factory)
    x_star = find_orbit(return_map).fixed_point
    jac_fd_s, _ = _median_time(lambda: jacobian_fd(return_map, x_star, check=False), args.repeats)
    jac_an_s, _ = _median_time(lambda: analytic_jacobian(return_map, x_star), args.repeats)

    g = params.hfa
    n = args.map_size
    x = parse_axis(f"hfa.K_R_flight={g.K_R_flight / 30}:{g.K_R_flight * 2}:{n}", params)
    y = parse_axis(f"hfa.K_omega_flight={g.K_omega_flight / 30}:{g.K_omega_flight * 2}:{n}", params)
    start = time.perf_counter()
    parameter_map(params, x, y, quantity="phase_margin", phase="flight")
    map_s = time.perf_counter() - start

    rows = [("in-place HFA orbit, finite differences", fd_s), ("in-place HFA orbit, analytic", analytic_s),
            ("return-map Jacobian alone, central FD (34 hops)", jac_fd_s), ("return-map Jacobian alone, analytic", jac_an_s),
            (f"{n} x {n} flight phase-margin map, {os.cpu_count()} processes", map_s)]  # fmt: skip
    print(f"{'quantity':55} {'wall time (s)':>14}")
    for name, value in rows:
        print(f"{name:55} {'n/a' if value is None else f'{value:14.2f}'}")
    if analytic_note:
        print(f"analytic: {analytic_note}")
    results = {
        "orbit_fd_s": fd_s, "orbit_fd_runs_s": fd_all,
        "orbit_analytic_s": analytic_s, "orbit_analytic_runs_s": analytic_all, "orbit_analytic_note": analytic_note,
        "analytic_speedup": None if analytic_s is None else fd_s / analytic_s,
        "jacobian_fd_s": jac_fd_s, "jacobian_analytic_s": jac_an_s, "jacobian_speedup": jac_fd_s / jac_an_s,
        "map_12x12_s": map_s, "map_size": n, "map_workers": os.cpu_count(),
        "machine": machine,  # was {processor, machine, cores, python}: cpu_model, arch, logical_cores, python now
    }  # fmt: skip
    if args.json:
        write_json_atomically(args.json, results)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
