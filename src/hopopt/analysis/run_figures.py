"""Figures of one run in the style of the paper's Figs. exp1-exp3, and the run's output folder.

`plot_run(log, out_dir)` draws, against time: (a) horizontal contact forces
f_x, f_y (plant truth) with the controller's commanded ones dashed; (b) rotor
thrusts t_1..3; (c) leg length l with l0 dashed; (d) roll and pitch with the
stance intervals shaded; (e), (f) horizontal velocity against the command
(black dashed). It writes `run.png` and `run.pdf` into `out_dir`.

`save_run(result, params, out_dir)` writes what a run leaves in its folder:
`log.npz` (the `RunLog`, atomically), `summary.json` (`summarize`) and the
figures.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hopopt.analysis.metrics import summarize
from hopopt.sim.log import RunLog

__all__ = ["plot_run", "save_run", "RunOutputs", "FigurePaths"]


@dataclass(frozen=True)
class FigurePaths:
    png: Path
    pdf: Path


@dataclass(frozen=True)
class RunOutputs:
    """Files of a saved run."""

    log: Path
    summary: Path
    figures: FigurePaths | None
    summary_data: dict


def _stance_spans(t: np.ndarray, stance: np.ndarray) -> list[tuple[float, float]]:
    spans = []
    start = None
    for k in range(len(t)):
        if stance[k] and start is None:
            start = t[k]
        elif not stance[k] and start is not None:
            spans.append((start, t[k]))
            start = None
    if start is not None:
        spans.append((start, t[-1]))
    return spans


def plot_run(log: RunLog, out_dir: str | Path, name: str = "run") -> FigurePaths:
    """Draw the run figure and write `<name>.png` and `<name>.pdf` into out_dir."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = log["t"]
    stance = (log["phase"] > 0.5) if "phase" in log else (log["contact_mode"] != 0)
    spans = _stance_spans(t, stance)
    meta = log.meta

    fig, axes = plt.subplots(6, 1, figsize=(8.0, 11.0), sharex=True, constrained_layout=True)
    ax = axes[0]
    ax.plot(t, log["f_x"], label="$f_x$", lw=1.0)
    ax.plot(t, log["f_y"], label="$f_y$", lw=1.0)
    if "diag_f_c_cmd" in log:
        ax.plot(t, log["diag_f_c_cmd"][:, 0], "--", lw=0.7, color="C0", label="$f_x^{cmd}$")
        ax.plot(t, log["diag_f_c_cmd"][:, 1], "--", lw=0.7, color="C1", label="$f_y^{cmd}$")
    ax.set_ylabel("contact force [N]")
    ax.legend(loc="upper right", ncol=4, fontsize=7)
    ax.set_title("(a) horizontal contact forces", fontsize=9, loc="left")

    ax = axes[1]
    for i in range(3):
        ax.plot(t, log["thrust"][:, i], lw=1.0, label=f"$t_{i + 1}$")
    ax.set_ylabel("thrust [N]")
    ax.legend(loc="upper right", ncol=3, fontsize=7)
    ax.set_title("(b) propeller thrusts", fontsize=9, loc="left")

    ax = axes[2]
    ax.plot(t, log["leg_length"], lw=1.0, label="$l$")
    ax.axhline(meta.get("l0", np.nan), ls="--", color="k", lw=0.8, label="$l_0$")
    ax.set_ylabel("leg length [m]")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title("(c) leg length", fontsize=9, loc="left")

    ax = axes[3]
    for a, b in spans:
        ax.axvspan(a, b, color="tab:blue", alpha=0.12, lw=0)
    ax.plot(t, np.degrees(log["roll"]), lw=1.0, label=r"$\phi$")
    ax.plot(t, np.degrees(log["pitch"]), lw=1.0, label=r"$\theta$")
    ax.set_ylabel("attitude [deg]")
    ax.legend(loc="upper right", ncol=2, fontsize=7)
    ax.set_title("(d) roll and pitch (shaded: stance)", fontsize=9, loc="left")

    for ax, axis, label in ((axes[4], 0, "x"), (axes[5], 1, "y")):
        ax.plot(t, log["v"][:, axis], lw=1.0, label=f"$v_{label}$")
        ax.plot(t, log["cmd_v_xy"][:, axis], "k--", lw=0.9, label=f"$v_{label}^{{des}}$")
        ax.set_ylabel(f"$v_{label}$ [m/s]")
        ax.legend(loc="upper right", ncol=2, fontsize=7)
    axes[4].set_title("(e) forward velocity", fontsize=9, loc="left")
    axes[5].set_title("(f) lateral velocity", fontsize=9, loc="left")
    axes[5].set_xlabel("time [s]")
    title = f"{meta.get('scenario')} / {meta.get('plant')} plant / {meta.get('controller')} / {meta.get('sensing')} sensing"
    if meta.get("timing_mode") == "wallclock":
        title += " / WALL-CLOCK timing (not reproducible)"
    if meta.get("fell"):
        title += f" - FELL at {meta.get('fall_time_s'):.2f} s"
    fig.suptitle(title, fontsize=10)
    png, pdf = out_dir / f"{name}.png", out_dir / f"{name}.pdf"
    fig.savefig(png, dpi=130)
    fig.savefig(pdf)
    plt.close(fig)
    return FigurePaths(png=png, pdf=pdf)


def save_run(result, params, out_dir: str | Path, figures: bool = True) -> RunOutputs:
    """Write `log.npz`, `summary.json` and (optionally) the figures of a `SimResult` into out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log: RunLog = result.log
    log_path = log.save(out_dir / "log.npz")
    summary = summarize(log, params)
    summary_path = out_dir / "summary.json"
    temporary = summary_path.with_suffix(".json.tmp")
    temporary.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(temporary, summary_path)
    figure_paths = plot_run(log, out_dir) if figures else None
    return RunOutputs(log=log_path, summary=summary_path, figures=figure_paths, summary_data=summary)
