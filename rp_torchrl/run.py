"""What one run of ``train.py`` shares across its parts: folders, device, seed, logging, outputs."""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from .evaluation.figures import save_run_figures
from .evaluation.results import ProtocolResults

log = logging.getLogger("rp_torchrl")


class _NoBar:
    def update(self, n=1):
        pass

    def close(self):
        pass


@dataclass
class RunContext:
    """Folders, device, seed and loggers of a run; passed to every training procedure."""

    output_dir: Path
    device: torch.device = torch.device("cpu")
    seed: int = 0
    cache_dir: Path | None = None
    logger: Any = None  # a torchrl.record.loggers.Logger, or None
    progress: bool = True
    _bars: list = field(default_factory=list)

    def log(self, metrics: dict[str, float], step: int) -> None:
        """Scalars to TensorBoard (or whichever TorchRL logger is configured)."""
        if self.logger is not None:
            for name, value in metrics.items():
                self.logger.log_scalar(name, float(value), step=step)

    def progress_bar(self, total: int, desc: str):
        """A tqdm bar (stderr), or a no-op when progress bars are off."""
        if not self.progress:
            return _NoBar()
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=desc, file=sys.stderr, dynamic_ncols=True, leave=False)
        self._bars.append(bar)
        return bar

    def close(self) -> None:
        for bar in self._bars:
            bar.close()
        if self.logger is not None and hasattr(self.logger, "experiment"):
            self.logger.experiment.flush()
            self.logger.experiment.close()


def flat_hparams(cfg: DictConfig) -> dict[str, Any]:
    """The resolved config as flat scalars (TensorBoard's hparams take no nesting, lists or None)."""
    out = {}

    def walk(node, prefix):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        else:
            key = prefix[:-1]
            out[key] = node if isinstance(node, (int, float, str, bool)) else str(node)

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return out


def save_outputs(ctx: RunContext, name: str, results: ProtocolResults, extra: dict | None = None) -> dict:
    """results.npz, summary.json, PNG figures (also sent to TensorBoard as images)."""
    if extra:
        results.meta.update(extra)
    results.save(ctx.output_dir)
    figures = save_run_figures(results, ctx.output_dir / "figures", name)
    if ctx.logger is not None and hasattr(ctx.logger, "experiment"):
        import matplotlib.image as mpimg

        for key, path in figures.items():
            image = mpimg.imread(path)[..., :3]
            ctx.logger.experiment.add_image(f"figures/{key}", image, dataformats="HWC")
    summary = json.loads((ctx.output_dir / "summary.json").read_text())
    log.info("summary: %s", json.dumps(summary["at_episode"], indent=None))
    return summary


DEVICES = ("cpu", "cuda")


def check_device(device: str) -> torch.device:
    """``cpu`` or ``cuda`` (``cuda:N``); refuses ``cuda`` where no GPU is visible."""
    kind = str(device).split(":")[0]
    if kind not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES} (or cuda:N); got {device!r}")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError("device=cuda was asked for, but torch sees no GPU on this machine (use device=cpu)")
    return torch.device(device)


LOGGER_BACKENDS = ("tensorboard", "csv", "")


def check_config(cfg: DictConfig) -> torch.device:
    """The run-level fields (device, seed, logger) and the algo's own sizes, before any work."""
    device = check_device(cfg.device)
    if not isinstance(cfg.seed, int) or isinstance(cfg.seed, bool):
        raise ValueError(f"seed must be an integer; got {cfg.seed!r}")
    threads = cfg.get("threads", None)
    if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or threads < 1):
        raise ValueError(f"threads must be null or an integer >= 1; got {threads!r}")
    if cfg.logger.backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend must be one of {LOGGER_BACKENDS}; got {cfg.logger.backend!r}")
    if "eps" in cfg.algo:
        from .game.spec import grid_points_per_side

        grid_points_per_side(cfg.algo.eps, "algo.eps")
    return device


def make_context(cfg: DictConfig) -> RunContext:
    """Check the run-level config, seed everything, open the logger in Hydra's run folder."""
    from hydra.core.hydra_config import HydraConfig
    from torchrl.record.loggers import get_logger

    device = check_config(cfg)
    if cfg.get("threads", None):
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    # Absolute paths: with several jobs in one process a relative log dir can lose events.
    output_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    backend = cfg.logger.backend
    logger = get_logger(backend, logger_name=str(output_dir / "tensorboard"), experiment_name=str(cfg.algo.name)) if backend else None
    if logger is not None and backend == "tensorboard":
        logger.log_hparams(flat_hparams(cfg))
    cache_dir = Path(cfg.cache_dir).expanduser() if cfg.cache_dir else None
    log.info("run folder %s, device %s, seed %d", output_dir, device, cfg.seed)
    return RunContext(output_dir=output_dir, device=device, seed=cfg.seed, cache_dir=cache_dir, logger=logger,
                      progress=bool(cfg.progress))
