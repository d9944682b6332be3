"""One cheap run on real third-party data from ../shared/datasets (skipped when absent):
templeSparseRing, 16 small images, wide baseline, weak texture. The matcher's tracks are
checked against the ground-truth cameras (epipolar distance), without RANSAC."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from colmap_multimatch import match_database
from colmap_multimatch.evaluate import (fundamental_from_ground_truth,
                                        symmetric_epipolar_distance, track_consistency)
from colmap_multimatch.reconstruct import extract_features

from _helpers import SHARED_DATASETS, assert_written_matches_valid, keypoint_counts, options

TEMPLE = SHARED_DATASETS / "templeSparseRing"


@pytest.mark.skipif(not (TEMPLE / "images").is_dir() or not (TEMPLE / "gt_colmap").is_dir(),
                    reason=f"shared dataset not available: {TEMPLE}")
def test_temple_sparse_ring_matches_agree_with_ground_truth(tmp_path):
    database_path = tmp_path / "database.db"
    extract_features(TEMPLE / "images", database_path, num_threads=2, progress=False)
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
    consistency = track_consistency(keypoint_counts(database_path), raw)
    assert consistency.num_tracks == summary.num_tracks > 0
    assert consistency.num_conflicted_tracks == 0

    truth = pycolmap.Reconstruction(str(TEMPLE / "gt_colmap"))
    correct = total = chance = 0
    rng = np.random.default_rng(0)
    for (id1, id2), matches in raw.items():
        fundamental = fundamental_from_ground_truth(truth, names[id1], names[id2])
        distance = symmetric_epipolar_distance(fundamental, keypoints[id1][matches[:, 0]],
                                               keypoints[id2][matches[:, 1]])
        correct += int((distance < 3.0).sum())
        total += len(matches)
        # The same number of random keypoint pairs, for what chance gives.
        i = rng.integers(0, len(keypoints[id1]), len(matches))
        j = rng.integers(0, len(keypoints[id2]), len(matches))
        chance += int((symmetric_epipolar_distance(fundamental, keypoints[id1][i],
                                                   keypoints[id2][j]) < 3.0).sum())
    assert total > 2000
    assert correct / total >= 0.5, correct / total
    assert chance / total < 0.25
