"""AdaptPool, Oracle, Rand, FixedMM and FixedBest: the pick rules, the choice of the fixed
policies on their full candidate table, and all of them in the TorchRL pipeline."""

import itertools

import pytest
import torch
from torchrl.envs import TransformedEnv

from rp_torchrl.envs import GatheringEnv, ThetaTransform
from rp_torchrl.game import GameSpec, discounted_return, gathering_mdp, theta_grid
from rp_torchrl.game.tables import best_responses
from rp_torchrl.inference import FixedInference, OracleInference, RandomInference
from rp_torchrl.policies import (BestResponsePolicy, PoolPolicy, fixed_candidate, fixed_policy, j_regret_table,
                                 nearest_grid_index)

SPEC = GameSpec()


# ------------------------------------------------------------- nearest pick
def test_nearest_pick_matches_brute_force():
    points = theta_grid(0.25)
    theta = torch.rand(500, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2 - 1
    brute = torch.tensor([min(range(len(points)), key=lambda k: (float((t - points[k]).norm()), k)) for t in theta])
    assert torch.equal(nearest_grid_index(theta, points), brute)


def test_nearest_pick_ties_go_to_the_lowest_grid_index():
    points = theta_grid(1.0)  # (-1,-1), (-1,0), (-1,1), (0,-1), (0,0), (0,1), (1,-1), (1,0), (1,1)
    cases = {(0.5, 0.5): 4,   # equidistant from (0,0), (0,1), (1,0), (1,1)
             (0.5, 0.0): 4,   # (0,0) and (1,0)
             (-0.5, -0.5): 0,  # (-1,-1), (-1,0), (0,-1), (0,0)
             (0.0, -0.5): 3,  # (0,-1) and (0,0)
             (1.0, 1.0): 8}
    theta = torch.tensor(list(cases), dtype=torch.float64)
    assert nearest_grid_index(theta, points).tolist() == list(cases.values())


def test_nearest_pick_outside_the_pool_hull():
    points = torch.tensor([[0.0, 0.0], [0.5, 0.5], [-0.5, 0.5]], dtype=torch.float64)
    theta = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [0.0, -1.0], [0.0, 1.0]], dtype=torch.float64)
    # (0, 1) is equidistant from (0.5, 0.5) and (-0.5, 0.5): the lower index wins
    assert nearest_grid_index(theta, points).tolist() == [1, 2, 0, 1]


def test_adaptpool_with_the_true_theta_is_the_oracle_on_the_grid():
    grid = theta_grid(0.1)
    pool = PoolPolicy.from_grid(0.1, SPEC)
    assert torch.equal(pool.pick(grid), torch.arange(441))
    assert torch.equal(pool.action_table(grid), BestResponsePolicy(SPEC).action_table(grid))


def test_pool_plays_its_nearest_best_response():
    pool = PoolPolicy.from_grid(1.0, SPEC)
    theta = torch.tensor([[0.9, -0.7], [0.2, 0.4]], dtype=torch.float64)
    expected = best_responses(torch.tensor([[1.0, -1.0], [0.0, 0.0]], dtype=torch.float64), SPEC).policy
    assert torch.equal(pool.action_table(theta), expected)
    states = torch.tensor([0, 624])
    assert torch.equal(pool.actions(states, theta), expected[[0, 1], states])


# ------------------------------------------------------------- fixed policies
@pytest.fixture(scope="module")
def small_choice(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    return {c: fixed_candidate(c, SPEC, candidate_step=0.5, type_step=0.5, cache_dir=cache)
            for c in ("minimax", "mean")}


@pytest.fixture(scope="module")
def small_regret():
    """The full (types, candidates) J-regret table over Theta_0.5, which the choices never build."""
    return j_regret_table(theta_grid(0.5), theta_grid(0.5), SPEC)[1]


def test_fixed_choices_are_optimal_on_the_full_candidate_table(small_choice, small_regret):
    mm, best = small_choice["minimax"], small_choice["mean"]
    regret = small_regret
    worst, mean = regret.amax(0), regret.mean(0)
    assert (worst[mm.index] <= worst + 1e-9).all()
    assert (mean[best.index] <= mean + 1e-9).all()
    # docs/game.md's tie rule: among candidates within 1e-9 of the best, the lowest grid index
    assert mm.index == int((worst <= worst.min() + 1e-9).nonzero()[0])
    assert best.index == int((mean <= mean.min() + 1e-9).nonzero()[0])
    # the choices carry their candidate's exact regrets
    assert mm.worst_regret == pytest.approx(float(worst[mm.index]), abs=1e-9)
    assert best.mean_regret == pytest.approx(float(mean[best.index]), abs=1e-9)
    assert torch.equal(mm.table, best_responses(theta_grid(0.5), SPEC).policy[mm.index])


def test_regret_table_entries_are_j_regrets(small_regret):
    regret = small_regret
    types = candidates = theta_grid(0.5)
    assert regret.shape == (25, 25)
    assert (regret > -1e-8).all()  # no policy beats the best response
    torch.testing.assert_close(regret.diagonal(), torch.zeros(25, dtype=torch.float64), rtol=0, atol=1e-8)
    tables = best_responses(candidates, SPEC).policy
    for k, p in [(0, 24), (7, 3), (24, 12)]:
        mdp = gathering_mdp(types[k : k + 1], SPEC)
        J = discounted_return(mdp, tables[[p]])
        J_star = discounted_return(mdp, tables[[k]])
        assert float(regret[k, p]) == pytest.approx(float(J_star - J), abs=1e-8)


def test_fixed_policy_ignores_theta(small_choice, tmp_path):
    policy = fixed_policy("minimax", SPEC, candidate_step=0.5, type_step=0.5, cache_dir=tmp_path)
    tables = policy.action_table(theta_grid(1.0))
    assert (tables == tables[0]).all()
    assert torch.equal(tables[0], best_responses(small_choice["minimax"].theta[None], SPEC).policy[0])


@pytest.mark.slow
def test_fixedmm_and_fixedbest_on_the_paper_grid(tmp_path):
    """The paper's picks (a minute by branch and bound): FixedMM = pi* of (-0.2, 0), FixedBest = pi* of (-0.3, -0.3)."""
    mm = fixed_candidate("minimax", SPEC, cache_dir=tmp_path)
    best = fixed_candidate("mean", SPEC, cache_dir=tmp_path)  # a cache hit: both were picked together
    torch.testing.assert_close(mm.theta, torch.tensor([-0.2, 0.0], dtype=torch.float64), rtol=0, atol=1e-12)
    torch.testing.assert_close(best.theta, torch.tensor([-0.3, -0.3], dtype=torch.float64), rtol=0, atol=1e-12)


# ------------------------------------------------------------- in the pipeline
def _policies(tmp_path):
    return {
        "adaptpool_1": (PoolPolicy.from_grid(1.0, SPEC), OracleInference()),
        "oracle": (BestResponsePolicy(SPEC), OracleInference()),
        "rand": (BestResponsePolicy(SPEC), RandomInference(seed=3)),
        "fixed": (fixed_policy("mean", SPEC, candidate_step=1.0, type_step=1.0, cache_dir=tmp_path), FixedInference()),
    }


def test_every_policy_runs_behind_the_theta_transform(tmp_path):
    for name, (policy, inference) in _policies(tmp_path).items():
        env = TransformedEnv(GatheringEnv(SPEC, batch_size=64, seed=0, theta=theta_grid(0.5)[torch.arange(64) % 25]),
                             ThetaTransform(inference))
        td = env.rollout(40, policy, break_when_any_done=False)
        assert td["action"].shape == (64, 40), name
        # the action taken is the policy's table entry for (state, theta_t)
        s = td["x_cell"] * 25 + td["y_cell"]
        expected = policy.action_table(td["theta_t"][:, 0].double())
        assert torch.equal(td["action"][:, 0], expected[torch.arange(64), s[:, 0]]), name


def test_rand_draws_one_type_per_partner_and_keeps_it():
    env = TransformedEnv(GatheringEnv(SPEC, batch_size=8, seed=0, theta=torch.tensor([0.5, 0.5])),
                         ThetaTransform(RandomInference(seed=1)))
    td = env.rollout(1200, BestResponsePolicy(SPEC), break_when_any_done=False)
    theta_t = td["theta_t"]
    assert (theta_t == theta_t[:, :1]).all()  # same partner for three episodes: same drawn type
    assert theta_t[:, 0].std(0).min() > 0.1  # different types for different partners


# ------------------------------------------------------------- bad input
@pytest.mark.parametrize("eps", [0.0, -0.25, 2.5, 0.3])
def test_pool_refuses_an_eps_it_cannot_use(eps):
    with pytest.raises(ValueError, match="eps"):
        PoolPolicy.from_grid(eps, SPEC)


def test_pool_and_fixed_refuse_bad_arguments():
    with pytest.raises(ValueError, match=r"tables must have shape"):
        PoolPolicy(theta_grid(1.0), torch.zeros(8, 625, dtype=torch.long), SPEC)
    with pytest.raises(ValueError, match=r"criterion must be one of"):
        fixed_candidate("median", SPEC)
    with pytest.raises(ValueError, match=r"pool points must lie in Theta"):
        PoolPolicy(torch.tensor([[2.0, 0.0]]), torch.zeros(1, 625, dtype=torch.long), SPEC)


def test_grid_order_of_the_pool():
    pool = PoolPolicy.from_grid(1.0, SPEC)
    assert pool.points.tolist() == [list(p) for p in itertools.product([-1.0, 0.0, 1.0], repeat=2)]
