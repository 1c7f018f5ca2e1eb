"""End to end: ``python -m experiments.paper`` as a subprocess; its paper.csv
and report.md against what its own results.nc says, computed here."""

import csv
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from tests._cli import bad_out_runs

ROOT = Path(__file__).resolve().parents[1]
# A low threshold (24 on the 100-episode mean) that some seeds cross and some do not.
SMALL = ("--seeds", "8", "--run.max-episodes", "150", "--run.threshold", "24", "--run.eval-episodes", "3")


def paper(*args, cwd=ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.paper", "--no-progress", "--workers", "1", *map(str, args)],
        cwd=cwd, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


@pytest.fixture(scope="module")
def compared(tmp_path_factory) -> tuple[Path, Path]:
    """A paper run compared with a small sweep given by --compare."""
    tmp = tmp_path_factory.mktemp("paper")
    sweep = tmp / "sweep"
    done = subprocess.run(
        [sys.executable, "-m", "experiments.sweep", "--config", "experiments/configs/tiny.toml", "--out", sweep,
         "--no-progress", "--workers", "1", "--run.max-episodes", "60", "--run.window", "20"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp / "paper"
    done = paper("--out", out, *SMALL, "--compare", sweep)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, sweep


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_paper_csv_holds_what_results_nc_says(compared):
    out, _ = compared
    ds = xr.load_dataset(out / "results.nc").isel(config=0)
    rows = _rows(out / "paper.csv")
    assert [int(r["seed"]) for r in rows] == list(range(8))
    for s, row in enumerate(rows):
        agent = ds.isel(seed=s)
        ett = int(agent.episodes_to_threshold)
        assert row["episodes_to_threshold"] == ("" if ett < 0 else str(ett))
        assert row["steps_to_threshold"] == ("" if ett < 0 else str(int(agent.steps_to_threshold)))
        assert int(row["episodes"]) == int(agent.episodes) and int(row["steps"]) == int(agent.steps)
        returns = agent.episode_return.values[: int(agent.episodes)]
        assert float(row["final_mean"]) == pytest.approx(returns[-100:].mean(), abs=0.006)
        assert float(row["eval_official_mean"]) == pytest.approx(float(agent.eval_mean), abs=0.006)
        assert row["solved_official"] == str(float(agent.eval_mean) >= 475).lower()
        # A seed that crossed stopped right there (stop_on_threshold), with the mean over its last 100 >= 24.
        if ett >= 0:
            assert int(agent.episodes) == ett and returns[ett - 100 : ett].mean() >= 24.0
            assert int(agent.steps) == int(agent.steps_to_threshold) == int(agent.episode_length.values[:ett].sum())
        else:
            assert int(agent.episodes) == 150
    crossed = [r["episodes_to_threshold"] != "" for r in rows]
    assert 0 < sum(crossed) < len(crossed)  # both branches of the report


def test_report_numbers_follow_from_the_results(compared):
    out, sweep = compared
    ds = xr.load_dataset(out / "results.nc").isel(config=0)
    report = (out / "report.md").read_text()
    ett = ds.episodes_to_threshold.values
    crossed = ett[ett >= 0]
    assert f"**{len(crossed)} of 8**" in report
    assert f"median {np.median(crossed):.0f} (95% CI" in report
    steps = ds.steps_to_threshold.values[ett >= 0]
    assert f"median {np.median(steps):,.0f}, range {steps.min():,.0f}–{steps.max():,.0f}." in report
    k = np.median(crossed)
    # ε of the paper's schedule, 1 − 1e-5·episode, at the median crossing episode.
    assert f"At the median crossing episode ({k:,.0f}) the paper's ε is {1 - 1e-5 * k:.3f}" in report
    solved = int((ds.eval_mean.values >= 475).sum())
    assert f"**{solved} of 8** final tables score a mean ≥ 475" in report
    greedy = ds.eval_mean.values
    assert f"mean over seeds {greedy.mean():.1f}, median {np.median(greedy):.1f}" in report
    official = xr.load_dataset(out / "official" / "results.nc").isel(config=0)
    assert f"**{int((official.episodes_to_threshold.values >= 0).sum())} of 8**" in report

    stats = pd.read_csv(sweep / "stats.csv")
    best = stats.iloc[int(np.argmax(stats["final_iqm"].to_numpy()))]
    assert f"The best configuration of `{sweep}`" in report
    assert f"final IQM {best['final_iqm']:.1f} (95% CI {best['final_iqm_ci_low']:.1f}–" in report
    assert "No default sweep" not in report


def test_resume_of_a_finished_paper_run_gives_the_same_files(compared, tmp_path):
    out, sweep = compared
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*.csv")}
    done = paper("--resume", "--out", out, "--compare", sweep)
    assert done.returncode == 0, done.stderr[-3000:]
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*.csv")} == before
    assert (out / "report.md").read_text().count("The best configuration of") == 1
    changed = paper("--resume", "--out", out, "--run.max-episodes", "7")  # refused, as experiments.sweep does
    assert changed.returncode == 2 and changed.stderr.count("\n") == 1, changed.stderr
    assert "--resume with a changed [run] (max_episodes: " in changed.stderr and " -> 7)" in changed.stderr
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*.csv")} == before


def test_without_compare_the_report_says_how_to_add_it(tmp_path):
    # Run from a folder with no results/: nothing found, and the report names --compare.
    out = tmp_path / "p"
    done = paper("--out", out, "--seeds", "2", "--run.max-episodes", "20", "--run.eval-episodes", "1", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    report = (out / "report.md").read_text()
    assert "No default sweep to compare with" in report and "--compare" in report
    assert re.search(r"No seed crossed 1000 within 20 episodes", report)


BAD_INPUT = [
    (("--coordinator-address", "localhost:1234", "--num-processes", "2"), "runs in one process"),
    (("--compare", "{tmp}"), "not a results folder (no stats.csv)"),
    (("--run.seeds", "0"), "run.seeds must be >= 1"),
]


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory) -> dict:
    """Every command line of :data:`BAD_INPUT` in one subprocess (:func:`tests._cli.run_many`),
    each with a folder of its own: ``{args: (out, result)}``."""
    return bad_out_runs(tmp_path_factory, "experiments.paper", BAD_INPUT)


@pytest.mark.parametrize(("args", "expected"), BAD_INPUT)
def test_bad_input_gets_one_line_and_exit_2(bad_runs, args, expected):
    out, done = bad_runs[args]
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], done.stderr
    assert not out.exists()
