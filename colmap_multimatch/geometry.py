"""Two-view epipolar geometry of the view graph, for the selection games' epipolar gate.

The game's payoffs are of descriptors only, and descriptors cannot tell a point from its
repetition elsewhere in the scene. Before the games, the fundamental matrix of every image
pair that shares enough putative matches is estimated by RANSAC (OpenCV's MAGSAC++); the
selection payoff is then zero between two features that are not within a few pixels of each
other's epipolar line (and between images without an estimated geometry), so that a
multi-feature is a set of features that agree in appearance *and* in every pairwise
epipolar constraint.

graph (k-NN) -> find_putative_matches (mutual nearest neighbors, Lowe ratio) ->
estimate_pair_geometry (RANSAC per image pair) -> build_epipolar_gate (inside the games).
"""

from __future__ import annotations

import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

from . import _signals
from ._deprecation import deprecated_aliases
from .neighbors import scan_neighbors

logger = logging.getLogger(__name__)


def is_in_sorted(sorted_values: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(M,) bool: which ``values`` occur in the sorted 1-D array ``sorted_values``, by binary
    search (several times faster than np.isin's hashing on millions of int64 keys)."""
    values = np.asarray(values)
    if sorted_values.size == 0:
        return np.zeros(values.shape, bool)
    found = np.minimum(np.searchsorted(sorted_values, values), sorted_values.size - 1)
    return sorted_values[found] == values


@dataclass(frozen=True)
class PairGeometry:
    """Fundamental matrices of the image pairs that have one (memory linear in the pairs).

    Attributes
    ----------
    num_images : int
    keys : (P,) int64
        i * num_images + j of each pair (i < j), sorted.
    fundamentals : (P, 3, 3) float64
        Maps a point of image i (pixels, homogeneous) to its epipolar line in image j.
    num_inliers : (P,) int64
        RANSAC inliers of each pair.
    """

    num_images: int
    keys: np.ndarray
    fundamentals: np.ndarray
    num_inliers: np.ndarray

    @property
    def num_pairs(self) -> int:
        """Image pairs (unordered) with an estimated geometry."""
        return int(self.keys.shape[0])

    def fundamental(self, i: int, j: int) -> np.ndarray | None:
        """F with x_j^T F x_i = 0 for image i to image j, or None without a geometry."""
        low, high = min(i, j), max(i, j)
        key = low * self.num_images + high
        row = int(np.searchsorted(self.keys, key))
        if row == self.keys.shape[0] or self.keys[row] != key:
            return None
        return self.fundamentals[row] if i < j else self.fundamentals[row].T

    def subset(self, rows: np.ndarray) -> PairGeometry:
        """The geometries of some pairs: ``rows`` a (P,) bool mask or sorted row indices."""
        return PairGeometry(self.num_images, self.keys[rows], self.fundamentals[rows],
                            self.num_inliers[rows])

    def has_pairs(self, images_a: np.ndarray, images_b: np.ndarray) -> np.ndarray:
        """(M,) bool: which image pairs (images_a[m], images_b[m]) have a geometry."""
        images_a, images_b = np.asarray(images_a, np.int64), np.asarray(images_b, np.int64)
        keys = np.minimum(images_a, images_b) * self.num_images + np.maximum(images_a, images_b)
        return is_in_sorted(self.keys, keys)

    def joined(self, other: PairGeometry) -> PairGeometry:
        """The geometries of both (of pairs in both: this one's)."""
        new = ~is_in_sorted(self.keys, other.keys)
        keys = np.concatenate([self.keys, other.keys[new]])
        order = np.argsort(keys, kind="stable")
        return PairGeometry(self.num_images, keys[order],
                            np.concatenate([self.fundamentals, other.fundamentals[new]])[order],
                            np.concatenate([self.num_inliers, other.num_inliers[new]])[order])

    @classmethod
    def from_pairs(cls, num_images: int, pairs, fundamentals, num_inliers) -> PairGeometry:
        """From (i, j) pairs (any order, i != j) and F mapping image i to image j."""
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        fundamentals = np.asarray(fundamentals, np.float64).reshape(-1, 3, 3)
        swap = pairs[:, 0] > pairs[:, 1]
        fundamentals = np.where(swap[:, None, None], fundamentals.transpose(0, 2, 1),
                                fundamentals)
        keys = pairs.min(axis=1) * num_images + pairs.max(axis=1)
        order = np.argsort(keys, kind="stable")
        return cls(int(num_images), keys[order], np.ascontiguousarray(fundamentals[order]),
                   np.asarray(num_inliers, np.int64).reshape(-1)[order])


@numba.njit(cache=True)
def find_nearest_per_image(graph_indices, graph_distances, image_index, num_images, max_ratio,
                           begin, end):
    """For every feature a in [begin, end) and image j != image(a) in its k-NN list: a's
    nearest neighbor b in j, kept when d(a, b) / (distance to a's next neighbor in j) <
    max_ratio. Where the list holds no second neighbor in j, its last distance bounds the
    ratio from below."""
    k = graph_indices.shape[1]
    out_a = np.empty((end - begin) * k, np.int64)
    out_b = np.empty((end - begin) * k, np.int64)
    out_d = np.empty((end - begin) * k, np.float32)
    first = np.full(num_images, -1, np.int64)
    first_d = np.zeros(num_images)
    second_d = np.full(num_images, np.inf)
    touched = np.empty(k, np.int64)
    count = 0
    for a in range(begin, end):
        seen, last = scan_neighbors(graph_indices, graph_distances, image_index, a, first,
                                     first_d, second_d, touched)
        for s in range(seen):
            image = touched[s]
            bound = second_d[image] if second_d[image] < np.inf else last
            if image != image_index[a] and first_d[image] < max_ratio * max(bound, 1e-12):
                out_a[count] = a
                out_b[count] = first[image]
                out_d[count] = first_d[image]
                count += 1
            first[image] = -1
            second_d[image] = np.inf
    return out_a[:count], out_b[:count], out_d[:count]


def find_putative_matches(graph, image_index: np.ndarray, *, max_ratio: float,
                          chunk: int = 100_000, return_distances: bool = False):
    """Cross-image mutual nearest neighbors that pass Lowe's ratio test, from the k-NN graph.

    What COLMAP's exhaustive matcher keeps before verification (cross-check, ``max_ratio``),
    without searching again: both directions are read off the graph.

    Returns
    -------
    a, b : (M,) int64
        Feature pairs with image_index[a] < image_index[b].
    distances : (M,) float32
        Their descriptor distances, with ``return_distances``.
    """
    image_index = np.asarray(image_index, np.int64)
    num_images = int(image_index.max()) + 1 if image_index.size else 1
    parts = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))]
    for begin in range(0, image_index.shape[0], chunk):  # bounded scratch memory
        end = min(begin + chunk, image_index.shape[0])
        parts.append(find_nearest_per_image(graph.indices, graph.distances, image_index,
                                            num_images, float(max_ratio), begin, end))
    a, b, d = (np.concatenate(column) for column in zip(*parts))
    n = np.int64(max(image_index.shape[0], 1))
    mutual = is_in_sorted(np.sort(a * n + b), b * n + a)
    keep = mutual & (image_index[a] < image_index[b])
    if return_distances:
        return a[keep], b[keep], d[keep]
    return a[keep], b[keep]


def fit_fundamental(points_a, points_b, max_error, confidence, max_iterations, min_num_inliers):
    """(F, inlier count) of one image pair's matches by OpenCV's USAC MAGSAC, or None."""
    import cv2

    for attempt in range(2):
        try:
            matrix, mask = cv2.findFundamentalMat(points_a, points_b, cv2.USAC_MAGSAC,
                                                  float(max_error), float(confidence),
                                                  int(max_iterations))
            break
        except cv2.error as error:
            # OpenCV 5.1's USAC has been seen, rarely and not reproducibly (CI, under load),
            # to fail an internal assertion ("!model.empty()") instead of returning: the
            # same call is made once more, then the pair is left without a geometry.
            logger.debug("RANSAC of a pair of %d matches failed (attempt %d): %s",
                         len(points_a), attempt + 1, str(error).strip().splitlines()[-1])
    else:
        return None
    if matrix is None or matrix.shape != (3, 3) or mask is None:
        return None
    count = int(mask.sum())
    return (matrix, count) if count >= min_num_inliers else None


def _fundamentals(points_a, points_b, bounds, max_error, confidence, max_iterations,
                  min_num_inliers):
    """:func:`fit_fundamental` of a batch of image pairs (rows ``bounds[i]:bounds[i + 1]``);
    a Dask task."""
    return [fit_fundamental(points_a[s:e], points_b[s:e], max_error, confidence, max_iterations,
                         min_num_inliers) for s, e in zip(bounds[:-1], bounds[1:])]


def estimate_pair_geometry(points: np.ndarray, image_index: np.ndarray, num_images: int,
                           a: np.ndarray, b: np.ndarray, *, max_error: float,
                           min_num_inliers: int, confidence: float = 0.9999,
                           max_iterations: int = 2000, num_threads: int = -1,
                           client=None) -> PairGeometry:
    """Fundamental matrix of every image pair with at least ``min_num_inliers`` inliers.

    Parameters
    ----------
    points : (N, 2) float
        Keypoint positions in pixels.
    a, b : (M,) int
        Putative matches (features), image_index[a] < image_index[b].
    max_error : float
        RANSAC inlier threshold in pixels.
    max_iterations : int
        RANSAC iteration cap per pair. Pairs that share no scene run to it, so it bounds the
        cost of the unrelated pairs.
    num_threads : int
        Image pairs estimated at once (OpenCV releases the GIL); -1 = all cores.
    client : distributed.Client, optional
        Estimate the pairs as Dask tasks there, in batches (the same geometries).

    OpenCV's USAC keeps its own fixed-seed generator: the same input gives the same
    geometries whatever the state of cv2's global RNG or the thread schedule (tested), so
    nothing is seeded here.
    """

    points = np.asarray(points, np.float64)
    image_index = np.asarray(image_index, np.int64)
    if not a.size:
        return PairGeometry.from_pairs(num_images, [], [], [])
    pair = image_index[a] * num_images + image_index[b]
    order = np.argsort(pair, kind="stable")
    pair, a, b = pair[order], a[order], b[order]
    starts = np.flatnonzero(np.r_[True, pair[1:] != pair[:-1]])
    ends = np.r_[starts[1:], pair.size]
    runs = [(start, end) for start, end in zip(starts, ends) if end - start >= min_num_inliers]

    def estimate(run):
        start, end = run
        return fit_fundamental(points[a[start:end]], points[b[start:end]], max_error, confidence,
                            max_iterations, min_num_inliers)

    workers = num_threads if num_threads and num_threads > 0 else (os.cpu_count() or 1)
    if client is not None and runs:
        from .cluster import count_workers, map_tasks

        # Batches of at most 20 000 matches (a task's cost is RANSAC's, not the
        # scheduler's), at least four per worker where there are enough pairs.
        total = sum(end - start for start, end in runs)
        target = min(20_000, -(-total // (4 * count_workers(client))))
        batches, batch, size = [], [], 0
        for run in runs:
            batch.append(run)
            size += run[1] - run[0]
            if size >= target:
                batches.append(batch)
                batch, size = [], 0
        if batch:
            batches.append(batch)

        def arguments(batch):
            rows_a = np.concatenate([a[s:e] for s, e in batch])
            rows_b = np.concatenate([b[s:e] for s, e in batch])
            bounds = np.cumsum([0] + [e - s for s, e in batch])
            return (points[rows_a], points[rows_b], bounds, max_error, confidence,
                    max_iterations, min_num_inliers)

        estimates = [found for result in map_tasks(_fundamentals, map(arguments, batches),
                                                   client) for found in result]
    elif workers > 1 and len(runs) > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            estimates = []
            try:
                for found in pool.map(estimate, runs):
                    estimates.append(found)
                    _signals.checkpoint()
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
    else:
        estimates = []
        for run in runs:
            estimates.append(estimate(run))
            _signals.checkpoint()
    pairs, fundamentals, inliers = [], [], []
    for (start, _), found in zip(runs, estimates):
        if found is not None:
            pairs.append(divmod(int(pair[start]), num_images))
            fundamentals.append(found[0])
            inliers.append(found[1])
    return PairGeometry.from_pairs(num_images, pairs, fundamentals, inliers)


@numba.njit(cache=True)
def find_pair_row(keys, num_images, image_a, image_b):
    """Row of the image pair in ``PairGeometry.keys``, -1 without a geometry."""
    low, high = min(image_a, image_b), max(image_a, image_b)
    key = low * num_images + high
    row = np.searchsorted(keys, key)
    if row == keys.shape[0] or keys[row] != key:
        return -1
    return row


@numba.njit(cache=True)
def measure_pair_epipolar_distance(points, fundamentals, row, fa, fb, image_a, image_b):
    """Mean of both point-to-epipolar-line distances of features fa (image_a) and fb
    (image_b) under the pair's F (which maps the lower image's points)."""
    p, q = np.int64(fa), np.int64(fb)  # one integer type (a prange index is unsigned)
    if image_a > image_b:
        p, q = q, p
    f = fundamentals[row]
    x1, y1 = points[p, 0], points[p, 1]
    x2, y2 = points[q, 0], points[q, 1]
    # line in image b of point a, and line in image a of point b
    l0 = f[0, 0] * x1 + f[0, 1] * y1 + f[0, 2]
    l1 = f[1, 0] * x1 + f[1, 1] * y1 + f[1, 2]
    l2 = f[2, 0] * x1 + f[2, 1] * y1 + f[2, 2]
    m0 = f[0, 0] * x2 + f[1, 0] * y2 + f[2, 0]
    m1 = f[0, 1] * x2 + f[1, 1] * y2 + f[2, 1]
    residual = abs(x2 * l0 + y2 * l1 + l2)
    return 0.5 * (residual / max(math.hypot(l0, l1), 1e-12)
                  + residual / max(math.hypot(m0, m1), 1e-12))


@numba.njit(cache=True)
def measure_epipolar_error(points, keys, fundamentals, num_images, fa, fb, image_a, image_b):
    """The epipolar gate's measure of features fa (image_a) and fb (image_b != image_a):
    their symmetric epipolar distance under the pair's F, or -1 where the pair has none."""
    row = find_pair_row(keys, num_images, image_a, image_b)
    if row < 0:
        return -1.0
    return measure_pair_epipolar_distance(points, fundamentals, row, fa, fb, image_a, image_b)


@numba.njit(cache=True, parallel=True)
def _gate_neighbors(indices, distances, image_index, points, num_images, keys, fundamentals,
                     max_error, keep_without_geometry):
    num_points, k = indices.shape
    out_indices = np.full_like(indices, -1)
    out_distances = np.full((num_points, k), np.inf, np.float32)
    for a in numba.prange(num_points):
        kept = 0
        for t in range(k):
            b = indices[a, t]
            if b < 0:
                continue
            ia, ib = image_index[a], image_index[b]
            if ia != ib:
                error = measure_epipolar_error(points, keys, fundamentals, num_images, a, b, ia, ib)
                if (error < 0 and not keep_without_geometry) or error > max_error:
                    continue
            out_indices[a, kept] = b
            out_distances[a, kept] = distances[a, t]
            kept += 1
    return out_indices, out_distances


def gate_neighbors(indices: np.ndarray, distances: np.ndarray, image_index: np.ndarray,
                    points: np.ndarray, geometry: PairGeometry, max_error: float, *,
                    keep_without_geometry: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The k-NN lists without the cross-image neighbors that break the epipolar gate.

    A neighbor in another image is dropped where the two images have an estimated geometry
    and the pair's symmetric epipolar distance exceeds ``max_error`` pixels. Between images
    without a geometry neighbors stay: the putative matches of a wide-baseline pair can be
    too few for RANSAC while tracks still join its views; such a pair's matches are written
    only if the tracks give it a geometry (:func:`complete_view_graph`); with
    ``keep_without_geometry=False`` they are dropped too. Kept neighbors keep their order,
    moved to the front.

    Returns
    -------
    indices : (N, k), -1 padded, of the lists' integer dtype; distances : (N, k) float32,
    inf padded
    """
    return _gate_neighbors(np.ascontiguousarray(indices), np.asarray(distances, np.float32),
                            np.asarray(image_index, np.int64), np.asarray(points, np.float64),
                            np.int64(geometry.num_images), geometry.keys,
                            geometry.fundamentals, float(max_error), bool(keep_without_geometry))


@numba.njit(cache=True, parallel=True)
def _admits(a, b, image_index, points, num_images, keys, fundamentals, max_error):
    out = np.zeros(a.shape[0], np.bool_)
    for m in numba.prange(a.shape[0]):
        ia, ib = image_index[a[m]], image_index[b[m]]
        if ia == ib:
            continue
        error = measure_epipolar_error(points, keys, fundamentals, num_images, a[m], b[m], ia, ib)
        out[m] = error >= 0 and error <= max_error
    return out


@dataclass(frozen=True)
class EpipolarGate:
    """Two-view geometries of the view graph and the keypoints they constrain.

    Attributes
    ----------
    points : (N, 2) float64
        Keypoints in pixels (:func:`gather_feature_points`).
    geometry : PairGeometry
    max_error : float
        Largest symmetric epipolar distance, in pixels, of two features that may match.
    putative : (a, b, distances), optional
        The putative matches the geometries were estimated from (:func:`find_putative_matches`).
    """

    points: np.ndarray
    geometry: PairGeometry
    max_error: float
    putative: tuple | None = None

    def verified_matches(self, image_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The putative matches within the gate of a pair with a geometry, nearest in
        descriptor space first (ties in feature order): (a, b) feature arrays."""
        if self.putative is None:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        a, b, distances = self.putative
        kept = self.admits(a, b, image_index)
        a, b, distances = a[kept], b[kept], distances[kept]
        order = np.lexsort((b, a, distances))
        return a[order], b[order]

    def admits(self, a: np.ndarray, b: np.ndarray, image_index: np.ndarray) -> np.ndarray:
        """(M,) bool: feature pairs (a, b) of two images with a geometry, within the gate."""
        return _admits(np.asarray(a, np.int64), np.asarray(b, np.int64),
                       np.asarray(image_index, np.int64), np.asarray(self.points, np.float64),
                       np.int64(self.geometry.num_images), self.geometry.keys,
                       self.geometry.fundamentals, float(self.max_error))


def gather_feature_points(features) -> np.ndarray:
    """(N, 2) keypoints of a FeatureSet for epipolar geometry: undistorted, in pixels of each
    camera's focal length (the camera's normalised coordinates times its focal length; the
    principal point is left out, which a fundamental matrix absorbs). Without cameras: the
    keypoints."""
    return features.normalized_coords * features.focal_lengths[features.image_index, None]


def estimate_view_graph(features, graph, options, *, num_threads: int = -1,
                        client=None) -> EpipolarGate:
    """Two-view geometries of a FeatureSet's view graph: RANSAC on the k-NN ``graph``'s
    putative matches, with ``options`` a :class:`~colmap_multimatch.options.GeometryOptions`.
    """
    points = gather_feature_points(features)
    a, b, distances = find_putative_matches(graph, features.image_index,
                                            max_ratio=options.max_ratio,
                                       return_distances=True)
    result = estimate_pair_geometry(points, features.image_index, features.num_images, a, b,
                                    max_error=options.max_error,
                                    min_num_inliers=options.min_num_inliers,
                                    max_iterations=options.max_iterations,
                                    num_threads=num_threads, client=client)
    logger.info("two-view geometries: %d image pairs from %d putative matches",
                result.num_pairs, a.size)
    if result.num_pairs == 0 and features.num_images > 1:
        logger.warning(
            "no image pair has %d putative matches consistent with one fundamental matrix "
            "(Geometry.min_num_inliers): with the epipolar gate only the image pairs whose "
            "tracks give them a geometry are matched (the game finds no tracks); "
            "--Geometry.epipolar_gate 0 matches on descriptors alone", options.min_num_inliers)
    return EpipolarGate(points, result, float(options.epipolar_max_error), (a, b, distances))


def complete_view_graph(gate: EpipolarGate, first: np.ndarray, second: np.ndarray,
                        image_index: np.ndarray, options, *, min_num_inliers: int,
                        num_threads: int = -1, client=None) -> EpipolarGate:
    """The gate with geometries for the image pairs the tracks connect and it has none for.

    Tracks chain views: two images whose putative matches were too few for a geometry (wide
    baselines) may share many tracks. Each such pair with at least ``min_num_inliers`` track
    matches ``(first, second)`` (features, image_index[first] < image_index[second]) gets a
    fundamental matrix by the same RANSAC on those matches, kept with ``min_num_inliers``
    inliers (COLMAP's verification minimum): its matches are then written, within it.
    """
    missing = ~gate.geometry.has_pairs(image_index[first], image_index[second])
    extra = estimate_pair_geometry(gate.points, image_index, gate.geometry.num_images,
                                   first[missing], second[missing], max_error=options.max_error,
                                   min_num_inliers=min_num_inliers,
                                   max_iterations=options.max_iterations,
                                   num_threads=num_threads, client=client)
    logger.info("two-view geometries from the tracks: %d more image pairs", extra.num_pairs)
    # Without the putative matches: they made the tracks, and are freed with the old gate.
    return EpipolarGate(gate.points, gate.geometry.joined(extra), gate.max_error)


@numba.njit(cache=True, parallel=True)
def _epipolar_gate(payoff, hypotheses, image_index, points, num_images, keys, fundamentals,
                   max_error):
    num_games, n = hypotheses.shape
    for q in numba.prange(num_games):
        for s in range(n):
            for t in range(s + 1, n):
                fa, fb = hypotheses[q, s], hypotheses[q, t]
                if fa < 0 or fb < 0 or image_index[fa] == image_index[fb]:
                    continue
                ia, ib = image_index[fa], image_index[fb]
                error = measure_epipolar_error(points, keys, fundamentals, num_images, fa, fb, ia,
                                               ib)
                if error < 0 or error > max_error:
                    payoff[q, s, t] = 0.0
                    payoff[q, t, s] = 0.0


def build_epipolar_gate(payoff: np.ndarray, hypotheses: np.ndarray, image_index: np.ndarray,
                        points: np.ndarray, geometry: PairGeometry, max_error: float) -> np.ndarray:
    """Zero, in place, the payoff of hypothesis pairs that break their pair's epipolar geometry.

    A pair of features of images i != j keeps its payoff only if (i, j) has an estimated
    fundamental matrix and their symmetric epipolar distance (the mean of both point-to-line
    distances, as in the correct-track ratio) is at most ``max_error`` pixels.

    Parameters
    ----------
    payoff : (Q, n, n) float64
        Selection payoffs of Q games, modified and returned.
    hypotheses : (Q, n) int
        Features of each game, -1 padded.
    """
    _epipolar_gate(payoff, np.asarray(hypotheses, np.int64), np.asarray(image_index, np.int64),
                   np.asarray(points, np.float64), np.int64(geometry.num_images),
                   geometry.keys, geometry.fundamentals,
                   float(max_error))
    return payoff


#: The numba kernels every run with the epipolar gate calls.
KERNELS = (find_nearest_per_image,)


__getattr__ = deprecated_aliases(globals())
