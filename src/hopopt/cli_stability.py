"""`hopopt stability margins|orbit|map`: the linearized stability analysis from the command line.

The CLI fills the analysis's controller factory from `hopopt.experiment`
(`hopopt.analysis` imports no controller package). Every sub-command takes
`--config FILE`, `--out DIR` (figures and JSON) and `--json PATH` (the
machine-readable result, also written to `DIR/<name>.json`).
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

from hopopt.fileio import check_output_dir, check_output_file, write_json_atomically
from hopopt.params import load


def _check_outputs(args) -> None:
    """--out must be (or become) a writable folder in an existing one and --json a file in an existing
    writable folder: checked before any computing (`hopopt.fileio`; also used by `hopopt sweep`)."""
    check_output_dir(args.out, create_parents=False, flag="--out")
    if args.json is not None:
        check_output_file(args.json, flag="--json")


def _check_workers(args) -> None:
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be a positive integer (got {args.workers})")


def _write_json(args, out: Path, name: str, payload) -> list[Path]:
    paths = [write_json_atomically(out / f"{name}.json", payload)]
    if args.json:
        paths.append(write_json_atomically(Path(args.json), payload))
    return paths


# --------------------------------------------------------------------------- #


def _margins(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    _check_outputs(args)
    from hopopt.analysis.stability.margins import all_margins, save_margin_figures
    from hopopt.analysis.stability.vertical import vertical_loop

    params = load(args.config)
    phases = ("flight", "stance") if args.phase == "both" else (args.phase,)
    results = all_margins(params, phases=phases, sensing=args.sensing)
    out = Path(args.out)
    payload = {phase: {axis: m.to_json() for axis, m in by_axis.items()} for phase, by_axis in results.items()}
    vertical = vertical_loop(params)
    payload["stance_vertical"] = vertical.to_json()
    payload["params_source"] = params.source_path
    payload["gain_units"] = {"stance": params.hfa.gain_units_stance, "flight": params.hfa.gain_units_flight}
    print(f"attitude loops (Table I read as: stance {params.hfa.gain_units_stance}, flight {params.hfa.gain_units_flight}; "
          f"{args.sensing} sensing, {params.hfa.rate_hz:g} Hz)")
    print(f"{'phase':7} {'axis':5} {'K_R':>8} {'K_omega':>8} {'I':>7} {'GM dB':>7} {'PM deg':>7} {'f_c Hz':>7} {'f_180 Hz':>8}  stable")
    for phase, by_axis in results.items():
        for axis, m in by_axis.items():
            model = m.model
            print(f"{phase:7} {axis:5} {model.K_R:8.3g} {model.K_omega:8.3g} {model.inertia_kg_m2:7.4f} "
                  f"{m.gain_margin_db:7.2f} {m.phase_margin_deg:7.2f} {m.crossover_hz:7.2f} {m.phase_crossover_hz:8.2f}  "
                  f"{'yes' if m.stable else 'NO'}")
            if m.limit_cycle is not None:
                lc = m.limit_cycle
                print(f"        predicted limit cycle: {lc.frequency_hz:.1f} Hz, moment amplitude {lc.amplitude_nm:.3g} N m "
                      f"against a rotor authority of {lc.saturation_nm:.3g} N m")
    print(f"stance vertical loop: f_n {vertical.natural_frequency_hz:.2f} Hz, damping ratio {vertical.damping_ratio:.3f}, "
          f"predicted stance time {vertical.predicted_stance_time_s * 1e3:.0f} ms")
    figures = save_margin_figures(results, out)
    paths = _write_json(args, out, "margins", payload)
    print("wrote " + ", ".join(str(p) for p in [*figures, *paths]))
    return 0


def _progress_printer(args):
    """One line per Newton / Jacobian step on stderr (the orbit takes seconds to minutes), or None."""
    if args.no_progress:
        return None
    return lambda message: print(message, file=sys.stderr, flush=True)


def _parse_v_des(values) -> tuple[float, float]:
    try:
        vx, vy = (float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"--v-des takes two numbers in m/s (got {values!r})") from None
    if not (math.isfinite(vx) and math.isfinite(vy)):
        raise ValueError(f"--v-des must be finite (got {values!r})")
    return vx, vy


def _orbit(args) -> int:
    # Arguments first: a bad one is reported before anything is imported or computed.
    _check_outputs(args)
    _check_workers(args)
    v_des = _parse_v_des(args.v_des)
    if args.plant != "srb":
        raise ValueError(f"the orbit analysis runs on the SRB plant only (got --plant {args.plant})")
    from hopopt.analysis.stability.hop import HopFailed
    from hopopt.analysis.stability.floquet import analyse_orbit
    from hopopt.analysis.stability.orbit import OrbitNotFound
    from hopopt.experiment import ControllerFactory

    params = load(args.config)
    factory = ControllerFactory(args.controller)
    try:
        analysis = analyse_orbit(params, factory, v_des=v_des, method=args.method, progress=_progress_printer(args),
                                 workers=args.workers or (os.cpu_count() or 1))
    except (OrbitNotFound, HopFailed) as err:  # a result, not a bug: no traceback
        print(f"error: no orbit found for {args.controller} at v_des = ({v_des[0]:g}, {v_des[1]:g}) m/s: {err}", file=sys.stderr)
        return 2
    payload = analysis.to_json()
    payload["params_source"] = params.source_path
    out = Path(args.out)
    print(f"orbit of {args.controller} at v_des = ({v_des[0]:g}, {v_des[1]:g}) m/s: period {payload['period_s']:.4f} s, "
          f"apex {payload['apex_height_m']:.4f} m, Newton residual {payload['newton_residual']:.2e}")
    hops = payload["hops_to_decay_10x"]
    decay = "never decays (spectral radius >= 1)" if hops is None else f"a perturbation decays 10x in {hops:.3g} hops"
    print(f"spectral radius {payload['spectral_radius']:.4f} ({payload['method']} Jacobian); {decay}")
    for vector in payload["eigenvectors"]:
        m = complex(*vector["multiplier"])
        if vector["modulus"] >= 1e-3:  # the rest are the fast modes (rotor lag, joints), printed in the JSON
            print(f"  {m.real:+.4f}{m.imag:+.4f}j  |{vector['modulus']:.4f}|  {vector['label']}")
    check = payload["decay_check"]
    print(f"decay check: {check['hops']} hops along the dominant eigenvector shrink/grow by "
          f"{', '.join(f'{r:.4f}' for r in check['measured'])} per hop against {check['predicted']:.4f} predicted "
          f"(relative error {check['rel_error']:.1e})")
    paths = _write_json(args, out, "orbit", payload)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _map(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    _check_outputs(args)
    _check_workers(args)
    from hopopt.analysis.stability.maps import parameter_map, parse_axis, save_map_figures
    from hopopt.experiment import ControllerFactory

    params = load(args.config)
    x = parse_axis(args.x, params)
    y = None if args.y is None else parse_axis(args.y, params)
    factory = ControllerFactory(args.controller) if args.quantity == "spectral_radius" else None
    result = parameter_map(
        params, x, y, quantity=args.quantity, phase=args.phase, axis=args.axis, sensing=args.sensing,
        controller_factory=factory, controller_name=args.controller, v_des=_parse_v_des(args.v_des),
        workers=args.workers, progress=not args.no_progress,
    )  # fmt: skip
    out = Path(args.out)
    stem = f"map_{args.quantity}"
    paths = save_map_figures(result, out, stem=stem)
    if args.json:
        paths.append(write_json_atomically(Path(args.json), result.to_json()))
    found = sum(s == "ok" for s in result.status.ravel())
    print(f"{args.quantity} over {x.path}" + (f" x {y.path}" if y else "") + f": {found} of {result.values.size} points computed")
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


# --------------------------------------------------------------------------- #


def add_parser(sub) -> None:
    """Add `stability` and its sub-commands to the top-level sub-parser set."""
    from hopopt.experiment import STABILITY_CONTROLLERS

    p = sub.add_parser("stability", help="linearized stability: loop margins, hopping orbit, gain maps")
    s_sub = p.add_subparsers(dest="action", required=True, title="actions", metavar="ACTION")

    def common(q, default_out):
        q.add_argument("--config", default=None, metavar="FILE", help="parameter TOML file (default: the packaged pro_omega2.toml)")
        q.add_argument("--out", default=default_out, metavar="DIR",
                       help=f"output folder, made if missing in an existing folder (default: ./{default_out})")
        q.add_argument("--json", default=None, metavar="PATH", help="also write the result as JSON to this file (its folder must exist)")
        q.add_argument("--no-progress", action="store_true", help="no progress bar")

    m = s_sub.add_parser("margins", help="gain/phase margins of the attitude loops (Bode, Nyquist)")
    m.add_argument("--phase", default="both", choices=("flight", "stance", "both"),
                   help="the attitude loops of this phase (default: both)")
    m.add_argument("--sensing", default="realistic", choices=("ideal", "realistic"),
                   help="the delays of this sensing preset (default: realistic)")
    common(m, "stability")
    m.set_defaults(func=_margins)

    o = s_sub.add_parser("orbit", help="hopping orbit by Newton shooting, Floquet multipliers, decay check")
    o.add_argument("--controller", default="hfa", metavar="NAME",
                   help=f"{', '.join(STABILITY_CONTROLLERS)} or package.module:factory (default: hfa)")
    o.add_argument("--plant", default="srb", help="the orbit runs on the SRB plant (ideal sensing)")
    o.add_argument("--v-des", nargs=2, default=(0.0, 0.0), metavar=("VX", "VY"), help="commanded velocity, m/s, heading frame")
    o.add_argument("--method", default="fd", choices=("fd", "analytic", "both"),
                   help="return-map Jacobian: fd (central differences, any controller; default), "
                        "analytic (the HFA only), both (compares them)")
    o.add_argument("--workers", type=int, default=None, help="local processes for the finite differences (default: all cores)")
    common(o, "stability")
    o.set_defaults(func=_orbit)

    g = s_sub.add_parser("map", help="phase margin or spectral radius over one or two parameters")
    g.add_argument("--x", required=True, metavar="PATH=LO:HI:N", help="e.g. hfa.K_R_flight=1:100:12")
    g.add_argument("--y", default=None, metavar="PATH=LO:HI:N", help="e.g. robot.inertia_diag[0:2]=0.03:0.09:7")
    g.add_argument("--quantity", default="phase_margin", choices=("phase_margin", "spectral_radius"),
                   help="phase_margin of one attitude loop (default; fast) or spectral_radius of the hopping orbit (slow)")
    g.add_argument("--phase", default="flight", choices=("flight", "stance"), help="loop of a phase_margin map")
    g.add_argument("--axis", default="roll", choices=("roll", "pitch"), help="loop of a phase_margin map")
    g.add_argument("--sensing", default="realistic", choices=("ideal", "realistic"),
                   help="the delays of this sensing preset in a phase_margin map (default: realistic)")
    g.add_argument("--controller", default="hfa", metavar="NAME",
                   help=f"orbit of a spectral_radius map: {', '.join(STABILITY_CONTROLLERS)} or package.module:factory")
    g.add_argument("--v-des", nargs=2, default=(0.0, 0.0), metavar=("VX", "VY"),
                   help="commanded velocity of a spectral_radius map's orbit, m/s, heading frame (default: 0 0)")
    g.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    common(g, "stability")
    g.set_defaults(func=_map)

