"""What the theory's commands (``python -m rp_torchrl.theory``, ``python -m rp_torchrl.theory.two_point``)
share: their start (log lines, torch threads, the table cache) and their one JSON output."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch

from ..files import atomic_write_bytes, default_cache_dir


def start(*, threads: int, cache_dir: Path | None, no_cache: bool) -> Path | None:
    """INFO log lines with their time, ``threads`` torch threads; the cache folder (None: ``no_cache``)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(threads)
    return None if no_cache else (cache_dir or default_cache_dir())


def write_json(path: Path, result: dict) -> None:
    """``result`` as indented JSON, written atomically (a crash leaves the former file or none)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(result, indent=1) + "\n").encode())
    logging.getLogger(__name__).info("wrote %s", path)
