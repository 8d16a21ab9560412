"""GatheringEnv: B instances of the two-agent gathering game, each with its own partner type.

A thin, stateful TorchRL layer on :mod:`rp_torchrl.game`: the kernels, x's soft-Bellman policy
and y's reward come from there; this module only samples them. Agent x moves by its
soft-Bellman policy for its type; agent y's action comes from the input tensordict.

Keys (batch ``[B]``):

* ``observation`` (B, 50) float: one-hot(x) then one-hot(y) (SPEC.md);
* ``x_cell``, ``y_cell`` (B,) int64: the two cells;
* ``x_action`` (B,) int64: the action x took on the last step (-1 right after a reset);
* ``theta`` (B, 2): the true type of each instance's partner (what an oracle would see);
* ``new_partner`` (B, 1) bool: the reset that produced this observation brought a new type;
* ``reward`` (B, 1): ``R(s_t)`` of the state before the move; ``done`` / ``truncated`` after
  ``spec.horizon`` steps (there are no terminal states).

Types: given at construction (fixed for every episode); given at reset through the input
tensordict's ``theta`` (``env.reset(td, set_state=True)``, TorchRL's convention for a reset that
honours a state; rows not being reset keep theirs); or else drawn from ``theta_sampler`` at
every reset. Resets inside rollouts and collectors never read a ``theta`` (TorchRL strips the
state there), so a sampler keeps drawing fresh types. Partial resets (``_reset`` mask)
restart only the masked rows.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..game.kernels import joint_reward, single_agent_kernel
from ..game.soft_bellman import soft_bellman_policy
from ..game.spec import NUM_ACTIONS, GameSpec, check_theta
from .samplers import ThetaSampler, UniformTheta


class GatheringEnv(EnvBase):
    _supports_set_state = True  # a reset may set the partners' types through "theta"

    def __init__(self, spec: GameSpec | None = None, batch_size: int = 1, theta=None,
                 theta_sampler: ThetaSampler | None = None, device="cpu", seed: int | None = None,
                 dtype: torch.dtype = torch.float32):
        if isinstance(batch_size, (tuple, list, torch.Size)):
            if len(batch_size) != 1:
                raise ValueError(f"batch_size must be one integer >= 1 (GatheringEnv has one batch dimension); got {batch_size!r}")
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
        self.theta_sampler = theta_sampler if theta_sampler is not None else UniformTheta()

        # Constant tables on the env's device.
        P = single_agent_kernel(self.game, device=self.device)
        self._kernel_cdf = P.cumsum(-1).to(torch.float64)  # (A, C, C), inverse-CDF sampling of moves
        # Per-instance state.
        self._x = torch.full((B,), self.game.start_x, dtype=torch.long, device=self.device)
        self._y = torch.full((B,), self.game.start_y, dtype=torch.long, device=self.device)
        self._t = torch.zeros(B, dtype=torch.long, device=self.device)
        self._theta = torch.zeros(B, 2, dtype=torch.float64, device=self.device)
        self._policy_cdf = torch.zeros(B, C, NUM_ACTIONS, dtype=torch.float64, device=self.device)
        self._reward_table = torch.zeros(B, C, C, dtype=torch.float64, device=self.device)
        self._has_theta = torch.zeros(B, dtype=torch.bool, device=self.device)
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

    def _assign_theta(self, rows: torch.Tensor, theta: torch.Tensor) -> None:
        theta = theta.to(device=self.device, dtype=torch.float64)
        self._theta[rows] = theta
        self._policy_cdf[rows] = soft_bellman_policy(theta, self.game).policy.cumsum(-1)
        self._reward_table[rows] = joint_reward(theta, self.game)
        self._has_theta[rows] = True

    def _observation(self, new_partner: torch.Tensor, x_action: torch.Tensor) -> TensorDict:
        C = self.game.num_cells
        obs = torch.zeros(self.batch_size[0], 2 * C, dtype=self.obs_dtype, device=self.device)
        obs.scatter_(1, self._x[:, None], 1.0)
        obs.scatter_(1, C + self._y[:, None], 1.0)
        return TensorDict(
            observation=obs,
            x_cell=self._x.clone(),
            y_cell=self._y.clone(),
            x_action=x_action,
            theta=self._theta.clone(),
            new_partner=new_partner[:, None],
            batch_size=self.batch_size,
            device=self.device,
        )

    @staticmethod
    def _sample(cdf_rows: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Inverse-CDF sampling: index of the first cdf entry >= u, per row."""
        return (cdf_rows < u[:, None]).sum(-1).clamp_max(cdf_rows.shape[-1] - 1)

    # ------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        rows = torch.ones(B, dtype=torch.bool, device=self.device) if mask is None else mask.reshape(B).to(self.device)
        given = None if tensordict is None or set_state is False else tensordict.get("theta", None)
        new_partner = torch.zeros(B, dtype=torch.bool, device=self.device)
        if given is not None:
            theta = check_theta(given.to(torch.float64), "theta").reshape(B, 2)
            self._assign_theta(rows, theta[rows])
            new_partner = rows.clone()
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
        self._x[rows] = self.game.start_x
        self._y[rows] = self.game.start_y
        self._t[rows] = 0
        x_action = torch.full((B,), -1, dtype=torch.long, device=self.device)
        out = self._observation(new_partner, x_action)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(-1).to(self.device)
        if action.dtype.is_floating_point or action.dtype == torch.bool:
            raise ValueError(f"action must hold integer action ids in 0..{NUM_ACTIONS - 1}; got dtype {action.dtype}")
        if ((action < 0) | (action >= NUM_ACTIONS)).any():
            raise ValueError(f"action must be in 0..{NUM_ACTIONS - 1}; got {action[(action < 0) | (action >= NUM_ACTIONS)][:5].tolist()}")
        B = self.batch_size[0]
        rows = torch.arange(B, device=self.device)
        reward = self._reward_table[rows, self._x, self._y]  # R(s_t): the state before the move
        u = torch.rand(B, 3, generator=self._rng, dtype=torch.float64, device=self.device)
        x_action = self._sample(self._policy_cdf[rows, self._x], u[:, 0])
        self._x = self._sample(self._kernel_cdf[x_action, self._x], u[:, 1])
        self._y = self._sample(self._kernel_cdf[action, self._y], u[:, 2])
        self._t += 1
        truncated = (self._t >= self.game.horizon)[:, None]
        out = self._observation(torch.zeros(B, dtype=torch.bool, device=self.device), x_action)
        out.set("reward", reward.to(self.obs_dtype)[:, None])
        out.set("done", truncated.clone())
        out.set("terminated", torch.zeros_like(truncated))
        out.set("truncated", truncated)
        return out

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Uniformly random actions of y, drawn from the env's own generator (so that a seeded
        env gives the same rollouts under the random policy too)."""
        action = torch.randint(NUM_ACTIONS, self.batch_size, generator=self._rng, device=self.device)
        if tensordict is None:
            tensordict = TensorDict(batch_size=self.batch_size, device=self.device)
        tensordict.set("action", action)
        return tensordict

    def _set_seed(self, seed: int | None) -> None:
        self._rng = torch.Generator(device=self.device)
        if seed is None:
            self._rng.seed()
        else:
            self._rng.manual_seed(int(seed))
