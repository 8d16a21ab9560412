"""Writing the report: report.md (tables), report.json (the same numbers, for programs), the figures,
and the command line."""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from pathlib import Path

from ..evaluation.figures import COLOUR_SCALES
from ..evaluation.results import DEFAULT_REPORT_EPISODES
from ..files import atomic_write_bytes
from .figures import BAND_POINTS, BAND_RESAMPLES, curve_bands, curve_figures, heatmap_figures, save_figures
from .runs import NoRunsFound, incomplete_jobs, load_sweep, results_by_label
from .statistics import DEFAULT_CONFIDENCE, DEFAULT_RESAMPLES, MEAN_REGRET, STATISTICS, number_or_none
from .summary import SweepSummary, protocol_name, summarize

log = logging.getLogger(__name__)

USAGE = """\
    python -m rp_torchrl.report outputs/multirun/<time>            # -> outputs/multirun/<time>/report/
    python -m rp_torchrl.report <sweep> --out DIR --episodes 1 10 100 1000 --resamples 9999 --seed 0
"""


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _seconds(value: float | None) -> str:
    return "—" if number_or_none(value) is None else f"{value:.1f}"


def runs_table(summary: SweepSummary) -> str:
    """One row per run: folder, protocol, mean regret against Oracle, Oracle's G, wall times."""
    header = ["algorithm", "folder", "types x runs x episodes (mode)", MEAN_REGRET.heading, "Oracle's G (avg / worst)",
              "test phase (s)", "run (s)"]
    rows = []
    for s in summary.runs:
        res = s.run.results
        rows.append([s.run.label, str(s.run.folder.relative_to(summary.sweep)), protocol_name(res),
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


def report_markdown(summary: SweepSummary, figures: dict[str, Path] | None = None, *,
                    band_resamples: int = BAND_RESAMPLES) -> str:
    """The whole report.md: how the numbers were made, the figures (paths relative to report.md's
    folder; their bands drawn with ``band_resamples``), the runs table and the per-episode tables."""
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
        parts.append(f"Shaded bands: the same {level} bootstrap over runs ({band_resamples} resamples, seed "
                     f"{summary.seed}) at up to some {BAND_POINTS} episodes of each run (log-spaced). "
                     "Runs whose estimate theta_e never changes (no inference: Oracle, Rand, fixed policies) "
                     "have no inference-error curve or heat map. Each figure is also a PDF beside its PNG.")
        parts += [f"![{name}]({path.name})" for name, path in figures.items()]
    parts += ["## Runs", runs_table(summary), "## At episodes " + ", ".join(map(str, summary.episodes)),
              episode_tables(summary)]
    return "\n\n".join(parts) + "\n"


def report_json(summary: SweepSummary) -> dict:
    """The report's numbers as plain data."""
    return {
        "sweep": str(summary.sweep), "confidence": summary.confidence, "resamples": summary.n_resamples,
        "seed": summary.seed, "episodes": summary.episodes, "notes": summary.notes,
        "runs": [{
            "label": s.run.label, "folder": str(s.run.folder), "algo": s.run.algo, "inference": s.run.inference,
            "mode": s.run.results.mode, "shape": list(s.run.results.totals.shape),
            "test_phase_s": number_or_none(s.run.results.wall_time), "job_s": number_or_none(s.run.job_seconds),
            "shards": [str(folder) for folder in s.run.shards], "missing_shards": s.run.missing_shards,
            "mean_regret": s.mean_regret.as_dict(),
            "at_episode": {str(e): {k: v.as_dict() for k, v in stats.items()} for e, stats in s.at_episode.items()},
        } for s in summary.runs],
    }


def write_report(sweep: str | Path, out: str | Path | None = None, *,
                 episodes: Sequence[int] = DEFAULT_REPORT_EPISODES, n_resamples: int = DEFAULT_RESAMPLES,
                 seed: int = 0, confidence: float = DEFAULT_CONFIDENCE, band_resamples: int = BAND_RESAMPLES,
                 colour_scale: str = "shared") -> Path:
    """Figures (PNG and PDF), report.md and report.json of a sweep into ``out`` (default <sweep>/report);
    returns the path of report.md. ``band_resamples``: of the curves' bands (the table has ``n_resamples``);
    ``colour_scale``: of the heat maps, shared or per_panel."""
    sweep = Path(sweep)
    out = Path(out) if out is not None else sweep / "report"
    incomplete = incomplete_jobs(sweep)
    runs = load_sweep(sweep, incomplete)
    log.info("%d runs under %s: %s", len(runs), sweep, ", ".join(run.label for run in runs))
    results = results_by_label(runs)
    bands = curve_bands(results, n_resamples=band_resamples, seed=seed, confidence=confidence)
    figures = save_figures({**curve_figures(results, bands=bands, confidence=confidence),
                            **heatmap_figures(results, colour_scale=colour_scale)}, out)
    for problem in incomplete:
        log.warning("not in the report: %s", problem)
    summary = summarize(runs, sweep, episodes, incomplete=incomplete, n_resamples=n_resamples, seed=seed,
                        confidence=confidence)
    atomic_write_bytes(out / "report.json", json.dumps(report_json(summary), indent=2, allow_nan=False).encode())
    path = out / "report.md"
    atomic_write_bytes(path, report_markdown(summary, figures, band_resamples=band_resamples).encode())
    return path


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {text}")
    return value


def main(argv: list[str] | None = None) -> Path:
    """The command line: ``python -m rp_torchrl.report <sweep>``; returns the path of report.md."""
    parser = argparse.ArgumentParser(prog="python -m rp_torchrl.report", epilog=USAGE,
                                     description="The report of a sweep: the paper's Figure 3, its heat maps "
                                                 "and a table with bootstrap intervals.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, help="a sweep folder (outputs/multirun/<time>) or a single run folder")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: <sweep>/report)")
    parser.add_argument("--episodes", type=_positive_int, nargs="+", default=list(DEFAULT_REPORT_EPISODES),
                        help="episodes of the table (those each run scored; its last scored one is added)")
    parser.add_argument("--resamples", type=_positive_int, default=DEFAULT_RESAMPLES,
                        help="bootstrap resamples of the table")
    parser.add_argument("--band-resamples", type=_positive_int, default=BAND_RESAMPLES,
                        help="bootstrap resamples of the figures' bands")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    parser.add_argument("--colour-scale", choices=COLOUR_SCALES, default="shared",
                        help="heat maps: one colour scale for all panels (shared) or one per panel")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        path = write_report(args.sweep, args.out, episodes=args.episodes, n_resamples=args.resamples,
                            seed=args.seed, band_resamples=args.band_resamples, colour_scale=args.colour_scale)
    except NoRunsFound as error:
        parser.error(str(error))
    print(path)
    return path

