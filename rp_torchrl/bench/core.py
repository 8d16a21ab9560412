"""What every bench section shares: the figure record, the timer and the machine's description."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import torch

from ..game.native import cpu_model


@dataclass
class BenchContext:
    """Options of one bench run, handed to every section.

    ``quick`` asks each section for a reduced problem (the whole bench under a minute); figures
    measured on a reduced problem say so in their ``note`` and scale up only where the cost is
    linear in the size (the note then names the extrapolation).

    Examples:
        >>> ctx = BenchContext(quick=True, only=("dqn",))
        >>> ctx.device, ctx.threads, ctx.only
        (device(type='cpu'), 1, ('dqn',))
        >>> info = machine_info(ctx)
        >>> info["device"], info["torch"] == torch.__version__
        ('cpu', True)
    """

    quick: bool = False
    device: torch.device = torch.device("cpu")
    threads: int = 1
    only: tuple[str, ...] = ()


@dataclass
class Figure:
    """One measured figure, next to the baseline it is compared with.

    ``value`` and ``baseline`` share ``unit``. ``higher_is_better`` says which way the ratio reads:
    ``ratio`` is always "how many times better than the baseline" (> 1: faster or more throughput).
    ``target`` is the figure the project holds itself to (``None``: none), in ``unit``;
    ``met`` compares ``value`` with it.

    Examples:
        >>> step = Figure(section="dqn", name="update step", value=2.0, unit="ms", baseline_name="autograd",
        ...               baseline=6.0, target=3.0)
        >>> step.ratio, step.met  # 3 times faster than the baseline, within its target
        (3.0, True)
        >>> rate = Figure(section="env", name="env steps", value=5e5, unit="steps/s", baseline=1e5,
        ...               higher_is_better=True)
        >>> rate.ratio, rate.met  # no target
        (5.0, None)
        >>> d = rate.to_dict()
        >>> d["ratio"], d["unit"], sorted(d)[:3]
        (5.0, 'steps/s', ['baseline', 'baseline_name', 'extra'])
    """

    section: str
    name: str
    value: float
    unit: str
    baseline_name: str = ""
    baseline: float | None = None
    higher_is_better: bool = False
    target: float | None = None
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ratio(self) -> float | None:
        if self.baseline is None or not self.value or not self.baseline:
            return None
        return self.value / self.baseline if self.higher_is_better else self.baseline / self.value

    @property
    def met(self) -> bool | None:
        if self.target is None:
            return None
        return self.value >= self.target if self.higher_is_better else self.value <= self.target

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ratio": self.ratio, "met": self.met}


def clock() -> float:
    """``time.perf_counter()`` once the GPU's queued work is done: a CUDA call returns before its kernels
    run, so a clock read without waiting would leave them out of the figure."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()
    return time.perf_counter()


def timed(fn: Callable[[], Any], repeat: int = 1, warmup: int = 0) -> tuple[float, Any]:
    """Best wall time of ``repeat`` calls of ``fn`` after ``warmup`` untimed ones, and the last result.

    The best of several calls is the figure least disturbed by other jobs on a shared machine.
    """
    result = None
    for _ in range(warmup):
        result = fn()
    best = float("inf")
    for _ in range(max(1, repeat)):
        start = clock()
        result = fn()
        best = min(best, clock() - start)
    return best, result


def machine_info(ctx: BenchContext) -> dict[str, Any]:
    """Cores, threads, torch / torchrl versions and the device (with the card's name on a GPU)."""
    import torchrl

    info = {
        "cpu_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_model(),
        "device": str(ctx.device),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    if ctx.device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(ctx.device)
    return info
