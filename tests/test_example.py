"""The end-to-end example (Algorithm 1's detect-and-update step) and its CLI."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import corrigible
import numpy as np
import pytest
from corrigible import example


@pytest.fixture(scope="module")
def results():
    return example.run()


def test_run_gives_two_converged_cases(results):
    assert len(results) == 2
    has, lacks = results
    assert "vase" in has.name and "low" in lacks.name
    for r in results:
        assert r.status == "converged"
        assert r.beta_kind == "finite"
        assert set(r.phi_r) == set(r.phi_h) == set(r.theta_after) == {"laptop", "vase"}
        assert r.theta_before == {"laptop": 1.0, "vase": 1.0}
        # u* never needs more effort than the human's push.
        assert 0.0 < r.u_star_norm <= r.u_h_norm + 1e-9


def test_a_push_about_a_known_feature_is_more_confident(results):
    has, lacks = results
    assert has.beta > lacks.beta
    assert has.gamma > lacks.gamma
    # Both pushes lower vase proximity, so both raise its weight; the relevant
    # push raises it more.
    for r in results:
        assert r.phi_h["vase"] < r.phi_r["vase"]
        assert r.theta_after["vase"] > 1.0
    assert has.theta_after["vase"] - 1.0 > lacks.theta_after["vase"] - 1.0
    # The relevant push is believed, the irrelevant one mostly discounted.
    assert has.gamma > 0.5 > lacks.gamma


def test_reported_numbers_are_consistent(results):
    model = corrigible.RelevanceModel()
    for r in results:
        gap = r.u_h_norm**2 - r.u_star_norm**2
        assert r.beta == pytest.approx(7 / (2 * example.LAMBDA * gap), rel=1e-9)
        assert r.gamma == pytest.approx(model.p_relevant(r.beta), rel=1e-12)
        for n in ("laptop", "vase"):
            step = example.ALPHA * r.gamma * (r.phi_h[n] - r.phi_r[n])
            assert r.theta_after[n] == pytest.approx(max(0.0, 1.0 - step), rel=1e-12)


def test_push_is_the_joint_torque_of_the_force(results):
    robot, xi_r, _ = example.build_scene()
    for r in results:
        u_h = example.push(robot, xi_r[r.index], r.force)
        np.testing.assert_allclose(u_h, robot.jacobian(xi_r[r.index])[:3].T @ r.force)
        assert np.linalg.norm(u_h) == pytest.approx(r.u_h_norm, rel=1e-12)
        assert np.linalg.norm(r.force) == pytest.approx(30.0, rel=1e-12)


def test_format_report_names_both_cases(results):
    text = example.format_report(results)
    assert "Algorithm 1" in text
    for r in results:
        assert r.name in text


def test_cli_example_json(results):
    proc = subprocess.run(
        [sys.executable, "-m", "corrigible", "example", "--json"],
        cwd="/tmp",
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert isinstance(data, list) and len(data) == 2
    for got, want in zip(data, results):
        want = dataclasses.asdict(want)
        assert set(got) == set(want)
        assert got["name"] == want["name"] and got["status"] == want["status"]
        assert got["beta"] == pytest.approx(want["beta"], rel=1e-12)
        assert got["gamma"] == pytest.approx(want["gamma"], rel=1e-12)
        assert got["theta_after"] == pytest.approx(want["theta_after"], rel=1e-12)
    assert data[0]["beta"] > data[1]["beta"]


def test_cli_example_text():
    proc = subprocess.run(
        [sys.executable, "-m", "corrigible", "example"],
        cwd="/tmp",
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "beta-hat" in proc.stdout
