"""An interactive session that learns: each push felt in the simulator (a mouse
drag in the GUI, or a scripted force headless) runs Algorithm 1 with Algorithm 2's
diagnosis on the robot's plan, and the arm goes on along the replan.

``Session.on_push`` is what :meth:`corrigible.sim.Scene.gui_loop` calls when a push
has come and gone; the GUI and the headless tests go through it alike. Each step is
printed unbuffered and, in the GUI, shown as debug text with the replan drawn.

A push during which the arm touched the table or an object, or a joint sat at a
limit (``scene.last_push_sensing``, set by gui_loop), is reported and not learned
from. Not done yet (issue 12, item 3): turning the GUI mouse's pull into a capped
force before sensing, keys to move an object, reset and quit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .loop import _update_with
from .runner import appearance, make_learner
from .scenario import Scenario, endpoints

__all__ = ["Session", "Step"]


@dataclass
class Step:
    """One push as the session handled it."""

    index: int
    u_h: np.ndarray
    beta: float
    decision: str
    gamma: float
    theta_before: dict
    theta_after: dict
    plan_status: str
    plan_min_distance: float | None
    extra: dict = field(default_factory=dict)


class Session:
    """The robot of `scenario` in `scene` (corrigible.runner.make_scene): its learner
    with the scenario's features, weights and collision scene, its plan, and the
    diagnoser (no teacher: a missing feature stays missing)."""

    def __init__(self, scenario: Scenario, scene, out: Callable[[str], None] | None = None):
        from .repair import Diagnoser

        self.scenario, self.scene = scenario, scene
        self.out = out or (lambda s: print(s, flush=True))
        robot = scene.robot
        self.learner = make_learner(scenario, robot)
        self.start, self.goal = endpoints(scenario, robot)
        plan = self.learner.plan(self.start, self.goal, scenario.waypoints)
        self.xi = plan.xi
        self.diagnoser = Diagnoser(
            scenario.positions("test"),
            push=scenario.human_push,
            identities_known=scenario.learner_identities == "known",
            appearance=appearance(scenario),
        )
        self.history: list = []
        self.steps: list[Step] = []
        self.rejected: list[dict] = []
        self._shown: list[int] = []
        self._show(plan.status)

    def _show(self, status: str, text: str = "") -> None:
        for i in self._shown:
            self.scene._call(self.scene._p.removeUserDebugItem, i)
        self._shown = self.scene.draw_path(self.xi, (0.1, 0.7, 0.1), 3.0, f"plan ({status})")
        if text and self.scene.gui:
            self._shown.append(
                self.scene._call(
                    self.scene._p.addUserDebugText, text, [0.2, -0.6, 0.6], [0, 0, 0], 1.1
                )
            )

    def on_push(self, index: int, u_h) -> np.ndarray | None:
        """Algorithm 1 (detect, confidence-weighted update) and 2 (diagnose and
        repair) on the push `u_h` felt at waypoint `index`; returns the replan."""
        learner = self.learner
        u_h = np.asarray(u_h, float)
        sensing = getattr(self.scene, "last_push_sensing", None)
        if sensing is not None and not sensing["usable"]:
            self.rejected.append({"index": int(index), "sensing": sensing})
            self.out(f"push at waypoint {index} not learned from: " + "; ".join(sensing["reasons"]))
            return None
        if index > learner.deformation.last_index:
            self.out(f"push at waypoint {index}: too close to the goal to deform the plan")
            return None
        d = learner.detect(self.xi, u_h, index)
        before = learner.theta_dict()
        outcome = self.diagnoser(learner, self.xi, u_h, index, list(self.history))
        learner.feature_set, learner.theta = outcome.feature_set, outcome.theta
        if outcome.realigned or outcome.added or outcome.learned:
            d = learner.detect(self.xi, u_h, index)
        self.history.append((self.xi, u_h, index))
        learner.theta, gamma = _update_with(learner, d, outcome.gamma)
        plan = learner.plan(self.start, self.goal, self.scenario.waypoints, seed=self.xi)
        self.xi = plan.xi
        step = Step(
            index=int(index),
            u_h=u_h,
            beta=float(d.beta),
            decision=outcome.decision,
            gamma=float(gamma),
            theta_before=before,
            theta_after=learner.theta_dict(),
            plan_status=plan.status,
            plan_min_distance=plan.min_distance,
            extra=outcome.to_json(),
        )
        self.steps.append(step)
        weights = ", ".join(f"{n} {v:.3f}" for n, v in step.theta_after.items())
        text = (
            f"push at waypoint {index}: |u_H| = {np.linalg.norm(u_h):.2f} Nm, "
            f"beta-hat {step.beta:.3g}, {step.decision}, Gamma {step.gamma:.3f}; "
            f"weights {weights}; replan {plan.status}"
        )
        self.out(text)
        self._show(plan.status, text)
        return self.xi

    def run(self, seconds_per_segment: float = 0.2, max_loops: int | None = None) -> np.ndarray:
        """Repeat the plan in the scene, learning from every push, until the window
        is closed (or `max_loops` passes); returns the last plan."""
        return self.scene.gui_loop(self.xi, self.on_push, seconds_per_segment, max_loops=max_loops)
