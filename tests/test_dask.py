"""The heavy stages on Dask (colmap_multimatch.cluster): a LocalCluster of 2 worker
processes computes exactly what this process computes."""

from __future__ import annotations

import numpy as np
import pytest

from _helpers import (
    as_learned_descriptors,
    clustered,
    copy_database,
    exact_options,
    huge_page_advice,
    quantised,
    read_raw_pairs,
    read_two_view_configs,
    stored_rows,
    two_views,
)
from colmap_multimatch import (
    DaskOptions,
    NeighborBackend,
    NeighborOptions,
    cluster,
    guided,
    match_database,
)
from colmap_multimatch.geometry import PairGeometry, estimate_pair_geometry
from colmap_multimatch.neighbors import build_knn_graph

pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def client():
    with cluster.connect(DaskOptions(num_workers=2)) as client:
        yield client


def test_local_cluster_has_the_workers_asked_for(client):
    assert cluster.count_workers(client) == 2
    assert cluster.count_workers(None) == 1


def test_local_workers_use_base_pages_as_the_matcher_does(client):
    assert set(client.run(huge_page_advice).values()) == {False}


def test_map_tasks_keeps_the_order_and_runs_on_the_workers(client):
    import os

    values = [(np.full(20_000, i, np.float64), i) for i in range(9)]  # scattered arrays
    results = list(cluster.map_tasks(lambda x, i: (float(x.sum()), i, os.getpid()), values,
                                     client, window=3))
    assert [r[1] for r in results] == list(range(9))
    assert [r[0] for r in results] == [20_000.0 * i for i in range(9)]
    assert os.getpid() not in {r[2] for r in results}
    assert list(cluster.map_tasks(lambda i: i * i, [(i,) for i in range(4)])) == [0, 1, 4, 9]


def test_ivf_graph_on_dask_is_the_in_process_graph(client):
    rng = np.random.default_rng(4)
    fs = clustered(rng, num_images=8, num_clusters=3000, dim=32, noise=0.03)
    ivf = NeighborOptions(num_neighbors=10, backend=NeighborBackend.IVF, ivf_lists_per_sqrt=1.0)
    # uint8 rows (as read from a database): exact Gram matrices, so the worker's BLAS (one
    # thread there, two here: other summation orders) finds the very same distances.
    descriptors = stored_rows(quantised(fs.descriptors))
    here = build_knn_graph(descriptors, fs.offsets, ivf, seed=3)
    there = build_knn_graph(descriptors, fs.offsets, ivf, seed=3, client=client)
    # 24 000 points in ~155 cells: several partitions (groups of cells), so the tasks'
    # blocks of member rows are really mapped back.
    assert (here.indices >= 0).mean() > 0.99
    np.testing.assert_array_equal(there.indices, here.indices)
    np.testing.assert_array_equal(there.distances, here.distances)
    np.testing.assert_array_equal(there.distinctiveness, here.distinctiveness)


def test_pair_geometry_on_dask_is_the_in_process_geometry(client):
    rng = np.random.default_rng(5)
    views = [two_views(rng, 150 + 40 * i)[:2] for i in range(4)]  # four image pairs
    points = np.vstack([p for pair in views for p in pair])
    sizes = [p.shape[0] for pair in views for p in pair]
    image_index = np.repeat(np.arange(8), sizes)
    start = np.r_[0, np.cumsum(sizes)]
    a = np.concatenate([start[2 * i] + np.arange(sizes[2 * i]) for i in range(4)])
    b = np.concatenate([start[2 * i + 1] + np.arange(sizes[2 * i]) for i in range(4)])
    here = estimate_pair_geometry(points, image_index, 8, a, b, max_error=1.5,
                                  min_num_inliers=20)
    there = estimate_pair_geometry(points, image_index, 8, a, b, max_error=1.5,
                                   min_num_inliers=20, client=client)
    assert here.num_pairs == 4
    np.testing.assert_array_equal(there.keys, here.keys)
    np.testing.assert_array_equal(there.fundamentals, here.fundamentals)
    np.testing.assert_array_equal(there.num_inliers, here.num_inliers)


def test_guided_matching_on_dask_is_the_in_process_search(client, monkeypatch):
    rng = np.random.default_rng(8)
    n = 200
    p0, p1, f = two_views(rng, n)
    base = rng.random((n, 64))
    views = [np.clip(base + rng.normal(0, 0.03, base.shape), 0, 1) for _ in range(4)]
    raw = np.vstack([np.round(v * 255).astype(np.uint8) for v in views])
    descriptors = stored_rows(raw)
    # Images 0 and 3 at the first camera, 1 and 2 at the second: every pair but (0, 3) and
    # (1, 2) has a geometry, with its own inlier count (the pair budget has a choice).
    points = np.vstack([p0, p1, p1, p0])
    offsets = np.arange(5) * n
    geometry = PairGeometry.from_pairs(4, [(0, 1), (0, 2), (3, 1), (3, 2)], [f, f, f, f],
                                       [90, 60, 80, 70])
    queries = rng.random(4 * n) < 0.6
    neighbors = rng.integers(-1, 4 * n, (4 * n, 6))
    monkeypatch.setattr(guided, "_PAIRS_PER_BATCH", 1)  # one task per image pair
    for settings in ({}, {"neighbors": neighbors, "max_listed": 0},  # the default
                     {"neighbors": neighbors, "max_listed": 1},
                     {"neighbors": neighbors, "max_listed": 0, "listed_on_band": True},
                     {"max_pairs": 1}):
        here = guided.match_guided(points, descriptors, offsets, queries, geometry,
                                   max_error=3.0, max_ratio=0.8, **settings)
        there = guided.match_guided(points, descriptors, offsets, queries, geometry,
                                    max_error=3.0, max_ratio=0.8, client=client, **settings)
        assert here[0].size > 50
        for mine, theirs in zip(here, there):
            np.testing.assert_array_equal(theirs, mine)


@pytest.mark.parametrize("learned", [False, True], ids=["sift", "learned"])
def test_match_database_on_a_local_cluster_writes_the_same_matches(box_db, tmp_path, learned):
    """SIFT's uint8 rows, and a learned descriptor's float32 rows (other kernels, and Gram
    matrices of floats on the workers' one BLAS thread): the same matches as in process."""
    mine = copy_database(box_db, tmp_path / "here.db")
    other = copy_database(box_db, tmp_path / "dask.db")
    if learned:
        for path in (mine, other):
            as_learned_descriptors(path)
    ivf = NeighborOptions(backend=NeighborBackend.IVF)  # the partitioned k-NN graph
    here = match_database(mine, exact_options(neighbors=ivf))
    there = match_database(other, exact_options(neighbors=ivf,
                                                dask=DaskOptions(num_workers=2)))
    assert here.num_matches_written > 1000
    assert there.num_matches_written == here.num_matches_written
    raw_here, raw_there = read_raw_pairs(mine), read_raw_pairs(other)
    assert raw_here.keys() == raw_there.keys()
    for pair in raw_here:
        np.testing.assert_array_equal(raw_there[pair], raw_here[pair])
    assert read_two_view_configs(other) == read_two_view_configs(mine)
    assert not list(tmp_path.glob("*dask*scratch*"))


def test_dask_options_are_checked():
    with pytest.raises(ValueError, match="num_workers"):
        DaskOptions(num_workers=-1).check()
    with pytest.raises(ValueError, match="one or the other"):
        DaskOptions(num_workers=2, scheduler_address="tcp://127.0.0.1:1").check()
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        with cluster.connect(DaskOptions(scheduler_address="tcp://127.0.0.1:9")):
            pass
