"""The paper's four experiments (Sec. IV, Fig. 1) in simulation, with the HFA, side by side with the paper's numbers.

Runs `indoor`, `outdoor`, `push` and `slope` (the slope with and without
propeller assistance) on the SRB and the multibody plants and writes, into
--out, one folder per run (log, summary, parameters, figures) and `report.md`
with each number the paper reports next to the simulated one.

    python studies/paper_experiments.py --out runs/paper            # full
    python studies/paper_experiments.py --out /tmp/p --reduced      # CI: short runs

Every number in the report is measured in that run; nothing is tuned per
scenario (the robot and the controller are the packaged defaults).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hopopt.analysis.metrics import hop_touchdowns
from hopopt.analysis.run_figures import save_run
from hopopt.experiment import RunRequest, params_record, simulate_request
from hopopt.fileio import write_json_atomically, write_text_atomically
from hopopt.params import load
from hopopt.sim import load_scenario

# What the paper reports (Sec. IV and the captions of Figs. exp1-exp3, Fig. 1).
PAPER = {
    "indoor": {"window_s": 9.4, "hops": 17, "peak_compression_mm": 67.3, "roll_range_deg": (-15.8, 3.1),
               "pitch_range_deg": (-3.3, 5.6)},
    "outdoor": {"window_s": 13.0, "hops": 23, "roll_range_deg": (-7.7, 2.2), "pitch_range_deg": (-2.2, 2.8),
                "roll_std_deg": 2.1, "pitch_std_deg": 1.0},
    "push": {"window_s": 9.6, "hops": 17, "attitude_recovery_hops": "1 to 2", "velocity_spike_mps": 1.4,
             "velocity_recovery_hops": "within 3"},
    "slope": {"with_propellers": "upright", "without_propellers": "unstable"},
}  # fmt: skip

REDUCED_DURATION_S = {"indoor": 2.0, "outdoor": 2.0, "push": 5.6, "slope": 2.0}


@dataclass(frozen=True)
class Case:
    scenario: str
    plant: str
    propellers: bool = True

    @property
    def label(self) -> str:
        return f"{self.scenario}_{self.plant}" + ("" if self.propellers else "_no_propellers")


def cases(plants: list[str]) -> list[Case]:
    out = []
    for plant in plants:
        for scenario in ("indoor", "outdoor", "push", "slope"):
            out.append(Case(scenario, plant))
        out.append(Case("slope", plant, propellers=False))
    return out


def push_recovery(log, scenario, params) -> list[dict]:
    """Per push: the attitude and horizontal-velocity excursion and the hops until each is back.

    Attitude is back when, over one whole hop (touchdown to touchdown), |roll|
    and |pitch| stay within the band seen in the second before the push plus
    2 deg; velocity is back when |v - v_des| stays below 0.25 m/s over one whole
    hop. Hops are counted from the first touchdown after the push.
    """
    t, roll, pitch = log["t"], np.degrees(log["roll"]), np.degrees(log["pitch"])
    v_err = np.linalg.norm(log["v"][:, 0:2] - log["cmd_v_xy"], axis=1)
    touchdowns = np.array(hop_touchdowns(log))
    out = []
    for push in scenario.pushes:
        before = (t >= push.start - 1.0) & (t < push.start)
        after = t >= push.start
        if not before.any() or not after.any():
            continue
        band = max(np.abs(roll[before]).max(), np.abs(pitch[before]).max()) + 2.0
        window = (t >= push.start) & (t < push.start + 0.5)
        spike = float(np.max(np.linalg.norm(log["v"][window, 0:2], axis=1)))
        later = touchdowns[touchdowns > push.start]
        att_hops = vel_hops = None
        for k in range(len(later) - 1):
            hop = (t >= later[k]) & (t < later[k + 1])
            if att_hops is None and np.abs(roll[hop]).max() <= band and np.abs(pitch[hop]).max() <= band:
                att_hops = k + 1
            if vel_hops is None and v_err[hop].max() <= 0.25:
                vel_hops = k + 1
        out.append({
            "push_time_s": push.start,
            "point": push.point,
            "peak_tilt_deg": float(max(np.abs(roll[after]).max(), np.abs(pitch[after]).max())),
            "attitude_band_deg": float(band),
            "attitude_recovery_hops": att_hops,
            "horizontal_speed_peak_mps": spike,
            "velocity_recovery_hops": vel_hops,
        })  # fmt: skip
    return out


def _range(r) -> str:
    return "n/a" if r is None else f"[{r[0]:+.1f}, {r[1]:+.1f}]"


def _num(x, fmt=".1f") -> str:
    return "n/a" if x is None else format(x, fmt)


def _hops(n) -> str:
    return "not back within the run" if n is None else f"back after {n} hop{'s' if n != 1 else ''}"


def _hops_per_window(summary, window_s) -> str:
    if not summary["duration_s"]:
        return "n/a"
    return f"{summary['hops']} in {summary['duration_s']:.1f} s ({summary['hops'] * window_s / summary['duration_s']:.1f} per {window_s} s)"


def report_markdown(results: dict[str, dict], reduced: bool) -> str:
    lines = ["# Paper experiments in simulation (HFA)", ""]
    if reduced:
        lines += ["**Reduced run** (short durations, for CI): the numbers are not comparable with the paper's windows.", ""]
    lines += ["Paper numbers from Sec. IV; simulated numbers measured on the true plant state of each run.", ""]
    for scenario in ("indoor", "outdoor", "push"):
        paper = PAPER[scenario]
        lines += [f"## {scenario}", "", "| quantity | paper | " + " | ".join(
            label for label in results if results[label]["case"]["scenario"] == scenario) + " |"]
        labels = [label for label in results if results[label]["case"]["scenario"] == scenario]
        lines.append("|---|---|" + "---|" * len(labels))
        rows = [
            ("fell", "no", lambda s: f"{'yes at ' + format(s['fall_time_s'], '.2f') + ' s' if s['fell'] else 'no'}"),
            ("hops per window", f"{paper['hops']} in {paper['window_s']} s", lambda s: _hops_per_window(s, paper["window_s"])),
            ("roll range (deg)", _range(paper.get("roll_range_deg")), lambda s: _range(s["roll_range_deg"])),
            ("pitch range (deg)", _range(paper.get("pitch_range_deg")), lambda s: _range(s["pitch_range_deg"])),
            ("roll std (deg)", _num(paper.get("roll_std_deg")), lambda s: _num(s["roll_std_deg"])),
            ("pitch std (deg)", _num(paper.get("pitch_std_deg")), lambda s: _num(s["pitch_std_deg"])),
            ("peak compression (mm)", _num(paper.get("peak_compression_mm")), lambda s: _num(s["peak_compression_mm"])),
            ("apex height mean (m)", "0.664 (h_des)", lambda s: _num(s["apex_height_mean_m"], ".3f")),
            ("velocity RMSE x, y (m/s)", "n/a", lambda s: f"{_num(s['vel_rmse_mps']['x'], '.2f')}, {_num(s['vel_rmse_mps']['y'], '.2f')}"),
        ]
        for name, paper_value, fn in rows:
            lines.append(f"| {name} | {paper_value} | " + " | ".join(fn(results[l]["summary"]) for l in labels) + " |")
        if scenario == "push":
            for label in labels:
                for i, rec in enumerate(results[label]["push_recovery"]):
                    lines.append(
                        f"| push {i + 1} at {rec['push_time_s']} s ({rec['point']}), {label} | "
                        f"attitude back in {paper['attitude_recovery_hops']} hops; v spike {paper['velocity_spike_mps']} m/s, "
                        f"back {paper['velocity_recovery_hops']} hops | peak tilt {rec['peak_tilt_deg']:.1f} deg, attitude "
                        f"{_hops(rec['attitude_recovery_hops'])}; speed peak {rec['horizontal_speed_peak_mps']:.2f} m/s, "
                        f"velocity {_hops(rec['velocity_recovery_hops'])} |"
                    )
        lines.append("")
    lines += ["## slope (30 deg grass, Fig. 1)", "", "| run | paper | simulated |", "|---|---|---|"]
    for label, r in results.items():
        if r["case"]["scenario"] != "slope":
            continue
        s = r["summary"]
        paper = PAPER["slope"]["with_propellers" if r["case"]["propellers"] else "without_propellers"]
        sim = f"fell at {s['fall_time_s']:.2f} s ({s.get('fall_reason')})" if s["fell"] else f"upright for {s['duration_s']:.1f} s, {s['hops']} hops"
        lines.append(f"| {label} | {paper} | {sim} |")
    lines += ["", "Figures: one folder per run beside this report (`run.png`, `run.pdf`).", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/paper_experiments", help="output folder")
    parser.add_argument("--plants", default="srb,multibody", help="comma-separated plants (srb, multibody)")
    parser.add_argument("--reduced", action="store_true", help="short runs (CI)")
    parser.add_argument("--config", default=None, help="parameter file (default: packaged)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    plants = [p.strip() for p in args.plants.split(",") if p.strip()]
    for p in plants:
        if p not in ("srb", "multibody"):
            parser.error(f"unknown plant {p!r}")
    params = load(args.config)
    out = Path(args.out)
    results = {}
    for case in cases(plants):
        duration = REDUCED_DURATION_S[case.scenario] if args.reduced else None
        if args.reduced and case.plant == "multibody":
            duration = min(duration, 1.0)
        request = RunRequest(case.scenario, "hfa", case.plant, duration=duration, propellers_enabled=case.propellers)
        print(f"== {case.label}", flush=True)
        result = simulate_request(request, params, progress=not args.no_progress)
        outputs = save_run(result, params, out / case.label)
        scenario = load_scenario(case.scenario)
        results[case.label] = {
            "case": {"scenario": case.scenario, "plant": case.plant, "propellers": case.propellers},
            "summary": outputs.summary_data,
            "push_recovery": push_recovery(result.log, scenario, params),
        }
    write_json_atomically(out / "params.json", params_record(params))
    write_json_atomically(out / "report.json", results)
    write_text_atomically(out / "report.md", report_markdown(results, args.reduced))
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
