"""What the arm must keep clear of in a scenario: the table and the objects where
they stand now, as a :class:`corrigible.CollisionScene` for collision-aware plans
and for checking a trajectory (the human's deformed one included).

The table is the box the simulator builds (corrigible.sim: top at z = 0, x from
0.2 m to 1.1 m, |y| <= 0.8 m, 5 cm thick); each object is its scenario shape and
size at its test position (box sizes are half-extents, a cylinder is (radius,
height), a sphere (radius,), as in corrigible.sim.SceneObject).
"""

from __future__ import annotations

import numpy as np

from ._core import CollisionScene, Robot
from .sim import TABLE_HALF_Y, TABLE_THICKNESS, TABLE_X

#: Defaults of `[planner] margin` and `joint_margin`: 2 cm from the table and the
#: objects, 0.05 rad (about 3 degrees) inside every joint limit.
MARGIN = 0.02
JOINT_MARGIN = 0.05

__all__ = ["JOINT_MARGIN", "MARGIN", "obstacles", "scene_for", "table_obstacle"]


def table_obstacle(height: float = 0.0) -> tuple:
    """The simulator's table as an obstacle (name, shape, center, half-extents)."""
    half = [(TABLE_X[1] - TABLE_X[0]) / 2, TABLE_HALF_Y, TABLE_THICKNESS / 2]
    centre = [(TABLE_X[0] + TABLE_X[1]) / 2, 0.0, height - TABLE_THICKNESS / 2]
    return ("table", "box", centre, half)


def obstacles(scenario, layout: str = "test", table_height: float | None = 0.0) -> list[tuple]:
    """The table (unless `table_height` is None) and every object present in `layout`."""
    out = [] if table_height is None else [table_obstacle(table_height)]
    for o in scenario.objects:
        pos = getattr(o, layout)
        if pos is not None:
            out.append((o.name, o.shape, np.asarray(pos, float), np.asarray(o.size, float)))
    return out


def scene_for(scenario, robot: Robot, layout: str = "test") -> CollisionScene:
    """The CollisionScene of a scenario for `robot` (read from scenario.urdf),
    with the scenario's margins."""
    from ._paths import resolve_urdf

    scene = CollisionScene(
        robot,
        resolve_urdf(scenario.urdf),
        obstacles(scenario, layout),
        margin=scenario.margin,
        joint_margin=scenario.joint_margin,
    )
    if scene.n_spheres == 0:
        import warnings

        warnings.warn(
            f"{scenario.urdf}: no collision geometry on the robot's moving links, so plans "
            "are not checked for collisions (add <collision> elements to the URDF)",
            stacklevel=2,
        )
    return scene
