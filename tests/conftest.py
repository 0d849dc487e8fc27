"""Shared fixtures: the Panda, a straight-line trajectory over the table, and a
FeatureSet with laptop and vase proximity features placed next to that line."""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible import features as F

N_WAYPOINTS = 20
# End-effector positions over the table (those of corrigible.example) and the
# gripper pointing down at it.
START_POS = [0.35, 0.45, 0.30]
GOAL_POS = [0.62, -0.35, 0.30]
DOWN = np.diag([1.0, -1.0, -1.0])
SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
# Next to the line from START_POS to GOAL_POS (the laptop below its middle, the
# vase beside its first third), so the proximity gradients are far from zero.
OBJECTS = {"laptop": [0.50, 0.02, 0.22], "vase": [0.40, 0.28, 0.30]}
SIGMA = 0.15


@pytest.fixture(scope="session")
def panda() -> corrigible.Robot:
    return corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")


@pytest.fixture(scope="session")
def endpoints(panda):
    """Two IK solutions over the table, (start, goal) joint vectors."""
    start = panda.ik(START_POS, SEED, orientation=DOWN)
    goal = panda.ik(GOAL_POS, start, orientation=DOWN)
    return start, goal


@pytest.fixture
def xi(endpoints) -> np.ndarray:
    """Straight joint-space line of N_WAYPOINTS waypoints, (T, 7). A fresh copy per test."""
    start, goal = endpoints
    return np.linspace(start, goal, N_WAYPOINTS)


@pytest.fixture
def objects() -> dict:
    return {k: list(v) for k, v in OBJECTS.items()}


@pytest.fixture
def feature_set(panda, objects) -> corrigible.FeatureSet:
    """Laptop and vase proximity (sigma 0.15), in that order."""
    return corrigible.FeatureSet(
        panda,
        [F.Proximity("laptop", "laptop", SIGMA), F.Proximity("vase", "vase", SIGMA)],
        objects,
    )
