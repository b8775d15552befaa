"""`hopopt` command-line entry point.

Sub-commands wire the packages together (the CLI and the studies are the only
places that do): `params show|check`, `leg report`, and, as they land,
`run`, `compare`, `codegen`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hopopt.params import ParameterError, load


def _params_show(args) -> int:
    params = load(args.file)
    rows = [("name", "value", "unit", "source", "reason")]
    for name, q in params.rows():
        value = ", ".join(f"{x:g}" for x in q.value) if isinstance(q.value, tuple) else f"{q.value:g}"
        rows.append((name, value, q.unit, q.source, q.reason))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    print(f"# {params.source_path}")
    for i, r in enumerate(rows):
        print("  ".join(r[k].ljust(widths[k]) for k in range(4)) + "  " + r[4])
        if i == 0:
            print("  ".join("-" * w for w in widths) + "  " + "-" * 6)
    lim = params.robot.limits
    print(f"\nderived: m g = {params.robot.weight:.4f} N, T_max = {lim.T_max:.4f} N, "
          f"T_base = {lim.T_base:.4f} N, foot mass = {params.robot.leg.foot_mass:.4f} kg")
    n_paper = sum(q.source == "paper" for _, q in params.rows())
    print(f"{n_paper} values from the paper, {len(params.rows()) - n_paper} assumed")
    return 0


def _params_check(args) -> int:
    try:
        params = load(args.file)
    except (ParameterError, FileNotFoundError) as err:
        print(f"error: {args.file}: {err}", file=sys.stderr)
        return 1
    print(f"ok: {params.source_path}")
    return 0


def _leg_report(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from hopopt.analysis.leg_report import leg_report

    report = leg_report(load(args.config), Path(args.out))
    print(report.table())
    print(f"\nfigure: {report.figure_path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hopopt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p_params = sub.add_parser("params", help="show or check a parameter file")
    p_sub = p_params.add_subparsers(dest="action", required=True)
    show = p_sub.add_parser("show", help="print every parameter with unit and source")
    show.add_argument("file", nargs="?", default=None, help="TOML file (default: the packaged pro_omega2.toml)")
    show.set_defaults(func=_params_show)
    check = p_sub.add_parser("check", help="validate a parameter file (exit 1 on a bad one)")
    check.add_argument("file")
    check.set_defaults(func=_params_check)

    p_leg = sub.add_parser("leg", help="3-RSR leg analysis")
    l_sub = p_leg.add_subparsers(dest="action", required=True)
    report = l_sub.add_parser("report", help="workspace, conditioning, force capacity, reach")
    report.add_argument("--out", default="leg_report", help="output folder (default: ./leg_report)")
    report.add_argument("--config", default=None, help="parameter file (default: packaged)")
    report.set_defaults(func=_leg_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ParameterError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
