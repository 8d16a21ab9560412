"""How long the exact model takes on the whole test grid Theta_0.1 (441 types).

Prints, measured in this run: x's soft-Bellman policies, y's best responses (policy
iteration), their J and G; and, side by side on the same systems, the block-banded policy
evaluation against a dense 625 x 625 LU solve (the ratio is the point of the factorisation).

    python benchmarks/solve_grid.py [--threads N] [--step 0.1] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import torch

from rp_torchrl.game import (GameSpec, best_response, discounted_return, episode_return, gathering_mdp,
                             policy_probs, soft_bellman_policy, theta_grid)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def dense_policy_evaluation(mdp, policy):
    """Reference: build the dense (I - gamma P_pi) and LU-solve it (what the factorisation avoids)."""
    pi = policy_probs(policy, mdp.num_actions)
    A = mdp.agent_blocks(pi)  # (B, x, y, y')
    B, C = A.shape[0], A.shape[1]
    P_pi = torch.einsum("bxz,bxyw->bxyzw", mdp.partner_kernel, A).reshape(B, C * C, C * C)
    eye = torch.eye(C * C, dtype=P_pi.dtype)
    # One thread: MKL's multithreaded batched LU of 625 x 625 float64 systems fails here
    # ("Parameter 6 was incorrect on entry to DLASWP") and hangs.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return torch.linalg.solve(eye - mdp.gamma * P_pi, mdp.reward[..., None])[..., 0]
    finally:
        torch.set_num_threads(threads)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--step", type=float, default=0.1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dense-systems", type=int, default=32)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spec = GameSpec()
    thetas = theta_grid(args.step, device=args.device)
    print(f"grid Theta_{args.step}: {len(thetas)} types, device {args.device}, {args.threads} thread(s)")

    _, t_soft = timed(lambda: soft_bellman_policy(thetas, spec))
    mdp, t_mdp = timed(lambda: gathering_mdp(thetas, spec))
    br, t_br = timed(lambda: best_response(mdp))
    _, t_J = timed(lambda: discounted_return(mdp, br.policy))
    _, t_G = timed(lambda: episode_return(mdp, br.policy, spec.horizon))
    total = t_soft + t_mdp + t_br + t_J + t_G
    print(f"  x's soft-Bellman policies      {t_soft:7.2f} s")
    print(f"  y's MDPs (factorised)          {t_mdp:7.2f} s")
    print(f"  best responses (PI, {br.iterations} steps)   {t_br:7.2f} s")
    print(f"  J of the best responses        {t_J:7.2f} s")
    print(f"  G of the best responses        {t_G:7.2f} s")
    print(f"  total                          {total:7.2f} s")

    n = min(args.dense_systems, len(thetas))
    sub = mdp.select(torch.arange(n, device=thetas.device))
    banded, t_band = timed(lambda: sub.solve(policy_probs(br.policy[:n], 5), sub.reward))
    dense, t_dense = timed(lambda: dense_policy_evaluation(sub, br.policy[:n]))
    err = (banded - dense).abs().max().item()
    print(f"policy evaluation of {n} systems: block-banded {t_band:.3f} s, dense LU {t_dense:.3f} s, "
          f"ratio {t_dense / t_band:.1f}x, max difference {err:.1e}")


if __name__ == "__main__":
    main()
