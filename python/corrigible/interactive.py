"""An interactive session that learns: each push felt in the simulator (a mouse
drag in the GUI, or a scripted force headless) runs Algorithm 1 with Algorithm 2's
diagnosis on the robot's plan, and the arm goes on along the replan.

``Session.on_push`` is what :meth:`corrigible.sim.Scene.gui_loop` calls when a push
has come and gone; the GUI and the headless tests go through it alike. Each step is
printed unbuffered and, in the GUI, shown as debug text with the replan drawn.

The mouse: a left drag on the arm pulls the grabbed point with a spring capped
at :data:`corrigible.sim.MAX_DRAG_FORCE` (30 N), applied as an external force
before each step, so the sensed u_H is J^T F of a force of known size
(PyBullet's own picking, a constraint of ~115 Nm at the joints, is off).

The keys (:data:`KEY_MAP`, printed at the start and shown in the window), read by
:class:`Controls` from getKeyboardEvents() and applied by :meth:`Session.on_keys`:
``n`` selects the next object, the arrow keys or ``i``/``k``, ``j``/``l`` move it
by :data:`OBJECT_STEP` along world x and y and ``u``/``o`` along z
(:meth:`Session.move_object`: the body in PyBullet, and what the diagnoser and
the planner see now, while the robot's features stay where training saw it, so
the next push near it can be diagnosed "misaligned"), ``r`` resets the robot and
the objects to the scenario's start (:meth:`Session.reset`), ``q`` quits.

A push during which the arm touched the table or an object, or a joint sat at a
limit (``scene.last_push_sensing``, set by gui_loop), is reported and not learned
from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .errors import ParameterError, UnknownNameError
from .loop import _update_with
from .runner import appearance, make_learner
from .scenario import Scenario, endpoints
from .sim import MAX_DRAG_FORCE

__all__ = ["KEY_MAP", "OBJECT_STEP", "Controls", "Session", "Step"]

#: m per key press: fine enough to place an object beside the path, coarse
#: enough that ten presses take it clear of a proximity feature's sigma (0.1 m).
OBJECT_STEP = 0.02

# getKeyboardEvents() codes and flags (pybullet's B3G_* and KEY_* constants, here so
# that the key handling needs no PyBullet).
B3G_LEFT_ARROW, B3G_RIGHT_ARROW, B3G_UP_ARROW, B3G_DOWN_ARROW = 65295, 65296, 65297, 65298
KEY_WAS_TRIGGERED = 2

#: key -> (x, y, z) direction of a move, world axes: x away from the arm's base,
#: y to its left, z up.
MOVES = {
    B3G_UP_ARROW: (1, 0, 0),
    ord("i"): (1, 0, 0),
    B3G_DOWN_ARROW: (-1, 0, 0),
    ord("k"): (-1, 0, 0),
    B3G_LEFT_ARROW: (0, 1, 0),
    ord("j"): (0, 1, 0),
    B3G_RIGHT_ARROW: (0, -1, 0),
    ord("l"): (0, -1, 0),
    ord("u"): (0, 0, 1),
    ord("o"): (0, 0, -1),
}
SELECT, RESET, QUIT = ord("n"), ord("r"), ord("q")

#: What the keys do, as printed at the start and shown in the window.
KEY_MAP = (
    f"left drag on the arm: push it (a spring, at most {MAX_DRAG_FORCE:.0f} N); "
    "Ctrl + drag: turn the camera",
    "n: select the next object",
    f"arrows or i/k, j/l: move it {OBJECT_STEP * 100:.0f} cm along x, y; u/o: up, down",
    "r: reset the robot and the objects to the scenario's start",
    "q: quit",
)


class Controls:
    """The key handling, pure: ``controls(keys)`` takes getKeyboardEvents()' dict
    {key code: state flags} and returns the actions its newly pressed keys ask
    for, in key order: ("select", name), ("move", name, delta (3,) m),
    ("reset",), ("quit",). A move applies to the selected object (the first
    one until ``n`` is pressed)."""

    def __init__(self, objects, step: float = OBJECT_STEP):
        self.objects = list(objects)
        if not (np.isfinite(step) and step > 0):
            raise ParameterError(f"Controls: step must be positive, got {step}")
        self.step = float(step)
        self.selected = 0

    @property
    def selected_name(self) -> str | None:
        return self.objects[self.selected] if self.objects else None

    def __call__(self, keys: dict) -> list[tuple]:
        out: list[tuple] = []
        for key, state in keys.items():
            if not int(state) & KEY_WAS_TRIGGERED:
                continue  # held or released: one action per press
            if key == QUIT:
                out.append(("quit",))
            elif key == RESET:
                out.append(("reset",))
            elif key == SELECT and self.objects:
                self.selected = (self.selected + 1) % len(self.objects)
                out.append(("select", self.selected_name))
            elif key in MOVES and self.objects:
                delta = self.step * np.array(MOVES[key], float)
                out.append(("move", self.selected_name, delta))
        return out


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
        self.scenario, self.scene = scenario, scene
        self.out = out or (lambda s: print(s, flush=True))
        self.start, self.goal = endpoints(scenario, scene.robot)
        self.controls = Controls([o.name for o in scenario.objects])
        self.steps: list[Step] = []
        self.rejected: list[dict] = []
        self._shown: list[int] = []
        self._keys_shown: list[int] = []
        self._begin()

    def _begin(self) -> None:
        """The robot as the scenario starts it: its learner (features, weights,
        collision scene), the diagnoser (no teacher: a missing feature stays
        missing), the plan, and the objects where the scenario puts them now."""
        from .repair import Diagnoser

        scenario, robot = self.scenario, self.scene.robot
        #: Where each object stands now (what the diagnoser and the planner see).
        self.positions = {n: np.asarray(p, float) for n, p in scenario.positions("test").items()}
        for name, pos in self.positions.items():
            if name in self.scene.object_names:
                self.scene.move_object(name, pos)
        self.learner = make_learner(scenario, robot)
        plan = self.learner.plan(self.start, self.goal, scenario.waypoints)
        self.xi = plan.xi
        self.diagnoser = Diagnoser(
            dict(self.positions),
            push=scenario.human_push,
            identities_known=scenario.learner_identities == "known",
            appearance=appearance(scenario),
            # Every drag is acted on: a mouse rarely repeats a push at one
            # waypoint, which pooling (Diagnoser.max_pooled) waits for.
            max_pooled=1,
        )
        self.history: list = []
        self._show(plan.status)

    def move_object(self, name: str, delta) -> np.ndarray:
        """Move object `name` by `delta` (3,) m: its body in the scene, and where
        the diagnoser and the planner see it now (the robot's features stay where
        training saw it, so a push about it can now be diagnosed misaligned).
        Replans around it and returns the plan."""
        if name not in self.positions:
            raise UnknownNameError(
                f"no object named '{name}' in scenario '{self.scenario.name}' "
                f"(objects: {list(self.positions)})"
            )
        d = np.asarray(delta, float)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise ParameterError(f"move_object: delta must be 3 finite numbers, got {delta!r}")
        pos = self.positions[name] + d
        self.positions[name] = pos
        self.scene.move_object(name, pos)
        self.diagnoser.objects_now[name] = pos.copy()
        self._update_collision()
        plan = self.learner.plan(self.start, self.goal, self.scenario.waypoints, seed=self.xi)
        self.xi = plan.xi
        self.out(f"moved {name} to {np.round(pos, 3).tolist()}; replan {plan.status}")
        self._show(plan.status, f"{name} at {np.round(pos, 2).tolist()}")
        return self.xi

    def _update_collision(self) -> None:
        """The learner's collision scene with the objects where they stand now."""
        if self.learner.collision is None:
            return
        from ._core import CollisionScene
        from ._paths import resolve_urdf
        from .collision import obstacles

        sc = self.scenario
        obs = [
            (n, shape, self.positions.get(n, center), size)
            for n, shape, center, size in obstacles(sc, "test")
        ]
        self.learner.collision = CollisionScene(
            self.scene.robot,
            resolve_urdf(sc.urdf),
            obs,
            margin=sc.margin,
            joint_margin=sc.joint_margin,
        )

    def reset(self) -> np.ndarray:
        """The robot back to the scenario's start (weights, features, the
        diagnoser's memory, the plan) and the objects to the scenario's
        positions; returns the plan. The log (`steps`, `rejected`) is kept."""
        self._begin()
        weights = ", ".join(f"{n} {v:.3f}" for n, v in self.learner.theta_dict().items())
        self.out(f"reset: weights {weights}; objects where the scenario puts them")
        return self.xi

    def on_keys(self, keys: dict):
        """What gui_loop calls with getKeyboardEvents(): applies :class:`Controls`'
        actions; returns "quit", the new plan after a move or a reset, or None."""
        plan = None
        for action in self.controls(keys):
            if action[0] == "quit":
                self.out("quit")
                return "quit"
            if action[0] == "reset":
                plan = self.reset()
            elif action[0] == "select":
                at = np.round(self.positions[action[1]], 3).tolist()
                self.out(f"selected {action[1]} (at {at})")
            else:
                plan = self.move_object(action[1], action[2])
        return plan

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

    def show_keys(self) -> None:
        """Print :data:`KEY_MAP` (unbuffered) and, in the GUI, show it in the window."""
        self.out("keys: " + " | ".join(KEY_MAP))
        scene = self.scene
        for i in self._keys_shown:
            scene._call(scene._p.removeUserDebugItem, i)
        self._keys_shown = []
        if scene.gui:
            for k, line in enumerate(KEY_MAP):
                at = [0.2, -0.6, 0.95 - 0.05 * k]
                self._keys_shown.append(
                    scene._call(scene._p.addUserDebugText, line, at, [0.2, 0.2, 0.2], 1.0)
                )

    def run(
        self,
        seconds_per_segment: float = 0.2,
        max_loops: int | None = None,
        events: Callable[[], tuple[dict, list]] | None = None,
    ) -> np.ndarray:
        """Repeat the plan in the scene, learning from every push, until the window
        is closed, `q` is pressed (or `max_loops` passes); returns the last plan.
        `events` replaces the viewer's (keyboard, mouse) events (headless tests)."""
        self.show_keys()
        return self.scene.gui_loop(
            self.xi,
            self.on_push,
            seconds_per_segment,
            max_loops=max_loops,
            on_keys=self.on_keys,
            events=events,
            push=self.scenario.human_push,
        )
