"""Sensing that separates the human from the world (corrigible.sim).

The torque estimate ID - tau_motor feels every external force: the human's, the
table's and the objects' contact forces, and a joint limit's reaction. The scene
removes the contact torques it can compute (PyBullet's contact points through
their Jacobians) and flags pushes during which the arm touched the world or a
joint sat at a limit; those are not learned from (loop.algorithm1).

Measured when written (pybullet 3.2.7, Panda): a 25 N push with a box 3 cm
under the path (5 cm at its closest during the push), no contact: u_H vs J^T F
2e-9 relative. Fingers 1 mm into a box, 30 N down: raw estimate 177 % off
J^T F (14.4 against 18.5 Nm), with the contact torque removed 1.4 %; other
forces gave 5-9 % at 1 mm and 31-83 % at 5 mm of penetration (150 N contact
forces), hence the flag. panda_joint4 0.03 rad inside its limit: 3e-8; at the
limit: 59 % off, and 7.0 Nm with no push at all.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

p = pytest.importorskip("pybullet")
sim = pytest.importorskip("corrigible.sim")

DOWN = np.diag([1.0, -1.0, -1.0])
SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
REL_TOL = 0.05


def rel_err(est, ref) -> float:
    return float(np.linalg.norm(est - ref) / np.linalg.norm(ref))


def _line(robot, a, b, n=20):
    qa = robot.ik(a, SEED, orientation=DOWN)
    qb = robot.ik(b, qa, orientation=DOWN)
    return np.linspace(qa, qb, n)


def test_an_object_near_the_path_leaves_the_estimate_alone():
    with sim.Scene() as scene:
        xi = _line(scene.robot, [0.4, -0.2, 0.15], [0.6, 0.2, 0.15])
        # A box 3 cm under the fingers half way along the path.
        mid = scene.closest(xi[10])["table"][0]
        top = mid - 0.03
        block = sim.SceneObject("block", "box", (0.5, 0.0, top - 0.04), (0.05, 0.05, 0.04))
        scene.add_object(block)
        ex = scene.execute(xi, 0.1, push=sim.Push(8, [0.0, 0.0, -25.0], 0.3))
        assert ex.sensing["usable"], ex.sensing
        assert ex.sensing["contacts"] == [] and ex.sensing["joints_at_limit"] == []
        assert rel_err(ex.u_h, ex.u_h_model) < REL_TOL


def test_a_contact_during_a_push_is_removed_and_flagged():
    with sim.Scene() as scene:
        r = scene.robot
        q = r.ik([0.5, 0.1, 0.10], SEED, orientation=DOWN)
        gap = scene.closest(q)["table"][0]
        # The fingers rest 1 mm into a block.
        scene.add_object(
            sim.SceneObject("block", "box", (0.5, 0.1, gap + 0.001 - 0.04), (0.05, 0.05, 0.04))
        )
        ex = scene.execute(np.array([q, q]), 0.1, push=sim.Push(0, [0.0, 0.0, -30.0], 0.5))
        s = ex.sensing
        assert not s["usable"]
        assert {c["obstacle"] for c in s["contacts"]} == {"block"}
        assert any("block" in reason for reason in s["reasons"])
        raw = ex.tau_raw[ex.push_mask].mean(axis=0)
        # The raw estimate is far from the human's push, the corrected one near.
        assert rel_err(raw, ex.u_h_model) > 0.5
        assert rel_err(ex.u_h, ex.u_h_model) < 0.1


def test_near_a_joint_limit_the_estimate_holds_and_at_it_the_push_is_flagged():
    with sim.Scene() as scene:
        r = scene.robot
        lo, hi = r.joint_limits().T
        near = SEED.copy()
        near[3] = hi[3] - 0.03  # panda_joint4, 3 cm (rad) inside its upper limit
        ex = scene.execute(np.array([near, near]), 0.1, push=sim.Push(0, [10.0, 0.0, -10.0], 0.3))
        assert ex.sensing["usable"], ex.sensing
        assert rel_err(ex.u_h, ex.u_h_model) < REL_TOL
        at = SEED.copy()
        at[3] = hi[3]
        ex = scene.execute(np.array([at, at]), 0.1, push=sim.Push(0, [10.0, 0.0, -10.0], 0.3))
        assert not ex.sensing["usable"]
        assert ex.sensing["joints_at_limit"] == ["panda_joint4"]
        assert "panda_joint4" in ex.sensing["reasons"][0]


def test_a_limit_the_force_estimate_cannot_feel_leaves_a_force_push_usable():
    """The iiwa's last joint turns about the end effector's own axis: its J_v
    column is 0, so its limit's reaction (on that joint alone) cannot bend the
    least-squares force behind the sensed torques. The limit is reported, the
    push stays usable, and the force is the human's."""
    with sim.Scene("kuka_iiwa/model.urdf", "lbr_iiwa_link_7") as scene:
        r = scene.robot
        lo, hi = r.joint_limits().T
        q = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, hi[6]])
        assert np.linalg.norm(r.jacobian(q)[:3, 6]) < 1e-12
        force = np.array([10.0, 0.0, -10.0])
        ex = scene.execute(np.array([q, q]), 0.1, push=sim.Push(0, force, 0.3))
        assert ex.sensing["joints_at_limit"] == [r.joint_names[6]]
        assert ex.sensing["usable"] and ex.sensing["reasons"] == [], ex.sensing
        assert rel_err(ex.force, force) < REL_TOL
        # A limit the estimate does feel (the elbow) still makes it unusable.
        at = q.copy()
        at[3] = hi[3]
        ex = scene.execute(np.array([at, at]), 0.1, push=sim.Push(0, force, 0.3))
        assert not ex.sensing["usable"]
        assert r.joint_names[3] in ex.sensing["joints_at_limit"]


def test_the_loop_does_not_learn_from_a_flagged_push():
    import corrigible
    from corrigible import Deformation
    from corrigible.loop import Learner, algorithm1

    robot = corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
    proximity = corrigible.features.Proximity("o", "o", 0.15)
    fs = corrigible.FeatureSet(robot, [proximity], {"o": [0.5, 0.0, 0.1]})
    learner = Learner(fs, [1.0], Deformation(10, 0.05, window=3))
    qa = robot.ik([0.4, -0.2, 0.2], SEED, orientation=DOWN)
    qb = robot.ik([0.6, 0.2, 0.2], qa, orientation=DOWN)

    class Human:
        def choose_index(self, xi, deformation):
            return 3

        def correct(self, xi, deformation, index):
            return SimpleNamespace(u=np.ones(7), force=None, index=index)

        def true_cost(self, xi):
            return 0.0

    flagged = {"usable": False, "reasons": ["panda_link7 touched table"]}
    r = algorithm1(learner, Human(), qa, qb, 10, 2, execute=lambda xi, push: (push.u, flagged))
    assert r.corrections == []
    assert [x["sensing"] for x in r.extra["rejected_pushes"]] == [flagged, flagged]
    assert learner.theta.tolist() == [1.0]
