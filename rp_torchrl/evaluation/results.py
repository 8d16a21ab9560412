"""What the protocol measures, per (test type, run, episode), and the figures SPEC.md reports."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

DEFAULT_REPORT_EPISODES = (1, 10, 100, 1000)


@dataclass
class ProtocolResults:
    """``totals[k, r, e]``: total reward of episode e of run r at type k (exact: its expectation
    given theta_e; NaN at the episodes an exact run did not score, ``eval.score_episodes``);
    ``thetas[k, r, e]``: theta_e, the estimate played in that episode (every episode);
    ``optimal[k]``: G of the best response for type k (the Oracle), for regret."""

    types: torch.Tensor  # (K, 2)
    totals: torch.Tensor  # (K, R, E)
    thetas: torch.Tensor  # (K, R, E, 2)
    optimal: torch.Tensor  # (K,)
    mode: str = "exact"
    wall_time: float = float("nan")
    meta: dict = field(default_factory=dict)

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
        """``G_{theta_test}(pi*_{theta_test}) - total``, (K, R, E)."""
        return self.optimal[:, None, None] - self.totals

    @property
    def inference_error(self) -> torch.Tensor:
        """``|theta_e - theta_test|_2``, (K, R, E)."""
        return (self.thetas - self.types[:, None, None, :]).norm(dim=-1)

    def curves(self) -> dict[str, np.ndarray]:
        """Per-episode figures (E,): over runs the mean, then over types the average and the worst case
        (NaN at unscored episodes for the total reward and the regret)."""
        total, regret, err = (x.mean(1) for x in (self.totals, self.regret, self.inference_error))
        return {
            "total_reward_avg": total.mean(0).numpy(),
            "total_reward_worst": total.amin(0).numpy(),
            "regret_avg": regret.mean(0).numpy(),
            "regret_worst": regret.amax(0).numpy(),
            "inference_error_avg": err.mean(0).numpy(),
            "inference_error_worst": err.amax(0).numpy(),
        }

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
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(folder / "results.npz", types=self.types.numpy(), totals=self.totals.numpy().astype(np.float32),
                            thetas=self.thetas.numpy().astype(np.float32), optimal=self.optimal.numpy(),
                            mode=np.array(self.mode), wall_time=np.array(self.wall_time))
        (folder / "summary.json").write_text(json.dumps(self.summary(), indent=2))

    @classmethod
    def load(cls, folder: str | Path) -> "ProtocolResults":
        data = np.load(Path(folder) / "results.npz")
        return cls(types=torch.from_numpy(data["types"]), totals=torch.from_numpy(data["totals"]).double(),
                   thetas=torch.from_numpy(data["thetas"]).double(), optimal=torch.from_numpy(data["optimal"]),
                   mode=str(data["mode"]), wall_time=float(data["wall_time"]))
