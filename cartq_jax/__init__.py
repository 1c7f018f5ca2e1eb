"""cartq_jax: tabular Q-learning on CartPole, jit-compiled and vmapped over
hundreds of agents, each with its own hyperparameters, in one program.

The public API (everything else is internal):

- Environment: :class:`EnvParams`, :class:`EnvState`, :func:`reset`,
  :func:`step` (``cartq_jax.env``).
- Discretizer: :func:`make_discretizer`, :func:`state_index`, the seed
  paper's :data:`PAPER_BINS` / :data:`PAPER_BOUNDS`.
- Hyperparameters: :class:`HParams`, :func:`make_hparams`, :func:`stack`,
  :func:`validate`, :class:`Shapes`; schedules in ``cartq_jax.schedules``.
- Training: :func:`train` (one agent, pure), :func:`train_batch`,
  :func:`init_batch`, :func:`run_batch`, :class:`TrainState`.
- Evaluation: :func:`evaluate`, :func:`evaluate_batch`, :func:`rollout`.
"""

from cartq_jax import schedules
from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS, make_discretizer, state_index
from cartq_jax.env import EnvParams, EnvState, reset, step
from cartq_jax.evaluation import evaluate, evaluate_batch, rollout
from cartq_jax.hparams import HParams, Shapes, make_hparams, stack, validate
from cartq_jax.trainer import TrainState, init_batch, run_batch, train, train_batch

__version__ = "0.1.0"

__all__ = [
    "PAPER_BINS",
    "PAPER_BOUNDS",
    "EnvParams",
    "EnvState",
    "HParams",
    "Shapes",
    "TrainState",
    "evaluate",
    "evaluate_batch",
    "init_batch",
    "make_discretizer",
    "make_hparams",
    "reset",
    "rollout",
    "run_batch",
    "schedules",
    "stack",
    "state_index",
    "step",
    "train",
    "train_batch",
    "validate",
]
