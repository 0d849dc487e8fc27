"""How faithful the robot's learned features are where its plan passes (a
benchmark, not a test).

    python3 benches/learned_fidelity.py [--split dev] [--n 4] [--head softplus]
                                        [--traces 10] [--trace-end 0.05]

For generated scenes of every family (`corrigible.evaluate`), the robot learns
its features from the simulated human's traces in the training layout, as
`--features learned` does (`runner.learn_training_features`), and plans. At
each interior waypoint of the plan where the true feature is touched (at
least 0.3 % of its largest value along the plan, the diagnosis's
`min_relative_activity`), the learned feature's joint-space gradient is
compared with the true one's: the cosine between them. A diagnosis that reads
the direction of a push can only credit a learned feature whose gradient
points the way the true one does, so the share of waypoints with a cosine of
at least 0.8 (the share model's threshold) is the figure to read. A gradient
of exactly 0 (a clamped output) counts as a cosine of 0.

`--head` is the learned network's output unit (corrigible.train_feature's
`head`): FERL's softplus, or a linear one clamped to [0, 1].
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from corrigible import runner
from corrigible._core import Robot
from corrigible.evaluate.scenes import FAMILIES, generate
from corrigible.scenario import endpoints

#: The diagnosis's threshold on the explained share (diagnosis.ShareModel).
SHARE_THRESHOLD = 0.8
#: A waypoint counts where the true feature is at least this share of its top
#: along the plan (diagnosis.ShareModel.min_relative_activity).
MIN_RELATIVE_ACTIVITY = 3e-3


def cosines(scene_spec, head: str, traces: int, trace_end: float) -> list[float]:
    """Cosines of learned against true gradients at the touched waypoints of
    one scene's first plan."""
    sc = scene_spec.scenario()
    robot = Robot.from_urdf(sc.urdf, sc.ee_link)
    learned = runner.learn_training_features(
        sc, robot, n_traces=traces, end_fraction=trace_end, head=head
    )
    truth = runner.build_features(sc, sc.learner_features, "train", robot)
    start, goal = endpoints(sc, robot)
    xi = runner.make_learner(sc, robot).plan(start, goal, sc.waypoints).xi
    n_t = len(xi)
    grad_l = np.asarray(learned.jacobian(xi)).reshape(len(learned), n_t, -1)
    grad_t = np.asarray(truth.jacobian(xi)).reshape(len(truth), n_t, -1)
    values = np.asarray(truth.waypoint_values(xi))
    out = []
    for i, name in enumerate(learned.names):
        k = truth.names.index(name)
        top = values[:, k].max()
        if not top > 0.0:
            continue
        for t in range(1, n_t - 1):
            a, b = grad_l[i, t], grad_t[k, t]
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if values[t, k] < MIN_RELATIVE_ACTIVITY * top or nb == 0.0:
                continue
            out.append(float(a @ b / (na * nb)) if na > 0.0 else 0.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", default="dev", choices=("dev", "test"))
    ap.add_argument("--n", type=int, default=4, help="scenes per family")
    ap.add_argument("--head", default="softplus", choices=("softplus", "linear"))
    ap.add_argument("--traces", type=int, default=10, help="training traces per feature")
    ap.add_argument("--trace-end", type=float, default=runner.TRAINING_TRACE_END)
    args = ap.parse_args()
    t0 = time.perf_counter()
    c = []
    for family in FAMILIES:
        for seed in range(args.n):
            c += cosines(generate(family, seed, args.split), args.head, args.traces, args.trace_end)
        print(
            f"  {family}: {len(c)} waypoints so far, {time.perf_counter() - t0:.0f} s", flush=True
        )
    c = np.array(c)
    print(
        f"learned features ({args.head} head, {args.traces} traces ending at "
        f"{100 * args.trace_end:g} % of the top), {args.split} split, {args.n} scenes per family: "
        f"{len(c)} touched waypoints; cosine with the true gradient: median {np.median(c):.3f}, "
        f"quartiles {np.quantile(c, 0.25):.3f} / {np.quantile(c, 0.75):.3f}; "
        f">= {SHARE_THRESHOLD}: {100 * np.mean(c >= SHARE_THRESHOLD):.1f} %; "
        f"zero gradient: {100 * np.mean(c == 0.0):.1f} %"
    )


if __name__ == "__main__":
    main()
