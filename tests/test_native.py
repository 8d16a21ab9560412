"""The compiled loops (rp_torchrl.game.native: G's stencil loop, GatheringEnv's step) give the torch ops' bits,
the greedy tables the float64 network's argmax, and nothing needs them."""

import copy
import logging
import os
import shutil
import subprocess
import sys

import pytest
import torch

from rp_torchrl.game import GameSpec, gathering_mdp, native, theta_grid
from rp_torchrl.game.solvers import policy_probs
from rp_torchrl.game.tables import pair_returns

FMA_CPU = torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")


def _both(monkeypatch, compute):
    """``compute()`` with the compiled loop, then with the torch loop only."""
    monkeypatch.delenv(native.ENV_SWITCH, raising=False)
    fast = compute()
    monkeypatch.setenv(native.ENV_SWITCH, "0")
    return fast, compute()


@pytest.fixture(scope="module")
def pairs():
    """37 (type, table) pairs (not a multiple of the loop's 16 lanes) on the paper's game, tables of mixed actions."""
    spec = GameSpec(horizon=120)
    g = torch.Generator().manual_seed(3)
    types = torch.randint(0, 441, (37,), generator=g)
    tables = torch.randint(0, 5, (37, spec.num_states), generator=g)
    return spec, gathering_mdp(theta_grid(0.1)[types], spec), tables


def test_the_library_is_built_where_a_compiler_is():
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler on this machine: the torch loop runs")
    assert native.library() is not None  # the fast path must not silently vanish where it can be built


@pytest.mark.skipif(not FMA_CPU, reason="torch's addcmul fuses multiply-adds only with AVX2 / AVX-512")
@pytest.mark.parametrize("kind", ["tables", "stochastic", "discounted"])
def test_compiled_loop_gives_the_torch_loops_bits(monkeypatch, pairs, kind):
    if native.library() is None:
        pytest.skip("the compiled loop cannot be built here")
    spec, mdps, tables = pairs
    pi = policy_probs(tables, 5)
    if kind == "stochastic":
        pi = torch.softmax(torch.randn(pi.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64), -1)
    discount = 0.99 if kind == "discounted" else 1.0
    fast, slow = _both(monkeypatch, lambda: mdps.discounted_sums(pi, spec.horizon, discount=discount))
    assert torch.equal(fast, slow)
    # and both are the dense forward propagation's G, to round-off
    if kind == "tables":
        torch.testing.assert_close(fast, mdps.episode_totals_reference(pi, spec.horizon), rtol=0, atol=1e-10)


@pytest.mark.skipif(not FMA_CPU, reason="torch's addcmul fuses multiply-adds only with AVX2 / AVX-512")
def test_the_compiled_table_loop_gives_the_one_hot_loops_bits(monkeypatch, pairs):
    """pair_returns builds each block's weights in C from the tables (FactoredMDP.table_totals): the same
    G, bit for bit, as the torch loop on the one-hot tables of the selected MDPs, for pairs that share
    types and tables in any order."""
    if native.library() is None:
        pytest.skip("the compiled loop cannot be built here")
    spec, mdps, tables = pairs
    g = torch.Generator().manual_seed(1)
    mdp_idx, table_idx = torch.randint(0, 37, (53,), generator=g), torch.randint(0, 37, (53,), generator=g)
    assert mdps.table_totals(mdp_idx, table_idx, tables, spec.horizon) is not None  # the compiled path runs
    fast, slow = _both(monkeypatch, lambda: pair_returns(mdps, mdp_idx, table_idx, tables, spec.horizon, rows=20))
    assert native.table_sums(*(torch.zeros(1),) * 6, 1, 5) is None  # switched off: declined
    assert torch.equal(fast, slow)
    expected = mdps.select(mdp_idx).episode_totals_reference(policy_probs(tables[table_idx], 5), spec.horizon)
    torch.testing.assert_close(fast, expected, rtol=0, atol=1e-10)


def test_an_index_the_compiled_loop_cannot_read_goes_to_torchs_indexing(pairs):
    """The loop reads rows by raw offsets: an MDP or table index outside its range never reaches it, and
    torch's indexing does what it always did (an error past the end, a negative index from the end)."""
    spec, mdps, tables = pairs
    for mdp_idx, table_idx in (([37], [0]), ([0], [37])):
        assert mdps.table_totals(torch.tensor(mdp_idx), torch.tensor(table_idx), tables, spec.horizon) is None
        with pytest.raises(IndexError):
            pair_returns(mdps, torch.tensor(mdp_idx), torch.tensor(table_idx), tables, spec.horizon)
    from_end = pair_returns(mdps, torch.tensor([-1]), torch.tensor([-2]), tables, spec.horizon)
    assert torch.equal(from_end, pair_returns(mdps, torch.tensor([36]), torch.tensor([35]), tables, spec.horizon))


def test_a_table_with_an_action_outside_the_game_is_refused_before_the_compiled_loop(pairs):
    spec, mdps, tables = pairs
    for bad in (-1, 5):
        broken = tables.clone()
        broken[3, 100] = bad
        with pytest.raises(ValueError, match="policy actions must be in 0..4"):
            pair_returns(mdps, torch.arange(4), torch.arange(4), broken, spec.horizon)


def test_without_the_library_the_torch_loop_runs(monkeypatch, caplog, pairs):
    """A missing or failing compiler: one warning, and the same G from the torch loop."""
    spec, mdps, tables = pairs
    pi = policy_probs(tables[:5], 5)
    expected = mdps.select(torch.arange(5)).episode_totals_reference(pi, spec.horizon)
    monkeypatch.setattr(native, "_compiler", lambda: "/bin/false")
    monkeypatch.setattr(native, "_cpu_identity", lambda: "a CPU no library was built for")
    native.library.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger="rp_torchrl"):
            G = mdps.select(torch.arange(5)).discounted_sums(pi, spec.horizon)
        assert native.library() is None
        assert "compiled loops are not available" in caplog.text
        torch.testing.assert_close(G, expected, rtol=0, atol=1e-10)
    finally:
        native.library.cache_clear()


def test_flags_the_compiler_refuses_fall_back_to_the_portable_build(monkeypatch, tmp_path, pairs):
    """A compiler that refuses the host-tuned flags (another architecture's compiler, say) gets the portable
    build: the library still loads and G keeps the torch loop's bits."""
    if native.library() is None:
        pytest.skip("the compiled loop cannot be built here")
    spec, mdps, tables = pairs
    pi = policy_probs(tables[:5], 5)
    sub = mdps.select(torch.arange(5))
    monkeypatch.setenv("RP_TORCHRL_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "FLAG_SETS", (("-mno-such-flag-anywhere", *native.FLAGS), native.PORTABLE_FLAGS))
    native.library.cache_clear()
    try:
        fast, slow = _both(monkeypatch, lambda: sub.discounted_sums(pi, spec.horizon))
        assert native.library() is not None and len(list((tmp_path / "native").glob("rp_torchrl-*.so"))) == 1
        if FMA_CPU:
            assert torch.equal(fast, slow)
    finally:
        native.library.cache_clear()


def test_switched_off_or_off_the_cpu_it_declines(monkeypatch):
    r = torch.zeros(25, 25, 3, dtype=torch.float64)
    w = torch.zeros(5, 25, 25, 3, dtype=torch.float64)
    policy, k_in = torch.full((3, 25, 5), 0.2, dtype=torch.float64), torch.zeros(5, 5, 25, dtype=torch.float64)
    from rp_torchrl.game.sampling import kernel_move_table, partner_move_table

    moves = partner_move_table(policy, GameSpec())
    monkeypatch.setenv(native.ENV_SWITCH, "0")
    assert native.backward_sums(r, w[:, :, :1], w, 10, 5) is None
    assert native.row_powers(policy, k_in, 0, 10, 5) is None
    assert native.partner_walker(moves) is None
    monkeypatch.delenv(native.ENV_SWITCH)
    assert native.backward_sums(r.float(), w[:, :, :1].float(), w.float(), 10, 5) is None  # float32: not its loop
    assert native.row_powers(policy.float(), k_in, 0, 10, 5) is None
    assert native.partner_walker(kernel_move_table(GameSpec())) is not None or native.library() is None
    from rp_torchrl.envs import GatheringEnv

    env = GatheringEnv(batch_size=3, seed=0, dtype=torch.float64)  # a float64 env: the step's torch ops
    env.reset()
    u = torch.rand(2, 3, dtype=torch.float64)
    assert native.gathering_step(u, torch.zeros(3, dtype=torch.long), env._y_moves, env._x_moves, env._reward_flat,
                                 env._slot, env._x_offset, env._y_offset, env._s, env._x_base, 25, env._t, 500) is None


def test_a_tensor_outside_cpu_memory_sends_every_loop_to_its_torch_ops():
    """The C loops read raw pointers: one input on another device (a CUDA run's; here the meta device, which
    holds no data) must make the entry decline before any pointer is taken, whichever input it is."""
    if native.library() is None:
        pytest.skip("the compiled loops cannot be built here")
    meta = lambda t: t.to("meta")  # noqa: E731
    r, w = torch.zeros(25, 25, 3, dtype=torch.float64), torch.zeros(5, 25, 25, 3, dtype=torch.float64)
    for i in range(3):
        args = [r, w[:, :, :1], w]
        args[i] = meta(args[i])
        assert native.backward_sums(*args, 10, 5) is None
    table_args = [torch.zeros(3, 5, 25, dtype=torch.float64), torch.zeros(3, 625, dtype=torch.float64),
                  torch.zeros(5, 5, 25, dtype=torch.float64), torch.zeros(2, dtype=torch.long),
                  torch.zeros(2, dtype=torch.long), torch.zeros(2, 625, dtype=torch.long)]
    for i in range(len(table_args)):
        args = list(table_args)
        args[i] = meta(args[i])
        assert native.table_sums(*args, 10, 5) is None
    policy, k_in = torch.full((3, 25, 5), 0.2, dtype=torch.float64), torch.zeros(5, 5, 25, dtype=torch.float64)
    assert native.row_powers(meta(policy), k_in, 0, 10, 5) is None
    assert native.row_powers(policy, meta(k_in), 0, 10, 5) is None
    P_by_cell, B = torch.zeros(25, 25, 5, dtype=torch.float64), torch.zeros(25, 2, 3, dtype=torch.float64)
    for args in ((meta(policy), P_by_cell, B), (policy, meta(P_by_cell), B), (policy, P_by_cell, meta(B))):
        assert native.policy_solve_(args[0], args[1], 0.99, args[2], 5) is False


def test_a_damaged_library_file_is_built_again(tmp_path):
    """A file that is not a library where the built one should be (a disk fault, another tool's crash):
    the next process builds it again and G comes out right. (In subprocesses: a process that has the
    library loaded keeps its mapping whatever happens to the file.)"""
    if native.library() is None:
        pytest.skip("the compiled loop cannot be built here")
    check = ("import torch; from rp_torchrl.game import GameSpec, gathering_mdp, native, theta_grid; "
             "from rp_torchrl.game.solvers import policy_probs; spec = GameSpec(horizon=50); "
             "m = gathering_mdp(theta_grid(1.0), spec); pi = policy_probs(torch.randint(0, 5, (9, 625)), 5); "
             "assert native.library() is not None; "
             "torch.testing.assert_close(m.discounted_sums(pi, 50), m.episode_totals_reference(pi, 50), "
             "rtol=0, atol=1e-10)")
    env = {**os.environ, "RP_TORCHRL_CACHE": str(tmp_path)}
    env.pop(native.ENV_SWITCH, None)
    for damage in (False, True):
        if damage:
            (built,) = (tmp_path / "native").glob("rp_torchrl-*.so")
            built.write_bytes(b"not a shared object")
        done = subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-2000:]
    assert built.read_bytes()[:4] == b"\x7fELF"  # built again


@pytest.mark.parametrize("partner", [None, "switching"])
def test_compiled_env_step_gives_the_torch_steps_bits(monkeypatch, partner):
    """GatheringEnv's step compiled (moves.c) and as torch ops: the same outputs, dtypes and states over
    more than two episodes of random actions, through TorchRL's automatic resets and a partial reset."""
    if native.library() is None:
        pytest.skip("the compiled step cannot be built here")
    from rp_torchrl.envs import GatheringEnv
    from rp_torchrl.game.partners import SwitchingPartner

    spec, grid, runs = GameSpec(horizon=40), theta_grid(1.0), 4
    B = len(grid) * runs

    def run():
        if partner is None:
            env = GatheringEnv(spec, batch_size=B, seed=7, theta=grid.repeat_interleave(runs, 0))
        else:
            population = SwitchingPartner(switch_episode=2).population(grid, spec, runs=runs, episodes=4)
            env = GatheringEnv(spec, batch_size=B, seed=7, partner=population)
        g = torch.Generator().manual_seed(1)
        td, seen = env.reset(), []
        for t in range(100):
            td["action"] = torch.randint(0, 5, (B,), generator=g)
            full, td = env.step_and_maybe_reset(td)
            seen.append(full)
            if t == 55:  # rows 0..9 start over mid-episode
                td = env.reset(td.set("_reset", (torch.arange(B) < 10)[:, None]), set_state=False)
        return seen

    fast, slow = _both(monkeypatch, run)
    for a, b in zip(fast, slow):
        for key in a.keys(True, True):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


def test_a_bad_action_is_refused_by_the_compiled_step_too():
    from rp_torchrl.envs import GatheringEnv

    env = GatheringEnv(batch_size=4, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([0, 1, 5, 2])
    with pytest.raises(ValueError, match=r"action must be in 0\.\.4; got \[5\]"):
        env.step(td)


# ---------------------------------------------------------------------- x's episodes (moves.c)
@pytest.mark.parametrize("rows, horizon, given", [(4410 // 7, 500, False), (300, 37, True), (1, 1, False)])
def test_compiled_partner_walks_give_the_torch_loops_episodes(monkeypatch, rows, horizon, given):
    """PartnerSampler.sample compiled and as torch ops: the same cells and actions, from a generator (whose
    draws the compiled path takes a block of steps at a time) and from given uniforms; rows beyond one of
    the loop's chunks and a start cell per row."""
    if native.library() is None:
        pytest.skip("the compiled walker cannot be built here")
    from rp_torchrl.game import soft_bellman_policy
    from rp_torchrl.game.sampling import PartnerSampler

    spec = GameSpec(horizon=horizon)
    sampler = PartnerSampler(soft_bellman_policy(theta_grid(0.25), spec).policy, spec)
    g = torch.Generator().manual_seed(5)
    types = torch.randint(0, 81, (rows,), generator=g)
    start = torch.randint(0, 25, (rows,), generator=g)
    uniforms = torch.rand(horizon, rows, generator=g, dtype=torch.float64) if given else None
    monkeypatch.setattr("rp_torchrl.game.sampling.UNIFORM_BLOCK", 4096)  # several blocks of steps
    for dtype in (torch.uint8, torch.long):
        fast, slow = _both(monkeypatch, lambda: sampler.sample(types, torch.Generator().manual_seed(9), start=start,
                                                              dtype=dtype, uniforms=uniforms))
        for a, b in zip(fast, slow):
            assert a.dtype == b.dtype == dtype and a.shape == (rows, horizon) and torch.equal(a, b)
    if given:  # the same uniforms in groups of R rows, (N / R, T, R), as the protocol's streams lay them out
        R = 30
        grouped = uniforms.view(horizon, rows // R, R).permute(1, 0, 2).contiguous()
        fast_g, slow_g = _both(monkeypatch, lambda: sampler.sample(types, start=start, uniforms=grouped))
        for a, b, c in zip(fast_g, slow_g, fast):
            assert torch.equal(a, b) and torch.equal(a, c.long())


@pytest.mark.parametrize("bad", [1.0, -0.25, float("nan")])
def test_a_uniform_outside_the_unit_interval_is_refused_on_both_paths(monkeypatch, bad):
    from rp_torchrl.game import soft_bellman_policy
    from rp_torchrl.game.sampling import PartnerSampler

    spec = GameSpec(horizon=20)
    sampler = PartnerSampler(soft_bellman_policy(theta_grid(1.0), spec).policy, spec)
    uniforms = torch.rand(20, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    uniforms[13, 4] = bad
    for switch in (None, "0"):
        if switch is None:
            monkeypatch.delenv(native.ENV_SWITCH, raising=False)
        else:
            monkeypatch.setenv(native.ENV_SWITCH, switch)
        with pytest.raises(ValueError, match=r"uniforms must lie in \[0, 1\)"):
            sampler.sample(torch.arange(9), uniforms=uniforms)


# ---------------------------------------------------------------------- d0^T K^H (stencil.c)
@pytest.mark.skipif(not FMA_CPU, reason="torch's addcmul fuses multiply-adds only with AVX2 / AVX-512")
@pytest.mark.parametrize("rows, start, steps", [(81, 0, 500), (17, 12, 9), (1, 24, 1)])
def test_compiled_row_power_gives_the_torch_loops_bits_and_the_matrix_power(monkeypatch, rows, start, steps):
    """``d0^T K^H`` compiled and as torch ops: the same bits, for row counts that are not multiples of the
    loop's lanes; and both the dense matrix power's to round-off."""
    if native.library() is None:
        pytest.skip("the compiled loop cannot be built here")
    from rp_torchrl.game import soft_bellman_policy
    from rp_torchrl.game.kernels import single_agent_kernel
    from rp_torchrl.game.soft_bellman import start_row_power

    spec = GameSpec()
    policy = soft_bellman_policy(theta_grid(0.25), spec).policy[:rows]
    P = single_agent_kernel(spec)
    fast, slow = _both(monkeypatch, lambda: start_row_power(policy, P, spec.gamma, start, steps))
    assert torch.equal(fast, slow)
    K = spec.gamma * torch.einsum("nca,acd->ncd", policy, P)
    dense = torch.linalg.matrix_power(K, steps)[:, start]
    torch.testing.assert_close(fast, dense, rtol=0, atol=1e-15)  # measured: 4e-16 at H = 500


# ---------------------------------------------------------------------- (I - gamma P_pi)^{-1} B (banded.c)
@pytest.mark.skipif(not FMA_CPU, reason="torch's addcmul fuses multiply-adds only with AVX2 / AVX-512")
@pytest.mark.parametrize("rows, columns", [(81, 1), (33, 2), (1, 3)])
def test_compiled_policy_solve_gives_the_torch_ops_bits_and_the_dense_solve(monkeypatch, rows, columns):
    """The policy-evaluation solve of the soft-Bellman Newton steps compiled (the band alone) and as torch
    ops (the dense system, then the banded elimination): the same bits, for batches that are not
    multiples of the loop's lanes; and both the dense LU's solution to round-off."""
    if native.library() is None:
        pytest.skip("the compiled loop cannot be built here")
    from rp_torchrl.game import soft_bellman_policy
    from rp_torchrl.game.kernels import single_agent_kernel
    from rp_torchrl.game.soft_bellman import solve_policy_system_

    spec = GameSpec()
    policy = soft_bellman_policy(theta_grid(0.25), spec).policy[:rows]
    P = single_agent_kernel(spec)
    B = torch.randn(25, columns, rows, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    fast, slow = _both(monkeypatch, lambda: solve_policy_system_(policy, P.permute(1, 2, 0).contiguous(), spec.gamma,
                                                                 B.clone(), spec.size))
    assert torch.equal(fast, slow)
    system = torch.eye(25, dtype=torch.float64) - spec.gamma * torch.einsum("nca,acd->ncd", policy, P)
    dense = torch.linalg.solve(system, B.permute(2, 0, 1)).permute(1, 2, 0)
    torch.testing.assert_close(fast, dense, rtol=0, atol=1e-11)  # measured: ~1e-12 (the values reach ~100)


# ---------------------------------------------------------------------- greedy tables (mlp.c)
def _near_tie_network(seed: int, hidden=(64, 32, 16)):
    """A network whose actions 1 and 3, the best two at most states, differ by about 1e-7 in value (their output
    rows nearly equal): float32 cannot order them, so the table there must come from the float64 decision."""
    from rp_torchrl.policies.dqn import make_q_network

    torch.manual_seed(seed)
    net = make_q_network(GameSpec(), hidden_sizes=hidden)
    with torch.no_grad():
        last = net[-1]
        last.weight[3] = last.weight[1] + 1e-7 * torch.randn_like(last.weight[1])
        last.bias[1] = last.bias[3] = 1.0  # the two the top pair at most states
    return net


def _float64_argmax(net, theta):
    """The greedy table of a float64 copy of ``net`` (the float32 network stays as it is)."""
    from rp_torchrl.policies.dqn import AdaptDQNPolicy

    return AdaptDQNPolicy(copy.deepcopy(net).double(), GameSpec()).q_values(theta.double()).argmax(-1)


@pytest.mark.parametrize("hidden", [(64, 32, 16), (20, 72)])
def test_compiled_greedy_tables_are_the_float64_networks_argmax(monkeypatch, hidden):
    """The compiled loop and the torch ops give the same table, and both are the float64 network's greedy action
    at every state, the near-ties float32 cannot order included; widths that are not multiples of the loop's
    vector (20, 72) and a 9-type batch (not a multiple of the threads' ranges) included."""
    from rp_torchrl.policies.dqn import AdaptDQNPolicy

    if native.library() is None:
        pytest.skip("the compiled loop cannot be built here")
    net = _near_tie_network(0, hidden)
    theta = torch.rand(9, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    policy = AdaptDQNPolicy(net, GameSpec())
    fast, slow = _both(monkeypatch, lambda: policy.action_table(theta))
    expected = _float64_argmax(net, theta)
    assert torch.equal(fast, expected) and torch.equal(slow, expected)
    # the float32 values alone order the near-ties differently at many states: the float64 step is what decides
    float32 = policy.q_values(theta).argmax(-1)
    assert (float32 != expected).sum() > 50
    monkeypatch.delenv(native.ENV_SWITCH)
    cells, type_part = policy._first_layer(theta)
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    table, undecided = native.greedy_tables(cells, type_part, [(m.weight, m.bias) for m in linears[1:]], 0.1, 1e-5)
    assert undecided.float().mean() > 0.05 and torch.equal(table[~undecided], expected[~undecided])


def test_compiled_greedy_tables_decline_what_they_do_not_take(monkeypatch):
    net = _near_tie_network(2)
    layers = [(m.weight, m.bias) for m in net if isinstance(m, torch.nn.Linear)][1:]
    cells, type_part = torch.zeros(625, 64), torch.zeros(3, 64)
    assert native.greedy_tables(cells.double(), type_part.double(), [(w.double(), b.double()) for w, b in layers],
                                0.1, 1e-5) is None
    monkeypatch.setenv(native.ENV_SWITCH, "0")
    assert native.greedy_tables(cells, type_part, layers, 0.1, 1e-5) is None


def test_the_compiled_regression_step_refuses_a_cell_outside_the_one_hot_columns():
    """A bad index is an IndexError, as in the torch ops' gather, not a read outside the weights."""
    from rp_torchrl.policies.dqn import make_q_network

    if native.library() is None:
        pytest.skip("the compiled step cannot be built here")
    net = make_q_network(GameSpec())
    kernel = native.regression_kernel([m for m in net if isinstance(m, torch.nn.Linear)], 0.1)
    theta, target = torch.zeros(2, 2), torch.zeros(2, 5)
    loss, _ = kernel(torch.tensor([[0, 25], [24, 49]]), theta, target)  # the first and last columns
    assert torch.isfinite(loss)
    for bad in ([[0, 50], [1, 26]], [[-1, 25], [1, 26]]):
        with pytest.raises(IndexError, match="one-hot columns"):
            kernel(torch.tensor(bad), theta, target)
