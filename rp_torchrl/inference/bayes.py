"""Exact Bayesian inference of theta over a grid (not in the paper: same observations, used better).

Uniform prior over grid points theta^1..theta^K (Theta_0.1 by default). After observing x's
(cell, action) pairs (x_t, a_t), the log posterior is, up to a constant::

    log p(theta^k | data) = sum_t log pi^x_{theta^k}(a_t | x_t)

with pi^x the soft-Bellman policy (docs/game.md). Only the actions carry information about theta:
the moves ``x_{t+1} ~ P[a_t, x_t, .]`` do not depend on it. The table
``log pi^x_{theta^k}(a | c) = (Q(c, a) - V(c)) / tau`` is computed once, exactly in log space
(no log of an underflowed probability), laid out as (C * A, K) so that the update of a whole
episode is one matmul of its (cell, action) counts.

``update_every="episode"``: the estimate changes only in ``end_episode`` (counts of the episode,
then one (N, C*A) @ (C*A, K) matmul); ``"step"``: it changes after every ``observe``. A chunk
of n whole episodes (:meth:`BayesInference.run_episodes`) is one (N n, C*A) @ (C*A, K) GEMM of
the per-episode counts, summed up in episode order (a cumulative sum: the log-likelihood after
every episode), then one batched softmax and posterior mean.
``emit="mean"``: the posterior mean; ``"map"``: the grid point of highest posterior (ties, within
``MAP_TIE_TOL`` in log space: lowest grid index).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from ..game.soft_bellman import soft_bellman_policy
from ..game.solvers import first_argmin
from ..game.spec import NUM_ACTIONS, GameSpec, check_theta, theta_grid, theta_tensor
from .base import UPDATE_MODES, TypeInference, check_trajectories

EMIT_MODES = ("mean", "map")
# Log-likelihoods are sums of up to ~10^5 terms of size ~1: summing them in another order (step
# by step or by counts) moves them by ~1e-11. A wider tolerance makes MAP ties independent of it.
MAP_TIE_TOL = 1e-9


def check_grid_points(points, name: str = "inference.grid_points") -> torch.Tensor:
    """Validate explicit grid points: shape (K, 2), K >= 1, finite, every point inside Theta."""
    points = theta_tensor(points, name)
    if points.ndim != 2 or points.shape[0] < 1 or points.shape[1] != 2:
        raise ValueError(f"{name} must have shape (K, 2) with K >= 1 (one type per row); "
                         f"got shape {tuple(points.shape)}")
    return check_theta(points, name)


def partner_log_policy(grid: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``log pi^x_theta(a | c) = (Q(c, a) - V(c)) / tau`` for every grid point, shape (K, C, A)."""
    sol = soft_bellman_policy(grid, spec)
    return (sol.q - sol.v[..., None]) / spec.tau


def take_in_step(state: TensorDict, key: str, table: torch.Tensor, pair: torch.Tensor, mask: torch.Tensor | None,
                 *, now: bool) -> None:
    """One observed step per row, in place: ``state[key] += table[pair]`` (the log-likelihood of each grid
    point) ``now``, else counted in ``state["counts"]`` for the episode's end; rows outside ``mask`` take
    nothing. ``pair`` (N,): the rows ``c * A + a`` of ``table`` (C * A, grid points)."""
    log_weight = state[key]
    pair = pair.to(log_weight.device)
    weight = torch.ones(pair.shape[0], dtype=torch.float64, device=log_weight.device)
    if mask is not None:
        weight = weight * mask.reshape(-1).to(weight)
    if now:
        log_weight += weight[:, None] * table.to(log_weight.device)[pair]
    else:
        state["counts"].scatter_add_(1, pair[:, None], weight[:, None])


class BayesInference(TypeInference):
    """Posterior over a grid of types from x's observed actions; see the module docstring.

    Args:
        spec: the game.
        grid_step: spacing of the default grid Theta_step (0.1: Theta_0.1, 441 points).
        grid_points: explicit grid points (K, 2) inside Theta; overrides ``grid_step``.
        update_every: "episode" or "step".
        emit: "mean" (posterior mean) or "map" (highest-posterior grid point).

    State (TensorDict, batch [N]): ``log_likelihood`` (N, K), the summed log-likelihood of the
    data taken into account so far, and ``counts`` (N, C*A), the (cell, action) counts of the
    episode in progress not yet taken into account (always zero with "step" updates).

    Examples:
        >>> from rp_torchrl.game import soft_bellman_policy
        >>> from rp_torchrl.game.sampling import PartnerSampler
        >>> spec = GameSpec(horizon=20)
        >>> true_theta = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
        >>> sampler = PartnerSampler(soft_bellman_policy(true_theta, spec).policy, spec)
        >>> cells, actions = sampler.sample(torch.arange(2).repeat_interleave(5), torch.Generator().manual_seed(0))
        >>> x_cells, x_actions = cells.reshape(2, 5, 20), actions.reshape(2, 5, 20)  # 5 episodes per partner
        >>> module = BayesInference(spec, grid_step=1.0)
        >>> module.posterior_size
        9
        >>> estimates = module.infer(x_cells, x_actions)  # before each episode and after the last
        >>> estimates.shape
        torch.Size([2, 6, 2])
        >>> estimates[:, -1].round(decimals=1).tolist()  # the fruit x goes for is clear; the other, less so
        [[1.0, -0.5], [-0.5, 1.0]]
        >>> BayesInference(spec, grid_step=1.0, emit="map").infer(x_cells, x_actions)[0, -1].tolist()
        [1.0, -1.0]
    """

    #: the state's key of the summed log-likelihood of each grid point (a subclass that forgets keeps a
    #: log posterior weight instead)
    state_key = "log_likelihood"

    def __init__(self, spec: GameSpec | None = None, *, grid_step: float = 0.1, grid_points=None,
                 update_every: str = "episode", emit: str = "mean"):
        super().__init__(spec)
        if update_every not in UPDATE_MODES:
            raise ValueError(f"inference.update_every must be one of {UPDATE_MODES}; got {update_every!r}")
        if emit not in EMIT_MODES:
            raise ValueError(f"inference.emit must be one of {EMIT_MODES}; got {emit!r}")
        self.update_every, self.emit = update_every, emit
        if grid_points is None:
            grid = theta_grid(grid_step, name="inference.grid_step")
        else:
            grid = check_grid_points(grid_points)
        self.register_buffer("grid", grid)  # (K, 2)
        # row c * A + a: log-likelihood of "x took a in cell c" under every point of the posterior's grid
        self.register_buffer("log_likelihood_table", self._log_likelihood_table(grid))  # (C * A, points)
        self.posterior_size = grid.shape[0]

    def _log_likelihood_table(self, grid: torch.Tensor) -> torch.Tensor:
        """``log pi^x_theta(a | c)``, row ``c * A + a``, one column per grid point: (C * A, K)."""
        log_pi = partner_log_policy(grid, self.spec)  # (K, C, A)
        return log_pi.permute(1, 2, 0).reshape(-1, grid.shape[0]).contiguous()

    def extra_repr(self) -> str:
        return f"K={self.posterior_size}, update_every={self.update_every!r}, emit={self.emit!r}"

    # --- state ---------------------------------------------------------------
    def init_state(self, batch_size: int, device=None) -> TensorDict:
        CA, points = self.log_likelihood_table.shape
        return TensorDict({self.state_key: torch.zeros(batch_size, points, dtype=torch.float64, device=device),
                           "counts": torch.zeros(batch_size, CA, dtype=torch.float64, device=device)},
                          batch_size=[batch_size], device=device)

    def start_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        state["counts"][mask] = 0.0
        return state

    def _pair_index(self, x_cells: torch.Tensor, x_actions: torch.Tensor) -> torch.Tensor:
        """Row ``c * A + a`` of the log-likelihood table for each observed (cell, action)."""
        return x_cells.to(torch.long, copy=True).mul_(NUM_ACTIONS).add_(x_actions)  # a copy: never the caller's cells

    def observe(self, state: TensorDict, t: torch.Tensor, x_cell: torch.Tensor, x_action: torch.Tensor,
                mask: torch.Tensor | None = None) -> TensorDict:
        """Take in one step: ``log_likelihood += log pi(a_t | x_t)`` now ("step") or at episode end."""
        check_trajectories(x_cell, x_action, self.spec.num_cells)
        take_in_step(state, self.state_key, self.log_likelihood_table, self._pair_index(x_cell, x_action),
                     mask, now=self.update_every == "step")
        return state

    def observe_episode(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor) -> TensorDict:
        """A whole episode per row (N, T): count its (cell, action) pairs; "step" mode applies them now."""
        check_trajectories(x_cells, x_actions, self.spec.num_cells)
        if x_cells.ndim != 2 or x_cells.shape[0] != state.batch_size[0]:
            raise ValueError(f"x_cells must have shape (N, T) with N = {state.batch_size[0]}; "
                             f"got {tuple(x_cells.shape)}")
        counts = state["counts"]
        pair = self._pair_index(x_cells, x_actions).to(counts.device)
        counts.scatter_add_(1, pair, torch.ones(pair.shape, dtype=counts.dtype, device=counts.device))
        if self.update_every == "step":
            self._apply_counts(state, torch.ones(state.batch_size[0], dtype=torch.bool, device=counts.device))
        return state

    def _apply_counts(self, state: TensorDict, mask: torch.Tensor, *, episode_ends: bool = False) -> None:
        """``log_likelihood += counts @ log_likelihood_table`` for the masked rows; counts back to 0. At an
        episode's end the rows then take the between-episodes step (:meth:`_between_episodes`)."""
        rows = mask.reshape(-1).nonzero()[:, 0]
        if len(rows):
            counts = state["counts"][rows]
            log_weight = state[self.state_key][rows] + counts @ self.log_likelihood_table.to(counts.device)
            state[self.state_key][rows] = self._between_episodes(log_weight) if episode_ends else log_weight
            state["counts"][rows] = 0.0

    def _between_episodes(self, log_weight: torch.Tensor) -> torch.Tensor:
        """What happens to the log weights between two episodes: nothing, for a stationary partner."""
        return log_weight

    def end_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        self._apply_counts(state, mask, episode_ends=True)
        return state

    def run_episodes(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor, *,
                     with_posterior: bool = False) -> tuple[TensorDict, torch.Tensor, torch.Tensor | None]:
        """n whole episodes per row (N, n, T): ``log_lik_j = log_lik_0 + sum_{i<=j} counts_i @ table``.

        The same sums as n calls of ``end_episode`` (the increments are added in episode order),
        for either ``update_every``: at an episode's end both modes have taken in all its steps.
        """
        self._check_chunk(state, x_cells, x_actions)
        N, n, T = x_cells.shape
        log_lik = state[self.state_key]
        table = self.log_likelihood_table.to(log_lik.device)
        # counts of every (row, episode, cell, action): one bincount of flat indices, several times
        # faster than a scatter_add of float ones (int32 indices where they fit)
        CA = table.shape[0]
        index_dtype = torch.int32 if N * n * CA < 2**31 else torch.long
        offsets = torch.arange(N * n, dtype=index_dtype, device=log_lik.device).mul_(CA).view(N, n, 1)
        flat = x_cells.to(device=log_lik.device, dtype=index_dtype, copy=True).mul_(NUM_ACTIONS)
        flat.add_(x_actions.to(log_lik.device)).add_(offsets)  # row (n, j), column c * A + a
        counts = torch.bincount(flat.reshape(-1), minlength=N * n * CA).view(N, n, CA).to(torch.float64)
        running = counts @ table  # (N, n, K): each episode's log-likelihood, one GEMM ...
        running[:, 0] += log_lik
        for j in range(1, n):  # ... summed up in episode order: the log-likelihood after each episode
            running[:, j] += running[:, j - 1]
        state[self.state_key] = running[:, -1].clone()
        state["counts"].zero_()
        posterior = torch.softmax(running, dim=-1) if (with_posterior or self.emit == "mean") else None
        grid = self.grid.to(log_lik.device)
        if self.emit == "mean":
            theta = posterior @ grid
        else:
            theta = grid[first_argmin(-running.reshape(N * n, -1), MAP_TIE_TOL)].reshape(N, n, 2)
        return state, theta, posterior if with_posterior else None

    # --- outputs -------------------------------------------------------------
    def posterior(self, state: TensorDict) -> torch.Tensor:
        """Normalised posterior weights over the grid, (N, K): ``softmax(log_likelihood)`` (uniform prior)."""
        return torch.softmax(state[self.state_key], dim=-1)

    def estimate(self, state: TensorDict) -> torch.Tensor:
        return self._estimate(state, self.posterior(state) if self.emit == "mean" else None)

    def estimate_and_posterior(self, state: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        posterior = self.posterior(state)
        return self._estimate(state, posterior), posterior

    def _estimate(self, state: TensorDict, posterior: torch.Tensor | None) -> torch.Tensor:
        grid = self.grid.to(state[self.state_key].device)
        if self.emit == "mean":
            return posterior @ grid
        return grid[first_argmin(-state[self.state_key], MAP_TIE_TOL)]  # ties: the lowest grid index
