"""Atomic file writes: write to a temporary name in the same folder, then rename.

A reader (or a run resumed after ``kill -9``) sees either the old file or the
complete new one, never a half-written file. Every file cartq_jax writes goes
through :func:`atomic_path`.

Checkpoints (:func:`write_checkpoint`) also carry a SHA-256 of their content,
checked on load, and keep the checkpoint they replace as ``<name>.prev``: a
filesystem that does not honour rename atomicity, or a copy cut short, can
still leave a truncated file, and a resume then falls back to the previous one.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax._errors import DiskFull, InputError

FULL_DISK_HOOK = "CARTQ_JAX_TEST_FULL_DISK"
"""Tests only: writes of a file of this name fail as on a full disk (no tmpfs needed)."""

SLOW_WRITE_HOOK = "CARTQ_JAX_TEST_SLOW_WRITE"
"""Tests only: a file of this name waits :data:`SLOW_WRITE_SECONDS` once its temporary file
exists, before its writer starts, so a test can signal a run while it writes its results,
whatever the machine's speed. The wait comes before the writer's own code: a KeyboardInterrupt
raised inside h5py (in a weakref callback) is dropped by Python, one raised in the sleep is not."""
SLOW_WRITE_SECONDS = 60.0


@contextlib.contextmanager
def atomic_path(path: str | Path, size: int | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    ``size``: the bytes the file will take, where the writer knows them (for
    the one line a full disk gives, :class:`~cartq_jax._errors.DiskFull`).

    The temporary file keeps ``path``'s suffix so writers that infer a format
    from it (matplotlib, numpy, pillow) behave. On error it is removed and
    ``path`` is left as it was.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(fd)
        tmp = Path(tmp)
        if path.name == os.environ.get(SLOW_WRITE_HOOK):
            time.sleep(SLOW_WRITE_SECONDS)
        yield tmp
        if path.name == os.environ.get(FULL_DISK_HOOK):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        written = tmp.stat().st_size if tmp is not None and tmp.exists() else 0
        free = shutil.disk_usage(path.parent).free if path.parent.exists() else 0
        need = f"it needs about {size:,} bytes" if size else f"{written:,} bytes of it were written"
        raise DiskFull(
            f"{path}: no space left on the device ({need}, {free:,} free); free some space and continue with --resume"
        ) from None
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)


def write_text(path: str | Path, text: str) -> Path:
    """Atomically write ``text`` (UTF-8) to ``path``."""
    data = text.encode("utf-8")
    with atomic_path(path, len(data)) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_json(path: str | Path, data: Any) -> Path:
    """Atomically write ``data`` as indented JSON."""
    return write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Atomically write ``arrays`` as an uncompressed ``.npz`` (no pickles)."""
    with atomic_path(path, sum(np.asarray(a).nbytes for a in arrays.values())) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
    return Path(path)


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read an ``.npz`` written by :func:`write_npz` (``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


CHECKSUM = "__sha256__"
"""The array of a checkpoint that holds the SHA-256 of all the others."""


class CorruptFile(Exception):
    """A checkpoint that cannot be read, or whose content does not match its checksum."""


def previous(path: str | Path) -> Path:
    """Where :func:`write_checkpoint` keeps the checkpoint it replaced."""
    path = Path(path)
    return path.with_name(path.name + ".prev")


def _digest(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """SHA-256 over every array's name, dtype, shape and bytes, in name order: (32,) uint8."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return np.frombuffer(h.digest(), np.uint8)


def write_checkpoint(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Atomically write ``arrays`` with their checksum; the new file is read
    back and verified before it replaces ``path``, whose old content is kept
    as :func:`previous` until then."""
    path = Path(path)
    with atomic_path(path, sum(np.asarray(a).nbytes for a in arrays.values())) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays, **{CHECKSUM: _digest(arrays)})
        read_checkpoint(tmp)
        if path.exists():
            os.replace(path, previous(path))
    return path


def read_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a :func:`write_checkpoint` file, checksum verified.

    Raises:
        CorruptFile: one line: the file is truncated, unreadable, has no
            checksum or does not match it.
    """
    try:
        arrays = read_npz(path)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CorruptFile(f"cannot be read ({reason})") from None
    saved = arrays.pop(CHECKSUM, None)
    if saved is None:
        raise CorruptFile("has no checksum (truncated, or not written by cartq_jax)")
    if not np.array_equal(saved, _digest(arrays)):
        raise CorruptFile("does not match its checksum (corrupt)")
    return arrays


LOCK_FILE = ".lock"
"""A results folder's lock: ``<pid> <host>`` of the process writing it."""

_held: set[Path] = set()


def lock_folder(folder: str | Path) -> None:
    """Mark ``folder`` as in use by this process, until :func:`unlock_folder`
    or the process exits. A lock left by a process of this host that no
    longer runs (a crash, ``kill -9``) is stale and taken over.

    Raises:
        FolderInUse: a live process holds it (or one on another host).
    """
    import atexit
    import socket

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path, mine = folder / LOCK_FILE, f"{os.getpid()} {socket.gethostname()}"
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        check_unlocked(folder)
        write_text(path, mine + "\n")  # stale, or already ours
    else:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(mine + "\n")
    if not _held:
        atexit.register(lambda: [unlock_folder(p) for p in list(_held)])
    _held.add(folder.resolve())


def check_unlocked(folder: str | Path) -> None:
    """Raise :class:`FolderInUse` if another live process holds ``folder``'s lock
    (any process on another host, which cannot be checked from here)."""
    import socket

    path = Path(folder) / LOCK_FILE
    try:
        pid, _, host = path.read_text(encoding="utf-8").strip().partition(" ")
    except OSError:
        return
    if host != socket.gethostname() or (pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid))):
        where = f"process {pid} on {host}"
        raise FolderInUse(f"{folder}: in use by {where} (its lock {path}; remove it if that run is gone)")


def unlock_folder(folder: str | Path) -> None:
    """Release :func:`lock_folder`'s lock, if this process holds it."""
    folder = Path(folder).resolve()
    if folder in _held:
        _held.discard(folder)
        (folder / LOCK_FILE).unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's: it runs
        return True
    return True


class FolderInUse(InputError):
    """A results folder that another running process writes."""
