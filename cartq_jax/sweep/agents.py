"""From a sweep configuration to agents: hyperparameters, keys, validation.

Agents are ordered configuration-major: agent ``c * seeds + s`` is seed
``first_seed + s`` of configuration ``c``. Seed ``i`` has the key
``fold_in(key(master_seed), i)`` in every configuration (common random numbers
across configurations), split once into a training key and an evaluation key;
``first_seed`` (``[run] first_seed``) lets held-out retraining use seeds after
the tuning seeds. An agent's results depend only on that key and its own
hyperparameters.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

import jax
import numpy as np

from cartq_jax import hparams as hparams_lib
from cartq_jax._errors import InputError
from cartq_jax.env import EnvParams
from cartq_jax.hparams import HParams, make_hparams
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep.config import RunConfig, SweepConfig

_AGENT_PARAMS = tuple(name for name in config_lib.PARAMS if name not in config_lib.ENV_PARAMS)
"""The configuration keys that are :func:`~cartq_jax.hparams.make_hparams` arguments (the rest are the rules')."""

_RUN_PARAMS = tuple(
    field.name for field in dataclasses.fields(RunConfig) if field.name in inspect.signature(make_hparams).parameters
)
"""The ``[run]`` fields that are :func:`~cartq_jax.hparams.make_hparams` arguments (the episode budget, the
step budget, the threshold and whether it stops training)."""


def hparams_for(config: dict[str, Any], run: RunConfig) -> HParams:
    """One agent's hyperparameters from an expanded configuration dict."""
    env = EnvParams(**{k: config[k] for k in config_lib.ENV_PARAMS}, max_steps_in_episode=run.max_episode_steps)
    agent = {name: config[name] for name in _AGENT_PARAMS}
    if agent["bounds"] is None:  # explicit edges: make_hparams reads no bounds
        agent["bounds"] = hparams_lib.PAPER_BOUNDS
    return make_hparams(**agent, **{name: getattr(run, name) for name in _RUN_PARAMS}, env=env)


def agent_keys(master_seed: int, num_configs: int, seeds: int, first_seed: int = 0) -> tuple[jax.Array, jax.Array]:
    """Training and evaluation keys per agent, each shape (configs * seeds,): seeds
    ``first_seed .. first_seed + seeds - 1`` of every configuration."""
    indices = np.arange(first_seed, first_seed + seeds, dtype=np.uint32)  # (seeds,)
    per_seed = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(master_seed), s))(indices)
    train_key, eval_key = jax.vmap(jax.random.split, out_axes=1)(per_seed)
    return jax.numpy.tile(train_key, num_configs), jax.numpy.tile(eval_key, num_configs)


def key_data(master_seed: int, num_configs: int, seeds: int, first_seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`agent_keys` as key data, each (agents, 2) uint32."""
    train, evaluation = agent_keys(master_seed, num_configs, seeds, first_seed)
    return np.asarray(jax.random.key_data(train)), np.asarray(jax.random.key_data(evaluation))


def build_agents(config: SweepConfig, max_table_bytes: int) -> tuple[list[dict[str, Any]], list[HParams]]:
    """Expanded configurations and per-agent hyperparameters (configuration-major).

    Raises:
        InputError: for an invalid configuration, naming the file and the grid
            entry (``grid.gamma[1]: gamma must be in [0, 1], got 1.5``).
    """
    configs = config_lib.expand(config)
    limit = min(hparams_lib.MAX_TABLE_BYTES, max_table_bytes)
    per_config = []
    for values in configs:
        hp = hparams_for(values, config.run)
        try:
            hparams_lib.validate(hp, max_table_bytes=limit)
        except hparams_lib.HParamsError as exc:
            entry = config_lib.grid_entry(config, exc.field, values)
            where = f"{entry}: " if entry else ""
            raise InputError(f"{config_lib.place(config, entry)}: {where}{exc}") from None
        per_config.append(hp)
    return configs, [hp for hp in per_config for _ in range(config.run.seeds)]


def validate_space(config: SweepConfig, max_table_bytes: int) -> list[HParams]:
    """The hyperparameters of :func:`cartq_jax.sweep.config.space_probes`' configurations (one each), every
    one validated like :func:`build_agents`' (each choice and range end of ``[space]``, and its corners):
    stack them for ``Shapes.for_batch`` to size the program every sample of the space fits.

    Raises:
        InputError: for a probe that is invalid, naming the file and the ``[space]`` key whose value made it
            fail (``sweep.toml:5: space.gamma: gamma must be in [0, 1], got 1.5``), or the grid entry where
            the grid's own values do.
    """
    limit = min(hparams_lib.MAX_TABLE_BYTES, max_table_bytes)
    probes = []
    for values in config_lib.space_probes(config):
        hp = hparams_for(values, config.run)
        try:
            hparams_lib.validate(hp, max_table_bytes=limit)
        except hparams_lib.HParamsError as exc:
            entry = config_lib.space_entry(config, exc.field, values)
            entry = entry or config_lib.grid_entry(config, exc.field, values)
            where = f"{entry}: " if entry else ""
            raise InputError(f"{config_lib.place(config, entry)}: {where}{exc}") from None
        probes.append(hp)
    return probes
