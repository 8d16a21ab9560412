"""Bench section ``tables``: the tables of :mod:`rp_torchrl.game.tables`, each beside the path it replaced.

* G table 441 x 81 (the G of the 81 best responses of Theta_0.25 at the 441 types of Theta_0.1),
  against the dense forward propagation (:meth:`FactoredMDP.episode_totals_reference`) in the
  row blocks of the former ``value_table``, timed on a slice of types and scaled by pairs.
* FixedMM and FixedBest from an empty cache (best responses included), against the full 441 x 441
  J table they used to need, timed on a slice of types and scaled by pairs.
* The best responses of the 441 types of Theta_0.1.
* G of distinct (type, table) pairs, AdaptDQN's scoring (every table its own propagation): the compiled
  loop of :mod:`rp_torchrl.game.native` against the torch loop it runs instead where it cannot be built.

``--quick`` shrinks each problem (the notes say to what); the reference slices are always timed in
the same run, and the slices' values are checked against the fast path's (``extra``).
"""

from __future__ import annotations

import tempfile

import torch

from ..game import native
from ..game.mdp import gathering_mdp
from ..game.solvers import best_response, policy_probs
from ..game.spec import GameSpec, theta_grid
from ..game.tables import best_responses, pair_returns, regret_picks, torch_threads, value_table
from .core import BenchContext, Figure, timed

SECTION = "tables"


def _reference_table(policies: torch.Tensor, thetas: torch.Tensor, spec: GameSpec, measure: str,
                     rows_per_batch: int = 512) -> torch.Tensor:
    """The former ``value_table``: (type, policy) rows in blocks of ``rows_per_batch``, J by the
    block-banded solve, G by the dense forward propagation."""
    K, P = len(thetas), len(policies)
    mdps = gathering_mdp(thetas, spec)
    table = torch.empty(K, P, dtype=torch.float64)
    per_batch = max(1, rows_per_batch // P)
    for lo in range(0, K, per_batch):
        idx = torch.arange(lo, min(K, lo + per_batch))
        mdp = mdps.select(idx.repeat_interleave(P))
        pi = policy_probs(policies.repeat(len(idx), 1), mdp.num_actions)
        if measure == "J":
            values = (mdp.start * mdp.solve(pi, mdp.reward.to(torch.float64))).sum(-1)
        else:
            values = mdp.episode_totals_reference(pi, spec.horizon)
        table[idx] = values.reshape(len(idx), P)
    return table


def _one_thread(fn):
    """``fn()`` with one torch thread: the former paths' fastest setting on this project's busy 2 cores."""
    with torch_threads(1):
        return fn()


def _g_table(ctx: BenchContext, spec: GameSpec, types: torch.Tensor) -> Figure:
    pool = best_responses(theta_grid(0.25), spec).policy  # 81
    policies = pool[::20][:4] if ctx.quick else pool  # quick: 4 of the 81 policies (2 per worker)
    seconds, _ = timed(lambda: value_table(policies, types, spec, "G"))
    scale = (441 * 81) / (len(types) * len(policies))
    every = 28 if ctx.quick else 63  # a slice of 16 or 7 types for the former path (64 or 567 pairs)
    slice_types = types[::every]
    ref_seconds, ref = timed(lambda: _one_thread(lambda: _reference_table(policies, slice_types, spec, "G")))
    ref_scale = (441 * 81) / (len(slice_types) * len(policies))
    # exactness on the same MDPs (building them at another thread count moves x's soft-Bellman
    # policy by round-off, and G by up to ~1e-9 with it)
    mdps = _one_thread(lambda: gathering_mdp(slice_types, spec))
    K, P = len(slice_types), len(policies)
    fast = _one_thread(lambda: pair_returns(mdps, torch.arange(K).repeat(P), torch.arange(P).repeat_interleave(K),
                                            policies, spec.horizon).reshape(P, K).T)
    slow = torch.stack([mdps.episode_totals_reference(policy_probs(p.expand(len(slice_types), -1), 5), spec.horizon)
                        for p in policies], 1)
    error = float((fast - slow).abs().max())
    size = f"{len(types)} x {len(policies)}"
    return Figure(SECTION, "G table 441 x 81", seconds * scale, "s", "dense forward propagation (before)",
                  ref_seconds * ref_scale, target=30.0,
                  note=(f"measured {size}{' (quick), scaled by pairs' if scale != 1 else ''}, {ctx.threads} "
                        f"thread(s); baseline (1 torch thread) timed on {len(slice_types)} x {len(policies)} and "
                        f"scaled by pairs to 441 x 81; largest difference to it {error:.1e}"),
                  extra={"measured_seconds": seconds, "pairs": len(types) * len(policies), "max_abs_diff": error,
                         "baseline_measured_seconds": ref_seconds})


def _fixed_picks(ctx: BenchContext, spec: GameSpec) -> Figure:
    grid = theta_grid(0.5 if ctx.quick else 0.1)
    K = len(grid)

    def picks():
        with tempfile.TemporaryDirectory() as cache:  # an empty cache: best responses included
            tables = best_responses(grid, spec, cache_dir=cache).policy
            return regret_picks(tables, grid, spec, cache_dir=cache)

    seconds, result = timed(picks)
    candidates = best_responses(grid, spec).policy
    slice_types = grid[:1] if ctx.quick else grid[[0, 220]]
    ref_seconds, _ = timed(lambda: _one_thread(lambda: _reference_table(candidates, slice_types, spec, "J")))
    ref_full = ref_seconds * K / len(slice_types)
    fraction = result["mean"].evaluated
    return Figure(SECTION, f"FixedMM + FixedBest picks {K} x {K} (empty cache)", seconds, "s",
                  f"full {K} x {K} J table (before)", ref_full, target=None if ctx.quick else 90.0,
                  note=(f"{'quick: Theta_0.5 candidates and types; ' if ctx.quick else ''}branch and bound, "
                        f"{100 * fraction:.1f}% of the table solved exactly, {ctx.threads} worker thread(s); "
                        f"baseline (1 torch thread) timed on {len(slice_types)} x {K} and scaled by pairs"),
                  extra={c: {"index": p.index, "theta": grid[p.index].tolist(), "worst": p.worst, "mean": p.mean}
                         for c, p in result.items()})


def _best_responses(ctx: BenchContext, spec: GameSpec, types: torch.Tensor) -> Figure:
    seconds, br = timed(lambda: best_responses(types, spec), repeat=1 if ctx.quick else 2)  # quick: Theta_0.2
    ref_seconds, _ = timed(lambda: _one_thread(lambda: best_response(gathering_mdp(types, spec))))
    return Figure(SECTION, f"best responses of {len(types)} types", seconds, "s",
                  "one policy iteration over all types, 1 torch thread (before)", ref_seconds,
                  note=f"policy iteration, {br.iterations} iterations, no cache, 1 torch thread"
                       + (" (quick: Theta_0.2)" if ctx.quick else ""))


def _g_pairs(ctx: BenchContext, spec: GameSpec) -> Figure:
    """G of (type, table) pairs one by one (no shared table), as the protocol's evaluator solves them
    (:func:`~rp_torchrl.game.tables.pair_returns`): random tables at random types of Theta_0.1."""
    pairs = 64 if ctx.quick else 1024
    g = torch.Generator().manual_seed(0)
    mdps = gathering_mdp(theta_grid(0.1), spec)
    types = torch.randint(0, 441, (pairs,), generator=g)
    tables = torch.randint(0, 5, (pairs, spec.num_states), generator=g)
    built = native.library() is not None  # built (or found) before the clock starts

    def solve() -> torch.Tensor:
        return pair_returns(mdps, types, torch.arange(pairs), tables, spec.horizon)

    seconds, fast = timed(solve)
    with native.switched_off():
        ref_seconds, slow = timed(solve)
    return Figure(SECTION, "G of one (type, table) pair", 1e3 * seconds / pairs, "ms", "torch loop (before)",
                  1e3 * ref_seconds / pairs,
                  note=(f"{pairs} pairs, {ctx.threads} thread(s); "
                        + ("compiled loop; " if built else "compiled loop NOT AVAILABLE here (both are the torch "
                                                           "loop); ")
                        + ("bit-identical to the torch loop" if torch.equal(fast, slow) else
                           f"largest difference to the torch loop {float((fast - slow).abs().max()):.1e}")),
                  extra={"pairs": pairs, "compiled": built, "identical": bool(torch.equal(fast, slow))})


def figures(ctx: BenchContext) -> list[Figure]:
    if ctx.device.type != "cpu":
        return [Figure(SECTION, "skipped", 0.0, "s", note=f"the tables run on the CPU; device {ctx.device} not used")]
    spec = GameSpec()
    types = theta_grid(0.1)
    return [_best_responses(ctx, spec, theta_grid(0.2) if ctx.quick else types), _g_table(ctx, spec, types),
            _fixed_picks(ctx, spec), _g_pairs(ctx, spec)]
