"""Train a sweep's agents: batches that fit a memory budget, each one compiled
``jit(vmap)`` program sharded over every local device, run in time chunks with
an atomic checkpoint after each chunk so ``--resume`` continues a killed run.

Agents are ordered configuration-major (agent ``c * seeds + s`` is seed ``s``
of configuration ``c``). Seed ``s`` has the key ``fold_in(key(master), s)`` in
every configuration (common random numbers across configurations), split
into a training key and an evaluation key. An agent's results depend only on
its key and its own hyperparameters, so batching, device count and chunk size
never change them.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import cartq_jax as cq
from cartq_jax import trainer
from cartq_jax.hparams import take
from experiments import io
from experiments.config import ENV_PARAMS, RunConfig
from experiments.io import CHECKPOINT_DIR


class BudgetError(ValueError):
    """The memory budget cannot hold even one agent per device."""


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


def _pad(tree: Any, size: int) -> Any:
    """Pad every leaf's leading axis to ``size`` by repeating the last entry."""

    def pad(leaf):
        leaf = np.asarray(leaf) if not _is_key(leaf) else leaf
        missing = size - leaf.shape[0]
        if missing == 0:
            return leaf
        tail = leaf[-1:]
        reps = (missing,) + (1,) * (leaf.ndim - 1)
        filler = jax.numpy.tile(tail, reps) if _is_key(leaf) else np.tile(tail, reps)
        return jax.numpy.concatenate([leaf, filler]) if _is_key(leaf) else np.concatenate([leaf, filler])

    return jax.tree.map(pad, tree)


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _state_to_arrays(state: trainer.TrainState) -> dict[str, np.ndarray]:
    leaves = jax.tree.leaves(state)
    return {f"leaf_{i:02d}": np.asarray(jax.random.key_data(x) if _is_key(x) else x) for i, x in enumerate(leaves)}


def _state_from_arrays(arrays: dict[str, np.ndarray], like: trainer.TrainState) -> trainer.TrainState:
    leaves, treedef = jax.tree.flatten(like)
    restored = []
    for i, ref in enumerate(leaves):
        value = arrays[f"leaf_{i:02d}"]
        restored.append(jax.random.wrap_key_data(value) if _is_key(ref) else value)
    return jax.tree.unflatten(treedef, restored)


def run_agents(
    hparams: Sequence[cq.HParams],
    run: RunConfig,
    out_dir: Path,
    *,
    num_configs: int,
    memory_budget_bytes: int,
    resume: bool,
    on_progress: Callable[[int, int, int, float], None] | None = None,
) -> tuple[AgentResults, Timings, cq.Shapes]:
    """Train, evaluate and collect every agent of a sweep.

    Args:
        hparams: Per-agent hyperparameters, configuration-major, length
            ``num_configs * run.seeds``.
        run: The sweep's run settings (seeds, budgets, chunk size, ...).
        out_dir: Results folder; checkpoints go to ``out_dir / "checkpoint"``.
        num_configs: Configurations in the sweep.
        memory_budget_bytes: Device memory allowed for one batch's training state.
        resume: Continue from the checkpoint in ``out_dir`` if there is one.
        on_progress: Called after every chunk with ``(episodes_done,
            episodes_total, active_agents, agent_steps_per_s)``.

    Returns:
        ``(results, timings, shapes)``.
    """
    num_agents = len(hparams)
    devices = jax.devices()
    mesh = Mesh(np.asarray(devices), ("agents",))
    sharding = NamedSharding(mesh, PartitionSpec("agents"))
    batch_all = cq.stack(hparams)
    shapes = cq.Shapes.for_batch(batch_all, window=run.window)
    batch_size = plan_batch_size(num_agents, shapes.bytes_per_agent(), memory_budget_bytes, len(devices))
    train_keys, eval_keys = agent_keys(run.seed, num_configs, run.seeds)
    official = cq.EnvParams()
    checkpoint = out_dir / CHECKPOINT_DIR
    timings = Timings(batch_size=batch_size)
    episodes_total = num_agents * run.max_episodes
    episodes_before = 0
    parts: list[AgentResults] = []
    starts = list(range(0, num_agents, batch_size))
    timings.batches = len(starts)
    compiled = {}
    # Every device runs the single-device program on its own agents (no
    # cross-device gathers), so results cannot depend on the device count.
    agents_spec = PartitionSpec("agents")
    per_device_chunk = jax.jit(
        jax.shard_map(
            functools.partial(trainer.run_batch, shapes=shapes, num_steps=run.chunk_steps),
            mesh=mesh,
            in_specs=(agents_spec, agents_spec),
            out_specs=agents_spec,
            check_vma=False,
        ),
        donate_argnums=0,
    )
    per_device_eval = jax.jit(
        jax.shard_map(
            functools.partial(
                cq.evaluate_batch, shapes=shapes, num_episodes=max(run.eval_episodes, 1), env_params=official
            ),
            mesh=mesh,
            in_specs=(agents_spec, agents_spec, agents_spec),
            out_specs=(agents_spec, agents_spec),
            check_vma=False,
        )
    )

    for b, start in enumerate(starts):
        stop = min(start + batch_size, num_agents)
        done_file = checkpoint / f"batch-{b:04d}.npz"
        if resume and done_file.exists():
            parts.append(AgentResults(**io.read_npz(done_file)))
            episodes_before += (stop - start) * run.max_episodes
            timings.resumed = True
            continue
        size = -(-(stop - start) // len(devices)) * len(devices)
        hp = take(batch_all, slice(start, stop))
        # Padding agents have a one-step budget: they freeze at once.
        hp = _pad(hp, size)
        hp = dataclasses.replace(
            hp, total_steps=np.where(np.arange(size) < stop - start, hp.total_steps, 1).astype(np.int32)
        )
        hp = jax.device_put(hp, sharding)
        keys = jax.device_put(_pad(train_keys[start:stop], size), sharding)
        state = jax.device_put(trainer.init_batch(keys, hp, shapes), sharding)
        state_file = checkpoint / "state.npz"
        if resume and state_file.exists():
            saved = io.read_npz(state_file)
            if int(saved["batch"]) == b:
                state = jax.device_put(_state_from_arrays(saved, state), sharding)
                timings.resumed = True
        if size not in compiled:
            t0 = time.perf_counter()
            compiled[size] = per_device_chunk.lower(state, hp).compile()
            timings.compile_s += time.perf_counter() - t0
        run_chunk = compiled[size]
        steps_before = int(np.asarray(state.step).sum())
        while True:
            active = np.asarray(trainer.active_batch(state, hp))
            if on_progress is not None:
                episodes = np.asarray(state.episode)[: stop - start]
                done = np.where(active[: stop - start], episodes, run.max_episodes).sum()
                rate = timings.agent_steps_per_s
                on_progress(episodes_before + int(done), episodes_total, int(active.sum()), rate)
            if not active.any():
                break
            t0 = time.perf_counter()
            state = run_chunk(state, hp)
            steps_after = int(np.asarray(state.step).sum())  # waits for the chunk
            timings.train_s += time.perf_counter() - t0
            timings.agent_steps += steps_after - steps_before
            steps_before = steps_after
            arrays = _state_to_arrays(state)
            arrays["batch"] = np.int64(b)
            io.write_npz(checkpoint / "state.npz", arrays)

        t0 = time.perf_counter()
        n = stop - start
        if run.eval_episodes > 0:
            ekeys = jax.device_put(_pad(eval_keys[start:stop], size), sharding)
            eval_returns, _ = per_device_eval(ekeys, state.q_table, hp)
            eval_returns = np.asarray(eval_returns)[:n]
            eval_mean, eval_std = eval_returns.mean(axis=1), eval_returns.std(axis=1)
        else:
            eval_mean = eval_std = np.full(n, np.nan)
        timings.eval_s += time.perf_counter() - t0
        part = AgentResults(
            returns=np.asarray(state.returns)[:n],
            lengths=np.asarray(state.lengths)[:n],
            episodes=np.asarray(state.episode)[:n],
            steps=np.asarray(state.step)[:n],
            episodes_to_threshold=np.asarray(state.episodes_to_threshold)[:n],
            steps_to_threshold=np.asarray(state.steps_to_threshold)[:n],
            final_mean=np.asarray(trainer.rolling_mean(state, run.window))[:n],
            eval_mean=eval_mean,
            eval_std=eval_std,
            q_tables=np.asarray(state.q_table)[:n] if run.save_q_tables else None,
        )
        io.write_npz(done_file, part.to_arrays())
        parts.append(part)
        episodes_before += n * run.max_episodes
    return AgentResults.concatenate(parts), timings, shapes


def remove_checkpoint(out_dir: Path) -> None:
    """Delete the checkpoint folder once the final results are written."""
    shutil.rmtree(out_dir / CHECKPOINT_DIR, ignore_errors=True)
