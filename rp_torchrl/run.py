"""What one run of ``train.py`` shares across its parts: folders, device, seed, logging, outputs."""

from __future__ import annotations

import functools
import importlib.util
import json
import logging
import os
import sys
import tempfile
import traceback
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
import yaml
from hydra.errors import InstantiationException
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf
from tqdm.contrib.logging import logging_redirect_tqdm

from .evaluation.figures import save_run_figures
from .evaluation.results import ProtocolResults
from .files import atomic_write_bytes
from .game.partners import PartnerModel
from .game.spec import grid_points_per_side
from .game.tables import show_progress_bars
from .stop import Interrupted, StopRequest

log = logging.getLogger("rp_torchrl")


class _NoBar:
    def update(self, n=1):
        pass

    def close(self):
        pass


@dataclass
class RunContext:
    """Folders, device, seed and loggers of a run; passed to every training procedure.

    Examples:
        >>> import tempfile
        >>> from torchrl.record.loggers import CSVLogger
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     logger = CSVLogger(exp_name="demo", log_dir=folder)
        ...     ctx = RunContext(output_dir=Path(folder), seed=1, logger=logger, progress=False)
        ...     ctx.log({"eval/regret_avg": 1.5}, step=1)  # to the logger's files
        ...     ctx.progress_bar(10, "test phase").update()  # progress=False: a bar that shows nothing
        ...     ctx.close()
        ...     print(ctx.test_phase_file.name, sorted(p.name for p in Path(folder).rglob("*.csv")))
        test_phase.pt ['regret_avg.csv']
    """

    output_dir: Path
    device: torch.device = torch.device("cpu")
    seed: int = 0
    cache_dir: Path | None = None
    logger: Any = None  # a torchrl.record.loggers.Logger, or None
    progress: bool = True
    resume: bool = False  # continue the killed run whose checkpoints lie in output_dir
    stop: StopRequest = field(default_factory=StopRequest)  # set by SIGTERM / SIGINT within resumable()
    # the resolved config, written to run_started.yaml by resumable() once its signal handler is in place
    # (the file says the run can be stopped and resumed; None: a resumed run, whose file is there already)
    started_config: str | None = None
    _bars: list = field(default_factory=list)

    @property
    def test_phase_file(self) -> Path:
        """Where the test phase keeps its state between blocks of episodes."""
        return self.output_dir / TEST_PHASE_FILE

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

    def close_bars(self) -> None:
        """Close the bars still shown (before the run's last log lines)."""
        for bar in self._bars:
            bar.close()
        self._bars.clear()

    def close(self) -> None:
        self.close_bars()
        experiment = getattr(self.logger, "experiment", None)
        # TensorBoard's writer has flush and close, a W&B run finish; TorchRL's CSV experiment none
        for method in ("flush", "close", "finish"):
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
STARTED_CONFIG = "run_started.yaml"  # the resolved config of a run, written when it starts
CHECKPOINT_FILE = "checkpoint.pt"  # AdaptDQN's trainer
TEST_PHASE_FILE = "test_phase.pt"  # the test phase's totals so far
RESULT_NEUTRAL = ("progress", "threads", "rerun", "resume")  # config keys that change no result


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


def _result_config(cfg: DictConfig | dict) -> dict:
    """The resolved config without the keys that change no result (flattened to dotted keys)."""
    tree = cfg if isinstance(cfg, dict) else OmegaConf.to_container(cfg, resolve=True)
    return {k: v for k, v in flat_hparams(OmegaConf.create(tree)).items() if k.split(".")[0] not in RESULT_NEUTRAL}


def check_resume(cfg: DictConfig) -> bool:
    """Whether this run continues a killed run in its folder (``resume=true``), checked before any work.

    A run records its resolved config when it starts (``run_started.yaml``). ``resume=true`` needs that
    record and the same config (the keys that differ are named); a single run with nothing to resume is
    refused, a sweep's job with nothing to resume starts (the jobs a killed sweep never began).
    Without ``resume``, a folder that holds a killed run is started afresh, with a warning."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    folder = Path(HydraConfig.get().runtime.output_dir)
    started = folder / STARTED_CONFIG
    killed = started.is_file() and not (folder / RUN_CONFIG).is_file()
    if not cfg.get("resume", False):
        if killed and ((folder / CHECKPOINT_FILE).is_file() or (folder / TEST_PHASE_FILE).is_file()):
            log.warning("%s holds a run that did not finish: starting afresh (resume=true would continue it)", folder)
        return False
    if not started.is_file():
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            log.warning("resume=true: nothing to resume in %s (no run started there): starting it", folder)
            return False
        raise ValueError(f"resume=true: nothing to resume in {folder} (no run was started there); give the killed "
                         "run's folder with hydra.run.dir=<folder> (a sweep's: -m ... hydra.sweep.dir=<folder>), "
                         "or run without resume=true")
    try:
        before = _result_config(OmegaConf.to_container(OmegaConf.load(started)))
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"resume=true: {started} cannot be read ({error}); run without resume=true") from None
    now = _result_config(cfg)
    differ = sorted(k for k in before.keys() | now.keys() if before.get(k) != now.get(k))
    if differ:
        shown = "; ".join(f"{k}: {before.get(k)!r} then, {now.get(k)!r} now" for k in differ[:8])
        raise ValueError(f"resume=true: the run in {folder} was started with another config ({shown}); resume with "
                         "the same overrides, or run without resume=true")
    return True


@contextmanager
def resumable(ctx: RunContext):
    """The run's work: SIGTERM and SIGINT stop it at its next checkpoint (see :mod:`rp_torchrl.stop`), and
    the run then ends with one line that says how to continue it, exit status 128 + the signal's number;
    log lines are written above the progress bars, not into them."""
    # log lines go through tqdm.write while bars are shown, so they do not glue onto a bar
    redirect = logging_redirect_tqdm(loggers=[logging.getLogger()]) if ctx.progress else nullcontext()
    if ctx.progress:  # a bar for every table build (best responses, J / G tables, regret picks)
        show_progress_bars(lambda desc, total: ctx.progress_bar(total, desc))
    with ctx.stop.installed(), redirect:
        if ctx.started_config is not None:  # after the handler: a SIGTERM from now on stops at a checkpoint
            atomic_write_bytes(ctx.output_dir / STARTED_CONFIG, ctx.started_config.encode())
        try:
            yield
        except Interrupted as stop:
            ctx.close()
            print(f"{stop}. Continue it with the same command and resume=true "
                  f"(its folder: {ctx.output_dir})", file=sys.stderr, flush=True)
            raise SystemExit(stop.exit_status) from None
        finally:
            show_progress_bars(None)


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


def save_outputs(ctx: RunContext, name: str, results: ProtocolResults, *, extra: dict | None = None,
                 cfg: DictConfig | None = None) -> dict:
    """results.npz, summary.json, PNG and PDF figures (the PNGs also sent to TensorBoard as images), then the resolved
    config (``run_config.yaml``, last: its presence marks a finished run)."""
    ctx.close_bars()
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
        log_hparams_with_metrics(ctx, flat_hparams(cfg), results)
        atomic_write_bytes(ctx.output_dir / "run.json", json.dumps(provenance(cfg, ctx), indent=2).encode())
        atomic_write_bytes(ctx.output_dir / RUN_CONFIG, resolved_config(cfg).encode())
    log.info("summary: %s", json.dumps(summary["at_episode"], indent=None))
    return summary


def log_hparams_with_metrics(ctx: RunContext, hparams: dict[str, Any], results: ProtocolResults) -> None:
    """The run's config as TensorBoard hparams, with the regret, reward and inference error at the last
    scored episode as its metrics (``final/...``), in the run's own folder: TensorBoard's HParams tab then
    sorts the runs of a sweep by them. TensorBoard only (other loggers have no hparams with metrics)."""
    add_hparams = getattr(getattr(ctx.logger, "experiment", None), "add_hparams", None)
    if add_hparams is None:
        return
    last = results.scored_episodes[-1]
    metrics = {f"final/{name}": float(curve[last - 1]) for name, curve in results.curves().items()}
    # run_name=".": the writer's own folder, not a sub-run of its own with no scalars
    add_hparams(hparams, metrics, run_name=".")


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
    """A bad config, reported as one paragraph on stderr (no traceback), exit status 2, before any work.

    Examples:
        >>> try:
        ...     with refuse_bad_config():  # a bad field's ValueError (the paragraph also goes to stderr)
        ...         grid_points_per_side(0.3, "algo.eps")
        ... except ConfigError as error:
        ...     print(error.code, "|", error.message)
        2 | config error: algo.eps must be a number in (0, 2] that divides 2, ... got 0.3
    """

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message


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
        message = "config error: " + " ".join(line.strip() for line in str(cause).strip().splitlines())
        print(message, file=sys.stderr, flush=True)
        raise ConfigError(message) from None


FAILED_FILE = "failed.json"  # a sweep job's error, written where the job failed


def sweep_job(task: Callable[[DictConfig], Any]) -> Callable[[DictConfig], Any]:
    """A sweep's job that fails (a bad config, an exception) records why in ``failed.json`` in its folder
    and returns, so that the launcher runs the sweep's other jobs (joblib would otherwise cancel them);
    :class:`FailedJobs` then ends the sweep with exit status 1 and lists the failed jobs. A single run
    fails as before; a signal (SIGTERM, Ctrl-C) stops a sweep's job and the sweep."""

    @functools.wraps(task)
    def job(cfg: DictConfig) -> Any:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        if HydraConfig.get().mode != RunMode.MULTIRUN:
            return task(cfg)
        folder = Path(HydraConfig.get().runtime.output_dir)
        (folder / FAILED_FILE).unlink(missing_ok=True)
        try:
            return task(cfg)
        except ConfigError as error:
            reason, detail = error.message, None
        except Exception as error:  # noqa: BLE001 - any failure of one job must not take the others down
            reason, detail = f"{type(error).__name__}: {error}", traceback.format_exc()
            log.error("the job in %s failed: %s", folder, reason, exc_info=True)
        folder.mkdir(parents=True, exist_ok=True)
        record = {"error": reason, "traceback": detail, "overrides": list(HydraConfig.get().overrides.task)}
        atomic_write_bytes(folder / FAILED_FILE, json.dumps(record, indent=2).encode())
        return None

    return job


class FailedJobs(Callback):
    """Hydra callback (``hydra.callbacks`` in conf/config.yaml): at the end of a sweep, list the jobs that
    recorded a failure (:func:`sweep_job`) and exit with status 1 if there are any.

    Examples:
        >>> with tempfile.TemporaryDirectory() as sweep:
        ...     config = OmegaConf.create({"hydra": {"sweep": {"dir": sweep}}})
        ...     print(FailedJobs().on_multirun_end(config))  # no job failed: the sweep ends as it is
        ...     job = Path(sweep) / "1_rand"
        ...     job.mkdir()
        ...     _ = (job / FAILED_FILE).write_text(json.dumps({"error": "config error: seed must be an integer"}))
        ...     try:
        ...         FailedJobs().on_multirun_end(config)  # lists the failed job on stderr
        ...     except SystemExit as exit:
        ...         print("exit status", exit.code)
        None
        exit status 1
    """

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        failed = sorted(Path(config.hydra.sweep.dir).rglob(FAILED_FILE))
        if not failed:
            return
        lines = [f"  {p.parent}: {json.loads(p.read_text())['error']}" for p in failed]
        print(f"{len(failed)} job(s) of the sweep failed (the others ran; run the sweep again to redo "
              "only these):\n" + "\n".join(lines), file=sys.stderr, flush=True)
        raise SystemExit(1)


LOGGER_BACKENDS = ("tensorboard", "csv", "wandb", "")


def check_writable_folder(folder: Path, key: str) -> None:
    """``folder`` is a folder this process can write to, or can be made in one: checked by making and
    removing a temporary file in it (or in its first existing parent), before any work."""
    parent = folder
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{key} must be a folder; got {str(folder)!r}, and {str(parent)!r} is a file")
    try:
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as error:
        raise ValueError(f"{key} must be a folder this user can write to; {str(parent)!r} is not writable "
                         f"({error.strerror}). Set {key}=<a folder of yours> (or RP_TORCHRL_CACHE)") from None


def check_config(cfg: DictConfig) -> torch.device:
    """The run-level fields (device, seed, logger) and the algo's own sizes, before any work."""
    device = check_device(cfg.device)
    if not isinstance(cfg.seed, int) or isinstance(cfg.seed, bool):
        raise ValueError(f"seed must be an integer; got {cfg.seed!r}")
    threads = cfg.get("threads", None)
    if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or threads < 1):
        raise ValueError(f"threads must be null or an integer >= 1; got {threads!r}")
    for key in ("progress", "rerun", "resume"):
        if not isinstance(cfg.get(key, False), bool):
            raise ValueError(f"{key} must be true or false; got {cfg.get(key)!r}")
    if cfg.cache_dir:
        check_writable_folder(Path(cfg.cache_dir).expanduser(), "cache_dir")
    if cfg.logger.backend == "wandb" and not isinstance(cfg.logger.get("offline", True), bool):
        raise ValueError(f"logger.offline must be true or false; got {cfg.logger.offline!r}")
    if cfg.logger.backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend must be one of {LOGGER_BACKENDS}; got {cfg.logger.backend!r}")
    if cfg.logger.backend == "wandb" and importlib.util.find_spec("wandb") is None:
        raise ValueError("logger=wandb needs the wandb package: pip install -e '.[wandb]' (offline runs need "
                         "no account), or choose logger=tensorboard | csv | none")
    if "eps" in cfg.algo:
        grid_points_per_side(cfg.algo.eps, "algo.eps")
    return device


def check_partner(partner, spec, protocol) -> None:
    """The partner model (``partner=``, docs/partners.md) against the game and the protocol, before any work:
    e.g. a replay file's sizes against ``eval.*``, a partner the protocol cannot score."""
    if not isinstance(partner, PartnerModel):
        raise TypeError(f"partner must build a PartnerModel (conf/partner/); got {type(partner).__name__}")
    partner.check(spec, mode=protocol.mode, grid_size=grid_points_per_side(protocol.type_step, "eval.type_step") ** 2,
                  runs=protocol.runs, episodes=protocol.episodes)


def make_logger(cfg: DictConfig, output_dir: Path):
    """TorchRL's logger of ``logger.backend`` in the run folder (None for logger=none). W&B runs offline
    unless ``logger.offline=false``: its files land in ``<run folder>/wandb``, and ``wandb sync`` uploads
    them later."""
    from torchrl.record.loggers import get_logger

    backend, name = cfg.logger.backend, str(cfg.algo.name)
    if not backend:
        return None
    if backend == "wandb":
        wandb_kwargs = {"offline": bool(cfg.logger.get("offline", True)),
                        "project": cfg.logger.get("project", "rp_torchrl"),
                        "config": OmegaConf.to_container(cfg, resolve=True)}
        return get_logger("wandb", logger_name=str(output_dir), experiment_name=name, wandb_kwargs=wandb_kwargs)
    return get_logger(backend, logger_name=str(output_dir / "tensorboard"), experiment_name=name)


def make_context(cfg: DictConfig) -> RunContext:
    """Check the run-level config, seed everything, open the logger in Hydra's run folder."""
    from hydra.core.hydra_config import HydraConfig

    device = check_config(cfg)
    resume = check_resume(cfg)
    if cfg.get("threads", None):
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    # Absolute paths: with several jobs in one process a relative log dir can lose events.
    output_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    logger = make_logger(cfg, output_dir)
    cache_dir = Path(cfg.cache_dir).expanduser() if cfg.cache_dir else None
    log.info("run folder %s, device %s, seed %d%s; the resolved config:\n%s", output_dir, device, cfg.seed,
             ", resuming the run there" if resume else "", resolved_config(cfg).rstrip())
    output_dir.mkdir(parents=True, exist_ok=True)
    return RunContext(output_dir=output_dir, device=device, seed=cfg.seed, cache_dir=cache_dir, logger=logger,
                      progress=bool(cfg.progress), resume=resume,
                      started_config=None if resume else resolved_config(cfg))
