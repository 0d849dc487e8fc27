"""`corrigible evaluate` end to end on the tiny preset: generated scenes are
physically checked and disjoint between splits, results are bit-identical for
a fixed seed (timings aside), a rerun resumes, and Ray gives the local answer."""

from __future__ import annotations

import json
import subprocess
import sys

import corrigible as cg
import numpy as np
import pytest
from corrigible.evaluate import FAMILIES, generate, run_sweep
from corrigible.evaluate.methods import is_right


def _strip_times(r: dict) -> dict:
    r = json.loads(json.dumps(r))
    r.pop("seconds", None)
    for m in r["methods"].values():
        m.pop("seconds_per_correction", None)
    return r


@pytest.mark.parametrize("family", FAMILIES)
def test_generated_scenes_are_physical_and_labelled(family):
    for seed in range(3):
        spec = generate(family, seed)
        s = spec.scenario()  # parses and validates as a user's file would
        robot = cg.Robot.from_urdf(s.urdf, s.ee_link)
        for o in s.objects:
            # On the table: the centre at half the height, inside reach.
            assert o.test[2] == pytest.approx(o.size[2] / 2, abs=1e-6)
            assert 0.2 < np.linalg.norm(o.test[:2]) < 0.8
        assert spec.label["decision"] in ("aligned", "misaligned", "missing")
        if family == "moved":
            moved = [o for o in s.objects if o.moved]
            assert [o.name for o in moved] == [spec.label["object"]]
            assert 0.1 - 1e-6 <= np.linalg.norm(moved[0].train - moved[0].test) <= 0.5 + 1e-6
        if family == "missing":
            assert spec.label["feature"] not in s.learner_features
        assert robot.dof == 7
        assert spec.params["first_push_norm"] > 0


def test_generation_is_deterministic_and_splits_are_disjoint():
    a, b = generate("moved", 3, "dev"), generate("moved", 3, "dev")
    assert a.toml == b.toml and a.rejections == b.rejections
    assert generate("moved", 3, "test").toml != a.toml
    with pytest.raises(ValueError, match="split"):
        generate("moved", 3, "train")
    with pytest.raises(ValueError, match="family"):
        generate("teleported", 3)


def test_right_needs_the_object_and_feature_for_misaligned():
    label = {"decision": "misaligned", "object": "obj0", "feature": "obj0"}
    assert is_right({"decision": "misaligned", "object": "obj0", "feature": "obj0"}, label)
    assert not is_right({"decision": "misaligned", "object": "obj1", "feature": "obj0"}, label)
    assert not is_right({"decision": "aligned", "object": None, "feature": "obj0"}, label)
    assert is_right(None, label) is None


def test_an_answer_counts_unless_the_feature_then_taught_was_one_the_robot_has():
    """verdict_of scores the explanation the human chose; when the human then
    taught a feature the robot has (the Diagnoser made the verdict that one's),
    the recorded verdict counts, not the answer."""
    from types import SimpleNamespace

    from corrigible.evaluate.methods import verdict_of

    moved = {"feature": "obj0", "kind": "moved", "object": "obj0", "source": "obj0"}
    template = {"feature": "proximity to obj0", "kind": "missing", "object": None, "source": None}
    extra = {
        "decision": "misaligned",
        "verdict": {"decision": "misaligned", "best": moved, "hypotheses": [moved, template]},
        "answer": "proximity to obj0@None",
    }
    chosen = verdict_of("repair_ask", SimpleNamespace(extra=extra))
    assert chosen["decision"] == "missing" and chosen["feature"] == "proximity to obj0"
    extra["taught_is_known"] = "obj0"
    kept = verdict_of("repair_ask", SimpleNamespace(extra=extra))
    # A taught feature the robot had is a query like any other (aligned dev
    # seed 207: the teacher is asked once and teaches obj0).
    from corrigible.evaluate.methods import run_method

    r = run_method("repair", generate("aligned", 207))
    assert r["right"] and r["verdict"]["feature"] == "obj0" and r["queries"] == 1
    assert kept == {
        "decision": "misaligned",
        "object": "obj0",
        "feature": "obj0",
        "ambiguous": False,
        "outcome": "misaligned",
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    summary = run_sweep(out, preset="tiny", workers=1, quiet=True)
    return out, summary


def test_tiny_preset_writes_the_report(tiny):
    out, summary = tiny
    for f in ("report.md", "summary.json", "regret.png", "confusion_repair.png"):
        assert (out / f).exists(), f
    assert "DEV" in (out / "report.md").read_text()
    assert len(list((out / "scenes").glob("*.json"))) == len(FAMILIES)
    assert summary["meta"]["split"] == "dev"
    assert summary["overall"]["repair"]["verdicts"] == len(FAMILIES)


def test_a_fixed_seed_gives_identical_results_and_a_rerun_resumes(tiny, tmp_path):
    out, _ = tiny
    again = tmp_path / "again"
    # Other process count, same answer (two families keep it short).
    run_sweep(again, preset="tiny", families=FAMILIES[:2], workers=2, quiet=True)
    assert len(list((again / "scenes").glob("*.json"))) == 2
    for p in sorted((again / "scenes").glob("*.json")):
        a = json.loads((out / "scenes" / p.name).read_text())
        b = json.loads(p.read_text())
        assert _strip_times(a) == _strip_times(b), p.name
    # A rerun finds every scene done and computes nothing new.
    stamp = {p.name: p.stat().st_mtime_ns for p in (again / "scenes").glob("*.json")}
    run_sweep(again, preset="tiny", families=FAMILIES[:2], workers=1, quiet=True)
    assert stamp == {p.name: p.stat().st_mtime_ns for p in (again / "scenes").glob("*.json")}


def test_ray_gives_the_local_results(tiny, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'corrigible[ray]')")
    out, _ = tiny
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_sweep(tmp_path / "ray", preset="tiny", families=FAMILIES[:2], ray="local", quiet=True)
    finally:
        ray.shutdown()
    assert len(list((tmp_path / "ray" / "scenes").glob("*.json"))) == 2
    for p in sorted((tmp_path / "ray" / "scenes").glob("*.json")):
        a = json.loads((out / "scenes" / p.name).read_text())
        b = json.loads(p.read_text())
        assert _strip_times(a) == _strip_times(b), p.name


def _evaluate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "corrigible", "evaluate", *args], capture_output=True, text=True
    )


def test_the_cli_runs_and_refuses_unknown_names(tmp_path):
    p = _evaluate("--out", str(tmp_path / "x"), "--families", "teleported")
    assert p.returncode == 2 and "teleported" in p.stderr
    p = _evaluate(
        "--out",
        str(tmp_path / "y"),
        "--families",
        "moved",
        "--n",
        "1",
        "--methods",
        "repair",
        "--workers",
        "1",
        "--quiet",
    )
    assert p.returncode == 0, p.stderr
    assert "repair" in p.stdout and (tmp_path / "y" / "report.md").exists()


def test_the_logistic_fit_finds_the_midpoint_of_symmetric_classes():
    from corrigible.evaluate.calibrate import fit_logistic

    rng = np.random.default_rng(0)
    pos = 0.9 + 0.05 * rng.standard_normal(400)
    neg = 0.7 + 0.05 * rng.standard_normal(400)
    t, w = fit_logistic(pos, neg)
    assert t == pytest.approx(0.8, abs=0.01)
    # Equal-variance Gaussians: the log-odds slope is (mu1 - mu0) / s^2 = 80.
    assert 1 / w == pytest.approx(80, rel=0.2)
    with pytest.raises(cg.errors.ParameterError):
        fit_logistic([0.9], [0.1, 0.2])


def test_share_model_files_round_trip_and_foreign_files_are_refused(tmp_path):
    from corrigible.diagnosis import ShareModel
    from corrigible.evaluate.calibrate import FORMAT, load_model, save

    m = ShareModel(threshold=0.85, width=0.03)
    save({"format": FORMAT, "version": 1, "model": m.to_json()}, tmp_path / "m.json")
    assert load_model(tmp_path / "m.json") == m
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(cg.errors.ParameterError, match="not a"):
        load_model(tmp_path / "bad.json")
    with pytest.raises(cg.errors.ParameterError, match="cannot read"):
        load_model(tmp_path / "missing.json")


@pytest.mark.parametrize(
    "family, seed, split", [("missing", 201, "test"), ("new_object", 19, "dev")]
)
def test_a_scene_whose_first_plan_cannot_keep_clear_of_the_objects_is_drawn_again(
    family, seed, split
):
    """These seeds' first draws put the arm inside an object (missing-test-00201
    started 3 cm into obj0, and every push was sensed through the contact):
    such a draw is rejected with its reason and the next sub-seed is used."""
    from corrigible import Robot
    from corrigible.evaluate import methods as M
    from corrigible.evaluate.scenes import generate
    from corrigible.scenario import endpoints

    spec = generate(family, seed, split)
    assert spec.rejections.get("the first plan cannot keep clear of the objects", 0) >= 1
    sc = spec.scenario()
    plan = M.base_learner(spec).plan(*endpoints(sc, Robot.from_urdf(sc.urdf, sc.ee_link)), 20)
    assert plan.status != "infeasible" and plan.min_distance >= 0.0


def test_every_method_plans_around_the_obstacles_the_scene_was_checked_with():
    """The generator checks a scene's label on plans that keep clear of the
    table and objects; a method's learner that dropped them would plan another
    path and see pushes the label was never checked on."""
    from corrigible.evaluate import methods as M
    from corrigible.evaluate.scenes import generate

    spec = generate("moved", 0)
    base = M.base_learner(spec)
    assert base.collision is not None
    assert M._fresh(base).collision is base.collision
    oracle = M._oracle_learner(spec.scenario(), base.feature_set.robot, base)
    assert oracle.collision is base.collision
