"""Everything that touches a COLMAP database: reading features, writing matches.

The user's database is never left half-written. The original is only ever read through an
immutable SQLite connection (which writes nothing, not even the header's change counter);
everything else, pycolmap's reading included, happens on a staged copy beside it (matches
written in one transaction, then COLMAP's own geometric verification). Only when all has
succeeded does the copy atomically replace the original (``os.replace``). An exception or
Ctrl-C at any point before that leaves the original byte-for-byte as it was and removes
the copy.
"""

from __future__ import annotations

import contextlib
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

from .features import FeatureSet, keypoints_from_colmap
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


def read_feature_set(database_path: str | os.PathLike, *, label: str | os.PathLike | None = None
                     ) -> FeatureSet:
    """All keypoints and descriptors of a COLMAP database.

    ``label`` names the database in messages (the user's path when reading a staged copy).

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
    with open_database(database_path) as database:
        images = sorted(database.read_all_images(), key=lambda image: image.image_id)
        if not images:
            raise ValueError(f"the database {name!r} holds no images: "
                             "run feature extraction first (colmap feature_extractor)")
        cameras = {camera.camera_id: camera for camera in database.read_all_cameras()}
        kept, descriptors, keypoints, skipped = [], [], [], []
        for image in images:
            reason = None
            if not database.exists_descriptors(image.image_id):
                reason = "no descriptors"
            elif not database.exists_keypoints(image.image_id):
                reason = "no keypoints"
            if reason is None:
                image_descriptors = np.asarray(database.read_descriptors(image.image_id).data)
                image_keypoints = np.asarray(database.read_keypoints(image.image_id))
                if image_descriptors.shape[0] == 0:
                    reason = "no descriptors"
                elif image_keypoints.shape[0] != image_descriptors.shape[0]:
                    reason = (f"{image_keypoints.shape[0]} keypoints but "
                              f"{image_descriptors.shape[0]} descriptors")
            if reason is not None:
                logger.warning("skipping image %r: %s", image.name, reason)
                skipped.append(image.name)
                continue
            kept.append(image)
            descriptors.append(image_descriptors)
            keypoints.append(keypoints_from_colmap(image_keypoints))
    if not kept:
        raise ValueError(f"none of the {len(images)} images in {name!r} has "
                         "descriptors: run feature extraction first (colmap feature_extractor)")
    dims: dict[int, list[str]] = {}
    for image, d in zip(kept, descriptors):
        dims.setdefault(int(d.shape[1]), []).append(image.name)
    if len(dims) > 1:
        found = "; ".join(f"{dim}-D in {len(names)} images (e.g. {names[0]!r})"
                          for dim, names in sorted(dims.items()))
        raise ValueError(f"descriptors of mixed dimensions in {name!r}: {found}")
    normalized, focal_lengths = [], []
    for image, image_keypoints in zip(kept, keypoints):
        camera = cameras.get(image.camera_id)
        if camera is None:
            normalized.append(image_keypoints[:, :2].astype(np.float64))
            focal_lengths.append(1.0)
        else:
            normalized.append(np.asarray(camera.cam_from_img(
                image_keypoints[:, :2].astype(np.float64)), dtype=np.float64))
            focal_lengths.append(float(camera.mean_focal_length()))
    return FeatureSet.from_arrays(
        descriptors, keypoints,
        image_ids=[image.image_id for image in kept],
        camera_ids=[image.camera_id for image in kept],
        image_names=[image.name for image in kept],
        skipped_images=skipped,
        normalized_coords_per_image=normalized,
        focal_lengths=focal_lengths,
    )


def _query_without_writing(database_path: str | os.PathLike, sql: str) -> list[tuple]:
    """Rows of one query on a database, through an immutable connection that writes nothing
    (pycolmap.Database.open would bump the file header; a plain SQLite reader, -shm files).

    COLMAP databases are in WAL mode: while a writer has not checkpointed (a pipeline that
    just returned, COLMAP's GUI holding the file open) committed pages are only in the -wal
    file, which an immutable connection ignores, reading a stale or torn file. Then a plain
    read-only connection reads through the WAL; it may add a -shm file, never touches the
    database file itself.
    """
    path = check_database_path(database_path)
    wal = Path(f"{path}-wal")
    mode = "mode=ro" if wal.exists() and wal.stat().st_size > 0 else "mode=ro&immutable=1"
    try:
        connection = sqlite3.connect(f"file:{path.resolve()}?{mode}", uri=True, timeout=10)
        try:
            return connection.execute(sql).fetchall()
        finally:
            connection.close()
    except sqlite3.Error as error:
        raise ValueError(f"{str(path)!r} is not a COLMAP database: {error}") from error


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


def check_writable(database_path: str | os.PathLike, *, overwrite: bool) -> Path:
    """Refuse a database that already holds matches unless ``overwrite``; checked before work.

    Returns the database path. Reads the database without writing to it.
    """
    path = check_database_path(database_path)
    if not os.access(path.parent, os.W_OK) or not os.access(path, os.W_OK):
        raise PermissionError(f"cannot write {str(path)!r} or its folder")
    for suffix in ("-wal", "-journal"):
        sidecar = path.with_name(path.name + suffix)
        if sidecar.exists() and sidecar.stat().st_size > 0:
            raise RuntimeError(f"{str(sidecar)!r} exists: another program has the database "
                               "open, or crashed while writing it; close it (or open and close "
                               "the database once with colmap) and try again")
    pairs, geometries = existing_matches(path)
    if (pairs or geometries) and not overwrite:
        raise DatabaseNotEmptyError(
            f"{str(path)!r} already holds matches for {pairs} image pairs and {geometries} "
            "two-view geometries; pass --overwrite (options.overwrite=True) to replace them")
    return path


@contextlib.contextmanager
def staged_copy(database_path: Path):
    """A private copy of the database that replaces the original only on success."""
    database_path = Path(database_path)
    staged = database_path.with_name(f".{database_path.name}.multimatch-{os.getpid()}.tmp")
    remove_database_files(staged)
    try:
        # A plain file copy: check_writable made sure no write-ahead log is pending, and an
        # SQLite connection to the original would leave -shm/-wal files beside it.
        shutil.copyfile(database_path, staged)
        yield staged
        checkpoint(staged)
        try:
            os.chmod(staged, database_path.stat().st_mode & 0o7777)
        except OSError:
            pass
        os.replace(staged, database_path)
        remove_database_files(staged)
    except BaseException:
        remove_database_files(staged)
        raise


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
                geometry: "pycolmap.TwoViewGeometry | None") -> None:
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
                  verification_options: "pycolmap.TwoViewGeometryOptions | None" = None,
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


def count_verified_pairs(database: "pycolmap.Database") -> int:
    """Image pairs whose two-view geometry has inlier matches.

    (``Database.num_verified_image_pairs`` counts every row, also the pairs that failed
    verification and hold none.)
    """
    return sum(1 for geometry in database.read_two_view_geometries()[1]
               if len(geometry.inlier_matches))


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

    errors: list[BaseException] = []

    def run() -> None:
        try:
            function()
        except BaseException as error:  # re-raised in the caller's thread
            errors.append(error)

    worker = threading.Thread(target=run, daemon=True)
    bar = tqdm(total=None, desc=f"{desc} ({total} {unit})", disable=not progress, leave=False,
               bar_format="{desc}: {elapsed}")
    worker.start()
    while worker.is_alive():
        worker.join(timeout=0.5)
        bar.refresh()
    bar.close()
    if errors:
        raise errors[0]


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
    run_with_progress(
        lambda: pycolmap.geometric_verification(
            str(database_path), verifier_options=verifier_options,
            pairing_options=pycolmap.ExistingMatchedPairingOptions(),
            two_view_geometry_options=two_view_options),
        total=num_pairs, desc="geometric verification", unit="image pairs", progress=progress)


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
