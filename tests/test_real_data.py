"""One cheap run on real third-party data from ../shared/datasets (skipped when absent):
templeSparseRing, 16 small images, wide baseline, weak texture. The matcher's tracks are
checked against the ground-truth cameras (epipolar distance), without RANSAC."""

from __future__ import annotations

import shutil

import numpy as np
import pycolmap
import pytest

from _helpers import SHARED_DATASETS, assert_written_matches_valid, keypoint_counts, options
from colmap_multimatch import GeometryOptions, Method, match_database, match_features
from colmap_multimatch.database import read_feature_set
from colmap_multimatch.evaluate import (
    compute_ground_truth_fundamental,
    measure_symmetric_epipolar_distance,
    measure_track_accuracy,
    measure_track_consistency,
)
from colmap_multimatch.reconstruct import extract_features

TEMPLE = SHARED_DATASETS / "templeSparseRing"


needs_temple = pytest.mark.skipif(
    not (TEMPLE / "images").is_dir() or not (TEMPLE / "gt_colmap").is_dir(),
    reason=f"shared dataset not available: {TEMPLE}")


@pytest.fixture(scope="module")
def temple_features(tmp_path_factory):
    database_path = tmp_path_factory.mktemp("temple") / "features.db"
    extract_features(TEMPLE / "images", database_path, num_threads=2, progress=False)
    return database_path


@needs_temple
def test_temple_sparse_ring_matches_agree_with_ground_truth(temple_features, tmp_path):
    database_path = tmp_path / "database.db"
    shutil.copyfile(temple_features, database_path)
    summary = match_database(database_path, options(skip_geometric_verification=True))
    raw = assert_written_matches_valid(database_path)
    database = pycolmap.Database.open(str(database_path))
    try:
        names = {image.image_id: image.name for image in database.read_all_images()}
        keypoints = {i: np.asarray(database.read_keypoints(i))[:, :2] for i in names}
        assert summary.num_images == database.num_images() == 16
        assert summary.num_pairs_written == database.num_matched_image_pairs() == len(raw)
        assert summary.num_matches_written == database.num_matches()
    finally:
        database.close()
    consistency = measure_track_consistency(keypoint_counts(database_path), raw)
    assert consistency.num_tracks == summary.num_tracks > 0
    assert consistency.num_conflicted_tracks == 0

    truth = pycolmap.Reconstruction(str(TEMPLE / "gt_colmap"))
    correct = total = chance = 0
    rng = np.random.default_rng(0)
    for (id1, id2), matches in raw.items():
        fundamental = compute_ground_truth_fundamental(truth, names[id1], names[id2])
        distance = measure_symmetric_epipolar_distance(fundamental, keypoints[id1][matches[:, 0]],
                                                       keypoints[id2][matches[:, 1]])
        correct += int((distance < 3.0).sum())
        total += len(matches)
        # The same number of random keypoint pairs, for what chance gives.
        i = rng.integers(0, len(keypoints[id1]), len(matches))
        j = rng.integers(0, len(keypoints[id2]), len(matches))
        chance += int((measure_symmetric_epipolar_distance(fundamental, keypoints[id1][i],
                                                           keypoints[id2][j]) < 3.0).sum())
    assert total > 2000
    assert correct / total >= 0.5, correct / total
    assert chance / total < 0.25


@needs_temple
def test_game_tracks_on_temple_are_precise_and_many(temple_features):
    """The game method's written tracks (epipolar gate on) against the ground truth: the
    issue's correct-track ratio (>= 0.95) with more correct matches than the paper's 2.0k;
    without the gate and with its bounds opened, repeated structure brings the ratio down."""
    features = read_feature_set(temple_features)
    truth = pycolmap.Reconstruction(str(TEMPLE / "gt_colmap"))

    def accuracy(epipolar_gate=True):
        labels = match_features(features, options(
            method=Method.GAME, geometry=GeometryOptions(epipolar_gate=epipolar_gate)))
        return measure_track_accuracy(labels, features.image_index, features.keypoints[:, :2],
                                      features.image_names, truth)

    gated = accuracy()
    assert gated.correct_track_ratio >= 0.95, gated.correct_track_ratio
    assert gated.num_correct_matches > 2000, gated.num_correct_matches
    ungated = accuracy(epipolar_gate=False)
    assert ungated.correct_track_ratio < gated.correct_track_ratio - 0.05


DINO = SHARED_DATASETS / "dinoSparseRing"

needs_dino = pytest.mark.skipif(
    not (DINO / "images").is_dir() or not (DINO / "gt_colmap").is_dir(),
    reason=f"shared dataset not available: {DINO}")


@needs_dino
def test_dino_ring_maps_past_colmaps_bogus_distortion_bound(tmp_path):
    """dinoSparseRing's narrow field of view (focal length about five times the image side)
    leaves the radial parameter weakly held: it drifts past COLMAP's bogus-camera bound of 1
    and COLMAP's bound ends the incremental model at a few images. The package's bound
    (mapping.MAX_EXTRA_PARAM) maps on, under the same seed."""
    from colmap_multimatch.mapping import (
        MAX_EXTRA_PARAM,
        incremental_mapping,
        make_default_incremental_options,
    )

    database_path = tmp_path / "database.db"
    extract_features(DINO / "images", database_path, num_threads=2, progress=False)
    match_database(database_path, options())
    registered = {}
    for bound in (1.0, MAX_EXTRA_PARAM):
        mapping_options = make_default_incremental_options()
        mapping_options.max_extra_param = bound
        _, summaries, _ = incremental_mapping(database_path, DINO / "images",
                                              tmp_path / f"sparse{bound}", mapping_options,
                                              progress=False)
        registered[bound] = summaries[0].num_registered_images if summaries else 0
    assert registered[MAX_EXTRA_PARAM] > registered[1.0], registered
