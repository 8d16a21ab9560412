"""``python -m rp_torchrl.theory``: the paper's theory checked on the game, written to theory.json.

Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330, Theorems 1 and 2 and the appendix's Lemma 1;
every field of the JSON is described in docs/theory.md. The J table of the grid (the costly part)
goes through rp_torchrl.game.tables' cache (``--cache-dir``; ``--no-cache`` to recompute).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import torch

from ..files import atomic_write_bytes
from ..game import GameSpec
from ..files import default_cache_dir
from .summary import compute, finite


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m rp_torchrl.theory", description=__doc__.splitlines()[0])
    parser.add_argument("--grid-step", type=float, default=0.1, help="spacing of the grid of types (default 0.1)")
    parser.add_argument("--out", type=Path, default=Path("theory.json"), help="the JSON written")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="cache of best responses and J tables (default: $RP_TORCHRL_CACHE or ~/.cache/rp_torchrl)")
    parser.add_argument("--no-cache", action="store_true", help="compute everything afresh, cache nothing")
    parser.add_argument("--figures", type=Path, default=None,
                        help="folder for theory_theorem1 and theory_bound (.png, .pdf); default: none written")
    parser.add_argument("--lemma-pairs", type=int, default=300, help="pairs on which the Lemma is checked")
    parser.add_argument("--search-count", type=int, default=2000,
                        help="random small families per (states, gamma, mode) cell of the proof search")
    parser.add_argument("--beta-starts", type=int, default=6, help="grid pairs the beta optimiser starts from")
    parser.add_argument("--random-starts", type=int, default=6, help="uniform pairs the beta optimiser starts from")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    cache_dir = None if args.no_cache else (args.cache_dir or default_cache_dir())
    spec = GameSpec()
    result = compute(spec, grid_step=args.grid_step, cache_dir=cache_dir, lemma_count=args.lemma_pairs,
                     search_count=args.search_count, seed=args.seed, beta_starts=args.beta_starts,
                     random_starts=args.random_starts, figures=args.figures)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out, (json.dumps(finite(result), indent=1) + "\n").encode())
    logging.getLogger(__name__).info("wrote %s", args.out)
    return result


if __name__ == "__main__":
    main()
