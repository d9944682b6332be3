"""Database safety: bad input, refusal to overwrite, atomic writes, pair orientation,
two-view geometries written without verification. Real pycolmap databases throughout."""

from __future__ import annotations

import re
import shutil
import sqlite3

import numpy as np
import pycolmap
import pytest

import colmap_multimatch
import colmap_multimatch.database as cdb
from _helpers import (
    SAMPLE_SCENE,
    as_learned_descriptors,
    as_sets,
    assert_track_invariants,
    assert_written_matches_valid,
    exact_options,
    expected_pair_matches,
    make_synthetic_database,
    options,
    read_raw_pairs,
    read_table_dump,
    read_two_view_configs,
    sha256,
    staged_leftovers,
    synthesize,
    verified_pairs,
)
from colmap_multimatch import DatabaseNotEmptyError, FeatureSet, match_database, match_features
from colmap_multimatch.database import read_feature_set, write_matches
from colmap_multimatch.tracks import tracks_to_pair_matches

Config = pycolmap.TwoViewGeometryConfiguration


def message_without(error: BaseException, path) -> str:
    """The error message with the database path removed (so numbers in it don't count)."""
    return str(error).replace(str(path), "<db>")


# --------------------------------------------------------------------------- reading


def test_read_feature_set_matches_the_database(synthetic):
    fs = read_feature_set(synthetic.database_path)
    database = pycolmap.Database.open(str(synthetic.database_path))
    try:
        images = sorted(database.read_all_images(), key=lambda im: im.name)
        assert fs.image_ids.tolist() == [im.image_id for im in images]
        assert fs.image_names == [im.name for im in images]
        assert fs.camera_ids.tolist() == [im.camera_id for im in images]
        assert fs.num_features == database.num_descriptors()
        for k, im in enumerate(images):
            rows = slice(fs.offsets[k], fs.offsets[k + 1])
            keypoints = np.asarray(database.read_keypoints(im.image_id))
            descriptors = np.asarray(database.read_descriptors(im.image_id).data, np.float64)
            assert fs.offsets[k + 1] - fs.offsets[k] == len(keypoints)
            np.testing.assert_allclose(fs.keypoints[rows, :2], keypoints[:, :2], atol=1e-4)
            expected = descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True)
            np.testing.assert_allclose(fs.descriptors[rows], expected, atol=1e-5)
            assert fs.keypoint_index[rows].tolist() == list(range(len(keypoints)))
            assert (fs.image_index[rows] == k).all()
    finally:
        database.close()
    assert fs.skipped_images == []


def _renumbered(source, target):
    """A copy of ``source``'s cameras, images, keypoints and descriptors in which the images
    get their ids in reverse name order (as COLMAP's threaded extraction may number them)."""
    given = pycolmap.Database.open(str(source))
    made = pycolmap.Database.open(str(target))
    try:
        cameras = {c.camera_id: made.write_camera(c, use_camera_id=True)
                   for c in given.read_all_cameras()}
        for image in sorted(given.read_all_images(), key=lambda im: im.name, reverse=True):
            image_id = made.write_image(pycolmap.Image(name=image.name,
                                                       camera_id=cameras[image.camera_id]))
            made.write_keypoints(image_id, np.asarray(given.read_keypoints(image.image_id)))
            made.write_descriptors(image_id, given.read_descriptors(image.image_id))
    finally:
        given.close()
        made.close()
    return target


def _named_matches(path) -> set:
    with pycolmap.Database.open(str(path)) as database:
        names = {im.image_id: im.name for im in database.read_all_images()}
    out = set()
    for (id1, id2), matches in read_raw_pairs(path).items():
        (n1, c1), (n2, c2) = sorted([(names[id1], 0), (names[id2], 1)])
        out |= {(n1, int(m[c1]), n2, int(m[c2])) for m in matches}
    return out


def test_the_matches_do_not_depend_on_how_the_images_are_numbered(box_db, tmp_path):
    """Images are taken in name order, so a database whose images are numbered otherwise
    (COLMAP's threaded extraction numbers them as they finish) gets the same matches: the
    same image and keypoint pairs, whatever their ids (the sample scene's real features)."""
    from colmap_multimatch.evaluate import (
        evaluate_matches,
        label_components,
        measure_track_accuracy,
    )

    other = _renumbered(box_db, tmp_path / "renumbered.db")
    for path in (box_db, other):
        match_database(path, options())
    first, second = _named_matches(box_db), _named_matches(other)
    assert first and first == second
    # The evaluation pairs the written tracks with the features in the same image order.
    # (Figures of the verified matches may differ a little: COLMAP's RANSAC sees a pair's
    # two images in id order, here swapped.)
    truth = pycolmap.Reconstruction(str(SAMPLE_SCENE / "gt_colmap"))
    rows = [evaluate_matches(path, SAMPLE_SCENE / "images", tmp_path / f"sparse{i}", truth,
                             progress=False)[0] for i, path in enumerate((box_db, other))]
    for key in ("raw_precision", "correct_track_ratio", "matches_written", "pairs_written"):
        assert rows[0][key] == rows[1][key], key
    assert rows[1]["correct_track_ratio"] >= 0.9
    # The verified tracks' ratio is that of the components of the inlier matches.
    features = cdb.read_feature_set(box_db)
    num_keypoints, inliers = cdb.read_verified_matches(box_db)
    verified = measure_track_accuracy(
        label_components(num_keypoints, inliers, features.image_ids), features.image_index,
        features.keypoints[:, :2], features.image_names, truth)
    assert rows[0]["verified_correct_track_ratio"] == verified.correct_track_ratio >= 0.9


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("call", [
    lambda p: match_database(p, options()),
    lambda p: read_feature_set(p),
    lambda p: cdb.check_writable(p, overwrite=True),
])
def test_missing_database_is_not_created(tmp_path, call):
    path = tmp_path / "missing" / "nothing.db"
    with pytest.raises(FileNotFoundError) as info:
        call(path)
    assert str(path) in str(info.value)
    assert not path.exists() and not path.parent.exists()
    path = tmp_path / "nothing.db"
    with pytest.raises(FileNotFoundError) as info:
        call(path)
    assert str(path) in str(info.value)
    assert list(tmp_path.iterdir()) == []  # nothing created


def test_directory_instead_of_database(tmp_path):
    with pytest.raises(FileNotFoundError) as info:
        match_database(tmp_path, options())
    assert str(tmp_path) in str(info.value)


def test_not_a_database_file(tmp_path):
    path = tmp_path / "notes.db"
    path.write_text("hello, I am not SQLite\n")
    with pytest.raises(ValueError) as info:
        match_database(path, options())
    assert str(path) in str(info.value)
    assert path.read_text() == "hello, I am not SQLite\n"


def test_database_without_images(tmp_path):
    path = tmp_path / "empty.db"
    pycolmap.Database.open(str(path)).close()
    with pytest.raises(ValueError) as info:
        match_database(path, options())
    assert "no images" in message_without(info.value, path)
    assert not isinstance(info.value, DatabaseNotEmptyError)


def test_database_without_descriptors(tmp_path):
    path = tmp_path / "nodesc.db"
    reconstruction = synthesize(path, num_frames=4)
    database = pycolmap.Database.open(str(path))
    database.clear_matches()
    database.clear_two_view_geometries()
    database.clear_descriptors()
    database.close()
    with pytest.raises(ValueError) as info:
        match_database(path, options())
    message = message_without(info.value, path)
    assert "descriptors" in message
    assert re.search(rf"\b{reconstruction.num_images()}\b", message), message  # what was found
    assert read_raw_pairs(path) == {}


def test_database_with_mixed_descriptor_dimensions(tmp_path):
    path = tmp_path / "mixed.db"
    synthesize(path, num_frames=3)
    database = pycolmap.Database.open(str(path))
    database.clear_matches()
    database.clear_two_view_geometries()
    database.clear_descriptors()
    rng = np.random.default_rng(0)
    for image in database.read_all_images():
        n = database.num_keypoints_for_image(image.image_id)
        dim = 64 if image.image_id == 2 else 128
        database.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(
            pycolmap.FeatureExtractorType.SIFT, rng.integers(0, 256, (n, dim)).astype(np.uint8)))
    database.close()
    for call in (lambda: match_database(path, options()), lambda: read_feature_set(path)):
        with pytest.raises(ValueError) as info:
            call()
        message = message_without(info.value, path)
        assert re.search(r"\b64\b", message) and re.search(r"\b128\b", message), message
    assert read_raw_pairs(path) == {}


def test_learned_descriptors_are_read_as_their_float_rows_and_matched_as_sift_is(tmp_path):
    """ALIKED's (and LoMa's) descriptors are stored as the bytes of float32 rows: read as
    float rows (128-D), not as 512 uint8 values, they match as the same rows stored as SIFT's
    uint8 do."""
    sift = make_synthetic_database(tmp_path / "sift.db", seed=3).database_path
    learned = tmp_path / "aliked.db"
    shutil.copy(sift, learned)
    rows = as_learned_descriptors(learned)
    database = pycolmap.Database.open(str(learned))
    assert np.asarray(database.read_descriptors(1).data).shape[1] == 4 * 128  # as bytes
    database.close()
    features = read_feature_set(learned)
    assert features.descriptors.shape[1] == 128
    for index, image_id in enumerate(features.image_ids):
        start, stop = features.offsets[index], features.offsets[index + 1]
        assert np.allclose(np.asarray(features.descriptors[start:stop]), rows[int(image_id)],
                           atol=1e-6)
    match_database(sift, options())
    match_database(learned, options())
    ours, reference = as_sets(read_raw_pairs(learned)), as_sets(read_raw_pairs(sift))
    same = sum(len(ours.get(pair, set()) & matches) for pair, matches in reference.items())
    total = sum(len(matches) for matches in reference.values())
    assert total > 0 and same >= 0.95 * total
    assert sum(len(matches) for matches in ours.values()) <= 1.05 * total


def test_descriptors_of_two_extractors_are_refused(tmp_path):
    path = make_synthetic_database(tmp_path / "mixed.db", num_frames=3).database_path
    as_learned_descriptors(path, images={2})
    for call in (lambda: match_database(path, options()), lambda: read_feature_set(path)):
        with pytest.raises(ValueError) as info:
            call()
        message = message_without(info.value, path)
        assert "ALIKED_N32" in message and "SIFT" in message, message
    assert read_raw_pairs(path) == {}


@pytest.mark.parametrize("defect", ["no descriptors", "count mismatch"])
def test_images_without_usable_descriptors_are_skipped(tmp_path, defect):
    scene = make_synthetic_database(tmp_path / "skip.db")
    path = scene.database_path
    database = pycolmap.Database.open(str(path))
    kept = {im.image_id: np.asarray(database.read_descriptors(im.image_id).data)
            for im in database.read_all_images()}
    skipped = database.read_image(2)
    database.clear_descriptors()
    for image_id, descriptors in kept.items():
        if image_id == 2:
            if defect == "no descriptors":
                continue
            descriptors = descriptors[:-5]  # 5 fewer descriptors than keypoints
        database.write_descriptors(image_id, pycolmap.FeatureDescriptors(
            pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(descriptors)))
    database.close()

    fs = read_feature_set(path)
    assert fs.skipped_images == [skipped.name] and 2 not in fs.image_ids.tolist()
    summary = match_database(path, exact_options(skip_geometric_verification=True))
    assert summary.num_images == len(kept)
    assert summary.num_images_without_features == 1
    assert summary.images_without_features == [skipped.name]
    raw = assert_written_matches_valid(path)
    assert raw and all(2 not in pair for pair in raw)


def test_one_image_database_makes_no_matches(tmp_path):
    scene = make_synthetic_database(tmp_path / "one.db", num_frames=1)
    summary = match_database(str(scene.database_path), exact_options())  # a str path works
    assert summary.num_images == 1 and summary.num_features > 0
    assert summary.num_tracks == summary.num_pairs_written == summary.num_verified_pairs == 0
    assert read_raw_pairs(scene.database_path) == {}
    assert read_raw_pairs(scene.database_path, "two_view_geometries") == {}
    from colmap_multimatch.mapping import incremental_mapping
    with pytest.raises(ValueError, match="two-view geometries"):
        incremental_mapping(scene.database_path, tmp_path, tmp_path / "sparse", progress=False)


# --------------------------------------------------------------------------- refusal / overwrite


def test_database_with_matches_is_refused(tmp_path):
    path = tmp_path / "synth.db"
    synthesize(path)  # the synthesis writes matches and two-view geometries
    before = read_table_dump(path)
    assert before["matches"] and before["two_view_geometries"]
    with pytest.raises(DatabaseNotEmptyError) as info:
        match_database(path, options())
    assert isinstance(info.value, ValueError)
    assert "--overwrite" in str(info.value)
    assert read_table_dump(path) == before
    assert staged_leftovers(tmp_path) == []
    # Also refused on the library level below match_database.
    with pytest.raises(DatabaseNotEmptyError):
        cdb.check_writable(path, overwrite=False)
    cdb.check_writable(path, overwrite=True)


def test_only_two_view_geometries_also_refused(synthetic):
    path = synthetic.database_path
    database = pycolmap.Database.open(str(path))
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = Config.UNCALIBRATED
    geometry.inlier_matches = np.array([[0, 0]], np.uint32)
    database.write_two_view_geometry(1, 2, geometry)
    database.close()
    with pytest.raises(DatabaseNotEmptyError):
        match_database(path, options())


def test_overwrite_replaces_old_rows(synthetic):
    path = synthetic.database_path
    # Junk: keypoint i of image 1 with keypoint i of image 2, for every i (not real matches).
    counts = {}
    database = pycolmap.Database.open(str(path))
    for image in database.read_all_images():
        counts[image.image_id] = database.num_keypoints_for_image(image.image_id)
    n = min(counts[1], counts[2])
    junk = np.stack([np.arange(n), np.arange(n)], axis=1).astype(np.uint32)
    database.write_matches(1, 2, junk)
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = Config.UNCALIBRATED
    geometry.inlier_matches = junk
    database.write_two_view_geometry(1, 2, geometry)
    # And a junk pair between images that will be matched anyway.
    database.write_matches(3, 5, junk[:3])
    database.close()
    assert len(read_raw_pairs(path)) == 2

    fs = read_feature_set(path)
    labels = match_features(fs, exact_options())
    expected = expected_pair_matches(labels, fs)
    summary = match_database(path, exact_options(overwrite=True,
                                                 skip_geometric_verification=True))
    raw = assert_written_matches_valid(path)
    assert as_sets(raw) == expected
    assert as_sets(read_raw_pairs(path, "two_view_geometries")) == expected
    database = pycolmap.Database.open(str(path))
    try:
        assert database.num_matches() == summary.num_matches_written
        assert database.num_matched_image_pairs() == summary.num_pairs_written == len(expected)
        assert verified_pairs(database) == summary.num_verified_pairs
    finally:
        database.close()
    assert not {(i, i) for i in range(n)} <= as_sets(raw).get((1, 2), set())


# --------------------------------------------------------------------------- atomicity


@pytest.mark.parametrize("prefilled", [False, True], ids=["empty", "overwrite"])
@pytest.mark.parametrize("where, error", [
    ("write_pair", RuntimeError), ("write_pair", KeyboardInterrupt), ("verify", RuntimeError),
    ("verify", KeyboardInterrupt)])
def test_failure_midway_leaves_database_as_it_was(synthetic, monkeypatch, where, error,
                                                  prefilled):
    path = synthetic.database_path
    if prefilled:
        match_database(path, exact_options(skip_geometric_verification=True, min_track_length=3))
        assert read_raw_pairs(path)
    before_dump = read_table_dump(path)
    before_sha = sha256(path)
    calls = []
    if where == "write_pair":
        original = cdb.write_pair

        def failing(*args, **kwargs):
            calls.append(args[1:3])
            if len(calls) > 3:
                raise error("stop after three pairs")
            original(*args, **kwargs)

        monkeypatch.setattr(cdb.staging, "write_pair", failing)
    else:
        def failing(*args, **kwargs):
            calls.append(args)
            raise error("verification fails")

        monkeypatch.setattr(cdb.staging, "verify", failing)

    with pytest.raises(error):
        match_database(path, exact_options(overwrite=prefilled))
    assert len(calls) == (4 if where == "write_pair" else 1)  # it really failed midway
    assert staged_leftovers(path.parent) == []
    assert read_table_dump(path) == before_dump  # content unchanged
    assert sha256(path) == before_sha  # and byte for byte


def test_failure_then_success(synthetic, monkeypatch):
    """After an interrupted run the database is usable and a second run succeeds."""
    path = synthetic.database_path

    def failing(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(cdb.staging, "write_pair", failing)
        with pytest.raises(KeyboardInterrupt):
            match_database(path, exact_options(skip_geometric_verification=True))
    summary = match_database(path, exact_options(skip_geometric_verification=True))
    assert summary.num_pairs_written > 0
    assert len(assert_written_matches_valid(path)) == summary.num_pairs_written
    assert staged_leftovers(path.parent) == []


# --------------------------------------------------------------------------- writing


@pytest.mark.parametrize("prior_focal_length", [False, True])
def test_skip_geometric_verification_writes_tracks_as_geometries(tmp_path, prior_focal_length):
    scene = make_synthetic_database(tmp_path / "s.db", prior_focal_length=prior_focal_length)
    path = scene.database_path
    database = pycolmap.Database.open(str(path))
    assert all(c.has_prior_focal_length == prior_focal_length
               for c in database.read_all_cameras())
    database.close()

    summary = match_database(path, exact_options(skip_geometric_verification=True))
    assert summary.geometric_verification is False
    raw = assert_written_matches_valid(path)
    geometries = read_raw_pairs(path, "two_view_geometries")
    assert raw and set(geometries) == set(raw)
    for pair, matches in raw.items():
        assert np.array_equal(geometries[pair], matches)
    expected = Config.CALIBRATED if prior_focal_length else Config.UNCALIBRATED
    configs = read_two_view_configs(path)
    assert set(configs.values()) == {int(expected)}
    assert int(Config.UNDEFINED) not in configs.values()
    database = pycolmap.Database.open(str(path))
    try:
        for (id1, id2), matches in raw.items():
            geometry = database.read_two_view_geometry(id1, id2)
            assert geometry.config == expected
            assert np.array_equal(np.asarray(geometry.inlier_matches), matches)
        assert summary.num_verified_pairs == verified_pairs(database) == len(raw)
        assert summary.num_inlier_matches == database.num_inlier_matches()
    finally:
        database.close()


def test_skip_verification_calibrated_only_when_both_cameras_have_a_prior(tmp_path):
    scene = make_synthetic_database(tmp_path / "s.db", prior_focal_length=True)
    path = scene.database_path
    database = pycolmap.Database.open(str(path))
    camera = database.read_all_cameras()[0]
    camera.has_prior_focal_length = False
    new_camera = database.write_camera(camera)
    database.close()
    connection = sqlite3.connect(str(path))
    connection.execute("UPDATE images SET camera_id = ? WHERE image_id = 3", (new_camera,))
    connection.commit()
    connection.close()

    match_database(path, exact_options(skip_geometric_verification=True))
    configs = read_two_view_configs(path)
    assert len(configs) == len(read_raw_pairs(path)) > 0
    for pair, config in configs.items():
        expected = Config.UNCALIBRATED if 3 in pair else Config.CALIBRATED
        assert config == int(expected), pair
    assert any(3 in pair for pair in configs) and any(3 not in pair for pair in configs)


def test_write_matches_uses_colmap_pair_orientation(synthetic):
    """A FeatureSet whose image order is the reverse of the ids: every track pair (i1 < i2)
    has id1 > id2, and must be stored as (id2, id1) with the columns swapped."""
    path = synthetic.database_path
    fs = read_feature_set(path)
    order = list(range(fs.num_images))[::-1]
    rows = [slice(fs.offsets[i], fs.offsets[i + 1]) for i in order]
    reverse = FeatureSet.from_arrays(
        [fs.descriptors[r] for r in rows], [fs.keypoints[r] for r in rows],
        image_ids=fs.image_ids[order], camera_ids=fs.camera_ids[order],
        image_names=[fs.image_names[i] for i in order])
    labels = match_features(reverse, exact_options())
    assert_track_invariants(labels, reverse.image_index)
    pm = tracks_to_pair_matches(labels, reverse.image_index, reverse.keypoint_index)
    assert pm.num_pairs > 0
    assert all(reverse.image_ids[i1] > reverse.image_ids[i2] for i1, i2, _ in pm)

    result = write_matches(path, reverse, pm, skip_geometric_verification=True, progress=False)
    assert result.num_pairs_written == pm.num_pairs
    raw = assert_written_matches_valid(path)
    assert as_sets(raw) == expected_pair_matches(labels, reverse)
    assert as_sets(read_raw_pairs(path, "two_view_geometries")) == as_sets(raw)
    # Ground truth: the stored columns really are keypoints of (id1, id2) of one 3D point.
    correct = total = 0
    for (id1, id2), matches in raw.items():
        p1 = synthetic.point_ids[id1][matches[:, 0]]
        p2 = synthetic.point_ids[id2][matches[:, 1]]
        correct += int(((p1 == p2) & (p1 >= 0)).sum())
        total += len(matches)
    assert correct >= 0.95 * total


def test_package_exports():
    assert issubclass(colmap_multimatch.DatabaseNotEmptyError, ValueError)
    for name in colmap_multimatch.__all__:
        assert hasattr(colmap_multimatch, name)


def test_reads_see_what_an_open_writer_has_committed_to_the_wal(synthetic):
    """COLMAP databases are in WAL mode: rows a writer committed but has not checkpointed are
    only in the -wal file. Reads must see them (an immutable connection would not), and must
    not change the database file."""
    import sqlite3
    from pathlib import Path

    path = synthetic.database_path
    writer = sqlite3.connect(str(path))
    try:
        assert writer.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        writer.execute("PRAGMA wal_autocheckpoint = 0")
        first = writer.execute("SELECT image_id FROM images ORDER BY image_id").fetchone()[0]
        writer.execute("UPDATE images SET name = 'renamed.png' WHERE image_id = ?", (first,))
        writer.commit()
        assert Path(f"{path}-wal").stat().st_size > 0
        before = sha256(path)
        assert "renamed.png" in cdb.read_image_names(path)
        assert sha256(path) == before
    finally:
        writer.close()


def test_checkpoint_folds_the_wal_into_the_file(synthetic, tmp_path):
    """After checkpoint() the database file alone (as a rename or copy carries it) holds the
    rows a writer committed to the write-ahead log."""
    import sqlite3
    from pathlib import Path

    path = synthetic.database_path
    writer = sqlite3.connect(str(path))
    try:
        writer.execute("PRAGMA wal_autocheckpoint = 0")
        first = writer.execute("SELECT image_id FROM images ORDER BY image_id").fetchone()[0]
        writer.execute("UPDATE images SET name = 'renamed.png' WHERE image_id = ?", (first,))
        writer.commit()
        copy_before = tmp_path / "before.db"
        shutil.copyfile(path, copy_before)
        cdb.checkpoint(path)
        assert Path(f"{path}-wal").stat().st_size == 0
        copy_after = tmp_path / "after.db"
        shutil.copyfile(path, copy_after)
    finally:
        writer.close()
    assert "renamed.png" not in cdb.read_image_names(copy_before)  # the file alone lacked it
    assert "renamed.png" in cdb.read_image_names(copy_after)


def test_progress_bar_never_opens_the_database_while_pycolmap_writes(monkeypatch):
    """pycolmap links its own SQLite: a second copy (Python's sqlite3) opening and closing
    the file during a pycolmap pipeline releases pycolmap's locks and can reset its WAL
    index (a SIGBUS in geometric verification was measured). The bar only shows time."""
    import sqlite3
    import time

    from colmap_multimatch.background import run_with_progress

    opened = []
    monkeypatch.setattr(sqlite3, "connect", lambda *a, **k: opened.append(a))
    ran = []
    run_with_progress(lambda: (time.sleep(1.2), ran.append(True)), total=3,
                               desc="test", unit="rows", progress=True)
    assert ran == [True] and opened == []
    with pytest.raises(ZeroDivisionError):  # errors of the call reach the caller
        run_with_progress(lambda: 1 / 0, total=1, desc="test", unit="rows")


def test_descriptors_past_the_memory_budget_are_memory_mapped_and_the_file_removed(box_db,
                                                                                    tmp_path):
    from colmap_multimatch.features import UnitRows

    in_memory = read_feature_set(box_db)
    # SIFT's uint8 rows are kept as stored, normalised on use: the float32 unit rows.
    assert isinstance(in_memory.descriptors, UnitRows)
    assert in_memory.descriptors.raw.dtype == np.uint8
    assert not isinstance(in_memory.descriptors.raw, np.memmap)
    unit = np.asarray(in_memory.descriptors)
    assert unit.dtype == np.float32 and unit.shape == in_memory.descriptors.shape
    np.testing.assert_allclose(np.linalg.norm(unit, axis=1), 1.0, atol=1e-5)
    rows = np.array([5, 0, 17])
    np.testing.assert_array_equal(in_memory.descriptors[rows], unit[rows])
    mapped_path = tmp_path / "descriptors.npy"
    budget = in_memory.descriptors.raw.nbytes  # the descriptors take all of it: past half
    mapped = read_feature_set(box_db, memmap_path=mapped_path, max_memory_bytes=budget)
    assert isinstance(mapped.descriptors.raw, np.memmap) and mapped_path.exists()
    np.testing.assert_array_equal(np.asarray(mapped.descriptors), unit)
    np.testing.assert_array_equal(mapped.keypoints, in_memory.keypoints)
    np.testing.assert_array_equal(mapped.normalized_coords, in_memory.normalized_coords)
    # Twice the size: in memory again.
    roomy = read_feature_set(box_db, memmap_path=tmp_path / "unused.npy",
                             max_memory_bytes=4 * budget)
    assert not isinstance(roomy.descriptors.raw, np.memmap)
    assert not (tmp_path / "unused.npy").exists()

    other = tmp_path / "budget.db"
    shutil.copy(box_db, other)
    plain = match_database(box_db, exact_options())
    budgeted = match_database(other, exact_options(max_memory_gb=budget / 2**30))
    assert budgeted.num_matches_written == plain.num_matches_written > 0
    assert read_raw_pairs(other).keys() == read_raw_pairs(box_db).keys()
    assert staged_leftovers(tmp_path) == []
