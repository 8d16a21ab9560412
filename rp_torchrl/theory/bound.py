"""Theorem 2's bound, its repaired forms, and their checks against the game's exact values.

Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330. With ``eps = |theta_test - theta_hat|_2``:

* Theorem 2 as stated (:func:`stated_bound`)::

      J_test(pi*_test) - J_test(pi*_hat) <= eps alpha r_max / (1 - gamma) + I_x sqrt(2 beta eps) r_max / (1 - gamma)^2

* the appendix's Lemma 1 on approximately-equivalent MDPs (:func:`lemma_bound`), for one fixed policy::

      |V^pi_M1 - V^pi_M2|_inf <= eps_r r_max / (1 - gamma) + gamma eps_p r_max / (1 - gamma)^2

  and its form with half the transition term (:func:`lemma_bound_sharp`): ``sum_s' (T1 - T2)(s') V(s')``
  only sees V minus its mid-range, which is at most ``r_max / (2 (1 - gamma))`` in absolute value;
* the regret needs that Lemma twice (for pi*_test and pi*_hat) plus pi*_hat's optimality in
  M(theta_hat): :func:`corrected_bound` (twice the stated bound) and :func:`sharp_bound`
  (``2 eps alpha r_max / (1 - gamma) + gamma I_x^TV sqrt(2 beta eps) r_max / (1 - gamma)^2``), see docs/theory.md.

:func:`check_grid` compares them with the exact J-regret of every ordered pair of a grid;
:func:`check_lemma` checks the Lemma alone on chosen pairs.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch

from ..game import GameSpec, evaluate_policy, gathering_mdp, single_agent_kernel
from .constants import distances, joint_rewards, partner_policies

POSITIVE_REGRET_TOL = 1e-8  # J is exact to 1e-8 (docs/game.md): smaller regrets count as 0


class Constants(NamedTuple):
    """The inputs of Theorem 2: the smoothness constants, r_max, the influence (L1) and gamma.

    Examples:
        >>> c = Constants(alpha=0.5, beta=0.1, influence=1.0, r_max=2.0, gamma=0.9)
        >>> round(float(stated_bound(0.1, c)), 3), round(float(corrected_bound(0.1, c)), 3)  # at eps = 0.1
        (29.284, 58.569)
        >>> round(float(sharp_bound(0.1, c)), 3), round(trivial_bound(c), 3)  # r_max / (1 - gamma) bounds every regret
        (14.728, 20.0)
        >>> round(eps_below_trivial(stated_bound, c), 4)  # only below this eps does the stated bound say more
        0.0476
    """

    alpha: float
    beta: float
    influence: float  # I_x, the paper's L1 definition
    r_max: float
    gamma: float


# ------------------------------------------------------------------ the bounds
def stated_bound(eps: torch.Tensor | float, c: Constants) -> torch.Tensor:
    """Theorem 2 as stated: ``eps alpha r_max / (1 - gamma) + I_x sqrt(2 beta eps) r_max / (1 - gamma)^2``."""
    eps = torch.as_tensor(eps, dtype=torch.float64)
    return (eps * c.alpha * c.r_max / (1 - c.gamma)
            + c.influence * torch.sqrt(2 * c.beta * eps) * c.r_max / (1 - c.gamma) ** 2)


def corrected_bound(eps: torch.Tensor | float, c: Constants) -> torch.Tensor:
    """Twice the stated bound: two applications of the Lemma as stated (whose transition term carries
    a ``gamma <= 1``, dropped here) and the optimality of pi*_hat in M(theta_hat)."""
    return 2 * stated_bound(eps, c)


def sharp_bound(eps: torch.Tensor | float, c: Constants) -> torch.Tensor:
    """Two applications of :func:`lemma_bound_sharp` with ``eps_r = alpha eps`` and
    ``eps_p <= (I_x / 2) |pi - pi'|_1 <= (I_x / 2) sqrt(2 beta eps)`` (total variation, then Pinsker):
    ``2 eps alpha r_max / (1 - gamma) + gamma (I_x / 2) sqrt(2 beta eps) r_max / (1 - gamma)^2``."""
    eps = torch.as_tensor(eps, dtype=torch.float64)
    return (2 * eps * c.alpha * c.r_max / (1 - c.gamma)
            + c.gamma * (c.influence / 2) * torch.sqrt(2 * c.beta * eps) * c.r_max / (1 - c.gamma) ** 2)


def lemma_bound(eps_r: torch.Tensor | float, eps_p: torch.Tensor | float, *, r_max: float,
                gamma: float) -> torch.Tensor:
    """The appendix's Lemma 1 (approximately-equivalent MDPs):
    ``eps_r r_max / (1 - gamma) + gamma eps_p r_max / (1 - gamma)^2``."""
    eps_r, eps_p = torch.as_tensor(eps_r, dtype=torch.float64), torch.as_tensor(eps_p, dtype=torch.float64)
    return eps_r * r_max / (1 - gamma) + gamma * eps_p * r_max / (1 - gamma) ** 2


def lemma_bound_sharp(eps_r: torch.Tensor | float, eps_p: torch.Tensor | float, *, r_max: float,
                      gamma: float) -> torch.Tensor:
    """The Lemma with half its transition term: ``eps_r r_max / (1 - gamma) + gamma eps_p r_max / (2 (1 - gamma)^2)``.

    In the Lemma's induction, ``sum_s' (T1 - T2)(s') V(s') = sum_s' (T1 - T2)(s') (V(s') - m)`` for any
    constant m, as both laws sum to 1; with ``m = r_max / (2 (1 - gamma))`` and V in ``[0, r_max / (1 - gamma)]``
    it is at most ``|T1 - T2|_1 r_max / (2 (1 - gamma))``, half the paper's ``|T1 - T2|_1 V_max``.
    """
    return lemma_bound(eps_r, torch.as_tensor(eps_p, dtype=torch.float64) / 2, r_max=r_max, gamma=gamma)


def trivial_bound(c: Constants) -> float:
    """``r_max / (1 - gamma)``: every J of the shifted MDPs lies in ``[0, r_max / (1 - gamma)]``."""
    return c.r_max / (1 - c.gamma)


def eps_below_trivial(bound: Callable[[torch.Tensor | float, Constants], torch.Tensor], c: Constants) -> float:
    """The eps below which ``bound(eps) < r_max / (1 - gamma)``.

    Every bound here is ``A eps + B sqrt(eps)`` (read off at eps = 1 and 4); with ``u = sqrt(eps)``,
    ``A u^2 + B u = r_max / (1 - gamma)`` has one positive root.
    """
    one, four = float(bound(1.0, c)), float(bound(4.0, c))
    B = 2 * one - four / 2  # A + B = one, 4A + 2B = four
    A = one - B
    target = trivial_bound(c)
    if A <= 0:
        return (target / B) ** 2
    u = (-B + math.sqrt(B * B + 4 * A * target)) / (2 * A)
    return u * u


# ------------------------------------------------------------------ the pairwise quantities
def reward_gaps(thetas: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``gap[i, j] = max_s |R_i(s) - R_j(s)|`` (a shift cancels), (K, K)."""
    r = joint_rewards(thetas, spec)  # (K, S)
    return torch.stack([(r[i][None] - r).abs().amax(-1) for i in range(len(r))])


def partner_kernels(thetas: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """x's cell kernel ``Px_theta[x, x'] = sum_b pi^x_theta(b|x) P[b, x, x']`` per type, (K, C, C)."""
    return torch.einsum("kxb,bxz->kxz", partner_policies(thetas, spec), single_agent_kernel(spec))


def transition_gaps(thetas: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``gap[i, j] = max_{s, a} |T_i(.|s, a) - T_j(.|s, a)|_1``, the Definition's eps_p, (K, K).

    ``T_theta((x', y') | (x, y), a) = Px_theta[x, x'] P[a, y, y']``, so the L1 distance of two rows is
    ``|Px_i[x] - Px_j[x]|_1`` times ``sum_y' P[a, y, y'] = 1``: the max over x of the partner rows' distance.
    """
    px = partner_kernels(thetas, spec)  # (K, C, C)
    return torch.stack([(px[i][None] - px).abs().sum(-1).amax(-1) for i in range(len(px))])


def policy_gaps(thetas: torch.Tensor, spec: GameSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(l1[i, j], kl[i, j])``: ``max_c |pi_i(.|c) - pi_j(.|c)|_1`` and ``max_c KL(pi_i || pi_j)``, (K, K) each."""
    pi = partner_policies(thetas, spec)
    log_pi = pi.log()
    l1 = torch.stack([(pi[i][None] - pi).abs().sum(-1).amax(-1) for i in range(len(pi))])
    kl = torch.stack([(pi[i][None] * (log_pi[i][None] - log_pi)).sum(-1).amax(-1) for i in range(len(pi))])
    return l1, kl


# ------------------------------------------------------------------ the checks
def _pt(theta: torch.Tensor) -> list[float]:
    return [round(float(t), 12) for t in theta]


def _quantiles(x: torch.Tensor) -> dict[str, float]:
    if not len(x):
        return {"min": math.nan, "median": math.nan, "max": math.nan}
    return {"min": float(x.min()), "median": float(x.median()), "max": float(x.max())}


def check_grid(thetas: torch.Tensor, regret: torch.Tensor, *, constants: Constants, spec: GameSpec) -> dict:
    """Theorem 2 on every ordered pair of a grid: ``regret[k, h] = J_k(pi*_k) - J_k(pi*_h)`` (K, K), exact.

    For each bound (stated, corrected, sharp, and the sharp chain with each pair's own eps_r and eps_p
    instead of the smoothness constants): the ratio bound / regret over the pairs of positive regret,
    and the pairs where the regret exceeds the bound.
    """
    c = constants
    thetas = thetas.to(torch.float64).reshape(-1, 2)
    eps = distances(thetas, thetas)  # (K, K)
    positive = regret > POSITIVE_REGRET_TOL
    pairwise = 2 * lemma_bound_sharp(reward_gaps(thetas, spec) / c.r_max, transition_gaps(thetas, spec),
                                     r_max=c.r_max, gamma=c.gamma)  # (K, K)
    bounds = {"stated": stated_bound(eps, c), "corrected": corrected_bound(eps, c), "sharp": sharp_bound(eps, c),
              "pairwise_sharp": pairwise}
    k, h = divmod(int(regret.argmax()), len(thetas))
    out = {"pairs": len(thetas) ** 2, "positive_pairs": int(positive.sum()),
           "positive_regret_tol": POSITIVE_REGRET_TOL, "max_regret": float(regret.max()),
           "max_regret_pair": [_pt(thetas[k]), _pt(thetas[h])],
           "min_regret": float(regret.min()), "trivial_bound": trivial_bound(c)}
    for name, b in bounds.items():
        q = _quantiles((b / regret)[positive])
        fails = (regret > b + 1e-9).nonzero().tolist()
        k, h = divmod(int(torch.where(positive, b / regret, math.inf).argmin()), len(thetas))
        out |= {f"{name}_ratio_min": q["min"], f"{name}_ratio_median": q["median"],
                f"{name}_ratio_min_pair": [_pt(thetas[k]), _pt(thetas[h])], f"{name}_failures": len(fails),
                f"{name}_failure_pairs": [[_pt(thetas[i]), _pt(thetas[j])] for i, j in fails[:20]],
                f"{name}_min_offdiagonal": float(b[eps > 0].min()) if (eps > 0).any() else math.nan}
    for name, fn in (("stated", stated_bound), ("corrected", corrected_bound), ("sharp", sharp_bound)):
        out[f"{name}_eps_below_trivial"] = eps_below_trivial(fn, c)
    return out


def lemma_pairs(thetas: torch.Tensor, *, count: int, generator: torch.Generator) -> torch.Tensor:
    """Ordered pairs (i, j), i != j, of grid indices for :func:`check_lemma`: half of them grid
    neighbours at distance one step (where eps is smallest), half uniform, (count, 2) int64."""
    thetas = thetas.to(torch.float64).reshape(-1, 2)
    dist = distances(thetas, thetas)
    step = float(dist[dist > 0].min())
    near = (dist - step).abs().lt(1e-9).nonzero()  # (N, 2)
    pick = near[torch.randperm(len(near), generator=generator)[: count // 2]]
    K = len(thetas)
    rest = []
    while len(rest) < count - len(pick):
        i, j = torch.randint(0, K, (2,), generator=generator).tolist()
        if i != j:
            rest.append((i, j))
    return torch.cat([pick, torch.tensor(rest, dtype=torch.long).reshape(-1, 2)])


def check_lemma(thetas: torch.Tensor, pairs: torch.Tensor, *, best_policy: torch.Tensor, best_value: torch.Tensor,
                spec: GameSpec, r_max: float, influence_l1: float) -> dict:
    """The appendix's Lemma 1 on its own: for each pair (i, j) (P, 2), ``pi = pi*_i`` (optimal in M1 = M(theta_i)),
    ``|V^pi_M1 - V^pi_M2|_inf`` against :func:`lemma_bound` with the pair's exact eps_r and eps_p.

    ``best_policy`` (K, S), ``best_value`` (K, S): the grid's best responses and V*. The Lemma's value
    difference is unchanged by the reward shift (both values shift by ``c / (1 - gamma)``). Also checks
    the Lemma's two inputs: Lemma 3 (with the influence) ``eps_p <= I_x^TV |pi_i - pi_j|_1`` (and the
    paper's ``I_x |pi_i - pi_j|_1``) and Pinsker's ``|pi_i - pi_j|_1 <= sqrt(2 KL)``.
    """
    thetas = thetas.to(torch.float64).reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    v1 = best_value[i]  # (P, S)
    v2 = evaluate_policy(gathering_mdp(thetas[j], spec), best_policy[i])  # (P, S)
    actual = (v1 - v2).abs().amax(-1)  # (P,)
    r = joint_rewards(thetas, spec)
    eps_r = (r[i] - r[j]).abs().amax(-1) / r_max  # (P,)
    px = partner_kernels(thetas, spec)
    eps_p = (px[i] - px[j]).abs().sum(-1).amax(-1)  # (P,)
    pi = partner_policies(thetas, spec)
    l1 = (pi[i] - pi[j]).abs().sum(-1).amax(-1)
    kl = (pi[i] * (pi[i].log() - pi[j].log())).sum(-1).amax(-1)
    bound = lemma_bound(eps_r, eps_p, r_max=r_max, gamma=spec.gamma)
    sharp = lemma_bound_sharp(eps_r, eps_p, r_max=r_max, gamma=spec.gamma)
    positive = actual > POSITIVE_REGRET_TOL
    q, qs = _quantiles((bound / actual)[positive]), _quantiles((sharp / actual)[positive])
    return {"pairs": len(pairs), "positive_pairs": int(positive.sum()),
            "failures": int((actual > bound + 1e-9).sum()), "sharp_failures": int((actual > sharp + 1e-9).sum()),
            "ratio_min": q["min"], "ratio_median": q["median"], "ratio_max": q["max"],
            "sharp_ratio_min": qs["min"], "sharp_ratio_median": qs["median"],
            "slack_min": float((bound - actual).min()), "max_value_gap": float(actual.max()),
            "influence_lemma_max_ratio": float((eps_p / (influence_l1 / 2 * l1).clamp_min(1e-300)).max()),
            "influence_lemma_paper_max_ratio": float((eps_p / (influence_l1 * l1).clamp_min(1e-300)).max()),
            "pinsker_max_ratio": float((l1 / (2 * kl).sqrt().clamp_min(1e-300)).max())}
