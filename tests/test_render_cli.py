"""Tests of ``python -m experiments.render`` and of
:func:`cartq_jax.render.render_policy`.

``--results`` is tested on the output of a real sweep (``experiments.sweep`` on
``experiments/configs/tiny.toml``, run once per module as a subprocess). The
expectations are computed here without the code under test: the best
configuration and seed with pandas from ``stats.csv`` and ``summary.csv``, and
the episode length with a plain NumPy greedy rollout (``np.digitize`` on
``np.linspace`` edges) stepped by Gymnasium's ``CartPoleEnv`` in float64 from
the same start state (``0.1 * jax.random.uniform(key(seed), (4,)) - 0.05``,
as ``cartq_jax.env.reset`` documents). A learned policy visibly balances, a
random one visibly falls, and bad input gets one line and exit code 2; hand-made
results folders (copies of the real one with one file broken) are used only for
input a sweep cannot write.
"""

from __future__ import annotations

import csv
import math
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from PIL import Image

import cartq_jax as cq
from cartq_jax.render import render_policy
from experiments import render as render_main

ROOT = Path(__file__).resolve().parents[1]
ENV = {
    **os.environ,
    "JAX_PLATFORMS": "cpu",
    "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
}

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
        env=ENV,
    )


def render_here(*args, capsys) -> subprocess.CompletedProcess:
    """``experiments.render.main(args)`` in this process (no interpreter and
    JAX start-up), its result shaped like :func:`render_cli`'s."""
    code = render_main.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out, err)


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


# ------------------------------------------------------- independent expectations


def start_state(seed: int) -> np.ndarray:
    """The start state of ``--seed seed``: each variable ``0.1 * u - 0.05`` for
    four uniforms ``u`` drawn with ``jax.random.key(seed)`` (float32)."""
    u = np.asarray(jax.random.uniform(jax.random.key(seed), (4,)))
    return (u * np.float32(0.1) - np.float32(0.05)).astype(np.float64)


def gym_length(policy: Callable[[np.ndarray], int], seed: int, max_steps: int = 500) -> int:
    """Steps Gymnasium's CartPoleEnv (float64) lasts under ``policy`` from
    :func:`start_state`, at most ``max_steps``."""
    env = CartPoleEnv()
    env.reset(seed=0)
    env.state = start_state(seed)
    for t in range(max_steps):
        _, _, terminated, _, _ = env.step(int(policy(np.asarray(env.state))))
        if terminated:
            return t + 1
    return max_steps


def greedy(q: np.ndarray, bins, bounds) -> Callable[[np.ndarray], int]:
    """The greedy action of table ``q``: per dimension ``np.digitize`` on
    ``np.linspace(low, high, bins - 1)`` edges, C-order row, ``np.argmax``."""
    bins = tuple(int(b) for b in bins)
    edges = [np.linspace(lo, hi, b - 1) for b, (lo, hi) in zip(bins, np.asarray(bounds), strict=True)]

    def act(state: np.ndarray) -> int:
        cell = tuple(int(np.digitize(v, e)) for v, e in zip(state, edges, strict=True))
        return int(np.argmax(q[np.ravel_multi_index(cell, bins)]))

    return act


def best_config(folder: Path) -> int:
    """Largest ``final_iqm`` in ``stats.csv``, the first on ties."""
    stats = pd.read_csv(folder / "stats.csv")
    return int(stats.loc[stats["final_iqm"].idxmax(), "config"])


def best_seed(folder: Path, config: int) -> int:
    """Largest ``eval_mean`` of ``config`` in ``summary.csv``, the first on ties."""
    summary = pd.read_csv(folder / "summary.csv")
    rows = summary[summary["config"] == config]
    assert rows["eval_mean"].notna().any()  # the sweep evaluates every agent
    return int(rows.loc[rows["eval_mean"].idxmax(), "seed"])


def table_of(folder: Path, config: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with np.load(folder / "q_tables.npz") as data:
        return data[f"q_{config}"][seed], data[f"bins_{config}"], data[f"bounds_{config}"]


def expected_length(folder: Path, config: int, seed: int, start_seed: int = 0) -> int:
    return gym_length(greedy(*table_of(folder, config, seed)), start_seed)


# ------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    """A real sweep's results folder, kept tables included; do not write into it."""
    out = tmp_path_factory.mktemp("sweep") / "tiny"
    cmd = [sys.executable, "-m", "experiments.sweep", "--config", "experiments/configs/tiny.toml", "--out", out]
    cmd += ["--run.save-q-tables", "--no-progress", "--workers", "1"]
    proc = subprocess.run(list(map(str, cmd)), cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (out / "q_tables.npz").is_file()
    return out


@pytest.fixture()
def sweep_copy(sweep, tmp_path) -> Path:
    """A copy of the real results folder, to write into."""
    return Path(shutil.copytree(sweep, tmp_path / "sweep"))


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


# ---------------------------------------------------------------- --results


def test_results_renders_the_best_agent_of_a_real_sweep(sweep_copy):
    config, seed = best_config(sweep_copy), best_seed(sweep_copy, best_config(sweep_copy))
    proc = render_cli("--results", sweep_copy)
    length = reported_length(proc)
    assert f"sweep config {config} seed {seed}, start seed 0" in proc.stdout
    assert 1 <= length <= 500
    assert length == expected_length(sweep_copy, config, seed)
    out = sweep_copy / "plots" / "bot.gif"  # the default --out
    assert str(out) in proc.stdout
    check_gif(out, length, stride=2)


def test_results_honours_config_and_agent_seed(sweep, tmp_path, capsys):
    # tiny.toml's configurations tie on final_iqm (30 episodes, all exploring),
    # so the default is "first on ties"; here the seed choice has to be right:
    # a configuration whose best seed is not seed 0.
    seeds = {c: best_seed(sweep, c) for c in range(4)}
    config = next(c for c, s in seeds.items() if s != 0)
    proc = render_here("--results", sweep, "--config", config, "--out", tmp_path / "a.gif", capsys=capsys)
    assert f"config {config} seed {seeds[config]}," in proc.stdout
    assert reported_length(proc) == expected_length(sweep, config, seeds[config])
    # An explicit seed overrides the best one, with another start state.
    other = 1 - seeds[3]
    args = ["--results", sweep, "--config", 3, "--agent-seed", other, "--seed", 4, "--out", tmp_path / "b.gif"]
    proc = render_here(*args, "--stride", 5, capsys=capsys)
    assert f"config 3 seed {other}, start seed 4" in proc.stdout
    length = reported_length(proc)
    assert length == expected_length(sweep, 3, other, start_seed=4)
    check_gif(tmp_path / "b.gif", length, stride=5)


# ------------------------------------------------------ --q-table and --random


def test_known_policy_lasts_as_long_as_under_gymnasium(tmp_path, capsys):
    # One state, push right always: the pole falls left within ~10 steps; how
    # many depends on the start state.
    path = tmp_path / "right.npz"
    np.savez(path, q=np.array([[0.0, 1.0]]), bins=np.ones(4, int), bounds=np.array([[-1.0, 1.0]] * 4))
    proc = render_here("--q-table", path, "--seed", 3, "--out", tmp_path / "right.gif", capsys=capsys)
    assert reported_length(proc) == gym_length(lambda state: 1, seed=3)


def test_learned_policy_visibly_balances(trained, tmp_path):
    out = tmp_path / "x.gif"
    proc = render_cli("--q-table", trained["npz"], "--out", out, "--stride", 5, "--max-steps", 250)
    length = reported_length(proc)
    assert str(out) in proc.stdout
    assert length >= 200
    n = check_gif(out, length, stride=5)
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


# ------------------------------------------------------------------ bad input


def _drop_q_tables(folder: Path) -> None:  # what a sweep before the best configuration's tables were saved left
    (folder / "q_tables.npz").unlink()


def _edit_npz(edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(folder: Path) -> None:
        with np.load(folder / "q_tables.npz") as data:
            arrays = {name: data[name] for name in data.files}
        edit(arrays)
        np.savez(folder / "q_tables.npz", **arrays)

    return apply


def _blank_csv(name: str, columns: tuple[str, ...]) -> Callable[[Path], None]:
    def apply(folder: Path) -> None:
        with open(folder / name, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        with open(folder / name, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows({**row, **dict.fromkeys(columns, "")} for row in rows)

    return apply


BROKEN_RESULTS = {
    "no-q-tables": (_drop_q_tables, [], "no q_tables.npz (run the sweep with --run.save-q-tables)"),
    "junk-q-tables": (lambda f: (f / "q_tables.npz").write_bytes(b"junk"), [], "not a readable .npz file"),
    "no-bins": (_edit_npz(lambda a: a.pop("bins_0")), ["--config", 0], "no array bins_0 (configuration 0)"),
    "flat-q": (_edit_npz(lambda a: a.update(q_0=a["q_0"][0])), ["--config", 0], "(seeds, states, 2)"),
    "bad-bins": (_edit_npz(lambda a: a.update(bins_0=a["bins_0"][:3])), ["--config", 0], "bins must be 4 integers"),
    "no-final-iqm": (_blank_csv("stats.csv", ("final_iqm",)), [], "no configuration has a final_iqm; pass --config"),
    "no-score": (_blank_csv("summary.csv", ("eval_mean", "final_mean")), ["--config", 0], "no score for config"),
    "gif-exists": (lambda f: (f / "plots" / "bot.gif").write_bytes(b"GIF89a"), [], "pass --overwrite"),
}


@pytest.mark.parametrize("case", list(BROKEN_RESULTS))
def test_broken_results_folder_gets_one_line_and_exit_2(case, sweep_copy, tmp_path, capsys, monkeypatch):
    break_it, args, expected = BROKEN_RESULTS[case]
    break_it(sweep_copy)
    before = {p: p.read_bytes() for p in sweep_copy.rglob("*") if p.is_file()}
    assert_bad_input(["--results", sweep_copy, *args], expected, tmp_path, capsys, monkeypatch)
    assert {p: p.read_bytes() for p in sweep_copy.rglob("*") if p.is_file()} == before  # nothing written


def _bad_files(tmp: Path) -> None:
    """The files the cases of :data:`BAD_INPUT` name, in ``tmp``."""
    np.savez(tmp / "good.npz", q=np.zeros((72, 2)), bins=np.asarray(BINS), bounds=np.asarray(BOUNDS))
    (tmp / "empty").mkdir()
    (tmp / "exists.gif").write_bytes(b"GIF89a")
    (tmp / "folder.gif").mkdir()
    (tmp / "file").write_text("")
    (tmp / "junk.npz").write_bytes(b"not a zip")
    np.savez(tmp / "noq.npz", bins=np.asarray(BINS), bounds=np.asarray(BOUNDS))
    np.savez(tmp / "shape.npz", q=np.zeros((5, 2)), bins=np.asarray(BINS), bounds=np.asarray(BOUNDS))
    np.savez(tmp / "bounds.npz", q=np.zeros((72, 2)), bins=np.asarray(BINS), bounds=np.asarray(BOUNDS)[:, ::-1])


# case: (arguments, given the tmp folder T, the real sweep S and a good table N; the expected message)
BAD_INPUT = {
    "results-missing": (lambda T, S, N: ["--results", T / "missing"], "missing: no such folder"),
    "results-a-file": (lambda T, S, N: ["--results", N], "not a folder"),
    "results-unfinished": (lambda T, S, N: ["--results", T / "empty"], "no config.toml (not a finished results"),
    "config-too-big": (lambda T, S, N: ["--results", S, "--config", 4, "--out", T / "o.gif"], "--config 4 is out"),
    "config-negative": (lambda T, S, N: ["--results", S, "--config", -1, "--out", T / "o.gif"], "--config -1 is"),
    "seed-too-big": (lambda T, S, N: ["--results", S, "--agent-seed", 2, "--out", T / "o.gif"], "--agent-seed 2 is"),
    "q-table-missing": (lambda T, S, N: ["--q-table", T / "missing.npz", "--out", T / "o.gif"], "no such file"),
    "q-table-a-folder": (lambda T, S, N: ["--q-table", T / "empty", "--out", T / "o.gif"], "not a file"),
    "q-table-junk": (lambda T, S, N: ["--q-table", T / "junk.npz", "--out", T / "o.gif"], "not a readable .npz"),
    "q-table-no-q": (lambda T, S, N: ["--q-table", T / "noq.npz", "--out", T / "o.gif"], "missing array 'q'"),
    "q-table-shape": (lambda T, S, N: ["--q-table", T / "shape.npz", "--out", T / "o.gif"], "= 72, 2), got"),
    "q-table-bounds": (lambda T, S, N: ["--q-table", T / "bounds.npz", "--out", T / "o.gif"], "with low < high"),
    "out-exists": (lambda T, S, N: ["--q-table", N, "--out", T / "exists.gif"], "--overwrite"),
    "out-not-gif": (lambda T, S, N: ["--q-table", N, "--out", T / "x.png"], "must end in .gif"),
    "out-a-folder": (lambda T, S, N: ["--q-table", N, "--out", T / "folder.gif"], "folder.gif: is a folder"),
    "out-in-a-file": (lambda T, S, N: ["--q-table", N, "--out", T / "file" / "x.gif"], "file: not a folder"),
    "two-sources": (lambda T, S, N: ["--q-table", N, "--random", "--out", T / "o.gif"], "only one of"),
    "results-and-table": (lambda T, S, N: ["--results", S, "--q-table", N], "only one of"),
    "config-alone": (lambda T, S, N: ["--q-table", N, "--config", 0], "--config needs --results"),
    "seed-alone": (lambda T, S, N: ["--random", "--agent-seed", 0], "--agent-seed needs --results"),
    "stride": (lambda T, S, N: ["--random", "--stride", 0], "--stride must be >= 1"),
    "max-steps": (lambda T, S, N: ["--random", "--max-steps", 0], "--max-steps must be >= 1"),
    "seed": (lambda T, S, N: ["--random", "--seed", -1], "--seed must be >= 0"),
    "nothing": (lambda T, S, N: [], "nothing to render"),
}


def assert_bad_input(args: list, expected: str, cwd: Path, capsys, monkeypatch) -> None:
    """``main(args)``, run in ``cwd``, prints one ``error:`` line naming
    ``expected`` and returns 2, writing no GIF."""
    monkeypatch.chdir(cwd)
    code = render_main.main([str(a) for a in args])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, (args, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), (args, err)
    assert expected in lines[0], (args, lines[0])
    assert not (cwd / "o.gif").exists()
    assert not (cwd / "bot.gif").exists()


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_gets_one_line_and_exit_2(case, sweep, tmp_path, capsys, monkeypatch):
    _bad_files(tmp_path)
    args, expected = BAD_INPUT[case]
    assert_bad_input(args(tmp_path, sweep, tmp_path / "good.npz"), expected, tmp_path, capsys, monkeypatch)
    assert (tmp_path / "exists.gif").read_bytes() == b"GIF89a"  # untouched


def test_bad_input_from_the_command_line(sweep, tmp_path):
    # The same path through ``python -m``: one line on stderr, exit code 2, no traceback.
    proc = render_cli("--results", sweep, "--config", 9, "--out", tmp_path / "o.gif", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()], proc.stderr
    assert proc.stderr.startswith("error: --config 9 is out of range"), proc.stderr
    assert not (tmp_path / "o.gif").exists()


# --------------------------------------------------------------- render_policy


def test_render_policy_directly(trained, tmp_path):
    out = tmp_path / "p.gif"
    path, length = render_policy(out, trained["q"], bins=BINS, bounds=BOUNDS, seed=3, max_steps=300, stride=10)
    assert path == out
    assert length == 300  # balanced until the step limit
    check_gif(out, length, stride=10)
    with pytest.raises(FileExistsError):
        render_policy(out, trained["q"], bins=BINS, bounds=BOUNDS)
    with pytest.raises(FileNotFoundError):
        render_policy(tmp_path / "missing" / "p.gif", trained["q"], bins=BINS, bounds=BOUNDS)
    assert not (tmp_path / "missing").exists()
    with pytest.raises(ValueError, match="q_table must have shape"):
        render_policy(tmp_path / "q.gif", trained["q"][:10], bins=BINS, bounds=BOUNDS)
    # A zero table pushes left every step (ties go to action 0): exactly as
    # long as Gymnasium's CartPole lasts pushing left from the same start.
    _, fell = render_policy(tmp_path / "z.gif", np.zeros((72, 2)), bins=BINS, bounds=BOUNDS, seed=5, stride=5)
    assert fell == gym_length(lambda state: 0, seed=5)


def test_tile_coded_and_edge_tables_are_refused_in_one_line(tmp_path):
    """render plays linspace-bin tables; a tile-coded or 162-boxes configuration gets one line and exit 2
    (before it plays: the sweep skips evaluation)."""
    grid = tmp_path / "grid.toml"
    grid.write_text(
        "[run]\nseeds = 1\nmax_episodes = 3\neval_episodes = 0\nsave_q_tables = true\ncheckpoint_seconds = 0\n"
        '[grid]\ndiscretizer = ["boxes162", {bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], '
        "[-0.4, 0.4], [-0.9, 0.9]], tilings = 2}]\n"
    )
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "experiments.sweep", "--config", grid, "--out", out, "--no-progress", "--workers", "1"]
    proc = subprocess.run(list(map(str, cmd)), cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for config, kind in ((0, "explicit edges"), (1, "tile coding")):
        proc = render_cli("--results", out, "--config", config, "--out", tmp_path / f"{config}.gif")
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and kind in lines[0], proc.stderr
        assert not (tmp_path / f"{config}.gif").exists()
