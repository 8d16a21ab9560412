"""Tables over grids of types: best responses, the J or G of many policies at many types, their
regrets, and the least-regret pick among candidates, with a disk cache that cannot lie.

These are the expensive, reusable computations of the protocol (FixedMM / FixedBest pick by
J-regret over Theta_0.1, the pool and the posterior-aware policies need tables of G), so every
function takes ``cache_dir`` (None: no cache) and an optional ``progress(done, total)`` callback.

* :func:`best_responses`: pi*, Q*, V* of every type.
* :func:`value_table`: ``table[k, p]`` = J or G at type k of the deterministic policy p.
* :func:`optimal_values`: ``J_k(pi*_k)`` or ``G_k(pi*_k)``.
* :func:`regret_table`: ``regret[k, p] = optimal[k] - table[k, p]``.
* :func:`regret_picks`: the candidate of least worst-case (``"minimax"``) or mean (``"mean"``)
  J-regret, by branch and bound: the same pick as the full table, computed on a fraction of it.

The cache (:func:`cached`) keys an entry by its name, its inputs and :func:`code_version` (a hash
of the sources of ``rp_torchrl/game/``, so a change of the solver cannot be served stale
results); entries are plain tensors with a sha256 checksum, loaded with ``weights_only=True``
(a pickle placed in the cache cannot run), written atomically, and any entry that fails a check
is reported with its path and recomputed.
"""

from __future__ import annotations

import ast
import fcntl
import functools
import hashlib
import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import torch

from ..files import atomic_write
from .mdp import NATIVE_CHUNK, FactoredMDP, gathering_mdp
from .solvers import (TIE_TOL, BestResponse, best_response, check_actions, episode_return, first_argmin,
                      policy_probs)
from .spec import GameSpec, check_theta

log = logging.getLogger(__name__)

MEASURES = ("J", "G")
CRITERIA = ("minimax", "mean")
CACHE_FORMAT = "rp_torchrl.cache/2"
Progress = Callable[[int, int], None]


# ---------------------------------------------------------------------- the tables
def best_responses(thetas: torch.Tensor, spec: GameSpec, chunk: int = 512, *, cache_dir=None,
                   progress: Progress | None = None, threads: int | None = 1) -> BestResponse:
    """pi*, Q*, V* for every type in ``thetas`` (K, 2), solved in chunks of at most ``chunk`` types,
    cached. ``threads`` workers of :func:`parallel_map` (default 1: the chunks' batched solves gain
    nothing from a second worker on a busy 2-core machine), each with one torch thread."""
    thetas = _types(thetas)

    def compute() -> dict[str, torch.Tensor]:
        size = min(chunk, max(1, math.ceil(len(thetas) / _threads(threads))))
        parts = parallel_map(lambda lo: best_response(gathering_mdp(thetas[lo : lo + size], spec)),
                             range(0, len(thetas), size), threads=threads, progress=progress)
        return {"policy": torch.cat([p.policy for p in parts]), "q": torch.cat([p.q for p in parts]),
                "v": torch.cat([p.v for p in parts]), "iterations": torch.tensor(max(p.iterations for p in parts))}

    K, S, A = len(thetas), spec.num_states, 5
    expect = {"policy": ((K, S), torch.int64), "q": ((K, S, A), torch.float64), "v": ((K, S), torch.float64),
              "iterations": ((), torch.int64)}
    out = cached("best_responses", (spec.to_dict(), thetas), compute, cache_dir=cache_dir, expect=expect)
    return BestResponse(out["policy"], out["q"], out["v"], int(out["iterations"]))


def value_table(policies: torch.Tensor, thetas: torch.Tensor, spec: GameSpec, measure: str = "J", *,
                cache_dir=None, progress: Progress | None = None, threads: int | None = None) -> torch.Tensor:
    """``table[k, p]``: J or G (``measure``) at type ``thetas[k]`` of the deterministic policy
    ``policies[p]`` (P, S), (K, P) float64, cached.

    G: every (type, policy) pair through :func:`pair_returns`, the one G loop of the project (so a
    cached table and a protocol's own evaluation of a pair agree bit for bit), on ``threads`` torch
    threads (default: torch's thread count). J: exact linear solves (block-banded), each type's MDP
    built once, columns on ``threads`` workers of :func:`parallel_map`.
    """
    _check_measure(measure)
    thetas, policies = _types(thetas), policies.long().cpu()
    K, P = len(thetas), len(policies)

    def compute() -> torch.Tensor:
        mdps = gathering_mdp(thetas, spec)
        if measure == "G":  # pairs column by column, (P * K,) -> (K, P)
            with torch_threads(_threads(threads)):
                values = pair_returns(mdps, torch.arange(K).repeat(P), torch.arange(P).repeat_interleave(K),
                                      policies, spec.horizon, on_rows=lambda pairs: _report(progress, pairs // K, P))
            return values.reshape(P, K).T.contiguous()
        columns = parallel_map(lambda p: _column(mdps, policies[p], spec), range(P), threads=threads,
                               progress=progress)
        return torch.stack(columns, 1) if P else torch.empty(K, 0, dtype=torch.float64)

    return cached(f"{measure}_table", (spec.to_dict(), thetas, policies), compute, cache_dir=cache_dir,
                  expect=((K, P), torch.float64))


def optimal_values(thetas: torch.Tensor, spec: GameSpec, measure: str = "J", *, cache_dir=None,
                   progress: Progress | None = None) -> torch.Tensor:
    """``J_k(pi*_k)`` (V* at the start) or ``G_k(pi*_k)`` for every type, (K,) float64, cached."""
    _check_measure(measure)
    thetas = _types(thetas)
    optimal = best_responses(thetas, spec, cache_dir=cache_dir, progress=progress)
    if measure == "J":
        return (gathering_mdp(thetas, spec).start * optimal.v).sum(-1)

    def compute() -> torch.Tensor:
        mdps = gathering_mdp(thetas, spec)
        return mdps.episode_totals(policy_probs(optimal.policy, mdps.num_actions), spec.horizon)

    return cached("G_optimal", (spec.to_dict(), thetas), compute, cache_dir=cache_dir,
                  expect=((len(thetas),), torch.float64))


def regret_table(policies: torch.Tensor, thetas: torch.Tensor, spec: GameSpec, measure: str = "J", *,
                 cache_dir=None, progress: Progress | None = None) -> torch.Tensor:
    """``regret[k, p] = V_k(pi*_k) - V_k(policies[p])`` with V = J or G, (K, P). J-regrets are >= 0
    up to round-off; G-regrets can be slightly negative (pi* maximises J, not the 500-step G)."""
    optimal = optimal_values(thetas, spec, measure, cache_dir=cache_dir)
    return regrets(value_table(policies, thetas, spec, measure, cache_dir=cache_dir, progress=progress), optimal)


def cached_value_table(policies: torch.Tensor, thetas: torch.Tensor, spec: GameSpec, measure: str = "G",
                       cache_dir=None) -> torch.Tensor:
    """:func:`value_table` through the disk cache (the older name, kept for its callers)."""
    return value_table(policies, thetas, spec, measure, cache_dir=cache_dir)


def regrets(values: torch.Tensor, optimal: torch.Tensor) -> torch.Tensor:
    """``regret[k, p] = optimal[k] - values[k, p]``."""
    return optimal[:, None] - values


def pick_min(scores: torch.Tensor, tie_tol: float = TIE_TOL) -> int:
    """Index of the smallest score of a vector; scores within ``tie_tol`` of it tie and the lowest index wins."""
    return int(first_argmin(scores.reshape(-1), tie_tol))


def _column(mdps: FactoredMDP, table: torch.Tensor, spec: GameSpec, solve_rows: int = 64) -> torch.Tensor:
    """J of one deterministic table (S,) at every MDP of ``mdps``, (B,): exact linear solves."""
    out = []
    for lo in range(0, mdps.batch_size, solve_rows):
        sub = mdps.select(torch.arange(lo, min(lo + solve_rows, mdps.batch_size)))
        pi = policy_probs(table.expand(sub.batch_size, -1), sub.num_actions)
        out.append((sub.start * sub.solve(pi, sub.reward.to(torch.float64))).sum(-1))
    return torch.cat(out)


def pair_returns(mdps: FactoredMDP, mdp_idx: torch.Tensor, table_idx: torch.Tensor, tables: torch.Tensor,
                 horizon: int, *, rows: int = NATIVE_CHUNK, on_rows: Callable[[int], None] | None = None
                 ) -> torch.Tensor:
    """``G[i]`` of the deterministic table ``tables[table_idx[i]]`` (P, S) in the MDP ``mdps[mdp_idx[i]]``,
    (N,) float64: the exact H-step propagation, ``rows`` pairs at a time; ``on_rows(done)`` after each
    block. The compiled loop (:meth:`~rp_torchrl.game.mdp.FactoredMDP.table_totals`) where it is
    available, else :func:`~rp_torchrl.game.solvers.episode_return` on the one-hot tables: the same bits.

    Every G of a deterministic table in the project comes from here (the G tables, the protocol's
    evaluator). Each pair's arithmetic is its own (the pairs are the stencil loop's innermost axis), so
    a pair's G has the same bits whatever else shares its block or how the pairs are chunked.
    """
    out = torch.empty(len(mdp_idx), dtype=torch.float64, device=tables.device)
    check_actions(tables, mdps.num_actions)  # the compiled loop reads y's kernel at them
    for lo in range(0, len(mdp_idx), rows):
        hi = min(lo + rows, len(mdp_idx))
        compiled = mdps.table_totals(mdp_idx[lo:hi], table_idx[lo:hi], tables, horizon)
        out[lo:hi] = compiled if compiled is not None else episode_return(
            mdps.select(mdp_idx[lo:hi]), tables[table_idx[lo:hi]], horizon)
        if on_rows is not None:
            on_rows(hi)
    return out


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``threads`` inside the block (the compiled G loop reads it too)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _check_measure(measure: str) -> None:
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}; got {measure!r}")


def _types(thetas: torch.Tensor) -> torch.Tensor:
    return check_theta(thetas).to(torch.float64).reshape(-1, 2).cpu()


# Progress bars for the builds that were given no ``progress`` callback: a factory (description, total)
# -> a bar with ``update(n)`` and ``close()``, installed by the app (rp_torchrl.run: tqdm's) with
# :func:`show_progress_bars`; None (the default) shows nothing.
_bar_factory: Callable[[str, int], object] | None = None
_building: list[str] = []  # the entries being computed, innermost last (:func:`cached`)
_bars: dict[tuple[str, int], list] = {}  # (description, total) -> [bar, done so far]


def show_progress_bars(factory: Callable[[str, int], object] | None) -> None:
    """Show a bar for every table build from now on (``factory(description, total)``); None: no bars."""
    global _bar_factory
    _bar_factory = factory


def _report(progress: Progress | None, done: int, total: int) -> None:
    if progress is not None:
        progress(done, total)
    elif _bar_factory is not None:
        desc = f"computing {_building[-1]}" if _building else "computing a table"
        bar = _bars.get((desc, total))
        if bar is None:
            bar = _bars[(desc, total)] = [_bar_factory(desc, total), 0]
        bar[0].update(done - bar[1])
        bar[1] = done
        if done >= total:
            bar[0].close()
            del _bars[(desc, total)]


def parallel_map(fn: Callable, items, *, threads: int | None = None, progress: Progress | None = None) -> list:
    """``[fn(i) for i in items]`` on ``threads`` Python threads (default: torch's thread count).

    The work items are whole columns of small torch ops, which release the GIL; each worker runs
    them with one torch thread (torch's intra-op threads would split every small op and spin),
    restored afterwards. ``progress(done, total)`` is called from this thread, in order.
    """
    items = list(items)
    threads = _threads(threads)
    with torch_threads(1):
        if threads <= 1 or len(items) <= 1:
            results = map(fn, items)
            return [_reported(progress, i, len(items), r) for i, r in enumerate(results)]
        with ThreadPoolExecutor(threads) as pool:
            return [_reported(progress, i, len(items), r) for i, r in enumerate(pool.map(fn, items))]


def _reported(progress: Progress | None, i: int, total: int, result):
    _report(progress, i + 1, total)
    return result


def _threads(threads: int | None) -> int:
    return max(1, torch.get_num_threads() if threads is None else threads)


# ---------------------------------------------------------------------- least-regret picks
class RegretPick(NamedTuple):
    """The chosen candidate and its exact J-regrets (its column is always evaluated in full).

    Examples:
        >>> from rp_torchrl.game.spec import theta_grid
        >>> spec = GameSpec(horizon=20, gamma=0.9)
        >>> types = theta_grid(1.0)  # the 9 types of Theta_1.0, their best responses the candidates
        >>> picks = regret_picks(best_responses(types, spec).policy, types, spec)
        >>> pick = picks["minimax"]
        >>> pick.index, types[pick.index].tolist()
        (4, [0.0, 0.0])
        >>> round(pick.worst, 3), round(pick.mean, 3), 0.0 < pick.evaluated <= 1.0
        (3.78, 1.769, True)
        >>> picks["mean"].mean <= pick.mean <= pick.worst
        True
    """

    index: int
    worst: float  # max_k regret[k, index]
    mean: float  # mean_k regret[k, index]
    evaluated: float  # fraction of the (type, candidate) table solved exactly


# Round-off of one J-regret is ~1e-12 (values up to ~100); a candidate is dropped only when its
# lower bound clears the best score by the tie tolerance plus this much, so no candidate that
# could tie with (or beat) the best is ever dropped.
PRUNE_MARGIN = 1e-7
TIGHT = 1e-10  # bounds this close are not refined further


def regret_picks(policies: torch.Tensor, thetas: torch.Tensor, spec: GameSpec, *, criteria=CRITERIA,
                 cache_dir=None, progress: Progress | None = None, gap_steps: tuple[int, ...] = (24, 96, 384),
                 threads: int | None = None, optimal: BestResponse | None = None) -> dict[str, RegretPick]:
    """For each criterion, ``argmin_p max_k regret[k, p]`` (``"minimax"``) or ``argmin_p mean_k
    regret[k, p]`` (``"mean"``) over the J-regret table of ``policies`` (P, S) at ``thetas`` (K, 2),
    with docs/game.md's tie rule, without solving the whole table (branch and bound).

    Bounds: an exactly solved entry is its own bound; any other entry is bracketed by the first T
    terms of the performance-difference series and MacQueen's bounds on its rest
    (:func:`gap_bounds`), with T rising through ``gap_steps`` for the candidates still open. A
    candidate is dropped once its lower-bound score exceeds the least upper-bound score by more
    than the tie tolerance plus :data:`PRUNE_MARGIN`; the survivors' columns are solved exactly
    and the tie rule is applied among them, which gives the full table's pick. ``optimal``: the
    best responses of ``thetas`` where the caller has them already.
    """
    for c in criteria:
        if c not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}; got {c!r}")
    thetas, policies = _types(thetas), policies.long().cpu()

    def compute() -> torch.Tensor:
        best = optimal if optimal is not None else best_responses(thetas, spec, cache_dir=cache_dir)
        picks = _branch_and_bound(policies, thetas, spec, best, tuple(criteria), progress, gap_steps, threads)
        return torch.tensor([[p.index, p.worst, p.mean, p.evaluated] for p in picks.values()], dtype=torch.float64)

    rows = cached("regret_picks", (spec.to_dict(), thetas, policies, tuple(criteria)), compute, cache_dir=cache_dir,
                  expect=((len(criteria), 4), torch.float64))
    return {c: RegretPick(int(r[0]), float(r[1]), float(r[2]), float(r[3])) for c, r in zip(criteria, rows)}


def gap_bounds(mdps: FactoredMDP, table: torch.Tensor, optimal: BestResponse, steps: int
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper bounds (B,), (B,) on the J-regret ``J(pi*) - J(pi)`` of one table (S,) at every MDP.

    The performance-difference series ``regret = sum_t gamma^t E_{D_0, pi}[gap(s_t)]`` with
    ``gap = V* - Q*(., pi(.)) >= 0``, summed for T steps; its rest lies in ``gamma / (1 - gamma)
    [min delta, max delta]`` with ``delta = (gamma P_pi)^(T-1) gap`` the last term (MacQueen's bounds,
    >= 0 since gap is). As the joint chain mixes, delta flattens and the bounds close.
    """
    gap = (optimal.v - optimal.q.gather(-1, table.expand(mdps.batch_size, -1)[..., None])[..., 0]).clamp_min(0.0)
    partial, lo, hi = mdps.shared_policy_sums(table[None], steps, discount=mdps.gamma, reward=lambda p: gap,
                                              with_bounds=True)
    return (partial + lo.clamp_min(0.0))[:, 0], (partial + hi)[:, 0]


def _branch_and_bound(policies, thetas, spec, optimal, criteria, progress, gap_steps, threads) -> dict[str, RegretPick]:
    K, P = len(thetas), len(policies)
    mdps = gathering_mdp(thetas, spec)
    j_star = (mdps.start * optimal.v).sum(-1)  # (K,)
    exact = torch.full((K, P), math.nan, dtype=torch.float64)  # NaN: not solved yet
    lower = torch.zeros(K, P, dtype=torch.float64)  # bounds of every entry, exact where solved
    upper = torch.full((K, P), math.inf, dtype=torch.float64)
    level = torch.zeros(P, dtype=torch.long)  # how far each column's bounds have been refined
    solved = 0

    def scores(criterion: str, table: torch.Tensor) -> torch.Tensor:
        return table.amax(0) if criterion == "minimax" else table.mean(0)

    alive = {c: torch.ones(P, dtype=torch.bool) for c in criteria}
    while True:
        complete = ~torch.isnan(exact).any(0)
        for c in criteria:
            best = float(scores(c, upper).min())  # some candidate scores at most this
            alive[c] &= scores(c, lower) <= best + TIE_TOL + PRUNE_MARGIN
        open_ = torch.stack([alive[c] & ~complete for c in criteria]).any(0)
        _report(progress, P - int(open_.sum()), P)
        if not open_.any():
            break
        refine = open_ & (level < len(gap_steps))
        log.debug("regret picks: %d open (%s alive)", int(open_.sum()), {c: int(alive[c].sum()) for c in criteria})
        if int(refine.sum()) > 2:
            # tighten the bounds of every open candidate by one level (cheap: no linear solve)
            todo = refine.nonzero()[:, 0].tolist()
            # only the entries whose bounds are still apart: most close within a few dozen steps
            rows = [((upper[:, p] - lower[:, p]) > TIGHT).nonzero()[:, 0] for p in todo]

            def bounds(i: int) -> tuple[torch.Tensor, torch.Tensor]:
                p, r = todo[i], rows[i]
                return gap_bounds(mdps.select(r), policies[p], _rows(optimal, r), gap_steps[int(level[p])])

            for i, (lo, hi) in enumerate(parallel_map(bounds, range(len(todo)), threads=threads)):
                p, r = todo[i], rows[i]
                lower[r, p], upper[r, p] = torch.maximum(lower[r, p], lo), torch.minimum(upper[r, p], hi)
                level[p] += 1
            continue
        # few open candidates, or bounds as tight as they get: solve the most promising one exactly
        c = next(c for c in criteria if (alive[c] & ~complete).any())
        members = (alive[c] & ~complete).nonzero()[:, 0]
        p = int(members[scores(c, lower[:, members]).argmin()])
        exact[:, p] = j_star - torch.cat(parallel_map(lambda rows: _column(mdps.select(rows), policies[p], spec),
                                                      torch.arange(K).chunk(max(1, threads or torch.get_num_threads())),
                                                      threads=threads))
        lower[:, p] = upper[:, p] = exact[:, p]
        solved += K

    picks = {}
    for c in criteria:
        members = alive[c].nonzero()[:, 0]  # all complete, and every candidate that can tie the best is here
        index = int(members[pick_min(scores(c, exact[:, members]))])
        picks[c] = RegretPick(index, float(exact[:, index].max()), float(exact[:, index].mean()), solved / (K * P))
    log.info("regret picks %s: %.1f%% of the %d x %d J table solved exactly", {c: p.index for c, p in picks.items()},
             100 * solved / (K * P), K, P)
    return picks


def _rows(br: BestResponse, rows: torch.Tensor) -> BestResponse:
    return BestResponse(br.policy[rows], br.q[rows], br.v[rows], br.iterations)


# ---------------------------------------------------------------------- cache
@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """sha256 of the code of ``rp_torchrl/game/`` (every table depends on it): part of every cache key,
    so an entry computed by other code is never served. The code is each module's syntax tree without
    its docstrings (comments and layout are not in it), so editing documentation keeps the cache; any
    change to what the code computes does not. Computed once per process, so one run uses one key."""
    return code_digest(Path(__file__).parent)


def code_digest(folder: Path) -> str:
    """sha256 of the syntax trees (docstrings removed) of the ``*.py`` files of ``folder`` and of its C
    sources (``*.c``, as text: the compiled loop of :mod:`rp_torchrl.game.native`), 16 hex digits."""
    h = hashlib.sha256()
    for path in sorted(Path(folder).glob("*.py")):
        h.update(path.name.encode())
        h.update(ast.dump(_without_docstrings(ast.parse(path.read_bytes())), include_attributes=False).encode())
    for path in sorted(Path(folder).glob("*.c")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _without_docstrings(tree: ast.Module) -> ast.Module:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(getattr(first, "value", None), ast.Constant) \
                    and isinstance(first.value.value, str):
                node.body = node.body[1:] or [ast.Pass()]
    return tree


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, torch.Tensor):
            t = part.detach().cpu().contiguous()
            h.update(str((t.dtype, tuple(t.shape))).encode())
            h.update(t.numpy().tobytes())
        else:
            h.update(repr(part).encode())
    return h.hexdigest()[:20]


def _tensors(value) -> Iterator[tuple[str, torch.Tensor]]:
    """The tensors of an entry value (a tensor, or a dict / tuple of tensors) in a fixed order."""
    if isinstance(value, torch.Tensor):
        yield "", value
    elif isinstance(value, dict):
        for k in sorted(value):
            yield from ((f"{k}.{n}", t) for n, t in _tensors(value[k]))
    elif isinstance(value, (tuple, list)):
        for i, v in enumerate(value):
            yield from ((f"{i}.{n}", t) for n, t in _tensors(v))
    else:
        raise TypeError(f"cache entries hold tensors or dicts / tuples of tensors; got {type(value).__name__}")


def checksum(value) -> str:
    """sha256 over the names, dtypes, shapes and bytes of an entry's tensors."""
    h = hashlib.sha256()
    for name, t in _tensors(value):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _matches(value, expect) -> bool:
    """``expect``: (shape, dtype) for a tensor, or a dict of those for a dict of tensors."""
    if expect is None:
        return True
    if isinstance(expect, dict):
        return (isinstance(value, dict) and set(value) == set(expect)
                and all(_matches(value[k], e) for k, e in expect.items()))
    shape, dtype = expect
    return isinstance(value, torch.Tensor) and tuple(value.shape) == tuple(shape) and value.dtype == dtype


def _load(path: Path, digest: str, expect) -> tuple[bool, object]:
    """(True, value) for a sound entry; (False, None) after a warning naming the path otherwise."""
    try:
        entry = torch.load(path, weights_only=True, map_location="cpu")  # weights_only: no pickle code runs
    except Exception as err:  # truncated, corrupt, or a pickle that would execute code
        log.warning("cache entry %s is unreadable (%s: %s); recomputing it", path, type(err).__name__, err)
        return False, None
    problem = None
    if not isinstance(entry, dict) or entry.get("format") != CACHE_FORMAT or "value" not in entry:
        problem = "not an entry of this cache's format"
    elif entry.get("key") != digest:
        problem = "stored under another key"
    else:
        try:
            if entry.get("sha256") != checksum(entry["value"]):
                problem = "checksum mismatch"
            elif not _matches(entry["value"], expect):
                problem = "unexpected shapes or dtypes"
        except TypeError as err:
            problem = str(err)
    if problem:
        log.warning("cache entry %s refused (%s); recomputing it", path, problem)
        return False, None
    return True, entry["value"]


@contextmanager
def _locked(lock_path: Path):
    """An exclusive fcntl lock on ``lock_path``, removed when released.

    The holder unlinks the lock file before releasing it; a waiter that then wakes on the unlinked
    file sees that the path no longer names it and retries on a fresh one, so the lock is never
    held twice and no stale lock file is left behind.
    """
    while True:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            if os.fstat(fd).st_ino == os.stat(lock_path).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        yield
    finally:
        try:
            os.unlink(lock_path)
        except FileNotFoundError:
            pass
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def entry_path(name: str, key: tuple, cache_dir: str | Path) -> Path:
    """Where :func:`cached` keeps the entry ``name`` for ``key``."""
    return Path(cache_dir) / f"{name}-{_digest(name, code_version(), *key)}.pt"


def cached(name: str, key: tuple, compute: Callable[[], object], *, cache_dir: str | Path | None = None,
           expect=None):
    """``compute()`` once per (``name``, ``key``, :func:`code_version`), stored under
    ``cache_dir/name-<digest>.pt``; None disables the cache.

    ``compute`` returns a tensor or a dict / tuple of tensors; ``expect`` (optional) is its
    ``(shape, dtype)`` (or a dict of them), checked on every load. An entry that cannot be read,
    is not this cache's format, was stored under another key, fails its checksum or ``expect``
    is reported (``logging.warning``, with its path) and recomputed. One computation per entry
    even when the jobs of a parallel sweep ask at once (a lock file, removed after use).
    """
    if cache_dir is None:
        return compute()
    path = entry_path(name, key, cache_dir)
    digest = path.stem.rsplit("-", 1)[1]
    if path.exists():
        ok, value = _load(path, digest, expect)
        if ok:
            log.debug("cache hit %s", path)
            return value
    path.parent.mkdir(parents=True, exist_ok=True)
    with _locked(path.with_name(path.name + ".lock")):
        if path.exists():  # another job may have written it while this one waited
            ok, value = _load(path, digest, expect)
            if ok:
                return value
        log.info("computing %s (cached in %s)", name, path.parent)
        _building.append(name)
        try:
            value = compute()
        finally:
            _building.pop()
        entry = {"format": CACHE_FORMAT, "name": name, "key": digest, "sha256": checksum(value), "value": value}
        atomic_write(path, lambda f: torch.save(entry, f))
        return value
