"""HFA against the SRB-MPC and NMPC baselines on the paper's four scenarios and both plants, in one report.

    python studies/compare_hfa_mpc.py --out runs/compare             # full: 4 scenarios x 2 plants, seeds 0-4
    python studies/compare_hfa_mpc.py --out /tmp/c --reduced         # CI: short runs, SRB plant, one seed

Each (scenario, plant) pair is one `hopopt compare` run into its own folder
(compare.json, compare.md, overlay figures); `report.md` gathers the tables.
Every number is measured in these runs.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hopopt.analysis.compare import COMPUTE_TABLE_INTRO, compute_table
from hopopt.experiment import compare, parse_seeds
from hopopt.fileio import write_json_atomically, write_text_atomically
from hopopt.params import load

SCENARIOS = ("indoor", "outdoor", "push", "slope")
REDUCED_DURATION_S = 0.6


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/compare_hfa_mpc")
    parser.add_argument("--controllers", default="hfa,mpc,nmpc")
    parser.add_argument("--plants", default="srb,multibody")
    parser.add_argument("--seeds", default="0-4")
    parser.add_argument("--reduced", action="store_true", help=f"{REDUCED_DURATION_S} s runs, SRB plant, seed 0")
    parser.add_argument("--config", default=None)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    plants = ["srb"] if args.reduced else [p.strip() for p in args.plants.split(",") if p.strip()]
    seeds = [0] if args.reduced else parse_seeds(args.seeds)
    duration = REDUCED_DURATION_S if args.reduced else None
    params = load(args.config)
    out = Path(args.out)

    sections = ["# HFA vs SRB-MPC vs NMPC", ""]
    if args.reduced:
        sections += [f"**Reduced run** ({REDUCED_DURATION_S} s, SRB plant, seed 0): a smoke test, not a result.", ""]
    everything = {}
    for plant in plants:
        for scenario in SCENARIOS:
            folder = out / f"{scenario}_{plant}"
            print(f"=== {scenario} on the {plant} plant", flush=True)
            rows = compare(scenario, controllers, params, folder, plant=plant, seeds=seeds, duration=duration,
                           progress=not args.no_progress)  # fmt: skip
            everything[f"{scenario}_{plant}"] = rows
            # compare.md without its title and without the compute table's explanation (once, at the end)
            table = (folder / "compare.md").read_text().split("\n", 1)[1].split("## Compute per tick")[0]
            sections += [f"## {scenario}, {plant} plant", "", table.strip(), "",
                         "Compute per tick, Python beside onboard (same runs; see the end of this report):", "",
                         compute_table(rows, intro=False).strip(), "",
                         f"Figures: `{folder.name}/attitude.png`, `{folder.name}/velocity.png`.", ""]  # fmt: skip
    sections += [COMPUTE_TABLE_INTRO.strip(), ""]
    write_json_atomically(out / "report.json", everything)
    write_text_atomically(out / "report.md", "\n".join(sections))
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
