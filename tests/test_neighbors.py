"""colmap_multimatch.neighbors (k-NN graph, distinctiveness) and colmap_multimatch.features."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _helpers import clustered, quantised, random_unit, stored_rows
from colmap_multimatch import FeatureSet, NeighborBackend, NeighborOptions, neighbors
from colmap_multimatch.features import UnitRows, keypoints_from_colmap
from colmap_multimatch.neighbors import (
    MAX_DISTINCTIVENESS,
    add_reverse_edges,
    assign_cells,
    build_knn_graph,
    group_neighbors,
)


def brute_force(descriptors, offsets):
    x = descriptors.astype(np.float64)
    squared = (x * x).sum(1)[:, None] + (x * x).sum(1)[None, :] - 2.0 * x @ x.T
    d = np.sqrt(np.maximum(squared, 0.0))
    np.fill_diagonal(d, np.inf)
    image = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    own = np.where(image[:, None] == image[None, :], d, np.inf).min(axis=1)
    own = np.minimum(own, MAX_DISTINCTIVENESS)
    return d, own


def test_max_distinctiveness_bounds_every_distance_of_sift_like_rows():
    """No two non-negative unit rows are further apart than MAX_DISTINCTIVENESS, and two
    with disjoint support are exactly that far: the bound is the tightest."""
    rng = np.random.default_rng(1)
    rows = random_unit(rng, 300, dim=16)
    gaps = np.linalg.norm(rows[:, None] - rows[None], axis=2)
    assert gaps.max() <= MAX_DISTINCTIVENESS + 1e-6
    disjoint = np.zeros((2, 16), np.float32)
    disjoint[0, :8], disjoint[1, 8:] = rng.random(8), rng.random(8)
    disjoint /= np.linalg.norm(disjoint, axis=1, keepdims=True)
    assert np.linalg.norm(disjoint[0] - disjoint[1]) == pytest.approx(MAX_DISTINCTIVENESS)


def test_exact_graph_equals_brute_force():
    rng = np.random.default_rng(0)
    counts = [40, 25, 1, 33, 0, 30]  # includes a one-feature image and an empty one
    per_image = [random_unit(rng, n) for n in counts]
    fs = FeatureSet.from_arrays(per_image)
    k = 12
    graph = build_knn_graph(fs.descriptors, fs.offsets, NeighborOptions(num_neighbors=k,
                                                                        backend=NeighborBackend.EXACT))
    d, own = brute_force(fs.descriptors, fs.offsets)
    n = fs.num_features
    assert graph.indices.shape == (n, k) and graph.distances.shape == (n, k)
    assert graph.indices.dtype == np.int32  # the lists in half the bytes (index_dtype)
    assert not (graph.indices == np.arange(n)[:, None]).any(), "a point is its own neighbor"
    expected_idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    expected_dist = np.take_along_axis(d, expected_idx, axis=1)
    np.testing.assert_allclose(graph.distances, expected_dist, atol=1e-5)
    # Reported distances are the true distances of the reported indices.
    np.testing.assert_allclose(np.take_along_axis(d, graph.indices, axis=1), graph.distances,
                               atol=1e-5)
    np.testing.assert_allclose(graph.distinctiveness, own, atol=1e-5)
    # The single feature of image 2 has the maximum distinctiveness.
    assert graph.distinctiveness[fs.offsets[2]] == pytest.approx(MAX_DISTINCTIVENESS)


def test_exact_graph_pads_when_fewer_points_than_neighbors():
    rng = np.random.default_rng(1)
    fs = FeatureSet.from_arrays([random_unit(rng, 2), random_unit(rng, 3)])
    graph = build_knn_graph(fs.descriptors, fs.offsets,
                            NeighborOptions(num_neighbors=10, backend=NeighborBackend.EXACT))
    assert graph.indices.shape == (5, 10)
    assert (graph.indices[:, :4] >= 0).all() and (graph.indices[:, 4:] == -1).all()
    assert np.isfinite(graph.distances[:, :4]).all() and np.isinf(graph.distances[:, 4:]).all()
    for row in range(5):
        assert sorted(graph.indices[row, :4].tolist()) == [j for j in range(5) if j != row]


def test_exact_graph_with_duplicates():
    u = np.ones((1, 8), np.float32)
    rng = np.random.default_rng(2)
    # Image 0: u three times and one other descriptor; image 1: u once.
    fs = FeatureSet.from_arrays([np.vstack([u, u, u, random_unit(rng, 1, 8)]), u])
    graph = build_knn_graph(fs.descriptors, fs.offsets,
                            NeighborOptions(num_neighbors=3, backend=NeighborBackend.EXACT))
    assert not (graph.indices == np.arange(5)[:, None]).any()
    np.testing.assert_allclose(graph.distinctiveness[:3], 0.0, atol=1e-6)  # identical twins
    assert graph.distinctiveness[4] == pytest.approx(MAX_DISTINCTIVENESS)  # alone in image 1
    for row in (0, 1, 2, 4):  # the three other copies of u are the nearest, at distance 0
        assert set(graph.indices[row].tolist()) == {0, 1, 2, 4} - {row}
        np.testing.assert_allclose(graph.distances[row], 0.0, atol=1e-6)


def test_exact_graph_with_more_duplicates_than_neighbors():
    """12 identical descriptors (one per image), k = 5: the query itself is never among its
    neighbors, even where the search returned 6 other copies and not the query."""
    fs = FeatureSet.from_arrays([np.ones((1, 8))] * 12)
    graph = build_knn_graph(fs.descriptors, fs.offsets,
                            NeighborOptions(num_neighbors=5, backend=NeighborBackend.EXACT))
    assert graph.indices.shape == (12, 5)
    assert not (graph.indices == np.arange(12)[:, None]).any()
    assert (graph.indices >= 0).all()
    assert all(np.unique(row).size == 5 for row in graph.indices)
    np.testing.assert_allclose(graph.distances, 0.0, atol=1e-6)


def test_empty_graph():
    graph = build_knn_graph(np.zeros((0, 128), np.float32), np.zeros(1, np.int64),
                            NeighborOptions(num_neighbors=5))
    assert graph.indices.shape == (0, 5) and graph.distinctiveness.shape == (0,)


def test_graph_indices_are_int32_while_every_row_fits():
    assert neighbors.choose_index_dtype(0) == np.int32
    assert neighbors.choose_index_dtype(2**31 - 2) == np.int32  # rows 0 .. 2^31 - 3, and -1
    assert neighbors.choose_index_dtype(2**31) == np.int64
    assert build_knn_graph(np.zeros((0, 8), np.float32), np.zeros(1, np.int64)).indices.dtype \
        == np.int32


def test_ivf_graph_is_a_valid_approximation_and_deterministic():
    rng = np.random.default_rng(3)
    fs = clustered(rng, num_images=6, num_clusters=400)
    n, k = fs.num_features, 8
    ivf = NeighborOptions(num_neighbors=k, backend=NeighborBackend.IVF)
    graph = build_knn_graph(fs.descriptors, fs.offsets, ivf, seed=5)
    again = build_knn_graph(fs.descriptors, fs.offsets, ivf, seed=5)
    assert np.array_equal(graph.indices, again.indices)
    assert np.array_equal(graph.distances, again.distances)
    assert np.array_equal(graph.distinctiveness, again.distinctiveness)

    assert graph.indices.shape == (n, k) and graph.indices.dtype == np.int32
    valid = graph.indices >= 0
    assert not (graph.indices == np.arange(n)[:, None]).any()
    assert np.isinf(graph.distances[~valid]).all()
    true = np.linalg.norm(fs.descriptors[:, None, :]
                          - fs.descriptors[np.where(valid, graph.indices, 0)], axis=2)
    np.testing.assert_allclose(graph.distances[valid], true[valid], atol=1e-4)
    for row in range(n):  # nearest first, the -1 padding (if any) last
        dist = graph.distances[row][valid[row]]
        assert (np.diff(dist) >= -1e-6).all(), "not sorted nearest first"
        assert valid[row][:dist.size].all()
    # Distinctiveness: an upper bound of the exact one (a subset of the image is searched),
    # at most MAX_DISTINCTIVENESS.
    _, own = brute_force(fs.descriptors, fs.offsets)
    assert (graph.distinctiveness >= own - 1e-5).all()
    assert (graph.distinctiveness <= MAX_DISTINCTIVENESS + 1e-6).all()
    # On well separated clusters, the nearest neighbor (a copy of the same centre in
    # another image) is found for most points.
    exact = build_knn_graph(fs.descriptors, fs.offsets,
                            NeighborOptions(num_neighbors=k, backend=NeighborBackend.EXACT))
    recall = np.mean(graph.indices[:, 0] == exact.indices[:, 0])
    assert recall >= 0.8, recall


def test_a_group_of_cells_lists_the_k_nearest_by_distance_then_position_as_all_pairs_do():
    """group_neighbors (one partition of the IVF join) against every listed descriptor
    compared with every query of its cell in numpy, with the kernel's float32 operations:
    the same k nearest, ties (duplicate rows) to the earlier listed, the query itself left
    out, -1 / inf past the listed, and the nearest listed of the query's own image."""
    rng = np.random.default_rng(21)
    num_rows, k = 400, 12
    # uint8 rows as stored (SIFT), as the join takes them: exact integer Gram entries, each
    # scaled by both rows' 1 / norm, unit squared norms. Few distinct rows: exact duplicates,
    # so equal distances, in every cell.
    block = rng.integers(0, 40, (60, 16)).astype(np.float32)[rng.integers(0, 60, num_rows)]
    scale = (1.0 / np.linalg.norm(block, axis=1)).astype(np.float32)
    norms = np.ones(num_rows, np.float32)
    image_of = rng.integers(0, 5, num_rows).astype(np.int64)
    member_ids = rng.permutation(10 * num_rows)[:num_rows].astype(np.int64)
    sizes_q = np.array([30, 1, 0, 45, 7])
    sizes_l = np.array([90, 6, 20, 150, 9])  # the cell of 6 lists fewer than k
    queries, listed = [], []
    for q_size, l_size in zip(sizes_q, sizes_l):
        cell_listed = rng.choice(num_rows, l_size, replace=False)
        listed.append(cell_listed)
        queries.append(cell_listed[:q_size])  # every query is listed in its own cell
    query_start = np.r_[0, np.cumsum(sizes_q)].astype(np.int64)
    listed_start = np.r_[0, np.cumsum(sizes_l)].astype(np.int64)
    cell_queries, cell_listed = np.concatenate(queries), np.concatenate(listed)
    indices, distances, own = group_neighbors(block, member_ids, image_of, cell_queries,
                                               query_start, cell_listed, listed_start, k,
                                               norms, scale)
    ties = 0
    for c in range(sizes_q.size):
        rows = np.arange(query_start[c], query_start[c + 1])
        cell = listed[c]
        for out, query in zip(rows, queries[c]):
            gram = block[cell] @ block[query]
            d = np.maximum(norms[query] + norms[cell]
                           - np.float32(2.0) * gram * (scale[query] * scale[cell]),
                           np.float32(0.0))
            d[cell == query] = np.inf
            order = np.lexsort((np.arange(cell.size), d))[:k]
            order = order[np.isfinite(d[order])]
            expected = np.full(k, -1)
            expected[:order.size] = member_ids[cell[order]]
            assert np.array_equal(indices[out], expected)
            expected_d = np.full(k, np.inf, np.float32)
            expected_d[:order.size] = np.sqrt(d[order].astype(np.float64))
            assert np.array_equal(distances[out], expected_d)
            same = (image_of[cell] == image_of[query]) & np.isfinite(d)
            assert own[out] == (np.float32(np.sqrt(np.float64(d[same].min())))
                                if same.any() else np.inf)
            ties += int((np.diff(d[order]) == 0).sum())
    assert ties > 10  # duplicates did tie within the lists: the order rule was tested


def test_cells_are_the_nearest_centroids_in_float64_ties_to_the_lower_cell():
    """The quantiser's assignment (a Dask task or here): each row's m nearest centroids by
    the float64 distance, ties (a duplicated centroid) to the lower cell, whatever faiss's
    float32 search proposed; uint8 rows as stored give the cells of their unit rows."""
    rng = np.random.default_rng(8)
    raw = rng.integers(0, 60, (3000, 16)).astype(np.uint8)
    rows = UnitRows(raw, np.linalg.norm(raw.astype(np.float32), axis=1, keepdims=True))
    centroids = random_unit(rng, 50, dim=16)
    centroids[7] = centroids[31]  # a tie in every row: cell 7 ranks first
    m = 4
    cells = assign_cells(centroids, rows[:], None, m)
    assert np.array_equal(assign_cells(centroids, raw, rows.norms, m), cells)
    x = rows[:].astype(np.float64)
    d = ((x[:, None, :] - centroids[None].astype(np.float64)) ** 2).sum(axis=2)
    expected = np.lexsort((np.broadcast_to(np.arange(50), d.shape), d), axis=1)[:, :m]
    agree = (cells == expected).all(axis=1)
    # numpy sums in another order: only rows with a near tie may rank otherwise
    near = np.sort(d, axis=1)
    assert agree.mean() > 0.99
    assert (np.abs(near[~agree, 1:m + 1] - near[~agree, :m]) < 1e-12).any(axis=1).all()
    assert ((cells == 31).any(axis=1) <= (cells == 7).any(axis=1)).all()


def test_reverse_edges_make_the_graph_symmetric_top_k():
    """After the IVF join, every edge q -> b nearer than b's k-th neighbor is in b's list
    too (nothing found is lost to b), each list sorted, without duplicates or itself; and
    a reverse edge within one image bounds b's distinctiveness."""
    rng = np.random.default_rng(8)
    fs = clustered(rng, num_images=5, num_clusters=300)
    k = 6
    given = build_knn_graph(fs.descriptors, fs.offsets, NeighborOptions(
        num_neighbors=k, backend=NeighborBackend.IVF, ivf_reverse_edges=False), seed=1)
    indices, distances = given.indices.copy(), given.distances.copy()
    distinctiveness = given.distinctiveness.copy()
    image_of = fs.image_index.astype(np.int64)
    add_reverse_edges(indices, distances, distinctiveness, image_of)
    assert (indices != given.indices).any()  # the join alone was not symmetric
    listed = {(b, q) for b in range(indices.shape[0]) for q in indices[b] if q >= 0}
    for q in range(indices.shape[0]):
        for b, d in zip(given.indices[q], given.distances[q]):
            if b >= 0 and d < distances[b, -1]:
                assert (b, q) in listed
            if b >= 0 and image_of[b] == image_of[q]:
                assert distinctiveness[b] <= d
    assert (distances[:, 1:] >= distances[:, :-1]).all()
    assert not (indices == np.arange(indices.shape[0])[:, None]).any()
    for row in indices:
        found = row[row >= 0]
        assert np.unique(found).size == found.size
    # The lists only gain nearer neighbors, and the option gives this very graph.
    assert (distances <= given.distances).all()
    with_them = build_knn_graph(fs.descriptors, fs.offsets, NeighborOptions(
        num_neighbors=k, backend=NeighborBackend.IVF, ivf_reverse_edges=True), seed=1)
    np.testing.assert_array_equal(with_them.indices, indices)
    np.testing.assert_array_equal(with_them.distances, distances)


# --------------------------------------------------------------------------- FeatureSet


def test_feature_set_from_arrays():
    rng = np.random.default_rng(4)
    per_image = [rng.random((3, 16)) * 500, np.zeros((0, 16)), rng.random((2, 16)) * 3]
    per_image[0][1] = 0.0  # an all-zero row stays zero
    fs = FeatureSet.from_arrays(per_image, image_ids=[4, 7, 9], camera_ids=[1, 1, 2],
                                image_names=["a", "b", "c"])
    assert fs.num_features == 5 and fs.num_images == 3
    assert fs.descriptors.dtype == np.float32 and fs.descriptors.shape == (5, 16)
    norms = np.linalg.norm(fs.descriptors, axis=1)
    np.testing.assert_allclose(norms[[0, 2, 3, 4]], 1.0, rtol=1e-5)
    assert norms[1] == 0.0
    np.testing.assert_allclose(fs.descriptors[0], per_image[0][0] / np.linalg.norm(per_image[0][0]),
                               rtol=1e-5)
    assert fs.offsets.tolist() == [0, 3, 3, 5]
    assert fs.image_index.tolist() == [0, 0, 0, 2, 2]
    assert fs.keypoint_index.tolist() == [0, 1, 2, 0, 1]
    assert fs.image_ids.tolist() == [4, 7, 9] and fs.camera_ids.tolist() == [1, 1, 2]
    assert fs.image_names == ["a", "b", "c"]
    assert fs.keypoints.shape == (5, 4)


def test_feature_set_of_some_images_is_those_images():
    rng = np.random.default_rng(5)
    counts = [3, 0, 4, 2]
    raw = [rng.integers(0, 256, (n, 8)).astype(np.uint8) for n in counts]
    keypoints = [rng.random((n, 4)).astype(np.float32) * 100 for n in counts]
    whole = FeatureSet.from_arrays(raw, keypoints, image_ids=[2, 5, 6, 9], camera_ids=[1, 1, 2, 2],
                                   image_names=["a", "b", "c", "d"], focal_lengths=[1, 2, 3, 4])
    as_stored = UnitRows(np.concatenate(raw), np.linalg.norm(
        np.concatenate(raw).astype(np.float32), axis=1, keepdims=True))
    for descriptors in (whole.descriptors, as_stored):
        fs = dataclasses.replace(whole, descriptors=descriptors)
        part, rows = fs.images(np.array([0, 2, 3]))
        assert rows.tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8]
        part, rows = fs.images(np.array([1, 3]))
        assert rows.tolist() == [7, 8]
        assert part.offsets.tolist() == [0, 0, 2] and part.image_index.tolist() == [1, 1]
        assert part.image_ids.tolist() == [5, 9] and part.camera_ids.tolist() == [1, 2]
        assert part.image_names == ["b", "d"] and part.focal_lengths.tolist() == [2, 4]
        assert type(part.descriptors) is type(descriptors)
        np.testing.assert_array_equal(np.asarray(part.descriptors), np.asarray(descriptors)[7:])
        np.testing.assert_array_equal(part.keypoints, keypoints[3])
        np.testing.assert_array_equal(part.keypoint_index, [0, 1])
        np.testing.assert_array_equal(part.normalized_coords, fs.normalized_coords[7:])


def test_feature_set_rejects_bad_input():
    with pytest.raises(ValueError, match="mixed"):
        FeatureSet.from_arrays([np.ones((2, 64)), np.ones((2, 128))])
    with pytest.raises(ValueError):
        FeatureSet.from_arrays([np.ones((2, 8))], [np.zeros((3, 2))])  # counts differ


def test_feature_set_empty():
    fs = FeatureSet.from_arrays([])
    assert fs.num_features == 0 and fs.num_images == 0 and fs.offsets.tolist() == [0]


def test_keypoints_from_colmap():
    scale, angle = 3.0, 0.4
    a11, a12 = scale * np.cos(angle), -scale * np.sin(angle)
    a21, a22 = scale * np.sin(angle), scale * np.cos(angle)
    rows = np.array([[10.0, 20.0, a11, a12, a21, a22]])
    np.testing.assert_allclose(keypoints_from_colmap(rows), [[10, 20, scale, angle]], rtol=1e-6)
    np.testing.assert_allclose(keypoints_from_colmap(np.array([[1.0, 2.0, 5.0, -1.0]])),
                               [[1, 2, 5, -1]])
    out = keypoints_from_colmap(np.array([[1.0, 2.0]]))
    assert out.shape == (1, 4) and out[0, :2].tolist() == [1.0, 2.0]
    with pytest.raises(ValueError):
        keypoints_from_colmap(np.zeros((2, 3)))


def test_uint8_rows_give_the_float32_unit_rows_and_the_same_graph():
    """UnitRows (uint8 kept) and the float32 unit rows give the same values, and the same
    k-NN graph up to rounding: uint8 rows are joined on exact Gram matrices of the stored
    values (the same on any BLAS, any threads), scaled by the norms."""
    from colmap_multimatch import NeighborBackend, NeighborOptions
    from colmap_multimatch.features import FeatureSet
    from colmap_multimatch.neighbors import build_knn_graph

    rng = np.random.default_rng(11)
    centres = rng.integers(0, 120, (2000, 128))
    per_image = [np.clip(centres[rng.permutation(2000)] + rng.integers(-6, 7, (2000, 128)),
                         0, 255).astype(np.uint8) for _ in range(5)]
    per_image[2][7] = 0  # an all-zero row stays zero
    as_float = FeatureSet.from_arrays([d.astype(np.float32) for d in per_image])
    builder = FeatureSet.builder([2000] * 5, 128, raw_dtype=np.uint8)
    for i, d in enumerate(per_image):
        builder.add(i, d)
    as_raw = builder.build()
    np.testing.assert_array_equal(np.asarray(as_raw.descriptors), as_float.descriptors)
    ivf = NeighborOptions(num_neighbors=8, backend=NeighborBackend.IVF)
    here = build_knn_graph(as_float.descriptors, as_float.offsets, ivf, seed=2)
    raw = build_knn_graph(as_raw.descriptors, as_raw.offsets, ivf, seed=2)
    same = raw.indices == here.indices
    assert same.mean() > 0.99  # near-ties may swap
    np.testing.assert_allclose(raw.distances[same], here.distances[same], atol=1e-4)
    np.testing.assert_allclose(raw.distinctiveness, here.distinctiveness, atol=1e-4)
    # Against the brute force on the unit rows (the graph's distances, IVF recall aside).
    d, _ = brute_force(as_float.descriptors, as_float.offsets)
    found = raw.indices >= 0
    rows = np.broadcast_to(np.arange(d.shape[0])[:, None], raw.indices.shape)
    np.testing.assert_allclose(raw.distances[found], d[rows[found], raw.indices[found]],
                               atol=1e-4)


def test_map_tasks_on_threads_keeps_the_order_and_runs_them_at_once():
    import threading

    from colmap_multimatch import cluster

    together = threading.Barrier(2, timeout=10)  # broken unless two calls overlap

    def call(i):
        if i < 2:
            together.wait()
        return i * i, threading.current_thread().name

    results = list(cluster.map_tasks(call, [(i,) for i in range(7)], threads=2, window=3))
    assert [r[0] for r in results] == [i * i for i in range(7)]
    assert all(r[1].startswith("colmap-multimatch") for r in results)


def test_the_in_process_join_on_threads_finds_the_one_thread_graph():
    import numba

    import colmap_multimatch.game  # noqa: F401  (numba's threading layer as the matcher's)

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one numba thread: the join has no pool to run on")
    rng = np.random.default_rng(4)
    fs = clustered(rng, num_images=8, num_clusters=3000, dim=32, noise=0.03)
    descriptors = stored_rows(quantised(fs.descriptors))  # exact Gram matrices
    ivf = NeighborOptions(num_neighbors=10, backend=NeighborBackend.IVF, ivf_lists_per_sqrt=1.0)
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        assert neighbors.join_threads(None, 5) == 1
        alone = build_knn_graph(descriptors, fs.offsets, ivf, seed=3)
    finally:
        numba.set_num_threads(threads)
    assert neighbors.join_threads(None, 5) == min(threads, 5) > 1
    pooled = build_knn_graph(descriptors, fs.offsets, ivf, seed=3)
    assert (alone.indices >= 0).mean() > 0.99
    np.testing.assert_array_equal(pooled.indices, alone.indices)
    np.testing.assert_array_equal(pooled.distances, alone.distances)
    np.testing.assert_array_equal(pooled.distinctiveness, alone.distinctiveness)


def test_pair_distances_of_stored_rows_are_those_of_the_unit_rows():
    """pair_distances on uint8 rows as stored (integer sums, no float copy) gives the squared
    distances of their float32 unit rows, an all-zero row (norm 1) included; float rows go
    through the blocked path."""
    from colmap_multimatch.neighbors import compute_pair_distances

    rng = np.random.default_rng(5)
    raw = rng.integers(0, 256, (300, 128)).astype(np.uint8)
    raw[:50] = raw[50:100] // 3 + rng.integers(0, 4, (50, 128)).astype(np.uint8)  # near pairs
    raw[7] = 0
    rows = stored_rows(raw)
    unit = np.asarray(rows)
    a = rng.integers(0, 300, 5000)
    b = rng.integers(0, 300, 5000)
    a[:50], b[:50] = np.arange(50), np.arange(50, 100)
    a[50], b[50], a[51], b[51] = 7, 8, 9, 9  # the zero row; a row and itself
    expected = ((unit[a].astype(np.float64) - unit[b]) ** 2).sum(axis=1)
    got = compute_pair_distances(rows, a, b)
    assert got.dtype == np.float32 and got.shape == (5000,)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    assert got[51] == 0.0 and abs(got[50] - 1.0) < 1e-6  # |0 - y/|y||^2 = 1
    np.testing.assert_allclose(compute_pair_distances(unit, a, b), expected, rtol=1e-5, atol=1e-6)
    assert compute_pair_distances(rows, a[:0], b[:0]).shape == (0,)


_BOUNDS_CHECKED_JOIN = """
import numpy as np
from colmap_multimatch import FeatureSet, NeighborBackend, NeighborOptions
from colmap_multimatch.neighbors import group_neighbors, knn_graph
rng = np.random.default_rng(0)
builder = FeatureSet.builder([300] * 8, 128, raw_dtype=np.uint8)  # rows as the reader keeps them
for image in range(8):
    builder.add(image, rng.integers(0, 120, (300, 128)).astype(np.uint8))
fs = builder.build()
options = NeighborOptions(num_neighbors=8, backend=NeighborBackend.IVF, ivf_reverse_edges=True)
graph = knn_graph(fs.descriptors, fs.offsets, options, seed=0)
block = np.asarray(fs.descriptors)[:600]  # float unit rows
rows = np.arange(600)
cells = (np.array([0, 250, 600]), np.array([0, 400, 900]))
listed = np.r_[rows[:400], rows[100:]]
for serial in (False, True):  # one cell per thread, and a pool's thread
    group_neighbors(block, rows, rows // 300, rows, cells[0], listed, cells[1], 8,
                     serial=serial)
print("in bounds", int((graph.indices >= 0).sum()))
"""


def test_the_inverted_file_join_stays_in_its_arrays_bounds(tmp_path):
    """numba checks no index unless told: compiled with NUMBA_BOUNDSCHECK=1 (in a cache of its
    own), the join's kernels raise IndexError on any access outside an array. The query's own
    entry (an infinite distance) once indexed one past the selection's histogram."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    child = subprocess.run([sys.executable, "-c", _BOUNDS_CHECKED_JOIN], env=env,
                           capture_output=True, text=True, timeout=600)
    assert child.returncode == 0, child.stderr[-3000:]
    assert "in bounds" in child.stdout
