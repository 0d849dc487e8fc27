"""Scene families generated from a seed: the situations of the paper in known
proportions, on layouts nobody tuned on.

Every scene is a scenario (corrigible.scenario), written as TOML and parsed
back, so it is validated as a user's file would be and can be saved and rerun
with `corrigible run`. A generated scene is kept only when it is physically
meaningful; otherwise it is drawn again from the next sub-seed and the
rejection is counted with its reason:

* objects stand on the table (their centre at half their height) and inside
  the arm's reach, apart from each other;
* start and goal are reachable with the gripper down, above the table;
* the robot's first plan keeps its collision margin from the table and the
  objects (it is not `infeasible`) and stays above the table;
* the human's first push is about the feature the label says (for Assumption
  1 humans by construction; otherwise that feature's weighted change must be
  the largest of the push) and really lowers the human's cost.

Families (label: decision, object, feature):

* ``aligned``: nothing moved; the human weighs a feature more than the robot.
* ``moved``: an object the human cares about is 0.1-0.5 m from where the robot
  learned its feature (the stale feature may still partly explain the push).
* ``new_object``: a behaviour-invariant copy of a training object stands on
  the path; the original is still where it was.
* ``missing``: the human cares about the height above the table, or the
  proximity to an object the robot has no feature for.
* ``unknown_identity``: as ``moved``, but the robot sees positions, not which
  object is which (the paper's object-uncertainty remark).
* ``multi_object``: the human cares about the gap between two objects (a
  ``between`` feature) that the path crosses; one end moved since training.

Each scene has 1-10 corrections; one in ten is sensed in PyBullet (the push
applied as a force to the simulated arm and u_H read from its joint torques)
instead of handed over exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FAMILIES = ("aligned", "moved", "new_object", "missing", "unknown_identity", "multi_object")

#: Seeds: `dev` seeds are the ones constants may be chosen on; `test` seeds
#: are disjoint and only reported on.
SPLITS = {"dev": 0, "test": 1_000_000}

ROBOTS = {
    "panda": ("franka_panda/panda.urdf", "panda_grasptarget"),
    "iiwa": ("kuka_iiwa/model.urdf", "lbr_iiwa_link_7"),
}

#: How many draws a scene may take before the generator gives up on its seed.
MAX_DRAWS = 200


@dataclass
class SceneSpec:
    """One generated scene: its scenario text and what the truth is."""

    id: str
    family: str
    seed: int
    split: str
    robot: str
    human: str  # "rational" | "noisy"
    assumption1: bool
    n_corrections: int
    label: dict  # {"decision", "object", "feature"}
    toml: str
    sensed: bool = False  # pushes sensed in PyBullet (True) or exact
    rejections: dict = field(default_factory=dict)  # reason -> count
    params: dict = field(default_factory=dict)

    def scenario(self):
        from ..scenario import parse

        return parse(self.toml, f"generated:{self.id}")

    def meta(self) -> dict:
        return {
            "id": self.id,
            "family": self.family,
            "seed": self.seed,
            "split": self.split,
            "robot": self.robot,
            "human": self.human,
            "assumption1": self.assumption1,
            "n_corrections": self.n_corrections,
            "sensed": self.sensed,
            "label": self.label,
            "params": self.params,
        }


class Rejected(Exception):
    """A draw that is not physically meaningful; the message is the reason."""


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_fmt(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (float, np.floating)):
        return repr(round(float(v), 6))
    return str(int(v))


def to_toml(doc: dict) -> str:
    """The small TOML subset scenarios use: top-level keys, tables, arrays of tables."""
    lines = [f"{k} = {_fmt(v)}" for k, v in doc.items() if not isinstance(v, (dict, list))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{a} = {_fmt(b)}" for a, b in v.items()]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{a} = {_fmt(b)}" for a, b in item.items()]
    return "\n".join(lines) + "\n"


def _dist_to_segment(p, a, b) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))


def _on_table(rng, xy, size) -> list:
    return [float(xy[0]), float(xy[1]), float(size[2] / 2)]


def _reach_xy(rng, robot: str) -> np.ndarray:
    """A table point well inside the arm's reach (in front of its base)."""
    r = rng.uniform(0.35, 0.65)
    a = rng.uniform(-0.9, 0.9)
    return np.array([r * np.cos(a), r * np.sin(a)])


def _draw(family: str, rng: np.random.Generator, robot: str, noisy: bool, a1: bool) -> tuple:
    """One candidate scene document and its label (module doc)."""
    urdf, ee = ROBOTS[robot]
    h = rng.uniform(0.15, 0.3)  # the cup's height above the table
    # Start and goal on either side of the table, in reach.
    ang = rng.uniform(0.5, 0.8)
    r0, r1 = rng.uniform(0.4, 0.6, size=2)
    sgn = rng.choice([-1.0, 1.0])
    start = np.array([r0 * np.cos(ang), sgn * r0 * np.sin(ang), h])
    goal = np.array([r1 * np.cos(ang), -sgn * r1 * np.sin(ang), h])
    a, b = start[:2], goal[:2]
    n_obj = int(rng.integers(2, 4))
    names = [f"obj{i}" for i in range(n_obj)]
    sizes = [np.array([*rng.uniform(0.06, 0.16, size=2), rng.uniform(0.04, 0.14)]) for _ in names]
    sigmas = [float(rng.uniform(0.07, 0.2)) for _ in names]
    # The object the push is about stands near the path (now); the others away from it.
    t = rng.uniform(0.35, 0.65)
    along = a + t * (b - a)
    normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    target_now = along + normal * rng.uniform(-0.08, 0.08)
    now = {names[0]: target_now}
    if family == "multi_object":
        # The two ends of a gap that the path crosses.
        d1, d2 = rng.uniform(0.1, 0.22, size=2)
        now = {names[0]: along + normal * d1, names[1]: along - normal * d2}
        if any(not 0.2 < np.linalg.norm(p) < 0.8 for p in now.values()):
            raise Rejected("the gap's ends are out of reach")
    for n in names[1:]:
        if n in now:
            continue
        for _ in range(100):
            p = _reach_xy(rng, robot)
            if _dist_to_segment(p, a, b) > 0.2 and all(
                np.linalg.norm(p - q) > 0.15 for q in now.values()
            ):
                now[n] = p
                break
        else:
            raise Rejected("no room for the other objects away from the path")
    train = dict(now)
    label = {"decision": "aligned", "object": None, "feature": names[0]}
    human_theta = {n: 1.0 for n in names}
    robot_theta = {n: 1.0 for n in names}
    extra_features, new_objects = [], []
    learner_features = list(names)
    if family == "aligned":
        robot_theta[names[0]] = float(rng.uniform(0.1, 0.5))
        human_theta[names[0]] = float(rng.uniform(2.0, 5.0))
    elif family in ("moved", "unknown_identity"):
        shift = rng.uniform(0.1, 0.5)
        for _ in range(100):
            d = rng.normal(size=2)
            p = target_now + shift * d / np.linalg.norm(d)
            if 0.3 < np.linalg.norm(p) < 0.75 and all(
                np.linalg.norm(p - now[n]) > 0.15 for n in names[1:]
            ):
                train[names[0]] = p
                break
        else:
            raise Rejected("no in-reach training position at that shift")
        human_theta[names[0]] = float(rng.uniform(2.0, 5.0))
        label = {"decision": "misaligned", "object": names[0], "feature": names[0]}
    elif family == "new_object":
        # The original stays where it was, away from the path; its copy is on the path.
        orig = names[1]
        copy = "copy"
        new_objects.append((copy, target_now, sizes[1]))
        now.pop(names[0])
        train.pop(names[0])
        names, sizes, sigmas = names[1:], sizes[1:], sigmas[1:]
        human_theta = {n: 1.0 for n in names}
        robot_theta = {n: 1.0 for n in names}
        human_theta[orig] = float(rng.uniform(2.0, 5.0))
        extra_features.append(
            {"name": f"{orig}_copy", "kind": "proximity", "objects": [copy], "sigma": sigmas[0]}
        )
        human_theta[f"{orig}_copy"] = human_theta[orig]
        learner_features = list(names)
        label = {"decision": "misaligned", "object": copy, "feature": orig}
    elif family == "missing":
        if rng.random() < 0.5:
            extra_features.append({"name": "height", "kind": "height", "range": 0.5})
            human_theta["height"] = float(rng.uniform(2.0, 6.0))
            label = {"decision": "missing", "object": None, "feature": "height"}
        else:
            # The robot sees the object but never learned a feature for it.
            learner_features = names[1:]
            human_theta[names[0]] = float(rng.uniform(2.0, 5.0))
            label = {"decision": "missing", "object": None, "feature": names[0]}
    elif family == "multi_object":
        # One end of the gap moved since training, so the gap the robot
        # learned is elsewhere.
        train = dict(now)
        shift = rng.uniform(0.1, 0.5)
        for _ in range(100):
            d = rng.normal(size=2)
            p = now[names[1]] + shift * d / np.linalg.norm(d)
            if 0.3 < np.linalg.norm(p) < 0.75 and all(
                np.linalg.norm(p - now[n]) > 0.15 for n in names if n != names[1]
            ):
                train[names[1]] = p
                break
        else:
            raise Rejected("no in-reach training position at that shift")
        extra_features.append(
            {
                "name": "gap",
                "kind": "between",
                "objects": [names[0], names[1]],
                "sigma": float(rng.uniform(0.04, 0.1)),
            }
        )
        human_theta["gap"] = float(rng.uniform(2.0, 5.0))
        robot_theta["gap"] = 1.0
        # The ends themselves matter little (to both), so the push is about the gap.
        for n in names[:2]:
            human_theta[n] = robot_theta[n] = 0.2
        learner_features = [*names, "gap"]
        label = {"decision": "misaligned", "object": names[1], "feature": "gap"}
    else:  # pragma: no cover - FAMILIES is checked by the caller
        raise ValueError(family)
    objects = []
    for n, size in zip(names, sizes):
        obj = {"name": n, "shape": "box", "train": _on_table(rng, train[n], size)}
        if np.linalg.norm(train[n] - now[n]) > 1e-9:
            obj["test"] = _on_table(rng, now[n], size)
        obj["size"] = [float(v) for v in size]
        objects.append(obj)
    for n, p, size in new_objects:
        objects.append(
            {"name": n, "shape": "box", "test": _on_table(rng, p, size), "size": list(size)}
        )
    # Proximity in the table plane (as the prior art's laptop feature) or in 3-D.
    planar = bool(rng.random() < 0.5)
    for f in extra_features:
        if f["kind"] == "proximity":
            f["planar"] = planar
    features = [
        {"name": n, "kind": "proximity", "objects": [n], "sigma": s, "planar": planar}
        for n, s in zip(names, sigmas)
    ] + extra_features
    # The human's effort sets how hard it pushes: log-uniform over two decades.
    effort = float(10 ** rng.uniform(-4.0, -1.0))
    n_corr = int(rng.integers(1, 11))
    doc = {
        "name": "generated",
        "seed": int(rng.integers(0, 2**31)),
        "robot": {
            "urdf": urdf,
            "ee_link": ee,
            "start": start.tolist(),
            "goal": goal.tolist(),
            "waypoints": 20,
        },
        "deformation": {"mu": 0.05, "window": 5},
        "objects": objects,
        "features": features,
        "learner": {
            # Learned features (--features learned) read where the cup is, not how
            # it is turned (as the bundled scenarios say).
            "inputs": ["position", "objects"],
            "features": learner_features,
            "theta": {n: robot_theta.get(n, 1.0) for n in learner_features},
        },
        "human": {
            "theta": human_theta,
            "effort": effort,
            "corrections": n_corr,
            "one_feature_at_a_time": a1,
        },
    }
    if family == "unknown_identity":
        # The robot sees where things are, not which is which.
        doc["learner"]["identities"] = "unknown"
    return doc, label


def _check(spec_doc: dict, label: dict, noisy: bool, rng) -> dict:
    """Reject what is not physically meaningful (module doc); returns the
    rationality of a noisy human and the first push' size."""
    from .. import runner
    from ..errors import Error
    from ..scenario import endpoints, parse

    try:
        sc = parse(to_toml(spec_doc), "generated")
    except Error as e:
        raise Rejected(f"scenario refused: {str(e).split(':')[-1].strip()}") from None
    from .._core import Robot

    robot = Robot.from_urdf(sc.urdf, sc.ee_link)
    try:
        start, goal = endpoints(sc, robot)
    except Error:
        raise Rejected("start or goal unreachable") from None
    learner = runner.make_learner(sc, robot)
    try:
        plan = learner.plan(start, goal, sc.waypoints)
    except Error:
        raise Rejected("the first plan failed") from None
    if plan.status == "infeasible" or (plan.min_distance is not None and plan.min_distance < 0):
        # Its collision constraints cannot be met (an endpoint inside an
        # object, or no way past one): the simulated arm would be in contact
        # and its torques not the human's alone.
        raise Rejected("the first plan cannot keep clear of the objects")
    z = np.array([robot.fk(q)[2] for q in plan.xi])
    if z.min() < 0.05:
        raise Rejected("the first plan goes within 5 cm of the table")
    human = runner.make_human(sc, robot, np.random.default_rng(0))
    human.rationality = None
    try:
        push = human.correct(plan.xi, learner.deformation)
    except Error:
        raise Rejected("the human's push did not converge") from None
    if push.cost_after >= push.cost_before - 1e-9:
        raise Rejected("the human's push does not lower its cost")
    xi_h = push.xi_h
    if min(robot.fk(q)[2] for q in xi_h) < 0.02:
        raise Rejected("the push takes the cup into the table")
    fs = human.feature_set
    if human.one_feature_at_a_time:
        # Assumption 1: the human pushes for one feature only, and that one is
        # what the push is about (its weighted change may still be smaller
        # than another feature's that the push moves along the way).
        about = human.feature_at(plan.xi, learner.deformation, push.index)
    else:
        change = np.abs(human.theta * (fs.phi(xi_h) - fs.phi(plan.xi)))
        about = fs.names[int(np.argmax(change))]
    # A new object's push is about the human's feature of the copy.
    want = f"{label['feature']}_copy" if label["object"] == "copy" else label["feature"]
    if about != want:
        raise Rejected("the push is not mainly about the labelled feature")
    norm = float(np.linalg.norm(push.u))
    if not 0.3 <= norm <= 80.0:
        raise Rejected("the push is outside 0.3-80 Nm")
    out = {"push_norm": norm}
    if noisy:
        # Boltzmann noise whose size is a stated share nu of the push (the
        # rms noise measured on dev scenes is 1.3x nu at the median, up to 1.9x):
        # the Laplace covariance is (beta H)^-1, and beta is set from the mean
        # scale of H ~ 2 lambda B^T B (B = J_v^T), while H is anisotropic.
        nu = float(rng.uniform(0.1, 0.3))
        b = np.asarray(robot.jacobian(plan.xi[push.index]))[:3].T
        f_norm = float(np.linalg.norm(push.force)) if push.force is not None else norm
        hscale = 2 * sc.human_effort * float(np.mean(np.linalg.eigvalsh(b.T @ b)))
        out["rationality"] = 3.0 / (hscale * (nu * f_norm) ** 2)
        out["noise"] = nu
    return out


def generate(family: str, seed: int, split: str = "dev") -> SceneSpec:
    """The scene of `family` for `seed` in `split` (module doc). Deterministic."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown '{family}' (known: {', '.join(FAMILIES)})")
    if split not in SPLITS:
        raise ValueError(f"split: must be one of {tuple(SPLITS)}, got {split!r}")
    if seed < 0 or seed >= SPLITS["test"]:
        raise ValueError(f"seed: must be in [0, {SPLITS['test']}), got {seed}")
    rejections: dict[str, int] = {}
    base = SPLITS[split] + seed
    for draw in range(MAX_DRAWS):
        rng = np.random.default_rng([FAMILIES.index(family), base, draw])
        robot = "panda" if rng.random() < 0.5 else "iiwa"
        noisy = bool(rng.random() < 0.5)
        a1 = bool(rng.random() < 0.7)
        sensed = bool(rng.random() < 0.1)
        try:
            doc, label = _draw(family, rng, robot, noisy, a1)
            checked = _check(doc, label, noisy, rng)
        except Rejected as e:
            rejections[str(e)] = rejections.get(str(e), 0) + 1
            continue
        if noisy:
            doc["human"]["rationality"] = checked["rationality"]
        return SceneSpec(
            id=f"{family}-{split}-{seed:05d}",
            family=family,
            seed=seed,
            split=split,
            robot=robot,
            human="noisy" if noisy else "rational",
            assumption1=a1,
            n_corrections=int(doc["human"]["corrections"]),
            sensed=sensed,
            label=label,
            toml=to_toml(doc),
            rejections=rejections,
            params={
                "effort": doc["human"]["effort"],
                "first_push_norm": checked["push_norm"],
                "noise": checked.get("noise"),
            },
        )
    raise RuntimeError(
        f"{family} seed {seed}: no physically meaningful scene in {MAX_DRAWS} draws "
        f"(rejections: {rejections})"
    )
