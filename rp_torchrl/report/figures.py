"""The report's figures: Figure 3 with bootstrap bands over runs, and the heat maps, drawn by
:mod:`rp_torchrl.evaluation.figures` and written as PNG (200 dpi) and PDF.

The bands come from the table's bootstrap (:func:`~.statistics.bootstrap_curves`, the same seed) at a
thinned set of each run's scored episodes: all of them up to ``BAND_POINTS``, else about that many spaced
evenly on the log axis the curves are drawn on, plus the table's episodes; and with fewer resamples
(``BAND_RESAMPLES``): the cost grows with resamples x points x types, and a drawn band needs less
precision than a printed bound.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

# figures first: it picks matplotlib's file-only backend before pyplot is imported
from ..evaluation.figures import Band, curve_figure, heatmap_figure, plt, save_figure
from ..evaluation.results import CURVE_QUANTITIES, DEFAULT_REPORT_EPISODES, ProtocolResults
from .statistics import DEFAULT_CONFIDENCE, bootstrap_curves
from .summary import values_at

CURVES = CURVE_QUANTITIES  # Figure 3 (a), (b) and (c); one file each
HEATMAPS = tuple(f"heatmap_{what}" for what in CURVES)  # at the last scored episode
BAND_POINTS = 40
BAND_RESAMPLES = 999


def band_episodes(results: ProtocolResults, *, points: int = BAND_POINTS,
                  include: Sequence[int] = DEFAULT_REPORT_EPISODES) -> list[int]:
    """The scored episodes at which the bands are computed: all where there are at most ``points``, else the
    scored episodes nearest ``points`` log-spaced ones, plus those of ``include`` that the run scored."""
    scored = np.asarray(results.scored_episodes)
    if len(scored) <= points:
        return scored.tolist()
    targets = np.geomspace(scored[0], scored[-1], points)
    nearest = np.abs(np.log(scored)[None, :] - np.log(targets)[:, None]).argmin(1)
    return sorted(set(scored[nearest].tolist()) | set(results.reported_episodes(include)))


def curve_bands(results: dict[str, ProtocolResults], *, n_resamples: int = BAND_RESAMPLES, seed: int = 0,
                confidence: float = DEFAULT_CONFIDENCE, points: int = BAND_POINTS) -> dict[str, dict[str, Band]]:
    """{run name: {curve key: Band}}: the bootstrap interval of every curve statistic at each run's
    :func:`band_episodes`."""
    bands = {}
    for name, res in results.items():
        episodes = band_episodes(res, points=points)
        estimates = bootstrap_curves(values_at(res, episodes), n_resamples=n_resamples, seed=seed,
                                     confidence=confidence)
        bands[name] = {key: Band(episodes=np.asarray(episodes), low=np.array([e.low for e in column]),
                                 high=np.array([e.high for e in column])) for key, column in estimates.items()}
    return bands


def curve_figures(results: dict[str, ProtocolResults], *, bands: dict[str, dict[str, Band]] | None = None,
                  confidence: float = DEFAULT_CONFIDENCE) -> dict[str, plt.Figure]:
    """The paper's Figure 3: worst-case and average total reward, regret and inference error against
    episode, every algorithm on one plot, with ``bands`` (:func:`curve_bands`) where given; {name: figure}
    with names CURVES."""
    return {what: curve_figure(results, what, bands=bands, confidence=confidence) for what in CURVES}


def heatmap_figures(results: dict[str, ProtocolResults], *, colour_scale: str = "shared") -> dict[str, plt.Figure]:
    """Heat maps over theta_test at each run's last scored episode, algorithms side by side; names HEATMAPS."""
    return {f"heatmap_{what}": heatmap_figure(results, what, colour_scale=colour_scale) for what in CURVES}


def save_figures(figures: dict[str, plt.Figure], out: str | Path) -> dict[str, Path]:
    """Each figure as ``<out>/<name>.png`` and ``.pdf``, written atomically, then closed; returns
    {name: PNG path}."""
    return {name: save_figure(fig, Path(out) / name)["png"] for name, fig in figures.items()}
