"""One matcher run per database: the run lock, and the removal of what dead runs left."""

from __future__ import annotations

import contextlib
import fcntl
import glob
import logging
import os
from pathlib import Path

from .. import _signals
from .connection import DatabaseBusyError

logger = logging.getLogger(__name__)


def remove_path(path: Path) -> None:
    """Delete a file or folder, if it is still there."""
    if path.is_dir():
        _signals.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)


def remove_own_files(folder: Path, prefix: str) -> None:
    """Delete this process's ``<folder>/<prefix>-<pid>.*`` files."""
    for leftover in folder.glob(f"{glob.escape(prefix)}-{os.getpid()}.*"):
        remove_path(leftover)


#: (folder, prefix) of every RunLock this process took: its staged files are
#: ``<folder>/<prefix>-<pid>.*`` (see :func:`sweep_owned`).
OWNED: set[tuple[Path, str]] = set()


def sweep_owned() -> None:
    """Remove this process's staged files again, right before an interrupted run exits: a
    COLMAP pipeline still running in a worker thread may have reopened its database (a new
    -wal) after the run's clean-up removed it."""
    for folder, prefix in list(OWNED):
        remove_own_files(folder, prefix)


class RunLock:
    """One matcher run per database, and the cleaning up of dead runs' leftovers.

    The lock is an advisory ``flock`` on ``.<name>.multimatch.lock`` beside the database
    (independent of SQLite's own POSIX locks, which other programs keep honouring). A
    second run refuses at once, naming the holder. The holder owns every
    ``.<name>.multimatch-<pid>.*`` file: the lock released means the run that made them
    is dead (the kernel drops an flock with its process, SIGKILL included), so the next
    run removes them.
    """

    def __init__(self, path: Path, *, prefix: str | None = None) -> None:
        path = Path(path)
        self.target = path
        self.folder = path.parent if prefix is None else path
        self.prefix = f".{path.name}.multimatch" if prefix is None else prefix
        self.lock_path = self.folder / f"{self.prefix}.lock"
        self._fd: int | None = None

    def staged(self, suffix: str) -> Path:
        """A file name that belongs to this run: ``.<name>.multimatch-<pid>.<suffix>``."""
        return self.folder / f"{self.prefix}-{os.getpid()}.{suffix}"

    def leftovers(self) -> list[Path]:
        return sorted(self.folder.glob(f"{glob.escape(self.prefix)}-*"))

    def __enter__(self) -> RunLock:
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise DatabaseBusyError(
                    f"another colmap-multimatch run (process {holder}) is working on "
                    f"{str(self.target)!r}: wait for it to finish, or stop it, and run "
                    "again") from None
            try:  # the file may have been unlinked by its last holder since we opened it
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        self._fd = fd
        OWNED.add((self.folder, self.prefix))
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        for leftover in self.leftovers():  # of runs that died: no live run holds the lock
            logger.info("removing %s, left by a run that did not finish", leftover)
            remove_path(leftover)
        return self

    def __exit__(self, *exc) -> None:
        remove_own_files(self.folder, self.prefix)
        if self._fd is not None:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.lock_path)
            os.close(self._fd)  # releases the flock
            self._fd = None
