"""adaptpool_risk / adaptpool_minimax: the rules against brute force on their regret table, the
credible set, refused inputs, the TorchRL pipeline (rollout) and the exact protocol.

Small grids keep this fast: posterior grid Theta_0.5 (25 points), candidates Theta_1 (9)."""

import itertools

import pytest
import torch
from torchrl.envs import TransformedEnv

from rp_torchrl.envs import GatheringEnv, ThetaTransform
from rp_torchrl.evaluation import EvalConfig, run_protocol
from rp_torchrl.game import GameSpec, episode_return, gathering_mdp, theta_grid
from rp_torchrl.game.tables import best_responses, value_table
from rp_torchrl.inference import BayesInference, MCEIRLInference
from rp_torchrl.policies import (MinimaxPoolPolicy, PosteriorPoolPolicy, RiskPoolPolicy, credible_order,
                                 credible_set, credible_worst_regret, expected_regret, g_regret_table, pick_min_rows)

torch.set_num_threads(1)
SPEC = GameSpec()
SHORT = GameSpec(horizon=25)  # rollouts that cross episode boundaries in few steps
GRID_STEP, EPS = 0.5, 1.0


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("risk_cache")


@pytest.fixture(scope="module")
def risk(cache):
    return RiskPoolPolicy.from_grids(grid_step=GRID_STEP, eps=EPS, spec=SPEC, cache_dir=cache)


@pytest.fixture(scope="module")
def minimax(cache):
    return MinimaxPoolPolicy.from_grids(grid_step=GRID_STEP, eps=EPS, spec=SPEC, cache_dir=cache)


def random_posteriors(n: int, k: int, seed: int = 0, sparsity: float = 0.6) -> torch.Tensor:
    """Posteriors of every shape: spread, peaked, with exact zeros and exact ties."""
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(n, k, generator=g, dtype=torch.float64) ** 4
    w[torch.rand(n, k, generator=g) < sparsity] = 0.0
    w[:, 0] += 1e-3  # no empty row
    w[: n // 4, 1] = w[: n // 4, 2]  # exact ties in weight
    return w / w.sum(-1, keepdim=True)


def brute_pick(scores: torch.Tensor) -> int:
    """Lowest index among those within 1e-9 of the minimum, by a plain loop."""
    best = min(scores.tolist())
    return next(j for j, s in enumerate(scores.tolist()) if s <= best + 1e-9)


# ---------------------------------------------------------------- the regret table
def test_regret_table_is_the_exact_g_regret_and_is_cached(risk, cache):
    grid, cand = theta_grid(GRID_STEP), best_responses(theta_grid(EPS), SPEC).policy
    optimal = episode_return(gathering_mdp(grid, SPEC), best_responses(grid, SPEC).policy, SPEC.horizon)
    expected = optimal[:, None] - value_table(cand, grid, SPEC, "G")
    assert torch.allclose(risk.regret, expected, atol=1e-9, rtol=0)
    assert torch.equal(risk.tables, cand)
    assert len(list(cache.glob("G_table-*.pt"))) == 1
    again = g_regret_table(grid, cand, SPEC, cache_dir=cache)  # a hit: same file, same table
    assert torch.equal(again, risk.regret) and len(list(cache.glob("G_table-*.pt"))) == 1


# ---------------------------------------------------------------- the risk rule
def test_one_hot_posterior_picks_that_points_best_response(risk):
    K = len(risk.grid)
    picks = risk.pick(torch.eye(K, dtype=torch.float64))
    for k in range(K):
        assert int(picks[k]) == brute_pick(risk.regret[k])
    # grid points that are candidates (Theta_1 in Theta_0.5): the pick is their own best response
    for j, point in enumerate(risk.points):
        k = int((risk.grid - point).norm(dim=-1).argmin())
        assert int(picks[k]) == j
        assert torch.equal(risk.tables[picks[k]], best_responses(point[None], SPEC).policy[0])


def test_two_points_of_equal_mass_pick_the_least_average_regret(risk):
    K = len(risk.grid)
    for a, b in [(0, 24), (2, 22), (6, 18), (4, 20), (12, 13)]:
        posterior = torch.zeros(1, K, dtype=torch.float64)
        posterior[0, [a, b]] = 0.5
        average = (risk.regret[a] + risk.regret[b]) / 2
        assert int(risk.pick(posterior)) == brute_pick(average)


def test_risk_rule_matches_brute_force_on_random_posteriors(risk):
    posterior = random_posteriors(200, len(risk.grid))
    scores = expected_regret(posterior, risk.regret)
    for n in range(len(posterior)):
        brute = [sum(float(posterior[n, k]) * float(risk.regret[k, j]) for k in range(len(risk.grid)))
                 for j in range(len(risk.points))]
        assert torch.allclose(scores[n], torch.tensor(brute, dtype=torch.float64), atol=1e-9)
        assert int(risk.pick(posterior[n : n + 1])) == brute_pick(torch.tensor(brute))


def test_ties_go_to_the_lowest_candidate_index():
    scores = torch.tensor([[3.0, 1.0, 1.0 + 5e-10, 0.5 + 1e-3], [2.0, 2.0, 2.0, 2.0], [1.0, 0.2, 0.2 - 5e-10, 0.2]],
                          dtype=torch.float64)
    assert pick_min_rows(scores).tolist() == [3, 0, 1]


# ---------------------------------------------------------------- the credible set
def brute_credible_sizes(w: torch.Tensor, level: float) -> tuple[int, float]:
    """Smallest size of a subset holding >= level, and the largest mass a subset of that size holds
    (1e-12 of slack: a mass of 1 summed in another order can come out an ulp short)."""
    K = len(w)
    for m in range(1, K + 1):
        masses = [float(w[list(c)].sum()) for c in itertools.combinations(range(K), m)]
        if max(masses) >= level - 1e-12:
            return m, max(masses)
    raise AssertionError("no subset holds the level")


@pytest.mark.parametrize("level", [0.5, 0.75, 0.9, 0.99, 1.0])
def test_credible_set_is_the_smallest_set_holding_the_level(level):
    posterior = torch.cat([random_posteriors(60, 7, seed=1),
                           torch.tensor([[0.5, 0.25, 0.25, 0, 0, 0, 0], [0.25, 0.25, 0.25, 0.25, 0, 0, 0],
                                         [1 / 7] * 7, [0, 0, 0, 0, 0, 0, 1.0]], dtype=torch.float64)])
    mask = credible_set(posterior, level)
    order, size = credible_order(posterior, level)
    for n, w in enumerate(posterior):
        mass = float(w[mask[n]].sum())
        smallest, best_mass = brute_credible_sizes(w, level)
        assert int(mask[n].sum()) == int(size[n]) == smallest
        assert mass >= level - 1e-12 and mass == pytest.approx(best_mass, abs=1e-12)
        # its points are the heaviest, equal weights going to the lower grid index
        expected = sorted(range(len(w)), key=lambda k: (-float(w[k]), k))[:smallest]
        assert sorted(expected) == mask[n].nonzero()[:, 0].tolist()


@pytest.mark.parametrize("level", [0.5, 0.9, 0.99, 1.0])
def test_credible_order_from_the_heaviest_points_is_the_whole_sorts(level):
    """The head (topk) path: the same set, in the same order, as the stable sort of whole rows, for rows whose
    set fits in the head, rows whose set does not, and ties at the head's edge (in and out of the set)."""
    K = 60
    posterior = random_posteriors(200, K, seed=4)
    peaked = torch.softmax(torch.randn(60, K, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 8, -1)
    edge = torch.zeros(6, K, dtype=torch.float64)
    edge[0, [50, 3, 40, 7, 20]] = 0.2  # five equal weights: which points join decides the order
    edge[1, :] = 1.0 / K  # the prior: every point, all tied
    edge[2, [9, 30]] = 0.4
    edge[2, [31, 8, 2]] = 0.2 / 3  # the set's lightest weight tied with points past a small head
    edge[3, 17] = 1.0  # one point
    edge[4, [1, 2, 3, 4]] = 0.25
    edge[5, 10:20] = 0.1  # ten points tied
    posterior = torch.cat([posterior, peaked, edge])
    reference, ref_size = credible_order(posterior, level, head=K)  # the whole sort of every row
    for head in (1, 4, 16, 32):
        order, size = credible_order(posterior, level, head=head)
        assert torch.equal(size, ref_size)
        for n in range(len(posterior)):
            assert order[n, :size[n]].tolist() == reference[n, :size[n]].tolist()


def test_credible_set_boundary_cases():
    w = torch.tensor([[0.5, 0.25, 0.25, 0.0]], dtype=torch.float64)
    assert credible_set(w, 0.75).tolist() == [[True, True, False, False]]  # reaching the level exactly is enough
    assert credible_set(w, 0.7500001).tolist() == [[True, True, True, False]]
    assert credible_set(w, 1.0).tolist() == [[True, True, True, False]]  # never a point of zero weight
    tied = torch.tensor([[0.25, 0.25, 0.25, 0.25]], dtype=torch.float64)
    assert credible_set(tied, 0.5).tolist() == [[True, True, False, False]]
    for bad in (0.0, -0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="level"):
            credible_set(tied, bad)


def test_minimax_rule_matches_brute_force(minimax):
    posterior = random_posteriors(150, len(minimax.grid), seed=2, sparsity=0.3)
    posterior[:10] = 1.0 / len(minimax.grid)  # the prior: the set is (nearly) every point
    mask = credible_set(posterior, minimax.level)
    for block in (10**9, 40):  # one block, and a tiny block that splits every row group
        worst = credible_worst_regret(posterior, minimax.regret, minimax.level, block=block)
        for n in range(len(posterior)):
            members = mask[n].nonzero()[:, 0].tolist()
            brute = [max(float(minimax.regret[k, j]) for k in members) for j in range(len(minimax.points))]
            assert worst[n].tolist() == brute
    picks = minimax.pick(posterior)
    for n in range(len(posterior)):
        members = mask[n].nonzero()[:, 0]
        assert int(picks[n]) == brute_pick(minimax.regret[members].amax(0))


def test_minimax_level_is_a_config(cache):
    loose = PosteriorPoolPolicy.from_grids(grid_step=GRID_STEP, eps=EPS, spec=SPEC, rule="minimax", level=0.5,
                                           cache_dir=cache)
    assert loose.rule == "minimax" and loose.level == 0.5
    w = torch.tensor([[0.6] + [0.4 / 24] * 24], dtype=torch.float64)
    assert int(loose.pick(w)) == brute_pick(loose.regret[0])  # at 0.5 the set is grid point 0 alone


def test_risk_and_minimax_pool_policies_are_the_posterior_pool_with_their_rule(risk, minimax):
    assert isinstance(risk, PosteriorPoolPolicy) and risk.rule == "risk"
    assert isinstance(minimax, PosteriorPoolPolicy) and minimax.rule == "minimax"
    assert PosteriorPoolPolicy(risk.grid, risk.points, risk.tables, risk.regret, spec=SPEC).rule == "risk"


# ---------------------------------------------------------------- refused inputs
@pytest.mark.parametrize("bad, message", [
    (torch.full((3, 24), 1 / 24, dtype=torch.float64), "25 weights"),
    (torch.full((3, 26), 1 / 26, dtype=torch.float64), "25 weights"),
    (torch.tensor([[-0.1, 1.1] + [0.0] * 23], dtype=torch.float64), "non-negative"),
    (torch.tensor([[float("nan")] + [1 / 24] * 24], dtype=torch.float64), "NaN"),
    (torch.tensor([[float("inf")] + [0.0] * 24], dtype=torch.float64), "finite"),
    (torch.zeros(2, 25, dtype=torch.float64), "positive total"),
])
def test_bad_posteriors_are_refused(risk, minimax, bad, message):
    from tensordict import TensorDict

    for policy in (risk, minimax):
        with pytest.raises(ValueError, match=message):
            policy.choose(TensorDict(theta_posterior=bad, batch_size=[len(bad)]))
        td = TensorDict(x_cell=torch.zeros(len(bad), dtype=torch.long), y_cell=torch.zeros(len(bad), dtype=torch.long),
                        x_action=torch.full((len(bad),), -1), theta_posterior=bad.float(), batch_size=[len(bad)])
        with pytest.raises(ValueError, match=message):
            policy(td)


def test_missing_posterior_is_refused(risk):
    from tensordict import TensorDict

    td = TensorDict(theta_t=torch.zeros(2, 2, dtype=torch.float64), batch_size=[2])
    with pytest.raises(KeyError, match="theta_posterior"):
        risk.choose(td)


def test_grid_mismatch_is_refused_at_construction(risk, cache):
    with pytest.raises(ValueError, match="9 points|25 points"):
        RiskPoolPolicy.from_grids(grid_step=GRID_STEP, eps=EPS, spec=SPEC, cache_dir=cache,
                                  inference=BayesInference(SPEC, grid_step=1.0))
    with pytest.raises(ValueError, match="has 25 points but"):
        risk.check_inference(BayesInference(SPEC, grid_step=1.0))
    reordered = theta_grid(GRID_STEP).flip(0)  # same points, other order: the weights would be misread
    with pytest.raises(ValueError, match="differs"):
        risk.check_inference(BayesInference(SPEC, grid_points=reordered))
    with pytest.raises(ValueError, match="posterior over a grid"):
        risk.check_inference(MCEIRLInference(SPEC))
    risk.check_inference(BayesInference(SPEC, grid_step=GRID_STEP))
    # with the inference module given, its grid is the table's
    built = RiskPoolPolicy.from_grids(eps=EPS, spec=SPEC, cache_dir=cache,
                                      inference=BayesInference(SPEC, grid_step=GRID_STEP))
    assert torch.equal(built.regret, risk.regret)


def test_bad_rule_and_update_every_are_refused(risk):
    args = (risk.grid, risk.points, risk.tables, risk.regret)
    with pytest.raises(ValueError, match="algo.rule"):
        PosteriorPoolPolicy(*args, spec=SPEC, rule="cvar")
    with pytest.raises(ValueError, match="algo.update_every"):
        RiskPoolPolicy(*args, spec=SPEC, update_every="run")
    with pytest.raises(ValueError, match="regret must have shape"):
        RiskPoolPolicy(risk.grid, risk.points, risk.tables, risk.regret[:, :4], spec=SPEC)


def test_action_table_is_the_pick_under_a_certain_posterior(risk):
    theta = torch.tensor([[0.9, -0.6], [0.0, 0.1], [-1.0, 1.0]], dtype=torch.float64)
    nearest = [int((risk.grid - t).norm(dim=-1).argmin()) for t in theta]
    expected = risk.tables[[brute_pick(risk.regret[k]) for k in nearest]]
    assert torch.equal(risk.action_table(theta), expected)


# ---------------------------------------------------------------- the TorchRL pipeline
@pytest.fixture(scope="module")
def short_policies(cache):
    return {rule: PosteriorPoolPolicy.from_grids(grid_step=GRID_STEP, eps=EPS, spec=SHORT, rule=rule, cache_dir=cache)
            for rule in ("risk", "minimax")}


@pytest.mark.parametrize("rule", ["risk", "minimax"])
def test_runs_in_env_rollout_behind_bayes_inference(short_policies, rule):
    """Batch 64, three episodes: the action is the held candidate's, chosen from the posterior
    at each episode's first step; the posterior (and so possibly the choice) changes only between episodes."""
    policy = PosteriorPoolPolicy(short_policies[rule].grid, short_policies[rule].points, short_policies[rule].tables,
                                 short_policies[rule].regret, spec=SHORT, rule=rule)
    assert "theta_posterior" in policy.in_keys
    theta = torch.rand(64, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 2 - 1
    env = TransformedEnv(GatheringEnv(SHORT, batch_size=64, theta=theta, seed=0),
                         ThetaTransform(BayesInference(SHORT, grid_step=GRID_STEP)))
    T = SHORT.horizon
    td = env.rollout(3 * T, policy, break_when_any_done=False)
    assert td.batch_size == torch.Size([64, 3 * T])
    posterior = td["theta_posterior"]
    assert posterior.shape == (64, 3 * T, 25)
    state = td["x_cell"] * SHORT.num_cells + td["y_cell"]
    for e in range(3):
        start = e * T
        assert (td["x_action"][:, start] == -1).all()  # each episode's first step
        chosen = policy.pick(posterior[:, start])
        assert torch.equal(posterior[:, start:start + T], posterior[:, start:start + 1].expand(-1, T, -1))
        assert torch.equal(td["action"][:, start:start + T], policy.tables[chosen[:, None], state[:, start:start + T]])
    # the posterior learnt something: not the uniform prior after the first episode
    assert not torch.allclose(posterior[:, T], posterior[:, 0])


def test_per_step_update_follows_a_per_step_posterior(short_policies):
    base = short_policies["risk"]
    policy = RiskPoolPolicy(base.grid, base.points, base.tables, base.regret, spec=SHORT, update_every="step")
    held = RiskPoolPolicy(base.grid, base.points, base.tables, base.regret, spec=SHORT, update_every="episode")
    theta = torch.rand(64, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 2 - 1
    make_env = lambda: TransformedEnv(GatheringEnv(SHORT, batch_size=64, theta=theta, seed=1),  # noqa: E731
                                      ThetaTransform(BayesInference(SHORT, grid_step=GRID_STEP, update_every="step")))
    T = SHORT.horizon
    td = make_env().rollout(2 * T, policy, break_when_any_done=False)
    posterior, state = td["theta_posterior"], td["x_cell"] * SHORT.num_cells + td["y_cell"]
    chosen = policy.pick(posterior.reshape(-1, 25)).reshape(64, 2 * T)
    assert torch.equal(td["action"], policy.tables[chosen, state])
    assert (chosen != chosen[:, :1]).any()  # the choice moved within an episode
    # "episode" holds the choice made at the first step even though this posterior moves every step
    td = make_env().rollout(2 * T, held, break_when_any_done=False)
    posterior, state = td["theta_posterior"], td["x_cell"] * SHORT.num_cells + td["y_cell"]
    for start in (0, T):
        chosen = held.pick(posterior[:, start])
        assert torch.equal(td["action"][:, start:start + T], held.tables[chosen[:, None], state[:, start:start + T]])


# ---------------------------------------------------------------- the exact protocol
@pytest.mark.parametrize("rule", ["risk", "minimax"])
def test_exact_protocol_on_a_tiny_config(risk, minimax, rule):
    policy = {"risk": risk, "minimax": minimax}[rule]
    inference = BayesInference(SPEC, grid_step=GRID_STEP)
    policy.check_inference(inference)
    res = run_protocol(policy, inference, SPEC, EvalConfig(type_step=0.5, runs=2, episodes=3), seed=0)
    assert res.totals.shape == (25, 2, 3)
    # episode 1: the uniform prior, the same pick for everyone; the test types are the grid, so the
    # regret of each type is the regret table's entry
    first = int(policy.pick(torch.full((1, 25), 1 / 25, dtype=torch.float64)))
    assert torch.allclose(res.regret[:, :, 0], policy.regret[:, first, None].expand(25, 2), atol=1e-9)
    # every episode's regret is that of a candidate at its type
    per_type = policy.regret[:, None, :]  # (K, 1, P)
    gap = (res.regret[..., None] - per_type[:, :, None, :]).abs().amin(-1)
    assert gap.max() < 1e-9
    at_first = res.summary()["at_episode"]["1"]
    assert at_first["regret_worst"] == pytest.approx(float(res.regret[:, :, 0].mean(1).max()))


def test_hydra_algos_select_bayes_and_build_the_policy(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from pathlib import Path

    from rp_torchrl.run import RunContext

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        for algo in ("adaptpool_risk", "adaptpool_minimax"):
            cfg = compose("config", overrides=[f"algo={algo}", "inference.grid_step=0.5", "algo.eps=1"])
            assert cfg.inference._target_.endswith("BayesInference") and cfg.algo.name == algo
            inference = instantiate(cfg.inference, _partial_=True)(spec=SPEC)
            ctx = RunContext(output_dir=tmp_path, cache_dir=tmp_path / "cache")
            policy = instantiate(cfg.algo.train, _partial_=True)(spec=SPEC, ctx=ctx)
            assert isinstance(policy, PosteriorPoolPolicy) and policy.rule == algo.split("_")[1]
            policy.check_inference(inference)
        cfg = compose("config", overrides=["algo=adaptpool_risk", "inference=mce_irl"])
        with pytest.raises(ValueError, match="inference=bayes"):
            instantiate(cfg.algo.train, _partial_=True)(spec=SPEC, ctx=RunContext(output_dir=tmp_path))


def test_rollout_and_exact_protocols_agree_within_monte_carlo_error(cache):
    """Three episodes (the prior, then posteriors that differ run by run): at every type and
    episode the mean total of the sampled TorchRL pipeline and that of the exact evaluator agree
    within 4.5 standard errors of their difference."""
    policy = RiskPoolPolicy.from_grids(grid_step=1.0, eps=EPS, spec=SPEC, cache_dir=cache)
    cfg = dict(type_step=1.0, runs=48, episodes=3)
    exact = run_protocol(policy, BayesInference(SPEC, grid_step=1.0), SPEC, EvalConfig(**cfg), seed=0)
    rollout = run_protocol(policy, BayesInference(SPEC, grid_step=1.0), SPEC, EvalConfig(**cfg, mode="rollout"), seed=0)
    R = cfg["runs"]
    standard_error = (rollout.totals.var(1) / R + exact.totals.var(1) / R).sqrt()
    gap = (rollout.totals.mean(1) - exact.totals.mean(1)).abs()
    assert (gap <= 4.5 * standard_error + 1e-6).all(), (gap, standard_error)
