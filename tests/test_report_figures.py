"""The curve statistics (one definition for the results, the test phase's log and the report), the report's
bootstrap bands and the publication figures, on small synthetic results and one tiny protocol run."""

import logging
from dataclasses import astuple

import numpy as np
import pytest
import torch
from PIL import Image

from rp_torchrl import report
from rp_torchrl.evaluation import EvalConfig, ProtocolResults, run_protocol
from rp_torchrl.evaluation import figures as figs
from rp_torchrl.evaluation.results import CURVE_QUANTITIES, curve_statistics
from rp_torchrl.game import GameSpec
from rp_torchrl.inference import MCEIRLInference
from rp_torchrl.policies.dqn import AdaptDQNPolicy, make_q_network
from rp_torchrl.report import labels

KEYS = [f"{q}_{s}" for q in CURVE_QUANTITIES for s in ("avg", "worst")]


def _results(K: int = 9, R: int = 4, E: int = 30, seed: int = 0, learns: bool = True) -> ProtocolResults:
    """Random results on the 3 x 3 grid of Theta; theta_e moves over the episodes where ``learns``."""
    g = torch.Generator().manual_seed(seed)
    side = torch.linspace(-1, 1, round(K ** 0.5), dtype=torch.float64)
    types = torch.cartesian_prod(side, side)
    thetas = torch.rand(K, R, 1 if not learns else E, 2, generator=g, dtype=torch.float64).expand(K, R, E, 2)
    return ProtocolResults(types=types, totals=torch.randn(K, R, E, generator=g, dtype=torch.float64) * 10,
                           thetas=thetas.clone(), optimal=torch.full((K,), 20.0, dtype=torch.float64))


def test_curve_statistics_are_one_definition_for_tensors_and_arrays():
    res = _results()
    curves = res.curves()
    assert list(curves) == KEYS
    run_means = {q: res.per_run(q).mean(1) for q in CURVE_QUANTITIES}  # (K, E)
    expected = {"total_reward_avg": run_means["total_reward"].mean(0),
                "total_reward_worst": run_means["total_reward"].amin(0),
                "regret_avg": run_means["regret"].mean(0), "regret_worst": run_means["regret"].amax(0),
                "inference_error_avg": run_means["inference_error"].mean(0),
                "inference_error_worst": run_means["inference_error"].amax(0)}
    for key in KEYS:
        assert np.array_equal(curves[key], expected[key].numpy()), key
    on_arrays = curve_statistics({q: v.numpy().T for q, v in run_means.items()}, type_dim=-1)
    for key in KEYS:
        np.testing.assert_allclose(on_arrays[key], curves[key], rtol=1e-12, err_msg=key)
    assert list(curve_statistics({"regret": run_means["regret"]})) == ["regret_avg", "regret_worst"]
    with pytest.raises(ValueError, match="quantity must be one of"):
        res.per_run("reward")


def test_the_test_phase_logs_the_curves_of_its_results():
    """What the test phase logs after each episode (the TensorBoard scalars) is ProtocolResults.curves()."""
    spec = GameSpec()
    torch.manual_seed(0)
    logged = {}
    res = run_protocol(AdaptDQNPolicy(make_q_network(spec), spec), MCEIRLInference(spec, eta=0.01), spec,
                       EvalConfig(type_step=1.0, runs=2, episodes=3, mode="rollout"), seed=1,
                       log=lambda metrics, step: logged.setdefault(step, metrics))
    curves = res.curves()
    assert sorted(logged) == [1, 2, 3]
    for step, metrics in logged.items():
        assert metrics == pytest.approx({f"eval/{k}": float(v[step - 1]) for k, v in curves.items()}, rel=1e-12)


def test_curve_bootstrap_matches_the_reductions_and_holds_the_means():
    """bootstrap_curves (the report's table and bands) gives what the generic reductions give on the same
    seed: the same resampled runs, the same statistics."""
    res = _results(R=5)
    values = report.summary.values_at(res, [1, 7, 30])
    curves = report.bootstrap_curves(values, n_resamples=500, seed=4)
    for q in CURVE_QUANTITIES:
        blocks = values[q].transpose(2, 0, 1)  # (P, K, R)
        generic = report.bootstrap_over_runs(blocks, n_resamples=500, seed=4)
        worst = report.statistics.WORST_OVER_TYPES[q]
        for p in range(3):
            assert astuple(curves[f"{q}_avg"][p]) == pytest.approx(astuple(generic[p]["mean"]), rel=1e-12)
            assert astuple(curves[f"{q}_worst"][p]) == pytest.approx(astuple(generic[p][worst]), rel=1e-12)
            assert curves[f"{q}_avg"][p].low <= curves[f"{q}_avg"][p].point <= curves[f"{q}_avg"][p].high


def test_bands_sit_at_thinned_episodes_including_the_table_ones():
    res = _results(E=1000, R=3)
    episodes = report.band_episodes(res)
    assert {1, 10, 100, 1000} <= set(episodes) and len(episodes) <= report.BAND_POINTS + 4
    assert episodes == sorted(set(episodes))
    assert report.band_episodes(_results(E=30)) == list(range(1, 31))  # few episodes: all of them
    bands = report.curve_bands({"a": _results(E=30)}, n_resamples=200)
    assert set(bands["a"]) == set(KEYS)
    band, curve = bands["a"]["regret_avg"], _results(E=30).curves()["regret_avg"]
    at = curve[band.episodes - 1]
    assert np.all(band.low <= at + 1e-12) and np.all(at <= band.high + 1e-12)


def test_runs_without_inference_have_no_inference_error_curve():
    learns, fixed = _results(), _results(seed=1, learns=False)
    assert figs.infers(learns) and not figs.infers(fixed)
    fig = figs.curve_figure({"adaptive": learns, "fixed": fixed}, "inference_error")
    assert [line.get_label() for line in fig.axes[0].get_lines()] == ["adaptive"]
    assert "fixed" in fig.legends[0].get_title().get_text()
    fig = figs.heatmap_figure({"adaptive": learns, "fixed": fixed}, "inference_error")
    assert [ax.get_title() for ax in fig.axes if ax.get_visible() and ax.get_images()] == ["adaptive\nepisode 30"]
    only_fixed = figs.curve_figure({"fixed": fixed}, "inference_error")
    assert not only_fixed.axes[0].get_lines() and "no run infers theta" in only_fixed.axes[0].texts[0].get_text()
    # the other quantities draw every run
    assert len(figs.curve_figure({"adaptive": learns, "fixed": fixed}, "regret").axes[0].get_lines()) == 2


def test_curve_figure_labels_styles_and_bands():
    runs = {f"run {i}": _results(seed=i) for i in range(5)}
    bands = report.curve_bands(runs, n_resamples=99)
    fig = figs.curve_figure(runs, "regret", bands=bands)
    worst, average = fig.axes[:2]
    assert worst.get_ylabel() == average.get_ylabel() == "regret = Oracle's G − the algorithm's G"
    assert worst.get_xlabel() == "episode" and worst.get_xscale() == "log"
    styles = {(line.get_linestyle(), line.get_marker(), line.get_color()) for line in worst.get_lines()}
    assert len(styles) == 5  # overlapping lines stay apart
    assert len(worst.collections) == 5  # one band per run
    assert "95% bootstrap band over runs" in fig.get_suptitle()
    assert "inference error" in figs.curve_figure(runs, "inference_error").axes[0].get_ylabel()


@pytest.mark.parametrize("colour_scale, colour_bars", [("shared", 1), ("per_panel", 3)])
def test_heatmaps_name_their_episode_and_their_colour_scale(colour_scale, colour_bars):
    runs = {"a": _results(), "b": _results(seed=2), "c": _results(seed=3)}
    fig = figs.heatmap_figure(runs, "total_reward", episode=12, colour_scale=colour_scale)
    panels = [ax for ax in fig.axes if ax.get_images()]
    assert [ax.get_title() for ax in panels] == ["a\nepisode 12", "b\nepisode 12", "c\nepisode 12"]
    bars = [ax for ax in fig.axes if not ax.get_images() and ax.get_ylabel()]
    assert len(bars) == colour_bars
    word = "one scale for all panels" if colour_scale == "shared" else "this panel's own scale"
    assert all(word in bar.get_ylabel() for bar in bars)
    limits = {ax.get_images()[0].get_clim() for ax in panels}
    assert (len(limits) == 1) == (colour_scale == "shared")
    with pytest.raises(ValueError, match="colour_scale must be one of"):
        figs.heatmap_figure(runs, colour_scale="each")


def test_a_constant_panel_is_drawn_as_a_constant():
    """The Oracle's regret is zero up to the float32 rounding of the stored totals: one colour, said in the title."""
    res = _results()
    oracle = ProtocolResults(types=res.types, totals=res.optimal[:, None, None].expand_as(res.totals) + 1e-6
                             * torch.randn(res.totals.shape, dtype=torch.float64), thetas=res.thetas,
                             optimal=res.optimal)
    fig = figs.heatmap_figure({"oracle": oracle, "other": res}, "regret", colour_scale="per_panel")
    panel = next(ax for ax in fig.axes if ax.get_title().startswith("oracle"))
    assert "constant 0" in panel.get_title()
    assert np.unique(panel.get_images()[0].get_array().compressed()).size == 1


def test_figures_are_png_at_200_dpi_and_pdf_written_atomically(tmp_path):
    paths = figs.save_figure(figs.curve_figure({"a": _results()}), tmp_path / "curve")
    assert set(paths) == {"png", "pdf"}
    assert paths["pdf"].read_bytes()[:5] == b"%PDF-"
    with Image.open(paths["png"]) as image:
        assert image.size == (11 * 200, round(4.4 * 200))
        assert image.info["dpi"] == pytest.approx((200, 200), abs=0.01)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curve.pdf", "curve.png"]  # no temporary file left
    made = figs.save_run_figures(_results(), tmp_path / "run")
    assert len(made) == 6 and all(p.suffix == ".png" and p.with_suffix(".pdf").is_file() for p in made.values())


def test_composing_a_broken_config_falls_back_and_a_bug_propagates(tmp_path, caplog, monkeypatch):
    (tmp_path / "algo").mkdir()
    (tmp_path / "config.yaml").write_text("defaults:\n  - algo: good\n  - _self_\n")
    (tmp_path / "algo" / "good.yaml").write_text("name: good\n")
    (tmp_path / "algo" / "broken.yaml").write_text("name: [unclosed\n")
    labels._usual_inference_target.cache_clear()
    with caplog.at_level(logging.WARNING, logger="rp_torchrl.report"):
        for algo in ("broken", "missing"):  # a YAML error, a missing config: both fall back
            assert labels._usual_inference_target(str(tmp_path), "config", algo) is None
    assert sum("labelling by the command line" in m for m in caplog.messages) == 2

    def bug(*args, **kwargs):
        raise ZeroDivisionError("a bug, not a broken config")

    monkeypatch.setattr(labels, "compose", bug)
    labels._usual_inference_target.cache_clear()
    with pytest.raises(ZeroDivisionError):
        labels._usual_inference_target(str(tmp_path), "config", "good")
    labels._usual_inference_target.cache_clear()
