"""Best responses and the two values everything is measured with (docs/game.md), for any TabularMDP.

* ``best_response``: the optimal stationary deterministic policy pi* and Q* by policy
  iteration with exact evaluation (a linear solve), ties broken toward the lowest action.
* ``discounted_return``: ``J(pi) = E[sum_{t>=1} gamma^(t-1) R(s_t)]`` from the start, exact.
* ``episode_return``: ``G(pi) = E[sum_{t=1}^{H} R(s_t)]``, the expected total reward of an episode.
* ``episode_optimum``: the largest G of any policy, stationary or not (finite-horizon backward induction).

Policies are deterministic tables (B, S) of action ids or stochastic tables (B, S, A).

Source: the utility J of Eq. (1) and the best response of Eq. (2) of Ghosh, Tschiatschek, Mahdavi and
Singla, *Towards Deployment of Robust AI Agents for Human-Machine Partnerships* (arXiv:1910.02330); G is
the episode total its experiments report.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch

from .mdp import TabularMDP

TIE_TOL = 1e-9  # docs/game.md: actions within 1e-9 of the best count as tied


class BestResponse(NamedTuple):
    """What :func:`best_response` returns: pi* (``policy``, lowest action among ties), Q*, V* and the
    number of policy-iteration steps.

    Examples:
        >>> from rp_torchrl.game import GameSpec, gathering_mdp
        >>> spec = GameSpec(horizon=20)
        >>> theta = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
        >>> br = best_response(gathering_mdp(theta, spec))
        >>> br.policy.shape, br.policy.dtype, br.q.shape, br.v.shape
        (torch.Size([2, 625]), torch.int64, torch.Size([2, 625, 5]), torch.Size([2, 625]))
        >>> torch.allclose(br.v, br.q.amax(-1)), br.iterations <= 5
        (True, True)
        >>> br.policy[:, spec.start_state].tolist()  # y from its corner: up to fruit 1, left to fruit 2
        [0, 1]
    """

    policy: torch.Tensor  # (B, S) int64
    q: torch.Tensor  # (B, S, A) Q*
    v: torch.Tensor  # (B, S) V*
    iterations: int


def check_actions(table: torch.Tensor, num_actions: int) -> None:
    """Refuse an action table (integer, any shape) with an entry outside ``0..num_actions-1``."""
    if table.numel():
        low, high = table.aminmax()
        if low < 0 or high >= num_actions:
            raise ValueError(f"policy actions must be in 0..{num_actions - 1}; got values in "
                             f"{low.item()}..{high.item()}")


def policy_probs(policy: torch.Tensor, num_actions: int, dtype=torch.float64) -> torch.Tensor:
    """A policy as probabilities (B, S, A): one-hot for an action table, checked otherwise."""
    if not torch.is_floating_point(policy):
        check_actions(policy, num_actions)
        return torch.nn.functional.one_hot(policy.long(), num_actions).to(dtype)
    if policy.shape[-1] != num_actions:
        raise ValueError(f"a stochastic policy must have shape (..., S, {num_actions}); got {tuple(policy.shape)}")
    if (policy < 0).any() or not torch.allclose(policy.sum(-1),
                                                torch.ones((), dtype=policy.dtype, device=policy.device), atol=1e-9):
        raise ValueError("a stochastic policy must have non-negative rows that sum to 1")
    return policy.to(dtype)


def first_argmin(scores: torch.Tensor, tie_tol: float = TIE_TOL) -> torch.Tensor:
    """Along the last dimension, the lowest index among the scores within ``tie_tol`` of the
    minimum: the one tie rule of docs/game.md (actions, pool points, candidates, grid points)."""
    near_best = scores <= scores.amin(-1, keepdim=True) + tie_tol
    return near_best.to(torch.uint8).argmax(-1)  # argmax returns the first maximal index


def greedy_policy(q: torch.Tensor, tie_tol: float = TIE_TOL) -> torch.Tensor:
    """Lowest action among those whose value lies within ``tie_tol`` of the state's maximum."""
    return first_argmin(-q, tie_tol)  # negation is exact: the same ties as q >= max - tol


def evaluate_policy(mdp: TabularMDP, policy: torch.Tensor) -> torch.Tensor:
    """``V^pi = (I - gamma P_pi)^{-1} R``, exact (a linear solve), shape (B, S)."""
    pi = policy_probs(policy, mdp.num_actions)
    return mdp.solve(pi, mdp.reward.to(pi.dtype))


def discounted_return(mdp: TabularMDP, policy: torch.Tensor) -> torch.Tensor:
    """``J(pi) = sum_s D_0(s) V^pi(s)``: the expected infinite-horizon discounted return, (B,)."""
    return (mdp.start * evaluate_policy(mdp, policy)).sum(-1)


def episode_return(mdp: TabularMDP, policy: torch.Tensor, horizon: int) -> torch.Tensor:
    """``G(pi) = sum_{t=1}^{H} E[R(s_t)]``: expected undiscounted total of an H-step episode, (B,).

    Exact forward propagation of the state distribution ``d_{t+1} = d_t P_pi`` from ``D_0``.
    """
    return mdp.episode_totals(policy_probs(policy, mdp.num_actions), horizon)


def episode_optimum(mdp: TabularMDP, horizon: int) -> torch.Tensor:
    """``max over every policy of G = sum_{t=1}^{H} E[R(s_t)]``, (B,): backward induction without discount,
    ``V_1 = R``, ``V_{k+1} = R + max_a sum_s' T(s'|s, a) V_k(s')``, then ``D_0 . V_H``.

    The maximum over all policies, history-dependent or not, of a finite-horizon MDP is attained by a
    Markov (time-dependent) one (Puterman, *Markov Decision Processes*, 1994, Thm 4.4.2), so no stationary
    table, the best response included, has a larger G: ``episode_optimum >= episode_return(pi)``.

    Examples:
        >>> from rp_torchrl.game import GameSpec, gathering_mdp
        >>> spec = GameSpec(horizon=20)
        >>> mdp = gathering_mdp(torch.tensor([[1.0, -1.0]], dtype=torch.float64), spec)
        >>> bool(episode_optimum(mdp, spec.horizon) >= episode_return(mdp, best_response(mdp).policy, spec.horizon))
        True
    """
    undiscounted = dataclasses.replace(mdp, gamma=1.0)
    v = undiscounted.reward.to(torch.float64)
    for _ in range(horizon - 1):
        v = undiscounted.backup(v).amax(-1)
    return (undiscounted.start * v).sum(-1)


def best_response(mdp: TabularMDP, max_iter: int = 100, tie_tol: float = TIE_TOL,
                  warm_start_sweeps: int = 50) -> BestResponse:
    """pi* and Q* of every MDP in the batch by policy iteration with exact evaluation.

    Policy iteration ends in a finite number of steps at an exactly optimal policy; a state
    switches action only if that gains more than ``tie_tol``, so round-off between tied actions
    cannot make it cycle. The returned table is ``greedy_policy(Q*)`` (lowest index among
    ties), as docs/game.md pins; its value equals V* because it differs from the policy-iteration
    fixed point only between tied actions.
    """
    B, S, A = mdp.batch_size, mdp.num_states, mdp.num_actions
    device = mdp.reward.device
    # A few cheap value-iteration sweeps give a start from which policy iteration (whose steps
    # are linear solves) needs one or two steps; the result does not depend on the start.
    v = mdp.reward.to(torch.float64) / (1.0 - mdp.gamma)
    for _ in range(warm_start_sweeps):
        v = mdp.backup(v).amax(-1)
    policy = greedy_policy(mdp.backup(v), tie_tol)
    v = torch.empty(B, S, dtype=torch.float64, device=device)
    active = torch.ones(B, dtype=torch.bool, device=device)
    for it in range(1, max_iter + 1):
        idx = active.nonzero()[:, 0]
        sub = mdp if len(idx) == B else mdp.select(idx)
        v_sub = sub.solve(policy_probs(policy[idx], A), sub.reward.to(torch.float64))
        q_sub = sub.backup(v_sub)
        current = q_sub.gather(-1, policy[idx, :, None])[..., 0]
        improve = q_sub.amax(-1) > current + tie_tol
        new_policy = torch.where(improve, q_sub.argmax(-1), policy[idx])
        v[idx] = v_sub
        policy[idx] = new_policy
        active[idx] = improve.any(-1)
        if not active.any():
            break
    else:
        raise RuntimeError(f"policy iteration did not converge in {max_iter} iterations")
    q = mdp.backup(v)
    return BestResponse(greedy_policy(q, tie_tol), q, v, it)


def bellman_optimality_residual(mdp: TabularMDP, q: torch.Tensor) -> torch.Tensor:
    """``max_{s,a} |Q(s, a) - (R(s) + gamma E[max_a' Q(s', a')])|`` per MDP."""
    return (q - mdp.backup(q.amax(-1))).abs().flatten(1).amax(-1)
