"""Crash-safe file writes: a file is either absent, its old self, or complete and on disk.

:func:`replacing` is the one way to replace a file: the new content goes to a temporary
file (beside the target, or in a staging directory on the same filesystem), which is
fsynced, given mode 0644, renamed onto the target with ``os.replace`` and the target's
directory fsynced; if the block fails, the temporary is removed and the target is
untouched. :func:`new_file` creates a file that must not exist yet (a name collision is
a bug, never an overwrite) and fsyncs it on close. :func:`creating_dir` is the same for a
directory written by many hands (a Zarr store whose chunks cluster workers write): it is
filled under a hidden temporary name beside the target, every file and directory in it
fsynced, then renamed to the target, which must not exist; on failure it is removed.
:func:`locked` serialises the writers of one directory (a store's publishes, a campaign's
tells) with an advisory lock. :func:`user_files` marks a block that writes where the user
said: its OSErrors are the user's to fix (:class:`app.errors.BadFile`). This module
imports only the exception tree, so every layer may use it.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from app.errors import BadFile

__all__ = [
    "creating_dir",
    "fsync_dir",
    "fsync_tree",
    "locked",
    "new_file",
    "replacing",
    "user_files",
    "write_atomic",
    "write_new",
]

FILE_MODE = 0o644


def fsync_dir(path: Path) -> None:
    """Make a directory's entries (a rename, a new file) durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def replacing(target: Path, *, staging: Path | None = None) -> Iterator[Path]:
    """A temporary path to write (the file exists, empty); it becomes ``target`` when the
    block succeeds. It sits in ``staging`` if given, else beside ``target`` (whose parent
    directories are created), and ends in ``target``'s suffix (``np.savez`` insists)."""
    target = Path(target)
    if staging is None:
        target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(
        prefix=f".{target.name}.", suffix=target.suffix, dir=staging if staging is not None else target.parent
    )
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        _fsync_file(tmp)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, target)
        fsync_dir(target.parent)
    finally:
        tmp.unlink(missing_ok=True)


def write_atomic(target: Path, data: bytes, *, staging: Path | None = None) -> None:
    """Replace ``target`` with ``data`` through :func:`replacing`."""
    with replacing(target, staging=staging) as tmp:
        tmp.write_bytes(data)


@contextmanager
def new_file(path: Path) -> Iterator[BinaryIO]:
    """``path`` created for writing (it must not exist: FileExistsError), fsynced on close."""
    with open(path, "xb") as f:
        yield f
        f.flush()
        os.fsync(f.fileno())


def write_new(path: Path, data: bytes) -> None:
    """Create ``path`` holding ``data``, fsynced (see :func:`new_file`)."""
    with new_file(path) as f:
        f.write(data)


def fsync_tree(root: Path) -> None:
    """Make every file and directory under ``root`` (itself included) durable."""
    for parent, _dirs, files in os.walk(root, topdown=False):
        for name in files:
            _fsync_file(Path(parent) / name)
        fsync_dir(Path(parent))


@contextmanager
def creating_dir(target: Path) -> Iterator[Path]:
    """A new empty temporary directory beside ``target`` (whose parents are created); it
    becomes ``target`` when the block succeeds. FileExistsError, before anything is
    created, if ``target`` exists."""
    target = Path(target)
    if target.exists() or target.is_symlink():
        raise FileExistsError(f"{target}: exists; remove it or choose another output")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    try:
        yield tmp
        fsync_tree(tmp)
        os.chmod(tmp, 0o755)
        if target.exists() or target.is_symlink():  # appeared meanwhile: never replace it
            raise FileExistsError(f"{target}: exists; remove it or choose another output")
        os.rename(tmp, target)
        fsync_dir(target.parent)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def locked(lock_path: Path, timeout_s: float, busy: Callable[[], Exception]) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_path`` (created if need be) for the block; if
    another process holds it for more than ``timeout_s``, raise ``busy()``. The lock goes
    with the process, so a crash never leaves it held."""
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise busy() from None
                time.sleep(0.02)
        yield
    finally:
        os.close(fd)  # releases the flock


@contextmanager
def user_files() -> Iterator[None]:
    """Run a block that writes files or directories the user named (``--out``, ``--dir``):
    an OSError in it (a missing or read-only directory, a full disk) is raised as a
    :class:`~app.errors.BadFile` with the same message."""
    try:
        yield
    except OSError as exc:
        raise BadFile(str(exc)) from exc
