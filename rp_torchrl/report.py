"""The report of a sweep: the paper's Figure 3, its heat maps and a table with bootstrap intervals.

    python -m rp_torchrl.report outputs/multirun/<time>            # -> outputs/multirun/<time>/report/
    python -m rp_torchrl.report <sweep> --out DIR --episodes 1 10 100 1000 --resamples 9999 --seed 0

A run folder is any folder under the sweep holding ``results.npz`` (written by
:meth:`ProtocolResults.save`) and ``.hydra/config.yaml`` (written by Hydra). Each run is labelled by
its ``algo.name``, plus its inference module when that is not the one the algo uses by default
(e.g. ``adaptpool_0.25 (bayes)``). The figures, ``report.md`` (tables) and ``report.json`` (the same
numbers, for programs) go to ``--out``.

Statistics follow docs/game.md: over the R runs of each test type the mean, then over the test types the
average or the worst case (the minimum of the total reward, the maximum of the regret and of the
inference error). Their 95% intervals are percentile bootstrap intervals over runs: the R runs
are resampled with replacement, the same runs for every test type (a run index is one draw of
the whole protocol), and the statistic is recomputed on each resample.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from dataclasses import dataclass, field
from datetime import datetime
from functools import lru_cache
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

# figures first: it picks matplotlib's file-only backend before pyplot is imported
from .evaluation.figures import curve_figure, heatmap_figure, plt
from .evaluation.results import DEFAULT_REPORT_EPISODES, ProtocolResults, merge_shards
from .files import atomic_write_bytes

log = logging.getLogger("rp_torchrl.report")

__all__ = ["CURVES", "DEFAULT_CONFIDENCE", "DEFAULT_RESAMPLES", "Estimate", "HEATMAPS", "NoRunsFound", "RunSummary",
           "STATISTICS", "SweepRun", "SweepSummary", "bootstrap_over_runs", "curve_figure", "curve_figures",
           "episode_tables", "find_run_folders", "heatmap_figure", "heatmap_figures", "incomplete_jobs", "latest_sweep",
           "load_sweep",
           "main", "merge_sharded_runs", "report_json", "report_markdown", "reported_episodes", "results_by_label",
           "runs_table",
           "save_figures", "summarize", "summarize_run", "write_report"]

RESULTS_FILE = "results.npz"
HYDRA_CONFIG = Path(".hydra") / "config.yaml"
HYDRA_RUNTIME = Path(".hydra") / "hydra.yaml"
DEFAULT_CONFIDENCE = 0.95
DEFAULT_RESAMPLES = 9999  # scipy.stats.bootstrap's own default
CURVES = ("total_reward", "regret", "inference_error")  # Figure 3 (a), (b) and (c); one PNG each
HEATMAPS = tuple(f"heatmap_{what}" for what in CURVES)  # at the last scored episode

# Reductions over test types, in the order bootstrap_over_runs returns them.
REDUCTIONS = ("min", "mean", "max")


@dataclass(frozen=True)
class Statistic:
    """One number of the table: ``quantity`` (K, R, E) -> run-mean -> ``over_types`` reduction."""

    key: str  # as in ProtocolResults.curves()
    quantity: str
    over_types: str
    heading: str
    decimals: int


STATISTICS = (
    Statistic("total_reward_worst", "total_reward", "min", "worst-case total reward", 2),
    Statistic("total_reward_avg", "total_reward", "mean", "average total reward", 2),
    Statistic("regret_worst", "regret", "max", "worst-case regret", 2),
    Statistic("regret_avg", "regret", "mean", "average regret", 2),
    Statistic("inference_error_avg", "inference_error", "mean", "inference error (average)", 3),
    Statistic("inference_error_worst", "inference_error", "max", "inference error (worst case)", 3),
)
MEAN_REGRET = Statistic("mean_regret", "regret", "mean", "mean regret vs Oracle (all scored episodes)", 2)


class NoRunsFound(FileNotFoundError):
    """The sweep folder holds no run folder."""


# --------------------------------------------------------------------------------------------- finding runs


@dataclass
class SweepRun:
    """One run folder of a sweep: its label in the report, its results and what it was."""

    folder: Path
    label: str
    algo: str
    inference: str  # the inference config chosen (e.g. mce_irl, bayes), else its class name
    results: ProtocolResults
    job_seconds: float | None = None  # first to last line of the run's log (training + test phase)
    overrides: tuple[str, ...] = ()
    shards: list[Path] = field(default_factory=list)  # the shard folders merged into this run (eval.shard)
    missing_shards: list[str] = field(default_factory=list)  # "I/N" of the shards not found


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


def _natural_key(folder: Path, root: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(folder.relative_to(root)))]


def incomplete_jobs(sweep: str | Path) -> list[str]:
    """The job folders of a sweep without a result: a failed, killed or unfinished job has its
    ``.hydra/config.yaml`` but no ``results.npz``. One line each: the folder and the last line of its log."""
    sweep = Path(sweep)
    problems = []
    for config in sorted(sweep.rglob(str(HYDRA_CONFIG)), key=lambda p: _natural_key(p.parent.parent, sweep)):
        folder = config.parent.parent
        if not (folder / RESULTS_FILE).is_file():
            problems.append(_problem(folder, sweep, f"no {RESULTS_FILE}"))
    return problems


def _problem(folder: Path, sweep: Path, reason: str) -> str:
    tail = ""
    for log_file in sorted(folder.glob("*.log")):
        lines = [line for line in log_file.read_text(errors="replace").splitlines() if line.strip()]
        tail = lines[-1][-200:] if lines else tail
    name = str(folder.relative_to(sweep)) if folder != sweep else folder.name
    return f"{name}: {reason}" + (f" (its log ends: {tail})" if tail else "")


def load_sweep(sweep: str | Path, problems: list[str] | None = None) -> list[SweepRun]:
    """The runs of a sweep, loaded and labelled (labels are unique: see :func:`_unique_labels`). A run
    whose results.npz cannot be read is skipped with a warning naming its folder, and listed in
    ``problems`` where a list is given."""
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
    for run, label in zip(runs, _unique_labels(runs, Path(sweep))):
        run.label = label
    return runs


SHARD_KEY = "eval.shard"


def _without_shard(overrides: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(o for o in overrides if o.split("=", 1)[0].lstrip("+~") != SHARD_KEY)


def merge_sharded_runs(runs: list[SweepRun]) -> list[SweepRun]:
    """Runs of one protocol split by ``eval.shard`` (same label and overrides but the shard) merged
    into one run each, in the place of its first shard; the shards not found are listed on it."""
    groups: dict[tuple, list[SweepRun]] = {}
    for run in runs:
        key = (run.label, _without_shard(run.overrides)) if run.results.shard else (id(run),)
        groups.setdefault(key, []).append(run)
    merged = []
    for group in groups.values():
        first = group[0]
        if not first.results.shard:
            merged.append(first)
            continue
        results, missing = merge_shards([run.results for run in group])
        seconds = [run.job_seconds for run in group if run.job_seconds is not None]
        merged.append(SweepRun(folder=first.folder.parent, label=first.label, algo=first.algo, inference=first.inference,
                               results=results, job_seconds=sum(seconds) if seconds else None,
                               overrides=_without_shard(first.overrides), shards=[run.folder for run in group],
                               missing_shards=missing))
    return merged


def results_by_label(runs: list[SweepRun]) -> dict[str, ProtocolResults]:
    """{label: results}, what the figure functions take."""
    return {run.label: run.results for run in runs}


def _load_run(folder: Path) -> SweepRun:
    config = OmegaConf.load(folder / HYDRA_CONFIG)
    # Resolve only what is read: algo.name interpolates (adaptpool_${.eps}), other keys may need env vars.
    algo = str(OmegaConf.select(config, "algo.name", default=folder.name))
    inference_target = OmegaConf.select(config, "inference._target_", default=None)
    runtime = OmegaConf.load(folder / HYDRA_RUNTIME) if (folder / HYDRA_RUNTIME).is_file() else OmegaConf.create()
    choices = OmegaConf.select(runtime, "hydra.runtime.choices", default=None) or {}
    overrides = tuple(OmegaConf.select(runtime, "hydra.overrides.task", default=None) or ())
    inference_name = choices.get("inference") or (inference_target or "none").rsplit(".", 1)[-1]
    label = algo
    if _inference_is_unusual(runtime, choices.get("algo"), inference_target, overrides):
        label = f"{algo} ({inference_name})"
    return SweepRun(folder=folder, label=label, algo=algo, inference=str(inference_name),
                    results=ProtocolResults.load(folder), job_seconds=_job_seconds(folder), overrides=overrides)


def _inference_is_unusual(runtime, algo_choice: str | None, inference_target: str | None,
                          overrides: tuple[str, ...]) -> bool:
    """Whether the run's inference module differs from the one its algo config selects by default.

    The default is found by composing the run's own config (its config folder, as Hydra recorded it)
    with only ``algo=<choice>``; where that is not possible (folder moved, config broken), a run
    counts as unusual when its command line chose the inference."""
    usual = None
    if algo_choice:
        sources = OmegaConf.select(runtime, "hydra.runtime.config_sources", default=[]) or []
        main_dirs = [s.path for s in sources if s.provider == "main" and s.schema == "file"]
        config_name = OmegaConf.select(runtime, "hydra.job.config_name", default="config")
        if main_dirs and Path(main_dirs[0]).is_dir():
            usual = _usual_inference_target(str(Path(main_dirs[0]).resolve()), config_name, algo_choice)
    if usual is not None:
        return inference_target != usual
    return any(o.split("=", 1)[0].lstrip("+~") == "inference" for o in overrides)


@lru_cache(maxsize=None)
def _usual_inference_target(config_dir: str, config_name: str, algo_choice: str) -> str | None:
    """``inference._target_`` of ``config_name`` composed with ``algo=<algo_choice>``, or None."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():  # inside a Hydra app: composing again would clash
        return None
    try:
        with initialize_config_dir(config_dir=config_dir, version_base="1.3", job_name="report"):
            composed = compose(config_name=config_name, overrides=[f"algo={algo_choice}"])
        return OmegaConf.select(composed, "inference._target_", default=None)
    except Exception as error:  # a user's config can fail to compose in many ways; the fallback is safe
        log.warning("could not compose %s/%s with algo=%s (%s); labelling by the command line instead",
                    config_dir, config_name, algo_choice, error)
        return None


def _unique_labels(runs: list[SweepRun], sweep: Path) -> list[str]:
    """Labels, made unique where runs share one: by the overrides that tell them apart (``[seed=1]``),
    else by their folder."""
    labels = [run.label for run in runs]
    for label in set(labels):
        same = [i for i, other in enumerate(labels) if other == label]
        if len(same) < 2:
            continue
        common = set.intersection(*(set(runs[i].overrides) for i in same))
        for i in same:
            distinct = [o for o in runs[i].overrides if o not in common]
            labels[i] = f"{label} [{', '.join(distinct) or runs[i].folder.relative_to(sweep)}]"
    if len(set(labels)) < len(labels):  # overrides alone did not separate them: fall back to folders
        labels = [f"{run.label} [{run.folder.relative_to(sweep)}]" for run in runs]
    return labels


_LOG_TIME = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})\]")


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


# --------------------------------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its confidence interval (NaN where one run leaves nothing to resample)."""

    point: float
    low: float
    high: float

    def format(self, decimals: int) -> str:
        """'point [low, high]', or 'point' alone where there is no interval."""
        def number(x: float) -> str:
            return f"{round(x, decimals) + 0.0:.{decimals}f}"  # + 0.0: Oracle's rounding noise is not "-0.00"

        if np.isnan(self.low):
            return number(self.point)
        return f"{number(self.point)} [{number(self.low)}, {number(self.high)}]"

    def as_dict(self) -> dict[str, float | None]:
        """JSON-ready: an interval that does not exist (one run: nothing to resample) is null, not NaN,
        which strict JSON readers refuse."""
        return {"point": _number_or_none(self.point), "low": _number_or_none(self.low),
                "high": _number_or_none(self.high)}


def bootstrap_over_runs(blocks: np.ndarray, n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                        confidence: float = DEFAULT_CONFIDENCE) -> list[dict[str, Estimate]]:
    """For each block of per-run values (G, K, R): the run-mean, reduced over the K types by each of
    REDUCTIONS, with percentile bootstrap intervals; the R runs are resampled jointly for all types and
    blocks. Returns, per block, {reduction: Estimate}."""
    from scipy.stats import bootstrap

    blocks = np.asarray(blocks, dtype=np.float64)
    n_blocks, n_types, n_runs = blocks.shape
    per_run = blocks.transpose(2, 0, 1).reshape(n_runs, n_blocks * n_types)  # (R, G*K)

    def statistic(run_index: np.ndarray, axis: int = -1) -> np.ndarray:
        # Resampling the run indices (not the values) keeps each resample one set of runs for every
        # type; a resample's run-mean is then (how often each run was drawn) @ values / R.
        run_index = np.moveaxis(np.asarray(run_index), axis, -1).astype(np.intp)
        batch_shape = run_index.shape[:-1]
        flat = run_index.reshape(-1, n_runs)
        rows = len(flat)
        counts = np.bincount((np.arange(rows)[:, None] * n_runs + flat).ravel(), minlength=rows * n_runs)
        means = (counts.reshape(rows, n_runs).astype(np.float64) @ per_run / n_runs).reshape(rows, n_blocks, n_types)
        reduced = np.stack([getattr(means, r)(axis=-1) for r in REDUCTIONS], axis=-1)  # (rows, G, 3)
        return np.moveaxis(reduced.reshape(*batch_shape, n_blocks * len(REDUCTIONS)), -1, 0)

    runs = np.arange(n_runs)
    point = statistic(runs)
    if n_runs < 2:  # a single run: every resample is the same, an interval would claim certainty
        low = high = np.full_like(point, np.nan)
    else:
        # batch bounds the (resamples, G*K) matrix of resampled run-means to some 32 MB
        batch = max(1, 4_000_000 // (n_blocks * n_types))
        result = bootstrap((runs,), statistic, n_resamples=n_resamples, batch=batch, vectorized=True,
                           confidence_level=confidence, method="percentile", rng=np.random.default_rng(seed))
        low, high = result.confidence_interval.low, result.confidence_interval.high
    shaped = [np.asarray(a).reshape(n_blocks, len(REDUCTIONS)) for a in (point, low, high)]
    return [{r: Estimate(*(float(a[g, j]) for a in shaped)) for j, r in enumerate(REDUCTIONS)}
            for g in range(n_blocks)]


def _per_run_values(results: ProtocolResults, quantity: str) -> np.ndarray:
    """(K, R, E) of total_reward, regret or inference_error."""
    values = {"total_reward": results.totals, "regret": results.regret,
              "inference_error": results.inference_error}[quantity]
    return values.numpy()


@dataclass
class RunSummary:
    """The table's numbers for one run: per reported episode {statistic key: Estimate}, and the
    regret against Oracle averaged over all (scored) episodes."""

    run: SweepRun
    at_episode: dict[int, dict[str, Estimate]]
    mean_regret: Estimate


@dataclass
class SweepSummary:
    """What report.md and report.json say about a sweep."""

    sweep: Path
    episodes: list[int]  # every episode some run reports
    runs: list[RunSummary]
    n_resamples: int
    seed: int
    confidence: float
    notes: list[str] = field(default_factory=list)


def reported_episodes(results: ProtocolResults, episodes=DEFAULT_REPORT_EPISODES) -> list[int]:
    """The requested episodes that the run scored, and its last scored one (the heat maps' episode)."""
    return results.reported_episodes(episodes)


def summarize_run(run: SweepRun, episodes=DEFAULT_REPORT_EPISODES, n_resamples: int = DEFAULT_RESAMPLES,
                  seed: int = 0, confidence: float = DEFAULT_CONFIDENCE) -> RunSummary:
    """Every statistic of the table for one run, with one bootstrap over its runs."""
    at = reported_episodes(run.results, episodes)
    quantities = {q: _per_run_values(run.results, q) for q in CURVES}
    blocks = [quantities[q][:, :, e - 1] for e in at for q in CURVES]
    # mean regret vs Oracle over all (scored) episodes
    blocks.append(quantities["regret"][:, :, np.array(run.results.scored_episodes) - 1].mean(-1))
    estimates = bootstrap_over_runs(np.stack(blocks), n_resamples, seed, confidence)
    by_episode = {}
    for i, e in enumerate(at):
        per_quantity = dict(zip(CURVES, estimates[i * len(CURVES):(i + 1) * len(CURVES)]))
        by_episode[e] = {s.key: per_quantity[s.quantity][s.over_types] for s in STATISTICS}
    return RunSummary(run=run, at_episode=by_episode, mean_regret=estimates[-1][MEAN_REGRET.over_types])


def summarize(runs: list[SweepRun], sweep: str | Path, episodes=DEFAULT_REPORT_EPISODES,
              n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
              confidence: float = DEFAULT_CONFIDENCE, incomplete: list[str] | None = None) -> SweepSummary:
    """The table's numbers for every run, and notes on anything that makes runs hard to compare
    (``incomplete``: the jobs that left no readable result, :func:`incomplete_jobs`)."""
    summaries = [summarize_run(run, episodes, n_resamples, seed, confidence) for run in runs]
    notes = []
    if incomplete:
        notes.append(f"{len(incomplete)} job(s) of the sweep left no readable result and are not in the report: "
                     + "; ".join(incomplete) + ".")
    protocols = {_protocol(run.results) for run in runs}
    if len(protocols) > 1:
        notes.append("The runs do not share one protocol (types x runs x episodes, mode): "
                     + "; ".join(sorted(protocols)) + ". Compare them with care.")
    if any(run.results.totals.shape[1] < 2 for run in runs):
        notes.append("Runs with a single repetition have no confidence interval (nothing to resample).")
    partial = [f"{run.label} ({len(run.results.scored_episodes)} of {run.results.episodes})" for run in runs
               if len(run.results.scored_episodes) < run.results.episodes]
    if partial:
        notes.append("Runs that scored a subset of their episodes (eval.score_episodes): " + ", ".join(partial)
                     + ". Their curves pass through those episodes and their mean regret vs Oracle averages "
                     "them only, so it weighs early episodes more than a run that scored all.")
    for run in runs:
        if run.shards:
            note = f"{run.label}: merged from {len(run.shards)} shards (eval.shard)"
            if run.missing_shards:
                note += (f"; MISSING shards {', '.join(run.missing_shards)}: its figures cover "
                         f"{run.results.totals.shape[0]} of {run.results.grid_size} test types")
            notes.append(note + ".")
    all_episodes = sorted({e for s in summaries for e in s.at_episode})
    return SweepSummary(sweep=Path(sweep), episodes=all_episodes, runs=summaries, n_resamples=n_resamples,
                        seed=seed, confidence=confidence, notes=notes)


def _protocol(results: ProtocolResults) -> str:
    types, runs, episodes = results.totals.shape
    return f"{types} x {runs} x {episodes} ({results.mode})"


# --------------------------------------------------------------------------------------------- figures


def curve_figures(results: dict[str, ProtocolResults]) -> dict[str, plt.Figure]:
    """The paper's Figure 3: worst-case and average total reward, regret and inference error against
    episode, every algorithm on one plot; {name: figure} with names CURVES."""
    return {what: curve_figure(results, what) for what in CURVES}


def heatmap_figures(results: dict[str, ProtocolResults]) -> dict[str, plt.Figure]:
    """Heat maps over theta_test at each run's last scored episode, algorithms side by side; names HEATMAPS."""
    return {f"heatmap_{what}": heatmap_figure(results, what) for what in CURVES}


def save_figures(figures: dict[str, plt.Figure], out: str | Path, dpi: int = 110) -> dict[str, Path]:
    """Each figure as ``<out>/<name>.png`` (closed afterwards); returns {name: path}."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, fig in figures.items():
        paths[name] = out / f"{name}.png"
        fig.savefig(paths[name], dpi=dpi)
        plt.close(fig)
    return paths


# --------------------------------------------------------------------------------------------- tables


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _seconds(value: float | None) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.1f}"


def runs_table(summary: SweepSummary) -> str:
    """One row per run: folder, protocol, mean regret against Oracle, Oracle's G, wall times."""
    header = ["algorithm", "folder", "types x runs x episodes (mode)", MEAN_REGRET.heading, "Oracle's G (avg / worst)",
              "test phase (s)", "run (s)"]
    rows = []
    for s in summary.runs:
        res = s.run.results
        rows.append([s.run.label, str(s.run.folder.relative_to(summary.sweep)), _protocol(res),
                     s.mean_regret.format(MEAN_REGRET.decimals),
                     f"{float(res.optimal.mean()):.2f} / {float(res.optimal.min()):.2f}",
                     _seconds(res.wall_time), _seconds(s.run.job_seconds)])
    return _markdown_table(header, rows)


def episode_tables(summary: SweepSummary) -> str:
    """One table per reported episode: algorithms down, the STATISTICS across, each 'point [low, high]'."""
    parts = []
    for e in summary.episodes:
        rows = [[s.run.label] + [s.at_episode[e][st.key].format(st.decimals) if e in s.at_episode else "—"
                                 for st in STATISTICS] for s in summary.runs]
        parts.append(f"### Episode {e}\n\n" + _markdown_table(["algorithm"] + [st.heading for st in STATISTICS], rows))
    return "\n\n".join(parts)


def report_markdown(summary: SweepSummary, figures: dict[str, Path] | None = None) -> str:
    """The whole report.md: how the numbers were made, the figures (paths relative to report.md's
    folder), the runs table and the per-episode tables."""
    level = f"{summary.confidence:.0%}"
    parts = [
        f"# Sweep report: {summary.sweep}",
        f"{len(summary.runs)} runs. Over the runs of each test type the mean, then over the test types the "
        "average or the worst case (minimum total reward; maximum regret and inference error). Regret is "
        "Oracle's G (the best response to the true type) minus the total reward. "
        f"Brackets: {level} percentile bootstrap intervals over runs ({summary.n_resamples} resamples, seed "
        f"{summary.seed}): the runs are resampled with replacement, the same runs for every test type, and "
        "the statistic is recomputed. A worst case is a minimum (maximum) over types of noisy run-means, so "
        "its resamples lean to the worse side and its interval can sit beside the point estimate where types "
        "are close. `test phase` is the protocol's own timing; `run` spans the run's log (training included).",
    ]
    parts += [f"> {note}" for note in summary.notes]
    if figures:
        parts.append("## Figures")
        parts += [f"![{name}]({path.name})" for name, path in figures.items()]
    parts += ["## Runs", runs_table(summary), "## At episodes " + ", ".join(map(str, summary.episodes)),
              episode_tables(summary)]
    return "\n\n".join(parts) + "\n"


def _number_or_none(value) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def report_json(summary: SweepSummary) -> dict:
    """The report's numbers as plain data."""
    return {
        "sweep": str(summary.sweep), "confidence": summary.confidence, "resamples": summary.n_resamples,
        "seed": summary.seed, "episodes": summary.episodes, "notes": summary.notes,
        "runs": [{
            "label": s.run.label, "folder": str(s.run.folder), "algo": s.run.algo, "inference": s.run.inference,
            "mode": s.run.results.mode, "shape": list(s.run.results.totals.shape),
            "test_phase_s": _number_or_none(s.run.results.wall_time), "job_s": _number_or_none(s.run.job_seconds),
            "shards": [str(folder) for folder in s.run.shards], "missing_shards": s.run.missing_shards,
            "mean_regret": s.mean_regret.as_dict(),
            "at_episode": {str(e): {k: v.as_dict() for k, v in stats.items()} for e, stats in s.at_episode.items()},
        } for s in summary.runs],
    }


# --------------------------------------------------------------------------------------------- command line


def write_report(sweep: str | Path, out: str | Path | None = None, episodes=DEFAULT_REPORT_EPISODES,
                 n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                 confidence: float = DEFAULT_CONFIDENCE) -> Path:
    """Figures (PNG), report.md and report.json of a sweep into ``out`` (default <sweep>/report);
    returns the path of report.md."""
    sweep = Path(sweep)
    out = Path(out) if out is not None else sweep / "report"
    incomplete = incomplete_jobs(sweep)
    runs = load_sweep(sweep, incomplete)
    log.info("%d runs under %s: %s", len(runs), sweep, ", ".join(run.label for run in runs))
    results = results_by_label(runs)
    figures = save_figures({**curve_figures(results), **heatmap_figures(results)}, out)
    for problem in incomplete:
        log.warning("not in the report: %s", problem)
    summary = summarize(runs, sweep, episodes, n_resamples, seed, confidence, incomplete)
    atomic_write_bytes(out / "report.json", json.dumps(report_json(summary), indent=2, allow_nan=False).encode())
    path = out / "report.md"
    atomic_write_bytes(path, report_markdown(summary, figures).encode())
    return path


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {text}")
    return value


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m rp_torchrl.report", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, help="a sweep folder (outputs/multirun/<time>) or a single run folder")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: <sweep>/report)")
    parser.add_argument("--episodes", type=_positive_int, nargs="+", default=list(DEFAULT_REPORT_EPISODES),
                        help="episodes of the table (those each run scored; its last scored one is added)")
    parser.add_argument("--resamples", type=_positive_int, default=DEFAULT_RESAMPLES, help="bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        path = write_report(args.sweep, args.out, args.episodes, args.resamples, args.seed)
    except NoRunsFound as error:
        parser.error(str(error))
    print(path)
    return path


if __name__ == "__main__":
    main(sys.argv[1:])
