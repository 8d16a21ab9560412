"""The reference and the non-adaptive baselines of docs/game.md.

* Oracle / Rand: :class:`BestResponsePolicy`, the exact best response to whatever theta it is
  given. With the oracle inference (true theta) it is the Oracle; with a theta drawn uniformly
  per run (``RandomInference``) it is Rand.
* FixedMM / FixedBest: one best response, chosen among the candidates {pi*_theta : theta in
  Theta_0.1} by its worst-case or mean regret in J over the types Theta_0.1
  (:func:`fixed_candidate`), played as a one-point :class:`PoolPolicy` whatever theta_t says.

Source: the baselines of the experiments of Ghosh, Tschiatschek, Mahdavi and Singla, *Towards Deployment
of Robust AI Agents for Human-Machine Partnerships* (arXiv:1910.02330); FixedMM is the fixed policy of
the paper's max-min problem (its Eq. (3)).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..game.spec import GameSpec, check_theta, theta_grid
from ..game.tables import CRITERIA, best_responses, regret_picks, regret_table
from .base import TypeConditionedPolicy
from .pool import PoolPolicy


class BestResponsePolicy(TypeConditionedPolicy):
    """``psi(s, theta) = pi*_theta(s)``, solved exactly on demand and memoised per theta.

    Examples:
        >>> from tensordict import TensorDict
        >>> policy = BestResponsePolicy(GameSpec())
        >>> policy.action_table(theta_grid(1.0)).shape  # pi*_theta of 9 types, over the 625 joint states
        torch.Size([9, 625])
        >>> td = TensorDict(x_cell=torch.tensor([0, 0]), y_cell=torch.tensor([24, 24]),
        ...                 theta_t=torch.tensor([[1.0, -1.0], [-1.0, 1.0]]), batch_size=[2])
        >>> policy(td)["action"].tolist()  # from y's corner: up to fruit 1 (cell 4), left to fruit 2 (cell 20)
        [0, 1]
    """

    def __init__(self, spec: GameSpec | None = None, max_cached: int = 100_000, **keys):
        super().__init__(spec, **keys)
        self._tables: dict[bytes, torch.Tensor] = {}
        self.max_cached = max_cached

    def action_table(self, theta):
        device = theta.device if isinstance(theta, torch.Tensor) else torch.device("cpu")
        theta = check_theta(theta).to(torch.float64).reshape(-1, 2).cpu()  # solved and cached on the CPU
        keys = [row.numpy().tobytes() for row in theta]
        missing = [i for i, k in enumerate(keys) if k not in self._tables]
        if missing:
            solved = best_responses(theta[missing], self.spec).policy
            if len(self._tables) + len(missing) > self.max_cached:
                self._tables.clear()
            for i, table in zip(missing, solved):
                self._tables[keys[i]] = table
        return torch.stack([self._tables[k] for k in keys]).to(device)  # on the caller's device


@dataclass
class FixedChoice:
    """The outcome of choosing a fixed policy: which candidate, and its exact J-regrets over the types.

    Examples:
        >>> choice = fixed_candidate("minimax", GameSpec(horizon=20, gamma=0.9), candidate_step=1.0,
        ...                          type_step=1.0)  # FixedMM over the 9 types of Theta_1.0
        >>> choice.criterion, choice.index, choice.theta.tolist(), choice.table.shape
        ('minimax', 4, [0.0, 0.0], torch.Size([625]))
        >>> round(choice.worst_regret, 3), round(choice.mean_regret, 3)
        (3.78, 1.769)
    """

    index: int
    theta: torch.Tensor  # (2,) the candidate's type
    table: torch.Tensor  # (S,) its best response
    criterion: str
    worst_regret: float  # max over the types of its J-regret
    mean_regret: float  # mean over the types of its J-regret


def j_regret_table(candidates: torch.Tensor, types: torch.Tensor, spec: GameSpec, *, cache_dir=None,
                   progress=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Best responses of the candidates and the full ``regret[k, p] = J_k(pi*_k) - J_k(pi*_p)`` over the types."""
    cand = best_responses(candidates, spec, cache_dir=cache_dir).policy
    return cand, regret_table(cand, types, spec, "J", cache_dir=cache_dir, progress=progress)


def fixed_candidate(criterion: str, spec: GameSpec | None = None, *, candidate_step: float = 0.1,
                    type_step: float = 0.1, cache_dir=None, progress=None) -> FixedChoice:
    """FixedMM (``criterion="minimax"``: least worst-case regret) or FixedBest (``"mean"``: least
    mean regret), over the candidates Theta_candidate_step and the types Theta_type_step.
    Scores within 1e-9 of the best tie and the lowest grid index wins (docs/game.md). The pick is that
    of the full J-regret table, found by branch and bound (:func:`~rp_torchrl.game.tables.regret_picks`);
    both criteria are picked, and cached, together."""
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}; got {criterion!r}")
    spec = spec if spec is not None else GameSpec()
    candidates, types = theta_grid(candidate_step, name="candidate_step"), theta_grid(type_step, name="type_step")
    solved = best_responses(candidates, spec, cache_dir=cache_dir)
    optimal = solved if torch.equal(candidates, types) else None  # the paper's case: one grid, solved once
    pick = regret_picks(solved.policy, types, spec, criteria=CRITERIA, cache_dir=cache_dir, progress=progress,
                        optimal=optimal)[criterion]
    return FixedChoice(pick.index, candidates[pick.index], solved.policy[pick.index], criterion, pick.worst, pick.mean)


def fixed_policy(criterion: str, spec: GameSpec | None = None, *, candidate_step: float = 0.1, type_step: float = 0.1,
                 cache_dir=None, **keys) -> PoolPolicy:
    """FixedMM / FixedBest as a policy: a one-point pool that ignores theta_t."""
    spec = spec if spec is not None else GameSpec()
    choice = fixed_candidate(criterion, spec, candidate_step=candidate_step, type_step=type_step, cache_dir=cache_dir)
    policy = PoolPolicy(choice.theta[None], choice.table[None], spec, **keys)
    policy.choice = choice
    return policy
