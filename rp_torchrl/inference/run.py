"""The one inference pass: x's episodes fed to one or several inference modules, estimates before every episode.

docs/game.md's test phase seen from the inference side. Agent x ignores y, so its episodes can be
drawn before anything acts on the estimates: every row is a fresh partner (each module back to
its prior), and for episode e = 1..E every module emits theta_e (and its posterior, where asked),
then takes in x's whole episode e (``start_episode``, the episode's steps, ``end_episode``).

* One draw serves every module: several modules (MCE-IRL and Bayes, say) see the same episodes.
* Episodes come in draws of ``per_draw`` per row (one sampler call for all rows), and each draw
  is handed to the modules in blocks (:meth:`~rp_torchrl.inference.TypeInference.run_episodes`),
  so that a module can batch its work over the block (Bayes: one GEMM; MCE-IRL: one pass for
  mu_hat); the estimates are those of the episode-by-episode life cycle.

:func:`inference_pass` is the loop that the exact evaluator (:mod:`rp_torchrl.evaluation.protocol`),
:func:`~rp_torchrl.inference.evaluation.simulate_inference` and
:meth:`~rp_torchrl.inference.TypeInference.infer` share; :func:`sampled_episodes` and
:func:`given_episodes` are its two sources of episodes; :func:`population_episodes` picks the source
a partner model's population calls for (docs/partners.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping

import torch
from tensordict import TensorDict

from ..game.partners import Population
from ..game.sampling import PartnerSampler
from ..game.spec import GameSpec
from ..game.streams import fill_from_streams, stream_generators
if TYPE_CHECKING:  # the pass only calls the modules' methods: no import of base at run time
    from .base import TypeInference

# draw(e, n): x's episodes e..e+n-1 (0-based) of every row, (x_cells, x_actions), each (N, n, T)
Draw = Callable[[int, int], tuple[torch.Tensor, torch.Tensor]]


class _GeneratorDraw:
    """A draw whose randomness is a list of generators: its state between draws can be saved and
    restored (:class:`PassState`), so that a resumed pass draws what the uninterrupted one drew."""

    def __init__(self, draw: Draw, generators: list[torch.Generator]):
        self._draw, self.generators = draw, generators

    def __call__(self, e: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self._draw(e, n)

    def get_state(self) -> list[torch.Tensor]:
        return [g.get_state() for g in self.generators]

    def set_state(self, states: list[torch.Tensor]) -> None:
        for g, state in zip(self.generators, states, strict=True):
            g.set_state(state)
# A block of episodes handed to the modules holds at most this many (row, step) or (row, grid point)
# elements: enough that per-block overhead vanishes, few enough that its int64 indices and its
# posteriors stay near 64 MB.
BLOCK_ELEMENTS = 2**23


def sampled_episodes(sampler: PartnerSampler, type_idx: torch.Tensor, generator: torch.Generator | None = None) -> Draw:
    """Episodes drawn from x's sampler, one ``sampler.sample`` call per draw for all rows.

    Row n is a partner of type ``type_idx[n]`` (an index into the sampler's policies); in a draw of
    n episodes, sampled row ``n * n_draw + j`` is episode j of partner n. Stored as uint8 (the
    protocol holds ~10^5 episodes of 500 steps at once).
    """
    N = type_idx.shape[0]
    dtype = torch.uint8 if sampler.spec.num_cells <= 256 else torch.long

    def draw(e: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        cells, actions = sampler.sample(type_idx.repeat_interleave(n, 0), generator, dtype=dtype)
        return cells.view(N, n, -1), actions.view(N, n, -1)

    return draw if generator is None else _GeneratorDraw(draw, [generator])


def streamed_episodes(sampler: PartnerSampler, type_idx: torch.Tensor, *, type_keys: torch.Tensor, runs: int,
                      seed: int, schedule: Callable[[int, int], torch.Tensor] | None = None) -> Draw:
    """Episodes of x whose randomness belongs to each test type, not to the batch.

    The rows are ``runs`` partners per type, type-major (row ``k * runs + r`` has type
    ``type_idx[k * runs + r] = k``, an index into the sampler's policies). Type k draws from its own
    generator, seeded by :func:`~rp_torchrl.game.streams.stream_seed` (``seed``, ``type_keys[k]``): for every
    episode, in order, one (T, runs) block of uniforms. A row's episodes thus depend on its type's key, its run
    and the episode only, not on which other types share the batch nor on how many episodes a
    draw fetches: the shards of a protocol (``eval.shard``) give the rows of the whole run exactly.

    ``schedule(e, n)``, where given, names the sampler's policy of every row in episodes e..e+n-1,
    (K * runs, n), instead of ``type_idx`` (a partner whose table changes between episodes:
    :meth:`~rp_torchrl.game.partners.Population.bank_index`); the uniforms are the same.
    """
    K, R, T = len(type_keys), int(runs), sampler.spec.horizon
    if type_idx.shape[0] != K * R:
        raise ValueError(f"streamed_episodes needs {R} rows per type for {K} types; got {type_idx.shape[0]} rows")
    device = type_idx.device
    generators = stream_generators(seed, type_keys.tolist())  # CPU streams; the uniforms are copied to device
    dtype = torch.uint8 if sampler.spec.num_cells <= 256 else torch.long

    def draw(e: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        # Sampled row (k * n + j) * R + r is episode e + j of run r of type k: type k's stream writes its
        # episodes' (T, R) blocks in order, in place, and the sampler reads them as groups of R rows.
        uniforms = fill_from_streams(generators, torch.empty(K, n, T, R, dtype=torch.float64)).to(device)
        if schedule is None:
            rows = torch.arange(K, device=device).repeat_interleave(n * R)  # the type of each sampled row
            types = type_idx[rows * R]
        else:  # sampled row (k * n + j) * R + r plays the table of partner k * R + r in episode e + j
            types = schedule(e, n).to(device).view(K, R, n).transpose(1, 2).reshape(-1)
        cells, actions = sampler.sample(types, dtype=dtype, uniforms=uniforms.view(K * n, T, R))
        # back to the pass's layout, partner-major: row k * R + r, episode j (a copy of one byte a step)
        return tuple(x.view(K, n, R, -1).transpose(1, 2).reshape(K * R, n, -1) for x in (cells, actions))

    return _GeneratorDraw(draw, generators)


def given_episodes(x_cells: torch.Tensor, x_actions: torch.Tensor) -> Draw:
    """Episodes already at hand, (N, E, T) each."""
    return lambda e, n: (x_cells[:, e:e + n], x_actions[:, e:e + n])


def population_episodes(population: Population, spec: GameSpec, *, type_keys: torch.Tensor, runs: int,
                        seed: int) -> Draw:
    """x's episodes for the protocol's partners, rows ``k * runs + r``, as its partner model says
    (:class:`~rp_torchrl.game.partners.Population`, already sliced to the test types ``type_keys``):

    * replayed episodes (``partner=replay``) as they are;
    * stationary tables: :func:`streamed_episodes` from a sampler of each type's table (for the default
      partner exactly the protocol's former draw);
    * tables that change between episodes: :func:`streamed_episodes` over the whole bank with the
      population's schedule (the same uniforms: only the table each draw reads changes).
    """
    K = len(population.first)
    if population.cells is not None:
        N = K * runs
        return given_episodes(population.cells.reshape(N, *population.cells.shape[2:]),
                              population.actions.reshape(N, *population.actions.shape[2:]))
    device = population.first.device
    if population.stationary:
        type_idx = torch.arange(K, device=device).repeat_interleave(runs)
        return streamed_episodes(PartnerSampler(population.policies[population.first], spec), type_idx,
                                 type_keys=type_keys, runs=runs, seed=seed)
    first = population.first.repeat_interleave(runs)
    return streamed_episodes(PartnerSampler(population.policies, spec), first, type_keys=type_keys, runs=runs,
                             seed=seed, schedule=lambda e, n: population.bank_index(e, n, runs))


@dataclass
class PassState:
    """The pass between two draws, whole: what resumes it to the uninterrupted pass's estimates.

    ``episode``: the episodes done (a multiple of ``per_draw``); ``states``: each module's state;
    ``current``: what each module emits now, (theta (N, 2), posterior (N, K) or None); ``draw``: the
    draw's generator states (None: a draw without randomness of its own); ``stored``: the estimates so
    far, (N, episode + 1, 2) per module, where the pass stores them.

    Examples:
        Two partners whose 4 episodes of 3 steps (x heading right along the top row) are given, two
        episodes a draw: the pass hands its state to ``on_boundary`` after episode 2.

        >>> from rp_torchrl.inference import BayesInference
        >>> x_cells = torch.tensor([0, 1, 2]).expand(2, 4, 3)  # (N, E, T)
        >>> x_actions = torch.full((2, 4, 3), 3)  # "right"
        >>> saved = []
        >>> estimates = inference_pass({"bayes": BayesInference(grid_step=1.0)}, rows=2, episodes=4,
        ...                            draw=given_episodes(x_cells, x_actions), per_draw=2,
        ...                            on_boundary=saved.append)
        >>> [state.episode for state in saved]
        [2]
        >>> state = saved[0]
        >>> state.current["bayes"][0].shape, state.stored["bayes"].shape, state.draw is None
        (torch.Size([2, 2]), torch.Size([2, 3, 2]), True)
        >>> sorted(state.to_dict())
        ['batch', 'current', 'draw', 'episode', 'states', 'stored']
        >>> torch.equal(PassState.from_dict(state.to_dict()).current["bayes"][0], state.current["bayes"][0])
        True
    """

    episode: int
    states: dict[str, TensorDict]
    current: dict[str, tuple[torch.Tensor, torch.Tensor | None]]
    draw: list[torch.Tensor] | None
    stored: dict[str, torch.Tensor] | None

    def to_dict(self) -> dict:
        """Plain tensors, ints and dicts (``torch.load(weights_only=True)`` reads them back)."""
        # clones: a view would save its whole storage (a block's posteriors, all E estimates)
        def own(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.detach().cpu().clone()

        return {"episode": self.episode,
                "states": {name: td.cpu().clone().to_dict() for name, td in self.states.items()},
                "batch": {name: list(td.batch_size) for name, td in self.states.items()},
                "current": {name: {"theta": own(th), "posterior": own(po)} for name, (th, po) in self.current.items()},
                "draw": self.draw,
                "stored": None if self.stored is None else {k: own(v) for k, v in self.stored.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> PassState:
        states = {name: TensorDict(value, batch_size=d["batch"][name]) for name, value in d["states"].items()}
        current = {name: (v["theta"], v["posterior"]) for name, v in d["current"].items()}
        return cls(episode=int(d["episode"]), states=states, current=current, draw=d["draw"], stored=d["stored"])


def _emitted(theta: torch.Tensor, posterior: torch.Tensor | None) -> TensorDict:
    """What a module emits for one episode; contiguous, as ``estimate`` returns it (a slice of a
    block's (N, n, 2) estimates is strided, and downstream round-off may depend on the layout)."""
    if posterior is None:
        return TensorDict(theta_t=theta.contiguous(), batch_size=theta.shape[:1])
    return TensorDict(theta_t=theta.contiguous(), theta_posterior=posterior.contiguous(), batch_size=theta.shape[:1])


@torch.no_grad()
def inference_pass(modules: Mapping[str, TypeInference], *, rows: int, episodes: int, draw: Draw | None, per_draw: int,
                   true_theta: torch.Tensor | None = None, partner_keys: torch.Tensor | None = None, device=None,
                   on_episode: Callable[[int, dict[str, TensorDict]], None] | None = None,
                   with_posterior: bool = False, store: bool = True,
                   on_boundary: Callable[[PassState], None] | None = None,
                   resume: PassState | None = None) -> dict[str, torch.Tensor]:
    """Run ``modules`` on the same episodes of x: ``rows`` fresh partners, ``episodes`` episodes each.

    Args:
        modules: name -> inference module; all see the same drawn episodes.
        rows: N, the number of partners.
        episodes: E.
        draw: the source of episodes (:func:`sampled_episodes`, :func:`given_episodes`); never
            called when no module observes x (oracle, fixed, random), and may then be None.
        per_draw: episodes per row that one call of ``draw`` fetches.
        true_theta: (N, 2), offered to ``new_partner`` (the oracle needs it).
        partner_keys: (N,) int64, offered to ``new_partner``: each partner's name in its protocol,
            for modules that draw per partner (Rand), so that their draws do not depend on the batch.
        device: where the states live (default: ``true_theta``'s device, else the CPU).
        on_episode: ``on_episode(e, {name: TensorDict})`` for e = 0..E-1, in order, with what each
            module emits for episode e (before seeing it): ``theta_t`` (N, 2) and, with
            ``with_posterior``, ``theta_posterior`` (N, posterior_size) for modules that have one.
        with_posterior: compute the posteriors for ``on_episode``.
        store: return the estimates.
        on_boundary: ``on_boundary(state)`` between two draws (after episode ``state.episode``): the
            pass's :class:`PassState`, for a caller that checkpoints it (or stops there).
        resume: a :class:`PassState` saved by ``on_boundary``: the pass continues from it, to the
            estimates of the uninterrupted pass.

    Returns:
        ``{name: (N, E + 1, 2)}`` (empty with ``store=False``): index e is the estimate used in
        episode e + 1 (0-based: before episode e), index E the estimate after the last episode.
    """
    if device is None:
        device = true_theta.device if true_theta is not None else torch.device("cpu")
    everyone = torch.ones(rows, dtype=torch.bool, device=device)
    states = {name: m.new_partner(m.init_state(rows, device), everyone, true_theta, partner_keys)
              for name, m in modules.items()}

    def emit(m: TypeInference, state: TensorDict) -> tuple[torch.Tensor, torch.Tensor | None]:
        if with_posterior and m.posterior_size is not None:
            return m.estimate_and_posterior(state)
        return m.estimate(state), None

    current = {name: emit(m, states[name]) for name, m in modules.items()}  # what each module emits now
    out = {}
    if store:
        out = {name: torch.empty(rows, episodes + 1, 2, dtype=torch.float64, device=device) for name in modules}
        for name, (theta, _) in current.items():
            out[name][:, 0] = theta
    observing = any(m.observes for m in modules.values())
    e = 0
    if resume is not None:
        e, states = resume.episode, {name: td.to(device) for name, td in resume.states.items()}
        current = {name: (th.to(device), None if po is None else po.to(device))
                   for name, (th, po) in resume.current.items()}
        if resume.draw is not None:
            draw.set_state(resume.draw)
        if store:
            for name, done in resume.stored.items():
                out[name][:, :e + 1] = done.to(device)
    # grid points a block's posteriors span (the posterior-mean modules make them whether asked or not)
    width = max(m.posterior_size or 1 for m in modules.values())
    while e < episodes:
        if on_boundary is not None and e > (resume.episode if resume is not None else 0):
            on_boundary(PassState(episode=e, states=states, current=current,
                                  draw=draw.get_state() if hasattr(draw, "get_state") else None,
                                  stored={name: v[:, :e + 1] for name, v in out.items()} if store else None))
        n_draw = min(per_draw, episodes - e)
        x_cells, x_actions = draw(e, n_draw) if observing else (None, None)
        steps = x_cells.shape[-1] if observing else 1
        block = max(1, BLOCK_ELEMENTS // (rows * max(steps, width)))
        for j0 in range(0, n_draw, block):
            n = min(block, n_draw - j0)
            after = {}  # name -> (theta (N, n, 2), posterior (N, n, K) | None) after each episode of the block
            for name, m in modules.items():
                if m.observes:
                    states[name], thetas, posteriors = m.run_episodes(
                        states[name], x_cells[:, j0:j0 + n], x_actions[:, j0:j0 + n], with_posterior=with_posterior)
                    after[name] = (thetas, posteriors if with_posterior else None)
                else:  # its estimate ignores x: the same for every episode
                    theta, posterior = current[name]
                    after[name] = (theta[:, None].expand(rows, n, 2),
                                   None if posterior is None else posterior[:, None].expand(rows, n, -1))
            if on_episode is not None:
                for i in range(n):
                    on_episode(e + j0 + i, {name: _emitted(*current[name]) for name in modules})
                    current = {name: (th[:, i], None if po is None else po[:, i]) for name, (th, po) in after.items()}
            else:
                current = {name: (th[:, -1], None if po is None else po[:, -1]) for name, (th, po) in after.items()}
            if store:
                for name, (thetas, _) in after.items():
                    out[name][:, e + j0 + 1:e + j0 + n + 1] = thetas
        e += n_draw
    return out
