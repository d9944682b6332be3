"""Track merging: tracks of one 3D point that the clustering or guided matching left
apart, joined along the k-NN graph's edges within the view graph's geometries (EC2, EC3
relaxed by ``TrackMerging.min_agreement``).

    tracks + k-NN lists + epipolar gate -> candidate edges between tracks -> Lowe's ratio
    test both ways -> union under EC2/EC3, nearest edges first -> tracks
"""

from __future__ import annotations

import logging

import numpy as np

from ._deprecation import deprecated_aliases
from .features import FeatureSet
from .geometry import EpipolarGate
from .neighbors import compute_pair_distances
from .options import MultiMatchOptions
from .union_find import extend_tracks

logger = logging.getLogger(__name__)


def merge_tracks(features: FeatureSet, labels: np.ndarray, gate: EpipolarGate,
                   neighbors: np.ndarray, options: MultiMatchOptions) -> np.ndarray:
    """Tracks of one 3D point that the clustering or guided matching left apart, joined: a
    k-NN edge (b among the ``TrackMerging.num_neighbors`` nearest descriptors of a) between
    two tracks, within a geometry of the completed view graph, joins them where the union
    still holds one feature per image (EC2) and ``TrackMerging.min_agreement`` of its
    cross pairs with a geometry agree with it (EC3 relaxed); nearest edges first. An edge
    is a candidate only where it passes Lowe's ratio test both ways on the k-NN lists
    (``TrackMerging.max_ratio``, :func:`filter_ratio_test_edges`): repeated structure lists two
    look-alikes of one image, a split track one feature of each.

    With ``TrackMerging.singletons`` a feature in no track joins a track by the same
    test (no two such features make one): the feature a k-NN list holds, in a track
    lacking the query's image, that the tree did not join.

    It runs after guided matching, which makes new tracks of two features in none where
    the point's track lacks both images."""
    a, b = find_edges_between_tracks(neighbors, labels, options.merging.num_neighbors,
                                     admits=lambda a, b: gate.admits(a, b, features.image_index),
                                     singletons=options.merging.singletons)
    distances = compute_pair_distances(features.descriptors, a, b)
    ratio = options.merging.max_ratio
    if ratio < 1:
        keep = (filter_ratio_test_edges(features, neighbors, a, b, distances, ratio)
                & filter_ratio_test_edges(features, neighbors, b, a, distances, ratio))
        a, b, distances = a[keep], b[keep], distances[keep]
    order = np.lexsort((b, a, distances))
    merged = join_tracks(features, labels, a[order], b[order], gate, options)
    if logger.isEnabledFor(logging.INFO):  # two sorts of every label: only when logged
        logger.info("track merging: %d candidate edges; %d tracks -> %d", a.size,
                    np.unique(labels[labels >= 0]).size, np.unique(merged[merged >= 0]).size)
    return merged


#: Rows of the k-NN lists per block of :func:`find_edges_between_tracks`.
EDGE_ROWS = 1 << 20
#: Edges per block of :func:`filter_ratio_test_edges` (each reads a whole k-NN list).
RATIO_EDGES = 1 << 16


def filter_ratio_test_edges(features: FeatureSet, neighbors: np.ndarray, a: np.ndarray,
                            b: np.ndarray, distances: np.ndarray, ratio: float) -> np.ndarray:
    """(E,) bool: Lowe's ratio test of the edges a -> b (squared ``distances``) on a's k-NN
    list: no other feature of b's image in it lies within |a - b| / ratio of a (a list
    without another feature of that image passes)."""
    image = features.image_index
    keep = np.ones(a.size, bool)
    for start in range(0, a.size, RATIO_EDGES):
        stop = start + RATIO_EDGES
        lists = np.asarray(neighbors[a[start:stop]])
        head = b[start:stop, None]
        rival = ((lists >= 0) & (lists != head)
                 & (image[np.maximum(lists, 0)] == image[head]))
        rows, columns = np.nonzero(rival)
        rival_distances = compute_pair_distances(features.descriptors, a[start:stop][rows],
                                                 lists[rows, columns])
        nearest = np.full(lists.shape[0], np.inf, np.float32)
        np.minimum.at(nearest, rows, rival_distances)
        keep[start:stop] = distances[start:stop] < ratio * ratio * nearest
    return keep


def find_edges_between_tracks(neighbors: np.ndarray, labels: np.ndarray, k: int,
                              admits=None, singletons: bool = False) -> tuple:
    """(a, b) int64: the edges from each feature a to the first k of its k-NN list whose
    b lies in another track, both in tracks (with ``singletons``, one of them may be in
    none), and which ``admits(a, b)`` (a bool mask; e.g. the epipolar gate) keeps; the
    lists read in blocks of rows, each block's edges filtered before the next is read
    (memory: the edges kept, not every head edge)."""
    parts_a, parts_b = [], []
    for start in range(0, neighbors.shape[0], EDGE_ROWS):
        heads = np.asarray(neighbors[start:start + EDGE_ROWS, :k])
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


def join_tracks(features: FeatureSet, labels: np.ndarray, a: np.ndarray, b: np.ndarray,
                   gate: EpipolarGate, options: MultiMatchOptions) -> np.ndarray:
    """Edges (a, b) join the tracks of their features, in order, where the union holds one
    feature per image (EC2) and ``TrackMerging.min_agreement`` of its cross pairs with a
    geometry agree (EC3 relaxed); no new tracks. Track merging's and the twins' join."""
    return extend_tracks(labels, a, b, features.image_index, num_images=features.num_images,
                         gate=gate, max_hops=options.track_max_hops, new_tracks=False,
                         min_agreement=options.merging.min_agreement)


__getattr__ = deprecated_aliases(globals())
