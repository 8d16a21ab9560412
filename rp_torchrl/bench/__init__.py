"""``python -m rp_torchrl.bench``: the project's speed figures, each measured beside its baseline.

Every figure is a :class:`Figure`: what was timed, the baseline it is compared with (today's
exact path, a reference implementation kept for the tests, or TorchRL's floor), both measured in
the same run on the same machine, their ratio and the target it is held to. Timings live here and
nowhere else: unit tests check values, never seconds (the machines are shared and noisy).

Each area of the project has a section module (``rp_torchrl.bench.<area>``) with one function
``figures(ctx) -> list[Figure]``; :mod:`rp_torchrl.bench.__main__` runs them and prints the table.
"""

from .core import BenchContext, Figure, machine_info, timed

__all__ = ["BenchContext", "Figure", "machine_info", "timed"]
