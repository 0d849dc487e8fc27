"""Save and load a learner, so a session with a robot can stop and resume.

The file is JSON: a header (format, version), the payload (the robot's URDF
and end-effector link, every feature including realigned and learned ones,
the objects where training saw them, theta, the deformation and update
settings, the relevance model or calibration), and a SHA-256 of the payload.
A file that is truncated, edited or of another version is refused whole with
a ParameterError that says why; nothing is half-loaded.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from . import features as F
from ._core import Deformation, FeatureSet, RelevanceModel, Robot
from .errors import ParameterError
from .loop import Learner

FORMAT = "corrigible-learner"
VERSION = 1


def feature_from_dict(d: dict):
    """Rebuild a Feature from `Feature.to_dict()`."""
    try:
        kind, name = d["kind"], d["name"]
        if kind == "proximity":
            return F.Proximity(name, d["object"], d["sigma"], d["planar"])
        if kind == "between":
            a, b = d["objects"]
            return F.Between(name, a, b, d["sigma"])
        if kind == "height":
            return F.Height(name, d["table_z"], d["range"])
        if kind == "upright":
            return F.Upright(name, d["axis"])
        if kind == "efficiency":
            return F.Efficiency(name, d["scale"])
        if kind == "learned":
            layers = [(np.asarray(w, float), np.asarray(b, float)) for w, b in d["layers"]]
            return F.Learned(name, layers, d["leaky_slope"], tuple(d["output_range"]))
        if kind == "shifted":
            return F.Shifted(name, feature_from_dict(d["inner"]), d["delta"])
    except (KeyError, TypeError, ValueError) as e:
        raise ParameterError(f"feature {d.get('name', '?')!r}: malformed ({e})") from None
    raise ParameterError(f"feature {d.get('name', '?')!r}: unknown kind {d.get('kind')!r}")


def _payload(learner: Learner, urdf: str, ee_link: str) -> dict:
    fs = learner.feature_set
    d = learner.deformation
    rel = learner.relevance
    return {
        "robot": {"urdf": str(urdf), "ee_link": ee_link},
        "features": [f.to_dict() for f in fs.features],
        "objects": {n: [float(v) for v in p] for n, p in fs.objects.items()},
        "theta": [float(t) for t in learner.theta],
        "deformation": {"n_waypoints": d.n_waypoints, "mu": d.mu, "window": d.window},
        "alpha": learner.alpha if np.isscalar(learner.alpha) else list(learner.alpha),
        "effort": learner.effort,
        "k": learner.k,
        "smoothness": learner.smoothness,
        "theta_max": None if np.isinf(learner.theta_max) else learner.theta_max,
        "feature_tolerance": learner.feature_tolerance,
        "relevance": {
            "relevant": list(rel.relevant),
            "irrelevant": list(rel.irrelevant),
            "prior_relevant": rel.prior_relevant,
        },
    }


def save(learner: Learner, path: str | os.PathLike, *, urdf: str, ee_link: str) -> None:
    """Write `learner` to `path` (atomically: a temporary file is renamed)."""
    payload = _payload(learner, urdf, ee_link)
    body = json.dumps(payload, sort_keys=True)
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "sha256": hashlib.sha256(body.encode()).hexdigest(),
        "payload": payload,
    }
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def load(path: str | os.PathLike) -> Learner:
    """Read a learner written by :func:`save`; refuses anything else whole."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ParameterError(f"cannot read learner file '{path}': {e.strerror}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ParameterError(f"learner file '{path}' is not valid JSON (truncated?): {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ParameterError(f"'{path}' is not a corrigible learner file")
    if doc.get("version") != VERSION:
        raise ParameterError(
            f"'{path}': version {doc.get('version')!r}, this corrigible reads version {VERSION}"
        )
    payload = doc.get("payload")
    body = json.dumps(payload, sort_keys=True)
    if hashlib.sha256(body.encode()).hexdigest() != doc.get("sha256"):
        raise ParameterError(f"'{path}': checksum mismatch (the file was altered or corrupted)")
    try:
        robot = Robot.from_urdf(payload["robot"]["urdf"], payload["robot"]["ee_link"])
        fs = FeatureSet(
            robot, [feature_from_dict(f) for f in payload["features"]], payload["objects"]
        )
        d = payload["deformation"]
        rel = payload["relevance"]
        learner = Learner(
            fs,
            payload["theta"],
            Deformation(d["n_waypoints"], d["mu"], window=d["window"]),
            alpha=payload["alpha"],
            effort=payload["effort"],
            k=payload["k"],
            relevance=RelevanceModel(
                tuple(rel["relevant"]), tuple(rel["irrelevant"]), rel["prior_relevant"]
            ),
            smoothness=payload["smoothness"],
            theta_max=float("inf") if payload["theta_max"] is None else payload["theta_max"],
            feature_tolerance=payload["feature_tolerance"],
        )
    except (KeyError, TypeError) as e:
        raise ParameterError(f"'{path}': missing or malformed field ({e})") from None
    return learner
