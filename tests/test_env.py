"""GatheringEnv and ThetaTransform: specs, sampling against the exact model, resets, seeding, errors."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rp_torchrl.envs import GatheringEnv, GridTheta, ThetaTransform, UniformTheta
from rp_torchrl.game import GameSpec, episode_return, gathering_mdp, soft_bellman_policy, theta_grid
from rp_torchrl.inference import FixedInference, OracleInference
from rp_torchrl.policies import BestResponsePolicy

SPEC = GameSpec()


@pytest.mark.parametrize("batch", [1, 64])
def test_env_specs(batch):
    check_env_specs(GatheringEnv(batch_size=batch, seed=0))
    check_env_specs(TransformedEnv(GatheringEnv(batch_size=batch, seed=0), ThetaTransform(OracleInference())))


def test_observation_layout():
    env = GatheringEnv(batch_size=16, seed=0)
    td = env.rollout(30, break_when_any_done=False)
    obs, x, y = td["observation"], td["x_cell"], td["y_cell"]
    assert obs.shape == (16, 30, 50)
    assert torch.equal(obs[..., :25].argmax(-1), x) and torch.equal(obs[..., 25:].argmax(-1), y)
    assert torch.equal(obs.sum(-1), torch.full((16, 30), 2.0))
    assert (x[:, 0] == SPEC.start_x).all() and (y[:, 0] == SPEC.start_y).all()
    assert (td["x_action"][:, 0] == -1).all()  # nothing observed yet at a reset
    # the next observation's cells are the next step's cells
    assert torch.equal(td["next", "x_cell"][:, :-1], x[:, 1:])
    # reward is R(s_t) of the state before the move
    R = env.reward_table
    assert torch.allclose(td["next", "reward"][..., 0].double(), R[torch.arange(16)[:, None], x, y].double(), atol=1e-6)


def test_truncation_after_the_horizon():
    env = GatheringEnv(batch_size=4, seed=1)
    td = env.rollout(SPEC.horizon, break_when_any_done=False)
    done, trunc, term = td["next", "done"][..., 0], td["next", "truncated"][..., 0], td["next", "terminated"][..., 0]
    assert not done[:, :-1].any() and done[:, -1].all()
    assert torch.equal(done, trunc) and not term.any()


@pytest.mark.parametrize("which", ["best_response", "uniform"])
def test_sampled_totals_match_the_exact_episode_return(which):
    """Mean total reward of sampled episodes = G of docs/game.md, within 4 standard errors."""
    thetas = torch.tensor([[1.0, -1.0], [-0.5, 0.8], [0.2, 0.2]], dtype=torch.float64)
    n = 400
    env = GatheringEnv(batch_size=3 * n, theta=thetas.repeat_interleave(n, 0), seed=7)
    policy = BestResponsePolicy(theta_key="theta") if which == "best_response" else None
    td = env.rollout(SPEC.horizon, policy, break_when_any_done=False)
    totals = td["next", "reward"].sum((1, 2)).double().reshape(3, n)
    mdp = gathering_mdp(thetas, SPEC)
    if which == "best_response":
        table = BestResponsePolicy().action_table(thetas)
    else:
        table = torch.full((3, 625, 5), 0.2, dtype=torch.float64)
    G = episode_return(mdp, table, SPEC.horizon)
    stderr = totals.std(1) / n**0.5
    assert ((totals.mean(1) - G).abs() < 4 * stderr).all(), (totals.mean(1), G, stderr)


def test_partner_moves_by_its_soft_bellman_policy():
    theta = torch.tensor([0.9, -0.3], dtype=torch.float64)
    env = GatheringEnv(batch_size=20000, theta=theta, seed=3)
    td = env.rollout(1, break_when_any_done=False)
    freq = torch.bincount(td["next", "x_action"][:, 0], minlength=5).double() / 20000
    pi = soft_bellman_policy(theta[None], SPEC).policy[0, SPEC.start_x]
    assert (freq - pi).abs().max() < 4 * (pi * (1 - pi) / 20000).sqrt().max() + 1e-3


def test_seeding_makes_rollouts_reproducible():
    def run(seed):
        env = GatheringEnv(batch_size=8, seed=seed)  # random types, random y actions: all from the env's seed
        return env.rollout(600, break_when_any_done=False)

    a, b, c = run(5), run(5), run(6)
    for key in ["x_cell", "y_cell", "action", "theta"]:
        assert torch.equal(a[key], b[key])
    assert not torch.equal(a["x_cell"], c["x_cell"])
    env = GatheringEnv(batch_size=8, seed=0)
    first = env.rollout(100, break_when_any_done=False)
    env.set_seed(5)
    again = env.rollout(600, break_when_any_done=False)
    assert torch.equal(again["x_cell"], a["x_cell"]) and not torch.equal(first["x_cell"], a["x_cell"][:, :100])


def test_partial_reset_restarts_only_the_masked_rows():
    env = GatheringEnv(batch_size=6, theta=torch.tensor([0.5, 0.5]), seed=0)
    td = env.rollout(50, break_when_any_done=False)
    x_before, y_before = env._x.clone(), env._y.clone()
    t_before = env._t.clone()
    mask = torch.tensor([True, False, True, False, False, True])
    out = env.reset(TensorDict({"_reset": mask[:, None]}, batch_size=[6]))
    assert (env._x[mask] == SPEC.start_x).all() and (env._y[mask] == SPEC.start_y).all()
    assert torch.equal(env._x[~mask], x_before[~mask]) and torch.equal(env._y[~mask], y_before[~mask])
    assert (env._t[mask] == 0).all() and torch.equal(env._t[~mask], t_before[~mask])
    assert not out["new_partner"].any()  # same fixed partner, new episode
    assert torch.equal(env.theta, torch.full((6, 2), 0.5, dtype=torch.float64))
    assert td["x_cell"].shape == (6, 50)


def test_partial_reset_with_a_sampler_draws_new_types_for_masked_rows_only():
    env = GatheringEnv(batch_size=6, theta_sampler=GridTheta(0.25), seed=0)
    env.reset()
    before = env.theta
    grid = theta_grid(0.25)
    assert all((grid == row).all(-1).any() for row in before)
    mask = torch.tensor([True, True, False, False, True, False])
    out = env.reset(TensorDict({"_reset": mask[:, None]}, batch_size=[6]))
    assert torch.equal(env.theta[~mask], before[~mask])
    assert torch.equal(out["new_partner"][:, 0], mask)


def test_theta_given_at_construction_and_at_reset():
    env = GatheringEnv(batch_size=3, theta=[[1.0, -1.0], [0.0, 0.5], [-1.0, 1.0]], seed=0)
    td = env.reset()
    assert td["theta"].tolist() == [[1.0, -1.0], [0.0, 0.5], [-1.0, 1.0]] and td["new_partner"].all()
    new = torch.tensor([[0.25, 0.25]] * 3, dtype=torch.float64)
    mask = torch.tensor([False, True, False])
    env.reset(TensorDict({"theta": new, "_reset": mask[:, None]}, batch_size=[3]), set_state=True)
    assert env.theta.tolist() == [[1.0, -1.0], [0.25, 0.25], [-1.0, 1.0]]
    # through a TransformedEnv too (theta is a state entry, so it reaches the base env)
    tenv = TransformedEnv(GatheringEnv(batch_size=2, seed=0), ThetaTransform(OracleInference()))
    out = tenv.reset(TensorDict({"theta": new[:2]}, batch_size=[2]), set_state=True)
    assert torch.allclose(out["theta_t"].double(), new[:2])


def test_sampler_draws_inside_theta():
    theta = UniformTheta()(1000, torch.Generator().manual_seed(0))
    assert theta.shape == (1000, 2) and (theta.abs() <= 1).all() and theta.std(0).min() > 0.5


@pytest.mark.parametrize("kwargs, match", [
    ({"batch_size": 0}, "batch_size must be an integer >= 1"),
    ({"batch_size": (2, 3)}, "batch_size must be one integer"),
    ({"batch_size": 2, "theta": [[0.0, 0.0]] * 3}, r"theta must have shape \(2,\) or \(batch_size, 2\)"),
    ({"batch_size": 2, "theta": [1.0, 2.0]}, r"theta must lie in Theta"),
    ({"batch_size": 2, "theta": [1.0, 0.0, 0.0]}, r"theta must have shape \(\.\.\., 2\)"),
])
def test_bad_env_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GatheringEnv(**kwargs)


def test_bad_actions_and_reset_types_are_refused():
    env = GatheringEnv(batch_size=2, seed=0)
    td = env.reset()
    for bad in ([0, 5], [-1, 0]):
        td["action"] = torch.tensor(bad)
        with pytest.raises(ValueError, match=r"action must be in 0\.\.4"):
            env.step(td)
    with pytest.raises(ValueError, match=r"theta must lie in Theta"):
        env.reset(TensorDict({"theta": torch.tensor([[3.0, 0.0]] * 2, dtype=torch.float64)}, [2]), set_state=True)


def test_theta_transform_appends_theta_t():
    env = TransformedEnv(GatheringEnv(batch_size=5, seed=0), ThetaTransform(OracleInference()))
    td = env.rollout(1200, break_when_any_done=False)
    assert td["observation_aug"].shape == (5, 1200, 52)
    assert torch.equal(td["observation_aug"][..., :50], td["observation"])
    assert torch.equal(td["observation_aug"][..., 50:], td["theta_t"])
    # the oracle follows the partner across the sampler's new types
    torch.testing.assert_close(td["theta_t"].double(), td["theta"], rtol=0, atol=1e-7)
    fixed = TransformedEnv(GatheringEnv(batch_size=5, seed=0), ThetaTransform(FixedInference(theta=(0.3, -0.2))))
    out = fixed.rollout(3, break_when_any_done=False)
    assert torch.allclose(out["theta_t"], torch.tensor([0.3, -0.2]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_env_on_cuda():
    env = TransformedEnv(GatheringEnv(batch_size=64, seed=0, device="cuda"), ThetaTransform(OracleInference()))
    check_env_specs(env)
    td = env.rollout(600, BestResponsePolicy(theta_key="theta"), break_when_any_done=False)
    assert td.device.type == "cuda" and td["next", "done"].sum() == 64


def test_pool_policy_in_the_pipeline_picks_as_the_nearest_point_search():
    """The pool's memoised pick (theta_t changes only between episodes) gives, at every step of a
    pipeline over several episodes, exactly the actions of a fresh nearest-point search."""
    from rp_torchrl.inference import MCEIRLInference
    from rp_torchrl.policies import PoolPolicy
    from rp_torchrl.policies.pool import nearest_grid_index

    spec = GameSpec(horizon=15)
    policy = PoolPolicy.from_grid(0.5, spec)
    theta = theta_grid(0.5)[torch.arange(32) % 25]  # fixed partners: the estimate carries over episodes
    env = TransformedEnv(GatheringEnv(spec, batch_size=32, theta=theta, seed=0),
                         ThetaTransform(MCEIRLInference(spec, eta=0.5)))
    td = env.reset()
    seen = set()
    for _ in range(4 * spec.horizon):
        td = policy(td)
        theta_t = td["theta_t"]
        seen.add(tuple(theta_t[0].tolist()))
        expected = policy.tables[nearest_grid_index(theta_t, policy.points), td["x_cell"] * 25 + td["y_cell"]]
        assert torch.equal(td["action"], expected)
        _, td = env.step_and_maybe_reset(td)
    assert len(seen) > 1  # the estimate did move between episodes
