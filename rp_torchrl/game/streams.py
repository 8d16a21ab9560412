"""Random streams that belong to a partner or a test type, not to the batch it is computed in.

A protocol's randomness (x's moves, Rand's draws) is keyed by what it belongs to: a test type's
index in its grid, a partner's index in its protocol. Each key gets its own ``torch.Generator``
seeded by :func:`stream_seed`, so a row's draws do not depend on which other rows share its batch:
a slice of the test types (``eval.shard``) draws exactly what the whole run draws for those types.
"""

from __future__ import annotations

import hashlib

import torch

from .native import on_threads


def stream_seed(seed: int, key: int) -> int:
    """A 63-bit seed for the stream of ``key`` under the run's ``seed``: distinct (seed, key) pairs get
    unrelated streams (a hash, not ``seed + key``, whose streams would overlap across seeds)."""
    digest = hashlib.sha256(f"rp_torchrl/{int(seed)}/{int(key)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def stream_generators(seed: int, keys) -> list[torch.Generator]:
    """One CPU generator per key, seeded by :func:`stream_seed`. CPU whatever the run's device: a CPU
    generator's draws depend only on their order, a CUDA one's also on how many are asked for at once
    (so on the shard and the draw size); draws for another device are copied there."""
    return [torch.Generator().manual_seed(stream_seed(seed, int(key))) for key in keys]


def fill_from_streams(generators: list[torch.Generator], out: torch.Tensor) -> torch.Tensor:
    """``out[k]`` filled with float64 uniforms in [0, 1) from ``generators[k]``, in place, each slice in its
    generator's order (as one ``torch.rand`` of that shape would draw them); the generators are independent,
    so their slices are drawn on torch's threads. Returns ``out``."""
    if out.dtype != torch.float64 or out.shape[0] != len(generators) or not out.is_contiguous():
        raise ValueError(f"out must be a contiguous float64 tensor with one slice per generator ({len(generators)}); "
                         f"got {out.dtype} {tuple(out.shape)}")

    def fill(lo: int, hi: int) -> int:
        for k in range(lo, hi):
            torch.rand(out.shape[1:], generator=generators[k], dtype=torch.float64, device=out.device, out=out[k])
        return 0

    on_threads(len(generators), fill)
    return out
