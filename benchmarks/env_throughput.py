"""Env steps per second of GatheringEnv, alone and in the full pipeline, at several batch sizes.

Measured side by side in one run: the bare env under TorchRL's ``rollout``, the env behind
ThetaTransform(MCE-IRL) with an AdaptPool policy, and the same pipeline stepped by hand with
``step_and_maybe_reset`` (what the rollout evaluation mode does).

    python benchmarks/env_throughput.py [--threads 1] [--steps 500] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import TransformedEnv

from rp_torchrl.envs import GatheringEnv, ThetaTransform
from rp_torchrl.game import GameSpec
from rp_torchrl.inference import MCEIRLInference
from rp_torchrl.policies import PoolPolicy


def steps_per_second(fn, frames: int) -> float:
    fn(frames // 10)  # warm-up
    start = time.perf_counter()
    fn(frames)
    return frames / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 64, 4096])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spec = GameSpec()
    policy = PoolPolicy.from_grid(0.25, spec).to(args.device)
    print(f"env steps per second ({args.threads} thread(s), device {args.device}, {args.steps}-step runs)")
    print(f"{'B':>6} {'bare rollout':>14} {'pipeline rollout':>18} {'pipeline loop':>15}")
    for B in args.batch:
        bare = GatheringEnv(spec, batch_size=B, seed=0, device=args.device)
        full = TransformedEnv(GatheringEnv(spec, batch_size=B, seed=0, device=args.device),
                              ThetaTransform(MCEIRLInference(spec)))

        def bare_rollout(frames):
            bare.rollout(max(1, frames // B), break_when_any_done=False)

        def full_rollout(frames):
            full.rollout(max(1, frames // B), policy, break_when_any_done=False)

        def full_loop(frames):
            td = full.reset()
            for _ in range(max(1, frames // B)):
                td = policy(td)
                _, td = full.step_and_maybe_reset(td)

        frames = B * args.steps
        rates = [steps_per_second(f, frames) for f in (bare_rollout, full_rollout, full_loop)]
        print(f"{B:>6} {rates[0]:>14,.0f} {rates[1]:>18,.0f} {rates[2]:>15,.0f}")


if __name__ == "__main__":
    main()
