"""Files that a crash cannot leave half-written: the one atomic write of the project.

Results, summaries, reports, checkpoints and cache entries all go through :func:`atomic_write`: the
data go to a temporary file in the target's folder, which is flushed to disk and renamed over the
target (a rename within a folder is atomic), and the folder is synced so the rename survives a crash.
A reader sees the old file or the new one, never part of one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO, Callable


def default_cache_dir() -> Path:
    """Where computed tables and built kernels are kept: ``$RP_TORCHRL_CACHE``, else ``~/.cache/rp_torchrl``."""
    return Path(os.environ.get("RP_TORCHRL_CACHE", Path.home() / ".cache" / "rp_torchrl"))


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """``write(f)`` into a temporary file beside ``path``, then flush, fsync and rename it over ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:  # a folder that cannot be opened for syncing (some file systems): the rename stands
        pass
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """:func:`atomic_write` of ``data``."""
    return atomic_write(path, lambda f: f.write(data))
