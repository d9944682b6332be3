"""match_database(): the drop-in for ``pycolmap.match_exhaustive``.

database -> FeatureSet -> k-NN graph -> multi-image matcher -> tracks -> pairwise matches
-> database write + COLMAP geometric verification. The game's epipolar gate estimates the
two-view geometries of the view graph from the k-NN graph before its games.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from . import _compile_ahead, _pages, _signals, cluster, game, geometry, guided
from . import database as db
from ._compile_ahead import numba_cache_cold
from .features import FeatureSet
from .neighbors import knn_graph, pair_distances, thread_limit
from .options import Method, MultiMatchOptions
from .quickmatch import _break_tree, extend_tracks, quickmatch
from .tracks import (
    check_tracks,
    drop_short_tracks,
    drop_twin_duplicates,
    feature_pairs_to_pair_matches,
    length_histogram,
    strongest_pairs,
    track_feature_pairs,
    written_tracks,
)

logger = logging.getLogger(__name__)


@dataclass
class MatchSummary:
    """What :func:`match_database` did."""

    num_images: int = 0
    num_images_without_features: int = 0
    images_without_features: list[str] = field(default_factory=list)
    num_features: int = 0
    num_tracks: int = 0
    num_features_in_tracks: int = 0
    track_length_histogram: dict[int, int] = field(default_factory=dict)
    num_pairs_written: int = 0
    num_matches_written: int = 0
    num_verified_pairs: int = 0
    num_inlier_matches: int = 0
    geometric_verification: bool = True
    #: Seconds per stage: read, neighbors, matching, write, verification, total.
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def mean_track_length(self) -> float:
        return self.num_features_in_tracks / self.num_tracks if self.num_tracks else 0.0

    def todict(self) -> dict:
        out = asdict(self)
        out["mean_track_length"] = self.mean_track_length
        return out

    def summary(self) -> str:
        hist = ", ".join(f"{k}: {v}" for k, v in sorted(self.track_length_histogram.items()))
        lines = [
            f"images: {self.num_images} ({self.num_images_without_features} without features)",
            f"features: {self.num_features}",
            f"tracks: {self.num_tracks} (mean length {self.mean_track_length:.2f}; "
            f"length histogram {{{hist}}})",
            f"pairs written: {self.num_pairs_written}, matches written: {self.num_matches_written}",
            (f"verified pairs: {self.num_verified_pairs}, inlier matches: {self.num_inlier_matches}"
             if self.geometric_verification else
             f"two-view geometries written without verification: {self.num_verified_pairs}"),
            "time: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items()),
        ]
        return "\n".join(lines)


def match_features(features: FeatureSet, options: MultiMatchOptions | None = None,
                   *, progress_bar=None, client=None) -> np.ndarray:
    """Tracks of a FeatureSet: (N,) int64 label per feature, -1 for none. No I/O.

    ``timings`` of the stages are not measured here; see :func:`match_database`. The heavy
    stages run as Dask tasks on ``client`` if given, else on the cluster ``options.dask``
    names (or starts), else here.
    """
    options = options or MultiMatchOptions()
    options.check()
    with contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(cluster.connect(options.dask))
        min_num_inliers = _min_num_inliers(None)
        labels, gate, neighbours = _tracks(features, options, min_num_inliers=min_num_inliers,
                                           progress=progress_bar, client=client)
        labels, _ = _rematched(features, labels, gate, neighbours, options,
                               min_num_inliers=min_num_inliers, client=client)
    return labels


def _tracks(features: FeatureSet, options: MultiMatchOptions, *, min_num_inliers: int,
            progress=None, client=None) -> tuple:
    """In memory, what :func:`match_database` does before writing: the k-NN graph, the
    matcher's tracks, then :func:`_completed_tracks`. Returns labels, the completed gate
    (None without) and the k-NN lists."""
    graph = knn_graph(features.descriptors, features.offsets, options.neighbors,
                      seed=options.random_seed, progress=progress, client=client)
    labels, gate = _cluster(features, graph, options, client=client)
    labels, gate, *_ = _completed_tracks(features, labels, gate, options,
                                         min_num_inliers=min_num_inliers,
                                         neighbours=graph.indices, client=client)
    return labels, gate, graph.indices


#: The head of a k-NN list whose share outside its component says it is crowded.
_CROWDING_NEIGHBOURS = 5


def _crowded_components(view_graph: geometry.PairGeometry, neighbours: np.ndarray,
                        image_index: np.ndarray, max_share: float) -> tuple:
    """The view graph's connected component of every image (images joined by a two-view
    geometry), and the components of two or more images, not all, where more than
    ``max_share`` of their features' _CROWDING_NEIGHBOURS nearest neighbours lie outside.

    The head of the list, not all of it: in a collection of well separated scenes the tail
    of every list lies in the other scenes (on a synthetic 100-image collection of two
    scenes, 42% of the lists and 12% of the heads), which harms nothing; where other scenes'
    descriptors come before a feature's true matches they are lost (the shared mixed
    collection: 76% of the heads of dinoSparseRing and templeSparseRing, 11% of scan37's)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    num_images = view_graph.num_images
    low, high = np.divmod(view_graph.keys, num_images)
    _, component = connected_components(
        coo_matrix((np.ones(low.size), (low, high)), shape=(num_images, num_images)),
        directed=False)
    of_feature = component[image_index]
    outside = np.zeros(int(component.max()) + 1)
    listed = np.zeros_like(outside)
    for start in range(0, neighbours.shape[0], 1 << 18):  # bounded scratch memory
        rows = neighbours[start:start + (1 << 18), :_CROWDING_NEIGHBOURS]
        mine = of_feature[start:start + (1 << 18)]
        valid = rows >= 0
        away = valid & (of_feature[np.where(valid, rows, 0)] != mine[:, None])
        outside += np.bincount(mine, away.sum(axis=1), minlength=outside.size)
        listed += np.bincount(mine, valid.sum(axis=1), minlength=outside.size)
    sizes = np.bincount(component)
    crowded = (sizes >= 2) & (sizes < num_images) & (outside > max_share * listed)
    return component, np.flatnonzero(crowded)


def _rematched(features: FeatureSet, labels: np.ndarray, gate: geometry.EpipolarGate | None,
               neighbours: np.ndarray | None, options: MultiMatchOptions, *,
               min_num_inliers: int, client=None) -> tuple:
    """The tracks and gate with every crowded component of the view graph matched again
    on its own (``Geometry.rematch_outside_share``): its features' k-NN graph, tracks,
    geometries, track merging and guided matching made as if its images were the whole
    collection, replacing theirs. In a collection of unrelated scenes each scene's k-NN
    lists are mostly the other scenes' descriptors (on the shared 100-image collection,
    63% to 92% of the lists of all scenes but the largest): its weak image pairs then find
    too few putative matches for a geometry, which matched alone they have (see
    :func:`_crowded_components`).

    Returns labels and gate (as given where no component is crowded)."""
    if (gate is None or neighbours is None or options.geometry.rematch_outside_share >= 1
            or features.num_images < 3):  # a crowded component has 2 images, not all
        return labels, gate
    component, crowded = _crowded_components(gate.geometry, neighbours, features.image_index,
                                             options.geometry.rematch_outside_share)
    logger.info("view graph: %d components of two or more images, %d crowded (matched again "
                "on their own)", int((np.bincount(component) >= 2).sum()), crowded.size)
    if not crowded.size:
        return labels, gate
    num_images = features.num_images
    old = gate.geometry
    kept = ~np.isin(component[old.keys // num_images], crowded)
    joined = geometry.PairGeometry(num_images, old.keys[kept], old.fundamentals[kept],
                                   old.num_inliers[kept])
    labels = labels.copy()
    next_label = int(labels.max()) + 1
    for c in crowded:
        images = np.flatnonzero(component == c)
        subset, rows = features.images(images)
        found, found_gate, _ = _tracks(subset, options, min_num_inliers=min_num_inliers,
                                       client=client)
        labels[rows] = np.where(found >= 0, found + next_label, -1)
        next_label += int(found.max()) + 1
        found_pairs = found_gate.geometry
        low, high = np.divmod(found_pairs.keys, subset.num_images)
        joined = joined.joined(geometry.PairGeometry.from_pairs(
            num_images, np.c_[images[low], images[high]], found_pairs.fundamentals,
            found_pairs.num_inliers))
        _signals.checkpoint()
    return (drop_short_tracks(labels, options.min_track_length),
            geometry.EpipolarGate(gate.points, joined, gate.max_error))


def _completed_tracks(features: FeatureSet, labels: np.ndarray,
                      gate: geometry.EpipolarGate | None, options: MultiMatchOptions, *,
                      min_num_inliers: int, neighbours=None, client=None) -> tuple:
    """After the matcher's tracks, with the epipolar gate: the view graph completed with the
    geometries the tracks give (:func:`~colmap_multimatch.geometry.complete_view_graph`),
    then the tracks extended by guided matching (``Geometry.guided_matching``) where the
    k-NN lists ``neighbours`` show the graph did not compare a feature with an image.

    Returns labels, the completed gate (None without) and the tracks' feature pairs
    (first, second).
    """
    first, second = track_feature_pairs(labels, features.image_index)
    if gate is None:
        return labels, gate, first, second
    gate = geometry.complete_view_graph(gate, first, second, features.image_index,
                                        options.geometry, min_num_inliers=min_num_inliers,
                                        num_threads=options.num_threads, client=client)
    if options.geometry.guided_matching:
        labels = _guided_tracks(features, labels, gate, options, neighbours, client)
    if options.geometry.merge_tracks and neighbours is not None:
        labels = _merged_tracks(features, labels, gate, neighbours, options)
    if options.twin_keypoints:
        labels, (a, b) = drop_twin_duplicates(labels, features.keypoints, features.image_index,
                                              options.min_track_length)
        if a.size:  # what else the shorter tracks saw joins the longer, under EC2 and EC3
            labels = drop_short_tracks(_joined_tracks(features, labels, a, b, gate, options),
                                       options.min_track_length)
    if options.geometry.guided_matching or options.geometry.merge_tracks \
            or options.twin_keypoints:
        first, second = track_feature_pairs(labels, features.image_index)
    return labels, gate, first, second


def _cluster(features: FeatureSet, graph, options: MultiMatchOptions, progress: bool = False,
             client=None) -> tuple[np.ndarray, geometry.EpipolarGate | None]:
    """Track labels, and the epipolar gate they were made under (None without)."""
    from tqdm.auto import tqdm

    options = options.effective()
    gate = None
    if options.geometry.epipolar_gate:
        gate = geometry.estimate_view_graph(features, graph, options.geometry,
                                            num_threads=options.num_threads, client=client)
    if options.method == Method.QUICKMATCH:
        labels = quickmatch(graph, features.image_index, num_images=features.num_images,
                            options=options.quickmatch, gate=gate)
    elif options.method == Method.GAME:
        game_options = options.game
        counts = np.diff(features.offsets)
        total = (features.num_features if game_options.play_until_exhausted
                 else min(game_options.num_queries, features.num_features))
        with tqdm(total=total, desc="selection games", unit="query",
                  disable=not progress, leave=False) as bar:
            members, strength = game.select_multi_features(
                features.descriptors, features.image_index, counts, graph, game_options,
                progress=_checked(bar.update), gate=gate)
        survives, strength = game.validate_multi_features(
            members, features.image_index, features.num_images, features.normalized_coords,
            features.scales_normalized, game_options, seed=options.random_seed)
        if game_options.merge_overlapping:
            labels = game.merged_labels(members[survives], strength[survives],
                                        features.image_index, features.num_images, gate=gate)
        else:
            labels = game.disjoint_labels(members[survives], strength[survives],
                                          features.num_features, min_length=2)
    else:  # pragma: no cover - check() rejects other values
        raise ValueError(f"unknown method {options.method!r}")
    labels = drop_short_tracks(labels, options.min_track_length)
    check_tracks(labels, features.image_index)
    return labels, gate


def _merged_tracks(features: FeatureSet, labels: np.ndarray, gate: geometry.EpipolarGate,
                   neighbours: np.ndarray, options: MultiMatchOptions) -> np.ndarray:
    """Tracks of one 3D point that the clustering or guided matching left apart, joined: a
    k-NN edge (b among the ``Geometry.merge_num_neighbors`` nearest descriptors of a) between
    two tracks, within a geometry of the completed view graph, joins them where the union
    still holds one feature per image (EC2) and ``Geometry.merge_min_agreement`` of its
    cross pairs with a geometry agree with it (EC3 relaxed); nearest edges first. An edge
    is a candidate only where it passes Lowe's ratio test both ways on the k-NN lists
    (``Geometry.merge_max_ratio``, :func:`_distinct_edges`): repeated structure lists two
    look-alikes of one image, a split track one feature of each.

    With ``Geometry.merge_singletons`` a feature in no track joins a track by the same
    test (no two such features make one): on the synthetic collection most of what a
    second guided pass finds is the very feature of the image that the k-NN list holds,
    in a track lacking the query's image, which the tree did not join (docs/scale.md).

    After guided matching, which makes new tracks of two features in none where the
    point's track lacks both images: on the synthetic collection the two features of a
    true correspondence lie in different tracks 1.5% of the time after merging on the
    putative matches before guided matching, 0.5% after this (docs/experiments.md)."""
    a, b = _edges_between_tracks(neighbours, labels, options.geometry.merge_num_neighbors,
                                 admits=lambda a, b: gate.admits(a, b, features.image_index),
                                 singletons=options.geometry.merge_singletons)
    distances = pair_distances(features.descriptors, a, b)
    ratio = options.geometry.merge_max_ratio
    if ratio < 1:
        keep = (_distinct_edges(features, neighbours, a, b, distances, ratio)
                & _distinct_edges(features, neighbours, b, a, distances, ratio))
        a, b, distances = a[keep], b[keep], distances[keep]
    order = np.lexsort((b, a, distances))
    merged = _joined_tracks(features, labels, a[order], b[order], gate, options)
    if logger.isEnabledFor(logging.INFO):  # two sorts of every label: only when logged
        logger.info("track merging: %d candidate edges; %d tracks -> %d", a.size,
                    np.unique(labels[labels >= 0]).size, np.unique(merged[merged >= 0]).size)
    return merged


#: Rows of the k-NN lists per block of :func:`_edges_between_tracks`.
_EDGE_ROWS = 1 << 20
#: Edges per block of :func:`_distinct_edges` (each reads a whole k-NN list).
_RATIO_EDGES = 1 << 16


def _distinct_edges(features: FeatureSet, neighbours: np.ndarray, a: np.ndarray,
                    b: np.ndarray, distances: np.ndarray, ratio: float) -> np.ndarray:
    """(E,) bool: Lowe's ratio test of the edges a -> b (squared ``distances``) on a's k-NN
    list: no other feature of b's image in it lies within |a - b| / ratio of a (a list
    without another feature of that image passes)."""
    image = features.image_index
    keep = np.ones(a.size, bool)
    for start in range(0, a.size, _RATIO_EDGES):
        stop = start + _RATIO_EDGES
        lists = np.asarray(neighbours[a[start:stop]])
        head = b[start:stop, None]
        rival = ((lists >= 0) & (lists != head)
                 & (image[np.maximum(lists, 0)] == image[head]))
        rows, columns = np.nonzero(rival)
        rival_distances = pair_distances(features.descriptors, a[start:stop][rows],
                                         lists[rows, columns])
        nearest = np.full(lists.shape[0], np.inf, np.float32)
        np.minimum.at(nearest, rows, rival_distances)
        keep[start:stop] = distances[start:stop] < ratio * ratio * nearest
    return keep


def _edges_between_tracks(neighbours: np.ndarray, labels: np.ndarray, k: int,
                          admits=None, singletons: bool = False) -> tuple:
    """(a, b) int64: the edges from each feature a to the first k of its k-NN list whose
    b lies in another track, both in tracks (with ``singletons``, one of them may be in
    none), and which ``admits(a, b)`` (a bool mask; e.g. the epipolar gate) keeps; the
    lists read in blocks of rows, each block's edges filtered before the next is read
    (memory: the edges kept, not every head edge)."""
    parts_a, parts_b = [], []
    for start in range(0, neighbours.shape[0], _EDGE_ROWS):
        heads = np.asarray(neighbours[start:start + _EDGE_ROWS, :k])
        own = labels[start:start + heads.shape[0], None]
        other = np.where(heads >= 0, labels[heads], -1)
        tracked = ((own >= 0) | (other >= 0)) if singletons else ((own >= 0) & (other >= 0))
        rows, columns = np.nonzero(tracked & (own != other) & (heads >= 0))
        a, b = (rows + start).astype(np.int64), heads[rows, columns].astype(np.int64)
        if admits is not None:
            keep = admits(a, b)
            a, b = a[keep], b[keep]
        parts_a.append(a)
        parts_b.append(b)
    if not parts_a:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(parts_a), np.concatenate(parts_b)


def _joined_tracks(features: FeatureSet, labels: np.ndarray, a: np.ndarray, b: np.ndarray,
                   gate: geometry.EpipolarGate, options: MultiMatchOptions) -> np.ndarray:
    """Edges (a, b) join the tracks of their features, in order, where the union holds one
    feature per image (EC2) and ``Geometry.merge_min_agreement`` of its cross pairs with a
    geometry agree (EC3 relaxed); no new tracks. Track merging's and the twins' join."""
    return extend_tracks(labels, a, b, features.image_index, num_images=features.num_images,
                         gate=gate, max_hops=_max_hops(options), new_tracks=False,
                         min_agreement=options.geometry.merge_min_agreement)


def _max_hops(options: MultiMatchOptions) -> int:
    """The view-graph reach of a track that extends or joins tracks: QuickMatch's."""
    return options.quickmatch.max_hops if options.method == Method.QUICKMATCH else 0


def _guided_tracks(features: FeatureSet, labels: np.ndarray, gate: geometry.EpipolarGate,
                   options: MultiMatchOptions, neighbours, client=None) -> np.ndarray:
    """The tracks extended by guided matching of the features in none (see
    :mod:`colmap_multimatch.guided`), nearest matches first; then, with
    ``Geometry.guided_extend_max_listed`` above ``guided_max_listed``, a second pass over the
    features still in none, into the images their k-NN lists hold a few look-alikes of,
    whose matches only extend tracks."""
    from tqdm.auto import tqdm

    first = options.geometry.guided_max_listed
    second = options.geometry.guided_extend_max_listed
    passes = [(first, -1, options.geometry.guided_listed_on_band,
               options.geometry.guided_new_tracks)]
    if neighbours is not None and first >= 0 and (second < 0 or second > first):
        passes.append((second, first, False, False))
    with tqdm(total=gate.geometry.num_pairs * len(passes), desc="guided matching",
              unit="pair", disable=not options.progress, leave=False) as bar:
        for max_listed, min_listed, on_band, new_tracks in passes:
            a, b, distances = guided.guided_matches(
                gate.points, features.descriptors, features.offsets, labels < 0,
                gate.geometry, max_error=gate.max_error,
                max_ratio=options.geometry.guided_max_ratio, neighbours=neighbours,
                max_listed=max_listed, min_listed=min_listed, listed_on_band=on_band,
                max_pairs=options.geometry.guided_max_num_pairs, progress=_checked(bar.update),
                client=client)
            order = np.lexsort((b, a, distances))
            logger.info("guided matching (listed %d to %d): %d matches of %d features in no "
                        "track", min_listed + 1, max_listed, a.size, int((labels < 0).sum()))
            labels = extend_tracks(labels, a[order], b[order], features.image_index,
                                   num_images=features.num_images, gate=gate,
                                   max_hops=_max_hops(options), new_tracks=new_tracks)
    return drop_short_tracks(labels, options.min_track_length)


def _checked(update):
    """A progress callback that is also a signal checkpoint (see ``_signals.deferred``)."""
    def call(n=1):
        update(n)
        _signals.checkpoint()
    return call


def _min_num_inliers(verification_options) -> int:
    import pycolmap

    return int((verification_options or pycolmap.TwoViewGeometryOptions()).min_num_inliers)


def _method_kernels(method: Method) -> list:
    """Kernels that every run of the method calls (geometry's with the epipolar gate)."""
    if method == Method.GAME:
        return [game.dynamics._replicator_batch, geometry._nearest_per_image]
    return [_break_tree, geometry._nearest_per_image]


def _rows_dtype(features: FeatureSet) -> str | None:
    """The type of descriptor rows guided matching's kernel gets (:func:`guided.guided_matches`):
    "uint8" for SIFT as stored, "float32" for unit rows (learned descriptors); None for any
    other (its kernel compiles as it is called)."""
    raw = getattr(features.descriptors, "raw", None)
    dtype = str(np.dtype(raw.dtype if raw is not None else features.descriptors.dtype))
    return dtype if dtype in _compile_ahead.ROW_DTYPES else None


#: How the first-run warning names the descriptor rows.
_ROW_KINDS = {"uint8": "SIFT (uint8)", "float32": "float32 (learned)"}


def _guides(options: MultiMatchOptions) -> bool:
    geometry = options.effective().geometry
    return geometry.epipolar_gate and geometry.guided_matching


def _kernels_cold(options: MultiMatchOptions, rows: str | None) -> bool:
    """Whether this run compiles kernels: the method's (cold after an install), or guided
    matching's for descriptor rows of type ``rows`` (:func:`_rows_dtype`; cold also for a
    first ALIKED run after SIFT's)."""
    return numba_cache_cold(_method_kernels(options.method)) or (
        _guides(options) and rows is not None
        and numba_cache_cold([guided._guided_batch], rows))


def _compiles_ahead(options: MultiMatchOptions, rows: str | None, client) -> bool:
    """Whether the run may compile guided matching's kernel in a second process
    (:mod:`colmap_multimatch._compile_ahead`): in this process (on Dask the workers compile),
    with guided matching on, over descriptor rows of a type it compiles for (``rows``,
    :func:`_rows_dtype`)."""
    return bool(options.compile_ahead and client is None and _guides(options)
                and rows is not None)


#: pycolmap.FeatureMatchingOptions fields that mean the same here (MultiMatchOptions' name).
_COLMAP_MATCHING_FIELDS = ("num_threads", "skip_geometric_verification")


def _changed_fields(given: dict, default: dict, prefix: str = "") -> list[str]:
    """The dotted names of the fields of ``given`` (a pycolmap ``todict()``) that differ
    from ``default``'s."""
    changed = []
    for key, value in given.items():
        if isinstance(value, dict):
            changed += _changed_fields(value, default.get(key, {}), f"{prefix}{key}.")
        elif value != default.get(key):
            changed.append(f"{prefix}{key}")
    return changed


def from_colmap_options(options: MultiMatchOptions, matching_options=None, pairing_options=None,
                        device=None) -> MultiMatchOptions:
    """``options`` with what applies of ``pycolmap.match_exhaustive``'s own arguments, so that
    a call to it runs unchanged as a call to :func:`match_database`.

    Of ``matching_options`` (``pycolmap.FeatureMatchingOptions``) num_threads and
    skip_geometric_verification mean the same here and are taken; every other field, the
    ``pairing_options`` (``pycolmap.ExhaustivePairingOptions``) and a ``device`` tune
    COLMAP's pair-by-pair matcher, so where they differ from their defaults a warning
    names them as ignored. A num_threads set differently in both is a ValueError.
    """
    import pycolmap

    ignored = []
    if matching_options is not None:
        given = matching_options.todict()
        changed = _changed_fields(given, pycolmap.FeatureMatchingOptions().todict())
        updates = {}
        if "num_threads" in changed:
            if options.num_threads not in (-1, given["num_threads"]):
                raise ValueError(f"num_threads is {options.num_threads} in the options but "
                                 f"{given['num_threads']} in matching_options: set one")
            updates["num_threads"] = int(given["num_threads"])
        if "skip_geometric_verification" in changed:
            updates["skip_geometric_verification"] = bool(given["skip_geometric_verification"])
        options = dataclasses.replace(options, **updates)
        ignored += [f"matching_options.{name} (--SiftMatching.{name[5:]})"
                    if name.startswith("sift.") else
                    f"matching_options.{name} (--FeatureMatching.{name})"
                    for name in changed if name not in _COLMAP_MATCHING_FIELDS]
    if pairing_options is not None:
        ignored += [f"pairing_options.{name} (--ExhaustiveMatching.{name})"
                    for name in _changed_fields(pairing_options.todict(),
                                                pycolmap.ExhaustivePairingOptions().todict())]
    if device is not None and device not in (pycolmap.Device.auto, pycolmap.Device.cpu):
        ignored.append(f"device={device.name}")
    if ignored:
        logger.warning("ignored, as they tune COLMAP's pair-by-pair matcher (this one matches "
                       "all images at once on the CPU): %s", ", ".join(ignored))
    return options


def match_database(database_path: str | os.PathLike, options: MultiMatchOptions | None = None,
                   verification_options=None, *, matching_options=None, pairing_options=None,
                   device=None) -> MatchSummary:
    """Match all images of a COLMAP database at once and write the tracks back.

    The drop-in for ``pycolmap.match_exhaustive(database_path, ...)``: afterwards the
    database holds matches and two-view geometries for every image pair that shares a
    track, ready for ``pycolmap.incremental_mapping``.

    Parameters
    ----------
    database_path : path
        An existing COLMAP database with keypoints and descriptors.
    options : MultiMatchOptions
    verification_options : pycolmap.TwoViewGeometryOptions, optional
        COLMAP's geometric verification options (its defaults if None).
    matching_options, pairing_options, device : optional
        ``pycolmap.match_exhaustive``'s own, accepted as keywords so that its calls run
        unchanged: see :func:`from_colmap_options` (num_threads and
        skip_geometric_verification apply; the rest is ignored with a warning).

    Returns
    -------
    MatchSummary

    Raises
    ------
    FileNotFoundError
        The database does not exist (nothing is created).
    ValueError
        Bad options; no images or descriptors; mixed descriptor dimensions;
        :class:`~colmap_multimatch.database.DatabaseNotEmptyError` if it already holds
        matches and ``options.overwrite`` is False.
    """
    from tqdm.auto import tqdm

    options = options or MultiMatchOptions()
    if not isinstance(options, MultiMatchOptions):
        raise TypeError(f"options must be a MultiMatchOptions, not {type(options).__name__}"
                        + (": pass pycolmap's as matching_options=..." if
                           type(options).__name__ == "FeatureMatchingOptions" else ""))
    options = from_colmap_options(options, matching_options, pairing_options, device)
    options.check()
    total_start = time.perf_counter()
    timings: dict[str, float] = {}
    db.check_verification_options(verification_options)
    path = db.check_writable(database_path, overwrite=options.overwrite,
                             busy_timeout=options.busy_timeout)

    # Everything from here on works on a private snapshot; its matches reach the user's
    # database in one SQLite transaction at the end (stage.commit): an error, a signal or a
    # kill anywhere before leaves the user's file as it was.
    with _pages.base_pages(), thread_limit(options.num_threads), \
            db.staged_copy(path, busy_timeout=options.busy_timeout) as stage, \
            cluster.connect(options.dask) as client, contextlib.ExitStack() as cleanup:
        staged = stage.path
        logger.info("stage: read")
        start = time.perf_counter()
        features = db.read_feature_set(staged, label=path,
                                       memmap_path=staged.with_suffix(".descriptors"),
                                       max_memory_bytes=int(options.max_memory_gb * 2**30))
        timings["read"] = time.perf_counter() - start
        logger.info("read %d features from %d images", features.num_features,
                    features.num_images)

        rows = _rows_dtype(features)
        if _kernels_cold(options, rows):
            logger.warning("first run on %s descriptors since install: numba compiles the "
                           "matcher's kernels once (about half a minute); later runs load them "
                           "in under a second", _ROW_KINDS.get(rows, "these"))
        # On a first run, guided matching's kernel compiles in a second process meanwhile.
        ahead = _compile_ahead.start(rows) if _compiles_ahead(options, rows, client) else None
        if ahead is not None:
            cleanup.callback(ahead.stop)
        logger.info("stage: neighbors")
        start = time.perf_counter()
        with tqdm(total=features.num_images + 1, desc="nearest neighbours", unit="image",
                  disable=not options.progress, leave=False) as bar, _signals.deferred():
            graph = knn_graph(features.descriptors, features.offsets, options.neighbors,
                              seed=options.random_seed, progress=_checked(bar.update),
                              client=client)
        timings["neighbors"] = time.perf_counter() - start
        # Guided matching, track merging and matching crowded components again need the
        # descriptors and the k-NN lists after the tracks.
        keep_lists = options.geometry.epipolar_gate and (
            options.geometry.guided_matching or options.geometry.merge_tracks
            or options.geometry.rematch_outside_share < 1)
        if options.method == Method.QUICKMATCH and not keep_lists:
            # QuickMatch needs the graph, not the descriptors (the bulk of the features'
            # memory): free them before the tracks are made.
            features = dataclasses.replace(features, descriptors=np.zeros(
                (0, features.descriptors.shape[1]), np.float32))

        logger.info("stage: matching")
        start = time.perf_counter()
        with _signals.deferred():
            labels, gate = _cluster(features, graph, options, progress=options.progress,
                                    client=client)
            # The tracks are made: the k-NN graph's memory goes back (its lists stay for
            # guided matching, which asks them which images a feature was compared with,
            # and for finding crowded components).
            neighbours = graph.indices if keep_lists else None
            del graph
            min_matches = 1 if gate is None else _min_num_inliers(verification_options)
            if ahead is not None:
                ahead.wait()  # its kernel is cached now: guided matching loads it
            labels, gate, first, second = _completed_tracks(
                features, labels, gate, options, min_num_inliers=min_matches,
                neighbours=neighbours, client=client)
            rematched, gate = _rematched(features, labels, gate, neighbours, options,
                                         min_num_inliers=min_matches, client=client)
            del neighbours
            if rematched is not labels:
                labels = rematched
                first, second = track_feature_pairs(labels, features.image_index)
            if gate is not None:
                # Only what COLMAP's verification can keep is written: matches within the pair's
                # geometry, pairs with at least its min_num_inliers of them.
                admitted = gate.admits(first, second, features.image_index)
                first, second = first[admitted], second[admitted]
            pair_matches = feature_pairs_to_pair_matches(first, second, features.image_index,
                                                         features.keypoint_index,
                                                         min_matches=min_matches)
            pair_matches = strongest_pairs(pair_matches, features.num_images,
                                           options.max_pairs_per_image)
        timings["matching"] = time.perf_counter() - start

        # Room for the matches in the copy and, at the commit, in the original and its log.
        db.check_free_space(path.parent, 3 * 16 * pair_matches.num_matches + 2**22,
                            "writing the matches")
        logger.info("stage: write")
        result = db.write_matches(
            staged, features, pair_matches, overwrite=options.overwrite,
            skip_geometric_verification=options.skip_geometric_verification,
            verification_options=verification_options, num_threads=options.num_threads,
            random_seed=options.random_seed, progress=options.progress)
        logger.info("stage: commit")
        start = time.perf_counter()
        stage.commit(overwrite=options.overwrite)
        result.seconds_write += time.perf_counter() - start
        logger.info("stage: done")
    timings["write"] = result.seconds_write
    timings["verification"] = result.seconds_verification
    timings["total"] = time.perf_counter() - total_start

    # The tracks the database holds: components of the written matches.
    labels = written_tracks(pair_matches, features.offsets)
    histogram = length_histogram(labels)
    return MatchSummary(
        num_images=features.num_images + len(features.skipped_images),
        num_images_without_features=len(features.skipped_images),
        images_without_features=list(features.skipped_images),
        num_features=features.num_features,
        num_tracks=sum(histogram.values()),
        num_features_in_tracks=int((labels >= 0).sum()),
        track_length_histogram=histogram,
        num_pairs_written=result.num_pairs_written,
        num_matches_written=result.num_matches_written,
        num_verified_pairs=result.num_verified_pairs,
        num_inlier_matches=result.num_inlier_matches,
        geometric_verification=not options.skip_geometric_verification,
        timings=timings,
    )
