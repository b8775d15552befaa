"""`hopopt export mjcf|urdf --out FILE`: the robot of a parameter file for MuJoCo, Drake or plain Pinocchio.

`--ground SCENARIO` (MJCF only) adds a floor with the friction, height and
slope of the scenario's patch under its start position.
"""

from __future__ import annotations

import math
import sys

from hopopt.fileio import check_output_file
from hopopt.params import load


def ground_from_scenario(scenario_ref: str, params):
    """The MJCF `Ground` of the scenario's patch under its start position (and a note when it has several)."""
    from hopopt.models.mjcf import Ground
    from hopopt.sim.scenario import load_scenario

    scenario = load_scenario(scenario_ref)
    x, y = scenario.initial.position_xy
    patches = scenario.terrain.patches
    patch = patches[scenario.terrain.patch_index(x, y)]
    ground = Ground(mu=patch.law.mu, spin_radius=params.robot.leg.foot_spin_radius,
                    height=patch.height, slope=patch.slope, slope_azimuth=patch.slope_azimuth, name=patch.name)  # fmt: skip
    note = None
    if len(patches) > 1:
        note = f"note: {scenario.name} has {len(patches)} patches; exported the one under the start, {patch.name!r} (mu {patch.law.mu:g})"
    return ground, note


def _export(args) -> int:
    out = check_output_file(args.out, flag="--out")  # before loading anything
    params = load(args.config)
    if args.format == "mjcf":
        from hopopt.models.mjcf import write_mjcf

        ground = None
        if args.ground is not None:
            ground, note = ground_from_scenario(args.ground, params)
            if note:
                print(note, file=sys.stderr)
        path = write_mjcf(out, params, ground=ground)
        floor = f", floor {ground.name!r} (mu {ground.mu:g}, slope {math.degrees(ground.slope):g} deg)" if ground else ""
        print(f"wrote {path} (MJCF: 2 loop closures as equality/connect, 3 hip motors, 3 rotor site actuators{floor})")
    else:
        if args.ground is not None:
            raise ValueError("--ground is for mjcf only (URDF has no world)")
        from hopopt.models.urdf import write_urdf

        path = write_urdf(out, params)
        print(f"wrote {path} (URDF open tree; loop closures in <hopopt:closed_loop>, read by hopopt.models.urdf.load_urdf)")
    return 0


def add_parser(sub) -> None:
    """Register `hopopt export` on the CLI's sub-parsers."""
    p = sub.add_parser("export", help="write the robot as MJCF (MuJoCo) or URDF",
                       description="Write the robot as MJCF (MuJoCo) or URDF, identical to the Pinocchio model.")
    p.add_argument("format", choices=("mjcf", "urdf"),
                   help="mjcf: MuJoCo XML with the loops closed by equality/connect; urdf: open tree + <hopopt:closed_loop>")
    p.add_argument("--out", required=True, metavar="FILE", help="output file (.xml for MJCF, .urdf) in an existing folder")
    p.add_argument("--config", default=None, metavar="FILE", help="parameter TOML file (default: the packaged pro_omega2.toml)")
    p.add_argument("--ground", default=None, metavar="SCENARIO",
                   help="MJCF: add a floor with the friction and slope of this scenario (name or TOML path)")
    p.set_defaults(func=_export)
