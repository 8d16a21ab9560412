"""One interface for every way of estimating the partner's type theta from what y observes.

A :class:`TypeInference` module is stateless: the state of its estimates (one per batch
element) lives in a TensorDict that the module creates and updates, so one instance serves
both paths that use it:

* the :class:`~rp_torchrl.envs.ThetaTransform` on :class:`~rp_torchrl.envs.GatheringEnv`
  (state in the transform's buffers, fed step by step during ``env.rollout`` or a collector);
* standalone, on whole episodes of x: :func:`~rp_torchrl.inference.run.inference_pass`, the one
  loop that the exact evaluator, :func:`~rp_torchrl.inference.evaluation.simulate_inference` and
  :meth:`TypeInference.infer` share, feeds chunks of episodes to :meth:`run_episodes`.

Life cycle of one batch element: ``new_partner`` (back to the prior, theta_1), then for every
episode ``start_episode``, ``observe`` for each step t = 0..T-1 (x's cell x_t and the action
a_t it took there), ``end_episode`` (the between-episodes update). ``estimate`` gives theta_t at
any point; modules whose ``update_every == "step"`` change it after every observed step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from ..game.spec import NUM_ACTIONS, GameSpec, check_theta, theta_tensor
from ..game.streams import stream_generators
from ..game.theta_samplers import UniformTheta
from .run import given_episodes, inference_pass

UPDATE_MODES = ("episode", "step")


def check_trajectories(x_cells: torch.Tensor, x_actions: torch.Tensor | None, num_cells: int) -> None:
    """Refuse trajectories of mismatched shapes or with cells / actions out of range."""
    if x_actions is not None and x_cells.shape != x_actions.shape:
        raise ValueError(f"x_cells and x_actions must have the same shape; got {tuple(x_cells.shape)} and "
                         f"{tuple(x_actions.shape)}")
    if x_cells.dtype.is_floating_point or (x_actions is not None and x_actions.dtype.is_floating_point):
        raise ValueError("x_cells and x_actions must be integer tensors")
    if x_cells.numel():
        low, high = torch.aminmax(x_cells)
        if low < 0 or high >= num_cells:
            raise ValueError(f"x_cells must be cell indices in 0..{num_cells - 1}; "
                             f"got values in {low.item()}..{high.item()}")
    if x_actions is not None and x_actions.numel():
        low, high = torch.aminmax(x_actions)
        if low < 0 or high >= NUM_ACTIONS:
            raise ValueError(f"x_actions must be action ids in 0..{NUM_ACTIONS - 1}; "
                             f"got values in {low.item()}..{high.item()}")


class TypeInference(nn.Module):
    """Base class. Subclasses implement the state and its updates; see the module docstring.

    Examples:
        The life cycle of the module docstring, on a concrete module (a posterior over Theta_1.0's
        9 points), for two partners who both show x heading right along the top row, to fruit 1:

        >>> from rp_torchrl.inference import BayesInference
        >>> module = BayesInference(grid_step=1.0)
        >>> everyone = torch.ones(2, dtype=torch.bool)
        >>> state = module.new_partner(module.init_state(2), everyone)  # both at the prior
        >>> module.estimate(state).tolist()
        [[0.0, 0.0], [0.0, 0.0]]
        >>> state = module.start_episode(state, everyone)
        >>> for t, cell in enumerate([0, 1, 2, 3]):  # step t: x at cell, then action 3 ("right")
        ...     state = module.observe(state, torch.full((2,), t), torch.full((2,), cell), torch.full((2,), 3))
        >>> state = module.end_episode(state, everyone)  # update_every="episode": theta_t changes here
        >>> theta = module.estimate(state)
        >>> theta.shape, theta.dtype, bool((theta[:, 0] > theta[:, 1]).all())  # fruit 1 valued above fruit 2
        (torch.Size([2, 2]), torch.float64, True)
    """

    update_every: str = "episode"
    posterior_size: int | None = None  # length of the posterior vector, for modules that have one
    # False for modules whose estimate never depends on what x does (oracle, fixed, random): an
    # evaluator need not sample x's episodes for them.
    observes: bool = True

    def __init__(self, spec: GameSpec | None = None):
        super().__init__()
        self.spec = spec if spec is not None else GameSpec()

    # --- state -------------------------------------------------------------
    def init_state(self, batch_size: int, device=None) -> TensorDict:
        """A fresh state for ``batch_size`` partners, each at the prior."""
        raise NotImplementedError

    def new_partner(self, state: TensorDict, mask: torch.Tensor, true_theta: torch.Tensor | None = None,
                    partner_keys: torch.Tensor | None = None) -> TensorDict:
        """Masked elements face a new partner: back to the prior. ``true_theta`` is offered for
        the oracle; ``partner_keys`` (N,) int64, where given, names each partner within its
        protocol (type index in the grid * runs + run), for modules that draw something per partner
        (:class:`RandomInference`): their draws then do not depend on the batch. Other modules ignore both."""
        fresh = self.init_state(state.batch_size[0], state.device)
        state[mask] = fresh[mask]
        return state

    def start_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        """Masked elements begin an episode: clear per-episode accumulators (default: none)."""
        return state

    def observe(self, state: TensorDict, t: torch.Tensor, x_cell: torch.Tensor, x_action: torch.Tensor,
                mask: torch.Tensor | None = None) -> TensorDict:
        """Record step ``t`` (0-based within the episode, (N,)): x was at ``x_cell`` and took ``x_action``."""
        return state

    def end_episode(self, state: TensorDict, mask: torch.Tensor) -> TensorDict:
        """The between-episodes update for the masked elements (default: none)."""
        return state

    def estimate(self, state: TensorDict) -> torch.Tensor:
        """theta_t, (N, 2) float64."""
        raise NotImplementedError

    def posterior(self, state: TensorDict) -> torch.Tensor | None:
        """Posterior weights over the module's grid, (N, posterior_size), or None."""
        return None

    def estimate_and_posterior(self, state: TensorDict) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(estimate(state), posterior(state))``; modules whose estimate is made from the posterior
        override it to compute the posterior once (the transform asks for both at every step)."""
        return self.estimate(state), self.posterior(state)

    # --- whole episodes ------------------------------------------------------
    def observe_episode(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor) -> TensorDict:
        """Record one whole episode per element (N, T). Subclasses vectorise this; the default
        is exactly the step-by-step path of the transform."""
        N, T = x_cells.shape
        for t in range(T):
            step = torch.full((N,), t, dtype=torch.long, device=x_cells.device)
            state = self.observe(state, step, x_cells[:, t], x_actions[:, t])
        return state

    def _check_chunk(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor) -> None:
        """Refuse a chunk of episodes that is not (N, n, T) for this state's N, or out of range."""
        if x_cells.ndim != 3 or x_cells.shape[0] != state.batch_size[0]:
            raise ValueError(f"x_cells must have shape (N, n, T) with N = {state.batch_size[0]}; "
                             f"got {tuple(x_cells.shape)}")
        check_trajectories(x_cells, x_actions, self.spec.num_cells)

    def run_episodes(self, state: TensorDict, x_cells: torch.Tensor, x_actions: torch.Tensor, *,
                     with_posterior: bool = False) -> tuple[TensorDict, torch.Tensor, torch.Tensor | None]:
        """n whole episodes per row, in order (``x_cells``, ``x_actions``: (N, n, T)), each one framed
        by ``start_episode`` / ``end_episode``: the new state, the estimate after each episode
        (N, n, 2) and, if asked and the module has one, the posterior after each (N, n, posterior_size).

        This default is exactly the step-by-step life cycle of the module docstring; modules
        override it to batch the work over the chunk (the result must be the same).
        """
        self._check_chunk(state, x_cells, x_actions)
        N, n, _ = x_cells.shape
        everyone = torch.ones(N, dtype=torch.bool, device=x_cells.device)
        thetas, posteriors = [], []
        for j in range(n):
            state = self.start_episode(state, everyone)
            state = self.observe_episode(state, x_cells[:, j].long(), x_actions[:, j].long())
            state = self.end_episode(state, everyone)
            theta, posterior = self.estimate_and_posterior(state) if with_posterior else (self.estimate(state), None)
            thetas.append(theta)
            posteriors.append(posterior)
        posterior = torch.stack(posteriors, 1) if with_posterior and self.posterior_size is not None else None
        return state, torch.stack(thetas, 1), posterior

    @torch.no_grad()
    def infer(self, x_cells: torch.Tensor, x_actions: torch.Tensor,
              true_theta: torch.Tensor | None = None) -> torch.Tensor:
        """Standalone path: estimates before each of E episodes and after the last, (N, E + 1, 2).

        ``x_cells`` and ``x_actions`` are (N, E, T): x's cell at each step and the action it took.
        A thin wrapper of :func:`~rp_torchrl.inference.run.inference_pass` on given episodes.
        """
        if x_cells.ndim != 3:
            raise ValueError(f"x_cells must have shape (N, E, T); got {tuple(x_cells.shape)}")
        check_trajectories(x_cells, x_actions, self.spec.num_cells)
        N, E, _ = x_cells.shape
        return inference_pass({"m": self}, rows=N, episodes=E, draw=given_episodes(x_cells, x_actions), per_draw=E,
                              true_theta=true_theta, device=x_cells.device)["m"]


class OracleInference(TypeInference):
    """Emits the true type (the reference: what perfect inference would give).

    Examples:
        >>> module = OracleInference()
        >>> true_theta = torch.tensor([[0.5, -1.0], [0.0, 1.0]], dtype=torch.float64)
        >>> state = module.new_partner(module.init_state(2), torch.ones(2, dtype=torch.bool), true_theta)
        >>> module.estimate(state).tolist()
        [[0.5, -1.0], [0.0, 1.0]]
    """

    observes = False

    def init_state(self, batch_size, device=None):
        return TensorDict(theta=torch.zeros(batch_size, 2, dtype=torch.float64, device=device), batch_size=[batch_size])

    def new_partner(self, state, mask, true_theta=None, partner_keys=None):
        if true_theta is None:
            raise ValueError("OracleInference needs the true theta of every new partner (true_theta=None was given)")
        state["theta"][mask] = check_theta(true_theta, "true_theta").to(state["theta"])[mask]
        return state

    def estimate(self, state):
        return state["theta"].clone()


class FixedInference(TypeInference):
    """Emits a constant theta (e.g. (0, 0), the prior of MCE-IRL, or a chosen type).

    Examples:
        >>> module = FixedInference(theta=(0.5, -0.25))
        >>> module.estimate(module.init_state(3)).tolist()
        [[0.5, -0.25], [0.5, -0.25], [0.5, -0.25]]
    """

    observes = False

    def __init__(self, spec: GameSpec | None = None, theta=(0.0, 0.0)):
        super().__init__(spec)
        theta = check_theta(theta_tensor(theta, "inference.theta"), "inference.theta")
        if theta.shape != (2,):
            raise ValueError(f"inference.theta must be one type, a pair [theta_1, theta_2]; "
                             f"got shape {tuple(theta.shape)}")
        self.register_buffer("theta", theta)

    def init_state(self, batch_size, device=None):
        return TensorDict(batch_size=[batch_size], device=device)

    def new_partner(self, state, mask, true_theta=None, partner_keys=None):
        return state

    def estimate(self, state):
        return (self.theta.to(state.device if state.device is not None else self.theta.device)
                .expand(state.batch_size[0], 2).clone())


class RandomInference(TypeInference):
    """Draws one theta per partner from a sampler (uniform on Theta by default) and keeps it.

    With a best-response policy this is the Rand baseline of docs/game.md: a type drawn uniformly
    per run, acted on throughout.

    Examples:
        >>> module = RandomInference(seed=0)
        >>> state = module.new_partner(module.init_state(3), torch.ones(3, dtype=torch.bool))
        >>> theta = module.estimate(state)  # one uniform draw per partner, kept
        >>> theta.shape, bool((theta.abs() <= 1).all())
        (torch.Size([3, 2]), True)
        >>> keys = torch.tensor([7, 8, 9])  # partner keys: each partner's draw is its own
        >>> three = module.new_partner(module.init_state(3), torch.ones(3, dtype=torch.bool), partner_keys=keys)
        >>> one = module.new_partner(module.init_state(1), torch.ones(1, dtype=torch.bool), partner_keys=keys[1:2])
        >>> torch.equal(three["theta"][1], one["theta"][0])  # whatever else shares the batch
        True
    """

    observes = False

    def __init__(self, spec: GameSpec | None = None, sampler=None, seed: int = 0):
        super().__init__(spec)
        self.sampler = sampler if sampler is not None else UniformTheta()
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ValueError(f"inference.seed must be an integer (the run's seed by default); got {seed!r}")
        self.seed = seed
        self.generator = torch.Generator().manual_seed(self.seed)

    def init_state(self, batch_size, device=None):
        return TensorDict(theta=torch.zeros(batch_size, 2, dtype=torch.float64, device=device), batch_size=[batch_size])

    def new_partner(self, state, mask, true_theta=None, partner_keys=None):
        n = int(mask.sum())
        if not n:
            return state
        if partner_keys is None:  # one stream for the batch, in row order
            state["theta"][mask] = self.sampler(n, self.generator).to(state["theta"])
        else:  # one stream per partner: the same draw whatever else shares the batch (eval.shard)
            keys = partner_keys.reshape(-1)[mask.reshape(-1)].tolist()
            drawn = [self.sampler(1, generator) for generator in stream_generators(self.seed, keys)]
            state["theta"][mask] = torch.cat(drawn).to(state["theta"])
        return state

    def estimate(self, state):
        return state["theta"].clone()
