"""Sequential MCE-IRL, the paper's inference module (SPEC.md, "Inference of theta").

One estimate per batch element. theta_1 = ``init`` (default (0, 0)); after episode e, with x's
observed cells x_1..x_H of that episode (H = ``spec.horizon``)::

    mu_hat_e     = sum_{t=1}^{H} gamma^(t-1) phi(x_t)
    mu(theta)    = E_{pi^x_theta}[sum_{t=1}^{H} gamma^(t-1) phi(x_t)]   (from x's start cell)
    theta_{e+1}  = clip(theta_e + eta * (mu_hat_e - mu(theta_e)), -1, 1)

mu(theta) is exact (:func:`~rp_torchrl.game.expected_feature_counts` of the soft-Bellman
policy), so the update has no sampling noise beyond the observed episode itself. The estimate
stays fixed inside an episode (``update_every = "episode"``).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from ..game.kernels import cell_features, partner_reward, single_agent_kernel
from ..game.soft_bellman import expected_feature_counts, solve_soft_bellman
from ..game.spec import GameSpec, check_theta
from .base import TypeInference, check_trajectories


def discounted_feature_counts(x_cells: torch.Tensor, features: torch.Tensor, gamma: float) -> torch.Tensor:
    """``mu_hat = sum_{t=1}^{T} gamma^(t-1) phi(x_t)`` of each row of cells (..., T) -> (..., F).

    ``x_cells[..., 0]`` is x_1 (weight 1). ``features`` is phi, (C, F).
    """
    T = x_cells.shape[-1]
    discounts = gamma ** torch.arange(T, dtype=torch.float64, device=x_cells.device)
    return torch.einsum("...tf,t->...f", features.to(device=x_cells.device, dtype=torch.float64)[x_cells], discounts)


class MCEIRLInference(TypeInference):
    """Sequential MCE-IRL with step size ``eta`` from ``init``; see the module docstring.

    State (TensorDict, batch [N]): ``theta`` (N, 2) the current estimate theta_e, and
    ``mu_hat`` (N, 2) the discounted feature counts of the episode in progress.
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

    def extra_repr(self) -> str:
        return f"eta={self.eta}, init={tuple(self.init_theta.tolist())}"

    # --- state ---------------------------------------------------------------
    def init_state(self, batch_size: int, device=None) -> TensorDict:
        theta = self.init_theta.to(device).expand(batch_size, 2).clone()
        # soft_v: x's soft value function for the current estimate, kept to warm-start the next
        # solve (the estimate moves little between episodes); NaN = not solved yet.
        soft_v = torch.full((batch_size, self.spec.num_cells), float("nan"), dtype=torch.float64, device=device)
        return TensorDict(theta=theta, mu_hat=torch.zeros_like(theta), soft_v=soft_v, batch_size=[batch_size], device=device)

    def start_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        state["mu_hat"][mask] = 0.0
        return state

    def observe(self, state: TensorDict, t: torch.Tensor, x_cell: torch.Tensor, x_action: torch.Tensor,
                mask: torch.Tensor | None = None) -> TensorDict:
        """``mu_hat += gamma^t phi(x_cell)`` (t is 0-based, so this is gamma^(t-1) of SPEC's t)."""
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
            raise ValueError(f"x_cells must have shape (N, T) with N = {state.batch_size[0]}; got {tuple(x_cells.shape)}")
        if x_cells.shape[1] != self.spec.horizon:
            # mu(theta) is the expectation over a spec.horizon-step episode: a shorter observed
            # episode would bias every update toward smaller counts.
            raise ValueError(f"MCE-IRL needs whole episodes of game.horizon = {self.spec.horizon} steps; got T = {x_cells.shape[1]}")
        state["mu_hat"] += discounted_feature_counts(x_cells, self.features, self.spec.gamma).to(state["mu_hat"])
        return state

    def expected_counts(self, theta: torch.Tensor, soft_v: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``mu(theta)``: exact expected discounted feature counts of x's soft-Bellman policy, (N, 2),
        and that policy's soft values (N, C). ``soft_v`` warm-starts the solve."""
        kernel = self.kernel.to(theta.device)
        # soft_bellman_policy(theta, spec) with the kernel built once: rebuilding it (Python
        # loops) costs more than the whole solve for a small batch, and this runs every episode.
        sol = solve_soft_bellman(partner_reward(theta, self.spec), kernel, self.spec.gamma, self.spec.tau, v0=soft_v)
        mu = expected_feature_counts(sol.policy, kernel, self.features.to(theta.device),
                                     self.spec.start_x, self.spec.gamma, self.spec.horizon)
        return mu, sol.v

    def end_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        """``theta <- clip(theta + eta * (mu_hat - mu(theta)), -1, 1)`` for the masked rows."""
        rows = mask.reshape(-1).nonzero()[:, 0]
        if len(rows):
            theta, mu_hat, soft_v = state["theta"][rows], state["mu_hat"][rows], state["soft_v"][rows]
            warm = None if torch.isnan(soft_v).any() else soft_v
            mu, state["soft_v"][rows] = self.expected_counts(theta, warm)
            step = self.eta * (mu_hat - mu)
            state["theta"][rows] = (theta + step).clamp(-1.0, 1.0)
            state["mu_hat"][rows] = 0.0
        return state

    def estimate(self, state: TensorDict) -> torch.Tensor:
        return state["theta"].clone()
