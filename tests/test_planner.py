"""The trajectory optimiser: corrigible.plan and corrigible.trajectory_cost."""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible import errors

N_WAYPOINTS = 20

THETA = [1.0, 1.0]


def min_distance(robot, xi, point) -> float:
    return min(float(np.linalg.norm(robot.fk(q) - np.asarray(point))) for q in xi)


@pytest.fixture
def planned(feature_set, endpoints):
    start, goal = endpoints
    return corrigible.plan(feature_set, THETA, start, goal, N_WAYPOINTS)


def test_plan_meets_start_goal_and_limits(planned, endpoints, panda):
    start, goal = endpoints
    xi = planned.xi
    assert xi.shape == (N_WAYPOINTS, panda.dof)
    assert xi.dtype == np.float64
    np.testing.assert_array_equal(xi[0], start)
    np.testing.assert_array_equal(xi[-1], goal)
    limits = panda.joint_limits()
    assert np.all(xi >= limits[:, 0]) and np.all(xi <= limits[:, 1])


def test_plan_lowers_the_cost_of_the_straight_line(planned, feature_set, endpoints):
    xi = np.linspace(*endpoints, N_WAYPOINTS)
    seed_total, seed_feature, seed_smooth = corrigible.trajectory_cost(feature_set, THETA, xi)
    assert planned.cost < seed_total - 1e-3
    # Fewer feature costs bought with a little more path length.
    assert planned.feature_cost < seed_feature
    assert planned.smoothness_cost >= seed_smooth - 1e-12
    total, feature, smooth = corrigible.trajectory_cost(feature_set, THETA, planned.xi)
    assert total == pytest.approx(planned.cost, rel=1e-12)
    assert feature == pytest.approx(planned.feature_cost, rel=1e-12)
    assert smooth == pytest.approx(planned.smoothness_cost, rel=1e-12)


def test_trajectory_cost_is_its_definition(feature_set, xi):
    theta = [0.7, -0.2]
    total, feature, smooth = corrigible.trajectory_cost(feature_set, theta, xi, smoothness=2.5)
    assert feature == pytest.approx(float(np.dot(theta, feature_set.phi(xi))), rel=1e-12)
    assert smooth == pytest.approx(2.5 * float(np.sum(np.diff(xi, axis=0) ** 2)), rel=1e-12)
    assert total == pytest.approx(feature + smooth, rel=1e-12)


def test_a_weighted_object_is_avoided_and_a_negative_weight_attracts(
    feature_set, endpoints, panda, objects
):
    start, goal = endpoints
    xi = np.linspace(start, goal, N_WAYPOINTS)
    laptop = objects["laptop"]
    line = min_distance(panda, xi, laptop)
    away = corrigible.plan(feature_set, [3.0, 0.0], start, goal, N_WAYPOINTS).check()
    toward = corrigible.plan(feature_set, [-3.0, 0.0], start, goal, N_WAYPOINTS).check()
    assert min_distance(panda, away.xi, laptop) > line + 0.02
    assert min_distance(panda, toward.xi, laptop) < line - 0.02


def test_status_is_reported(planned):
    assert planned.status == "converged"
    assert planned.converged
    assert planned.iterations >= 1
    assert planned.check() is planned
    r = repr(planned)
    assert r.startswith("Plan(status='converged'") and f"n_waypoints={N_WAYPOINTS}" in r


def test_check_raises_on_max_iterations(feature_set, endpoints):
    start, goal = endpoints
    p = corrigible.plan(feature_set, THETA, start, goal, N_WAYPOINTS, max_iterations=1)
    assert p.status == "max_iterations"
    assert not p.converged
    assert p.iterations == 1
    with pytest.raises(errors.ConvergenceError, match="max_iterations"):
        p.check()
    # Still a usable trajectory between the endpoints.
    np.testing.assert_array_equal(p.xi[0], start)
    np.testing.assert_array_equal(p.xi[-1], goal)


def test_replanning_from_the_previous_plan_takes_fewer_iterations(feature_set, endpoints, planned):
    start, goal = endpoints
    nudged = [1.1, 0.9]
    fresh = corrigible.plan(feature_set, nudged, start, goal, N_WAYPOINTS).check()
    warm = corrigible.plan(feature_set, nudged, start, goal, N_WAYPOINTS, planned.xi).check()
    assert warm.iterations < fresh.iterations
    assert warm.cost == pytest.approx(fresh.cost, rel=1e-5)


def test_options_are_passed_through(feature_set, endpoints):
    start, goal = endpoints
    stiff = corrigible.plan(feature_set, THETA, start, goal, N_WAYPOINTS, smoothness=50.0).check()
    loose = corrigible.plan(feature_set, THETA, start, goal, N_WAYPOINTS, smoothness=0.2).check()
    assert stiff.smoothness_cost / 50.0 < loose.smoothness_cost / 0.2
    short = corrigible.plan(
        feature_set, THETA, start, goal, N_WAYPOINTS, trust_radius=0.01, max_iterations=1
    )
    assert np.max(np.abs(short.xi - np.linspace(start, goal, N_WAYPOINTS))) <= 0.01 + 1e-12


@pytest.mark.parametrize(
    "change, error, match",
    [
        ({"theta": [1.0]}, errors.ShapeError, "theta"),
        ({"theta": [np.nan, 1.0]}, errors.NonFiniteError, "theta"),
        ({"start": np.zeros(6)}, errors.ShapeError, "start"),
        ({"goal_joint3": 0.5}, errors.ParameterError, "goal"),
        ({"n_waypoints": 2}, errors.ParameterError, "n_waypoints"),
        ({"n_waypoints": -1}, errors.ParameterError, "n_waypoints"),
        ({"seed": np.zeros((N_WAYPOINTS, 6))}, errors.ShapeError, "seed"),
        ({"seed_rows": N_WAYPOINTS + 1}, errors.ShapeError, "seed"),
        ({"seed_moved": True}, errors.ParameterError, "seed"),
        ({"smoothness": 0.0}, errors.ParameterError, "smoothness"),
        ({"trust_radius": -1.0}, errors.ParameterError, "trust_radius"),
        ({"max_iterations": 0}, errors.ParameterError, "max_iterations"),
        ({"tolerance": 0.0}, errors.ParameterError, "tolerance"),
    ],
)
def test_bad_input_raises(feature_set, endpoints, change, error, match):
    start, goal = (np.array(v) for v in endpoints)
    args = {"theta": THETA, "start": start, "goal": goal, "n_waypoints": N_WAYPOINTS}
    kwargs: dict = {}
    for key, value in change.items():
        if key == "goal_joint3":
            args["goal"] = goal.copy()
            args["goal"][3] = value
        elif key == "seed_rows":
            kwargs["seed"] = np.linspace(start, goal, value)
        elif key == "seed_moved":
            seed = np.linspace(start, goal, N_WAYPOINTS)
            seed[0, 1] += 0.05
            kwargs["seed"] = seed
        elif key in args:
            args[key] = value
        else:
            kwargs[key] = value
    with pytest.raises(error, match=match) as info:
        corrigible.plan(
            feature_set, args["theta"], args["start"], args["goal"], args["n_waypoints"], **kwargs
        )
    assert isinstance(info.value, corrigible.Error)


def test_trajectory_cost_bad_input(feature_set, xi):
    with pytest.raises(errors.ShapeError):
        corrigible.trajectory_cost(feature_set, [1.0], xi)
    with pytest.raises(errors.ShapeError):
        corrigible.trajectory_cost(feature_set, THETA, xi[:, :6])
    with pytest.raises(errors.ParameterError):
        corrigible.trajectory_cost(feature_set, THETA, xi, smoothness=-1.0)
