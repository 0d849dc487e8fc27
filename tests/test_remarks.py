"""The paper's remarks (Section IV-C), each on a bundled scenario, through Algorithm 2."""

import numpy as np
import pytest
from corrigible.repair import AlignmentPolicy
from corrigible.runner import run_scenario
from corrigible.scenario import load, parse


def first(result):
    assert result.corrections, "the human should have corrected"
    return result.corrections[0]


def test_a_moved_object_realigns_the_laptop_feature_only():
    r = run_scenario(load("laptop_moved"), simulate=False, repair=True, diagnosis="beta")
    c = first(r)
    x = c.extra
    assert x["decision"] == "misaligned"
    assert x["realigned"] == ["laptop"]
    verdicts = {f["name"]: f for f in x["diagnosis"]["features"]}
    assert verdicts["laptop"]["explains"] and not verdicts["vase"]["explains"]
    assert verdicts["laptop"]["beta_delta"] > 10 * verdicts["vase"]["beta_delta"]
    assert x["beta_detected"] < 0.5 < x["beta_after"]
    assert r.true_cost_after < 0.5 * r.true_cost_before


def test_a_correction_near_an_object_that_did_not_move_is_aligned():
    c = first(run_scenario(load("vase"), simulate=False, repair=True, diagnosis="beta"))
    assert c.extra["decision"] == "aligned"
    assert "diagnosis" not in c.extra


def test_a_new_object_gets_a_shifted_copy_of_the_feature_it_behaves_like():
    r = run_scenario(load("new_object"), simulate=False, repair=True, diagnosis="beta")
    x = first(r).extra
    assert x["decision"] == "misaligned"
    assert x["added"] == ["laptop@phone"]
    assert x["realigned"] == []  # the laptop keeps its own feature
    assert x["diagnosis"]["kind"] == "new:phone"
    assert x["beta_after"] > x["beta_detected"]
    assert "laptop@phone" in r.theta_after and "laptop" in r.theta_after
    assert r.true_cost_after < r.true_cost_before


def test_object_uncertainty_infers_which_object_moved():
    x = first(
        run_scenario(load("unknown_identity"), simulate=False, repair=True, diagnosis="beta")
    ).extra
    pairings = {p["object"]: p["p"] for p in x["diagnosis"]["pairings"]}
    assert set(pairings) == {"laptop", "vase"}
    assert pytest.approx(sum(pairings.values())) == 1.0
    assert pairings["laptop"] > 2 * pairings["vase"], pairings  # measured 0.79 vs 0.21
    assert x["diagnosis"]["moved_object"] == "laptop"
    assert x["decision"] == "misaligned" and x["realigned"] == ["laptop"]


def test_a_multi_object_feature_loses_weight_when_its_relation_is_gone():
    r = run_scenario(load("between"), simulate=False, repair=True, diagnosis="beta")
    c = first(r)
    assert c.extra["decision"] == "aligned"
    assert c.theta_after["gap"] < c.theta_before["gap"]


def test_a_strict_policy_refuses_to_tie_features_it_is_less_sure_of():
    # The same diagnosis, judged at P(E=1 | beta) >= 0.999999: nothing is tied.
    strict = AlignmentPolicy(risk="strict", strict_threshold=0.999999)
    x = first(
        run_scenario(
            load("laptop_moved"), simulate=False, repair=True, diagnosis="beta", policy=strict
        )
    ).extra
    assert x["realigned"] == []
    assert all(not f["explains"] for f in x["diagnosis"]["features"])


def test_max_tied_caps_how_many_features_move_with_an_object():
    text = load("laptop_moved").raw
    assert text  # parsed scenario keeps its TOML data
    policy = AlignmentPolicy(max_tied=1, threshold=1e-9)  # every feature "explains"
    x = first(
        run_scenario(
            load("laptop_moved"), simulate=False, repair=True, diagnosis="beta", policy=policy
        )
    ).extra
    assert len(x["realigned"]) == 1


def test_policy_fields_are_read_from_the_scenario():
    s = parse(
        'name = "p"\n[robot]\nstart = [0.3, 0.45, 0.2]\ngoal = [0.62, 0.4, 0.2]\n'
        '[policy]\nthreshold = 0.7\nrisk = "strict"\nmax_tied = 2\n',
        "p.toml",
    )
    assert s.policy == {"threshold": 0.7, "risk": "strict", "max_tied": 2}
    assert np.isclose(AlignmentPolicy(**s.policy).level(), 0.9)
