"""The report of a sweep: the paper's Figure 3, its heat maps and a table with bootstrap intervals.

    python -m rp_torchrl.report outputs/multirun/<time>            # -> outputs/multirun/<time>/report/
    python -m rp_torchrl.report <sweep> --out DIR --episodes 1 10 100 1000 --resamples 9999 --seed 0

A run folder is any folder under the sweep holding ``results.npz`` (written by
:meth:`ProtocolResults.save`) and ``.hydra/config.yaml`` (written by Hydra). Each run is labelled by
its ``algo.name``, plus its inference module when that is not the one the algo uses by default
(e.g. ``adaptpool_0.25 (bayes)``). The figures (PNG and PDF), ``report.md`` (tables) and ``report.json``
(the same numbers, for programs) go to ``--out``.

Statistics follow docs/game.md: over the R runs of each test type the mean, then over the test types the
average or the worst case (the minimum of the total reward, the maximum of the regret and of the
inference error). Their 95% intervals are percentile bootstrap intervals over runs: the R runs
are resampled with replacement, the same runs for every test type (a run index is one draw of
the whole protocol), and the statistic is recomputed on each resample.

Modules, in the order the report is made:

* :mod:`.runs`: finding the run folders and the jobs that left none, loading, merging shards;
  :mod:`.labels`: each run's label.
* :mod:`.statistics`: the bootstrap over runs and :class:`Estimate`; :mod:`.summary`: the table's
  numbers per run and the notes of a sweep.
* :mod:`.figures`: the figures with their bootstrap bands (drawn by :mod:`rp_torchrl.evaluation.figures`).
* :mod:`.writing`: report.md, report.json, :func:`write_report` and the command line (:func:`main`).
"""

from ..evaluation.figures import curve_figure, heatmap_figure
from .figures import (BAND_POINTS, BAND_RESAMPLES, CURVES, HEATMAPS, band_episodes, curve_bands, curve_figures,
                      heatmap_figures, save_figures)
from .labels import COMPOSE_ERRORS, RunName, run_name, unique_labels
from .runs import (NoRunsFound, SweepRun, find_run_folders, incomplete_jobs, latest_sweep, load_sweep,
                   merge_sharded_runs, results_by_label)
from .statistics import (DEFAULT_CONFIDENCE, DEFAULT_RESAMPLES, MEAN_REGRET, REDUCTIONS, STATISTICS, Estimate,
                         Statistic, bootstrap_curves, bootstrap_over_runs, bootstrap_run_means)
from .summary import RunSummary, SweepSummary, reported_episodes, summarize, summarize_run
from .writing import episode_tables, main, report_json, report_markdown, runs_table, write_report

__all__ = ["BAND_POINTS", "BAND_RESAMPLES", "COMPOSE_ERRORS", "CURVES", "DEFAULT_CONFIDENCE", "DEFAULT_RESAMPLES",
           "Estimate", "HEATMAPS", "MEAN_REGRET", "NoRunsFound", "REDUCTIONS", "RunName", "RunSummary", "STATISTICS",
           "Statistic", "SweepRun", "SweepSummary", "band_episodes", "bootstrap_curves", "bootstrap_over_runs",
           "bootstrap_run_means", "curve_bands", "curve_figure", "curve_figures", "episode_tables",
           "find_run_folders", "heatmap_figure", "heatmap_figures", "incomplete_jobs", "latest_sweep", "load_sweep",
           "main", "merge_sharded_runs", "report_json", "report_markdown", "reported_episodes", "results_by_label",
           "run_name", "runs_table", "save_figures", "summarize", "summarize_run", "unique_labels", "write_report"]
