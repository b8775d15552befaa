"""Replays of a run: the scene from a log (`scene`), a self-contained MeshCat HTML page (`html`), MP4/GIF video (`video`).

Reads run logs, the parameter set saved beside them, the scenario's terrain
and the robot's geometry model (`hopopt.models.geometry`); imports no
controller.
"""

from hopopt.viz.scene import ReplayScene, RunData, build_scene, load_run

__all__ = ["ReplayScene", "RunData", "build_scene", "load_run"]
