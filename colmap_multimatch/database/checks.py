"""What a run checks before any work, writing nothing: the schema, that matches may be
written, the free space, COLMAP's verification options."""

from __future__ import annotations

import errno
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
    with reading_connection(path, busy_timeout) as connection:
        check_schema(connection, path)
        ((pairs, geometries),) = connection.execute(
            "SELECT (SELECT COUNT(*) FROM matches), "
            "(SELECT COUNT(*) FROM two_view_geometries)").fetchall()
    if (pairs or geometries) and not overwrite:
        raise DatabaseNotEmptyError(
            f"{str(path)!r} already holds matches for {pairs} image pairs and {geometries} "
            "two-view geometries; pass --overwrite (options.overwrite=True) to replace them")
    return path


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
