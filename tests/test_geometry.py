"""Two-view geometry for the game's epipolar gate: putative matches from the k-NN graph,
fundamental matrices by RANSAC, the gate on the payoff, and what it does in a game."""

from __future__ import annotations

import numpy as np

from _helpers import gate_of_two_views, two_views
from colmap_multimatch.evaluate import measure_symmetric_epipolar_distance
from colmap_multimatch.game import play_selection_games
from colmap_multimatch.geometry import (
    PairGeometry,
    build_epipolar_gate,
    estimate_pair_geometry,
    find_putative_matches,
)
from colmap_multimatch.neighbors import build_knn_graph
from colmap_multimatch.options import NeighborBackend, NeighborOptions


def _unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_putative_matches_are_mutual_ratio_test_matches():
    """Against brute force on an exact k-NN graph that holds every descriptor."""
    rng = np.random.default_rng(0)
    base = rng.normal(size=(30, 16))
    descriptors = np.vstack([_unit(base + rng.normal(0, 0.1, base.shape)),  # close copies
                             _unit(base[:25] + rng.normal(0, 0.4, (25, 16))),  # far copies
                             _unit(base), _unit(rng.normal(size=(5, 16)))])  # + clutter
    counts = [30, 25, 35]
    offsets = np.r_[0, np.cumsum(counts)]
    image_index = np.repeat(np.arange(3), counts)
    graph = build_knn_graph(descriptors, offsets,
                            NeighborOptions(num_neighbors=int(offsets[-1]) - 1,
                                                            backend=NeighborBackend.EXACT))
    a, b = find_putative_matches(graph, image_index, max_ratio=0.8)
    distance = np.linalg.norm(descriptors[:, None] - descriptors[None], axis=2)
    expected = set()
    for i in range(3):
        for j in range(i + 1, 3):
            rows = np.flatnonzero(image_index == i)
            cols = np.flatnonzero(image_index == j)
            block = distance[np.ix_(rows, cols)]
            for r, row in enumerate(rows):
                order = np.argsort(block[r])
                c = order[0]
                ratio_ab = block[r, order[0]] / block[r, order[1]]
                back = np.argsort(block[:, c])
                ratio_ba = block[back[0], c] / block[back[1], c]
                if back[0] == r and ratio_ab < 0.8 and ratio_ba < 0.8:
                    expected.add((row, cols[c]))
    assert set(zip(a.tolist(), b.tolist())) == expected
    chunked = find_putative_matches(graph, image_index, max_ratio=0.8, chunk=7)
    np.testing.assert_array_equal(np.stack(chunked), np.stack([a, b]))
    assert len(expected) > 20  # the test checks something: the near copies pass
    assert np.all(image_index[a] < image_index[b])


def test_pair_geometry_recovers_the_fundamental_matrix_and_rejects_unrelated_pairs():
    rng = np.random.default_rng(1)
    p0, p1, F_true = two_views(rng, 120)
    p1[:30] = rng.uniform([0, 0], [640, 480], (30, 2))  # 25% outliers
    unrelated = rng.uniform([0, 0], [640, 480], (2, 60, 2))  # images 2 and 3: no geometry
    few0, few1, _ = two_views(rng, 12)  # images 4 and 5: too few matches
    points = np.vstack([p0, p1, unrelated[0], unrelated[1], few0, few1])
    sizes = [120, 120, 60, 60, 12, 12]
    image_index = np.repeat(np.arange(6), sizes)
    start = np.r_[0, np.cumsum(sizes)]
    a = np.r_[np.arange(120), start[2] + np.arange(60), start[4] + np.arange(12)]
    b = np.r_[start[1] + np.arange(120), start[3] + np.arange(60), start[5] + np.arange(12)]
    geometry = estimate_pair_geometry(points, image_index, 6, a, b, max_error=1.5,
                                      min_num_inliers=20)
    assert geometry.num_pairs == 1
    assert geometry.fundamental(2, 3) is None and geometry.fundamental(4, 5) is None
    F = geometry.fundamental(0, 1)
    true = measure_symmetric_epipolar_distance(F, p0[30:], p1[30:])
    assert np.all(true < 0.5), true.max()
    np.testing.assert_allclose(geometry.fundamental(1, 0), F.T)
    assert 90 <= geometry.num_inliers[0] <= 95
    # The same estimate again, whatever cv2's global generator holds.
    import cv2

    cv2.setRNGSeed(12345)
    again = estimate_pair_geometry(points, image_index, 6, a, b, max_error=1.5,
                                   min_num_inliers=20)
    np.testing.assert_array_equal(again.fundamentals, geometry.fundamentals)


def test_epipolar_gate_zeroes_pairs_off_the_line_and_without_geometry():
    rng = np.random.default_rng(2)
    p0, p1, F = two_views(rng, 3)
    # features: 0 = p0[0] (image 0); 1 = p1[0] on its line, 2 = p1[0] moved 10 px along the
    # normal of the line (image 1); 3 = anywhere in image 2 (no geometry with 0 or 1);
    # 4 = another feature of image 0.
    line = F @ np.r_[p0[0], 1.0]
    normal = line[:2] / np.linalg.norm(line[:2])
    points = np.vstack([p0[0], p1[0], p1[0] + 10 * normal, [100, 100], p0[1]])
    image_index = np.array([0, 1, 1, 2, 0])
    geometry = PairGeometry.from_pairs(3, [(1, 0)], [F.T], [0])  # stored as 0 -> 1
    np.testing.assert_allclose(geometry.fundamental(0, 1), F)
    hypotheses = np.array([[0, 1, 2, 3, 4, -1]])
    payoff = np.ones((1, 6, 6))
    build_epipolar_gate(payoff, hypotheses, image_index, points, geometry, 3.0)
    p = payoff[0]
    assert p[0, 1] == p[1, 0] == 1.0  # on the line
    assert p[0, 2] == p[2, 0] == 0.0  # 10 px off (the mean of both distances is > 3 px)
    assert p[0, 3] == p[3, 1] == p[2, 3] == 0.0  # no geometry between the images
    assert p[0, 4] == 1.0 and p[1, 2] == 1.0  # same image: left to the game's own rule
    assert p[0, 5] == 1.0  # padding untouched
    # The same pairs with the image-1 feature first in the game.
    swapped = build_epipolar_gate(np.ones((1, 3, 3)), np.array([[1, 0, 2]]), image_index, points,
                                  geometry, 3.0)[0]
    assert swapped[0, 1] == swapped[1, 0] == 1.0 and swapped[1, 2] == 0.0


def test_gate_picks_the_true_feature_among_repeated_structure():
    """Image 1 holds two features with the same descriptor (a repeated window), only one on
    the query's epipolar line: descriptors alone tie (and the tie goes to the first, the
    wrong one); with the gate the game selects the true one."""
    rng = np.random.default_rng(3)
    p0, p1, F = two_views(rng, 2)
    line = F @ np.r_[p0[0], 1.0]
    normal = line[:2] / np.linalg.norm(line[:2])
    descriptor = _unit(rng.normal(size=(1, 8)))[0]
    descriptors = np.vstack([descriptor, descriptor, descriptor]).astype(np.float32)
    points = np.vstack([p0[0], p1[0] + 40 * normal, p1[0]])  # query, decoy, true
    image_index = np.array([0, 1, 1])
    geometry = PairGeometry.from_pairs(2, [(0, 1)], [F], [0])
    hypotheses = np.array([[0, 1, 2]])
    plain, _ = play_selection_games(hypotheses, descriptors, image_index, sigma_a=0.2)
    gated, _ = play_selection_games(hypotheses, descriptors, image_index, sigma_a=0.2,
                                    geometry=geometry, points=points)
    assert sorted(plain[0][plain[0] >= 0]) == [0, 1]
    assert sorted(gated[0][gated[0] >= 0]) == [0, 2]


def test_geometry_points_are_undistorted_pixels_or_the_keypoints():
    from colmap_multimatch import FeatureSet
    from colmap_multimatch.geometry import gather_feature_points as geometry_points

    rng = np.random.default_rng(4)
    descriptors = [rng.normal(size=(3, 8)), rng.normal(size=(2, 8))]
    keypoints = [rng.uniform(0, 600, (3, 2)), rng.uniform(0, 600, (2, 2))]
    plain = FeatureSet.from_arrays(descriptors, keypoints)
    np.testing.assert_allclose(geometry_points(plain), np.vstack(keypoints))
    normalized = [rng.normal(size=(3, 2)), rng.normal(size=(2, 2))]  # as cam_from_img gives
    calibrated = FeatureSet.from_arrays(descriptors, keypoints,
                                        normalized_coords_per_image=normalized,
                                        focal_lengths=[500.0, 800.0])
    np.testing.assert_allclose(geometry_points(calibrated),
                               np.vstack([normalized[0] * 500, normalized[1] * 800]))


def test_without_any_two_view_geometry_the_game_warns_and_finds_nothing(caplog):
    """Copies of descriptors at random, unrelated positions: matches on descriptors alone,
    no epipolar geometry; the gate then leaves no track and says how to match without it."""
    import logging

    from colmap_multimatch import (
        FeatureSet,
        GameOptions,
        GeometryOptions,
        Method,
        MultiMatchOptions,
        match_features,
    )

    rng = np.random.default_rng(5)
    base = rng.normal(size=(60, 32))
    descriptors = [base + rng.normal(0, 0.05, base.shape) for _ in range(3)]
    keypoints = [rng.uniform(0, 640, (60, 2)) for _ in range(3)]
    features = FeatureSet.from_arrays(descriptors, keypoints)
    gated = MultiMatchOptions(method=Method.GAME, progress=False)
    with caplog.at_level(logging.WARNING, logger="colmap_multimatch.geometry"):
        labels = match_features(features, gated)
    assert (labels < 0).all()
    assert "--Geometry.epipolar_gate 0" in caplog.text
    plain = MultiMatchOptions(method=Method.GAME, progress=False,
                              geometry=GeometryOptions(epipolar_gate=False),
                              game=GameOptions(sigma_a=0.5,
                                               max_effective_distance=0.7,
                                               max_effective_distance_short=0.6))
    labels = match_features(features, plain)
    assert (labels >= 0).sum() >= 0.5 * labels.size  # the descriptors do match


def test_gate_neighbors_drops_only_neighbors_that_break_a_geometry():
    from colmap_multimatch.geometry import gate_neighbors

    rng = np.random.default_rng(7)
    points, image_index, gate, wrong = gate_of_two_views(rng, 10)
    # Feature 0 (image 0): its true match 10, a wrong one (image 1), 20 (image 2, no
    # geometry: kept), 1 (own image: kept).
    indices = np.array([[wrong, 10, 20, 1]])
    distances = np.array([[0.1, 0.2, 0.3, 0.4]], np.float32)
    all_indices = np.full((30, 4), -1)
    all_distances = np.full((30, 4), np.inf, np.float32)
    all_indices[0], all_distances[0] = indices[0], distances[0]
    kept, kept_distances = gate_neighbors(all_indices, all_distances, image_index, points,
                                           gate.geometry, gate.max_error)
    assert kept[0].tolist() == [10, 20, 1, -1]
    np.testing.assert_allclose(kept_distances[0, :3], [0.2, 0.3, 0.4])
    assert np.isinf(kept_distances[0, 3])
    admitted = gate.admits(np.array([0, 0, 0]), np.array([10, wrong, 20]), image_index)
    assert admitted.tolist() == [True, False, False]  # no geometry: not written


def test_tracks_complete_the_view_graph_and_only_admitted_pairs_are_written():
    """Image pair (1, 2) has no geometry from putative matches; 40 tracks through it that
    agree with one F give it one; the unrelated pair (0, 3) gets none from random tracks."""
    from colmap_multimatch.geometry import EpipolarGate, complete_view_graph
    from colmap_multimatch.options import GeometryOptions
    from colmap_multimatch.tracks import feature_pairs_to_pair_matches, list_track_feature_pairs

    rng = np.random.default_rng(9)
    p0, p1, F = two_views(rng, 40)
    noise = rng.uniform([0, 0], [640, 480], (2, 40, 2))
    points = np.vstack([noise[0], p0, p1, noise[1]])
    image_index = np.repeat(np.arange(4), 40)
    labels = np.r_[np.arange(40), np.arange(40), np.arange(40), np.arange(40)]
    gate = EpipolarGate(points, PairGeometry.from_pairs(4, [], [], []), 3.0)
    first, second = list_track_feature_pairs(labels, image_index)
    completed = complete_view_graph(gate, first, second, image_index, GeometryOptions(),
                                    min_num_inliers=15, num_threads=1)
    assert completed.geometry.fundamental(1, 2) is not None
    assert completed.geometry.fundamental(0, 3) is None and completed.geometry.num_pairs == 1
    keypoint_index = np.tile(np.arange(40), 4)
    admitted = completed.admits(first, second, image_index)
    written = feature_pairs_to_pair_matches(first[admitted], second[admitted], image_index,
                                            keypoint_index, min_matches=15)
    assert written.image_pairs.tolist() == [[1, 2]] and written.num_matches == 40
    assert feature_pairs_to_pair_matches(first[admitted], second[admitted], image_index,
                                         keypoint_index, min_matches=41).num_pairs == 0


def test_written_tracks_are_the_components_of_the_written_matches():
    from colmap_multimatch.tracks import PairMatches, recover_written_tracks

    # Image 0 keypoint 0 - image 1 keypoint 1 - image 2 keypoint 0; image 1 keypoint 0 alone.
    pairs = PairMatches(np.array([[0, 1], [1, 2]]), np.array([0, 1, 2]),
                        np.array([[0, 1], [1, 0]], np.uint32))
    labels = recover_written_tracks(pairs, np.array([0, 2, 4, 6]))
    assert labels[0] == labels[3] == labels[4] >= 0
    assert (labels[[1, 2, 5]] == -1).all()


def test_a_failed_ransac_call_is_retried_once_then_gives_no_geometry(monkeypatch):
    """OpenCV's USAC may raise cv2.error instead of returning: once, the call is made
    again (same geometry); every time, the pair has none and the run goes on."""
    import cv2

    from colmap_multimatch.geometry import fit_fundamental

    rng = np.random.default_rng(4)
    p0, p1, _ = two_views(rng, 60)
    expected = fit_fundamental(p0, p1, 1.5, 0.9999, 2000, 15)
    assert expected is not None
    real = cv2.findFundamentalMat
    calls = []

    def failing(times):
        def find(*args):
            calls.append(1)
            if len(calls) <= times:
                raise cv2.error("(-215:Assertion failed) !model.empty()")
            return real(*args)
        return find

    monkeypatch.setattr(cv2, "findFundamentalMat", failing(1))
    again = fit_fundamental(p0, p1, 1.5, 0.9999, 2000, 15)
    assert len(calls) == 2 and again is not None
    np.testing.assert_allclose(again[0], expected[0])
    assert again[1] == expected[1]
    calls.clear()
    monkeypatch.setattr(cv2, "findFundamentalMat", failing(2))
    assert fit_fundamental(p0, p1, 1.5, 0.9999, 2000, 15) is None and len(calls) == 2
