"""The training phase of each algorithm (Algorithm 1, line 2: psi <- TRAINING(Theta_train)).

Each function builds agent y's adaptive policy psi for ``train.py``; configs select one with
``algo.train._target_`` and pass the game spec and the run context.
"""

from __future__ import annotations

import logging

from .game.spec import GameSpec, grid_points_per_side
from .policies.baselines import BestResponsePolicy, fixed_policy
from .policies.base import TypeConditionedPolicy
from .policies.pool import PoolPolicy
from .run import RunContext

log = logging.getLogger("rp_torchrl")


def adaptpool(eps: float, *, spec: GameSpec, ctx: RunContext) -> PoolPolicy:
    """AdaptPool_eps (Algorithm 2): best responses for every type of the eps-cover Theta_eps."""
    grid_points_per_side(eps, "algo.eps")
    policy = PoolPolicy.from_grid(eps, spec, cache_dir=ctx.cache_dir).to(ctx.device)
    log.info("AdaptPool_%s: %d best responses", eps, len(policy.points))
    return policy


def best_response(*, spec: GameSpec, ctx: RunContext) -> BestResponsePolicy:
    """The exact best response to the theta it is given: Oracle (with the true theta) or Rand
    (with a theta drawn uniformly per run). Nothing to train: solved on demand."""
    return BestResponsePolicy(spec)


def fixed(criterion: str, candidate_step: float = 0.1, type_step: float = 0.1, *, spec: GameSpec,
          ctx: RunContext) -> PoolPolicy:
    """FixedMM (criterion "minimax") or FixedBest ("mean"): one best response chosen by its J-regret."""
    policy = fixed_policy(criterion, spec, candidate_step, type_step, cache_dir=ctx.cache_dir).to(ctx.device)
    choice = policy.choice
    log.info("Fixed (%s): pi* of theta=%s, worst J-regret %.4f, mean J-regret %.4f", criterion,
             choice.theta.tolist(), choice.worst_regret, choice.mean_regret)
    ctx.log({"train/fixed_worst_regret": choice.worst_regret, "train/fixed_mean_regret": choice.mean_regret}, 0)
    return policy


def check_policy(policy) -> TypeConditionedPolicy:
    if not isinstance(policy, TypeConditionedPolicy):
        raise TypeError(f"algo.train must build a TypeConditionedPolicy; got {type(policy).__name__}")
    return policy
