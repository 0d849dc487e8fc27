"""`--json` output stays parseable: PyBullet's C-level printf output goes to stderr."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("pybullet")

CLI = [sys.executable, "-m", "corrigible"]


def test_c_level_output_inside_the_guard_goes_to_stderr():
    code = (
        "import os, ctypes\n"
        "from corrigible import sim\n"
        "with sim._stdout_to_stderr():\n"
        "    os.write(1, b'raw fd 1\\n')\n"
        "    ctypes.CDLL(None).printf(b'C printf\\n')\n"
        "print('{}')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == "{}\n", out.stdout
    assert "raw fd 1" in out.stderr and "C printf" in out.stderr


def test_run_json_with_the_simulator_parses():
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    out = subprocess.run(
        [*CLI, "run", "vase", "--json"], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stderr[-2000:]
    data = json.loads(out.stdout)
    assert data["scenario"]["simulated"] is True
    assert "rejected_pushes" in data and "first_plan" in data
    for c in data["corrections"]:
        assert c["sensing"]["usable"] is True
