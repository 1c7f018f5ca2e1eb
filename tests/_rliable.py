"""rliable 1.2 itself, as the reference the statistics are tested against, and
a way to hand its bootstrap's random indices to ``cartq_jax.stats``.

rliable 1.2 needs ``arch < 8`` (arch 8 dropped the ``random_state`` argument
rliable passes), and arch 7 calls pandas' private ``deprecate_kwarg`` with the
signature pandas had before 3.0. :func:`import_rliable` adapts that one
decorator before arch is imported; nothing else changes.
"""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Iterator

import numpy as np


def import_rliable():
    """``(rliable.library, rliable.metrics)``."""
    import pandas.util._decorators as decorators

    original = decorators.deprecate_kwarg
    if next(iter(inspect.signature(original).parameters)) == "klass":  # pandas >= 3: klass comes first

        def compat(*args, **kwargs):
            if args and isinstance(args[0], type) and issubclass(args[0], Warning):
                return original(*args, **kwargs)
            return original(FutureWarning, *args, **kwargs)

        decorators.deprecate_kwarg = compat
    try:
        from rliable import library, metrics
    finally:
        decorators.deprecate_kwarg = original
    return library, metrics


@contextlib.contextmanager
def recorded_choices() -> Iterator[list[np.ndarray]]:
    """Record every ``np.random.choice`` result (rliable's bootstrap draws its
    resample indices from it, one call per replicate and score array)."""
    calls: list[np.ndarray] = []
    original = np.random.choice

    def record(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(np.array(out, copy=True))
        return out

    np.random.choice = record
    try:
        yield calls
    finally:
        np.random.choice = original


class Replay:
    """A stand-in for ``numpy.random.Generator`` whose k-th ``integers`` call
    returns ``streams[k]`` (reshaped to the size asked for)."""

    def __init__(self, *streams: np.ndarray) -> None:
        self.streams = list(streams)

    def integers(self, low: int, high: int, size: tuple[int, ...]) -> np.ndarray:
        out = self.streams.pop(0)
        assert out.size == int(np.prod(size)) and low == 0 and out.max() < high, (out.shape, size, high)
        return out.reshape(size)
