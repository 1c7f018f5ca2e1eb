"""What the end-to-end tests share: the sweep CLI as a subprocess, many
bad-input command lines in one subprocess, CSV rows, a run killed with SIGKILL
once it has written a file, and its process group."""

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


FINAL_CHECKPOINT_ONLY = ("--run.checkpoint-seconds", "1e9")
"""Flags for a run that needs no checkpoint but its last (written when training ends, or on a signal).
The grids of runs to kill or signal set ``checkpoint_seconds = 0``, so that a checkpoint is there to
stop at; with it a run writes one after every chunk, and each round lasts one chunk. References and
resumes skip that: results never depend on it (``RESUME_RUN_SETTINGS``)."""


def sweep(*args) -> subprocess.CompletedProcess:
    """``python -m experiments.sweep --no-progress ARGS`` from the repository root."""
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", "--no-progress", *map(str, args)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def run_many(module: str, calls, timeout: float = 300) -> list[subprocess.CompletedProcess]:
    """``python -m MODULE ARGS`` for each ``(args, env)`` of ``calls`` (``env``: variables
    added to this process's), all in one subprocess (``tests/_cli_batch.py``): for command
    lines that end on bad input, where a process each would mostly import JAX again.
    Returns one result per call, with its own exit code, stdout and stderr."""
    import tempfile

    path_var = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calls.json"
        spec = [{"module": module, "argv": [str(a) for a in args], "env": dict(env)} for args, env in calls]
        path.write_text(json.dumps(spec))
        done = subprocess.run(
            [sys.executable, str(ROOT / "tests" / "_cli_batch.py"), str(path)],
            cwd=ROOT, capture_output=True, text=True, timeout=timeout,
            env={**os.environ, "PYTHONPATH": path_var},
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]
        results = json.loads(Path(str(path) + ".out").read_text())
    return [subprocess.CompletedProcess([module, *map(str, args)], r["returncode"], r["stdout"], r["stderr"])
            for (args, _), r in zip(calls, results, strict=True)]  # fmt: skip


def bad_out_runs(tmp_path_factory, module: str, cases) -> dict:
    """``python -m MODULE --out TMP/out ARGS`` for each ``(args, ...)`` of ``cases`` through
    :func:`run_many`, each in a folder ``TMP`` of its own (``{tmp}`` in an argument names it;
    an ``--resume`` case finds ``TMP/out`` made, empty):
    ``{args: (TMP/out, result)}``."""
    outs, calls = [], []
    for i, (args, *_) in enumerate(cases):
        tmp = tmp_path_factory.mktemp(f"bad{i}")
        if "--resume" in args:
            (tmp / "out").mkdir()
        outs.append(tmp / "out")
        calls.append((["--out", tmp / "out", *(a.format(tmp=tmp) for a in args)], {}))
    results = run_many(module, calls)
    return {args: (out, r) for (args, *_), out, r in zip(cases, outs, results, strict=True)}


def assert_one_error_line(module: str, args, expected: str) -> None:
    """``python -m MODULE ARGS`` exits 2 with the one line ``expected`` names, and no traceback."""
    result = subprocess.run(
        [sys.executable, "-m", module, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert expected in result.stderr and "Traceback" not in result.stderr


def resolved_config(path: Path) -> str:
    """A saved ``config.toml`` without its first line, which names the file it came from."""
    return path.read_text().split("\n", 1)[1]


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def kill_once_written(marker: Path, *args, settle: float = 0.3) -> None:
    """Start ``experiments.sweep ARGS`` in its own process group, wait until
    ``marker`` exists (and ``settle`` seconds more), then kill the driver with
    SIGKILL; fails if the run ended first, or if any of its processes (its
    workers) outlives it."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.sweep", "--no-progress", *map(str, args)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 120
    while not marker.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(settle)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert_nothing_left(proc.pid)


def process_group(pgid: int) -> list[int]:
    """The live processes of process group ``pgid``."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[2]) == pgid and fields[0] != "Z":
                pids.append(int(stat.parent.name))
    return pids


def assert_nothing_left(pgid: int) -> None:
    """No process of group ``pgid`` runs (within 5 s: multiprocessing's
    resource tracker ends once the driver has; workers die with it)."""
    deadline = time.time() + 5
    while process_group(pgid) and time.time() < deadline:
        time.sleep(0.05)
    assert process_group(pgid) == [], "a process of the run outlived it"
