"""The bench as a user runs it: its table, its JSON and its refusals (no timings are checked here)."""

import json
import subprocess
import sys
from pathlib import Path

from rp_torchrl.bench import Figure
from rp_torchrl.bench.__main__ import render

ROOT = Path(__file__).resolve().parents[1]


def test_a_quick_section_writes_its_table_and_json(tmp_path):
    out = tmp_path / "bench.json"
    done = subprocess.run([sys.executable, "-m", "rp_torchrl.bench", "--quick", "--only", "dqn", "--threads", "1",
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data["quick"] is True and data["machine"]["cpu_cores"] >= 1 and data["machine"]["torch_threads"] == 1
    assert {"torch", "torchrl", "device"} <= set(data["machine"])
    figures = data["figures"]
    assert figures and all(f["section"] == "dqn" and f["value"] > 0 for f in figures)
    assert any(f["baseline"] for f in figures)  # measured beside a baseline, with its ratio
    assert all(f["ratio"] is None or f["ratio"] > 0 for f in figures)
    assert "| section | figure |" in done.stdout and "machine: " in done.stdout


def test_figures_read_their_ratio_and_target_the_right_way():
    faster = Figure(section="s", name="time", value=2.0, unit="s", baseline=6.0, target=3.0)
    more = Figure(section="s", name="rate", value=9.0, unit="/s", baseline=3.0, higher_is_better=True, target=10.0)
    assert faster.ratio == 3.0 and faster.met is True
    assert more.ratio == 3.0 and more.met is False
    text = render([faster, more], {"cpu_cores": 2, "torch_threads": 1, "torch": "x", "torchrl": "y", "device": "cpu"})
    assert "3.00x" in text and "**no**" in text and "≤ 3.00 s" in text and "≥ 10.00 /s" in text


def test_a_bad_option_is_refused_with_its_allowed_values():
    done = subprocess.run([sys.executable, "-m", "rp_torchrl.bench", "--only", "nosuch"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "invalid choice" in done.stderr and "tables" in done.stderr
    done = subprocess.run([sys.executable, "-m", "rp_torchrl.bench", "--device", "tpu"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--device must be cpu or cuda" in done.stderr
