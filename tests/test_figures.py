"""The figures of `corrigible demo` (corrigible.figures) and the demo command itself."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from corrigible.figures import (  # noqa: E402
    DOWN,
    feature_values,
    format_table,
    table,
    threshold,
    write_figures,
)
from corrigible.runner import run_scenario  # noqa: E402
from corrigible.scenario import load  # noqa: E402

SCENARIOS = ("vase", "laptop_moved", "missing_feature")
KINDS = ("top", "3d", "features", "betas", "learning")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs():
    return {
        n: run_scenario(load(n), simulate=False, repair=True, diagnosis="beta") for n in SCENARIOS
    }


@pytest.fixture(scope="module")
def written(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("figures")
    return out, {n: write_figures(r, out, n) for n, r in runs.items()}


def _check_png(path, min_kb: int = 15):
    data = path.read_bytes()
    assert data[:8] == PNG, f"{path.name} is not a PNG"
    assert len(data) > min_kb * 1024, f"{path.name} is only {len(data)} bytes"


def test_write_figures_makes_every_png(written):
    out, paths = written
    for name in SCENARIOS:
        assert [p.name for p in paths[name]] == [f"{name}_{k}.png" for k in KINDS]
        for p in paths[name]:
            assert p.parent == out
            _check_png(p)


def test_artifacts_stay_out_of_the_json(runs):
    for r in runs.values():
        assert r.artifacts["corrections"]
        data = r.to_json()
        assert "artifacts" not in data
        json.dumps(data)


def test_shifted_trajectories_only_with_a_diagnosis(runs):
    art = runs["laptop_moved"].artifacts
    c = art["corrections"][0]
    delta = np.asarray(runs["laptop_moved"].corrections[0].extra["diagnosis"]["delta"])
    np.testing.assert_allclose(c["delta"], delta)
    robot = art["robot"]
    for xi, shifted in ((c["xi_r"], c["xi_r_shifted"]), (c["xi_h"], c["xi_h_shifted"])):
        moved = np.array([robot.fk(q) for q in shifted]) - np.array([robot.fk(q) for q in xi])
        np.testing.assert_allclose(moved, np.tile(delta, (len(xi), 1)), atol=2e-3)
    for name in ("vase", "missing_feature"):
        c = runs[name].artifacts["corrections"][0]
        assert c["delta"] is None and c["xi_r_shifted"] is None


def test_realigned_feature_moves_to_the_new_laptop(runs):
    """The cloud of Fig. 5: after realignment the laptop feature peaks where the
    laptop is now, not where it stood in training."""
    art = runs["laptop_moved"].artifacts
    robot, laptop = art["robot"], art["scenario"].object("laptop")
    z = 0.2
    q_now = robot.ik([laptop.test[0], laptop.test[1], z], art["start"], orientation=DOWN)
    q_train = robot.ik([laptop.train[0], laptop.train[1], z], art["start"], orientation=DOWN)
    k_before = art["features_before"].names.index("laptop")
    k_after = art["features_after"].names.index("laptop")
    before = feature_values(art["features_before"], [q_now, q_train])[:, k_before]
    after = feature_values(art["features_after"], [q_now, q_train])[:, k_after]
    assert before[1] > 10 * before[0]  # trained: high at the old position
    assert after[0] > 10 * after[1]  # realigned: high at the new one


def test_learned_feature_appears_after_learning(runs):
    art = runs["missing_feature"].artifacts
    assert art["features_after"].names[-1] not in art["features_before"].names
    assert len(art["features_after"]) == len(art["features_before"]) + 1


def test_threshold_is_where_p_relevant_is_one_half(runs):
    model = runs["vase"].artifacts["relevance"]
    b = threshold(model)
    assert np.isfinite(b) and b > 0
    assert model.p_relevant(b) == pytest.approx(0.5, abs=1e-6)


def test_table_has_the_papers_numbers(runs):
    t = table(runs["laptop_moved"])[0]
    assert t["decision"] == "misaligned" and t["delta"] is not None
    row = {r["feature"]: r for r in t["features"]}["laptop"]
    for key in ("phi_r", "phi_h", "phi_r_shifted", "phi_h_shifted", "beta_delta"):
        assert row[key] is not None
    assert row["phi_r_shifted"] > row["phi_r"]  # xi_R + Delta passes the old laptop
    text = format_table(runs["laptop_moved"])
    assert "Phi(R+D)" in text and "beta_D" in text and "misaligned" in text


def _demo(tmp_path, *extra):
    out = tmp_path / "demo"
    run = subprocess.run(
        [sys.executable, "-m", "corrigible", "demo", "--no-sim", "--out", str(out), *extra],
        cwd="/tmp",
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    return out, run


def test_demo_command_writes_the_figures(tmp_path):
    out, run = _demo(tmp_path)
    for name in SCENARIOS:
        for k in KINDS:
            p = out / f"{name}_{k}.png"
            assert str(p) in run.stdout
            _check_png(p)
    assert "Phi(xi_R)" in run.stdout and "beta_D" in run.stdout
    # Progress lines go to stderr, the report and the paths to stdout.
    assert "  .. " not in run.stdout
    assert "scenario 'vase'" in run.stderr and "figures of 'vase'" in run.stderr


def test_demo_json(tmp_path):
    out, run = _demo(tmp_path, "--json")
    data = json.loads(run.stdout)
    assert set(data) == set(SCENARIOS)
    for name in SCENARIOS:
        assert len(data[name]["figures"]) == len(KINDS)
        assert data[name]["table"][0]["decision"] in ("aligned", "misaligned", "missing")
    assert data["laptop_moved"]["table"][0]["features"][0]["phi_r_shifted"] is not None
    # The main job shows the paper's first result: the vase push is explained by the
    # robot's own features (u* nearly u_H), the vase weight rises, the true cost falls.
    # Measured: |u*| 4.3025 of 4.3065 Nm, vase 0.2 -> 0.231, cost 2.474 -> 2.414.
    c = data["vase"]["corrections"][0]
    assert c["u_star_norm"] >= 0.8 * c["u_h_norm"]
    assert c["theta_after"]["vase"] > c["theta_before"]["vase"] + 0.02
    assert c["true_cost_after"] < c["true_cost_before"]
    assert data["vase"]["table"][0]["decision"] == "aligned"
