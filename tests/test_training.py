"""Learned features (FERL): corrigible.train_feature and corrigible.raw_states.

The headline test learns the table-height feature the robot lacks from 10
traces of the simulated human and checks that it ranks held-out states like the
true feature (Spearman rho >= 0.9).
"""

from __future__ import annotations

import time

import corrigible
import numpy as np
import pytest
from corrigible import errors
from corrigible import features as F
from scipy.stats import spearmanr

# The IK seed of conftest: a Panda configuration with the gripper over the table.
SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
# The missing feature of the bundled "missing feature" scenario.
TABLE = F.Height("table", table_z=0.0, range=0.5)


def _human(panda, objects, seed: int) -> corrigible.SimulatedHuman:
    fs = corrigible.FeatureSet(panda, [TABLE], objects)
    return corrigible.SimulatedHuman(fs, [1.0], rng=np.random.default_rng(seed))


def _traces(human, panda, n: int):
    # candidates=4: trace starts drawn from a wide region, not all at the
    # single highest point, so the traces cover the states held out below.
    return human.feature_traces("table", n, 20, panda, SEED, step=0.1, candidates=4)


def _raw(panda, traces, objects):
    return [corrigible.raw_states(panda, t, objects) for t in traces]


def test_raw_states_layout(panda, objects):
    rng = np.random.default_rng(0)
    qs = SEED + 0.2 * rng.standard_normal((5, 7))
    s = corrigible.raw_states(panda, qs, objects)
    assert s.shape == (5, F.raw_state_dim(2))
    for q, row in zip(qs, s):
        p, rot = panda.ee_pose(q)
        np.testing.assert_allclose(row[:3], p, atol=1e-15)
        np.testing.assert_allclose(row[3:12], rot.reshape(-1), atol=1e-15)  # row-major
        np.testing.assert_array_equal(row[12:], [*objects["laptop"], *objects["vase"]])
    # Objects in dict order; none at all gives 12 columns.
    swapped = corrigible.raw_states(
        panda, qs, {"vase": objects["vase"], "laptop": objects["laptop"]}
    )
    np.testing.assert_array_equal(swapped[:, 12:15], s[:, 15:18])
    assert corrigible.raw_states(panda, qs).shape == (5, 12)
    assert corrigible.raw_states(panda, np.zeros((0, 7))).shape == (0, 12)

    with pytest.raises(errors.ShapeError):
        corrigible.raw_states(panda, qs[:, :6], objects)
    with pytest.raises(errors.ShapeError):
        corrigible.raw_states(panda, qs[0], objects)
    with pytest.raises(errors.NonFiniteError):
        corrigible.raw_states(panda, np.full((2, 7), np.nan), objects)
    with pytest.raises(errors.ShapeError):
        corrigible.raw_states(panda, qs, {"laptop": [0.0, 1.0]})
    with pytest.raises(errors.ParameterError):
        corrigible.raw_states(panda, qs, {"laptop": [0.0, 5e3, 0.0]})


def test_learns_the_missing_height_feature(panda, objects):
    human = _human(panda, objects, seed=0)
    traces = _traces(human, panda, 10)
    truth_fs = human.feature_set
    # Traces run from high to low true value.
    for t in traces:
        assert np.all(np.diff(truth_fs.waypoint_values(t)[:, 0]) < 0)
    # Their starts are not equally high (nor their ends equally low), so the
    # FERL pairs equating starts and ends would teach something false here.
    starts = [truth_fs.waypoint_values(t)[0, 0] for t in traces]
    assert np.ptp(starts) > 0.1

    raw = _raw(panda, traces, objects)
    t0 = time.perf_counter()
    learned, report = corrigible.train_feature("learned_table", raw, equal_ends=False)
    seconds = time.perf_counter() - t0
    print(f"\ntrain_feature: 10 traces, {report['pairs']} pairs, 100 epochs in {seconds:.2f} s")
    assert learned.name == "learned_table" and learned.kind == "learned"
    assert report["epochs"] == 100 and report["losses"].shape == (100,)
    assert report["pairs"] == sum(len(t) * (len(t) - 1) // 2 for t in traces)
    assert seconds < 30.0  # ~1 s in a release build

    learned_fs = corrigible.FeatureSet(panda, [learned], objects)
    # Held out: 10 fresh traces of the same human, and random configurations
    # of the region the human acts in.
    held = np.concatenate(_traces(human, panda, 10))
    lim = panda.joint_limits()
    rand = SEED + 0.5 * np.random.default_rng(7).standard_normal((300, 7))
    rand = np.clip(rand, lim[:, 0], lim[:, 1])
    for name, qs in (("held-out traces", held), ("random states", rand)):
        rho = spearmanr(learned_fs.waypoint_values(qs)[:, 0], truth_fs.waypoint_values(qs)[:, 0])[0]
        print(f"Spearman rho on {name}: {rho:.3f}")
        assert rho >= 0.9, name

    # Normalised over the training states (so raw_states feeds the network
    # exactly what the FeatureSet does): FERL's softplus head gives the highest
    # 1 and every state a positive value; a linear head gives the lowest 0.
    values = learned_fs.waypoint_values(np.concatenate(traces))[:, 0]
    assert values.max() == pytest.approx(1.0, abs=1e-12)
    assert values.min() > 0.0 and learned.to_dict()["softplus"] is True
    linear, _ = corrigible.train_feature("linear_table", raw, equal_ends=False, head="linear")
    lin = corrigible.FeatureSet(panda, [linear], objects).waypoint_values(np.concatenate(traces))
    assert lin[:, 0].min() == pytest.approx(0.0, abs=1e-12)
    assert lin[:, 0].max() == pytest.approx(1.0, abs=1e-12)
    assert "softplus" not in linear.to_dict()  # written as before heads could be softplus
    with pytest.raises(errors.ParameterError, match="head"):
        corrigible.train_feature("f", raw, head="relu")
    # Phi of a 2-waypoint trajectory (q, q) is twice the waypoint value.
    q = traces[0][3]
    assert learned_fs.phi(np.stack([q, q]))[0] == pytest.approx(2 * values[3], abs=1e-14)


def test_progress_is_called_once_per_epoch(panda, objects):
    raw = _raw(panda, _traces(_human(panda, objects, seed=1), panda, 4), objects)
    seen = []
    _, report = corrigible.train_feature(
        "f", raw, epochs=30, progress=lambda epoch, loss: seen.append((epoch, loss))
    )
    assert [e for e, _ in seen] == list(range(1, 31))
    np.testing.assert_array_equal([loss for _, loss in seen], report["losses"])
    losses = np.array(report["losses"])
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])
    assert np.all(np.isfinite(losses)) and np.all(losses > 0)


def test_an_exception_in_progress_stops_training(panda, objects):
    raw = _raw(panda, _traces(_human(panda, objects, seed=1), panda, 3), objects)
    calls = []

    def stop(epoch, loss):
        calls.append(epoch)
        if epoch == 3:
            raise KeyError("enough")

    with pytest.raises(KeyError, match="enough"):
        corrigible.train_feature("f", raw, progress=stop)
    assert calls == [1, 2, 3]


def test_deterministic_for_a_seed(panda, objects):
    traces = _traces(_human(panda, objects, seed=2), panda, 3)
    raw = _raw(panda, traces, objects)
    qs = np.concatenate(traces)

    def run(seed):
        f, r = corrigible.train_feature("f", raw, epochs=5, hidden=(16,), seed=seed)
        return corrigible.FeatureSet(panda, [f], objects).waypoint_values(qs), r["losses"]

    (va, la), (vb, lb), (vc, lc) = run(0), run(0), run(1)
    np.testing.assert_array_equal(va, vb)
    np.testing.assert_array_equal(la, lb)
    assert not np.array_equal(la, lc) and not np.array_equal(va, vc)


def test_options_and_pairs(panda, objects):
    raw = _raw(panda, _traces(_human(panda, objects, seed=3), panda, 3), objects)
    lens = [len(r) for r in raw]
    within = sum(n * (n - 1) // 2 for n in lens)
    _, with_ends = corrigible.train_feature("f", raw, epochs=1)
    assert with_ends["pairs"] == within + 2 * 3  # starts and ends of 3 traces: 3 pairs each
    _, r = corrigible.train_feature(
        "f",
        raw,
        hidden=[8, 8, 8],
        epochs=2,
        learning_rate=3e-3,
        weight_decay=0.0,
        batch_size=7,
        seed=5,
        equal_ends=False,
    )
    assert r["pairs"] == within and r["epochs"] == 2 and len(r["losses"]) == 2
    # A learned feature for one object set does not fit a FeatureSet with another.
    f, _ = corrigible.train_feature("f", raw, epochs=1)
    with pytest.raises(errors.ShapeError):
        corrigible.FeatureSet(panda, [f], {"laptop": objects["laptop"]})


def test_errors(panda, objects):
    raw = _raw(panda, _traces(_human(panda, objects, seed=4), panda, 2), objects)
    train = corrigible.train_feature
    with pytest.raises(errors.ParameterError):
        train("f", [])
    with pytest.raises(errors.ParameterError):
        train("f", [raw[0][:1], raw[1][:1]])  # no trace with 2 states
    with pytest.raises(errors.ShapeError):
        train("f", [raw[0], raw[1][:, :-1]])
    with pytest.raises(errors.ShapeError):
        train("f", [raw[0][0]])
    bad = raw[0].copy()
    bad[1, 2] = np.inf
    with pytest.raises(errors.NonFiniteError):
        train("f", [bad])
    for kwargs in (
        {"hidden": (8, 0)},
        {"epochs": 0},
        {"batch_size": 0},
        {"learning_rate": 0.0},
        {"learning_rate": float("nan")},
        {"weight_decay": -1.0},
    ):
        with pytest.raises(errors.ParameterError):
            train("f", raw, **kwargs)
    with pytest.raises(TypeError):
        train("f", raw, progress=3)
    with pytest.raises(errors.ParameterError):
        train("f", [np.ones((4, 5))])  # a trace that never changes


def test_inputs_choose_what_the_network_reads(panda, objects):
    raw = _raw(panda, _traces(_human(panda, objects, seed=5), panda, 4), objects)
    f, _ = corrigible.train_feature("f", raw, epochs=5, inputs=["position"])
    fs = corrigible.FeatureSet(panda, [f], objects)
    moved = corrigible.FeatureSet(panda, [f], {n: np.add(p, 0.3) for n, p in objects.items()})
    q = np.stack([SEED, SEED])
    # The objects never moved in the traces and are not read: moving them changes nothing.
    assert fs.phi(q)[0] == moved.phi(q)[0]
    # Turning the last joint turns the gripper about its own axis (the EE position
    # stays to 1e-15, the rotation changes): not read, so the value stays too.
    turned = SEED.copy()
    turned[6] += 0.7
    assert np.linalg.norm(panda.fk(SEED) - panda.fk(turned)) < 1e-12
    assert np.abs(panda.ee_pose(SEED)[1] - panda.ee_pose(turned)[1]).max() > 0.1
    v = fs.waypoint_values(np.stack([SEED, turned]))[:, 0]
    assert v[0] == pytest.approx(v[1], abs=1e-12)
    # With the rotation read, the same turn changes the value.
    g, _ = corrigible.train_feature("g", raw, epochs=5)
    w = corrigible.FeatureSet(panda, [g], objects).waypoint_values(np.stack([SEED, turned]))[:, 0]
    assert abs(w[0] - w[1]) > 1e-6
    train = corrigible.train_feature
    with pytest.raises(errors.UnknownNameError, match="joints"):
        train("f", raw, inputs=["joints"])
    with pytest.raises(errors.ParameterError, match="inputs"):
        train("f", raw, inputs=[])
    with pytest.raises(errors.ParameterError, match="inputs"):
        train("f", raw, inputs=["objects"])  # constant in every trace: nothing left to read
