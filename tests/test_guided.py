"""Guided matching (features in no track, matched along the epipolar lines) and the track
extension it feeds: against brute force, its ratio and mutual tests, the k-NN dilution
rule, and on a database whose k-NN graph is too short to see every view."""

from __future__ import annotations

import shutil

import numpy as np

from _helpers import options, two_views
from colmap_multimatch import guided, match_database
from colmap_multimatch.database import read_raw_matches
from colmap_multimatch.evaluate import label_components
from colmap_multimatch.geometry import EpipolarGate, PairGeometry, measure_pair_epipolar_distance
from colmap_multimatch.guided import match_guided, select_strongest_geometry_pairs
from colmap_multimatch.options import (
    GuidedMatchingOptions,
    NeighborOptions,
    TrackMergingOptions,
    TrackVerificationOptions,
)
from colmap_multimatch.synthetic import measure_match_precision_recall, synthesize_collection
from colmap_multimatch.union_find import extend_tracks


def _unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _pair(rng, n=300):
    """Two views of n points (true F), descriptors: a base per point, noise per view."""
    p0, p1, F = two_views(rng, n)
    base = rng.random((n, 32))
    d0 = _unit(base + rng.normal(0, 0.05, base.shape))
    d1 = _unit(base + rng.normal(0, 0.05, base.shape))
    points = np.vstack([p0, p1])
    descriptors = np.vstack([d0, d1])
    offsets = np.array([0, n, 2 * n])
    geometry = PairGeometry.from_pairs(2, [(0, 1)], [F], [n])
    return points, descriptors, offsets, geometry


def _queries_of_first_image(points, offsets):
    queries = np.zeros(points.shape[0], bool)
    queries[: offsets[1]] = True
    return queries


def _band_errors(points, f, lower, higher):
    """Symmetric epipolar distances under F = f of the features ``lower`` (rows of the
    pair's first image) to ``higher`` (of its second), element by element, in plain numpy."""
    x1 = np.c_[points[lower], np.ones(len(lower))]
    x2 = np.c_[points[higher], np.ones(len(higher))]
    lines = x1 @ f.T
    back = x2 @ f
    residual = np.abs((x2 * lines).sum(1))
    return 0.5 * (residual / np.hypot(lines[:, 0], lines[:, 1])
                  + residual / np.hypot(back[:, 0], back[:, 1]))


def _brute_force(points, descriptors, offsets, queries, geometry, max_error, max_ratio):
    """Every query against every feature of the other image, in plain numpy."""
    f = geometry.fundamentals[0]
    image = np.repeat(np.arange(2), np.diff(offsets))

    def best_in_band(a):
        other = np.flatnonzero(image != image[a])
        alone = np.full(other.size, a)
        lower, higher = (alone, other) if image[a] == 0 else (other, alone)
        band = other[_band_errors(points, f, lower, higher) <= max_error]
        if band.size < 2:
            return -1
        d = ((descriptors[band] - descriptors[a]) ** 2).sum(1)
        first, second = np.argsort(d, kind="stable")[:2]
        return band[first] if d[first] <= max_ratio ** 2 * d[second] else -1

    found = set()
    for a in np.flatnonzero(queries):
        b = best_in_band(a)
        if b >= 0 and best_in_band(b) == a:
            found.add((int(a), int(b)))
    return found


def test_guided_matches_are_the_mutual_ratio_tested_nearest_within_the_band():
    rng = np.random.default_rng(0)
    points, descriptors, offsets, geometry = _pair(rng)
    queries = rng.random(points.shape[0]) < 0.5
    a, b, distances = match_guided(points, descriptors, offsets, queries, geometry,
                                   max_error=3.0, max_ratio=0.8)
    assert set(zip(a.tolist(), b.tolist())) == _brute_force(
        points, descriptors, offsets, queries, geometry, 3.0, 0.8)
    assert queries[a].all()
    # Most are the true correspondences (feature i of view 0 is feature n + i of view 1).
    n = offsets[1]
    true = np.abs(a - b) == n
    assert a.size > 0.3 * queries.sum() and true.mean() > 0.95
    np.testing.assert_allclose(distances, np.linalg.norm(descriptors[a] - descriptors[b],
                                                         axis=1), atol=1e-5)


def test_the_band_test_is_the_gates_measure_to_the_last_bit():
    """The search computes a's line once and the symmetric distance from it: the very float
    the epipolar gate computes, for a in either image of the pair."""
    rng = np.random.default_rng(5)
    p0, p1, F = two_views(rng, 200)
    points = np.vstack([p0, p1]).astype(np.float64)
    fundamentals = np.ascontiguousarray(F[None], np.float64)
    n = p0.shape[0]
    for a_image, a_rows, b_rows in ((0, range(n), range(n, 2 * n)), (1, range(n, 2 * n),
                                                                      range(n))):
        lower_is_a = a_image == 0
        f = fundamentals[0]
        for a, b in zip(a_rows, rng.permutation(list(b_rows))):
            x, y = points[a]
            if lower_is_a:  # the kernel's own expressions for the line
                line = [f[r, 0] * x + f[r, 1] * y + f[r, 2] for r in range(3)]
            else:
                line = [f[0, r] * x + f[1, r] * y + f[2, r] for r in range(3)]
            l0, l1, l2 = line
            one_sided = abs(l0 * points[b, 0] + l1 * points[b, 1] + l2)
            mine = guided.measure_band_error(f, lower_is_a, x, y, l0, l1, l2,
                                             max(np.hypot(l0, l1), 1e-12), points[b, 0],
                                             points[b, 1], one_sided)
            gate = measure_pair_epipolar_distance(points, fundamentals, 0, a, b, a_image,
                                                  1 - a_image)
            assert mine == gate


def test_the_band_search_finds_what_testing_every_feature_finds_wherever_the_epipole():
    """The pencil index (features by ring around the epipole and by angle) reads a superset
    of the band: nearest, second nearest and ties as a test of every feature of the other
    image gives them, for an epipole inside the images (forward motion), at infinity
    (sideways: parallel lines), nearly so, and in general position."""
    rng = np.random.default_rng(11)
    turn = np.array([[np.cos(0.2), 0, np.sin(0.2)], [0, 1, 0], [-np.sin(0.2), 0, np.cos(0.2)]])
    motions = [(np.eye(3), np.array([0.0, 0.0, -1.0])),  # epipole at the image centre
               (np.eye(3), np.array([-1.0, 0.0, 0.0])),  # at infinity
               (np.eye(3), np.array([-1.0, 0.3, 1e-9])),  # nearly
               (turn, np.array([-0.8, 0.05, 0.1]))]
    max_error = 4.0
    for R, t in motions:
        n = 250
        p0, p1, F = two_views(rng, n, R, t)
        points = np.vstack([p0, p1]).astype(np.float64)
        fundamentals = np.ascontiguousarray(F[None], np.float64)
        raw = rng.integers(0, 8, (2 * n, 16)).astype(np.uint8)  # coarse: ties happen
        raw[:, 0] = 1  # no all-zero row
        norms = np.sqrt((raw.astype(np.float64) ** 2).sum(1))
        offsets = np.array([0, n, 2 * n])
        f = fundamentals[0]
        indices = [guided.index_band(points, raw, norms, offsets[i], offsets[i + 1], f,
                                     i == 1) for i in range(2)]
        found = in_band = 0
        for a in range(2 * n):
            image_a = int(a >= n)
            other = np.arange(offsets[1 - image_a], offsets[2 - image_a])
            errors = np.array([measure_pair_epipolar_distance(points, fundamentals, 0, a, b,
                                                              image_a, 1 - image_a)
                                  for b in other])
            band = other[errors <= max_error]
            # neighbors.compute_unit_distance2's operations, in its order: the very same floats
            rows = raw.astype(np.int64)
            xx, yy = (rows[a] ** 2).sum(), (rows[band] ** 2).sum(1)
            xy = (rows[band] * rows[a]).sum(1)
            d = np.maximum(xx / (norms[a] * norms[a]) + yy / (norms[band] * norms[band])
                           - 2.0 * xy / (norms[a] * norms[band]), 0.0)
            best, d1, d2 = guided.find_nearest_in_band(a, f, image_a == 0, points, raw, norms,
                                                       max_error, indices[1 - image_a])
            if band.size == 0:
                assert (best, d1, d2) == (-1, np.inf, np.inf)
                continue
            ranked = np.lexsort((band, d))
            assert best == band[ranked[0]] and d1 == d[ranked[0]]
            assert d2 == (d[ranked[1]] if band.size > 1 else np.inf)
            found += 1
            in_band += band.size
        assert found > n and in_band > 2 * n  # the bands are not empty: the test bites


def test_repeated_structure_in_the_band_fails_the_ratio_test_and_no_band_no_match():
    rng = np.random.default_rng(1)
    points, descriptors, offsets, geometry = _pair(rng, n=200)
    n = offsets[1]
    queries = _queries_of_first_image(points, offsets)
    a, b, _ = match_guided(points, descriptors, offsets, queries, geometry, max_error=3.0,
                           max_ratio=0.8)
    matched = set(a.tolist())
    target = next(x for x in range(n) if x in matched)
    # A twin of the true match, on the same epipolar line: the ratio test can't tell them.
    twin_points = np.vstack([points, points[n + target] + [0.5, 0.0]])
    line_twin = np.vstack([descriptors, descriptors[n + target]])
    offsets_twin = np.array([0, n, 2 * n + 1])
    a2, _, _ = match_guided(twin_points, line_twin, offsets_twin,
                            np.r_[queries, False], geometry, max_error=3.0, max_ratio=0.8)
    assert target not in set(a2.tolist())
    # A geometry that puts every epipolar line far from the other image's points: nothing.
    far = PairGeometry.from_pairs(2, [(0, 1)], [np.array([[0, 0, 0], [0, 0, -1.0],
                                                          [0, 1.0, 1e5]])], [n])
    a3, _, _ = match_guided(points, descriptors, offsets, queries, far, max_error=3.0,
                            max_ratio=0.8)
    assert a3.size == 0


def _searched_everywhere():
    """Two views of 150 points, the first image's features as queries, and their guided
    matches with no k-NN lists (every image searched)."""
    points, descriptors, offsets, geometry = _pair(np.random.default_rng(2), n=150)
    queries = _queries_of_first_image(points, offsets)
    everywhere, _, _ = match_guided(points, descriptors, offsets, queries, geometry,
                                    max_error=3.0, max_ratio=0.8)
    assert everywhere.size > 0
    return points, descriptors, offsets, geometry, queries, everywhere


def test_a_query_whose_neighbors_saw_the_other_image_is_not_searched_there():
    points, descriptors, offsets, geometry, queries, everywhere = _searched_everywhere()
    n = offsets[1]
    # Lists: the first half of the queries list a feature of image 1, the rest only their own.
    neighbors = np.full((points.shape[0], 3), -1, np.int64)
    neighbors[: n // 2, 0] = n
    neighbors[n // 2: n, 0] = 0
    a, _, _ = match_guided(points, descriptors, offsets, queries, geometry, max_error=3.0,
                           max_ratio=0.8, neighbors=neighbors, max_listed=0)
    assert set(a.tolist()) == {x for x in everywhere.tolist() if x >= n // 2}
    a_one, _, _ = match_guided(points, descriptors, offsets, queries, geometry,
                               max_error=3.0, max_ratio=0.8, neighbors=neighbors,
                               max_listed=1)
    assert set(a_one.tolist()) == set(everywhere.tolist())
    # The second pass (min_listed 0): exactly the queries the first left out.
    a_second, _, _ = match_guided(points, descriptors, offsets, queries, geometry,
                                  max_error=3.0, max_ratio=0.8, neighbors=neighbors,
                                  max_listed=1, min_listed=0)
    assert set(a_second.tolist()) == {x for x in everywhere.tolist() if x < n // 2}


def test_listed_on_band_searches_where_a_listed_feature_lies_on_the_epipolar_band():
    points, descriptors, offsets, geometry, queries, everywhere = _searched_everywhere()
    n = offsets[1]
    # Every query lists one feature of image 1: for the first half one far off its epipolar
    # line (the graph saw image 1 and found nothing the geometry admits), for the rest its
    # own true match, on the line (a candidate the tracks did not take).
    neighbors = np.full((points.shape[0], 3), -1, np.int64)
    neighbors[n:, 0] = 0
    for a in range(n):
        errors = _band_errors(points, geometry.fundamentals[0], np.full(n, a),
                              np.arange(n, 2 * n))
        neighbors[a, 0] = n + (int(np.argmax(errors)) if a < n // 2 else a)
        assert (errors.max() > 30.0) if a < n // 2 else (errors[a] <= 3.0)
    settings = dict(max_error=3.0, max_ratio=0.8, neighbors=neighbors, max_listed=0)
    off, _, _ = match_guided(points, descriptors, offsets, queries, geometry, **settings)
    assert off.size == 0  # every query's list saw image 1
    on, _, _ = match_guided(points, descriptors, offsets, queries, geometry,
                            listed_on_band=True, **settings)
    assert on.size > 0
    assert set(on.tolist()) == {x for x in everywhere.tolist() if x >= n // 2}


def test_strongest_geometry_pairs_keeps_each_images_best_pairs_by_inliers():
    rng = np.random.default_rng(5)
    num_images = 9
    pairs = [(i, j) for i in range(num_images) for j in range(i + 1, num_images)
             if rng.random() < 0.7]
    inliers = rng.integers(15, 40, len(pairs))  # ties included
    geometry = PairGeometry.from_pairs(num_images, pairs, np.tile(np.eye(3), (len(pairs), 1, 1)),
                                       inliers)
    assert select_strongest_geometry_pairs(geometry, -1).tolist() == list(range(len(pairs)))
    n = geometry.num_images
    lower, higher = geometry.keys // n, geometry.keys % n
    for budget in (0, 1, 2, 4, 100):
        expected = set()
        for image in range(num_images):
            rows = [r for r in range(geometry.num_pairs) if image in (lower[r], higher[r])]
            rows.sort(key=lambda r: (-geometry.num_inliers[r], r))
            expected.update(rows[:budget])
        assert select_strongest_geometry_pairs(geometry, budget).tolist() == sorted(expected)


def test_guided_matching_searches_only_the_strongest_pairs():
    rng = np.random.default_rng(6)
    points, descriptors, offsets, geometry = _pair(rng, n=150)
    # A third image: a copy of image 1 (same points and descriptors) through a weaker pair.
    n = offsets[1]
    points = np.vstack([points, points[n:]])
    descriptors = np.vstack([descriptors, descriptors[n:]])
    offsets = np.r_[offsets, offsets[-1] + n]
    f = geometry.fundamentals[0]
    three = PairGeometry.from_pairs(3, [(0, 1), (0, 2)], [f, f], [100, 50])
    queries = _queries_of_first_image(points, offsets)
    a, b, _ = match_guided(points, descriptors, offsets, queries, three, max_error=3.0,
                           max_ratio=0.8)
    image_of_b = np.searchsorted(offsets, b, side="right") - 1
    assert set(image_of_b.tolist()) == {1, 2}
    a, b, _ = match_guided(points, descriptors, offsets, queries, three, max_error=3.0,
                           max_ratio=0.8, max_pairs=1)
    image_of_b = np.searchsorted(offsets, b, side="right") - 1
    # Image 0 ranks (0, 2) second, but image 2 has no other pair: kept for its sake.
    assert set(image_of_b.tolist()) == {1, 2}
    four = PairGeometry.from_pairs(3, [(0, 1), (0, 2), (1, 2)], [f, f, np.eye(3)], [100, 50, 80])
    a, b, _ = match_guided(points, descriptors, offsets, queries, four, max_error=3.0,
                           max_ratio=0.8, max_pairs=1)
    image_of_b = np.searchsorted(offsets, b, side="right") - 1
    assert a.size > 0 and set(image_of_b.tolist()) == {1}


def _three_views_gate():
    """Features 0-3 in images 0, 1, 2, 1 on one point's epipolar lines (F of identity
    rotation and x translation: lines are image rows), feature 3 a second one of image 1."""
    F = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # x2^T F x1 = y1 - y2
    geometry = PairGeometry.from_pairs(3, [(0, 1), (0, 2), (1, 2)], [F, F, F], [50, 50, 50])
    points = np.array([[10.0, 100.0], [30.0, 100.5], [50.0, 99.5], [40.0, 100.0],
                       [60.0, 300.0]])
    image_index = np.array([0, 1, 2, 1, 2])
    return EpipolarGate(points, geometry, 3.0), image_index


def test_extend_tracks_keeps_tracks_whole_and_joins_only_consistent_features():
    gate, image_index = _three_views_gate()
    labels = np.array([0, 0, -1, -1, -1])
    # Feature 2 agrees with both members; 3 is a second feature of image 1 (EC2); 4 lies on
    # another row (EC3).
    out = extend_tracks(labels, np.array([3, 4, 2]), np.array([0, 0, 1]), image_index,
                        num_images=3, gate=gate)
    assert out[0] == out[1] == out[2] >= 0
    assert out[3] == -1 and out[4] == -1
    # Two features alone make a new track, unless new_tracks is off.
    labels = np.array([-1, -1, -1, -1, -1])
    assert extend_tracks(labels, np.array([0]), np.array([2]), image_index, num_images=3,
                         gate=gate)[[0, 2]].tolist() == [0, 0]
    assert (extend_tracks(labels, np.array([0]), np.array([2]), image_index, num_images=3,
                          gate=gate, new_tracks=False) == -1).all()



def test_two_tracks_join_where_the_share_of_agreeing_cross_pairs_suffices():
    """Track {0, 1} (images 0, 1, row 100) and track {2, 3} (image 2 on row 110, image 3 on
    row 100): of the four cross pairs with a geometry, two agree. All must agree by default;
    half suffices with min_agreement 0.5; a track holding a second feature of image 1 never
    joins (EC2)."""
    F = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # lines are image rows
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    geometry = PairGeometry.from_pairs(4, pairs, [F] * len(pairs), [50] * len(pairs))
    points = np.array([[10.0, 100.0], [30.0, 100.5], [50.0, 110.0], [70.0, 100.0],
                       [40.0, 100.0]])
    image_index = np.array([0, 1, 2, 3, 1])
    gate = EpipolarGate(points, geometry, 3.0)
    labels = np.array([0, 0, 1, 1, -1])
    a, b = np.array([0]), np.array([3])

    def joined(min_agreement, labels=labels):
        out = extend_tracks(labels, a, b, image_index, num_images=4, gate=gate,
                            new_tracks=False, min_agreement=min_agreement)
        return out[0] == out[3]

    assert not joined(1.0)
    assert joined(0.5)
    assert not joined(0.6)
    assert not joined(0.5, np.array([0, 0, 1, 1, 1]))  # image 1 twice

def test_guided_matching_recovers_views_a_short_knn_graph_missed(tmp_path):
    """5 neighbors per feature over 24 images: the k-NN lists miss views of many points
    (as a large collection's lists do); guided matching writes more of the true
    correspondences, as precisely."""
    collection = synthesize_collection(tmp_path / "synthetic" / "database.db", num_images=24,
                                       features_per_image=1500, images_per_scene=12, seed=3)

    def run(guided):
        database = tmp_path / f"guided_{guided}.db"
        shutil.copyfile(collection.database_path, database)
        # The stage under test alone: on this collection's cameras, all on one line, no
        # third view confirms what guided matching adds (verify_tracks, tested apart).
        match_database(database, options(neighbors=NeighborOptions(num_neighbors=5),
                                          guided=GuidedMatchingOptions(enabled=guided),
                                          verification=TrackVerificationOptions(enabled=False)))
        precision, recall, _ = measure_match_precision_recall(collection.point_ids,
                                                              read_raw_matches(database))
        return precision, recall

    (_, r_off), (p_on, r_on) = run(False), run(True)
    assert r_on > r_off + 0.03, (r_off, r_on)
    assert p_on >= 0.995, p_on


def test_the_second_guided_pass_only_extends_tracks(tmp_path):
    """GuidedMatching.extend_max_listed 1 searches where a query's short k-NN list holds one feature
    of the other image: more true correspondences, but no new track (no new 3D point)."""
    collection = synthesize_collection(tmp_path / "synthetic" / "database.db", num_images=24,
                                       features_per_image=1500, images_per_scene=12, seed=3)

    def run(extend):
        database = tmp_path / f"extend_{extend}.db"
        shutil.copyfile(collection.database_path, database)
        match_database(database, options(
            neighbors=NeighborOptions(num_neighbors=5),
            merging=TrackMergingOptions(enabled=False),
            verification=TrackVerificationOptions(enabled=False),  # as above
            guided=GuidedMatchingOptions(extend_max_listed=extend)))
        matches = read_raw_matches(database)
        return matches, measure_match_precision_recall(collection.point_ids, matches)

    (first, (_, r_first, _)), (second, (p_second, r_second, _)) = run(0), run(1)
    num_keypoints = {image: len(ids) for image, ids in collection.point_ids.items()}
    before = label_components(num_keypoints, first)
    after = label_components(num_keypoints, second)
    tracked = before >= 0
    assert (after >= 0).sum() > tracked.sum()  # the second pass took more features in
    assert r_second > r_first and p_second >= 0.995, (r_first, r_second, p_second)
    # Each first-pass track lies whole in one track, and there are no more tracks (a
    # feature the pass adds to one track may join it to another: fewer).
    assert (after[tracked] >= 0).all()
    joined = np.unique(np.c_[before[tracked], after[tracked]], axis=0)
    assert np.unique(joined[:, 0]).size == joined.shape[0]
    assert np.unique(after[after >= 0]).size <= np.unique(before[tracked]).size
