"""AdaptDQN: one type-conditioned Q-network ``Q(s, theta_t, .)`` for every partner type (docs/game.md).

The network reads the augmented observation of docs/game.md, one-hot(x) (25), one-hot(y) (25) and
theta_t (2), 52 floats, through hidden layers 64, 32, 16 with LeakyReLU(0.1) to a linear output of
the 5 action values. It is built from TorchRL parts: :class:`torchrl.modules.MLP` for the network,
:class:`~torchrl.modules.QValueActor` for the greedy action and
:class:`~torchrl.modules.EGreedyModule` for exploration during training.

The network may predict scaled values ``scale * Q`` (training uses ``scale = 1 - gamma``, which
docs/game.md allows): a positive factor changes no greedy action.

Training lives in :mod:`rp_torchrl.training.adaptdqn`; this module holds what a trained
network needs at test time: :class:`AdaptDQNPolicy` and the checkpoint helpers.

Source: AdaptDQN of Ghosh, Tschiatschek, Mahdavi and Singla, *Towards Deployment of Robust AI Agents for
Human-Machine Partnerships* (arXiv:1910.02330), section "Training procedure AdaptDQN", Algorithm 3 and
Figure 2 (b).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import MLP, EGreedyModule, QValueActor, QValueModule

from ..game import native
from ..game.spec import NUM_ACTIONS, GameSpec
from .base import TypeConditionedPolicy

HIDDEN_SIZES: tuple[int, ...] = (64, 32, 16)  # docs/game.md
NEGATIVE_SLOPE = 0.1  # docs/game.md: LeakyReLU(0.1)
CHECKPOINT_FORMAT = "rp_torchrl.adapt_dqn/1"
TABLE_ROWS = 4096  # (type, state) rows per block of action_table: the block's activations fit a core's L2 cache
# action_table: states whose top two values in the network's dtype are within TIE_TOL * (1 + |top|) are decided
# in float64 (float32 round-off is below 1e-6 for the trained network: 10x and more inside this)
TIE_TOL = 1e-5


def observation_size(spec: GameSpec) -> int:
    """Length of the augmented observation: one-hot(x), one-hot(y), theta_t (52 on the 5 x 5 grid)."""
    return 2 * spec.num_cells + 2


def architecture(spec: GameSpec | None = None, hidden_sizes=HIDDEN_SIZES,
                 negative_slope: float = NEGATIVE_SLOPE) -> dict[str, Any]:
    """The description of the network stored in a checkpoint and compared when one is loaded."""
    spec = spec if spec is not None else GameSpec()
    return {
        "in_features": observation_size(spec),
        "hidden_sizes": [int(h) for h in hidden_sizes],
        "out_features": NUM_ACTIONS,
        "activation": "LeakyReLU",
        "negative_slope": float(negative_slope),
    }


def make_q_network(spec: GameSpec | None = None, *, hidden_sizes=HIDDEN_SIZES, negative_slope: float = NEGATIVE_SLOPE,
                   device: torch.device | str | None = None) -> MLP:
    """The Q-network of docs/game.md: Linear layers 52 -> 64 -> 32 -> 16 -> 5, LeakyReLU(0.1) between, linear output."""
    arch = architecture(spec, hidden_sizes, negative_slope)
    return MLP(
        in_features=arch["in_features"],
        out_features=arch["out_features"],
        num_cells=list(arch["hidden_sizes"]),
        activation_class=nn.LeakyReLU,
        activation_kwargs={"negative_slope": arch["negative_slope"]},
        device=device,
    )


def network_architecture(q_network: nn.Module) -> dict[str, Any]:
    """Read the architecture description back from a network built by :func:`make_q_network`."""
    linears = [m for m in q_network.modules() if isinstance(m, nn.Linear)]
    slopes = {m.negative_slope for m in q_network.modules() if isinstance(m, nn.LeakyReLU)}
    if not linears or len(slopes) > 1:
        raise ValueError("expected an MLP of Linear layers with one LeakyReLU slope")
    return {
        "in_features": linears[0].in_features,
        "hidden_sizes": [m.out_features for m in linears[:-1]],
        "out_features": linears[-1].out_features,
        "activation": "LeakyReLU",
        "negative_slope": float(slopes.pop()) if slopes else None,
    }


def first_layer_from_cells(layer: nn.Linear, x_cell: torch.Tensor, y_cell: torch.Tensor,
                           theta: torch.Tensor) -> torch.Tensor:
    """The first layer's output on one-hot(x), one-hot(y), theta without building the one-hot inputs, (B, H).

    ``W @ [onehot(x), onehot(y), theta] + b = W[:, x] + W[:, C + y] + W[:, 2C:] @ theta + b``: two
    row gathers of ``W^T`` and a (B, 2) x (2, H) product instead of a (B, 52) x (52, H) one; under
    autograd the weight's gradient is an index_add instead of an (H, B) x (B, 52) product.
    ``x_cell``, ``y_cell``: (B,) int64; ``theta``: (B, 2) in the layer's dtype.
    """
    W, b = layer.weight, layer.bias  # (H, 2C + 2), (H,)
    C = (W.shape[1] - theta.shape[-1]) // 2
    cell_rows = W[:, :2 * C].t().contiguous()  # (2C, H): rows x and C + y are the one-hot columns
    h = torch.addmm(b, theta, W[:, 2 * C:].t())
    return h + cell_rows.index_select(0, x_cell) + cell_rows.index_select(0, C + y_cell)


def q_values_from_cells(q_network: nn.Module, x_cell: torch.Tensor, y_cell: torch.Tensor,
                        theta: torch.Tensor) -> torch.Tensor:
    """``q_network(observation_aug)`` computed from the cells and theta, (B, 5): equal to float32 round-off.

    The first layer runs through :func:`first_layer_from_cells` (the one-hot inputs are never
    built), the other layers are the network's own modules, so the result is differentiable in
    the same parameters and a checkpoint or :class:`AdaptDQNPolicy` sees no difference.
    """
    layers = list(q_network.children())
    h = first_layer_from_cells(layers[0], x_cell, y_cell, theta)
    for layer in layers[1:]:
        h = layer(h)
    return h


def action_spec(device=None) -> Categorical:
    """The unbatched action spec of agent y (5 actions, on every grid), as QValueActor and EGreedyModule want it."""
    return Categorical(NUM_ACTIONS, shape=(), dtype=torch.long, device=device)


def make_qvalue_actor(q_network: nn.Module, *, observation_key: str = "observation_aug", action_key: str = "action",
                      device=None) -> QValueActor:
    """Greedy actor: writes ``action_value`` (the network's output) and ``action`` = its argmax
    (the first maximal action, i.e. the lowest index among exact ties)."""
    return QValueActor(q_network, in_keys=[observation_key], spec=action_spec(device=device), action_key=action_key)


def make_exploration_policy(actor: QValueActor, *, annealing_num_steps: int, eps_init: float = 1.0,
                            eps_end: float = 0.01, action_key: str = "action", device=None) -> TensorDictSequential:
    """The actor followed by epsilon-greedy exploration; epsilon falls linearly from ``eps_init`` to
    ``eps_end`` over ``annealing_num_steps`` calls of ``policy[-1].step()``."""
    egreedy = EGreedyModule(action_spec(device=device), eps_init=float(eps_init), eps_end=float(eps_end),
                            annealing_num_steps=int(annealing_num_steps), action_key=action_key, device=device)
    return TensorDictSequential(actor, egreedy)


class AdaptDQNPolicy(TypeConditionedPolicy):
    """``psi(s, theta_t) = argmax_a Q(s, theta_t, a)`` of a trained network (docs/game.md, AdaptDQN at test time).

    Reads ``observation_aug`` (the 52 inputs that :class:`~rp_torchrl.envs.ThetaTransform`
    writes) or, where it is absent, builds it from ``x_cell``, ``y_cell`` and ``theta_t``; writes
    ``action_value`` (the network's output) and, through TorchRL's ``QValueModule``, ``action`` (its
    argmax: the lowest action among exact ties) and ``chosen_action_value``. The exact evaluator reads
    :meth:`action_table` instead: the float64 network's greedy action at every state, which can differ
    from the float32 forward's argmax only where its top two values are within float32 round-off.

    Examples:
        >>> from tensordict import TensorDict
        >>> policy = AdaptDQNPolicy(make_q_network(GameSpec()), GameSpec())  # an untrained network, for the shapes
        >>> td = TensorDict(x_cell=torch.tensor([0, 12]), y_cell=torch.tensor([24, 3]), theta_t=torch.zeros(2, 2),
        ...                 batch_size=[2])
        >>> td = policy(td)  # builds observation_aug from the cells and theta_t
        >>> td["action_value"].shape, td["action"].shape
        (torch.Size([2, 5]), torch.Size([2]))
        >>> torch.equal(td["action"], td["action_value"].argmax(-1))
        True
        >>> policy.action_table(torch.zeros(3, 2)).shape  # the greedy table per type: (N, S)
        torch.Size([3, 625])
    """

    def __init__(self, q_network: nn.Module, spec: GameSpec | None = None, *, observation_key: str = "observation_aug",
                 table_chunk: int | None = None, **keys):
        super().__init__(spec, **keys)
        arch = network_architecture(q_network)
        if arch["in_features"] != observation_size(self.spec) or arch["out_features"] != NUM_ACTIONS:
            raise ValueError(f"q_network must map {observation_size(self.spec)} inputs to {NUM_ACTIONS} action values; "
                             f"got {arch['in_features']} -> {arch['out_features']}")
        self.q_network = q_network
        self.observation_key = observation_key
        # types per block in action_table / q_values: (chunk * S, 64) floats at a time, about TABLE_ROWS rows
        self.table_chunk = int(table_chunk) if table_chunk is not None else max(1, TABLE_ROWS // self.spec.num_states)
        if self.table_chunk < 1:
            raise ValueError(f"table_chunk must be >= 1; got {table_chunk!r}")
        # The greedy step is TorchRL's own: argmax of "action_value" (first maximum), "chosen_action_value".
        self.greedy = QValueModule(spec=action_spec(), action_value_key="action_value",
                                   out_keys=[self.action_key, "action_value", "chosen_action_value"])
        self.out_keys = list(self.greedy.out_keys)

    @property
    def device(self) -> torch.device:
        return next(self.q_network.parameters()).device

    def augmented_observation(self, x_cell: torch.Tensor, y_cell: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """one-hot(x), one-hot(y), theta: the network's input (..., 52), in the network's dtype."""
        C = self.spec.num_cells
        w = self.q_network[0].weight
        onehot_x = nn.functional.one_hot(x_cell.long(), C).to(w.dtype)
        onehot_y = nn.functional.one_hot(y_cell.long(), C).to(w.dtype)
        return torch.cat([onehot_x, onehot_y, theta.to(w.dtype)], -1)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key, None)
        if obs is None:
            obs = self.augmented_observation(tensordict.get("x_cell"), tensordict.get("y_cell"),
                                             tensordict.get(self.theta_key))
        w = self.q_network[0].weight
        values = self.q_network(obs.to(device=w.device, dtype=w.dtype))
        tensordict.set("action_value", values)
        return self.greedy(tensordict)

    @torch.no_grad()
    def q_values(self, theta: torch.Tensor) -> torch.Tensor:
        """The network's output at every joint state for each type: (N, S, 5), ``s = x * C + y``.

        The first layer acts on one-hot inputs, so its pre-activation at (x, y, theta) is
        ``W[:, x] + W[:, C + y] + W[:, 2C:] @ theta + b``: a (S, H) table of the cell part, shared
        by all types, plus one (H,) vector per type, instead of an (N * S, 52) x (52, H) product.
        """
        theta = theta.reshape(-1, 2)
        out = torch.empty(len(theta), self.spec.num_states, NUM_ACTIONS, device=self.device,
                          dtype=self.q_network[0].weight.dtype)
        self._value_blocks(theta, lambda lo, values: out[lo:lo + len(values)].copy_(values))
        return out

    def _first_layer(self, theta: torch.Tensor, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The two parts of the first layer's pre-activation: ``cells`` (S, H), ``W[:, x] + W[:, C + y] + b``
        at ``s = x * C + y``, and ``type_part`` (N, H), ``W[:, 2C:] @ theta``, in ``dtype`` (default: the
        network's)."""
        C, S = self.spec.num_cells, self.spec.num_states
        first = self.q_network[0]
        W, b = first.weight.to(dtype), first.bias.to(dtype)  # (H, 52), (H,)
        theta = theta.reshape(-1, 2).to(device=W.device, dtype=W.dtype)
        cells = (W[:, :C].T[:, None, :] + W[:, C:2 * C].T[None, :, :] + b).reshape(S, -1)
        return cells, theta @ W[:, 2 * C:].T

    def _value_blocks(self, theta: torch.Tensor, consume) -> None:
        """Run the network on every (type, state) pair, ``table_chunk`` types at a time, and hand each
        block's values, (k, S, 5), to ``consume(first_type_index, values)``.

        Why blocks: the activations of a block, ``(table_chunk * S, 64)`` floats and the smaller
        ones after, stay in the core's cache (about 4096 rows by default), and the buffers are
        allocated once; with large blocks the same arithmetic ran several times slower, bound by
        memory. The values handed on are overwritten by the next block.
        """
        S = self.spec.num_states
        layers = list(self.q_network.children())
        cells, type_part = self._first_layer(theta)
        n = max(1, min(self.table_chunk, len(type_part)))
        first_out = cells.new_empty(n, S, cells.shape[1])
        buffers = [cells.new_empty(n * S, m.out_features) for m in layers[1:] if isinstance(m, nn.Linear)]
        for lo in range(0, len(type_part), n):
            k = min(n, len(type_part) - lo)
            h = torch.add(cells[None], type_part[lo:lo + k, None, :], out=first_out[:k]).view(k * S, -1)
            linear = 0
            for layer in layers[1:]:
                if isinstance(layer, nn.LeakyReLU):
                    h = nn.functional.leaky_relu_(h, layer.negative_slope)
                else:
                    h = torch.addmm(layer.bias, h, layer.weight.T, out=buffers[linear][:k * S])
                    linear += 1
            consume(lo, h.view(k, S, -1))

    @torch.no_grad()
    def action_table(self, theta: torch.Tensor) -> torch.Tensor:
        """Greedy action at every joint state for each type, (N, S) int64: the first action of the largest
        value of the network evaluated in float64.

        The values are computed in the network's dtype first (float32: the compiled loop of
        :func:`rp_torchrl.game.native.greedy_tables` on the CPU, else torch's GEMMs in blocks); the states
        whose top two values there are within ``TIE_TOL * (1 + |top|)`` of each other (about 1% for a
        trained network) are evaluated again in float64. Float32 round-off (below 1e-6 for the trained
        network) cannot decide the others, so the table does not depend on the BLAS, the CPU, the blocks
        or the compiled loop. Repeated types are computed once (an evaluator's estimates often coincide).
        """
        theta = theta.reshape(-1, 2)
        unique, inverse = torch.unique(theta, dim=0, return_inverse=True)
        table, undecided = self._table_in_network_dtype(unique)
        n, s = undecided.nonzero(as_tuple=True)
        if len(n):
            table[n, s] = self._float64_values(unique, n, s).argmax(-1)
        return table[inverse.to(table.device)]

    def _table_in_network_dtype(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(table, undecided), both (N, S): the first action of the largest value in the network's dtype, and
        where the top two values are within ``TIE_TOL * (1 + |top|)`` of each other (or not finite)."""
        cells, type_part = self._first_layer(theta)
        children = list(self.q_network.children())
        linears, activations = children[0::2], children[1::2]
        slopes = {m.negative_slope for m in activations if isinstance(m, nn.LeakyReLU)}
        if (len(children) % 2 and all(isinstance(m, nn.Linear) for m in linears)
                and all(isinstance(m, nn.LeakyReLU) for m in activations) and len(slopes) == 1):
            compiled = native.greedy_tables(cells, type_part, [(m.weight, m.bias) for m in linears[1:]],
                                            slopes.pop(), TIE_TOL)
            if compiled is not None:
                return compiled
        N, S = len(type_part), self.spec.num_states
        table = torch.empty(N, S, dtype=torch.long, device=cells.device)
        undecided = torch.empty(N, S, dtype=torch.bool, device=cells.device)

        def consume(lo: int, values: torch.Tensor) -> None:
            top2 = values.topk(2, -1).values  # (k, S, 2)
            torch.argmax(values, -1, out=table[lo:lo + len(values)])
            clear = (top2[..., 0] - top2[..., 1]) > TIE_TOL * (1 + top2[..., 0].abs())  # False where NaN
            undecided[lo:lo + len(values)] = ~clear

        self._value_blocks(theta, consume)
        return table, undecided

    def _float64_values(self, theta: torch.Tensor, type_index: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The network's values in float64 at (type, state) pairs, (P, 5): the types ``theta`` (N, 2), and
        per pair ``type_index`` (P,) into them and ``state`` (P,)."""
        cells, type_part = self._first_layer(theta, torch.float64)
        h = cells[state] + type_part[type_index]  # (P, H)
        for layer in list(self.q_network.children())[1:]:
            if isinstance(layer, nn.LeakyReLU):
                h = nn.functional.leaky_relu(h, layer.negative_slope)
            else:
                h = torch.addmm(layer.bias.double(), h, layer.weight.double().T)
        return h

    def actions(self, state: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        C = self.spec.num_cells
        state = state.to(self.device)
        obs = self.augmented_observation(state // C, state % C, theta.to(self.device))
        with torch.no_grad():
            return self.q_network(obs).argmax(-1)

    @classmethod
    def from_checkpoint(cls, path: str | Path, spec: GameSpec | None = None, device: torch.device | str = "cpu",
                        **kwargs) -> "AdaptDQNPolicy":
        """The greedy policy of the network saved in a checkpoint of :class:`~rp_torchrl.training.AdaptDQNTrainer`."""
        ckpt = load_checkpoint_file(path, device)
        if spec is not None and "game" in ckpt:
            check_game(ckpt["game"], spec)
        spec = spec if spec is not None else GameSpec(**ckpt["game"]) if "game" in ckpt else GameSpec()
        arch = ckpt["architecture"]
        q_network = make_q_network(spec, hidden_sizes=arch["hidden_sizes"], negative_slope=arch["negative_slope"],
                                   device=device)
        check_architecture(ckpt["architecture"], architecture(spec, ckpt["architecture"]["hidden_sizes"],
                                                              ckpt["architecture"]["negative_slope"]))
        q_network.load_state_dict(ckpt["q_network"])
        return cls(q_network.eval(), spec, **kwargs)


# ---------------------------------------------------------------------- checkpoints
def load_checkpoint_file(path: str | Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Read a checkpoint dict and check that it is one of AdaptDQN's.

    Loaded with ``weights_only=True``: tensors, numbers, strings and containers only, so a file
    planted in a run folder cannot run code when it is loaded."""
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"algo.train.checkpoint: no such file {path}") from None
    except Exception as error:  # a truncated file, a pickle of arbitrary objects, not a torch file at all
        raise ValueError(f"{path} cannot be read as an AdaptDQN checkpoint ({type(error).__name__}: "
                         f"{str(error).splitlines()[0] if str(error) else ''})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not an AdaptDQN checkpoint (format {CHECKPOINT_FORMAT!r}); found {found!r}")
    return ckpt


def check_game(saved: dict[str, Any], spec: GameSpec) -> None:
    """Refuse a checkpoint trained on another game: a ValueError naming every ``env.*`` field that differs
    (a network trained with env.gamma=0.95 is not a policy of the gamma = 0.99 game)."""
    current = spec.to_dict()
    diffs = [f"env.{k}: checkpoint has {saved.get(k)!r}, this run has {current.get(k)!r}"
             for k in sorted(set(saved) | set(current)) if _plain(saved.get(k)) != _plain(current.get(k))]
    if diffs:
        raise ValueError("the checkpoint was trained on another game: " + "; ".join(diffs))


def _plain(value):
    return list(value) if isinstance(value, (list, tuple)) else value


def check_architecture(saved: dict[str, Any], expected: dict[str, Any]) -> None:
    """Raise a ValueError naming every field where a checkpoint's architecture differs from the network's."""
    diffs = [f"{k}: checkpoint has {saved.get(k)!r}, network has {expected.get(k)!r}"
             for k in sorted(set(saved) | set(expected)) if saved.get(k) != expected.get(k)]
    if diffs:
        raise ValueError("checkpoint of another architecture: " + "; ".join(diffs))
