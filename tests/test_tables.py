"""game/tables.py: the fast paths against their references, the branch-and-bound picks against the
full regret table, and a disk cache that cannot lie (stale code, corrupt files, pickles, locks)."""

from __future__ import annotations

import logging
import os
import pickle
import threading

from pathlib import Path

import pytest
import torch

from rp_torchrl.game import GameSpec, discounted_return, gathering_mdp, policy_probs, theta_grid
from rp_torchrl.game import tables
from rp_torchrl.game.tables import (best_responses, cached, entry_path, gap_bounds, optimal_values, regret_picks,
                                    regret_table, value_table)

torch.set_num_threads(1)
SPEC = GameSpec()


@pytest.fixture(scope="module")
def small():
    """Types Theta_0.5 (25) and the best responses of Theta_1 (9) as candidates."""
    types = theta_grid(0.5)
    return types, best_responses(types, SPEC), best_responses(theta_grid(1.0), SPEC).policy


# ---------------------------------------------------------------- values against their references
def test_g_table_equals_the_reference_propagation(small):
    types, _, cand = small
    table = value_table(cand, types, SPEC, "G")
    mdps = gathering_mdp(types, SPEC)
    for p in (0, 4, 8):
        pi = policy_probs(cand[p].expand(len(types), -1), 5)
        torch.testing.assert_close(table[:, p], mdps.episode_totals_reference(pi, SPEC.horizon), rtol=0, atol=1e-9)


def test_stencil_episode_totals_equal_the_reference_for_any_pairs():
    generator = torch.Generator().manual_seed(5)
    mdps = gathering_mdp(torch.rand(9, 2, dtype=torch.float64, generator=generator) * 2 - 1, SPEC)
    deterministic = policy_probs(torch.randint(0, 5, (9, 625), generator=generator), 5)
    stochastic = torch.softmax(torch.randn(9, 625, 5, dtype=torch.float64, generator=generator), -1)
    for pi in (deterministic, stochastic):
        torch.testing.assert_close(mdps.episode_totals(pi, SPEC.horizon, chunk=4),
                                   mdps.episode_totals_reference(pi, SPEC.horizon), rtol=0, atol=1e-9)


def test_j_table_and_optimal_values(small):
    types, optimal, cand = small
    mdps = gathering_mdp(types, SPEC)
    table = value_table(cand, types, SPEC, "J")
    for p in (1, 7):
        expected = discounted_return(mdps, cand[p].expand(len(types), -1))
        torch.testing.assert_close(table[:, p], expected, rtol=0, atol=1e-9)
    expected = discounted_return(mdps, optimal.policy)
    torch.testing.assert_close(optimal_values(types, SPEC, "J"), expected, rtol=0, atol=1e-9)
    regret = regret_table(cand, types, SPEC, "J")
    assert (regret > -1e-8).all()


def test_gap_bounds_bracket_the_exact_regret(small):
    types, optimal, cand = small
    mdps = gathering_mdp(types, SPEC)
    exact = regret_table(cand, types, SPEC, "J")
    for steps in (5, 60, 300):
        for p in (0, 3, 8):
            lo, hi = gap_bounds(mdps, cand[p], optimal, steps)
            assert (lo <= exact[:, p] + 1e-9).all() and (exact[:, p] <= hi + 1e-9).all()
    assert float((hi - lo).max()) < 1e-3  # the bounds close as the chain mixes


# ---------------------------------------------------------------- branch and bound = full table
def _full_table_pick(cand, types, spec):
    regret = regret_table(cand, types, spec, "J")
    return {"minimax": tables.pick_min(regret.amax(0)), "mean": tables.pick_min(regret.mean(0))}, regret


@pytest.mark.parametrize("spec", [SPEC, GameSpec(gamma=0.95), GameSpec(proximity_cost=0.5)],
                         ids=["default", "gamma0.95", "proximity0.5"])
def test_pruned_picks_equal_the_full_table_picks(spec):
    types = theta_grid(0.5)
    cand = best_responses(types, spec).policy
    expected, regret = _full_table_pick(cand, types, spec)
    picks = regret_picks(cand, types, spec)
    for c in ("minimax", "mean"):
        assert picks[c].index == expected[c], c
        assert picks[c].worst == pytest.approx(float(regret[:, expected[c]].max()), abs=1e-9)
        assert picks[c].mean == pytest.approx(float(regret[:, expected[c]].mean()), abs=1e-9)


def test_pruned_picks_keep_the_tie_rule():
    """Duplicated candidates tie exactly: the lowest index must win, as on the full table."""
    types = theta_grid(0.5)
    base = best_responses(theta_grid(1.0), SPEC).policy
    cand = torch.cat([base[[4, 2]], base, base[[2, 4]]])  # duplicates before and after
    expected, _ = _full_table_pick(cand, types, SPEC)
    picks = regret_picks(cand, types, SPEC)
    assert {c: picks[c].index for c in expected} == expected


# ---------------------------------------------------------------- the cache
def _tensor_entry(value=None):
    value = torch.arange(6, dtype=torch.float64) if value is None else value
    calls = []

    def compute():
        calls.append(1)
        return value.clone()

    return compute, calls


def test_cache_hit_and_files(tmp_path):
    compute, calls = _tensor_entry()
    a = cached("t", (1,), compute, cache_dir=tmp_path, expect=((6,), torch.float64))
    b = cached("t", (1,), compute, cache_dir=tmp_path, expect=((6,), torch.float64))
    assert torch.equal(a, b) and len(calls) == 1
    assert [p.name for p in tmp_path.iterdir()] == [entry_path("t", (1,), tmp_path).name]  # no lock or temp files left


def test_the_key_holds_the_code_version(tmp_path, monkeypatch):
    compute, calls = _tensor_entry()
    first = entry_path("t", (1,), tmp_path)
    cached("t", (1,), compute, cache_dir=tmp_path)
    monkeypatch.setattr(tables, "code_version", lambda: "other-code")
    assert entry_path("t", (1,), tmp_path) != first
    cached("t", (1,), compute, cache_dir=tmp_path)
    assert len(calls) == 2


def test_the_code_version_follows_the_code_not_its_documentation(tmp_path):
    """An edit of what the game code computes changes the version; docstrings, comments and layout do not."""
    module = tmp_path / "solver.py"
    module.write_text('"""Solve."""\n\nTOL = 1e-9  # a tolerance\n\n\ndef f(x):\n    """Doc."""\n    return x * TOL\n')
    before = tables.code_digest(tmp_path)
    module.write_text('"""Solve, said otherwise."""\nTOL = 1e-9\ndef f(x):\n    """Other doc."""\n    return x * TOL\n')
    assert tables.code_digest(tmp_path) == before
    module.write_text('"""Solve."""\nTOL = 1e-8\ndef f(x):\n    return x * TOL\n')
    assert tables.code_digest(tmp_path) != before
    assert tables.code_version() == tables.code_digest(Path(tables.__file__).parent)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_corrupt_entries_are_reported_and_recomputed(tmp_path, caplog, damage):
    compute, calls = _tensor_entry()
    cached("t", (1,), compute, cache_dir=tmp_path)
    path = entry_path("t", (1,), tmp_path)
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "garbage": os.urandom(200), "empty": b""}[damage])
    with caplog.at_level(logging.WARNING, logger="rp_torchrl.game.tables"):
        value = cached("t", (1,), compute, cache_dir=tmp_path)
    assert torch.equal(value, torch.arange(6, dtype=torch.float64)) and len(calls) == 2
    assert str(path) in caplog.text
    assert torch.equal(cached("t", (1,), compute, cache_dir=tmp_path), value) and len(calls) == 2  # rewritten soundly


def test_foreign_tensors_under_an_entrys_name_are_refused(tmp_path, caplog):
    compute, calls = _tensor_entry()
    path = entry_path("t", (1,), tmp_path)
    tmp_path.mkdir(exist_ok=True)
    torch.save(torch.zeros(6, dtype=torch.float64), path)  # a bare tensor, no checksum
    with caplog.at_level(logging.WARNING):
        assert torch.equal(cached("t", (1,), compute, cache_dir=tmp_path), torch.arange(6, dtype=torch.float64))
    assert len(calls) == 1 and str(path) in caplog.text

    entry = torch.load(path, weights_only=True)
    entry["value"] = torch.ones(6, dtype=torch.float64)  # changed value, stale checksum
    torch.save(entry, path)
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert torch.equal(cached("t", (1,), compute, cache_dir=tmp_path), torch.arange(6, dtype=torch.float64))
    assert len(calls) == 2 and "checksum" in caplog.text

    other = torch.ones(3, dtype=torch.float32)  # a sound entry of the wrong shape and dtype
    entry = {**torch.load(path, weights_only=True), "value": other, "sha256": tables.checksum(other)}
    torch.save(entry, path)
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert cached("t", (1,), compute, cache_dir=tmp_path, expect=((6,), torch.float64)).shape == (6,)
    assert len(calls) == 3 and "shapes" in caplog.text

    moved = entry_path("t", (2,), tmp_path)  # a sound entry copied under another key's name
    os.replace(path, moved)
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        cached("t", (2,), compute, cache_dir=tmp_path)
    assert len(calls) == 4 and "another key" in caplog.text


class _Malicious:
    marker = None

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("writer", ["pickle", "torch.save"])
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_a_pickle_in_the_cache_never_runs(tmp_path, caplog, writer):
    marker = tmp_path / "pwned"
    _Malicious.marker = str(marker)
    compute, calls = _tensor_entry()
    path = entry_path("t", (1,), tmp_path)
    with open(path, "wb") as f:
        if writer == "pickle":
            pickle.dump({"value": _Malicious()}, f)
        else:
            torch.save({"format": tables.CACHE_FORMAT, "value": _Malicious()}, f)
    assert not marker.exists()  # writing it ran nothing either
    with caplog.at_level(logging.WARNING):
        value = cached("t", (1,), compute, cache_dir=tmp_path)
    assert not marker.exists()
    assert len(calls) == 1 and torch.equal(value, torch.arange(6, dtype=torch.float64))
    assert str(path) in caplog.text


def test_stale_lock_files_are_removed_and_parallel_callers_compute_once(tmp_path):
    path = entry_path("t", (1,), tmp_path)
    lock = path.with_name(path.name + ".lock")
    lock.write_text("")  # left by a crashed job
    calls = []
    barrier = threading.Barrier(4)

    def compute():
        calls.append(1)
        return torch.arange(6, dtype=torch.float64)

    results = []

    def job():
        barrier.wait()
        results.append(cached("t", (1,), compute, cache_dir=tmp_path))

    threads = [threading.Thread(target=job) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and all(torch.equal(r, results[0]) for r in results)
    assert not lock.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_best_responses_round_trip_through_the_cache(tmp_path):
    types = theta_grid(1.0)
    a = best_responses(types, SPEC, cache_dir=tmp_path)
    b = best_responses(types, SPEC, cache_dir=tmp_path)
    assert torch.equal(a.policy, b.policy) and torch.equal(a.q, b.q) and a.iterations == b.iterations


def test_progress_is_reported(small):
    types, _, cand = small
    seen = []
    value_table(cand[:3], types, SPEC, "G", progress=lambda done, total: seen.append((done, total)))
    assert seen[-1] == (3, 3)


def test_canonical_tables_have_the_same_returns_and_merge_equivalent_actions():
    """Actions with the same kernel row at y's cell (on an edge "up" is blocked like "stay") give the same
    next-cell law and y's reward ignores its action: the canonical table has the same J and G bit for bit."""
    from rp_torchrl.game import discounted_return, episode_return, gathering_mdp
    from rp_torchrl.game.kernels import canonical_actions, canonical_table

    spec = GameSpec()
    canon = canonical_actions(spec)
    assert canon[0, 2] == 0 and canon[4, 2] == 0  # top row: stay moves like up
    assert canon[4, 12] == 4 and (canon[:, 12] == torch.arange(5)).all()  # an inner cell: all five differ
    generator = torch.Generator().manual_seed(0)
    tables = torch.randint(5, (6, spec.num_states), generator=generator)
    canonical = canonical_table(tables, spec)
    assert (canonical != tables).any() and torch.equal(canonical_table(canonical, spec), canonical)
    mdps = gathering_mdp(torch.tensor([[0.3, -0.7]] * 6, dtype=torch.float64), spec)
    assert torch.equal(episode_return(mdps, canonical, spec.horizon), episode_return(mdps, tables, spec.horizon))
    torch.testing.assert_close(discounted_return(mdps, canonical), discounted_return(mdps, tables), rtol=0, atol=1e-9)


def test_g_table_on_torch_threads_equals_the_one_thread_table():
    """With several threads G's columns run on torch's threads (all types in one chunk): the same numbers."""
    spec = GameSpec()
    pool = best_responses(theta_grid(1.0), spec).policy
    thetas = theta_grid(0.5)
    one = value_table(pool, thetas, spec, "G", threads=1)
    two = value_table(pool, thetas, spec, "G", threads=2)
    assert torch.equal(one, two)


def test_every_table_build_shows_a_progress_bar_when_the_app_asks(tmp_path):
    """With the app's bar factory installed, a build that got no progress callback shows one bar per table,
    named after its cache entry, that reaches its total and is closed."""
    bars = []

    class Bar:
        def __init__(self, desc, total):
            self.desc, self.total, self.n, self.closed = desc, total, 0, False
            bars.append(self)

        def update(self, n):
            self.n += n

        def close(self):
            self.closed = True

    grid = theta_grid(1.0)
    tables.show_progress_bars(Bar)
    try:
        policies = best_responses(grid, GameSpec(), cache_dir=tmp_path).policy
        value_table(policies, grid, GameSpec(), "G", cache_dir=tmp_path)
        best_responses(grid, GameSpec())  # no cache entry to name it: still a bar
    finally:
        tables.show_progress_bars(None)
    assert [b.desc for b in bars] == ["computing best_responses", "computing G_table", "computing a table"]
    assert all(b.n == b.total and b.closed for b in bars)
    value_table(policies, grid, GameSpec(), "G")  # no factory: no bar
    assert len(bars) == 3
