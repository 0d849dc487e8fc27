"""Pooling repeated pushes before a verdict (corrigible.repair.Diagnoser's
max_pooled, corrigible.diagnosis.margin): the odds against numerical
integration, and the loop keeping its plan while it waits."""

import math

import numpy as np
import pytest
from corrigible.diagnosis import CONFIDENCE, SURE_LOG_ODDS, log_odds
from corrigible.repair import _scatter
from test_share_diagnosis import _vase_gap  # the moved vase and the gap it bounds


def _log_marginal(pushes: np.ndarray, d: np.ndarray) -> float:
    """log of int int prod_i N(y_i; s d, sigma^2 I) ds dsigma/sigma, numerically
    (s over the line, log sigma over a wide range)."""
    from scipy.integrate import dblquad

    n, k = pushes.shape
    mean = pushes.mean(axis=0)
    a = float(mean @ d)

    def rss(s):
        return float(np.sum((pushes - s * d) ** 2))

    # Scale out the peak so the integrand stays in floating range.
    best = rss(a)
    sig0 = math.sqrt(best / (n * k))

    def f(s, t):
        sigma = sig0 * math.exp(t)
        return math.exp(
            -n * k * t - (rss(s) - best) / (2 * sigma**2) - best / (2 * sigma**2) + n * k / 2
        )

    width = 12 * sig0 / math.sqrt(n)
    val, _ = dblquad(f, -4.0, 6.0, a - width, a + width, epsabs=0, epsrel=1e-9)
    # Undo the scaling: sigma^-nk = sig0^-nk e^-nkt, and the e^(nk/2) factor.
    return math.log(val) - n * k / 2 - n * k * math.log(sig0) - n * k / 2 * math.log(2 * math.pi)


@pytest.mark.parametrize("n", [1, 2, 4])
def test_log_odds_match_numerical_integration(n):
    """diagnosis.log_odds is the ratio of the two marginal likelihoods (size
    and noise integrated out) for n pushes in k = 3 dimensions."""
    rng = np.random.default_rng(n)
    d_win = np.array([1.0, 0.0, 0.0])
    d_rival = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    pushes = 2.0 * d_win + 0.25 * rng.normal(size=(n, 3))
    mean = pushes.mean(axis=0)

    def residual(d):
        c = float(mean @ d) / float(np.linalg.norm(mean))
        return 1.0 - c * c

    scatter = _scatter(list(pushes), np.eye(3))
    want = _log_marginal(pushes, d_win) - _log_marginal(pushes, d_rival)
    got = log_odds(residual(d_win), residual(d_rival), n, 3, scatter)
    assert got == pytest.approx(want, rel=1e-5, abs=1e-6)


def test_scatter_is_zero_for_repeats_and_scale_free():
    basis = np.linalg.qr(np.random.default_rng(0).normal(size=(7, 3)))[0]
    u = basis @ np.array([1.0, -2.0, 0.5])
    assert _scatter([u], basis) == 0.0
    assert _scatter([u, u, u], basis) == pytest.approx(0.0, abs=1e-30)
    v = basis @ np.array([1.2, -1.5, 0.4])
    assert _scatter([u, v], basis) > 0.0
    assert _scatter([10 * u, 10 * v], basis) == pytest.approx(_scatter([u, v], basis))


def _hyp(kind, feature, share, name=None, profiled=False, touched=True):
    """A scored hypothesis with the given share (cos^2) of one push."""
    from corrigible.diagnosis import Hypothesis, ShareModel
    from corrigible.explain import FeatureShare

    score = FeatureShare(
        name=name or feature,
        share=share,
        cosine=math.sqrt(share),
        sensitivity=1.0,
        activity=0.5 if touched else 0.0,
        change=-0.1,
    )
    return Hypothesis(
        feature=feature,
        kind=kind,
        object="vase" if kind == "moved" else None,
        source="vase" if kind == "moved" else None,
        delta=None,
        score=score,
        explains=ShareModel().explains(score),
        profiled=profiled,
    )


def _verdict(best, hyps, suggested=None):
    from corrigible.diagnosis import Verdict

    decision = "missing" if best is None else "aligned" if best.kind == "as-is" else "misaligned"
    return Verdict(decision, best, None, False, hyps, 1.0, 3, suggested=suggested)


def test_a_rival_below_the_share_threshold_still_counts():
    """The threshold decides what explains a push; the odds weigh every
    explanation the push touches. A noisy push that leaves the true feature at
    share 0.75 (below 0.8) is not 19:1 for a rival at 0.95: in k = 3 the odds
    are the residuals' ratio, 0.25 / 0.05 = 5."""
    from corrigible.diagnosis import ShareModel, margin

    win = _hyp("moved", "vase", 0.95)
    below = _hyp("as-is", "cup", 0.75)
    untouched = _hyp("as-is", "laptop", 0.99, touched=False)
    assert not below.explains
    m = margin(_verdict(win, [win, below, untouched]), ShareModel())
    assert m == pytest.approx(math.log(5.0))
    assert m < SURE_LOG_ODDS
    # A feature the push does not touch is no rival, whatever its share.
    assert margin(_verdict(win, [win, untouched]), ShareModel()) == math.inf


def test_a_missing_feature_counts_its_likelihood_over_the_unknown_width():
    """A template's width is a free parameter: its likelihood is the mean over
    the width grid (flat in log width), not the best width's, so a width that
    happens to fit a noisy push does not make the verdict sure. The refined
    (profiled) width picks the winner but is not a grid point."""
    from corrigible.diagnosis import ShareModel, margin

    grid = [
        _hyp("missing", "proximity to box", s, f"t@{w}")
        for s, w in zip([0.99, 0.9, 0.5, 0.0], [0.05, 0.1, 0.2, 0.4])
    ]
    refined = _hyp("missing", "proximity to box", 0.999, "t@0.06", profiled=True)
    as_is = _hyp("as-is", "cup", 0.9)
    hyps = [as_is, *grid, refined]
    m = margin(_verdict(None, hyps, suggested=refined), ShareModel())
    # k = 3: the likelihood of a residual r is 1 / r; the template's is the
    # mean of 1 / r over its four grid widths.
    want = math.log(np.mean([1 / 0.01, 1 / 0.1, 1 / 0.5, 1 / 1.0]) / (1 / 0.1))
    assert m == pytest.approx(want)
    assert m < SURE_LOG_ODDS < math.log((1 / 0.001) / (1 / 0.1))
    # The other way round, the as-is winner is as sure as the template is weak.
    assert margin(_verdict(as_is, hyps), ShareModel()) == pytest.approx(-want)


def test_pooled_pushes_pick_the_winner_by_their_pooled_likelihood():
    """The winner is the most likely explanation: strength (a prior, counted
    once) plus the likelihood of every pooled push. One push leaves a factor
    2.5 between two residuals to the stronger feature; five pushes that agree
    make that factor decisive for the better fit, five that scatter widely do
    not (their mean's residuals are within the noise)."""
    from dataclasses import replace

    from corrigible.diagnosis import ShareModel, _pick

    strong = replace(_hyp("as-is", "cup", 0.990), weight=3.0)
    better = _hyp("as-is", "vase", 0.996)
    model = ShareModel()
    assert strong.explains and better.explains
    assert _pick([strong, better], model, 3)[0] is strong
    assert _pick([strong, better], model, 3, n=5, scatter=1e-3)[0] is better
    assert _pick([strong, better], model, 3, n=5, scatter=1.0)[0] is strong
    # One push is scored as before: n = 1 ignores the scatter.
    assert _pick([strong, better], model, 3, n=1, scatter=1.0)[0] is strong


def _posterior_by_quadrature(d_a, d_b, low_a, low_b, y, k):
    """P(c_a low_a >= c_b low_b | y) for y = c_a d_a + c_b d_b + noise, by
    numerical integration over c >= 0 of ||y - D c||^-k (flat c; noise sigma
    with the 1/sigma prior integrated out), in polar coordinates."""
    from scipy.integrate import quad

    d = np.stack([d_a, d_b], axis=1)

    def radial(phi):
        v = d @ np.array([np.cos(phi), np.sin(phi)])
        return quad(lambda r: r * float(np.sum((y - r * v) ** 2)) ** (-k / 2), 0, np.inf)[0]

    split = math.atan2(low_a, low_b)
    a = quad(radial, 0, split, limit=200)[0]
    b = quad(radial, split, math.pi / 2, limit=200)[0]
    return a / (a + b)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_follower_posterior_matches_numerical_integration(seed):
    """The credit between two features that follow the moved object: the
    closed-form size integral and the panelled angle integral against
    scipy's nested quadrature, for noisy pushes in k = 3 and k = 7."""
    from corrigible.diagnosis import follower_posterior

    rng = np.random.default_rng(seed)
    for k in (3, 7):
        d_a, d_b = rng.normal(size=(2, k))
        y = 1.5 * d_a + 0.7 * d_b + 0.6 * rng.normal(size=k)
        low_a, low_b = rng.uniform(0.1, 2.0, size=2)
        want = _posterior_by_quadrature(d_a, d_b, low_a, low_b, y, k)
        got = follower_posterior(d_a, d_b, low_a, low_b, y, k)
        assert got == pytest.approx(want, abs=1e-6)


def test_an_exact_push_gives_the_credit_of_the_exact_fit():
    """A rational push, exactly c_a d_a + c_b d_b, puts the posterior's mass at
    the fit: the feature with the larger c_i low_i gets the credit, and nearly
    surely; swapping the lowerings swaps it. Symmetric directions and equal
    lowerings with a symmetric push give one half."""
    from corrigible.diagnosis import follower_posterior

    d_a, d_b = np.array([1.0, 0.2, 0.0]), np.array([0.9, 0.5, 0.1])
    y = 1.0 * d_a + 3.0 * d_b
    assert follower_posterior(d_a, d_b, 1.0, 0.2, y, 3) > 0.95  # 1.0 > 3 x 0.2
    assert follower_posterior(d_a, d_b, 0.2, 1.0, y, 3) < 0.05
    e_a, e_b = np.array([1.0, 0.3, 0.0]), np.array([1.0, -0.3, 0.0])
    assert follower_posterior(e_a, e_b, 1.0, 1.0, e_a + e_b, 3) == pytest.approx(0.5, abs=1e-9)
    # One push in two dimensions has no proper posterior.
    assert follower_posterior(d_a[:2], d_b[:2], 1.0, 1.0, y[:2], 2) is None


def test_the_credit_weighs_the_strengths_as_every_explanation_does():
    """The robot's weight x lowering are prior odds on the credit: they decide
    between nearly parallel followers, which a push cannot split, and do not
    overturn an exact push along distinct ones."""
    from corrigible.diagnosis import FollowerCredit, follower_posterior

    def odds(p):
        return p / (1.0 - p)

    rng = np.random.default_rng(3)
    d_a = np.array([1.0, 0.0, 0.0])
    d_b = np.array([np.cos(0.01), np.sin(0.01), 0.0])
    y = 1.0 * d_a + 1.0 * d_b + 0.3 * rng.normal(size=3)
    low = np.array([1.0, 0.8])
    flat = follower_posterior(d_a, d_b, *low, y, 3)
    for w in ((5.0, 1.0), (1.0, 5.0)):
        c = FollowerCredit(("a", "b"), np.stack([d_a, d_b]), low, y, 3, weights=w)
        want = odds(flat) * (w[0] * low[0]) / (w[1] * low[1])
        assert odds(c.p_first()) == pytest.approx(want, rel=1e-9)
        assert (c.p_first() > 0.5) == (w[0] > w[1])
    # An exact push along distinct followers: the data outweigh a prior of 1:5.
    e_a, e_b = np.array([1.0, 0.2, 0.0]), np.array([0.9, 0.5, 0.1])
    c = FollowerCredit(
        ("a", "b"),
        np.stack([e_a, e_b]),
        np.array([1.0, 0.2]),
        e_a + 3 * e_b,
        3,
        weights=(1.0, 25.0),
    )
    assert c.p_first() > 0.95


def test_the_confidence_level_is_odds_of_19_to_1():
    assert CONFIDENCE == 0.95 and SURE_LOG_ODDS == pytest.approx(math.log(19.0))


def test_a_deferred_push_keeps_plan_and_weights_and_the_repeat_is_pooled(panda, endpoints):
    """A noisy human whose push does not settle which feature it is about: the
    robot keeps its plan and weights, the human pushes again at the same
    waypoint, and the verdict, when it comes, rests on every push since."""
    import corrigible as cg
    from corrigible.loop import algorithm1
    from corrigible.repair import Diagnoser

    now, learner, true_fs, _ = _vase_gap(panda, endpoints)
    human = cg.SimulatedHuman(
        true_fs, [3.0, 0.1], effort=0.01, rationality=2.0, rng=np.random.default_rng(3)
    )
    run = algorithm1(learner, human, *endpoints, 20, 6, diagnoser=Diagnoser(now, max_pooled=3))
    recs = run.corrections
    decisions = [r.extra["decision"] for r in recs]
    assert "deferred" in decisions, decisions
    waiting = 0
    for prev, r in zip([None, *recs], recs):
        if prev is not None and prev.extra["decision"] == "deferred":
            # The same plan and waypoint as the deferred push: a repeat.
            assert r.index == prev.index
            assert r.true_cost_before == prev.true_cost_before
        if r.extra["decision"] == "deferred":
            assert r.theta_after == r.theta_before and r.gamma == 0.0
            waiting += 1
            assert r.extra["pooled"] == waiting
        else:
            assert r.extra["pooled"] == waiting + 1
            waiting = 0
    assert max(r.extra["pooled"] for r in recs) <= 3


@pytest.mark.parametrize("index", [9, 11, 13])
def test_an_identical_repeat_settles_with_the_verdict_of_the_push_alone(panda, endpoints, index):
    """A rational human weighing the gap and, a little, the vase: the gap alone
    leaves a residue of the push (the vase's part), and at these waypoints
    another explanation comes within 19:1 of it, so one push is deferred; the
    same push again (no scatter: a precise human) settles it, with the verdict
    the push alone gives."""
    import corrigible as cg
    from corrigible.repair import Diagnoser

    now, learner, true_fs, xi = _vase_gap(panda, endpoints)
    u = (
        cg.SimulatedHuman(true_fs, [0.2, 1.0], effort=0.01)
        .correct(xi, learner.deformation, index=index)
        .u
    )
    alone = Diagnoser(now, max_pooled=1)(learner, xi, u, index)
    d = Diagnoser(now)
    first = d(learner, xi, u, index)
    assert first.decision == "deferred" and first.info["pooled"] == 1
    assert first.theta.tolist() == learner.theta.tolist() and not first.realigned
    second = d(learner, xi, u.copy(), index)
    assert second.info["pooled"] == 2 and len(second.pooled) == 2
    assert second.decision == alone.decision == "misaligned"
    assert second.verdict.best.key == alone.verdict.best.key == "gap@vase"
    assert sorted(second.realigned) == sorted(alone.realigned) == ["gap", "vase"]


def test_the_report_shows_the_credit_between_the_followers(panda, endpoints):
    """The text report of a push about the moved vase's gap says how the credit
    splits between the two features that follow the vase, as the verdict's
    JSON holds it."""
    import corrigible as cg
    from corrigible import runner
    from corrigible.repair import Diagnoser

    now, learner, true_fs, xi = _vase_gap(panda, endpoints)
    u = cg.SimulatedHuman(true_fs, [0.2, 1.0], effort=0.01).correct(xi, learner.deformation, 6).u
    out = Diagnoser(now, max_pooled=1)(learner, xi, u, 6)
    credit = out.to_json()["verdict"]["credit"]
    assert sorted(credit["features"]) == ["gap", "vase"]
    p_gap = credit["p_first"] if credit["features"][0] == "gap" else 1.0 - credit["p_first"]
    assert p_gap > 0.5 and out.verdict.best.feature == "gap"
    extra = {**out.to_json(), "beta_detected": 1.0, "beta_repaired": 1.0}
    lines = [line for line in runner._diagnosis_lines(extra) if "credit between" in line]
    assert len(lines) == 1 and "follow vase" in lines[0] and f"gap {p_gap:.2f}" in lines[0]


def test_a_push_elsewhere_is_not_pooled_with_a_deferred_one(panda, endpoints):
    """Pooling averages repeats of one push: a push at another waypoint (or on
    another plan) starts afresh."""
    import corrigible as cg
    from corrigible.repair import Diagnoser

    now, learner, true_fs, xi = _vase_gap(panda, endpoints)
    human = cg.SimulatedHuman(true_fs, [0.2, 1.0], effort=0.01)
    d = Diagnoser(now)
    assert d(learner, xi, human.correct(xi, learner.deformation, index=9).u, 9).decision == (
        "deferred"
    )
    other = d(learner, xi, human.correct(xi, learner.deformation, index=11).u, 11)
    assert other.info["pooled"] == 1
    moved = xi + 1e-3
    again = d(learner, moved, human.correct(moved, learner.deformation, index=11).u, 11)
    assert again.info["pooled"] == 1


def test_max_pooled_is_checked():
    from corrigible.errors import ParameterError
    from corrigible.repair import Diagnoser

    for bad in (0, -1, 2.5, True, "3"):
        with pytest.raises(ParameterError, match="max_pooled"):
            Diagnoser({}, max_pooled=bad)
