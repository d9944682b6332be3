"""QuickMatch: multi-image matching by density-based clustering.

R. Tron, X. Zhou, C. Esteves, K. Daniilidis, "Fast Multi-Image Matching via Density-Based
Clustering", ICCV 2017, section 4, on a k-nearest-neighbour graph (section 4.4, point 5):

- density (Eq. 3-4): D(x_j) = sum_i a(d_i) exp(-|x_j - x_i|^2 / (2 (rho_den d_i)^2)) over x_j
  itself and its k nearest neighbours x_i, with a(d) = log(1 + d);
- tree (Eq. 5): the parent of x_j is its nearest neighbour of higher density in another image;
- tree breaking (section 4.3, Alg. 1): tree edges shortest first; merge two clusters only if
  (EC1) the edge is at most rho_edge * min(mDist(C), mDist(C')), mDist being the smallest
  distinctiveness in a cluster, and (EC2) the clusters cover disjoint sets of images.

Choices where the paper is silent: density ties are broken by feature index, so the tree is
acyclic even for identical descriptors; a feature whose own image holds an identical
descriptor has distinctiveness 0 and matches nothing (EC1 with a zero bound is taken as
failed: no ratio test can tell such twins apart).
"""

from __future__ import annotations

import numba
import numpy as np

from .neighbors import NeighborGraph

#: Floor of the kernel bandwidth, so that zero distinctiveness does not divide by zero.
_MIN_BANDWIDTH = 1e-6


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
    valid = graph.indices >= 0
    neighbor = np.where(valid, graph.indices, 0)
    squared = np.where(valid, graph.distances.astype(np.float64), np.inf) ** 2
    # Kernel of x_i (the neighbour) evaluated at x_j (the row): bandwidth from i.
    kernel = np.exp(-squared / (2.0 * sigma[neighbor] ** 2))
    contributions = np.where(valid, amplification[neighbor] * kernel, 0.0)
    return amplification + contributions.sum(axis=1)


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
    valid = graph.indices >= 0
    neighbor = np.where(valid, graph.indices, 0)
    candidate = (valid & (image_index[neighbor] != image_index[:, None])
                 & (rank[neighbor] > rank[:, None]))
    # Neighbours are sorted nearest first: the first candidate is the parent.
    first = np.argmax(candidate, axis=1)
    has_parent = candidate[np.arange(num_points), first]
    parent = np.where(has_parent, neighbor[np.arange(num_points), first], -1).astype(np.int64)
    parent_distance = np.where(has_parent, graph.distances[np.arange(num_points), first],
                               np.inf).astype(np.float32)
    return parent, parent_distance


@numba.njit(cache=True)
def _find(root, x):
    while root[x] != x:
        root[x] = root[root[x]]
        x = root[x]
    return x


@numba.njit(cache=True)
def _break_tree(edge_order, child, parent, edge_length, image_index, distinctiveness,
                rho_edge, num_images):
    num_points = image_index.shape[0]
    root = np.arange(num_points)
    size = np.ones(num_points, np.int64)
    # Members of each cluster as a linked list: head[c] -> next_member[...] -> -1.
    head = np.arange(num_points)
    tail = np.arange(num_points)
    next_member = np.full(num_points, -1, np.int64)
    min_distinctiveness = distinctiveness.astype(np.float64).copy()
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
               distinctiveness: np.ndarray, *, rho_edge: float, num_images: int) -> np.ndarray:
    """Break the tree into clusters under EC1 and EC2 (section 4.3).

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
    roots, size = _break_tree(edge_order, child, parent.astype(np.int64),
                              parent_distance.astype(np.float64),
                              image_index.astype(np.int64),
                              distinctiveness.astype(np.float64),
                              float(rho_edge), int(max(num_images, 1)))
    in_track = size[roots] >= 2
    labels = np.full(num_points, -1, np.int64)
    unique_roots, first_seen = np.unique(roots[in_track], return_index=True)
    # Number tracks by their first feature.
    order = np.argsort(first_seen, kind="stable")
    relabel = np.empty(unique_roots.shape[0], np.int64)
    relabel[order] = np.arange(unique_roots.shape[0])
    labels[in_track] = relabel[np.searchsorted(unique_roots, roots[in_track])]
    return labels


def quickmatch(graph: NeighborGraph, image_index: np.ndarray, *, num_images: int,
               rho_den: float = 0.25, rho_edge: float = 0.9) -> np.ndarray:
    """QuickMatch on a k-NN graph: track label of every feature.

    Parameters
    ----------
    graph : NeighborGraph
        From :func:`colmap_multimatch.neighbors.knn_graph`.
    image_index : (N,) int
        Image of every feature.
    num_images : int
    rho_den, rho_edge : float
        See :class:`colmap_multimatch.options.QuickMatchOptions`.

    Returns
    -------
    labels : (N,) int64
        -1 for features in no track. At most one feature per image per track.
    """
    image_index = np.asarray(image_index)
    values = density(graph, rho_den=rho_den)
    parent, parent_distance = build_tree(graph, image_index, density_rank(values))
    return break_tree(parent, parent_distance, image_index, graph.distinctiveness,
                      rho_edge=rho_edge, num_images=num_images)
