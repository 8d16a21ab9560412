"""Theorem 1: the regret of a fixed policy on the paper's two-state gold/end instance, against p.

Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330, Theorem 1 and its proof in the appendix.
Theta = {theta_1, theta_2}; states gold (reward r_max) and end (absorbing, reward 0); from gold y
stays in gold only by matching x's action, and x plays a_1 (theta_1) or a_2 (theta_2). A stationary
policy of y is, in gold, ``pi(a_1 | gold) = p``, and (the proof's closed forms)

    J_theta_1(pi) = r_max / (1 - p gamma),   J_theta_2(pi) = r_max / (1 - (1 - p) gamma),

so the worst-case regret ``max_theta J_theta(pi*_theta) - J_theta(pi)`` is least at p = 1/2, where it is
``r_max / (1 - gamma) - r_max / (1 - gamma / 2)``, unbounded as gamma -> 1.
"""

from __future__ import annotations

import torch

from ..game import DenseMDP, discounted_return


def gold_end_mdp(gamma: float, r_max: float = 1.0) -> DenseMDP:
    """y's MDPs M(theta_1), M(theta_2) (batch of 2): states 0 gold, 1 end; actions a_1, a_2. Kernel (2, S, A, S)."""
    T = torch.zeros(2, 2, 2, 2, dtype=torch.float64)
    T[0, 0, 0, 0] = T[0, 0, 1, 1] = 1.0  # theta_1: x plays a_1, so y's a_1 keeps gold
    T[1, 0, 1, 0] = T[1, 0, 0, 1] = 1.0  # theta_2: x plays a_2
    T[:, 1, :, 1] = 1.0  # end is absorbing
    reward = torch.tensor([[r_max, 0.0]] * 2, dtype=torch.float64)
    start = torch.tensor([[1.0, 0.0]] * 2, dtype=torch.float64)
    return DenseMDP(T, reward, start, gamma)


def regret_curve(p: torch.Tensor, gamma: float, r_max: float = 1.0) -> torch.Tensor:
    """``regret[k, t] = J_t(pi*_t) - J_t(pi_p)`` for ``pi_p(a_1 | gold) = p[k]``, by exact evaluation, (P, 2)."""
    mdp = gold_end_mdp(gamma, r_max)
    P = len(p)
    batch = DenseMDP(mdp.kernel.repeat(P, 1, 1, 1), mdp.reward.repeat(P, 1), mdp.start.repeat(P, 1), gamma)
    pi = torch.stack([p, 1 - p], -1).to(torch.float64)  # (P, A) in gold
    policy = torch.stack([pi, torch.full_like(pi, 0.5)], 1).repeat_interleave(2, 0)  # (2P, S, A)
    j = discounted_return(batch, policy).reshape(P, 2)
    best = r_max / (1 - gamma)  # J_t(pi*_t): stay in gold forever
    return best - j


def closed_form_regret(p: torch.Tensor, gamma: float, r_max: float = 1.0) -> torch.Tensor:
    """The proof's closed forms: ``r_max / (1 - gamma) - r_max / (1 - p gamma)`` and the same with 1 - p, (P, 2)."""
    best = r_max / (1 - gamma)
    return torch.stack([best - r_max / (1 - p * gamma), best - r_max / (1 - (1 - p) * gamma)], -1)


def summary(gamma: float, r_max: float = 1.0, points: int = 201) -> dict:
    """The minimax p and worst-case regret over a grid of p, checked against the closed forms."""
    p = torch.linspace(0, 1, points, dtype=torch.float64)
    regret = regret_curve(p, gamma, r_max)
    worst = regret.amax(-1)  # (P,)
    k = int(worst.argmin())
    return {"gamma": gamma, "r_max": r_max, "minimax_p": float(p[k]), "minimax_regret": float(worst[k]),
            "minimax_regret_closed_form": r_max / (1 - gamma) - r_max / (1 - gamma / 2),
            "paper_lower_bound": r_max / (1 - gamma) - 2 * r_max,
            "max_closed_form_error": float((regret - closed_form_regret(p, gamma, r_max)).abs().max()),
            "worst_regret_deterministic": float(worst[0])}
