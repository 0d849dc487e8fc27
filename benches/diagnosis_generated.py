"""Rust `diagnose` (Algorithm 2 with IK shifts) on generated scenes (a benchmark, not a test).

    cd /tmp && python3 /work/main/benches/diagnosis_generated.py [split] [n]

The criterion `diagnosis` row is one synthetic scene. This runs `corrigible.diagnose` on the
rational first push of the first n scenes (default 30) of each moved-object family (moved,
unknown_identity, multi_object) of the evaluation's split (default test), with Delta the moved
object's training position minus its current one, and prints the u*_Delta solves' convergence
and iterations and the median time per diagnosis (Python call included; 30 runs each).
"""

from __future__ import annotations

import statistics
import sys
import time

import corrigible
import numpy as np
from corrigible import runner
from corrigible.evaluate import methods, scenes
from corrigible.scenario import endpoints


def main() -> None:
    split = sys.argv[1] if len(sys.argv) > 1 else "test"
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 30
    iterations, times, converged, solves = [], [], 0, 0
    for family in ("moved", "unknown_identity", "multi_object"):
        for seed in range(n):
            spec = scenes.generate(family, seed, split)
            sc = spec.scenario()
            robot = corrigible.Robot.from_urdf(sc.urdf, sc.ee_link)
            learner = methods.base_learner(spec)
            xi = learner.plan(*endpoints(sc, robot), sc.waypoints).xi
            human = runner.make_human(sc, robot, np.random.default_rng(0))
            human.rationality = None
            push = human.correct(xi, learner.deformation)
            moved = spec.label["object"]
            delta = np.subtract(sc.positions("train")[moved], sc.positions("test")[moved])
            args = (learner.feature_set, xi, push.u, learner.deformation, push.index, delta)
            for f in corrigible.diagnose(*args).features:
                solves += 1
                converged += f.u_star.converged
                iterations.append(f.u_star.iterations)
            runs = []
            for _ in range(30):
                t = time.perf_counter()
                corrigible.diagnose(*args)
                runs.append(time.perf_counter() - t)
            times.append(statistics.median(runs))
    it = np.array(iterations)
    print(
        f"{len(times)} {split} scenes, {solves} u*_Delta solves: {converged} converged; "
        f"iterations mean {it.mean():.2f}, median {np.median(it):.0f}, "
        f"90th percentile {np.percentile(it, 90):.0f}; "
        f"diagnose median {statistics.median(times) * 1e6:.0f} us, "
        f"sum of medians {sum(times) * 1e3:.1f} ms"
    )


if __name__ == "__main__":
    main()
