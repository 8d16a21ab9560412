"""cProfile of the project's hot paths, the top lines of each: what docs/performance.md quotes.

    python benchmarks/profile_paths.py [--lines 8] [--only mce bayes sampler g_table j_table env dqn]

Run it on two checkouts (``PYTHONPATH=<other checkout> python benchmarks/profile_paths.py``) to see a
path before and after a change: it calls only interfaces that both sides have. One torch thread.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import torch

from rp_torchrl.game import GameSpec, episode_return, gathering_mdp, soft_bellman_policy, theta_grid
from rp_torchrl.game.sampling import PartnerSampler

SPEC = GameSpec()
TYPES = theta_grid(0.1)
N = 4410


def _partners():
    idx = torch.arange(len(TYPES)).repeat_interleave(10)
    return idx, PartnerSampler(soft_bellman_policy(TYPES, SPEC).policy, SPEC)


def _episodes(n_episodes: int):
    idx, sampler = _partners()
    cells, actions = sampler.sample(idx.repeat_interleave(n_episodes), torch.Generator().manual_seed(0),
                                    dtype=torch.uint8)
    return cells.view(N, n_episodes, -1).long(), actions.view(N, n_episodes, -1).long()


def _module_episodes(module, n_episodes: int = 3):
    cells, actions = _episodes(n_episodes)
    everyone = torch.ones(N, dtype=torch.bool)
    state = module.new_partner(module.init_state(N), everyone, TYPES.repeat_interleave(10, 0))

    def run():
        nonlocal state
        for j in range(n_episodes):
            state = module.start_episode(state, everyone)
            state = module.observe_episode(state, cells[:, j], actions[:, j])
            state = module.end_episode(state, everyone)
            module.estimate(state)

    return run


def mce():
    """Three MCE-IRL updates of 4,410 partners (their episodes drawn beforehand)."""
    from rp_torchrl.inference import MCEIRLInference

    return _module_episodes(MCEIRLInference(SPEC))


def bayes():
    """Three Bayes updates of 4,410 partners (their episodes drawn beforehand)."""
    from rp_torchrl.inference import BayesInference

    return _module_episodes(BayesInference(SPEC))


def sampler():
    """Four episodes of x for each of 4,410 partners."""
    idx, partner = _partners()
    return lambda: partner.sample(idx.repeat_interleave(4), torch.Generator().manual_seed(1), dtype=torch.uint8)


def g_table():
    """G of the 81 best responses of Theta_0.25 at 21 types (a slice of the 441 x 81 table)."""
    from rp_torchrl.game import best_response

    pool = best_response(gathering_mdp(theta_grid(0.25), SPEC)).policy
    mdps = gathering_mdp(TYPES[::21], SPEC)
    K, P = len(TYPES[::21]), len(pool)
    pairs = mdps.select(torch.arange(K).repeat_interleave(P))
    return lambda: episode_return(pairs, pool.repeat(K, 1), SPEC.horizon)


def j_table():
    """J of the 441 best responses of Theta_0.1 at 2 types (a slice of the 441 x 441 table)."""
    from rp_torchrl.game import best_response, discounted_return

    pool = best_response(gathering_mdp(TYPES, SPEC)).policy
    mdps = gathering_mdp(TYPES[:2], SPEC)
    pairs = mdps.select(torch.arange(2).repeat_interleave(len(pool)))
    return lambda: discounted_return(pairs, pool.repeat(2, 1))


def env():
    """GatheringEnv at B = 4,096, 200 steps of step_and_maybe_reset with fixed actions."""
    from rp_torchrl.envs import GatheringEnv

    environment = GatheringEnv(SPEC, batch_size=4096, theta=TYPES[torch.arange(4096) % len(TYPES)], seed=0)

    def run():
        td = environment.reset()
        for _ in range(200):
            td.set("action", torch.full((4096,), 4))
            _, td = environment.step_and_maybe_reset(td)

    return run


def dqn():
    """AdaptDQN training, paper mode, 8 batches of the default config."""
    from rp_torchrl.training import AdaptDQNTrainer

    return lambda: AdaptDQNTrainer(total_frames=8 * 1024 * 25, use_cache=False).train()  # a fresh trainer each call


PATHS = {"mce": mce, "bayes": bayes, "sampler": sampler, "g_table": g_table, "j_table": j_table, "env": env,
         "dqn": dqn}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lines", type=int, default=8)
    parser.add_argument("--only", nargs="+", choices=list(PATHS), default=list(PATHS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    for name in args.only:
        run = PATHS[name]()
        run()  # warm: first-call costs are not the path's
        profile = cProfile.Profile()
        start = time.perf_counter()
        profile.runcall(run)
        seconds = time.perf_counter() - start
        text = io.StringIO()
        pstats.Stats(profile, stream=text).sort_stats("tottime").print_stats(args.lines)
        lines = [line for line in text.getvalue().splitlines() if line.strip()]
        body = lines[lines.index(next(line for line in lines if "ncalls" in line)):]
        print(f"### {name}: {PATHS[name].__doc__}  {seconds:.2f} s under the profiler\n")
        print("\n".join("    " + line.replace(str(__import__('pathlib').Path.cwd()), ".") for line in body))
        print()


if __name__ == "__main__":
    main()
