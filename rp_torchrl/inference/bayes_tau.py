"""Robust Bayesian inference over a joint grid of (theta, tau), with optional forgetting (docs/partners.md).

:class:`~rp_torchrl.inference.BayesInference` assumes x is soft-Bellman with the temperature ``env.tau``;
a partner more or less rational than that (docs/partners.md) makes its posterior overconfident about
the wrong types. This module keeps the posterior over the joint grid theta^k x tau_l (K x L points,
uniform prior), from the same observations::

    log p(theta^k, tau_l | data) = sum_t log pi^x_{theta^k, tau_l}(a_t | x_t) + const

and emits the posterior mean of theta (its marginal over tau). Its ``posterior``, what the
posterior-reading policies act on, is the marginal over theta,
``p(theta^k | data) = sum_l p(theta^k, tau_l | data)`` (``posterior="theta"``: ``adaptpool_risk`` works
unchanged, its regrets those of the model's x), or the joint posterior itself (``posterior="joint"``,
entry ``k * L + l``: ``adaptpool_risk`` then weighs each candidate's regret against x at (theta^k, tau_l),
:meth:`~rp_torchrl.policies.PosteriorPoolPolicy.from_grids`).

With ``hazard`` h > 0 the posterior forgets, for partners that change type (``partner=switching``):
after each episode it is mixed toward the prior, ``p <- (1 - h) p + h / (K L)``, the constant-hazard
change-point prior of Bayesian online change-point detection collapsed to one run-length (a partner
that may have been replaced by a fresh draw from the prior with probability h between episodes).

Scale: (theta, tau) and (c theta, c tau) give x the same policy (Q and V scale by c), so the joint
posterior has ridges along theta / tau = const; a pair is identifiable only where its scaled copies
leave the joint grid (docs/partners.md).

The table ``log pi`` (C * A, K * L), column ``k * L + l``, is built once per (spec, grid, taus) and
shared by every instance in the process; an episode's update is one (N, C*A) @ (C*A, K*L) matmul
of its (cell, action) counts, as in :mod:`rp_torchrl.inference.bayes`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import torch
from tensordict import TensorDict

from ..game.solvers import first_argmin
from ..game.spec import NUM_ACTIONS, GameSpec
from .bayes import MAP_TIE_TOL, BayesInference, partner_log_policy

#: rows x joint grid points of one block of the chunked updates: ~32 MB of float64
ROW_BLOCK_ELEMENTS = 1 << 22
#: what ``posterior`` returns: the marginal over theta, or the joint posterior over (theta, tau)
POSTERIOR_OVER = ("theta", "joint")


def tau_grid(taus=None, *, tau_min: float = 0.1, tau_max: float = 10.0, tau_count: int = 9) -> torch.Tensor:
    """The temperatures of the joint grid, (L,) float64: ``taus`` as given (distinct, finite, > 0), or
    ``tau_count`` values log-spaced from ``tau_min`` to ``tau_max`` (both included)."""
    if taus is not None:
        values = [float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) else math.nan for t in taus]
        if not values or not all(math.isfinite(t) and t > 0 for t in values) or len(set(values)) != len(values):
            raise ValueError("inference.taus must be null or a non-empty list of distinct finite numbers > 0; "
                             f"got {taus!r}")
        return torch.tensor(values, dtype=torch.float64)
    for name, value in (("inference.tau_min", tau_min), ("inference.tau_max", tau_max)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a finite number > 0; got {value!r}")
    if isinstance(tau_count, bool) or not isinstance(tau_count, int) or tau_count < 1:
        raise ValueError(f"inference.tau_count must be an integer >= 1; got {tau_count!r}")
    if tau_count > 1 and not tau_min < tau_max:
        raise ValueError(f"inference.tau_min must be below inference.tau_max; got {tau_min!r} and {tau_max!r}")
    if tau_count == 1:
        return torch.tensor([float(tau_min)], dtype=torch.float64)
    return torch.logspace(math.log10(tau_min), math.log10(tau_max), tau_count, dtype=torch.float64)


@functools.lru_cache(maxsize=4)
def _joint_table(spec: GameSpec, grid: tuple[float, ...], taus: tuple[float, ...]) -> torch.Tensor:
    points = torch.tensor(grid, dtype=torch.float64).view(-1, 2)
    per_tau = [partner_log_policy(points, dataclasses.replace(spec, tau=t)) for t in taus]  # L x (K, C, A)
    joint = torch.stack(per_tau, 1)  # (K, L, C, A)
    K, L, C, A = joint.shape
    return joint.permute(2, 3, 0, 1).reshape(C * A, K * L).contiguous()


def joint_log_likelihood_table(grid: torch.Tensor, taus: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``log pi^x_{theta^k, tau_l}(a | c)``, row ``c * A + a``, column ``k * L + l``: (C * A, K * L)."""
    return _joint_table(spec, tuple(grid.reshape(-1).tolist()), tuple(taus.tolist())).clone()


class BayesTauInference(BayesInference):
    """Posterior over the joint grid of (theta, tau) from x's actions; see the module docstring.

    A :class:`~rp_torchrl.inference.BayesInference` whose table has a column per (theta, tau) pair and
    whose log weights are mixed toward the prior between episodes (``hazard``); it takes in steps and
    episodes as its parent does.

    Args:
        spec: the game (its ``tau`` is not used: the grid's temperatures are).
        grid_step / grid_points: the theta grid, as :class:`~rp_torchrl.inference.BayesInference`'s.
        taus: explicit temperatures; else ``tau_count`` log-spaced from ``tau_min`` to ``tau_max``.
        hazard: forgetting rate in [0, 1): the posterior is mixed toward the prior by ``hazard`` after
            every episode (0: the exact posterior of a stationary partner).
        update_every: "episode" or "step" (rollout mode).
        emit: "mean" (posterior mean of theta) or "map" (theta of the highest marginal posterior).
        posterior: "theta" (the marginal over theta, K entries) or "joint" (K * L entries, ``k * L + l``):
            what :meth:`posterior` returns and posterior-reading policies act on.

    State (TensorDict, batch [N]): ``log_weight`` (N, K * L), the unnormalised log posterior of the
    data taken in, and ``counts`` (N, C * A) of the episode in progress not yet taken in.

    Examples:
        >>> from rp_torchrl.game import soft_bellman_policy, theta_grid
        >>> from rp_torchrl.game.sampling import PartnerSampler
        >>> module = BayesTauInference(GameSpec(), grid_step=0.5, taus=[0.3, 1.0, 3.0])
        >>> module.posterior_size, module.joint_size
        (25, 75)
        >>> sampler = PartnerSampler(soft_bellman_policy(theta_grid(0.5), GameSpec()).policy, GameSpec())
        >>> x_cells, x_actions = sampler.sample(torch.tensor([0, 24]), torch.Generator().manual_seed(0))
        >>> module.infer(x_cells[:, None], x_actions[:, None]).shape  # (N, E + 1, 2): the posterior mean of theta
        torch.Size([2, 2, 2])
    """

    state_key = "log_weight"

    def __init__(self, spec: GameSpec | None = None, *, grid_step: float = 0.1, grid_points=None, taus=None,
                 tau_min: float = 0.1, tau_max: float = 10.0, tau_count: int = 9, hazard: float = 0.0,
                 update_every: str = "episode", emit: str = "mean", posterior: str = "theta"):
        if posterior not in POSTERIOR_OVER:
            raise ValueError(f"inference.posterior must be one of {POSTERIOR_OVER}; got {posterior!r}")
        if isinstance(hazard, bool) or not isinstance(hazard, (int, float)) or not 0.0 <= hazard < 1.0:
            raise ValueError(f"inference.hazard must be a number in [0, 1); got {hazard!r}")
        # the temperatures first: the parent builds the table from them (:meth:`_log_likelihood_table`)
        self._tau_values = tuple(tau_grid(taus, tau_min=tau_min, tau_max=tau_max, tau_count=tau_count).tolist())
        super().__init__(spec, grid_step=grid_step, grid_points=grid_points, update_every=update_every, emit=emit)
        self.hazard, self.posterior_over, self.num_taus = float(hazard), posterior, len(self._tau_values)
        self.register_buffer("taus", torch.tensor(self._tau_values, dtype=torch.float64))  # (L,)
        self.joint_size = self.log_likelihood_table.shape[1]
        self.posterior_size = len(self.grid) if posterior == "theta" else self.joint_size

    def _log_likelihood_table(self, grid: torch.Tensor) -> torch.Tensor:
        return joint_log_likelihood_table(grid, torch.tensor(self._tau_values, dtype=torch.float64), self.spec)

    def extra_repr(self) -> str:
        return (f"K={len(self.grid)}, L={self.num_taus}, hazard={self.hazard}, "
                f"update_every={self.update_every!r}, emit={self.emit!r}, posterior={self.posterior_over!r}")

    @property
    def posterior_points(self) -> torch.Tensor:
        """theta of each entry of :meth:`posterior`, (posterior_size, 2): the grid, or (joint) each grid
        point once per tau."""
        return self.grid if self.posterior_over == "theta" else self.grid.repeat_interleave(self.num_taus, 0)

    @property
    def posterior_taus(self) -> torch.Tensor | None:
        """tau of each entry of :meth:`posterior` (joint), (K * L,); None for the marginal over theta."""
        return None if self.posterior_over == "theta" else self.taus.repeat(len(self.grid))

    def _between_episodes(self, log_weight: torch.Tensor) -> torch.Tensor:
        """The mixing toward the uniform prior (identity for hazard 0): the result is a normalised log
        posterior, ``log((1 - h) softmax(w) + h / (K L))``."""
        if self.hazard == 0.0:
            return log_weight
        log_post = torch.log_softmax(log_weight, dim=-1)
        return torch.logaddexp(log_post + math.log1p(-self.hazard),
                               torch.full_like(log_post, math.log(self.hazard / self.joint_size)))

    def run_episodes(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor, *,
                     with_posterior: bool = False) -> tuple[TensorDict, torch.Tensor, torch.Tensor | None]:
        """n whole episodes per row (N, n, T), in episode order: the same sums as n calls of
        ``end_episode``, in blocks of rows (the joint grid is L times the theta grid)."""
        self._check_chunk(state, x_cells, x_actions)
        N, n, _ = x_cells.shape
        log_weight = state["log_weight"]
        table = self.log_likelihood_table.to(log_weight.device)
        CA = table.shape[0]
        flat = x_cells.to(log_weight.device).long() * NUM_ACTIONS + x_actions.to(log_weight.device).long()
        flat = flat + CA * torch.arange(N * n, device=log_weight.device).view(N, n, 1)
        counts = torch.bincount(flat.reshape(-1), minlength=N * n * CA).view(N, n, CA).to(torch.float64)
        thetas = torch.empty(N, n, 2, dtype=torch.float64, device=log_weight.device)
        posteriors = (torch.empty(N, n, self.posterior_size, dtype=torch.float64, device=log_weight.device)
                      if with_posterior else None)
        block = max(1, ROW_BLOCK_ELEMENTS // max(1, n * self.joint_size))
        for lo in range(0, N, block):
            rows = slice(lo, min(N, lo + block))
            running = counts[rows] @ table  # (b, n, K L): each episode's log-likelihood
            current = log_weight[rows]
            for j in range(n):
                current = self._between_episodes(current + running[:, j])
                marginal = self._marginal(current)
                thetas[rows, j] = self._estimate_from(current, marginal)
                if posteriors is not None:
                    posteriors[rows, j] = marginal if self.posterior_over == "theta" else torch.softmax(current, -1)
            log_weight[rows] = current
        state["counts"].zero_()
        return state, thetas, posteriors

    # --- outputs -------------------------------------------------------------
    def _marginal(self, log_weight: torch.Tensor) -> torch.Tensor:
        """``p(theta^k | data)``: the joint posterior summed over tau, (..., K)."""
        joint = torch.softmax(log_weight, dim=-1)
        return joint.view(*joint.shape[:-1], len(self.grid), self.num_taus).sum(-1)

    def _estimate_from(self, log_weight: torch.Tensor, marginal: torch.Tensor) -> torch.Tensor:
        grid = self.grid.to(log_weight.device)
        if self.emit == "mean":
            return marginal @ grid
        return grid[first_argmin(-marginal.log(), MAP_TIE_TOL)]

    def joint_posterior(self, state: TensorDict) -> torch.Tensor:
        """``p(theta^k, tau_l | data)``, (N, K, L)."""
        return torch.softmax(state["log_weight"], dim=-1).view(-1, len(self.grid), self.num_taus)

    def tau_posterior(self, state: TensorDict) -> torch.Tensor:
        """``p(tau_l | data)``: the joint posterior summed over theta, (N, L)."""
        return self.joint_posterior(state).sum(1)

    def posterior(self, state: TensorDict) -> torch.Tensor:
        """What posterior-reading policies act on: the marginal posterior over the theta grid, (N, K), or
        the joint posterior (``posterior="joint"``), (N, K * L)."""
        if self.posterior_over == "theta":
            return self._marginal(state["log_weight"])
        return torch.softmax(state["log_weight"], dim=-1)

    def estimate(self, state: TensorDict) -> torch.Tensor:
        return self._estimate_from(state["log_weight"], self._marginal(state["log_weight"]))

    def estimate_and_posterior(self, state: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        log_weight = state["log_weight"]
        marginal = self._marginal(log_weight)
        posterior = marginal if self.posterior_over == "theta" else torch.softmax(log_weight, dim=-1)
        return self._estimate_from(log_weight, marginal), posterior
