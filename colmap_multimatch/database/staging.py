"""The private snapshot a run works on, the matches written and verified there, and
their write-back into the user's database in one SQLite transaction."""

from __future__ import annotations

import contextlib
import logging
import os
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .._deprecation import deprecated_aliases
from ..background import run_with_progress
from ..features import FeatureSet
from ..tracks import PairMatches
from .checks import check_free_space
from .connection import (
    DEFAULT_BUSY_TIMEOUT,
    DatabaseChangedError,
    DatabaseNotEmptyError,
    check_database_path,
    connect,
    raise_busy,
    sqlite_uri,
)
from .lock import RunLock

logger = logging.getLogger(__name__)


WRITTEN_TABLES = ("matches", "two_view_geometries")


def fingerprint_images(connection: sqlite3.Connection) -> list[tuple]:
    """What the written matches refer to: every image (id, name, camera) and the shape of
    its keypoints. If it changes while we match, the matches no longer fit."""
    return connection.execute(
        "SELECT images.image_id, images.name, images.camera_id, keypoints.rows, "
        "keypoints.cols FROM images LEFT JOIN keypoints ON keypoints.image_id = "
        "images.image_id ORDER BY images.image_id").fetchall()


def digest_written_rows(connection: sqlite3.Connection, schema: str = "main") -> tuple:
    """What add mode keeps as it was: the count, pair ids and sizes of the rows of
    ``matches`` and ``two_view_geometries`` (and their blobs' lengths). If it changes while
    the new images are matched, another program wrote matches meanwhile."""
    return tuple(connection.execute(
        f"SELECT COUNT(*), TOTAL(pair_id), TOTAL(rows), TOTAL(LENGTH(data)) "
        f"FROM {schema}.{table}").fetchone() for table in WRITTEN_TABLES)


def clear_written_rows(database_path: Path) -> None:
    """Delete every match and two-view geometry of a staged copy (add mode: then only the
    new pairs are written and verified there)."""
    connection = sqlite3.connect(str(database_path), isolation_level=None)
    try:
        # The copy is private and discarded on any failure: no rollback journal needed
        # (a third of the time on a large collection).
        connection.execute("PRAGMA journal_mode = OFF")
        connection.execute("BEGIN")
        for table in WRITTEN_TABLES:
            connection.execute(f"DELETE FROM {table}")
        connection.execute("COMMIT")
    finally:
        connection.close()


@dataclass
class StagedDatabase:
    """A private snapshot of the user's database that pycolmap reads and writes, and the
    write-back of its matches into the original in one SQLite transaction."""

    path: Path
    original: Path
    fingerprint: list
    busy_timeout: float

    def commit(self, *, overwrite: bool, added_to: tuple | None = None) -> None:
        """Replace the original's matches and two-view geometries by the staged copy's, in
        one ``BEGIN IMMEDIATE`` transaction on the original (waiting at most busy_timeout
        for other programs' locks). The original file is never swapped, so other programs'
        connections, links and permissions stay valid; a failure rolls back to the old rows.

        With ``added_to`` (add mode: the :func:`digest_written_rows` of the snapshot) the
        staged rows, the new pairs', are inserted beside the original's, which must still
        be those of the snapshot; no row of the original is changed or deleted.
        """
        original = self.original
        try:
            connection = connect(original, timeout=self.busy_timeout)
        except sqlite3.Error as error:
            raise ValueError(f"cannot open {str(original)!r}: {error}") from error
        try:
            connection.execute("ATTACH DATABASE ? AS staged",
                               (sqlite_uri(self.path.resolve(), mode="ro"),))
            connection.execute("BEGIN IMMEDIATE")
            try:
                if fingerprint_images(connection) != self.fingerprint:
                    raise DatabaseChangedError(
                        f"another program changed the images or keypoints of "
                        f"{str(original)!r} while it was being matched: nothing was written; "
                        "run the matcher again")
                pairs, geometries = connection.execute(
                    "SELECT (SELECT COUNT(*) FROM main.matches), "
                    "(SELECT COUNT(*) FROM main.two_view_geometries)").fetchone()
                if added_to is not None:
                    if digest_written_rows(connection) != added_to:
                        raise DatabaseChangedError(
                            f"another program changed the matches of {str(original)!r} "
                            "while new images were being added: nothing was written; run "
                            "the matcher again")
                elif (pairs or geometries) and not overwrite:
                    raise DatabaseNotEmptyError(
                        f"another program wrote matches for {pairs} image pairs to "
                        f"{str(original)!r} while this run was matching: nothing was "
                        "written; pass --overwrite (options.overwrite=True) to replace them")
                for table in WRITTEN_TABLES:
                    columns = [row[1] for row in connection.execute(
                        f"PRAGMA main.table_info({table})")]
                    staged = {row[1] for row in connection.execute(
                        f"PRAGMA staged.table_info({table})")}
                    common = ", ".join(c for c in columns if c in staged)
                    if added_to is None:
                        connection.execute(f"DELETE FROM main.{table}")
                    connection.execute(f"INSERT INTO main.{table} ({common}) "
                                       f"SELECT {common} FROM staged.{table}")
                connection.execute("COMMIT")
            except BaseException:
                if connection.in_transaction:
                    connection.execute("ROLLBACK")
                raise
        except sqlite3.OperationalError as error:
            raise_busy(error, original, self.busy_timeout)
            raise
        finally:
            connection.close()


@contextlib.contextmanager
def make_staged_copy(database_path: Path, *, busy_timeout: float = DEFAULT_BUSY_TIMEOUT):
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
            source = connect(database_path, timeout=busy_timeout)
            try:
                source.execute("PRAGMA query_only = 1")
                source.execute("BEGIN")
                snapshot = fingerprint_images(source)  # takes the read lock (busy timeout)
                target = sqlite3.connect(str(staged))
                try:
                    source.backup(target)
                finally:
                    target.close()
                source.execute("COMMIT")
            finally:
                source.close()
        except sqlite3.OperationalError as error:
            raise_busy(error, database_path, busy_timeout)
            raise ValueError(f"cannot read {str(database_path)!r}: {error}") from error
        yield StagedDatabase(staged, database_path, snapshot, busy_timeout)


def backup_database(source: Path, target: Path, *,
                    busy_timeout: float = DEFAULT_BUSY_TIMEOUT) -> None:
    """A consistent copy of the database ``source`` at ``target`` by SQLite's backup API,
    honouring other programs' locks and reading through the write-ahead log."""
    connection = connect(Path(source), timeout=busy_timeout)
    try:
        copy = sqlite3.connect(str(target))
        try:
            connection.backup(copy)
        finally:
            copy.close()
    finally:
        connection.close()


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


def write_pair(database, image_id1: int, image_id2: int, matches: np.ndarray,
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

    Writes into ``database_path`` itself: call it on a :func:`make_staged_copy` (as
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
                write_pair(database, id1, id2, matches, geometry)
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


__getattr__ = deprecated_aliases(globals())
