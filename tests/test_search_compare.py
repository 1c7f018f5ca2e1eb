"""``python -m experiments.search_compare`` end to end, on a tiny grid and space."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from scipy import stats as scipy_stats

from experiments import search_compare

ROOT = Path(__file__).resolve().parents[1]

RUN = """
[run]
seed = 0
seeds = 4
max_episodes = 60
window = 10
eval_episodes = 0
chunk_steps = 400
"""

GRID = """
[grid]
alpha = [{schedule = "log", minimum = 0.1, divisor = 25}, {schedule = "log", minimum = 0.2, divisor = 25}]
epsilon = [{schedule = "log", minimum = 0.1, divisor = 25}]
gamma = [1.0]
bins = [[1, 1, 6, 12], [3, 3, 6, 12]]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]
bootstrap_terminal = [true]
"""

ONE_CONFIG = """
[grid]
bins = [[1, 1, 6, 12]]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]
"""

SPACE = """
[space]
alpha = {schedule = "log", minimum = {low = 0.05, high = 0.5, log = true}, divisor = 25}
gamma = {low = 0.9, high = 1.0}
bins = {choices = [[1, 1, 6, 12], [3, 3, 6, 12]]}
"""

SEARCH = """
[search]
heldout_seeds = 4
min_episodes = 20
reduction_factor = 2
interval = 20
"""


VALID = ", ".join(search_compare.METHODS)


def _compare(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "experiments.search_compare", *map(str, args)],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_every_method_runs_at_a_matched_budget_and_complete_runs_are_reused(tmp_path):
    config = tmp_path / "compare.toml"
    config.write_text(RUN + GRID + SPACE + SEARCH)
    out = tmp_path / "study"
    # A sampler and PBT against the grid (halving and the other samplers run the same code paths and have their
    # own tests: tests/test_search.py, tests/test_samplers.py).
    methods = ("grid", "race", "tpe", "pbt")
    flags = ("--config", config, "--out", out, "--repeats", 2, "--workers", 1, "--methods", *methods)
    flags = (*flags, "--target-share", 0.15)
    done = _compare(*flags)
    assert done.returncode == 0, done.stderr[-3000:]
    for name in ("compare.csv", "summary.csv", "report.md", "plots/anytime.png"):
        assert (out / name).stat().st_size > 0, name

    rows = _rows(out / "compare.csv")
    assert {(r["method"], int(r["repeat"])) for r in rows} == {(m, r) for m in methods for r in (0, 1)}
    metas = {}
    for r in rows:
        assert math.isfinite(float(r["heldout_iqm"]))
        assert float(r["heldout_iqm_ci_low"]) <= float(r["heldout_iqm"]) <= float(r["heldout_iqm_ci_high"])
        meta = json.loads((out / r["method"] / f"repeat-{r['repeat']}" / "metadata.json").read_text())
        assert meta["master_seed"] == int(r["repeat"])  # every repeat has its own seeds
        assert meta["heldout"]["n"] == 4
        assert int(r["agent_steps_search"]) == meta["agent_steps_search"]
        metas[r["method"], int(r["repeat"])] = meta
    for r in rows:
        grid = metas["grid", int(r["repeat"])]["agent_steps_search"]
        assert float(r["share_of_grid"]) == pytest.approx(int(r["agent_steps_search"]) / grid, rel=1e-5)
    for repeat in (0, 1):
        # The Optuna studies stop asking at a quarter of the grid's agent-steps; PBT gets the matched population.
        search = metas["tpe", repeat]["search"]
        assert search["agent_steps"] == int(0.25 * metas["grid", repeat]["agent_steps_search"])
        assert metas["pbt", repeat]["search"]["trials"] == 4 and metas["pbt", repeat]["search"]["interval"] == 20
        assert metas["tpe", repeat]["search"]["pruner"] == "halving"
        race = metas["race", repeat]["search"]
        assert (race["method"], race["episode_rungs"], race["min_episodes"]) == ("race", True, 18)  # 0.3 x 60
    summary = {r["method"]: r for r in _rows(out / "summary.csv")}
    assert list(summary) == list(methods)
    assert summary["grid"]["meets_target"] == "reference"
    assert all(summary[m]["meets_target"].endswith("/2") for m in methods[1:])
    for r in rows:  # the target is read off the anytime curve at --target-share of the grid's agent-steps
        budget = 0.15 * metas["grid", int(r["repeat"])]["agent_steps_search"]
        anytime = _rows(out / r["method"] / f"repeat-{r['repeat']}" / "anytime.csv")
        early = [float(a["iqm"]) for a in anytime if float(a["agent_steps"]) <= budget]
        assert (early[-1] if early else math.nan) == pytest.approx(float(r["iqm_at_target_share"]), nan_ok=True)
        if r["method"] != "grid":
            assert (r["meets_target"] == "true") == bool(early and early[-1] >= float(r["grid_iqm_ci_low"]))
    # What each method reports is right, not only consistent: the grid's winner is its best configuration by
    # final IQM (rliable's 25% trimmed mean, ties to the lower index), and every held-out IQM is that of the
    # seeds the winner was retrained on (results.nc keeps float32; compare.csv rounds).
    iqm = lambda x: float(scipy_stats.trim_mean(x, 0.25))  # noqa: E731
    for r in rows:
        folder = out / r["method"] / f"repeat-{r['repeat']}"
        if r["method"] == "pbt":
            held = [float(h["final_mean"]) for h in _rows(folder / "heldout.csv")]
        else:
            held = xr.open_dataset(folder / "heldout" / "results.nc")["final_mean"].values.reshape(-1)
        assert float(r["heldout_iqm"]) == pytest.approx(iqm(np.asarray(held, float)), rel=1e-6)
        if r["method"] == "grid":
            final = xr.open_dataset(folder / "results.nc")["final_mean"].values.astype(float)  # (config, seed)
            scores = [iqm(f) for f in final]
            assert int(r["winner"]) == scores.index(max(scores))
    report = (out / "report.md").read_text()
    assert "plots/anytime.png" in report and "## Verdict" in report
    assert all(f"**{m}**" in report for m in methods[1:])

    # A second invocation reads every complete folder back: no training.
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/repeat-*/metadata.json")}
    assert len(stamps) == 8
    again = _compare(*flags)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stderr.count("reusing") == 8 and "training ->" not in again.stderr
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert _rows(out / "compare.csv") == rows


@pytest.mark.parametrize(
    "flags, message",
    [
        (("--methods", "grid", "sobol"), f"--methods: unknown method 'sobol'; valid methods: {VALID}"),
        (("--repeats", "0"), "--repeats must be >= 1, got 0"),
        (("--budget-fraction", "0"), "--budget-fraction must be in (0, 1], got 0.0"),
        (("--budget-fraction", "1.5"), "--budget-fraction must be in (0, 1], got 1.5"),
        (("--target-share", "0"), "--target-share must be in (0, 1], got 0.0"),
    ],
)  # fmt: skip
def test_bad_flags_get_one_line_and_exit_2(tmp_path, capsys, flags, message):
    assert search_compare.main(["--out", str(tmp_path / "x"), *flags]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"error: {message}"]
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "text, message",
    [
        (RUN + GRID + SEARCH, "needs a [space] table"),
        (RUN + ONE_CONFIG + SPACE + SEARCH, "needs a [grid] with several configurations"),
    ],
)  # fmt: skip
def test_a_config_that_does_not_fit_gets_one_line_and_exit_2(tmp_path, capsys, text, message):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    assert search_compare.main(["--config", str(config), "--out", str(tmp_path / "x")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {config}: ") and message in lines[0]
    assert not (tmp_path / "x").exists()


def test_bad_input_from_the_command_line_exits_2(tmp_path):
    done = _compare("--out", tmp_path / "x", "--methods", "annealing", timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [f"error: --methods: unknown method 'annealing'; valid methods: {VALID}"]
    assert not (tmp_path / "x").exists()
