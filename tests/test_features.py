"""Features: values against closed forms computed from Robot.fk / ee_pose in numpy,
the learned feature against a numpy forward pass, and FeatureSet.jacobian against
central finite differences of FeatureSet.phi."""

from __future__ import annotations

import re

import corrigible
import numpy as np
import pytest
from corrigible import features as F
from corrigible.errors import NonFiniteError, ShapeError

DOF = 7


def numpy_mlp(x, layers, slope):
    """Raw output of the network: LeakyReLU hidden layers, linear last layer."""
    a = np.asarray(x, float)
    for w, b in layers[:-1]:
        z = w @ a + b
        a = np.where(z > 0.0, z, slope * z)
    w, b = layers[-1]
    return float((w @ a + b)[0])


def raw_state(robot, q, objects: dict):
    """[p_ee, R_ee row-major, object positions in dict order]."""
    p, r = robot.ee_pose(q)
    parts = [p, r.reshape(-1)]
    parts += [np.asarray(v, float) for v in objects.values()]
    return np.concatenate(parts)


def random_layers(rng, sizes, scale=1.0):
    return [
        (scale * rng.normal(size=(o, i)) / np.sqrt(i), 0.1 * rng.normal(size=o))
        for i, o in zip(sizes[:-1], sizes[1:])
    ]


def learned_phi(robot, xi, objects, layers, slope, lo, hi):
    total = 0.0
    for q in xi:
        raw = numpy_mlp(raw_state(robot, q, objects), layers, slope)
        total += min(max((raw - lo) / (hi - lo), 0.0), 1.0)
    return total


# ------------------------------------------------------------- closed forms


def test_feature_objects_report_name_and_kind():
    cases = [
        (F.Proximity("p", "o", 0.1), "proximity"),
        (F.Height("h"), "height"),
        (F.Upright("u"), "upright"),
        (F.Efficiency("e"), "efficiency"),
    ]
    for f, kind in cases:
        assert isinstance(f, corrigible.Feature)
        assert f.kind == kind
    assert cases[0][0].name == "p"


def test_feature_set_basics(feature_set, objects):
    assert feature_set.names == ["laptop", "vase"]
    assert len(feature_set) == 2
    got = feature_set.objects
    assert list(got) == list(objects)
    for k, v in objects.items():
        np.testing.assert_array_equal(got[k], v)
    assert feature_set.robot.dof == DOF


def test_proximity_matches_closed_form_from_fk(panda, xi, feature_set, objects):
    ee = np.array([panda.fk(q) for q in xi])
    expected = []
    for name in ("laptop", "vase"):
        d2 = np.sum((ee - np.array(objects[name])) ** 2, axis=1)
        expected.append(np.sum(np.exp(-d2 / (2 * 0.15**2))))
    np.testing.assert_allclose(feature_set.phi(xi), expected, rtol=1e-12)
    # The fixture objects sit next to the trajectory: each feature is well above zero.
    assert np.all(feature_set.phi(xi) > 1.0)


def test_values_are_each_configuration_alone(panda, xi, objects):
    """FeatureSet.values(qs): the closed-form proximity at each configuration
    (PyBullet-free FK truth as above), a per-waypoint feature as in
    waypoint_values, and efficiency (a motion) 0 at a single configuration,
    whatever order the configurations come in."""
    fs = corrigible.FeatureSet(
        panda,
        [F.Proximity("laptop", "laptop", 0.15), F.Height("h", 0.0, 0.5), F.Efficiency("e", 1.0)],
        objects,
    )
    qs = xi[::-1]
    v = fs.values(qs)
    assert v.shape == (len(qs), 3)
    ee = np.array([panda.fk(q) for q in qs])
    d2 = np.sum((ee - np.array(objects["laptop"])) ** 2, axis=1)
    np.testing.assert_allclose(v[:, 0], np.exp(-d2 / (2 * 0.15**2)), rtol=1e-12)
    np.testing.assert_allclose(v[:, 1], fs.waypoint_values(qs)[:, 1], rtol=1e-15)
    assert np.all(v[:, 2] == 0.0)
    assert fs.values(np.zeros((0, panda.dof))).shape == (0, 3)
    with pytest.raises(ShapeError, match="qs"):
        fs.values(np.zeros((2, panda.dof + 1)))
    with pytest.raises(NonFiniteError, match="qs"):
        fs.values(np.full((1, panda.dof), np.nan))


def test_gradients_at_each_configuration_match_finite_differences(panda, xi, objects):
    """FeatureSet.gradients(qs): the same values as FeatureSet.values, and each
    feature's gradient at each configuration against central differences of
    those values; efficiency (a segment feature) has neither."""
    fs = corrigible.FeatureSet(
        panda,
        [F.Proximity("laptop", "laptop", 0.15), F.Height("h", 0.0, 0.5), F.Efficiency("e", 1.0)],
        objects,
    )
    qs = xi[::4]
    values, grads = fs.gradients(qs)
    np.testing.assert_array_equal(values, fs.values(qs))
    assert grads.shape == (len(qs), 3, panda.dof)
    h = 1e-6
    for p, q in enumerate(qs):
        for j in range(panda.dof):
            up, down = q.copy(), q.copy()
            up[j] += h
            down[j] -= h
            fd = (fs.values(up[None])[0] - fs.values(down[None])[0]) / (2 * h)
            np.testing.assert_allclose(grads[p, :, j], fd, rtol=1e-6, atol=1e-8)
    assert np.all(grads[:, 2] == 0.0)
    assert [f.is_segment for f in fs.features] == [False, False, True]
    with pytest.raises(ShapeError, match="qs"):
        fs.gradients(np.zeros((2, panda.dof + 1)))
    with pytest.raises(NonFiniteError, match="qs"):
        fs.gradients(np.full((1, panda.dof), np.nan))


@pytest.mark.parametrize("sigma", [0.05, 0.15, 0.6])
def test_planar_proximity_ignores_height(panda, xi, objects, sigma):
    fs = corrigible.FeatureSet(
        panda,
        [
            F.Proximity("flat", "vase", sigma, planar=True),
            F.Proximity("full", "vase", sigma, planar=False),
        ],
        objects,
    )
    ee = np.array([panda.fk(q) for q in xi])
    o = np.array(objects["vase"])
    d2_xy = np.sum((ee[:, :2] - o[:2]) ** 2, axis=1)
    d2 = np.sum((ee - o) ** 2, axis=1)
    phi = fs.phi(xi)
    assert phi[0] == pytest.approx(np.sum(np.exp(-d2_xy / (2 * sigma**2))), rel=1e-12)
    assert phi[1] == pytest.approx(np.sum(np.exp(-d2 / (2 * sigma**2))), rel=1e-12)
    # Lifting the object straight up changes only the 3-D feature.
    fs.set_object("vase", o + [0.0, 0.0, 0.4])
    lifted = fs.phi(xi)
    assert lifted[0] == pytest.approx(phi[0], rel=1e-14)
    assert lifted[1] < phi[1]


def test_set_object_moves_the_feature(panda, xi, feature_set):
    new = np.array([0.6, 0.1, 0.3])
    feature_set.set_object("laptop", new)
    np.testing.assert_array_equal(feature_set.objects["laptop"], new)
    ee = np.array([panda.fk(q) for q in xi])
    expected = np.sum(np.exp(-np.sum((ee - new) ** 2, axis=1) / (2 * 0.15**2)))
    assert feature_set.phi(xi)[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("table_z, rng_", [(0.0, 1.0), (0.1, 0.5), (0.302, 0.01), (0.5, 1.0)])
def test_height_closed_form(panda, xi, table_z, rng_):
    fs = corrigible.FeatureSet(panda, [F.Height("h", table_z=table_z, range=rng_)])
    z = np.array([panda.fk(q)[2] for q in xi])
    expected = np.sum(1.0 / (1.0 + np.exp(-4.0 * ((z - table_z) / rng_ - 0.5))))
    assert fs.phi(xi)[0] == pytest.approx(expected, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize(
    "axis", [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.3, -0.2, 2.0), (0.0, 5.0, 0.0)]
)
def test_upright_closed_form_from_ee_pose(panda, xi, axis):
    fs = corrigible.FeatureSet(panda, [F.Upright("u", axis=axis)])
    a = np.asarray(axis) / np.linalg.norm(axis)
    expected = 0.0
    for q in xi:
        _, r = panda.ee_pose(q)
        expected += 0.5 * (1.0 - (r @ a)[2])
    assert fs.phi(xi)[0] == pytest.approx(expected, rel=1e-12)


def test_upright_is_one_per_waypoint_when_the_gripper_points_down(panda, xi):
    # The fixture trajectory keeps the gripper z axis pointing at the table at
    # its ends (IK with orientation diag(1, -1, -1)).
    # A trajectory needs two waypoints: repeat each end once.
    fs = corrigible.FeatureSet(panda, [F.Upright("u")])
    assert fs.phi(xi[[0, 0]])[0] == pytest.approx(2.0, abs=1e-6)
    assert fs.phi(xi[[-1, -1]])[0] == pytest.approx(2.0, abs=1e-6)


@pytest.mark.parametrize("scale", [0.01, 0.3, 1.0, 10.0])
def test_efficiency_closed_form_on_a_straight_line(panda, xi, scale):
    fs = corrigible.FeatureSet(panda, [F.Efficiency("e", scale=scale)])
    t = len(xi)
    step2 = np.sum((xi[-1] - xi[0]) ** 2) / (t - 1) ** 2
    expected = (t - 1) * (1.0 - np.exp(-step2 / scale))
    assert fs.phi(xi)[0] == pytest.approx(expected, rel=1e-10)


def test_efficiency_sums_over_consecutive_pairs(panda, xi):
    rng = np.random.default_rng(3)
    bent = xi + 0.05 * rng.normal(size=xi.shape)
    fs = corrigible.FeatureSet(panda, [F.Efficiency("e", scale=0.2)])
    sq = np.sum(np.diff(bent, axis=0) ** 2, axis=1)
    assert fs.phi(bent)[0] == pytest.approx(np.sum(1.0 - np.exp(-sq / 0.2)), rel=1e-12)
    # Standing still costs nothing.
    assert fs.phi(bent[[4, 4, 4]])[0] == 0.0


# ------------------------------------------------------------- learned feature


def test_raw_state_dim():
    assert F.raw_state_dim(2) == 3 + 9 + 6
    assert F.raw_state_dim(0) == 12
    assert F.raw_state_dim(4) == 12 + 12


@pytest.mark.parametrize("slope", [0.01, 0.2])
def test_learned_value_equals_numpy_forward_pass(panda, xi, objects, slope):
    rng = np.random.default_rng(4)
    n_in = F.raw_state_dim(len(objects))
    layers = random_layers(rng, [n_in, 8, 6, 1])
    raws = [numpy_mlp(raw_state(panda, q, objects), layers, slope) for q in xi]
    # A range that keeps every waypoint inside (0, 1): no clamping.
    lo, hi = min(raws) - 1.0, max(raws) + 1.0
    fs = corrigible.FeatureSet(
        panda, [F.Learned("net", layers, leaky_slope=slope, output_range=(lo, hi))], objects
    )
    expected = learned_phi(panda, xi, objects, layers, slope, lo, hi)
    assert fs.phi(xi)[0] == pytest.approx(expected, rel=1e-12)
    # Per waypoint too (a trajectory needs two waypoints: the same one twice).
    for q, raw in zip(xi[::5], raws[::5]):
        assert fs.phi(np.stack([q, q]))[0] == pytest.approx(2 * (raw - lo) / (hi - lo), rel=1e-12)


def test_learned_output_is_clamped_to_unit_interval(panda, xi, objects):
    rng = np.random.default_rng(5)
    n_in = F.raw_state_dim(len(objects))
    layers = random_layers(rng, [n_in, 10, 1], scale=3.0)
    raws = np.array([numpy_mlp(raw_state(panda, q, objects), layers, 0.01) for q in xi])
    # The median of the raw outputs as the midpoint of a narrow range: some
    # waypoints clamp to 0, some to 1.
    mid, half = float(np.median(raws)), 0.25 * float(np.ptp(raws))
    lo, hi = mid - half, mid + half
    fs = corrigible.FeatureSet(panda, [F.Learned("net", layers, output_range=(lo, hi))], objects)
    per = np.clip((raws - lo) / (hi - lo), 0.0, 1.0)
    assert np.any(per == 0.0) and np.any(per == 1.0)
    assert fs.phi(xi)[0] == pytest.approx(per.sum(), rel=1e-12)
    # Clamped waypoints have no gradient.
    jac = fs.jacobian(xi).reshape(len(xi), DOF)
    clamped = (raws - lo) / (hi - lo)
    clamped = (clamped < 0.0) | (clamped > 1.0)
    assert np.all(jac[clamped] == 0.0)
    assert np.all(np.linalg.norm(jac[~clamped], axis=1) > 0.0)


def test_learned_feature_reads_the_object_positions(panda, xi, objects):
    rng = np.random.default_rng(6)
    n_in = F.raw_state_dim(len(objects))
    layers = random_layers(rng, [n_in, 5, 1])
    fs = corrigible.FeatureSet(panda, [F.Learned("net", layers, output_range=(-50, 50))], objects)
    moved = dict(objects)
    moved["vase"] = [0.1, -0.4, 0.9]
    fs.set_object("vase", moved["vase"])
    expected = learned_phi(panda, xi, moved, layers, 0.01, -50, 50)
    assert fs.phi(xi)[0] == pytest.approx(expected, rel=1e-12)


def test_learned_default_range_is_zero_to_one(panda, objects):
    n_in = F.raw_state_dim(len(objects))
    # A constant network: raw = b.
    layers = [(np.zeros((1, n_in)), np.array([0.375]))]
    fs = corrigible.FeatureSet(panda, [F.Learned("c", layers)], objects)
    assert fs.phi(np.zeros((4, DOF)))[0] == pytest.approx(4 * 0.375, rel=1e-14)


# ------------------------------------------------------------- Jacobian


def all_kinds(panda, objects):
    rng = np.random.default_rng(7)
    n_in = F.raw_state_dim(len(objects))
    layers = random_layers(rng, [n_in, 8, 6, 1])
    return corrigible.FeatureSet(
        panda,
        [
            F.Proximity("laptop", "laptop", 0.15),
            F.Proximity("vase_xy", "vase", 0.2, planar=True),
            F.Height("height", table_z=0.0, range=1.0),
            F.Upright("upright", axis=(1.0, 0.3, 0.5)),
            F.Efficiency("efficiency", scale=0.5),
            F.Learned("net", layers, leaky_slope=0.05, output_range=(-20.0, 20.0)),
        ],
        objects,
    )


def finite_difference_jacobian(fs, xi, h=1e-6):
    flat = xi.reshape(-1).copy()
    cols = []
    for k in range(flat.size):
        plus, minus = flat.copy(), flat.copy()
        plus[k] += h
        minus[k] -= h
        cols.append((fs.phi(plus.reshape(xi.shape)) - fs.phi(minus.reshape(xi.shape))) / (2 * h))
    return np.array(cols).T


def test_jacobian_matches_central_finite_differences_for_every_kind(panda, xi, objects):
    fs = all_kinds(panda, objects)
    # Bend the line so efficiency has gradients at every waypoint, not only the ends.
    rng = np.random.default_rng(8)
    bent = xi + 0.03 * rng.normal(size=xi.shape)
    jac = fs.jacobian(bent)
    assert jac.shape == (len(fs), bent.size)
    fd = finite_difference_jacobian(fs, bent)
    # Make sure every row is exercised: no feature's gradient is negligible.
    assert np.all(np.linalg.norm(jac, axis=1) > 1e-2)
    np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-6)
    # Row-major flatten: column t*dof + j is joint j of waypoint t.
    t, j = 11, 4
    plus, minus = bent.copy(), bent.copy()
    plus[t, j] += 1e-6
    minus[t, j] -= 1e-6
    col = (fs.phi(plus) - fs.phi(minus)) / 2e-6
    np.testing.assert_allclose(jac[:, t * DOF + j], col, atol=1e-6)


def test_jacobian_of_the_fixture_set_on_the_straight_line(feature_set, xi):
    jac = feature_set.jacobian(xi)
    assert jac.shape == (2, xi.size)
    np.testing.assert_allclose(jac, finite_difference_jacobian(feature_set, xi), atol=1e-6)


def test_efficiency_gradient_vanishes_inside_a_straight_line(panda, xi):
    # On a uniform straight line the two segments of each interior waypoint pull
    # equally in opposite directions; only start and goal have a gradient.
    fs = corrigible.FeatureSet(panda, [F.Efficiency("e", scale=1.0)])
    jac = fs.jacobian(xi).reshape(len(xi), DOF)
    np.testing.assert_allclose(jac[1:-1], 0.0, atol=1e-12)
    assert np.linalg.norm(jac[0]) > 0 and np.linalg.norm(jac[-1]) > 0
    np.testing.assert_allclose(jac[0], -jac[-1], atol=1e-14)


def test_descriptions_round_trip_and_refuse_what_is_malformed_by_name():
    from corrigible._core import Feature, feature_kinds
    from corrigible.errors import ParameterError

    rng = np.random.default_rng(0)
    layers = [(rng.normal(size=(4, 15)), rng.normal(size=4)), (rng.normal(size=(1, 4)), [0.0])]
    every = [
        F.Proximity("p", "o", 0.1, True),
        F.Between("b", "o", "q", 0.2),
        F.Height("h", 0.1, 0.6),
        F.Upright("u", (1.0, 0.0, 0.0)),
        F.Efficiency("e", 0.5),
        F.Learned("l", layers, 0.02, (-1.0, 1.0)),
        F.Shifted("s", F.Proximity("p", "o", 0.1), [0.1, 0.0, 0.0]),
    ]
    assert {f.kind for f in every} == {k["name"] for k in feature_kinds()}
    for f in every:
        assert Feature.from_dict(f.to_dict()).to_dict() == f.to_dict()
    # numpy values are read as their plain values.
    d = {"name": "u", "kind": "upright", "axis": np.array([0.0, 0.0, 1.0])}
    assert Feature.from_dict(d).to_dict()["axis"] == [0.0, 0.0, 1.0]
    bad = {
        "feature 'p'.sigma: must be a number, got a value of type NoneType": {"sigma": None},
        "feature 'p'.sigma: must be a number, got an integer too large": {"sigma": 10**400},
        "feature 'p'.sigma: must be finite, got NaN": {"sigma": float("nan")},
        "feature 'p'.sigma: must be between 1e-6 and 1e6, got -1": {"sigma": -1},
        "feature 'p'.kind: unknown kind 'x'": {"kind": "x"},
    }
    for message, change in bad.items():
        with pytest.raises(ParameterError, match=re.escape(message)):
            Feature.from_dict({**every[0].to_dict(), **change})
    with pytest.raises(ParameterError, match=re.escape("features[2].object: is required")):
        Feature.from_dict({"name": "p", "kind": "proximity", "sigma": 0.1}, "features[2]")
