"""run.png / run.pdf and summary.json: the pixel-column reduction (property tests), the panels' content, the marks,
the summary's definitions and wall-time factors, and the slow-rendering notice."""

from __future__ import annotations

import io
import json
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hopopt.analysis.metrics import DEFINITIONS, MIN_FLIGHT, SUMMARY_KEYS, definitions_for, flights, summarize
from hopopt.analysis.run_figures import (
    PNG_DPI, announce_if_slow, decimate_minmax, draw_run, pixel_envelope, plot_run, run_marks, save_run,
)  # fmt: skip
from hopopt.hfa.controller import HFAController
from hopopt.sim import simulate
from hopopt.sim.log import RunLog


def _columns(x, n_columns, x0, x1):
    """The pixel column of each x: equal columns over [x0, x1], x1 itself in the last (the definition, written out)."""
    return np.clip(np.floor((np.asarray(x) - x0) / (x1 - x0) * n_columns).astype(int), 0, n_columns - 1)


@st.composite
def _series(draw, strictly_increasing=False):
    """x (time-like, non-decreasing; with repeated values unless strictly_increasing), y with NaN gaps and plateaus."""
    n = draw(st.integers(1, 3000))
    n_columns = draw(st.integers(1, 150))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    steps = rng.exponential(1.0, n)
    if not strictly_increasing:
        steps[rng.random(n) < draw(st.floats(0.0, 0.9))] = 0.0  # ticks at the same time
    x = np.cumsum(steps) + draw(st.floats(-100.0, 100.0))
    y = rng.normal(0.0, draw(st.floats(1e-3, 1e6)), n)
    if draw(st.booleans()):
        y = np.round(y / np.std(y) if np.std(y) > 0 else y)  # few levels: ties for the min and the max
    y[rng.random(n) < draw(st.sampled_from([0.0, 0.01, 0.3, 1.0]))] = np.nan
    return x, y, n_columns


@settings(max_examples=200, deadline=None)
@given(_series(strictly_increasing=True))
def test_decimated_line_keeps_every_pixel_columns_min_and_max_and_its_gaps(case):
    x, y, n_columns = case
    xd, yd = decimate_minmax(x, y, n_columns)
    if len(x) <= 4 * n_columns:  # few points: drawn as they are
        np.testing.assert_array_equal(xd, x)
        np.testing.assert_array_equal(yd, y)
        return
    # A subset of the original points, in their order (x strictly increasing: each x names one point).
    index = np.searchsorted(x, xd)
    np.testing.assert_array_equal(x[index], xd)
    np.testing.assert_array_equal(y[index], yd)
    assert np.all(np.diff(index) > 0)
    columns, kept_columns = _columns(x, n_columns, x[0], x[-1]), _columns(xd, n_columns, x[0], x[-1])
    for k in np.unique(columns):
        original, kept = y[columns == k], yd[kept_columns == k]
        finite = original[np.isfinite(original)]
        assert kept.size <= 5  # first, last, min, max, first NaN
        if finite.size:
            assert np.nanmin(kept) == finite.min() and np.nanmax(kept) == finite.max(), k
            # The first and last finite points stay: the segments joining the columns are the original's.
            assert kept[np.isfinite(kept)][0] == finite[0] and kept[np.isfinite(kept)][-1] == finite[-1]
        assert np.isnan(kept).any() == np.isnan(original).any(), k  # a gap stays a gap


@settings(max_examples=200, deadline=None)
@given(_series(), st.booleans())
def test_envelope_is_each_pixel_columns_min_max_and_mean(case, wider):
    x, y, n_columns = case
    x0, x1 = (x[0] - 1.0, x[-1] + 2.0) if wider else (x[0], x[-1] if x[-1] > x[0] else x[0] + 1.0)
    env = pixel_envelope(x, y, n_columns, (x0, x1) if wider else None)
    assert env.x.shape == env.lo.shape == env.hi.shape == env.mean.shape == (n_columns,)
    columns = _columns(x, n_columns, x0, x1)
    for k in range(n_columns):
        values = y[(columns == k) & np.isfinite(y)]
        assert env.count[k] == values.size
        if values.size:
            assert env.lo[k] == values.min() and env.hi[k] == values.max()
            assert env.mean[k] == pytest.approx(values.mean(), rel=1e-9, abs=1e-6)
            assert x0 + k * (x1 - x0) / n_columns <= env.x[k] <= x0 + (k + 1) * (x1 - x0) / n_columns
        else:
            assert np.isnan(env.lo[k]) and np.isnan(env.hi[k]) and np.isnan(env.mean[k])
    # The sampled columns: those holding a point; their means are NaN exactly where every point is NaN (a gap).
    sampled = env.sampled()
    np.testing.assert_array_equal(sampled.x, env.x[np.isin(np.arange(n_columns), columns)])
    assert np.array_equal(np.isnan(sampled.mean), sampled.count == 0)


def test_the_reduction_refuses_bad_input_naming_it():
    x, y = np.arange(10.0), np.zeros(10)
    for call in (decimate_minmax, pixel_envelope):
        with pytest.raises(ValueError, match="n_columns"):
            call(x, y, 0)
        with pytest.raises(ValueError, match="n_columns"):
            call(x, y, 2.5)
        with pytest.raises(ValueError, match="same length"):
            call(x, y[:5], 4)
        with pytest.raises(ValueError, match="non-decreasing"):
            call(x[::-1], y, 4)
        with pytest.raises(ValueError, match="x must be finite"):
            call(np.r_[x[:-1], np.nan], y, 4)
        with pytest.raises(ValueError, match="x_max > x_min"):
            call(x, y, 4, (5.0, 5.0))
        with pytest.raises(ValueError, match="x_range"):
            call(x, y, 4, "wide")


def test_marks_are_read_from_the_metadata_and_malformed_entries_are_named():
    meta = {
        "pushes": [{"t_start_s": 1.0, "t_end_s": 1.1, "detail": "20 N"}],
        "faults": [{"t_start_s": 2.0, "t_end_s": None, "detail": "rotor 1 stuck", "kind": "rotor_stuck"}],
        "fell": True, "fall_time_s": 3.0, "fall_reason": "roll",
    }  # fmt: skip
    marks = run_marks(meta)
    assert [(m.kind, m.t_start, m.t_end) for m in marks] == [("push", 1.0, 1.1), ("fault", 2.0, None), ("fall", 3.0, None)]
    assert marks[1].label == "rotor_stuck: rotor 1 stuck" and marks[2].label == "roll"
    assert run_marks({}) == []  # a log from before the marks were recorded
    with pytest.raises(ValueError, match=r"meta\['pushes'\]\[0\]: t_start_s"):
        run_marks({"pushes": [{"t_end_s": 1.0}]})
    with pytest.raises(ValueError, match=r"meta\['faults'\]\[0\]: t_end_s 1.0 is before"):
        run_marks({"faults": [{"t_start_s": 2.0, "t_end_s": 1.0}]})
    with pytest.raises(ValueError, match=r"meta\['pushes'\] must be a list"):
        run_marks({"pushes": {"t_start_s": 1.0}})
    with pytest.raises(ValueError, match=r"meta\['faults'\]\[0\] must be a dict"):
        run_marks({"faults": [3.0]})


# --- the run figure on real runs ---

PUSHES = [{"t_start_s": 0.45, "t_end_s": 0.55, "detail": "push A: [20, 0, 0] N"}, {"t_start_s": 0.9, "t_end_s": None, "detail": "push B"}]
FAULTS = [{"t_start_s": 1.0, "t_end_s": None, "detail": "rotor 2 stuck at 0", "kind": "rotor_stuck"}]


@pytest.fixture(scope="module")
def hfa_run(params):
    started = time.perf_counter()
    result = simulate(params, "indoor", HFAController(params), seed=3, duration=1.4, progress=False)
    return result, started


@pytest.fixture(scope="module")
def marked_log(hfa_run):
    log = hfa_run[0].log
    meta = dict(log.meta, pushes=PUSHES, faults=FAULTS, fell=True, fall_time_s=1.3, fall_reason="test fall")
    return RunLog({name: log[name] for name in log.names}, log.events, meta)


def _stance_span_count(contact: np.ndarray) -> int:
    return int(contact[0]) + int(np.sum(contact[1:] & ~contact[:-1]))


def _by_gid(ax, gid):
    return [a for a in (*ax.collections, *ax.lines) if a.get_gid() == gid]


def _n_columns(figure) -> int:
    """Pixel columns of the panels in the PNG."""
    box = figure.axes[0].get_position()
    return int(round(figure.get_figwidth() * (box.x1 - box.x0) * PNG_DPI))


def _line(ax, label):
    matches = [line for line in ax.lines if line.get_label() == label]
    assert len(matches) == 1, (label, [line.get_label() for line in ax.lines])
    return matches[0]


def test_run_figure_panels_marks_and_legends(marked_log, params):
    log = marked_log
    figure = draw_run(log, params)
    axes = figure.axes
    assert len(axes) == 8
    title = figure._suptitle.get_text()
    assert "seed 3" in title and "FELL at 1.30 s" in title and "srb plant" in title
    contact = log["contact_mode"] != 0
    t = log["t"]
    for ax in axes:
        # Stance shaded in every panel: one rectangle per contact interval of the plant.
        (stance,) = _by_gid(ax, "stance")
        assert len(stance.get_paths()) == _stance_span_count(contact) >= 2
        # Both pushes (a span, an instant as a line), the open-ended fault and the fall on every panel.
        assert len(_by_gid(ax, "push")) == 2 and len(_by_gid(ax, "fault")) == 1
        (fall,) = _by_gid(ax, "fall")
        assert fall.get_xdata()[0] == pytest.approx(1.3)
        (fault,) = _by_gid(ax, "fault")
        fault_x = fault.get_paths()[0].vertices[:, 0]
        assert fault_x.min() == pytest.approx(1.0) and fault_x.max() == pytest.approx(t[-1])  # to the end of the run
    # (a) the vertical force beside the HFA's desired and commanded ones; the drawn line keeps f_z's extremes.
    a = axes[0]
    n_columns = _n_columns(figure)
    drawn = _line(a, "f_z (plant)")
    env, drawn_env = pixel_envelope(t, log["f_z"], n_columns), pixel_envelope(drawn.get_xdata(), drawn.get_ydata(), n_columns, (t[0], t[-1]))
    np.testing.assert_array_equal(env.lo, drawn_env.lo)
    np.testing.assert_array_equal(env.hi, drawn_env.hi)
    np.testing.assert_array_equal(_line(a, "f_z,des (controller)").get_ydata(),
                                  decimate_minmax(t, log["diag_f_cz_des"], n_columns)[1])  # fmt: skip
    np.testing.assert_array_equal(_line(a, "f_z,cmd (after torque scaling)").get_ydata(),
                                  decimate_minmax(t, log["diag_f_cz_cmd"], n_columns)[1])  # fmt: skip
    # (c) commanded and (d) plant thrusts: each rotor's column mean from its own signal, both limits drawn.
    limits = params.robot.limits
    for ax, key, suffix in ((axes[2], "thrust_cmd", ",cmd"), (axes[3], "thrust", "")):
        for i in range(3):
            line = _line(ax, f"t_{i + 1}{suffix}")
            np.testing.assert_array_equal(line.get_ydata(), pixel_envelope(t, log[key][:, i], n_columns).sampled().mean)
            assert np.all(np.isfinite(line.get_ydata()))  # fewer ticks than columns: still one unbroken line
            assert len(_by_gid(ax, f"band:t_{i + 1}{suffix}")) == 1
        assert _by_gid(ax, "t_max")[0].get_ydata()[0] == limits.t_max
        assert _by_gid(ax, "T_base/3")[0].get_ydata()[0] == pytest.approx(limits.T_base / 3)
    assert not np.array_equal(log["thrust_cmd"], log["thrust"])  # the two panels show different signals
    # Legends outside the data: right of every panel.
    figure.draw_without_rendering()
    for ax in axes:
        legend = ax.get_legend()
        assert legend is not None and legend.get_window_extent().x0 >= ax.get_window_extent().x1
    notes = " ".join(text.get_text() for text in figure.texts)
    assert "push A: [20, 0, 0] N" in notes and "rotor_stuck: rotor 2 stuck at 0" in notes and "test fall" in notes


def test_mpc_and_multibody_logs_draw_what_they_have(params, tmp_path):
    from hopopt.mpc import make_controller

    mpc = simulate(params, "indoor", make_controller("mpc", params), seed=0, duration=0.5, progress=False).log
    figure = draw_run(mpc)  # without params: l0 from the log, no thrust-limit lines
    labels = [line.get_label() for line in figure.axes[0].lines]
    assert "f_z,cmd (controller)" in labels and not any("des" in label for label in labels)
    np.testing.assert_array_equal(_line(figure.axes[0], "f_z,cmd (controller)").get_ydata(),
                                  decimate_minmax(mpc["t"], mpc["diag_f_c_cmd"][:, 2], _n_columns(figure))[1])  # fmt: skip
    assert not _by_gid(figure.axes[2], "t_max")
    multibody = simulate(params, "indoor", HFAController(params), plant="multibody", duration=0.3, progress=False).log
    paths = plot_run(multibody, tmp_path, params=params, pdf=False)
    assert paths.pdf is None and not (tmp_path / "run.pdf").exists()
    assert paths.png.stat().st_size > 10_000
    assert "multibody plant" in draw_run(multibody, params)._suptitle.get_text()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_plot_run_refuses_bad_input(marked_log, tmp_path):
    with pytest.raises(ValueError, match="RunLog"):
        plot_run({"t": [0.0]}, tmp_path)
    with pytest.raises(ValueError, match="name"):
        plot_run(marked_log, tmp_path, name="a/b")
    empty = RunLog({name: marked_log[name][:0] for name in marked_log.names}, [], marked_log.meta)
    with pytest.raises(ValueError, match="no ticks"):
        plot_run(empty, tmp_path)


# --- summary.json ---


def test_summary_defines_every_key_and_times_the_whole_run(hfa_run, params, tmp_path):
    result, started = hfa_run
    outputs = save_run(result, params, tmp_path, run_started=started)
    summary = json.loads(outputs.summary.read_text())
    definitions = summary.pop("definitions")
    for key, value in summary.items():
        subs = [f"{key}.{sub}" for sub in value] if isinstance(value, dict) and key != "events" else []
        assert key in definitions or (subs and all(s in definitions for s in subs)), key
    assert all(definitions[k] == DEFINITIONS[k] and definitions[k].endswith("]") for k in definitions)  # a unit each
    meta = result.log.meta
    # The whole run: timed from before the simulation to after the figures, so it holds the simulate() call.
    assert summary["wall_run_time_basis"] == "experiment.run"
    assert summary["wall_run_time_s"] >= meta["wall_time_s"] >= meta["wall_loop_time_s"]
    assert summary["wall_realtime_factor"] == pytest.approx(summary["duration_s"] / summary["wall_run_time_s"])
    assert summary["wall_loop_realtime_factor"] == pytest.approx(summary["duration_s"] / meta["wall_loop_time_s"])
    assert (tmp_path / "run.png").is_file() and (tmp_path / "run.pdf").is_file()
    # A log summarized on its own: the simulate() call is all that was timed, and the summary says so.
    alone = summarize(result.log, params)
    assert alone["wall_run_time_basis"] == "simulate" and alone["wall_run_time_s"] == meta["wall_time_s"]
    with pytest.raises(ValueError, match="run_wall_time_s"):
        summarize(result.log, params, run_wall_time_s=-1.0)


def test_touchdown_events_are_hops_plus_re_contacts(hfa_run, params):
    log = hfa_run[0].log
    summary = summarize(log, params)
    # Independently from the (liftoff, touchdown) pairs: the flight before each touchdown.
    durations = np.array([b - a for a, b in flights(log)])
    first_is_touchdown = next(e.name for e in log.events if e.name in ("touchdown", "liftoff")) == "touchdown"
    assert summary["hops"] == int(np.sum(durations >= MIN_FLIGHT)) + int(first_is_touchdown) >= 2
    assert summary["re_contacts"]["same_instant"] == int(np.sum(durations == 0.0))
    assert summary["re_contacts"]["bounce"] == int(np.sum((durations > 0.0) & (durations < MIN_FLIGHT)))
    assert summary["events"]["touchdown"] == summary["hops"] + sum(summary["re_contacts"].values())


def test_every_summary_key_has_a_definition():
    summary = {key: None for key in SUMMARY_KEYS}
    for key in ("vel_rmse_mps", "compute_latency_ms", "wall_controller_step_us", "re_contacts"):
        summary[key] = {sub.split(".", 1)[1]: 0 for sub in DEFINITIONS if sub.startswith(key + ".")}
        assert summary[key], key
    covered = {name.split(".", 1)[0] for name in definitions_for(summary)}
    assert covered == set(SUMMARY_KEYS)


def test_a_decimated_logs_summary_uses_the_simulators_per_tick_statistics(hfa_run, params):
    log = hfa_run[0].log
    statistics = {"roll_range_deg": [-1.0, 2.0], "stance_fraction": 0.25, "ticks": 99}
    decimated = RunLog({name: log[name] for name in log.names}, log.events, dict(log.meta, tick_statistics=statistics))
    summary = summarize(decimated, params)
    assert summary["roll_range_deg"] == [-1.0, 2.0] and summary["stance_fraction"] == 0.25
    assert "ticks" not in summary  # only the summary's own keys are taken


# --- the slow-rendering notice ---


class _Signalling(io.StringIO):
    def __init__(self):
        super().__init__()
        self.written = threading.Event()

    def write(self, text):
        out = super().write(text)
        self.written.set()
        return out


def test_rendering_says_so_when_it_runs_past_the_threshold():
    stream = _Signalling()
    with announce_if_slow("run.png into OUT", after_s=0.01, stream=stream):
        assert stream.written.wait(timeout=30.0)  # still inside the block when the notice comes
    assert stream.getvalue() == "rendering figures ... (run.png into OUT)\n"
    quiet = _Signalling()
    with announce_if_slow("run.png", after_s=3600.0, stream=quiet):
        pass
    assert not quiet.written.wait(timeout=0.05) and quiet.getvalue() == ""
