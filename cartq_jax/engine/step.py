"""The fast training step: :func:`cartq_jax.trainer.step`, laid out for XLA:CPU.

Every value here equals the reference trainer's, bit for bit
(``tests/test_engine.py``); only the layout and the control flow differ:

* **Per-agent scalars.** The Threefry words, each bin edge, each action value
  and each schedule parameter is its own scalar (:class:`ScalarDiscretizer`,
  :class:`ScalarSchedule`, :func:`cartq_jax.learning.row_values`), so under ``vmap`` each is one
  contiguous (agents,) array and XLA:CPU vectorizes the step across agents. A
  short per-agent axis (lanes, edges, actions) would be the innermost loop and
  leave the step scalar.
* **Episode-end work on demand.** :func:`run_batch` names its agent axis, and on
  CPU runs the episode-end part of a step (the start-state draw and its row,
  the record write, the rolling window, the schedules) in a ``lax.cond`` on a
  ``psum`` over that axis, so it runs only on steps where some agent of the
  batch ends an episode. Both branches give every agent the same values.
* **Stored, not recomputed.** Three XLA:CPU fusion habits are steered: the
  start words pass through a conditional (a stored buffer) so they are hashed
  once rather than in each of their consumers; the values that the updates
  of several rows read (the action, the tilings' rows, the one-step target,
  the buffer's rows, returns and trace weights) go through one too
  (:meth:`_Loop.store`), or XLA recomputes them, hash and policy included,
  once per row written; and the record write is made to depend visibly on
  the read of the return leaving the window, or XLA copies the whole record
  array every step to keep that read safe.

``docs/performance.md`` explains each choice and what it measured.
"""

from __future__ import annotations

import collections
import functools
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cartq_jax import counter_rng, env, schedules
from cartq_jax._fp import MIN_AGENTS_PER_DEVICE, min_agents_per_device
from cartq_jax._struct import replace
from cartq_jax.discretize import Discretizer
from cartq_jax.engine import xla_cpu
from cartq_jax.hparams import HParams, Shapes
from cartq_jax.hparams import validate as validate_hparams
from cartq_jax.trainer import (
    Draws,
    TrainState,
    act_and_learn,
    discretizers,
    init,
    is_active,
    restart,
    tiling_rows,
)


class ScalarDiscretizer(NamedTuple):
    """One agent's discretizer with every edge and stride its own scalar.

    Attributes:
        edges: ``edges[d][j]``, the ``j``-th edge of dimension ``d`` (NaN
            padding past ``bins[d] - 1``); dims tuples of max_edges scalars.
        strides: C-order mixed-radix strides, dims int32 scalars.
    """

    edges: tuple[tuple[jax.Array, ...], ...]
    strides: tuple[jax.Array, ...]

    @classmethod
    def of(cls, disc: Discretizer) -> ScalarDiscretizer:
        dims, max_edges = disc.edges.shape
        return cls(
            edges=tuple(tuple(disc.edges[d, j] for j in range(max_edges)) for d in range(dims)),
            strides=tuple(disc.strides[d] for d in range(dims)),
        )

    def row(self, obs: tuple[jax.Array, ...]) -> jax.Array:
        """:func:`cartq_jax.discretize.state_index` of the observation scalars ``obs``."""
        row = jnp.int32(0)
        for edges, stride, value in zip(self.edges, self.strides, obs, strict=True):
            count = jnp.int32(0)
            for edge in edges:
                count = count + (edge <= value).astype(jnp.int32)
            row = row + count * stride
        return row


class ScalarSchedule(NamedTuple):
    """A :class:`~cartq_jax.schedules.Schedule` with its parameters as scalars."""

    kind: jax.Array
    a: jax.Array
    b: jax.Array
    c: jax.Array

    @classmethod
    def of(cls, schedule: schedules.Schedule) -> ScalarSchedule:
        return cls(schedule.kind, schedule.p[0], schedule.p[1], schedule.p[2])

    def value(self, episode: jax.Array) -> jax.Array:
        """:func:`cartq_jax.schedules.value` at ``episode``."""
        return schedules.evaluate(self.kind, self.a, self.b, self.c, episode)


class _Loop(NamedTuple):
    """What every step of one agent reads and never changes."""

    hparams: HParams
    discs: tuple[ScalarDiscretizer, ...]  # one per tiling
    alpha: ScalarSchedule
    epsilon: ScalarSchedule
    temperature: ScalarSchedule
    key_words: tuple[jax.Array, jax.Array]
    shapes: Shapes
    always: jax.Array | None  # a bool that holds but that XLA cannot fold; None: no agent axis

    def rows(self, obs: tuple[jax.Array, ...]) -> jax.Array:
        """The (tilings,) table rows of the observation scalars ``obs``, stored (:meth:`store`)."""
        return self.store(tiling_rows([disc.row(obs) for disc in self.discs], self.hparams.tilings, self.shapes))

    def store(self, value):
        """``value``, computed once into a stored buffer for all of its readers.

        XLA fuses a cheap value into each of its consumers and recomputes it
        there. For a value that a gather or scatter over several rows reads
        (the tilings' rows, say), that is once per row, unvectorized: with
        tile coding the action, with the Threefry hash and the policy that
        choose it, was recomputed inside each gather and scatter of the
        tilings' rows. A conditional's result is a stored buffer, so the
        value goes through one whose predicate (:attr:`always`) holds at run
        time; its other branch (zeros) is never taken, and XLA removes a
        conditional whose branches are the same. Without an agent axis,
        ``value`` itself."""
        if self.always is None:
            return value
        return jax.lax.cond(self.always, lambda: value, lambda: jax.tree.map(jnp.zeros_like, value))


def _uniforms(words) -> list[jax.Array]:
    """Uniforms in [0, 1), one per Threefry word."""
    return [counter_rng.uniform_from_bits(w) for w in words]


def _start_words(key_words, step: jax.Array) -> tuple[jax.Array, ...]:
    """The four words of the start state drawn at step ``step`` (lanes 1-2)."""
    return counter_rng.step_words(key_words, step, env.OBS_DIM, 1)


def _draws(loop: _Loop, step: jax.Array) -> Draws:
    """:func:`cartq_jax.trainer.draws_for`'s draws, only the lanes the batch uses."""
    use = loop.shapes.uses
    explore_u, action_u = _uniforms(counter_rng.step_words(loop.key_words, step, 2, 0))
    draws = Draws(explore_u=explore_u, action_u=action_u)
    if use("double_q"):
        draws = draws._replace(coin_u=_uniforms(counter_rng.step_words(loop.key_words, step, 2, 3))[0])
    if use("sarsa"):
        following = _uniforms(counter_rng.step_words(loop.key_words, step + 1, 2, 0))
        draws = draws._replace(next_explore_u=following[0], next_action_u=following[1])
    return draws


def _step(state: TrainState, loop: _Loop, axis_name: str | None) -> TrainState:
    hparams = loop.hparams
    active = is_active(state, hparams)
    moved = act_and_learn(state, hparams, loop.shapes, _draws(loop, state.step), loop.rows, active, loop.store)

    def keep(new, old):
        return jnp.where(active, new, old)

    stepped = replace(
        state,
        q_table=moved.q_table,
        buffer=jax.tree.map(keep, moved.buffer, state.buffer),
        env_state=jax.tree.map(keep, moved.env_state, state.env_state),
        state_row=keep(moved.next_rows, state.state_row),
        next_action=keep(moved.next_action, state.next_action),
        step=state.step + active.astype(jnp.int32),
        episode_return=keep(state.episode_return + moved.reward, state.episode_return),
    )
    done = moved.done & active

    def end_episodes(stepped: TrainState) -> TrainState:
        return _end_episodes(stepped, state, done, _start_words(loop.key_words, state.step), loop)

    if axis_name is None:
        return end_episodes(stepped)
    any_done = jax.lax.psum(done.astype(jnp.int32), axis_name) > 0

    def end_some_episodes(stepped: TrainState) -> TrainState:
        # A conditional's result is a stored buffer: routed through one, the
        # words are hashed once instead of in each of their five consumers.
        words = _start_words(loop.key_words, state.step)
        words = jax.lax.cond(any_done, lambda: words, lambda: words)
        return _end_episodes(stepped, state, done, words, loop)

    return jax.lax.platform_dependent(
        stepped,
        cpu=lambda stepped: jax.lax.cond(any_done, end_some_episodes, lambda stepped: stepped, stepped),
        default=end_episodes,
    )


def _end_episodes(stepped: TrainState, state: TrainState, done: jax.Array, start_words, loop: _Loop) -> TrainState:
    """``stepped`` with the episode that ``done`` ended (unchanged where
    ``done`` is False): :func:`cartq_jax.trainer.restart`, from the start
    state of ``start_words``, with the per-lane scalar schedules."""
    start = env.start_from_uniform(_uniforms(start_words))[1]
    values = (loop.epsilon.value, loop.alpha.value, loop.temperature.value)
    return restart(stepped, state, done, start, loop.rows, values, loop.hparams, loop.shapes)


def _always(hparams: HParams, axis_name: str) -> jax.Array:
    """True, from data: no agent of the axis has a negative episode budget
    (:func:`~cartq_jax.hparams.validate` refuses one), which XLA cannot know."""
    return jax.lax.psum((hparams.max_episodes < 0).astype(jnp.int32), axis_name) == 0


def run(
    state: TrainState, hparams: HParams, shapes: Shapes, num_steps: int, axis_name: str | None = None
) -> TrainState:
    """:func:`cartq_jax.trainer.run` (same result), with the fast step.

    ``axis_name``: the name of a ``vmap`` axis over agents that this call runs
    under (as in :func:`run_batch`); on CPU each step then does the
    episode-end work only where some agent of that axis ends an episode.
    """
    words = counter_rng.threefry_words(state.key)
    loop = _Loop(
        hparams=hparams,
        discs=tuple(ScalarDiscretizer.of(disc) for disc in discretizers(hparams, shapes)),
        alpha=ScalarSchedule.of(hparams.alpha),
        epsilon=ScalarSchedule.of(hparams.epsilon),
        temperature=ScalarSchedule.of(hparams.temperature),
        key_words=(words[0], words[1]),
        shapes=shapes,
        always=None if axis_name is None else _always(hparams, axis_name),
    )

    def body(carry: TrainState, _) -> tuple[TrainState, None]:
        return _step(carry, loop, axis_name), None

    state, _ = jax.lax.scan(body, state, None, length=num_steps)
    return state


@functools.partial(jax.jit, static_argnames=("shapes",))
def init_batch(keys: jax.Array, hparams: HParams, shapes: Shapes) -> TrainState:
    """:func:`cartq_jax.trainer.init` for a batch: ``keys`` shape (agents,),
    batched ``hparams``."""
    return jax.vmap(functools.partial(init, shapes=shapes))(keys, hparams)


AGENT_AXIS = "cartq_jax_agents"
"""Name of :func:`run_batch`'s ``vmap`` axis over agents."""


def run_batch_fn(state: TrainState, hparams: HParams, shapes: Shapes, num_steps: int) -> TrainState:
    """The un-jitted body of :func:`run_batch`, for callers that wrap it
    (``shard_map``) before compiling."""
    run_agent = functools.partial(run, shapes=shapes, num_steps=num_steps, axis_name=AGENT_AXIS)
    return jax.vmap(run_agent, axis_name=AGENT_AXIS)(state, hparams)


run_batch = jax.jit(run_batch_fn, static_argnames=("shapes", "num_steps"), donate_argnames=("state",))
""":func:`run` for a batch, in one compiled program (``jit(vmap)``). ``state``
is donated: its buffers (the tables above all) are reused for the result.
For the CPU fast path compile :func:`chunk_program` (the same program with
its static arguments bound) through :func:`compile_chunk`, as
:func:`train_batch` does."""


@jax.jit
def active_batch(state: TrainState, hparams: HParams) -> jax.Array:
    """:func:`~cartq_jax.trainer.is_active` per agent, shape (agents,)."""
    return jax.vmap(is_active)(state, hparams)


@functools.cache
def chunk_program(shapes: Shapes, num_steps: int):
    """:func:`run_batch` with its static arguments bound, jitted (state donated)."""
    return jax.jit(functools.partial(run_batch_fn, shapes=shapes, num_steps=num_steps), donate_argnums=0)


def compile_chunk(program, state: TrainState, hparams: HParams, agents_per_device: int):
    """``program`` (a jitted chunk such as :func:`chunk_program`) compiled for
    ``state`` and ``hparams`` with the engine's compiler options
    (:func:`cartq_jax.engine.xla_cpu.chunk_compiler_options`)."""
    backend = jax.default_backend()
    if backend == "cpu":
        if agents_per_device < MIN_AGENTS_PER_DEVICE:
            raise ValueError(
                f"compile_chunk: {agents_per_device} agents per device; pad the batch to at least "
                f"MIN_AGENTS_PER_DEVICE = {MIN_AGENTS_PER_DEVICE} (copies of an agent compute the same values)"
            )
        _warn_once()
    options = xla_cpu.chunk_compiler_options(agents_per_device, backend)
    return program.lower(state, hparams).compile(compiler_options=options)


@functools.cache
def _warn_once() -> None:
    xla_cpu.warn_if_slow()


_COMPILED: collections.OrderedDict[tuple, Any] = collections.OrderedDict()
_COMPILED_LOCK = threading.Lock()
_MAX_COMPILED = 32


def compiled(program: Any, args: tuple, compile_fn: Callable[[], Any]) -> Any:
    """``compile_fn()``'s executable of ``program`` (a jitted function built
    once per process, e.g. :func:`chunk_program`) for arguments like ``args``,
    compiled once per process: the key is the program, the arguments' tree,
    and each leaf's type (shape, dtype, weak type) and sharding. The same
    executable gives the same bits, so a hit changes no result; it keeps the
    last :data:`_MAX_COMPILED`."""
    leaves, tree = jax.tree.flatten(args)
    key = (program, tree, tuple((jax.typeof(x), x.sharding) for x in leaves))
    with _COMPILED_LOCK:
        if key in _COMPILED:
            _COMPILED.move_to_end(key)
            return _COMPILED[key]
    executable = compile_fn()  # outside the lock: compiles may overlap (a duplicate is only wasted time)
    with _COMPILED_LOCK:
        _COMPILED[key] = executable
        while len(_COMPILED) > _MAX_COMPILED:
            _COMPILED.popitem(last=False)
    return executable


def _compiled_chunk(state: TrainState, hparams: HParams, shapes: Shapes, num_steps: int):
    """:func:`compile_chunk` of :func:`chunk_program`, kept per signature (:func:`compiled`)."""
    program = chunk_program(shapes, num_steps)
    return compiled(program, (state, hparams), lambda: compile_chunk(program, state, hparams, state.step.shape[0]))


def train_batch(
    keys: jax.Array,
    hparams: HParams,
    *,
    shapes: Shapes | None = None,
    chunk_steps: int = 10_000,
    validate: bool = True,
) -> TrainState:
    """Train a whole batch until every agent has spent its budget, on the fast path.

    Chunks of ``chunk_steps`` steps of :func:`run_batch`, compiled once with
    the engine's compiler options, stopping once no agent is active. The
    result does not depend on ``chunk_steps`` and equals
    ``jax.vmap(cartq_jax.trainer.train)`` bit for bit.

    Args:
        keys: Typed keys, shape (agents,), e.g. ``jax.random.split(jax.random.key(0), n)``.
        hparams: Batched hyperparameters (see :func:`cartq_jax.hparams.stack`).
        shapes: Static sizes; by default the smallest that fit the batch.
        chunk_steps: Steps per compiled chunk, >= 1.
        validate: Check ``hparams`` first (:func:`cartq_jax.hparams.validate`).

    Returns:
        The final batched :class:`~cartq_jax.trainer.TrainState`.
    """
    if validate:
        validate_hparams(hparams)
    if chunk_steps < 1:
        raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
    shapes = shapes or Shapes.for_batch(hparams)
    num_agents = keys.shape[0]
    minimum = min_agents_per_device(shapes)
    if num_agents < minimum:  # agents are independent: train copies alongside
        rows = np.minimum(np.arange(minimum), num_agents - 1)
        keys, hparams = keys[rows], jax.tree.map(lambda x: np.asarray(x)[rows], hparams)
    state = init_batch(keys, hparams, shapes)
    hparams = jax.device_put(hparams)
    while bool(np.any(active_batch(state, hparams))):
        state = _compiled_chunk(state, hparams, shapes, chunk_steps)(state, hparams)
    return jax.tree.map(lambda x: x[:num_agents], state)
