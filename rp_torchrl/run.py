"""What one run of ``train.py`` shares across its parts: folders, device, seed, logging, outputs."""

from __future__ import annotations

import json
import logging
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from hydra.errors import InstantiationException
from omegaconf import DictConfig, OmegaConf

from .evaluation.figures import save_run_figures
from .evaluation.results import ProtocolResults
from .files import atomic_write_bytes
from .game.spec import grid_points_per_side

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
        experiment = getattr(self.logger, "experiment", None)
        for method in ("flush", "close"):  # TensorBoard's writer has both; TorchRL's CSV experiment neither
            if hasattr(experiment, method):
                getattr(experiment, method)()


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


RUN_CONFIG = "run_config.yaml"  # the resolved config of a finished run, written last
RESULT_NEUTRAL = ("progress", "threads", "rerun")  # config keys that change no result


def resolved_config(cfg: DictConfig) -> str:
    """The run's config with every interpolation resolved (``cache_dir`` included), as YAML."""
    return OmegaConf.to_yaml(cfg, resolve=True)


def finished_run(cfg: DictConfig) -> dict | None:
    """The summary of a run that already finished in this run folder with the same resolved config,
    else None. Running a killed sweep again (same ``hydra.sweep.dir``) thus redoes only the jobs
    that did not finish; ``rerun=true`` runs them all again."""
    from hydra.core.hydra_config import HydraConfig

    if cfg.get("rerun", False):
        return None
    folder = Path(HydraConfig.get().runtime.output_dir)
    done = [folder / name for name in (RUN_CONFIG, "results.npz", "summary.json")]
    if not all(p.is_file() for p in done):
        return None
    try:
        saved = OmegaConf.create(done[0].read_text())
    except Exception:  # unreadable: not a finished run of ours
        return None
    # what does not change a result: progress bars, threads, this flag
    same = {k: v for k, v in OmegaConf.to_container(saved).items() if k not in RESULT_NEUTRAL}
    if same != {k: v for k, v in OmegaConf.to_container(cfg, resolve=True).items() if k not in RESULT_NEUTRAL}:
        return None
    try:
        summary = json.loads(done[2].read_text())
        ProtocolResults.load(folder)
    except Exception as error:  # a half-written or damaged result: run again
        log.warning("the earlier result in %s cannot be read (%s): running again", folder, error)
        return None
    log.info("%s finished earlier with this config: kept as it is (rerun=true runs it again)", folder)
    return summary


def provenance(cfg: DictConfig, ctx: RunContext) -> dict[str, Any]:
    """What made a run: the package and its git commit (where the code is a git checkout), the versions
    of Python, torch, torchrl and tensordict, the device, threads, seed and algo."""
    import platform
    import subprocess
    from importlib import metadata

    import tensordict
    import torchrl

    def version(package: str) -> str | None:
        try:
            return metadata.version(package)
        except metadata.PackageNotFoundError:
            return None

    root = Path(__file__).resolve().parents[1]
    commit = dirty = None
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        if commit:
            dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                        capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):  # no git here: the versions still say what ran
        pass
    return {
        "rp_torchrl": version("rp_torchrl"), "git_commit": commit, "git_dirty": dirty,
        "python": platform.python_version(), "torch": torch.__version__, "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__, "device": str(ctx.device), "threads": torch.get_num_threads(),
        "seed": ctx.seed, "algo": str(cfg.algo.name), "inference": str(cfg.inference.get("_target_", "")),
        "platform": platform.platform(), "cpu_cores": os.cpu_count(),
    }


def save_outputs(ctx: RunContext, name: str, results: ProtocolResults, extra: dict | None = None,
                 cfg: DictConfig | None = None) -> dict:
    """results.npz, summary.json, PNG figures (also sent to TensorBoard as images), then the resolved
    config (``run_config.yaml``, last: its presence marks a finished run)."""
    if extra:
        results.meta.update(extra)
    results.save(ctx.output_dir)
    figures = save_run_figures(results, ctx.output_dir / "figures", name)
    # TensorBoard takes the figures as images; loggers without images (CSV) keep the PNG files only
    if ctx.logger is not None and hasattr(getattr(ctx.logger, "experiment", None), "add_image"):
        import matplotlib.image as mpimg

        for key, path in figures.items():
            image = mpimg.imread(path)[..., :3]
            ctx.logger.experiment.add_image(f"figures/{key}", image, dataformats="HWC")
    summary = json.loads((ctx.output_dir / "summary.json").read_text())
    if cfg is not None:
        atomic_write_bytes(ctx.output_dir / "run.json", json.dumps(provenance(cfg, ctx), indent=2).encode())
        atomic_write_bytes(ctx.output_dir / RUN_CONFIG, resolved_config(cfg).encode())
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


class ConfigError(SystemExit):
    """A bad config, reported as one paragraph on stderr (no traceback), exit status 2, before any work."""


@contextmanager
def refuse_bad_config():
    """Turn the ValueError of a bad field (raised directly or inside a Hydra ``instantiate``) into a
    :class:`ConfigError`: the user sees the field, its allowed values and what was given, not a traceback."""
    try:
        yield
    except (ValueError, TypeError, InstantiationException) as error:
        cause = error
        while isinstance(cause, InstantiationException) and cause.__cause__ is not None:
            cause = cause.__cause__
        message = str(cause).strip().splitlines()
        print(f"config error: {' '.join(line.strip() for line in message)}", file=sys.stderr, flush=True)
        raise ConfigError(2) from None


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
    log.info("run folder %s, device %s, seed %d; the resolved config:\n%s", output_dir, device, cfg.seed,
             resolved_config(cfg).rstrip())
    return RunContext(output_dir=output_dir, device=device, seed=cfg.seed, cache_dir=cache_dir, logger=logger,
                      progress=bool(cfg.progress))
