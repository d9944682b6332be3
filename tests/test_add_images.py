"""Add mode: images extracted into a matched database since are matched against it, the old
pairs' rows kept as they are (the sample scene's real images, pycolmap's verification)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys

import numpy as np
import pytest

from _helpers import (
    assert_written_matches_valid,
    copy_database,
    options,
    sha256,
    staged_leftovers,
)
from colmap_multimatch import database as db
from colmap_multimatch import match_database
from colmap_multimatch.benchmarking import hold_out_images, restore_images
from colmap_multimatch.database import DatabaseNotEmptyError
from colmap_multimatch.options import Method
from colmap_multimatch.tracks import label_match_components

#: The sample scene's images held out of the first run, then added.
NEW = ["0004.png", "0009.png"]


def _rows(path, table: str) -> dict[int, tuple]:
    connection = sqlite3.connect(db.sqlite_uri(path, mode="ro"), uri=True)
    try:
        return {row[0]: row for row in connection.execute(f"SELECT * FROM {table}")}
    finally:
        connection.close()


def _ids(path, names) -> set[int]:
    found = {name: image_id for image_id, name in db.read_image_ids_and_names(path)}
    return {found[name] for name in names}


@pytest.fixture(scope="module")
def grown(box_features_db, tmp_path_factory):
    """(database with the NEW images extracted since it was matched, its rows before)."""
    folder = tmp_path_factory.mktemp("grown")
    path = folder / "database.db"
    hold_out_images(box_features_db, path, NEW)
    match_database(path, options())
    restore_images(path, box_features_db, NEW)
    return path


@pytest.fixture
def grown_db(grown, tmp_path):
    return copy_database(grown, tmp_path / "database.db")


@pytest.fixture(scope="module")
def added(grown, tmp_path_factory):
    """The grown database after an add run, and the run's summary."""
    path = copy_database(grown, tmp_path_factory.mktemp("added") / "database.db")
    summary = match_database(path, options(add_images=True))
    return path, summary


def test_the_old_pairs_rows_are_byte_identical(grown, added):
    path, _ = added
    for table in ("matches", "two_view_geometries"):
        before, after = _rows(grown, table), _rows(path, table)
        assert before and set(before) <= set(after)
        assert {pair: after[pair] for pair in before} == before, table


def test_new_pairs_are_written_and_verified(grown, added):
    path, summary = added
    new_ids = _ids(path, NEW)
    old_pairs = set(_rows(grown, "matches"))
    new_rows = {p: r for p, r in _rows(path, "two_view_geometries").items()
                if p not in old_pairs}
    assert summary.num_images_added == len(NEW) and sorted(summary.images_added) == NEW
    assert summary.num_pairs_written == len(new_rows) > 0
    touched = set()
    for pair_id, row in new_rows.items():
        pair = set(divmod(pair_id, 2147483647))
        assert pair & new_ids, "only pairs with a new image are written"
        if row[1] > 0:  # rows: inlier matches
            touched |= pair & new_ids
    assert touched == new_ids, "every new image has a verified pair"
    verified = db.read_verified_image_pairs(path, 15)
    assert any(set(pair) & new_ids for pair in map(tuple, verified))


def test_tracks_are_consistent_over_old_and_new(added):
    path, _ = added
    raw = assert_written_matches_valid(path)
    counts = db.reading.query_without_writing(path, "SELECT image_id, rows FROM keypoints")
    counts = dict(counts)
    ids = sorted(counts)
    offsets = np.r_[0, np.cumsum([counts[i] for i in ids])]
    start = dict(zip(ids, offsets[:-1]))
    first = np.concatenate([start[a] + m[:, 0].astype(np.int64) for (a, _), m in raw.items()])
    second = np.concatenate([start[b] + m[:, 1].astype(np.int64) for (_, b), m in raw.items()])
    labels = label_match_components(first, second, int(offsets[-1]))
    image = np.repeat(np.arange(len(ids)), np.diff(offsets))
    members = labels >= 0
    pairs = np.unique(np.c_[labels[members], image[members]], axis=0)
    assert len(pairs) == members.sum(), "a track holds two features of one image"


def test_add_mode_finds_most_of_what_a_full_run_finds(box_features_db, added, tmp_path):
    """The new images' verified pairs and inliers against a full run on all images."""
    path, _ = added
    full = copy_database(box_features_db, tmp_path / "full.db")
    match_database(full, options())

    def of_new(database):
        new_ids = _ids(database, NEW)
        _, inliers = db.read_verified_matches(database)
        kept = {p: m for p, m in inliers.items() if set(p) & new_ids and len(m) >= 15}
        return len(kept), sum(len(m) for m in kept.values())

    pairs, inliers = of_new(path)
    full_pairs, full_inliers = of_new(full)
    assert pairs >= 0.8 * full_pairs, (pairs, full_pairs)
    assert inliers >= 0.5 * full_inliers, (inliers, full_inliers)


def test_without_the_flag_the_refusal_names_it(grown_db):
    before = sha256(grown_db)
    with pytest.raises(DatabaseNotEmptyError, match="--add_images"):
        match_database(grown_db, options())
    assert sha256(grown_db) == before


def test_a_database_without_new_images_is_left_as_it_is(added, tmp_path):
    path = copy_database(added[0], tmp_path / "database.db")
    before = {table: _rows(path, table) for table in ("matches", "two_view_geometries")}
    summary = match_database(path, options(add_images=True))
    assert summary.num_images_added == 0 and summary.num_pairs_written == 0
    assert {table: _rows(path, table) for table in before} == before
    with pytest.raises(DatabaseNotEmptyError) as refusal:
        match_database(path, options())
    assert "--add_images" not in str(refusal.value)


def test_add_images_on_an_unmatched_database_is_a_full_run(box_db):
    summary = match_database(box_db, options(add_images=True))
    assert summary.num_images_added == 0 and summary.num_verified_pairs > 0


def test_add_images_and_overwrite_are_refused_together(grown_db):
    with pytest.raises(ValueError, match="add_images"):
        match_database(grown_db, options(add_images=True, overwrite=True))


def test_the_game_adds_images_too(grown_db):
    summary = match_database(grown_db, options(add_images=True, method=Method.GAME))
    assert summary.num_images_added == len(NEW) and summary.num_verified_pairs > 0


def test_a_removed_image_gives_a_clear_error(grown_db):
    connection = sqlite3.connect(str(grown_db))
    with connection:
        (image_id,) = connection.execute(
            "SELECT pair_id / 2147483647 FROM matches LIMIT 1").fetchone()
        for table in ("keypoints", "descriptors", "images"):
            connection.execute(f"DELETE FROM {table} WHERE image_id = ?", (image_id,))
    connection.close()
    before = sha256(grown_db)
    with pytest.raises(ValueError, match="no longer holds"):
        match_database(grown_db, options(add_images=True))
    assert sha256(grown_db) == before and staged_leftovers(grown_db.parent) == []


def test_re_extracted_keypoints_give_a_clear_error(grown_db):
    connection = sqlite3.connect(str(grown_db))
    with connection:
        (image_id,) = connection.execute(
            "SELECT pair_id / 2147483647 FROM matches WHERE rows > 0 LIMIT 1").fetchone()
        for table in ("keypoints", "descriptors"):
            rows, cols, data = connection.execute(
                f"SELECT rows, cols, data FROM {table} WHERE image_id = ?", (image_id,)).fetchone()
            keep = 10
            width = len(data) // rows
            connection.execute(f"UPDATE {table} SET rows = ?, data = ? WHERE image_id = ?",
                               (keep, data[:keep * width], image_id))
    connection.close()
    with pytest.raises(ValueError, match="extracted again"):
        match_database(grown_db, options(add_images=True))


def test_a_kill_during_an_add_run_leaves_the_database_as_before(grown_db):
    before = sha256(grown_db)
    child = subprocess.Popen(
        [sys.executable, "-m", "colmap_multimatch", "--log_level", "info", "matcher",
         "--database_path", str(grown_db), "--no_progress", "--add_images"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in child.stderr:
        seen.append(line)
        if "stage: verification" in line:
            break
    assert any("stage: verification" in line for line in seen), "".join(seen)[-2000:]
    child.kill()
    child.communicate(timeout=60)
    assert sha256(grown_db) == before
    summary = match_database(grown_db, options(add_images=True))  # and it runs again
    assert summary.num_images_added == len(NEW)
    assert staged_leftovers(grown_db.parent) == []


# --------------------------------------------------------------------------- reconstruct


def test_reconstruct_on_a_folder_that_gained_images(box_scene, tmp_path):
    """Old features reused, the new extracted and matched in add mode, the model continued:
    every old image stays registered, the new are registered, sparse/ replaced."""
    import shutil

    import pycolmap

    from colmap_multimatch.reconstruct import reconstruct

    images = tmp_path / "images"
    images.mkdir()
    for path in sorted((box_scene / "images").iterdir()):
        if path.name not in NEW:
            shutil.copy(path, images / path.name)
    workspace = tmp_path / "workspace"
    first = reconstruct(images, workspace, options=options())
    old_model = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    old_registered = {old_model.images[i].name for i in old_model.reg_image_ids()}
    assert len(old_registered) == 8 and first.added == []
    old_pairs = _rows(workspace / "database.db", "matches")
    for name in NEW:
        shutil.copy(box_scene / "images" / name, images / name)

    report = reconstruct(images, workspace, options=options())
    assert report.added == NEW
    assert any(entry.startswith("features of 8 images") for entry in report.reused)
    assert "matches of the old image pairs" in report.reused
    assert report.match["num_images_added"] == len(NEW)
    rows = _rows(workspace / "database.db", "matches")
    assert {pair: rows[pair] for pair in old_pairs} == old_pairs
    model = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    registered = {model.images[i].name for i in model.reg_image_ids()}
    assert old_registered <= registered and set(NEW) <= registered
    assert staged_leftovers(workspace) == []

    again = reconstruct(images, workspace, options=options())  # nothing new: all reused
    assert again.added == [] and "matches" in again.reused
