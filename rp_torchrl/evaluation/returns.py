"""Expected episode totals ``G_{theta_test}(table)``, memoised: the exact evaluator's inner loop.

Along a protocol the same (type, stationary policy) pairs recur episode after episode (a pool
has few members; a converged estimate stops changing the greedy table), so each distinct pair
is solved once (:func:`rp_torchrl.game.episode_return`, exact) and looked up afterwards.

Every pair goes through :func:`rp_torchrl.game.tables.pair_returns`, the loop that builds the cached
G tables, so a protocol with a pool's cached full table and one without give the same totals bit for bit.
"""

from __future__ import annotations

import hashlib

import torch

from ..game.kernels import kernel_canonical_actions
from ..game.mdp import FactoredMDP
from ..game.tables import pair_returns


class ExpectedReturns:
    """``G[k, table]`` for the types of ``mdps`` (K rows) and any deterministic tables.

    Examples:
        >>> from rp_torchrl.game import GameSpec, gathering_mdp, theta_grid
        >>> from rp_torchrl.game.tables import best_responses
        >>> spec = GameSpec(horizon=20)
        >>> grid = theta_grid(1.0)  # K = 9 types
        >>> returns = ExpectedReturns(gathering_mdp(grid, spec), spec.horizon)
        >>> tables = best_responses(grid, spec).policy  # (9, 625): each type's best response
        >>> G = returns.of_tables(torch.arange(9), tables)  # each type against its own best response
        >>> G.shape, G.dtype, returns.solved
        (torch.Size([9]), torch.float64, 9)
        >>> torch.equal(returns.of_tables(torch.arange(9), tables), G), returns.solved  # memoised: none solved again
        (True, 9)
        >>> returns.of_candidates(torch.tensor([0, 8]), torch.tensor([8, 8]), tables).shape  # candidate 8 at types 0, 8
        torch.Size([2])
    """

    def __init__(self, mdps: FactoredMDP, horizon: int, *, full_table=None):
        """``full_table(candidates) -> (K, P)``, if given, supplies every candidate's G at once
        (e.g. from the disk cache) instead of solving the pairs as they come."""
        self.mdps, self.horizon = mdps, horizon
        self.full_table = full_table
        self._by_table: dict[bytes, float] = {}  # digest of (type, canonical table) -> G
        self._canon: torch.Tensor | None = None  # (A, C) canonical action of each action at each cell
        self._by_candidate: torch.Tensor | None = None  # (K, P) dense memo, NaN = not yet solved
        self.solved = 0  # number of G evaluations so far (for logging)

    def _solve(self, type_idx: torch.Tensor, table_idx: torch.Tensor, tables: torch.Tensor) -> torch.Tensor:
        """G of ``tables[table_idx[i]]`` at type ``type_idx[i]``: the pair loop of the G tables."""
        self.solved += len(type_idx)
        return pair_returns(self.mdps, type_idx, table_idx, tables, self.horizon)

    def of_tables(self, type_idx: torch.Tensor, tables: torch.Tensor) -> torch.Tensor:
        """G for rows (type index (N,), table (N, S)).

        Tables are first made canonical (each action replaced by the lowest one with the same kernel
        row at y's cell: :func:`~rp_torchrl.game.kernels.canonical_actions`), which changes no G, so
        that tables differing only between such actions are solved once; a pair is remembered by a
        128-bit digest of (type, canonical table), so a long run's memo stays small.
        """
        if self._canon is None:
            self._canon = kernel_canonical_actions(self.mdps.agent_kernel).to(tables.device)  # (A, C)
            C = self.mdps.agent_kernel.shape[-1]
            self._y_cell = torch.arange(tables.shape[-1], device=tables.device) % C  # s = x * C + y
        tables = self._canon[tables.long(), self._y_cell.expand_as(tables)]
        keys = torch.cat([type_idx[:, None].to(torch.int64), tables], 1).to(torch.int16).cpu().numpy()
        raw = [hashlib.blake2b(row.tobytes(), digest_size=16).digest() for row in keys]
        missing = {}
        for i, key in enumerate(raw):
            if key not in self._by_table and key not in missing:
                missing[key] = i
        if missing:
            idx = torch.tensor(list(missing.values()), device=tables.device)
            for key, value in zip(missing, self._solve(type_idx[idx], idx, tables).tolist()):
                self._by_table[key] = value
        return torch.tensor([self._by_table[key] for key in raw], dtype=torch.float64, device=tables.device)

    def of_candidates(self, type_idx: torch.Tensor, choice: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
        """G for rows (type index (N,), index into ``candidates`` (P, S))."""
        K, P = self.mdps.batch_size, len(candidates)
        if self._by_candidate is None or self._by_candidate.shape[1] != P:
            if self.full_table is not None:
                self._by_candidate = self.full_table(candidates).to(device=candidates.device, dtype=torch.float64)
            else:
                self._by_candidate = torch.full((K, P), float("nan"), dtype=torch.float64, device=candidates.device)
        memo = self._by_candidate
        values = memo[type_idx, choice]
        todo = torch.isnan(values)
        if todo.any():
            pairs = torch.unique(torch.stack([type_idx[todo], choice[todo]], 1), dim=0)
            memo[pairs[:, 0], pairs[:, 1]] = self._solve(pairs[:, 0], pairs[:, 1], candidates)
            values = memo[type_idx, choice]
        return values
