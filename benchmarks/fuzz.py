"""Fuzz counts of the HFA controller (issue 11, item 5): the full seeded runs, printed and optionally written as JSON.

* `onboard`: 10^6 vectors through the onboard `hfa_step` by the C harness
  `src/hopopt/codegen/runtime/hfa_fuzz.cpp` (`hopopt.codegen.fuzz`), plus
  10^5 each in the no-assist mode and with one ProxSuite iteration (QP
  failures and fallbacks);
* `python`: 10^5 vectors through `hopopt.hfa.HFAController`, each also
  through the onboard twin in lockstep (fault codes must agree, torques and
  thrusts within 1e-8).

The contract and the input classes are described in `hopopt.codegen.fuzz`.
The tests (tests/test_fuzz_hfa.py) run the same counts; this script is for
the record (counts, timings on this machine). Wall times are the machine's,
not part of the contract. Usage:

    python benchmarks/fuzz.py [--onboard-count 1000000] [--python-count 100000] [--seed 1] [--json results.json] [--no-python]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from hopopt import params as hopopt_params
from hopopt.benchmarking import header_line, machine_block
from hopopt.codegen.fuzz import build_harness, python_fuzz, run_harness
from hopopt.codegen.onboard import OnboardHFA, OnboardHFAController


def _summary(counts: dict) -> str:
    c = counts["classes"]
    classes = ", ".join(f"{name} {v['vectors']} ({v['faults']} faults)" for name, v in c.items())
    extra = ""
    if counts.get("lockstep"):
        lock = counts["lockstep"]
        extra = f"; lockstep {lock['compared']} compared, {lock['mismatches']} mismatches, max |diff| {lock['max_difference']:.2e}"
    return (
        f"{counts['harness']}: {counts['vectors']} vectors, {counts['total_violations']} violations "
        f"{ {k: v for k, v in counts['violations'].items() if v} or ''}in {counts['wall_s']:.1f} s "
        f"(step mean {counts['step_us_mean']:.1f} us){extra}\n  classes: {classes}\n  faults: {counts['fault_codes']}\n"
        f"  phases: {counts['phases']}, touchdowns {counts['touchdowns']}, liftoffs {counts['liftoffs']}"
    )


def run(onboard_count: int, python_count: int, seed: int, with_python: bool = True) -> dict:
    machine = machine_block()  # before the runs: the load they start under, the calibration of this machine
    print(header_line(machine), flush=True)
    params = hopopt_params.load()
    library = OnboardHFAController(params).library_path  # builds into the per-user cache on first use
    with tempfile.TemporaryDirectory(prefix="hfa_fuzz_") as tmp:
        harness = build_harness(library, Path(tmp))
        results = {
            "onboard": run_harness(harness, params, count=onboard_count, seed=seed),
            "onboard_no_assist": run_harness(harness, params, count=max(1, onboard_count // 10), seed=seed + 1, propellers_enabled=False),
            "onboard_max_iter_1": run_harness(harness, params, count=max(1, onboard_count // 10), seed=seed + 2, max_iter=1),
        }
    if with_python:
        results["python"] = python_fuzz(params, count=python_count, seed=seed, onboard=OnboardHFA(library))
    results["meta"] = {"seed": seed, "library": str(library)}
    results["machine"] = machine
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--onboard-count", type=int, default=1_000_000, help="vectors through hfa_step (default 10^6)")
    parser.add_argument("--python-count", type=int, default=100_000, help="vectors through HFAController (default 10^5)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="write the counts here")
    parser.add_argument("--no-python", action="store_true", help="the onboard runs only")
    args = parser.parse_args(argv)
    if args.onboard_count < 1 or args.python_count < 1 or args.seed < 0:
        parser.error("counts must be positive and the seed non-negative")
    results = run(args.onboard_count, args.python_count, args.seed, with_python=not args.no_python)
    for name, counts in results.items():
        if name not in ("meta", "machine"):
            print(f"[{name}] " + _summary(counts))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    violations = sum(counts["total_violations"] for name, counts in results.items() if name not in ("meta", "machine"))
    mismatches = (results.get("python", {}).get("lockstep") or {}).get("mismatches", 0)
    return 0 if violations == 0 and mismatches == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
