"""Benchmark: the C twin of the NMPC real-time iteration (`hopopt.codegen.nmpc_export`) against the Python RTI.

1. Records the solver inputs (x0 warm start, parameter vector p = measured
   state + reference, bounds) of every solve of a closed-loop Python RTI run
   (`NMPCController(mode="rti")`, default settings of `configs/mpc.toml`, the
   late-solve check off) on the indoor scenario, SRB plant.
2. Builds (or loads from the cache) the twin: the solver's own `nlp_jac_fg`
   and Gauss-Newton Hessian generated to C, sqpmethod's step and CasADi's
   PIQP interface in C++ on the casadi wheel's PIQP headers.
3. Replays every record through both, interleaved (alternating which goes
   first), `--rounds` times: max abs error of the commanded first-interval
   inputs (contact force in stance, thrusts) and of the full primal
   solution, objective, status; median and 99th percentile of the wall time
   per solver call (`NMPC.solve`'s CasADi call against `OnboardNMPC.step`)
   and per whole solve (`NMPC.solve` against `OnboardNMPC.solve`: the same
   preparation and plan, different solver call).
With `--compile-nlp` the Python RTI is also timed with `NMPC(...,
compile_nlp=True)` (its NLP functions compiled to C by `hopopt.compiled`),
when that option exists. With `--qrqp-route` the other code-generable route
is measured on the same records: how far the shipped RTI's QP (PIQP, eps
1e-6) is from the exact QP solution (PIQP at 1e-10), and CasADi's
sqpmethod + qrqp (interpreted, and generated to C as a whole for the flight
layout: compiled with gcc -O1 in a temporary folder, a minute or two)
against the shipped RTI. The script reports; it does not assert. Run as

    python benchmarks/nmpc_codegen.py [--duration 9.4] [--rounds 3] [--json out.json] [--save-records rti.npz]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hopopt import params as hopopt_params  # noqa: E402
from hopopt.benchmarking import header_line, machine_block  # noqa: E402
from hopopt.codegen.nmpc_export import OnboardNMPC, compare_rti, compare_rti_solves, record_rti_inputs  # noqa: E402
from hopopt.mpc.nmpc import NMPC, NMPCController  # noqa: E402
from hopopt.mpc.settings import load_settings, with_overrides  # noqa: E402


def _row(label: str, r: dict) -> str:
    return (f"{label:<34} {r['python_median_ms']:>9.3f} {r['python_p99_ms']:>9.3f} {r['c_median_ms']:>9.3f} {r['c_p99_ms']:>9.3f} "
            f"{r['python_median_ms'] / r['c_median_ms']:>7.2f}x")  # fmt: skip


def _stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"max": float(v.max()), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "n_over_1e-6": int(np.sum(v > 1e-6)), "n": int(v.size)}  # fmt: skip


def qrqp_route(params, settings, records) -> dict:
    """Errors (full primal w, first-interval inputs u0) against the shipped RTI, and times, of the other QP routes."""
    import subprocess
    import tempfile

    import casadi as ca

    shipped = NMPC(params, settings, mode="rti")
    tight = NMPC(params, with_overrides(settings, {"nmpc.rti.qp_tolerance": 1e-10}), mode="rti")
    qrqp = NMPC(params, with_overrides(settings, {"nmpc.rti.qpsol": "qrqp"}), mode="rti")
    with tempfile.TemporaryDirectory(prefix="hopopt_qrqp_") as tmp:
        solver = qrqp.layout(0).solver
        generator = ca.CodeGenerator("sqp_qrqp_flight.c")
        generator.add(solver)
        generator.generate(tmp + "/")
        start = time.perf_counter()
        subprocess.run(["gcc", "-O1", "-ffp-contract=off", "-fPIC", "-shared", f"{tmp}/sqp_qrqp_flight.c", "-o",
                        f"{tmp}/sqp_qrqp_flight.so", "-lm"], check=True)  # fmt: skip
        print(f"sqpmethod + qrqp (flight layout) generated to C and compiled in {time.perf_counter() - start:.0f} s")
        generated = ca.external(solver.name(), f"{tmp}/sqp_qrqp_flight.so")
        errors = {k: [] for k in ("tight_w", "tight_u0", "qrqp_w", "qrqp_u0", "qrqp_c_vs_qrqp_w", "qrqp_c_w", "qrqp_c_u0")}
        times = {"shipped": [], "qrqp": [], "qrqp_c": []}
        for i in range(len(records)):
            phase = int(records.phase[i])
            nlp = shipped.layout(phase)
            u0 = nlp.u_index[0][nlp.u_index[0] >= 0]
            args = {"x0": records.x0[i], "p": records.p[i], "lbx": records.lbx[i], "ubx": records.ubx[i], "lbg": nlp.lbg, "ubg": nlp.ubg}
            out = {}
            for key, function in (("shipped", nlp.solver), ("tight", tight.layout(phase).solver), ("qrqp", qrqp.layout(phase).solver),
                                  ("qrqp_c", generated if phase == 0 else None)):  # fmt: skip
                if function is None:
                    continue
                start = time.perf_counter()
                out[key] = np.array(function(**args)["x"]).ravel()
                if key in times and phase == 0:
                    times[key].append((time.perf_counter() - start) * 1e3)
            w = out["shipped"]
            for key in ("tight", "qrqp", "qrqp_c"):
                if key in out:
                    errors[f"{key}_w"].append(np.max(np.abs(out[key] - w)))
                    errors[f"{key}_u0"].append(np.max(np.abs(out[key][u0] - w[u0])))
            if "qrqp_c" in out:
                errors["qrqp_c_vs_qrqp_w"].append(np.max(np.abs(out["qrqp_c"] - out["qrqp"])))
    result = {f"err_{k}": _stats(v) for k, v in errors.items()}
    result.update({f"time_flight_{k}_ms": {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))} for k, v in times.items()})
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="indoor")
    parser.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scenario's)")
    parser.add_argument("--rounds", type=int, default=3, help="timed calls per record and solver (default 3)")
    parser.add_argument("--compile-nlp", action="store_true", help="also time the Python RTI with compile_nlp=True")
    parser.add_argument("--qrqp-route", action="store_true", help="also measure PIQP at 1e-10 and sqpmethod + qrqp (Python and C)")
    parser.add_argument("--json", default=None, help="write the numbers to this JSON file")
    parser.add_argument("--save-records", default=None, help="write the recorded inputs to this npz file")
    args = parser.parse_args(argv)
    machine = machine_block()
    print(f"{header_line(machine)}; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    params = hopopt_params.load()
    settings = with_overrides(load_settings(), {"loop.solve_deadline_ms": math.inf})
    controller = NMPCController(params, settings, mode="rti")
    start = time.perf_counter()
    records = record_rti_inputs(params, args.scenario, duration=args.duration, controller=controller)
    counts = np.bincount(records.phase, minlength=2)
    print(f"recorded {len(records)} RTI solves ({counts[0]} flight, {counts[1]} stance) on {args.scenario}, "
          f"{records.meta['simulated_s']:.2f} s simulated, fell={records.meta['fell']} ({time.perf_counter() - start:.1f} s)")  # fmt: skip
    if args.save_records:
        print(f"wrote {records.save(args.save_records)}")
    start = time.perf_counter()
    twin = OnboardNMPC(nmpc=controller.nmpc)
    print(f"twin library {twin.library} ready in {time.perf_counter() - start:.1f} s")

    results = {}
    results["solver_call"] = compare_rti(records, twin, rounds=args.rounds).summary()
    results["whole_solve"] = compare_rti_solves(records, twin, rounds=args.rounds)
    if args.compile_nlp:
        if "compile_nlp" in inspect.signature(NMPC.__init__).parameters:
            start = time.perf_counter()
            compiled = NMPC(params, settings, mode="rti", compile_nlp=True)
            print(f"Python RTI with compile_nlp=True ready in {time.perf_counter() - start:.1f} s")
            results["solver_call_vs_compile_nlp"] = compare_rti(records, twin, compiled, rounds=args.rounds).summary()
            results["whole_solve_vs_compile_nlp"] = compare_rti_solves(records, twin, compiled, rounds=args.rounds)
        else:
            print("NMPC has no compile_nlp option here: skipped")

    if args.qrqp_route:
        results["qrqp_route"] = qrqp_route(params, settings, records)

    print()
    print(f"{'errors (max abs)':<34} {'u0':>10} {'primal w':>10} {'objective':>10} {'bitwise':>9} {'status':>7}")
    for key in ("solver_call", "solver_call_vs_compile_nlp"):
        if key in results:
            r = results[key]
            print(f"{key:<34} {r['err_u0']:>10.2e} {r['err_w']:>10.2e} {r['err_f']:>10.2e} {r['n_bitwise']:>4}/{r['n']:<4} "
                  f"{'same' if r['statuses_equal'] else 'DIFF':>7}")  # fmt: skip
    for key in ("whole_solve", "whole_solve_vs_compile_nlp"):
        if key in results:
            r = results[key]
            print(f"{key:<34} {r['err_u0']:>10.2e} {r['err_plan']:>10.2e} (plans)  status {'same' if r['statuses_equal'] else 'DIFF'}, "
                  f"objective {'same' if r['objectives_equal'] else 'DIFF'}")  # fmt: skip
    print()
    print(f"{'wall time per call (ms)':<34} {'py med':>9} {'py p99':>9} {'C med':>9} {'C p99':>9} {'speedup':>8}")
    for key, r in results.items():
        if key != "qrqp_route":
            print(_row(key, r))
    if "qrqp_route" in results:
        print("\nother routes against the shipped RTI (max / median / records over 1e-6):")
        for key, r in results["qrqp_route"].items():
            if key.startswith("err_"):
                print(f"  {key[4:]:<20} {r['max']:>10.3g} {r['median']:>10.3g} {r['n_over_1e-6']:>5}/{r['n']}")
            else:
                print(f"  {key:<28} median {r['median']:.3f} ms, p99 {r['p99']:.3f} ms")
    bar = results["solver_call"]
    meets = bar["err_u0"] <= 1e-6 and bar["err_w"] <= 1e-6 and bar["c_median_ms"] <= bar["python_median_ms"]
    print(f"\nissue 14 bar (speed >= Python RTI, equality 1e-6): {'met' if meets else 'NOT met'}")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        out = {"records": len(records), "flight": int(counts[0]), "stance": int(counts[1]), "rounds": args.rounds, **results,
               "machine": machine}  # fmt: skip
        path.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
