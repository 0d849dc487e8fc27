"""The simulated human: its optimal push (checked against an independent scipy
solve written with the public API), physical force pushes, where it pushes,
one-feature-at-a-time corrections, Boltzmann noise, demonstrations and FERL
feature traces."""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible import errors
from corrigible import features as F
from scipy.optimize import minimize

THETA = {"laptop": 1.0, "vase": 1.0}
EFFORT = 0.1


@pytest.fixture
def deform() -> corrigible.Deformation:
    return corrigible.Deformation(20, 0.05, window=5)


def objective(fs, theta, xi, d, index, effort, basis=None):
    """The human's cost in z and its gradient, from FeatureSet.phi/jacobian and
    Deformation.apply/shape only."""
    dof = xi.shape[1]
    b = np.eye(dof) if basis is None else basis
    w = d.shape(index)

    def f(z):
        u = b @ z
        xi_h = d.apply(xi, u, index)
        cost = theta @ fs.phi(xi_h) + effort * u @ u
        jac = fs.jacobian(xi_h).reshape(len(theta), len(w), dof)
        du = np.einsum("t,mtj->mj", w, jac)  # d Phi / d u
        return cost, b.T @ (du.T @ theta + 2.0 * effort * u)

    return f


def bfgs(f, k):
    r = minimize(f, np.zeros(k), jac=True, method="BFGS", options={"gtol": 1e-11, "maxiter": 500})
    return r.x


@pytest.mark.parametrize("push", ["torque", "force"])
def test_noiseless_push_lowers_cost_and_matches_an_independent_solve(feature_set, xi, deform, push):
    h = corrigible.SimulatedHuman(feature_set, THETA, effort=EFFORT, push=push)
    p = h.correct(xi, deform)
    assert p.status == "converged"
    assert p.cost_after < p.cost_before - 0.1
    assert p.cost_before == pytest.approx(h.true_cost(xi))
    np.testing.assert_allclose(p.xi_h, deform.apply(xi, p.u, p.index))
    basis = None if push == "torque" else panda_basis(feature_set, xi, p.index)
    f = objective(feature_set, h.theta, xi, deform, p.index, EFFORT, basis)
    z_ref = bfgs(f, 7 if basis is None else 3)
    z = p.u if basis is None else p.force
    assert np.linalg.norm(z - z_ref) < 1e-4 * max(1.0, np.linalg.norm(z_ref))
    # The same optimum through the raw binding, with its Hessian at the solution.
    c = corrigible.human_correction(
        feature_set, h.theta, xi, deform, p.index, effort=EFFORT, basis=basis
    ).check()
    np.testing.assert_allclose(c.z, z, atol=1e-12)
    assert c.gradient_norm <= 1e-9 and c.iterations > 0
    assert np.all(np.linalg.eigvalsh(c.hessian) > 0)


def panda_basis(fs, xi, index):
    return fs.robot.jacobian(xi[index])[:3].T


def test_a_force_push_is_the_joint_torque_of_a_cartesian_force(feature_set, xi, deform):
    h = corrigible.SimulatedHuman(feature_set, THETA, effort=EFFORT, push="force")
    for index in (2, 6, 10):
        p = h.correct(xi, deform, index=index)
        assert p.index == index and p.force.shape == (3,)
        jv = feature_set.robot.jacobian(xi[index])[:3]
        np.testing.assert_allclose(p.u, jv.T @ p.force, atol=1e-12)
    t = corrigible.SimulatedHuman(feature_set, THETA, effort=EFFORT, push="torque")
    assert t.correct(xi, deform, index=6).force is None


def test_choose_index_centres_the_window_on_the_costliest_waypoint(
    panda, feature_set, xi, deform, objects
):
    h = corrigible.SimulatedHuman(feature_set, THETA, effort=EFFORT)
    costs = h.waypoint_costs(xi)
    np.testing.assert_allclose(costs.sum(), h.true_cost(xi))
    peak = int(np.argmax(costs))
    i = h.choose_index(xi, deform)
    moved = np.flatnonzero(deform.shape(i))
    assert moved[0] <= peak <= moved[-1]
    # The window's middle (waypoints i+1..i+5) is within a waypoint of the peak.
    assert abs(i + 3 - peak) <= 1
    # Weights shift the peak: only the laptop matters now (peak near waypoint 11).
    laptop_only = corrigible.SimulatedHuman(feature_set, {"laptop": 1.0}, effort=EFFORT)
    peak = int(np.argmax(laptop_only.waypoint_costs(xi)))
    assert peak > 8
    assert abs(laptop_only.choose_index(xi, deform) + 3 - peak) <= 1
    # A peak next to the goal is clipped to the last usable index.
    near_goal = dict(objects, laptop=list(panda.fk(xi[-1])))
    fs = corrigible.FeatureSet(panda, [F.Proximity("laptop", "laptop", 0.05)], near_goal)
    assert corrigible.SimulatedHuman(fs, [1.0]).choose_index(xi, deform) == deform.last_index


def test_one_feature_at_a_time_ignores_the_other_weights(feature_set, xi, deform):
    a = corrigible.SimulatedHuman(feature_set, {"laptop": 1.0, "vase": 5.0}, effort=EFFORT)
    b = corrigible.SimulatedHuman(feature_set, {"laptop": 1.0, "vase": 0.0}, effort=EFFORT)
    pa = a.correct(xi, deform, index=4, features=["laptop"])
    pb = b.correct(xi, deform, index=4)
    np.testing.assert_array_equal(pa.u, pb.u)
    # The full correction of `a` does care about the vase.
    assert np.linalg.norm(a.correct(xi, deform, index=4).u - pa.u) > 0.1
    # Its true cost (all features) is still reported.
    assert pa.cost_before == pytest.approx(a.true_cost(xi))


def test_boltzmann_noise_is_the_laplace_approximation(feature_set, xi, deform):
    beta, index, n = 100.0, 3, 1500
    h = corrigible.SimulatedHuman(
        feature_set, THETA, effort=EFFORT, rationality=beta, rng=np.random.default_rng(7)
    )
    basis = panda_basis(feature_set, xi, index)
    c = corrigible.human_correction(
        feature_set, h.theta, xi, deform, index, effort=EFFORT, basis=basis
    )
    cov = np.linalg.inv(beta * c.hessian)
    draws = np.array([h.correct(xi, deform, index=index).force for _ in range(n)])
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(draws.mean(axis=0) - c.z) < 4.0 * sd / np.sqrt(n))
    # Whitened by the predicted covariance, the draws have identity covariance.
    white = np.linalg.solve(np.linalg.cholesky(cov), (draws - c.z).T)
    np.testing.assert_allclose(np.cov(white), np.eye(3), atol=0.15)
    # Same seed, same pushes.
    again = corrigible.SimulatedHuman(
        feature_set, THETA, effort=EFFORT, rationality=beta, rng=np.random.default_rng(7)
    )
    np.testing.assert_array_equal(again.correct(xi, deform, index=index).force, draws[0])


def straight_plan(fs, theta, start, goal, n_waypoints):
    return np.linspace(start, goal, n_waypoints)


def test_demonstrations(feature_set, endpoints):
    start, goal = endpoints
    rational = corrigible.SimulatedHuman(feature_set, THETA, effort=EFFORT)
    demos = rational.demonstrate(start, goal, 20, straight_plan, n=2)
    assert len(demos) == 2
    for d in demos:
        np.testing.assert_array_equal(d, np.linspace(start, goal, 20))
    noisy = [
        corrigible.SimulatedHuman(
            feature_set, THETA, effort=1.0, rationality=5.0, rng=np.random.default_rng(3)
        ).demonstrate(start, goal, 20, straight_plan, n=3)
        for _ in range(2)
    ]
    for d, again in zip(*noisy):
        np.testing.assert_array_equal(d, again)
        assert d.shape == (20, 7)
        np.testing.assert_array_equal(d[0], start)
        np.testing.assert_array_equal(d[-1], goal)
        assert np.abs(d - np.linspace(start, goal, 20)).max() > 1e-3
    assert np.abs(noisy[0][0] - noisy[0][1]).max() > 1e-3
    with pytest.raises(errors.ShapeError):
        rational.demonstrate(start, goal, 20, lambda *a: np.zeros((19, 7)))


def test_feature_traces_go_from_high_to_low(panda, feature_set, xi):
    h = corrigible.SimulatedHuman(feature_set, THETA, rng=np.random.default_rng(1))
    limits = panda.joint_limits()
    traces = h.feature_traces("laptop", 4, 15, panda, xi[11])
    assert len(traces) == 4
    for t in traces:
        assert 2 <= t.shape[0] <= 15 and t.shape[1] == 7
        assert np.all(t >= limits[:, 0]) and np.all(t <= limits[:, 1])
        values = feature_set.waypoint_values(t)[:, 0]
        assert np.all(np.diff(values) < 0), values
        assert values[0] - values[-1] > 0.1
    # Segment features have no per-configuration traces.
    fs = corrigible.FeatureSet(panda, [F.Efficiency("efficiency")])
    with pytest.raises(errors.ParameterError):
        corrigible.SimulatedHuman(fs, [1.0]).feature_traces("efficiency", 1, 5, panda, xi[0])


def test_top_start_traces_start_equally_high_and_end_low(panda, feature_set, xi):
    # FERL's equivalence pairs assume every trace starts equally high and ends
    # equally low; start="top" and end_fraction give the human such traces.
    h = corrigible.SimulatedHuman(feature_set, THETA, rng=np.random.default_rng(2))
    best = h.feature_traces("laptop", 6, 60, panda, xi[11], step=0.03)
    top = h.feature_traces(
        "laptop", 6, 60, panda, xi[11], step=0.03, start="top", end_fraction=0.05, wander=0.5
    )
    first = lambda ts: np.array([feature_set.waypoint_values(t)[0, 0] for t in ts])  # noqa: E731
    # Climbed to a local maximum of exp(-d^2 / 2 sigma^2): close to its peak of 1.
    assert first(top).min() > 0.9 and first(top).min() > first(best).min()
    assert np.ptp(first(top)) < 0.1
    for t in top:
        values = feature_set.waypoint_values(t)[:, 0]
        assert np.all(np.diff(values) < 0)
        # Stopped once the value was at 5 % of its start, or ran out of steps.
        assert np.all(values[:-1] > 0.05 * values[0])
        assert values[-1] <= 0.05 * values[0] or len(t) == 60


def test_bad_input_raises_corrigible_errors(feature_set, xi, deform, panda):
    H = corrigible.SimulatedHuman
    cases = [
        (errors.ShapeError, lambda: H(feature_set, [1.0])),
        (errors.UnknownNameError, lambda: H(feature_set, {"cup": 1.0})),
        (errors.NonFiniteError, lambda: H(feature_set, [1.0, np.nan])),
        (errors.ParameterError, lambda: H(feature_set, THETA, effort=0.0)),
        (errors.ParameterError, lambda: H(feature_set, THETA, rationality=-1.0)),
        (errors.ParameterError, lambda: H(feature_set, THETA, push="kick")),
    ]
    h = H(feature_set, THETA, effort=EFFORT)
    cases += [
        (errors.ParameterError, lambda: h.correct(xi, deform, index=deform.last_index + 1)),
        (errors.UnknownNameError, lambda: h.correct(xi, deform, features=["cup"])),
        (errors.ShapeError, lambda: h.correct(xi[:, :6], deform)),
        (errors.ShapeError, lambda: h.choose_index(xi[:10], deform)),
        (errors.UnknownNameError, lambda: h.feature_traces("cup", 1, 5, panda, xi[0])),
        (errors.ParameterError, lambda: h.feature_traces("laptop", 0, 5, panda, xi[0])),
        (errors.ShapeError, lambda: h.feature_traces("laptop", 1, 5, panda, xi[0, :3])),
        (errors.ParameterError, lambda: h.feature_traces("laptop", 1, 5, panda, xi[0], start="x")),
        (
            errors.ParameterError,
            lambda: h.feature_traces("laptop", 1, 5, panda, xi[0], end_fraction=1.0),
        ),
        (errors.ParameterError, lambda: h.feature_traces("laptop", 1, 5, panda, xi[0], wander=-1)),
    ]
    hc = corrigible.human_correction
    cases += [
        (errors.ShapeError, lambda: hc(feature_set, [1.0], xi, deform, 3)),
        (errors.NonFiniteError, lambda: hc(feature_set, [1.0, np.inf], xi, deform, 3)),
        (errors.ParameterError, lambda: hc(feature_set, [1.0, 1.0], xi, deform, 3, effort=-1.0)),
        (errors.ParameterError, lambda: hc(feature_set, [1.0, 1.0], xi, deform, 3, tolerance=0.0)),
        (errors.ParameterError, lambda: hc(feature_set, [1.0, 1.0], xi, deform, 99)),
        (errors.ShapeError, lambda: hc(feature_set, [1.0, 1.0], xi, deform, 3, basis=np.eye(3))),
        (
            errors.ParameterError,
            lambda: hc(feature_set, [1.0, 1.0], xi, deform, 3, basis=np.zeros((7, 2))),
        ),
        (
            errors.ConvergenceError,
            lambda: hc(feature_set, [1.0, 1.0], xi, deform, 3, max_iterations=0).check(),
        ),
    ]
    for cls, call in cases:
        with pytest.raises(cls) as info:
            call()
        assert isinstance(info.value, corrigible.Error)
    c = hc(feature_set, [1.0, 1.0], xi, deform, 3, max_iterations=0)
    assert c.status == "max_iterations" and not c.converged
