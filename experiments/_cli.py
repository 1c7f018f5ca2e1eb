"""What every command-line entry point shares: one bad-input path (one
``error:`` line, exit code 2), and the process set-up that must happen before
JAX starts (CPU devices, the compilation cache, joining a cluster)."""

from __future__ import annotations

import functools
import gc
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from cartq_jax._errors import InputError, Interrupted, RunFailed

EXIT_BAD_INPUT = 2


def entry_point(main: Callable[[list[str]], int]) -> Callable[[list[str] | None], int]:
    """Wrap ``main(argv) -> exit code`` so that the ways a run ends on purpose
    print one line, never a traceback:

    * bad input (:class:`InputError`, raised anywhere below it): ``error:``, exit 2;
    * SIGINT or SIGTERM (:class:`Interrupted`; training turns them into one
      after its checkpoint): ``interrupted by ...``, exit 130 or 143;
    * a training worker that died or a full disk (:class:`RunFailed`): ``error:``, exit 1.
    """

    @functools.wraps(main)
    def wrapped(argv: list[str] | None = None) -> int:
        from cartq_jax.engine import xla_cpu

        xla_cpu.configure()  # before JAX starts: the engine's fast path (no-op once JAX runs)
        as_program = argv is None  # ``python -m``: the process is the command's own
        if as_program:
            _freeze_heap()
        before = signal.getsignal(signal.SIGTERM)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, _raise_interrupted)
        try:
            return main(sys.argv[1:] if argv is None else argv)
        except InputError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except Interrupted as exc:
            print(exc.line(), file=sys.stderr)
            return exc.exit_code
        except KeyboardInterrupt:
            print(Interrupted(signal.SIGINT).line(), file=sys.stderr)
            return 128 + signal.SIGINT
        except RunFailed as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        finally:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, before)
            if as_program:
                _freeze_heap()

    return wrapped


def _freeze_heap() -> None:
    """Move every object alive now out of the garbage collector's sight
    (``gc.freeze()``), in a process that is the command's own.

    JAX, NumPy and the rest import hundreds of thousands of objects that live
    as long as the process. The collector walks all of them in every full
    collection, and several times more while the interpreter tears itself
    down: most of a second after the command is done, in every run
    (``docs/performance.md``, "Where a sweep's time goes"). So a command run as
    ``python -m`` freezes what it imported before it starts and what is alive
    when it ends. Nothing is skipped: the teardown still runs every ``atexit``
    handler and joins every thread, and objects are freed as their references
    go; only cycles among frozen objects are left for the process's end. A
    command called from Python (``main(argv)``) freezes nothing, since its
    caller goes on.
    """
    gc.freeze()


def _raise_interrupted(signum: int, _frame) -> None:
    """SIGTERM outside training: end as Ctrl-C does (the files being written are left as they were)."""
    raise Interrupted(signum)


def report_measurements(measured: dict, text: str, json_path: Path | None) -> int:
    """Print a study's report, write its measurements as JSON if asked (atomically);
    exit code 0 if every agent's results were identical, else 1."""
    print(text)
    if json_path is not None:
        from cartq_jax import _files

        _files.write_json(json_path, measured)
    return 0 if measured["identical"] else 1


def set_device_count(devices: int | None) -> None:
    """Set ``XLA_FLAGS`` before JAX starts: ``devices`` CPU devices (default 1)."""
    count = 1 if devices is None else devices
    if count < 1:
        raise InputError(f"--devices must be >= 1, got {count}")
    from cartq_jax.engine import xla_cpu

    xla_cpu.configure(devices=count)  # once JAX runs (e.g. called from Python): its devices


def compile_cache_dir(folder: Path | None, disabled: bool, environ=os.environ) -> Path | None:
    """The persistent compilation cache folder to use (None: no cache):
    ``folder``, else ``$JAX_COMPILATION_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/cartq_jax/jax`` (``~/.cache/cartq_jax/jax``)."""
    if disabled:
        return None
    if folder is not None:
        return folder
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(environ["JAX_COMPILATION_CACHE_DIR"])
    cache_home = Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache_home / "cartq_jax" / "jax"


def set_compile_cache(folder: Path | None) -> None:
    """Point JAX's persistent compilation cache at ``folder`` (None: off) for
    this process and the training processes it starts. Cached programs are the
    same executables (the key covers the program, the compiler options and
    ``XLA_FLAGS``), so results do not change."""
    if folder is None:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    else:
        folder = folder.expanduser()
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"--compile-cache {folder}: cannot be used as a folder ({e.strerror})") from None
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
        # Training chunks compile in a second or two, JAX's default floor for caching.
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    if "jax" in sys.modules:  # already initialised (e.g. called from Python)
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR"))
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs",
            float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")),
        )
