"""eval.shard: disjoint slices of the test types whose merged results are the whole run's, through a
real sweep of train.py, and the random streams that make it so."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from rp_torchrl import report
from rp_torchrl.evaluation import EvalConfig, ProtocolResults, run_protocol
from rp_torchrl.evaluation.results import merge_shards
from rp_torchrl.game import GameSpec
from rp_torchrl.inference import BayesInference, MCEIRLInference, RandomInference
from rp_torchrl.policies import BestResponsePolicy, PoolPolicy

ROOT = Path(__file__).resolve().parents[1]
SPEC = GameSpec()
SMALL = dict(type_step=0.5, runs=3, episodes=5)


def _whole_and_shards(policy, make_inference, count=3):
    whole = run_protocol(policy, make_inference(), SPEC, EvalConfig(**SMALL), seed=7)
    parts = [run_protocol(policy, make_inference(), SPEC, EvalConfig(**SMALL, shard=f"{i}/{count}"), seed=7)
             for i in range(1, count + 1)]
    return whole, parts


@pytest.mark.parametrize("which", ["bayes", "rand"])
def test_merged_shards_are_the_whole_run_bit_for_bit(which):
    policy, make = {"bayes": (PoolPolicy.from_grid(0.5, SPEC), lambda: BayesInference(SPEC, grid_step=0.5)),
                    "rand": (BestResponsePolicy(SPEC), lambda: RandomInference(SPEC, seed=3))}[which]
    whole, parts = _whole_and_shards(policy, make)
    assert sorted(len(p.types) for p in parts) == [8, 8, 9]  # every 3rd type of 25
    merged, missing = merge_shards(parts[::-1])  # in any order
    assert missing == [] and merged.shard is None
    for name in ("types", "totals", "thetas", "optimal", "type_index"):
        assert torch.equal(getattr(merged, name), getattr(whole, name)), name


def test_merged_mce_irl_shards_match_the_whole_run():
    """MCE-IRL's estimates come from a batched Newton solve whose round-off can depend on the batch's
    size (~1e-13 here); the totals, decided by the pool's pick, are identical."""
    whole, parts = _whole_and_shards(PoolPolicy.from_grid(0.5, SPEC), lambda: MCEIRLInference(SPEC, eta=0.01))
    merged, _ = merge_shards(parts)
    assert torch.equal(merged.totals, whole.totals)
    torch.testing.assert_close(merged.thetas, whole.thetas, rtol=0, atol=1e-12)


def test_missing_shards_are_named():
    _, parts = _whole_and_shards(PoolPolicy.from_grid(0.5, SPEC), lambda: BayesInference(SPEC, grid_step=0.5), 4)
    merged, missing = merge_shards([parts[0], parts[2]])
    assert missing == ["2/4", "4/4"] and len(merged.types) == len(parts[0].types) + len(parts[2].types)


@pytest.mark.parametrize("shard, message", [("0/4", "eval.shard must be"), ("5/4", "eval.shard must be"),
                                            ("two", "eval.shard must be"), ("1/26", "N <= 25")])
def test_bad_shards_are_refused(shard, message):
    with pytest.raises(ValueError, match=message):
        EvalConfig(type_step=0.5, shard=shard)
    with pytest.raises(ValueError, match="eval.shard needs eval.mode=exact"):
        EvalConfig(type_step=0.5, mode="rollout", shard="1/2")


@pytest.mark.slow  # a two-job joblib sweep of train.py (35 s on a busy host); the merge itself is checked
# bit for bit in process by test_merged_shards_are_the_whole_run_bit_for_bit above
def test_a_sweep_over_shards_through_joblib_reports_the_whole_run(tmp_path):
    """``python train.py -m eval.shard=1/2,2/2 launcher=joblib`` and one unsharded run: the report merges the
    two shards into one run whose arrays equal the unsharded run's, and names a missing shard."""
    env = {**os.environ, "RP_TORCHRL_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    common = ["algo=adaptpool_1", "inference=bayes", "inference.grid_step=0.5", "eval.type_step=0.5", "eval.runs=2",
              "eval.episodes=3", "logger=none", "progress=false", "threads=1"]
    for extra in (["-m", "launcher=joblib", "eval.shard=1/2,2/2", f"hydra.sweep.dir={tmp_path / 'sharded'}"],
                  [f"hydra.run.dir={tmp_path / 'whole'}"]):
        done = subprocess.run([sys.executable, str(ROOT / "train.py"), *extra, *common], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
    runs = report.load_sweep(tmp_path / "sharded")
    assert len(runs) == 1 and len(runs[0].shards) == 2 and runs[0].missing_shards == []
    whole = ProtocolResults.load(tmp_path / "whole")
    for name in ("types", "totals", "thetas", "optimal"):
        assert torch.equal(getattr(runs[0].results, name), getattr(whole, name)), name
    # one shard lost: the report says which
    (runs[0].shards[1] / "results.npz").unlink()
    text = report.write_report(tmp_path / "sharded", tmp_path / "report", n_resamples=99).read_text()
    assert "MISSING shards 2/2" in text and "no results.npz" in text
    assert np.isfinite(ProtocolResults.load(runs[0].shards[0]).totals.numpy()).all()
