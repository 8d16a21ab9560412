"""The sweep report (python -m rp_torchrl.report) and the notebook, on a tiny sweep made for real."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rp_torchrl import report

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "sweep_figures.ipynb"
# One torch/BLAS thread in the processes this file starts: the machine is shared and the work is small.
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
# Two jobs, one with the algo's usual inference and one with another: the labels must tell them apart.
LABELS = {"adaptpool_1", "adaptpool_1 (bayes)"}
FIGURES = report.CURVES + report.HEATMAPS


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    """A two-job sweep of train.py (9 types x 3 runs x 3 episodes), run as a user would."""
    root = tmp_path_factory.mktemp("report")
    env = {**os.environ, **ONE_THREAD, "RP_TORCHRL_CACHE": str(root / "cache")}
    command = [sys.executable, "train.py", "-m", "algo=adaptpool_1", "inference=mce_irl,bayes", "eval=quick",
               "eval.type_step=1", "eval.runs=3", "eval.episodes=3", "logger=none", "progress=false",
               f"hydra.sweep.dir={root / 'sweep'}"]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return root / "sweep"


@pytest.fixture(scope="module")
def written(sweep, tmp_path_factory) -> Path:
    """The report of the tiny sweep, through the command line's entry point."""
    out = tmp_path_factory.mktemp("out")
    path = report.main([str(sweep), "--out", str(out), "--resamples", "999", "--seed", "3"])
    assert path == out / "report.md"
    return out


def _reduce(values: np.ndarray, over_types: str) -> np.ndarray:
    return {"min": values.min(0), "mean": values.mean(0), "max": values.max(0)}[over_types]


def _recomputed(npz: dict, quantity: str) -> np.ndarray:
    """(K, R, E) straight from results.npz, independently of ProtocolResults."""
    totals = npz["totals"].astype(np.float64)
    if quantity == "total_reward":
        return totals
    if quantity == "regret":
        return npz["optimal"][:, None, None] - totals
    return np.linalg.norm(npz["thetas"].astype(np.float64) - npz["types"][:, None, None, :], axis=-1)


def test_report_files_and_labels(written):
    for name in FIGURES:
        assert (written / f"{name}.png").stat().st_size > 0, name
        assert (written / f"{name}.pdf").read_bytes()[:5] == b"%PDF-", name
    assert not [p.name for p in written.iterdir() if p.name.startswith(".")]  # no temporary file left
    data = json.loads((written / "report.json").read_text())
    assert {run["label"] for run in data["runs"]} == LABELS
    # 10, 100 and 1000 lie beyond these 3 episodes; the last one is always reported
    assert data["episodes"] == [1, 3]
    text = (written / "report.md").read_text()
    for name in FIGURES:
        assert f"]({name}.png)" in text
    assert "### Episode 1" in text and "### Episode 3" in text and "### Episode 10" not in text


def test_table_matches_results_recomputed(written):
    data = json.loads((written / "report.json").read_text())
    text = (written / "report.md").read_text()
    for run in data["runs"]:
        npz = dict(np.load(Path(run["folder"]) / "results.npz"))
        for episode, stats in run["at_episode"].items():
            for statistic in report.STATISTICS:
                per_run = _recomputed(npz, statistic.quantity)[:, :, int(episode) - 1]  # (K, R)
                est = stats[statistic.key]
                assert est["point"] == pytest.approx(_reduce(per_run.mean(1), statistic.over_types), rel=1e-6, abs=1e-9)
                # every resample's run-mean of a type lies between that type's least and greatest run
                lowest, highest = (_reduce(bound, statistic.over_types) for bound in (per_run.min(1), per_run.max(1)))
                where = (run["label"], episode, statistic.key)
                assert lowest - 1e-9 <= est["low"] <= est["high"] <= highest + 1e-9, where
                if statistic.over_types == "mean":  # a mean's percentile interval holds its point
                    assert est["low"] - 1e-9 <= est["point"] <= est["high"] + 1e-9
                assert f"{round(est['point'], statistic.decimals) + 0.0:.{statistic.decimals}f} [" in text
        regret = _recomputed(npz, "regret")
        mean_regret = run["mean_regret"]
        assert mean_regret["point"] == pytest.approx(regret.mean(), rel=1e-6)
        assert mean_regret["low"] <= mean_regret["point"] <= mean_regret["high"]
        assert run["test_phase_s"] == pytest.approx(float(npz["wall_time"]))
        assert run["job_s"] is not None and run["job_s"] >= 0


def test_bootstrap_is_seeded_and_resamples_runs_jointly():
    rng = np.random.default_rng(0)
    blocks = rng.normal(size=(2, 5, 4))  # (G, K, R)
    first = report.bootstrap_over_runs(blocks, n_resamples=300, seed=7)
    assert first == report.bootstrap_over_runs(blocks, n_resamples=300, seed=7)
    assert first != report.bootstrap_over_runs(blocks, n_resamples=300, seed=8)
    # two types that fare oppositely in the two runs: drawn jointly, a resample's worst type never
    # reaches 1 (drawn per type it would: type 0 from run 1 twice, type 1 from run 0 twice)
    opposite = np.array([[[0.0, 1.0], [1.0, 0.0]]])
    estimates = report.bootstrap_over_runs(opposite, n_resamples=500, seed=0)[0]
    assert estimates["min"].high <= 0.5 and estimates["max"].low >= 0.5
    single = report.bootstrap_over_runs(blocks[:, :, :1], n_resamples=300)
    assert np.isnan(single[0]["mean"].low) and single[0]["mean"].point == pytest.approx(blocks[0, :, 0].mean())


def test_duplicate_labels_are_told_apart(sweep, tmp_path):
    """Two copies of one run (same algo, same overrides) get their folders as a suffix."""
    folder = report.find_run_folders(sweep)[0]
    for copy in ("a", "b"):
        shutil.copytree(folder, tmp_path / copy / folder.name)
    labels = [run.label for run in report.load_sweep(tmp_path)]
    assert len(set(labels)) == 2 and all(label.startswith("adaptpool_1 [") for label in labels)
    # a run folder on its own is a sweep of one
    assert [run.folder for run in report.load_sweep(folder)] == [folder]


def test_python_dash_m_runs_the_report(sweep, tmp_path):
    """``python -m rp_torchrl.report`` (the package's __main__), with the figures' options."""
    command = [sys.executable, "-m", "rp_torchrl.report", str(sweep), "--out", str(tmp_path / "out"), "--resamples",
               "99", "--band-resamples", "99", "--colour-scale", "per_panel"]
    done = subprocess.run(command, cwd=REPO, env={**os.environ, **ONE_THREAD}, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == str(tmp_path / "out" / "report.md")
    assert "(99 resamples, seed 0) at up to" in (tmp_path / "out" / "report.md").read_text()


def test_no_runs_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "stray").mkdir()
    (tmp_path / "stray" / "results.npz").write_bytes(b"")
    with pytest.raises(report.NoRunsFound, match=r"results\.npz and .*config\.yaml.*1 results\.npz found without"):
        report.load_sweep(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(tmp_path / "missing")])
    assert exit_info.value.code == 2 and "is not a folder" in capsys.readouterr().err


@pytest.mark.slow  # runs the whole notebook (20 s on a busy host); the figures' functions are tested on their own
# in test_report_figures.py
def test_notebook_draws_the_figures_and_the_table(sweep, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    # the kernel inherits the environment: the sweep to draw, and one thread
    monkeypatch.setenv("RP_SWEEP_DIR", str(sweep))
    for name, value in ONE_THREAD.items():
        monkeypatch.setenv(name, value)
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    nbclient.NotebookClient(notebook, timeout=180, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    outputs = [out for cell in notebook.cells if cell.cell_type == "code" for out in cell.outputs]
    assert not [out for out in outputs if out.output_type == "error"]
    assert sum("image/png" in out.get("data", {}) for out in outputs) == len(FIGURES)
    tables = "".join(out["data"]["text/markdown"] for out in outputs if "text/markdown" in out.get("data", {}))
    assert all(f"| {label} |" in tables for label in LABELS) and "### Episode 3" in tables


def test_failed_and_unreadable_jobs_are_named_and_the_rest_reported(sweep, tmp_path, caplog):
    """A job that left no results.npz (failed, killed) and one whose results.npz is truncated are
    listed by folder in the report; the readable runs are reported as usual."""
    copy = tmp_path / "sweep"
    shutil.copytree(sweep, copy)
    first, second = report.find_run_folders(copy)
    (first / "results.npz").unlink()  # a job that died before writing its results
    killed = copy / "9_oracle" / ".hydra"
    killed.mkdir(parents=True)
    (killed / "config.yaml").write_text("algo:\n  name: oracle\n")
    failed = copy / "10_rand" / ".hydra"
    failed.mkdir(parents=True)
    (failed / "config.yaml").write_text("algo:\n  name: rand\n")
    (failed.parent / "failed.json").write_text('{"error": "config error: eval.runs must be an integer >= 1; got 0"}')
    truncated = tmp_path / "truncated"
    shutil.copytree(sweep, truncated)
    victim = report.find_run_folders(truncated)[1]
    data = (victim / "results.npz").read_bytes()
    (victim / "results.npz").write_bytes(data[: len(data) // 2])
    with caplog.at_level("WARNING", logger="rp_torchrl.report"):
        text = report.write_report(copy, tmp_path / "out", n_resamples=99).read_text()
        truncated_text = report.write_report(truncated, tmp_path / "out2", n_resamples=99).read_text()
    assert f"{first.name}: no results.npz and no recorded failure (killed, or still running)" in text
    assert "9_oracle: no results.npz and no recorded failure" in text
    assert "10_rand: failed: config error: eval.runs must be an integer >= 1; got 0" in text
    assert f"| {report.load_sweep(copy)[0].label} |" in text  # the job that finished is still there
    assert f"{victim.name}: unreadable results.npz" in truncated_text
    assert any(victim.name in message and "skipping" in message for message in caplog.messages)
