"""Exact ground truth from pycolmap.synthesize_dataset: track precision and recall of the
matcher, and match_database's written rows against match_features and its summary."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from _helpers import (
    as_learned_descriptors,
    as_sets,
    assert_summary_agrees_with_database,
    assert_track_invariants,
    assert_written_matches_valid,
    exact_options,
    expected_pair_matches,
    huge_page_advice,
    keypoint_counts,
    make_synthetic_database,
    options,
    point3D_ids,
    read_raw_pairs,
    synthesize,
    track_precision_recall,
)
from colmap_multimatch import (
    FeatureSet,
    GeometryOptions,
    MatchSummary,
    NeighborBackend,
    NeighborOptions,
    RematchingOptions,
    _compile_ahead,
    match_database,
    match_features,
    merging,
    pipeline,
)
from colmap_multimatch.database import read_feature_set, read_verified_matches
from colmap_multimatch.evaluate import measure_track_consistency
from colmap_multimatch.geometry import estimate_view_graph
from colmap_multimatch.merging import filter_ratio_test_edges, find_edges_between_tracks
from colmap_multimatch.neighbors import build_knn_graph
from colmap_multimatch.pipeline import find_crowded_components


def test_synthesized_views_of_a_point_have_identical_descriptors(tmp_path):
    """The premise of the ground-truth tests: pycolmap's synthetic features of one 3D point
    share one descriptor, and the keypoint rows are the reconstruction's points2D."""
    path = tmp_path / "raw.db"
    reconstruction = synthesize(path, num_frames=4, num_points3D=60)
    database = pycolmap.Database.open(str(path))
    try:
        descriptors = {i: np.asarray(database.read_descriptors(i).data)
                       for i in reconstruction.images}
        keypoints = {i: np.asarray(database.read_keypoints(i)) for i in reconstruction.images}
    finally:
        database.close()
    assert reconstruction.num_points3D() == 60
    for image_id, image in reconstruction.images.items():
        xy = np.array([p.xy for p in image.points2D])
        np.testing.assert_allclose(keypoints[image_id][:, :2], xy, atol=1e-3)
    for point in reconstruction.points3D.values():
        views = [descriptors[e.image_id][e.point2D_idx] for e in point.track.elements]
        assert len(views) == 4
        assert all(np.array_equal(v, views[0]) for v in views)
    # Distinct points have distinct descriptors.
    first = {pid: descriptors[p.track.elements[0].image_id][p.track.elements[0].point2D_idx]
             for pid, p in reconstruction.points3D.items()}
    assert len({v.tobytes() for v in first.values()}) == len(first)


@pytest.mark.parametrize("noise, backend", [(20.0, "exact"), (60.0, "exact"), (35.0, "ivf")])
def test_ground_truth_precision_and_recall(tmp_path, noise, backend):
    from colmap_multimatch import NeighborBackend, NeighborOptions

    scene = make_synthetic_database(tmp_path / "gt.db", num_frames=8, num_points3D=200,
                                    noise=noise, keep_fraction=0.7, extra_outliers=25, seed=1)
    fs = read_feature_set(scene.database_path)
    truth = scene.labels_of(fs)
    assert (truth >= 0).sum() > 0 and (truth < 0).sum() > 0  # inliers and outliers
    # Sanity of the ground truth: per image, a 3D point appears at most once.
    for k in range(fs.num_images):
        ids = truth[fs.image_index == k]
        ids = ids[ids >= 0]
        assert np.unique(ids).size == ids.size

    opts = options(neighbors=NeighborOptions(backend=NeighborBackend(backend)))
    labels = match_features(fs, opts)
    assert_track_invariants(labels, fs.image_index)
    precision, recall = track_precision_recall(labels, truth)
    assert precision >= 0.9, precision
    assert recall >= 0.8, recall
    # The metric discriminates: labels of a matcher that ignored the descriptors fail it.
    rng = np.random.default_rng(0)
    random_labels = rng.permutation(labels)
    p_random, r_random = track_precision_recall(random_labels, truth)
    assert p_random < 0.5 and r_random < 0.5


def test_match_database_writes_what_match_features_finds(tmp_path):
    scene = make_synthetic_database(tmp_path / "db.db", num_frames=7, num_points3D=150, seed=2)
    path = scene.database_path
    fs = read_feature_set(path)
    labels = match_features(fs, exact_options())
    summary = match_database(path, exact_options())
    assert isinstance(summary, MatchSummary)

    raw = assert_written_matches_valid(path)
    assert as_sets(raw) == expected_pair_matches(labels, fs)

    assert_summary_agrees_with_database(summary, path, raw, fs.num_images, fs.num_features)
    assert summary.geometric_verification is True
    hist = summary.track_length_histogram
    assert summary.num_tracks == sum(hist.values()) == labels.max() + 1
    assert summary.num_features_in_tracks == sum(k * v for k, v in hist.items())
    assert summary.num_features_in_tracks == int((labels >= 0).sum())
    assert summary.num_matches_written == sum(v * k * (k - 1) // 2 for k, v in hist.items())
    assert summary.mean_track_length == pytest.approx(
        summary.num_features_in_tracks / summary.num_tracks)
    assert list(summary.timings) == ["read", *map(pipeline.stage_name, pipeline.STAGES),
                                     "write", "verification", "total"]
    text = summary.summary()
    assert f"tracks: {summary.num_tracks}" in text
    assert summary.todict()["mean_track_length"] == pytest.approx(summary.mean_track_length)

    # Verified inliers are a subset of the written matches; on exact synthetic geometry
    # COLMAP keeps nearly all of them.
    inliers = read_raw_pairs(path, "two_view_geometries")
    raw_sets = as_sets(raw)
    for pair, rows in as_sets(inliers).items():
        assert rows <= raw_sets[pair]
    assert summary.num_inlier_matches >= 0.9 * summary.num_matches_written

    # The written match graph's connected components are exactly the tracks: none
    # conflicted. The same holds for the verified graph (a subgraph).
    counts = keypoint_counts(path)
    consistency = measure_track_consistency(counts, raw)
    assert consistency.num_tracks == summary.num_tracks
    assert consistency.num_conflicted_tracks == 0
    assert consistency.mean_track_length == pytest.approx(summary.mean_track_length)
    num_keypoints, verified = read_verified_matches(path)
    assert num_keypoints == counts
    assert measure_track_consistency(num_keypoints, verified).num_conflicted_tracks == 0

    # Against ground truth: written matches connect views of one 3D point.
    correct = sum(int(((scene.point_ids[a][m[:, 0]] == scene.point_ids[b][m[:, 1]])
                       & (scene.point_ids[a][m[:, 0]] >= 0)).sum()) for (a, b), m in raw.items())
    assert correct >= 0.95 * summary.num_matches_written


def test_match_database_min_track_length(synthetic):
    summary = match_database(synthetic.database_path,
                             exact_options(min_track_length=4, skip_geometric_verification=True))
    assert summary.num_tracks > 0
    assert min(summary.track_length_histogram) >= 4
    consistency = measure_track_consistency(keypoint_counts(synthetic.database_path),
                                            read_raw_pairs(synthetic.database_path))
    assert consistency.num_tracks == summary.num_tracks


def test_match_database_writes_each_images_strongest_pairs(tmp_path):
    """max_pairs_per_image thins the written pairs to each image's strongest: the kept pairs'
    matches are the very rows of the full run, every image keeps its best, no image is cut
    off."""
    runs = {}
    for max_pairs in (0, 3):
        scene = make_synthetic_database(tmp_path / f"{max_pairs}.db", num_frames=12,
                                        num_points3D=150, seed=4)
        summary = match_database(scene.database_path,
                                 exact_options(max_pairs_per_image=max_pairs))
        runs[max_pairs] = (summary, as_sets(read_raw_pairs(scene.database_path)))
    (full_summary, full), (thin_summary, thin) = runs[0], runs[3]
    assert 0 < len(thin) < len(full)
    assert thin_summary.num_pairs_written == len(thin)
    assert thin_summary.num_matches_written < full_summary.num_matches_written
    for pair, rows in thin.items():
        assert rows == full[pair]
    images = {i for pair in full for i in pair}
    for image in images:
        mine = sorted(((len(rows), pair) for pair, rows in full.items() if image in pair),
                      key=lambda item: -item[0])
        assert sum(image in pair for pair in thin) >= min(3, len(mine))
        assert max(len(rows) for pair, rows in thin.items() if image in pair) == mine[0][0]
    assert {i for pair in thin for i in pair} == images


def test_points_of_synthetic_images_are_distinct(synthetic):
    """Helper sanity: truth ids per image are unique and match the reconstruction."""
    for image_id, image in synthetic.reconstruction.images.items():
        ids = synthetic.point_ids[image_id]
        truth = point3D_ids(image)
        assert set(ids[ids >= 0]) <= set(truth[truth >= 0])


@pytest.mark.parametrize("bad", [
    dict(min_track_length=1), dict(num_threads=0), dict(random_seed=-1),
    dict(max_pairs_per_image=-1)])
def test_bad_options_are_rejected_before_touching_the_database(synthetic, bad):
    before = read_raw_pairs(synthetic.database_path)
    with pytest.raises(ValueError) as info:
        match_database(synthetic.database_path, options(**bad))
    assert next(iter(bad)) in str(info.value)
    assert read_raw_pairs(synthetic.database_path) == before


def test_a_crowded_scene_is_matched_again_as_if_it_were_alone(tmp_path):
    """Scene A in one collection with B, a scene of look-alike descriptors (A's, noisy) at
    other places: B's descriptors fill A's k-NN lists and A's tracks break. A's component
    of the view graph is crowded, so it is matched again on its own: the very tracks of A
    matched alone."""
    a = make_synthetic_database(tmp_path / "a.db", num_frames=6, num_points3D=150, seed=1)
    b = make_synthetic_database(tmp_path / "b.db", num_frames=10, num_points3D=300, seed=2)
    per_image = {}
    for name, scene in (("a", a), ("b", b)):
        fs = read_feature_set(scene.database_path)
        bounds = list(zip(fs.offsets[:-1], fs.offsets[1:]))
        per_image[name] = ([fs.descriptors.raw[s:e] for s, e in bounds],
                           [fs.keypoints[s:e] for s, e in bounds])
        if name == "a":
            features_a = fs
    rng = np.random.default_rng(7)
    pool = np.concatenate(per_image["a"][0]).astype(np.float64)
    look_alike = [np.clip(np.rint(pool[rng.integers(0, len(pool), len(d))]
                                  + rng.normal(0.0, 30.0, d.shape)), 0, 255).astype(np.uint8)
                  for d in per_image["b"][0]]
    alone = FeatureSet.from_arrays(*per_image["a"])
    both = FeatureSet.from_arrays(per_image["a"][0] + look_alike,
                                  per_image["a"][1] + per_image["b"][1])
    n = alone.num_features
    truth = a.labels_of(features_a)

    def run(features, share):
        return match_features(features, exact_options(
            neighbors=NeighborOptions(backend=NeighborBackend.EXACT, num_neighbors=10),
            rematching=RematchingOptions(outside_share=share)))

    reference = run(alone, 0.5)
    assert track_precision_recall(reference, truth) == (1.0, 1.0)
    crowded = run(both, 1.0)  # never matched again: B's descriptors break A's tracks
    _, recall = track_precision_recall(crowded[:n], truth)
    assert recall < 0.5, recall
    labels = run(both, 0.5)
    joint = np.unique(np.c_[reference, labels[:n]], axis=0).shape[0]
    assert joint == np.unique(reference).size == np.unique(labels[:n]).size  # one partition
    # No track holds features of both scenes.
    in_a = np.unique(labels[:n][labels[:n] >= 0])
    assert not np.isin(labels[n:], in_a).any()

    # What made it crowded: most of A's k-NN lists point into B.
    graph = build_knn_graph(both.descriptors, both.offsets,
                            NeighborOptions(backend=NeighborBackend.EXACT, num_neighbors=10))
    gate = estimate_view_graph(both, graph, GeometryOptions())
    component, found = find_crowded_components(gate.geometry, graph.indices, both.image_index, 0.5)
    assert np.unique(component[:alone.num_images]).size == 1
    assert component[0] in found
    _, none = find_crowded_components(gate.geometry, graph.indices, both.image_index, 0.99)
    assert none.size == 0


def test_track_merging_takes_only_edges_that_pass_the_ratio_test_both_ways():
    """Lowe's ratio on the k-NN lists (TrackMerging.max_ratio): an edge a -> b is dropped
    where a's list holds another feature of b's image within |a - b| / ratio (repeated
    structure), kept where the list holds none or only farther ones."""
    from types import SimpleNamespace

    rows = np.zeros((5, 4), np.float32)
    rows[0, 0] = 1.0                      # a, image 0
    rows[1, :2] = [1.0, 0.10]             # b, image 1
    rows[2, :2] = [1.0, -0.11]            # c, image 1: b's look-alike, as near to a
    rows[3, :2] = [1.0, 0.50]             # d, image 1: far from a
    rows[4, :3] = [1.0, 0.0, 0.05]        # e, image 2: alone in its image
    features = SimpleNamespace(descriptors=rows, image_index=np.array([0, 1, 1, 1, 2]))
    lists = np.full((5, 3), -1, np.int64)
    lists[0] = [4, 1, 2]                  # a lists e, b and b's look-alike c
    lists[1] = [0, 4, -1]
    lists[4] = [0, 1, 3]

    def passes(a, b, ratio=0.8):
        a, b = np.array([a]), np.array([b])
        distance = ((rows[a] - rows[b]) ** 2).sum(axis=1)
        return bool(filter_ratio_test_edges(features, lists, a, b, distance, ratio)[0])

    assert not passes(0, 1)              # c is within |a - b| / 0.8 of a
    assert passes(0, 1, ratio=0.95)      # ... but not within |a - b| / 0.95: 0.10 / 0.11 < 0.95
    assert passes(0, 4)                  # no other feature of image 2 in a's list
    assert passes(1, 0)                  # b's list holds no other feature of image 0
    lists[0] = [4, 1, 3]                 # a lists d, far, instead of c
    assert passes(0, 1)


def test_edges_between_tracks_are_the_heads_across_tracks_filtered_block_by_block(monkeypatch):
    """The candidate edges of track merging: from each feature in a track to the first k
    of its k-NN list in another track, kept where ``admits`` keeps them; reading the lists
    in blocks of rows (and filtering each block) gives the same edges as one block."""
    rng = np.random.default_rng(3)
    labels = rng.integers(-1, 40, 500)
    lists = rng.integers(-1, 500, (500, 6))
    a, b = find_edges_between_tracks(lists, labels, 3)
    rows, columns = np.nonzero(np.ones((500, 3), bool))
    heads = lists[rows, columns]
    expected = ((labels[rows] >= 0) & (heads >= 0) & (labels[np.maximum(heads, 0)] >= 0)
                & (labels[rows] != labels[np.maximum(heads, 0)]))
    assert sorted(zip(a, b)) == sorted(zip(rows[expected], heads[expected]))
    assert a.dtype == b.dtype == np.int64 and a.size > 0
    # With singletons, also the edges of a feature in no track to one in a track, and back.
    a1, b1 = find_edges_between_tracks(lists, labels, 3, singletons=True)
    own, other = labels[rows], np.where(heads >= 0, labels[np.maximum(heads, 0)], -1)
    expected1 = (heads >= 0) & ((own >= 0) | (other >= 0)) & (own != other)
    assert sorted(zip(a1, b1)) == sorted(zip(rows[expected1], heads[expected1]))
    assert ((labels[a1] < 0) & (labels[b1] >= 0)).any()
    assert ((labels[a1] >= 0) & (labels[b1] < 0)).any()
    assert not ((labels[a1] < 0) & (labels[b1] < 0)).any()

    def even(x, y):
        return (x + y) % 2 == 0

    kept = even(a, b)
    assert 0 < kept.sum() < a.size  # the filter can fail either way
    monkeypatch.setattr(merging, "EDGE_ROWS", 64)
    a2, b2 = find_edges_between_tracks(lists, labels, 3, admits=even)
    np.testing.assert_array_equal(a2, a[kept])
    np.testing.assert_array_equal(b2, b[kept])


def _seen_at_knn_graph(monkeypatch, probe) -> list:
    """A list that gets ``probe()`` each time match_database enters its k-NN stage: the
    process's state while it matches."""
    seen = []
    knn = pipeline.build_knn_graph

    def spying_knn(*args, **kwargs):
        seen.append(probe())
        return knn(*args, **kwargs)

    monkeypatch.setattr(pipeline, "build_knn_graph", spying_knn)
    return seen


def test_the_match_runs_in_base_pages_and_restores_numpys_setting(tmp_path, monkeypatch):
    """numpy's huge-page advice is off during match_database (where a huge page is slow
    to back it costs the matcher a fifth of its time) and as it was afterwards; a user's
    NUMPY_MADVISE_HUGEPAGE is obeyed."""
    from colmap_multimatch import _pages

    seen = _seen_at_knn_graph(monkeypatch, huge_page_advice)
    monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE", raising=False)
    setter = _pages.madvise_setter()
    for before in (True, False):
        setter(before)
        scene = make_synthetic_database(tmp_path / f"pages_{before}.db")
        match_database(scene.database_path, options())
        assert seen[-1] is False
        assert huge_page_advice() is before
    monkeypatch.setenv("NUMPY_MADVISE_HUGEPAGE", "1")
    setter(True)
    with _pages.base_pages():
        assert huge_page_advice() is True


def _thread_counts() -> tuple[int, int, set]:
    import faiss
    import numba
    from threadpoolctl import threadpool_info

    return (numba.get_num_threads(), faiss.omp_get_max_threads(),
            {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"})


def test_num_threads_limits_every_pool_during_the_match_and_restores_them(tmp_path,
                                                                          monkeypatch):
    """num_threads holds for numba, faiss and BLAS while match_database runs (seen from inside
    the k-NN stage, on the inverted file, whose join pool follows numba's count), each
    restored afterwards; one thread writes the matches two do."""
    seen = _seen_at_knn_graph(monkeypatch, _thread_counts)
    before = _thread_counts()
    written = []
    for threads in (1, 2):
        scene = make_synthetic_database(tmp_path / f"threads_{threads}.db", num_frames=6,
                                        num_points3D=120, seed=4)
        match_database(scene.database_path, options(
            num_threads=threads, neighbors=NeighborOptions(backend=NeighborBackend.IVF)))
        assert seen[-1] == (threads, threads, {threads})
        assert _thread_counts() == before
        written.append(as_sets(read_raw_pairs(scene.database_path)))
    assert written[0] == written[1] and written[0]


def test_pycolmap_match_exhaustives_arguments_are_taken_where_they_apply(tmp_path, monkeypatch,
                                                                          caplog):
    """A ``pycolmap.match_exhaustive(db, matching_options=..., pairing_options=...,
    device=...)`` call runs unchanged as ``match_database``: num_threads and
    skip_geometric_verification are taken, the fields of a pair-by-pair matcher are named
    as ignored, a num_threads set differently in both is refused, and pycolmap's options
    in the place of ours are a TypeError that says where they go."""
    seen = _seen_at_knn_graph(monkeypatch, _thread_counts)
    scene = make_synthetic_database(tmp_path / "drop_in.db", seed=4)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    matching.skip_geometric_verification = True
    matching.use_gpu = True
    matching.sift.max_ratio = 0.7
    pairing = pycolmap.ExhaustivePairingOptions()
    pairing.block_size = 10
    with pytest.raises(ValueError, match="num_threads"):
        match_database(scene.database_path, options(num_threads=2), matching_options=matching)
    with pytest.raises(TypeError, match="matching_options="):
        match_database(scene.database_path, matching)
    assert read_raw_pairs(scene.database_path) == {}
    with caplog.at_level("WARNING", logger="colmap_multimatch"):
        summary = match_database(scene.database_path, options(num_threads=-1),
                                 matching_options=matching, pairing_options=pairing,
                                 device=pycolmap.Device.cuda)
    assert seen[-1][0] == 1  # numba's threads inside the k-NN stage
    assert not summary.geometric_verification
    warning = " ".join(r.getMessage() for r in caplog.records if "ignored" in r.getMessage())
    for name in ("matching_options.use_gpu", "matching_options.sift.max_ratio",
                 "pairing_options.block_size", "device=cuda"):
        assert name in warning, (name, warning)
    assert "num_threads" not in warning and "skip_geometric_verification" not in warning


_CACHE_CHECK = """
import sys
sys.path.insert(0, sys.argv[1])
import tiny_kernel
from colmap_multimatch._compile_ahead import is_numba_cache_cold
before = is_numba_cache_cold([tiny_kernel.twice])
tiny_kernel.twice(3)
print(before, is_numba_cache_cold([tiny_kernel.twice]))
import numpy as np
rows = np.ones((2, 3), np.uint8)
def cold(dtype):
    return is_numba_cache_cold([tiny_kernel.twice], dtype)
print(cold("uint8"), end=" ")
tiny_kernel.twice(rows)
print(cold("uint8"), cold("float32"))
"""


def test_numba_cache_cold_tells_a_fresh_cache_from_a_filled_one(tmp_path):
    """A kernel never compiled (an empty NUMBA_CACHE_DIR) is cold; once called, cached, in
    that process and the next; after its source changes, cold again. Asked for a type of
    descriptor rows, cold until it is called with 2-D rows of that type, and only for it."""
    import os
    import subprocess
    import sys

    source = tmp_path / "tiny_kernel.py"
    source.write_text("import numba\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))

    def run():
        child = subprocess.run([sys.executable, "-c", _CACHE_CHECK, str(tmp_path)], env=env,
                               capture_output=True, text=True, timeout=300)
        assert child.returncode == 0, child.stderr[-2000:]
        return child.stdout.split()

    assert run() == ["True", "False", "True", "False", "True"]
    assert run() == ["False", "False", "False", "False", "True"]
    source.write_text("import numba\n\n@numba.njit(cache=True)\ndef twice(x):\n    return x + x\n")
    os.utime(source, (1, 1))  # another stamp, whatever the file system's time resolution
    assert run() == ["True", "False", "True", "False", "True"]


def test_a_first_run_says_that_numba_compiles_once(tmp_path, monkeypatch, caplog):
    """The warning comes where a method's kernels are cold, and only then."""
    match_database(make_synthetic_database(tmp_path / "first.db").database_path, options())
    caplog.clear()
    with caplog.at_level("WARNING", logger="colmap_multimatch"):  # compiled by now: cached
        match_database(make_synthetic_database(tmp_path / "warm.db").database_path, options())
    assert "numba compiles" not in caplog.text
    monkeypatch.setattr(_compile_ahead, "start", lambda rows: None)  # the warning alone
    monkeypatch.setattr(_compile_ahead, "is_numba_cache_cold", lambda kernels, rows=None: True)
    with caplog.at_level("WARNING", logger="colmap_multimatch"):
        match_database(make_synthetic_database(tmp_path / "cold.db").database_path, options())
    assert "first run on SIFT (uint8) descriptors since install: numba compiles" in caplog.text
    # Kernels cached for SIFT's rows only: a first run on a learned descriptor's float rows
    # is told that it compiles, a SIFT run is not.
    monkeypatch.setattr(_compile_ahead, "is_numba_cache_cold",
                        lambda kernels, rows=None: rows == "float32")
    for name, learned in (("sift.db", False), ("learned.db", True)):
        path = make_synthetic_database(tmp_path / name).database_path
        if learned:
            as_learned_descriptors(path)
        caplog.clear()
        with caplog.at_level("WARNING", logger="colmap_multimatch"):
            match_database(path, options())
        assert ("first run on float32 (learned) descriptors since install" in caplog.text) \
            == learned, caplog.text
        assert ("numba compiles" in caplog.text) == learned
