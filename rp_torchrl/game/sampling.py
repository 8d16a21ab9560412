"""Batched draws of the gathering game's moves: one primitive, shared by the env and x's sampler.

Agent x's behaviour does not depend on y, so an evaluator or a test can sample x's episodes
without stepping the joint environment. The dynamics are those of
:class:`~rp_torchrl.envs.GatheringEnv`: at step t x draws ``a_t ~ pi^x(. | x_t)`` and then
``x_{t+1} ~ P[a_t, x_t, .]`` (:func:`~rp_torchrl.game.kernels.single_agent_kernel`).

Both draws go through :class:`MoveTable`, a bank of small discrete laws sampled by Walker's
alias method: one row per "situation", its columns the possible outcomes, each outcome
labelled with what it means (an action, the next cell, the next row). Built once, a draw is
O(1): one uniform, a handful of gathers, the same cost for every row. Two tables cover the game:

* :func:`partner_move_table`: a row per (cell, type) of x, over the joint outcomes
  (action, reachable next cell), law ``pi^x(a | x) P[a, x, x']`` (5 x 5 = 25 outcomes), so
  x's action and move come from a single uniform;
* :func:`kernel_move_table`: a row per (action, cell), over the at most 5 cells the kernel
  reaches (agent y's move in the env, whose action is given).

:class:`PartnerSampler` (whole episodes of x for many rows) and
:class:`~rp_torchrl.envs.GatheringEnv` (one step at a time) both move x by
:meth:`MoveTable.draw` on :func:`partner_move_table` rows, so fed the same uniforms they move x
identically (``tests/test_sampling.py`` checks it).
"""

from __future__ import annotations

import torch

from . import native
from .kernels import single_agent_kernel
from .solvers import first_argmin
from .spec import NUM_ACTIONS, GameSpec


#: masses (in units of one column) closer than this count as equal in :func:`alias_table`: x's tables of
#: one type solved in different batches differ by up to ~1e-9 here, well below it, and a law's error from
#: it (< 1e-7 per outcome) is far below what any sample can show
ALIAS_TOL = 1e-7

#: uniforms the compiled sampler draws at a time (a block of steps for all rows, 16 MB): a generator's draws
#: come in the torch loop's order whatever the block
UNIFORM_BLOCK = 1 << 21


def alias_table(probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Walker alias tables of the rows of ``probs`` (R, M) (each row sums to 1).

    Returns ``(accept, alias)`` (R, M): draw a column j uniformly, keep it with probability
    ``accept[r, j]``, else take ``alias[r, j]``. Then column k comes out with probability
    ``(accept[r, k] + sum_{j: alias[r, j] = k} (1 - accept[r, j])) / M = probs[r, k]``.

    Built for all rows at once by a sweep: in each pass the fullest open column of every row
    fills as many open under-full columns as its surplus covers (the last of them may use it up,
    and the donor then becomes under-full itself), so a pass closes many columns and the number
    of passes is about the number of over-full columns, not M.

    The table is a function of the law, not of its round-off: x's tables have exact ties (a move into
    a wall is a "stay"), and the same law computed in another batch differs in its last digits. So every
    choice of the sweep reads the masses to ``ALIAS_TOL``: the fullest column is the lowest-index one within
    it of the top, a column within it of full is full, and a donor covers a column only if its surplus
    exceeds the deficits before by more than it. Laws that differ by round-off then get the same table up to
    the round-off in ``accept``, and the same uniforms draw the same outcomes from them.
    """
    R, M = probs.shape
    scaled = probs.to(torch.float64) * M  # (R, M) mass still to place, in units of one column
    open_ = torch.ones(R, M, dtype=torch.bool, device=probs.device)
    donor_plus_one = torch.zeros(R, M, dtype=torch.long, device=probs.device)  # 0: not filled by another column
    for _ in range(M):
        deficit = (1.0 - scaled).clamp_(min=0.0) * open_  # (R, M), > 0 for the open under-full columns ...
        deficit = torch.where(deficit > ALIAS_TOL, deficit, 0.0)  # ... that are not full up to round-off
        mass = torch.where(open_, scaled, -1.0)  # closed columns are never donors
        donor = first_argmin(-mass, ALIAS_TOL)[:, None]  # the fullest open column, lowest index among ties, (R, 1)
        top = scaled.gather(1, donor)  # (R, 1)
        before = deficit.cumsum(1) - deficit  # deficits of the under-full columns to its left
        take = (deficit > 0) & (before < top - 1.0 - ALIAS_TOL)  # no over-full column (top <= 1): none
        if not take.any():
            break
        donor_plus_one += take * (donor + 1)
        open_ &= ~take
        scaled.scatter_add_(1, donor, -(deficit * take).sum(1, keepdim=True))
    # a closed column's mass froze when it closed (it is never a donor again); whatever is left
    # open is full up to round-off: keep it
    accept = torch.where(open_, 1.0, scaled)
    alias = torch.where(donor_plus_one > 0, donor_plus_one - 1, torch.arange(M, device=probs.device))
    return accept, alias


class MoveTable:
    """Alias tables of R discrete laws over M outcomes each, outcomes labelled for a step.

    Column j of row r has the flat slot ``s = r * M + j``. A draw picks a slot and whether to
    keep it or take its alias; the pair is the *pick* ``2 * s + keep``, and per pick the table
    keeps the resolved outcome's ``label`` (what the mover did, e.g. x's action), the ``cell``
    it lands on and ``next``, the row offset of the mover's next draw (for x: its type and new
    cell). So a walker is just its row offset ``r * M``, and a step is one short gather chain
    (no branch, no ``where``: the pick tables hold both alternatives side by side).

    Args:
        probs: the laws, (R, M), rows summing to 1 (zero columns are never drawn); None: no law
            yet (rows are given theirs by :meth:`set_laws` before they are drawn from).
        label: (R, M) or (M,) integer label of each outcome.
        cell: (R, M) integer cell of each outcome.
        next_row: (R, M) row index of the next draw after each outcome (default: no ``next``
            table, for walkers that find their next row themselves).

    Tables are stored in the narrowest integer dtype that holds them (uint8 for cells and
    labels), so a bank of thousands of rows stays small and cache-friendly.

    Examples:
        >>> table = kernel_move_table(GameSpec())  # y's moves: rows (action, cell)
        >>> u = torch.tensor([0.1, 0.5, 0.95], dtype=torch.float64)
        >>> pick = table.draw(table.row_offset(torch.full((3,), 4 * 25 + 12)), u)  # "stay" at cell 12
        >>> table.lookup("cell", pick)  # mostly 12, sometimes a neighbour
        tensor([12, 12, 12], dtype=torch.uint8)
    """

    #: rows per alias build in :meth:`set_laws` (bounds its temporaries for huge banks)
    build_rows: int = 1 << 16

    def __init__(self, probs: torch.Tensor | None, label: torch.Tensor, cell: torch.Tensor, *,
                 next_row: torch.Tensor | None = None, num_rows: int | None = None):
        R = probs.shape[0] if probs is not None else int(num_rows)
        M = probs.shape[1] if probs is not None else label.shape[-1]
        self.num_rows, self.width, self.device = R, M, label.device
        # int32 picks halve the bytes each gather reads; int64 only for huge banks
        self.index_dtype = torch.int32 if 2 * R * M < 2**31 else torch.long
        # what each outcome means, (R, M); fixed, while the laws may be replaced (set_laws)
        outcomes = {"label": label, "cell": cell}
        if next_row is not None:
            outcomes["next"] = next_row * M
        self._outcomes = {name: _compact(values.expand(R, M)) for name, values in outcomes.items()}
        self.threshold = torch.zeros(R * M, dtype=torch.float64, device=self.device)  # (R * M,)
        self._source = {name: torch.zeros(2 * R * M, dtype=values.dtype, device=self.device)
                        for name, values in self._outcomes.items()}
        self._cache: dict[tuple[str, torch.dtype], torch.Tensor] = {}
        if probs is not None:
            self.set_laws(torch.arange(R, device=self.device), probs)

    def set_laws(self, rows: torch.Tensor, probs: torch.Tensor) -> None:
        """Give row ``rows[i]`` (n,) the law ``probs[i]`` (n, M); the other rows keep theirs."""
        R, M = self.num_rows, self.width
        column = torch.arange(M, device=self.device)
        for lo in range(0, len(rows), self.build_rows):
            part = rows[lo:lo + self.build_rows]
            accept, alias = alias_table(probs[lo:lo + self.build_rows])  # (n, M)
            # keep column j iff frac(u * M) < accept  <=>  u * M < j + accept (saves a subtraction)
            self.threshold.view(R, M)[part] = column + accept
            resolved = torch.stack([alias, column.expand_as(alias)], -1).reshape(len(part), 2 * M)  # [alias, keep]
            for name, outcome in self._outcomes.items():
                self._source[name].view(R, 2 * M)[part] = torch.gather(outcome[part], 1, resolved)
        self._cache.clear()

    def row_offset(self, rows: torch.Tensor) -> torch.Tensor:
        """A walker's state for its draw from ``rows`` (N,): the slot of column 0."""
        return rows.to(self.index_dtype) * self.width

    def table(self, name: str, dtype: torch.dtype | None = None) -> torch.Tensor:
        """The per-pick ``label``, ``cell`` or ``next`` (row offset) in ``dtype`` (default: as
        stored), cached: a gather then writes straight into an output of that dtype. (Tables are
        indexed by pick ``2 * slot + keep``: the outcome drawn is ``table[pick]``.)"""
        source = self._source[name]
        if dtype is None or dtype == source.dtype:
            return source
        key = (name, dtype)
        if key not in self._cache:
            self._cache[key] = source.to(dtype)
        return self._cache[key]

    def lookup(self, name: str, pick: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
        return self.table(name, dtype).index_select(0, pick)

    def draw(self, offset: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The pick of walkers at row offsets ``offset`` (N,) from uniforms ``u`` (N,) in [0, 1),
        float64: the integer part of ``u * M`` picks the column, its fraction keeps it or takes
        its alias. (torch's float64 uniforms are at most 1 - 2^-53, so ``u * M < M``.)"""
        scaled = u * self.width  # (N,) float64
        slot = offset + scaled.to(self.index_dtype)
        keep = scaled < self.threshold.index_select(0, slot)
        return torch.add(keep, slot, alpha=2)  # 2 * slot + keep

    def step(self, offset: torch.Tensor, u: torch.Tensor, dtype: torch.dtype = torch.long
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One draw per walker: ``(label, cell, next offset)``, each (N,) (the table needs ``next``)."""
        pick = self.draw(offset, u)
        return (self.lookup("label", pick, dtype), self.lookup("cell", pick, dtype),
                self.lookup("next", pick, self.index_dtype))


def _compact(values: torch.Tensor) -> torch.Tensor:
    """``values`` (non-negative integers) in uint8 if they fit, else int32 (else int64), contiguous."""
    top = int(values.max()) if values.numel() else 0
    dtype = torch.uint8 if top < 2**8 else torch.int32 if top < 2**31 else torch.long
    return values.to(dtype).contiguous()


def _reachable(P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The cells each kernel row reaches, ascending, and their probabilities: (A, C, W) each
    (W = the most any row reaches; a shorter row is padded with probability 0)."""
    width = int((P > 0).sum(-1).max())
    order = torch.sort((P <= 0).to(torch.uint8), dim=-1, stable=True).indices[..., :width]  # (A, C, W)
    return order, torch.gather(P, -1, order)


def _check_policy(policy: torch.Tensor, spec: GameSpec) -> None:
    C = spec.num_cells
    if policy.ndim != 3 or policy.shape[1:] != (C, NUM_ACTIONS):
        raise ValueError(f"policy must have shape (N, {C}, {NUM_ACTIONS}) (one x policy per row); "
                         f"got {tuple(policy.shape)}")


def partner_joint_law(policy: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """x's law over the outcomes of :func:`partner_move_table` for K types: (C * K, A * W),
    row ``x * K + k`` for type k in cell x (cell-major: see :func:`partner_move_table`).

    Outcome ``j = a * W + i`` from cell x has probability ``policy[k, x, a] * P[a, x, reach_i]``
    with ``reach_i`` the i-th cell (ascending) that ``P[a, x, .]`` reaches.
    """
    _check_policy(policy, spec)
    _, reach_p = _reachable(single_agent_kernel(spec, device=policy.device))  # (A, C, W)
    joint = policy.to(torch.float64).transpose(0, 1)[..., None] * reach_p.permute(1, 0, 2)[:, None]  # (C, K, A, W)
    return joint.reshape(spec.num_cells * policy.shape[0], -1)


def partner_move_table(policy: torch.Tensor | None, spec: GameSpec, *, num_types: int | None = None,
                       with_next: bool = True, device=None) -> MoveTable:
    """x's moves for K types: rows ``x * K + k``, outcomes ``(a, i-th reachable cell of P[a, x])``.

    ``policy`` (K, C, A) is x's policy per type; the law is :func:`partner_joint_law` (None: a
    bank of ``num_types`` types of no law yet on ``device``, to be filled by ``set_laws``). Outcome
    j = a * W + i of row (x, k) has label a, cell reach_i and (``with_next``) next row
    ``reach_i * K + k`` (x keeps its type), so a walker goes from draw to draw by the ``next``
    table alone. The rows are cell-major because walkers of neighbouring types crowd into the same
    few cells: their gathers then hit nearby memory (for a bank of thousands of types, twice as fast).
    """
    law = partner_joint_law(policy, spec) if policy is not None else None  # validates the shape
    K = policy.shape[0] if policy is not None else int(num_types)
    C, device = spec.num_cells, policy.device if policy is not None else device
    order, _ = _reachable(single_agent_kernel(spec, device=device))  # (A, C, W)
    W = order.shape[-1]
    cells = order.permute(1, 0, 2).reshape(C, 1, NUM_ACTIONS * W).expand(C, K, -1)  # (C, K, A * W)
    types = torch.arange(K, device=device)[None, :, None]
    label = torch.arange(NUM_ACTIONS, device=device).repeat_interleave(W)  # (A * W,)
    next_row = (cells * K + types).reshape(C * K, -1) if with_next else None
    return MoveTable(law, label, cells.reshape(C * K, -1), next_row=next_row, num_rows=C * K)


def kernel_move_table(spec: GameSpec, device=None) -> MoveTable:
    """Moves under the kernel alone (y's, its action given): rows ``a * C + c``, outcomes the cells
    ``P[a, c, .]`` reaches, labelled by their index among them. ``next`` is the landing cell's
    part ``c' * W`` of the next row ``a' * C + c'``: the next action adds ``a' * C * W``."""
    order, reach_p = _reachable(single_agent_kernel(spec, device=device))  # (A, C, W)
    W = order.shape[-1]
    return MoveTable(reach_p.reshape(-1, W), torch.arange(W, device=order.device), order.reshape(-1, W),
                     next_row=order.reshape(-1, W))


class PartnerSampler:
    """Samples episodes of x for a batch of types, each row of a batch naming its type.

    ``policy`` (K, C, A): x's policy for each of K types; the draws go through
    :func:`partner_move_table` (see the module docstring). A walker's whole state is its int32
    row offset; a step is one float64 uniform per row and a short chain of gathers, written
    straight into time-major output rows (uint8 tables for uint8 output).

    Examples:
        >>> from rp_torchrl.game import soft_bellman_policy, theta_grid
        >>> spec = GameSpec()
        >>> sampler = PartnerSampler(soft_bellman_policy(theta_grid(0.5), spec).policy, spec)
        >>> cells, actions = sampler.sample(torch.arange(25).repeat(4), torch.Generator().manual_seed(0))
        >>> cells.shape  # (100, spec.horizon)
        torch.Size([100, 500])
    """

    def __init__(self, policy: torch.Tensor, spec: GameSpec):
        self.spec, self.device = spec, policy.device
        self.moves = partner_move_table(policy, spec)
        self.num_types = policy.shape[0]

    def sample(self, types: torch.Tensor, generator: torch.Generator | None = None, *,
               start: int | torch.Tensor | None = None, horizon: int | None = None, dtype: torch.dtype = torch.long,
               uniforms: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One episode per row of ``types`` (N,) (type indices): ``(x_cells, x_actions)``, (N, T).

        The uniforms of the steps come from ``generator`` (one (N,) draw per step), or are given, float64 in
        [0, 1): ``uniforms`` (T, N), time-major, or in groups of R rows (N / R, T, R), row ``g * R + r``
        reading ``uniforms[g, t, r]`` (e.g. a group per test type and episode, each drawn from the type's own
        stream, so that a row's episode does not depend on the other rows: :mod:`rp_torchrl.game.streams`)."""
        spec, C = self.spec, self.spec.num_cells
        T = spec.horizon if horizon is None else int(horizon)
        N = types.shape[0]
        if uniforms is not None:
            grouped = uniforms.ndim == 3 and uniforms.shape[1] == T and uniforms.shape[0] * uniforms.shape[2] == N
            if uniforms.dtype != torch.float64 or not (grouped or uniforms.shape == (T, N)):
                raise ValueError(f"uniforms must be float64 of shape (T, N) = ({T}, {N}) or (N / R, T, R); "
                                 f"got {uniforms.dtype} {tuple(uniforms.shape)}")
        if T < 1:
            raise ValueError(f"horizon must be an integer >= 1; got {horizon!r}")
        x = torch.as_tensor(spec.start_x if start is None else start, dtype=torch.long, device=self.device).expand(N)
        if x.numel() and (x.min() < 0 or x.max() >= C):
            raise ValueError(f"start must be cell indices in 0..{C - 1}; "
                             f"got values in {x.min().item()}..{x.max().item()}")
        offset = self.moves.row_offset(x * self.num_types + types.to(self.device).long())  # (N,) the walkers' rows
        walk = native.partner_walker(self.moves)
        if walk is None:
            if uniforms is not None and not bool(((uniforms >= 0) & (uniforms < 1)).all()):
                raise ValueError("uniforms must lie in [0, 1)")
            x_cells, x_actions = self._walk(offset, x, T, generator, uniforms, dtype)
            return x_cells.T.contiguous(), x_actions.T.contiguous()
        x_cells, x_actions = self._walk_compiled(walk, offset, x, T, generator, uniforms)
        return x_cells.to(dtype), x_actions.to(dtype)

    def _walk(self, offset: torch.Tensor, x: torch.Tensor, T: int, generator: torch.Generator | None,
              uniforms: torch.Tensor | None, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """The episodes as torch ops, (T, N) each: a step is one draw and three gathers."""
        N, moves = x.shape[0], self.moves
        label, cell = moves.table("label", dtype), moves.table("cell", dtype)
        nxt = moves.table("next", moves.index_dtype)
        # time-major: each step writes one contiguous row, straight from the gathers
        x_cells = torch.empty(T, N, dtype=dtype, device=self.device)
        x_actions = torch.empty(T, N, dtype=dtype, device=self.device)
        x_cells[0] = x
        u = torch.empty(N, dtype=torch.float64, device=self.device)
        for t in range(T):
            if uniforms is None:
                torch.rand(N, generator=generator, dtype=torch.float64, device=self.device, out=u)
            else:
                u = uniforms[t] if uniforms.ndim == 2 else uniforms[:, t].reshape(N)
            pick = moves.draw(offset, u)
            torch.index_select(label, 0, pick, out=x_actions[t])
            if t + 1 < T:
                torch.index_select(cell, 0, pick, out=x_cells[t + 1])
                offset = nxt.index_select(0, pick)
        return x_cells, x_actions

    def _walk_compiled(self, walk, offset: torch.Tensor, x: torch.Tensor, T: int, generator: torch.Generator | None,
                       uniforms: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The same episodes by the compiled walker (:func:`~rp_torchrl.game.native.partner_walker`), uint8
        (N, T) each. A generator's uniforms come a block of steps at a time, in the order of the torch loop's
        one draw a step (a CPU generator's draws of (t, N) are its draws of N, t times)."""
        N = x.shape[0]
        x_cells = torch.empty(N, T, dtype=torch.uint8)
        x_actions = torch.empty(N, T, dtype=torch.uint8)
        x_cells[:, 0] = x
        offset = offset.to(torch.int32).clone()  # moved on in place
        if uniforms is not None:
            walk(offset, uniforms, x_cells, x_actions)
            return x_cells, x_actions
        block = max(1, UNIFORM_BLOCK // max(N, 1))
        for t0 in range(0, T, block):
            walk(offset, torch.rand(min(T, t0 + block) - t0, N, generator=generator, dtype=torch.float64),
                 x_cells, x_actions, t0)
        return x_cells, x_actions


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
    return sampler.sample(torch.arange(policy.shape[0], device=policy.device), generator, start=start, horizon=horizon,
                          dtype=dtype)
