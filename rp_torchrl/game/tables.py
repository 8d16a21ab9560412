"""Tables over grids of types: best responses, and the J or G of many policies at many types.

These are the expensive, reusable computations of the protocol (FixedMM / FixedBest need the
441 x 441 table of J, the pool and the risk-aware policies a table of G), so
:func:`cached` keeps them on disk, keyed by everything they depend on.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
from pathlib import Path
from typing import Callable

import torch

from .mdp import gathering_mdp
from .solvers import TIE_TOL, BestResponse, best_response, discounted_return, episode_return, first_argmin
from .spec import GameSpec, check_theta

log = logging.getLogger(__name__)

MEASURES = ("J", "G")


def best_responses(thetas: torch.Tensor, spec: GameSpec, chunk: int = 512) -> BestResponse:
    """pi*, Q*, V* for every type in ``thetas`` (K, 2), solved in chunks of ``chunk`` types."""
    thetas = check_theta(thetas).to(torch.float64).reshape(-1, 2)
    parts = [best_response(gathering_mdp(thetas[lo : lo + chunk], spec)) for lo in range(0, len(thetas), chunk)]
    return BestResponse(torch.cat([p.policy for p in parts]), torch.cat([p.q for p in parts]),
                        torch.cat([p.v for p in parts]), max(p.iterations for p in parts))


def value_table(policies: torch.Tensor, thetas: torch.Tensor, spec: GameSpec, measure: str = "J",
                rows_per_batch: int = 512, progress: Callable[[int, int], None] | None = None) -> torch.Tensor:
    """``table[k, p]``: J or G (``measure``) at type ``thetas[k]`` of the deterministic policy ``policies[p]``.

    Each type's MDP is built once and shared (a view) by all P policies evaluated at it.
    """
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}; got {measure!r}")
    thetas = check_theta(thetas).to(torch.float64).reshape(-1, 2)
    K, P = len(thetas), len(policies)
    mdps = gathering_mdp(thetas, spec)
    table = torch.empty(K, P, dtype=torch.float64, device=thetas.device)
    types_per_batch = max(1, rows_per_batch // P)
    for lo in range(0, K, types_per_batch):
        idx = torch.arange(lo, min(K, lo + types_per_batch), device=thetas.device)
        # rows (type, policy) in type-major order
        mdp = mdps.select(idx.repeat_interleave(P))
        pol = policies.repeat(len(idx), 1)
        values = discounted_return(mdp, pol) if measure == "J" else episode_return(mdp, pol, spec.horizon)
        table[idx] = values.reshape(len(idx), P)
        if progress is not None:
            progress(int(idx[-1]) + 1, K)
    return table


def cached_value_table(policies: torch.Tensor, thetas: torch.Tensor, spec: GameSpec, measure: str = "G",
                       cache_dir=None) -> torch.Tensor:
    """:func:`value_table` through the disk cache: the pool-vs-types tables of G are shared by the
    exact evaluator and the posterior-aware policies of every run of a sweep."""
    thetas = check_theta(thetas).to(torch.float64).reshape(-1, 2).cpu()
    policies = policies.long().cpu()
    return cached(f"{measure}_table", (spec.to_dict(), thetas, policies),
                  lambda: value_table(policies, thetas, spec, measure), cache_dir)


def regret_table(values: torch.Tensor, optimal: torch.Tensor) -> torch.Tensor:
    """``regret[k, p] = optimal[k] - values[k, p]`` (>= 0 up to round-off when ``optimal`` is the best response's)."""
    return optimal[:, None] - values


def pick_min(scores: torch.Tensor, tie_tol: float = TIE_TOL) -> int:
    """Index of the smallest score of a vector; scores within ``tie_tol`` of it tie and the lowest index wins."""
    return int(first_argmin(scores.reshape(-1), tie_tol))


# ---------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    return Path(os.environ.get("RP_TORCHRL_CACHE", Path.home() / ".cache" / "rp_torchrl"))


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


def cached(name: str, key: tuple, compute: Callable[[], object], cache_dir: str | Path | None = None):
    """``compute()`` once per ``key``, stored under ``cache_dir/name-<digest>.pt``; None disables the cache.

    The file is written to a temporary name and renamed, so parallel jobs of a sweep never
    read a half-written table, and a lock file makes them compute it once.
    """
    if cache_dir is None:
        return compute()
    path = Path(cache_dir) / f"{name}-{_digest(name, *key)}.pt"
    if path.exists():
        log.debug("cache hit %s", path)
        return torch.load(path, weights_only=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    # One computation per entry even when the jobs of a parallel sweep ask at once: the first
    # takes the lock and computes, the others wait and then read its file.
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if path.exists():
                return torch.load(path, weights_only=False)
            log.info("computing %s (cached in %s)", name, path.parent)
            value = compute()
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            torch.save(value, tmp)
            os.replace(tmp, path)
            return value
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
