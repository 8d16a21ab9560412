"""AdaptDQN: the paper-mode training step, the full training it adds up to, and the greedy action tables.

Figures:

* seconds per training batch of Adam steps (the trainer's default ``updates_per_batch`` x
  ``minibatch_size``): the trainer's path (:class:`~rp_torchrl.training.RegressionStep`:
  first layer from the cells, the backward pass written out (compiled, ``mlp.c``, where a C compiler
  is found), the fused Adam kernel; minibatches gathered once per batch) against the update step the
  trainer had before (:func:`reference_update_batch`: the network on the 52 one-hot inputs, autograd,
  single-tensor Adam, two index ops per step), and against the same step as torch ops, all on the
  same synthetic batch in the same run;
* the full default training, extrapolated from a few measured batches of the real trainer
  (collection included), with the baseline's update time swapped in for the baseline;
* :meth:`AdaptDQNPolicy.action_table` for 4410 types (what the exact evaluator asks per
  episode), against the table the policy computed before (:func:`reference_action_table`) and
  against the same table as torch ops.
"""

from __future__ import annotations


import torch
from torch import nn

from ..game import native
from ..game.spec import GameSpec, theta_grid
from ..policies.dqn import TIE_TOL, AdaptDQNPolicy, make_q_network
from ..training import AdaptDQNTrainer, RegressionStep, make_adam
from .core import BenchContext, Figure, clock, timed

TARGET_TRAINING_S = 120.0  # the budget a default paper-mode training is held to on this machine


def reference_update_batch(q_network: nn.Module, optimizer: torch.optim.Optimizer, inputs: torch.Tensor,
                           targets: torch.Tensor, *, updates: int, minibatch_size: int) -> torch.Tensor:
    """The trainer's update step before the fast path, for timing: ``updates`` Adam steps on
    minibatches drawn from one batch, the network on the one-hot inputs ``inputs`` (F, 52), autograd,
    ``optimizer.step()``. Returns the last loss."""
    loss = torch.zeros(())
    for _ in range(updates):
        idx = torch.randint(len(inputs), (minibatch_size,), device=inputs.device)
        prediction = q_network(inputs.index_select(0, idx))
        loss = (prediction - targets.index_select(0, idx)).pow(2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return loss.detach()


def fast_update_batch(step: RegressionStep, cells: torch.Tensor, theta: torch.Tensor, targets: torch.Tensor, *,
                      updates: int, minibatch_size: int) -> torch.Tensor:
    """The trainer's update step: every minibatch of the batch gathered in one index op per tensor,
    then ``updates`` :class:`RegressionStep` calls. Returns the last loss."""
    U, B = updates, minibatch_size
    idx = torch.randint(len(cells), (U * B,), device=cells.device)
    mb_cells = cells.index_select(0, idx).view(U, B, 2)
    mb_theta = theta.index_select(0, idx).view(U, B, -1)
    mb_targets = targets.index_select(0, idx).view(U, B, -1)
    loss = torch.zeros(())
    for u in range(U):
        loss = step(mb_cells[u], mb_theta[u], mb_targets[u])
    return loss


def synthetic_batch(frames: int, spec: GameSpec, *, device: torch.device, seed: int = 0):
    """A batch shaped like a collected one: cells, theta of Theta_0.25, targets of the size of (1 - gamma) Q*."""
    g = torch.Generator().manual_seed(seed)
    C = spec.num_cells
    x, y = torch.randint(C, (frames,), generator=g), torch.randint(C, (frames,), generator=g)
    points = theta_grid(0.25).float()
    theta = points[torch.randint(len(points), (frames,), generator=g)]
    targets = 0.1 * torch.randn(frames, 5, generator=g)
    inputs = torch.cat([nn.functional.one_hot(x, C).float(), nn.functional.one_hot(y, C).float(), theta], -1)
    cells = torch.stack([x, C + y], -1)
    return tuple(t.to(device) for t in (inputs, cells, theta, targets))


@torch.no_grad()
def reference_action_table(policy: AdaptDQNPolicy, theta: torch.Tensor, chunk: int = 128) -> torch.Tensor:
    """The action tables as :meth:`AdaptDQNPolicy.action_table` computed them before: the (S, H)
    first-layer table of the cells plus one vector per type, the other layers on blocks of
    ``chunk`` types, argmax of the values (no repeated types removed)."""
    C, S = policy.spec.num_cells, policy.spec.num_states
    layers = list(policy.q_network.children())
    W, b = layers[0].weight, layers[0].bias
    theta = theta.reshape(-1, 2).to(device=W.device, dtype=W.dtype)
    cells = (W[:, :C].T[:, None, :] + W[:, C:2 * C].T[None, :, :] + b).reshape(S, -1)
    type_part = theta @ W[:, 2 * C:].T
    out = []
    for lo in range(0, len(theta), chunk):
        h = (cells[None] + type_part[lo:lo + chunk, None, :]).reshape(-1, W.shape[0])
        for layer in layers[1:]:
            h = nn.functional.leaky_relu_(h, layer.negative_slope) if isinstance(layer, nn.LeakyReLU) else layer(h)
        out.append(h.reshape(-1, S, h.shape[-1]).argmax(-1))
    return torch.cat(out, 0)


def _update_figures(ctx: BenchContext, spec: GameSpec) -> tuple[list[Figure], float, float]:
    defaults = AdaptDQNTrainer(spec=spec, use_cache=False)  # only its configuration is read
    U, B = defaults.updates_per_batch, defaults.minibatch_size
    inputs, cells, theta, targets = synthetic_batch(defaults.frames_per_batch, spec, device=ctx.device)
    torch.manual_seed(0)
    net_ref = make_q_network(spec, device=ctx.device)
    net_new = make_q_network(spec, device=ctx.device)
    net_new.load_state_dict(net_ref.state_dict())
    opt_ref = torch.optim.Adam(net_ref.parameters(), lr=1e-3)  # today's: single-tensor Adam
    step = RegressionStep(net_new, make_adam(net_new.parameters(), 1e-3))
    updates = U if not ctx.quick else max(1, U // 4)  # quick: a quarter batch, scaled to a whole one
    repeat = 2 if ctx.quick else 4
    # alternate the three paths so that a change in the machine's load hits them alike
    ref_s, new_s, ops_s = float("inf"), float("inf"), float("inf")
    for _ in range(repeat + 1):
        t, _ = timed(lambda: reference_update_batch(net_ref, opt_ref, inputs, targets, updates=updates,
                                                    minibatch_size=B))
        ref_s = min(ref_s, t)
        t, _ = timed(lambda: fast_update_batch(step, cells, theta, targets, updates=updates, minibatch_size=B))
        new_s = min(new_s, t)
        with native.switched_off():  # the same step as torch ops (where no C compiler is found)
            t, _ = timed(lambda: fast_update_batch(step, cells, theta, targets, updates=updates, minibatch_size=B))
        ops_s = min(ops_s, t)
    scale = U / updates
    ref_s, new_s, ops_s = ref_s * scale, new_s * scale, ops_s * scale
    compiled = native.library() is not None and ctx.device.type == "cpu"
    note = (f"{U} Adam steps of {B} on one synthetic batch of {defaults.frames_per_batch} states, one thread; "
            f"best of {repeat + 1} calls of each, alternated"
            + (f"; --quick: {updates} steps timed, x{scale:g}" if scale != 1 else ""))
    return [Figure(section="dqn", name="training batch: Adam steps (paper mode)", value=new_s, unit="s",
                   baseline_name="network on one-hot inputs, autograd, Adam", baseline=ref_s, note=note,
                   extra={"updates_per_batch": U, "minibatch_size": B, "per_step_ms": 1e3 * new_s / U,
                          "baseline_per_step_ms": 1e3 * ref_s / U, "compiled_step": compiled}),
            Figure(section="dqn", name="training batch: compiled step against its torch ops", value=new_s, unit="s",
                   baseline_name="the same step as torch ops", baseline=ops_s,
                   note=note + ("" if compiled else "; the compiled step is not available here: both are torch ops"),
                   extra={"compiled_step": compiled})], new_s, ref_s


def _training_figure(ctx: BenchContext, spec: GameSpec, new_update_s: float, ref_update_s: float) -> Figure:
    measured = 3 if ctx.quick else 8
    probe = AdaptDQNTrainer(spec=spec, use_cache=False)
    frames = probe.frames_per_batch
    stamps: list[float] = []
    trainer = AdaptDQNTrainer(spec=spec, total_frames=measured * frames, device=ctx.device, seed=0,
                              progress=lambda done, total: stamps.append(clock()))
    start = clock()
    trainer.train()
    per_batch = (stamps[-1] - stamps[0]) / (measured - 1)  # batches 2..N: collection and updates
    setup = max(0.0, stamps[0] - start - per_batch)  # env, collector and Q* (from the cache) once
    full = setup + per_batch * probe.num_batches
    baseline = setup + (per_batch - new_update_s + ref_update_s) * probe.num_batches
    note = (f"extrapolated from {measured - 1} measured batches of AdaptDQNTrainer after its first (defaults: "
            f"{probe.num_batches} batches of {frames} env steps and {probe.updates_per_batch} x "
            f"{probe.minibatch_size} Adam steps each; setup {setup:.1f} s once); baseline: the old update step's "
            f"time in place of the new one; measured full trainings: docs/policies.md")
    return Figure(section="dqn", name="full training, paper mode (extrapolated)", value=full, unit="s",
                  baseline_name="old update step", baseline=baseline, target=TARGET_TRAINING_S, note=note,
                  extra={"measured_batches": measured - 1, "seconds_per_batch": per_batch, "setup_s": setup})


def _table_figure(ctx: BenchContext, spec: GameSpec) -> list[Figure]:
    torch.manual_seed(0)
    policy = AdaptDQNPolicy(make_q_network(spec, device=ctx.device).eval(), spec)
    g = torch.Generator().manual_seed(0)
    runs = 1 if ctx.quick else 10  # quick: the 441 types once, tables/s scale linearly in the types
    thetas = theta_grid(0.1).repeat(runs, 1)
    thetas = (thetas + 1e-3 * torch.rand(len(thetas), 2, generator=g) - 5e-4).clamp(-1, 1)
    repeat = 2 if ctx.quick else 3
    new_s, table = timed(lambda: policy.action_table(thetas), repeat=repeat, warmup=1)
    ref_s, ref = timed(lambda: reference_action_table(policy, thetas), repeat=repeat, warmup=1)
    with native.switched_off():
        ops_s, ops = timed(lambda: policy.action_table(thetas), repeat=repeat, warmup=1)
    # the baseline's float32 argmax may differ where its top two values are within round-off; the table is
    # the float64 network's greedy action there (AdaptDQNPolicy.action_table)
    differ = table.cpu() != ref.cpu()
    top2 = policy.q_values(thetas).cpu().topk(2, -1).values
    near_tie = (top2[..., 0] - top2[..., 1]) <= TIE_TOL * (1 + top2[..., 0].abs())
    n = len(thetas)
    name = "AdaptDQNPolicy.action_table, 4410 types" + (" (--quick: 441 timed)" if ctx.quick else "")
    note = (f"{n} distinct types x {spec.num_states} states per call, best of {repeat}; the baseline's table differs "
            f"at {int(differ.sum())} of {differ.numel()} states, {int((differ & near_tie).sum())} of them float32 "
            f"near-ties (decided in float64)")
    return [Figure(section="dqn", name=name, value=n / new_s, unit="tables/s",
                   baseline_name="first-layer table, argmax of the float32 values", baseline=n / ref_s,
                   higher_is_better=True, note=note,
                   extra={"seconds_per_call": new_s, "baseline_seconds_per_call": ref_s,
                          "states_differing": int(differ.sum()), "of_them_near_ties": int((differ & near_tie).sum())}),
            Figure(section="dqn", name="action_table, compiled against its torch ops", value=n / new_s,
                   unit="tables/s", baseline_name="the same table as torch ops", baseline=n / ops_s,
                   higher_is_better=True,
                   note=f"{n} types, best of {repeat}; the same tables: {bool(torch.equal(table.cpu(), ops.cpu()))}",
                   extra={"seconds_per_call": new_s, "baseline_seconds_per_call": ops_s})]


def figures(ctx: BenchContext) -> list[Figure]:
    """The section's figures, on one torch thread (the trainer's default ``num_threads: 1``) where on CPU."""
    spec = GameSpec()
    previous = torch.get_num_threads()
    if ctx.device.type == "cpu":
        torch.set_num_threads(1)
    try:
        update_figures, new_update_s, ref_update_s = _update_figures(ctx, spec)
        out = [*update_figures, _training_figure(ctx, spec, new_update_s, ref_update_s), *_table_figure(ctx, spec)]
    finally:
        torch.set_num_threads(previous)
    for f in out:
        f.extra["torch_threads"] = 1 if ctx.device.type == "cpu" else previous
    return out
