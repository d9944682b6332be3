"""colmap_multimatch.tracks: invariants, pairwise matches induced by tracks, short tracks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from colmap_multimatch.tracks import (
    check_tracks,
    count_track_lengths,
    drop_short_tracks,
    drop_twin_duplicates,
    group_twins,
    histogram_track_lengths,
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
    assert count_track_lengths(labels).tolist() == [2, 3, 2, 4]
    assert histogram_track_lengths(labels) == {2: 2, 3: 1, 4: 1}
    assert histogram_track_lengths(np.full(4, -1)) == {}
    assert count_track_lengths(np.zeros(0, np.int64)).size == 0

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
    lengths = count_track_lengths(labels)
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


def _pair_matches(pairs, counts):
    from colmap_multimatch.tracks import PairMatches

    offsets = np.r_[0, np.cumsum(counts)].astype(np.int64)
    matches = np.stack([np.arange(offsets[-1]), np.arange(offsets[-1]) + 1000],
                       axis=1).astype(np.uint32)
    return PairMatches(np.asarray(pairs, np.int64).reshape(-1, 2), offsets, matches)


def test_strongest_pairs_known_answer():
    from colmap_multimatch.tracks import select_strongest_pairs

    # A chain 0-1-2-3-4 with a triangle 0-1-2: image 3's strongest is (3, 4), so (2, 3)
    # is nobody's first choice, but the spanning forest keeps the chain connected.
    pm = _pair_matches([[0, 1], [0, 2], [1, 2], [2, 3], [3, 4]], [5, 3, 4, 1, 2])
    kept = select_strongest_pairs(pm, 5, 1)
    assert kept.image_pairs.tolist() == [[0, 1], [1, 2], [2, 3], [3, 4]]
    assert np.diff(kept.offsets).tolist() == [5, 4, 1, 2]
    # The kept pairs' matches are theirs, unchanged.
    assert kept.matches[:, 0].tolist() == [0, 1, 2, 3, 4, 8, 9, 10, 11, 12, 13, 14]
    assert select_strongest_pairs(pm, 5, 0) is pm
    assert select_strongest_pairs(pm, 5, 2).num_pairs == 5


@pytest.mark.parametrize("seed", range(5))
def test_strongest_pairs_keeps_each_images_best_and_connectivity(seed):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from colmap_multimatch.tracks import select_strongest_pairs

    rng = np.random.default_rng(seed)
    num_images, max_pairs = 30, 3
    # Two dense groups joined by one weak pair, and an isolated image.
    pairs = [(i, j) for i in range(num_images - 1) for j in range(i + 1, num_images - 1)
             if (i < 14) == (j < 14) and rng.random() < 0.7] + [(3, 20)]
    pairs = sorted(set(pairs))
    counts = rng.integers(20, 200, len(pairs))
    counts[pairs.index((3, 20))] = 1
    pm = _pair_matches(pairs, counts)
    kept = select_strongest_pairs(pm, num_images, max_pairs)
    kept_set = {tuple(p) for p in kept.image_pairs.tolist()}
    for image in range(num_images):
        mine = [(c, -k, p) for k, (p, c) in enumerate(zip(pairs, counts)) if image in p]
        best = [p for _, _, p in sorted(mine, reverse=True)[:max_pairs]]
        assert set(best) <= kept_set
    assert (3, 20) in kept_set  # the only bridge between the groups
    assert kept.num_pairs < pm.num_pairs

    def components(p):
        p = np.asarray(p, np.int64).reshape(-1, 2)
        graph = coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), (num_images, num_images))
        return connected_components(graph, directed=False)[1]

    before, after = components(pairs), components(kept.image_pairs)
    assert np.array_equal(before[:, None] == before[None], after[:, None] == after[None])
    for (i, j), (_, _, m) in zip(kept.image_pairs.tolist(), kept):
        k = pairs.index((i, j))
        assert np.array_equal(m, pm.matches[pm.offsets[k]:pm.offsets[k + 1]])


def test_twin_groups_are_one_image_one_position():
    keypoints = np.array([[1, 1], [1, 1], [2, 2], [1, 1], [3, 3], [3, 3], [3, 3], [3, 3.001]],
                         np.float32)
    image_index = np.array([0, 0, 0, 1, 1, 1, 1, 1])
    members, starts = group_twins(keypoints, image_index)
    groups = [sorted(members[a:b].tolist()) for a, b in zip(starts[:-1], starts[1:])]
    # (1, 1) in image 0 and in image 1 are two keypoints; 3.001 is not 3.
    assert sorted(groups) == [[0, 1], [4, 5, 6]]
    members, starts = group_twins(keypoints[:1], image_index[:1])
    assert members.size == 0 and starts.tolist() == [0]
    # Keypoints of scale 0 are placeholders (descriptors given without keypoints): no twins.
    with_scale = np.c_[keypoints, np.ones(8), np.zeros(8)].astype(np.float32)
    with_scale[[4, 5], 2] = 0
    members, starts = group_twins(with_scale, image_index)
    groups = [sorted(members[a:b].tolist()) for a, b in zip(starts[:-1], starts[1:])]
    assert sorted(groups) == [[0, 1]]
    assert group_twins(np.zeros((8, 4), np.float32), image_index)[0].size == 0


def test_drop_twin_duplicates_keeps_the_longest_tracks_twin():
    #            image 0      image 1      image 2
    # feature    0  1  2      3  4  5      6  7
    # position   a  a  b      c  c  d      e  f
    keypoints = np.array([[0, 0], [0, 0], [5, 5], [1, 1], [1, 1], [6, 6], [2, 2], [7, 7]],
                         np.float32)
    image_index = np.array([0, 0, 0, 1, 1, 1, 2, 2])
    # Track 0 (0, 3, 6) and track 1 (1, 4, 7) hold twins in images 0 and 1; track 2 (2, 5)
    # none. Track 1 loses its twins and, left with feature 7 alone, goes.
    labels = np.array([0, 1, 2, 0, 1, 2, 0, 1])
    out, _ = drop_twin_duplicates(labels, keypoints, image_index)
    assert out.tolist() == [0, -1, 1, 0, -1, 1, 0, -1]
    check_tracks(out, image_index)
    # A twin in no track does not count; equal lengths: the lower label keeps its twin.
    labels = np.array([0, -1, -1, 0, 1, -1, -1, 1])
    out, _ = drop_twin_duplicates(labels, keypoints, image_index)
    assert out.tolist() == [0, -1, -1, 0, -1, -1, -1, -1]
    labels = np.array([1, 0, -1, 1, -1, -1, -1, 0])
    out, _ = drop_twin_duplicates(labels, keypoints, image_index)
    assert out.tolist() == [-1, 0, -1, -1, -1, -1, -1, 0]
    # The edges: each kept twin with what is left of the track that gave up the other.
    labels = np.array([0, 1, 2, 0, 1, 2, 0, 1])
    out, (a, b) = drop_twin_duplicates(labels, keypoints, image_index)
    assert out.tolist() == [0, -1, 1, 0, -1, 1, 0, -1]
    assert sorted(zip(a.tolist(), b.tolist())) == [(0, 7), (3, 7)]
    labels = np.array([0, 2, 1, 0, -1, 1, -1, 2])
    out, (a, b) = drop_twin_duplicates(labels, keypoints, image_index)
    assert out.tolist() == [0, -1, 1, 0, -1, 1, -1, -1]
    assert list(zip(a.tolist(), b.tolist())) == [(0, 7)]
    # No tracks at all: nothing to keep or join.
    out, (a, b) = drop_twin_duplicates(np.full(8, -1), keypoints, image_index)
    assert (out == -1).all() and a.size == b.size == 0
    # No twins: only the renumbering of drop_short_tracks.
    rng = np.random.default_rng(0)
    labels, image_index, _ = random_tracks(rng)
    keypoints = rng.uniform(0, 100, (image_index.size, 2)).astype(np.float32)
    out, (a, b) = drop_twin_duplicates(labels, keypoints, image_index)
    assert np.array_equal(out, drop_short_tracks(labels, 2))
    assert a.size == b.size == 0
