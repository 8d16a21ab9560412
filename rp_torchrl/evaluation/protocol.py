"""The paper's test phase (SPEC.md, "Evaluation protocol"), in two modes that must agree.

For each test type theta_test of a grid (Theta_0.1: 441), R independent runs of E episodes
with a fresh partner of that type; the inference module starts at its prior and updates as the
episodes go; in episode e agent y plays ``s -> psi(s, theta_e)``.

* ``exact``: x's episodes are sampled (x ignores y), the inference module consumes them
  standalone, and the total reward of episode e is its expectation given theta_e,
  ``G_{theta_test}(psi(., theta_e))``, computed exactly (SPEC.md allows this), at every episode
  or, with ``score_episodes``, at chosen ones (the estimates still run through every episode).
* ``rollout``: every step is sampled through the TorchRL pipeline: GatheringEnv, the
  ThetaTransform fed by the inference module, the policy module.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from ..envs.gathering import GatheringEnv
from ..envs.transforms import ThetaTransform
from ..game.mdp import gathering_mdp
from ..game.sampling import PartnerSampler
from ..game.soft_bellman import soft_bellman_policy
from ..game.solvers import episode_return
from ..game.spec import GameSpec, grid_points_per_side, theta_grid
from ..game.tables import best_responses, cached, cached_value_table
from ..inference.base import TypeInference
from ..policies.base import TypeConditionedPolicy
from .results import ProtocolResults
from .returns import ExpectedReturns

MODES = ("exact", "rollout")


@dataclass
class EvalConfig:
    """Size of the protocol: test types Theta_type_step, ``runs`` x ``episodes`` each."""

    type_step: float = 0.1
    runs: int = 10
    episodes: int = 1000
    mode: str = "exact"
    # Episodes whose totals the exact mode computes: "all"; "log" (1..10, then 20 per decade,
    # and the report's episodes 1, 10, 100, 1000 and the last); or a list of episode numbers.
    # The inference runs through every episode either way; only G is skipped (NaN) elsewhere.
    # For a policy whose table changes with every estimate (AdaptDQN), G dominates the cost.
    score_episodes: str | list = "all"

    def __post_init__(self):
        grid_points_per_side(self.type_step, "eval.type_step")
        for name in ("runs", "episodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"eval.{name} must be an integer >= 1; got {value!r}")
        if self.mode not in MODES:
            raise ValueError(f"eval.mode must be one of {MODES}; got {self.mode!r}")
        self.scored = scored_episodes(self.score_episodes, self.episodes)
        if self.mode == "rollout" and len(self.scored) < self.episodes:
            raise ValueError("eval.score_episodes must be 'all' with eval.mode=rollout (a rollout samples every "
                             f"episode's reward anyway); got {self.score_episodes!r}")


SCORE_EPISODES = ("all", "log")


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


def scored_episodes(spec, episodes: int) -> list[int]:
    """The 1-based episodes that ``eval.score_episodes`` asks for, checked."""
    if isinstance(spec, str):
        if spec not in SCORE_EPISODES:
            raise ValueError(f"eval.score_episodes must be one of {SCORE_EPISODES} or a list of episodes "
                             f"in 1..{episodes}; got {spec!r}")
        return list(range(1, episodes + 1)) if spec == "all" else log_spaced_episodes(episodes)
    try:
        chosen = sorted({int(e) for e in spec if not isinstance(e, bool) and int(e) == e})
        ok = len(chosen) == len(set(spec)) and len(chosen) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok or chosen[0] < 1 or chosen[-1] > episodes:
        raise ValueError(f"eval.score_episodes must be one of {SCORE_EPISODES} or a non-empty list of episodes "
                         f"in 1..{episodes}; got {spec!r}")
    return chosen


def check_compatible(mode: str, inference: TypeInference) -> None:
    """The exact mode fixes theta_e for a whole episode (SPEC.md): it cannot replay an inference
    module that changes its estimate after every step."""
    if mode == "exact" and inference.update_every != "episode":
        raise ValueError(f"eval.mode=exact needs an inference module that updates between episodes; "
                         f"{type(inference).__name__} updates every {inference.update_every} (use eval.mode=rollout)")


def _inferred(inference: TypeInference, state: TensorDict, with_posterior: bool) -> TensorDict:
    if not (with_posterior and inference.posterior_size is not None):
        return TensorDict(theta_t=inference.estimate(state), batch_size=state.batch_size)
    theta, posterior = inference.estimate_and_posterior(state)
    return TensorDict(theta_t=theta, theta_posterior=posterior, batch_size=state.batch_size)


def _episodes_per_draw(episodes: int, rows: int, sample_rows: int) -> int:
    """How many of x's episodes per row one draw samples (``sample_rows`` episodes at most)."""
    return max(1, min(episodes, sample_rows // rows))


def _inference_pass(inference: TypeInference, spec: GameSpec, types: torch.Tensor, type_idx: torch.Tensor, episodes: int,
                    seed: int, sample_rows: int, on_episode: Callable[[int, TensorDict], None],
                    with_posterior: bool = False) -> None:
    """The test phase seen from the inference module: a fresh partner per row, then per episode
    ``on_episode(e, inferred)`` with what the module emits at the episode's start, then x's
    sampled episode (x ignores y) and the module's update."""
    device, N, T = types.device, len(type_idx), spec.horizon
    everyone = torch.ones(N, dtype=torch.bool, device=device)
    state = inference.new_partner(inference.init_state(N, device), everyone, types[type_idx])
    if not inference.observes:  # its estimate ignores x: nothing to sample or update
        inferred = _inferred(inference, state, with_posterior)
        for e in range(episodes):
            on_episode(e, inferred)
        return
    generator = torch.Generator(device=device).manual_seed(seed)
    partner = PartnerSampler(soft_bellman_policy(types, spec).policy, spec)
    # x's episodes are i.i.d. given its type (it always restarts and ignores y): draw several
    # at once, compactly stored, and feed them one by one.
    per_draw = _episodes_per_draw(episodes, N, sample_rows)
    for e in range(episodes):
        on_episode(e, _inferred(inference, state, with_posterior))
        j = e % per_draw
        if j == 0:
            n_draw = min(per_draw, episodes - e)
            cells, acts = partner.sample(type_idx.repeat_interleave(n_draw, 0), generator, dtype=torch.uint8)
            drawn = (cells.view(N, n_draw, T), acts.view(N, n_draw, T))
        x_cells, x_actions = (x[:, j].long() for x in drawn)
        state = inference.start_episode(state, everyone)
        state = inference.observe_episode(state, x_cells, x_actions)
        state = inference.end_episode(state, everyone)


def _inference_key(inference: TypeInference, spec: GameSpec, types, runs, episodes, seed, per_draw, device) -> tuple:
    """Everything the inference pass depends on (and nothing about the policy)."""
    return (type(inference).__qualname__, inference.extra_repr(), tuple(inference.state_dict().items()), spec.to_dict(),
            types.cpu(), runs, episodes, seed, per_draw, torch.device(device).type)


@torch.no_grad()
def run_protocol(policy: TypeConditionedPolicy, inference: TypeInference, spec: GameSpec, cfg: EvalConfig,
                 seed: int = 0, device="cpu", progress_bar: Callable[[int, str], object] | None = None,
                 log: Callable[[dict, int], None] | None = None, sample_rows: int = 100_000,
                 cache_dir=None) -> ProtocolResults:
    """Run the protocol; ``log(curves_at_e, e)`` after each episode e.

    ``progress_bar(total, desc)`` makes a bar with ``update()`` (e.g. RunContext.progress_bar).
    ``sample_rows`` bounds how many x episodes the exact mode samples at once (memory:
    ``sample_rows * horizon * 2`` bytes). In the exact mode the inference pass does not depend
    on the policy: for a policy that reads only theta_t it is computed once per (inference
    module, protocol, seed) and kept in ``cache_dir``, so the runs of a sweep share it.
    """
    check_compatible(cfg.mode, inference)
    start = time.perf_counter()
    types = theta_grid(cfg.type_step, device=device)
    K, R, E, T = len(types), cfg.runs, cfg.episodes, spec.horizon
    N = K * R
    type_idx = torch.arange(K, device=device).repeat_interleave(R)  # row n = k * R + r
    optimal = best_responses(types, spec)
    mdps = gathering_mdp(types, spec)
    optimal_G = episode_return(mdps, optimal.policy, T)
    totals = torch.full((N, E), float("nan"), dtype=torch.float64, device=device)  # NaN: not scored
    thetas = torch.empty(N, E, 2, dtype=torch.float64, device=device)
    curves = _CurveLogger(optimal_G, types, K, R, log)
    bar = (lambda total, desc: progress_bar(total, desc)) if progress_bar is not None else (lambda total, desc: None)

    if cfg.mode == "exact":
        # With a cache, a pool's whole (type, member) table of G is computed once and shared
        # (the posterior-aware policies build the same table for their regrets).
        full = None if cache_dir is None else (lambda cands: cached_value_table(cands, types, spec, "G", cache_dir))
        returns = ExpectedReturns(mdps, T, full_table=full)
        last = {}
        reads_posterior = "theta_posterior" in policy.in_keys
        scored = torch.zeros(E, dtype=torch.bool)
        scored[torch.tensor(cfg.scored) - 1] = True

        def score(e: int, inferred: TensorDict) -> None:
            """totals[:, e]: G at the true type of the table played in episode e."""
            theta_e = inferred["theta_t"].to(torch.float64)
            thetas[:, e] = theta_e
            if not scored[e]:
                return
            G = torch.empty(N, dtype=torch.float64, device=device)
            # rows whose estimate (and so policy, unless it reads the posterior) did not change keep their G
            changed = torch.ones(N, dtype=torch.bool, device=device)
            if last and not reads_posterior:
                changed = (theta_e != last["theta"]).any(-1)
                G[~changed] = last["G"][~changed]
            if changed.any():
                rows = changed.nonzero()[:, 0]
                sub = inferred[rows]
                if policy.candidate_tables is not None:
                    G[rows] = returns.of_candidates(type_idx[rows], policy.choose(sub), policy.candidate_tables)
                else:
                    G[rows] = returns.of_tables(type_idx[rows], policy.episode_tables(sub))
            totals[:, e] = G
            last.update(theta=theta_e, G=G)
            curves(totals, thetas, e)

        if reads_posterior or cache_dir is None:
            progress = bar(E, "test phase (exact)")

            def on_episode(e, inferred):
                score(e, inferred)
                if progress is not None:
                    progress.update(1)

            _inference_pass(inference, spec, types, type_idx, E, seed, sample_rows, on_episode, reads_posterior)
        else:
            def compute():
                progress = bar(E, "test phase: inference (exact)")
                out = torch.empty(N, E, 2, dtype=torch.float64, device=device)

                def collect(e, inferred):
                    out[:, e] = inferred["theta_t"]
                    if progress is not None:
                        progress.update(1)

                _inference_pass(inference, spec, types, type_idx, E, seed, sample_rows, collect)
                return out.cpu()

            key = _inference_key(inference, spec, types, R, E, seed, _episodes_per_draw(E, N, sample_rows), device)
            inferred_thetas = cached("inference_pass", key, compute, cache_dir).to(device)
            progress = bar(E, "test phase: returns (exact)")
            for e in range(E):
                score(e, TensorDict(theta_t=inferred_thetas[:, e], batch_size=[N]))
                if progress is not None:
                    progress.update(1)
    else:
        progress = bar(E, "test phase (rollout)")
        env = TransformedEnv(GatheringEnv(spec, batch_size=N, theta=types[type_idx], seed=seed, device=device),
                             ThetaTransform(inference))
        td = env.reset()
        for e in range(E):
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

    return ProtocolResults(types=types.cpu(), totals=totals.reshape(K, R, E).cpu(), thetas=thetas.reshape(K, R, E, 2).cpu(),
                           optimal=optimal_G.cpu(), mode=cfg.mode, wall_time=time.perf_counter() - start)


class _CurveLogger:
    """Per-episode figures of the protocol, forwarded to a ``log(metrics, step)`` callback."""

    def __init__(self, optimal, types, K, R, log):
        self.optimal, self.types, self.K, self.R, self.log = optimal, types, K, R, log

    def __call__(self, totals, thetas, e):
        if self.log is None:
            return
        per_type = totals[:, e].reshape(self.K, self.R).mean(1)
        regret = self.optimal - per_type
        err = (thetas[:, e] - self.types.repeat_interleave(self.R, 0)).norm(dim=-1).reshape(self.K, self.R).mean(1)
        self.log({
            "eval/total_reward_avg": per_type.mean().item(),
            "eval/total_reward_worst": per_type.min().item(),
            "eval/regret_avg": regret.mean().item(),
            "eval/regret_worst": regret.max().item(),
            "eval/inference_error_avg": err.mean().item(),
            "eval/inference_error_worst": err.max().item(),
        }, e + 1)
