"""Calibrate the share model P(E = 1 | share) on the dev seeds of the
generated families (``corrigible calibrate --share``).

For the first push of every dev scene, the hypotheses are scored as the
Diagnoser scores them (corrigible.diagnosis.judge). The true hypothesis (the
scene's label) is a positive sample when the push touches it; the best-scoring
touched *false* hypothesis of the same push is a negative one (the competitor
the decision has to beat). A logistic p = 1 / (1 + exp(-(share - t) / w)) is
fitted by maximum likelihood (Newton's method on the log-likelihood, classes
weighted equally: how many of each the families yield is their design, not a
prior), and its t and w are written as a ShareModel that `corrigible run` and
`corrigible evaluate` read with ``--share-model FILE``.

Only dev seeds are used: the test split stays unseen by anything fitted.
"""

from __future__ import annotations

import json
import math

import numpy as np

FORMAT = "corrigible-share-model"


def share_samples(n: int = 100, families=None) -> tuple[np.ndarray, np.ndarray]:
    """(positive shares, negative shares) from the first pushes of n dev
    scenes per family (module doc)."""
    from .. import runner
    from ..diagnosis import ShareModel, judge
    from ..explain import push_basis
    from ..repair import Diagnoser
    from .scenes import FAMILIES, generate

    untouched = ShareModel()
    pos, neg = [], []
    for fam in families or FAMILIES:
        for seed in range(n):
            spec = generate(fam, seed, "dev")
            sc = spec.scenario()
            fp = runner.first_push(sc)
            d = Diagnoser(
                sc.positions("test"), push=sc.human_push, appearance=runner.appearance(sc)
            )
            v = judge(
                fp.learner.feature_set,
                fp.xi,
                fp.push.u,
                fp.learner.deformation,
                fp.index,
                d.candidates(fp.learner.feature_set),
                untouched,
                push_basis(fp.robot, fp.xi[fp.index], sc.human_push),
            )
            false = []
            for h in v.hypotheses:
                if not untouched.touched(h.score):
                    continue
                if _is_label(h, spec.label):
                    pos.append(h.score.share)
                else:
                    false.append(h.score.share)
            if false:
                neg.append(max(false))
    return np.asarray(pos), np.asarray(neg)


def _is_label(h, label: dict) -> bool:
    if label["decision"] == "aligned":
        return h.kind == "as-is" and h.feature == label["feature"]
    if label["decision"] == "misaligned":
        return h.kind != "as-is" and h.object == label["object"] and h.feature == label["feature"]
    return False


def fit_logistic(pos, neg, *, iterations: int = 100, tol: float = 1e-10) -> tuple[float, float]:
    """(threshold, width) of the maximum-likelihood logistic separating pos (E=1)
    from neg (E=0), each class weighted to half the likelihood. Raises
    ConvergenceError when Newton's method does not converge (e.g. the classes
    are perfectly separable, where the width goes to 0)."""
    from ..errors import ConvergenceError, ParameterError

    pos, neg = np.asarray(pos, float), np.asarray(neg, float)
    if pos.size < 2 or neg.size < 2:
        raise ParameterError(f"need at least 2 samples per class, got {pos.size} and {neg.size}")
    x = np.concatenate([pos, neg])
    y = np.concatenate([np.ones(pos.size), np.zeros(neg.size)])
    wt = np.concatenate([np.full(pos.size, 0.5 / pos.size), np.full(neg.size, 0.5 / neg.size)])
    X = np.column_stack([x, np.ones_like(x)])

    def loglik(b):
        z = X @ b
        # log sigma(z) = -log(1 + e^-z), written to stay finite for large |z|.
        return float(wt @ (y * -np.logaddexp(0, -z) + (1 - y) * -np.logaddexp(0, z)))

    beta = np.array([1.0, 0.0])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ beta, -700, 700)))
        grad = X.T @ (wt * (y - p))
        hess = (X * (wt * p * (1 - p))[:, None]).T @ X
        step = np.linalg.solve(hess + 1e-12 * np.eye(2), grad)
        # Damped Newton: halve the step until the likelihood does not fall.
        f0, t = loglik(beta), 1.0
        while loglik(beta + t * step) < f0 - 1e-15 and t > 1e-8:
            t /= 2
        beta = beta + t * step
        if np.max(np.abs(t * step)) < tol * max(1.0, np.max(np.abs(beta))):
            a, b = beta
            if a <= 0:
                raise ConvergenceError("the fitted logistic decreases with the share")
            return float(-b / a), float(1.0 / a)
    raise ConvergenceError(f"the logistic fit did not converge in {iterations} iterations")


def calibrate_share(n: int = 100, families=None) -> dict:
    """Fit the share model on n dev scenes per family; a JSON-ready dict."""
    from ..diagnosis import ShareModel

    pos, neg = share_samples(n, families)
    t, w = fit_logistic(pos, neg)
    model = ShareModel(threshold=min(max(t, 1e-6), 1 - 1e-6), width=w)
    return {
        "format": FORMAT,
        "version": 1,
        "model": model.to_json(),
        "samples": {"positive": int(pos.size), "negative": int(neg.size)},
        "split": "dev",
        "scenes_per_family": int(n),
        "positive_below_threshold": float(np.mean(pos < model.threshold)),
        "negative_above_threshold": float(np.mean(neg >= model.threshold)),
    }


def save(doc: dict, path) -> None:
    """Write `doc` atomically (the previous file survives a failed write)."""
    from .._files import write_atomic

    write_atomic(path, json.dumps(doc, indent=1, sort_keys=True), "share model")


#: The ShareModel fields a model file holds.
MODEL_FIELDS = ("threshold", "width", "min_relative_activity", "tie_ratio")


def load_model(path):
    """The ShareModel in a file written by :func:`save`; ScenarioError-free,
    refuses foreign or broken files with ParameterError naming the problem."""
    from .._files import read_text
    from ..diagnosis import ShareModel
    from ..errors import ParameterError

    try:
        doc = json.loads(read_text(path, "share model", 1 << 20))
    except ValueError as e:
        raise ParameterError(f"share model '{path}': not valid JSON: {e}") from None
    except RecursionError:
        raise ParameterError(f"share model '{path}': nested too deeply") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ParameterError(f"share model '{path}': not a {FORMAT} file")
    m = doc.get("model")
    if not isinstance(m, dict) or not all(
        isinstance(m.get(k), (int, float)) and math.isfinite(m[k]) for k in MODEL_FIELDS
    ):
        raise ParameterError(
            f"share model '{path}': its model fields ({', '.join(MODEL_FIELDS)}) are missing "
            "or not numbers (files from before min_relative_activity replaced min_activity "
            "must be fitted again)"
        )
    return ShareModel(**{k: float(m[k]) for k in MODEL_FIELDS})
