"""One interface for every policy of agent y: ``psi(s, theta_t)``, as a TensorDict module.

A policy reads the state (``x_cell``, ``y_cell``, or the one-hot ``observation_aug`` for a
network) and the inferred type ``theta_t``, and writes ``action``; a config swaps one for
another in the same pipeline (GatheringEnv -> ThetaTransform -> policy) with no other change.

Every policy also exposes :meth:`TypeConditionedPolicy.action_table`, the stationary policy
``s -> psi(s, theta)`` for given types as a (N, S) table of actions. The exact evaluator of the
protocol (docs/game.md: theta_e is fixed within an episode) computes the expected total reward of an
episode from that table, without sampling y's steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..game.spec import GameSpec


class TypeConditionedPolicy(TensorDictModuleBase):
    """Base class: subclasses implement :meth:`action_table` (and may override :meth:`actions`).

    Examples:
        >>> from tensordict import TensorDict
        >>> class StayPolicy(TypeConditionedPolicy):
        ...     def action_table(self, theta):  # "stay" (action 4) in every joint state, whatever theta
        ...         return torch.full((len(theta), self.spec.num_states), 4)
        >>> policy = StayPolicy()
        >>> policy.in_keys, policy.out_keys
        (['x_cell', 'y_cell', 'theta_t'], ['action'])
        >>> td = TensorDict(x_cell=torch.tensor([0, 12]), y_cell=torch.tensor([24, 3]), theta_t=torch.zeros(2, 2),
        ...                 batch_size=[2])
        >>> policy(td)["action"].tolist()
        [4, 4]
    """

    def __init__(self, spec: GameSpec | None = None, theta_key: str = "theta_t", action_key: str = "action"):
        super().__init__()
        self.spec = spec if spec is not None else GameSpec()
        self.theta_key, self.action_key = theta_key, action_key
        self.in_keys = ["x_cell", "y_cell", theta_key]
        self.out_keys = [action_key]

    #: (P, S) tables of a policy that always plays one of finitely many stationary policies
    #: (a pool, a fixed policy); None otherwise. The exact evaluator then needs G only per
    #: (type, candidate) pair.
    candidate_tables: torch.Tensor | None = None

    def action_table(self, theta: torch.Tensor) -> torch.Tensor:
        """The stationary policy ``s -> psi(s, theta)`` for each type, (N, S) int64, ``s = x * C + y``."""
        raise NotImplementedError

    def episode_tables(self, inferred: TensorDictBase) -> torch.Tensor:
        """The stationary policy played for a whole episode, given what inference emits at its
        start (``theta_t``, and ``theta_posterior`` for modules that have one), (N, S)."""
        if self.candidate_tables is not None:
            return self.candidate_tables[self.choose(inferred)]
        return self.action_table(inferred.get(self.theta_key))

    def choose(self, inferred: TensorDictBase) -> torch.Tensor:
        """Index into ``candidate_tables`` for each row (finite-candidate policies only)."""
        raise NotImplementedError(f"{type(self).__name__} has no finite set of candidate policies")

    def actions(self, state: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """``psi(s, theta)`` for a batch of joint states (N,) and types (N, 2)."""
        unique, inverse = torch.unique(theta, dim=0, return_inverse=True)
        tables = self.action_table(unique)
        return tables[inverse, state]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        C = self.spec.num_cells
        state = tensordict.get("x_cell") * C + tensordict.get("y_cell")
        theta = tensordict.get(self.theta_key)
        batch = state.shape
        action = self.actions(state.reshape(-1), theta.reshape(-1, 2))
        tensordict.set(self.action_key, action.reshape(batch))
        return tensordict
