"""How much of a push a feature explains, whatever the push's size.

The paper's confidence, beta-hat = k / (2 lambda (||u_H||^2 - ||u*||^2)), is
``k / (2 lambda ||u_H||^2) * 1 / (1 - rho)`` with ``rho = ||u*||^2 / ||u_H||^2``:
the first factor is the push's size alone, so a gentle human is "understood"
and a forceful one is not, whatever the features say. The decision here reads
only the second part, the explained share, measured at first order:

    share_i = max(0, cos(y_H, -g_i))^2,   g_i = B^T d Phi_i(xi_R + deform(B y)) / d y  at y = y_H,

with B an orthonormal basis of the pushes the human can make (the span of
J_v(q)^T for forces at the end effector, the joint space for torques) and y_H
the push in that basis. Why this is the right test: a human who corrects for
feature i alone (the paper's Assumption 1) picks u_H minimising
theta_i Phi_i + lambda ||u||^2, whose stationarity condition is exactly
``theta_i g_i + 2 lambda y_H = 0``: the push lies along the feature's gradient
at the point it reached, so share_i = 1 for any theta_i, lambda and push size.
Weights are costs (theta >= 0, as the update clips them), so a push that
raises feature i cannot be explained by it: its share is 0, whatever the angle.
It is also the paper's u* test to first order (rho = share when Phi_i is
linear in u), without a solve that can fail to converge.

Two more numbers per feature keep the share honest:

* ``activity``: the feature's largest value over the waypoints the push
  moved, and ``scale``, its largest over the whole trajectory (before and
  after the push). Their ratio, ``relative_activity``, says whether the push
  is where the feature matters along this trajectory: a push that moves a
  feature only in its far tail, while the trajectory passes through the
  feature's core elsewhere, points along the tail's gradient by accident.
  Relative, not absolute: a feature that is small all along the trajectory
  (a narrow gap the path passes far from) is still touched where it is
  largest. "Untouched" features cannot explain a push however well they are
  aligned with it.
* ``sensitivity`` ||g_i||: how much the feature changes per unit of push. Two
  hypotheses about the same feature (as it is, or moved with an object) that
  both point the right way are told apart by it: the human's weight is the
  same in both, and the one where the feature is steeper needs the smaller
  weight to produce this push (see :mod:`corrigible.diagnosis`).

Both are independent of the push's size to first order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._core import Deformation, FeatureSet, Robot
from .errors import ParameterError, ShapeError

PUSH_KINDS = ("force", "torque")


def push_basis(robot: Robot, q, push: str = "force") -> np.ndarray:
    """(dof, k) orthonormal basis of the joint torques a human can apply at
    configuration q: the span of J_v(q)^T (k = its rank, 3 away from
    singularities) for forces at the end effector, the identity for torques."""
    if push not in PUSH_KINDS:
        raise ParameterError(f"push: must be one of {PUSH_KINDS}, got {push!r}")
    if push == "torque":
        return np.eye(robot.dof)
    jv = np.asarray(robot.jacobian(q))[:3].T  # (dof, 3)
    u, s, _ = np.linalg.svd(jv, full_matrices=False)
    rank = int(np.sum(s > 1e-9 * max(s.max(), 1e-300)))
    return u[:, :rank]


@dataclass
class FeatureShare:
    """One feature's account of one push (module doc)."""

    name: str
    share: float  # cos^2 of the push and the feature's descent direction, 0 if it ascends
    cosine: float  # the signed cosine (> 0: the push lowers the feature)
    sensitivity: float  # ||g||: change of Phi per unit of push (Nm)
    activity: float  # the feature's largest value on the moved waypoints, in [0, 1]
    change: float  # Phi(xi_H) - Phi(xi_R)
    scale: float = 1.0  # the feature's largest value on any waypoint of xi_R or xi_H

    @property
    def relative_activity(self) -> float:
        """activity / scale, in [0, 1] (0 for a feature that is 0 everywhere)."""
        return self.activity / self.scale if self.scale > 0.0 else 0.0

    def to_json(self) -> dict:
        out = {k: float(v) if k != "name" else v for k, v in self.__dict__.items()}
        out["relative_activity"] = self.relative_activity
        return out


@dataclass
class PushShares:
    """Every feature's account of one push, with what the push was in the basis."""

    features: list[FeatureShare]
    push_norm: float  # ||u_H||
    in_span: float  # share of ||u_H||^2 inside the basis (1 for exact human pushes)
    k: int  # the basis' rank: the dimension of what the human can push
    #: (M, k) each feature's gradient with respect to the push, and the push
    #: itself (k,), in the basis: what joint explanations are computed from.
    gradients: np.ndarray | None = None
    y: np.ndarray | None = None

    def by_name(self) -> dict[str, FeatureShare]:
        return {f.name: f for f in self.features}


def explained_shares(
    feature_set: FeatureSet,
    xi_r,
    u_h,
    deformation: Deformation,
    index: int,
    basis: np.ndarray | None = None,
) -> PushShares:
    """Every feature's share, sensitivity and activity for the push u_h at
    waypoint `index` of xi_r (module doc). `basis` (dof, k) with orthonormal
    columns; None is the joint space."""
    xi_r = np.asarray(xi_r, dtype=float)
    u_h = np.asarray(u_h, dtype=float)
    dof = feature_set.robot.dof
    if xi_r.ndim != 2 or xi_r.shape[1] != dof:
        raise ShapeError(f"xi_r: expected shape (T, {dof}), got {xi_r.shape}")
    if u_h.shape != (dof,):
        raise ShapeError(f"u_h: expected shape ({dof},), got {u_h.shape}")
    if not np.all(np.isfinite(u_h)):
        from .errors import NonFiniteError

        raise NonFiniteError("u_h: contains a non-finite value (NaN or infinity)")
    b = np.eye(dof) if basis is None else np.asarray(basis, dtype=float)
    if b.ndim != 2 or b.shape[0] != dof or b.shape[1] < 1:
        raise ShapeError(f"basis: expected shape ({dof}, k), got {b.shape}")
    if not np.all(np.isfinite(b)):
        from .errors import NonFiniteError

        raise NonFiniteError("basis: contains a non-finite value (NaN or infinity)")
    # Shares are cosines in the push's coordinates: only orthonormal columns
    # keep them the joint space's.
    with np.errstate(over="ignore", invalid="ignore"):
        off = float(np.abs(b.T @ b - np.eye(b.shape[1])).max())
    if not off <= 1e-8:
        raise ParameterError(f"basis: columns must be orthonormal (|B^T B - I| = {off:.1e})")
    xi_h = deformation.apply(xi_r, u_h, index)
    w = np.asarray(deformation.shape(index))
    moved = w != 0.0
    jac = np.asarray(feature_set.jacobian(xi_h)).reshape(len(feature_set), len(w), dof)
    g = np.einsum("mtd,t->md", jac, w) @ b  # (M, k): d Phi / d y at y_H
    y = b.T @ u_h
    u2 = float(u_h @ u_h)
    y2 = float(y @ y)
    phi_r = np.asarray(feature_set.phi(xi_r))
    phi_h = np.asarray(feature_set.phi(xi_h))
    vals = np.maximum(
        np.asarray(feature_set.waypoint_values(xi_r)),
        np.asarray(feature_set.waypoint_values(xi_h)),
    )
    activity = vals[moved].max(axis=0) if moved.any() else np.zeros(len(feature_set))
    scale = vals.max(axis=0)
    out = []
    for i, name in enumerate(feature_set.names):
        gn2 = float(g[i] @ g[i])
        # cos > 0: the push lowers the feature, as a positive weight wants.
        # The norms are taken apart: gn2 * y2 underflows to 0 for a tiny
        # gradient and a tiny push, each of which is still positive.
        den = math.sqrt(gn2) * math.sqrt(y2)
        cos = float(-(g[i] @ y) / den) if den > 0.0 else 0.0
        cos = min(max(cos, -1.0), 1.0)
        out.append(
            FeatureShare(
                name=name,
                share=max(cos, 0.0) ** 2,
                cosine=cos,
                sensitivity=float(np.sqrt(gn2)),
                activity=float(activity[i]),
                change=float(phi_h[i] - phi_r[i]),
                scale=float(scale[i]),
            )
        )
    return PushShares(
        features=out,
        push_norm=float(np.sqrt(u2)),
        in_span=y2 / u2 if u2 > 0.0 else 0.0,
        k=int(b.shape[1]),
        gradients=g,
        y=y,
    )


def joint_share(gradients: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """The share of the push y explained by several features at once, and each
    one's part of it: 1 - min over c >= 0 of ||y + sum_i c_i g_i||^2 / ||y||^2
    (a human who weighs them theta_i pushes y = -sum_i theta_i g_i / (2
    lambda), which has joint share 1 at any effort). Parts sum to the share.

    Exact: the optimum is the least-squares fit on some set of at most k
    gradients with positive coefficients, and every such set is tried (the
    robot has a handful of features; more than 12 are refused)."""
    from itertools import combinations

    g = np.asarray(gradients, dtype=float)
    y = np.asarray(y, dtype=float)
    m = g.shape[0]
    if m > 12:
        raise ValueError(f"joint_share: at most 12 features, got {m}")
    y2 = float(y @ y)
    best_res, best_c = y2, np.zeros(m)
    if y2 <= 0.0:
        return 0.0, best_c
    for size in range(1, min(m, g.shape[1]) + 1):
        for subset in combinations(range(m), size):
            a = -g[list(subset)].T  # (k, size): y ~ a c
            c, *_ = np.linalg.lstsq(a, y, rcond=None)
            if np.any(c <= 0.0):
                continue
            r = y - a @ c
            res = float(r @ r)
            if res < best_res:
                best_res = res
                best_c = np.zeros(m)
                best_c[list(subset)] = c
    parts = best_c * -(g @ y) / y2
    return 1.0 - best_res / y2, parts
