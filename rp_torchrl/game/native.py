"""The project's inner loops compiled from C, built on first use with the system's C compiler.

* ``stencil.c``: G of (type, table) pairs. A pair's G is 500 steps of two 5-point stencils (~6k
  multiply-adds a step). As torch ops a step is ten calls that each stream the whole batch through
  memory (about 1.5 G multiply-adds a second on one core, see docs/performance.md); ``torch.compile``
  fused them to about twice that. The C loop keeps a block of 16 pairs close to the core for all 500
  steps, sums each state's terms in registers and runs the multiply-adds as the CPU's widest vector
  instructions (256-bit AVX2 on the project's machine): about four times the torch loop, with the same
  bits (``stencil.c`` says why). Every G table and AdaptDQN's every-episode test phase (over a million
  pairs) run through it, as :func:`table_sums`: the blocks' weights are built in C from the tables, so
  a pair costs no torch op of its own.
* ``moves.c``: one step of :class:`~rp_torchrl.envs.GatheringEnv`, whose ~20 batched gathers and index
  operations cost more in torch's per-call overhead than in arithmetic at the batch sizes of the
  protocol; and :func:`partner_walker`, whole episodes of x for
  :class:`~rp_torchrl.game.sampling.PartnerSampler` (500 steps of four gathers each as torch ops). The
  same draws, so the same bits.
* ``stencil.c`` also holds :func:`row_powers`, ``d0^T K^H`` of MCE-IRL's expected feature counts as 500
  row-vector steps of the 5-point stencil, each block of rows in a core's L1 cache (as torch ops, 2,500
  small calls an episode); and ``banded.c`` the policy-evaluation solve ``(I - gamma P_pi)^{-1} B`` of the
  soft-Bellman Newton steps (:func:`policy_solve_`), built band only. Both repeat the torch ops' arithmetic
  operation for operation: the same bits.
* ``mlp.c``: AdaptDQN's network, whose layers (64 -> 32 -> 16 -> 5) are too narrow for the BLAS's
  blocking: :func:`greedy_tables`, the greedy action at every (type, state) pair (the exact evaluator
  asks for 4,410 x 625 an episode), float32 with the near-ties marked for the caller to decide in
  float64, so the table is the float64 network's whatever the BLAS; and :class:`RegressionKernel`, the
  loss and gradients of the paper's regression step (equal to autograd's to float32 round-off).

Nothing depends on them: where no compiler is found, the build fails, the tensors are not of the
dtype or device the C code takes, or ``RP_TORCHRL_NATIVE=0`` is set, :func:`backward_sums`,
:func:`table_sums`, :func:`gathering_step`, :func:`row_powers`, :func:`partner_walker`, :func:`greedy_tables` and
:func:`regression_kernel` return None (:func:`policy_solve_` False) and the caller runs its torch ops (a
warning says why once). The
library is built once per source, compiler and CPU into ``$RP_TORCHRL_CACHE/native`` (default
``~/.cache/rp_torchrl/native``), with the host's vector flags, or portable ones where the compiler
refuses those (another architecture's).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import torch

from ..files import default_cache_dir
from .kernels import neighbour_mask, stencil_offsets
from .spec import NUM_ACTIONS

log = logging.getLogger("rp_torchrl")

SOURCES = tuple(Path(__file__).with_name(name) for name in ("stencil.c", "moves.c", "mlp.c", "banded.c"))
# -march=native: the host's vector width (hence the CPU in the library's key); no -ffast-math, and
# -ffp-contract=off so that the only fused multiply-adds are the explicit fma() calls
FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-ffp-contract=off", "-std=c99", "-shared", "-fPIC")
# where the host's compiler refuses those (-mprefer-vector-width is x86's): the same code for the generic
# target; fma() is still one correctly rounded fused multiply-add, so the bits do not change
PORTABLE_FLAGS = ("-O3", "-ffp-contract=off", "-std=c99", "-shared", "-fPIC")
FLAG_SETS = (FLAGS, PORTABLE_FLAGS)
ENV_SWITCH = "RP_TORCHRL_NATIVE"


def enabled() -> bool:
    """Whether the compiled loops may be used: ``RP_TORCHRL_NATIVE`` unset or not ``0``."""
    return os.environ.get(ENV_SWITCH, "1") != "0"


@contextmanager
def switched_off() -> Iterator[None]:
    """The torch loops only, inside the block (the bench's baseline; ``RP_TORCHRL_NATIVE=0`` for a whole run)."""
    before = os.environ.get(ENV_SWITCH)
    os.environ[ENV_SWITCH] = "0"
    try:
        yield
    finally:
        if before is None:
            del os.environ[ENV_SWITCH]
        else:
            os.environ[ENV_SWITCH] = before


@functools.lru_cache(maxsize=1)
def library() -> ctypes.CDLL | None:
    """The compiled ``stencil.c``, ``moves.c``, ``mlp.c`` and ``banded.c``, built if needed; None (one warning)
    where they cannot be."""
    try:
        return _load()
    except (OSError, subprocess.SubprocessError, RuntimeError) as error:
        log.warning("the compiled loops are not available (%s); using the torch ops (same values, slower)",
                    error)
        return None


def _compiler() -> str:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    raise RuntimeError("no C compiler found (set CC, or install gcc or clang)")


def _cpu_identity() -> str:
    """What -march=native compiles for: the CPU's model and feature flags where the OS says."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        return "\n".join(sorted({line for line in lines if line.startswith(("model name", "flags"))}))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def cpu_model() -> str:
    """The CPU's model and its widest x86 vector extension, e.g. ``"AMD EPYC (avx2)"`` (bench records)."""
    fields = {key.strip(): value for key, value in (line.split(":", 1) for line in _cpu_identity().splitlines()
                                                     if ":" in line)}
    model = fields.get("model name", platform.processor() or platform.machine()).strip()
    flags = set(fields.get("flags", "").split())
    vector = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), None)
    return f"{model} ({vector})" if vector else model


def _load() -> ctypes.CDLL:
    cc = _compiler()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    sources = [path.read_bytes() for path in SOURCES]

    def target(flags: tuple[str, ...]) -> Path:
        key = hashlib.sha256(b"\0".join([*sources, " ".join(flags).encode(), version.encode(),
                                         _cpu_identity().encode()])).hexdigest()[:16]
        return default_cache_dir() / "native" / f"rp_torchrl-{key}.so"

    # a library built before (with the first flag set that worked), else a build, flag set by flag set
    flags = next((f for f in FLAG_SETS if target(f).exists()), None)
    if flags is None:
        errors = []
        for flags in FLAG_SETS:
            try:
                _build(cc, target(flags), flags)
                break
            except RuntimeError as error:
                errors.append(error)
        else:
            raise errors[0]
    path = target(flags)
    try:
        lib = ctypes.CDLL(str(path))
    except OSError:  # a damaged file where the library should be: built again, once
        path.unlink(missing_ok=True)
        _build(cc, path, flags)
        lib = ctypes.CDLL(str(path))
    lib.stencil_lanes.restype = ctypes.c_int
    lib.backward_sums.restype = ctypes.c_int
    lib.backward_sums.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 6
    lib.table_sums.restype = ctypes.c_int
    lib.table_sums.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_int] * 3 + [ctypes.c_void_p] * 9
    lib.row_lanes.restype = ctypes.c_int
    lib.row_powers.restype = ctypes.c_int
    lib.row_powers.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_int] * 4 + [ctypes.c_void_p] * 5
    lib.policy_solve.restype = ctypes.c_int
    lib.policy_solve.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_int] * 4 + [ctypes.c_double] + [ctypes.c_void_p] * 3
    lib.partner_walks.restype = ctypes.c_int64
    lib.partner_walks.argtypes = [ctypes.c_int64] * 8 + [ctypes.c_void_p] * 8
    lib.gathering_step.restype = ctypes.c_int
    lib.gathering_step.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_void_p] * 2 + [ctypes.c_int64] + \
        [ctypes.c_void_p] * 3 + [ctypes.c_int64] + [ctypes.c_void_p] * 17 + \
        [ctypes.c_int64] + [ctypes.c_void_p] * 5
    lib.mlp_max_width.restype = ctypes.c_int
    lib.greedy_tables.restype = ctypes.c_int
    lib.greedy_tables.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_int, ctypes.c_void_p, ctypes.c_int] + \
        [ctypes.c_void_p] * 4 + [ctypes.c_float] * 2 + [ctypes.c_void_p] * 2
    lib.regression_gradients.restype = ctypes.c_int
    lib.regression_gradients.argtypes = [ctypes.c_int64, ctypes.c_int, ctypes.c_void_p, ctypes.c_int64] + \
        [ctypes.c_void_p] * 7 + [ctypes.c_float] + [ctypes.c_void_p] * 5
    return lib


def _build(cc: str, target: Path, flags: tuple[str, ...]) -> None:
    """Compile the sources with ``flags`` into ``target``: built aside in the same folder, then renamed (atomic)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        built = Path(tmp) / target.name
        done = subprocess.run([cc, *flags, *map(str, SOURCES), "-o", str(built), "-lm"], capture_output=True, text=True,
                              timeout=120)
        if done.returncode != 0:
            raise RuntimeError(f"{Path(cc).name} failed: {done.stderr.strip()[-500:]}")
        os.replace(built, target)


def on_threads(count: int, run: Callable[[int, int], int]) -> list[int]:
    """``run(lo, hi)`` over ``range(count)`` cut into torch's thread count of ranges, each on its own thread
    (ctypes calls and torch's ops release the GIL); the calls' results (for the C loops, their statuses)."""
    threads = max(1, min(torch.get_num_threads(), count))
    bounds = [count * i // threads for i in range(threads + 1)]
    if threads == 1:
        return [run(0, count)]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(lambda i: run(bounds[i], bounds[i + 1]), range(threads)))


def _on_cpu(*tensors: torch.Tensor) -> bool:
    """Whether every tensor lives in CPU memory: the C loops read them through raw pointers, so one tensor
    elsewhere (a CUDA address) must send the caller to its torch ops, not into the loop."""
    return all(t.device.type == "cpu" for t in tensors)


@functools.lru_cache(maxsize=8)
def _neighbourhood(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The stencil offsets (5,) int64 and ``valid[j, c]`` (5, C) uint8, as the C loop reads them
    (:func:`~rp_torchrl.game.kernels.neighbour_mask`)."""
    return (torch.tensor(stencil_offsets(n), dtype=torch.int64),
            neighbour_mask(n).to(torch.uint8).contiguous())


def backward_sums(r: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor, steps: int, n: int) -> torch.Tensor | None:
    """``V_T`` of ``V_1 = r``, ``V_{t+1} = r + sum_j wy[j] u[x, y + o_j]`` with ``u = sum_j wx[j] V_t[x + o_j]``,
    (C, C, b), or None where the compiled loop is not available (the caller then runs its torch loop).

    ``r`` (C, C, b) on ``s = (x, y)``, ``wx`` (5, C, 1, b) or (5, C, b), ``wy`` (5, C, C, b): the layout of
    :meth:`~rp_torchrl.game.mdp.FactoredMDP.discounted_sums`, pairs innermost. Blocks of pairs run on
    torch's thread count.
    """
    if not enabled() or not _on_cpu(r, wx, wy) or r.dtype != torch.float64:
        return None
    lib = library()
    if lib is None:
        return None
    C, b = r.shape[0], r.shape[-1]
    lanes = lib.stencil_lanes()
    blocks = -(-b // lanes)
    pad = blocks * lanes - b  # zero lanes: zero weights and rewards, a zero result, dropped below

    def laid_out(t: torch.Tensor, lead: int) -> torch.Tensor:
        """(..., b) -> (blocks, ..., lanes), contiguous; ``lead`` dims before the pair axis."""
        t = torch.nn.functional.pad(t.to(torch.float64), (0, pad))
        return t.reshape(*t.shape[:-1], blocks, lanes).movedim(lead, 0).contiguous()

    WX, WY, R = laid_out(wx.reshape(5, C, b), 2), laid_out(wy, 3), laid_out(r, 2)
    V = torch.empty_like(R)
    offsets, valid = _neighbourhood(n)
    pointers = [ctypes.c_void_p(t.data_ptr()) for t in (WX, WY, R, V, offsets, valid)]
    status = on_threads(blocks, lambda lo, hi: lib.backward_sums(lo, hi, n, steps, *pointers))
    if any(status):
        raise MemoryError("the compiled G loop could not allocate its scratch buffer")
    return V.movedim(0, 2).reshape(C, C, blocks * lanes)[..., :b]


def table_sums(wx_types: torch.Tensor, r_types: torch.Tensor, agent: torch.Tensor, type_idx: torch.Tensor,
               table_idx: torch.Tensor, tables: torch.Tensor, steps: int, n: int) -> torch.Tensor | None:
    """:func:`backward_sums` for deterministic tables of y, with each block's weights built in C: ``V_T``
    (C * C, N) of pair ``i`` = (type ``type_idx[i]``, table ``tables[table_idx[i]]``), or None where the
    compiled loop is not available.

    ``wx_types`` (K, 5, C) x's stencil weights per type, ``r_types`` (K, C * C) float64, ``agent``
    (5, A, C) y's stencil weights per action; ``tables`` (P, S) integer actions in ``0..A-1`` (the caller
    checks them: the loop reads ``agent`` at them). The weights are the ones
    :meth:`~rp_torchrl.game.mdp.FactoredMDP.discounted_sums` forms from the one-hot tables, so the bits are
    the same.
    """
    if (not enabled() or not _on_cpu(wx_types, r_types, agent, type_idx, table_idx, tables)
            or r_types.dtype != torch.float64):
        return None
    lib = library()
    if lib is None:
        return None
    C, N, A = wx_types.shape[-1], len(type_idx), agent.shape[1]
    arrays = [wx_types.to(torch.float64).contiguous(), r_types.contiguous(), agent.to(torch.float64).contiguous(),
              type_idx.to(torch.int64).contiguous(), table_idx.to(torch.int64).contiguous(),
              tables.to(torch.int64).contiguous(), *_neighbourhood(n)]
    out = torch.empty(C * C, N, dtype=torch.float64)
    pointers = [ctypes.c_void_p(t.data_ptr()) for t in (*arrays, out)]
    status = on_threads(-(-N // lib.stencil_lanes()), lambda lo, hi: lib.table_sums(lo, hi, N, n, steps, A, *pointers))
    if any(status):
        raise MemoryError("the compiled G loop could not allocate its scratch buffers")
    return out


def row_powers(policy: torch.Tensor, k_in: torch.Tensor, start: int, steps: int, n: int) -> torch.Tensor | None:
    """``d0^T K^steps`` (N, C) with ``d0 = e_start`` and ``K = sum_a pi[., a] (gamma P[a])`` for policies
    ``policy`` (N, C, A), from ``k_in[a, j, c] = gamma P[a, c + o_j, c]`` (A, 5, C), 0 off the grid
    (``stencil.c``), or None where the compiled loop is not available (the caller then runs its torch ops,
    which give the same bits). Blocks of rows run on torch's thread count.
    """
    if not enabled() or not _on_cpu(policy, k_in) or policy.dtype != torch.float64:
        return None
    lib = library()
    if lib is None:
        return None
    policy, k_in = policy.contiguous(), k_in.to(torch.float64).contiguous()
    N, C, A = policy.shape
    out = torch.empty(N, C, dtype=torch.float64)
    offsets, valid = _neighbourhood(n)
    pointers = [ctypes.c_void_p(t.data_ptr()) for t in (policy, k_in, offsets, valid, out)]
    status = on_threads(-(-N // lib.row_lanes()),
                         lambda lo, hi: lib.row_powers(lo, hi, N, n, A, steps, start, *pointers))
    if any(status):
        raise MemoryError("the compiled row loop could not allocate its scratch buffers")
    return out


def policy_solve_(policy: torch.Tensor, P_by_cell: torch.Tensor, gamma: float, B: torch.Tensor,
                  bandwidth: int) -> bool:
    """``X = (I - gamma P_pi)^{-1} B`` into ``B`` (C, M, N), in place, for policies (N, C, A) and the kernel
    laid out ``P[a, c, c']`` at ``[c, c', a]`` (``banded.c``): what
    :func:`~rp_torchrl.game.soft_bellman.solve_policy_system_` computes as torch ops, with the same bits.
    False (nothing done) where the compiled loop is not available: not float64 on the CPU. Chunks of the
    batch run on torch's thread count."""
    if (not enabled() or not _on_cpu(policy, P_by_cell, B)
            or any(t.dtype != torch.float64 for t in (policy, P_by_cell, B)) or not B.is_contiguous()):
        return False
    lib = library()
    if lib is None:
        return False
    policy, P_by_cell = policy.contiguous(), P_by_cell.contiguous()
    (N, C, A), M = policy.shape, B.shape[1]
    pointers = [ctypes.c_void_p(t.data_ptr()) for t in (policy, P_by_cell, B)]
    status = on_threads(N, lambda lo, hi: lib.policy_solve(lo, hi, N, C, A, M, int(bandwidth), float(gamma),
                                                           *pointers))
    if any(status):
        raise MemoryError("the compiled policy solve could not allocate its scratch buffer")
    return True


def partner_walker(moves) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], None] | None:
    """Steps of x's episodes as :meth:`~rp_torchrl.game.sampling.PartnerSampler.sample` draws them from
    the :class:`~rp_torchrl.game.sampling.MoveTable` ``moves`` (its ``next`` table), compiled (``moves.c``),
    or None where that cannot run: not on the CPU, tables wider than uint8 (grids over 255 cells) or int32.

    The walker ``walk(offset, uniforms, x_cells, x_actions, t0)`` takes the walkers' row offsets (N,) int32
    and the uniforms of steps ``t0, t0 + 1, ...``, float64, (steps, N) or in groups of R rows (N / R, steps, R)
    (row ``g * R + r`` reads ``uniforms[g, t, r]``); it writes x's action at each step, and its cell after
    it but for the last step, into ``x_actions[:, t]`` and ``x_cells[:, t + 1]`` ((N, T) uint8, contiguous),
    and moves ``offset`` on, in place. It raises ValueError for a uniform outside [0, 1), as the torch ops'
    check does. It reads the tables' laws as they are now: after
    :meth:`~rp_torchrl.game.sampling.MoveTable.set_laws`, ask for a new walker.
    """
    if (not enabled() or moves.device.type != "cpu" or moves.index_dtype != torch.int32
            or moves.table("label").dtype != torch.uint8 or moves.table("cell").dtype != torch.uint8):
        return None
    lib = library()
    if lib is None:
        return None
    tables = [moves.threshold, moves.table("label"), moves.table("cell"), moves.table("next", torch.int32)]

    def walk(offset: torch.Tensor, uniforms: torch.Tensor, x_cells: torch.Tensor, x_actions: torch.Tensor,
             t0: int = 0) -> None:
        if not _on_cpu(offset, uniforms, x_cells, x_actions):
            raise ValueError("partner walker: the offsets, uniforms and outputs must be CPU tensors")
        u = (uniforms[None] if uniforms.ndim == 2 else uniforms).to(torch.float64).contiguous()  # (G, steps, R)
        G, steps, R = u.shape
        N, T = G * R, x_cells.shape[-1]
        for t, shape, dtype in ((offset, (N,), torch.int32), (x_cells, (N, T), torch.uint8),
                                (x_actions, (N, T), torch.uint8)):
            if t.shape != shape or t.dtype != dtype or not t.is_contiguous():
                raise ValueError(f"partner walker: expected a contiguous {dtype} tensor of shape {shape}; "
                                 f"got {t.dtype} {tuple(t.shape)}")
        if not 0 <= t0 <= t0 + steps <= T:
            raise ValueError(f"partner walker: steps {t0}..{t0 + steps - 1} are outside 0..{T - 1}")
        pointers = [ctypes.c_void_p(t.data_ptr()) for t in (*tables, offset, u, x_cells, x_actions)]
        bad = [s for s in on_threads(N, lambda lo, hi: lib.partner_walks(lo, hi, N, t0, t0 + steps, T, R, moves.width,
                                                                        *pointers)) if s]
        if bad:
            raise ValueError(f"uniforms must lie in [0, 1); got {u.view(-1)[bad[0] - 1].item()!r}")

    return walk


class Moved(NamedTuple):
    """The state after one step of :func:`gathering_step`, (B,) each, and what the step outputs."""

    x: torch.Tensor  # int64 cells
    y: torch.Tensor
    s: torch.Tensor  # x * C + y
    x_offset: torch.Tensor  # int64 row offsets of the next draws
    y_offset: torch.Tensor
    x_action: torch.Tensor  # int64
    reward: torch.Tensor  # (B, 1) R(s_t), the reward table's dtype
    observation: torch.Tensor  # (B, 2C) one-hot(x), one-hot(y), the reward table's dtype
    truncated: torch.Tensor  # (B, 1) bool: the step count reached the horizon
    done: torch.Tensor  # (B, 1) bool, its own tensor (TorchRL may write into it)
    terminated: torch.Tensor  # (B, 1) bool, all False
    new_partner: torch.Tensor  # (B, 1) bool, all False (a step never brings a new partner)


def gathering_step(u: torch.Tensor, action: torch.Tensor, y_moves, x_moves, reward_flat: torch.Tensor,
                   slot: torch.Tensor, x_offset: torch.Tensor, y_offset: torch.Tensor, s: torch.Tensor,
                   x_base: torch.Tensor, num_cells: int, t: torch.Tensor, horizon: int) -> Moved | None:
    """One step of :class:`~rp_torchrl.envs.GatheringEnv`'s B instances (``moves.c``): y's draw from
    ``y_moves`` at ``y_offset + action * C * W_y``, the reward ``reward_flat[s * B + slot]`` of the state
    before the move, x's draw from ``x_moves`` at ``x_offset``; both uniforms ``u`` (2, B) float64 (x's,
    y's). The step count ``t`` (B,) int64 is incremented in place. ``y_moves``, ``x_moves``:
    :class:`~rp_torchrl.game.sampling.MoveTable`.

    None where the compiled step cannot run (the env then runs its torch ops): not on the CPU, a
    reward table other than float32, cell or label tables wider than uint8 (grids over 255 cells).
    Raises IndexError for an action outside 0..4, as the torch ops' gather does.
    """
    if (not enabled() or not _on_cpu(u, action, reward_flat, slot, x_offset, y_offset, s, x_base, t)
            or y_moves.device.type != "cpu" or x_moves.device.type != "cpu"
            or reward_flat.dtype != torch.float32 or t.dtype != torch.long
            or not t.is_contiguous()
            or any(m.table(name).dtype != torch.uint8 for m, name in
                   ((y_moves, "cell"), (x_moves, "cell"), (x_moves, "label")))):
        return None
    lib = library()
    if lib is None:
        return None
    B, C, u = u.shape[1], num_cells, u.contiguous()
    longs = [t.to(torch.long).contiguous() for t in (action, slot, x_offset, y_offset, s, x_base)]
    new = [torch.empty(B, dtype=torch.long) for _ in range(6)]  # x, y, s, x_offset, y_offset, x_action
    reward = torch.empty(B, 1, dtype=torch.float32)
    observation = torch.empty(B, 2 * C, dtype=torch.float32)
    flags = [torch.empty(B, 1, dtype=torch.bool) for _ in range(4)]  # truncated, done, terminated, new_partner
    tables = [y_moves.threshold, y_moves.table("cell"), y_moves.table("next", torch.int32),
              x_moves.threshold, x_moves.table("label"), x_moves.table("cell")]
    pointer = lambda t: t.data_ptr()  # noqa: E731  (the tensors stay referenced above until the call returns)
    status = lib.gathering_step(B, C, NUM_ACTIONS, pointer(u), pointer(longs[0]),
                                y_moves.width, *map(pointer, tables[:3]), x_moves.width, *map(pointer, tables[3:]),
                                pointer(reward_flat), *map(pointer, longs[1:]), *map(pointer, new),
                                pointer(reward), pointer(observation), horizon, pointer(t), *map(pointer, flags))
    if status:
        raise IndexError(f"action {int(action[status - 1])} is outside 0..{NUM_ACTIONS - 1}")
    x, y, s_new, x_offset_new, y_offset_new, x_action = new
    return Moved(x, y, s_new, x_offset_new, y_offset_new, x_action, reward, observation, *flags)


def _padded(t: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """``t`` (r, c) float32 in the top-left corner of a zero (rows, cols) float32 tensor, contiguous."""
    out = torch.zeros(rows, cols, dtype=torch.float32)
    out[:t.shape[0], :t.shape[1]] = t
    return out


def greedy_tables(cells: torch.Tensor, type_part: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]],
                  negative_slope: float, tol: float) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The greedy action of a LeakyReLU network at every (type, state) pair (``mlp.c``): table (N, S)
    int64, the first action of the largest value, and undecided (N, S) bool where the top two float32 values
    are within ``tol * (1 + |top|)`` of each other (or not finite), for the caller to decide in float64.

    ``cells`` (S, H) and ``type_part`` (N, H) float32: the two parts of the first layer's pre-activation
    (their sum, then LeakyReLU); ``layers``: the (weight (out, in), bias (out,)) of the Linear layers after
    the first, float32, LeakyReLU between them, the last one's outputs the action values. Types in ranges on
    torch's thread count. None where the compiled loop is not available or the tensors are not float32 CPU
    tensors (the caller then runs its torch ops).
    """
    tensors = [cells, type_part, *(t for layer in layers for t in layer)]
    if not enabled() or any(t.device.type != "cpu" or t.dtype != torch.float32 for t in tensors):
        return None
    lib = library()
    if lib is None:
        return None
    pad = lambda width: -(-width // 8) * 8  # noqa: E731  (mlp.c's vector width)
    widths = [cells.shape[1]] + [w.shape[0] for w, _ in layers]
    dims = [pad(w) for w in widths]
    if max(dims) > lib.mlp_max_width():
        return None
    S, N = cells.shape[0], type_part.shape[0]
    cells_p, type_p = _padded(cells, S, dims[0]), _padded(type_part, N, dims[0])
    weights = [_padded(w.t(), dims[i], dims[i + 1]) for i, (w, _) in enumerate(layers)]  # (in, out), transposed
    biases = [_padded(b[None], 1, dims[i + 1]) for i, (_, b) in enumerate(layers)]
    dims_t = torch.tensor(dims, dtype=torch.int64)
    weight_ptrs = (ctypes.c_void_p * len(layers))(*(w.data_ptr() for w in weights))
    bias_ptrs = (ctypes.c_void_p * len(layers))(*(b.data_ptr() for b in biases))
    table = torch.empty(N, S, dtype=torch.int64)
    undecided = torch.empty(N, S, dtype=torch.uint8)

    def run(lo: int, hi: int) -> int:
        return lib.greedy_tables(lo, hi, S, len(layers), dims_t.data_ptr(), widths[-1], cells_p.data_ptr(),
                                 type_p.data_ptr(), weight_ptrs, bias_ptrs, negative_slope, tol, table.data_ptr(),
                                 undecided.data_ptr())

    if any(on_threads(N, run)):
        return None
    return table, undecided.bool()


class RegressionKernel:
    """The loss ``mean((Q - target)^2)`` of a minibatch and its gradient in every parameter (``mlp.c``), for a
    network of Linear layers ``linears`` with LeakyReLU(``negative_slope``) between them, the first one on
    one-hot(x), one-hot(y) and theta. Made by :func:`regression_kernel`.

    Bound to the parameters' storage (an optimizer that updates them in place, as Adam does, keeps it valid)
    and to gradient buffers that every call overwrites: the per-call cost is the C call alone.
    """

    def __init__(self, lib: ctypes.CDLL, linears: list, negative_slope: float):
        self._lib, self.negative_slope = lib, float(negative_slope)
        self.params = [t for m in linears for t in (m.weight, m.bias)]
        self.grads = [torch.empty_like(t) for t in self.params]
        self._pointers = [t.data_ptr() for t in self.params]
        L = len(linears) - 1
        self._sizes = torch.tensor([m.out_features for m in linears], dtype=torch.int64)
        array = lambda ts: (ctypes.c_void_p * L)(*(t.data_ptr() for t in ts))  # noqa: E731
        self._args = (L, self._sizes.data_ptr(), linears[0].in_features)
        self._weights, self._biases = array(self.params[2::2]), array(self.params[3::2])
        self._grad_weights, self._grad_biases = array(self.grads[2::2]), array(self.grads[3::2])
        self._loss = ctypes.c_double()

    def bound(self) -> bool:
        """Whether the parameters still live where the kernel was bound (``module.to()`` replaces them)."""
        return [t.data_ptr() for t in self.params] == self._pointers

    def __call__(self, cells: torch.Tensor, theta: torch.Tensor,
                 target: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """(loss, [W_1, b_1, W_2, b_2, ...] gradients) of the minibatch: ``cells`` (B, 2) int64, the first
        layer's one-hot columns x and C + y; ``theta`` (B, 2) and ``target`` (B, A) float32 CPU tensors. The
        gradients are this kernel's buffers, overwritten by the next call."""
        if not self.bound():
            raise RuntimeError("the network's parameters were replaced; make a new RegressionKernel")
        if not _on_cpu(cells, theta, target):
            raise ValueError("the compiled regression step takes CPU tensors only")
        cells, theta, target = cells.contiguous(), theta.contiguous(), target.contiguous()
        g = self.grads
        status = self._lib.regression_gradients(
            len(cells), *self._args, cells.data_ptr(), theta.data_ptr(), target.data_ptr(), self._pointers[0],
            self._pointers[1], self._weights, self._biases, self.negative_slope, g[0].data_ptr(), g[1].data_ptr(),
            self._grad_weights, self._grad_biases, ctypes.byref(self._loss))
        if status == 2:
            raise IndexError(f"a cell index is outside the first layer's {self._args[2] - 2} one-hot columns")
        if status:
            raise MemoryError("the compiled regression step could not allocate its scratch buffer")
        return torch.tensor(self._loss.value, dtype=torch.float32), g


def regression_kernel(linears: list, negative_slope: float) -> RegressionKernel | None:
    """A :class:`RegressionKernel` for the network's Linear layers, or None where the compiled loop is not
    available or the parameters are not contiguous float32 CPU tensors within ``mlp.c``'s widths (the caller
    then runs its torch ops)."""
    params = [t for m in linears for t in (m.weight, m.bias)]
    if not enabled() or any(t.device.type != "cpu" or t.dtype != torch.float32 or not t.is_contiguous()
                            for t in params):
        return None
    lib = library()
    if lib is None or len(linears) > 17 or max(m.out_features for m in linears) > lib.mlp_max_width():
        return None
    return RegressionKernel(lib, linears, negative_slope)
