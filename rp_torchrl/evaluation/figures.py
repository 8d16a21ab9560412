"""Figures of the protocol: the paper's Figure 3 (curves over episodes) and its heat maps (Fig. 4).

Every figure is written as PNG (200 dpi) and PDF, each atomically (:func:`save_figure`). The curves
take optional confidence bands (:class:`Band`), which the sweep report computes by its bootstrap over
runs; a single run's figures (:func:`save_run_figures`) have none.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: runs on machines without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.image import AxesImage  # noqa: E402
from matplotlib.ticker import FuncFormatter, MaxNLocator  # noqa: E402

from ..files import atomic_write_bytes  # noqa: E402
from .results import CURVE_QUANTITIES, WORST_OVER_TYPES, ProtocolResults  # noqa: E402

DPI = 200
FORMATS = ("png", "pdf")
COLOUR_SCALES = ("shared", "per_panel")
# The y axis of each quantity, with what it measures (the total reward G has no physical unit: it is
# the sum of the rewards of one episode).
AXIS_LABELS = {
    "total_reward": "total reward per episode, G",
    "regret": "regret = Oracle's G − the algorithm's G",
    "inference_error": r"inference error $\|\theta_e - \theta_{test}\|_2$",
}
NAMES = {"total_reward": "total reward", "regret": "regret", "inference_error": "inference error"}
_LINESTYLES = ("-", "--", "-.", ":")
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


@dataclass(frozen=True)
class Band:
    """A confidence band of one curve: its bounds at some (1-based) episodes.

    Examples:
        >>> types = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64)
        >>> res = ProtocolResults(types=types, totals=torch.ones(2, 2, 3, dtype=torch.float64),
        ...                       thetas=torch.zeros(2, 2, 3, 2, dtype=torch.float64),
        ...                       optimal=torch.full((2,), 2.0, dtype=torch.float64))  # 2 types x 2 runs x 3 episodes
        >>> band = Band(episodes=np.arange(1, 4), low=np.full(3, 0.5), high=np.full(3, 1.5))
        >>> fig = curve_figure({"rand": res}, "regret", bands={"rand": {"regret_avg": band}})
        >>> [len(ax.collections) for ax in fig.axes]  # shaded on the average panel only
        [0, 1]
        >>> "95% bootstrap band" in fig.get_suptitle()
        True
        >>> plt.close(fig)
    """

    episodes: np.ndarray
    low: np.ndarray
    high: np.ndarray


def line_style(index: int) -> dict:
    """Colour, dash pattern and marker of the index-th line; the three cycle at different lengths (10, 4, 8),
    so lines that overlap stay apart. Markers are spaced along the drawn line (display space, log axes too)."""
    return {"color": f"C{index % 10}", "linestyle": _LINESTYLES[index % len(_LINESTYLES)],
            "marker": _MARKERS[index % len(_MARKERS)], "markersize": 4.5,
            "markevery": (0.013 * (index % 7), 0.09), "linewidth": 1.4}


def infers(res: ProtocolResults) -> bool:
    """Whether the run's estimate theta_e ever changes over the episodes of a run.

    Decided from the data, not from the config: the Oracle (theta_e = theta_test), a fixed theta (FixedBest,
    FixedMM) and Rand (one theta drawn per run) never update theta_e, so their inference error is only a
    distance to a constant, not a curve of an inference; any inference module that learns moves theta_e.
    A one-episode protocol never updates either: it has no curve to draw."""
    return not torch.equal(res.thetas, res.thetas[:, :, :1].expand_as(res.thetas))


def _episode_axis(ax, episodes: int) -> None:
    if episodes >= 20:
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))  # 1, 10, 100, not 10^0
    else:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # episodes are whole numbers
    ax.set_xlabel("episode")
    ax.grid(alpha=0.3)


def _drawn(runs: dict[str, ProtocolResults], what: str) -> tuple[list[str], list[str]]:
    """(runs drawn, runs left out): inference error only for runs that infer (:func:`infers`)."""
    if what != "inference_error":
        return list(runs), []
    return [n for n, r in runs.items() if infers(r)], [n for n, r in runs.items() if not infers(r)]


def _left_out_note(left_out: list[str]) -> str:
    """The line that names the runs left out of an inference-error figure ('' where none is)."""
    return "not drawn, theta_e never changes (no inference): " + ", ".join(left_out) if left_out else ""


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9, color="0.35")
    ax.set_xticks([])
    ax.set_yticks([])


def curve_figure(runs: dict[str, ProtocolResults], what: str = "total_reward", *,
                 bands: dict[str, dict[str, Band]] | None = None, confidence: float = 0.95) -> plt.Figure:
    """Worst-case and average of ``what`` (total_reward, regret, inference_error) per episode, one line per
    algorithm: the paper's Figure 3 (a), (b) and (c). ``bands``: {run name: {curve key (e.g. regret_worst):
    Band}}, shaded; their ``confidence`` level goes into the title."""
    if what not in CURVE_QUANTITIES:
        raise ValueError(f"what must be one of {CURVE_QUANTITIES}; got {what!r}")
    bands = bands or {}
    drawn, left_out = _drawn(runs, what)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    panels = (("worst", f"worst case ({WORST_OVER_TYPES[what]} over test types)"), ("avg", "average over test types"))
    for i, name in enumerate(drawn):
        res, style = runs[name], line_style(i)
        curves, x = res.curves(), np.arange(1, res.episodes + 1)
        for ax, (stat, _) in zip(axes, panels):
            y = curves[f"{what}_{stat}"]
            keep = np.isfinite(y)  # a run that scored a subset of episodes: a line through those
            ax.plot(x[keep], y[keep], label=name, **style)
            band = bands.get(name, {}).get(f"{what}_{stat}")
            if band is not None:
                ax.fill_between(band.episodes, band.low, band.high, color=style["color"], alpha=0.15,
                                linewidth=0)
    for ax, (_, title) in zip(axes, panels):  # each panel its own y range: worst and average lie far apart
        _episode_axis(ax, max(r.episodes for r in runs.values()))
        ax.set_title(title, fontsize=10)
        ax.set_ylabel(AXIS_LABELS[what])
        if not drawn:
            _empty(ax, "no run infers theta (theta_e never changes)")
    banded = any(np.isfinite(b.low).any() for n in drawn for b in bands.get(n, {}).values())  # one run: no band
    shaded = f"; shaded: {confidence:.0%} bootstrap band over runs" if banded else ""
    fig.suptitle(f"{NAMES[what]} per episode (mean over runs per test type){shaded}", fontsize=10)
    note = _left_out_note(left_out)
    if drawn:  # one legend below both panels: with a whole sweep's algorithms it would hide the curves
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 4), fontsize=8,
                   title=note or None, title_fontsize=7)
    elif note:
        fig.supxlabel(note, fontsize=7, color="0.35")
    return fig


def _heatmap_values(res: ProtocolResults, what: str, episode: int) -> np.ndarray:
    """Run-mean of ``what`` per type at ``episode``, on the protocol's whole grid: the types of missing
    shards (eval.shard) stay blank (NaN)."""
    grid = np.full(res.grid_size, np.nan)
    grid[res.type_index.numpy()] = res.per_run(what)[:, :, episode - 1].mean(1).numpy()
    return grid


def _heatmap_episode(name: str, res: ProtocolResults, episode: int | None) -> int:
    chosen = episode or res.scored_episodes[-1]
    if chosen not in res.scored_episodes:
        raise ValueError(f"episode must be one that the run {name!r} scored; got {chosen}")
    return chosen


def heatmap_figure(runs: dict[str, ProtocolResults], what: str = "total_reward", *, episode: int | None = None,
                   max_columns: int = 4, colour_scale: str = "shared") -> plt.Figure:
    """Heat maps over theta_test (theta_1 up, theta_2 across) at one episode (default: each run's last scored
    one, named in each panel's title), of the run-mean total reward, regret or inference error; one panel
    per algorithm, wrapped into rows of at most ``max_columns`` panels (a whole sweep stays legible).

    ``colour_scale``: ``shared`` (default: one colour bar, panels compare at a glance) or ``per_panel``
    (a colour bar each: the pattern within every panel shows, even where the algorithms lie far apart).
    Inference error only for runs that infer (:func:`infers`)."""
    if what not in CURVE_QUANTITIES:
        raise ValueError(f"what must be one of {CURVE_QUANTITIES}; got {what!r}")
    if colour_scale not in COLOUR_SCALES:
        raise ValueError(f"colour_scale must be one of {COLOUR_SCALES}; got {colour_scale!r}")
    names, left_out = _drawn(runs, what)
    episodes = {name: _heatmap_episode(name, runs[name], episode) for name in names}
    values = {name: _heatmap_values(runs[name], what, episodes[name]) for name in names}
    constant = _constant_panels(values)
    for name, value in constant.items():  # drawn as the constant they are, not as a map of rounding noise
        values[name] = np.where(np.isfinite(values[name]), value, np.nan)
    limits = _colour_limits(values, colour_scale)
    columns = max(1, min(len(names), max_columns))
    rows = max(1, -(-len(names) // columns))
    width = 3.2 if colour_scale == "shared" else 3.9
    # compressed: the square panels sit close, with no slack beside them (fixed-aspect axes)
    fig, axes = plt.subplots(rows, columns, figsize=(max(5.6, width * columns + 0.6), 3.3 * rows + 0.3),
                             layout="compressed", squeeze=False)
    label = f"{NAMES[what]}, mean over runs"
    image = None
    for ax, name in zip(axes.flat, names):
        image = _heatmap_panel(ax, values[name], what, limits[name])
        flat = f", constant {constant[name]:g}" if name in constant else ""
        ax.set_title(f"{name}\nepisode {episodes[name]}{flat}", fontsize=9)
        if colour_scale == "per_panel":
            fig.colorbar(image, ax=ax, shrink=0.85, label=f"{label}\n(this panel's own scale)")
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    if image is not None and colour_scale == "shared":
        fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.85, label=f"{label}\n(one scale for all panels)")
    if not names:
        axes.flat[0].set_visible(True)
        _empty(axes.flat[0], "no run infers theta (theta_e never changes)")
    at = sorted(set(episodes.values()))
    where = f"at episode {at[0]}" if len(at) == 1 else "at the episode in each panel's title"
    defined = {"regret": " (Oracle's G − the algorithm's G)",
               "inference_error": r" $\|\theta_e - \theta_{test}\|_2$"}.get(what, " G")
    fig.suptitle(f"{NAMES[what]}{defined} per test type {where}", fontsize=10)
    if left_out:  # a figure-level label: the layout keeps room for it below the axes
        fig.supxlabel(_left_out_note(left_out), fontsize=7, color="0.35")
    return fig


def _constant_panels(values: dict[str, np.ndarray]) -> dict[str, float]:
    """{name: value} of the panels whose range is below the float32 rounding of the stored totals (some
    1e-5 of the largest magnitude of all panels): the Oracle's regret, zero up to that rounding."""
    if not values:
        return {}
    magnitude = max(1.0, max(float(np.nanmax(np.abs(v))) for v in values.values()))
    spans = {name: (float(np.nanmin(v)), float(np.nanmax(v))) for name, v in values.items()}
    return {name: round((lo + hi) / 2, 6) + 0.0 for name, (lo, hi) in spans.items() if hi - lo < 1e-5 * magnitude}


def _colour_limits(values: dict[str, np.ndarray], colour_scale: str) -> dict[str, tuple[float, float]]:
    """(vmin, vmax) of each panel: the range of all panels (shared) or of its own (per_panel; a constant
    panel gets a range of 1e-3 of the largest magnitude around its value, drawn in the middle colour)."""
    if not values:
        return {}
    limits = {name: (float(np.nanmin(v)), float(np.nanmax(v))) for name, v in values.items()}
    if colour_scale == "shared":
        low, high = min(lo for lo, _ in limits.values()), max(hi for _, hi in limits.values())
        return {name: (low, high) for name in values}
    margin = 1e-3 * max(1.0, max(float(np.nanmax(np.abs(v))) for v in values.values()))
    constant = _constant_panels(values)
    return {name: (constant[name] - margin, constant[name] + margin) if name in constant else limits[name]
            for name in values}


def _heatmap_panel(ax: plt.Axes, grid: np.ndarray, what: str, limits: tuple[float, float]) -> AxesImage:
    """One heat map on ``ax``: the cells centred on the grid's types (Theta = [-1, 1]^2, the extent reaching
    half a step beyond); returns the image (for a colour bar)."""
    n = round(len(grid) ** 0.5)
    half = 1.0 / max(n - 1, 1)
    lo, hi = -1.0 - half, 1.0 + half
    image = ax.imshow(grid.reshape(n, n), origin="lower", extent=(lo, hi, lo, hi), vmin=limits[0], vmax=limits[1],
                      cmap="viridis" if what == "total_reward" else "magma_r")
    ax.set_xlabel(r"$\theta_{test,2}$")
    ax.set_ylabel(r"$\theta_{test,1}$")
    return image


def figure_bytes(fig: plt.Figure, fmt: str, dpi: int = DPI) -> bytes:
    """The figure rendered in memory as ``fmt`` (png, pdf)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format=fmt, dpi=dpi)
    return buffer.getvalue()


def save_figure(fig: plt.Figure, stem: str | Path, *, dpi: int = DPI,
                formats: tuple[str, ...] = FORMATS) -> dict[str, Path]:
    """``<stem>.png`` and ``<stem>.pdf``, each written atomically (a reader never sees half a file), then
    the figure closed; returns {format: path}."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    try:
        return {fmt: atomic_write_bytes(stem.with_name(f"{stem.name}.{fmt}"), figure_bytes(fig, fmt, dpi))
                for fmt in formats}
    finally:
        plt.close(fig)


def save_run_figures(res: ProtocolResults, folder: str | Path, name: str = "run") -> dict[str, Path]:
    """The figures of one run, as PNG and PDF files in ``folder``; returns {figure name: PNG path}."""
    folder = Path(folder)
    figures = {**{what: curve_figure({name: res}, what) for what in CURVE_QUANTITIES},
               **{f"heatmap_{what}": heatmap_figure({name: res}, what) for what in CURVE_QUANTITIES}}
    return {key: save_figure(fig, folder / key)["png"] for key, fig in figures.items()}
