"""Regret of agent y's policies against partners beyond the inference's model (docs/partners.md).

For each partner population (x's true policy tables: rp_torchrl.game.partners) and each agent (a
policy with its inference module), the exact protocol (:func:`rp_torchrl.evaluation.run_protocol`: the
inference runs through every episode, the reported episodes are scored, a switching partner per segment),
the regret measured against the best response to x's *true* table.
Printed (and written as JSON): the worst case over the test types and the mean of the run-mean regret
at the chosen episodes.

    python benchmarks/partners.py                                  # reduced: Theta_0.5 x 3 runs x 100 episodes
    python benchmarks/partners.py --type-step 0.1 --runs 10 --episodes 1000 --out outputs/partners_paper.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rp_torchrl.evaluation import EvalConfig, run_protocol  # noqa: E402
from rp_torchrl.game import GameSpec  # noqa: E402
from rp_torchrl.game.partners import (EpsilonOptimalPartner, OffGridPartner, SoftBellmanPartner,  # noqa: E402
                                      SwitchingPartner)
from rp_torchrl.files import default_cache_dir  # noqa: E402
from rp_torchrl.inference import BayesInference, FixedInference, MCEIRLInference, OracleInference  # noqa: E402
from rp_torchrl.inference.bayes_tau import BayesTauInference  # noqa: E402
from rp_torchrl.policies import BestResponsePolicy, PoolPolicy  # noqa: E402
from rp_torchrl.policies.baselines import fixed_policy  # noqa: E402
from rp_torchrl.policies.dqn import AdaptDQNPolicy  # noqa: E402
from rp_torchrl.policies.risk import RiskPoolPolicy  # noqa: E402
from rp_torchrl.report import bootstrap_over_runs  # noqa: E402


def populations(switch_episode: int) -> dict:
    """The partner populations of the table: the model itself, then x beyond it."""
    return {
        "model (tau 1)": SoftBellmanPartner(),
        "tau 0.1": SoftBellmanPartner(tau=0.1), "tau 0.3": SoftBellmanPartner(tau=0.3),
        "tau 3": SoftBellmanPartner(tau=3.0), "tau 10": SoftBellmanPartner(tau=10.0),
        "eps 0.1": EpsilonOptimalPartner(epsilon=0.1), "eps 0.3": EpsilonOptimalPartner(epsilon=0.3),
        "off-grid": OffGridPartner(seed=0),
        f"switch at {switch_episode}": SwitchingPartner(switch_episode=switch_episode, seed=0),
    }


def agents(spec: GameSpec, cache_dir, hazard: float, adaptdqn: Path | None = None) -> dict:
    """name -> (policy, a function making its inference module); ``adaptdqn``: a trained network's checkpoint
    (e.g. the README sweep's), played with MCE-IRL as in the paper."""
    risk = RiskPoolPolicy.from_grids(grid_step=0.1, eps=0.25, spec=spec, cache_dir=cache_dir)
    dqn = {} if adaptdqn is None else {
        "AdaptDQN + MCE-IRL": (AdaptDQNPolicy.from_checkpoint(adaptdqn, spec), lambda: MCEIRLInference(spec))}
    return {
        **dqn,
        "FixedBest": (fixed_policy("mean", spec, cache_dir=cache_dir), lambda: FixedInference(spec)),
        "AdaptPool_0.25 + MCE-IRL": (PoolPolicy.from_grid(0.25, spec, cache_dir=cache_dir),
                                     lambda: MCEIRLInference(spec)),
        "adaptpool_risk + bayes": (risk, lambda: BayesInference(spec)),
        "adaptpool_risk + bayes_tau": (risk, lambda: BayesTauInference(spec)),
        HAZARD_AGENT.format(hazard=hazard): (risk, lambda: BayesTauInference(spec, hazard=hazard)),
        "Oracle (true theta, model's pi*)": (BestResponsePolicy(spec), lambda: OracleInference(spec)),
    }


HAZARD_AGENT = "adaptpool_risk + bayes_tau (hazard {hazard})"  # forgets: run on the switching population only


def regret_figures(regret: torch.Tensor, episodes: list[int], n_resamples: int = 9999) -> dict:
    """Worst case over types and mean of the run-mean regret (K, R, E) at the given 1-based episodes, each with
    the report's 95% percentile-bootstrap interval over runs (:func:`rp_torchrl.report.bootstrap_over_runs`)."""
    blocks = regret[:, :, [e - 1 for e in episodes]].permute(2, 0, 1).numpy()  # (episodes, K, R)
    estimates = bootstrap_over_runs(blocks, n_resamples=n_resamples)
    worst_type = blocks.mean(-1).argmax(-1)  # (episodes,) the test type of the worst run-mean regret
    return {str(e): {"worst": est["max"].point, "worst_ci": [est["max"].low, est["max"].high],
                     "mean": est["mean"].point, "mean_ci": [est["mean"].low, est["mean"].high],
                     "worst_type": int(k)}
            for e, est, k in zip(episodes, estimates, worst_type)}


def markdown(results: dict, episode: int) -> str:
    """One table: agents by populations, ``worst / mean`` regret at ``episode``."""
    names = list(dict.fromkeys(name for r in results.values() for name in r))  # every agent, first-seen order
    lines = [f"| agent (episode {episode}: worst [95% CI] / mean [95% CI]) | " + " | ".join(results) + " |",
             "| --- |" + " ---: |" * len(results)]

    def cell(v: dict) -> str:
        (wl, wh), (ml, mh) = v["worst_ci"], v["mean_ci"]
        return f"{v['worst']:.1f} [{wl:.1f}, {wh:.1f}] / {v['mean']:.1f} [{ml:.1f}, {mh:.1f}]"

    for agent in names:
        cells = [cell(r[agent][str(episode)]) if agent in r else "not run" for r in results.values()]
        lines.append(f"| {agent} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--type-step", type=float, default=0.5)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--report", type=int, nargs="+", default=[10, 100], help="episodes to report")
    parser.add_argument("--switch-episode", type=int, default=50)
    parser.add_argument("--hazard", type=float, default=0.05, help="bayes_tau's forgetting rate (one agent)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("outputs/partners.json"))
    parser.add_argument("--populations", nargs="+", default=None,
                        help="run only these populations (their labels, e.g. 'tau 0.1' 'off-grid'); default: all")
    parser.add_argument("--adaptdqn-checkpoint", type=Path, default=None,
                        help="a trained AdaptDQN checkpoint.pt: adds AdaptDQN + MCE-IRL to the agents")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spec, cache_dir = GameSpec(), default_cache_dir()
    started = time.perf_counter()
    table = agents(spec, cache_dir, args.hazard, args.adaptdqn_checkpoint)
    results = {}

    def write(seconds: float) -> None:
        """The figures so far, as JSON (rewritten after each population, so a long run keeps what it measured)."""
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"protocol": {"type_step": args.type_step, "runs": args.runs,
                                                "episodes": args.episodes, "seed": args.seed,
                                                "switch_episode": args.switch_episode, "hazard": args.hazard,
                                                "adaptdqn_checkpoint": str(args.adaptdqn_checkpoint)},
                                   "seconds": round(seconds, 1), "regret": results}, indent=2))
        tmp.replace(args.out)

    chosen = populations(args.switch_episode)
    unknown = set(args.populations or ()) - set(chosen)
    if unknown:
        parser.error(f"--populations: unknown {sorted(unknown)}; choose from {list(chosen)}")
    for label, partner in chosen.items():
        if args.populations and label not in args.populations:
            continue
        results[label] = {}
        for name, (policy, make_inference) in table.items():
            if name == HAZARD_AGENT.format(hazard=args.hazard) and not isinstance(partner, SwitchingPartner):
                continue  # forgetting is for partners that change type
            # only the reported episodes are scored: the inference runs through every episode either way
            protocol = EvalConfig(type_step=args.type_step, runs=args.runs, episodes=args.episodes,
                                  score_episodes=args.report)
            run_started = time.perf_counter()
            res = run_protocol(policy, make_inference(), spec, protocol, seed=args.seed, cache_dir=cache_dir,
                               partner=partner)
            results[label][name] = regret_figures(res.regret, args.report)
            print(f"{label:>16} | {name:<45} | " + " | ".join(
                f"ep {e}: {v['worst']:7.2f} / {v['mean']:6.2f}" for e, v in results[label][name].items())
                + f" | {time.perf_counter() - run_started:.0f} s", flush=True)
        write(time.perf_counter() - started)
    seconds = time.perf_counter() - started
    write(seconds)
    for e in args.report:
        print("\n" + markdown(results, e))
    print(f"\n{seconds:.0f} s; written to {args.out}")


if __name__ == "__main__":
    main()
