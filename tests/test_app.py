"""train.py as a user runs it: every config composes, a run leaves its outputs, seeds reproduce,
bad config fails before any work, sweeps run through joblib and submitit, and the two
evaluation modes agree."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from hydra.utils import get_method, instantiate

from rp_torchrl.evaluation import EvalConfig, ProtocolResults, run_protocol
from rp_torchrl.game import GameSpec
from rp_torchrl.inference import MCEIRLInference
from rp_torchrl.policies import PoolPolicy
from rp_torchrl.run import check_config

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
TINY = ["eval.type_step=2", "eval.runs=1", "eval.episodes=2", "progress=false"]


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def compose_config(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def train(tmp_path, *overrides, sweep=False, check=True):
    """Run train.py in a subprocess (as a user would) with a private cache; returns the process."""
    env = {**os.environ, "RP_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1"}
    where = f"hydra.sweep.dir={tmp_path / 'sweep'}" if sweep else f"hydra.run.dir={tmp_path / 'run'}"
    cmd = [sys.executable, str(ROOT / "train.py"), *(["-m"] if sweep else []), *overrides, where]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    if check:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


# ------------------------------------------------------------------ composition
def test_help_shows_every_option_with_a_line_and_the_allowed_values():
    from rp_torchrl.evaluation.protocol import MODES, SCORE_EPISODES
    from rp_torchrl.run import DEVICES
    from rp_torchrl.training import TRAINING_TARGETS

    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    for group in (p for p in CONF.iterdir() if p.is_dir()):
        for option in options(group.name):
            line = next((ln for ln in lines if ln.strip().startswith(f"{group.name}={option} ")), None)
            assert line is not None and len(line.split(None, 1)[1]) > 10, f"{group.name}={option}"
    for values in (MODES, SCORE_EPISODES, TRAINING_TARGETS, DEVICES):
        assert " | ".join(values) in proc.stdout
    assert "resume" in proc.stdout and "$CONFIG" not in proc.stdout and "_target_" in proc.stdout



@pytest.mark.parametrize("algo", options("algo"))
def test_every_algo_composes_with_every_inference_and_eval(algo):
    for inference in options("inference"):
        for eval_ in options("eval"):
            cfg = compose_config(f"algo={algo}", f"inference={inference}", f"eval={eval_}")
            spec = instantiate(cfg.env)
            assert isinstance(spec, GameSpec)
            instantiate(cfg.inference, _partial_=True)(spec=spec)
            instantiate(cfg.eval)
            assert callable(get_method(cfg.algo.train._target_))
            assert cfg.algo.name
            check_config(cfg)


def test_algo_defaults_pick_their_inference_and_the_command_line_wins():
    assert compose_config("algo=oracle").inference._target_.endswith("OracleInference")
    assert compose_config("algo=rand").inference._target_.endswith("RandomInference")
    assert compose_config("algo=fixedmm").inference._target_.endswith("FixedInference")
    assert compose_config("algo=oracle", "inference=bayes").inference._target_.endswith("BayesInference")
    assert compose_config("algo=adaptpool", "algo.eps=0.5").algo.name == "adaptpool_0.5"
    # the paper's protocol by default only where a run takes minutes from an empty cache
    assert compose_config("algo=oracle").eval.episodes == 1000 and compose_config("algo=rand").eval.runs == 10
    assert compose_config().eval.episodes == compose_config("eval=quick").eval.episodes
    assert compose_config("algo=rand", "eval=quick").eval.episodes == compose_config("eval=quick").eval.episodes


@pytest.mark.parametrize("group", ["launcher", "logger", "env"])
def test_other_groups_compose(group):
    for option in options(group):
        compose_config(f"{group}={option}")


# ------------------------------------------------------------------ one run
def test_a_run_leaves_everything_a_researcher_needs(tmp_path):
    train(tmp_path, "algo=adaptpool_1", "logger=tensorboard", *TINY)
    run = tmp_path / "run"
    for name in [".hydra/config.yaml", "results.npz", "summary.json", "train.log", "figures/total_reward.png",
                 "figures/inference_error.png", "figures/heatmap_total_reward.png"]:
        assert (run / name).is_file(), name
    results = np.load(run / "results.npz")
    assert results["totals"].shape == (4, 1, 2) and results["thetas"].shape == (4, 1, 2, 2)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["algo"] == "adaptpool_1" and set(summary["at_episode"]) == {"1"}
    # TensorBoard: the per-episode evaluation curves and the figures
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = [EventAccumulator(str(p.parent)).Reload() for p in run.rglob("events.out.tfevents.*")]
    scalars = {tag for acc in events for tag in acc.Tags()["scalars"]}
    images = {tag for acc in events for tag in acc.Tags()["images"]}
    assert {"eval/total_reward_worst", "eval/regret_avg", "eval/inference_error_avg"} <= scalars
    assert "figures/total_reward" in images
    # the hparams live in the run's own folder, with the final regret and reward as metrics (the
    # HParams tab sorts a sweep's runs by them)
    folders = {p.parent for p in run.rglob("events.out.tfevents.*")}
    assert len(folders) == 1
    acc = EventAccumulator(str(folders.pop())).Reload()
    assert "_hparams_/experiment" in acc.PluginTagToContent("hparams")
    last = ProtocolResults.load(run).curves()["regret_worst"][-1]  # the last episode's
    assert acc.Scalars("final/regret_worst")[0].value == pytest.approx(last, rel=1e-6)


@pytest.mark.parametrize("mode", ["exact", "rollout"])
def test_seeds_make_runs_reproducible(mode):
    spec, policy = GameSpec(), PoolPolicy.from_grid(1.0, GameSpec())
    cfg = EvalConfig(type_step=2.0, runs=3, episodes=2, mode=mode)
    a, b, c = (run_protocol(policy, MCEIRLInference(spec, eta=0.01), spec, cfg, seed=s) for s in (3, 3, 4))
    assert torch.equal(a.thetas, b.thetas) and torch.equal(a.totals, b.totals)
    assert not torch.equal(a.thetas, c.thetas)


@pytest.mark.parametrize("overrides, message", [
    (["eval.runs=0"], "eval.runs must be an integer >= 1"),
    (["eval.episodes=-1"], "eval.episodes must be an integer >= 1"),
    (["eval.type_step=0.3"], "eval.type_step must be a number in (0, 2] that divides 2"),
    (["algo=adaptpool", "algo.eps=0.3"], "algo.eps must be a number in (0, 2] that divides 2"),
    (["algo=adaptpool", "algo.eps=3"], "algo.eps must be a number in (0, 2] that divides 2"),
    (["inference=bayes", "inference.grid_points=[[2.0,0.0]]"], "inference.grid_points"),
    (["inference=mce_irl", "inference.eta=0"], "inference.eta must be"),
    (["env.gamma=1.0"], "env.gamma must be in [0, 1)"),
    (["env.fruit_cells=[4,30]"], "env.fruit_cells[1] must be a cell index in 0..24"),
    (["device=tpu"], "device must be one of"),
    (["logger.backend=wandb2"], "logger.backend must be one of"),
    (["inference=bayes", "inference.update_every=step"], "eval.mode=exact needs an inference module"),
    (["eval.score_episodes=some"], "eval.score_episodes must be one of ('all', 'log')"),
    (["eval.episodes=20", "eval.score_episodes=[1,21]"], "a non-empty list of episodes in 1..20"),
    (["eval.mode=rollout", "eval.score_episodes=log"], "eval.score_episodes must be 'all' with eval.mode=rollout"),
    (["env.size=1"], "env.size must be an integer in 2..10"),
    (["env.horizon=0"], "env.horizon must be an integer in 1..100000"),
    (["env.tau=-1"], "env.tau must be a finite number > 0"),
    (["env.move_success=1.5"], "env.move_success must be in [0, 1]"),
    (["env.start_x=99"], "env.start_x must be a cell index in 0..24"),
    (["eval.shard=5/4"], "eval.shard must be null or 'I/N'"),
    (["eval.mode=rollout", "eval.shard=1/2"], "eval.shard needs eval.mode=exact"),
    (["eval.mode=replay"], "eval.mode must be one of ('exact', 'rollout')"),
    (["threads=0"], "threads must be null or an integer >= 1"),
    (["inference=bayes", "inference.emit=median"], "inference.emit must be one of ('mean', 'map')"),
])
def test_bad_config_is_refused_before_any_work(overrides, message):
    cfg = compose_config(*overrides)
    # (Hydra wraps an error raised inside a target in an InstantiationException, message included)
    with pytest.raises((ValueError, InstantiationException)) as err:
        check_config(cfg)
        spec = instantiate(cfg.env)
        inference = instantiate(cfg.inference, _partial_=True)(spec=spec)
        protocol = instantiate(cfg.eval)
        from rp_torchrl.evaluation import check_compatible

        check_compatible(protocol.mode, inference)
    assert message in str(err.value)


# one field end to end in the default suite (a run of train.py each); every field's message is checked
# in-process by tests/test_config_errors.py
@pytest.mark.parametrize("override, message", [
    ("eval.runs=0", "eval.runs must be an integer >= 1; got 0"),
    pytest.param("env.gamma=1.5", "env.gamma must be in [0, 1); got 1.5", marks=pytest.mark.slow),
    pytest.param("eval.shard=0/3", "eval.shard must be null or 'I/N'", marks=pytest.mark.slow)])
def test_a_bad_field_is_one_line_without_a_traceback(tmp_path, override, message):
    proc = train(tmp_path, *TINY, override, check=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert f"config error: {message}" in proc.stderr and "Traceback" not in proc.stderr + proc.stdout
    assert not (tmp_path / "run" / "results.npz").exists()


def test_unknown_algo_and_bad_values_fail_on_the_command_line_without_writing_results(tmp_path):
    proc = train(tmp_path, "algo=adaptpool_9", *TINY, check=False)
    assert proc.returncode != 0 and "adaptpool_0.25" in proc.stderr  # Hydra lists the available options
    proc = train(tmp_path, *TINY, "eval.runs=0", check=False)  # the last override wins
    assert proc.returncode != 0 and "eval.runs must be an integer >= 1" in proc.stderr
    assert not list(tmp_path.rglob("results.npz"))


@pytest.mark.parametrize("module", ["oracle", "fixed", "random"])
def test_modules_that_ignore_x_skip_its_sampling_and_change_nothing(module):
    """The exact mode samples no x episodes for a module whose estimate ignores them; the results are
    those of the full pass (the module's ``observes`` forced on)."""
    from rp_torchrl.inference import FixedInference, OracleInference, RandomInference

    spec, policy = GameSpec(), PoolPolicy.from_grid(1.0, GameSpec())
    make = {"oracle": OracleInference, "fixed": lambda spec: FixedInference(spec, theta=(0.5, -0.5)),
            "random": lambda spec: RandomInference(spec, seed=4)}[module]
    cfg = EvalConfig(type_step=1.0, runs=2, episodes=3)
    quick = make(spec)
    assert quick.observes is False
    full = make(spec)
    full.observes = True
    a, b = (run_protocol(policy, m, spec, cfg, seed=1) for m in (quick, full))
    assert torch.equal(a.thetas, b.thetas) and torch.equal(a.totals, b.totals)


def test_log_spaced_episodes_hold_the_report_episodes():
    from rp_torchrl.evaluation.protocol import log_spaced_episodes

    paper = log_spaced_episodes(1000)
    assert {1, 2, 9, 10, 100, 1000} <= set(paper) and 40 <= len(paper) <= 60 and paper == sorted(set(paper))
    assert log_spaced_episodes(7) == list(range(1, 8)) and log_spaced_episodes(150)[-1] == 150


def test_scoring_a_subset_of_episodes_changes_nothing_else(tmp_path):
    """Scoring episodes 1, 2, 4 of 6 gives those totals exactly as scoring all does, NaN elsewhere, the
    same estimates everywhere; the summary, the figures (heat maps at the last scored episode, 4) and
    the report keep to the scored episodes."""
    from rp_torchrl import report
    from rp_torchrl.evaluation.figures import save_run_figures
    from rp_torchrl.policies.dqn import AdaptDQNPolicy, make_q_network

    spec = GameSpec()
    torch.manual_seed(0)
    policy = AdaptDQNPolicy(make_q_network(spec), spec)  # untrained network: a table that changes with every estimate
    args = dict(type_step=1.0, runs=2, episodes=6)
    full = run_protocol(policy, MCEIRLInference(spec, eta=0.01), spec, EvalConfig(**args), seed=5)
    part = run_protocol(policy, MCEIRLInference(spec, eta=0.01), spec, EvalConfig(**args, score_episodes=[1, 2, 4]),
                        seed=5)
    assert torch.equal(part.thetas, full.thetas) and part.scored_episodes == [1, 2, 4]
    assert torch.equal(part.totals[..., [0, 1, 3]], full.totals[..., [0, 1, 3]])
    assert torch.isnan(part.totals[..., [2, 4, 5]]).all()
    summary = part.summary(episodes=(1, 3, 6))
    assert set(summary["at_episode"]) == {"1"} and summary["scored_episodes"] == 3
    assert set(part.summary(episodes=(3, 6))["at_episode"]) == {"4"}  # none scored: the last scored one
    assert report.reported_episodes(part, (1, 3, 6)) == [1, 4]  # the table adds the heat maps' episode
    assert all(np.isfinite(v) for stats in summary["at_episode"].values() for v in stats.values())
    single = ProtocolResults(types=part.types, totals=part.totals[:, :1], thetas=part.thetas[:, :1],
                             optimal=part.optimal)  # one run: no interval, null (not NaN) in report.json
    for name, res in (("full", full), ("part", part), ("single", single)):
        folder = tmp_path / "sweep" / f"0_{name}"
        res.save(folder)
        (folder / ".hydra").mkdir()
        (folder / ".hydra" / "config.yaml").write_text(f"algo:\n  name: dqn_{name}\n")
        assert len(save_run_figures(res, tmp_path / "figs" / name)) == 6
    text = report.write_report(tmp_path / "sweep", tmp_path / "out", episodes=(1, 3, 6), n_resamples=99).read_text()
    assert "scored a subset of their episodes" in text and "(3 of 6)" in text
    data = json.loads((tmp_path / "out" / "report.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    single_row = next(r for r in data["runs"] if r["label"] == "dqn_single")
    assert single_row["at_episode"]["1"]["regret_worst"]["low"] is None


# ------------------------------------------------------------------ sweeps
# both slow: the failed-job sweep below runs the joblib one with a TensorBoard log per job, in the default suite
@pytest.mark.parametrize("launcher", [pytest.param("joblib", marks=pytest.mark.slow),
                                      pytest.param("submitit_local", marks=pytest.mark.slow)])
def test_a_two_job_sweep_runs_through_the_launcher(tmp_path, launcher):
    train(tmp_path, f"launcher={launcher}", "algo=adaptpool_1,oracle", "logger=tensorboard", *TINY, sweep=True)
    jobs = sorted(p.name for p in (tmp_path / "sweep").iterdir() if (p / "results.npz").exists())
    assert jobs == ["0_adaptpool_1", "1_oracle"]
    # side by side in TensorBoard: each job has its own event files under the sweep
    sweep = tmp_path / "sweep"
    assert {p.relative_to(sweep).parts[0] for p in sweep.rglob("events.out.tfevents.*")} == set(jobs)


@pytest.mark.parametrize("launcher", [pytest.param("basic", marks=pytest.mark.slow), "joblib"])
def test_a_failed_job_does_not_take_the_sweep_down(tmp_path, launcher):
    """One job of the sweep fails (its config is bad): it records why in failed.json, the other job
    still runs to its results (with its own TensorBoard log under the sweep), and the sweep ends with
    exit status 1 and a line naming the failed job."""
    tiny = [t for t in TINY if not t.startswith("eval.runs")]
    proc = train(tmp_path, f"launcher={launcher}", "algo=adaptpool_1", "eval.runs=0,1", "logger=tensorboard", *tiny,
                 sweep=True, check=False)
    sweep = tmp_path / "sweep"
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert (sweep / "1_adaptpool_1" / "results.npz").is_file()
    assert {p.relative_to(sweep).parts[0] for p in sweep.rglob("events.out.tfevents.*")} == {"1_adaptpool_1"}
    failed = json.loads((sweep / "0_adaptpool_1" / "failed.json").read_text())
    assert failed["error"] == "config error: eval.runs must be an integer >= 1; got 0"
    assert "1 job(s) of the sweep failed" in proc.stderr and "0_adaptpool_1: config error" in proc.stderr


# ------------------------------------------------------------------ exact == rollout
def _agree(policy, seed_exact=0, seed_rollout=1):
    spec = GameSpec()
    # 64 runs a type: the totals of an untrained network are heavy-tailed (rare collisions), and with
    # fewer runs the largest of 27 z-scores leaves the normal range for some seeds of a correct env
    cfg = dict(type_step=1.0, runs=64, episodes=3)
    exact = run_protocol(policy, MCEIRLInference(spec, eta=0.01), spec, EvalConfig(**cfg, mode="exact"),
                         seed=seed_exact)
    rollout = run_protocol(policy, MCEIRLInference(spec, eta=0.01), spec, EvalConfig(**cfg, mode="rollout"),
                           seed=seed_rollout)
    # per type and episode: run-means of the two modes, with their standard errors
    a, b = exact.totals.mean(1), rollout.totals.mean(1)
    se = ((exact.totals.var(1) + rollout.totals.var(1)) / cfg["runs"]).sqrt()
    # (a floor on the error: where y never meets x or a fruit both modes give ~0 with ~0 spread)
    z = (a - b) / se.clamp_min(0.05)
    # every (type, episode) within 4.5 standard errors, and the pooled difference within 4
    assert z.abs().max() < 4.5, z
    assert abs(float(z.sum() / z.numel() ** 0.5)) < 4
    return exact, rollout


def test_exact_and_rollout_modes_agree_for_adaptpool():
    _agree(PoolPolicy.from_grid(0.25, GameSpec()))


def test_exact_and_rollout_modes_agree_for_adaptdqn():
    from rp_torchrl.policies.dqn import AdaptDQNPolicy, make_q_network

    torch.manual_seed(0)
    _agree(AdaptDQNPolicy(make_q_network(GameSpec()), GameSpec()))


def test_the_inference_pass_is_shared_through_the_cache(tmp_path):
    """A policy that reads only theta_t gets the same results from the cached inference pass,
    and a second policy on the same protocol reuses it (one cache file)."""
    spec = GameSpec()
    cfg = EvalConfig(type_step=1.0, runs=3, episodes=4)
    pool1, pool025 = PoolPolicy.from_grid(1.0, spec), PoolPolicy.from_grid(0.25, spec)
    live = run_protocol(pool1, MCEIRLInference(spec, eta=0.01), spec, cfg, seed=2)
    cached_1 = run_protocol(pool1, MCEIRLInference(spec, eta=0.01), spec, cfg, seed=2, cache_dir=tmp_path)
    cached_2 = run_protocol(pool025, MCEIRLInference(spec, eta=0.01), spec, cfg, seed=2, cache_dir=tmp_path)
    assert torch.equal(live.thetas, cached_1.thetas) and torch.equal(live.totals, cached_1.totals)
    assert torch.equal(cached_1.thetas, cached_2.thetas)
    assert len(list(tmp_path.glob("inference_pass-*.pt"))) == 1
    # another step size is another inference pass
    run_protocol(pool1, MCEIRLInference(spec, eta=0.02), spec, cfg, seed=2, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("inference_pass-*.pt"))) == 2


def test_a_posterior_policys_pass_is_kept_for_the_point_estimate_policies(tmp_path):
    """adaptpool_risk runs the Bayes pass inside its scoring (it reads the posterior); it leaves the pass's
    estimates in the cache, and a pool on the same protocol then reads them instead of running the pass
    again, with the results of a run that computes its own."""
    from rp_torchrl.inference import BayesInference
    from rp_torchrl.policies import RiskPoolPolicy

    spec = GameSpec()
    cfg = EvalConfig(type_step=1.0, runs=3, episodes=4)
    pool = PoolPolicy.from_grid(1.0, spec)
    live = run_protocol(pool, BayesInference(spec, grid_step=0.5), spec, cfg, seed=1)
    risk = RiskPoolPolicy.from_grids(grid_step=0.5, eps=1.0, spec=spec, cache_dir=tmp_path)
    run_protocol(risk, BayesInference(spec, grid_step=0.5), spec, cfg, seed=1, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("inference_pass-*.pt"))) == 1
    stamp = next(tmp_path.glob("inference_pass-*.pt")).stat().st_mtime_ns
    reused = run_protocol(pool, BayesInference(spec, grid_step=0.5), spec, cfg, seed=1, cache_dir=tmp_path)
    assert next(tmp_path.glob("inference_pass-*.pt")).stat().st_mtime_ns == stamp  # read, not computed again
    assert torch.equal(reused.thetas, live.thetas) and torch.equal(reused.totals, live.totals)


def test_adaptdqn_trains_saves_a_checkpoint_and_evaluates_it_again(tmp_path):
    """A tiny AdaptDQN run leaves checkpoint.pt and training curves; evaluating that checkpoint
    (no training) reproduces the run's test phase exactly."""
    tiny = ["algo=adaptdqn", "algo.train.total_frames=51200", "algo.train.num_envs=256",
            "algo.train.updates_per_batch=4", "logger=tensorboard", *TINY]
    train(tmp_path / "a", *tiny)
    run = tmp_path / "a" / "run"
    assert (run / "checkpoint.pt").is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars = {t for p in run.rglob("events.out.tfevents.*")
               for t in EventAccumulator(str(p.parent)).Reload().Tags()["scalars"]}
    assert {"train/loss", "train/epsilon", "train/lr", "train/env_steps_per_s"} <= scalars
    train(tmp_path / "b", *tiny, f"algo.train.checkpoint={run / 'checkpoint.pt'}")
    a, b = (np.load(tmp_path / x / "run" / "results.npz") for x in ("a", "b"))
    assert np.array_equal(a["totals"], b["totals"]) and np.array_equal(a["thetas"], b["thetas"])
    assert not (tmp_path / "b" / "run" / "checkpoint.pt").exists()  # nothing was trained


def test_logger_csv_writes_its_scalars_and_the_run_succeeds(tmp_path):
    proc = train(tmp_path, "algo=adaptpool_1", "logger=csv", *TINY)
    assert proc.returncode == 0
    assert list((tmp_path / "run").rglob("regret_worst.csv")) and (tmp_path / "run" / "results.npz").is_file()


@pytest.mark.slow  # an optional extra (pip install -e ".[wandb]"); csv and tensorboard stay in the default suite
def test_logger_wandb_runs_offline_through_torchrl_without_an_account(tmp_path):
    proc = train(tmp_path, "algo=adaptpool_1", "logger=wandb", *TINY)
    assert proc.returncode == 0
    runs = list((tmp_path / "run" / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1 and b"eval/regret_worst" in runs[0].read_bytes()  # the evaluation's scalars


@pytest.mark.slow  # four runs of train.py, 25 to 30 s
def test_a_finished_run_is_kept_when_run_again_and_rerun_redoes_it(tmp_path):
    """Running a sweep again into its folder redoes only the jobs that did not finish: a run folder
    that holds a finished run of the same config is kept as it is; rerun=true runs it again; another
    config runs again."""
    args = ("algo=adaptpool_1", "logger=none", *TINY)
    train(tmp_path, *args)
    results = tmp_path / "run" / "results.npz"
    stamp = results.stat().st_mtime_ns
    proc = train(tmp_path, *args)
    assert "finished earlier with this config" in proc.stderr + proc.stdout and results.stat().st_mtime_ns == stamp
    train(tmp_path, *args, "rerun=true")
    assert results.stat().st_mtime_ns != stamp
    stamp = results.stat().st_mtime_ns
    train(tmp_path, *args, "seed=3")
    assert results.stat().st_mtime_ns != stamp
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["algo"] == "adaptpool_1" and run["seed"] == 3 and run["torch"] == torch.__version__
    assert {"git_commit", "torchrl", "tensordict", "device", "threads", "rp_torchrl"} <= set(run)
    saved = (tmp_path / "run" / "run_config.yaml").read_text()
    assert "cache_dir: " + str(tmp_path / "cache") in saved and "${" not in saved  # resolved
