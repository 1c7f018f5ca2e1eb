"""Train a list of agents in this process or in one pinned process per CPU core.

:func:`train_agents` is the engine's entry point for sweeps (every agent to
its budget, the FIFO :class:`~cartq_jax.engine.scheduler.Scheduler`) and
:func:`stream_agents` for any scheduler (a search). With one worker, the
slots live in this process, sharded over all its JAX devices (over every
process's devices in a ``jax.distributed`` run). With more, each worker
process holds its own slots (one program per shape class,
:mod:`cartq_jax.engine.classes`), pinned to its own CPU core with one CPU device,
and this process drives them in lockstep rounds over queues: XLA:CPU hands a
hot loop's many small kernels between the cores of a shared thread pool, and
one pinned process per core avoids that. Inside :func:`keep_workers` (every
sweep and search holds it) one run's worker processes serve the next.
Results are identical either way.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import queue as queue_lib
import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax._errors import WorkerLost
from cartq_jax.engine import classes, distributed, greedy, step, stream, xla_cpu
from cartq_jax.engine.batches import AgentResults, Settings, Timings
from cartq_jax.engine.scheduler import Scheduler
from cartq_jax.hparams import HParams, Shapes, stack


@dataclasses.dataclass(frozen=True)
class Overall:
    """A whole run's progress.

    Attributes:
        episodes: Episodes done, finished agents counted as complete.
        total: Episodes of the whole run's budget.
        active: Agents in a slot.
        agent_steps_per_s: Agent-steps per second of wall time, compiling excluded.
    """

    episodes: int
    total: int
    active: int
    agent_steps_per_s: float


DEFAULT_SLOTS_PER_DEVICE = 16
"""Slots per device unless given (``docs/performance.md`` has the measurements
that chose it); at least :func:`cartq_jax.engine.step.min_agents_per_device`."""


def slots_per_device(
    shapes: Shapes, num_agents: int, executors: int, memory_budget_bytes: int, slots: int | None = None
) -> int:
    """Slots per device: ``slots`` (default :data:`DEFAULT_SLOTS_PER_DEVICE`),
    no more than the agents need, no more than the memory budget holds, and
    not below the engine's minimum per device."""
    minimum = step.min_agents_per_device(shapes)
    wanted = DEFAULT_SLOTS_PER_DEVICE if slots is None else slots
    wanted = min(wanted, -(-num_agents // max(executors, 1)))
    fit = memory_budget_bytes // max(shapes.bytes_per_agent(), 1)
    return max(minimum, min(wanted, fit))


@dataclasses.dataclass(frozen=True)
class Pool:
    """Where a streamed run trains.

    Attributes:
        workers: Worker processes (1: this process, over all its devices).
        slots_per_device: Slots on each device of each executor, per shape
            class (one int: the same for every class).
        settings: Chunking, checkpoints, evaluation.
    """

    workers: int
    slots_per_device: int | tuple[int, ...]
    settings: Settings

    def slots_of(self, num_classes: int) -> tuple[int, ...]:
        """Each class's slots per device (an int: the same for every class)."""
        if isinstance(self.slots_per_device, int):
            return (self.slots_per_device,) * num_classes
        assert len(self.slots_per_device) == num_classes, (self.slots_per_device, num_classes)
        return tuple(self.slots_per_device)


def stream_agents(
    scheduler: Scheduler,
    hparams: HParams,
    keys: tuple[np.ndarray, np.ndarray],
    shapes: Shapes | classes.Layout,
    pool: Pool,
    checkpoint_dir: Path | None,
    *,
    resume: bool,
    on_progress: Callable[[stream.Progress], None] | None = None,
    evaluate: bool = True,
    meanwhile: Callable[[stream.Outcome], None] | None = None,
) -> tuple[stream.Outcome, dict[int, tuple[float, float]], dict[str, float]]:
    """Train what ``scheduler`` hands out, then evaluate every complete agent.

    Args:
        scheduler: The work.
        hparams: Every agent's hyperparameters, stacked (NumPy leaves).
        keys: Training and evaluation key data, each (agents, 2) uint32.
        shapes: The shape classes of the agents (:func:`cartq_jax.engine.classes.plan`),
            or one ``Shapes`` that holds every agent (one program).
        pool: Worker processes, slots and settings.
        checkpoint_dir: Folder of the run's checkpoint (written by process 0).
        resume: Continue from the checkpoint there.
        on_progress: Called after every round.
        evaluate: Evaluate the complete agents (``settings.eval_episodes`` greedy episodes).
        meanwhile: Called with the outcome once training is done, while the
            workers evaluate (e.g. to draw plots that need no evaluation).

    Returns:
        ``(outcome, evaluations, seconds)``: the stream's outcome, each
        complete agent's greedy ``(mean, std)`` (NaN without evaluation
        episodes), and ``seconds``: ``"eval"`` and ``"compile"``, the slowest
        executor's seconds evaluating and waiting for the evaluation program
        (as ``outcome.train_s`` and ``outcome.compile_s`` are training's), and
        ``"meanwhile"``, the seconds ``meanwhile`` took.
    """
    settings = pool.settings
    layout = shapes if isinstance(shapes, classes.Layout) else classes.Layout.single(shapes, len(keys[0]))
    slots = pool.slots_of(len(layout.classes))
    args = (layout, settings.chunk_steps, hparams, keys[0], keys[1], slots, settings.eval_episodes)
    # The checkpoint of the finished run is written while the agents are evaluated.
    with _executors(pool.workers, args) as executors, stream.CheckpointWriter() as writer:
        outcome = stream.drive(
            scheduler,
            executors,
            hparams=hparams,
            classes=stream.Classes.of_layout(layout),
            checkpoint_dir=checkpoint_dir,
            checkpoint_seconds=settings.checkpoint_seconds,
            resume=resume,
            report=on_progress,
            writer=writer,
        )
        seconds = {"eval": 0.0, "compile": 0.0, "meanwhile": 0.0}
        agents = np.asarray(sorted(outcome.finished), np.int64)
        evaluations = {int(a): (np.nan, np.nan) for a in agents}

        def hook() -> None:
            if meanwhile is not None:
                t0 = time.perf_counter()
                meanwhile(outcome)
                seconds["meanwhile"] = time.perf_counter() - t0

        if evaluate and settings.eval_episodes > 0 and len(agents):
            found, spent = _evaluate(executors, agents, outcome.finished, hook)
            evaluations.update(found)
            seconds.update(spent)
        else:
            hook()
    return outcome, evaluations, seconds


def _evaluate(
    executors, agents: np.ndarray, finished: dict, meanwhile: Callable[[], None]
) -> tuple[dict, dict[str, float]]:
    """Greedy evaluation of ``agents`` in groups of at most :data:`greedy.GROUP`,
    dealt over the executors, every group one program of the same size; all
    groups are queued first, so ``meanwhile`` (e.g. drawing the plots) runs
    in this process while the workers evaluate. Returns each agent's
    ``(mean, std)`` and the slowest executor's seconds evaluating and
    compiling the evaluation program (``{"eval": ..., "compile": ...}``)."""
    groups = -(-len(agents) // greedy.GROUP)
    groups = -(-groups // len(executors)) * len(executors)
    # Groups of agents of like final training means (how long their episodes
    # last), dealt in turn, give every executor a like share of the steps.
    # An agent's evaluation does not depend on its group (engine.greedy).
    agents = agents[np.argsort([finished[a].final_mean for a in agents], kind="stable")]
    sent = []
    for i, part in enumerate(np.array_split(agents, groups)):
        if len(part):
            executor = executors[i % len(executors)]
            executor.send_evaluate(part, [finished[a].policy for a in part])
            sent.append((part, executor))
    meanwhile()
    out, busy = {}, {id(e): collections.Counter() for e in executors}
    for part, executor in sent:
        means, stds, seconds = executor.receive_evaluate()
        busy[id(executor)].update(seconds)
        out.update({int(a): (m, s) for a, m, s in zip(part, means, stds, strict=True)})
    return out, {k: max(b[k] for b in busy.values()) for k in ("eval", "compile")}


def results_of(outcome: stream.Outcome, evaluations: dict, agents: np.ndarray, keep_q_tables: bool) -> AgentResults:
    """The complete ``agents``' results, in that order."""
    done = [outcome.finished[int(a)] for a in agents]
    records = np.stack([f.records for f in done])
    return AgentResults(
        returns=records[..., 0],
        lengths=records[..., 1].astype(np.int32),
        episodes=np.asarray([f.episode for f in done], np.int32),
        steps=np.asarray([f.step for f in done], np.int32),
        episodes_to_threshold=np.asarray([f.episodes_to_threshold for f in done], np.int32),
        steps_to_threshold=np.asarray([f.steps_to_threshold for f in done], np.int32),
        final_mean=np.asarray([f.final_mean for f in done], records.dtype),
        eval_mean=np.asarray([evaluations[int(a)][0] for a in agents]),
        eval_std=np.asarray([evaluations[int(a)][1] for a in agents]),
        q_tables=outcome.policies(agents) if keep_q_tables else None,
    )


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
    slots: int | None = None,
    on_progress: Callable[[Overall], None] | None = None,
    while_evaluating: Callable[[AgentResults], None] | None = None,
    tables_of: Callable[[AgentResults], Sequence[int]] | None = None,
) -> tuple[AgentResults | None, Timings, Shapes]:
    """Train, evaluate and collect every agent, streamed through fixed slots.

    Args:
        hparams: Per-agent hyperparameters.
        keys: The agents' training and evaluation keys as key data, each
            (agents, 2) uint32.
        settings: Chunking, checkpoints, evaluation.
        checkpoint_dir: Folder of the run's checkpoint (written by process 0).
        window: Rolling-mean window, episodes.
        memory_budget_bytes: Memory allowed for one executor's training state.
        resume: Continue from the checkpoint in ``checkpoint_dir``.
        workers: Training processes (see the module docstring).
        slots: Slots per device (default :data:`DEFAULT_SLOTS_PER_DEVICE`).
        on_progress: Called after every round.
        while_evaluating: Called on process 0 with the results before
            evaluation (``eval_mean`` and ``eval_std`` NaN) while the
            workers evaluate.
        tables_of: Without ``settings.keep_q_tables``: called with the
            results (no tables) and returns the agents whose final tables to
            return (``results.q_tables`` holds only theirs, ``q_table_agents``
            names them). Every finished agent's table is held until
            evaluation anyway; this spares a copy of all of them.

    Returns:
        ``(results, timings, shapes)``; ``results`` is None on processes other
        than 0 of a multi-process run, which train their share of every round
        but collect nothing.
    """
    import jax

    stacked = stack(hparams)
    layout = classes.plan(stacked, window=window)
    shapes = layout.union
    pool = make_pool(layout, len(hparams), settings, memory_budget_bytes, workers, slots)
    total = int(np.asarray(stacked.max_episodes).sum())
    executors = max(workers, 1)
    slots = sum(pool.slots_of(len(layout.classes))) * (jax.device_count() if executors == 1 else 1)
    timings = Timings(batch_size=slots, batches=executors, resumed=resume)
    report = None if on_progress is None else _overall(on_progress, total)
    everyone = np.arange(len(hparams))

    def meanwhile(outcome: stream.Outcome) -> None:
        if while_evaluating is not None and distributed.is_coordinator():
            nan = {int(a): (np.nan, np.nan) for a in everyone}
            while_evaluating(results_of(outcome, nan, everyone, settings.keep_q_tables))

    outcome, evaluations, seconds = stream_agents(
        Scheduler(stacked.max_episodes),
        stacked,
        keys,
        layout,
        pool,
        checkpoint_dir,
        resume=resume,
        on_progress=report,
        meanwhile=meanwhile,
    )
    timings.compile_s, timings.train_s = outcome.compile_s, outcome.train_s
    timings.eval_s, timings.eval_compile_s, timings.plots_s = seconds["eval"], seconds["compile"], seconds["meanwhile"]
    if not distributed.is_coordinator():
        return None, timings, shapes
    results = results_of(outcome, evaluations, everyone, settings.keep_q_tables)
    if tables_of is not None and not settings.keep_q_tables:
        chosen = np.asarray(tables_of(results), np.int64).reshape(-1)
        results.q_table_agents = chosen
        results.q_tables = outcome.policies(chosen)
    timings.agent_steps = int(results.steps.sum())
    # Greedy episodes run under the official rules, one reward per step: the returns are the lengths.
    timings.eval_agent_steps = round(float(np.nansum(results.eval_mean.astype(np.float64))) * settings.eval_episodes)
    return results, timings, shapes


def make_pool(
    shapes: Shapes | classes.Layout,
    num_agents: int,
    settings: Settings,
    memory_budget_bytes: int,
    workers: int,
    slots: int | None,
) -> Pool:
    """The pool a run of ``num_agents`` agents trains in: each shape class's
    slots sized from its own agents and bytes per agent (one ``Shapes``: one class)."""
    import jax

    devices = 1 if workers > 1 else jax.device_count()

    def per_device(s: Shapes, n: int) -> int:
        return slots_per_device(s, -(-n // devices), max(workers, 1), memory_budget_bytes, slots)

    if isinstance(shapes, Shapes):
        return Pool(workers=workers, slots_per_device=per_device(shapes, num_agents), settings=settings)
    sizes = tuple(per_device(s, len(shapes.agents(c))) for c, s in enumerate(shapes.classes))
    return Pool(workers=workers, slots_per_device=sizes, settings=settings)


def _overall(on_progress: Callable[[Overall], None], total: int) -> Callable[[stream.Progress], None]:
    started = time.perf_counter()

    def report(progress: stream.Progress) -> None:
        elapsed = time.perf_counter() - started - progress.compile_s
        rate = progress.steps / elapsed if elapsed > 0 else float("nan")
        on_progress(Overall(progress.episodes, total, progress.active, rate))

    return report


@dataclasses.dataclass(frozen=True)
class _Process:
    """A started worker process and its two queues."""

    process: Any
    inbox: Any
    outbox: Any


_kept: dict[int, list[_Process]] | None = None
"""Inside :func:`keep_workers`: the idle worker processes, by count; None outside it."""


@contextlib.contextmanager
def keep_workers():
    """Within it, the streamed runs of this process reuse their worker processes.

    A search trains three times (the search, the winner and the incumbents on
    held-out seeds), and each run would start its workers again: a Python
    interpreter, JAX and the engine imported, every program traced. Inside
    this context a run that ends normally leaves its workers idle, and the
    next run with as many workers sends them its programs; a run that ends on
    an error, a signal or a lost worker stops its workers as before. The
    workers are stopped when the context ends. Nested contexts are one.
    Results do not depend on it: a worker builds a new
    :class:`~cartq_jax.engine.stream.Programs` for every run."""
    global _kept
    if _kept is not None:
        yield
        return
    _kept = {}
    try:
        yield
    finally:
        kept, _kept = _kept, None
        for processes in kept.values():
            _stop(processes)


def _start(workers: int) -> list[_Process]:
    """``workers`` worker processes, worker ``w`` pinned to the ``w``-th usable core (mod their number)."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    started = []
    for w in range(workers):
        core = cores[w % len(cores)] if cores else None
        inbox, outbox = context.Queue(), context.Queue()
        # The process gets only small arguments: spawn blocks the parent
        # while the child unpickles them; the rest follows over its inbox.
        process = context.Process(target=_worker_main, args=(w, workers, core, inbox, outbox), daemon=True)
        started.append(_Process(process, inbox, outbox))
    with _main_module_hidden():
        for p in started:
            p.process.start()
    return started


def _stop(processes: list[_Process]) -> None:
    """Stop worker processes: a stop message, then SIGKILL for any still alive after 10 s."""
    for p in processes:
        with contextlib.suppress(ValueError, OSError):  # a queue closed by a lost worker
            p.inbox.put(("stop", None))
    for p in processes:
        p.process.join(timeout=10)
        if p.process.is_alive():
            p.process.kill()
            p.process.join()


@contextlib.contextmanager
def _executors(workers: int, args: tuple):
    """The executors of a run: this process, or ``workers`` pinned processes
    (kept ones, inside :func:`keep_workers`)."""
    if workers <= 1:
        programs = stream.Programs(*args)
        programs.start_compiling()
        yield [stream.LocalExecutor(programs)]
        return
    processes = _kept.pop(workers, None) if _kept is not None else None
    if processes is None or not all(p.process.is_alive() for p in processes):
        if processes is not None:
            _stop(processes)
        processes = _start(workers)
    remotes = [RemoteExecutor(w, p, args[5]) for w, p in enumerate(processes)]  # one device per worker
    for r in remotes:
        r.inbox.put(("init", args))
    ended = False
    try:
        yield remotes
        ended = True
    finally:  # also when the driver stops on a signal or a lost worker
        if ended and _kept is not None and workers not in _kept:
            _kept[workers] = processes  # every reply received: idle, ready for the next run
        else:
            _stop(processes)


class RemoteExecutor:
    """A :class:`~cartq_jax.engine.stream.Programs` in a worker process."""

    def __init__(self, worker: int, started: _Process, slots: Sequence[int]):
        self.worker, self.process, self.inbox, self.outbox = worker, started.process, started.inbox, started.outbox
        self.size = int(sum(slots))
        self.slot_class = np.repeat(np.arange(len(slots)), slots)

    def send(self, placed, snapshot, seconds) -> None:
        self.inbox.put(("round", (list(placed), snapshot, seconds)))

    def receive(self):
        return self._get("round")

    def send_evaluate(self, agents, policies) -> None:
        self.inbox.put(("evaluate", (agents, policies)))

    def receive_evaluate(self):
        return self._get("evaluate")

    def _get(self, expected: str):
        while True:
            try:
                kind, payload = self.outbox.get(timeout=1.0)
            except queue_lib.Empty:
                if not self.process.is_alive():
                    code = self.process.exitcode
                    how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
                    raise WorkerLost(
                        f"training worker {self.worker} (pid {self.process.pid}) {how}; the other workers were "
                        "stopped and the last checkpoint kept"
                    ) from None
                continue
            if kind == "error":
                raise RuntimeError(f"training {payload}")
            assert kind == expected, (kind, expected)
            return payload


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


def _worker_main(worker, workers, core, inbox, outbox) -> None:
    """Entry point of a worker process: pinned to one core, one CPU device,
    one :class:`~cartq_jax.engine.stream.Programs` per run, driven by the parent."""
    import ctypes

    # Die with the parent (e.g. on kill -9), never train on as an orphan.
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    # Ctrl-C reaches the whole process group, and SLURM signals every process:
    # the driver decides when to stop (after a checkpoint), and stops the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    try:
        xla_cpu.configure_worker()  # before JAX starts: one CPU device, the small-loop flag
        while True:
            kind, payload = inbox.get()
            if kind == "stop":
                break
            if kind == "init":  # a run's programs (inside keep_workers, one run after another)
                slot_trainer = None  # the last run's slots are freed before the next run's are made
                slot_trainer = stream.Programs(*payload)
                slot_trainer.start_compiling(worker, workers)
            elif kind == "round":
                slot_trainer.load(payload[0])
                outbox.put(("round", slot_trainer.run(payload[1], payload[2])))
            elif kind == "evaluate":
                outbox.put(("evaluate", slot_trainer.evaluate(*payload)))
    except BaseException:
        outbox.put(("error", f"worker {worker} failed:\n{traceback.format_exc()}"))
        raise
    # Done: exit without tearing the interpreter down, which with JAX's
    # backends takes most of a second the driver would wait for; nothing in
    # this process needs it (the replies are sent, the streams flushed).
    stream.stop_compiling()
    outbox.close()
    outbox.join_thread()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
