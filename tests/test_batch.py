"""The batch entry points (batch_optimal_correction, batch_detect, batch_diagnose):
each item equals the one-by-one function's result, on one thread or two; bad
shapes and bad items are reported by name and index; the GIL is released."""

from __future__ import annotations

import threading
import time

import corrigible
import numpy as np
import pytest
from corrigible.errors import ParameterError, ShapeError
from corrigible.loop import Learner

N = 20
DOF = 7


@pytest.fixture
def deformation(xi) -> corrigible.Deformation:
    return corrigible.Deformation(len(xi), 0.05, window=5)


@pytest.fixture
def batch(xi, deformation):
    """N random pushes (about 5 Nm per joint) at random usable indices, each on its
    own copy of xi with its interior waypoints jittered by up to 0.02 rad."""
    rng = np.random.default_rng(0)
    xis = np.repeat(xi[None], N, axis=0)
    xis[:, 1:-1] += rng.uniform(-0.02, 0.02, size=(N, len(xi) - 2, DOF))
    u_h = rng.normal(scale=5.0, size=(N, DOF))
    indices = rng.integers(1, deformation.last_index + 1, size=N)
    deltas = rng.uniform(-0.05, 0.05, size=(N, 3))
    return xis, u_h, indices, deltas


def targets_of(feature_set, deformation, xis, u_h, indices):
    return np.array(
        [feature_set.phi(deformation.apply(x, u, int(i))) for x, u, i in zip(xis, u_h, indices)]
    )


def assert_same_correction(a: corrigible.Correction, b: corrigible.Correction) -> None:
    assert a.status == b.status
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-12)
    assert a.residual == pytest.approx(b.residual, rel=1e-12, abs=1e-15)


# ---------------------------------------------------------------- equal to one by one


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("features", [None, ["vase"]])
def test_batch_optimal_correction_equals_one_by_one(
    feature_set, deformation, batch, threads, features
):
    xis, u_h, indices, _ = batch
    targets = targets_of(feature_set, deformation, xis, u_h, indices)
    if features is not None:
        targets = targets[:, [feature_set.names.index(n) for n in features]]
    got = corrigible.batch_optimal_correction(
        feature_set, xis, targets, deformation, indices, features, threads=threads
    )
    assert len(got) == N
    for x, t, i, c in zip(xis, targets, indices, got):
        one = corrigible.optimal_correction(feature_set, x, t, deformation, int(i), features)
        assert_same_correction(c, one)
    assert sum(c.converged for c in got) >= N // 2


def test_batch_detect_is_what_the_learner_detects(feature_set, deformation, batch):
    # One detection rule (corrigible.explain_push) for Learner.detect and batch_detect.
    xis, u_h, indices, _ = batch
    learner = Learner(feature_set, np.ones(len(feature_set)), deformation, effort=0.5, k=3.0)
    betas, norms, statuses = corrigible.batch_detect(
        feature_set, xis, u_h, indices, deformation, lam=0.5, k=3.0
    )
    for n in range(N):
        d = learner.detect(xis[n], u_h[n], int(indices[n]))
        assert statuses[n] == d.u_star.status
        assert norms[n] == d.u_star.norm
        assert betas[n] == (d.beta if d.u_star.converged else 0.0)


@pytest.mark.parametrize("threads", [1, 2])
def test_batch_detect_equals_one_by_one(feature_set, deformation, batch, threads):
    xis, u_h, indices, _ = batch
    betas, norms, statuses = corrigible.batch_detect(
        feature_set, xis, u_h, indices, deformation, lam=0.5, k=3.0, threads=threads
    )
    assert betas.shape == norms.shape == (N,)
    assert len(statuses) == N
    targets = targets_of(feature_set, deformation, xis, u_h, indices)
    plain = 0
    for n in range(N):
        one, _, phi_r, phi_h = corrigible.explain_push(
            feature_set, xis[n], u_h[n], deformation, int(indices[n])
        )
        assert np.array_equal(phi_r, feature_set.phi(xis[n]))
        xi_h = deformation.apply(xis[n], u_h[n], int(indices[n]))
        assert np.array_equal(phi_h, feature_set.phi(xi_h))
        # Without explain_push's feature filter and retry from u_H, as before.
        raw = corrigible.optimal_correction(
            feature_set, xis[n], targets[n], deformation, int(indices[n])
        )
        plain += raw.converged
        assert statuses[n] == one.status
        assert norms[n] == pytest.approx(one.norm, rel=1e-12, abs=1e-12)
        if one.converged:
            beta, _ = corrigible.confidence_detail(u_h[n], one.u, 0.5, 3.0)
            assert betas[n] == pytest.approx(beta, rel=1e-12)
        else:
            assert betas[n] == 0.0
    assert statuses.count("converged") >= max(plain, N // 2)


@pytest.mark.parametrize("threads", [1, 2])
def test_batch_diagnose_equals_one_by_one(feature_set, deformation, batch, threads):
    xis, u_h, indices, deltas = batch
    got = corrigible.batch_diagnose(
        feature_set, xis, u_h, indices, deltas, deformation, lam=2.0, threads=threads
    )
    assert len(got) == N
    for x, u, i, d, g in zip(xis, u_h, indices, deltas, got):
        one = corrigible.diagnose(feature_set, x, u, deformation, int(i), d, lam=2.0)
        np.testing.assert_array_equal(g.delta, one.delta)
        np.testing.assert_array_equal(g.xi_h_shifted, one.xi_h_shifted)
        assert g.unreachable_r == one.unreachable_r and g.unreachable_h == one.unreachable_h
        for a, b in zip(g.features, one.features):
            assert a.name == b.name
            assert a.beta_kind == b.beta_kind
            assert a.beta == pytest.approx(b.beta, rel=1e-12)
            assert_same_correction(a.u_star, b.u_star)


def test_an_empty_batch_is_empty(feature_set, deformation, xi):
    none = np.empty((0, len(xi), DOF))
    got = corrigible.batch_optimal_correction(
        feature_set, none, np.empty((0, 2)), deformation, np.empty(0)
    )
    assert got == []
    betas, norms, statuses = corrigible.batch_detect(
        feature_set, none, np.empty((0, DOF)), [], deformation
    )
    assert betas.shape == norms.shape == (0,) and statuses == []


# ---------------------------------------------------------------- errors


def test_bad_shapes_name_the_argument(feature_set, deformation, batch):
    xis, u_h, indices, deltas = batch
    targets = targets_of(feature_set, deformation, xis, u_h, indices)
    oc, det, diag = (
        corrigible.batch_optimal_correction,
        corrigible.batch_detect,
        corrigible.batch_diagnose,
    )
    cases = [
        ("xi_bases", lambda: oc(feature_set, xis[0], targets, deformation, indices)),
        ("xi_bases", lambda: oc(feature_set, xis[..., :6], targets, deformation, indices)),
        ("targets", lambda: oc(feature_set, xis, targets[:-1], deformation, indices)),
        ("targets", lambda: oc(feature_set, xis, targets, deformation, indices, ["vase"])),
        ("indices", lambda: oc(feature_set, xis, targets, deformation, indices[:-1])),
        ("indices", lambda: oc(feature_set, xis, targets, deformation, indices[:, None])),
        ("xi_r", lambda: det(feature_set, xis[:, :1], u_h, indices, deformation)),
        ("u_h", lambda: det(feature_set, xis, u_h[:, :6], indices, deformation)),
        ("u_h", lambda: diag(feature_set, xis, u_h[:-1], indices, deltas, deformation)),
        ("deltas", lambda: diag(feature_set, xis, u_h, indices, deltas[:, :2], deformation)),
        ("deltas", lambda: diag(feature_set, xis, u_h, indices, deltas[0], deformation)),
    ]
    for arg, call in cases:
        with pytest.raises(ShapeError, match=arg):
            call()


def test_an_item_error_names_its_index(feature_set, deformation, batch):
    xis, u_h, indices, deltas = batch
    targets = targets_of(feature_set, deformation, xis, u_h, indices)
    bad = indices.copy()
    bad[[3, 7]] = deformation.last_index + 1  # the window would reach the goal
    with pytest.raises(ParameterError, match=r"^batch item 3: index: "):
        corrigible.batch_optimal_correction(feature_set, xis, targets, deformation, bad)
    with pytest.raises(ParameterError, match=r"^batch item 3: index: "):
        corrigible.batch_diagnose(feature_set, xis, u_h, bad, deltas, deformation)
    zero = u_h.copy()
    zero[5] = 0.0  # no push to explain
    with pytest.raises(ParameterError, match=r"^batch item 5: u_h: .*zero vector"):
        corrigible.batch_detect(feature_set, xis, zero, indices, deformation)
    far = xis.copy()
    far[2, 4, 0] = 1e7
    with pytest.raises(ParameterError, match=r"^batch item 2: xi: "):
        corrigible.batch_detect(feature_set, far, u_h, indices, deformation)


def test_bad_indices_and_threads_are_parameter_errors(feature_set, deformation, batch):
    xis, u_h, indices, _ = batch
    negative = np.where(np.arange(N) == 4, -1, indices)
    with pytest.raises(ParameterError, match="indices: item 4 is -1"):
        corrigible.batch_detect(feature_set, xis, u_h, negative, deformation)
    with pytest.raises(ParameterError, match="indices: item 0 is .*not a non-negative integer"):
        corrigible.batch_detect(feature_set, xis, u_h, indices + 0.5, deformation)
    with pytest.raises(ParameterError, match="threads"):
        corrigible.batch_detect(feature_set, xis, u_h, indices, deformation, threads=0)
    with pytest.raises(ParameterError, match="lambda"):
        corrigible.batch_detect(feature_set, xis, u_h, indices, deformation, lam=-1.0)


# ---------------------------------------------------------------- the GIL


def test_the_gil_is_released_during_a_batch(feature_set, deformation, xi):
    """A batch runs in a worker thread while this thread counts and stamps the
    time every 1000 counts. With the GIL held for the batch, no stamp could fall
    in its middle half (only a switch interval, 5 ms, at either end)."""
    n = 3000
    xis = np.repeat(xi[None], n, axis=0)
    rng = np.random.default_rng(1)
    u_h = rng.normal(scale=5.0, size=(n, DOF))
    indices = np.full(n, 6)
    window: list[float] = []

    def work():
        window.append(time.perf_counter())
        corrigible.batch_detect(feature_set, xis, u_h, indices, deformation, threads=1)
        window.append(time.perf_counter())

    stamps = []
    count = 0
    worker = threading.Thread(target=work)
    worker.start()
    while worker.is_alive():
        count += 1
        if count % 1000 == 0:
            stamps.append(time.perf_counter())
    worker.join()
    start, end = window
    duration = end - start
    assert duration > 0.08, f"the batch took only {duration:.3f} s: too short to tell"
    inside = [s for s in stamps if start + duration / 4 < s < end - duration / 4]
    assert len(inside) > 10, f"{len(inside)} stamps in the middle of a {duration:.3f} s batch"
