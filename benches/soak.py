"""Soak test (a script, not CI): many corrections through the Algorithm 1 loop,
watching memory and counting every outcome.

    python3 benches/soak.py [--corrections 100000] [--report-every 10000]

Each correction: the simulated human pushes (its optimal push for a random
weighting, sometimes for a feature the robot lacks), the robot detects (u*,
beta-hat), updates theta and replans from its previous plan; every 50
corrections the objects move and theta is reset, so the solvers see fresh
geometry. Resident memory (VmRSS) is printed every `--report-every`
corrections; any exception is a failure and is counted, not hidden.
"""

from __future__ import annotations

import argparse
import collections
import time

import corrigible
import numpy as np
from corrigible import features as F
from corrigible.human import SimulatedHuman
from corrigible.loop import Learner


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corrections", type=int, default=100_000)
    ap.add_argument("--report-every", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    robot = corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
    down = np.diag([1.0, -1.0, -1.0])
    seed_q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    start = robot.ik([0.30, 0.45, 0.25], seed_q, orientation=down)
    goal = robot.ik([0.62, 0.35, 0.25], start, orientation=down)
    deform = corrigible.Deformation(20, 0.05, window=5)
    counts: collections.Counter = collections.Counter()
    t0 = time.perf_counter()
    print(f"{'corrections':>11} {'seconds':>8} {'RSS MB':>8}  outcomes so far")
    print(f"{0:>11} {0.0:>8.1f} {rss_mb():>8.1f}")
    learner = human = xi = None
    for i in range(1, args.corrections + 1):
        try:
            if (i - 1) % 50 == 0:
                laptop = [0.45 + 0.15 * rng.random(), 0.2 + 0.3 * rng.random(), 0.12]
                vase = [0.35 + 0.25 * rng.random(), 0.3 + 0.2 * rng.random(), 0.16]
                objects = {"laptop": laptop, "vase": vase}
                robot_fs = corrigible.FeatureSet(
                    robot,
                    [F.Proximity("laptop", "laptop", 0.15), F.Proximity("vase", "vase", 0.1)],
                    objects,
                )
                human_fs = corrigible.FeatureSet(
                    robot,
                    [
                        F.Proximity("laptop", "laptop", 0.15),
                        F.Proximity("vase", "vase", 0.1),
                        F.Height("table", 0.0, 0.5),
                    ],
                    objects,
                )
                learner = Learner(robot_fs, [1.0, 1.0], deform, effort=0.3)
                human = SimulatedHuman(
                    human_fs, rng.uniform(0, 4, 3), effort=0.003, rationality=200.0, rng=rng
                )
                xi = learner.plan(start, goal, 20).xi
            index = int(rng.integers(0, deform.last_index + 1))
            push = human.correct(xi, deform, index=index, check=False)
            if not np.all(np.isfinite(push.u)) or np.linalg.norm(push.u) < 1e-6:
                counts["no push"] += 1
                continue
            d = learner.detect(xi, push.u, index)
            counts[f"u* {d.u_star.status}"] += 1
            learner.theta, _ = learner.update(d)
            plan = learner.plan(start, goal, 20, seed=xi)
            counts[f"plan {plan.status}"] += 1
            xi = plan.xi
        except corrigible.Error as e:
            counts[f"error {type(e).__name__}"] += 1
        if i % args.report_every == 0:
            print(
                f"{i:>11} {time.perf_counter() - t0:>8.1f} {rss_mb():>8.1f}  {dict(counts)}",
                flush=True,
            )


if __name__ == "__main__":
    main()
