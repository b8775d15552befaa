"""The replay scene of one run: per-frame poses of every visual shape, arrows, markers, cones, ground and camera.

`load_run(run_dir)` reads a run folder written by `hopopt run` (`log.npz`,
`params.json`) and rebuilds the parameter set and the terrain the run used
(the scenario file named in the log, its height noise drawn from the run's
seed exactly as `hopopt.sim.simulate` draws it). `build_scene(run, fps,
speed)` samples the log at the playback frame rate and returns a
`ReplayScene`, the one description that the HTML writer (`viz.html`) and the
video renderer (`viz.video`) both draw. World frame W (z up), SI units.

What the scene holds, per frame k (sim time `t[k]`, playback time k / fps):

* the robot: `q_pin[k]` (the Pinocchio configuration), from the logged trunk
  pose (p, R) and hip angles q through `MultibodyRobot.assemble`, i.e. the
  foot from `Leg3RSR.fk(q)`, the knees from `Leg3RSR.knees(q)` and the
  passive joints that close the loops (for the SRB plant's massless leg and
  the multibody plant alike: the multibody plant's configuration is a
  function of its base pose and hip angles on the knee-outward branch);
  `shape_poses[k]` (n_shapes, 4, 4) the world pose of every shape of
  `hopopt.models.geometry` (cylinder axes along local z);
* arrows (`Arrow`, start (N, 3) and vector (N, 3) m, visibility): each
  rotor's thrust along R e_z from its propeller, `THRUST_ARROW_LENGTH` long
  at t_max; the ground force f_c on the foot in stance,
  `FORCE_ARROW_PER_WEIGHT` per m g; each push while it acts, its tip at the
  pushed body point, `PUSH_ARROW_PER_NEWTON`;
* the friction cone (`FrictionCone`) drawn at each touchdown, apex at the
  touchdown point, axis along the surface normal, half-angle atan(mu) of the
  patch, until liftoff;
* the Raibert touchdown target (`target`, visible in flight when the
  controller logs `diag_p_foot_des`): where the leg held at the target
  p_foot_des (body frame) meets the ground plane under the CoM;
* the CoM trace (`com` (N, 3) m, the `com` signal of the multibody plant, p
  for the SRB plant, whose p is the CoM);
* the ground (`GroundMesh` per patch): the patch surfaces over the region the
  run covers, checkered, with side walls at patch edges (height steps),
  coloured by kind (grass, wood, rigid floor);
* the camera target (`camera_target` (N, 3) m): the CoM, smoothed over
  `CAMERA_SMOOTHING` s, at a fixed height above the ground under it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from hopopt.models.geometry import RobotGeometry, robot_geometry
from hopopt.models.multibody import MultibodyRobot
from hopopt.params import Params, load, validate
from hopopt.sim.log import RunLog

__all__ = [
    "RunData",
    "Arrow",
    "FrictionCone",
    "GroundMesh",
    "ReplayScene",
    "load_run",
    "build_scene",
    "REQUIRED_SIGNALS",
    "THRUST_ARROW_LENGTH",
    "FORCE_ARROW_PER_WEIGHT",
    "PUSH_ARROW_PER_NEWTON",
]

REQUIRED_SIGNALS = ("t", "p", "R", "q", "thrust", "f_c", "foot", "contact_mode")
REQUIRED_META = ("plant", "seed")
THRUST_ARROW_LENGTH = 0.30  # m, arrow length of a rotor at t_max
FORCE_ARROW_PER_WEIGHT = 0.06  # m per m g of ground force (stance peaks at 6-8 m g)
PUSH_ARROW_PER_NEWTON = 0.006  # m/N
CONE_HEIGHT = 0.12  # m, drawn height of the friction cone
CAMERA_SMOOTHING = 0.6  # s, moving-average window of the camera target
CAMERA_HEIGHT = 0.40  # m, camera target above the ground under the CoM
GROUND_MARGIN = 0.9  # m, ground drawn beyond the region the robot covers
GROUND_CELL = 0.1  # m, checker cell
_MAX_CELLS = 70  # per axis and patch


@dataclass(frozen=True)
class RunData:
    """A run folder read back: the log, the parameters and terrain it used, its pushes (resolved), notes."""

    path: Path
    log: RunLog
    params: Params
    terrain: object  # hopopt.sim.contact.TerrainField
    pushes: tuple  # hopopt.sim.disturbances.Push (start s, duration s, force (3,) N W, point (3,) m B)
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class Arrow:
    """An animated arrow: start, vector (N, 3) m, world frame; visible (N,) bool; rgba; shaft radius m."""

    name: str
    start: np.ndarray
    vector: np.ndarray
    visible: np.ndarray
    rgba: tuple[float, float, float, float]
    radius: float


@dataclass(frozen=True)
class FrictionCone:
    """Friction cone of one stance: apex (3,) m and unit axis (3,) W, half-angle rad, height m, frames [first, last]."""

    apex: np.ndarray
    axis: np.ndarray
    half_angle: float
    height: float
    first: int
    last: int


@dataclass(frozen=True)
class GroundMesh:
    """One patch's surface: vertices (V, 3) m W, triangles (F, 3) ints, per-triangle colours (F, 3) in [0, 1]."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray


@dataclass(frozen=True)
class ReplayScene:
    """Everything a replay draws (see the module docstring); N frames at `fps` playback frames per second."""

    title: str
    fps: float
    speed: float
    t: np.ndarray  # (N,) s, sim time of each frame
    q_pin: np.ndarray  # (N, nq)
    geometry: RobotGeometry
    shape_poses: np.ndarray  # (N, n_shapes, 4, 4)
    arrows: tuple[Arrow, ...]
    cones: tuple[FrictionCone, ...]
    target: np.ndarray  # (N, 3) m
    target_visible: np.ndarray  # (N,) bool
    com: np.ndarray  # (N, 3) m
    stance: np.ndarray  # (N,) bool, plant in contact
    ground: tuple[GroundMesh, ...]
    camera_target: np.ndarray  # (N, 3) m
    robot: MultibodyRobot = field(repr=False)
    notes: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        """Playback duration, s."""
        return (self.n_frames - 1) / self.fps


# --------------------------------------------------------------------------- #
# Reading a run folder
# --------------------------------------------------------------------------- #


def _params_from_record(record: dict, where: Path) -> Params:
    """Params from the `params.json` that `hopopt run` writes beside the log."""
    data: dict = {}
    try:
        for dotted, entry in record["values"].items():
            section, name = dotted.split(".", 1)
            data.setdefault(section, {})[name] = {
                "value": entry["value"], "unit": entry["unit"], "source": entry["source"],
                "reason": f"as saved beside the run ({where.name})",
            }  # fmt: skip
    except (KeyError, TypeError, AttributeError, ValueError):
        raise ValueError(f"{where}: not a parameter record written by `hopopt run` (expected source and values)") from None
    return validate(data, f"{where}")


def _terrain_stream(seed: int) -> np.random.Generator:
    # The terrain is the first of the five streams `hopopt.sim.simulate` spawns from the seed.
    return np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(5)[0])


def load_run(run_dir: str | Path) -> RunData:
    """Read a run folder (`log.npz`, `params.json`); one-line ValueErrors for a folder that is not a run.

    Raises ValueError when the folder or its `log.npz` does not exist, when
    the log is from an older format (a required signal or metadata key is
    missing: `REQUIRED_SIGNALS`, `REQUIRED_META`) or unreadable.
    """
    from hopopt.sim.scenario import load_scenario

    path = Path(run_dir)
    if not path.exists():
        raise ValueError(f"{path}: no such run folder")
    log_path = path / "log.npz" if path.is_dir() else path
    if not log_path.is_file():
        raise ValueError(f"{path}: no log.npz in this folder (write one with `hopopt run`)")
    folder = log_path.parent
    try:
        log = RunLog.load(log_path)
    except (OSError, KeyError, ValueError, json.JSONDecodeError, TypeError) as err:
        raise ValueError(f"{log_path}: not a hopopt run log ({type(err).__name__}: {err})") from None
    missing = [name for name in REQUIRED_SIGNALS if name not in log]
    missing += [f"meta.{key}" for key in REQUIRED_META if key not in log.meta]
    if missing:
        raise ValueError(f"{log_path}: log from an older format (missing {', '.join(missing)}); re-run it with `hopopt run`")
    if len(log) < 2:
        raise ValueError(f"{log_path}: the log has {len(log)} tick(s); a replay needs at least 2")
    notes: list[str] = []
    params_path = folder / "params.json"
    if params_path.is_file():
        try:
            record = json.loads(params_path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{params_path}: not valid JSON ({err})") from None
        params = _params_from_record(record, params_path)
    else:
        source = log.meta.get("params_source")
        params = load(source if source and Path(source).is_file() else None)
        notes.append(f"no params.json beside the log: drawn with {params.source_path}")
    scenario_ref = log.meta.get("scenario_path")
    if not (scenario_ref and Path(scenario_ref).is_file()):
        scenario_ref = log.meta.get("scenario")
    if not scenario_ref:
        raise ValueError(f"{log_path}: log from an older format (no meta.scenario or meta.scenario_path); re-run it")
    scenario = load_scenario(scenario_ref)
    terrain = scenario.terrain.realize(_terrain_stream(log.meta["seed"]))
    pushes = scenario.disturbances(params).pushes
    return RunData(path=folder, log=log, params=params, terrain=terrain, pushes=tuple(pushes), notes=tuple(notes))


# --------------------------------------------------------------------------- #
# Building the scene
# --------------------------------------------------------------------------- #


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number (got {value!r})")
    return float(value)


def _patch_color(patch) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Checker colours of a patch, by its name, else by its law."""
    name = patch.name.lower()
    if "grass" in name or "lawn" in name:
        return (0.42, 0.62, 0.30), (0.36, 0.55, 0.26)
    if "wood" in name or "board" in name:
        return (0.66, 0.50, 0.32), (0.60, 0.44, 0.27)
    if patch.law.rigid:
        return (0.80, 0.80, 0.78), (0.70, 0.70, 0.68)
    return (0.60, 0.62, 0.50), (0.54, 0.56, 0.45)


def _ground(terrain, box: tuple[float, float, float, float]) -> tuple[GroundMesh, ...]:
    """Checkered meshes of every patch inside box = (x0, x1, y0, y1), with side walls at finite patch edges."""
    x0, x1, y0, y1 = box
    meshes = []
    base = None
    for index, patch in enumerate(terrain.patches):
        px0, px1 = max(x0, patch.x_range[0]), min(x1, patch.x_range[1])
        py0, py1 = max(y0, patch.y_range[0]), min(y1, patch.y_range[1])
        if px1 <= px0 or py1 <= py0:
            continue
        nx = int(min(_MAX_CELLS, max(1, math.ceil((px1 - px0) / GROUND_CELL))))
        ny = int(min(_MAX_CELLS, max(1, math.ceil((py1 - py0) / GROUND_CELL))))
        xs, ys = np.linspace(px0, px1, nx + 1), np.linspace(py0, py1, ny + 1)
        light, dark = _patch_color(patch)
        vertices, triangles, colors = [], [], []

        def height(x, y):
            # Earlier patches win where they overlap this one; draw only this patch's own points.
            return terrain.height(float(x), float(y), index)

        for i in range(nx):
            for j in range(ny):
                cx, cy = 0.5 * (xs[i] + xs[i + 1]), 0.5 * (ys[j] + ys[j + 1])
                if terrain.patch_index(cx, cy) != index:
                    continue
                k = len(vertices)
                for x, y in ((xs[i], ys[j]), (xs[i + 1], ys[j]), (xs[i + 1], ys[j + 1]), (xs[i], ys[j + 1])):
                    vertices.append((x, y, height(x, y)))
                triangles += [(k, k + 1, k + 2), (k, k + 2, k + 3)]
                c = light if (int(math.floor(cx / GROUND_CELL)) + int(math.floor(cy / GROUND_CELL))) % 2 == 0 else dark
                colors += [c, c]
        # Side walls along the finite edges of the patch rectangle (height steps).
        lows = [terrain.height(float(x), float(y), index) for x in xs for y in (ys[0], ys[-1])]
        base = min(lows) - 0.05 if base is None else min(base, min(lows) - 0.05)
        wall = tuple(0.75 * np.array(dark))
        edges = []
        if math.isfinite(patch.x_range[0]) and x0 <= patch.x_range[0] <= x1:
            edges.append([(patch.x_range[0], y) for y in ys])
        if math.isfinite(patch.x_range[1]) and x0 <= patch.x_range[1] <= x1:
            edges.append([(patch.x_range[1], y) for y in ys])
        if math.isfinite(patch.y_range[0]) and y0 <= patch.y_range[0] <= y1:
            edges.append([(x, patch.y_range[0]) for x in xs])
        if math.isfinite(patch.y_range[1]) and y0 <= patch.y_range[1] <= y1:
            edges.append([(x, patch.y_range[1]) for x in xs])
        for edge in edges:
            for (xa, ya), (xb, yb) in zip(edge[:-1], edge[1:]):
                k = len(vertices)
                za, zb = height(xa, ya), height(xb, yb)
                vertices += [(xa, ya, za), (xb, yb, zb), (xb, yb, base), (xa, ya, base)]
                triangles += [(k, k + 1, k + 2), (k, k + 2, k + 3)]
                colors += [wall, wall]
        if triangles:
            meshes.append(GroundMesh(patch.name, np.array(vertices), np.array(triangles, dtype=np.int32), np.array(colors)))
    return tuple(meshes)


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if window <= 1:
        return values.copy()
    kernel = np.ones(window) / window
    padded = np.pad(values, ((window // 2, window - 1 - window // 2), (0, 0)), mode="edge")
    return np.stack([np.convolve(padded[:, c], kernel, mode="valid") for c in range(values.shape[1])], axis=1)


def build_scene(
    run: RunData,
    fps: float = 30.0,
    speed: float = 1.0,
    start: float | None = None,
    end: float | None = None,
    follow: bool = True,
) -> ReplayScene:
    """Sample the run at `fps` playback frames per second, `speed` times real time (0.25: slow motion).

    start, end: sim-time window, s (default: the whole log). follow=False
    keeps the camera target fixed at the first frame's. Raises ValueError for
    a non-positive fps or speed and an empty window.
    """
    fps = _check_positive("fps", fps)
    speed = _check_positive("speed", speed)
    log, params = run.log, run.params
    t_log = np.asarray(log["t"], dtype=float)
    t0 = t_log[0] if start is None else float(start)
    t1 = t_log[-1] if end is None else float(end)
    t0, t1 = max(t0, t_log[0]), min(t1, t_log[-1])
    if not t1 > t0:
        raise ValueError(f"the time window [{start}, {end}] s holds no part of the log ({t_log[0]:.3f} to {t_log[-1]:.3f} s)")
    n = int(math.floor((t1 - t0) * fps / speed + 1e-9)) + 1
    t = t0 + np.arange(n) * speed / fps
    idx = np.clip(np.searchsorted(t_log, t - 1e-9), 0, len(t_log) - 1)

    robot = MultibodyRobot(params)
    geometry = robot_geometry(robot)
    model = robot.model
    visual_model = geometry.pinocchio_geometry_model(model)
    data, visual_data = model.createData(), visual_model.createData()
    p, R, q_hip = np.asarray(log["p"]), np.asarray(log["R"]), np.asarray(log["q"])
    q_pin = np.empty((n, model.nq))
    poses = np.empty((n, len(geometry.shapes), 4, 4))
    last = np.array(robot.q_reference)
    failed = 0
    for k, i in enumerate(idx):
        try:
            q = robot.assemble(q_hip[i], base_position=p[i], base_rotation=R[i])
        except ValueError:  # outside the workspace (a fall): keep the last leg, move the trunk
            q = last.copy()
            q[:7] = pin.SE3ToXYZQUAT(pin.SE3(R[i] / np.linalg.norm(R[i], axis=0), p[i]))
            failed += 1
        last = q
        q_pin[k] = q
        pin.forwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, visual_model, visual_data)
        for s in range(len(geometry.shapes)):
            poses[k, s] = visual_data.oMg[s].homogeneous
    notes = list(run.notes)
    if failed:
        notes.append(f"{failed} frame(s) with the leg outside the 3-RSR workspace: drawn with the last reachable leg")

    robot_params = params.robot
    stance = np.asarray(log["contact_mode"])[idx] != 0
    Rk, pk = R[idx], p[idx]
    arrows = []
    thrust = np.asarray(log["thrust"])[idx]
    lift = np.array([0.0, 0.0, 0.03])
    for r_i in range(3):
        start_pts = pk + np.einsum("nij,j->ni", Rk, np.asarray(robot_params.rotors.positions[r_i]) + lift)
        vec = Rk[:, :, 2] * (thrust[:, r_i] / robot_params.limits.t_max * THRUST_ARROW_LENGTH)[:, None]
        arrows.append(Arrow(f"thrust_{r_i + 1}", start_pts, vec, thrust[:, r_i] > 0.01 * robot_params.limits.t_max,
                            (0.15, 0.45, 0.95, 1.0), 0.006))  # fmt: skip
    f_c = np.asarray(log["f_c"])[idx]
    foot = np.asarray(log["foot"])[idx]
    arrows.append(Arrow("contact_force", foot, f_c / robot_params.weight * FORCE_ARROW_PER_WEIGHT,
                        stance & (np.linalg.norm(f_c, axis=1) > 1e-3 * robot_params.weight), (0.90, 0.15, 0.15, 1.0), 0.008))  # fmt: skip
    dt_frame = speed / fps
    for m, push in enumerate(run.pushes):
        point = pk + np.einsum("nij,j->ni", Rk, np.asarray(push.point))
        vec = np.tile(np.asarray(push.force) * PUSH_ARROW_PER_NEWTON, (n, 1))
        acting = (t + 0.5 * dt_frame > push.start) & (t - 0.5 * dt_frame < push.start + push.duration)
        arrows.append(Arrow(f"push_{m + 1}", point - vec, vec, acting, (0.95, 0.55, 0.05, 1.0), 0.009))

    cones = []
    touchdowns = [e for e in log.events if e.name == "touchdown"]
    liftoffs = sorted(e.t for e in log.events if e.name == "liftoff")
    patch_names = [pt.name for pt in run.terrain.patches]
    for event in touchdowns:
        if not (t[0] - dt_frame <= event.t <= t[-1]):
            continue
        apex = np.asarray(event.info.get("foot", foot[min(np.searchsorted(t, event.t), n - 1)]), dtype=float)
        name = event.info.get("patch")
        index = patch_names.index(name) if name in patch_names else run.terrain.patch_index(float(apex[0]), float(apex[1]))
        mu = run.terrain.patches[index].law.mu
        axis = run.terrain.normal(float(apex[0]), float(apex[1]), index)
        t_off = next((x for x in liftoffs if x > event.t), math.inf)
        first = int(np.searchsorted(t, event.t - 0.5 * dt_frame))
        last_frame = int(min(n - 1, np.searchsorted(t, t_off + 0.5 * dt_frame) - 1))
        if last_frame >= first:
            cones.append(FrictionCone(apex, axis, math.atan(mu), CONE_HEIGHT, first, last_frame))

    target = np.zeros((n, 3))
    target_visible = np.zeros(n, dtype=bool)
    if "diag_p_foot_des" in log:
        p_des = np.asarray(log["diag_p_foot_des"])[idx]
        direction = np.einsum("nij,nj->ni", Rk, p_des)
        for k in range(n):
            if stance[k] or not np.all(np.isfinite(direction[k])) or direction[k, 2] >= -1e-6:
                continue
            ground_z = run.terrain.height(float(pk[k, 0]), float(pk[k, 1]))
            s = (pk[k, 2] - ground_z) / -direction[k, 2]
            target[k] = pk[k] + s * direction[k]
            target[k, 2] = run.terrain.height(float(target[k, 0]), float(target[k, 1]))
            target_visible[k] = True

    com = np.asarray(log["com"])[idx] if "com" in log else pk.copy()
    xy = np.concatenate([pk[:, :2], foot[:, :2]])
    box = (xy[:, 0].min() - GROUND_MARGIN, xy[:, 0].max() + GROUND_MARGIN, xy[:, 1].min() - GROUND_MARGIN, xy[:, 1].max() + GROUND_MARGIN)
    ground = _ground(run.terrain, box)
    window = max(1, int(round(CAMERA_SMOOTHING / dt_frame)))
    target_xy = _smooth(com[:, :2], window) if follow else np.tile(com[0, :2], (n, 1))
    ground_under = np.array([run.terrain.height(float(x), float(y)) for x, y in target_xy])
    camera_target = np.column_stack([target_xy, ground_under + CAMERA_HEIGHT])
    meta = log.meta
    title = (f"{meta.get('scenario', '?')} · {meta.get('controller', '?')} on the {meta.get('plant', '?')} plant · "
             f"seed {meta.get('seed', '?')}")  # fmt: skip
    return ReplayScene(
        title=title, fps=fps, speed=speed, t=t, q_pin=q_pin, geometry=geometry, shape_poses=poses,
        arrows=tuple(arrows), cones=tuple(cones), target=target, target_visible=target_visible, com=com,
        stance=stance, ground=ground, camera_target=camera_target, robot=robot, notes=tuple(notes),
    )  # fmt: skip


def align_z(v: np.ndarray) -> np.ndarray:
    """A rotation taking e_z to the direction of v (identity for a zero vector)."""
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        return np.eye(3)
    z = v / norm
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])
