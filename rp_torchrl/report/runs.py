"""Finding the runs of a sweep: their folders, the jobs that left no result, loading and labelling each
run, and merging the shards of one protocol (``eval.shard``) into one run.

A run folder is any folder under the sweep holding ``results.npz`` (written by :meth:`ProtocolResults.save`)
and ``.hydra/config.yaml`` (written by Hydra).
"""

from __future__ import annotations

import json

import logging
import re
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from omegaconf import OmegaConf

from ..evaluation.results import ProtocolResults, merge_shards
from .labels import override_key, run_name, unique_labels

log = logging.getLogger(__name__)

RESULTS_FILE = "results.npz"
HYDRA_CONFIG = Path(".hydra") / "config.yaml"
HYDRA_RUNTIME = Path(".hydra") / "hydra.yaml"
SHARD_KEY = "eval.shard"
_LOG_TIME = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})\]")


class NoRunsFound(FileNotFoundError):
    """The sweep folder holds no run folder.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as sweep:
        ...     try:
        ...         find_run_folders(sweep)  # an empty folder
        ...     except NoRunsFound as error:
        ...         print(isinstance(error, FileNotFoundError), str(error).startswith("no run folders under"))
        True True
    """


@dataclass
class SweepRun:
    """One run folder of a sweep: its label in the report, its results and what it was.

    Examples:
        A run of 2 test types x 2 runs x 3 episodes, saved in a sweep folder and read back:

        >>> import tempfile
        >>> import torch
        >>> types = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
        >>> results = ProtocolResults(types=types, totals=torch.ones(2, 2, 3, dtype=torch.float64),
        ...                           thetas=torch.zeros(2, 2, 3, 2, dtype=torch.float64),
        ...                           optimal=torch.full((2,), 2.0, dtype=torch.float64))
        >>> with tempfile.TemporaryDirectory() as sweep:
        ...     job = Path(sweep) / "0_rand"
        ...     results.save(job)
        ...     (job / HYDRA_CONFIG).parent.mkdir()
        ...     config = {"algo": {"name": "rand"}, "inference": {"_target_": "rp_torchrl.inference.RandomInference"}}
        ...     OmegaConf.save(config, job / HYDRA_CONFIG)  # what Hydra writes beside it
        ...     [run] = load_sweep(sweep)
        ...     print(run.folder.name, run.label, run.algo, run.inference, tuple(run.results.totals.shape))
        0_rand rand rand RandomInference (2, 2, 3)
        >>> run.results.regret.mean().item(), run.job_seconds, run.shards  # no log: no job time
        (1.0, None, [])
    """

    folder: Path
    label: str
    algo: str
    inference: str  # the inference config chosen (e.g. mce_irl, bayes), else its class name
    results: ProtocolResults
    job_seconds: float | None = None  # first to last line of the run's log (training + test phase)
    overrides: tuple[str, ...] = ()
    shards: list[Path] = field(default_factory=list)  # the shard folders merged into this run (eval.shard)
    missing_shards: list[str] = field(default_factory=list)  # "I/N" of the shards not found


def _natural_key(folder: Path, root: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(folder.relative_to(root)))]


def find_run_folders(sweep: str | Path) -> list[Path]:
    """Every folder under ``sweep`` (``sweep`` itself included) holding results.npz and .hydra/config.yaml,
    in natural order of their paths (job 2 before job 10)."""
    sweep = Path(sweep)
    if not sweep.is_dir():
        raise NoRunsFound(f"{sweep} is not a folder (expected a train.py sweep folder, e.g. outputs/multirun/<time>)")
    candidates = [p.parent for p in sweep.rglob(RESULTS_FILE)]
    found = sorted((p for p in candidates if (p / HYDRA_CONFIG).is_file()), key=lambda p: _natural_key(p, sweep))
    if not found:
        without_config = len(candidates)
        hint = (f"; {without_config} {RESULTS_FILE} found without {HYDRA_CONFIG} beside it" if without_config
                else "")
        raise NoRunsFound(f"no run folders under {sweep}: looked for folders holding both {RESULTS_FILE} and "
                          f"{HYDRA_CONFIG} (what `python train.py` or `python train.py -m` leaves){hint}")
    return found


def latest_sweep(start: str | Path | None = None, sweeps: str = "outputs/multirun") -> Path:
    """The newest sweep folder (by its time-stamped name) under ``sweeps``, looked for in ``start``
    (default: the working folder) and its parents, so a notebook in notebooks/ finds the repo's."""
    start = Path(start or Path.cwd()).resolve()
    for folder in (start, *start.parents):
        candidates = sorted(p for p in (folder / sweeps).glob("*") if p.is_dir())
        if candidates:
            return candidates[-1]
    raise NoRunsFound(f"no sweep folder under {sweeps}/ in {start} or its parents: run a sweep first "
                      "(python train.py -m algo=...) or name one (RP_SWEEP_DIR=outputs/multirun/<time>)")


def incomplete_jobs(sweep: str | Path) -> list[str]:
    """The job folders of a sweep without a result (they have ``.hydra/config.yaml`` but no ``results.npz``),
    one line each: the folder, the error a failed job recorded (``failed.json``) or, for a job that was
    killed or is still running, that it recorded none, and the last line of its log."""
    sweep = Path(sweep)
    problems = []
    for config in sorted(sweep.rglob(str(HYDRA_CONFIG)), key=lambda p: _natural_key(p.parent.parent, sweep)):
        folder = config.parent.parent
        if (folder / RESULTS_FILE).is_file():
            continue
        failed = folder / "failed.json"  # written by the job itself when it failed (rp_torchrl.run.sweep_job)
        try:
            error = json.loads(failed.read_text())["error"] if failed.is_file() else None
        except (OSError, ValueError, KeyError, TypeError):
            error = "failed.json unreadable"
        reason = (f"failed: {error}" if error is not None
                  else f"no {RESULTS_FILE} and no recorded failure (killed, or still running)")
        problems.append(_problem(folder, sweep, reason))
    return problems


def _problem(folder: Path, sweep: Path, reason: str) -> str:
    tail = ""
    for log_file in sorted(folder.glob("*.log")):
        lines = [line for line in log_file.read_text(errors="replace").splitlines() if line.strip()]
        tail = lines[-1][-200:] if lines else tail
    name = str(folder.relative_to(sweep)) if folder != sweep else folder.name
    return f"{name}: {reason}" + (f" (its log ends: {tail})" if tail else "")


def load_sweep(sweep: str | Path, problems: list[str] | None = None) -> list[SweepRun]:
    """The runs of a sweep, loaded, merged where sharded and labelled (labels are unique). A run whose
    results.npz cannot be read is skipped with a warning naming its folder, and listed in ``problems``
    where a list is given."""
    sweep = Path(sweep)
    loaded = []
    for folder in find_run_folders(sweep):
        try:
            loaded.append(_load_run(folder))
        except Exception as error:  # a truncated zip, a missing array, a broken config: skip the run, say so
            reason = f"unreadable {RESULTS_FILE} ({type(error).__name__}: {error})"
            log.warning("skipping %s: %s", folder, reason)
            if problems is not None:
                problems.append(_problem(folder, sweep, reason))
    if not loaded:
        raise NoRunsFound(f"no readable run under {sweep}: every {RESULTS_FILE} failed to load")
    runs = merge_sharded_runs(loaded)
    labels = unique_labels([run.label for run in runs], [run.overrides for run in runs],
                           [str(run.folder.relative_to(sweep)) for run in runs])
    for run, label in zip(runs, labels):
        run.label = label
    return runs


def _load_run(folder: Path) -> SweepRun:
    config = OmegaConf.load(folder / HYDRA_CONFIG)
    runtime = OmegaConf.load(folder / HYDRA_RUNTIME) if (folder / HYDRA_RUNTIME).is_file() else OmegaConf.create()
    name = run_name(folder, config, runtime)
    return SweepRun(folder=folder, label=name.label, algo=name.algo, inference=name.inference,
                    results=ProtocolResults.load(folder), job_seconds=_job_seconds(folder), overrides=name.overrides)


def _job_seconds(folder: Path) -> float | None:
    """Seconds from the first to the last time-stamped line of the run's Hydra log (training and test
    phase both), or None where there is no such log (another job_logging format, a copied folder)."""
    stamps = []
    for log_file in folder.glob("*.log"):
        for line in log_file.read_text(errors="replace").splitlines():
            match = _LOG_TIME.match(line)
            if match:
                stamps.append(datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f"))
    return (max(stamps) - min(stamps)).total_seconds() if len(stamps) >= 2 else None


def _without_shard(overrides: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(o for o in overrides if override_key(o) != SHARD_KEY)


def merge_sharded_runs(runs: list[SweepRun]) -> list[SweepRun]:
    """Runs of one protocol split by ``eval.shard`` (same label and overrides but the shard) merged
    into one run each, in the place of its first shard; the shards not found are listed on it."""
    groups: dict[tuple, list[SweepRun]] = {}
    for run in runs:
        key = (run.label, _without_shard(run.overrides)) if run.results.shard else (id(run),)
        groups.setdefault(key, []).append(run)
    return [_merged(group) if group[0].results.shard else group[0] for group in groups.values()]


def _merged(shards: list[SweepRun]) -> SweepRun:
    first = shards[0]
    results, missing = merge_shards([run.results for run in shards])
    seconds = [run.job_seconds for run in shards if run.job_seconds is not None]
    return SweepRun(folder=first.folder.parent, label=first.label, algo=first.algo, inference=first.inference,
                    results=results, job_seconds=sum(seconds) if seconds else None,
                    overrides=_without_shard(first.overrides), shards=[run.folder for run in shards],
                    missing_shards=missing)


def results_by_label(runs: list[SweepRun]) -> dict[str, ProtocolResults]:
    """{label: results}, what the figure functions take."""
    return {run.label: run.results for run in runs}
