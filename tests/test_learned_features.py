"""The paper's experiment with the robot's features LEARNED in the training
layout (`[learner] model = "learned"`, the default of `corrigible demo`), not
frozen analytic copies: the three cases come out as Section V tells them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from corrigible.errors import ScenarioError
from corrigible.repair import AlignmentPolicy
from corrigible.runner import run_scenario
from corrigible.scenario import bundled, load, parse
from scipy.stats import spearmanr

CASES = ("vase", "laptop_moved", "missing_feature")


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name in CASES:
        scenario = dataclasses.replace(load(name), learner_model="learned")
        out[name] = run_scenario(scenario, simulate=False, repair=True, diagnosis="beta")
    return out


def _first(result):
    assert result.corrections, "the human should have corrected"
    return result.corrections[0]


def _large(result, beta: float) -> bool:
    """beta-hat counts as explaining under the default policy."""
    return AlignmentPolicy().explains(beta, result.artifacts["relevance"])


def test_the_robot_really_uses_learned_features(runs):
    for name, r in runs.items():
        kinds = {f.name: f.kind for f in r.artifacts["features_before"].features}
        assert set(kinds.values()) == {"learned"}, name


def test_vase_correction_is_understood(runs):
    c = _first(runs["vase"])
    assert c.extra["decision"] == "aligned"
    assert _large(runs["vase"], c.extra["beta_detected"])


def test_moved_laptop_is_diagnosed_and_realigned(runs):
    r = runs["laptop_moved"]
    x = _first(r).extra
    assert x["decision"] == "misaligned"
    assert x["diagnosis"]["moved_object"] == "laptop"
    verdicts = {f["name"]: f for f in x["diagnosis"]["features"]}
    assert verdicts["laptop"]["explains"] and not verdicts["vase"]["explains"]
    assert verdicts["laptop"]["beta_delta"] > 10 * verdicts["vase"]["beta_delta"]
    assert x["realigned"] == ["laptop"]
    assert not _large(r, x["beta_detected"]) and _large(r, x["beta_after"])
    assert r.true_cost_after < 0.5 * r.true_cost_before


def test_the_realigned_plan_keeps_away_from_the_new_laptop(runs):
    r = runs["laptop_moved"]
    laptop = r.artifacts["scenario"].positions("test")["laptop"]
    robot = r.artifacts["robot"]

    def closest(xi):
        return min(np.linalg.norm(robot.fk(q) - laptop) for q in xi)

    assert closest(r.xi_after) > closest(r.xi_before) + 0.05


def test_missing_feature_is_learned_and_then_explains_the_push(runs):
    r = runs["missing_feature"]
    x = _first(r).extra
    assert x["decision"] == "missing"
    assert x["taught_feature"] == "table"
    assert not _large(r, x["beta_detected"]) and _large(r, x["beta_after"])
    assert x["beta_after"] > 10 * x["beta_detected"]
    assert r.true_cost_after < 0.5 * r.true_cost_before


def test_the_learned_missing_feature_ranks_held_out_states_like_the_true_one(runs):
    r = runs["missing_feature"]
    after = r.artifacts["features_after"]
    name = _first(r).extra["learned"][0]
    truth = r.artifacts["human_features"]
    xi = r.artifacts["corrections"][0]["xi_r"]
    rng = np.random.default_rng(11)
    lim = r.artifacts["robot"].joint_limits()
    qs = np.clip(
        xi[rng.integers(0, len(xi), 400)] + 0.3 * rng.standard_normal((400, xi.shape[1])),
        lim[:, 0],
        lim[:, 1],
    )
    mine = after.waypoint_values(qs)[:, after.names.index(name)]
    rho = spearmanr(mine, truth.waypoint_values(qs)[:, truth.names.index("table")])[0]
    print(f"\nSpearman rho of the learned feature on 400 held-out states: {rho:.3f}")
    assert rho >= 0.9


def test_inputs_are_read_from_the_scenario():
    text = bundled()["laptop_moved"]
    assert parse(text).learner_inputs == ["position", "objects"]
    assert parse(text.replace('inputs = ["position", "objects"]\n', "")).learner_inputs == [
        "position",
        "rotation",
        "objects",
    ]
    with pytest.raises(ScenarioError, match="inputs"):
        parse(text.replace('inputs = ["position", "objects"]', 'inputs = ["q"]'))
