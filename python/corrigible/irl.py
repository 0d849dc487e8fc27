"""Offline IRL from demonstrations (the paper's eq. 2).

Under the Boltzmann model P(xi | theta) = exp(-theta^T Phi(xi)) / Z(theta), the
maximum-likelihood weights from D demonstrations maximise

    L(theta) = -sum_i theta^T Phi(xi_i) - D log Z(theta),

with Z estimated by Monte Carlo over a sampled set of trajectories (here: the
demonstrations together with plans for random weights and smooth random
deformations of them, so the sample covers the space the robot plans in).
L is concave in theta, so Newton's method with a line search finds its
maximum; a small L2 term keeps it finite when the demonstrations are exactly
optimal (the likelihood then grows without bound along theta*'s direction, so
only the direction, the relative weights, is identifiable).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import ConvergenceError, ParameterError


@dataclass
class IrlResult:
    theta: np.ndarray
    log_likelihood: float
    iterations: int
    converged: bool
    gradient_norm: float

    def check(self) -> IrlResult:
        if not self.converged:
            raise ConvergenceError(
                f"IRL did not converge: gradient norm {self.gradient_norm:.3e} after "
                f"{self.iterations} iterations"
            )
        return self


def _log_sum_exp(a: np.ndarray) -> float:
    m = float(np.max(a))
    return m + float(np.log(np.sum(np.exp(a - m))))


def maxent_irl(
    demo_features: np.ndarray,
    sample_features: np.ndarray,
    *,
    l2: float = 1e-3,
    max_iterations: int = 100,
    tolerance: float = 1e-8,
    include_demos: bool = True,
) -> IrlResult:
    """theta maximising eq. (2) given Phi of the demonstrations (D, M) and of the
    Monte Carlo sample (S, M). With `include_demos` (the paper's choice) the
    demonstrations are part of the sample that estimates Z."""
    demos = np.atleast_2d(np.asarray(demo_features, dtype=float))
    samples = np.atleast_2d(np.asarray(sample_features, dtype=float))
    if demos.shape[1] != samples.shape[1]:
        raise ParameterError(
            f"demo_features has {demos.shape[1]} features, sample_features {samples.shape[1]}"
        )
    if not (np.all(np.isfinite(demos)) and np.all(np.isfinite(samples))):
        raise ParameterError("feature values must be finite")
    if l2 <= 0:
        raise ParameterError(f"l2 must be positive, got {l2}")
    pool = np.vstack([demos, samples]) if include_demos else samples
    d, m = demos.shape
    phi_sum = demos.sum(axis=0)

    def objective(theta):
        logits = -pool @ theta
        lse = _log_sum_exp(logits)
        p = np.exp(logits - lse)
        mean = p @ pool
        cov = (pool - mean).T @ ((pool - mean) * p[:, None])
        value = -theta @ phi_sum - d * lse - l2 * theta @ theta
        grad = -phi_sum + d * mean - 2 * l2 * theta
        hess = -d * cov - 2 * l2 * np.eye(m)
        return value, grad, hess

    theta = np.zeros(m)
    value, grad, hess = objective(theta)
    for it in range(1, max_iterations + 1):
        step = np.linalg.solve(-hess, grad)  # -hess is positive definite (l2 > 0)
        t = 1.0
        while True:
            new = objective(theta + t * step)
            if new[0] >= value + 1e-4 * t * grad @ step or t < 1e-12:
                break
            t *= 0.5
        theta = theta + t * step
        value, grad, hess = new
        if np.linalg.norm(grad) <= tolerance * (1 + np.abs(phi_sum).sum()):
            return IrlResult(theta, float(value), it, True, float(np.linalg.norm(grad)))
    return IrlResult(theta, float(value), max_iterations, False, float(np.linalg.norm(grad)))


def sample_trajectories(
    plan_fn: Callable[[np.ndarray], np.ndarray],
    n_features: int,
    n_samples: int,
    rng: np.random.Generator,
    *,
    deform: Callable[[np.ndarray, np.random.Generator], np.ndarray] | None = None,
    scale: float = 5.0,
) -> list[np.ndarray]:
    """Monte Carlo trajectories for Z: plans for random weights (uniform on
    [0, scale]^M, `plan_fn(theta) -> xi`), each also randomly deformed when
    `deform(xi, rng) -> xi` is given."""
    out = []
    for _ in range(n_samples):
        xi = plan_fn(rng.uniform(0.0, scale, n_features))
        out.append(xi)
        if deform is not None:
            out.append(deform(xi, rng))
    return out


def learn_weights(
    feature_set,
    demonstrations: Sequence[np.ndarray],
    samples: Sequence[np.ndarray],
    **kwargs,
) -> IrlResult:
    """theta-hat for `feature_set` from demonstration and sample trajectories."""
    demo_phi = np.array([feature_set.phi(xi) for xi in demonstrations])
    sample_phi = np.array([feature_set.phi(xi) for xi in samples])
    return maxent_irl(demo_phi, sample_phi, **kwargs)


def weights_from_demonstrations(
    feature_set,
    human,
    start,
    goal,
    n_waypoints: int,
    rng: np.random.Generator,
    *,
    n_demonstrations: int = 5,
    n_samples: int = 40,
    bump_torque: float = 10.0,
    smoothness: float = 1.0,
) -> IrlResult:
    """Offline IRL end to end: `human` (a SimulatedHuman) demonstrates
    start -> goal, the Monte Carlo sample is plans for random weights each also
    bent by three random pushes (so Z is not estimated from smooth plans
    alone: those beat every demonstration on smoothness, which is not a
    feature), and eq. (2) gives theta-hat for `feature_set`."""
    from ._core import Deformation, plan

    def plan_fn(fs, theta, a, b, t):
        return plan(fs, theta, a, b, t, smoothness=smoothness).xi

    demos = human.demonstrate(start, goal, n_waypoints, plan_fn, n=n_demonstrations)
    deformation = Deformation(n_waypoints, 0.05, window=5)

    def bend(xi, rng):
        for _ in range(3):
            index = int(rng.integers(0, deformation.last_index + 1))
            xi = deformation.apply(xi, rng.normal(0.0, bump_torque, xi.shape[1]), index)
        return xi

    samples = sample_trajectories(
        lambda theta: plan_fn(feature_set, theta, start, goal, n_waypoints),
        len(feature_set),
        n_samples,
        rng,
        deform=bend,
    )
    return learn_weights(feature_set, demos, samples)
