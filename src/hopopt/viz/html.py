"""Self-contained HTML replay: a MeshCat scene with play/pause, a time slider and a legend, offline, no server.

`replay_html(scene)` drives Pinocchio's `MeshcatVisualizer` (on the
`pin.GeometryModel` of `hopopt.models.geometry`) and meshcat's `Animation`
into a recording window instead of meshcat's ZMQ server: every scene
command is msgpack-encoded as meshcat would send it, and the page replays
them into the viewer bundled with the meshcat package (`main.min.js`,
inlined). The page makes no network request: the commands are base64 text
decoded in the page, not fetched. A heads-up display shows the sim time, the
phase (stance / flight, from the plant's contact mode), the speed, a
play/pause button, a time slider, a camera-follow switch and the legend;
meshcat's own "Animations" panel (play, pause, reset, time, timeScale) works
too. `window.hopoptReplay` exposes `seek(t)`, `play()`, `pause()`,
`duration`, `frames` and `screenBox(path)` for scripted use (the tests).
"""

from __future__ import annotations

import base64
import html as html_escape
import json
import math
from pathlib import Path

import numpy as np

from hopopt.fileio import write_text_atomically
from hopopt.viz.scene import ReplayScene, align_z as _align_z

__all__ = ["replay_html", "write_replay_html", "RecordingWindow", "ROBOT_PATH"]

ROBOT_PATH = "robot"  # meshcat root node of the robot's visuals: /robot/visuals/<shape>
CAMERA_OFFSET = np.array([1.05, -1.25, 0.35])  # m, camera position relative to its (followed) target, W


class RecordingWindow:
    """Stands in for meshcat's `ViewerWindow`: records the packed commands instead of sending them."""

    def __init__(self):
        import umsgpack

        self._pack = umsgpack.packb
        self.commands: list[bytes] = []

    def send(self, command) -> None:
        self.commands.append(self._pack(command.lower()))


def _transform(R: np.ndarray | None = None, p=None, scale=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if scale is not None:
        T[:3, :3] = T[:3, :3] @ np.diag(scale)
    if p is not None:
        T[:3, 3] = p
    return T


def _color(rgba) -> int:
    return int(rgba[0] * 255) * 65536 + int(rgba[1] * 255) * 256 + int(rgba[2] * 255)


def _quaternion_xyzw(R: np.ndarray) -> list[float]:
    import pinocchio as pin

    return [float(x) for x in pin.Quaternion(np.asarray(R, dtype=float)).normalized().coeffs()]


_Y_TO_Z = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])  # meshcat cylinders run along y


def _arrow_transforms(arrow, k: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """Shaft and head transforms (unit meshcat cylinders) and visibility of an arrow at frame k."""
    vec = arrow.vector[k]
    length = float(np.linalg.norm(vec))
    visible = bool(arrow.visible[k]) and length > 1e-4
    head_length = min(0.35 * length, 4.0 * arrow.radius) if visible else 1e-4
    shaft_length = max(length - head_length, 1e-4)
    R = _align_z(vec)
    start = arrow.start[k]
    shaft = _transform(R, start + 0.5 * shaft_length * R[:, 2], scale=(arrow.radius, arrow.radius, shaft_length)) @ _Y_TO_Z
    head_radius = 2.4 * arrow.radius
    head = _transform(R, start + (shaft_length + 0.5 * head_length) * R[:, 2], scale=(head_radius, head_radius, head_length)) @ _Y_TO_Z
    return shaft, head, visible


def replay_html(scene: ReplayScene) -> str:
    """The replay page (a complete HTML document) of `scene`."""
    import warnings

    with warnings.catch_warnings():  # meshcat's ZMQ server module (unused here) imports a deprecated pyzmq loop
        warnings.simplefilter("ignore", DeprecationWarning)
        import meshcat
        import meshcat.geometry as mg
        from meshcat.animation import Animation
        from pinocchio.visualize import MeshcatVisualizer

    if not isinstance(scene, ReplayScene):
        raise TypeError(f"scene must be a hopopt.viz.scene.ReplayScene (got {type(scene).__name__})")
    window = RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    model = scene.robot.model
    visual_model = scene.geometry.pinocchio_geometry_model(model)
    viz = MeshcatVisualizer(model, None, visual_model)
    viz.initViewer(viewer=vis)
    viz.loadViewerModel(rootNodeName=ROBOT_PATH)
    vis["/Grid"].set_property("visible", False)
    vis["/Axes"].set_property("visible", False)
    vis["/Background"].set_property("top_color", [0.93, 0.95, 0.98])
    vis["/Background"].set_property("bottom_color", [0.80, 0.84, 0.90])
    # The default camera sits in meshcat's y-up "rotated" frame: world (x, y, z) is (x, z, -y) there.
    o = CAMERA_OFFSET
    vis["/Cameras/default/rotated/<object>"].set_property("position", [float(o[0]), float(o[2]), float(-o[1])])

    for mesh in scene.ground:
        vertices = mesh.vertices[mesh.triangles].reshape(-1, 3)  # unshared vertices: flat checker colours
        faces = np.arange(len(vertices), dtype=np.uint32).reshape(-1, 3)
        colors = np.repeat(mesh.colors, 3, axis=0)
        geometry = mg.TriangularMeshGeometry(vertices.astype(np.float32), faces, color=colors.astype(np.float32))
        vis[f"ground/{mesh.name}"].set_object(geometry, mg.MeshLambertMaterial(vertexColors=True, side=2))

    shaft = mg.Cylinder(1.0, 1.0)  # unit shaft, scaled per frame (meshcat cylinders run along y)
    head = mg.Cylinder(1.0, radiusTop=0.0, radiusBottom=1.0)
    y_to_z = _Y_TO_Z
    for arrow in scene.arrows:
        material = mg.MeshPhongMaterial(color=_color(arrow.rgba))
        vis[f"arrows/{arrow.name}/shaft"].set_object(shaft, material)
        vis[f"arrows/{arrow.name}/head"].set_object(head, material)
    for c, cone in enumerate(scene.cones):
        radius = cone.height * math.tan(cone.half_angle)
        # Apex at the touchdown point, opening along the normal: a cylinder whose bottom radius is 0.
        geometry = mg.Cylinder(cone.height, radiusTop=radius, radiusBottom=0.0)
        vis[f"cones/cone_{c}"].set_object(geometry, mg.MeshLambertMaterial(color=0xE0A020, opacity=0.35, transparent=True))
        T = _transform(_align_z(cone.axis), cone.apex + 0.5 * cone.height * cone.axis) @ y_to_z
        vis[f"cones/cone_{c}"].set_transform(T)
        vis[f"cones/cone_{c}"].set_property("visible", False)
    vis["target/disc"].set_object(mg.Cylinder(0.004, 0.035), mg.MeshLambertMaterial(color=0xC020C0))
    vis["target/disc"].set_transform(y_to_z)
    # CoM trace: chunks of the path, each shown from the frame where it starts.
    chunk = max(2, scene.n_frames // 60)
    chunks = []
    for c, first in enumerate(range(0, scene.n_frames - 1, chunk)):
        points = scene.com[first : min(scene.n_frames, first + chunk + 1)]
        vis[f"trace/seg_{c}"].set_object(mg.Line(mg.PointsGeometry(points.T.astype(np.float32)), mg.LineBasicMaterial(color=0x303030, linewidth=2)))
        vis[f"trace/seg_{c}"].set_property("visible", False)
        chunks.append(first)

    animation = Animation(default_framerate=scene.fps)
    for k in range(scene.n_frames):
        frame = animation.at_frame(vis, k)
        viz.viewer = frame  # MeshcatVisualizer.display writes the shape poses into the animation frame
        viz.display(scene.q_pin[k])
        for arrow in scene.arrows:
            shaft_T, head_T, visible = _arrow_transforms(arrow, k)
            frame[f"arrows/{arrow.name}/shaft"].set_transform(shaft_T)
            frame[f"arrows/{arrow.name}/head"].set_transform(head_T)
            frame[f"arrows/{arrow.name}"].set_property("visible", "boolean", visible)
        frame["target"].set_transform(_transform(None, scene.target[k] + [0.0, 0.0, 0.003]))
        frame["target"].set_property("visible", "boolean", bool(scene.target_visible[k]))
        for c, cone in enumerate(scene.cones):
            frame[f"cones/cone_{c}"].set_property("visible", "boolean", bool(cone.first <= k <= cone.last))
        for c, first in enumerate(chunks):
            frame[f"trace/seg_{c}"].set_property("visible", "boolean", bool(k >= first))
        frame["/Cameras/default"].set_transform(_transform(None, scene.camera_target[k]))
    viz.viewer = vis
    viz.display(scene.q_pin[0])
    for arrow in scene.arrows:
        shaft_T, head_T, visible = _arrow_transforms(arrow, 0)
        vis[f"arrows/{arrow.name}/shaft"].set_transform(shaft_T)
        vis[f"arrows/{arrow.name}/head"].set_transform(head_T)
        vis[f"arrows/{arrow.name}"].set_property("visible", visible)
    vis["target"].set_property("visible", bool(scene.target_visible[0]))
    vis["/Cameras/default"].set_transform(_transform(None, scene.camera_target[0]))
    vis.set_animation(animation, play=False, repetitions=1)

    commands = [base64.b64encode(c).decode("ascii") for c in window.commands]
    info = {
        "fps": scene.fps,
        "speed": scene.speed,
        "t": [round(float(x), 5) for x in scene.t],
        "stance": [int(x) for x in scene.stance],
        "frames": scene.n_frames,
        "duration": scene.duration,
        "robot": ROBOT_PATH,
    }
    return _page(scene.title, commands, info, scene.notes)


def write_replay_html(path: str | Path, scene: ReplayScene) -> Path:
    """Write `replay_html(scene)` to `path` atomically; returns the path."""
    return write_text_atomically(path, replay_html(scene))


def _viewer_source() -> str:
    import meshcat

    return (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text()


_STYLE = """
body { margin: 0; font: 14px/1.35 system-ui, -apple-system, "Segoe UI", sans-serif; }
#meshcat-pane { width: 100vw; height: 100vh; overflow: hidden; }
#hud { position: absolute; left: 12px; top: 12px; background: rgba(255,255,255,0.88); padding: 10px 12px;
       border-radius: 8px; box-shadow: 0 1px 6px rgba(0,0,0,0.18); width: 330px; }
#hud h1 { font-size: 14px; margin: 0 0 6px 0; font-weight: 600; }
#clock { font: 600 22px/1.2 ui-monospace, Menlo, Consolas, monospace; }
#phase { display: inline-block; margin-left: 10px; padding: 1px 8px; border-radius: 10px; color: white;
         font: 600 12px/1.6 system-ui, sans-serif; vertical-align: middle; }
#phase.stance { background: #c0392b; } #phase.flight { background: #2471a3; }
#controls { margin: 8px 0 4px 0; display: flex; gap: 8px; align-items: center; }
#slider { flex: 1; }
#legend { margin-top: 6px; font-size: 12px; color: #333; }
#legend span.swatch { display: inline-block; width: 10px; height: 10px; border-radius: 2px; margin: 0 4px 0 10px; }
#notes { margin-top: 4px; font-size: 11px; color: #7a4b00; }
"""

_SCRIPT = """
(function () {
  function decode(text) {
    var raw = atob(text), bytes = new Uint8Array(raw.length);
    for (var i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
    return bytes;
  }
  var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
  for (var i = 0; i < COMMANDS.length; i++) viewer.handle_command_bytearray(decode(COMMANDS[i]));
  var animator = viewer.animator, slider = document.getElementById("slider");
  var clock = document.getElementById("clock"), phase = document.getElementById("phase");
  var button = document.getElementById("play"), follow = document.getElementById("follow");
  slider.max = INFO.duration; slider.step = 1 / INFO.fps;
  var camera = viewer.scene_tree.find(["Cameras", "default"]).object;
  function cameraActions() { return animator.actions.filter(function (a) { return a.getRoot() === camera; }); }
  function frameOf(time) { return Math.max(0, Math.min(INFO.frames - 1, Math.round(time * INFO.fps))); }
  function show(time) {
    var k = frameOf(time);
    clock.textContent = "t = " + INFO.t[k].toFixed(3) + " s";
    var stance = INFO.stance[k] === 1;
    phase.textContent = stance ? "STANCE" : "FLIGHT";
    phase.className = stance ? "stance" : "flight";
    if (document.activeElement !== slider) slider.value = time;
  }
  function seek(time) { animator.seek(time); animator.display_progress(time); show(time); viewer.render(); }
  function play() {
    if (animator.time >= INFO.duration - 1e-9) { animator.reset(); }
    animator.play(); button.textContent = "pause";
  }
  function pause() { animator.pause(); button.textContent = "play"; }
  button.onclick = function () { if (animator.playing) pause(); else play(); };
  slider.oninput = function () { pause(); seek(parseFloat(slider.value)); };
  follow.onchange = function () { cameraActions().forEach(function (a) { a.enabled = follow.checked; }); seek(animator.time); };
  (function loop() {
    requestAnimationFrame(loop);
    show(animator.time);
    if (!animator.playing && button.textContent === "pause") button.textContent = "play";
  })();
  // meshcat loads a paused animation without starting its actions; start them once so seeking applies poses.
  animator.play(); animator.pause();
  window.hopoptReplay = {
    viewer: viewer, duration: INFO.duration, frames: INFO.frames, fps: INFO.fps,
    seek: function (t) { pause(); seek(t); }, play: play, pause: pause,
    screenBox: function (path) {
      var node = viewer.scene_tree.find(path.split("/").filter(function (s) { return s.length; }));
      var box = new MeshCat.THREE.Box3().setFromObject(node.object), corners = [];
      if (box.isEmpty()) return null;
      [box.min.x, box.max.x].forEach(function (x) { [box.min.y, box.max.y].forEach(function (y) {
        [box.min.z, box.max.z].forEach(function (z) { corners.push(new MeshCat.THREE.Vector3(x, y, z)); }); }); });
      var w = viewer.renderer.domElement.clientWidth, h = viewer.renderer.domElement.clientHeight;
      var xs = [], ys = [];
      corners.forEach(function (c) { c.project(viewer.camera); xs.push((c.x + 1) / 2 * w); ys.push((1 - c.y) / 2 * h); });
      return { left: Math.min.apply(null, xs), right: Math.max.apply(null, xs), top: Math.min.apply(null, ys), bottom: Math.max.apply(null, ys) };
    }
  };
  seek(0);
})();
"""


def _page(title: str, commands: list[str], info: dict, notes) -> str:
    legend = [
        ("#2673f2", "rotor thrust (30 cm at t_max)"),
        ("#e62626", "ground force (6 cm per m g)"),
        ("#e0a020", "friction cone at touchdown"),
        ("#c020c0", "Raibert touchdown target"),
        ("#f28c0d", "push"),
        ("#303030", "CoM trace"),
    ]
    legend_html = "".join(f'<span class="swatch" style="background:{c}"></span>{html_escape.escape(t)}' for c, t in legend)
    notes_html = "".join(f"<div>{html_escape.escape(n)}</div>" for n in notes)
    speed = f"{info['speed']:g}x real time"
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{html_escape.escape(title)}</title>
<style>{_STYLE}</style>
</head>
<body>
<div id="meshcat-pane"></div>
<div id="hud">
  <h1>{html_escape.escape(title)}</h1>
  <div><span id="clock">t = 0.000 s</span><span id="phase" class="flight">FLIGHT</span></div>
  <div id="controls"><button id="play">play</button><input id="slider" type="range" min="0" value="0">
    <label><input id="follow" type="checkbox" checked> follow</label></div>
  <div style="font-size:12px;color:#555">{html_escape.escape(speed)}, {info['frames']} frames</div>
  <div id="legend">{legend_html}</div>
  <div id="notes">{notes_html}</div>
</div>
<script>{_viewer_source()}</script>
<script>
var COMMANDS = {json.dumps(commands)};
var INFO = {json.dumps(info)};
{_SCRIPT}
</script>
</body>
</html>
"""
