"""Bench section ``env``: x's move sampler, GatheringEnv and the rollout pipeline, each beside its baseline.

Figures (all baselines run in the same process, interleaved with the figure, best of a few; on
the CPU with one torch thread whatever ``--threads`` says, as the project's runs use):

* x-move sampler: moves per second of :class:`~rp_torchrl.game.sampling.PartnerSampler` for the
  protocol's 4,410 partners (Theta_0.1 x 10 runs) x a few episodes, uint8 output, beside
  :class:`LegacyAliasSampler`, a copy of the sampler's loop before the shared move tables;
* GatheringEnv in a ``step_and_maybe_reset`` loop at B = 4096 (a fixed action tensor, types of
  Theta_0.1 as in the protocol), beside :class:`FloorEnv`: the same specs, steps that only
  allocate their outputs (what TorchRL's wrapper costs by itself), and beside the same env with its
  step as torch ops (the compiled step of :mod:`rp_torchrl.game.native` switched off);
* ``env.rollout`` at B = 4096, as a fraction of the floor env's rollout;
* the full pipeline, TransformedEnv(GatheringEnv, ThetaTransform(MCE-IRL)) with
  PoolPolicy.from_grid(0.25), over whole episodes (so the per-episode MCE-IRL update is in it; its
  share is in the note), and the rollout-mode protocol time extrapolated from it at B = 4410.
"""

from __future__ import annotations


import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv

from ..envs import GatheringEnv, ThetaTransform
from ..game import GameSpec, native, soft_bellman_policy, theta_grid
from ..game.sampling import PartnerSampler, alias_table
from ..game.kernels import single_agent_kernel
from ..game.spec import NUM_ACTIONS
from ..inference import MCEIRLInference
from ..policies import PoolPolicy
from .core import BenchContext, Figure, clock

TYPES_STEP, RUNS, EPISODES = 0.1, 10, 1000  # the paper's protocol
BATCH = 4096
ENV_TARGET, ROLLOUT_RATIO_TARGET, PIPELINE_TARGET, PROTOCOL_TARGET_S = 8e6, 0.6, 2e6, 1200.0


class FloorEnv(EnvBase):
    """An env with exactly the specs of ``like`` whose steps and resets only allocate their outputs.

    It measures what TorchRL's ``step`` / ``step_and_maybe_reset`` / ``rollout`` cost by
    themselves at this batch size: no env can be faster through the same wrapper.

    Examples:
        >>> floor = FloorEnv(GatheringEnv(batch_size=4096, seed=0))
        >>> td = floor.reset()
        >>> td["action"] = torch.zeros(4096, dtype=torch.long)
        >>> td, td_next = floor.step_and_maybe_reset(td)
    """

    def __init__(self, like: EnvBase):
        super().__init__(device=like.device, batch_size=like.batch_size)
        self.observation_spec = like.observation_spec.clone()
        self.state_spec = like.state_spec.clone()
        self.action_spec = like.action_spec.clone()
        self.reward_spec = like.reward_spec.clone()
        self.full_done_spec = like.full_done_spec.clone()
        self._obs = [(key, spec.shape, spec.dtype) for key, spec in self.observation_spec.items()]
        self._done = [(key, spec.shape) for key, spec in self.full_done_spec.items()]

    def _outputs(self, reward: bool) -> TensorDict:
        values = {key: torch.empty(shape, dtype=dtype, device=self.device) for key, shape, dtype in self._obs}
        values.update({key: torch.zeros(shape, dtype=torch.bool, device=self.device) for key, shape in self._done})
        if reward:
            values["reward"] = torch.empty(self.reward_spec.shape, dtype=self.reward_spec.dtype, device=self.device)
        return TensorDict._new_unsafe(values, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return self._outputs(reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._outputs(reward=True)

    def _set_seed(self, seed: int | None) -> None:
        pass


class LegacyAliasSampler:
    """x's sampler as it was before the shared move tables (the baseline of the sampler figure).

    Walker alias tables over (action, reachable cell) pairs per (type, cell), type-major, and the
    per-step loop copied from the old ``PartnerSampler.sample``: float64 uniforms, int64 indices,
    a ``where`` between the column and its alias, then two outcome lookups and two row writes.
    (The tables come from today's :func:`~rp_torchrl.game.sampling.alias_table`, same law; only
    the loop is timed.)
    """

    def __init__(self, policy: torch.Tensor, spec: GameSpec):
        C = spec.num_cells
        self.spec, self.device = spec, policy.device
        K = policy.shape[0]
        P = single_agent_kernel(spec, device=self.device)  # (A, C, C)
        width = int((P > 0).sum(-1).max())
        order = torch.sort((P <= 0).to(torch.uint8), dim=-1, stable=True).indices[..., :width]  # (A, C, W)
        reach_p = torch.gather(P, -1, order)
        joint = policy.to(torch.float64)[..., :, None] * reach_p.permute(1, 0, 2)[None]  # (K, C, A, W)
        M = NUM_ACTIONS * width
        accept, alias = alias_table(joint.reshape(K * C, M))
        self.M = M
        self.accept = accept.reshape(-1)
        self.alias = alias.reshape(-1)
        j = torch.arange(M, device=self.device)
        self.outcome_action = (j // width).repeat(C)
        self.outcome_cell = order.permute(1, 0, 2).reshape(C, M).reshape(-1)

    def sample(self, types: torch.Tensor, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.long) -> tuple[torch.Tensor, torch.Tensor]:
        spec, C, M = self.spec, self.spec.num_cells, self.M
        T, N = spec.horizon, types.shape[0]
        x = torch.full((N,), spec.start_x, dtype=torch.long, device=self.device)
        base = types.to(self.device).long() * (C * M)
        x_cells = torch.empty(T, N, dtype=dtype, device=self.device)
        x_actions = torch.empty(T, N, dtype=dtype, device=self.device)
        for t in range(T):
            scaled = torch.rand(N, generator=generator, dtype=torch.float64, device=self.device) * M
            column = scaled.long().clamp_max(M - 1)
            local = x * M + column
            slot = base + local
            keep = (scaled - column) < self.accept[slot]
            outcome = torch.where(keep, local, x * M + self.alias[slot])
            x_cells[t] = x
            x_actions[t] = self.outcome_action[outcome]
            x = self.outcome_cell[outcome]
        return x_cells.T.contiguous(), x_actions.T.contiguous()


def _best_interleaved(fns: dict[str, callable], repeat: int) -> dict[str, float]:
    """Best wall time of each function over ``repeat`` rounds, the functions taking turns in each
    round (so a burst of load on the shared machine hits them alike)."""
    best = {name: float("inf") for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            start = clock()
            fn()
            best[name] = min(best[name], clock() - start)
    return best


def _step_loop(env: EnvBase, steps: int, policy=None, actions: torch.Tensor | None = None) -> callable:
    """A timed ``step_and_maybe_reset`` loop of ``steps`` steps from a fresh reset (done untimed)."""

    def run():
        td = state["td"]
        for i in range(steps):
            if policy is not None:
                td = policy(td)
            else:
                td.set("action", actions[i % len(actions)])
            _, td = env.step_and_maybe_reset(td)
        state["td"] = td

    state = {"td": env.reset()}
    return run


def _protocol_types(batch: int, device) -> torch.Tensor:
    """Theta_0.1 x runs, as the protocol's rollout mode lays them out, repeated to ``batch`` rows."""
    types = theta_grid(TYPES_STEP, device=device).repeat_interleave(RUNS, 0)
    return types.repeat((batch + len(types) - 1) // len(types), 1)[:batch]


def _sampler_figure(ctx: BenchContext, spec: GameSpec) -> Figure:
    device = ctx.device
    types = theta_grid(TYPES_STEP, device=device)
    policy = soft_bellman_policy(types, spec).policy
    episodes = 1 if ctx.quick else 4
    rows = torch.arange(len(types), device=device).repeat_interleave(RUNS).repeat(episodes)  # 4410 partners x episodes
    ours, legacy = PartnerSampler(policy, spec), LegacyAliasSampler(policy, spec)
    gen = torch.Generator(device=device).manual_seed(0)
    runs = {"ours": lambda: ours.sample(rows, gen, dtype=torch.uint8),
            "legacy": lambda: legacy.sample(rows, gen, dtype=torch.uint8)}
    best = _best_interleaved(runs, repeat=2 if ctx.quick else 3)
    moves = len(rows) * spec.horizon
    return Figure(section="env", name=f"x-move sampler, {len(rows)} rows x {spec.horizon} steps",
                  value=moves / best["ours"], unit="moves/s",
                  baseline_name="alias-sampler loop before the shared tables", baseline=moves / best["legacy"],
                  higher_is_better=True,
                  note=(f"{len(types)} types x {RUNS} runs x {episodes} episode(s), uint8 output, "
                        "best of interleaved runs"))


def _env_figures(ctx: BenchContext, spec: GameSpec) -> list[Figure]:
    device, B = ctx.device, BATCH
    env = GatheringEnv(spec, batch_size=B, theta=_protocol_types(B, device), seed=0, device=device)
    floor = FloorEnv(env)
    gen = torch.Generator(device=device).manual_seed(1)
    actions = torch.randint(NUM_ACTIONS, (8, B), generator=gen, device=device)
    steps = 100 if ctx.quick else spec.horizon  # a whole episode: its done and (cheap, fixed-type) reset included
    repeat = 2 if ctx.quick else 4
    # the same env with its step as torch ops (the compiled step switched off): what it replaced
    torch_env = GatheringEnv(spec, batch_size=B, theta=_protocol_types(B, device), seed=0, device=device)
    torch_loop = _step_loop(torch_env, steps, actions=actions)

    def torch_ops():
        with native.switched_off():
            torch_loop()

    loops = {"env": _step_loop(env, steps, actions=actions), "floor": _step_loop(floor, steps, actions=actions),
             "torch": torch_ops}
    loops["env"]()  # warm-up
    best = _best_interleaved(loops, repeat)
    rate, floor_rate, torch_rate = (B * steps / best[name] for name in ("env", "floor", "torch"))
    compiled = torch.device(device).type == "cpu" and native.library() is not None

    roll_steps = 50 if ctx.quick else 200
    best_roll = _best_interleaved({"env": lambda: env.rollout(roll_steps, break_when_any_done=False),
                                   "floor": lambda: floor.rollout(roll_steps, break_when_any_done=False)}, repeat)
    roll, floor_roll = B * roll_steps / best_roll["env"], B * roll_steps / best_roll["floor"]
    return [
        Figure(section="env", name=f"GatheringEnv step_and_maybe_reset, B={B}", value=rate, unit="steps/s",
               baseline_name="floor env (same specs, outputs only)", baseline=floor_rate, higher_is_better=True,
               target=ENV_TARGET, note=(f"{steps}-step loop, a fixed action tensor, Theta_0.1 types; "
                                        f"{'compiled step' if compiled else 'torch ops (no compiled step here)'}"),
               extra={"compiled_step": compiled}),
        Figure(section="env", name=f"GatheringEnv step, compiled against its torch ops, B={B}", value=rate,
               unit="steps/s", baseline_name="the same step as torch ops (RP_TORCHRL_NATIVE=0)", baseline=torch_rate,
               higher_is_better=True, note="same loop; the same outputs bit for bit (tests/test_native.py)"),
        Figure(section="env", name=f"GatheringEnv rollout / floor rollout, B={B}", value=roll / floor_roll,
               unit="x floor", higher_is_better=True, target=ROLLOUT_RATIO_TARGET,
               note=f"rollout({roll_steps}, break_when_any_done=False): {roll:,.0f} vs floor {floor_roll:,.0f} steps/s",
               extra={"env_steps_per_s": roll, "floor_steps_per_s": floor_roll}),
    ]


def _pipeline_rate(spec: GameSpec, batch: int, episodes: int, device, policy: PoolPolicy,
                   repeat: int) -> tuple[float, float]:
    """Steps per second of the rollout-mode pipeline over whole episodes (best of ``repeat`` runs),
    and the share of that run's time spent in the inference module's per-episode update."""
    inference = MCEIRLInference(spec).to(device)
    base = GatheringEnv(spec, batch_size=batch, theta=_protocol_types(batch, device), seed=0, device=device)
    env = TransformedEnv(base, ThetaTransform(inference))
    spent = [0.0]
    end_episode = inference.end_episode

    def timed_end_episode(state, mask):  # instrument the per-episode update (bench only)
        start = clock()
        out = end_episode(state, mask)
        spent[0] += clock() - start
        return out

    inference.end_episode = timed_end_episode
    _step_loop(env, 20, policy=policy)()  # warm-up: the first steps of an episode
    best_rate, best_share = 0.0, 0.0
    for _ in range(repeat):
        run = _step_loop(env, episodes * spec.horizon, policy=policy)  # from a reset: whole episodes
        spent[0] = 0.0
        start = clock()
        run()
        wall = clock() - start
        if batch * episodes * spec.horizon / wall > best_rate:
            best_rate, best_share = batch * episodes * spec.horizon / wall, spent[0] / wall
    return best_rate, best_share


def _pipeline_figures(ctx: BenchContext, spec: GameSpec) -> list[Figure]:
    device = ctx.device
    policy = PoolPolicy.from_grid(0.25, spec).to(device)
    episodes, repeat = (1, 1) if ctx.quick else (2, 2)
    rate, share = _pipeline_rate(spec, BATCH, episodes, device, policy, repeat)
    N = len(theta_grid(TYPES_STEP)) * RUNS
    rate_n, share_n = _pipeline_rate(spec, N, episodes, device, policy, repeat)
    total = N * EPISODES * spec.horizon
    return [
        Figure(section="env", name=f"pipeline step_and_maybe_reset, B={BATCH}", value=rate, unit="steps/s",
               higher_is_better=True, target=PIPELINE_TARGET,
               note=(f"GatheringEnv + ThetaTransform(MCE-IRL) + PoolPolicy.from_grid(0.25), {episodes} whole "
                     f"episode(s), best of {repeat}; MCE-IRL end_episode {100 * share:.0f}% of the time"),
               extra={"end_episode_share": share}),
        Figure(section="env", name=f"rollout-mode protocol, {N} x {EPISODES} episodes (extrapolated)",
               value=total / rate_n, unit="s", target=PROTOCOL_TARGET_S,
               note=(f"extrapolated from a measured slice: {episodes} episode(s) at B={N}, {rate_n:,.0f} steps/s, "
                     f"x {total:.2e} steps (linear in episodes); MCE-IRL end_episode {100 * share_n:.0f}% of it"),
               extra={"steps_per_s": rate_n, "end_episode_share": share_n}),
    ]


def figures(ctx: BenchContext) -> list[Figure]:
    spec = GameSpec()
    threads = torch.get_num_threads()
    if ctx.device.type == "cpu":
        # Per-step ops on a few thousand rows gain nothing from more threads, and on a shared
        # 2-core machine OpenMP's spin-waits made them up to 30x slower: one thread, as the runs use.
        torch.set_num_threads(1)
    try:
        with torch.no_grad():
            return [_sampler_figure(ctx, spec), *_env_figures(ctx, spec), *_pipeline_figures(ctx, spec)]
    finally:
        torch.set_num_threads(threads)
