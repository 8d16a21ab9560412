"""Reference inference pass: the episode-by-episode updates as first written, kept for tests and the bench.

Straightforward code with the dense reference solvers, one episode at a time:

* MCE-IRL: ``mu_hat_e = sum_t gamma^(t-1) phi(x_t)`` by gathering phi at every step; ``mu(theta_e)``
  by :func:`~rp_torchrl.game.solve_soft_bellman` (dense LU Newton, warm-started, one stopping rule
  for the whole batch) and :func:`~rp_torchrl.game.expected_feature_counts` (binary powering of
  ``K = gamma P_pi``, then a dense solve); ``theta_{e+1} = clip(theta_e + eta (mu_hat_e - mu(theta_e)), -1, 1)``.
* Bayes: ``log_lik += counts_e @ table`` after each episode, then ``softmax`` and the posterior mean
  (or the MAP grid point).

:func:`reference_pass` runs them on given episodes; the fast :func:`~rp_torchrl.inference.run.inference_pass`
must give the same estimates on the same episodes (to round-off).
"""

from __future__ import annotations

from typing import Callable

import torch

from ..game.kernels import partner_reward
from ..game.soft_bellman import expected_feature_counts, solve_soft_bellman
from ..game.solvers import first_argmin
from ..game.spec import NUM_ACTIONS
from .bayes import MAP_TIE_TOL, BayesInference
from .mce_irl import MCEIRLInference


def reference_mce_step(module: MCEIRLInference, theta: torch.Tensor, soft_v: torch.Tensor | None, x_cells: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """One MCE-IRL update after one episode per row (x_cells (N, T)): ``(theta_{e+1}, soft V)``, (N, 2), (N, C)."""
    spec = module.spec
    discounts = spec.gamma ** torch.arange(x_cells.shape[-1], dtype=torch.float64, device=x_cells.device)
    mu_hat = torch.einsum("ntf,t->nf", module.features[x_cells.long()], discounts)
    sol = solve_soft_bellman(partner_reward(theta, spec), module.kernel, spec.gamma, spec.tau, v0=soft_v)
    mu = expected_feature_counts(sol.policy, module.kernel, module.features, spec.start_x, spec.gamma, spec.horizon)
    return (theta + module.eta * (mu_hat - mu)).clamp(-1.0, 1.0), sol.v


def reference_bayes_step(module: BayesInference, log_lik: torch.Tensor, x_cells: torch.Tensor, x_actions: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One Bayesian update after one episode per row (N, T): ``(log_lik, estimate (N, 2), posterior (N, K))``."""
    pair = x_cells.long() * NUM_ACTIONS + x_actions.long()
    counts = torch.zeros(log_lik.shape[0], module.log_likelihood_table.shape[0], dtype=torch.float64,
                         device=log_lik.device)
    counts.scatter_add_(1, pair, torch.ones(pair.shape, dtype=torch.float64, device=log_lik.device))
    log_lik = log_lik + counts @ module.log_likelihood_table
    posterior = torch.softmax(log_lik, dim=-1)
    if module.emit == "mean":
        return log_lik, posterior @ module.grid, posterior
    return log_lik, module.grid[first_argmin(-log_lik, MAP_TIE_TOL)], posterior


@torch.no_grad()
def reference_pass(modules: dict[str, MCEIRLInference | BayesInference], x_cells: torch.Tensor, x_actions: torch.Tensor,
                   *, on_episode: Callable[[int], None] | None = None) -> dict[str, torch.Tensor]:
    """Every module on the same episodes (N, E, T), one episode at a time (each module in turn, as the
    loop was first written): ``{name: (N, E + 1, 2)}``. ``on_episode(e)`` after episode e (1-based)."""
    N, E, _ = x_cells.shape
    state, out = {}, {}
    for name, m in modules.items():
        if type(m) not in (MCEIRLInference, BayesInference):  # exactly: a subclass may keep another state
            raise TypeError(f"reference_pass knows MCEIRLInference and BayesInference; got {type(m).__name__}")
        if isinstance(m, MCEIRLInference):
            state[name] = (m.init_theta.expand(N, 2).clone(), None)  # (theta, soft V: none before the first solve)
            out[name] = [state[name][0]]
        else:
            state[name] = torch.zeros(N, m.posterior_size, dtype=torch.float64, device=x_cells.device)  # log-likelihood
            out[name] = [m.estimate(m.init_state(N, x_cells.device))]
    for e in range(E):
        for name, m in modules.items():
            if isinstance(m, MCEIRLInference):
                state[name] = reference_mce_step(m, *state[name], x_cells[:, e])
                out[name].append(state[name][0])
            else:
                state[name], theta, _ = reference_bayes_step(m, state[name], x_cells[:, e], x_actions[:, e])
                out[name].append(theta)
        if on_episode is not None:
            on_episode(e + 1)
    return {name: torch.stack(v, 1) for name, v in out.items()}
