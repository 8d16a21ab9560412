"""Grid dynamics, cell features and rewards of the gathering game, as batched tensors.

Conventions (docs/game.md): cell ``c = row * size + col``; joint state ``s = x * C + y`` with
``C = size**2``; actions 0 up, 1 left, 2 down, 3 right, 4 stay.
"""

from __future__ import annotations

import functools

import torch

from .spec import ACTION_DELTAS, NUM_ACTIONS, GameSpec, check_theta


def _move(size: int, cell: int, delta: tuple[int, int]) -> int:
    """Cell reached from ``cell`` by ``delta``; a move off the grid leaves the agent in place."""
    row, col = divmod(cell, size)
    r, c = row + delta[0], col + delta[1]
    if 0 <= r < size and 0 <= c < size:
        return r * size + c
    return cell


@functools.lru_cache(maxsize=32)
def _kernel(size: int, move_success: float) -> torch.Tensor:
    spec = GameSpec(size=size, move_success=move_success, fruit_cells=(0, 1), start_x=0, start_y=0)
    n, C = spec.size, spec.num_cells
    q = spec.move_success
    slip = (1.0 - q) / 4.0
    P = torch.zeros(NUM_ACTIONS, C, C, dtype=torch.float64)
    for a, delta in enumerate(ACTION_DELTAS):
        for c in range(C):
            P[a, c, _move(n, c, delta)] += q
            for d in ACTION_DELTAS[:4]:
                P[a, c, _move(n, c, d)] += slip
    return P


def single_agent_kernel(spec: GameSpec, dtype=torch.float64, device=None) -> torch.Tensor:
    """The single-agent kernel ``P[a, c, c']`` of docs/game.md, shape (5, C, C).

    ``P[a, c, .] = q * e_{move(c, a)} + (1 - q) / 4 * sum_{d in 4 directions} e_{move(c, d)}``
    with ``q = move_success``: the intended move happens with probability q, otherwise the
    agent lands on one of its four neighbours uniformly, and mass of any off-grid move stays
    on ``c``.
    """
    # built once per (size, move_success) with Python loops, then copied
    return _kernel(spec.size, spec.move_success).to(dtype=dtype, device=device, copy=True)


def stencil_offsets(n: int) -> tuple[int, ...]:
    """Flat-index offsets of a cell's 5-point neighbourhood on an n x n grid: itself, up, left, right, down."""
    return (0, -n, -1, 1, n)


def neighbour_mask(n: int, device=None) -> torch.Tensor:
    """``mask[j, c]``: whether ``c + o_j`` (:func:`stencil_offsets`) is ``c`` itself or one of its grid
    neighbours, (5, n * n) bool (a step left from a row's first cell is not)."""
    C = n * n
    cells = torch.arange(C, device=device)
    return torch.stack([(cells + o >= 0) & (cells + o < C) & (((cells + o) // n == cells // n) | (o % n == 0))
                        for o in stencil_offsets(n)])


def grid_side(C: int) -> int | None:
    """The side n of an n x n grid of C cells, or None if C is not a square."""
    n = int(round(C**0.5))
    return n if n * n == C else None


def stencil_weights(M: torch.Tensor, n: int) -> torch.Tensor:
    """``W[j, ..., c] = M[..., c, c + o_j]`` for the 5 offsets ``o_j`` of :func:`stencil_offsets`,
    zero where ``c + o_j`` is not ``c`` or one of its grid neighbours; ``M`` (..., C, C) -> (5, ..., C)."""
    C = n * n
    cells = torch.arange(C, device=M.device)
    mask = neighbour_mask(n, M.device)
    return torch.stack([M[..., cells, (cells + o).clamp(0, C - 1)] * mask[j] for j, o in enumerate(stencil_offsets(n))])


def on_stencil(M: torch.Tensor, n: int) -> bool:
    """Whether every row of ``M`` (..., C, C) puts all its mass on the 5-point neighbourhood of its cell."""
    return bool(torch.allclose(stencil_weights(M, n).sum(0), M.sum(-1), rtol=0, atol=1e-15))


def cell_features(spec: GameSpec, dtype=torch.float64, device=None) -> torch.Tensor:
    """Features ``phi(c) = ([c == fruit_1], [c == fruit_2])`` of every cell, shape (C, 2)."""
    phi = torch.zeros(spec.num_cells, 2, dtype=dtype, device=device)
    phi[spec.fruit_cells[0], 0] = 1.0
    phi[spec.fruit_cells[1], 1] = 1.0
    return phi


def manhattan_distances(spec: GameSpec, device=None) -> torch.Tensor:
    """``|x - y|_1`` between every pair of cells, shape (C, C), int64."""
    cells = torch.arange(spec.num_cells, device=device)
    row, col = cells // spec.size, cells % spec.size
    return (row[:, None] - row[None, :]).abs() + (col[:, None] - col[None, :]).abs()


def partner_reward(theta: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """Agent x's reward ``R^x(c) = theta . phi(c)`` for every cell, shape (..., C)."""
    theta = check_theta(theta)
    return theta @ cell_features(spec, theta.dtype, theta.device).T


def joint_reward(theta: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """Agent y's reward on the joint state, shape (..., C, C) indexed ``[x, y]``.

    ``R(x, y) = theta . phi(y) - collision_cost [y == x] - proximity_cost [|y - x|_1 == 1]``,
    plus ``theta . phi(x)`` when ``spec.partner_reward`` (the team's total).
    """
    theta = check_theta(theta)
    fruit = partner_reward(theta, spec)  # (..., C)
    dist = manhattan_distances(spec, theta.device)
    penalty = spec.collision_cost * (dist == 0).to(theta.dtype) + spec.proximity_cost * (dist == 1).to(theta.dtype)
    R = fruit[..., None, :] - penalty  # y's own fruit, minus the cost of being near x
    if spec.partner_reward:
        R = R + fruit[..., :, None]
    return R


def start_distribution(spec: GameSpec, batch_shape=(), dtype=torch.float64, device=None) -> torch.Tensor:
    """The initial joint-state distribution D_0 (x at ``start_x``, y at ``start_y`` surely), (..., S)."""
    d0 = torch.zeros(*batch_shape, spec.num_states, dtype=dtype, device=device)
    d0[..., spec.start_state] = 1.0
    return d0


def canonical_actions(spec: GameSpec, device=None) -> torch.Tensor:
    """``canon[a, c]``: the lowest action whose kernel row at cell ``c`` equals action ``a``'s, (A, C) int64.

    On an edge some actions move alike (on the top row "up" is blocked and so is "stay"): two such
    actions give y the same next-cell law, and y's reward ignores its action, so two tables of y that
    differ only by such actions have the same J and G everywhere. Mapping each table entry to its
    canonical action lets an evaluator compute G once for all of them.
    """
    return kernel_canonical_actions(single_agent_kernel(spec, device=device))


def kernel_canonical_actions(P: torch.Tensor) -> torch.Tensor:
    """:func:`canonical_actions` of a kernel ``P[a, c, c']`` (A, C, C): (A, C) int64."""
    same = (P[:, None] == P[None, :]).all(-1)  # (A, A', C): a and a' have one kernel row at c
    return same.to(torch.uint8).argmax(1)  # the first such a'


def canonical_table(tables: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """Tables of y (..., S) with every action replaced by its canonical one (:func:`canonical_actions`)."""
    canon = canonical_actions(spec, tables.device)
    y_cell = torch.arange(spec.num_states, device=tables.device) % spec.num_cells  # s = x * C + y
    return canon[tables.long(), y_cell.expand_as(tables)]
