"""Faults a cluster job meets, end to end with real processes and signals:
a checkpoint cut short or corrupted on disk, Ctrl-C, SIGTERM, a lost worker."""

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from cartq_jax import _files
from tests._cli import FINAL_CHECKPOINT_ONLY, ROOT, assert_nothing_left, kill_once_written, sweep

GRID = """
[run]
seed = 5
seeds = 2
max_episodes = 150
window = 10
eval_episodes = 2
chunk_steps = 100
checkpoint_seconds = 0
save_q_tables = true

[grid]
alpha = [{schedule = "log", minimum = 0.1, divisor = 25}, 0.5]
gamma = [1.0]
bins = [[1, 1, 6, 12]]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]
"""


def test_a_checkpoint_whose_bytes_changed_fails_its_checksum(tmp_path):
    path = tmp_path / "c.npz"
    _files.write_checkpoint(path, {"a": np.arange(1000, dtype=np.int64)})
    assert _files.read_checkpoint(path)["a"].sum() == 499500
    _files.write_checkpoint(path, {"a": np.arange(10)})  # the one it replaces is kept
    assert _files.read_checkpoint(_files.previous(path))["a"].sum() == 499500
    # One bit flipped on disk: the zip's CRC sees it. Content changed behind a
    # well-formed zip (an array rewritten, the old checksum kept): the checksum does.
    data = bytearray(_files.previous(path).read_bytes())
    data[data.index(np.arange(1000, dtype=np.int64)[7:8].tobytes())] ^= 1
    _files.previous(path).write_bytes(bytes(data))
    with pytest.raises(_files.CorruptFile, match="cannot be read"):
        _files.read_checkpoint(_files.previous(path))
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    np.savez(path, **{**arrays, "a": arrays["a"] + 1})
    with pytest.raises(_files.CorruptFile, match="does not match its checksum"):
        _files.read_checkpoint(path)
    np.savez(path, a=arrays["a"])
    with pytest.raises(_files.CorruptFile, match="has no checksum"):
        _files.read_checkpoint(path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(_files.CorruptFile, match="cannot be read"):
        _files.read_checkpoint(path)


def _reference(tmp_path_factory, text: str, workers: int) -> tuple[Path, Path]:
    """A grid file of ``text`` and its folder, trained straight through (without the file's
    checkpoint after every chunk, which is there for the runs to stop; results never depend on it)."""
    tmp = tmp_path_factory.mktemp("reference")
    grid = tmp / "grid.toml"
    grid.write_text(text)
    args = ("--config", grid, "--out", tmp / "reference", "--workers", workers, *FINAL_CHECKPOINT_ONLY)
    assert sweep(*args).returncode == 0
    return grid, tmp / "reference"


@pytest.fixture(scope="module")
def short_reference(tmp_path_factory) -> tuple[Path, Path]:
    return _reference(tmp_path_factory, GRID, workers=1)


def _assert_same_files(out: Path, reference: Path) -> None:
    for name in ("summary.csv", "stats.csv", "q_tables.npz"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    a, b = xr.open_dataset(out / "results.nc"), xr.open_dataset(reference / "results.nc")
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())


def test_a_truncated_checkpoint_falls_back_to_the_previous_one(short_reference, tmp_path):
    grid, reference = short_reference
    out = tmp_path / "killed"
    checkpoint = out / "checkpoint" / "stream.npz"
    kill_once_written(_files.previous(checkpoint), "--config", grid, "--out", out, "--workers", 1)
    if not checkpoint.exists():  # killed between its two renames: the previous one is there, the next is not
        shutil.copy(_files.previous(checkpoint), checkpoint)
    hopeless = tmp_path / "hopeless"
    shutil.copytree(out, hopeless)
    checkpoint.write_bytes(checkpoint.read_bytes()[: checkpoint.stat().st_size // 2])  # a copy cut short

    result = sweep("--resume", "--out", out, "--workers", 1)
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and f"{checkpoint} cannot be read" in warnings[0], result.stderr
    assert warnings[0].endswith(f"resuming from the previous checkpoint {_files.previous(checkpoint)}")
    _assert_same_files(out, reference)

    # Both checkpoints unusable: one line, exit 2, nothing written.
    for path in (hopeless / "checkpoint" / "stream.npz", _files.previous(hopeless / "checkpoint" / "stream.npz")):
        path.write_bytes(path.read_bytes()[:1000])
    result = sweep("--resume", "--out", hopeless, "--workers", 1)
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert result.returncode == 2 and len(errors) == 1, result.stderr
    assert errors[0].startswith("error: no usable checkpoint:") and errors[0].endswith("run again with --overwrite")
    assert "stream.npz cannot be read" in errors[0] and "stream.npz.prev cannot be read" in errors[0]
    assert "Traceback" not in result.stderr and not (hopeless / "summary.csv").exists()


# ------------------------------------------------------------------ signals

LONG = GRID.replace("max_episodes = 150", "max_episodes = 600").replace("chunk_steps = 100", "chunk_steps = 20")
"""Long enough (short rounds, a checkpoint after each) to be signalled, and a CLI started, while it trains."""


def _workers(driver: int) -> list[int]:
    """The driver's training worker processes (not multiprocessing's resource tracker)."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError, IndexError):
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (proc / "cmdline").read_bytes()
            if ppid == driver and b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
                found.append(int(proc.name))
    return sorted(found)


def _training(grid: Path, out: Path) -> subprocess.Popen:
    """``experiments.sweep`` on 2 workers in its own process group, once it trains (a checkpoint is written)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.sweep", "--no-progress", "--config", grid, "--out", out, "--workers", "2"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 120
    while not (out / "checkpoint" / "stream.npz").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(0.3)
    assert proc.poll() is None and len(_workers(proc.pid)) == 2, "the run finished before it could be signalled"
    return proc


@pytest.fixture(scope="module")
def long_reference(tmp_path_factory) -> tuple[Path, Path]:
    return _reference(tmp_path_factory, LONG, workers=2)


def _assert_resumes_to(out: Path, reference: Path) -> None:
    result = sweep("--resume", "--out", out, "--workers", 1, *FINAL_CHECKPOINT_ONLY)  # another layout of executors
    assert result.returncode == 0, result.stderr
    _assert_same_files(out, reference)


@pytest.mark.parametrize(("signum", "to_group"), [(signal.SIGINT, True), (signal.SIGTERM, False)])
def test_a_signal_writes_a_checkpoint_and_ends_in_one_line(long_reference, tmp_path, signum, to_group):
    # Ctrl-C reaches the whole process group; a scheduler's SIGTERM, the driver.
    # (SIGKILL of the driver: tests._cli.kill_once_written checks that no worker outlives it.)
    grid, reference = long_reference
    out = tmp_path / "signalled"
    proc = _training(grid, out)
    if to_group:
        os.killpg(proc.pid, signum)
    else:
        os.kill(proc.pid, signum)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(f"interrupted by {signal.Signals(signum).name} at ") and "agent-steps (" in last, stderr
    assert last.endswith(f"continue with: python -m experiments.sweep --resume --out {out}")
    assert "Traceback" not in stderr
    assert_nothing_left(proc.pid)
    assert (out / "checkpoint" / "stream.npz").exists() and not (out / "summary.csv").exists()
    _assert_resumes_to(out, reference)


def test_a_folder_in_use_is_refused_and_a_lost_worker_stops_the_run(long_reference, tmp_path):
    import socket

    grid, reference = long_reference
    out = tmp_path / "lost"
    proc = _training(grid, out)
    try:
        result = sweep("--resume", "--out", out)
        assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
        assert f"{out}: in use by process {proc.pid} on {socket.gethostname()}" in result.stderr
        victim = _workers(proc.pid)[1]
        os.kill(victim, signal.SIGKILL)  # the OOM killer's way
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: training worker 1 (pid {victim}) was killed by SIGKILL"), stderr
    assert "Traceback" not in stderr
    assert_nothing_left(proc.pid)
    assert not (out / _files.LOCK_FILE).exists()  # released on the way out
    _assert_resumes_to(out, reference)


# ------------------------------------------------------------ reading back


@pytest.mark.parametrize("name", ["results.nc", "summary.csv", "metadata.json"])
def test_a_truncated_results_file_is_named_in_one_line(long_reference, tmp_path, name):
    import cartq_jax as cq
    from cartq_jax.sweep.results import ResultsError

    folder = tmp_path / "cut"
    shutil.copytree(long_reference[1], folder)
    path = folder / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(ResultsError, match=f"^{path}: cannot read"):
        cq.open_results(folder)
    render = ["experiments.render", "--results", folder, "--out", tmp_path / "a.gif"]
    for argv in (["experiments.analyze", folder], render):
        result = subprocess.run([sys.executable, "-m", *map(str, argv)], cwd=ROOT, capture_output=True, text=True)
        assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
        assert result.stderr.startswith(f"error: {path}: cannot read") and "Traceback" not in result.stderr


# ------------------------------------------------------------ results folders


def test_default_folders_of_runs_started_at_once_are_distinct(tmp_path):
    from cartq_jax.sweep import folder

    base = tmp_path / "results" / "tiny-20261221-120000"
    claimed = [folder._claim(base, defaulted=True) for _ in range(3)]
    assert [p.name for p in claimed] == [base.name, f"{base.name}-2", f"{base.name}-3"]
    for p in claimed:
        folder.release(p)
        assert not (p / _files.LOCK_FILE).exists()
    # Two sweeps at once, no --out: two folders, both complete.
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID.replace("max_episodes = 150", "max_episodes = 20"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    argv = [sys.executable, "-m", "experiments.sweep", "--no-progress", "--config", grid, "--workers", "1"]
    procs = [
        subprocess.Popen(list(map(str, argv)), cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    for p in procs:
        assert p.wait(timeout=300) == 0, p.stderr.read()
    made = sorted((tmp_path / "results").glob("grid-*"))
    assert len(made) == 2 and all((m / "metadata.json").exists() and not (m / ".lock").exists() for m in made)


# ------------------------------------------------------------------ full disk


def test_a_full_disk_ends_in_one_line_and_resume_completes_the_folder(short_reference, tmp_path):
    # The disk fills while results.nc is written (a test hook of _files: no tmpfs needed).
    grid, reference = short_reference
    out = tmp_path / "full"
    argv = [sys.executable, "-m", "experiments.sweep", "--no-progress", "--config", grid, "--out", out]
    env = {**os.environ, _files.FULL_DISK_HOOK: "results.nc"}
    result = subprocess.run(list(map(str, argv)), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {out / 'results.nc'}: no space left on the device (it needs about "), last
    assert " bytes, " in last and " free); " in last
    assert last.endswith("free some space and continue with --resume") and "Traceback" not in result.stderr
    assert _files.read_checkpoint(out / "checkpoint" / "stream.npz")  # the last good checkpoint, intact
    assert not (out / "results.nc").exists() and not (out / "metadata.json").exists()
    _assert_resumes_to(out, reference)


def test_a_full_disk_while_a_checkpoint_is_written_ends_in_one_line(short_reference, tmp_path):
    # Checkpoints are written by a background thread while training goes on: its error still ends
    # the run in one line, with its workers, and leaves no temporary file behind.
    grid, reference = short_reference
    out = tmp_path / "full"
    argv = [sys.executable, "-m", "experiments.sweep", "--no-progress", "--config", grid, "--out", out]
    env = {**os.environ, _files.FULL_DISK_HOOK: "stream.npz"}
    result = subprocess.run(
        [*map(str, argv), "--workers", "2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 1, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {out / 'checkpoint' / 'stream.npz'}: no space left on the device"), last
    assert last.endswith("free some space and continue with --resume") and "Traceback" not in result.stderr
    assert list((out / "checkpoint").iterdir()) == []
    assert not (out / "results.nc").exists() and not (out / "summary.csv").exists()
    _assert_resumes_to(out, reference)


def test_a_run_that_cannot_fit_on_the_disk_is_refused_at_once(tmp_path):
    import math

    import cartq_jax as cq

    bins = (40, 40, 40, 40)
    per_agent = cq.Shapes(num_states=math.prod(bins), max_edges=41, max_episodes=1000, window=100).bytes_per_agent()
    seeds = shutil.disk_usage(tmp_path).free // (3 * per_agent) + 1
    grid = tmp_path / "huge.toml"
    grid.write_text(f"[run]\nseeds = {seeds}\n[grid]\nbins = [[40, 40, 40, 40]]\n")
    result = sweep("--config", grid, "--out", tmp_path / "huge")
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert "the run's files need about" in result.stderr and "MiB free" in result.stderr
    assert not (tmp_path / "huge").exists()


def test_a_signal_while_results_are_written_leaves_a_resumable_folder(long_reference, tmp_path):
    # results.nc waits in its temporary file (a test hook of _files): the signal lands mid-write.
    grid, reference = long_reference
    out = tmp_path / "writing"
    # A child inherits an ignored SIGINT, and then Python installs no KeyboardInterrupt for it
    # (training catches the signal itself, writing does not). In CI an earlier test in this
    # pytest worker has left SIGINT ignored, so the child is started with a handler in place.
    command = [sys.executable, "-m", "experiments.sweep", "--no-progress", "--config", grid, "--out", out]
    command += FINAL_CHECKPOINT_ONLY  # training ends with a checkpoint whatever the interval: the one resumed
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = subprocess.Popen(
            [*command, "--workers", "2"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
            env={**os.environ, _files.SLOW_WRITE_HOOK: "results.nc"},
        )  # fmt: skip
    finally:
        signal.signal(signal.SIGINT, before)
    deadline = time.time() + 120
    while not list(out.glob(".results.nc.*")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it wrote results.nc"
    # The hook's sleep follows the file's creation; a signal landing sooner may hit a garbage
    # collection's weakref callback (h5py has many), where Python drops the KeyboardInterrupt.
    # If it still does, the run sleeps on: Ctrl-C again, as a user would.
    time.sleep(2)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert stderr.strip().splitlines()[-1].startswith("interrupted by SIGINT; continue with:"), stderr
    assert "Traceback" not in stderr
    assert_nothing_left(proc.pid)
    assert not (out / "results.nc").exists() and not list(out.glob(".results.nc.*"))  # the temporary file removed
    assert not (out / "metadata.json").exists() and (out / "checkpoint").exists()
    _assert_resumes_to(out, reference)
