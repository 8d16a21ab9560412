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
elimination needs no pivoting and creates no fill-in outside the band (:func:`solve_banded_`);
and a move stays within a cell's 5-point neighbourhood, so ``d0^T K^H`` is H steps of that stencil
(:func:`start_row_power`). On the CPU both run compiled (:mod:`rp_torchrl.game.native`), with the
torch ops' bits.

Source: agent x's behaviour model in the experiments of Ghosh, Tschiatschek, Mahdavi and Singla,
*Towards Deployment of Robust AI Agents for Human-Machine Partnerships* (arXiv:1910.02330).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from . import native
from .kernels import grid_side, neighbour_mask, on_stencil, partner_reward, single_agent_kernel, stencil_offsets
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

    ``P_by_cell`` is ``P[a, c, c']`` laid out at ``[c, c', a]``. ``P_pi[c, c'] = sum_a P[a, c, c'] pi[c, a]``
    as one product and a fused multiply-add an action, in order (what ``banded.c`` computes).
    """
    pi = policy.permute(1, 2, 0)  # pi[n, c, a] at [c, a, n]
    system = P_by_cell[:, :, 0, None] * pi[:, None, 0]  # P_pi[n, c, c'] at [c, c', n]
    for a in range(1, P_by_cell.shape[-1]):
        system.addcmul_(P_by_cell[:, :, a, None], pi[:, None, a])
    system.mul_(-gamma)
    system.diagonal(dim1=0, dim2=1).add_(1.0)
    return system


def solve_policy_system_(policy: torch.Tensor, P_by_cell: torch.Tensor, gamma: float, B: torch.Tensor,
                         bandwidth: int) -> torch.Tensor:
    """``X = (I - gamma P_pi)^{-1} B`` for policies (N, C, A) and right-hand sides B (C, M, N), batch last,
    contiguous, overwritten by X (returned): :func:`solve_banded_` on :func:`policy_system`. Compiled on the
    CPU (``banded.c``: the band alone, a chunk of systems at a time), else as those torch ops: the same bits.
    """
    if native.policy_solve_(policy, P_by_cell, gamma, B, bandwidth):
        return B
    return solve_banded_(policy_system(policy, P_by_cell, gamma), B, bandwidth)


def solve_soft_bellman_banded(reward: torch.Tensor, P: torch.Tensor, gamma: float, tau: float = 1.0, *,
                              tol: float = 1e-10, max_iter: int = 100, v0: torch.Tensor | None = None,
                              bandwidth: int | None = None) -> SoftBellmanSolution:
    """:func:`solve_soft_bellman` by the same Newton iteration, with a per-element stopping rule.

    Iterate k: ``V_k = (I - gamma P_{pi_k})^{-1} (R + tau H(pi_k))`` (:func:`solve_policy_system_`),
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
        v = solve_policy_system_(pi, P_by_cell, gamma, rhs, bandwidth)[:, 0].T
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


def start_row_power(policy: torch.Tensor, P: torch.Tensor, gamma: float, start: int, steps: int) -> torch.Tensor:
    """``d0^T K^steps`` with ``d0 = e_start`` and ``K = gamma * P_pi`` for policies (N, C, A) and a kernel
    P (A, C, C) of an n x n grid that keeps every move within a cell's 5-point neighbourhood: (N, C).

    ``steps`` row-vector steps ``v_{t+1} = v_t K`` in the stencil's pull form,
    ``v_{t+1}[c] = sum_j K[c + o_j, c] v_t[c + o_j]`` (the neighbourhood is symmetric), with
    ``K[c + o_j, c] = sum_a pi[c + o_j, a] gamma P[a, c + o_j, c]`` read from x's policy at each cell's
    neighbours (:func:`row_step_weights`): five multiply-adds a cell and step, ~60k for the paper's 500
    steps against ~125k for squarings of K, and no (N, C, C) matrix. Compiled on the CPU (``stencil.c``,
    :func:`~rp_torchrl.game.native.row_powers`), else as torch ops: the same bits either way.
    """
    C = P.shape[-1]
    n = grid_side(C)
    if n is None:
        raise ValueError(f"start_row_power needs the kernel of an n x n grid; got {C} cells")
    cells = torch.arange(C, device=P.device)
    source = torch.stack([(cells + o).clamp(0, C - 1) for o in stencil_offsets(n)])  # c + o_j, (5, C)
    weight = neighbour_mask(n, P.device).to(torch.float64) * gamma  # gamma on the grid, 0 off it, (5, C)
    k_in = P.to(torch.float64)[:, source, cells] * weight  # gamma P[a, c + o_j, c], (A, 5, C)
    policy = policy.to(torch.float64)
    out = native.row_powers(policy, k_in, start, steps, n)
    if out is not None:
        return out
    v = torch.zeros(C, policy.shape[0], dtype=torch.float64, device=policy.device)
    v[start] = 1.0
    return _stencil_steps(row_step_weights(policy, k_in, source), v, steps, n).T


def row_step_weights(policy: torch.Tensor, k_in: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """``w[j, c, i] = sum_a pi_i[c + o_j, a] k_in[a, j, c]`` (5, C, N), batch last, for policies (N, C, A),
    ``k_in`` (A, 5, C) and the neighbours ``source[j, c] = c + o_j`` (5, C): one product, then one fused
    multiply-add an action (what ``stencil.c`` computes)."""
    pi_in = policy.permute(1, 2, 0).contiguous()[source]  # pi[i, c + o_j, a] at [j, c, a, i], (5, C, A, N)
    w = pi_in[:, :, 0] * k_in[0, :, :, None]
    for a in range(1, k_in.shape[0]):
        w.addcmul_(pi_in[:, :, a], k_in[a, :, :, None])
    return w


def _stencil_steps(w: torch.Tensor, v: torch.Tensor, steps: int, n: int) -> torch.Tensor:
    """``v_steps`` of ``v_{t+1}[c] = sum_j w[j, c] v_t[c + o_j]``, w (5, C, N), v (C, N) -> (C, N): one
    product, then one fused multiply-add a neighbour in stencil order (what ``stencil.c`` computes). v is
    zero-padded by n cells, so each neighbour is a slice; off-grid terms have weight 0 and add nothing."""
    C = n * n
    pads = [torch.zeros(C + 2 * n, *v.shape[1:], dtype=v.dtype, device=v.device) for _ in range(2)]
    pads[0][n:n + C] = v
    for t in range(steps):
        source, target = pads[t % 2], pads[(t + 1) % 2][n:n + C]
        torch.mul(w[0], source[n:n + C], out=target)
        for j, o in enumerate(stencil_offsets(n)[1:], 1):
            target.addcmul_(w[j], source[n + o:n + o + C])
    return pads[steps % 2][n:n + C].clone()


def expected_feature_counts_banded(policy: torch.Tensor, P: torch.Tensor, phi: torch.Tensor, *, start: int,
                                   gamma: float, horizon: int, bandwidth: int | None = None
                                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`expected_feature_counts` with the banded solve: ``mu = (d0^T - d0^T K^H) W``.

    ``K = gamma * P_pi``; ``d0^T K^H`` by H row-vector steps (:func:`start_row_power`: P must keep every move
    within a cell's 5-point neighbourhood, as the game's kernel does);
    ``W = (I - K)^{-1} phi`` by :func:`solve_policy_system_` (``I - K`` is banded and diagonally dominant).
    Returns ``(mu, W)``: W (..., C, F) is also the infinite-horizon discounted feature count from
    every cell, i.e. the gradient of the soft values in the reward weights, ``dV / dtheta = W`` for
    ``R = phi theta`` (the soft Bellman envelope theorem). Shapes: policy (..., C, A), P (A, C, C),
    phi (C, F) -> (..., F), (..., C, F).
    """
    P = P.to(device=policy.device, dtype=torch.float64)
    bandwidth = kernel_bandwidth(P) if bandwidth is None else int(bandwidth)
    batch, C, F = policy.shape[:-2], P.shape[1], phi.shape[-1]
    n = grid_side(C)
    if n is None or not on_stencil(P, n):
        raise ValueError("expected_feature_counts_banded needs a kernel that keeps every move within a cell's "
                         "5-point neighbourhood on an n x n grid, as the game's does; expected_feature_counts "
                         "takes any kernel")
    policy = policy.to(torch.float64).reshape(-1, C, P.shape[0])
    row = start_row_power(policy, P, gamma, start, horizon)  # d0^T K^H, (N, C)
    # a fresh copy (C, F, N): the solve overwrites it, and .contiguous() could hand back phi itself
    features = phi.to(policy)[:, :, None].expand(C, F, policy.shape[0]).clone(memory_format=torch.contiguous_format)
    P_by_cell = P.permute(1, 2, 0).contiguous()
    W = solve_policy_system_(policy, P_by_cell, gamma, features, bandwidth).permute(2, 0, 1)  # (N, C, F)
    mu = W[:, start] - (row[:, None] @ W)[:, 0]
    return mu.reshape(*batch, F), W.reshape(*batch, C, F)
