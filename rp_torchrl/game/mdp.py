"""Tabular MDPs with state rewards, batched over a leading dimension, and their three operators.

Every solver in :mod:`rp_torchrl.game.solvers` is written against the three operators of
:class:`TabularMDP` and runs unchanged on

* :class:`DenseMDP`: an explicit kernel ``T[b, s, a, s']`` (small instances, e.g. the two-state
  gold/end MDP of the paper's Theorem 1, or a 3 x 3 grid built densely as a cross-check);
* :class:`FactoredMDP`: agent y's MDP M(theta) of the gathering game in factorised form,
  ``T((x', y') | (x, y), a) = Px[x, x'] * P[a, y, y']`` with ``Px[x, x'] = sum_b pi^x(b|x) P[b, x, x']``.
  The dense 625 x 5 x 625 kernel is never built.

A policy is given to the operators as probabilities ``pi[b, s, a]`` (a deterministic table is
one-hot); ``s = x * C + y`` in the factored MDP.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from .kernels import joint_reward, single_agent_kernel, start_distribution
from .soft_bellman import soft_bellman_policy
from .spec import GameSpec


class TabularMDP:
    """Interface: rewards ``reward[b, s]``, start distribution ``start[b, s]``, discount ``gamma``."""

    reward: torch.Tensor
    start: torch.Tensor
    gamma: float
    num_actions: int

    batched_fields: tuple[str, ...] = ("reward", "start")

    @property
    def batch_size(self) -> int:
        return self.reward.shape[0]

    def select(self, idx: torch.Tensor) -> "TabularMDP":
        """The MDPs at batch indices ``idx``."""
        return dataclasses.replace(self, **{f: getattr(self, f)[idx] for f in self.batched_fields})

    @property
    def num_states(self) -> int:
        return self.reward.shape[-1]

    def backup(self, v: torch.Tensor) -> torch.Tensor:
        """``Q[b, s, a] = R[b, s] + gamma * sum_s' T(s' | s, a) v[b, s']``."""
        raise NotImplementedError

    def solve(self, pi: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
        """``V`` with ``(I - gamma * P_pi) V = rhs``, ``P_pi[s, s'] = sum_a pi[s, a] T(s' | s, a)``."""
        raise NotImplementedError

    def propagate(self, d: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
        """One step of the state distribution: ``d'[s'] = sum_s d[s] P_pi[s, s']``."""
        raise NotImplementedError

    def episode_totals(self, pi: torch.Tensor, horizon: int) -> torch.Tensor:
        """``sum_{t=1}^{H} E[R(s_t)]`` under ``pi`` (B, S, A): forward propagation of the state
        distribution ``d_{t+1} = d_t P_pi`` from the start distribution, exact, (B,)."""
        d = self.start.to(pi.dtype)
        total = torch.zeros(d.shape[0], dtype=pi.dtype, device=d.device)
        for t in range(horizon):
            total = total + (d * self.reward).sum(-1)
            if t + 1 < horizon:
                d = self.propagate(d, pi)
        return total


@dataclass
class DenseMDP(TabularMDP):
    kernel: torch.Tensor  # (B, S, A, S)
    reward: torch.Tensor  # (B, S)
    start: torch.Tensor  # (B, S)
    gamma: float
    batched_fields = ("kernel", "reward", "start")

    @property
    def num_actions(self) -> int:
        return self.kernel.shape[2]

    def backup(self, v):
        return self.reward[..., None] + self.gamma * torch.einsum("bsat,bt->bsa", self.kernel, v)

    def solve(self, pi, rhs):
        P_pi = torch.einsum("bsa,bsat->bst", pi, self.kernel)
        eye = torch.eye(self.num_states, dtype=P_pi.dtype, device=P_pi.device)
        return torch.linalg.solve(eye - self.gamma * P_pi, rhs[..., None])[..., 0]

    def propagate(self, d, pi):
        return torch.einsum("bs,bsa,bsat->bt", d, pi, self.kernel)


def _bandwidth(Px: torch.Tensor) -> int:
    """Largest ``|x - x'|`` with ``Px[., x, x'] != 0``: the block bandwidth of ``I - gamma P_pi``."""
    nz = (Px != 0).any(0).nonzero()
    return int((nz[:, 0] - nz[:, 1]).abs().max().item()) if len(nz) else 0


@dataclass
class FactoredMDP(TabularMDP):
    """Agent y's MDP with an autonomous partner: ``T = Px[x, x'] * P[a, y, y']``.

    ``partner_kernel`` (B, C, C), ``agent_kernel`` (A, C, C), ``reward`` (B, C*C) on ``s = x*C + y``.
    """

    partner_kernel: torch.Tensor
    agent_kernel: torch.Tensor
    reward: torch.Tensor
    start: torch.Tensor
    gamma: float
    solve_chunk: int = 16  # systems per block-banded solve: small enough to stay in cache
    batched_fields = ("partner_kernel", "reward", "start")

    def __post_init__(self):
        self.bandwidth = _bandwidth(self.partner_kernel)

    @property
    def num_actions(self) -> int:
        return self.agent_kernel.shape[0]

    @property
    def num_cells(self) -> int:
        return self.agent_kernel.shape[-1]

    def backup(self, v):
        B, C = v.shape[0], self.num_cells
        u = self.partner_kernel @ v.reshape(B, C, C)  # u[x, y'] = sum_x' Px[x, x'] v[x', y']
        # ev[x, (y, a)] = sum_y' u[x, y'] P[a, y, y']: one GEMM with the kernel laid out (y', (y, a))
        P_zya = self.agent_kernel.permute(2, 1, 0).reshape(C, -1)
        ev = (u.reshape(B * C, C) @ P_zya).reshape(B, C * C, -1)
        return self.reward[..., None] + self.gamma * ev

    def agent_blocks(self, pi: torch.Tensor) -> torch.Tensor:
        """``A[b, x, y, y'] = sum_a pi[b, (x, y), a] P[a, y, y']``: y's kernel given x's cell."""
        B, C = pi.shape[0], self.num_cells
        return torch.einsum("bxya,ayz->bxyz", pi.reshape(B, C, C, -1), self.agent_kernel)

    def solve(self, pi, rhs):
        out = []
        for lo in range(0, pi.shape[0], self.solve_chunk):
            hi = lo + self.solve_chunk
            A = self.agent_blocks(pi[lo:hi])
            out.append(_solve_block_banded(self.partner_kernel[lo:hi], A, rhs[lo:hi], self.gamma, self.bandwidth))
        return torch.cat(out, 0)

    def episode_totals(self, pi: torch.Tensor, horizon: int, chunk: int = 64) -> torch.Tensor:
        """``sum_{t=1}^{H} E[R(s_t)]`` under ``pi`` (B, S, A), exact, (B,).

        The same forward propagation as :meth:`propagate`, with y's kernel given x's cell
        (:meth:`agent_blocks`, (C, C) per x) formed once per MDP instead of at every step: a step
        is then two small batched matmuls (1.9x faster here than stepping with :meth:`propagate`,
        441 MDPs, one thread); chunks of ``chunk`` MDPs keep the blocks in cache.
        """
        B, C = pi.shape[0], self.num_cells
        out = torch.empty(B, dtype=torch.float64, device=pi.device)
        for lo in range(0, B, chunk):
            hi = min(lo + chunk, B)
            n = hi - lo
            blocks = self.agent_blocks(pi[lo:hi]).reshape(n * C, C, C)
            partner_t = self.partner_kernel[lo:hi].transpose(-1, -2).contiguous()
            reward = self.reward[lo:hi].reshape(n, C, C).to(pi.dtype)
            d = self.start[lo:hi].reshape(n, C, C).to(pi.dtype)
            total = torch.zeros(n, dtype=pi.dtype, device=pi.device)
            for t in range(horizon):
                total += (d * reward).sum((1, 2))
                if t + 1 < horizon:
                    y_moved = torch.bmm(d.reshape(n * C, 1, C), blocks).reshape(n, C, C)  # y steps given x's cell
                    d = torch.bmm(partner_t, y_moved)  # then x steps, whatever y did
            out[lo:hi] = total
        return out

    def propagate(self, d, pi):
        B, C = d.shape[0], self.num_cells
        A_ = self.num_actions
        # e[x, y'] = sum_{y, a} d[x, y] pi[(x, y), a] P[a, y, y']: one GEMM with inner size C * A
        weighted = (d[..., None] * pi).reshape(B * C, C * A_)
        P_ya = self.agent_kernel.permute(1, 0, 2).reshape(C * A_, C)
        e = (weighted @ P_ya).reshape(B, C, C)
        return (self.partner_kernel.transpose(-1, -2) @ e).reshape(B, C * C)


def _solve_block_banded(Px: torch.Tensor, A: torch.Tensor, rhs: torch.Tensor, gamma: float, w: int) -> torch.Tensor:
    """Solve ``(I - gamma P_pi) V = rhs`` with ``P_pi[(x, y), (x', y')] = Px[x, x'] A[x, y, y']``.

    Ordered by x, the matrix is block-banded (blocks of size C, block bandwidth ``w``: the
    partner moves at most one row per step, so ``w = size``). Block Gaussian elimination
    without pivoting is stable here: ``I - gamma P_pi`` is strictly diagonally dominant by rows,
    a property Gaussian elimination preserves. Cost ~ C * w^2 * 2C^3 flops, about 8x less than
    a dense LU at the 5 x 5 grid, and no 625 x 625 matrix is formed.

    Layout: row-block ``i`` is stored as ``U[:, i]`` of shape (m, (2w+1) m + 1): its 2w+1 band
    blocks side by side, then the right-hand side, so each elimination step is one solve and
    one batched matmul on contiguous slices.
    """
    B, nb, m, _ = A.shape
    dtype, device = A.dtype, A.device
    offsets = torch.arange(-w, w + 1, device=device)
    cols = torch.arange(nb, device=device)[:, None] + offsets  # (nb, 2w+1)
    valid = (cols >= 0) & (cols < nb)
    px_band = torch.gather(Px, 2, cols.clamp(0, nb - 1).expand(B, nb, 2 * w + 1)) * valid
    U = torch.empty(B, nb, m, (2 * w + 1) * m + 1, dtype=dtype, device=device)
    band = U[..., :-1].view(B, nb, m, 2 * w + 1, m)
    torch.mul(A[:, :, :, None, :], px_band[:, :, None, :, None], out=band)
    band.mul_(-gamma)
    band[:, :, :, w].add_(torch.eye(m, dtype=dtype, device=device))
    U[..., -1] = rhs.reshape(B, nb, m)

    right = slice((w + 1) * m, None)  # the w blocks right of the diagonal, then the rhs
    for i in range(nb):
        # normalise row-block i: piv^-1 [right blocks | rhs]. The pivot blocks are diagonally
        # dominant (well conditioned), and an explicit inverse turns the solve into one GEMM.
        r_i = torch.linalg.inv(U[:, i, :, w * m : (w + 1) * m]) @ U[:, i, :, right]
        U[:, i, :, right] = r_i
        k = min(w, nb - 1 - i)
        if not k:
            continue
        # eliminate column-block i from the k row-blocks below it, as one (k m x m) GEMM
        L = torch.stack([U[:, i + dr, :, (w - dr) * m : (w - dr + 1) * m] for dr in range(1, k + 1)], 1)
        update = torch.bmm(L.reshape(B, k * m, m), r_i).view(B, k, m, w * m + 1)
        for dr in range(1, k + 1):
            U[:, i + dr, :, (w + 1 - dr) * m : (2 * w + 1 - dr) * m] -= update[:, dr - 1, :, :-1]
            U[:, i + dr, :, -1] -= update[:, dr - 1, :, -1]

    V = torch.empty(B, nb, m, dtype=dtype, device=device)
    for i in reversed(range(nb)):
        k = min(w, nb - 1 - i)
        acc = U[:, i, :, -1]
        if k:
            blocks = U[:, i, :, (w + 1) * m : (w + 1 + k) * m]  # (B, m, k m)
            acc = acc - (blocks @ V[:, i + 1 : i + 1 + k].reshape(B, k * m, 1))[..., 0]
        V[:, i] = acc
    return V.reshape(B, nb * m)


def gathering_mdp(theta: torch.Tensor, spec: GameSpec, partner_policy: torch.Tensor | None = None) -> FactoredMDP:
    """Agent y's MDP M(theta) for a batch of types theta (B, 2), in factorised form.

    ``partner_policy`` (B, C, A) overrides x's soft-Bellman policy (e.g. to reuse one solved
    earlier); by default it is computed from theta.
    """
    theta = theta.to(torch.float64).reshape(-1, 2)
    P = single_agent_kernel(spec, device=theta.device)
    if partner_policy is None:
        partner_policy = soft_bellman_policy(theta, spec).policy
    Px = torch.einsum("bxa,axz->bxz", partner_policy.to(torch.float64), P)
    reward = joint_reward(theta, spec).reshape(theta.shape[0], -1)
    start = start_distribution(spec, (theta.shape[0],), device=theta.device)
    return FactoredMDP(Px, P, reward, start, spec.gamma)
