"""The report's statistics and their intervals: percentile bootstrap intervals over runs.

Over the R runs of each test type the mean, then over the test types the average or the worst case
(:func:`~rp_torchrl.evaluation.results.curve_statistics`). For an interval the R runs are resampled with
replacement, the same runs for every test type (a run index is one draw of the whole protocol), and
the statistic is recomputed on each resample. A call draws its resamples from ``seed`` alone, so calls
with one seed on results with one number of runs resample the very same runs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.stats import bootstrap

from ..evaluation.results import CURVE_QUANTITIES, WORST_OVER_TYPES, curve_statistics

DEFAULT_CONFIDENCE = 0.95
DEFAULT_RESAMPLES = 9999  # scipy.stats.bootstrap's own default
# Reductions over test types, in the order bootstrap_over_runs returns them.
REDUCTIONS = ("min", "mean", "max")
# The matrix of resampled run-means is built in batches of some 32 MB (4 million float64).
_BATCH_VALUES = 4_000_000


def number_or_none(value) -> float | None:
    """A finite number as a float, anything else (None, NaN, inf) as None: what strict JSON takes."""
    return None if value is None or not np.isfinite(value) else float(value)


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its confidence interval (NaN where one run leaves nothing to resample).

    Examples:
        >>> Estimate(point=1.234, low=1.0, high=1.5).format(2)
        '1.23 [1.00, 1.50]'
        >>> one_run = Estimate(point=-0.001, low=float("nan"), high=float("nan"))
        >>> one_run.format(2), one_run.as_dict()  # no interval; JSON gets null, not NaN
        ('0.00', {'point': -0.001, 'low': None, 'high': None})
        >>> blocks = np.array([[[0.0, 1.0, 2.0], [1.0, 1.0, 1.0]]])  # (G, K, R): 1 block, 2 types, 3 runs
        >>> mean = bootstrap_over_runs(blocks, n_resamples=99, seed=0)[0]["mean"]
        >>> mean.point, mean.low <= mean.point <= mean.high
        (1.0, True)
    """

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
        return {"point": number_or_none(self.point), "low": number_or_none(self.low),
                "high": number_or_none(self.high)}


@dataclass(frozen=True)
class Statistic:
    """One number of the table: ``quantity`` (K, R, E) -> run-mean -> ``over_types`` reduction.

    Examples:
        >>> worst = STATISTICS[2]
        >>> worst.key, worst.quantity, worst.over_types, worst.heading, worst.decimals
        ('regret_worst', 'regret', 'max', 'worst-case regret', 2)
        >>> [s.key for s in STATISTICS if s.over_types == "min"]  # the worst total reward is the least
        ['total_reward_worst']
        >>> MEAN_REGRET.key, MEAN_REGRET.over_types
        ('mean_regret', 'mean')
    """

    key: str  # as in ProtocolResults.curves() and curve_statistics
    quantity: str
    over_types: str
    heading: str
    decimals: int


def _statistic(quantity: str, stat: str, heading: str, decimals: int) -> Statistic:
    over_types = "mean" if stat == "avg" else WORST_OVER_TYPES[quantity]
    return Statistic(f"{quantity}_{stat}", quantity, over_types, heading, decimals)


STATISTICS = (
    _statistic("total_reward", "worst", "worst-case total reward", 2),
    _statistic("total_reward", "avg", "average total reward", 2),
    _statistic("regret", "worst", "worst-case regret", 2),
    _statistic("regret", "avg", "average regret", 2),
    _statistic("inference_error", "avg", "inference error (average)", 3),
    _statistic("inference_error", "worst", "inference error (worst case)", 3),
)
MEAN_REGRET = Statistic("mean_regret", "regret", "mean", "mean regret vs Oracle (all scored episodes)", 2)


def bootstrap_run_means(per_run: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray], *,
                        n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                        confidence: float = DEFAULT_CONFIDENCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point estimates and percentile bootstrap bounds, (S,) each, of ``statistic``, which maps the
    run-means of a batch of resamples, (rows, M), to (rows, S); ``per_run`` (R, M) holds the M values of
    each run. One run: NaN bounds (every resample is the same; an interval would claim certainty)."""
    per_run = np.asarray(per_run, dtype=np.float64)
    n_runs, width = per_run.shape

    def resampled(run_index: np.ndarray, axis: int = -1) -> np.ndarray:
        # Resampling the run indices (not the values) keeps each resample one set of runs for every
        # value; a resample's run-mean is then (how often each run was drawn) @ values / R.
        run_index = np.moveaxis(np.asarray(run_index), axis, -1).astype(np.intp)
        batch_shape = run_index.shape[:-1]
        flat = run_index.reshape(-1, n_runs)
        rows = len(flat)
        counts = np.bincount((np.arange(rows)[:, None] * n_runs + flat).ravel(), minlength=rows * n_runs)
        reduced = statistic(counts.reshape(rows, n_runs).astype(np.float64) @ per_run / n_runs)  # (rows, S)
        return np.moveaxis(reduced.reshape(*batch_shape, reduced.shape[-1]), -1, 0)

    runs = np.arange(n_runs)
    point = resampled(runs)
    if n_runs < 2:
        return point, np.full_like(point, np.nan), np.full_like(point, np.nan)
    result = bootstrap((runs,), resampled, n_resamples=n_resamples, batch=max(1, _BATCH_VALUES // width),
                       vectorized=True, confidence_level=confidence, method="percentile",
                       rng=np.random.default_rng(seed))
    return point, np.asarray(result.confidence_interval.low), np.asarray(result.confidence_interval.high)


def bootstrap_over_runs(blocks: np.ndarray, *, n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                        confidence: float = DEFAULT_CONFIDENCE) -> list[dict[str, Estimate]]:
    """For each block of per-run values (G, K, R): the run-mean, reduced over the K types by each of
    REDUCTIONS, with percentile bootstrap intervals; the R runs are resampled jointly for all types and
    blocks. Returns, per block, {reduction: Estimate}."""
    blocks = np.asarray(blocks, dtype=np.float64)
    n_blocks, n_types, n_runs = blocks.shape

    def reductions(means: np.ndarray) -> np.ndarray:
        grid = means.reshape(len(means), n_blocks, n_types)
        return np.stack([getattr(grid, r)(axis=-1) for r in REDUCTIONS], axis=-1).reshape(len(means), -1)

    per_run = blocks.transpose(2, 0, 1).reshape(n_runs, n_blocks * n_types)  # (R, G*K)
    bounds = bootstrap_run_means(per_run, reductions, n_resamples=n_resamples, seed=seed, confidence=confidence)
    shaped = [b.reshape(n_blocks, len(REDUCTIONS)) for b in bounds]
    return [{r: Estimate(*(float(a[g, j]) for a in shaped)) for j, r in enumerate(REDUCTIONS)}
            for g in range(n_blocks)]


def bootstrap_curves(values: Mapping[str, np.ndarray], *, n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                     confidence: float = DEFAULT_CONFIDENCE) -> dict[str, list[Estimate]]:
    """The curve statistics (curve_statistics: ``<quantity>_avg`` and ``_worst``) at P points, with
    bootstrap intervals over runs; ``values``: {quantity: (K, R, P) per-run values} for some of
    CURVE_QUANTITIES. Returns {statistic key: [Estimate at each point]}."""
    quantities = [q for q in CURVE_QUANTITIES if q in values]
    stacked = np.stack([np.asarray(values[q], dtype=np.float64) for q in quantities])  # (Q, K, R, P)
    n_quantities, n_types, n_runs, n_points = stacked.shape
    keys: list[str] = []

    def statistics(means: np.ndarray) -> np.ndarray:
        grid = means.reshape(len(means), n_quantities, n_points, n_types)
        stats = curve_statistics({q: grid[:, i] for i, q in enumerate(quantities)}, type_dim=-1)  # (rows, P) each
        keys[:] = list(stats)
        return np.concatenate(list(stats.values()), axis=-1)  # (rows, S*P)

    per_run = stacked.transpose(2, 0, 3, 1).reshape(n_runs, -1)  # (R, Q*P*K): quantity, point, type
    bounds = bootstrap_run_means(per_run, statistics, n_resamples=n_resamples, seed=seed, confidence=confidence)
    point, low, high = (b.reshape(len(keys), n_points) for b in bounds)
    return {key: [Estimate(float(point[s, p]), float(low[s, p]), float(high[s, p])) for p in range(n_points)]
            for s, key in enumerate(keys)}
