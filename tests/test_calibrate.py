"""Threshold calibration (corrigible.calibrate): the chi-square fit and its
digamma, the labelled simulation on the bundled scenarios, the calibration
file, and the `calibrate` / `run --calibration` commands."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from corrigible import RelevanceModel
from corrigible.calibrate import (
    Calibration,
    calibrate,
    digamma,
    feature_labels,
    fit_chi2,
    simulate_betas,
    trigamma,
)
from corrigible.errors import ParameterError
from corrigible.scenario import load

scipy_special = pytest.importorskip("scipy.special")
scipy_stats = pytest.importorskip("scipy.stats")

POINTS = np.concatenate([np.geomspace(1e-6, 1e5, 400), [0.5, 1.0, 2.0, 5.999, 6.0, 6.001]])


# ---------------------------------------------------------------- special functions


def test_digamma_matches_scipy():
    for x in POINTS:
        want = float(scipy_special.digamma(x))
        assert digamma(x) == pytest.approx(want, rel=1e-11, abs=1e-12), x


def test_trigamma_matches_scipy():
    for x in POINTS:
        assert trigamma(x) == pytest.approx(float(scipy_special.polygamma(1, x)), rel=1e-9), x


@pytest.mark.parametrize("x", [0.0, -1.0, float("nan"), float("inf")])
def test_digamma_refuses_outside_its_domain(x):
    with pytest.raises(ParameterError):
        digamma(x)


# ---------------------------------------------------------------- fit_chi2


@pytest.mark.parametrize(
    "df, scale", [(2.8, 0.4213), (1.837, 0.1506), (0.6, 5.0), (6.0, 1.0), (25.0, 0.02)]
)
def test_fit_chi2_recovers_known_parameters(df, scale):
    rng = np.random.default_rng(int(df * 1000))
    x = rng.chisquare(df, 20000) * scale
    got_df, loc, got_scale = fit_chi2(x)
    assert loc == 0.0
    assert got_df == pytest.approx(df, rel=0.03)
    assert got_scale == pytest.approx(scale, rel=0.03)
    # the same maximum as scipy's (a numerical optimiser, hence 1e-4)
    s_df, s_loc, s_scale = scipy_stats.chi2.fit(x, floc=0)
    assert s_loc == 0
    assert got_df == pytest.approx(s_df, rel=1e-4)
    assert got_scale == pytest.approx(s_scale, rel=1e-4)
    # and at least as likely: it solves the likelihood equation exactly
    ours = scipy_stats.chi2.logpdf(x, got_df, 0, got_scale).sum()
    theirs = scipy_stats.chi2.logpdf(x, s_df, 0, s_scale).sum()
    assert ours >= theirs - 1e-9 * abs(theirs)


def test_fit_chi2_solves_the_likelihood_equation():
    x = np.random.default_rng(3).chisquare(3.0, 500) * 2.0
    df, _, scale = fit_chi2(x)
    k = df / 2
    assert math.log(k) - digamma(k) == pytest.approx(
        math.log(x.mean()) - np.log(x).mean(), rel=1e-12
    )
    assert df * scale == pytest.approx(x.mean(), rel=1e-12)  # the fitted mean is the mean


@pytest.mark.parametrize(
    "samples, problem",
    [
        ([1.0], "at least 2"),
        ([], "at least 2"),
        ([1.0, 0.0, 2.0], "positive"),
        ([1.0, -2.0], "positive"),
        ([1.0, float("nan")], "non-finite"),
        ([1.0, float("inf")], "non-finite"),
        ([2.0, 2.0, 2.0], "equal"),
        ([[1.0, 2.0], [3.0, 4.0]], "one-dimensional"),
        (["a", "b"], "numbers"),
    ],
)
def test_fit_chi2_refuses_bad_samples(samples, problem):
    with pytest.raises(ParameterError, match=problem):
        fit_chi2(samples)


# ---------------------------------------------------------------- simulation


def test_feature_labels_of_the_bundled_scenarios():
    assert feature_labels(load("vase")) == (["laptop", "vase"], [])
    # the laptop moved: the robot's laptop feature is a different function now
    assert feature_labels(load("laptop_moved")) == (["vase"], ["laptop"])
    assert feature_labels(load("missing_feature")) == (["laptop", "vase"], ["table"])


@pytest.fixture(scope="module")
def family_betas():
    rng = np.random.default_rng(7)
    out = {}
    for name in ("vase", "laptop_moved", "missing_feature"):
        stats: dict = {}
        r, i = simulate_betas(load(name), 40, rng, stats=stats)
        out[name] = (r, i, stats)
    return out


def test_simulate_betas_relevant_larger_than_irrelevant(family_betas):
    vase_r, vase_random, st = family_betas["vase"]
    assert st["irrelevant_source"] == "random pushes"
    assert vase_r.size == 40 and vase_random.size == 40
    # Only the vase scenario has a shared feature near the path; the other two
    # give the irrelevant corrections of the foreign features (laptop, table).
    assert family_betas["laptop_moved"][0].size == 0
    assert family_betas["missing_feature"][0].size == 0
    irrelevant = np.concatenate([family_betas[n][1] for n in ("laptop_moved", "missing_feature")])
    assert irrelevant.size == 80
    for b in (vase_r, vase_random, irrelevant):
        assert np.all(np.isfinite(b)) and np.all(b > 0)
    # P(relevant beta > irrelevant beta) over all pairs (measured about 0.95)
    auc = float(np.mean(vase_r[:, None] > irrelevant[None, :]))
    assert auc > 0.85, auc
    assert np.median(vase_r) > 5 * np.median(irrelevant)
    # Random pushes are a poorer stand-in: the robot's two features explain
    # much of a random push (measured about 0.81 against 0.94).
    auc_random = float(np.mean(vase_r[:, None] > vase_random[None, :]))
    assert auc_random < auc


def test_simulate_betas_is_reproducible():
    s = load("missing_feature")
    a = simulate_betas(s, 5, np.random.default_rng(1))
    b = simulate_betas(s, 5, np.random.default_rng(1))
    np.testing.assert_array_equal(a[1], b[1])


def test_simulate_betas_refuses_bad_arguments():
    s = load("vase")
    with pytest.raises(ParameterError, match="n"):
        simulate_betas(s, 0)
    with pytest.raises(ParameterError, match="irrelevant"):
        simulate_betas(s, 5, irrelevant="maybe")
    with pytest.raises(ParameterError, match="rationality"):
        simulate_betas(s, 5, rationality=-1.0)


# ---------------------------------------------------------------- the calibration


@pytest.fixture(scope="module")
def cal() -> Calibration:
    return calibrate(n=25, seed=0)


def test_calibration_model_and_threshold(cal):
    assert cal.counts == {"relevant": 25, "irrelevant": 50}
    assert cal.settings["irrelevant"] == "features"  # the family has foreign features
    assert cal.relevant == fit_chi2(cal.relevant_betas)
    assert cal.irrelevant == fit_chi2(cal.irrelevant_betas)
    assert cal.relevant[1] == cal.irrelevant[1] == 0.0
    model = cal.relevance_model()
    assert isinstance(model, RelevanceModel)
    assert model.relevant == pytest.approx(cal.relevant)
    assert model.prior_relevant == 0.5
    t = cal.threshold_beta()
    assert model.p_relevant(t) == pytest.approx(0.5, abs=1e-9)
    assert model.p_relevant(0.5 * t) < 0.5 < model.p_relevant(2.0 * t)
    above, below = cal.separation()
    assert above > 0.5 and below > 0.8


def test_threshold_of_the_builtin_model():
    m = RelevanceModel()
    c = Calibration(m.relevant, m.irrelevant, 0.5, {"relevant": 0, "irrelevant": 0})
    t = c.threshold_beta()
    assert m.p_relevant(t) == pytest.approx(0.5, abs=1e-9)
    assert 0.3 < t < 0.7  # between the prior art's irrelevant and relevant betas


def test_threshold_refused_when_relevance_never_wins():
    c = Calibration((1.0, 0.0, 1.0), (1.0, 0.0, 1.0), 0.4, {"relevant": 0, "irrelevant": 0})
    with pytest.raises(ParameterError, match="never rises"):
        c.threshold_beta()


def test_calibration_round_trip(cal, tmp_path):
    path = tmp_path / "cal.json"
    cal.save(path)
    back = Calibration.load(path)
    assert back == cal
    assert back.threshold_beta() == cal.threshold_beta()
    data = json.loads(path.read_text())
    assert data["version"] == 1 and data["format"] == "corrigible-calibration"


def _corrupt(cal: Calibration, tmp_path, edit) -> str:
    data = cal.to_json()
    edit(data)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(data))
    return str(p)


@pytest.mark.parametrize(
    "edit, problem",
    [
        (lambda d: d.update(version=2), "unsupported version 2"),
        (lambda d: d.pop("version"), "missing field 'version'"),
        (lambda d: d.update(version="1"), "unsupported version"),
        (lambda d: d.update(format="something-else"), "'format'"),
        (lambda d: d.pop("irrelevant"), "missing field 'irrelevant'"),
        (lambda d: d["relevant"].pop("scale"), "relevant.scale"),
        (lambda d: d["relevant"].update(df=-1.0), "df > 0"),
        (lambda d: d["irrelevant"].update(scale="big"), "irrelevant.scale"),
        (lambda d: d.update(prior_relevant=1.0), "prior_relevant"),
        (lambda d: d.update(counts={"relevant": 3}), "counts"),
        (lambda d: d["relevant_betas"].pop(), "truncated or edited"),
        (lambda d: d["irrelevant_betas"].__setitem__(0, -1.0), "positive"),
    ],
)
def test_load_refuses_a_malformed_file(cal, tmp_path, edit, problem):
    with pytest.raises(ParameterError, match=problem):
        Calibration.load(_corrupt(cal, tmp_path, edit))


def test_load_refuses_truncated_empty_and_missing_files(cal, tmp_path):
    good = tmp_path / "good.json"
    cal.save(good)
    text = good.read_text()
    cut = tmp_path / "cut.json"
    cut.write_text(text[: len(text) // 2])
    with pytest.raises(ParameterError, match=r"not valid JSON \(truncated\?\)"):
        Calibration.load(cut)
    junk = tmp_path / "junk.json"
    junk.write_text("{not json}")
    with pytest.raises(ParameterError, match="not valid JSON"):
        Calibration.load(junk)
    empty = tmp_path / "empty.json"
    empty.write_text("")
    with pytest.raises(ParameterError, match="empty"):
        Calibration.load(empty)
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(ParameterError, match="JSON object"):
        Calibration.load(listed)
    with pytest.raises(ParameterError, match="cannot read"):
        Calibration.load(tmp_path / "absent.json")


# ---------------------------------------------------------------- the commands


def _corrigible(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "corrigible", *args],
        cwd="/tmp",
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_calibrate_then_run_with_it(tmp_path):
    out = tmp_path / "calibration.json"
    r = _corrigible("calibrate", "--n", "15", "--seed", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "threshold: P(E = 1 | beta) = 1/2 at beta-hat =" in r.stdout
    assert "separation:" in r.stdout
    cal = Calibration.load(out)
    assert cal.counts == {"relevant": 15, "irrelevant": 30}
    r = _corrigible("run", "vase", "--no-sim", "--no-repair", "--json", "--calibration", str(out))
    assert r.returncode == 0, r.stderr
    c = json.loads(r.stdout)["corrections"][0]
    model = cal.relevance_model()
    # the update's Gamma is the calibrated P(E = 1 | beta-hat)
    assert c["gamma"] == pytest.approx(model.p_relevant(c["beta"]), rel=1e-9)


def test_cli_refuses_a_bad_calibration_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "corrigible-calibration", "version": 99}')
    r = _corrigible("run", "vase", "--no-sim", "--calibration", str(bad))
    assert r.returncode == 2
    assert "ParameterError" in r.stderr and "unsupported version 99" in r.stderr


def test_a_calibration_is_used_only_for_the_features_it_was_fitted_for(tmp_path):
    """beta-hat depends on the robot's features: a fit for frozen analytic
    copies is refused for learned ones, with the command that fits the right one;
    a file that does not say which it was fitted for is refused too."""
    counts = {"relevant": 0, "irrelevant": 0}
    cal = Calibration((2.0, 0.0, 1.0), (1.0, 0.0, 0.5), 0.5, counts, learner_model="frozen")
    path = tmp_path / "cal.json"
    cal.save(path)
    back = Calibration.load(path)
    assert back.learner_model == "frozen"
    assert back.relevance_model_for("frozen").relevant == cal.relevance_model().relevant
    with pytest.raises(ParameterError, match="calibrate --model learned"):
        back.relevance_model_for("learned")
    unrecorded = Calibration((2.0, 0.0, 1.0), (1.0, 0.0, 0.5), 0.5, counts)
    with pytest.raises(ParameterError, match="does not record"):
        unrecorded.relevance_model_for("frozen")
    doc = json.loads(path.read_text())
    doc["learner_model"] = "magic"
    path.write_text(json.dumps(doc))
    with pytest.raises(ParameterError, match="learner_model"):
        Calibration.load(path)


def test_calibrate_records_the_model_it_simulated_with():
    cal = calibrate(["vase"], n=3, seed=0, learner_model="frozen")
    assert cal.learner_model == "frozen"
    with pytest.raises(ParameterError, match="learner_model"):
        calibrate(["vase"], n=3, learner_model="exact")
