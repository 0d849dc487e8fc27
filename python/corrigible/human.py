"""A simulated, noisily rational human who corrects the robot.

The human has its own features (a :class:`~corrigible.FeatureSet` built at the
TRUE object positions, possibly with features the robot lacks) and weights
theta*. Its cost of a trajectory is ``theta*^T Phi_H(xi)``. Following the
paper's Boltzmann model (eq. 4), a correction u at waypoint ``index`` deforms
the robot's trajectory to ``xi_H = xi_R + deform(u, index)`` and is chosen with
probability

    P(u) ~ exp(-beta_H * c(u)),   c(u) = theta*^T Phi_H(xi_R + deform(u, index)) + effort ||u||^2.

* A perfectly rational human (``rationality=None``) applies u_H = argmin c,
  solved in Rust (:func:`corrigible.human_correction`).
* A noisy one (``rationality=beta_H``) applies a sample of the Laplace
  approximation of that distribution around the optimum: with u = B z and H the
  Hessian of c in z at z*, ``z ~ N(z*, (beta_H H)^-1)``. This is exact when c is
  quadratic near z* and keeps samples near the local optimum the human would
  aim for; it does not sample other modes of exp(-beta_H c).

Pushes are physical by default (``push="force"``): the human applies a
Cartesian force F at the end effector at the correction waypoint, so the joint
torque is ``u = J_v(q_index)^T F`` (B = J_v^T, z = F). With ``push="torque"``
any joint torque is possible (B = I, z = u).

Every random draw comes from the numpy Generator given as ``rng`` (default
``np.random.default_rng(0)``, so runs are reproducible).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Callable, Optional, Union

import numpy as np

from ._core import Deformation, FeatureSet, Robot, human_correction
from .errors import ConvergenceError, NonFiniteError, ParameterError, ShapeError, UnknownNameError

PlanFn = Callable[[FeatureSet, np.ndarray, np.ndarray, np.ndarray, int], np.ndarray]


@dataclass
class Push:
    """One correction by the simulated human.

    ``u`` is the joint torque the robot feels, ``force`` the Cartesian force at
    the end effector that produced it (None for ``push="torque"``).
    ``cost_before`` and ``cost_after`` are the human's true cost theta*^T Phi_H
    (every feature, effort excluded) of the trajectory before and after the
    push; ``status`` is the solver's ("converged" unless ``check=False``).
    ``xi_h`` is the deformed trajectory.
    """

    index: int
    u: np.ndarray
    force: Optional[np.ndarray]
    cost_before: float
    cost_after: float
    status: str
    xi_h: np.ndarray


def _positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: must be a number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0.0):
        raise ParameterError(f"{name}: must be positive and finite, got {value!r}")
    return v


#: Most demonstrations one call may ask for: each is a whole (T, dof)
#: trajectory with its own human solves, and offline IRL needs a handful.
MAX_DEMONSTRATIONS = 1_000


def _count(name: str, value: int, minimum: int, maximum: int | None = None) -> int:
    if isinstance(value, bool) or int(value) != value or value < minimum:
        raise ParameterError(f"{name}: must be an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ParameterError(f"{name}: must be at most {maximum}, got {value!r}")
    return int(value)


def _trajectory(xi, dof: int, name: str = "xi") -> np.ndarray:
    a = np.asarray(xi, dtype=float)
    if a.ndim != 2 or a.shape[1] != dof:
        raise ShapeError(f"{name}: expected shape (T, {dof}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteError(f"{name}: contains a non-finite value (NaN or infinity)")
    return a


def _laplace_sample(rng: np.random.Generator, mean: np.ndarray, precision: np.ndarray):
    """A draw of N(mean, precision^-1); precision must be positive definite."""
    try:
        lower = np.linalg.cholesky(precision)
    except np.linalg.LinAlgError:
        raise ConvergenceError(
            "the Hessian at the human's optimum is not positive definite: the Laplace "
            "approximation of the Boltzmann noise is undefined there"
        ) from None
    # (L L^T)^-1 = L^-T L^-1, so L^-T e has the wanted covariance.
    return mean + np.linalg.solve(lower.T, rng.standard_normal(len(mean)))


class SimulatedHuman:
    """A human with true features ``feature_set`` and weights ``theta`` who
    corrects a robot's trajectory, optimally or noisily (see the module doc).

    ``theta`` is either one weight per feature (in ``feature_set.names`` order)
    or a dict {feature name: weight}; features missing from the dict weigh 0.
    ``effort`` is lambda in the effort term ``effort ||u||^2``.
    """

    def __init__(
        self,
        feature_set: FeatureSet,
        theta: Union[dict, Sequence[float]],
        effort: float = 1.0,
        rationality: Optional[float] = None,
        push: str = "force",
        rng: Optional[np.random.Generator] = None,
        one_feature_at_a_time: bool = False,
    ) -> None:
        if not isinstance(feature_set, FeatureSet):
            raise TypeError(f"feature_set: expected a FeatureSet, got {type(feature_set).__name__}")
        self.feature_set = feature_set
        self.names = list(feature_set.names)
        self.theta = self._weights(theta)
        self.effort = _positive("effort", effort)
        self.rationality = None if rationality is None else _positive("rationality", rationality)
        if push not in ("force", "torque"):
            raise ParameterError(f"push: must be 'force' or 'torque', got {push!r}")
        self.push = push
        self.one_feature_at_a_time = bool(one_feature_at_a_time)
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
        self.rng = np.random.default_rng(0) if rng is None else rng
        self.dof = feature_set.robot.dof
        self._robot = feature_set.robot

    def _weights(self, theta) -> np.ndarray:
        if isinstance(theta, dict):
            out = np.zeros(len(self.names))
            for name, w in theta.items():
                if name not in self.names:
                    raise UnknownNameError(
                        f"unknown feature '{name}' in theta (features: {self.names})"
                    )
                try:
                    out[self.names.index(name)] = float(w)
                except (TypeError, ValueError):
                    raise ParameterError(f"theta['{name}']: must be a number, got {w!r}") from None
        else:
            try:
                out = np.asarray(theta, dtype=float)
            except (TypeError, ValueError):
                raise ParameterError(f"theta: must be numbers, got {theta!r}") from None
            if out.shape != (len(self.names),):
                raise ShapeError(
                    f"theta: expected shape ({len(self.names)},) (one weight per feature), "
                    f"got {out.shape}"
                )
            out = out.copy()
        if not np.all(np.isfinite(out)):
            raise NonFiniteError("theta: contains a non-finite value (NaN or infinity)")
        return out

    # ------------------------------------------------------------ costs

    def true_cost(self, xi) -> float:
        """theta*^T Phi_H(xi): the human's cost of trajectory xi (T, dof)."""
        return float(self.theta @ self.feature_set.phi(_trajectory(xi, self.dof)))

    def waypoint_costs(self, xi) -> np.ndarray:
        """(T,) theta*^T phi_H(x_t) per waypoint; they sum to :meth:`true_cost`.
        (Efficiency, a segment feature, counts the segment starting at t.)"""
        return self.feature_set.waypoint_values(_trajectory(xi, self.dof)) @ self.theta

    # ------------------------------------------------------------ corrections

    def choose_index(self, xi, deformation: Deformation) -> int:
        """Where the human pushes: the correction index whose deformation is
        centred on the waypoint of highest true cost.

        The centre of a correction at index i is the weighted mean waypoint of
        ``deformation.shape(i)`` (for a window of w waypoints, roughly i + w/2;
        for the whole-trajectory form, near i). Indices run over
        [0, deformation.last_index], so a peak near the goal gets the last index.
        Ties go to the smaller index.
        """
        xi = _trajectory(xi, self.dof)
        if xi.shape[0] != deformation.n_waypoints:
            raise ShapeError(
                f"xi: expected {deformation.n_waypoints} waypoints (as the Deformation), "
                f"got {xi.shape[0]}"
            )
        peak = int(np.argmax(self.waypoint_costs(xi)))
        t = np.arange(deformation.n_waypoints)
        best, best_gap = 0, np.inf
        for i in range(deformation.last_index + 1):
            w = np.abs(deformation.shape(i))
            gap = abs(float(w @ t / w.sum()) - peak)
            if gap < best_gap - 1e-12:
                best, best_gap = i, gap
        return best

    def feature_at(self, xi, deformation: Deformation, index: int) -> str:
        """The feature a one-feature-at-a-time human corrects for at `index`
        (the paper's Assumption 1): the one with the largest weighted cost on
        the waypoints the push moves."""
        w = np.abs(np.asarray(deformation.shape(index)))
        cost = w @ self.feature_set.waypoint_values(_trajectory(xi, self.dof)) * self.theta
        return self.names[int(np.argmax(cost))]

    def _basis(self, q: np.ndarray) -> Optional[np.ndarray]:
        if self.push == "torque":
            return None
        return self._robot.jacobian(q)[:3].T

    def _theta_for(self, features: Optional[Sequence[str]]) -> np.ndarray:
        if features is None:
            return self.theta
        if isinstance(features, str):
            features = [features]
        keep = np.zeros(len(self.names), dtype=bool)
        for name in features:
            if name not in self.names:
                raise UnknownNameError(f"unknown feature '{name}' (features: {self.names})")
            keep[self.names.index(name)] = True
        return np.where(keep, self.theta, 0.0)

    def correct(
        self,
        xi,
        deformation: Deformation,
        index: Optional[int] = None,
        features: Optional[Sequence[str]] = None,
        *,
        check: bool = True,
    ) -> Push:
        """The human's push on trajectory xi (T, dof).

        ``index`` defaults to :meth:`choose_index`. ``features`` restricts the
        correction to those features (one feature at a time, Assumption 1 of
        the paper): only their weights count in the objective. A human made
        with ``one_feature_at_a_time`` picks :meth:`feature_at` when
        ``features`` is None. With
        ``rationality`` set, the push is a Laplace-approximation sample around
        the optimum (module doc). Raises ConvergenceError when the solve does
        not converge, unless ``check=False`` (then the push is the solver's
        last iterate and ``status`` says why it is not an optimum).
        """
        xi = _trajectory(xi, self.dof)
        if index is None:
            index = self.choose_index(xi, deformation)
        index = _count("index", index, 0)
        if index > deformation.last_index:
            raise ParameterError(
                f"index: {index} is beyond the deformation's last index {deformation.last_index}"
            )
        if features is None and self.one_feature_at_a_time:
            features = [self.feature_at(xi, deformation, index)]
        theta = self._theta_for(features)
        basis = self._basis(xi[index])
        c = human_correction(
            self.feature_set, theta, xi, deformation, index, effort=self.effort, basis=basis
        )
        if check:
            c.check()
        z = np.array(c.z)
        if self.rationality is not None:
            z = _laplace_sample(self.rng, z, self.rationality * np.asarray(c.hessian))
        u = z if basis is None else basis @ z
        xi_h = deformation.apply(xi, u, index)
        return Push(
            index=index,
            u=np.asarray(u, dtype=float),
            force=None if basis is None else z,
            cost_before=self.true_cost(xi),
            cost_after=self.true_cost(xi_h),
            status=c.status,
            xi_h=xi_h,
        )

    # ------------------------------------------------------------ demonstrations

    def demonstrate(
        self,
        start,
        goal,
        n_waypoints: int,
        plan_fn: PlanFn,
        n: int = 1,
        *,
        deformation: Optional[Deformation] = None,
        bumps: int = 3,
    ) -> list:
        """``n`` demonstrations (each (n_waypoints, dof)) from start to goal for
        offline IRL.

        ``plan_fn(feature_set, theta, start, goal, n_waypoints) -> (T, dof)`` is
        called once with the human's feature set and weights (theta in
        ``feature_set.names`` order): the human's optimal trajectory. A
        perfectly rational human returns copies of it. With ``rationality``
        set, each demonstration is that plan bent by ``bumps`` smooth random
        deformations: at a uniformly random index, a joint-space push is drawn
        from the Laplace approximation of exp(-beta_H c(u)) (module doc; the
        effort term plays the role of the cost of deviating), applied with
        ``deformation`` (default: a window of about T/4 waypoints, mu = 0.05,
        which keeps start and goal fixed), one bump after the other.
        """
        n = _count("n", n, 1, MAX_DEMONSTRATIONS)
        bumps = _count("bumps", bumps, 1)
        n_waypoints = _count("n_waypoints", n_waypoints, 2)
        start = np.asarray(start, dtype=float)
        goal = np.asarray(goal, dtype=float)
        for name, q in (("start", start), ("goal", goal)):
            if q.shape != (self.dof,):
                raise ShapeError(f"{name}: expected shape ({self.dof},), got {q.shape}")
        plan = _trajectory(
            plan_fn(self.feature_set, self.theta.copy(), start, goal, n_waypoints),
            self.dof,
            "plan_fn result",
        )
        if plan.shape[0] != n_waypoints:
            raise ShapeError(
                f"plan_fn result: expected {n_waypoints} waypoints, got {plan.shape[0]}"
            )
        if self.rationality is None:
            return [plan.copy() for _ in range(n)]
        if deformation is None:
            window = min(n_waypoints - 2, max(1, round(n_waypoints / 4)))
            deformation = Deformation(n_waypoints, 0.05, window=window)
        demos = []
        for _ in range(n):
            xi = plan.copy()
            for _ in range(bumps):
                index = int(self.rng.integers(0, deformation.last_index + 1))
                c = human_correction(
                    self.feature_set, self.theta, xi, deformation, index, effort=self.effort
                ).check()
                u = _laplace_sample(
                    self.rng, np.array(c.z), self.rationality * np.asarray(c.hessian)
                )
                xi = deformation.apply(xi, u, index)
            demos.append(xi)
        return demos

    # ------------------------------------------------------------ feature traces

    def _feature_value_and_gradient(self, i: int, q: np.ndarray):
        values, grads = self.feature_set.gradients(q[None, :])
        return float(values[0, i]), grads[0, i]

    def feature_traces(
        self,
        feature: str,
        n_traces: int,
        n_steps: int,
        robot: Robot,
        seed_q,
        *,
        spread: float = 0.5,
        step: float = 0.05,
        candidates: int = 32,
        start: str = "best",
        end_fraction: float = 0.0,
        wander: float = 0.0,
    ) -> list:
        """FERL-style traces for learning a feature the robot lacks.

        Direction convention (as in FERL, Bobu et al.): each trace goes from a
        HIGH value of the true feature to a LOW one. A trace is an array
        (L, dof) of raw joint configurations, L <= n_steps, along which the
        human's true ``feature`` strictly decreases: trace[0] is where the
        feature is highest.

        Each trace starts at the configuration with the highest feature value
        among ``candidates`` random draws ``seed_q + spread * N(0, I)`` clipped
        into ``robot``'s joint limits, then follows normalised gradient descent
        of the feature (steps of at most ``step`` rad, halved until the value
        drops, kept inside the limits). A trace ends early when the feature
        stops decreasing (a flat region or a minimum). The feature is evaluated
        by the human's FeatureSet (true object positions); segment features
        (efficiency) are not functions of one configuration and are refused.

        With ``start="top"`` the human first climbs (unrecorded) from that
        draw to a local maximum of the feature, so that every trace starts
        equally high; ``end_fraction`` > 0 ends a trace once the value falls
        to that fraction of its start, so that traces end equally low: the
        two assumptions of FERL's equivalence pairs (``equal_ends``), and
        traces that stay where the feature changes rather than running on
        through a flat region it does not rank. ``wander`` mixes a random
        direction of that relative size into each descent step, so that
        traces vary in what the feature does not depend on.
        """
        if feature not in self.names:
            raise UnknownNameError(f"unknown feature '{feature}' (features: {self.names})")
        i = self.names.index(feature)
        n_traces = _count("n_traces", n_traces, 1)
        n_steps = _count("n_steps", n_steps, 2)
        candidates = _count("candidates", candidates, 1)
        spread = _positive("spread", spread)
        step = _positive("step", step)
        if start not in ("best", "top"):
            raise ParameterError(f"start: expected 'best' or 'top', got {start!r}")
        end_fraction = float(end_fraction)
        if not 0.0 <= end_fraction < 1.0:
            raise ParameterError(f"end_fraction: expected a value in [0, 1), got {end_fraction}")
        wander = float(wander)
        if not (np.isfinite(wander) and wander >= 0.0):
            raise ParameterError(f"wander: expected a finite value >= 0, got {wander}")
        if robot.dof != self.dof:
            raise ShapeError(
                f"robot: expected {self.dof} joints (as the FeatureSet), got {robot.dof}"
            )
        seed_q = np.asarray(seed_q, dtype=float)
        if seed_q.shape != (self.dof,):
            raise ShapeError(f"seed_q: expected shape ({self.dof},), got {seed_q.shape}")
        if not np.all(np.isfinite(seed_q)):
            raise NonFiniteError("seed_q: contains a non-finite value (NaN or infinity)")
        if self.feature_set.features[i].is_segment:
            raise ParameterError(f"feature '{feature}' is a segment feature; it has no traces")
        limits = robot.joint_limits()
        lo = np.where(np.isfinite(limits[:, 0]), limits[:, 0], seed_q - np.pi)
        hi = np.where(np.isfinite(limits[:, 1]), limits[:, 1], seed_q + np.pi)

        traces = []
        attempts = 0
        while len(traces) < n_traces:
            attempts += 1
            if attempts > 10 * n_traces:
                raise ParameterError(
                    f"feature '{feature}' is flat around seed_q: no trace could descend it "
                    "(move seed_q or increase spread)"
                )
            starts = np.clip(
                seed_q + spread * self.rng.standard_normal((candidates, self.dof)), lo, hi
            )
            values = [self._feature_value_and_gradient(i, q)[0] for q in starts]
            q = starts[int(np.argmax(values))]
            value, grad = self._feature_value_and_gradient(i, q)
            if start == "top":
                q, value, grad = self._climb(i, q, value, grad, step, lo, hi)
            top = value
            trace = [q]
            while len(trace) < n_steps and value > end_fraction * top:
                g = np.linalg.norm(grad)
                if not g > 1e-12:
                    break
                direction = -grad / g
                if wander > 0.0:
                    direction = direction + wander * self.rng.standard_normal(self.dof) / np.sqrt(
                        self.dof
                    )
                    direction /= np.linalg.norm(direction)
                alpha, moved = step, False
                for _ in range(30):
                    q_new = np.clip(q + alpha * direction, lo, hi)
                    v_new, g_new = self._feature_value_and_gradient(i, q_new)
                    if v_new < value:
                        moved = True
                        break
                    alpha *= 0.5
                if not moved:
                    break
                q, value, grad = q_new, v_new, g_new
                trace.append(q)
            if len(trace) >= 2:
                traces.append(np.array(trace))
        return traces

    def _climb(self, i, q, value, grad, step, lo, hi, max_steps: int = 300):
        """Normalised gradient ascent of feature i to where it stops rising."""
        for _ in range(max_steps):
            g = np.linalg.norm(grad)
            if not g > 1e-12:
                break
            alpha = step
            for _ in range(20):
                q_new = np.clip(q + alpha * grad / g, lo, hi)
                v_new, g_new = self._feature_value_and_gradient(i, q_new)
                if v_new > value:
                    break
                alpha *= 0.5
            else:
                break
            rise = v_new - value
            q, value, grad = q_new, v_new, g_new
            if rise < 1e-5 * max(abs(value), 1e-12):
                break
        return q, value, grad

    def __repr__(self) -> str:
        theta = dict(zip(self.names, map(float, self.theta)))
        return (
            f"SimulatedHuman(theta={theta}, effort={self.effort}, "
            f"rationality={self.rationality}, push='{self.push}')"
        )


__all__ = ["PlanFn", "Push", "SimulatedHuman"]
