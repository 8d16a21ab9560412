"""AdaptDQN: the network of docs/game.md, its greedy policy, the trainer and its checkpoints."""

from __future__ import annotations

import copy
import signal

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import TransformedEnv

from rp_torchrl.envs import GatheringEnv, GridTheta, ThetaTransform, UniformTheta
from rp_torchrl.game import GameSpec, native, theta_grid
from rp_torchrl.inference import OracleInference
from rp_torchrl.policies import AdaptDQNPolicy, make_q_network
from rp_torchrl.policies.dqn import q_values_from_cells
from rp_torchrl.stop import Interrupted
from rp_torchrl.training import AdaptDQNTrainer, FusedAdamStep, RegressionStep, grid_index, grid_q_star, make_adam

SPEC = GameSpec()


@pytest.fixture(scope="session")
def q_cache(tmp_path_factory):
    """One cache folder for the session: Q* of the 81 training types is solved once (~5 s)."""
    return tmp_path_factory.mktemp("q_star_cache")


def small_trainer(cache_dir, target="qstar", seed=0, **overrides) -> AdaptDQNTrainer:
    """A trainer with a budget of seconds: 64 envs, 20 batches of 25 steps each."""
    kwargs = dict(target=target, total_frames=64 * 25 * 20, num_envs=64, steps_per_batch=25, updates_per_batch=8,
                  minibatch_size=512, lr=3e-3, lr_final=3e-4, seed=seed, cache_dir=cache_dir, log_every=1)
    kwargs.update(overrides)
    return AdaptDQNTrainer(**kwargs)


def all_grid_inputs(step: float = 0.25):
    """The 52 inputs of every (type of Theta_step, joint state) pair, and the pairs' indices."""
    C, S = SPEC.num_cells, SPEC.num_states
    points = theta_grid(step).float()
    k = torch.arange(len(points)).repeat_interleave(S)
    s = torch.arange(S).repeat(len(points))
    x = torch.cat([nn.functional.one_hot(s // C, C).float(), nn.functional.one_hot(s % C, C).float(), points[k]], -1)
    return x, k, s


# ---------------------------------------------------------------------- the network
def test_network_has_the_layers_and_activations_of_the_spec():
    net = make_q_network(SPEC)
    layers = list(net.children())
    linears = [m for m in layers if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(52, 64), (64, 32), (32, 16), (16, 5)]
    # Linear, LeakyReLU(0.1), Linear, LeakyReLU(0.1), Linear, LeakyReLU(0.1), Linear: the output is linear
    kinds = [type(m) for m in layers]
    assert kinds == [nn.Linear, nn.LeakyReLU] * 3 + [nn.Linear]
    assert all(m.negative_slope == 0.1 for m in layers if isinstance(m, nn.LeakyReLU))
    assert net(torch.zeros(7, 52)).shape == (7, 5)
    # a linear output layer: scaling the last hidden activations scales the output minus its bias
    h = torch.randn(3, 16)
    last = layers[-1]
    assert torch.allclose(last(2 * h) - last.bias, 2 * (last(h) - last.bias), atol=1e-6)


def test_network_negative_inputs_leak_with_slope_0_1():
    net = make_q_network(SPEC)
    act = list(net.children())[1]
    x = torch.tensor([-2.0, -0.5, 0.0, 1.5])
    assert torch.equal(act(x), torch.tensor([-0.2, -0.05, 0.0, 1.5]))


# ---------------------------------------------------------------------- the policy
def test_action_table_agrees_with_the_network_forward():
    torch.manual_seed(3)
    policy = AdaptDQNPolicy(make_q_network(SPEC), SPEC)
    theta = torch.cat([theta_grid(1.0), UniformTheta()(6, torch.Generator().manual_seed(0))]).to(torch.float64)
    N, S, C = len(theta), SPEC.num_states, SPEC.num_cells
    table = policy.action_table(theta)
    assert table.shape == (N, S) and table.dtype == torch.int64

    s = torch.arange(S).repeat(N)
    td = TensorDict(x_cell=s // C, y_cell=s % C, theta_t=theta.repeat_interleave(S, 0).float(), batch_size=[N * S])
    out = policy(td)
    values = out["action_value"].reshape(N, S, 5)
    assert torch.allclose(policy.q_values(theta), values, atol=1e-5)
    # the same greedy action wherever the best two values are not within round-off of each other
    top2 = values.topk(2, -1).values
    clear = (top2[..., 0] - top2[..., 1]) > 1e-4
    assert clear.float().mean() > 0.99
    assert torch.equal(table[clear], out["action"].reshape(N, S)[clear])


def test_action_table_blocks_and_repeated_types_change_nothing():
    torch.manual_seed(6)
    net = make_q_network(SPEC)
    theta = UniformTheta()(13, torch.Generator().manual_seed(1)).to(torch.float64)
    theta = torch.cat([theta, theta[:4]])  # repeated types are computed once and copied
    default = AdaptDQNPolicy(net, SPEC)
    assert default.table_chunk == 4096 // SPEC.num_states
    q = default.q_values(theta)
    table = default.action_table(theta)
    float64 = AdaptDQNPolicy(copy.deepcopy(net).double(), SPEC).q_values(theta).argmax(-1)  # what the table is
    assert torch.equal(table, float64) and torch.equal(table[13:], table[:4])
    for chunk in (1, 5, 64):
        other = AdaptDQNPolicy(net, SPEC, table_chunk=chunk)
        torch.testing.assert_close(other.q_values(theta), q, rtol=1e-6, atol=1e-6)
        assert torch.equal(other.action_table(theta), float64)
        with native.switched_off():  # the torch ops' blocks
            assert torch.equal(other.action_table(theta), float64)


def test_forward_reads_observation_aug_or_builds_it_from_the_cells():
    torch.manual_seed(0)
    policy = AdaptDQNPolicy(make_q_network(SPEC), SPEC)
    x, y = torch.tensor([0, 7, 24]), torch.tensor([24, 3, 24])
    theta = torch.tensor([[0.5, -0.25], [1.0, 1.0], [-1.0, 0.0]])
    aug = policy.augmented_observation(x, y, theta)
    assert aug.shape == (3, 52) and torch.equal(aug[:, 50:], theta)
    assert aug[0, 0] == 1 and aug[0, 25 + 24] == 1 and aug[:, :50].sum() == 6
    from_cells = policy(TensorDict(x_cell=x, y_cell=y, theta_t=theta, batch_size=[3]))
    from_aug = policy(TensorDict(observation_aug=aug, x_cell=x, y_cell=y, theta_t=theta, batch_size=[3]))
    assert torch.equal(from_cells["action_value"], from_aug["action_value"])
    # the augmented observation wins when present: a different theta in it changes the values
    aug2 = aug.clone()
    aug2[:, 50:] = -theta
    other = policy(TensorDict(observation_aug=aug2, x_cell=x, y_cell=y, theta_t=theta, batch_size=[3]))
    assert not torch.equal(other["action_value"], from_aug["action_value"])


def test_policy_runs_in_env_rollout_behind_theta_transform_with_batch_64():
    torch.manual_seed(0)
    policy = AdaptDQNPolicy(make_q_network(SPEC), SPEC)
    env = TransformedEnv(GatheringEnv(SPEC, batch_size=64, theta_sampler=GridTheta(0.25), seed=1),
                         ThetaTransform(OracleInference(SPEC)))
    td = env.rollout(12, policy, break_when_any_done=False)
    assert td.batch_size == (64, 12)
    action = td["action"]
    assert action.dtype == torch.int64 and action.min() >= 0 and action.max() < 5
    # the actions are the greedy actions of the network on the observation the transform wrote
    expected = policy.q_network(td["observation_aug"]).argmax(-1)
    assert torch.equal(action, expected)
    assert torch.equal(td["theta_t"].double(), td["theta"])  # the oracle feeds the true type
    # and the same as the table of the instance's type at its state
    s = td["x_cell"] * SPEC.num_cells + td["y_cell"]
    table = policy.action_table(td["theta"][:, 0])
    assert (table.gather(1, s) == action).float().mean() > 0.99


def test_q_values_from_cells_equal_the_network_on_one_hot_inputs():
    torch.manual_seed(1)
    net = make_q_network(SPEC)
    C, B = SPEC.num_cells, 300
    x, y = torch.randint(C, (B,)), torch.randint(C, (B,))
    theta = 2 * torch.rand(B, 2) - 1
    obs = torch.cat([nn.functional.one_hot(x, C).float(), nn.functional.one_hot(y, C).float(), theta], -1)
    expected = net(obs)
    got = q_values_from_cells(net, x, y, theta)
    assert got.shape == (B, 5)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    # differentiable in the same parameters: the gradients agree too
    grads_cells = torch.autograd.grad(got.square().sum(), list(net.parameters()))
    grads_onehot = torch.autograd.grad(expected.square().sum(), list(net.parameters()))
    for a, b in zip(grads_cells, grads_onehot):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------------- training
def regression_minibatch(B=257, seed=0):
    g = torch.Generator().manual_seed(seed)
    C = SPEC.num_cells
    x, y = torch.randint(C, (B,), generator=g), torch.randint(C, (B,), generator=g)
    theta = theta_grid(0.25).float()[torch.randint(81, (B,), generator=g)]
    target = 0.1 * torch.randn(B, 5, generator=g)
    obs = torch.cat([nn.functional.one_hot(x, C).float(), nn.functional.one_hot(y, C).float(), theta], -1)
    return torch.stack([x, C + y], -1), theta, target, obs


@pytest.mark.parametrize("path", ["compiled", "torch ops"])
@pytest.mark.parametrize("hidden", [(64, 32, 16), (20, 72)])
def test_regression_step_gradients_equal_autograd_on_the_one_hot_inputs(monkeypatch, path, hidden):
    """Both paths of the step (mlp.c where it builds, the torch ops), the paper's widths and two that are not
    multiples of the compiled loop's vector."""
    if path == "torch ops":
        monkeypatch.setenv(native.ENV_SWITCH, "0")
    elif native.library() is None:
        pytest.skip("the compiled step cannot be built here")
    torch.manual_seed(2)
    net = make_q_network(SPEC, hidden_sizes=hidden)
    cells, theta, target, obs = regression_minibatch()
    step = RegressionStep(net, make_adam(net.parameters(), 1e-3))
    assert (step._compiled() is not None) == (path == "compiled")
    loss, grads = step.gradients(cells, theta, target)
    expected_loss = (net(obs) - target).pow(2).mean()
    expected = torch.autograd.grad(expected_loss, list(net.parameters()))
    torch.testing.assert_close(loss, expected_loss.detach(), rtol=1e-5, atol=1e-7)
    assert [g.shape for g in grads] == [p.shape for p in net.parameters()]
    for g, e in zip(grads, expected):
        torch.testing.assert_close(g, e, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("path", ["compiled", "torch ops"])
def test_regression_step_is_adam_on_the_autograd_loss(monkeypatch, path):
    """Five steps of RegressionStep move the network as five steps of Adam on autograd's gradients."""
    if path == "torch ops":
        monkeypatch.setenv(native.ENV_SWITCH, "0")
    torch.manual_seed(4)
    net = make_q_network(SPEC)
    ref = make_q_network(SPEC)
    ref.load_state_dict(net.state_dict())
    step = RegressionStep(net, make_adam(net.parameters(), 1e-2))
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
    for i in range(5):
        cells, theta, target, obs = regression_minibatch(seed=i)
        step(cells, theta, target)
        ref_opt.zero_grad()
        (ref(obs) - target).pow(2).mean().backward()
        ref_opt.step()
    for p, r in zip(net.parameters(), ref.parameters()):
        torch.testing.assert_close(p, r, rtol=1e-4, atol=1e-6)


def test_fused_adam_step_is_bit_identical_to_the_optimizer_step():
    torch.manual_seed(5)
    a, b = make_q_network(SPEC), make_q_network(SPEC)
    b.load_state_dict(a.state_dict())
    opt_a, opt_b = make_adam(a.parameters(), 1e-2), make_adam(b.parameters(), 1e-2)
    direct = FusedAdamStep(opt_b)
    for i in range(4):
        grads = [torch.randn_like(p) for p in a.parameters()]
        for p, g in zip(a.parameters(), grads):
            p.grad = g.clone()
        opt_a.step()
        direct([g.clone() for g in grads])
        for group in (opt_a.param_groups[0], opt_b.param_groups[0]):
            group["lr"] *= 0.5  # as the scheduler does: read at every step
    assert direct._state is not None  # the direct kernel ran (after Adam's own first step)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    state_a, state_b = opt_a.state_dict()["state"], opt_b.state_dict()["state"]
    assert all(torch.equal(state_a[k][n], state_b[k][n]) for k in state_a for n in state_a[k])


def test_unknown_training_mode_raises_naming_the_allowed_ones(q_cache):
    with pytest.raises(ValueError, match=r"target must be one of \('qstar', 'td'\); got 'sarsa'"):
        AdaptDQNTrainer(target="sarsa", cache_dir=q_cache)


@pytest.mark.parametrize("bad", [dict(num_envs=0), dict(exploration_init=0.01, exploration_end=0.5), dict(lr=0.0),
                                 dict(train_grid_step=0.3), dict(target_update_tau=0.0)])
def test_bad_training_arguments_raise(q_cache, bad):
    with pytest.raises(ValueError):
        AdaptDQNTrainer(cache_dir=q_cache, **bad)


def test_grid_index_finds_each_training_type():
    points = theta_grid(0.25)
    assert torch.equal(grid_index(points, 0.25), torch.arange(81))


def test_short_training_run_lowers_the_regression_loss(q_cache):
    x, k, s = all_grid_inputs()
    target = 0.01 * grid_q_star(0.25, SPEC, q_cache).float()[k, s]  # (1 - gamma) Q* at every (type, state)
    logged = []
    trainer = small_trainer(q_cache, log=lambda m, step: logged.append(m))
    with torch.no_grad():
        before = (trainer.q_network(x) - target).pow(2).mean().item()
    trainer.train()
    with torch.no_grad():
        after = (trainer.q_network(x) - target).pow(2).mean().item()
    assert after < 0.2 * before, (before, after)
    losses = [m["train/loss"] for m in logged]
    assert len(losses) == 20 and losses[-1] < 0.2 * losses[0]
    # the hooks report epsilon falling linearly to its end value, and the learning rate
    eps = [m["train/epsilon"] for m in logged]
    assert eps == pytest.approx([1.0 - 0.99 * i / 19 for i in range(20)])
    assert logged[-1]["train/lr"] == pytest.approx(3e-4) and logged[-1]["train/env_steps_per_s"] > 0


def test_training_is_reproducible_with_a_seed(q_cache):
    a = small_trainer(q_cache, seed=5, total_frames=64 * 25 * 3)
    b = small_trainer(q_cache, seed=5, total_frames=64 * 25 * 3)
    c = small_trainer(q_cache, seed=6, total_frames=64 * 25 * 3)
    for t in (a, b, c):
        t.train()
    for pa, pb, pc in zip(a.q_network.parameters(), b.q_network.parameters(), c.q_network.parameters()):
        assert torch.equal(pa, pb)
    assert not all(torch.equal(pa, pc) for pa, pc in zip(a.q_network.parameters(), c.q_network.parameters()))


def test_progress_hook_sees_every_batch(q_cache):
    seen = []
    small_trainer(q_cache, total_frames=64 * 25 * 4, progress=lambda done, total: seen.append((done, total))).train()
    assert seen == [(64 * 25 * i, 64 * 25 * 4) for i in range(1, 5)]


def test_td_mode_trains_with_dqn_loss_and_a_delayed_target(q_cache):
    trainer = small_trainer(q_cache, target="td", total_frames=64 * 25 * 4, replay_size=10_000)
    online_before = [p.clone() for p in trainer.q_network.parameters()]
    trainer.train()
    assert trainer.step == 4
    online = trainer.loss_module.value_network_params.flatten_keys()
    delayed = trainer.loss_module.target_value_network_params.flatten_keys()
    # the loss trains the network itself (no copy), and its target copy lags behind
    assert any(not torch.equal(p0, p) for p0, p in zip(online_before, trainer.q_network.parameters()))
    network_storage = {p.data_ptr() for p in trainer.q_network.parameters()}
    assert len(online.keys()) == 8 and all(v.data_ptr() in network_storage for v in online.values())
    assert not all(torch.equal(online[k], delayed[k]) for k in online.keys())


# ---------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trips_network_optimiser_and_step(q_cache, tmp_path):
    trainer = small_trainer(q_cache, total_frames=64 * 25 * 3)
    trainer.train()
    path = trainer.save_checkpoint(tmp_path / "ckpt.pt")

    fresh = small_trainer(q_cache, total_frames=64 * 25 * 3)  # the same config: only a resume of it loads
    x = torch.rand(33, 52)
    assert not torch.equal(fresh.q_network(x), trainer.q_network(x))
    fresh.load_checkpoint(path)
    assert torch.equal(fresh.q_network(x), trainer.q_network(x))
    assert fresh.step == trainer.step == 3
    opt_a, opt_b = trainer.optimizer.state_dict(), fresh.optimizer.state_dict()
    assert opt_a["param_groups"] == opt_b["param_groups"]
    for key, state in opt_a["state"].items():
        for name, value in state.items():
            assert torch.equal(value, opt_b["state"][key][name]), name
    assert fresh.lr_scheduler.state_dict() == trainer.lr_scheduler.state_dict()

    policy = AdaptDQNPolicy.from_checkpoint(path)
    theta = theta_grid(0.5)
    assert torch.equal(policy.action_table(theta), trainer.policy().action_table(theta))
    ckpt = torch.load(path, weights_only=False)
    assert ckpt["architecture"] == {"in_features": 52, "hidden_sizes": [64, 32, 16], "out_features": 5,
                                    "activation": "LeakyReLU", "negative_slope": 0.1}


def test_a_resumed_training_ends_with_the_uninterrupted_network(q_cache, tmp_path):
    """Stopped by a signal after its first segment (5 batches of 100 steps: one episode), then resumed from
    the checkpoint in a fresh trainer, training ends with the uninterrupted run's network, bit for bit, and
    its schedules go on where they stopped (epsilon and lr of every batch as in the uninterrupted run)."""
    args = dict(total_frames=64 * 100 * 10, steps_per_batch=100, updates_per_batch=4)
    logged_whole, logged_parts = [], []
    whole = small_trainer(q_cache, **args, log=lambda m, step: logged_whole.append((step, m)))
    whole.train()
    assert whole.segment_batches == 5

    path = tmp_path / "checkpoint.pt"
    stopping = small_trainer(q_cache, **args, checkpoint_path=path, stop=lambda: signal.SIGTERM,
                             log=lambda m, step: logged_parts.append((step, m)))
    with pytest.raises(Interrupted, match=r"SIGTERM during AdaptDQN training at batch 5 of 10"):
        stopping.train()
    assert torch.load(path, weights_only=True)["step"] == 5
    resumed = small_trainer(q_cache, **args, checkpoint_path=path, log=lambda m, step: logged_parts.append((step, m)))
    resumed.load_checkpoint(path)
    resumed.train()
    for a, b in zip(whole.q_network.state_dict().values(), resumed.q_network.state_dict().values()):
        assert torch.equal(a, b)
    assert [(step, m["train/loss"], m["train/epsilon"], m["train/lr"]) for step, m in logged_parts] == \
        [(step, m["train/loss"], m["train/epsilon"], m["train/lr"]) for step, m in logged_whole]
    assert logged_whole[0][1]["train/epsilon"] == 1.0 and logged_whole[-1][1]["train/epsilon"] == pytest.approx(0.01)
    assert logged_whole[0][1]["train/lr"] == 3e-3 and logged_whole[-1][1]["train/lr"] == pytest.approx(3e-4)
    assert torch.load(path, weights_only=True)["step"] == 10  # the last checkpoint is the finished network


def test_a_resumed_td_training_ends_with_the_uninterrupted_network(q_cache, tmp_path):
    """td mode: the checkpoint of a stopped run holds the replay buffer (and the target network), so the
    resumed run samples what the uninterrupted one sampled and ends with its network bit for bit; the
    final checkpoint leaves the buffer out."""
    args = dict(target="td", total_frames=64 * 100 * 10, steps_per_batch=100, updates_per_batch=4,
                replay_size=5_000, minibatch_size=256)
    whole = small_trainer(q_cache, **args)
    whole.train()
    path = tmp_path / "checkpoint.pt"
    stopping = small_trainer(q_cache, **args, checkpoint_path=path, stop=lambda: signal.SIGTERM)
    with pytest.raises(Interrupted):
        stopping.train()
    assert "replay" in torch.load(path, weights_only=True)
    resumed = small_trainer(q_cache, **args, checkpoint_path=path)
    resumed.load_checkpoint(path)
    resumed.train()
    for a, b in zip(whole.q_network.state_dict().values(), resumed.q_network.state_dict().values()):
        assert torch.equal(a, b)
    assert "replay" not in torch.load(path, weights_only=True)  # the finished network only


def test_a_resume_with_another_budget_or_a_checkpoint_off_a_segment_is_refused(q_cache, tmp_path):
    trainer = small_trainer(q_cache, total_frames=64 * 100 * 5, steps_per_batch=100, updates_per_batch=2)
    trainer.train()
    path = trainer.save_checkpoint(tmp_path / "checkpoint.pt")
    longer = small_trainer(q_cache, total_frames=64 * 100 * 10, steps_per_batch=100, updates_per_batch=2)
    with pytest.raises(ValueError, match=r"algo\.train\.total_frames: 32000 in the checkpoint, 64000 here"):
        longer.load_checkpoint(path)
    with pytest.raises(ValueError, match=r"algo\.train\.checkpoint_every must be null or a multiple of 5"):
        small_trainer(q_cache, steps_per_batch=100, checkpoint_every=7)
    state = torch.load(path, weights_only=True)
    state["step"] = 3  # not where every episode has ended
    torch.save(state, path)
    trainer = small_trainer(q_cache, total_frames=64 * 100 * 5, steps_per_batch=100, updates_per_batch=2)
    trainer.load_checkpoint(path)
    with pytest.raises(ValueError, match="not at the end of a segment"):
        trainer.train()


def test_td_checkpoint_keeps_the_target_network(q_cache, tmp_path):
    trainer = small_trainer(q_cache, target="td", total_frames=64 * 25 * 2, replay_size=10_000)
    trainer.train()
    path = trainer.save_checkpoint(tmp_path / "td.pt")
    fresh = small_trainer(q_cache, target="td", total_frames=64 * 25 * 2, replay_size=10_000)
    fresh.load_checkpoint(path)
    for k, v in trainer.loss_module.target_value_network_params.flatten_keys().items():
        assert torch.equal(v, fresh.loss_module.target_value_network_params.flatten_keys()[k])
    with pytest.raises(ValueError, match=r"algo\.train\.target: 'td' in the checkpoint, 'qstar' here"):
        small_trainer(q_cache).load_checkpoint(path)


def test_loading_a_checkpoint_of_another_architecture_raises(q_cache, tmp_path):
    trainer = small_trainer(q_cache)
    ckpt = trainer.state_dict()
    other = make_q_network(SPEC, hidden_sizes=(32, 16))
    ckpt["architecture"]["hidden_sizes"] = [32, 16]
    ckpt["q_network"] = other.state_dict()
    torch.save(ckpt, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"hidden_sizes: checkpoint has \[32, 16\], network has \[64, 32, 16\]"):
        trainer.load_checkpoint(tmp_path / "other.pt")
    torch.save({"weights": other.state_dict()}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not an AdaptDQN checkpoint"):
        trainer.load_checkpoint(tmp_path / "foreign.pt")


# ---------------------------------------------------------------------- quality (minutes)
@pytest.mark.slow
def test_default_budget_reaches_the_quality_target():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "policy_quality.py"
    module_spec = importlib.util.spec_from_file_location("policy_quality", path)
    quality = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(quality)
    policy = AdaptDQNTrainer(target="qstar", seed=0).train()
    scores = quality.QualityScorer().scores(policy)
    assert scores.mean() >= 0.98 and scores.min() >= 0.90, (float(scores.mean()), float(scores.min()))


# ------------------------------------------------------------------ checkpoints that cannot lie
def test_a_checkpoint_of_another_game_is_refused_naming_the_fields(q_cache, tmp_path):
    other = GameSpec(gamma=0.95)
    trainer = small_trainer(q_cache, spec=other, total_frames=64 * 25 * 2)
    trainer.train()
    path = trainer.save_checkpoint(tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match=r"another game: env\.gamma: checkpoint has 0\.95, this run has 0\.99"):
        small_trainer(q_cache).load_checkpoint(path)
    with pytest.raises(ValueError, match=r"env\.gamma"):
        AdaptDQNPolicy.from_checkpoint(path, SPEC)
    assert AdaptDQNPolicy.from_checkpoint(path, other).spec == other  # the same game is accepted
    assert not list(tmp_path.glob(".checkpoint.pt.tmp*"))  # written atomically, no temporary left


class _Planted:
    """A pickle that would create a file when loaded."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_planted_pickle_is_not_run_and_is_refused(tmp_path):
    marker, path = tmp_path / "ran", tmp_path / "checkpoint.pt"
    torch.save({"format": "rp_torchrl.adapt_dqn/1", "payload": _Planted(marker)}, path)
    with pytest.raises(ValueError, match="cannot be read as an AdaptDQN checkpoint"):
        AdaptDQNPolicy.from_checkpoint(path, SPEC)
    assert not marker.exists()


def test_a_diverging_run_stops_with_the_batch_and_the_remedy(q_cache):
    with pytest.raises(FloatingPointError,
                       match=r"diverged: the loss is (nan|inf) at batch \d+ of 20 .* lower algo\.train\.lr"):
        small_trainer(q_cache, lr=1e12, lr_final=1e11).train()
