"""Add mode: new images' features into the tracks a database already holds.

    written tracks (components of the old matches) + new images
      -> retrieve_old_images        the old images that share tracks with the new ones
      -> build_query_graph          k nearest descriptors of every new feature, among all
      -> find_new_putative_matches  Lowe's ratio test from the new side (cross-checked
                                    between two new images)
      -> estimate_pair_geometry     F of every new-old and new-new image pair, a new
                                    image's kept in one scene (keep_one_old_component)
      -> extend_old_tracks          the constrained union-find over the new features'
                                    edges, shortest first, from the old tracks
      -> extend_by_guided_matching  new features in no track matched along the bands
      -> select_new_pair_matches    the matches of the new pairs only

The old tracks are never joined to each other and never lose a feature: a new feature
joins at most one old track (and old features alone) or starts a track with new ones, under
EC2 (one feature per image), EC3 (every two-view geometry between its image and the
track's agrees; at least one) and EC1 (the new feature's distinctiveness). The old pairs'
rows are not touched. Both methods' tracks are extended this way: the selection games play
over the whole collection and are not played again for the new images.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from .features import FeatureSet
from .geometry import (
    EpipolarGate,
    PairGeometry,
    estimate_pair_geometry,
    find_nearest_per_image,
    gather_feature_points,
    is_in_sorted,
)
from .neighbors import MAX_DISTINCTIVENESS, NeighborGraph, build_query_graph
from .options import MultiMatchOptions
from .tracks import (
    PairMatches,
    check_tracks,
    feature_pairs_to_pair_matches,
    list_track_feature_pairs,
)
from .union_find import NO_REACH, label_tracks, union_edges, unpack_gate_arrays

logger = logging.getLogger(__name__)

#: EC3 in add mode: every cross pair with a geometry agrees, and at least one has one
#: (union_edges' share of agreeing pairs, just below 1: the first disagreement fails it).
ALL_AND_ONE = 1.0 - 1e-9


#: retrieve_old_images: features sampled from each new image, neighbors listed, Lowe's
#: ratio, the fewest votes and the share of the best old image's votes that keep an image.
RETRIEVAL_QUERIES = 2000
#: ... and of the old tracks, as many at most (a seeded sample: every old image shares
#: hundreds of tracks with its neighbors, a share of them finds it).
RETRIEVAL_TRACKS = 200_000
RETRIEVAL_NEIGHBORS = 10
RETRIEVAL_RATIO = 0.8
RETRIEVAL_MIN_VOTES = 5
RETRIEVAL_SHARE = 0.1

#: A new pair's geometry from putative matches takes part in building the tracks only with
#: this many times Geometry.min_num_inliers inliers.
STRONG_PAIR_FACTOR = 2


@dataclass
class AddedTracks:
    """What add mode made: the tracks over old and new features, the new pairs' geometries
    and the matches written for the new pairs."""

    labels: np.ndarray
    gate: EpipolarGate | None
    pair_matches: PairMatches
    timings: dict


def find_new_putative_matches(graph: NeighborGraph, image_index: np.ndarray,
                              new_rows: np.ndarray, *, max_ratio: float
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Putative matches of the new features: each one's nearest neighbor in every other
    image of its list that passes Lowe's ratio test; between two new images only mutual
    ones (both lists are known), towards an old image one-sided (old features have no
    lists). (a, b, distances), image_index[a] < image_index[b]."""
    image_index = np.asarray(image_index, np.int64)
    num_images = int(image_index.max()) + 1
    parts = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))]
    rows = np.flatnonzero(new_rows)
    # The new rows are whole images; the kernel scans contiguous runs of them.
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    for run in np.split(rows, breaks):
        for begin in range(int(run[0]), int(run[-1]) + 1, 100_000):
            end = min(begin + 100_000, int(run[-1]) + 1)
            parts.append(find_nearest_per_image(graph.indices, graph.distances, image_index,
                                                num_images, float(max_ratio), begin, end))
    a, b, d = (np.concatenate(column) for column in zip(*parts))
    both_new = new_rows[b]
    n = np.int64(max(image_index.size, 1))
    forward = np.sort(a * n + b)
    mutual = np.isin(b * n + a, forward, assume_unique=False)
    keep = ~both_new | (mutual & (image_index[a] < image_index[b]))
    a, b, d = a[keep], b[keep], d[keep]
    swap = image_index[a] > image_index[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    return a, b, d


def extend_old_tracks(features: FeatureSet, old_labels: np.ndarray, new_rows: np.ndarray,
                      graph: NeighborGraph, gate: EpipolarGate, rho_edge: float) -> np.ndarray:
    """The old tracks extended by the new features' k-NN edges, shortest first, under EC1
    (``rho_edge`` x the new features' distinctiveness), EC2 and EC3 (:data:`ALL_AND_ONE`);
    two clusters that both hold a feature of an old track never join (an old feature alone
    may join one). Labels 0..T-1, -1 alone."""
    num_images = features.num_images
    rows = np.flatnonzero(new_rows)
    child = np.repeat(rows, graph.indices.shape[1])
    parent = graph.indices[rows].ravel().astype(np.int64)
    length = graph.distances[rows].ravel().astype(np.float64)
    image_index = np.asarray(features.image_index, np.int64)
    # EC1 from the new side (old features have no lists, so no distinctiveness here): an
    # edge longer than rho_edge x its new feature's distinctiveness never passes it.
    keep = ((parent >= 0) & (image_index[child] != image_index[np.maximum(parent, 0)])
            & (length <= rho_edge * np.repeat(graph.distinctiveness[rows],
                                              graph.indices.shape[1])))
    child, parent, length = child[keep], parent[keep], length[keep]
    order = np.lexsort((parent, child, length)).astype(np.int64)
    distinctiveness = np.where(new_rows, graph.distinctiveness, MAX_DISTINCTIVENESS)
    roots, size = union_edges(order, child, parent, length, image_index,
                              distinctiveness.astype(np.float64), float(rho_edge),
                              int(max(num_images, 1)), *unpack_gate_arrays(gate, num_images),
                              NO_REACH, np.asarray(old_labels, np.int64), 1, ALL_AND_ONE,
                              np.asarray(old_labels) >= 0)
    labels = label_tracks(roots, size)
    check_tracks(labels, image_index)
    return labels


def extend_by_guided_matching(features: FeatureSet, labels: np.ndarray, new_rows: np.ndarray,
                              anchored: np.ndarray, graph: NeighborGraph, gate: EpipolarGate,
                              options, *, client=None) -> np.ndarray:
    """The new features still in no track matched along the epipolar bands of the new
    pairs (:func:`~.guided.match_guided`, as a full run's guided matching), nearest first;
    each match joins its features' clusters under EC2 and EC3 (:data:`ALL_AND_ONE`), the
    ``anchored`` features' (old tracks') clusters staying apart."""
    from .guided import match_guided

    guided = options.guided
    geometry = gate.geometry
    new_images = np.zeros(features.num_images, bool)
    new_images[features.image_index[new_rows]] = True
    rows = rank_new_pairs(np.stack(np.divmod(geometry.keys, geometry.num_images), axis=1),
                          geometry.num_inliers, new_images, guided.max_num_pairs)
    geometry = geometry.subset(rows)
    a, b, distances = match_guided(
        gate.points, features.descriptors, features.offsets, new_rows & (labels < 0),
        geometry, max_error=gate.max_error, max_ratio=guided.max_ratio,
        neighbors=graph.indices, max_listed=guided.max_listed,
        listed_on_band=guided.listed_on_band, max_pairs=-1, client=client)
    order = np.lexsort((b, a, distances))
    a, b = a[order], b[order]
    logger.info("add mode: %d guided matches of %d new features in no track", a.size,
                int((new_rows & (labels < 0)).sum()))
    image_index = np.asarray(features.image_index, np.int64)
    num_images = features.num_images
    roots, size = union_edges(np.arange(a.size, dtype=np.int64), a.astype(np.int64),
                              b.astype(np.int64), np.zeros(a.size), image_index,
                              np.ones(image_index.size), 1.0, int(max(num_images, 1)),
                              *unpack_gate_arrays(gate, num_images), NO_REACH,
                              np.asarray(labels, np.int64), 1, ALL_AND_ONE,
                              anchored)
    labels = label_tracks(roots, size)
    check_tracks(labels, image_index)
    return labels


def list_new_feature_pairs(labels: np.ndarray, new_rows: np.ndarray, image_index: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """The feature pairs of the tracks that hold a new feature, with a new feature in them
    (:func:`~.tracks.list_track_feature_pairs`' order)."""
    touched = np.zeros(int(labels.max()) + 2, bool)
    touched[labels[new_rows & (labels >= 0)]] = True
    first, second = list_track_feature_pairs(np.where(touched[labels], labels, -1),
                                             image_index)
    keep = new_rows[first] | new_rows[second]
    return first[keep], second[keep]


def select_new_pair_matches(features: FeatureSet, labels: np.ndarray, new_rows: np.ndarray,
                            gate: EpipolarGate, *, min_num_inliers: int,
                            max_pairs_per_image: int) -> PairMatches:
    """The tracks' feature pairs with a new feature in them, within the gate, image pairs
    with at least ``min_num_inliers`` of them, then each new image's ``max_pairs_per_image``
    strongest pairs (0: all)."""
    image_index = features.image_index
    first, second = list_new_feature_pairs(labels, new_rows, image_index)
    admitted = gate.admits(first, second, image_index)
    first, second = first[admitted], second[admitted]
    pair_matches = feature_pairs_to_pair_matches(first, second, image_index,
                                                 features.keypoint_index,
                                                 min_matches=min_num_inliers)
    if max_pairs_per_image <= 0 or not pair_matches.num_pairs:
        return pair_matches
    new_images = np.zeros(features.num_images, bool)
    new_images[image_index[new_rows]] = True
    keep = np.zeros(pair_matches.num_pairs, bool)
    keep[rank_new_pairs(pair_matches.image_pairs, np.diff(pair_matches.offsets), new_images,
                        max_pairs_per_image)] = True
    return pair_matches.subset(keep)


def rank_new_pairs(image_pairs: np.ndarray, weight: np.ndarray, new_images: np.ndarray,
                   max_pairs: int) -> np.ndarray:
    """Sorted rows of the (P, 2) ``image_pairs`` among each new image's ``max_pairs``
    heaviest (ties: the lower row), by the new images' own ranking: an old image's new pairs
    are a few of its pairs, and its ranking of them alone would keep its weakest. All rows
    with ``max_pairs`` < 1."""
    if max_pairs < 1:
        return np.arange(len(image_pairs))
    keep = np.zeros(len(image_pairs), bool)
    for side in (0, 1):
        image = image_pairs[:, side]
        rows = np.flatnonzero(new_images[image])
        order = rows[np.lexsort((rows, -weight[rows], image[rows]))]
        group_start = np.searchsorted(image[order], image[order], side="left")
        keep[order[np.arange(order.size) - group_start < max_pairs]] = True
    return np.flatnonzero(keep)


def keep_one_old_component(pairs: PairGeometry, new_images: np.ndarray,
                           old_pairs: np.ndarray) -> PairGeometry:
    """The new pairs' geometries, each new image's towards old images kept only in the
    connected component of the old view graph (``old_pairs``) they give the most inliers,
    and a pair of two new images only where both chose the same component (or either none):
    a new image does not join two scenes the old matches keep apart (a repeated texture,
    a look-alike)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = pairs.num_images
    if not pairs.num_pairs:
        return pairs
    _, component = connected_components(
        coo_matrix((np.ones(len(old_pairs)), (old_pairs[:, 0], old_pairs[:, 1])),
                   shape=(n, n)), directed=False)
    low, high = np.divmod(pairs.keys, n)
    new_low, new_high = new_images[low], new_images[high]
    mixed = new_low != new_high
    new_side = np.where(new_low, low, high)
    old_side = np.where(new_low, high, low)
    weight = np.zeros((n, int(component.max()) + 1))
    np.add.at(weight, (new_side[mixed], component[old_side[mixed]]), pairs.num_inliers[mixed])
    best = np.where(weight.max(axis=1) > 0, weight.argmax(axis=1), -1)
    keep = np.where(mixed, component[old_side] == best[new_side],
                    (best[low] == best[high]) | (best[low] < 0) | (best[high] < 0))
    dropped = int((~keep).sum())
    if dropped:
        logger.info("add mode: %d new image pairs dropped that would join a new image to a "
                    "second scene of the old view graph", dropped)
    return pairs.subset(keep)


def retrieve_old_images(features: FeatureSet, old_labels: np.ndarray, new_images: np.ndarray,
                        old_pairs: np.ndarray, options: MultiMatchOptions) -> np.ndarray:
    """(K, I) bool, K the new images in order: the images each new one is searched against
    (itself and every other new image included).

    A sample of every new image's features (RETRIEVAL_QUERIES) looks for its nearest
    representative of the old tracks (one feature of each, of at most RETRIEVAL_TRACKS
    tracks) among all of them; a match that
    passes Lowe's ratio test (RETRIEVAL_RATIO, against the second nearest representative)
    votes for every image of that track. An old image is kept for a new image with at least
    RETRIEVAL_MIN_VOTES votes and RETRIEVAL_SHARE of that new image's best old image's, and
    so are their neighbors in the old view graph (``old_pairs``): the old images that share
    tracks with it, without searching the others' features."""
    from .neighbors import build_query_graph as search

    rng = np.random.default_rng(options.random_seed)
    new_images = np.asarray(new_images, bool)
    members = np.flatnonzero(old_labels >= 0)
    keep = np.repeat(new_images[None, :], int(new_images.sum()), axis=0)
    if not members.size:
        return keep
    members = members[np.argsort(old_labels[members], kind="stable")]
    starts = np.flatnonzero(np.r_[True, np.diff(old_labels[members]) != 0])
    representatives = members[starts]
    if representatives.size > RETRIEVAL_TRACKS:  # a seeded sample of the tracks
        representatives = np.sort(rng.choice(representatives, RETRIEVAL_TRACKS,
                                             replace=False))
    queries = []
    for image in np.flatnonzero(new_images):
        rows = np.arange(features.offsets[image], features.offsets[image + 1])
        if rows.size > RETRIEVAL_QUERIES:
            rows = np.sort(rng.choice(rows, RETRIEVAL_QUERIES, replace=False))
        queries.append(rows)
    queries = np.concatenate(queries)
    # One pseudo-image of the representatives, then the queries image by image.
    rows = np.concatenate([representatives, queries])
    image_of = np.r_[np.full(representatives.size, -1), features.image_index[queries]]
    _, group = np.unique(image_of, return_inverse=True)
    offsets = np.r_[0, np.cumsum(np.bincount(group))].astype(np.int64)
    descriptors = features.descriptors[rows]
    is_query = np.r_[np.zeros(representatives.size, bool), np.ones(queries.size, bool)]
    graph = search(descriptors, offsets, is_query,
                   dataclasses.replace(options.neighbors, num_neighbors=RETRIEVAL_NEIGHBORS),
                   seed=options.random_seed)
    lists = graph.indices[is_query].astype(np.int64)
    distances = graph.distances[is_query]
    on_representative = (lists >= 0) & (lists < representatives.size)
    # The two nearest representatives of each query (lists are nearest first).
    position = np.where(on_representative, np.arange(lists.shape[1]), lists.shape[1])
    position.sort(axis=1)
    width = lists.shape[1]
    first, second = position[:, 0], position[:, 1] if width > 1 else np.full(len(lists), width)
    found = first < width
    index = np.arange(len(lists))
    d1 = np.where(found, distances[index, np.minimum(first, width - 1)], np.inf)
    d2 = np.where(second < width, distances[index, np.minimum(second, width - 1)], np.inf)
    passed = found & (d1 < RETRIEVAL_RATIO * d2)
    track = old_labels[representatives[lists[index[passed], first[passed]]]]
    # Each query's new image, as its position among the new images.
    voter = (np.cumsum(new_images) - 1)[features.image_index[queries[passed]]]
    # Every image of each voted track.
    lengths = np.diff(np.r_[starts, members.size])
    run_of = np.full(int(old_labels.max()) + 1, -1, np.int64)  # track -> its run
    run_of[old_labels[members[starts]]] = np.arange(starts.size)
    run = run_of[track]
    counts = lengths[run]
    expanded = np.repeat(starts[run], counts) + (
        np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    votes = np.zeros((int(new_images.sum()), features.num_images), np.int64)
    np.add.at(votes, (np.repeat(voter, counts), features.image_index[members[expanded]]), 1)
    best = votes.max(axis=1, keepdims=True)
    chosen = (votes >= RETRIEVAL_MIN_VOTES) & (votes >= RETRIEVAL_SHARE * best)
    if len(old_pairs):
        # And their neighbors in the old view graph: the weaker pairs, whose few shared
        # tracks the samples rarely hit, lie next to the strong ones.
        from scipy.sparse import coo_matrix

        n = features.num_images
        adjacency = coo_matrix((np.ones(2 * len(old_pairs)),
                                (np.r_[old_pairs[:, 0], old_pairs[:, 1]],
                                 np.r_[old_pairs[:, 1], old_pairs[:, 0]])), shape=(n, n)).tocsr()
        chosen = chosen | (adjacency.T.dot(chosen.T.astype(np.float64)).T > 0)
    keep |= chosen
    logger.info("add mode: %d of %d old images share tracks with the new ones (%.1f a new "
                "image)", int((keep.any(axis=0) & ~new_images).sum()),
                int((~new_images).sum()), float((keep & ~new_images).sum(axis=1).mean()))
    return keep


def add_images(features: FeatureSet, old_labels: np.ndarray, new_images: np.ndarray,
               old_pairs: np.ndarray, options: MultiMatchOptions, *, min_num_inliers: int,
               client=None, stage=None) -> AddedTracks:
    """Add mode's stages (module docstring) on a FeatureSet of old and new images.

    ``old_labels``: (N,) the tracks the database holds (-1 for the new images' features);
    ``new_images``: (I,) bool; ``old_pairs``: (P, 2) image indices of the old matched
    pairs. ``stage(name)``, if given, is a context manager each stage
    runs in (the run's logging, timing and deferred signals). First the old images that
    share tracks with the new ones (:func:`retrieve_old_images`); the stages then run on
    those and the new images alone.
    """
    import contextlib
    import time

    timings: dict[str, float] = {}

    @contextlib.contextmanager
    def timed(name):
        start = time.perf_counter()
        with (stage(name) if stage is not None else contextlib.nullcontext()):
            yield
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - start

    new_images = np.asarray(new_images, bool)
    with timed("retrieve_old_images"):
        chosen = retrieve_old_images(features, old_labels, new_images, old_pairs, options)
    if chosen.all():
        return _add_images(features, old_labels, new_images, old_pairs, options,
                           min_num_inliers=min_num_inliers, client=client, timed=timed,
                           timings=timings)
    old_labels = np.asarray(old_labels, np.int64)
    parts, found = [], []
    for group in group_new_images(chosen, new_images):
        kept = chosen[group].any(axis=0)
        # New images are searched against each other only within a group: new images
        # of one place share old images, so they fall into one group.
        kept &= ~new_images | np.isin(np.arange(kept.size),
                                      np.flatnonzero(new_images)[group])
        images = np.flatnonzero(kept)
        subset, rows = features.images(images)
        position = np.full(features.num_images, -1, np.int64)
        position[images] = np.arange(images.size)
        inside = kept[old_pairs].all(axis=1) if len(old_pairs) else np.zeros(0, bool)
        result = _add_images(subset, old_labels[rows], new_images[images],
                             position[old_pairs[inside]], options,
                             min_num_inliers=min_num_inliers, client=client, timed=timed,
                             timings=timings)
        parts.append(PairMatches(images[result.pair_matches.image_pairs],
                                 result.pair_matches.offsets, result.pair_matches.matches))
        found.append((rows, result.labels))
    labels = merge_label_sets(old_labels, found)
    return AddedTracks(labels, None, concatenate_pair_matches(parts), timings)


def group_new_images(chosen: np.ndarray, new_images: np.ndarray) -> list[np.ndarray]:
    """The new images (rows of ``chosen``, :func:`retrieve_old_images`'s) in groups that
    are searched together: connected by a shared old image; those that share no old image
    with anything (a new place) in one group together."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    old = chosen & ~np.asarray(new_images, bool)
    shared = csr_matrix(old.astype(np.float64))
    links = (shared @ shared.T) > 0
    _, group = connected_components(links, directed=False)
    alone = ~old.any(axis=1)  # new places: matched among themselves, as one group
    if alone.any():
        group[alone] = group[np.flatnonzero(alone)[0]]
    return [np.flatnonzero(group == g) for g in np.unique(group)]


def concatenate_pair_matches(parts: list[PairMatches]) -> PairMatches:
    """One PairMatches of several (disjoint image pairs), in image-pair order."""
    parts = [p for p in parts if p.num_pairs]
    if not parts:
        return PairMatches(np.zeros((0, 2), np.int64), np.zeros(1, np.int64),
                           np.zeros((0, 2), np.uint32))
    pairs = np.concatenate([p.image_pairs for p in parts])
    counts = np.concatenate([np.diff(p.offsets) for p in parts])
    starts = np.concatenate([p.offsets[:-1] + base for p, base in zip(
        parts, np.cumsum([0] + [p.offsets[-1] for p in parts[:-1]]))])
    matches = np.concatenate([p.matches for p in parts])
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    rows = np.concatenate([np.arange(starts[i], starts[i] + counts[i]) for i in order])
    return PairMatches(pairs[order], np.r_[0, np.cumsum(counts[order])].astype(np.int64),
                       matches[rows])


def merge_label_sets(labels: np.ndarray, more: list[tuple[np.ndarray, np.ndarray]]
                     ) -> np.ndarray:
    """Tracks of ``labels`` (N,) joined with each ``(rows, labels of those rows)`` of
    ``more``: connected components of all the sets of tracks (each chained member to
    member, :func:`~.tracks.label_match_components`), labels 0..T-1 in order of each
    component's smallest feature, -1 alone."""
    from .tracks import label_match_components

    labels = np.asarray(labels, np.int64)
    firsts, seconds = [], []
    for rows, found in [(np.flatnonzero(labels >= 0), labels[labels >= 0]), *more]:
        rows, found = np.asarray(rows, np.int64), np.asarray(found, np.int64)
        rows, found = rows[found >= 0], found[found >= 0]
        order = np.argsort(found, kind="stable")
        rows, found = rows[order], found[order]
        same = found[1:] == found[:-1]
        firsts.append(rows[:-1][same])
        seconds.append(rows[1:][same])
    return label_match_components(np.concatenate(firsts), np.concatenate(seconds),
                                  labels.size)


def _add_images(features: FeatureSet, old_labels: np.ndarray, new_images: np.ndarray,
                old_pairs: np.ndarray, options: MultiMatchOptions, *, min_num_inliers: int,
                client, timed, timings) -> AddedTracks:
    new_rows = np.asarray(new_images, bool)[features.image_index]
    geometry_options = options.geometry
    with timed("build_query_graph"):
        graph = build_query_graph(features.descriptors, features.offsets, new_rows,
                                  options.neighbors, seed=options.random_seed, client=client)
    with timed("estimate_view_graph"):
        a, b, _ = find_new_putative_matches(graph, features.image_index, new_rows,
                                            max_ratio=geometry_options.max_ratio)
        points = gather_feature_points(features)
        pairs = estimate_pair_geometry(points, features.image_index, features.num_images, a, b,
                                       max_error=geometry_options.max_error,
                                       min_num_inliers=geometry_options.min_num_inliers,
                                       max_iterations=geometry_options.max_iterations,
                                       num_threads=options.num_threads, client=client)
        pairs = keep_one_old_component(pairs, np.asarray(new_images, bool), old_pairs)
        gate = EpipolarGate(points, pairs, float(geometry_options.epipolar_max_error))
        logger.info("add mode: %d new image pairs with a geometry from %d putative matches",
                    pairs.num_pairs, a.size)
    with timed("extend_old_tracks"):
        # The tracks under the strong geometries only (a pair's F from one-sided putative
        # matches, few of them, can be wrong and keep its true matches out); the weak
        # pairs are then fitted again on the tracks' matches.
        strong = pairs.num_inliers >= STRONG_PAIR_FACTOR * geometry_options.min_num_inliers
        labels = extend_old_tracks(
            features, old_labels, new_rows, graph,
            EpipolarGate(points, pairs.subset(strong), gate.max_error),
            options.quickmatch.rho_edge)
        # Every new pair's F again from its track matches (more than its putative ones,
        # across the old tracks' views), kept where it has more inliers; pairs that only
        # the tracks connect get theirs, as a full run's completed view graph.
        first, second = list_new_feature_pairs(labels, new_rows, features.image_index)
        refit = estimate_pair_geometry(points, features.image_index, features.num_images,
                                       first, second, max_error=geometry_options.max_error,
                                       min_num_inliers=min_num_inliers,
                                       max_iterations=geometry_options.max_iterations,
                                       num_threads=options.num_threads, client=client)
        before = np.zeros(refit.num_pairs, np.int64)  # the putative F's inliers, if any
        known = is_in_sorted(pairs.keys, refit.keys)
        before[known] = pairs.num_inliers[np.searchsorted(pairs.keys, refit.keys[known])]
        better = refit.num_inliers > before
        pairs = keep_one_old_component(refit.subset(better).joined(pairs),
                                       np.asarray(new_images, bool), old_pairs)
        logger.info("add mode: %d new pairs' geometries from the tracks", int(better.sum()))
        gate = EpipolarGate(points, pairs, gate.max_error)
    if options.guided.enabled and pairs.num_pairs:
        with timed("match_guided"):
            labels = extend_by_guided_matching(features, labels, new_rows, old_labels >= 0,
                                               graph, gate, options, client=client)
    del graph
    with timed("select_new_pair_matches"):
        pair_matches = select_new_pair_matches(
            features, labels, new_rows, gate, min_num_inliers=min_num_inliers,
            max_pairs_per_image=options.max_pairs_per_image)
    return AddedTracks(labels, gate, pair_matches, timings)
