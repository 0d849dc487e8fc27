"""The end-to-end example behind `corrigible example`: the detect-and-update
step of Algorithm 1 on real Panda kinematics.

A human pushes the arm with a Cartesian force at one waypoint; the push is the
joint torque J^T F a torque-sensing arm would feel. The robot deforms its
trajectory, finds the smallest correction u* its own features could explain the
same change with, turns the gap into a confidence beta-hat and updates its
weights with the confidence-weighted rule. One push is about a feature the robot
has (keep away from the vase); the other about one it lacks (keep the cup low).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import confidence_detail
from . import features as F
from ._core import Deformation, FeatureSet, Robot, optimal_correction, update_weights
from .diagnosis import ShareModel
from .explain import explained_shares, push_basis

#: The scene: Panda moving a cup across the table, past a laptop and a vase.
OBJECTS = {"laptop": [0.55, -0.15, 0.10], "vase": [0.48, 0.22, 0.25]}
START = [0.35, 0.45, 0.30]
GOAL = [0.62, -0.35, 0.30]
WAYPOINTS = 20
MU = 0.05
WINDOW = 5
LAMBDA = 0.1  # effort weight for pushes of tens of N (torques of ~10 Nm)
ALPHA = 0.5


@dataclass
class CaseResult:
    name: str
    index: int
    force: list
    u_h_norm: float
    u_star_norm: float
    status: str
    beta: float
    beta_kind: str
    gamma: float
    phi_r: dict
    phi_h: dict
    theta_before: dict
    theta_after: dict
    extra: dict = field(default_factory=dict)
    #: The explained share (corrigible.explain) of the feature that explains the
    #: push best, and its name: the scale-free reading of the same push.
    share: float = 0.0
    explained_by: str | None = None


def build_scene():
    robot = Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
    down = np.diag([1.0, -1.0, -1.0])  # gripper pointing at the table
    seed = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    start = robot.ik(START, seed, orientation=down)
    goal = robot.ik(GOAL, start, orientation=down)
    xi_r = np.linspace(start, goal, WAYPOINTS)
    learner = FeatureSet(
        robot,
        [F.Proximity("laptop", "laptop", 0.15), F.Proximity("vase", "vase", 0.15)],
        OBJECTS,
    )
    return robot, xi_r, learner


def push(robot: Robot, q: np.ndarray, force) -> np.ndarray:
    """The joint torque J^T F that a force F at the end effector produces."""
    return robot.jacobian(q)[:3].T @ np.asarray(force, float)


def run_case(name: str, robot, xi_r, learner, deform, index: int, force) -> CaseResult:
    u_h = push(robot, xi_r[index], force)
    xi_h = deform.apply(xi_r, u_h, index)
    phi_r, phi_h = learner.phi(xi_r), learner.phi(xi_h)
    c = optimal_correction(learner, xi_r, phi_h, deform, index)
    if not c.converged:
        # A non-converged u* is no answer: report it and learn nothing.
        beta, kind, gamma, theta_after = float("nan"), "unsolved", 0.0, np.ones(len(learner))
    else:
        beta, kind = confidence_detail(u_h, c.u, LAMBDA)
        theta_after, gamma = update_weights(
            np.ones(len(learner)), phi_h, phi_r, alpha=ALPHA, beta=beta
        )
    names = learner.names
    model = ShareModel()
    shares = explained_shares(learner, xi_r, u_h, deform, index, push_basis(robot, xi_r[index]))
    best = max(shares.features, key=lambda f: f.share if model.touched(f) else -1.0)
    return CaseResult(
        name=name,
        index=index,
        force=list(map(float, force)),
        u_h_norm=float(np.linalg.norm(u_h)),
        u_star_norm=float(np.linalg.norm(c.u)),
        status=c.status,
        beta=float(beta),
        beta_kind=kind,
        gamma=float(gamma),
        phi_r=dict(zip(names, map(float, phi_r))),
        phi_h=dict(zip(names, map(float, phi_h))),
        theta_before=dict.fromkeys(names, 1.0),
        theta_after=dict(zip(names, map(float, theta_after))),
        share=best.share if model.touched(best) else 0.0,
        explained_by=best.name if model.explains(best) else None,
    )


def run() -> list[CaseResult]:
    robot, xi_r, learner = build_scene()
    deform = Deformation(WAYPOINTS, MU, window=WINDOW)
    # The waypoint nearest the vase, and a push straight away from it.
    ee = np.array([robot.fk(q) for q in xi_r[: deform.last_index + 1]])
    vase = np.array(OBJECTS["vase"])
    i_vase = int(np.argmin(np.linalg.norm(ee - vase, axis=1)))
    away = ee[i_vase] - vase
    away[2] = 0.0
    away = 30.0 * away / np.linalg.norm(away)
    return [
        run_case(
            "away from the vase (a feature the robot has)",
            robot,
            xi_r,
            learner,
            deform,
            i_vase,
            away,
        ),
        run_case(
            "keep the cup low (a feature the robot lacks)",
            robot,
            xi_r,
            learner,
            deform,
            3,
            [0.0, 0.0, -30.0],
        ),
    ]


def format_report(results: list[CaseResult]) -> str:
    lines = [
        "Algorithm 1 (detect and update) on the Panda, features: laptop, vase proximity",
        f"T = {WAYPOINTS} waypoints, mu = {MU}, window = {WINDOW}, "
        f"lambda = {LAMBDA}, alpha = {ALPHA}",
        "",
    ]
    for r in results:
        lines.append(
            f"push: {r.name}, at waypoint {r.index}, force {np.round(r.force, 2).tolist()} N"
        )
        lines.append(f"  ||u_H|| = {r.u_h_norm:.4f}   ||u*|| = {r.u_star_norm:.4f}   u* {r.status}")
        lines.append(f"  beta-hat = {r.beta:.4g} ({r.beta_kind})   Gamma = {r.gamma:.4f}")
        lines.append(
            f"  explained share = {r.share:.3f}: "
            + (f"explained by {r.explained_by}" if r.explained_by else "no feature explains it")
        )
        lines.append(
            f"  {'feature':<8} {'Phi(xi_R)':>10} {'Phi(xi_H)':>10} {'theta':>7} -> {'theta':<7}"
        )
        for n in r.phi_r:
            lines.append(
                f"  {n:<8} {r.phi_r[n]:>10.4f} {r.phi_h[n]:>10.4f} {r.theta_before[n]:>7.3f} -> "
                f"{r.theta_after[n]:<7.3f}"
            )
        lines.append("")
    return "\n".join(lines)
