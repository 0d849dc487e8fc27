"""The stub python/corrigible/_core.pyi against the installed native module.

`mypy.stubtest` compares every name, signature and default of the stub with the
compiled `corrigible._core` that is imported (the installed wheel; CI installs it
first). The stub checked is the one in this repository, copied alone into a temporary
folder, so a stub edited without rebuilding is still checked, and mypy does not
type-check the package's Python sources on the way. stubtest_allowlist.txt (at the
repository root) may list only what PyO3 cannot express, each entry with a comment.
"""

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("mypy", reason="mypy is not installed (pip install '.[test]')")

ROOT = Path(__file__).resolve().parent.parent
STUB = ROOT / "python" / "corrigible" / "_core.pyi"
ALLOWLIST = ROOT / "stubtest_allowlist.txt"


@pytest.fixture(scope="module")
def stub_path(tmp_path_factory):
    root = tmp_path_factory.mktemp("stubs")
    package = root / "corrigible"
    package.mkdir()
    shutil.copy(STUB, package / "_core.pyi")
    (package / "__init__.pyi").write_text("")
    return root


def _run(args, stub_path, cwd):
    env = {**os.environ, "MYPYPATH": str(stub_path)}
    return subprocess.run(
        [sys.executable, "-m", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_stubtest_is_clean(stub_path, tmp_path):
    args = ["mypy.stubtest", "corrigible._core", "--mypy-config-file", str(tmp_path / "none.ini")]
    (tmp_path / "none.ini").write_text("[mypy]\n")
    if ALLOWLIST.exists():
        args += ["--allowlist", str(ALLOWLIST)]
    # Run outside the repository so that `corrigible` is the installed package.
    result = _run(args, stub_path, cwd=tmp_path)
    assert result.returncode == 0, (
        "stubtest found differences between python/corrigible/_core.pyi and the installed "
        "corrigible._core (rebuild with `pip install .` if the Rust side changed):\n"
        + result.stdout
        + result.stderr
    )


def test_user_code_type_checks(stub_path, tmp_path):
    """What users write: a dict[str, list[float]] for `objects` (Mapping in the stub),
    Literal state parts, the result types."""
    user = tmp_path / "user.py"
    user.write_text(
        textwrap.dedent(
            """
            import numpy as np
            import corrigible._core as core

            robot = core.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
            objects: dict[str, list[float]] = {"laptop": [0.55, 0.0, 0.10]}
            prox = core.Feature.proximity("laptop", "laptop", 0.15)
            fs = core.FeatureSet(robot, [prox], objects)
            states = core.raw_states(robot, np.zeros((2, 7)), objects)
            deform = core.Deformation(20, 0.05, window=5)
            feature, info = core.train_feature("h", [states], inputs=["position", "objects"])
            saved: dict[str, object] = feature.to_dict()
            plan = core.plan(fs, [1.0], np.zeros(7), np.ones(7), 10)
            converged: bool = plan.status == "converged"
            """
        )
    )
    bad = tmp_path / "bad.py"
    bad.write_text(
        textwrap.dedent(
            """
            import corrigible._core as core

            core.train_feature("h", [], inputs=["velocity"])
            """
        )
    )
    base = ["mypy", "--no-incremental", "--cache-dir", str(tmp_path / "cache")]
    good = _run([*base, str(user)], stub_path, cwd=tmp_path)
    assert good.returncode == 0, good.stdout + good.stderr
    wrong = _run([*base, str(bad)], stub_path, cwd=tmp_path)
    assert wrong.returncode == 1 and "velocity" in wrong.stdout, wrong.stdout + wrong.stderr
