"""What a run checks before any work, writing nothing: the schema, that matches may be
written, the free space, COLMAP's verification options."""

from __future__ import annotations

import errno
import logging
import os
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap

from .. import _signals
from .connection import (
    DEFAULT_BUSY_TIMEOUT,
    DatabaseNotEmptyError,
    check_database_path,
    reading_connection,
)

logger = logging.getLogger(__name__)

#: The tables a matcher run reads (and COLMAP's verification needs), and the ones it writes.
REQUIRED_TABLES = ("cameras", "images", "keypoints", "descriptors", "matches",
                    "two_view_geometries")


def check_schema(connection: sqlite3.Connection, path: Path) -> None:
    """Refuse, with the fix, what would otherwise reach a C++ abort inside COLMAP."""
    tables = {name for (name,) in connection.execute(
        "SELECT name FROM sqlite_master WHERE type = 'table'")}
    missing = [t for t in REQUIRED_TABLES if t not in tables]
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


#: The columns a matcher run reads, per table (COLMAP's layout since 3.x; the other
#: columns, and those older and newer versions add, are left alone).
REQUIRED_COLUMNS = {"cameras": ("camera_id", "model", "width", "height", "params"),
                    "images": ("image_id", "name", "camera_id"),
                    "keypoints": ("image_id", "rows", "cols", "data"),
                    "descriptors": ("image_id", "rows", "cols", "data"),
                    "matches": ("pair_id", "rows", "cols", "data"),
                    "two_view_geometries": ("pair_id", "rows", "cols", "data", "config")}


def _num_params(model: int) -> int | None:
    """Parameters of COLMAP's camera model ``model``; None if COLMAP has no such model."""
    try:
        model_id = pycolmap.CameraModelId(int(model))
        return len(pycolmap.Camera.create_from_model_id(1, model_id, 1.0, 1, 1).params)
    except (ValueError, TypeError, RuntimeError):
        return None


def check_contents(connection: sqlite3.Connection, path: Path) -> list[str]:
    """Refuse rows COLMAP would not have written, with one line naming the image (or
    camera) and the problem, before pycolmap reads them (a malformed blob can end in a C++
    abort there): the tables' columns, every camera's model, size and parameters, and the
    size of every keypoints and descriptors blob against its rows and cols. Keypoint values
    are checked as they are read (:func:`~.reading.read_feature_set`).

    What COLMAP tolerates is accepted and returned as notes: features of image ids that no
    image has (ignored), images without features (skipped by the reader).
    """
    name = str(path)
    for table, needed in REQUIRED_COLUMNS.items():
        columns = {row[1] for row in connection.execute(f"PRAGMA table_info({table})")}
        missing = [c for c in needed if c not in columns]
        if missing:
            raise ValueError(f"{name!r}: the {table} table lacks the column(s) "
                             f"{', '.join(missing)}: not a COLMAP database layout (extract the "
                             "features again with colmap feature_extractor)")
    first_image = dict(connection.execute(
        "SELECT camera_id, MIN(name) FROM images GROUP BY camera_id"))
    for camera_id, model, width, height, params in connection.execute(
            "SELECT camera_id, model, width, height, params FROM cameras"):
        used_by = (f"camera {camera_id} (of image {first_image[camera_id]!r})"
                   if camera_id in first_image else f"camera {camera_id}")
        count = _num_params(model) if isinstance(model, int) else None
        if count is None:
            raise ValueError(f"{name!r}: {used_by} has an unknown camera model {model!r}")
        if not (isinstance(width, int) and isinstance(height, int) and width > 0
                and height > 0):
            raise ValueError(f"{name!r}: {used_by} has a size of {width!r} x {height!r} "
                             "pixels; width and height must be positive")
        if not isinstance(params, bytes) or len(params) != 8 * count:
            size = len(params) if isinstance(params, bytes) else type(params).__name__
            raise ValueError(f"{name!r}: {used_by} has a parameters blob of {size} bytes; "
                             f"its model has {count} parameters ({8 * count} bytes)")
        values = np.frombuffer(params, np.float64)
        if not np.isfinite(values).all() or values[0] <= 0:
            raise ValueError(f"{name!r}: {used_by} has parameters {values.tolist()}: they "
                             "must be finite, with a positive focal length")
    for table, unit, allowed_cols in (("keypoints", 4, (2, 4, 6)), ("descriptors", 1, None)):
        bad = connection.execute(
            f"SELECT images.name, t.rows, t.cols, length(t.data), typeof(t.data) FROM {table} "
            "AS t JOIN images ON images.image_id = t.image_id WHERE typeof(t.rows) != "
            "'integer' OR typeof(t.cols) != 'integer' OR t.rows < 0 OR t.cols <= 0 OR "
            f"(t.rows > 0 AND (typeof(t.data) != 'blob' OR length(t.data) != t.rows * t.cols "
            f"* {unit})) ORDER BY images.name LIMIT 1").fetchone()
        if bad is None and allowed_cols:
            bad = connection.execute(
                f"SELECT images.name, t.rows, t.cols, length(t.data), typeof(t.data) FROM "
                f"{table} AS t JOIN images ON images.image_id = t.image_id WHERE t.cols NOT "
                f"IN ({', '.join(map(str, allowed_cols))}) ORDER BY images.name LIMIT 1"
            ).fetchone()
        if bad is not None:
            image, rows, cols, size, kind = bad
            what = "float32" if unit == 4 else "byte"
            if allowed_cols and cols not in allowed_cols:
                problem = f"{cols!r} columns (COLMAP writes {allowed_cols})"
            elif isinstance(rows, int) and isinstance(cols, int) and rows >= 0 and cols > 0:
                problem = (f"{rows} x {cols} {what} values ({rows * cols * unit} bytes) but a "
                           f"{kind} of {size} bytes")
            else:
                problem = f"rows {rows!r} and cols {cols!r}"
            raise ValueError(f"{name!r}: image {image!r} has a {table} row of {problem}: "
                             "extract its features again")
    notes = []
    for table in ("keypoints", "descriptors"):
        (dangling,) = connection.execute(
            f"SELECT COUNT(*) FROM {table} WHERE image_id NOT IN "
            "(SELECT image_id FROM images)").fetchone()
        if dangling:
            notes.append(f"{dangling} {table} row(s) of image ids no image has: ignored")
    return notes


def check_writable(database_path: str | os.PathLike, *, overwrite: bool,
                   busy_timeout: float = DEFAULT_BUSY_TIMEOUT, add_images: bool = False) -> Path:
    """Refuse a database that already holds matches unless ``overwrite`` or ``add_images``,
    one we may not write, or one that lacks what COLMAP needs; checked before any work,
    writing nothing. The refusal names --add_images where images are in no match row.

    Returns the database path.
    """
    path = check_database_path(database_path)
    if not os.access(path.parent, os.W_OK) or not os.access(path, os.W_OK):
        raise PermissionError(f"cannot write {str(path)!r} or its folder: check its "
                              "permissions")
    with reading_connection(path, busy_timeout) as connection:
        check_schema(connection, path)
        for note in check_contents(connection, path):
            logger.warning("%s: %s", path, note)
        ((pairs, geometries),) = connection.execute(
            "SELECT (SELECT COUNT(*) FROM matches), "
            "(SELECT COUNT(*) FROM two_view_geometries)").fetchall()
        unmatched = (count_unmatched_images(connection)
                     if (pairs or geometries) and not overwrite else 0)
    if (pairs or geometries) and not overwrite and not add_images:
        hint = (f"; {unmatched} of its images are in no match row: pass --add_images "
                "(options.add_images=True) to match them against the others and keep the "
                "old matches" if unmatched else "")
        raise DatabaseNotEmptyError(
            f"{str(path)!r} already holds matches for {pairs} image pairs and {geometries} "
            "two-view geometries; pass --overwrite (options.overwrite=True) to replace them"
            + hint)
    return path


def count_unmatched_images(connection: sqlite3.Connection) -> int:
    """Images in no row of ``matches`` or ``two_view_geometries`` (add mode's new images).
    COLMAP's pair id is image_id1 * 2147483647 + image_id2."""
    (count,) = connection.execute(
        "WITH pairs AS (SELECT pair_id FROM matches UNION SELECT pair_id FROM "
        "two_view_geometries), ids AS (SELECT pair_id % 2147483647 AS id FROM pairs UNION "
        "SELECT pair_id / 2147483647 FROM pairs) SELECT COUNT(*) FROM images WHERE "
        "image_id NOT IN (SELECT id FROM ids)").fetchone()
    return int(count)


def check_free_space(folder: Path, needed_bytes: int, what: str) -> None:
    """OSError(ENOSPC) with the figures if ``folder``'s file system has too little room."""
    free = shutil.disk_usage(folder).free
    if free < needed_bytes:
        raise OSError(errno.ENOSPC, f"{what} needs about {needed_bytes / 2**20:.0f} MiB in "
                      f"{str(folder)!r}, which has {free / 2**20:.0f} MiB free: free some space "
                      "and run again; nothing was changed")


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
