"""Algorithm 1 of the paper: the online correctional-learning loop.

The robot plans with its weights; the human pushes; the robot deforms its plan
by the push, finds the smallest correction u* its own features could explain
the same change with, turns the gap into a confidence beta-hat, updates its
weights in proportion to P(E = 1 | beta-hat), and replans. When beta-hat says
the correction is probably not explained (P(E = 1 | beta) < 1/2, from the
relevance model, not a constant here), the `on_low_confidence` hook runs:
that is where Algorithm 2 (diagnose and repair) plugs in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Optional

import numpy as np

from ._core import (
    CollisionScene,
    Correction,
    Deformation,
    FeatureSet,
    RelevanceModel,
    confidence_detail,
    explain_push,
    update_weights,
)
from .errors import ConvergenceError, NonFiniteError, ParameterError, ShapeError

if TYPE_CHECKING:
    from .repair import Diagnoser


@dataclass
class Detection:
    """What the robot makes of one push (the 'detect misalignment' box of Algorithm 1)."""

    index: int
    u_h: np.ndarray
    phi_r: np.ndarray
    phi_h: np.ndarray
    u_star: Correction
    beta: float
    beta_kind: str
    p_relevant: float

    @property
    def explained(self) -> bool:
        return self.p_relevant >= 0.5


@dataclass
class CorrectionRecord:
    """One pass of the loop, for reports and JSON."""

    index: int
    force: list | None
    u_h_norm: float
    u_star_norm: float
    u_star_status: str
    beta: float
    beta_kind: str
    gamma: float
    phi_r: dict
    phi_h: dict
    theta_before: dict
    theta_after: dict
    true_cost_before: float
    true_cost_after: float
    plan_status: str
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "index": self.index,
            "force": self.force,
            "u_h_norm": self.u_h_norm,
            "u_star_norm": self.u_star_norm,
            "u_star_status": self.u_star_status,
            "beta": self.beta,
            "beta_kind": self.beta_kind,
            "gamma": self.gamma,
            "phi_r": self.phi_r,
            "phi_h": self.phi_h,
            "theta_before": self.theta_before,
            "theta_after": self.theta_after,
            "true_cost_before": self.true_cost_before,
            "true_cost_after": self.true_cost_after,
            "plan_status": self.plan_status,
            **self.extra,
        }


class Learner:
    """The robot's side: its features, weights, deformation model and update rule."""

    def __init__(
        self,
        feature_set: FeatureSet,
        theta,
        deformation: Deformation,
        *,
        alpha=0.5,
        effort: float = 1.0,
        k: float | None = None,
        relevance: RelevanceModel | None = None,
        smoothness: float = 1.0,
        theta_max: float = float("inf"),
        feature_tolerance: float = 1e-3,
        collision: CollisionScene | None = None,
    ):
        self.feature_set = feature_set
        self.theta = np.asarray(theta, dtype=float).copy()
        if self.theta.shape != (len(feature_set),):
            raise ShapeError(
                f"theta: expected {len(feature_set)} weights, got shape {self.theta.shape}"
            )
        if not np.all(np.isfinite(self.theta)):
            raise NonFiniteError("theta: contains a non-finite value (NaN or infinity)")
        for arg, v in (("effort", effort), ("smoothness", smoothness)):
            if not (np.isfinite(v) and v > 0):
                raise ParameterError(f"{arg}: must be positive and finite, got {v}")
        self.deformation = deformation
        self.alpha = alpha
        self.effort = effort
        self.k = k
        if relevance is not None and not isinstance(relevance, RelevanceModel):
            raise ParameterError(
                f"relevance: must be a corrigible.RelevanceModel or None, got {relevance!r}"
            )
        self.relevance = relevance or RelevanceModel()
        self.smoothness = smoothness
        self.theta_max = theta_max
        self.feature_tolerance = feature_tolerance
        #: What plans keep clear of (corrigible.collision); None: no obstacles.
        self.collision = collision

    @property
    def names(self) -> list[str]:
        return self.feature_set.names

    def theta_dict(self, theta=None) -> dict:
        t = self.theta if theta is None else theta
        return dict(zip(self.names, map(float, t)))

    def plan(self, start, goal, n_waypoints: int, seed=None):
        """xi_R = argmin theta^T Phi(xi) + smoothness. Raises ConvergenceError if the
        optimizer failed outright; a plan that hit its iteration limit is returned
        with its status (it meets start, goal and limits, it is just not optimal)."""
        from . import plan as _plan

        p = _plan(
            self.feature_set,
            self.theta,
            start,
            goal,
            n_waypoints,
            seed,
            smoothness=self.smoothness,
            collision=self.collision,
        )
        if p.status == "failed":
            raise ConvergenceError(f"the planner failed: {p!r}")
        return p

    def clearance(self, xi) -> dict | None:
        """xi's closest approach to the obstacles (CollisionScene.clearance), None
        without a collision scene."""
        if self.collision is None:
            return None
        return self.collision.clearance(self.feature_set.robot, xi)

    def detect(
        self, xi_r: np.ndarray, u_h: np.ndarray, index: int, feature_set: FeatureSet | None = None
    ) -> Detection:
        """u_H* over all features, beta-hat and P(E = 1 | beta-hat) for one push."""
        fs = feature_set or self.feature_set
        # The features the push changed, and u* for them (solved from u_H, which
        # meets them, so never longer than the push): corrigible.explain_push,
        # which batch_detect runs too.
        c, _, phi_r, phi_h = explain_push(
            fs, xi_r, u_h, self.deformation, index, feature_tolerance=self.feature_tolerance
        )
        if c.converged:
            beta, kind = confidence_detail(u_h, c.u, self.effort, self.k)
            p = self.relevance.p_relevant(beta)
        else:
            # No u* means no explanation we can vouch for: treat as unexplained.
            beta, kind, p = 0.0, f"unsolved ({c.status})", 0.0
        return Detection(index, np.asarray(u_h, float), phi_r, phi_h, c, float(beta), kind, p)

    def update(self, d: Detection) -> tuple[np.ndarray, float]:
        """The confidence-weighted rule (eq. 10-11); returns (new theta, Gamma)."""
        if not d.u_star.converged:
            return self.theta.copy(), 0.0
        theta, gamma = update_weights(
            self.theta,
            d.phi_h,
            d.phi_r,
            alpha=self.alpha,
            beta=d.beta,
            model=self.relevance,
            theta_max=self.theta_max,
        )
        return theta, gamma


LowConfidenceHook = Callable[[Learner, Detection, dict], Optional[Detection]]


def _update_with(learner: Learner, d: Detection, gamma: float) -> tuple[np.ndarray, float]:
    """theta <- theta - alpha Gamma (Phi(xi_H) - Phi(xi_R)) with a given Gamma
    (the diagnosis' confidence), clipped to [0, theta_max]."""
    theta, _ = update_weights(
        learner.theta,
        d.phi_h,
        d.phi_r,
        alpha=np.asarray(learner.alpha, float) * gamma,
        theta_max=learner.theta_max,
    )
    return theta, float(gamma)


@dataclass
class RunResult:
    corrections: list[CorrectionRecord]
    true_cost_before: float
    true_cost_after: float
    theta_before: dict
    theta_after: dict
    xi_before: np.ndarray
    xi_after: np.ndarray
    extra: dict = field(default_factory=dict)
    #: The learner as the run left it (features, weights, deformation): what
    #: ``corrigible.persist.save`` writes. Not part of the JSON.
    learner: Learner | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict:
        return {
            "corrections": [c.to_json() for c in self.corrections],
            "final": {
                "true_cost_before": self.true_cost_before,
                "true_cost_after": self.true_cost_after,
                "theta_before": self.theta_before,
                "theta_after": self.theta_after,
            },
            **self.extra,
        }


def algorithm1(
    learner: Learner,
    human,
    start,
    goal,
    n_waypoints: int,
    corrections: int,
    *,
    execute: Callable[[np.ndarray, Any], np.ndarray] | None = None,
    on_low_confidence: LowConfidenceHook | None = None,
    diagnoser: Diagnoser | None = None,
    progress: Callable[[str], None] | None = None,
    min_push: float = 1e-3,
) -> RunResult:
    """Run the loop for up to `corrections` pushes, or until the human stops.

    `human` is a SimulatedHuman (or anything with `choose_index`, `correct` and
    `true_cost`). `execute(xi, push)` runs the plan with the push in a simulator and
    returns the u_H the robot measured, or (u_H, sensing) with sensing a dict
    (corrigible.sim.Execution.sensing) whose "usable" False means the torques were
    not only the human's: that push is recorded in extra["rejected_pushes"] with
    its reasons and not learned from. Without `execute`, u_H is the human's exact push.

    With `diagnoser` (corrigible.repair.Diagnoser: Algorithm 2 decided by the
    explained share) every push is judged by it; the loop applies the outcome
    it returns (the repaired features and weights) and updates the weights with
    its Gamma. A "deferred" outcome (the diagnosis is not yet sure) keeps the
    plan and the weights, so the human's next push repeats this one; once a
    verdict settles on pooled pushes, the loop learns from their mean, once for
    each. `on_low_confidence` is the older hook, run only when beta-hat is
    low (the paper's trigger); give one or the other.
    """
    if diagnoser is not None and on_low_confidence is not None:
        raise ParameterError("give diagnoser or on_low_confidence, not both")
    say = progress or (lambda s: None)
    say("planning xi_R ...")
    plan = learner.plan(start, goal, n_waypoints)
    _say_clearance(say, "xi_R", plan)
    xi = xi0 = plan.xi
    first_plan = {"status": plan.status, "min_distance": plan.min_distance}
    theta0 = learner.theta_dict()
    cost0 = float(human.true_cost(xi))
    records: list[CorrectionRecord] = []
    rejected: list[dict] = []  # pushes whose torques were not (only) the human's
    history: list = []  # (xi_R, u_H, index) of every push, for replay after learning a feature
    for i in range(corrections):
        index = human.choose_index(xi, learner.deformation)
        push = human.correct(xi, learner.deformation, index=index)
        if np.linalg.norm(push.u) < min_push:
            say(f"correction {i + 1}: the human is satisfied, no push")
            break
        sensing = None
        out = execute(xi, push) if execute is not None else push.u
        if isinstance(out, tuple):  # (u_H, how it was told from the world)
            out, sensing = out
        u_h = np.asarray(out, dtype=float)
        if sensing is not None and not sensing.get("usable", True):
            # The torques are not (only) the human's: nothing is learned from them.
            say(
                f"correction {i + 1}: push at waypoint {index} not learned from: "
                + "; ".join(sensing["reasons"])
            )
            rejected.append(
                {
                    "index": int(index),
                    "force": None if push.force is None else [float(v) for v in push.force],
                    "u_h_norm": float(np.linalg.norm(u_h)),
                    "sensing": sensing,
                }
            )
            continue
        d = learner.detect(xi, u_h, index)
        say(
            f"correction {i + 1}: push at waypoint {index}, ||u_H|| = {np.linalg.norm(u_h):.3f}, "
            f"beta-hat = {d.beta:.4g}"
        )
        extra: dict = {} if sensing is None else {"sensing": sensing}
        # Is the human's corrected trajectory physically possible? (Learned from
        # all the same, as the paper's update does, but never silently.)
        xi_h_clear = learner.clearance(learner.deformation.apply(xi, u_h, index))
        if xi_h_clear is not None:
            extra["xi_h_clearance"] = xi_h_clear
            extra["xi_h_collides"] = not xi_h_clear["clear"]
            if not xi_h_clear["clear"]:
                say(
                    f"  warning: the deformed xi_H brings {xi_h_clear['link']} to "
                    f"{xi_h_clear['distance']:.3f} m of {xi_h_clear['obstacle']} (margin "
                    f"{xi_h_clear['margin']} m) at waypoint {xi_h_clear['at']:.1f}"
                )
        before = learner.theta.copy()
        names_before = learner.names
        deferred = False
        if diagnoser is not None:
            outcome = diagnoser(learner, xi, u_h, index, list(history))
            extra["beta_detected"] = d.beta
            extra.update(outcome.to_json())
            learner.feature_set, learner.theta = outcome.feature_set, outcome.theta
            pushes = outcome.pooled or [u_h]
            deferred = outcome.decision == "deferred"
            if deferred:
                n = outcome.info.get("pooled", 1)
                say(
                    f"  deferred: not yet sure what the push is about ({n} push(es) at this "
                    "waypoint); keeping the plan for the human to push again"
                )
            elif len(pushes) > 1 or outcome.realigned or outcome.added or outcome.learned:
                # Learner.detect itself: the paper's u* and beta-hat with the
                # repaired features and the pooled push, for the record.
                d = Learner.detect(learner, xi, np.mean(pushes, axis=0), index)
                say(f"  {outcome.decision}: beta-hat now {d.beta:.4g}")
            extra["beta_repaired"] = d.beta
            gamma = 0.0
            if not deferred:
                for u in pushes:  # each pooled push counts once, as its mean
                    history.append((xi, u, index))
                    learner.theta, gamma = _update_with(learner, d, outcome.gamma)
        else:
            if on_low_confidence is not None:
                extra["beta_detected"] = d.beta
                if d.explained:
                    extra["decision"] = "aligned"
                else:
                    context = {
                        "xi_r": xi,
                        "start": start,
                        "goal": goal,
                        "extra": extra,
                        "history": list(history),
                    }
                    repaired = on_low_confidence(learner, d, context)
                    if repaired is not None:
                        d = repaired
                        say(f"  repaired ({extra.get('decision')}): beta-hat now {d.beta:.4g}")
            history.append((xi, u_h, index))
            learner.theta, gamma = learner.update(d)
        cost_before = float(human.true_cost(xi))
        if not deferred:  # a deferred push changed nothing: the same plan stands
            say("replanning ...")
            plan = learner.plan(start, goal, n_waypoints, seed=xi)
            _say_clearance(say, "the replan", plan)
            if plan.min_distance is not None:
                extra["plan_min_distance"] = plan.min_distance
            xi = plan.xi
        records.append(
            CorrectionRecord(
                index=index,
                force=None if push.force is None else [float(v) for v in push.force],
                u_h_norm=float(np.linalg.norm(u_h)),
                u_star_norm=float(d.u_star.norm),
                u_star_status=d.u_star.status,
                beta=d.beta,
                beta_kind=d.beta_kind,
                gamma=float(gamma),
                phi_r=dict(zip(learner.names, map(float, d.phi_r))),
                phi_h=dict(zip(learner.names, map(float, d.phi_h))),
                theta_before=dict(zip(names_before, map(float, before))),
                theta_after=learner.theta_dict(),
                true_cost_before=cost_before,
                true_cost_after=float(human.true_cost(xi)),
                plan_status=plan.status,
                extra=extra,
            )
        )
    return RunResult(
        corrections=records,
        true_cost_before=cost0,
        true_cost_after=float(human.true_cost(xi)),
        theta_before=theta0,
        theta_after=learner.theta_dict(),
        xi_before=xi0,
        xi_after=xi,
        extra={"first_plan": first_plan, "rejected_pushes": rejected},
        learner=learner,
    )


def _say_clearance(say: Callable[[str], None], what: str, plan) -> None:
    if plan.status == "infeasible":
        say(
            f"  warning: {what} could not keep its collision margin: closest approach "
            f"{plan.min_distance:.3f} m (plan status 'infeasible')"
        )
