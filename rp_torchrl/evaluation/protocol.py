"""The paper's test phase (docs/game.md, "Evaluation protocol"), in two modes that must agree.

For each test type theta_test of a grid (Theta_0.1: 441), R independent runs of E episodes
with a fresh partner of that type; the inference module starts at its prior and updates as the
episodes go; in episode e agent y plays ``s -> psi(s, theta_e)``.

* ``exact``: x's episodes are sampled (x ignores y), the inference module consumes them
  standalone, and the total reward of episode e is its expectation given theta_e,
  ``G_{theta_test}(psi(., theta_e))``, computed exactly (docs/game.md allows this), at every episode
  or, with ``score_episodes``, at chosen ones (the estimates still run through every episode).
* ``rollout``: every step is sampled through the TorchRL pipeline: GatheringEnv, the
  ThetaTransform fed by the inference module, the policy module.

Source: the test phase of Algorithm 1 and the evaluation of the experiments of Ghosh, Tschiatschek,
Mahdavi and Singla, *Towards Deployment of Robust AI Agents for Human-Machine Partnerships*
(arXiv:1910.02330).
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from ..envs.gathering import GatheringEnv
from ..envs.transforms import ThetaTransform
from ..files import atomic_write
from ..game.partners import (PartnerModel, Population, SoftBellmanPartner, partner_optimal_values,
                             population_mdps)
from ..game.spec import GameSpec, grid_points_per_side, theta_grid
from ..game.tables import cached, optimal_values, value_table
from ..inference.base import TypeInference
from ..inference.run import PassState
from ..inference.run import inference_pass as run_inference_pass
from ..inference.run import population_episodes
from ..policies.base import TypeConditionedPolicy
from ..stop import Interrupted
from .results import ProtocolResults, curve_statistics
from .returns import ExpectedReturns

log = logging.getLogger("rp_torchrl")

MODES = ("exact", "rollout")
# How the exact mode draws x's episodes, part of the inference pass's cache key: a change of the
# random streams must not reuse estimates drawn the old way.
STREAMS = "per-type streams/2"


@dataclass
class EvalConfig:
    """Size of the protocol: test types Theta_type_step, ``runs`` x ``episodes`` each.

    Examples:
        >>> from rp_torchrl.game import GameSpec
        >>> from rp_torchrl.inference import BayesInference
        >>> from rp_torchrl.policies import PoolPolicy
        >>> cfg = EvalConfig(type_step=1.0, runs=2, episodes=3)  # the 9 types of Theta_1.0, 2 runs of 3 episodes
        >>> spec = GameSpec(horizon=20)
        >>> results = run_protocol(PoolPolicy.from_grid(1.0, spec), BayesInference(spec, grid_step=1.0), spec, cfg)
        >>> results.totals.shape  # (types, runs, episodes)
        torch.Size([9, 2, 3])
        >>> EvalConfig(episodes=20, score_episodes="log").scored  # the episodes the exact mode scores
        [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14, 16, 18, 20]
        >>> sharded = EvalConfig(type_step=1.0, shard="2/3")  # every 3rd type from the 2nd: 1, 4, 7
        >>> sharded.shard_index, sharded.shard_count
        (2, 3)
    """

    type_step: float = 0.1
    runs: int = 10
    episodes: int = 1000
    mode: str = "exact"
    # Episodes whose totals the exact mode computes: "all"; "log" (1..10, then 20 per decade,
    # and the report's episodes 1, 10, 100, 1000 and the last); or a list of episode numbers.
    # The inference runs through every episode either way; only G is skipped (NaN) elsewhere.
    # For a policy whose table changes with every estimate (AdaptDQN), G dominates the cost.
    score_episodes: str | list = "all"
    # "I/N": run only the I-th (1-based) of N disjoint slices of the test types (every N-th type from
    # the I-th), so that a sweep over shards spreads one protocol over many jobs; None: all types.
    # Every partner's random stream is its own, so the merged shards equal the unsharded run.
    shard: str | None = None
    # The exact mode's scoring keeps its state (totals so far) in the run folder every this many
    # episodes, so that a killed run resumes there (train.py resume=true).
    checkpoint_every: int = 100

    def __post_init__(self):
        grid_points_per_side(self.type_step, "eval.type_step")
        self.shard_index, self.shard_count = parse_shard(self.shard, len(theta_grid(self.type_step)))
        for name in ("runs", "episodes", "checkpoint_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"eval.{name} must be an integer >= 1; got {value!r}")
        if self.mode not in MODES:
            raise ValueError(f"eval.mode must be one of {MODES}; got {self.mode!r}")
        self._check_memory()
        self.scored = scored_episodes(self.score_episodes, self.episodes)
        if self.mode == "rollout" and self.shard_count > 1:
            raise ValueError(f"eval.shard needs eval.mode=exact (a rollout's env draws for its whole batch at once, "
                             f"so a shard would not reproduce the whole run's rows); got eval.shard={self.shard!r}")
        if self.mode == "rollout" and len(self.scored) < self.episodes:
            raise ValueError("eval.score_episodes must be 'all' with eval.mode=rollout (a rollout samples every "
                             f"episode's reward anyway); got {self.score_episodes!r}")

    def _check_memory(self) -> None:
        """Refuse a protocol whose per-episode arrays alone would not fit in this machine's memory."""
        rows = len(theta_grid(self.type_step)) * self.runs // self.shard_count
        need = rows * self.episodes * BYTES_PER_PARTNER_EPISODE
        have = physical_memory()
        if have is not None and need > have:
            raise ValueError(f"eval.runs x eval.episodes x the test types of eval.type_step ({rows} partners x "
                             f"{self.episodes} episodes) need {need / 2**30:.0f} GiB for the results alone, more than "
                             f"this machine's {have / 2**30:.0f} GiB: lower eval.runs or eval.episodes, or split the "
                             "types over jobs with eval.shard")


# totals (float64), estimates (2 x float64) and the inference pass's stored estimates, per (partner, episode)
BYTES_PER_PARTNER_EPISODE = 8 + 16 + 16


def physical_memory() -> int | None:
    """This machine's physical memory in bytes (None where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


SCORE_EPISODES = ("all", "log")


def parse_shard(shard, num_types: int) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 1 <= I <= N <= num_types; None -> (1, 1), the whole grid."""
    if shard is None:
        return 1, 1
    allowed = f"null or 'I/N' with integers 1 <= I <= N <= {num_types} (the number of test types), e.g. 2/8"
    try:
        i, n = (int(part) for part in str(shard).split("/"))
    except ValueError:
        raise ValueError(f"eval.shard must be {allowed}; got {shard!r}") from None
    if not 1 <= i <= n <= num_types:
        raise ValueError(f"eval.shard must be {allowed}; got {shard!r}")
    return i, n


def shard_type_index(shard_index: int, shard_count: int, num_types: int) -> torch.Tensor:
    """Grid indices of the test types of shard I of N: every N-th type from the (I-1)-th, so that each
    shard holds easy and hard types alike and the shards' costs are close."""
    return torch.arange(shard_index - 1, num_types, shard_count)


def log_spaced_episodes(episodes: int, per_decade: int = 20) -> list[int]:
    """1..10, then ``per_decade`` points per decade, plus 100, 1000 and ``episodes``: the curves'
    shape on a log axis at a few percent of the cost of every episode (~50 of 1000)."""
    points = set(range(1, min(10, episodes) + 1)) | {episodes}
    points |= {e for e in (100, 1000) if e <= episodes}
    k = 0
    while (e := round(10 ** (k / per_decade))) <= episodes:
        points.add(e)
        k += 1
    return sorted(points)


def scored_episodes(choice, episodes: int) -> list[int]:
    """The 1-based episodes that ``eval.score_episodes`` (``choice``: "all", "log" or a list) asks for, checked."""
    if isinstance(choice, str):
        if choice not in SCORE_EPISODES:
            raise ValueError(f"eval.score_episodes must be one of {SCORE_EPISODES} or a list of episodes "
                             f"in 1..{episodes}; got {choice!r}")
        return list(range(1, episodes + 1)) if choice == "all" else log_spaced_episodes(episodes)
    try:
        chosen = sorted({int(e) for e in choice if not isinstance(e, bool) and int(e) == e})
        ok = len(chosen) == len(set(choice)) and len(chosen) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok or chosen[0] < 1 or chosen[-1] > episodes:
        raise ValueError(f"eval.score_episodes must be one of {SCORE_EPISODES} or a non-empty list of episodes "
                         f"in 1..{episodes}; got {choice!r}")
    return chosen


def check_compatible(mode: str, inference: TypeInference) -> None:
    """The exact mode fixes theta_e for a whole episode (docs/game.md): it cannot replay an inference
    module that changes its estimate after every step."""
    if mode == "exact" and inference.update_every != "episode":
        raise ValueError(f"eval.mode=exact needs an inference module that updates between episodes; "
                         f"{type(inference).__name__} updates every {inference.update_every} (use eval.mode=rollout)")


def _episodes_per_draw(episodes: int, rows: int, sample_rows: int) -> int:
    """How many of x's episodes per row one draw samples (``sample_rows`` episodes at most)."""
    return max(1, min(episodes, sample_rows // rows))


def _inference_pass(inference: TypeInference, spec: GameSpec, *, partner_policy: Population | torch.Tensor,
                    types: torch.Tensor, type_keys: torch.Tensor, runs: int, episodes: int, seed: int, sample_rows: int,
                    on_episode: Callable[[int, TensorDict], None] | None = None, with_posterior: bool = False,
                    store: bool = False, on_boundary: Callable[[PassState], None] | None = None,
                    resume: PassState | None = None) -> torch.Tensor | None:
    """The test phase seen from the inference module (:func:`~rp_torchrl.inference.run.inference_pass`):
    ``runs`` fresh partners per type (row ``k * runs + r``), then per episode ``on_episode(e, inferred)``
    with what the module emits at the episode's start, then x's sampled episode (x ignores y) and the
    module's update. ``partner_policy`` holds x's tables per partner and episode (the partner model's
    :class:`~rp_torchrl.game.partners.Population`, sliced to the K types; or one stationary (K, C, A) table
    per type), ``type_keys`` (K,) each type's index in the protocol's grid: x's moves and any per-partner
    draw come from streams keyed by it
    (:mod:`rp_torchrl.game.streams`), so a shard of the types gives exactly the whole run's rows.
    With ``store``, returns the estimates (N, E, 2) used in each episode. ``on_boundary`` and ``resume``:
    the pass's state between draws, to checkpoint and to continue from."""
    device, K = types.device, len(types)
    N = K * runs
    type_idx = torch.arange(K, device=device).repeat_interleave(runs)
    partner_keys = type_keys.to(device).repeat_interleave(runs) * runs + torch.arange(runs, device=device).repeat(K)
    draw = None
    if inference.observes:  # else its estimate ignores x: nothing to sample
        if isinstance(partner_policy, torch.Tensor):  # one stationary table per type
            partner_policy = Population(thetas=types, policies=partner_policy, first=torch.arange(K, device=device))
        draw = population_episodes(partner_policy, spec, type_keys=type_keys, runs=runs, seed=seed)
    callback = None if on_episode is None else (lambda e, inferred: on_episode(e, inferred["x"]))
    out = run_inference_pass({"x": inference}, rows=N, episodes=episodes, draw=draw,
                             per_draw=_episodes_per_draw(episodes, N, sample_rows), true_theta=types[type_idx],
                             partner_keys=partner_keys, device=device, on_episode=callback,
                             with_posterior=with_posterior, store=store, on_boundary=on_boundary, resume=resume)
    return out["x"][:, :episodes] if store else None


def _inference_key(inference: TypeInference, spec: GameSpec, types, runs, episodes, seed, streams, device) -> tuple:
    """Everything the inference pass depends on (and nothing about the policy): the module, the game,
    the protocol's partners, the seed and how their random streams are drawn."""
    return (type(inference).__qualname__, inference.extra_repr(), tuple(inference.state_dict().items()), spec.to_dict(),
            types.cpu(), runs, episodes, seed, streams, torch.device(device).type)


@torch.no_grad()
def run_protocol(policy: TypeConditionedPolicy, inference: TypeInference, spec: GameSpec, cfg: EvalConfig, *,
                 seed: int = 0, device="cpu", progress_bar: Callable[[int, str], object] | None = None,
                 log: Callable[[dict, int], None] | None = None, sample_rows: int = 20_000,
                 cache_dir=None, checkpoint_file: str | Path | None = None, resume: bool = False,
                 stop: Callable[[], int | None] | None = None, partner: PartnerModel | None = None) -> ProtocolResults:
    """Run the protocol; ``log(curves_at_e, e)`` after each episode e.

    ``progress_bar(total, desc)`` makes a bar with ``update()`` (e.g. RunContext.progress_bar).
    ``sample_rows`` bounds how many x episodes the exact mode samples at once (memory: their
    uniforms, ``sample_rows * horizon * 8`` bytes, and the episodes, a quarter of that). In the exact
    mode the inference pass does not depend on the policy: it is computed once per (inference module,
    protocol, seed) and kept in ``cache_dir``, so the runs of a sweep share it (a policy that reads the
    posterior runs the pass with its scoring, and leaves its estimates there for the others).
    ``cfg.shard`` runs a slice of the test types (:func:`shard_type_index`). ``partner``: what x really is
    (a :class:`~rp_torchrl.game.partners.PartnerModel`, docs/partners.md; None: docs/game.md's x, the
    model the inference assumes); the regret is measured against the best response to x's true table.

    Resuming: the test phase keeps its state in ``checkpoint_file`` every ``cfg.checkpoint_every``
    episodes and at a signal (``stop``, a :class:`~rp_torchrl.stop.StopRequest`, polled where the state is
    whole: between two scored episodes, between two draws of the inference pass, between two episodes of
    a rollout): the totals so far, the inference pass's module and random-stream states, or the rollout's
    env, transform and tensordict. With ``resume`` it continues from that file, to the results of an
    uninterrupted run.
    """
    check_compatible(cfg.mode, inference)
    start = time.perf_counter()
    # Everything per type is made for the whole grid and then sliced, so that a shard's rows are
    # computed exactly as in the whole run (a batch-wide stopping rule cannot see other types).
    grid = theta_grid(cfg.type_step, device=device)
    type_keys = shard_type_index(cfg.shard_index, cfg.shard_count, len(grid)).to(device)  # (K,) grid indices
    # x's tables (``partner``, docs/partners.md; default docs/game.md's x): the one source of the sampler's,
    # the env's and the evaluator's x
    partner = partner if partner is not None else SoftBellmanPartner()
    partner.check(spec, mode=cfg.mode, grid_size=len(grid), runs=cfg.runs, episodes=cfg.episodes)
    population = partner.population(grid, spec, runs=cfg.runs, episodes=cfg.episodes).select(type_keys)
    types = population.types  # (K, 2) the partners' true types: the grid's (partner=off_grid: its draws)
    K, R, E, T = len(types), cfg.runs, cfg.episodes, spec.horizon
    N = K * R
    type_idx = torch.arange(K, device=device).repeat_interleave(R)  # row n = k * R + r
    partner_policy = population  # x's tables per partner and episode (bank (M, C, A) and schedule)
    if population.stationary:
        mdps = population_mdps(population, spec).select(population.first)  # y's true MDPs, one per test type
        mdp_rows = type_idx.expand(E, N).T  # (N, E) row of each partner's MDP in each episode
        # G_k(pi*_k), (K,): the best response to x's true table (the model's: the cached table)
        optimal_G = (optimal_values(grid, spec, "G", cache_dir=cache_dir).to(device)[type_keys] if population.is_model
                     else partner_optimal_values(population, spec, cache_dir=cache_dir).to(device)[population.first])
        truth = None
    else:  # x's table changes within a run (partner=switching): scored per segment, at the table x plays
        mdps = population_mdps(population, spec)  # one MDP per table of the bank
        mdp_rows = population.bank_index(0, E, R).to(device)  # (N, E) x's table in each episode
        optimal_G = partner_optimal_values(population, spec, cache_dir=cache_dir).to(device)[mdp_rows].reshape(K, R, E)
        truth = population.thetas.to(device)[mdp_rows]  # (N, E, 2) x's true type in each episode
    totals = torch.full((N, E), float("nan"), dtype=torch.float64, device=device)  # NaN: not scored
    thetas = torch.empty(N, E, 2, dtype=torch.float64, device=device)
    curves = _CurveLogger(optimal_G, types if truth is None else truth, K, R, log)
    bar = (lambda total, desc: progress_bar(total, desc)) if progress_bar is not None else (lambda total, desc: None)

    if cfg.mode == "exact":
        # With a cache, a pool's whole (type, member) table of G is computed once and shared
        # (the posterior-aware policies build the same table for their regrets).
        full = None if cache_dir is None or not population.is_model else (
            lambda cands: value_table(cands, grid, spec, "G", cache_dir=cache_dir)[type_keys.cpu()])
        returns = ExpectedReturns(mdps, T, full_table=full)
        last = {}
        reads_posterior = "theta_posterior" in policy.in_keys
        pass_args = dict(partner_policy=partner_policy, types=types, type_keys=type_keys, runs=R, episodes=E, seed=seed,
                         sample_rows=sample_rows)
        scored = torch.zeros(E, dtype=torch.bool)
        scored[torch.tensor(cfg.scored) - 1] = True

        def score(e: int, inferred: TensorDict) -> None:
            """totals[:, e]: G at the true type of the table played in episode e."""
            theta_e = inferred["theta_t"].to(torch.float64)
            thetas[:, e] = theta_e
            if not scored[e]:
                return
            G = torch.empty(N, dtype=torch.float64, device=device)
            mdp_e = mdp_rows[:, e]  # (N,) y's MDP in episode e: x's table then
            # rows whose estimate (and so policy, unless it reads the posterior) and x's table did not
            # change keep their G
            changed = torch.ones(N, dtype=torch.bool, device=device)
            if last and not reads_posterior:
                changed = (theta_e != last["theta"]).any(-1) | (mdp_e != last["mdp"])
                G[~changed] = last["G"][~changed]
            if changed.any():
                rows = changed.nonzero()[:, 0]
                sub = inferred[rows]
                if policy.candidate_tables is not None:
                    G[rows] = returns.of_candidates(mdp_e[rows], policy.choose(sub), policy.candidate_tables)
                else:
                    G[rows] = returns.of_tables(mdp_e[rows], policy.episode_tables(sub))
            totals[:, e] = G
            last.update(theta=theta_e, G=G, mdp=mdp_e)
            curves(totals, thetas, e)

        key = _inference_key(inference, spec, types, R, E, seed, STREAMS, device) + population.key  # x's model too
        state = None if checkpoint_file is None else _ScoringState(
            checkpoint_file, fingerprint=_scoring_fingerprint(key, policy, cfg))

        def checkpointed(where: str) -> Callable[[PassState], None]:
            """The pass's hook between draws: save every cfg.checkpoint_every episodes and at a signal (then stop)."""
            due = [cfg.checkpoint_every]

            def on_boundary(pass_state: PassState) -> None:
                signum = stop() if stop is not None else None
                if state is not None and (signum is not None or pass_state.episode >= due[0]):
                    state.save(pass_state.episode if where == "scoring" else 0, totals, thetas, last,
                               pass_state=pass_state)
                    due[0] = (pass_state.episode // cfg.checkpoint_every + 1) * cfg.checkpoint_every
                if signum is not None:
                    kept = f"; {checkpoint_file} holds its state" if state is not None else ""
                    raise Interrupted(signum, f"in the test phase ({where}) after episode {pass_state.episode} "
                                              f"of {E}{kept}")
            return on_boundary

        if reads_posterior or cache_dir is None:
            progress = bar(E, "test phase (exact)")
            # the pass and the scoring go together here: one state holds both
            resumed = state.restore_pass(totals, thetas, last) if state is not None and resume else None
            if progress is not None and resumed is not None:
                progress.update(resumed.episode)

            def on_episode(e, inferred):
                score(e, inferred)
                if progress is not None:
                    progress.update(1)

            _inference_pass(inference, spec, **pass_args, on_episode=on_episode, with_posterior=reads_posterior,
                            on_boundary=checkpointed("scoring"), resume=resumed)
            if cache_dir is not None:
                # the pass is the policy's as much as any other's: a run on the same protocol whose policy
                # reads only theta_t (AdaptDQN after adaptpool_risk, say) finds its estimates in the cache
                cached("inference_pass", key, lambda: thetas.cpu(), cache_dir=cache_dir)
            if state is not None:
                state.remove()
        else:
            def compute():
                progress = bar(E, "test phase: inference (exact)")
                resumed = state.restore_pass(None, None, None) if state is not None and resume else None
                if progress is not None and resumed is not None:
                    progress.update(resumed.episode)

                def tick(e, inferred):
                    if progress is not None:
                        progress.update(1)

                return _inference_pass(inference, spec, **pass_args, on_episode=tick, store=True,
                                       on_boundary=checkpointed("inference pass"), resume=resumed).cpu()

            inferred_thetas = cached("inference_pass", key, compute, cache_dir=cache_dir).to(device)
            progress = bar(E, "test phase: returns (exact)")
            first = state.restore(totals, thetas, last) if state is not None and resume else 0
            if progress is not None and first:
                progress.update(first)
            for e in range(first, E):
                score(e, TensorDict(theta_t=inferred_thetas[:, e], batch_size=[N]))
                if progress is not None:
                    progress.update(1)
                signum = stop() if stop is not None else None
                if state is not None and e + 1 < E and (signum is not None or (e + 1) % cfg.checkpoint_every == 0):
                    state.save(e + 1, totals, thetas, last)
                if signum is not None and e + 1 < E:
                    kept = f"; {checkpoint_file} holds the totals so far" if state is not None else ""
                    raise Interrupted(signum, f"in the test phase after episode {e + 1} of {E}{kept}")
            if state is not None:
                state.remove()
    else:
        progress = bar(E, "test phase (rollout)")
        env = TransformedEnv(GatheringEnv(spec, batch_size=N, theta=types[type_idx], seed=seed, device=device,
                                          partner=None if population.is_model else population),
                             ThetaTransform(inference))
        td = env.reset()
        key = _inference_key(inference, spec, types, R, E, seed, STREAMS, device) + population.key + ("rollout",)
        state = None if checkpoint_file is None else _ScoringState(
            checkpoint_file, fingerprint=_scoring_fingerprint(key, policy, cfg))
        first = 0
        if state is not None and resume:
            first, td = state.restore_rollout(env, td, totals, thetas)
            if progress is not None and first:
                progress.update(first)
        for e in range(first, E):
            # between two episodes every instance has just been reset: the env, the transform's estimates
            # and the tensordict hold the whole state
            signum = stop() if stop is not None else None
            if state is not None and e > first and (signum is not None or e % cfg.checkpoint_every == 0):
                state.save(e, totals, thetas, {}, rollout={"env": env.base_env.snapshot(),
                                                           "transform": env.transform.snapshot(),
                                                           "td": td.to_dict()})
            if signum is not None:
                kept = f"; {checkpoint_file} holds its state" if state is not None else ""
                raise Interrupted(signum, f"in the test phase (rollout) after episode {e} of {E}{kept}")
            thetas[:, e] = td["theta_t"].to(torch.float64)
            total = torch.zeros(N, dtype=torch.float64, device=device)
            for _ in range(T):
                td = policy(td)
                td, td_next = env.step_and_maybe_reset(td)
                total += td["next", "reward"].reshape(N).to(torch.float64)
                td = td_next
            totals[:, e] = total
            curves(totals, thetas, e)
            if progress is not None:
                progress.update(1)
        if state is not None:
            state.remove()

    return ProtocolResults(types=types.cpu(), totals=totals.reshape(K, R, E).cpu(),
                           thetas=thetas.reshape(K, R, E, 2).cpu(), optimal=optimal_G.cpu(), mode=cfg.mode,
                           wall_time=time.perf_counter() - start,
                           type_index=type_keys.cpu(), grid_size=len(grid), shard=cfg.shard,
                           truth=None if truth is None else truth.reshape(K, R, E, 2).cpu())


def _scoring_fingerprint(inference_key: tuple, policy: TypeConditionedPolicy, cfg: EvalConfig) -> str:
    """What the scoring's totals depend on: the inference pass, the policy's parameters and buffers, the
    protocol. A state saved for anything else is not resumed."""
    h = hashlib.sha256(repr(inference_key).encode())
    for name, tensor in sorted(policy.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    h.update(repr((type(policy).__qualname__, cfg.type_step, cfg.runs, cfg.episodes, cfg.scored, cfg.shard)).encode())
    return h.hexdigest()


class _ScoringState:
    """The exact mode's scoring between blocks of episodes, in one file: the totals and estimates of the
    episodes done, and the last scored estimate and G of every row (which the next episode reuses for
    the rows whose estimate did not change). Written atomically; read with ``weights_only=True``."""

    def __init__(self, path: str | Path, *, fingerprint: str):
        self.path, self.fingerprint = Path(path), fingerprint

    def save(self, episodes_done: int, totals: torch.Tensor, thetas: torch.Tensor, last: dict, *,
             pass_state: PassState | None = None, rollout: dict | None = None) -> None:
        """The scoring after ``episodes_done`` episodes; with ``pass_state``, the inference pass's state too
        (the pass that runs with the scoring, or the one computed before it: ``episodes_done`` 0); with
        ``rollout``, the rollout's env, transform and tensordict."""
        state = {"fingerprint": self.fingerprint, "episodes_done": episodes_done,
                 "totals": totals[:, :episodes_done].cpu().clone(), "thetas": thetas[:, :episodes_done].cpu().clone(),
                 **{f"last_{k}": v.cpu() for k, v in last.items()},
                 **({} if pass_state is None else {"pass": pass_state.to_dict()}),
                 **({} if rollout is None else {"rollout": rollout})}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(self.path, lambda f: torch.save(state, f))

    def _load(self, part: str | None, then: str) -> dict | None:
        """The saved state if it is this run's (and holds ``part``), else None with a warning that says
        what happens ``then``: the file is only a shortcut, so any damage means starting that part again."""
        if not self.path.is_file():
            return None
        try:
            state = torch.load(self.path, map_location="cpu", weights_only=True)
            ours = state["fingerprint"] == self.fingerprint and (part is None or part in state)
        except Exception as error:  # noqa: BLE001 - any damage: start again
            log.warning("test phase state %s cannot be read (%s): %s", self.path, error, then)
            return None
        if not ours:
            log.warning("test phase state %s holds nothing of this run%s: %s", self.path,
                        "" if part is None else f" ({part})", then)
            return None
        return state

    @staticmethod
    def _fill(state: dict, totals: torch.Tensor, thetas: torch.Tensor, last: dict | None) -> int:
        """Put the saved totals, estimates and last scores back; return the episodes done."""
        done = int(state["episodes_done"])
        totals[:, :done] = state["totals"].to(totals.device)
        thetas[:, :done] = state["thetas"].to(thetas.device)
        if last is not None:
            for key in (k for k in state if k.startswith("last_")):
                last[key[len("last_"):]] = state[key].to(totals.device)
        return done

    def restore(self, totals: torch.Tensor, thetas: torch.Tensor, last: dict) -> int:
        """Fill what was saved into ``totals``, ``thetas`` and ``last``; return the episodes done (0: none)."""
        state = self._load(None, "scoring from episode 1")
        if state is None or tuple(state["totals"].shape) != (len(totals), int(state["episodes_done"])):
            return 0
        done = self._fill(state, totals, thetas, last)
        log.info("test phase: resuming after episode %d of %d (%s)", done, totals.shape[1], self.path)
        return done

    def restore_pass(self, totals: torch.Tensor | None, thetas: torch.Tensor | None,
                     last: dict | None) -> PassState | None:
        """The inference pass's saved state (None: none, or not this run's), the scoring's filled in where
        ``totals`` is given."""
        state = self._load("pass", "starting the inference pass again")
        if state is None:
            return None
        try:
            saved = PassState.from_dict(state["pass"])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:  # a damaged pass: start it again
            log.warning("test phase state %s holds an unreadable inference pass (%s): starting it again",
                        self.path, error)
            return None
        if totals is not None:
            self._fill(state, totals, thetas, last)
        log.info("test phase: resuming the inference pass after episode %d (%s)", saved.episode, self.path)
        return saved

    def restore_rollout(self, env, td: TensorDict, totals: torch.Tensor,
                        thetas: torch.Tensor) -> tuple[int, TensorDict]:
        """Put the saved rollout back into ``env`` (freshly reset) and the scoring; return (episodes done,
        the tensordict to go on from), or (0, ``td``) where nothing of this run was saved."""
        state = self._load("rollout", "rolling out from episode 1")
        if state is None:
            return 0, td
        done, saved = self._fill(state, totals, thetas, None), state["rollout"]
        env.base_env.restore(saved["env"])
        env.transform.restore(saved["transform"])
        log.info("test phase: resuming the rollout after episode %d (%s)", done, self.path)
        return done, TensorDict(saved["td"], batch_size=td.batch_size, device=td.device)

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


class _CurveLogger:
    """Per-episode figures of the protocol, forwarded to a ``log(metrics, step)`` callback."""

    def __init__(self, optimal, truth, K, R, log):
        """``optimal``: the Oracle's G per type (K,) or per (type, run, episode) (K, R, E); ``truth``: x's
        true type per type (K, 2) or per (partner, episode) (N, E, 2)."""
        self.optimal, self.truth, self.K, self.R, self.log = optimal, truth, K, R, log

    def __call__(self, totals, thetas, e):
        if self.log is None:
            return
        per_type = totals[:, e].reshape(self.K, self.R).mean(1)
        optimal = self.optimal if self.optimal.ndim == 1 else self.optimal[:, :, e].mean(1)
        truth = self.truth.repeat_interleave(self.R, 0) if self.truth.ndim == 2 else self.truth[:, e]
        err = (thetas[:, e] - truth).norm(dim=-1).reshape(self.K, self.R).mean(1)
        run_means = {"total_reward": per_type, "regret": optimal - per_type, "inference_error": err}
        statistics = curve_statistics(run_means)  # the one definition, shared with the results and the report
        self.log({f"eval/{key}": value.item() for key, value in statistics.items()}, e + 1)
