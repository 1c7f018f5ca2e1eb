"""``python -m tests._greedy_devices DEVICES EPISODES``: the streaming engine's
greedy evaluation (:meth:`cartq_jax.engine.stream.SlotTrainer.evaluate`) of
``tests.test_greedy``'s tables in a process of ``DEVICES`` CPU devices,
printed as JSON with the reference's (:func:`cartq_jax.evaluation.evaluate_batch`)."""

import os
import sys

devices, episodes = int(sys.argv[1]), int(sys.argv[2])
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"

import functools  # noqa: E402  (after the device count is set)
import json  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from cartq_jax import env  # noqa: E402
from cartq_jax.engine import stream  # noqa: E402
from cartq_jax.evaluation import evaluate_batch  # noqa: E402
from tests.test_greedy import _trained  # noqa: E402

assert jax.device_count() == devices
hp, shapes, tables, keys = _trained()
eval_keys = np.asarray(jax.random.key_data(keys))
trainer = stream.SlotTrainer(shapes, 100, hp, eval_keys, eval_keys, 16, episodes)
agents = np.arange(len(tables))
means, stds, _ = trainer.evaluate(agents, tables)
reference = jax.jit(functools.partial(evaluate_batch, shapes=shapes, num_episodes=episodes, env_params=env.EnvParams()))
returns, lengths = jax.device_get(reference(keys, tables, hp))
print(
    json.dumps(
        {
            "engine": [means.tolist(), stds.tolist()],
            "reference": [returns.mean(axis=1).tolist(), returns.std(axis=1).tolist()],
            "lengths": [int(lengths.min()), int(lengths.max())],
        }
    )
)
