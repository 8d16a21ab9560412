"""rp_torchrl.theory.two_point: each inequality of the two-point lower bound checked against a direct
computation (the finite-horizon optimum by enumeration, the trajectory KL by enumeration, the TV bound on
explicit laws), the bound tight where two partners are identical, and the shipped bounds below every
agent measured on the same populations that learns the type from x (the Oracle, told it, may lie below)."""

import itertools
import json
from pathlib import Path

import pytest
import torch

from rp_torchrl.game import (DenseMDP, GameSpec, best_response, episode_optimum, episode_return, gathering_mdp,
                             single_agent_kernel, soft_bellman_policy)
from rp_torchrl.theory.two_point import (episode_kl, main, pair_bounds, tv_after, tv_bound,
                                         worst_case_lower_bound)

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _total(mdp: DenseMDP, steps: list[torch.Tensor], horizon: int) -> torch.Tensor:
    """G of a time-dependent deterministic policy (one (B, S) table per step), by forward propagation."""
    d, total = mdp.start.clone(), torch.zeros(mdp.batch_size, dtype=torch.float64)
    for t in range(horizon):
        total += (d * mdp.reward).sum(-1)
        if t + 1 < horizon:
            pi = torch.nn.functional.one_hot(steps[t], mdp.num_actions).double()
            d = torch.einsum("bs,bsa,bsat->bt", d, pi, mdp.kernel)
    return total


def test_episode_optimum_is_the_best_total_of_every_time_dependent_policy():
    g = torch.Generator().manual_seed(0)
    B, S, A, H = 3, 3, 2, 3
    kernel = torch.rand(B, S, A, S, generator=g, dtype=torch.float64)
    kernel /= kernel.sum(-1, keepdim=True)
    start = torch.rand(B, S, generator=g, dtype=torch.float64)
    mdp = DenseMDP(kernel, torch.randn(B, S, generator=g, dtype=torch.float64), start / start.sum(-1, keepdim=True),
                   0.9)
    tables = [torch.tensor(t).expand(B, S) for t in itertools.product(range(A), repeat=S)]  # every (S,) table
    best = torch.stack([_total(mdp, list(steps), H) for steps in itertools.product(tables, repeat=H - 1)]).amax(0)
    assert torch.allclose(episode_optimum(mdp, H), best, atol=1e-12)
    # on the game: above the best response's G, which it matches to within round-off of the horizon's end
    spec = GameSpec(horizon=50)
    game = gathering_mdp(torch.tensor([[1.0, -1.0], [0.5, 1.0]], dtype=torch.float64), spec)
    g_star = episode_return(game, best_response(game).policy, spec.horizon)
    assert (episode_optimum(game, spec.horizon) >= g_star - 1e-9).all()


def test_episode_kl_equals_the_divergence_of_enumerated_trajectories():
    spec = GameSpec(horizon=3)
    pi = soft_bellman_policy(torch.tensor([[0.5, 1.0], [-0.5, 0.3]], dtype=torch.float64), spec).policy
    P = single_agent_kernel(spec)
    # law of (a_1, x_2, a_2, x_3, a_3) from x_1 = the start cell: (5, 25, 5, 25, 5) per table
    laws = []
    for table in pi:
        first = table[spec.start_x]  # (A,)
        step2 = P[:, spec.start_x]  # (A, C)
        law = first[:, None, None, None, None] * step2[:, :, None, None, None] * table[None, :, :, None, None]
        law = law * P.permute(1, 0, 2)[None] [:, :, :, :, None]  # P[a_2, x_2, x_3] laid out (x_2, a_2, x_3)
        law = law * table[None, None, None]  # pi(a_3 | x_3)
        laws.append(law)
    p, q = laws
    assert torch.allclose(p.sum(), torch.tensor(1.0, dtype=torch.float64))
    mask = p > 0
    enumerated = (p[mask] * (p[mask].log() - q[mask].log())).sum()
    kl = episode_kl(pi, spec)
    assert torch.allclose(kl[0, 1], enumerated, rtol=1e-10)
    assert kl[0, 0] == 0 and kl[1, 1] == 0


def test_tv_bound_lies_above_the_total_variation_of_explicit_laws():
    g = torch.Generator().manual_seed(1)
    p = torch.rand(500, 5, generator=g, dtype=torch.float64) ** 3
    q = torch.rand(500, 5, generator=g, dtype=torch.float64) ** 3
    p, q = p / p.sum(-1, keepdim=True), q / q.sum(-1, keepdim=True)
    tv = 0.5 * (p - q).abs().sum(-1)
    kl = (p * (p.log() - q.log())).sum(-1)
    assert (tv_bound(kl) >= tv - 1e-12).all() and (tv_bound(kl) <= 1).all()
    # n independent copies: the KL adds up, and no episodes seen means nothing learnt, even at an infinite KL
    assert torch.allclose(tv_after(3, kl), tv_bound(3 * kl))
    assert tv_after(0, torch.tensor(float("inf"))) == 0 and tv_after(1, torch.tensor(float("inf"))) == 1


def _hidden_pair(spec: GameSpec):
    """Two types whose x plays the same table: x of (0.5, 1) at tau 0.1, who walks to fruit 2 and stays,
    so nothing tells fruit 1's 0.5 from -1."""
    thetas = torch.tensor([[0.5, 1.0], [-1.0, 1.0]], dtype=torch.float64)
    table = soft_bellman_policy(thetas[:1], GameSpec(tau=0.1)).policy.expand(2, -1, -1).contiguous()
    mdps = gathering_mdp(thetas, spec, table)
    optimal = episode_return(mdps, best_response(mdps).policy, spec.horizon)
    return thetas, table, optimal


def test_the_bound_is_tight_where_two_partners_are_identical():
    spec = GameSpec()
    thetas, table, optimal = _hidden_pair(spec)
    lams = torch.linspace(0, 1, 41, dtype=torch.float64)
    values = pair_bounds(thetas, table, optimal, torch.tensor([[0, 1]]), spec, episodes=[1, 1000], lams=lams)
    bound = values.amax(-1)[0]  # (2,): one per episode
    assert torch.equal(bound[0], bound[1])  # x shows nothing, so nothing is learnt in 999 episodes
    # What an agent can achieve without information: play, at random, the best response to one of two mixed
    # types theta_lambda; the least worst-case expected regret of such a mix over every pair of them.
    mix = lams[:, None] * thetas[0] + (1 - lams[:, None]) * thetas[1]
    tables = best_response(gathering_mdp(mix, spec, table[:1].expand(len(lams), -1, -1))).policy  # (L, S)
    regret = torch.stack([optimal[k] - episode_return(gathering_mdp(thetas[k:k + 1].expand(len(lams), -1), spec,
                                                                    table[:1].expand(len(lams), -1, -1)),
                                                      tables, spec.horizon) for k in range(2)])  # (2, L)
    q = torch.linspace(0, 1, 201, dtype=torch.float64)[:, None, None]
    mixed = torch.maximum(q * regret[0][:, None] + (1 - q) * regret[0][None],
                          q * regret[1][:, None] + (1 - q) * regret[1][None])  # (Q, L, L)
    achievable = float(mixed.min())
    assert float(bound[0]) <= achievable + 1e-9  # the bound holds ...
    # ... and is all but attained: within 5% (here 2.8%), what is left being the stationary best responses
    # to the discounted J where the bound allows any policy of the 500-step total
    assert achievable <= float(bound[0]) * 1.05
    assert float(bound[0]) > 100  # these partners hide a large regret


def test_the_search_finds_a_bound_that_falls_as_x_reveals_itself():
    from rp_torchrl.game import theta_grid
    from rp_torchrl.game.partners import SoftBellmanPartner, partner_optimal_values

    spec = GameSpec()
    population = SoftBellmanPartner(tau=0.3).population(theta_grid(0.5), spec, runs=1, episodes=1)
    optimal = partner_optimal_values(population, spec)
    bounds = worst_case_lower_bound(population.types, population.policies, optimal, spec, episodes=[1, 30, 3000],
                                    pairs=8, lams=11)
    values = [b.bound for b in bounds]
    assert values[0] >= values[1] >= values[2] >= 0 and values[0] > 0
    for b in bounds:  # the reported pair and weight reproduce the reported bound
        again = pair_bounds(population.types, population.policies, optimal, torch.tensor([[b.i, b.j]]), spec,
                            episodes=[b.episode], lams=torch.tensor([b.lam], dtype=torch.float64))
        assert float(again) == pytest.approx(b.bound, abs=1e-9) or (b.bound == 0 and float(again) <= 0)
        assert b.tv == pytest.approx(float(tv_after(b.episode - 1, torch.tensor(b.kl))))


def test_the_command_writes_a_bound_per_population_and_episode(tmp_path):
    out = tmp_path / "two_point.json"
    result = main(["--taus", "0.3", "--epsilons", "--off-grid-seed", "--grid-step", "1.0", "--episodes", "1", "10",
                   "--pairs", "4", "--lams", "5", "--out", str(out), "--no-cache"])
    assert json.loads(out.read_text()) == result
    (population,) = result["populations"]
    assert population["population"] == "tau 0.3" and [b["episode"] for b in population["bounds"]] == [1, 10]
    assert {"bound", "theta_i", "theta_j", "lam", "kl", "tv"} <= set(population["bounds"][0])


def test_every_agent_measured_on_a_population_lies_above_its_shipped_bound():
    bounds = json.loads((DOCS / "theory" / "two_point.json").read_text())
    measured = json.loads((DOCS / "partners" / "partners_paper.json").read_text())
    assert bounds["test_types"] == 441 and bounds["episodes"] == [10, 100, 1000]
    checked = 0
    for population in bounds["populations"]:
        name = population["population"]
        for agent, cells in measured["regret"][name].items():
            if agent.startswith("Oracle"):  # told the true type: not an agent that learns it from x
                continue
            for b in population["bounds"]:
                worst = cells[str(b["episode"])]["worst"]
                assert worst >= b["bound"], (agent, name, b["episode"], worst, b["bound"])
                checked += 1
    assert checked == 5 * 3 * 8  # five agents, three episodes, the eight stationary populations
