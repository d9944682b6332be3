"""Everything that touches a COLMAP database: reading features, writing matches.

The user's database is theirs. A run takes its :class:`RunLock` (one run per database; it
removes what dead runs left), snapshots the database with SQLite's backup API inside one
read transaction (honouring other programs' locks, reading through the write-ahead log,
writing nothing), and does everything else, pycolmap's reading and COLMAP's geometric
verification included, on that private staged copy. At the end one ``BEGIN IMMEDIATE``
transaction on the original replaces its matches and two-view geometries by the copy's
(:meth:`StagedDatabase.commit`): SQLite's own atomic commit, so an exception, a signal or a
kill at any moment leaves the original either as it was or completely matched, and the file
is never swapped under other programs' connections.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import logging
import os
import shutil
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from . import _signals
from .features import FeatureSet
from .tracks import PairMatches

logger = logging.getLogger(__name__)


class DatabaseNotEmptyError(ValueError):
    """The database already holds matches or two-view geometries."""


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


def read_feature_set(database_path: str | os.PathLike, *, label: str | os.PathLike | None = None,
                     memmap_path: str | os.PathLike | None = None,
                     max_memory_bytes: int = 0) -> FeatureSet:
    """All keypoints and descriptors of a COLMAP database.

    ``label`` names the database in messages (the user's path when reading a staged copy).
    The images come in name order (``FeatureSet.image_ids`` gives their ids), so that the
    matches do not depend on how the extraction numbered them. The features are read image
    by image into arrays allocated once for the whole
    collection (never a list of per-image arrays and a stacked copy beside it). With
    ``max_memory_bytes`` > 0, descriptors that would take more than half of it go to a
    memory-mapped file at ``memmap_path`` instead (the caller removes it).

    Images without keypoints or descriptors (or with differing counts) are skipped with a
    warning and listed in ``FeatureSet.skipped_images``.

    Raises
    ------
    FileNotFoundError
        No such database file.
    ValueError
        No images, no descriptors anywhere, or descriptors of mixed dimensions.
    """
    name = str(label if label is not None else database_path)
    try:
        return _read_feature_set(database_path, name, memmap_path, max_memory_bytes)
    except (RuntimeError, ValueError) as error:
        if "Check failed" not in str(error):
            raise
        raise ValueError(f"{name!r} is malformed ({' '.join(str(error).split())}): extract its "
                         "features again (colmap feature_extractor)") from error


def _read_feature_set(database_path: str | os.PathLike, name: str, memmap_path,
                      max_memory_bytes: int) -> FeatureSet:
    with open_database(database_path) as database:
        # In name order, not id order: COLMAP's threaded extraction numbers the images as
        # they finish, and the matcher (the quantiser's sample, ties) follows the rows' order,
        # so the same images would otherwise match a little differently from run to run.
        images = sorted(database.read_all_images(), key=lambda image: image.name)
        if not images:
            raise ValueError(f"the database {name!r} holds no images: "
                             "run feature extraction first (colmap feature_extractor)")
        cameras = {camera.camera_id: camera for camera in database.read_all_cameras()}
        # First the counts (no feature is read): which images are kept, and the sizes.
        kept, counts, skipped = [], [], []
        for image in images:
            reason = None
            if not database.exists_descriptors(image.image_id):
                reason = "no descriptors"
            elif not database.exists_keypoints(image.image_id):
                reason = "no keypoints"
            else:
                num_descriptors = database.num_descriptors_for_image(image.image_id)
                num_keypoints = database.num_keypoints_for_image(image.image_id)
                if num_descriptors == 0:
                    reason = "no descriptors"
                elif num_keypoints != num_descriptors:
                    reason = f"{num_keypoints} keypoints but {num_descriptors} descriptors"
            if reason is not None:
                logger.warning("skipping image %r: %s", image.name, reason)
                skipped.append(image.name)
                continue
            kept.append(image)
            counts.append(num_descriptors)
        if not kept:
            raise ValueError(f"none of the {len(images)} images in {name!r} has "
                             "descriptors: run feature extraction first (colmap feature_extractor)")
        builder = None
        focal_lengths = []
        kinds = set()
        for index, image in enumerate(kept):
            stored = database.read_descriptors(image.image_id)
            kinds.add(stored.type)
            if len(kinds) > 1:
                raise ValueError(f"descriptors of mixed extractors in {name!r}: "
                                 f"{' and '.join(sorted(k.name for k in kinds))} (image "
                                 f"{image.name!r}); extract all images' features with one "
                                 "extractor")
            image_descriptors = descriptor_rows(stored)
            if builder is None:
                # SIFT's uint8 rows stay uint8 (a quarter of float32), normalised on use.
                builder = FeatureSet.builder(
                    counts, image_descriptors.shape[1], memmap_path=memmap_path,
                    max_memory_bytes=max_memory_bytes,
                    raw_dtype=np.uint8 if image_descriptors.dtype == np.uint8 else None)
            elif image_descriptors.shape[1] != builder.dim:
                _raise_mixed_dimensions(database, kept, name)
            elif builder.norms is not None and image_descriptors.dtype != np.uint8:
                raise ValueError(f"descriptors of mixed types in {name!r}: uint8 and "
                                 f"{image_descriptors.dtype} (image {image.name!r}); extract "
                                 "all images' features with one extractor")
            image_keypoints = np.asarray(database.read_keypoints(image.image_id))
            camera = cameras.get(image.camera_id)
            if camera is None:
                normalized = image_keypoints[:, :2].astype(np.float64)
                focal_lengths.append(1.0)
            else:
                normalized = np.asarray(camera.cam_from_img(
                    image_keypoints[:, :2].astype(np.float64)), dtype=np.float64)
                focal_lengths.append(float(camera.mean_focal_length()))
            builder.add(index, image_descriptors, image_keypoints, normalized)
    return builder.build(image_ids=[image.image_id for image in kept],
                         camera_ids=[image.camera_id for image in kept],
                         image_names=[image.name for image in kept], skipped_images=skipped,
                         focal_lengths=focal_lengths)


def descriptor_rows(descriptors: pycolmap.FeatureDescriptors) -> np.ndarray:
    """One image's descriptors as the matcher compares them. SIFT's uint8 rows as stored (and
    the rows of a database that records no extractor); learned descriptors (ALIKED, LoMa),
    which COLMAP stores as the bytes of their float32 rows, as those float32 rows: read as
    bytes, a 128-D ALIKED row would be 512 meaningless uint8 values."""
    if descriptors.type in (pycolmap.FeatureExtractorType.SIFT,
                            pycolmap.FeatureExtractorType.UNDEFINED):
        return np.asarray(descriptors.data)
    return np.asarray(descriptors.to_float().data)


def _raise_mixed_dimensions(database, kept, name: str):
    dims: dict[int, list[str]] = {}
    for image in kept:
        dim = int(descriptor_rows(database.read_descriptors(image.image_id)).shape[1])
        dims.setdefault(dim, []).append(image.name)
    found = "; ".join(f"{dim}-D in {len(names)} images (e.g. {names[0]!r})"
                      for dim, names in sorted(dims.items()))
    raise ValueError(f"descriptors of mixed dimensions in {name!r}: {found}")


#: Seconds a run waits for another program's lock on the user's database before it refuses.
DEFAULT_BUSY_TIMEOUT = 60.0


class DatabaseBusyError(RuntimeError):
    """Another program holds the database (or its run lock) longer than the busy timeout."""


class DatabaseChangedError(RuntimeError):
    """The database's images or keypoints changed while the matcher worked on a snapshot."""


def _connect(path: Path, *, timeout: float) -> sqlite3.Connection:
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
        uri = f"file:{path}"
    else:
        wal = Path(f"{path}-wal")
        pending = wal.exists() and wal.stat().st_size > 0
        uri = f"file:{path}?mode=ro" + ("" if pending or os.access(path.parent, os.W_OK)
                                        else "&immutable=1")
    connection = sqlite3.connect(uri, uri=True, timeout=timeout, isolation_level=None)
    return connection


@contextlib.contextmanager
def _reading(path: Path, timeout: float):
    """A query-only connection to a user's database (:func:`_connect`), closed afterwards;
    SQLite's errors become DatabaseBusyError, OSError(ENOSPC) or a ValueError naming it."""
    try:
        connection = _connect(path, timeout=timeout)
        try:
            connection.execute("PRAGMA query_only = 1")
            yield connection
        finally:
            connection.close()
    except sqlite3.OperationalError as error:
        _raise_busy(error, path, timeout)
        raise ValueError(f"{str(path)!r} is not a usable COLMAP database: {error}") from error
    except sqlite3.DatabaseError as error:
        raise ValueError(f"{str(path)!r} is not a COLMAP database: {error}") from error


def _query_without_writing(database_path: str | os.PathLike, sql: str,
                           timeout: float = DEFAULT_BUSY_TIMEOUT) -> list[tuple]:
    """Rows of one query on a database, through a connection that honours locks and reads
    through the write-ahead log (rows a running writer committed but has not checkpointed
    are only in the -wal file); the database file itself is never written."""
    path = check_database_path(database_path)
    with _reading(path, timeout) as connection:
        return connection.execute(sql).fetchall()


def _raise_busy(error: sqlite3.Error, path: Path, timeout: float) -> None:
    text = str(error).lower()
    if "locked" in text or "busy" in text:
        raise DatabaseBusyError(
            f"{str(path)!r} is locked by another program (waited {timeout:g} s): close it, or "
            "let it finish, and run again (--busy_timeout waits longer); nothing was "
            "written") from error
    if "disk is full" in text or "disk i/o" in text:
        raise OSError(errno.ENOSPC, f"no space left to write {str(path)!r}: free some space and "
                      "run again; the database is unchanged") from error


def existing_matches(database_path: str | os.PathLike) -> tuple[int, int]:
    """(rows in the matches table, rows in two_view_geometries), read without writing.

    Every row counts, empty ones too: COLMAP keys both tables by image pair, so a pair that
    has any row cannot be written again without replacing it.
    """
    ((pairs, geometries),) = _query_without_writing(
        database_path,
        "SELECT (SELECT COUNT(*) FROM matches), (SELECT COUNT(*) FROM two_view_geometries)")
    return pairs, geometries


def image_names(database_path: str | os.PathLike) -> list[str]:
    """Names of the images of a database, read without writing to it."""
    return [name for (name,) in _query_without_writing(database_path, "SELECT name FROM images")]


def image_ids_and_names(database_path: str | os.PathLike) -> list[tuple[int, str]]:
    """(image_id, name) of every image of a database, read without writing to it."""
    return [(int(i), name) for i, name in
            _query_without_writing(database_path, "SELECT image_id, name FROM images")]


def verified_image_pairs(database_path: str | os.PathLike, min_num_inliers: int = 1
                         ) -> np.ndarray:
    """(P, 2) image ids of the pairs whose two-view geometry holds at least
    ``min_num_inliers`` inlier matches, read without writing to the database."""
    rows = _query_without_writing(
        database_path, "SELECT pair_id FROM two_view_geometries WHERE rows >= "
        f"{max(1, int(min_num_inliers))}")
    pair_ids = np.array([pair_id for (pair_id,) in rows], dtype=np.int64)
    # COLMAP's pair id: image_id1 * kMaxNumImages + image_id2, kMaxNumImages = 2^31 - 1.
    second = pair_ids % 2147483647
    return np.stack([(pair_ids - second) // 2147483647, second], axis=1)


#: The tables a matcher run reads (and COLMAP's verification needs), and the ones it writes.
_REQUIRED_TABLES = ("cameras", "images", "keypoints", "descriptors", "matches",
                    "two_view_geometries")
_WRITTEN_TABLES = ("matches", "two_view_geometries")


def _check_schema(connection: sqlite3.Connection, path: Path) -> None:
    """Refuse, with the fix, what would otherwise reach a C++ abort inside COLMAP."""
    tables = {name for (name,) in connection.execute(
        "SELECT name FROM sqlite_master WHERE type = 'table'")}
    missing = [t for t in _REQUIRED_TABLES if t not in tables]
    if missing:
        raise ValueError(f"{str(path)!r} is not a COLMAP database: it lacks the table(s) "
                         f"{', '.join(missing)} (make it with colmap feature_extractor or "
                         "pycolmap.extract_features)")
    orphans = connection.execute(
        "SELECT name, camera_id FROM images WHERE camera_id NOT IN "
        "(SELECT camera_id FROM cameras) LIMIT 3").fetchall()
    if orphans:
        shown = ", ".join(f"{name!r} (camera {camera})" for name, camera in orphans)
        raise ValueError(f"{str(path)!r} has images whose camera is missing from the cameras "
                         f"table: {shown}; add the cameras (or extract the features again)")


def _fingerprint(connection: sqlite3.Connection) -> list[tuple]:
    """What the written matches refer to: every image (id, name, camera) and the shape of
    its keypoints. If it changes while we match, the matches no longer fit."""
    return connection.execute(
        "SELECT images.image_id, images.name, images.camera_id, keypoints.rows, "
        "keypoints.cols FROM images LEFT JOIN keypoints ON keypoints.image_id = "
        "images.image_id ORDER BY images.image_id").fetchall()


def check_writable(database_path: str | os.PathLike, *, overwrite: bool,
                   busy_timeout: float = DEFAULT_BUSY_TIMEOUT) -> Path:
    """Refuse a database that already holds matches unless ``overwrite``, one we may not
    write, or one that lacks what COLMAP needs; checked before any work, writing nothing.

    Returns the database path.
    """
    path = check_database_path(database_path)
    if not os.access(path.parent, os.W_OK) or not os.access(path, os.W_OK):
        raise PermissionError(f"cannot write {str(path)!r} or its folder: check its "
                              "permissions")
    with _reading(path, busy_timeout) as connection:
        _check_schema(connection, path)
        ((pairs, geometries),) = connection.execute(
            "SELECT (SELECT COUNT(*) FROM matches), "
            "(SELECT COUNT(*) FROM two_view_geometries)").fetchall()
    if (pairs or geometries) and not overwrite:
        raise DatabaseNotEmptyError(
            f"{str(path)!r} already holds matches for {pairs} image pairs and {geometries} "
            "two-view geometries; pass --overwrite (options.overwrite=True) to replace them")
    return path


def _remove(path: Path) -> None:
    """Delete a file or folder, if it is still there."""
    if path.is_dir():
        _signals.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)


def _remove_own(folder: Path, prefix: str) -> None:
    """Delete this process's ``<folder>/<prefix>-<pid>.*`` files."""
    for leftover in folder.glob(f"{glob.escape(prefix)}-{os.getpid()}.*"):
        _remove(leftover)


#: (folder, prefix) of every RunLock this process took: its staged files are
#: ``<folder>/<prefix>-<pid>.*`` (see :func:`sweep_owned`).
_OWNED: set[tuple[Path, str]] = set()


def sweep_owned() -> None:
    """Remove this process's staged files again, right before an interrupted run exits: a
    COLMAP pipeline still running in a worker thread may have reopened its database (a new
    -wal) after the run's clean-up removed it."""
    for folder, prefix in list(_OWNED):
        _remove_own(folder, prefix)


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
        _OWNED.add((self.folder, self.prefix))
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        for leftover in self.leftovers():  # of runs that died: no live run holds the lock
            logger.info("removing %s, left by a run that did not finish", leftover)
            _remove(leftover)
        return self

    def __exit__(self, *exc) -> None:
        _remove_own(self.folder, self.prefix)
        if self._fd is not None:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.lock_path)
            os.close(self._fd)  # releases the flock
            self._fd = None


def check_free_space(folder: Path, needed_bytes: int, what: str) -> None:
    """OSError(ENOSPC) with the figures if ``folder``'s file system has too little room."""
    free = shutil.disk_usage(folder).free
    if free < needed_bytes:
        raise OSError(errno.ENOSPC, f"{what} needs about {needed_bytes / 2**20:.0f} MiB in "
                      f"{str(folder)!r}, which has {free / 2**20:.0f} MiB free: free some space "
                      "and run again; nothing was changed")


@dataclass
class StagedDatabase:
    """A private snapshot of the user's database that pycolmap reads and writes, and the
    write-back of its matches into the original in one SQLite transaction."""

    path: Path
    original: Path
    fingerprint: list
    busy_timeout: float

    def commit(self, *, overwrite: bool) -> None:
        """Replace the original's matches and two-view geometries by the staged copy's, in
        one ``BEGIN IMMEDIATE`` transaction on the original (waiting at most busy_timeout
        for other programs' locks). The original file is never swapped, so other programs'
        connections, links and permissions stay valid; a failure rolls back to the old rows.
        """
        original = self.original
        try:
            connection = _connect(original, timeout=self.busy_timeout)
        except sqlite3.Error as error:
            raise ValueError(f"cannot open {str(original)!r}: {error}") from error
        try:
            connection.execute("ATTACH DATABASE ? AS staged",
                               (f"file:{self.path.resolve()}?mode=ro",))
            connection.execute("BEGIN IMMEDIATE")
            try:
                if _fingerprint(connection) != self.fingerprint:
                    raise DatabaseChangedError(
                        f"another program changed the images or keypoints of "
                        f"{str(original)!r} while it was being matched: nothing was written; "
                        "run the matcher again")
                pairs, geometries = connection.execute(
                    "SELECT (SELECT COUNT(*) FROM main.matches), "
                    "(SELECT COUNT(*) FROM main.two_view_geometries)").fetchone()
                if (pairs or geometries) and not overwrite:
                    raise DatabaseNotEmptyError(
                        f"another program wrote matches for {pairs} image pairs to "
                        f"{str(original)!r} while this run was matching: nothing was "
                        "written; pass --overwrite (options.overwrite=True) to replace them")
                for table in _WRITTEN_TABLES:
                    columns = [row[1] for row in connection.execute(
                        f"PRAGMA main.table_info({table})")]
                    staged = {row[1] for row in connection.execute(
                        f"PRAGMA staged.table_info({table})")}
                    common = ", ".join(c for c in columns if c in staged)
                    connection.execute(f"DELETE FROM main.{table}")
                    connection.execute(f"INSERT INTO main.{table} ({common}) "
                                       f"SELECT {common} FROM staged.{table}")
                connection.execute("COMMIT")
            except BaseException:
                if connection.in_transaction:
                    connection.execute("ROLLBACK")
                raise
        except sqlite3.OperationalError as error:
            _raise_busy(error, original, self.busy_timeout)
            raise
        finally:
            connection.close()


@contextlib.contextmanager
def staged_copy(database_path: Path, *, busy_timeout: float = DEFAULT_BUSY_TIMEOUT):
    """A :class:`StagedDatabase`: the user's database copied by SQLite's backup API inside
    one read transaction (a consistent snapshot that honours locks and reads through the
    write-ahead log), under the database's :class:`RunLock`. The copy and its companions
    are removed on every exit; the original changes only by ``commit()``."""
    database_path = Path(database_path)
    with RunLock(database_path) as lock:
        staged = lock.staged("tmp")
        check_free_space(database_path.parent, int(database_path.stat().st_size * 1.1) + 2**20,
                         "the staged copy of the database")
        try:
            source = _connect(database_path, timeout=busy_timeout)
            try:
                source.execute("PRAGMA query_only = 1")
                source.execute("BEGIN")
                fingerprint = _fingerprint(source)  # takes the read lock (busy timeout)
                target = sqlite3.connect(str(staged))
                try:
                    source.backup(target)
                finally:
                    target.close()
                source.execute("COMMIT")
            finally:
                source.close()
        except sqlite3.OperationalError as error:
            _raise_busy(error, database_path, busy_timeout)
            raise ValueError(f"cannot read {str(database_path)!r}: {error}") from error
        yield StagedDatabase(staged, database_path, fingerprint, busy_timeout)


def checkpoint(database_path: str | os.PathLike) -> None:
    """Fold the write-ahead log into the database file, so that the file alone (renamed,
    copied) holds every committed row: COLMAP databases are in WAL mode, and a pipeline that
    has just returned may not have checkpointed yet."""
    connection = sqlite3.connect(str(database_path), timeout=30)
    try:
        busy, _, _ = connection.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
    finally:
        connection.close()
    if busy:
        raise RuntimeError(f"{str(database_path)!r} is still being written by another "
                           "connection: its write-ahead log could not be folded in")


def remove_database_files(path: Path) -> None:
    """Delete a database file and its -wal, -shm and -journal companions, where present."""
    for suffix in ("", "-wal", "-shm", "-journal"):
        with contextlib.suppress(FileNotFoundError):
            os.remove(path.with_name(path.name + suffix))


def _write_pair(database, image_id1: int, image_id2: int, matches: np.ndarray,
                geometry: pycolmap.TwoViewGeometry | None) -> None:
    """One image pair's rows; the unit a failure test can interrupt."""
    database.write_matches(image_id1, image_id2, matches)
    if geometry is not None:
        database.write_two_view_geometry(image_id1, image_id2, geometry)


@dataclass
class WriteResult:
    num_pairs_written: int
    num_matches_written: int
    num_verified_pairs: int
    num_inlier_matches: int
    seconds_write: float
    seconds_verification: float


def write_matches(database_path: str | os.PathLike, features: FeatureSet, pair_matches: PairMatches,
                  *, overwrite: bool = False, skip_geometric_verification: bool = False,
                  verification_options: pycolmap.TwoViewGeometryOptions | None = None,
                  num_threads: int = -1, random_seed: int = -1,
                  progress: bool = True) -> WriteResult:
    """Write pairwise matches and make two-view geometries, as the exhaustive matcher would.

    Writes into ``database_path`` itself: call it on a :func:`staged_copy` (as
    :func:`colmap_multimatch.match_database` does) for the all-or-nothing guarantee.

    Matches go into the ``matches`` table, one row per image pair in COLMAP's orientation
    (smaller image id first), in one transaction. Then COLMAP's geometric verification
    (``pycolmap.geometric_verification``) writes the ``two_view_geometries`` table; with
    ``skip_geometric_verification`` the matches themselves are written as two-view
    geometries, CALIBRATED where both cameras have a prior focal length, else UNCALIBRATED.
    """
    from tqdm.auto import tqdm

    staged = check_database_path(database_path)
    start = time.perf_counter()
    database = pycolmap.Database.open(str(staged))
    try:
        cameras = {camera.camera_id: camera for camera in database.read_all_cameras()}
        with pycolmap.DatabaseTransaction(database):
            if overwrite:
                database.clear_matches()
                database.clear_two_view_geometries()
            bar = tqdm(total=pair_matches.num_pairs, desc="writing matches", unit="pair",
                       disable=not progress, leave=False)
            for i1, i2, matches in pair_matches:
                id1, id2 = int(features.image_ids[i1]), int(features.image_ids[i2])
                if id1 > id2:  # COLMAP keys pairs with the smaller id first
                    id1, id2, matches = id2, id1, matches[:, ::-1]
                matches = np.ascontiguousarray(matches, dtype=np.uint32)
                geometry = None
                if skip_geometric_verification:
                    calibrated = (cameras[int(features.camera_ids[i1])].has_prior_focal_length
                                  and cameras[int(features.camera_ids[i2])].has_prior_focal_length)
                    geometry = pycolmap.TwoViewGeometry()
                    geometry.config = (pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                                       if calibrated else
                                       pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)
                    geometry.inlier_matches = matches
                _write_pair(database, id1, id2, matches, geometry)
                bar.update(1)
            bar.close()
    finally:
        database.close()
    seconds_write = time.perf_counter() - start
    start = time.perf_counter()
    if not skip_geometric_verification:
        verify(staged, verification_options, num_threads=num_threads, progress=progress,
               num_pairs=pair_matches.num_pairs, random_seed=random_seed)
    seconds_verification = time.perf_counter() - start
    with contextlib.closing(pycolmap.Database.open(str(staged))) as database:
        verified, inliers = count_verified_pairs(database), database.num_inlier_matches()
    return WriteResult(pair_matches.num_pairs, pair_matches.num_matches, verified, inliers,
                       seconds_write, seconds_verification)


def count_verified_pairs(database: pycolmap.Database) -> int:
    """Image pairs whose two-view geometry has inlier matches.

    (``Database.num_verified_image_pairs`` counts every row, also the pairs that failed
    verification and hold none.)
    """
    return sum(1 for geometry in database.read_two_view_geometries()[1]
               if len(geometry.inlier_matches))


def run_in_thread(function, *, tick=None) -> None:
    """Run ``function`` in a daemon worker thread and wait for it, calling ``tick`` every
    half second; its exception is re-raised here. The main thread stays in Python, so a
    signal interrupts the wait at once (COLMAP's C++ in the main thread would delay it to
    the end of the pipeline)."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            function()
        except BaseException as error:  # re-raised in the caller's thread
            errors.append(error)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(timeout=0.5)
        if tick is not None:
            tick()
    if errors:
        raise errors[0]


def run_with_progress(function, *, total: int, desc: str, unit: str,
                      progress: bool = True) -> None:
    """Run a pycolmap pipeline call in a worker thread under a bar that shows elapsed time.

    COLMAP's pipelines take no callback. The database they write is not polled for a row
    count: pycolmap links its own copy of SQLite, and a second copy in the same process
    (Python's sqlite3) opening and closing the file while pycolmap writes it releases
    pycolmap's POSIX locks and can reset the shared WAL index under it (SQLite, "How To
    Corrupt An SQLite Database File", 2.2.1); measured here as a SIGBUS inside pycolmap's
    geometric verification.
    """
    from tqdm.auto import tqdm

    bar = tqdm(total=None, desc=f"{desc} ({total} {unit})", disable=not progress, leave=False,
               bar_format="{desc}: {elapsed}")
    try:
        run_in_thread(function, tick=bar.refresh)
    finally:
        bar.close()


def verify(database_path: Path, verification_options=None, *, num_threads: int = -1,
           progress: bool = True, num_pairs: int = 0, random_seed: int = -1) -> None:
    """COLMAP's geometric verification of every matched pair, with a progress bar.

    Where the verification options leave RANSAC unseeded (-1), ``random_seed`` seeds it,
    so that the same input and seed give the same two-view geometries.
    """
    verifier_options = pycolmap.GeometricVerifierOptions()
    verifier_options.num_threads = num_threads
    two_view_options = pycolmap.TwoViewGeometryOptions(
        (verification_options or pycolmap.TwoViewGeometryOptions()).todict())
    if two_view_options.ransac.random_seed == -1:
        two_view_options.ransac.random_seed = random_seed
    logger.info("stage: verification")
    run_with_progress(
        lambda: pycolmap.geometric_verification(
            str(database_path), verifier_options=verifier_options,
            pairing_options=pycolmap.ExistingMatchedPairingOptions(),
            two_view_geometry_options=two_view_options),
        total=num_pairs, desc="geometric verification", unit="image pairs", progress=progress)


def check_verification_options(verification_options=None) -> None:
    """ValueError naming the field if COLMAP's verification would reject these options.

    COLMAP checks its options only when verification starts, after all the matching work
    (and some checks end in an abort). The fields the command line sets are checked here by
    their allowed ranges; then COLMAP's own check runs on a two-image probe database in a
    temporary folder, which catches everything else the same way COLMAP will.
    """

    options = verification_options or pycolmap.TwoViewGeometryOptions()
    unit = lambda v: 0 <= v <= 1  # noqa: E731
    checks = [("min_num_inliers", options.min_num_inliers >= 0, ">= 0"),
              ("min_E_F_inlier_ratio", unit(options.min_E_F_inlier_ratio), "in [0, 1]"),
              ("max_H_inlier_ratio", unit(options.max_H_inlier_ratio), "in [0, 1]"),
              ("max_error", options.ransac.max_error > 0, "> 0 pixels"),
              ("confidence", 0 < options.ransac.confidence <= 1, "in (0, 1]"),
              ("min_num_trials", options.ransac.min_num_trials >= 0, ">= 0"),
              ("max_num_trials", options.ransac.max_num_trials >= max(
                  options.ransac.min_num_trials, 1), ">= max(min_num_trials, 1)")]
    for name, ok, allowed in checks:
        if not ok:
            value = getattr(options, name, None)
            value = getattr(options.ransac, name) if value is None else value
            raise ValueError(f"--TwoViewGeometry.{name}={value!r} is invalid: it must be "
                             f"{allowed}")
    defaults = pycolmap.TwoViewGeometryOptions().todict()
    asked = options.todict()
    asked["ransac"] = {**asked["ransac"], "random_seed": defaults["ransac"]["random_seed"]}
    if asked == defaults:
        return  # COLMAP's own defaults pass its check: no probe needed
    with _signals.temporary_directory(prefix="colmap-multimatch-probe-") as folder:
        probe = os.path.join(folder, "probe.db")
        database = pycolmap.Database.open(probe)
        try:
            camera = pycolmap.Camera.create_from_model_id(
                1, pycolmap.CameraModelId.SIMPLE_PINHOLE, 100.0, 200, 200)
            camera_id = database.write_camera(camera)
            ids = [database.write_image(pycolmap.Image(name=f"{k}.png", camera_id=camera_id))
                   for k in range(2)]
            points = np.random.default_rng(0).uniform(0, 200, (32, 2)).astype(np.float32)
            for k, image_id in enumerate(ids):
                database.write_keypoints(image_id, points + k)
            database.write_matches(ids[0], ids[1],
                                   np.stack([np.arange(32)] * 2, axis=1).astype(np.uint32))
        finally:
            database.close()
        try:
            pycolmap.geometric_verification(
                probe, pairing_options=pycolmap.ExistingMatchedPairingOptions(),
                two_view_geometry_options=options)
        except Exception as error:
            raise ValueError(f"COLMAP rejects the TwoViewGeometry options ({error}); see "
                             "its message above for the field") from error


def read_raw_matches(database_path: str | os.PathLike) -> dict[tuple[int, int], np.ndarray]:
    """The matches table: {(image_id1, image_id2): (M, 2) keypoint indices}."""
    with open_database(database_path) as database:
        pair_ids, matches = database.read_all_matches()
        return {tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id)): np.asarray(m)
                for pair_id, m in zip(pair_ids, matches) if len(m)}


def read_verified_matches(database_path: str | os.PathLike
                          ) -> tuple[dict[int, int], dict[tuple[int, int], np.ndarray]]:
    """Keypoint counts per image id, and the inlier matches of every verified pair."""
    with open_database(database_path) as database:
        num_keypoints = {image.image_id: database.num_keypoints_for_image(image.image_id)
                         for image in database.read_all_images()}
        pair_ids, geometries = database.read_two_view_geometries()
        inliers = {}
        for pair_id, geometry in zip(pair_ids, geometries):
            matches = np.asarray(geometry.inlier_matches)
            if matches.size:
                inliers[tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))] = matches
    return num_keypoints, inliers
