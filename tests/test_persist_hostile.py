"""Hostile input to learner and calibration files (issue 15): the checksum
covers the objects' order, relative URDFs resolve against the file, values are
checked on save and load, load raises only the library's errors, and writes are
atomic, unique and never replace anything but a regular file."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import corrigible
import numpy as np
import pytest
from corrigible import features as F
from corrigible._paths import pybullet_data_path
from corrigible.calibrate import Calibration
from corrigible.errors import ParameterError, UrdfError
from corrigible.loop import Learner
from corrigible.persist import load, save

URDF, EE = "franka_panda/panda.urdf", "panda_grasptarget"
XI_SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])


def _learner(robot) -> Learner:
    """Two objects and a learned feature, which reads the objects in order."""
    objects = {"laptop": [0.50, 0.02, 0.22], "vase": [0.40, 0.28, 0.30]}
    rng = np.random.default_rng(3)
    dim = F.raw_state_dim(len(objects))
    layers = [(rng.normal(size=(8, dim)), rng.normal(size=8)), (rng.normal(size=(1, 8)), [0.1])]
    fs = corrigible.FeatureSet(
        robot,
        [F.Proximity("laptop", "laptop", 0.15), F.Learned("learned_1", layers, 0.02, (-1.0, 2.0))],
        objects,
    )
    return Learner(fs, [0.7, 0.4], corrigible.Deformation(20, 0.05, window=5))


@pytest.fixture(scope="module")
def robot():
    return corrigible.Robot.from_urdf(URDF, EE)


@pytest.fixture
def learner(robot):
    return _learner(robot)


@pytest.fixture
def xi():
    return np.linspace(XI_SEED, XI_SEED + 0.4, 20)


def _resign(doc: dict) -> dict:
    """Recompute a version 2 checksum the way the format documents it."""
    body = json.dumps(
        doc["payload"], sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    )
    doc["sha256"] = hashlib.sha256(body.encode()).hexdigest()
    return doc


def _saved(learner, tmp_path: Path, name: str = "learner.json") -> Path:
    path = tmp_path / name
    save(learner, path, urdf=URDF, ee_link=EE)
    return path


def _panda_text() -> str:
    return (pybullet_data_path() / URDF).read_text()


# ---------------------------------------------------------------- canonical checksum


def test_reordered_objects_fail_the_checksum_and_sorted_keys_are_harmless(learner, xi, tmp_path):
    path = _saved(learner, tmp_path)
    doc = json.loads(path.read_text())
    want = learner.feature_set.phi(xi)

    # The attack of the issue: re-saved with sorted keys. Key order means
    # nothing now, so the file loads and the learned feature is unchanged.
    (tmp_path / "sorted.json").write_text(json.dumps(doc, sort_keys=True))
    back = load(tmp_path / "sorted.json")
    assert list(back.feature_set.objects) == ["laptop", "vase"]
    np.testing.assert_array_equal(back.feature_set.phi(xi), want)

    # Reordering the objects themselves changes the feature: refused.
    doc["payload"]["objects"].reverse()
    (tmp_path / "reversed.json").write_text(json.dumps(doc))
    with pytest.raises(ParameterError, match="checksum"):
        load(tmp_path / "reversed.json")


def _v1_file(learner, path: Path, objects: dict) -> None:
    """A file as version 1 wrote it: objects as a JSON object, sort_keys hash."""
    fs = learner.feature_set
    payload = {
        "robot": {"urdf": URDF, "ee_link": EE},
        "features": [f.to_dict() for f in fs.features],
        "objects": objects,
        "theta": [float(t) for t in learner.theta],
        "deformation": {"n_waypoints": 20, "mu": 0.05, "window": 5},
        "alpha": 0.5,
        "effort": 1.0,
        "k": None,
        "smoothness": 1.0,
        "theta_max": None,
        "feature_tolerance": 1e-3,
        "relevance": {
            "relevant": list(learner.relevance.relevant),
            "irrelevant": list(learner.relevance.irrelevant),
            "prior_relevant": learner.relevance.prior_relevant,
        },
    }
    body = json.dumps(payload, sort_keys=True)
    doc = {
        "format": "corrigible-learner",
        "version": 1,
        "sha256": hashlib.sha256(body.encode()).hexdigest(),
        "payload": payload,
    }
    path.write_text(json.dumps(doc, indent=1))


def test_version_1_files_load_unless_the_object_order_matters(learner, xi, tmp_path):
    objects = {n: list(map(float, p)) for n, p in learner.feature_set.objects.items()}
    _v1_file(learner, tmp_path / "v1.json", objects)
    with pytest.raises(ParameterError, match="version 1.*learned_1"):
        load(tmp_path / "v1.json")

    # Without the learned feature the order cannot matter: it loads.
    plain = Learner(
        corrigible.FeatureSet(learner.feature_set.robot, learner.feature_set.features[:1], objects),
        [0.7],
        learner.deformation,
    )
    _v1_file(plain, tmp_path / "v1_plain.json", dict(reversed(list(objects.items()))))
    back = load(tmp_path / "v1_plain.json")
    assert list(back.feature_set.objects) == ["vase", "laptop"]  # as the file lists them
    np.testing.assert_array_equal(back.feature_set.phi(xi), plain.feature_set.phi(xi))


# ---------------------------------------------------------------- the URDF


def _write_robot(folder: Path, lift: float = 0.0, rename: bool = False) -> Path:
    """A copy of the Panda in `folder`; `lift` raises its base joint."""
    folder.mkdir(parents=True, exist_ok=True)
    text = _panda_text()
    if lift:
        text = text.replace('xyz="0 0 0.333"', f'xyz="0 0 {0.333 + lift}"', 1)
    if rename:
        text = text.replace('"panda_joint7"', '"other_joint7"')
    path = folder / "robot.urdf"
    path.write_text(text)
    return path


def test_a_relative_urdf_resolves_against_the_learner_files_folder(
    robot, learner, tmp_path, monkeypatch
):
    home, elsewhere = tmp_path / "home", tmp_path / "elsewhere"
    _write_robot(home)
    _write_robot(elsewhere, lift=0.02)  # a different robot under the same name
    monkeypatch.chdir(home)
    save(learner, "learner.json", urdf="robot.urdf", ee_link=EE)
    q = XI_SEED
    want = robot.fk(q)

    monkeypatch.chdir(elsewhere)
    back = load(home / "learner.json")
    np.testing.assert_allclose(back.feature_set.robot.fk(q), want, atol=1e-12)

    # The folder moves as a whole: the file finds its own URDF there.
    moved = shutil.copytree(home, tmp_path / "moved")
    shutil.rmtree(home)
    np.testing.assert_allclose(load(moved / "learner.json").feature_set.robot.fk(q), want)


def test_pybullet_data_urdfs_stay_relative_and_load_from_anywhere(learner, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _saved(learner, tmp_path)
    assert json.loads(path.read_text())["payload"]["robot"]["urdf"] == URDF
    monkeypatch.chdir("/")
    assert load(path).feature_set.robot.dof == 7


def test_save_checks_the_urdf_is_the_learners_robot(learner, tmp_path):
    path = _saved(learner, tmp_path)
    before = path.read_bytes()
    other = _write_robot(tmp_path / "renamed", rename=True)
    lifted = _write_robot(tmp_path / "lifted", lift=0.05)
    for urdf, ee, problem in (
        (other, EE, "not the learner's robot"),
        (lifted, EE, "not the learner's robot"),
        (tmp_path / "missing.urdf", EE, "not found"),
        (URDF, "panda_link3", "not the learner's robot"),
    ):
        with pytest.raises(ParameterError, match=problem):
            save(learner, path, urdf=str(urdf), ee_link=ee)
        assert path.read_bytes() == before


def test_load_refuses_a_urdf_that_changed_since_saving(learner, tmp_path):
    urdf = _write_robot(tmp_path)
    path = tmp_path / "learner.json"
    save(learner, path, urdf=str(urdf), ee_link=EE)
    _write_robot(tmp_path, rename=True)
    with pytest.raises(ParameterError, match="no longer matches"):
        load(path)
    urdf.unlink()
    with pytest.raises(UrdfError, match="not found"):
        load(path)


# ---------------------------------------------------------------- values


BAD_SETTINGS = [
    ("theta", np.array([-0.1, 0.4]), "theta"),
    ("theta", np.array([np.nan, 0.4]), "theta"),
    ("alpha", 0.0, "alpha"),
    ("alpha", float("nan"), "alpha"),
    ("alpha", [0.5], "alpha"),
    ("alpha", [0.5, -1.0], "alpha"),
    ("k", 0.0, "k"),
    ("k", float("inf"), "k"),
    ("feature_tolerance", -1e-3, "feature_tolerance"),
    ("feature_tolerance", float("inf"), "feature_tolerance"),
    ("effort", 0.0, "effort"),
    ("smoothness", float("nan"), "smoothness"),
    ("theta_max", 0.0, "theta_max"),
    ("theta_max", float("nan"), "theta_max"),
]


@pytest.mark.parametrize("field,value,problem", BAD_SETTINGS)
def test_save_refuses_what_load_would_and_keeps_the_good_file(
    learner, tmp_path, field, value, problem
):
    path = _saved(learner, tmp_path)
    before = path.read_bytes()
    bad = copy.copy(learner)
    setattr(bad, field, value)
    with pytest.raises(ParameterError, match=problem):
        save(bad, path, urdf=URDF, ee_link=EE)
    assert path.read_bytes() == before
    load(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["learner.json"]


def _edit(payload: dict, change) -> None:
    change(payload)


BAD_PAYLOADS = {
    "negative theta": (lambda p: p["theta"].__setitem__(0, -1.0), "theta"),
    "theta as text": (lambda p: p.__setitem__("theta", "1, 2"), "theta"),
    "zero alpha": (lambda p: p.__setitem__("alpha", 0), "alpha"),
    "alpha as a bool": (lambda p: p.__setitem__("alpha", True), "alpha"),
    "negative k": (lambda p: p.__setitem__("k", -1), "k"),
    "negative feature_tolerance": (
        lambda p: p.__setitem__("feature_tolerance", -1),
        "feature_tolerance",
    ),
    "negative theta_max": (lambda p: p.__setitem__("theta_max", -1), "theta_max"),
    "zero effort": (lambda p: p.__setitem__("effort", 0), "effort"),
    "huge integer effort": (lambda p: p.__setitem__("effort", 10**400), "effort"),
    "zero smoothness": (lambda p: p.__setitem__("smoothness", 0), "smoothness"),
    "window of the whole trajectory": (
        lambda p: p["deformation"].__setitem__("window", 20),
        "window",
    ),
    "waypoints as a float": (
        lambda p: p["deformation"].__setitem__("n_waypoints", 20.0),
        "n_waypoints",
    ),
    "a feature that is not an object": (lambda p: p["features"].__setitem__(0, 7), "feature"),
    "a feature of unknown kind": (
        lambda p: p["features"][0].__setitem__("kind", "telepathy"),
        "unknown kind",
    ),
    "sigma as text": (lambda p: p["features"][0].__setitem__("sigma", "0.1"), "sigma"),
    "planar as text": (lambda p: p["features"][0].__setitem__("planar", "yes"), "planar"),
    "negative sigma": (lambda p: p["features"][0].__setitem__("sigma", -0.1), "sigma"),
    "learned layer of the wrong width": (
        lambda p: p["features"][1]["layers"][0].__setitem__(0, [[1.0, 2.0]] * 8),
        "learned_1",
    ),
    "an object twice": (lambda p: p["objects"].append(list(p["objects"][0])), "twice"),
    "an object of two coordinates": (
        lambda p: p["objects"][0].__setitem__(1, [0.1, 0.2]),
        "objects",
    ),
    "objects as a JSON object": (lambda p: p.__setitem__("objects", {"laptop": [0, 0, 0]}), "list"),
    "prior above one": (lambda p: p["relevance"].__setitem__("prior_relevant", 2.0), "prior"),
    "other joint names": (
        lambda p: p["robot"].__setitem__("joint_names", ["a"]),
        "no longer matches",
    ),
    "no robot": (lambda p: p.pop("robot"), "robot"),
}


@pytest.mark.parametrize("case", sorted(BAD_PAYLOADS))
def test_load_refuses_out_of_range_values_with_a_valid_checksum(learner, tmp_path, case):
    change, problem = BAD_PAYLOADS[case]
    doc = json.loads(_saved(learner, tmp_path).read_text())
    change(doc["payload"])
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(_resign(doc)))
    with pytest.raises(ParameterError, match=problem):
        load(path)


def _run_isolated(code: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter: a crash or a hang there fails the test
    instead of taking the test runner down."""
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _load_isolated(path, timeout: float = 60) -> subprocess.CompletedProcess:
    """persist.load(path) in a fresh interpreter; prints "refused: <message>"
    for a ParameterError."""
    return _run_isolated(
        f"""
        from corrigible.persist import load
        from corrigible.errors import ParameterError
        try:
            load({str(path)!r})
        except ParameterError as e:
            print("refused:", e)
        """,
        timeout=timeout,
    )


def test_a_huge_deformation_in_a_file_is_refused_before_it_is_built(learner, tmp_path):
    # Sizes whose product wraps past 2**64 overflowed a buffer in the core.
    doc = json.loads(_saved(learner, tmp_path).read_text())
    doc["payload"]["deformation"].update(n_waypoints=2**63 - 2, window=2**63 - 4)
    path = tmp_path / "huge.json"
    path.write_text(json.dumps(_resign(doc)))
    r = _load_isolated(path)
    assert r.returncode == 0, r.stderr
    assert "refused:" in r.stdout and "n_waypoints" in r.stdout


# ---------------------------------------------------------------- only the library's errors


def test_load_raises_only_parameter_errors_for_broken_files(learner, tmp_path):
    good = json.loads(_saved(learner, tmp_path).read_text())
    deep = copy.deepcopy(good)
    deep["payload"]["features"] = "[" * 10
    cases = {
        "latin1.json": b'{"format": "corrigible-learner", "name": "\xff"}',
        "deep.json": b"[" * 100_000,
        "deep_object.json": b'{"a":' * 50_000,
        "nan.json": json.dumps(good).replace('"effort": 1.0', '"effort": NaN').encode(),
        "bool_version.json": json.dumps({**good, "version": True}).encode(),
        "payload_list.json": json.dumps(_resign({**good, "payload": []})).encode(),
        "empty.json": b"",
        "features_text.json": json.dumps(_resign(deep)).encode(),
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ParameterError):
            load(tmp_path / name)
    with pytest.raises(ParameterError, match="not a regular file"):
        load(tmp_path)


def test_a_file_too_large_is_refused_unread(tmp_path):
    from corrigible.persist import MAX_FILE_BYTES

    path = tmp_path / "large.json"
    with open(path, "wb") as f:
        f.truncate(MAX_FILE_BYTES + 1)  # sparse: costs nothing
    with pytest.raises(ParameterError, match="bytes"):
        load(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_load_does_not_block_on_a_fifo(tmp_path):
    fifo = tmp_path / "learner.json"
    os.mkfifo(fifo)
    r = _load_isolated(fifo, timeout=30)
    assert "refused:" in r.stdout and "not a regular file" in r.stdout, r.stderr


try:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
except ImportError:  # pragma: no cover - hypothesis is a test extra
    given = None

if given is not None:
    JSON = st.recursive(
        st.none()
        | st.booleans()
        | st.integers(min_value=-(2**70), max_value=2**70)
        | st.floats(allow_nan=False, allow_infinity=False)
        | st.text(max_size=8),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner),
        max_leaves=12,
    )

    def _paths(value, prefix=()):
        """Every (path, container) place in a JSON value a fuzzer may overwrite."""
        yield prefix
        if isinstance(value, dict):
            for k, v in value.items():
                yield from _paths(v, (*prefix, k))
        elif isinstance(value, list):
            for i, v in enumerate(value[:3]):
                yield from _paths(v, (*prefix, i))

    @settings(
        max_examples=60,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture],
    )
    @given(data=st.data())
    def test_fuzzed_payloads_load_or_raise_only_library_errors(learner, tmp_path, data):
        doc = json.loads(_saved(learner, tmp_path).read_text())
        payload = doc["payload"]
        places = [p for p in _paths(payload) if p]
        where = data.draw(st.sampled_from(places))
        target = payload
        for key in where[:-1]:
            target = target[key]
        target[where[-1]] = data.draw(JSON)
        path = tmp_path / "fuzzed.json"
        path.write_text(json.dumps(_resign(doc)))
        try:
            load(path)
        except (ParameterError, UrdfError):
            pass

    @settings(max_examples=60, deadline=None)
    @given(raw=st.binary(max_size=200))
    def test_fuzzed_bytes_raise_only_parameter_errors(raw, tmp_path_factory):
        path = tmp_path_factory.mktemp("bytes") / "raw.json"
        path.write_bytes(raw)
        with pytest.raises(ParameterError):
            load(path)


# ---------------------------------------------------------------- atomic writes


def test_a_symlink_planted_at_the_old_temporary_name_is_not_followed(learner, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "learner.json.tmp").symlink_to(victim)
    path = _saved(learner, tmp_path)
    assert victim.read_text() == "precious"
    load(path)
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind


def test_only_regular_files_are_replaced(learner, tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    (tmp_path / "to_folder").symlink_to(folder)
    (tmp_path / "dangling").symlink_to(tmp_path / "nothing")
    targets = [folder, tmp_path / "to_folder", tmp_path / "dangling"]
    if os.path.exists("/dev/full"):
        targets.append(Path("/dev/full"))
    for target in targets:
        with pytest.raises(ParameterError, match="refusing to replace|not a regular file"):
            save(learner, target, urdf=URDF, ee_link=EE)
    assert folder.is_dir() and not list(folder.iterdir())
    if os.path.exists("/dev/full"):
        assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    with pytest.raises(ParameterError, match="does not exist"):
        save(learner, tmp_path / "missing" / "learner.json", urdf=URDF, ee_link=EE)


def test_a_symlink_to_a_file_is_replaced_not_written_through(learner, tmp_path):
    target = tmp_path / "target.json"
    target.write_text("keep")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    save(learner, link, urdf=URDF, ee_link=EE)
    assert not link.is_symlink() and target.read_text() == "keep"
    load(link)


def test_a_failed_write_keeps_the_previous_file(learner, tmp_path, monkeypatch):
    path = _saved(learner, tmp_path)
    before = path.read_bytes()

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    changed = copy.copy(learner)
    changed.theta = np.array([0.1, 0.2])
    with pytest.raises(ParameterError, match="No space left"):
        save(changed, path, urdf=URDF, ee_link=EE)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["learner.json"]


def test_permissions_of_an_existing_file_are_kept(learner, tmp_path):
    path = _saved(learner, tmp_path)
    os.chmod(path, 0o600)
    save(learner, path, urdf=URDF, ee_link=EE)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600


def test_concurrent_saves_to_one_path_all_succeed(tmp_path):
    path = tmp_path / "learner.json"
    code = f"""
        import corrigible
        from corrigible import features as F
        from corrigible.loop import Learner
        from corrigible.persist import save
        robot = corrigible.Robot.from_urdf({URDF!r}, {EE!r})
        fs = corrigible.FeatureSet(robot, [F.Proximity("p", "o", 0.1)], {{"o": [0.5, 0, 0.2]}})
        learner = Learner(fs, [1.0], corrigible.Deformation(20, 0.05, window=5))
        failed = 0
        for i in range(40):
            learner.theta[0] = i
            try:
                save(learner, {str(path)!r}, urdf={URDF!r}, ee_link={EE!r})
            except Exception as e:
                failed += 1
                print(type(e).__name__, e)
        print("failed", failed)
    """
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE, text=True
        )
        for _ in range(4)
    ]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert all(o.strip().endswith("failed 0") for o in outs), outs
    assert load(path).theta[0] == 39.0
    assert [p.name for p in tmp_path.iterdir()] == ["learner.json"]


# ---------------------------------------------------------------- calibration files


def _calibration() -> Calibration:
    return Calibration((2.0, 0.0, 1.0), (1.0, 0.0, 0.5), 0.5, {"relevant": 0, "irrelevant": 0})


def test_calibration_save_is_atomic_and_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "calibration.json"
    _calibration().save(path)
    before = path.read_bytes()

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(ParameterError, match="No space left"):
        _calibration().save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert Calibration.load(path).prior_relevant == 0.5
    assert [p.name for p in tmp_path.iterdir()] == ["calibration.json"]


def test_calibration_save_refuses_non_regular_files_and_bad_values(tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    for target in [folder] + ([Path("/dev/full")] if os.path.exists("/dev/full") else []):
        with pytest.raises(ParameterError, match="refusing to replace"):
            _calibration().save(target)
    with pytest.raises(ParameterError, match="does not exist"):
        _calibration().save(tmp_path / "missing" / "calibration.json")
    bad = _calibration()
    bad.prior_relevant = float("nan")
    with pytest.raises(ParameterError):
        bad.save(tmp_path / "nan.json")
    assert not (tmp_path / "nan.json").exists()


def test_calibration_load_refuses_deep_and_non_utf8_files(tmp_path):
    (tmp_path / "deep.json").write_text("[" * 100_000)
    with pytest.raises(ParameterError, match="nested too deeply"):
        Calibration.load(tmp_path / "deep.json")
    (tmp_path / "latin1.json").write_bytes(b'{"format": "\xff"}')
    with pytest.raises(ParameterError, match="UTF-8"):
        Calibration.load(tmp_path / "latin1.json")
    with pytest.raises(ParameterError, match="not a regular file"):
        Calibration.load(tmp_path)
