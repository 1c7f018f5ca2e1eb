"""End to end: ``python -m experiments.compare`` as a subprocess on a tiny grid;
its report.md against what its own summary.csv, stats.csv and results.nc say,
recomputed here, and its plots; plus the statistics and figure builders it
added to the library."""

import dataclasses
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

from cartq_jax import stats
from cartq_jax.sweep import plots
from tests._cli import bad_out_runs

ROOT = Path(__file__).resolve().parents[1]
SEED = 3
SEEDS = 4
EPISODES = 60
ALGORITHMS = ["q_learning", "sarsa", "expected_sarsa"]
REPRESENTATIONS = ["1·1·6·12 bins", "boxes162"]  # the names report.md gives the grid's two entries
# 3 algorithms x 2 representations x 2 alpha = 12 configurations x 4 seeds = 48 agents, 60 episodes each.
GRID = f"""
[run]
seed = {SEED}
seeds = {SEEDS}
max_episodes = {EPISODES}
window = 20
threshold = 40.0
eval_episodes = 2

[grid]
algorithm = {ALGORITHMS!r}
alpha = [0.1, {{schedule = "log", minimum = 0.1, divisor = 25}}]
epsilon = [{{schedule = "log", minimum = 0.1, divisor = 25}}]
discretizer = [
    {{bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]}},
    "boxes162",
]
""".replace("'", '"')


def compare(*args, cwd=ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.compare", "--no-progress", "--workers", "1", *map(str, args)],
        cwd=cwd, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("compare")
    grid = tmp / "grid.toml"
    grid.write_text(GRID)
    out = tmp / "out"
    done = compare("--config", grid, "--out", out)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


# ------------------------------------------------------------ recomputed here


def _representation(row: pd.Series) -> str:
    return "boxes162" if isinstance(row["edges"], str) and row["edges"] else f"{row['bins']} bins"


def _per_config(out: Path) -> pd.DataFrame:
    """One row per configuration: algorithm, representation, the IQM of
    summary.csv's final means and stats.csv's CI of it."""
    agents = pd.read_csv(out / "summary.csv", dtype=str)
    table = pd.read_csv(out / "stats.csv", dtype=str).set_index("config")
    rows = []
    for c, group in agents.groupby(agents["config"].astype(int)):
        first = group.iloc[0]
        rows.append(
            {
                "config": c,
                "algorithm": first["algorithm"],
                "representation": _representation(first),
                "alpha": first["alpha"],
                "iqm": stats.iqm(group["final_mean"].astype(float).to_numpy()),
                "low": float(table.loc[str(c), "final_iqm_ci_low"]),
                "high": float(table.loc[str(c), "final_iqm_ci_high"]),
                "stats_iqm": float(table.loc[str(c), "final_iqm"]),
            }
        )
    return pd.DataFrame(rows).set_index("config")


def _cells(per: pd.DataFrame) -> dict[tuple[str, str], int]:
    """(algorithm, representation) -> its best configuration: highest IQM, the first on ties."""
    cells = {}
    for (algorithm, representation), group in per.groupby(["algorithm", "representation"]):
        cells[algorithm, representation] = int(group["iqm"].idxmax())
    return cells


def _ci(value: float, low: float, high: float) -> str:
    return f"{value:.1f} (95% CI {low:.1f}–{high:.1f})"


def _table(report: str, heading: str) -> list[list[str]]:
    """The cells of the first markdown table after ``heading``, header row first."""
    section = report.split(heading, 1)[1].splitlines()
    start = next(i for i, line in enumerate(section) if line.startswith("|"))
    block = []
    for line in section[start:]:
        if not line.startswith("|"):
            break
        block.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return [block[0], *block[2:]]  # without the |---| row


def _auc(out: Path) -> np.ndarray:
    ds = xr.load_dataset(out / "results.nc")
    returns = ds.episode_return.values.astype(np.float64)
    held = np.where(np.isnan(returns), ds.final_mean.values[..., None], returns)
    return held.mean(axis=-1)  # (configs, seeds)


# ----------------------------------------------------------------------- tests


def _final_means(out: Path) -> np.ndarray:
    return xr.load_dataset(out / "results.nc").final_mean.values.astype(np.float64)  # (configs, seeds)


def test_report_winners_and_table_follow_from_the_results(run):
    report = (run / "report.md").read_text()
    per = _per_config(run)
    final = _final_means(run)
    assert np.allclose(per["iqm"], per["stats_iqm"], rtol=1e-6)  # stats.csv's IQM is summary.csv's
    cells = _cells(per)

    winners = _table(report, "## Winner per representation")
    assert [row[0] for row in winners[1:]] == REPRESENTATIONS
    for r, row in enumerate(winners[1:]):
        scores = {a: per.loc[cells[a, row[0]]] for a in ALGORITHMS}
        order = sorted(ALGORITHMS, key=lambda a: (-scores[a]["iqm"], ALGORITHMS.index(a)))
        best = scores[order[0]]
        assert row[1] == f"`{order[0]}` (α={best['alpha']})"
        assert row[2] == _ci(best["iqm"], best["low"], best["high"])
        runner = scores[order[1]]
        assert row[4] == f"`{order[1]}`: " + _ci(runner["iqm"], runner["low"], runner["high"])
        # Not distinguishable: the CI of P(winner > a) over the two cells' seeds contains 0.5.
        rng = np.random.default_rng(np.random.SeedSequence([SEED, 11, r]))
        tied = []
        for a in order[1:]:
            x, y = final[cells[order[0], row[0]]], final[cells[a, row[0]]]
            p, low, high = stats.probability_of_improvement(x, y, reps=2000, rng=rng)
            u = scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
            assert p == pytest.approx(u / SEEDS**2)  # Mann-Whitney
            if low <= 0.5 <= high:
                tied.append(a)
        assert row[5] == (", ".join(f"`{a}`" for a in tied) if tied else "none: a clear winner")

    table = _table(report, "## Final return: algorithm × representation")
    assert table[0] == ["algorithm", *REPRESENTATIONS]
    assert [row[0] for row in table[1:]] == [f"`{a}`" for a in ALGORITHMS]
    for r, representation in enumerate(REPRESENTATIONS):
        # The best of the column in bold: the highest IQM, the first algorithm on ties.
        column = [per.loc[cells[a, representation], "iqm"] for a in ALGORITHMS]
        bold = ALGORITHMS[int(np.argmax(column))]
        for row in table[1:]:
            algorithm = row[0].strip("`")
            s = per.loc[cells[algorithm, representation]]
            value = f"**{s['iqm']:.1f}**" if algorithm == bold else f"{s['iqm']:.1f}"
            assert row[1 + r] == f"{value} [{s['low']:.1f}–{s['high']:.1f}] (α={s['alpha']})"
    assert f"12 configurations × {SEEDS} seeds = 48 agents" in report
    assert "![Algorithm × representation heatmap](plots/algorithm_heatmap.png)" in report


def test_ranking_and_its_distinguishable_pairs_follow_from_results_nc(run):
    report = (run / "report.md").read_text()
    per = _per_config(run)
    cells = _cells(per)
    auc = _auc(run)
    ranked, scores = {}, {}
    for a in ALGORITHMS:
        scores[a] = auc[[cells[a, r] for r in REPRESENTATIONS]].T  # (seeds, representations)
        low, high = stats.bootstrap_ci(scores[a], stats.iqm, reps=2000, rng=np.random.default_rng(SEED))
        ranked[a] = (
            float(stats.iqm(scores[a])),
            low,
            high,
            [float(stats.iqm(auc[cells[a, r]])) for r in REPRESENTATIONS],
        )
    # P(a > b) on the AUC, per representation, averaged: Mann-Whitney; its CI from the stratified bootstrap.
    p, low, high = stats.probability_of_improvement_matrix(
        [scores[a] for a in ALGORITHMS], reps=2000, rng=np.random.default_rng(np.random.SeedSequence([SEED, 10]))
    )
    for i, a in enumerate(ALGORITHMS):
        for j, b in enumerate(ALGORITHMS):
            if i != j:
                u = [
                    scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
                    for x, y in zip(scores[a].T, scores[b].T, strict=True)
                ]
                assert p[i, j] == pytest.approx(np.mean(u) / SEEDS**2)
    mean_p = {a: (p[i].sum() - 0.5) / (len(ALGORITHMS) - 1) for i, a in enumerate(ALGORITHMS)}
    order = sorted(ALGORITHMS, key=lambda a: (-mean_p[a], -ranked[a][0], ALGORITHMS.index(a)))

    rows = _table(report, "## Sample efficiency")
    assert rows[0][:4] == ["rank", "algorithm", "IQM of the mean return per episode", "mean P(a > others)"]
    assert [row[1] for row in rows[1:]] == [f"`{a}`" for a in order]
    for rank, (row, a) in enumerate(zip(rows[1:], order, strict=True), 1):
        point, lo, hi, per_representation = ranked[a]
        assert row[0] == str(rank) and row[2] == _ci(point, lo, hi) and row[3] == f"{mean_p[a]:.2f}"
        assert row[4:] == [f"{v:.1f}" for v in per_representation]

    def pairs(label: str) -> set[frozenset[str]]:
        line = re.search(rf"^- {label} \(the 95% CI of P\(a > b\) [a-z ]+0\.5\): (.*)\.$", report, re.M).group(1)
        if line == "none":
            return set()
        return {frozenset(re.findall(r"`([a-z_]+)`", pair)) for pair in line.split("; ")}

    tied, apart = pairs("Not distinguishable"), pairs("Distinguishable")
    every = {frozenset((a, b)) for i, a in enumerate(ALGORITHMS) for b in ALGORITHMS[i + 1 :]}
    assert tied | apart == every and not tied & apart
    index = {a: i for i, a in enumerate(ALGORITHMS)}
    for pair in every:
        a, b = sorted(pair)
        contains = low[index[a], index[b]] <= 0.5 <= high[index[a], index[b]]
        assert (pair in tied) == contains, (a, b)
    # Distinguishable pairs read "better above worse", with P(better > worse) and its CI.
    for better, worse, shown in re.findall(r"`([a-z_]+)` above `([a-z_]+)` \((P = [^)]*)\)", report):
        i, j = index[better], index[worse]
        assert p[i, j] > 0.5 and shown == f"P = {p[i, j]:.2f} [{low[i, j]:.2f}, {high[i, j]:.2f}]"


def test_plots_are_valid_pngs(run):
    for name in ("algorithm_curves.png", "algorithm_heatmap.png", "learning_curves.png"):
        path = run / "plots" / name
        with Image.open(path) as image:
            image.verify()
        with Image.open(path) as image:
            assert image.format == "PNG" and image.size[0] >= 600 and image.size[1] >= 400
    report = (run / "report.md").read_text()
    assert "![Learning curves per algorithm](plots/algorithm_curves.png)" in report


def test_resume_of_a_finished_run_only_rewrites_the_report(run):
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    done = compare("--resume", "--out", run)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "trained" not in done.stderr  # nothing trained again
    after = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert after == before  # the same report and plots, byte for byte
    changed = compare("--resume", "--out", run, "--run.max-episodes", "7")  # refused, as experiments.sweep does
    assert changed.returncode == 2 and changed.stderr.count("\n") == 1, changed.stderr
    assert "--resume with a changed [run] (max_episodes: " in changed.stderr and " -> 7)" in changed.stderr
    assert {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


BAD_INPUT = [
    (("--config", "{tmp}/missing.toml"), "cannot read config file"),
    (("--run.seeds", "0"), "run.seeds must be >= 1"),
    (("--coordinator-address", "localhost:1234", "--num-processes", "2"), "runs in one process"),
    (("--resume",), "nothing to resume (no config.toml)"),
]


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory) -> dict:
    """Every command line of :data:`BAD_INPUT` in one subprocess (:func:`tests._cli.run_many`),
    each with a folder of its own: ``{args: (out, result)}``."""
    return bad_out_runs(tmp_path_factory, "experiments.compare", BAD_INPUT)


@pytest.mark.parametrize(("args", "expected"), BAD_INPUT)
def test_bad_input_gets_one_line_and_exit_2(bad_runs, args, expected):
    out, done = bad_runs[args]
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], done.stderr
    assert not out.exists() or not any(out.iterdir())


def test_existing_results_are_not_overwritten(run):
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    done = compare("--out", run)
    assert done.returncode == 2 and "already holds results" in done.stderr.strip().splitlines()[0]
    assert {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def _made_up(p: list[list[float]], half: float) -> np.ndarray:
    """(3, k, k): P(a > b) and a CI of +-half around it (mirrored below the diagonal)."""
    p = np.asarray(p)
    return np.stack([p, p - half, p + half])


def test_the_ranking_statements_follow_the_intervals(run):
    # The same report with a made-up P(a > b), so that both statements have pairs.
    import cartq_jax as cq
    from experiments import compare as compare_lib

    n = compare_lib.compare(cq.open_results(run))
    # In ALGORITHMS order: q_learning beats both; sarsa and expected_sarsa cannot be told apart.
    made_up = _made_up([[0.5, 0.9, 0.8], [0.1, 0.5, 0.45], [0.2, 0.55, 0.5]], 0.08)
    text = compare_lib.report(dataclasses.replace(n, improvement=made_up))
    assert (
        "- Not distinguishable (the 95% CI of P(a > b) contains 0.5): `expected_sarsa` and `sarsa` "
        "(P = 0.55 [0.47, 0.63]).\n" in text
    )
    assert (
        "- Distinguishable (the 95% CI of P(a > b) excludes 0.5): `q_learning` above `expected_sarsa` "
        "(P = 0.80 [0.72, 0.88]); `q_learning` above `sarsa` (P = 0.90 [0.82, 0.98]).\n" in text
    )
    rows = _table(text, "## Sample efficiency")
    assert [row[1] for row in rows[1:]] == ["`q_learning`", "`expected_sarsa`", "`sarsa`"]  # mean P: .85, .35, .28
    apart = _made_up([[0.5, 0.1, 0.2], [0.9, 0.5, 0.3], [0.8, 0.7, 0.5]], 0.05)
    text = compare_lib.report(dataclasses.replace(n, improvement=apart))
    assert "- Not distinguishable (the 95% CI of P(a > b) contains 0.5): none.\n" in text
    assert [row[1] for row in _table(text, "## Sample efficiency")[1:]] == [
        "`expected_sarsa`",
        "`sarsa`",
        "`q_learning`",
    ]


# ------------------------------------------------- what compare added to the library


def test_intervals_overlap_and_iqm_with_ci():
    overlap = stats.intervals_overlap([0.0, 1.0, 3.0, np.nan], [2.0, 2.5, 4.0, 1.0])
    assert overlap.tolist() == [
        [True, True, False, False],
        [True, True, False, False],
        [False, False, True, False],
        [False, False, False, False],
    ]
    scores = np.random.default_rng(0).normal(size=(6, 3))
    point, low, high = stats.iqm_with_ci(scores, reps=500, seed=7)
    assert point == stats.iqm(scores)
    assert (low, high) == stats.bootstrap_ci(scores, stats.iqm, reps=500, rng=np.random.default_rng(7))
    assert np.isnan(stats.iqm_with_ci(np.empty((0,)))).all()


def test_area_under_curve_holds_stopped_agents():
    returns = np.array([[1.0, 2.0, 3.0, np.nan], [4.0, 4.0, 4.0, 4.0]])
    assert stats.area_under_curve(returns).tolist() == [2.0, 4.0]
    assert stats.area_under_curve(returns, fill=[10.0, 0.0]).tolist() == [4.0, 4.0]


def test_comparison_heatmap_outlines_each_columns_best():
    table = np.array([[1.0, 5.0, np.nan], [2.0, 5.0, np.nan]])
    fig = plots.comparison_heatmap_figure(
        table, ["a", "b"], ["x", "y", "z"], low=table - 1, high=table + 1, notes=[["n"] * 3, ["m"] * 3]
    )
    (ax,) = [a for a in fig.axes if a.get_images()]
    outlined = sorted((round(p.get_x() + 0.48), round(p.get_y() + 0.48)) for p in ax.patches)
    assert outlined == [(0, 1), (1, 0)]  # (column, row): b in x; a in y (the first of a tie); none in z
    texts = [t.get_text() for t in ax.texts]
    assert "[1–3]" in texts and texts.count("no data") == 2
