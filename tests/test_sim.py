"""The PyBullet layer: torque sensing, plan execution, pushes, objects. Headless (DIRECT).

Measured when written (pybullet 3.2.7, time step 1/240 s, 200 solver iterations):

* hold_and_push vs J^T F, Panda, 6 configurations x 4 forces of 10-38 N:
  worst relative error 8e-5, median 1e-5 (the 5 % bound is far away); KUKA
  1e-5. With no force the raw estimate is ~1e-13 Nm and reads exactly 0 after
  the dead band. It is this close because the inverse-dynamics model *is* the
  simulated arm (no damping or friction in the simulation); a real arm's
  estimate is only as good as its dynamic model.
* execute() of a 20-waypoint plan, 0.1 s per segment (cubic): end effector
  within 0.15 mm of robot.fk(waypoint) when each waypoint is due and within
  0.05 mm of the reference all along (the tests allow 1 mm); linear
  interpolation 0.2 s per segment: 0.6 mm (allowed 2 mm).
* A 0.2 s push of 26-30 N during execute(): u_H (mean over the push) agrees with
  J^T F at the configurations the arm passed to ~1e-8 relative; against J^T F at
  the pushed waypoint, cosine >= 0.997 and |u_H| / |J^T F| = 1.01-1.09 (the arm
  moves on along the plan while it is pushed).
* gui_loop with a bounded point-to-point constraint standing in for the mouse:
  cosine 1.000 and magnitude ratio 1.00 against J^T F of the constraint force.
"""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible.errors import ParameterError, ShapeError, UnknownNameError, UrdfError

p = pytest.importorskip("pybullet")
sim = pytest.importorskip("corrigible.sim")

DOWN = np.diag([1.0, -1.0, -1.0])
SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
START_POS = [0.35, 0.45, 0.30]
GOAL_POS = [0.62, -0.35, 0.30]

# Configurations of the Panda above the table, inside its limits, not singular
# (checked in test_panda_configurations_are_sensible).
PANDA_QS = [
    SEED,
    np.array([0.5, 0.2, -0.3, -1.8, 0.2, 2.2, 0.3]),
    np.array([-0.7, -0.1, 0.4, -2.4, -0.3, 2.5, 1.2]),
    np.array([1.2, 0.4, 0.0, -1.5, 0.8, 1.6, -0.5]),
    np.array([0.0, 0.6, 0.0, -1.2, 0.0, 1.9, 0.8]),
    np.array([-1.4, 0.1, -0.6, -2.0, 1.0, 1.2, 0.0]),
]
FORCES = [
    [0.0, 0.0, -30.0],
    [20.0, 0.0, 0.0],
    [0.0, -10.0, 0.0],
    [20.0, 25.0, -20.0],  # |F| = 37.7 N
]
REL_TOL = 0.05
TRACK_TOL = 1e-3  # m


def rel_err(est, ref) -> float:
    return float(np.linalg.norm(est - ref) / np.linalg.norm(ref))


def cosine(a, b) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


@pytest.fixture(scope="module")
def scene():
    with sim.Scene() as s:
        yield s


@pytest.fixture(scope="module")
def plan(scene):
    robot = scene.robot
    start = robot.ik(START_POS, SEED, orientation=DOWN)
    goal = robot.ik(GOAL_POS, start, orientation=DOWN)
    return np.linspace(start, goal, 20)


# ------------------------------------------------------------------ sensing


def test_panda_configurations_are_sensible(scene):
    limits = scene.robot.joint_limits()
    for q in PANDA_QS:
        assert np.all(q > limits[:, 0]) and np.all(q < limits[:, 1])
        sigma = np.linalg.svd(scene.robot.jacobian(q)[:3], compute_uv=False)
        assert sigma.min() > 0.05
        # Every link frame above the table (z = 0), the wrist well above it.
        assert scene.robot.link_positions(q)[1:, 2].min() > 0.1


def test_hold_and_push_matches_jacobian_transpose(scene):
    errors = []
    for q in PANDA_QS:
        for force in FORCES:
            est = scene.hold_and_push(q, force, dead_band=False)
            ref = sim.jacobian_transpose_force(scene.robot, q, force)
            np.testing.assert_allclose(ref, scene.robot.jacobian(q)[:3].T @ force)
            errors.append(rel_err(est, ref))
            # The arm held its configuration while it was pushed.
            assert np.abs(scene.configuration() - q).max() < 1e-2
    assert max(errors) < REL_TOL, f"worst relative error {max(errors):.3g}"


def test_sign_is_the_humans_torque(scene):
    """Pushing the EE down loads the shoulder (joint 2) the way J^T F says, not the reverse."""
    q = PANDA_QS[4]
    force = [0.0, 0.0, -30.0]
    est = scene.hold_and_push(q, force)
    ref = sim.jacobian_transpose_force(scene.robot, q, force)
    assert abs(ref[1]) > 5.0
    assert np.sign(est[1]) == np.sign(ref[1])
    assert cosine(est, ref) > 0.99


def test_no_force_reads_zero(scene):
    for q in PANDA_QS:
        raw = scene.hold_and_push(q, [0.0, 0.0, 0.0], dead_band=False)
        assert np.abs(raw).max() < 1e-3
        np.testing.assert_array_equal(scene.hold_and_push(q, [0.0, 0.0, 0.0]), 0.0)
        np.testing.assert_array_equal(scene.external_torque(), 0.0)


def test_dead_band_per_joint():
    band = [2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5]
    with sim.Scene(dead_band=band) as s:
        q = PANDA_QS[1]
        force = [0.0, 0.0, -8.0]
        raw = s.hold_and_push(q, force, dead_band=False)
        banded = s.hold_and_push(q, force)
        small = np.abs(raw) < np.array(band)
        assert small.any() and not small.all()
        np.testing.assert_array_equal(banded[small], 0.0)
        np.testing.assert_allclose(banded[~small], raw[~small], rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(s.dead_band, band)
    with pytest.raises(ParameterError):
        sim.Scene(dead_band=-1.0)


def test_torque_noise_is_seeded():
    def noisy(seed):
        with sim.Scene(torque_noise=0.5, seed=seed) as s:
            return s.hold_and_push(
                SEED, [0.0, 0.0, 0.0], push_steps=5, average_steps=1, dead_band=False
            )

    a, b, c = noisy(1), noisy(1), noisy(2)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    assert 0.0 < np.abs(a).max() < 5.0


def test_kuka_hold_and_push():
    with sim.Scene("kuka_iiwa/model.urdf", "lbr_iiwa_link_7") as s:
        assert s.robot.dof == 7
        q = np.array([0.3, 0.6, -0.2, -1.2, 0.4, 0.9, 0.1])
        assert np.linalg.svd(s.robot.jacobian(q)[:3], compute_uv=False).min() > 0.05
        force = [20.0, -10.0, 15.0]
        est = s.hold_and_push(q, force, dead_band=False)
        ref = sim.jacobian_transpose_force(s.robot, q, force)
        assert rel_err(est, ref) < REL_TOL
        np.testing.assert_array_equal(s.hold_and_push(q, [0.0, 0.0, 0.0]), 0.0)


# ---------------------------------------------------------------- execution


def test_execute_follows_plan(scene, plan):
    robot = scene.robot
    ex = scene.execute(plan, 0.1)
    n = round(1.9 / scene.time_step)
    assert ex.joint_path.shape == (n, 7) and ex.ee_path.shape == (n, 3)
    assert ex.times.shape == (n,) and not ex.push_mask.any() and ex.u_h is None
    fk = np.array([robot.fk(q) for q in plan])
    wp_err = np.linalg.norm(ex.ee_at_waypoints - fk, axis=1)
    assert wp_err.max() < TRACK_TOL, f"waypoint error {wp_err.max():.3g} m"
    # All along: the EE after step s against fk of the reference due then.
    ref = np.array([robot.fk(q) for q in ex.targets[1:]])
    path_err = np.linalg.norm(ex.ee_path[:-1] - ref, axis=1)
    assert path_err.max() < TRACK_TOL, f"path error {path_err.max():.3g} m"
    # The logged EE is robot.fk of the logged joints (same kinematics).
    np.testing.assert_allclose(
        ex.ee_path[::40], [robot.fk(q) for q in ex.joint_path[::40]], atol=1e-6
    )
    np.testing.assert_allclose(ex.joint_path[-1], plan[-1], atol=1e-3)
    # Moving, unpushed: nothing sensed.
    assert np.abs(ex.tau_raw).max() < 1e-3
    np.testing.assert_array_equal(ex.tau_ext, 0.0)


def test_execute_linear_interpolation(scene, plan):
    ex = scene.execute(plan, 0.2, interpolation="linear")
    fk = np.array([scene.robot.fk(q) for q in plan])
    assert np.linalg.norm(ex.ee_at_waypoints - fk, axis=1).max() < 2 * TRACK_TOL


@pytest.mark.parametrize("force", [[0.0, 0.0, -30.0], [0.0, -25.0, 10.0], [15.0, 15.0, -15.0]])
def test_push_during_execute(scene, plan, force):
    index = 8
    ex = scene.execute(plan, 0.1, push=(index, force, 0.2))
    assert ex.index == index
    assert ex.push_mask.sum() == round(0.2 / scene.time_step)
    assert np.all(ex.times[ex.push_mask] > index * 0.1)
    # Against a perfect sensor at the configurations the arm actually passed.
    assert rel_err(ex.u_h, ex.u_h_model) < REL_TOL
    # Against J^T F at the pushed waypoint (the arm moves on during the push).
    ref = sim.jacobian_transpose_force(scene.robot, plan[index], force)
    assert cosine(ex.u_h, ref) > 0.95
    ratio = np.linalg.norm(ex.u_h) / np.linalg.norm(ref)
    assert 0.8 < ratio < 1.25, ratio
    assert np.linalg.norm(ex.u_h_peak) >= np.linalg.norm(ex.u_h) * 0.99
    # Felt only while pushed (plus the step after, when the velocity change shows).
    quiet = ~ex.push_mask
    quiet[1:] &= ~ex.push_mask[:-1]
    np.testing.assert_array_equal(ex.tau_ext[quiet], 0.0)
    assert np.any(ex.tau_ext[ex.push_mask] != 0.0)


def test_the_push_is_read_at_its_waypoint_while_the_arm_moves_on(scene, plan):
    """A 0.3 s push on an arm crossing 6 segments meanwhile: the mean sensed
    torque averages J^T F over configurations far from the waypoint, while the
    force behind the torques, and so u_H at the waypoint, is recovered."""
    index, force = 6, np.array([12.0, -20.0, -8.0])
    ex = scene.execute(plan, 0.05, push=(index, force, 0.3))
    ref = sim.jacobian_transpose_force(scene.robot, plan[index], force)
    assert rel_err(ex.u_h, ref) > 0.05  # the mean is off (so the test means something)
    assert rel_err(ex.force, force) < 1e-6
    assert rel_err(ex.u_h_at_waypoint, ref) < 1e-6
    # The estimate itself: exact on torques made from a known force.
    qs = plan[3:9]
    torques = np.array([sim.jacobian_transpose_force(scene.robot, q, force) for q in qs])
    np.testing.assert_allclose(sim.estimate_force(scene.robot, qs, torques), force, rtol=1e-10)
    with pytest.raises(ShapeError):
        sim.estimate_force(scene.robot, qs, torques[:, :3])


def test_push_object_and_beyond_the_plan(scene, plan):
    push = sim.Push(index=19, force=[0.0, 0.0, -20.0], duration=0.5)
    ex = scene.execute(plan, 0.1, push=push)
    # The plan lasts 1.9 s; the push at 1.9 s holds the last waypoint for its 0.5 s.
    assert len(ex.times) == round(2.4 / scene.time_step)
    ref = sim.jacobian_transpose_force(scene.robot, plan[-1], push.force)
    assert rel_err(ex.u_h, ref) < REL_TOL
    with pytest.raises(ParameterError):
        scene.execute(plan, 0.1, push=(20, [0.0, 0.0, 1.0], 0.1))
    with pytest.raises(UnknownNameError):
        scene.execute(plan, 0.1, push=(3, [0.0, 0.0, 1.0], 0.1, "no_such_link"))


def test_on_step_sees_and_stops(scene, plan):
    seen = []

    def on_step(info):
        seen.append(info)
        return info.step == 99

    ex = scene.execute(plan, 0.1, on_step=on_step)
    assert ex.stopped and len(ex.times) == 100 and len(seen) == 100
    last = seen[-1]
    assert last.segment == int(last.time / 0.1)
    np.testing.assert_allclose(last.q, ex.joint_path[-1])
    np.testing.assert_allclose(last.ee, ex.ee_path[-1])
    assert np.isnan(ex.ee_at_waypoints[-1]).all()


def test_execute_rejects_bad_plans(scene):
    with pytest.raises(ShapeError):
        scene.execute(np.zeros((5, 6)))
    with pytest.raises(ParameterError):
        scene.execute(np.zeros((5, 7)), seconds_per_segment=0.0)
    with pytest.raises(ParameterError):
        scene.execute(np.zeros((5, 7)), interpolation="spline")


def test_reset_configuration_velocities(scene):
    q = PANDA_QS[2]
    scene.reset(q)
    np.testing.assert_allclose(scene.configuration(), q, atol=1e-12)
    np.testing.assert_array_equal(scene.velocities(), 0.0)
    np.testing.assert_allclose(scene.ee_position(), scene.robot.fk(q), atol=1e-6)
    with pytest.raises(ShapeError):
        scene.reset(q[:6])


def test_move_to(scene):
    scene.reset(PANDA_QS[0])
    ex = scene.move_to(PANDA_QS[4], 1.0)
    np.testing.assert_allclose(ex.joint_path[0], PANDA_QS[0], atol=2e-3)
    np.testing.assert_allclose(scene.configuration(), PANDA_QS[4], atol=1e-3)


# ---------------------------------------------------------------- GUI loop


class DraggedScene(sim.Scene):
    """An external pull of another kind than the GUI's spring (Scene.grab): a
    point-to-point constraint holds the EE 8 cm above where it was, with at most
    40 N per axis, between two given steps; gui_loop detects any force."""

    def __init__(self, *args, drag=(300, 400), **kw):
        super().__init__(*args, **kw)
        self.drag_steps, self.n, self.cid, self.constraint_forces = drag, 0, None, []

    def step(self, force=None, link=None):
        self.n += 1
        if self.n == self.drag_steps[0]:
            pivot = (self.ee_position() + [0.0, 0.0, 0.08]).tolist()
            self.cid = p.createConstraint(
                self.body,
                self.ee_index,
                -1,
                -1,
                p.JOINT_POINT2POINT,
                [0, 0, 0],
                [0, 0, 0],
                pivot,
                physicsClientId=self.client,
            )
            p.changeConstraint(self.cid, maxForce=40.0, physicsClientId=self.client)
        if self.n == self.drag_steps[1]:
            p.removeConstraint(self.cid, physicsClientId=self.client)
            self.cid = None
        out = super().step(force, link)
        if self.cid is not None:
            f = p.getConstraintState(self.cid, physicsClientId=self.client)[:3]
            self.constraint_forces.append((self.configuration(), -np.array(f)))
        return out


@pytest.mark.parametrize(
    ("drag", "expected_index"),
    [((300, 400), 12), ((440, 560), 18)],  # the second outlasts the plan (456 steps)
)
def test_gui_loop_headless_drag(plan, drag, expected_index):
    calls = []
    with DraggedScene(drag=drag) as s:
        s.reset(plan[0])

        def on_push(index, u_h):
            calls.append((index, u_h, s.n))
            return plan + 0.01

        out = s.gui_loop(plan, on_push, 0.1, max_loops=2)
        assert len(calls) == 1
        index, u_h, n = calls[0]
        # Waypoint k is due at k * 0.1 s = step 24 k: the last one passed when the drag began.
        assert index == expected_index
        assert drag[1] < n < drag[1] + 60
        ref = np.mean(
            [sim.jacobian_transpose_force(s.robot, q, f) for q, f in s.constraint_forces], axis=0
        )
        assert cosine(u_h, ref) > 0.95
        # Read at the waypoint: the dragging force (its mean over the drag) there.
        force = np.mean([f for _, f in s.constraint_forces], axis=0)
        at = sim.jacobian_transpose_force(s.robot, plan[index], force)
        # Measured: cosine 0.99929 and 0.9999999994, norm ratio 1.024 and 0.99994 (the
        # spring's force varies over the drag, so the least-squares force is not its mean).
        assert cosine(u_h, at) > 0.999
        assert abs(np.linalg.norm(u_h) / np.linalg.norm(at) - 1.0) < 0.05
        np.testing.assert_allclose(out, plan + 0.01)
        # The second loop drove back to the new plan's start and ran it.
        assert np.abs(s.configuration() - out[-1]).max() < 1e-3


def test_gui_loop_refuses_an_unknown_push_model(scene, plan):
    with pytest.raises(ParameterError, match="push"):
        scene.gui_loop(plan, lambda index, u_h: None, max_loops=1, push="elbow")


# ------------------------------------------------------------ objects, errors


def test_objects_and_table():
    objects = [
        sim.SceneObject("laptop", "box", (0.55, -0.15, 0.02), (0.15, 0.1, 0.02)),
        sim.SceneObject("vase", "cylinder", (0.48, 0.22, 0.12), (0.04, 0.24), (0, 0, 1, 1)),
        sim.SceneObject("ball", "sphere", (0.4, 0.0, 0.5), (0.03,), collision=False),
    ]
    with sim.Scene(objects=objects, table_height=0.1) as s:
        assert s.object_names == ["laptop", "vase", "ball"]
        for obj in objects:
            pos, _ = p.getBasePositionAndOrientation(
                s.object_body(obj.name), physicsClientId=s.client
            )
            np.testing.assert_allclose(pos, obj.position, atol=1e-9)
        lo, hi = p.getAABB(s.object_body("vase"), physicsClientId=s.client)
        assert hi[2] - lo[2] == pytest.approx(0.24, abs=0.03)
        _, top = p.getAABB(s.table, physicsClientId=s.client)
        assert top[2] == pytest.approx(0.1, abs=0.03)  # AABB margin
        s.move_object("vase", [0.3, -0.3, 0.2])
        np.testing.assert_allclose(s.object_position("vase"), [0.3, -0.3, 0.2], atol=1e-9)
        positions = s.object_positions()
        assert set(positions) == {"laptop", "vase", "ball"}
        corrigible.FeatureSet(s.robot, [corrigible.features.Proximity("v", "vase", 0.1)], positions)
        with pytest.raises(UnknownNameError):
            s.move_object("cup", [0.0, 0.0, 0.0])
        with pytest.raises(LookupError):
            s.object_position("cup")
        with pytest.raises(ShapeError):
            s.move_object("vase", [0.0, 0.0])
        with pytest.raises(ParameterError):
            s.add_object(sim.SceneObject("vase", "sphere", (0, 0, 1), (0.1,)))


def test_scene_object_validation():
    with pytest.raises(ParameterError):
        sim.SceneObject("x", "cone")
    with pytest.raises(ParameterError):
        sim.SceneObject("x", "cylinder", (0, 0, 0), (0.1,))
    with pytest.raises(ParameterError):
        sim.SceneObject("x", "box", (0, 0, 0), (0.1, -0.1, 0.1))
    assert sim.SceneObject("x", "sphere", color=(1, 0, 0)).color == (1.0, 0.0, 0.0, 1.0)


def test_bad_urdf_and_links():
    with pytest.raises(UrdfError):
        sim.Scene("no/such/robot.urdf")
    with pytest.raises(corrigible.Error):
        sim.Scene(ee_link="no_such_link")


def test_close_is_idempotent():
    s = sim.Scene(table_height=None)
    client = s.client
    assert p.isConnected(physicsClientId=client)
    s.close()
    s.close()
    assert not p.isConnected(physicsClientId=client)
