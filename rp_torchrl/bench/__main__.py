"""Run the bench: ``python -m rp_torchrl.bench [--quick] [--json PATH] [--device cpu|cuda] [--threads N]``.

Prints the machine, then one table row per figure: the figure, its baseline (measured in the same
run), the ratio, the target and whether it is met. ``--only`` runs some sections
(``--only tables env``); ``--json`` writes the same figures and the machine to a file.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

import torch

from ..files import atomic_write_bytes
from .core import BenchContext, Figure, machine_info

# Section modules, run in this order; each has figures(ctx) -> list[Figure].
SECTIONS = ("tables", "env", "inference", "protocol", "dqn")
# Run only when named with --only: the whole paper sweep takes minutes, not seconds.
ON_REQUEST = ("sweep",)


def _format(value: float | None, unit: str = "") -> str:
    if value is None:
        return "-"
    if abs(value) >= 1e5:
        text = f"{value:,.0f}"
    elif abs(value) >= 100:
        text = f"{value:.0f}"
    elif abs(value) >= 1:
        text = f"{value:.2f}"
    else:
        text = f"{value:.3g}"
    return f"{text} {unit}".strip()


def render(figures: list[Figure], machine: dict) -> str:
    """The figures as a Markdown table, headed by the machine."""
    head = (f"machine: {machine['cpu_cores']} cores, {machine['torch_threads']} torch thread(s), "
            f"torch {machine['torch']}, torchrl {machine['torchrl']}, device {machine['device']}"
            + (f" ({machine['gpu']})" if machine.get("gpu") else ""))
    lines = [head, "", "| section | figure | value | baseline | baseline value | ratio | target | met | note |",
             "| --- | --- | ---: | --- | ---: | ---: | ---: | --- | --- |"]
    for f in figures:
        ratio = "-" if f.ratio is None else f"{f.ratio:.2f}x"
        met = "-" if f.met is None else ("yes" if f.met else "**no**")
        target = "-" if f.target is None else ("≥ " if f.higher_is_better else "≤ ") + _format(f.target, f.unit)
        lines.append(f"| {f.section} | {f.name} | {_format(f.value, f.unit)} | {f.baseline_name or '-'} | "
                     f"{_format(f.baseline, f.unit)} | {ratio} | {target} | {met} | {f.note} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rp_torchrl.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="reduced problems: the whole bench in about a minute")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the figures to PATH")
    parser.add_argument("--device", default="cpu", help="cpu | cuda (default cpu)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: all cores, at most 2: the bench picks)")
    parser.add_argument("--only", nargs="+", default=(), choices=SECTIONS + ON_REQUEST, metavar="SECTION",
                        help=f"run only these sections: {', '.join(SECTIONS + ON_REQUEST)} (sweep: the README's "
                             "whole paper sweep from an empty cache, each part timed; only when named)")
    args = parser.parse_args(argv)

    kind = args.device.split(":")[0]
    if kind not in ("cpu", "cuda"):
        parser.error(f"--device must be cpu or cuda (or cuda:N); got {args.device!r}")
    if kind == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda was asked for, but torch sees no GPU on this machine")
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads must be an integer >= 1; got {args.threads}")
    threads = args.threads if args.threads is not None else max(1, min(2, torch.get_num_threads()))
    torch.set_num_threads(threads)
    ctx = BenchContext(quick=args.quick, device=torch.device(args.device), threads=threads, only=tuple(args.only))
    machine = machine_info(ctx)
    print(render([], machine).splitlines()[0], flush=True)

    figures: list[Figure] = []
    started = time.perf_counter()
    for name in args.only or SECTIONS:
        module = importlib.import_module(f"{__package__}.{name}")
        t0 = time.perf_counter()
        section = module.figures(ctx)
        figures.extend(section)
        for f in section:
            print(f"  {f.section}: {f.name}: {_format(f.value, f.unit)}"
                  + (f" (baseline {_format(f.baseline, f.unit)}, {f.ratio:.2f}x)" if f.ratio is not None else ""),
                  file=sys.stderr, flush=True)
        print(f"[{name}: {time.perf_counter() - t0:.1f} s]", file=sys.stderr, flush=True)
    machine["bench_seconds"] = round(time.perf_counter() - started, 1)
    print()
    print(render(figures, machine))
    print(f"\n(bench took {machine['bench_seconds']} s{', --quick' if args.quick else ''})")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(args.json, json.dumps({"machine": machine, "quick": args.quick,
                                                  "figures": [f.to_dict() for f in figures]}, indent=2).encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
