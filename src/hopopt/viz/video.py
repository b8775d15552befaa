"""Headless MP4 / GIF of a replay: a small software renderer (numpy projection, matplotlib Agg raster) of the scene.

`write_video(scene, path, width, height)` draws every frame of a
`ReplayScene` (the same description the HTML page shows) with no display and
no GPU, and encodes it with the ffmpeg binary that the `imageio-ffmpeg` pip
package ships (MP4, H.264, yuv420p) or with Pillow (GIF). The frame rate is
the scene's `fps`; one video frame per scene frame.

Renderer: a pinhole camera (vertical field of view `FIELD_OF_VIEW`) at
`viz.html.CAMERA_OFFSET` from the scene's camera target, looking at it;
shapes tessellated into polygons (`CYLINDER_SIDES`, `SPHERE_RINGS` x
`SPHERE_SEGMENTS`), back faces culled, Lambert shading under one directional
light, painter's algorithm (the ground first, then everything else far to
near; adequate for a robot above its ground, not a general z-buffer). The
sim time and the phase (stance / flight) are printed in the top-left corner,
the run's title in the bottom-left.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hopopt.fileio import mkstemp_public
from hopopt.viz.scene import align_z as _align_z
from hopopt.viz.scene import ReplayScene

__all__ = ["VideoResult", "write_video", "render_frames", "VIDEO_FORMATS"]

VIDEO_FORMATS = ("mp4", "gif")
FIELD_OF_VIEW = math.radians(50.0)  # vertical
CYLINDER_SIDES = 14
SPHERE_RINGS = 6
SPHERE_SEGMENTS = 10
_NEAR = 0.05  # m
_LIGHT = np.array([0.35, -0.45, 1.0]) / np.linalg.norm([0.35, -0.45, 1.0])
_SKY = (0.90, 0.92, 0.96)


@dataclass(frozen=True)
class VideoResult:
    """A written video: path, frame count, width and height (px), frame rate (1/s), format."""

    path: Path
    frames: int
    width: int
    height: int
    fps: float
    format: str


def _check_size(width, height) -> tuple[int, int]:
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 64 <= value <= 3840 or value % 2:
            raise ValueError(f"video {name} must be an even number of pixels in [64, 3840] (got {value!r})")
    return int(width), int(height)


def _cylinder(radius: float, length: float) -> tuple[list[np.ndarray], bool]:
    a = np.linspace(0.0, 2 * math.pi, CYLINDER_SIDES, endpoint=False)
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    top = np.column_stack([ring, np.full(len(a), 0.5 * length)])
    bottom = np.column_stack([ring, np.full(len(a), -0.5 * length)])
    faces = [bottom[::-1], top]
    for i in range(len(a)):
        j = (i + 1) % len(a)
        faces.append(np.array([bottom[i], bottom[j], top[j], top[i]]))
    return faces, True


def _sphere(radius: float) -> tuple[list[np.ndarray], bool]:
    theta = np.linspace(0.0, math.pi, SPHERE_RINGS + 1)
    phi = np.linspace(0.0, 2 * math.pi, SPHERE_SEGMENTS + 1)
    P = radius * np.stack([np.outer(np.sin(theta), np.cos(phi)), np.outer(np.sin(theta), np.sin(phi)),
                           np.outer(np.cos(theta), np.ones_like(phi))], axis=-1)  # fmt: skip
    faces = []
    for i in range(SPHERE_RINGS):
        for j in range(SPHERE_SEGMENTS):
            faces.append(np.array([P[i, j], P[i + 1, j], P[i + 1, j + 1], P[i, j + 1]]))
    return faces, True


def _arrow_faces(start, vector, radius) -> list[np.ndarray]:
    length = float(np.linalg.norm(vector))
    head = min(0.35 * length, 4.0 * radius)
    R = _align_z(vector)
    sides = 6
    a = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a), np.zeros(sides)])
    shaft0 = radius * ring
    shaft1 = radius * ring + [0.0, 0.0, length - head]
    base = 2.4 * radius * ring + [0.0, 0.0, length - head]
    tip = np.array([0.0, 0.0, length])
    faces = []
    for i in range(sides):
        j = (i + 1) % sides
        faces.append(np.array([shaft0[i], shaft0[j], shaft1[j], shaft1[i]]))
        faces.append(np.array([base[i], base[j], tip]))
    faces.append(base[::-1])
    return [start + f @ R.T for f in faces]


class _Camera:
    def __init__(self, eye: np.ndarray, target: np.ndarray, width: int, height: int):
        forward = target - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        self.eye, self.basis = eye, np.stack([right, up, forward])
        self.focal = 0.5 * height / math.tan(0.5 * FIELD_OF_VIEW)
        self.cx, self.cy = 0.5 * width, 0.5 * height

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) pixel coordinates and (n,) depths of world points (n, 3)."""
        c = (points - self.eye) @ self.basis.T
        depth = c[:, 2]
        safe = np.maximum(depth, _NEAR)
        return np.column_stack([self.cx + self.focal * c[:, 0] / safe, self.cy - self.focal * c[:, 1] / safe]), depth


def _shade(rgb, normal: np.ndarray) -> tuple[float, float, float]:
    k = 0.55 + 0.45 * max(0.0, float(normal @ _LIGHT))
    return tuple(min(1.0, c * k) for c in rgb)


def _polygons(camera: _Camera, faces, rgba, closed: bool, out: list) -> None:
    """Append (depth, 2D vertices, rgba) of the visible, in-front faces."""
    for face in faces:
        centroid = face.mean(axis=0)
        normal = np.cross(face[1] - face[0], face[2] - face[0])
        n = np.linalg.norm(normal)
        if n < 1e-18:
            continue
        normal /= n
        if closed and normal @ (centroid - camera.eye) > 0:
            continue
        xy, depth = camera.project(face)
        if depth.min() < _NEAR:
            continue
        if not closed and normal @ (centroid - camera.eye) > 0:
            normal = -normal
        out.append((float(depth.mean()), xy, (*_shade(rgba[:3], normal), rgba[3])))


def render_frames(scene: ReplayScene, width: int = 1280, height: int = 720):
    """Yield the frames of `scene` as (height, width, 3) uint8 RGB arrays."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    from hopopt.viz.html import CAMERA_OFFSET

    width, height = _check_size(width, height)
    dpi = 100
    figure = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=_SKY)
    canvas = FigureCanvasAgg(figure)
    axes = figure.add_axes((0, 0, 1, 1))
    axes.set_xlim(0, width)
    axes.set_ylim(height, 0)
    axes.set_axis_off()
    ground_collection = PolyCollection([], edgecolors="none", antialiased=False)
    object_collection = PolyCollection([], edgecolors="none", antialiased=True)
    axes.add_collection(ground_collection)
    (trace_line,) = axes.plot([], [], color=(0.19, 0.19, 0.19), linewidth=1.4, zorder=2)
    axes.add_collection(object_collection)
    object_collection.set_zorder(3)
    scale = height / 720.0
    clock = axes.text(16 * scale, 18 * scale, "", fontsize=22 * scale, family="monospace", weight="bold", va="top", zorder=5)
    phase = axes.text(16 * scale, 58 * scale, "", fontsize=15 * scale, color="white", weight="bold", va="top", zorder=5,
                      bbox={"boxstyle": "round,pad=0.3", "facecolor": "#2471a3", "edgecolor": "none"})  # fmt: skip
    axes.text(16 * scale, height - 14 * scale, scene.title, fontsize=12 * scale, color=(0.2, 0.2, 0.2), va="bottom", zorder=5)

    shape_faces = []
    for shape in scene.geometry.shapes:
        faces, closed = _cylinder(shape.radius, shape.length) if shape.kind == "cylinder" else _sphere(shape.radius)
        shape_faces.append((faces, closed, shape.rgba))
    ground_faces = [(mesh.vertices[tri], tuple(mesh.colors[f])) for mesh in scene.ground for f, tri in enumerate(mesh.triangles)]
    disc = np.column_stack([0.035 * np.cos(np.linspace(0, 2 * math.pi, 16, endpoint=False)),
                            0.035 * np.sin(np.linspace(0, 2 * math.pi, 16, endpoint=False)), np.zeros(16)])  # fmt: skip

    for k in range(scene.n_frames):
        target = scene.camera_target[k]
        camera = _Camera(target + CAMERA_OFFSET, target, width, height)
        ground: list = []
        for face, rgb in ground_faces:
            _polygons(camera, [face], (*rgb, 1.0), False, ground)
        ground.sort(key=lambda item: -item[0])
        ground_collection.set_verts([g[1] for g in ground])
        ground_collection.set_facecolor([g[2] for g in ground])
        objects: list = []
        for (faces, closed, rgba), T in zip(shape_faces, scene.shape_poses[k]):
            _polygons(camera, [f @ T[:3, :3].T + T[:3, 3] for f in faces], rgba, closed, objects)
        for arrow in scene.arrows:
            if arrow.visible[k] and np.linalg.norm(arrow.vector[k]) > 1e-4:
                _polygons(camera, _arrow_faces(arrow.start[k], arrow.vector[k], arrow.radius), arrow.rgba, True, objects)
        for cone in scene.cones:
            if cone.first <= k <= cone.last:
                R = _align_z(cone.axis)
                radius = cone.height * math.tan(cone.half_angle)
                ring = np.column_stack([radius * np.cos(np.linspace(0, 2 * math.pi, 12, endpoint=False)),
                                        radius * np.sin(np.linspace(0, 2 * math.pi, 12, endpoint=False)), np.full(12, cone.height)])  # fmt: skip
                ring = cone.apex + ring @ R.T
                faces = [np.array([cone.apex, ring[i], ring[(i + 1) % 12]]) for i in range(12)]
                _polygons(camera, faces, (0.88, 0.63, 0.13, 0.30), False, objects)
        if scene.target_visible[k]:
            _polygons(camera, [scene.target[k] + disc + [0.0, 0.0, 0.003]], (0.75, 0.13, 0.75, 1.0), False, objects)
        objects.sort(key=lambda item: -item[0])
        object_collection.set_verts([o[1] for o in objects])
        object_collection.set_facecolor([o[2] for o in objects])
        trace_xy, trace_depth = camera.project(scene.com[: k + 1])
        keep = trace_depth > _NEAR
        trace_line.set_data(trace_xy[keep, 0], trace_xy[keep, 1])
        clock.set_text(f"t = {scene.t[k]:6.3f} s")
        stance = bool(scene.stance[k])
        phase.set_text("STANCE" if stance else "FLIGHT")
        phase.get_bbox_patch().set_facecolor("#c0392b" if stance else "#2471a3")
        canvas.draw()
        yield np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


def write_video(scene: ReplayScene, path: str | Path, width: int = 1280, height: int = 720, format: str | None = None) -> VideoResult:
    """Render `scene` and encode it to `path` (MP4 or GIF, from `format` or the suffix), atomically.

    Raises ValueError for an unknown format, an odd or out-of-range size.
    """
    import imageio.v2 as imageio

    path = Path(path)
    format = (format or path.suffix.lstrip(".")).lower()
    if format not in VIDEO_FORMATS:
        raise ValueError(f"video format must be one of {', '.join(VIDEO_FORMATS)} (got {format!r} from {path.name})")
    width, height = _check_size(width, height)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = mkstemp_public(prefix=f".{path.stem}.", suffix=f".{format}", dir=path.parent)
    os.close(descriptor)
    count = 0
    try:
        if format == "mp4":
            writer = imageio.get_writer(temporary, format="FFMPEG", mode="I", fps=scene.fps, codec="libx264",
                                        pixelformat="yuv420p", macro_block_size=1, quality=7, ffmpeg_log_level="error")  # fmt: skip
            try:
                for frame in render_frames(scene, width, height):
                    writer.append_data(frame)
                    count += 1
            finally:
                writer.close()
        else:
            import imageio.v3 as iio

            frames = list(render_frames(scene, width, height))
            count = len(frames)
            iio.imwrite(temporary, np.stack(frames), extension=".gif", duration=1000.0 / scene.fps, loop=0)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return VideoResult(path=path, frames=count, width=width, height=height, fps=scene.fps, format=format)
