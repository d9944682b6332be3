"""The game-theoretic matcher: replicator dynamics, selection game, validation payoff, and the
game / hybrid methods end to end on synthetic ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from _helpers import assert_track_invariants, make_synthetic_database, track_precision_recall
from colmap_multimatch import GameOptions, Method, MultiMatchOptions, match_features
from colmap_multimatch.database import read_feature_set
from colmap_multimatch.features import UnitRows
from colmap_multimatch.game import (
    compute_multi_feature_variance,
    keep_one_per_image,
    labels_to_members,
    make_disjoint_labels,
    make_selection_hypotheses,
    members_to_table,
    play_selection_games,
    run_replicator_dynamics,
)
from colmap_multimatch.game.selection import compute_hypothesis_distances
from colmap_multimatch.neighbors import build_knn_graph

# ----------------------------------------------------------------- replicator dynamics


def test_pairwise_game_of_figure1_keeps_the_coherent_pair():
    """Fig. 1 (top): hypotheses A1, A2, B3, C4; A1 and A2 break one-to-one (payoff 0); A2 and
    B3 support each other more than anything else: the ESS is {A2, B3}."""
    payoff = np.array([[0.0, 0.0, 0.2, 0.3],
                       [0.0, 0.0, 0.9, 0.2],
                       [0.2, 0.9, 0.0, 0.3],
                       [0.3, 0.2, 0.3, 0.0]])
    result = run_replicator_dynamics(payoff)
    assert result.support.tolist() == [False, True, True, False]
    np.testing.assert_allclose(result.population, [0, 0.5, 0.5, 0], atol=1e-6)
    # An ESS: no strategy outside the support earns more than the population's mean payoff.
    fitness = payoff @ result.population
    mean = result.population @ fitness
    assert np.all(fitness[~result.support] < mean)


def test_multi_way_game_of_figure1_selects_one_feature_per_image():
    """Fig. 1 (middle): 10 features in three images (3 + 4 + 3); A, 1 and alpha are mutually
    similar, the rest are clutter. The evolved support is {A, 1, alpha}."""
    rng = np.random.default_rng(3)
    images = np.array([0, 0, 0, 1, 1, 1, 1, 2, 2, 2])
    planted = [0, 3, 7]
    similarity = rng.uniform(0.05, 0.3, (10, 10))
    similarity = (similarity + similarity.T) / 2
    for a in planted:
        for b in planted:
            similarity[a, b] = 0.95
    payoff = np.where(images[:, None] == images[None, :], 0.0, similarity)
    result = run_replicator_dynamics(payoff)
    assert np.flatnonzero(result.support).tolist() == planted


def test_batched_games_equal_games_played_one_by_one():
    rng = np.random.default_rng(0)
    games = rng.uniform(0, 1, (5, 6, 6))
    games = (games + games.transpose(0, 2, 1)) / 2
    valid = np.ones((5, 6), bool)
    valid[2, 4:] = False  # a smaller game, padded
    games[2, 4:, :] = games[2, :, 4:] = 0
    batch = run_replicator_dynamics(games, valid)
    for b in range(5):
        alone = run_replicator_dynamics(games[b][valid[b]][:, valid[b]])
        np.testing.assert_allclose(batch.population[b][valid[b]], alone.population, atol=1e-12)
    assert np.all(batch.population[2, 4:] == 0)
    np.testing.assert_allclose(batch.population.sum(axis=1), 1.0)


def test_degenerate_games():
    # All-zero payoff: nothing to select, the population stays at the barycentre.
    result = run_replicator_dynamics(np.zeros((3, 3)))
    np.testing.assert_allclose(result.population, 1 / 3)
    # One strategy.
    assert run_replicator_dynamics(np.zeros((1, 1))).population.tolist() == [1.0]
    with pytest.raises(ValueError, match="non-negative"):
        run_replicator_dynamics(-np.ones((2, 2)))
    with pytest.raises(ValueError, match="payoff must be"):
        run_replicator_dynamics(np.ones((2, 3)))


def test_seeded_perturbation_is_deterministic():
    payoff = np.random.default_rng(1).uniform(0, 1, (7, 7))
    payoff = (payoff + payoff.T) / 2
    a = run_replicator_dynamics(payoff, perturbation=0.1, seed=5)
    b = run_replicator_dynamics(payoff, perturbation=0.1, seed=5)
    np.testing.assert_array_equal(a.population, b.population)


# ------------------------------------------------------------------ selection game


def _unit(vectors):
    vectors = np.asarray(vectors, np.float32)
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def test_selection_game_theorem1_holds_with_ties():
    """Two identical features in image 1 tie exactly (the dynamics keep their ratio): the
    multi-feature still holds one feature per image."""
    base = np.eye(8, dtype=np.float32)[0] + 0.05
    descriptors = _unit([base, base + 0.01, base + 0.01, base - 0.01, np.eye(8)[5] + 0.05])
    images = np.array([0, 1, 1, 2, 2])
    hypotheses = np.array([[0, 1, 2, 3, 4]])
    members, cohesion = play_selection_games(hypotheses, descriptors, images, sigma_a=0.2)
    chosen = members[0][members[0] >= 0]
    assert np.unique(images[chosen]).size == chosen.size  # Theorem 1
    assert set(images[chosen]) == {0, 1, 2}
    assert 4 not in chosen and cohesion[0] > 0


def _brute_force_ratio(descriptors, images, a, b):
    """Lowe's ratio of a -> b: d(a, b) over the distance from a to the nearest other feature
    of b's image."""
    distance = np.linalg.norm(descriptors - descriptors[a], axis=1)
    others = (images == images[b]) & (np.arange(images.size) != b)
    return distance[b] / distance[others].min()


def test_ratio_payoff_is_lowes_ratio_from_the_graph():
    """With a k-NN list long enough to hold every feature, the ratio of every pair is the
    brute-force Lowe ratio, the larger of both directions."""
    from colmap_multimatch import NeighborOptions
    from colmap_multimatch.game import compute_ratio_matrix

    rng = np.random.default_rng(3)
    descriptors = _unit(rng.normal(size=(12, 16)))
    images = np.repeat(np.arange(3), 4)
    graph = build_knn_graph(descriptors, np.array([0, 4, 8, 12]),
                            NeighborOptions(num_neighbors=11))
    hypotheses = np.array([[0, 1, 5, 6, 9]])
    distance = np.linalg.norm(descriptors[hypotheses[0]][:, None]
                              - descriptors[hypotheses[0]][None], axis=2)[None]
    ratio = compute_ratio_matrix(hypotheses, distance.astype(np.float64), graph.indices,
                                 graph.distances.astype(np.float64), images, 3, 2, 0.0)[0]
    for i, a in enumerate(hypotheses[0]):
        for j, b in enumerate(hypotheses[0]):
            if images[a] == images[b]:
                assert np.isinf(ratio[i, j])
                continue
            expected = max(_brute_force_ratio(descriptors, images, a, b),
                           _brute_force_ratio(descriptors, images, b, a))
            np.testing.assert_allclose(ratio[i, j], expected, rtol=1e-5)


def test_ratio_payoff_drops_an_ambiguous_image_the_distance_payoff_keeps():
    """Image 2 holds two near-identical candidates close to the query: by distance one of
    them is the query's best partner and image 1's distinctive but farther feature falls out;
    by Lowe's ratio (close to 1 for twins) image 2 is no evidence and image 1 is the match."""
    from colmap_multimatch import NeighborOptions

    rng = np.random.default_rng(5)
    query = rng.normal(size=16)
    query /= np.linalg.norm(query)
    clutter = [rng.normal(size=16) for _ in range(6)]
    rows = [query, *clutter[:3],  # image 0
            query + 0.35 * rng.normal(size=16) / 4, *clutter[3:],  # image 1: distinctive
            query + 0.02, query + 0.021]  # image 2: two twins
    descriptors = _unit(rows)
    images = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    offsets = np.array([0, 4, 8, 10])
    graph = build_knn_graph(descriptors, offsets, NeighborOptions(num_neighbors=9))
    hypotheses = np.array([[0, 4, 8, 9]])
    by_distance, _ = play_selection_games(hypotheses, descriptors, images, sigma_a=0.2)
    by_ratio, _ = play_selection_games(hypotheses, descriptors, images, sigma_a=0.5,
                                       graph=graph, num_images=3)
    assert set(images[by_distance[0][by_distance[0] >= 0]]) == {0, 2}
    assert set(by_ratio[0][by_ratio[0] >= 0]) == {0, 4}


def test_one_per_image_keeps_the_strongest():
    population = np.array([[0.4, 0.35, 0.25]])
    support = np.array([[True, True, True]])
    images = np.array([[0, 0, 1]])
    assert keep_one_per_image(population, support, images).tolist() == [[True, False, True]]


def test_hypothesis_distances_are_the_unit_descriptors_distances():
    rng = np.random.default_rng(3)
    raw = rng.integers(0, 256, size=(40, 128)).astype(np.uint8)
    raw[7] = 0  # an all-zero row (norm 1 as the reader stores it): the zero vector
    norms = np.linalg.norm(raw.astype(np.float32), axis=1, keepdims=True)
    norms[norms == 0] = 1.0
    unit = raw.astype(np.float64) / norms
    hypotheses = np.array([[0, 5, 7, -1], [3, 3, 12, 39], [-1, -1, -1, -1]])
    expected = np.zeros((3, 4, 4))
    for q, row in enumerate(hypotheses):
        for a, fa in enumerate(row):
            for b, fb in enumerate(row):
                if fa >= 0 and fb >= 0 and a != b:
                    expected[q, a, b] = np.linalg.norm(unit[fa] - unit[fb])
    for descriptors in (UnitRows(raw, norms), unit.astype(np.float32)):
        got = compute_hypothesis_distances(descriptors, hypotheses)
        np.testing.assert_allclose(got, expected, atol=1e-6)
    assert got[0, 0, 2] == pytest.approx(1.0)
    assert got[1, 0, 1] == pytest.approx(0.0, abs=1e-6)  # one feature twice: distance 0


def test_selection_hypotheses_respect_the_cap_and_availability():
    rng = np.random.default_rng(0)
    per_image = [rng.normal(size=(20, 16)) for _ in range(4)]
    from colmap_multimatch import FeatureSet, NeighborBackend, NeighborOptions

    fs = FeatureSet.from_arrays(per_image)
    graph = build_knn_graph(fs.descriptors, fs.offsets, NeighborOptions(num_neighbors=30,
                                                                        backend=NeighborBackend.EXACT))
    queries = np.array([0, 25, 70])
    counts = np.diff(fs.offsets)
    hyp = make_selection_hypotheses(queries, graph.indices, fs.image_index, counts, ratio=1.0,
                                    cap=2)
    assert hyp[:, 0].tolist() == queries.tolist()  # every query plays its own game
    for row in hyp:
        images = fs.image_index[row[row >= 0]]
        assert np.bincount(images).max() <= 2 + 1  # the query's own image: itself + cap
    available = np.ones(fs.num_features, bool)
    available[graph.indices[0, :5]] = False
    hyp = make_selection_hypotheses(queries[:1], graph.indices, fs.image_index, counts, ratio=1.0,
                                    cap=2, available=available)
    assert not np.isin(hyp[0][1:], graph.indices[0, :5]).any()


def _hypotheses_by_hand(queries, indices, image_index, counts, ratio, cap, available):
    """selection_hypotheses' rule, one feature at a time: the query, then each available
    listed neighbor whose image has had fewer than min(ceil(ratio * K_i), cap) candidates
    before it in the row (the query included)."""
    rows = []
    for query in queries:
        row, seen = [query], {image_index[query]: 1}
        for feature in indices[query]:
            if feature < 0 or (available is not None and not available[feature]):
                continue
            image = image_index[feature]
            if seen.get(image, 0) < min(math.ceil(ratio * counts[image]), cap):
                row.append(feature)
            seen[image] = seen.get(image, 0) + 1
        rows.append(row)
    out = np.full((len(rows), max(map(len, rows), default=1)), -1, np.int64)
    for r, row in enumerate(rows):
        out[r, :len(row)] = row
    return out


def test_selection_hypotheses_match_the_rule_by_hand():
    rng = np.random.default_rng(3)
    for trial in range(60):
        num_points, num_images, k = int(rng.integers(5, 200)), int(rng.integers(1, 6)), 8
        image_index = np.sort(rng.integers(0, num_images, num_points))
        counts = np.bincount(image_index, minlength=num_images)
        indices = rng.integers(-1, num_points, (num_points, k))
        queries = rng.choice(num_points, int(rng.integers(1, num_points)), replace=False)
        available = rng.random(num_points) < 0.7 if trial % 2 else None
        ratio, cap = float(rng.choice([0.05, 0.3, 1.0])), int(rng.integers(1, 4))
        got = make_selection_hypotheses(queries, indices, image_index, counts, ratio=ratio, cap=cap,
                                        available=available)
        expected = _hypotheses_by_hand(queries, indices, image_index, counts, ratio, cap,
                                       available)
        np.testing.assert_array_equal(got, expected)


# ------------------------------------------------------------------ validation payoff


def _rigid_scene(rng, num_points=6, num_images=5):
    from scipy.spatial.transform import Rotation

    points = rng.uniform(-1, 1, (num_points, 3)) + [0, 0, 6]
    sizes = rng.uniform(0.5, 2.0, num_points)
    coords, scales = [], []
    table = np.zeros((num_points, num_images), np.int64)
    feature = 0
    for i in range(num_images):
        rotation = Rotation.from_rotvec(rng.uniform(-0.3, 0.3, 3)).as_matrix()
        in_camera = points @ rotation.T + rng.uniform(-0.5, 0.5, 3)
        for m in range(num_points):
            coords.append(in_camera[m, :2] / in_camera[m, 2])
            scales.append(sizes[m] / in_camera[m, 2])  # apparent size ~ 1 / depth
            table[m, i] = feature
            feature += 1
    return table, np.array(coords), np.array(scales)


def test_validation_variance_is_zero_for_exact_tracks_and_large_for_a_wrong_feature():
    rng = np.random.default_rng(0)
    table, coords, scales = _rigid_scene(rng)
    pairs = np.array([(a, b) for a in range(6) for b in range(a + 1, 6)])
    exact = compute_multi_feature_variance(table, coords, scales, pairs)
    assert np.all(exact < 1e-10)
    # The paper's raw variance (not relative) is zero too on exact data.
    assert np.all(compute_multi_feature_variance(table, coords, scales, pairs,
                                                 relative=False) < 1e-8)
    # Track 0 takes a wrong feature in image 2: another point's observation.
    wrong = table.copy()
    wrong[0, 2] = table[5, 2]
    with_wrong = compute_multi_feature_variance(wrong, coords, scales, pairs)
    involves_0 = pairs[:, 0] == 0
    assert np.all(with_wrong[involves_0 & (pairs[:, 1] != 5)] > 1e-4)
    np.testing.assert_allclose(with_wrong[~involves_0], exact[~involves_0], atol=1e-10)


def test_validation_variance_needs_three_shared_images():
    rng = np.random.default_rng(1)
    table, coords, scales = _rigid_scene(rng, num_images=4)
    table[1, 2:] = -1  # track 1 seen in two images only
    out = compute_multi_feature_variance(table, coords, scales, np.array([[0, 1], [0, 2]]))
    assert math.isinf(out[0]) and out[1] < 1e-10


def test_disjoint_labels_give_a_shared_feature_to_the_stronger_track():
    members = np.array([[0, 1, 2], [2, 3, 4], [5, 6, -1]])
    labels = make_disjoint_labels(members, np.array([0.2, 0.9, 0.5]), 7)
    assert labels[2] == labels[3] == labels[4]  # strongest keeps feature 2
    assert labels[0] == labels[1] != labels[2]
    assert labels[5] == labels[6]
    table = members_to_table(members, np.array([0, 1, 2, 0, 1, 0, 1]), 3)
    assert table[0].tolist() == [0, 1, 2] and table[2].tolist() == [5, 6, -1]


def test_labels_to_members_round_trip():
    labels = np.array([1, -1, 0, 1, 0, 2, 2, -1])
    members = labels_to_members(labels)
    for t in range(3):
        assert sorted(members[t][members[t] >= 0]) == sorted(np.flatnonzero(labels == t))


# ------------------------------------------------------------------ the methods


@pytest.fixture(scope="module")
def synthetic_features(tmp_path_factory):
    scene = make_synthetic_database(tmp_path_factory.mktemp("game") / "gt.db", num_frames=8,
                                    num_points3D=200, noise=20.0, keep_fraction=0.8,
                                    extra_outliers=25, seed=4)
    features = read_feature_set(scene.database_path)
    return features, scene.labels_of(features)


def test_game_tracks_are_valid_and_correct(synthetic_features):
    features, truth = synthetic_features
    options = MultiMatchOptions(method=Method.GAME, progress=False)
    labels = match_features(features, options)
    assert_track_invariants(labels, features.image_index)
    precision, recall = track_precision_recall(labels, truth)
    assert precision >= 0.9, precision
    assert recall >= 0.3, recall
    # Determinism under a seed.
    np.testing.assert_array_equal(labels, match_features(features, options))


def test_paper_setting_plays_a_fixed_number_of_games(synthetic_features):
    features, truth = synthetic_features
    options = MultiMatchOptions(method=Method.GAME, progress=False, game=GameOptions(
        play_until_exhausted=False, num_queries=50, validation_neighbors=0,
        keep_short_tracks=False))
    labels = match_features(features, options)
    assert_track_invariants(labels, features.image_index)
    num_tracks = labels.max() + 1
    assert 0 < num_tracks <= 50
    lengths = np.bincount(labels[labels >= 0])
    assert lengths.min() >= 3  # only validated multi-features survive
    precision, _ = track_precision_recall(labels, truth)
    assert precision >= 0.9


def test_paper_preset_is_the_papers_setting(synthetic_features):
    from colmap_multimatch.options import GamePreset, SelectionPayoff

    options = GameOptions(preset=GamePreset.PAPER, sigma_a=0.9, query_share=0.3)

    effective = options.effective()
    assert effective.payoff == SelectionPayoff.DISTANCE
    assert (effective.num_queries, effective.play_until_exhausted) == (2000, False)
    assert effective.query_share == 0.0 and effective.validation_neighbors == 0
    assert not effective.merge_overlapping and effective.max_effective_distance == 0.0
    assert GameOptions().effective() == GameOptions()  # sfm: the fields as set
    # Descriptors only, as in the paper: the preset switches the epipolar gate off.
    paper = MultiMatchOptions(method=Method.GAME, game=options).effective()
    assert not paper.geometry.epipolar_gate and paper.game == effective
    assert MultiMatchOptions(method=Method.GAME).effective().geometry.epipolar_gate
    features, truth = synthetic_features
    labels = match_features(features, MultiMatchOptions(method=Method.GAME, progress=False,
                                                        game=GameOptions(preset=GamePreset.PAPER)))
    assert_track_invariants(labels, features.image_index)
    assert labels.max() >= 0
    # Validated multi-features only (>= 3 features; one that loses a feature to a stronger
    # one in the disjoint resolution may end shorter).
    assert np.median(np.bincount(labels[labels >= 0])) >= 3
    precision, _ = track_precision_recall(labels, truth)
    assert precision >= 0.9


def test_merged_labels_chain_overlapping_multi_features_one_feature_per_image():
    from colmap_multimatch.game import merge_labels

    image_index = np.array([0, 1, 2, 3, 1, 0, 2])
    # {0,1,2} and {2,3} share feature 2: one track {0,1,2,3}. {4,5,6} shares feature 6's image
    # 2 with the track but no feature: its own track. {3, 4}: joining would put features 1
    # and 4 (both image 1) in one track, so 4 stays where it is.
    members = np.array([[0, 1, 2], [2, 3, -1], [4, 5, 6], [3, 4, -1]])
    labels = merge_labels(members, np.array([0.9, 0.8, 0.7, 0.6]), image_index, 4)
    assert labels[0] == labels[1] == labels[2] == labels[3]
    assert labels[4] == labels[5] == labels[6] != labels[0]
    assert_track_invariants(labels, image_index)
    # Merging never splits what disjoint resolution keeps together.
    assert set(np.unique(labels)) == {0, 1}


def test_query_share_finds_the_querys_own_multi_feature():
    """Two coherent cliques among the hypotheses: a tight one not holding the query and a
    looser one holding it. From the barycentre the dynamics pick the tighter clique; started
    at the query they keep the query's."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=16)
    b = rng.normal(size=16)
    rows = [a,                                      # 0: query, image 0
            a + 0.25 * rng.normal(size=16) / 4,      # 1: image 1, the query's point
            b, b + 0.01,                             # 2, 3: images 1 and 2, a tight pair
            b + 0.012 * rng.normal(size=16),         # 4: image 3
            a + 0.25 * rng.normal(size=16) / 4]      # 5: image 2, the query's point
    descriptors = _unit(rows)
    images = np.array([0, 1, 1, 2, 3, 2])
    hypotheses = np.array([[0, 1, 2, 3, 4, 5]])
    from_barycentre, _ = play_selection_games(hypotheses, descriptors, images, sigma_a=0.2)
    from_query, _ = play_selection_games(hypotheses, descriptors, images, sigma_a=0.2,
                                         query_share=0.5)
    assert 0 not in from_barycentre[0]
    assert set(from_query[0][from_query[0] >= 0]) == {0, 1, 5}


def test_hybrid_was_removed_with_a_message():
    with pytest.raises(ValueError, match="removed"):
        Method("hybrid")

