"""Algorithm 2's diagnosis: shift_trajectory, diagnose (beta_Delta per feature) and realign.

Shifts are checked from outside through the arm's own forward kinematics
(Robot.ee_pose), not through the IK that made them; the paper's laptop-moved
experiment runs on the bundled scenario's geometry, with the simulated human's
optimal push."""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible import features as F
from corrigible import runner
from corrigible import scenario as S
from corrigible.errors import NonFiniteError, ParameterError, ShapeError, UnknownNameError

POS_TOL = 1e-5  # IK position tolerance (m)
ROT_TOL = 1e-4  # IK orientation tolerance (rad)


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


# ---------------------------------------------------------------- shift_trajectory


@pytest.mark.parametrize("delta", [[0.05, 0.05, 0.0], [0.0, 0.0, 0.1], [-0.05, 0.03, -0.04]])
def test_shift_moves_every_end_effector_by_delta_and_keeps_rotation(panda, xi, delta):
    shifted, unreachable = corrigible.shift_trajectory(panda, xi, delta)
    assert unreachable == []
    assert shifted.shape == xi.shape
    lo, hi = panda.joint_limits().T
    for q, q_shifted in zip(xi, shifted):
        p, r = panda.ee_pose(q)
        p2, r2 = panda.ee_pose(q_shifted)
        assert np.linalg.norm(p2 - p - np.asarray(delta)) < POS_TOL
        assert rotation_angle(r, r2) < ROT_TOL
        assert np.all(q_shifted >= lo) and np.all(q_shifted <= hi)
    # Continuity: no jumps between consecutive shifted waypoints.
    step = np.linalg.norm(np.diff(xi, axis=0), axis=1).max()
    assert np.linalg.norm(np.diff(shifted, axis=0), axis=1).max() < 3 * step + 0.05


def test_zero_shift_is_the_identity(panda, xi):
    shifted, unreachable = corrigible.shift_trajectory(panda, xi, [0.0, 0.0, 0.0])
    assert unreachable == []
    np.testing.assert_array_equal(shifted, xi)


def test_partly_unreachable_shift_lists_exactly_the_missed_waypoints(panda, xi):
    # The fixture line runs to y = -0.35; 0.4 m further its end is beyond the Panda's reach.
    delta = np.array([0.09, -0.40, 0.0])
    shifted, unreachable = corrigible.shift_trajectory(panda, xi, delta)
    assert 0 < len(unreachable) < len(xi)
    for t, (q, q_shifted) in enumerate(zip(xi, shifted)):
        miss = np.linalg.norm(panda.fk(q_shifted) - panda.fk(q) - delta)
        if t in unreachable:
            assert miss > POS_TOL
        else:
            assert miss < POS_TOL


def test_unreachable_waypoints_are_listed_not_hidden(panda, xi):
    shifted, unreachable = corrigible.shift_trajectory(panda, xi, [3.0, 0.0, 0.0])
    assert unreachable == list(range(len(xi)))
    lo, hi = panda.joint_limits().T
    for q, q_shifted in zip(xi, shifted):
        assert np.all(q_shifted >= lo) and np.all(q_shifted <= hi)
        target = panda.fk(q) + [3.0, 0.0, 0.0]
        assert np.linalg.norm(panda.fk(q_shifted) - target) > 1.0  # 3 m is out of reach


# ---------------------------------------------------------------- the paper's experiment


@pytest.fixture(scope="module")
def laptop_case():
    """The laptop_moved scenario: the robot's features frozen at the training layout,
    the human's at the test one, xi_R the joint-space line between the scenario's
    start and goal, and the human's optimal push for the laptop alone (Assumption 1)."""
    sc = S.load("laptop_moved")
    robot = corrigible.Robot.from_urdf(sc.urdf, sc.ee_link)
    learner = runner.make_learner(sc, robot)
    human = runner.make_human(sc, robot, np.random.default_rng(0))
    start, goal = S.endpoints(sc, robot)
    xi_r = np.linspace(start, goal, sc.waypoints)
    laptop = sc.object("laptop")
    return sc, robot, learner, human, xi_r, laptop


def test_scenario_geometry(laptop_case):
    sc, robot, learner, _, xi_r, laptop = laptop_case
    np.testing.assert_allclose(robot.fk(xi_r[0]), sc.start, atol=POS_TOL)
    np.testing.assert_allclose(robot.fk(xi_r[-1]), sc.goal, atol=POS_TOL)
    np.testing.assert_allclose(laptop.train, [0.55, 0.0, 0.10])
    np.testing.assert_allclose(laptop.test, [0.46, 0.40, 0.10])
    np.testing.assert_allclose(learner.feature_set.objects["laptop"], laptop.train)


@pytest.mark.parametrize("trajectory", ["line", "plan"])
def test_the_laptop_feature_explains_the_push_once_shifted(laptop_case, trajectory):
    sc, robot, learner, human, xi_line, laptop = laptop_case
    xi_r = xi_line
    if trajectory == "plan":
        start, goal = xi_line[0], xi_line[-1]
        xi_r = learner.plan(start, goal, sc.waypoints).xi
    push = human.correct(xi_r, learner.deformation, features=["laptop"])
    delta = laptop.train - laptop.test
    d = corrigible.diagnose(
        learner.feature_set,
        xi_r,
        push.u,
        learner.deformation,
        push.index,
        delta,
        lam=learner.effort,
    )
    assert isinstance(d, corrigible.Diagnosis)
    assert d.reachable and d.unreachable_r == [] and d.unreachable_h == []
    assert d.max_position_error < POS_TOL
    np.testing.assert_allclose(d.delta, delta)
    assert [f.name for f in d.features] == ["laptop", "vase"]
    lap, vase = d.features
    assert isinstance(lap, corrigible.FeatureDiagnosis)

    # The Phi table, as in the paper: both features are ~0 where the trajectories are;
    # shifted to the training layout the laptop feature is large and the push lowers it;
    # the vase stays ~0 in all four.
    fs = learner.feature_set
    xi_h = learner.deformation.apply(xi_r, push.u, push.index)
    np.testing.assert_allclose([lap.phi_r, vase.phi_r], fs.phi(xi_r))
    np.testing.assert_allclose([lap.phi_h, vase.phi_h], fs.phi(xi_h))
    np.testing.assert_allclose([lap.phi_r_shifted, vase.phi_r_shifted], fs.phi(d.xi_r_shifted))
    np.testing.assert_allclose([lap.phi_h_shifted, vase.phi_h_shifted], fs.phi(d.xi_h_shifted))
    assert lap.phi_r < 0.5 and lap.phi_h < 0.5
    assert lap.phi_r_shifted > 10 * lap.phi_r and lap.phi_r_shifted > 2.0
    assert lap.phi_h_shifted < lap.phi_r_shifted
    for v in (vase.phi_r, vase.phi_h, vase.phi_r_shifted, vase.phi_h_shifted):
        assert v < 1e-2

    # The shifted trajectories are xi + Delta, seen through FK.
    for q, qs in zip(xi_r, d.xi_r_shifted):
        assert np.linalg.norm(robot.fk(qs) - robot.fk(q) - delta) < POS_TOL
    for q, qs in zip(xi_h, d.xi_h_shifted):
        assert np.linalg.norm(robot.fk(qs) - robot.fk(q) - delta) < POS_TOL

    # beta_Delta: the laptop explains the push, the vase does not (its u* is 0).
    assert vase.u_star.converged and vase.u_star.norm == 0.0
    assert lap.u_star.converged and lap.u_star.residual < 1e-8
    assert lap.u_star.norm > 0.9 * np.linalg.norm(push.u)
    assert lap.beta_kind in ("finite", "excess", "capped") and vase.beta_kind == "finite"
    assert lap.beta > 10 * vase.beta and lap.beta > 1.0 and vase.beta < 0.2
    assert d.betas == {"laptop": lap.beta, "vase": vase.beta}
    # Without the shift nothing explains it (Algorithm 1's beta-hat is low).
    plain = learner.detect(xi_r, push.u, push.index)
    assert plain.beta < 0.2 and lap.beta > 10 * plain.beta
    # beta_Delta by eq. (12), recomputed from u*.
    gap = np.sum(push.u**2) - lap.u_star.norm**2
    assert lap.beta == pytest.approx(len(push.u) / (2 * learner.effort * abs(gap)), rel=1e-9)


def test_realign_makes_the_old_feature_explain_the_push(laptop_case):
    sc, robot, learner, human, xi_r, laptop = laptop_case
    push = human.correct(xi_r, learner.deformation, features=["laptop"])
    fs = learner.feature_set
    before = learner.detect(xi_r, push.u, push.index)
    realigned = corrigible.realign(fs, ["laptop"], "laptop", laptop.test)
    assert isinstance(realigned, corrigible.FeatureSet)
    assert realigned.names == fs.names
    # The old feature is wrapped, shifted by Delta; the objects stay where training saw them.
    assert realigned.features[0].kind == "shifted"
    np.testing.assert_allclose(realigned.features[0].shift, laptop.train - laptop.test)
    np.testing.assert_allclose(realigned.objects["laptop"], laptop.train)
    assert fs.features[0].kind == "proximity"  # the input set is unchanged
    # phi~(xi) = phi(xi + Delta), to IK precision.
    shifted, unreachable = corrigible.shift_trajectory(robot, xi_r, laptop.train - laptop.test)
    assert unreachable == []
    new = realigned.waypoint_values(xi_r)
    old = fs.waypoint_values(shifted)
    np.testing.assert_allclose(new[:, 0], old[:, 0], atol=1e-4)
    np.testing.assert_array_equal(new[:, 1], fs.waypoint_values(xi_r)[:, 1])
    # Recomputing u* and beta-hat on the realigned set (Algorithm 1, same push).
    after = learner.detect(xi_r, push.u, push.index, feature_set=realigned)
    assert after.u_star.converged
    assert after.beta > 1.0 and after.beta > 10 * before.beta


def test_realign_only_moves_the_named_features(panda, xi):
    fs = corrigible.FeatureSet(
        panda,
        [
            F.Proximity("laptop", "laptop", 0.15),
            F.Proximity("laptop_wide", "laptop", 0.3, True),
            F.Height("height", 0.0, 0.5),
        ],
        {"laptop": [0.5, 0.0, 0.2]},
    )
    new = corrigible.realign(fs, ["laptop"], "laptop", [0.4, 0.3, 0.2])
    a, b = fs.waypoint_values(xi), new.waypoint_values(xi)
    np.testing.assert_array_equal(a[:, 1:], b[:, 1:])
    assert not np.allclose(a[:, 0], b[:, 0])
    # Realigning the realigned feature again replaces its shift.
    again = corrigible.realign(new, ["laptop"], "laptop", [0.3, 0.3, 0.2])
    np.testing.assert_allclose(again.features[0].shift, [0.2, -0.3, 0.0])


def test_a_learned_feature_realigns(panda, xi):
    dim = F.raw_state_dim(1)
    rng = np.random.default_rng(0)
    layers = [(rng.normal(size=(8, dim)), np.zeros(8)), (rng.normal(size=(1, 8)), np.zeros(1))]
    fs = corrigible.FeatureSet(panda, [F.Learned("mlp", layers)], {"laptop": [0.5, 0.0, 0.2]})
    new = corrigible.realign(fs, ["mlp"], "laptop", [0.47, 0.03, 0.2])
    shifted, unreachable = corrigible.shift_trajectory(panda, xi, [0.03, -0.03, 0.0])
    assert unreachable == []
    np.testing.assert_allclose(new.waypoint_values(xi), fs.waypoint_values(shifted), atol=1e-4)


# ---------------------------------------------------------------- bad input


def test_bad_input_is_a_corrigible_error(panda, xi, feature_set):
    deform = corrigible.Deformation(len(xi), 0.05, window=5)
    u = np.ones(7)
    good = [0.05, 0.0, 0.0]
    for bad in ([0.1, 0.0], [[0.1, 0.0, 0.0]], np.zeros(4)):
        with pytest.raises(ShapeError, match="delta"):
            corrigible.shift_trajectory(panda, xi, bad)
        with pytest.raises(ShapeError, match="delta"):
            corrigible.diagnose(feature_set, xi, u, deform, 6, bad)
    with pytest.raises(NonFiniteError, match="delta"):
        corrigible.shift_trajectory(panda, xi, [np.nan, 0.0, 0.0])
    with pytest.raises(ParameterError, match="delta"):
        corrigible.shift_trajectory(panda, xi, [1e5, 0.0, 0.0])
    with pytest.raises(ShapeError, match="xi"):
        corrigible.shift_trajectory(panda, xi[:, :6], good)
    with pytest.raises(ShapeError, match="u_h"):
        corrigible.diagnose(feature_set, xi, np.ones(6), deform, 6, good)
    with pytest.raises(ParameterError, match="u_h"):
        corrigible.diagnose(feature_set, xi, np.zeros(7), deform, 6, good)
    with pytest.raises(ParameterError, match="index"):
        corrigible.diagnose(feature_set, xi, u, deform, deform.last_index + 1, good)
    with pytest.raises(ParameterError, match="feature_tolerance"):
        corrigible.diagnose(feature_set, xi, u, deform, 6, good, feature_tolerance=-1.0)
    with pytest.raises(ShapeError, match="xi"):
        corrigible.diagnose(feature_set, xi[:10], u, corrigible.Deformation(20, 0.05, 5), 2, good)

    with pytest.raises(UnknownNameError, match="lamp"):
        corrigible.realign(feature_set, ["lamp"], "laptop", good)
    with pytest.raises(UnknownNameError, match="desk"):
        corrigible.realign(feature_set, ["laptop"], "desk", good)
    with pytest.raises(ShapeError, match="new_position"):
        corrigible.realign(feature_set, ["laptop"], "laptop", [0.1, 0.2])
    with pytest.raises(ParameterError):
        corrigible.realign(feature_set, [], "laptop", good)

    efficiency = corrigible.FeatureSet(panda, [F.Efficiency("e")], {"laptop": good})
    with pytest.raises(ParameterError) as err:
        corrigible.realign(efficiency, ["e"], "laptop", good)
    assert isinstance(err.value, corrigible.Error)


def test_a_verdict_on_an_unreachable_shift_is_not_reached(laptop_case):
    """Algorithm 2 with the paper's beta_Delta: when the trajectory shifted by
    Delta cannot be reached where the push moved the arm, beta_Delta compares
    other poses, so the Repairer decides nothing (no realignment, no learned
    feature), says why, and the text report shows it."""
    from corrigible.repair import Repairer

    sc, robot, _, human, xi_r, laptop = laptop_case
    learner = runner.make_learner(sc, robot)  # repaired below: not the shared one
    push = human.correct(xi_r, learner.deformation, features=["laptop"])
    detection = learner.detect(xi_r, push.u, push.index)
    far = {"laptop": laptop.train + np.array([0.0, 2.5, 0.0]), "vase": sc.object("vase").test}
    names_before = list(learner.feature_set.names)
    context = {"xi_r": xi_r, "extra": {}}
    out = Repairer(far)(learner, detection, context)
    assert out is None
    extra = context["extra"]
    assert extra["decision"] == "undecided" and "unreachable" in extra["undecided"]
    assert extra["realigned"] == [] and extra["learned"] == []
    assert list(learner.feature_set.names) == names_before
    lines = runner._diagnosis_lines(extra)
    assert any(line.startswith("  no verdict:") for line in lines)
    # The same push with the laptop where it really is does decide.
    context = {"xi_r": xi_r, "extra": {}}
    Repairer({"laptop": laptop.test, "vase": sc.object("vase").test})(learner, detection, context)
    assert context["extra"]["decision"] == "misaligned"
