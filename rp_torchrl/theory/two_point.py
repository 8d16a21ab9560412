"""A lower bound on the worst-case regret of *every* agent that learns its partner's type from x's actions.

Le Cam's two-point method (L. Le Cam, *Convergence of estimates under dimensionality restrictions*, Ann.
Statist. 1973; in the form of A. B. Tsybakov, *Introduction to Nonparametric Estimation*, 2009, Sec. 2.2,
with the Bretagnolle-Huber inequality, his Lemma 2.6), applied to the protocol of docs/game.md with any
stationary partner population (rp_torchrl.game.partners).

In episode e an agent plays a policy pi_e chosen from x's trajectories (cells and actions) of episodes
1..e-1 and randomness of its own: every agent of this project (y never sees a reward, and x ignores y).
For two test types i and j, write P_i for the law of one episode of x's trajectory when x plays its table
pi^x_i, L_i(pi) = G^max_i - G_i(pi) >= 0 (G^max_i: the best total of any policy, ``episode_optimum``) and
delta_i = G^max_i - G*_i (G*_i: the total of the best response, the regret's reference; delta is tiny).
For every lambda in [0, 1]:

    max(E_i[reg_i(pi_e)], E_j[reg_j(pi_e)])
        >= (1 - TV(P_i^(e-1), P_j^(e-1))) m_lambda - lambda delta_i - (1 - lambda) delta_j     (1)

because ``E_P f + E_Q g >= integral min(p, q) (f + g)`` for f, g >= 0 and f + g >= m_lambda pointwise, with

    m_lambda = min over policies of lambda L_i + (1 - lambda) L_j
             >= lambda G^max_i + (1 - lambda) G^max_j - G^max(x_i, theta_lambda)
                - (1 - lambda) TV(P_i, P_j) H (max R_j - min R_j)                               (2)

y's reward is affine in theta, so lambda R_i + (1 - lambda) R_j = R at theta_lambda = lambda theta_i
+ (1 - lambda) theta_j; G^max(x_i, theta_lambda) is the best total with x playing pi^x_i and that reward;
the last term moves x from pi^x_j to pi^x_i (a total over one episode lies in H [min R_j, max R_j]).
The total variations are bounded through the Kullback-Leibler divergence of x's trajectories,

    KL(P_i || P_j) = sum_{t=1}^{H} E_i[ KL(pi^x_i(.|x_t) || pi^x_j(.|x_t)) ]                  (3)

(the chain rule: both share the grid's kernel, so only x's actions differ), with n episodes
``KL(P_i^n || P_j^n) = n KL(P_i || P_j)`` and

    TV <= min( sqrt(1 - exp(-KL)), sqrt(KL / 2) )      (Bretagnolle-Huber; Pinsker)            (4)

Any pair (i, j) and any lambda give a valid bound; :func:`worst_case_lower_bound` searches the pairs whose
partners stay hard to tell apart and takes the largest. The bound holds for the expectation over runs of
an agent's regret at the worse of the two types, so the worst case over the test types of every agent's
run-mean regret lies above it up to the runs' Monte-Carlo error.

``python -m rp_torchrl.theory.two_point --out docs/theory/two_point.json`` computes it for the partner
populations of docs/partners.md (docs/theory.md, "What no agent can do").
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import NamedTuple, Sequence

import torch

from ..game import (GameSpec, best_response, episode_optimum, gathering_mdp, joint_reward, single_agent_kernel,
                    theta_grid)
from ..game.partners import (EpsilonOptimalPartner, OffGridPartner, PartnerModel, SoftBellmanPartner,
                             partner_optimal_values)
from ..game.tables import pair_returns
from . import command

log = logging.getLogger(__name__)


class PairBound(NamedTuple):
    """The largest bound (1) found at one episode, and the pair and weight that give it."""

    episode: int  # 1-based: the agent has seen episode - 1 of x's episodes
    bound: float  # worst-case expected regret that no agent can go below
    i: int  # test type whose partner's dynamics enter (2)
    j: int
    lam: float
    kl: float  # KL of one episode, (3), the smaller of the two directions
    tv: float  # bound (4) on the total variation after episode - 1 episodes


def occupancy(policies: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``sum_{t=1}^{H} P(x_t = c)`` for x playing each table from its start cell, (K, C): x's expected
    visits over one episode. ``policies`` (K, C, A)."""
    P = single_agent_kernel(spec, device=policies.device)
    Px = torch.einsum("kca,acd->kcd", policies.to(torch.float64), P)  # (K, C, C) x's kernel
    d = torch.zeros(policies.shape[:2], dtype=torch.float64, device=policies.device)
    d[:, spec.start_x] = 1.0
    total = torch.zeros_like(d)
    for _ in range(spec.horizon):
        total += d
        d = torch.einsum("kc,kcd->kd", d, Px)
    return total


def episode_kl(policies: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """``kl[i, j] = KL(P_i || P_j)``, eq. (3): the divergence of one episode of x's trajectory (cells and
    actions) under table i from that under table j, (K, K). Tables with a zero where the other has mass
    give ``inf`` (such partners are told apart by one action)."""
    pi = policies.to(torch.float64)
    visits = occupancy(pi, spec)  # (K, C)
    log_pi = pi.log()
    out = torch.empty(len(pi), len(pi), dtype=torch.float64, device=pi.device)
    for i in range(len(pi)):
        terms = pi[i][None] * (log_pi[i][None] - log_pi)  # (K, C, A)
        terms = torch.where(pi[i][None] > 0, terms, torch.zeros_like(terms))  # 0 log 0 = 0
        per_cell = torch.where(visits[i][None] > 0, visits[i][None] * terms.sum(-1), 0.0)  # a cell x never visits: 0
        out[i] = per_cell.sum(-1)
    return out


def tv_bound(kl: torch.Tensor) -> torch.Tensor:
    """Eq. (4): an upper bound on the total variation of two laws whose KL is ``kl``, in [0, 1]."""
    kl = kl.to(torch.float64)
    return torch.minimum(torch.sqrt(-torch.expm1(-kl)), torch.sqrt(kl / 2)).clamp(max=1.0)


def tv_after(episodes: torch.Tensor | float, kl: torch.Tensor) -> torch.Tensor:
    """Eq. (4) after ``episodes`` independent episodes of one-episode divergence ``kl``: ``KL^n = n KL``
    (0 episodes: 0, even where ``kl`` is infinite).

    Examples:
        Two partners whose actions differ by a KL of 1e-5 an episode (x of (1, 0.7) and of (1, -1) at
        tau 0.1, docs/theory.md) are still hard to tell apart after 999 episodes:

        >>> round(float(tv_after(999, torch.tensor(1e-5))), 3)
        0.071
        >>> from rp_torchrl.game import soft_bellman_policy
        >>> spec = GameSpec(tau=0.1)
        >>> x = soft_bellman_policy(torch.tensor([[1.0, 0.7], [1.0, -1.0]], dtype=torch.float64), spec).policy
        >>> kl = episode_kl(x, spec)  # (2, 2), one episode of x's cells and actions; either direction bounds TV
        >>> f"{float(kl[0, 1]):.1e}", f"{float(kl[1, 0]):.1e}", float(kl[0, 0])
        ('2.0e-04', '1.2e-05', 0.0)
    """
    n = torch.as_tensor(episodes, dtype=torch.float64)
    return tv_bound(torch.where(n > 0, n * kl, torch.zeros_like(kl)))


def mixture_optima(thetas: torch.Tensor, policies: torch.Tensor, pairs: torch.Tensor, lams: torch.Tensor,
                   spec: GameSpec, *, chunk: int = 1024) -> torch.Tensor:
    """``G^max(x_i, theta_lambda)`` of eq. (2) for each pair (i, j) (P, 2) and weight lambda (L,), (P, L):
    the best total when x plays table i and y is paid ``R(theta_lambda)``."""
    i, j = pairs[:, 0], pairs[:, 1]
    mix = lams[None, :, None] * thetas[i][:, None] + (1 - lams[None, :, None]) * thetas[j][:, None]  # (P, L, 2)
    mix = mix.reshape(-1, 2)
    tables = policies[i].repeat_interleave(len(lams), 0)  # (P L, C, A)
    out = [episode_optimum(gathering_mdp(mix[lo:lo + chunk], spec, tables[lo:lo + chunk]), spec.horizon)
           for lo in range(0, len(mix), chunk)]
    return torch.cat(out).reshape(len(pairs), len(lams))


def pair_bounds(thetas: torch.Tensor, policies: torch.Tensor, optimal: torch.Tensor, pairs: torch.Tensor,
                spec: GameSpec, *, episodes: Sequence[int], lams: torch.Tensor, kl: torch.Tensor | None = None
                ) -> torch.Tensor:
    """Bound (1) for each pair (P, 2), episode (N,) and weight (L,), (P, N, L).

    ``thetas`` (K, 2) the test types' true types, ``policies`` (K, C, A) their partners' tables,
    ``optimal`` (K,) G* of the best response to each (the regret's reference), ``kl`` (K, K) from
    :func:`episode_kl` (computed if None).
    """
    thetas, lams = thetas.to(torch.float64), lams.to(torch.float64)
    kl = episode_kl(policies, spec) if kl is None else kl
    i, j = pairs[:, 0], pairs[:, 1]
    kl_pair = torch.minimum(kl[i, j], kl[j, i])  # (P,) either direction bounds the same TV
    mdps = gathering_mdp(thetas, spec, policies)
    g_max = episode_optimum(mdps, spec.horizon)  # (K,)
    delta = (g_max - optimal.to(torch.float64)).clamp_min(0.0)  # round-off can make it -1e-12
    reward = joint_reward(thetas, spec).reshape(len(thetas), -1)
    spread = spec.horizon * (reward.amax(-1) - reward.amin(-1))  # (K,) the range of a total, H (max R - min R)
    lam = lams[None]  # (1, L)
    m = (lam * g_max[i, None] + (1 - lam) * g_max[j, None] - mixture_optima(thetas, policies, pairs, lams, spec)
         - (1 - lam) * tv_bound(kl_pair)[:, None] * spread[j, None]).clamp_min(0.0)  # (P, L) eq. (2)
    seen = torch.tensor([e - 1 for e in episodes], dtype=torch.float64)  # (N,) episodes the agent has seen
    tv = tv_after(seen[None], kl_pair[:, None])  # (P, N)
    return ((1 - tv)[:, :, None] * m[:, None] - lam[None] * delta[i, None, None]
            - (1 - lam[None]) * delta[j, None, None])


def candidate_pairs(thetas: torch.Tensor, policies: torch.Tensor, optimal: torch.Tensor, kl: torch.Tensor,
                    spec: GameSpec, *, episodes: Sequence[int], count: int, tv_max: float = 0.5) -> torch.Tensor:
    """The ordered pairs (i, j) most promising for bound (1): the ``count`` best ranked at each episode
    (their union, (P, 2)).

    At an episode a pair is kept if its partners stay hard to tell apart (TV after ``episode - 1``
    episodes below ``tv_max``) and ranked by ``(1 - TV) a b / (a + b)``, where a and b are the regrets of
    each type's best response at the other: the bound with the better of the two tables in place of the
    minimum of (2), an upper estimate that costs one G a pair. Any pair gives a valid bound; the ranking
    only decides which ones are solved exactly.
    """
    kl_pair = torch.minimum(kl, kl.T)
    kept = (tv_after(min(episodes) - 1, kl_pair) < tv_max) & ~torch.eye(len(kl), dtype=torch.bool)
    pairs = kept.nonzero()  # the pairs kept at the first episode include those kept later
    if len(pairs) == 0:
        return pairs
    mdps = gathering_mdp(thetas.to(torch.float64), spec, policies)
    tables = best_response(mdps).policy  # (K, S)
    i, j = pairs[:, 0], pairs[:, 1]
    a = optimal[i] - pair_returns(mdps, i, j, tables, spec.horizon)  # regret at i of j's best response
    b = optimal[j] - pair_returns(mdps, j, i, tables, spec.horizon)
    cross = a * b / (a + b).clamp_min(1e-12)
    chosen = []
    for e in episodes:
        tv = tv_after(e - 1, kl_pair[i, j])
        score = torch.where(tv < tv_max, (1 - tv) * cross, torch.full_like(cross, -torch.inf))
        top = score.argsort(descending=True)[:count]
        chosen.append(pairs[top[score[top] > -torch.inf]])
    return torch.cat(chosen).unique(dim=0)


def worst_case_lower_bound(thetas: torch.Tensor, policies: torch.Tensor, optimal: torch.Tensor, spec: GameSpec,
                           *, episodes: Sequence[int], pairs: int = 64, lams: int = 21, tv_max: float = 0.5
                           ) -> list[PairBound]:
    """For each episode, the largest bound (1) over the candidate pairs (:func:`candidate_pairs`: the
    ``pairs`` best ranked at each episode) and ``lams`` weights evenly spaced in [0, 1]: a worst-case expected regret
    over the test types ``thetas`` (K, 2) that no agent of the protocol can go below."""
    episodes = sorted(int(e) for e in episodes)
    kl = episode_kl(policies, spec)
    chosen = candidate_pairs(thetas, policies, optimal, kl, spec, episodes=episodes, count=pairs, tv_max=tv_max)
    if len(chosen) == 0:
        return [PairBound(e, 0.0, -1, -1, 0.0, float("nan"), 1.0) for e in episodes]
    grid = torch.linspace(0.0, 1.0, lams, dtype=torch.float64)
    values = pair_bounds(thetas, policies, optimal, chosen, spec, episodes=episodes, lams=grid, kl=kl)  # (P, N, L)
    out = []
    for n, e in enumerate(episodes):
        flat = int(values[:, n].flatten().argmax())
        p, w = divmod(flat, lams)
        i, j = int(chosen[p, 0]), int(chosen[p, 1])
        kl_ij = float(min(kl[i, j], kl[j, i]))
        out.append(PairBound(e, max(float(values[p, n, w]), 0.0), i, j, float(grid[w]), kl_ij,
                             float(tv_after(e - 1, torch.tensor(kl_ij)))))
    return out


__all__ = ["PairBound", "candidate_pairs", "episode_kl", "mixture_optima", "occupancy", "pair_bounds",
           "population_bound", "tv_after", "tv_bound", "worst_case_lower_bound"]


# ---------------------------------------------------------------------- the command
def population_bound(partner: PartnerModel, spec: GameSpec, *, grid_step: float, episodes: Sequence[int],
                     pairs: int, lams: int, cache_dir=None) -> list[PairBound]:
    """:func:`worst_case_lower_bound` on the test types of Theta_``grid_step`` with ``partner``'s x (a
    stationary population: the same table in every episode), G* from the cached exact solver."""
    population = partner.population(theta_grid(grid_step), spec, runs=1, episodes=1)
    if not population.stationary:
        raise ValueError(f"the two-point bound is for stationary partners; got {partner!r}")
    optimal = partner_optimal_values(population, spec, cache_dir=cache_dir)[population.first]
    return worst_case_lower_bound(population.types, population.policies[population.first], optimal, spec,
                                  episodes=episodes, pairs=pairs, lams=lams)


def _row(b: PairBound, types: torch.Tensor) -> dict:
    """A bound as JSON: where it is 0 no pair sets it, and the pair's fields are null."""
    if b.bound <= 0:
        return {"episode": b.episode, "bound": 0.0, "i": None, "j": None, "theta_i": None, "theta_j": None,
                "lam": None, "kl": None, "tv": None}
    return {**b._asdict(), "theta_i": [round(v, 6) for v in types[b.i].tolist()],
            "theta_j": [round(v, 6) for v in types[b.j].tolist()]}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m rp_torchrl.theory.two_point",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--taus", type=float, nargs="*", default=[0.1, 0.3, 1.0, 3.0, 10.0],
                        help="soft-Bellman partners of these temperatures (1: the model)")
    parser.add_argument("--epsilons", type=float, nargs="*", default=[0.1, 0.3], help="epsilon-optimal partners")
    parser.add_argument("--off-grid-seed", type=int, nargs="*", default=[0],
                        help="off-grid partners (types drawn uniformly) with these seeds")
    parser.add_argument("--grid-step", type=float, default=0.1, help="spacing of the test types (default 0.1: 441)")
    parser.add_argument("--episodes", type=int, nargs="+", default=[10, 100, 1000], help="1-based episodes")
    parser.add_argument("--pairs", type=int, default=64, help="candidate pairs solved exactly per episode")
    parser.add_argument("--lams", type=int, default=21, help="weights lambda, evenly spaced in [0, 1]")
    parser.add_argument("--out", type=Path, default=Path("two_point.json"), help="the JSON written")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="cache of G* (default: $RP_TORCHRL_CACHE or ~/.cache/rp_torchrl)")
    parser.add_argument("--no-cache", action="store_true", help="compute everything afresh, cache nothing")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    if min(args.episodes) < 1:
        parser.error(f"--episodes are 1-based; got {args.episodes}")
    if args.pairs < 1 or args.lams < 2:
        parser.error(f"--pairs must be >= 1 and --lams >= 2; got {args.pairs} and {args.lams}")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    cache_dir = command.start(threads=args.threads, cache_dir=args.cache_dir, no_cache=args.no_cache)
    spec = GameSpec()
    grid = theta_grid(args.grid_step)
    # the populations' labels of docs/partners.md and benchmarks/partners.py
    partners = ([("model (tau 1)" if t == spec.tau else f"tau {t:g}", SoftBellmanPartner(tau=t)) for t in args.taus]
                + [(f"eps {e:g}", EpsilonOptimalPartner(epsilon=e)) for e in args.epsilons]
                + [("off-grid" if s == 0 else f"off-grid (seed {s})", OffGridPartner(seed=s))
                   for s in args.off_grid_seed])
    result = {"grid_step": args.grid_step, "test_types": len(grid), "episodes": sorted(args.episodes),
              "pairs": args.pairs, "lams": args.lams, "torch": torch.__version__, "threads": args.threads,
              "populations": []}
    for label, partner in partners:
        start = time.perf_counter()
        bounds = population_bound(partner, spec, grid_step=args.grid_step, episodes=args.episodes,
                                  pairs=args.pairs, lams=args.lams, cache_dir=cache_dir)
        types = partner.population(grid, spec, runs=1, episodes=1).types
        rows = [_row(b, types) for b in bounds]
        seconds = time.perf_counter() - start
        log.info("%s: %s (%.0f s)", label, ", ".join(f"episode {b.episode}: {b.bound:.1f}" for b in bounds), seconds)
        result["populations"].append({"population": label, "partner": repr(partner), "bounds": rows,
                                      "seconds": round(seconds, 1)})
    command.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
