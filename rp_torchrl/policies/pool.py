"""AdaptPool: a pool of best responses over a grid of types, nearest-neighbour pick (docs/game.md).

Source: AdaptPool of Ghosh, Tschiatschek, Mahdavi and Singla, *Towards Deployment of Robust AI Agents
for Human-Machine Partnerships* (arXiv:1910.02330), section "Training procedure AdaptPool", Algorithm 2
(training) and Figure 2 (a) (the test phase's nearest-neighbour pick).
"""

from __future__ import annotations

import torch

from ..game.solvers import first_argmin
from ..game.spec import GameSpec, check_theta, grid_points_per_side, theta_grid
from ..game.tables import best_responses
from .base import TypeConditionedPolicy


def nearest_grid_index(theta: torch.Tensor, points: torch.Tensor, tie_tol: float = 1e-12) -> torch.Tensor:
    """``argmin_k |theta - points[k]|_2`` per row; equidistant points (within ``tie_tol``) go to
    the lowest index (docs/game.md: row-major, theta_1 outer, both ascending)."""
    return first_argmin(torch.cdist(theta.to(points.dtype).reshape(-1, 2), points), tie_tol)


class PoolPolicy(TypeConditionedPolicy):
    """``psi(s, theta_t) = pi*_{theta_hat}(s)`` with ``theta_hat`` the pool's nearest point to theta_t.

    ``points`` (K, 2) are the pool's types and ``tables`` (K, S) their best responses. A pool of
    one point is a fixed policy (FixedMM, FixedBest).

    Examples:
        >>> pool = PoolPolicy.from_grid(1.0, GameSpec())  # AdaptPool_1.0: the best responses of Theta_1.0's 9 types
        >>> pool.points.shape, pool.tables.shape
        (torch.Size([9, 2]), torch.Size([9, 625]))
        >>> pool.pick(torch.tensor([[0.9, -0.8], [0.2, 0.4]])).tolist()  # nearest points (1, -1) and (0, 0)
        [6, 4]
        >>> torch.equal(pool.action_table(torch.tensor([[0.9, -0.8]])), pool.tables[6:7])
        True
    """

    def __init__(self, points: torch.Tensor, tables: torch.Tensor, spec: GameSpec | None = None, **keys):
        super().__init__(spec, **keys)
        points = check_theta(torch.as_tensor(points, dtype=torch.float64), "pool points").reshape(-1, 2)
        if tables.shape != (len(points), self.spec.num_states):
            raise ValueError(f"tables must have shape (K, S) = ({len(points)}, {self.spec.num_states}); "
                             f"got {tuple(tables.shape)}")
        self.register_buffer("points", points)
        self.register_buffer("tables", tables.long())

    @classmethod
    def from_grid(cls, eps: float, spec: GameSpec | None = None, cache_dir=None, **keys) -> "PoolPolicy":
        """AdaptPool_eps: best responses on the grid Theta_eps (eps in (0, 2], dividing 2)."""
        spec = spec if spec is not None else GameSpec()
        grid_points_per_side(eps, "eps")  # clear error for an eps the grid cannot use
        points = theta_grid(eps)
        tables = best_responses(points, spec, cache_dir=cache_dir).policy
        return cls(points, tables, spec, **keys)

    @property
    def candidate_tables(self) -> torch.Tensor:
        return self.tables

    def choose(self, inferred):
        return self.pick(inferred.get(self.theta_key))

    def pick(self, theta: torch.Tensor) -> torch.Tensor:
        """Index of the pool policy used for each type (N,).

        In a rollout theta_t changes only between episodes, while the policy is asked at every
        step: the last batch of types and its picks are kept, and the same batch again (equal
        values) is answered from them, the very indices the nearest-point search gives.
        """
        theta = theta.to(self.points.device)
        memo = self.__dict__.get("_pick_memo")
        # the pool itself is part of the key: a new or rewritten points buffer starts afresh
        pool = (self.points, self.points._version)
        same = memo is not None and memo[2][0] is pool[0] and memo[2][1] == pool[1]
        if same and memo[0].shape == theta.shape and memo[0].dtype == theta.dtype and torch.equal(memo[0], theta):
            return memo[1]
        index = nearest_grid_index(theta, self.points)
        # the key is a copy (the caller may reuse its tensor); the picks are not handed out for writing
        self.__dict__["_pick_memo"] = (theta.clone(), index, pool)
        return index

    def action_table(self, theta):
        return self.tables[self.pick(theta)]

    def actions(self, state, theta):
        # one flat gather: row pick * S + state of the (K, S) tables
        return self.tables.reshape(-1).take(self.pick(theta) * self.tables.shape[1] + state)
