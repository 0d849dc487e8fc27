"""The docs site and its runnable pages.

`mkdocs build --strict` fails on any warning: a broken link, a missing include, an API
page whose object does not exist, or a scenario field the parser reads that
docs/hooks/scenario_reference.py does not describe (or the other way round). The worked
example (docs/example.py, a jupytext notebook) and the "your own arm" script run as
they are shown.
"""

import os
import re
import runpy
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install '.[docs]')")
    pytest.importorskip("mkdocstrings", reason="mkdocstrings is not installed")
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert result.returncode == 0, result.stdout + result.stderr
    reference = (site / "scenarios" / "index.html").read_text()
    for field in ("waypoints", "one_feature_at_a_time", "sigma", "max_tied"):
        assert f"<code>{field}</code>" in reference
    core = (site / "api" / "core" / "index.html").read_text()
    for name in ("Robot", "FeatureSet", "Feature.to_dict", "optimal_correction"):
        assert f'id="corrigible._core.{name}"' in core, name
    # The results page includes the README's results block: its overall row shows up.
    readme = (ROOT / "README.md").read_text()
    block = readme.split("[start:results]")[1].split("[end:results]")[0]
    overall = next(line for line in block.splitlines() if line.startswith("| **all** |"))
    figure = re.search(r"\d+\.\d+ %", overall).group(0).replace(" %", "")
    assert figure in (site / "results" / "index.html").read_text()


def test_worked_example_runs(capsys):
    runpy.run_path(str(DOCS / "example.py"), run_name="__main__")
    assert "aligned vase" in capsys.readouterr().out


def test_worked_example_is_a_notebook():
    jupytext = pytest.importorskip("jupytext", reason="jupytext is not installed")
    notebook = jupytext.read(DOCS / "example.py")
    kinds = [cell.cell_type for cell in notebook.cells]
    assert kinds.count("code") >= 5 and kinds.count("markdown") >= 5


def test_own_arm_example_runs(tmp_path, monkeypatch, capsys):
    # From another folder: the script finds its URDF and scenario next to itself.
    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(DOCS / "examples" / "own_arm.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "4 joints" in out and "true cost" in out


def test_own_arm_scenario_from_the_command_line(tmp_path):
    for name in ("arm.urdf", "task.toml"):
        shutil.copy(DOCS / "examples" / name, tmp_path)
    result = subprocess.run(
        [sys.executable, "-m", "corrigible", "run", "task.toml", "--no-sim", "--no-repair"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
