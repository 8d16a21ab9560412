"""Bench section ``inference``: the paper's inference pass (441 types x 10 runs x 1000 episodes of x).

Figures, each beside the reference loop (:mod:`rp_torchrl.inference.reference`: the episode-by-
episode updates with the dense solvers, as first written) run on the same episodes in the same
process:

* the whole pass, MCE-IRL and Bayes together on the same sampled episodes, sampling included,
  for 4,410 partners x 1000 episodes: measured on the first few episodes and extrapolated at the
  rate of the last of them (the cost is linear in the episodes; the early ones, with the largest
  MCE-IRL steps, need the most Newton steps, so the figure errs high);
* one episode of MCE-IRL alone and of Bayes alone at N = 4,410, from the same state for both.
"""

from __future__ import annotations


import torch

from ..game import GameSpec, soft_bellman_policy, theta_grid
from ..game.sampling import PartnerSampler
from ..inference import BayesInference, MCEIRLInference
from ..inference.reference import reference_bayes_step, reference_mce_step, reference_pass
from ..inference.run import inference_pass, streamed_episodes
from .core import BenchContext, Figure, clock, timed

TYPES_STEP, RUNS, EPISODES = 0.1, 10, 1000  # the paper's protocol
TARGET_S = 180.0


def _extrapolate(seconds_to: dict[int, float], e_a: int, e_b: int) -> float:
    """Seconds for EPISODES episodes from the times at which the first e_a and e_b were done: the first
    e_a as measured, the rest at the rate of episodes e_a+1..e_b (the cost is linear in episodes)."""
    return seconds_to[e_a] + (EPISODES - e_a) * (seconds_to[e_b] - seconds_to[e_a]) / (e_b - e_a)


def figures(ctx: BenchContext) -> list[Figure]:
    spec, device = GameSpec(), ctx.device
    types = theta_grid(TYPES_STEP, device=device)
    type_idx = torch.arange(len(types), device=device).repeat_interleave(RUNS)
    N = len(type_idx)
    e_a, e_b = (2, 4) if ctx.quick else (12, 30)  # both passes run e_b episodes; the rate is taken after e_a
    repeat = 1 if ctx.quick else 2
    sampler = PartnerSampler(soft_bellman_policy(types, spec).policy, spec)
    modules = {"mce": MCEIRLInference(spec).to(device), "bayes": BayesInference(spec).to(device)}

    def draw_slice():
        # x's episodes as the protocol draws them: per-type random streams (what eval.shard relies on)
        return streamed_episodes(sampler, type_idx, type_keys=torch.arange(len(types), device=device), runs=RUNS,
                                 seed=0)(0, e_b)

    sample_s, (x_cells, x_actions) = timed(draw_slice, repeat=repeat)
    sampling = sample_s * EPISODES / e_b

    # the pass on those episodes, one a draw (at this N a block holds three at most, and one costs as
    # much per episode): draw(e, .) is called once episodes 1..e are done, which times each in one run
    fast_to, t0 = {}, clock()

    def draw(e: int, n: int):
        fast_to[e] = clock() - t0
        return x_cells[:, e:e + n], x_actions[:, e:e + n]

    fast = inference_pass(modules, rows=N, episodes=e_b, draw=draw, per_draw=1, device=device)
    fast_to[e_b] = clock() - t0
    ref_to, t0 = {}, clock()
    ref = reference_pass(modules, x_cells, x_actions, on_episode=lambda e: ref_to.update({e: clock() - t0}))
    gap = max((fast[k] - ref[k]).abs().max().item() for k in modules)
    out = [Figure(section="inference", name=f"pass MCE-IRL + Bayes, {N} x {EPISODES} episodes",
                  value=_extrapolate(fast_to, e_a, e_b) + sampling, unit="s",
                  baseline_name="reference loop + the same sampler", baseline=_extrapolate(ref_to, e_a, e_b) + sampling,
                  target=TARGET_S,
                  note=(f"{len(types)} types x {RUNS} runs; {e_b} episodes run, the rest at the rate of episodes "
                        f"{e_a + 1}-{e_b} (the cost is linear in episodes; later ones move less, so this errs high); "
                        f"sampling {sampling:.0f} s of it (x{EPISODES // e_b} a draw of {e_b}); estimates equal the "
                        f"reference's to {gap:.1e}"))]

    # episode e_a + 1 of each module alone, from the state after episodes 1..e_a; the reference
    # update starts from the same state (MCE-IRL: warm-started from the same soft values)
    mce, bayes = modules["mce"], modules["bayes"]
    everyone = torch.ones(N, dtype=torch.bool, device=device)
    last = (x_cells[:, e_a:e_a + 1], x_actions[:, e_a:e_a + 1])
    for name, module in (("MCE-IRL", mce), ("Bayes", bayes)):
        state = module.new_partner(module.init_state(N, device), everyone)
        for e in range(e_a):  # one episode at a time: the posteriors of a whole slice would take GBs
            state, _, _ = module.run_episodes(state, x_cells[:, e:e + 1], x_actions[:, e:e + 1])
        one_s, _ = timed(lambda: module.run_episodes(state, *last), repeat=repeat + 1)  # state moves on: same cost
        cells, actions = last[0][:, 0], last[1][:, 0]
        if module is mce:
            ref_step = lambda: reference_mce_step(mce, state["theta"], state["soft_v"], cells)  # noqa: E731
        else:
            ref_step = lambda: reference_bayes_step(bayes, state["log_likelihood"], cells, actions)  # noqa: E731
        ref_one_s, _ = timed(ref_step, repeat=repeat)
        out.append(Figure(section="inference", name=f"{name} alone, one episode, N = {N}", value=one_s, unit="s",
                          baseline_name="reference update", baseline=ref_one_s,
                          note=f"episode {e_a + 1}, from the same state"))
    return out
