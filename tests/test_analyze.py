"""End to end: ``python -m experiments.analyze`` as a subprocess on a tiny grid
sweep, every file of its ``analysis/`` against what ``results.nc`` and
``stats.csv`` say, recomputed here; ``cartq_jax.analyze`` and the library on a
halving search and a PBT folder; and bad input (one line, exit 2)."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
import xarray as xr
from PIL import Image

import cartq_jax as cq
from cartq_jax.sweep import analysis
from cartq_jax.sweep.results import ResultsError
from tests._cli import ROOT, sweep

# 3 alpha x 2 gamma = 6 configurations x 4 seeds of coarse bins, 80 episodes.
GRID = """
[run]
seed = 2
seeds = 4
max_episodes = 80
window = 10
threshold = 60.0
eval_episodes = 0
max_episode_steps = 200

[grid]
alpha = [0.5, 0.1, {schedule = "log", minimum = 0.1, divisor = 25}]
gamma = [0.99, 1.0]
epsilon = [{schedule = "log", minimum = 0.1, divisor = 25}]
bootstrap_terminal = [true]
bins = [[1, 1, 6, 12]]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]
"""
CONFIGS, SEEDS, TARGET = 6, 4, 200.0
FILES = (
    "aggregates.csv",
    "probability_of_improvement.csv",
    "ranks.csv",
    "importance.csv",
    "table.tex",
    "report.md",
    "performance_profile.png",
    "probability_of_improvement.png",
    "importance.png",
)


def analyze(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.analyze", *map(str, args)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("analyze")
    (tmp / "grid.toml").write_text(GRID)
    out = tmp / "grid"
    done = sweep("--config", tmp / "grid.toml", "--out", out, "--workers", 1)
    assert done.returncode == 0, done.stderr[-3000:]
    done = analyze(out)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def _final(out: Path) -> np.ndarray:
    return xr.load_dataset(out / "results.nc")["final_mean"].values.astype(np.float64)  # (configs, seeds)


def test_writes_every_file(grid):
    assert sorted(p.name for p in (grid / "analysis").iterdir()) == sorted(FILES)
    for name in FILES:
        if name.endswith(".png"):
            with Image.open(grid / "analysis" / name) as image:
                assert image.format == "PNG" and image.size[0] >= 400 and image.size[1] >= 250


def test_aggregates_follow_from_results_nc_and_stats_csv(grid):
    table = pd.read_csv(grid / "analysis" / "aggregates.csv")
    per_config = pd.read_csv(grid / "stats.csv").set_index("config")
    final = _final(grid)
    assert sorted(table["config"]) == list(range(CONFIGS)) and (table["seeds"] == SEEDS).all()
    assert np.all(np.diff(table["iqm"]) <= 0)  # best IQM first
    for row in table.itertuples():
        for name in ("median", "iqm", "mean"):  # the same bootstrap as stats.csv
            for suffix in ("", "_ci_low", "_ci_high"):
                assert getattr(row, name + suffix) == pytest.approx(per_config.loc[row.config, f"final_{name}{suffix}"])
        gap = TARGET - np.minimum(final[row.config], TARGET).mean()
        assert row.optimality_gap == pytest.approx(gap)
        assert row.optimality_gap_ci_low <= gap <= row.optimality_gap_ci_high
        assert row.optimality_gap_ci_low >= 0.0 and row.optimality_gap_ci_high <= TARGET


def test_probability_of_improvement_is_mann_whitney_of_final_mean(grid):
    pairs = pd.read_csv(grid / "analysis" / "probability_of_improvement.csv")
    assert list(pairs.columns) == ["config_x", "config_y", "probability", "ci_low", "ci_high"]
    assert len(pairs) == CONFIGS * (CONFIGS - 1)
    final = _final(grid)
    by_pair = pairs.set_index(["config_x", "config_y"])
    for (x, y), row in by_pair.iterrows():
        u = scipy.stats.mannwhitneyu(final[x], final[y], alternative="greater").statistic
        assert row["probability"] == pytest.approx(u / SEEDS**2, abs=1e-9)
        assert row["ci_low"] <= row["probability"] <= row["ci_high"]
        mirror = by_pair.loc[(y, x)]
        assert row["probability"] + mirror["probability"] == pytest.approx(1.0)
        assert row["ci_low"] + mirror["ci_high"] == pytest.approx(1.0)
    ranks = pd.read_csv(grid / "analysis" / "ranks.csv")
    assert len(ranks) == CONFIGS**2
    np.testing.assert_allclose(ranks.groupby("config")["probability"].sum(), 1.0, atol=1e-9)
    np.testing.assert_allclose(ranks.groupby("rank")["probability"].sum(), 1.0, atol=1e-9)


def test_importance_table_and_report(grid):
    importance = pd.read_csv(grid / "analysis" / "importance.csv")
    assert list(importance.columns) == ["hyperparameter", "importance"]
    assert sorted(importance["hyperparameter"]) == ["alpha", "gamma"]  # the varied axes only
    assert importance["importance"].between(0, 1).all() and importance["importance"].sum() == pytest.approx(1.0)
    report = (grid / "analysis" / "report.md").read_text()
    best = pd.read_csv(grid / "analysis" / "aggregates.csv").iloc[0]
    assert f"The best configuration by IQM is [{best['config']}]" in report
    assert f"IQM {best['iqm']:.1f} [{best['iqm_ci_low']:.1f}, {best['iqm_ci_high']:.1f}]" in report
    assert f"{CONFIGS} configurations × {SEEDS} seeds" in report
    not_varied = re.search(r"^Not varied \(one value each\), so without importance: (.*)\.$", report, re.M)
    assert not_varied and {"epsilon", "bootstrap_terminal", "discretizer"} <= set(not_varied.group(1).split(", "))
    pairs = CONFIGS * (CONFIGS - 1) // 2
    table = pd.read_csv(grid / "analysis" / "probability_of_improvement.csv")
    apart = sum(not (r.ci_low <= 0.5 <= r.ci_high) for r in table.itertuples() if r.config_x < r.config_y)
    assert f"Of all {pairs} pairs: {apart} distinguishable, {pairs - apart} not." in report


def test_table_tex_is_booktabs_with_one_row_per_configuration(grid):
    tex = (grid / "analysis" / "table.tex").read_text()
    assert tex.count("\\toprule") == tex.count("\\midrule") == tex.count("\\bottomrule") == 1
    body = tex.split("\\midrule\n", 1)[1].split("\\bottomrule", 1)[0].strip().splitlines()
    assert len(body) == CONFIGS
    table = pd.read_csv(grid / "analysis" / "aggregates.csv")
    for line, row in zip(body, table.itertuples(), strict=True):
        assert line.endswith("\\\\") and line.count("&") == 5
        plain = re.sub(r"\\textbf\{([^}]*)\}", r"\1", line)
        assert plain.startswith(f"{row.config} & ") and f"{row.iqm:.1f} [{row.iqm_ci_low:.1f}, " in plain
        assert "_" not in line.replace("\\_", "") and "α" not in line  # escaped for LaTeX
    assert tex.count("\\textbf{") == 4  # the best of each column


def test_results_analyze_from_python_gives_the_same_files(grid):
    before = {name: (grid / "analysis" / name).read_bytes() for name in FILES if not name.endswith(".png")}
    done = cq.analyze(cq.open_results(grid), overwrite=True)
    assert isinstance(done, analysis.Analysis) and len(done.aggregates) == CONFIGS
    after = {name: (grid / "analysis" / name).read_bytes() for name in before}
    assert after == before  # deterministic: the same seed, the same numbers


def test_bad_input_gets_one_line_and_exit_2(grid, tmp_path):
    running = tmp_path / "running"
    (running / "checkpoint").mkdir(parents=True)
    (running / "config.toml").write_text(GRID)
    empty = tmp_path / "empty"
    empty.mkdir()
    before = {p.name: p.read_bytes() for p in (grid / "analysis").iterdir()}
    for folder in (empty, tmp_path / "missing"):  # the same one-line path as below, without a JAX start-up each
        with pytest.raises(ResultsError, match="not a results folder"):
            analysis.check_folder(folder)
    cases = [
        (running, "still running"),
        (grid, "analysis already exists (pass --overwrite"),
    ]
    command = [sys.executable, "-m", "experiments.analyze"]
    pipes = {"cwd": ROOT, "stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    runs = [subprocess.Popen([*command, str(folder)], **pipes) for folder, _ in cases]  # at once: each starts JAX
    for run, (_, expected) in zip(runs, cases, strict=True):
        _, stderr = run.communicate(timeout=300)
        done = subprocess.CompletedProcess(run.args, run.returncode, "", stderr)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, done.stderr
        assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert {p.name: p.read_bytes() for p in (grid / "analysis").iterdir()} == before
    assert not (empty / "analysis").exists() and not (running / "analysis").exists()


HALVING = GRID.replace("[grid]", '[search]\nmethod = "halving"\nmin_episodes = 20\nheldout_seeds = 3\n\n[grid]')
SPACE = """
[run]
seed = 5
seeds = 2
max_episodes = 40
window = 10
threshold = 50.0
eval_episodes = 0

[search]
method = "pbt"
trials = 5
interval = 20
heldout_seeds = 2

[grid]
bootstrap_terminal = [true]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]

[space]
alpha = {low = 0.05, high = 0.5, log = true}
gamma = {low = 0.9, high = 1.0}
bins = {choices = [[1, 1, 6, 12], [1, 1, 3, 6]]}
"""


def _check_search_results(got, out: Path, name: str) -> None:
    """``run_sweep`` returns every search's folder as a ``SearchResults``, PBT's
    included, equal to the folder read back; a finished one resumes to the same."""
    meta = json.loads((out / "metadata.json").read_text())
    assert isinstance(got, cq.sweep.SearchResults) and got.path == out and got.method == name
    assert got.metadata == meta and got.winner == meta["winner"]
    assert len(got.trials) == len(pd.read_csv(out / "search.csv")) and got.winner in got.trials.index
    if name == "pbt":  # the winner's schedule replayed on the held-out seeds
        assert got.heldout is None and list(got.replay["seed"]) == [2, 3]
        assert got.replay["final_mean"].mean() == pytest.approx(meta["heldout"]["mean"])
        assert got.dataset["returns"].dims == ("member", "seed", "episode")
    else:  # the winner retrained on held-out seeds: a grid of one configuration
        assert got.replay is None and got.dataset is None
        assert got.heldout.path == out / "heldout" and got.heldout.config.run.seeds == 3
    again = cq.run_sweep(out / "config.toml", out, resume=True)  # finished: read back, nothing trained
    assert again.metadata == got.metadata and again.trials.equals(got.trials)
    with pytest.raises(ResultsError, match="a search's folder; read it with open_search"):
        cq.open_results(out)


@pytest.mark.parametrize(("name", "text"), [("halving", HALVING), ("pbt", SPACE)])
def test_search_folders(tmp_path, name, text):
    (tmp_path / "c.toml").write_text(text)
    out = tmp_path / name
    got = cq.run_sweep(tmp_path / "c.toml", out, workers=1)  # in this process: no second JAX start-up
    _check_search_results(got, out, name)
    result = analysis.analyze(out, reps=300)
    assert sorted(p.name for p in (out / "analysis").iterdir()) == sorted(FILES)
    importance = pd.read_csv(out / "analysis" / "importance.csv")
    pairs = pd.read_csv(out / "analysis" / "probability_of_improvement.csv")
    if name == "halving":  # the held-out winner; importance over the grid at the first rung
        heldout = xr.load_dataset(out / "heldout" / "results.nc")["final_mean"].values.reshape(-1)
        assert result.subject.kind == "search" and len(result.aggregates) == 1 and pairs.empty
        assert result.aggregates.iloc[0]["mean"] == pytest.approx(heldout.mean())
        assert sorted(importance["hyperparameter"]) == ["alpha", "gamma"]
        assert "at 20 episodes" in result.subject.trials.score
    else:  # the members, scored by their last window of training episodes
        returns = xr.load_dataset(out / "results.nc")["returns"].values.astype(np.float64)
        last = np.array([[r[np.isfinite(r)][-10:].mean() for r in member] for member in returns])
        np.testing.assert_allclose(result.subject.scores, last, rtol=1e-12)
        assert result.subject.kind == "pbt" and len(result.aggregates) == 5 and len(pairs) == 20
        assert set(importance["hyperparameter"]) <= {"alpha", "gamma", "discretizer"}
    assert not math.isnan(result.aggregates.iloc[0]["iqm"])


def test_optuna_study_gives_the_importance_trials(tmp_path):
    """An Optuna search's importance reads ``study.db``: every trial's sampled parameters, scored at the
    rung all of them reached (here a real SQLite study written as the search writes it)."""
    import optuna

    from cartq_jax.sweep import parse_config

    config = parse_config(SPACE.replace('method = "pbt"', 'method = "optuna"\nsampler = "tpe"'), source="space")
    db = tmp_path / "study.db"
    study = optuna.create_study(study_name="cartq_jax", storage=f"sqlite:///{db}", direction="maximize")
    alpha = optuna.distributions.FloatDistribution(0.05, 0.5, log=True)
    bins = optuna.distributions.CategoricalDistribution(["1·1·6·12", "1·1·3·6"])
    rng = np.random.default_rng(0)
    expected = []
    for t in range(6):
        trial = study.ask({"alpha": alpha, "gamma": optuna.distributions.FloatDistribution(0.9, 1.0), "bins": bins})
        first = float(rng.uniform(10, 50))
        trial.report(first, 20)
        expected.append((trial.params, first))
        if t % 2:
            study.tell(trial, state=optuna.trial.TrialState.PRUNED)
        else:
            trial.report(first + 5, 40)
            study.tell(trial, first + 5)
    trials = analysis._study_trials(db, 20, "score at 20", config)
    assert [(p, v) for p, v in zip(trials.params, trials.values, strict=True)] == expected
    assert set(trials.distributions) == {"alpha", "gamma", "bins"}
    assert "alpha" not in trials.fixed and "gamma" not in trials.fixed and "bootstrap_terminal" in trials.fixed
    table = analysis.importance_table(trials)
    assert sorted(table["hyperparameter"]) == ["alpha", "bins", "gamma"]
    assert table["importance"].sum() == pytest.approx(1.0)
