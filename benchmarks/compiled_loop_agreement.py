"""Agreement of engine="compiled" with the Python engine over many seeds: identical runs, hops, survival, speed.

For each scenario and seed, the SRB plant with the onboard HFA twin runs the
whole scenario on both engines. Reported per scenario: how many runs were
identical (every event name and time, every reproducible signal bit for bit),
the hop counts and survival of each engine (they must agree where the runs
are not identical: the statistical check of issue 13), and the median
real-time factors. Not a test: nothing is asserted (tests/test_compiled_loop.py
holds the CI checks).

    python benchmarks/compiled_loop_agreement.py [--seeds 24] [--scenario indoor --scenario outdoor] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")

from hopopt.analysis.metrics import hop_touchdowns  # noqa: E402
from hopopt.benchmarking import header_line, machine_block  # noqa: E402
from hopopt.codegen.onboard import OnboardHFAController  # noqa: E402
from hopopt.params import load  # noqa: E402
from hopopt.sim import simulate  # noqa: E402
from hopopt.sim.compiled_loop import numpy_blas  # noqa: E402


def identical(a, b) -> bool:
    """Same events (names, times, modes) and every reproducible signal equal, bit for bit."""
    if [(e.name, e.t, e.mode_from, e.mode_to) for e in a.events] != [(e.name, e.t, e.mode_from, e.mode_to) for e in b.events]:
        return False
    if a.log.names != b.log.names:
        return False
    return all(np.array_equal(a.log[n], b.log[n], equal_nan=np.issubdtype(a.log[n].dtype, np.floating))
               for n in a.log.reproducible_names)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=24, help="seeds 0..N-1 per scenario (default 24)")
    parser.add_argument("--scenario", action="append", default=None, help="scenario (repeatable; default indoor, outdoor, push)")
    parser.add_argument("--duration", type=float, default=None, help="override the scenario duration, s")
    parser.add_argument("--json", default=None, help="also write the results as JSON to this path")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    machine = machine_block()
    params = load()
    results = {}
    for scenario in args.scenario or ["indoor", "outdoor", "push"]:
        rows = []
        for seed in range(args.seeds):
            runs = {e: simulate(params, scenario, OnboardHFAController(params), seed=seed, duration=args.duration, progress=False,
                                engine=e) for e in ("python", "compiled")}  # fmt: skip
            a, b = runs["python"], runs["compiled"]
            rows.append({
                "seed": seed, "identical": identical(a, b),
                "hops": [len(hop_touchdowns(a.log)), len(hop_touchdowns(b.log))], "fell": [a.fell, b.fell],
                "rtf": [a.meta["wall_realtime_factor"], b.meta["wall_realtime_factor"]],
            })  # fmt: skip
        results[scenario] = {
            "seeds": args.seeds,
            "identical": sum(r["identical"] for r in rows),
            "hops_python": sum(r["hops"][0] for r in rows),
            "hops_compiled": sum(r["hops"][1] for r in rows),
            "survived_python": sum(not r["fell"][0] for r in rows),
            "survived_compiled": sum(not r["fell"][1] for r in rows),
            "max_hop_difference": max(abs(r["hops"][0] - r["hops"][1]) for r in rows),
            "rtf_median_python": statistics.median(r["rtf"][0] for r in rows),
            "rtf_median_compiled": statistics.median(r["rtf"][1] for r in rows),
            "runs": rows,
        }
    print(header_line(machine))
    print(f"numpy's BLAS called from the compiled resets: {numpy_blas() is not None}")
    head = f"{'scenario':<9} {'seeds':>5} {'identical':>9} {'hops py/c':>13} {'survived py/c':>14} {'max dhops':>9} {'RTF py':>7} {'RTF c':>7}"
    print(head)
    print("-" * len(head))
    for name, r in results.items():
        print(f"{name:<9} {r['seeds']:>5} {r['identical']:>9} {r['hops_python']:>6}/{r['hops_compiled']:<6} "
              f"{r['survived_python']:>6}/{r['survived_compiled']:<7} {r['max_hop_difference']:>9} "
              f"{r['rtf_median_python']:>7.1f} {r['rtf_median_compiled']:>7.1f}")  # fmt: skip
    if args.json:
        with open(args.json, "w") as stream:
            json.dump({"machine": machine, "numpy_blas": numpy_blas() is not None, "results": results}, stream, indent=2)
            stream.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
