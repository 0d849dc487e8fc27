"""Collision-aware planning checked against PyBullet's own distances.

The truth is ``Scene.closest``: PyBullet's ``getClosestPoints`` between the
arm's loaded collision shapes (the URDF meshes' convex hulls) and the table and
objects, independent of corrigible's sphere model.

Measured when written (Panda, 200 random configurations in the joint limits,
table + laptop box + vase cylinder + a ball; per link and obstacle, pairs closer
than 0.3 m): 965 separated pairs, PyBullet's distance minus the model's median
1.2 cm, 90th percentile 3.7 cm, largest 6.5 cm (link6 to the table), smallest
-0.44 mm (link6 to the ball: PyBullet below the model, see PB_TOL); in all 33
penetrating pairs the model saw the contact too. Bundled scenarios, every plan
and replan at waypoints and segment midpoints (as the constraints were then):
smallest link-table distance
-0.041 m without the constraints (missing_feature's replan, the right finger
4 cm into the table), 0.023 m with them (margin 0.02 m).
"""

from __future__ import annotations

import dataclasses

import corrigible
import numpy as np
import pytest
from corrigible import collision as C
from corrigible import scenario as S
from corrigible.errors import ParameterError, ShapeError

p = pytest.importorskip("pybullet")
sim = pytest.importorskip("corrigible.sim")

DOWN = np.diag([1.0, -1.0, -1.0])
SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
#: PyBullet's GJK distances (float32, a termination tolerance) came out below the
#: model's by up to 0.44 mm at 9 cm (link6 to a sphere) in the run that wrote this
#: file: 1 mm is allowed for that, not for the model (whose capsules hold every mesh
#: vertex, rust/collision/fit.rs).
PB_TOL = 1e-3


def _points(xi, substeps: int = corrigible._core.SEGMENT_SUBSTEPS):
    """Waypoints and k / substeps of every segment; by default where the
    planner's constraints hold."""
    xi = np.asarray(xi, float)
    inner = [
        xi[t] + (k / substeps) * (xi[t + 1] - xi[t])
        for t in range(len(xi) - 1)
        for k in range(1, substeps)
    ]
    return [xi[t] for t in range(len(xi))] + inner


def _truth_min(scene, xi, substeps: int = corrigible._core.SEGMENT_SUBSTEPS):
    best = (np.inf, "", "")
    for q in _points(xi, substeps):
        for name, (d, link) in scene.closest(q, 2.0).items():
            if d < best[0]:
                best = (d, link, name)
    return best


def _scene_objects(sc):
    return [sim.SceneObject(o.name, o.shape, o.test, o.size) for o in sc.objects]


def _per_link_truth(scene, obstacle: str, link: str) -> float:
    body = scene.table if obstacle == "table" else scene.object_body(obstacle)
    pts = p.getClosestPoints(
        scene.body, body, 0.3, linkIndexA=scene.link_index[link], physicsClientId=scene.client
    )
    return min((c[8] for c in pts), default=np.inf)


def test_model_distances_never_exceed_pybullets():
    sc = S.load("vase")
    robot = corrigible.Robot.from_urdf(sc.urdf, sc.ee_link)
    obstacles = C.obstacles(sc) + [("ball", "sphere", [0.45, -0.3, 0.25], [0.06])]
    cs = corrigible.CollisionScene(robot, sc.urdf, obstacles)
    objects = _scene_objects(sc) + [sim.SceneObject("ball", "sphere", (0.45, -0.3, 0.25), (0.06,))]
    rng = np.random.default_rng(0)
    lo, hi = robot.joint_limits().T
    gaps, inside = [], 0
    with sim.Scene(sc.urdf, sc.ee_link, objects=objects) as scene:
        for _ in range(200):
            q = rng.uniform(lo, hi)
            scene.reset(q)
            model = cs.link_distances(robot, q)
            for i, link in enumerate(cs.links):
                if link == robot.link_names[0]:
                    assert np.all(np.isinf(model[i])), "the base is not modelled (nothing moves it)"
                    continue
                for k, obstacle in enumerate(cs.obstacle_names):
                    truth = _per_link_truth(scene, obstacle, link)
                    if not np.isfinite(truth):
                        assert model[i, k] >= 0.3 - 0.05, (link, obstacle, model[i, k])
                        continue
                    if truth < 0:
                        # Penetrating: PyBullet's depth (EPA, the translation that
                        # separates the hull) need not be below the deepest
                        # sphere's; what matters is that the model sees the contact.
                        inside += 1
                        assert model[i, k] < 0, (link, obstacle, q, model[i, k], truth)
                        continue
                    assert model[i, k] <= truth + PB_TOL, (link, obstacle, q, model[i, k], truth)
                    gaps.append(truth - model[i, k])
    gaps = np.array(gaps)
    assert len(gaps) > 300 and inside > 10, (len(gaps), inside)
    # Conservative, but not uselessly so: a capsule's radius at most.
    assert np.median(gaps) < 0.03 and gaps.max() < 0.1, (np.median(gaps), gaps.max())


def _run(sc):
    from corrigible.runner import run_scenario

    r = run_scenario(sc, simulate=False, repair=True)
    plans = [r.xi_before] + [c["xi_after"] for c in r.artifacts["corrections"]]
    return r, plans


@pytest.mark.parametrize("name", sorted(S.bundled()))
def test_bundled_plans_and_replans_keep_the_margin(name):
    sc = S.load(name)
    assert sc.collisions and sc.margin == C.MARGIN
    r, plans = _run(sc)
    with sim.Scene(sc.urdf, sc.ee_link, objects=_scene_objects(sc)) as scene:
        for k, xi in enumerate(plans):
            d, link, obstacle = _truth_min(scene, xi)
            assert d >= sc.margin - PB_TOL, f"plan {k}: {link} at {d:.4f} m of {obstacle}"
    for c in r.corrections:
        assert c.plan_status != "infeasible"
        assert c.extra["plan_min_distance"] >= sc.margin - 1e-4
        assert isinstance(c.extra["xi_h_collides"], bool)
        assert set(c.extra["xi_h_clearance"]) >= {"distance", "link", "obstacle", "clear"}


def test_without_the_constraints_missing_feature_goes_into_the_table():
    """The check above can fail: the same replan, unconstrained, puts a finger
    into the table (and the human's deformed trajectory is flagged either way)."""
    sc = dataclasses.replace(S.load("missing_feature"), collisions=False)
    _, plans = _run(sc)
    with sim.Scene(sc.urdf, sc.ee_link, objects=_scene_objects(sc)) as scene:
        d, link, obstacle = min(_truth_min(scene, xi) for xi in plans)
    assert d < 0 and obstacle == "table", (d, link, obstacle)
    r, _ = _run(S.load("missing_feature"))
    flags = [c.extra["xi_h_collides"] for c in r.corrections]
    assert any(flags), "its xi_H goes into the table: the record must say so"


def test_random_reachable_tasks_keep_the_margin():
    robot = corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
    rng = np.random.default_rng(1)
    solved = infeasible = 0
    with sim.Scene() as scene:
        for trial in range(12):
            objs = {
                f"o{i}": np.array(
                    [rng.uniform(0.35, 0.7), rng.uniform(-0.4, 0.4), rng.uniform(0.05, 0.2)]
                )
                for i in range(3)
            }
            shapes = [("box", [0.05, 0.05, 0.05]), ("cylinder", [0.04, 0.12]), ("sphere", [0.05])]
            obstacles = [C.table_obstacle()] + [
                (n, s, c, size) for (n, c), (s, size) in zip(objs.items(), shapes)
            ]
            for n in list(scene.object_names):
                p.removeBody(scene.object_body(n), physicsClientId=scene.client)
                del scene._objects[n]
            for n, s, c, size in obstacles[1:]:
                scene.add_object(sim.SceneObject(n, s, c, size))
            fs = corrigible.FeatureSet(
                robot,
                [corrigible.features.Proximity(n, n, 0.15) for n in objs]
                + [corrigible.features.Height("height", 0.0, 0.5)],
                {n: c.tolist() for n, c in objs.items()},
            )
            try:
                a = robot.ik(
                    [rng.uniform(0.3, 0.7), rng.uniform(-0.5, -0.1), rng.uniform(0.1, 0.35)],
                    SEED,
                    orientation=DOWN,
                )
                b = robot.ik(
                    [rng.uniform(0.3, 0.7), rng.uniform(0.1, 0.5), rng.uniform(0.1, 0.35)],
                    a,
                    orientation=DOWN,
                )
            except corrigible.errors.Error:
                continue
            cs = corrigible.CollisionScene(robot, "franka_panda/panda.urdf", obstacles)
            if cs.clearance(robot, np.array([a, b]), 1)["distance"] < cs.margin:
                continue  # an endpoint itself too close: no plan can help
            # Negative weights pull the arm towards the objects and the table.
            theta = rng.uniform(-2.0, 2.0, len(fs))
            plan = corrigible.plan(fs, theta, a, b, 20, collision=cs)
            d, link, obstacle = _truth_min(scene, plan.xi)
            if plan.status == "infeasible":
                infeasible += 1
                assert plan.min_distance < cs.margin - 1e-4
                continue
            solved += 1
            assert d >= cs.margin - PB_TOL, (trial, plan, link, obstacle, d)
            lo, hi = robot.joint_limits().T
            inner = plan.xi[1:-1]
            assert np.all(inner >= lo + cs.joint_margin - 1e-9)
            assert np.all(inner <= hi - cs.joint_margin + 1e-9)
    assert solved >= 6, (solved, infeasible)


@pytest.mark.parametrize("scene_id", ["aligned-dev-00002", "multi_object-dev-00224"])
def test_generated_plans_do_not_pass_through_objects_between_waypoints(scene_id):
    """With constraints at the waypoints and segment midpoints only, these first
    plans sat on the margin there and swung through an object in between. The
    sphere model put aligned-dev-00002's arm 2.1 cm into obj0 between a
    waypoint and the next midpoint. PyBullet put multi_object-dev-00224's hand
    1.7 cm into obj0 a fifth of a segment past waypoint 4; the simulated arm hit
    it as it followed the plan (contact torques up to 489 Nm), and pressed on it
    with about 1,200 N during every push. Checked densely (40 points per
    segment) against PyBullet's own distances, and by running the plan in the
    simulator: no contact."""
    from corrigible import runner
    from corrigible.evaluate import methods as M
    from corrigible.evaluate.scenes import generate
    from corrigible.scenario import endpoints

    family, split, seed = scene_id.rsplit("-", 2)
    spec = generate(family, int(seed), split)
    sc = spec.scenario()
    robot = corrigible.Robot.from_urdf(sc.urdf, sc.ee_link)
    plan = M.base_learner(spec).plan(*endpoints(sc, robot), sc.waypoints)
    assert plan.status == "converged" and plan.min_distance >= sc.margin - 1e-4
    scene = runner.make_scene(sc)
    try:
        d, link, obstacle = _truth_min(scene, plan.xi, 40)
        assert d > 0.0, f"{link} {d:.4f} m into {obstacle}"
        run = scene.execute(plan.xi)
        assert np.abs(run.tau_contact).max() == 0.0
    finally:
        scene.close()


def test_clearance_checks_where_the_planner_keeps_its_margin_by_default():
    sc = S.load("vase")
    robot = corrigible.Robot.from_urdf(sc.urdf, sc.ee_link)
    cs = C.scene_for(sc, robot)
    xi = np.linspace(robot.ik([0.4, -0.3, 0.2], SEED), robot.ik([0.6, 0.3, 0.2], SEED), 10)
    n = corrigible._core.SEGMENT_SUBSTEPS
    assert cs.clearance(robot, xi) == cs.clearance(robot, xi, n)
    assert f"substeps={n}" in corrigible.CollisionScene.clearance.__text_signature__


def test_bad_obstacles_are_clear_errors():
    robot = corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
    urdf = "franka_panda/panda.urdf"
    with pytest.raises(ParameterError, match="unknown shape 'cone'"):
        corrigible.CollisionScene(robot, urdf, [("x", "cone", [0, 0, 0], [1])])
    with pytest.raises(corrigible.errors.NonFiniteError):
        corrigible.CollisionScene(robot, urdf, [("x", "box", [0, 0, 0], [np.nan, 1, 1])])
    with pytest.raises(ShapeError):
        corrigible.CollisionScene(robot, urdf, [("x", "box", [0, 0, 0], [1, 1])])
    with pytest.raises(ParameterError, match="x"):
        corrigible.CollisionScene(robot, urdf, [("x", "sphere", [0, 0, 0], [-1])])
    with pytest.raises(ParameterError):
        corrigible.CollisionScene(robot, urdf, [], margin=-0.1)
    with pytest.raises(corrigible.errors.UrdfError):
        corrigible.CollisionScene(robot, "no/such.urdf", [])
    with pytest.raises(corrigible.errors.ScenarioError, match="margin"):
        S.parse(S.bundled()["vase"].replace("[human]", "[planner]\nmargin = nan\n\n[human]"))


def test_the_iiwa_pulled_down_by_a_height_weight_stays_above_the_table():
    """The issue's case: a height cost takes the unconstrained KUKA iiwa's end
    effector to z = -0.33 m with joints on their limits; constrained, every link
    keeps the margin."""
    urdf = "kuka_iiwa/model.urdf"
    robot = corrigible.Robot.from_urdf(urdf, "lbr_iiwa_link_7")
    cs = corrigible.CollisionScene(robot, urdf, [C.table_obstacle()])
    fs = corrigible.FeatureSet(robot, [corrigible.features.Height("h", 0.0, 0.5)], {})
    a = robot.ik([0.5, -0.3, 0.3], np.zeros(7))
    b = robot.ik([0.5, 0.3, 0.3], a)
    lo, hi = robot.joint_limits().T
    free = corrigible.plan(fs, [20.0], a, b, 20)
    plan = corrigible.plan(fs, [20.0], a, b, 20, collision=cs)
    assert plan.status != "infeasible", plan
    with sim.Scene(urdf, "lbr_iiwa_link_7") as scene:
        assert _truth_min(scene, free.xi)[0] < 0
        d, link, _ = _truth_min(scene, plan.xi)
    assert d >= cs.margin - PB_TOL, (d, link)
    inner = plan.xi[1:-1]
    assert np.all(inner >= lo + cs.joint_margin - 1e-9)
    assert np.all(inner <= hi - cs.joint_margin + 1e-9)
