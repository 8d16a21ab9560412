"""Figures of the protocol: the paper's Figure 3 (curves over episodes) and its heat maps (Fig. 4)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: runs on machines without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .results import ProtocolResults  # noqa: E402


def _episode_axis(ax, episodes: int) -> None:
    if episodes >= 20:
        ax.set_xscale("log")
    ax.set_xlabel("episode")
    ax.grid(alpha=0.3)


def curve_figure(runs: dict[str, ProtocolResults], what: str = "total_reward"):
    """Worst-case and average of ``what`` (total_reward, regret, inference_error) per episode,
    one line per algorithm: the paper's Figure 3 (a), (b) and (c)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for name, res in runs.items():
        curves = res.curves()
        x = np.arange(1, res.episodes + 1)
        for ax, stat in zip(axes, ("worst", "avg")):
            y = curves[f"{what}_{stat}"]
            keep = np.isfinite(y)  # a run that scored a subset of episodes: a line through those
            ax.plot(x[keep], y[keep], label=name)
    for ax, stat in zip(axes, ("worst case over types", "average over types")):
        _episode_axis(ax, max(r.episodes for r in runs.values()))
        ax.set_title(f"{what.replace('_', ' ')}: {stat}")
    # one legend below both panels: with a whole sweep's algorithms it would hide the curves
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 4), fontsize=8)
    return fig


def heatmap_figure(runs: dict[str, ProtocolResults], what: str = "total_reward", episode: int | None = None,
                   max_columns: int = 4):
    """Heat maps over theta_test (theta_1 up, theta_2 across) at one episode (default: each run's last scored one),
    of the run-mean total reward, regret or inference error; one panel per algorithm on a shared colour
    scale, wrapped into rows of at most ``max_columns`` panels (a whole sweep stays legible)."""
    names = list(runs)
    columns = max(1, min(len(names), max_columns))
    rows = -(-len(names) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 3.4 * rows), constrained_layout=True,
                             squeeze=False)
    values = {}
    for name, res in runs.items():
        e = (episode or res.scored_episodes[-1]) - 1
        if e + 1 not in res.scored_episodes:
            raise ValueError(f"episode must be one that the run {name!r} scored; got {e + 1}")
        data = {"total_reward": res.totals, "regret": res.regret, "inference_error": res.inference_error}[what]
        # on the protocol's whole grid: the types of missing shards (eval.shard) stay blank (NaN)
        grid = np.full(res.grid_size, np.nan)
        grid[res.type_index.numpy()] = data[:, :, e].mean(1).numpy()
        values[name] = grid
    vmin, vmax = min(np.nanmin(v) for v in values.values()), max(np.nanmax(v) for v in values.values())
    for ax, name in zip(axes.flat, names):
        n = int(round(len(values[name]) ** 0.5))
        # cells centred on the grid's types (Theta = [-1, 1]^2): the extent reaches half a step beyond
        half = 1.0 / max(n - 1, 1)
        lo, hi = -1.0 - half, 1.0 + half
        im = ax.imshow(values[name].reshape(n, n), origin="lower", extent=(lo, hi, lo, hi), vmin=vmin, vmax=vmax,
                       cmap="viridis" if what == "total_reward" else "magma_r")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(r"$\theta_2$")
        ax.set_ylabel(r"$\theta_1$")
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.85, label=what.replace("_", " "))
    return fig


def save_run_figures(res: ProtocolResults, folder: str | Path, name: str = "run") -> dict[str, Path]:
    """The figures of one run, as PNG files in ``folder``; returns {figure name: path}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    made = {}
    for key, fig in [
        ("total_reward", curve_figure({name: res}, "total_reward")),
        ("regret", curve_figure({name: res}, "regret")),
        ("inference_error", curve_figure({name: res}, "inference_error")),
        ("heatmap_total_reward", heatmap_figure({name: res}, "total_reward")),
        ("heatmap_regret", heatmap_figure({name: res}, "regret")),
        ("heatmap_inference_error", heatmap_figure({name: res}, "inference_error")),
    ]:
        path = folder / f"{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        made[key] = path
    return made
