"""ThetaTransform: appends the inferred type theta_t to GatheringEnv's observation.

The source of theta_t is any :class:`~rp_torchrl.inference.TypeInference` module (the true
type, a constant, sequential MCE-IRL, the Bayesian posterior, ...): the transform only feeds it
what y observes and writes what it emits, so swapping the source changes nothing else.

Written keys (batch ``[B]``): ``theta_t`` (B, 2); ``observation_aug`` (B, 52) = observation
then theta_t, the input of a type-conditioned policy network (docs/game.md); and, for modules with
a posterior over a grid, ``theta_posterior`` (B, K).

The estimates must outlive an episode (one partner plays many episodes), so the inference
state lives in this transform, not in the tensordict. It goes back to the prior for rows whose
reset brought a new partner (the env's ``new_partner`` flag).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Transform

from ..inference.base import TypeInference


class ThetaTransform(Transform):
    """Appends what a :class:`~rp_torchrl.inference.TypeInference` module infers to each observation;
    see the module docstring for the keys.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from rp_torchrl.envs import GatheringEnv, ThetaTransform
        >>> from rp_torchrl.inference import BayesInference
        >>> transform = ThetaTransform(BayesInference(grid_step=1.0))  # a posterior over Theta_1.0's 9 points
        >>> env = TransformedEnv(GatheringEnv(batch_size=4, seed=0), transform)
        >>> td = env.reset()
        >>> td["observation_aug"].shape, td["theta_posterior"].shape
        (torch.Size([4, 52]), torch.Size([4, 9]))
        >>> td["theta_t"][0].tolist()  # the prior's mean
        [0.0, 0.0]
        >>> td["action"] = torch.full((4,), 4)  # y stays
        >>> td, td_next = env.step_and_maybe_reset(td)
        >>> transform.state["counts"].sum(-1).tolist()  # x's (cell, action) of that step, counted per row
        [1.0, 1.0, 1.0, 1.0]
    """

    def __init__(self, inference: TypeInference, *, out_key: str = "theta_t", observation_key: str = "observation",
                 augmented_key: str = "observation_aug", posterior_key: str = "theta_posterior"):
        super().__init__(in_keys=[], out_keys=[out_key, augmented_key])
        if not isinstance(inference, TypeInference):
            raise TypeError(f"inference must be a TypeInference module; got {type(inference).__name__}")
        self.inference = inference
        self.out_key, self.observation_key = out_key, observation_key
        self.augmented_key, self.posterior_key = augmented_key, posterior_key
        self._state = None  # the inference state, one row per env instance
        self._t = None  # step index within the current episode, per row

    @property
    def state(self):
        """The inference state (a TensorDict with the env's batch size), for inspection."""
        return self._state

    def snapshot(self) -> dict:
        """The inference state and the step counters, as plain tensors (for :meth:`restore`)."""
        return {"state": self._state.clone().to_dict(), "batch": list(self._state.batch_size), "t": self._t.clone()}

    def restore(self, snapshot: dict) -> None:
        """Continue from a :meth:`snapshot`: the estimates a resumed rollout starts from."""
        device = self._t.device if self._t is not None else None
        self._state = TensorDict(snapshot["state"], batch_size=snapshot["batch"], device=device)
        self._t = snapshot["t"].to(device) if device is not None else snapshot["t"]

    # ------------------------------------------------------------ writing
    def _write(self, td: TensorDictBase) -> TensorDictBase:
        theta, posterior = self.inference.estimate_and_posterior(self._state)
        obs = td.get(self.observation_key)
        theta = theta.to(device=obs.device, dtype=obs.dtype)
        td.set(self.out_key, theta)
        td.set(self.augmented_key, torch.cat([obs, theta], -1))
        if self.inference.posterior_size is not None:
            td.set(self.posterior_key, posterior.to(device=obs.device, dtype=obs.dtype))
        return td

    # ------------------------------------------------------------ env hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        B = tensordict_reset.batch_size[0]
        device = tensordict_reset.device
        if self._state is None or self._state.batch_size[0] != B:
            self._state = self.inference.init_state(B, device)
            self._t = torch.zeros(B, dtype=torch.long, device=device)
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        rows = torch.ones(B, dtype=torch.bool, device=device) if mask is None else mask.reshape(B).to(device)
        new = tensordict_reset.get("new_partner").reshape(B) & rows
        if new.any():
            self._state = self.inference.new_partner(self._state, new, tensordict_reset.get("theta", None))
        self._state = self.inference.start_episode(self._state, rows)
        self._t[rows] = 0
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # step t: x was at tensordict's x_cell and took next_tensordict's x_action
        self._state = self.inference.observe(self._state, self._t, tensordict.get("x_cell"),
                                             next_tensordict.get("x_action"))
        self._t += 1
        done = next_tensordict.get("done").reshape(-1)
        if done.any():
            self._state = self.inference.end_episode(self._state, done)
        return self._write(next_tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Outside an env (e.g. on stored data) the current estimates are appended as they are.
        return self._write(tensordict)

    # ------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[self.observation_key]
        shape = obs.shape[:-1]
        observation_spec[self.out_key] = Bounded(-1.0, 1.0, shape=(*shape, 2), dtype=obs.dtype, device=obs.device)
        observation_spec[self.augmented_key] = Unbounded(shape=(*shape, obs.shape[-1] + 2), dtype=obs.dtype,
                                                         device=obs.device)
        if self.inference.posterior_size is not None:
            observation_spec[self.posterior_key] = Bounded(0.0, 1.0, shape=(*shape, self.inference.posterior_size),
                                                           dtype=obs.dtype, device=obs.device)
        return observation_spec
