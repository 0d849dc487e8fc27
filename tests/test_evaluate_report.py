"""The evaluation report (corrigible.evaluate.report): aggregates of hand-built
scene results, the files it writes, and that it is deterministic."""

from __future__ import annotations

import json
import math
import random

import pytest

pytest.importorskip("matplotlib")

from corrigible.evaluate.report import aggregate, write_report  # noqa: E402

PNG = b"\x89PNG\r\n\x1a\n"
# 30 scenes: scene i belongs to the family whose index range holds it, k is its
# index inside the family.
FAMILIES = (("aligned", 8), ("moved", 8), ("missing", 8), ("new_object", 6))
LABELS = {
    "aligned": "aligned",
    "moved": "misaligned",
    "missing": "missing",
    "new_object": "missing",
}
# The decision of repair's wrong verdicts (k = 3 and 7 in each family).
WRONG = {"aligned": "misaligned", "misaligned": "missing", "missing": "ambiguous"}
# Push norms by i % 5, on the bin edges so both sides of each edge are checked.
PUSHES = (0.5, 1.0, 3.0, 10.0, 30.0)
ERROR_ID = "new_object-00029"
ERROR_MESSAGE = "solver diverged | at step 3\nsecond line"
META = {
    "split": "test",
    "preset": "small",
    "n_scenes": 30,
    "rejections": {"moved": 2, "missing": 0},
    "seconds": 12.5,
    "workers": 4,
    "command": "corrigible evaluate --preset small --split test",
    "constants": {"beta_threshold": 0.5, "sigma": 0.15},
}


def _verdict(decision, obj=None):
    return {"decision": decision, "object": obj, "feature": obj}


def _entry(*, verdict=None, right=None, regret=0.0, n=1, sizes=(2, 3, 4), added=0, queries=0):
    return {
        "verdict": verdict,
        "right": right,
        "true_cost_final": 1.0,
        "true_cost_initial": 5.0,
        "regret": regret,
        "features_added": added,
        "queries": queries,
        "features_per_correction": list(sizes[:n]),
        "seconds_per_correction": 0.004,
        "error": None,
    }


def _scene(i: int, family: str, k: int) -> dict:
    label = LABELS[family]
    n = 1 + i % 3
    obj = None if label == "aligned" else "obj1"
    scene = {
        "id": f"{family}-{i:05d}",
        "family": family,
        "seed": i,
        "split": "test",
        "robot": "panda" if i % 2 else "iiwa",
        "human": "rational" if i % 2 == 0 else "noisy",
        "assumption1": family != "missing",
        "n_corrections": n,
        "label": {"decision": label, "object": obj, "feature": obj},
        "push_norm": None if i == 0 else PUSHES[i % 5],
    }
    # repair: right but for k = 3, 7 (wrong decision); in moved k = 2 has the
    # right decision but the wrong object; in new_object k = 4 says something
    # unheard of and k = 5 (i = 29) raises.
    if k in (3, 7):
        verdict, right = _verdict(WRONG[label], obj), False
    elif family == "moved" and k == 2:
        verdict, right = _verdict(label, "obj2"), False
    elif family == "new_object" and k == 4:
        verdict, right = _verdict("gave_up"), False
    else:
        verdict, right = _verdict(label, obj), True
    regret = float(k)
    if family == "aligned" and k == 7:
        regret = None
    if family == "missing" and k == 0:
        regret = math.nan
    missing = label == "missing"
    repair = _entry(
        verdict=verdict, right=right, regret=regret, n=n, added=int(missing), queries=int(missing)
    )
    if scene["id"] == ERROR_ID:
        repair = {key: None for key in repair}
        repair["error"] = ERROR_MESSAGE
    methods = {
        "plain": _entry(regret=2.0, n=n, sizes=(2, 2, 2)),
        "repair": repair,
        "oracle": _entry(regret=0.0, n=n, sizes=(2, 2, 2)),
    }
    # beta_adaptive ran on the aligned and moved families only and always says
    # "aligned": right on aligned, wrong on moved.
    if family in ("aligned", "moved"):
        methods["beta_adaptive"] = _entry(
            verdict=_verdict("aligned"), right=family == "aligned", regret=1.0, n=n
        )
    return {"scene": scene, "methods": methods}


def make_results() -> list[dict]:
    out, i = [], 0
    for family, count in FAMILIES:
        for k in range(count):
            out.append(_scene(i, family, k))
            i += 1
    return out


@pytest.fixture(scope="module")
def agg() -> dict:
    return aggregate(make_results())


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, write_report(make_results(), out, meta=META)


def test_methods_and_families(agg):
    assert agg["n_results"] == 30
    assert agg["methods"] == ["plain", "beta_adaptive", "repair", "oracle"]
    assert agg["diagnosing_methods"] == ["beta_adaptive", "repair"]
    assert agg["families"] == ["aligned", "moved", "missing", "new_object"]
    assert agg["counts"]["family"] == {"aligned": 8, "missing": 8, "moved": 8, "new_object": 6}


def test_right_and_decision_shares(agg):
    fam = agg["by_family"]
    assert (fam["aligned"]["repair"]["right"], fam["aligned"]["repair"]["right_known"]) == (6, 8)
    assert fam["aligned"]["repair"]["right_share"] == 0.75
    # moved: k = 2 has the right decision but the wrong object.
    assert fam["moved"]["repair"]["right_share"] == 5 / 8
    assert fam["moved"]["repair"]["decision_share"] == 6 / 8
    # new_object: the raising scene is left out (5 entries), k = 3 and 4 are wrong.
    cell = fam["new_object"]["repair"]
    assert (cell["n"], cell["errors"], cell["right"], cell["right_known"]) == (5, 1, 3, 5)
    assert fam["aligned"]["beta_adaptive"]["right_share"] == 1.0
    assert fam["moved"]["beta_adaptive"]["right_share"] == 0.0
    overall = agg["overall"]["repair"]
    assert (overall["n"], overall["right"], overall["decision_right"]) == (29, 20, 21)


def test_methods_without_verdicts_or_scenes(agg):
    plain = agg["by_family"]["aligned"]["plain"]
    assert plain["n"] == 8 and plain["right_share"] is None and plain["decision_share"] is None
    # beta_adaptive did not run on the missing family: an empty cell, not an error.
    empty = agg["by_family"]["missing"]["beta_adaptive"]
    assert empty["n"] == 0 and empty["errors"] == 0
    assert empty["right_share"] is None and empty["regret_median"] is None


def test_regret(agg):
    fam = agg["by_family"]
    # aligned: 0..6 (k = 7 is None); moved: 0..7; missing: 1..7 (k = 0 is NaN);
    # new_object: 0..4 (k = 5 raised).
    assert fam["aligned"]["repair"]["regret_median"] == 3.0
    assert fam["aligned"]["repair"]["regret_excluded"] == 1
    moved = fam["moved"]["repair"]
    assert (moved["regret_median"], moved["regret_mean"]) == (3.5, 3.5)
    assert (moved["regret_q1"], moved["regret_q3"]) == (1.75, 5.25)
    assert fam["missing"]["repair"]["regret_median"] == 4.0
    assert fam["missing"]["repair"]["regret_excluded"] == 1
    assert fam["new_object"]["repair"]["regret_median"] == 2.0
    assert agg["overall"]["repair"]["regret_n"] == 27
    assert agg["overall"]["repair"]["regret_excluded"] == 2
    assert agg["overall"]["oracle"]["regret_median"] == 0.0


def test_features_queries_time(agg):
    fam = agg["by_family"]
    assert fam["missing"]["repair"]["features_added_mean"] == 1.0
    assert fam["aligned"]["repair"]["features_added_mean"] == 0.0
    assert fam["new_object"]["repair"]["queries_mean"] == 1.0
    assert fam["moved"]["repair"]["ms_per_correction_median"] == pytest.approx(4.0)
    growth = agg["growth"]["repair"]
    # Sequence lengths 1 + i % 3; scene 29 (length 3) raised.
    assert growth["mean"] == [2.0, 3.0, 4.0]
    assert growth["n"] == [29, 19, 9]
    assert agg["growth"]["plain"]["n"] == [30, 20, 10]


def test_confusion(agg):
    c = agg["confusion"]["repair"]
    assert c["n"] == 29
    assert c["labels"] == ["aligned", "misaligned", "missing"]
    assert c["verdicts"] == [
        "aligned",
        "misaligned",
        "missing",
        "ambiguous",
        "repair_failed",
        "gave_up",
    ]
    zeros = dict.fromkeys(c["verdicts"], 0)
    assert c["counts"]["aligned"] == {**zeros, "aligned": 6, "misaligned": 2}
    assert c["counts"]["misaligned"]["misaligned"] == 6
    assert c["counts"]["misaligned"]["missing"] == 2
    assert c["counts"]["missing"]["missing"] == 9
    assert c["counts"]["missing"]["ambiguous"] == 3
    assert c["counts"]["missing"]["gave_up"] == 1
    beta = agg["confusion"]["beta_adaptive"]["counts"]
    assert beta["aligned"]["aligned"] == 8 and beta["misaligned"]["aligned"] == 8
    assert sum(beta["missing"].values()) == 0
    assert "plain" not in agg["confusion"]


def test_push_bins(agg):
    assert agg["push_bins"]["labels"] == ["0-1", "1-3", "3-10", "10-30", ">=30", "unknown"]
    n = {b: agg["by_push"][b]["repair"]["n"] for b in agg["push_bins"]["labels"]}
    # Scene 0 has no push norm; scene 29 (>= 30) raised.
    assert n == {"0-1": 5, "1-3": 6, "3-10": 6, "10-30": 6, ">=30": 5, "unknown": 1}
    assert agg["counts"]["push_bin"][">=30"] == 6
    # beta_adaptive on scenes 0..15; in 0-1 (scenes 5, 10, 15) only scene 5 is aligned.
    beta = agg["by_push"]["0-1"]["beta_adaptive"]
    assert (beta["n"], beta["right"], beta["right_share"]) == (3, 1, 1 / 3)
    assert "plain" not in agg["by_push"]["0-1"]


def test_human_and_assumption1(agg):
    assert list(agg["by_human"]) == ["rational", "noisy"]
    assert agg["by_human"]["rational"]["repair"]["n"] == 15
    assert agg["by_human"]["noisy"]["repair"]["n"] == 14
    assert agg["by_human"]["noisy"]["repair"]["errors"] == 1
    assert list(agg["by_assumption1"]) == ["true", "false"]
    assert agg["by_assumption1"]["false"]["repair"]["right_share"] == 0.75


def test_errors(agg):
    err = agg["errors"]
    assert err["count"] == 1 and err["by_method"] == {"repair": 1}
    assert err["listed"] == [{"scene": ERROR_ID, "method": "repair", "message": ERROR_MESSAGE}]


def test_errors_listed_at_most_20():
    results = make_results()
    for r in results[:25]:
        r["methods"]["plain"] = {"error": f"boom {r['scene']['id']}"}
    err = aggregate(results)["errors"]
    assert err["count"] == 26 and err["by_method"] == {"plain": 25, "repair": 1}
    assert len(err["listed"]) == 20
    # Listed in scene-id order, whatever order the results came in.
    assert err["listed"][0]["scene"] == "aligned-00000"


def test_files_are_written(written):
    out, summary = written
    for name in ("report.md", "summary.json"):
        assert (out / name).stat().st_size > 0
    for name in (
        "confusion_repair.png",
        "confusion_beta_adaptive.png",
        "regret.png",
        "growth.png",
        "accuracy_by_push.png",
    ):
        assert (out / name).read_bytes()[:8] == PNG, name
    # Methods without verdicts have no confusion matrix.
    assert not (out / "confusion_plain.png").exists()
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary
    assert on_disk["meta"]["split"] == "test" and on_disk["meta"]["workers"] == 4


def test_report_text(written):
    out, _ = written
    text = (out / "report.md").read_text()
    head = text[:600]
    assert "TEST" in head and "chosen on dev" in head
    assert "75.0% (6/8)" in text  # aligned repair right share
    assert ERROR_ID in text and "solver diverged \\| at step 3 second line" in text
    assert "1 entry raised" in text
    assert "| new_object | repair | 5 (+1 err) | 60.0% (3/5) |" in text
    # beta_adaptive has no scenes in the missing family: dashes, not numbers.
    assert "| missing | beta_adaptive | 0 | - | - | - | - | - | - | - |" in text
    assert "`beta_threshold` | 0.5" in text
    for png in ("regret.png", "growth.png", "accuracy_by_push.png", "confusion_repair.png"):
        assert f"({png})" in text


def test_dev_split_is_stated(tmp_path):
    write_report(make_results(), tmp_path, meta={**META, "split": "dev"})
    head = (tmp_path / "report.md").read_text()[:600]
    assert "DEV" in head and "may have been chosen on these seeds" in head


def test_deterministic(tmp_path):
    results = make_results()
    write_report(results, tmp_path / "a", meta=META)
    # Workers finish in any order: a shuffled list gives the same files.
    shuffled = list(results)
    random.Random(3).shuffle(shuffled)
    write_report(shuffled, tmp_path / "b", meta=META)
    for name in ("summary.json", "report.md"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="no results"):
        aggregate([])
    with pytest.raises(ValueError, match="no results"):
        write_report([], tmp_path, meta=META)
    twice = make_results()[:2]
    twice[1]["scene"]["id"] = twice[0]["scene"]["id"]
    with pytest.raises(ValueError, match="twice"):
        aggregate(twice)
    with pytest.raises(ValueError, match="split"):
        write_report(make_results(), tmp_path, meta={"preset": "small"})


def test_targets_are_measured_and_judged(tmp_path):
    """The issue's targets, from a hand-made set whose answers are known: two
    moved scenes (one right), a noisy aligned one, a new object whose copy is
    no growth; always_learn adds a feature per move."""

    def scene(i, family, human, push, label, right, added, regret):
        obj = None if label == "aligned" else "obj0"
        s = {
            "id": f"{family}-{i:05d}",
            "family": family,
            "seed": i,
            "split": "test",
            "robot": "panda",
            "human": human,
            "assumption1": True,
            "n_corrections": 1,
            "label": {"decision": label, "object": obj, "feature": obj},
            "push_norm": push,
        }
        methods = {
            "repair": _entry(verdict=_verdict(label, obj), right=right, regret=regret, added=added),
            "always_learn": _entry(verdict=_verdict("missing"), right=False, regret=0.5, added=1),
            "oracle": _entry(regret=0.0),
        }
        return {"scene": s, "methods": methods}

    results = [
        scene(0, "moved", "rational", 2.0, "misaligned", True, 0, 0.0),
        scene(1, "moved", "rational", 5.0, "misaligned", False, 0, 0.3),
        scene(2, "aligned", "noisy", 5.0, "aligned", True, 0, 0.0),
        scene(3, "new_object", "rational", 2.0, "misaligned", True, 1, 0.0),
    ]
    t = aggregate(results)["targets"]
    assert t["right"] == {"rational": pytest.approx(2 / 3), "noisy": 1.0}
    assert t["right_by_push"]["rational"]["1-3"] == 1.0
    assert t["right_by_push"]["rational"]["3-10"] == 0.0
    assert t["features_added_moved"] == {"repair": 0.0, "always_learn": 1.0}
    assert t["median_regret"] == {"repair": 0.0, "always_learn": 0.5}
    assert t["median_regret_misaligned"]["repair"] == 0.0
    meta = {"split": "test", "preset": "tiny", "n_scenes": 4, "seconds": 3.0, "workers": 2}
    write_report(results, tmp_path, meta=meta)
    text = (tmp_path / "report.md").read_text()
    section = text.split("## Targets")[1].split("\n## ")[0]
    rows = {line.split(" | ")[0].strip("| "): line for line in section.splitlines() if "|" in line}
    assert "**missed**" in rows["right verdicts, rational humans"]  # 3-10 Nm: 0 %
    assert rows["features added where an object moved"].endswith("| met |")
    assert rows["median regret against the baselines"].endswith("| met |")
    assert "750 s per 1,000 scenes" in rows["sweep time"]
    assert "**missed**" in rows["sweep time"]


def test_scenes_without_a_usable_push_are_named_and_left_out_of_the_shares(tmp_path):
    results = make_results()
    before = aggregate(results)["overall"]["repair"]
    assert aggregate(results)["no_usable_push"] == {"repair": [], "beta_adaptive": []}
    # Sensing rejected every push of one scene: the method recorded no correction.
    r = next(r for r in results if r["methods"]["repair"]["right"] is True)
    r["methods"]["repair"].update(verdict=None, right=None, n_corrections=0)
    agg = aggregate(results)
    assert agg["no_usable_push"]["repair"] == [r["scene"]["id"]]
    after = agg["overall"]["repair"]
    assert after["right_known"] == before["right_known"] - 1
    assert after["right"] == before["right"] - 1
    write_report(results, tmp_path, meta=META)
    text = (tmp_path / "report.md").read_text()
    assert "no usable push** for repair in 1 scene(s)" in text and r["scene"]["id"] in text
