"""Deformation: xi_H = xi_R + mu A^-1 U_H, windowed and whole-trajectory forms,
checked against the matrices built here in numpy."""

from __future__ import annotations

import corrigible
import numpy as np
import pytest


def second_difference(n: int) -> np.ndarray:
    """The (n+2) x n second-difference matrix K: column j is (1, -2, 1) at rows j..j+2."""
    k = np.zeros((n + 2, n))
    for j in range(n):
        k[j, j] = 1.0
        k[j + 1, j] = -2.0
        k[j + 2, j] = 1.0
    return k


def whole_a(t: int) -> np.ndarray:
    """A = K^T K over all t waypoints (t x t)."""
    k = second_difference(t)
    return k.T @ k


# ------------------------------------------------------------- windowed form


@pytest.mark.parametrize(
    "t, mu, window, index",
    [(20, 0.05, 5, 6), (20, 1.0, 5, 0), (12, 0.3, 3, 7), (30, 0.1, 10, 2), (8, 2.0, 1, 3)],
)
def test_window_shape_solves_r_h_equal_c_e1(t, mu, window, index):
    d = corrigible.Deformation(t, mu, window=window)
    s = d.shape(index)
    assert s.shape == (t,)
    h = s[index + 1 : index + 1 + window]
    # Nothing outside the window.
    outside = np.delete(s, np.arange(index + 1, index + 1 + window))
    assert np.all(outside == 0.0)
    # R h is a positive multiple of e_1.
    k = second_difference(window)
    rh = (k.T @ k) @ h
    assert rh[0] > 0.0
    np.testing.assert_allclose(rh[1:], 0.0, atol=1e-12 * abs(rh[0]))
    # Equivalently, h is the first column of R^-1 up to scale.
    r_inv_e1 = np.linalg.solve(k.T @ k, np.eye(window)[:, 0])
    np.testing.assert_allclose(h, r_inv_e1 * (h[0] / r_inv_e1[0]), rtol=1e-12)
    # The norm convention, mu included.
    assert np.linalg.norm(h) == pytest.approx(mu * np.sqrt(window), rel=1e-12)


def test_window_shape_is_the_same_for_every_index_only_shifted():
    d = corrigible.Deformation(20, 0.05, window=5)
    ref = d.shape(0)[1:6]
    for i in range(d.last_index + 1):
        np.testing.assert_array_equal(d.shape(i)[i + 1 : i + 6], ref)


def test_window_shape_scales_linearly_with_mu():
    a = corrigible.Deformation(20, 1.0, window=5).shape(4)
    b = corrigible.Deformation(20, 0.07, window=5).shape(4)
    np.testing.assert_allclose(b, 0.07 * a, rtol=1e-14, atol=0)


def test_window_properties_and_last_index():
    d = corrigible.Deformation(20, 0.05, window=5)
    assert d.n_waypoints == 20
    assert d.mu == 0.05
    assert d.window == 5
    # The window of the last index ends on waypoint T-2, before the goal.
    assert d.last_index == 20 - 2 - 5
    s = d.shape(d.last_index)
    assert s[-1] == 0.0 and s[-2] != 0.0
    with pytest.raises(ValueError):
        d.shape(d.last_index + 1)


def test_windowed_apply_moves_only_the_window_and_never_start_or_goal(xi):
    d = corrigible.Deformation(20, 0.05, window=5)
    rng = np.random.default_rng(0)
    for index in (0, 6, d.last_index):
        u = rng.normal(size=7)
        out = d.apply(xi, u, index)
        assert out.shape == xi.shape
        moved = np.any(out != xi, axis=1)
        expected = np.zeros(20, bool)
        expected[index + 1 : index + 6] = True
        np.testing.assert_array_equal(moved, expected)
        np.testing.assert_array_equal(out[0], xi[0])
        np.testing.assert_array_equal(out[-1], xi[-1])
        # The correction waypoint itself stays put in the windowed form.
        np.testing.assert_array_equal(out[index], xi[index])


def test_windowed_apply_equals_xi_plus_outer_shape_u(xi):
    d = corrigible.Deformation(20, 0.05, window=5)
    u = np.array([1.0, -2.0, 0.5, 3.0, 0.0, -1.0, 0.25])
    np.testing.assert_allclose(d.apply(xi, u, 6), xi + np.outer(d.shape(6), u), rtol=0, atol=1e-14)


def test_apply_is_linear_in_u_and_separable_per_joint(xi):
    d = corrigible.Deformation(20, 0.05, window=5)
    rng = np.random.default_rng(1)
    u, v = rng.normal(size=7), rng.normal(size=7)
    a, b = 2.5, -0.75

    def delta(w):
        return d.apply(xi, w, 4) - xi

    np.testing.assert_allclose(
        delta(a * u + b * v), a * delta(u) + b * delta(v), rtol=0, atol=1e-13
    )
    np.testing.assert_allclose(delta(np.zeros(7)), 0.0, atol=0)
    # Joint j of the deformation depends on u_j only.
    e3 = np.zeros(7)
    e3[3] = 1.0
    dj = delta(e3)
    assert np.all(np.delete(dj, 3, axis=1) == 0.0)
    np.testing.assert_allclose(dj[:, 3], d.shape(4), rtol=0, atol=1e-15)


def test_apply_does_not_modify_its_input(xi):
    d = corrigible.Deformation(20, 0.05, window=5)
    before = xi.copy()
    d.apply(xi, np.ones(7), 3)
    np.testing.assert_array_equal(xi, before)


# ------------------------------------------------------------- whole form


@pytest.mark.parametrize("t, mu", [(20, 0.05), (12, 0.5), (7, 1.0)])
def test_whole_shape_is_the_index_column_of_a_inverse(t, mu):
    d = corrigible.Deformation(t, mu)
    assert d.window is None
    assert d.last_index == t - 1
    a = whole_a(t)
    for index in range(t):
        col = np.linalg.solve(a, np.eye(t)[:, index])
        expected = col * (mu * np.sqrt(t) / np.linalg.norm(col))
        s = d.shape(index)
        assert s.shape == (t,)
        np.testing.assert_allclose(s, expected, rtol=1e-10, atol=1e-14 * mu)
        assert np.linalg.norm(s) == pytest.approx(mu * np.sqrt(t), rel=1e-12)
        # Positive everywhere (A^-1 of K^T K is elementwise positive), peak at index.
        assert np.all(s > 0)
        # A s is a multiple of e_index.
        a_s = a @ s
        np.testing.assert_allclose(np.delete(a_s, index), 0.0, atol=1e-9 * abs(a_s[index]))


def test_whole_apply_equals_xi_plus_outer_shape_u(xi):
    d = corrigible.Deformation(20, 0.02, window=None)
    u = np.array([0.3, 1.0, -0.5, 0.0, 2.0, -1.5, 0.1])
    for index in (0, 6, 19):
        out = d.apply(xi, u, index)
        np.testing.assert_allclose(out, xi + np.outer(d.shape(index), u), rtol=0, atol=1e-14)
        # The whole form moves every waypoint, start and goal included.
        assert np.all(np.any(out != xi, axis=1))


def test_whole_apply_is_linear_in_u(xi):
    d = corrigible.Deformation(20, 0.02)
    rng = np.random.default_rng(2)
    u, v = rng.normal(size=7), rng.normal(size=7)
    lhs = d.apply(xi, 3.0 * u - v, 10) - xi
    rhs = 3.0 * (d.apply(xi, u, 10) - xi) - (d.apply(xi, v, 10) - xi)
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-13)


def test_whole_form_rejects_an_index_past_the_end():
    d = corrigible.Deformation(10, 0.1)
    with pytest.raises(ValueError):
        d.shape(10)


def test_apply_works_on_any_dof():
    # apply is not tied to a robot: a 2-joint trajectory of zeros.
    d = corrigible.Deformation(10, 1.0, window=3)
    out = d.apply(np.zeros((10, 2)), [1.0, -2.0], 2)
    np.testing.assert_allclose(out[:, 0], d.shape(2))
    np.testing.assert_allclose(out[:, 1], -2.0 * d.shape(2))
