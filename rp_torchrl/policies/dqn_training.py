"""Training of the AdaptDQN network (SPEC.md), in two modes that share everything but the target.

Both modes run the same TorchRL pipeline: a batched :class:`~rp_torchrl.envs.GatheringEnv` whose
every instance draws a new partner type theta_iter from Theta_0.25 at each reset
(:class:`~rp_torchrl.envs.GridTheta`), :class:`~rp_torchrl.envs.ThetaTransform` with
:class:`~rp_torchrl.inference.OracleInference` (so theta_t = theta_iter, written into
``observation_aug``), and the network behind ``QValueActor`` + ``EGreedyModule`` (epsilon falls
linearly from 1.0 to 0.01 over training), collected by a ``torchrl.collectors.Collector``.

* ``target="qstar"`` (the paper's training): regress the network's 5 outputs on
  ``scale * Q*_theta_iter(s, .)`` for the visited states, squared error. Q* of the 81 grid types
  comes from :func:`rp_torchrl.game.tables.best_responses`, computed once and cached on disk.
* ``target="td"`` (standard DQN, the comparison the paper does not make): TorchRL ``DQNLoss``
  (one-step TD on ``scale * reward``, target network with ``SoftUpdate``) on minibatches from a
  ``TensorDictReplayBuffer`` of recent transitions. Same env, exploration and budget.

``scale = 1 - gamma`` by default, so the network predicts ``(1 - gamma) Q``: values of order 1,
and no greedy action changes.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.objectives import DQNLoss, SoftUpdate

from ..envs import GatheringEnv, GridTheta, ThetaTransform
from ..game.spec import GameSpec, grid_points_per_side, theta_grid
from ..game.tables import best_responses, cached, default_cache_dir
from ..inference.base import OracleInference
from .dqn import (CHECKPOINT_FORMAT, AdaptDQNPolicy, architecture, check_architecture, load_checkpoint_file,
                  make_exploration_policy, make_q_network, make_qvalue_actor)

TRAINING_TARGETS = ("qstar", "td")

LogFn = Callable[[dict[str, float], int], None]
ProgressFn = Callable[[int, int], None]


def grid_q_star(step: float, spec: GameSpec, cache_dir: str | Path | None = None) -> torch.Tensor:
    """Q*_theta(s, a) for every theta of the grid Theta_step, (K, S, A) float64, cached under ``cache_dir``."""
    points = theta_grid(step, name="train_grid_step")
    return cached("best_response_q", (spec.to_dict(), points), lambda: best_responses(points, spec).q, cache_dir)


def grid_index(theta: torch.Tensor, step: float) -> torch.Tensor:
    """Index in Theta_step (row-major, theta_1 outer) of types that lie on that grid, (...,) int64."""
    n = grid_points_per_side(step, "train_grid_step")
    ij = torch.round((theta.to(torch.float64) + 1.0) / step).long().clamp(0, n - 1)
    return ij[..., 0] * n + ij[..., 1]


class AdaptDQNTrainer:
    """Trains the AdaptDQN network; holds the network, the optimiser and the training step.

    Budget: ``total_frames`` env steps, collected in batches of ``num_envs * steps_per_batch``
    steps (``num_envs`` instances advance ``steps_per_batch`` steps each; episodes run on across
    batches). After each batch, ``updates_per_batch`` Adam steps on minibatches of
    ``minibatch_size`` (qstar: drawn from the batch just collected; td: from the replay buffer).
    The learning rate follows a cosine from ``lr`` to ``lr_final`` over training; epsilon falls
    linearly from ``eps_init`` to ``eps_end`` over training (the EGreedyModule's epsilon is set from
    that schedule before each batch, so a resumed run continues it).

    The defaults were chosen by measurement (docs/policies.md): 16M env steps in 625 batches of
    1024 envs x 25 steps, 192 Adam steps of 1024 per batch, lr 1e-2 -> 1e-5; about 4 minutes on
    the project's 2-core CPU in paper mode. What decides the score is precision: the types that
    score worst have a fruit worth 0.1, where staying on or stepping onto it gains only about
    1e-3 in (1 - gamma) Q, so many small Adam steps matter more than more env steps.

    Hooks: ``log(metrics, step)`` after every ``log_every`` batches with the training loss,
    epsilon, learning rate and env steps per second; ``progress(frames_done, total_frames)``
    after every batch. Nothing is printed.

    ``seed`` fixes the network's initialisation, the env's randomness and exploration: two
    runs with the same arguments on the same device give the same network. ``num_threads``
    (CPU only) sets torch's intra-op threads during :meth:`train` and restores them after: on
    this project's 2 shared cores one thread was up to 27x faster than two (threads spin
    against the other jobs), and the network is too small to gain from more.
    """

    def __init__(
        self,
        target: str = "qstar",
        total_frames: int = 16_000_000,
        num_envs: int = 1024,
        steps_per_batch: int = 25,
        updates_per_batch: int = 192,
        minibatch_size: int = 1024,
        lr: float = 1e-2,
        lr_final: float = 1e-5,
        eps_init: float = 1.0,
        eps_end: float = 0.01,
        train_grid_step: float = 0.25,
        target_scale: float | None = None,
        replay_size: int = 1_000_000,
        target_update_tau: float = 0.005,
        spec: GameSpec | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
        num_threads: int | None = 1,
        use_cache: bool = True,
        cache_dir: str | Path | None = None,
        log: LogFn | None = None,
        progress: ProgressFn | None = None,
        log_every: int = 10,
    ):
        if target not in TRAINING_TARGETS:
            raise ValueError(f"target must be one of {TRAINING_TARGETS}; got {target!r}")
        for name, value in (("total_frames", total_frames), ("num_envs", num_envs), ("steps_per_batch", steps_per_batch),
                            ("updates_per_batch", updates_per_batch), ("minibatch_size", minibatch_size),
                            ("replay_size", replay_size), ("log_every", log_every)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1; got {value!r}")
        if not (0.0 <= eps_end <= eps_init <= 1.0):
            raise ValueError(f"epsilon must fall: need 0 <= eps_end <= eps_init <= 1; got {eps_init!r} -> {eps_end!r}")
        if not (lr > 0 and 0 <= lr_final <= lr):
            raise ValueError(f"need lr > 0 and 0 <= lr_final <= lr; got lr={lr!r}, lr_final={lr_final!r}")
        if not (0.0 < target_update_tau <= 1.0):
            raise ValueError(f"target_update_tau must be in (0, 1]; got {target_update_tau!r}")
        grid_points_per_side(train_grid_step, "train_grid_step")
        self.spec = spec if spec is not None else GameSpec()
        self.target = target
        self.frames_per_batch = num_envs * steps_per_batch
        self.num_batches = max(1, total_frames // self.frames_per_batch)
        self.total_frames = self.num_batches * self.frames_per_batch  # rounded down to whole batches
        self.num_envs, self.steps_per_batch = num_envs, steps_per_batch
        self.updates_per_batch, self.minibatch_size = updates_per_batch, minibatch_size
        self.lr, self.lr_final = float(lr), float(lr_final)
        self.eps_init, self.eps_end = float(eps_init), float(eps_end)
        self.train_grid_step = train_grid_step
        self.target_scale = float(target_scale) if target_scale is not None else 1.0 - self.spec.gamma
        self.replay_size, self.target_update_tau = replay_size, float(target_update_tau)
        self.device = torch.device(device)
        self.seed, self.num_threads = int(seed), num_threads
        self.cache_dir = (cache_dir if cache_dir is not None else default_cache_dir()) if use_cache else None
        self.log, self.progress, self.log_every = log, progress, log_every

        torch.manual_seed(self.seed)  # the network's initialisation
        self.q_network = make_q_network(self.spec, device=self.device)
        self.actor = make_qvalue_actor(self.q_network, device=self.device)
        if target == "td":
            # DQNLoss reads the actor's parameters in place (no copy) and keeps a delayed copy for the targets.
            self.loss_module = DQNLoss(self.actor, loss_function="l2", delay_value=True)
            self.loss_module.make_value_estimator(gamma=self.spec.gamma)
            self.target_updater = SoftUpdate(self.loss_module, tau=self.target_update_tau)
        self.optimizer = torch.optim.Adam(self.q_network.parameters(), lr=self.lr)
        self.lr_scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=self.num_batches,
                                                                       eta_min=self.lr_final)
        self.step = 0  # collected batches trained on so far

    # ------------------------------------------------------------------ config
    def config(self) -> dict[str, Any]:
        """The arguments that define a training run (stored in checkpoints)."""
        return {
            "target": self.target, "total_frames": self.total_frames, "num_envs": self.num_envs,
            "steps_per_batch": self.steps_per_batch, "updates_per_batch": self.updates_per_batch,
            "minibatch_size": self.minibatch_size, "lr": self.lr, "lr_final": self.lr_final,
            "eps_init": self.eps_init, "eps_end": self.eps_end, "train_grid_step": self.train_grid_step,
            "target_scale": self.target_scale, "replay_size": self.replay_size,
            "target_update_tau": self.target_update_tau, "seed": self.seed,
        }

    def epsilon(self, step: int) -> float:
        """Epsilon of batch ``step``: linear from eps_init (the first batch) to eps_end (the last)."""
        frac = min(1.0, step / max(1, self.num_batches - 1))
        return self.eps_init + frac * (self.eps_end - self.eps_init)

    # ------------------------------------------------------------------ pipeline
    def make_env(self) -> TransformedEnv:
        """GatheringEnv (a new type from Theta_step at every reset) behind ThetaTransform(OracleInference)."""
        base = GatheringEnv(self.spec, batch_size=self.num_envs, theta_sampler=GridTheta(self.train_grid_step),
                            device=self.device, seed=self.seed + self.step)  # a resumed run continues with new draws
        return TransformedEnv(base, ThetaTransform(OracleInference(self.spec)))

    def policy(self) -> AdaptDQNPolicy:
        """The greedy policy of the current network (shares its parameters)."""
        return AdaptDQNPolicy(self.q_network, self.spec)

    # ------------------------------------------------------------------ training
    def train(self) -> AdaptDQNPolicy:
        """Run the remaining batches of the budget (all of them for a fresh trainer); return the greedy policy."""
        previous_threads = torch.get_num_threads()
        if self.device.type == "cpu" and self.num_threads:
            torch.set_num_threads(self.num_threads)
        try:
            self._train()
        finally:
            torch.set_num_threads(previous_threads)
        return self.policy()

    def _train(self) -> None:
        if self.step >= self.num_batches:
            return
        torch.manual_seed(self.seed + 1 + self.step)  # exploration and minibatch draws
        C = self.spec.num_cells
        env = self.make_env()
        exploration = make_exploration_policy(self.actor, annealing_num_steps=max(1, self.num_batches - 1),
                                              eps_init=self.eps_init, eps_end=self.eps_end, device=self.device)
        egreedy = exploration[-1]
        egreedy.eps.fill_(self.epsilon(self.step))  # a resumed run goes on where the schedule stopped
        remaining = self.num_batches - self.step
        collector = Collector(env, exploration, frames_per_batch=self.frames_per_batch,
                              total_frames=remaining * self.frames_per_batch, device=self.device,
                              auto_register_policy_transforms=False)
        if self.target == "qstar":
            q_star = grid_q_star(self.train_grid_step, self.spec, self.cache_dir)
            q_target_table = (self.target_scale * q_star).to(device=self.device, dtype=torch.float32)  # (K, S, A)
        else:
            replay = TensorDictReplayBuffer(storage=LazyTensorStorage(self.replay_size, device=self.device),
                                            batch_size=self.minibatch_size)

        t_last, frames_since = time.perf_counter(), 0
        losses = []
        try:
            for batch in collector:
                collected_eps = float(egreedy.eps)  # what the exploration module used for this batch
                egreedy.eps.fill_(self.epsilon(self.step + 1))  # for the batch the collector gathers next
                batch = batch.reshape(-1)
                frames_since += batch.numel()

                if self.target == "qstar":
                    # Regression data: the 52 inputs of every visited state and Q*_theta_iter(s, .) there.
                    inputs = batch.get("observation_aug")
                    state = batch.get("x_cell") * C + batch.get("y_cell")
                    targets = q_target_table[grid_index(batch.get("theta"), self.train_grid_step), state]
                    for _ in range(self.updates_per_batch):
                        idx = torch.randint(len(inputs), (self.minibatch_size,), device=self.device)
                        prediction = self.q_network(inputs.index_select(0, idx))
                        loss = (prediction - targets.index_select(0, idx)).pow(2).mean()
                        self.optimizer.zero_grad(set_to_none=True)
                        loss.backward()
                        self.optimizer.step()
                        losses.append(loss.detach())
                else:
                    transitions = batch.select("observation_aug", "action", ("next", "observation_aug"),
                                               ("next", "reward"), ("next", "done"), ("next", "terminated"))
                    # The network predicts (1 - gamma) Q: scale the rewards the TD target is built from.
                    transitions.set(("next", "reward"), transitions.get(("next", "reward")) * self.target_scale)
                    replay.extend(transitions)
                    for _ in range(self.updates_per_batch):
                        loss = self.loss_module(replay.sample())["loss"]
                        self.optimizer.zero_grad(set_to_none=True)
                        loss.backward()
                        self.optimizer.step()
                        self.target_updater.step()
                        losses.append(loss.detach())

                self.lr_scheduler.step()
                self.step += 1
                if self.progress is not None:
                    self.progress(self.step * self.frames_per_batch, self.total_frames)
                if self.log is not None and (self.step % self.log_every == 0 or self.step == self.num_batches):
                    now = time.perf_counter()
                    self.log({
                        "train/loss": float(torch.stack(losses).mean()),
                        "train/epsilon": collected_eps,  # of the batch just trained on
                        "train/lr": self.optimizer.param_groups[0]["lr"],
                        "train/env_steps_per_s": frames_since / max(now - t_last, 1e-9),
                        "train/frames": float(self.step * self.frames_per_batch),
                    }, self.step)
                    t_last, frames_since, losses = now, 0, []
        finally:
            collector.shutdown()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The checkpoint: architecture, game, config, network, optimiser, lr schedule, step (and td's target network)."""
        ckpt = {
            "format": CHECKPOINT_FORMAT,
            "architecture": architecture(self.spec),
            "game": self.spec.to_dict(),
            "config": self.config(),
            "q_network": self.q_network.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "lr_scheduler": self.lr_scheduler.state_dict(),
            "step": self.step,
            "frames": self.step * self.frames_per_batch,
        }
        if self.target == "td":
            ckpt["loss_module"] = self.loss_module.state_dict()  # holds the target network's parameters
        return ckpt

    def save_checkpoint(self, path: str | Path) -> Path:
        """``torch.save`` of :meth:`state_dict` to ``path`` (parent folders are created)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path)
        return path

    def load_checkpoint(self, path: str | Path) -> None:
        """Restore network, optimiser, lr schedule and step; a checkpoint of another architecture
        (or of the other training mode) raises a ValueError that names what differs."""
        ckpt = load_checkpoint_file(path, self.device)
        check_architecture(ckpt["architecture"], architecture(self.spec))
        saved_target = ckpt.get("config", {}).get("target")
        if saved_target != self.target:
            raise ValueError(f"checkpoint was trained with target={saved_target!r}; this trainer has target={self.target!r}")
        self.q_network.load_state_dict(ckpt["q_network"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.lr_scheduler.load_state_dict(ckpt["lr_scheduler"])
        if self.target == "td":
            self.loss_module.load_state_dict(ckpt["loss_module"])
        self.step = int(ckpt["step"])
