"""rp_torchrl.theory: Theorem 2's constants against plain-loop computations, its bound on every pair of a
small grid, the appendix Lemma, the failing small MDP, Theorem 1's figure, and theory.json against
docs/theory.md (Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330)."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from rp_torchrl.game import GameSpec, discounted_return, gathering_mdp, theta_grid
from rp_torchrl.game.mdp import FactoredMDP
from rp_torchrl.game.tables import best_responses, optimal_values, value_table
from rp_torchrl.theory import constants as K
from rp_torchrl.theory.__main__ import main
from rp_torchrl.theory.bound import (Constants, check_grid, check_lemma, corrected_bound, eps_below_trivial,
                                     lemma_pairs, sharp_bound, stated_bound, trivial_bound)
from rp_torchrl.theory.figures import plot_theorem1
from rp_torchrl.theory.proof import describe, reward_only_instance, search
from rp_torchrl.theory.theorem1 import summary

DOC = Path(__file__).resolve().parents[1] / "docs" / "theory.md"
SPEC = GameSpec()
MOVES = ((-1, 0), (0, -1), (1, 0), (0, 1), (0, 0))  # up, left, down, right, stay (docs/game.md)


# ------------------------------------------------------------ plain-loop versions of docs/game.md
def _kernel_by_rules(size=5, q=0.8):
    """P[a][c][c'] from the rules, by loops: the intended move with q, each of the 4 directions with (1-q)/4."""
    C = size * size
    P = np.zeros((5, C, C))
    for a, move in enumerate(MOVES):
        for c in range(C):
            for d, w in [(move, q)] + [(m, (1 - q) / 4) for m in MOVES[:4]]:
                r, k = c // size + d[0], c % size + d[1]
                P[a, c, r * size + k if 0 <= r < size and 0 <= k < size else c] += w
    return P


def _reward_by_rules(theta, x, y, size=5):
    fruit = theta[0] * (y == 4) + theta[1] * (y == 20)
    dist = abs(x // size - y // size) + abs(x % size - y % size)
    return fruit - 5.0 * (dist == 0) - 2.0 * (dist == 1)


def _soft_policies_by_value_iteration(thetas, gamma=0.99, tol=1e-12):
    """x's soft-Bellman policies by plain soft value iteration (not the project's Newton solver)."""
    P = _kernel_by_rules()
    R = np.zeros((len(thetas), 25))
    R[:, 4], R[:, 20] = thetas[:, 0], thetas[:, 1]
    V = np.zeros_like(R)
    for _ in range(20000):
        Q = R[:, :, None] + gamma * np.einsum("acd,kd->kca", P, V)
        top = Q.max(-1, keepdims=True)
        V_new = (top + np.log(np.exp(Q - top).sum(-1, keepdims=True)))[..., 0]
        if np.abs(V_new - V).max() < tol:
            break
        V = V_new
    return np.exp(Q - V_new[:, :, None])


# ------------------------------------------------------------ the constants
def test_reward_range_shift_and_alpha_equal_plain_loops():
    thetas = theta_grid(1.0).numpy()
    R = {(k, x, y): _reward_by_rules(thetas[k], x, y) for k in range(len(thetas)) for x in range(25) for y in range(25)}
    low, high = min(R.values()), max(R.values())
    got = K.reward_range(SPEC, theta_grid(1.0))
    assert (got.low, got.high, got.shift, got.r_max) == (low, high, -low, high - low) == (-6.0, 1.0, 6.0, 7.0)
    assert K.reward_range(SPEC) == got  # the corners of Theta are in the grid
    best = 0.0
    for i in range(len(thetas)):
        for j in range(len(thetas)):
            if i != j:
                d = math.dist(thetas[i], thetas[j])
                best = max(best, max(abs(R[i, x, y] - R[j, x, y]) / d for x in range(25) for y in range(25)))
    assert K.alpha_on_grid(theta_grid(1.0), SPEC, got.r_max).value == pytest.approx(best / 7.0, rel=1e-12)
    # the exact sup: R is affine in theta with gradient phi(y), |phi(y)|_2 <= 1
    assert K.alpha_exact(SPEC, 7.0) == pytest.approx(1 / 7, rel=1e-12) == pytest.approx(best / 7.0)


def test_beta_on_a_grid_equals_a_plain_loop_and_the_supremum_is_above_it():
    thetas = theta_grid(0.5)
    pi = _soft_policies_by_value_iteration(thetas.numpy())
    best = 0.0
    for i in range(len(thetas)):
        for j in range(len(thetas)):
            if i == j:
                continue
            d = math.dist(thetas[i].tolist(), thetas[j].tolist())
            for c in range(25):
                kl = sum(pi[i, c, b] * math.log(pi[i, c, b] / pi[j, c, b]) for b in range(5))
                best = max(best, kl / d)
    grid = K.beta_on_grid(thetas, SPEC)
    assert grid.value == pytest.approx(best, rel=1e-8)
    sup = K.beta_supremum(SPEC, K.top_grid_starts(thetas, SPEC, count=1))
    assert sup.value >= grid.value
    th, th2 = torch.tensor(sup.theta, dtype=torch.float64), torch.tensor(sup.theta_prime, dtype=torch.float64)
    assert float(K.kl_ratio(th, th2, SPEC).max()) == pytest.approx(sup.value, rel=1e-9)


def test_influence_equals_a_plain_loop_over_the_two_agent_kernel():
    P = _kernel_by_rules()
    best = 0.0
    for x in range(25):
        for y in range(25):
            for a in range(5):
                for b in range(5):
                    for b2 in range(b + 1, 5):
                        diff = np.outer(P[b, x] - P[b2, x], P[a, y])  # T^{x,y}(x', y' | x, y, a, b) - (.., b')
                        best = max(best, np.abs(diff).sum())
    got = K.influence(SPEC)
    assert got.l1 == pytest.approx(best, abs=1e-12) == pytest.approx(1.6)  # 2 * move_success
    assert got.tv == pytest.approx(best / 2)
    T = K.two_agent_kernel(SPEC).numpy()  # (A, B, S, S) on s = x * 25 + y
    assert np.allclose(T[2, 3].reshape(25, 25, 25, 25), np.einsum("xz,yw->xyzw", P[3], P[2]), atol=1e-15)


# ------------------------------------------------------------ the bound and the Lemma
def _constants_on(thetas):
    r_max = K.reward_range(SPEC).r_max
    beta = K.beta_on_grid(thetas, SPEC).value  # enough for pairs of this grid: the proof uses the pair only
    return Constants(K.alpha_exact(SPEC, r_max), beta, K.influence(SPEC).l1, r_max, SPEC.gamma)


def test_the_bound_holds_on_every_pair_of_a_small_grid():
    thetas = theta_grid(0.5)
    br = best_responses(thetas, SPEC)
    regret = optimal_values(thetas, SPEC, "J")[:, None] - value_table(br.policy, thetas, SPEC, "J", threads=1)
    # one entry by hand: J_test(pi*_test) - J_test(pi*_hat) with the project's evaluator
    k, h = 3, 17
    mdp = gathering_mdp(thetas[k:k + 1], SPEC)
    direct = discounted_return(mdp, br.policy[k:k + 1]) - discounted_return(mdp, br.policy[h:h + 1])
    assert float(direct) == pytest.approx(float(regret[k, h]), abs=1e-8)
    c = _constants_on(thetas)
    out = check_grid(thetas, regret, constants=c, spec=SPEC)
    assert out["positive_pairs"] > 0
    for name in ("stated", "corrected", "sharp", "pairwise_sharp"):
        assert out[f"{name}_failures"] == 0 and out[f"{name}_ratio_min"] > 1.0
    # the ratio by a plain loop
    eps = K.distances(thetas, thetas)
    loop = min(float(stated_bound(eps[i, j], c) / regret[i, j]) for i in range(len(thetas))
               for j in range(len(thetas)) if regret[i, j] > 1e-8)
    assert out["stated_ratio_min"] == pytest.approx(loop, rel=1e-12)


def test_a_constant_shift_of_the_rewards_changes_no_regret():
    thetas = theta_grid(1.0)[[0, 4]]
    br = best_responses(thetas, SPEC)
    mdp = gathering_mdp(thetas[:1], SPEC)
    shifted = FactoredMDP(mdp.partner_kernel, mdp.agent_kernel, mdp.reward + 6.0, mdp.start, mdp.gamma)
    j = [discounted_return(m, br.policy[1:]) - discounted_return(m, br.policy[:1]) for m in (mdp, shifted)]
    assert float(j[0]) == pytest.approx(float(j[1]), abs=1e-8)
    assert float(discounted_return(shifted, br.policy[:1]) - discounted_return(mdp, br.policy[:1])) == \
        pytest.approx(6.0 / (1 - SPEC.gamma), rel=1e-10)


def test_the_lemma_holds_on_pairs_and_its_inputs_are_tight_where_claimed():
    thetas = theta_grid(0.5)
    br = best_responses(thetas, SPEC)
    pairs = lemma_pairs(thetas, count=24, generator=torch.Generator().manual_seed(0))
    out = check_lemma(thetas, pairs, best_policy=br.policy, best_value=br.v, spec=SPEC, r_max=7.0,
                      influence_l1=K.influence(SPEC).l1)
    assert out["failures"] == 0 and out["sharp_failures"] == 0 and out["sharp_ratio_min"] > 1.0
    assert out["influence_lemma_max_ratio"] <= 1.0 + 1e-12  # eps_p <= I_x^TV |pi - pi'|_1
    assert out["pinsker_max_ratio"] <= 1.0 + 1e-12


def test_bound_forms_and_the_trivial_threshold():
    c = Constants(1 / 7, 6.97, 1.6, 7.0, 0.99)
    eps = torch.logspace(-8, 0.5, 50, dtype=torch.float64)
    assert (sharp_bound(eps, c) <= corrected_bound(eps, c)).all()
    torch.testing.assert_close(corrected_bound(eps, c), 2 * stated_bound(eps, c))
    for fn in (stated_bound, corrected_bound, sharp_bound):
        e = eps_below_trivial(fn, c)
        assert float(fn(e, c)) == pytest.approx(trivial_bound(c), rel=1e-10)


# ------------------------------------------------------------ the proof read critically
def test_theorem_2_as_stated_fails_on_a_three_state_mdp_and_the_corrected_bound_holds():
    d = describe(reward_only_instance(gamma=0.9, eta=0.05))
    assert d["regret"] == pytest.approx(0.9 / 0.1)  # gamma / (1 - gamma): pi*_hat goes to the worse state
    assert (d["alpha"], d["beta"], d["influence"], d["r_max"]) == pytest.approx((0.55, 0.0, 0.0, 1.0))
    assert d["stated_bound"] == pytest.approx(5.5) and d["stated_bound"] < d["regret"]
    assert d["corrected_bound"] == pytest.approx(11.0) and d["regret"] <= d["corrected_bound"]
    assert d["regret"] <= d["sharp_bound"]


def test_a_random_search_finds_failures_of_the_stated_bound_only():
    out = search(sizes=(2,), gammas=(0.9, 0.99), modes=("no_influence", "same_partner"), count=400, seed=0)
    assert out["stated_failures"] > 0 and out["stated_max_ratio"] > 1.0
    assert out["corrected_failures"] == 0 and out["sharp_failures"] == 0
    worst = out["worst"]["no_influence"]
    assert worst["regret"] > worst["stated_bound"] and worst["regret"] <= worst["corrected_bound"]


# ------------------------------------------------------------ Theorem 1
def test_theorem_1_worst_case_and_figure(tmp_path):
    s = summary(0.99)
    assert s["minimax_p"] == 0.5 and s["max_closed_form_error"] < 1e-10
    assert s["minimax_regret"] == pytest.approx(1 / 0.01 - 1 / (1 - 0.99 / 2))
    assert s["minimax_regret"] >= s["paper_lower_bound"]
    paths = plot_theorem1(tmp_path / "theory_theorem1", 0.99)
    assert [p.suffix for p in paths] == [".png", ".pdf"] and all(p.stat().st_size > 1000 for p in paths)


# ------------------------------------------------------------ the command and its documentation
def _documented_fields() -> set[str]:
    text = DOC.read_text()
    section = text.split("## Fields of theory.json", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"`([a-z0-9_]+\.[a-z0-9_]+)`", section))


def test_the_command_writes_every_documented_field(tmp_path):
    out = tmp_path / "theory.json"
    main(["--grid-step", "1", "--out", str(out), "--no-cache", "--lemma-pairs", "8", "--search-count", "5",
          "--beta-starts", "1", "--random-starts", "0"])
    data = json.loads(out.read_text())
    fields = {f"{section}.{key}" for section, values in data.items() for key in values}
    documented = _documented_fields()
    assert fields - documented == set(), "fields of theory.json missing from docs/theory.md"
    assert documented - fields == set(), "fields in docs/theory.md that theory.json lacks"
