"""Batched sampling of agent x's trajectories on its own (x ignores y, SPEC.md).

Agent x's behaviour does not depend on y, so an evaluator or a test can sample x's episodes
without stepping the joint environment. The dynamics are those of
:class:`~rp_torchrl.envs.GatheringEnv`: at step t x draws ``a_t ~ pi^x(. | x_t)`` and then
``x_{t+1} ~ P[a_t, x_t, .]`` (:func:`~rp_torchrl.game.kernels.single_agent_kernel`).

The pair (a_t, x_{t+1}) is drawn in one go from its joint law ``pi^x(a | x) P[a, x, x']`` by
Walker's alias method: a table per (type, cell) built once, then O(1) work per draw (one
uniform, two lookups), which matters because the protocol draws 4410 x 500 x 1000 steps.
"""

from __future__ import annotations

import torch

from .kernels import single_agent_kernel
from .spec import NUM_ACTIONS, GameSpec


def alias_table(probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Walker/Vose alias tables of the rows of ``probs`` (R, M) (each row sums to 1).

    Returns ``(accept, alias)`` (R, M): draw a column j uniformly, keep it with probability
    ``accept[r, j]``, else take ``alias[r, j]``. Then column k comes out with probability
    ``(accept[r, k] + sum_{j: alias[r, j] = k} (1 - accept[r, j])) / M = probs[r, k]``.
    Built for all rows at once: each pass pairs one under-full column of every row with one
    over-full column, so at most M passes.
    """
    R, M = probs.shape
    scaled = probs.to(torch.float64) * M
    accept = torch.ones(R, M, dtype=torch.float64, device=probs.device)
    alias = torch.arange(M, device=probs.device).expand(R, M).clone()
    open_ = torch.ones(R, M, dtype=torch.bool, device=probs.device)
    rows = torch.arange(R, device=probs.device)
    for _ in range(M):
        small = open_ & (scaled < 1.0)
        large = open_ & (scaled >= 1.0)
        active = small.any(1) & large.any(1)
        if not active.any():
            break
        r = rows[active]
        s = small[r].to(torch.uint8).argmax(1)
        l = large[r].to(torch.uint8).argmax(1)
        accept[r, s] = scaled[r, s]
        alias[r, s] = l
        open_[r, s] = False
        scaled[r, l] -= 1.0 - scaled[r, s]
    # whatever is left open is full up to round-off: keep it
    return accept, alias


class PartnerSampler:
    """Samples episodes of x for a batch of types, each row of a batch naming its type.

    ``policy`` (K, C, A): x's policy for each of K types. Outcomes of a step from cell x are
    the pairs (a, k) of an action and the k-th cell reachable under it (5 at most).
    """

    def __init__(self, policy: torch.Tensor, spec: GameSpec):
        C = spec.num_cells
        if policy.ndim != 3 or policy.shape[1:] != (C, NUM_ACTIONS):
            raise ValueError(f"policy must have shape (N, {C}, {NUM_ACTIONS}) (one x policy per row); got {tuple(policy.shape)}")
        self.spec, self.device = spec, policy.device
        K = policy.shape[0]
        P = single_agent_kernel(spec, device=self.device)  # (A, C, C)
        width = int((P > 0).sum(-1).max())
        # the reachable cells of each kernel row, in ascending order, and their probabilities
        order = torch.sort((P <= 0).to(torch.uint8), dim=-1, stable=True).indices[..., :width]  # (A, C, W)
        reach_p = torch.gather(P, -1, order)  # zero where a row has fewer than W reachable cells
        joint = policy.to(torch.float64)[..., :, None] * reach_p.permute(1, 0, 2)[None]  # (K, C, A, W)
        M = NUM_ACTIONS * width
        accept, alias = alias_table(joint.reshape(K * C, M))
        self.M = M
        self.accept = accept.reshape(-1)
        self.alias = alias.reshape(-1)
        # outcome (a, k) of column j = a * W + k from cell x
        j = torch.arange(M, device=self.device)
        self.outcome_action = (j // width).repeat(C)  # indexed by x * M + j
        self.outcome_cell = order.permute(1, 0, 2).reshape(C, M).reshape(-1)  # order[a, x, k] at x * M + j

    def sample(self, types: torch.Tensor, generator: torch.Generator | None = None, start: int | torch.Tensor | None = None,
               horizon: int | None = None, dtype: torch.dtype = torch.long) -> tuple[torch.Tensor, torch.Tensor]:
        """One episode per row of ``types`` (N,) (type indices): ``(x_cells, x_actions)``, (N, T)."""
        spec, C, M = self.spec, self.spec.num_cells, self.M
        T = spec.horizon if horizon is None else int(horizon)
        if T < 1:
            raise ValueError(f"horizon must be an integer >= 1; got {horizon!r}")
        N = types.shape[0]
        x = torch.as_tensor(spec.start_x if start is None else start, dtype=torch.long, device=self.device).expand(N).clone()
        if x.numel() and (x.min() < 0 or x.max() >= C):
            raise ValueError(f"start must be cell indices in 0..{C - 1}; got values in {x.min().item()}..{x.max().item()}")
        base = types.to(self.device).long() * (C * M)
        x_cells = torch.empty(T, N, dtype=dtype, device=self.device)  # time-major: each step writes a row
        x_actions = torch.empty(T, N, dtype=dtype, device=self.device)
        for t in range(T):
            scaled = torch.rand(N, generator=generator, dtype=torch.float64, device=self.device) * M
            column = scaled.long().clamp_max(M - 1)
            local = x * M + column
            slot = base + local
            # one uniform serves both draws: its integer part picks the column, its fraction accepts
            keep = (scaled - column) < self.accept[slot]
            outcome = torch.where(keep, local, x * M + self.alias[slot])
            x_cells[t] = x
            x_actions[t] = self.outcome_action[outcome]
            x = self.outcome_cell[outcome]
        return x_cells.T.contiguous(), x_actions.T.contiguous()


def sample_partner_episode(policy: torch.Tensor, spec: GameSpec, generator: torch.Generator | None = None,
                           start: int | torch.Tensor | None = None, horizon: int | None = None,
                           dtype: torch.dtype = torch.long) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample one episode of x per row: ``a_t ~ policy[n, x_t, .]``, ``x_{t+1} ~ P[a_t, x_t, .]``.

    Args:
        policy: x's policy ``pi^x(a | c)`` per row, shape (N, C, A), rows summing to 1.
        spec: the game (grid, kernel, horizon, x's start cell).
        generator: a ``torch.Generator`` on the policy's device (None: torch's default one).
        start: x's cell at t = 0: an int or an (N,) tensor (default ``spec.start_x``).
        horizon: number of steps T (default ``spec.horizon``).
        dtype: integer dtype of the returned tensors (``torch.uint8`` stores many episodes at once).

    Returns:
        ``(x_cells, x_actions)``, both (N, T): ``x_cells[:, t]`` is x's cell at step t
        (t = 0 is the start cell) and ``x_actions[:, t]`` the action x took there.
    For many rows of few types, build a :class:`PartnerSampler` once instead.
    """
    sampler = PartnerSampler(policy, spec)
    return sampler.sample(torch.arange(policy.shape[0], device=policy.device), generator, start, horizon, dtype)
