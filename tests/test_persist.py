"""Saving and loading a learner: realigned and learned features survive; damage is refused."""

import json
from pathlib import Path

import corrigible
import numpy as np
import pytest
from corrigible import features as F
from corrigible.errors import ParameterError
from corrigible.persist import load, save
from corrigible.runner import make_learner
from corrigible.scenario import endpoints
from corrigible.scenario import load as load_scenario

URDF, EE = "franka_panda/panda.urdf", "panda_grasptarget"


@pytest.fixture(scope="module")
def learner_and_path():
    scenario = load_scenario("laptop_moved")
    robot = corrigible.Robot.from_urdf(URDF, EE)
    learner = make_learner(scenario, robot)
    fs = corrigible.realign(learner.feature_set, ["laptop"], "laptop", [0.46, 0.40, 0.10])
    rng = np.random.default_rng(0)
    dim = F.raw_state_dim(len(fs.objects))
    layers = [(rng.normal(size=(8, dim)), rng.normal(size=8)), (rng.normal(size=(1, 8)), [0.1])]
    fs = fs.with_feature(F.Learned("learned_1", layers, 0.02, (-1.0, 2.0)))
    fs = fs.with_feature(F.Between("gap", "laptop", "vase", 0.1))
    learner.feature_set = fs
    learner.theta = np.array([1.7, 0.9, 0.05, 0.3])
    start, goal = endpoints(scenario, robot)
    xi = np.linspace(start, goal, scenario.waypoints)
    return learner, xi


def test_a_saved_learner_loads_back_the_same(learner_and_path, tmp_path):
    learner, xi = learner_and_path
    path = tmp_path / "learner.json"
    save(learner, path, urdf=URDF, ee_link=EE)
    back = load(path)
    assert back.names == learner.names
    assert [f.kind for f in back.feature_set.features] == [
        "shifted",
        "proximity",
        "learned",
        "between",
    ]
    np.testing.assert_array_equal(back.theta, learner.theta)
    np.testing.assert_array_equal(back.feature_set.phi(xi), learner.feature_set.phi(xi))
    np.testing.assert_array_equal(back.feature_set.jacobian(xi), learner.feature_set.jacobian(xi))
    assert back.deformation.window == learner.deformation.window
    assert back.effort == learner.effort and back.alpha == learner.alpha
    assert back.relevance.relevant == learner.relevance.relevant
    # And it keeps working: the same detection from the same push.
    u = np.array([1.0, -1.0, 0.5, 0.5, 0.0, 0.3, 0.0])
    assert back.detect(xi, u, 6).beta == learner.detect(xi, u, 6).beta


def test_damaged_files_are_refused_whole(learner_and_path, tmp_path):
    learner, _ = learner_and_path
    path = tmp_path / "learner.json"
    save(learner, path, urdf=URDF, ee_link=EE)
    text = path.read_text()

    truncated = tmp_path / "truncated.json"
    truncated.write_text(text[: len(text) // 2])
    with pytest.raises(ParameterError, match="not valid JSON"):
        load(truncated)

    doc = json.loads(text)
    doc["payload"]["theta"][0] = 99.0
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(doc))
    with pytest.raises(ParameterError, match="checksum"):
        load(edited)

    doc = json.loads(text)
    doc["version"] = 999
    other = tmp_path / "other.json"
    other.write_text(json.dumps(doc))
    with pytest.raises(ParameterError, match="version"):
        load(other)

    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"hello": 1}))
    with pytest.raises(ParameterError, match="not a corrigible learner"):
        load(foreign)
    with pytest.raises(ParameterError, match="cannot read"):
        load(tmp_path / "missing.json")
    assert not list(tmp_path.glob("*.tmp"))  # the atomic write left nothing behind


def test_a_learner_refuses_bad_settings(learner_and_path):
    from corrigible.errors import NonFiniteError, ShapeError
    from corrigible.loop import Learner

    learner, _ = learner_and_path
    fs, d = learner.feature_set, learner.deformation
    with pytest.raises(ShapeError, match="theta"):
        Learner(fs, [1.0], d)
    with pytest.raises(NonFiniteError, match="theta"):
        Learner(fs, [np.nan] * len(fs), d)
    with pytest.raises(ParameterError, match="effort"):
        Learner(fs, [1.0] * len(fs), d, effort=0.0)


#: Written by the code before feature descriptions moved into the core (every
#: kind, shifted ones nested, a learned one); Phi at XI as that code gave it.
BEFORE = Path(__file__).parent / "data" / "learner_every_kind.json"
PHI_BEFORE = [
    "0x1.ae4747dcabbcap+1",
    "0x1.050a276aeee2bp+4",
    "0x1.da83a37c22addp+3",
    "0x1.f8477e53178bap+2",
    "0x1.e166d936f5988p-4",
    "0x1.7f0a7a2a92a65p+3",
    "0x0.0p+0",
    "0x1.a5a82410463f7p+1",
    "0x0.0p+0",
]


def test_a_file_written_before_loads_and_saves_back_byte_for_byte(tmp_path):
    learner = load(BEFORE)
    kinds = {f.kind for f in learner.feature_set.features}
    assert kinds == {k["name"] for k in corrigible._core.feature_kinds()}
    seed = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    phi = learner.feature_set.phi(np.linspace(seed, seed + 0.4, 20))
    assert [float(v).hex() for v in phi] == PHI_BEFORE
    path = tmp_path / "again.json"
    save(learner, path, urdf="franka_panda/panda.urdf", ee_link="panda_grasptarget")
    assert path.read_bytes() == BEFORE.read_bytes()
