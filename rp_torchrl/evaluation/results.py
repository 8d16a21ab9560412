"""What the protocol measures, per (test type, run, episode), and the figures docs/game.md reports."""

from __future__ import annotations

import io
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..files import atomic_write_bytes

DEFAULT_REPORT_EPISODES = (1, 10, 100, 1000)
# What the protocol scores per (test type, run, episode): the paper's Figure 3 (a), (b) and (c).
CURVE_QUANTITIES = ("total_reward", "regret", "inference_error")
# The worst test type of each quantity: the least total reward, the most regret and inference error.
WORST_OVER_TYPES = {"total_reward": "min", "regret": "max", "inference_error": "max"}


def _over_types(values: torch.Tensor | np.ndarray, how: str, dim: int) -> torch.Tensor | np.ndarray:
    """``how`` (min, mean, max) of a tensor or an array along ``dim``, keeping its kind."""
    if isinstance(values, torch.Tensor):
        return getattr(values, {"min": "amin", "max": "amax"}.get(how, how))(dim)
    return getattr(np, how)(values, axis=dim)


def curve_statistics(run_means: Mapping[str, torch.Tensor | np.ndarray],
                     type_dim: int = 0) -> dict[str, torch.Tensor | np.ndarray]:
    """The curve statistics of docs/game.md from run-means per test type (tensors or arrays): for each
    quantity of ``run_means`` (CURVE_QUANTITIES, in that order) ``<quantity>_avg``, the mean over the
    types (along ``type_dim``), and ``<quantity>_worst``, the worst type (WORST_OVER_TYPES).

    The one definition of these numbers: ProtocolResults.curves, the test phase's per-episode log
    and the report's bootstrap (on each resample's run-means, as arrays: numpy's reductions over a
    short last axis are the faster ones there) all call it."""
    statistics = {}
    for quantity in (q for q in CURVE_QUANTITIES if q in run_means):
        values = run_means[quantity]
        statistics[f"{quantity}_avg"] = _over_types(values, "mean", type_dim)
        statistics[f"{quantity}_worst"] = _over_types(values, WORST_OVER_TYPES[quantity], type_dim)
    return statistics


@dataclass
class ProtocolResults:
    """``totals[k, r, e]``: total reward of episode e of run r at type k (exact: its expectation
    given theta_e; NaN at the episodes an exact run did not score, ``eval.score_episodes``);
    ``thetas[k, r, e]``: theta_e, the estimate played in that episode (every episode);
    ``optimal[k]``: G of the best response for type k (the Oracle), for regret.

    A partner whose type changes within a run (``partner=switching``, docs/partners.md) is scored per
    segment: ``optimal[k, r, e]`` is then G of the best response to x's table in that episode, and
    ``truth[k, r, e]`` x's true type then (None: ``types[k]`` throughout).

    Examples:
        >>> types = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)  # K = 2 test types
        >>> totals = torch.tensor([[[8.0, 10.0]], [[6.0, 9.0]]], dtype=torch.float64)  # R = 1 run, E = 2 episodes
        >>> res = ProtocolResults(types=types, totals=totals, thetas=torch.zeros(2, 1, 2, 2, dtype=torch.float64),
        ...                       optimal=torch.tensor([10.0, 9.0], dtype=torch.float64))
        >>> res.regret[:, 0].tolist()  # (K, R, E): optimal - totals
        [[2.0, 0.0], [3.0, 0.0]]
        >>> curves = res.curves()
        >>> curves["regret_avg"].tolist(), curves["regret_worst"].tolist()  # per episode, over the types
        ([2.5, 0.0], [3.0, 0.0])
        >>> round(res.inference_error[0, 0, 0].item(), 4)  # |theta_e - theta_test|, theta_e = (0, 0)
        1.4142
    """

    types: torch.Tensor  # (K, 2)
    totals: torch.Tensor  # (K, R, E)
    thetas: torch.Tensor  # (K, R, E, 2)
    optimal: torch.Tensor  # (K,), or (K, R, E) per segment
    mode: str = "exact"
    wall_time: float = float("nan")
    meta: dict = field(default_factory=dict)
    # Where these types sit in the protocol's whole grid (eval.shard runs a slice of it): index of
    # each row in the grid (K,), the grid's size, and the shard "I/N" (None: the whole grid).
    type_index: torch.Tensor | None = None
    grid_size: int | None = None
    shard: str | None = None
    truth: torch.Tensor | None = None  # (K, R, E, 2) x's true type per episode, where it changes

    def __post_init__(self):
        if self.type_index is None:
            self.type_index = torch.arange(self.totals.shape[0])
        if self.grid_size is None:
            self.grid_size = int(self.totals.shape[0])

    @property
    def episodes(self) -> int:
        return self.totals.shape[-1]

    @property
    def scored_episodes(self) -> list[int]:
        """The 1-based episodes with totals (all of them unless the run scored a subset)."""
        return (torch.isfinite(self.totals).all(1).all(0).nonzero()[:, 0] + 1).tolist()

    def reported_episodes(self, episodes=DEFAULT_REPORT_EPISODES) -> list[int]:
        """The requested episodes that the run scored, and its last scored one (the heat maps')."""
        scored = self.scored_episodes
        return sorted({e for e in episodes if e in scored} | set(scored[-1:]))

    @property
    def regret(self) -> torch.Tensor:
        """``G_{theta_test}(pi*_{theta_test}) - total``, (K, R, E) (per segment: against the best response
        to x's table in each episode)."""
        optimal = self.optimal if self.optimal.ndim == 3 else self.optimal[:, None, None]
        return optimal - self.totals

    @property
    def inference_error(self) -> torch.Tensor:
        """``|theta_e - theta_test|_2``, (K, R, E) (per segment: x's true type in each episode)."""
        truth = self.truth if self.truth is not None else self.types[:, None, None, :]
        return (self.thetas - truth).norm(dim=-1)

    def per_run(self, quantity: str) -> torch.Tensor:
        """(K, R, E) of one of CURVE_QUANTITIES: total_reward, regret or inference_error."""
        if quantity not in CURVE_QUANTITIES:
            raise ValueError(f"quantity must be one of {CURVE_QUANTITIES}; got {quantity!r}")
        return getattr(self, {"total_reward": "totals"}.get(quantity, quantity))  # regret, inference_error: properties

    def curves(self) -> dict[str, np.ndarray]:
        """Per-episode figures (E,): over runs the mean, then over types the average and the worst case
        (:func:`curve_statistics`; NaN at unscored episodes for the total reward and the regret)."""
        run_means = {q: self.per_run(q).mean(1) for q in CURVE_QUANTITIES}
        return {key: value.numpy() for key, value in curve_statistics(run_means).items()}

    def summary(self, episodes=DEFAULT_REPORT_EPISODES) -> dict:
        """The curves at the given episodes that the run scored (else at its last scored one), plus
        sizes and timing."""
        curves = self.curves()
        # the requested episodes the run scored (the report adds the last scored one for its heat maps)
        at = [e for e in episodes if e in self.scored_episodes] or self.scored_episodes[-1:]
        return {
            "mode": self.mode,
            "types": int(self.totals.shape[0]),
            "runs": int(self.totals.shape[1]),
            "episodes": self.episodes,
            "scored_episodes": len(self.scored_episodes),
            "wall_time_s": round(self.wall_time, 2),
            "optimal_avg": float(self.optimal.mean()),
            "optimal_worst": float(self.optimal.min()),
            "at_episode": {str(e): {k: float(v[e - 1]) for k, v in curves.items()} for e in at},
            **self.meta,
        }

    def save(self, folder: str | Path) -> None:
        """results.npz and summary.json, each written atomically (a crash leaves the old file or the new one)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        buffer = io.BytesIO()
        np.savez_compressed(buffer, types=self.types.numpy(), totals=self.totals.numpy().astype(np.float32),
                            thetas=self.thetas.numpy().astype(np.float32), optimal=self.optimal.numpy(),
                            mode=np.array(self.mode), wall_time=np.array(self.wall_time),
                            type_index=self.type_index.numpy().astype(np.int64), grid_size=np.array(self.grid_size),
                            shard=np.array(self.shard or ""),
                            **({} if self.truth is None else {"truth": self.truth.numpy().astype(np.float32)}))
        atomic_write_bytes(folder / "results.npz", buffer.getvalue())
        atomic_write_bytes(folder / "summary.json", json.dumps(self.summary(), indent=2).encode())

    @classmethod
    def load(cls, folder: str | Path) -> ProtocolResults:
        data = np.load(Path(folder) / "results.npz")
        return cls(types=torch.from_numpy(data["types"]), totals=torch.from_numpy(data["totals"]).double(),
                   thetas=torch.from_numpy(data["thetas"]).double(), optimal=torch.from_numpy(data["optimal"]),
                   mode=str(data["mode"]), wall_time=float(data["wall_time"]),
                   type_index=torch.from_numpy(data["type_index"]) if "type_index" in data else None,
                   grid_size=int(data["grid_size"]) if "grid_size" in data else None,
                   shard=(str(data["shard"]) or None) if "shard" in data else None,
                   truth=torch.from_numpy(data["truth"]).double() if "truth" in data else None)


def merge_shards(parts: list[ProtocolResults]) -> tuple[ProtocolResults, list[str]]:
    """One result from the shards of one protocol (``eval.shard``), rows in grid order, and the
    shards that are missing ("I/N"). Rows of shards found twice must agree (the same run twice);
    the merged result of every shard equals the unsharded run's."""
    if not parts:
        raise ValueError("merge_shards needs at least one result")
    sizes = {p.grid_size for p in parts}
    counts = {int(p.shard.split("/")[1]) if p.shard else 1 for p in parts}
    if len(sizes) > 1 or len(counts) > 1:
        raise ValueError(f"the shards do not come from one protocol: grid sizes {sorted(sizes)}, "
                         f"shard counts {sorted(counts)}")
    n_shards = counts.pop()
    index = torch.cat([p.type_index for p in parts])
    order = torch.argsort(index, stable=True)
    index = index[order]
    keep = torch.ones_like(index, dtype=torch.bool)
    keep[1:] = index[1:] != index[:-1]  # a shard found twice: keep one copy of its rows
    rows = order[keep]

    def cat(name: str) -> torch.Tensor:
        return torch.cat([getattr(p, name) for p in parts])[rows]

    present = {p.shard for p in parts}
    missing = [f"{i}/{n_shards}" for i in range(1, n_shards + 1) if f"{i}/{n_shards}" not in present]
    merged = ProtocolResults(types=cat("types"), totals=cat("totals"), thetas=cat("thetas"), optimal=cat("optimal"),
                             mode=parts[0].mode, wall_time=float(sum(p.wall_time for p in parts)),
                             meta=dict(parts[0].meta), type_index=index[keep], grid_size=sizes.pop(),
                             shard=None if not missing else f"{len(present)} of {n_shards} shards",
                             truth=None if parts[0].truth is None else cat("truth"))
    return merged, missing
