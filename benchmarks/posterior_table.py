"""The table and the figure of docs/posterior.md from the paper-protocol run folders.

Each row is one `python train.py ... eval=paper` run folder (summary.json, results.npz); the AdaptDQN
rows are scored at the log-spaced episodes (`eval.score_episodes=log`, episodes 1, 10, 100, 1000 among them):

    python benchmarks/posterior_table.py outputs/posterior   # prints the table, writes the figure
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


from rp_torchrl.evaluation import ProtocolResults
from rp_torchrl.evaluation.figures import heatmap_figure, save_figure

ROWS = [  # (run folder name, row label)
    ("adaptpool_risk", "adaptpool_risk (Bayes posterior)"),
    ("adaptpool_minimax", "adaptpool_minimax (Bayes posterior, 0.99 credible set)"),
    ("adaptpool_0.25_mce_irl", "AdaptPool_0.25 + MCE-IRL"),
    ("adaptpool_0.25_bayes", "AdaptPool_0.25 + Bayes posterior mean"),
    ("adaptpool_0.25_oracle", "AdaptPool_0.25 + true theta (reference)"),
    ("adaptdqn_mce_irl", "AdaptDQN + MCE-IRL"),
    ("adaptdqn_bayes", "AdaptDQN + Bayes posterior mean"),
    ("fixedmm", "FixedMM"),
    ("fixedbest", "FixedBest"),
    ("rand", "Rand"),
]
EPISODES = ("1", "10", "100", "1000")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("--figure", type=Path, default=Path("docs/figures/posterior_regret_heatmaps.png"))
    args = parser.parse_args()
    print("| algorithm | " + " | ".join(f"worst regret ep {e}" for e in EPISODES) + " | "
          + " | ".join(f"mean regret ep {e}" for e in EPISODES) + " | wall time |")
    print("| --- | " + " | ".join("---:" for _ in range(2 * len(EPISODES) + 1)) + " |")
    for folder, label in ROWS:
        path = args.runs / folder / "summary.json"
        if not path.exists():
            print(f"| {label} | " + " | ".join("(not run)" for _ in range(2 * len(EPISODES) + 1)) + " |")
            continue
        s = json.loads(path.read_text())
        assert (s["types"], s["runs"], s["episodes"], s["mode"]) == (441, 10, 1000, "exact"), (folder, s)
        at = s["at_episode"]
        time = f"{s['wall_time_s'] / 60:.0f} min"
        if s.get("scored_episodes", s["episodes"]) < s["episodes"]:
            time += f" ({s['scored_episodes']} episodes scored)"
        print(f"| {label} | " + " | ".join(f"{at[e]['regret_worst']:.2f}" for e in EPISODES) + " | "
              + " | ".join(f"{at[e]['regret_avg']:.2f}" for e in EPISODES) + f" | {time} |")
    runs = {"AdaptPool_0.25 + MCE-IRL": ProtocolResults.load(args.runs / "adaptpool_0.25_mce_irl"),
            "adaptpool_risk (Bayes posterior)": ProtocolResults.load(args.runs / "adaptpool_risk")}
    for name, res in runs.items():
        per_type = res.regret[:, :, -1].mean(1)
        k = int(per_type.argmax())
        print(f"{name}: worst type at episode 1000 {res.types[k].tolist()}, regret {float(per_type[k]):.2f}")
    fig = heatmap_figure(runs, "regret", episode=1000)
    save_figure(fig, args.figure.with_suffix(""))  # PNG (200 dpi) and PDF, written atomically
    print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
