"""Train a list of agents in this process or in one pinned process per CPU core.

:func:`train_agents` is the engine's entry point for sweeps. With one worker,
batches train in this process, sharded over all its JAX devices (over every
process's devices in a ``jax.distributed`` run). With more, each batch trains
in one of the worker processes, each pinned to its own CPU core with one CPU
device: XLA:CPU hands a hot loop's many small kernels between the cores of a
shared thread pool, and one pinned process per core avoids that. Results are
identical either way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from cartq_jax.engine import batches, distributed
from cartq_jax.engine.batches import AgentResults, Plan, Progress, Settings, Timings
from cartq_jax.hparams import HParams, Shapes, stack


@dataclasses.dataclass(frozen=True)
class Overall:
    """A whole run's progress, from every batch's latest :class:`Progress`.

    Attributes:
        episodes: Episodes done, finished agents counted as complete.
        total: Episodes of the whole run's budget.
        active: Agents still training.
        agent_steps_per_s: Agent-steps per second of wall time, compiling excluded.
    """

    episodes: int
    total: int
    active: int
    agent_steps_per_s: float


def train_agents(
    hparams: Sequence[HParams],
    keys: tuple[np.ndarray, np.ndarray],
    settings: Settings,
    checkpoint_dir: Path,
    *,
    window: int,
    memory_budget_bytes: int,
    resume: bool,
    workers: int = 1,
    on_progress: Callable[[Overall], None] | None = None,
) -> tuple[AgentResults | None, Timings, Shapes]:
    """Train, evaluate and collect every agent.

    Args:
        hparams: Per-agent hyperparameters.
        keys: The agents' training and evaluation keys as key data, each
            (agents, 2) uint32.
        settings: Chunking, checkpoints, evaluation.
        checkpoint_dir: Folder of the run's checkpoints (written by process 0).
        window: Rolling-mean window, episodes.
        memory_budget_bytes: Memory allowed for one batch's training state.
        resume: Continue from the checkpoints in ``checkpoint_dir``.
        workers: Training processes (see the module docstring).
        on_progress: Called after every chunk of every batch.

    Returns:
        ``(results, timings, shapes)``; ``results`` is None on processes other
        than 0 of a multi-process run, which train their share of every batch
        but collect nothing.
    """
    import jax

    devices = 1 if workers > 1 else jax.device_count()
    plan = batches.make_plan(hparams, window, memory_budget_bytes, devices, workers, batches.default_max_per_device())
    plan = batches.keep_plan(plan, checkpoint_dir, resume)
    stacked = stack(hparams)
    timings = Timings(batch_size=plan.batch_size, batches=len(plan.batches), resumed=resume)
    total = int(np.asarray(stacked.max_episodes).sum())
    latest: dict[int, Progress] = {}
    started = time.perf_counter()

    def report(progress: Progress) -> None:
        latest[progress.batch] = progress
        timings.compile_s = max(timings.compile_s, progress.compile_s)
        if on_progress is not None:
            elapsed = time.perf_counter() - started - timings.compile_s
            steps = sum(p.steps for p in latest.values())
            rate = steps / elapsed if elapsed > 0 else float("nan")
            done = sum(p.episodes for p in latest.values())
            on_progress(Overall(done, total, sum(p.active for p in latest.values()), rate))

    if workers <= 1:
        batches.train_batches(0, 1, plan, stacked, keys, settings, checkpoint_dir, resume, report)
    else:
        _run_workers(workers, plan, stacked, keys, settings, checkpoint_dir, resume, report)
    if not distributed.is_coordinator():
        return None, timings, plan.shapes
    results, per_batch = _collect(plan, checkpoint_dir)
    worker_of = np.arange(len(plan.batches)) % max(workers, 1)
    per_worker = np.array([per_batch[worker_of == w].sum(axis=0) for w in range(max(workers, 1))])
    # Workers run concurrently: the run took as long as its slowest worker.
    timings.compile_s, timings.train_s, timings.eval_s = per_worker.max(axis=0)
    timings.agent_steps = int(results.steps.sum())
    return results, timings, plan.shapes


def _collect(plan: Plan, checkpoint_dir: Path) -> tuple[AgentResults, np.ndarray]:
    """Every batch's results in agent order, and each batch's
    ``[compile, train, eval]`` seconds, shape (batches, 3)."""
    parts, per_batch = [], []
    for b in range(len(plan.batches)):
        part, seconds = batches.load_batch(batches.batch_file(checkpoint_dir, b))
        parts.append(part)
        per_batch.append(seconds)
    order = np.argsort(np.concatenate(plan.batches), kind="stable")
    return AgentResults.concatenate(parts).take(order), np.asarray(per_batch)


def _run_workers(workers, plan, hparams, keys, settings, checkpoint_dir, resume, report) -> None:
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    # Children get one CPU device each, whatever the parent was given.
    env_flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join(f for f in env_flags.split() if "host_platform_device_count" not in f)
    try:
        procs = []
        for w in range(workers):
            core = cores[w % len(cores)] if cores else None
            args = (w, workers, core, plan, hparams, keys, settings, checkpoint_dir, resume, queue)
            procs.append(context.Process(target=_worker_main, args=args, daemon=True))
        with _main_module_hidden():
            for p in procs:
                p.start()
    finally:
        os.environ["XLA_FLAGS"] = env_flags
    finished = 0
    try:
        while finished < workers:
            try:
                kind, payload = queue.get(timeout=1.0)
            except Exception:
                dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"training worker exited with code {dead[0].exitcode}") from None
                continue
            if kind == "progress":
                report(payload)
            elif kind == "done":
                finished += 1
            else:
                raise RuntimeError(f"training {payload}")
    finally:
        for p in procs:
            if p.is_alive() and finished < workers:
                p.kill()
            p.join()


@contextlib.contextmanager
def _main_module_hidden():
    """Start processes without telling them the parent's ``__main__``.

    A spawned process first re-imports the parent's main module, which runs
    a user's script again (and ``run_sweep`` in it) unless it is guarded by
    ``if __name__ == "__main__"``. The workers need nothing from it: their
    target and arguments live in cartq_jax."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved = {name: main.__dict__[name] for name in ("__file__", "__spec__") if name in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


def _worker_main(worker, workers, core, plan, hparams, keys, settings, checkpoint_dir, resume, queue) -> None:
    """Entry point of a worker process: pinned to one core, one CPU device."""
    import ctypes
    import signal

    # Die with the parent (e.g. on kill -9), never train on as an orphan.
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    try:
        import cartq_jax.engine  # noqa: F401  (sets XLA:CPU's flags before JAX starts)

        def report(progress: Progress) -> None:
            queue.put(("progress", progress))

        batches.train_batches(worker, workers, plan, hparams, keys, settings, checkpoint_dir, resume, report)
        queue.put(("done", worker))
    except BaseException:
        queue.put(("error", f"worker {worker} failed:\n{traceback.format_exc()}"))
        raise
