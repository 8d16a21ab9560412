"""The constants of Theorem 2 on the gathering game, each computed from the model, none assumed.

Ghosh, Tschiatschek, Mahdavi, Singla, *Towards Deployment of Robust AI Agents for Human-Machine
Partnerships* (arXiv:1910.02330), Section 4.2 "Smoothness properties" and Theorem 2:

* rewards in ``[0, r_max]`` (Section 3.1, and the appendix's Definition 1 of approximately-equivalent
  MDPs): the game's rewards are negative in places, so a constant ``c`` is added to every
  reward of every M(theta); :func:`reward_range` finds the range and ``c``;
* ``alpha``-smoothness of the rewards, eq. (6):
  ``max_s |R_theta(s) - R_theta'(s)| <= alpha r_max |theta - theta'|_2`` (:func:`alpha_on_grid`, :func:`alpha_exact`);
* ``beta``-smoothness of x's policies, eq. (7):
  ``max_s KL(pi^x_theta(.|s) || pi^x_theta'(.|s)) <= beta |theta - theta'|_2``
  (:func:`beta_on_grid`, :func:`beta_supremum`, :func:`beta_fine_search`);
* the influence ``I_x = max_{s, a, b, b'} |T^{x,y}(.|s, a, b) - T^{x,y}(.|s, a, b')|_1`` (eq. (8),
  an L1 norm), and the same under total variation (half the L1 norm):
  :func:`influence`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..game import GameSpec, joint_reward, single_agent_kernel, soft_bellman_policy


class RewardRange(NamedTuple):
    """The range of y's rewards over Theta and the joint states, and the shift into ``[0, r_max]``.

    Examples:
        >>> spec = GameSpec(horizon=20)
        >>> r = reward_range(spec)  # over all of Theta: at its corners
        >>> r
        RewardRange(low=-6.0, high=1.0, shift=6.0, r_max=7.0)
        >>> r.shift == -r.low, r.r_max == r.high - r.low
        (True, True)
    """

    low: float  # min over theta in Theta and joint states s of R_theta(s)
    high: float  # max of the same
    shift: float  # c = -low: R + c lies in [0, r_max] for every theta
    r_max: float  # high - low


class PairMax(NamedTuple):
    """A maximum over ordered pairs (theta, theta') and states s, with where it is attained.

    Examples:
        >>> from rp_torchrl.game import theta_grid
        >>> spec = GameSpec(horizon=20)
        >>> r_max = reward_range(spec).r_max
        >>> alpha = alpha_on_grid(theta_grid(1.0), spec, r_max)  # eq. (6)'s least alpha on Theta_1.0
        >>> alpha.theta, alpha.theta_prime, alpha.state
        ((-1.0, -1.0), (-1.0, 0.0), 20)
        >>> round(alpha.value, 4), alpha.value <= alpha_exact(spec, r_max) + 1e-12  # the grid's max <= the sup
        (0.1429, True)
        >>> beta = beta_on_grid(theta_grid(1.0), spec)  # eq. (7); ``state`` is x's cell
        >>> round(beta.value, 4), 0 <= beta.state < spec.num_cells
        (1.1331, True)
    """

    value: float
    theta: tuple[float, float]
    theta_prime: tuple[float, float]
    state: int


class Influence(NamedTuple):
    """The influence I_x of eq. (8), in L1 and total variation, and a (state, action, partner actions) attaining it.

    Examples:
        >>> i = influence(GameSpec(horizon=20))
        >>> round(i.l1, 6), round(i.tv, 6), i.state, i.action, i.partner_actions
        (1.6, 0.8, 25, 0, (0, 1))
        >>> i.tv == i.l1 / 2
        True
    """

    l1: float  # the paper's I_x (L1 norm), in [0, 2] in general
    tv: float  # the same under total variation (l1 / 2), in [0, 1]
    state: int  # a joint state s = x * C + y where it is attained
    action: int  # y's action a
    partner_actions: tuple[int, int]  # x's actions b, b'


# ------------------------------------------------------------------ rewards
def distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|a_i - b_j|_2`` (N, M) for types a (N, 2), b (M, 2), exact: torch.cdist's default matmul
    form leaves round-off of ~1e-8 (even on the diagonal) for more than 25 rows."""
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")


def corners() -> torch.Tensor:
    """The four vertices of Theta = [-1, 1]^2, (4, 2)."""
    return torch.tensor([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]], dtype=torch.float64)


def joint_rewards(thetas: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``R_theta(s)`` of y's MDP for every type and joint state ``s = x * C + y``, (K, S)."""
    return joint_reward(thetas.to(torch.float64).reshape(-1, 2), spec).reshape(-1, spec.num_states)


def reward_gradients(spec: GameSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(R_0, G)`` with ``R_theta(s) = R_0(s) + theta . G(s)`` for every theta: (S,), (S, 2).

    The reward is affine in theta (docs/game.md); this is checked on the corners of Theta, so a
    change of the reward that broke the affinity would raise instead of giving a wrong alpha.
    """
    basis = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    r = joint_rewards(basis, spec)  # (3, S)
    r0, grad = r[0], torch.stack([r[1] - r[0], r[2] - r[0]], dim=-1)  # (S,), (S, 2)
    predicted = r0 + corners() @ grad.T  # (4, S)
    if not torch.allclose(predicted, joint_rewards(corners(), spec), rtol=0.0, atol=1e-12):
        raise ValueError("R_theta is not affine in theta: alpha_exact does not apply")
    return r0, grad


def reward_range(spec: GameSpec, thetas: torch.Tensor | None = None) -> RewardRange:
    """The range of ``R_theta(s)`` over Theta (or over ``thetas`` (K, 2)) and all joint states.

    R is affine in theta, so over the whole square Theta its extremes are attained at the corners:
    the default. The shift ``c = -low`` moves every reward into ``[0, r_max]``, ``r_max = high - low``.
    """
    r = joint_rewards(corners() if thetas is None else thetas, spec)
    low, high = float(r.min()), float(r.max())
    return RewardRange(low, high, -low, high - low)


def alpha_exact(spec: GameSpec, r_max: float) -> float:
    """The least alpha over the continuous Theta: ``max_s |G(s)|_2 / r_max`` (:func:`reward_gradients`).

    ``|R_theta(s) - R_theta'(s)| = |(theta - theta') . G(s)| <= |G(s)|_2 |theta - theta'|_2`` by
    Cauchy-Schwarz, with equality for ``theta - theta'`` parallel to G(s), which Theta (a square with
    interior) admits: the supremum of the ratio is ``max_s |G(s)|_2``.
    """
    _, grad = reward_gradients(spec)
    return float(grad.norm(dim=-1).max()) / r_max


def alpha_on_grid(thetas: torch.Tensor, spec: GameSpec, r_max: float) -> PairMax:
    """``max over theta != theta' of the grid and s of |R_theta(s) - R_theta'(s)| / (r_max |theta - theta'|_2)``."""
    thetas = thetas.to(torch.float64).reshape(-1, 2)
    r = joint_rewards(thetas, spec)  # (K, S)
    dist = distances(thetas, thetas)  # (K, K)
    best = PairMax(-math.inf, (0.0, 0.0), (0.0, 0.0), -1)
    for i in range(len(thetas)):
        diff, state = (r[i][None] - r).abs().max(-1)  # (K,), (K,)
        ratio = diff / dist[i].masked_fill(dist[i] == 0, math.inf)
        j = int(ratio.argmax())
        if float(ratio[j]) > best.value:
            best = PairMax(float(ratio[j]), _pt(thetas[i]), _pt(thetas[j]), int(state[j]))
    return best._replace(value=best.value / r_max)


# ------------------------------------------------------------------ x's policies
def partner_policies(thetas: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """x's soft-Bellman policies ``pi^x_theta(b | c)`` (docs/game.md), (K, C, A)."""
    return soft_bellman_policy(thetas.to(torch.float64).reshape(-1, 2), spec).policy


def kl_rows(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``KL(p(.|c) || q(.|c)) = sum_b p log(p / q)`` per cell, (..., C) from (..., C, A) (full support)."""
    return (p * (p.log() - q.log())).sum(-1)


def kl_ratio_table(thetas: torch.Tensor, policies: torch.Tensor) -> torch.Tensor:
    """``ratio[i, j, c] = KL(pi_i(.|c) || pi_j(.|c)) / |theta_i - theta_j|_2`` (0 on the diagonal), (K, K, C).

    ``policies`` (K, C, A): x's soft-Bellman policies of ``thetas`` (K, 2).
    """
    thetas = thetas.to(torch.float64).reshape(-1, 2)
    log_pi = policies.log()  # (K, C, A)
    dist = distances(thetas, thetas)  # (K, K)
    out = torch.empty(len(thetas), len(thetas), policies.shape[1], dtype=torch.float64)
    for i in range(len(thetas)):
        kl = (policies[i][None] * (log_pi[i][None] - log_pi)).sum(-1)  # (K, C): KL(pi_i || pi_j) per cell
        out[i] = kl / dist[i].masked_fill(dist[i] == 0, math.inf)[:, None]
    return out


def beta_on_grid(thetas: torch.Tensor, spec: GameSpec, policies: torch.Tensor | None = None) -> PairMax:
    """The least beta on the grid, eq. (7): ``max over theta != theta' of the grid and cells c of
    KL(pi^x_theta(.|c) || pi^x_theta'(.|c)) / |theta - theta'|_2``.

    x's policy depends on the joint state only through x's cell, so the max over joint states is a
    max over cells c; the reported ``state`` is that cell. ``policies`` (K, C, A): the soft-Bellman
    policies of ``thetas`` where the caller has them.
    """
    thetas = thetas.to(torch.float64).reshape(-1, 2)
    ratio = kl_ratio_table(thetas, partner_policies(thetas, spec) if policies is None else policies)
    value, flat = ratio.flatten().max(0)
    ij, cell = divmod(int(flat), ratio.shape[2])
    i, j = divmod(ij, ratio.shape[1])
    return PairMax(float(value), _pt(thetas[i]), _pt(thetas[j]), cell)


def kl_ratio(theta: torch.Tensor, theta_prime: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``KL(pi^x_theta(.|c) || pi^x_theta'(.|c)) / |theta - theta'|_2`` per cell, (C,), differentiable in both types."""
    pi = soft_bellman_policy(torch.stack([theta, theta_prime]), spec).policy  # (2, C, A)
    return kl_rows(pi[0], pi[1]) / (theta - theta_prime).norm()


def beta_supremum(spec: GameSpec, starts: list[tuple[tuple[float, float], tuple[float, float], int]], *,
                  max_iter: int = 200) -> PairMax:
    """The continuous supremum of the KL ratio of :func:`beta_on_grid` over Theta x Theta, by L-BFGS.

    Each start ``(theta, theta', cell)`` maximises that cell's ratio with torch autograd through x's
    soft-Bellman solve (Newton's method, differentiable) in the unconstrained variables ``u`` with
    ``theta = sin(u)``, which covers [-1, 1] and makes the boundary a stationary point rather than a
    wall; the starts are pulled 1e-3 inside Theta so that sin' is not 0 there. The result is the best
    end point over all starts and cells (the max over cells is recomputed at each end point).
    """
    best = PairMax(-math.inf, (0.0, 0.0), (0.0, 0.0), -1)
    for theta0, theta1, cell in starts:
        start = torch.tensor([*theta0, *theta1], dtype=torch.float64).clamp(-1 + 1e-3, 1 - 1e-3)
        u = start.asin().requires_grad_()
        opt = torch.optim.LBFGS([u], lr=1.0, max_iter=max_iter, tolerance_grad=1e-12, tolerance_change=1e-14,
                                line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            opt.zero_grad()
            th = u.sin()
            loss = -kl_ratio(th[:2], th[2:], spec)[cell]
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            th = u.sin()
            ratio = kl_ratio(th[:2], th[2:], spec)  # (C,)
        c = int(ratio.argmax())
        if torch.isfinite(ratio[c]) and float(ratio[c]) > best.value:
            best = PairMax(float(ratio[c]), _pt(th[:2]), _pt(th[2:]), c)
    return best


def beta_fine_search(spec: GameSpec, around: PairMax, *, radius: float = 0.05, points: int = 21) -> PairMax:
    """The KL ratio maximised over a fine square grid (``points`` a side, half-width ``radius``, clipped
    to Theta) around each of the two types of ``around``: a derivative-free check of :func:`beta_supremum`."""

    def box(center: tuple[float, float]) -> torch.Tensor:
        axes = [torch.linspace(max(-1.0, c - radius), min(1.0, c + radius), points, dtype=torch.float64)
                for c in center]
        a, b = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([a.reshape(-1), b.reshape(-1)], -1)  # (points^2, 2)

    left, right = box(around.theta), box(around.theta_prime)
    pi_l, pi_r = partner_policies(left, spec), partner_policies(right, spec)  # (N, C, A)
    log_l, log_r = pi_l.log(), pi_r.log()
    dist = distances(left, right)  # (N, N)
    best = PairMax(-math.inf, (0.0, 0.0), (0.0, 0.0), -1)
    for i in range(len(left)):
        kl = (pi_l[i][None] * (log_l[i][None] - log_r)).sum(-1)  # (N, C)
        top, cell = kl.max(-1)
        ratio = top / dist[i].masked_fill(dist[i] == 0, math.inf)
        j = int(ratio.argmax())
        if float(ratio[j]) > best.value:
            best = PairMax(float(ratio[j]), _pt(left[i]), _pt(right[j]), int(cell[j]))
    return best


def top_grid_starts(thetas: torch.Tensor, spec: GameSpec, *, count: int = 6,
                    policies: torch.Tensor | None = None) -> list[tuple[tuple[float, float], tuple[float, float], int]]:
    """Starts for :func:`beta_supremum`: the ``count`` ordered grid pairs of largest KL ratio, each at its
    two cells of largest ratio."""
    thetas = thetas.to(torch.float64).reshape(-1, 2)
    ratio = kl_ratio_table(thetas, partner_policies(thetas, spec) if policies is None else policies)  # (K, K, C)
    per_pair = ratio.amax(-1).flatten()
    starts = []
    for idx in per_pair.topk(min(count, per_pair.numel())).indices.tolist():
        i, j = divmod(idx, len(thetas))
        starts += [(_pt(thetas[i]), _pt(thetas[j]), c) for c in ratio[i, j].topk(2).indices.tolist()]
    return starts


def random_starts(spec: GameSpec, *, count: int,
                  generator: torch.Generator) -> list[tuple[tuple[float, float], tuple[float, float], int]]:
    """``count`` starts for :func:`beta_supremum` drawn uniformly from Theta x Theta, each at its cell of
    largest ratio."""
    out = []
    for _ in range(count):
        th = torch.rand(4, generator=generator, dtype=torch.float64) * 2 - 1
        cell = int(kl_ratio(th[:2], th[2:], spec).argmax())
        out.append((_pt(th[:2]), _pt(th[2:]), cell))
    return out


# ------------------------------------------------------------------ influence
def two_agent_kernel(spec: GameSpec) -> torch.Tensor:
    """The two-agent kernel ``T^{x,y}(s' | s, a, b)`` of docs/game.md, dense: (A_y, A_x, S, S).

    ``T((x', y') | (x, y), a, b) = P[b, x, x'] P[a, y, y']`` (the agents move independently), i.e. the
    Kronecker product ``P[b] (x) P[a]`` on ``s = x * C + y``.
    """
    P = single_agent_kernel(spec)  # (A, C, C)
    return torch.stack([torch.stack([torch.kron(P[b], P[a]) for b in range(len(P))]) for a in range(len(P))])


def influence(spec: GameSpec) -> Influence:
    """``I_x`` of the paper's eq. (8) from the dense two-agent kernel, L1 and total variation.

    The paper's norm is L1, so its I_x ranges over [0, 2] (two next-state laws with disjoint support
    differ by 2 in L1); the paper states ``I_x in [0, 1]``, which holds for the total-variation
    version ``I_x^TV = I_x / 2``.
    """
    T = two_agent_kernel(spec)  # (A, B, S, S)
    A, B = T.shape[:2]
    best = (-1.0, 0, 0, (0, 0))
    for b in range(B):
        for b2 in range(b + 1, B):
            l1 = (T[:, b] - T[:, b2]).abs().sum(-1)  # (A, S)
            value, flat = l1.flatten().max(0)
            if float(value) > best[0]:
                a, s = divmod(int(flat), l1.shape[1])
                best = (float(value), s, a, (b, b2))
    return Influence(best[0], best[0] / 2.0, best[1], best[2], best[3])


def _pt(theta: torch.Tensor) -> tuple[float, float]:
    return (round(float(theta[0]), 12), round(float(theta[1]), 12))
