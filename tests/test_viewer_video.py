"""Headless MP4 / GIF replays: frame count and size read back with imageio, time stamp and phase in the corner."""

from __future__ import annotations

import numpy as np
import pytest

from hopopt.cli import main as cli_main
from hopopt.viz.scene import build_scene, load_run
from hopopt.viz.video import render_frames, write_video

from export_helpers import short_run

imageio = pytest.importorskip("imageio.v2")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return load_run(short_run(tmp_path_factory.mktemp("video"), "indoor", "srb", duration=0.5))


def test_mp4_has_the_expected_frame_count_and_size(run, tmp_path):
    scene = build_scene(run, fps=12, speed=1.0)
    result = write_video(scene, tmp_path / "replay.mp4", width=192, height=144)
    assert result.frames == scene.n_frames == 1 + int(np.floor(0.498 * 12 + 1e-9))
    reader = imageio.get_reader(result.path)
    try:
        assert reader.count_frames() == scene.n_frames
        assert tuple(reader.get_meta_data()["size"]) == (192, 144)
        assert reader.get_meta_data()["fps"] == pytest.approx(12)
        first = reader.get_data(0)
        assert first.shape == (144, 192, 3)
    finally:
        reader.close()
    assert not list(tmp_path.glob(".replay*"))  # the temporary file was renamed


def test_gif_via_cli_with_slow_motion(run, tmp_path):
    out = tmp_path / "replay.gif"
    assert cli_main(["animate", str(run.path), "--out", str(out), "--fps", "8", "--speed", "0.5", "--size", "128x96",
                     "--start", "0.1", "--end", "0.35"]) == 0  # fmt: skip
    frames = imageio.mimread(out)
    assert len(frames) == 1 + int(np.floor(0.25 * 8 / 0.5 + 1e-9)) and frames[0].shape[:2] == (96, 128)


def test_phase_badge_and_clock_are_drawn(run):
    scene = build_scene(run, fps=20)
    frames = list(render_frames(scene, 320, 240))
    stance, flight = int(np.argmax(scene.stance)), int(np.argmin(scene.stance))
    corner = slice(0, 40), slice(0, 120)

    def share(frame, rgb):
        region = frames[frame][corner].astype(int)
        return (np.abs(region - np.array(rgb)).max(axis=2) < 40).mean()

    assert share(stance, (0xC0, 0x39, 0x2B)) > 0.02 and share(stance, (0x24, 0x71, 0xA3)) < 0.005  # red STANCE badge
    assert share(flight, (0x24, 0x71, 0xA3)) > 0.02 and share(flight, (0xC0, 0x39, 0x2B)) < 0.005  # blue FLIGHT badge
    # The clock changes from frame to frame (the time stamp), the robot region too.
    assert np.abs(frames[0][0:20, 0:120].astype(int) - frames[1][0:20, 0:120].astype(int)).max() > 50


def test_bad_video_options_are_rejected(run, tmp_path):
    scene = build_scene(run, fps=5)
    with pytest.raises(ValueError, match="even number"):
        write_video(scene, tmp_path / "x.mp4", width=191, height=144)
    with pytest.raises(ValueError, match="format"):
        write_video(scene, tmp_path / "x.avi")
    assert cli_main(["animate", str(run.path), "--format", "mp4", "--size", "big"]) == 1
