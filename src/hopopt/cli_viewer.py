"""`hopopt animate RUN_DIR`: a replay of a run as a self-contained HTML page (MeshCat) or an MP4 / GIF video.

`animate(run_dir, out, ...)` is what `hopopt animate` and `hopopt run --animate`
call; bad input (no run folder, no log, a log from an older format, a speed
or frame rate that is not positive, a bad size or format) raises a
one-line ValueError, which the CLI prints as `error: ...` with exit code 1.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from hopopt.fileio import check_output_file

FORMATS = ("html", "mp4", "gif")
DEFAULT_FPS = {"html": 30.0, "mp4": 30.0, "gif": 15.0}


def _size(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not match:
        raise ValueError(f"--size must look like 1280x720 (got {text!r})")
    return int(match.group(1)), int(match.group(2))


def animate(run_dir, out=None, speed: float = 1.0, format: str | None = None, fps: float | None = None,
            size: str = "1280x720", start: float | None = None, end: float | None = None, follow: bool = True) -> Path:  # fmt: skip
    """Write the replay of the run in `run_dir` and return its path (default RUN_DIR/replay.FORMAT)."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    from hopopt.viz.scene import build_scene, load_run

    if out is not None and format is None:
        suffix = Path(out).suffix.lstrip(".").lower()
        format = suffix if suffix in FORMATS else None
        if format is None:
            raise ValueError(f"--out {out}: give a .html, .mp4 or .gif file, or --format")
    format = (format or "html").lower()
    if format not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)} (got {format!r})")
    if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not speed > 0 or speed != speed or speed == float("inf"):
        raise ValueError(f"--speed must be a positive number (got {speed!r})")
    fps = DEFAULT_FPS[format] if fps is None else fps
    if not (isinstance(fps, (int, float)) and 0 < fps <= 120):
        raise ValueError(f"--fps must be in (0, 120] frames per second (got {fps!r})")
    width, height = _size(size)
    if out is not None:
        check_output_file(out, flag="--out")  # before the log is read
    run = load_run(run_dir)
    out = Path(out) if out is not None else run.path / f"replay.{format}"
    if out.is_dir():
        raise ValueError(f"--out {out}: is a folder; give a file path")
    scene = build_scene(run, fps=fps, speed=speed, start=start, end=end, follow=follow)
    if format == "html":
        from hopopt.viz.html import write_replay_html

        return write_replay_html(out, scene)
    from hopopt.viz.video import write_video

    return write_video(scene, out, width, height, format).path


def _animate(args) -> int:
    path = animate(args.run_dir, args.out, speed=args.speed, format=args.format, fps=args.fps, size=args.size,
                   start=args.start, end=args.end, follow=not args.no_follow)  # fmt: skip
    print(f"wrote {path}")
    return 0


def add_parser(sub) -> None:
    """Register `hopopt animate` on the CLI's sub-parsers."""
    p = sub.add_parser("animate", help="replay a run: self-contained HTML (MeshCat), MP4 or GIF")
    p.add_argument("run_dir", help="a folder written by `hopopt run` (with log.npz)")
    p.add_argument("--out", default=None, help="output file (default: RUN_DIR/replay.html, .mp4 or .gif)")
    p.add_argument("--format", default=None, choices=FORMATS, help="html (default), mp4 or gif (default: from --out)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed, x real time (0.25: slow motion; default 1)")
    p.add_argument("--fps", type=float, default=None, help="frames per second of playback (default: 30, 15 for GIF)")
    p.add_argument("--size", default="1280x720", help="video size WIDTHxHEIGHT, even numbers (default 1280x720)")
    p.add_argument("--start", type=float, default=None, help="first sim time shown, s (default: the log's start)")
    p.add_argument("--end", type=float, default=None, help="last sim time shown, s (default: the log's end)")
    p.add_argument("--no-follow", action="store_true", help="fixed camera instead of following the robot")
    p.set_defaults(func=_animate)
