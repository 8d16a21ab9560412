"""Theorem 2's proof read critically: small MDPs on which the bound as stated fails.

Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330, appendix "Proof of Theorem 2". The proof
bounds ``|J_test(pi) - J_hat(pi)|`` for one policy by Lemma 1 (approximately-equivalent MDPs)
and stops there; the regret ``J_test(pi*_test) - J_test(pi*_hat)`` needs that Lemma for pi*_test
and for pi*_hat, plus ``J_hat(pi*_hat) >= J_hat(pi*_test)``, which doubles the reward term (see
docs/theory.md). This module finds two-type families on which Theorem 2 as stated fails while
:func:`~rp_torchrl.theory.bound.corrected_bound` and :func:`~rp_torchrl.theory.bound.sharp_bound` hold.

A family is a parametric MDP in the paper's sense with ``Theta = {0, 1}`` (so eps = 1 and the
smoothness constants are those of the one pair, both orders): a two-agent kernel
``T^{x,y}(s' | s, a, b)``, x's policies ``pi^x_theta(b | s)``, y's state rewards ``R_theta(s)``, and
y's MDP ``T_theta(s' | s, a) = sum_b pi^x_theta(b | s) T^{x,y}(s' | s, a, b)`` (Section 3.1).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..game import DenseMDP, best_response, discounted_return
from .bound import POSITIVE_REGRET_TOL, Constants, corrected_bound, sharp_bound, stated_bound

MODES = ("no_influence", "same_partner", "close_partner", "generic")


class Family(NamedTuple):
    """A batch of N two-type families with S states, y's A actions and x's B actions.

    Examples:
        >>> f = reward_only_instance(gamma=0.9, eta=0.05)  # N = 1, S = 3, A = B = 2
        >>> f.joint_kernel.shape, f.partner.shape, f.reward.shape, f.start.shape, f.gamma
        (torch.Size([1, 3, 2, 2, 3]), torch.Size([1, 2, 3, 2]), torch.Size([1, 2, 3]), torch.Size([1, 3]), 0.9)
        >>> family_regrets(f).round(decimals=6).tolist()  # gamma / (1 - gamma) and 2 eta gamma / (1 - gamma)
        [[9.0, 0.9]]
        >>> c = family_constants(f)
        >>> round(float(c.alpha), 6), float(c.beta), float(c.influence), float(c.r_max)
        (0.55, 0.0, 0.0, 1.0)
        >>> counts, _ = check_families(f)
        >>> counts["stated_failures"], counts["corrected_failures"], counts["sharp_failures"]
        (1, 0, 0)
    """

    joint_kernel: torch.Tensor  # (N, S, A, B, S) T^{x,y}(s' | s, a, b)
    partner: torch.Tensor  # (N, 2, S, B) pi^x_theta(b | s), theta = 0, 1
    reward: torch.Tensor  # (N, 2, S) R_theta(s)
    start: torch.Tensor  # (N, S) D_0
    gamma: float


def family_mdp(f: Family, theta: int) -> DenseMDP:
    """y's MDP M(theta) of each family: ``T_theta = sum_b pi^x_theta(b|s) T^{x,y}(.|s, a, b)``, batched."""
    kernel = torch.einsum("nsb,nsabt->nsat", f.partner[:, theta], f.joint_kernel)  # (N, S, A, S)
    return DenseMDP(kernel, f.reward[:, theta], f.start, f.gamma)


def family_constants(f: Family) -> Constants:
    """Theorem 2's constants of each family (tensors (N,)): with eps = |0 - 1| = 1, alpha is
    ``max_s |R_0 - R_1| / r_max`` after the shift by ``-min R``, beta the larger KL of the two orders,
    I_x the paper's L1 influence of ``T^{x,y}``."""
    low, high = f.reward.amin((1, 2)), f.reward.amax((1, 2))
    r_max = high - low  # (N,)
    alpha = (f.reward[:, 0] - f.reward[:, 1]).abs().amax(-1) / r_max
    p, q = f.partner[:, 0], f.partner[:, 1]  # (N, S, B)
    kl_pq = (p * (p.log() - q.log())).sum(-1).amax(-1)
    kl_qp = (q * (q.log() - p.log())).sum(-1).amax(-1)
    T = f.joint_kernel
    influence = (T[:, :, :, :, None] - T[:, :, :, None, :]).abs().sum(-1).flatten(1).amax(-1)  # (N,)
    return Constants(alpha, torch.maximum(kl_pq, kl_qp), influence, r_max, f.gamma)


def family_regrets(f: Family) -> torch.Tensor:
    """``regret[n, t] = J_t(pi*_t) - J_t(pi*_{1-t})`` of each family and test type t, exact, (N, 2)."""
    mdps = [family_mdp(f, t) for t in (0, 1)]
    policies = [best_response(m).policy for m in mdps]
    return torch.stack([discounted_return(mdps[t], policies[t]) - discounted_return(mdps[t], policies[1 - t])
                        for t in (0, 1)], -1)


def random_families(*, states: int, count: int, gamma: float, mode: str, generator: torch.Generator,
                    actions: int = 2, partner_actions: int = 2) -> Family:
    """``count`` random families: Dirichlet(0.5) kernel rows, Dirichlet(1) partner policies, rewards
    ``R_0 ~ U[0, 1]`` and ``R_1 = R_0 + U[-0.15, 0.15]``, start in state 0. ``mode`` (:data:`MODES`):
    ``no_influence``: T^{x,y} does not depend on b (I_x = 0); ``same_partner``: pi^x_1 = pi^x_0 (beta = 0);
    ``close_partner``: pi^x_1 = (1 - 1e-4) pi^x_0 + 1e-4 q (beta > 0, I_x > 0 but small transition term);
    ``generic``: independent partner policies."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
    S, A, B = states, actions, partner_actions
    T = _dirichlet(torch.full((S,), 0.5, dtype=torch.float64), (count, S, A, B), generator)
    if mode == "no_influence":
        T = T[:, :, :, :1].expand(count, S, A, B, S).contiguous()
    p0 = _dirichlet(torch.ones(B, dtype=torch.float64), (count, S), generator)
    q = _dirichlet(torch.ones(B, dtype=torch.float64), (count, S), generator)
    p1 = {"same_partner": p0, "close_partner": (1 - 1e-4) * p0 + 1e-4 * q}.get(mode, q)
    r0 = torch.rand(count, S, generator=generator, dtype=torch.float64)
    r1 = r0 + 0.3 * (torch.rand(count, S, generator=generator, dtype=torch.float64) - 0.5)
    start = torch.zeros(count, S, dtype=torch.float64)
    start[:, 0] = 1.0
    return Family(T, torch.stack([p0, p1], 1), torch.stack([r0, r1], 1), start, gamma)


def _dirichlet(concentration: torch.Tensor, shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    """Dirichlet samples of ``shape`` (torch's sampler takes no generator: it runs on a seed drawn from
    ``generator`` in a forked RNG state, so the global RNG is left as it was)."""
    seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return torch.distributions.Dirichlet(concentration).sample(shape)


def check_families(f: Family) -> tuple[dict, torch.Tensor]:
    """Regret against the stated, corrected and sharp bounds (eps = 1) for each family and test type:
    the counts, and regret / stated bound (N, 2) (> 1: Theorem 2 as stated fails)."""
    c = family_constants(f)
    regret = family_regrets(f)  # (N, 2)
    bounds = {name: fn(1.0, c)[:, None].expand_as(regret) for name, fn in
              (("stated", stated_bound), ("corrected", corrected_bound), ("sharp", sharp_bound))}
    out = {"pairs": regret.numel(), "positive": int((regret > POSITIVE_REGRET_TOL).sum())}
    for name, b in bounds.items():
        out[f"{name}_failures"] = int((regret > b + 1e-9).sum())
        out[f"{name}_max_ratio"] = float((regret / b).max())  # regret / bound: > 1 is a failure
    return out, regret / bounds["stated"]


def search(*, sizes: tuple[int, ...] = (2, 3, 4, 5), gammas: tuple[float, ...] = (0.5, 0.9, 0.99),
           modes: tuple[str, ...] = MODES, count: int = 2000, seed: int = 0) -> dict:
    """Random two-type families over every (states, gamma, mode) cell, ``count`` each; totals, the
    per-mode counts, and per mode the family of largest regret / stated bound (the clearest failure)."""
    generator = torch.Generator().manual_seed(seed)
    total = {"families": 0, "pairs": 0, "positive": 0, "stated_failures": 0, "corrected_failures": 0,
             "sharp_failures": 0, "stated_max_ratio": 0.0, "corrected_max_ratio": 0.0, "sharp_max_ratio": 0.0}
    per_mode = {m: {"stated_failures": 0, "corrected_failures": 0, "sharp_failures": 0, "stated_max_ratio": 0.0}
                for m in modes}
    worst: dict[str, dict] = {}  # per mode: the family of largest regret / stated bound
    for S in sizes:
        for gamma in gammas:
            for mode in modes:
                f = random_families(states=S, count=count, gamma=gamma, mode=mode, generator=generator)
                res, ratio = check_families(f)
                total["families"] += count
                for k in ("pairs", "positive", "stated_failures", "corrected_failures", "sharp_failures"):
                    total[k] += res[k]
                for k in ("stated_failures", "corrected_failures", "sharp_failures"):
                    per_mode[mode][k] += res[k]
                for k in ("stated_max_ratio", "corrected_max_ratio", "sharp_max_ratio"):
                    total[k] = max(total[k], res[k])
                n, t = divmod(int(ratio.argmax()), 2)
                if float(ratio[n, t]) > per_mode[mode]["stated_max_ratio"]:
                    per_mode[mode]["stated_max_ratio"] = float(ratio[n, t])
                    worst[mode] = describe(_select(f, n), test=t) | {"states": S}
    return {"seed": seed, "sizes": list(sizes), "gammas": list(gammas), "modes": list(modes),
            "count_per_cell": count, **total, "per_mode": per_mode, "worst": worst}


def _select(f: Family, n: int) -> Family:
    return Family(f.joint_kernel[n:n + 1], f.partner[n:n + 1], f.reward[n:n + 1], f.start[n:n + 1], f.gamma)


def describe(f: Family, *, test: int = 0) -> dict:
    """One family (N = 1) as plain numbers: its constants, the regret for test type ``test`` and the bounds."""
    c = family_constants(f)
    regret = float(family_regrets(f)[0, test])
    return {"gamma": f.gamma, "alpha": float(c.alpha[0]), "beta": float(c.beta[0]),
            "influence": float(c.influence[0]), "r_max": float(c.r_max[0]), "test_type": test, "regret": regret,
            "stated_bound": float(stated_bound(1.0, c)[0]), "corrected_bound": float(corrected_bound(1.0, c)[0]),
            "sharp_bound": float(sharp_bound(1.0, c)[0])}


def reward_only_instance(gamma: float = 0.9, eta: float = 0.05) -> Family:
    """A three-state family on which Theorem 2 as stated fails for every ``gamma > (1 + 2 eta) / 2``.

    States 0 (start), 1 and 2; from 0 y's action 0 leads to 1 and action 1 to 2, surely; 1 and 2 are
    absorbing. x has two actions that move nothing (I_x = 0) and plays uniformly for both types
    (beta = 0). Rewards ``R_0 = (1/2, 1, 0)``, ``R_1 = (1/2, 1/2 - eta, 1/2 + eta)``: r_max = 1 and
    ``alpha = 1/2 + eta``. pi*_1 goes to state 2, so ``J_0(pi*_0) - J_0(pi*_1) = gamma / (1 - gamma)``,
    while the stated bound is ``(1/2 + eta) / (1 - gamma)`` and the corrected one ``(1 + 2 eta) / (1 - gamma)``.
    """
    T = torch.zeros(1, 3, 2, 2, 3, dtype=torch.float64)  # (N, s, a, b, s')
    T[0, 0, 0, :, 1] = 1.0
    T[0, 0, 1, :, 2] = 1.0
    T[0, 1, :, :, 1] = 1.0
    T[0, 2, :, :, 2] = 1.0
    partner = torch.full((1, 2, 3, 2), 0.5, dtype=torch.float64)
    reward = torch.tensor([[[0.5, 1.0, 0.0], [0.5, 0.5 - eta, 0.5 + eta]]], dtype=torch.float64)
    start = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    return Family(T, partner, reward, start, gamma)
