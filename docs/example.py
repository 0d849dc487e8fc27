# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A worked example: one push, detected, explained and diagnosed
#
# A Franka Panda carries a cup past a laptop and a vase. The robot has one
# proximity feature per object. A simulated human pushes the arm away from the
# vase; we follow the push through Algorithm 1 (u*, beta-hat, the weight
# update) and through the explained-share diagnosis that this project uses for
# Algorithm 2. Headless and fast: no PyBullet window, no training.
#
# Open it as a notebook with `jupytext --to notebook docs/example.py`; the tests
# run it as a script (`tests/test_docs.py`).

# %%
import corrigible as cg
import numpy as np
from corrigible.loop import Learner
from corrigible.repair import Diagnoser

# %% [markdown]
# ## The robot, its features and the plan
# The URDF is found inside `pybullet_data`; features are in [0, 1] and grow
# with "more of it" (here: closer).

# %%
robot = cg.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
objects = {"laptop": [0.55, 0.0, 0.10], "vase": [0.45, 0.30, 0.10]}
fs = cg.FeatureSet(
    robot,
    [
        cg.features.Proximity("laptop", "laptop", sigma=0.15),
        cg.features.Proximity("vase", "vase", sigma=0.15),
    ],
    objects,
)
start = robot.ik([0.30, 0.45, 0.20], seed=np.zeros(7))
goal = robot.ik([0.62, -0.20, 0.20], seed=start)
xi_r = np.linspace(start, goal, 20)  # (T, dof) joint waypoints
deform = cg.Deformation(20, mu=0.05, window=5)
print("Phi(xi_R) =", dict(zip(fs.names, fs.phi(xi_r).round(3).tolist())))

# %% [markdown]
# ## The human's push
# A simulated human who cares about the vase (weight 3) and not the laptop
# pushes the end effector at waypoint 6: the optimal push of the paper's
# observation model, a force turned into joint torques u_H.

# %%
index = 6
u_h = cg.SimulatedHuman(fs, [0.0, 3.0], effort=0.01).correct(xi_r, deform, index=index).u
xi_h = deform.apply(xi_r, u_h, index)
print("||u_H|| =", round(float(np.linalg.norm(u_h)), 3), "Nm")
print("Phi(xi_H) =", dict(zip(fs.names, fs.phi(xi_h).round(3).tolist())))

# %% [markdown]
# ## Algorithm 1: u*, beta-hat and the update
# u* is the smallest push the robot's own features could explain the same
# change of features with; beta-hat = k / (2 lambda (||u_H||^2 - ||u*||^2)).

# %%
c = cg.optimal_correction(fs, xi_r, fs.phi(xi_h), deform, index).check()
beta, kind = cg.confidence_detail(u_h, c.u, lam=1.0)
theta, gamma = cg.update_weights([1.0, 1.0], fs.phi(xi_h), fs.phi(xi_r), alpha=0.5, beta=beta)
print(f"||u*|| = {c.norm:.3f}, beta-hat = {beta:.3g} ({kind}), Gamma = {gamma:.3f}")
print("theta after the update:", dict(zip(fs.names, theta.round(3).tolist())))

# %% [markdown]
# ## The explained share
# How much of the push each feature explains, whatever the push's size
# (`corrigible.explain`): 1 for the feature a rational human corrected for.

# %%
basis = cg.explain.push_basis(robot, xi_r[index], "force")
shares = cg.explain.explained_shares(fs, xi_r, u_h, deform, index, basis)
share = {f.name: round(f.share, 3) for f in shares.features}
print(share)
assert share["vase"] > 0.99 > share["laptop"]

# %% [markdown]
# ## Algorithm 2 on every push
# The `Diagnoser` scores the hypotheses (as it is, following a moved object, a
# copy for a new object, a missing feature) and decides; nothing moved here, so
# the push is explained by the vase feature as it is.

# %%
learner = Learner(fs, [1.0, 1.0], deform)
outcome = Diagnoser(objects, push="force")(learner, xi_r, u_h, index)
print(outcome.decision, outcome.verdict.best.feature, round(outcome.gamma, 3))
assert outcome.decision == "aligned" and outcome.verdict.best.feature == "vase"
