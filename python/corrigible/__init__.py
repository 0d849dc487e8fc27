"""corrigible: learn what a person wants from physical corrections, notice when
the robot's features cannot explain a correction, and repair them.

The numbers run in Rust (``corrigible._core``); this package is the Python face.
"""

from __future__ import annotations

from . import diagnosis, errors, explain, features, human
from ._core import (
    CollisionScene,
    Correction,
    Deformation,
    Diagnosis,
    Feature,
    FeatureDiagnosis,
    FeatureSet,
    HumanCorrection,
    Plan,
    RelevanceModel,
    Robot,
    batch_detect,
    batch_diagnose,
    batch_optimal_correction,
    chi2_pdf,
    confidence_detail,
    diagnose,
    explain_push,
    human_correction,
    optimal_correction,
    plan,
    raw_states,
    realign,
    shift_trajectory,
    train_feature,
    trajectory_cost,
    update_weights,
)
from .errors import Error
from .human import Push, SimulatedHuman


def confidence(
    u_h, u_star, lam: float = 1.0, k: float | None = None, beta_max: float = 1e6
) -> float:
    """beta-hat = k / (2 lam (||u_h||^2 - ||u_star||^2)), k = len(u_h) by default.

    Conventions: when u_star explains u_h exactly (equal norms) the confidence is
    infinite and is capped at `beta_max`; when ||u_star|| > ||u_h|| (possible in
    the shifted problem of Algorithm 2) the magnitude of the gap is used. Use
    :func:`confidence_detail` to see which case applied.
    """
    return confidence_detail(u_h, u_star, lam, k, beta_max)[0]


__version__ = "0.1.0"

__all__ = [
    "CollisionScene",
    "Correction",
    "Deformation",
    "Diagnosis",
    "Error",
    "Feature",
    "FeatureDiagnosis",
    "FeatureSet",
    "HumanCorrection",
    "Plan",
    "Push",
    "RelevanceModel",
    "Robot",
    "SimulatedHuman",
    "batch_detect",
    "batch_diagnose",
    "batch_optimal_correction",
    "chi2_pdf",
    "confidence",
    "confidence_detail",
    "diagnose",
    "diagnosis",
    "errors",
    "explain",
    "features",
    "human",
    "human_correction",
    "explain_push",
    "optimal_correction",
    "plan",
    "raw_states",
    "realign",
    "shift_trajectory",
    "train_feature",
    "trajectory_cost",
    "update_weights",
]
