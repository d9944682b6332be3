"""The nearest-neighbor graph over all descriptors (faiss underneath).

QuickMatch needs two things from the descriptor space (Tron et al. 2017, section 4.4, point 5):
the k nearest neighbors of every descriptor across the whole collection, and every
descriptor's distance to its nearest neighbor in its own image (the distinctiveness d_ik of
Eq. 1 and 3).
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass

import faiss
import numba
import numpy as np

from ._deprecation import deprecated_aliases
from .features import UnitRows
from .options import NeighborBackend, NeighborOptions

logger = logging.getLogger(__name__)

#: Rows per task of the quantiser's assignment (:func:`assign_cells`; 32 MiB of SIFT as stored).
_SEARCH_ROWS = 1 << 18
#: Largest float32 copy of uint8 descriptors the in-process IVF join makes (512 MiB: one
#: million SIFT rows); larger collections normalise each group's members as it is joined.
_WHOLE_MAX_BYTES = 1 << 29

#: Distinctiveness of a feature alone in its image: the largest distance two unit vectors
#: with non-negative entries (SIFT) can have.
MAX_DISTINCTIVENESS = math.sqrt(2.0)


def choose_index_dtype(num_points: int) -> np.dtype:
    """dtype of a k-NN graph's indices over ``num_points`` descriptors: int32 for fewer than
    2^31 - 1 descriptors (every row and the -1 of a missing neighbor fit; about 260 000
    images of 8 000 features), else int64. Half the bytes of the lists, which QuickMatch
    keeps from the k-NN stage to the end of the tracks (docs/scale.md)."""
    return np.dtype(np.int32 if num_points < np.iinfo(np.int32).max else np.int64)


@dataclass(frozen=True)
class NeighborGraph:
    """k-NN graph of N descriptors.

    Attributes
    ----------
    indices : (N, k) int32 (int64 from 2^31 - 1 descriptors on, :func:`choose_index_dtype`)
        Neighbors of each descriptor, nearest first, itself excluded; -1 where fewer exist.
    distances : (N, k) float32
        Euclidean distances to them (inf where the index is -1).
    distinctiveness : (N,) float32
        Distance to the nearest other descriptor of the same image
        (MAX_DISTINCTIVENESS where the image has a single feature).
    """

    indices: np.ndarray
    distances: np.ndarray
    distinctiveness: np.ndarray


#: Pairs per block of :func:`compute_pair_distances` on float rows (two float32 blocks of SIFT rows:
#: 256 MiB).
_PAIR_ROWS = 1 << 18


def compute_pair_distances(descriptors, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M,) float32 squared distances between the unit descriptor rows a[i] and b[i].

    ``descriptors`` is a :class:`~colmap_multimatch.features.UnitRows` (rows as stored,
    uint8 for SIFT: integer sums, no float copy of the rows) or an (N, D) float array of
    rows (read in blocks of bounded memory)."""
    if isinstance(descriptors, UnitRows) and descriptors.raw.dtype.kind in "ui":
        # One index type (track edges are int64, k-NN list entries int32): one kernel
        # signature to compile and load, not one per mix.
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        out = np.empty(a.size, np.float32)
        if a.size:
            _stored_pair_distances(descriptors.raw, descriptors.norms.reshape(-1), a, b, out)
        return out
    out = np.empty(len(a), np.float32)
    for start in range(0, len(a), _PAIR_ROWS):
        stop = start + _PAIR_ROWS
        difference = descriptors[a[start:stop]] - descriptors[b[start:stop]]
        out[start:stop] = np.einsum("ij,ij->i", difference, difference)
    return out


@numba.njit(cache=True)
def compute_unit_distance2(raw, norms, x, other, other_norms, y):
    """|u - v|^2 of the unit rows u = raw[x] / norms[x] and v = other[y] / other_norms[y]
    (a norm of 1 for an all-zero row, as :class:`UnitRows` divides): the dot product and
    squared norms summed from the rows as stored, exactly in int64 for integer rows (float64
    for float rows), the rest in float64. The one descriptor distance of track merging and
    guided matching."""
    zero = raw[x, 0] * np.int64(0)  # int64 for integer rows, float64 for float rows
    xx, yy, xy = zero, zero, zero
    for d in range(raw.shape[1]):
        p, q = raw[x, d] + zero, other[y, d] + zero
        xx += p * p
        yy += q * q
        xy += p * q
    nx, ny = np.float64(norms[x]), np.float64(other_norms[y])
    return max(xx / (nx * nx) + yy / (ny * ny) - 2.0 * xy / (nx * ny), 0.0)


def split_stored_rows(descriptors):
    """``(raw, norms)`` for :func:`compute_unit_distance2`: a :class:`UnitRows`' rows as
    stored and their norms (float64, flat), or float rows in memory (already unit) with
    norms of 1."""
    raw = getattr(descriptors, "raw", None)
    if raw is None:
        return np.ascontiguousarray(descriptors, dtype=np.float32), np.ones(len(descriptors))
    return raw, np.asarray(descriptors.norms, np.float64).ravel()


@numba.njit(cache=True, parallel=True)
def _stored_pair_distances(raw, norms, a, b, out):
    """:func:`compute_unit_distance2` of the rows a[i] and b[i], for each i."""
    for i in numba.prange(a.shape[0]):
        out[i] = compute_unit_distance2(raw, norms, a[i], raw, norms, b[i])


@contextlib.contextmanager
def limit_threads(num_threads: int):
    """Every thread pool the matcher computes on at ``num_threads`` inside (-1: as they are):
    numba's (its kernels, and the IVF join's pool, which takes as many threads), faiss's
    OpenMP and numpy's BLAS (threadpoolctl); each restored on leaving, for the caller's
    process. numba's setting is the calling thread's, the one that launches every parallel
    kernel; numba has at most ``NUMBA_NUM_THREADS``."""
    if not num_threads or num_threads < 1:
        yield
        return
    from threadpoolctl import threadpool_limits

    previous_numba, previous_faiss = numba.get_num_threads(), faiss.omp_get_max_threads()
    numba.set_num_threads(min(int(num_threads), numba.config.NUMBA_NUM_THREADS))
    faiss.omp_set_num_threads(int(num_threads))
    try:
        with threadpool_limits(limits=int(num_threads), user_api="blas"):
            yield
    finally:
        numba.set_num_threads(previous_numba)
        faiss.omp_set_num_threads(previous_faiss)


def _search(index, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    squared, indices = index.search(descriptors, k)
    distances = np.sqrt(np.maximum(squared, 0.0), dtype=np.float32)
    distances[indices < 0] = np.inf
    return distances, indices.astype(np.int64)


def drop_self(indices: np.ndarray, distances: np.ndarray, rows: np.ndarray) -> tuple:
    """A search's (R, k) results for the rows ``rows`` without each row itself (usually
    column 0; anywhere among exact duplicates; the last column where it is not found):
    (R, k - 1) indices and distances."""
    is_self = indices == np.asarray(rows)[:, None]
    drop = is_self.copy()
    drop[~is_self.any(axis=1), -1] = True
    width = indices.shape[1] - 1
    return (indices[~drop].reshape(len(rows), width),
            distances[~drop].reshape(len(rows), width))


def build_knn_graph(descriptors: np.ndarray, offsets: np.ndarray,
                    options: NeighborOptions | None = None,
              *, seed: int = 0, progress=None, client=None) -> NeighborGraph:
    """Build the k-NN graph and the distinctiveness of every descriptor.

    Parameters
    ----------
    descriptors : (N, D) float32
        Rows L2-normalised.
    offsets : (I + 1,) int64
        Image boundaries: image ``i`` owns rows ``offsets[i]:offsets[i + 1]``.
    options : NeighborOptions
    seed : int
        Seed of the IVF quantiser's k-means (the exact backend needs none).
    progress : callable(int), optional
        Called with the number of images processed, for a progress bar.
    client : distributed.Client, optional
        Run the IVF self-join's partitions as Dask tasks there (same graph). The exact
        backend, for collections of up to ``exact_max_features``, runs here.

    Returns
    -------
    NeighborGraph
    """
    options = options or NeighborOptions()
    options.check()
    if not isinstance(descriptors, UnitRows):
        descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
    num_points, dim = descriptors.shape
    k = options.num_neighbors
    if num_points == 0:
        return NeighborGraph(np.zeros((0, k), choose_index_dtype(0)), np.zeros((0, k), np.float32),
                             np.zeros(0, np.float32))

    backend = options.backend
    if backend == NeighborBackend.AUTO:
        backend = (NeighborBackend.EXACT if num_points <= options.exact_max_features
                   else NeighborBackend.IVF)
    if backend == NeighborBackend.IVF:
        return build_ivf_graph(descriptors, offsets, options, seed=seed, progress=progress,
                               client=client)
    descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)  # faiss takes it whole

    # Exact: distinctiveness image by image (each search is 1/I of the global one).
    distinctiveness = np.full(num_points, MAX_DISTINCTIVENESS, dtype=np.float32)
    for start, stop in zip(offsets[:-1], offsets[1:]):
        if stop - start >= 2:
            own = faiss.IndexFlatL2(dim)
            own.add(descriptors[start:stop])
            dist, idx = _search(own, descriptors[start:stop], 2)
            # Column 0 is the query itself unless it has an exact twin; either way the
            # nearest *other* descriptor is at distance min over the two non-self columns.
            self_col = idx == np.arange(stop - start)[:, None]
            dist = np.where(self_col, np.inf, dist)
            distinctiveness[start:stop] = np.minimum(dist.min(axis=1), MAX_DISTINCTIVENESS)
    if progress:
        progress(1)
    index = faiss.IndexFlatL2(dim)
    index.add(descriptors)
    k_search = min(k + 1, num_points)
    distances = np.empty((num_points, k_search), np.float32)
    indices = np.empty((num_points, k_search), np.int64)
    # Search in image-sized chunks so the progress bar moves and memory stays bounded.
    for start, stop in zip(offsets[:-1], offsets[1:]):
        if stop > start:
            distances[start:stop], indices[start:stop] = _search(index, descriptors[start:stop],
                                                                 k_search)
        if progress:
            progress(1)

    kept_idx, kept_dist = drop_self(indices, distances, np.arange(num_points))
    kept_idx = kept_idx.astype(choose_index_dtype(num_points))
    if kept_idx.shape[1] < k:
        pad = k - kept_idx.shape[1]
        kept_idx = np.pad(kept_idx, ((0, 0), (0, pad)), constant_values=-1)
        kept_dist = np.pad(kept_dist, ((0, 0), (0, pad)), constant_values=np.inf)
    return NeighborGraph(kept_idx, kept_dist, distinctiveness)


#: Buckets of squared distance (unit vectors: [0, 4]) of :func:`_cells_neighbors`'
#: selection; 128 per unit, a power of two: d * _PER_UNIT is exact.
_BUCKETS = 512
_PER_UNIT = np.float32(_BUCKETS / 4.0)
_LOW_BITS = np.int64(0xFFFFFFFF)
#: The histogram's last bucket as a float, for clamping before the conversion to an integer:
#: converting inf (the query's own entry) gives int64's minimum, which indexed one past the
#: histogram's end (numba's wraparound of a negative index).
_TOP_BUCKET = np.float32(_BUCKETS)
_INF_BITS = np.uint32(0x7F800000)  # the bits of float32 inf


@numba.njit(cache=True, inline="always")
def _select_smallest(keys, n, k):
    """Reorder keys[:n] so that keys[:k] are its k smallest (in no order): quickselect."""
    lo, hi = 0, n - 1
    while lo < hi:
        mid = (lo + hi) >> 1
        a, b, c = keys[lo], keys[mid], keys[hi]  # the median of three to keys[hi]: the pivot
        if (a <= b <= c) or (c <= b <= a):
            keys[mid], keys[hi] = keys[hi], keys[mid]
        elif (b <= a <= c) or (c <= a <= b):
            keys[lo], keys[hi] = keys[hi], keys[lo]
        pivot = keys[hi]
        store = lo
        for i in range(lo, hi):
            if keys[i] < pivot:
                keys[store], keys[i] = keys[i], keys[store]
                store += 1
        keys[store], keys[hi] = keys[hi], keys[store]
        if store == k - 1:
            return
        if store < k - 1:
            lo = store + 1
        else:
            hi = store - 1


@numba.njit(cache=True, parallel=True)
def _cells_neighbors(grams, gram_start, cell_queries, query_start, cell_listed, listed_start,
                      squared_norms, scale, image_of, member_ids, indices, distances,
                      distinctiveness):
    """The k nearest listed descriptors of every query of a group of cells (sorted, itself
    left out; ties: the earlier listed), and its nearest listed descriptor of the same
    image, from each cell's Gram matrix (``grams[gram_start[c]:]``, row-major queries x
    listed, each product times both rows' ``scale``); one cell per thread (numba's; a
    pool's thread takes a group with :func:`_cells_neighbors_serial`). Queries and
    listed descriptors are rows of the group's block (``member_ids`` maps them to the
    collection's); the results go to row ``query_start[c] + r`` of the outputs.

    Per query: its squared distances to the listed in one pass, a histogram of them (of
    every 4th or 8th in a long list) in buckets, the entries of the buckets up to the one
    that reaches k (a superset of the k nearest; in the rare case a sampled histogram's bound
    keeps fewer, the full histogram's), and those sorted by (distance, position) as 64-bit
    keys: the float's bits (non-negative: ordered as integers) above the position. The same
    lists as keeping a sorted top k while scanning, in less time (docs/experiments.md)."""
    for c in numba.prange(query_start.shape[0] - 1):
        _cell_neighbors(c, grams, gram_start, cell_queries, query_start, cell_listed,
                         listed_start, squared_norms, scale, image_of, member_ids, indices,
                         distances, distinctiveness)


@numba.njit(cache=True, nogil=True)
def _cells_neighbors_serial(grams, gram_start, cell_queries, query_start, cell_listed,
                             listed_start, squared_norms, scale, image_of, member_ids, indices,
                             distances, distinctiveness):
    """:func:`_cells_neighbors` on the calling thread, the GIL released: for a pool of
    threads each taking whole groups (numba's work-queue threading layer, the one this
    package uses, takes no parallel launches from two threads at once)."""
    for c in range(query_start.shape[0] - 1):
        _cell_neighbors(c, grams, gram_start, cell_queries, query_start, cell_listed,
                         listed_start, squared_norms, scale, image_of, member_ids, indices,
                         distances, distinctiveness)


@numba.njit(cache=True, nogil=True)
def _cell_neighbors(c, grams, gram_start, cell_queries, query_start, cell_listed, listed_start,
                     squared_norms, scale, image_of, member_ids, indices, distances,
                     distinctiveness):
    """Cell ``c``'s queries of :func:`_cells_neighbors`."""
    k = indices.shape[1]
    queries = cell_queries[query_start[c]:query_start[c + 1]]
    listed = cell_listed[listed_start[c]:listed_start[c + 1]]
    num_listed = listed.shape[0]
    listed_norms = squared_norms[listed]  # gathered once per cell
    listed_scale = scale[listed]
    listed_images = image_of[listed]
    row_d = np.empty(num_listed, np.float32)
    bits = row_d.view(np.uint32)
    keys = np.empty(num_listed, np.int64)
    histogram = np.zeros(_BUCKETS + 1, np.int32)
    own_bits = np.empty(1, np.uint32)
    own_float = own_bits.view(np.float32)
    for r in range(queries.shape[0]):
        query = queries[r]
        row = gram_start[c] + r * num_listed
        out = query_start[c] + r
        norm, image, query_scale = squared_norms[query], image_of[query], scale[query]
        for t in range(num_listed):  # no reduction here: the loop vectorises
            d = max(norm + listed_norms[t]
                    - np.float32(2.0) * grams[row + t] * (query_scale * listed_scale[t]),
                    np.float32(0.0))
            row_d[t] = np.float32(np.inf) if listed[t] == query else d
        # The nearest of its own image as the smallest bits (an integer minimum vectorises
        # where a float one does not).
        own = _INF_BITS
        for t in range(num_listed):
            own = min(own, bits[t] if listed_images[t] == image else _INF_BITS)
        # The histogram of every step-th entry first: its bucket where about k / step + 3
        # sigma are reached bounds a superset of the k nearest nearly always; else (count
        # under k) the histogram of every entry, whose bound always holds.
        step = 8 if num_listed >= 128 * k else (4 if num_listed >= 32 * k else 1)
        while True:
            histogram[:] = 0
            for t in range(0, num_listed, step):  # clamped as a float: inf (itself) to the top
                histogram[np.int64(min(row_d[t] * _PER_UNIT, _TOP_BUCKET))] += 1
            need = k if step == 1 else k // step + 3 * int(math.sqrt(k / step)) + 2
            total = 0
            last = _BUCKETS  # bucket _BUCKETS: itself (inf), never taken
            for b in range(_BUCKETS):
                total += histogram[b]
                if total >= need:
                    last = b
                    break
            limit = np.float32(last + 1) / _PER_UNIT  # exact: below it, bucket <= last
            count = 0
            for t in range(num_listed):
                if row_d[t] < limit:
                    keys[count] = (np.int64(bits[t]) << 32) | t
                    count += 1
            if count >= k or step == 1:
                break
            step = 1
        if count > k:
            _select_smallest(keys, count, k)
            count = k
        for u in range(1, count):  # insertion sort of the k kept
            key = keys[u]
            v = u
            while v > 0 and keys[v - 1] > key:
                keys[v] = keys[v - 1]
                v -= 1
            keys[v] = key
        for u in range(k):
            if u < count:
                t = keys[u] & _LOW_BITS
                distances[out, u] = math.sqrt(row_d[t])
                indices[out, u] = member_ids[listed[t]]
            else:
                distances[out, u] = np.inf
                indices[out, u] = -1
        own_bits[0] = own
        distinctiveness[out] = math.sqrt(own_float[0]) if own < _INF_BITS else np.inf


def group_neighbors(block: np.ndarray, member_ids: np.ndarray, image_of: np.ndarray,
                     cell_queries: np.ndarray, query_start: np.ndarray,
                     cell_listed: np.ndarray, listed_start: np.ndarray, k: int,
                     norms: np.ndarray | None = None, scale: np.ndarray | None = None,
                     *, serial: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One partition of the IVF self-join: a group of quantiser cells. Pure (a Dask task).

    Parameters
    ----------
    block : (M, D) float32
        Descriptors of the group's members (every descriptor listed in one of its cells).
    member_ids : (M,) int64
        Their rows in the collection; image_of : (M,) int64 their images.
    cell_queries, query_start : the queries of cell c (descriptors whose nearest cell it is)
        are block rows ``cell_queries[query_start[c]:query_start[c + 1]]``.
    cell_listed, listed_start : likewise the descriptors listed in cell c.
    norms : (M,) float32, optional
        The squared norms of the descriptors, if already known (default: the block's rows').
    scale : (M,) float32, optional
        Each row's factor to its descriptor: a block of uint8 rows as stored (float32 values:
        every Gram entry is an integer below 2^24, exact whatever BLAS's summation order or
        threads, so a Dask worker finds the very distances this process finds) with
        1 / their norms. Default: ones (the block holds the descriptors).

    Returns
    -------
    indices (Q, k) int32 (:func:`choose_index_dtype` of the largest member row + 1),
    distances (Q, k) float32, distinctiveness (Q,) float32
        For the queries in the order of ``cell_queries``; neighbors as collection rows;
        inf where no neighbor (or no same-image descriptor) is listed.
    """
    sizes_q = np.diff(query_start)
    sizes_l = np.diff(listed_start)
    gram_start = np.r_[0, np.cumsum(sizes_q * sizes_l)].astype(np.int64)
    grams = np.empty(int(gram_start[-1]), np.float32)
    for c in range(sizes_q.size):
        if sizes_q[c] and sizes_l[c]:
            queries = cell_queries[query_start[c]:query_start[c + 1]]
            listed = cell_listed[listed_start[c]:listed_start[c + 1]]
            np.matmul(block[queries], block[listed].T,
                      out=grams[gram_start[c]:gram_start[c + 1]].reshape(queries.size,
                                                                         listed.size))
    squared_norms = np.einsum("ij,ij->i", block, block) if norms is None else norms
    if scale is None:
        scale = np.ones(block.shape[0], np.float32)
    num_queries = int(query_start[-1])
    indices = np.full((num_queries, k), -1,
                      choose_index_dtype(int(member_ids.max()) + 1 if member_ids.size else 0))
    distances = np.full((num_queries, k), np.inf, np.float32)
    distinctiveness = np.full(num_queries, np.inf, np.float32)
    kernel = _cells_neighbors_serial if serial else _cells_neighbors
    kernel(grams, gram_start, cell_queries, query_start, cell_listed, listed_start,
           squared_norms, scale, image_of, member_ids, indices, distances, distinctiveness)
    return indices, distances, distinctiveness


#: Cells beyond the m nearest that faiss's search proposes for the exact ranking.
_SPARE_CELLS = 2


@numba.njit(cache=True, parallel=True)
def _nearest_cells(rows, centroids, candidates, m):
    """(R, m): of each row's candidate cells (-1: none), the m nearest by the squared
    distance summed in float64 in a fixed order, ties to the lower cell."""
    out = np.full((rows.shape[0], m), -1, np.int64)
    for r in numba.prange(rows.shape[0]):
        width = candidates.shape[1]
        distance = np.full(width, np.inf)
        cell = candidates[r].copy()
        for j in range(width):
            if cell[j] < 0:
                continue
            total = 0.0
            for t in range(rows.shape[1]):
                difference = np.float64(rows[r, t]) - np.float64(centroids[cell[j], t])
                total += difference * difference
            distance[j] = total
        for u in range(1, width):  # insertion sort by (distance, cell)
            d, c = distance[u], cell[u]
            v = u
            while v > 0 and (distance[v - 1] > d
                             or (distance[v - 1] == d and cell[v - 1] > c)):
                distance[v], cell[v] = distance[v - 1], cell[v - 1]
                v -= 1
            distance[v], cell[v] = d, c
        for u in range(m):
            if distance[u] < np.inf:
                out[r, u] = cell[u]
    return out


def assign_cells(centroids: np.ndarray, rows, norms: np.ndarray | None,
                 assignments: int) -> np.ndarray:
    """One partition of the quantiser's assignment: the ``assignments`` nearest centroids
    of each row, (R, assignments) int64. Pure (a Dask task).

    faiss's flat search proposes a few more (its float32 distances come from BLAS, whose
    summation order follows the thread count: a few rows rank their last cells otherwise
    on one thread than on two) and they are ranked
    again exactly (:func:`_nearest_cells`): the same cells in this process and on a worker.
    ``rows`` are float32 unit rows, or with ``norms`` uint8 rows as stored, normalised here
    as :class:`UnitRows` normalises them (the very floats the caller's process has).
    """
    if norms is not None:
        rows = UnitRows(rows, norms).rows(slice(None))
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    index = faiss.IndexFlatL2(centroids.shape[1])
    index.add(centroids)
    proposed = min(assignments + _SPARE_CELLS, centroids.shape[0])
    return _nearest_cells(rows, centroids, index.search(rows, proposed)[1], assignments)


def _exact_rows(descriptors) -> np.ndarray | None:
    """For uint8 rows as stored (:class:`UnitRows`) short enough that a dot product of two
    is an integer below 2^24 (exact in float32), their unit descriptors' squared norms
    (1, or 0 for an all-zero row); None for any other descriptors."""
    raw = getattr(descriptors, "raw", None)
    if raw is None or raw.dtype != np.uint8 or raw.shape[1] * 255 ** 2 >= 1 << 24:
        return None
    squared = np.ones(raw.shape[0], np.float32)
    norms = np.asarray(descriptors.norms).ravel()
    maybe_zero = np.flatnonzero(norms == 1)  # UnitRows gives an all-zero row norm 1
    squared[maybe_zero[~np.asarray(raw[maybe_zero]).any(axis=1)]] = 0.0
    return squared


def join_threads(client, num_groups: int) -> int:
    """Threads of the in-process IVF join: as many as numba's, each taking whole groups on
    one core; 1 on Dask (its workers are the parallelism) or for one group.

    One group at a time on every thread measured no faster on two threads than on one: its
    Gram matrices (OpenBLAS) are small products, and OpenBLAS's threads still spin while
    the selection kernel runs after them (docs/scale.md, "The IVF join's groups on a pool of
    threads")."""
    if client is not None or num_groups < 2:
        return 1
    return max(1, min(numba.get_num_threads(), num_groups))


def _serial_groups(*args):
    """:func:`group_neighbors` with its kernel on the calling thread (a pool's thread)."""
    return group_neighbors(*args, serial=True)


def _one_blas_thread():
    """numpy's BLAS (OpenBLAS) at one thread inside (threadpoolctl; the process's setting,
    restored after): for a pool whose threads each take a core."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


@dataclass
class JoinRows:
    """The rows the IVF join computes its distances on. ``exact``: uint8 rows (SIFT as
    stored), whose Gram matrices are of the stored values, exact, each product scaled by
    both rows' 1 / norm (``squared`` their squared values' sums, ``scale`` 1 / norm); else
    float32 unit rows. ``whole``: one float32 array of all rows that every group reads (in
    process and small enough), or None (each group converts the block of its members)."""

    descriptors: object
    exact: bool
    whole: np.ndarray | None
    squared: np.ndarray | None
    scale: np.ndarray | None


def join_rows(descriptors, client, whole_max_bytes: int = _WHOLE_MAX_BYTES) -> JoinRows:
    """The :class:`JoinRows` of ``descriptors`` for a join here (``client`` None) or on Dask;
    one float32 copy of all rows where it takes at most ``whole_max_bytes``."""
    num_points, dim = descriptors.shape
    squared = _exact_rows(descriptors)
    exact = squared is not None
    scale = ((1.0 / np.asarray(descriptors.norms, np.float32).ravel()).astype(np.float32)
             if exact else None)
    whole = None
    if (client is None and isinstance(descriptors, UnitRows)
            and not isinstance(descriptors.raw, np.memmap)
            and num_points * dim * 4 <= whole_max_bytes):
        # Converted once, instead of each group converting its members again (each row is
        # listed in ivf_assignments cells).
        if exact:
            whole = descriptors.raw.astype(np.float32)
        else:
            descriptors = whole = np.asarray(descriptors)
    elif client is None and isinstance(descriptors, np.ndarray):
        whole = descriptors
    if whole is not None and not exact:
        squared = np.einsum("ij,ij->i", whole, whole)
        scale = np.ones(num_points, np.float32)
    return JoinRows(descriptors, exact, whole, squared, scale)


def train_quantiser(descriptors, num_lists: int, seed: int) -> np.ndarray:
    """(num_lists, D) float32 centroids of faiss's k-means on a seeded sample of 16 rows
    per cell, 5 iterations."""
    num_points, dim = descriptors.shape
    rng = np.random.default_rng(seed)
    sample = descriptors[rng.choice(num_points, size=min(num_points, 16 * num_lists),
                                    replace=False)]
    kmeans = faiss.Kmeans(dim, num_lists, niter=5, seed=int(seed) + 1,
                          max_points_per_centroid=16, min_points_per_centroid=1)
    kmeans.train(sample)
    return np.ascontiguousarray(kmeans.centroids, dtype=np.float32)


def assign_rows(descriptors, centroids: np.ndarray, assignments: int, *, progress=None,
                client=None) -> np.ndarray:
    """(N, assignments) int64: every row's nearest cells, nearest first, in blocks of rows,
    each block one task (:func:`assign_cells`): here, or on Dask's workers (uint8 rows
    sent as stored)."""
    from .cluster import map_tasks

    num_points = descriptors.shape[0]
    cells = np.empty((num_points, assignments), np.int64)
    bounds = list(range(0, num_points, _SEARCH_ROWS))[1:]
    blocks = list(zip([0, *bounds], [*bounds, num_points]))

    def assignment_block(start, stop):
        if client is not None and isinstance(descriptors, UnitRows):
            return (centroids, np.asarray(descriptors.raw[start:stop]),
                    np.asarray(descriptors.norms[start:stop]), assignments)
        return (centroids, descriptors[start:stop], None, assignments)

    found = map_tasks(assign_cells, (assignment_block(*b) for b in blocks), client)
    for (start, stop), block_cells in zip(blocks, found):
        cells[start:stop] = block_cells
        if progress:  # nothing done yet in images; the caller's checkpoint for signals
            progress(0)
    if progress:
        progress(1)
    return cells


@dataclass
class InvertedLists:
    """Cell c lists the rows ``listed[list_start[c]:list_start[c + 1]]`` (every row in its
    ``ivf_assignments`` nearest cells) and queries the rows
    ``query_order[query_start[c]:query_start[c + 1]]`` (every row in its nearest cell)."""

    listed: np.ndarray
    list_start: np.ndarray
    query_order: np.ndarray
    query_start: np.ndarray

    @property
    def num_lists(self) -> int:
        return self.list_start.size - 1


def build_inverted_lists(cells: np.ndarray, num_lists: int) -> InvertedLists:
    """The :class:`InvertedLists` of the (N, m) nearest ``cells`` of every row."""
    num_points, assignments = cells.shape
    listed_cells = cells.ravel()
    listed_points = np.repeat(np.arange(num_points), assignments)
    order = np.argsort(listed_cells, kind="stable")
    listed_cells, listed_points = listed_cells[order], listed_points[order]
    del order
    list_start = np.searchsorted(listed_cells, np.arange(num_lists + 1))
    home = cells[:, 0].copy()  # not a view: the caller frees the (N, m) cells
    del listed_cells
    query_order = np.argsort(home, kind="stable")
    query_start = np.searchsorted(home[query_order], np.arange(num_lists + 1))
    return InvertedLists(listed_points, list_start, query_order, query_start)


#: Gram entries (queries x listed rows) per group of cells at most: 16 M, 64 MiB.
GROUP_GRAM_ENTRIES = 16_000_000


def group_cells(lists: InvertedLists) -> list[tuple[int, int]]:
    """Consecutive cells [first, last) in groups of at most GROUP_GRAM_ENTRIES distances
    (a cell larger than that alone): one partition of the join each."""
    sizes_q = np.diff(lists.query_start)
    sizes_l = np.diff(lists.list_start)
    groups = []
    group_end = 0
    while group_end < lists.num_lists:
        group_start = group_end
        budget = 0
        while group_end < lists.num_lists and (
                budget == 0 or budget + sizes_q[group_end] * sizes_l[group_end]
                <= GROUP_GRAM_ENTRIES):
            budget += int(sizes_q[group_end] * sizes_l[group_end])
            group_end += 1
        groups.append((group_start, group_end))
    return groups


class GroupArguments:
    """The arguments of :func:`group_neighbors` for a group of cells. With the whole rows
    (:class:`JoinRows`) every group reads them (no copy; the same distances); otherwise
    (on Dask, or rows kept as stored past _WHOLE_MAX_BYTES) a group gets the block of its
    members, converted, with the cells' queries and listed rows as rows of it."""

    def __init__(self, rows: JoinRows, lists: InvertedLists, image_of: np.ndarray, k: int):
        self.rows, self.lists, self.image_of, self.k = rows, lists, image_of, k
        num_points = image_of.size
        self.all_rows = np.arange(num_points)
        whole = rows.whole is not None
        self.marked = None if whole else np.zeros(num_points, bool)
        self.position = None if whole else np.empty(num_points, np.int64)

    def __call__(self, group: tuple[int, int]) -> tuple:
        rows, lists, k = self.rows, self.lists, self.k
        first, last = group
        listed = lists.listed[lists.list_start[first]:lists.list_start[last]]
        queries = lists.query_order[lists.query_start[first]:lists.query_start[last]]
        cells = (lists.query_start[first:last + 1] - lists.query_start[first],
                 lists.list_start[first:last + 1] - lists.list_start[first])
        if rows.whole is not None:
            return (rows.whole, self.all_rows, self.image_of, queries, cells[0], listed,
                    cells[1], k, rows.squared, rows.scale)
        # Every query is listed in its own (nearest) cell, so the members are the listed
        # rows: marked in a scratch array rather than sorted (np.unique), in row order.
        marked, position = self.marked, self.position
        marked[listed] = True
        members = np.flatnonzero(marked)
        marked[members] = False
        position[members] = np.arange(members.size)
        if rows.exact:
            block = rows.descriptors.raw[members].astype(np.float32)
            known = (rows.squared[members], rows.scale[members])
        else:
            block, known = rows.descriptors[members], ()  # norms: the block's
        return (block, members, self.image_of[members], position[queries], cells[0],
                position[listed], cells[1], k, *known)


def join_cells(rows: JoinRows, lists: InvertedLists, image_of: np.ndarray, k: int,
               num_images: int, *, progress=None, client=None) -> tuple:
    """(indices, distances, distinctiveness) of every row: each group of cells
    (:func:`group_cells`) joined by :func:`group_neighbors`, a group per thread of a pool
    (:func:`join_threads`) or as Dask tasks on ``client``, with the same result; -1 where
    fewer than k neighbors were found, inf distinctiveness where no row of its own image."""
    from .cluster import map_tasks

    num_points = image_of.size
    indices = np.full((num_points, k), -1, choose_index_dtype(num_points))
    distances = np.full((num_points, k), np.inf, np.float32)
    distinctiveness = np.full(num_points, np.inf, np.float32)
    groups = group_cells(lists)
    arguments = GroupArguments(rows, lists, image_of, k)
    reported = 0
    threads = join_threads(client, len(groups))
    pooled = threads > 1
    with _one_blas_thread() if pooled else contextlib.nullcontext():
        results = map_tasks(_serial_groups if pooled else group_neighbors,
                            (arguments(g) for g in groups), client, threads=threads,
                            window=threads + 1 if pooled else None)
        for (first, last), (found_i, found_d, found_s) in zip(groups, results):
            queries = lists.query_order[lists.query_start[first]:lists.query_start[last]]
            indices[queries], distances[queries], distinctiveness[queries] = \
                found_i, found_d, found_s
            if progress:  # the bar counts images: the share of cells done, in images
                units = round(last / lists.num_lists * num_images) - reported
                reported += units
                progress(units)
    indices[~np.isfinite(distances)] = -1
    return indices, distances, distinctiveness


def fill_distinctiveness(descriptors, offsets: np.ndarray, image_of: np.ndarray,
                         distinctiveness: np.ndarray) -> None:
    """Where the join listed no other row of a descriptor's own image (inf), its
    distinctiveness by an exact search within the image (MAX_DISTINCTIVENESS for an image
    of one feature); then every value capped at MAX_DISTINCTIVENESS. In place."""
    dim = descriptors.shape[1]
    missing = np.flatnonzero(~np.isfinite(distinctiveness))
    for image in np.unique(image_of[missing]):
        start, stop = offsets[image], offsets[image + 1]
        rows = missing[image_of[missing] == image]
        if stop - start < 2:
            distinctiveness[rows] = MAX_DISTINCTIVENESS
            continue
        own = faiss.IndexFlatL2(dim)
        own.add(descriptors[start:stop])
        dist, idx = _search(own, descriptors[rows], 2)
        dist = np.where(idx == (rows - start)[:, None], np.inf, dist)
        distinctiveness[rows] = dist.min(axis=1)
    np.minimum(distinctiveness, MAX_DISTINCTIVENESS, out=distinctiveness)


def build_ivf_graph(descriptors: np.ndarray, offsets: np.ndarray, options: NeighborOptions, *,
                    seed: int, progress=None, client=None) -> NeighborGraph:
    """Approximate k-NN graph by an inverted-file self-join.

    A k-means quantiser (faiss) splits the space into cells; every descriptor is listed in
    its ``ivf_assignments`` nearest cells and looks for neighbors among the descriptors
    listed in its own nearest cell, with one dense distance matrix (BLAS) per cell. This
    is the all-pairs form of an IVF search with nprobe = ivf_assignments, several times
    faster than querying an IVF index point by point. Distinctiveness comes from the
    same distance matrices (nearest listed descriptor of the same image); where none is
    listed, it is searched exactly in the image.

        rows -> train_quantiser -> assign_rows -> build_inverted_lists -> join_cells
             -> add_reverse_edges (ivf_reverse_edges) -> fill_distinctiveness
    """
    num_points = descriptors.shape[0]
    rows = join_rows(descriptors, client)
    descriptors = rows.descriptors
    num_lists = int(max(1, min(num_points // 8, round(options.ivf_lists_per_sqrt
                                                        * math.sqrt(num_points)))))
    centroids = train_quantiser(descriptors, num_lists, seed)
    cells = assign_rows(descriptors, centroids, min(options.ivf_assignments, num_lists),
                        progress=progress, client=client)
    lists = build_inverted_lists(cells, num_lists)
    del cells
    image_of = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets)).astype(np.int64)
    indices, distances, distinctiveness = join_cells(
        rows, lists, image_of, options.num_neighbors, len(offsets) - 1, progress=progress,
        client=client)
    del lists, rows
    # The join finds b for query q only where q's home cell lists b; the reverse edge is
    # then known too, and it may be added to b's list (no distance computed again).
    if options.ivf_reverse_edges:
        add_reverse_edges(indices, distances, distinctiveness, image_of)
    fill_distinctiveness(descriptors, offsets, image_of, distinctiveness)
    return NeighborGraph(indices, distances, distinctiveness)


#: Largest float32 copy of all rows :func:`build_query_graph` makes (2 GiB: four million
#: SIFT rows), converted once instead of once per listing.
QUERY_WHOLE_MAX_BYTES = 1 << 31

#: Fewest rows per leaf of :func:`build_query_graph`'s two-level quantiser: at 830 000
#: SIFT rows its recall of the exact nearest neighbor (0.65) is then the flat join's of
#: the whole collection (0.64).
LEAF_ROWS = 500


def build_two_level_lists(descriptors, queries: np.ndarray, side: int, *, seed: int,
                          coarse_assignments: int = 3, fine_assignments: int = 2,
                          whole: np.ndarray | None = None, scale: np.ndarray | None = None
                          ) -> InvertedLists:
    """:class:`InvertedLists` of side x side cells, the leaves of a two-level k-means tree
    (faiss): ``side`` coarse cells, each split into up to ``side`` fine ones, both trained
    on one seeded sample (64 rows a leaf). Every row is listed in its ``fine_assignments``
    nearest leaves of each of its ``coarse_assignments`` nearest coarse cells; each of the
    rows ``queries`` looks in its nearest leaf of its nearest coarse cell. A row costs
    about (1 + coarse_assignments) x side distances instead of a flat quantiser's side^2,
    and is converted once (from ``whole``, all rows as float32, times ``scale`` per row if
    given, where there is one): the cells of a search whose queries are few against many
    rows (add mode)."""
    num_points, dim = descriptors.shape
    rng = np.random.default_rng(seed)

    def unit(index):
        if whole is None:
            return np.ascontiguousarray(descriptors[index], dtype=np.float32)
        if scale is None:
            return np.ascontiguousarray(whole[index])
        return whole[index] * scale[index, None]

    def kmeans(sample, count, offset):
        if count == 1 or sample.shape[0] <= count:
            return np.ascontiguousarray(sample[:count] if sample.shape[0] <= count and count > 1
                                        else sample.mean(axis=0, keepdims=True), np.float32)
        model = faiss.Kmeans(dim, count, niter=10, seed=int(seed) + offset,
                             max_points_per_centroid=64, min_points_per_centroid=1)
        model.train(sample)
        return np.ascontiguousarray(model.centroids, dtype=np.float32)

    side = int(max(1, min(side, num_points)))
    sample = unit(np.sort(rng.choice(num_points, min(num_points, 64 * side * side),
                                     replace=False)))
    coarse = kmeans(sample, side, 1)
    coarse_index = faiss.IndexFlatL2(dim)
    coarse_index.add(coarse)
    sample_home = coarse_index.search(sample, 1)[1][:, 0]
    fine_indexes = []
    for c in range(coarse.shape[0]):
        own = sample[sample_home == c]
        index = faiss.IndexFlatL2(dim)
        if own.shape[0]:
            index.add(kmeans(own, int(max(1, min(side, own.shape[0] // 8))), 2 + c))
        else:
            index.add(coarse[c:c + 1])
        fine_indexes.append(index)
    del sample
    m = min(coarse_assignments, coarse.shape[0])
    is_query = np.zeros(num_points, bool)
    is_query[queries] = True
    home = np.full(num_points, -1, np.int64)
    listed_rows, listed_cells = [], []
    for start in range(0, num_points, _SEARCH_ROWS):
        stop = min(start + _SEARCH_ROWS, num_points)
        block = unit(slice(start, stop))
        near = coarse_index.search(block, m)[1].ravel()
        # The block's (row, column) entries grouped by coarse cell: one sort.
        by_cell = np.argsort(near, kind="stable")
        cells, first = np.unique(near[by_cell], return_index=True)
        bounds = np.r_[first, by_cell.size]
        for c, lo, hi in zip(cells, bounds[:-1], bounds[1:]):
            picked, column = np.divmod(by_cell[lo:hi], m)
            fine_index = fine_indexes[int(c)]
            f = min(fine_assignments, fine_index.ntotal)
            fine = fine_index.search(block[picked], f)[1]
            listed_rows.append(np.repeat(start + picked, f))
            listed_cells.append((int(c) * side + fine).ravel())
            homed = (column == 0) & is_query[start + picked]
            home[start + picked[homed]] = int(c) * side + fine[homed, 0]
    listed_rows = np.concatenate(listed_rows)
    listed_cells = np.concatenate(listed_cells)
    order = np.argsort(listed_cells, kind="stable")
    num_lists = side * side
    list_start = np.searchsorted(listed_cells[order], np.arange(num_lists + 1))
    query_home = home[queries]
    query_order = np.argsort(query_home, kind="stable")
    return InvertedLists(listed_rows[order], list_start,
                         np.asarray(queries)[query_order],
                         np.searchsorted(query_home[query_order], np.arange(num_lists + 1)))


def build_query_graph(descriptors, offsets: np.ndarray, queries: np.ndarray,
                      options: NeighborOptions | None = None, *, seed: int = 0,
                      client=None) -> NeighborGraph:
    """The k-NN lists of the rows ``queries`` ((N,) bool) among all rows, and their
    distinctiveness; the other rows' lists empty (-1, inf) and their distinctiveness
    MAX_DISTINCTIVENESS. The cost is the queries', not the collection's: add mode's search
    of new images against matched ones.

    Up to ``exact_max_features`` rows (or with the exact backend): faiss's exact search.
    Above: the inverted-file join of :func:`build_ivf_graph` with only the queries looking
    (each in its nearest cell, every row listed in its ``ivf_assignments`` nearest); its
    cells are the leaves of a two-level quantiser (:func:`build_two_level_lists`), whose
    size balances assigning every row against the queries' joins.
    """
    options = options or NeighborOptions()
    options.check()
    queries = np.asarray(queries, bool)
    num_points, dim = descriptors.shape
    k = options.num_neighbors
    image_of = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets)).astype(np.int64)
    query_rows = np.flatnonzero(queries)
    exact = (options.backend == NeighborBackend.EXACT
             or (options.backend == NeighborBackend.AUTO
                 and num_points <= options.exact_max_features))
    if exact or not query_rows.size:
        indices = np.full((num_points, k), -1, choose_index_dtype(num_points))
        distances = np.full((num_points, k), np.inf, np.float32)
        distinctiveness = np.full(num_points, MAX_DISTINCTIVENESS, np.float32)
        if not query_rows.size:
            return NeighborGraph(indices, distances, distinctiveness)
        rows = np.ascontiguousarray(descriptors, dtype=np.float32)
        index = faiss.IndexFlatL2(dim)
        index.add(rows)
        k_search = min(k + 1, num_points)
        found_d, found_i = _search(index, rows[query_rows], k_search)
        found_i, found_d = drop_self(found_i, found_d, query_rows)
        indices[query_rows, :k_search - 1] = found_i
        distances[query_rows, :k_search - 1] = found_d
        own = indices[query_rows] >= 0
        same = own & (image_of[np.where(own, indices[query_rows], 0)] == image_of[query_rows, None])
        distinctiveness[query_rows] = np.where(same, distances[query_rows], np.inf).min(axis=1)
        indices[~np.isfinite(distances)] = -1
    else:
        rows = join_rows(descriptors, client, QUERY_WHOLE_MAX_BYTES)
        # Assigning every row costs about 4 N s distances (one coarse, three fine searches),
        # the queries' join 6 Q N / s^2 (each row listed in six leaves): least at
        # s^3 = 3 Q; and leaves of at least LEAF_ROWS rows, for the recall of the whole
        # collection's join (its flat cells of 3 sqrt(N)).
        side = int(np.clip(round(min((3.0 * query_rows.size) ** (1.0 / 3.0),
                                     math.sqrt(num_points / LEAF_ROWS))), 2, 256))
        lists = build_two_level_lists(rows.descriptors, query_rows, side, seed=seed,
                                      whole=rows.whole,
                                      scale=rows.scale if rows.exact else None)
        # The join's arrays hold every row: -1 and inf but for the queries.
        indices, distances, distinctiveness = join_cells(rows, lists, image_of, k,
                                                         len(offsets) - 1, client=client)
        del lists, rows
        distinctiveness[~queries] = MAX_DISTINCTIVENESS
    fill_distinctiveness(descriptors, offsets, image_of, distinctiveness)
    return NeighborGraph(indices, distances, distinctiveness)


@numba.njit(cache=True, parallel=True)
def _reverse_offers(indices, distances, kth, distinctiveness, image_of, num_parts, slots,
                    sources, source_distances):
    """The edges q -> b that offer b a reverse edge (nearer than b's k-th neighbor, or
    than its distinctiveness within one image), row by row in the order of q. With
    ``sources`` empty they are counted (``slots[b] += 1``); else written at ``slots[b]``,
    b's next free entry (advanced). Each of ``num_parts`` ranges of rows b is one
    thread's, over every edge: each thread writes its own rows."""
    num_points, k = indices.shape
    fill = sources.shape[0] > 0
    for part in numba.prange(num_parts):
        first = num_points * part // num_parts
        last = num_points * (part + 1) // num_parts
        for q in range(num_points):
            for t in range(k):
                b = indices[q, t]
                if b < 0:
                    break
                if first <= b < last:
                    d = distances[q, t]
                    if d < kth[b] or (image_of[b] == image_of[q] and d < distinctiveness[b]):
                        if fill:
                            sources[slots[b]] = q
                            source_distances[slots[b]] = d
                        slots[b] += 1


@numba.njit(cache=True, parallel=True)
def _reverse_merge(indices, distances, distinctiveness, image_of, starts, sources,
                   source_distances):
    """Row b takes its offers q, in order: a new edge b -> q where nearer than its k-th
    neighbor and not listed (ties keep the earlier entry); one within its image also
    bounds its distinctiveness."""
    k = indices.shape[1]
    for b in numba.prange(indices.shape[0]):
        for o in range(starts[b], starts[b + 1]):
            q, d = sources[o], source_distances[o]
            if image_of[q] == image_of[b] and d < distinctiveness[b]:
                distinctiveness[b] = d
            if not d < distances[b, k - 1]:
                continue
            listed = False
            for u in range(k):
                if indices[b, u] == q:
                    listed = True
                    break
            if listed:
                continue
            u = k - 1
            while u > 0 and distances[b, u - 1] > d:
                indices[b, u] = indices[b, u - 1]
                distances[b, u] = distances[b, u - 1]
                u -= 1
            indices[b, u] = q
            distances[b, u] = d


def add_reverse_edges(indices: np.ndarray, distances: np.ndarray,
                       distinctiveness: np.ndarray, image_of: np.ndarray) -> None:
    """Every edge q -> b of the k-NN lists offered to b as b -> q, in place: b's row
    becomes the k nearest of its own list and of the q whose lists hold b (the top-k of the
    graph made symmetric), whatever the thread schedule: offers in the order of q, ties
    keep the earlier entry. A reverse edge within one image also bounds b's
    distinctiveness. The offers (those nearer than b's k-th neighbor or, within its image,
    than its distinctiveness; 8 bytes each) are all gathered from the lists as given
    before any row takes them."""
    num_points = indices.shape[0]
    if num_points == 0:
        return
    kth = distances[:, -1].copy()
    bound = distinctiveness.copy()
    parts = max(1, numba.get_num_threads())
    counts = np.zeros(num_points, np.int64)
    none_i, none_d = np.zeros(0, np.int32), np.zeros(0, np.float32)
    _reverse_offers(indices, distances, kth, bound, image_of, parts, counts, none_i, none_d)
    starts = np.zeros(num_points + 1, np.int64)
    np.cumsum(counts, out=starts[1:])
    del counts
    sources = np.empty(int(starts[-1]), np.int32)
    source_distances = np.empty(int(starts[-1]), np.float32)
    _reverse_offers(indices, distances, kth, bound, image_of, parts, starts[:-1].copy(),
                    sources, source_distances)
    del kth, bound
    _reverse_merge(indices, distances, distinctiveness, image_of, starts, sources,
                   source_distances)


@numba.njit(cache=True)
def scan_neighbors(graph_indices, graph_distances, image_index, feature, first, first_d,
                    second_d, touched):
    """Per image, the nearest and second-nearest distance in ``feature``'s k-NN list.

    Fills ``first[j]`` (nearest neighbor in image j), ``first_d[j]`` and ``second_d[j]``
    (inf where the list holds one) for the images j it meets, listed in ``touched[:count]``;
    the caller resets ``first`` to -1 and ``second_d`` to inf there afterwards. Returns
    (count, last), last = the list's largest distance, a lower bound of any distance beyond it.
    """
    count = 0
    last = 0.0
    for t in range(graph_indices.shape[1]):
        nb = graph_indices[feature, t]
        if nb < 0:
            continue
        last = max(last, graph_distances[feature, t])
        image = image_index[nb]
        if first[image] == -1:
            first[image] = nb
            first_d[image] = graph_distances[feature, t]
            touched[count] = image
            count += 1
        elif second_d[image] == np.inf:
            second_d[image] = graph_distances[feature, t]
    return count, last


__getattr__ = deprecated_aliases(globals())
