"""The synthetic collection generator (issue 11): real-capture layout and exact ground truth,
and our matcher scored against it, with real pycolmap databases."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from _helpers import options
from colmap_multimatch import match_database
from colmap_multimatch.database import read_raw_matches, read_verified_matches
from colmap_multimatch.synthetic import (
    load_point_ids,
    measure_match_precision_recall,
    measure_pair_recall,
    measure_track_correctness,
    synthesize_collection,
)


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synthetic")
    return synthesize_collection(folder / "database.db", num_images=24, features_per_image=1500,
                                 images_per_scene=12, seed=3)


def test_each_point_is_seen_by_a_handful_of_neighboring_views(collection):
    ids = np.concatenate([v[v >= 0] for v in collection.point_ids.values()])
    _, views = np.unique(ids, return_counts=True)
    assert 3 <= views.mean() <= 9  # as in real captures, not all points in all images
    assert views.max() < 12  # no point in every image of its 12-image scene
    per_image = [len(v) for v in collection.point_ids.values()]
    assert abs(np.mean(per_image) - 1500) < 150
    clutter = np.mean(np.concatenate(list(collection.point_ids.values())) < 0)
    assert 0.1 < clutter < 0.2


def test_ground_truth_files_describe_the_database(collection):
    model = pycolmap.Reconstruction(str(collection.ground_truth_path))
    database = pycolmap.Database.open(str(collection.database_path))
    try:
        names = {image.name for image in database.read_all_images()}
        for image in database.read_all_images():
            assert database.num_keypoints_for_image(image.image_id) == len(
                collection.point_ids[image.image_id])
    finally:
        database.close()
    assert {image.name for image in model.images.values()} == names
    assert len({name.split("/")[0] for name in names}) == 2
    stored = load_point_ids(collection.database_path.parent)
    assert all(np.array_equal(stored[i], v) for i, v in collection.point_ids.items())


def test_repeated_structure_is_there(collection, tmp_path):
    """Some distinct 3D points share a base descriptor: descriptors alone confuse them."""
    from colmap_multimatch.database import read_feature_set

    features = read_feature_set(collection.database_path)
    truth = np.concatenate([collection.point_ids[int(i)] for i in features.image_ids])
    first = features.image_index == 0
    d, t = features.descriptors[first], truth[first]
    keep = t >= 0
    d, t = d[keep], t[keep]
    gram = d @ d.T
    np.fill_diagonal(gram, -1)
    nearest = gram.argmax(axis=1)
    close = gram.max(axis=1) > 0.85  # random SIFT-like pairs sit near 0.6
    assert close.mean() > 0.02  # near-copies of other points exist
    assert (t[nearest][close] != t[close]).all()  # and they are other points


def test_the_matcher_scored_against_the_ground_truth(collection, tmp_path):
    import shutil

    database = tmp_path / "database.db"
    shutil.copyfile(collection.database_path, database)
    summary = match_database(database, options())
    assert summary.num_verified_pairs > 0
    precision, recall, written = measure_match_precision_recall(collection.point_ids,
                                                                read_raw_matches(database))
    assert written == summary.num_matches_written
    assert precision >= 0.95 and recall >= 0.5, (precision, recall)
    _, inliers = read_verified_matches(database)
    scene = {}
    db = pycolmap.Database.open(str(database))
    try:
        for image in db.read_all_images():
            scene[image.image_id] = image.name.split("/")[0]
    finally:
        db.close()
    assert all(scene[a] == scene[b] for a, b in inliers)  # no pair joins two scenes



def _matched_with(collection, folder, **merging):
    """(precision, recall, summary) of match_database on a copy of the collection with
    these TrackMergingOptions changed."""
    import shutil
    from dataclasses import replace

    database = folder / ("_".join(f"{k}_{v}" for k, v in merging.items()) + ".db")
    shutil.copyfile(collection.database_path, database)
    opts = options()
    summary = match_database(database, replace(opts, merging=replace(opts.merging,
                                                                     **merging)))
    precision, recall, _ = measure_match_precision_recall(collection.point_ids,
                                                          read_raw_matches(database))
    return precision, recall, summary


def test_track_merging_joins_split_points_without_losing_precision(collection, tmp_path):
    """Merging the tracks that a k-NN edge within a geometry links (the default) finds more
    of the true correspondences than the tracks alone, as precisely."""
    p_off, r_off, off = _matched_with(collection, tmp_path, enabled=False)
    p_on, r_on, on = _matched_with(collection, tmp_path, enabled=True)
    assert on.num_tracks < off.num_tracks  # tracks were joined
    assert r_on > r_off and p_on >= min(p_off, 0.99) - 0.002, (p_off, r_off, p_on, r_on)


def test_track_merging_takes_features_in_no_track_in_without_new_tracks(collection,
                                                                       tmp_path):
    """TrackMerging.singletons (the default): a feature in no track joins a track by
    merging's k-NN edge test; more features in tracks and more true correspondences, as
    precisely, and no new track (two features alone never make one)."""
    p_off, r_off, off = _matched_with(collection, tmp_path, singletons=False)
    p_on, r_on, on = _matched_with(collection, tmp_path, singletons=True)
    assert on.num_features_in_tracks > off.num_features_in_tracks
    assert on.num_tracks <= off.num_tracks
    assert r_on > r_off and p_on >= min(p_off, 0.99) - 0.002, (p_off, r_off, p_on, r_on)


def test_precision_recall_definition_on_a_hand_made_case():
    ids = {1: np.array([0, 1, 2, -1]), 2: np.array([1, 0, 5, 2]), 3: np.array([7, 8, 9, 0])}
    # Correspondences: point 0 in images 1, 2, 3 (3 pairs), 1 in 1-2, 2 in 1-2: 5 in all.
    matches = {(1, 2): np.array([[0, 1], [1, 0], [3, 2]]), (1, 3): np.array([[0, 3]])}
    precision, recall, total = measure_match_precision_recall(ids, matches)
    assert total == 4 and precision == 3 / 4 and recall == 3 / 5


def test_track_correctness_on_a_hand_made_case():
    ids = {1: np.array([0, 1, 2, -1]), 2: np.array([1, 0, 5, 2]), 3: np.array([7, 8, 9, 0])}
    # Tracks: {1:0, 2:1, 3:3} all point 0 (right); {1:1, 2:0} point 1 (right); {1:2, 2:2}
    # points 2 and 5 (wrong link); {1:3, 3:0} clutter and point 7 (wrong link).
    matches = {(1, 2): np.array([[0, 1], [1, 0], [2, 2]]), (2, 3): np.array([[1, 3]]),
               (1, 3): np.array([[3, 0]])}
    ratio, wrong, tracks = measure_track_correctness(ids, matches)
    assert (ratio, wrong, tracks) == (2 / 4, 2 / 5, 4)
    assert measure_track_correctness(ids, {}) == (0.0, 0.0, 0)


def test_repeated_structure_along_the_wall(tmp_path):
    """With repeated_spacing, each copy stands a whole number of spacings along the wall
    (x) from a point with the same descriptor, at its height and depth."""
    folder = tmp_path / "wall"
    collection = synthesize_collection(folder / "database.db", num_images=6,
                                       features_per_image=400, images_per_scene=6, seed=1,
                                       repeated_share=0.5, repeated_spacing=1.5)
    assert collection.num_images == 6
    from colmap_multimatch.database import read_feature_set

    features = read_feature_set(collection.database_path)
    truth = np.concatenate([collection.point_ids[int(i)] for i in features.image_ids])
    first = (features.image_index == 0) & (truth >= 0)
    d, xy = features.descriptors[first], features.keypoints[first, :2]
    gram = d @ d.T
    np.fill_diagonal(gram, -1)
    copies = np.argwhere(gram > 0.85)  # random SIFT-like pairs sit near 0.6
    assert len(copies) > 10
    dx, dy = (xy[copies[:, 0]] - xy[copies[:, 1]]).T
    # Same height and depth: the copy lies on the same image row, a multiple of the
    # spacing's 1.5 / 10 * focal pixels away (within the relief's depth change and noise).
    assert np.median(np.abs(dy)) < 0.1 * np.median(np.abs(dx))


def test_pair_recall_counts_the_pairs_that_share_enough_points():
    ids = {1: np.array([0, 1, 2, -1]), 2: np.array([1, 0, 5, 2]), 3: np.array([7, 8, 9, 0])}
    # Shared points: 1-2 three (0, 1, 2), 1-3 one, 2-3 one.
    assert measure_pair_recall(ids, [(2, 1)], min_shared=3) == (1.0, 1)
    assert measure_pair_recall(ids, [(1, 3)], min_shared=3) == (0.0, 1)
    assert measure_pair_recall(ids, [(1, 3), (3, 2)], min_shared=1) == (2 / 3, 3)


def test_an_existing_database_is_not_overwritten(collection):
    with pytest.raises(FileExistsError):
        synthesize_collection(collection.database_path, num_images=4)
