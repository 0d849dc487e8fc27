"""Feature constructors. Each returns a :class:`corrigible.Feature` for a
:class:`corrigible.FeatureSet`.

Every feature maps one waypoint to [0, 1]; larger means "more of it" (closer to
an object, higher, more tilted), so a positive weight makes it a cost.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ._core import Feature


def Proximity(name: str, object: str, sigma: float, planar: bool = False) -> Feature:
    """exp(-d^2 / (2 sigma^2)), d the distance from the end effector to `object`'s
    centre (in the xy-plane only when `planar`)."""
    return Feature.proximity(name, object, float(sigma), bool(planar))


def Height(name: str, table_z: float = 0.0, range: float = 1.0) -> Feature:
    """Normalised table distance, smooth: logistic(4 (h / range - 1/2)) with
    h = z_ee - table_z (0.12 at the table, 0.88 at `range` above it)."""
    return Feature.height(name, float(table_z), float(range))


def Upright(name: str, axis: Sequence[float] = (0.0, 0.0, 1.0)) -> Feature:
    """(1 - a . z) / 2 for the cup axis `a` (given in the end-effector frame):
    0 when it points up, 1 when upside down."""
    ax = tuple(float(v) for v in axis)
    if len(ax) != 3:
        from .errors import ShapeError

        raise ShapeError(f"axis: expected 3 values, got {len(ax)}")
    return Feature.upright(name, ax)


def Efficiency(name: str, scale: float = 1.0) -> Feature:
    """1 - exp(-||q_{t+1} - q_t||^2 / scale) summed over consecutive waypoints."""
    return Feature.efficiency(name, float(scale))


def Learned(
    name: str,
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    leaky_slope: float = 0.01,
    output_range: tuple[float, float] = (0.0, 1.0),
    softplus: bool = False,
) -> Feature:
    """A small MLP on the task state [p_ee, R_ee (row-major), object positions],
    given its layers [(W (out, in), b (out,)), ...]. Hidden layers are LeakyReLU,
    the last has one output. Linear head: mapped to [0, 1] by `output_range`
    and clamped. `softplus`: the head is softplus (FERL's), mapped by
    `output_range` and not clamped, so it is smooth everywhere."""
    return Feature.learned(
        name,
        [(np.asarray(w, float), np.asarray(b, float)) for w, b in layers],
        float(leaky_slope),
        (float(output_range[0]), float(output_range[1])),
        bool(softplus),
    )


def Between(name: str, a: str, b: str, sigma: float) -> Feature:  # noqa: N802
    """exp(-d^2 / (2 sigma^2)), d the distance from the end effector to the segment
    between objects `a` and `b`: a feature tied to two objects."""
    return Feature.between(name, a, b, float(sigma))


def Shifted(name: str, inner: Feature, delta) -> Feature:  # noqa: N802
    """`inner` evaluated with the end effector displaced by `delta`: the
    realignment phi~(x) = phi(x + Delta) of eq. (14) (Delta = o_train - o_now)."""
    return Feature.shifted(name, inner, np.asarray(delta, float))


def raw_state_dim(n_objects: int) -> int:
    """Input size of a learned feature: EE position, EE rotation, objects."""
    return 3 + 9 + 3 * n_objects


__all__ = [
    "Between",
    "Efficiency",
    "Height",
    "Learned",
    "Proximity",
    "Shifted",
    "Upright",
    "raw_state_dim",
]
