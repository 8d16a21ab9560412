"""Offline evaluation of inference modules on sampled episodes of x (x ignores y, docs/game.md).

* :func:`simulate_inference`: the paper's inference protocol without the joint environment:
  sample x's episodes for the true types and feed the same episodes to several modules.
* :func:`inference_error`: ``|theta_e - theta_test|_2``, the figure docs/game.md reports.
* :func:`partner_policy_distance`: how differently x would behave under an estimate, a
  distance that stays meaningful where theta itself is not identifiable.
"""

from __future__ import annotations

from typing import Callable

import torch

from ..game.kernels import single_agent_kernel
from ..game.sampling import PartnerSampler
from ..game.soft_bellman import expected_feature_counts, soft_bellman_policy
from ..game.spec import GameSpec, check_theta
from .base import TypeInference
from .run import inference_pass, sampled_episodes


def inference_error(estimates: torch.Tensor, theta_true: torch.Tensor) -> torch.Tensor:
    """``|theta_e - theta_test|_2`` for estimates (N, ..., 2) of true types (N, 2) -> (N, ...)."""
    theta_true = theta_true.to(estimates)
    return (estimates - theta_true.reshape(theta_true.shape[0], *([1] * (estimates.ndim - 2)), 2)).norm(dim=-1)


def partner_occupancy(policy: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """x's normalised discounted occupancy of a ``spec.horizon``-step episode, (N, C).

    ``d(c) = sum_{t=1}^{H} gamma^(t-1) P(x_t = c) / sum_{t=1}^{H} gamma^(t-1)``: the expected
    feature counts of the one-hot features phi(c) = e_c, normalised.
    """
    C = spec.num_cells
    one_hot = torch.eye(C, dtype=torch.float64, device=policy.device)
    counts = expected_feature_counts(policy, single_agent_kernel(spec, device=policy.device), one_hot,
                                     spec.start_x, spec.gamma, spec.horizon)
    return counts / counts.sum(-1, keepdim=True)


def partner_policy_distance(theta: torch.Tensor, theta_true: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """Occupancy-weighted total variation between x's policies for ``theta`` and ``theta_true``, (N,).

    ``D = sum_c d_true(c) * 1/2 sum_a |pi_theta(a | c) - pi_true(a | c)|`` with ``d_true`` the
    true x's discounted occupancy (:func:`partner_occupancy`): the probability, per visited
    step, that the two policies would act differently (in [0, 1]). Two types whose policies
    agree where x goes are at distance ~0 even when far apart in Theta.
    """
    pi = soft_bellman_policy(check_theta(theta).reshape(-1, 2), spec).policy
    pi_true = soft_bellman_policy(check_theta(theta_true).reshape(-1, 2), spec).policy
    total_variation = 0.5 * (pi - pi_true).abs().sum(-1)  # (N, C)
    return (partner_occupancy(pi_true, spec) * total_variation).sum(-1)


@torch.no_grad()
def simulate_inference(modules: dict[str, TypeInference], theta_true: torch.Tensor, episodes: int,
                       spec: GameSpec, *, generator: torch.Generator | None = None,
                       rows_per_chunk: int = 20_000,
                       progress: Callable[[int], None] | None = None) -> dict[str, torch.Tensor]:
    """Run each module on the same sampled episodes of x; estimates before every episode and after the last.

    ``theta_true`` (N, 2): one partner per row (repeat a type for several runs). For every
    episode e = 1..E, x's episode is drawn from its soft-Bellman policy; each module sees it
    through :func:`~rp_torchrl.inference.run.inference_pass`, the loop the exact evaluator runs.
    Episodes are sampled several at a time (up to ``rows_per_chunk`` episodes of all rows
    together), because the cost of one sampling step is mostly fixed overhead for small N.
    ``progress(e)`` is called after each episode e.

    Returns ``{name: (N, E + 1, 2)}``; index e - 1 is theta_e, the estimate used in episode e.
    """
    theta_true = check_theta(theta_true, "theta_true").reshape(-1, 2).to(torch.float64)
    N, device = theta_true.shape[0], theta_true.device
    # alias tables once per partner; each draw samples rows by partner index
    sampler = PartnerSampler(soft_bellman_policy(theta_true, spec).policy, spec)
    draw = sampled_episodes(sampler, torch.arange(N, device=device), generator)
    per_draw = max(1, min(episodes, rows_per_chunk // max(N, 1)))
    on_episode = None if progress is None else (lambda e, inferred: e and progress(e))  # episode e is done
    out = inference_pass(modules, rows=N, episodes=episodes, draw=draw, per_draw=per_draw, true_theta=theta_true,
                         device=device, on_episode=on_episode)
    if progress is not None:
        progress(episodes)
    return out
