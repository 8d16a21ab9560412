"""Pool policies that act on the whole posterior over the partner's type, not on a point estimate.

A point estimate can settle anywhere in a range of types that make x behave alike (x that loves
fruit 1 never shows how it values fruit 2), and a best response to that point can be a very poor
response to the true type. These policies pick, among P candidate stationary policies (the
best responses of a pool), the one that is best *on average* or *in the worst case* under the
posterior ``p(theta_k | O)`` over a grid theta_1..theta_K (the grid of
:class:`~rp_torchrl.inference.BayesInference`, written by the ThetaTransform as
``theta_posterior``):

* rule ``"risk"``:    ``j* = argmin_j sum_k p(theta_k | O) * regret[k, j]``
* rule ``"minimax"``: ``j* = argmin_j max_{k in C(p, level)} regret[k, j]``, with ``C`` the credible set

where ``regret[k, j] = G_{theta_k}(pi*_{theta_k}) - G_{theta_k}(pi_j)`` is exact (G: the expected
total reward of one episode, docs/game.md) and computed once per (spec, grid, candidates), cached on
disk. Scores within 1e-9 of the best tie and the lowest candidate index wins.

Over a joint posterior on (theta, tau) (:class:`~rp_torchrl.inference.bayes_tau.BayesTauInference` with
``posterior="joint"``) the rows are the pairs (theta_k, tau_l), ``k * L + l``, and ``regret`` is measured
against x at that temperature: the best response to x's soft-Bellman table at (theta_k, tau_l) and each
candidate's G against that table, so the rule weighs what the posterior says about x's rationality too.

The choice is made once per episode (``update_every="episode"``, the default) or at every step
(``update_every="step"``, for a posterior that changes every step: ``BayesInference(update_every="step")``
in rollout mode). The exact evaluator holds theta_e and the posterior fixed per episode, where
both give the same choice.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import torch
from tensordict import TensorDictBase

from ..game.solvers import TIE_TOL, first_argmin
from ..game.spec import GameSpec, check_theta, grid_points_per_side, theta_grid
from ..game.tables import best_responses, regret_table
from .base import TypeConditionedPolicy
from .pool import nearest_grid_index

log = logging.getLogger(__name__)

RULES = ("risk", "minimax")
POLICY_UPDATES = ("episode", "step")
# elements of one (rows, credible points, candidates) block in the minimax score: ~32 MB of float64
MINIMAX_BLOCK = 1 << 22
# credible_order: the heaviest points of each row found first; a concentrated posterior's set fits in them
CREDIBLE_HEAD = 32
DEFAULT_GRID_STEP = 0.1  # BayesInference's default grid, Theta_0.1


# ---------------------------------------------------------------- the rules, as functions
def check_posterior(posterior: torch.Tensor, size: int, name: str = "theta_posterior") -> torch.Tensor:
    """Validate posterior weights (..., K) with K = ``size``: finite, non-negative, positive total.

    Returns them as float64, normalised to sum to 1 per row (the transform writes float32,
    whose rows sum to 1 only up to ~1e-7)."""
    if not isinstance(posterior, torch.Tensor):
        raise ValueError(f"{name} must be a tensor of shape (N, {size}); got {type(posterior).__name__}")
    if posterior.ndim == 0 or posterior.shape[-1] != size:
        raise ValueError(f"{name} must have {size} weights per row (one per grid point of the regret table); "
                         f"got shape {tuple(posterior.shape)} — is the inference grid the one the policy was "
                         "built for?")
    posterior = posterior.to(torch.float64)
    if torch.isnan(posterior).any():
        raise ValueError(f"{name} must not contain NaN weights; "
                         f"got NaN in {int(torch.isnan(posterior).any(-1).sum())} row(s)")
    if torch.isinf(posterior).any():
        raise ValueError(f"{name} must be finite; got infinite weights")
    if (posterior < 0).any():
        raise ValueError(f"{name} must be non-negative; got weights down to {posterior.min().item():.3g}")
    total = posterior.sum(-1, keepdim=True)
    if (total <= 0).any():
        raise ValueError(f"{name} must have a positive total weight per row; got a row of zeros")
    return posterior / total


def check_level(level: float) -> float:
    """A credible level in (0, 1]."""
    if (isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level)
            or not 0.0 < level <= 1.0):
        raise ValueError(f"algo.level (the credible set's mass) must be a number in (0, 1]; got {level!r}")
    return float(level)


def pick_min_rows(scores: torch.Tensor, tie_tol: float = TIE_TOL) -> torch.Tensor:
    """Per row of ``scores`` (N, P): the lowest index among those within ``tie_tol`` of the row's minimum, (N,)."""
    return first_argmin(scores, tie_tol)


def expected_regret(posterior: torch.Tensor, regret: torch.Tensor) -> torch.Tensor:
    """``E_p[regret_j] = sum_k p_k * regret[k, j]`` for each row of ``posterior`` (N, K), (N, P)."""
    return posterior.to(regret.dtype) @ regret


def credible_order(posterior: torch.Tensor, level: float, *, head: int = CREDIBLE_HEAD
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The credible set of each row as ``(order, size)``: the set is ``order[n, :size[n]]``.

    ``order`` (N, W), ``W >= size.max()``, lists the set's grid points by weight, descending, equal
    weights by lower index (past a row's set its entries are grid indices of no meaning); ``size`` (N,) is
    the least m with ``sum of the first m weights >= level`` — the smallest set of grid points holding at
    least ``level`` of the mass. Where round-off keeps the running total of normalised weights just below
    a level of 1, the set is every point of positive weight.

    A concentrated posterior's set is a few points, so the ``head`` heaviest of each row are found first
    (``topk``) and only they are ordered; a row whose set does not fit in its head, or whose set's lightest
    weight ties with the head's lightest (a point outside the head could hold the same weight at a lower
    index), is sorted whole. Either way the set is the whole sort's.
    """
    level = check_level(level)
    N, K = posterior.shape
    positive = (posterior > 0).sum(-1).clamp_min(1)
    if K <= head:
        weights, order = torch.sort(posterior, dim=-1, descending=True, stable=True)
        return order, _set_size(weights, level, positive)
    idx = posterior.topk(head, dim=-1).indices.sort(-1).values  # the head, by grid index ...
    weights, by_weight = posterior.gather(-1, idx).sort(dim=-1, descending=True, stable=True)  # ... then by weight
    order = idx.gather(-1, by_weight)
    size = _set_size(weights, level, positive)
    lightest = weights.gather(-1, (size - 1).clamp(max=head - 1)[:, None])[:, 0]
    whole = ((size > head) | (lightest <= weights[:, -1])).nonzero()[:, 0]
    if not len(whole):
        return order, size
    full_weights, full_order = torch.sort(posterior[whole], dim=-1, descending=True, stable=True)
    out = order[:, :1].repeat(1, K)  # (N, K): the head, then the row's heaviest point as padding
    out[:, :head] = order
    out[whole] = full_order
    size[whole] = _set_size(full_weights, level, positive[whole])
    return out, size


def _set_size(weights: torch.Tensor, level: float, positive: torch.Tensor) -> torch.Tensor:
    """The least m with ``sum of the first m of weights (sorted, descending) >= level``, at most the row's
    count of positive weights, (N,)."""
    return torch.minimum((weights.cumsum(-1) < level).sum(-1) + 1, positive)


def credible_set(posterior: torch.Tensor, level: float) -> torch.Tensor:
    """The credible set of each row (see :func:`credible_order`) as a mask (N, K)."""
    order, size = credible_order(posterior, level)
    rows, ranks = (torch.arange(order.shape[-1], device=posterior.device) < size[:, None]).nonzero(as_tuple=True)
    mask = torch.zeros(posterior.shape, dtype=torch.bool, device=posterior.device)
    mask[rows, order[rows, ranks]] = True
    return mask


def credible_worst_regret(posterior: torch.Tensor, regret: torch.Tensor, level: float, *,
                          block: int = MINIMAX_BLOCK) -> torch.Tensor:
    """``max_{k in C(p_n, level)} regret[k, j]`` for each row n and candidate j, (N, P).

    Rows are taken in order of credible-set size, in blocks of about ``block`` elements, so a
    row whose set is small (a concentrated posterior) costs only its own set's points."""
    order, size = credible_order(posterior, level)
    N, P = posterior.shape[0], regret.shape[1]
    out = torch.empty(N, P, dtype=regret.dtype, device=regret.device)
    by_size = torch.argsort(size)
    sorted_size = size[by_size]
    ends = torch.arange(1, N + 1, device=size.device)
    lo = 0
    while lo < N:
        # rows lo..hi-1 (ascending set sizes): the last one's set decides the block's width
        cost = sorted_size[lo:] * (ends[lo:] - lo) * P
        hi = lo + max(1, int((cost <= block).sum()))
        rows = by_size[lo:hi]
        width = int(sorted_size[hi - 1])
        values = regret[order[rows, :width]]  # (n, width, P)
        outside = torch.arange(width, device=regret.device) >= size[rows, None]
        out[rows] = values.masked_fill(outside[..., None], float("-inf")).amax(1)
        lo = hi
    return out


def joint_regret_table(grid: torch.Tensor, taus: torch.Tensor, candidates: torch.Tensor, spec: GameSpec, *,
                       cache_dir=None) -> torch.Tensor:
    """``regret[k * L + l, j]``: :func:`g_regret_table` at x's temperature ``taus[l]``, (K * L, P): one
    table per temperature (each cached), interleaved in the joint posterior's order."""
    per_tau = [g_regret_table(grid, candidates, dataclasses.replace(spec, tau=float(tau)), cache_dir=cache_dir)
               for tau in taus.tolist()]  # L x (K, P)
    return torch.stack(per_tau, 1).reshape(-1, len(candidates))


def g_regret_table(grid: torch.Tensor, candidates: torch.Tensor, spec: GameSpec, *, cache_dir=None,
                   progress=None) -> torch.Tensor:
    """``regret[k, j] = G_{theta_k}(pi*_{theta_k}) - G_{theta_k}(candidates[j])``, (K, P), exact.

    ``grid`` (K, 2) are the posterior's types, ``candidates`` (P, S) deterministic tables. Cached
    on disk keyed by (spec, grid, candidates), so every run of a sweep reuses it. G-regrets can be
    slightly negative: pi* maximises the discounted J, not the 500-step total G."""
    grid = check_theta(grid).to(torch.float64).reshape(-1, 2).cpu()
    return regret_table(candidates.long().cpu(), grid, spec, "G", cache_dir=cache_dir, progress=progress)


# ---------------------------------------------------------------- the policy
class PosteriorPoolPolicy(TypeConditionedPolicy):
    """Plays the candidate of least posterior-expected regret (``rule="risk"``) or of least worst
    regret over the posterior's credible set of mass ``level`` (``rule="minimax"``).

    :class:`RiskPoolPolicy` and :class:`MinimaxPoolPolicy` are this class with the rule's default
    set to ``"risk"`` / ``"minimax"``.

    Args:
        grid: (K, 2) the posterior's grid points (those of the inference module).
        candidate_points: (P, 2) the types whose best responses are the candidates (labels only).
        candidate_tables: (P, S) the candidates' action tables.
        regret: (K, P) ``regret[k, j]``, see :func:`g_regret_table`.
        rule: "risk" or "minimax" (default: the class's ``default_rule``).
        level: mass of the credible set (minimax), in (0, 1].
        update_every: "episode" (choose at each episode's first step and hold) or "step".
        posterior_key: where the posterior is read from.
        taus: (K,) x's temperature of each row, for a joint posterior over (theta, tau) (``grid`` then
            holds each row's theta, see :func:`joint_regret_table`); None: rows are theta alone.

    In a rollout the first step of an episode is the one whose ``x_action`` is -1 (GatheringEnv
    writes it on every reset).

    Examples:
        >>> spec = GameSpec(horizon=20)
        >>> grid = theta_grid(1.0)  # the posterior's 9 points, and the candidates' types
        >>> tables = best_responses(grid, spec).policy  # (9, 625)
        >>> policy = PosteriorPoolPolicy(grid, grid, tables, g_regret_table(grid, tables, spec), spec=spec,
        ...                              rule="minimax", level=0.9)
        >>> posterior = torch.full((2, 9), 1 / 9, dtype=torch.float64)  # row 0: uniform
        >>> posterior[1] = torch.nn.functional.one_hot(torch.tensor(6), 9)  # row 1: certain of (1, -1)
        >>> policy.scores(posterior).shape  # (rows, candidates)
        torch.Size([2, 9])
        >>> policy.pick(posterior).tolist()  # the uniform row hedges; the certain one best-responds
        [1, 6]
    """

    default_rule = "risk"

    def __init__(self, grid: torch.Tensor, candidate_points: torch.Tensor, candidate_tables: torch.Tensor,
                 regret: torch.Tensor, *, spec: GameSpec | None = None, rule: str | None = None, level: float = 0.99,
                 update_every: str = "episode", posterior_key: str = "theta_posterior", taus=None, **keys):
        super().__init__(spec, **keys)
        rule = self.default_rule if rule is None else rule
        if rule not in RULES:
            raise ValueError(f"algo.rule must be one of {RULES}; got {rule!r}")
        if update_every not in POLICY_UPDATES:
            raise ValueError(f"algo.update_every must be one of {POLICY_UPDATES}; got {update_every!r}")
        grid = check_theta(torch.as_tensor(grid, dtype=torch.float64), "grid").reshape(-1, 2)
        points = check_theta(torch.as_tensor(candidate_points, dtype=torch.float64), "candidate points").reshape(-1, 2)
        K, P, S = len(grid), len(points), self.spec.num_states
        if candidate_tables.shape != (P, S):
            raise ValueError(f"candidate_tables must have shape (P, S) = ({P}, {S}); "
                             f"got {tuple(candidate_tables.shape)}")
        if regret.shape != (K, P):
            raise ValueError(f"regret must have shape (grid points, candidates) = ({K}, {P}); "
                             f"got {tuple(regret.shape)}")
        if not torch.isfinite(regret).all():
            raise ValueError("regret must be finite")
        if taus is not None:
            taus = torch.as_tensor(taus, dtype=torch.float64).reshape(-1)
            if taus.shape != (K,) or not bool((taus > 0).all()):
                raise ValueError(f"taus must hold one temperature > 0 per grid row ({K}); got {tuple(taus.shape)}")
        self.rule, self.level, self.update_every = rule, check_level(level), update_every
        self.posterior_key = posterior_key
        self.posterior_size = K
        self.in_keys = ["x_cell", "y_cell", "x_action", posterior_key]
        self.register_buffer("grid", grid)
        self.register_buffer("points", points)
        self.register_buffer("tables", candidate_tables.long())
        self.register_buffer("regret", regret.to(torch.float64))
        self.register_buffer("taus", taus)  # None: rows are theta alone
        self._held: torch.Tensor | None = None  # the choice held through the current episode, per env row

    @classmethod
    def from_grids(cls, *, grid_step: float | None = None, grid_points=None, eps: float = 0.25,
                   spec: GameSpec | None = None, rule: str | None = None, level: float = 0.99,
                   update_every: str = "episode", cache_dir=None, inference=None, taus=None,
                   **keys) -> "PosteriorPoolPolicy":
        """Candidates: the best responses of Theta_eps (eps = 0.1: all those of Theta_0.1). Posterior
        grid: the grid of ``inference`` where given, else ``grid_points``, else Theta_grid_step,
        else Theta_0.1 (BayesInference's default); ``grid_points`` / ``grid_step`` given together
        with ``inference`` must match its grid. ``taus`` (or an ``inference`` whose posterior is joint
        over (theta, tau)): the rows are the pairs (theta_k, tau_l), regrets by :func:`joint_regret_table`."""
        spec = spec if spec is not None else GameSpec()
        grid_points_per_side(eps, "algo.eps")
        if grid_points is not None:
            grid = check_theta(torch.as_tensor(grid_points, dtype=torch.float64), "algo.grid_points").reshape(-1, 2)
        elif grid_step is not None:
            grid = theta_grid(grid_step, name="algo.grid_step")
        else:
            grid = None
        if inference is not None:
            if getattr(inference, "posterior_taus", None) is not None:  # a joint posterior over (theta, tau)
                taus = inference.taus.to(torch.float64).cpu()
            inference_grid = getattr(inference, "grid", None)
            inference_posterior_grid(inference)  # a clear error for a module without a posterior
            if grid is not None:
                check_same_grid(grid, inference_grid)
            grid = inference_grid.to(torch.float64).cpu()
        if grid is None:
            grid = theta_grid(DEFAULT_GRID_STEP)
        points = theta_grid(eps)
        tables = best_responses(points, spec, cache_dir=cache_dir).policy
        if taus is None:
            regret, rows, row_taus = g_regret_table(grid, tables, spec, cache_dir=cache_dir), grid, None
        else:
            taus = torch.as_tensor(taus, dtype=torch.float64).reshape(-1)
            regret = joint_regret_table(grid, taus, tables, spec, cache_dir=cache_dir)
            rows, row_taus = grid.repeat_interleave(len(taus), 0), taus.repeat(len(grid))
        return cls(rows, points, tables, regret, spec=spec, rule=rule, level=level, update_every=update_every,
                   taus=row_taus, **keys)

    def extra_repr(self) -> str:
        level = f", level={self.level}" if self.rule == "minimax" else ""
        joint = "" if self.taus is None else f", joint over (theta, tau): {len(torch.unique(self.taus))} taus"
        return (f"rule={self.rule!r}{level}, update_every={self.update_every!r}, K={len(self.grid)}, "
                f"P={len(self.points)}{joint}")

    # --- checks --------------------------------------------------------------
    def check_inference(self, inference) -> None:
        """Refuse an inference module whose posterior rows are not this policy's regret-table rows: the
        same theta grid, and the same temperatures for a joint posterior over (theta, tau)."""
        theirs = getattr(inference, "posterior_taus", None)
        if (self.taus is None) != (theirs is None):
            raise ValueError("the regret table is over " + ("(theta, tau)" if self.taus is not None else "theta")
                             + " but the inference module's posterior is over "
                             + ("(theta, tau)" if theirs is not None else "theta")
                             + ": pair algo=adaptpool_risk / adaptpool_minimax with inference.posterior=joint "
                               "only through the config (it reads inference.taus)")
        check_same_grid(self.grid, inference_posterior_grid(inference))
        if theirs is not None and (self.taus - theirs.to(self.taus)).abs().amax().item() > 1e-12:
            raise ValueError("the regret table's temperatures differ from the inference module's inference.taus")

    # --- the rule ------------------------------------------------------------
    @property
    def candidate_tables(self) -> torch.Tensor:
        return self.tables

    def scores(self, posterior: torch.Tensor) -> torch.Tensor:
        """Each candidate's score under each row's posterior (N, P): expected or credible-worst regret."""
        posterior = check_posterior(posterior, self.posterior_size, self.posterior_key).to(self.regret.device)
        posterior = posterior.reshape(-1, self.posterior_size)
        if self.rule == "risk":
            return expected_regret(posterior, self.regret)
        return credible_worst_regret(posterior, self.regret, self.level)

    def pick(self, posterior: torch.Tensor) -> torch.Tensor:
        """Index of the candidate played under each row's posterior (N,)."""
        return pick_min_rows(self.scores(posterior))

    def choose(self, inferred: TensorDictBase) -> torch.Tensor:
        posterior = inferred.get(self.posterior_key, None)
        if posterior is None:
            raise KeyError(f"{type(self).__name__} acts on the posterior: '{self.posterior_key}' is missing "
                           "(use an inference module that has one, e.g. inference=bayes)")
        return self.pick(posterior)

    def action_table(self, theta: torch.Tensor) -> torch.Tensor:
        """What the rule plays when the posterior is certain: all mass on the grid point nearest
        each theta (N, 2). The evaluator and the env path use the posterior instead."""
        nearest = nearest_grid_index(check_theta(theta).to(self.grid.device), self.grid)
        if self.taus is not None:  # joint rows: the nearest theta at the temperature nearest the model's x
            L = len(torch.unique(self.taus))
            tau = int((self.taus[:L].log() - math.log(self.spec.tau)).abs().argmin())
            nearest = nearest - nearest % L + tau  # rows k * L + l; nearest_grid_index gives the first of its k
        certain = torch.nn.functional.one_hot(nearest, len(self.grid)).to(torch.float64)
        return self.tables[self.pick(certain)]

    # --- the TorchRL path ----------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        C = self.spec.num_cells
        state = tensordict.get("x_cell") * C + tensordict.get("y_cell")
        batch = state.shape
        posterior = tensordict.get(self.posterior_key, None)
        if posterior is None:
            raise KeyError(f"{type(self).__name__} reads '{self.posterior_key}' (written by ThetaTransform for an "
                           "inference module with a posterior, e.g. BayesInference); it is not in the tensordict")
        posterior = posterior.reshape(-1, posterior.shape[-1])
        state = state.reshape(-1)
        choice = self._choice(tensordict, posterior, len(state))
        tensordict.set(self.action_key, self.tables[choice, state.to(self.tables.device)].reshape(batch))
        return tensordict

    def _choice(self, tensordict: TensorDictBase, posterior: torch.Tensor, n: int) -> torch.Tensor:
        """The candidate of each row now: chosen afresh every step ("step"), or at an episode's
        first step and then held ("episode")."""
        if self.update_every == "step":
            return self.pick(posterior)
        x_action = tensordict.get("x_action", None)
        fresh = (torch.ones(n, dtype=torch.bool, device=posterior.device) if x_action is None
                 else x_action.reshape(-1).to(posterior.device) < 0)
        if self._held is None or self._held.shape != (n,) or self._held.device != posterior.device:
            fresh = torch.ones(n, dtype=torch.bool, device=posterior.device)
            self._held = torch.zeros(n, dtype=torch.long, device=posterior.device)
        if fresh.any():
            self._held[fresh] = self.pick(posterior[fresh]).to(self._held.device)
        return self._held.clone()


def inference_posterior_grid(inference) -> torch.Tensor:
    """theta of each entry of an inference module's posterior, (posterior_size, 2): its grid, or for a
    joint posterior over (theta, tau) each grid point once per tau; a clear error for a module without one."""
    grid = getattr(inference, "posterior_points", getattr(inference, "grid", None))
    if getattr(inference, "posterior_size", None) is None or grid is None:
        raise ValueError(f"a posterior policy needs an inference module with a posterior over a grid "
                         f"(e.g. inference=bayes); {type(inference).__name__} has none")
    return grid.to(torch.float64).cpu()


def check_same_grid(grid: torch.Tensor, inference_grid: torch.Tensor, tol: float = 1e-12) -> None:
    """Refuse a regret table whose grid differs from the inference module's (size, order or points)."""
    grid, inference_grid = grid.to(torch.float64).cpu(), inference_grid.to(torch.float64).cpu()
    if grid.shape != inference_grid.shape:
        raise ValueError(f"the regret table's grid has {len(grid)} points but the inference module's posterior has "
                         f"{len(inference_grid)}: build the policy on the inference grid (algo grid_step / grid_points "
                         "must match inference.grid_step / grid_points)")
    gap = (grid - inference_grid).abs().amax().item()
    if gap > tol:
        raise ValueError(f"the regret table's grid differs from the inference module's (largest gap {gap:.3g}; "
                         "same size, other points or order): build the policy on the inference grid")


class RiskPoolPolicy(PosteriorPoolPolicy):
    """:class:`PosteriorPoolPolicy` whose rule is ``"risk"``: the candidate of least posterior-expected
    regret.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from rp_torchrl.envs import GatheringEnv, ThetaTransform
        >>> from rp_torchrl.inference import BayesInference
        >>> spec = GameSpec(horizon=20)
        >>> inference = BayesInference(spec, grid_step=1.0)
        >>> policy = RiskPoolPolicy.from_grids(eps=1.0, spec=spec, inference=inference)  # on the inference's grid
        >>> policy.rule, policy.posterior_size, policy.candidate_tables.shape
        ('risk', 9, torch.Size([9, 625]))
        >>> env = TransformedEnv(GatheringEnv(spec, batch_size=3, seed=0), ThetaTransform(inference))
        >>> td = policy(env.reset())  # reads "theta_posterior", writes "action"
        >>> td["action"].shape, td["action"].dtype
        (torch.Size([3]), torch.int64)
    """

    default_rule = "risk"


class MinimaxPoolPolicy(PosteriorPoolPolicy):
    """:class:`PosteriorPoolPolicy` whose rule is ``"minimax"``: the candidate of least worst regret
    over the posterior's credible set of mass ``level``.

    Examples:
        >>> policy = MinimaxPoolPolicy.from_grids(grid_step=1.0, eps=1.0, spec=GameSpec(horizon=20), level=0.9)
        >>> policy.rule, policy.level
        ('minimax', 0.9)
        >>> certain = torch.nn.functional.one_hot(torch.tensor([0, 8]), 9).double()  # sure of (-1, -1), of (1, 1)
        >>> policy.pick(certain).tolist()  # each its own best response
        [0, 8]
    """

    default_rule = "minimax"
