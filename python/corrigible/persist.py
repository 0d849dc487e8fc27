"""Save and load a learner, so a session with a robot can stop and resume.

The file is JSON: a header (format, version), the payload (the robot's URDF,
end-effector link and joint names, every feature including realigned and
learned ones, the objects where training saw them, theta, the deformation and
update settings, the relevance model or calibration), and a SHA-256 of the
payload's canonical form (sorted keys, no spaces, no NaN). Everything whose
order matters is a list, objects included (a learned feature reads the object
positions in that order), so reordering keys is harmless and reordering a list
fails the checksum.

A file that is truncated, edited, of another version, not UTF-8, nested too
deeply, larger than :data:`MAX_FILE_BYTES`, or whose values are out of range
(theta negative or non-finite, alpha, k, effort or smoothness not positive and
finite, feature_tolerance negative, a deformation larger than the bounds below)
is refused whole with a ParameterError that says why (a URDF that cannot be
read or parsed gives a UrdfError); nothing is half-loaded. :func:`save` runs
the same checks, and builds the learner back from what it is about to write,
before it touches the file, so it never replaces a good file with one
:func:`load` would refuse.

A relative URDF path in the file is looked up in the learner file's own folder
first, then in pybullet_data (e.g. ``franka_panda/panda.urdf``); never in the
current directory, so the same file gives the same robot wherever it is loaded
from. :func:`save` stores the URDF relative to the file's folder when it lies
inside it, as given when it comes from pybullet_data, and absolute otherwise.

Version 1 files (objects as a JSON object, whose order the checksum did not
cover) are still read, in the order the file lists the objects, unless a
learned feature depends on that order (a learned feature and two or more
objects): those are refused, because a reordered file would pass the checksum
and silently change the feature.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from ._core import LIMITS, Deformation, Feature, FeatureSet, RelevanceModel, Robot
from ._files import read_text, write_atomic
from ._paths import pybullet_data_path, resolve_urdf
from .errors import Error, ParameterError, UrdfError
from .loop import Learner

FORMAT = "corrigible-learner"
#: Version 2: objects as an ordered list of [name, [x, y, z]], the robot's
#: joint names, and the checksum over the canonical form.
VERSION = 2
#: Versions :func:`load` reads.
READS = (1, 2)

#: Larger learner files are refused unread (a learned feature of a few hidden
#: layers takes well under a megabyte).
MAX_FILE_BYTES = 64 * 1024 * 1024
#: Waypoints of the deformation in a file: the core's bound (rust/limits.rs).
MAX_WAYPOINTS = LIMITS["waypoints"]


# ---------------------------------------------------------------- checking values


def _fail(where: str, problem: str) -> ParameterError:
    return ParameterError(f"{where}: {problem}")


def _number(v, where: str) -> float:
    """A finite real number (JSON int or float, not a bool)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise _fail(where, f"must be a number, got {v!r}")
    try:
        x = float(v)
    except OverflowError:
        raise _fail(where, "is too large") from None
    if not math.isfinite(x):
        raise _fail(where, f"must be finite, got {x}")
    return x


def _positive(v, where: str) -> float:
    x = _number(v, where)
    if x <= 0:
        raise _fail(where, f"must be positive, got {x}")
    return x


def _integer(v, where: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise _fail(where, f"must be an integer, got {v!r}")
    if not lo <= v <= hi:
        raise _fail(where, f"must be between {lo} and {hi}, got {v}")
    return int(v)


def _string(v, where: str) -> str:
    if not isinstance(v, str) or not v:
        raise _fail(where, f"must be a non-empty string, got {v!r}")
    return v


def _list(v, where: str, n: int | None = None) -> list:
    if not isinstance(v, (list, tuple)):  # tuples: a payload not yet through JSON
        raise _fail(where, f"must be a list, got {type(v).__name__}")
    if n is not None and len(v) != n:
        raise _fail(where, f"must have {n} entries, got {len(v)}")
    return v


def _table(v, where: str) -> dict:
    if not isinstance(v, dict):
        raise _fail(where, f"must be an object, got {type(v).__name__}")
    return v


def _vector(v, where: str, n: int | None = None) -> list:
    return [_number(x, f"{where}[{i}]") for i, x in enumerate(_list(v, where, n))]


# ---------------------------------------------------------------- features


def feature_from_dict(d: dict) -> Feature:
    """Rebuild a Feature from `Feature.to_dict()`; ParameterError naming the
    feature and field for anything malformed (the core reads and checks every
    kind's fields: corrigible._core.feature_kinds())."""
    try:
        return Feature.from_dict(d)
    except ParameterError:
        raise
    except Error as e:  # the core's own check of a value (ShapeError, NonFiniteError)
        name = d.get("name", "?") if isinstance(d, dict) else "?"
        raise ParameterError(f"feature {name!r}: {e}") from None


def _uses_object_order(d) -> bool:
    """Whether a feature (dict) reads every object's position in order (learned)."""
    while isinstance(d, dict) and d.get("kind") == "shifted":
        d = d.get("inner")
    return isinstance(d, dict) and d.get("kind") == "learned"


# ---------------------------------------------------------------- the payload


def _payload(learner: Learner, urdf: str, ee_link: str) -> dict:
    fs = learner.feature_set
    d = learner.deformation
    rel = learner.relevance
    alpha = learner.alpha
    return {
        "robot": {"urdf": str(urdf), "ee_link": ee_link, "joint_names": list(fs.robot.joint_names)},
        "features": [f.to_dict() for f in fs.features],
        # A list, in the FeatureSet's order: a learned feature reads them so.
        "objects": [[n, [float(v) for v in p]] for n, p in fs.objects.items()],
        "theta": [float(t) for t in learner.theta],
        "deformation": {"n_waypoints": d.n_waypoints, "mu": d.mu, "window": d.window},
        "alpha": float(alpha) if np.ndim(alpha) == 0 else [float(a) for a in alpha],
        "effort": float(learner.effort),
        "k": None if learner.k is None else float(learner.k),
        "smoothness": float(learner.smoothness),
        "theta_max": None if np.isinf(learner.theta_max) else float(learner.theta_max),
        "feature_tolerance": float(learner.feature_tolerance),
        "relevance": {
            "relevant": list(rel.relevant),
            "irrelevant": list(rel.irrelevant),
            "prior_relevant": rel.prior_relevant,
        },
    }


def _canonical(payload) -> bytes:
    """What the checksum covers (version 2): sorted keys, no spaces, no NaN."""
    return json.dumps(
        payload, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def _checksum(payload, version: int) -> str:
    if version == 1:  # what version 1 hashed (it did not fix the objects' order)
        body = json.dumps(payload, sort_keys=True).encode()
    else:
        body = _canonical(payload)
    return hashlib.sha256(body).hexdigest()


def _objects(value, version: int) -> dict:
    """{name: [x, y, z]} in the file's order; a version 1 file has a JSON object."""
    if version == 1:
        pairs = list(_table(value, "objects").items())
    else:
        pairs = []
        for i, item in enumerate(_list(value, "objects")):
            pairs.append(tuple(_list(item, f"objects[{i}]", 2)))
    out: dict = {}
    for name, pos in pairs:
        name = _string(name, "objects: an object name")
        if name in out:
            raise _fail("objects", f"'{name}' is listed twice")
        out[name] = _vector(pos, f"objects.{name}", 3)
    return out


def _deformation(d) -> Deformation:
    d = _table(d, "deformation")
    window = d.get("window")
    n = _integer(d.get("n_waypoints"), "deformation.n_waypoints", 2, MAX_WAYPOINTS)
    mu = _positive(d.get("mu"), "deformation.mu")
    if window is not None:
        window = _integer(window, "deformation.window", 1, max(1, n - 2))
    return Deformation(n, mu, window=window)


def _alpha(v, n_features: int):
    if isinstance(v, (list, tuple)):
        return [_positive(a, f"alpha[{i}]") for i, a in enumerate(_list(v, "alpha", n_features))]
    return _positive(v, "alpha")


def _relevance(v) -> RelevanceModel:
    v = _table(v, "relevance")
    return RelevanceModel(
        tuple(_vector(v.get("relevant"), "relevance.relevant", 3)),
        tuple(_vector(v.get("irrelevant"), "relevance.irrelevant", 3)),
        _number(v.get("prior_relevant"), "relevance.prior_relevant"),
    )


def _resolve_saved_urdf(urdf: str, folder: Path) -> str:
    """Where a URDF path stored in a learner file points: absolute as is, a
    relative one in the file's folder, else in pybullet_data."""
    p = Path(urdf)
    if p.is_absolute():
        if p.is_file():
            return str(p)
        raise UrdfError(f"URDF file not found: '{urdf}'")
    if (folder / p).is_file():
        return str(folder / p)
    data = pybullet_data_path()
    if data is not None and (data / p).is_file():
        return str(data / p)
    where = f" or in pybullet_data ({data})" if data is not None else ""
    raise UrdfError(
        f"URDF file not found: '{urdf}' (looked in the learner file's folder {folder}{where})"
    )


def _learner(payload, folder: Path, version: int) -> Learner:
    """The Learner a payload describes; every value checked (ParameterError)."""
    payload = _table(payload, "payload")
    robot_d = _table(payload.get("robot"), "robot")
    urdf = _string(robot_d.get("urdf"), "robot.urdf")
    ee_link = _string(robot_d.get("ee_link"), "robot.ee_link")
    features = _list(payload.get("features"), "features")
    objects = _objects(payload.get("objects"), version)
    if version == 1 and len(objects) > 1:
        order_bound = [f.get("name") for f in features if _uses_object_order(f)]
        if order_bound:
            raise ParameterError(
                f"version 1 file with learned feature '{order_bound[0]}': its checksum does "
                "not cover the order of the objects, which that feature reads; refusing it "
                "(rebuild the learner and save it with this version)"
            )
    made = [feature_from_dict(f) for f in features]
    theta = _vector(payload.get("theta"), "theta", len(made))
    if any(t < 0 for t in theta):
        raise _fail("theta", f"weights must be >= 0, got {theta}")
    deformation = _deformation(payload.get("deformation"))
    alpha = _alpha(payload.get("alpha"), len(made))
    k = payload.get("k")
    k = None if k is None else _positive(k, "k")
    theta_max = payload.get("theta_max")
    theta_max = math.inf if theta_max is None else _positive(theta_max, "theta_max")
    tolerance = _number(payload.get("feature_tolerance"), "feature_tolerance")
    if tolerance < 0:
        raise _fail("feature_tolerance", f"must be >= 0, got {tolerance}")
    effort = _positive(payload.get("effort"), "effort")
    smoothness = _positive(payload.get("smoothness"), "smoothness")
    relevance = _relevance(payload.get("relevance"))

    robot = Robot.from_urdf(_resolve_saved_urdf(urdf, folder), ee_link)
    if version >= 2:
        names = [
            _string(n, "robot.joint_names")
            for n in _list(robot_d.get("joint_names"), "robot.joint_names")
        ]
        if names != list(robot.joint_names):
            raise ParameterError(
                f"robot.urdf '{urdf}' no longer matches the saved robot: joints "
                f"{list(robot.joint_names)}, the file was saved with {names}"
            )
    fs = FeatureSet(robot, made, objects)
    return Learner(
        fs,
        theta,
        deformation,
        alpha=alpha,
        effort=effort,
        k=k,
        relevance=relevance,
        smoothness=smoothness,
        theta_max=theta_max,
        feature_tolerance=tolerance,
    )


def _checked_learner(payload, folder: Path, version: int, source: str) -> Learner:
    """:func:`_learner` with every failure turned into ParameterError (UrdfError
    stays: the URDF is the problem) prefixed by `source`."""
    try:
        return _learner(payload, folder, version)
    except UrdfError as e:
        raise UrdfError(f"{source}: {e}") from None
    except Error as e:
        raise ParameterError(f"{source}: {e}") from None
    except (KeyError, TypeError, ValueError, OverflowError, RecursionError) as e:
        raise ParameterError(f"{source}: malformed field ({type(e).__name__}: {e})") from None


def _same_robot(a: Robot, b: Robot) -> bool:
    if a.dof != b.dof or list(a.joint_names) != list(b.joint_names):
        return False
    limits = a.joint_limits()
    if not np.allclose(limits, b.joint_limits(), rtol=0, atol=1e-12, equal_nan=True):
        return False
    # The same geometry too: one forward kinematics away from the zero pose.
    q = np.where(np.isfinite(limits).all(axis=1), limits.mean(axis=1), 0.0)
    return bool(np.allclose(a.fk(q), b.fk(q), rtol=0, atol=1e-9))


def _urdf_to_store(urdf, ee_link: str, folder: Path, robot: Robot) -> str:
    """The URDF path to write for the caller's `urdf` (a path as the caller
    means it: the current directory, then pybullet_data), after checking that
    it loads and is the learner's robot. ParameterError otherwise."""
    given = Path(urdf)
    try:
        actual = Path(resolve_urdf(given)).resolve()
        candidate = Robot.from_urdf(str(actual), ee_link)
    except Error as e:
        raise ParameterError(f"urdf '{urdf}': {e}") from None
    if not _same_robot(candidate, robot):
        raise ParameterError(
            f"urdf '{urdf}' (ee_link '{ee_link}') is not the learner's robot: joints "
            f"{list(candidate.joint_names)}, the learner's are {list(robot.joint_names)}"
        )
    if given.is_file():  # the caller's own file: relative to the learner file if inside it
        try:
            stored = actual.relative_to(folder.resolve()).as_posix()
        except ValueError:
            stored = str(actual)
    else:  # found in pybullet_data: keep it relative, so the file moves between machines
        stored = given.as_posix()
    try:
        found = Path(_resolve_saved_urdf(stored, folder)).resolve()
    except UrdfError:
        found = None
    return stored if found == actual else str(actual)


# ---------------------------------------------------------------- save and load


def save(learner: Learner, path: str | os.PathLike, *, urdf: str, ee_link: str) -> None:
    """Write `learner` to `path`, atomically (a new temporary file in the same
    folder, fsynced, renamed onto `path`).

    `urdf` is the learner's robot file (as for Robot.from_urdf); it must load
    with `ee_link` and match the learner's robot. Raises ParameterError, with
    `path` untouched, when it does not, when a value would make :func:`load`
    refuse the file, or when `path` cannot be written or is not a regular file.
    """
    path = Path(path)
    folder = path.parent
    try:
        payload = _payload(learner, urdf, ee_link)
    except (TypeError, ValueError) as e:  # e.g. effort None, alpha a string
        raise ParameterError(f"learner: a setting is not a number ({e})") from None
    payload["robot"]["urdf"] = _urdf_to_store(urdf, ee_link, folder, learner.feature_set.robot)
    # Built back from what is written: save refuses what load would.
    try:
        body = _canonical(payload)
    except ValueError:  # NaN or infinity: the checks below name the field
        _checked_learner(payload, folder, VERSION, "learner")
        raise ParameterError("learner: a value is NaN or infinite") from None
    _checked_learner(json.loads(body), folder, VERSION, "learner")
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "sha256": hashlib.sha256(body).hexdigest(),
        "payload": payload,
    }
    write_atomic(path, json.dumps(doc, indent=1, allow_nan=False) + "\n", "learner file")


def _no_constants(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def load(path: str | os.PathLike) -> Learner:
    """Read a learner written by :func:`save`; refuses anything else whole with a
    ParameterError (a UrdfError when its URDF cannot be found or parsed)."""
    path = Path(path)
    text = read_text(path, "learner file", MAX_FILE_BYTES)
    try:
        doc = json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise ParameterError(f"learner file '{path}' is not valid JSON (truncated?): {e}") from None
    except RecursionError:
        raise ParameterError(f"learner file '{path}' is nested too deeply") from None
    except ValueError as e:
        raise ParameterError(f"learner file '{path}': {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ParameterError(f"'{path}' is not a corrigible learner file")
    version = doc.get("version")
    if isinstance(version, bool) or version not in READS:
        raise ParameterError(
            f"'{path}': version {version!r}, this corrigible reads versions "
            f"{', '.join(map(str, READS))}"
        )
    payload = doc.get("payload")
    try:
        ok = _checksum(payload, version) == doc.get("sha256")
    except (ValueError, TypeError, RecursionError):
        ok = False
    if not ok:
        raise ParameterError(f"'{path}': checksum mismatch (the file was altered or corrupted)")
    return _checked_learner(payload, path.parent, version, f"'{path}'")
