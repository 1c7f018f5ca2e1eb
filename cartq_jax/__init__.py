"""cartq_jax: tabular Q-learning on CartPole, jit-compiled and vmapped over
hundreds of agents, each with its own hyperparameters, in one program.

Three layers:

- **Reference** (readable against Sutton & Barto): :class:`EnvParams`,
  :func:`reset`, :func:`step` (``cartq_jax.env``); :func:`make_discretizer`,
  :func:`state_index`; :class:`HParams`, :func:`make_hparams`, :func:`stack`,
  :func:`validate`, :class:`Shapes`; ``cartq_jax.schedules``; :func:`train`
  (one agent, one ``lax.scan``) and :class:`TrainState`.
- **Engine** (``cartq_jax.engine``): :func:`train_batch`, :func:`init_batch`,
  :func:`run_batch`, the same results bit for bit, at sweep speed.
- **Sweeps** (``cartq_jax.sweep``): :func:`run_sweep` trains a grid or runs a search
  and writes a results folder, :func:`open_results` (a grid's) and
  :func:`open_search` (a search's) read one back, :func:`analyze`
  writes its analysis for a paper; :func:`load_config` reads a grid file.

Evaluation: :func:`evaluate_batch`, :func:`rollout`. Bad input raises
:class:`InputError` (a ``ValueError``) with a one-line message.

Importing cartq_jax changes no environment variable and no JAX setting. Call
:func:`configure` first, before JAX starts, for the engine's fast path on CPU
(results are the same without it)::

    import cartq_jax as cq
    cq.configure()
"""

from cartq_jax import engine, schedules
from cartq_jax._errors import InputError
from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS, make_discretizer, state_index
from cartq_jax.engine import init_batch, run_batch, train_batch
from cartq_jax.engine.xla_cpu import configure
from cartq_jax.env import EnvParams, EnvState, reset, step
from cartq_jax.evaluation import evaluate_batch, rollout
from cartq_jax.hparams import HParams, Shapes, make_hparams, stack, validate
from cartq_jax.sweep import analyze, load_config, open_results, open_search, run_sweep
from cartq_jax.trainer import TrainState, train

__version__ = "0.1.0"

__all__ = [
    "PAPER_BINS",
    "PAPER_BOUNDS",
    "EnvParams",
    "EnvState",
    "HParams",
    "InputError",
    "Shapes",
    "TrainState",
    "analyze",
    "configure",
    "engine",
    "evaluate_batch",
    "init_batch",
    "load_config",
    "make_discretizer",
    "make_hparams",
    "open_results",
    "open_search",
    "reset",
    "rollout",
    "run_batch",
    "run_sweep",
    "schedules",
    "stack",
    "state_index",
    "step",
    "train",
    "train_batch",
    "validate",
]
