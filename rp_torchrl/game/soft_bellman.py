"""Agent x's maximum-causal-entropy (soft-Bellman) policy, batched over types.

docs/game.md, infinite horizon, discounted, temperature tau::

    Q(c, a)     = R^x(c) + gamma * sum_c' P[a, c, c'] V(c')
    V(c)        = tau * logsumexp_a Q(c, a) / tau
    pi^x(a | c) = exp((Q(c, a) - V(c)) / tau)

Solved by soft policy iteration, which is Newton's method on ``V = T(V)`` (the Jacobian of
the soft Bellman operator is ``gamma * P_pi``) and converges quadratically: a handful of
25 x 25 linear solves per type instead of thousands of value-iteration sweeps at gamma=0.99.
The result satisfies the soft Bellman equation to the sup-norm tolerance ``tol``.

:func:`solve_soft_bellman` and :func:`expected_feature_counts` are the reference (dense LU, one
stopping rule for the whole batch). :func:`solve_soft_bellman_banded` and
:func:`expected_feature_counts_banded` compute the same quantities with the problem's structure:
a move changes the cell index by at most ``size`` (one grid row), so ``I - gamma P_pi`` is banded,
and it is strictly diagonally dominant (its off-diagonal row sums are ``gamma < 1``), so Gaussian
elimination needs no pivoting and creates no fill-in outside the band (:func:`solve_banded_`).

Source: agent x's behaviour model in the experiments of Ghosh, Tschiatschek, Mahdavi and Singla,
*Towards Deployment of Robust AI Agents for Human-Machine Partnerships* (arXiv:1910.02330).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .kernels import partner_reward, single_agent_kernel
from .spec import GameSpec, check_theta


class SoftBellmanSolution(NamedTuple):
    """Agent x's soft-Bellman policy with its soft values: ``pi^x(a | c) = exp((Q(c, a) - V(c)) / tau)``.

    Examples:
        >>> spec = GameSpec(horizon=20)
        >>> theta = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
        >>> solution = soft_bellman_policy(theta, spec)  # one per type
        >>> solution.policy.shape, solution.q.shape, solution.v.shape
        (torch.Size([2, 25, 5]), torch.Size([2, 25, 5]), torch.Size([2, 25]))
        >>> torch.allclose(solution.policy.sum(-1), torch.ones(2, 25, dtype=torch.float64))
        True
        >>> torch.allclose(solution.policy, torch.exp((solution.q - solution.v[..., None]) / spec.tau))
        True
        >>> solution.policy[:, spec.start_x].argmax(-1).tolist()  # from cell 0: right to fruit 1, down to fruit 2
        [3, 2]
    """

    policy: torch.Tensor  # (..., C, A) pi^x(a | c)
    q: torch.Tensor  # (..., C, A)
    v: torch.Tensor  # (..., C)


def soft_bellman_residual(v: torch.Tensor, reward: torch.Tensor, P: torch.Tensor, gamma: float,
                          tau: float) -> torch.Tensor:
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


def kernel_bandwidth(P: torch.Tensor) -> int:
    """``max |c - c'|`` over the support of a kernel P (A, C, C): the half-width of the band of ``P_pi``."""
    nonzero = (P != 0).any(0).nonzero()
    return int((nonzero[:, 0] - nonzero[:, 1]).abs().max()) if len(nonzero) else 0


def solve_banded_(A: torch.Tensor, B: torch.Tensor, bandwidth: int) -> torch.Tensor:
    """``X = A^{-1} B`` for a batch of banded, strictly diagonally dominant systems, batch last, in place.

    Shapes: A (C, C, N), B (C, M, N), both contiguous, overwritten (A by the elimination, B by X,
    which is returned): the callers build them fresh for the solve. The batch is the last axis,
    so each update below is one streaming operation over all N systems. Gaussian elimination
    without pivoting (stable for diagonally dominant matrices, whose Schur complements stay
    diagonally dominant), touching only the band ``|i - j| <= bandwidth``: O(C b^2) work per
    system instead of LU's O(C^3) (LAPACK's batched LU factors the small matrices one by one).
    """
    C, X = A.shape[0], B
    for k in range(C - 1):  # forward elimination: zero column k below the diagonal
        end = min(k + bandwidth, C - 1) + 1
        factor = A[k + 1:end, k:k + 1] / A[k:k + 1, k:k + 1]  # (d, 1, N)
        A[k + 1:end, k + 1:end] -= factor * A[k:k + 1, k + 1:end]
        X[k + 1:end] -= factor * X[k:k + 1]
    for k in range(C - 1, -1, -1):  # back substitution: U X = Y, U of bandwidth b
        end = min(k + bandwidth, C - 1) + 1
        for j in range(k + 1, end):  # term by term, in a fixed order: a sum over the band would pick its
            X[k] -= A[k, j, None] * X[j]  # summation order by the batch's size, and a shard must match the whole run
        X[k] /= A[k, k:k + 1]
    return X


def soft_max(q: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(softmax(Q / tau), tau * logsumexp(Q / tau))`` over the actions (last axis): pi (..., A), V (...).

    Written out (max, exp, sum) because torch's softmax is slow over a last axis of 5 entries.
    """
    z = q / tau
    top = z.amax(-1, keepdim=True)
    weights = (z - top).exp_()
    total = weights.sum(-1, keepdim=True)
    return weights.div_(total), tau * (top + total.log())[..., 0]


def policy_system(policy: torch.Tensor, P_by_cell: torch.Tensor, gamma: float) -> torch.Tensor:
    """``I - gamma P_pi`` for policies (N, C, A), batch last (C, C, N), as :func:`solve_banded_` takes it.

    ``P_by_cell`` is ``P[a, c, c']`` laid out at ``[c, c', a]``: row c of ``P_pi`` is one
    (C', A) @ (A, N) product, so the batch-last layout comes without a transposing copy.
    """
    system = torch.bmm(P_by_cell, policy.permute(1, 2, 0))  # P_pi[n, c, c'] at [c, c', n]
    system.mul_(-gamma)
    system.diagonal(dim1=0, dim2=1).add_(1.0)
    return system


def solve_soft_bellman_banded(reward: torch.Tensor, P: torch.Tensor, gamma: float, tau: float = 1.0, *,
                              tol: float = 1e-10, max_iter: int = 100, v0: torch.Tensor | None = None,
                              bandwidth: int | None = None) -> SoftBellmanSolution:
    """:func:`solve_soft_bellman` by the same Newton iteration, with a per-element stopping rule.

    Iterate k: ``V_k = (I - gamma P_{pi_k})^{-1} (R + tau H(pi_k))`` (:func:`solve_banded_`),
    ``Q_k = R + gamma P V_k``, ``T(V_k) = tau logsumexp(Q_k / tau)``, ``pi_{k+1} = softmax(Q_k / tau)``.
    An element stops once its residual ``|T(V_k) - V_k|_inf < tol``, which costs nothing (the
    backup is needed for pi_{k+1} anyway), and returns ``(pi_{k+1}, Q_k, T(V_k))``, the reference's
    output: pi_{k+1} is one Newton step past a residual of ``tol``, exact to round-off (quadratic
    convergence). Converged elements leave the batch, so each one pays only for its own steps.
    """
    reward = reward.to(torch.float64)
    P = P.to(dtype=torch.float64, device=reward.device)
    n_actions, C = P.shape[0], P.shape[1]
    bandwidth = kernel_bandwidth(P) if bandwidth is None else int(bandwidth)
    batch = reward.shape[:-1]
    reward = reward.reshape(-1, C)  # (N, C)

    # Q(c, a) = R(c) + gamma sum_c' P[a, c, c'] V(c') as one (n, C') @ (C', C A) product: contiguous in a
    P_by_next = P.permute(2, 1, 0).reshape(C, C * n_actions)  # P[a, c, c'] at [c', c * A + a]

    def backup(r, v):  # (n, C, A)
        return (v @ P_by_next).view(-1, C, n_actions).mul_(gamma).add_(r[:, :, None])

    if v0 is None:
        pi = torch.full((*reward.shape, n_actions), 1.0 / n_actions, dtype=torch.float64, device=reward.device)
    else:
        pi, _ = soft_max(backup(reward, v0.to(reward).reshape(-1, C)), tau)
    out_pi, out_q, out_v = torch.empty_like(pi), torch.empty_like(pi), torch.empty_like(reward)
    rows = torch.arange(reward.shape[0], device=reward.device)  # elements still iterating
    r = reward
    P_by_cell = P.permute(1, 2, 0).contiguous()  # P[a, c, c'] at [c, c', a]
    for _ in range(max_iter):
        entropy = -(pi * torch.log(pi.clamp_min(1e-300))).sum(-1)
        rhs = (r + tau * entropy).T[:, None].contiguous()  # (C, 1, n)
        v = solve_banded_(policy_system(pi, P_by_cell, gamma), rhs, bandwidth)[:, 0].T
        q = backup(r, v)
        pi, v_new = soft_max(q, tau)
        residual = (v_new - v).abs().amax(-1)
        done = residual < tol
        if done.all():
            out_pi[rows], out_q[rows], out_v[rows] = pi, q, v_new
            return SoftBellmanSolution(out_pi.reshape(*batch, C, n_actions), out_q.reshape(*batch, C, n_actions),
                                       out_v.reshape(*batch, C))
        if done.any():
            out_pi[rows[done]], out_q[rows[done]], out_v[rows[done]] = pi[done], q[done], v_new[done]
            rows, pi, r = rows[~done], pi[~done], r[~done]
    raise RuntimeError(f"soft Bellman iteration did not reach tol={tol} in {max_iter} steps "
                       f"(residual {residual.max().item():.3e})")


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


def _row_times_power(row: torch.Tensor, K: torch.Tensor, h: int) -> torch.Tensor:
    """``row @ K^h`` for row vectors (N, 1, C) and matrices (N, C, C), without forming K^h.

    Binary powering, except for the top 3 bits of h: a squaring (C^3 multiply-adds) costs several
    row-vector products (C^2 each, but memory-bound at this size), so K is squared only up to
    ``K^(2^j)``, ``j = bit_length(h) - 3``, and the row then takes ``h >> j`` (at most 7) products with it.
    """
    j = max(h.bit_length() - 3, 0)
    power = K
    for bit in range(j):  # the low bits of h, by squaring
        if (h >> bit) & 1:
            row = row @ power
        power = power @ power
    for _ in range(h >> j):  # the top bits: repeated products with K^(2^j)
        row = row @ power
    return row


def expected_feature_counts_banded(policy: torch.Tensor, P: torch.Tensor, phi: torch.Tensor, *, start: int,
                                   gamma: float, horizon: int, bandwidth: int | None = None
                                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`expected_feature_counts` with the banded solve: ``mu = (d0^T - d0^T K^H) W``.

    ``K = gamma * P_pi``; ``d0^T K^H`` by squarings of K and row-vector products (:func:`_row_times_power`);
    ``W = (I - K)^{-1} phi`` by :func:`solve_banded_` (``I - K`` is banded and diagonally dominant).
    Returns ``(mu, W)``: W (..., C, F) is also the infinite-horizon discounted feature count from
    every cell, i.e. the gradient of the soft values in the reward weights, ``dV / dtheta = W`` for
    ``R = phi theta`` (the soft Bellman envelope theorem). Shapes: policy (..., C, A), P (A, C, C),
    phi (C, F) -> (..., F), (..., C, F).
    """
    P = P.to(torch.float64)
    bandwidth = kernel_bandwidth(P) if bandwidth is None else int(bandwidth)
    batch, C, F = policy.shape[:-2], P.shape[1], phi.shape[-1]
    policy = policy.to(torch.float64).reshape(-1, C, P.shape[0])
    K = torch.einsum("nca,acd->ncd", policy, P).mul_(gamma)  # (N, C, C), strided: bmm reads it as it is
    row = _row_times_power(K[:, start:start + 1, :], K, horizon - 1)  # d0^T K^H = (d0^T K) K^(H-1), (N, 1, C)
    system = policy_system(policy, P.permute(1, 2, 0).contiguous(), gamma)  # (C, C, N)
    # a fresh copy (C, F, N): solve_banded_ overwrites it, and .contiguous() could hand back phi itself
    features = phi.to(K)[:, :, None].expand(C, F, K.shape[0]).clone(memory_format=torch.contiguous_format)
    W = solve_banded_(system, features, bandwidth).permute(2, 0, 1)  # (N, C, F)
    mu = W[:, start] - (row @ W)[:, 0]
    return mu.reshape(*batch, F), W.reshape(*batch, C, F)
