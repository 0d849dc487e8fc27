"""The interactive session, driven headless: a scripted point-to-point constraint
pulls the end effector (what the GUI's mouse does) through Scene.gui_loop, the
same code path as the window; the push is detected, learned from and replanned."""

from __future__ import annotations

import numpy as np
import pytest

p = pytest.importorskip("pybullet")
sim = pytest.importorskip("corrigible.sim")


class _Dragged(sim.Scene):
    """Pulls the EE towards a point `offset` away, at most 25 N, between two step counts."""

    def __init__(self, *a, offset, drag=(200, 300), **kw):
        super().__init__(*a, **kw)
        self.offset, self.drag, self.n, self.cid = np.asarray(offset), drag, 0, None

    def step(self, force=None, link=None):
        self.n += 1
        if self.n == self.drag[0]:
            pivot = (self.ee_position() + self.offset).tolist()
            self.cid = p.createConstraint(
                self.body, self.ee_index, -1, -1, p.JOINT_POINT2POINT, [0, 0, 0], [0, 0, 0],
                pivot, physicsClientId=self.client,
            )  # fmt: skip
            p.changeConstraint(self.cid, maxForce=25.0, physicsClientId=self.client)
        if self.n == self.drag[1] and self.cid is not None:
            p.removeConstraint(self.cid, physicsClientId=self.client)
            self.cid = None
        return super().step(force, link)


@pytest.mark.parametrize(
    ("offset", "learns"),
    # Up, away from the vase below the path: the vase feature explains it. Sideways
    # at waypoint 8: no feature does (diagnosed missing, no teacher): no update.
    [([0.0, 0.0, 0.08], True), ([0.0, 0.08, 0.0], False)],
)
def test_a_drag_is_detected_learned_from_and_replanned(offset, learns):
    from corrigible import scenario as S
    from corrigible.interactive import Session

    sc = S.load("vase")
    objects = [sim.SceneObject(o.name, o.shape, o.test, o.size) for o in sc.objects]
    lines = []
    with _Dragged(sc.urdf, sc.ee_link, objects=objects, offset=offset) as scene:
        session = Session(sc, scene, out=lines.append)
        first = session.xi.copy()
        scene.reset(first[0])
        out = session.run(0.1, max_loops=1)
    assert len(session.steps) == 1, lines
    step = session.steps[0]
    assert np.linalg.norm(step.u_h) > 1.0
    assert step.plan_status in ("converged", "max_iterations", "stalled")
    assert "beta-hat" in lines[0] and "replan" in lines[0]
    if learns:
        assert step.decision != "missing" and step.gamma > 0
        assert step.theta_after != step.theta_before
        assert not np.allclose(out, first)
    else:
        assert step.decision == "missing" and step.gamma == 0.0
        assert step.theta_after == step.theta_before


def test_a_push_against_the_world_is_not_learned_from():
    from corrigible import scenario as S
    from corrigible.interactive import Session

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
