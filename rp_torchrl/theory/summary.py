"""Everything ``python -m rp_torchrl.theory`` measures, as one JSON-ready dict (fields: docs/theory.md).

Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330: the constants of Theorem 2 on the game
(:mod:`.constants`), Theorem 2 on every ordered pair of a grid of types and the appendix's Lemma 1 on
chosen pairs (:mod:`.bound`), the search of small MDPs for failures of the stated bound
(:mod:`.proof`), and Theorem 1's instance (:mod:`.theorem1`).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import torch

from ..game import GameSpec, theta_grid
from ..game.tables import best_responses, optimal_values, value_table
from . import constants as K
from .bound import Constants, check_grid, check_lemma, lemma_pairs
from .figures import plot_bound, plot_theorem1
from .proof import describe, reward_only_instance, search
from .theorem1 import summary as theorem1_summary

log = logging.getLogger(__name__)


def compute_constants(spec: GameSpec, thetas: torch.Tensor, *, beta_starts: int = 6, random_starts: int = 6,
                      seed: int = 0) -> dict:
    """Section 4.2's constants on the game: reward range and shift, r_max, alpha, beta, I_x.

    beta's optimiser starts from the ``beta_starts`` grid pairs of largest KL ratio (two cells each) and
    from ``random_starts`` uniform pairs of Theta (at their cell of largest ratio).
    """
    full, grid = K.reward_range(spec), K.reward_range(spec, thetas)
    policies = K.partner_policies(thetas, spec)
    alpha_grid = K.alpha_on_grid(thetas, spec, full.r_max)
    beta_grid = K.beta_on_grid(thetas, spec, policies)
    starts = K.top_grid_starts(thetas, spec, count=beta_starts, policies=policies)
    starts += K.random_starts(spec, count=random_starts, generator=torch.Generator().manual_seed(seed))
    beta_sup = K.beta_supremum(spec, starts)
    if beta_sup.value < beta_grid.value:  # the optimiser starts at grid pairs: it cannot end below them
        raise RuntimeError(f"beta's optimiser ended below the grid value ({beta_sup.value} < {beta_grid.value})")
    beta_fine = K.beta_fine_search(spec, beta_sup)
    infl = K.influence(spec)
    return {"reward_low": full.low, "reward_high": full.high, "reward_shift": full.shift, "r_max": full.r_max,
            "reward_low_grid": grid.low, "reward_high_grid": grid.high,
            "alpha": K.alpha_exact(spec, full.r_max), "alpha_grid": alpha_grid.value,
            "alpha_grid_pair": _pair(alpha_grid),
            "beta": beta_sup.value, "beta_pair": _pair(beta_sup), "beta_grid": beta_grid.value,
            "beta_grid_pair": _pair(beta_grid), "beta_fine": beta_fine.value, "beta_fine_pair": _pair(beta_fine),
            "beta_starts": len(starts),
            "influence_l1": infl.l1, "influence_tv": infl.tv,
            "influence_where": {"state": infl.state, "x_cell": infl.state // spec.num_cells,
                                "y_cell": infl.state % spec.num_cells, "y_action": infl.action,
                                "x_actions": list(infl.partner_actions)},
            "influence_paper_range_holds": infl.l1 <= 1.0, "gamma": spec.gamma}


def compute(spec: GameSpec, *, grid_step: float = 0.1, cache_dir=None, lemma_count: int = 300,
            search_count: int = 2000, seed: int = 0, beta_starts: int = 6, random_starts: int = 6,
            figures: Path | None = None) -> dict:
    """The whole of theory.json: constants, the bound on every pair of Theta_grid_step, the Lemma on
    ``lemma_count`` pairs, the small-MDP search (``search_count`` families per cell) and Theorem 1;
    with ``figures``, theory_theorem1 and theory_bound (.png, .pdf) are written there."""
    thetas = theta_grid(grid_step)
    log.info("constants on Theta_%g (%d types)", grid_step, len(thetas))
    consts = compute_constants(spec, thetas, beta_starts=beta_starts, random_starts=random_starts, seed=seed)
    c = Constants(consts["alpha"], consts["beta"], consts["influence_l1"], consts["r_max"], spec.gamma)
    log.info("best responses and the %d x %d J table", len(thetas), len(thetas))
    br = best_responses(thetas, spec, cache_dir=cache_dir)
    table = value_table(br.policy, thetas, spec, "J", cache_dir=cache_dir)  # (K, K): J_k(pi*_h)
    regret = optimal_values(thetas, spec, "J", cache_dir=cache_dir)[:, None] - table
    bound = check_grid(thetas, regret, constants=c, spec=spec) | {"beta_used": "beta (the continuous supremum)"}
    if figures is not None:
        plot_bound(Path(figures) / "theory_bound", thetas, regret=regret, constants=c)
        plot_theorem1(Path(figures) / "theory_theorem1", spec.gamma)
    log.info("the Lemma on %d pairs", lemma_count)
    pairs = lemma_pairs(thetas, count=lemma_count, generator=torch.Generator().manual_seed(seed))
    lemma = check_lemma(thetas, pairs, best_policy=br.policy, best_value=br.v, spec=spec, r_max=c.r_max,
                        influence_l1=c.influence)
    log.info("searching small MDPs")
    found = search(count=search_count, seed=seed)
    proof = found | {
        "reward_only_instance": describe(reward_only_instance()),
        "lemma_applications_needed": 2, "lemma_applications_in_paper": 1}
    return {"game": spec.to_dict(), "grid": {"step": grid_step, "types": len(thetas), "seed": seed},
            "constants": consts, "bound": bound, "lemma": lemma | {"seed": seed}, "proof": proof,
            "theorem1": theorem1_summary(spec.gamma)}


def _pair(m: K.PairMax) -> dict:
    return {"theta": list(m.theta), "theta_prime": list(m.theta_prime), "state": m.state}


def finite(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN or inf)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj
