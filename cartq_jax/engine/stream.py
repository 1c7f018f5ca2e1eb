"""Streaming training: a fixed number of slots per device, refilled as agents stop.

A run is a loop of *rounds*. In each round the driver (:func:`drive`) asks
its :class:`~cartq_jax.engine.scheduler.Scheduler` (the grid, or a search) for work to fill the
free slots of every executor (each agent in a slot of its shape class,
:mod:`cartq_jax.engine.classes`), each executor trains one compiled chunk of
``chunk_steps`` steps per class, and the driver hands every agent that stopped back to
the scheduler: an agent stops when its budget is spent, when it reached the
threshold under ``stop_on_threshold``, or at the episode ``limit`` its work
item gave it (a rung of a search). A stopped agent's slot is refilled in the
next round, so slots never wait on a batch's slowest agent, and each
class's chunk program is compiled once per process (:func:`~cartq_jax.engine.step.compiled`), for
every executor and every later run of the same shapes (:class:`Programs`).

An agent stopped at a rung is *paused*: its whole state is kept and, if the
scheduler resumes it, it continues exactly where it stopped. An agent's results
depend only on its key and hyperparameters, so the slot it trains in, the
slot count, the executors and the chunk size never change them
(``tests/test_stream.py``); a frozen slot computes nothing that is kept.

Executors are a :class:`SlotTrainer` in this process (sharded over its JAX
devices, or over every process's in a ``jax.distributed`` run) or one per
pinned worker process (:mod:`cartq_jax.engine.workers`); the rounds run in
lockstep, so the order in which agents stop, and every decision a scheduler
makes on it, is the same on every run of the same layout.

The driver checkpoints the whole run (the scheduler's state, paused agents, the
slots' contents, finished agents' results) in one atomic file at the end of
the first round past every ``checkpoint_seconds``, written by a background
thread while the next round trains; :func:`drive` with
``resume`` continues from it, slot for slot. A SIGINT or SIGTERM while it
trains ends the run after one more round that is checkpointed
(:class:`~cartq_jax._errors.Interrupted`), so a preempted job loses no work.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import dataclasses
import functools
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding

from cartq_jax import _files, trainer
from cartq_jax._errors import Interrupted
from cartq_jax.engine import classes as classes_lib
from cartq_jax.engine import distributed, greedy, step, xla_cpu
from cartq_jax.engine.batches import (
    CheckpointError,
    field_paths,
    is_key,
    state_from_arrays,
    state_layout,
    state_shapes,
    state_to_arrays,
)
from cartq_jax.engine.scheduler import Scheduler, Stop, Work
from cartq_jax.env import EnvParams
from cartq_jax.hparams import HParams, Shapes, take

State = dict[str, np.ndarray]
"""One agent's training state as host arrays keyed by field path (no agent axis)."""


@dataclasses.dataclass
class Finished:
    """What is kept of a complete agent: its records, counters and policy table."""

    records: np.ndarray  # (max_episodes, 2)
    episode: int
    step: int
    episodes_to_threshold: int
    steps_to_threshold: int
    final_mean: float
    policy: np.ndarray  # (tilings * num_states, 2) of its class (Outcome.policies: the union's)


@dataclasses.dataclass
class Stopped:
    """An agent that stopped in a slot, as the executor reports it.

    Attributes:
        slot: Its slot.
        state: Its whole state.
        final_mean: Its rolling mean return.
        policy: Its policy table (:func:`cartq_jax.trainer.policy_table`).
        complete: It would not train on even with its full budget
            (:func:`cartq_jax.trainer.is_active`); else it is paused at its
            work's limit.
    """

    slot: int
    state: State
    final_mean: float
    policy: np.ndarray
    complete: bool


@dataclasses.dataclass
class Round:
    """One executor's report of a round.

    Attributes:
        stopped: Each agent that stopped, slot order.
        progress: ``(agent, episode, step)`` of every busy slot after the round.
        snapshot: ``(slot, agent, limit, state)`` of every busy slot, when asked.
        train_s, compile_s: Seconds spent training and compiling so far.
    """

    stopped: list[Stopped]
    progress: np.ndarray  # (busy, 3)
    snapshot: list[tuple[int, int, int, State]] | None
    train_s: float
    compile_s: float


def _select(mask: jax.Array, new: Any, old: Any) -> Any:
    """``where(mask, new, old)`` per agent over a state, typed keys included."""

    def pick(a, b):
        if is_key(a):
            return jax.random.wrap_key_data(pick(jax.random.key_data(a), jax.random.key_data(b)))
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, new, old)


def _set_row(table: HParams, agent: int, row: HParams) -> None:
    """Write one agent's hyperparameters into row ``agent`` of a stacked table."""
    for dst, src in zip(jax.tree.leaves(table), jax.tree.leaves(row), strict=True):
        dst[agent] = src


def _init(key_data: jax.Array, hparams: HParams, shapes: Shapes) -> trainer.TrainState:
    """Fresh agents from their key data."""
    return jax.vmap(functools.partial(trainer.init, shapes=shapes))(jax.random.wrap_key_data(key_data), hparams)


def _refill(state: trainer.TrainState, key_data: jax.Array, hparams: HParams, mask: jax.Array, shapes: Shapes):
    """``state`` with the agents where ``mask`` holds started afresh from their keys."""
    return _select(mask, _init(key_data, hparams, shapes), state)


@jax.jit
def _status(state: trainer.TrainState, hparams: HParams) -> jax.Array:
    """Whether each agent is active, its steps and its episodes: (3, agents) int32."""
    active = step.active_batch(state, hparams).astype(jnp.int32)
    return jnp.stack([active, state.step, state.episode])


def _summaries(state: trainer.TrainState, hparams: HParams, budget: jax.Array, shapes: Shapes):
    """Rolling mean, policy table and whether each agent is done even with
    its full episode ``budget`` (not merely at its work's limit)."""
    full = dataclasses.replace(hparams, max_episodes=budget)
    done = jnp.logical_not(jax.vmap(trainer.is_active)(state, full))
    return trainer.rolling_mean(state, shapes), trainer.policy_table(state, hparams, shapes), done


@functools.cache
def _compiler() -> concurrent.futures.ThreadPoolExecutor:
    """Compiles chunk programs in the background, one at a time (:meth:`SlotTrainer.compile_in_background`)."""
    return concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="cartq-compile")


def stop_compiling() -> None:
    """Drop the background compiles not started yet and wait for the running one, before a
    process ends: a compile cut short may leave a partial entry in the compilation cache."""
    _compiler().shutdown(wait=True, cancel_futures=True)


def _fulfil(promise: concurrent.futures.Future, fn: Callable[[], Any]) -> None:
    """``fn()``'s result (or its exception) into ``promise``, a future handed out before the work was queued."""
    if promise.set_running_or_notify_cancel():
        try:
            promise.set_result(fn())
        except BaseException as exc:  # raised where the result is awaited
            promise.set_exception(exc)


_CACHE_MISS = "/jax/compilation_cache/cache_misses"  # a program compiled and written to the cache


@functools.cache
def _cache_events() -> collections.Counter:
    """How often each of JAX's monitoring events has happened in this process since the first call."""
    counts: collections.Counter = collections.Counter()
    jax.monitoring.register_event_listener(lambda event, **_: counts.update((event,)))
    return counts


def compile_order(classes: Sequence[int], worker: int, workers: int) -> list[int]:
    """``classes`` in the order worker ``worker`` of ``workers`` compiles them:
    each block of ``workers`` consecutive classes rotated by ``worker``, so that
    on a cold compilation cache the workers compile different programs at once
    (``workers`` 1: as given)."""
    order: list[int] = []
    for start in range(0, len(classes), workers):
        block = list(classes[start : start + workers])
        order += block[worker % len(block) :] + block[: worker % len(block)]
    return order


class _Programs(NamedTuple):
    """One shape class's jitted programs, each running the single-device
    program on every device's own agents (``shard_map``)."""

    chunk: Any  # (state, hparams) -> state: chunk_steps steps (state donated)
    init: Any  # (key_data, hparams) -> state
    refill: Any  # (state, key_data, hparams, mask) -> state (state donated)
    summaries: Any  # (state, hparams, budget) -> (rolling means, policy tables, done)


def _sharded(fn, devices: tuple, n_in: int, n_out: int = 1):
    """``fn`` run by every device of ``devices`` on its own agents (``shard_map`` over their leading axis)."""
    spec = PartitionSpec("agents")
    outs = spec if n_out == 1 else (spec,) * n_out
    mesh = Mesh(np.asarray(devices), ("agents",))
    return jax.shard_map(fn, mesh=mesh, in_specs=(spec,) * n_in, out_specs=outs, check_vma=False)


@functools.lru_cache(maxsize=32)
def _programs(shapes: Shapes, chunk_steps: int, devices: tuple) -> _Programs:
    """The jitted programs of one class on ``devices``, built once per process:
    a later run (a second sweep in a notebook, a search's held-out retraining)
    reuses their traces and, through :func:`~cartq_jax.engine.step.compiled`, their executables."""

    def sharded(fn, n_in, n_out=1):
        return _sharded(fn, devices, n_in, n_out)

    return _Programs(
        chunk=jax.jit(
            sharded(functools.partial(step.run_batch_fn, shapes=shapes, num_steps=chunk_steps), 2), donate_argnums=0
        ),
        init=jax.jit(sharded(functools.partial(_init, shapes=shapes), 2)),
        refill=jax.jit(sharded(functools.partial(_refill, shapes=shapes), 4), donate_argnums=0),
        summaries=jax.jit(sharded(functools.partial(_summaries, shapes=shapes), 3, 3)),
    )


@functools.lru_cache(maxsize=32)
def _evaluation_program(shapes: Shapes, num_episodes: int, lanes: int):
    """The jitted one-device evaluation program ``(keys, q_tables, hparams,
    count) -> (returns, lengths)`` of :data:`~cartq_jax.engine.greedy.GROUP`
    tables of ``shapes``, one per :func:`~cartq_jax.engine.greedy.evaluation_shapes`
    (``shapes`` is one): every class and run whose tables are laid out alike shares it.

    It is never partitioned over devices: every device runs this same
    one-device program on a group of its own. The rules are constants here
    (the official CartPole-v1's), and XLA folds constants into the physics
    differently inside a ``shard_map`` over several devices than in a
    one-device program, which changed some episodes by a step."""
    evaluate = functools.partial(_evaluate_device, shapes=shapes, num_episodes=num_episodes, lanes=lanes)
    return jax.jit(evaluate)


class SlotTrainer:
    """An executor: ``slots_per_device`` slots on each of this process's
    devices, one compiled chunk program for all of them.

    Args:
        shapes: Static sizes shared by every agent of the run.
        chunk_steps: Environment steps per round.
        hparams: Every agent's hyperparameters, stacked, NumPy leaves.
        train_keys, eval_keys: Every agent's key data, each (agents, 2) uint32.
        slots_per_device: Slots per device, at least
            :func:`cartq_jax.engine.step.min_agents_per_device` of ``shapes``.
        eval_episodes: Greedy episodes per agent in :meth:`evaluate`, >= 1.
    """

    def __init__(
        self,
        shapes: Shapes,
        chunk_steps: int,
        hparams: HParams,
        train_keys: np.ndarray,
        eval_keys: np.ndarray,
        slots_per_device: int,
        eval_episodes: int,
    ):
        self.shapes, self.hparams, self.train_keys, self.eval_keys = shapes, hparams, train_keys, eval_keys
        self.devices = jax.devices()
        self.size = slots_per_device * len(self.devices)
        self.sharding = NamedSharding(Mesh(np.asarray(self.devices), ("agents",)), PartitionSpec("agents"))
        devices = tuple(self.devices)
        self._chunk, self._init, self._refill, self._summaries = _programs(shapes, chunk_steps, devices)
        evaluation = greedy.evaluation_shapes(shapes)
        self._evaluate = _evaluation_program(evaluation, max(eval_episodes, 1), greedy.lanes())
        self._compiled = None
        self._compiling: concurrent.futures.Future | None = None
        self._evaluation: concurrent.futures.Future | None = None  # the evaluation executables
        self.like = state_shapes(shapes)
        self.paths = field_paths(self.like)
        # Empty slots hold agent 0 with no budget: frozen, never reported.
        self.hp_host = jax.tree.map(np.copy, take(hparams, np.zeros(self.size, np.int64)))
        self.hp_host.max_episodes[:] = 0
        self.key_host = train_keys[np.zeros(self.size, np.int64)].copy()
        self.agent = np.full(self.size, -1, np.int64)
        self.state = None
        self.train_s = self.compile_s = 0.0

    def compile_in_background(self) -> None:
        """Compile the chunk program in a background thread (one at a time,
        in call order); :meth:`run` waits for it. Not in a multi-process
        run, whose processes must launch the same programs in the same order."""
        if self.promise_compile():
            self.queue_compile()

    def promise_compile(self) -> bool:
        """From now on :meth:`run` waits for a background compile of the chunk
        program, which :meth:`queue_compile` queues (later, once the order of
        the queue is chosen). False if there is none to wait for: compiled or
        promised already, or a multi-process run (see :meth:`compile_in_background`)."""
        if self._compiled is not None or self._compiling is not None or distributed.multi_process():
            return False
        self._compiling = concurrent.futures.Future()
        return True

    def queue_compile(self) -> None:
        """Queue the promised compile (:meth:`promise_compile`) in the background thread."""
        _compiler().submit(_fulfil, self._compiling, self._build)

    def _build(self):
        hp = self._put(self.hp_host)
        state = self._init(self._put(self.key_host), hp)
        return self._compile_chunk(state, hp)

    def _compile_chunk(self, state: trainer.TrainState, hp: HParams):
        """The chunk's executable, with the status read that follows every
        chunk compiled too, so that neither is counted as training time."""
        per_device = self.size // len(self.devices)
        _status(state, hp).block_until_ready()
        return step.compiled(self._chunk, (state, hp), lambda: step.compile_chunk(self._chunk, state, hp, per_device))

    # ------------------------------------------------------------ host <-> device

    def _to_host(self) -> State:
        """Every slot's state as writable host arrays keyed by field path."""
        return {k: np.array(v) for k, v in state_to_arrays(self.state).items()}

    def _from_host(self, host: State) -> trainer.TrainState:
        return state_from_arrays(self._put(host), self.like)

    def _put(self, tree: Any) -> Any:
        return distributed.to_global(tree, self.sharding)

    # ------------------------------------------------------------------ rounds

    def busy(self) -> np.ndarray:
        return np.flatnonzero(self.agent >= 0)

    def load(self, placed: Sequence[tuple[int, Work, State | None]]) -> None:
        """Start ``work`` in free slot ``slot``: from ``state`` (a paused or
        checkpointed agent) or, if None, afresh from the agent's key."""
        if not placed:
            return
        fresh = np.zeros(self.size, bool)
        resumed = []
        for slot, work, state in placed:
            assert self.agent[slot] < 0, f"slot {slot} is busy"
            self.agent[slot] = work.agent
            if work.hparams is not None:
                _set_row(self.hparams, work.agent, work.hparams)
            for dst, src in zip(jax.tree.leaves(self.hp_host), jax.tree.leaves(self.hparams), strict=True):
                dst[slot] = src[work.agent]
            self.hp_host.max_episodes[slot] = work.limit
            self.key_host[slot] = self.train_keys[work.agent]
            if state is None:
                fresh[slot] = True
            else:
                resumed.append((slot, state))
        self.hp_dev = self._put(self.hp_host)
        if self.state is None:  # the first load starts every slot (empty ones too)
            self.state = self._init(self._put(self.key_host), self.hp_dev)
        elif fresh.any():
            self.state = self._refill(self.state, self._put(self.key_host), self.hp_dev, self._put(fresh))
        if resumed:
            host = self._to_host()
            for slot, state in resumed:
                for p in self.paths:
                    host[p][slot] = state[p]
            self.state = self._from_host(host)

    def run(self, snapshot: bool, seconds: float = 0.0) -> Round:
        """Train one chunk if any slot is busy (more, for about ``seconds``,
        while some slot is active), then report (and free) the agents that
        stopped; ``snapshot``: also return every busy slot's state."""
        if self.state is None:  # never loaded: nothing to train or report
            return Round([], np.zeros((0, 3), np.int64), [] if snapshot else None, 0.0, 0.0)
        busy = self.busy()
        if len(busy):
            t0 = time.perf_counter()
            if self._compiled is None:  # waiting on a background compile counts as compiling
                if self._compiling is not None:
                    self._compiled = self._compiling.result()
                else:
                    self._compiled = self._compile_chunk(self.state, self.hp_dev)
                self.compile_s += time.perf_counter() - t0
                t0 = time.perf_counter()
            deadline = t0 + seconds
            while True:
                self.state = self._compiled(self.state, self.hp_dev)
                active, steps, episodes = distributed.to_host(_status(self.state, self.hp_dev))
                active = active.astype(bool)
                # Process 0's clock decides for every process (the status read is a collective).
                if seconds <= 0 or not active[busy].any() or not distributed.agree(time.perf_counter() < deadline):
                    break
            self.train_s += time.perf_counter() - t0
        else:
            active = np.zeros(self.size, bool)
            steps = episodes = np.zeros(self.size, np.int32)
        stopping = busy[~active[busy]]
        stopped, host = [], None
        if len(stopping) or snapshot:
            host = self._to_host()
        if len(stopping):
            budget = self._put(np.asarray(self.hparams.max_episodes)[np.maximum(self.agent, 0)])
            means, policies, done = distributed.to_host(self._summaries(self.state, self.hp_dev, budget))
            for slot in stopping:
                state = {p: host[p][slot].copy() for p in self.paths}
                policy = np.array(policies[slot])
                stopped.append(Stopped(int(slot), state, float(means[slot]), policy, bool(done[slot])))
        shots = None
        if snapshot:
            still = np.setdiff1d(busy, stopping)
            shots = [
                (
                    int(s),
                    int(self.agent[s]),
                    int(self.hp_host.max_episodes[s]),
                    {p: host[p][s].copy() for p in self.paths},
                )
                for s in still
            ]
        for slot in stopping:
            self.agent[slot] = -1
            self.hp_host.max_episodes[slot] = 0
        if len(stopping):
            self.hp_dev = self._put(self.hp_host)
        still = self.busy()
        progress = np.stack([self.agent[still], episodes[still], steps[still]], axis=1)
        return Round(stopped, progress, shots, self.train_s, self.compile_s)

    def evaluate(self, agents: np.ndarray, policies: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """Greedy returns of ``agents`` (at most :data:`~cartq_jax.engine.greedy.GROUP`)
        with tables ``policies`` under the official CartPole-v1 rules, with
        their evaluation keys: mean and std per agent, and the seconds spent,
        ``{"compile": ..., "eval": ...}`` (the program compiles, or loads from
        the compilation cache, on the first call; the rest is evaluating).

        The agents are split over the devices, and each device plays its
        share with the one-device program of ``GROUP`` rows (the rows past its
        share are not played), so an agent's returns are the same on any
        number of devices and processes."""
        started = time.perf_counter()
        n, devices = len(agents), len(self.devices)
        if not 0 < n <= greedy.GROUP:
            raise ValueError(f"evaluate: 1 to {greedy.GROUP} agents at a time, got {n}")
        share = -(-n // devices)
        # (devices * GROUP,): device d plays agents[d * share:][:share], then repeats its last.
        count = np.clip(n - np.arange(devices) * share, 0, share).astype(np.int32)  # (devices,)
        within = np.minimum(np.arange(greedy.GROUP), np.maximum(count, 1)[:, None] - 1)  # (devices, GROUP)
        rows = np.minimum(np.arange(devices)[:, None] * share + within, n - 1).reshape(-1)
        args = (
            self._put(self.eval_keys[agents[rows]]),
            self._put(policies[rows]),
            self._put(take(self.hparams, agents[rows])),
            self._put(count),
        )
        returns, compile_s = self._evaluate_shards(args)
        returns = distributed.to_host(returns).reshape(devices, greedy.GROUP, -1)
        returns = np.concatenate([returns[d, : count[d]] for d in range(devices)])
        seconds = {"compile": compile_s, "eval": time.perf_counter() - started - compile_s}
        return returns.mean(axis=1), returns.std(axis=1), seconds

    def promise_evaluation(self) -> bool:
        """From now on :meth:`evaluate` waits for the evaluation program (compiled, or loaded
        from the compilation cache) from the background thread of :meth:`compile_in_background`,
        which :meth:`queue_evaluation` queues after the chunk programs, so that evaluation starts
        as soon as training ends. False if promised already, or in a multi-process run (see there)."""
        if self._evaluation is not None or distributed.multi_process():
            return False
        self._evaluation = concurrent.futures.Future()
        return True

    def queue_evaluation(self) -> None:
        """Queue the promised evaluation program (:meth:`promise_evaluation`)."""
        _compiler().submit(_fulfil, self._evaluation, self._evaluation_executables)

    def _evaluation_executables(self) -> dict[Any, Any]:
        """Each of this process's devices' executable of the one-device evaluation program, for
        :data:`~cartq_jax.engine.greedy.GROUP` tables of this trainer's layout (compiled once per
        process, :func:`~cartq_jax.engine.step.compiled`). Each device needs its own; they compile
        side by side."""
        options = xla_cpu.chunk_compiler_options(greedy.lanes(), jax.default_backend())
        group = greedy.GROUP
        keys = jax.eval_shape(jax.random.wrap_key_data, jax.ShapeDtypeStruct((group, 2), np.uint32))
        tables = jax.ShapeDtypeStruct((group, self.shapes.tilings * self.shapes.num_states, 2), self.like.q_table.dtype)
        hp = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((group, *np.shape(x)[1:]), jax.dtypes.canonicalize_dtype(x.dtype)),
            self.hparams,
        )
        share = (keys, tables, hp, jax.ShapeDtypeStruct((1,), np.int32))

        def executable(device):
            on = SingleDeviceSharding(device)
            like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=on), share)
            return step.compiled(self._evaluate, like, lambda: self._evaluate.lower(*like).compile(options))

        devices = sorted(self.sharding.addressable_devices, key=lambda d: d.id)
        if len(devices) == 1:
            return {devices[0]: executable(devices[0])}
        with concurrent.futures.ThreadPoolExecutor(len(devices)) as pool:
            return dict(zip(devices, pool.map(executable, devices), strict=True))

    def _evaluate_shards(self, args: tuple) -> tuple[jax.Array, float]:
        """The one-device program run by each of this process's devices on its own rows of
        ``args`` (global arrays over the run's devices); returns (devices * GROUP, episodes) as
        one global array, and the seconds spent getting the executables (waiting for
        :meth:`promise_evaluation`'s, or building them)."""
        started = time.perf_counter()
        executables = self._evaluation.result() if self._evaluation is not None else self._evaluation_executables()
        compile_s = time.perf_counter() - started
        leaves, tree = jax.tree.flatten(args)
        outs = []
        for index, shard in enumerate(leaves[0].addressable_shards):
            keys, tables, hp, count = jax.tree.unflatten(tree, [x.addressable_shards[index].data for x in leaves])
            outs.append(executables[shard.device](jax.random.wrap_key_data(keys), tables, hp, count)[0])
        shape = (leaves[0].shape[0], outs[0].shape[1])
        return jax.make_array_from_single_device_arrays(shape, self.sharding, outs), compile_s


def _evaluate_device(keys, q_tables, hparams, count, *, shapes: Shapes, num_episodes: int, lanes: int):
    """One device's share of :meth:`SlotTrainer.evaluate`: ``count`` (shape (1,))
    of its agents played by :func:`~cartq_jax.engine.greedy.evaluate_lanes`."""
    return greedy.evaluate_lanes(keys, q_tables, hparams, shapes, num_episodes, EnvParams(), lanes, count)


class Programs:
    """An executor's programs: one :class:`SlotTrainer` per shape class behind
    one row of slots (class ``c`` holds slots ``offsets[c]`` to
    ``offsets[c + 1] - 1``), and an evaluator of the union layout.

    A round trains one round of every class with a busy slot, in class
    order, each for an equal share of the round's seconds; a class whose
    slots are empty costs nothing, so its time goes to the others. After
    :meth:`start_compiling`, each class's chunk program compiles in a
    background thread, so later classes compile while the first ones train,
    and then the evaluation program.

    Args:
        layout: The run's classes.
        chunk_steps, hparams, train_keys, eval_keys, eval_episodes: As for
            :class:`SlotTrainer`.
        slots_per_device: Each class's slots per device.
    """

    def __init__(
        self,
        layout: classes_lib.Layout,
        chunk_steps: int,
        hparams: HParams,
        train_keys: np.ndarray,
        eval_keys: np.ndarray,
        slots_per_device: Sequence[int],
        eval_episodes: int,
    ):
        self.layout, self.hparams, self.eval_episodes = layout, hparams, eval_episodes
        args = (chunk_steps, hparams, train_keys, eval_keys)
        self.trainers = [
            SlotTrainer(s, *args, n, eval_episodes) for s, n in zip(layout.classes, slots_per_device, strict=True)
        ]
        sizes = [t.size for t in self.trainers]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.size = int(self.offsets[-1])
        self.slot_class = np.repeat(np.arange(len(sizes)), sizes)
        self.evaluator = self.trainers[0]
        if self.evaluator.shapes != layout.union:
            minimum = step.min_agents_per_device(layout.union)
            self.evaluator = SlotTrainer(layout.union, *args, minimum, eval_episodes)

    def start_compiling(self, worker: int = 0, workers: int = 1) -> None:
        """With more than one class, compile every class's program in the
        background, then the evaluation program (if the run evaluates).

        Class 0's program, which every round trains first, comes first. The
        order of the others is chosen on the compile thread once it is loaded
        (:func:`compile_order`): if it came from the compilation cache (or no
        cache is in use), in class order, the order in which a round needs
        them, since each worker loads every program itself; if it had to be
        compiled (a cold cache), worker ``w`` of ``workers`` takes each block
        of ``workers`` classes rotated by ``w``, so that the workers compile
        different programs at once and each then finds the others' in the cache."""
        if len(self.trainers) == 1 or distributed.multi_process():  # see SlotTrainer.compile_in_background
            return
        later = [c for c in range(1, len(self.trainers)) if self.trainers[c].promise_compile()]
        evaluates = self.eval_episodes > 0 and self.evaluator.promise_evaluation()
        misses = _cache_events()[_CACHE_MISS]
        self.trainers[0].compile_in_background()

        def queue_later() -> None:
            cold = _cache_events()[_CACHE_MISS] > misses
            for c in compile_order(later, worker, workers if cold else 1):
                self.trainers[c].queue_compile()
            if evaluates:
                self.evaluator.queue_evaluation()

        _compiler().submit(queue_later)

    def load(self, placed: Sequence[tuple[int, Work, State | None]]) -> None:
        mine: list[list] = [[] for _ in self.trainers]
        for slot, work, state in placed:
            c = int(self.slot_class[slot])
            mine[c].append((slot - int(self.offsets[c]), work, state))
        for t, loads in zip(self.trainers, mine, strict=True):
            t.load(loads)

    def run(self, snapshot: bool, seconds: float = 0.0) -> Round:
        busy = [t for t in self.trainers if len(t.busy())]
        share = seconds / max(len(busy), 1)
        stopped, progress, shots = [], [], [] if snapshot else None
        for t, offset in zip(self.trainers, self.offsets, strict=False):
            if not len(t.busy()):
                continue
            r = t.run(snapshot, share)
            stopped += [dataclasses.replace(s, slot=s.slot + int(offset)) for s in r.stopped]
            progress.append(r.progress)
            if snapshot:
                shots += [(slot + int(offset), *rest) for slot, *rest in r.snapshot]
        train_s = sum(t.train_s for t in self.trainers)
        compile_s = sum(t.compile_s for t in self.trainers)
        progress = np.concatenate(progress) if progress else np.zeros((0, 3), np.int64)
        return Round(stopped, progress, shots, train_s, compile_s)

    def evaluate(
        self, agents: np.ndarray, policies: Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """:meth:`SlotTrainer.evaluate` of ``agents`` (at most :data:`~cartq_jax.engine.greedy.GROUP`)
        with ``policies``, each in its own class's layout: they are widened to the evaluator's union
        layout here, so that only the compact tables cross the pipe to a worker. Greedy play reads
        an agent's own tilings and rows only, so the padding (from this process's table) is never read."""
        return self.evaluator.evaluate(agents, self.layout.union_policies(agents, policies, self.hparams))


class Executor(Protocol):
    """A :class:`Programs` here, or a proxy of one in a worker process."""

    size: int
    slot_class: np.ndarray  # (size,): the shape class of each slot

    def send(self, placed: Sequence[tuple[int, Work, State | None]], snapshot: bool, seconds: float) -> None: ...

    def receive(self) -> Round: ...

    def send_evaluate(self, agents: np.ndarray, policies: Sequence[np.ndarray]) -> None: ...

    def receive_evaluate(self) -> tuple[np.ndarray, np.ndarray]: ...


class LocalExecutor:
    """A :class:`Programs` in this process behind the :class:`Executor`
    calls; evaluations run when received, in the order sent."""

    def __init__(self, trainer_: Programs):
        self.trainer, self.size, self.slot_class = trainer_, trainer_.size, trainer_.slot_class
        self._round: Round | None = None
        self._evaluations: list[tuple[np.ndarray, Sequence[np.ndarray]]] = []

    def send(self, placed, snapshot, seconds) -> None:
        self.trainer.load(placed)
        self._round = self.trainer.run(snapshot, seconds)

    def receive(self) -> Round:
        return self._round

    def send_evaluate(self, agents, policies) -> None:
        self._evaluations.append((agents, policies))

    def receive_evaluate(self):
        return self.trainer.evaluate(*self._evaluations.pop(0))


@dataclasses.dataclass(frozen=True)
class Progress:
    """The run's progress after a round.

    Attributes:
        episodes: Episodes done (complete agents counted in full).
        active: Agents in a slot.
        steps: Agent-steps trained in this session.
        train_s, compile_s: Seconds training and compiling so far, slowest executor.
    """

    episodes: int
    active: int
    steps: int
    train_s: float
    compile_s: float


ROUND_SECONDS = 0.5
"""Seconds a round lasts while no new work can come (otherwise one chunk)."""

CHECKPOINT_FILE = "stream.npz"
CHECKPOINT_FORMAT = 8
"""Version of the checkpoint file; 6: the scheduler's state pickled (:meth:`.Scheduler.checkpoint`); 7: each
stop's mean return (:attr:`.Stop.mean_return`); 8: complete agents by class, each policy table in its
class's layout."""


@dataclasses.dataclass(frozen=True)
class Classes:
    """What the driver knows of a run's shape classes (:mod:`.classes`).

    Attributes:
        of: Each agent's class, shape (agents,).
        paths: Each class's state field paths (checkpoint keys).
        layouts: Each class's state, a ``"path shape dtype"`` line per leaf:
            a checkpoint of other classes is refused.
    """

    of: np.ndarray  # (agents,) int64
    paths: tuple[tuple[str, ...], ...]
    layouts: tuple[tuple[str, ...], ...]
    layout: classes_lib.Layout

    @classmethod
    def of_layout(cls, layout: classes_lib.Layout) -> Classes:
        paths = tuple(tuple(field_paths(state_shapes(s))) for s in layout.classes)
        layouts = tuple(tuple(state_layout(s)) for s in layout.classes)
        return cls(np.asarray(layout.of, np.int64), paths, layouts, layout)


@dataclasses.dataclass
class Outcome:
    """What a streamed run leaves: complete agents' results, and timings.

    Each complete agent's policy table is kept in its own class's layout (in
    checkpoints too: a sweep of coarse agents and a few 11^4 ones keeps the
    coarse ones small); :meth:`policies` gives them in the run's union layout.
    """

    finished: dict[int, Finished]
    train_s: float
    compile_s: float
    layout: classes_lib.Layout
    hparams: HParams  # every agent's, stacked, NumPy leaves

    def policies(self, agents: np.ndarray) -> np.ndarray:
        """The complete ``agents``' policy tables in the union layout: (len(agents), union rows, 2)."""
        tables = [self.finished[int(a)].policy for a in agents]
        dtype = next(iter(self.finished.values())).policy.dtype if self.finished else np.float32
        return self.layout.union_policies(np.asarray(agents, np.int64), tables, self.hparams, dtype)


def _stack_states(states: Sequence[State], paths: Sequence[str], prefix: str) -> dict[str, np.ndarray]:
    if not states:
        return {}
    return {f"{prefix}/{p}": np.stack([s[p] for s in states]) for p in paths}


def _unstack(arrays: dict[str, np.ndarray], prefix: str, n: int) -> list[State]:
    mine = {k[len(prefix) + 1 :]: v for k, v in arrays.items() if k.startswith(prefix + "/")}
    return [{p: v[i] for p, v in mine.items()} for i in range(n)]


class _Ledger:
    """Every agent's episodes (complete ones in full) and steps as last
    reported, for :class:`Progress`."""

    def __init__(self, max_episodes: np.ndarray, stops: Sequence[Stop]):
        self.max_episodes = max_episodes
        self.episodes = np.zeros(len(max_episodes), np.int64)
        self.steps = np.zeros(len(max_episodes), np.int64)
        for s in stops:
            self.stopped(s)
        self.steps_start = int(self.steps.sum())

    def stopped(self, stop: Stop) -> None:
        self.episodes[stop.agent] = self.max_episodes[stop.agent] if stop.complete else stop.episode
        self.steps[stop.agent] = stop.step

    def ran(self, progress: np.ndarray) -> None:
        for agent, episode, steps in progress:
            self.episodes[agent], self.steps[agent] = episode, steps

    def totals(self) -> tuple[int, int, int]:
        """Agent-steps and episodes trained so far (all sessions), and the run's episode budget."""
        return int(self.steps.sum()), int(self.episodes.sum()), int(self.max_episodes.sum())

    def progress(self, active: int, rounds: Sequence[Round]) -> Progress:
        return Progress(
            episodes=int(self.episodes.sum()),
            active=active,
            steps=int(self.steps.sum()) - self.steps_start,
            train_s=max(r.train_s for r in rounds),
            compile_s=max(r.compile_s for r in rounds),
        )


class CheckpointWriter:
    """Writes checkpoints in a background thread, one at a time: a large sweep's checkpoint is
    gigabytes, seconds the workers would otherwise idle. A context manager: every checkpoint
    started inside is on disk on leaving; its error (a full disk) is raised on a normal exit, and
    waited out silently behind another exception (which then says what went wrong)."""

    def __init__(self) -> None:
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._writing: concurrent.futures.Future | None = None  # the checkpoint being written

    def __enter__(self) -> CheckpointWriter:
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="cartq-checkpoint")
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        try:
            if exc_type is None:
                self.flush()
        finally:  # shutting the pool down waits for a write still running
            self._pool.shutdown(wait=True)
            self._pool = self._writing = None

    def write(self, path: Path, arrays: dict[str, np.ndarray]) -> None:
        """Start writing ``arrays`` to ``path`` (:func:`cartq_jax._files.write_checkpoint`), once the
        previous checkpoint is on disk (:meth:`flush`)."""
        self.flush()
        assert self._pool is not None, "checkpoints are written inside the writer's with block"
        self._writing = self._pool.submit(_files.write_checkpoint, path, arrays)

    def flush(self) -> None:
        """Wait for the checkpoint being written; its error (a full disk) is raised here."""
        writing, self._writing = self._writing, None
        if writing is not None:
            writing.result()


class _Run:
    """A streamed run's state on the driver: complete and paused agents,
    every stop so far, each slot's occupant and the work waiting for a slot
    of its class; placement, collection and checkpoints."""

    def __init__(self, scheduler: Scheduler, executors: Sequence[Executor], hparams: HParams, classes: Classes):
        self.scheduler, self.executors, self.hparams, self.classes = scheduler, executors, hparams, classes
        self.finished: dict[int, Finished] = {}
        self.paused: dict[int, State] = {}
        self.stops: list[Stop] = []
        self.occupant = [np.full(e.size, -1, np.int64) for e in executors]
        self.home: list[tuple[int, int, Work, State]] = []  # checkpointed slots, back where they were
        self.waiting: list[tuple[Work, State | None]] = []  # work whose class had no free slot
        self.writer: CheckpointWriter | None = None  # writes the checkpoints (set by drive)

    def busy(self) -> int:
        return sum(int((o >= 0).sum()) for o in self.occupant)

    def pending(self) -> bool:
        return bool(self.waiting) or self.scheduler.pending()

    def over(self) -> bool:
        return not self.busy() and not self.waiting and self.scheduler.done()

    # ------------------------------------------------------------------ placing

    def place(self) -> list[list[tuple[int, Work, State | None]]]:
        """Each executor's loads: checkpointed slots back where they were,
        then waiting work, then new work, each dealt over its class's free
        slots in turn (slot 0 of every executor, then slot 1, ...), so small
        runs spread over all executors."""
        placed: list[list[tuple[int, Work, State | None]]] = [[] for _ in self.executors]
        for e, slot, work, state in self.home:
            self._put(placed, e, slot, work, state)
        self.home = []
        free: dict[int, list[tuple[int, int]]] = {}
        empty = sorted((int(s), e) for e, o in enumerate(self.occupant) for s in np.flatnonzero(o < 0))
        for slot, e in empty:
            free.setdefault(int(self.executors[e].slot_class[slot]), []).append((e, slot))
        waiting, self.waiting = self.waiting, []
        for work, state in waiting:
            self._route(placed, free, work, state)
        for work in self.scheduler.take(sum(len(v) for v in free.values())):
            if work.hparams is not None:  # the run's table holds it from now on (and in checkpoints)
                _set_row(self.hparams, work.agent, work.hparams)
            self._route(placed, free, dataclasses.replace(work, hparams=None), None)
        return placed

    def _route(self, placed, free, work: Work, state: State | None) -> None:
        slots = free.get(int(self.classes.of[work.agent]))
        if not slots:
            self.waiting.append((work, state))
            return
        e, slot = slots.pop(0)
        self._put(placed, e, slot, work, self.paused.pop(work.agent, None) if state is None else state)

    def _put(self, placed, e: int, slot: int, work: Work, state: State | None) -> None:
        # The agent's row of the run's table goes with its work, so any
        # executor (a fresh one after a resume too) trains it as it is now.
        if work.hparams is not None:
            _set_row(self.hparams, work.agent, work.hparams)
        placed[e].append((int(slot), dataclasses.replace(work, hparams=take(self.hparams, work.agent)), state))
        self.occupant[e][slot] = work.agent

    # --------------------------------------------------------------- collecting

    def collect(self, rounds: Sequence[Round], ledger: _Ledger) -> list[Stop]:
        """Free the slots of the agents that stopped; keep their results or states."""
        stops: list[Stop] = []
        for e, r in enumerate(rounds):
            for out in r.stopped:
                agent = int(self.occupant[e][out.slot])
                self.occupant[e][out.slot] = -1
                state = out.state
                episode = int(state["episode"])
                auc = float(np.mean(state["records"][:episode, 0], dtype=np.float64)) if episode else math.nan
                stop = Stop(agent, episode, int(state["step"]), out.final_mean, out.complete, auc)
                stops.append(stop)
                ledger.stopped(stop)
                if stop.complete:
                    self.finished[agent] = Finished(
                        records=state["records"],
                        episode=stop.episode,
                        step=stop.step,
                        episodes_to_threshold=int(state["episodes_to_threshold"]),
                        steps_to_threshold=int(state["steps_to_threshold"]),
                        final_mean=out.final_mean,
                        policy=out.policy,
                    )
                else:
                    self.paused[agent] = state
            ledger.ran(r.progress)
        self.stops.extend(stops)
        return stops

    def decide(self, stops: Sequence[Stop]) -> None:
        """Tell the scheduler; take its copies; drop the states it will not resume."""
        decided = self.scheduler.stopped(stops)
        copied = {src: _learner(self.paused[src]) for _, src in decided.copies}
        for dst, src in decided.copies:
            self.paused[dst] = {**self.paused[dst], **{p: v.copy() for p, v in copied[src].items()}}
        for agent in decided.stopped:
            self.paused.pop(agent, None)

    # -------------------------------------------------------------- checkpoints

    def save(self, path: Path, rounds: Sequence[Round]) -> None:
        """Start writing the whole run to one atomic file (:class:`CheckpointWriter`): slots' contents
        from ``rounds``' snapshots, everything copied here, so that training on changes nothing in it."""
        assert self.writer is not None, "checkpoints are written by drive's CheckpointWriter"
        self.writer.write(path, self._checkpoint_arrays(rounds))

    def _checkpoint_arrays(self, rounds: Sequence[Round]) -> dict[str, np.ndarray]:
        """Copies of everything a checkpoint holds, so that training on does not change them."""
        held = [(e, *shot) for e, r in enumerate(rounds) for shot in (r.snapshot or [])]
        held += [(-1, -1, w.agent, w.limit, s) for w, s in self.waiting if s is not None]
        arrays = {name: leaf.copy() for name, leaf in _hparams_arrays(self.hparams).items()}
        for c, paths in enumerate(self.classes.paths):
            done = sorted(a for a in self.finished if self.classes.of[a] == c)
            arrays[f"finished{c}:agent"] = np.asarray(done, np.int64)
            for f in dataclasses.fields(Finished) if done else ():
                values = [np.asarray(getattr(self.finished[a], f.name)) for a in done]
                arrays[f"finished{c}/{f.name}"] = np.stack(values)
            mine = sorted(a for a in self.paused if self.classes.of[a] == c)
            arrays[f"paused{c}:agent"] = np.asarray(mine, np.int64)
            arrays.update(_stack_states([self.paused[a] for a in mine], paths, f"paused{c}"))
            shots = [h for h in held if self.classes.of[h[2]] == c]
            arrays[f"slots{c}:where"] = np.asarray([h[:4] for h in shots], np.int64).reshape(-1, 4)
            arrays.update(_stack_states([h[4] for h in shots], paths, f"slots{c}"))
        arrays["queued"] = np.asarray([(w.agent, w.limit) for w, s in self.waiting if s is None], np.int64)
        arrays["queued"] = arrays["queued"].reshape(-1, 2)
        arrays["stops"] = np.asarray(
            [(s.agent, s.episode, s.step, s.rolling_mean, s.complete, s.mean_return) for s in self.stops], np.float64
        ).reshape(-1, 6)
        arrays["scheduler"] = np.frombuffer(self.scheduler.checkpoint(), np.uint8)
        arrays["meta"] = np.frombuffer(json.dumps(self._meta()).encode(), np.uint8)
        return arrays

    def _meta(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "classes": [list(layout) for layout in self.classes.layouts],
            "class_of": self.classes.of.tolist(),
            "agents": len(self.classes.of),
        }

    def restore(self, path: Path) -> None:
        """Continue from :meth:`save`'s file."""
        arrays, meta = _read_checkpoint(path)
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"{path}: this checkpoint holds a training state of another layout (written by another version of "
                "cartq_jax) and cannot be resumed; run again with --overwrite"
            )
        if meta.get("agents") != len(self.classes.of):
            saved, mine = meta.get("agents"), len(self.classes.of)
            raise CheckpointError(f"{path}: the checkpoint's {saved} agents do not cover this run's {mine}")
        mine = self._meta()
        if meta.get("classes") != mine["classes"] or meta.get("class_of") != mine["class_of"]:
            raise CheckpointError(
                f"{path}: this checkpoint was written for another layout of shape classes "
                f"({len(meta.get('classes', []))} classes, this run has {len(mine['classes'])}) and cannot be "
                "resumed; run again with --overwrite"
            )
        self.scheduler.restore(arrays["scheduler"].tobytes())
        for name, leaf in _hparams_arrays(self.hparams).items():
            if name in arrays:
                np.copyto(leaf, arrays[name])
        names = [f.name for f in dataclasses.fields(Finished)]
        held = []
        for c in range(len(self.classes.paths)):
            for i, a in enumerate(arrays[f"finished{c}:agent"]):
                values = {n: arrays[f"finished{c}/{n}"][i] for n in names}
                scalar = {n: values[n].item() for n in names if values[n].ndim == 0}
                self.finished[int(a)] = Finished(**{**values, **scalar})
            agents = arrays[f"paused{c}:agent"]
            for a, state in zip(agents, _unstack(arrays, f"paused{c}", len(agents)), strict=True):
                self.paused[int(a)] = state
            where = arrays[f"slots{c}:where"].reshape(-1, 4)
            held += [(*map(int, w), s) for w, s in zip(where, _unstack(arrays, f"slots{c}", len(where)), strict=True)]
        for agent, episode, steps, mean, complete, auc in arrays["stops"]:
            self.stops.append(Stop(int(agent), int(episode), int(steps), float(mean), bool(complete), float(auc)))
        # Checkpointed agents go back to their own slots where this layout has
        # them; the others wait for the first free slots of their class.
        for e, slot, agent, limit, state in sorted(held, key=lambda h: (h[0] < 0, h[0], h[1])):
            fits = 0 <= e < len(self.executors) and slot < self.executors[e].size
            fits = fits and self.executors[e].slot_class[slot] == self.classes.of[agent]
            if fits:
                self.home.append((e, slot, Work(agent, limit), state))
            else:
                self.waiting.append((Work(agent, limit), state))
        self.waiting += [(Work(int(a), int(limit)), None) for a, limit in arrays["queued"].reshape(-1, 2)]


def _usable_checkpoint(path: Path) -> dict[str, np.ndarray]:
    """The newest checkpoint whose checksum holds: ``path``, else the one it
    replaced (with a one-line warning naming both).

    Raises:
        CheckpointError: neither is usable (one line).
    """
    errors = []
    for candidate in (path, _files.previous(path)):
        if not candidate.exists():
            errors.append(f"{candidate} is missing")
            continue
        try:
            arrays = _files.read_checkpoint(candidate)
        except _files.CorruptFile as exc:
            errors.append(f"{candidate} {exc}")
            continue
        if errors:
            print(f"warning: {errors[0]}; resuming from the previous checkpoint {candidate}", file=sys.stderr)
        return arrays
    raise CheckpointError(f"no usable checkpoint: {'; '.join(errors)}; run again with --overwrite")


@contextlib.contextmanager
def _signals_deferred() -> Iterator[list[int]]:
    """While training: SIGINT and SIGTERM are noted in the list yielded
    (and a second one while the checkpoint is written waits for it), not
    acted on at once; the handlers before are restored after. Only the main
    thread can set handlers: elsewhere signals keep theirs."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in before:
        signal.signal(s, lambda signum, _frame: caught.append(signum))
    try:
        yield caught
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)


def _read_checkpoint(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """A checkpoint's arrays and metadata, on every process of a multi-process run."""
    if distributed.is_coordinator():
        arrays = _usable_checkpoint(path)
        text = bytes(arrays.pop("meta")).decode()
    else:
        arrays, text = {}, None
    meta = json.loads(distributed.broadcast_text(text))
    if distributed.multi_process():  # every process needs the arrays: their layout first, then the data
        header = distributed.broadcast_text(
            json.dumps({k: [list(v.shape), v.dtype.str] for k, v in arrays.items()})
            if distributed.is_coordinator()
            else None
        )
        like = {k: np.zeros(shape, np.dtype(dtype)) for k, (shape, dtype) in json.loads(header).items()}
        arrays = distributed.broadcast(arrays if distributed.is_coordinator() else like)
    return arrays, meta


def drive(
    scheduler: Scheduler,
    executors: Sequence[Executor],
    *,
    hparams: HParams,
    classes: Classes,
    checkpoint_dir: Path | None,
    checkpoint_seconds: float,
    resume: bool,
    report: Callable[[Progress], None] | None = None,
    writer: CheckpointWriter | None = None,
) -> Outcome:
    """Train what ``scheduler`` hands out on ``executors`` until it is done.

    Each round places work in free slots of its agent's class, trains one
    round on every executor, collects the agents that stopped and lets the
    scheduler decide on them.

    Args:
        scheduler: The work (the grid, a search).
        executors: Where it trains, in lockstep rounds.
        hparams: Every agent's hyperparameters, stacked, NumPy leaves; rows
            are updated in place from work items that carry new ones (and
            from the checkpoint on resume).
        classes: Each agent's shape class, and each class's state layout.
        checkpoint_dir: Folder of the checkpoint (None: none).
        checkpoint_seconds: Wall-clock seconds between checkpoints.
        resume: Continue from the checkpoint in ``checkpoint_dir``, if any.
        report: Called after every round.
        writer: Writes the checkpoints, inside the caller's ``with`` block: the last one (of the
            finished run) may still be written when this returns, e.g. while the agents are
            evaluated. None: a writer of this call, so every checkpoint is on disk on return.

    Returns:
        Every complete agent's results, and timings.

    Raises:
        Interrupted: SIGINT or SIGTERM came (in the main thread); the round in
            flight and one more were trained and checkpointed first.
        CheckpointError: ``resume`` with a checkpoint of another run, or none usable.
    """
    run = _Run(scheduler, executors, hparams, classes)
    path = None if checkpoint_dir is None else Path(checkpoint_dir) / CHECKPOINT_FILE
    if resume and path is not None and distributed.agree(distributed.is_coordinator() and _older(path.parent)):
        raise CheckpointError(
            f"{path.parent}: these checkpoints hold a training state of another layout (written by another "
            "version of cartq_jax) and cannot be resumed; run again with --overwrite"
        )
    saved = checkpoint_dir is not None and has_checkpoint(Path(checkpoint_dir))
    if resume and path is not None and distributed.agree(distributed.is_coordinator() and saved):
        run.restore(path)
    ledger = _Ledger(np.asarray(hparams.max_episodes), run.stops)
    saved_at = time.monotonic()
    rounds: list[Round] = []
    with (
        _signals_deferred() as caught,
        CheckpointWriter() if writer is None else contextlib.nullcontext(writer) as run.writer,
    ):
        while True:
            # A signal ends the run after a round that snapshots every slot and is checkpointed.
            stopping = distributed.agree(bool(caught))
            due = path is not None and (
                stopping or distributed.agree(time.monotonic() - saved_at >= checkpoint_seconds)
            )
            # While no stop can bring new work, rounds last about ROUND_SECONDS
            # instead of one chunk: nothing waits on a round trip to the driver.
            seconds = 0.0 if run.pending() or stopping else min(ROUND_SECONDS, checkpoint_seconds)
            for executor, placed in zip(executors, run.place(), strict=True):
                executor.send(placed, due, seconds)
            rounds = [executor.receive() for executor in executors]
            stops = run.collect(rounds, ledger)
            if stops:
                run.decide(stops)
            if report is not None:
                report(ledger.progress(run.busy(), rounds))
            if due and distributed.is_coordinator():
                run.save(path, rounds)
            if due:
                saved_at = time.monotonic()
            if stopping:
                run.writer.flush()  # the checkpoint is on disk (or its error raised) before the run ends
                raise Interrupted(caught[0] if caught else signal.SIGTERM, *ledger.totals())
            if run.over():
                if path is not None and distributed.is_coordinator():  # a resume now skips straight to the end
                    run.save(path, [])
                break
    train_s = max((r.train_s for r in rounds), default=0.0)
    compile_s = max((r.compile_s for r in rounds), default=0.0)
    return Outcome(run.finished, train_s, compile_s, classes.layout, hparams)


COPIED_FIELDS = ("q_table", "env_state", "state_row", "next_action", "buffer", "epsilon", "alpha", "temperature")
"""What an agent takes from another in :meth:`.Scheduler.copy` (PBT's exploit:
loading the better member's checkpoint): its tables, where it stands (the
start state of its next episode, the action drawn for it, recent
transitions) and the rates of that episode. The agent keeps its own key, step
and episode counters, and records."""


def _learner(state: State) -> State:
    """The :data:`COPIED_FIELDS` of a paused agent's state, copied."""
    return {p: v.copy() for p, v in state.items() if p.split(".")[0] in COPIED_FIELDS}


def has_checkpoint(folder: Path) -> bool:
    """Whether ``folder`` holds a run's checkpoint (or the one it replaced)."""
    path = folder / CHECKPOINT_FILE
    return path.exists() or _files.previous(path).exists()


def _older(folder: Path) -> bool:
    """Whether ``folder`` holds checkpoints of an older format (batches)."""
    return not has_checkpoint(folder) and any(folder.glob("*.json")) | any(folder.glob("*.npz"))


def _hparams_arrays(hparams: HParams) -> dict[str, np.ndarray]:
    """The run's hyperparameter table as arrays keyed ``hparams/<path>``."""
    return {
        "hparams/" + jax.tree_util.keystr(p, simple=True, separator="."): np.asarray(v)
        for p, v in jax.tree.leaves_with_path(hparams)
    }
