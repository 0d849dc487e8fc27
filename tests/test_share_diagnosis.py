"""The scale-free diagnosis (corrigible.diagnosis, corrigible.repair.Diagnoser):
verdicts that do not follow the push' size, untouched features that explain
nothing, checked repairs, and a moved object handled over several pushes."""

from __future__ import annotations

import dataclasses

import corrigible as cg
import numpy as np
import pytest
from corrigible import runner
from corrigible import scenario as sc
from corrigible.diagnosis import ShareModel
from corrigible.evaluate.scenes import generate
from corrigible.loop import Learner
from corrigible.repair import Diagnoser, ExactTeacher

EFFORTS = (0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)  # multiples of the scenario's human effort


def first_push_verdict(s, effort_scale: float):
    """(verdict, ||u_H||) for the first push of scenario s with the human's
    effort scaled; the robot's features are the frozen analytic ones."""
    s = dataclasses.replace(s, learner_model="frozen", human_effort=s.human_effort * effort_scale)
    fp = runner.first_push(s)
    push = fp.push
    d = Diagnoser(s.positions("test"), push=s.human_push, appearance=runner.appearance(s))
    out = d(fp.learner, fp.xi, push.u, fp.index)
    v = out.verdict
    return (v.decision, None if v.best is None else v.best.key), float(np.linalg.norm(push.u))


def assert_scale_free(s):
    verdicts, norms = zip(*(first_push_verdict(s, e) for e in EFFORTS))
    assert max(norms) / min(norms) >= 20, f"pushes span only {max(norms) / min(norms):.1f}x"
    assert len(set(verdicts)) == 1, f"verdicts {verdicts} for pushes {np.round(norms, 3)} Nm"
    return verdicts[0]


@pytest.mark.parametrize(
    "name, decision",
    [
        ("vase", "aligned"),
        ("laptop_moved", "misaligned"),
        ("missing_feature", "missing"),
        ("new_object", "misaligned"),
        ("unknown_identity", "misaligned"),
    ],
)
def test_bundled_verdicts_do_not_depend_on_the_push_size(name, decision):
    assert assert_scale_free(sc.load(name))[0] == decision


def _rational_a1_seeds(family, k=2):
    """The first k rational, one-feature-at-a-time dev scenes of a family
    (picked by that rule, not by their outcome)."""
    out, seed = [], 0
    while len(out) < k:
        spec = generate(family, seed)
        if spec.human == "rational" and spec.assumption1:
            out.append(seed)
        seed += 1
    return out


@pytest.mark.parametrize(
    "family",
    [
        "aligned",
        "moved",
        "new_object",
        "missing",
        "multi_object",
        "unknown_identity",
    ],
)
def test_generated_verdicts_do_not_depend_on_the_push_size(family):
    for seed in _rational_a1_seeds(family):
        spec = generate(family, seed)
        s = dataclasses.replace(spec.scenario(), human_rationality=None)
        assert_scale_free(s)


def test_a_push_that_changes_no_feature_is_never_aligned(panda, endpoints):
    """Turning the wrist does not move the grasp point: the robot's features
    are not changed, so they explain nothing, however small the push."""
    fs = cg.FeatureSet(
        panda,
        [cg.features.Proximity("laptop", "laptop", 0.15)],
        {"laptop": [0.5, 0.02, 0.22]},
    )
    learner = Learner(fs, [1.0], cg.Deformation(20, 0.05, window=5))
    xi = np.linspace(*endpoints, 20)
    for size in (0.01, 1.0, 50.0):
        u = np.zeros(7)
        u[6] = size
        out = Diagnoser({"laptop": [0.5, 0.02, 0.22]}, push="torque")(learner, xi, u, 6)
        assert out.decision == "missing"
        assert out.gamma == 0.0


def test_an_untouched_feature_is_never_tied_to_a_moved_object(panda, endpoints):
    """The vase moved far from the path: its realigned feature is flat where the
    push is, so it cannot explain the push even if its gradient points its way."""
    objects = {"laptop": [0.5, 0.02, 0.22], "vase": [0.40, 0.28, 0.30]}
    fs = cg.FeatureSet(
        panda,
        [
            cg.features.Proximity("laptop", "laptop", 0.15),
            cg.features.Proximity("vase", "vase", 0.1),
        ],
        objects,
    )
    learner = Learner(fs, [1.0, 1.0], cg.Deformation(20, 0.05, window=5))
    xi = np.linspace(*endpoints, 20)
    human = cg.SimulatedHuman(fs, [3.0, 0.0], effort=0.01)
    push = human.correct(xi, learner.deformation, index=6)
    now = {"laptop": objects["laptop"], "vase": [-0.4, -0.6, 0.1]}  # far behind the robot
    out = Diagnoser(now)(learner, xi, push.u, 6)
    vase_moved = [h for h in out.verdict.hypotheses if h.feature == "vase" and h.kind == "moved"]
    assert vase_moved and not any(h.explains for h in vase_moved)
    assert out.decision == "aligned" and out.verdict.best.feature == "laptop"
    assert out.realigned == []


class WrongTeacher:
    """Teaches the proximity to a point far behind the robot, whatever the push
    was about."""

    def teach(self, learner, xi_r, xi_h, index, name):
        feature = cg.features.Proximity(name, "nowhere", 0.1)
        return feature, {"taught_feature": "nowhere", "objects": {"nowhere": [-1.0, -1.0, 0.0]}}


def test_a_repair_that_does_not_explain_the_push_is_reported_and_undone():
    s = dataclasses.replace(sc.load("missing_feature"), learner_model="frozen")
    r = runner.run_scenario(s, simulate=False, repair=True, teacher=WrongTeacher())
    c = r.corrections[0]
    assert c.extra["decision"] == "repair_failed"
    assert "explains a share" in c.extra["reason"]
    assert c.extra["learned"] == []
    assert list(c.theta_after) == s.learner_features  # no feature was added
    assert c.gamma == 0.0
    assert c.theta_after == c.theta_before  # nothing explained, nothing learned


def test_learning_a_feature_replays_only_the_new_weight():
    """Corrections until one needs a new feature: every record starts where the
    previous one ended, and in the record that learns, each old weight moves by
    this push' own update alone (alpha Gamma (Phi_H - Phi_R)), never by the
    stored pushes again; only the new weight is replayed."""
    s = dataclasses.replace(sc.load("missing_feature"), learner_model="frozen", corrections=3)
    robot = cg.Robot.from_urdf(s.urdf, s.ee_link)
    human = runner.make_human(s, robot, np.random.default_rng(0))
    r = runner.run_scenario(s, simulate=False, repair=True, teacher=ExactTeacher(human))
    recs = r.corrections
    for before, after in zip(recs, recs[1:]):
        assert {k: after.theta_before[k] for k in before.theta_after} == before.theta_after
    learning = [c for c in recs if c.extra.get("learned")]
    assert learning, "a feature should have been learned"
    c = learning[0]
    for k in c.theta_before:  # the weights that existed before this push
        own = -s.learner_alpha * c.gamma * (c.phi_h[k] - c.phi_r[k])
        assert c.theta_after[k] == pytest.approx(max(c.theta_before[k] + own, 0.0), abs=1e-12)


def test_a_moved_object_over_several_pushes():
    """laptop_moved with three pushes: realigned at the first (the stale
    laptop weight never grows), and the final plan within 5 % of the cost of a
    robot whose laptop feature was learned at the true position."""
    s = dataclasses.replace(sc.load("laptop_moved"), learner_model="frozen", corrections=3)
    r = runner.run_scenario(s, simulate=False, repair=True)
    first = r.corrections[0]
    assert first.extra["decision"] == "misaligned"
    assert first.extra["realigned"] == ["laptop"]
    assert all(c.extra["decision"] in ("aligned", "misaligned") for c in r.corrections)
    # The reference robot: the same, but trained where the laptop is now.
    objects = [dataclasses.replace(o, train=o.test) for o in s.objects]
    ref = runner.run_scenario(dataclasses.replace(s, objects=objects), simulate=False, repair=True)
    assert ref.corrections[0].extra["decision"] == "aligned"
    assert r.true_cost_after <= 1.05 * ref.true_cost_after
    assert r.true_cost_after < 0.5 * r.true_cost_before


def test_exact_teacher_learns_the_true_feature_and_it_explains_the_push():
    s = dataclasses.replace(sc.load("missing_feature"), learner_model="frozen")
    robot = cg.Robot.from_urdf(s.urdf, s.ee_link)
    human = runner.make_human(s, robot, np.random.default_rng(0))
    r = runner.run_scenario(s, simulate=False, repair=True, teacher=ExactTeacher(human))
    c = r.corrections[0]
    assert c.extra["decision"] == "missing" and c.extra["learned"] == ["learned_1"]
    assert c.extra["share_repaired"] > 0.99
    assert c.extra["share_detected"] < 0.1
    assert r.true_cost_after < 0.5 * r.true_cost_before


def test_share_model_refuses_bad_constants():
    for bad in (
        {"threshold": 1.5},
        {"width": 0.0},
        {"min_relative_activity": -1},
        {"tie_ratio": float("nan")},
        {"tie_ratio": 0.5},
    ):
        with pytest.raises(cg.errors.ParameterError):
            ShareModel(**bad)
    m = ShareModel()
    assert m.p_explained(m.threshold) == pytest.approx(0.5)
    assert m.p_explained(1.0) > 0.99 and m.p_explained(0.5) < 1e-6


def test_a_between_feature_realigned_for_one_object_moves_only_that_end(panda):
    """The gap between laptop and vase, learned with the vase elsewhere: followed
    to the vase's new place it equals the true gap feature there, on a path
    through the new gap. Displacing the end effector instead (the black-box
    form) moves both ends and does not."""
    from corrigible.diagnosis import follow

    laptop, vase_train, vase_now = [0.55, 0.0, 0.1], [0.30, -0.35, 0.1], [0.45, 0.35, 0.1]
    gap = cg.features.Between("gap", "laptop", "vase", 0.08)
    true_fs = cg.FeatureSet(panda, [gap], {"laptop": laptop, "vase": vase_now})
    delta = np.subtract(vase_train, vase_now)
    followed, reads_now = follow(gap, "gap", "vase", "now:vase", delta)
    assert reads_now
    fs = cg.FeatureSet(
        panda, [followed], {"laptop": laptop, "vase": vase_train, "now:vase": vase_now}
    )
    shifted = cg.FeatureSet(
        panda, [cg.Feature.shifted("gap", gap, delta)], {"laptop": laptop, "vase": vase_train}
    )
    down = np.diag([1.0, -1.0, -1.0])
    seed = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    # Waypoints on the new gap.
    pts = [np.add(laptop, t * np.subtract(vase_now, laptop)) for t in (0.2, 0.5, 0.8)]
    qs, q = [], seed
    for p in pts:
        q = panda.ik(p, q, orientation=down)
        qs.append(q)
    xi = np.array(qs)
    truth = true_fs.waypoint_values(xi)[:, 0]
    assert truth.min() > 0.9  # the path really runs along the gap
    assert np.allclose(fs.waypoint_values(xi)[:, 0], truth, atol=1e-12)
    assert not np.allclose(shifted.waypoint_values(xi)[:, 0], truth, atol=0.1)


def test_the_replay_counts_each_stored_push_once_for_the_new_weight_only():
    """Two stored pushes about the missing height: after learning it, the old
    weights are the learner's (the stored pushes already updated them) and the
    new weight is 0 - alpha sum_i Gamma_i dPhi_i over the stored pushes."""
    from corrigible.explain import explained_shares, push_basis

    s = dataclasses.replace(sc.load("missing_feature"), learner_model="frozen")
    fp = runner.first_push(s)
    robot, learner, human, xi, index, u = fp.robot, fp.learner, fp.human, fp.xi, fp.index, fp.push.u
    history = [(xi, u, index), (xi, 0.5 * u, index)]
    d = Diagnoser(s.positions("test"), push=s.human_push, teacher=ExactTeacher(human))
    out = d(learner, xi, u, index, history)
    assert out.learned == ["learned_1"]
    m = len(learner.theta)
    assert np.array_equal(out.theta[:m], learner.theta)
    fs = out.feature_set
    expected = 0.0
    for x, uu, i in history:
        share = explained_shares(
            fs, x, uu, learner.deformation, i, push_basis(robot, x[i])
        ).features[m]
        dphi = fs.phi(learner.deformation.apply(x, uu, i))[m] - fs.phi(x)[m]
        expected = max(expected - learner.alpha * d.model.gamma(share) * dphi, 0.0)
    assert out.theta[m] == pytest.approx(expected, abs=1e-12)
    assert out.theta[m] > 0  # the stored pushes were about it: its weight grew


def _ambiguous_multi_object():
    """The first multi-object dev scene whose first verdict is ambiguous:
    (spec, scenario, first push)."""
    for seed in range(40):
        spec = generate("multi_object", seed)
        s = spec.scenario()
        fp = runner.first_push(s)
        plain = Diagnoser(s.positions("test"), appearance=runner.appearance(s))
        if plain(fp.learner, fp.xi, fp.push.u, fp.index).verdict.ambiguous:
            return spec, s, fp
    raise AssertionError("no ambiguous first push in 40 multi-object dev scenes")


def test_run_with_ask_reports_the_question_and_the_answer():
    """`corrigible run --ask` (run_scenario(ask=True)): the ambiguous first
    verdict asks the simulated human, and the text report shows the options
    and the answer; without ask nothing is asked. Asking needs the share
    diagnosis."""
    from corrigible.errors import ParameterError

    spec, s, _ = _ambiguous_multi_object()
    s = dataclasses.replace(s, corrections=1)
    asked = runner.run_scenario(s, simulate=False, repair=True, ask=True)
    extra = asked.corrections[0].extra
    assert len(extra["asked"]) >= 2 and extra["answer"] in extra["asked"]
    text = runner.format_report(s, asked)
    assert (
        f"asked the human to choose: {', '.join(extra['asked'])}; answer: {extra['answer']}" in text
    )
    plain = runner.run_scenario(s, simulate=False, repair=True)
    assert "asked" not in plain.corrections[0].extra
    assert "asked the human" not in runner.format_report(s, plain)
    with pytest.raises(ParameterError, match="ask: needs the share diagnosis"):
        runner.run_scenario(s, simulate=False, repair=True, diagnosis="beta", ask=True)


def test_an_ambiguous_verdict_can_ask_the_human_and_the_answer_is_recorded():
    """A scene whose first verdict is ambiguous: with ask=HumanChoice the
    simulated human chooses, the choice is the explanation that behaves like
    its true feature, and the outcome records the question and the answer."""
    from corrigible.repair import HumanChoice

    spec, s, fp = _ambiguous_multi_object()
    learner, human, xi, index, u = fp.learner, fp.human, fp.xi, fp.index, fp.push.u
    choice = HumanChoice(human)
    d = Diagnoser(s.positions("test"), appearance=runner.appearance(s), ask=choice)
    out = d(learner, xi, u, index)
    assert choice.queries == 1
    assert len(out.info["asked"]) >= 2
    # The human names the true explanation: the gap, following its moved end.
    label = spec.label
    assert out.info["answer"] == f"{label['feature']}@{label['object']}"
    assert out.decision == "misaligned" and out.realigned[0] == label["feature"]
    # The moved end's own proximity reads it too, so it follows as well.
    assert sorted(out.realigned) == sorted([label["feature"], label["object"]])


def test_an_unsure_verdict_asks_when_the_pushes_run_out_and_may_show_a_template():
    """missing dev seed 9: a noisy human's one push (max_pooled=1, so no
    repeat) leaves the robot at odds under 19:1 and not tied, naming another
    object's proximity as it is. Asking, the robot shows its winner and the
    most likely different explanation, here a missing proximity to obj0 (as
    its template, at a width that is not the human's). Neither is the human's
    feature, so it answers "none of these" and the verdict is missing. Shown
    its own feature among the options, the human names it."""
    from corrigible.diagnosis import SURE_LOG_ODDS
    from corrigible.repair import NONE_OF_THESE, HumanChoice

    spec = generate("missing", 9)
    assert spec.human == "noisy" and spec.label == {
        "decision": "missing",
        "object": None,
        "feature": "obj0",
    }
    s = spec.scenario()
    fp = runner.first_push(s)
    args = (fp.learner, fp.xi, fp.push.u, fp.index)
    plain = Diagnoser(s.positions("test"), appearance=runner.appearance(s), max_pooled=1)(*args)
    assert plain.decision == "aligned" and not plain.verdict.ambiguous
    assert plain.info["margin"] < SURE_LOG_ODDS and "asked" not in plain.info
    choice = HumanChoice(fp.human)
    d = Diagnoser(s.positions("test"), appearance=runner.appearance(s), ask=choice, max_pooled=1)
    out = d(*args)
    assert choice.queries == 1
    assert out.info["asked"][0] == plain.verdict.best.key
    assert out.info["asked"][1].endswith("proximity to obj0@None")
    assert out.info["answer"] == "none of these"
    assert out.decision == "missing" and out.learned == []
    # The human's own feature among the options is named; without it, none is.
    hfs = fp.human.feature_set
    own = cg.FeatureSet(hfs.robot, [hfs.features[hfs.names.index("obj0")]], hfs.objects)
    other = cg.FeatureSet(hfs.robot, [hfs.features[hfs.names.index("obj1")]], hfs.objects)
    xi_h = fp.learner.deformation.apply(fp.xi, fp.push.u, fp.index)
    ask = HumanChoice(fp.human)
    assert ask([(None, other), (None, own)], fp.xi, xi_h, fp.index) == 1
    assert ask([(None, other)], fp.xi, xi_h, fp.index) == NONE_OF_THESE
    # An answer that is no option is refused by name.
    for bad in (2, -2, "obj0", 1.0, True):
        d = Diagnoser(
            s.positions("test"),
            appearance=runner.appearance(s),
            ask=lambda *a, answer=bad: answer,
            max_pooled=1,
        )
        with pytest.raises(cg.errors.ParameterError, match="ask: returned"):
            d(*args)
    # A verdict sure at 19:1 asks nothing.
    sure = next(seed for seed in range(20) if generate("missing", seed).human == "rational")
    s2 = generate("missing", sure).scenario()
    fp2 = runner.first_push(s2)
    d2 = Diagnoser(s2.positions("test"), ask=HumanChoice(fp2.human), max_pooled=1)
    out2 = d2(fp2.learner, fp2.xi, fp2.push.u, fp2.index)
    assert out2.info["margin"] is None or out2.info["margin"] >= SURE_LOG_ODDS
    assert "asked" not in out2.info


def test_a_taught_feature_the_robot_has_makes_the_verdict_that_feature():
    """aligned dev seed 207: a noisy push at one waypoint (max_pooled=1) is
    "missing" by the templates (a 3-D proximity to obj0 at some width beats
    the robot's planar one). The exact teacher then teaches obj0, which is the
    robot's own feature: the verdict becomes "aligned" on it and nothing is
    learned. A missing feature the robot does not have is still learned
    (missing dev seed 1)."""
    from corrigible.diagnosis import Candidate, known_as

    spec = generate("aligned", 207)
    assert spec.human == "noisy" and spec.label["feature"] == "obj0"
    s = spec.scenario()
    fp = runner.first_push(s)
    args = (fp.learner, fp.xi, fp.push.u, fp.index)
    kw = dict(appearance=runner.appearance(s), max_pooled=1)
    assert Diagnoser(s.positions("test"), **kw)(*args).decision == "missing"
    out = Diagnoser(s.positions("test"), teacher=ExactTeacher(fp.human), **kw)(*args)
    assert out.decision == "aligned" and out.verdict.decision == "aligned"
    assert out.verdict.best.feature == "obj0" and out.info["taught_is_known"] == "obj0"
    assert out.learned == [] and out.feature_set.names == fp.learner.feature_set.names
    assert 0.0 < out.gamma <= 1.0
    assert any(
        "taught: obj0, the same function" in line
        for line in runner._diagnosis_lines(
            {
                **out.to_json(),
                "threshold": out.info["threshold"],
                "beta_detected": 1.0,
                "beta_repaired": 1.0,
            }
        )
    )

    spec = generate("missing", 1)
    s = spec.scenario()
    fp = runner.first_push(s)
    out = Diagnoser(s.positions("test"), teacher=ExactTeacher(fp.human), **kw)(
        fp.learner, fp.xi, fp.push.u, fp.index
    )
    assert out.decision == "missing" and out.learned == ["learned_1"]
    assert "taught_is_known" not in out.info

    # known_as: the same function (as it is, or following a moved object) is
    # found; another object's proximity and a constant feature are not.
    fs = fp.learner.feature_set
    name = fs.names[0]
    inner = fs.features[0]
    states = fp.xi
    assert known_as(fs, [], inner, {}, states) == (name, "as-is", None)
    obj = inner.to_dict()["object"]
    delta = np.array([0.0, 0.2, 0.0])
    moved = Candidate(obj, "moved", obj, delta, np.asarray(fs.objects[obj]) - delta)
    shifted = cg.Feature.shifted("taught", inner, delta)
    found = known_as(fs, [moved], shifted, {}, states)
    assert found[:2] == (name, "moved") and found[2] is moved
    assert known_as(fs, [], shifted, {}, states) is None
    other = cg.features.Proximity("other", "elsewhere", 0.2)
    assert known_as(fs, [], other, {"elsewhere": [0.3, -0.4, 0.1]}, states) is None
    assert known_as(fs, [], cg.features.Height("flat", -50.0, 0.1), {}, states) is None


def test_the_exact_teacher_teaches_a_gap_whose_ends_moved_apart_as_the_human_has_it():
    """multi_object dev seed 93: obj1, one end of the gap, moved. The exact
    teacher's gap reads obj1 where it is now and obj0 where it stayed (one
    shift of the whole feature would move both ends), so it is the human's gap
    to rounding and the realigned gap (the moved end only) is what it is."""
    from corrigible.diagnosis import known_as

    spec = generate("multi_object", 93)
    assert spec.label == {"decision": "misaligned", "object": "obj1", "feature": "gap"}
    s = spec.scenario()
    fp = runner.first_push(s)
    fs, hfs = fp.learner.feature_set, fp.human.feature_set
    xi_h = fp.learner.deformation.apply(fp.xi, fp.push.u, fp.index)
    teacher = ExactTeacher(fp.human)
    assert teacher.feature_to_teach(fp.xi, xi_h) == "gap"
    feature, info = teacher.teach(fp.learner, fp.xi, xi_h, fp.index, "learned_1")
    extra = info["objects"]
    assert list(extra) == ["now:obj1"]
    states = np.vstack([fp.xi, xi_h])
    mine = cg.FeatureSet(fs.robot, [feature], {**fs.objects, **extra}).waypoint_values(states)
    truth = hfs.waypoint_values(states)[:, hfs.names.index("gap")]
    np.testing.assert_allclose(np.asarray(mine)[:, 0], truth, rtol=0, atol=1e-12)
    cands = Diagnoser(s.positions("test"), appearance=runner.appearance(s)).candidates(fs)
    name, kind, cand = known_as(fs, cands, feature, extra, states)
    assert (name, kind, cand.object) == ("gap", "moved", "obj1")


def test_templates_leave_out_what_the_robot_already_has(panda):
    """A missing proximity at the place of one of the robot's own (or where a
    candidate object would take it) is the robot's feature at another width,
    not a missing one; the rest is tried at every width."""
    from corrigible.diagnosis import TEMPLATE_WIDTHS, Candidate, covered, templates

    fs = cg.FeatureSet(
        panda,
        [cg.features.Proximity("laptop", "laptop", 0.15), cg.features.Height("h", 0.0, 0.5)],
        {"laptop": [0.5, 0.0, 0.1]},
    )
    now = {"laptop": [0.5, 0.0, 0.1], "phone": [0.3, 0.3, 0.1], "cup": [0.2, -0.4, 0.1]}
    labels = [label for label, _ in templates(now, covered=covered(fs, []))]
    assert "height" not in labels and "proximity to laptop" not in labels
    for label in ("planar proximity to laptop", "proximity to phone", "planar proximity to cup"):
        assert labels.count(label) == len(TEMPLATE_WIDTHS)
    # The laptop feature would follow the phone as a copy: the phone is covered too.
    phone = Candidate(
        "phone", "new", "laptop", np.subtract(now["laptop"], now["phone"]), now["phone"]
    )
    labels = [label for label, _ in templates(now, covered=covered(fs, [phone]))]
    assert "proximity to phone" not in labels and "proximity to cup" in labels
    # Without the robot's features, everything is a template.
    assert len(templates(now)) == 1 + 2 * len(now) * len(TEMPLATE_WIDTHS)


@pytest.mark.parametrize(
    "name, covered_labels, open_labels",
    [
        ("vase", {"proximity to vase", "proximity to laptop"}, {"height"}),
        # The stale learned laptop does not cover the laptop where it is now.
        ("laptop_moved", {"proximity to vase"}, {"proximity to laptop", "height"}),
        ("missing_feature", {"proximity to vase"}, {"height"}),
    ],
)
def test_a_template_that_is_a_learned_feature_does_not_compete(name, covered_labels, open_labels):
    """A learned feature has no place to cover templates by: a template whose
    values along the plan correlate with a learned feature's by the share
    threshold is that feature (robots learned from traces, bundled scenes)."""
    from corrigible.diagnosis import hypothesis_sets, learned_templates

    scene = dataclasses.replace(sc.load(name), learner_model="learned")
    robot = cg.Robot.from_urdf(scene.urdf, scene.ee_link)
    learner = runner.make_learner(scene, robot)
    xi = learner.plan(*sc.endpoints(scene, robot), scene.waypoints).xi
    sets = hypothesis_sets(learner.feature_set, [], scene.positions("test"))
    known = learned_templates(sets, xi, ShareModel())
    assert covered_labels <= known and not (open_labels & known)
    # Analytic features cover by place, not by values: nothing here.
    frozen = runner.make_learner(sc.load(name), robot)
    sets = hypothesis_sets(frozen.feature_set, [], scene.positions("test"))
    assert learned_templates(sets, xi, ShareModel()) == set()


def test_only_features_that_read_an_object_may_follow_it(panda):
    """Eq. 14 realigns phi(R, o) as phi(R, o - Delta): a feature that does not
    read the moved object is unchanged by it, so it has no "moved" hypothesis
    for that object (as a displaced end effector it would be a different,
    meaningless function); one that reads it has, and so has a learned one,
    which reads every object."""
    from corrigible.diagnosis import Candidate, can_follow, hypothesis_sets, objects_read

    laptop, vase = [0.6, -0.3, 0.1], [0.2, -0.5, 0.1]
    prox = cg.features.Proximity("vase", "vase", 0.12)
    other = cg.features.Proximity("laptop", "laptop", 0.12)
    gap = cg.features.Between("gap", "laptop", "vase", 0.08)
    height = cg.features.Height("h", 0.0, 0.5)
    shifted = cg.Feature.shifted("vase2", prox, np.array([0.1, 0.0, 0.0]))
    assert objects_read(prox) == {"vase"} and objects_read(gap) == {"laptop", "vase"}
    assert objects_read(height) == frozenset() and objects_read(shifted) == {"vase"}
    assert can_follow(gap, "vase") and not can_follow(other, "vase")
    assert not can_follow(height, "vase")
    fs = cg.FeatureSet(panda, [prox, other, gap, height], {"laptop": laptop, "vase": vase})
    moved = Candidate(
        "vase", "moved", "vase", np.array([0.0, 0.3, 0.0]), np.array([0.2, -0.2, 0.1])
    )
    followers = sorted(
        name
        for set_, meta in hypothesis_sets(fs, [moved])
        for name, kind, _ in meta
        if kind == "moved"
    )
    assert followers == ["gap", "vase"]


def _vase_gap(panda, endpoints):
    """The vase moved onto the path; the robot has the vase's proximity and the
    gap between laptop and vase, learned with the vase where it was:
    (objects now, learner, the features at the true positions, xi)."""
    laptop, vase_train, vase_now = [0.60, -0.30, 0.1], [0.2, -0.5, 0.1], [0.48, 0.10, 0.26]
    prox = cg.features.Proximity("vase", "vase", 0.12)
    gap = cg.features.Between("gap", "laptop", "vase", 0.08)
    fs = cg.FeatureSet(panda, [prox, gap], {"laptop": laptop, "vase": vase_train})
    learner = Learner(fs, [1.0, 1.0], cg.Deformation(20, 0.05, window=5))
    true_fs = cg.FeatureSet(panda, [prox, gap], {"laptop": laptop, "vase": vase_now})
    return {"laptop": laptop, "vase": vase_now}, learner, true_fs, np.linspace(*endpoints, 20)


def test_a_moved_object_realigns_every_feature_that_reads_it(panda, endpoints):
    """The vase moved onto the path; the push is about the vase's proximity.
    The gap between laptop and vase reads the vase too, so it follows as well
    (only its vase end), and equals the true gap feature on the path."""
    now, learner, true_fs, xi = _vase_gap(panda, endpoints)
    human = cg.SimulatedHuman(true_fs, [3.0, 0.0], effort=0.01)
    push = human.correct(xi, learner.deformation, index=8)
    out = Diagnoser(now)(learner, xi, push.u, 8)
    assert out.decision == "misaligned" and out.verdict.best.feature == "vase"
    assert sorted(out.realigned) == ["gap", "vase"]
    assert np.allclose(out.feature_set.waypoint_values(xi), true_fs.waypoint_values(xi), atol=1e-9)


@pytest.mark.parametrize("index", [6, 8, 10])
@pytest.mark.parametrize("human_theta", [(0.2, 1.0), (3.0, 0.1)])
def test_a_realignment_credits_the_feature_the_human_weighs(panda, endpoints, index, human_theta):
    """Both the vase's proximity and the gap read the moved vase; the human
    (several features at once, Assumption 1 off) weighs one of them more than
    the robot does. The push is credited to the feature of the human's largest
    weighted change, whatever the robot's weights, and the realignment moves
    both and is checked as one claim."""
    now, learner, true_fs, xi = _vase_gap(panda, endpoints)
    human = cg.SimulatedHuman(true_fs, list(human_theta), effort=0.01)
    push = human.correct(xi, learner.deformation, index=index)
    xi_h = learner.deformation.apply(xi, push.u, index)
    weighted = np.asarray(human_theta) * (true_fs.phi(xi) - true_fs.phi(xi_h))
    about = true_fs.names[int(np.argmax(weighted))]
    # The verdict on this one push (not pooled with repeats: max_pooled=1).
    out = Diagnoser(now, max_pooled=1)(learner, xi, push.u, index)
    assert out.decision == "misaligned", out.reason
    assert out.verdict.best.feature == about, (weighted, out.verdict.best.key)
    assert sorted(out.realigned) == ["gap", "vase"]


@pytest.mark.parametrize("width", [0.07, 0.14, 0.3])
def test_a_missing_proximity_is_explained_at_its_own_width(panda, endpoints, width):
    """The robot knows a missing feature's kind, not its width: the template's
    share is maximised over the width, so a rational push about a proximity
    whose width lies between the grid's points is explained exactly, and the
    width is recovered. (The robot has only a height feature, so the cup can
    be no copy of an object it knows.)"""
    from corrigible.diagnosis import TEMPLATE_WIDTHS

    assert width not in TEMPLATE_WIDTHS
    cup = [0.5, 0.3, 0.2]
    height = cg.features.Height("height", 0.0, 0.5)
    learner = Learner(cg.FeatureSet(panda, [height], {}), [1.0], cg.Deformation(20, 0.05, window=5))
    xi = np.linspace(*endpoints, 20)
    true_fs = cg.FeatureSet(
        panda, [height, cg.features.Proximity("cup", "cup", width)], {"cup": cup}
    )
    human = cg.SimulatedHuman(true_fs, [0.0, 3.0], effort=0.01)
    push = human.correct(xi, learner.deformation, index=6)
    out = Diagnoser({"cup": cup})(learner, xi, push.u, 6)
    assert out.decision == "missing"
    s = out.verdict.suggested
    assert s.feature == "proximity to cup" and s.score.share > 1 - 1e-6
    assert float(s.score.name.rsplit("@", 1)[1]) == pytest.approx(width, rel=0.01)


def test_relative_activity_is_the_value_near_the_push_over_the_largest(panda, endpoints):
    """A feature small all along the path is touched where it is largest; one
    whose core the path passes elsewhere is not touched by a push far from it."""
    from corrigible.explain import explained_shares

    xi = np.linspace(*endpoints, 20)
    ee = np.array([panda.fk(q) for q in xi])
    far = ee[2] + [0.0, 0.0, 0.5]  # far above the start: small everywhere, largest there
    near_end = ee[-1]  # the path's end passes through this one's core
    fs = cg.FeatureSet(
        panda,
        [cg.features.Proximity("far", "far", 0.1), cg.features.Proximity("end", "end", 0.05)],
        {"far": far, "end": near_end},
    )
    u = np.array([0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    s = explained_shares(fs, xi, u, cg.Deformation(20, 0.05, window=3), 2).by_name()
    assert s["far"].activity < 1e-3 and s["far"].relative_activity > 0.9
    assert s["end"].scale > 0.99 and s["end"].relative_activity < 1e-3
    m = ShareModel()
    assert m.touched(s["far"]) and not m.touched(s["end"])


def test_a_joint_verdict_is_checked_with_the_joint_share():
    """Assumption 1 off: no single feature explains the push, the gap following
    its moved end does together with the others (a joint verdict). Its repair
    is checked by that same measure, so it is applied, not reported failed."""
    found = None
    # Seeds 60-99: under the current rules dev seeds 0-59 hold no joint
    # misaligned first push (measured), and every joint verdict is a case: its
    # winner's single share is under the threshold by construction.
    for seed in range(60, 100):
        spec = generate("multi_object", seed)
        if spec.assumption1 or spec.human != "rational" or spec.sensed:
            continue
        s = spec.scenario()
        fp = runner.first_push(s)
        d = Diagnoser(
            s.positions("test"),
            push=s.human_push,
            appearance=runner.appearance(s),
            max_pooled=1,  # the verdict on this push alone
        )
        out = d(fp.learner, fp.xi, fp.push.u, fp.index)
        if out.verdict.joint and out.verdict.decision == "misaligned":
            found = out
            break
    assert found is not None, "no joint misaligned verdict in multi-object dev seeds 60-99"
    assert found.decision == "misaligned", found.reason
    assert found.share_repaired >= ShareModel().threshold
    assert found.verdict.best.feature in found.realigned


@pytest.mark.parametrize("k", [3, 7])
def test_the_push_likelihood_is_the_integral_over_push_size_and_noise(k):
    """diagnosis.log_likelihood against the double integral it stands for:
    y = s d + e, flat prior on s >= 0, 1/sigma on the noise's size, both
    integrated out numerically. Ratios between directions must agree (the
    common constant cancels), and they do not depend on ||y||."""
    from corrigible.diagnosis import log_likelihood
    from scipy import integrate

    def marginal(cos, norm):
        y = np.zeros(k)
        y[0] = norm
        d = np.zeros(k)
        d[0], d[1] = cos, np.sqrt(1.0 - cos * cos)

        def f(s, log_sigma):
            sigma = np.exp(log_sigma)
            r2 = float(np.sum((y - s * d) ** 2))
            return (2 * np.pi * sigma**2) ** (-k / 2) * np.exp(-r2 / (2 * sigma**2))

        lo = np.log(norm) - 12.0
        return integrate.dblquad(f, lo, np.log(norm) + 4.0, 0.0, 50.0 * norm, epsrel=1e-9)[0]

    for c1, c2 in [(0.995, 0.98), (0.99, 0.9), (0.3, -0.2)]:
        want = np.log(marginal(c1, 1.0) / marginal(c2, 1.0))
        assert log_likelihood(c1, k) - log_likelihood(c2, k) == pytest.approx(want, rel=1e-3)
        again = np.log(marginal(c1, 2.0) / marginal(c2, 2.0))
        assert again == pytest.approx(want, rel=1e-3)
    if k == 3:  # the closed form 1 / (1 - c)
        assert log_likelihood(0.9, 3) - log_likelihood(0.5, 3) == pytest.approx(np.log(0.5 / 0.1))


def test_a_push_goes_to_the_most_likely_explanation_given_its_strength():
    """Two explaining hypotheses: a residual three times smaller does not outweigh
    a push that took 50x more cost off through the other feature; with equal
    strengths the smaller residual wins (k = 3: likelihood 1 / (1 - cos))."""
    from corrigible.diagnosis import Hypothesis, _pick
    from corrigible.explain import FeatureShare

    def hyp(name, share, change):
        c = float(np.sqrt(share))
        s = FeatureShare(name, share, c, 1.0, 0.5, change, 0.5)
        return Hypothesis(name, "as-is", None, None, None, s, True, 1.0)

    model = ShareModel()
    close, strong = hyp("close", 0.997, -0.01), hyp("strong", 0.99, -0.5)
    assert _pick([close, strong], model, 3)[0].feature == "strong"
    even = hyp("even", 0.99, -0.01)
    assert _pick([close, even], model, 3)[0].feature == "close"


@pytest.mark.parametrize(
    "name, decision, key",
    [
        ("vase", "aligned", "vase"),
        ("laptop_moved", "misaligned", "laptop@laptop"),
        ("missing_feature", "missing", None),
    ],
)
def test_noisy_humans_are_mostly_understood(name, decision, key):
    """A Boltzmann-noisy human (eq. 4) whose push noise is 20 % of the push,
    the middle of the generated scenes' 10-30 %: over 20 seeds the first push's
    verdict is right at least 16 times. The bar (80 %) was set before running:
    the test split's noisy-human figure is 84.7 % over all families."""
    s = dataclasses.replace(sc.load(name), learner_model="frozen")
    fp = runner.first_push(s)
    # The Laplace covariance of the push is (rationality H)^-1 with
    # H ~ 2 effort B^T B (B = J_v^T): noise of norm nu ||F|| (scenes._check).
    b = np.asarray(fp.robot.jacobian(fp.xi[fp.index]))[:3].T
    hscale = 2 * s.human_effort * float(np.mean(np.linalg.eigvalsh(b.T @ b)))
    force = (
        np.linalg.norm(fp.push.force) if fp.push.force is not None else np.linalg.norm(fp.push.u)
    )
    noisy = dataclasses.replace(s, human_rationality=3.0 / (hscale * (0.2 * force) ** 2))
    right = 0
    for seed in range(20):
        human = runner.make_human(noisy, fp.robot, np.random.default_rng(seed))
        push = human.correct(fp.xi, fp.learner.deformation, index=fp.index)
        d = Diagnoser(s.positions("test"), push=s.human_push, appearance=runner.appearance(s))
        v = d(fp.learner, fp.xi, push.u, fp.index).verdict
        got = None if v.best is None else v.best.key
        right += v.decision == decision and (key is None or got == key)
    assert right >= 16, f"{right} of 20 right"
