"""Scenario files: every bundled one parses, and every kind of mistake is a
ScenarioError whose message names the offending field."""

from __future__ import annotations

import corrigible
import numpy as np
import pytest
from corrigible.errors import ScenarioError
from corrigible.scenario import bundled, endpoints, load, parse

BUNDLED = ("between", "laptop_moved", "missing_feature", "new_object", "unknown_identity", "vase")

# A complete scenario that leaves as much as possible to the defaults.
MINIMAL = """
name = "minimal"

[robot]
start = [0.30, 0.45, 0.20]
goal = [0.62, 0.40, 0.20]

[[objects]]
name = "vase"
shape = "cylinder"
train = [0.46, 0.38, 0.18]

[[objects]]
name = "laptop"
train = [0.55, 0.00, 0.10]
test = [0.46, 0.40, 0.10]

[[features]]
name = "vase"
kind = "proximity"
objects = ["vase"]

[[features]]
name = "table"
kind = "height"
"""


@pytest.fixture(scope="module")
def panda():
    return corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")


def vase() -> str:
    return bundled()["vase"]


def edit(text: str, old: str, new: str) -> str:
    """`text` with its one occurrence of `old` replaced (so a typo in a test fails loudly)."""
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times"
    return text.replace(old, new)


def fails(text: str, *words: str) -> str:
    with pytest.raises(ScenarioError) as e:
        parse(text, "case.toml")
    msg = str(e.value)
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


# ---------------------------------------------------------------- what parses


def test_the_bundled_scenarios_are_all_there():
    assert set(bundled()) == set(BUNDLED)


@pytest.mark.parametrize("name", BUNDLED)
def test_every_bundled_scenario_parses_and_loads_by_name(name, panda):
    s = parse(bundled()[name], name)
    assert s.name and s.description
    assert s.waypoints == 20 and s.corrections >= 1
    assert set(s.learner_features) <= {f.name for f in s.features}
    assert set(s.human_theta) == {f.name for f in s.features}
    by_name = load(name)
    assert by_name.name == s.name and "bundled" in by_name.source
    start, goal = endpoints(s, panda)
    assert start.shape == goal.shape == (7,)


def test_which_objects_moved_since_training():
    assert [o.name for o in load("laptop_moved").objects if o.moved] == ["laptop"]
    assert not any(o.moved for o in load("vase").objects)
    assert not any(o.moved for o in load("missing_feature").objects)


def test_defaults():
    s = parse(MINIMAL)
    # An object without `test` stands where it stood in training.
    vase_obj, laptop = s.object("vase"), s.object("laptop")
    assert np.array_equal(vase_obj.test, vase_obj.train) and not vase_obj.moved
    assert vase_obj.test is not vase_obj.train  # a copy, not an alias
    assert laptop.moved and np.allclose(laptop.test, [0.46, 0.40, 0.10])
    assert laptop.shape == "box"
    assert s.window == 5 and s.mu == 0.05
    assert s.waypoints == 20 and s.seed == 0 and s.description == ""
    assert s.urdf == "franka_panda/panda.urdf" and s.ee_link == "panda_grasptarget"
    assert s.orientation == "down"
    assert s.feature("vase").params == {"sigma": 0.15, "planar": False}
    assert s.feature("table").params == {"table_z": 0.0, "range": 0.5}
    # The learner has every feature at weight 1; the human weighs them 0.
    assert s.learner_features == ["vase", "table"]
    assert s.learner_theta == {"vase": 1.0, "table": 1.0}
    assert s.human_theta == {"vase": 0.0, "table": 0.0}
    assert s.learner_alpha == 0.5 and s.learner_effort is None
    assert s.human_effort == 1.0 and s.human_rationality is None and s.human_push == "force"
    assert s.corrections == 1 and s.smoothness == 1.0


def test_whole_trajectory_deformation_has_no_window():
    s = parse(MINIMAL + '\n[deformation]\nform = "whole"\nmu = 0.1\n')
    assert s.window is None and s.mu == 0.1


def test_an_integer_is_accepted_where_a_number_is_expected():
    s = parse(edit(vase(), "sigma = 0.10", "sigma = 1"))
    assert s.feature("vase").params["sigma"] == 1.0


def test_joint_space_endpoints(panda):
    q = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]
    text = edit(vase(), "start = [0.30, 0.45, 0.20]", f"start_q = {q}")
    s = parse(text)
    assert s.start is None and np.allclose(s.start_q, q)
    start, _ = endpoints(s, panda)
    assert np.allclose(start, q)


def test_load_a_file_from_disk(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(MINIMAL)
    s = load(path)
    assert s.name == "minimal" and s.source == str(path)
    assert load(str(path)).name == "minimal"


# ---------------------------------------------------------------- what does not


@pytest.mark.parametrize(
    "old, new, where",
    [
        ("seed = 0", 'seed = 0\ncolour = "red"', "the top level"),
        ("waypoints = 20", "waypoints = 20\nspeed = 1.0", "[robot]"),
        ('shape = "cylinder"', 'shape = "cylinder"\nmass = 0.3', "[objects[1]]"),
        ("sigma = 0.10", "sigma = 0.10\nwidth = 2.0", "features[1]:"),
        ("corrections = 1", "corrections = 1\npatience = 3", "[human]"),
        ("effort = 0.3", "effort = 0.3\nrate = 2", "[learner]"),
    ],
)
def test_an_unknown_field_is_named(old, new, where):
    field = new.split("\n")[-1].split(" = ")[0]
    fails(edit(vase(), old, new), f"unknown field '{field}'", where, "case.toml")


def test_an_unknown_field_in_an_optional_table_is_named():
    fails(vase() + "\n[deformation]\nwindw = 3\n", "unknown field 'windw'", "[deformation]")
    fails(vase() + "\n[planner]\nsmooth = 3\n", "unknown field 'smooth'", "[planner]")


def test_a_feature_referring_to_a_missing_object():
    fails(edit(vase(), 'objects = ["vase"]', 'objects = ["teapot"]'), "'vase'", "'teapot'")


def test_an_unknown_feature_kind():
    text = edit(vase(), 'kind = "proximity"\nobjects = ["vase"]', 'kind = "nearness"\nobjects = []')
    fails(text, "features[1].kind", "'nearness'", "proximity")


def test_an_unknown_shape():
    fails(edit(vase(), 'shape = "cylinder"', 'shape = "torus"'), "objects[1].shape", "'torus'")


@pytest.mark.parametrize(
    "old, new, field",
    [
        ("sigma = 0.10", 'sigma = "wide"', "features[1].sigma"),
        ("waypoints = 20", 'waypoints = "twenty"', "robot.waypoints"),
        ("waypoints = 20", "waypoints = 20.5", "robot.waypoints"),
        ("seed = 0", "seed = true", "seed"),
        ("effort = 0.002", 'effort = "low"', "human.effort"),
        ("start = [0.30, 0.45, 0.20]", 'start = [0.30, "y", 0.20]', "robot.start"),
        ("start = [0.30, 0.45, 0.20]", "start = [0.30, 0.45]", "robot.start"),
        ("train = [0.46, 0.38, 0.18]", 'train = "on the table"', "objects[1].train"),
        ("vase = 4.0 }", 'vase = "high" }', "human.theta.vase"),
        ("vase = 0.2 }", 'vase = "low" }', "learner.theta.vase"),
        ("vase = 4.0 }", "vase = true }", "human.theta.vase"),
        (
            "start = [0.30, 0.45, 0.20]",
            'start_q = ["a", 0, 0, -1, 0, 1, 0]',
            "robot.start_q",
        ),
        ('objects = ["vase"]', 'objects = "vase"', "features[1].objects"),
    ],
)
def test_a_value_of_the_wrong_type_is_named(old, new, field):
    fails(edit(vase(), old, new), field)


@pytest.mark.parametrize(
    "old, new, field",
    [
        ("sigma = 0.10", "sigma = -0.10", "features[1].sigma"),
        ("waypoints = 20", "waypoints = 3", "robot.waypoints"),
        ("effort = 0.3", "effort = 0", "learner.effort"),
        ("corrections = 1", "corrections = -1", "human.corrections"),
    ],
)
def test_a_value_out_of_range_is_named(old, new, field):
    fails(edit(vase(), old, new), field)


def test_invalid_toml():
    fails(edit(vase(), "[robot]", "[robot"), "not valid TOML", "case.toml")


def test_start_and_start_q_both_or_neither():
    q = "start_q = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]"
    both = edit(vase(), "start = [0.30, 0.45, 0.20]", "start = [0.30, 0.45, 0.20]\n" + q)
    fails(both, "'start'", "'start_q'")
    fails(edit(vase(), "start = [0.30, 0.45, 0.20]\n", ""), "'start'", "'start_q'")
    fails(edit(vase(), "goal = [0.62, 0.40, 0.20]\n", ""), "'goal'", "'goal_q'")


def test_learner_features_naming_an_unknown_feature():
    text = edit(vase(), 'features = ["laptop", "vase"]', 'features = ["laptop", "table"]')
    fails(text, "learner.features", "'table'")


def test_weights_for_a_feature_nobody_has():
    fails(edit(vase(), "vase = 4.0 }", "vase = 4.0, table = 1.0 }"), "human.theta", "'table'")
    # learner.theta may only weigh the learner's own features.
    text = edit(vase(), 'features = ["laptop", "vase"]', 'features = ["laptop"]')
    msg = fails(text, "learner.theta", "'vase'")
    assert "learner.features" in msg


def test_a_name_listed_twice():
    fails(
        edit(vase(), 'features = ["laptop", "vase"]', 'features = ["vase", "vase"]'),
        "learner.features",
        "'vase'",
        "twice",
    )
    # Two objects named 'laptop' (the vase renamed, and its feature with it).
    second = edit(vase(), 'name = "vase"\nshape', 'name = "laptop"\nshape')
    fails(second.replace('objects = ["vase"]', 'objects = ["laptop"]'), "'laptop'", "twice")


def test_a_missing_required_field():
    fails(edit(vase(), 'name = "vase"\ndescription', "description"), "name", "required")
    fails(edit(vase(), 'kind = "proximity"\nobjects = ["vase"]', 'objects = ["vase"]'), "kind")


def test_an_unreachable_start_is_named_at_endpoints(panda):
    s = parse(edit(vase(), "start = [0.30, 0.45, 0.20]", "start = [3.0, 0.45, 0.20]"), "far")
    with pytest.raises(ScenarioError, match=r"robot\.start .*unreachable"):
        endpoints(s, panda)


def test_a_joint_start_outside_the_limits_or_of_the_wrong_length(panda):
    q7 = "start_q = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 9.0]"
    s = parse(edit(vase(), "start = [0.30, 0.45, 0.20]", q7))
    with pytest.raises(ScenarioError, match=r"robot\.start_q .*joint limits"):
        endpoints(s, panda)
    s = parse(edit(vase(), "start = [0.30, 0.45, 0.20]", "start_q = [0.0, 0.0]"))
    with pytest.raises(ScenarioError, match=r"robot\.start_q has 2 values"):
        endpoints(s, panda)


def test_a_file_that_does_not_exist(tmp_path):
    missing = tmp_path / "nowhere" / "gone.toml"
    with pytest.raises(ScenarioError, match="gone.toml"):
        load(missing)
    with pytest.raises(ScenarioError, match="'no_such_scenario'") as e:
        load("no_such_scenario")
    assert "vase" in str(e.value)  # it lists what is bundled


def test_scenario_error_is_a_value_error():
    with pytest.raises(ValueError):
        parse("not toml at all ][")
