"""QuickMatch: multi-image matching by density-based clustering.

R. Tron, X. Zhou, C. Esteves, K. Daniilidis, "Fast Multi-Image Matching via Density-Based
Clustering", ICCV 2017, section 4, on a k-nearest-neighbour graph (section 4.4, point 5):

- density (Eq. 3-4): D(x_j) = sum_i a(d_i) exp(-|x_j - x_i|^2 / (2 (rho_den d_i)^2)) over x_j
  itself and its k nearest neighbours x_i, with a(d) = log(1 + d);
- tree (Eq. 5): the parent of x_j is its nearest neighbour of higher density in another image;
- tree breaking (section 4.3, Alg. 1): tree edges shortest first; merge two clusters only if
  (EC1) the edge is at most rho_edge * min(mDist(C), mDist(C')), mDist being the smallest
  distinctiveness in a cluster, and (EC2) the clusters cover disjoint sets of images.

With the epipolar gate (ours, not the paper's): the tree runs along neighbours within the
gate, merges also obey EC3 (every two features of a track agree with their pair's geometry),
and after the tree the view graph's putative matches within their pair's geometry are merged,
nearest first, under EC2 and EC3 (``QuickMatchOptions.complete_tracks``): they carry what EC1
cuts on wide baselines (templeSparseRing: 13 -> 16 of 16 images registered).

Choices where the paper is silent: density ties are broken by feature index, so the tree is
acyclic even for identical descriptors; a feature whose own image holds an identical
descriptor has distinctiveness 0 and matches nothing (EC1 with a zero bound is taken as
failed: no ratio test can tell such twins apart).
"""

from __future__ import annotations

import numba
import numpy as np

from .geometry import EpipolarGate, epipolar_error
from .neighbors import NeighborGraph
from .options import QuickMatchOptions

#: Floor of the kernel bandwidth, so that zero distinctiveness does not divide by zero.
_MIN_BANDWIDTH = 1e-6
#: Rows of the k-NN graph per block of the vectorised stages (bounded temporaries).
_ROWS_PER_BLOCK = 1 << 18


@numba.njit(cache=True, parallel=True)
def _kernel_exponents(indices, distances, sigma, begin, out):
    """out[r, t] = -|x_i - x_j|^2 / (2 sigma_j^2) for row i = begin + r and its t-th
    neighbour j (-inf where none: its kernel is 0)."""
    for r in numba.prange(out.shape[0]):
        i = begin + r
        for t in range(out.shape[1]):
            j = indices[i, t]
            if j >= 0:
                d = np.float64(distances[i, t])
                out[r, t] = -(d * d) / (2.0 * sigma[j] ** 2)
            else:
                out[r, t] = -np.inf


@numba.njit(cache=True, parallel=True)
def _add_kernel_sums(indices, kernels, amplification, begin, out):
    """out[begin + r] += sum_t a(d_j) kernels[r, t], summed in numpy's pairwise order of a
    row of k <= 128 terms (eight interleaved partial sums, then the tail)."""
    k = kernels.shape[1]
    tail = k - k % 8 if k >= 8 else 0
    for r in numba.prange(kernels.shape[0]):
        i = begin + r
        partial = np.zeros(8)
        for t in range(tail):
            j = indices[i, t]
            partial[t % 8] += amplification[j] * kernels[r, t] if j >= 0 else 0.0
        total = 0.0
        if tail > 0:
            total = ((partial[0] + partial[1]) + (partial[2] + partial[3])) + (
                (partial[4] + partial[5]) + (partial[6] + partial[7]))
        for t in range(tail, k):
            j = indices[i, t]
            total += amplification[j] * kernels[r, t] if j >= 0 else 0.0
        out[i] += total


def density(graph: NeighborGraph, *, rho_den: float = 0.25) -> np.ndarray:
    """Kernel density at every descriptor (Eq. 3-4), on the k-NN graph.

    Parameters
    ----------
    graph : NeighborGraph
        ``indices`` and ``distances`` (N, k), ``distinctiveness`` (N,).
    rho_den : float
        Bandwidth ratio: the kernel centred at x_i has sigma = rho_den * d_i.

    Returns
    -------
    (N,) float64
    """
    d = graph.distinctiveness.astype(np.float64)
    amplification = np.log1p(d)
    sigma = np.maximum(rho_den * d, _MIN_BANDWIDTH)
    out = amplification.copy()
    indices, distances = np.asarray(graph.indices), np.asarray(graph.distances)
    # In blocks of rows (one bounded (rows, k) scratch at any N); the exponential is numpy's,
    # so the values are those of the vectorised formula to the last bit.
    for start in range(0, d.shape[0], _ROWS_PER_BLOCK):
        stop = min(start + _ROWS_PER_BLOCK, d.shape[0])
        kernels = np.empty((stop - start, indices.shape[1]))
        _kernel_exponents(indices, distances, sigma, start, kernels)
        np.exp(kernels, out=kernels)
        _add_kernel_sums(indices, kernels, amplification, start, out)
    return out


def density_rank(values: np.ndarray) -> np.ndarray:
    """Strict total order of densities, ties broken by index: (N,) int64 ranks."""
    order = np.lexsort((np.arange(values.shape[0]), values))
    rank = np.empty(values.shape[0], dtype=np.int64)
    rank[order] = np.arange(values.shape[0])
    return rank


def build_tree(graph: NeighborGraph, image_index: np.ndarray, rank: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Parent of every descriptor (Eq. 5): nearest neighbour of higher density in another image.

    Returns
    -------
    parent : (N,) int64
        -1 for roots (no such neighbour among the k nearest).
    parent_distance : (N,) float32
        inf for roots.
    """
    num_points = image_index.shape[0]
    if num_points == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    parent = np.full(num_points, -1, np.int64)
    parent_distance = np.full(num_points, np.inf, np.float32)
    for start in range(0, num_points, _ROWS_PER_BLOCK):  # bounded temporaries, as density()
        rows = np.arange(start, min(start + _ROWS_PER_BLOCK, num_points))
        indices = graph.indices[rows]
        valid = indices >= 0
        neighbor = np.where(valid, indices, 0)
        candidate = (valid & (image_index[neighbor] != image_index[rows, None])
                     & (rank[neighbor] > rank[rows, None]))
        first = np.argmax(candidate, axis=1)
        local = np.arange(rows.size)
        has_parent = candidate[local, first]
        parent[rows] = np.where(has_parent, neighbor[local, first], -1)
        parent_distance[rows] = np.where(has_parent, graph.distances[rows][local, first],
                                         np.inf)
    return parent, parent_distance


@numba.njit(cache=True, parallel=True)
def _gated_parents(indices, distances, image_index, rank, points, num_images, keys,
                   fundamentals, max_error, parent, parent_distance):
    for a in numba.prange(indices.shape[0]):
        for t in range(indices.shape[1]):
            b = indices[a, t]
            if b < 0:
                continue
            ia, ib = image_index[a], image_index[b]
            if ia == ib or rank[b] <= rank[a]:
                continue
            if epipolar_error(points, keys, fundamentals, num_images, a, b, ia,
                              ib) > max_error:  # no geometry (-1): kept, as gate_neighbours
                continue
            parent[a] = b
            parent_distance[a] = distances[a, t]
            break


def gated_tree(graph: NeighborGraph, image_index: np.ndarray, rank: np.ndarray,
               gate: EpipolarGate) -> tuple[np.ndarray, np.ndarray]:
    """:func:`build_tree` on the k-NN lists within the epipolar gate
    (:func:`~colmap_multimatch.geometry.gate_neighbours`, neighbours between images without
    a geometry kept): the parent is the nearest neighbour of higher density in another image
    that the gate admits. One pass over the lists; the gated lists are never made."""
    num_points = image_index.shape[0]
    parent = np.full(num_points, -1, np.int64)
    parent_distance = np.full(num_points, np.inf, np.float32)
    if num_points:
        _gated_parents(graph.indices, graph.distances, np.asarray(image_index, np.int64),
                       np.asarray(rank, np.int64), np.asarray(gate.points, np.float64),
                       np.int64(gate.geometry.num_images), gate.geometry.keys,
                       gate.geometry.fundamentals, float(gate.max_error), parent,
                       parent_distance)
    return parent, parent_distance


@numba.njit(cache=True)
def _find(root, x):
    while root[x] != x:
        root[x] = root[root[x]]
        x = root[x]
    return x


@numba.njit(cache=True)
def _consistent(head_a, head_b, next_member, image_index, points, num_images, keys,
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
            error = epipolar_error(points, keys, fundamentals, num_images, m, n,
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
def _clusters(labels):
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
def _break_tree(edge_order, child, parent, edge_length, image_index, distinctiveness,
                rho_edge, num_images, points, keys, fundamentals, max_error, reach,
                initial_labels, min_larger_size, min_agreement):
    num_points = image_index.shape[0]
    root, size, head, tail, next_member = _clusters(initial_labels)
    min_distinctiveness = distinctiveness.astype(np.float64).copy()
    for x in range(num_points):
        r = root[x]
        min_distinctiveness[r] = min(min_distinctiveness[r], min_distinctiveness[x])
    stamp = np.zeros(num_images, np.int64)
    for step in range(edge_order.shape[0]):
        e = edge_order[step]
        a = _find(root, child[e])
        b = _find(root, parent[e])
        if a == b:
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
        if max_error >= 0.0 and not _consistent(head[a], head[b], next_member, image_index,
                                                points, num_images, keys, fundamentals,
                                                max_error, reach, min_agreement):
            continue
        root[b] = a
        size[a] += size[b]
        next_member[tail[a]] = head[b]
        tail[a] = tail[b]
        min_distinctiveness[a] = min(min_distinctiveness[a], min_distinctiveness[b])
    labels = np.empty(num_points, np.int64)
    for x in range(num_points):
        labels[x] = _find(root, x)
    return labels, size


def break_tree(parent: np.ndarray, parent_distance: np.ndarray, image_index: np.ndarray,
               distinctiveness: np.ndarray, *, rho_edge: float, num_images: int,
               gate: EpipolarGate | None = None, extra_edges=None,
               max_hops: int = 0) -> np.ndarray:
    """Break the tree into clusters under EC1 and EC2 (section 4.3), and with a ``gate``
    under EC3: no two features of the merged cluster break their images' epipolar geometry,
    and with ``max_hops`` >= 1 no two of its images without a geometry are more than
    ``max_hops`` image pairs with a geometry apart (:func:`view_graph_reach`).

    ``extra_edges`` (a, b), optional, are merged after the tree's edges, in their order,
    under EC2 and EC3 but not EC1 (they carry no descriptor distance to test): the
    geometrically verified matches that complete the tracks (see :func:`quickmatch`).

    Returns
    -------
    labels : (N,) int64
        Track label of every feature, 0..T-1 numbered in order of each track's first
        feature; -1 for features left alone.
    """
    num_points = image_index.shape[0]
    if num_points == 0:
        return np.zeros(0, np.int64)
    edges = np.flatnonzero(parent >= 0)
    # Shortest first; equal lengths in feature order, so the result is deterministic.
    edge_order = edges[np.lexsort((edges, parent_distance[edges]))].astype(np.int64)
    child = np.arange(num_points, dtype=np.int64)
    parent = parent.astype(np.int64)
    edge_length = parent_distance.astype(np.float64)
    if extra_edges is not None and len(extra_edges[0]):
        extra_a, extra_b = (np.asarray(x, np.int64) for x in extra_edges)
        edge_order = np.concatenate([edge_order, num_points + np.arange(extra_a.size)])
        child = np.concatenate([child, extra_a])
        parent = np.concatenate([parent, extra_b])
        edge_length = np.concatenate([edge_length, np.zeros(extra_a.size)])  # EC1 passes
    roots, size = _break_tree(edge_order, child, parent, edge_length,
                              image_index.astype(np.int64),
                              distinctiveness.astype(np.float64),
                              float(rho_edge), int(max(num_images, 1)),
                              *_gate_arrays(gate, int(max(num_images, 1))),
                              view_graph_reach(gate, max_hops),
                              np.full(num_points, -1, np.int64), 1, 1.0)
    return _track_labels(roots, size)


def _track_labels(roots: np.ndarray, size: np.ndarray) -> np.ndarray:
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
                              reach=view_graph_reach(gate, max_hops), initial_labels=labels,
                              new_tracks=new_tracks, min_agreement=min_agreement)
    return _track_labels(roots, size)


#: No limit on how far apart in the view graph a track's images may be.
_NO_REACH = np.zeros((0, 0), np.bool_)
#: Above this many images the reach matrix (I x I bytes) is not made: no limit.
_MAX_REACH_IMAGES = 20_000


def view_graph_reach(gate: EpipolarGate | None, max_hops: int) -> np.ndarray:
    """(I, I) bool: image pairs at most ``max_hops`` pairs with a geometry apart in the
    gate's view graph (an image reaches itself; an image without any geometry reaches
    every image); empty (no limit) without a gate, with ``max_hops`` 0, or past
    _MAX_REACH_IMAGES images.

    A track that holds images i and j whose pair has no geometry is then still allowed
    where i and j see a common neighbour (max_hops 2): a wide baseline of a ring or a
    facade, rather than two places of a collection that share only a repeated texture.
    """
    if gate is None or max_hops < 1 or gate.geometry.num_images > _MAX_REACH_IMAGES:
        return _NO_REACH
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


def _gate_arrays(gate: EpipolarGate | None, num_images: int) -> tuple:
    """The gate as the tree-breaking kernel's arguments (max_error -1: no gate)."""
    if gate is None:
        return np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3, 3)), -1.0
    if gate.geometry.num_images != num_images:
        raise ValueError(f"the gate's geometry is of {gate.geometry.num_images} images, "
                         f"the features of {num_images}")
    return (np.asarray(gate.points, np.float64), gate.geometry.keys,
            gate.geometry.fundamentals, float(gate.max_error))


def merge_edges(child: np.ndarray, parent: np.ndarray, image_index: np.ndarray, *,
                num_images: int, gate: EpipolarGate | None = None, reach=_NO_REACH,
                initial_labels=None, new_tracks: bool = True, min_agreement: float = 1.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Union-find over edges in the given order under EC2 (and EC3 with a ``gate``, the
    ``reach`` of :func:`view_graph_reach`), without EC1: the tree breaking's merge rule for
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
    return _break_tree(edges, child, np.asarray(parent, np.int64), np.zeros(child.size),
                       np.asarray(image_index, np.int64), np.ones(image_index.shape[0]), 1.0,
                       num_images, *_gate_arrays(gate, num_images), reach,
                       np.asarray(initial_labels, np.int64), 1 if new_tracks else 2,
                       float(min_agreement))


def quickmatch(graph: NeighborGraph, image_index: np.ndarray, *, num_images: int,
               options: QuickMatchOptions | None = None, gate: EpipolarGate | None = None,
               rho_den: float | None = None, rho_edge: float | None = None) -> np.ndarray:
    """QuickMatch on a k-NN graph: track label of every feature.

    With a ``gate`` the density stays that of the descriptors, but a feature's parent is its
    nearest denser neighbour in another image *within the epipolar gate* (see
    :func:`colmap_multimatch.geometry.gate_neighbours`), and clusters merge only under EC3
    (:func:`break_tree`): a track then agrees in appearance and in every two-view geometry.

    Parameters
    ----------
    graph : NeighborGraph
        From :func:`colmap_multimatch.neighbors.knn_graph`.
    image_index : (N,) int
        Image of every feature.
    num_images : int
    options : QuickMatchOptions
        rho_den and rho_edge (the defaults if None).
    gate : EpipolarGate, optional
    rho_den, rho_edge : float, deprecated
        0.2's keywords: they override ``options``, with a DeprecationWarning.

    Returns
    -------
    labels : (N,) int64
        -1 for features in no track. At most one feature per image per track.
    """
    options = options or QuickMatchOptions()
    legacy = {k: v for k, v in (("rho_den", rho_den), ("rho_edge", rho_edge)) if v is not None}
    if legacy:
        import dataclasses
        import warnings

        warnings.warn(f"quickmatch({', '.join(f'{k}=' for k in legacy)}) is deprecated: pass "
                      "options=QuickMatchOptions(...)", DeprecationWarning, stacklevel=2)
        options = dataclasses.replace(options, **legacy)
    options.check()
    rho_den, rho_edge = options.rho_den, options.rho_edge
    image_index = np.asarray(image_index)
    rank = density_rank(density(graph, rho_den=rho_den))
    if gate is None:
        parent, parent_distance = build_tree(graph, image_index, rank)
    else:  # build_tree on gate_neighbours' lists, without making them (N x k less memory)
        parent, parent_distance = gated_tree(graph, image_index, rank, gate)
    extra = None
    if gate is not None and options.complete_tracks:
        extra = gate.verified_matches(image_index)
    return break_tree(parent, parent_distance, image_index, graph.distinctiveness,
                      rho_edge=rho_edge, num_images=num_images, gate=gate, extra_edges=extra,
                      max_hops=options.max_hops)
