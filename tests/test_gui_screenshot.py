"""The GUI under a virtual display (issue 12): the window shows the arm and the
drawn plan. Runs where Xvfb is installed (`.ci/run` installs it when it can,
`apt-get install xvfb` elsewhere) and is skipped otherwise, except under
`.ci/run` with Xvfb present, where a skip would hide a broken GUI and fails.

The GUI runs in a child process on its own X display, so it never shares a
PyBullet client with the headless tests. The plan is read off a grab of the
X screen (debug lines are drawn by the viewer only, not by getCameraImage);
the arm off the viewer camera's segmentation mask.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

#: Set by .ci/run where Xvfb is installed: then nothing may skip this test.
REQUIRED = os.environ.get("CORRIGIBLE_REQUIRE_GUI_TEST") == "1"


def _unavailable(why: str):
    if REQUIRED:
        pytest.fail(f"the GUI test is required here (CORRIGIBLE_REQUIRE_GUI_TEST=1) but {why}")
    pytest.skip(why)


CHILD = r"""
import json, os, sys, time
import numpy as np
from PIL import ImageGrab
from corrigible import runner, scenario as S

sc = S.load("vase")
scene = runner.make_scene(sc, gui=True)
p = scene._p
p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=scene.client)
learner = runner.make_learner(sc, scene.robot)
start, goal = S.endpoints(sc, scene.robot)
xi = learner.plan(start, goal, sc.waypoints).xi
scene.reset(xi[len(xi) // 2])
ee = np.array([scene.robot.fk(q) for q in xi])
target = ee.mean(axis=0).tolist()
p.resetDebugVisualizerCamera(1.3, 50, -35, target, physicsClientId=scene.client)


def shot():
    for _ in range(20):  # let the viewer thread render what was just added
        p.stepSimulation(physicsClientId=scene.client)
        time.sleep(0.03)
    img = np.asarray(ImageGrab.grab(xdisplay=os.environ["DISPLAY"]))[:, :, :3].astype(int)
    r, g, b = img[:, :, 0], img[:, :, 1], img[:, :, 2]
    return int(((r > 200) & (g < 60) & (b > 200)).sum())  # the plan's magenta


before = shot()
scene.draw_path(xi, (1.0, 0.0, 1.0), 6.0)
after = shot()
cam = p.getDebugVisualizerCamera(physicsClientId=scene.client)
w, h, _, _, seg = p.getCameraImage(
    320, 240, cam[2], cam[3], renderer=p.ER_BULLET_HARDWARE_OPENGL, physicsClientId=scene.client
)
arm = int((np.reshape(seg, (h, w)) == scene.body).sum())
scene.close()
print("RESULT " + json.dumps({"before": before, "after": after, "arm": arm}))
"""


@pytest.fixture
def display():
    """A fresh Xvfb display, stopped after the test."""
    if shutil.which("Xvfb") is None:
        _unavailable("Xvfb is not installed")
    for n in range(91, 120):
        if os.path.exists(f"/tmp/.X11-unix/X{n}") or os.path.exists(f"/tmp/.X{n}-lock"):
            continue
        proc = subprocess.Popen(
            ["Xvfb", f":{n}", "-screen", "0", "800x600x24", "-nolisten", "tcp"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(50):
            if os.path.exists(f"/tmp/.X11-unix/X{n}"):
                break
            time.sleep(0.1)
        if proc.poll() is None:
            yield f":{n}"
            proc.terminate()
            proc.wait(10)
            return
    _unavailable("no free X display number for Xvfb")


def test_the_window_shows_the_arm_and_the_drawn_plan(display):
    try:
        from PIL import ImageGrab  # noqa: F401
    except ImportError:
        _unavailable("Pillow's ImageGrab is not installed")
    env = {**os.environ, "DISPLAY": display}
    run = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=240
    )
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stderr[-2000:]
    got = json.loads(lines[-1][len("RESULT ") :])
    # Nothing of the plan's colour before it is drawn; a visible path after.
    assert got["before"] < 20, got
    assert got["after"] > 200, got
    # The arm fills a real part of the viewer's image.
    assert got["arm"] > 500, got
