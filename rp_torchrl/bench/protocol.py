"""Bench section ``protocol``: the exact test phase's scoring of AdaptDQN, every episode scored.

AdaptDQN's table changes with its estimate, so each episode needs the network's greedy table of every
partner and G of every (type, table) pair not seen before. Measured on a slice of the paper's protocol
(all 4,410 partners, the first episodes of their MCE-IRL estimates) and scaled to 1000 episodes by
episodes: the table changes at most episodes of a run under MCE-IRL (measured: at ~700 of 1000 for a
trained network), so the cost is close to linear in episodes. The baseline is the former scoring: the
dense G propagation (:meth:`~rp_torchrl.game.mdp.FactoredMDP.episode_totals_reference`) of every table
that changed, without canonical tables. The network is untrained unless ``RP_TORCHRL_BENCH_CHECKPOINT``
names a checkpoint of ``train.py algo=adaptdqn``: an untrained network's table hardly depends on theta,
so its figure is a best case; a trained network's first episodes change its table more than the later ones,
so scaled by episodes its figure errs high. The figure therefore carries no target: the 600 s target is
judged on the whole test phase of a trained network, in the sweep (``--only sweep``).
"""

from __future__ import annotations

import os

import torch

from ..evaluation.returns import ExpectedReturns
from ..game.mdp import gathering_mdp
from ..game.solvers import policy_probs
from ..game.spec import GameSpec, theta_grid
from ..inference import MCEIRLInference
from ..inference.evaluation import simulate_inference
from ..policies.dqn import AdaptDQNPolicy, make_q_network
from .core import BenchContext, Figure, timed

SECTION = "protocol"
EPISODES = 1000


def _network(spec: GameSpec, device: torch.device) -> tuple[AdaptDQNPolicy, str]:
    path = os.environ.get("RP_TORCHRL_BENCH_CHECKPOINT")
    if path:
        return AdaptDQNPolicy.from_checkpoint(path, spec, device=device), f"network of {path}"
    torch.manual_seed(0)
    untrained = ("untrained network (its table hardly depends on theta: a best case; RP_TORCHRL_BENCH_CHECKPOINT "
                 "for a trained one)")
    return AdaptDQNPolicy(make_q_network(spec).to(device), spec), untrained


def figures(ctx: BenchContext) -> list[Figure]:
    spec, device = GameSpec(), ctx.device
    types = theta_grid(0.1, device=device)
    runs = 2 if ctx.quick else 10
    episodes = 3 if ctx.quick else 12
    theta_true = types.repeat_interleave(runs, 0)
    type_idx = torch.arange(len(types), device=device).repeat_interleave(runs)
    estimates = simulate_inference({"mce": MCEIRLInference(spec).to(device)}, theta_true, episodes, spec,
                                   generator=torch.Generator(device=device).manual_seed(0))["mce"]  # (N, E + 1, 2)
    policy, which = _network(spec, device)
    mdps = gathering_mdp(types, spec)
    N = len(type_idx)

    def score_new() -> torch.Tensor:
        returns = ExpectedReturns(mdps, spec.horizon)
        return torch.stack([returns.of_tables(type_idx, policy.action_table(estimates[:, e]))
                            for e in range(episodes)])

    def score_reference(rows: int) -> torch.Tensor:
        """The former path on the first ``rows`` partners: every table that changed, solved densely."""
        out, last = [], None
        for e in range(episodes):
            tables = policy.action_table(estimates[:rows, e])
            changed = torch.ones(rows, dtype=torch.bool, device=device) if last is None else (tables != last).any(-1)
            G = out[-1].clone() if out else torch.empty(rows, dtype=torch.float64, device=device)
            idx = changed.nonzero()[:, 0]
            sub = mdps.select(type_idx[idx])
            G[idx] = sub.episode_totals_reference(policy_probs(tables[idx], sub.num_actions), spec.horizon)
            out.append(G)
            last = tables
        return torch.stack(out)

    new_s, new = timed(score_new)
    rows = N if not ctx.quick else 200
    rows = min(rows, 441)  # the reference is slow: a slice of partners, scaled by partners
    ref_s, ref = timed(lambda: score_reference(rows))
    gap = (new[:, :rows] - ref).abs().max().item()
    per_episode, ref_per_episode = new_s / episodes, ref_s / episodes * N / rows
    return [
        Figure(section=SECTION, name=f"AdaptDQN exact test phase, every episode scored ({N} partners x {EPISODES})",
               value=per_episode * EPISODES, unit="s", baseline_name="former scoring (dense G of every changed table)",
               baseline=ref_per_episode * EPISODES,
               note=f"{which}; MCE-IRL estimates; measured on {episodes} episodes (the reference on {rows} "
                    f"partners), scaled by episodes (and partners); largest difference {gap:.1e}; no target here: "
                    f"the first episodes of an untrained network err low and of a trained one high, so the 600 s "
                    f"target is judged on the whole test phase of a trained network, the sweep's (--only sweep)",
               extra={"episodes_measured": episodes, "reference_rows": rows, "max_abs_difference": gap}),
    ]
