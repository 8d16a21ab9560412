"""Agent x's maximum-causal-entropy (soft-Bellman) policy, batched over types.

SPEC.md, infinite horizon, discounted, temperature tau::

    Q(c, a)     = R^x(c) + gamma * sum_c' P[a, c, c'] V(c')
    V(c)        = tau * logsumexp_a Q(c, a) / tau
    pi^x(a | c) = exp((Q(c, a) - V(c)) / tau)

Solved by soft policy iteration, which is Newton's method on ``V = T(V)`` (the Jacobian of
the soft Bellman operator is ``gamma * P_pi``) and converges quadratically: a handful of
25 x 25 linear solves per type instead of thousands of value-iteration sweeps at gamma=0.99.
The result satisfies the soft Bellman equation to the sup-norm tolerance ``tol``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .kernels import partner_reward, single_agent_kernel
from .spec import GameSpec, check_theta


class SoftBellmanSolution(NamedTuple):
    policy: torch.Tensor  # (..., C, A) pi^x(a | c)
    q: torch.Tensor  # (..., C, A)
    v: torch.Tensor  # (..., C)


def soft_bellman_residual(v: torch.Tensor, reward: torch.Tensor, P: torch.Tensor, gamma: float, tau: float) -> torch.Tensor:
    """``max_c |V(c) - tau * logsumexp_a (R(c) + gamma * P[a, c, .] V) / tau|`` per batch element."""
    q = reward[..., :, None] + gamma * torch.einsum("acd,...d->...ca", P, v)
    return (v - tau * torch.logsumexp(q / tau, dim=-1)).abs().amax(-1)


def solve_soft_bellman(reward: torch.Tensor, P: torch.Tensor, gamma: float, tau: float = 1.0,
                       tol: float = 1e-10, max_iter: int = 100, v0: torch.Tensor | None = None) -> SoftBellmanSolution:
    """Soft-Bellman policy of a state-reward MDP (rewards (..., C), kernel P (A, C, C)).

    Iterates soft policy evaluation ``V = (I - gamma P_pi)^{-1} (R + tau H(pi))`` and soft
    improvement ``pi = softmax(Q / tau)`` until the soft Bellman residual is below ``tol``.
    ``v0`` (..., C) warm-starts the iteration (e.g. the solution for a nearby type: two or
    three Newton steps then suffice instead of six from the uniform policy).
    """
    reward = reward.to(torch.float64)
    P = P.to(dtype=torch.float64, device=reward.device)
    n_actions, C = P.shape[0], P.shape[1]
    eye = torch.eye(C, dtype=torch.float64, device=reward.device)

    def backup(v):
        return reward[..., :, None] + gamma * torch.einsum("acd,...d->...ca", P, v)

    if v0 is None:
        pi = torch.full((*reward.shape, n_actions), 1.0 / n_actions, dtype=torch.float64, device=reward.device)
    else:
        q = backup(v0.to(reward))
        pi = torch.softmax(q / tau, dim=-1)
    v_prev = None
    for _ in range(max_iter):
        P_pi = torch.einsum("...ca,acd->...cd", pi, P)
        entropy = -(pi * torch.log(pi.clamp_min(1e-300))).sum(-1)
        v = torch.linalg.solve(eye - gamma * P_pi, (reward + tau * entropy)[..., None])[..., 0]
        q = backup(v)
        v_new = tau * torch.logsumexp(q / tau, dim=-1)
        pi = torch.exp((q - v_new[..., None]) / tau)
        # Newton converges quadratically: once an iterate moves by less than sqrt(tol) the next
        # residual is ~tol, so the (costly) residual is only checked from there on.
        change = (v_new - v).abs().max() if v_prev is None else (v_new - v_prev).abs().max()
        v_prev = v_new
        if change < tol**0.5 and soft_bellman_residual(v_new, reward, P, gamma, tau).max() < tol:
            return SoftBellmanSolution(pi, q, v_new)
    residual = soft_bellman_residual(v_new, reward, P, gamma, tau).max().item()
    raise RuntimeError(f"soft Bellman iteration did not reach tol={tol} in {max_iter} steps (residual {residual:.3e})")


def soft_bellman_policy(theta: torch.Tensor, spec: GameSpec, tol: float = 1e-10) -> SoftBellmanSolution:
    """Agent x's soft-Bellman policy in M^x(theta) for a batch of types theta (..., 2)."""
    theta = check_theta(theta).to(torch.float64)
    P = single_agent_kernel(spec, device=theta.device)
    return solve_soft_bellman(partner_reward(theta, spec), P, spec.gamma, spec.tau, tol=tol)


def expected_feature_counts(policy: torch.Tensor, P: torch.Tensor, phi: torch.Tensor, start: int,
                            gamma: float, horizon: int) -> torch.Tensor:
    """``mu = E[sum_{t=1}^{H} gamma^(t-1) phi(x_t)]`` for x following ``policy`` from ``start``.

    Exact: with ``K = gamma * P_pi``, ``sum_{t<H} K^t = (I - K^H)(I - K)^{-1}``, and ``K^H`` by
    repeated squaring, so the cost does not grow with the horizon. Shapes: policy (..., C, A),
    P (A, C, C), phi (C, F) -> (..., F).
    """
    C = P.shape[1]
    K = gamma * torch.einsum("...ca,acd->...cd", policy.to(torch.float64), P.to(torch.float64))
    eye = torch.eye(C, dtype=K.dtype, device=K.device)
    d0 = torch.zeros(*K.shape[:-2], 1, C, dtype=K.dtype, device=K.device)
    d0[..., 0, start] = 1.0
    # d0^T K^H by binary powering of the row vector: squarings of K only, no matrix products
    row, power, h = d0, K, horizon
    while h:
        if h & 1:
            row = row @ power
        h >>= 1
        if h:
            power = power @ power
    # d0^T sum_{t<H} K^t = (d0^T - d0^T K^H) (I - K)^{-1}
    occupancy = torch.linalg.solve(eye - K, d0 - row, left=False)
    return (occupancy @ phi.to(K))[..., 0, :]
