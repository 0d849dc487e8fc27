"""Timings of the online loop (not a test): one replan, and one whole step of
Algorithm 1 (detect + update + replan), on the bundled vase scenario's geometry
without the simulation.

    python3 benches/loop.py [--repeats N]

Each figure is the median of N runs timed with time.perf_counter (after a few
untimed warm-up runs). Targets: replan < 20 ms, step < 30 ms.
"""

from __future__ import annotations

import argparse
import statistics
import time

import corrigible
import numpy as np
from corrigible import features as F
from corrigible.runner import make_human, make_learner
from corrigible.scenario import endpoints, load

TARGETS_MS = {"replan": 20.0, "step": 30.0}


def timed(fn, repeats: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def vase_world():
    s = load("vase")
    robot = corrigible.Robot.from_urdf(s.urdf, s.ee_link)
    start, goal = endpoints(s, robot)
    learner = make_learner(s, robot)
    human = make_human(s, robot, np.random.default_rng(s.seed))
    return s, robot, start, goal, learner, human


def bench_replan(repeats: int):
    """corrigible.plan at T=20 with 3 features, seeded by the previous plan,
    after a weight change like the one an update makes."""
    s, robot, start, goal, _, _ = vase_world()
    fs = corrigible.FeatureSet(
        robot,
        [
            F.Proximity("laptop", "laptop", 0.15),
            F.Proximity("vase", "vase", 0.10),
            F.Height("table", 0.0, 0.5),
        ],
        s.positions("train"),
    )
    theta = np.array([1.0, 0.2, 0.5])
    previous = corrigible.plan(fs, theta, start, goal, s.waypoints).xi
    updated = theta + np.array([0.001, 0.03, -0.01])
    status = {}

    def once():
        p = corrigible.plan(fs, updated, start, goal, s.waypoints, previous)
        status[p.status] = status.get(p.status, 0) + 1

    return timed(once, repeats), status


def bench_cold_plan(repeats: int):
    """The same plan from the default (straight-line) seed, for comparison."""
    s, robot, start, goal, learner, _ = vase_world()
    status = {}

    def once():
        p = learner.plan(start, goal, s.waypoints)
        status[p.status] = status.get(p.status, 0) + 1

    return timed(once, repeats), status


def bench_step(repeats: int):
    """Learner.detect + Learner.update + Learner.plan (seeded) for the human's push
    on the first plan; the learner's weights are restored after each run."""
    s, _, start, goal, learner, human = vase_world()
    xi = learner.plan(start, goal, s.waypoints).xi
    index = human.choose_index(xi, learner.deformation)
    u_h = human.correct(xi, learner.deformation, index=index).u
    theta0 = learner.theta.copy()
    status = {}

    def once():
        learner.theta = theta0.copy()
        d = learner.detect(xi, u_h, index)
        learner.theta, _ = learner.update(d)
        p = learner.plan(start, goal, s.waypoints, seed=xi)
        status[p.status] = status.get(p.status, 0) + 1

    return timed(once, repeats), status


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    rows = [
        ("replan", "plan, T=20, 3 features, seeded", *bench_replan(args.repeats)),
        ("step", "detect + update + plan (vase)", *bench_step(args.repeats)),
        ("cold", "plan, vase, unseeded (no target)", *bench_cold_plan(args.repeats)),
    ]
    print(f"{args.repeats} runs each, milliseconds")
    print(f"{'':<8} {'what':<32} {'median':>8} {'p10':>8} {'p90':>8} {'target':>8}  status")
    for key, what, times, status in rows:
        ms = np.array(times) * 1e3
        median = statistics.median(ms)
        target = TARGETS_MS.get(key)
        verdict = "" if target is None else ("ok" if median < target else "SLOW")
        print(
            f"{key:<8} {what:<32} {median:>8.3f} {np.percentile(ms, 10):>8.3f} "
            f"{np.percentile(ms, 90):>8.3f} {target or '-':>6} {verdict:<4} {status}"
        )


if __name__ == "__main__":
    main()
