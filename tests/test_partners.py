"""Partner models beyond the inference's model (docs/partners.md): x's tables, how the sampler, the env
and the evaluator read them, the (theta, tau) posterior, replay files and the config checks."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from scipy.stats import chi2

from rp_torchrl.envs import GatheringEnv
from rp_torchrl.evaluation import EvalConfig, run_protocol
from rp_torchrl.evaluation.results import merge_shards
from rp_torchrl.game import GameSpec, episode_return, soft_bellman_policy, theta_grid
from rp_torchrl.game.partners import (EpsilonOptimalPartner, OffGridPartner, ReplayPartner,
                                      SoftBellmanPartner, SwitchingPartner, empirical_policy, load_replay,
                                      optimal_single_agent_policy, partner_optimal_values, population_mdps,
                                      save_replay)
from rp_torchrl.game.sampling import PartnerSampler
from rp_torchrl.game.tables import optimal_values
from rp_torchrl.inference import BayesInference, FixedInference, MCEIRLInference, inference_pass
from rp_torchrl.inference.base import TypeInference
from rp_torchrl.inference.bayes_tau import BayesTauInference, tau_grid
from rp_torchrl.inference.run import population_episodes, streamed_episodes
from rp_torchrl.policies import PoolPolicy
from rp_torchrl.policies.risk import RiskPoolPolicy, g_regret_table, pick_min_rows
from rp_torchrl.run import check_partner

ROOT = Path(__file__).resolve().parents[1]
SPEC = GameSpec()
MODELS = {
    "soft_bellman": SoftBellmanPartner(),
    "soft_bellman_0.3": SoftBellmanPartner(tau=0.3),
    "soft_bellman_10": SoftBellmanPartner(tau=10.0),
    "epsilon_optimal": EpsilonOptimalPartner(epsilon=0.3),
    "epsilon_optimal_0": EpsilonOptimalPartner(epsilon=0.0),
    "off_grid": OffGridPartner(seed=3),
    "switching": SwitchingPartner(switch_episode=3, seed=1),
    "switching_hazard": SwitchingPartner(hazard=0.4, seed=1),
}


def _population(model, step=1.0, runs=2, episodes=6):
    return model.population(theta_grid(step), SPEC, runs=runs, episodes=episodes)


# ------------------------------------------------------------------ the tables
@pytest.mark.parametrize("name", [*MODELS, "replay"])
def test_every_partner_table_is_a_policy(name):
    population = ReplayPartner().population(theta_grid(2.0), SPEC, runs=1, episodes=3) if name == "replay" else \
        _population(MODELS[name])
    policies = population.policies
    assert policies.shape[1:] == (SPEC.num_cells, 5) and (policies >= 0).all()
    ones = torch.ones(policies.shape[:2], dtype=torch.float64)
    torch.testing.assert_close(policies.sum(-1), ones, rtol=0, atol=1e-12)
    assert population.types.shape == (len(population.first), 2)
    assert population.is_model == (name == "soft_bellman")


def test_epsilon_optimal_is_greedy_in_x_own_q_with_the_tie_rule():
    theta = torch.tensor([[1.0, -1.0], [0.0, 0.0]])
    greedy = optimal_single_agent_policy(theta, SPEC)  # (2, C)
    assert int(greedy[0, SPEC.fruit_cells[0]]) == 0  # on its fruit (a corner) "up" is blocked like "stay": the lowest
    assert int(greedy[0, 3]) == 3  # beside it (cell 3), x steps right onto it
    assert (greedy[1] == 0).all()  # every action ties at theta = 0: the lowest one
    policy = EpsilonOptimalPartner(epsilon=0.2).policies(theta, SPEC)
    assert policy[0, 3, 3].item() == pytest.approx(0.8 + 0.04) and policy[0, 3, 0].item() == pytest.approx(0.04)


def _chi_square_p(cells: torch.Tensor, actions: torch.Tensor, table: torch.Tensor) -> float:
    """p-value of the (cell, action) counts of one table's episodes against the table (cells visited
    >= 20 times, actions of probability > 0); asserts no zero-probability action was drawn."""
    C = table.shape[0]
    pair = cells.reshape(-1).long() * 5 + actions.reshape(-1).long()
    counts = torch.zeros(C * 5, dtype=torch.float64).index_add_(0, pair, torch.ones(len(pair), dtype=torch.float64))
    counts = counts.view(C, 5)
    assert (counts[table == 0] == 0).all(), "an action of probability 0 was drawn"
    visits = counts.sum(-1, keepdim=True)
    expected = visits * table
    use = (visits >= 20) & (table > 0)
    stat = ((counts - expected) ** 2 / expected.clamp_min(1e-300))[use].sum().item()
    dof = int(use.sum() - (use.any(-1)).sum())
    return float(chi2.sf(stat, max(dof, 1)))


@pytest.mark.parametrize("name", list(MODELS))
def test_sampled_actions_match_the_table(name):
    """x's episodes from population_episodes (the exact mode's draw): per bank table, the (cell, action)
    counts agree with the table (chi-square, fixed seed, p > 1e-4)."""
    population = _population(MODELS[name], step=2.0, runs=4, episodes=6)
    draw = population_episodes(population, SPEC, type_keys=torch.arange(4), runs=4, seed=5)
    cells, actions = draw(0, 6)  # (16, 6, T)
    bank = population.bank_index(0, 6, runs=4)  # (16, 6)
    for m in torch.unique(bank).tolist():
        chosen = bank == m
        assert _chi_square_p(cells[chosen], actions[chosen], population.policies[m]) > 1e-4, m


def test_the_env_moves_x_by_the_population_and_swaps_the_table_at_the_switch():
    population = _population(SwitchingPartner(switch_episode=2, seed=0), step=2.0, runs=8, episodes=3)
    B = 4 * 8
    env = GatheringEnv(SPEC, batch_size=B, seed=0, partner=population)
    td = env.reset()
    assert td["new_partner"].all()
    first = population.bank_index(0, 1, 8)[:, 0]
    torch.testing.assert_close(td["theta"], population.thetas[first].to(td["theta"]))
    cells, actions, thetas, fresh = [], [], [], []
    for _ in range(2 * SPEC.horizon):  # two episodes, y standing still
        td["action"] = torch.full((B,), 4)
        cell = td["x_cell"].clone()
        td, nxt = env.step_and_maybe_reset(td)
        cells.append(cell)
        actions.append(td["next", "x_action"].clone())
        thetas.append(td["theta"].clone())
        fresh.append(nxt["new_partner"].reshape(-1).clone())
        td = nxt
    cells, actions = torch.stack(cells, 1), torch.stack(actions, 1)  # (B, 2T)
    assert not torch.stack(fresh[:-1]).any()  # the switch is not a new partner for the inference
    second = population.bank_index(1, 1, 8)[:, 0]
    torch.testing.assert_close(nxt["theta"], population.thetas[second].to(nxt["theta"]))  # the second episode's type
    T = SPEC.horizon
    for episode, bank in ((0, first), (1, second)):
        for m in torch.unique(bank).tolist():
            rows = bank == m
            part = slice(episode * T, (episode + 1) * T)
            assert _chi_square_p(cells[rows, part], actions[rows, part], population.policies[m]) > 1e-4, (episode, m)


# ------------------------------------------------------------------ the default is today's x
TINY = dict(type_step=1.0, runs=2, episodes=4)


@pytest.mark.parametrize("mode", ["exact", "rollout"])
def test_soft_bellman_at_tau_1_reproduces_the_protocol_exactly(mode):
    policy = PoolPolicy.from_grid(0.5, SPEC)
    cfg = EvalConfig(**TINY, mode=mode)
    runs = [run_protocol(policy, BayesInference(SPEC, grid_step=0.5), SPEC, cfg, seed=2, partner=partner)
            for partner in (None, SoftBellmanPartner(), SoftBellmanPartner(tau=1.0))]
    for other in runs[1:]:
        for name in ("types", "totals", "thetas", "optimal"):
            assert torch.equal(getattr(runs[0], name), getattr(other, name)), name
    if mode == "exact":  # the estimates are those of the former draw: PartnerSampler of the soft-Bellman policies
        grid = theta_grid(1.0)
        draw = streamed_episodes(PartnerSampler(soft_bellman_policy(grid, SPEC).policy, SPEC),
                                 torch.arange(9).repeat_interleave(2), type_keys=torch.arange(9), runs=2, seed=2)
        former = inference_pass({"b": BayesInference(SPEC, grid_step=0.5)}, rows=18, episodes=4, draw=draw,
                                per_draw=4)["b"][:, :4]
        assert torch.equal(former.reshape(9, 2, 4, 2), runs[0].thetas)
        assert torch.equal(runs[0].optimal, optimal_values(grid, SPEC, "G"))


def test_the_general_path_gives_the_model_path_s_numbers():
    """x's true tables through the non-model path (true MDPs, best responses solved for the population)
    agree with the model's cached tables when the tables are the model's."""

    @dataclasses.dataclass(frozen=True)
    class NotTheModel(SoftBellmanPartner):
        def is_model(self, spec):
            return False

    policy = PoolPolicy.from_grid(0.5, SPEC)
    a, b = (run_protocol(policy, MCEIRLInference(SPEC, eta=0.01), SPEC, EvalConfig(**TINY), seed=1, partner=p)
            for p in (None, NotTheModel()))
    assert torch.equal(a.thetas, b.thetas)
    torch.testing.assert_close(a.totals, b.totals, rtol=0, atol=1e-8)
    torch.testing.assert_close(a.optimal, b.optimal, rtol=0, atol=1e-8)


def test_the_regret_is_against_the_best_response_to_the_true_table():
    """An epsilon-optimal x changes the optimum: G* is that of pi* in y's MDP built from x's true table."""
    population = _population(EpsilonOptimalPartner(epsilon=0.3))
    true_optimum = partner_optimal_values(population, SPEC)
    model_optimum = optimal_values(theta_grid(1.0), SPEC, "G")
    assert (true_optimum - model_optimum).abs().max() > 1.0
    res = run_protocol(PoolPolicy.from_grid(1.0, SPEC), FixedInference(SPEC), SPEC, EvalConfig(**TINY), seed=0,
                       partner=EpsilonOptimalPartner(epsilon=0.3))
    torch.testing.assert_close(res.optimal, true_optimum)
    assert (res.regret > -1e-6).all()  # nothing beats the best response to the true x (up to G vs J)


def test_exact_and_rollout_agree_for_an_off_model_partner():
    """epsilon-optimal x (0.3), a fixed pool pick: the exact totals (y's MDP from x's true table) and the
    rollouts (the env moving x by the same table) agree within Monte-Carlo error."""
    partner, policy = EpsilonOptimalPartner(epsilon=0.3), PoolPolicy.from_grid(1.0, SPEC)
    cfg = dict(type_step=1.0, runs=48, episodes=1)
    exact, rollout = (run_protocol(policy, FixedInference(SPEC, theta=(0.5, -0.5)), SPEC, EvalConfig(**cfg, mode=m),
                                   seed=s, partner=partner) for m, s in (("exact", 0), ("rollout", 1)))
    torch.testing.assert_close(exact.optimal, rollout.optimal)
    a, b = exact.totals.mean(1), rollout.totals.mean(1)  # (K, E); the exact totals have no spread here
    se = (rollout.totals.var(1) / cfg["runs"]).sqrt().clamp_min(0.05)
    z = (a - b) / se
    assert z.abs().max() < 4.5, z
    assert abs(float(z.sum() / z.numel() ** 0.5)) < 4


def test_off_grid_draws_are_fixed_and_their_shards_merge_into_the_whole_run():
    partner = OffGridPartner(seed=4)
    types = _population(partner, step=0.5).types
    assert torch.equal(types, _population(partner, step=0.5).types)
    assert not torch.isin(types, theta_grid(0.1)).all()  # off the grid
    policy, small = PoolPolicy.from_grid(0.5, SPEC), dict(type_step=0.5, runs=2, episodes=3)
    def run(shard=None):
        return run_protocol(policy, BayesInference(SPEC, grid_step=0.5), SPEC, EvalConfig(**small, shard=shard), seed=1,
                            partner=partner)

    whole, parts = run(), [run(f"{i}/2") for i in (1, 2)]
    merged, _ = merge_shards(parts)
    torch.testing.assert_close(whole.types, types)
    for name in ("types", "totals", "thetas", "optimal"):
        assert torch.equal(getattr(merged, name), getattr(whole, name)), name


def test_another_partner_is_another_inference_pass_in_the_cache(tmp_path):
    policy, cfg = PoolPolicy.from_grid(1.0, SPEC), EvalConfig(**TINY)
    runs = {name: run_protocol(policy, BayesInference(SPEC, grid_step=0.5), SPEC, cfg, seed=0, cache_dir=tmp_path,
                               partner=p) for name, p in (("model", None), ("eps", EpsilonOptimalPartner(epsilon=0.3)))}
    assert len(list(tmp_path.glob("inference_pass-*.pt"))) == 2
    assert not torch.equal(runs["model"].thetas, runs["eps"].thetas)


# ------------------------------------------------------------------ switching: scored per segment
def test_switching_partners_are_scored_per_segment():
    partner = SwitchingPartner(switch_episode=3, seed=2)
    population = _population(partner, runs=2, episodes=5)
    module = BayesTauInference(SPEC, grid_step=1.0, taus=[1.0], hazard=0.2)
    pool = PoolPolicy.from_grid(1.0, SPEC)
    res = run_protocol(pool, module, SPEC, EvalConfig(type_step=1.0, runs=2, episodes=5), partner=partner)
    optimum = partner_optimal_values(population, SPEC)
    bank = population.bank_index(0, 5, 2).view(9, 2, 5)
    torch.testing.assert_close(res.optimal, optimum[bank])
    torch.testing.assert_close(res.truth, population.thetas[bank])
    assert (bank[..., :2] != bank[..., 2:3]).all() and (bank[..., 2:] == bank[..., 2:3]).all()  # one switch, at 3
    torch.testing.assert_close(res.regret, optimum[bank] - res.totals)
    torch.testing.assert_close(res.inference_error, (res.thetas - population.thetas[bank]).norm(dim=-1))


def test_a_switching_partner_is_scored_at_the_table_x_plays_in_each_episode(tmp_path):
    """Every total is G of the table y played, at the MDP of x's table in that episode: checked against
    the exact solver row by row (a constant estimate, so y's table is the same in every episode); the
    per-episode optimum and truth survive results.npz."""
    partner = SwitchingPartner(switch_episode=2, seed=4)
    population = _population(partner, runs=2, episodes=4)
    pool = PoolPolicy.from_grid(1.0, SPEC)
    res = run_protocol(pool, FixedInference(SPEC, theta=(0.5, -0.5)), SPEC,
                       EvalConfig(type_step=1.0, runs=2, episodes=4), partner=partner)
    table = pool.episode_tables(TensorDict(theta_t=torch.tensor([[0.5, -0.5]]), batch_size=[1]))  # (1, S)
    bank = population.bank_index(0, 4, 2).view(9, 2, 4)
    mdps = population_mdps(population, SPEC)
    expected = episode_return(mdps.select(bank.reshape(-1)), table.expand(bank.numel(), -1), SPEC.horizon)
    torch.testing.assert_close(res.totals, expected.view(9, 2, 4).to(res.totals.dtype), rtol=0, atol=1e-9)
    res.save(tmp_path)
    saved = type(res).load(tmp_path)
    torch.testing.assert_close(saved.truth, res.truth, rtol=0, atol=1e-6)
    assert torch.equal(saved.optimal, res.optimal)


def test_geometric_switch_times_have_the_hazard_s_law():
    runs, hazard = 400, 0.25
    population = SwitchingPartner(hazard=hazard, seed=0).population(theta_grid(2.0), SPEC, runs=runs, episodes=10)
    switch = population.switch.reshape(-1).double()  # 0-based first episode of the new type: 1 + Geometric - 1
    assert switch.min() >= 1 and abs(float(switch.mean()) - 1 / hazard) < 0.35
    assert (population.after != population.first[:, None]).all()


# ------------------------------------------------------------------ the (theta, tau) posterior
def _episodes(policy: torch.Tensor, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    cells, actions = PartnerSampler(policy, SPEC).sample(torch.zeros(n, dtype=torch.long),
                                                         torch.Generator().manual_seed(seed))
    return cells[None], actions[None]  # (1, n, T)


def _joint_after(theta, tau, episodes=20):
    module = BayesTauInference(SPEC, grid_step=0.5, taus=[0.3, 1.0, 3.0])
    truth = torch.tensor([theta], dtype=torch.float64)
    cells, actions = _episodes(SoftBellmanPartner(tau=tau).policies(truth, SPEC), episodes, seed=0)
    state, estimates, posterior = module.run_episodes(module.init_state(1), cells, actions, with_posterior=True)
    k = int(((module.grid - truth) ** 2).sum(-1).argmin())
    return module, state, estimates, posterior, k, module.taus.tolist().index(tau)


@pytest.mark.parametrize("theta, tau", [((-0.5, -1.0), 0.3), ((-1.0, -0.5), 1.0), ((0.5, -0.5), 3.0),
                                        ((-0.5, 1.0), 3.0)])
def test_the_joint_posterior_concentrates_on_the_true_pair(theta, tau):
    """Identifiable pairs (x's episodes reveal both values, and no scaled copy (c theta, c tau) lies on the
    joint grid), 20 episodes: the joint posterior holds > 0.9 at the true pair, the estimate is near theta."""
    module, state, estimates, posterior, k, j = _joint_after(theta, tau)
    joint = module.joint_posterior(state)[0]  # (K, L)
    assert joint[k, j] > 0.9
    assert (estimates[0, -1] - torch.tensor(theta, dtype=torch.float64)).norm() < 0.05
    torch.testing.assert_close(posterior[0, -1], joint.sum(-1))
    torch.testing.assert_close(module.tau_posterior(state)[0], joint.sum(0))


@pytest.mark.parametrize("theta, tau", [((1.0, -0.5), 0.3), ((0.5, 1.0), 0.3), ((1.0, 0.5), 1.0)])
def test_tau_is_identified_even_where_theta_is_not(theta, tau):
    """x that settles on one fruit never shows its value of the other (docs/partners.md): the theta marginal
    spreads over that component, but the tau marginal still concentrates on the true temperature."""
    module, state, _, _, k, j = _joint_after(theta, tau)
    assert module.tau_posterior(state)[0, j] > 0.99
    assert module.posterior(state)[0, k] < 0.5


def test_run_episodes_equals_the_step_by_step_life_cycle_with_forgetting():
    module = BayesTauInference(SPEC, grid_step=1.0, taus=[0.5, 2.0], hazard=0.3)
    cells, actions = _episodes(SoftBellmanPartner().policies(torch.tensor([[1.0, 0.0]]), SPEC), 4, seed=1)
    batched = module.run_episodes(module.init_state(1), cells, actions, with_posterior=True)
    # TypeInference's default: start_episode, observe_episode, end_episode and the estimate, episode by episode
    stepwise = TypeInference.run_episodes(module, module.init_state(1), cells.long(), actions.long(),
                                          with_posterior=True)
    torch.testing.assert_close(batched[1], stepwise[1], rtol=0, atol=1e-10)
    torch.testing.assert_close(batched[2], stepwise[2], rtol=0, atol=1e-10)


def test_forgetting_follows_a_switch_faster():
    """x switches from (1, -1) to (-1, 1) after 10 episodes: 5 episodes later the forgetting posterior's
    estimate is near the new type, the exact (stationary) one's still at the old."""
    grid = theta_grid(1.0)
    policies = SoftBellmanPartner().policies(grid, SPEC)
    old, new = 6, 2  # (1, -1), (-1, 1)
    cells = torch.cat([_episodes(policies[old:old + 1], 10, 0)[0], _episodes(policies[new:new + 1], 5, 1)[0]], 1)
    actions = torch.cat([_episodes(policies[old:old + 1], 10, 0)[1], _episodes(policies[new:new + 1], 5, 1)[1]], 1)
    error = {}
    for hazard in (0.0, 0.2):
        module = BayesTauInference(SPEC, grid_step=1.0, taus=[1.0], hazard=hazard)
        _, estimates, _ = module.run_episodes(module.init_state(1), cells, actions)
        error[hazard] = (estimates[0, -1] - grid[new]).norm().item()  # after 5 episodes of the new type
    assert error[0.2] < 1.0 and error[0.0] > 1.9


def test_posterior_policies_read_the_marginal_over_theta():
    module = BayesTauInference(SPEC, grid_step=0.5, taus=[0.3, 1.0, 3.0])
    policy = RiskPoolPolicy.from_grids(eps=1.0, spec=SPEC, inference=module)
    policy.check_inference(module)
    res = run_protocol(policy, module, SPEC, EvalConfig(type_step=1.0, runs=1, episodes=3), seed=0,
                       partner=SoftBellmanPartner(tau=0.3))
    assert torch.isfinite(res.totals).all() and res.totals.shape == (9, 1, 3)


def test_the_joint_posterior_sums_to_the_marginal_and_leaves_the_estimates_unchanged():
    grid, taus = theta_grid(1.0), [0.3, 1.0, 3.0]
    policies = SoftBellmanPartner(tau=0.3).policies(grid, SPEC)
    draws = [_episodes(policies[k:k + 1], 4, k) for k in (6, 2)]  # (1, 4, T) each: types (1, -1), (-1, 1)
    cells, actions = torch.cat([c for c, _ in draws]), torch.cat([a for _, a in draws])
    theta = BayesTauInference(SPEC, grid_step=1.0, taus=taus)
    joint = BayesTauInference(SPEC, grid_step=1.0, taus=taus, posterior="joint")
    _, est_theta, post_theta = theta.run_episodes(theta.init_state(2), cells, actions, with_posterior=True)
    _, est_joint, post_joint = joint.run_episodes(joint.init_state(2), cells, actions, with_posterior=True)
    assert joint.posterior_size == 27 and post_joint.shape == (2, 4, 27)
    assert torch.equal(est_theta, est_joint)
    torch.testing.assert_close(post_joint.view(2, 4, 9, 3).sum(-1), post_theta, rtol=0, atol=1e-12)
    assert torch.equal(joint.posterior_points, grid.repeat_interleave(3, 0))
    assert torch.equal(joint.posterior_taus, torch.tensor(taus, dtype=torch.float64).repeat(9))


def test_a_joint_regret_table_plays_the_best_candidate_for_x_at_the_posteriors_temperature():
    """Rows (theta_k, tau_l): the regret of each candidate against x at that temperature; a posterior
    certain of a pair plays that row's best candidate, and for some types the best candidate depends
    on how rational x is, which the marginal over theta (regrets of the model's x) cannot see."""
    spec = GameSpec(horizon=60)
    taus = torch.tensor([0.1, 1.0, 10.0], dtype=torch.float64)
    module = BayesTauInference(spec, grid_step=1.0, taus=taus.tolist(), posterior="joint")
    policy = RiskPoolPolicy.from_grids(eps=1.0, spec=spec, inference=module)
    policy.check_inference(module)
    grid = theta_grid(1.0)
    for j, tau in enumerate(taus.tolist()):
        expected = g_regret_table(grid, policy.tables, dataclasses.replace(spec, tau=tau))
        torch.testing.assert_close(policy.regret[j::3], expected, rtol=0, atol=0)
    certain = torch.eye(27, dtype=torch.float64)
    picks = policy.pick(certain).view(9, 3)
    assert torch.equal(picks.reshape(-1), pick_min_rows(policy.regret))
    assert (picks[:, 0] != picks[:, 2]).any()  # a very rational and a nearly random x call for other candidates
    with pytest.raises(ValueError, match=r"over \(theta, tau\) but the inference module's posterior is over theta"):
        policy.check_inference(BayesTauInference(spec, grid_step=1.0, taus=taus.tolist()))
    res = run_protocol(policy, module, spec, EvalConfig(type_step=1.0, runs=1, episodes=3), seed=0,
                       partner=SoftBellmanPartner(tau=0.1))
    assert torch.isfinite(res.totals).all() and res.totals.shape == (9, 1, 3)


def test_train_py_runs_adaptpool_risk_on_the_joint_posterior(tmp_path):
    proc = _train(tmp_path, "algo=adaptpool_risk", "inference=bayes_tau", "inference.posterior=joint",
                  "inference.grid_step=1", "inference.taus=[0.3,1.0,3.0]", "algo.eps=1", "partner.tau=0.3",
                  "eval.type_step=1", "eval.runs=1", "eval.episodes=3")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "run" / "results.npz").is_file()
    assert "x 27 posterior grid points" in (tmp_path / "run" / "train.log").read_text()  # 9 thetas x 3 taus


# ------------------------------------------------------------------ replay
def test_the_replay_example_feeds_every_inference_module():
    partner = ReplayPartner()
    replay = partner.replay
    cells, actions = replay.cells.reshape(4, 3, -1), replay.actions.reshape(4, 3, -1)
    for module in (BayesInference(SPEC, grid_step=1.0), MCEIRLInference(SPEC, eta=0.01),
                   BayesTauInference(SPEC, grid_step=1.0, taus=[0.5, 1.0])):
        res = run_protocol(PoolPolicy.from_grid(1.0, SPEC), module, SPEC, EvalConfig(type_step=2.0, runs=1, episodes=3),
                           partner=partner)
        assert torch.equal(res.thetas[:, 0], module.infer(cells, actions)[:, :3])
        assert torch.isfinite(res.totals).all()
    truth = empirical_policy(replay.cells, replay.actions, SPEC.num_cells)
    torch.testing.assert_close(res.optimal, partner_optimal_values(partner.population(theta_grid(2.0), SPEC, runs=1,
                                                                                      episodes=3), SPEC))
    torch.testing.assert_close(truth.sum(-1), torch.ones(4, SPEC.num_cells, dtype=torch.float64))
    with pytest.raises(ValueError, match="partner=replay needs eval.mode=exact"):
        check_partner(partner, SPEC, EvalConfig(type_step=2.0, runs=1, episodes=3, mode="rollout"))
    with pytest.raises(ValueError, match="partner.path holds 3 episodes per run"):
        check_partner(partner, SPEC, EvalConfig(type_step=2.0, runs=1, episodes=4))


def _write(tmp_path, records) -> Path:
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    return path


def _records(n=3, T=5):
    return [{"type": 0, "run": 0, "episode": e, "cells": [0] * T, "actions": [4] * T} for e in range(n)]


@pytest.mark.parametrize("change, message", [
    (lambda r: r[2].update(cells=[0, 0, 26, 0, 0]),
     r"record at line 3 \(type 0, run 0, episode 2\): cells must be in 0..24"),
    (lambda r: r[1].update(actions=[4, 5, 4, 4, 4]),
     r"record at line 2 \(type 0, run 0, episode 1\): actions must be in 0..4"),
    (lambda r: r[1].update(cells=[0] * 4, actions=[4] * 4), r"record at line 2 .*ragged episodes: 4 steps"),
    (lambda r: r[0].update(actions=[4] * 4), r"record at line 1 .*ragged episode: 5 cells but 4 actions"),
    (lambda r: r.pop(1), r"ragged episodes: the records span 1 types x 1 runs x 3 episodes but hold 2"),
    (lambda r: r[2].update(episode=0), r"record at line 3 .*the same \(type, run, episode\) as the record at line 1"),
    (lambda r: r[0].pop("actions"), r"record at line 1 .*a record must be an object with the keys"),
    (lambda r: r[1].update(theta=[2, 0]), r"record at line 2 .*theta must be two numbers in \[-1, 1\]"),
])
def test_bad_replay_files_are_refused_naming_the_record(tmp_path, change, message):
    records = _records()
    change(records)
    with pytest.raises(ValueError, match=message):
        load_replay(_write(tmp_path, records), num_cells=SPEC.num_cells)


def test_a_cell_off_the_game_s_grid_is_refused_at_the_config_check(tmp_path):
    records = _records(T=SPEC.horizon)
    records[1]["cells"][7] = 30
    partner = ReplayPartner(path=str(_write(tmp_path, records)))  # 30 fits no 5 x 5 grid, but the file alone is fine
    with pytest.raises(ValueError, match=r"record at line 2 \(type 0, run 0, episode 1\): cells must be in 0..24 "
                                         r"\(cells of the grid\); got 30 at step 7"):
        check_partner(partner, SPEC, EvalConfig(type_step=2.0, runs=1, episodes=3))


def test_save_and_load_replay_round_trip(tmp_path):
    cells = torch.randint(25, (2, 1, 2, 7), dtype=torch.uint8)
    actions = torch.randint(5, (2, 1, 2, 7), dtype=torch.uint8)
    replay = load_replay(save_replay(tmp_path / "r.jsonl", cells, actions, torch.tensor([[0.5, 0.1], [0.0, -1.0]],
                                                                                      dtype=torch.float64)))
    assert torch.equal(replay.cells, cells) and torch.equal(replay.actions, actions)
    assert replay.thetas.tolist() == [[0.5, 0.1], [0.0, -1.0]]


# ------------------------------------------------------------------ config
CONF = ROOT / "conf"


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("overrides, message", [
    (["partner.tau=-1"], "partner.tau must be null or a finite number > 0; got -1"),
    (["partner=epsilon_optimal", "partner.epsilon=1.5"], "partner.epsilon must be a number in [0, 1]; got 1.5"),
    (["partner=off_grid", "partner.seed=x"], "partner.seed must be an integer"),
    (["partner=switching", "partner.hazard=0.1"], "give exactly one"),
    (["partner=switching", "partner.switch_episode=null"], "give exactly one"),
    (["partner=switching", "partner.switch_episode=1"], "partner.switch_episode must be an integer >= 2"),
    (["partner=switching", "partner.switch_episode=null", "partner.hazard=1"],
     "partner.hazard must be a number in (0, 1)"),
    (["partner=replay", "partner.path=/no/such/file.jsonl"], "partner.path must be an existing replay file"),
    (["partner=replay"], "partner.path holds 4 test types but the protocol's grid has 25"),
    (["inference=bayes_tau", "inference.taus=[-1]"], "inference.taus must be null or a non-empty list"),
    (["inference=bayes_tau", "inference.hazard=1"], "inference.hazard must be a number in [0, 1)"),
    (["inference=bayes_tau", "inference.tau_count=0"], "inference.tau_count must be an integer >= 1"),
    (["inference=bayes_tau", "inference.tau_min=20"], "inference.tau_min must be below inference.tau_max"),
])
def test_bad_partner_config_is_refused_naming_the_key(overrides, message):
    cfg = _compose(*overrides)
    with pytest.raises((ValueError, InstantiationException)) as err:
        spec = instantiate(cfg.env)
        instantiate(cfg.inference, _partial_=True)(spec=spec)
        check_partner(instantiate(cfg.partner), spec, instantiate(cfg.eval))
    assert message in str(err.value)


@pytest.mark.parametrize("name", ["soft_bellman", "epsilon_optimal", "off_grid", "replay"])
def test_every_partner_config_composes(name):
    extra = ["eval.type_step=2", "eval.runs=1", "eval.episodes=3"] if name == "replay" else []
    cfg = _compose(f"partner={name}", "inference=bayes_tau", *extra)
    spec = instantiate(cfg.env)
    check_partner(instantiate(cfg.partner), spec, instantiate(cfg.eval))
    assert instantiate(cfg.inference, _partial_=True)(spec=spec).taus.tolist() == pytest.approx(
        tau_grid(None).tolist())


def _train(tmp_path, *overrides):
    env = {**os.environ, "RP_TORCHRL_CACHE": str(tmp_path / "cache")}
    base = [sys.executable, str(ROOT / "train.py"), "algo=adaptpool_1", "logger=none", "progress=false", "threads=1"]
    return subprocess.run([*base, *overrides, f"hydra.run.dir={tmp_path / 'run'}"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def test_train_py_refuses_a_bad_partner_in_one_line(tmp_path):
    proc = _train(tmp_path, "partner.tau=-1")
    assert proc.returncode == 2
    assert "config error: partner.tau must be null or a finite number > 0; got -1" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "run" / "results.npz").exists()


def test_train_py_runs_the_replay_example(tmp_path):
    proc = _train(tmp_path, "partner=replay", "inference=bayes_tau", "inference.grid_step=1", "eval.type_step=2",
                  "eval.runs=1", "eval.episodes=3")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "run" / "results.npz").is_file()
    assert "ReplayPartner" in (tmp_path / "run" / "run_config.yaml").read_text()
