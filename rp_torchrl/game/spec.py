"""The gathering game's fixed parameters (docs/game.md), validated once, up front.

Every value of docs/game.md is a field of :class:`GameSpec`; each one can be changed by config
and changing it changes nothing else. Validation raises a ``ValueError`` that names the
field and its allowed values before any work starts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch

# Action order of both agents (docs/game.md): the index is the action id.
ACTIONS: tuple[str, ...] = ("up", "left", "down", "right", "stay")
NUM_ACTIONS = len(ACTIONS)
# (d_row, d_col) of each action; "stay" does not move.
ACTION_DELTAS: tuple[tuple[int, int], ...] = ((-1, 0), (0, -1), (1, 0), (0, 1), (0, 0))

THETA_LOW, THETA_HIGH = -1.0, 1.0


MAX_SIZE = 10  # the joint MDP has size^4 states; its tables grow with them
MAX_HORIZON = 100_000


def _require(ok: bool, name: str, allowed: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"{name} must be {allowed}; got {value!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    """A real number (not a bool, not a string): the range checks below can compare it."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class GameSpec:
    """All numbers that define the game, agent x's behaviour and the evaluation horizon.

    Attributes mirror docs/game.md: a ``size`` x ``size`` grid with cells ``c = row * size + col``;
    fruit ``k`` at ``fruit_cells[k]`` worth ``theta[k]``; agent x starts at ``start_x``, agent
    y at ``start_y``; a move succeeds with ``move_success`` and otherwise the agent lands on
    one of its four neighbours uniformly (off-grid moves stay put); y pays ``collision_cost``
    for sharing x's cell and ``proximity_cost`` for standing next to it; discount ``gamma``;
    x's soft-Bellman temperature ``tau``; ``horizon`` steps per episode.

    Examples:
        >>> spec = GameSpec(horizon=20, gamma=0.9)
        >>> spec.num_cells, spec.num_states, spec.start_state
        (25, 625, 24)
        >>> spec.to_dict()["fruit_cells"]
        (4, 20)
        >>> GameSpec(size=1)
        Traceback (most recent call last):
            ...
        ValueError: env.size must be an integer in 2..10; got 1
    """

    size: int = 5
    fruit_cells: tuple[int, int] = (4, 20)
    start_x: int = 0
    start_y: int = 24
    move_success: float = 0.8
    collision_cost: float = 5.0
    proximity_cost: float = 2.0
    partner_reward: bool = False
    gamma: float = 0.99
    tau: float = 1.0
    horizon: int = 500

    def __post_init__(self) -> None:
        _require(_is_int(self.size) and 2 <= self.size <= MAX_SIZE, "env.size", f"an integer in 2..{MAX_SIZE}",
                 self.size)
        n_cells = self.size * self.size
        cells = f"a cell index in 0..{n_cells - 1}"
        fruits = self.fruit_cells  # Hydra hands a ListConfig
        fruits = list(fruits) if hasattr(fruits, "__iter__") and not isinstance(fruits, str) else fruits
        _require(isinstance(fruits, list) and len(fruits) == 2 and all(_is_int(c) for c in fruits),
                 "env.fruit_cells", f"two cell indices in 0..{n_cells - 1}", fruits)
        # Hydra hands lists; keep the dataclass hashable.
        object.__setattr__(self, "fruit_cells", tuple(int(c) for c in fruits))
        for k, c in enumerate(self.fruit_cells):
            _require(0 <= c < n_cells, f"env.fruit_cells[{k}]", cells, c)
        _require(self.fruit_cells[0] != self.fruit_cells[1], "env.fruit_cells", "two distinct cells", self.fruit_cells)
        _require(isinstance(self.start_x, int) and 0 <= self.start_x < n_cells, "env.start_x", cells, self.start_x)
        _require(isinstance(self.start_y, int) and 0 <= self.start_y < n_cells, "env.start_y", cells, self.start_y)
        _require(_is_number(self.move_success) and 0.0 <= self.move_success <= 1.0, "env.move_success", "in [0, 1]",
                 self.move_success)
        for name in ("collision_cost", "proximity_cost"):
            value = getattr(self, name)
            _require(_is_number(value) and math.isfinite(value), f"env.{name}", "a finite number", value)
        _require(isinstance(self.partner_reward, bool), "env.partner_reward", "true or false", self.partner_reward)
        _require(_is_number(self.gamma) and 0.0 <= self.gamma < 1.0, "env.gamma", "in [0, 1)", self.gamma)
        _require(_is_number(self.tau) and self.tau > 0.0 and math.isfinite(self.tau), "env.tau", "a finite number > 0",
                 self.tau)
        _require(_is_int(self.horizon) and 1 <= self.horizon <= MAX_HORIZON, "env.horizon",
                 f"an integer in 1..{MAX_HORIZON}", self.horizon)

    @property
    def num_cells(self) -> int:
        return self.size * self.size

    @property
    def num_states(self) -> int:
        """Joint states s = x * num_cells + y of agent y's MDP."""
        return self.num_cells**2

    @property
    def start_state(self) -> int:
        return self.start_x * self.num_cells + self.start_y

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def theta_tensor(value: Any, name: str) -> torch.Tensor:
    """``value`` (a list, a config list, a tensor) as a float64 tensor; anything else is refused naming ``name``."""
    try:
        return torch.as_tensor(value if isinstance(value, torch.Tensor) else _plain(value), dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name} must be numbers in [-1, 1], a pair per type (e.g. [0.5, -1.0]); "
                         f"got {value!r}") from None


def _plain(value: Any) -> Any:
    """Nested sequences (Hydra's ListConfig included) as plain lists; strings stay strings (and are refused)."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        return value
    return [_plain(v) for v in value]


def check_theta(theta: torch.Tensor, name: str = "theta") -> torch.Tensor:
    """Validate a batch of types: shape (..., 2), finite, inside Theta = [-1, 1]^2."""
    if not isinstance(theta, torch.Tensor):
        theta = torch.as_tensor(theta, dtype=torch.float64)
    if theta.ndim == 0 or theta.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (..., 2) (one value per fruit type); got shape {tuple(theta.shape)}")
    if not torch.is_floating_point(theta):
        theta = theta.to(torch.float64)
    if not torch.isfinite(theta).all():
        raise ValueError(f"{name} must be finite and in [-1, 1]^2; got non-finite values")
    eps = 1e-12  # grid arithmetic (e.g. -1 + 20 * 0.1) may overshoot by an ulp
    if (theta < THETA_LOW - eps).any() or (theta > THETA_HIGH + eps).any():
        bad = theta[((theta < THETA_LOW - eps) | (theta > THETA_HIGH + eps)).any(-1)]
        raise ValueError(f"{name} must lie in Theta = [-1, 1]^2; got {bad[:3].tolist()}")
    return theta.clamp(THETA_LOW, THETA_HIGH)


def grid_points_per_side(step: float, name: str = "eps") -> int:
    """Number of values per side of the uniform grid of Theta with spacing ``step``.

    The grid must contain both ends -1 and 1, so ``2 / step`` has to be an integer.
    """
    allowed = "a number in (0, 2] that divides 2, so that the grid reaches both -1 and 1 (e.g. 1, 0.5, 0.25, 0.1)"
    _require(_is_number(step) and math.isfinite(step) and 0.0 < step <= 2.0, name, allowed, step)
    n = 2.0 / step
    _require(abs(n - round(n)) <= 1e-9, name, allowed, step)
    return int(round(n)) + 1


def theta_grid(step: float, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
               name: str = "eps") -> torch.Tensor:
    """Theta_step: the uniform grid of [-1, 1]^2, row-major with theta_1 outer, theta_2 inner.

    Returns a (K, 2) tensor, K = (2 / step + 1)^2; index k = i * n + j for theta = (v_i, v_j).
    """
    n = grid_points_per_side(step, name)
    values = torch.linspace(THETA_LOW, THETA_HIGH, n, dtype=torch.float64)
    t1, t2 = torch.meshgrid(values, values, indexing="ij")
    return torch.stack([t1.reshape(-1), t2.reshape(-1)], dim=-1).to(dtype=dtype, device=device)
