"""Algorithm 1 (the online loop of Section III) on the bundled scenarios, with
the PyBullet simulation (u_H sensed from joint torques) and without it (u_H is
the simulated human's exact push), plus the loop's pieces: detect, the stop
rule, the low-confidence hook and the command line."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import corrigible
import numpy as np
import pytest
from corrigible import optimal_correction
from corrigible.human import Push
from corrigible.loop import Learner, algorithm1
from corrigible.runner import (
    format_report,
    make_human,
    make_learner,
    make_scene,
    run_scenario,
)
from corrigible.scenario import bundled, endpoints, load, parse

# The update moves a weight by alpha * Gamma * (Phi_H - Phi_R). For an explained
# push (vase) the vase weight rose by 0.031 (measured, both runs); for the
# unexplained ones every weight moved by at most 0.0007 (laptop_moved) and
# 0.00001 (missing_feature). "Barely moves" is |delta theta| < THETA_STILL,
# 7x the largest measured and still 6x below the explained rise.
THETA_STILL = 0.005
# True cost change for the unexplained pushes: 0.0038 out of 23.03 (laptop_moved),
# below 1e-6 (missing_feature), against 0.06 out of 2.47 for vase.
COST_STILL = 1e-3  # relative

SIM = [pytest.param(False, id="exact-push"), pytest.param(True, id="pybullet")]


@pytest.fixture(scope="module")
def runs():
    """{(scenario, simulate): (Scenario, RunResult)}, each run once (about 0.3 s each)."""
    cache = {}

    def get(name: str, simulate: bool):
        if (name, simulate) not in cache:
            s = load(name)
            cache[name, simulate] = (s, run_scenario(s, simulate=simulate))
        return cache[name, simulate]

    return get


@pytest.fixture(scope="module")
def panda():
    return corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")


def only_correction(result):
    assert len(result.corrections) == 1
    return result.corrections[0]


def gamma_of(beta: float) -> float:
    return corrigible.RelevanceModel().p_relevant(beta)


# ---------------------------------------------------------------- the paper's results


@pytest.mark.parametrize("simulate", SIM)
def test_vase_is_explained_the_weight_rises_and_the_true_cost_drops(runs, simulate):
    s, r = runs("vase", simulate)
    c = only_correction(r)
    # Measured: beta 338 in both (397 with the mean sensed torque), Gamma 1.000.
    assert c.beta_kind == "finite" and c.beta > 10
    assert gamma_of(c.beta) > 0.5 and c.gamma > 0.5
    assert c.gamma == pytest.approx(gamma_of(c.beta))
    assert c.u_star_status == "converged"
    rise = c.theta_after["vase"] - c.theta_before["vase"]
    assert rise > 0.02  # 0.2 -> 0.231
    assert abs(c.theta_after["laptop"] - c.theta_before["laptop"]) < rise / 10
    assert c.theta_before == r.theta_before == {"laptop": 1.0, "vase": 0.2}
    assert r.theta_after == c.theta_after
    # The replanned trajectory is better by the human's own measure (2.474 -> 2.414).
    assert r.true_cost_after < r.true_cost_before - 0.03
    assert c.true_cost_before == pytest.approx(r.true_cost_before)
    assert c.true_cost_after == pytest.approx(r.true_cost_after)
    assert c.plan_status == "converged"
    assert r.extra["scenario"] == {
        "name": s.name,
        "source": s.source,
        "simulated": simulate,
        "moved": [],
    }
    assert not np.array_equal(r.xi_after, r.xi_before)


@pytest.mark.parametrize("simulate", SIM)
def test_moved_laptop_is_not_explained_and_theta_barely_moves(runs, simulate):
    _, r = runs("laptop_moved", simulate)
    c = only_correction(r)
    # Measured: beta 0.107, Gamma 0.177 (both runs); ||u*|| about half of ||u_H||.
    assert c.beta < 0.5 and c.gamma < 0.5
    assert c.gamma == pytest.approx(gamma_of(c.beta))
    assert 0 < c.u_star_norm < c.u_h_norm
    for n in c.theta_before:
        assert abs(c.theta_after[n] - c.theta_before[n]) < THETA_STILL, n
    change = abs(r.true_cost_after - r.true_cost_before)
    assert change < COST_STILL * r.true_cost_before
    assert r.extra["scenario"]["moved"] == ["laptop"]


@pytest.mark.parametrize("simulate", SIM)
def test_missing_feature_is_not_explained_and_theta_barely_moves(runs, simulate):
    _, r = runs("missing_feature", simulate)
    c = only_correction(r)
    # The push is down, toward the table; neither far-away object's feature changes,
    # so u* = 0. Measured: beta 0.067, Gamma 0.136 (exact and sensed alike).
    assert c.u_star_norm == 0.0
    assert c.beta < 0.5 and c.gamma < 0.5
    for n in c.theta_before:
        assert abs(c.theta_after[n] - c.theta_before[n]) < THETA_STILL, n
    assert abs(r.true_cost_after - r.true_cost_before) < COST_STILL * r.true_cost_before


@pytest.mark.parametrize("name", ["vase", "laptop_moved", "missing_feature"])
def test_the_sensed_push_is_close_to_the_exact_one(runs, name):
    s, exact = runs(name, False)
    _, sensed = runs(name, True)
    a, b = only_correction(exact), only_correction(sensed)
    # The same human pushes at the same waypoint with the same force ...
    assert a.index == b.index and np.allclose(a.force, b.force)
    # ... and the force read off the sensed torques gives u_H at that waypoint
    # (sim.estimate_force). Measured ratio sensed/exact: 1 + 8e-9 (vase), 2e-9
    # (laptop_moved), 3e-9 (missing_feature); the mean sensed torque, which the
    # loop used before, was 1.012, 1.012 and 1.035.
    ratio = b.u_h_norm / a.u_h_norm
    assert abs(ratio - 1.0) < 1e-6, ratio
    # The conclusion about the push does not depend on how u_H was obtained.
    assert (a.gamma > 0.5) == (b.gamma > 0.5)


def test_the_sensed_push_points_the_way_of_the_exact_one(panda):
    s = load("vase")
    start, goal = endpoints(s, panda)
    learner = make_learner(s, panda)
    human = make_human(s, panda, np.random.default_rng(s.seed))
    xi = learner.plan(start, goal, s.waypoints).xi
    push = human.correct(xi, learner.deformation)
    with make_scene(s) as scene:
        run = scene.execute(xi, push=(push.index, push.force, 0.25))
    sensed = run.u_h
    cos = sensed @ push.u / (np.linalg.norm(sensed) * np.linalg.norm(push.u))
    assert cos > 0.95, cos  # measured 0.9992
    # What the loop is given: the sensed force mapped to the push's waypoint.
    err = np.linalg.norm(run.u_h_at_waypoint - push.u) / np.linalg.norm(push.u)
    assert err < 1e-6, err


def test_format_report_names_what_happened(runs):
    s, r = runs("vase", False)
    text = format_report(s, r)
    c = r.corrections[0]
    assert "scenario: vase" in text and "correction 1: waypoint 13" in text
    assert f"beta-hat = {c.beta:.4g}" in text
    assert f"{r.true_cost_before:.4f} before, {r.true_cost_after:.4f} after" in text


def test_format_report_shows_a_feature_learned_at_the_correction():
    """The missing feature is learned at the first correction: it had no weight
    before, and the report says so instead of failing."""
    from corrigible.repair import ExactTeacher

    s = dataclasses.replace(load("missing_feature"), learner_model="frozen")
    robot = corrigible.Robot.from_urdf(s.urdf, s.ee_link)
    teacher = ExactTeacher(make_human(s, robot, np.random.default_rng(0)))
    r = run_scenario(s, simulate=False, repair=True, teacher=teacher)
    c = r.corrections[0]
    new = [n for n in c.theta_after if n not in c.theta_before]
    assert new, "the missing feature should have been learned"
    text = format_report(s, r)
    assert f"(new) -> {c.theta_after[new[0]]:.4f}" in text


# ---------------------------------------------------------------- Learner.detect


@pytest.fixture(scope="module")
def vase_world(panda):
    """(learner, xi_R) on the vase scenario's geometry."""
    s = load("vase")
    start, goal = endpoints(s, panda)
    learner = make_learner(s, panda)
    return learner, learner.plan(start, goal, s.waypoints).xi


@pytest.mark.parametrize("index, seed", [(13, 0), (8, 0), (4, 0)])
def test_detect_a_push_the_features_explain_exactly(vase_world, index, seed):
    learner, xi = vase_world
    fs, deform = learner.feature_set, learner.deformation
    # Some push changes the features; the smallest push making the same change
    # (over the features detect will look at: those that changed) is u_H.
    u0 = np.random.default_rng(seed).normal(size=7) * 2.0
    phi_r, phi_0 = fs.phi(xi), fs.phi(deform.apply(xi, u0, index))
    changed = [n for n, a, b in zip(fs.names, phi_r, phi_0) if abs(b - a) > 1e-3]
    assert changed
    target = [phi_0[fs.names.index(n)] for n in changed]
    u_h = optimal_correction(fs, xi, target, deform, index, changed).check().u
    d = learner.detect(xi, u_h, index)
    assert d.u_star.converged
    assert np.allclose(d.u_star.u, u_h, atol=1e-6)
    # Two solves of the same problem agree to ~3e-8 relative (the feasible-path
    # u* of issue 14), which can leave ||u_H||^2 - ||u*||^2 above the exact-tie
    # tolerance (1e-9 relative): the kind may say "finite", beta is at its cap.
    assert d.beta_kind in ("capped", "finite") and d.beta == 1e6
    assert d.p_relevant > 0.99 and d.explained
    assert np.allclose(d.phi_h, fs.phi(deform.apply(xi, u_h, index)))


@pytest.mark.parametrize("size", [0.5, 2.0, 5.0])
@pytest.mark.parametrize("effort, k", [(None, None), (0.3, 3.0)])
def test_detect_a_push_orthogonal_to_every_feature_gradient(vase_world, size, effort, k):
    base, xi = vase_world
    learner = Learner(base.feature_set, base.theta, base.deformation, effort=effort or 1.0, k=k)
    fs, deform, index = learner.feature_set, learner.deformation, 8
    # d Phi / d u at this index: sum_t shape_t * d Phi / d q_t, (M, dof).
    jac = fs.jacobian(xi).reshape(len(fs), xi.shape[0], xi.shape[1])
    grad = np.einsum("t,mtj->mj", deform.shape(index), jac)
    null = np.linalg.svd(grad)[2][len(fs) :]  # rows orthogonal to every gradient
    u_h = null.T @ np.random.default_rng(3).normal(size=null.shape[0])
    u_h *= size / np.linalg.norm(u_h)
    assert np.abs(grad @ u_h).max() < 1e-12
    d = learner.detect(xi, u_h, index)
    # To first order nothing changed (measured |delta Phi| < 1e-4 at ||u|| = 5),
    # so no correction is needed: u* = 0 and beta-hat has its closed form.
    assert np.abs(d.phi_h - d.phi_r).max() < learner.feature_tolerance
    assert d.u_star.converged and d.u_star.norm == 0.0
    kk = 7.0 if k is None else k
    assert d.beta == pytest.approx(kk / (2 * learner.effort * size**2), rel=1e-12)
    assert d.beta_kind == "finite"
    assert d.p_relevant == pytest.approx(learner.relevance.p_relevant(d.beta))


def test_detect_with_another_feature_set(vase_world, panda):
    learner, xi = vase_world
    s = load("vase")
    from corrigible.scenario import build_features

    only_vase = build_features(s, ["vase"], "train", panda)
    u = np.array([1.0, -0.5, 0.3, 0.2, 0.0, 0.4, -0.1])
    d = learner.detect(xi, u, 10, feature_set=only_vase)
    assert d.phi_r.shape == (1,) and d.phi_r[0] == pytest.approx(only_vase.phi(xi)[0])


# ---------------------------------------------------------------- algorithm1's control flow


class ScriptedHuman:
    """A SimulatedHuman whose pushes follow a script: each entry restricts the
    push to those features, or is None for 'no push' (the human is satisfied)."""

    def __init__(self, human, script):
        self.human, self.script, self.calls = human, list(script), 0

    def true_cost(self, xi):
        return self.human.true_cost(xi)

    def choose_index(self, xi, deformation):
        return self.human.choose_index(xi, deformation)

    def correct(self, xi, deformation, index=None):
        step = self.script[self.calls % len(self.script)]
        self.calls += 1
        if step is None:
            return Push(index, np.zeros(len(xi[0])), None, 0.0, 0.0, "converged", xi)
        return self.human.correct(xi, deformation, index=index, features=step)


@pytest.fixture(scope="module")
def mixed():
    """The vase scene, where the human also wants the cup low (a 'table' height
    feature the robot lacks): a push for the vase is explained, one for the
    table is not."""
    text = bundled()["vase"].replace(
        "[learner]", '[[features]]\nname = "table"\nkind = "height"\n\n[learner]'
    )
    text = text.replace("vase = 4.0 }", "vase = 4.0, table = 3.0 }")
    return parse(text, "mixed")


def run_mixed(s, panda, script, corrections, **kw):
    start, goal = endpoints(s, panda)
    learner = make_learner(s, panda)
    human = ScriptedHuman(make_human(s, panda, np.random.default_rng(0)), script)
    result = algorithm1(learner, human, start, goal, s.waypoints, corrections, **kw)
    return learner, human, result


@pytest.mark.parametrize("simulate", SIM)
def test_the_loop_stops_when_the_human_does_not_push(simulate):
    s = load("vase")
    s.human_theta = {n: 0.0 for n in s.human_theta}
    s.corrections = 5
    r = run_scenario(s, simulate=simulate)
    assert r.corrections == []
    assert r.theta_after == r.theta_before
    assert np.array_equal(r.xi_after, r.xi_before)
    assert r.true_cost_before == r.true_cost_after == 0.0
    assert "no corrections" in format_report(s, r)


def test_the_loop_stops_at_the_first_negligible_push(mixed, panda):
    _, human, r = run_mixed(mixed, panda, [["vase"], ["vase"], None, ["vase"]], 10)
    assert len(r.corrections) == 2 and human.calls == 3


def test_min_push_is_the_threshold(mixed, panda):
    # A push smaller than min_push counts as no push.
    _, _, r = run_mixed(mixed, panda, [["vase"]], 3, min_push=1e3)
    assert r.corrections == []


def test_the_low_confidence_hook_runs_exactly_for_the_unexplained_pushes(mixed, panda):
    seen = []

    def hook(learner, d, context):
        seen.append(d)
        assert not d.explained and d.p_relevant < 0.5
        assert set(context) == {"xi_r", "start", "goal", "extra", "history"}
        context["extra"]["diagnosed"] = len(seen)
        return None  # keep the detection as it is

    script = [["vase"], ["table"], ["vase"], ["table"]]
    learner, _, r = run_mixed(mixed, panda, script, 4, on_low_confidence=hook)
    assert len(r.corrections) == 4
    # Measured: beta 1660, 0.0255, 1582, 0.0256.
    low = [i for i, c in enumerate(r.corrections) if gamma_of(c.beta) < 0.5]
    assert low == [1, 3]
    assert [d.beta for d in seen] == [r.corrections[i].beta for i in low]
    for i, c in enumerate(r.corrections):
        assert c.to_json().get("diagnosed") == (low.index(i) + 1 if i in low else None)


def test_the_hooks_detection_is_the_one_the_update_uses(mixed, panda):
    def hook(learner, d, context):
        # A repair that, say, found the missing feature: the push is now explained.
        return dataclasses.replace(d, beta=50.0, beta_kind="repaired", p_relevant=1.0)

    script = [["table"]]
    _, _, plain = run_mixed(mixed, panda, script, 1)
    learner, _, r = run_mixed(mixed, panda, script, 1, on_low_confidence=hook)
    c, p = r.corrections[0], plain.corrections[0]
    assert p.gamma < 0.5 and p.beta_kind == "finite"
    assert c.beta == 50.0 and c.beta_kind == "repaired"
    assert c.gamma == pytest.approx(gamma_of(50.0)) and c.gamma > 0.99
    # theta <- theta - alpha * Gamma * (Phi_H - Phi_R), clipped at 0.
    for n in c.theta_before:
        step = learner.alpha * c.gamma * (c.phi_h[n] - c.phi_r[n])
        assert c.theta_after[n] == pytest.approx(max(0.0, c.theta_before[n] - step), abs=1e-12)
    # The same push with its own (low) beta moved theta much less.
    moved = sum(abs(c.theta_after[n] - c.theta_before[n]) for n in c.theta_before)
    moved_plain = sum(abs(p.theta_after[n] - p.theta_before[n]) for n in p.theta_before)
    assert moved > 5 * moved_plain


def test_the_hook_is_not_called_for_explained_pushes(mixed, panda):
    def hook(learner, d, context):
        raise AssertionError("called for an explained push")

    _, _, r = run_mixed(mixed, panda, [["vase"]], 2, on_low_confidence=hook)
    assert len(r.corrections) == 2 and all(c.gamma > 0.5 for c in r.corrections)


def test_progress_messages(mixed, panda):
    said = []
    run_mixed(mixed, panda, [["vase"], None], 3, progress=said.append)
    assert said[0].startswith("planning")
    assert any("beta-hat" in m for m in said) and "satisfied" in said[-1]


# ---------------------------------------------------------------- the command line


def corrigible_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "corrigible", *args],
        cwd="/tmp",
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_run_json():
    p = corrigible_cli("run", "vase", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert len(out["corrections"]) == 1
    c = out["corrections"][0]
    assert isinstance(c["beta"], float) and c["beta"] > 10
    assert isinstance(c["u_star_norm"], float) and c["u_star_norm"] > 0
    assert set(c["theta_after"]) == {"laptop", "vase"}
    assert all(isinstance(v, float) for v in c["theta_after"].values())
    assert c["theta_after"]["vase"] > 0.2
    f = out["final"]
    assert f["true_cost_after"] < f["true_cost_before"]
    assert out["scenario"]["simulated"] is True


def test_cli_run_without_simulation_matches_the_library(runs):
    p = corrigible_cli("run", "vase", "--json", "--no-sim")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    r = run_scenario(load("vase"), simulate=False, repair=True)  # what `run` does by default
    assert out["final"]["true_cost_after"] == pytest.approx(r.true_cost_after)
    assert out["corrections"][0]["beta"] == pytest.approx(r.corrections[0].beta)


def test_cli_lists_the_bundled_scenarios():
    p = corrigible_cli("scenarios")
    assert p.returncode == 0, p.stderr
    names = [line.split()[0] for line in p.stdout.splitlines() if line.strip()]
    assert names == [
        "between",
        "laptop_moved",
        "missing_feature",
        "new_object",
        "unknown_identity",
        "vase",
    ]


def test_cli_unknown_scenario():
    p = corrigible_cli("run", "nope")
    assert p.returncode == 2
    assert "'nope'" in p.stderr and "ScenarioError" in p.stderr
    assert p.stdout == ""
