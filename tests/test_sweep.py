"""End-to-end tests of ``python -m experiments.sweep``, run as a subprocess."""

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import xarray as xr
from PIL import Image

import cartq_jax as cq
from cartq_jax.sweep.config import load_config
from tests._cli import FINAL_CHECKPOINT_ONLY, resolved_config, run_many
from tests.golden.hashes import folder_hashes

ROOT = Path(__file__).resolve().parents[1]

# Coarse bins learn within tens of episodes; a low threshold makes some seeds reach it.
GRID = """
[run]
seed = 7
seeds = 3
max_episodes = 120
window = 10
threshold = 70.0
eval_episodes = 4
chunk_steps = {chunk}
checkpoint_seconds = {checkpoint}
save_q_tables = true

[grid]
alpha = [{{schedule = "log", minimum = 0.1, divisor = 25}}, 0.5]
epsilon = [{{schedule = "log", minimum = 0.1, divisor = 25}}]
gamma = [1.0]
bootstrap_terminal = [true]
discretizer = [
    {{bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]}},
    {{bins = [3, 3, 6, 6], bounds = [[-2.4, 2.4], [-2, 2], [-0.2095, 0.2095], [-2, 2]]}},
]
"""


def sweep(*args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", "--no-progress", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        **kwargs,
    )


def _grid(tmp_path: Path, chunk: int = 500, name: str = "grid.toml", checkpoint: float = 30) -> Path:
    """The grid file; ``checkpoint=0`` (a checkpoint after every chunk) for a run to kill."""
    path = tmp_path / name
    path.write_text(GRID.format(chunk=chunk, checkpoint=checkpoint))
    return path


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "results"
    result = sweep("--config", _grid(tmp), "--out", out, "--workers", 1, "--devices", 2)
    assert result.returncode == 0, result.stderr
    assert str(out) in result.stderr  # the folder is named on screen
    return out


def test_every_output_file_is_written_and_consistent(finished):
    out = finished
    for name in ("config.toml", "metadata.json", "results.nc", "summary.csv", "stats.csv", "q_tables.npz"):
        assert (out / name).stat().st_size > 0, name
    assert not (out / "checkpoint").exists()
    for png in ("learning_curves.png", "sensitivity.png", "episodes_to_threshold.png"):
        with Image.open(out / "plots" / png) as img:
            assert img.format == "PNG" and img.size[0] > 300
    resolved = load_config(out / "config.toml")
    assert resolved.run.seeds == 3 and resolved.run.threshold == 70.0
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["device_count"] == 2 and meta["workers"] == 1  # --devices 2 took effect

    summary, stats = _rows(out / "summary.csv"), _rows(out / "stats.csv")
    assert len(summary) == 4 * 3 and len(stats) == 4
    ds = xr.open_dataset(out / "results.nc")
    assert dict(ds.sizes) == {"config": 4, "seed": 3, "episode": 120}
    assert list(ds["alpha"].values) == ["log(0.1,25)", "log(0.1,25)", "0.5", "0.5"]
    for row in summary:
        c, s = int(row["config"]), int(row["seed"])
        agent = ds.isel(config=c, seed=s)
        assert float(row["final_mean"]) == pytest.approx(float(agent.final_mean), rel=1e-6)
        returns = agent.episode_return.values
        assert float(agent.final_mean) == pytest.approx(np.nanmean(returns[-10:]), rel=1e-6)
        ett = int(agent.episodes_to_threshold)
        assert row["episodes_to_threshold"] == ("" if ett < 0 else str(ett))
        if ett > 0:
            assert returns[ett - 10 : ett].mean() >= 70.0
        assert int(row["episodes"]) == 120
    reached = [r["episodes_to_threshold"] != "" for r in summary]
    assert 0 < sum(reached) < len(reached)  # both outcomes occur, so both code paths are checked
    for c, row in enumerate(stats):
        finals = np.array([float(r["final_mean"]) for r in summary if int(r["config"]) == c])
        succ = [r["episodes_to_threshold"] for r in summary if int(r["config"]) == c]
        assert float(row["success_rate"]) == pytest.approx(np.mean([x != "" for x in succ]))
        assert float(row["final_mean"]) == pytest.approx(finals.mean(), rel=1e-6)
        assert float(row["final_iqm"]) == pytest.approx(scipy.stats.trim_mean(finals, 0.25), rel=1e-6)
        assert float(row["final_iqm_ci_low"]) <= float(row["final_iqm"]) <= float(row["final_iqm_ci_high"])
    with np.load(out / "q_tables.npz", allow_pickle=False) as tables:
        assert tables["q_0"].shape == (3, 72, 2) and tables["q_1"].shape == (3, 324, 2)
        assert np.abs(tables["q_0"]).sum() > 0


@pytest.mark.parametrize(
    ("chunk", "layout"),
    [
        (173, ("--workers", 1, "--devices", 1)),
        (1000, ("--workers", 1, "--devices", 2)),
        (300, ("--workers", 2)),
        (200, ("--workers", 2, "--run.checkpoint-seconds", "0")),  # a checkpoint after every chunk
    ],
)
def test_results_do_not_depend_on_devices_processes_or_chunk_size(finished, tmp_path, chunk, layout):
    out = tmp_path / "other-layout"
    result = sweep("--config", _grid(tmp_path, chunk=chunk), "--out", out, *layout)
    assert result.returncode == 0, result.stderr
    for name in ("summary.csv", "stats.csv", "q_tables.npz"):
        assert (out / name).read_bytes() == (finished / name).read_bytes(), name
    a, b = xr.open_dataset(out / "results.nc"), xr.open_dataset(finished / "results.nc")
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())


def test_compile_cache_is_filled_then_loaded_with_the_same_results(finished, tmp_path):
    cache = tmp_path / "cache"
    for run in ("cold", "warm"):
        out = tmp_path / run
        result = sweep("--config", _grid(tmp_path), "--out", out, "--workers", 1, "--compile-cache", cache)
        assert result.returncode == 0, result.stderr
        entries = sorted(p.name for p in cache.iterdir())
        if run == "cold":
            assert any(name.startswith("jit_run_batch") for name in entries), entries
            filled = entries
        else:
            assert entries == filled  # every program came from the cache
        for name in ("summary.csv", "stats.csv", "q_tables.npz"):
            assert (out / name).read_bytes() == (finished / name).read_bytes(), (run, name)
        assert json.loads((out / "metadata.json").read_text())["compile_cache"] == str(cache)
    # --no-compile-cache: test_overwrite_flag_replaces.


def test_existing_results_are_never_overwritten_without_a_flag(finished, tmp_path):
    before = (finished / "summary.csv").read_bytes()
    result = sweep("--config", _grid(tmp_path), "--out", finished)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "already holds results" in result.stderr
    assert (finished / "summary.csv").read_bytes() == before


def test_overwrite_flag_replaces(finished, tmp_path):
    out = tmp_path / "r"
    shutil.copytree(finished, out)
    # The run also compiles without the cache: --no-compile-cache wins over $JAX_COMPILATION_CACHE_DIR.
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "unused")}
    args = ("--run.max-episodes", 25, "--overwrite", "--no-compile-cache")
    result = sweep("--config", _grid(tmp_path), "--out", out, *args, env=env)
    assert result.returncode == 0, result.stderr
    assert xr.open_dataset(out / "results.nc").sizes["episode"] == 25
    assert not (tmp_path / "unused").exists()
    assert json.loads((out / "metadata.json").read_text())["compile_cache"] is None


def test_checkpoints_of_another_state_layout_are_refused_on_resume(finished, tmp_path):
    # An interrupted run whose plan predates (or differs from) this version's training state.
    out = tmp_path / "old"
    (out / "checkpoint").mkdir(parents=True)
    shutil.copy(finished / "config.toml", out / "config.toml")
    plan = out / "checkpoint" / "plan.json"
    plan.write_text(json.dumps({"batches": [list(range(12))]}))  # the 12 agents of GRID
    result = sweep("--resume", "--out", out)
    assert result.returncode == 2
    assert "training state of another layout" in result.stderr and "--overwrite" in result.stderr
    assert "Traceback" not in result.stderr
    assert sorted(p.name for p in out.rglob("*")) == ["checkpoint", "config.toml", "plan.json"]  # nothing touched


@pytest.mark.parametrize("resume_processes", [2])  # one process: tests/test_classes.py, on a mixed sweep
def test_resume_after_kill_9_gives_identical_results(finished, tmp_path, resume_processes):
    # The reference is `finished` (chunks of 500 steps, another layout): results depend on neither
    # (test_results_do_not_depend_on_devices_processes_or_chunk_size); chunks of 100 give time to kill.
    grid = _grid(tmp_path, chunk=100, checkpoint=0)
    reference = finished
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "experiments.sweep",
            "--no-progress",
            "--config",
            str(grid),
            "--out",
            str(out),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while not list(out.glob("checkpoint/stream.npz")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(0.2)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert not (out / "summary.csv").exists()
    if resume_processes == 1:
        result = sweep("--resume", "--out", out)
        assert result.returncode == 0, result.stderr
    else:  # process 0 reads the checkpoint and sends it to process 1
        for p in _multi_process(2, "--resume", "--out", out, *FINAL_CHECKPOINT_ONLY):
            assert p.returncode == 0, p.stderr[-3000:]
    for name in ("summary.csv", "stats.csv", "q_tables.npz"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    config = resolved_config(reference / "config.toml").replace("chunk_steps = 500", "chunk_steps = 100")
    config = config.replace("checkpoint_seconds = 30.0", "checkpoint_seconds = 0.0")
    assert resolved_config(out / "config.toml") == config
    a, b = xr.open_dataset(out / "results.nc"), xr.open_dataset(reference / "results.nc")
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())
    assert '"resumed": true' in (out / "metadata.json").read_text()


BAD_INPUT = [
    ("[run]\nseeds = 2\n[grid]\nalpha = [0.1,\n", (), "grid.toml:4:14: TOML syntax error"),
    ("[grid]\nalpah = [0.1]\n", (), "unknown key 'alpah'"),
    ("[grid]\nalpha = [0.1, 1.5]\n", (), "grid.toml:2: grid.alpha[1]: alpha must be in (0, 1], got 1.5"),
    ("[grid]\ngamma = []\n", (), "grid.gamma is empty"),
    ("[run]\nseeds = 0\n", (), "run.seeds must be >= 1"),
    (
        "[grid]\nbins = [[1, 1, 6, 12]]\n",
        ("--memory-budget-mb", "0.2", "--run.max-episodes", "100000"),
        "more than the memory budget of 0.2 MiB",
    ),
    (
        "[grid]\nbins = [[40, 40, 40, 40]]\n",
        ("--memory-budget-mb", "1"),
        "grid.toml:2: grid.discretizer[0]: bins give a Q-table",
    ),
    ("[run]\nseeds = 2\n", ("--compile-cache", "{grid}"), "grid.toml: cannot be used as a folder"),
]


@pytest.mark.parametrize(("text", "extra", "expected"), BAD_INPUT)
def test_bad_input_gets_one_line_and_exit_2(bad_runs, text, extra, expected):
    out, result = bad_runs[text, extra]
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not (out / "summary.csv").exists()


def test_missing_config_file(tmp_path):
    result = sweep("--config", tmp_path / "nope.toml", "--out", tmp_path / "o")
    assert result.returncode == 2 and "nope.toml" in result.stderr and "Traceback" not in result.stderr


def test_a_command_called_from_python_leaves_the_callers_collector_alone(tmp_path, capsys):
    # Run as a program, a command freezes the collector's heap (experiments._cli._freeze_heap);
    # called from Python, it must not: the caller's process goes on, and frozen cycles are never freed.
    import gc

    from experiments import sweep as sweep_cli

    witness = [tmp_path]  # made before the call; gc.get_objects() leaves frozen objects out
    assert sweep_cli.main(["--no-progress", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml" in capsys.readouterr().err
    assert any(obj is witness for obj in gc.get_objects())


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _multi_process(n: int, *args) -> list[subprocess.CompletedProcess]:
    """The sweep CLI as ``n`` processes on localhost joined by jax.distributed."""
    address = f"127.0.0.1:{_free_port()}"
    common = [sys.executable, "-m", "experiments.sweep", "--no-progress", *map(str, args)]
    procs = [
        subprocess.Popen(
            [*common, "--coordinator-address", address, "--num-processes", str(n), "--process-id", str(i)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        for i in range(n)
    ]  # fmt: skip
    outputs = [p.communicate(timeout=300) for p in procs]
    return [
        subprocess.CompletedProcess(p.args, p.returncode, out, err)
        for p, (out, err) in zip(procs, outputs, strict=True)
    ]


def test_two_process_jax_distributed_run_equals_one_process(finished, tmp_path):
    """Two processes on localhost, one CPU device each, joined by
    jax.distributed and gloo collectives: the same files as one process."""
    out = tmp_path / "two-process"
    grid = _grid(tmp_path, chunk=400)
    procs = _multi_process(2, "--config", grid, "--out", out)
    for p in procs:
        assert p.returncode == 0, p.stderr
    assert "process 1 of 2, 2 devices in all" in procs[1].stderr
    assert "process 0 writes the results" in procs[1].stderr
    for name in ("summary.csv", "stats.csv", "q_tables.npz"):
        assert (out / name).read_bytes() == (finished / name).read_bytes(), name
    a, b = xr.open_dataset(out / "results.nc"), xr.open_dataset(finished / "results.nc")
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())
    assert '"processes": 2' in (out / "metadata.json").read_text()


BAD_MULTI_PROCESS = [
    (("--num-processes", "2"), "need --coordinator-address"),
    (("--coordinator-address", "localhost"), "must be HOST:PORT"),
    (("--coordinator-address", "localhost:1234", "--num-processes", "2", "--process-id", "2"), "[0, 2)"),
    (("--coordinator-address", "localhost:1234", "--num-processes", "2", "--workers", "2"), "--workers must be 1"),
]


@pytest.mark.parametrize(("flags", "expected"), BAD_MULTI_PROCESS)
def test_bad_multi_process_flags_get_one_line_and_exit_2(bad_runs, flags, expected):
    out, result = bad_runs[flags]
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert not out.exists()


def test_results_equal_the_committed_golden_hashes(finished):
    # Written by the code before the engine/reference split, on the GRID above
    # (--workers 1 --devices 2): the refactored code must give the same files.
    # Hashes are per column and per variable: columns added since (new grid
    # axes) are allowed, every golden one must be byte-identical.
    golden = json.loads((ROOT / "tests" / "golden" / "small_grid.json").read_text())
    hashes = folder_hashes(finished)
    assert {name: hashes.get(name) for name in golden} == golden


LARGE_GRID = """
[run]
seed = 3
seeds = 80
max_episodes = 40
window = 10
eval_episodes = 2
chunk_steps = 100
checkpoint_seconds = 1e9  # no checkpoint: slots are refilled on the device alone
save_q_tables = true

[grid]
alpha = [0.5, {schedule = "log", minimum = 0.1, divisor = 25}]
epsilon = [{schedule = "log", minimum = 0.1, divisor = 25}]
gamma = [1.0]
bins = [[1, 1, 6, 12]]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]
"""


def test_a_long_stream_through_few_slots_equals_one_batch(tmp_path):
    # 160 agents stream through the 16 slots of one device: each slot is refilled
    # about ten times as agents finish at different steps, mid-chunk. The files
    # must hold what one batch of all 160 agents gives (train_batch).
    grid = tmp_path / "large.toml"
    grid.write_text(LARGE_GRID)
    out = tmp_path / "large"
    result = sweep("--config", grid, "--out", out, "--workers", 1, "--devices", 1)
    assert result.returncode == 0, result.stderr
    results = cq.open_results(out)
    assert results.metadata["batches"] == 1 and results.metadata["batch_size"] == 16  # one executor, 16 slots

    import jax

    from cartq_jax.sweep.agents import build_agents, key_data

    config = load_config(grid)
    _, agents = build_agents(config, 1 << 30)
    # Seed s has the same key in both configurations (common random numbers).
    train_keys = jax.random.wrap_key_data(key_data(config.run.seed, 2, 80)[0])
    state = cq.train_batch(train_keys, cq.stack(agents), chunk_steps=5000)
    steps = np.asarray(state.step)
    assert len(np.unique(steps)) > 100  # agents finish at different steps: every refill path is exercised
    np.testing.assert_array_equal(results.dataset["episode_return"].values.reshape(160, -1), np.asarray(state.returns))
    np.testing.assert_array_equal(results.dataset["steps"].values.reshape(160), steps)
    for c in range(2):
        np.testing.assert_array_equal(results.q_tables(c).q, np.asarray(state.q_table)[c * 80 : (c + 1) * 80])


def test_default_run_with_no_arguments_names_its_folder(tmp_path):
    # The README's first command: the embedded default grid, results/default-<UTC>.
    done = subprocess.run(
        [sys.executable, "-m", "experiments.sweep", "--no-progress"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    folders = list((tmp_path / "results").iterdir())
    assert len(folders) == 1 and re.fullmatch(r"default-\d{8}-\d{6}", folders[0].name)
    assert f"results: {Path('results') / folders[0].name}" in done.stderr
    results = cq.open_results(folders[0])
    assert results.dataset.sizes == {"config": 32, "seed": 16, "episode": 1000}
    assert "best configurations" in done.stdout
    meta = results.metadata
    for field, kind in [
        ("packages", dict), ("git_commit", (str, type(None))), ("devices", list), ("timings_s", dict),
        ("agent_steps", int), ("agent_steps_per_s", float), ("workers", int), ("master_seed", int),
        ("wall_s", float), ("compile_cache", (str, type(None))),
    ]:  # fmt: skip
        assert isinstance(meta[field], kind), field
    assert meta["agent_steps"] == int(results.dataset["steps"].sum())
    assert meta["agent_steps_per_s"] > 0 and meta["timings_s"]["train"] > 0
    assert set(meta["timings_s"]) == {"compile", "train", "eval", "eval_compile", "plots"}
    # Evaluation's own seconds and steps: every greedy step counted once (a return is a length).
    steps = float(results.dataset.eval_mean.astype("float64").sum()) * 100
    assert meta["eval_agent_steps"] == pytest.approx(steps, rel=1e-5)
    rate = meta["eval_agent_steps"] / meta["timings_s"]["eval"]
    assert meta["eval_agent_steps_per_s"] == pytest.approx(rate, rel=1e-2)
    ds = results.dataset
    assert ((ds.eval_mean >= 8) & (ds.eval_mean <= 500)).all()  # CartPole-v1: 8 to 500 steps
    assert ((ds.eval_std >= 0) & (ds.eval_std <= 250)).all()
    never = ds.episodes_to_threshold.values < 0
    assert never.any() and (ds.steps_to_threshold.values[never] == -1).all()


def test_help_documents_every_option():
    done = sweep("--help")
    assert done.returncode == 0
    for flag in ("--config", "--out", "--resume", "--overwrite", "--workers", "--devices", "--run.max-episodes",
                 "--run.save-q-tables", "--compile-cache", "--coordinator-address"):  # fmt: skip
        assert flag in done.stdout, flag


CLI_INPUT = [
    (("--resume",), {}, "resuming needs the results folder of the run to continue (--out DIR)"),
    (("--resume", "--out", "{tmp}"), {}, "nothing to resume (no config.toml)"),
    (("--workers", "0", "--out", "{tmp}/o"), {}, "--workers must be >= 1"),
    (("--devices", "0", "--out", "{tmp}/o"), {}, "--devices must be >= 1"),
    (("--memory-budget-mb", "0", "--out", "{tmp}/o"), {}, "--memory-budget-mb must be > 0"),
    (("--out", "{tmp}/file.txt"), {}, "exists and is not a folder"),
    (("--out", "{tmp}/o"), {"JAX_NUM_PROCESSES": "abc"}, "JAX_NUM_PROCESSES='abc' is not an integer"),
]


@pytest.mark.parametrize(("args", "env", "expected"), CLI_INPUT)
def test_cli_input_errors_get_one_line_and_exit_2(bad_runs, args, env, expected):
    (tmp, before), result = bad_runs[args, tuple(env.items())]
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], result.stderr
    assert sorted(p.name for p in tmp.rglob("*")) == before  # nothing written


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory) -> dict:
    """Every bad command line above, in one subprocess (:func:`tests._cli.run_many`), each
    in a folder of its own: ``{case: (what its test checks, result)}``."""
    cases, calls = [], []
    for i, (text, extra, _) in enumerate(BAD_INPUT):
        grid = tmp_path_factory.mktemp(f"bad{i}") / "grid.toml"
        grid.write_text(text)
        cases.append(((text, extra), grid.parent / "out"))
        calls.append((["--config", grid, "--out", grid.parent / "out", *(a.format(grid=grid) for a in extra)], {}))
    for i, (flags, _) in enumerate(BAD_MULTI_PROCESS):
        tmp = tmp_path_factory.mktemp(f"multi{i}")
        cases.append((flags, tmp / "out"))
        calls.append((["--config", _grid(tmp), "--out", tmp / "out", *flags], {}))
    for i, (args, env, _) in enumerate(CLI_INPUT):
        tmp = tmp_path_factory.mktemp(f"cli{i}")
        (tmp / "file.txt").write_text("not a folder")
        cases.append(((args, tuple(env.items())), (tmp, sorted(p.name for p in tmp.rglob("*")))))
        calls.append(([a.format(tmp=tmp) for a in args], env))
    results = run_many("experiments.sweep", [(["--no-progress", *args], env) for args, env in calls])
    return {case: (checked, result) for (case, checked), result in zip(cases, results, strict=True)}


def test_resume_of_a_finished_run_changes_nothing(finished):
    before = {p: p.read_bytes() for p in finished.rglob("*") if p.is_file()}
    result = sweep("--resume", "--out", finished)
    assert result.returncode == 0 and "already complete" in result.stderr
    assert {p: p.read_bytes() for p in finished.rglob("*") if p.is_file()} == before


def test_a_checkpoint_of_other_agents_is_refused(finished, tmp_path):
    from cartq_jax.engine import classes, stream
    from cartq_jax.engine.scheduler import Scheduler

    out = tmp_path / "partial"
    (out / "checkpoint").mkdir(parents=True)
    shutil.copy(finished / "config.toml", out / "config.toml")
    shapes = cq.Shapes(num_states=324, max_edges=11, max_episodes=120, window=10)
    path = out / "checkpoint" / stream.CHECKPOINT_FILE
    ten = cq.hparams.stack([cq.make_hparams(max_episodes=120)] * 10)  # 10 of 12 agents
    layout = stream.Classes.of_layout(classes.Layout.single(shapes, 10))
    run = stream._Run(Scheduler(np.full(10, 120)), [], ten, layout)
    with stream.CheckpointWriter() as run.writer:
        run.save(path, [])
    result = sweep("--resume", "--out", out)
    assert result.returncode == 2, result.stderr
    assert "do not cover this run's 12" in result.stderr and "Traceback" not in result.stderr


def test_a_failed_join_gets_one_line_and_exit_2(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        flags = ("--coordinator-address", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "0")
        result = sweep("--config", _grid(tmp_path), "--out", tmp_path / "out", *flags)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and f"cannot join the run at 127.0.0.1:{port}" in lines[0], result.stderr
    assert not (tmp_path / "out").exists()


def test_process_0s_bad_input_is_relayed_to_the_others(finished, tmp_path):
    # Process 0 owns the folder; it finds results there and tells process 1.
    procs = _multi_process(2, "--config", _grid(tmp_path), "--out", finished)
    for p in procs:
        assert p.returncode == 2, p.stderr[-2000:]
        assert "Traceback" not in p.stderr
    assert "already holds results" in procs[0].stderr
    assert "error: process 0: " in procs[1].stderr and "already holds results" in procs[1].stderr


def test_run_sweep_from_an_unguarded_script_with_worker_processes(finished, tmp_path):
    # The README's Python example has no `if __name__ == "__main__"`; spawned
    # workers must not run the script again. Same files as the CLI gives.
    script = tmp_path / "script.py"
    out = tmp_path / "from-python"
    script.write_text(
        "import cartq_jax as cq\n"
        f"results = cq.run_sweep({str(_grid(tmp_path))!r}, out={str(out)!r}, workers=2)\n"
        "print('configs', len(results.configs))\n"
    )
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("configs 4") == 1  # the script ran once
    for name in ("summary.csv", "stats.csv", "q_tables.npz"):
        assert (out / name).read_bytes() == (finished / name).read_bytes(), name
