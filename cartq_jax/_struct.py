"""Frozen dataclasses registered as JAX pytrees, every field a traced leaf."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import jax

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass whose fields are all pytree leaves.

    Every field is data (traced under ``jit``/``vmap``); nothing is static, so a
    batch of instances can be stacked along a leading axis and vmapped over.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


def replace(obj: T, **changes) -> T:
    """Return a copy of the frozen pytree dataclass ``obj`` with fields changed."""
    return dataclasses.replace(obj, **changes)
