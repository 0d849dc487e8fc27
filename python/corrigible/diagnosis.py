"""The scale-free verdict on one push: which hypothesis about the robot's
features explains it (Algorithm 2's question, asked of every push while the
world differs from training).

Hypotheses, scored with the same measure (:mod:`corrigible.explain`):

* ``as-is``: feature i, as the robot has it, drove the push;
* ``moved``: feature i follows object j, which is elsewhere than in training
  (the feature realigned by Delta_j = o_train - o_now, eq. 14, evaluated on the
  real xi_R: the same arm configuration and lever arm as the push, no IK into
  another pose);
* ``new``: feature i applies to a new object j as it did to training object
  j' (a behaviour-invariant copy, shifted by o_j' - o_j);
* ``missing``: none of them does, or a feature the robot lacks but knows the
  kind of (the proximity to an object it sees, at a few widths, or the height:
  :func:`templates`) explains the push better than its features as they are.
  A template at the place of one of the robot's own features of that kind
  (where it is, or where a candidate would take it) is that feature at
  another width, not a missing one, and does not compete. A learned feature
  has no place: a template whose values along the plan correlate with its
  values (as it is or realigned) by the share threshold is that feature
  (:func:`learned_templates`).

A hypothesis *explains* the push when its feature is touched by the push
(its value near the push is at least ``min_relative_activity`` of its largest
along the trajectory) and the push lies along its descent direction
(share >= the :class:`ShareModel` threshold). Among the explaining
hypotheses the most likely one wins (:func:`evidence`): the log of its
strength, the robot's weight times how much the push lowered the feature (the
push is about the feature whose weighted cost it lowered most; at first order
theta_i * sensitivity * ||u||, and a rational push has size theta_i *
sensitivity / (2 lambda) with lambda common to all hypotheses of one push, so
the strongest explanation needs the smallest change of weight; the finite
change also holds where a feature saturates, inside a gap, and its gradient at
the reached point fades), plus the push's marginal likelihood under it
(:func:`log_likelihood`: its size along the direction and the noise's size
integrated out, so residuals count by their ratio). Before, a hard
tie (residuals within ``tie_ratio``) was broken by strength and the largest
share won outside it; dev, 250 scenes per family, first pushes: 92.7 -> 93.3 %.
Earlier, weight x lowering against weight x sensitivity: 89.1 -> 89.7 %. Then:

* a feature that explains the push both as it is and following an object the
  robot sees elsewhere is taken to follow the object (a stale feature must not
  gain weight from a push its realigned copy explains);
* with unknown identities, a position that pairs with a training object no
  longer where it was is that object, moved, before a copy of one still there;
* a missing feature of a known kind wins only over as-is explanations, beyond
  the tie (perception backs a realigned feature);
* only a feature that reads an object can follow it (:func:`can_follow`), and
  when several follow the moved object (its proximity, a gap it bounds) the
  push is credited to the one with the human's largest weighted change, the
  weights estimated from the push itself (:func:`_credit`).

A "missing" verdict asks the teacher for the feature; a taught feature that is
one the robot has, as it is or following an object (the same function over
the push's states, :func:`known_as`), makes the verdict that feature's, and
nothing is added (:class:`corrigible.repair.Diagnoser`). Dev, full preset:
96.5 -> 97.1 % (noisy 94.6 -> 95.8 %; 10 fixed, 0 broken), with the exact
teacher; a network learned from traces is never exactly one of the robot's
features, so with FERL it does not fire.

When another hypothesis is within the tie, the verdict says ``ambiguous``: the
robot acts on the winner and reports that it could ask.

A noisy human's single push may not settle near-tied explanations, whatever
rule picks between them. :func:`margin` gives the verdict's log posterior odds
against the most likely different outcome. Below :data:`CONFIDENCE` (19 to 1),
:class:`corrigible.repair.Diagnoser` defers the push: the robot keeps its plan,
so the human pushes again at the same waypoint, and the verdict is taken on
the mean of the pushes, whose noise shrinks as 1/sqrt(n). The odds count n
pushes: repeats that agree make a residual difference decisive (a precise
human settles it at the second push), repeats that scatter do not. Dev split,
250 scenes per family, the verdict acted on: noisy humans 88.9 -> 91.3 %,
rational unchanged at 97.8 %, all 93.3 -> 94.5 % (test split, reported only:
90.7 -> 93.6 %, noisy 84.7 -> 90.3 %). The winner among pooled pushes is
the most likely one given all of them (:func:`evidence` with the pooled
likelihood; the strength, a prior, counts once), no longer the mean push's
as if it were one push: dev, full preset, 96.2 -> 96.5 % (noisy 94.2 ->
94.6 %, rational 98.2 -> 98.4 %; 6 verdicts fixed, 2 broken).

When no single feature of the robot's explains the push (a human who weighs
several features at once: the paper's Assumption 1 off), every hypothesis is
scored again together with the robot's other touched features as they are, by
the share a non-negative combination of their descents explains
(:func:`corrigible.explain.joint_share`), and the same rules pick the verdict
(``Verdict.joint``). Dev split, full preset: 82.1 -> 82.9 % right, no family
worse. The as-is features are named by the human's largest weighted change
(the fit's coefficient x the feature's lowering, as :func:`_credit` names a
follower), no longer by the largest part of the fit: dev 94.9 -> 95.0 %.

Nothing here depends on the push's size, on the human's effort lambda or on the
units of u: shares are cosines, activities are feature values in [0, 1], and
strengths are only compared with each other within one push.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ._core import Deformation, Feature, FeatureSet
from .errors import ParameterError
from .explain import FeatureShare, explained_shares

#: Residuals (1 - share) below this are all "exact": cosines of analytic
#: gradients agree to about 1e-8, and 1e-6 is an angle of 0.06 degrees.
RESIDUAL_FLOOR = 1e-6


@dataclass
class ShareModel:
    """P(E = 1 | share): how likely a push with this explained share is
    explained by the features (the confidence Gamma of eq. 10-11, and the one
    threshold both Algorithm 1 and Algorithm 2 decide with).

    A logistic in the share, 1/2 at ``threshold``; ``width`` sets how soft it is.
    ``corrigible calibrate --share`` fits both from labelled simulated pushes.
    """

    #: Chosen on the dev seeds of `corrigible evaluate` (full preset, first
    #: pushes re-judged offline: 0.7-0.95 tried, 0.7-0.85 a plateau within 0.7
    #: points, 0.9 1.4 points lower): a lower one lets other features'
    #: gradients explain pushes by chance, a higher one rejects noisy humans'.
    threshold: float = 0.8
    width: float = 0.02
    #: A feature whose largest value on the moved waypoints is below this share
    #: of its largest along the trajectory is untouched by the push
    #: (FeatureShare.relative_activity). Dev split (offline re-judging of the
    #: full preset's first pushes, the final rules): 2e-3 to 1e-2 all give 89.7 %,
    #: 1e-3 and 2e-2 89.5 %. The least restrictive end of that plateau that
    #: still rejects far tails: a dragged push at a waypoint where the vase
    #: feature is 0.6 % of its peak (tests/test_interactive.py) is touched.
    min_relative_activity: float = 3e-3
    #: Different explanations whose unexplained part (1 - share) is within this
    #: factor of the best's make the verdict ambiguous (the winner is picked by
    #: :func:`evidence`), and a missing feature must beat the robot's as-is
    #: ones by more than it. A ratio, not a difference: a rational push leaves
    #: its own feature ~0 unexplained, so a feature 0.999 along it is still
    #: told apart, while a noisy push leaves every hypothesis a similar residue.
    tie_ratio: float = 2.0

    def __post_init__(self):
        for name in ("threshold", "width", "min_relative_activity", "tie_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ParameterError(f"{name}: must be a finite number, got {v!r}")
        if not 0.0 < self.threshold < 1.0:
            raise ParameterError(f"threshold: must be in (0, 1), got {self.threshold}")
        if self.width <= 0.0:
            raise ParameterError(f"width: must be > 0, got {self.width}")
        if not 0.0 <= self.min_relative_activity < 1.0:
            raise ParameterError(
                f"min_relative_activity: must be in [0, 1), got {self.min_relative_activity}"
            )
        if self.tie_ratio < 1.0:
            raise ParameterError(f"tie_ratio: must be >= 1, got {self.tie_ratio}")

    def residual(self, share: float) -> float:
        """The unexplained part of a push, 1 - share, floored at what the
        gradients' rounding can tell apart."""
        return max(1.0 - share, RESIDUAL_FLOOR)

    def tied(self, share: float, best: float) -> bool:
        """True when `share` is as good an explanation as `best` (>= share)."""
        return self.residual(share) <= self.tie_ratio * self.residual(best)

    def p_explained(self, share: float) -> float:
        z = (share - self.threshold) / self.width
        return float(1.0 / (1.0 + math.exp(-max(min(z, 700.0), -700.0))))

    def touched(self, f: FeatureShare) -> bool:
        """The push changes the feature where it matters along the trajectory
        (module doc of :mod:`corrigible.explain`); a feature that is 0 near the
        push, or flat, is untouched whatever its share."""
        return (
            f.activity > 0.0
            and f.sensitivity > 0.0
            and f.relative_activity >= self.min_relative_activity
        )

    def explains(self, f: FeatureShare) -> bool:
        return self.touched(f) and f.share >= self.threshold

    def gamma(self, f: FeatureShare | None) -> float:
        """Gamma for the update: 0 for an untouched feature, else P(E = 1 | share)."""
        if f is None or not self.touched(f):
            return 0.0
        return self.p_explained(f.share)

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Candidate:
    """An object the robot's features might follow: a known object elsewhere
    now (kind "moved") or a new object paired with a training object ("new")."""

    object: str  # the object as the robot sees it now
    kind: str  # "moved" | "new"
    source: str  # the training object whose features it may carry
    delta: np.ndarray  # o_train(source) - o_now(object)
    position: np.ndarray  # o_now(object)

    @property
    def alias(self) -> str:
        """The name a realigned feature reads the object's new position by."""
        return f"now:{self.object}"


@dataclass
class Hypothesis:
    feature: str  # the robot's feature
    kind: str  # "as-is" | "moved" | "new"
    object: str | None  # the object it follows (None: as-is)
    source: str | None
    delta: list | None
    score: FeatureShare
    explains: bool
    #: The robot's weight of the feature (1 when not given; 0 for a missing one).
    weight: float = 1.0
    #: The feature's gradient with respect to the push, in the push basis.
    gradient: np.ndarray | None = field(default=None, repr=False, compare=False)
    #: A missing proximity at the width refined beyond the grid (:func:`_profiled`).
    profiled: bool = False
    #: For a missing feature of a known kind: (the template Feature, the
    #: objects it reads), what the robot would show when it asks.
    template: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def strength(self) -> float:
        """weight x the push's lowering of the feature: how much cost, in the
        robot's weights, the push took off through this feature (module doc).
        Only compared within one push, whose size is common to all."""
        return self.weight * max(-self.score.change, 0.0)

    @property
    def key(self) -> str:
        return self.feature if self.kind == "as-is" else f"{self.feature}@{self.object}"

    def to_json(self) -> dict:
        return {
            "feature": self.feature,
            "kind": self.kind,
            "object": self.object,
            "source": self.source,
            "delta": self.delta,
            "explains": self.explains,
            **{k: v for k, v in self.score.to_json().items() if k != "name"},
        }


@dataclass
class FollowerCredit:
    """Two features that follow the moved object, and the push (the robot's
    other touched features' parts taken out) they share: what the credit
    between them rests on."""

    features: tuple  # their feature names
    directions: np.ndarray  # (2, k) descent directions (minus the gradients)
    lowerings: np.ndarray  # (2,) how much the push lowered each
    y: np.ndarray  # (k,) the push minus the other features' fitted parts
    k: int
    #: The robot's weights of the two features: the strengths (weight x
    #: lowering) weigh the credit as they weigh every other explanation.
    weights: tuple
    #: p_first() for this push alone: the credit, the margin of an unpooled
    #: verdict and the JSON all ask for it, so it is computed once.
    single: float | None = field(init=False, repr=False)

    def __post_init__(self):
        self.single = self._posterior(1, 0.0)

    def to_json(self) -> dict:
        return {"features": list(self.features), "p_first": self.single}

    def p_first(self, n: int = 1, scatter: float = 0.0) -> float | None:
        """P(the push is about the first feature), from n pushes pooled."""
        return self.single if (n, scatter) == (1, 0.0) else self._posterior(n, scatter)

    def _posterior(self, n: int, scatter: float) -> float | None:
        p = follower_posterior(
            self.directions[0], self.directions[1], *self.lowerings, self.y, self.k, n, scatter
        )
        strength = np.asarray(self.weights, float) * np.maximum(self.lowerings, 0.0)
        if p is None or not np.all(strength > 0.0):
            return p
        # Prior odds strength_a / strength_b, as :func:`evidence` weighs
        # explanations: decisive where the push cannot split the two (nearly
        # parallel followers), outweighed where it can.
        p = min(max(p, 1e-300), 1.0 - 1e-16)
        log_odds = math.log(p / (1.0 - p)) + math.log(strength[0] / strength[1])
        return float(1.0 / (1.0 + math.exp(-max(min(log_odds, 700.0), -700.0))))


def follower_posterior(
    d_a, d_b, low_a: float, low_b: float, y, k: int, n: int = 1, scatter: float = 0.0
) -> float | None:
    """P(the push is about feature a rather than b | the pushes), for pushes
    y = c_a d_a + c_b d_b + noise with c >= 0 (the human's weights over
    2 lambda) flat, and isotropic noise with the 1/sigma prior. The push is
    about a when c_a low_a >= c_b low_b (the human's weighted change, as in
    :func:`_credit`). n pushes pooled with `scatter` as in :func:`margin`.

    The size along each direction u of the cone integrates in closed form:
    density(u) = I(cos(y, D u), 1 + scatter) / ||D u||^2 with I(c, q) =
    q^(1-m) / (2 (m - 1)) + c e^(1/2 - m) int_{-atan(c / sqrt e)}^{pi/2}
    cos^(2m-2) t dt, m = nk/2, e = q - c^2 (for one push in k = 3 it is
    1 / (1 - c)). The angle is integrated numerically, refined geometrically
    around the exact fit, where an exact push puts all the mass: a rational
    human gets the least-squares credit. None when m <= 1 (no proper
    posterior)."""
    d = np.stack([np.asarray(d_a, float), np.asarray(d_b, float)], axis=1)  # (k, 2)
    y = np.asarray(y, float)
    ny = float(np.linalg.norm(y))
    m = 0.5 * n * k
    if m <= 1.0 or ny <= 0.0 or not np.all(np.isfinite(d)) or max(low_a, low_b) <= 0.0:
        return None
    yn = y / ny
    q = 1.0 + max(float(scatter), 0.0)

    def density(phi: np.ndarray) -> np.ndarray:
        v = d @ np.stack([np.cos(phi), np.sin(phi)])  # (k, P)
        a = np.maximum(np.sum(v * v, axis=0), 1e-300)
        c = np.clip((yn @ v) / np.sqrt(a), -1.0, 1.0)
        e = np.maximum(q - c * c, RESIDUAL_FLOOR)
        x, w = _LEGENDRE
        lo = -np.arctan(c / np.sqrt(e))
        t = 0.5 * (np.pi / 2 - lo)[:, None] * x[None, :] + 0.5 * (np.pi / 2 + lo)[:, None]
        tail = 0.5 * (np.pi / 2 - lo) * np.sum(w * np.cos(t) ** (2 * m - 2), axis=1)
        integral = q ** (1 - m) / (2 * (m - 1)) + c * e ** (0.5 - m) * tail
        return integral / a

    split = math.atan2(float(low_a), float(low_b))  # c_b / c_a = low_a / low_b
    cuts = {0.0, split, math.pi / 2}
    fit = np.linalg.lstsq(d, y, rcond=None)[0]
    if fit[0] > 0.0 and fit[1] > 0.0:
        peak = math.atan2(fit[1], fit[0])
        cuts |= {min(max(peak + s * 2.0**-j, 0.0), math.pi / 2) for s in (-1, 1) for j in range(45)}
        cuts.add(peak)
    edges = np.array(sorted(cuts))
    lo, hi = edges[:-1], edges[1:]
    x, w = _LEGENDRE_PANEL
    # Every panel's nodes in one evaluation (rows: panels).
    phi = 0.5 * (hi - lo)[:, None] * x[None, :] + 0.5 * (hi + lo)[:, None]
    parts = 0.5 * (hi - lo) * (density(phi.ravel()).reshape(phi.shape) @ w)
    a_side = hi <= split
    total = float(parts.sum())
    if not (total > 0.0 and math.isfinite(total)):
        return None
    return float(parts[a_side].sum() / total)


#: Gauss-Legendre nodes per panel of :func:`follower_posterior`'s angle.
_LEGENDRE_PANEL = np.polynomial.legendre.leggauss(16)


@dataclass
class Verdict:
    """What the robot makes of one push."""

    decision: str  # "aligned" | "misaligned" | "missing"
    best: Hypothesis | None
    runner_up: Hypothesis | None
    ambiguous: bool
    hypotheses: list[Hypothesis] = field(default_factory=list)
    push_norm: float = 0.0
    k: int = 0
    #: For "missing": the missing feature of a known kind that explains the push
    #: best (corrigible.diagnosis.templates), if any: what to ask the human about.
    suggested: Hypothesis | None = None
    #: The winner and the different hypotheses within the tie of it, winner
    #: first: what the robot would ask the human to choose between.
    near: list = field(default_factory=list)
    #: True when no single feature explains the push and the verdict rests on
    #: several at once (shares of :func:`corrigible.explain.joint_share`).
    joint: bool = False
    #: For a joint verdict: the hypotheses scored alone (the first pass).
    single: list = field(default_factory=list, repr=False)
    #: When two features follow the moved object: what the credit between them
    #: rests on (:func:`follower_posterior`), so :func:`margin` can weigh it.
    credit: FollowerCredit | None = field(default=None, repr=False)

    @property
    def share(self) -> float:
        """The winner's explained share (when nothing the robot has explains the
        push, the best share of any of its touched hypotheses)."""
        if self.best is not None:
            return self.best.score.share
        touched = [
            h.score.share for h in self.hypotheses if h.kind != "missing" and h.score.activity > 0
        ]
        return max(touched, default=0.0)

    def to_json(self) -> dict:
        return {
            "decision": self.decision,
            "ambiguous": self.ambiguous,
            "best": None if self.best is None else self.best.to_json(),
            "runner_up": None if self.runner_up is None else self.runner_up.to_json(),
            "suggested": None if self.suggested is None else self.suggested.to_json(),
            "share": self.share,
            "k": self.k,
            "credit": None if self.credit is None else self.credit.to_json(),
            "hypotheses": [h.to_json() for h in self.hypotheses],
        }


def log_likelihood(cosine: float, k: int) -> float:
    """log P(y | the push is along direction d), up to a constant common to
    every hypothesis of one push, with `cosine` = cos(y, d) and k the dimension
    of the push space.

    The push is y = s d + e: a size s >= 0 along the hypothesis' descent
    direction d, and isotropic noise e of unknown size sigma. With a flat prior
    on s and the scale-free 1/sigma on sigma, integrating both out gives
    (1 - c^2)^(-(k-1)/2) * int_{-asin c}^{pi/2} cos^(k-2)(t) dt, which does
    not depend on ||y|| (so neither on the push's size nor on its units); for
    a force at the end effector (k = 3) it is 1 / (1 - c). Checked against
    numerical integration in tests/test_share_diagnosis.py.
    """
    c = min(max(float(cosine), -1.0), 1.0)
    r = max(1.0 - c * c, RESIDUAL_FLOOR)
    x, w = _LEGENDRE
    lo, hi = -math.asin(c), math.pi / 2.0
    t = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    integral = 0.5 * (hi - lo) * float(np.sum(w * np.cos(t) ** (k - 2)))
    return -0.5 * (k - 1) * math.log(r) + math.log(max(integral, 1e-300))


_LEGENDRE = np.polynomial.legendre.leggauss(64)


def evidence(h: Hypothesis, k: int, n: int = 1, scatter: float = 0.0) -> float:
    """How well `h` accounts for the push: log of its strength (weight x
    lowering, the module doc: a push that takes more cost off through a
    feature is more likely about it) plus the push's :func:`log_likelihood`
    under it. Between two hypotheses the likelihood counts the ratio of their
    residuals (to the power (k-1)/2), not the difference of their shares. No
    constant is chosen here.

    From n > 1 pushes pooled at one waypoint (their mean scored, `scatter`
    their spread as in :func:`margin`), the likelihood is the pooled one,
    :func:`pooled_log_likelihood`: n pushes that agree weigh a residual
    difference n times as much as one push, while the strength, a prior
    about what a push is about, counts once."""
    prior = math.log(max(h.strength, 1e-300))
    if n <= 1:
        return prior + log_likelihood(h.score.cosine, k)
    r = max(1.0 - h.score.share, RESIDUAL_FLOOR)
    return prior + pooled_log_likelihood(r, n, k, scatter)


#: How sure a verdict must be, against every different outcome, before the
#: robot acts on it while it may still pool repeated pushes (:func:`margin`,
#: corrigible.repair.Diagnoser): posterior odds of 19 to 1, the 95 % the
#: verdicts are asked to reach. A stated level, not a value fitted to results.
CONFIDENCE = 0.95
#: The :func:`margin` a verdict needs: log(CONFIDENCE / (1 - CONFIDENCE)).
SURE_LOG_ODDS = math.log(CONFIDENCE / (1.0 - CONFIDENCE))


def outcome_of(h: Hypothesis) -> tuple:
    """What acting on `h` amounts to: the verdict it gives and what it names."""
    if h.kind == "missing":
        return ("missing",)
    if h.kind == "as-is":
        return ("aligned", h.feature)
    return ("misaligned", h.feature, h.object)


def margin(v: Verdict, model: ShareModel, n: int = 1, scatter: float = 0.0) -> float:
    """:func:`margin_and_rival`'s margin."""
    return margin_and_rival(v, model, n, scatter)[0]


def margin_and_rival(
    v: Verdict, model: ShareModel, n: int = 1, scatter: float = 0.0
) -> tuple[float, Hypothesis | None]:
    """Log posterior odds of the verdict's outcome against the most likely
    different one (any hypothesis the push touches that would have the robot
    act otherwise), from n pushes pooled at one waypoint of one plan.

    Rivals need not pass the share threshold: that is the rule for what
    explains a push, while the odds weigh every explanation it may have (a
    noisy push can leave its own feature below the threshold). A missing
    feature's likelihood is averaged over its unknown width (the template
    grid, flat in log width) instead of taken at the best width, the Occam
    factor of a free parameter. Dev, first pushes, verdicts at 19:1: noisy
    ones wrong 17 of 355 -> 3 of 229, rational ones 7 of 646 -> 2 of 617;
    the rest are deferred and pooled.
    Between two features that follow the moved object, the odds are the
    credit's posterior (:func:`follower_posterior`), not their residuals.

    The pushes are y_i = s d + e_i with isotropic noise of unknown size sigma;
    integrating s and sigma (1/sigma) out as :func:`log_likelihood` does gives
    a likelihood ~ (W + n ||y_mean||^2 r)^(-(nk-1)/2), with r = 1 - share the
    residual of the mean push along d and W the pushes' scatter about their
    mean. Divided by n ||y_mean||^2 (`scatter` = W / (n ||y_mean||^2)), the
    odds of the winner against a competitor are ((nk - 1) / 2) log((scatter
    + r_c) / (scatter + r_w)). For one push that is the ratio of residuals to
    the power (k-1)/2. Repeated pushes that agree (small scatter) make a
    residual difference decisive; pushes that scatter say the human is noisy,
    and a noisy single push does not settle near-tied explanations.

    A verdict is its winner's outcome, chosen by rules beyond the residual
    (strength, perception), so the margin may be negative. The winner's own
    feature as it is does not compete with it following an object: perception,
    not the push, decides between those (module doc). When nothing explains
    the push there is no likelihood to compare: the margin is 0 while a
    touched feature lowers along it (a repeat may show the push was about
    it), else infinite (nothing the robot has is even moved). A joint verdict
    (several features at once) has 0 too: its fit has a coefficient per
    feature, and with as many features as the push has dimensions every push
    in their cone is explained exactly, so its residual is no evidence (dev,
    first pushes: 21 of 116 confident joint verdicts on noisy pushes wrong,
    against 5 of 260 single ones), unless its outcome explains the push alone:
    then the hypotheses scored alone give the odds.

    Also returns the most likely different explanation (None when there is
    no likelihood to compare, or the other follower of the credit decides):
    what the robot would ask the human about when the odds stay low."""
    if v.joint:
        win = v.best if v.best is not None else v.suggested
        key = ("missing",) if v.best is None else outcome_of(win) if win else None
        alone = [h for h in v.single if h.explains and outcome_of(h) == key]
        if not alone:
            return 0.0, None
        best = max(alone, key=lambda h: h.score.share)
        v = Verdict(
            decision=v.decision,
            best=None if v.best is None else best,
            runner_up=None,
            ambiguous=v.ambiguous,
            hypotheses=v.single,
            push_norm=v.push_norm,
            k=v.k,
            suggested=best if v.best is None else None,
            credit=v.credit,
        )
    win = v.best if v.best is not None else v.suggested
    if win is None:
        hopeful = any(
            model.touched(h.score) and h.score.share > RESIDUAL_FLOOR for h in v.hypotheses
        )
        return (0.0 if hopeful else math.inf), None
    k = max(int(v.k), 1)
    mine = outcome_of(win) if v.best is not None else ("missing",)

    credit = v.credit if v.best is not None and v.credit is not None else None
    if credit is not None and (win.kind != "moved" or win.feature not in credit.features):
        credit = None
    # The other follower of the moved object is weighed by the credit's
    # posterior, not by its residual alone.
    other = None if credit is None else credit.features[1 - credit.features.index(win.feature)]

    def rival(h: Hypothesis) -> bool:
        if not model.touched(h.score) or outcome_of(h) == mine:
            return False
        if h.kind == "moved" and h.object == win.object and h.feature == other:
            return False
        return not (win.kind != "as-is" and h.kind == "as-is" and h.feature == win.feature)

    rivals = [h for h in v.hypotheses if rival(h)]
    credit_odds = math.inf
    if credit is not None:
        p = credit.p_first(n, scatter)
        if p is not None:
            p_win = p if win.feature == credit.features[0] else 1.0 - p
            p_win = min(max(p_win, 1e-300), 1.0 - 1e-16)
            credit_odds = math.log(p_win / (1.0 - p_win))
    if not rivals:
        return credit_odds, None

    def log_p(share: float) -> float:
        return pooled_log_likelihood(model.residual(share), n, k, scatter)

    def evidence_of(h: Hypothesis) -> float:
        if h.kind != "missing":
            return log_p(h.score.share)
        # A template's width is unknown, so its likelihood is the mean over the
        # width grid (a flat prior in log width), not the best width's: a free
        # parameter lets the best fit follow a noisy push (dev, first pushes:
        # 13 of the 17 noisy verdicts that were sure and wrong named a missing
        # feature). A width the push does not touch counts as share 0.
        grid = [g for g in v.hypotheses if g.kind == "missing" and g.feature == h.feature]
        grid = [g for g in grid if not g.profiled]
        if len(grid) <= 1:
            return log_p(h.score.share)
        logs = np.array([log_p(g.score.share if model.touched(g.score) else 0.0) for g in grid])
        top = float(logs.max())
        return top + math.log(float(np.mean(np.exp(logs - top))))

    rival = max(rivals, key=evidence_of)
    odds = evidence_of(win) - evidence_of(rival)
    return (odds, rival) if odds <= credit_odds else (credit_odds, None)


def pooled_log_likelihood(r: float, n: int, k: int, scatter: float = 0.0) -> float:
    """log P(n pushes | direction d), up to a constant common to every
    direction, for pushes whose mean leaves the residual r = 1 - cos^2 along d
    and whose scatter is `scatter` (:func:`margin`): -(nk - 1)/2 log(scatter
    + r). The size along d (flat) and the noise (1/sigma) are integrated out."""
    return -0.5 * (n * k - 1) * math.log(scatter + r)


def log_odds(r_win: float, r_rival: float, n: int, k: int, scatter: float = 0.0) -> float:
    """log P(pushes | winner) / P(pushes | rival) for n pushes in k dimensions
    whose mean leaves residuals (1 - cos^2) r_win and r_rival along the two
    directions, with `scatter` their spread (:func:`margin`). Exact for a size
    s of either sign, integrated flat, and noise sigma with the 1/sigma prior;
    checked against numerical integration in tests/test_pooling.py."""
    return pooled_log_likelihood(r_win, n, k, scatter) - pooled_log_likelihood(
        r_rival, n, k, scatter
    )


def _pick(
    explaining: list[Hypothesis], model: ShareModel, k: int = 3, n: int = 1, scatter: float = 0.0
):
    """(winner, runner-up, ambiguous) among the explaining hypotheses (module doc)."""
    if not explaining:
        return None, None, False, []
    top = max(h.score.share for h in explaining)
    near = [h for h in explaining if model.tied(h.score.share, top)]
    # The most likely explanation given its strength (:func:`evidence`); as-is
    # first on exact ties. The others within the tie make the verdict ambiguous.
    best = max(explaining, key=lambda h: (evidence(h, k, n, scatter), h.kind == "as-is"))
    if best not in near:
        near = [best, *near]
    if best.kind == "as-is":
        # The robot sees its objects move: a feature that explains the push as it
        # is and as following a moved object is taken to follow the object.
        moved = [h for h in explaining if h.feature == best.feature and h.kind != "as-is"]
        if moved:
            best = max(moved, key=lambda h: h.score.share)
    if best.kind == "new":
        # Objects do not vanish: a position that pairs, within the tie, with a
        # training object no longer where it was is that object, moved, rather
        # than a copy of one still standing (unknown identities).
        moved = [h for h in near if h.kind == "moved" and h.object == best.object]
        if moved:
            best = max(moved, key=lambda h: (h.score.share, h.strength))
    others = [
        h for h in near if (h.kind, h.object, h.feature) != (best.kind, best.object, best.feature)
    ]
    others = [h for h in others if not (h.feature == best.feature and h.kind == "as-is")]
    runner = others[0] if others else None
    return best, runner, runner is not None, [best, *others]


#: Widths (m) a missing proximity is tried at. The robot knows the kind of
#: feature, not its width, and over a window of waypoints the descent
#: direction depends on the width (it weighs the waypoints differently), so
#: the best share over a log grid spanning table-top distances is the
#: template's (a profile over the unknown parameter).
TEMPLATE_WIDTHS = (0.05, 0.1, 0.2, 0.4)


def templates(
    objects_now: dict, table_z: float = 0.0, covered: list | None = None
) -> list[tuple[str, Feature]]:
    """Features the robot does not have but knows the kind of, as (name,
    Feature reading objects named "now:<object>"): the proximity (in 3-D and in
    the table plane, at each of :data:`TEMPLATE_WIDTHS`) to every object it
    sees, and the height above the table. `covered` (from :func:`covered`)
    lists what the robot's own features already are: a template of the same
    kind at the same place is the robot's feature at another width, not a
    missing one, and is left out."""
    covered = covered or []

    def is_covered(kind, planar, position):
        for k, pl, pos in covered:
            if k != kind or pl != planar:
                continue
            if pos is None or np.allclose(pos, position, atol=1e-6):
                return True
        return False

    out = []
    if not is_covered("height", None, None):
        out.append(("height", Feature.height("template:height", float(table_z), 1.0)))
    for name, pos in objects_now.items():
        for planar in (False, True):
            if is_covered("proximity", planar, np.asarray(pos, float)):
                continue
            label = f"{'planar ' if planar else ''}proximity to {name}"
            for w in TEMPLATE_WIDTHS:
                out.append(
                    (label, Feature.proximity(f"template:{label}@{w}", f"now:{name}", w, planar))
                )
    return out


def covered(feature_set: FeatureSet, candidates: list[Candidate]) -> list:
    """(kind, planar, position) of every height and proximity feature of the
    robot, at its object's position as the robot has it and at every position
    a candidate object would take it to: what :func:`templates` leaves out."""
    out: list = []
    for f in feature_set.features:
        d, delta = f.to_dict(), np.zeros(3)
        while d.get("kind") == "shifted":
            delta = delta + np.asarray(d["delta"], float)
            d = d["inner"]
        if d["kind"] == "height":
            out.append(("height", None, None))
        elif d["kind"] == "proximity" and d["object"] in feature_set.objects:
            src = d["object"]
            at = np.asarray(feature_set.objects[src], float) - delta
            out.append(("proximity", bool(d["planar"]), at))
            for c in candidates:
                if c.source == src:
                    out.append(("proximity", bool(d["planar"]), np.asarray(c.position, float)))
    return out


def objects_read(feature: Feature) -> frozenset | None:
    """The objects whose positions `feature` depends on: a proximity its one, a
    `between` its two, height, uprightness and efficiency none. None for a
    learned feature, which reads the whole task state (a black box). A shift
    (a realignment) keeps what its inner feature reads."""
    d = feature.to_dict()
    while d["kind"] == "shifted":
        d = d["inner"]
    if d["kind"] == "learned":
        return None
    if d["kind"] == "proximity":
        return frozenset([d["object"]])
    if d["kind"] == "between":
        return frozenset(d["objects"])
    return frozenset()


def can_follow(feature: Feature, source: str) -> bool:
    """Whether `feature` can be misaligned by object `source` moving: it reads
    that object's position. Eq. 14 realigns phi(R, o) as phi(R, o - Delta),
    which for a feature that does not read o_source is phi itself: the same
    hypothesis as the feature as it is, not a second one (evaluated as a
    displaced end effector it would be a different, meaningless function)."""
    read = objects_read(feature)
    return read is None or source in read


def follow(feature: Feature, name: str, source: str, alias: str, delta) -> tuple[Feature, bool]:
    """`feature` as it would be if it followed object `source` to where the
    object `alias` names (eq. 14, phi~(R, o~) = phi(R, o - Delta)), and whether
    it reads `alias`. A `between` feature that names `source` reads it at
    `alias` instead, its other end staying where it is (realigned for one
    object, it moves only that end); any other feature is evaluated with the
    end effector displaced by Delta = o_train - o_now, the paper's form for a
    black box, which for a proximity to `source` is the same function."""
    from .persist import feature_from_dict

    d = feature.to_dict()
    if d["kind"] == "between" and source in d.get("objects", ()):
        objs = [alias if o == source else o for o in d["objects"]]
        return feature_from_dict({**d, "name": name, "objects": objs}), True
    return Feature.shifted(name, feature, np.asarray(delta, float)), False


def hypothesis_sets(
    feature_set: FeatureSet, candidates: list[Candidate], objects_now: dict | None = None
):
    """Every hypothesis' feature, in one or two FeatureSets: [(FeatureSet,
    meta)], meta per feature (name, kind, Candidate or None). The first holds
    the robot's features as they are and each shifted for each candidate, with
    the robot's own objects (its learned features read exactly those). The
    second, when needed, holds what reads objects where they are now: realigned
    multi-object features and (with `objects_now`) the :func:`templates`."""
    own = list(feature_set.features)
    own_meta: list = [(f.name, "as-is", None) for f in own]
    now, now_meta = [], []
    objects_now_named: dict = {}
    for c in candidates:
        for f in feature_set.features:
            if not can_follow(f, c.source):
                continue
            g, reads_now = follow(f, f"{f.name}@{c.object}/{c.source}", c.source, c.alias, c.delta)
            (now if reads_now else own).append(g)
            (now_meta if reads_now else own_meta).append((f.name, c.kind, c))
            if reads_now:
                objects_now_named[c.alias] = np.asarray(c.position, float)
    if objects_now is not None:
        objects_now_named.update({f"now:{k}": np.asarray(v, float) for k, v in objects_now.items()})
        for label, f in templates(objects_now, covered=covered(feature_set, candidates)):
            now.append(f)
            now_meta.append((label, "missing", None))
    out = [(FeatureSet(feature_set.robot, own, feature_set.objects), own_meta)]
    if now:
        objects = {**feature_set.objects, **objects_now_named}
        out.append((FeatureSet(feature_set.robot, now, objects), now_meta))
    return out


def centred(values) -> np.ndarray:
    """Each column of `values` less its mean, scaled to unit length (a constant
    column stays 0): dot products of such columns are correlations, the
    centred cosines by which features are compared as functions."""
    v = np.asarray(values, float)
    v = v - v.mean(axis=0)
    n = np.linalg.norm(v, axis=0)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0.0)


def known_as(
    feature_set: FeatureSet,
    candidates: list[Candidate],
    taught: Feature,
    objects: dict,
    states,
) -> tuple | None:
    """Which of the robot's hypotheses a feature the human taught already is:
    the meta (name, kind, Candidate or None) of the robot's feature, as it is or
    following a candidate object, whose values over `states` (configurations,
    e.g. the waypoints of xi_R and xi_H) are those of the taught feature up to
    scale and offset: a centred cosine within :data:`RESIDUAL_FLOOR` of 1, the
    same function to rounding. None when the taught feature is new, or when it
    is constant over the states. `objects`: positions the taught feature reads
    that the robot has none for.

    Only the same function counts: a feature learned from traces is never
    exactly one the robot has, so this is no test of nearness. On dev, a
    looser test was no sameness at all: the proximity to the missing object
    correlated up to 0.9995 along xi_R with another object's (a centred
    cosine of at least the share threshold along xi_R, as
    :func:`learned_templates` uses, matched 38 of the 243 taught features that
    were right to be new)."""
    states = np.asarray(states, float)
    robot = feature_set.robot
    mine = FeatureSet(robot, [taught], {**feature_set.objects, **objects})
    mine = centred(np.asarray(mine.waypoint_values(states)))[:, 0]
    if not np.any(mine):
        return None
    for fs, meta in hypothesis_sets(feature_set, candidates):
        cos = mine @ centred(np.asarray(fs.waypoint_values(states)))
        j = int(np.argmax(cos))
        if cos[j] >= 1.0 - RESIDUAL_FLOOR:
            return meta[j]
    return None


def judge(
    feature_set: FeatureSet,
    xi_r,
    u_h,
    deformation: Deformation,
    index: int,
    candidates: list[Candidate],
    model: ShareModel,
    basis: np.ndarray | None = None,
    objects_now: dict | None = None,
    theta=None,
    pooled: tuple = (1, 0.0),
) -> Verdict:
    """Score every hypothesis (module doc) for the push u_h at `index` of xi_r
    and pick the verdict. With `objects_now`, missing features of known kinds
    (:func:`templates`) compete too: the push is "missing" when one of them
    explains it better, by more than the tie, than the robot's features as
    they are (a realigned feature keeps its verdict). `theta`: the robot's
    weights, which tell apart near-tied explanations by different features
    (Hypothesis.strength); None treats every feature alike. `pooled`: (n,
    scatter) when u_h is the mean of n pushes at one waypoint (:func:`evidence`)."""
    from dataclasses import replace

    weights = dict(zip(feature_set.names, np.ones(len(feature_set)) if theta is None else theta))
    sets = hypothesis_sets(feature_set, candidates, objects_now)
    known = learned_templates(sets, xi_r, model)
    hyps = []
    for fs, meta in sets:
        shares = explained_shares(fs, xi_r, u_h, deformation, index, basis)
        # What an asking robot shows for a missing feature (each read of
        # fs.features builds every Feature again, so once per set).
        features, objects = fs.features, fs.objects
        found = [
            h if h.kind != "missing" else replace(h, template=(features[j], objects))
            for j, h in enumerate(_hypotheses(meta, shares, model, weights))
        ]
        found = [h for h in found if h.feature not in known]
        if PROFILE_WIDTHS and any(h.kind == "missing" for h in found):
            found += _profiled(fs, found, (xi_r, u_h, deformation, index, basis), model)
        hyps += found
    return decide(hyps, model, shares, pooled)


def learned_templates(sets: list, xi_r, model: ShareModel) -> set:
    """Labels of the templates that are one of the robot's learned features (as
    it is or realigned) measured more finely: at some width, the template's
    values along xi_r have a centred cosine (a correlation) of at least the
    share threshold with that feature's. :func:`covered` leaves out a template
    at the place of a proximity the robot has; a learned feature has no
    place, only its values, and it would otherwise always lose to the exact
    template of the object it was learned for (its gradient is an estimate
    from a few traces), so that every push about it would be "missing"."""

    def is_learned(f: Feature) -> bool:
        # objects_read unwraps realignments; a network reads no object by name.
        return f.kind in ("learned", "shifted") and objects_read(f) is None

    # Nothing to compare with (analytic features only): no values to compute.
    if not any(is_learned(f) for fs, _ in sets[:1] for f in fs.features):
        return set()
    learned, missing = [], {}
    for fs, meta in sets:
        values = None
        for j, (name, kind, _c) in enumerate(meta):
            f = fs.features[j]
            if kind == "missing" or is_learned(f):
                if values is None:
                    values = centred(fs.waypoint_values(np.asarray(xi_r, float)))
                if np.any(values[:, j]):
                    if kind == "missing":
                        missing.setdefault(name, []).append(values[:, j])
                    else:
                        learned.append(values[:, j])
    if not learned:
        return set()
    a = np.array(learned)
    return {
        label
        for label, profiles in missing.items()
        if np.max(a @ np.array(profiles).T) >= model.threshold
    }


def decide(hyps: list, model: ShareModel, shares, pooled: tuple = (1, 0.0)) -> Verdict:
    """The verdict from scored hypotheses (:func:`judge`'s second half: the
    rules of the module doc). `shares`: the push's PushShares (its size, rank
    and coordinates y)."""
    v = _verdict(hyps, model, shares, pooled)
    if v.best is None:
        # No single feature explains the push: a human who weighs several at
        # once (the paper's Assumption 1 off) pushes along a combination.
        joint = _joint_hypotheses(hyps, model, shares.y)
        if joint:
            jv = _verdict(joint, model, shares, pooled)
            if jv.best is not None or jv.suggested is not None:
                jv.hypotheses = hyps + joint
                jv.joint = True
                jv.single = hyps
                v = jv
    return _credit(v, hyps, model, shares.y)


def _credit(v: Verdict, hyps: list, model: ShareModel, y) -> Verdict:
    """Which of the features that follow the moved object the push is about.

    A realignment moves every feature that reads the object (the repair does),
    so "object j moved" is one claim and the push is credited to one of its
    features. A rational human's push is stationary, theta*^T g(xi_H) + 2
    lambda y = 0, so the non-negative fit of the push on the followers'
    gradients (with the robot's other touched features as they are) has
    coefficients c_i = theta*_i / (2 lambda): the human's own weights, up to
    the common lambda. The push is about the follower with the largest
    c_i x (its lowering -Delta Phi_i), the human's weighted change, the
    measure that defines what a push is about. The robot's weights would
    credit what it weighed in training, not what the human does now (dev,
    first pushes: multi_object 82 -> 92 %, all 92.7 -> 94.3 %).

    With two followers (the moved object's proximity and a gap it bounds,
    often nearly parallel), a noisy push makes the fit's split between them
    unstable: the credit goes to the one the posterior over the split favours
    (:func:`follower_posterior`; rational pushes get the fit's answer), and
    :func:`margin` weighs the other follower by that posterior. Dev split,
    full preset: 94.5 -> 94.9 % (noisy 91.3 -> 91.9 %, multi-object 88.0 ->
    90.0 %, rational unchanged).

    The posterior's odds are then multiplied by the followers' strengths'
    ratio (the robot's weight x lowering), the prior :func:`evidence` puts on
    every explanation. Where the followers are nearly parallel no push splits
    them (a 3-D push and four touched features leave even a rational push's
    fit non-unique) and the flat posterior is about the geometry, not the
    human; there the robot's weights decide. Dev, full preset: 95.9 -> 96.3 %
    (noisy 93.4 -> 94.3 %, multi-object 90.4 -> 92.8 %, rational 98.5 ->
    98.4 %); test, reported only: 94.5 -> 94.9 % (noisy 91.4 -> 92.3 %,
    multi-object 87.2 -> 89.6 %, rational 97.9 -> 97.7 %)."""
    from dataclasses import replace

    from .explain import joint_share

    best = v.best
    if best is None or best.kind != "moved" or y is None:
        return v
    group, seen = [], set()
    for h in hyps:
        if (
            h.kind == "moved"
            and h.object == best.object
            and h.gradient is not None
            and model.touched(h.score)
            and h.feature not in seen
        ):
            group.append(h)
            seen.add(h.feature)
    rest = [
        h
        for h in hyps
        if h.kind == "as-is"
        and h.feature not in seen
        and h.gradient is not None
        and model.touched(h.score)
    ]
    if len(group) < 2 or len(group) + len(rest) > 12:
        return v
    g = np.array([h.gradient for h in group + rest])
    _, parts = joint_share(g, y)
    c = _fitted_weights(g, y, parts)
    lowerings = np.array([max(-h.score.change, 0.0) for h in group])
    weighted = c[: len(group)] * lowerings
    credit, p_first = None, None
    if len(group) == 2:
        # Under noise the fit's split between two nearly parallel followers is
        # unstable; the posterior over the split is not (follower_posterior).
        # The other touched features keep their fitted parts (y ~ sum c_i (-g_i)).
        credit = FollowerCredit(
            features=(group[0].feature, group[1].feature),
            directions=-g[:2],
            lowerings=lowerings,
            y=y + g[2:].T @ c[2:],
            k=len(y),
            weights=(group[0].weight, group[1].weight),
        )
        p_first = credit.single
    if p_first is not None:
        credited = group[0] if p_first >= 0.5 else group[1]
    elif weighted.max() > 0.0:
        credited = group[int(np.argmax(weighted))]
    else:
        return v
    if credited.feature == best.feature:
        return replace(v, credit=credit)
    # Scored as the verdict was: jointly (appended last) when it was a joint one.
    pool = v.hypotheses[::-1] if v.joint else v.hypotheses
    credited = next((h for h in pool if h.key == credited.key), credited)
    near = [credited, *(h for h in v.near if h.key not in (credited.key, best.key))]
    return replace(v, best=credited, near=near, credit=credit)


def _fitted_weights(g: np.ndarray, y, parts: np.ndarray) -> np.ndarray:
    """The coefficients c_i of the non-negative fit y ~ sum_i c_i (-g_i) from
    joint_share's parts (parts_i = c_i along_i / |y|^2, along_i = -g_i . y):
    a rational human's theta_i / (2 lambda) (:func:`_credit`)."""
    along = -(g @ y)
    return np.divide(parts * float(y @ y), along, out=np.zeros_like(parts), where=along > 0.0)


#: Refine each missing proximity's width beyond TEMPLATE_WIDTHS (:func:`_profiled`).
PROFILE_WIDTHS = True
#: Golden-section steps in log width: the bracket (the best grid point's
#: neighbours, a factor of 4) shrinks by 0.618 per step, so 16 steps pin the
#: width to 0.06 %: a precision, not a tuned constant. One evaluation a step.
PROFILE_STEPS = 16


def _profiled(fs: FeatureSet, hyps: list, push: tuple, model: ShareModel) -> list:
    """A missing proximity at the width that explains the push best: the share
    maximised over the unknown width (a profile over the template's parameter),
    by golden section in log width around the best of :data:`TEMPLATE_WIDTHS`.
    The grid alone leaves a rational push about a missing feature a residue
    (its width is between grid points) that a robot's feature passing nearby
    can undercut; at the best width it is explained as exactly as a feature the
    robot has. Returns one hypothesis per template that improved."""
    from dataclasses import replace

    groups: dict = {}
    for h in hyps:
        if h.kind != "missing" or not model.touched(h.score):
            continue
        groups.setdefault(h.feature, []).append(h)
    todo = []
    by_name = {f.name: f for f in fs.features}
    for label, members in groups.items():
        probe = by_name.get(members[0].score.name)
        if probe is None or probe.to_dict()["kind"] != "proximity":
            continue
        d = probe.to_dict()
        widths = np.array(TEMPLATE_WIDTHS, float)
        scores = np.zeros(len(widths))
        for m in members:
            w = by_name[m.score.name].to_dict()["sigma"]
            scores[int(np.argmin(np.abs(widths - w)))] = m.score.share
        i = int(np.argmax(scores))
        lo = np.log(widths[i - 1] if i > 0 else widths[0] / 2)
        hi = np.log(widths[i + 1] if i + 1 < len(widths) else widths[-1] * 2)
        best = max(members, key=lambda m: m.score.share)
        todo.append([label, d, lo, hi, best])
    if not todo:
        return []
    golden = (np.sqrt(5.0) - 1.0) / 2.0

    def shares_at(log_widths):
        feats = [
            Feature.proximity(
                f"template:{t[0]}@{np.exp(lw):.4g}",
                t[1]["object"],
                float(np.exp(lw)),
                t[1]["planar"],
            )
            for t, lw in zip(todo, log_widths)
        ]
        out = explained_shares(FeatureSet(fs.robot, feats, fs.objects), *push)
        return out.features, out.gradients

    def value(features):
        return np.array([f.share if model.touched(f) else 0.0 for f in features])

    a = np.array([t[2] for t in todo])
    b = np.array([t[3] for t in todo])
    c, e = b - golden * (b - a), a + golden * (b - a)
    sc, se = value(shares_at(c)[0]), value(shares_at(e)[0])
    for _ in range(PROFILE_STEPS):
        # The maximum is in [a, e] where sc >= se, else in [c, b]. The kept
        # interior point is the next step's other one (golden ratio), so each
        # step evaluates one new width per template, in one FeatureSet.
        left = sc >= se
        a, b = np.where(left, a, c), np.where(left, e, b)
        c_new, e_new = b - golden * (b - a), a + golden * (b - a)
        probe = np.where(left, c_new, e_new)
        sp = value(shares_at(probe)[0])
        c, e = np.where(left, c_new, e), np.where(left, c, e_new)
        sc, se = np.where(left, sp, se), np.where(left, sc, sp)
    mid = (a + b) / 2.0
    fm, gm = shares_at(mid)
    out = []
    for j, (t, f) in enumerate(zip(todo, fm)):
        best = t[4]
        if not model.touched(f) or f.share <= best.score.share:
            continue
        out.append(
            replace(
                best,
                score=f,
                explains=model.explains(f),
                gradient=None if gm is None else gm[j],
                profiled=True,
            )
        )
    return out


def _joint_hypotheses(hyps: list, model: ShareModel, y) -> list:
    """The hypotheses again, each scored together with the robot's other
    touched features as they are (:func:`corrigible.explain.joint_share`): the
    robot's features as they are (named by the human's largest weighted
    change, as :func:`_credit` names a follower), each
    feature following a moved or new object instead of itself, and each
    missing feature of a known kind added."""
    from dataclasses import replace

    from .explain import joint_share

    as_is = [
        h for h in hyps if h.kind == "as-is" and model.touched(h.score) and h.gradient is not None
    ]
    if y is None or not as_is or len(as_is) > 11:
        return []

    def scored(h, share, name=None):
        s = replace(h.score, share=share, cosine=float(np.sqrt(max(share, 0.0))))
        out = replace(h, score=s, explains=model.explains(s))
        return out if name is None else replace(out, feature=name)

    g = np.array([h.gradient for h in as_is])
    share, parts = joint_share(g, y)
    # Named as _credit names a follower: by the human's weighted change c_i x
    # lowering_i, the measure that defines what a push is about (dev, first
    # pushes: 2 verdicts right that the largest part got wrong, none lost).
    weighted = _fitted_weights(g, y, parts) * np.array([max(-h.score.change, 0.0) for h in as_is])
    main = as_is[int(np.argmax(weighted if weighted.max() > 0.0 else parts))]
    out = [scored(main, share)]
    for h in hyps:
        if h.kind == "as-is" or h.gradient is None or not model.touched(h.score):
            continue
        others = [a.gradient for a in as_is if h.kind == "missing" or a.feature != h.feature]
        share, _ = joint_share(np.array([*others, h.gradient]), y)
        out.append(scored(h, share))
    return out


def _hypotheses(meta, shares, model, weights: dict) -> list:
    hyps: list = []
    for i, ((name, kind, c), s) in enumerate(zip(meta, shares.features)):
        hyps.append(
            Hypothesis(
                feature=name,
                kind=kind,
                object=None if c is None else c.object,
                source=None if c is None else c.source,
                delta=None if c is None else [float(v) for v in c.delta],
                score=s,
                explains=model.explains(s),
                weight=float(weights.get(name, 0.0)),
                gradient=None if shares.gradients is None else shares.gradients[i],
            )
        )
    return hyps


def _verdict(hyps, model, shares, pooled: tuple = (1, 0.0)) -> Verdict:
    mine = [h for h in hyps if h.kind != "missing"]
    best, runner, ambiguous, near = _pick([h for h in mine if h.explains], model, shares.k, *pooled)
    unknown = max(
        (h for h in hyps if h.kind == "missing" and h.explains),
        key=lambda h: h.score.share,
        default=None,
    )
    # A missing feature of a known kind wins over a feature as the robot has it
    # when it explains the push better, beyond the tie; not over a feature that
    # follows an object the robot saw move (perception backs that one).
    if unknown is not None and (
        best is None
        or (best.kind == "as-is" and not model.tied(best.score.share, unknown.score.share))
    ):
        best, runner, ambiguous, near = None, None, False, []
    if best is None:
        decision = "missing"
    elif best.kind == "as-is":
        decision = "aligned"
    else:
        decision = "misaligned"
    return Verdict(
        decision=decision,
        best=best,
        runner_up=runner,
        ambiguous=ambiguous,
        hypotheses=hyps,
        suggested=unknown if decision == "missing" else None,
        near=near,
        push_norm=shares.push_norm,
        k=shares.k,
    )
