"""Property-based tests (hypothesis): what users' databases may hold.

- random valid databases (cameras, images, keypoints and descriptors of random sizes and
  types) match without error and keep the track invariants;
- random corruptions of a valid database are refused by the command line with exit 1 and
  one line, the file byte-identical and nothing left beside it;
- random file names from the characters a file system allows work end to end.

CI runs a fixed seed and a small budget (the ``ci`` profile, printed in the session
header); ``HYPOTHESIS_PROFILE=long python -m pytest tests/test_properties.py`` runs many
more cases.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from _helpers import (
    HYPOTHESIS_SEED,
    assert_written_matches_valid,
    copy_database,
    exact_options,
    keypoint_counts,
    make_synthetic_database,
    sha256,
)
from colmap_multimatch import match_database
from colmap_multimatch.cli import main
from colmap_multimatch.evaluate import measure_track_consistency

SUPPRESS = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]

CAMERA_MODELS = [pycolmap.CameraModelId.SIMPLE_PINHOLE, pycolmap.CameraModelId.PINHOLE,
                 pycolmap.CameraModelId.SIMPLE_RADIAL, pycolmap.CameraModelId.RADIAL,
                 pycolmap.CameraModelId.OPENCV]


@st.composite
def databases(draw):
    """A random valid COLMAP database's contents: cameras, and images that see some of a
    few shared points (plus clutter), with keypoints of 2, 4 or 6 columns and SIFT (uint8)
    or learned (float32) descriptors of one dimension."""
    learned = draw(st.booleans())
    dim = draw(st.sampled_from([32, 64, 128]))
    num_points = draw(st.integers(0, 60))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    cameras = [(draw(st.sampled_from(CAMERA_MODELS)), draw(st.integers(32, 1200)),
                draw(st.integers(32, 1200)), draw(st.floats(20.0, 3000.0)))
               for _ in range(draw(st.integers(1, 3)))]
    images = []
    for _ in range(draw(st.integers(1, 5))):
        camera = draw(st.integers(0, len(cameras) - 1))
        seen = int(draw(st.integers(0, num_points)))
        clutter = int(draw(st.integers(0, 30)))
        cols = draw(st.sampled_from([2, 4, 6]))
        images.append((camera, seen, clutter, cols))
    return {"learned": learned, "dim": dim, "num_points": num_points, "cameras": cameras,
            "images": images, "rng": rng}


def write_database(path: Path, spec: dict) -> None:
    rng = spec["rng"]
    base = rng.random((max(spec["num_points"], 1), spec["dim"])).astype(np.float32)
    database = pycolmap.Database.open(str(path))
    try:
        camera_ids = []
        for model, width, height, focal in spec["cameras"]:
            camera = pycolmap.Camera.create_from_model_id(1, model, focal, width, height)
            camera_ids.append(database.write_camera(camera))
        for k, (camera, seen, clutter, cols) in enumerate(spec["images"]):
            _, width, height, _ = spec["cameras"][camera]
            image_id = database.write_image(pycolmap.Image(name=f"img{k}.jpg",
                                                           camera_id=camera_ids[camera]))
            points = rng.permutation(spec["num_points"])[:seen]
            rows = np.vstack([base[points] + rng.normal(0, 0.02, (seen, spec["dim"])),
                              rng.random((clutter, spec["dim"]))]).astype(np.float32)
            keypoints = np.zeros((len(rows), cols), np.float32)
            keypoints[:, 0] = rng.uniform(0, width, len(rows))
            keypoints[:, 1] = rng.uniform(0, height, len(rows))
            if cols >= 4:
                keypoints[:, 2:] = rng.uniform(0.5, 4.0, (len(rows), cols - 2))
            database.write_keypoints(image_id, keypoints)
            if spec["learned"]:
                rows /= np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)
                descriptors = pycolmap.FeatureDescriptors.from_float(
                    pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.ALIKED_N32,
                                                     np.ascontiguousarray(rows)))
            else:
                descriptors = pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT,
                    np.ascontiguousarray(np.clip(rows * 255, 0, 255).astype(np.uint8)))
            database.write_descriptors(image_id, descriptors)
    finally:
        database.close()


@seed(HYPOTHESIS_SEED)
@settings(suppress_health_check=SUPPRESS)
@given(spec=databases())
def test_random_valid_databases_match_and_keep_the_track_invariants(spec, tmp_path_factory):
    folder = tmp_path_factory.mktemp("valid")
    path = folder / "database.db"
    write_database(path, spec)
    with_features = sum(1 for _, seen, clutter, _ in spec["images"] if seen + clutter)
    try:
        summary = match_database(path, exact_options())
    except ValueError as error:  # only when no image has a feature, said so
        assert with_features == 0, error
        assert "descriptors" in str(error)
        return
    assert with_features >= 1
    assert sorted(os.listdir(folder)) == ["database.db"]  # nothing left beside it
    raw = assert_written_matches_valid(path)
    consistency = measure_track_consistency(keypoint_counts(path), raw)
    assert consistency.num_conflicted_tracks == 0  # one feature per image per track
    assert summary.num_pairs_written == len(raw)


@pytest.fixture(scope="module")
def valid_database(tmp_path_factory) -> Path:
    return make_synthetic_database(tmp_path_factory.mktemp("valid") / "valid.db",
                                   num_frames=3, num_points3D=60).database_path


def _set_blob(connection, table, image_id, transform):
    (data,) = connection.execute(f"SELECT data FROM {table} WHERE image_id = ?",
                                 (image_id,)).fetchone()
    connection.execute(f"UPDATE {table} SET data = ? WHERE image_id = ?",
                       (transform(bytes(data)), image_id))


def _nan_keypoint(value):
    def transform(data):
        keypoints = np.frombuffer(data, np.float32).copy()
        keypoints[1] = value
        return keypoints.tobytes()
    return transform


#: One corruption each: what it does to a valid database (by SQL, as a broken script would).
CORRUPTIONS = {
    "truncated keypoints": lambda c, i, n: _set_blob(c, "keypoints", i, lambda d: d[:-n]),
    "oversized keypoints": lambda c, i, n: _set_blob(c, "keypoints", i,
                                                    lambda d: d + b"\0" * (4 * n)),
    "truncated descriptors": lambda c, i, n: _set_blob(c, "descriptors", i,
                                                      lambda d: d[:-n]),
    "oversized descriptors": lambda c, i, n: _set_blob(c, "descriptors", i,
                                                      lambda d: d + b"\0" * n),
    "keypoint cols": lambda c, i, n: c.execute(
        "UPDATE keypoints SET cols = 3, rows = rows * cols / 3 WHERE image_id = ?", (i,)),
    "descriptor dimension": lambda c, i, n: c.execute(
        "UPDATE descriptors SET cols = cols / 2, data = substr(data, 1, rows * cols / 2) "
        "WHERE image_id = ?", (i,)),
    "NaN keypoint": lambda c, i, n: _set_blob(c, "keypoints", i, _nan_keypoint(np.nan)),
    "infinite keypoint": lambda c, i, n: _set_blob(c, "keypoints", i, _nan_keypoint(np.inf)),
    "keypoint outside the image": lambda c, i, n: _set_blob(c, "keypoints", i,
                                                           _nan_keypoint(1e6)),
    "dangling camera": lambda c, i, n: c.execute(
        "UPDATE images SET camera_id = 999 WHERE image_id = ?", (i,)),
    "camera parameters": lambda c, i, n: c.execute(
        "UPDATE cameras SET params = substr(params, 1, 8)"),
    "negative focal length": lambda c, i, n: c.execute(
        "UPDATE cameras SET params = ?", (np.array([-100.0, 320, 240, 0]).tobytes(),)),
    "zero image size": lambda c, i, n: c.execute("UPDATE cameras SET width = 0"),
    "unknown camera model": lambda c, i, n: c.execute("UPDATE cameras SET model = 99"),
    "dropped table": lambda c, i, n: c.execute("DROP TABLE descriptors"),
    "dropped column": lambda c, i, n: c.execute("ALTER TABLE cameras DROP COLUMN params"),
}


#: What the one line names, beyond the image (the corruptions of one image's rows).
NAMED = {"dangling camera": "camera", "camera parameters": "camera 1",
         "negative focal length": "camera 1", "zero image size": "camera 1",
         "unknown camera model": "camera 1", "dropped table": "descriptors",
         "dropped column": "params"}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
@seed(HYPOTHESIS_SEED)
@settings(suppress_health_check=SUPPRESS, max_examples=max(2, settings().max_examples // 4))
@given(image=st.integers(1, 3), size=st.integers(1, 40))
def test_corrupted_databases_are_refused_in_one_line_and_left_as_they_were(
        valid_database, tmp_path_factory, capsys, kind, image, size):
    folder = tmp_path_factory.mktemp("corrupt")
    path = copy_database(valid_database, folder / "database.db")
    connection = sqlite3.connect(path)
    (name,) = connection.execute("SELECT name FROM images WHERE image_id = ?",
                                 (image,)).fetchone()
    CORRUPTIONS[kind](connection, image, size)
    connection.commit()
    connection.close()
    before = sha256(path)
    capsys.readouterr()
    status = main(["matcher", "--database_path", str(path), "--no_progress",
                   "--Neighbors.backend", "exact"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 1, (kind, err)
    assert err and err[-1].startswith("colmap-multimatch matcher: error: "), err
    assert NAMED.get(kind, repr(name)) in err[-1], err[-1]  # the image (or what) is named
    assert not any("Traceback" in line for line in err)
    assert sha256(path) == before, kind
    assert sorted(os.listdir(folder)) == ["database.db"], kind


def test_features_of_images_that_do_not_exist_are_ignored_and_said(valid_database, tmp_path,
                                                                   caplog):
    path = copy_database(valid_database, tmp_path / "database.db")
    connection = sqlite3.connect(path)
    connection.execute("INSERT INTO keypoints SELECT 77, rows, cols, data FROM keypoints "
                       "WHERE image_id = 1")
    connection.commit()
    connection.close()
    with caplog.at_level("WARNING", logger="colmap_multimatch"):
        summary = match_database(path, exact_options())
    assert summary.num_verified_pairs > 0
    assert "1 keypoints row(s) of image ids no image has: ignored" in caplog.text


#: Characters of file names: any but "/" and NUL (and lone surrogates, which no file
#: system encoding round-trips).
NAME_CHARACTERS = st.characters(blacklist_categories=("Cs",), blacklist_characters="/\0")


@seed(HYPOTHESIS_SEED)
@settings(suppress_health_check=SUPPRESS)
@given(name=st.text(NAME_CHARACTERS, min_size=1, max_size=60).filter(
    lambda s: s not in (".", "..") and len(os.fsencode(s)) <= 240))
def test_random_file_names_work_end_to_end(valid_database, tmp_path_factory, name):
    folder = tmp_path_factory.mktemp("names")
    path = folder / name
    shutil.copyfile(valid_database, path)
    summary = match_database(path, exact_options())
    assert summary.num_verified_pairs > 0
    assert os.listdir(folder) == [name]
