"""Train a sweep's agents: batches that fit a memory budget, each one compiled
``jit(vmap)`` program sharded over its process's devices (one process per CPU
core by default, see :func:`run_agents`), run in time chunks with an atomic
checkpoint at the end of the first chunk past every ``run.checkpoint_seconds``
so ``--resume`` continues a killed run. Agents that finish are compacted out of
the compiled batch.

Agents are ordered configuration-major (agent ``c * seeds + s`` is seed ``s``
of configuration ``c``). Seed ``s`` has the key ``fold_in(key(master), s)`` in
every configuration (common random numbers across configurations), split
into a training key and an evaluation key. An agent's results depend only on
its key and its own hyperparameters, so batching, device count and chunk size
never change them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import cartq_jax as cq
from cartq_jax import trainer
from cartq_jax.hparams import take
from experiments import distributed, io, xla_cpu
from experiments.config import ENV_PARAMS, RunConfig
from experiments.io import CHECKPOINT_DIR


class BudgetError(ValueError):
    """The memory budget cannot hold even one agent per device."""


class CheckpointError(ValueError):
    """A resumed run's checkpoint does not belong to this run."""


@dataclasses.dataclass
class AgentResults:
    """Per-agent results as NumPy arrays, agents configuration-major.

    Attributes:
        returns: Return of each episode, NaN past the last; (agents, max_episodes).
        lengths: Length of each episode, 0 past the last; (agents, max_episodes).
        episodes: Episodes trained; (agents,).
        steps: Environment steps trained; (agents,).
        episodes_to_threshold: Episodes when the rolling mean first reached the
            threshold, -1 if never; (agents,).
        steps_to_threshold: Steps at that moment, -1 if never; (agents,).
        final_mean: Mean return of the last ``window`` episodes; (agents,).
        eval_mean, eval_std: Greedy return under the official CartPole-v1 rules
            over ``eval_episodes`` episodes (NaN if none); (agents,).
        q_tables: Final tables, (agents, num_states, 2), or None if not kept.
    """

    returns: np.ndarray
    lengths: np.ndarray
    episodes: np.ndarray
    steps: np.ndarray
    episodes_to_threshold: np.ndarray
    steps_to_threshold: np.ndarray
    final_mean: np.ndarray
    eval_mean: np.ndarray
    eval_std: np.ndarray
    q_tables: np.ndarray | None = None

    @classmethod
    def concatenate(cls, parts: Sequence[AgentResults]) -> AgentResults:
        fields = {}
        for f in dataclasses.fields(cls):
            values = [getattr(p, f.name) for p in parts]
            fields[f.name] = None if values[0] is None else np.concatenate(values)
        return cls(**fields)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclasses.dataclass
class Timings:
    """Wall-clock seconds and work done, for ``metadata.json``."""

    compile_s: float = 0.0
    train_s: float = 0.0
    eval_s: float = 0.0
    agent_steps: int = 0
    batches: int = 0
    batch_size: int = 0
    resumed: bool = False

    @property
    def agent_steps_per_s(self) -> float:
        return self.agent_steps / self.train_s if self.train_s > 0 else float("nan")


def hparams_for(config: dict[str, Any], run: RunConfig) -> cq.HParams:
    """One agent's hyperparameters from an expanded configuration dict."""
    env = cq.EnvParams(**{k: config[k] for k in ENV_PARAMS}, max_steps_in_episode=run.max_episode_steps)
    return cq.make_hparams(
        alpha=config["alpha"],
        epsilon=config["epsilon"],
        gamma=config["gamma"],
        bins=config["bins"],
        bounds=config["bounds"],
        bootstrap_terminal=config["bootstrap_terminal"],
        q_init=config["q_init"],
        env=env,
        max_episodes=run.max_episodes,
        total_steps=run.total_steps,
        threshold=run.threshold,
        stop_on_threshold=run.stop_on_threshold,
    )


def agent_keys(master_seed: int, num_configs: int, seeds: int) -> tuple[jax.Array, jax.Array]:
    """Training and evaluation keys per agent, each shape (configs * seeds,)."""
    per_seed = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(master_seed), s))(np.arange(seeds))
    train_key, eval_key = jax.vmap(jax.random.split, out_axes=1)(per_seed)
    return jax.numpy.tile(train_key, num_configs), jax.numpy.tile(eval_key, num_configs)


def plan_batch_size(num_agents: int, bytes_per_agent: int, budget_bytes: int, devices: int) -> int:
    """Largest batch (a multiple of ``devices``, at most all agents, rounded
    up to a multiple of ``devices``) whose training state fits the budget.

    Raises:
        BudgetError: if not even one agent fits.
    """
    fit = budget_bytes // max(bytes_per_agent, 1)
    if fit < 1:
        raise BudgetError(
            f"one agent needs {bytes_per_agent / 2**20:.3g} MiB, more than the memory budget of "
            f"{budget_bytes / 2**20:.3g} MiB (raise --memory-budget-mb or use fewer bins / episodes)"
        )
    padded_all = -(-num_agents // devices) * devices
    return int(min(padded_all, max(devices, fit // devices * devices)))


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _state_to_arrays(state: trainer.TrainState) -> dict[str, np.ndarray]:
    """The state's leaves (keys as their data) as whole host arrays, gathered
    from every process in a multi-process run."""
    leaves = [jax.random.key_data(x) if _is_key(x) else x for x in jax.tree.leaves(state)]
    return {f"leaf_{i:02d}": x for i, x in enumerate(distributed.to_host(leaves))}


def _state_from_arrays(arrays: dict[str, np.ndarray], like: trainer.TrainState) -> trainer.TrainState:
    leaves, treedef = jax.tree.flatten(like)
    restored = []
    for i, ref in enumerate(leaves):
        value = arrays[f"leaf_{i:02d}"]
        restored.append(jax.random.wrap_key_data(value) if _is_key(ref) else value)
    return jax.tree.unflatten(treedef, restored)


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a sweep's agents are cut into batches.

    Attributes:
        batches: Agent indices of each batch; agents are dealt out in turn
            (agent ``i`` goes to batch ``i % len(batches)``), so every batch
            holds a mix of configurations and the batches take similar time.
        shapes: Static array sizes shared by every batch.
        batch_size: Upper bound on agents per batch (before device padding).
    """

    batches: tuple[np.ndarray, ...]
    shapes: cq.Shapes
    batch_size: int


def make_plan(
    hparams: Sequence[cq.HParams],
    run: RunConfig,
    memory_budget_bytes: int,
    devices: int,
    workers: int,
    max_per_device: int | None = None,
) -> Plan:
    """Batches that fit the memory budget, at least one per worker process,
    and at most ``max_per_device`` agents per device (no limit if None)."""
    num_agents = len(hparams)
    shapes = cq.Shapes.for_batch(cq.stack(hparams), window=run.window)
    fit = plan_batch_size(num_agents, shapes.bytes_per_agent(), memory_budget_bytes, devices)
    batch_size = min(fit, -(-num_agents // max(workers, 1)))
    if max_per_device is not None:
        batch_size = min(batch_size, max_per_device * devices)
    num_batches = -(-num_agents // batch_size)
    batches = tuple(np.arange(b, num_agents, num_batches) for b in range(num_batches))
    return Plan(batches=batches, shapes=shapes, batch_size=batch_size)


PLAN_FILE = "plan.json"


def state_layout(shapes: cq.Shapes) -> list[str]:
    """One agent's training state, a ``"path shape dtype"`` line per leaf.

    Saved with a run's plan: checkpoints written by code whose state differs
    (another version of cartq_jax) are refused on ``--resume`` instead of
    misread.
    """
    leaves = jax.tree.leaves_with_path(_state_shapes(shapes))
    return [f"{jax.tree_util.keystr(p)} {tuple(x.shape)} {x.dtype}" for p, x in leaves]


def _state_shapes(shapes: cq.Shapes) -> trainer.TrainState:
    """One agent's training state as shapes and dtypes only (``jax.eval_shape``)."""
    return jax.eval_shape(lambda k, h: trainer.init(k, h, shapes), jax.random.key(0), cq.make_hparams())


def _keep_plan(plan: Plan, out_dir: Path, resume: bool) -> Plan:
    """The plan a resumed run started with (its checkpoints belong to those
    batches, whatever ``--workers`` or ``--devices`` are now); a new run saves
    its plan beside its checkpoints."""
    path = out_dir / CHECKPOINT_DIR / PLAN_FILE
    coordinator = distributed.is_coordinator()
    layout = state_layout(plan.shapes)
    if resume and distributed.agree(coordinator and path.exists()):
        text = distributed.broadcast_text(path.read_text(encoding="utf-8") if coordinator else None)
        saved = json.loads(text)
        if saved.get("state_layout") != layout:
            raise CheckpointError(
                f"{path}: these checkpoints hold a training state of another layout (written by another "
                "version of cartq_jax) and cannot be resumed; run again with --overwrite"
            )
        batches = tuple(np.asarray(b, dtype=np.int64) for b in saved["batches"])
        if sorted(np.concatenate(batches).tolist()) != list(range(sum(len(b) for b in plan.batches))):
            raise CheckpointError(f"{path}: the saved batches do not cover this run's agents")
        return dataclasses.replace(plan, batches=batches, batch_size=max(len(b) for b in batches))
    if coordinator:
        io.write_json(path, {"batches": [b.tolist() for b in plan.batches], "state_layout": layout})
    return plan


SMALLEST_BUCKET = 8
"""Fewest agents per device a batch compacts to. On one core a step took
0.45 us for 2 agents and 0.54 us for 8, while each further program took
1.5-2 s to compile, so the last few agents of a batch train in a bucket of 8."""


class _BatchTrainer:
    """Trains batches on this process's devices: one compiled chunk program
    per padded batch size, every device running it on its own agents."""

    def __init__(self, run: RunConfig, shapes: cq.Shapes):
        self.run, self.shapes = run, shapes
        self.devices = jax.devices()
        self.mesh = Mesh(np.asarray(self.devices), ("agents",))
        self.sharding = NamedSharding(self.mesh, PartitionSpec("agents"))
        spec = PartitionSpec("agents")
        # Every device runs the single-device program on its own agents (no
        # cross-device gathers), so results cannot depend on the device count.
        self.chunk = jax.jit(
            jax.shard_map(
                functools.partial(trainer.run_batch, shapes=shapes, num_steps=run.chunk_steps),
                mesh=self.mesh,
                in_specs=(spec, spec),
                out_specs=spec,
                check_vma=False,
            ),
            donate_argnums=0,
        )
        self.evaluate = jax.jit(
            jax.shard_map(
                functools.partial(
                    cq.evaluate_batch, shapes=shapes, num_episodes=max(run.eval_episodes, 1), env_params=cq.EnvParams()
                ),
                mesh=self.mesh,
                in_specs=(spec, spec, spec),
                out_specs=(spec, spec),
                check_vma=False,
            )
        )
        self.compiled: dict[int, Any] = {}
        self.like = _state_shapes(shapes)
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree.leaves_with_path(self.like)]
        self.step_leaf = f"leaf_{paths.index('.step'):02d}"
        self.q_leaf = f"leaf_{paths.index('.q_table'):02d}"
        self.episode_leaf = f"leaf_{paths.index('.episode'):02d}"

    def _bucket(self, active: int, batch: int) -> int:
        """Agents to compile for: ``batch`` (padded to the devices, and to
        ``MIN_AGENTS_PER_DEVICE`` per device) divided by 4 until ``active``
        would no longer fit, but not below :data:`SMALLEST_BUCKET` per device,
        so a batch compiles at most a handful of programs as its agents finish."""
        devices = len(self.devices)
        smallest = max(trainer.MIN_AGENTS_PER_DEVICE, SMALLEST_BUCKET) * devices
        size = max(-(-batch // devices) * devices, smallest)
        while size // 4 >= active and size // 4 >= smallest:
            size = -(-(size // 4) // devices) * devices
        return size

    def _like(self, host: dict[str, np.ndarray], rows: np.ndarray) -> trainer.TrainState:
        """The training state of agents ``rows`` from its host arrays."""
        return _state_from_arrays({k: v[rows] for k, v in host.items()}, self.like)

    def _put(self, host: dict[str, np.ndarray], rows: np.ndarray) -> trainer.TrainState:
        """:meth:`_like`, sharded over the devices (of every process)."""
        return _state_from_arrays(
            distributed.to_global({k: v[rows] for k, v in host.items()}, self.sharding), self.like
        )

    def _episodes(self, host: dict[str, np.ndarray], active: np.ndarray) -> int:
        """Episodes done in the batch, finished agents counted as complete."""
        episodes = np.full(host[self.step_leaf].shape[0], self.run.max_episodes)
        episodes[active] = host[self.episode_leaf][active]
        return int(episodes.sum())

    def train(
        self,
        b: int,
        agents: np.ndarray,
        hparams: cq.HParams,
        train_keys: np.ndarray,
        eval_keys: np.ndarray,
        out_dir: Path,
        resume: bool,
        report: Callable[[int, int, int, int, float, float], None],
    ) -> AgentResults:
        """Train batch ``b`` (agents ``agents`` of the stacked ``hparams``),
        checkpointing every ``run.checkpoint_seconds``; returns its results and writes them to
        ``checkpoint/batch-<b>.npz``."""
        run, shapes, n = self.run, self.shapes, len(agents)
        hp = take(hparams, agents)
        state_file = out_dir / CHECKPOINT_DIR / f"state-{b:04d}.npz"
        coordinator = distributed.is_coordinator()
        if resume and coordinator and state_file.exists():
            host = io.read_npz(state_file)
        else:
            keys = jax.random.wrap_key_data(train_keys[agents])
            host = _state_to_arrays(trainer.init_batch(keys, hp, shapes))
        # Process 0's state (a checkpoint, when resuming) on every process.
        host = {name: np.array(leaf) for name, leaf in distributed.broadcast(host).items()}  # writable copies
        compile_s = train_s = 0.0
        saved_at = time.monotonic()
        steps_start = int(host[self.step_leaf].sum())
        while True:
            active = np.flatnonzero(np.asarray(trainer.active_batch(self._like(host, np.arange(n)), hp)))
            steps = int(host[self.step_leaf].sum()) - steps_start
            report(b, self._episodes(host, active), len(active), steps, train_s, compile_s)
            if not len(active):
                break
            # Train only the agents still active, in the smallest bucket that
            # holds them (duplicates of the last one pad it; they compute the
            # same values, written back twice). Frozen agents cost nothing.
            size = self._bucket(len(active), n)
            chosen = np.concatenate([active, np.full(size - len(active), active[-1])])
            state = self._put(host, chosen)
            hp_dev = distributed.to_global(take(hp, chosen), self.sharding)
            if size not in self.compiled:
                t0 = time.perf_counter()
                options = xla_cpu.chunk_compiler_options(size // len(self.devices), jax.default_backend())
                self.compiled[size] = self.chunk.lower(state, hp_dev).compile(compiler_options=options)
                compile_s += time.perf_counter() - t0
            run_chunk = self.compiled[size]
            while True:
                t0 = time.perf_counter()
                state = run_chunk(state, hp_dev)
                still = int(distributed.to_host(trainer.active_batch(state, hp_dev)).sum())
                train_s += time.perf_counter() - t0
                leaving = still == 0 or self._bucket(still, n) < size
                # Process 0's clock decides for every process (the copy below is a collective).
                due = distributed.agree(time.monotonic() - saved_at >= run.checkpoint_seconds)
                if leaving or due:
                    for name, leaf in _state_to_arrays(state).items():
                        host[name][chosen] = leaf
                if due:
                    if coordinator:
                        io.write_npz(state_file, host)
                    saved_at = time.monotonic()
                if leaving:
                    break
                # Progress from the two small leaves, without copying the tables and records.
                counts = distributed.to_host([state.step, state.episode])
                host[self.step_leaf][chosen], host[self.episode_leaf][chosen] = counts
                steps = int(host[self.step_leaf].sum()) - steps_start
                report(b, self._episodes(host, active), still, steps, train_s, compile_s)
        # Evaluate all agents, padded to the devices by repeating the last one.
        size = -(-n // len(self.devices)) * len(self.devices)
        rows = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
        t0 = time.perf_counter()
        if run.eval_episodes > 0:
            q_tables = distributed.to_global(host[self.q_leaf][rows], self.sharding)
            ekeys = jax.random.wrap_key_data(distributed.to_global(eval_keys[agents][rows], self.sharding))
            hp_dev = distributed.to_global(take(hp, rows), self.sharding)
            eval_returns = distributed.to_host(self.evaluate(ekeys, q_tables, hp_dev)[0])[:n]
            eval_mean, eval_std = eval_returns.mean(axis=1), eval_returns.std(axis=1)
        else:
            eval_mean = eval_std = np.full(n, np.nan)
        eval_s = time.perf_counter() - t0
        state = self._like(host, np.arange(n))
        part = AgentResults(
            returns=np.asarray(state.returns)[:n],
            lengths=np.asarray(state.lengths)[:n],
            episodes=np.asarray(state.episode)[:n],
            steps=np.asarray(state.step)[:n],
            episodes_to_threshold=np.asarray(state.episodes_to_threshold)[:n],
            steps_to_threshold=np.asarray(state.steps_to_threshold)[:n],
            final_mean=np.asarray(trainer.rolling_mean(state, shapes))[:n],
            eval_mean=eval_mean,
            eval_std=eval_std,
            q_tables=np.asarray(state.q_table)[:n] if run.save_q_tables else None,
        )
        arrays = part.to_arrays()
        arrays["timings"] = np.array([compile_s, train_s, eval_s])
        if coordinator:
            io.write_npz(out_dir / CHECKPOINT_DIR / f"batch-{b:04d}.npz", arrays)
            state_file.unlink(missing_ok=True)
        return part


def _load_batch(path: Path) -> tuple[AgentResults, np.ndarray]:
    arrays = io.read_npz(path)
    timings = arrays.pop("timings")
    return AgentResults(**arrays), timings


def _train_batches(
    worker: int,
    workers: int,
    plan: Plan,
    hparams: cq.HParams,
    keys: tuple[np.ndarray, np.ndarray],
    run: RunConfig,
    out_dir: Path,
    resume: bool,
    report: Callable[..., None],
) -> None:
    """Train this worker's share of the plan's batches (batch ``b`` goes to
    worker ``b % workers``), skipping batches already finished."""
    batch_trainer = _BatchTrainer(run, plan.shapes)
    for b, agents in enumerate(plan.batches):
        if b % workers != worker:
            continue
        done = out_dir / CHECKPOINT_DIR / f"batch-{b:04d}.npz"
        # Process 0 holds the results folder and decides for every process.
        if distributed.agree(resume and distributed.is_coordinator() and done.exists()):
            report(b, len(agents) * run.max_episodes, 0, 0, 0.0, 0.0)
            continue
        batch_trainer.train(b, agents, hparams, keys[0], keys[1], out_dir, resume, report)


def _worker_main(worker, workers, core, plan, hparams, keys, run, out_dir, resume, queue) -> None:
    """Entry point of a worker process: pinned to one core, one CPU device."""
    import ctypes
    import signal

    # Die with the parent (e.g. on kill -9), never train on as an orphan.
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    try:

        def report(*message):
            queue.put(("progress", *message))

        _train_batches(worker, workers, plan, hparams, keys, run, out_dir, resume, report)
        queue.put(("done", worker))
    except BaseException:
        queue.put(("error", worker, traceback.format_exc()))
        raise


def run_agents(
    hparams: Sequence[cq.HParams],
    run: RunConfig,
    out_dir: Path,
    *,
    num_configs: int,
    memory_budget_bytes: int,
    resume: bool,
    workers: int = 1,
    on_progress: Callable[[int, int, int, float], None] | None = None,
) -> tuple[AgentResults | None, Timings, cq.Shapes]:
    """Train, evaluate and collect every agent of a sweep.

    With ``workers == 1`` batches train in this process, sharded over all its
    JAX devices (over every process's devices in a ``jax.distributed`` run).
    With ``workers > 1`` each batch trains in one of ``workers`` child
    processes, each pinned to its own CPU core with one CPU device: on XLA:CPU
    this is about twice as fast per core as sharing one process (its runtime
    hands the hot loop's many small kernels between cores). Results are
    identical either way.

    Args:
        hparams: Per-agent hyperparameters, configuration-major, length
            ``num_configs * run.seeds``.
        run: The sweep's run settings (seeds, budgets, chunk size, ...).
        out_dir: Results folder; checkpoints go to ``out_dir / "checkpoint"``.
        num_configs: Configurations in the sweep.
        memory_budget_bytes: Memory allowed for one batch's training state.
        resume: Continue from the checkpoints in ``out_dir``.
        workers: Training processes (see above).
        on_progress: Called after every chunk with ``(episodes_done,
            episodes_total, active_agents, agent_steps_per_s)``.

    Returns:
        ``(results, timings, shapes)``; ``results`` is None on processes other
        than 0 of a multi-process run (:mod:`experiments.distributed`), which
        train their share of every batch but write and collect nothing.
    """
    num_agents = len(hparams)
    devices = 1 if workers > 1 else jax.device_count()
    cap = xla_cpu.MAX_BATCH_AGENTS if jax.default_backend() == "cpu" else None
    plan = _keep_plan(make_plan(hparams, run, memory_budget_bytes, devices, workers, cap), out_dir, resume)
    stacked = cq.stack(hparams)
    train_keys, eval_keys = agent_keys(run.seed, num_configs, run.seeds)
    keys = (np.asarray(jax.random.key_data(train_keys)), np.asarray(jax.random.key_data(eval_keys)))
    timings = Timings(batch_size=plan.batch_size, batches=len(plan.batches), resumed=resume)
    total = num_agents * run.max_episodes
    progress: dict[int, tuple[int, int, int, float]] = {}  # batch -> episodes, active, steps, train_s
    started = time.perf_counter()

    def report(b, episodes, active, steps, train_s, compile_s):
        progress[b] = (episodes, active, steps, train_s)
        timings.compile_s = max(timings.compile_s, compile_s)
        if on_progress is not None:
            done = sum(p[0] for p in progress.values())
            steps_total = sum(p[2] for p in progress.values())
            elapsed = time.perf_counter() - started - timings.compile_s
            rate = steps_total / elapsed if elapsed > 0 else float("nan")
            on_progress(done, total, sum(p[1] for p in progress.values()), rate)

    if workers <= 1:
        _train_batches(0, 1, plan, stacked, keys, run, out_dir, resume, report)
    else:
        _run_workers(workers, plan, stacked, keys, run, out_dir, resume, report)
    if not distributed.is_coordinator():
        return None, timings, plan.shapes

    parts, per_batch = [], []
    for b in range(len(plan.batches)):
        part, batch_timings = _load_batch(out_dir / CHECKPOINT_DIR / f"batch-{b:04d}.npz")
        parts.append(part)
        per_batch.append(batch_timings)
    results = AgentResults.concatenate(parts)
    order = np.argsort(np.concatenate(plan.batches), kind="stable")
    results = AgentResults(**{k: None if v is None else v[order] for k, v in dataclasses.asdict(results).items()})
    per_batch = np.asarray(per_batch)  # (batches, [compile, train, eval])
    worker_of = np.arange(len(plan.batches)) % max(workers, 1)
    per_worker = np.array([per_batch[worker_of == w].sum(axis=0) for w in range(max(workers, 1))])
    # Workers run concurrently: the sweep took as long as its slowest worker.
    timings.compile_s, timings.train_s, timings.eval_s = per_worker.max(axis=0)
    timings.agent_steps = int(results.steps.sum())
    return results, timings, plan.shapes


def _run_workers(workers, plan, hparams, keys, run, out_dir, resume, report) -> None:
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
            args = (w, workers, core, plan, hparams, keys, run, out_dir, resume, queue)
            procs.append(context.Process(target=_worker_main, args=args, daemon=True))
        for p in procs:
            p.start()
    finally:
        os.environ["XLA_FLAGS"] = env_flags
    finished = 0
    try:
        while finished < workers:
            try:
                message = queue.get(timeout=1.0)
            except Exception:
                dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"training worker exited with code {dead[0].exitcode}") from None
                continue
            if message[0] == "progress":
                report(*message[1:])
            elif message[0] == "done":
                finished += 1
            else:
                raise RuntimeError(f"training worker {message[1]} failed:\n{message[2]}")
    finally:
        for p in procs:
            if p.is_alive() and finished < workers:
                p.kill()
            p.join()


def remove_checkpoint(out_dir: Path) -> None:
    """Delete the checkpoint folder once the final results are written."""
    shutil.rmtree(out_dir / CHECKPOINT_DIR, ignore_errors=True)
