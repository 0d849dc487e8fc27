"""Scenarios: a TOML file describing one experiment of the paper's kind.

A scenario names the arm and its task (start and goal), the objects with where
they stood while the robot learned (``train``) and where they stand now
(``test``), the human's true features and weights, and which of those features
the robot has. Every field is checked; an unknown field, a missing object, an
unknown feature kind or an unreachable pose is a :class:`ScenarioError` that
names it. See ``corrigible scenarios`` for the bundled ones and
``docs/scenarios.md`` in the repository for every field.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ._core import Feature, feature_kinds
from .errors import Error, ScenarioError
from .human import MAX_DEMONSTRATIONS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python < 3.11 only
    import tomli as tomllib

#: The kinds a scenario may describe, with their fields: the core's table
#: (rust/features/spec.rs), which also reads and checks them.
FEATURE_KINDS = {k["name"]: k for k in feature_kinds() if k["authored"]}
SHAPES = ("box", "cylinder", "sphere")
ORIENTATIONS = {
    # The gripper pointing straight down at the table (Panda's grasp frame).
    "down": np.diag([1.0, -1.0, -1.0]),
}


#: Most corrections one run may ask for (`[human] corrections`, and the CLI's
#: counts of corrections): each is kept in the run's record (a few KB).
MAX_CORRECTIONS = 10_000
#: Waypoints of a scenario's plans. The core takes up to 10,000, but a run
#: plans, replans and simulates every waypoint many times over, so scenarios
#: stop at 1,000 (the bundled ones use 20).
MAX_WAYPOINTS = 1_000

#: Scenario files larger than this are refused unread.
MAX_FILE_BYTES = 1024 * 1024


#: The parts of the task state a learned feature can read (`[learner] inputs`,
#: corrigible.train_feature(inputs=...)).
STATE_PARTS = ("position", "rotation", "objects")


@dataclass
class ObjectSpec:
    name: str
    shape: str
    train: np.ndarray | None  # None: new at test time
    test: np.ndarray
    size: np.ndarray

    @property
    def moved(self) -> bool:
        return self.train is not None and bool(np.linalg.norm(self.train - self.test) > 1e-9)

    @property
    def new(self) -> bool:
        """Present now but never seen in training."""
        return self.train is None


@dataclass
class FeatureSpec:
    name: str
    kind: str
    objects: list[str]
    params: dict[str, Any]  # the kind's other fields, defaults filled in
    feature: Feature = field(repr=False)

    @classmethod
    def of(cls, feature: Feature) -> FeatureSpec:
        d = feature.to_dict()
        fields = FEATURE_KINDS[d["kind"]]["fields"]
        params = {f["name"]: d[f["name"]] for f in fields if not f["objects"]}
        return cls(feature.name, feature.kind, list(feature.objects), params, feature)


@dataclass
class Scenario:
    name: str
    description: str
    seed: int
    urdf: str
    ee_link: str
    start: np.ndarray | None  # EE positions (IK) ...
    goal: np.ndarray | None
    start_q: np.ndarray | None  # ... or joint configurations
    goal_q: np.ndarray | None
    orientation: str | None
    waypoints: int
    mu: float
    window: int | None
    objects: list[ObjectSpec]
    features: list[FeatureSpec]
    learner_features: list[str]
    learner_model: str
    learner_theta: dict[str, float]
    learner_alpha: float
    learner_effort: float | None
    human_theta: dict[str, float]
    human_effort: float
    human_rationality: float | None
    human_push: str
    corrections: int
    one_feature_at_a_time: bool
    smoothness: float
    #: Plan clear of the table and the objects ([planner] collisions, margin, joint_margin).
    collisions: bool = True
    margin: float = 0.02
    joint_margin: float = 0.05
    learner_identities: str = "known"
    learner_initial: str = "given"  # "irl": theta from offline IRL on demonstrations
    learner_demonstrations: int = 5
    #: The parts of the task state learned features read (training and repair).
    learner_inputs: list = field(default_factory=lambda: list(STATE_PARTS))
    policy: dict = field(default_factory=dict)
    source: str = "<string>"
    raw: dict = field(default_factory=dict, repr=False)

    def object(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise ScenarioError(f"{self.source}: no object named '{name}'")

    def positions(self, layout: str) -> dict[str, list[float]]:
        """Object positions in the 'train' or the 'test' layout (objects new at
        test time are absent from 'train')."""
        return {
            o.name: list(map(float, getattr(o, layout)))
            for o in self.objects
            if getattr(o, layout) is not None
        }

    def feature(self, name: str) -> FeatureSpec:
        for f in self.features:
            if f.name == name:
                return f
        raise ScenarioError(f"{self.source}: no feature named '{name}'")


# ---------------------------------------------------------------- parsing


class _Table:
    """A TOML table being read: every key read is ticked off, and whatever is
    left over at the end is an unknown field."""

    def __init__(self, data: Any, where: str, source: str):
        if not isinstance(data, dict):
            raise ScenarioError(f"{source}: [{where}] must be a table, got {type(data).__name__}")
        self.data, self.where, self.source, self.seen = data, where, source, set()

    def _fail(self, key: str, problem: str) -> ScenarioError:
        at = f"{self.where}.{key}" if self.where else key
        return ScenarioError(f"{self.source}: {at}: {problem}")

    def get(self, key: str, kind: type | tuple, default: Any = ..., check=None) -> Any:
        self.seen.add(key)
        if key not in self.data:
            if default is ...:
                raise self._fail(key, "is required")
            return default
        v = self.data[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, kinds) or (isinstance(v, bool) and bool not in kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise self._fail(key, f"must be {names}, got {v!r}")
        if check is not None:
            problem = check(v)
            if problem:
                raise self._fail(key, problem)
        return v

    def vector(self, key: str, n: int, default: Any = ...) -> np.ndarray | None:
        if key not in self.data and default is not ...:
            self.seen.add(key)
            return default
        v = self.get(key, list)
        if len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
        ):
            raise self._fail(key, f"must be a list of {n} numbers, got {v!r}")
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise self._fail(key, "must be finite")
        return a

    def numbers(self, key: str, default: Any = ...) -> np.ndarray | None:
        """A list of finite numbers of any length (a joint configuration)."""
        if key not in self.data and default is not ...:
            self.seen.add(key)
            return default
        v = self.get(key, list)
        if not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise self._fail(key, f"must be a non-empty list of numbers, got {v!r}")
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise self._fail(key, "must be finite")
        return a

    def weights(self, key: str) -> dict[str, float]:
        """A table {feature name: finite number}."""
        v = self.get(key, dict, {})
        for n, w in v.items():
            if not isinstance(w, (int, float)) or isinstance(w, bool) or not np.isfinite(w):
                raise self._fail(f"{key}.{n}", f"must be a finite number, got {w!r}")
        return {n: float(w) for n, w in v.items()}

    def table(self, key: str, default: Any = ...) -> _Table:
        self.seen.add(key)
        if key not in self.data:
            if default is ...:
                raise self._fail(key, "is required")
            return _Table({}, self._sub(key), self.source)
        return _Table(self.data[key], self._sub(key), self.source)

    def tables(self, key: str) -> list[_Table]:
        self.seen.add(key)
        items = self.data.get(key, [])
        if not isinstance(items, list):
            raise self._fail(key, "must be an array of tables ([[...]])")
        return [_Table(t, f"{self._sub(key)}[{i}]", self.source) for i, t in enumerate(items)]

    def _sub(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            where = f"[{self.where}]" if self.where else "the top level"
            known = ", ".join(sorted(self.seen))
            raise ScenarioError(
                f"{self.source}: unknown field '{unknown[0]}' in {where} (known fields: {known})"
            )


def _one_of(*choices: str):
    """A check that the value is one of `choices`."""
    listed = " or ".join(f"'{c}'" for c in choices)
    return lambda v: None if v in choices else f"must be {listed}, got '{v}'"


def _positive(v: float) -> str | None:
    return None if v > 0 else f"must be positive, got {v}"


def _non_negative(v: float) -> str | None:
    return None if 0 <= v < float("inf") else f"must be >= 0 and finite, got {v}"


def parse(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML. Raises ScenarioError naming the problem."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: not valid TOML: {e}") from None
    except RecursionError:
        raise ScenarioError(
            f"{source}: not valid TOML: arrays or tables nested too deeply"
        ) from None
    top = _Table(data, "", source)
    name = top.get("name", str)
    description = top.get("description", str, "")
    seed = top.get(
        "seed",
        int,
        0,
        check=lambda v: None if v >= 0 else f"must be a non-negative integer, got {v}",
    )

    robot = top.table("robot")
    urdf = robot.get("urdf", str, "franka_panda/panda.urdf")
    ee_link = robot.get("ee_link", str, "panda_grasptarget")
    start, start_q = robot.vector("start", 3, None), robot.numbers("start_q", None)
    goal, goal_q = robot.vector("goal", 3, None), robot.numbers("goal_q", None)
    for a, b, what in ((start, start_q, "start"), (goal, goal_q, "goal")):
        if (a is None) == (b is None):
            raise ScenarioError(
                f"{source}: robot: give exactly one of '{what}' (EE position) "
                f"or '{what}_q' (joint configuration)"
            )
    orientation = robot.get(
        "orientation",
        str,
        "down",
        check=lambda v: (
            None
            if v in ORIENTATIONS or v == "free"
            else f"must be one of {sorted(ORIENTATIONS)} or 'free', got '{v}'"
        ),
    )
    waypoints = robot.get(
        "waypoints",
        int,
        20,
        check=lambda v: (
            None if 8 <= v <= MAX_WAYPOINTS else f"must be between 8 and {MAX_WAYPOINTS}, got {v}"
        ),
    )
    robot.done()

    deform = top.table("deformation", default={})
    mu = deform.get("mu", float, 0.05, check=_positive)
    window = deform.get(
        "window",
        int,
        5,
        check=lambda v: (
            None
            if 1 <= v <= waypoints - 2
            else f"must be between 1 and waypoints - 2 = {waypoints - 2}, got {v}"
        ),
    )
    if (
        deform.get(
            "form",
            str,
            "windowed",
            check=_one_of("windowed", "whole"),
        )
        == "whole"
    ):
        window = None
    deform.done()

    objects = []
    for t in top.tables("objects"):
        oname = t.get("name", str)
        shape = t.get(
            "shape",
            str,
            "box",
            check=lambda v: (
                None if v in SHAPES else f"unknown shape '{v}' (known: {', '.join(SHAPES)})"
            ),
        )
        train = t.vector("train", 3, None)
        test = t.vector("test", 3, None)
        if train is None and test is None:
            raise ScenarioError(
                f"{source}: object '{oname}' needs 'train', 'test' or both "
                "(an object with only 'test' is new: never seen in training)"
            )
        size = t.vector("size", 3, None)
        if size is None:
            size = np.array([0.15, 0.10, 0.02]) if shape == "box" else np.array([0.04, 0.15, 0.0])
        t.done()
        if any(o.name == oname for o in objects):
            raise ScenarioError(f"{source}: object '{oname}' is listed twice")
        objects.append(
            ObjectSpec(oname, shape, train, train.copy() if test is None else test, size)
        )
    object_names = [o.name for o in objects]

    features = []
    for t in top.tables("features"):
        try:  # the core reads the kind's fields (defaults, types, ranges)
            spec = FeatureSpec.of(Feature.from_dict(t.data, t.where, authored=True))
        except Error as e:
            raise ScenarioError(f"{source}: {e}") from None
        for o in spec.objects:
            if o not in object_names:
                raise ScenarioError(
                    f"{source}: feature '{spec.name}' refers to object '{o}', which is "
                    f"not among the objects ({', '.join(object_names) or 'none'})"
                )
        if any(f.name == spec.name for f in features):
            raise ScenarioError(f"{source}: feature '{spec.name}' is listed twice")
        features.append(spec)
    feature_names = [f.name for f in features]

    def names_known(what: str, names: list, pool: list, where: str = "[[features]]") -> list:
        for n in names:
            if n not in pool:
                raise ScenarioError(
                    f"{source}: {what} names feature '{n}', which is not among "
                    f"{where} ({', '.join(map(str, pool)) or 'none'})"
                )
        return names

    learner = top.table("learner", default={})
    learner_features = names_known(
        "learner.features", learner.get("features", list, feature_names), feature_names
    )
    model = learner.get(
        "model",
        str,
        "frozen",
        check=_one_of("frozen", "learned"),
    )
    identities = learner.get(
        "identities",
        str,
        "known",
        check=_one_of("known", "unknown"),
    )
    new_objects = {o.name for o in objects if o.new}
    for n in learner_features:
        used = new_objects.intersection(next(f for f in features if f.name == n).objects)
        if used:
            raise ScenarioError(
                f"{source}: learner.features: '{n}' refers to object '{sorted(used)[0]}', which "
                "was not there in training (it has no 'train' position)"
            )
    twice = sorted({n for n in learner_features if learner_features.count(n) > 1})
    if twice:
        raise ScenarioError(f"{source}: learner.features lists feature '{twice[0]}' twice")
    initial = learner.get(
        "initial",
        str,
        "given",
        check=_one_of("given", "irl"),
    )
    demonstrations = learner.get(
        "demonstrations",
        int,
        5,
        check=lambda v: (
            None
            if 1 <= v <= MAX_DEMONSTRATIONS
            else f"must be between 1 and {MAX_DEMONSTRATIONS}, got {v}"
        ),
    )

    def known_parts(v):
        if not v or any(x not in STATE_PARTS for x in v):
            return f"must name one or more of {', '.join(STATE_PARTS)} (got {v!r})"
        return None

    inputs = learner.get("inputs", list, list(STATE_PARTS), check=known_parts)
    ltheta = learner.weights("theta")
    names_known("learner.theta", list(ltheta), learner_features, "learner.features")
    learner_theta = {n: float(ltheta.get(n, 1.0)) for n in learner_features}
    alpha = learner.get("alpha", float, 0.5, check=_positive)
    learner_effort = learner.get("effort", float, None, check=_positive)
    learner.done()

    human = top.table("human", default={})
    htheta = human.weights("theta")
    names_known("human.theta", list(htheta), feature_names)
    human_theta = {n: float(htheta.get(n, 0.0)) for n in feature_names}
    effort = human.get("effort", float, 1.0, check=_positive)
    rationality = human.get("rationality", float, None, check=_positive)
    push = human.get(
        "push",
        str,
        "force",
        check=_one_of("force", "torque"),
    )
    corrections = human.get(
        "corrections",
        int,
        1,
        check=lambda v: (
            None
            if 0 <= v <= MAX_CORRECTIONS
            else f"must be between 0 and {MAX_CORRECTIONS}, got {v}"
        ),
    )
    one_at_a_time = human.get("one_feature_at_a_time", bool, False)
    human.done()

    pol = top.table("policy", default={})
    policy = {
        "threshold": pol.get(
            "threshold", float, 0.5, check=lambda v: None if 0 < v < 1 else "must be in (0, 1)"
        ),
        "risk": pol.get(
            "risk",
            str,
            "normal",
            check=_one_of("normal", "strict"),
        ),
        "max_tied": pol.get(
            "max_tied", int, None, check=lambda v: None if v >= 1 else "must be >= 1"
        ),
    }
    pol.done()

    planner = top.table("planner", default={})
    smoothness = planner.get("smoothness", float, 1.0, check=_positive)
    # Collision-aware planning (corrigible.collision): keep `margin` (m) from the
    # table and the objects, `joint_margin` (rad) inside the joint limits.
    collisions = planner.get("collisions", bool, True)
    margin = planner.get("margin", float, 0.02, check=_non_negative)
    joint_margin = planner.get("joint_margin", float, 0.05, check=_non_negative)
    planner.done()
    top.done()

    return Scenario(
        name=name,
        description=description,
        seed=seed,
        urdf=urdf,
        ee_link=ee_link,
        start=start,
        goal=goal,
        start_q=start_q,
        goal_q=goal_q,
        orientation=orientation,
        waypoints=waypoints,
        mu=mu,
        window=window,
        objects=objects,
        features=features,
        learner_features=learner_features,
        learner_model=model,
        learner_theta=learner_theta,
        learner_alpha=alpha,
        learner_effort=learner_effort,
        human_theta=human_theta,
        human_effort=effort,
        human_rationality=rationality,
        human_push=push,
        corrections=corrections,
        one_feature_at_a_time=one_at_a_time,
        smoothness=smoothness,
        collisions=collisions,
        margin=margin,
        joint_margin=joint_margin,
        learner_identities=identities,
        learner_initial=initial,
        learner_demonstrations=demonstrations,
        learner_inputs=inputs,
        policy=policy,
        source=source,
        raw=data,
    )


# ---------------------------------------------------------------- bundled files


def bundled() -> dict[str, str]:
    """{name: TOML text} of the scenarios shipped with the package."""
    out = {}
    for entry in sorted(
        resources.files("corrigible").joinpath("scenarios").iterdir(), key=lambda e: e.name
    ):
        if entry.name.endswith(".toml"):
            out[entry.name[: -len(".toml")]] = entry.read_text()
    return out


def load(name_or_path: str | Path) -> Scenario:
    """A scenario from a file path, or a bundled one by name (see `bundled()`)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        from ._files import read_text

        try:
            text = read_text(p, "scenario file", MAX_FILE_BYTES)
        except Error as e:  # unreadable, not a regular file, too large or not UTF-8
            raise ScenarioError(str(e)) from None
        return parse(text, str(p))
    shipped = bundled()
    if str(name_or_path) in shipped:
        return parse(shipped[str(name_or_path)], f"{name_or_path} (bundled)")
    raise ScenarioError(
        f"no scenario file or bundled scenario named '{name_or_path}' "
        f"(bundled: {', '.join(shipped)})"
    )


# ---------------------------------------------------------------- building


def build_features(scenario: Scenario, names: list[str], layout: str, robot):
    """A FeatureSet of the named features with the objects where `layout` puts them."""
    from ._core import FeatureSet

    made = [scenario.feature(n).feature for n in names]
    return FeatureSet(robot, made, scenario.positions(layout))


def endpoints(scenario: Scenario, robot) -> tuple[np.ndarray, np.ndarray]:
    """Start and goal joint configurations (IK for EE positions)."""
    lo, hi = robot.joint_limits().T
    rot = None if scenario.orientation in (None, "free") else ORIENTATIONS[scenario.orientation]
    if robot.dof == 7:
        seed = np.clip(np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]), lo, hi)
    else:  # another arm: the middle of its joint ranges
        seed = (lo + hi) / 2
    seed = np.where(np.isfinite(seed), seed, 0.0)

    def one(pos, q, what, seed):
        if q is not None:
            if len(q) != robot.dof:
                raise ScenarioError(
                    f"{scenario.source}: robot.{what}_q has {len(q)} values, the "
                    f"arm has {robot.dof} joints"
                )
            if np.any(q < lo) or np.any(q > hi):
                raise ScenarioError(
                    f"{scenario.source}: robot.{what}_q is outside the joint limits"
                )
            return q
        try:
            return robot.ik(pos, seed, orientation=rot)
        except Error as e:
            raise ScenarioError(
                f"{scenario.source}: robot.{what} {pos.tolist()} is unreachable "
                f"for {scenario.urdf}: {e}"
            ) from None

    start = one(scenario.start, scenario.start_q, "start", seed)
    goal = one(scenario.goal, scenario.goal_q, "goal", start)
    return start, goal
