"""`corrigible evaluate`: the method measured over generated scenes, against
baselines (corrigible.evaluate.scenes, .methods, .sweep, .report)."""

from .methods import METHODS, run_method, run_scene
from .scenes import FAMILIES, SPLITS, SceneSpec, generate
from .sweep import PRESETS, run_sweep

__all__ = [
    "FAMILIES",
    "METHODS",
    "PRESETS",
    "SPLITS",
    "SceneSpec",
    "generate",
    "run_method",
    "run_scene",
    "run_sweep",
]
