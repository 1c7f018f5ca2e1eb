"""``python -m experiments.halving_study`` end to end, on a small grid."""

import json
import subprocess
import sys
from pathlib import Path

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


def test_bad_caveat_seeds_get_one_line_and_exit_2(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "experiments.halving_study", "--out", tmp_path / "x", "--caveat-seeds", "40"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["error: --caveat-seeds must be a multiple of 16 and >= 32, got 40"]
    assert not (tmp_path / "x").exists()
