"""Expected episode totals ``G_{theta_test}(table)``, memoised: the exact evaluator's inner loop.

Along a protocol the same (type, stationary policy) pairs recur episode after episode (a pool
has few members; a converged estimate stops changing the greedy table), so each distinct pair
is solved once (:func:`rp_torchrl.game.episode_return`, exact) and looked up afterwards.
"""

from __future__ import annotations

import torch

from ..game.mdp import FactoredMDP
from ..game.solvers import episode_return


class ExpectedReturns:
    """``G[k, table]`` for the types of ``mdps`` (K rows) and any deterministic tables."""

    def __init__(self, mdps: FactoredMDP, horizon: int, rows_per_batch: int = 512, full_table=None):
        """``full_table(candidates) -> (K, P)``, if given, supplies every candidate's G at once
        (e.g. from the disk cache) instead of solving the pairs as they come."""
        self.mdps, self.horizon, self.rows_per_batch = mdps, horizon, rows_per_batch
        self.full_table = full_table
        self._by_table: dict[bytes, float] = {}
        self._by_candidate: torch.Tensor | None = None  # (K, P) dense memo, NaN = not yet solved
        self.solved = 0  # number of G evaluations so far (for logging)

    def _solve(self, type_idx: torch.Tensor, tables: torch.Tensor) -> torch.Tensor:
        out = []
        for lo in range(0, len(type_idx), self.rows_per_batch):
            sub = self.mdps.select(type_idx[lo : lo + self.rows_per_batch])
            out.append(episode_return(sub, tables[lo : lo + self.rows_per_batch], self.horizon))
        self.solved += len(type_idx)
        return torch.cat(out) if out else torch.empty(0, dtype=torch.float64, device=tables.device)

    def of_tables(self, type_idx: torch.Tensor, tables: torch.Tensor) -> torch.Tensor:
        """G for rows (type index (N,), table (N, S))."""
        keys = torch.cat([type_idx[:, None].to(torch.int64), tables.to(torch.int64)], 1).to(torch.int16).cpu().numpy()
        raw = [row.tobytes() for row in keys]
        missing = {}
        for i, key in enumerate(raw):
            if key not in self._by_table and key not in missing:
                missing[key] = i
        if missing:
            idx = torch.tensor(list(missing.values()), device=tables.device)
            for key, value in zip(missing, self._solve(type_idx[idx], tables[idx]).tolist()):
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
            memo[pairs[:, 0], pairs[:, 1]] = self._solve(pairs[:, 0], candidates[pairs[:, 1]])
            values = memo[type_idx, choice]
        return values
