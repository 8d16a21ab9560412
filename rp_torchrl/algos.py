"""The training phase of each algorithm (Algorithm 1, line 2: psi <- TRAINING(Theta_train)).

Each function builds agent y's adaptive policy psi for ``train.py``; configs select one with
``algo.train._target_`` and pass the game spec and the run context.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from .game.spec import GameSpec, grid_points_per_side
from .policies.baselines import BestResponsePolicy, fixed_policy
from .policies.base import TypeConditionedPolicy
from .policies.dqn import AdaptDQNPolicy
from .policies.dqn_training import AdaptDQNTrainer
from .policies.pool import PoolPolicy
from .policies.risk import RiskPoolPolicy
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


def adaptpool_posterior(rule: str = "risk", eps: float = 0.25, level: float = 0.99, update: str = "episode",
                        grid_step: float | None = None, grid_points=None, *, spec: GameSpec,
                        ctx: RunContext) -> "RiskPoolPolicy":
    """adaptpool_risk / adaptpool_minimax: the candidates are the best responses of Theta_eps; each
    episode (or step) the one of least posterior-expected regret (``rule="risk"``) or of least
    worst regret over the credible set of mass ``level`` (``"minimax"``). The regret table over
    the posterior's grid (the inference module's: the configs pass ``inference.grid_step`` /
    ``grid_points``) is computed exactly once and cached in ``ctx.cache_dir``."""
    if grid_step is None and grid_points is None:
        raise ValueError(f"adaptpool_{rule} acts on a posterior over a grid: it needs inference=bayes "
                         "(the config reads the grid from inference.grid_step / inference.grid_points)")
    if grid_points is not None:
        grid_points = [[float(v) for v in point] for point in grid_points]  # Hydra hands ListConfigs
        grid_step = None
    start = time.perf_counter()
    policy = RiskPoolPolicy.from_grids(grid_step, grid_points, eps, spec, rule=rule, level=level, update=update,
                                       cache_dir=ctx.cache_dir).to(ctx.device)
    seconds = time.perf_counter() - start
    regret = policy.regret
    log.info("adaptpool_%s: %d candidates (Theta_%s) x %d posterior grid points, regret table in %.1f s "
             "(G-regret of the candidates: best column worst %.3f, mean %.3f)", rule, len(policy.points), eps,
             len(policy.grid), seconds, float(regret.amax(0).min()), float(regret.mean(0).min()))
    ctx.log({"train/regret_table_seconds": seconds}, 0)
    return policy


def adaptdqn(target: str = "qstar", checkpoint: str | None = None, resume: bool = False, *, spec: GameSpec,
             ctx: RunContext, **trainer_args):
    """AdaptDQN (Algorithm 3): one Q-network on the state augmented with theta, trained on
    Theta_0.25 (``target="qstar"``: the paper's regression on Q*; ``"td"``: standard DQN).

    ``checkpoint``: a checkpoint of an earlier run: with ``resume`` training continues from it
    (network, optimiser, step), otherwise its network is evaluated as it is. The trained
    network, optimiser and step are saved as ``checkpoint.pt`` in the run folder.
    """
    if resume and checkpoint is None:
        raise ValueError("algo.train.resume=true needs a checkpoint to resume from: give "
                         "algo.train.checkpoint=<run folder>/checkpoint.pt (nothing to resume otherwise)")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise ValueError(f"algo.train.checkpoint must be an existing checkpoint file; got {checkpoint!r}")
    if checkpoint is not None and not resume:
        log.info("AdaptDQN: evaluating the network of %s (no training)", checkpoint)
        return AdaptDQNPolicy.from_checkpoint(checkpoint, spec, device=ctx.device)
    bar = ctx.progress_bar(100, f"training AdaptDQN ({target})")
    done = [0]

    def progress(frames: int, total: int) -> None:  # the bar in percent of the frame budget
        pct = int(100 * frames / total)
        bar.update(pct - done[0])
        done[0] = pct

    trainer = AdaptDQNTrainer(target=target, spec=spec, device=ctx.device, seed=ctx.seed, cache_dir=ctx.cache_dir,
                              log=ctx.log, progress=progress, **trainer_args)
    if checkpoint is not None:
        trainer.load_checkpoint(checkpoint)
        log.info("AdaptDQN: resuming from %s at step %d", checkpoint, trainer.step)
    log.info("AdaptDQN (%s): %d env steps in %d batches of %d", target, trainer.total_frames, trainer.num_batches,
             trainer.frames_per_batch)
    policy = trainer.train()
    path = trainer.save_checkpoint(ctx.output_dir / "checkpoint.pt")
    log.info("AdaptDQN: checkpoint %s", path)
    return policy
