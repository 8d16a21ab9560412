"""Inference of the partner's type: MCE-IRL, Bayes over a grid, x's sampler, one interface.

Every threshold below was measured first (seeds fixed; the margins are stated where they are
asserted). Expensive simulations are shared through module-scoped fixtures.
"""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rp_torchrl.envs import GatheringEnv, ThetaTransform
from rp_torchrl.game import GameSpec, cell_features, single_agent_kernel, soft_bellman_policy, theta_grid
from rp_torchrl.game.sampling import PartnerSampler, alias_table, sample_partner_episode
from rp_torchrl.inference import BayesInference, MCEIRLInference, TypeInference
from rp_torchrl.game.kernels import partner_reward
from rp_torchrl.game.soft_bellman import (expected_feature_counts, expected_feature_counts_banded, solve_banded_,
                                          solve_soft_bellman, solve_soft_bellman_banded)
from rp_torchrl.inference.evaluation import inference_error, partner_policy_distance, simulate_inference
from rp_torchrl.inference.reference import reference_pass
from rp_torchrl.inference.run import given_episodes, inference_pass

SPEC = GameSpec()
GAMMA, HORIZON, C = SPEC.gamma, SPEC.horizon, SPEC.num_cells


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """These are many small ops on a shared 2-core machine: one thread avoids OpenMP spin-waits
    that made them up to 30x slower when the other core was busy."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def types(*points) -> torch.Tensor:
    return torch.tensor(points, dtype=torch.float64)


def x_policy(theta: torch.Tensor) -> torch.Tensor:
    return soft_bellman_policy(theta.reshape(-1, 2), SPEC).policy


def sample_runs(theta: torch.Tensor, episodes: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """x's episodes (N, E, T) for each row of theta, all drawn in one batched call."""
    g = torch.Generator().manual_seed(seed)
    sampler = PartnerSampler(x_policy(theta), SPEC)  # alias tables once per type, rows by type index
    cells, actions = sampler.sample(torch.arange(len(theta)).repeat_interleave(episodes), g)
    return cells.view(len(theta), episodes, -1), actions.view(len(theta), episodes, -1)


def exact_marginals(policy: torch.Tensor, steps: int) -> torch.Tensor:
    """P(x_t = c) for t = 0..steps-1 by forward propagation ``d_{t+1} = d_t P_pi`` (a plain loop)."""
    P_pi = torch.einsum("ca,acd->cd", policy, single_agent_kernel(SPEC))
    d = torch.zeros(C, dtype=torch.float64)
    d[SPEC.start_x] = 1.0
    out = []
    for _ in range(steps):
        out.append(d)
        d = d @ P_pi
    return torch.stack(out)


def within_standard_errors(empirical: torch.Tensor, p: torch.Tensor, n: int, k: float = 4.0) -> bool:
    """|p_hat - p| <= k * sqrt(p (1 - p) / n) (+ a floor for p ~ 0), elementwise."""
    se = (p * (1 - p) / n).sqrt()
    return bool(((empirical - p).abs() <= k * se + 1e-12 + 3.0 / n).all())


# ----------------------------------------------------------------------------- x's sampler
def test_alias_tables_reproduce_their_distribution_exactly():
    g = torch.Generator().manual_seed(0)
    probs = torch.softmax(3 * torch.randn(500, 25, dtype=torch.float64, generator=g), -1)
    probs[:, 7] = 0.0  # an impossible outcome must never be drawn
    probs /= probs.sum(-1, keepdim=True)
    accept, alias = alias_table(probs)
    law = accept / 25 + torch.zeros_like(probs).scatter_add(1, alias, (1 - accept) / 25)
    torch.testing.assert_close(law, probs, rtol=0, atol=1e-14)
    assert (accept[:, 7] == 0).all() and not (alias == 7).any()


def test_sampler_draws_action_and_move_from_their_joint_law():
    """One step from the start cell: the empirical (a, x') law equals pi(a | x) P[a, x, x']."""
    policy = x_policy(types([0.6, 0.2]))
    n = 200_000
    cells, actions = PartnerSampler(policy, SPEC).sample(torch.zeros(n, dtype=torch.long),
                                                         torch.Generator().manual_seed(2), horizon=2)
    joint = torch.zeros(5, C, dtype=torch.float64).index_put_((actions[:, 0], cells[:, 1]),
                                                              torch.ones(n, dtype=torch.float64), accumulate=True) / n
    exact = policy[0, SPEC.start_x][:, None] * single_agent_kernel(SPEC)[:, SPEC.start_x]
    assert within_standard_errors(joint.reshape(-1), exact.reshape(-1), n)
    assert (joint[exact == 0] == 0).all()


def test_sampler_matches_exact_marginals_and_policy():
    theta = types([0.6, 0.2])
    policy = x_policy(theta)[0]
    n = 20_000
    cells, actions = sample_partner_episode(policy.expand(n, -1, -1), SPEC, torch.Generator().manual_seed(1),
                                            horizon=60)
    assert cells.shape == actions.shape == (n, 60) and cells.dtype == actions.dtype == torch.long
    assert (cells[:, 0] == SPEC.start_x).all()
    exact = exact_marginals(policy, 60)
    for t in (1, 3, 10, 30, 59):
        empirical = torch.bincount(cells[:, t], minlength=C).double() / n
        assert within_standard_errors(empirical, exact[t], n), t
    # actions given the cell follow the policy, in the cells visited often enough
    counts = torch.zeros(C, 5, dtype=torch.float64).index_put_((cells.reshape(-1), actions.reshape(-1)),
                                                              torch.ones(cells.numel(), dtype=torch.float64),
                                                              accumulate=True)
    visits = counts.sum(-1)
    for c in visits.nonzero()[:, 0].tolist():
        if visits[c] >= 2000:
            assert within_standard_errors(counts[c] / visits[c], policy[c], int(visits[c])), c


def test_sampler_agrees_with_gathering_env():
    """The env's x and the standalone sampler have the same x-cell distribution (vs the exact one)."""
    theta = types([-0.4, 0.7])
    n, steps = 4000, 12
    env = GatheringEnv(SPEC, batch_size=n, theta=theta[0], seed=3)
    td = env.rollout(steps, break_when_any_done=False)
    env_cells = td["x_cell"][:, -1]  # x's cell at step steps - 1
    cells, _ = sample_partner_episode(x_policy(theta).expand(n, -1, -1), SPEC, torch.Generator().manual_seed(4),
                                      horizon=steps)
    exact = exact_marginals(x_policy(theta)[0], steps)[-1]
    for sample in (env_cells, cells[:, -1]):
        assert within_standard_errors(torch.bincount(sample, minlength=C).double() / n, exact, n)


def test_sampler_start_cells_and_bad_input():
    policy = x_policy(types([0.0, 0.0])).expand(3, -1, -1)
    cells, _ = sample_partner_episode(policy, SPEC, torch.Generator().manual_seed(0), start=torch.tensor([0, 12, 24]),
                                      horizon=2)
    assert cells[:, 0].tolist() == [0, 12, 24]
    with pytest.raises(ValueError, match="policy must have shape"):
        sample_partner_episode(policy[:, :10], SPEC)
    with pytest.raises(ValueError, match="start must be cell indices"):
        sample_partner_episode(policy, SPEC, start=25)


# ----------------------------------------------------------------------------- MCE-IRL
def discounted_fruit_counts(cells: torch.Tensor) -> torch.Tensor:
    """sum_t gamma^(t-1) ([x_t == 4], [x_t == 20]) per row, written out independently of the module."""
    w = GAMMA ** torch.arange(cells.shape[-1], dtype=torch.float64)
    return torch.stack([((cells == SPEC.fruit_cells[0]) * w).sum(-1), ((cells == SPEC.fruit_cells[1]) * w).sum(-1)], -1)


def test_mce_step_equals_eta_times_feature_gap_monte_carlo():
    """theta_2 - theta_1 = eta (mu_hat - mu(theta_1)), mu(theta_1) by averaging 30,000 sampled episodes.

    theta_1 = (0.3, -0.2) (module init), the observed episode is from theta = (0.8, 0.1). Measured:
    the MC mean is within ~1.5 standard errors of the module's exact mu (SE ~0.045 and ~0.009).
    """
    init, eta = types([0.3, -0.2]), 0.001
    module = MCEIRLInference(SPEC, eta=eta, init=(0.3, -0.2))
    cells, actions = sample_runs(types([0.8, 0.1]), 1, seed=5)
    step = (module.infer(cells, actions)[0, 1] - init[0]) / eta  # = mu_hat - mu(theta_1)
    mu_hat = discounted_fruit_counts(cells[0, 0])
    assert mu_hat[0] > 10  # the observed x reached fruit 1: the step is not trivially zero
    mc_cells, _ = sample_runs(init, 30_000, seed=6)
    mc = discounted_fruit_counts(mc_cells[0])
    mu_mc, se = mc.mean(0), mc.std(0) / math.sqrt(mc.shape[0])
    assert ((step - (mu_hat - mu_mc)).abs() <= 4 * se).all(), (step, mu_hat - mu_mc, se)


def test_mce_expected_counts_match_forward_propagation():
    """mu(theta) of the module equals sum_{t<500} gamma^t E[phi(x_t)] by an explicit 500-step loop."""
    module = MCEIRLInference(SPEC)
    thetas = types([0.3, -0.2], [-1.0, 1.0], [0.0, 0.0])
    phi = cell_features(SPEC)
    for theta, mu in zip(thetas, module.expected_counts(thetas)[0]):
        marginals = exact_marginals(x_policy(theta)[0], HORIZON)
        reference = ((GAMMA ** torch.arange(HORIZON, dtype=torch.float64))[:, None] * (marginals @ phi)).sum(0)
        torch.testing.assert_close(mu, reference, rtol=1e-10, atol=1e-10)


def test_mce_clips_to_theta_and_step_path_equals_vectorised_path():
    cells, actions = sample_runs(types([1.0, -1.0]), 2, seed=7)
    module = MCEIRLInference(SPEC, eta=0.1, init=(0.3, 0.0))
    est = module.infer(cells, actions)
    gap = discounted_fruit_counts(cells[0, 0]) - module.expected_counts(types([0.3, 0.0]))[0][0]
    assert gap[0] > 10  # mu(0.3, 0) = (14.6, 1.8); x of type (1, -1) collects ~60 of fruit 1
    assert est[0, 1, 0] == 1.0  # 0.3 + 0.1 * gap_1 > 1: clipped
    torch.testing.assert_close(est[0, 1, 1], (0.1 * gap[1]).clamp(-1, 1), rtol=0, atol=1e-12)
    # the default step-by-step observe loop of the base class gives the same estimates
    state = module.init_state(1)
    everyone = torch.ones(1, dtype=torch.bool)
    for e in range(2):
        state = module.start_episode(state, everyone)
        state = TypeInference.observe_episode(module, state, cells[:, e], actions[:, e])
        state = module.end_episode(state, everyone)
    torch.testing.assert_close(module.estimate(state), est[:, -1], rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- fast solvers vs the dense reference
def test_banded_solve_equals_dense_solve():
    P_pi = torch.einsum("nca,acd->ncd", x_policy(theta_grid(0.5)), single_agent_kernel(SPEC))
    A = torch.eye(C, dtype=torch.float64) - GAMMA * P_pi  # (N, C, C)
    B = torch.randn(len(A), C, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    X = solve_banded_(A.permute(1, 2, 0).contiguous(), B.permute(1, 2, 0).contiguous(), SPEC.size)
    torch.testing.assert_close(X.permute(2, 0, 1), torch.linalg.solve(A, B), rtol=0, atol=1e-12)


def test_banded_soft_bellman_and_feature_counts_equal_the_reference():
    """Cold and warm-started, both solvers to tol=1e-11 (the reference's round-off floor is ~3e-12):
    policies, values and mu agree to ~1e-11, and W = (I - K)^{-1} phi is dV/dtheta (central
    differences, h = 1e-4, on R = phi theta directly: theta + h may leave Theta)."""
    P, phi = single_agent_kernel(SPEC), cell_features(SPEC)
    thetas = torch.cat([theta_grid(0.25), types([1.0, -1.0], [-1.0, 1.0], [0.3, -0.2])])
    reward = partner_reward(thetas, SPEC)
    cold_ref = solve_soft_bellman(reward, P, GAMMA, SPEC.tau, tol=1e-11)
    moved = partner_reward((thetas + 0.05).clamp(-1, 1), SPEC)
    for fast, ref in ((solve_soft_bellman_banded(reward, P, GAMMA, SPEC.tau, tol=1e-11), cold_ref),
                      (solve_soft_bellman_banded(moved, P, GAMMA, SPEC.tau, tol=1e-11, v0=cold_ref.v),
                       solve_soft_bellman(moved, P, GAMMA, SPEC.tau, tol=1e-11, v0=cold_ref.v))):
        torch.testing.assert_close(fast.policy, ref.policy, rtol=0, atol=1e-10)  # measured: <= 7.5e-12
        torch.testing.assert_close(fast.v, ref.v, rtol=1e-11, atol=1e-10)
        mu_ref = expected_feature_counts(ref.policy, P, phi, SPEC.start_x, GAMMA, HORIZON)
        mu, W = expected_feature_counts_banded(fast.policy, P, phi, start=SPEC.start_x, gamma=GAMMA, horizon=HORIZON)
        torch.testing.assert_close(mu, mu_ref, rtol=1e-10, atol=1e-12)
        # the same policy in both: only the linear algebra differs
        mu_same, _ = expected_feature_counts_banded(ref.policy, P, phi, start=SPEC.start_x, gamma=GAMMA,
                                                    horizon=HORIZON)
        torch.testing.assert_close(mu_same, mu_ref, rtol=1e-12, atol=1e-12)
    _, W = expected_feature_counts_banded(cold_ref.policy, P, phi, start=SPEC.start_x, gamma=GAMMA, horizon=HORIZON)
    h = 1e-4
    for f in range(2):
        step = torch.zeros(2, dtype=torch.float64)
        step[f] = h
        up, down = (solve_soft_bellman((thetas + s) @ phi.T, P, GAMMA, SPEC.tau, tol=1e-11).v
                    for s in (step, -step))
        torch.testing.assert_close(W[..., f], (up - down) / (2 * h), rtol=0, atol=1e-4)  # measured: 1.2e-5, O(h^2)
    # one row: the features are not overwritten by the in-place solve
    expected_feature_counts_banded(cold_ref.policy[:1], P, phi, start=SPEC.start_x, gamma=GAMMA, horizon=HORIZON)
    assert torch.equal(phi, cell_features(SPEC))


def test_banded_feature_counts_refuse_a_kernel_off_the_stencil():
    """d0^T K^H runs on the 5-point stencil: a kernel that jumps further is refused, not miscounted."""
    P, phi = single_agent_kernel(SPEC), cell_features(SPEC)
    policy = x_policy(theta_grid(1.0))
    jumpy = P.clone()
    jumpy[:, 0, 0] -= 0.1
    jumpy[:, 0, 24] += 0.1  # from the corner to the far corner
    with pytest.raises(ValueError, match="5-point neighbourhood"):
        expected_feature_counts_banded(policy, jumpy, phi, start=SPEC.start_x, gamma=GAMMA, horizon=HORIZON)
    mu_dense = expected_feature_counts(policy, jumpy, phi, SPEC.start_x, GAMMA, HORIZON)  # the reference takes it
    assert torch.isfinite(mu_dense).all()


# ----------------------------------------------------------------------------- the one inference pass
def pass_modules() -> dict[str, TypeInference]:
    return {"mce": MCEIRLInference(SPEC), "mce_fast": MCEIRLInference(SPEC, eta=0.01, init=(0.5, -0.5)),
            "bayes": BayesInference(SPEC), "map": BayesInference(SPEC, emit="map"),
            "coarse": BayesInference(SPEC, grid_step=0.25)}


def test_one_pass_equals_the_reference_loop_on_the_same_episodes():
    """Every module of the pass on one draw of episodes, fed in several blocks, against the
    reference (the episode-by-episode updates with the dense solvers, as first written).
    Measured: MCE-IRL within 2e-11 over 40 episodes, Bayes identical."""
    theta = theta_grid(0.5).repeat_interleave(2, 0)  # includes (1, -1), (-1, 1) and the corners
    cells, actions = sample_runs(theta, 40, seed=11)
    modules = pass_modules()
    ref = reference_pass(modules, cells, actions)
    fast = inference_pass(modules, rows=len(theta), episodes=40, draw=given_episodes(cells, actions), per_draw=15)
    for name in modules:
        assert fast[name].shape == (len(theta), 41, 2)
        torch.testing.assert_close(fast[name], ref[name], rtol=0, atol=1e-10, msg=name)
    assert (fast["mce"][:, -1] - fast["mce"][:, 0]).abs().amax() > 0.01  # the estimates did move


def test_one_pass_emits_before_each_episode_with_posteriors():
    theta = types([0.2, -0.5], [-0.7, 0.9], [1.0, 1.0])
    cells, actions = sample_runs(theta, 5, seed=12)
    modules = pass_modules()
    seen = []
    out = inference_pass(modules, rows=3, episodes=5, draw=given_episodes(cells, actions), per_draw=2,
                         on_episode=lambda e, inferred: seen.append((e, inferred)), with_posterior=True)
    assert [e for e, _ in seen] == list(range(5))
    bayes = modules["bayes"]
    for e, inferred in seen:
        for name in modules:
            torch.testing.assert_close(inferred[name]["theta_t"], out[name][:, e], rtol=0, atol=0)
        assert "theta_posterior" not in inferred["mce"].keys()
        # the posterior emitted for episode e is the one after episodes 1..e-1, by the step-by-step path
        state = bayes.init_state(3)
        everyone = torch.ones(3, dtype=torch.bool)
        for j in range(e):
            state = bayes.end_episode(bayes.observe_episode(bayes.start_episode(state, everyone), cells[:, j],
                                                            actions[:, j]), everyone)
        torch.testing.assert_close(inferred["bayes"]["theta_posterior"], bayes.posterior(state), rtol=0, atol=1e-12)


def test_protocol_simulation_and_infer_share_one_pass():
    """The exact evaluator's pass, simulate_inference and infer give the same estimates for the same draw."""
    from rp_torchrl.evaluation.protocol import _inference_pass
    from rp_torchrl.inference.run import streamed_episodes

    grid, runs, E, seed = theta_grid(1.0), 2, 6, 3
    type_idx = torch.arange(len(grid)).repeat_interleave(runs)
    module = MCEIRLInference(SPEC, eta=0.01)
    keys = torch.arange(len(grid))
    protocol = _inference_pass(module, SPEC, partner_policy=x_policy(grid), types=grid, type_keys=keys, runs=runs,
                               episodes=E, seed=seed, sample_rows=54, store=True)  # 3 episodes a draw
    # the protocol's draws are per-type streams: the same episodes, drawn at once, through infer
    streamed = streamed_episodes(PartnerSampler(x_policy(grid), SPEC), type_idx, type_keys=keys, runs=runs, seed=seed)
    cells, actions = (x.long() for x in streamed(0, E))
    torch.testing.assert_close(module.infer(cells, actions)[:, :E], protocol, rtol=0, atol=0)
    simulated = simulate_inference({"m": module}, grid[type_idx], E, SPEC,
                                   generator=torch.Generator().manual_seed(seed), rows_per_chunk=54)["m"]
    g = torch.Generator().manual_seed(seed)
    sampler = PartnerSampler(x_policy(grid), SPEC)
    draws = [sampler.sample(type_idx.repeat_interleave(3), g) for _ in range(2)]
    cells = torch.cat([c.view(len(type_idx), 3, -1) for c, _ in draws], 1)
    actions = torch.cat([a.view(len(type_idx), 3, -1) for _, a in draws], 1)
    torch.testing.assert_close(module.infer(cells, actions), simulated, rtol=0, atol=0)


# ----------------------------------------------------------------------------- 1000 episodes on a subset
@pytest.fixture(scope="module")
def thousand_episodes():
    """Theta_0.5 (25 types, incl. (1, -1) and (-1, 1)), one run each, 1,000 episodes; both modules
    see the same episodes. About 13 s on this 2-core machine."""
    theta = theta_grid(0.5)
    est = simulate_inference({"mce": MCEIRLInference(SPEC), "bayes": BayesInference(SPEC)}, theta, 1000, SPEC,
                             generator=torch.Generator().manual_seed(0))
    return theta, est


def mean_error(theta, est, episode: int) -> float:
    """Average of |theta_e - theta_test| over the types at episode e (theta_e is est[:, e - 1])."""
    return inference_error(est[:, episode - 1], theta).mean().item()


def test_mce_on_extreme_types_matches_x_policy_not_theta(thousand_episodes):
    """SPEC's MCE-IRL cannot bring (1, -1) or (-1, 1) within 0.3; it matches x's behaviour instead.

    For theta_test = (1, -1) x walks to fruit 1 and stays there; it almost never sees fruit 2.
    Once theta_1 ~ 1, every type (1, b) with b <= ~0 sends x to fruit 1 too, so mu_2(theta) and
    mu_hat_2 are both ~0.03 and the theta_2 step is ~eta * 0.03 = 3e-5 per episode: after 1,000
    episodes theta_2 has moved from 0 only to ~-0.03. Measured over 16 runs (both types, seeds
    0-2 of this fixture and 5 more runs each): the favoured coordinate 0.95..1.0, the other
    -0.034..-0.024, so |theta_e - theta_test| = 0.967..0.977 (not < 0.3). The types are not
    identifiable from x's behaviour (the paper's point): the policy distance (occupancy-weighted
    total variation of x's policies) is 0.0001..0.0103, against 0.338 for the prior (0, 0).
    (-1, 1) is the mirror image.
    """
    theta, est = thousand_episodes
    for target in ([1.0, -1.0], [-1.0, 1.0]):
        i = int(((theta - types(target)).norm(dim=-1) < 1e-9).nonzero()[0, 0])
        final = est["mce"][i, 999]  # theta_1000
        favoured = 0 if target[0] == 1.0 else 1
        assert final[favoured] > 0.9
        assert -0.1 < final[1 - favoured] < 0.0
        assert 0.9 < (final - theta[i]).norm() < 1.0
        prior_distance = partner_policy_distance(types([0.0, 0.0]), theta[i], SPEC).item()
        assert prior_distance > 0.3
        assert partner_policy_distance(final, theta[i], SPEC).item() < 0.03


def test_average_error_decreases_from_episode_1_to_1000(thousand_episodes):
    """Measured (seeds 0-2): MCE 0.937, 0.744, 0.51, 0.32; Bayes 0.937, 0.25-0.26, 0.11-0.19, 0.05-0.08
    at episodes 1, 10, 100, 1000 (episode 1 is the prior (0, 0) for both)."""
    theta, est = thousand_episodes
    for name in ("mce", "bayes"):
        errors = [mean_error(theta, est[name], e) for e in (1, 10, 100, 1000)]
        assert errors[0] > errors[1] > errors[2] > errors[3], (name, errors)
    assert mean_error(theta, est["mce"], 1000) < 0.4
    assert mean_error(theta, est["bayes"], 1000) < 0.15


def test_bayes_error_below_mce_at_episodes_10_and_100(thousand_episodes):
    theta, est = thousand_episodes
    for e in (10, 100):
        assert mean_error(theta, est["bayes"], e) < mean_error(theta, est["mce"], e), e


# ----------------------------------------------------------------------------- Bayes
def test_bayes_posterior_concentrates_on_identifiable_types():
    """> 0.9 of the posterior within 0.1 of theta_test after 10 episodes, 2 runs each.

    Types with both fruits about equally attractive: x's split between them shows both values.
    Measured over 50 runs each: the smallest mass was 0.93, 0.994 and 0.999. Most of Theta_0.1
    is not this identifiable in 10 episodes (only ~7% of its types reach 0.9 in every run).
    """
    thetas = types([0.3, 0.4], [0.4, 0.4], [0.5, 0.4]).repeat_interleave(2, 0)
    cells, actions = sample_runs(thetas, 10, seed=8)
    module = BayesInference(SPEC)
    state = module.init_state(len(thetas))
    everyone = torch.ones(len(thetas), dtype=torch.bool)
    for e in range(10):
        state = module.end_episode(module.observe_episode(module.start_episode(state, everyone), cells[:, e],
                                                          actions[:, e]), everyone)
    post = module.posterior(state)
    assert post.shape == (len(thetas), 441)
    torch.testing.assert_close(post.sum(-1), torch.ones(len(thetas), dtype=torch.float64))
    near = (module.grid[None] - thetas[:, None]).norm(dim=-1) <= 0.1 + 1e-9
    assert ((post * near).sum(-1) > 0.9).all()
    # the MAP module sees the same data: its estimate is inside that ball
    map_est = BayesInference(SPEC, emit="map").infer(cells, actions)[:, -1]
    assert (inference_error(map_est, thetas) <= 0.1 + 1e-9).all()


def test_bayes_uniform_prior_and_map_ties_lowest_index():
    """Prior: mean (0, 0), MAP grid point 0. Staying in cell 0 is equally likely under (a, b) and
    (b, a) (the reflection (r, c) -> (c, r) fixes cell 0 and swaps the fruits): a tie, lowest index."""
    module = BayesInference(SPEC)
    state = module.init_state(2)
    torch.testing.assert_close(module.estimate(state), torch.zeros(2, 2, dtype=torch.float64))
    assert torch.equal(BayesInference(SPEC, emit="map").estimate(state), types([-1.0, -1.0], [-1.0, -1.0]))
    stay = torch.full((1, 1, 3), 4)
    start = torch.zeros((1, 1, 3), dtype=torch.long)
    # measured: the two tied log-likelihoods differ by 1.6e-12 per step (round-off), (1, 1) is lower
    for grid in ([[0.2, 0.6], [0.6, 0.2], [1.0, 1.0]], [[0.6, 0.2], [0.2, 0.6], [1.0, 1.0]]):
        est = BayesInference(SPEC, grid_points=grid, emit="map").infer(start, stay)[0, -1]
        assert est.tolist() == grid[0]


def test_bayes_custom_grid_and_update_modes_agree():
    cells, actions = sample_runs(types([0.2, -0.5], [-0.7, 0.9]), 3, seed=9)
    grid = theta_grid(0.25)
    episode = BayesInference(SPEC, grid_points=grid, update_every="episode")
    step = BayesInference(SPEC, grid_points=grid, update_every="step")
    assert episode.posterior_size == step.posterior_size == 81
    torch.testing.assert_close(episode.infer(cells, actions), step.infer(cells, actions), rtol=0, atol=1e-10)
    # the per-step path (observe, as the transform calls it), not the vectorised observe_episode
    N, E, T = cells.shape
    everyone = torch.ones(N, dtype=torch.bool)
    state = step.new_partner(step.init_state(N), everyone)
    for e in range(E):
        state = step.start_episode(state, everyone)
        for t in range(T):
            state = step.observe(state, torch.full((N,), t), cells[:, e, t], actions[:, e, t])
        state = step.end_episode(state, everyone)
        torch.testing.assert_close(step.estimate(state), episode.infer(cells[:, : e + 1], actions[:, : e + 1])[:, -1],
                                   rtol=0, atol=1e-10)


# ----------------------------------------------------------------------------- one interface, two paths
def rollout_estimates(module: TypeInference, thetas: torch.Tensor, episodes: int, seed: int):
    """theta_t of the transform during env.rollout, and x's cells / actions of the same rollout."""
    env = TransformedEnv(GatheringEnv(SPEC, batch_size=len(thetas), theta=thetas, seed=seed), ThetaTransform(module))
    td = env.rollout(episodes * HORIZON, break_when_any_done=False)
    B = len(thetas)
    cells = td["x_cell"].reshape(B, episodes, HORIZON)
    actions = td["next", "x_action"].reshape(B, episodes, HORIZON)
    return env, td, cells, actions


@pytest.mark.parametrize("make", [lambda: MCEIRLInference(SPEC), lambda: BayesInference(SPEC, update_every="episode"),
                                  lambda: BayesInference(SPEC, update_every="step", emit="mean")],
                         ids=["mce", "bayes-episode", "bayes-step"])
def test_transform_and_standalone_give_the_same_estimates(make):
    module = make()
    thetas = types([1.0, -1.0], [0.5, 0.5], [-0.3, 0.7])
    E, B = 3, 3
    env, td, cells, actions = rollout_estimates(module, thetas, E, seed=0)
    standalone = module.infer(cells, actions)  # (B, E + 1, 2)
    theta_t = td["theta_t"].reshape(B, E, HORIZON, 2)
    per_episode = torch.cat([theta_t[:, :, 0], td["next", "theta_t"][:, -1:]], 1).double()
    torch.testing.assert_close(per_episode, standalone, rtol=0, atol=1e-6)
    assert (standalone[:, 1:] - standalone[:, :1]).abs().amax() > 0.01  # the estimates did move
    if module.update_every == "episode":
        assert (theta_t == theta_t[:, :, :1]).all()  # fixed inside each episode
    else:
        # after every step: softmax of the running sum of log pi(a_t | x_t), written out here
        log_pi = x_policy(module.grid).log()  # (K, C, A)
        flat_cells, flat_actions = cells.reshape(B, -1), actions.reshape(B, -1)
        running = log_pi[:, flat_cells, flat_actions].permute(1, 2, 0).cumsum(1)  # (B, E*T, K)
        expected = torch.softmax(running, -1) @ module.grid
        torch.testing.assert_close(td["next", "theta_t"].double(), expected, rtol=0, atol=1e-6)
    if module.posterior_size is not None:
        post = td["next", "theta_posterior"][:, -1].double()
        torch.testing.assert_close(post, module.posterior(env.transform.state), rtol=0, atol=1e-6)
        torch.testing.assert_close(post.sum(-1), torch.ones(B, dtype=torch.float64), rtol=0, atol=1e-5)
        torch.testing.assert_close(post @ module.grid, standalone[:, -1], rtol=0, atol=1e-5)


@pytest.mark.parametrize("make", [lambda: MCEIRLInference(SPEC),
                                  lambda: BayesInference(SPEC, update_every="step", emit="map")],
                         ids=["mce", "bayes-step-map"])
def test_transform_specs_and_new_partners_restart_from_the_prior(make):
    """With a type sampler every reset brings a new partner: the estimate goes back to the prior."""
    module = make()
    env = TransformedEnv(GatheringEnv(SPEC, batch_size=2, seed=1), ThetaTransform(module))
    check_env_specs(env)
    td = env.rollout(2 * HORIZON, break_when_any_done=False)
    prior = module.estimate(module.init_state(2)).float()
    assert (td["next", "theta_t"][:, HORIZON - 1] != prior).any()  # it moved during episode 1
    torch.testing.assert_close(td["theta_t"][:, HORIZON], prior, rtol=0, atol=0)  # new partner: prior again
    assert not torch.equal(td["theta"][:, 0], td["theta"][:, HORIZON])  # the partner did change


# ----------------------------------------------------------------------------- bad input
def test_bad_configuration_raises_clear_errors():
    with pytest.raises(ValueError, match=r"inference\.grid_points must lie in Theta"):
        BayesInference(SPEC, grid_points=[[0.0, 0.0], [0.5, 1.5]])
    with pytest.raises(ValueError, match=r"inference\.grid_points must have shape \(K, 2\)"):
        BayesInference(SPEC, grid_points=[0.0, 0.5, 1.0])
    with pytest.raises(ValueError, match=r"inference\.grid_step"):
        BayesInference(SPEC, grid_step=0.3)
    with pytest.raises(ValueError, match=r"inference\.update_every must be one of \('episode', 'step'\)"):
        BayesInference(SPEC, update_every="sometimes")
    with pytest.raises(ValueError, match=r"inference\.emit must be one of \('mean', 'map'\)"):
        BayesInference(SPEC, emit="median")
    for eta in (0, 0.0, -0.001, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"inference\.eta must be a finite number > 0"):
            MCEIRLInference(SPEC, eta=eta)
    with pytest.raises(ValueError, match=r"inference\.init must lie in Theta"):
        MCEIRLInference(SPEC, init=(0.0, 2.0))


@pytest.mark.parametrize("make", [lambda: MCEIRLInference(SPEC), lambda: BayesInference(SPEC)], ids=["mce", "bayes"])
def test_bad_trajectories_raise_clear_errors(make):
    module = make()
    cells = torch.zeros(2, 1, HORIZON, dtype=torch.long)
    actions = torch.zeros(2, 1, HORIZON, dtype=torch.long)
    with pytest.raises(ValueError, match="same shape"):
        module.infer(cells, actions[:, :, :-1])
    with pytest.raises(ValueError, match=r"x_cells must be cell indices in 0\.\.24"):
        module.infer(cells + 25, actions)
    with pytest.raises(ValueError, match=r"x_cells must be cell indices in 0\.\.24"):
        module.infer(cells - 1, actions)
    with pytest.raises(ValueError, match=r"x_actions must be action ids in 0\.\.4"):
        module.infer(cells, actions + 5)
    with pytest.raises(ValueError, match="integer"):
        module.infer(cells.double(), actions.double())
    with pytest.raises(ValueError, match=r"shape \(N, E, T\)"):
        module.infer(cells[0], actions[0])
    state = module.init_state(2)
    with pytest.raises(ValueError, match="x_cells must be cell indices"):
        module.observe(state, torch.zeros(2, dtype=torch.long), torch.tensor([3, 25]), torch.tensor([0, 0]))
    with pytest.raises(ValueError, match=r"x_cells must have shape \(N, T\) with N = 2"):
        module.observe_episode(state, cells[:1, 0], actions[:1, 0])


def test_mce_refuses_partial_episodes():
    module = MCEIRLInference(SPEC)
    with pytest.raises(ValueError, match="whole episodes of env.horizon = 500"):
        module.infer(torch.zeros(1, 1, 100, dtype=torch.long), torch.zeros(1, 1, 100, dtype=torch.long))


@pytest.mark.parametrize("emit", ["mean", "map"])
def test_bayes_estimate_and_posterior_in_one_call_equal_the_two_calls(emit):
    cells, actions = sample_runs(types([0.2, -0.5], [-0.7, 0.9]), 2, seed=3)
    module = BayesInference(SPEC, grid_step=0.25, emit=emit)
    everyone = torch.ones(2, dtype=torch.bool)
    state = module.new_partner(module.init_state(2), everyone)
    for e in range(2):
        state = module.end_episode(module.observe_episode(module.start_episode(state, everyone), cells[:, e],
                                                          actions[:, e]), everyone)
    theta, posterior = module.estimate_and_posterior(state)
    assert torch.equal(theta, module.estimate(state)) and torch.equal(posterior, module.posterior(state))
    assert not torch.equal(posterior, torch.full_like(posterior, 1 / 81))  # the episodes moved it
