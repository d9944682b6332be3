"""The constrained union-find that QuickMatch's tree breaking, track completion, guided
matching, track merging and the game's overlapping multi-features share: edges merged in a
given order, two clusters joining only where their images are disjoint (EC2), and with an
epipolar gate where every cross pair agrees with its two-view geometry (EC3) and their
images are near in the view graph; with a descriptor bound, EC1 as well.

    edges (in order) + clusters -> union_edges -> roots -> label_tracks -> tracks
"""

from __future__ import annotations

import numba
import numpy as np

from ._deprecation import deprecated_aliases
from .geometry import EpipolarGate, measure_epipolar_error


@numba.njit(cache=True)
def find_root(root, x):
    while root[x] != x:
        root[x] = root[root[x]]
        x = root[x]
    return x


@numba.njit(cache=True)
def find_consistent_clusters(head_a, head_b, next_member, image_index, points, num_images, keys,
                             fundamentals, max_error, reach, min_agreement):
    """EC3: every cross pair of the two clusters whose images have a geometry is within
    ``max_error`` px of its epipolar lines, and (with a (I, I) ``reach``) every other cross
    pair of images is near in the view graph. With ``min_agreement`` below 1, that share of
    the cross pairs with a geometry (at least one) suffices."""
    limited = reach.shape[0] > 0
    strict = min_agreement >= 1.0
    agree = 0
    disagree = 0
    m = head_a
    while m != -1:
        n = head_b
        while n != -1:
            error = measure_epipolar_error(points, keys, fundamentals, num_images, m, n,
                                           image_index[m], image_index[n])
            if error > max_error:
                if strict:
                    return False
                disagree += 1
            elif error >= 0.0:
                agree += 1
            elif limited and not reach[image_index[m], image_index[n]]:
                return False
            n = next_member[n]
        m = next_member[m]
    return strict or (agree >= 1 and agree >= min_agreement * (agree + disagree))


@numba.njit(cache=True)
def group_by_labels(labels):
    """Union-find state of the clusters ``labels`` (-1: a feature alone): root, size, and
    the members of each cluster as a linked list head[c] -> next_member[...] -> -1, tail[c]
    its last member."""
    num_points = labels.shape[0]
    root = np.arange(num_points)
    size = np.ones(num_points, np.int64)
    head = np.arange(num_points)
    tail = np.arange(num_points)
    next_member = np.full(num_points, -1, np.int64)
    first = np.full(labels.max() + 2 if num_points else 1, -1, np.int64)
    for x in range(num_points):
        label = labels[x]
        if label < 0:
            continue
        r = first[label]
        if r < 0:
            first[label] = x
            continue
        root[x] = r
        size[r] += 1
        next_member[tail[r]] = x
        tail[r] = x
    return root, size, head, tail, next_member


@numba.njit(cache=True)
def union_edges(edge_order, child, parent, edge_length, image_index, distinctiveness,
                rho_edge, num_images, points, keys, fundamentals, max_error, reach,
                initial_labels, min_larger_size, min_agreement, anchored):
    """The merge loop; ``anchored`` (N,) bool, or empty for none: two clusters that both
    hold an anchored feature never join (add mode: old tracks stay apart)."""
    num_points = image_index.shape[0]
    root, size, head, tail, next_member = group_by_labels(initial_labels)
    min_distinctiveness = distinctiveness.astype(np.float64).copy()
    use_anchors = anchored.shape[0] == num_points
    holds_anchor = np.zeros(num_points if use_anchors else 0, np.bool_)
    for x in range(num_points):
        r = root[x]
        min_distinctiveness[r] = min(min_distinctiveness[r], min_distinctiveness[x])
        if use_anchors and anchored[x]:
            holds_anchor[r] = True
    stamp = np.zeros(num_images, np.int64)
    for step in range(edge_order.shape[0]):
        e = edge_order[step]
        a = find_root(root, child[e])
        b = find_root(root, parent[e])
        if a == b:
            continue
        if use_anchors and holds_anchor[a] and holds_anchor[b]:
            continue
        bound = rho_edge * min(min_distinctiveness[a], min_distinctiveness[b])
        if not (bound > 0.0 and edge_length[e] <= bound):  # EC1
            continue
        # EC2: images of the two clusters disjoint (clusters hold <= num_images members).
        if size[a] < size[b]:
            a, b = b, a
        if size[a] < min_larger_size:  # (extend_tracks: a match of two features alone)
            continue
        mark = step + 1
        m = head[a]
        while m != -1:
            stamp[image_index[m]] = mark
            m = next_member[m]
        conflict = False
        m = head[b]
        while m != -1:
            if stamp[image_index[m]] == mark:
                conflict = True
                break
            m = next_member[m]
        if conflict:
            continue
        if max_error >= 0.0 and not find_consistent_clusters(head[a], head[b], next_member,
                                                             image_index,
                                                points, num_images, keys, fundamentals,
                                                max_error, reach, min_agreement):
            continue
        root[b] = a
        size[a] += size[b]
        next_member[tail[a]] = head[b]
        tail[a] = tail[b]
        min_distinctiveness[a] = min(min_distinctiveness[a], min_distinctiveness[b])
        if use_anchors:
            holds_anchor[a] = holds_anchor[a] or holds_anchor[b]
    labels = np.empty(num_points, np.int64)
    for x in range(num_points):
        labels[x] = find_root(root, x)
    return labels, size


def label_tracks(roots: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Labels 0..T-1 of the clusters of two or more features, numbered in order of each
    track's first feature; -1 for features alone."""
    in_track = size[roots] >= 2
    labels = np.full(roots.shape[0], -1, np.int64)
    unique_roots, first_seen = np.unique(roots[in_track], return_index=True)
    order = np.argsort(first_seen, kind="stable")
    relabel = np.empty(unique_roots.shape[0], np.int64)
    relabel[order] = np.arange(unique_roots.shape[0])
    labels[in_track] = relabel[np.searchsorted(unique_roots, roots[in_track])]
    return labels


def extend_tracks(labels: np.ndarray, a: np.ndarray, b: np.ndarray, image_index: np.ndarray,
                  *, num_images: int, gate: EpipolarGate, max_hops: int = 0,
                  new_tracks: bool = True, min_agreement: float = 1.0) -> np.ndarray:
    """The tracks ``labels`` extended by the matches (a, b), in their order, under EC2 and
    EC3 (and the ``max_hops`` reach, as :func:`break_tree`): a match joins its two tracks
    (or features alone) only if the union still holds one feature per image and agrees with
    every two-view geometry. The tracks themselves are kept whole. With ``new_tracks``
    False a match of two features that are both in no track is skipped (a feature then
    joins a track only where it agrees with all of the track's geometries). With
    ``min_agreement`` below 1, two tracks join where that share of their cross pairs with a
    geometry agree with it (see ``merge_edges``).

    Returns
    -------
    labels : (N,) int64, numbered as :func:`break_tree`'s.
    """
    labels = np.asarray(labels, np.int64)
    if image_index.shape[0] == 0:
        return labels.copy()
    roots, size = merge_edges(a, b, image_index, num_images=num_images, gate=gate,
                              reach=compute_view_graph_reach(gate, max_hops), initial_labels=labels,
                              new_tracks=new_tracks, min_agreement=min_agreement)
    return label_tracks(roots, size)


#: union_edges' ``anchored`` for none.
NO_ANCHORS = np.zeros(0, np.bool_)


#: No limit on how far apart in the view graph a track's images may be.
NO_REACH = np.zeros((0, 0), np.bool_)


#: Above this many images the reach matrix (I x I bytes) is not made: no limit.
MAX_REACH_IMAGES = 20_000


def compute_view_graph_reach(gate: EpipolarGate | None, max_hops: int) -> np.ndarray:
    """(I, I) bool: image pairs at most ``max_hops`` pairs with a geometry apart in the
    gate's view graph (an image reaches itself; an image without any geometry reaches
    every image); empty (no limit) without a gate, with ``max_hops`` 0, or past
    MAX_REACH_IMAGES images.

    A track that holds images i and j whose pair has no geometry is then still allowed
    where i and j see a common neighbor (max_hops 2): a wide baseline of a ring or a
    facade, rather than two places of a collection that share only a repeated texture.
    """
    if gate is None or max_hops < 1 or gate.geometry.num_images > MAX_REACH_IMAGES:
        return NO_REACH
    from scipy import sparse

    n = gate.geometry.num_images
    keys = gate.geometry.keys
    adjacency = sparse.coo_matrix((np.ones(2 * keys.size, np.int32),
                                   (np.r_[keys // n, keys % n], np.r_[keys % n, keys // n])),
                                  shape=(n, n)).tocsr()
    adjacency.data[:] = 1  # the pairs are unique; summed duplicates would not matter
    reach = (sparse.identity(n, np.int32, format="csr") + adjacency).astype(bool)
    step = reach.astype(np.int32)
    for _ in range(max_hops - 1):
        reach = ((reach.astype(np.int32) @ step) > 0).tocsr()
    reach = np.asarray(reach.toarray(), np.bool_)
    # An image without any geometry is not placed by the view graph: no limit for it.
    unplaced = np.asarray(adjacency.sum(axis=1)).ravel() == 0
    reach[unplaced, :] = True
    reach[:, unplaced] = True
    return reach


def unpack_gate_arrays(gate: EpipolarGate | None, num_images: int) -> tuple:
    """The gate as the tree-breaking kernel's arguments (max_error -1: no gate)."""
    if gate is None:
        return np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3, 3)), -1.0
    if gate.geometry.num_images != num_images:
        raise ValueError(f"the gate's geometry is of {gate.geometry.num_images} images, "
                         f"the features of {num_images}")
    return (np.asarray(gate.points, np.float64), gate.geometry.keys,
            gate.geometry.fundamentals, float(gate.max_error))


def merge_edges(child: np.ndarray, parent: np.ndarray, image_index: np.ndarray, *,
                num_images: int, gate: EpipolarGate | None = None, reach=NO_REACH,
                initial_labels=None, new_tracks: bool = True, min_agreement: float = 1.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Union-find over edges in the given order under EC2 (and EC3 with a ``gate``, the
    ``reach`` of :func:`compute_view_graph_reach`), without EC1: the tree breaking's merge rule for
    edges that carry no descriptor distance (the game's overlapping multi-features, the
    guided matches of :func:`extend_tracks`), from the clusters ``initial_labels`` (none:
    every feature alone); with ``new_tracks`` False an edge of two features alone is skipped.
    With ``min_agreement`` m < 1, EC3 asks only that a share m of the cross pairs with a
    geometry (at least one) be within it (EC2 and the reach still hold for all).

    Returns
    -------
    roots : (N,) int64
        Cluster root of every feature.
    size : (N,) int64
        Cluster size, indexed by root.
    """
    child = np.asarray(child, np.int64)
    edges = np.arange(child.size, dtype=np.int64)
    num_images = int(max(num_images, 1))
    if initial_labels is None:
        initial_labels = np.full(image_index.shape[0], -1, np.int64)
    return union_edges(edges, child, np.asarray(parent, np.int64), np.zeros(child.size),
                       np.asarray(image_index, np.int64), np.ones(image_index.shape[0]), 1.0,
                       num_images, *unpack_gate_arrays(gate, num_images), reach,
                       np.asarray(initial_labels, np.int64), 1 if new_tracks else 2,
                       float(min_agreement), NO_ANCHORS)


#: The numba kernels every run calls (compiled ahead, warmed by the tests).
KERNELS = (union_edges,)


__getattr__ = deprecated_aliases(globals())
