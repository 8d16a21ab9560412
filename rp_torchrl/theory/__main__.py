"""``python -m rp_torchrl.theory``: the paper's theory checked on the game, written to theory.json.

Ghosh, Tschiatschek, Mahdavi, Singla, arXiv:1910.02330, Theorems 1 and 2 and the appendix's Lemma 1;
every field of the JSON is described in docs/theory.md. The J table of the grid (the costly part)
goes through rp_torchrl.game.tables' cache (``--cache-dir``; ``--no-cache`` to recompute).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..game import GameSpec
from .command import start, write_json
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
    cache_dir = start(threads=args.threads, cache_dir=args.cache_dir, no_cache=args.no_cache)
    result = compute(GameSpec(), grid_step=args.grid_step, cache_dir=cache_dir, lemma_count=args.lemma_pairs,
                     search_count=args.search_count, seed=args.seed, beta_starts=args.beta_starts,
                     random_starts=args.random_starts, figures=args.figures)
    write_json(args.out, finite(result))
    return result


if __name__ == "__main__":
    main()
