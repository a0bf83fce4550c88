"""ruff over the package, tests and benchmarks (settings in pyproject.toml): part of the test
command, so CI fails on a lint error like on a failing test."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_is_clean():
    if not (ROOT / "pyproject.toml").is_file():
        pytest.skip("not run from a source checkout")
    exe = shutil.which("ruff")
    cmd = [exe] if exe else [sys.executable, "-m", "ruff"]
    proc = subprocess.run([*cmd, "check", "--no-cache", "sne", "tests", "bench", "examples", "scripts"], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0 and "No module named ruff" in proc.stderr:
        pytest.fail("ruff is not installed: it is in the test extras (pip install '.[test]')")
    assert proc.returncode == 0, proc.stdout + proc.stderr
