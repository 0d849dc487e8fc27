"""Algorithm 2 of the paper: diagnose and correct a misaligned representation.

When Algorithm 1's beta-hat says a push is not explained, the robot asks, for
each object that moved since training: if the features had moved with the
object (Delta = o_train - o_now), would one of them explain the push? It
shifts xi_R and xi_H by Delta (inverse kinematics, orientation kept), solves
the shifted optimal correction one feature at a time (Assumption 1), and
reads the confidence beta_Delta of each feature. Features that explain it are
tied to the moved object and realigned (eq. 14); if none does, the feature is
missing and is learned from the human's traces (FERL). Either way u* and
beta-hat are recomputed from the same push before the weights are updated.

Two ways to decide, one module:

* :class:`Diagnoser` (the default of ``corrigible run`` and ``evaluate``): on
  every push, every hypothesis scored by the explained share, which does not
  depend on the push's size (:mod:`corrigible.diagnosis`); repairs checked.
* :class:`Repairer`: the paper's rule as written, after a low beta-hat, with
  beta_Delta on IK-shifted trajectories against the relevance model P(E | beta)
  (:class:`AlignmentPolicy`); ``corrigible demo`` and ``--diagnosis beta``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ._core import RelevanceModel
from .diagnosis import RESIDUAL_FLOOR, centred, objects_read
from .errors import Error, ParameterError


@dataclass
class AlignmentPolicy:
    """How the robot decides.

    threshold: P(E = 1 | beta) at or above which a beta counts as explaining.
    risk: "normal" uses `threshold`; "strict" (safety-critical use) demands
        `strict_threshold` before tying a feature to a moved object.
    max_tied: how many features may be tied to one moved object (None: any).
    relevance: the P(beta | E) model; None uses the learner's.
    """

    threshold: float = 0.5
    risk: str = "normal"
    strict_threshold: float = 0.9
    max_tied: int | None = None
    relevance: RelevanceModel | None = None

    def __post_init__(self):
        if self.risk not in ("normal", "strict"):
            from .errors import ParameterError

            raise ParameterError(f"risk: must be 'normal' or 'strict', got '{self.risk}'")

    def level(self) -> float:
        return self.strict_threshold if self.risk == "strict" else self.threshold

    def explains(self, beta: float, model: RelevanceModel) -> bool:
        return (self.relevance or model).p_relevant(beta) >= self.level()


@dataclass
class FeatureVerdict:
    name: str
    beta_delta: float
    beta_kind: str
    explains: bool
    phi_r_shifted: float
    phi_h_shifted: float
    u_star_norm: float
    u_star_status: str

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Repair:
    decision: str  # "misaligned" | "missing" | "undecided"
    moved_object: str | None
    delta: list | None
    features: list[FeatureVerdict] = field(default_factory=list)
    realigned: list[str] = field(default_factory=list)
    learned: list[str] = field(default_factory=list)
    beta_after: float | None = None
    unreachable: list[int] = field(default_factory=list)
    kind: str | None = None  # "moved" or "new:<object>"
    pairings: list | None = None  # P(o~ = o^i) when the pairing was inferred
    added: list[str] = field(default_factory=list)  # shifted copies for new objects
    #: Why no verdict was reached (the shifted trajectory could not be reached
    #: where the push moved the arm), or None.
    undecided: str | None = None

    def to_json(self) -> dict:
        return {
            "decision": self.decision,
            "diagnosis": {
                "moved_object": self.moved_object,
                "delta": self.delta,
                "features": [f.to_json() for f in self.features],
                "unreachable_waypoints": self.unreachable,
                "kind": self.kind,
                "pairings": self.pairings,
            },
            "realigned": self.realigned,
            "added": self.added,
            "learned": self.learned,
            "beta_after": self.beta_after,
            "undecided": self.undecided,
        }


def moved_objects(feature_set, objects_now: dict, tolerance: float = 1e-6) -> dict:
    """{name: (o_train, o_now)} for the learner's objects that are elsewhere now
    (the learner's FeatureSet keeps objects where training saw them)."""
    out = {}
    for name, o_train in feature_set.objects.items():
        if name not in objects_now:
            continue
        o_now = np.asarray(objects_now[name], dtype=float)
        if np.linalg.norm(o_now - o_train) > tolerance:
            out[name] = (np.asarray(o_train, float), o_now)
    return out


@dataclass
class Teacher:
    """Who answers the robot's request for feature traces (FERL): here the
    simulated human, teaching the true feature that drove its push most."""

    human: object  # a SimulatedHuman
    robot: object  # the Robot
    #: FERL asked for about 10; on missing_feature 10 traces left u* unconverged
    #: or beta-hat at 0.54 after learning, 20 gave 1.25 and 30 gave 2.2 (the true
    #: height feature itself gives 2.8).
    n_traces: int = 20
    n_steps: int = 25
    epochs: int = 100
    hidden: tuple = (64, 64)
    seed: int = 0
    progress: object = None  # callable(epoch, loss) or None
    #: Parts of the task state the new feature reads (None: all).
    inputs: tuple | None = None
    #: The human's traces here start wherever the feature is highest near the
    #: push, not equally high, so FERL's equivalence pairs would teach a falsehood.
    equal_ends: bool = False

    def feature_to_teach(self, xi_r, xi_h) -> str:
        """The true feature whose weighted change the push made largest."""
        fs = self.human.feature_set
        change = np.abs(self.human.theta * (fs.phi(xi_h) - fs.phi(xi_r)))
        return fs.names[int(np.argmax(change))]

    def teach(self, learner, xi_r, xi_h, index: int, name: str):
        """Traces of the feature the push was about, near the push, and a
        network trained on them (FERL). Returns (Feature, info for the record)."""
        from ._core import raw_states, train_feature

        taught = self.feature_to_teach(xi_r, xi_h)
        traces = self.human.feature_traces(
            taught, self.n_traces, self.n_steps, self.robot, xi_r[index]
        )
        objects = learner.feature_set.objects
        states = [raw_states(self.robot, tr, objects) for tr in traces]
        feature, report = train_feature(
            name,
            states,
            hidden=self.hidden,
            epochs=self.epochs,
            seed=self.seed,
            equal_ends=self.equal_ends,
            inputs=None if self.inputs is None else list(self.inputs),
            progress=self.progress,
        )
        return feature, {
            "taught_feature": taught,
            "training_loss": float(report["losses"][-1]),
            "traces": self.n_traces,
        }


@dataclass
class ExactTeacher:
    """A teacher whose "learned" feature is the human's true one, exactly: for
    measuring the diagnosis apart from how well FERL learns (the evaluation's
    default; say so wherever its numbers are reported). Counts as one query."""

    human: object  # a SimulatedHuman
    n_traces: int = 0

    feature_to_teach = Teacher.feature_to_teach

    def teach(self, learner, xi_r, xi_h, index: int, name: str):
        from ._core import Feature

        taught = self.feature_to_teach(xi_r, xi_h)
        hfs = self.human.feature_set
        inner = hfs.features[hfs.names.index(taught)]
        # The human's feature reads the objects where they are now; the robot's
        # feature set keeps training positions, so shift by their difference
        # for the objects the feature reads (none for height or upright).
        fs = learner.feature_set
        delta, extra = np.zeros(3), {}
        if len(inner.objects) > 1 and not any(_reads_every_object(f) for f in fs.features):
            # A feature of several objects (a gap) cannot be shifted as one
            # when they moved apart: it reads each moved one where it is now.
            feature, extra = _reading_where_now(inner, name, fs.objects, hfs.objects)
        else:
            for obj in inner.objects:
                now = np.asarray(hfs.objects[obj], float)
                if obj in fs.objects:
                    delta = np.asarray(fs.objects[obj], float) - now
                elif fs.objects and any(_reads_every_object(f) for f in fs.features):
                    # The robot's learned features read exactly its objects, so
                    # no object may be added: read a proximity to `obj` off one
                    # it has, shifted to where `obj` is (the same function of the
                    # pose).
                    from .persist import feature_from_dict

                    d = inner.to_dict()
                    if d["kind"] != "proximity":
                        raise ParameterError(
                            f"cannot teach '{taught}' beside learned features: it reads "
                            f"'{obj}', which the robot has no position for"
                        )
                    ref = next(iter(fs.objects))
                    inner = feature_from_dict({**d, "object": ref})
                    delta = np.asarray(fs.objects[ref], float) - now
                else:
                    extra[obj] = now  # an object the robot had no feature for
            feature = (
                Feature.shifted(name, inner, delta) if np.any(delta) else _renamed(inner, name)
            )
        info = {"taught_feature": taught, "training_loss": 0.0, "traces": 0}
        return feature, {**info, "objects": extra} if extra else info


def _reading_where_now(inner, name: str, robot_objects: dict, objects_now: dict):
    """`inner` (a feature of several objects, as the human has it) renamed
    `name`, reading each object the robot has elsewhere by the alias a
    realignment uses ("now:<object>", diagnosis.Candidate.alias), and each it
    has none for by its own name; with those positions to add."""
    from .persist import feature_from_dict

    names, extra = {}, {}
    for obj in inner.objects:
        now = np.asarray(objects_now[obj], float)
        if obj not in robot_objects:
            names[obj] = obj
        elif not np.array_equal(robot_objects[obj], now):
            names[obj] = f"now:{obj}"
        else:
            continue
        extra[names[obj]] = now
    d = inner.to_dict()
    d = {**d, "name": name, "objects": [names.get(o, o) for o in d["objects"]]}
    return feature_from_dict(d), extra


#: What an `ask` callback returns when none of the explanations shown is the
#: one the push was about: the robot then takes the feature to be missing and
#: asks the teacher for it.
NONE_OF_THESE = -1


@dataclass
class HumanChoice:
    """A simulated human answering "which of these is it?": shown each candidate
    explanation, it names the one that is the feature its push was about (its
    values over states near the push, the waypoints of xi_R and xi_H and random
    configurations around the pushed ones, those of that feature up to scale
    and offset: a centred cosine within diagnosis.RESIDUAL_FLOOR of 1), and
    answers :data:`NONE_OF_THESE` when none is. Each call is one query."""

    human: object  # a SimulatedHuman
    n_probes: int = 60
    spread: float = 0.15  # rad, the random configurations' spread
    seed: int = 0
    queries: int = 0

    def __call__(self, options, xi_r, xi_h, index):
        from .human import _trajectory

        hfs = self.human.feature_set
        taught = Teacher.feature_to_teach(self, xi_r, xi_h)
        rng = np.random.default_rng([self.seed, self.queries])
        self.queries += 1
        around = np.asarray(xi_r)[index : index + 6]
        picks = around[rng.integers(0, len(around), self.n_probes)]
        probes = np.vstack([xi_r, xi_h, picks + rng.normal(0, self.spread, picks.shape)])
        lo, hi = hfs.robot.joint_limits().T
        probes = _trajectory(np.clip(probes, lo, hi), hfs.robot.dof)
        truth = centred(np.asarray(hfs.waypoint_values(probes))[:, [hfs.names.index(taught)]])
        values = [np.asarray(fs.waypoint_values(probes))[:, 0] for _, fs in options]
        scores = truth[:, 0] @ centred(np.stack(values, axis=1))
        best = int(np.argmax(scores))
        return best if scores[best] >= 1.0 - RESIDUAL_FLOOR else NONE_OF_THESE


class Repairer:
    """Algorithm 2 as the `on_low_confidence` hook of :func:`corrigible.loop.algorithm1`.

    objects_now: where the robot now sees each object ({name: (3,)}); names it
        never saw in training are new inference objects.
    identities_known: False when the robot sees positions but not which object
        is which (the paper's object uncertainty remark).
    teacher: asked for traces when no feature explains the push; None leaves a
        missing feature unrepaired (the update then goes ahead with the low beta).
    """

    def __init__(
        self,
        objects_now: dict,
        policy: AlignmentPolicy | None = None,
        teacher: Teacher | None = None,
        feature_tolerance: float = 1e-3,
        identities_known: bool = True,
    ):
        self.objects_now = {k: np.asarray(v, float) for k, v in objects_now.items()}
        self.policy = policy or AlignmentPolicy()
        self.teacher = teacher
        self.feature_tolerance = feature_tolerance
        self.learned_count = 0
        self.identities_known = identities_known
        # Pairings already repaired, so a later push does not shift them twice.
        self.aligned: dict[str, np.ndarray] = {}

    def __call__(self, learner, detection, context):
        from ._core import realign

        xi_r = context["xi_r"]
        result = Repair(decision="missing", moved_object=None, delta=None)
        fs = learner.feature_set
        window = set(np.flatnonzero(np.asarray(learner.deformation.shape(detection.index))))
        for obj, o_train, o_now, kind, pairings in self._candidates(learner, detection, xi_r):
            delta = o_train - o_now
            verdicts, diag = self._diagnose(learner, fs, detection, xi_r, delta)
            unreachable = sorted(set(diag.unreachable_r) | set(diag.unreachable_h))
            blind = [i for i in unreachable if i in window]
            if blind:
                # beta_Delta compares Phi on xi_R + Delta and xi_H + Delta; where
                # IK could not reach those, it compares other poses, so the test
                # says nothing about this object: no verdict rests on it.
                result.undecided = (
                    f"the trajectory shifted for '{obj}' is unreachable at waypoints "
                    f"{blind}, where the push moved the arm"
                )
                if result.moved_object is None:
                    result.moved_object, result.delta = obj, [float(x) for x in delta]
                    result.features, result.unreachable = verdicts, unreachable
                    result.kind, result.pairings = kind, pairings
                continue
            tied = sorted((v for v in verdicts if v.explains), key=lambda v: -v.beta_delta)
            if self.policy.max_tied is not None:
                tied = tied[: self.policy.max_tied]
            names = [v.name for v in tied]
            if result.moved_object is None or names:
                result.moved_object, result.delta = obj, [float(x) for x in delta]
                result.features = verdicts
                result.unreachable = sorted(set(diag.unreachable_r) | set(diag.unreachable_h))
                result.kind, result.pairings = kind, pairings
            if not names:
                continue
            if kind == "moved":
                fs = realign(fs, names, obj, list(o_now))
                result.realigned += names
            else:
                # A new object that behaves like `obj`: add shifted copies
                # (phi_{M+1}) and keep the originals for the object itself.
                theta = list(learner.theta)
                for n in names:
                    copy = f"{n}@{kind.split(':', 1)[1]}"
                    fs = fs.with_feature(_shifted_copy(fs, n, copy, delta))
                    theta.append(float(learner.theta[fs.names.index(n)]))
                    result.added.append(copy)
                learner.theta = np.asarray(theta)
            self.aligned[f"{obj}->moved" if kind == "moved" else f"*->{kind}"] = o_now
        if result.realigned or result.added:
            result.decision = "misaligned"
            learner.feature_set = fs
        elif result.undecided is not None:
            # Lower confidence instead of deciding: nothing is realigned or
            # learned, and the update keeps Algorithm 1's beta-hat.
            result.decision = "undecided"
            context["extra"].update(result.to_json())
            return None
        elif self.teacher is not None:
            self._learn(learner, detection, context, result)
        context["extra"].update(result.to_json())
        if result.decision == "missing" and not result.learned:
            return None
        repaired = learner.detect(xi_r, detection.u_h, detection.index)
        result.beta_after = repaired.beta
        context["extra"]["beta_after"] = repaired.beta
        return repaired

    def _diagnose(self, learner, fs, detection, xi_r, delta):
        from ._core import diagnose

        diag = diagnose(
            fs,
            xi_r,
            detection.u_h,
            learner.deformation,
            detection.index,
            delta,
            lam=learner.effort,
            k=learner.k,
            feature_tolerance=self.feature_tolerance,
        )
        verdicts = []
        for f in diag.features:
            solved = not f.beta_kind.startswith("unsolved")
            verdicts.append(
                FeatureVerdict(
                    name=f.name,
                    beta_delta=float(f.beta),
                    beta_kind=f.beta_kind,
                    explains=solved and self.policy.explains(f.beta, learner.relevance),
                    phi_r_shifted=float(f.phi_r_shifted),
                    phi_h_shifted=float(f.phi_h_shifted),
                    u_star_norm=float(f.u_star.norm),
                    u_star_status=f.u_star.status,
                )
            )
        return verdicts, diag

    def _candidates(self, learner, detection, xi_r):
        """(training object, o_train, o_now, kind, pairings) to diagnose.

        kind is "moved" (a known object elsewhere now) or "new:<name>" (an
        object never seen in training, tried against every training object).
        With unknown identities every observed position that matches no
        training position is paired with every training object, and the pairing
        P(o~ = o^i), from the betas, picks which one it is.
        """
        trained = {n: np.asarray(p, float) for n, p in learner.feature_set.objects.items()}
        done = lambda key, pos: key in self.aligned and np.allclose(self.aligned[key], pos)  # noqa: E731
        if self.identities_known:
            out = []
            for name, (o_train, o_now) in moved_objects(
                learner.feature_set, self.objects_now
            ).items():
                if not done(f"{name}->moved", o_now):
                    out.append((name, o_train, o_now, "moved", None))
            for new, pos in self.objects_now.items():
                if new in trained or done(f"*->new:{new}", pos):
                    continue
                best = self._pair(learner, detection, xi_r, pos, trained)
                if best is not None:
                    name, pairings = best
                    out.append((name, trained[name], pos, f"new:{new}", pairings))
            return out
        seen = [
            p
            for p in self.objects_now.values()
            if not any(np.allclose(p, t, atol=1e-6) for t in trained.values())
        ]
        out = []
        for pos in seen:
            best = self._pair(learner, detection, xi_r, pos, trained)
            if best is None:
                continue
            name, pairings = best
            # Is the paired training object still where it was? Then this is a new one.
            still_there = any(
                np.allclose(trained[name], p, atol=1e-6) for p in self.objects_now.values()
            )
            kind = f"new:unnamed@{np.round(pos, 3).tolist()}" if still_there else "moved"
            out.append((name, trained[name], pos, kind, pairings))
        return out

    def _pair(self, learner, detection, xi_r, pos, trained):
        """The training object an observed position most likely is, with
        P(o~ = o^i) proportional to the best P(E=1 | beta_Delta) of any feature."""
        if not trained:
            return None
        model = self.policy.relevance or learner.relevance
        scores = {}
        for name, o_train in trained.items():
            verdicts, _ = self._diagnose(
                learner, learner.feature_set, detection, xi_r, o_train - pos
            )
            scores[name] = max((model.p_relevant(v.beta_delta) for v in verdicts), default=0.0)
        total = sum(scores.values())
        probs = {n: (v / total if total > 0 else 1.0 / len(scores)) for n, v in scores.items()}
        best = max(probs, key=probs.get)
        pairings = [{"object": n, "p": float(p)} for n, p in sorted(probs.items())]
        return best, pairings

    def _learn(self, learner, detection, context, result: Repair) -> None:
        xi_r = context["xi_r"]
        xi_h = learner.deformation.apply(xi_r, detection.u_h, detection.index)
        try:
            feature, info = self.teacher.teach(
                learner, xi_r, xi_h, detection.index, f"learned_{self.learned_count + 1}"
            )
        except Error as e:  # the teacher could not teach: nothing is learned
            context["extra"]["reason"] = f"the teacher could not teach: {e}"
            return
        self.learned_count += 1
        learner.feature_set = with_feature(learner.feature_set, feature, info.pop("objects", {}))
        # The new weight starts at 0; the stored corrections are replayed.
        learner.theta = np.append(learner.theta, 0.0)
        for past_xi, past_u, past_index in context.get("history", []):
            d = learner.detect(past_xi, past_u, past_index)
            learner.theta, _ = learner.update(d)
        result.learned.append(feature.name)
        context["extra"].update(info)


def _scatter(pushes: list, basis) -> float:
    """The pushes' scatter about their mean, in the push basis, over n times
    the mean's squared length (diagnosis.margin's W / (n ||y_mean||^2)); 0 for
    one push."""
    if len(pushes) < 2:
        return 0.0
    y = np.asarray(pushes) @ np.asarray(basis)
    mean = y.mean(axis=0)
    size = len(pushes) * float(mean @ mean)
    return float(np.sum((y - mean) ** 2)) / size if size > 0.0 else math.inf


def _hypothesis_of(v, meta):
    """The verdict's hypothesis for the robot's feature `meta` = (name, kind,
    Candidate or None), as :func:`corrigible.diagnosis.known_as` names it: for
    a joint verdict the one scored with the others (its features as they are
    form one hypothesis, named after this feature here); None if the push
    does not touch that feature."""
    name, kind, c = meta
    joint = v.hypotheses[len(v.single) :] if v.joint else []
    for h in [*joint, *(v.single if v.joint else v.hypotheses)]:
        if h.kind != kind:
            continue
        if kind == "as-is":
            if h.feature == name or any(h is j for j in joint):
                return replace(h, feature=name)
        elif h.feature == name and h.object == c.object and h.source == c.source:
            return h
    return None


def _reads_every_object(feature) -> bool:
    """A learned feature (possibly shifted) reads the whole task state."""
    return objects_read(feature) is None


def _reads_object(feature, name: str) -> bool:
    """An analytic feature (proximity, between; possibly shifted) that reads
    object `name`."""
    read = objects_read(feature)
    return read is not None and name in read


def with_feature(fs, feature, objects: dict | None = None):
    """`fs` with `feature` appended and, if given, objects it did not have."""
    if not objects:
        return fs.with_feature(feature)
    from ._core import FeatureSet

    all_objects = {**fs.objects, **{k: np.asarray(v, float) for k, v in objects.items()}}
    return FeatureSet(fs.robot, [*fs.features, feature], all_objects)


def _renamed(feature, name: str):
    """`feature` under another name (a zero shift changes nothing else)."""
    from ._core import Feature

    return Feature.shifted(name, feature, np.zeros(3))


def _shifted_copy(fs, name: str, copy: str, delta):
    """Feature `name` of `fs` shifted by `delta`, as a new feature `copy`."""
    from ._core import Feature

    for f in fs.features:
        if f.name == name:
            return Feature.shifted(copy, f, np.asarray(delta, float))
    raise KeyError(name)


# ---------------------------------------------------------------- the scale-free diagnosis


@dataclass
class Outcome:
    """What the diagnosis made of one push, for the loop to apply and record.

    decision: "aligned", "misaligned" (`realigned` or `added` say what was
    repaired), "missing" (no feature explains the push; `learned` names the
    feature learned for it, empty when nobody could teach), "repair_failed"
    (a repair was tried and does not explain the push; the representation is
    left as it was, `reason` says why) or "deferred" (the verdict is not yet
    sure enough: the robot keeps its plan, learns nothing and waits for the
    human to push again; `verdict` is its best guess so far).
    gamma: the confidence the weight update uses (P(E = 1 | share) of the
    explanation after the repair; 0 when nothing explains the push).
    """

    decision: str
    verdict: object  # corrigible.diagnosis.Verdict, before any repair
    feature_set: object
    theta: np.ndarray
    gamma: float
    share_repaired: float | None = None
    realigned: list[str] = field(default_factory=list)
    added: list[str] = field(default_factory=list)
    learned: list[str] = field(default_factory=list)
    reason: str | None = None
    info: dict = field(default_factory=dict)
    #: The pushes the verdict rests on (this one and the repeats pooled with
    #: it, Diagnoser's `max_pooled`), for the loop to learn from once it acts;
    #: empty: this push alone.
    pooled: list = field(default_factory=list)

    def to_json(self) -> dict:
        if self.verdict is None:  # a hook that does not diagnose (the plain update)
            return {"decision": self.decision, "gamma": self.gamma}
        return {
            "decision": self.decision,
            "ambiguous": self.verdict.ambiguous,
            "share_detected": self.verdict.share,
            "share_repaired": self.share_repaired,
            "gamma": self.gamma,
            "realigned": self.realigned,
            "added": self.added,
            "learned": self.learned,
            "reason": self.reason,
            "verdict": self.verdict.to_json(),
            **self.info,
        }


#: Diagnoser's default bound on the pushes pooled before it acts (max_pooled).
MAX_POOLED = 5


class Diagnoser:
    """Algorithm 2 decided by the explained share (corrigible.diagnosis), run
    on every push: while an object is elsewhere than in training, or a new one
    is present, and its features are not yet realigned, every hypothesis is
    scored, not only after a low-confidence push.

    objects_now: where the robot sees each object now; names it never saw in
        training are new inference objects.
    model: the ShareModel (threshold, activity floor, ambiguity ratio).
    push: "force" (the human pushes the end effector: explanations are sought
        in the span of J_v^T) or "torque" (any joint torque).
    teacher: asked for a feature when none explains the push (Teacher: FERL
        from traces; ExactTeacher: the true feature); None leaves it missing.
        A taught feature that is one the robot has, as it is or following an
        object (the same function: :func:`corrigible.diagnosis.known_as`),
        makes the verdict that feature's and adds nothing (info
        "taught_is_known" names what was taught).
    identities_known: False when the robot sees positions but not which object
        is which (the paper's object-uncertainty remark): every unexplained
        position is paired with every training object no longer at its place
        (moved), and, when more objects appeared than left, with every other
        one too (a copy).
    appearance: {object name: anything comparable, e.g. (shape, size)}: a new
        object is paired only with training objects that look the same (the
        paper's behaviour-invariant copies), when any does; None: with all.
    templates: let missing features of known kinds (the proximity to each
        object seen, the height) compete with the robot's own
        (corrigible.diagnosis.templates).
    ask: who chooses when the verdict is ambiguous, or still under
        :data:`corrigible.diagnosis.CONFIDENCE` when the robot may pool no
        more pushes (the paper's future work: query the human). Shown are the
        near-tied explanations, and when unsure also the most likely
        different one (:func:`corrigible.diagnosis.margin_and_rival`; a
        missing feature of a known kind as its template); an unsure
        "missing" verdict asks for the feature (the teacher) instead. Called as
        ask(options, xi_r, xi_h, index) with options a list of (Hypothesis,
        FeatureSet holding that explanation's feature alone); returns the index
        of the chosen one, None to keep the robot's pick, or
        :data:`NONE_OF_THESE` (the feature is missing: the teacher is asked).
        :class:`HumanChoice` answers for a simulated human. None: never ask.
        An ambiguous verdict asks at once instead of pooling repeats.
    max_pooled: how many pushes at one waypoint of one plan the robot may pool
        before it acts. While the verdict on their mean is not
        :data:`corrigible.diagnosis.CONFIDENCE` sure (diagnosis.margin), the
        push is "deferred": the robot keeps its plan and waits for the human
        to push again, and the repeats, averaged, cancel a noisy human's noise.
        Pushes that agree to rounding (a precise human) settle it at once. 1:
        act on every push alone. A bound on how often the human is made to
        repeat, not a fitted constant.
    """

    def __init__(
        self,
        objects_now: dict,
        model=None,
        push: str = "force",
        teacher=None,
        identities_known: bool = True,
        appearance: dict | None = None,
        templates: bool = True,
        ask=None,
        max_pooled: int = MAX_POOLED,
    ):
        from .diagnosis import ShareModel
        from .explain import PUSH_KINDS

        if push not in PUSH_KINDS:
            raise ParameterError(f"push: must be one of {PUSH_KINDS}, got {push!r}")
        self.objects_now = {k: np.asarray(v, float) for k, v in objects_now.items()}
        self.model = model or ShareModel()
        self.push = push
        self.teacher = teacher
        self.identities_known = identities_known
        self.appearance = dict(appearance or {})
        self.templates = templates
        if isinstance(max_pooled, bool) or not isinstance(max_pooled, int) or max_pooled < 1:
            raise ParameterError(f"max_pooled: must be an integer >= 1, got {max_pooled!r}")
        self.ask = ask
        self.max_pooled = max_pooled
        # Deferred pushes waiting for a repeat: (xi_r, index, [u, ...]).
        self.pending: tuple | None = None
        self.learned_count = 0
        # Objects whose features are already realigned (or copied), by position.
        self.done: dict[str, np.ndarray] = {}

    def candidates(self, feature_set) -> list:
        """The objects the robot's features might follow now (diagnosis.Candidate)."""
        from .diagnosis import Candidate

        trained = {n: np.asarray(p, float) for n, p in feature_set.objects.items()}

        def done(obj, pos):
            return obj in self.done and np.allclose(self.done[obj], pos)

        out = []
        if self.identities_known:
            for name, (o_train, o_now) in moved_objects(feature_set, self.objects_now).items():
                if not done(name, o_now):
                    out.append(Candidate(name, "moved", name, o_train - o_now, o_now))
            for name, pos in self.objects_now.items():
                if name in trained or done(name, pos):
                    continue
                for src in self._lookalikes(name, trained):
                    out.append(Candidate(name, "new", src, trained[src] - pos, pos))
            return out

        def seen_at(p, places):
            return any(np.allclose(p, q, atol=1e-6) for q in places)

        now = list(self.objects_now.values())
        appeared = [p for p in now if not seen_at(p, trained.values())]
        vacated = [s for s, o in trained.items() if not seen_at(o, now)]
        # Objects do not vanish: while every object seen at a new place can be
        # one that left its training place, none is a copy of one still there.
        copies = len(appeared) > len(vacated)
        for pos in appeared:
            key = f"unnamed@{np.round(pos, 3).tolist()}"
            if done(key, pos):
                continue
            for src, o_train in trained.items():
                if src in vacated:
                    out.append(Candidate(key, "moved", src, o_train - pos, pos))
                elif copies:
                    out.append(Candidate(key, "new", src, o_train - pos, pos))
        return out

    def _asked(self, learner, xi_r, u_h, index, shown: list, cands, out):
        """The explanation the human chose among those shown (a missing
        feature of a known kind shown as its template)."""
        from ._core import FeatureSet
        from .diagnosis import follow

        fs = learner.feature_set
        options = []
        for h in shown:
            if h.kind == "missing":
                if h.template is None:
                    continue  # nothing to show
                options.append((h, FeatureSet(fs.robot, [h.template[0]], h.template[1])))
                continue
            inner = fs.features[fs.names.index(h.feature)]
            objects = dict(fs.objects)
            if h.kind == "as-is":
                f = inner
            else:
                c = next(c for c in cands if c.object == h.object and c.source == h.source)
                f, reads_now = follow(inner, h.feature, c.source, c.alias, c.delta)
                if reads_now:
                    objects[c.alias] = np.asarray(c.position, float)
            options.append((h, FeatureSet(fs.robot, [f], objects)))
        if len(options) < 2:
            return shown[0]  # nothing to choose between
        xi_h = learner.deformation.apply(xi_r, u_h, index)
        pick = self.ask(options, xi_r, xi_h, index)
        out.info["asked"] = [h.key for h, _ in options]
        if pick is None:
            return shown[0]
        ok = isinstance(pick, (int, np.integer)) and not isinstance(pick, bool)
        if not ok or not (pick == NONE_OF_THESE or 0 <= pick < len(options)):
            raise ParameterError(
                f"ask: returned {pick!r}; expected the index of one of the {len(options)} "
                "options, None (keep the robot's pick) or NONE_OF_THESE"
            )
        if pick == NONE_OF_THESE:
            out.info["answer"] = "none of these"
            return None
        out.info["answer"] = options[int(pick)][0].key
        return options[int(pick)][0]

    def _lookalikes(self, name: str, trained: dict) -> list:
        look = self.appearance.get(name)
        same = [s for s in trained if look is not None and self.appearance.get(s) == look]
        return same or list(trained)

    def __call__(self, learner, xi_r, u_h, index: int, history=()) -> Outcome:
        from ._core import Feature, FeatureSet
        from .diagnosis import (
            RESIDUAL_FLOOR,
            SURE_LOG_ODDS,
            follow,
            judge,
            known_as,
            margin_and_rival,
            outcome_of,
        )
        from .errors import Error
        from .explain import explained_shares, push_basis

        fs0, theta0 = learner.feature_set, np.asarray(learner.theta, float).copy()
        basis = push_basis(fs0.robot, xi_r[index], self.push)
        cands = self.candidates(fs0)
        pooled = self._pool(xi_r, np.asarray(u_h, float), index)
        u_h = np.mean(pooled, axis=0)
        n, scatter = len(pooled), _scatter(pooled, basis)
        v = judge(
            fs0,
            xi_r,
            u_h,
            learner.deformation,
            index,
            cands,
            self.model,
            basis,
            objects_now=self.objects_now if self.templates else None,
            theta=theta0,
            pooled=(n, scatter),
        )
        info = {"threshold": self.model.threshold, "pooled": n}
        m, rival = margin_and_rival(v, self.model, n, scatter)
        info["margin"] = m if math.isfinite(m) else None
        out = Outcome(v.decision, v, fs0, theta0, 0.0, info=info, pooled=pooled)
        settled = m >= SURE_LOG_ODDS or (n > 1 and scatter < RESIDUAL_FLOOR)
        if not settled and n < self.max_pooled and not (v.ambiguous and self.ask is not None):
            out.decision, out.pooled = "deferred", []
            self.pending = (np.asarray(xi_r, float).copy(), int(index), pooled)
            return out
        self.pending = None
        best = v.best
        if self.ask is not None and (v.ambiguous or not settled):
            # Near-tied, or still unsure when the pushes ran out: the human
            # chooses, shown the near-tied explanations and the most likely
            # different one. Not for a missing feature: teaching it is the
            # question (dev: asking there turned 9 right "missing" verdicts
            # into another object's proximity as it is, and fixed 2; showing
            # every template within the tie as well: 4 broken, 2 fixed).
            shown = list(v.near) or ([v.best] if v.best is not None else [])
            if not settled and rival is not None and rival.key not in {h.key for h in shown}:
                shown.append(rival)
            if len(shown) > 1:
                best = self._asked(learner, xi_r, u_h, index, shown, cands, out)
                out.decision = "missing" if best is None else outcome_of(best)[0]
        taught = None
        if out.decision == "missing" and self.teacher is not None:
            xi_h = learner.deformation.apply(xi_r, u_h, index)
            name = f"learned_{self.learned_count + 1}"
            try:
                feature, taught_info = self.teacher.teach(learner, xi_r, xi_h, index, name)
            except Error as e:  # the teacher could not teach: say so, change nothing
                out.decision, out.reason = "repair_failed", f"the teacher could not teach: {e}"
                return out
            extra = taught_info.pop("objects", {})
            # A feature the robot has (as it is, or following an object),
            # taught again, says the push was about that one: no new feature.
            meta = known_as(fs0, cands, feature, extra, np.vstack([xi_r, xi_h]))
            h = None if meta is None else _hypothesis_of(v, meta)
            if h is None:
                taught = (name, feature, taught_info, extra)
            else:
                best, out.decision = h, outcome_of(h)[0]
                out.verdict = v = replace(
                    v, decision=out.decision, best=h, suggested=None, ambiguous=False, near=[]
                )
                out.info["taught_is_known"] = taught_info.get("taught_feature", name)
        if out.decision == "aligned":
            out.gamma = self.model.gamma(best.score)
            return out
        fs, theta = fs0, theta0.copy()
        if out.decision == "misaligned":
            cand = next(c for c in cands if c.object == best.object and c.source == best.source)
            inner = fs.features[fs.names.index(best.feature)]
            if best.kind == "moved":
                # Realigned in place (eq. 14): same name, same weight.
                name = best.feature
                new, reads_now = follow(inner, name, cand.source, cand.alias, cand.delta)
                feats = [new if f.name == name else f for f in fs.features]
                out.realigned.append(name)
                reading_now = {name: inner} if reads_now else {}
                # The object moved: every other feature that reads it by name is
                # as stale as the one the push was about, so it follows too (the
                # push tells which feature it is about, perception that they moved).
                for j, f in enumerate(feats):
                    if f.name != name and _reads_object(f, cand.source):
                        feats[j], now_too = follow(f, f.name, cand.source, cand.alias, cand.delta)
                        if now_too:
                            reading_now[f.name] = f
                        out.realigned.append(f.name)
            else:
                # A behaviour-invariant copy for the new object (phi_{M+1}).
                name = f"{best.feature}@{best.object}"
                new, reads_now = follow(inner, name, cand.source, cand.alias, cand.delta)
                feats = [*fs.features, new]
                theta = np.append(theta, theta[fs0.names.index(best.feature)])
                out.added.append(name)
                reading_now = {name: inner} if reads_now else {}
            objects = dict(fs.objects)
            if reading_now:
                if any(_reads_every_object(f) for f in fs.features):
                    # A learned feature reads every object: adding one would
                    # change its input. Fall back to the black-box shift.
                    feats = [
                        Feature.shifted(f.name, reading_now[f.name], cand.delta)
                        if f.name in reading_now
                        else f
                        for f in feats
                    ]
                else:
                    objects[cand.alias] = np.asarray(cand.position, float)
            fs = FeatureSet(fs.robot, feats, objects)
            mark = (best.object, cand.position)
        elif taught is not None:
            name, feature, taught_info, extra = taught
            fs = with_feature(fs, feature, extra)
            theta = np.append(theta, 0.0)
            out.learned.append(name)
            out.info.update(taught_info)
            mark = None
        else:
            return out  # missing, and nobody to ask: nothing is learned
        # Check the repair: the repaired feature must explain this very push, by
        # the measure the verdict used (alone, or with the other touched
        # features as they are when the verdict was a joint one).
        pushed = explained_shares(fs, xi_r, u_h, learner.deformation, index, basis)
        # A realignment is one claim about the object, made by every feature it
        # moved: it explains the push when one of them does (the push is
        # credited to one by the human's weighted change, which need not be
        # the one explaining most alone).
        after = max(
            (pushed.by_name()[n] for n in out.realigned or [name]),
            key=lambda f: (self.model.explains(f), f.share),
        )
        if v.joint and pushed.gradients is not None and self.model.touched(after):
            from .explain import joint_share

            rows = [
                g
                for f, g in zip(pushed.features, pushed.gradients)
                if f.name == after.name or self.model.touched(f)
            ]
            if len(rows) <= 12:  # joint_share's bound (the verdict's too)
                after = replace(after, share=joint_share(np.array(rows), pushed.y)[0])
        out.share_repaired = after.share
        if not self.model.explains(after):
            out.decision = "repair_failed"
            out.reason = (
                f"after the repair, '{after.name}' explains a share {after.share:.3f} of the push "
                f"{'with the others ' if v.joint else ''}(relative activity "
                f"{after.relative_activity:.3g}); the threshold is {self.model.threshold}"
            )
            out.realigned, out.added, out.learned = [], [], []
            return out
        if out.learned:
            self.learned_count += 1
            theta[-1] = self._replay(learner, fs, theta[-1], history)
        elif mark is not None:
            self.done[mark[0]] = mark[1]
        out.feature_set, out.theta = fs, theta
        out.gamma = self.model.gamma(after)
        return out

    def _pool(self, xi_r, u_h, index: int) -> list:
        """This push and the deferred ones it repeats: pushes at the same
        waypoint of the same plan (the robot kept it while it waited)."""
        if self.pending is not None:
            xi, at, us = self.pending
            if at == index and xi.shape == np.shape(xi_r) and np.allclose(xi, xi_r, atol=1e-9):
                return [*us, u_h]
        return [u_h]

    def _replay(self, learner, fs, weight: float, history) -> float:
        """The new feature's weight after the stored pushes, each counted once
        and for the new feature alone (the other weights already saw them)."""
        from .explain import explained_shares, push_basis

        i = len(fs) - 1
        for xi, u, index in history:
            xi_h = learner.deformation.apply(xi, u, index)
            basis = push_basis(fs.robot, xi[index], self.push)
            s = explained_shares(fs, xi, u, learner.deformation, index, basis).features[i]
            change = float(fs.phi(xi_h)[i] - fs.phi(xi)[i])
            weight = min(
                max(weight - learner.alpha * self.model.gamma(s) * change, 0.0), learner.theta_max
            )
        return weight
