"""Connections to a user's COLMAP database that honour other programs' locks and,
for reads, write nothing; the errors a run refuses with."""

from __future__ import annotations

import contextlib
import errno
import os
import sqlite3
from pathlib import Path

import pycolmap


class DatabaseNotEmptyError(ValueError):
    """The database already holds matches or two-view geometries."""


#: Seconds a run waits for another program's lock on the user's database before it refuses.
DEFAULT_BUSY_TIMEOUT = 60.0


class DatabaseBusyError(RuntimeError):
    """Another program holds the database (or its run lock) longer than the busy timeout."""


class DatabaseChangedError(RuntimeError):
    """The database's images or keypoints changed while the matcher worked on a snapshot."""


def check_database_path(database_path: str | os.PathLike) -> Path:
    """The path as a Path; FileNotFoundError naming it if there is no such file.

    ``pycolmap.Database.open`` would silently create an empty database: check first.
    """
    path = Path(database_path)
    if not path.is_file():
        what = "is a directory, not a database file" if path.is_dir() else "does not exist"
        raise FileNotFoundError(f"COLMAP database {str(path)!r} {what}")
    with open(path, "rb") as f:
        header = f.read(16)
    if header != b"SQLite format 3\x00":
        raise ValueError(f"{str(path)!r} is not a COLMAP database (not an SQLite file)")
    return path


@contextlib.contextmanager
def open_database(database_path: str | os.PathLike):
    """Open an existing COLMAP database (never creates one) and close it afterwards."""
    path = check_database_path(database_path)
    try:
        database = pycolmap.Database.open(str(path))
    except Exception as error:  # pycolmap raises RuntimeError/ValueError on bad files
        raise ValueError(f"cannot open COLMAP database {str(path)!r}: {error}") from error
    try:
        yield database
    finally:
        database.close()


def sqlite_uri(path: str | os.PathLike, **query: str) -> str:
    """SQLite's URI of the file ``path`` with the query parameters ``query`` (``mode="ro"``):
    the absolute path percent-encoded (``Path.as_uri``), so that ``#``, ``%``, ``?``, spaces
    and non-ASCII characters name the file itself, never a fragment, query or other file."""
    uri = Path(os.path.abspath(path)).as_uri()
    return uri + ("?" + "&".join(f"{key}={value}" for key, value in query.items())
                  if query else "")


def connect(path: Path, *, timeout: float) -> sqlite3.Connection:
    """A connection to a user's database that honours other programs' locks and, for the
    reads, writes nothing.

    Python's SQLite, never pycolmap's: pycolmap only ever opens the private staged copy, so
    two SQLite libraries in one process never share a file (closing one releases the
    other's POSIX locks). A read-write connection that only reads leaves the file's bytes
    as they were and, closing last, removes the -wal and -shm it made; a read-only one
    would leave them behind. A file or folder we may not write is opened read-only.
    """
    path = Path(path).resolve()
    if os.access(path, os.W_OK) and os.access(path.parent, os.W_OK):
        uri = sqlite_uri(path)
    else:
        wal = Path(f"{path}-wal")
        pending = wal.exists() and wal.stat().st_size > 0
        uri = (sqlite_uri(path, mode="ro") if pending or os.access(path.parent, os.W_OK)
               else sqlite_uri(path, mode="ro", immutable="1"))
    connection = sqlite3.connect(uri, uri=True, timeout=timeout, isolation_level=None)
    return connection


@contextlib.contextmanager
def reading_connection(path: Path, timeout: float):
    """A query-only connection to a user's database (:func:`connect`), closed afterwards;
    SQLite's errors become DatabaseBusyError, OSError(ENOSPC) or a ValueError naming it."""
    try:
        connection = connect(path, timeout=timeout)
        try:
            connection.execute("PRAGMA query_only = 1")
            yield connection
        finally:
            connection.close()
    except sqlite3.OperationalError as error:
        raise_busy(error, path, timeout)
        raise ValueError(f"{str(path)!r} is not a usable COLMAP database: {error}") from error
    except sqlite3.DatabaseError as error:
        raise ValueError(f"{str(path)!r} is not a COLMAP database: {error}") from error


def query_without_writing(database_path: str | os.PathLike, sql: str,
                           timeout: float = DEFAULT_BUSY_TIMEOUT) -> list[tuple]:
    """Rows of one query on a database, through a connection that honours locks and reads
    through the write-ahead log (rows a running writer committed but has not checkpointed
    are only in the -wal file); the database file itself is never written."""
    path = check_database_path(database_path)
    with reading_connection(path, timeout) as connection:
        return connection.execute(sql).fetchall()


def raise_busy(error: sqlite3.Error, path: Path, timeout: float) -> None:
    text = str(error).lower()
    if "locked" in text or "busy" in text:
        raise DatabaseBusyError(
            f"{str(path)!r} is locked by another program (waited {timeout:g} s): close it, or "
            "let it finish, and run again (--busy_timeout waits longer); nothing was "
            "written") from error
    if "disk is full" in text or "disk i/o" in text:
        raise OSError(errno.ENOSPC, f"no space left to write {str(path)!r}: free some space and "
                      "run again; the database is unchanged") from error
