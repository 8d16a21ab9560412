"""Inference error of MCE-IRL and of the Bayesian posterior over the test types (docs/game.md).

For every theta_test in Theta_step (default Theta_0.1, 441 types) and R independent runs, x
plays E episodes (sampled on its own: x ignores y); both modules see the same episodes. For
episode e, theta_e is the estimate used during episode e (theta_1 is the prior, (0, 0) for
both). Printed per module and reported episode:

* avg error: mean over types of the run-mean of ``|theta_e - theta_test|_2``;
* worst error: max over types of that run-mean (docs/game.md's worst case), and the type;
* avg / worst policy distance: the same for the occupancy-weighted total variation between
  x's policies under theta_e and theta_test (``evaluation.partner_policy_distance``), which
  shows how far the estimate is in behaviour where theta is not identifiable.

    python benchmarks/inference_error.py                       # the paper's protocol: 441 x 10 x 1000
    python benchmarks/inference_error.py --step 0.5 --runs 2 --episodes 100   # a quick look
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rp_torchrl.game import GameSpec, theta_grid  # noqa: E402
from rp_torchrl.inference import BayesInference, MCEIRLInference  # noqa: E402
from rp_torchrl.inference.evaluation import inference_error, partner_policy_distance, simulate_inference  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--step", type=float, default=0.1, help="test grid Theta_step (default 0.1: 441 types)")
    p.add_argument("--runs", type=int, default=10, help="independent runs per type")
    p.add_argument("--episodes", type=int, default=1000, help="episodes per run")
    p.add_argument("--report", type=int, nargs="+", default=[1, 2, 10, 100, 1000], help="episodes to report")
    p.add_argument("--eta", type=float, default=0.001, help="MCE-IRL step size")
    p.add_argument("--bayes-step", type=float, default=0.1, help="grid of the Bayesian posterior")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: on a shared 2-core machine OpenMP spin-waits made 2 threads slower)")
    p.add_argument("--rows-per-chunk", type=int, default=20_000, help="episodes sampled per batched call")
    p.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = p.parse_args(argv)
    if args.runs < 1 or args.episodes < 1:
        p.error("--runs and --episodes must be >= 1")
    bad = [e for e in args.report if not 1 <= e <= args.episodes]
    if bad:
        p.error(f"--report episodes must lie in 1..{args.episodes}; got {bad}")
    return args


def summarise(est: torch.Tensor, theta: torch.Tensor, runs: int, episodes: list[int], spec: GameSpec) -> list[dict]:
    """Per reported episode: average and worst case over types of the run-mean error and policy distance."""
    n_types = theta.shape[0] // runs
    types = theta.view(n_types, runs, 2)[:, 0]
    rows = []
    for e in episodes:
        theta_e = est[:, e - 1]
        error = inference_error(theta_e, theta).view(n_types, runs).mean(1)
        distance = partner_policy_distance(theta_e, theta, spec).view(n_types, runs).mean(1)
        worst = int(error.argmax())
        rows.append(dict(episode=e, avg_error=error.mean().item(), worst_error=error[worst].item(),
                         worst_type=[round(v, 2) for v in types[worst].tolist()],
                         avg_policy_distance=distance.mean().item(), worst_policy_distance=distance.max().item()))
    return rows


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    spec = GameSpec()
    types = theta_grid(args.step, name="--step")
    theta = types.repeat_interleave(args.runs, 0)  # row = type * runs + run
    modules = {"MCE-IRL": MCEIRLInference(spec, eta=args.eta),
               "Bayes (mean, episode)": BayesInference(spec, grid_step=args.bayes_step, update_every="episode",
                                                       emit="mean")}
    print(f"{len(types)} types x {args.runs} runs = {len(theta)} partners, {args.episodes} episodes, "
          f"torch {torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}",
          flush=True)

    start = time.perf_counter()

    def progress(e: int) -> None:
        if e % 50 == 0 or e == args.episodes:
            print(f"  episode {e}/{args.episodes}  {time.perf_counter() - start:.0f} s", flush=True)

    est = simulate_inference(modules, theta, args.episodes, spec, generator=torch.Generator().manual_seed(args.seed),
                             rows_per_chunk=args.rows_per_chunk, progress=progress)
    simulate_s = time.perf_counter() - start
    tables = {name: summarise(v, theta, args.runs, args.report, spec) for name, v in est.items()}
    total_s = time.perf_counter() - start

    for name, rows in tables.items():
        print(f"\n{name}")
        print("| episode | avg error | worst error (type) | avg policy dist | worst policy dist |")
        print("| ---: | ---: | ---: | ---: | ---: |")
        for r in rows:
            print(f"| {r['episode']} | {r['avg_error']:.3f} | {r['worst_error']:.3f} {tuple(r['worst_type'])} "
                  f"| {r['avg_policy_distance']:.4f} | {r['worst_policy_distance']:.4f} |")
    print(f"\nwall time: {total_s:.0f} s ({simulate_s:.0f} s simulating and inferring, the rest summarising)")
    if args.json is not None:
        args.json.write_text(json.dumps(dict(args={k: str(v) for k, v in vars(args).items()}, tables=tables,
                                             simulate_s=simulate_s, total_s=total_s), indent=2))


if __name__ == "__main__":
    main()
