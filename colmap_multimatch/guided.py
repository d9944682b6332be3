"""Guided matching: the features no track took, matched along the view graph's epipolar lines.

The k-NN graph is global: a feature's k nearest descriptors are drawn from the whole
collection, so a view far along a trajectory (its descriptor noisier) often has no true
match among them and ends in no track, although its pair's geometry is known. Guided
matching (Hartley and Zisserman, section 11.9; COLMAP's ``guided_matching``) looks for it
where it must be: for every image pair (i, j) with a fundamental matrix and every feature of
i in no track, the features of j within the gate's band around its epipolar line (found in
the pencil of epipolar lines, not by testing all of j: :func:`index_band`), the nearest
descriptor among them kept if it passes Lowe's ratio test against the second nearest in the
band and is mutual (the nearest in the band of i back). Both directions of each pair; the
matches then extend the tracks under the tree breaking's EC2 and EC3
(:func:`colmap_multimatch.union_find.extend_tracks`).

Where a feature's k-NN list already holds more than ``max_listed`` features of image j
(``GuidedMatching.max_listed``, 0 by default), the graph did compare it with j and the
tree and track completion had their chance: j is not searched again. In a small collection
that is most queries; in a large or mixed one, where the lists are spread over the whole
collection, it is few. One listed feature of j is often a look-alike that crowded the true
match out of the list: searching there too (1) finds it, and adds matches of a little lower
precision on real scenes: an option (docs/scale.md). With ``listed_on_band``, j is searched
all the same where one of the listed features lies within the epipolar band: a candidate
the geometry admits that the tracks did not take (often repeated structure, a look-alike
elsewhere in the scene); off by default for the same reason.

Only each image's strongest pairs are searched (``max_pairs``, by RANSAC inliers,
:func:`select_strongest_geometry_pairs`): in a dense view graph searching every pair costs
more than the rest of the matcher, and the weak, wide-baseline pairs, whose fundamental
matrices are the least accurate, give most of the wrong guided matches (docs/experiments.md).

    tracks + view graph (F per pair) -> match_guided -> extend_tracks -> tracks
"""

from __future__ import annotations

import logging
import math

import numba
import numpy as np

from . import _signals
from ._deprecation import deprecated_aliases
from .neighbors import choose_index_dtype, compute_unit_distance2, split_stored_rows
from .tracks import drop_short_tracks, select_top_pairs_per_image
from .union_find import extend_tracks

logger = logging.getLogger(__name__)

#: Image pairs per kernel call (bounded per-call output: their queries).
_PAIRS_PER_BATCH = 512
#: Rings of distance from the epipole of :func:`index_band` (each sqrt(2) nearer than the
#: last; the last ring takes the rest).
_NUM_RINGS = 24


@numba.njit(cache=True)
def measure_band_error(f, lower_is_a, x, y, l0, l1, l2, line_norm, xb, yb, one_sided):
    """:func:`colmap_multimatch.geometry.measure_pair_epipolar_distance` of a at (x, y) and b
    at (xb, yb) under F = f, given a's line (l0, l1, l2) in b's image, its norm
    max(hypot(l0, l1), 1e-12) and one_sided = |l . b|: the same operations in the same
    order, so the very same float (the gate's measure), without recomputing a's line."""
    if lower_is_a:  # a's line is F a; b's line in a's image is F^T b
        other = math.hypot(f[0, 0] * xb + f[1, 0] * yb + f[2, 0],
                           f[0, 1] * xb + f[1, 1] * yb + f[2, 1])
        return 0.5 * (one_sided / line_norm + one_sided / max(other, 1e-12))
    # b is in the lower image: the residual is taken on b's line F b in a's image
    m0 = f[0, 0] * xb + f[0, 1] * yb + f[0, 2]
    m1 = f[1, 0] * xb + f[1, 1] * yb + f[1, 2]
    m2 = f[2, 0] * xb + f[2, 1] * yb + f[2, 2]
    residual = abs(x * m0 + y * m1 + m2)
    return 0.5 * (residual / max(math.hypot(m0, m1), 1e-12) + residual / line_norm)


@numba.njit(cache=True)
def _on_band(f, lower_is_a, x, y, l0, l1, l2, line_norm, xb, yb, max_error):
    """Whether b at (xb, yb) lies within max_error of a at (x, y) (:func:`measure_band_error`;
    the one-sided distance in b, at most twice the symmetric one, tested first: cheap)."""
    one_sided = abs(l0 * xb + l1 * yb + l2)
    return one_sided <= 2.0 * max_error * line_norm and measure_band_error(
        f, lower_is_a, x, y, l0, l1, l2, line_norm, xb, yb, one_sided) <= max_error


@numba.njit(cache=True)
def _epipolar_line(f, lower_is_a, x, y):
    """The epipolar line (l0, l1, l2) of a point (x, y) in the other image of the pair."""
    if lower_is_a:  # line in b of a point of the lower image: F x
        return (f[0, 0] * x + f[0, 1] * y + f[0, 2], f[1, 0] * x + f[1, 1] * y + f[1, 2],
                f[2, 0] * x + f[2, 1] * y + f[2, 2])
    # of a point of the higher image: F^T x
    return (f[0, 0] * x + f[1, 0] * y + f[2, 0], f[0, 1] * x + f[1, 1] * y + f[2, 1],
            f[0, 2] * x + f[1, 2] * y + f[2, 2])


@numba.njit(cache=True)
def _listed_in_band(a, image_b, f, lower_is_a, points, neighbors, image_index, max_error):
    """Whether one of feature a's k nearest neighbors in image_b lies within max_error
    (symmetric epipolar distance) of a: a candidate the geometry admits, which the tracks
    did not take."""
    x, y = points[a, 0], points[a, 1]
    l0, l1, l2 = _epipolar_line(f, lower_is_a, x, y)
    norm = math.hypot(l0, l1)
    if norm < 1e-12:
        return False
    for t in range(neighbors.shape[1]):
        b = neighbors[a, t]
        if b < 0 or image_index[b] != image_b:
            continue
        if _on_band(f, lower_is_a, x, y, l0, l1, l2, norm, points[b, 0], points[b, 1],
                    max_error):
            return True
    return False


@numba.njit(cache=True)
def index_band(points, raw, norms, first, last, f, lower_is_a):
    """The features of one image of a pair (rows first:last), indexed for band searches
    from the other image: for a in the lower image (``lower_is_a``) its epipolar lines F a,
    else F^T a.

    Those lines all pass through the epipole, a pencil: in R^3 they span a plane, with an
    orthonormal basis (p, q) and normal e (F's singular vectors). A feature b = (x, y, 1)
    lies on the pencil's line at angle omega_b = atan2(q.b, p.b) mod pi, and its distance to
    a's line l = alpha p + beta q (+ gamma e, rounding) is rho_b |sin(omega_a - omega_b)|
    |(alpha, beta)| / |l[:2]|, rho_b = |(p.b, q.b)|, omega_a = atan2(beta, alpha) + pi / 2:
    the features near the line are those in a window of angles, the wider the nearer the
    epipole (rho_b small). So the features are sorted by ring of rho (each ring sqrt(2)
    nearer than the last) and by angle within it, and a search reads in each ring only the
    window its nearest feature needs: a superset of the band, tested exactly
    (:func:`_on_band`). Works for an epipole inside the image or at infinity alike.

    Returns (p, q, e, |e.b| max, |x| + |y| + 1 max, rows by ring and angle, their angles,
    ring starts, each ring's smallest rho, the largest norm of a feature's own line in the
    other image (for the symmetric distance's bound), and the features' points,
    descriptors and norms in that order (read in sequence)).
    """
    u, _, _ = np.linalg.svd(np.ascontiguousarray(f if lower_is_a else f.T))
    p, q, e = u[:, 0].copy(), u[:, 1].copy(), u[:, 2].copy()
    n = last - first
    angle = np.empty(n)
    rho = np.empty(n)
    e_max, size, rho_max = 0.0, 1.0, 0.0
    x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
    for r in range(n):
        x, y = points[first + r, 0], points[first + r, 1]
        x0, x1, y0, y1 = min(x0, x), max(x1, x), min(y0, y), max(y1, y)
        along_p = p[0] * x + p[1] * y + p[2]
        along_q = q[0] * x + q[1] * y + q[2]
        e_max = max(e_max, abs(e[0] * x + e[1] * y + e[2]))
        size = max(size, abs(x) + abs(y) + 1.0)
        rho[r] = math.hypot(along_p, along_q)
        rho_max = max(rho_max, rho[r])
        w = math.atan2(along_q, along_p)
        if w < 0.0:
            w += math.pi
        angle[r] = w if w < math.pi else w - math.pi
    ring = np.full(n, _NUM_RINGS - 1, np.int64)
    nearest = rho_max * 2.0 ** (-0.5 * (_NUM_RINGS - 1))
    for r in range(n):
        if rho[r] > nearest:
            ring[r] = min(_NUM_RINGS - 1, int(2.0 * math.log2(rho_max / rho[r])))
    by_ring = np.argsort(ring, kind="mergesort")
    starts = np.searchsorted(ring[by_ring], np.arange(_NUM_RINGS + 1))
    rows = np.empty(n, np.int64)
    angles = np.empty(n)
    rho_low = np.full(_NUM_RINGS, np.inf)
    for k in range(_NUM_RINGS):
        members = by_ring[starts[k]:starts[k + 1]]
        by_angle = np.argsort(angle[members], kind="mergesort")
        for t in range(members.size):
            r = members[by_angle[t]]
            rows[starts[k] + t] = first + r
            angles[starts[k] + t] = angle[r]
            rho_low[k] = min(rho_low[k], rho[r])
    # The norm of a feature's own line in the other image (the symmetric distance's second
    # denominator) is a convex function of its point: largest at a corner of their box.
    reach = 1e-12
    if n:
        for cx in (x0, x1):
            for cy in (y0, y1):
                m0, m1, _ = _epipolar_line(f, not lower_is_a, cx, cy)
                reach = max(reach, math.hypot(m0, m1))
    sorted_points = np.empty((n, 2))
    sorted_raw = np.empty((n, raw.shape[1]), raw.dtype)
    sorted_norms = np.empty(n)
    for t in range(n):
        sorted_points[t, 0], sorted_points[t, 1] = points[rows[t], 0], points[rows[t], 1]
        sorted_raw[t] = raw[rows[t]]
        sorted_norms[t] = norms[rows[t]]
    return (p, q, e, e_max, size, rows, angles, starts, rho_low, reach * (1.0 + 1e-6),
            sorted_points, sorted_raw, sorted_norms)


@numba.njit(cache=True)
def find_nearest_in_band(a, f, lower_is_a, points, raw, norms, max_error, index):
    """Nearest and second nearest descriptor (squared distances) of feature a among the
    features of the other image of the pair (``index``, :func:`index_band`) within
    max_error (symmetric epipolar distance) of a: (b, d1, d2), b a row of the input (ties:
    the lower row)."""
    (p, q, e, e_max, size, rows, angles, starts, rho_low, reach, sorted_points, sorted_raw,
     sorted_norms) = index
    x, y = points[a, 0], points[a, 1]
    l0, l1, l2 = _epipolar_line(f, lower_is_a, x, y)
    norm = math.hypot(l0, l1)
    best, d1, d2 = -1, np.inf, np.inf
    if norm < 1e-12:
        return best, d1, d2
    line_norm = max(norm, 1e-12)
    alpha = l0 * p[0] + l1 * p[1] + l2 * p[2]
    beta = l0 * q[0] + l1 * q[1] + l2 * q[2]
    gamma = l0 * e[0] + l1 * e[1] + l2 * e[2]
    scale = math.hypot(alpha, beta)
    # In the band, mean(one-sided in b, one-sided in a) <= max_error, and b's own line in a's
    # image is at most ``reach`` long: |l . b| <= 2 max_error / (1 / |l[:2]| + 1 / reach).
    # With margins for rounding (relative, and absolute for the terms' size) and for the
    # line's part off the pencil's plane (gamma, F not exactly of rank 2).
    bound = ((2.0 * max_error / (1.0 / line_norm + 1.0 / reach) + abs(gamma) * e_max)
             * (1.0 + 1e-6) + 1e-9 * (abs(l0) + abs(l1) + abs(l2)) * size)
    target = math.atan2(beta, alpha) + 0.5 * math.pi  # in (-pi / 2, 3 pi / 2]
    if target >= math.pi:
        target -= math.pi
    if target < 0.0:
        target += math.pi
    for k in range(_NUM_RINGS):
        first, last = starts[k], starts[k + 1]
        if first == last:
            continue
        # The window of angles that can hold b of this ring: |sin(delta)| <= bound /
        # (scale rho_b), rho_b >= the ring's smallest.
        s = 2.0 if scale <= 0.0 or rho_low[k] <= 0.0 else bound / (scale * rho_low[k])
        spans = ((first, last), (last, last))
        if s * (1.0 + 1e-6) < 1.0:
            width = math.asin(s * (1.0 + 1e-6)) + 1e-9
            low, high = target - width, target + width
            ring = angles[first:last]
            if low < 0.0:  # the window wraps around 0 = pi
                spans = ((first, first + np.searchsorted(ring, high, side="right")),
                         (first + np.searchsorted(ring, low + math.pi), last))
            elif high >= math.pi:
                spans = ((first + np.searchsorted(ring, low), last),
                         (first, first + np.searchsorted(ring, high - math.pi, side="right")))
            else:
                spans = ((first + np.searchsorted(ring, low),
                          first + np.searchsorted(ring, high, side="right")), (last, last))
        for span in spans:
            for t in range(span[0], span[1]):
                # One-sided first (a's line, cheap), then the gate's own measure.
                if not _on_band(f, lower_is_a, x, y, l0, l1, l2, line_norm,
                                sorted_points[t, 0], sorted_points[t, 1], max_error):
                    continue
                b = rows[t]
                d = compute_unit_distance2(raw, norms, a, sorted_raw, sorted_norms, t)
                if d < d1 or (d == d1 and b < best):
                    d2 = d1
                    best, d1 = b, d
                elif d < d2:
                    d2 = d
    return best, d1, d2


@numba.njit(cache=True, parallel=True)
def match_guided_batch(pair_rows, keys, num_images, fundamentals, points, raw, norms, offsets,
                       query_offsets, query_features, max_error, max_ratio2, neighbors,
                       image_index, max_listed, min_listed, on_band, out_offsets, out_a, out_b,
                       out_d):
    """Guided matches of the pairs ``pair_rows`` (one pair per thread)."""
    for p in numba.prange(pair_rows.shape[0]):
        row = pair_rows[p]
        lower, higher = keys[row] // num_images, keys[row] % num_images
        f = fundamentals[row]
        # Each image's features indexed for searches from the other (both directions and
        # the mutual test's way back).
        in_higher = index_band(points, raw, norms, offsets[higher], offsets[higher + 1], f,
                               True)
        in_lower = index_band(points, raw, norms, offsets[lower], offsets[lower + 1], f,
                              False)
        slot = out_offsets[p]
        for direction in range(2):
            ia, ib = (lower, higher) if direction == 0 else (higher, lower)
            there, back_here = (in_higher, in_lower) if direction == 0 else (in_lower,
                                                                              in_higher)
            for q in range(query_offsets[ia], query_offsets[ia + 1]):
                a = query_features[q]
                out_a[slot] = -1
                listed = (_listed(neighbors, image_index, a, ib)
                          if max_listed >= 0 or min_listed >= 0 else 0)
                if (listed > min_listed
                        and (max_listed < 0 or listed <= max_listed
                             or (on_band and _listed_in_band(a, ib, f, direction == 0,
                                                             points, neighbors, image_index,
                                                             max_error)))):
                    b, d1, d2 = find_nearest_in_band(a, f, direction == 0, points, raw, norms,
                                                     max_error, there)
                    # No second candidate in the band: nothing to test the ratio on.
                    if b >= 0 and d2 < np.inf and d1 <= max_ratio2 * d2:
                        back, _, _ = find_nearest_in_band(b, f, direction == 1, points, raw,
                                                          norms, max_error, back_here)
                        if back == a:
                            out_a[slot], out_b[slot] = a, b
                            out_d[slot] = math.sqrt(d1)
                slot += 1


@numba.njit(cache=True)
def _listed(neighbors, image_index, a, image):
    """How many of feature a's k nearest neighbors are in ``image``."""
    count = 0
    for t in range(neighbors.shape[1]):
        c = neighbors[a, t]
        if c >= 0 and image_index[c] == image:
            count += 1
    return count


def select_strongest_geometry_pairs(geometry, max_pairs: int) -> np.ndarray:
    """Rows of the image pairs among the ``max_pairs`` with the most RANSAC inliers of
    either of their images (:func:`colmap_multimatch.tracks.select_top_pairs_per_image`), sorted;
    all rows with ``max_pairs`` < 0."""
    if max_pairs < 0 or geometry.num_pairs == 0:
        return np.arange(geometry.num_pairs, dtype=np.int64)
    n = np.int64(geometry.num_images)
    return select_top_pairs_per_image(geometry.keys // n, geometry.keys % n, geometry.num_inliers,
                                      max_pairs)


def match_guided(points: np.ndarray, descriptors, offsets: np.ndarray, queries: np.ndarray,
                 geometry, *, max_error: float, max_ratio: float, neighbors=None,
                 max_listed: int = -1, min_listed: int = -1, listed_on_band: bool = False,
                 max_pairs: int = -1, progress=None, client=None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual, ratio-tested nearest descriptors within the epipolar band of every image pair
    with a geometry, for the ``queries`` features (against all features of the other image).

    Parameters
    ----------
    points : (N, 2) float64
        Keypoints as the geometry's fundamental matrices take them
        (:func:`colmap_multimatch.geometry.gather_feature_points`).
    descriptors : UnitRows or (N, D) array of unit rows
    offsets : (I + 1,) int64
        Features of image i are rows offsets[i]:offsets[i + 1].
    queries : (N,) bool
        The features to find matches for (those in no track).
    geometry : PairGeometry
    max_error : float
        Largest symmetric epipolar distance, in pixels (the gate's).
    max_ratio : float
        Lowe's ratio of the nearest to the second nearest descriptor distance in the band
        (no second feature in the band: no match).
    neighbors : (N, k) int, optional
        The k-NN graph's lists; with ``max_listed`` >= 0 a query looks into another image
        only if its list holds at most ``max_listed`` features of that image, or, with
        ``listed_on_band``, one within its epipolar band there; with ``min_listed`` >= 0
        only if it holds more than ``min_listed`` of them (a second pass over the queries
        a first one with ``max_listed`` = ``min_listed`` did not search).
    max_pairs : int
        Only the image pairs :func:`select_strongest_geometry_pairs` keeps are searched (< 0: all).
    progress : callable, optional
        Called with the number of image pairs done after each batch (all pairs, searched or
        not, are counted).
    client : distributed.Client, optional
        Search the batches of image pairs as Dask tasks there (:func:`match_guided_pairs`, each
        with the features of its images only); the same matches.

    Returns
    -------
    a, b : (M,) int64 features (a a query), distances : (M,) float32 descriptor distances
    """
    raw, norms = split_stored_rows(descriptors)
    points = np.ascontiguousarray(points, np.float64)
    offsets = np.asarray(offsets, np.int64)
    queries = np.asarray(queries, bool)
    image_index = np.repeat(np.arange(offsets.size - 1, dtype=np.int64), np.diff(offsets))
    if neighbors is None:
        neighbors, max_listed, min_listed = np.zeros((0, 1), choose_index_dtype(0)), -1, -1
    neighbors = np.asarray(neighbors)
    keys = geometry.keys
    n = np.int64(geometry.num_images)
    searched = select_strongest_geometry_pairs(geometry, max_pairs)
    if progress is not None and searched.size < keys.size:
        progress(keys.size - searched.size)
    batches = [searched[start:start + _PAIRS_PER_BATCH]
               for start in range(0, searched.size, _PAIRS_PER_BATCH)]
    settings = (float(max_error), float(max_ratio) ** 2, int(max_listed), int(min_listed),
                bool(listed_on_band))
    if client is None:
        context = _Context(points, raw, norms, offsets, queries, neighbors, image_index)
        results = (context.search(keys, rows, n, geometry.fundamentals, *settings)
                   for rows in batches)
    else:
        from .cluster import map_tasks

        results = map_tasks(match_guided_pairs, (_partition(rows, keys, n, geometry.fundamentals,
                                                            points, raw, norms, offsets, queries,
                                                            neighbors, image_index, settings)
                                           for rows in batches), client)
    found_a, found_b, found_d = [], [], []
    for rows, (a, b, d) in zip(batches, results):
        found_a.append(a)
        found_b.append(b)
        found_d.append(d)
        if progress is not None:
            progress(rows.size)
    if not found_a:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    return np.concatenate(found_a), np.concatenate(found_b), np.concatenate(found_d)


class _Context:
    """The features of a set of images and their queries, searched pair by pair
    (:meth:`search`): the whole collection in this process, or a Dask task's images."""

    def __init__(self, points, raw, norms, offsets, queries, neighbors, image_index):
        self.points, self.raw, self.norms = points, raw, norms
        self.offsets = offsets
        self.neighbors, self.image_index = neighbors, image_index
        self.query_features = np.flatnonzero(queries)  # in input order, as matches come out
        self.query_offsets = np.searchsorted(self.query_features, offsets).astype(np.int64)

    def search(self, keys, rows, num_images, fundamentals, max_error, max_ratio2, max_listed,
               min_listed, on_band):
        """Guided matches (a, b, distance) of the pairs ``keys[rows]`` (images as here)."""
        per_image = np.diff(self.query_offsets)
        sizes = per_image[keys[rows] // num_images] + per_image[keys[rows] % num_images]
        out_offsets = np.r_[0, np.cumsum(sizes)].astype(np.int64)
        total = int(out_offsets[-1])
        out_a = np.empty(total, np.int64)
        out_b = np.empty(total, np.int64)
        out_d = np.empty(total, np.float32)
        match_guided_batch(rows, keys, num_images, fundamentals, self.points, self.raw, self.norms,
                           self.offsets, self.query_offsets, self.query_features, max_error,
                           max_ratio2, self.neighbors, self.image_index, max_listed, min_listed,
                           on_band, out_offsets, out_a, out_b, out_d)
        kept = out_a >= 0
        return out_a[kept], out_b[kept], out_d[kept]


def match_guided_pairs(keys, fundamentals, points, raw, norms, offsets, queries, neighbors,
                       members, max_error, max_ratio2, max_listed, min_listed, on_band):
    """One Dask task of guided matching: a batch of image pairs over the features of their
    images only (rows ``members`` of the collection, images renumbered in order). Pure.

    ``keys`` are the pairs as local images (lower * L + higher), ``neighbors`` each
    feature's k-NN list as local rows (-1 for features of other images). Returns the
    matches as collection rows, exactly those the in-process search finds for these pairs.
    """
    num_images = np.int64(offsets.size - 1)
    local_index = np.repeat(np.arange(num_images, dtype=np.int64), np.diff(offsets))
    context = _Context(points, raw, norms, offsets, queries, neighbors, local_index)
    a, b, d = context.search(keys, np.arange(keys.size, dtype=np.int64), num_images,
                             fundamentals, max_error, max_ratio2, max_listed, min_listed,
                             on_band)
    return members[a], members[b], d


def _partition(rows, keys, n, fundamentals, points, raw, norms, offsets, queries, neighbors,
               image_index, settings) -> tuple:
    """The arguments of :func:`match_guided_pairs` for the pairs ``rows``: their images' features
    (in the collection's order, so ties break as in-process), pairs as local images."""
    images = np.unique(np.concatenate([keys[rows] // n, keys[rows] % n]))
    local = np.full(int(n), -1, np.int64)
    local[images] = np.arange(images.size)
    counts = offsets[images + 1] - offsets[images]
    members = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in images])
    local_offsets = np.r_[0, np.cumsum(counts)].astype(np.int64)
    local_keys = local[keys[rows] // n] * images.size + local[keys[rows] % n]
    if neighbors.shape[0]:
        # The lists as local rows (members is sorted); -1 for features of other images.
        listed = neighbors[members]
        at = np.minimum(np.searchsorted(members, listed), members.size - 1)
        local_listed = np.where((listed >= 0) & (members[at] == listed), at,
                                -1).astype(listed.dtype)
    else:
        local_listed = np.zeros((0, 1), neighbors.dtype)
    return (local_keys, np.ascontiguousarray(fundamentals[rows]), points[members],
            raw[members], norms[members], local_offsets, queries[members], local_listed,
            members, *settings)


def extend_tracks_by_guided_matching(features, labels: np.ndarray, gate, options,
                                     neighbors, client=None) -> np.ndarray:
    """The tracks ``labels`` of a FeatureSet extended by guided matching of the features in
    none (:func:`match_guided` under the gate's geometries), nearest matches first; then, with
    ``GuidedMatching.extend_max_listed`` above ``max_listed``, a second pass over the
    features still in none, into the images their k-NN lists hold a few look-alikes of,
    whose matches only extend tracks."""
    from tqdm.auto import tqdm

    first = options.guided.max_listed
    second = options.guided.extend_max_listed
    passes = [(first, -1, options.guided.listed_on_band,
               options.guided.new_tracks)]
    if neighbors is not None and first >= 0 and (second < 0 or second > first):
        passes.append((second, first, False, False))
    with tqdm(total=gate.geometry.num_pairs * len(passes), desc="guided matching",
              unit="pair", disable=not options.progress, leave=False) as bar:
        for max_listed, min_listed, on_band, new_tracks in passes:
            a, b, distances = match_guided(
                gate.points, features.descriptors, features.offsets, labels < 0,
                gate.geometry, max_error=gate.max_error,
                max_ratio=options.guided.max_ratio, neighbors=neighbors,
                max_listed=max_listed, min_listed=min_listed, listed_on_band=on_band,
                max_pairs=options.guided.max_num_pairs,
                progress=_signals.checked(bar.update),
                client=client)
            order = np.lexsort((b, a, distances))
            logger.info("guided matching (listed %d to %d): %d matches of %d features in no "
                        "track", min_listed + 1, max_listed, a.size, int((labels < 0).sum()))
            labels = extend_tracks(labels, a[order], b[order], features.image_index,
                                   num_images=features.num_images, gate=gate,
                                   max_hops=options.track_max_hops, new_tracks=new_tracks)
    return drop_short_tracks(labels, options.min_track_length)


#: Guided matching's numba kernel (compiled ahead in a second process on a first run).
KERNELS = (match_guided_batch,)


__getattr__ = deprecated_aliases(globals())
