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

Each agent moves at most to a neighbouring cell, so in the factored MDP one step of either agent
is a 5-point stencil (:func:`~rp_torchrl.game.kernels.stencil_weights`). The episode totals G, and
partial sums of J's series, are computed backwards with those stencils (:meth:`FactoredMDP.discounted_sums` for any
(MDP, policy) pairs: every G of the project; :meth:`FactoredMDP.shared_policy_sums` for every MDP
with each of a few deterministic tables, where y's step becomes a GEMM: the J bounds of the
least-regret picks).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import torch

from . import native
from .kernels import (grid_side, joint_reward, on_stencil, single_agent_kernel, start_distribution, stencil_offsets,
                      stencil_weights)
from .soft_bellman import soft_bellman_policy
from .spec import GameSpec


# MDPs per call of the compiled G loop (rp_torchrl.game.native): enough blocks of pairs for every thread
NATIVE_CHUNK = 1024


class TabularMDP:
    """Interface: rewards ``reward[b, s]``, start distribution ``start[b, s]``, discount ``gamma``.

    Examples:
        The interface on agent y's gathering MDPs (:func:`gathering_mdp`, a :class:`FactoredMDP`):

        >>> from rp_torchrl.game import theta_grid
        >>> spec = GameSpec(horizon=20)
        >>> mdp = gathering_mdp(theta_grid(1.0), spec)  # M(theta) for the 9 types of Theta_1.0
        >>> isinstance(mdp, TabularMDP), mdp.batch_size, mdp.num_states, mdp.num_actions
        (True, 9, 625, 5)
        >>> sub = mdp.select(torch.tensor([2, 6]))  # theta = (-1, 1) and (1, -1)
        >>> pi = torch.full((2, 625, 5), 0.2, dtype=torch.float64)  # y moves uniformly at random
        >>> sub.backup(torch.zeros(2, 625, dtype=torch.float64)).shape  # Q[b, s, a]
        torch.Size([2, 625, 5])
        >>> v = sub.solve(pi, sub.reward)  # V^pi = (I - gamma P_pi)^-1 R
        >>> v.shape, torch.allclose((pi * sub.backup(v)).sum(-1), v)  # V^pi(s) = sum_a pi(a|s) Q^pi(s, a)
        (torch.Size([2, 625]), True)
        >>> torch.allclose(sub.propagate(sub.start, pi).sum(-1), torch.ones(2, dtype=torch.float64))
        True
        >>> G = TabularMDP.episode_totals(sub, pi, spec.horizon)  # the interface's forward propagation
        >>> G.shape, torch.allclose(G, sub.episode_totals(pi, spec.horizon))  # = FactoredMDP's own
        (torch.Size([2]), True)
    """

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
    """A batch of MDPs with an explicit kernel ``kernel[b, s, a, s']`` (B, S, A, S), rewards ``reward[b, s]``
    and start distribution ``start[b, s]``.

    Examples:
        Two states; action 0 stays, action 1 switches; only state 1 pays:

        >>> from rp_torchrl.game.solvers import best_response
        >>> eye = torch.eye(2, dtype=torch.float64)
        >>> mdp = DenseMDP(kernel=torch.stack([eye, eye.flip(-1)], 1)[None],
        ...                reward=torch.tensor([[0.0, 1.0]], dtype=torch.float64),
        ...                start=torch.tensor([[1.0, 0.0]], dtype=torch.float64), gamma=0.9)
        >>> mdp.batch_size, mdp.num_states, mdp.num_actions
        (1, 2, 2)
        >>> br = best_response(mdp)  # switch to state 1, then stay
        >>> br.policy.tolist(), br.v.round(decimals=6).tolist()
        ([[1, 0]], [[9.0, 10.0]])
        >>> pi = torch.nn.functional.one_hot(br.policy, 2).double()
        >>> mdp.episode_totals(pi, horizon=3).tolist()  # rewards 0, 1, 1
        [2.0]
    """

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

    Examples:
        >>> from rp_torchrl.game import GameSpec, theta_grid
        >>> spec = GameSpec(horizon=20)
        >>> mdp = gathering_mdp(theta_grid(1.0), spec)  # y's MDP M(theta) for each of 9 types
        >>> mdp.batch_size, mdp.num_states, mdp.num_actions, tuple(mdp.partner_kernel.shape)
        (9, 625, 5, (9, 25, 25))
        >>> pi = torch.full((9, 625, 5), 0.2, dtype=torch.float64)  # y moves uniformly at random
        >>> G = mdp.episode_totals(pi, spec.horizon)  # exact expected total of a 20-step episode
        >>> G.shape, torch.allclose(G, mdp.episode_totals_reference(pi, spec.horizon))
        (torch.Size([9]), True)
        >>> mdp.backup(torch.zeros(9, 625, dtype=torch.float64)).shape  # Q[b, s, a]
        torch.Size([9, 625, 5])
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
        """``G = sum_{t=1}^{H} E[R(s_t)] = D_0 . sum_{t<H} P_pi^t R`` under ``pi`` (B, S, A), exact, (B,).

        Evaluated backwards, ``V_{t+1} = R + P_pi V_t``, with both agents' moves as 5-point stencils
        (:func:`~rp_torchrl.game.kernels.stencil_weights`): a step costs ~10 multiply-adds per joint state
        instead of ~50 for the dense (C, C) blocks of :meth:`episode_totals_reference`; chunks of ``chunk`` MDPs
        keep the weights in cache. Falls back to the reference where a kernel leaves the stencil.
        """
        if not self.is_stencil:
            return self.episode_totals_reference(pi, horizon, chunk)
        return self.discounted_sums(pi, horizon, chunk=chunk)

    @property
    def is_stencil(self) -> bool:
        """Whether every move of both agents stays within a cell's 5-point neighbourhood (docs/game.md's kernel)."""
        if not hasattr(self, "_is_stencil"):
            n = grid_side(self.num_cells)
            self._is_stencil = n is not None and on_stencil(self.agent_kernel, n) and on_stencil(self.partner_kernel, n)
        return self._is_stencil

    def discounted_sums(self, pi: torch.Tensor, steps: int, *, discount: float = 1.0,
                        reward: torch.Tensor | None = None,
                        chunk: int = 64) -> torch.Tensor:
        """``D_0 . sum_{t<T} (discount P_pi)^t r`` per MDP, (B,): G for ``discount=1, T=H, r=R``, a
        T-step partial sum of J's series for ``discount=gamma``. ``r`` (B, S) defaults to ``reward``.

        Layout (x, y, b): the MDP index is innermost, so each stencil term is one contiguous
        multiply-add over the whole chunk, and a shift of x or y is a slice of a zero-padded buffer.
        On the CPU the loop runs compiled (:mod:`rp_torchrl.game.native`, the same bits) where the C
        source can be built, else as torch ops (:func:`_backward_sums`).
        """
        B, C = pi.shape[0], self.num_cells
        n = grid_side(C)
        reward = (self.reward if reward is None else reward).to(torch.float64)
        out = torch.empty(B, dtype=torch.float64, device=pi.device)
        if native.enabled() and pi.device.type == "cpu":
            chunk = max(chunk, NATIVE_CHUNK)  # the compiled loop keeps its own blocks in cache
        for lo in range(0, B, chunk):
            hi = min(lo + chunk, B)
            wx = stencil_weights(self.partner_kernel[lo:hi], n).permute(0, 2, 1)[:, :, None]  # (5, x, 1, b)
            wy = discount * self._agent_stencil(pi[lo:hi])
            r = _xyb(reward[lo:hi], C)
            v = native.backward_sums(r, wx, wy, steps, n)  # the same bits as the torch loop, or None
            if v is None:
                v, _ = _backward_sums(r, wx.contiguous(), steps, n, lambda u, out: _stencil_y(wy, u, r, n, out),
                                      y_pad=n)
            out[lo:hi] = (_xyb(self.start[lo:hi].to(torch.float64), C) * v).sum((0, 1))
        return out

    def table_totals(self, mdp_idx: torch.Tensor, table_idx: torch.Tensor, tables: torch.Tensor,
                     horizon: int) -> torch.Tensor | None:
        """G of deterministic tables, ``D_0 . sum_{t<H} P_p^t r`` for pair ``i`` = (MDP ``mdp_idx[i]``,
        table ``tables[table_idx[i]]`` (P, S) with actions in ``0..A-1``), (N,); or None where the
        compiled loop is not available, a kernel leaves the stencil or an index is outside its range.

        :meth:`discounted_sums` of ``self.select(mdp_idx)`` and the one-hot tables, without forming
        them: :func:`rp_torchrl.game.native.table_sums` builds each block's weights from the per-type
        stencils and the tables (the same values), and the start is summed as there (the same bits).
        """
        n, C = grid_side(self.num_cells), self.num_cells
        if not self.is_stencil or not (_in_range(mdp_idx, self.batch_size) and _in_range(table_idx, len(tables))):
            return None  # an index the loop cannot read: torch's indexing decides (it wraps or raises)
        wx_types = stencil_weights(self.partner_kernel, n).permute(1, 0, 2)  # (K, 5, C)
        agent = stencil_weights(self.agent_kernel, n)  # (5, A, C): P[a, y, y + o_j]
        v = native.table_sums(wx_types, self.reward.to(torch.float64), agent, mdp_idx, table_idx, tables,
                              horizon, n)
        if v is None:
            return None
        return (_xyb(self.start[mdp_idx].to(torch.float64), C) * v.view(C, C, -1)).sum((0, 1))

    def _agent_stencil(self, pi: torch.Tensor) -> torch.Tensor:
        """y's kernel given x's cell, ``P_pi[(x, y), y'] = sum_a pi[(x, y), a] P[a, y, y']``, as stencil weights
        (5, x, y, b) for policies ``pi`` (b, S, A).

        A deterministic table (one-hot ``pi``, as every evaluated table of y is) picks its action's row:
        a gather from the kernel's own stencil weights, which is what the sum over actions gives (the
        other terms add exact zeros), so both ways give the same bits.
        """
        b, C = pi.shape[0], self.num_cells
        n = grid_side(C)
        top, action = pi.max(-1)
        if bool((top == 1).all()):
            agent = stencil_weights(self.agent_kernel, n).to(torch.float64)  # (5, A, C): P[a, y, y + o_j]
            cells = torch.arange(C, device=pi.device)
            index = (action.reshape(b, C, C) * C + cells).permute(1, 2, 0)  # (x, y, b): a(x, y) * C + y
            return agent.reshape(5, -1)[:, index]
        y_rows = torch.einsum("bxya,ayz->bxyz", pi.reshape(b, C, C, -1).to(torch.float64), self.agent_kernel)
        return stencil_weights(y_rows, n).permute(0, 2, 3, 1).contiguous()

    def shared_policy_sums(self, tables: torch.Tensor, steps: int, *, discount: float = 1.0,
                           reward: Callable[[int], torch.Tensor] | None = None, chunk: int = 96,
                           with_bounds: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``out[b, p] = D_0 . sum_{t<T} (discount P_p)^t r`` for every MDP b and deterministic table
        ``tables[p]`` (P, S), (B, P); ``reward(p)`` (B, S) defaults to ``reward``.

        ``with_bounds`` (discount < 1) also returns ``lo, hi`` (B, P) that bound the rest of the
        series, ``D_0 . sum_{t>=T} (discount P)^t r``: with ``delta = (discount P)^(T-1) r`` the last
        term, ``sum_{j>=1} (discount P)^j delta`` lies in ``discount / (1 - discount) [min delta, max delta]``
        because P is stochastic (MacQueen's bounds).

        One policy at a time for all MDPs of a chunk: y's kernel given x's cell is then the same
        (C, C) block for every MDP, so y's step is one GEMM per x-cell (fused with the ``+ r``) and
        only x's step, which depends on the MDP, is a stencil.
        """
        if not self.is_stencil:
            raise ValueError("shared_policy_sums needs kernels whose moves stay within the 5-point neighbourhood")
        B, C = self.batch_size, self.num_cells
        n = grid_side(C)
        cells = torch.arange(C, device=tables.device)
        wx_all = stencil_weights(self.partner_kernel, n).permute(0, 2, 1)[:, :, None]  # (5, x, 1, B)
        start = _xyb(self.start.to(torch.float64), C)
        shared_r = None if reward is not None else _xyb(self.reward.to(torch.float64), C)
        out = torch.empty(B, len(tables), dtype=torch.float64, device=tables.device)
        lo_b, hi_b = torch.empty_like(out), torch.empty_like(out)
        for p, table in enumerate(tables.long()):
            y_rows = self.agent_kernel[table.reshape(C, C), cells]  # (x, y, y') = P[a(x, y), y, y']
            r_all = shared_r if reward is None else _xyb(reward(p).to(torch.float64), C)
            size = math.ceil(B / math.ceil(B / chunk))  # equal chunks of at most ``chunk`` MDPs
            for lo in range(0, B, size):
                hi = min(lo + size, B)
                r = r_all[..., lo:hi].contiguous()
                v, last = _backward_sums(r, wx_all[..., lo:hi].contiguous(), steps, n,
                                         lambda u, out: torch.baddbmm(r, y_rows, u, alpha=discount, out=out), y_pad=0,
                                         keep_last=with_bounds)
                out[lo:hi, p] = (start[..., lo:hi] * v).sum((0, 1))
                if with_bounds:
                    scale = discount / (1.0 - discount)
                    lo_b[lo:hi, p], hi_b[lo:hi, p] = scale * last.amin((0, 1)), scale * last.amax((0, 1))
        return (out, lo_b, hi_b) if with_bounds else out

    def episode_totals_reference(self, pi: torch.Tensor, horizon: int, chunk: int = 64) -> torch.Tensor:
        """``sum_{t=1}^{H} E[R(s_t)]`` under ``pi`` (B, S, A), exact, (B,): the reference for
        :meth:`episode_totals` (forward propagation with dense y-blocks, kept for the tests).

        The same forward propagation as :meth:`propagate`, with y's kernel given x's cell
        (:meth:`agent_blocks`, (C, C) per x) formed once per MDP instead of at every step: a step
        is then two small batched matmuls; chunks of ``chunk`` MDPs keep the blocks in cache.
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


def _in_range(index: torch.Tensor, size: int) -> bool:
    """Whether every entry of ``index`` lies in ``0..size-1``."""
    return not index.numel() or bool((index.min() >= 0) & (index.max() < size))


# ---------------------------------------------------------------- 5-point stencils
def _xyb(values: torch.Tensor, C: int) -> torch.Tensor:
    """(b, S) with ``s = x * C + y`` -> (x, y, b), contiguous."""
    return values.reshape(-1, C, C).permute(1, 2, 0).contiguous()


def _stencil_y(wy: torch.Tensor, padded: torch.Tensor, r: torch.Tensor, n: int, out: torch.Tensor) -> torch.Tensor:
    """``out[x, y] = r[x, y] + sum_j wy[j, x, y] u[x, y + o_j]``; ``padded`` is ``u`` zero-padded by n along y."""
    C = n * n
    torch.addcmul(r, wy[0], padded[:, n : n + C], out=out)
    for j, o in enumerate(stencil_offsets(n)[1:], 1):
        out.addcmul_(wy[j], padded[:, n + o : n + o + C])
    return out


def _backward_sums(r: torch.Tensor, wx: torch.Tensor, steps: int, n: int, y_step: Callable, y_pad: int,
                   keep_last: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``V_T`` of ``V_1 = r``, ``V_{t+1} = y_step(sum_j wx[j] V_t[x + o_j])``: x's move as a stencil
    (``u[x] = sum_x' Px[x, x'] V[x']``), then y's move given x's cell and ``+ r``
    (``y_step(u padded by y_pad along y, out)``).

    ``r`` (x, y, b); ``wx`` (5, x, 1, b). ``V`` is zero-padded by n cells along x, so every
    shifted neighbour is a slice and the pads contribute 0. ``keep_last``: also return the last
    term ``V_T - V_{T-1}`` (else None).
    """
    C = n * n
    v_pad = torch.zeros((C + 2 * n,) + r.shape[1:], dtype=r.dtype, device=r.device)
    u_pad = torch.zeros((C, C + 2 * y_pad) + r.shape[2:], dtype=r.dtype, device=r.device)
    v, u = v_pad[n : n + C], u_pad[:, y_pad : y_pad + C]
    v.copy_(r)
    previous = torch.zeros_like(r) if keep_last else None
    for t in range(steps - 1):
        if keep_last and t == steps - 2:
            previous.copy_(v)
        torch.mul(wx[0], v, out=u)
        for j, o in enumerate(stencil_offsets(n)[1:], 1):
            u.addcmul_(wx[j], v_pad[n + o : n + o + C])
        y_step(u_pad, v)
    return v, (v - previous if keep_last else None)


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
