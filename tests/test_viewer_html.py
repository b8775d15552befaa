"""The HTML replay: built from real runs, drawn where the kinematics put the robot, and checked in headless Chromium."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from hopopt.cli import main as cli_main
from hopopt.sim.log import RunLog
from hopopt.viz.html import write_replay_html
from hopopt.viz.scene import build_scene, load_run

from export_helpers import short_run

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def indoor(tmp_path_factory):
    return short_run(tmp_path_factory.mktemp("indoor"), "indoor", "srb", duration=1.2)


@pytest.fixture(scope="module")
def push_multibody(tmp_path_factory):
    return short_run(tmp_path_factory.mktemp("push_mb"), "push", "multibody", duration=0.6)


@pytest.mark.parametrize("which", ["indoor", "push_multibody"])
def test_scene_places_foot_and_knees_where_the_run_had_them(which, request):
    run = load_run(request.getfixturevalue(which))
    scene = build_scene(run, fps=20)
    log = run.log
    idx = np.clip(np.searchsorted(log["t"], scene.t - 1e-9), 0, len(log) - 1)
    names = [s.name for s in scene.geometry.shapes]
    foot = scene.shape_poses[:, names.index("foot"), :3, 3]
    # SRB: foot = p + R fk(q) exactly; multibody: the plant's configuration, closed to 1e-9 m.
    assert np.max(np.abs(foot - log["foot"][idx])) < 1e-6
    leg = scene.robot.leg
    for k in (0, len(idx) // 2, len(idx) - 1):
        i = idx[k]
        knees = log["p"][i] + leg.knees(log["q"][i]) @ log["R"][i].T
        for c in range(3):
            assert np.allclose(scene.shape_poses[k, names.index(f"knee_{c + 1}"), :3, 3], knees[c], atol=1e-9)
    assert scene.stance.any() and (~scene.stance).any()
    assert len(scene.cones) >= 1 and all(np.isclose(np.linalg.norm(c.axis), 1.0) for c in scene.cones)
    contact = [a for a in scene.arrows if a.name == "contact_force"][0]
    assert not contact.visible[~scene.stance].any()
    assert scene.target_visible.any() and not scene.target_visible[scene.stance].any()
    if which == "push_multibody":
        assert {a.name for a in scene.arrows} >= {"push_1", "push_2"}


def test_bad_run_folders_and_speeds_are_one_line_errors(tmp_path, indoor, capsys):
    with pytest.raises(ValueError, match="no log.npz"):
        load_run(tmp_path)
    old = tmp_path / "old"
    log = RunLog.load(indoor)
    signals = {name: log[name] for name in log.names if name != "contact_mode"}
    RunLog(signals, log.events, log.meta).save(old)
    with pytest.raises(ValueError, match="older format .*contact_mode"):
        load_run(old)
    with pytest.raises(ValueError, match="speed"):
        build_scene(load_run(indoor), speed=0.0)
    for argv in (["animate", str(tmp_path / "none")], ["animate", str(indoor), "--speed", "-2"], ["animate", str(old)]):
        assert cli_main(argv) == 1
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1


def test_cli_animate_writes_the_html_replay(indoor, tmp_path):
    out = tmp_path / "replay.html"
    assert cli_main(["animate", str(indoor), "--out", str(out), "--speed", "0.5", "--fps", "10"]) == 0
    text = out.read_text()
    assert "MeshCat.Viewer" in text and "hopoptReplay" in text
    assert "http://" not in text.split("<script>", 1)[0] and "fetch(" not in text.split("var COMMANDS", 1)[1]


def test_replay_page_in_headless_chromium(indoor, tmp_path):
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail("/usr/bin/chromium is missing (.ci/run installs Debian's chromium)")
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)")
    import playwright.sync_api as playwright  # a test dependency: never skipped
    page_path = write_replay_html(tmp_path / "replay.html", build_scene(load_run(indoor), fps=15))
    url = page_path.resolve().as_uri()
    problems, requests = [], []
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 800, "height": 600})
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(url)
            page.wait_for_function("window.hopoptReplay !== undefined")
            shots, boxes = {}, {}
            duration = page.evaluate("hopoptReplay.duration")
            for name, t in (("start", 0.0), ("end", duration)):
                page.evaluate(f"hopoptReplay.seek({t})")
                page.wait_for_timeout(200)
                boxes[name] = page.evaluate("hopoptReplay.screenBox('meshcat/robot/visuals')")
                shots[name] = page.screenshot(type="png")
            page.evaluate("hopoptReplay.viewer.scene_tree.find(['meshcat', 'robot']).object.visible = false; hopoptReplay.seek(hopoptReplay.duration)")
            page.wait_for_timeout(200)
            shots["hidden"] = page.screenshot(type="png")
            clock = page.inner_text("#clock")
        finally:
            browser.close()
    assert problems == []
    assert requests == [url]  # the page itself, nothing else
    assert clock.startswith("t = ")
    import imageio.v3 as iio

    images = {k: iio.imread(v)[:, :, :3].astype(int) for k, v in shots.items()}
    left = int(max(0, min(b["left"] for b in boxes.values())))
    right = int(min(800, max(b["right"] for b in boxes.values())))
    top = int(max(0, min(b["top"] for b in boxes.values())))
    bottom = int(min(600, max(b["bottom"] for b in boxes.values())))
    assert right - left > 20 and bottom - top > 40  # the robot is on screen

    def changed(a, b):
        region = np.abs(images[a] - images[b])[top:bottom, left:right].max(axis=2) > 30
        return region.mean()

    assert changed("end", "hidden") > 0.02  # the robot is drawn in its region
    assert changed("start", "end") > 0.02  # and it moved between the start and the end of the run
