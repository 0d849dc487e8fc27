"""Your own arm and task: the arm of arm.urdf, the task of task.toml, two ways.

Run from anywhere: python docs/examples/own_arm.py (tests/test_docs.py runs it).
"""

from pathlib import Path

import corrigible as cg
import numpy as np
from corrigible import scenario
from corrigible.loop import Learner, algorithm1
from corrigible.runner import run_scenario

HERE = Path(__file__).resolve().parent

# 1. The arm: any serial chain in a URDF, up to the end-effector link.
robot = cg.Robot.from_urdf(HERE / "arm.urdf", "tool")
print(robot.dof, "joints:", robot.joint_names)

# 2. The whole experiment from the scenario file (Algorithm 1, the human's exact
#    pushes; simulate=True would run them in PyBullet, which needs inertial tags).
task = scenario.load(HERE / "task.toml")
task.urdf = str(HERE / task.urdf)  # a relative URDF path is read from the working directory
result = run_scenario(task, simulate=False)
for i, c in enumerate(result.corrections):
    print(
        f"correction {i}: |u_H| {c.u_h_norm:.2f} Nm, beta-hat {c.beta:.3g}, theta {c.theta_after}"
    )
print("true cost", round(result.true_cost_before, 3), "->", round(result.true_cost_after, 3))

# 3. The same loop by hand: the robot's features and weights, a simulated human
#    who weighs the lamp more, and Algorithm 1.
objects = {"lamp": [0.40, 0.05, 0.20]}
features = [cg.features.Proximity("lamp", "lamp", sigma=0.15), cg.features.Height("height")]
robot_features = cg.FeatureSet(robot, features, objects)
deform = cg.Deformation(20, mu=0.05, window=5)
learner = Learner(robot_features, [0.2, 0.5], deform, effort=0.3)
human = cg.SimulatedHuman(robot_features, {"lamp": 4.0, "height": 0.5}, effort=0.002, push="torque")

start = robot.ik([0.35, 0.35, 0.25], seed=np.full(robot.dof, 0.3))
goal = robot.ik([0.35, -0.35, 0.25], seed=start)
run = algorithm1(learner, human, start, goal, n_waypoints=20, corrections=3)
print("theta", run.theta_before, "->", run.theta_after)
assert run.true_cost_after < run.true_cost_before
