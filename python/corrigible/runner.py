"""Run a scenario end to end: build the arm, the human, the learner and the
PyBullet scene from a :class:`~corrigible.scenario.Scenario`, then Algorithm 1."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ._core import Deformation, Robot
from .loop import Learner, LowConfidenceHook, RunResult, algorithm1
from .scenario import Scenario, build_features, endpoints

#: How long the simulated human leans on the arm (seconds).
PUSH_SECONDS = 0.25
#: Longest trace (states) the human shows for each feature in training.
TRAINING_TRACE_STEPS = 40
#: ... and where it ends: once the feature has fallen to this fraction of its top.
TRAINING_TRACE_END = 0.05


def learn_training_features(
    scenario: Scenario,
    robot: Robot,
    n_traces: int = 10,
    seed: int = 0,
    end_fraction: float = TRAINING_TRACE_END,
    tail_margin: float = 0.0,
    head: str = "softplus",
):
    """The robot's features as FERL would have learned them in training: for
    each learner feature, traces from the simulated human in the training
    layout, and a network trained on them (`[learner] model = "learned"`).

    The traces start at the feature's top and end once it has fallen to 5 %
    of that, wandering sideways as they descend: they start equally high and
    end equally low (FERL's equivalence pairs hold) and stay where the feature
    changes. Traces that run on through the flat region teach the ranking an
    order the feature does not have there, and the network then keeps a slope
    far from the object, as no proximity does. The network reads the parts
    of the task state in `[learner] inputs`; the objects, which stand still
    in one layout, it cannot read anyway (corrigible._core.train_feature).
    `head` is the network's output unit: FERL's softplus (smooth, fading to 0
    beyond the traces with its gradient kept) or a linear one clamped to
    [0, 1] (benches/learned_fidelity.py compares them)."""
    from ._core import FeatureSet, raw_states, train_feature
    from .human import SimulatedHuman

    train = scenario.positions("train")
    truth = build_features(scenario, scenario.learner_features, "train", robot)
    teacher = SimulatedHuman(truth, np.ones(len(truth)), rng=np.random.default_rng(seed))
    start, goal = endpoints(scenario, robot)
    learned = []
    for i, name in enumerate(scenario.learner_features):
        traces = teacher.feature_traces(
            name,
            n_traces,
            TRAINING_TRACE_STEPS,
            robot,
            (start + goal) / 2,
            step=0.03,
            start="top",
            end_fraction=end_fraction,
            wander=0.5,
        )
        states = [raw_states(robot, t, train) for t in traces]
        feature, _ = train_feature(
            name, states, seed=seed + i, inputs=scenario.learner_inputs, head=head
        )
        learned.append(with_tail(feature, tail_margin))
    return FeatureSet(robot, learned, train)


def with_tail(feature, margin: float):
    """A learned feature whose [0, 1] normalisation starts `margin` spans below
    its lowest training state, so that beyond the traces the network's own
    extrapolation, not a clamp at 0, gives the value and the gradient. 0: as
    trained."""
    if margin <= 0:
        return feature
    from ._core import Feature

    d = feature.to_dict()
    lo, hi = d["output_range"]
    layers = [(np.asarray(w, float), np.asarray(b, float)) for w, b in d["layers"]]
    return Feature.learned(
        d["name"], layers, d["leaky_slope"], (lo - margin * (hi - lo), hi), d.get("softplus", False)
    )


def irl_weights(scenario: Scenario, robot: Robot, feature_set) -> np.ndarray:
    """theta-hat by offline IRL (eq. 2) from the simulated human's
    demonstrations in the training layout, with the robot's features; negative
    weights are clipped to 0 (features are costs)."""
    from .human import SimulatedHuman
    from .irl import weights_from_demonstrations

    rng = np.random.default_rng(scenario.seed)
    truth = build_features(scenario, scenario.learner_features, "train", robot)
    theta_star = [scenario.human_theta[n] for n in scenario.learner_features]
    human = SimulatedHuman(
        truth,
        theta_star,
        effort=scenario.human_effort,
        rationality=scenario.human_rationality or 50.0,
        rng=rng,
    )
    start, goal = endpoints(scenario, robot)
    result = weights_from_demonstrations(
        feature_set,
        human,
        start,
        goal,
        scenario.waypoints,
        rng,
        n_demonstrations=scenario.learner_demonstrations,
        smoothness=scenario.smoothness,
    ).check()
    return np.maximum(result.theta, 0.0)


def make_learner(
    scenario: Scenario,
    robot: Robot,
    trace_end: float | None = None,
    tail_margin: float = 0.0,
) -> Learner:
    """The robot as it left training: the scenario's learner features, frozen at
    the objects' training positions, with the learner's weights."""
    if scenario.learner_model == "learned":
        fs = learn_training_features(
            scenario,
            robot,
            end_fraction=TRAINING_TRACE_END if trace_end is None else trace_end,
            tail_margin=tail_margin,
        )
    else:
        fs = build_features(scenario, scenario.learner_features, "train", robot)
    deform = Deformation(scenario.waypoints, scenario.mu, window=scenario.window)
    if scenario.learner_initial == "irl":
        theta = irl_weights(scenario, robot, fs)
    else:
        theta = [scenario.learner_theta[n] for n in scenario.learner_features]
    effort = (
        scenario.learner_effort if scenario.learner_effort is not None else scenario.human_effort
    )
    collision = None
    if scenario.collisions:
        from .collision import scene_for

        # The robot plans around the table and the objects where they stand now.
        collision = scene_for(scenario, robot, "test")
    return Learner(
        fs,
        theta,
        deform,
        alpha=scenario.learner_alpha,
        effort=effort,
        smoothness=scenario.smoothness,
        collision=collision,
    )


def make_human(scenario: Scenario, robot: Robot, rng: np.random.Generator):
    """The human: every true feature, at the objects' positions now."""
    from .human import SimulatedHuman

    names = [f.name for f in scenario.features]
    fs = build_features(scenario, names, "test", robot)
    return SimulatedHuman(
        fs,
        [scenario.human_theta[n] for n in names],
        effort=scenario.human_effort,
        rationality=scenario.human_rationality,
        push=scenario.human_push,
        rng=rng,
        one_feature_at_a_time=scenario.one_feature_at_a_time,
    )


def appearance(scenario: Scenario) -> dict:
    """{object: (shape, size)}: what the robot sees of each object, so a new
    object can be paired with the training objects that look like it."""
    return {o.name: (o.shape, tuple(round(float(v), 6) for v in o.size)) for o in scenario.objects}


def make_scene(scenario: Scenario, gui: bool = False):
    """The PyBullet world with the objects where they stand now."""
    from .sim import OBJECT_COLORS, Scene, SceneObject

    objects = [
        SceneObject(
            name=o.name,
            shape=o.shape,
            position=o.test,
            size=o.size,
            color=OBJECT_COLORS[i % len(OBJECT_COLORS)],
        )
        for i, o in enumerate(scenario.objects)
    ]
    return Scene(scenario.urdf, scenario.ee_link, objects=objects, gui=gui)


def run_scenario(
    scenario: Scenario,
    *,
    simulate: bool = True,
    gui: bool = False,
    on_low_confidence: LowConfidenceHook | None = None,
    repair: bool = False,
    policy=None,
    progress: Callable[[str], None] | None = None,
    relevance=None,
    diagnosis: str = "share",
    model=None,
    teacher=None,
    gui_hold: float | None = None,
    ask: bool = False,
) -> RunResult:
    """Algorithm 1 on a scenario. With `simulate`, each plan is executed in
    PyBullet and u_H is what the arm's torque sensing measured during the push;
    otherwise u_H is the simulated human's exact push.

    With `repair`, Algorithm 2 runs: by default (`diagnosis="share"`) on every
    push, deciding by the explained share (corrigible.diagnosis, `model` a
    ShareModel); `diagnosis="beta"` is the paper's rule (beta-hat and
    beta_Delta against the relevance densities, run only after a low-confidence
    push), with `policy`. `teacher` answers requests for a missing feature
    (default: FERL from the simulated human's traces). `ask` (share
    diagnosis only): when a verdict is ambiguous, or still unsure once the
    pushes may pool no more, the simulated human chooses among the
    explanations (corrigible.repair.HumanChoice; `evaluate`'s repair_ask)."""
    if diagnosis not in ("share", "beta"):
        from .errors import ParameterError

        raise ParameterError(f"diagnosis: must be 'share' or 'beta', got {diagnosis!r}")
    if ask and not (repair and diagnosis == "share" and on_low_confidence is None):
        from .errors import ParameterError

        raise ParameterError("ask: needs the share diagnosis (repair=True, diagnosis='share')")
    say = progress or (lambda s: None)
    rng = np.random.default_rng(scenario.seed)
    robot = Robot.from_urdf(scenario.urdf, scenario.ee_link)
    start, goal = endpoints(scenario, robot)
    if scenario.learner_model == "learned":
        say(f"learning the robot's features in the training layout: {scenario.learner_features}")
    learner = make_learner(scenario, robot)
    if relevance is not None:  # a calibrated P(beta | E) (corrigible.calibrate)
        learner.relevance = relevance
    human = make_human(scenario, robot, rng)
    scene = make_scene(scenario, gui=gui) if simulate else None
    diagnoser = None
    if repair and on_low_confidence is None:
        from .repair import Diagnoser, HumanChoice, Repairer, Teacher

        # Algorithm 2: the robot sees where the objects are now; the simulated
        # human teaches a missing feature when asked.
        def trained(epoch, loss):
            if epoch % 20 == 0:
                say(f"  training the new feature: epoch {epoch}, loss {loss:.4f}")

        if teacher is None:
            teacher = Teacher(human, robot, progress=trained, inputs=tuple(scenario.learner_inputs))
        if diagnosis == "share":
            diagnoser = Diagnoser(
                scenario.positions("test"),
                model=model,
                push=scenario.human_push,
                teacher=teacher,
                identities_known=scenario.learner_identities == "known",
                appearance=appearance(scenario),
                max_pooled=max_pooled(scenario.corrections),
                ask=HumanChoice(human, seed=scenario.seed) if ask else None,
            )
        elif policy is None:
            from .repair import AlignmentPolicy

            policy = AlignmentPolicy(**scenario.policy)
        if diagnosis == "beta":
            on_low_confidence = Repairer(
                scenario.positions("test"),
                policy=policy,
                teacher=teacher,
                identities_known=scenario.learner_identities == "known",
            )
    # What the figures need (corrigible.figures); kept off the JSON.
    recorder = _Recorder(learner)
    on_low_confidence = recorder.wrap(on_low_confidence)
    execute = None
    if scene is not None:

        def execute(xi, push):
            scene.draw_path(xi, (0.6, 0.6, 0.6), 2.0)
            return sensed_push(scene, xi, push)

    try:
        result = algorithm1(
            learner,
            human,
            start,
            goal,
            scenario.waypoints,
            scenario.corrections,
            execute=execute,
            on_low_confidence=on_low_confidence,
            diagnoser=recorder.wrap(diagnoser),
            progress=say,
        )
        if scene is not None and gui:
            # The whole episode: the first plan and the last replan drawn, the
            # replan run, then the window stays until closed (or gui_hold s).
            scene.draw_path(result.xi_before, (0.6, 0.6, 0.6), 2.0, "first plan")
            scene.draw_path(result.xi_after, (0.1, 0.7, 0.1), 4.0, "replanned")
            say("showing the replanned path; close the window to finish")
            scene.execute(result.xi_after)
            scene.wait_for_close(gui_hold)
    finally:
        if scene is not None:
            scene.close()
    result.extra["learner"] = {"features": learner.names, "theta": learner.theta_dict()}
    result.extra["scenario"] = {
        "name": scenario.name,
        "source": scenario.source,
        "simulated": simulate,
        "moved": [o.name for o in scenario.objects if o.moved],
    }
    result.artifacts = recorder.artifacts(
        result, robot=robot, scenario=scenario, start=start, goal=goal, human=human, policy=policy
    )
    return result


class _Recorder:
    """Keeps, as Algorithm 1 runs, what the figures draw: each push's xi_R, u_H and
    the features the robot judged it with (learner.detect calls made by the loop
    itself, not by the repair hook), without changing what the loop does."""

    def __init__(self, learner: Learner):
        self.learner = learner
        self.features_before = learner.feature_set
        self.pushes: list[dict] = []
        self._in_hook = False
        detect = learner.detect

        def recording_detect(xi_r, u_h, index, feature_set=None):
            d = detect(xi_r, u_h, index, feature_set)
            if not self._in_hook:
                self.pushes.append(
                    {
                        "xi_r": np.array(xi_r, dtype=float),
                        "u_h": np.array(u_h, dtype=float),
                        "index": int(index),
                        "feature_set": feature_set or learner.feature_set,
                        "detection": d,
                    }
                )
            return d

        learner.detect = recording_detect

    def wrap(self, hook):
        """`hook` (the low-confidence hook or the Diagnoser), with the detections
        it makes itself kept off the record; None stays None."""
        if hook is None:
            return None

        def wrapped(*args, **kw):
            self._in_hook = True
            try:
                return hook(*args, **kw)
            finally:
                self._in_hook = False

        return wrapped

    def artifacts(self, result: RunResult, **kw) -> dict:
        from ._core import shift_trajectory
        from .errors import Error

        learner = self.learner
        corrections = []
        for i, (p, c) in enumerate(zip(self.pushes, result.corrections)):
            xi_r = p["xi_r"]
            nxt = self.pushes[i + 1]["xi_r"] if i + 1 < len(self.pushes) else result.xi_after
            item = {
                **p,
                "xi_h": learner.deformation.apply(xi_r, p["u_h"], p["index"]),
                "xi_after": np.array(nxt, dtype=float),
                "delta": None,
                "xi_r_shifted": None,
                "xi_h_shifted": None,
            }
            delta = (c.extra.get("diagnosis") or {}).get("delta")
            if delta is not None:
                item["delta"] = np.asarray(delta, dtype=float)
                try:
                    item["xi_r_shifted"] = shift_trajectory(kw["robot"], xi_r, delta)[0]
                    item["xi_h_shifted"] = shift_trajectory(kw["robot"], item["xi_h"], delta)[0]
                except Error:
                    pass
            corrections.append(item)
        return {
            **kw,
            "human_features": kw["human"].feature_set,
            "features_before": self.features_before,
            "features_after": learner.feature_set,
            "relevance": learner.relevance,
            "xi_before": result.xi_before,
            "xi_after": result.xi_after,
            "corrections": corrections,
        }


@dataclass
class FirstPush:
    """The robot's first plan on a scenario and the human's push on it."""

    robot: Robot
    learner: Learner
    human: object  # SimulatedHuman
    xi: np.ndarray
    index: int
    push: object  # corrigible.human.Push


def first_push(scenario: Scenario) -> FirstPush:
    """Build arm, learner and human as run_scenario does, plan once and let the
    human push (exactly, no simulation): what one diagnosis looks at."""
    robot = Robot.from_urdf(scenario.urdf, scenario.ee_link)
    start, goal = endpoints(scenario, robot)
    learner = make_learner(scenario, robot)
    human = make_human(scenario, robot, np.random.default_rng(scenario.seed))
    xi = learner.plan(start, goal, scenario.waypoints).xi
    index = human.choose_index(xi, learner.deformation)
    push = human.correct(xi, learner.deformation, index=index)
    return FirstPush(robot, learner, human, xi, index, push)


def format_report(scenario: Scenario, result: RunResult) -> str:
    out = [f"scenario: {scenario.name}  ({scenario.source})"]
    if scenario.description:
        out.append(f"  {scenario.description}")
    moved = [o.name for o in scenario.objects if o.moved]
    out.append(f"  objects moved since training: {', '.join(moved) or 'none'}")
    out.append(
        f"  robot's features: {', '.join(scenario.learner_features)}; human's: "
        f"{', '.join(f.name for f in scenario.features)}"
    )
    out.append("")
    for i, c in enumerate(result.corrections):
        out.append(
            f"correction {i + 1}: waypoint {c.index}"
            + (f", force {np.round(c.force, 2).tolist()} N" if c.force else "")
        )
        out.append(
            f"  ||u_H|| = {c.u_h_norm:.4f}   ||u*|| = {c.u_star_norm:.4f} "
            f"({c.u_star_status})   beta-hat = {c.beta:.4g} ({c.beta_kind})   "
            f"Gamma = {c.gamma:.4f}"
        )
        out.append(f"  {'feature':<10} {'Phi(xi_R)':>10} {'Phi(xi_H)':>10}  theta before -> after")
        for n in c.phi_r:
            # A feature learned at this correction has no weight before it.
            before = f"{c.theta_before[n]:>12.4f}" if n in c.theta_before else f"{'(new)':>12}"
            out.append(
                f"  {n:<10} {c.phi_r[n]:>10.4f} {c.phi_h[n]:>10.4f}  "
                f"{before} -> {c.theta_after[n]:.4f}"
            )
        out.extend(_diagnosis_lines(c.extra))
        out.append(
            f"  true cost of the plan: {c.true_cost_before:.4f} -> {c.true_cost_after:.4f}"
            f"   (replan {c.plan_status})"
        )
        out.append("")
    if not result.corrections:
        out.append("no corrections: the human was satisfied with the first plan")
    out.append(
        f"true cost: {result.true_cost_before:.4f} before, {result.true_cost_after:.4f} after"
    )
    return "\n".join(out)


def sensed_push(scene, xi, push):
    """What the simulated arm makes of `push` on the plan `xi`, as
    `algorithm1`'s `execute` returns it: (u_H read at the push's waypoint,
    how it was told from the world; see `sim.Execution`). A force is applied
    to the arm and sensed through its joint torques; a joint-torque push has no
    physical stand-in and is handed over as it is."""
    if push.force is None:
        return push.u
    run = scene.execute(xi, push=(push.index, push.force, PUSH_SECONDS))
    return run.u_h_at_waypoint, run.sensing


def max_pooled(corrections: int) -> int:
    """How many pushes the Diagnoser may pool in a simulated run of
    `corrections` pushes: its default (5), but never more than the run has,
    so the last push is acted on rather than left deferred (a one-push
    scenario asks what the robot makes of that push). A simulation's
    convenience: a robot among people does not know how often they will push."""
    from .repair import MAX_POOLED

    return max(1, min(MAX_POOLED, int(corrections)))


def _diagnosis_lines(extra: dict) -> list[str]:
    """Algorithm 2's part of a correction's report, when it ran."""
    if "decision" not in extra:
        return []
    out = [
        f"  decision: {extra['decision']}"
        + (
            f" (beta-hat as detected {extra['beta_detected']:.4g})"
            if "beta_detected" in extra
            else ""
        )
    ]
    diag = extra.get("diagnosis")
    if diag and diag.get("features"):
        out.append(
            f"  moved object: {diag['moved_object']}, Delta = {np.round(diag['delta'], 3).tolist()}"
        )
        out.append(
            f"  {'feature':<10} {'Phi(xi_R+D)':>12} {'Phi(xi_H+D)':>12} {'||u*_D||':>9} "
            f"{'beta_Delta':>11}  explains"
        )
        for f in diag["features"]:
            out.append(
                f"  {f['name']:<10} {f['phi_r_shifted']:>12.4f} {f['phi_h_shifted']:>12.4f} "
                f"{f['u_star_norm']:>9.4f} {f['beta_delta']:>11.4g}  "
                f"{'yes' if f['explains'] else 'no'}"
            )
        if diag.get("unreachable_waypoints"):
            out.append(f"  waypoints IK could not shift: {diag['unreachable_waypoints']}")
        if extra.get("undecided"):
            out.append(f"  no verdict: {extra['undecided']}; confidence kept at beta-hat")
    verdict = extra.get("verdict")
    if verdict:
        best = verdict.get("best")
        out.append(
            f"  explained share: {extra['share_detected']:.3f} as detected"
            + (
                f", {extra['share_repaired']:.3f} after the repair"
                if extra.get("share_repaired") is not None
                else ""
            )
            + f" (threshold {extra['threshold']}; pushes span {verdict['k']} dims)"
        )
        if best:
            where = "as it is" if best["kind"] == "as-is" else f"following {best['object']}"
            out.append(
                f"  best explanation: {best['feature']} {where} (share {best['share']:.3f}, "
                f"activity {best['activity']:.3g})" + ("  AMBIGUOUS" if extra["ambiguous"] else "")
            )
        credit = verdict.get("credit")
        if best and credit and credit.get("p_first") is not None:
            (a, b), p = credit["features"], credit["p_first"]
            out.append(
                f"  credit between the features that follow {best['object']}: {a} {p:.2f}, "
                f"{b} {1.0 - p:.2f} (posterior over how this push splits between them)"
            )
        if extra.get("asked"):
            out.append(
                f"  asked the human to choose: {', '.join(extra['asked'])}; "
                f"answer: {extra.get('answer') or 'none (the robot kept its pick)'}"
            )
        if extra.get("taught_is_known"):
            out.append(
                f"  taught: {extra['taught_is_known']}, the same function as a feature the robot "
                "has: the verdict is that feature's, nothing is learned"
            )
        if extra.get("reason"):
            out.append(f"  repair failed: {extra['reason']}")
        pooled, odds = extra.get("pooled", 1), extra.get("margin")
        sure = "decisive" if odds is None else f"log odds {odds:.2f}"
        if extra["decision"] == "deferred":
            out.append(
                f"  not yet sure ({sure} against the next explanation, after {pooled} push(es) "
                "here): the plan is kept for the human to push again"
            )
        elif pooled > 1:
            out.append(
                f"  the verdict rests on {pooled} pushes at this waypoint, averaged ({sure})"
            )
        out.append(
            f"  beta-hat (eq. 7): {extra['beta_detected']:.4g} detected, "
            f"{extra['beta_repaired']:.4g} after the repair"
        )
    if extra.get("realigned"):
        out.append(f"  realigned: {', '.join(extra['realigned'])}")
    if extra.get("learned"):
        out.append(
            f"  learned: {', '.join(extra['learned'])} (taught: {extra.get('taught_feature')},"
            f" final training loss {extra.get('training_loss', float('nan')):.4f})"
        )
    if extra.get("beta_after") is not None:
        out.append(f"  beta-hat after the repair: {extra['beta_after']:.4g}")
    return out
