"""The fast batched engine: the reference trainer's results, at sweep speed.

Everything here computes exactly what :mod:`cartq_jax.trainer` computes (tested
bit for bit) and holds every device-specific choice: the per-agent scalar
layout and the on-demand episode-end branch of the step (:mod:`.step`),
XLA:CPU compiler settings applied by the engine itself (:mod:`.xla_cpu`),
shape classes of agents, each with a program of its own (:mod:`.classes`),
streaming agents through fixed slots with checkpoints (:mod:`.stream`), the
shared settings and results (:mod:`.batches`), one pinned worker
process per core (:mod:`.workers`), and multi-process runs (:mod:`.distributed`).

Importing this package changes nothing in the process: call
:func:`cartq_jax.configure` (:func:`.xla_cpu.configure`) before JAX starts for
the fast path of :func:`train_batch`; the CLIs and training processes do.
"""

from cartq_jax._fp import MIN_AGENTS_PER_DEVICE, MIN_AGENTS_PER_DEVICE_METHODS, min_agents_per_device
from cartq_jax.engine.step import (
    AGENT_AXIS,
    active_batch,
    chunk_program,
    compile_chunk,
    init_batch,
    run,
    run_batch,
    train_batch,
)

__all__ = [
    "AGENT_AXIS",
    "MIN_AGENTS_PER_DEVICE",
    "MIN_AGENTS_PER_DEVICE_METHODS",
    "active_batch",
    "chunk_program",
    "compile_chunk",
    "init_batch",
    "min_agents_per_device",
    "run",
    "run_batch",
    "train_batch",
]
