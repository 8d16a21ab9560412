"""The README's whole paper sweep from an empty cache, each part timed: ``python -m rp_torchrl.bench --only sweep``.

Not part of the default bench (it runs the whole protocol of every algorithm, minutes rather than
seconds): it runs the README's commands as a user would, in subprocesses of ``train.py`` with a
fresh, empty table cache, and reports the wall time of each command, the training and test-phase
times each run recorded in its ``summary.json``, and the total. ``--quick`` runs the same commands
on the quick protocol (25 types x 4 runs x 100 episodes) and a small AdaptDQN budget, to check the
pipeline end to end in a few minutes. ``RP_TORCHRL_SWEEP_DIR=<folder>`` keeps the sweep's outputs there.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .core import BenchContext, Figure

REPO = Path(__file__).resolve().parents[2]

# The README's sweep: (part, its folder under the sweep's output, train.py overrides). The machine's two
# cores: the eight runs without training share them as two joblib jobs of one torch thread each, the
# longest first (adaptpool_1 computes MCE-IRL's inference pass, which the later runs find cached;
# adaptpool_risk and adaptpool_minimax run the Bayes posterior through their own test phases and leave
# its pass in the cache too), then AdaptDQN trains and runs its test phase on two threads, and the Bayes
# part evaluates its network on the Bayes pass the posterior-aware pools left.
SWEEP: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("pools, baselines, oracle, posterior-aware pools (2 joblib jobs)", "main",
     ("-m", "launcher=joblib",
      "algo=adaptpool_1,adaptpool_risk,adaptpool_minimax,fixedmm,rand,oracle,adaptpool_0.25,fixedbest",
      "threads=1", "hydra.sweep.dir={out}/main")),
    # every episode scored, AdaptDQN's too: its table changes at most episodes of a run, so its scoring
    # solves G for ~1.6 M distinct (type, table) pairs (the compiled loop of rp_torchrl.game.native)
    ("AdaptDQN: training and test phase (MCE-IRL)", "dqn/0_adaptdqn",
     ("algo=adaptdqn", "threads=2", "hydra.run.dir={out}/dqn/0_adaptdqn")),
    ("AdaptDQN: test phase (Bayes posterior mean)", "dqn/1_adaptdqn_bayes",
     ("algo=adaptdqn", "inference=bayes", "threads=2",
      "algo.train.checkpoint={out}/dqn/0_adaptdqn/checkpoint.pt", "hydra.run.dir={out}/dqn/1_adaptdqn_bayes")),
)
PAPER = ("eval=paper",)
QUICK = ("eval=quick", "algo.train.total_frames=256000")  # total_frames: read by adaptdqn only


def _overrides(part: tuple[str, ...], quick: bool, device: str = "cpu") -> list[str]:
    extra = list(QUICK if quick else PAPER)
    if not any(o.startswith("algo=adaptdqn") for o in part):
        extra = [o for o in extra if not o.startswith("algo.train.")]
    return [*part, *extra, f"device={device}", "progress=false", "logger=none"]


def run_sweep(out: Path, cache: Path, quick: bool = False, device: str = "cpu") -> list[dict]:
    """Run every part of :data:`SWEEP` into ``out`` with the table cache ``cache``, on ``device`` (the bench's
    ``--device``); the timings per part."""
    env = {**os.environ, "RP_TORCHRL_CACHE": str(cache), "PYTHONUNBUFFERED": "1"}
    parts = []
    for name, folder, part in SWEEP:
        command = [sys.executable, str(REPO / "train.py"),
                   *(o.format(out=out) for o in _overrides(part, quick, device))]
        start = time.perf_counter()
        done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if done.returncode != 0:
            raise RuntimeError(f"sweep part {name!r} failed ({' '.join(command)}):\n{done.stderr[-3000:]}")
        runs = []
        for summary in sorted((out / folder).rglob("summary.json")):
            data = json.loads(summary.read_text())
            runs.append({"folder": str(summary.parent.relative_to(out)), "algo": data.get("algo"),
                         "train_s": data.get("train_time_s"), "test_phase_s": data.get("wall_time_s")})
        parts.append({"part": name, "seconds": round(seconds, 1), "command": " ".join(command[1:]), "runs": runs})
        print(f"  sweep: {name}: {seconds:.1f} s", file=sys.stderr, flush=True)
    return parts


def figures(ctx: BenchContext) -> list[Figure]:
    """The sweep's folders go to a temporary folder, or to ``$RP_TORCHRL_SWEEP_DIR`` (kept) where that is
    set; the table cache is a new, empty folder inside it either way."""
    keep = os.environ.get("RP_TORCHRL_SWEEP_DIR")
    with tempfile.TemporaryDirectory(prefix="rp_sweep_") as tmp:
        root = Path(keep) if keep else Path(tmp)
        out, cache = root / "outputs", root / f"cache-{time.strftime('%Y%m%d-%H%M%S')}"
        parts = run_sweep(out, cache, quick=ctx.quick, device=ctx.device.type)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "rp_torchrl.report", str(out), "--out", str(out / "report")],
                       cwd=REPO, check=True, capture_output=True)
        report_seconds = time.perf_counter() - start
    total = sum(p["seconds"] for p in parts) + report_seconds
    what = "quick protocol" if ctx.quick else "paper protocol"
    rows = [Figure(section="sweep", name=f"{p['part']} ({what}, empty cache at the start)", value=p["seconds"],
                   unit="s", note="; ".join(f"{r['folder']}: train {r['train_s']} s, test {r['test_phase_s']} s"
                                            for r in p["runs"]))
            for p in parts]
    rows.append(Figure(section="sweep", name=f"report of the sweep ({what})", value=report_seconds, unit="s"))
    rows.append(Figure(section="sweep", name=f"the whole sweep from an empty cache ({what})", value=total, unit="s",
                       target=None if ctx.quick else 1800.0,
                       note="parts one after the other: 2 joblib jobs of 1 torch thread, then AdaptDQN on 2 threads"))
    return rows
