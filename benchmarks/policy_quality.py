"""Quality of agent y's policies with the TRUE theta supplied, over the test types Theta_0.1.

Score of a policy psi at a type theta:

    score(theta) = (G_theta(psi(., theta)) - G_theta(uniform)) / (G_theta(pi*_theta) - G_theta(uniform))

with G the exact expected total reward of a 500-step episode (``game.episode_return``), the uniform
random policy a stochastic table of 0.2s, and pi*_theta the best response. 1 is the best response,
0 is no better than random. Printed: the mean and the minimum over the 441 test types, and the
training time, for AdaptDQN trained in both modes (``target: qstar``, the paper's, and
``target: td``, standard DQN) with the trainer's default budget, and for AdaptPool_0.25 and
AdaptPool_1 as references.

    python benchmarks/policy_quality.py                 # train both DQN modes, then score
    python benchmarks/policy_quality.py --modes qstar   # one mode
    python benchmarks/policy_quality.py --seeds 0 1 2  # several training seeds
    python benchmarks/policy_quality.py --checkpoint-dir outputs/dqn   # also save the checkpoints
    python benchmarks/policy_quality.py --modes qstar --no-pools --total-frames 8000000 --updates-per-batch 384
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rp_torchrl.game import GameSpec, episode_return, gathering_mdp, theta_grid  # noqa: E402
from rp_torchrl.files import default_cache_dir  # noqa: E402
from rp_torchrl.game.tables import best_responses, cached  # noqa: E402
from rp_torchrl.policies import TypeConditionedPolicy  # noqa: E402


class QualityScorer:
    """Scores policies at fixed test types; the best response's and the random policy's G are computed once."""

    def __init__(self, test_step: float = 0.1, spec: GameSpec | None = None, cache_dir=None):
        self.spec = spec if spec is not None else GameSpec()
        self.thetas = theta_grid(test_step, name="test_step")
        self.mdp = gathering_mdp(self.thetas, self.spec)
        K, S, A = len(self.thetas), self.spec.num_states, 5

        def reference_returns():
            best = best_responses(self.thetas, self.spec).policy
            uniform = torch.full((K, S, A), 1.0 / A, dtype=torch.float64)
            return torch.stack([episode_return(self.mdp, best, self.spec.horizon),
                                episode_return(self.mdp, uniform, self.spec.horizon)])

        self.g_best, self.g_uniform = cached("quality_reference_G", (self.spec.to_dict(), self.thetas),
                                             reference_returns, cache_dir=cache_dir)

    def returns(self, policy: TypeConditionedPolicy) -> torch.Tensor:
        """G_theta(psi(., theta)) at every test type, (K,) float64."""
        tables = policy.action_table(self.thetas).cpu()
        return episode_return(self.mdp, tables, self.spec.horizon)

    def scores(self, policy: TypeConditionedPolicy) -> torch.Tensor:
        """The normalised total reward at every test type, (K,)."""
        return (self.returns(policy) - self.g_uniform) / (self.g_best - self.g_uniform)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--modes", nargs="+", default=["qstar", "td"], choices=["qstar", "td"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (1: fastest on the shared 2-core machine)")
    parser.add_argument("--checkpoint-dir", type=Path, default=None)
    parser.add_argument("--no-pools", action="store_true", help="skip the AdaptPool references")
    budget = parser.add_argument_group("budget (default: the trainer's defaults)")
    for name, kind in (("total-frames", int), ("updates-per-batch", int), ("minibatch-size", int), ("lr", float),
                       ("lr-final", float)):
        budget.add_argument(f"--{name}", type=kind, default=None)
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in (("total_frames", args.total_frames), ("updates_per_batch", args.updates_per_batch),
                                   ("minibatch_size", args.minibatch_size), ("lr", args.lr),
                                   ("lr_final", args.lr_final)) if v is not None}

    from rp_torchrl.policies import PoolPolicy
    from rp_torchrl.training import AdaptDQNTrainer

    torch.set_num_threads(args.threads)
    cache_dir = default_cache_dir()
    scorer = QualityScorer(cache_dir=cache_dir)
    rows, table_times = [], []
    for mode in args.modes:
        for seed in args.seeds:
            trainer = AdaptDQNTrainer(target=mode, seed=seed, cache_dir=cache_dir, num_threads=args.threads,
                                      **overrides)
            load_before = os.getloadavg()[0]
            t0, cpu0 = time.perf_counter(), time.process_time()
            policy = trainer.train()
            train_s, cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
            # CPU seconds of this process: about the wall time of an idle core when training runs one thread
            load = (f"{cpu_s:.1f} CPU s; load {load_before:.2f} -> {os.getloadavg()[0]:.2f} "
                    f"(1-min average, {os.cpu_count()} cores)")
            if args.checkpoint_dir is not None:
                trainer.save_checkpoint(args.checkpoint_dir / f"adapt_dqn_{mode}_seed{seed}.pt")
            rows.append((f"AdaptDQN ({mode}) seed {seed}", scorer.scores(policy), train_s,
                         f"{trainer.total_frames / 1e6:.1f}M env steps, "
                         f"{trainer.num_batches * trainer.updates_per_batch} Adam steps of {trainer.minibatch_size}, "
                         f"lr {trainer.lr:g} -> {trainer.lr_final:g}; {load}"))
            print(f"{rows[-1][0]}: mean {float(rows[-1][1].mean()):.4f}, min {float(rows[-1][1].min()):.4f}, "
                  f"{train_s:.1f} s; {rows[-1][3]}", flush=True)
            # what an evaluator pays per episode: the tables of 10 runs x 441 types
            thetas = scorer.thetas.repeat(10, 1) + 1e-3 * torch.rand(10 * len(scorer.thetas), 2) - 5e-4
            t0 = time.perf_counter()
            policy.action_table(thetas.clamp(-1, 1))
            table_times.append(time.perf_counter() - t0)
    if not args.no_pools:
        for eps in (0.25, 1.0):
            s = scorer.scores(PoolPolicy.from_grid(eps, cache_dir=cache_dir))
            rows.append((f"AdaptPool_{eps:g}", s, None, ""))

    print(f"normalised total reward over Theta_0.1 ({len(scorer.thetas)} types), true theta supplied")
    print(f"{'policy':<20} {'mean':>8} {'min':>8} {'argmin theta':>16} {'train s':>9}  notes")
    for name, s, train_s, note in rows:
        worst = scorer.thetas[int(s.argmin())].tolist()
        t = f"{train_s:9.1f}" if train_s is not None else f"{'-':>9}"
        where = str([round(v, 2) for v in worst])
        print(f"{name:<20} {float(s.mean()):8.4f} {float(s.min()):8.4f} {where:>16} {t}  {note}")
    if table_times:
        print(f"AdaptDQNPolicy.action_table of 4410 types (Theta_0.1 x 10, jittered by 5e-4; 625 states each): "
              f"{min(table_times):.2f} s (best of {len(table_times)} calls)")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} torch thread(s), load average "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())} at the end")


if __name__ == "__main__":
    main()
