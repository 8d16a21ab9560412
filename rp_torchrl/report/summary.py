"""What the report says about a sweep: every statistic of the table for each run, with its interval, and
notes on anything that makes the runs hard to compare."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..evaluation.results import CURVE_QUANTITIES, DEFAULT_REPORT_EPISODES, ProtocolResults
from .runs import SweepRun
from .statistics import DEFAULT_CONFIDENCE, DEFAULT_RESAMPLES, MEAN_REGRET, STATISTICS, Estimate, bootstrap_curves


def example_run() -> SweepRun:
    """A tiny run for the examples of this module: 2 types x 2 runs x 2 episodes of totals, optimum 3."""
    types = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
    totals = torch.tensor([[[1.0, 2.0], [3.0, 2.0]], [[0.0, 1.0], [2.0, 1.0]]], dtype=torch.float64)
    results = ProtocolResults(types=types, totals=totals, thetas=torch.zeros(2, 2, 2, 2, dtype=torch.float64),
                              optimal=torch.full((2,), 3.0, dtype=torch.float64))
    return SweepRun(folder=Path("sweep/0_rand"), label="rand", algo="rand", inference="random", results=results)


@dataclass
class RunSummary:
    """The table's numbers for one run: per reported episode {statistic key: Estimate}, and the
    regret against Oracle averaged over all (scored) episodes.

    Examples:
        >>> run = example_run()  # 2 types x 2 runs x 2 episodes, Oracle's total 3 everywhere
        >>> summary = summarize_run(run, episodes=[1, 10], n_resamples=99)
        >>> list(summary.at_episode)  # episode 10 lies beyond the run's 2: its last one is reported
        [1, 2]
        >>> summary.at_episode[2]["regret_avg"].point, summary.at_episode[2]["total_reward_worst"].point
        (1.5, 1.0)
        >>> summary.mean_regret.point
        1.5
    """

    run: SweepRun
    at_episode: dict[int, dict[str, Estimate]]
    mean_regret: Estimate


@dataclass
class SweepSummary:
    """What report.md and report.json say about a sweep.

    Examples:
        >>> run = example_run()  # 2 types x 2 runs x 2 episodes, Oracle's total 3 everywhere
        >>> summary = summarize([run], "sweep", episodes=[1], n_resamples=99, incomplete=["1_oracle: failed"])
        >>> summary.sweep, summary.episodes, len(summary.runs), summary.n_resamples
        (PosixPath('sweep'), [1, 2], 1, 99)
        >>> summary.notes[0]
        '1 job(s) of the sweep left no readable result and are not in the report: 1_oracle: failed.'
    """

    sweep: Path
    episodes: list[int]  # every episode some run reports
    runs: list[RunSummary]
    n_resamples: int
    seed: int
    confidence: float
    notes: list[str] = field(default_factory=list)


def reported_episodes(results: ProtocolResults, episodes: Sequence[int] = DEFAULT_REPORT_EPISODES) -> list[int]:
    """The requested episodes that the run scored, and its last scored one (the heat maps' episode)."""
    return results.reported_episodes(episodes)


def values_at(results: ProtocolResults, episodes: Sequence[int]) -> dict[str, np.ndarray]:
    """{quantity: (K, R, P) per-run values} of CURVE_QUANTITIES at the given (1-based) episodes."""
    index = np.asarray(episodes, dtype=np.intp) - 1
    return {q: results.per_run(q).numpy()[:, :, index] for q in CURVE_QUANTITIES}


def summarize_run(run: SweepRun, episodes: Sequence[int] = DEFAULT_REPORT_EPISODES, *,
                  n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                  confidence: float = DEFAULT_CONFIDENCE) -> RunSummary:
    """Every statistic of the table for one run. Its two bootstraps share the seed, so they resample the
    same runs: one set of resamples for the whole row."""
    at = reported_episodes(run.results, episodes)
    bootstrap = {"n_resamples": n_resamples, "seed": seed, "confidence": confidence}
    curves = bootstrap_curves(values_at(run.results, at), **bootstrap)
    by_episode = {e: {s.key: curves[s.key][i] for s in STATISTICS} for i, e in enumerate(at)}
    # mean regret vs Oracle over all (scored) episodes: each run's mean over those, then as any curve
    scored = np.asarray(run.results.scored_episodes) - 1
    regret = run.results.regret.numpy()[:, :, scored].mean(-1, keepdims=True)  # (K, R, 1)
    mean_regret = bootstrap_curves({MEAN_REGRET.quantity: regret}, **bootstrap)[f"{MEAN_REGRET.quantity}_avg"][0]
    return RunSummary(run=run, at_episode=by_episode, mean_regret=mean_regret)


def protocol_name(results: ProtocolResults) -> str:
    """'types x runs x episodes (mode)'."""
    types, runs, episodes = results.totals.shape
    return f"{types} x {runs} x {episodes} ({results.mode})"


def summarize(runs: list[SweepRun], sweep: str | Path, episodes: Sequence[int] = DEFAULT_REPORT_EPISODES, *,
              n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0, confidence: float = DEFAULT_CONFIDENCE,
              incomplete: list[str] | None = None) -> SweepSummary:
    """The table's numbers for every run, and notes on anything that makes runs hard to compare
    (``incomplete``: the jobs that left no readable result, :func:`~.runs.incomplete_jobs`)."""
    summaries = [summarize_run(run, episodes, n_resamples=n_resamples, seed=seed, confidence=confidence)
                 for run in runs]
    all_episodes = sorted({e for s in summaries for e in s.at_episode})
    return SweepSummary(sweep=Path(sweep), episodes=all_episodes, runs=summaries, n_resamples=n_resamples,
                        seed=seed, confidence=confidence, notes=comparison_notes(runs, incomplete or []))


def comparison_notes(runs: list[SweepRun], incomplete: list[str]) -> list[str]:
    """Notes on what makes the runs hard to compare: missing jobs, different protocols, single runs,
    subsets of scored episodes, merged and missing shards."""
    notes = []
    if incomplete:
        notes.append(f"{len(incomplete)} job(s) of the sweep left no readable result and are not in the report: "
                     + "; ".join(incomplete) + ".")
    protocols = {protocol_name(run.results) for run in runs}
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
    return notes
