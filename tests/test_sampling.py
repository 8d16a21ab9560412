"""The shared move draw (game/sampling.py): its tables hold their laws, its draws follow them, and
GatheringEnv and PartnerSampler step x through it identically."""

import pytest
import torch
from tensordict import TensorDict

from rp_torchrl.envs import GatheringEnv, GridTheta
from rp_torchrl.game import GameSpec, joint_reward, single_agent_kernel, soft_bellman_policy, theta_grid
from rp_torchrl.game.sampling import (MoveTable, PartnerSampler, alias_table, kernel_move_table, partner_joint_law,
                                      partner_move_table)

SPEC = GameSpec()
C, A = SPEC.num_cells, 5
THETAS = torch.tensor([[0.6, 0.2], [-1.0, 1.0], [0.0, 0.0]], dtype=torch.float64)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def table_law(table: MoveTable, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The exact law a table's draw implies for ``rows``: per slot, P(keep) = (threshold - j) / M
    goes to the pick ``2 s + 1``, the rest to ``2 s``. Returns (prob, label, cell), each (n, 2 M)."""
    M = table.width
    slots = rows[:, None] * M + torch.arange(M)  # (n, M)
    keep = (table.threshold[slots] - torch.arange(M)) / M
    prob = torch.stack([1.0 / M - keep, keep], -1).reshape(len(rows), 2 * M)
    picks = (2 * slots[..., None] + torch.arange(2)).reshape(len(rows), 2 * M)
    return prob, table.table("label", torch.long)[picks], table.table("cell", torch.long)[picks]


def outcome_law(prob, label, cell) -> torch.Tensor:
    """Mass of each (label, cell) outcome, (n, A, C)."""
    out = torch.zeros(len(prob), A, C, dtype=torch.float64)
    rows = torch.arange(len(prob))[:, None].expand_as(label)
    return out.index_put_((rows, label, cell), prob, accumulate=True)


def within_standard_errors(freq: torch.Tensor, p: torch.Tensor, n: int, k: float = 4.0) -> bool:
    se = (p * (1 - p) / n).sqrt()
    return bool(((freq - p).abs() <= k * se + 3.0 / n).all())


def x_policy(theta: torch.Tensor) -> torch.Tensor:
    return soft_bellman_policy(theta.reshape(-1, 2), SPEC).policy


# ----------------------------------------------------------------------------- tables
def test_alias_table_is_exact_on_degenerate_rows():
    probs = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.25] * 4, [0.5, 0.5, 0.0, 0.0], [0.1, 0.2, 0.3, 0.4]],
                         dtype=torch.float64)
    accept, alias = alias_table(probs)
    law = accept / 4 + torch.zeros_like(probs).scatter_add(1, alias, (1 - accept) / 4)
    torch.testing.assert_close(law, probs, rtol=0, atol=1e-15)
    assert (accept[probs == 0] == 0).all()


def test_alias_tables_and_draws_do_not_depend_on_round_off():
    """x's tables have exact ties (a move into a wall is a stay); the same law with its last digits changed,
    as another batch or CPU computes it, gets the same alias structure and draws the same outcomes."""
    spec = GameSpec()
    policy = soft_bellman_policy(theta_grid(0.5), spec).policy  # (25, C, A)
    g = torch.Generator().manual_seed(0)
    noisy = policy * (1 + 1e-10 * torch.randn(policy.shape, generator=g, dtype=torch.float64))
    noisy = noisy / noisy.sum(-1, keepdim=True)
    accept, alias = alias_table(policy.reshape(-1, 5))
    accept_noisy, alias_noisy = alias_table(noisy.reshape(-1, 5))
    assert torch.equal(alias, alias_noisy) and (accept - accept_noisy).abs().max() < 1e-8
    rows = torch.arange(25).repeat_interleave(4)
    draws = [PartnerSampler(p, spec).sample(rows, torch.Generator().manual_seed(1)) for p in (policy, noisy)]
    assert torch.equal(draws[0][0], draws[1][0]) and torch.equal(draws[0][1], draws[1][1])
    # the same types solved in another batch: here their tables differ in the last digits
    again = soft_bellman_policy(theta_grid(0.5)[rows], spec).policy
    cells, actions = PartnerSampler(again, spec).sample(torch.arange(len(rows)), torch.Generator().manual_seed(1))
    assert torch.equal(cells, draws[0][0]) and torch.equal(actions, draws[0][1])


def test_partner_table_holds_the_joint_law_of_action_and_move():
    """Exactly: the mass the draw puts on (a, x') is pi(a | x) P[a, x, x'], for every type and cell."""
    policy = x_policy(THETAS)
    table = partner_move_table(policy, SPEC)
    rows = torch.arange(C * len(THETAS))  # row x * K + k
    law = outcome_law(*table_law(table, rows))  # (C * K, A, C)
    P = single_agent_kernel(SPEC)
    exact = policy.transpose(0, 1)[..., None] * P.permute(1, 0, 2)[:, None]  # (C, K, A, C')
    torch.testing.assert_close(law, exact.reshape(-1, A, C), rtol=0, atol=1e-12)
    # and the walk moves on to the row of the landing cell, same type
    picks = torch.arange(2 * table.num_rows * table.width)
    row = picks // (2 * table.width)
    cell = table.table("cell", torch.long)[picks]
    assert torch.equal(table.table("next", torch.long)[picks], (cell * len(THETAS) + row % len(THETAS)) * table.width)


def test_kernel_table_holds_the_kernel():
    table = kernel_move_table(SPEC)
    prob, _, cell = table_law(table, torch.arange(A * C))
    rows = torch.arange(A * C)[:, None].expand_as(cell)
    law = torch.zeros(A * C, C, dtype=torch.float64).index_put_((rows, cell), prob, accumulate=True)
    torch.testing.assert_close(law, single_agent_kernel(SPEC).reshape(A * C, C), rtol=0, atol=1e-12)


@pytest.mark.parametrize("k, cell", [(0, SPEC.start_x), (1, 12), (2, 24)])
def test_draws_follow_the_table(k, cell):
    """Sampled (action, next cell) counts of one (type, cell) row within 4 standard errors of its law."""
    table = partner_move_table(x_policy(THETAS), SPEC)
    n = 200_000
    u = torch.rand(n, generator=torch.Generator().manual_seed(k), dtype=torch.float64)
    row = torch.full((n,), cell * len(THETAS) + k)
    label, moved, _ = table.step(table.row_offset(row), u)
    ones = torch.ones(n, dtype=torch.float64)
    freq = torch.zeros(A, C, dtype=torch.float64).index_put_((label, moved), ones, accumulate=True) / n
    p = outcome_law(*table_law(table, row[:1]))[0]
    assert within_standard_errors(freq, p, n)
    assert (freq[p == 0] == 0).all()


def test_set_laws_replaces_only_the_given_rows():
    table = partner_move_table(x_policy(THETAS), SPEC)
    before = table_law(table, torch.arange(C * 3))[0].clone()
    new = partner_joint_law(x_policy(torch.tensor([0.9, -0.9], dtype=torch.float64)), SPEC)  # (C, M)
    rows = torch.arange(C) * 3 + 1  # type 1 in every cell
    table.set_laws(rows, new)
    after = table_law(table, torch.arange(C * 3))[0]
    others = torch.ones(C * 3, dtype=torch.bool)
    others[rows] = False
    assert torch.equal(after[others], before[others])
    fresh = partner_move_table(x_policy(torch.tensor([0.9, -0.9], dtype=torch.float64)), SPEC)
    torch.testing.assert_close(outcome_law(*table_law(table, rows)), outcome_law(*table_law(fresh, torch.arange(C))),
                               rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- the sampler
def walk(table: MoveTable, row: torch.Tensor, uniforms: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """x's cells and actions by hand: one table step per uniform."""
    offset, cells, actions = table.row_offset(row), [], []
    for u in uniforms:
        action, cell, offset = table.step(offset, u)
        cells.append(cell)
        actions.append(action)
    return torch.stack(cells, 1), torch.stack(actions, 1)


def test_sampler_is_the_table_walk_and_reproducible():
    policy = x_policy(THETAS)
    sampler = PartnerSampler(policy, SPEC)
    types = torch.tensor([0, 1, 2, 2, 0])
    cells, actions = sampler.sample(types, torch.Generator().manual_seed(5), horizon=40)
    g = torch.Generator().manual_seed(5)
    uniforms = [torch.rand(len(types), generator=g, dtype=torch.float64) for _ in range(40)]
    moved, acted = walk(sampler.moves, SPEC.start_x * len(THETAS) + types, uniforms)
    assert (cells[:, 0] == SPEC.start_x).all()
    assert torch.equal(cells[:, 1:], moved[:, :-1]) and torch.equal(actions, acted)
    again = sampler.sample(types, torch.Generator().manual_seed(5), horizon=40, dtype=torch.uint8)
    assert again[0].dtype == torch.uint8
    assert torch.equal(again[0].long(), cells) and torch.equal(again[1].long(), actions)
    other = sampler.sample(types, torch.Generator().manual_seed(6), horizon=40)
    assert not torch.equal(other[0], cells)


# ----------------------------------------------------------------------------- the env
def test_env_moves_x_by_the_same_table_walk():
    """GatheringEnv's x, fed the env's uniforms, is the walk of partner_move_table's rows for its types."""
    B, steps = 6, 30
    theta = THETAS[torch.arange(B) % len(THETAS)]
    env = GatheringEnv(batch_size=B, theta=theta, seed=11)
    td = env.reset()
    xs, acts = [], []
    for _ in range(steps):
        td["action"] = torch.full((B,), 4)
        td, td = env.step_and_maybe_reset(td)
        xs.append(td["x_cell"])
        acts.append(td["x_action"])
    g = torch.Generator().manual_seed(11)
    uniforms = [torch.rand(2, B, generator=g, dtype=torch.float64)[0] for _ in range(steps)]
    table = partner_move_table(x_policy(THETAS), SPEC)
    moved, acted = walk(table, SPEC.start_x * len(THETAS) + torch.arange(B) % len(THETAS), uniforms)
    assert torch.equal(torch.stack(xs, 1), moved) and torch.equal(torch.stack(acts, 1), acted)


def test_env_moves_follow_the_kernel_and_the_partner_policy():
    """One step from the start: (x's action, x') ~ pi(a | x0) P[a, x0, .] and y' ~ P[a_y, y0, .]."""
    n = 100_000
    theta = torch.tensor([0.3, -0.7], dtype=torch.float64)
    env = GatheringEnv(batch_size=n, theta=theta, seed=2)
    td = env.reset()
    td["action"] = torch.full((n,), 1)  # y goes left
    td = env.step(td)["next"]
    ones = torch.ones(n, dtype=torch.float64)
    joint = torch.zeros(A, C, dtype=torch.float64).index_put_((td["x_action"], td["x_cell"]), ones, accumulate=True) / n
    P = single_agent_kernel(SPEC)
    exact = x_policy(theta)[0, SPEC.start_x][:, None] * P[:, SPEC.start_x]
    assert within_standard_errors(joint, exact, n) and (joint[exact == 0] == 0).all()
    y = torch.bincount(td["y_cell"], minlength=C).double() / n
    assert within_standard_errors(y, P[1, SPEC.start_y], n) and (y[P[1, SPEC.start_y] == 0] == 0).all()


def test_env_type_slots_survive_partial_resets_with_new_types():
    """Instances share a slot per distinct type; partial resets with new types never change
    another instance's tables: each instance's reward and move law stay those of its own theta."""
    B = 12
    env = GatheringEnv(batch_size=B, theta_sampler=GridTheta(1.0), seed=4)  # 9 types: many repeats
    env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(6):
        mask = torch.rand(B, generator=g) < 0.5
        env.reset(TensorDict({"_reset": mask[:, None]}, batch_size=[B]))
        theta = env.theta
        torch.testing.assert_close(env.reward_table.double(), joint_reward(theta, SPEC), rtol=0, atol=1e-6)
        for slot in env._slot.unique():  # a slot holds one type (the same type may hold several)
            assert len(theta[env._slot == slot].unique(dim=0)) == 1
        rows = torch.arange(C)[:, None] * B + env._slot  # (C, B): row x * B + slot of each instance
        law = outcome_law(*table_law(env._x_moves, rows.reshape(-1)))
        exact = x_policy(theta).transpose(0, 1)[..., None] * single_agent_kernel(SPEC).permute(1, 0, 2)[:, None]
        # (1e-10: the soft-Bellman solve of a batch converges to its tolerance, not bit for bit)
        torch.testing.assert_close(law, exact.reshape(-1, A, C), rtol=0, atol=1e-10)


def test_env_outputs_keep_their_values_through_later_steps_and_partial_resets():
    """Outputs share the env's state tensors without copies: later steps and partial resets inside
    step_and_maybe_reset must not change what was returned before."""
    B = 8
    env = GatheringEnv(batch_size=B, theta=torch.tensor([0.5, -0.5]), seed=0)
    td = env.reset()
    # stagger the episodes: half the rows restart after 7 steps, so done comes at different steps
    for _ in range(7):
        td["action"] = torch.randint(5, (B,), generator=torch.Generator().manual_seed(1))
        _, td = env.step_and_maybe_reset(td)
    mask = torch.arange(B) % 2 == 0
    td.update(env.reset(TensorDict({"_reset": mask[:, None]}, batch_size=[B])))
    kept = []
    for i in range(SPEC.horizon + 3):
        td["action"] = torch.full((B,), i % 5)
        step, td = env.step_and_maybe_reset(td)
        kept.append((step, step.clone(), td.clone()))
        assert torch.equal(td["x_cell"], env._x) and torch.equal(td["y_cell"], env._y)
    for step, copy, _ in kept[:-1]:
        for key in ["x_cell", "y_cell", "x_action", "theta", ("next", "x_cell"), ("next", "observation"),
                    ("next", "reward")]:
            assert torch.equal(step[key], copy[key]), key
    dones = torch.stack([c["next", "done"][:, 0] for _, c, _ in kept])  # (steps, B)
    first = dones.float().argmax(0)
    assert torch.equal(first[mask], torch.full((4,), SPEC.horizon - 1))
    assert torch.equal(first[~mask], torch.full((4,), SPEC.horizon - 8))
    # right after each row's done, its next root observation is the reset one
    for b in range(B):
        after = kept[int(first[b])][2]
        assert after["x_cell"][b] == SPEC.start_x and after["y_cell"][b] == SPEC.start_y and after["x_action"][b] == -1
