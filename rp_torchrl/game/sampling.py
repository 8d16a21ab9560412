"""Batched sampling of agent x's trajectories on its own (x ignores y, SPEC.md).

Agent x's behaviour does not depend on y, so an evaluator or a test can sample x's episodes
without stepping the joint environment. The dynamics are exactly those of
:class:`~rp_torchrl.envs.GatheringEnv`: at step t x draws ``a_t ~ pi^x(. | x_t)`` and then
``x_{t+1} ~ P[a_t, x_t, .]`` (:func:`~rp_torchrl.game.kernels.single_agent_kernel`), both by
inverse-CDF sampling of float64 uniforms.
"""

from __future__ import annotations

import torch

from .kernels import single_agent_kernel
from .spec import NUM_ACTIONS, GameSpec


def inverse_cdf_sample(cdf_rows: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Index of the first entry of each cdf row with ``cdf >= u``: ``sum_k [cdf_k < u]``.

    The clamp keeps a row whose last cumulative sum falls short of 1 by round-off from
    returning one past the last index (the same rule as GatheringEnv).
    """
    return (cdf_rows < u[:, None]).sum(-1).clamp_max(cdf_rows.shape[-1] - 1)


def sparse_row_cdf(probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each row of a stochastic matrix (R, M) restricted to its support, for narrow inverse-CDF draws.

    Returns ``(columns, cdf, last)``: ``columns[r, k]`` is the k-th column with non-zero mass in
    row r (ascending; padded with the row's last support column), ``cdf[r, k]`` the cumulative
    sum of the row up to that column, and ``last[r]`` the index of the row's last support entry.
    Zeros add nothing to a cumulative sum, so ``columns[r, min(sum_k [cdf[r, k] < u], last[r])]``
    is exactly the column that inverse-CDF sampling over the full row picks for the same ``u``
    (except for a ``u`` above the row's total by round-off, ~1e-16 of draws: then this picks
    the last support column, never a column without mass).
    """
    support = probs > 0
    width = max(int(support.sum(-1).max()), 1)
    # stable sort puts the support columns first, in ascending column order
    order = torch.sort((~support).to(torch.uint8), dim=-1, stable=True).indices[:, :width]
    last = (support.sum(-1) - 1).clamp_min(0)
    k = torch.arange(width, device=probs.device)
    columns = torch.gather(order, 1, torch.minimum(k, last[:, None]))
    cdf = torch.gather(probs.cumsum(-1), 1, columns)
    return columns, cdf, last


def sample_partner_episode(policy: torch.Tensor, spec: GameSpec, generator: torch.Generator | None = None,
                           start: int | torch.Tensor | None = None,
                           horizon: int | None = None, dtype: torch.dtype = torch.long) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample one episode of x per row: ``a_t ~ policy[n, x_t, .]``, ``x_{t+1} ~ P[a_t, x_t, .]``.

    Args:
        policy: x's policy ``pi^x(a | c)`` per row, shape (N, C, A), rows summing to 1.
        spec: the game (grid, kernel, horizon, x's start cell).
        generator: a ``torch.Generator`` on the policy's device (None: torch's default one).
        start: x's cell at t = 0: an int or an (N,) tensor (default ``spec.start_x``).
        horizon: number of steps T (default ``spec.horizon``).
        dtype: integer dtype of the returned tensors (``torch.uint8`` stores many episodes at once).

    Returns:
        ``(x_cells, x_actions)``, both (N, T) int64: ``x_cells[:, t]`` is x's cell at step t
        (t = 0 is the start cell) and ``x_actions[:, t]`` the action x took there.
    """
    C = spec.num_cells
    if policy.ndim != 3 or policy.shape[1:] != (C, NUM_ACTIONS):
        raise ValueError(f"policy must have shape (N, {C}, {NUM_ACTIONS}) (one x policy per row); got {tuple(policy.shape)}")
    T = spec.horizon if horizon is None else int(horizon)
    if T < 1:
        raise ValueError(f"horizon must be an integer >= 1; got {horizon!r}")
    N, device = policy.shape[0], policy.device
    if start is None:
        start = spec.start_x
    x = torch.as_tensor(start, dtype=torch.long, device=device).expand(N).clone()
    if x.numel() and (x.min() < 0 or x.max() >= C):
        raise ValueError(f"start must be cell indices in 0..{C - 1}; got values in {x.min().item()}..{x.max().item()}")

    # Flattened CDF tables so that each step is two row gathers: policy row n * C + x, kernel row
    # a * C + x. A kernel row has at most 5 reachable cells out of C: sampling over its support
    # only is 5x narrower and picks the same cell for the same uniform.
    policy_cdf = policy.to(torch.float64).cumsum(-1).reshape(N * C, NUM_ACTIONS)
    kernel = single_agent_kernel(spec, device=device).reshape(NUM_ACTIONS * C, C)
    next_cells, kernel_cdf, kernel_last = sparse_row_cdf(kernel)
    row_offset = torch.arange(N, device=device) * C

    flat_next_cells, width = next_cells.reshape(-1), next_cells.shape[1]
    # time-major buffers: each step writes one contiguous row
    x_cells = torch.empty(T, N, dtype=dtype, device=device)
    x_actions = torch.empty(T, N, dtype=dtype, device=device)
    for t in range(T):
        u = torch.rand(2, N, generator=generator, dtype=torch.float64, device=device)
        a = inverse_cdf_sample(policy_cdf[row_offset + x], u[0])
        x_cells[t] = x
        x_actions[t] = a
        row = a * C + x
        # the clamp is to the row's own last support entry, not to the padded width
        k = torch.minimum((kernel_cdf[row] < u[1, :, None]).sum(-1), kernel_last[row])
        x = flat_next_cells[row * width + k]
    return x_cells.T.contiguous(), x_actions.T.contiguous()
