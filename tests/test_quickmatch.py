"""QuickMatch: known answers on hand-built descriptor sets, EC1/EC2, degenerate inputs,
determinism; the pieces (density, tree, tree breaking) against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from _helpers import (
    assert_track_invariants,
    exact_options,
    gate_of_two_views,
    options,
    track_precision_recall,
)
from colmap_multimatch import (
    FeatureSet,
    NeighborBackend,
    NeighborOptions,
    QuickMatchOptions,
    TrackVerificationOptions,
    match_features,
)
from colmap_multimatch.neighbors import MAX_DISTINCTIVENESS, NeighborGraph, build_knn_graph
from colmap_multimatch.quickmatch import (
    break_tree,
    build_tree,
    estimate_density,
    quickmatch,
    rank_by_density,
)

EXACT = NeighborOptions(backend=NeighborBackend.EXACT)


def on_circle(angle: float, dim: int = 3) -> np.ndarray:
    """A unit vector at ``angle`` radians on a great circle (chord length = 2 sin(da / 2))."""
    v = np.zeros(dim, np.float32)
    v[0], v[1] = math.cos(angle), math.sin(angle)
    return v


def chord(angle: float) -> float:
    return 2.0 * math.sin(abs(angle) / 2.0)


def partition(labels, features):
    """Tracks as a set of frozensets of (image index, keypoint index)."""
    labels = np.asarray(labels)
    return {frozenset((int(features.image_index[f]), int(features.keypoint_index[f]))
                      for f in np.flatnonzero(labels == t))
            for t in np.unique(labels[labels >= 0])}


def run_graph_quickmatch(fs, **kwargs):
    graph = build_knn_graph(fs.descriptors, fs.offsets, EXACT)
    labels = quickmatch(graph, fs.image_index, num_images=fs.num_images,
                        options=QuickMatchOptions(**kwargs))
    assert_track_invariants(labels, fs.image_index)
    return labels


# --------------------------------------------------------------------------- known answers


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_figure1_toy_recovers_the_three_clusters(seed):
    """4 images x 3 descriptors, 3 well separated clusters with one descriptor per image."""
    rng = np.random.default_rng(seed)
    dim = 16
    centres = np.eye(dim, dtype=np.float32)[:3] + 0.2  # non-negative, pairwise far apart
    per_image, truth = [], []
    for _ in range(4):
        order = rng.permutation(3)  # clusters in a different order in every image
        per_image.append(centres[order] + rng.normal(0, 0.01, (3, dim)).astype(np.float32))
        truth.append(order)
    fs = FeatureSet.from_arrays(per_image)
    truth = np.concatenate(truth)
    expected = {frozenset((i, k) for i in range(4) for k in range(3) if truth[i * 3 + k] == c)
                for c in range(3)}

    labels = run_graph_quickmatch(fs)
    assert partition(labels, fs) == expected
    labels = match_features(fs, exact_options())
    assert_track_invariants(labels, fs.image_index)
    assert partition(labels, fs) == expected
    assert labels.max() == 2  # exactly 3 tracks


@pytest.mark.parametrize("angle_y, rho_edge", [
    (0.20, 0.8), (0.26, 0.8), (0.20, 0.7), (0.20, 0.6), (0.10, 0.5), (0.29, 0.99)])
def test_ec1_rejects_edges_long_relative_to_distinctiveness(angle_y, rho_edge):
    """Image 0 holds x and x' (0.3 rad apart: distinctiveness chord(0.3)); image 1 holds only
    y, at angle_y from x on the other side. x-y is a tree edge; EC1 accepts it iff
    chord(angle_y) <= rho_edge * chord(0.3) (a ratio test). x' never matches."""
    x, x2, y = on_circle(0.0), on_circle(0.3), on_circle(-angle_y)
    fs = FeatureSet.from_arrays([np.stack([x, x2]), y[None]])
    accept = chord(angle_y) <= rho_edge * chord(0.3)
    assert abs(chord(angle_y) - rho_edge * chord(0.3)) > 1e-3  # not a borderline case

    for labels in (run_graph_quickmatch(fs, rho_edge=rho_edge),
                   match_features(fs, exact_options(
                       quickmatch=QuickMatchOptions(rho_edge=rho_edge),
                       # QuickMatch's EC1 alone: a pair no third view confirms must also
                       # pass TrackVerification's own bound.
                       verification=TrackVerificationOptions(enabled=False)))):
        assert_track_invariants(labels, fs.image_index)
        assert labels[1] == -1  # x' (0.3 + angle_y from y) fails EC1 for every rho_edge < 1
        if accept:
            assert labels[0] == labels[2] == 0
        else:
            assert labels.tolist() == [-1, -1, -1]


def test_ec2_splits_a_cluster_that_would_hold_two_features_of_one_image():
    """On a line: A (image 0) at 0, B (image 1) at 0.039, C (image 2) at 0.060, D (image 0)
    at 0.100 rad. Tree edges, shortest first: B-C, A-B, C-D; all pass EC1 (bound rho_edge *
    chord(0.1)), so only EC2 keeps D out of the track {A, B, C}."""
    a, b, c, d = (on_circle(t) for t in (0.0, 0.039, 0.060, 0.100))
    fs = FeatureSet.from_arrays([np.stack([a, d]), b[None], c[None]])
    assert chord(0.04) <= 0.8 * chord(0.1)  # C-D would pass EC1
    # Features: 0 = A, 1 = D (image 0), 2 = B, 3 = C.
    for labels in (run_graph_quickmatch(fs), match_features(fs, exact_options())):
        assert_track_invariants(labels, fs.image_index)
        assert labels[0] == labels[2] == labels[3] == 0
        assert labels[1] == -1


def test_break_tree_ec2_on_a_hand_made_tree():
    # A (image 0) -> B (image 1) <- D (image 0); every edge short, EC1 always passes.
    parent = np.array([1, -1, 1])
    distance = np.array([0.1, np.inf, 0.2], np.float32)
    image_index = np.array([0, 1, 0])
    labels = break_tree(parent, distance, image_index, np.ones(3, np.float32),
                        rho_edge=0.8, num_images=2)
    assert labels.tolist() == [0, 0, -1]  # the shorter edge A-B wins, D is refused
    # With D in its own image, all three form one track.
    labels = break_tree(parent, distance, np.array([0, 1, 2]), np.ones(3, np.float32),
                        rho_edge=0.8, num_images=3)
    assert labels.tolist() == [0, 0, 0]


def test_break_tree_ec2_between_clusters():
    """Two clusters {0 (img0), 1 (img1)} and {2 (img2), 3 (img0)} joined by the longest edge
    1-2: refused, since both hold a feature of image 0."""
    parent = np.array([1, 2, -1, 2])
    distance = np.array([0.1, 0.3, np.inf, 0.2], np.float32)
    labels = break_tree(parent, distance, np.array([0, 1, 2, 0]), np.ones(4, np.float32),
                        rho_edge=0.8, num_images=3)
    assert labels.tolist() == [0, 0, 1, 1]
    labels = break_tree(parent, distance, np.array([0, 1, 2, 3]), np.ones(4, np.float32),
                        rho_edge=0.8, num_images=4)
    assert labels.tolist() == [0, 0, 0, 0]


@pytest.mark.parametrize("distinctiveness_a, accepted", [(0.6, False), (0.7, True)])
def test_break_tree_ec1_bound(distinctiveness_a, accepted):
    """Edge of length 0.5, rho_edge 0.8: accepted iff 0.8 * min(d_A, d_B) >= 0.5."""
    labels = break_tree(np.array([1, -1]), np.array([0.5, np.inf], np.float32),
                        np.array([0, 1]), np.array([distinctiveness_a, 1.0], np.float32),
                        rho_edge=0.8, num_images=2)
    assert labels.tolist() == ([0, 0] if accepted else [-1, -1])


def test_break_tree_ec1_uses_the_cluster_minimum():
    """A (d 0.6) - B (d 1.0) merge by a short edge; then C (d 1.0) -> B at 0.5: the bound is
    0.8 * min(mDist({A, B}), mDist({C})) = 0.48 < 0.5, although both endpoints have d = 1."""
    parent = np.array([1, -1, 1])
    distance = np.array([0.1, np.inf, 0.5], np.float32)
    distinctiveness = np.array([0.6, 1.0, 1.0], np.float32)
    labels = break_tree(parent, distance, np.array([0, 1, 2]), distinctiveness,
                        rho_edge=0.8, num_images=3)
    assert labels.tolist() == [0, 0, -1]
    distinctiveness[0] = 0.7  # bound 0.56: now C joins
    labels = break_tree(parent, distance, np.array([0, 1, 2]), distinctiveness,
                        rho_edge=0.8, num_images=3)
    assert labels.tolist() == [0, 0, 0]


def test_break_tree_numbers_tracks_by_first_feature():
    # Tracks {3, 4} and {0, 2}; feature 1 alone.
    parent = np.array([2, -1, -1, 4, -1])
    distance = np.array([0.1, np.inf, np.inf, 0.05, np.inf], np.float32)
    labels = break_tree(parent, distance, np.array([0, 0, 1, 0, 1]), np.ones(5, np.float32),
                        rho_edge=0.8, num_images=2)
    assert labels.tolist() == [0, -1, 0, 1, 1]


# --------------------------------------------------------------------------- the pieces


def test_density_matches_hand_computation():
    # Two points 0.2 apart, distinctiveness 1.0 and 0.5; k = 2 with one padded entry.
    graph = NeighborGraph(indices=np.array([[1, -1], [0, -1]]),
                          distances=np.array([[0.2, np.inf], [0.2, np.inf]], np.float32),
                          distinctiveness=np.array([1.0, 0.5], np.float32))
    # By hand (Eq. 3-4, a(d) = log(1 + d), sigma = 0.25 d): point 0 gets log 2 = 0.693147
    # plus log 1.5 = 0.405465 times exp(-0.04 / (2 * 0.125^2)) = exp(-1.28) = 0.278037;
    # point 1 gets 0.405465 plus 0.693147 times exp(-0.04 / (2 * 0.25^2)) = exp(-0.32) =
    # 0.726149.
    np.testing.assert_allclose(estimate_density(graph, rho_den=0.25), [0.805882, 0.908794],
                               rtol=2e-6)


def test_density_rank_breaks_ties_by_index():
    assert rank_by_density(np.array([1.0, 1.0, 0.0, 2.0])).tolist() == [1, 2, 0, 3]


def test_build_tree_parent_is_nearest_higher_density_point_of_another_image():
    graph = NeighborGraph(
        indices=np.array([[1, 2, 3], [2, 0, 3], [1, 0, 3], [2, 1, -1]]),
        distances=np.array([[0.1, 0.2, 0.3], [0.05, 0.1, 0.4], [0.05, 0.2, 0.5],
                            [0.5, 0.4, np.inf]], np.float32),
        distinctiveness=np.ones(4, np.float32))
    image_index = np.array([0, 1, 1, 2])
    rank = np.array([0, 1, 2, 3])
    parent, parent_distance = build_tree(graph, image_index, rank)
    # 0 -> 1 (nearest, other image, higher); 1: 2 is same image, 0 lower, 3 higher -> 3;
    # 2: 1 same image, 0 lower, 3 higher -> 3; 3 is the densest: root.
    assert parent.tolist() == [1, 3, 3, -1]
    np.testing.assert_allclose(parent_distance[:3], [0.1, 0.4, 0.5])
    assert np.isinf(parent_distance[3])


# --------------------------------------------------------------------------- degenerate inputs


@pytest.mark.parametrize("per_image", [
    [],  # no images at all
    [np.zeros((0, 128), np.float32)] * 3,  # images without features
])
def test_no_features(per_image):
    fs = FeatureSet.from_arrays(per_image)
    labels = match_features(fs, exact_options())
    assert labels.shape == (0,)
    labels = run_graph_quickmatch(fs)
    assert labels.shape == (0,)


def test_one_image_makes_no_tracks():
    rng = np.random.default_rng(0)
    fs = FeatureSet.from_arrays([rng.random((20, 32))])
    assert (match_features(fs, exact_options()) == -1).all()
    assert (match_features(fs, options()) == -1).all()


def test_single_feature():
    fs = FeatureSet.from_arrays([np.ones((1, 8))])
    assert match_features(fs, exact_options()).tolist() == [-1]


def test_identical_twins_within_an_image_match_nothing():
    u = np.ones(8, np.float32)
    e = np.eye(8, dtype=np.float32)
    # Image 0: u, u and e1; image 1: u and e2. The twins have distinctiveness 0.
    fs = FeatureSet.from_arrays([np.stack([u, u, e[1]]), np.stack([u, e[2]])])
    labels = match_features(fs, exact_options())
    assert labels.tolist() == [-1] * 5
    # Only twins in one image: still nothing.
    fs = FeatureSet.from_arrays([np.stack([u, u])])
    assert match_features(fs, exact_options()).tolist() == [-1, -1]


@pytest.mark.parametrize("with_others", [False, True])
def test_one_identical_descriptor_per_image_makes_one_track(with_others):
    u = np.ones(8, np.float32)
    e = np.eye(8, dtype=np.float32)
    # Every image holds u; optionally also a descriptor orthogonal to everything else.
    per_image = [np.stack([u, e[i]]) if with_others else u[None] for i in range(4)]
    fs = FeatureSet.from_arrays(per_image)
    labels = match_features(fs, exact_options())
    assert_track_invariants(labels, fs.image_index)
    u_rows = fs.offsets[:-1]
    assert (labels[u_rows] == 0).all()
    other = np.setdiff1d(np.arange(fs.num_features), u_rows)
    assert (labels[other] == -1).all()


# --------------------------------------------------------------------------- randomised


def noisy_collection(seed, num_images=6, num_points=80, dim=32, noise=0.03, visible=0.8,
                     outliers=10):
    """Points seen by random subsets of images, plus outliers; returns (FeatureSet, truth)."""
    rng = np.random.default_rng(seed)
    centres = rng.random((num_points, dim))
    per_image, truth = [], []
    for _ in range(num_images):
        seen = np.flatnonzero(rng.random(num_points) < visible)
        ids = np.r_[seen, np.full(outliers, -1)]
        x = np.vstack([centres[seen], rng.random((outliers, dim))])
        x = x + rng.normal(0, noise, x.shape)
        order = rng.permutation(len(ids))
        per_image.append(x[order])
        truth.append(ids[order])
    return FeatureSet.from_arrays(per_image), np.concatenate(truth)


@pytest.mark.parametrize("backend", [NeighborBackend.EXACT, NeighborBackend.IVF])
def test_deterministic_for_a_seed(backend):
    fs, _ = noisy_collection(0)
    opts = dict(neighbors=NeighborOptions(backend=backend, num_neighbors=10), random_seed=3)
    first = match_features(fs, options(**opts))
    second = match_features(fs, options(**opts))
    assert_track_invariants(first, fs.image_index)
    assert np.array_equal(first, second)
    assert (first >= 0).sum() > fs.num_features // 2  # it did match things


def test_exact_backend_ignores_the_seed():
    fs, _ = noisy_collection(1)
    a = match_features(fs, exact_options(random_seed=0))
    b = match_features(fs, exact_options(random_seed=7))
    assert np.array_equal(a, b)


def test_partition_does_not_depend_on_feature_order_within_images():
    fs, _ = noisy_collection(2)
    labels = match_features(fs, exact_options())
    rng = np.random.default_rng(0)
    perms = [rng.permutation(int(n)) for n in np.diff(fs.offsets)]
    shuffled = FeatureSet.from_arrays(
        [fs.descriptors[fs.offsets[i]:fs.offsets[i + 1]][p] for i, p in enumerate(perms)])
    labels2 = match_features(shuffled, exact_options())
    # Map the shuffled features back to their original (image, keypoint).
    back = np.concatenate([fs.offsets[i] + p for i, p in enumerate(perms)])
    original = FeatureSet.from_arrays(
        [fs.descriptors[fs.offsets[i]:fs.offsets[i + 1]] for i in range(fs.num_images)])
    remapped = np.full(fs.num_features, -1, np.int64)
    remapped[back] = labels2
    assert partition(remapped, original) == partition(labels, fs)


@pytest.mark.parametrize("seed", [3, 4])
def test_random_collections_are_matched_correctly(seed):
    fs, truth = noisy_collection(seed)
    labels = match_features(fs, exact_options())
    assert_track_invariants(labels, fs.image_index)
    tracks = partition(labels, fs)
    assert len(tracks) >= 60  # most of the 80 points
    # Nearly every track holds features of a single point and no outlier (an outlier can
    # legitimately join a track in an image where the point is not seen).
    precision, recall = track_precision_recall(labels, truth)
    assert precision >= 0.9, precision
    assert recall >= 0.8, recall
    # A matcher that ignored the descriptors would not pass these thresholds.
    shuffled = np.random.default_rng(seed).permutation(labels)
    assert track_precision_recall(shuffled, truth)[0] < 0.5


def test_min_track_length_drops_short_tracks():
    from colmap_multimatch.tracks import drop_short_tracks

    fs, _ = noisy_collection(5, visible=0.5)
    base = match_features(fs, exact_options())
    long = match_features(fs, exact_options(min_track_length=4))
    assert_track_invariants(long, fs.image_index, min_length=4)
    assert np.array_equal(long, drop_short_tracks(base, 4))
    assert (long >= 0).sum() < (base >= 0).sum()


def test_quickmatch_on_graph_with_all_distinctiveness_maximal():
    """All features alone in their images: no EC1 limit below rho_edge * sqrt(2)."""
    fs = FeatureSet.from_arrays([on_circle(0.01 * i)[None] for i in range(5)])
    graph = build_knn_graph(fs.descriptors, fs.offsets, EXACT)
    assert np.allclose(graph.distinctiveness, MAX_DISTINCTIVENESS)
    labels = quickmatch(graph, fs.image_index, num_images=5)
    assert labels.tolist() == [0] * 5


def test_quickmatch_takes_its_typed_options_and_warns_on_the_old_keywords():
    rng = np.random.default_rng(0)
    descriptors = rng.normal(size=(40, 8)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    offsets = np.arange(0, 41, 10)
    graph = build_knn_graph(descriptors, offsets, NeighborOptions(num_neighbors=8))
    images = np.repeat(np.arange(4), 10)
    typed = quickmatch(graph, images, num_images=4, options=QuickMatchOptions(rho_edge=0.5))
    with pytest.warns(DeprecationWarning, match="options=QuickMatchOptions"):
        old = quickmatch(graph, images, num_images=4, rho_edge=0.5)
    np.testing.assert_array_equal(typed, old)
    with pytest.raises(ValueError, match="rho_den"):
        quickmatch(graph, images, num_images=4, options=QuickMatchOptions(rho_den=2.0))


# ------------------------------------------------------------------- within the epipolar gate


def test_tree_breaking_keeps_clusters_apart_that_break_a_geometry():
    """EC3: a chain 0 - 20 - wrong (image 2 without geometry) would put 0 and its wrong match
    in one track; with the gate, the merge that does so is refused."""
    from colmap_multimatch.quickmatch import break_tree

    rng = np.random.default_rng(8)
    points, image_index, gate, wrong = gate_of_two_views(rng, 10)
    true = 10 if wrong != 10 else 11
    parent = np.full(30, -1)
    distance = np.full(30, np.inf, np.float32)
    parent[20], distance[20] = 0, 0.1  # 20 -> 0
    parent[wrong], distance[wrong] = 20, 0.2  # wrong -> 20
    distinctiveness = np.ones(30, np.float32)
    plain = break_tree(parent, distance, image_index, distinctiveness, rho_edge=1.0,
                       num_images=3)
    assert plain[0] == plain[20] == plain[wrong] >= 0
    gated = break_tree(parent, distance, image_index, distinctiveness, rho_edge=1.0,
                       num_images=3, gate=gate)
    assert gated[0] == gated[20] >= 0 and gated[wrong] != gated[0]
    # The true match may join instead: it agrees with the geometry.
    parent[wrong], distance[wrong] = -1, np.inf
    parent[true], distance[true] = 20, 0.2
    gated = break_tree(parent, distance, image_index, distinctiveness, rho_edge=1.0,
                       num_images=3, gate=gate)
    assert gated[0] == gated[20] == gated[true] >= 0


def test_gated_tree_is_build_tree_on_the_gated_lists():
    """quickmatch's one-pass gated tree is the tree of gate_neighbors' lists."""
    from colmap_multimatch.geometry import gate_neighbors
    from colmap_multimatch.neighbors import NeighborGraph
    from colmap_multimatch.quickmatch import build_gated_tree, build_tree

    rng = np.random.default_rng(9)
    points, image_index, gate, _ = gate_of_two_views(rng, 10)
    n, k = image_index.size, 6
    indices = rng.integers(-1, n, (n, k))  # random lists: same-image, gated, -1 entries
    distances = np.sort(rng.random((n, k)).astype(np.float32), axis=1)
    distances[indices < 0] = np.inf
    rank = rng.permutation(n)
    gated_lists = gate_neighbors(indices, distances, image_index, points, gate.geometry,
                                  gate.max_error)
    expected = build_tree(NeighborGraph(*gated_lists, np.ones(n, np.float32)), image_index, rank)
    found = build_gated_tree(NeighborGraph(indices, distances, np.ones(n, np.float32)), image_index,
                             rank, gate)
    assert (expected[0] >= 0).sum() >= 5 and (expected[0] == -1).sum() >= 1
    np.testing.assert_array_equal(found[0], expected[0])
    np.testing.assert_array_equal(found[1], expected[1])
    # The gate made a difference: without it some parents differ.
    plain = build_tree(NeighborGraph(indices, distances, np.ones(n, np.float32)), image_index,
                       rank)
    assert not np.array_equal(plain[0], found[0])


def test_extra_edges_merge_after_the_tree_under_ec2_and_ec3_but_not_ec1():
    """The completion edges join what EC1 cut, but never two features of one image, nor a
    feature that breaks a geometry."""
    rng = np.random.default_rng(8)
    points, image_index, gate, wrong = gate_of_two_views(rng, 10)
    true = 10 if wrong != 10 else 11
    parent = np.full(30, -1)
    distance = np.full(30, np.inf, np.float32)
    parent[20], distance[20] = 0, 0.5  # 20 -> 0, far longer than EC1 allows
    distinctiveness = np.full(30, 0.1, np.float32)
    alone = break_tree(parent, distance, image_index, distinctiveness, rho_edge=1.0,
                       num_images=3, gate=gate)
    assert alone[0] == -1 and alone[20] == -1  # EC1 cut it
    extra = (np.array([0, 0, 1, 0]), np.array([20, true, 20, wrong]))
    # 0-20 and 0-true join (no EC1); 1-20 would give image 0 two features (EC2); 0-wrong
    # breaks the (0, 1) geometry (EC3).
    merged = break_tree(parent, distance, image_index, distinctiveness, rho_edge=1.0,
                        num_images=3, gate=gate, extra_edges=extra)
    assert merged[0] == merged[20] == merged[true] >= 0
    assert merged[1] == -1 and merged[wrong] == -1
    assert_track_invariants(merged, image_index)


def test_verified_matches_are_the_putative_matches_within_a_geometry_nearest_first():
    from colmap_multimatch.geometry import EpipolarGate

    rng = np.random.default_rng(7)
    points, image_index, gate, wrong = gate_of_two_views(rng, 10)
    true = 10 if wrong != 10 else 11
    putative = (np.array([0, 0, 0, 1]), np.array([wrong, 20, true, 11 if true == 10 else 10]),
                np.array([0.1, 0.2, 0.4, 0.3], np.float32))
    gate = EpipolarGate(gate.points, gate.geometry, gate.max_error, putative)
    a, b = gate.verified_matches(image_index)
    admitted = gate.admits(putative[0], putative[1], image_index)
    assert not admitted[0] and not admitted[1]  # breaks the geometry / no geometry
    expected = sorted((d, x, y) for x, y, d, ok in zip(*putative, admitted) if ok)
    assert list(zip(a.tolist(), b.tolist())) == [(x, y) for _, x, y in expected]
    no_putative = EpipolarGate(gate.points, gate.geometry, gate.max_error)
    assert no_putative.verified_matches(image_index)[0].size == 0


def test_completion_raises_recall_and_keeps_tracks_true(tmp_path):
    """A synthetic scene with true tracks and strong descriptor noise (EC1 cuts many tree
    edges): completing the tracks with the verified putative matches recovers more of
    the true tracks, and the tracks stay as pure."""
    from _helpers import make_synthetic_database
    from colmap_multimatch.database import read_feature_set

    scene = make_synthetic_database(tmp_path / "s.db", num_frames=8, num_points3D=300,
                                    noise=90.0, seed=5)
    features = read_feature_set(scene.database_path)
    truth = scene.labels_of(features)
    found = {}
    for complete in (False, True):
        chosen = exact_options()
        chosen.quickmatch = QuickMatchOptions(complete_tracks=complete)
        labels = match_features(features, chosen)
        assert_track_invariants(labels, features.image_index)
        found[complete] = track_precision_recall(labels, truth)
    (plain_precision, plain_recall), (precision, recall) = found[False], found[True]
    assert recall > plain_recall
    assert precision >= min(plain_precision, 0.95)


def test_view_graph_reach_counts_pairs_with_a_geometry():
    """A chain 0-1-2-3 of geometries and image 4 without any: reach within max_hops, and
    an image the view graph does not place reaches every image."""
    from colmap_multimatch.geometry import EpipolarGate, PairGeometry
    from colmap_multimatch.union_find import compute_view_graph_reach

    eye = np.eye(3)
    geometry = PairGeometry.from_pairs(5, [(0, 1), (1, 2), (2, 3)], [eye] * 3, [30] * 3)
    gate = EpipolarGate(np.zeros((5, 2)), geometry, 3.0)
    assert compute_view_graph_reach(gate, 0).size == 0 and compute_view_graph_reach(None,
                                                                                    2).size == 0
    one = compute_view_graph_reach(gate, 1)
    assert one[0, 1] and one[1, 0] and one[2, 2] and not one[0, 2]
    two = compute_view_graph_reach(gate, 2)
    assert two[0, 2] and two[1, 3] and not two[0, 3]
    assert compute_view_graph_reach(gate, 3)[0, 3]
    assert two[4].all() and two[:, 4].all()


def test_max_hops_keeps_images_far_apart_in_the_view_graph_out_of_one_track():
    """Images 0-1-2-3 in a chain of geometries (F = 0: every point pair is within the gate,
    so only the hop limit decides): a tree joining features of images 0 and 3 merges them
    with max_hops 3 or no limit, not with max_hops 2."""
    from colmap_multimatch.geometry import EpipolarGate, PairGeometry

    geometry = PairGeometry.from_pairs(4, [(0, 1), (1, 2), (2, 3)],
                                       [np.zeros((3, 3))] * 3, [30] * 3)  # F = 0: error 0
    gate = EpipolarGate(np.zeros((4, 2)), geometry, 3.0)
    image_index = np.arange(4)
    parent = np.array([-1, 0, -1, 0])  # 1 -> 0 (pair with geometry), 3 -> 0 (3 hops)
    distance = np.array([np.inf, 0.1, np.inf, 0.2], np.float32)
    distinctiveness = np.ones(4, np.float32)
    for hops, together in ((0, True), (3, True), (2, False)):
        labels = break_tree(parent, distance, image_index, distinctiveness, rho_edge=1.0,
                            num_images=4, gate=gate, max_hops=hops)
        assert labels[0] == labels[1] >= 0
        assert (labels[3] == labels[0]) == together, hops
