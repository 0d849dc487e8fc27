"""Hostile input to the `corrigible` command (issue 15): bad scenario and
calibration files, counts out of range and unwritable outputs end with one line
`corrigible: error: ...` and exit code 2, never a traceback, and output paths
are checked before the work starts."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
from corrigible import cli
from corrigible.errors import ScenarioError
from corrigible.scenario import MAX_CORRECTIONS, bundled, parse

VASE = bundled()["vase"]
assert "seed = 0" in VASE and "corrections = 1" in VASE

#: A command that fails fast must not have done the work first: each of these
#: runs for minutes when it does not stop at once.
FAST = 20.0


def _corrigible(*args: str, cwd) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "corrigible", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return r, time.perf_counter() - t0


def _assert_one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("corrigible: error:")]
    assert len(lines) == 1, r.stderr
    assert not r.stderr.splitlines()[-1].startswith(" "), r.stderr
    for w in words:
        assert w in lines[0], lines[0]


def _files(tmp_path) -> dict:
    """The hostile inputs, written into tmp_path: {name: path}."""
    files = {
        "latin1.toml": VASE.replace('name = "vase"', 'name = "vase\xff"').encode("latin-1"),
        "negative_seed.toml": VASE.replace("seed = 0", "seed = -1").encode(),
        "deep.toml": ("a = " + "[" * 100_000).encode(),
        "int64_corrections.toml": VASE.replace(
            "corrections = 1", "corrections = 9223372036854775807"
        ).encode(),
        "too_many_corrections.toml": VASE.replace(
            "corrections = 1", f"corrections = {MAX_CORRECTIONS + 1}"
        ).encode(),
        "deep.json": b"[" * 100_000,
        "latin1.json": b'{"format": "\xff"}',
        "a_file": b"not a folder",
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "folder").mkdir()
    return {name: str(tmp_path / name) for name in [*files, "folder"]}


CASES = {
    # bad scenario files
    "non-UTF-8 scenario": (("run", "latin1.toml", "--no-sim"), ["UTF-8"]),
    "negative seed": (("run", "negative_seed.toml", "--no-sim"), ["seed", "non-negative"]),
    "deeply nested TOML": (("run", "deep.toml", "--no-sim"), ["nested too deeply"]),
    "int64 corrections": (("run", "int64_corrections.toml", "--no-sim"), ["corrections"]),
    "corrections above the bound": (("run", "too_many_corrections.toml"), ["corrections"]),
    # bad calibration and share-model files
    "deeply nested calibration": (
        ("run", "vase", "--no-sim", "--calibration", "deep.json"),
        ["nested too deeply"],
    ),
    "non-UTF-8 calibration": (
        ("run", "vase", "--no-sim", "--calibration", "latin1.json"),
        ["UTF-8"],
    ),
    "deeply nested share model": (
        ("run", "vase", "--no-sim", "--share-model", "deep.json"),
        ["nested too deeply"],
    ),
    "demo calibration read before the work": (
        ("demo", "--no-sim", "--out", "figs", "--calibration", "deep.json"),
        ["nested too deeply"],
    ),
    # outputs checked before the work starts
    "demo --out a file": (("demo", "--no-sim", "--out", "a_file"), ["--out", "not a folder"]),
    "calibrate --out in a missing folder": (
        ("calibrate", "--out", "missing/calibration.json"),
        ["--out", "does not exist"],
    ),
    "calibrate --out a folder": (("calibrate", "--out", "folder"), ["--out", "folder"]),
    "calibrate --share --out in a missing folder": (
        ("calibrate", "--share", "--out", "missing/share.json"),
        ["does not exist"],
    ),
    "run --out a file": (("run", "vase", "--no-sim", "--out", "a_file"), ["--out", "not a folder"]),
    "run --save in a missing folder": (
        ("run", "vase", "--no-sim", "--save", "missing/learner.json"),
        ["--save", "does not exist"],
    ),
    "run --seed -1": (("run", "vase", "--no-sim", "--seed", "-1"), ["--seed"]),
    "evaluate --out a file": (("evaluate", "--out", "a_file"), ["--out", "not a folder"]),
    "evaluate --out under a file": (("evaluate", "--out", "a_file/x"), ["not a folder"]),
    # counts out of range
    "calibrate --n above the bound": (
        ("calibrate", "--n", str(MAX_CORRECTIONS + 1), "--out", "c.json"),
        ["--n"],
    ),
    "calibrate --seed -1": (("calibrate", "--seed", "-1", "--out", "c.json"), ["--seed"]),
    "evaluate --workers 0": (("evaluate", "--out", "ev", "--workers", "0"), ["--workers"]),
    "evaluate --n too many": (("evaluate", "--out", "ev", "--n", "10000000"), ["--n"]),
}
if os.path.exists("/dev/full"):
    CASES["calibrate --out /dev/full"] = (
        ("calibrate", "--out", "/dev/full"),
        ["/dev/full", "not a regular file"],
    )


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_and_outputs_give_one_line_and_exit_2(case, tmp_path):
    args, words = CASES[case]
    _files(tmp_path)
    r, seconds = _corrigible(*args, cwd=tmp_path)
    _assert_one_line_error(r, *words)
    assert seconds < FAST, f"{case}: failed only after {seconds:.1f} s (after the work?)"
    # Nothing was written where the output was refused.
    assert not (tmp_path / "missing").exists() and not (tmp_path / "figs").exists()
    assert (tmp_path / "a_file").read_bytes() == b"not a folder"


def test_calibrate_never_replaces_a_good_file_with_half_of_one(tmp_path):
    # The output is checked up front and written atomically: a refused run
    # leaves the previous calibration as it was.
    out = tmp_path / "calibration.json"
    out.write_text("previous")
    r, _ = _corrigible("calibrate", "--n", "0", "--out", str(out), cwd=tmp_path)
    _assert_one_line_error(r, "--n")
    assert out.read_text() == "previous"


def test_scenario_errors_name_the_field():
    with pytest.raises(ScenarioError, match="seed: must be a non-negative integer"):
        parse(VASE.replace("seed = 0", "seed = -1"), "vase")
    bound = f"human.corrections: must be between 0 and {MAX_CORRECTIONS}"
    with pytest.raises(ScenarioError, match=bound):
        parse(VASE.replace("corrections = 1", f"corrections = {MAX_CORRECTIONS + 1}"), "vase")
    assert parse(VASE.replace("corrections = 1", f"corrections = {MAX_CORRECTIONS}")).corrections
    with pytest.raises(ScenarioError, match="nested too deeply"):
        parse("a = " + "[" * 100_000)


def test_an_internal_bug_is_not_masked_as_bad_input(monkeypatch):
    def bug(args):
        raise RuntimeError("a bug of ours")

    monkeypatch.setattr(cli, "_scenarios", bug)
    with pytest.raises(RuntimeError, match="a bug of ours"):
        cli.main(["scenarios"])


def test_run_writes_figures_and_a_loadable_learner_quietly(tmp_path):
    """`run --out --save --quiet --seed --json`: figures, the learner as the run
    left it (its weights are the report's final ones), parseable JSON on
    stdout and no progress on stderr."""
    import json

    from corrigible import persist

    out = tmp_path / "out"
    r, _ = _corrigible(
        "run", "vase", "--no-sim", "--quiet", "--json", "--seed", "3",
        "--out", str(out), "--save", str(out / "learner.json"),
        cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert ".." not in r.stderr, r.stderr
    assert sorted(p.name for p in out.glob("*.png")) == [
        "vase_3d.png", "vase_betas.png", "vase_features.png", "vase_learning.png", "vase_top.png"
    ]  # fmt: skip
    learner = persist.load(out / "learner.json")
    assert learner.theta_dict() == pytest.approx(doc["final"]["theta_after"])
