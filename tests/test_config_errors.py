"""Bad input, table-driven: every field a user can set, given a bad value (a wrong type, out of range, an
unknown name, a missing file, an unwritable folder, a huge value), is refused before any work by the
check train.py runs (``build_run``), with a message that names its command-line key and what it allows.

The table must cover every leaf of every composed config (all options of every group): a new field
without a row fails ``test_the_table_covers_every_field``.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from omegaconf import OmegaConf

from rp_torchrl.algos import build_run

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
NOT_A_FOLDER = str(Path(__file__).resolve() / "cache")  # below a file: cannot be made

# key -> (the options that give the field, [bad values], text the message must hold besides the key)
TABLE = {
    "seed": ([], ["x", 1.5, True], "integer"),
    "device": ([], ["tpu", 3], "one of"),
    "progress": ([], ["maybe", 2], "true or false"),
    "rerun": ([], ["maybe"], "true or false"),
    "resume": ([], ["maybe"], "true or false"),
    "threads": ([], [0, "x", True], "integer >= 1"),
    "cache_dir": ([], [NOT_A_FOLDER], "must be a folder"),
    "env.size": ([], [1, 99, "x", 2.5], "integer in 2..10"),
    "env.fruit_cells": ([], ["[4,30]", "[4]", "[a,b]", "[4,4]"], "env.fruit_cells"),
    "env.start_x": ([], [99, -1, "x"], "cell index"),
    "env.start_y": ([], [25, "x"], "cell index"),
    "env.move_success": ([], [1.5, -0.1, "x"], "in [0, 1]"),
    "env.collision_cost": ([], ["x", "inf"], "finite number"),
    "env.proximity_cost": ([], ["x", "nan"], "finite number"),
    "env.partner_reward": ([], ["maybe", 1], "true or false"),
    "env.gamma": ([], [1.0, -0.5, "x"], "in [0, 1)"),
    "env.tau": ([], [0, -1, "x", "inf"], "> 0"),
    "env.horizon": ([], [0, 10**9, "x"], "integer in 1..100000"),
    "eval.type_step": ([], [0.3, 0, "x"], "divides 2"),
    "eval.runs": ([], [0, "x", 2.5, 10**9], "eval.runs"),
    "eval.episodes": ([], [0, "x", 10**9], "eval.episodes"),
    "eval.mode": ([], ["replay"], "one of ('exact', 'rollout')"),
    "eval.score_episodes": ([], ["some", "[0]", "[1,1000000]"], "one of ('all', 'log')"),
    "eval.shard": ([], ["5/4", "0/3", "x"], "I/N"),
    "eval.checkpoint_every": ([], [0, "x"], "integer >= 1"),
    "inference.eta": (["inference=mce_irl"], [0, -1, "x", "inf"], "inference.eta"),
    "inference.grid_step": (["inference=bayes"], [0.3, "x"], "divides 2"),
    "inference.grid_points": (["inference=bayes"], ["[[2.0,0.0]]", "x"], "inference.grid_points"),
    "inference.emit": (["inference=bayes"], ["median"], "one of ('mean', 'map')"),
    "inference.update_every": (["inference=bayes"], ["sometimes"], "inference.update_every"),
    "inference.theta": (["inference=fixed"], ["[2.0,0.0]", "x"], "inference.theta"),
    "inference.seed": (["inference=random"], ["x", 1.5], "inference.seed"),
    "logger.backend": ([], ["wandb2"], "one of"),
    "logger.offline": (["logger=wandb"], ["maybe"], "true or false"),
    "algo.eps": (["algo=adaptpool"], [0.3, 0, "x"], "divides 2"),
    "algo.rule": (["algo=adaptpool_risk"], ["median"], "one of ('risk', 'minimax')"),
    "inference.posterior": (["inference=bayes_tau"], ["both"], "one of ('theta', 'joint')"),
    "algo.level": (["algo=adaptpool_minimax"], [0, 1.5, "x"], "(0, 1]"),
    "algo.update_every": (["algo=adaptpool_risk"], ["sometimes"], "one of ('episode', 'step')"),
    "algo.train.criterion": (["algo=fixedmm"], ["median"], "one of"),
    "algo.train.candidate_step": (["algo=fixedmm"], [0.3], "divides 2"),
    "algo.train.type_step": (["algo=fixedbest"], [0.3], "divides 2"),
    "algo.train.target": (["algo=adaptdqn"], ["sarsa"], "one of ('qstar', 'td')"),
    "algo.train.checkpoint": (["algo=adaptdqn"], ["/no/such/checkpoint.pt"], "existing checkpoint file"),
    "algo.train.resume": (["algo=adaptdqn"], [True, "maybe"], "algo.train.resume"),
    "algo.train.checkpoint_every": (["algo=adaptdqn"], [7, 0, "x"], "multiple of 20"),
    "algo.train.total_frames": (["algo=adaptdqn"], [0, "x"], "integer >= 1"),
    "algo.train.num_envs": (["algo=adaptdqn"], [0, "x"], "integer >= 1"),
    "algo.train.steps_per_batch": (["algo=adaptdqn"], [0, "x"], "integer >= 1"),
    "algo.train.updates_per_batch": (["algo=adaptdqn"], [0], "integer >= 1"),
    "algo.train.minibatch_size": (["algo=adaptdqn"], [0], "integer >= 1"),
    "algo.train.lr": (["algo=adaptdqn"], [0, -1, "x"], "number"),
    "algo.train.lr_final": (["algo=adaptdqn"], [1.0, -1], "algo.train.lr_final"),
    "algo.train.exploration_init": (["algo=adaptdqn"], [2.0, "x"], "algo.train.exploration_init"),
    "algo.train.exploration_end": (["algo=adaptdqn"], [-0.5], "algo.train.exploration_end"),
    "algo.train.train_grid_step": (["algo=adaptdqn"], [0.3], "divides 2"),
    "algo.train.target_scale": (["algo=adaptdqn"], [0, -1, "x"], "algo.train.target_scale"),
    "algo.train.replay_size": (["algo=adaptdqn"], [0], "integer >= 1"),
    "algo.train.target_update_tau": (["algo=adaptdqn"], [0, 2], "(0, 1]"),
    "algo.train.num_threads": (["algo=adaptdqn"], [0, "x"], "algo.train.num_threads"),
}
# Fields that are not a user's input: Hydra's targets, and names and links composed from other fields.
NOT_INPUT = {"_target_", "algo.name", "algo.train.eps", "algo.train.rule", "algo.train.level",
             "algo.train.update_every", "algo.train.grid_step", "algo.train.grid_points", "algo.train.posterior",
             "algo.train.taus", "algo.train.tau_min", "algo.train.tau_max", "algo.train.tau_count", "logger.project"}
# Every field of the partner and bayes_tau groups lives in their own table (tests/test_partners.py).
OTHER_TABLES = ("partner.", "inference.tau", "inference.taus", "inference.hazard")


def compose_config(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def leaves(node, prefix=""):
    if isinstance(node, dict):
        for key, value in node.items():
            yield from leaves(value, f"{prefix}{key}.")
    else:
        yield prefix[:-1]


def test_the_table_covers_every_field():
    fields = set()
    for group in (p for p in CONF.iterdir() if p.is_dir() and p.name != "launcher"):
        for option in group.glob("*.yaml"):
            cfg = compose_config(f"{group.name}={option.stem}")
            fields |= set(leaves(OmegaConf.to_container(cfg, resolve=False)))
    fields = {f for f in fields if f.split(".")[-1] != "_target_" and f not in NOT_INPUT
              and not f.startswith(OTHER_TABLES)}
    assert fields - TABLE.keys() == set(), "fields without a row in TABLE"
    assert TABLE.keys() - fields == set(), "rows for fields no config has"


def _override(key: str, value) -> str:
    return f"{key}={value!r}" if isinstance(value, str) and not value.startswith("[") else f"{key}={value}"


CASES = [(key, value, needs, allowed) for key, (needs, values, allowed) in TABLE.items() for value in values]


@pytest.mark.parametrize("key, value, needs, allowed", CASES, ids=[f"{k}={v}" for k, v, _, _ in CASES])
def test_a_bad_value_is_refused_naming_its_key(key, value, needs, allowed, tmp_path, monkeypatch):
    monkeypatch.setenv("RP_TORCHRL_CACHE", str(tmp_path / "cache"))
    cfg = compose_config(*needs, _override(key, value))
    with pytest.raises((ValueError, TypeError, InstantiationException)) as error:
        build_run(cfg)
    cause = error.value
    while isinstance(cause, InstantiationException) and cause.__cause__ is not None:
        cause = cause.__cause__
    message = str(cause)
    assert key.replace("algo.train.resume", "resume") in message and allowed in message, message
    assert "\n" not in message.strip(), message  # one paragraph
    assert not (tmp_path / "cache").exists()  # nothing was computed


def test_a_bad_field_on_the_command_line_touches_no_other_run(tmp_path):
    """A bad field fails in the process as a user meets it: one line, exit status 2, no traceback, and the
    finished run in the same outputs tree is left as it was."""
    env = {**os.environ, "RP_TORCHRL_CACHE": str(tmp_path / "cache")}
    other = tmp_path / "other"
    other.mkdir()
    (other / "results.npz").write_bytes(b"a finished run's results")
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "algo=adaptdqn", "algo.train.lr=-1",
                           f"hydra.run.dir={tmp_path / 'run'}"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1].startswith("config error: need algo.train.lr a number > 0")
    assert "Traceback" not in proc.stderr + proc.stdout
    assert (other / "results.npz").read_bytes() == b"a finished run's results"
    assert not (tmp_path / "cache").exists() and not (tmp_path / "run" / "results.npz").exists()
