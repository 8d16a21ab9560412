"""Why a point estimate fails where x hides part of its type, and the posterior does not.

For one test type, feeds the same sampled episodes of x to the paper's MCE-IRL and to the
Bayesian posterior (Theta_0.1 grid) and prints, at episodes 1, 10, 100, 1000 (the estimate used
in that episode): MCE-IRL's theta_e and the G-regret at the true type of AdaptPool_0.25's pick
(the pool point nearest theta_e); the posterior's mass (heaviest grid points, credible-set size,
mass per theta_2 value on the posterior's theta_1 row) and the G-regret of adaptpool_risk's pick.
Regrets come from the exact G-regret table of adaptpool_risk (rows: Theta_0.1, columns: pool).

    python benchmarks/posterior_at_type.py --theta 1.0 -0.5 --runs 10 --episodes 1000
"""

from __future__ import annotations

import argparse

import torch

from rp_torchrl.game import GameSpec, gathering_mdp, policy_probs, soft_bellman_policy
from rp_torchrl.game.sampling import PartnerSampler
from rp_torchrl.files import default_cache_dir
from rp_torchrl.inference import BayesInference, MCEIRLInference
from rp_torchrl.policies import RiskPoolPolicy, credible_order, nearest_grid_index


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--theta", type=float, nargs=2, required=True)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--cache", default=str(default_cache_dir()),
                        help="cache of the regret table (RP_TORCHRL_CACHE)")
    parser.add_argument("--show", type=int, nargs="*", default=[1, 10, 100, 1000])
    args = parser.parse_args()
    torch.set_num_threads(1)

    spec = GameSpec()
    risk = RiskPoolPolicy.from_grids(grid_step=0.1, eps=0.25, spec=spec, cache_dir=args.cache)
    grid, pool, regret = risk.grid, risk.points, risk.regret
    true = torch.tensor(args.theta, dtype=torch.float64)
    k_true = int(nearest_grid_index(true[None], grid))
    R, E = args.runs, args.episodes
    mce, bayes = MCEIRLInference(spec), BayesInference(spec, grid_step=0.1)
    everyone = torch.ones(R, dtype=torch.bool)
    states = {m: m.new_partner(m.init_state(R), everyone, true.expand(R, 2)) for m in (mce, bayes)}
    sampler = PartnerSampler(soft_bellman_policy(true[None], spec).policy, spec)
    generator = torch.Generator().manual_seed(args.seed)
    print(f"theta_test = {true.tolist()} (grid index {k_true}); {R} runs, seed {args.seed}")
    print(f"best pool candidate at the true type: {pool[int(regret[k_true].argmin())].tolist()} "
          f"(G-regret {float(regret[k_true].min()):.3f})")
    for e in range(1, E + 1):
        if e in args.show:
            report(e, mce.estimate(states[mce]), bayes.posterior(states[bayes]), grid, pool, regret, risk, k_true)
        cells, actions = sampler.sample(torch.zeros(R, dtype=torch.long), generator)
        for m in (mce, bayes):
            s = m.start_episode(states[m], everyone)
            s = m.observe_episode(s, cells, actions)
            states[m] = m.end_episode(s, everyone)


def steps_on_fruits(table: torch.Tensor, true: torch.Tensor, spec: GameSpec) -> list[float]:
    """Expected number of the episode's steps that y spends on each fruit cell, playing ``table`` at type ``true``."""
    mdp = gathering_mdp(true[None], spec)
    pi, d = policy_probs(table[None], 5), mdp.start.to(torch.float64)
    occupancy = torch.zeros_like(d)
    for _ in range(spec.horizon):
        occupancy += d
        d = mdp.propagate(d, pi)
    y_cells = occupancy.reshape(spec.num_cells, spec.num_cells).sum(0)  # s = x * C + y
    return [round(float(y_cells[c]), 1) for c in spec.fruit_cells]


def report(e, theta_mce, posterior, grid, pool, regret, risk, k_true) -> None:
    pool_pick = nearest_grid_index(theta_mce, pool)
    mean = posterior @ grid
    mean_pick = nearest_grid_index(mean, pool)
    risk_pick = risk.pick(posterior)
    expected = posterior @ regret  # (R, P) posterior-expected regret of every candidate
    order, size = credible_order(posterior, 0.99)
    rows = torch.arange(len(posterior))
    print(f"\n-- episode {e}")
    print(f"MCE-IRL theta_e (mean over runs) {theta_mce.mean(0).tolist()}, AdaptPool_0.25 picks "
          f"{sorted({tuple(pool[j].tolist()) for j in pool_pick})}; G-regret at the true type: "
          f"mean {float(regret[k_true, pool_pick].mean()):.3f}, max {float(regret[k_true, pool_pick].max()):.3f}")
    print(f"posterior mean (mean over runs) {mean.mean(0).tolist()}, AdaptPool_0.25 on it: G-regret mean "
          f"{float(regret[k_true, mean_pick].mean()):.3f}, max {float(regret[k_true, mean_pick].max()):.3f}")
    print(f"adaptpool_risk picks {sorted({tuple(pool[j].tolist()) for j in risk_pick})}: G-regret at the true type "
          f"mean {float(regret[k_true, risk_pick].mean()):.3f}, max {float(regret[k_true, risk_pick].max()):.3f}; "
          f"posterior-expected regret of its pick {float(expected[rows, risk_pick].mean()):.3f} vs of the "
          f"posterior-mean pick {float(expected[rows, mean_pick].mean()):.3f} and of MCE-IRL's pick "
          f"{float(expected[rows, pool_pick].mean()):.3f}")
    for name, j in (("AdaptPool_0.25 + MCE-IRL", int(pool_pick[0])), ("adaptpool_risk", int(risk_pick[0]))):
        print(f"run 0, {name} plays pi* of {tuple(pool[j].tolist())}: expected steps of y on fruit 1, fruit 2 at the "
              f"true type: {steps_on_fruits(risk.tables[j], grid[k_true], risk.spec)}")
    print(f"mass on the true grid point: mean {float(posterior[:, k_true].mean()):.4f}, "
          f"min {float(posterior[:, k_true].min()):.4f}; 0.99-credible set size: {size.tolist()}")
    w = posterior[0]
    top = torch.sort(w, descending=True, stable=True)
    print("run 0, heaviest grid points: " + ", ".join(f"{tuple(round(v, 1) for v in grid[k].tolist())}: {float(m):.4f}"
                                                    for m, k in zip(top.values[:6], top.indices[:6])))
    t1 = grid[top.indices[0], 0]
    row = (grid[:, 0] - t1).abs() < 1e-9
    print(f"run 0, mass on theta_1 = {float(t1):.1f}: {float(w[row].sum()):.4f}; by theta_2: "
          + " ".join(f"{float(g[1]):+.1f}:{float(m):.3f}" for g, m in zip(grid[row], w[row]) if m > 5e-4))
    print(f"run 0, G-regret of each candidate at the heaviest points (rows) — risk pick "
          f"{tuple(pool[risk_pick[0]].tolist())}: " + ", ".join(
              f"{tuple(round(v, 1) for v in grid[k].tolist())}: {float(regret[k, risk_pick[0]]):.2f}"
              for k in top.indices[:6]))


if __name__ == "__main__":
    main()
