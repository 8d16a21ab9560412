"""Training of the AdaptDQN network (docs/game.md), in two modes that share everything but the target.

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

Source: the training process of AdaptDQN, Algorithm 3 of Ghosh, Tschiatschek, Mahdavi and Singla,
*Towards Deployment of Robust AI Agents for Human-Machine Partnerships* (arXiv:1910.02330).
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.objectives import DQNLoss, SoftUpdate

from ..envs import GatheringEnv, GridTheta, ThetaTransform
from ..files import atomic_write, default_cache_dir
from ..stop import Interrupted
from ..game import native
from ..game.spec import GameSpec, grid_points_per_side, theta_grid
from ..game.tables import best_responses
from ..inference.base import OracleInference
from ..policies.dqn import (CHECKPOINT_FORMAT, AdaptDQNPolicy, architecture, check_architecture, check_game,
                  load_checkpoint_file, make_exploration_policy, make_q_network, make_qvalue_actor)

TRAINING_TARGETS = ("qstar", "td")
# config keys of checkpoints written before a rename -> their names now
RENAMED_CONFIG_KEYS = {"eps_init": "exploration_init", "eps_end": "exploration_end"}

log = logging.getLogger("rp_torchrl")

LogFn = Callable[[dict[str, float], int], None]
ProgressFn = Callable[[int, int], None]


def grid_q_star(step: float, spec: GameSpec, cache_dir: str | Path | None = None) -> torch.Tensor:
    """Q*_theta(s, a) for every theta of the grid Theta_step, (K, S, A) float64, cached under ``cache_dir``."""
    points = theta_grid(step, name="train_grid_step")
    return best_responses(points, spec, cache_dir=cache_dir).q


def grid_index(theta: torch.Tensor, step: float) -> torch.Tensor:
    """Index in Theta_step (row-major, theta_1 outer) of types that lie on that grid, (...,) int64."""
    n = grid_points_per_side(step, "train_grid_step")
    ij = torch.round((theta.to(torch.float64) + 1.0) / step).long().clamp(0, n - 1)
    return ij[..., 0] * n + ij[..., 1]


def make_adam(params, lr: float) -> torch.optim.Adam:
    """Adam for the network: the fused kernel where torch has one for the device (CPU and CUDA), same math.

    The default single-tensor Adam runs about ten small ops per parameter tensor; the fused one
    updates all of them in one call.
    """
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except RuntimeError:  # a device without a fused Adam kernel
        return torch.optim.Adam(params, lr=lr)


class FusedAdamStep:
    """``optimizer.step()`` of a ``torch.optim.Adam`` with the gradients passed in, through torch's fused kernel.

    Why: with a network this small, ``Adam.step``'s Python bookkeeping (grouping the tensors by
    device, reading the state, decorators) costs several times its one fused kernel. This calls
    that kernel (``torch._fused_adam_``, what ``Adam(fused=True).step()`` calls) on the
    optimizer's own state tensors, so the result is bit-identical to ``optimizer.step()`` with
    ``fused=True``, and ``optimizer.state_dict()``, the lr scheduler and checkpoints are unchanged.
    Where that is not possible (several param groups, amsgrad, decoupled weight decay, no fused
    kernel) it sets ``.grad`` and calls ``optimizer.step()``; so it does for the first step, which
    creates Adam's state.

    It binds to the state tensors at its first direct step: make a new one after
    ``optimizer.load_state_dict`` (the trainer makes one per :meth:`AdaptDQNTrainer.train`).

    Examples:
        Three steps on ``|w|^2``, next to ``optimizer.step()`` on a copy:

        >>> w = nn.Parameter(torch.tensor([1.0, -2.0]))
        >>> copy = nn.Parameter(w.detach().clone())
        >>> step, reference = FusedAdamStep(make_adam([w], lr=0.1)), make_adam([copy], lr=0.1)
        >>> for _ in range(3):
        ...     step([2 * w.detach()])  # the gradient passed in
        ...     copy.grad = 2 * copy.detach()
        ...     reference.step()
        >>> torch.equal(w, copy), [round(v, 3) for v in w.tolist()]
        (True, [0.702, -1.701])
        >>> int(step.optimizer.state[w]["step"])  # Adam's own state, as optimizer.step() leaves it
        3
    """

    def __init__(self, optimizer: torch.optim.Adam):
        self.optimizer = optimizer
        group = optimizer.param_groups[0]
        self.supported = (len(optimizer.param_groups) == 1 and hasattr(torch, "_fused_adam_")
                          and not (group.get("amsgrad") or group.get("differentiable")
                                   or group.get("decoupled_weight_decay") or isinstance(group["lr"], torch.Tensor))
                          and all(p.device.type in ("cpu", "cuda") and p.dtype in (torch.float32, torch.float64)
                                  for p in group["params"]))
        self._state: tuple[list[torch.Tensor], ...] | None = None  # steps, exp_avgs, exp_avg_sqs

    def _bind(self) -> tuple[list[torch.Tensor], ...] | None:
        states = [self.optimizer.state.get(p) for p in self.optimizer.param_groups[0]["params"]]
        if not all(state and isinstance(state.get("step"), torch.Tensor) and state["step"].dtype == torch.float32
                   for state in states):
            return None  # no state yet: Adam creates it at its first step
        return ([s["step"] for s in states], [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states])

    def __call__(self, grads: list[torch.Tensor]) -> None:
        """One Adam step of the optimizer's parameters (``param_groups[0]["params"]`` order) with ``grads``."""
        opt = self.optimizer
        group = opt.param_groups[0]
        if self._state is None and self.supported:
            self._state = self._bind()
        if self._state is None:
            for p, g in zip(group["params"], grads, strict=True):
                p.grad = g
            opt.step()
            opt.zero_grad(set_to_none=True)
            return
        steps, exp_avgs, exp_avg_sqs = self._state
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(group["params"], grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=group["lr"],
                           beta1=group["betas"][0], beta2=group["betas"][1], weight_decay=group["weight_decay"],
                           eps=group["eps"], maximize=group["maximize"], grad_scale=None, found_inf=None)


class RegressionStep:
    """One Adam step of the paper's regression: ``mean((Q(x, y, theta) - target)^2)`` on a minibatch.

    The forward pass is that of :func:`~rp_torchrl.policies.dqn.q_values_from_cells` (the first
    layer from the cells, no one-hot inputs) and the backward pass is written out, without an
    autograd graph: the network is four small Linear layers, so per step the graph's bookkeeping
    costs more than the arithmetic. The first layer's weight gradient is two ``index_add_`` of the
    (B, H) gradient into the one-hot columns plus a (2, B) x (B, H) product for theta's columns. On the
    CPU in float32 the same step runs compiled from C (:class:`~rp_torchrl.game.native.RegressionKernel`,
    ``mlp.c``: the layers are too narrow for the BLAS to run near the core's speed); elsewhere, or with
    ``RP_TORCHRL_NATIVE=0``, as the torch ops. Both give autograd's gradients to float32 round-off
    (tests/test_dqn.py); the update is :class:`FusedAdamStep`.

    Examples:
        >>> from rp_torchrl.policies.dqn import q_values_from_cells
        >>> _ = torch.manual_seed(0)  # the network's init
        >>> net = make_q_network(GameSpec())
        >>> step = RegressionStep(net, make_adam(net.parameters(), lr=1e-2))
        >>> cells = torch.tensor([[0, 25 + 24], [6, 25 + 18]])  # x's cell and C + y's cell, per sample
        >>> theta, target = torch.tensor([[1.0, -1.0], [0.0, 0.5]]), torch.ones(2, 5)
        >>> first = step(cells, theta, target)  # the loss before the step
        >>> first.shape, first.dtype
        (torch.Size([]), torch.float32)
        >>> for _ in range(50):
        ...     loss = step(cells, theta, target)
        >>> q = q_values_from_cells(net, cells[:, 0], cells[:, 1] - 25, theta)  # the network's Q, (B, 5)
        >>> bool(loss < first), torch.allclose((q - target).pow(2).mean(), step.gradients(cells, theta, target)[0])
        (True, True)
    """

    def __init__(self, q_network: nn.Module, optimizer: torch.optim.Adam):
        layers = list(q_network.children())
        self.linears = layers[0::2]
        activations = layers[1::2]
        if (not all(isinstance(m, nn.Linear) for m in self.linears) or len(activations) != len(self.linears) - 1
                or not all(isinstance(m, nn.LeakyReLU) for m in activations)):
            raise ValueError("RegressionStep needs Linear layers with LeakyReLU between them (make_q_network)")
        slopes = {m.negative_slope for m in activations}
        if len(slopes) > 1 or min(slopes, default=0.0) < 0:
            raise ValueError(f"RegressionStep needs one LeakyReLU slope >= 0; got {sorted(slopes)}")
        self.negative_slope = float(slopes.pop()) if slopes else 0.0
        self.params = [p for m in self.linears for p in (m.weight, m.bias)]
        if [id(p) for p in optimizer.param_groups[0]["params"]] != [id(p) for p in self.params]:
            raise ValueError("the optimizer must hold the network's parameters in q_network.parameters() order")
        self.adam = FusedAdamStep(optimizer)
        self._kernel: native.RegressionKernel | None = None

    def _compiled(self) -> native.RegressionKernel | None:
        """The compiled step of :func:`rp_torchrl.game.native.regression_kernel`, bound to the parameters
        where they are now; None where it does not run (then the torch ops below)."""
        if not native.enabled():
            return None
        if self._kernel is None or not self._kernel.bound():
            self._kernel = native.regression_kernel(self.linears, self.negative_slope)
        return self._kernel

    @torch.no_grad()
    def gradients(self, cells: torch.Tensor, theta: torch.Tensor,
                  target: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The loss and its gradient in every parameter (``q_network.parameters()`` order).

        ``cells``: (B, 2) int64, ``x`` and ``C + y`` (the one-hot columns of the first layer);
        ``theta``: (B, 2) and ``target``: (B, 5) in the network's dtype.
        """
        kernel = self._compiled()
        if kernel is not None:
            loss, grads = kernel(cells, theta, target)
            return loss, [g.clone() for g in grads]
        return self._torch_gradients(cells, theta, target)

    @torch.no_grad()
    def _torch_gradients(self, cells: torch.Tensor, theta: torch.Tensor,
                         target: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """:meth:`gradients` as torch ops (on any device and dtype)."""
        slope = self.negative_slope
        first = self.linears[0]
        W1 = first.weight  # (H, 2C + 2)
        C2 = W1.shape[1] - theta.shape[-1]
        cell_rows = W1[:, :C2].t().contiguous()  # (2C, H)
        h = torch.addmm(first.bias, theta, W1[:, C2:].t())
        h += cell_rows.index_select(0, cells[:, 0])
        h += cell_rows.index_select(0, cells[:, 1])
        inputs = [nn.functional.leaky_relu_(h, slope)]  # the input of linears[i + 1], (B, H_i), post-activation
        for layer in self.linears[1:-1]:
            inputs.append(nn.functional.leaky_relu_(torch.addmm(layer.bias, inputs[-1], layer.weight.t()), slope))
        last = self.linears[-1]
        diff = torch.addmm(last.bias, inputs[-1], last.weight.t()).sub_(target)  # (B, 5)
        loss = diff.pow(2).mean()
        g = diff.mul_(2.0 / diff.numel())  # d loss / d output
        grads: list[torch.Tensor] = []
        for layer, a in zip(reversed(self.linears[1:]), reversed(inputs)):
            grads += [g.sum(0), g.t() @ a]  # bias, weight (reversed below)
            # back through the layer and the LeakyReLU before it; a > 0 exactly where its input was > 0
            g = torch.ops.aten.leaky_relu_backward(g @ layer.weight, a, slope, True)
        g_w1 = W1.new_zeros(W1.shape[1], W1.shape[0])  # (2C + 2, H): W1's gradient, transposed
        g_w1[:C2].index_add_(0, cells[:, 0], g).index_add_(0, cells[:, 1], g)
        torch.mm(theta.t(), g, out=g_w1[C2:])
        grads += [g.sum(0), g_w1.t().contiguous()]
        return loss, grads[::-1]

    def __call__(self, cells: torch.Tensor, theta: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """One Adam step on the minibatch; returns the loss before the step (0-dim)."""
        kernel = self._compiled()
        loss, grads = kernel(cells, theta, target) if kernel is not None else self._torch_gradients(cells, theta,
                                                                                                   target)
        self.adam(grads)
        return loss


class AdaptDQNTrainer:
    """Trains the AdaptDQN network; holds the network, the optimiser and the training step.

    Budget: ``total_frames`` env steps, collected in batches of ``num_envs * steps_per_batch``
    steps (``num_envs`` instances advance ``steps_per_batch`` steps each). After each batch,
    ``updates_per_batch`` Adam steps on minibatches of ``minibatch_size`` (qstar: drawn from the
    batch just collected; td: from the replay buffer). The learning rate follows a cosine from ``lr``
    (the first batch) to ``lr_final`` (the last); epsilon falls linearly from ``exploration_init`` to
    ``exploration_end`` over the same batches.

    Training runs in *segments* of whole episodes: every instance starts its episodes together and
    each lasts ``horizon`` steps, so after ``segment_batches`` batches (lcm(horizon, steps_per_batch) /
    steps_per_batch; 20 at the defaults) every episode has just ended. Each segment starts a fresh
    env and collector whose random draws (types, moves, exploration, minibatches) are seeded by
    (``seed``, segment) alone. The state between segments is therefore the network, the optimiser,
    the lr schedule and the step, all in the checkpoint: a run resumed from any checkpoint ends with
    the network of the uninterrupted run, bit for bit on CPU (``td`` mode's checkpoints also hold the
    replay buffer while training runs, a few hundred MB at the defaults; the final checkpoint does not).

    Checkpoints: with ``checkpoint_path``, after every ``checkpoint_every`` batches (a multiple of
    ``segment_batches``; None: every segment) and at the end. With ``stop`` (a
    :class:`~rp_torchrl.stop.StopRequest`), a SIGTERM or SIGINT ends training at the end of the
    current segment, after its checkpoint, with :class:`~rp_torchrl.stop.Interrupted`.

    Paper mode's update step is :class:`RegressionStep`: the first layer from the cells (no one-hot
    inputs), the backward pass written out and the fused Adam kernel; the minibatches of a batch are
    gathered with one index op per tensor. ``td`` mode keeps TorchRL's ``DQNLoss`` and autograd, with
    the same fused Adam step. The defaults and what decides the score are in docs/policies.md.

    Hooks: ``log(metrics, step)`` after every ``log_every`` batches with the training loss,
    epsilon, learning rate and env steps per second; ``progress(frames_done, total_frames)``
    after every batch. Nothing is printed. ``num_threads`` (CPU only) sets torch's intra-op threads
    during :meth:`train` and restores them after (the network is too small to gain from more).

    Examples:
        >>> trainer = AdaptDQNTrainer(total_frames=51_200, num_envs=256, updates_per_batch=4)
        >>> policy = trainer.train()  # an AdaptDQNPolicy: greedy actions of the trained network
    """

    def __init__(
        self,
        *,
        target: str = "qstar",
        total_frames: int = 12_000_000,
        num_envs: int = 1024,
        steps_per_batch: int = 25,
        updates_per_batch: int = 256,
        minibatch_size: int = 1024,
        lr: float = 1e-2,
        lr_final: float = 1e-5,
        exploration_init: float = 1.0,
        exploration_end: float = 0.01,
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
        checkpoint_path: str | Path | None = None,
        checkpoint_every: int | None = None,
        stop: Callable[[], int | None] | None = None,
        log: LogFn | None = None,
        progress: ProgressFn | None = None,
        log_every: int = 1,
    ):
        if target not in TRAINING_TARGETS:
            raise ValueError(f"algo.train.target must be one of {TRAINING_TARGETS}; got {target!r}")
        for name, value in (("total_frames", total_frames), ("num_envs", num_envs),
                            ("steps_per_batch", steps_per_batch),
                            ("updates_per_batch", updates_per_batch), ("minibatch_size", minibatch_size),
                            ("replay_size", replay_size), ("log_every", log_every)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"algo.train.{name} must be an integer >= 1; got {value!r}")
        for name, value in (("lr", lr), ("lr_final", lr_final), ("exploration_init", exploration_init),
                            ("exploration_end", exploration_end), ("target_update_tau", target_update_tau)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"algo.train.{name} must be a finite number; got {value!r}")
        if target_scale is not None and (isinstance(target_scale, bool) or not isinstance(target_scale, (int, float))
                                         or not math.isfinite(target_scale) or target_scale <= 0):
            raise ValueError(f"algo.train.target_scale must be null (1 - gamma) or a finite number > 0 (the network "
                             f"predicts target_scale * Q; a sign change would flip every greedy action); "
                             f"got {target_scale!r}")
        if num_threads is not None and (not isinstance(num_threads, int) or isinstance(num_threads, bool)
                                        or num_threads < 1):
            raise ValueError(f"algo.train.num_threads must be null or an integer >= 1; got {num_threads!r}")
        if not (0.0 <= exploration_end <= exploration_init <= 1.0):
            raise ValueError("epsilon must fall: need 0 <= algo.train.exploration_end <= algo.train.exploration_init "
                             f"<= 1; got {exploration_init!r} -> {exploration_end!r}")
        if not (lr > 0 and 0 <= lr_final <= lr):
            raise ValueError(f"need algo.train.lr a number > 0 and 0 <= algo.train.lr_final <= lr; got lr={lr!r}, "
                             f"lr_final={lr_final!r}")
        if not (0.0 < target_update_tau <= 1.0):
            raise ValueError(f"algo.train.target_update_tau must be in (0, 1]; got {target_update_tau!r}")
        grid_points_per_side(train_grid_step, "algo.train.train_grid_step")
        self.spec = spec if spec is not None else GameSpec()
        self.target = target
        self.frames_per_batch = num_envs * steps_per_batch
        self.num_batches = max(1, total_frames // self.frames_per_batch)
        self.total_frames = self.num_batches * self.frames_per_batch  # rounded down to whole batches
        self.num_envs, self.steps_per_batch = num_envs, steps_per_batch
        self.segment_batches = math.lcm(self.spec.horizon, steps_per_batch) // steps_per_batch
        if checkpoint_every is None:
            checkpoint_every = self.segment_batches
        if (not isinstance(checkpoint_every, int) or isinstance(checkpoint_every, bool) or checkpoint_every < 1
                or checkpoint_every % self.segment_batches):
            raise ValueError(f"algo.train.checkpoint_every must be null or a multiple of {self.segment_batches} "
                             f"(the batches of one episode: a checkpoint falls where every episode has ended); "
                             f"got {checkpoint_every!r}")
        self.checkpoint_every = checkpoint_every
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.stop = stop
        self.updates_per_batch, self.minibatch_size = updates_per_batch, minibatch_size
        self.lr, self.lr_final = float(lr), float(lr_final)
        self.exploration_init, self.exploration_end = float(exploration_init), float(exploration_end)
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
        self.optimizer = make_adam(self.q_network.parameters(), self.lr)
        # the cosine reaches lr_final at the last batch: the scheduler steps after each batch, so its
        # period is the number of steps between the first batch and the last
        self.lr_scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
            self.optimizer, T_max=max(1, self.num_batches - 1), eta_min=self.lr_final)
        self.step = 0  # collected batches trained on so far
        self._replay = None  # td mode: the replay buffer of the current run
        self._replay_state = None  # td mode: a checkpoint's buffer, for the next training

    # ------------------------------------------------------------------ config
    def config(self) -> dict[str, Any]:
        """The arguments that define a training run (stored in checkpoints; a resume must match them)."""
        return {
            "target": self.target, "total_frames": self.total_frames, "num_envs": self.num_envs,
            "steps_per_batch": self.steps_per_batch, "updates_per_batch": self.updates_per_batch,
            "minibatch_size": self.minibatch_size, "lr": self.lr, "lr_final": self.lr_final,
            "exploration_init": self.exploration_init, "exploration_end": self.exploration_end,
            "train_grid_step": self.train_grid_step,
            "target_scale": self.target_scale, "replay_size": self.replay_size,
            "target_update_tau": self.target_update_tau, "seed": self.seed,
        }

    def epsilon(self, step: int) -> float:
        """Epsilon of batch ``step``: linear from exploration_init (the first batch) to exploration_end (the last)."""
        frac = min(1.0, step / max(1, self.num_batches - 1))
        return self.exploration_init + frac * (self.exploration_end - self.exploration_init)

    def segment_seed(self, segment: int, stream: str) -> int:
        """The seed of one random stream (``"env"`` or ``"train"``) of one segment: a function of
        (seed, segment) only, so a resumed run draws what the uninterrupted run drew."""
        digest = hashlib.sha256(f"rp_torchrl/adaptdqn/{self.seed}/{segment}/{stream}".encode()).digest()
        return int.from_bytes(digest[:8], "little") & (2**63 - 1)

    # ------------------------------------------------------------------ pipeline
    def make_env(self, seed: int | None = None) -> TransformedEnv:
        """GatheringEnv (a new type from Theta_step at every reset) behind ThetaTransform(OracleInference)."""
        base = GatheringEnv(self.spec, batch_size=self.num_envs, theta_sampler=GridTheta(self.train_grid_step),
                            device=self.device, seed=self.seed if seed is None else seed)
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
        if self.step % self.segment_batches:
            raise ValueError(f"a checkpoint at batch {self.step} is not at the end of a segment of "
                             f"{self.segment_batches} batches: it cannot be resumed exactly")
        exploration = make_exploration_policy(self.actor, annealing_num_steps=max(1, self.num_batches - 1),
                                              eps_init=self.exploration_init, eps_end=self.exploration_end,
                                              device=self.device)
        update = self._regression_update() if self.target == "qstar" else self._td_update()
        while self.step < self.num_batches:
            self._train_segment(self.step // self.segment_batches, exploration, update)
            done = self.step >= self.num_batches
            signum = self.stop() if self.stop is not None else None
            if self.checkpoint_path is not None and (done or signum is not None
                                                     or self.step % self.checkpoint_every == 0):
                self.save_checkpoint(self.checkpoint_path)
            if signum is not None and not done:
                saved = f"; {self.checkpoint_path} holds it" if self.checkpoint_path is not None else ""
                raise Interrupted(signum, f"during AdaptDQN training at batch {self.step} of {self.num_batches}{saved}")

    def _train_segment(self, segment: int, exploration, update: Callable[[Any], list[torch.Tensor]]) -> None:
        """One segment: a fresh env and collector seeded by (seed, segment), then its batches."""
        batches = min(self.segment_batches, self.num_batches - self.step)
        torch.manual_seed(self.segment_seed(segment, "train"))  # exploration and minibatch draws
        env = self.make_env(seed=self.segment_seed(segment, "env"))
        egreedy = exploration[-1]
        egreedy.eps.fill_(self.epsilon(self.step))
        collector = Collector(env, exploration, frames_per_batch=self.frames_per_batch,
                              total_frames=batches * self.frames_per_batch, device=self.device,
                              auto_register_policy_transforms=False)
        t_last = time.perf_counter()
        try:
            for batch in collector:
                collected_eps = float(egreedy.eps)  # what the exploration module used for this batch
                egreedy.eps.fill_(self.epsilon(self.step + 1))  # for the batch the collector gathers next
                batch = batch.reshape(-1)
                losses = update(batch)
                # a diverged network would be evaluated as if it were a policy: stop, and say how to avoid it
                last = losses[-1]
                if not torch.isfinite(last):
                    raise FloatingPointError(
                        f"AdaptDQN training diverged: the loss is {float(last)} at batch {self.step + 1} of "
                        f"{self.num_batches} (env step {(self.step + 1) * self.frames_per_batch}); lower algo.train.lr "
                        f"(now {self.lr:g}) or algo.train.target_scale")
                trained_lr = self.optimizer.param_groups[0]["lr"]
                self.lr_scheduler.step()
                self.step += 1
                if self.progress is not None:
                    self.progress(self.step * self.frames_per_batch, self.total_frames)
                if self.log is not None and (self.step % self.log_every == 0 or self.step == self.num_batches):
                    now = time.perf_counter()
                    self.log({
                        "train/loss": float(torch.stack(losses).mean()),
                        "train/epsilon": collected_eps,  # of the batch just trained on
                        "train/lr": trained_lr,  # the rate its Adam steps used
                        "train/env_steps_per_s": batch.numel() / max(now - t_last, 1e-9),
                        "train/frames": float(self.step * self.frames_per_batch),
                    }, self.step)
                t_last = time.perf_counter()
        finally:
            collector.shutdown()

    def _regression_update(self) -> Callable[[Any], list[torch.Tensor]]:
        """Paper mode: regress the 5 outputs on (1 - gamma) Q*_theta_iter of the batch's visited states."""
        C = self.spec.num_cells
        q_star = grid_q_star(self.train_grid_step, self.spec, self.cache_dir)
        q_target_table = (self.target_scale * q_star).to(device=self.device, dtype=torch.float32)  # (K, S, A)
        regression_step = RegressionStep(self.q_network, self.optimizer)

        def update(batch) -> list[torch.Tensor]:
            # The one-hot columns x and C + y, theta_t, and the targets; every minibatch of the batch
            # gathered in one index op per tensor.
            x_cell, y_cell = batch.get("x_cell"), batch.get("y_cell")
            cells = torch.stack([x_cell, C + y_cell], -1)  # (F, 2)
            theta = batch.get("observation_aug")[:, 2 * C:]  # (F, 2): theta_t as the network reads it
            targets = q_target_table[grid_index(batch.get("theta"), self.train_grid_step), x_cell * C + y_cell]
            U, B = self.updates_per_batch, self.minibatch_size
            idx = torch.randint(len(cells), (U * B,), device=self.device)
            mb_cells = cells.index_select(0, idx).view(U, B, 2)
            mb_theta = theta.index_select(0, idx).view(U, B, -1)
            mb_targets = targets.index_select(0, idx).view(U, B, -1)
            return [regression_step(mb_cells[u], mb_theta[u], mb_targets[u]) for u in range(U)]

        return update

    def _td_update(self) -> Callable[[Any], list[torch.Tensor]]:
        """``td`` mode: DQNLoss on minibatches of a replay buffer of recent transitions."""
        params = list(self.q_network.parameters())
        adam = FusedAdamStep(self.optimizer)
        replay = TensorDictReplayBuffer(storage=LazyTensorStorage(self.replay_size, device=self.device),
                                        batch_size=self.minibatch_size)
        if self._replay_state is not None:  # a resumed run: the buffer as the checkpoint left it
            replay.load_state_dict(self._replay_state)
            self._replay_state = None
        self._replay = replay

        def update(batch) -> list[torch.Tensor]:
            transitions = batch.select("observation_aug", "action", ("next", "observation_aug"),
                                       ("next", "reward"), ("next", "done"), ("next", "terminated"))
            # The network predicts (1 - gamma) Q: scale the rewards the TD target is built from.
            transitions.set(("next", "reward"), transitions.get(("next", "reward")) * self.target_scale)
            replay.extend(transitions)
            losses = []
            for _ in range(self.updates_per_batch):
                loss = self.loss_module(replay.sample())["loss"]
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                adam([p.grad for p in params])
                self.target_updater.step()
                losses.append(loss.detach())
            return losses

        return update

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The checkpoint: architecture, game, config, network, optimiser, lr schedule and step (td: the target
        network, and the replay buffer while training is not finished)."""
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
            if self._replay is not None and self.step < self.num_batches:  # what a resumed run samples from
                ckpt["replay"] = self._replay.state_dict()
        return ckpt

    def save_checkpoint(self, path: str | Path) -> Path:
        """``torch.save`` of :meth:`state_dict` to ``path`` (parent folders are created)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = self.state_dict()
        return atomic_write(path, lambda f: torch.save(state, f))  # a crash leaves the previous checkpoint

    def load_checkpoint(self, path: str | Path) -> None:
        """Restore network, optimiser, lr schedule and step; a checkpoint of another architecture
        (or of the other training mode) raises a ValueError that names what differs."""
        ckpt = load_checkpoint_file(path, self.device)
        check_architecture(ckpt["architecture"], architecture(self.spec))
        if "game" in ckpt:
            check_game(ckpt["game"], self.spec)
        saved, ours = dict(ckpt.get("config", {})), self.config()
        for old, new in RENAMED_CONFIG_KEYS.items():
            if old in saved and new not in saved:
                saved[new] = saved.pop(old)
        differ = [f"{'seed' if k == 'seed' else 'algo.train.' + k}: {saved.get(k)!r} in the checkpoint, "
                  f"{ours[k]!r} here"
                  for k in ours if saved.get(k) != ours[k]]
        if differ:
            raise ValueError(f"checkpoint {path} was trained with another config ({'; '.join(differ)}): a resumed run "
                             "must keep the budget and schedules it started with (or start a new run)")
        self.q_network.load_state_dict(ckpt["q_network"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.lr_scheduler.load_state_dict(ckpt["lr_scheduler"])
        if self.target == "td":
            self.loss_module.load_state_dict(ckpt["loss_module"])
            self._replay_state = ckpt.get("replay")
            if self._replay_state is None and 0 < int(ckpt["step"]) < self.num_batches:
                log.warning("td mode: this checkpoint holds no replay buffer; the resumed run refills it, so its "
                            "network will differ from an uninterrupted run's")
        self.step = int(ckpt["step"])
