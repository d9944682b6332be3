"""Two-view epipolar geometry of the view graph, for the selection games' epipolar gate.

The game's payoffs are of descriptors only, and descriptors cannot tell a point from its
repetition elsewhere in the scene. Before the games, the fundamental matrix of every image
pair that shares enough putative matches is estimated by RANSAC (OpenCV's MAGSAC++); the
selection payoff is then zero between two features that are not within a few pixels of each
other's epipolar line (and between images without an estimated geometry), so that a
multi-feature is a set of features that agree in appearance *and* in every pairwise
epipolar constraint.

graph (k-NN) -> putative_matches (mutual nearest neighbours, Lowe ratio) ->
estimate_pair_geometry (RANSAC per image pair) -> epipolar_gate (inside the games).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np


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

    @classmethod
    def from_pairs(cls, num_images: int, pairs, fundamentals, num_inliers) -> "PairGeometry":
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
def scan_neighbours(graph_indices, graph_distances, image_index, feature, first, first_d,
                    second_d, touched):
    """Per image, the nearest and second-nearest distance in ``feature``'s k-NN list.

    Fills ``first[j]`` (nearest neighbour in image j), ``first_d[j]`` and ``second_d[j]``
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


@numba.njit(cache=True)
def _nearest_per_image(graph_indices, graph_distances, image_index, num_images, max_ratio,
                       begin, end):
    """For every feature a in [begin, end) and image j != image(a) in its k-NN list: a's
    nearest neighbour b in j, kept when d(a, b) / (distance to a's next neighbour in j) <
    max_ratio. Where the list holds no second neighbour in j, its last distance bounds the
    ratio from below."""
    k = graph_indices.shape[1]
    out_a = np.empty((end - begin) * k, np.int64)
    out_b = np.empty((end - begin) * k, np.int64)
    first = np.full(num_images, -1, np.int64)
    first_d = np.zeros(num_images)
    second_d = np.full(num_images, np.inf)
    touched = np.empty(k, np.int64)
    count = 0
    for a in range(begin, end):
        seen, last = scan_neighbours(graph_indices, graph_distances, image_index, a, first,
                                     first_d, second_d, touched)
        for s in range(seen):
            image = touched[s]
            bound = second_d[image] if second_d[image] < np.inf else last
            if image != image_index[a] and first_d[image] < max_ratio * max(bound, 1e-12):
                out_a[count] = a
                out_b[count] = first[image]
                count += 1
            first[image] = -1
            second_d[image] = np.inf
    return out_a[:count], out_b[:count]


def putative_matches(graph, image_index: np.ndarray, *, max_ratio: float,
                     chunk: int = 100_000) -> tuple[np.ndarray, np.ndarray]:
    """Cross-image mutual nearest neighbours that pass Lowe's ratio test, from the k-NN graph.

    What COLMAP's exhaustive matcher keeps before verification (cross-check, ``max_ratio``),
    without searching again: both directions are read off the graph.

    Returns
    -------
    a, b : (M,) int64
        Feature pairs with image_index[a] < image_index[b].
    """
    image_index = np.asarray(image_index, np.int64)
    num_images = int(image_index.max()) + 1 if image_index.size else 1
    parts_a, parts_b = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for begin in range(0, image_index.shape[0], chunk):  # bounded scratch memory
        end = min(begin + chunk, image_index.shape[0])
        part_a, part_b = _nearest_per_image(graph.indices, graph.distances, image_index,
                                            num_images, float(max_ratio), begin, end)
        parts_a.append(part_a)
        parts_b.append(part_b)
    a, b = np.concatenate(parts_a), np.concatenate(parts_b)
    n = np.int64(max(image_index.shape[0], 1))
    forward = a * n + b
    mutual = np.isin(b * n + a, forward)
    keep = mutual & (image_index[a] < image_index[b])
    return a[keep], b[keep]


def estimate_pair_geometry(points: np.ndarray, image_index: np.ndarray, num_images: int,
                           a: np.ndarray, b: np.ndarray, *, max_error: float,
                           min_num_inliers: int, confidence: float = 0.9999,
                           max_iterations: int = 10000) -> PairGeometry:
    """Fundamental matrix of every image pair with at least ``min_num_inliers`` inliers.

    Parameters
    ----------
    points : (N, 2) float
        Keypoint positions in pixels.
    a, b : (M,) int
        Putative matches (features), image_index[a] < image_index[b].
    max_error : float
        RANSAC inlier threshold in pixels.

    OpenCV's USAC keeps its own fixed-seed generator: the same input gives the same
    geometries whatever the state of cv2's global RNG (tested), so nothing is seeded here.
    """
    import cv2

    points = np.asarray(points, np.float64)
    image_index = np.asarray(image_index, np.int64)
    pairs, fundamentals, inliers = [], [], []
    if a.size:
        pair = image_index[a] * num_images + image_index[b]
        order = np.argsort(pair, kind="stable")
        pair, a, b = pair[order], a[order], b[order]
        starts = np.flatnonzero(np.r_[True, pair[1:] != pair[:-1]])
        ends = np.r_[starts[1:], pair.size]
        for start, end in zip(starts, ends):
            if end - start < min_num_inliers:
                continue
            matrix, mask = cv2.findFundamentalMat(
                points[a[start:end]], points[b[start:end]], cv2.USAC_MAGSAC, float(max_error),
                float(confidence), int(max_iterations))
            if matrix is None or matrix.shape != (3, 3) or mask is None:
                continue
            count = int(mask.sum())
            if count < min_num_inliers:
                continue
            pairs.append(divmod(int(pair[start]), num_images))
            fundamentals.append(matrix)
            inliers.append(count)
    return PairGeometry.from_pairs(num_images, pairs, fundamentals, inliers)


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
                if image_index[fa] > image_index[fb]:  # F maps the lower image's points
                    fa, fb = fb, fa
                key = image_index[fa] * num_images + image_index[fb]
                row = np.searchsorted(keys, key)
                if row == keys.shape[0] or keys[row] != key:
                    payoff[q, s, t] = 0.0
                    payoff[q, t, s] = 0.0
                    continue
                f = fundamentals[row]
                x1, y1 = points[fa, 0], points[fa, 1]
                x2, y2 = points[fb, 0], points[fb, 1]
                # line in image b of point a, and line in image a of point b
                l0 = f[0, 0] * x1 + f[0, 1] * y1 + f[0, 2]
                l1 = f[1, 0] * x1 + f[1, 1] * y1 + f[1, 2]
                l2 = f[2, 0] * x1 + f[2, 1] * y1 + f[2, 2]
                m0 = f[0, 0] * x2 + f[1, 0] * y2 + f[2, 0]
                m1 = f[0, 1] * x2 + f[1, 1] * y2 + f[2, 1]
                residual = abs(x2 * l0 + y2 * l1 + l2)
                distance = 0.5 * (residual / max(math.hypot(l0, l1), 1e-12)
                                  + residual / max(math.hypot(m0, m1), 1e-12))
                if distance > max_error:
                    payoff[q, s, t] = 0.0
                    payoff[q, t, s] = 0.0


def epipolar_gate(payoff: np.ndarray, hypotheses: np.ndarray, image_index: np.ndarray,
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
