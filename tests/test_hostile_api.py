"""Hostile input found by fuzzing the public API (2026-12-24): each case used
to pass silently (a collision model that checks nothing, inf or NaN
results), crash with a stray numpy error, hang, or name the wrong argument.
Each must now raise the library's own exception naming the problem, or work.
"""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible import errors
from corrigible.explain import explained_shares
from corrigible.scenario import bundled, endpoints, parse

HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
GOAL = np.array([0.5, -0.2, 0.1, -2.0, 0.1, 1.9, 0.7])


@pytest.fixture(scope="module")
def robot():
    return corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")


@pytest.fixture(scope="module")
def setup(robot):
    fs = corrigible.FeatureSet(robot, [corrigible.Feature.height("h")])
    xi = np.linspace(HOME, GOAL, 20)
    return fs, xi, corrigible.Deformation(20, 0.05, window=5)


def test_a_collision_urdf_of_another_robot_is_refused(robot):
    mid = list((robot.fk(HOME) + robot.fk(GOAL)) / 2)
    obstacles = [("o", "sphere", mid, [0.05])]
    with pytest.raises(errors.UrdfError, match="is on none of the robot's links"):
        corrigible.CollisionScene(robot, "kuka_iiwa/model.urdf", obstacles)
    own = corrigible.CollisionScene(robot, "franka_panda/panda.urdf", obstacles)
    assert own.n_spheres > 0
    links = {link for link, *_ in own.capsules(robot)}
    assert links <= set(robot.link_names)
    iiwa = corrigible.Robot.from_urdf("kuka_iiwa/model.urdf", "lbr_iiwa_link_7")
    with pytest.raises(errors.ParameterError, match="collision scene was made for"):
        own.capsules(iiwa)


def test_a_urdf_without_collision_geometry_gives_an_empty_scene_and_a_warning(monkeypatch):
    from pathlib import Path

    from corrigible.collision import scene_for
    from corrigible.scenario import load

    docs = Path(__file__).resolve().parent.parent / "docs" / "examples"
    monkeypatch.chdir(docs)  # the scenario names its URDF relative to the working directory
    sc = load(docs / "task.toml")
    arm = corrigible.Robot.from_urdf(docs / "arm.urdf", sc.ee_link)
    with pytest.warns(UserWarning, match="not checked for collisions"):
        scene = scene_for(sc, arm)
    assert scene.n_spheres == 0


@pytest.mark.parametrize("hi", [5e-324, 1e-300, 1e-13])
def test_a_learned_feature_needs_an_output_range(hi):
    layers = [(np.ones((1, 12)), np.zeros(1))]
    with pytest.raises(errors.ParameterError, match="output range"):
        corrigible.Feature.learned("l", layers, softplus=True, output_range=(0.0, hi))
    assert corrigible.Feature.learned("l", layers, output_range=(0.0, 1e-6)).kind == "learned"


def test_a_huge_push_is_named_as_the_push(setup):
    fs, xi, d = setup
    push = [0.0, 1.2e6, 0, 0, 0, 0, 0]
    with pytest.raises(errors.ParameterError, match=r"^u_h: "):
        corrigible.explain_push(fs, xi, push, d, 3)
    with pytest.raises(errors.ParameterError, match=r"^u_h: "):
        corrigible.diagnose(fs, xi, push, d, 3, [0.1, 0.0, 0.0])


def test_explained_shares_checks_its_basis_and_trajectory(setup):
    fs, xi, d = setup
    u = np.array([0, 2, 0, -2, 0, 1, 0.0])
    with pytest.raises(errors.NonFiniteError, match="basis"):
        explained_shares(fs, xi, u, d, 3, basis=np.full((7, 3), np.nan))
    with pytest.raises(errors.ParameterError, match="orthonormal"):
        explained_shares(fs, xi, u, d, 3, basis=np.eye(7) * 1e300)
    with pytest.raises(errors.ShapeError, match="xi_r"):
        explained_shares(fs, xi[:, :6], u, d, 3)
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(7, 3)))
    assert explained_shares(fs, xi, u, d, 3, basis=q).k == 3


@pytest.mark.parametrize(
    "args, name",
    [
        ((1, 0), "df"),
        ((1, -1), "df"),
        ((1, np.inf), "df"),
        ((1, 1, 0, 0), "scale"),
        ((np.nan, 1), "x"),
    ],
)
def test_chi2_pdf_refuses_what_scipy_answers_with_nan(args, name):
    with pytest.raises(errors.ParameterError, match=rf"^{name}: "):
        corrigible.chi2_pdf(*args)


def test_a_scenario_with_an_eight_joint_arm_has_endpoints():
    text = bundled()["vase"].replace("panda_grasptarget", "panda_leftfinger")
    sc = parse(text, "vase-8dof")
    robot = corrigible.Robot.from_urdf(sc.urdf, sc.ee_link)
    assert robot.dof == 8
    start, goal = endpoints(sc, robot)
    assert start.shape == goal.shape == (8,)


def test_demonstrations_are_bounded():
    text = bundled()["vase"].replace(
        "[learner]", '[learner]\ninitial = "irl"\ndemonstrations = 1000000000', 1
    )
    with pytest.raises(errors.ScenarioError, match="demonstrations: must be between 1 and 1000"):
        parse(text, "demo")


def test_weights_and_models_are_checked_where_they_are_given(setup):
    from corrigible.human import SimulatedHuman
    from corrigible.loop import Learner

    fs, _, d = setup
    with pytest.raises(errors.ParameterError, match=r"theta\['h'\]: must be a number"):
        SimulatedHuman(fs, {"h": "x"})
    with pytest.raises(
        errors.ParameterError, match="relevance: must be a corrigible.RelevanceModel"
    ):
        Learner(fs, [1.0], d, relevance="x")
    for bound in ({"theta_min": 1e300}, {"theta_min": -1e301, "theta_max": -1e300}):
        with pytest.raises(errors.ParameterError, match="beyond the bound"):
            corrigible.update_weights([1.0], [0.5], [0.4], alpha=1.0, **bound)


def test_relevance_densities_use_the_same_check_as_chi2_pdf():
    with pytest.raises(errors.ParameterError, match=r"^relevant: .*df: must be finite and > 0"):
        corrigible.RelevanceModel(relevant=(-1.0, 0.0, 1.0))
    with pytest.raises(errors.ParameterError, match=r"^irrelevant: .*loc: must be finite"):
        corrigible.RelevanceModel(irrelevant=(1.0, np.inf, 1.0))
