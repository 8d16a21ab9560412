"""Expected episode totals ``G_{theta_test}(table)``, memoised: the exact evaluator's inner loop.

Along a protocol the same (type, stationary policy) pairs recur episode after episode (a pool
has few members; a converged estimate stops changing the greedy table), so each distinct pair
is solved once (:func:`rp_torchrl.game.episode_return`, exact) and looked up afterwards.

A pool's members are solved per member for all the types that need it
(:meth:`FactoredMDP.shared_policy_sums`, the arithmetic of :func:`rp_torchrl.game.tables.value_table`),
so a protocol with the cached full table and one without give the same totals bit for bit.

:func:`segment_protocol` scores partners whose table changes between episodes (``partner=switching``,
docs/partners.md): each (partner, episode) is scored at the MDP of the table x plays in that episode,
against the best response to that table, so its regret is measured per segment.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import torch

from ..game.kernels import kernel_canonical_actions
from ..game.mdp import FactoredMDP
from ..game.partners import PartnerModel, partner_optimal_values, population_mdps
from ..game.solvers import episode_return
from ..game.spec import GameSpec, theta_grid
from ..game.tables import parallel_map
from ..inference.base import TypeInference
from ..inference.run import inference_pass, population_episodes


class ExpectedReturns:
    """``G[k, table]`` for the types of ``mdps`` (K rows) and any deterministic tables."""

    def __init__(self, mdps: FactoredMDP, horizon: int, rows_per_batch: int = 512, full_table=None):
        """``full_table(candidates) -> (K, P)``, if given, supplies every candidate's G at once
        (e.g. from the disk cache) instead of solving the pairs as they come."""
        self.mdps, self.horizon, self.rows_per_batch = mdps, horizon, rows_per_batch
        self.full_table = full_table
        self._by_table: dict[bytes, float] = {}  # digest of (type, canonical table) -> G
        self._canon: torch.Tensor | None = None  # (A, C) canonical action of each action at each cell
        self._by_candidate: torch.Tensor | None = None  # (K, P) dense memo, NaN = not yet solved
        self.solved = 0  # number of G evaluations so far (for logging)

    def _solve(self, type_idx: torch.Tensor, tables: torch.Tensor) -> torch.Tensor:
        out = []
        for lo in range(0, len(type_idx), self.rows_per_batch):
            sub = self.mdps.select(type_idx[lo : lo + self.rows_per_batch])
            out.append(episode_return(sub, tables[lo : lo + self.rows_per_batch], self.horizon))
        self.solved += len(type_idx)
        return torch.cat(out) if out else torch.empty(0, dtype=torch.float64, device=tables.device)

    def _solve_members(self, type_idx: torch.Tensor, member: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
        """G of ``candidates[member[i]]`` at type ``type_idx[i]``: one call per member for all its types
        (one torch thread, as :func:`~rp_torchrl.game.tables.value_table` computes its columns)."""
        if not self.mdps.is_stencil:
            return self._solve(type_idx, candidates[member])
        out = torch.empty(len(type_idx), dtype=torch.float64, device=candidates.device)
        groups = [(member == m).nonzero()[:, 0] for m in torch.unique(member)]
        values = parallel_map(lambda rows: self.mdps.select(type_idx[rows]).shared_policy_sums(
            candidates[member[rows[0]]][None], self.horizon)[:, 0], groups, threads=1)
        for rows, v in zip(groups, values):
            out[rows] = v
        self.solved += len(type_idx)
        return out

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
            memo[pairs[:, 0], pairs[:, 1]] = self._solve_members(pairs[:, 0], pairs[:, 1], candidates)
            values = memo[type_idx, choice]
        return values


@dataclass
class SegmentResults:
    """What :func:`segment_protocol` measures, per (test type, run, episode): ``totals`` (K, R, E) (G of
    the table y played, at the MDP of x's table in that episode), ``optimal`` (K, R, E) (G of the best
    response to x's table in that episode), ``thetas`` (K, R, E, 2) (theta_e) and ``truth`` (K, R, E, 2)
    (x's true type in that episode); ``types`` (K, 2) the first segment's types.

    Examples:
        >>> res = segment_protocol(policy, inference, spec, partner=SwitchingPartner(switch_episode=50),
        ...                        type_step=0.5, runs=3, episodes=100)
        >>> res.regret.mean(1).amax(0)  # worst-case regret per episode, against each segment's best response
    """

    types: torch.Tensor
    totals: torch.Tensor
    optimal: torch.Tensor
    thetas: torch.Tensor
    truth: torch.Tensor

    @property
    def regret(self) -> torch.Tensor:
        """Per segment: ``G(pi* of x's table in episode e) - total``, (K, R, E)."""
        return self.optimal - self.totals

    @property
    def inference_error(self) -> torch.Tensor:
        """``|theta_e - x's true type in episode e|_2``, (K, R, E)."""
        return (self.thetas - self.truth).norm(dim=-1)


@torch.no_grad()
def segment_protocol(policy, inference: TypeInference, spec: GameSpec, *, partner: PartnerModel, type_step: float,
                     runs: int, episodes: int, seed: int = 0, sample_rows: int = 20_000,
                     cache_dir=None) -> SegmentResults:
    """The exact protocol (docs/game.md) for any partner model, scored per segment: the test types
    Theta_type_step, ``runs`` partners each, ``episodes`` episodes; x's episodes from the partner's
    population (:func:`~rp_torchrl.inference.run.population_episodes`), the inference module fed as
    in :func:`~rp_torchrl.evaluation.run_protocol`, and episode e of partner n scored at the MDP of the
    table n plays in e (``policy``: any :class:`~rp_torchrl.policies.TypeConditionedPolicy`). For a
    stationary partner this is ``run_protocol``'s exact mode (every episode scored, no shard)."""
    grid = theta_grid(type_step, name="eval.type_step")
    K, R, E = len(grid), runs, episodes
    N = K * R
    partner.check(spec, mode="exact", grid_size=K, runs=R, episodes=E, per_segment=True)
    population = partner.population(grid, spec, runs=R, episodes=E)
    returns = ExpectedReturns(population_mdps(population, spec), spec.horizon)
    optimal_bank = partner_optimal_values(population, spec, cache_dir=cache_dir)  # (M,)
    totals, optimal = (torch.empty(N, E, dtype=torch.float64) for _ in range(2))
    thetas, truth = (torch.empty(N, E, 2, dtype=torch.float64) for _ in range(2))
    reads_posterior = "theta_posterior" in policy.in_keys
    type_keys = torch.arange(K)

    def on_episode(e: int, emitted) -> None:
        inferred = emitted["x"]
        bank = population.bank_index(e, 1, R)[:, 0]  # (N,) x's table in episode e
        thetas[:, e], optimal[:, e], truth[:, e] = inferred["theta_t"], optimal_bank[bank], population.thetas[bank]
        if policy.candidate_tables is not None:
            totals[:, e] = returns.of_candidates(bank, policy.choose(inferred), policy.candidate_tables)
        else:
            totals[:, e] = returns.of_tables(bank, policy.episode_tables(inferred))

    draw = population_episodes(population, spec, type_keys=type_keys, runs=R, seed=seed) if inference.observes else None
    partner_keys = type_keys.repeat_interleave(R) * R + torch.arange(R).repeat(K)
    inference_pass({"x": inference}, rows=N, episodes=E, draw=draw, per_draw=max(1, min(E, sample_rows // N)),
                   true_theta=population.types.repeat_interleave(R, 0), partner_keys=partner_keys,
                   on_episode=on_episode, with_posterior=reads_posterior, store=False)
    shape = (K, R, E)
    return SegmentResults(types=population.types, totals=totals.view(shape), optimal=optimal.view(shape),
                          thetas=thetas.view(*shape, 2), truth=truth.view(*shape, 2))
