"""Offline IRL (eq. 2) on trajectories: the weights learned from a simulated
human's noisy demonstrations rank the features as the human's own weights do.

Setup: the Panda carries the cup from (0.35, 0.45, 0.30) to (0.62, -0.35, 0.30);
object a sits below the straight-line path at about a third of the way, object
b beside it at about two thirds, and h is the height over the table. The human
weighs them theta* = (3, 1, 0.5) and demonstrates 5 trajectories (its optimal
plan bent by 3 Laplace-noise bumps each, rationality 20).

The Monte Carlo sample for Z is what the identifiability of the direction of
theta rests on. Plans for random weights alone all hug the same low-cost
region, and the planner's smoothness term (which is not a feature) lets them
beat the demonstrations on every feature at once: theta-hat then comes out with
a strongly negative weight on b (measured with 80 unbent plans, seeds 0-4:
cosine to theta* -0.42 to 0.14). Bending each plan by 3 large random bumps
(N(0, 10^2) Nm per joint, window 5) spreads the sample over the trajectories
the robot could take, and the ranking comes back.

Measured over seeds 0-9 (this file's recipe; theta-hat normalised to unit sum
vs theta* / 4.5 = (0.667, 0.222, 0.111)):

    seed  cosine  rank ok  relative error (a, b, h)
    0     0.754   no       1.40 3.95 0.53   (b comes out negative)
    1     0.989   yes      0.10 0.18 0.94
    2     0.948   yes      0.43 0.89 0.82
    3     0.968   yes      0.33 0.53 0.93
    4     0.979   yes      0.26 0.30 0.94
    5-9   0.976-0.988  yes  a 0.09-0.29, b 0.07-0.39, h 0.89-1.08

Over seeds 0-19 the rank order holds for 16, a is the heaviest in all 20, and
the median cosine is 0.976. The weight of h is the least identifiable: it comes
out near 0 (relative error about 0.9) in almost every seed. The test therefore
asserts, over seeds 0-4: a is the heaviest in every seed (by 2x), the full ranking
holds in at least 4 of the 5, and the median cosine is above 0.9.
"""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible import features as F
from corrigible import irl
from corrigible.human import SimulatedHuman

T = 20
DOWN = np.diag([1.0, -1.0, -1.0])
SEED_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
OBJECTS = {"a": [0.58, 0.20, 0.22], "b": [0.72, -0.12, 0.30]}
THETA_STAR = {"a": 3.0, "b": 1.0, "h": 0.5}
RATIONALITY = 20.0
N_DEMOS = 5
N_PLANS = 40
BUMPS = 3
BUMP_TORQUE = 10.0  # Nm, standard deviation per joint


@pytest.fixture(scope="module")
def world():
    robot = corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
    start = robot.ik([0.35, 0.45, 0.30], SEED_Q, orientation=DOWN)
    goal = robot.ik([0.62, -0.35, 0.30], start, orientation=DOWN)
    fs = corrigible.FeatureSet(
        robot,
        [F.Proximity("a", "a", 0.15), F.Proximity("b", "b", 0.15), F.Height("h", 0.0, 0.5)],
        OBJECTS,
    )
    return fs, start, goal


def plan_fn(feature_set, theta, start, goal, n_waypoints):
    return corrigible.plan(feature_set, theta, start, goal, n_waypoints).xi


def learn(world, seed: int) -> np.ndarray:
    fs, start, goal = world
    rng = np.random.default_rng(seed)
    human = SimulatedHuman(fs, THETA_STAR, rationality=RATIONALITY, rng=rng)
    demos = human.demonstrate(start, goal, T, plan_fn, n=N_DEMOS)
    deformation = corrigible.Deformation(T, 0.05, window=5)

    def bend(xi, rng):
        for _ in range(BUMPS):
            index = int(rng.integers(0, deformation.last_index + 1))
            xi = deformation.apply(xi, rng.normal(0.0, BUMP_TORQUE, xi.shape[1]), index)
        return xi

    samples = irl.sample_trajectories(
        lambda theta: plan_fn(fs, theta, start, goal, T), len(fs), N_PLANS, rng, deform=bend
    )
    assert len(samples) == 2 * N_PLANS
    return irl.learn_weights(fs, demos, samples).check().theta


@pytest.fixture(scope="module")
def learned(world):
    return {seed: learn(world, seed) for seed in range(5)}


def test_the_demonstrations_are_noisy_near_optimal_plans(world):
    fs, start, goal = world
    human = SimulatedHuman(fs, THETA_STAR, rationality=RATIONALITY, rng=np.random.default_rng(0))
    demos = human.demonstrate(start, goal, T, plan_fn, n=N_DEMOS)
    best = plan_fn(fs, np.array(list(THETA_STAR.values())), start, goal, T)
    line = np.linspace(start, goal, T)
    assert len(demos) == N_DEMOS
    for d in demos:
        assert d.shape == (T, 7)
        assert np.allclose(d[0], start) and np.allclose(d[-1], goal)
        assert not np.array_equal(d, best)
        # Far better for the human than the straight line (32 vs 1.8), close to its plan.
        assert human.true_cost(d) < human.true_cost(best) + 0.1 < human.true_cost(line) / 5


def cosine(theta, theta_star):
    return float(theta @ theta_star / (np.linalg.norm(theta) * np.linalg.norm(theta_star)))


def test_irl_ranks_the_features_as_the_human_does(learned):
    theta_star = np.array(list(THETA_STAR.values()))
    ranked = [list(np.argsort(t)) == list(np.argsort(theta_star)) for t in learned.values()]
    assert sum(ranked) >= 4, learned
    assert np.median([cosine(t, theta_star) for t in learned.values()]) > 0.9, learned
    for theta in learned.values():
        assert np.argmax(theta) == 0 and theta[0] > 2 * abs(theta[1:]).max(), theta
    # Where the ranking holds, a's share of the unit sum is within 60% of theta*'s
    # (measured: at most 43% off for seeds 1-4).
    share_star = theta_star / theta_star.sum()
    for theta, ok in zip(learned.values(), ranked):
        if ok:
            share = theta / theta.sum()
            assert abs(share[0] - share_star[0]) < 0.6 * share_star[0], share


def test_irl_is_reproducible(world, learned):
    assert np.array_equal(learn(world, 0), learned[0])
