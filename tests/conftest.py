"""Test-wide settings: each pytest-xdist worker (and every subprocess it starts) on its own share
of the cores (:func:`_pin_to_a_share_of_the_cores`); fail on any PRNG key reuse (here and in every
subprocess); one persistent compilation cache for the whole session (pytest-xdist workers and the
CLI subprocesses inherit it), never the user's own, removed when the session ends unless
``$CARTQ_JAX_TEST_COMPILE_CACHE`` names a folder to keep (docs/testing.md); and each
module's shared fixtures built once, on one xdist worker (see
:func:`pytest_collection_modifyitems`)."""

import gc
import os
import shutil
import tempfile


def _pin_to_a_share_of_the_cores() -> None:
    """Pin this pytest-xdist worker to its own share of the usable cores (worker ``i`` of ``n``
    takes every ``n``-th core from the ``i``-th), before JAX starts.

    The CLI and notebook subprocesses inherit the share, so on 2 cores with ``-n 2`` each worker's
    runs train in their own process on one core (``default_workers`` counts the usable cores), and
    XLA sizes its thread pool to that core. Unpinned, every CLI run spawned a worker process per
    core and the two test workers' runs fought over both cores. Runs that name ``--workers 2``
    still start two worker processes, both on the share's one core: the results do not depend on
    the layout, which the layout tests check.
    """
    index = os.environ.get("PYTEST_XDIST_WORKER", "").removeprefix("gw")  # gw0, gw1, ...
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if not index.isdigit() or not hasattr(os, "sched_setaffinity"):
        return
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) >= count > 1:
        os.sched_setaffinity(0, cores[int(index) :: count])


_pin_to_a_share_of_the_cores()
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
import pytest  # noqa: E402

import cartq_jax  # noqa: E402

cartq_jax.configure()  # the engine's fast path in the test processes, as the CLIs have it

jax.config.update("jax_debug_key_reuse", True)


def pytest_collection_modifyitems(config, items):
    """Send every test that uses one of its module's module-scoped fixtures to one xdist worker.

    A module fixture is built once per worker that runs a test needing it. Under xdist's default
    ``load`` distribution a module's tests are spread over both workers, so each expensive fixture
    (a recorded training run, a whole sweep in a subprocess) was built twice. With ``--dist
    loadgroup`` (``pyproject.toml``'s ``addopts``) the tests of one ``xdist_group`` run on one
    worker, and every other test is still spread one by one.
    """
    for item in items:
        defs = getattr(item, "_fixtureinfo", None)
        if defs is None:
            continue
        fixtures = (defs.name2fixturedefs.get(name) for name in item.fixturenames)
        if any(fixture and fixture[-1].scope == "module" for fixture in fixtures):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


def pytest_collection_finish(session):
    """Freeze the collector's heap once every test module is imported, as a
    command run as a program does (``experiments._cli._freeze_heap``): the
    modules live as long as the test process, and every full collection in
    its in-process training runs would walk them again."""
    gc.collect()
    gc.freeze()


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE and not hasattr(session.config, "workerinput"):
        shutil.rmtree(_cache, ignore_errors=True)
