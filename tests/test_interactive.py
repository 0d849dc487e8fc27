"""The interactive session, driven headless through Scene.gui_loop, the same code
path as the window: scripted getMouseEvents()/getKeyboardEvents() tuples and a
synthetic camera stand in for the viewer. A mouse drag is a capped spring force
on the grabbed point (sensed as J^T F); a push is detected, learned from and
replanned; keys move an object (then diagnosed misaligned), reset and quit."""

from __future__ import annotations

import numpy as np
import pytest

p = pytest.importorskip("pybullet")
sim = pytest.importorskip("corrigible.sim")

from corrigible import scenario as S  # noqa: E402
from corrigible.errors import UnknownNameError  # noqa: E402
from corrigible.interactive import KEY_MAP, OBJECT_STEP, Controls, Session  # noqa: E402
from corrigible.runner import make_scene  # noqa: E402

SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
WIDTH = HEIGHT = 1000
FOV = 60.0
#: m per pixel at 1 m from the camera (1 m is where the cameras below stand).
M_PER_PIXEL = 2.0 * np.tan(np.radians(FOV / 2)) / WIDTH
PRESS, RELEASE = p.KEY_WAS_TRIGGERED | p.KEY_IS_DOWN, p.KEY_WAS_RELEASED


def camera(eye, target, up):
    """A getDebugVisualizerCamera() tuple as PyBullet builds it (horizontal and
    vertical span the 10 km far plane); view and projection are not used."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    forward = (target - eye) / np.linalg.norm(target - eye)
    hor = np.cross(forward, up)
    hor /= np.linalg.norm(hor)
    ver = np.cross(hor, forward)
    span = 2.0 * 10000.0 * np.tan(np.radians(FOV / 2))
    dist = float(np.linalg.norm(target - eye))
    zeros = (0.0,) * 16
    hor, ver = tuple(hor * span * WIDTH / HEIGHT), tuple(ver * span)
    return (WIDTH, HEIGHT, zeros, zeros, tuple(up), tuple(forward), hor, ver, 0.0, 0.0, dist,
            tuple(target))  # fmt: skip


#: Cameras 1 m from the end effector: from the +y side (mouse up = world +z) and
#: from above (mouse left = world +y).
SIDE = ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
ABOVE = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))


class _Viewer(sim.Scene):
    """A scene whose camera looks at the end effector from `look` (fixed at its
    first use) and whose events are scripted: {call number: (keys, mouse)}."""

    def __init__(self, *a, look=SIDE, script=None, **kw):
        super().__init__(*a, **kw)
        self.look, self.script, self.calls, self._camera = look, dict(script or {}), 0, None

    def camera(self):
        if self._camera is None:
            ee = self.ee_position()
            self._camera = camera(ee + self.look[0], ee, self.look[1])
        return self._camera

    def events(self):
        self.calls += 1
        return self.script.get(self.calls, ({}, []))


def drag_script(start, end, pixels):
    """A left press at the window's centre at call `start`, the mouse moved by
    `pixels` (dx, dy) over the next ten calls, the release at call `end`."""
    cx, cy = WIDTH / 2, HEIGHT / 2
    script = {start: ({}, [(2, cx, cy, 0, PRESS)])}
    for k in range(1, 11):
        script[start + k] = ({}, [(1, cx + pixels[0] * k / 10, cy + pixels[1] * k / 10, -1, 0)])
    script[end] = ({}, [(2, cx + pixels[0], cy + pixels[1], 0, RELEASE)])
    return script


def scene_objects(sc):
    return [sim.SceneObject(o.name, o.shape, o.test, o.size) for o in sc.objects]


def test_the_drag_force_is_a_spring_capped_at_max_drag_force():
    point = np.array([0.3, 0.2, 0.4])
    near = sim.drag_force(point, point + [0.0, 0.0, 0.05])
    assert np.allclose(near, [0.0, 0.0, sim.DRAG_STIFFNESS * 0.05])
    far = sim.drag_force(point, point + [3.0, -4.0, 0.0])  # 5 m away
    assert np.linalg.norm(far) == pytest.approx(sim.MAX_DRAG_FORCE, rel=1e-12)
    assert np.allclose(far / np.linalg.norm(far), [0.6, -0.8, 0.0])
    assert np.array_equal(sim.drag_force(point, point), np.zeros(3))


def test_mouse_events_become_grab_drag_release():
    events = [
        (1, 10, 10, -1, 0),  # a move before any press: the viewer's
        (2, 20, 30, 2, PRESS),  # the right button: the viewer's
        (2, 40, 50, 0, PRESS),
        (1, 41, 52, -1, 0),
        (1, 45, 60, -1, 0),
        (2, 45, 60, 0, RELEASE),
        (1, 80, 80, -1, 0),
    ]
    assert sim.mouse_actions(events) == [
        ("grab", 40.0, 50.0),
        ("drag", 45.0, 60.0),
        ("release",),
    ]
    # Held from an earlier call: moves drag.
    assert sim.mouse_actions([(1, 5, 6, -1, 0)], dragging=True) == [("drag", 5.0, 6.0)]


def test_the_mouse_ray_goes_through_the_pixel():
    cam = camera([1.0, 1.0, 1.0], [0.0, 0.0, 0.0], (0.0, 0.0, 1.0))
    a, b = sim.mouse_ray(cam, WIDTH / 2, HEIGHT / 2)
    assert np.allclose(a, [1.0, 1.0, 1.0])
    d = (b - a) / np.linalg.norm(b - a)
    assert np.allclose(d, -np.ones(3) / np.sqrt(3))
    # 100 pixels right of the centre, at 1 m depth: 100 * M_PER_PIXEL sideways.
    cam = camera([0.0, 1.0, 0.0], [0.0, 0.0, 0.0], (0.0, 0.0, 1.0))
    a, b = sim.mouse_ray(cam, WIDTH / 2 + 100, HEIGHT / 2)
    at = a + (b - a) / abs((b - a)[1])  # where the ray crosses y = 0
    assert np.allclose(at, [-100 * M_PER_PIXEL, 0.0, 0.0])
    with pytest.raises(sim.ParameterError):
        sim.mouse_ray((0, 0, *cam[2:]), 1, 1)


def test_a_capped_drag_is_sensed_as_j_transpose_f():
    with _Viewer(look=ABOVE) as scene:
        scene.reset(SEED)
        # Press on the arm below the camera, then pull 1000 pixels (1.15 m) away:
        # the spring asks for ~350 N, the cap allows 30.
        centre = (WIDTH / 2, HEIGHT / 2)
        scene.handle_mouse([(2, *centre, 0, PRESS)])
        drag = scene.drag
        assert drag is not None, "the ray from above the hand missed the arm"
        names = {i: n for n, i in scene.link_index.items()}
        link = names[drag.link]
        scene.handle_mouse([(1, centre[0] + 1000, centre[1], -1, 0)])
        raw, model = [], []

        def record(info):
            assert np.linalg.norm(drag.force) == pytest.approx(sim.MAX_DRAG_FORCE, rel=1e-9)
            raw.append(info.tau_raw)
            model.append(scene.point_torque(drag.force, drag.point, link))

        scene.execute(np.array([SEED, SEED]), 0.25, on_step=record, reset=False)
        raw, model = np.mean(raw[-30:], axis=0), np.mean(model[-30:], axis=0)
        assert np.linalg.norm(model) > 2.0  # above the dead band: a real test
        assert np.linalg.norm(raw - model) / np.linalg.norm(model) < 0.05
        scene.handle_mouse([(2, centre[0] + 1000, centre[1], 0, RELEASE)])
        assert scene.drag is None
        # Released: no force, nothing sensed.
        scene.execute(np.array([SEED, SEED]), 0.25, reset=False)
        assert np.linalg.norm(scene.external_torque(dead_band=False)) < 1e-3


@pytest.mark.parametrize(
    ("look", "pixels", "learns"),
    # Up (8 cm), away from the vase below the path: the vase feature explains it.
    # Sideways (+y 8 cm) at waypoint 8: no feature does (diagnosed missing, no
    # teacher): no update.
    [(SIDE, (0, -0.08 / M_PER_PIXEL), True), (ABOVE, (-0.08 / M_PER_PIXEL, 0), False)],
)
def test_a_mouse_drag_is_detected_learned_from_and_replanned(look, pixels, learns):
    sc = S.load("vase")
    lines = []
    script = drag_script(200, 300, pixels)
    with _Viewer(sc.urdf, sc.ee_link, objects=scene_objects(sc), look=look, script=script) as scene:
        session = Session(sc, scene, out=lines.append)
        first = session.xi.copy()
        scene.reset(first[0])
        out = session.run(0.1, max_loops=1, events=scene.events)
    assert lines[0].startswith("keys: ") and KEY_MAP[0] in lines[0]
    assert len(session.steps) == 1, lines
    step = session.steps[0]
    assert np.linalg.norm(step.u_h) > 1.0
    assert step.plan_status in ("converged", "max_iterations", "stalled")
    assert "beta-hat" in lines[1] and "replan" in lines[1]
    if learns:
        assert step.decision != "missing" and step.gamma > 0
        assert step.theta_after != step.theta_before
        assert not np.allclose(out, first)
    else:
        assert step.decision == "missing" and step.gamma == 0.0
        assert step.theta_after == step.theta_before


def test_a_push_against_the_world_is_not_learned_from():
    sc = S.load("vase")
    lines = []
    with sim.Scene(sc.urdf, sc.ee_link) as scene:
        session = Session(sc, scene, out=lines.append)
        theta = session.learner.theta.copy()
        # What gui_loop's detector reports after steps in contact with the table.
        det = sim._PushDetector(1, 1)
        q = session.xi[5]
        for k in range(3):
            info = sim.StepInfo(
                k, 0.0, q, q * 0, q[:3], q + 1, q + 1, False, 5, [("table", "panda_hand", 40.0)]
            )
            det(info)
        scene.last_push_sensing = det.sensing(scene)
        assert not scene.last_push_sensing["usable"]
        assert session.on_push(5, np.ones(7)) is None
    assert session.steps == [] and len(session.rejected) == 1
    assert np.array_equal(session.learner.theta, theta)
    assert "table" in lines[-1] and "not learned from" in lines[-1]


def test_controls_turn_key_presses_into_actions():
    c = Controls(["laptop", "vase"])
    assert c({ord("j"): p.KEY_IS_DOWN}) == []  # held, not newly pressed
    assert c({ord("n"): PRESS}) == [("select", "vase")]
    (move,) = c({p.B3G_UP_ARROW: PRESS})
    assert move[:2] == ("move", "vase") and np.allclose(move[2], [OBJECT_STEP, 0.0, 0.0])
    (move,) = c({ord("o"): PRESS})
    assert np.allclose(move[2], [0.0, 0.0, -OBJECT_STEP])
    assert c({ord("n"): PRESS}) == [("select", "laptop")]  # wraps around
    assert c({ord("r"): PRESS, ord("q"): PRESS}) == [("reset",), ("quit",)]
    assert c({ord("x"): PRESS}) == []


def _push_away_from(scene, session, obj, index=8, newtons=25.0):
    """A scripted 25 N push of the EE at waypoint `index`, away from `obj`, felt
    by the simulated sensor; handed to the session as gui_loop would (read at
    the waypoint)."""
    ee = scene.robot.fk(session.xi[index])
    d = ee - scene.object_position(obj)
    ex = scene.execute(session.xi, 0.1, push=sim.Push(index, newtons * d / np.linalg.norm(d), 0.3))
    scene.last_push_sensing = ex.sensing
    return session.on_push(index, ex.u_h_at_waypoint)


def test_an_object_moved_by_keys_is_seen_moved_and_the_next_push_is_misaligned():
    sc = S.load("vase")
    lines = []
    with make_scene(sc) as scene:
        session = Session(sc, scene, out=lines.append)
        vase0 = scene.object_position("vase")
        trained = np.asarray(session.learner.feature_set.objects["vase"]).copy()
        assert session.on_keys({ord("n"): PRESS}) is None  # laptop -> vase
        assert lines[-1].startswith("selected vase")
        for _ in range(10):  # 10 x 2 cm to the robot's left, beside the path
            plan = session.on_keys({ord("j"): PRESS})
            assert plan is not None and plan.shape == session.xi.shape
        moved = vase0 + [0.0, 10 * OBJECT_STEP, 0.0]
        assert np.allclose(scene.object_position("vase"), moved)
        assert np.allclose(session.diagnoser.objects_now["vase"], moved)
        assert np.allclose(session.positions["vase"], moved)
        # The robot's feature still reads the vase where training saw it.
        assert np.allclose(session.learner.feature_set.objects["vase"], trained)
        assert "moved vase" in lines[-1]
        _push_away_from(scene, session, "vase")
        step = session.steps[-1]
        assert step.decision == "misaligned", lines[-1]
        assert "vase" in step.extra["realigned"]

    # The same push without the move: nothing moved, so not a misalignment.
    with make_scene(sc) as scene:
        session = Session(sc, scene, out=lines.append)
        scene.move_object("vase", moved)  # only to aim the push the same way
        _push_away_from(scene, session, "vase")
        assert session.steps[-1].decision != "misaligned"


def test_move_object_refuses_an_unknown_name_and_a_bad_delta():
    sc = S.load("vase")
    with make_scene(sc) as scene:
        session = Session(sc, scene, out=lambda s: None)
        with pytest.raises(UnknownNameError, match="teapot"):
            session.move_object("teapot", [0.0, 0.0, 0.1])
        with pytest.raises(sim.ParameterError, match="delta"):
            session.move_object("vase", [0.0, 0.1])


def test_reset_restores_the_weights_features_plan_and_objects():
    sc = S.load("vase")
    lines = []
    with make_scene(sc) as scene:
        session = Session(sc, scene, out=lines.append)
        theta0 = session.learner.theta.copy()
        names0 = list(session.learner.feature_set.names)
        xi0 = session.xi.copy()
        vase0 = scene.object_position("vase")
        session.on_keys({ord("n"): PRESS})
        for _ in range(10):
            session.on_keys({ord("j"): PRESS})
        _push_away_from(scene, session, "vase")
        assert not np.array_equal(session.learner.theta, theta0)  # it learned
        plan = session.on_keys({ord("r"): PRESS})
        assert lines[-1].startswith("reset")
        assert np.array_equal(session.learner.theta, theta0)
        assert list(session.learner.feature_set.names) == names0
        assert np.allclose(plan, xi0) and np.allclose(session.xi, xi0)
        assert np.allclose(scene.object_position("vase"), vase0)
        assert np.allclose(session.diagnoser.objects_now["vase"], vase0)
        assert session.diagnoser.done == {} and session.history == []


def test_q_ends_the_loop():
    sc = S.load("vase")
    lines = []
    quit_at = 150
    with _Viewer(sc.urdf, sc.ee_link, objects=scene_objects(sc), script={}) as scene:
        session = Session(sc, scene, out=lines.append)
        scene.reset(session.xi[0])
        scene.script[quit_at] = ({ord("q"): PRESS}, [])
        # No max_loops: only the key can end it.
        session.run(0.1, events=scene.events)
        assert scene.calls == quit_at
    assert lines[-1] == "quit"


def test_a_key_move_in_the_loop_switches_to_the_replan():
    sc = S.load("vase")
    lines = []
    script = {50: ({ord("n"): PRESS}, [])}
    for k in range(10):
        script[60 + k] = ({ord("j"): PRESS}, [])
    with _Viewer(sc.urdf, sc.ee_link, objects=scene_objects(sc), script=script) as scene:
        session = Session(sc, scene, out=lines.append)
        scene.reset(session.xi[0])
        out = session.run(0.1, max_loops=1, events=scene.events)
        assert np.array_equal(out, session.xi)
        assert np.allclose(
            scene.object_position("vase"), np.add(sc.positions("test")["vase"], [0, 0.2, 0])
        )
    assert sum(line.startswith("moved vase") for line in lines) == 10
