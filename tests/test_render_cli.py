"""Tests of ``python -m experiments.render`` (run as a subprocess) and of
:func:`cartq_jax.render.render_policy`: a learned policy visibly balances, a
random one visibly falls, and bad input gets one line and exit code 2."""

from __future__ import annotations

import csv
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

import cartq_jax as cq
from cartq_jax.render import render_policy

ROOT = Path(__file__).resolve().parents[1]

BINS = (1, 1, 6, 12)
BOUNDS = ((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665))
SCHEDULE = {"schedule": "log", "minimum": 0.1, "divisor": 25}
SEEDS = 6
EPISODES = 300

POLE_RGB = (202, 152, 101)  # cartq_jax.render._COLOR_POLE
FAIL_RGB = (232, 34, 27)  # cartq_jax.render._COLOR_POLE_FAIL


def render_cli(*args, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.render", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))},
    )


def reported_length(proc: subprocess.CompletedProcess) -> int:
    assert proc.returncode == 0, proc.stderr
    match = re.search(r"episode length (\d+) steps", proc.stdout)
    assert match, proc.stdout
    return int(match.group(1))


def frame_rgb(path: Path, index: int) -> np.ndarray:
    with Image.open(path) as img:
        img.seek(index)
        return np.asarray(img.convert("RGB"))


def count_pixels(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 25) -> int:
    diff = np.abs(rgb.astype(np.int16) - np.asarray(colour, dtype=np.int16))
    return int(np.all(diff <= tol, axis=-1).sum())


def check_gif(path: Path, length: int, stride: int) -> int:
    """Assert ``path`` is an animated GIF of the ``length + 1`` episode frames
    (the states acted in plus the final one) at ``stride``; return n_frames."""
    with Image.open(path) as img:
        assert img.format == "GIF"
        assert img.is_animated
        assert img.n_frames == math.ceil((length + 1) / stride)
        assert img.info["duration"] == round(1000 * 0.02 * stride)  # real time
        return img.n_frames


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict:
    """A quickly trained agent that balances, and its table saved as .npz."""
    hp = cq.make_hparams(
        bins=BINS,
        bounds=BOUNDS,
        gamma=1.0,
        alpha=SCHEDULE,
        epsilon=SCHEDULE,
        bootstrap_terminal=True,
        max_episodes=EPISODES,
    )
    state = cq.train_batch(jax.random.split(jax.random.key(0), SEEDS), cq.stack([hp] * SEEDS))
    final = np.nanmean(np.asarray(state.returns)[:, -20:], axis=1)
    best = int(np.argmax(final))
    assert final[best] >= 400, final  # training itself works
    q = np.asarray(state.q_table[best])[: int(np.prod(BINS))]
    path = tmp_path_factory.mktemp("table") / "learned.npz"
    np.savez(path, q=q, bins=np.asarray(BINS), bounds=np.asarray(BOUNDS))
    return {"q": q, "npz": path}


def test_learned_policy_visibly_balances(trained, tmp_path):
    out = tmp_path / "x.gif"
    proc = render_cli("--q-table", trained["npz"], "--out", out)
    length = reported_length(proc)
    assert str(out) in proc.stdout
    assert length >= 200
    n = check_gif(out, length, stride=2)
    # The pole is drawn in its normal colour from first to last frame: it never fell.
    for k in (0, n // 2, n - 1):
        rgb = frame_rgb(out, k)
        assert count_pixels(rgb, POLE_RGB) > 100
        assert count_pixels(rgb, FAIL_RGB) == 0


def test_random_policy_visibly_falls(tmp_path):
    out = tmp_path / "r.gif"
    proc = render_cli("--random", "--out", out, "--stride", 1)
    length = reported_length(proc)
    assert length < 100
    n = check_gif(out, length, stride=1)
    assert count_pixels(frame_rgb(out, 0), POLE_RGB) > 100  # starts upright
    assert count_pixels(frame_rgb(out, n - 1), FAIL_RGB) > 100  # ends fallen (red pole)


def _write_results(folder: Path, good_q: np.ndarray) -> None:
    """A sweep-like results folder: configuration 1 seed 1 holds the learned
    table; every other table is random."""
    folder.mkdir()
    rng = np.random.default_rng(1)
    rows = int(np.prod(BINS))
    noise = [rng.standard_normal((2, rows, 2)).astype(np.float32) for _ in range(2)]
    noise[1][1] = good_q
    arrays = {}
    for c in range(2):
        arrays[f"q_{c}"] = noise[c]
        arrays[f"bins_{c}"] = np.asarray(BINS, dtype=np.int32)
        arrays[f"bounds_{c}"] = np.asarray(BOUNDS)
    np.savez(folder / "q_tables.npz", **arrays)
    with open(folder / "stats.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["config", "alpha", "final_iqm", "success_rate"])
        w.writerows([[0, 0.5, 20.5, 0.0], [1, 0.1, 480.0, 1.0]])
    with open(folder / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["config", "alpha", "seed", "final_mean", "eval_mean"])
        w.writerows([[0, 0.5, 0, 20, 600], [0, 0.5, 1, 21, ""], [1, 0.1, 0, 470, 30.0], [1, 0.1, 1, 490, 500.0]])


def test_results_folder_picks_best_config_and_seed(trained, tmp_path):
    results = tmp_path / "sweep"
    _write_results(results, trained["q"])
    proc = render_cli("--results", results, "--stride", 50)
    length = reported_length(proc)
    assert "config 1 seed 1" in proc.stdout
    assert length >= 200
    check_gif(results / "plots" / "bot.gif", length, stride=50)
    # An explicit choice is honoured: a random table of configuration 0.
    proc = render_cli("--results", results, "--config", 0, "--agent-seed", 1, "--out", tmp_path / "c0.gif")
    assert "config 0 seed 1" in proc.stdout
    assert reported_length(proc) < 100


def _bad_cases(tmp: Path, npz: Path) -> list[tuple[list, str]]:
    (tmp / "empty").mkdir()
    sweep = tmp / "sweep"
    _write_results(sweep, np.zeros((int(np.prod(BINS)), 2), np.float32))
    (tmp / "exists.gif").write_bytes(b"GIF89a")
    (tmp / "junk.npz").write_bytes(b"not a zip")
    np.savez(tmp / "noq.npz", bins=np.asarray(BINS), bounds=np.asarray(BOUNDS))
    np.savez(tmp / "shape.npz", q=np.zeros((5, 2)), bins=np.asarray(BINS), bounds=np.asarray(BOUNDS))
    out = tmp / "o.gif"
    return [
        (["--results", tmp / "missing"], "no such folder"),
        (["--results", tmp / "empty"], "--run.save-q-tables"),
        (["--results", sweep, "--config", 2, "--out", out], "out of range"),
        (["--results", sweep, "--config", 1, "--agent-seed", 7, "--out", out], "out of range"),
        (["--q-table", tmp / "missing.npz", "--out", out], "no such file"),
        (["--q-table", tmp / "junk.npz", "--out", out], "not a readable .npz"),
        (["--q-table", tmp / "noq.npz", "--out", out], "missing array 'q'"),
        (["--q-table", tmp / "shape.npz", "--out", out], "q must have shape (72, 2)"),
        (["--q-table", npz, "--out", tmp / "exists.gif"], "--overwrite"),
        (["--q-table", npz, "--out", tmp / "x.png"], "must end in .gif"),
        (["--q-table", npz, "--random", "--out", out], "only one of"),
        (["--q-table", npz, "--config", 0, "--out", out], "--config needs --results"),
        (["--random", "--out", out, "--stride", 0], "--stride must be >= 1"),
        (["--random", "--out", out, "--max-steps", 0], "--max-steps must be >= 1"),
        ([], "nothing to render"),
    ]


def test_bad_input_gets_one_line_and_exit_2(trained, tmp_path):
    for args, expected in _bad_cases(tmp_path, trained["npz"]):
        proc = render_cli(*args, cwd=tmp_path)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, proc.stderr)
        assert expected in lines[0], (args, lines[0])
        assert "Traceback" not in proc.stderr
        assert not (tmp_path / "o.gif").exists()
        assert not (tmp_path / "bot.gif").exists()
    assert (tmp_path / "exists.gif").read_bytes() == b"GIF89a"  # untouched


def test_render_policy_directly(trained, tmp_path):
    out = tmp_path / "p.gif"
    path, length = render_policy(out, trained["q"], bins=BINS, bounds=BOUNDS, seed=3, max_steps=300, stride=10)
    assert path == out
    assert length == 300  # balanced until the step limit
    frames = cq.rollout(
        jax.random.key(3),
        trained["q"],
        cq.make_hparams(bins=BINS, bounds=BOUNDS, env=cq.EnvParams(max_steps_in_episode=300)),
        cq.Shapes(num_states=72, max_edges=11, max_episodes=1),
        300,
    )
    assert int(frames["length"]) == length
    check_gif(out, length, stride=10)
    with pytest.raises(FileExistsError):
        render_policy(out, trained["q"], bins=BINS, bounds=BOUNDS)
    with pytest.raises(ValueError, match="q_table must have shape"):
        render_policy(tmp_path / "q.gif", trained["q"][:10], bins=BINS, bounds=BOUNDS)
    # A zero table pushes left every step: the cart and pole fail within 100 steps.
    _, fell = render_policy(tmp_path / "z.gif", np.zeros((72, 2)), bins=BINS, bounds=BOUNDS, stride=5)
    assert fell < 100
