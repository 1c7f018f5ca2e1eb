"""Multi-process runs through ``jax.distributed``: set-up, and moving the
sweep's host arrays to and from arrays sharded over every process's devices.

A sweep launched as ``P`` processes (one per host, or several per host) forms
one JAX cluster: ``jax.devices()`` lists the devices of all processes and each
batch is sharded over all of them, exactly as one process shards it over its
local devices. Every process builds the same host-side state (training is
deterministic), trains its own shard, and gathers the results with CPU
collectives (gloo) or the accelerator's. Only process 0 reads and writes the
results folder; what it reads (a resumed run's config and checkpoints) it
broadcasts, so the other processes need no shared filesystem.

The coordinator address, process count and process id come from flags or
from ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and
``JAX_PROCESS_ID``; on SLURM or Open MPI, JAX can detect the latter two.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

from cartq_jax._errors import InputError

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


class DistributedError(InputError):
    """Inconsistent multi-process settings."""


@dataclasses.dataclass(frozen=True)
class Cluster:
    """Where this process stands in a (possibly one-process) run.

    Attributes:
        coordinator_address: ``host:port`` of process 0's coordinator, or None
            for a single-process run.
        num_processes: Processes in the run, or None to let JAX detect it.
        process_id: This process's index, or None to let JAX detect it.
    """

    coordinator_address: str | None = None
    num_processes: int | None = None
    process_id: int | None = None

    @property
    def multi_process(self) -> bool:
        return self.coordinator_address is not None


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise DistributedError(f"{name}={value!r} is not an integer") from None


def resolve(coordinator_address: str | None, num_processes: int | None, process_id: int | None) -> Cluster:
    """The run's cluster from flags, falling back to the environment.

    Raises:
        DistributedError: on settings that cannot describe a cluster.
    """
    address = coordinator_address or os.environ.get(ENV_COORDINATOR) or None
    count = num_processes if num_processes is not None else _env_int(ENV_NUM_PROCESSES)
    index = process_id if process_id is not None else _env_int(ENV_PROCESS_ID)
    if address is None:
        if (count or 1) > 1 or index not in (None, 0):
            raise DistributedError(
                f"--num-processes / --process-id need --coordinator-address HOST:PORT (or {ENV_COORDINATOR})"
            )
        return Cluster()
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise DistributedError(f"--coordinator-address must be HOST:PORT, got {address!r}")
    if count is not None and count < 1:
        raise DistributedError(f"--num-processes must be >= 1, got {count}")
    if index is not None and not (0 <= index < (count if count is not None else index + 1)):
        raise DistributedError(f"--process-id must be in [0, {count}), got {index}")
    return Cluster(address, count, index)


def initialize(cluster: Cluster) -> None:
    """Join the cluster (``jax.distributed.initialize``); nothing for one process.

    Raises:
        DistributedError: if the join fails, with JAX's reason in one line.
    """
    if not cluster.multi_process:
        return
    import jax

    if cluster.process_id == 0:
        _check_port_free(cluster)
    try:
        jax.distributed.initialize(
            coordinator_address=cluster.coordinator_address,
            num_processes=cluster.num_processes,
            process_id=cluster.process_id,
        )
    except Exception as exc:  # JAX raises several types here; report one line
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DistributedError(f"cannot join the run at {cluster.coordinator_address}: {reason}") from None


def _check_port_free(cluster: Cluster) -> None:
    """Process 0 serves the coordinator on the address's port; a port already
    taken on this host crashes jaxlib's server outright, so check it first.
    (On another host than the coordinator's, the bind succeeds and changes nothing.)"""
    import socket

    port = int(cluster.coordinator_address.rpartition(":")[2])
    for family, host in ((socket.AF_INET6, "::"), (socket.AF_INET, "0.0.0.0")):
        try:
            with socket.socket(family, socket.SOCK_STREAM) as probe:
                probe.bind((host, port))
            return
        except OSError as exc:
            if family == socket.AF_INET6 and exc.errno in (97, 99):  # no IPv6 here: try IPv4
                continue
            raise DistributedError(
                f"cannot join the run at {cluster.coordinator_address}: port {port} is already in use on this host"
            ) from None


def process_index() -> int:
    import jax

    return jax.process_index()


def is_coordinator() -> bool:
    """Whether this process owns the results folder (process 0)."""
    return process_index() == 0


def multi_process() -> bool:
    import jax

    return jax.process_count() > 1


def to_global(tree: Any, sharding) -> Any:
    """Host NumPy arrays (the same on every process) as arrays laid out by
    ``sharding``; each process supplies only its own devices' shards."""
    import jax

    if not multi_process():
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_callback(x.shape, sharding, lambda index: x[index]), tree)


def to_host(tree: Any) -> Any:
    """Arrays (sharded over the cluster, or local) as whole NumPy arrays, on
    every process."""
    import jax
    from jax.experimental import multihost_utils

    def gather(x):
        if getattr(x, "is_fully_addressable", True):
            return np.asarray(x)
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree.map(gather, tree)


def broadcast(tree: Any) -> Any:
    """Process 0's value of ``tree`` (NumPy arrays of the same shapes and dtypes
    on every process) on every process."""
    if not multi_process():
        return tree
    import jax
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(tree, is_source=is_coordinator()))


def agree(flag: bool) -> bool:
    """Process 0's ``flag`` on every process."""
    return bool(broadcast(np.asarray(bool(flag))))


def broadcast_text(text: str | None) -> str:
    """Process 0's ``text`` on every process (others pass anything, e.g. None)."""
    if not multi_process():
        return text or ""
    data = np.frombuffer((text or "").encode() if is_coordinator() else b"", dtype=np.uint8)
    size = int(broadcast(np.asarray(data.size, np.int64)))
    buffer = np.zeros(size, np.uint8)
    if is_coordinator():
        buffer[:] = data
    return bytes(broadcast(buffer)).decode()
