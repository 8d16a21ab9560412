"""Properties of the exact tabular model (rp_torchrl.game), checked against independent references."""

import math

import pytest
import torch

from rp_torchrl.game import (DenseMDP, GameSpec, bellman_optimality_residual, best_response, cell_features,
                             discounted_return, episode_return, evaluate_policy, expected_feature_counts,
                             gathering_mdp, greedy_policy, joint_reward, policy_probs, single_agent_kernel,
                             soft_bellman_policy, start_distribution, theta_grid)
from rp_torchrl.game.soft_bellman import soft_bellman_residual

SPEC = GameSpec()
THETAS = torch.tensor([[1.0, -1.0], [-1.0, 1.0], [0.5, 0.5], [-1.0, -1.0], [0.3, -0.7]], dtype=torch.float64)


# ----------------------------------------------------------------- kernel
def test_kernel_rows_sum_to_one():
    P = single_agent_kernel(SPEC)
    assert P.shape == (5, 25, 25)
    torch.testing.assert_close(P.sum(-1), torch.ones(5, 25, dtype=torch.float64), rtol=0, atol=1e-15)
    assert (P >= 0).all()


def _row(entries):
    row = torch.zeros(25, dtype=torch.float64)
    for cell, p in entries.items():
        row[cell] += p
    return row


@pytest.mark.parametrize("action, cell, expected", [
    # corner (0, 0): up and left leave the grid, so their mass stays on the cell
    (0, 0, {0: 0.8 + 0.05 + 0.05, 5: 0.05, 1: 0.05}),       # up
    (3, 0, {1: 0.8 + 0.05, 0: 0.05 + 0.05, 5: 0.05}),       # right
    (4, 0, {0: 0.8 + 0.05 + 0.05, 5: 0.05, 1: 0.05}),       # stay == up on a corner
    # top edge (0, 2): only "up" leaves the grid
    (2, 2, {7: 0.8 + 0.05, 2: 0.05, 1: 0.05, 3: 0.05}),     # down
    (0, 2, {2: 0.8 + 0.05, 7: 0.05, 1: 0.05, 3: 0.05}),     # up -> stays
    # centre (2, 2) = 12: every move is inside the grid
    (1, 12, {11: 0.85, 7: 0.05, 17: 0.05, 13: 0.05}),       # left
    (4, 12, {12: 0.8, 7: 0.05, 11: 0.05, 17: 0.05, 13: 0.05}),  # stay
])
def test_kernel_rows_match_hand_computation(action, cell, expected):
    P = single_agent_kernel(SPEC)
    torch.testing.assert_close(P[action, cell], _row(expected), rtol=0, atol=1e-15)


def test_features_and_reward():
    phi = cell_features(SPEC)
    assert phi[4].tolist() == [1.0, 0.0] and phi[20].tolist() == [0.0, 1.0] and phi.sum() == 2
    R = joint_reward(torch.tensor([0.7, -0.4], dtype=torch.float64), SPEC)
    assert R.shape == (25, 25)
    assert R[0, 4] == pytest.approx(0.7)           # y on fruit 1, x far away
    assert R[12, 20] == pytest.approx(-0.4)
    assert R[3, 3] == pytest.approx(-5.0)           # collision
    assert R[3, 8] == pytest.approx(-2.0)           # vertical neighbour
    assert R[4, 3] == pytest.approx(-2.0)           # x on fruit 1, y beside it
    assert R[0, 6] == pytest.approx(0.0)            # diagonal is not adjacent
    team = joint_reward(torch.tensor([0.7, -0.4], dtype=torch.float64), GameSpec(partner_reward=True))
    assert team[4, 20] == pytest.approx(0.7 - 0.4)


# ------------------------------------------------------------- soft Bellman
def test_soft_bellman_policy_satisfies_the_soft_bellman_equation():
    sol = soft_bellman_policy(THETAS, SPEC)
    P = single_agent_kernel(SPEC)
    reward = THETAS @ cell_features(SPEC).T
    assert soft_bellman_residual(sol.v, reward, P, SPEC.gamma, SPEC.tau).max() < 1e-8
    # Q(c, a) = R(c) + gamma sum_c' P V and pi = exp(Q - V)
    q = reward[..., None] + SPEC.gamma * torch.einsum("acd,bd->bca", P, sol.v)
    torch.testing.assert_close(sol.q, q, rtol=0, atol=1e-9)
    torch.testing.assert_close(sol.policy, torch.exp(q - sol.v[..., None]), rtol=0, atol=1e-9)
    torch.testing.assert_close(sol.policy.sum(-1), torch.ones(len(THETAS), 25, dtype=torch.float64))


def test_soft_bellman_equals_plain_soft_value_iteration():
    """The Newton solver against docs/game.md's own procedure: soft VI to a sup-norm change < 1e-10."""
    theta = THETAS[:2]
    P = single_agent_kernel(SPEC)
    reward = theta @ cell_features(SPEC).T
    v = torch.zeros_like(reward)
    for _ in range(20000):
        v_new = torch.logsumexp(reward[..., None] + SPEC.gamma * torch.einsum("acd,bd->bca", P, v), -1)
        done = (v_new - v).abs().max() < 1e-10
        v = v_new
        if done:
            break
    torch.testing.assert_close(soft_bellman_policy(theta, SPEC).v, v, rtol=0, atol=1e-7)


def test_soft_bellman_temperature_and_preference():
    # x heads for the fruit it likes: from the start (0, 0) towards cell 4 means "right"
    pi = soft_bellman_policy(torch.tensor([[1.0, -1.0]], dtype=torch.float64), SPEC).policy[0]
    assert pi[0].argmax() == 3
    cold = soft_bellman_policy(torch.tensor([[1.0, -1.0]], dtype=torch.float64), GameSpec(tau=0.1)).policy[0]
    assert cold[0, 3] > pi[0, 3]  # a lower temperature is more decisive


def test_expected_feature_counts_equal_a_forward_sum():
    sol = soft_bellman_policy(THETAS, SPEC)
    P, phi = single_agent_kernel(SPEC), cell_features(SPEC)
    mu = expected_feature_counts(sol.policy, P, phi, SPEC.start_x, SPEC.gamma, SPEC.horizon)
    Px = torch.einsum("bca,acd->bcd", sol.policy, P)
    d = torch.zeros(len(THETAS), 25, dtype=torch.float64)
    d[:, SPEC.start_x] = 1
    ref = torch.zeros(len(THETAS), 2, dtype=torch.float64)
    for t in range(SPEC.horizon):
        ref += SPEC.gamma**t * d @ phi
        d = torch.einsum("bc,bcd->bd", d, Px)
    torch.testing.assert_close(mu, ref, rtol=0, atol=1e-10)


# --------------------------------------------------------- best responses
@pytest.fixture(scope="module")
def solved():
    mdp = gathering_mdp(THETAS, SPEC)
    return mdp, best_response(mdp)


def test_best_response_satisfies_bellman_optimality(solved):
    mdp, br = solved
    assert bellman_optimality_residual(mdp, br.q).max() < 1e-6
    # V* is the value of the returned (tie-broken) table, evaluated independently
    torch.testing.assert_close(evaluate_policy(mdp, br.policy), br.v, rtol=0, atol=1e-8)


def test_best_response_beats_random_deterministic_policies(solved):
    mdp, br = solved
    J_star = discounted_return(mdp, br.policy)
    gen = torch.Generator().manual_seed(0)
    for b in range(2):
        sub = mdp.select(torch.full((100,), b))
        random_tables = torch.randint(0, 5, (100, 625), generator=gen)
        assert (discounted_return(sub, random_tables) < J_star[b]).all()


def test_ties_go_to_the_lowest_action():
    q = torch.tensor([[[1.0, 2.0, 2.0 - 1e-10, 0.0, 2.0]]], dtype=torch.float64)
    assert greedy_policy(q).item() == 1
    q = torch.tensor([[[1.0, 2.0, 2.0 + 2e-9, 0.0, 2.0]]], dtype=torch.float64)
    assert greedy_policy(q).item() == 2
    # on the top row "up" and "stay" have the same kernel row, so they always tie: "up" (0) wins
    mdp = gathering_mdp(THETAS[:1], SPEC)
    br = best_response(mdp)
    top_row = torch.tensor([x * 25 + y for x in range(25) for y in range(1, 4)])
    q = br.q[0, top_row]
    tied = (q[:, 0] - q[:, 4]).abs() < 1e-9
    assert tied.all()
    assert not (br.policy[0, top_row] == 4).any()


# ------------------------------------------------------ J, G and a dense cross-check
def _dense_gathering(theta: torch.Tensor, spec: GameSpec) -> DenseMDP:
    """y's MDP with an explicit (S, A, S) kernel: feasible only for small grids."""
    P = single_agent_kernel(spec)
    pi_x = soft_bellman_policy(theta, spec).policy
    Px = torch.einsum("bxa,axz->bxz", pi_x, P)
    C = spec.num_cells
    T = torch.einsum("bxz,ayw->bxyazw", Px, P).reshape(len(theta), C * C, 5, C * C)
    R = joint_reward(theta, spec).reshape(len(theta), -1)
    return DenseMDP(T, R, start_distribution(spec, (len(theta),)), spec.gamma)


def test_factored_model_equals_dense_model_on_a_small_grid():
    spec = GameSpec(size=3, fruit_cells=(2, 6), start_x=0, start_y=8, horizon=40)
    theta = torch.tensor([[1.0, -0.5], [-0.2, 0.9]], dtype=torch.float64)
    fac, dense = gathering_mdp(theta, spec), _dense_gathering(theta, spec)
    assert fac.bandwidth == spec.size
    v = torch.randn(2, 81, dtype=torch.float64)
    torch.testing.assert_close(fac.backup(v), dense.backup(v), rtol=0, atol=1e-12)
    br_f, br_d = best_response(fac), best_response(dense)
    assert torch.equal(br_f.policy, br_d.policy)
    torch.testing.assert_close(br_f.q, br_d.q, rtol=0, atol=1e-9)
    stochastic = torch.softmax(torch.randn(2, 81, 5, dtype=torch.float64), -1)
    for policy in (br_f.policy, stochastic):
        torch.testing.assert_close(discounted_return(fac, policy), discounted_return(dense, policy), rtol=0, atol=1e-9)
        torch.testing.assert_close(episode_return(fac, policy, 40), episode_return(dense, policy, 40),
                                   rtol=0, atol=1e-9)


def test_j_equals_the_discounted_sum_and_g_the_undiscounted_one():
    """J against a long truncated sum of E[R(s_t)] (independent of the linear solve)."""
    mdp = gathering_mdp(THETAS[:2], SPEC)
    policy = torch.softmax(torch.randn(2, 625, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1)), -1)
    d, J, G = mdp.start.clone(), torch.zeros(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    for t in range(3000):  # gamma^3000 * 7 / (1 - gamma) < 1e-10
        r = (d * mdp.reward).sum(-1)
        J += SPEC.gamma**t * r
        if t < SPEC.horizon:
            G += r
        d = mdp.propagate(d, policy)
    torch.testing.assert_close(discounted_return(mdp, policy), J, rtol=0, atol=1e-8)
    torch.testing.assert_close(episode_return(mdp, policy, SPEC.horizon), G, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_solving_the_whole_grid():
    """All 441 types of Theta_0.1: best responses, J and G, consistent with one another."""
    thetas = theta_grid(0.1)
    mdp = gathering_mdp(thetas, SPEC)
    br = best_response(mdp)
    J = discounted_return(mdp, br.policy)
    torch.testing.assert_close(J, br.v[:, SPEC.start_state], rtol=0, atol=1e-8)
    G = episode_return(mdp, br.policy, SPEC.horizon)
    uniform = torch.full((441, 625, 5), 0.2, dtype=torch.float64)
    assert (G > episode_return(mdp, uniform, SPEC.horizon)).all()
    assert bellman_optimality_residual(mdp, br.q).max() < 1e-6


# ------------------------------------------------------------ Theorem 1
def test_theorem_1_gold_end_instance():
    """The paper's two-state instance: x plays a1 (theta_1) or a2 (theta_2) in gold; y stays in
    gold only by matching x. J = r/(1 - p gamma) for pi(a1 | gold) = p."""
    gamma, r_max = 0.99, 1.0
    T = torch.zeros(2, 2, 2, 2, dtype=torch.float64)  # (theta, s, a, s'), s: 0 gold, 1 end
    T[0, 0, 0, 0] = 1.0  # theta_1: x plays a1, so y's a1 keeps gold
    T[0, 0, 1, 1] = 1.0
    T[1, 0, 1, 0] = 1.0  # theta_2: x plays a2
    T[1, 0, 0, 1] = 1.0
    T[:, 1, :, 1] = 1.0  # end is absorbing
    R = torch.tensor([[r_max, 0.0]] * 2, dtype=torch.float64)
    d0 = torch.tensor([[1.0, 0.0]] * 2, dtype=torch.float64)
    mdp = DenseMDP(T, R, d0, gamma)
    half = torch.full((2, 2, 2), 0.5, dtype=torch.float64)
    torch.testing.assert_close(discounted_return(mdp, half),
                               torch.full((2,), r_max / (1 - gamma / 2), dtype=torch.float64))
    br = best_response(mdp)
    assert br.policy[:, 0].tolist() == [0, 1]
    torch.testing.assert_close(discounted_return(mdp, br.policy),
                               torch.full((2,), r_max / (1 - gamma), dtype=torch.float64))
    # the best response to one type is arbitrarily bad for the other: J = r_max (one step of gold)
    swapped = br.policy.flip(0)
    torch.testing.assert_close(discounted_return(mdp, swapped), torch.full((2,), r_max, dtype=torch.float64))


# ------------------------------------------------------------ bad input
@pytest.mark.parametrize("kwargs, field", [
    ({"fruit_cells": (4, 25)}, "env.fruit_cells[1]"),
    ({"fruit_cells": (-1, 20)}, "env.fruit_cells[0]"),
    ({"start_x": 25}, "env.start_x"),
    ({"start_y": -1}, "env.start_y"),
    ({"gamma": 1.0}, "env.gamma"),
    ({"gamma": -0.1}, "env.gamma"),
    ({"move_success": 1.5}, "env.move_success"),
    ({"horizon": 0}, "env.horizon"),
    ({"tau": 0.0}, "env.tau"),
])
def test_bad_game_spec_is_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")) as err:
        GameSpec(**kwargs)
    assert "must be" in str(err.value)


@pytest.mark.parametrize("theta", [[1.5, 0.0], [0.0, -1.01], [float("nan"), 0.0]])
def test_theta_outside_theta_is_refused(theta):
    with pytest.raises(ValueError, match=r"theta must"):
        soft_bellman_policy(torch.tensor([theta], dtype=torch.float64), SPEC)


def test_theta_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        soft_bellman_policy(torch.zeros(3, 3, dtype=torch.float64), SPEC)


def test_bad_policy_tables_are_refused():
    with pytest.raises(ValueError, match=r"0\.\.4"):
        policy_probs(torch.full((1, 625), 5), 5)
    with pytest.raises(ValueError, match="sum to 1"):
        policy_probs(torch.full((1, 625, 5), 0.3, dtype=torch.float64), 5)


def test_grid_step_must_divide_two():
    assert theta_grid(0.1).shape == (441, 2) and theta_grid(0.25).shape == (81, 2) and theta_grid(1).shape == (9, 2)
    # row-major, theta_1 outer
    assert theta_grid(1)[:4].tolist() == [[-1, -1], [-1, 0], [-1, 1], [0, -1]]
    for bad in (0.0, -0.5, 2.5, 0.3):
        with pytest.raises(ValueError, match="eps"):
            theta_grid(bad)


def test_model_runs_on_the_device_of_its_inputs():
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        theta = THETAS[:2].to(device)
        mdp = gathering_mdp(theta, SPEC)
        br = best_response(mdp)
        assert br.policy.device.type == device and mdp.partner_kernel.device.type == device
        assert math.isfinite(float(episode_return(mdp, br.policy, 10).sum()))


def test_factored_episode_totals_match_the_generic_propagation_across_chunks():
    """FactoredMDP's route to G (y's blocks formed once, chunks of MDPs) against the generic
    step-by-step propagation, with chunks that do not divide the batch."""
    from rp_torchrl.game.mdp import TabularMDP

    generator = torch.Generator().manual_seed(3)
    mdp = gathering_mdp(torch.rand(7, 2, dtype=torch.float64, generator=generator) * 2 - 1, SPEC)
    stochastic = torch.softmax(torch.randn(7, 625, 5, dtype=torch.float64, generator=generator), -1)
    table = torch.randint(0, 5, (7, 625), generator=generator)
    for pi in (stochastic, torch.nn.functional.one_hot(table, 5).to(torch.float64)):
        generic = TabularMDP.episode_totals(mdp, pi, 60)
        torch.testing.assert_close(mdp.episode_totals(pi, 60, chunk=3), generic, rtol=0, atol=1e-10)


def test_first_argmin_is_the_one_tie_rule():
    """Scores within the tolerance of the minimum tie and the lowest index wins; outside it, the minimum."""
    from rp_torchrl.game import first_argmin

    scores = torch.tensor([[3.0, 1.0 + 5e-10, 1.0, 2.0], [0.0, 0.0, -1e-8, 0.0], [2.0, 2.0, 2.0, 2.0]],
                          dtype=torch.float64)
    assert first_argmin(scores).tolist() == [1, 2, 0]
    assert first_argmin(scores, tie_tol=0.0).tolist() == [2, 2, 0]
