"""The paper's theory checked on the gathering game (docs/theory.md).

Ghosh, Tschiatschek, Mahdavi, Singla, *Towards Deployment of Robust AI Agents for Human-Machine
Partnerships*, arXiv:1910.02330: the constants of Theorem 2 (:mod:`.constants`), its bound, the
appendix's Lemma 1 and their repaired forms (:mod:`.bound`), small MDPs on which the bound as stated fails
(:mod:`.proof`), and Theorem 1's instance (:mod:`.theorem1`). ``python -m rp_torchrl.theory`` writes
all of it to one JSON (:mod:`.summary`). Beyond the paper, :mod:`.two_point` bounds from below the
worst-case regret that any agent learning the type from x's actions must pay against a partner population
(``python -m rp_torchrl.theory.two_point``).
"""

from .bound import (Constants, check_grid, check_lemma, corrected_bound, eps_below_trivial, lemma_bound,
                    lemma_bound_sharp, sharp_bound, stated_bound, trivial_bound)
from .constants import (alpha_exact, alpha_on_grid, beta_on_grid, beta_supremum, influence, reward_range,
                        two_agent_kernel)
from .proof import reward_only_instance, search

__all__ = [
    "Constants", "check_grid", "check_lemma", "corrected_bound", "eps_below_trivial", "lemma_bound",
    "lemma_bound_sharp", "sharp_bound", "stated_bound", "trivial_bound",
    "alpha_exact", "alpha_on_grid", "beta_on_grid", "beta_supremum", "influence", "reward_range", "two_agent_kernel",
    "reward_only_instance", "search",
]
