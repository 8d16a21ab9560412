"""A killed run resumes to the results of an uninterrupted one: train.py in real subprocesses, killed
with SIGKILL in training and again in the test phase, then continued with resume=true; and SIGTERM
stops a run at its next checkpoint with a line that says how to continue."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
# AdaptDQN small enough for seconds: 25 batches of 64 envs x 100 steps (5 segments of one episode each,
# a checkpoint after each), then 9 types x 1 run x 60 episodes with the scoring's state every 5 episodes.
TINY_DQN = ["algo=adaptdqn", "algo.train.num_envs=64", "algo.train.steps_per_batch=100",
            f"algo.train.total_frames={64 * 100 * 25}", "algo.train.updates_per_batch=32",
            "algo.train.minibatch_size=512", "eval.type_step=1", "eval.runs=1", "eval.episodes=60",
            "eval.checkpoint_every=5", "progress=false", "logger=none"]


def start(tmp_path: Path, run: str, *overrides: str) -> subprocess.Popen:
    env = {**os.environ, "RP_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, str(ROOT / "train.py"), *TINY_DQN, *overrides, f"hydra.run.dir={tmp_path / run}"]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(proc: subprocess.Popen, status: int = 0) -> str:
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == status, out[-3000:]
    return out


def kill_when(proc: subprocess.Popen, ready, timeout: float = 300) -> None:
    """SIGKILL ``proc`` as soon as ``ready()`` holds (polled every 10 ms)."""
    deadline = time.monotonic() + timeout
    while not ready():
        assert proc.poll() is None, "the run ended before it could be killed:\n" + proc.communicate()[0][-3000:]
        assert time.monotonic() < deadline, "timed out waiting to kill the run"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)


def results(folder: Path) -> dict:
    with np.load(folder / "results.npz") as data:
        return {k: data[k] for k in data.files}


@pytest.mark.slow  # 30 to 40 s; the default suite keeps the trainer's own resume (test_dqn) and the test
# phase's (below: stopped in its inference pass, in a rollout, a damaged state)
def test_a_run_killed_in_training_and_in_the_test_phase_resumes_to_identical_results(tmp_path):
    finish(start(tmp_path, "whole"))  # the uninterrupted run (and the shared cache)
    run = tmp_path / "killed"
    checkpoint, scoring = run / "checkpoint.pt", run / "test_phase.pt"

    kill_when(start(tmp_path, "killed"), checkpoint.is_file)
    step = torch.load(checkpoint, weights_only=True)["step"]
    assert 0 < step < 25 and not (run / "results.npz").exists()

    kill_when(start(tmp_path, "killed", "resume=true"), scoring.is_file)
    assert torch.load(checkpoint, weights_only=True)["step"] == 25  # training had finished
    done = torch.load(scoring, weights_only=True)["episodes_done"]
    assert 0 < done < 60 and not (run / "results.npz").exists()

    out = finish(start(tmp_path, "killed", "resume=true"))
    assert f"resuming after episode {done} of 60" in out
    whole, resumed = results(tmp_path / "whole"), results(run)
    assert whole.keys() == resumed.keys()
    for key in whole.keys() - {"wall_time"}:
        assert np.array_equal(whole[key], resumed[key], equal_nan=whole[key].dtype.kind == "f"), key
    assert not scoring.exists()  # the finished run keeps only its results


def test_sigterm_stops_at_the_next_checkpoint_and_says_how_to_continue(tmp_path):
    proc = start(tmp_path, "run")
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    while not (tmp_path / "run" / "run_started.yaml").is_file():  # the handler is in place once the run began
        assert proc.poll() is None
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)  # before training starts: it stops after its first segment
    out = finish(proc, status=128 + signal.SIGTERM)
    assert "stopped by SIGTERM during AdaptDQN training at batch 5 of 25" in out and "resume=true" in out
    assert "Traceback" not in out and torch.load(checkpoint, weights_only=True)["step"] == 5


@pytest.mark.parametrize("overrides, message", [
    ([], "resume=true: nothing to resume in"),
    (["seed=3"], "resume=true: the run in .* was started with another config \\(seed: 0 then, 3 now\\)"),
])
def test_resume_with_nothing_to_resume_or_another_config_is_refused(tmp_path, overrides, message):
    if overrides:
        kill_when(start(tmp_path, "run"), (tmp_path / "run" / "run_started.yaml").is_file)
    else:
        (tmp_path / "run").mkdir()
    out = finish(start(tmp_path, "run", "resume=true", *overrides), status=2)
    assert out.strip().splitlines()[-1].startswith("config error: ") and "Traceback" not in out
    assert re.search(message, out), out[-2000:]


def _joblib_workers(pid: int) -> list[int]:
    """The loky worker processes whose parent is ``pid`` (from /proc; not joblib's resource tracker)."""
    out = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            status = dict(line.split(":\t", 1) for line in (proc / "status").read_text().splitlines() if ":\t" in line)
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # the process ended meanwhile
            continue
        if int(status.get("PPid", "0").strip()) == pid and "loky" in cmdline and "resource_tracker" not in cmdline:
            out.append(int(proc.name))
    return out


@pytest.mark.slow  # a minute: two sweeps of two AdaptDQN jobs
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="finds the joblib workers through /proc")
def test_a_sweep_whose_worker_was_killed_finishes_with_resume(tmp_path):
    """SIGKILL of one joblib worker stops the sweep (joblib cancels the rest); running the sweep again with
    resume=true keeps what finished, continues the killed jobs from their checkpoints, and every job ends
    with its results."""
    env = {**os.environ, "RP_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1"}
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "train.py"), "-m", "launcher=joblib", *TINY_DQN, "seed=0,1",
           f"hydra.sweep.dir={sweep}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    jobs = [sweep / "0_adaptdqn", sweep / "1_adaptdqn"]
    deadline = time.monotonic() + 300
    while not all((job / "checkpoint.pt").is_file() for job in jobs):
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert time.monotonic() < deadline
        time.sleep(0.01)
    workers = _joblib_workers(proc.pid)
    assert workers, "no joblib worker found"
    os.kill(workers[0], signal.SIGKILL)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode != 0
    assert not all((job / "results.npz").is_file() for job in jobs), "the sweep finished before the kill"

    again = subprocess.run(cmd + ["resume=true"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    assert all((job / "results.npz").is_file() for job in jobs)
    assert "resuming" in again.stdout + again.stderr


# ------------------------------------------------------------------ the inference pass, stopped and resumed
def _stop_after(calls: int):
    """A stop request that arrives at the ``calls``-th poll (as a SIGTERM would, between two draws)."""
    polls = [0]

    def stop():
        polls[0] += 1
        return signal.SIGTERM if polls[0] >= calls else None

    return stop


@pytest.mark.parametrize("reads_posterior", [True, False], ids=["posterior policy", "theta policy (cached pass)"])
def test_a_test_phase_stopped_in_its_inference_pass_resumes_to_identical_results(tmp_path, reads_posterior, caplog):
    """The exact mode stopped between two draws of its inference pass (the modules' states, the random
    streams' states and the totals so far saved), then resumed from that state, gives the uninterrupted
    run's totals and estimates bit for bit: for a policy that reads the posterior (the pass and the
    scoring together) and for one that reads theta only (the pass computed before the scoring, cached)."""
    from rp_torchrl.evaluation import EvalConfig, run_protocol
    from rp_torchrl.game import GameSpec
    from rp_torchrl.inference import BayesInference
    from rp_torchrl.policies import PoolPolicy, PosteriorPoolPolicy
    from rp_torchrl.stop import Interrupted

    spec = GameSpec()
    inference = BayesInference(spec, grid_step=1.0)
    policy = (PosteriorPoolPolicy.from_grids(grid_step=1.0, eps=1.0, spec=spec, cache_dir=tmp_path / "cache")
              if reads_posterior else PoolPolicy.from_grid(1.0, spec))
    cfg = EvalConfig(type_step=1.0, runs=2, episodes=12, checkpoint_every=4)
    args = dict(seed=5, sample_rows=36, cache_dir=tmp_path / ("cache" if not reads_posterior else "none"))
    if reads_posterior:
        args["cache_dir"] = None  # the posterior path: pass and scoring together
    whole = run_protocol(policy, inference, spec, cfg, **args)
    state = tmp_path / "test_phase.pt"
    if not reads_posterior:  # a fresh cache, so the pass is computed (and stopped) again
        args["cache_dir"] = tmp_path / "cache2"
    with pytest.raises(Interrupted, match=r"SIGTERM in the test phase \((scoring|inference pass)\) after episode 6"):
        run_protocol(policy, inference, spec, cfg, **args, checkpoint_file=state, stop=_stop_after(3))
    assert state.is_file()
    with caplog.at_level("INFO", logger="rp_torchrl"):
        resumed = run_protocol(policy, inference, spec, cfg, **args, checkpoint_file=state, resume=True)
    assert "resuming the inference pass after episode 6" in caplog.text  # continued, not started again
    assert torch.equal(whole.totals, resumed.totals) and torch.equal(whole.thetas, resumed.thetas)
    assert not state.exists()


@pytest.mark.parametrize("partner", ["model", "switching"])
def test_a_rollout_stopped_between_episodes_resumes_to_identical_results(tmp_path, partner, caplog):
    """The rollout mode stopped between two episodes (the env's state and generator, the transform's
    estimates and the tensordict saved), then resumed, gives the uninterrupted rollout's totals and
    estimates bit for bit, for the model's x and for one that switches type within the run."""
    from rp_torchrl.evaluation import EvalConfig, run_protocol
    from rp_torchrl.game import GameSpec
    from rp_torchrl.game.partners import SwitchingPartner
    from rp_torchrl.inference import MCEIRLInference
    from rp_torchrl.policies import PoolPolicy
    from rp_torchrl.stop import Interrupted

    spec = GameSpec(horizon=40)
    who = None if partner == "model" else SwitchingPartner(switch_episode=3, seed=1)
    policy, cfg = PoolPolicy.from_grid(1.0, spec), EvalConfig(type_step=1.0, runs=2, episodes=6, mode="rollout",
                                                              checkpoint_every=2)
    args = dict(seed=3, partner=who)
    whole = run_protocol(policy, MCEIRLInference(spec, eta=0.05), spec, cfg, **args)
    state = tmp_path / "test_phase.pt"
    with pytest.raises(Interrupted, match=r"SIGTERM in the test phase \(rollout\) after episode 4 of 6"):
        run_protocol(policy, MCEIRLInference(spec, eta=0.05), spec, cfg, **args, checkpoint_file=state,
                     stop=_stop_after(5))
    with caplog.at_level("INFO", logger="rp_torchrl"):
        resumed = run_protocol(policy, MCEIRLInference(spec, eta=0.05), spec, cfg, **args, checkpoint_file=state,
                               resume=True)
    assert "resuming the rollout after episode 4" in caplog.text
    assert torch.equal(whole.totals, resumed.totals) and torch.equal(whole.thetas, resumed.thetas)
    assert not state.exists()


def test_a_damaged_test_phase_state_is_reported_and_the_test_phase_runs_again(tmp_path, caplog):
    """test_phase.pt is only a shortcut: a truncated one is named in a warning and the test phase starts
    again, to the same results."""
    from rp_torchrl.evaluation import EvalConfig, run_protocol
    from rp_torchrl.game import GameSpec
    from rp_torchrl.inference import BayesInference
    from rp_torchrl.policies import PoolPolicy

    spec = GameSpec()
    policy, cfg = PoolPolicy.from_grid(1.0, spec), EvalConfig(type_step=1.0, runs=2, episodes=6, checkpoint_every=2)
    whole = run_protocol(policy, BayesInference(spec, grid_step=1.0), spec, cfg, seed=1, sample_rows=36)
    state = tmp_path / "test_phase.pt"
    state.write_bytes(b"PK\x03\x04 not a whole file")
    with caplog.at_level("WARNING", logger="rp_torchrl"):
        again = run_protocol(policy, BayesInference(spec, grid_step=1.0), spec, cfg, seed=1, sample_rows=36,
                             checkpoint_file=state, resume=True)
    assert f"test phase state {state} cannot be read" in caplog.text
    assert torch.equal(whole.totals, again.totals) and torch.equal(whole.thetas, again.thetas)
