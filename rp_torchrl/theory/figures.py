"""Figures of docs/theory.md (matplotlib, Agg): Theorem 1's regret against p, Theorem 2's bound against
the game's regrets. Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330, Theorems 1 and 2.

Each figure is written as ``<stem>.png`` (200 dpi) and ``<stem>.pdf``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

from .bound import POSITIVE_REGRET_TOL, Constants, sharp_bound, stated_bound, trivial_bound  # noqa: E402
from .constants import distances  # noqa: E402
from .theorem1 import regret_curve, summary  # noqa: E402


def _save(fig, stem: Path) -> list[Path]:
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for ext in (".png", ".pdf"):
        fig.savefig(stem.with_suffix(ext), dpi=200)
        out.append(stem.with_suffix(ext))
    plt.close(fig)
    return out


def plot_theorem1(stem: Path, gamma: float, r_max: float = 1.0) -> list[Path]:
    """Left: the regret of ``pi_p`` (``pi(a_1 | gold) = p``) for each type and its worst case, at ``gamma``.
    Right: the least worst-case regret of a fixed policy (p = 1/2) against gamma."""
    p = torch.linspace(0, 1, 401, dtype=torch.float64)
    regret = regret_curve(p, gamma, r_max)  # (P, 2)
    s = summary(gamma, r_max)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    ax.plot(p, regret[:, 0], label=r"$\theta_1$ (x plays $a_1$ in gold)")
    ax.plot(p, regret[:, 1], label=r"$\theta_2$ (x plays $a_2$ in gold)")
    ax.plot(p, regret.amax(-1), "k--", label=r"worst case over $\Theta$")
    ax.plot([s["minimax_p"]], [s["minimax_regret"]], "ko")
    ax.annotate(f"least worst case {s['minimax_regret']:.2f}\nat p = {s['minimax_p']:.2f}",
                (s["minimax_p"], s["minimax_regret"]), textcoords="offset points", xytext=(-40, -70),
                arrowprops={"arrowstyle": "->"})
    ax.set_xlabel(r"$p = \pi(a_1 \mid \mathrm{gold})$")
    ax.set_ylabel(r"regret $J_\theta(\pi^*_\theta) - J_\theta(\pi_p)$")
    ax.set_title(rf"Theorem 1 instance, $\gamma$ = {gamma}, $r_{{max}}$ = {r_max:g}")
    ax.legend(loc="lower center")
    gammas = torch.linspace(0.0, 0.995, 200, dtype=torch.float64)
    bx.plot(gammas, r_max / (1 - gammas) - r_max / (1 - gammas / 2), label=r"least worst-case regret ($p = 1/2$)")
    bx.plot(gammas, r_max / (1 - gammas), ":", label=r"$r_{max} / (1 - \gamma)$")
    bx.set_yscale("log")
    bx.set_xlabel(r"discount $\gamma$")
    bx.set_ylabel("regret")
    bx.set_title(r"unbounded as $\gamma \to 1$")
    bx.legend()
    return _save(fig, stem)


def plot_bound(stem: Path, thetas: torch.Tensor, *, regret: torch.Tensor, constants: Constants) -> list[Path]:
    """The exact J-regret of every ordered pair of the grid against eps = |theta_test - theta_hat|_2, with
    Theorem 2's bound as stated, the sharp repaired bound and the trivial bound ``r_max / (1 - gamma)``."""
    c = constants
    eps = distances(thetas, thetas).flatten()
    reg = regret.flatten()
    keep = reg > POSITIVE_REGRET_TOL
    fig, ax = plt.subplots(figsize=(6.5, 4.5), constrained_layout=True)
    ax.scatter(eps[keep], reg[keep], s=2, alpha=0.3, rasterized=True, label="exact regret of a pair (> 0)")
    e = torch.logspace(-7, torch.log10(eps.max()).item(), 200, dtype=torch.float64)
    ax.plot(e, stated_bound(e, c), "r-", label="Theorem 2 as stated")
    ax.plot(e, sharp_bound(e, c), "m--", label="repaired (sharp) bound")
    ax.axhline(trivial_bound(c), color="k", ls=":", label=r"trivial $r_{max} / (1 - \gamma)$")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(r"$\epsilon = \|\theta_{test} - \hat\theta\|_2$")
    ax.set_ylabel(r"regret $J_{test}(\pi^*_{test}) - J_{test}(\pi^*_{\hat\theta})$")
    ax.set_title(f"Theorem 2 on the game, {len(thetas)} types")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, stem)
