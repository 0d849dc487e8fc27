"""The methods compared on every scene, run on the same scene with the same
human (the same random stream, so the first push is the same push).

* ``plain``: the update of eq. 5 for every push (Gamma = 1), no diagnosis.
* ``beta_adaptive``: Algorithm 1 alone: Gamma = P(E = 1 | beta-hat) from the
  prior-art relevance densities, no repair.
* ``always_learn``: FERL's answer to every unexplained push: learn a new
  feature (unexplained by the explained share, so the trigger is as good as
  the repair's; it never considers that an object moved).
* ``paper_beta``: Algorithm 2 as the paper states it: after a low beta-hat,
  beta_Delta per feature on IK-shifted trajectories, against the relevance
  densities (corrigible.repair.Repairer).
* ``repair``: this project's diagnosis: every hypothesis scored by the
  explained share on every push (corrigible.repair.Diagnoser).
* ``repair_ask``: the same, asking the human to choose when the verdict is
  ambiguous, or still unsure when the pushes ran out
  (corrigible.repair.HumanChoice; every answer is a query).
* ``oracle``: a robot with the human's true features at the true positions,
  learning the weights with the plain update; regret is measured against it.

Missing features are taught by :class:`corrigible.repair.ExactTeacher` (the
human's own feature) unless ``teacher="ferl"``: the evaluation measures the
diagnosis, not how well 20 traces teach a network.
"""

from __future__ import annotations

import time

import numpy as np

METHODS = (
    "plain",
    "beta_adaptive",
    "always_learn",
    "paper_beta",
    "repair",
    "repair_ask",
    "oracle",
)
#: Methods whose verdicts are scored.
DIAGNOSING = ("always_learn", "paper_beta", "repair", "repair_ask")


class _Plain:
    """Diagnoser-shaped hook for the plain update: every push fully trusted."""

    def __call__(self, learner, xi_r, u_h, index, history=()):
        from ..repair import Outcome

        return Outcome("n/a", None, learner.feature_set, learner.theta.copy(), 1.0)


def _teacher(kind: str, human, robot, scenario):
    from ..repair import ExactTeacher, Teacher

    if kind == "exact":
        return ExactTeacher(human)
    if kind == "ferl":
        return Teacher(human, robot, inputs=tuple(scenario.learner_inputs))
    raise ValueError(f"teacher: must be 'exact' or 'ferl', got {kind!r}")


def _oracle_learner(scenario, robot, learner):
    """The human's features at the true positions, the robot's weights where it
    has the feature (a copy gets its original's), 0 for the others."""
    from ..loop import Learner
    from ..scenario import build_features

    names = [f.name for f in scenario.features]
    fs = build_features(scenario, names, "test", robot)
    theta = []
    for n in names:
        base = n[: -len("_copy")] if n.endswith("_copy") else n
        theta.append(float(scenario.learner_theta.get(base, 0.0)))
    return Learner(
        fs,
        theta,
        learner.deformation,
        alpha=learner.alpha,
        effort=learner.effort,
        smoothness=learner.smoothness,
        collision=learner.collision,
    )


def verdict_of(method: str, record) -> dict | None:
    """The first push' verdict as {decision, object, feature}, or None."""
    e = record.extra
    if method in ("repair", "repair_ask", "always_learn"):
        v = e.get("verdict")
        if v is None:
            return None
        best = v.get("best") or {}
        # The human chose among the explanations shown, unless the feature it
        # then taught was one the robot has (the verdict was made that one's).
        if e.get("answer") == "none of these" and not e.get("taught_is_known"):
            best, v = {}, {**v, "decision": "missing"}
        elif e.get("answer") and not e.get("taught_is_known"):
            best = next((h for h in v["hypotheses"] if _key(h) == e["answer"]), None)
            if best is None:
                raise ValueError(f"the answer {e['answer']!r} is none of the verdict's hypotheses")
            kind = best["kind"]
            v = {
                **v,
                "decision": {"as-is": "aligned", "missing": "missing"}.get(kind, "misaligned"),
            }
        obj = best.get("object")
        if obj is not None and obj.startswith("unnamed@"):
            obj = best.get("source")
        return {
            "decision": v["decision"],
            "object": obj,
            "feature": best.get("feature"),
            "ambiguous": bool(v.get("ambiguous")),
            "outcome": e.get("decision"),
        }
    if method == "paper_beta":
        d = e.get("decision")
        if d is None:
            return None
        diag = e.get("diagnosis") or {}
        tied = (e.get("realigned") or []) + [a.split("@")[0] for a in e.get("added") or []]
        kind = diag.get("kind") or ""
        obj = kind.split(":", 1)[1] if kind.startswith("new:") else diag.get("moved_object")
        return {
            "decision": d,
            "object": obj if d == "misaligned" else None,
            "feature": tied[0] if (d == "misaligned" and tied) else None,
            "ambiguous": False,
            "outcome": d,
        }
    return None


def _key(h: dict) -> str:
    return h["feature"] if h["kind"] == "as-is" else f"{h['feature']}@{h['object']}"


def is_right(verdict: dict | None, label: dict) -> bool | None:
    """Right decision; for misaligned also the right object and feature; for
    aligned the right feature when the method names one."""
    if verdict is None:
        return None
    if verdict["decision"] != label["decision"]:
        return False
    if label["decision"] == "misaligned":
        return verdict["object"] == label["object"] and verdict["feature"] == label["feature"]
    if label["decision"] == "aligned" and verdict.get("feature") is not None:
        return verdict["feature"] == label["feature"]
    return True


def base_learner(
    spec, features: str = "frozen", trace_end: float | None = None, tail_margin: float = 0.0
):
    """The robot as it left training, built once per scene and shared by the
    methods: its features frozen analytic copies or learned from traces (FERL)."""
    import dataclasses

    from .. import runner
    from .._core import Robot

    if features not in ("frozen", "learned"):
        raise ValueError(f"features: must be 'frozen' or 'learned', got {features!r}")
    sc = dataclasses.replace(spec.scenario(), learner_model=features)
    robot = Robot.from_urdf(sc.urdf, sc.ee_link)
    return runner.make_learner(sc, robot, trace_end=trace_end, tail_margin=tail_margin)


def _fresh(template):
    """A new Learner with the template's features and weights (nothing shared
    that a method changes: feature sets are rebuilt, not edited, by repairs)."""
    from ..loop import Learner

    t = template
    return Learner(
        t.feature_set,
        t.theta.copy(),
        t.deformation,
        alpha=t.alpha,
        effort=t.effort,
        smoothness=t.smoothness,
        theta_max=t.theta_max,
        # The same obstacles: the scene's label was checked on plans that keep clear of them.
        collision=t.collision,
    )


def run_method(method: str, spec, *, teacher: str = "exact", model=None, base=None) -> dict:
    """One method on one generated scene (a SceneSpec): its verdict on the
    first push, the final plan's true cost, growth and time. `base` is the
    robot from :func:`base_learner` (default: frozen features)."""
    from .. import runner
    from .._core import Robot
    from ..loop import algorithm1
    from ..repair import Diagnoser, HumanChoice, Repairer
    from ..scenario import endpoints

    sc = spec.scenario()
    robot = Robot.from_urdf(sc.urdf, sc.ee_link)
    start, goal = endpoints(sc, robot)
    learner = _fresh(base if base is not None else base_learner(spec))
    human = runner.make_human(sc, robot, np.random.default_rng(sc.seed))
    kw: dict = {}
    if method == "plain":
        kw["diagnoser"] = _Plain()
    elif method == "oracle":
        learner = _oracle_learner(sc, robot, learner)
        kw["diagnoser"] = _Plain()
    elif method in ("repair", "repair_ask"):
        kw["diagnoser"] = Diagnoser(
            sc.positions("test"),
            model=model,
            push=sc.human_push,
            teacher=_teacher(teacher, human, robot, sc),
            appearance=runner.appearance(sc),
            identities_known=sc.learner_identities == "known",
            ask=HumanChoice(human, seed=sc.seed) if method == "repair_ask" else None,
            max_pooled=runner.max_pooled(sc.corrections),
        )
    elif method == "always_learn":
        # Sees no objects elsewhere: its only answers are "aligned" and "learn".
        d = Diagnoser({}, model=model, push=sc.human_push)
        d.teacher = _teacher(teacher, human, robot, sc)
        kw["diagnoser"] = d
    elif method == "paper_beta":
        from ..repair import AlignmentPolicy

        kw["on_low_confidence"] = Repairer(
            sc.positions("test"),
            policy=AlignmentPolicy(**sc.policy),
            teacher=_teacher(teacher, human, robot, sc),
            identities_known=sc.learner_identities == "known",
        )
    elif method != "beta_adaptive":
        raise ValueError(f"method: unknown '{method}' (known: {', '.join(METHODS)})")
    scene = runner.make_scene(sc) if spec.sensed else None
    if scene is not None:

        def execute(xi, push):
            # As `run`: u_H and how it was told from the world, so that a push
            # the arm's contacts or a felt joint limit bent is not learned from.
            return runner.sensed_push(scene, xi, push)

        kw["execute"] = execute
    n0 = len(learner.feature_set)
    t0 = time.perf_counter()
    try:
        result = algorithm1(learner, human, start, goal, sc.waypoints, sc.corrections, **kw)
    finally:
        if scene is not None:
            scene.close()
    seconds = time.perf_counter() - t0
    recs = result.corrections
    # The verdict the robot acted on: the first push it did not defer
    # (repair.Diagnoser pools repeats while unsure), else its last guess.
    acted = next((i for i, r in enumerate(recs) if r.extra.get("decision") != "deferred"), None)
    at = len(recs) - 1 if acted is None else acted
    verdict = verdict_of(method, recs[at]) if recs else None
    sizes = [len(r.theta_after) for r in recs]
    # Features taught (also those the robot had, and those whose repair then
    # failed), and answers to "which of these is it?"
    queries = sum(
        1 for r in recs if r.extra.get("taught_feature") or r.extra.get("taught_is_known")
    ) + sum(1 for r in recs if r.extra.get("asked"))
    return {
        "verdict": verdict,
        "right": is_right(verdict, spec.label),
        "true_cost_initial": float(result.true_cost_before),
        "true_cost_final": float(result.true_cost_after),
        "features_added": len(learner.feature_set) - n0,
        "queries": queries,
        "features_per_correction": sizes,
        "n_corrections": len(recs),
        "first_push_norm": float(recs[0].u_h_norm) if recs else None,
        # Pushes the verdict rests on (1: the first push alone); None: never settled.
        "pushes_to_verdict": None if (verdict is None or acted is None) else acted + 1,
        "later_decisions": [r.extra.get("decision") for r in recs[1:]],
        "seconds_per_correction": seconds / max(len(recs), 1),
        "error": None,
    }


def run_scene(
    spec,
    methods=METHODS,
    *,
    teacher: str = "exact",
    model=None,
    features: str = "frozen",
    trace_end: float | None = None,
    tail_margin: float = 0.0,
) -> dict:
    """Every method on one scene, with regret against the oracle."""
    from ..errors import Error

    base = base_learner(spec, features, trace_end, tail_margin)
    out = {}
    for m in methods:
        try:
            out[m] = run_method(m, spec, teacher=teacher, model=model, base=base)
        except (Error, ValueError, RuntimeError) as e:  # a failure is a result, not a crash
            out[m] = {"error": f"{type(e).__name__}: {e}", "verdict": None, "right": None}
    oracle = out.get("oracle", {}).get("true_cost_final")
    for r in out.values():
        c = r.get("true_cost_final")
        r["regret"] = None if (oracle is None or c is None) else (c - oracle) / max(oracle, 1e-9)
    first = next((r["first_push_norm"] for r in out.values() if r.get("first_push_norm")), None)
    return {"scene": {**spec.meta(), "push_norm": first}, "methods": out}
