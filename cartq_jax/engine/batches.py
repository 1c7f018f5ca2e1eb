"""What a run of many agents shares: its settings, per-agent results and
timings, the memory-budget message, and the training state as host arrays
keyed by field path (checkpoints). Agents train streamed through fixed slots
(:mod:`cartq_jax.engine.stream`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from cartq_jax import trainer
from cartq_jax._errors import InputError
from cartq_jax.engine import distributed
from cartq_jax.hparams import Shapes, make_hparams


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
            (agents, tilings * num_states, 2), or None if not kept; with
            ``q_table_agents``, only those agents' tables, in that order.
        q_table_agents: The agents (row indices of the other fields) whose
            tables ``q_tables`` holds; None: every agent (or no tables).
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
    q_table_agents: np.ndarray | None = None

    @classmethod
    def concatenate(cls, parts: Sequence[AgentResults]) -> AgentResults:
        if any(p.q_table_agents is not None for p in parts):
            raise ValueError("cannot concatenate results that hold only some agents' tables")
        fields = {}
        for f in dataclasses.fields(cls):
            values = [getattr(p, f.name) for p in parts]
            fields[f.name] = None if values[0] is None else np.concatenate(values)
        return cls(**fields)

    def take(self, rows: np.ndarray) -> AgentResults:
        """The results of agents ``rows`` (the tables of those of them that have one)."""
        rows = np.asarray(rows)
        fields = {k: None if v is None else v[rows] for k, v in dataclasses.asdict(self).items()}
        if self.q_table_agents is not None:
            where = {int(a): i for i, a in enumerate(self.q_table_agents)}
            kept = [(j, where[int(a)]) for j, a in enumerate(np.arange(len(self.returns))[rows]) if int(a) in where]
            fields["q_table_agents"] = np.asarray([j for j, _ in kept], np.int64)
            fields["q_tables"] = self.q_tables[[i for _, i in kept]]
        return AgentResults(**fields)


@dataclasses.dataclass
class Timings:
    """Wall-clock seconds and work done.

    Attributes:
        compile_s, train_s: The slowest executor's seconds waiting for training
            programs, and training (the rounds' bookkeeping included).
        eval_s, eval_compile_s: The slowest executor's seconds in greedy
            evaluation, and waiting for its program (compiled, or loaded from
            the compilation cache).
        plots_s: The seconds the parent drew the plots, while the workers
            evaluated.
        agent_steps, eval_agent_steps: Environment steps of training, and of
            greedy evaluation.
    """

    compile_s: float = 0.0
    train_s: float = 0.0
    eval_s: float = 0.0
    eval_compile_s: float = 0.0
    plots_s: float = 0.0
    agent_steps: int = 0
    eval_agent_steps: int = 0
    batches: int = 0
    batch_size: int = 0
    resumed: bool = False

    @property
    def agent_steps_per_s(self) -> float:
        return self.agent_steps / self.train_s if self.train_s > 0 else float("nan")

    @property
    def eval_agent_steps_per_s(self) -> float:
        return self.eval_agent_steps / self.eval_s if self.eval_s > 0 else float("nan")


def over_budget(bytes_per_agent: int, budget_bytes: int) -> str:
    """The line that says one agent does not fit the memory budget."""
    return (
        f"one agent needs {bytes_per_agent / 2**20:.3g} MiB, more than the memory budget of "
        f"{budget_bytes / 2**20:.3g} MiB (raise --memory-budget-mb or use fewer bins / episodes)"
    )


# ------------------------------------------------------------------ checkpoints


def state_shapes(shapes: Shapes) -> trainer.TrainState:
    """One agent's training state as shapes and dtypes only (``jax.eval_shape``)."""
    return jax.eval_shape(lambda k, h: trainer.init(k, h, shapes), jax.random.key(0), make_hparams())


def field_paths(like: trainer.TrainState) -> list[str]:
    """The dotted path of every leaf of a training state, e.g. ``env_state.x``."""
    return [jax.tree_util.keystr(p, simple=True, separator=".") for p, _ in jax.tree.leaves_with_path(like)]


def state_layout(shapes: Shapes) -> list[str]:
    """One agent's training state, a ``"path shape dtype"`` line per leaf.

    Saved with a run's plan: checkpoints written by code whose state differs
    (another version of cartq_jax) are refused on resume instead of misread.
    """
    like = state_shapes(shapes)
    return [f"{p} {tuple(x.shape)} {x.dtype}" for p, x in zip(field_paths(like), jax.tree.leaves(like), strict=True)]


def is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def state_to_arrays(state: trainer.TrainState) -> dict[str, np.ndarray]:
    """The state's fields (keys as their data) as whole host arrays keyed by
    field path, gathered from every process in a multi-process run."""
    leaves = [jax.random.key_data(x) if is_key(x) else x for x in jax.tree.leaves(state)]
    return dict(zip(field_paths(state), distributed.to_host(leaves), strict=True))


def state_from_arrays(arrays: dict[str, np.ndarray], like: trainer.TrainState) -> trainer.TrainState:
    """Inverse of :func:`state_to_arrays`; ``like`` gives the structure."""
    leaves, treedef = jax.tree.flatten(like)
    restored = [
        jax.random.wrap_key_data(arrays[path]) if is_key(ref) else arrays[path]
        for path, ref in zip(field_paths(like), leaves, strict=True)
    ]
    return jax.tree.unflatten(treedef, restored)
