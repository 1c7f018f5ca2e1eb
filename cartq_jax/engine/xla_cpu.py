"""XLA:CPU settings that compile a training chunk as one native loop.

XLA:CPU's runtime executes a ``while`` loop as a sequence of small kernels
("thunks") dispatched one by one on every iteration, a fixed cost per training
step whatever the batch size. XLA can instead compile a whole loop into one
function (its "small while loop" call) when the loop holds no scatter emitted
by the new fusion emitters and its size is under a byte threshold. So the
engine

* raises that threshold for the process through ``XLA_FLAGS``
  (:func:`configure`, which the CLIs and the training processes call, and
  library users call before JAX starts its backends: XLA reads the flag
  once; importing cartq_jax changes nothing), and
* compiles each chunk of at most :data:`MAX_SMALL_LOOP_AGENTS` agents per
  device with the fusion emitters off, which emits the table update so that
  the loop qualifies, and for 512-bit vectors on AVX-512 hosts
  (:func:`chunk_compiler_options`).

Results are bit-identical with and without these settings
(``tests/test_engine.py``); ``docs/performance.md`` has the measurements.
"""

from __future__ import annotations

import functools
import os
import warnings
from typing import Any

SMALL_LOOP_BYTES = 1 << 62
"""Byte threshold under which XLA:CPU compiles a loop into one function."""

SMALL_LOOP_FLAG = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}"
"""The ``XLA_FLAGS`` entry that sets :data:`SMALL_LOOP_BYTES`."""

MAX_SMALL_LOOP_AGENTS = 256
"""Most agents per device for which a chunk is compiled as one native loop."""


def with_small_loops(flags: str) -> str:
    """``XLA_FLAGS`` with :data:`SMALL_LOOP_FLAG` added, unless the user already
    passes backend extra options (theirs are kept as they are)."""
    if "xla_backend_extra_options" in flags:
        return flags
    return f"{flags} {SMALL_LOOP_FLAG}".strip()


DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
"""The ``XLA_FLAGS`` entry that splits the host into several CPU devices."""


def configure(devices: int | None = None) -> bool:
    """Set up XLA:CPU for cartq_jax's fast path: call it once, before JAX
    starts its backends (before the first array or ``jax.devices()``).

    It adds :data:`SMALL_LOOP_FLAG` to ``XLA_FLAGS`` (unless the process
    already passes backend extra options of its own), and with ``devices``
    the host's CPU device count (unless ``XLA_FLAGS`` already gives one).
    Results are bit-identical with and without it: without it, training
    chunks run on XLA:CPU's thunk runtime, slower with few agents per device,
    and the first chunk compiled warns once. Importing cartq_jax changes no
    environment variable and no JAX setting; the CLIs call this.

    Args:
        devices: CPU devices to split the host into, >= 1 (None: leave it to JAX, one).

    Returns:
        Whether the small-loop flag is in effect. Once JAX has started, this
        changes nothing and only says so.
    """
    if devices is not None and devices < 1:
        raise ValueError(f"configure: devices must be >= 1, got {devices}")
    flags = os.environ.get("XLA_FLAGS", "")
    if backends_started():
        return small_loops_in_effect()
    flags = with_small_loops(flags)
    if devices is not None and DEVICE_COUNT_FLAG not in flags:
        flags = f"{flags} {DEVICE_COUNT_FLAG}={devices}".strip()
    os.environ["XLA_FLAGS"] = flags
    return small_loops_in_effect()


def configure_worker() -> bool:
    """:func:`configure` for a training process: one CPU device, whatever
    count its parent was given (it inherits the parent's ``XLA_FLAGS``)."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    os.environ["XLA_FLAGS"] = " ".join(f for f in flags if not f.startswith(DEVICE_COUNT_FLAG))
    return configure()


def small_loops_in_effect() -> bool:
    """Whether ``XLA_FLAGS`` holds the small-loop flag, or backend extra options
    the user chose (kept as they are, never warned about)."""
    return "xla_backend_extra_options" in os.environ.get("XLA_FLAGS", "")


def backends_started() -> bool:
    """Whether JAX has started its backends (after which XLA reads no flags)."""
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # a JAX without it: setting the flag then is harmless at worst
        return False
    return backends_are_initialized()


@functools.cache
def host_has_avx512() -> bool:
    """Whether this (Linux) host's CPU reports AVX-512F; False where unknown."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            return " avx512f" in cpuinfo.read()
    except OSError:
        return False


def chunk_compiler_options(agents_per_device: int, backend: str) -> dict[str, Any]:
    """``compiler_options`` for a training chunk of ``agents_per_device``
    agents on each device of ``backend`` (empty off CPU or above
    :data:`MAX_SMALL_LOOP_AGENTS`).

    On CPUs with AVX-512 the chunk is compiled for 512-bit vectors (XLA
    prefers 256): the step is vectorized across agents. Results are identical
    (elementwise code, no reassociation).
    """
    if backend != "cpu" or agents_per_device > MAX_SMALL_LOOP_AGENTS:
        return {}
    options: dict[str, Any] = {"xla_cpu_use_fusion_emitters": False}
    if host_has_avx512():
        options["xla_cpu_prefer_vector_width"] = 512
    return options


def warn_if_slow() -> None:
    """Warn if the small-loop flag is not in effect (:func:`configure` was not
    called before JAX started); :mod:`cartq_jax.engine.step` calls it once."""
    if not small_loops_in_effect():
        warnings.warn(
            "cartq_jax: cartq_jax.configure() was not called before JAX started, so training chunks run on "
            "XLA:CPU's thunk runtime (slower with few agents per device; results identical). Call "
            "cartq_jax.configure() first, before any JAX array is made, for the fast path.",
            stacklevel=3,
        )
