"""Train many agents: batches that fit a memory budget, each one compiled
``jit(vmap)`` program sharded over its process's devices, run in time chunks
with an atomic checkpoint at the end of the first chunk past every
``settings.checkpoint_seconds``, so a killed run resumes where it stopped.
Agents that finish are compacted out of the compiled batch.

An agent's results depend only on its key and its own hyperparameters, so
the batching, the device count, the worker processes and the chunk size never
change them (``tests/test_sweep.py``).

Files, all in one checkpoint folder: ``plan.json`` (the batches and the
layout of the training state), ``state-<b>.npz`` (batch ``b`` mid-training,
one array per state field, keyed by its path, e.g. ``env_state.x``) and
``batch-<b>.npz`` (batch ``b``'s results, :class:`AgentResults`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from cartq_jax import _files, trainer
from cartq_jax._errors import InputError
from cartq_jax.engine import distributed, step, xla_cpu
from cartq_jax.env import EnvParams
from cartq_jax.evaluation import evaluate_batch
from cartq_jax.hparams import HParams, Shapes, make_hparams, stack, take

CHECKPOINT_FORMAT = 3
"""Version of the checkpoint files; 2: arrays keyed by field path; 3: the
state holds tilings, double Q's table, SARSA's next action and the buffer."""


class BudgetError(InputError):
    """The memory budget cannot hold even one agent per device."""


class CheckpointError(InputError):
    """A resumed run's checkpoint does not belong to this run."""


@dataclasses.dataclass(frozen=True)
class Settings:
    """How batches are trained.

    Attributes:
        chunk_steps: Environment steps per compiled chunk, >= 1.
        checkpoint_seconds: Wall-clock seconds between checkpoints, >= 0 (0:
            after every chunk).
        eval_episodes: Greedy episodes per agent under the official
            CartPole-v1 rules after training, >= 0.
        keep_q_tables: Return every agent's final table.
    """

    chunk_steps: int
    checkpoint_seconds: float
    eval_episodes: int
    keep_q_tables: bool


@dataclasses.dataclass
class AgentResults:
    """Per-agent results as NumPy arrays, in the order the agents were given.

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
        q_tables: Final policy tables (:func:`cartq_jax.trainer.policy_table`),
            (agents, tilings * num_states, 2), or None if not kept.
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

    def take(self, rows: np.ndarray) -> AgentResults:
        """The results of agents ``rows``."""
        return AgentResults(**{k: None if v is None else v[rows] for k, v in dataclasses.asdict(self).items()})

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclasses.dataclass
class Timings:
    """Wall-clock seconds and work done."""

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


@dataclasses.dataclass(frozen=True)
class Progress:
    """One batch's progress, reported after every chunk.

    Attributes:
        batch: The batch's index in the plan.
        episodes: Episodes done, agents that have finished counted as complete.
        active: Agents still training.
        steps: Agent-steps trained in this session.
        train_s, compile_s: Seconds spent training and compiling so far.
    """

    batch: int
    episodes: int
    active: int
    steps: int
    train_s: float
    compile_s: float


Report = Callable[[Progress], None]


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


@dataclasses.dataclass(frozen=True)
class Plan:
    """How the agents are cut into batches.

    Attributes:
        batches: Agent indices of each batch; agents are dealt out in turn
            (agent ``i`` goes to batch ``i % len(batches)``), so every batch
            holds a mix of configurations and the batches take similar time.
        shapes: Static array sizes shared by every batch.
        batch_size: Upper bound on agents per batch (before device padding).
    """

    batches: tuple[np.ndarray, ...]
    shapes: Shapes
    batch_size: int


def make_plan(
    hparams: Sequence[HParams],
    window: int,
    memory_budget_bytes: int,
    devices: int,
    workers: int,
    max_per_device: int | None = None,
) -> Plan:
    """Batches that fit the memory budget, at least one per worker process,
    and at most ``max_per_device`` agents per device (no limit if None)."""
    num_agents = len(hparams)
    shapes = Shapes.for_batch(stack(hparams), window=window)
    fit = plan_batch_size(num_agents, shapes.bytes_per_agent(), memory_budget_bytes, devices)
    batch_size = min(fit, -(-num_agents // max(workers, 1)))
    if max_per_device is not None:
        batch_size = min(batch_size, max_per_device * devices)
    num_batches = -(-num_agents // batch_size)
    batches = tuple(np.arange(b, num_agents, num_batches) for b in range(num_batches))
    return Plan(batches=batches, shapes=shapes, batch_size=batch_size)


def default_max_per_device() -> int | None:
    """:data:`~cartq_jax.engine.xla_cpu.MAX_BATCH_AGENTS` on CPU, no cap elsewhere."""
    return xla_cpu.MAX_BATCH_AGENTS if jax.default_backend() == "cpu" else None


# ------------------------------------------------------------------ checkpoints

PLAN_FILE = "plan.json"


def _state_shapes(shapes: Shapes) -> trainer.TrainState:
    """One agent's training state as shapes and dtypes only (``jax.eval_shape``)."""
    return jax.eval_shape(lambda k, h: trainer.init(k, h, shapes), jax.random.key(0), make_hparams())


def _field_paths(like: trainer.TrainState) -> list[str]:
    """The dotted path of every leaf of a training state, e.g. ``env_state.x``."""
    return [jax.tree_util.keystr(p, simple=True, separator=".") for p, _ in jax.tree.leaves_with_path(like)]


def state_layout(shapes: Shapes) -> list[str]:
    """One agent's training state, a ``"path shape dtype"`` line per leaf.

    Saved with a run's plan: checkpoints written by code whose state differs
    (another version of cartq_jax) are refused on resume instead of misread.
    """
    like = _state_shapes(shapes)
    return [f"{p} {tuple(x.shape)} {x.dtype}" for p, x in zip(_field_paths(like), jax.tree.leaves(like), strict=True)]


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def state_to_arrays(state: trainer.TrainState) -> dict[str, np.ndarray]:
    """The state's fields (keys as their data) as whole host arrays keyed by
    field path, gathered from every process in a multi-process run."""
    leaves = [jax.random.key_data(x) if _is_key(x) else x for x in jax.tree.leaves(state)]
    return dict(zip(_field_paths(state), distributed.to_host(leaves), strict=True))


def state_from_arrays(arrays: dict[str, np.ndarray], like: trainer.TrainState) -> trainer.TrainState:
    """Inverse of :func:`state_to_arrays`; ``like`` gives the structure."""
    leaves, treedef = jax.tree.flatten(like)
    restored = [
        jax.random.wrap_key_data(arrays[path]) if _is_key(ref) else arrays[path]
        for path, ref in zip(_field_paths(like), leaves, strict=True)
    ]
    return jax.tree.unflatten(treedef, restored)


def keep_plan(plan: Plan, checkpoint_dir: Path, resume: bool) -> Plan:
    """The plan a resumed run started with (its checkpoints belong to those
    batches, whatever the workers or devices are now); a new run saves its
    plan beside its checkpoints."""
    path = checkpoint_dir / PLAN_FILE
    coordinator = distributed.is_coordinator()
    layout = state_layout(plan.shapes)
    if resume and distributed.agree(coordinator and path.exists()):
        text = distributed.broadcast_text(path.read_text(encoding="utf-8") if coordinator else None)
        saved = json.loads(text)
        if saved.get("state_layout") != layout or saved.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"{path}: these checkpoints hold a training state of another layout (written by another "
                "version of cartq_jax) and cannot be resumed; run again with --overwrite"
            )
        batches = tuple(np.asarray(b, dtype=np.int64) for b in saved["batches"])
        if sorted(np.concatenate(batches).tolist()) != list(range(sum(len(b) for b in plan.batches))):
            raise CheckpointError(f"{path}: the saved batches do not cover this run's agents")
        return dataclasses.replace(plan, batches=batches, batch_size=max(len(b) for b in batches))
    if coordinator:
        _files.write_json(
            path,
            {"batches": [b.tolist() for b in plan.batches], "state_layout": layout, "format": CHECKPOINT_FORMAT},
        )
    return plan


def batch_file(checkpoint_dir: Path, b: int) -> Path:
    """Where batch ``b``'s finished results are kept until the run completes."""
    return checkpoint_dir / f"batch-{b:04d}.npz"


def load_batch(path: Path) -> tuple[AgentResults, np.ndarray]:
    """A finished batch's results and its ``[compile, train, eval]`` seconds."""
    arrays = _files.read_npz(path)
    timings = arrays.pop("timings")
    return AgentResults(**arrays), timings


# --------------------------------------------------------------------- training


def bucket(active: int, batch: int, devices: int, minimum: int = step.MIN_AGENTS_PER_DEVICE) -> int:
    """Agents to compile for: ``batch`` (padded to the devices, and to
    ``minimum`` per device: :func:`cartq_jax.engine.step.min_agents_per_device`
    of the batch's shapes), divided by 4 until ``active`` would no longer
    fit, but not below that minimum, so a batch compiles at most a handful of
    programs (seconds each) as its agents finish."""
    smallest = minimum * devices
    size = max(-(-batch // devices) * devices, smallest)
    while size // 4 >= active and size // 4 >= smallest:
        size = -(-(size // 4) // devices) * devices
    return size


class BatchTrainer:
    """Trains batches on this process's devices: one compiled chunk program
    per padded batch size, every device running it on its own agents."""

    def __init__(self, settings: Settings, shapes: Shapes):
        self.settings, self.shapes = settings, shapes
        self.minimum = step.min_agents_per_device(shapes)
        self.devices = jax.devices()
        self.mesh = Mesh(np.asarray(self.devices), ("agents",))
        self.sharding = NamedSharding(self.mesh, PartitionSpec("agents"))
        spec = PartitionSpec("agents")
        # Every device runs the single-device program on its own agents (no
        # cross-device gathers), so results cannot depend on the device count.
        self.chunk = jax.jit(
            jax.shard_map(
                functools.partial(step.run_batch_fn, shapes=shapes, num_steps=settings.chunk_steps),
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
                    evaluate_batch,
                    shapes=shapes,
                    num_episodes=max(settings.eval_episodes, 1),
                    env_params=EnvParams(),
                ),
                mesh=self.mesh,
                in_specs=(spec, spec, spec),
                out_specs=(spec, spec),
                check_vma=False,
            )
        )
        self.compiled: dict[int, Any] = {}
        self.like = _state_shapes(shapes)

    def _like(self, host: dict[str, np.ndarray], rows: np.ndarray) -> trainer.TrainState:
        """The training state of agents ``rows`` from its host arrays."""
        return state_from_arrays({k: v[rows] for k, v in host.items()}, self.like)

    def _put(self, host: dict[str, np.ndarray], rows: np.ndarray) -> trainer.TrainState:
        """:meth:`_like`, sharded over the devices (of every process)."""
        return state_from_arrays(distributed.to_global({k: v[rows] for k, v in host.items()}, self.sharding), self.like)

    def _compiled(self, size: int, state: trainer.TrainState, hparams: HParams) -> tuple[Any, float]:
        """The chunk program for ``size`` agents, and the seconds spent compiling it."""
        if size in self.compiled:
            return self.compiled[size], 0.0
        t0 = time.perf_counter()
        self.compiled[size] = step.compile_chunk(self.chunk, state, hparams, size // len(self.devices))
        return self.compiled[size], time.perf_counter() - t0

    def train(
        self,
        b: int,
        agents: np.ndarray,
        hparams: HParams,
        train_keys: np.ndarray,
        eval_keys: np.ndarray,
        checkpoint_dir: Path,
        resume: bool,
        report: Report,
    ) -> AgentResults:
        """Train batch ``b`` (agents ``agents`` of the stacked ``hparams``),
        evaluate it and write its results to :func:`batch_file`."""
        hp = take(hparams, agents)
        state_file = checkpoint_dir / f"state-{b:04d}.npz"
        host = self._initial_state(state_file, hp, train_keys[agents], resume)
        train_s, compile_s = self._train(b, host, hp, state_file, report)
        t0 = time.perf_counter()
        eval_mean, eval_std = self._evaluate(host, hp, eval_keys[agents])
        eval_s = time.perf_counter() - t0
        part = self._results(host, hp, eval_mean, eval_std)
        if distributed.is_coordinator():
            arrays = {**part.to_arrays(), "timings": np.array([compile_s, train_s, eval_s])}
            _files.write_npz(batch_file(checkpoint_dir, b), arrays)
            state_file.unlink(missing_ok=True)
        return part

    def _initial_state(
        self, state_file: Path, hp: HParams, key_data: np.ndarray, resume: bool
    ) -> dict[str, np.ndarray]:
        """Process 0's state of the batch (its checkpoint, when resuming) on
        every process, as writable host arrays keyed by field path."""
        if resume and distributed.is_coordinator() and state_file.exists():
            host = _files.read_npz(state_file)
        else:
            host = state_to_arrays(step.init_batch(jax.random.wrap_key_data(key_data), hp, self.shapes))
        return {name: np.array(leaf) for name, leaf in distributed.broadcast(host).items()}

    def _episodes(self, host: dict[str, np.ndarray], active: np.ndarray, hp: HParams) -> int:
        """Episodes done in the batch, finished agents counted as complete."""
        episodes = np.asarray(hp.max_episodes).copy()
        episodes[active] = host["episode"][active]
        return int(episodes.sum())

    def _train(
        self, b: int, host: dict[str, np.ndarray], hp: HParams, state_file: Path, report: Report
    ) -> tuple[float, float]:
        """Train the batch in ``host`` to its end, in place; returns the
        seconds spent training and compiling."""
        n = len(host["step"])
        compile_s = train_s = 0.0
        saved_at = time.monotonic()
        steps_start = int(host["step"].sum())

        def progress(active: np.ndarray, still: int) -> None:
            steps = int(host["step"].sum()) - steps_start
            report(Progress(b, self._episodes(host, active, hp), still, steps, train_s, compile_s))

        while True:
            active = np.flatnonzero(np.asarray(step.active_batch(self._like(host, np.arange(n)), hp)))
            progress(active, len(active))
            if not len(active):
                return train_s, compile_s
            # Train only the agents still active, in the smallest bucket that
            # holds them (duplicates of the last one pad it; they compute the
            # same values, written back twice). Frozen agents cost nothing.
            size = bucket(len(active), n, len(self.devices), self.minimum)
            chosen = np.concatenate([active, np.full(size - len(active), active[-1])])
            state = self._put(host, chosen)
            hp_dev = distributed.to_global(take(hp, chosen), self.sharding)
            run_chunk, seconds = self._compiled(size, state, hp_dev)
            compile_s += seconds
            while True:
                t0 = time.perf_counter()
                state = run_chunk(state, hp_dev)
                still = int(distributed.to_host(step.active_batch(state, hp_dev)).sum())
                train_s += time.perf_counter() - t0
                leaving = still == 0 or bucket(still, n, len(self.devices), self.minimum) < size
                # Process 0's clock decides for every process (the copy below is a collective).
                due = distributed.agree(time.monotonic() - saved_at >= self.settings.checkpoint_seconds)
                if leaving or due:
                    for name, leaf in state_to_arrays(state).items():
                        host[name][chosen] = leaf
                if due:
                    if distributed.is_coordinator():
                        _files.write_npz(state_file, host)
                    saved_at = time.monotonic()
                if leaving:
                    break
                # Progress from the two small leaves, without copying the tables and records.
                host["step"][chosen], host["episode"][chosen] = distributed.to_host([state.step, state.episode])
                progress(active, still)

    def _evaluate(self, host: dict[str, np.ndarray], hp: HParams, key_data: np.ndarray) -> tuple[np.ndarray, ...]:
        """Greedy evaluation of every agent under the official rules: mean and
        std of the returns (NaN without evaluation episodes)."""
        n = len(host["step"])
        if self.settings.eval_episodes <= 0:
            return np.full(n, np.nan), np.full(n, np.nan)
        # Padded to the devices by repeating the last agent.
        size = -(-n // len(self.devices)) * len(self.devices)
        rows = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
        q_tables = distributed.to_global(self._policy_tables(host, hp)[rows], self.sharding)
        keys = jax.random.wrap_key_data(distributed.to_global(key_data[rows], self.sharding))
        hp_dev = distributed.to_global(take(hp, rows), self.sharding)
        returns = distributed.to_host(self.evaluate(keys, q_tables, hp_dev)[0])[:n]
        return returns.mean(axis=1), returns.std(axis=1)

    def _policy_tables(self, host: dict[str, np.ndarray], hp: HParams) -> np.ndarray:
        """The tables the greedy policies read (:func:`cartq_jax.trainer.policy_table`)."""
        state = self._like(host, np.arange(len(host["step"])))
        return np.asarray(trainer.policy_table(state, hp, self.shapes))

    def _results(
        self, host: dict[str, np.ndarray], hp: HParams, eval_mean: np.ndarray, eval_std: np.ndarray
    ) -> AgentResults:
        n = len(host["step"])
        state = self._like(host, np.arange(n))
        return AgentResults(
            returns=np.asarray(state.returns),
            lengths=np.asarray(state.lengths),
            episodes=np.asarray(state.episode),
            steps=np.asarray(state.step),
            episodes_to_threshold=np.asarray(state.episodes_to_threshold),
            steps_to_threshold=np.asarray(state.steps_to_threshold),
            final_mean=np.asarray(trainer.rolling_mean(state, self.shapes)),
            eval_mean=eval_mean,
            eval_std=eval_std,
            q_tables=self._policy_tables(host, hp) if self.settings.keep_q_tables else None,
        )


def train_batches(
    worker: int,
    workers: int,
    plan: Plan,
    hparams: HParams,
    keys: tuple[np.ndarray, np.ndarray],
    settings: Settings,
    checkpoint_dir: Path,
    resume: bool,
    report: Report,
) -> None:
    """Train this worker's share of the plan's batches (batch ``b`` goes to
    worker ``b % workers``), skipping batches already finished."""
    batch_trainer = BatchTrainer(settings, plan.shapes)
    for b, agents in enumerate(plan.batches):
        if b % workers != worker:
            continue
        done = batch_file(checkpoint_dir, b)
        # Process 0 holds the results folder and decides for every process.
        if distributed.agree(resume and distributed.is_coordinator() and done.exists()):
            episodes = int(np.asarray(take(hparams, agents).max_episodes).sum())
            report(Progress(b, episodes, 0, 0, 0.0, 0.0))
            continue
        batch_trainer.train(b, agents, hparams, keys[0], keys[1], checkpoint_dir, resume, report)
