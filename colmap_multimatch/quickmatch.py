"""QuickMatch: multi-image matching by density-based clustering.

R. Tron, X. Zhou, C. Esteves, K. Daniilidis, "Fast Multi-Image Matching via Density-Based
Clustering", ICCV 2017, section 4, on a k-nearest-neighbor graph (section 4.4, point 5):

- density (Eq. 3-4): D(x_j) = sum_i a(d_i) exp(-|x_j - x_i|^2 / (2 (rho_den d_i)^2)) over x_j
  itself and its k nearest neighbors x_i, with a(d) = log(1 + d);
- tree (Eq. 5): the parent of x_j is its nearest neighbor of higher density in another image;
- tree breaking (section 4.3, Alg. 1): tree edges shortest first; merge two clusters only if
  (EC1) the edge is at most rho_edge * min(mDist(C), mDist(C')), mDist being the smallest
  distinctiveness in a cluster, and (EC2) the clusters cover disjoint sets of images.

With the epipolar gate (ours, not the paper's): the tree runs along neighbors within the
gate, merges also obey EC3 (every two features of a track agree with their pair's geometry),
and after the tree the view graph's putative matches within their pair's geometry are merged,
nearest first, under EC2 and EC3 (``QuickMatchOptions.complete_tracks``): they carry what EC1
cuts on wide baselines.

Choices where the paper is silent: density ties are broken by feature index, so the tree is
acyclic even for identical descriptors; a feature whose own image holds an identical
descriptor has distinctiveness 0 and matches nothing (EC1 with a zero bound is taken as
failed: no ratio test can tell such twins apart).
"""

from __future__ import annotations

import numba
import numpy as np

from ._deprecation import deprecated_aliases
from .geometry import EpipolarGate, measure_epipolar_error
from .neighbors import NeighborGraph
from .options import QuickMatchOptions
from .union_find import (
    NO_ANCHORS,
    compute_view_graph_reach,
    label_tracks,
    union_edges,
    unpack_gate_arrays,
)

#: Floor of the kernel bandwidth, so that zero distinctiveness does not divide by zero.
_MIN_BANDWIDTH = 1e-6
#: Rows of the k-NN graph per block of the vectorised stages (bounded temporaries).
_ROWS_PER_BLOCK = 1 << 18


@numba.njit(cache=True, parallel=True)
def _kernel_exponents(indices, distances, sigma, begin, out):
    """out[r, t] = -|x_i - x_j|^2 / (2 sigma_j^2) for row i = begin + r and its t-th
    neighbor j (-inf where none: its kernel is 0)."""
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


def estimate_density(graph: NeighborGraph, *, rho_den: float = 0.25) -> np.ndarray:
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


def rank_by_density(values: np.ndarray) -> np.ndarray:
    """Strict total order of densities, ties broken by index: (N,) int64 ranks."""
    order = np.lexsort((np.arange(values.shape[0]), values))
    rank = np.empty(values.shape[0], dtype=np.int64)
    rank[order] = np.arange(values.shape[0])
    return rank


def build_tree(graph: NeighborGraph, image_index: np.ndarray, rank: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Parent of every descriptor (Eq. 5): nearest neighbor of higher density in another image.

    Returns
    -------
    parent : (N,) int64
        -1 for roots (no such neighbor among the k nearest).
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
            if measure_epipolar_error(points, keys, fundamentals, num_images, a, b, ia,
                                      ib) > max_error:  # no geometry (-1): kept, as gate_neighbors
                continue
            parent[a] = b
            parent_distance[a] = distances[a, t]
            break


def build_gated_tree(graph: NeighborGraph, image_index: np.ndarray, rank: np.ndarray,
                     gate: EpipolarGate) -> tuple[np.ndarray, np.ndarray]:
    """:func:`build_tree` on the k-NN lists within the epipolar gate
    (:func:`~colmap_multimatch.geometry.gate_neighbors`, neighbors between images without
    a geometry kept): the parent is the nearest neighbor of higher density in another image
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


def break_tree(parent: np.ndarray, parent_distance: np.ndarray, image_index: np.ndarray,
               distinctiveness: np.ndarray, *, rho_edge: float, num_images: int,
               gate: EpipolarGate | None = None, extra_edges=None,
               max_hops: int = 0) -> np.ndarray:
    """Break the tree into clusters under EC1 and EC2 (section 4.3), and with a ``gate``
    under EC3: no two features of the merged cluster break their images' epipolar geometry,
    and with ``max_hops`` >= 1 no two of its images without a geometry are more than
    ``max_hops`` image pairs with a geometry apart (:func:`compute_view_graph_reach`).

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
    roots, size = union_edges(edge_order, child, parent, edge_length,
                              image_index.astype(np.int64),
                              distinctiveness.astype(np.float64),
                              float(rho_edge), int(max(num_images, 1)),
                              *unpack_gate_arrays(gate, int(max(num_images, 1))),
                              compute_view_graph_reach(gate, max_hops),
                              np.full(num_points, -1, np.int64), 1, 1.0, NO_ANCHORS)
    return label_tracks(roots, size)


def quickmatch(graph: NeighborGraph, image_index: np.ndarray, *, num_images: int,
               options: QuickMatchOptions | None = None, gate: EpipolarGate | None = None,
               rho_den: float | None = None, rho_edge: float | None = None) -> np.ndarray:
    """QuickMatch on a k-NN graph: track label of every feature.

    With a ``gate`` the density stays that of the descriptors, but a feature's parent is its
    nearest denser neighbor in another image *within the epipolar gate* (see
    :func:`colmap_multimatch.geometry.gate_neighbors`), and clusters merge only under EC3
    (:func:`break_tree`): a track then agrees in appearance and in every two-view geometry.

    Parameters
    ----------
    graph : NeighborGraph
        From :func:`colmap_multimatch.neighbors.build_knn_graph`.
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
    rank = rank_by_density(estimate_density(graph, rho_den=rho_den))
    if gate is None:
        parent, parent_distance = build_tree(graph, image_index, rank)
    else:  # build_tree on gate_neighbors' lists, without making them (N x k less memory)
        parent, parent_distance = build_gated_tree(graph, image_index, rank, gate)
    extra = None
    if gate is not None and options.complete_tracks:
        extra = gate.verified_matches(image_index)
    return break_tree(parent, parent_distance, image_index, graph.distinctiveness,
                      rho_edge=rho_edge, num_images=num_images, gate=gate, extra_edges=extra,
                      max_hops=options.max_hops)


__getattr__ = deprecated_aliases(globals())
