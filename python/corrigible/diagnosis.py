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
* ``missing``: none of them does.

A hypothesis *explains* the push when its feature is touched by the push
(activity >= ``min_activity``) and the push lies along its gradient (share >=
the :class:`ShareModel` threshold). Among explaining hypotheses the one with the
largest sensitivity wins: every hypothesis about feature i carries the human's
one weight theta_i, and a rational push has size theta_i * sensitivity /
(2 lambda), so the steepest explanation needs the least weight; a stale feature
whose far tail happens to point the push's way loses to its realigned copy.
When the runner-up is within ``ambiguity_ratio`` of the winner (and is a
different hypothesis) the verdict says ``ambiguous``: the robot acts on the
winner but reports that it could be asked.

Nothing here depends on the push's size, on the human's effort lambda or on the
units of u: shares are cosines, activities are feature values in [0, 1], and
sensitivities are only compared with each other within one push.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ._core import Deformation, Feature, FeatureSet
from .errors import ParameterError
from .explain import FeatureShare, explained_shares


@dataclass
class ShareModel:
    """P(E = 1 | share): how likely a push with this explained share is
    explained by the features (the confidence Gamma of eq. 10-11, and the one
    threshold both Algorithm 1 and Algorithm 2 decide with).

    A logistic in the share, 1/2 at ``threshold``; ``width`` sets how soft it is.
    ``corrigible calibrate`` fits both from labelled simulated pushes.
    """

    threshold: float = 0.8
    width: float = 0.05
    #: A feature whose largest value on the moved waypoints is below this is
    #: untouched by the push (features are in [0, 1]).
    min_activity: float = 0.01
    #: Runner-up within this factor of the winner's sensitivity: ambiguous.
    ambiguity_ratio: float = 1.5

    def __post_init__(self):
        for name in ("threshold", "width", "min_activity", "ambiguity_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ParameterError(f"{name}: must be a finite number, got {v!r}")
        if not 0.0 < self.threshold < 1.0:
            raise ParameterError(f"threshold: must be in (0, 1), got {self.threshold}")
        if self.width <= 0.0:
            raise ParameterError(f"width: must be > 0, got {self.width}")
        if not 0.0 <= self.min_activity < 1.0:
            raise ParameterError(f"min_activity: must be in [0, 1), got {self.min_activity}")
        if self.ambiguity_ratio < 1.0:
            raise ParameterError(f"ambiguity_ratio: must be >= 1, got {self.ambiguity_ratio}")

    def p_explained(self, share: float) -> float:
        z = (share - self.threshold) / self.width
        return float(1.0 / (1.0 + math.exp(-max(min(z, 700.0), -700.0))))

    def touched(self, f: FeatureShare) -> bool:
        return f.activity >= self.min_activity and f.sensitivity > 0.0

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


@dataclass
class Hypothesis:
    feature: str  # the robot's feature
    kind: str  # "as-is" | "moved" | "new"
    object: str | None  # the object it follows (None: as-is)
    source: str | None
    delta: list | None
    score: FeatureShare
    explains: bool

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
class Verdict:
    """What the robot makes of one push."""

    decision: str  # "aligned" | "misaligned" | "missing"
    best: Hypothesis | None
    runner_up: Hypothesis | None
    ambiguous: bool
    hypotheses: list[Hypothesis] = field(default_factory=list)
    push_norm: float = 0.0
    k: int = 0

    @property
    def share(self) -> float:
        """The winner's explained share (the best share of any touched feature
        when nothing explains the push)."""
        if self.best is not None:
            return self.best.score.share
        touched = [h.score.share for h in self.hypotheses if h.score.activity > 0]
        return max(touched, default=0.0)

    def to_json(self) -> dict:
        return {
            "decision": self.decision,
            "ambiguous": self.ambiguous,
            "best": None if self.best is None else self.best.to_json(),
            "runner_up": None if self.runner_up is None else self.runner_up.to_json(),
            "share": self.share,
            "k": self.k,
            "hypotheses": [h.to_json() for h in self.hypotheses],
        }


def judge(
    feature_set: FeatureSet,
    xi_r,
    u_h,
    deformation: Deformation,
    index: int,
    candidates: list[Candidate],
    model: ShareModel,
    basis: np.ndarray | None = None,
) -> Verdict:
    """Score every hypothesis (module doc) for the push u_h at `index` of xi_r
    and pick the verdict."""
    features = list(feature_set.features)
    meta: list[tuple[str, str, Candidate | None]] = [(f.name, "as-is", None) for f in features]
    for c in candidates:
        for f in feature_set.features:
            features.append(Feature.shifted(f"{f.name}@{c.object}/{c.source}", f, c.delta))
            meta.append((f.name, c.kind, c))
    all_fs = FeatureSet(feature_set.robot, features, feature_set.objects)
    shares = explained_shares(all_fs, xi_r, u_h, deformation, index, basis)
    hyps = []
    for (name, kind, c), s in zip(meta, shares.features):
        hyps.append(
            Hypothesis(
                feature=name,
                kind=kind,
                object=None if c is None else c.object,
                source=None if c is None else c.source,
                delta=None if c is None else [float(v) for v in c.delta],
                score=s,
                explains=model.explains(s),
            )
        )
    # Steepest explanation first; as-is before a shift on exact ties (no change
    # to the representation without evidence for it).
    ranked = sorted(
        (h for h in hyps if h.explains),
        key=lambda h: (-h.score.sensitivity, h.kind != "as-is"),
    )
    best = ranked[0] if ranked else None
    runner = next((h for h in ranked[1:] if h.key != best.key), None) if best else None
    ambiguous = bool(
        best is not None
        and runner is not None
        and (runner.kind, runner.object) != (best.kind, best.object)
        and runner.score.sensitivity * model.ambiguity_ratio >= best.score.sensitivity
    )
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
        push_norm=shares.push_norm,
        k=shares.k,
    )
