"""Figures of a run, after the paper's (Section V): the trajectories xi_R and
xi_H with their copies shifted by Delta to where the object stood in training
(Fig. 3), the robot's feature values as point clouds before and after the
repair (Figs. 4-5), and the confidences beta-hat and beta_Delta against the
policy's threshold (the idea of Fig. 2).

Needs matplotlib (a dependency of the package); it draws with the Agg
canvas directly, so it works headless and leaves pyplot's backend alone.

    result = run_scenario(load("laptop_moved"), repair=True)
    write_figures(result, "out")   # out/laptop_moved_top.png, ..._3d.png, ...
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import UnreachableError

#: The gripper pointing straight down at the table (the scenarios' "down").
DOWN = np.diag([1.0, -1.0, -1.0])
#: Grid points along the longer side of the feature plots.
GRID = 32

# Trajectory styles: (colour, line style).
_STYLE = {
    "xi_R": ("tab:blue", "-"),
    "xi_H": ("tab:orange", "-"),
    "replanned": ("tab:green", "-"),
    "xi_R + Delta": ("tab:blue", "--"),
    "xi_H + Delta": ("tab:orange", "--"),
}
_LABEL_BOX = {"fc": "white", "ec": "none", "alpha": 0.7, "pad": 1.0}
_OBJECT_COLOURS = ("tab:purple", "tab:cyan", "tab:brown", "tab:pink", "tab:olive")


def _matplotlib():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:  # pragma: no cover - matplotlib is a dependency
        raise ImportError("corrigible.figures needs matplotlib: pip install matplotlib") from e
    return Figure, FigureCanvasAgg


def _new_figure(figsize):
    Figure, Canvas = _matplotlib()
    fig = Figure(figsize=figsize, layout="constrained")
    Canvas(fig)
    return fig


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    return path


def slug(name: str) -> str:
    """A file-name stem for a scenario name ('laptop moved' -> 'laptop_moved')."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower() or "scenario"


def write_figures(result, out_dir, name: str | None = None) -> list[Path]:
    """Write `<name>_top.png`, `_3d.png`, `_features.png`, `_betas.png` and
    `_learning.png` (weights, true cost and ||u_H|| against ||u*|| over the
    corrections) for a
    :func:`corrigible.runner.run_scenario` result into `out_dir` (created if
    needed); `name` defaults to the scenario's name. Returns the paths."""
    art = getattr(result, "artifacts", None)
    if not art:
        raise ValueError("write_figures: the result has no artifacts (use runner.run_scenario)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = slug(name or art["scenario"].name)
    curves = _curves(art)
    return [
        _save(_top(art, curves), out / f"{stem}_top.png"),
        _save(_three_d(art, curves), out / f"{stem}_3d.png"),
        _save(_features(result, art), out / f"{stem}_features.png"),
        _save(_betas(result, art), out / f"{stem}_betas.png"),
        _save(_learning(result, art), out / f"{stem}_learning.png"),
    ]


# ---------------------------------------------------------------- pieces


def _ee(robot, xi) -> np.ndarray:
    return np.array([robot.fk(q) for q in np.asarray(xi, dtype=float)])


def _curves(art) -> list[tuple[str, np.ndarray, int | None]]:
    """(kind, EE points (T, 3), push waypoint or None) of every trajectory to draw:
    per correction xi_R, xi_H and the shifted pair; then the final plan."""
    robot = art["robot"]
    out = []
    many = len(art["corrections"]) > 1
    for i, c in enumerate(art["corrections"]):
        tag = f" ({i + 1})" if many else ""
        out.append(("xi_R" + tag, _ee(robot, c["xi_r"]), c["index"]))
        out.append(("xi_H" + tag, _ee(robot, c["xi_h"]), c["index"]))
        if c["xi_r_shifted"] is not None:
            out.append(("xi_R + Delta" + tag, _ee(robot, c["xi_r_shifted"]), c["index"]))
            out.append(("xi_H + Delta" + tag, _ee(robot, c["xi_h_shifted"]), c["index"]))
    if not art["corrections"]:
        out.append(("xi_R", _ee(robot, art["xi_before"]), None))
    else:
        out.append(("replanned", _ee(robot, art["xi_after"]), None))
    return out


def _style(label: str):
    return _STYLE.get(label.split(" (")[0], ("black", "-"))


def _objects(scenario):
    """[(name, shape, train, test, size, colour)] of the scenario's objects."""
    return [
        (o.name, o.shape, o.train, o.test, o.size, _OBJECT_COLOURS[i % len(_OBJECT_COLOURS)])
        for i, o in enumerate(scenario.objects)
    ]


def _footprint(ax, shape, centre, size, **kw):
    from matplotlib.patches import Circle, Rectangle

    if shape == "box":
        w, d = float(size[0]), float(size[1])
        patch = Rectangle((centre[0] - w / 2, centre[1] - d / 2), w, d, **kw)
    else:
        patch = Circle((centre[0], centre[1]), float(size[0]), **kw)
    ax.add_patch(patch)


def _draw_objects_2d(ax, scenario, labels: bool = True, legend: bool = False):
    """Training positions grey and hollow, positions now filled; names beside them."""
    for name, shape, train, test, size, colour in _objects(scenario):
        moved = bool(np.linalg.norm(train - test) > 1e-9)
        if moved:
            _footprint(ax, shape, train, size, fill=False, ec="grey", ls="--", lw=1.5, zorder=2)
            ax.annotate(
                "",
                xy=test[:2],
                xytext=train[:2],
                arrowprops={"arrowstyle": "->", "color": "grey", "lw": 1},
                zorder=2,
            )
            if labels:
                ax.text(
                    train[0],
                    train[1] - 0.07,
                    f"{name}\n(training)",
                    color="0.35",
                    ha="center",
                    va="top",
                    fontsize=8,
                    zorder=5,
                    bbox=_LABEL_BOX,
                )
        _footprint(ax, shape, test, size, fc=colour, ec="black", alpha=0.55, lw=1, zorder=2)
        if labels:
            ax.text(
                test[0],
                test[1] - 0.07,
                name + (" (now)" if moved else ""),
                color="black",
                ha="center",
                va="top",
                fontsize=8,
                zorder=5,
                bbox=_LABEL_BOX,
            )
    if legend:
        from matplotlib.patches import Patch

        out = [Patch(fc="0.7", ec="black", alpha=0.55, label="object now")]
        if any(o.moved for o in scenario.objects):
            out.append(Patch(fc="none", ec="grey", ls="--", label="object in training"))
        return out
    return []


def _extent(art, curves, margin=0.08):
    pts = [p[:, :2] for _, p, _ in curves]
    for _, _, train, test, size, _ in _objects(art["scenario"]):
        r = float(np.max(size[:2]))
        for c in (train, test):
            pts.append(np.array([c[:2] - r, c[:2] + r]))
    pts = np.vstack(pts)
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return lo, hi


def _title(art) -> str:
    s = art["scenario"]
    moved = [o.name for o in s.objects if o.moved]
    what = f"moved since training: {', '.join(moved)}" if moved else "no object moved"
    return f"scenario '{s.name}' ({what})"


# ---------------------------------------------------------------- the figures


def _plot_curves_2d(ax, curves, axes=(0, 1)):
    """The trajectories on a 2-D axis; xi_R-type lines wide and underneath, so the
    xi_H drawn over them shows where the two coincide."""
    handles = []
    for label, p, index in curves:
        colour, ls = _style(label)
        wide = label.startswith("xi_R")
        (line,) = ax.plot(
            p[:, axes[0]],
            p[:, axes[1]],
            color=colour,
            ls=ls,
            lw=3.5 if wide else 1.8,
            label=label,
            zorder=3 if wide else 4,
        )
        handles.append(line)
        if index is not None and label.startswith(("xi_R", "xi_H")):
            ax.plot(
                p[index, axes[0]],
                p[index, axes[1]],
                "o",
                color=colour,
                ms=6,
                zorder=5,
                mec="black",
                mew=0.5,
            )
    return handles


def _top(art, curves):
    lo, hi = _extent(art, curves)
    height = 6.5
    width = float(np.clip((height - 0.9) * (hi[0] - lo[0]) / (hi[1] - lo[1]), 3.5, 9.0))
    fig = _new_figure((width + 2.6, height))
    ax = fig.add_subplot()
    objects = _draw_objects_2d(ax, art["scenario"], legend=True)
    lines = _plot_curves_2d(ax, curves)
    start, goal = art["robot"].fk(art["start"]), art["robot"].fk(art["goal"])
    ends = [
        ax.plot(*start[:2], "^", color="black", ms=10, label="start", zorder=6)[0],
        ax.plot(*goal[:2], "*", color="black", ms=13, label="goal", zorder=6)[0],
    ]
    c = next((c for c in art["corrections"] if c["delta"] is not None), None)
    if c is not None:
        d = np.round(c["delta"], 3).tolist()
        ax.text(
            0.02,
            0.02,
            f"Delta = o_train - o_now\n= {d} m",
            transform=ax.transAxes,
            fontsize=9,
            bbox={"fc": "white", "ec": "0.8"},
        )
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.set_title(
        f"{_title(art)}\nend effector seen from above (dots: the push waypoint)", fontsize=10
    )
    fig.legend(handles=ends + lines + objects, loc="outside right upper", fontsize=8)
    return fig


def _three_d(art, curves):
    fig = _new_figure((8.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    lo, hi = _extent(art, curves)
    xx, yy = np.meshgrid([lo[0], hi[0]], [lo[1], hi[1]])
    ax.plot_surface(xx, yy, np.zeros_like(xx), color="tan", alpha=0.25, shade=False)
    for label, p, index in curves:
        colour, ls = _style(label)
        wide = label.startswith("xi_R")
        ax.plot(
            p[:, 0], p[:, 1], p[:, 2], color=colour, ls=ls, lw=3.5 if wide else 1.8, label=label
        )
        if index is not None and label.startswith(("xi_R", "xi_H")):
            ax.scatter(*p[index], color=colour, s=20)
    for name, _, train, test, _, colour in _objects(art["scenario"]):
        moved = bool(np.linalg.norm(train - test) > 1e-9)
        for pos, face, tag in ((train, "none", " (training)"), (test, colour, "")):
            if pos is train and not moved:
                continue
            ax.scatter(
                *pos,
                s=120,
                facecolors=face,
                edgecolors=colour if moved else "black",
                marker="s",
                depthshade=False,
            )
            ax.plot([pos[0]] * 2, [pos[1]] * 2, [0, pos[2]], color="grey", lw=0.8, ls=":")
            ax.text(
                pos[0],
                pos[1],
                pos[2] + 0.03,
                name + (tag if moved else ""),
                fontsize=8,
                color="grey" if pos is train else "black",
            )
    start, goal = art["robot"].fk(art["start"]), art["robot"].fk(art["goal"])
    ax.scatter(*start, marker="^", color="black", s=60, label="start")
    ax.scatter(*goal, marker="*", color="black", s=90, label="goal")
    top = max(float(np.max([p[:, 2].max() for _, p, _ in curves])), 0.2) + 0.05
    bottom = min(float(np.min([p[:, 2].min() for _, p, _ in curves])) - 0.02, 0.0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(bottom, top)
    ax.set_box_aspect((hi[0] - lo[0], hi[1] - lo[1], top - bottom))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=28, azim=-60)
    title = f"{_title(art)}\ntable at z = 0 (tan), objects as squares"
    if bottom < 0:
        title += f"; a trajectory dips to z = {bottom + 0.02:.2f} m, below the table"
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    return fig


def _ik_rows(robot, rows, seed0):
    """IK (gripper down) of rows of EE positions, in serpentine order so each seed
    is the solution next door; unreachable points are left out.
    Returns (positions (P, 3), configurations (P, dof))."""
    positions, qs = [], []
    seed = np.asarray(seed0, dtype=float)
    for j, row in enumerate(rows):
        for p in row if j % 2 == 0 else row[::-1]:
            for s in (seed, seed0):
                try:
                    q = robot.ik(p, s, orientation=DOWN)
                except UnreachableError:
                    continue
                positions.append(p)
                qs.append(q)
                seed = q
                break
    dof = len(np.asarray(seed0))
    return np.reshape(positions, (-1, 3)), np.reshape(qs, (-1, dof))


def feature_grid(art, n: int = GRID):
    """Two grids of EE positions over the scene, spaced equally (n points along the
    longer side), each point with its IK configuration (gripper down):
    a horizontal one at the first plan's mean height and a vertical x-z one at its
    mean y. Returns {"top": (positions, qs, z), "side": (positions, qs, y)}."""
    robot = art["robot"]
    traj = _ee(robot, art["xi_before"])
    curves = [("xi_R", traj, None)]
    curves += [("", _ee(robot, c["xi_r"]), None) for c in art["corrections"]]
    lo, hi = _extent(art, curves, margin=0.1)
    step = float(np.max(hi - lo)) / (n - 1)
    xs = np.arange(lo[0], hi[0] + step / 2, step)
    ys = np.arange(lo[1], hi[1] + step / 2, step)
    z, y = float(np.mean(traj[:, 2])), float(np.mean(traj[:, 1]))
    zs = np.arange(0.02, max(0.6, float(traj[:, 2].max()) + 0.2) + step / 2, step)
    top = _ik_rows(robot, [[np.array([x, yy, z]) for x in xs] for yy in ys], art["start"])
    side = _ik_rows(robot, [[np.array([x, y, zz]) for x in xs] for zz in zs], art["start"])
    return {"top": (*top, z), "side": (*side, y)}


def feature_values(feature_set, qs) -> np.ndarray:
    """(P, M) value of each feature at each configuration (FeatureSet.values)."""
    if len(qs) == 0:
        return np.zeros((0, len(feature_set)))
    return np.asarray(feature_set.values(np.asarray(qs, float)))


def _draw_objects_side(ax, scenario, y: float, near: float = 0.25):
    """Objects within `near` of the slice y, at (x, z): training grey and hollow;
    one the slice does not cut is drawn faint, with how far off the slice it is
    (its features still shape the values drawn there)."""
    for name, shape, train, test, size, colour in _objects(scenario):
        moved = bool(np.linalg.norm(train - test) > 1e-9)
        half = size[1] / 2 if shape == "box" else size[0]  # box y extent; cylinder radius
        for pos, now in ((train, False), (test, True)):
            off = pos[1] - y
            if (not now and not moved) or abs(off) > near:
                continue
            cut = abs(off) <= half
            ax.plot(
                pos[0],
                pos[2],
                "s",
                ms=10,
                zorder=4,
                mfc=colour if now else "none",
                mec="black" if now else "grey",
                mew=1.5,
                alpha=1.0 if cut else 0.35,
            )
            ax.text(
                pos[0],
                pos[2] + 0.04,
                name
                + ("" if now or not moved else " (training)")
                + ("" if cut else f" ({off:+.2f} m off the slice)"),
                ha="center",
                fontsize=8,
                color="black" if now else "0.35",
                zorder=5,
                bbox=_LABEL_BOX,
            )


def _features(result, art):
    before, after = art["features_before"], art["features_after"]
    grid = feature_grid(art)
    p_top, q_top, z = grid["top"]
    p_side, q_side, y = grid["side"]
    vb, va, vs = (
        feature_values(before, q_top),
        feature_values(after, q_top),
        feature_values(after, q_side),
    )
    names = list(after.names) + [n for n in before.names if n not in after.names]
    realigned, learned, taught, added = set(), set(), {}, set()
    for c in result.corrections:
        realigned |= set(c.extra.get("realigned", []))
        added |= set(c.extra.get("added", []))
        for n in c.extra.get("learned", []):
            learned.add(n)
            taught[n] = c.extra.get("taught_feature")
    repaired = bool(realigned or learned or added)
    start, end = ("BEFORE", "AFTER") if repaired else ("START", "END")
    lo, hi = p_top.min(axis=0), p_top.max(axis=0)
    zhi = p_side[:, 2].max() if len(p_side) else 0.6
    w = 3.2
    h_top = w * (hi[1] - lo[1] + 0.1) / (hi[0] - lo[0] + 0.1)
    fig = _new_figure((3 * w + 1.6, len(names) * (0.75 * h_top + 0.7) + 0.7))
    axes = fig.subplots(len(names), 3, squeeze=False)
    fig.suptitle(
        f"{_title(art)}: the robot's features, phi(q) at EE positions on a grid (gripper down)\n"
        + (
            "BEFORE and AFTER the repair"
            if repaired
            else "at the START and the END of the run (no repair: the features did not change)"
        )
        + f",\nseen from above at z = {z:.2f} m (the plan's mean height); "
        f"{end} also from the side at y = {y:.2f} m",
        fontsize=10,
    )
    traj = _ee(art["robot"], art["xi_before"])
    for row, n in enumerate(names):
        cols = [
            vb[:, before.names.index(n)] if n in before.names else None,
            va[:, after.names.index(n)] if n in after.names else None,
            vs[:, after.names.index(n)] if n in after.names else None,
        ]
        vmax = max([float(v.max()) for v in cols if v is not None and len(v)] + [1e-9])
        sc = None
        for col, v in enumerate(cols):
            ax = axes[row, col]
            side = col == 2
            pts = p_side if side else p_top
            if side:
                _draw_objects_side(ax, art["scenario"], y)
                ax.plot(traj[:, 0], traj[:, 2], color="white", lw=3, zorder=3)
                ax.plot(traj[:, 0], traj[:, 2], color="tab:blue", lw=1.2, zorder=3)
                ax.axhline(0.0, color="tan", lw=3)
                ax.set_xlim(lo[0] - 0.05, hi[0] + 0.05)
                ax.set_ylim(-0.03, zhi + 0.05)
                ax.set_ylabel("z (m)")
            else:
                _draw_objects_2d(ax, art["scenario"])
                ax.plot(traj[:, 0], traj[:, 1], color="white", lw=3, zorder=3)
                ax.plot(traj[:, 0], traj[:, 1], color="tab:blue", lw=1.2, zorder=3)
                ax.set_xlim(lo[0] - 0.05, hi[0] + 0.05)
                ax.set_ylim(lo[1] - 0.05, hi[1] + 0.05)
                ax.set_ylabel("y (m)")
            when = (start, end, f"{end}, side")[col]
            if v is None:
                ax.set_title(f"{when}: no feature '{n}' yet", fontsize=9)
                ax.set_facecolor("0.93")
            else:
                sc = ax.scatter(
                    pts[:, 0],
                    pts[:, 2 if side else 1],
                    c=v,
                    cmap="viridis",
                    vmin=0.0,
                    vmax=vmax,
                    s=9,
                    marker="o",
                    zorder=1,
                )
                note = ""
                if col > 0 and n in realigned:
                    note = "\n(realigned to the object's new position)"
                elif col > 0 and n in learned:
                    note = f"\n(learned from the human's traces; taught: {taught[n]})"
                ax.set_title(f"{when}: {n}{note}", fontsize=9)
            ax.set_aspect("equal")
            ax.set_xlabel("x (m)")
        if sc is not None:
            fig.colorbar(sc, ax=axes[row, :].tolist(), shrink=0.8, label=f"phi_{n}")
    return fig


def _learning(result, art):
    """What the corrections did, one column per correction: the robot's weights
    (a feature learned on the way starts at its first value), the plan's true
    cost, and the push ||u_H|| beside what the features explain of it ||u*||."""
    recs = result.corrections
    fig = _new_figure((11.5, 3.6))
    ax_w, ax_c, ax_u = fig.subplots(1, 3)
    fig.suptitle(f"{_title(art)}: over the corrections", fontsize=10)
    steps = np.arange(len(recs) + 1)
    names = list(result.theta_after)
    for n in names:
        ws = [result.theta_before.get(n, np.nan)] + [c.theta_after.get(n, np.nan) for c in recs]
        ax_w.plot(steps, ws, "o-", label=n, ms=4)
    ax_w.set_xlabel("after correction")
    ax_w.set_ylabel("theta")
    ax_w.set_title("the robot's weights", fontsize=9)
    ax_w.legend(fontsize=7)
    costs = [result.true_cost_before] + [c.true_cost_after for c in recs]
    ax_c.plot(steps, costs, "o-", color="black", ms=4)
    ax_c.set_xlabel("after correction")
    ax_c.set_ylabel("true cost of the plan")
    ax_c.set_title("the human's cost of the robot's plan", fontsize=9)
    for ax in (ax_w, ax_c):
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
    if recs:
        k = np.arange(1, len(recs) + 1)
        pushes = art.get("corrections", [])
        detected = [
            float(p["detection"].u_star.norm) if p.get("detection") is not None else np.nan
            for p in pushes[: len(recs)]
        ] + [np.nan] * (len(recs) - len(pushes))
        ax_u.bar(k - 0.27, [c.u_h_norm for c in recs], 0.27, label="||u_H|| (the push)")
        ax_u.bar(k, detected, 0.27, label="||u*|| as detected")
        ax_u.bar(k + 0.27, [c.u_star_norm for c in recs], 0.27, label="||u*|| after any repair")
        ax_u.set_xticks(k)
        ax_u.legend(fontsize=7)
    else:
        ax_u.text(0.5, 0.5, "no corrections", ha="center", va="center", transform=ax_u.transAxes)
    ax_u.set_xlabel("correction")
    ax_u.set_ylabel("Nm")
    ax_u.set_title("push against what the features explain", fontsize=9)
    return fig


def threshold(model, level: float = 0.5, lo: float = 1e-8, hi: float = 1e8) -> float:
    """The beta at which P(E = 1 | beta) = level for a RelevanceModel (bisection in
    log beta; P rises with beta). NaN if it does not cross `level` in [lo, hi]."""
    f_lo, f_hi = model.p_relevant(lo) - level, model.p_relevant(hi) - level
    if f_lo * f_hi > 0:
        return float("nan")
    a, b = np.log(lo), np.log(hi)
    for _ in range(100):
        m = (a + b) / 2
        if (model.p_relevant(float(np.exp(m))) - level) * f_lo > 0:
            a = m
        else:
            b = m
    return float(np.exp((a + b) / 2))


def _betas(result, art):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    model = art["relevance"]
    level = 0.5
    policy = art.get("policy")
    beta_star = threshold(model, level)
    diag_star = beta_star
    if policy is not None:
        diag_star = threshold(policy.relevance or model, policy.level())
    n = max(len(result.corrections), 1)
    fig = _new_figure((8.0, 4.6 * n))
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    floor = 1e-3
    for ax, (i, c) in zip(axes, enumerate(result.corrections)):
        x = c.extra
        bars = [("beta-hat\nas detected", x.get("beta_detected", c.beta), "tab:blue", beta_star)]
        if x.get("beta_after") is not None:
            bars.append(("beta-hat\nafter repair", x["beta_after"], "tab:green", beta_star))
        for f in (x.get("diagnosis") or {}).get("features", []):
            colour = "tab:purple" if f["explains"] else "tab:grey"
            bars.append((f"beta_Delta\n{f['name']}", f["beta_delta"], colour, diag_star))
        values = [max(float(b[1]), floor) for b in bars]
        xs = np.arange(len(bars))
        ax.bar(xs, values, color=[b[2] for b in bars], width=0.6)
        for xi, b, v in zip(xs, bars, values):
            ax.text(xi, v * 1.15, f"{b[1]:.3g}", ha="center", va="bottom", fontsize=9)
        ax.set_xticks(xs, [b[0] for b in bars], fontsize=9)
        ax.set_yscale("log")
        top = max(values + [beta_star if np.isfinite(beta_star) else 1.0])
        ax.set_ylim(min(values) / 10, top * 20)
        ax.set_xlim(-0.6, len(bars) - 0.4)
        if np.isfinite(beta_star):
            ax.axhline(beta_star, color="black", ls="--", lw=1.2)
        if np.isfinite(diag_star) and abs(diag_star - beta_star) > 1e-9 * beta_star:
            ax.axhline(diag_star, color="tab:red", ls=":", lw=1.2)
        ax.set_ylabel("confidence beta (log)")
        decision = x.get("decision", "-")
        fixed = ", ".join(x.get("realigned", []) + x.get("learned", []))
        ax.set_title(
            f"{_title(art)}\ncorrection {i + 1} at waypoint {c.index}: decision {decision}"
            + (f" ({fixed})" if fixed else ""),
            fontsize=10,
        )
        handles = [
            Line2D(
                [],
                [],
                color="black",
                ls="--",
                label=f"threshold: P(E=1 | beta) = {level} at beta = {beta_star:.3g}",
            ),
            Patch(color="tab:purple", label="beta_Delta: explains (feature tied to the object)"),
            Patch(color="tab:grey", label="beta_Delta: does not explain"),
        ]
        if not (x.get("diagnosis") or {}).get("features"):
            handles = handles[:1]
            why = (
                "beta-hat is above the threshold: no diagnosis, no beta_Delta"
                if x.get("decision") == "aligned"
                else "no object moved since training: no beta_Delta; a feature is missing"
                if x.get("decision") == "missing"
                else "no beta_Delta"
            )
            ax.text(0.98, 0.84, why, transform=ax.transAxes, ha="right", fontsize=8, color="0.3")
        if np.isfinite(diag_star) and abs(diag_star - beta_star) > 1e-9 * beta_star:
            handles.append(
                Line2D(
                    [],
                    [],
                    color="tab:red",
                    ls=":",
                    label=f"policy's threshold for beta_Delta: {diag_star:.3g}",
                )
            )
        ax.legend(handles=handles, loc="upper right", fontsize=8)
    if not result.corrections:
        axes[0].text(0.5, 0.5, "no corrections", ha="center", transform=axes[0].transAxes)
        axes[0].set_axis_off()
    return fig


# ---------------------------------------------------------------- the paper's numbers


def table(result) -> list[dict]:
    """Per correction, the numbers Section V reports: Phi(xi_R), Phi(xi_H) with the
    features the robot judged the push with, Phi(xi_R + Delta), Phi(xi_H + Delta),
    ||u*_Delta|| and beta_Delta per feature (when a diagnosis ran), Phi with the
    repaired features, ||u_H||, ||u*|| and beta-hat as detected and after the repair,
    the decision and the weights. JSON-ready."""
    art = getattr(result, "artifacts", None) or {}
    pushes = art.get("corrections", [])
    out = []
    for i, c in enumerate(result.corrections):
        x = c.extra
        p = pushes[i] if i < len(pushes) else None
        d = p["detection"] if p else None
        judged = list(p["feature_set"].names) if p else list(c.phi_r)
        diag = {f["name"]: f for f in (x.get("diagnosis") or {}).get("features", [])}
        repaired = bool(x.get("realigned") or x.get("learned"))
        rows = []
        for n in judged + [n for n in c.phi_r if n not in judged]:
            k = judged.index(n) if n in judged else None
            f = diag.get(n)
            rows.append(
                {
                    "feature": n,
                    "phi_r": float(d.phi_r[k]) if d is not None and k is not None else None,
                    "phi_h": float(d.phi_h[k]) if d is not None and k is not None else None,
                    "phi_r_shifted": f["phi_r_shifted"] if f else None,
                    "phi_h_shifted": f["phi_h_shifted"] if f else None,
                    "u_star_delta_norm": f["u_star_norm"] if f else None,
                    "beta_delta": f["beta_delta"] if f else None,
                    "explains": f["explains"] if f else None,
                    "phi_r_repaired": c.phi_r.get(n) if repaired else None,
                    "phi_h_repaired": c.phi_h.get(n) if repaired else None,
                    "theta_before": c.theta_before.get(n),
                    "theta_after": c.theta_after.get(n),
                }
            )
        out.append(
            {
                "correction": i + 1,
                "index": c.index,
                "u_h_norm": c.u_h_norm,
                "u_star_norm_detected": float(d.u_star.norm) if d is not None else None,
                "u_star_norm": c.u_star_norm,
                "beta_detected": x.get("beta_detected", c.beta),
                "beta_after": x.get("beta_after"),
                "beta": c.beta,
                "beta_kind": c.beta_kind,
                "u_star_status": c.u_star_status,
                "decision": x.get("decision"),
                "moved_object": (x.get("diagnosis") or {}).get("moved_object"),
                "delta": (x.get("diagnosis") or {}).get("delta"),
                "realigned": x.get("realigned", []),
                "learned": x.get("learned", []),
                "true_cost_before": c.true_cost_before,
                "true_cost_after": c.true_cost_after,
                "features": rows,
            }
        )
    return out


def format_table(result) -> str:
    """:func:`table` as text, one block per correction."""

    def num(v, fmt=".4f", width=9):
        return f"{'-':>{width}}" if v is None else f"{v:>{width}{fmt}}"

    out = []
    for t in table(result):
        fixed = ", ".join(
            [f"realigned {n}" for n in t["realigned"]] + [f"learned {n}" for n in t["learned"]]
        )
        out.append(
            f"correction {t['correction']} at waypoint {t['index']}: decision "
            f"{t['decision'] or '-'}" + (f" ({fixed})" if fixed else "")
        )
        after = t["beta_after"] is not None
        out.append(
            f"  ||u_H|| = {t['u_h_norm']:.4f}   ||u*|| = {num(t['u_star_norm_detected'], width=0)}"
            + (f" -> {t['u_star_norm']:.4f} after the repair" if after else "")
            + f"   beta-hat = {t['beta_detected']:.4g}"
            + (f" -> {t['beta_after']:.4g}" if after else "")
            + ("" if t["beta_kind"] == "finite" else f" ({t['beta_kind']})")
        )
        if t["delta"] is not None:
            d = np.round(t["delta"], 3).tolist()
            out.append(f"  moved object: {t['moved_object']}, Delta = {d}")
        rep = any(r["phi_r_repaired"] is not None for r in t["features"])
        head = (
            f"  {'feature':<10} {'Phi(xi_R)':>9} {'Phi(xi_H)':>9} {'Phi(R+D)':>9} "
            f"{'Phi(H+D)':>9} {'||u*_D||':>9} {'beta_D':>9}"
        )
        if rep:
            head += " " + "Phi'(xi_R)".rjust(10) + " " + "Phi'(xi_H)".rjust(10)
        out.append(head + "   theta")
        for r in t["features"]:
            line = (
                f"  {r['feature']:<10} {num(r['phi_r'])} {num(r['phi_h'])} "
                f"{num(r['phi_r_shifted'])} {num(r['phi_h_shifted'])} "
                f"{num(r['u_star_delta_norm'])} {num(r['beta_delta'], '.4g')}"
            )
            if rep:
                line += (
                    f" {num(r['phi_r_repaired'], width=10)} {num(r['phi_h_repaired'], width=10)}"
                )
            tb, ta = r["theta_before"], r["theta_after"]
            line += f"   {'-' if tb is None else f'{tb:.4f}'} -> {ta:.4f}"
            out.append(line)
        notes = (["Phi': with the repaired features"] if rep else []) + (
            ["R+D, H+D: xi_R, xi_H shifted by Delta"] if t["delta"] is not None else []
        )
        if notes:
            out.append(f"  ({'; '.join(notes)})")
        out.append(
            f"  true cost of the plan: {t['true_cost_before']:.4f} -> {t['true_cost_after']:.4f}"
        )
    if not out:
        out.append("no corrections: the human was satisfied with the first plan")
    return "\n".join(out)
