"""The explained share (corrigible.explain) against independent truth: finite
differences for its gradient, the human's own optimality condition (a rational
push about one feature has share 1 at any effort), and closed-form cases."""

import corrigible as cg
import numpy as np
import pytest
from corrigible.explain import explained_shares, push_basis
from corrigible.human import SimulatedHuman


@pytest.fixture(scope="module")
def world(panda):
    fs = cg.FeatureSet(
        panda,
        [
            cg.features.Proximity("laptop", "laptop", sigma=0.15),
            cg.features.Proximity("vase", "vase", sigma=0.10),
        ],
        {"laptop": [0.5, 0.05, 0.1], "vase": [0.4, 0.3, 0.1]},
    )
    down = np.diag([1.0, -1.0, -1.0])
    q0 = panda.ik([0.3, 0.45, 0.2], np.array([0, -0.3, 0, -2.2, 0, 2.0, 0.8]), orientation=down)
    q1 = panda.ik([0.62, -0.2, 0.2], q0, orientation=down)
    xi = np.linspace(q0, q1, 20)
    return fs, xi, cg.Deformation(20, 0.05, window=5)


def test_push_basis_is_orthonormal_and_spans_the_force_torques(panda, world):
    _, xi, _ = world
    b = push_basis(panda, xi[6], "force")
    assert b.shape == (7, 3)
    assert np.allclose(b.T @ b, np.eye(3), atol=1e-12)
    jv = panda.jacobian(xi[6])[:3].T
    # Every J_v^T F lies in the span.
    assert np.allclose(b @ (b.T @ jv), jv, atol=1e-10)
    assert np.array_equal(push_basis(panda, xi[6], "torque"), np.eye(7))
    with pytest.raises(cg.errors.ParameterError, match="push"):
        push_basis(panda, xi[6], "wrench")


def test_the_gradient_matches_finite_differences(panda, world):
    """share and sensitivity come from g = d Phi / d y at y_H; check g by
    central differences of Phi(xi_R + deform(B y))."""
    fs, xi, deform = world
    b = push_basis(panda, xi[6], "force")
    y = np.array([1.0, -2.0, 0.5])
    u = b @ y
    shares = explained_shares(fs, xi, u, deform, 6, b)
    h = 1e-5
    for i, f in enumerate(shares.features):
        g = np.array(
            [
                (
                    fs.phi(deform.apply(xi, b @ (y + h * e), 6))[i]
                    - fs.phi(deform.apply(xi, b @ (y - h * e), 6))[i]
                )
                / (2 * h)
                for e in np.eye(3)
            ]
        )
        assert f.sensitivity == pytest.approx(np.linalg.norm(g), rel=1e-5)
        cos = -(g @ y) / (np.linalg.norm(g) * np.linalg.norm(y))
        assert f.cosine == pytest.approx(cos, abs=1e-6)
        assert f.share == pytest.approx(max(cos, 0.0) ** 2, abs=1e-6)


@pytest.mark.parametrize("effort", [1e-4, 1e-3, 1e-2, 1e-1])
def test_a_rational_push_about_one_feature_is_fully_explained_at_any_effort(world, effort):
    """The human's stationarity condition theta g + 2 lambda y = 0 makes the
    share of the feature it corrects for exactly 1, whatever the push' size."""
    fs, xi, deform = world
    human = SimulatedHuman(fs, [0.0, 3.0], effort=effort)
    push = human.correct(xi, deform, index=6)
    b = push_basis(fs.robot, xi[6], "force")
    s = explained_shares(fs, xi, push.u, deform, 6, b).by_name()
    assert s["vase"].share > 1 - 1e-6
    assert s["vase"].cosine > 0  # the push lowers the feature it is about
    assert s["vase"].change < 0


def test_a_push_that_raises_a_feature_is_not_explained_by_it(world):
    fs, xi, deform = world
    human = SimulatedHuman(fs, [0.0, 3.0], effort=1e-2)
    push = human.correct(xi, deform, index=6)
    b = push_basis(fs.robot, xi[6], "force")
    s = explained_shares(fs, xi, -push.u, deform, 6, b).by_name()
    assert s["vase"].cosine < -0.9
    assert s["vase"].share == 0.0


def test_a_push_that_moves_no_feature_explains_nothing(panda, world):
    """Turning the last joint does not move the grasp point: no feature
    changes, every share is 0 (to round-off)."""
    fs, xi, deform = world
    u = np.zeros(7)
    u[6] = 5.0
    s = explained_shares(fs, xi, u, deform, 6, None)
    assert all(f.share < 1e-12 for f in s.features)
    assert all(abs(f.change) < 1e-12 for f in s.features)
    assert all(f.sensitivity > 1e-3 for f in s.features)  # they do respond to other pushes


def test_bad_input_is_refused(world):
    fs, xi, deform = world
    with pytest.raises(cg.errors.ShapeError, match="u_h"):
        explained_shares(fs, xi, np.zeros(6), deform, 6)
    with pytest.raises(cg.errors.NonFiniteError):
        explained_shares(fs, xi, np.full(7, np.nan), deform, 6)
    with pytest.raises(cg.errors.ShapeError, match="basis"):
        explained_shares(fs, xi, np.ones(7), deform, 6, np.ones((6, 3)))


def test_joint_share_closed_form_and_optimality():
    """joint_share against closed forms and the KKT conditions of its
    non-negative least squares, on random problems in 3 and 7 dimensions."""
    from corrigible.explain import joint_share

    rng = np.random.default_rng(0)
    for k in (3, 7):
        for _ in range(50):
            g = rng.normal(size=(int(rng.integers(1, 6)), k))
            # A push along a non-negative combination is fully explained.
            c = rng.uniform(0.1, 2.0, size=len(g)) * (rng.random(len(g)) < 0.7)
            if len(g) <= k and c.any():
                share, parts = joint_share(g, -(c @ g))
                assert share == pytest.approx(1.0, abs=1e-9)
                assert parts.sum() == pytest.approx(share, abs=1e-9)
            # Any push: the residual is optimal (KKT of min ||y + G^T c||, c >= 0).
            y = rng.normal(size=k)
            share, parts = joint_share(g, y)
            assert 0.0 <= share <= 1.0 + 1e-12
            assert parts.sum() == pytest.approx(share, abs=1e-9)
            coef = np.where(np.abs(g @ y) > 0, parts * (y @ y) / -(g @ y), 0.0)
            r = y + coef @ g
            grad = g @ r  # d/dc of ||r||^2 / 2
            assert np.all(coef >= 0)
            assert np.all(grad >= -1e-9)  # no coefficient wants to grow
            assert np.all(np.abs(grad[coef > 1e-12]) < 1e-9)  # active ones are stationary
    # A push opposite to every gradient's descent is not explained at all.
    g = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert joint_share(g, np.array([1.0, 1.0, 0.0]))[0] == 0.0
    # Each of two features explains half of a push along their sum.
    share, parts = joint_share(g, np.array([-1.0, -1.0, 0.0]))
    assert share == pytest.approx(1.0) and parts == pytest.approx([0.5, 0.5])
    with pytest.raises(ValueError):
        joint_share(np.ones((13, 3)), np.ones(3))


def test_a_human_weighing_two_features_is_explained_jointly(world):
    """Assumption 1 off: a rational human who weighs both features pushes along
    a combination of their descents, so neither alone explains it but the two
    together do, at any effort."""
    from corrigible.explain import joint_share

    fs, xi, deform = world
    for effort in (1e-3, 1e-1):
        human = SimulatedHuman(fs, [2.0, 3.0], effort=effort)
        push = human.correct(xi, deform, index=6)
        b = push_basis(fs.robot, xi[6], "force")
        s = explained_shares(fs, xi, push.u, deform, 6, b)
        share, parts = joint_share(s.gradients, s.y)
        assert share > 1 - 1e-6
        assert np.all(parts > 0)
        assert max(f.share for f in s.features) < share - 1e-3
