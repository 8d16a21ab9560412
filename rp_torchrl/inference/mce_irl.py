"""Sequential MCE-IRL, the paper's inference module (docs/game.md, "Inference of theta").

One estimate per batch element. theta_1 = ``init`` (default (0, 0)); after episode e, with x's
observed cells x_1..x_H of that episode (H = ``spec.horizon``)::

    mu_hat_e     = sum_{t=1}^{H} gamma^(t-1) phi(x_t)
    mu(theta)    = E_{pi^x_theta}[sum_{t=1}^{H} gamma^(t-1) phi(x_t)]   (from x's start cell)
    theta_{e+1}  = clip(theta_e + eta * (mu_hat_e - mu(theta_e)), -1, 1)

mu(theta) is exact (the expected feature counts of the soft-Bellman policy, by
:func:`~rp_torchrl.game.soft_bellman.solve_soft_bellman_banded` and
:func:`~rp_torchrl.game.soft_bellman.expected_feature_counts_banded`, which equal the dense
reference :func:`~rp_torchrl.game.solve_soft_bellman` / :func:`~rp_torchrl.game.expected_feature_counts`
to round-off), so the update has no sampling noise beyond the observed episode itself. The
estimate stays fixed inside an episode (``update_every = "episode"``). Whole chunks of episodes
(:meth:`MCEIRLInference.run_episodes`) get their mu_hat in one pass; only the theta updates,
which depend on each other, run episode by episode.

Source: the inference module of Ghosh, Tschiatschek, Mahdavi and Singla, *Towards Deployment of Robust
AI Agents for Human-Machine Partnerships* (arXiv:1910.02330), section "Inference Procedure" and the
experimental setup, after Ziebart's maximum causal entropy IRL (Ziebart, 2010).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from ..game.kernels import cell_features, partner_reward, single_agent_kernel
from ..game.soft_bellman import expected_feature_counts_banded, kernel_bandwidth, solve_soft_bellman_banded
from ..game.spec import GameSpec, check_theta
from .base import TypeInference, check_trajectories


def discounted_feature_counts(x_cells: torch.Tensor, features: torch.Tensor, gamma: float) -> torch.Tensor:
    """``mu_hat = sum_{t=1}^{T} gamma^(t-1) phi(x_t)`` of each row of cells (..., T) -> (..., F).

    ``x_cells[..., 0]`` is x_1 (weight 1). ``features`` is phi, (C, F). Computed as the discounted
    occupancy ``d(c) = sum_t gamma^(t-1) [x_t = c]`` (one scatter of the discounts) times phi,
    which reads each cell index once instead of gathering a feature vector per step.
    """
    T, C = x_cells.shape[-1], features.shape[0]
    discounts = gamma ** torch.arange(T, dtype=torch.float64, device=x_cells.device)
    cells = x_cells.reshape(-1, T).long()
    occupancy = torch.zeros(cells.shape[0], C, dtype=torch.float64, device=x_cells.device)
    occupancy.scatter_add_(1, cells, discounts.expand_as(cells))  # (rows, C)
    mu_hat = occupancy @ features.to(device=x_cells.device, dtype=torch.float64)
    return mu_hat.reshape(*x_cells.shape[:-1], features.shape[1])


class MCEIRLInference(TypeInference):
    """Sequential MCE-IRL with step size ``eta`` from ``init``; see the module docstring.

    State (TensorDict, batch [N]): ``theta`` (N, 2) the current estimate theta_e, and
    ``mu_hat`` (N, 2) the discounted feature counts of the episode in progress.

    Examples:
        >>> from rp_torchrl.game import soft_bellman_policy
        >>> from rp_torchrl.game.sampling import PartnerSampler
        >>> spec = GameSpec(horizon=20)  # mu(theta) is over whole 20-step episodes
        >>> true_theta = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
        >>> sampler = PartnerSampler(soft_bellman_policy(true_theta, spec).policy, spec)
        >>> cells, actions = sampler.sample(torch.arange(2).repeat_interleave(5), torch.Generator().manual_seed(0))
        >>> module = MCEIRLInference(spec, eta=0.2)
        >>> estimates = module.infer(cells.reshape(2, 5, 20), actions.reshape(2, 5, 20))  # 5 episodes per partner
        >>> estimates.shape  # theta_1 = init, then the estimate after each episode
        torch.Size([2, 6, 2])
        >>> estimates[:, 0].tolist()
        [[0.0, 0.0], [0.0, 0.0]]
        >>> estimates[:, -1].round(decimals=1).tolist()  # each partner's valued fruit found
        [[1.0, -0.1], [-0.1, 1.0]]
    """

    update_every = "episode"

    def __init__(self, spec: GameSpec | None = None, eta: float = 0.001, init=(0.0, 0.0)):
        super().__init__(spec)
        if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not math.isfinite(eta) or eta <= 0:
            raise ValueError(f"inference.eta must be a finite number > 0 (the MCE-IRL step size); got {eta!r}")
        self.eta = float(eta)
        init = check_theta(torch.as_tensor(init, dtype=torch.float64), "inference.init")
        if init.shape != (2,):
            raise ValueError(f"inference.init must be one type (theta_1, theta_2); got shape {tuple(init.shape)}")
        self.register_buffer("init_theta", init)
        self.register_buffer("features", cell_features(self.spec))  # phi, (C, 2)
        self.register_buffer("kernel", single_agent_kernel(self.spec))  # P, (A, C, C)
        self.bandwidth = kernel_bandwidth(self.kernel)  # a move changes the cell index by at most one grid row

    def extra_repr(self) -> str:
        return f"eta={self.eta}, init={tuple(self.init_theta.tolist())}"

    # --- state ---------------------------------------------------------------
    def init_state(self, batch_size: int, device=None) -> TensorDict:
        theta = self.init_theta.to(device).expand(batch_size, 2).clone()
        # soft_v: x's soft value function for the current estimate (to first order), kept to
        # warm-start the next solve (the estimate moves little between episodes); NaN = not solved yet.
        soft_v = torch.full((batch_size, self.spec.num_cells), float("nan"), dtype=torch.float64, device=device)
        return TensorDict(theta=theta, mu_hat=torch.zeros_like(theta), soft_v=soft_v, batch_size=[batch_size],
                          device=device)

    def start_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        state["mu_hat"][mask] = 0.0
        return state

    def observe(self, state: TensorDict, t: torch.Tensor, x_cell: torch.Tensor, x_action: torch.Tensor,
                mask: torch.Tensor | None = None) -> TensorDict:
        """``mu_hat += gamma^t phi(x_cell)`` (t is 0-based, so this is gamma^(t-1) of docs/game.md's t)."""
        check_trajectories(x_cell, x_action, self.spec.num_cells)
        mu_hat = state["mu_hat"]
        weight = self.spec.gamma ** t.to(device=mu_hat.device, dtype=torch.float64)
        increment = weight[:, None] * self.features.to(mu_hat.device)[x_cell]
        if mask is not None:
            increment = increment * mask.reshape(-1, 1).to(increment)
        mu_hat += increment
        return state

    def observe_episode(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor) -> TensorDict:
        """One whole episode per row (N, T) at once: ``mu_hat += sum_t gamma^(t-1) phi(x_t)``."""
        check_trajectories(x_cells, x_actions, self.spec.num_cells)
        if x_cells.ndim != 2 or x_cells.shape[0] != state.batch_size[0]:
            raise ValueError(f"x_cells must have shape (N, T) with N = {state.batch_size[0]}; "
                             f"got {tuple(x_cells.shape)}")
        self._check_horizon(x_cells)
        state["mu_hat"] += discounted_feature_counts(x_cells, self.features, self.spec.gamma).to(state["mu_hat"])
        return state

    def _check_horizon(self, x_cells: torch.Tensor) -> None:
        if x_cells.shape[-1] != self.spec.horizon:
            # mu(theta) is the expectation over a spec.horizon-step episode: a shorter observed
            # episode would bias every update toward smaller counts.
            raise ValueError(f"MCE-IRL needs whole episodes of env.horizon = {self.spec.horizon} steps; "
                             f"got T = {x_cells.shape[-1]}")

    def _check_chunk(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor) -> None:
        super()._check_chunk(state, x_cells, x_actions)
        self._check_horizon(x_cells)

    def expected_counts(self, theta: torch.Tensor,
                        soft_v: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``mu(theta)``: exact expected discounted feature counts of x's soft-Bellman policy, (N, 2),
        and that policy's soft values (N, C). ``soft_v`` warm-starts the solve."""
        mu, soft_v, _ = self._solve(theta, soft_v)
        return mu, soft_v

    def _solve(self, theta: torch.Tensor, soft_v: torch.Tensor | None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(mu(theta) (N, 2), soft V (N, C), dV/dtheta (N, C, 2))`` of x's soft-Bellman policy for theta."""
        kernel, spec = self.kernel.to(theta.device), self.spec
        # soft_bellman_policy(theta, spec) with the kernel built once: rebuilding it (Python
        # loops) costs more than the whole solve for a small batch, and this runs every episode.
        sol = solve_soft_bellman_banded(partner_reward(theta, spec), kernel, spec.gamma, spec.tau, v0=soft_v,
                                        bandwidth=self.bandwidth)
        mu, dv_dtheta = expected_feature_counts_banded(sol.policy, kernel, self.features.to(theta.device),
                                                       start=spec.start_x, gamma=spec.gamma, horizon=spec.horizon,
                                                       bandwidth=self.bandwidth)
        return mu, sol.v, dv_dtheta

    def _update(self, theta: torch.Tensor, mu_hat: torch.Tensor, soft_v: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """One MCE-IRL step ``clip(theta + eta (mu_hat - mu(theta)), -1, 1)`` (N, 2), and the warm start
        of the next solve (N, C): the soft values at the new theta to first order,
        ``V(theta') ~ V(theta) + dV/dtheta (theta' - theta)``, so Newton starts a step closer."""
        warm = None if torch.isnan(soft_v).any() else soft_v
        mu, soft_v, dv_dtheta = self._solve(theta, warm)
        new_theta = (theta + self.eta * (mu_hat - mu)).clamp(-1.0, 1.0)
        return new_theta, soft_v + (dv_dtheta @ (new_theta - theta)[:, :, None])[:, :, 0]

    def end_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        """``theta <- clip(theta + eta * (mu_hat - mu(theta)), -1, 1)`` for the masked rows."""
        rows = mask.reshape(-1).nonzero()[:, 0]
        if len(rows):
            state["theta"][rows], state["soft_v"][rows] = self._update(state["theta"][rows], state["mu_hat"][rows],
                                                                       state["soft_v"][rows])
            state["mu_hat"][rows] = 0.0
        return state

    def run_episodes(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor, *,
                     with_posterior: bool = False) -> tuple[TensorDict, torch.Tensor, None]:
        """n whole episodes per row (N, n, T): mu_hat of all of them at once, then the n updates in order."""
        self._check_chunk(state, x_cells, x_actions)
        mu_hat = discounted_feature_counts(x_cells, self.features, self.spec.gamma)  # (N, n, 2)
        theta, soft_v = state["theta"], state["soft_v"]
        out = torch.empty(*mu_hat.shape, dtype=torch.float64, device=theta.device)
        for j in range(mu_hat.shape[1]):
            theta, soft_v = self._update(theta, mu_hat[:, j].to(theta), soft_v)
            out[:, j] = theta
        state["theta"], state["soft_v"] = theta, soft_v
        state["mu_hat"].zero_()
        return state, out, None

    def estimate(self, state: TensorDict) -> torch.Tensor:
        return state["theta"].clone()
