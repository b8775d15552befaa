"""Bode and Nyquist figures of the attitude loops (`hopopt.analysis.stability.margins`), written atomically.

`save_margin_figures(results, out_dir, stem)` draws one line per phase/axis
of `all_margins`' result: the Bode plot (magnitude dB, phase deg, frequency
Hz up to Nyquist; gain crossover and phase crossover marked with their
margins) and the Nyquist plot (unit circle, the -1 point), each as PNG and
PDF (matplotlib's Agg canvas, without pyplot). Every file is first saved under a temporary name in `out_dir` and only
renamed into place when all of them were drawn, so a failure leaves no
partial set behind.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from hopopt.fileio import mkstemp_public
from hopopt.analysis.stability.margins import LoopMargins, frequency_grid_hz, loop_frequency_response

__all__ = ["save_margin_figures"]

_FORMATS = ("png", "pdf")


def _check_results(results) -> list[tuple[str, LoopMargins]]:
    if not isinstance(results, dict) or not results:
        raise TypeError("results must be a non-empty dict[phase][axis] -> LoopMargins (as all_margins returns)")
    lines = []
    for phase, by_axis in results.items():
        if not isinstance(by_axis, dict):
            raise TypeError(f"results[{phase!r}] must be a dict axis -> LoopMargins")
        for axis, result in by_axis.items():
            if not isinstance(result, LoopMargins):
                raise TypeError(f"results[{phase!r}][{axis!r}] must be a LoopMargins (got {type(result).__name__})")
            lines.append((f"{phase} {axis}", result))
    return lines


def _response(result: LoopMargins) -> tuple[np.ndarray, np.ndarray]:
    """(frequency Hz, L) on the grid `margins` used, from the -180 deg asymptote to just below Nyquist."""
    f = frequency_grid_hz(result.model)
    return f, loop_frequency_response(result.model, f)


def _style(result: LoopMargins) -> str:
    # Roll and pitch often coincide (symmetric robot): pitch dashed so both stay visible.
    return "--" if result.model.axis == "pitch" else "-"


def _margin_label(result: LoopMargins) -> str:
    pm, gm = result.phase_margin_deg, result.gain_margin_db
    return f"PM {pm:.1f} deg, GM {gm:.1f} dB{'' if result.stable else ', unstable'}"


def _new_figure(size):
    """A Figure on the Agg canvas, outside pyplot (no global backend state, nothing to close)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig


def _bode(lines):
    fig = _new_figure((7.5, 6.5))
    ax_mag, ax_phase = fig.subplots(2, 1, sharex=True)
    for label, result in lines:
        f, L = _response(result)
        phase = np.degrees(np.unwrap(np.angle(L)))
        phase -= 360.0 * np.round((phase[0] + 180.0) / 360.0)  # on the -180 deg asymptote at low frequency
        (line,) = ax_mag.semilogx(f, 20 * np.log10(np.abs(L)), _style(result), label=f"{label}: {_margin_label(result)}")
        ax_phase.semilogx(f, phase, _style(result), color=line.get_color())
        if math.isfinite(result.crossover_hz):
            ax_mag.plot(result.crossover_hz, 0.0, "o", color=line.get_color())
            ax_phase.vlines(result.crossover_hz, -180.0, -180.0 + result.phase_margin_deg, color=line.get_color(), lw=2)
        if 0 < result.phase_crossover_hz < math.inf:
            ax_phase.plot(result.phase_crossover_hz, -180.0, "s", color=line.get_color())
            ax_mag.vlines(result.phase_crossover_hz, -result.gain_margin_db, 0.0, color=line.get_color(), lw=2)
    ax_mag.axhline(0.0, color="k", lw=0.8)
    ax_phase.axhline(-180.0, color="k", lw=0.8)
    ax_mag.set_ylabel("|L| (dB)")
    ax_phase.set_ylabel("phase of L (deg)")
    ax_phase.set_xlabel("frequency (Hz), up to Nyquist")
    ax_mag.legend(fontsize=7, loc="upper right")
    ax_mag.grid(True, which="both", alpha=0.3)
    ax_phase.grid(True, which="both", alpha=0.3)
    ax_mag.set_title("Attitude loops L(e^{jwT}) (o gain crossover, | margins, s phase crossover)")
    fig.tight_layout()
    return fig


def _nyquist(lines):
    fig = _new_figure((6.5, 6.0))
    ax = fig.subplots()
    circle = np.exp(1j * np.linspace(0, 2 * np.pi, 361))
    ax.plot(circle.real, circle.imag, "k:", lw=0.8, label="unit circle")
    for label, result in lines:
        _, L = _response(result)
        (line,) = ax.plot(L.real, L.imag, _style(result), label=f"{label}: {_margin_label(result)}")
        ax.plot(L.real, -L.imag, _style(result), color=line.get_color(), lw=0.6, alpha=0.5)  # negative frequencies
    ax.plot([-1.0], [0.0], "r+", ms=12, mew=2, label="-1")
    ax.set_xlim(-3.0, 1.5)
    ax.set_ylim(-2.5, 2.5)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("Nyquist plot of the attitude loops (near -1)")
    fig.tight_layout()
    return fig


def save_margin_figures(results: dict, out_dir, stem: str = "margins") -> list[Path]:
    """Bode and Nyquist plots of `results` (all_margins' dict[phase][axis]) as PNG and PDF in out_dir.

    Returns the written paths: `{stem}_bode.{png,pdf}`, `{stem}_nyquist.{png,pdf}`.
    All files are written or none (temporary names in out_dir, then `os.replace`).
    """
    lines = _check_results(results)
    if not isinstance(stem, str) or not stem or os.sep in stem:
        raise ValueError(f"stem must be a non-empty file name without a folder (got {stem!r})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    staged: list[tuple[str, Path]] = []
    try:
        for kind, draw in (("bode", _bode), ("nyquist", _nyquist)):
            fig = draw(lines)
            for fmt in _FORMATS:
                fd, tmp = mkstemp_public(dir=out_dir, prefix=f".{stem}_{kind}.", suffix=f".{fmt}.tmp")
                os.close(fd)
                staged.append((tmp, out_dir / f"{stem}_{kind}.{fmt}"))
                fig.savefig(tmp, format=fmt, dpi=150)
    except BaseException:
        for tmp, _ in staged:
            Path(tmp).unlink(missing_ok=True)
        raise
    for tmp, final in staged:
        os.replace(tmp, final)
    return [final for _, final in staged]
