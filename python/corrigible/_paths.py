"""Where files come from: URDFs relative to pybullet_data."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import UrdfError


def pybullet_data_path() -> Path | None:
    """The pybullet_data folder, or None when pybullet is not installed."""
    env = os.environ.get("PYBULLET_DATA")
    if env:
        return Path(env)
    try:
        import pybullet_data
    except ImportError:
        return None
    return Path(pybullet_data.getDataPath())


def resolve_urdf(path: str | os.PathLike) -> str:
    """An existing file as given, else the same relative path inside pybullet_data."""
    p = Path(path)
    if p.is_file():
        return str(p)
    data = pybullet_data_path()
    if not p.is_absolute() and data is not None and (data / p).is_file():
        return str(data / p)
    where = (
        f" or in pybullet_data ({data})" if data is not None else " (pybullet_data not installed)"
    )
    raise UrdfError(f"URDF file not found: '{path}' (looked relative to {Path.cwd()}{where})")
