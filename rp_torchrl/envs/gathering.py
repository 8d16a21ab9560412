"""GatheringEnv: B instances of the two-agent gathering game, each with its own partner type.

A thin, stateful TorchRL layer on :mod:`rp_torchrl.game`: the kernels, x's soft-Bellman policy
and y's reward come from there; this module only samples them. Agent x moves by its
soft-Bellman policy for its type; agent y's action comes from the input tensordict.

Keys (batch ``[B]``):

* ``observation`` (B, 50) float: one-hot(x) then one-hot(y) (docs/game.md);
* ``x_cell``, ``y_cell`` (B,) int64: the two cells;
* ``x_action`` (B,) int64: the action x took on the last step (-1 right after a reset);
* ``theta`` (B, 2): the true type of each instance's partner (what an oracle would see);
* ``new_partner`` (B, 1) bool: the reset that produced this observation brought a new type;
* ``reward`` (B, 1): ``R(s_t)`` of the state before the move; ``done`` / ``truncated`` after
  ``spec.horizon`` steps (there are no terminal states).

Partner models (docs/partners.md): with ``partner=`` a
:class:`~rp_torchrl.game.partners.Population` (sliced to the env's test types, ``B = K * runs`` rows,
row ``k * runs + r``), x's table and true type in each row's episode come from the population's bank,
the one the exact evaluator and x's sampler read (its first reset is the partner's first episode; a
table that changes between episodes is swapped in at the reset, ``new_partner`` staying false).

Types: given at construction (fixed for every episode); given at reset through the input
tensordict's ``theta`` (``env.reset(td, set_state=True)``, TorchRL's convention for a reset that
honours a state; rows not being reset keep theirs); or else drawn from ``theta_sampler`` at
every reset. Resets inside rollouts and collectors never read a ``theta`` (TorchRL strips the
state there), so a sampler keeps drawing fresh types. Partial resets (``_reset`` mask)
restart only the masked rows.

Moves are drawn by :class:`~rp_torchrl.game.sampling.MoveTable` (Walker alias tables), the same
primitive :class:`~rp_torchrl.game.sampling.PartnerSampler` uses for x: x's action and next cell
together from one uniform, y's next cell from another; both uniforms come from one ``torch.rand``
call on the env's generator, so a seed fixes every rollout. On the CPU the step runs compiled
(:func:`rp_torchrl.game.native.gathering_step`, the same draws and bits) where the C code can be
built; else, and on other devices, as the same chain of torch ops.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..game import native
from ..game.kernels import joint_reward
from ..game.partners import Population
from ..game.sampling import kernel_move_table, partner_joint_law, partner_move_table
from ..game.soft_bellman import soft_bellman_policy
from ..game.spec import NUM_ACTIONS, GameSpec, check_theta
from .samplers import ThetaSampler, UniformTheta


class GatheringEnv(EnvBase):
    """B instances of the gathering game in one batch (see the module docstring for the keys).

    Both agents move through :class:`~rp_torchrl.game.sampling.MoveTable` alias tables: x by
    :func:`~rp_torchrl.game.sampling.partner_move_table` rows (cell, type) over its joint
    outcomes (action, next cell), the very primitive that
    :class:`~rp_torchrl.game.sampling.PartnerSampler` steps; y by the kernel's table per
    (action, cell). x's tables and y's rewards are kept once per distinct type in play (a bank
    of B slots, refilled at resets that bring new types), so 4410 partners of 441 types gather
    from 441 types' tables. A step draws both uniforms with one ``torch.rand`` call and is a
    fixed chain of about 30 batched ops (on the CPU one compiled call, the same bits); the output
    TensorDict is built without re-validation.

    State tensors (cells, types) are replaced, never written in place, so the returned
    tensordicts may share them without copies: a later step cannot change an earlier output.

    Examples:
        >>> env = GatheringEnv(batch_size=4096, seed=0)
        >>> td = env.reset()
        >>> td["action"] = torch.randint(5, (4096,))
        >>> td, td_next = env.step_and_maybe_reset(td)
        >>> td["next", "observation"].shape
        torch.Size([4096, 50])
    """

    _supports_set_state = True  # a reset may set the partners' types through "theta"

    def __init__(self, spec: GameSpec | None = None, *, batch_size: int = 1, theta=None,
                 theta_sampler: ThetaSampler | None = None, device="cpu", seed: int | None = None,
                 dtype: torch.dtype = torch.float32, partner: Population | None = None):
        if isinstance(batch_size, (tuple, list, torch.Size)):
            if len(batch_size) != 1:
                raise ValueError("batch_size must be one integer >= 1 (GatheringEnv has one batch dimension); "
                                 f"got {batch_size!r}")
            batch_size = batch_size[0]
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1; got {batch_size!r}")
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.game = spec if spec is not None else GameSpec()
        self.obs_dtype = dtype
        B, C = batch_size, self.game.num_cells
        if theta is not None:
            theta = check_theta(torch.as_tensor(theta, dtype=torch.float64), "theta")
            if theta.ndim == 1:
                theta = theta.expand(B, 2)
            if theta.shape != (B, 2):
                raise ValueError(f"theta must have shape (2,) or (batch_size, 2) = ({B}, 2); got {tuple(theta.shape)}")
        self._fixed_theta = None if theta is None else theta.to(self.device).clone()
        self._partner = None if partner is None else self._check_partner(partner, B, self._fixed_theta)
        self.theta_sampler = theta_sampler if theta_sampler is not None else UniformTheta()

        # Constant tables on the env's device.
        self._y_moves = kernel_move_table(self.game, device=self.device)  # rows a * C + y, W outcomes
        idx = torch.arange(C * C, device=self.device)
        # one-hot observation of every joint state s = x * C + y: a step gathers B rows of it
        self._obs_table = torch.zeros(C * C, 2 * C, dtype=dtype, device=self.device)
        self._obs_table[idx, idx // C] = 1.0
        self._obs_table[idx, C + idx % C] = 1.0
        # Per-instance state (replaced, not written in place: see the class docstring).
        self._x = torch.full((B,), self.game.start_x, dtype=torch.long, device=self.device)
        self._y = torch.full((B,), self.game.start_y, dtype=torch.long, device=self.device)
        self._s = self._x * C + self._y  # the joint state, for the reward and the observation
        self._t = torch.zeros(B, dtype=torch.long, device=self.device)
        self._theta = torch.zeros(B, 2, dtype=torch.float64, device=self.device)
        # Tables per type live in a bank of B slots, one per distinct type in play: instances of
        # the same type share one (the protocol's 4410 partners are 441 types), so the tables a
        # step gathers from stay small. They are cell-major (row = cell * B + slot): instances
        # crowd into few cells, so their gathers hit nearby memory.
        self._slot = torch.arange(B, device=self.device)  # (B,) each instance's slot
        # x's moves: row x * B + slot, laws set when a reset assigns the types (x's offset is
        # computed from its cell, so no "next" table)
        self._x_moves = partner_move_table(None, self.game, num_types=B, with_next=False, device=self.device)
        self._x_base = self._x_moves.row_offset(self._slot)  # (B,) offset of (cell 0, slot): x's = this + x * B * M
        self._x_offset = self._x_base + self._x * (B * self._x_moves.width)
        self._y_offset = self._y * self._y_moves.width  # y's offset in its table, without the action's part
        # y's reward R(x, y) per slot, flat, state-major: entry s * B + slot
        self._reward_flat = torch.zeros(C * C * B, dtype=dtype, device=self.device)
        self._has_theta = torch.zeros(B, dtype=torch.bool, device=self.device)
        self._episode = torch.zeros(B, dtype=torch.long, device=self.device)  # each row's episode (partner=)
        self._bank = torch.full((B,), -1, dtype=torch.long, device=self.device)  # each row's bank table (partner=)
        self._make_specs()
        self.set_seed(seed)

    # ----------------------------------------------------------------- specs
    def _make_specs(self):
        B, C = self.batch_size[0], self.game.num_cells
        shape = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=(B, 2 * C), dtype=self.obs_dtype, device=self.device),
            x_cell=Categorical(C, shape=shape, dtype=torch.long, device=self.device),
            y_cell=Categorical(C, shape=shape, dtype=torch.long, device=self.device),
            x_action=Bounded(-1, NUM_ACTIONS - 1, shape=shape, dtype=torch.long, device=self.device),
            theta=Bounded(-1.0, 1.0, shape=(B, 2), dtype=torch.float64, device=self.device),
            new_partner=Categorical(2, shape=(B, 1), dtype=torch.bool, device=self.device),
            shape=shape,
            device=self.device,
        )
        # "theta" is also a state entry, so that TransformedEnv passes it on to an explicit reset.
        self.state_spec = Composite(
            theta=Bounded(-1.0, 1.0, shape=(B, 2), dtype=torch.float64, device=self.device),
            shape=shape,
            device=self.device,
        )
        self.action_spec = Categorical(NUM_ACTIONS, shape=shape, dtype=torch.long, device=self.device)
        self.reward_spec = Unbounded(shape=(B, 1), dtype=self.obs_dtype, device=self.device)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(B, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(B, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(B, 1), dtype=torch.bool, device=self.device),
            shape=shape,
            device=self.device,
        )

    # --------------------------------------------------------------- helpers
    @property
    def theta(self) -> torch.Tensor:
        """The current true types (B, 2), float64."""
        return self._theta.clone()

    @property
    def reward_table(self) -> torch.Tensor:
        """y's reward ``R(x, y)`` of each instance, (B, C, C), in the observation dtype."""
        C = self.game.num_cells
        return self._reward_flat.view(C, C, -1)[:, :, self._slot].permute(2, 0, 1)

    def _check_partner(self, partner: Population, B: int, theta: torch.Tensor | None) -> Population:
        K = len(partner.first)
        if B % K:
            raise ValueError(f"partner: batch_size must be a multiple of the population's {K} test types "
                             f"(rows k * runs + r); got {B}")
        if partner.cells is not None:
            raise ValueError("partner: a replayed x (partner=replay) cannot move in the env; use eval.mode=exact")
        runs = B // K
        if partner.switch is not None and partner.switch.shape[1] != runs:
            raise ValueError(f"partner: the population has {partner.switch.shape[1]} runs per type; the env's "
                             f"batch_size {B} gives {runs}")
        types = partner.types.to(self.device, torch.float64).repeat_interleave(runs, 0)
        if theta is not None and not torch.equal(theta, types):
            raise ValueError("partner: theta must be None or the population's first types (one per row)")
        self._runs = runs
        return dataclasses.replace(partner, thetas=partner.thetas.to(self.device, torch.float64),
                                   policies=partner.policies.to(self.device, torch.float64),
                                   first=partner.first.to(self.device),
                                   switch=None if partner.switch is None else partner.switch.to(self.device),
                                   after=None if partner.after is None else partner.after.to(self.device))

    def _partner_reset(self, rows: torch.Tensor) -> torch.Tensor:
        """Rows ``rows`` (bool (B,)) begin an episode of their population partner: their first one at
        the first reset, the next one after; a row whose table changes gets it. Returns the rows that
        met a new partner (their first reset)."""
        first = rows & ~self._has_theta
        self._episode = torch.where(first, 0, torch.where(rows, self._episode + 1, self._episode))
        partner = self._partner
        bank = partner.first.repeat_interleave(self._runs)  # (B,) each row's table now
        if not partner.stationary:
            bank = torch.where(self._episode >= partner.switch.reshape(-1), partner.after.reshape(-1), bank)
        change = rows & (bank != self._bank)
        if change.any():
            which = bank[change]
            self._assign_theta(change, partner.thetas[which], partner.policies[which], which)
            self._bank = torch.where(change, bank, self._bank)
        return first

    def _assign_theta(self, rows: torch.Tensor, theta: torch.Tensor, policy: torch.Tensor | None = None,
                      keys: torch.Tensor | None = None) -> None:
        """Instances ``rows`` (bool mask (B,)) get the types ``theta`` (n, 2): x's policy (``policy``
        (n, C, A) where given, rows with equal ``keys`` (n,) sharing one; else the soft-Bellman policy of
        the type), its move tables and y's reward table, each computed once per distinct type and
        stored in a slot that no other instance uses."""
        theta = theta.to(device=self.device, dtype=torch.float64)
        index = rows.nonzero()[:, 0]  # (n,)
        if policy is None:
            distinct, which = torch.unique(theta, dim=0, return_inverse=True)  # (n', 2), (n,)
        else:
            _, which = torch.unique(keys, return_inverse=True)  # (n,)
            lead = torch.full((int(which.max()) + 1,), len(which), dtype=torch.long, device=self.device)
            lead = lead.scatter_reduce(0, which, torch.arange(len(which), device=self.device), "amin")  # (n',)
            distinct, policy = theta[lead], policy[lead]
        B, C, n = self.batch_size[0], self.game.num_cells, len(distinct)
        # free slots: those no instance keeps (n' <= n of them at least, the rows' own included)
        in_use = torch.zeros(B, dtype=torch.bool, device=self.device)
        in_use[self._slot[~rows]] = True
        slots = (~in_use).nonzero()[:n, 0]  # (n',), lowest first: a compact bank
        if policy is None:
            policy = soft_bellman_policy(distinct, self.game).policy  # (n', C, A)
        cells = torch.arange(C, device=self.device)[:, None]
        self._x_moves.set_laws((cells * B + slots).reshape(-1), partner_joint_law(policy, self.game))
        reward = joint_reward(distinct, self.game).to(self.obs_dtype).reshape(n, C * C)  # (n', C * C)
        self._reward_flat.view(C * C, B)[:, slots] = reward.T
        # new tensors, not in-place writes: outputs share the old ones
        self._slot = self._slot.index_put((index,), slots[which])
        self._x_base = self._x_moves.row_offset(self._slot)
        self._theta = self._theta.index_put((index,), theta)
        self._has_theta[index] = True

    def _output(self, x_action: torch.Tensor, new_partner: torch.Tensor, observation: torch.Tensor | None = None,
                **extra: torch.Tensor) -> TensorDict:
        """The observation keys of the current state (and ``extra``), in a fresh TensorDict."""
        if observation is None:
            observation = self._obs_table.index_select(0, self._s)
        # every value already has its spec's shape, dtype and device: skip TensorDict's checks
        return TensorDict._new_unsafe(
            dict(observation=observation, x_cell=self._x, y_cell=self._y,
                 x_action=x_action, theta=self._theta, new_partner=new_partner, **extra),
            batch_size=self.batch_size, device=self.device)

    # ------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool | None = None,
               **kwargs) -> TensorDictBase:
        B, C = self.batch_size[0], self.game.num_cells
        mask = None if tensordict is None else tensordict.get("_reset", None)
        rows = torch.ones(B, dtype=torch.bool, device=self.device) if mask is None else mask.reshape(B).to(self.device)
        given = None if tensordict is None or set_state is False else tensordict.get("theta", None)
        new_partner = torch.zeros(B, dtype=torch.bool, device=self.device)
        if given is not None:
            theta = check_theta(given.to(torch.float64), "theta").reshape(B, 2)
            self._assign_theta(rows, theta[rows])
            new_partner = rows.clone()
        elif self._partner is not None:
            new_partner = self._partner_reset(rows)
        elif self._fixed_theta is not None:
            first = rows & ~self._has_theta
            if first.any():
                self._assign_theta(first, self._fixed_theta[first])
                new_partner = first
        else:
            n = int(rows.sum())
            if n:
                self._assign_theta(rows, self.theta_sampler(n, self._rng, self.device))
                new_partner = rows.clone()
        # new state tensors (torch.where), so earlier outputs that share the old ones keep their values
        self._x = torch.where(rows, self.game.start_x, self._x)
        self._y = torch.where(rows, self.game.start_y, self._y)
        self._s = self._x * C + self._y
        self._x_offset = self._x_base + self._x * (B * self._x_moves.width)
        self._y_offset = self._y * self._y_moves.width
        self._t.masked_fill_(rows, 0)  # internal only: never part of an output
        x_action = torch.full((B,), -1, dtype=torch.long, device=self.device)
        out = self._output(x_action, new_partner[:, None])
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(-1).to(self.device)  # (B,)
        if action.dtype.is_floating_point or action.dtype == torch.bool:
            raise ValueError(f"action must hold integer action ids in 0..{NUM_ACTIONS - 1}; got dtype {action.dtype}")
        if self.device.type != "cpu":  # there an out-of-range gather is a device-side assert: check first
            low, high = torch.aminmax(action)
            if int(low) < 0 or int(high) >= NUM_ACTIONS:
                self._refuse(action)
        B = self.batch_size[0]
        u = torch.rand(2, B, generator=self._rng, dtype=torch.float64, device=self.device)  # x's draw, y's draw
        try:  # the compiled step where it runs (the same bits), else the same chain as torch ops
            moved = native.gathering_step(u, action, self._y_moves, self._x_moves, self._reward_flat, self._slot,
                                          self._x_offset, self._y_offset, self._s, self._x_base, self.game.num_cells,
                                          self._t, self.game.horizon)
            if moved is None:
                moved = self._moved(action, u)
        except IndexError:  # an action outside 0..A-1 (on the CPU the gathers are the range check)
            self._refuse(action)
        self._x, self._y, self._s = moved.x, moved.y, moved.s
        self._x_offset, self._y_offset = moved.x_offset, moved.y_offset
        return self._output(moved.x_action, moved.new_partner, observation=moved.observation, reward=moved.reward,
                            done=moved.done, terminated=moved.terminated, truncated=moved.truncated)

    def _moved(self, action: torch.Tensor, u: torch.Tensor) -> native.Moved:
        """:func:`~rp_torchrl.game.native.gathering_step` as torch ops: y first, before any state changes
        (its table lookup is also the range check of the actions: an action outside 0..A-1 puts the row
        offset outside y's table), then the reward of the state before the move, then x; the step count
        ``_t`` is incremented in place."""
        B, C = self.batch_size[0], self.game.num_cells
        x_moves, y_moves = self._x_moves, self._y_moves
        pick = y_moves.draw(torch.add(self._y_offset, action, alpha=C * y_moves.width), u[1])  # row a * C + y
        y, y_offset = y_moves.lookup("cell", pick, torch.long), y_moves.lookup("next", pick)
        reward = self._reward_flat.index_select(0, torch.add(self._slot, self._s, alpha=B))  # R(s_t): before the move
        pick = x_moves.draw(self._x_offset, u[0])  # x's (action, next cell) from one uniform
        x_action = x_moves.lookup("label", pick).long()  # uint8 tables: an eighth of the bytes to gather
        x = x_moves.lookup("cell", pick).long()
        s = x * C + y
        self._t += 1
        truncated = (self._t >= self.game.horizon)[:, None]  # (B, 1)
        return native.Moved(x, y, s, torch.add(self._x_base, x, alpha=B * x_moves.width), y_offset, x_action,
                            reward[:, None], self._obs_table.index_select(0, s), truncated, truncated.clone(),
                            torch.zeros_like(truncated), torch.zeros_like(truncated))

    @staticmethod
    def _refuse(action: torch.Tensor) -> None:
        bad = action[(action < 0) | (action >= NUM_ACTIONS)]
        raise ValueError(f"action must be in 0..{NUM_ACTIONS - 1}; got {bad[:5].tolist()}")

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Uniformly random actions of y, drawn from the env's own generator (so that a seeded
        env gives the same rollouts under the random policy too)."""
        action = torch.randint(NUM_ACTIONS, self.batch_size, generator=self._rng, device=self.device)
        if tensordict is None:
            tensordict = TensorDict(batch_size=self.batch_size, device=self.device)
        tensordict.set("action", action)
        return tensordict

    # ----------------------------------------------------------------- resuming a rollout
    def snapshot(self) -> dict:
        """The env as it is (per-instance state, the partners' move tables, the generator's state), as plain
        tensors: :meth:`restore` on an env built with the same arguments continues from here exactly."""
        return {"env": _tensor_attributes(self), "x_moves": _tensor_attributes(self._x_moves),
                "rng": self._rng.get_state()}

    def restore(self, snapshot: dict) -> None:
        """Continue from a :meth:`snapshot` (of an env built with the same arguments)."""
        for obj, saved in ((self, snapshot["env"]), (self._x_moves, snapshot["x_moves"])):
            for name, value in saved.items():
                current = getattr(obj, name)
                if isinstance(current, dict):
                    setattr(obj, name, {k: v.to(self.device) for k, v in value.items()})
                else:
                    setattr(obj, name, value.to(self.device))
        self._x_moves._cache.clear()  # tables converted from the replaced ones
        self._rng.set_state(snapshot["rng"])

    def _set_seed(self, seed: int | None) -> None:
        self._rng = torch.Generator(device=self.device)
        if seed is None:
            self._rng.seed()
        else:
            self._rng.manual_seed(int(seed))


def _tensor_attributes(obj) -> dict:
    """``obj``'s tensor attributes and its dicts of tensors (string keys), cloned."""
    out = {}
    for name, value in vars(obj).items():
        if isinstance(value, torch.Tensor):
            out[name] = value.clone()
        elif isinstance(value, dict) and value and all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                                       for k, v in value.items()):
            out[name] = {k: v.clone() for k, v in value.items()}
    return out
