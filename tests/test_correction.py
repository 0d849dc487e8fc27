"""optimal_correction: u* = argmin ||u||^2 s.t. Phi_S(deform(xi, u, i)) = target.

Every claim is checked from outside: the constraint through Deformation.apply and
FeatureSet.phi, stationarity from FeatureSet.jacobian and Deformation.shape, and
one solve against scipy's SLSQP on the same problem written in numpy."""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible import features as F
from corrigible.errors import ConvergenceError
from scipy.optimize import minimize

DOF = 7
INDEX = 6
FORCE = np.array([0.0, -10.0, 0.0])  # N, at the correction waypoint


def push(robot, q, force):
    """Joint torque J^T F of a Cartesian force at the end effector."""
    return robot.jacobian(q)[:3].T @ np.asarray(force, float)


def du_jacobian(fs, deform, xi, u, index, rows=None):
    """d Phi_S / d u at u: sum_t shape[t] * dPhi/dq_t of the deformed trajectory."""
    jac = fs.jacobian(deform.apply(xi, u, index))
    shape = deform.shape(index)
    out = sum(shape[t] * jac[:, t * DOF : (t + 1) * DOF] for t in range(len(xi)))
    return out if rows is None else out[rows]


def row_space_residual(j, u):
    """||u - P u|| / ||u||, P the projector onto the row space of j."""
    lam, *_ = np.linalg.lstsq(j.T, u, rcond=None)
    return np.linalg.norm(j.T @ lam - u) / max(np.linalg.norm(u), 1e-300)


DEFORMATIONS = {
    "window": lambda: corrigible.Deformation(20, 0.05, window=5),
    "whole": lambda: corrigible.Deformation(20, 0.02),
}


@pytest.fixture(params=sorted(DEFORMATIONS))
def deform(request):
    return DEFORMATIONS[request.param]()


@pytest.fixture
def u_h(panda, xi):
    return push(panda, xi[INDEX], FORCE)


@pytest.fixture
def far_set(panda, objects):
    """The fixture features plus one for an object 5 m away (flat: value and gradient 0)."""
    objs = dict(objects)
    objs["far"] = [5.0, 5.0, 5.0]
    return corrigible.FeatureSet(
        panda,
        [
            F.Proximity("laptop", "laptop", 0.15),
            F.Proximity("vase", "vase", 0.15),
            F.Proximity("far", "far", 0.15),
        ],
        objs,
    )


# ------------------------------------------------------------- a real push


@pytest.mark.parametrize("features", [None, ["vase"], ["laptop"], ["vase", "laptop"]])
def test_explains_a_push_meets_the_target_and_kkt(feature_set, xi, deform, u_h, features):
    names = feature_set.names if features is None else features
    rows = [feature_set.names.index(n) for n in names]
    full_target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    target = full_target[rows]
    c = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX, features=features)
    assert c.status == "converged" and c.converged
    assert c.check() is c
    assert c.u.shape == (DOF,)
    assert c.residual < 1e-8
    assert c.norm == pytest.approx(np.linalg.norm(c.u), rel=1e-14)
    # Independently: the deformed trajectory of u* has the target features.
    got = feature_set.phi(deform.apply(xi, c.u, INDEX))[rows]
    np.testing.assert_allclose(got, target, rtol=0, atol=1e-8)
    assert np.max(np.abs(got - target)) == pytest.approx(c.residual, abs=1e-12)
    # No more effort than the human spent (u_H itself is feasible).
    assert c.norm <= np.linalg.norm(u_h) + 1e-9
    # KKT stationarity of ||u||^2 + lambda^T g: u* is in the row space of dPhi_S/du.
    j = du_jacobian(feature_set, deform, xi, c.u, INDEX, rows)
    assert np.linalg.norm(j) > 1e-3
    assert row_space_residual(j, c.u) < 1e-7


def test_du_jacobian_helper_matches_finite_differences(feature_set, xi, deform, u_h):
    # The numpy dPhi/du used for the KKT check is itself right.
    j = du_jacobian(feature_set, deform, xi, 0.3 * u_h, INDEX)
    h = 1e-6
    fd = np.empty_like(j)
    for k in range(DOF):
        e = np.zeros(DOF)
        e[k] = h
        fd[:, k] = (
            feature_set.phi(deform.apply(xi, 0.3 * u_h + e, INDEX))
            - feature_set.phi(deform.apply(xi, 0.3 * u_h - e, INDEX))
        ) / (2 * h)
    np.testing.assert_allclose(j, fd, atol=1e-6)


def test_single_feature_needs_no_more_effort_than_the_whole_set(feature_set, xi, deform, u_h):
    # Dropping a constraint can only shorten the minimal correction.
    target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    both = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX).check()
    vase = corrigible.optimal_correction(
        feature_set, xi, target[[1]], deform, INDEX, features=["vase"]
    ).check()
    assert vase.norm <= both.norm + 1e-9


def test_the_minimal_correction_of_a_minimal_correction_is_itself(feature_set, xi, deform, u_h):
    target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    c = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX).check()
    again_target = feature_set.phi(deform.apply(xi, c.u, INDEX))
    again = corrigible.optimal_correction(feature_set, xi, again_target, deform, INDEX).check()
    np.testing.assert_allclose(again.u, c.u, atol=1e-6)


def test_agrees_with_scipy_slsqp(feature_set, xi, u_h):
    deform = corrigible.Deformation(20, 0.05, window=5)
    target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    c = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX).check()

    def constraint(u):
        return feature_set.phi(deform.apply(xi, u, INDEX)) - target

    res = minimize(
        lambda u: u @ u,
        np.zeros(DOF),
        jac=lambda u: 2 * u,
        method="SLSQP",
        constraints=[{"type": "eq", "fun": constraint}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert res.success, res.message
    assert np.max(np.abs(constraint(res.x))) < 1e-8
    assert np.linalg.norm(res.x) == pytest.approx(c.norm, rel=1e-4)
    np.testing.assert_allclose(res.x, c.u, atol=1e-3 * c.norm)
    # corrigible's point is no longer than scipy's (both are feasible).
    assert c.norm <= np.linalg.norm(res.x) + 1e-6


# ------------------------------------------------------------- trivial and flat cases


def test_target_already_met_gives_zero(feature_set, xi, deform):
    c = corrigible.optimal_correction(feature_set, xi, feature_set.phi(xi), deform, INDEX)
    assert c.status == "converged"
    np.testing.assert_array_equal(c.u, np.zeros(DOF))
    assert c.norm == 0.0 and c.residual == 0.0 and c.iterations == 0
    c = corrigible.optimal_correction(
        feature_set, xi, feature_set.phi(xi)[[1]], deform, INDEX, features=["vase"]
    )
    assert c.converged and c.norm == 0.0


def test_far_object_with_its_target_met_is_zero_and_converged(far_set, xi, deform):
    # The paper's "vase far away": the feature is flat and already where it should be.
    phi = far_set.phi(xi)
    assert phi[2] == 0.0
    assert np.all(far_set.jacobian(xi)[2] == 0.0)
    c = corrigible.optimal_correction(far_set, xi, phi[[2]], deform, INDEX, features=["far"])
    assert c.status == "converged"
    np.testing.assert_array_equal(c.u, np.zeros(DOF))
    c.check()


def test_far_object_with_an_unmet_target_is_degenerate(far_set, xi, deform):
    phi = far_set.phi(xi)
    c = corrigible.optimal_correction(far_set, xi, phi[[2]] + 0.5, deform, INDEX, features=["far"])
    assert c.status == "degenerate"
    assert not c.converged
    assert np.all(np.isfinite(c.u))
    assert c.residual == pytest.approx(0.5, abs=1e-9)
    with pytest.raises(ConvergenceError, match="degenerate"):
        c.check()


def test_a_flat_met_feature_does_not_disturb_the_others(far_set, feature_set, xi, deform, u_h):
    target = far_set.phi(deform.apply(xi, u_h, INDEX))
    assert target[2] == 0.0
    with_far = corrigible.optimal_correction(
        far_set, xi, target[[1, 2]], deform, INDEX, features=["vase", "far"]
    ).check()
    alone = corrigible.optimal_correction(
        feature_set, xi, target[[1]], deform, INDEX, features=["vase"]
    ).check()
    np.testing.assert_allclose(with_far.u, alone.u, atol=1e-9)


def test_flat_unmet_feature_in_a_set_is_not_converged(far_set, xi, deform, u_h):
    target = far_set.phi(deform.apply(xi, u_h, INDEX))
    target[2] = 0.3
    c = corrigible.optimal_correction(far_set, xi, target, deform, INDEX)
    assert not c.converged
    assert np.all(np.isfinite(c.u))
    assert c.residual == pytest.approx(0.3, abs=1e-9)
    with pytest.raises(ConvergenceError):
        c.check()


def test_flat_unmet_feature_in_a_set_is_reported_degenerate(far_set, xi, deform, u_h):
    target = far_set.phi(deform.apply(xi, u_h, INDEX))
    target[2] = 0.3
    c = corrigible.optimal_correction(far_set, xi, target, deform, INDEX)
    assert c.status == "degenerate", c


# ------------------------------------------------------------- failures are flagged


def test_unreachable_target_is_flagged(feature_set, xi):
    deform = corrigible.Deformation(20, 0.05, window=5)
    phi = feature_set.phi(xi)
    # Five waypoints move and each adds at most 1 to a proximity feature.
    c = corrigible.optimal_correction(
        feature_set, xi, [phi[0] + 10.0], deform, INDEX, features=["laptop"]
    )
    assert c.status in ("infeasible", "max_iterations")
    assert not c.converged
    assert np.all(np.isfinite(c.u)) and np.isfinite(c.residual)
    # The residual reported is the real one, and the fit moved toward the target.
    got = feature_set.phi(deform.apply(xi, c.u, INDEX))[0]
    assert c.residual == pytest.approx(abs(got - (phi[0] + 10.0)), abs=1e-12)
    assert 5.0 < c.residual < 10.0
    with pytest.raises(ConvergenceError):
        c.check()
    with pytest.raises(corrigible.Error):
        c.check()


def test_max_iterations_is_reported(feature_set, xi, u_h):
    deform = corrigible.Deformation(20, 0.05, window=5)
    target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    c = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX, max_iterations=1)
    assert c.status == "max_iterations"
    assert c.iterations <= 1
    with pytest.raises(ConvergenceError, match="max_iterations"):
        c.check()


# ------------------------------------------------------------- bounds


def test_a_loose_norm_bound_changes_nothing(feature_set, xi, deform, u_h):
    target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    free = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX).check()
    bounded = corrigible.optimal_correction(
        feature_set, xi, target, deform, INDEX, u_norm_max=2.0 * free.norm
    )
    assert bounded.status == "converged"
    np.testing.assert_allclose(bounded.u, free.u, atol=1e-6)


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.9])
def test_a_tight_norm_bound_is_respected_and_flagged(feature_set, xi, deform, u_h, fraction):
    target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    free = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX).check()
    radius = fraction * free.norm
    c = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX, u_norm_max=radius)
    # A shorter feasible u would contradict the minimality of the free solution.
    assert c.status != "converged"
    assert c.norm <= radius * (1 + 1e-6)
    assert c.residual > 1e-8


def violation(robot, traj):
    limits = robot.joint_limits()
    return max(0.0, float(np.max(limits[:, 0] - traj)), float(np.max(traj - limits[:, 1])))


@pytest.mark.parametrize("force", [[0.0, -30.0, 0.0], [20.0, -30.0, 10.0], [0.0, -20.0, -20.0]])
def test_joint_limits_keep_the_deformed_trajectory_inside(panda, feature_set, xi, force):
    deform = corrigible.Deformation(20, 0.5, window=5)
    u = push(panda, xi[INDEX], force)
    xi_h = deform.apply(xi, u, INDEX)
    assert violation(panda, xi_h) > 1.0  # the human's own push leaves the limits
    target = feature_set.phi(xi_h)
    c = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX, joint_limits=True)
    assert c.status == "converged"
    assert violation(panda, deform.apply(xi, c.u, INDEX)) <= 1e-7
    assert c.residual < 1e-8


def test_joint_limits_are_enforced_when_the_free_solution_breaks_them(panda, xi):
    # Elbow (joint 4, upper limit 0) almost straight: the free minimal correction
    # bends it past its limit; with joint_limits the answer must stay inside.
    base = xi.copy()
    base[:, 3] = -0.12
    ee = np.array([panda.fk(q) for q in base])
    fs = corrigible.FeatureSet(
        panda, [F.Proximity("laptop", "laptop", 0.15)], {"laptop": list(ee[8] - [0.1, 0.0, 0.0])}
    )
    deform = corrigible.Deformation(20, 0.2, window=5)
    target = fs.phi(base) + 1.0
    free = corrigible.optimal_correction(fs, base, target, deform, INDEX).check()
    assert violation(panda, deform.apply(base, free.u, INDEX)) > 1e-2
    c = corrigible.optimal_correction(fs, base, target, deform, INDEX, joint_limits=True)
    assert c.status == "converged"
    assert violation(panda, deform.apply(base, c.u, INDEX)) <= 1e-7
    np.testing.assert_allclose(fs.phi(deform.apply(base, c.u, INDEX)), target, atol=1e-8)
    # Minimal under the extra constraint: at least as long as the free solution.
    assert c.norm >= free.norm - 1e-9


def test_joint_limits_hold_even_when_the_solve_does_not_converge(panda, xi):
    base = xi.copy()
    base[:, 3] = -0.12
    ee = np.array([panda.fk(q) for q in base])
    off = np.array([0.1, 0.0, 0.0])
    fs = corrigible.FeatureSet(
        panda,
        [F.Proximity("laptop", "laptop", 0.15), F.Proximity("vase", "vase", 0.15)],
        {"laptop": list(ee[8] - off), "vase": list(ee[5] + off)},
    )
    deform = corrigible.Deformation(20, 0.05, window=5)
    c = corrigible.optimal_correction(
        fs, base, fs.phi(base) + 0.5, deform, INDEX, joint_limits=True
    )
    assert violation(panda, deform.apply(base, c.u, INDEX)) <= 1e-7, c


def test_an_infeasible_bounded_solve_returns_the_best_fit_in_the_ball(feature_set, xi, u_h):
    deform = corrigible.Deformation(20, 0.05, window=5)
    target = feature_set.phi(deform.apply(xi, u_h, INDEX))
    free = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX).check()
    radius = 0.5 * free.norm
    c = corrigible.optimal_correction(feature_set, xi, target, deform, INDEX, u_norm_max=radius)

    def misfit(u):
        r = feature_set.phi(deform.apply(xi, u, INDEX)) - target
        return r @ r

    ball = {"type": "ineq", "fun": lambda u: radius**2 - u @ u}
    fit = minimize(
        misfit,
        free.u * 0.5,
        method="SLSQP",
        constraints=[ball],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert misfit(c.u) <= 1.01 * fit.fun + 1e-12, (c, misfit(c.u), fit.fun)


def _laptop_moved_push():
    """compare.py's setting: the laptop_moved scenario's first plan and the simulated
    human's push on it (|u_H| about 12.2 Nm)."""
    from corrigible.runner import make_human, make_learner
    from corrigible.scenario import endpoints, load

    s = load("laptop_moved")
    robot = corrigible.Robot.from_urdf(s.urdf, s.ee_link)
    start, goal = endpoints(s, robot)
    learner = make_learner(s, robot)
    human = make_human(s, robot, np.random.default_rng(s.seed))
    xi = np.ascontiguousarray(learner.plan(start, goal, s.waypoints).xi)
    index = human.choose_index(xi, learner.deformation)
    u_h = np.asarray(human.correct(xi, learner.deformation, index=index).u, dtype=float)
    return robot, learner.deformation, xi, index, u_h


@pytest.mark.parametrize("m", [2, 5, 10])
def test_the_full_push_with_many_nearly_parallel_features_converges_within_u_h(m):
    # compare.py's M scan with the full push: M proximity features 6-10 cm off the
    # end-effector path. The merit-function SQP ended max_iterations at |u| 22.4
    # (M = 5) and 15.3 (M = 10), longer than u_H, which meets every target (issue 14).
    robot, deform, xi, index, u_h = _laptop_moved_push()
    ee = np.array([robot.fk(q) for q in xi])
    feats, objs = [], {}
    for k in range(m):
        at = (0.3 + 0.6 * k / (m - 1)) * (len(xi) - 1)
        p = np.array([np.interp(at, np.arange(len(xi)), ee[:, c]) for c in range(3)])
        a, r = 2.4 * k, 0.06 + 0.04 * ((k % 3) / 2)
        objs[f"o{k}"] = p + [r * np.cos(a), r * np.sin(a), -0.03 + 0.02 * (k % 4)]
        feats.append(F.Proximity(f"o{k}", f"o{k}", 0.15 + 0.02 * (k % 3)))
    fs = corrigible.FeatureSet(robot, feats, objs)
    target = fs.phi(deform.apply(xi, u_h, index))
    norm_h = np.linalg.norm(u_h)
    for initial in (None, u_h):
        c = corrigible.optimal_correction(fs, xi, target, deform, index, initial=initial)
        if initial is None and m > DOF and not c.converged:
            # More targets than joints: from 0 the restoration needs 72 iterations
            # here (the default limit is 50), and must say it has not arrived.
            assert c.status == "max_iterations" and c.residual > 1e-10, c
            continue
        assert c.converged, (initial is None, c)
        got = fs.phi(deform.apply(xi, c.u, index))
        assert np.abs(got - target).max() <= 1e-8
        if initial is not None:
            assert c.norm <= norm_h
        j = du_jacobian(fs, deform, xi, c.u, index)
        if m < DOF:  # with M >= dof the row space is everything
            assert row_space_residual(j, c.u) < 1e-6
