"""Test-wide settings: fail on any PRNG key reuse (here and in every subprocess); one persistent compilation
cache for the whole session (pytest-xdist workers and the CLI subprocesses
inherit it), never the user's own, removed when the session ends."""

import os
import shutil
import tempfile

_OWN_CACHE = "CARTQ_JAX_TEST_COMPILE_CACHE" not in os.environ  # the controller makes it, workers inherit it
if _OWN_CACHE:
    os.environ["CARTQ_JAX_TEST_COMPILE_CACHE"] = tempfile.mkdtemp(prefix="cartq-jax-test-cache-")
_cache = os.environ["CARTQ_JAX_TEST_COMPILE_CACHE"]
os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
# Every program, however quickly it compiles: the other worker and the subprocesses may load it.
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
# Every CLI, notebook and script subprocess the tests start checks key reuse too.
os.environ["JAX_DEBUG_KEY_REUSE"] = "true"

import jax  # noqa: E402  (after the cache folder is set)

import cartq_jax  # noqa: E402

cartq_jax.configure()  # the engine's fast path in the test processes, as the CLIs have it

jax.config.update("jax_debug_key_reuse", True)


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE and not hasattr(session.config, "workerinput"):
        shutil.rmtree(_cache, ignore_errors=True)
