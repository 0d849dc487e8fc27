"""The paper's experiment with the robot's features LEARNED in the training
layout (`[learner] model = "learned"`, `corrigible demo --model learned`), not
frozen analytic copies, under the paper's rule: the vase and missing-feature
cases come out as Section V tells them; the moved laptop does not yet (see
the xfail's reason)."""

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
    # As in the paper: the push is explained by the robot's own (learned)
    # features, the vase weight rises and the true cost falls. Measured with
    # FERL's softplus head: |u*| 1.9845 of 1.9942 Nm, vase 0.2 -> 0.2083, cost
    # 3.5342 -> 3.5254. With a linear, clamped head u* was 0: the learned vase
    # feature was clamped to 0 where the plan passed.
    r = runs["vase"]
    c = _first(r)
    assert c.extra["decision"] == "aligned"
    assert _large(r, c.extra["beta_detected"])
    assert c.u_star_norm >= 0.8 * c.u_h_norm
    assert c.theta_after["vase"] > c.theta_before["vase"]
    assert r.true_cost_after < r.true_cost_before


LAPTOP_NOT_YET = pytest.mark.xfail(
    strict=True,
    reason="with FERL's softplus head the realigned learned laptop explains 63 % of the push "
    "(|u*_Delta| 7.96 of 12.66 Nm, beta_Delta 0.12): 'undecided'. Over six training seeds "
    "0 of 6 were realigned (4 undecided, 2 missing); the linear head's 2 of 6 (4 missing) "
    "included seed 0, where this used to pass. README, known limits.",
)


@LAPTOP_NOT_YET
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


@LAPTOP_NOT_YET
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
    # The features, repaired, explain the push (scale-free: u* after the repair
    # against u_H; beta-hat's ratio depends on the push's size). Measured:
    # |u*| 8.61 -> 12.80 of 13.32 Nm, beta-hat 0.113 -> 0.859.
    assert _first(r).u_star_norm >= 0.8 * _first(r).u_h_norm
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
