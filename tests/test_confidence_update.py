"""Confidence beta-hat, the chi-square relevance model and the weight updates,
against hand-computed values and scipy.stats."""

from __future__ import annotations

import math

import corrigible
import numpy as np
import pytest
from corrigible import RelevanceModel, chi2_pdf, confidence, confidence_detail, update_weights
from scipy import stats

# ------------------------------------------------------------- confidence


@pytest.mark.parametrize(
    "u_h, u_star, lam, k, expected",
    [
        # gap = 25 - 9 = 16, k = dim = 2: 2 / (2 * 0.5 * 16)
        ([3.0, 4.0], [0.0, 3.0], 0.5, None, 0.125),
        ([3.0, 4.0], [0.0, 3.0], 1.0, None, 2.0 / 32.0),
        ([3.0, 4.0], [0.0, 3.0], 1.0, 3.0, 3.0 / 32.0),
        # u* = 0: the features explain nothing, gap = ||u_h||^2 = 14, k = 3
        ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 0.1, None, 3.0 / (2 * 0.1 * 14.0)),
        ([2.0], [1.0], 2.0, None, 1.0 / (2 * 2.0 * 3.0)),
        # seven joints, ||u_h||^2 = 7, ||u*||^2 = 1
        ([1.0] * 7, [1.0] + [0.0] * 6, 1.0, None, 7.0 / 12.0),
    ],
)
def test_confidence_hand_computed(u_h, u_star, lam, k, expected):
    beta, kind = confidence_detail(u_h, u_star, lam, k)
    assert kind == "finite"
    assert beta == pytest.approx(expected, rel=1e-14)
    assert confidence(u_h, u_star, lam=lam, k=k) == pytest.approx(expected, rel=1e-14)


def test_confidence_defaults_are_lambda_one_and_k_the_dimension():
    assert confidence([3.0, 4.0], [0.0, 3.0]) == pytest.approx(2.0 / 32.0, rel=1e-14)
    assert confidence(np.array([3.0, 4.0]), np.array([0.0, 3.0])) == pytest.approx(1 / 16)


def test_confidence_falls_as_the_gap_grows():
    u_h = [3.0, 4.0]
    betas = [confidence(u_h, [0.0, s], lam=0.5) for s in (4.5, 4.0, 3.0, 2.0, 0.0)]
    assert all(a > b for a, b in zip(betas, betas[1:]))


@pytest.mark.parametrize(
    "u_star", [[3.0, 4.0], [4.0, 3.0], [0.0, 5.0], [-3.0, -4.0], [3.0, 4.0 - 1e-10]]
)
def test_confidence_capped_when_u_star_explains_u_h_exactly(u_star):
    # Equal norms (to within 1e-9 of ||u_h||^2): infinite confidence, capped.
    beta, kind = confidence_detail([3.0, 4.0], u_star, 0.5)
    assert kind == "capped"
    assert beta == 1e6
    beta, kind = confidence_detail([3.0, 4.0], u_star, 0.5, None, 250.0)
    assert (beta, kind) == (250.0, "capped")
    assert confidence([3.0, 4.0], u_star, lam=0.5, beta_max=42.0) == 42.0


def test_confidence_excess_uses_the_magnitude_of_the_gap():
    # ||u*||^2 = 100 > ||u_h||^2 = 25: gap -75, beta = 2 / (2 * 0.5 * 75).
    beta, kind = confidence_detail([3.0, 4.0], [6.0, 8.0], 0.5)
    assert kind == "excess"
    assert beta == pytest.approx(2.0 / 75.0, rel=1e-14)
    # Symmetric in the sign of the gap: same |gap| as u* = 0 against ||u_h||^2 = 75.
    b_fin, k_fin = confidence_detail([5.0, math.sqrt(50.0)], [0.0, 0.0], 0.5)
    assert k_fin == "finite"
    assert beta == pytest.approx(b_fin, rel=1e-12)


def test_finite_and_excess_are_still_capped_at_beta_max():
    # gap = 25 - (4 - 1e-4)^2 - 9 ~ 8e-4 > tol 2.5e-8: finite branch, beta ~ 1250.
    beta, kind = confidence_detail([3.0, 4.0], [3.0, 4.0 - 1e-4], 1.0, None, 100.0)
    assert (beta, kind) == (100.0, "finite")
    beta, kind = confidence_detail([3.0, 4.0], [3.0, 4.0 + 1e-4], 1.0, None, 100.0)
    assert (beta, kind) == (100.0, "excess")
    gap = 25.0 - (9.0 + (4.0 - 1e-4) ** 2)
    beta, kind = confidence_detail([3.0, 4.0], [3.0, 4.0 - 1e-4], 1.0)
    assert kind == "finite"
    assert beta == pytest.approx(2.0 / (2.0 * gap), rel=1e-9)


# ------------------------------------------------------------- chi-square density


@pytest.mark.parametrize("df", [0.5, 1.0, 1.837, 2.0, 2.8, 5.0, 30.0])
@pytest.mark.parametrize(
    "loc, scale", [(0.0, 1.0), (0.0, 0.4213), (0.0, 0.1506), (0.3, 2.5), (-1.0, 0.7)]
)
def test_chi2_pdf_matches_scipy(df, loc, scale):
    xs = loc + scale * np.array([1e-6, 1e-3, 0.05, 0.3, 1.0, 1.7, 2.0, 4.0, 10.0, 40.0, 200.0])
    xs = np.concatenate([xs, [loc - 0.5, loc - 1e-9, -5.0]])
    for x in xs:
        ours = chi2_pdf(float(x), df, loc, scale)
        ref = stats.chi2.pdf(x, df, loc=loc, scale=scale)
        if ref == 0.0:
            assert ours == 0.0 or abs(ours) < 1e-300, (x, ours)
        else:
            assert ours == pytest.approx(ref, rel=1e-10), (x, df, loc, scale)


@pytest.mark.parametrize("df", [1.0, 1.837, 2.0, 2.8])
def test_chi2_pdf_at_the_support_edge_matches_scipy(df):
    for loc, scale in [(0.0, 1.0), (0.5, 0.25)]:
        ours = chi2_pdf(loc, df, loc, scale)
        ref = stats.chi2.pdf(loc, df, loc=loc, scale=scale)
        assert ours == ref or ours == pytest.approx(ref, rel=1e-12), (df, ours, ref)


def test_chi2_pdf_default_loc_and_scale():
    for x in (0.1, 1.0, 3.0):
        assert chi2_pdf(x, 3.0) == pytest.approx(stats.chi2.pdf(x, 3.0), rel=1e-12)


# ------------------------------------------------------------- relevance model


def bayes(beta, relevant, irrelevant, prior):
    f1 = stats.chi2.pdf(beta, relevant[0], loc=relevant[1], scale=relevant[2])
    f0 = stats.chi2.pdf(beta, irrelevant[0], loc=irrelevant[1], scale=irrelevant[2])
    return prior * f1 / (prior * f1 + (1 - prior) * f0)


def test_relevance_model_defaults():
    m = RelevanceModel()
    assert m.relevant == (2.8, 0.0, 0.4213)
    assert m.irrelevant == (1.837, 0.0, 0.1506)
    assert m.prior_relevant == 0.5


BETAS = [1e-4, 0.003, 0.05, 0.1, 0.27, 0.4, 0.68, 1.0, 3.1, 8.0, 30.0]


@pytest.mark.parametrize("beta", BETAS)
def test_p_relevant_default_is_bayes_with_scipy_densities(beta):
    m = RelevanceModel()
    expected = bayes(beta, m.relevant, m.irrelevant, 0.5)
    assert m.p_relevant(beta) == pytest.approx(expected, rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("beta", BETAS)
def test_p_relevant_custom_model_and_prior(beta):
    rel, irr, prior = (4.0, 0.1, 0.8), (1.5, 0.0, 0.3), 0.2
    m = RelevanceModel(relevant=rel, irrelevant=irr, prior_relevant=prior)
    assert m.relevant == rel and m.irrelevant == irr and m.prior_relevant == prior
    expected = bayes(beta, rel, irr, prior)
    assert m.p_relevant(beta) == pytest.approx(expected, rel=1e-9, abs=1e-15)


def test_p_relevant_limits_and_monotonicity():
    m = RelevanceModel()
    assert m.p_relevant(0.0) == 0.0  # irrelevant density is infinite at 0 (df < 2)
    assert m.p_relevant(1e6) == 1.0  # the relevant density has the heavier tail
    grid = np.geomspace(1e-4, 50.0, 200)
    p = np.array([m.p_relevant(b) for b in grid])
    assert np.all((p >= 0.0) & (p <= 1.0))
    # Increasing, strictly until it saturates at 1.0 in floating point.
    assert np.all(np.diff(p) >= 0.0)
    below = p < 1.0 - 1e-12
    assert below.sum() > 100
    assert np.all(np.diff(p[below]) > 0.0)
    # The paper's ranges: irrelevant pushes at beta <= 0.27, relevant ones >= 0.4.
    assert m.p_relevant(0.05) < 0.5 < m.p_relevant(1.0)


def test_prior_shifts_the_log_odds_exactly():
    a, b = RelevanceModel(prior_relevant=0.5), RelevanceModel(prior_relevant=0.9)
    for beta in (0.1, 0.5, 2.0):
        pa, pb = a.p_relevant(beta), b.p_relevant(beta)
        logit = np.log(pb / (1 - pb)) - np.log(pa / (1 - pa))
        assert logit == pytest.approx(np.log(9.0), rel=1e-9)


# ------------------------------------------------------------- weight updates

THETA = np.array([1.0, 2.0, 0.5])
PHI_H = np.array([3.0, 1.0, 2.0])
PHI_R = np.array([1.0, 1.5, 2.5])  # phi_h - phi_r = (2, -0.5, -0.5)


def test_plain_update_hand_computed():
    theta, gamma = update_weights(THETA, PHI_H, PHI_R, alpha=0.25)
    assert gamma == 1.0
    np.testing.assert_allclose(theta, [0.5, 2.125, 0.625], rtol=1e-15)
    # Default alpha is 1; 1 - 2 = -1 is clipped at theta_min = 0.
    theta, _ = update_weights(THETA, PHI_H, PHI_R)
    np.testing.assert_allclose(theta, [0.0, 2.5, 1.0], rtol=1e-15)
    # Inputs untouched.
    np.testing.assert_array_equal(THETA, [1.0, 2.0, 0.5])


def test_plain_update_pushing_away_raises_the_weight():
    # The human moved the trajectory away from an object: its proximity fell,
    # so the weight of that cost rises.
    theta, _ = update_weights([1.0], [2.0], [3.0], alpha=0.5)
    assert theta[0] == pytest.approx(1.5)


def test_plain_update_per_feature_alpha():
    alpha = np.array([0.1, 1.0, 2.0])
    theta, gamma = update_weights(THETA, PHI_H, PHI_R, alpha=alpha)
    assert gamma == 1.0
    np.testing.assert_allclose(theta, THETA - alpha * (PHI_H - PHI_R), rtol=1e-15)
    np.testing.assert_allclose(theta, [0.8, 2.5, 1.5], rtol=1e-15)
    # A list works as well as an array.
    theta2, _ = update_weights(list(THETA), list(PHI_H), list(PHI_R), alpha=list(alpha))
    np.testing.assert_array_equal(theta, theta2)


def test_plain_update_clipping():
    theta, _ = update_weights(THETA, PHI_H, PHI_R, alpha=1.0, theta_min=-np.inf)
    np.testing.assert_allclose(theta, [-1.0, 2.5, 1.0], rtol=1e-15)
    theta, _ = update_weights(THETA, PHI_H, PHI_R, alpha=1.0, theta_min=0.2, theta_max=2.0)
    np.testing.assert_allclose(theta, [0.2, 2.0, 1.0], rtol=1e-15)
    theta, _ = update_weights(THETA, PHI_H, PHI_R, alpha=1.0, theta_min=-5.0, theta_max=0.9)
    np.testing.assert_allclose(theta, [-1.0, 0.9, 0.9], rtol=1e-15)
    # No step, but the box still applies.
    theta, _ = update_weights(THETA, PHI_R, PHI_R, theta_min=0.75, theta_max=1.5)
    np.testing.assert_allclose(theta, [1.0, 1.5, 0.75], rtol=1e-15)


@pytest.mark.parametrize("beta", [0.003, 0.09, 0.27, 0.68, 3.1, 1e6])
def test_confidence_weighted_update_scales_the_step_by_p_relevant(beta):
    gamma_ref = RelevanceModel().p_relevant(beta)
    theta, gamma = update_weights(THETA, PHI_H, PHI_R, alpha=0.5, beta=beta, theta_min=-np.inf)
    assert gamma == pytest.approx(gamma_ref, rel=1e-12, abs=1e-300)
    np.testing.assert_allclose(theta, THETA - 0.5 * gamma_ref * (PHI_H - PHI_R), rtol=1e-12)
    if beta > 100:
        assert gamma == 1.0  # both scipy densities underflow here; the limit is 1
        return
    # And against scipy directly.
    m = RelevanceModel()
    assert gamma == pytest.approx(bayes(beta, m.relevant, m.irrelevant, 0.5), rel=1e-9, abs=1e-15)


def test_confidence_weighted_update_per_feature_alpha_and_custom_model():
    model = RelevanceModel(relevant=(3.0, 0.0, 0.5), irrelevant=(1.5, 0.0, 0.1), prior_relevant=0.3)
    alpha = np.array([0.2, 0.4, 1.0])
    beta = 0.5
    theta, gamma = update_weights(THETA, PHI_H, PHI_R, alpha=alpha, beta=beta, model=model)
    g = model.p_relevant(beta)
    assert gamma == pytest.approx(g, rel=1e-14)
    np.testing.assert_allclose(
        theta, np.clip(THETA - alpha * g * (PHI_H - PHI_R), 0, None), rtol=1e-12
    )


def test_confidence_weighted_update_with_zero_beta_does_not_move():
    theta, gamma = update_weights(THETA, PHI_H, PHI_R, alpha=0.5, beta=0.0)
    assert gamma == 0.0
    np.testing.assert_array_equal(theta, THETA)


@pytest.mark.parametrize("ratio", [0.0, 0.1, 1.0, 4.0, 1e3, np.inf])
def test_confidence_weighted_update_with_likelihood_ratio(ratio):
    beta = 0.3
    p1 = RelevanceModel().p_relevant(beta)
    expected = 1.0 if ratio == np.inf else p1 * ratio / (p1 * ratio + (1 - p1))
    theta, gamma = update_weights(
        THETA, PHI_H, PHI_R, alpha=0.5, beta=beta, likelihood_ratio=ratio, theta_min=-np.inf
    )
    assert gamma == pytest.approx(expected, rel=1e-12, abs=1e-300)
    np.testing.assert_allclose(theta, THETA - 0.5 * expected * (PHI_H - PHI_R), rtol=1e-12)
    if ratio == 1.0:
        _, g_none = update_weights(THETA, PHI_H, PHI_R, alpha=0.5, beta=beta)
        assert gamma == pytest.approx(g_none, rel=1e-14)


def test_confidence_weighted_update_clips():
    theta, gamma = update_weights(THETA, PHI_H, PHI_R, alpha=10.0, beta=3.0, theta_max=2.2)
    g = RelevanceModel().p_relevant(3.0)
    assert gamma == pytest.approx(g)
    np.testing.assert_allclose(theta, np.clip(THETA - 10.0 * g * (PHI_H - PHI_R), 0.0, 2.2))
    assert theta[0] == 0.0 and theta[1] == 2.2


def test_the_weighted_step_never_exceeds_the_plain_one():
    plain, _ = update_weights(THETA, PHI_H, PHI_R, alpha=0.5, theta_min=-np.inf)
    for beta in (0.01, 0.3, 2.0):
        weighted, gamma = update_weights(
            THETA, PHI_H, PHI_R, alpha=0.5, beta=beta, theta_min=-np.inf
        )
        assert 0.0 <= gamma <= 1.0
        assert np.all(np.abs(weighted - THETA) <= np.abs(plain - THETA) + 1e-15)


def test_public_names_are_exported():
    for name in ("confidence", "confidence_detail", "update_weights", "chi2_pdf", "RelevanceModel"):
        assert hasattr(corrigible, name)
