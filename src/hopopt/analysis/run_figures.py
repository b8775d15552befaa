"""Figures of one run in the style of the paper's Figs. exp1-exp3, and the run's output folder.

`plot_run(log, out_dir)` draws, against time, in panels sharing the time axis:

(a) the vertical contact force f_z (plant truth) beside the controller's
    desired f_z,des (the HFA's push-impedance law, `diag_f_cz_des`) and its
    commanded f_z,cmd (after the torque-limit scaling, `diag_f_cz_cmd`; for
    the MPCs the vertical component of `diag_f_c_cmd`), the paper's key signal;
(b) horizontal contact forces f_x, f_y with the commanded ones dashed;
(c) the rotor thrust commands (controller output, before the actuator's
    clip) and (d) the rotor thrusts of the plant (after the clip to
    [0, t_max] and the rotor lag), each rotor as its min-max band per pixel
    column with its column mean as a thin line, with t_max and T_base/3 drawn;
(e) leg length l with l0 dashed; (f) roll and pitch; (g), (h) horizontal
    velocity against the command (black dashed).

Every panel shades the stance intervals (plant truth: the foot in contact)
and marks the pushes and faults of the log's metadata (`meta["pushes"]`,
`meta["faults"]`: dicts with `t_start_s`, `t_end_s` (None: instantaneous or
to the end) and `detail`; faults also `kind`) and a fall (`meta["fell"]`,
`meta["fall_time_s"]`); the details are listed under the panels, the seed is
in the title, legends sit outside the data to the right. Signals a log does
not have (the MPCs log no f_z,des) are left out.

Lines with more points than the panel has pixel columns are drawn from
`decimate_minmax` (per pixel column the first, last, lowest and highest
point, in time order: the drawn line covers exactly the original's vertical
extent in every column) and bands from `pixel_envelope` (per column min, max
and mean). The pixel columns are the PNG's; the PDF draws the same data.

`save_run(result, params, out_dir)` writes what a run leaves in its folder:
`log.npz` (the `RunLog`, atomically), the figures and `summary.json`
(`summarize` plus a "definitions" block; last, so that its whole-run wall
time includes the figures).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hopopt.analysis.metrics import definitions_for, summarize
from hopopt.fileio import mkstemp_public, write_json_atomically
from hopopt.sim.log import RunLog

__all__ = [
    "plot_run", "draw_run", "save_run", "RunOutputs", "FigurePaths", "Envelope", "pixel_envelope", "decimate_minmax",
    "run_marks", "Mark", "SLOW_FIGURES_S", "announce_if_slow", "pixel_columns",
]  # fmt: skip

SLOW_FIGURES_S = 2.0  # s: rendering longer than this says so on stderr
PNG_DPI = 130
FIG_WIDTH_IN = 10.0
AXES_LEFT, AXES_RIGHT = 0.085, 0.80  # figure fractions; the legends use the right margin
STANCE_COLOR = "0.82"
PUSH_COLOR = "tab:orange"
FAULT_COLOR = "tab:red"


@dataclass(frozen=True)
class FigurePaths:
    png: Path
    pdf: Path | None


@dataclass(frozen=True)
class RunOutputs:
    """Files of a saved run."""

    log: Path
    summary: Path
    figures: FigurePaths | None
    summary_data: dict


# --- pixel-column reduction (every line and band of every panel goes through these) ---


@dataclass(frozen=True)
class Envelope:
    """Per pixel column: centre x, lowest, highest and mean finite y (NaN for a column without finite points).

    x, lo, hi, mean: (n_columns,); count: (n_columns,) finite points per column;
    samples: (n_columns,) points per column, NaN ones included.
    """

    x: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    mean: np.ndarray
    count: np.ndarray
    samples: np.ndarray

    def sampled(self) -> "Envelope":
        """Only the columns that hold a point (finite or NaN): with fewer points than columns, the empty columns
        in between are left out (a line joins its points) while a NaN point still leaves a gap."""
        keep = self.samples > 0
        return Envelope(self.x[keep], self.lo[keep], self.hi[keep], self.mean[keep], self.count[keep], self.samples[keep])


def _column_index(x, y, n_columns, x_range) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Checked x, y and the pixel column of every point (columns of equal width over x_range)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or y.shape != x.shape:
        raise ValueError(f"x and y must be 1-D arrays of the same length (got shapes {x.shape} and {y.shape})")
    if isinstance(n_columns, bool) or not isinstance(n_columns, (int, np.integer)) or n_columns < 1:
        raise ValueError(f"n_columns must be a positive integer (got {n_columns!r})")
    if not np.all(np.isfinite(x)):
        raise ValueError("x must be finite")
    if x.size > 1 and np.any(np.diff(x) < 0):
        raise ValueError("x must be non-decreasing (time order)")
    if x_range is None:
        x0, x1 = (float(x[0]), float(x[-1])) if x.size else (0.0, 1.0)
    else:
        try:
            x0, x1 = (float(v) for v in x_range)
        except (TypeError, ValueError):
            raise ValueError(f"x_range must be (x_min, x_max) (got {x_range!r})") from None
    if not (np.isfinite(x0) and np.isfinite(x1)):
        raise ValueError(f"x_range must be finite (got {(x0, x1)})")
    if x1 <= x0:
        if x_range is not None:
            raise ValueError(f"x_range must have x_max > x_min (got {(x0, x1)})")
        x1 = x0 + 1.0  # a single instant: one column holds every point
    column = np.floor((x - x0) / (x1 - x0) * n_columns).astype(np.int64)
    np.clip(column, 0, int(n_columns) - 1, out=column)  # x_max itself and points outside go to the edge columns
    return x, y, column, x0, x1


def _column_extremes(y, column, finite, n_columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest finite y of each column (+inf / -inf in a column without one)."""
    lo = np.full(n_columns, np.inf)
    hi = np.full(n_columns, -np.inf)
    np.minimum.at(lo, column[finite], y[finite])
    np.maximum.at(hi, column[finite], y[finite])
    return lo, hi


def pixel_envelope(x, y, n_columns: int, x_range=None) -> Envelope:
    """Min, max and mean of the finite y in each of `n_columns` equal columns over x_range (default: x's span).

    x: (n,) finite, non-decreasing (time); y: (n,), NaN allowed (ignored).
    Points outside x_range fall in the edge columns.
    """
    x, y, column, x0, x1 = _column_index(x, y, n_columns, x_range)
    n_columns = int(n_columns)
    finite = np.isfinite(y)
    count = np.bincount(column[finite], minlength=n_columns)
    total = np.bincount(column[finite], weights=y[finite], minlength=n_columns)
    lo, hi = _column_extremes(y, column, finite, n_columns)
    empty = count == 0
    lo[empty] = hi[empty] = np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(empty, np.nan, total / np.maximum(count, 1))
    width = (x1 - x0) / n_columns
    centres = x0 + (np.arange(n_columns) + 0.5) * width
    samples = np.bincount(column, minlength=n_columns)
    return Envelope(x=centres, lo=lo, hi=hi, mean=mean, count=count, samples=samples)


def _first_per_group(index: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The first of `index` (ascending) in each group (group[index] non-decreasing)."""
    if index.size == 0:
        return index
    keep = np.ones(index.size, dtype=bool)
    keep[1:] = group[index[1:]] != group[index[:-1]]
    return index[keep]


def _last_per_group(index: np.ndarray, group: np.ndarray) -> np.ndarray:
    if index.size == 0:
        return index
    keep = np.ones(index.size, dtype=bool)
    keep[:-1] = group[index[1:]] != group[index[:-1]]
    return index[keep]


def decimate_minmax(x, y, n_columns: int, x_range=None) -> tuple[np.ndarray, np.ndarray]:
    """The points of (x, y) a line needs at `n_columns` pixel columns: per column the first, last, lowest and highest
    finite point and the first NaN (a gap stays a gap), in the original order.

    A subset of the original points, so every column keeps its min and max and
    the segments between columns are the original's. Returns (x, y) unchanged
    (as float arrays) when there are no more than 4 points per column on average.
    """
    x, y, column, _, _ = _column_index(x, y, n_columns, x_range)
    if x.size <= 4 * int(n_columns):
        return x, y
    finite = np.isfinite(y)
    finite_index = np.flatnonzero(finite)
    picks = [_first_per_group(finite_index, column), _last_per_group(finite_index, column)]
    if finite_index.size:
        lo, hi = _column_extremes(y, column, finite, int(n_columns))
        picks.append(_first_per_group(finite_index[y[finite_index] == lo[column[finite_index]]], column))
        picks.append(_first_per_group(finite_index[y[finite_index] == hi[column[finite_index]]], column))
    picks.append(_first_per_group(np.flatnonzero(~finite), column))
    keep = np.unique(np.concatenate(picks))
    return x[keep], y[keep]


# --- marks: stance, pushes, faults, the fall ---


@dataclass(frozen=True)
class Mark:
    """A marked interval of a run: kind ("push", "fault", "fall"), start and end (s; end None: an instant), label."""

    kind: str
    t_start: float
    t_end: float | None
    label: str


def _number(entry: dict, key: str, where: str, optional: bool = False) -> float | None:
    value = entry.get(key)
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{where}: {key} must be a finite number of seconds (got {value!r})")
    return float(value)


def run_marks(meta: dict) -> list[Mark]:
    """The pushes, faults and fall of a run's metadata as `Mark`s (ValueError naming a malformed entry)."""
    marks = []
    for kind in ("pushes", "faults"):
        entries = meta.get(kind) or []
        if not isinstance(entries, (list, tuple)):
            raise ValueError(f"meta[{kind!r}] must be a list of dicts (got {type(entries).__name__})")
        for i, entry in enumerate(entries):
            where = f"meta[{kind!r}][{i}]"
            if not isinstance(entry, dict):
                raise ValueError(f"{where} must be a dict with t_start_s, t_end_s and detail (got {entry!r})")
            t0 = _number(entry, "t_start_s", where)
            t1 = _number(entry, "t_end_s", where, optional=True)
            if t1 is not None and t1 < t0:
                raise ValueError(f"{where}: t_end_s {t1} is before t_start_s {t0}")
            detail = str(entry.get("detail", ""))
            if kind == "faults":
                detail = f"{entry.get('kind', 'fault')}: {detail}" if detail else str(entry.get("kind", "fault"))
            marks.append(Mark("push" if kind == "pushes" else "fault", t0, t1, detail))
    if meta.get("fell"):
        t_fall = meta.get("fall_time_s")
        if t_fall is not None:
            t_fall = _number(meta, "fall_time_s", "meta")
            marks.append(Mark("fall", t_fall, None, str(meta.get("fall_reason") or "fall")))
    return marks


def _stance_spans(t: np.ndarray, stance: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) times of the runs of True in `stance` (a span ends at the first tick out of it)."""
    stance = np.asarray(stance, dtype=bool)
    if stance.size == 0:
        return []
    change = np.flatnonzero(np.diff(stance.astype(np.int8)))
    starts = list(change[stance[change + 1]] + 1)
    ends = list(change[~stance[change + 1]] + 1)
    if stance[0]:
        starts.insert(0, 0)
    if stance[-1]:
        ends.append(len(t) - 1)
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends)]


def _shade(ax, spans, color, alpha, zorder=0.5, **kwargs):
    """Shade x-intervals over the full axis height, as one collection."""
    from matplotlib.collections import PolyCollection

    if not spans:
        return None
    verts = [[(a, 0.0), (b, 0.0), (b, 1.0), (a, 1.0)] for a, b in spans]
    collection = PolyCollection(verts, transform=ax.get_xaxis_transform(), facecolors=color, alpha=alpha,
                                edgecolors="none", zorder=zorder, **kwargs)  # fmt: skip
    ax.add_collection(collection, autolim=False)
    return collection


def _mark_name(marks: list[Mark], i: int) -> str:
    """"P2" for the second push, "F1" for the first fault, "fall" for the fall."""
    mark = marks[i]
    if mark.kind == "fall":
        return "fall"
    return ("P" if mark.kind == "push" else "F") + str(sum(m.kind == mark.kind for m in marks[: i + 1]))


def _draw_marks(ax, marks: list[Mark], t_end: float, top: bool = False) -> None:
    """Pushes and faults as spans (an instant as a line), the fall as a thick black line, on one panel."""
    minimum = 0.004 * max(t_end, 1e-9)  # a span narrower than this is widened to stay visible
    for i, mark in enumerate(marks):
        if mark.kind == "fall":
            ax.axvline(mark.t_start, color="k", lw=1.6, zorder=4, gid="fall")
            if top:
                ax.text(mark.t_start, 1.02, "fall", transform=ax.get_xaxis_transform(), fontsize=7, ha="center",
                        va="bottom", fontweight="bold")  # fmt: skip
            continue
        color = PUSH_COLOR if mark.kind == "push" else FAULT_COLOR
        t1 = t_end if (mark.t_end is None and mark.kind == "fault") else mark.t_end
        if t1 is None:
            ax.axvline(mark.t_start, color=color, lw=1.2, ls="--", zorder=3, gid=mark.kind)
        else:
            _shade(ax, [(mark.t_start, max(t1, mark.t_start + minimum))], color, 0.28 if mark.kind == "push" else 0.14,
                   zorder=0.6, hatch=None if mark.kind == "push" else "//", gid=mark.kind)  # fmt: skip
        if top:
            ax.text(mark.t_start, 1.02, _mark_name(marks, i),
                    transform=ax.get_xaxis_transform(), fontsize=7, color=color, ha="center", va="bottom")  # fmt: skip


# --- drawing helpers ---


def _line(ax, t, y, n_columns, x_range, **kwargs):
    td, yd = decimate_minmax(t, y, n_columns, x_range)
    return ax.plot(td, yd, **kwargs)


def _band(ax, t, y, n_columns, x_range, color, label, lw=0.7):
    """Min-max band per pixel column (light) with the column mean as a thin line: readable when y oscillates."""
    env = pixel_envelope(t, y, n_columns, x_range).sampled()
    ax.fill_between(env.x, env.lo, env.hi, step="mid", color=color, alpha=0.25, lw=0, gid=f"band:{label}")
    ax.plot(env.x, env.mean, color=color, lw=lw, label=label)


def _title(ax, text: str, pad: float = 4.0) -> None:
    # An explicit y: matplotlib then skips placing the title above the tick labels (a tight-bbox pass per panel).
    ax.set_title(text, fontsize=9, loc="left", y=1.0, pad=pad)


def _legend(ax, handles=None, labels=None, ncol=1):
    kwargs = {} if handles is None else {"handles": handles, "labels": labels}
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=7, frameon=False,
              ncol=ncol, handlelength=1.8, **kwargs)  # fmt: skip


@contextmanager
def announce_if_slow(what: str, after_s: float = SLOW_FIGURES_S, stream=None):
    """Print one line "rendering figures ... (what)" to stderr if the block is still running after `after_s`."""
    if isinstance(after_s, bool) or not isinstance(after_s, (int, float)) or not after_s >= 0:
        raise ValueError(f"after_s must be a non-negative number of seconds (got {after_s!r})")
    stream = sys.stderr if stream is None else stream

    def say():
        print(f"rendering figures ... ({what})", file=stream, flush=True)

    timer = threading.Timer(after_s, say)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def _limits(params, meta: dict) -> dict:
    out = {"l0": meta.get("l0")}
    if params is not None:
        lim = params.robot.limits
        out.update({"l0": params.robot.l0, "t_max": lim.t_max, "T_base": lim.T_base})
    return out


def _vertical_force_signals(log: RunLog) -> list[tuple[str, np.ndarray, dict]]:
    out = [("f_z (plant)", log["f_z"], {"color": "C0", "lw": 1.0})]
    if "diag_f_cz_des" in log:
        out.append(("f_z,des (controller)", log["diag_f_cz_des"], {"color": "k", "lw": 0.9, "ls": "--"}))
    if "diag_f_cz_cmd" in log:
        out.append(("f_z,cmd (after torque scaling)", log["diag_f_cz_cmd"], {"color": "C3", "lw": 0.9, "ls": ":"}))
    elif "diag_f_c_cmd" in log:
        out.append(("f_z,cmd (controller)", log["diag_f_c_cmd"][:, 2], {"color": "C3", "lw": 0.9, "ls": ":"}))
    return out


def _check_log(log) -> None:
    if not isinstance(log, RunLog):
        raise ValueError(f"log must be a RunLog (got {type(log).__name__})")
    if len(log) == 0:
        raise ValueError("the log has no ticks: nothing to draw")


def plot_run(log: RunLog, out_dir: str | Path, name: str = "run", params=None, pdf: bool = True) -> FigurePaths:
    """Draw the run figure and write `<name>.png` (and `<name>.pdf` unless pdf=False) into out_dir.

    params: the run's `Params`, for l0, t_max and T_base (without: l0 from the
    log's metadata, no thrust-limit lines).
    """
    _check_log(log)
    if not isinstance(name, str) or not name or "/" in name or os.sep in name:
        raise ValueError(f"name must be a file name without a folder (got {name!r})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png_path, pdf_path = out_dir / f"{name}.png", (out_dir / f"{name}.pdf" if pdf else None)
    what = ", ".join(p.name for p in (png_path, pdf_path) if p is not None) + f" into {out_dir}"
    with announce_if_slow(what):
        figure = draw_run(log, params)
        _save(figure, png_path, dpi=PNG_DPI)
        if pdf_path is not None:
            _save(figure, pdf_path)
    return FigurePaths(png=png_path, pdf=pdf_path)


def _save(figure, path: Path, dpi=None) -> None:
    """Write through a temporary file beside it, then rename (a reader never sees half a figure)."""
    descriptor, temporary = mkstemp_public(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(descriptor)
    try:
        figure.savefig(temporary, dpi=dpi, format=path.suffix[1:])
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def _new_figure(height_in: float, bottom: float, top: float, n_rows: int, hspace: float = 0.42):
    from matplotlib.figure import Figure

    figure = Figure(figsize=(FIG_WIDTH_IN, height_in))
    axes = figure.subplots(n_rows, 1, sharex=True, squeeze=False)[:, 0]
    figure.subplots_adjust(left=AXES_LEFT, right=AXES_RIGHT, bottom=bottom, top=top, hspace=hspace)
    return figure, axes, pixel_columns(FIG_WIDTH_IN, AXES_LEFT, AXES_RIGHT)


def pixel_columns(width_in: float, left: float, right: float) -> int:
    """Pixel columns of a panel from left to right (figure fractions) in a figure width_in inches wide, in the PNG."""
    return max(int(round(width_in * (right - left) * PNG_DPI)), 1)


def draw_run(log: RunLog, params=None):
    """The run figure (a `matplotlib.figure.Figure`, not saved; see the module docstring); `plot_run` writes it."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    _check_log(log)
    t = np.asarray(log["t"], dtype=float)
    meta = log.meta
    t0, t1 = float(t[0]), float(t[-1])
    if t1 <= t0:
        t1 = t0 + 1.0 / float(meta.get("controller_rate_hz", 500.0))
    x_range = (t0, t1)
    limits = _limits(params, meta)
    marks = run_marks(meta)
    stance = log["contact_mode"] != 0
    spans = _stance_spans(t, stance)
    footnotes = [_mark_name(marks, i) + f": {m.t_start:.2f}" + ("" if m.t_end is None else f"-{m.t_end:.2f}")
                 + f" s, {m.label}" for i, m in enumerate(marks)]  # fmt: skip
    notes_lines = (len(footnotes) + 1) // 2
    n_rows = 8
    notes_in = 0.13 * notes_lines + (0.08 if notes_lines else 0.0)  # the list of marks, under the key
    height = 15.0 + notes_in
    bottom = (0.85 + notes_in) / height
    figure, axes, n_columns = _new_figure(height, bottom=bottom, top=1.0 - 0.75 / height, n_rows=n_rows)

    def line(ax, y, **kwargs):
        return _line(ax, t, y, n_columns, x_range, **kwargs)

    # (a) vertical contact force: plant truth beside the controller's desired and commanded f_z.
    ax = axes[0]
    for label, y, style in _vertical_force_signals(log):
        line(ax, y, label=label, **style)
    ax.set_ylabel("f_z [N]")
    _title(ax, "(a) vertical contact force", pad=13)  # above the push/fault labels
    _legend(ax)

    # (b) horizontal contact forces.
    ax = axes[1]
    line(ax, log["f_x"], label="f_x", lw=1.0, color="C0")
    line(ax, log["f_y"], label="f_y", lw=1.0, color="C1")
    if "diag_f_c_cmd" in log:
        line(ax, log["diag_f_c_cmd"][:, 0], ls="--", lw=0.7, color="C0", label="f_x,cmd")
        line(ax, log["diag_f_c_cmd"][:, 1], ls="--", lw=0.7, color="C1", label="f_y,cmd")
    ax.set_ylabel("f_x, f_y [N]")
    _title(ax, "(b) horizontal contact forces")
    _legend(ax)

    # (c), (d) thrusts: commanded by the controller, and the plant's (clipped, lagged), as bands + mean lines.
    for ax, key, title in (
        (axes[2], "thrust_cmd", "(c) rotor thrust commands (controller output, before the actuator clip)"),
        (axes[3], "thrust", "(d) rotor thrusts (plant: clipped to [0, t_max], total to T_max, lagged)"),
    ):
        thrust = log[key]
        for i in range(3):
            _band(ax, t, thrust[:, i], n_columns, x_range, color=f"C{i}",
                  label=f"t_{i + 1}" + (",cmd" if key == "thrust_cmd" else ""))  # fmt: skip
        if limits.get("t_max") is not None:
            ax.axhline(limits["t_max"], color="tab:red", ls="--", lw=0.8, label="t_max", gid="t_max")
        if limits.get("T_base") is not None:
            ax.axhline(limits["T_base"] / 3.0, color="0.3", ls="-.", lw=0.8, label="T_base/3", gid="T_base/3")
        ax.set_ylabel("thrust [N]")
        _title(ax, title)
        handles, labels = ax.get_legend_handles_labels()
        handles.append(Patch(facecolor="0.5", alpha=0.25))
        labels.append("min-max per\npixel column")
        _legend(ax, handles, labels)

    # (e) leg length.
    ax = axes[4]
    line(ax, log["leg_length"], lw=1.0, label="l", color="C0")
    if limits.get("l0") is not None:
        ax.axhline(limits["l0"], ls="--", color="k", lw=0.8, label="l0")
    ax.set_ylabel("l [m]")
    _title(ax, "(e) leg length")
    _legend(ax)

    # (f) attitude.
    ax = axes[5]
    line(ax, np.degrees(log["roll"]), lw=1.0, label="roll φ", color="C0")
    line(ax, np.degrees(log["pitch"]), lw=1.0, label="pitch θ", color="C1")
    ax.set_ylabel("attitude [deg]")
    _title(ax, "(f) roll and pitch")
    _legend(ax)

    for ax, axis, label, title in ((axes[6], 0, "x", "(g) forward velocity"), (axes[7], 1, "y", "(h) lateral velocity")):
        line(ax, log["v"][:, axis], lw=1.0, label=f"v_{label}", color="C0")
        line(ax, log["cmd_v_xy"][:, axis], ls="--", color="k", lw=0.9, label=f"v_{label},des")
        ax.set_ylabel(f"v_{label} [m/s]")
        _title(ax, title)
        _legend(ax)
    axes[-1].set_xlabel("time [s]")

    for k, ax in enumerate(axes):
        _shade(ax, spans, STANCE_COLOR, 0.6, zorder=0.4, gid="stance")
        _draw_marks(ax, marks, t1, top=k == 0)
        ax.set_xlim(t0, t1)
        ax.grid(alpha=0.25, lw=0.5)
        ax.tick_params(labelsize=7)

    # What the shading and the marks mean, and every push and fault, under the panels.
    key_handles = [Patch(facecolor=STANCE_COLOR, alpha=0.6, label="stance (plant: foot in contact)")]
    if any(m.kind == "push" for m in marks):
        key_handles.append(Patch(facecolor=PUSH_COLOR, alpha=0.28, label="push P#"))
    if any(m.kind == "fault" for m in marks):
        key_handles.append(Patch(facecolor=FAULT_COLOR, edgecolor=FAULT_COLOR, lw=0, alpha=0.14, hatch="//", label="fault F#"))
    if any(m.kind == "fall" for m in marks):
        key_handles.append(Line2D([], [], color="k", lw=1.6, label="fall"))
    figure.legend(handles=key_handles, loc="lower left", bbox_to_anchor=(AXES_LEFT, notes_in / height),
                  ncol=len(key_handles), fontsize=7, frameon=False, borderaxespad=0.1)  # fmt: skip
    half = notes_lines
    for j, column in enumerate((footnotes[:half], footnotes[half:])):
        if column:
            figure.text(AXES_LEFT + j * 0.40, (notes_in - 0.04) / height, "\n".join(column), fontsize=6.5, va="top",
                        ha="left", parse_math=False, linespacing=1.25)  # fmt: skip

    title = (f"{meta.get('scenario')} / {meta.get('plant')} plant / {meta.get('controller')} / "
             f"{meta.get('sensing')} sensing / seed {meta.get('seed')}")  # fmt: skip
    if meta.get("timing_mode") == "wallclock":
        title += " / WALL-CLOCK timing (not reproducible)"
    fall = next((m for m in marks if m.kind == "fall"), None)
    if fall is not None:
        title += f" - FELL at {fall.t_start:.2f} s"
    elif meta.get("fell"):
        title += " - FELL"
    figure.suptitle(title, fontsize=10, parse_math=False)
    return figure


def save_run(result, params, out_dir: str | Path, figures: bool = True, run_started: float | None = None,
             pdf: bool = True) -> RunOutputs:  # fmt: skip
    """Write `log.npz`, the figures (optionally) and `summary.json` of a `SimResult` into out_dir.

    run_started: `time.perf_counter()` at the start of the whole run (e.g. of
    `experiment.run`, before the controller was built); the summary's
    `wall_run_time_s` is then measured from it to after the figures. Without
    it, the summary uses the `simulate` call's wall time.
    """
    if run_started is not None and not (isinstance(run_started, (int, float)) and np.isfinite(run_started)):
        raise ValueError(f"run_started must be a time.perf_counter() value or None (got {run_started!r})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log: RunLog = result.log
    log_path = log.save(out_dir / "log.npz")
    figure_paths = plot_run(log, out_dir, params=params, pdf=pdf) if figures else None
    run_wall = None if run_started is None else time.perf_counter() - run_started
    summary = summarize(log, params, run_wall_time_s=run_wall)
    summary["definitions"] = definitions_for(summary)
    summary_path = out_dir / "summary.json"
    write_json_atomically(summary_path, summary)
    return RunOutputs(log=log_path, summary=summary_path, figures=figure_paths, summary_data=summary)
