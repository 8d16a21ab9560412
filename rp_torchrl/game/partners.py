"""Partner models: where agent x's policy table comes from (docs/partners.md; the default is docs/game.md's).

The protocol's inference modules assume one model of x: the soft-Bellman policy of temperature
``env.tau`` for a type on the grid (docs/game.md, "Agent x's behaviour"). A *partner model* says
what x really does. Each builds a :class:`Population`: a bank of M policy tables ``pi^x(a | c)``
(M, C, A) with the true type of each (M, 2), and which table each partner of the protocol plays in
each episode. Everything that moves or scores x reads that one object:

* the exact mode's sampler (:func:`rp_torchrl.inference.run.population_episodes`: the same
  :class:`~rp_torchrl.game.sampling.PartnerSampler` alias tables, over the bank);
* the env (:class:`~rp_torchrl.envs.GatheringEnv` with ``partner=``: x's move tables per row and
  episode, and y's rewards from the true type);
* the evaluator: y's MDPs ``gathering_mdp(thetas, spec, policies)`` and the best responses to them
  (:func:`partner_optimal_values`), against which the regret is measured.

Models (config group ``partner``, ``python train.py partner=<name> partner.<field>=...``):

* :class:`SoftBellmanPartner` (``soft_bellman``, the default): docs/game.md's x with any temperature
  ``tau`` (null: ``env.tau``, today's partner bit for bit);
* :class:`EpsilonOptimalPartner` (``epsilon_optimal``): x's optimal policy for its own MDP M^x(theta)
  (greedy in its Q*, docs/game.md's tie rule), with probability ``epsilon`` a uniform action;
* :class:`OffGridPartner` (``off_grid``): soft-Bellman x whose types are drawn uniformly from the
  square Theta (one draw per test type, a fixed ``seed``: the same draws for every algo);
* :class:`SwitchingPartner` (``switching``): soft-Bellman x whose type changes once, to another type
  of the grid, at a fixed episode or after a geometric time (non-stationary across episodes);
* :class:`ReplayPartner` (``replay``): x's cells and actions read from a file (:func:`load_replay`),
  scored against the best response to x's empirical policy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch

from .kernels import partner_reward, single_agent_kernel
from .mdp import DenseMDP, gathering_mdp
from .soft_bellman import soft_bellman_policy
from .solvers import best_response, policy_probs
from .spec import NUM_ACTIONS, GameSpec, check_theta
from .streams import stream_generators
from .tables import cached
from .theta_samplers import UniformTheta

#: the replay example shipped with the package (4 types of Theta_2 x 1 run x 3 episodes, soft-Bellman x)
REPLAY_EXAMPLE = Path(__file__).resolve().parents[1] / "data" / "replay_example.jsonl"
REPLAY_KEYS = ("type", "run", "episode", "cells", "actions")
MODES = ("exact", "rollout")  # the protocol's modes (rp_torchrl.evaluation.EvalConfig)


def _require(ok: bool, name: str, allowed: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"{name} must be {allowed}; got {value!r}")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_tau(tau: float | None) -> None:
    _require(tau is None or (_number(tau) and tau > 0), "partner.tau", "null or a finite number > 0", tau)


def _check_seed(seed: int) -> None:
    _require(isinstance(seed, int) and not isinstance(seed, bool), "partner.seed", "an integer", seed)


def _with_tau(spec: GameSpec, tau: float | None) -> GameSpec:
    return spec if tau is None else dataclasses.replace(spec, tau=float(tau))


# ---------------------------------------------------------------------- the population
@dataclass(frozen=True)
class Population:
    """x's policy table for every partner of a protocol: a bank of M tables and who plays which, when.

    Partners are the protocol's rows, ``runs`` per test type (row ``k * R + r``). Run r of type k
    plays ``first[k]`` from its first episode and, where ``switch`` is given, ``after[k, r]`` from
    episode ``switch[k, r]`` (0-based; ``switch >= E``: never).

    Attributes:
        thetas: (M, 2) the true type of each table (y's rewards in M(theta)).
        policies: (M, C, A) x's tables, rows summing to 1.
        first: (K,) bank index of each test type's (first) table.
        switch: (K, R) int64 or None (stationary partners).
        after: (K, R) int64 or None.
        cells, actions: (K, R, E, T) replayed episodes (``replay`` only), else None.
        is_model: x is exactly the model the inference assumes (soft-Bellman at ``env.tau``, the
            protocol's grid types): the protocol's model tables (cached G tables) apply.
        key: what identifies the population in cache keys (``()`` for the model).

    Examples:
        >>> from rp_torchrl.game import GameSpec, theta_grid
        >>> spec = GameSpec()
        >>> pop = EpsilonOptimalPartner(epsilon=0.1).population(theta_grid(1.0), spec, runs=2, episodes=5)
        >>> pop.policies.shape, pop.bank_index(0, 5, runs=2).shape
        (torch.Size([9, 25, 5]), torch.Size([18, 5]))
    """

    thetas: torch.Tensor
    policies: torch.Tensor
    first: torch.Tensor
    switch: torch.Tensor | None = None
    after: torch.Tensor | None = None
    cells: torch.Tensor | None = None
    actions: torch.Tensor | None = None
    is_model: bool = False
    key: tuple = ()

    @property
    def stationary(self) -> bool:
        return self.switch is None

    @property
    def types(self) -> torch.Tensor:
        """(K, 2) each test type's true (first) type."""
        return self.thetas[self.first]

    def select(self, type_keys: torch.Tensor) -> "Population":
        """The test types ``type_keys`` (K',) of the protocol's grid (a shard); the bank is kept."""
        keys = type_keys.to(self.first.device).long()

        def pick(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x[keys.to(x.device)]

        return dataclasses.replace(self, first=self.first[keys], switch=pick(self.switch), after=pick(self.after),
                                   cells=pick(self.cells), actions=pick(self.actions))

    def bank_index(self, start: int, count: int, runs: int) -> torch.Tensor:
        """Bank index of every partner (row ``k * runs + r``) in episodes ``start .. start + count - 1``
        (0-based), (K * runs, count)."""
        base = self.first.repeat_interleave(runs)[:, None].expand(-1, count)  # (N, count)
        if self.switch is None:
            return base
        if self.switch.shape[1] != runs:
            raise ValueError(f"this population has {self.switch.shape[1]} runs per type; got runs={runs}")
        episode = torch.arange(start, start + count, device=base.device)
        late = episode[None, :] >= self.switch.reshape(-1, 1).to(base.device)
        return torch.where(late, self.after.reshape(-1, 1).to(base.device), base)


def population_mdps(population: Population, spec: GameSpec):
    """y's MDPs of the bank, (M,): ``gathering_mdp(thetas, spec, policies)`` (x's true tables)."""
    return gathering_mdp(population.thetas, spec, population.policies)


def partner_optimal_values(population: Population, spec: GameSpec, *, cache_dir=None, chunk: int = 512
                           ) -> torch.Tensor:
    """``G(pi*)`` for every table of the bank, (M,) float64: the exact 500-step total of the best
    response to x's *true* table (policy iteration on ``gathering_mdp(theta, spec, policy)``, ties
    by docs/game.md's rule), cached by (spec, types, tables)."""
    thetas, policies = population.thetas.to(torch.float64).cpu(), population.policies.to(torch.float64).cpu()

    def compute() -> torch.Tensor:
        out = []
        for lo in range(0, len(thetas), chunk):
            mdps = gathering_mdp(thetas[lo:lo + chunk], spec, policies[lo:lo + chunk])
            best = best_response(mdps)
            out.append(mdps.episode_totals(policy_probs(best.policy, mdps.num_actions), spec.horizon))
        return torch.cat(out)

    return cached("partner_G_optimal", (spec.to_dict(), thetas, policies), compute, cache_dir=cache_dir,
                  expect=((len(thetas),), torch.float64))


def optimal_single_agent_policy(theta: torch.Tensor, spec: GameSpec) -> torch.Tensor:
    """x's optimal deterministic policy in its own MDP M^x(theta) (docs/game.md: ``R^x(c) = theta . phi(c)``,
    discount ``env.gamma``), (K, C) int64: greedy in Q* with the lowest-index tie rule (``TIE_TOL``)."""
    theta = check_theta(theta).to(torch.float64).reshape(-1, 2)
    K, C = len(theta), spec.num_cells
    P = single_agent_kernel(spec, device=theta.device)  # (A, C, C)
    kernel = P.permute(1, 0, 2)[None].expand(K, C, NUM_ACTIONS, C)  # (K, S = C, A, S')
    start = torch.zeros(K, C, dtype=torch.float64, device=theta.device)
    start[:, spec.start_x] = 1.0
    mdp = DenseMDP(kernel, partner_reward(theta, spec).reshape(K, C), start, spec.gamma)
    return best_response(mdp).policy


# ---------------------------------------------------------------------- the models
@dataclass(frozen=True)
class PartnerModel:
    """Base class: :meth:`policies` (x's table for given true types) and :meth:`population`.

    Subclasses are frozen dataclasses of their config fields (``conf/partner/<name>.yaml``),
    validated in ``__post_init__`` with errors that name the command-line key.

    Examples:
        >>> partner = PARTNERS["epsilon_optimal"](epsilon=0.3)
        >>> partner.check(GameSpec(), mode="exact", grid_size=25, runs=3, episodes=100)  # raises if it cannot take part
    """

    name: ClassVar[str] = "partner"
    #: False for partners whose table changes within a run (scored per segment)
    stationary: ClassVar[bool] = True

    def policies(self, thetas: torch.Tensor, spec: GameSpec) -> torch.Tensor:
        """x's table for each true type (M, 2): (M, C, A)."""
        raise NotImplementedError

    def population(self, grid: torch.Tensor, spec: GameSpec, *, runs: int, episodes: int) -> Population:
        """x's tables for the protocol's test types ``grid`` (K, 2), ``runs`` partners each, ``episodes`` each."""
        thetas = check_theta(grid).to(torch.float64)
        return Population(thetas=thetas, policies=self.policies(thetas, spec),
                          first=torch.arange(len(thetas), device=thetas.device), is_model=self.is_model(spec),
                          key=() if self.is_model(spec) else (repr(self),))

    def is_model(self, spec: GameSpec) -> bool:
        """Whether x is exactly what the inference assumes (docs/game.md's x on the grid)."""
        return False

    def check(self, spec: GameSpec, *, mode: str, grid_size: int, runs: int, episodes: int) -> None:
        """Refuse a protocol this partner cannot take part in (before any work)."""
        if mode not in MODES:
            raise ValueError(f"eval.mode must be one of {MODES}; got {mode!r}")


@dataclass(frozen=True)
class SoftBellmanPartner(PartnerModel):
    """docs/game.md's x, soft-Bellman with temperature ``tau`` (None: ``env.tau``, the model itself).

    Examples:
        >>> from rp_torchrl.game import GameSpec, theta_grid
        >>> SoftBellmanPartner(tau=0.3).policies(theta_grid(1.0), GameSpec()).shape
        torch.Size([9, 25, 5])
    """

    tau: float | None = None
    name: ClassVar[str] = "soft_bellman"

    def __post_init__(self) -> None:
        _check_tau(self.tau)

    def policies(self, thetas, spec):
        return soft_bellman_policy(thetas, _with_tau(spec, self.tau)).policy

    def is_model(self, spec):
        return self.tau is None or float(self.tau) == spec.tau


@dataclass(frozen=True)
class EpsilonOptimalPartner(PartnerModel):
    """x plays its optimal single-agent action (:func:`optimal_single_agent_policy`) and, with
    probability ``epsilon``, a uniformly random one: ``pi = (1 - eps) onehot(pi*) + eps / A``.

    Examples:
        >>> from rp_torchrl.game import GameSpec, theta_grid
        >>> round(float(EpsilonOptimalPartner(epsilon=0.3).policies(theta_grid(1.0), GameSpec()).amin()), 4)  # 0.3 / 5
        0.06
    """

    epsilon: float = 0.1
    name: ClassVar[str] = "epsilon_optimal"

    def __post_init__(self) -> None:
        _require(_number(self.epsilon) and 0.0 <= self.epsilon <= 1.0, "partner.epsilon", "a number in [0, 1]",
                 self.epsilon)

    def policies(self, thetas, spec):
        greedy = policy_probs(optimal_single_agent_policy(thetas, spec), NUM_ACTIONS)  # (M, C, A) one-hot
        return (1.0 - self.epsilon) * greedy + self.epsilon / NUM_ACTIONS


def uniform_types(keys: torch.Tensor, seed: int) -> torch.Tensor:
    """One type per key (K,), uniform on Theta, from the key's own stream (the same draw in any shard), (K, 2)."""
    sampler = UniformTheta()
    draws = [sampler(1, generator) for generator in stream_generators(seed, keys.tolist())]
    return torch.cat(draws) if draws else torch.empty(0, 2, dtype=torch.float64)


@dataclass(frozen=True)
class OffGridPartner(PartnerModel):
    """Soft-Bellman x (temperature ``tau``, None: ``env.tau``) whose test type k is drawn uniformly
    from the square Theta instead of being grid point k: one draw per test type from the stream of
    (``seed``, k), so every algo, run seed and shard meets the same partners.

    Examples:
        >>> from rp_torchrl.game import GameSpec, theta_grid
        >>> population = OffGridPartner(seed=0).population(theta_grid(1.0), GameSpec(), runs=1, episodes=1)
        >>> population.types[:2].round(decimals=2)
        tensor([[ 0.2000, -0.1600],
                [-0.0700,  0.5000]], dtype=torch.float64)
    """

    seed: int = 0
    tau: float | None = None
    name: ClassVar[str] = "off_grid"

    def __post_init__(self) -> None:
        _check_seed(self.seed)
        _check_tau(self.tau)

    def policies(self, thetas, spec):
        return soft_bellman_policy(thetas, _with_tau(spec, self.tau)).policy

    def population(self, grid, spec, *, runs, episodes):
        thetas = uniform_types(torch.arange(len(grid)), self.seed).to(grid.device)
        return Population(thetas=thetas, policies=self.policies(thetas, spec),
                          first=torch.arange(len(thetas), device=grid.device), key=(repr(self),))


@dataclass(frozen=True)
class SwitchingPartner(PartnerModel):
    """Soft-Bellman x (temperature ``tau``) whose type changes once within a run, to another point of
    the protocol's grid drawn uniformly: at episode ``switch_episode`` (1-based: the first episode of
    the new type), or, with ``hazard`` h, after a geometric time (the switch comes before episode
    e + 1 with probability h at each episode e, so at episode ``1 + Geometric(h)``, possibly never
    within the run). Draws per partner from the stream of (``seed``, partner key), partner key
    ``k * R + r``.

    Examples:
        >>> from rp_torchrl.game import GameSpec, theta_grid
        >>> pop = SwitchingPartner(switch_episode=3).population(theta_grid(1.0), GameSpec(), runs=2, episodes=5)
        >>> pop.bank_index(0, 5, runs=2)[0]  # type 0, run 0: grid point 0, then another from episode 3 (0-based)
        tensor([0, 0, 7, 7, 7])
    """

    switch_episode: int | None = None
    hazard: float | None = None
    seed: int = 0
    tau: float | None = None
    name: ClassVar[str] = "switching"
    stationary: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if (self.switch_episode is None) == (self.hazard is None):
            raise ValueError("partner.switch_episode and partner.hazard: give exactly one (a fixed episode, or a "
                             f"geometric hazard); got switch_episode={self.switch_episode!r}, hazard={self.hazard!r}")
        if self.switch_episode is not None:
            _require(isinstance(self.switch_episode, int) and not isinstance(self.switch_episode, bool)
                     and self.switch_episode >= 2, "partner.switch_episode",
                     "an integer >= 2 (the first episode of the new type)", self.switch_episode)
        else:
            _require(_number(self.hazard) and 0.0 < self.hazard < 1.0, "partner.hazard", "a number in (0, 1)",
                     self.hazard)
        _check_seed(self.seed)
        _check_tau(self.tau)

    def policies(self, thetas, spec):
        return soft_bellman_policy(thetas, _with_tau(spec, self.tau)).policy

    def population(self, grid, spec, *, runs, episodes):
        thetas = check_theta(grid).to(torch.float64)
        K = len(thetas)
        if K < 2:
            raise ValueError("partner=switching needs a grid of at least 2 test types (eval.type_step < 2)")
        after = torch.empty(K * runs, dtype=torch.long)
        switch = torch.empty(K * runs, dtype=torch.long)
        for key, generator in enumerate(stream_generators(self.seed, range(K * runs))):
            k = key // runs
            other = int(torch.randint(K - 1, (1,), generator=generator))
            after[key] = other + (other >= k)  # uniform over the other K - 1 points
            if self.switch_episode is not None:
                switch[key] = self.switch_episode - 1
            else:
                u = float(torch.rand(1, generator=generator, dtype=torch.float64))
                # 1 + Geometric(h) on {1, 2, ...}, as a 0-based episode index: ceil(log(1 - u) / log(1 - h))
                wait = math.ceil(math.log1p(-u) / math.log1p(-self.hazard)) if u > 0 else 1
                switch[key] = min(max(wait, 1), 2**62)
        device = thetas.device
        return Population(thetas=thetas, policies=self.policies(thetas, spec), first=torch.arange(K, device=device),
                          switch=switch.view(K, runs).to(device), after=after.view(K, runs).to(device),
                          key=(repr(self),))

    def check(self, spec, *, mode, grid_size, runs, episodes):
        if grid_size < 2:
            raise ValueError("partner=switching needs a grid of at least 2 test types (eval.type_step < 2)")
        super().check(spec, mode=mode, grid_size=grid_size, runs=runs, episodes=episodes)


# ---------------------------------------------------------------------- replay
@dataclass(frozen=True)
class Replay:
    """A replay file, checked: episodes (K, R, E, T) of x, the true type of each test type and the
    file line of each record (to name it in errors).

    Examples:
        >>> replay = load_replay(REPLAY_EXAMPLE, num_cells=25)
        >>> replay.cells.shape, replay.lines[0, 0].tolist()  # the file's line of each episode
        (torch.Size([4, 1, 3, 500]), [1, 2, 3])
    """

    cells: torch.Tensor  # (K, R, E, T) uint8 or int16
    actions: torch.Tensor  # (K, R, E, T) uint8
    thetas: torch.Tensor  # (K, 2) float64, NaN where the records give none (the grid point is used)
    lines: torch.Tensor  # (K, R, E) int64, 1-based line of each record
    digest: str  # sha256 of the file


def _record_error(path: Path, line: int, record: dict | None, problem: str) -> ValueError:
    where = f"record at line {line}"
    if record is not None and all(isinstance(record.get(k), int) for k in ("type", "run", "episode")):
        where += f" (type {record['type']}, run {record['run']}, episode {record['episode']})"
    return ValueError(f"partner.path {path}: {where}: {problem}")


def _int_list(path: Path, line: int, record: dict, name: str) -> list[int]:
    values = record[name]
    if not isinstance(values, list) or not values or not all(isinstance(v, int) and not isinstance(v, bool)
                                                            for v in values):
        raise _record_error(path, line, record, f"{name} must be a non-empty list of integers")
    return values


def _parse_record(path: Path, number: int, text: str, num_cells: int | None) -> tuple[tuple, list, list, list | None]:
    """One line of a replay file, checked: ``((type, run, episode), cells, actions, theta or None)``."""
    try:
        record = json.loads(text)
    except json.JSONDecodeError as err:
        raise _record_error(path, number, None, f"not JSON ({err.msg})") from None
    if not isinstance(record, dict) or any(k not in record for k in REPLAY_KEYS):
        raise _record_error(path, number, record if isinstance(record, dict) else None,
                            f"a record must be an object with the keys {REPLAY_KEYS} (and optionally theta)")
    for k in ("type", "run", "episode"):
        if not isinstance(record[k], int) or isinstance(record[k], bool) or record[k] < 0:
            raise _record_error(path, number, None, f"{k} must be an integer >= 0; got {record[k]!r}")
    cells, actions = _int_list(path, number, record, "cells"), _int_list(path, number, record, "actions")
    if len(cells) != len(actions):
        raise _record_error(path, number, record, f"ragged episode: {len(cells)} cells but {len(actions)} actions")
    bad = [a for a in actions if not 0 <= a < NUM_ACTIONS]
    if bad:
        raise _record_error(path, number, record,
                            f"actions must be in 0..{NUM_ACTIONS - 1}; got {bad[0]} at step {actions.index(bad[0])}")
    top = num_cells if num_cells is not None else 2**15
    bad = [c for c in cells if not 0 <= c < top]
    if bad:
        raise _record_error(path, number, record, f"cells must be in 0..{top - 1} (cells of the grid); "
                                                  f"got {bad[0]} at step {cells.index(bad[0])}")
    theta = record.get("theta")
    if theta is not None and not (isinstance(theta, list) and len(theta) == 2
                                  and all(_number(v) and -1 <= v <= 1 for v in theta)):
        raise _record_error(path, number, record, f"theta must be two numbers in [-1, 1]; got {theta!r}")
    return (record["type"], record["run"], record["episode"]), cells, actions, theta


def _record_types(path: Path, records: dict, lines: dict, K: int) -> torch.Tensor:
    """Each type's ``theta`` from its records, (K, 2), NaN where none gives one; all of a type's must agree."""
    thetas = torch.full((K, 2), math.nan, dtype=torch.float64)
    for (k, r, e), (_, _, theta) in sorted(records.items()):
        if theta is None:
            continue
        if not torch.isnan(thetas[k]).all() and thetas[k].tolist() != [float(v) for v in theta]:
            raise _record_error(path, lines[(k, r, e)], {"type": k, "run": r, "episode": e},
                                f"theta {theta} differs from the type's earlier records ({thetas[k].tolist()})")
        thetas[k] = torch.tensor(theta, dtype=torch.float64)
    return thetas


def load_replay(path: str | Path, num_cells: int | None = None) -> Replay:
    """Read and check a replay file (JSON lines, one record per episode; docs/partners.md).

    A record: ``{"type": k, "run": r, "episode": e, "cells": [x_0, ..., x_{T-1}], "actions": [a_0, ...],
    "theta": [t1, t2]}``: x's cell at step t (t = 0 the start) and the action it took there, for episode
    e (0-based) of run r of test type k (its index in the protocol's grid, docs/game.md "Grids of types");
    ``theta`` (optional, the same in every record of a type) is the partner's true type, which sets y's
    rewards (default: grid point k). The file must hold every (type, run, episode) of a K x R x E block
    exactly once, every episode of the same length T. Cells must be in 0..``num_cells``-1 (where given)
    and actions in 0..4; the first record that breaks a rule is named in the error.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"partner.path must be an existing replay file (JSON lines); got {str(path)!r}")
    raw = path.read_bytes()
    records, lines, length = {}, {}, None
    for number, text in enumerate(raw.decode("utf-8").splitlines(), start=1):
        if not text.strip():
            continue
        key, cells, actions, theta = _parse_record(path, number, text, num_cells)
        record = dict(zip(("type", "run", "episode"), key))
        if length is not None and len(cells) != length:
            raise _record_error(path, number, record, f"ragged episodes: {len(cells)} steps, but the first record "
                                                      f"has {length}")
        if key in records:
            raise _record_error(path, number, record,
                                f"the same (type, run, episode) as the record at line {lines[key]}")
        length = len(cells)
        records[key], lines[key] = (cells, actions, theta), number
    if not records:
        raise ValueError(f"partner.path {path}: no records")
    K, R, E = (max(key[i] for key in records) + 1 for i in range(3))
    if len(records) != K * R * E:
        missing = next((k, r, e) for k in range(K) for r in range(R) for e in range(E) if (k, r, e) not in records)
        raise ValueError(f"partner.path {path}: ragged episodes: the records span {K} types x {R} runs x {E} episodes "
                         f"but hold {len(records)}; missing e.g. type {missing[0]}, run {missing[1]}, "
                         f"episode {missing[2]}")
    order = sorted(records)
    top = max(max(records[key][0]) for key in order)
    cells = torch.tensor([records[key][0] for key in order], dtype=torch.uint8 if top < 256 else torch.int16)
    actions = torch.tensor([records[key][1] for key in order], dtype=torch.uint8)
    return Replay(cells=cells.view(K, R, E, length), actions=actions.view(K, R, E, length),
                  thetas=_record_types(path, records, lines, K),
                  lines=torch.tensor([lines[key] for key in order]).view(K, R, E),
                  digest=hashlib.sha256(raw).hexdigest())


def save_replay(path: str | Path, cells: torch.Tensor, actions: torch.Tensor,
                thetas: torch.Tensor | None = None) -> Path:
    """Write episodes (K, R, E, T) of x as a replay file (:func:`load_replay`'s format), one record per
    episode; ``thetas`` (K, 2): each type's true type, written into its records."""
    path = Path(path)
    K, R, E, _ = cells.shape
    out = []
    for k in range(K):
        for r in range(R):
            for e in range(E):
                record = {"type": k, "run": r, "episode": e}
                if thetas is not None:
                    record["theta"] = [round(float(v), 12) for v in thetas[k]]
                record["cells"] = cells[k, r, e].tolist()
                record["actions"] = actions[k, r, e].tolist()
                out.append(json.dumps(record, separators=(",", ":")))
    path.write_text("\n".join(out) + "\n")
    return path


def empirical_policy(cells: torch.Tensor, actions: torch.Tensor, num_cells: int) -> torch.Tensor:
    """x's empirical policy per type from its episodes (K, ..., T): the frequency of each action per cell,
    pooled over runs and episodes; a cell never visited gets the uniform row. (K, C, A) float64."""
    K = cells.shape[0]
    flat = (cells.reshape(K, -1).long() * NUM_ACTIONS + actions.reshape(K, -1).long())  # (K, steps)
    counts = torch.zeros(K, num_cells * NUM_ACTIONS, dtype=torch.float64)
    counts.scatter_add_(1, flat, torch.ones_like(flat, dtype=torch.float64))
    counts = counts.view(K, num_cells, NUM_ACTIONS)
    total = counts.sum(-1, keepdim=True)
    return torch.where(total > 0, counts / total.clamp_min(1.0), torch.full_like(counts, 1.0 / NUM_ACTIONS))


@dataclass(frozen=True)
class ReplayPartner(PartnerModel):
    """x replayed from a file (:func:`load_replay`; None: the packaged example, :data:`REPLAY_EXAMPLE`).

    The file's test types are the protocol's grid (type k = grid point k, or the record's ``theta``),
    its runs the protocol's runs, and its first ``eval.episodes`` episodes are replayed. The truth the
    regret is measured against is x's empirical policy (:func:`empirical_policy`, all episodes of the
    file), the stationary table that best describes the recording. Exact mode only.

    Examples:
        >>> partner = ReplayPartner()  # the example: partner=replay eval.type_step=2 eval.runs=1 eval.episodes=3
        >>> partner.replay.cells.shape
        torch.Size([4, 1, 3, 500])
    """

    path: str | None = None
    replay: Replay = field(init=False, repr=False, compare=False)
    name: ClassVar[str] = "replay"

    def __post_init__(self) -> None:
        _require(self.path is None or isinstance(self.path, (str, Path)), "partner.path",
                 "null (the packaged example) or the path of a replay file", self.path)
        object.__setattr__(self, "replay", load_replay(REPLAY_EXAMPLE if self.path is None else self.path))

    def __repr__(self) -> str:
        return f"ReplayPartner(path={self.path!r}, sha256={self.replay.digest[:16]})"

    def check(self, spec, *, mode, grid_size, runs, episodes):
        replay = self.replay
        K, R, E, T = replay.cells.shape
        if mode != "exact":
            raise ValueError(f"partner=replay needs eval.mode=exact (a recorded x cannot react to the env's draws); "
                             f"got eval.mode={mode!r}")
        if int(replay.cells.max()) >= spec.num_cells:
            k, r, e, t = (replay.cells.long() >= spec.num_cells).nonzero()[0].tolist()
            raise ValueError(f"partner.path {self.path or REPLAY_EXAMPLE}: record at line {int(replay.lines[k, r, e])} "
                             f"(type {k}, run {r}, episode {e}): cells must be in 0..{spec.num_cells - 1} "
                             f"(cells of the grid); got {int(replay.cells[k, r, e, t])} at step {t}")
        if T != spec.horizon:
            raise ValueError(f"partner.path: the replayed episodes have {T} steps but env.horizon is {spec.horizon}")
        if K != grid_size:
            raise ValueError(f"partner.path holds {K} test types but the protocol's grid has {grid_size} "
                             "(eval.type_step): the file's type k is grid point k")
        if R != runs:
            raise ValueError(f"partner.path holds {R} runs per type; eval.runs must match it; got {runs}")
        if E < episodes:
            raise ValueError(f"partner.path holds {E} episodes per run; eval.episodes must be at most that; "
                             f"got {episodes}")

    def population(self, grid, spec, *, runs, episodes):
        self.check(spec, mode="exact", grid_size=len(grid), runs=runs, episodes=episodes)
        replay = self.replay
        device = grid.device
        thetas = torch.where(torch.isnan(replay.thetas), check_theta(grid).to(torch.float64).cpu(), replay.thetas)
        policies = empirical_policy(replay.cells, replay.actions, spec.num_cells)
        return Population(thetas=thetas.to(device), policies=policies.to(device),
                          first=torch.arange(len(thetas), device=device),
                          cells=replay.cells[:, :, :episodes].to(device),
                          actions=replay.actions[:, :, :episodes].to(device),
                          key=(repr(self),))


PARTNERS = {m.name: m for m in (SoftBellmanPartner, EpsilonOptimalPartner, OffGridPartner, SwitchingPartner,
                                ReplayPartner)}
