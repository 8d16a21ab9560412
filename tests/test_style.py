"""The project's own style, checked: ruff (pycodestyle and pyflakes, lines of at most 120 characters, as set
in pyproject.toml) passes on the package, the tests, the benchmarks and train.py."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_passes():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "rp_torchrl", "tests", "benchmarks",
                           "train.py"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
