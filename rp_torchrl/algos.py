"""The training phase of each algorithm (Algorithm 1, line 2: psi <- TRAINING(Theta_train)).

Each function builds agent y's adaptive policy psi for ``train.py``; configs select one with
``algo.train._target_`` and pass the game spec and the run context.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from typing import NamedTuple

from hydra.utils import get_method, instantiate
from omegaconf import DictConfig, OmegaConf

from .evaluation.protocol import EvalConfig, check_compatible
from .game.partners import PartnerModel
from .game.spec import GameSpec, grid_points_per_side
from .game.tables import CRITERIA
from .policies.baselines import BestResponsePolicy, fixed_policy
from .policies.base import TypeConditionedPolicy
from .policies.dqn import AdaptDQNPolicy
from .policies.pool import PoolPolicy
from .policies.risk import POLICY_UPDATES, RULES, PosteriorPoolPolicy, check_level
from .inference.base import TypeInference
from .inference.bayes_tau import POSTERIOR_OVER, tau_grid
from .run import CHECKPOINT_FILE, RunContext, check_config, check_partner
from .training import AdaptDQNTrainer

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
    policy = fixed_policy(criterion, spec, candidate_step=candidate_step, type_step=type_step,
                          cache_dir=ctx.cache_dir).to(ctx.device)
    choice = policy.choice
    log.info("Fixed (%s): pi* of theta=%s, worst J-regret %.4f, mean J-regret %.4f", criterion,
             choice.theta.tolist(), choice.worst_regret, choice.mean_regret)
    ctx.log({"train/fixed_worst_regret": choice.worst_regret, "train/fixed_mean_regret": choice.mean_regret}, 0)
    return policy


def _check_adaptpool(eps: float, **_) -> None:
    grid_points_per_side(eps, "algo.eps")


def _check_fixed(criterion: str, candidate_step: float = 0.1, type_step: float = 0.1, **_) -> None:
    if criterion not in CRITERIA:
        raise ValueError(f"algo.train.criterion must be one of {CRITERIA}; got {criterion!r}")
    grid_points_per_side(candidate_step, "algo.train.candidate_step")
    grid_points_per_side(type_step, "algo.train.type_step")


def _check_adaptpool_posterior(rule: str = "risk", eps: float = 0.25, level: float = 0.99,
                               update_every: str = "episode", grid_step: float | None = None, grid_points=None,
                               posterior: str = "theta", taus=None, tau_min: float = 0.1, tau_max: float = 10.0,
                               tau_count: int = 9, **_) -> None:
    if rule not in RULES:
        raise ValueError(f"algo.rule must be one of {RULES}; got {rule!r}")
    if update_every not in POLICY_UPDATES:
        raise ValueError(f"algo.update_every must be one of {POLICY_UPDATES}; got {update_every!r}")
    grid_points_per_side(eps, "algo.eps")
    check_level(level)
    if grid_step is None and grid_points is None:
        raise ValueError(f"adaptpool_{rule} acts on a posterior over a grid: it needs inference=bayes or bayes_tau "
                         "(the config reads the grid from inference.grid_step / inference.grid_points)")
    if posterior not in POSTERIOR_OVER:
        raise ValueError(f"inference.posterior must be one of {POSTERIOR_OVER}; got {posterior!r}")
    if posterior == "joint":
        tau_grid(taus, tau_min=tau_min, tau_max=tau_max, tau_count=tau_count)


def _check_adaptdqn(target: str = "qstar", checkpoint: str | None = None, resume: bool = False,
                    checkpoint_every: int | None = None, *, spec: GameSpec, **trainer_args) -> None:
    if resume and checkpoint is None:
        raise ValueError("algo.train.resume=true needs a checkpoint to resume from: give "
                         "algo.train.checkpoint=<run folder>/checkpoint.pt (to continue a killed run in its own "
                         "folder, use resume=true hydra.run.dir=<its folder>)")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise ValueError(f"algo.train.checkpoint must be an existing checkpoint file; got {checkpoint!r}")
    # the trainer checks every other field as it is built (a network and an optimiser: no work yet)
    AdaptDQNTrainer(target=target, checkpoint_every=checkpoint_every, spec=spec, use_cache=False, **trainer_args)


# The training functions' own fields, checked from the config before any work (train.py, check_algo).
_CHECKS = {"adaptpool": _check_adaptpool, "fixed": _check_fixed, "adaptpool_posterior": _check_adaptpool_posterior,
           "adaptdqn": _check_adaptdqn}


def check_algo(train: DictConfig, spec: GameSpec) -> None:
    """Check ``algo.train``'s fields (ranges, names, files) without training: a bad one raises a ValueError
    that names its command-line key."""
    function = get_method(train._target_)
    check = _CHECKS.get(function.__name__)
    if check is None:
        return
    args = {k: v for k, v in OmegaConf.to_container(train, resolve=True).items() if k != "_target_"}
    if function.__name__ == "adaptdqn":
        args["spec"] = spec
    check(**args)


class RunParts(NamedTuple):
    """What a run is made of besides the policy it trains: the game, the inference module, the protocol
    and the partner model.

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> from rp_torchrl.cli import CONF
        >>> with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        ...     cfg = compose(config_name="config", overrides=["algo=adaptpool_1", "env.horizon=20",
        ...                                                    "eval.type_step=1", "logger=none", "cache_dir=null"])
        >>> parts = build_run(cfg)  # every field checked, nothing trained
        >>> [type(part).__name__ for part in parts]
        ['GameSpec', 'MCEIRLInference', 'EvalConfig', 'SoftBellmanPartner']
        >>> parts.spec.horizon, parts.protocol.type_step, parts.protocol.mode
        (20, 1, 'exact')
    """

    spec: GameSpec
    inference: TypeInference
    protocol: EvalConfig
    partner: PartnerModel


def build_run(cfg: DictConfig) -> RunParts:
    """Build every part of a run from its config and check every field, the algo's included, before any
    work: a bad field raises a ValueError (or TypeError) whose message names its command-line key."""
    check_config(cfg)
    spec = instantiate(cfg.env)
    # (_partial_: Hydra would turn the spec into a config if passed through instantiate itself)
    inference = instantiate(cfg.inference, _partial_=True)(spec=spec)
    protocol = instantiate(cfg.eval)
    check_compatible(protocol.mode, inference)
    partner = instantiate(cfg.partner)  # what x really is (docs/partners.md)
    check_partner(partner, spec, protocol)
    check_algo(cfg.algo.train, spec)
    return RunParts(spec, inference, protocol, partner)


def check_policy(policy) -> TypeConditionedPolicy:
    if not isinstance(policy, TypeConditionedPolicy):
        raise TypeError(f"algo.train must build a TypeConditionedPolicy; got {type(policy).__name__}")
    return policy


def adaptpool_posterior(rule: str = "risk", *, eps: float = 0.25, level: float = 0.99, update_every: str = "episode",
                        grid_step: float | None = None, grid_points=None, posterior: str = "theta", taus=None,
                        tau_min: float = 0.1, tau_max: float = 10.0, tau_count: int = 9, spec: GameSpec,
                        ctx: RunContext) -> PosteriorPoolPolicy:
    """adaptpool_risk / adaptpool_minimax: the candidates are the best responses of Theta_eps; each
    episode (or step) the one of least posterior-expected regret (``rule="risk"``) or of least
    worst regret over the credible set of mass ``level`` (``"minimax"``). The regret table over
    the posterior's grid (the inference module's: the configs pass ``inference.grid_step`` /
    ``grid_points``) is computed exactly once and cached in ``ctx.cache_dir``. With
    ``inference=bayes_tau inference.posterior=joint`` its rows are the pairs (theta, tau) of the
    inference's grids (``inference.taus`` or ``tau_min`` / ``tau_max`` / ``tau_count``), each
    candidate's regret measured against x at that temperature."""
    if grid_step is None and grid_points is None:
        raise ValueError(f"adaptpool_{rule} acts on a posterior over a grid: it needs inference=bayes "
                         "(the config reads the grid from inference.grid_step / inference.grid_points)")
    if grid_points is not None:
        grid_points = [[float(v) for v in point] for point in grid_points]  # Hydra hands ListConfigs
        grid_step = None
    start = time.perf_counter()
    joint_taus = None if posterior == "theta" else tau_grid(taus, tau_min=tau_min, tau_max=tau_max, tau_count=tau_count)
    policy = PosteriorPoolPolicy.from_grids(grid_step=grid_step, grid_points=grid_points, eps=eps, spec=spec, rule=rule,
                                            level=level, update_every=update_every, taus=joint_taus,
                                            cache_dir=ctx.cache_dir).to(ctx.device)
    seconds = time.perf_counter() - start
    regret = policy.regret
    log.info("adaptpool_%s: %d candidates (Theta_%s) x %d posterior grid points, regret table in %.1f s "
             "(G-regret of the candidates: best column worst %.3f, mean %.3f)", rule, len(policy.points), eps,
             len(policy.grid), seconds, float(regret.amax(0).min()), float(regret.mean(0).min()))
    ctx.log({"train/regret_table_seconds": seconds}, 0)
    return policy


def adaptdqn(target: str = "qstar", *, checkpoint: str | None = None, resume: bool = False,
             checkpoint_every: int | None = None, spec: GameSpec, ctx: RunContext, **trainer_args):
    """AdaptDQN (Algorithm 3): one Q-network on the state augmented with theta, trained on
    Theta_0.25 (``target="qstar"``: the paper's regression on Q*; ``"td"``: standard DQN).

    The trainer keeps ``checkpoint.pt`` in the run folder: every ``checkpoint_every`` batches, at
    SIGTERM / SIGINT (``ctx.stop``) and at the end. A run started with ``resume=true`` in the folder of a
    killed run (``ctx.resume``) continues from that checkpoint. ``checkpoint``: a checkpoint of another
    run: with ``resume`` training continues from it, otherwise its network is evaluated as it is.
    """
    _check_adaptdqn(target, checkpoint, resume, checkpoint_every, spec=spec, **trainer_args)
    if checkpoint is not None and not resume:
        log.info("AdaptDQN: evaluating the network of %s (no training)", checkpoint)
        return AdaptDQNPolicy.from_checkpoint(checkpoint, spec, device=ctx.device)
    bar = ctx.progress_bar(100, f"training AdaptDQN ({target})")
    done = [0]

    def progress(frames: int, total: int) -> None:  # the bar in percent of the frame budget
        pct = int(100 * frames / total)
        bar.update(pct - done[0])
        done[0] = pct

    own = ctx.output_dir / CHECKPOINT_FILE
    trainer = AdaptDQNTrainer(target=target, spec=spec, device=ctx.device, seed=ctx.seed, cache_dir=ctx.cache_dir,
                              checkpoint_path=own, checkpoint_every=checkpoint_every, stop=ctx.stop, log=ctx.log,
                              progress=progress, **trainer_args)
    start = own if ctx.resume and own.is_file() else checkpoint
    if start is not None:
        trainer.load_checkpoint(start)
        progress(trainer.step * trainer.frames_per_batch, trainer.total_frames)
        log.info("AdaptDQN: resuming from %s at batch %d of %d", start, trainer.step, trainer.num_batches)
    log.info("AdaptDQN (%s): %d env steps in %d batches of %d", target, trainer.total_frames, trainer.num_batches,
             trainer.frames_per_batch)
    policy = trainer.train()
    log.info("AdaptDQN: checkpoint %s", own)
    return policy
