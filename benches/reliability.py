"""u* reliability sweep (issue 14; a benchmark, not a test).

    python3 benches/reliability.py [--problems 10000] [--reference 300] [--seed 14]

Generates random u* problems on the Panda and the iiwa from pybullet_data: T 10-100,
M 1-10 features (mostly proximity to objects near the end-effector path, some height
and upright), pushes u_H of 0.5-50 Nm, windowed and whole-trajectory deformations,
with and without bounds (||u|| <= r, joint limits). The target is Phi_S of the
trajectory deformed by u_H, so u_H is a known feasible point (for a bounded problem,
when u_H meets the bounds). A tenth of the problems ask for an unreachable target
(a proximity sum beyond what the moved waypoints can give: must be `infeasible`) or
move a flat feature (an object 100 m away: must be `degenerate`).

For each feasible problem u* is solved from 0 and from u_H (`initial`), and, for the
unbounded ones, from a start that misses the targets (u_H moved by a fifth of its
length in a random direction: Algorithm 2 solves from u_H against shifted targets,
where Newton's method on the KKT conditions runs first), and checked
independently of the solver: the residual by `FeatureSet.phi` of the deformed
trajectory, KKT stationarity (u in the row space of dPhi_S/du, the Jacobian chained
through `Deformation.shape`, its rows scaled to unit norm; bounded problems are
exempt, an active bound takes u out of it), and ||u*|| against ||u_H||. On a sample of the problems
with M <= dof, scipy's SLSQP with restarts (from 0, from u_H and from random points
on the sphere of radius ||u_H||) is the reference; Phi and its Jacobian come from
corrigible's `FeatureSet` (compare.py checks those against PyBullet). Prints the
converged share, the worst residual and the norm against the reference's.
"""

from __future__ import annotations

import argparse
import collections
import time

import corrigible
import corrigible.errors
import numpy as np
import pybullet_data
from scipy.optimize import minimize

ARMS = {
    "panda": ("franka_panda/panda.urdf", "panda_grasptarget"),
    "iiwa": ("kuka_iiwa/model.urdf", "lbr_iiwa_link_7"),
}
#: A converged answer must meet its targets to this (the solver's tolerance is 1e-10).
RESIDUAL = 1e-8
#: KKT: ||u - P_row(J) u|| <= this * (1 + ||u||).
STATIONARITY = 1e-6


def load_arms() -> dict:
    root = pybullet_data.getDataPath()
    return {k: corrigible.Robot.from_urdf(f"{root}/{p}", ee) for k, (p, ee) in ARMS.items()}


def make_problem(rng: np.random.Generator, arms: dict) -> dict:
    name = str(rng.choice(list(arms)))
    robot = arms[name]
    dof = robot.dof
    lim = robot.joint_limits()
    lo, hi = lim[:, 0], lim[:, 1]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    T = int(rng.integers(10, 101))
    q_a = mid + 0.6 * half * rng.uniform(-1, 1, dof)
    q_b = np.clip(q_a + rng.uniform(-0.8, 0.8, dof), lo + 0.1 * half, hi - 0.1 * half)
    s = np.linspace(0, 1, T)[:, None]
    bend = 0.2 * np.sin(np.pi * s) * rng.uniform(-1, 1, dof)  # not a straight line
    xi = np.ascontiguousarray(np.clip(q_a + s * (q_b - q_a) + bend, lo, hi))
    whole = bool(rng.random() < 0.3)
    if whole:
        D = corrigible.Deformation(T, float(rng.uniform(0.005, 0.05)))
    else:
        window = int(rng.integers(3, min(10, T - 4) + 1))
        D = corrigible.Deformation(T, float(rng.uniform(0.02, 0.15)), window)
    index = int(rng.integers(1, D.last_index + 1))
    w = D.shape(index)
    moved = np.flatnonzero(np.abs(w) > 1e-6 * np.abs(w).max())
    ee = np.array([robot.fk(q) for q in xi])
    M = int(rng.integers(1, 11))
    feats, objs = [], {}
    for k in range(M):
        kind = rng.random()
        if kind < 0.8:  # proximity to an object 3-25 cm from the path near the push
            t = int(rng.choice(moved)) if rng.random() < 0.8 else int(rng.integers(T))
            d = rng.normal(size=3)
            objs[f"o{k}"] = ee[t] + rng.uniform(0.03, 0.25) * d / np.linalg.norm(d)
            feats.append(
                corrigible.Feature.proximity(f"f{k}", f"o{k}", float(rng.uniform(0.08, 0.3)))
            )
        elif kind < 0.9:
            feats.append(corrigible.Feature.height(f"f{k}", float(rng.uniform(-0.2, 0.3))))
        else:
            feats.append(corrigible.Feature.upright(f"f{k}"))
    fs = corrigible.FeatureSet(robot, feats, objs)
    mag = float(np.exp(rng.uniform(np.log(0.5), np.log(50.0))))
    if rng.random() < 0.5:  # a force at the end effector, J_v^T F
        J = robot.jacobian(xi[index])[:3]
        u_h = J.T @ rng.normal(size=3)
    else:
        u_h = rng.normal(size=dof)
    u_h *= mag / np.linalg.norm(u_h)
    bounded = bool(rng.random() < 0.3)
    opts = {}
    if bounded:
        if rng.random() < 0.5:
            opts["u_norm_max"] = float(mag * rng.uniform(0.5, 2.0))
        else:
            opts["joint_limits"] = True
    xi_h = D.apply(xi, u_h, index)
    target = fs.phi(xi_h)
    feasible = True
    if opts.get("u_norm_max", np.inf) < mag:
        feasible = None  # unknown: u_H breaks the bound
    if opts.get("joint_limits") and not np.all((xi_h >= lo - 1e-12) & (xi_h <= hi + 1e-12)):
        feasible = None
    expect = "converged"
    r = rng.random()
    if r < 0.05 and objs:  # unreachable: more proximity than the moved waypoints can give
        k = next(i for i, f in enumerate(feats) if f.kind == "proximity")
        target = fs.phi(xi).copy()
        target[k] += len(moved) + 1.0
        feasible, expect, u_h = False, "infeasible", None
    elif r < 0.1:  # a flat feature asked to change
        objs["far"] = np.array([100.0, 100.0, 100.0])
        feats.append(corrigible.Feature.proximity("flat", "far", 0.2))
        fs = corrigible.FeatureSet(robot, feats, objs)
        target = np.append(fs.phi(xi_h)[:-1], 0.5)
        feasible, expect, u_h = False, "degenerate", None
    return dict(
        arm=name,
        fs=fs,
        xi=xi,
        D=D,
        index=index,
        target=np.asarray(target, dtype=float),
        u_h=u_h,
        opts=opts,
        feasible=feasible,
        expect=expect,
        T=T,
        M=len(feats),
        whole=whole,
        bounded=bounded,
        w=w,
    )


def phi_and_jac(p: dict, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Phi_S(xi + w u^T) and its Jacobian in u, from corrigible's Phi and dPhi/dxi."""
    xi = p["xi"] + np.outer(p["w"], u)
    dof = xi.shape[1]
    jx = p["fs"].jacobian(xi).reshape(-1, len(xi), dof)
    return p["fs"].phi(xi), np.einsum("t,mtd->md", p["w"], jx)


def check(p: dict, c) -> tuple[float, float]:
    """(residual, stationarity) of a returned u, computed outside the solver."""
    u = np.asarray(c.u)
    phi = p["fs"].phi(p["D"].apply(p["xi"], u, p["index"]))
    res = float(np.abs(phi - p["target"]).max())
    _, J = phi_and_jac(p, u)
    # corrigible's flat rows (gradient norm <= 1e-12) are no constraints; the
    # others are scaled to unit norm (the same row space), so that the rank of J
    # is not decided by how steep each feature happens to be.
    norms = np.linalg.norm(J, axis=1)
    J = J[norms > 1e-12] / norms[norms > 1e-12, None]
    if len(J) == 0:
        return res, 0.0
    proj = J.T @ np.linalg.lstsq(J.T, u, rcond=1e-12)[0]
    return res, float(np.linalg.norm(u - proj) / (1 + np.linalg.norm(u)))


def reference(p: dict, rng: np.random.Generator, restarts: int = 8) -> float | None:
    """The smallest ||u|| SLSQP finds over starts 0, u_H and random points of norm
    ||u_H|| (None if no start meets the targets to RESIDUAL)."""
    dof = p["xi"].shape[1]
    target = p["target"]
    cache = {}

    def ev(u):
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = phi_and_jac(p, u)
        return cache[key]

    # Flat rows (gradient below corrigible's 1e-12 at 0 and at u_H) make SLSQP's
    # constraint matrix singular: they go to the residual check only.
    keep = (np.linalg.norm(ev(np.zeros(dof))[1], axis=1) > 1e-12) | (
        np.linalg.norm(ev(p["u_h"])[1], axis=1) > 1e-12
    )
    cons = [
        {
            "type": "eq",
            "fun": lambda u: (ev(u)[0] - target)[keep],
            "jac": lambda u: ev(u)[1][keep],
        }
    ]
    bounds = None
    if p["opts"].get("u_norm_max"):
        rmax = p["opts"]["u_norm_max"]
        cons.append({"type": "ineq", "fun": lambda u: rmax**2 - u @ u, "jac": lambda u: -2 * u})
    if p["opts"].get("joint_limits"):
        lim = p["fs"].robot.joint_limits()
        w = p["w"]
        lo = np.full(dof, -np.inf)
        hi = np.full(dof, np.inf)
        for t in np.flatnonzero(np.abs(w) > 1e-300):
            a, b = (lim[:, 0] - p["xi"][t]) / w[t], (lim[:, 1] - p["xi"][t]) / w[t]
            lo, hi = np.maximum(lo, np.minimum(a, b)), np.minimum(hi, np.maximum(a, b))
        bounds = list(zip(lo, hi))
    mag = np.linalg.norm(p["u_h"])
    starts = [np.zeros(dof), p["u_h"]]
    for _ in range(restarts):
        d = rng.normal(size=dof)
        starts.append(d * mag * rng.uniform(0.2, 1.0) / np.linalg.norm(d))
    best = None
    for x0 in starts:
        try:
            sol = minimize(
                lambda u: u @ u,
                x0,
                jac=lambda u: 2 * u,
                constraints=cons,
                bounds=bounds,
                method="SLSQP",
                options={"maxiter": 300, "ftol": 1e-14},
            )
        except corrigible.errors.Error:
            continue  # SLSQP wandered beyond corrigible's input range
        u = sol.x
        if not np.all(np.isfinite(u)):
            continue
        res = np.abs(ev(u)[0] - target).max()
        if res <= RESIDUAL and (best is None or np.linalg.norm(u) < best):
            best = float(np.linalg.norm(u))
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", type=int, default=10000)
    ap.add_argument("--reference", type=int, default=300, help="problems checked by SLSQP")
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--show", type=int, default=10, help="failures to print")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    arms = load_arms()
    t0 = time.perf_counter()
    problems = [make_problem(rng, arms) for _ in range(args.problems)]
    every = max(1, args.problems // max(args.reference, 1))
    stats = collections.Counter()
    worst_res, worst_stat, worst_longer = 0.0, 0.0, 0.0
    ratios, iters, solve_time = [], [], 0.0
    failures = []
    ref_rng = np.random.default_rng(args.seed + 1)
    miss_rng = np.random.default_rng(args.seed + 2)
    for i, p in enumerate(problems):
        args_c = (p["fs"], p["xi"], p["target"], p["D"], p["index"])
        t = time.perf_counter()
        c0 = corrigible.optimal_correction(*args_c, **p["opts"])
        solve_time += time.perf_counter() - t
        iters.append(c0.iterations)
        if p["expect"] != "converged":
            stats[f"{p['expect']} asked"] += 1
            if c0.status == p["expect"]:
                stats[f"{p['expect']} right"] += 1
            else:
                failures.append((i, f"expected {p['expect']}, got {c0}"))
            continue
        if p["feasible"] is None:
            stats["bound below u_H (feasibility unknown)"] += 1
            stats[f"unknown: {c0.status}"] += 1
            if c0.converged:
                res, stat = check(p, c0)
                worst_res = max(worst_res, res)
            continue
        stats["feasible"] += 1
        mag = float(np.linalg.norm(p["u_h"]))
        c1 = corrigible.optimal_correction(*args_c, **p["opts"], initial=p["u_h"])
        solved = [("from 0", c0), ("from u_H", c1)]
        # A start that misses the targets, as Algorithm 2's u_H against its
        # shifted ones: u_H moved by a fifth of its length in a random
        # direction (unbounded problems; the start must not break a bound).
        # Drawn for every feasible problem, so each problem's direction does
        # not depend on which others are bounded.
        w = miss_rng.normal(size=len(p["u_h"]))
        if not p["bounded"]:
            stats["feasible and unbounded"] += 1
            u_miss = p["u_h"] + 0.2 * mag * w / np.linalg.norm(w)
            c2 = corrigible.optimal_correction(*args_c, **p["opts"], initial=u_miss)
            solved.append(("from a missed start", c2))
            if c2.converged and c1.converged and c2.norm > c1.norm * (1 + 1e-6):
                stats["from a missed start longer than from u_H (other local minimum)"] += 1
        for tag, c in solved:
            if c.status == "infeasible":
                # A local method's `infeasible` is a stationary least-squares
                # fit; here u_H shows that the targets are reachable.
                stats[f"said infeasible {tag}, though u_H is feasible"] += 1
            if not c.converged:
                failures.append((i, f"{tag}: {c}, |u_H| {mag:.4g}"))
                continue
            stats[f"converged {tag}"] += 1
            res, stat = check(p, c)
            worst_res = max(worst_res, res)
            # With bounds, an active one makes u leave J's row space legitimately.
            if not p["bounded"]:
                worst_stat = max(worst_stat, stat)
            if res > RESIDUAL or (stat > STATIONARITY and not p["bounded"]):
                failures.append((i, f"{tag}: residual {res:.1e}, stationarity {stat:.1e}: {c}"))
            else:
                stats[f"converged and checked {tag}"] += 1
            if c.norm > mag * (1 + 1e-9):
                stats[f"longer than u_H {tag}"] += 1
                failures.append((i, f"{tag}: longer than |u_H| {mag:.6g}: {c}"))
                worst_longer = max(worst_longer, c.norm / mag - 1)
        if c0.converged and c1.converged and c1.norm < c0.norm * (1 - 1e-6):
            stats["from u_H shorter than from 0 (other local minimum)"] += 1
        if c0.converged and c1.converged and c0.norm < c1.norm * (1 - 1e-6):
            stats["from 0 shorter than from u_H (other local minimum)"] += 1
        if i % every == 0 and p["M"] <= p["xi"].shape[1]:
            ref = reference(p, ref_rng)
            stats["reference solved"] += ref is not None
            stats["reference tried"] += 1
            if ref is not None and c0.converged:
                ratios.append(c0.norm / ref if ref > 0 else 1.0)
    n = stats["feasible"]
    print(
        f"u* reliability sweep: {args.problems} problems (seed {args.seed}), corrigible "
        f"{corrigible.__version__}; {time.perf_counter() - t0:.0f} s in all, "
        f"{solve_time / len(problems) * 1e6:.0f} us per solve from 0 (Python call included)"
    )
    print(f"  iterations from 0: median {np.median(iters):.0f}, max {max(iters)}")
    for k in sorted(stats):
        print(f"  {k}: {stats[k]}")
    print(
        f"  converged share of the feasible ones: from 0 {stats['converged from 0'] / n:.4%}, "
        f"from u_H {stats['converged from u_H'] / n:.4%}; converged and passing the "
        f"checks: from 0 {stats['converged and checked from 0'] / n:.4%}, "
        f"from u_H {stats['converged and checked from u_H'] / n:.4%}"
    )
    m = max(stats["feasible and unbounded"], 1)
    print(
        f"  from a missed start (unbounded feasible ones, {stats['feasible and unbounded']}): "
        f"converged {stats['converged from a missed start'] / m:.4%}, converged and passing "
        f"the checks {stats['converged and checked from a missed start'] / m:.4%}"
    )
    print(
        f"  worst residual of a converged answer {worst_res:.1e}, "
        f"worst stationarity {worst_stat:.1e}"
    )
    if stats["longer than u_H from 0"] or stats["longer than u_H from u_H"]:
        print(f"  worst excess over |u_H|: {worst_longer:.2e} relative")
    if ratios:
        r = np.array(ratios)
        print(
            f"  |u*| / |u_ref| on {len(r)} problems: min {r.min():.6f}, median {np.median(r):.6f}, "
            f"max {r.max():.6f}; {np.sum(r > 1 + 1e-6)} above 1 + 1e-6"
        )
    print(f"  failures: {len(failures)}")
    for i, f in failures[: args.show]:
        p = problems[i]
        print(
            f"    #{i} {p['arm']} T={p['T']} M={p['M']} {'whole' if p['whole'] else 'window'} "
            f"{p['opts'] or 'unbounded'}: {f}"
        )


if __name__ == "__main__":
    main()
