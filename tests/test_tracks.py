"""colmap_multimatch.tracks: invariants, pairwise matches induced by tracks, short tracks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from colmap_multimatch.tracks import (
    check_tracks,
    drop_short_tracks,
    length_histogram,
    track_lengths,
    tracks_to_pair_matches,
)


def random_tracks(rng, num_images=5, per_image=18, num_tracks=15):
    """Valid labels: each track takes a random subset of images, one unused feature each."""
    image_index = np.repeat(np.arange(num_images), per_image)
    keypoint_index = np.tile(np.arange(per_image), num_images)
    labels = np.full(image_index.size, -1, np.int64)
    free = {i: list(rng.permutation(per_image)) for i in range(num_images)}
    for t in range(num_tracks):
        images = rng.choice(num_images, size=int(rng.integers(2, num_images + 1)), replace=False)
        for i in images:
            labels[i * per_image + free[int(i)].pop()] = t
    return labels, image_index, keypoint_index


def test_check_tracks_accepts_valid_and_empty():
    check_tracks(np.array([0, 0, 1, -1, 1]), np.array([0, 1, 0, 1, 2]))
    check_tracks(np.zeros(0, np.int64), np.zeros(0, np.int64))
    check_tracks(np.full(3, -1), np.zeros(3, np.int64))  # three features of one image, no track


@pytest.mark.parametrize("labels, image_index", [
    ([0, 0], [3, 3]),  # one track, two features of image 3
    ([0, 1, 1, 0, 1], [0, 1, 0, 1, 1]),  # track 1 has two features of image 1
    ([-2, 0, 0], [0, 1, 2]),  # label below -1
])
def test_check_tracks_rejects(labels, image_index):
    with pytest.raises(ValueError):
        check_tracks(np.array(labels), np.array(image_index))


def test_check_tracks_rejects_shape_mismatch():
    with pytest.raises(ValueError):
        check_tracks(np.zeros(3, np.int64), np.zeros(4, np.int64))


def test_lengths_histogram_and_drop_short_tracks():
    #                 t0 t0 t1 -  t1 t1 t2 t2 t3 t3 t3 t3
    labels = np.array([0, 0, 1, -1, 1, 1, 2, 2, 3, 3, 3, 3])
    assert track_lengths(labels).tolist() == [2, 3, 2, 4]
    assert length_histogram(labels) == {2: 2, 3: 1, 4: 1}
    assert length_histogram(np.full(4, -1)) == {}
    assert track_lengths(np.zeros(0, np.int64)).size == 0

    assert np.array_equal(drop_short_tracks(labels, 2), labels)
    kept = drop_short_tracks(labels, 3)
    # Tracks 1 (length 3) and 3 (length 4) survive, renumbered 0 and 1 in order.
    expected = np.array([-1, -1, 0, -1, 0, 0, -1, -1, 1, 1, 1, 1])
    assert np.array_equal(kept, expected)
    assert np.array_equal(drop_short_tracks(labels, 5), np.full(labels.size, -1))
    assert drop_short_tracks(np.zeros(0, np.int64), 2).size == 0


def test_tracks_to_pair_matches_known_answer():
    # Image 0: keypoints 0, 1; image 1: keypoints 0, 1; image 2: keypoint 0.
    image_index = np.array([0, 0, 1, 1, 2])
    keypoint_index = np.array([0, 1, 0, 1, 0])
    # Track 0 = {img0 kp1, img1 kp0, img2 kp0}; track 1 = {img0 kp0, img1 kp1}.
    labels = np.array([1, 0, 0, 1, 0])
    pm = tracks_to_pair_matches(labels, image_index, keypoint_index)
    got = {(i1, i2): m.tolist() for i1, i2, m in pm}
    assert got == {(0, 1): [[0, 1], [1, 0]], (0, 2): [[1, 0]], (1, 2): [[0, 0]]}
    assert pm.num_pairs == 3 and pm.num_matches == 4
    assert pm.matches.dtype == np.uint32


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tracks_to_pair_matches_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    labels, image_index, keypoint_index = random_tracks(rng)
    pm = tracks_to_pair_matches(labels, image_index, keypoint_index)

    expected: dict[tuple[int, int], set] = {}
    for t in np.unique(labels[labels >= 0]):
        members = np.flatnonzero(labels == t)
        for a, b in itertools.combinations(members, 2):
            if image_index[a] > image_index[b]:
                a, b = b, a
            expected.setdefault((int(image_index[a]), int(image_index[b])), set()).add(
                (int(keypoint_index[a]), int(keypoint_index[b])))

    got = {(i1, i2): {tuple(int(v) for v in row) for row in m} for i1, i2, m in pm}
    assert got == expected
    # One entry per image pair, i1 < i2, sorted; offsets consistent; no duplicated rows.
    pairs = [tuple(p) for p in pm.image_pairs.tolist()]
    assert pairs == sorted(set(pairs)) and all(i1 < i2 for i1, i2 in pairs)
    assert pm.offsets[0] == 0 and pm.offsets[-1] == pm.num_matches
    assert (np.diff(pm.offsets) > 0).all()
    lengths = track_lengths(labels)
    assert pm.num_matches == int((lengths * (lengths - 1) // 2).sum())
    for _, _, m in pm:
        assert (np.diff(m[:, 0].astype(np.int64)) > 0).all()  # ordered by keypoint in i1


def test_tracks_to_pair_matches_empty_and_invalid():
    pm = tracks_to_pair_matches(np.full(4, -1), np.arange(4), np.zeros(4, np.int64))
    assert pm.num_pairs == 0 and pm.num_matches == 0 and list(pm) == []
    pm = tracks_to_pair_matches(np.zeros(0, np.int64), np.zeros(0, np.int64),
                                np.zeros(0, np.int64))
    assert pm.num_pairs == 0
    with pytest.raises(ValueError):
        tracks_to_pair_matches(np.array([0, 0]), np.array([1, 1]), np.array([0, 1]))
