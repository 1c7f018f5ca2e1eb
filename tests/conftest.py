"""Test-wide settings: fail on any PRNG key reuse; one persistent compilation
cache for the whole session (pytest-xdist workers and the CLI subprocesses
inherit it), never the user's own."""

import os
import tempfile

_cache = os.environ.setdefault("CARTQ_JAX_TEST_COMPILE_CACHE", tempfile.mkdtemp(prefix="cartq-jax-test-cache-"))
os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache

import jax  # noqa: E402  (after the cache folder is set)

jax.config.update("jax_debug_key_reuse", True)
