"""``python -m experiments.halving_study`` end to end, on a small grid: its
halving run and its replays on seed groups held against the rules
(``tests/_oracles.py``) on the grid's own curves."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as scipy_stats

import cartq_jax as cq
from experiments import halving_study
from tests import _oracles as oracle
from tests._cli import rows

ROOT = Path(__file__).resolve().parents[1]

GRID = """
[run]
seed = 5
max_episodes = 60
window = 10
eval_episodes = 2
chunk_steps = 400

[grid]
alpha = [0.5, 0.1]
epsilon = [{schedule = "log", minimum = 0.1, divisor = 25}]
gamma = [1.0]
bootstrap_terminal = [true, false]
discretizer = [
    {bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]},
]
"""


def test_the_study_compares_halving_with_the_grid_and_measures_the_caveat(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID)
    out = tmp_path / "study"
    done = subprocess.run(
        [sys.executable, "-m", "experiments.halving_study", "--config", grid, "--out", out,
         "--caveat-seeds", "32", "--min-episodes", "10"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    report = (out / "report.md").read_text()
    grid_meta = json.loads((out / "grid" / "metadata.json").read_text())
    halving_meta = json.loads((out / "halving" / "metadata.json").read_text())
    share = halving_meta["agent_steps_search"] / grid_meta["agent_steps_search"]
    assert 0 < share < 1 and f"{share:.1%}" in report
    assert f"{halving_meta['heldout']['iqm']:.1f}" in report
    caveat = json.loads((out / "caveat.json").read_text())
    assert caveat["seeds"] == 32 and len(caveat["groups"]) == 2
    assert "groups" in report and "dropped it in" in report
    ladder = oracle.rungs(10, 3, 60)
    # The halving run decides what the rules say of the grid run's curves (the same 16 tuning seeds).
    grid_curves = _curves(out / "grid", 16)
    expected = oracle.successive_halving(grid_curves, range(4), ladder, 0, 3, "iqm")
    searched = rows(out / "halving" / "search.csv")
    assert [(r["status"], int(r["rung_reached"])) for r in searched] == [
        (expected[c].status, expected[c].rung_reached) for c in range(4)
    ]
    assert halving_meta["winner"] == oracle.winner(expected, 60)
    # Each group's replay picks what the rules pick on that group's 16 seeds, and is scored on the others.
    data = cq.open_results(out / "caveat").dataset
    final = data["final_mean"].values.astype(float)  # (config, seed)
    iqm = lambda x: float(scipy_stats.trim_mean(x, 0.25))  # noqa: E731
    assert caveat["best"] == int(np.argmax([iqm(f) for f in final]))
    for group in caveat["groups"]:
        inside = np.arange(16 * group["group"], 16 * group["group"] + 16)
        outside = np.setdiff1d(np.arange(32), inside)
        curves = _curves(out / "caveat", 16, inside)
        picks = oracle.successive_halving(curves, range(4), ladder, 0, 3, "iqm")
        pick = oracle.winner(picks, 60)
        assert group["halving_pick"] == pick
        assert group["halving_agent_steps"] == sum(curves.config_steps(c, picks[c].rung_reached) for c in range(4))
        assert group["grid_agent_steps"] == sum(curves.config_steps(c, 60) for c in range(4))
        assert group["grid_pick"] == int(np.argmax([iqm(f[inside]) for f in final]))
        assert group["halving_pick_iqm_outside"] == pytest.approx(iqm(final[pick, outside]), rel=1e-12)
        # The races replayed on the same group pick what the oracle's race picks (over seeds alone, the first
        # setting; in two dimensions from 18 episodes, the 300 of 1000 scaled to 60, the fifth).
        for k, race_ladder in ((0, [60]), (4, oracle.rungs(18, 3, 60))):
            settings = caveat["races"][k]["settings"]
            _, stages = oracle.race(
                curves, 4, race_ladder, min_seeds=2, step_seeds=1, max_seeds=16, confidence=0.95, metric="iqm",
                seed=group["group"], test=settings["test"],
            )  # fmt: skip
            assert caveat["races"][k]["rows"][group["group"]]["pick"] == stages[-1]["incumbent"]
    assert [r["settings"] for r in caveat["races"]] == [
        {**r, **({"min_episodes": r["min_episodes"] * 60 // 1000} if "min_episodes" in r else {})}
        for r in halving_study.RACES
    ]
    assert "## Racing over seeds" in report and "## Rung metrics" in report
    assert [t["episodes"] for t in caveat["taus"]] == sorted(
        {max(1, e * 60 // 1000) for e in halving_study.TAU_EPISODES}
    )


def _curves(folder: Path, seeds: int, inside: np.ndarray | None = None) -> oracle.Curves:
    data = cq.open_results(folder).dataset
    returns, lengths = data["episode_return"].values, data["episode_length"].values  # (config, seed, episode)
    if inside is not None:
        returns, lengths = returns[:, inside], lengths[:, inside]
    episodes = returns.shape[-1]
    return oracle.Curves(
        returns.reshape(-1, episodes).astype(float), lengths.reshape(-1, episodes).astype(np.int64), seeds, 10
    )


def test_bad_caveat_seeds_get_one_line_and_exit_2(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "experiments.halving_study", "--out", tmp_path / "x", "--caveat-seeds", "40"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["error: --caveat-seeds must be a multiple of 16 and >= 32, got 40"]
    assert not (tmp_path / "x").exists()
