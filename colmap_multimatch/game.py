"""The game-theoretic multi-image matcher.

L. Cosmo, A. Albarelli, F. Bergamasco, A. Torsello, E. Rodola, D. Cremers, "A Game-Theoretical
Approach for Joint Matching of Multiple Feature throughout Unordered Images":

- replicator dynamics (Eq. 1), one batched engine for thousands of small games;
- the multi-feature selection game (section III-A): a query descriptor, hypotheses = the
  features of every image closest to it, payoff Eq. 2 (Gaussian of descriptor distance, zero
  between features of one image); the support of the evolved population is a multi-feature
  with at most one feature per image (Theorem 1);
- the multi-feature validation game (section III-B): hypotheses = multi-features, payoff
  Eq. 5 from the multi-feature variance of Eq. 4, computed as in Eq. 3 and 6-8.

Choices where the paper is silent or does not scale (README, "game"):

- Descriptor distances are between L2-normalised descriptors (SIFT rows / 512), in [0, sqrt 2].
- "SIFT distance [19]" (Lowe) is read, by default (``payoff="ratio"``), as Lowe's distance
  ratio: the Gaussian of Eq. 2 is taken of r(f, g) = d(f, g) / (distance from f to the
  nearest feature of g's image other than g), the larger of both directions, from the k-NN
  graph. A fixed-width Gaussian of the distance itself (``payoff="distance"``, Eq. 2 as
  printed) cannot tell a distinctive wide-baseline match from clutter at the same distance.
- Hypotheses of a query come from the k-NN graph: among the query's k nearest descriptors,
  the closest ceil(p K_i) of each image i, capped at ``max_hypotheses_per_image``.
- A game starts with ``query_share`` of its population on the query (the barycentre with 0):
  the ESS found is then the query's own multi-feature, not the most coherent clique anywhere
  among its hypotheses.
- An ESS is a clique, so one game gives a short track where the views of a point are far
  apart; features stay hypotheses after joining a multi-feature, and surviving multi-features
  that share a feature are joined into one track under the one-feature-per-image rule
  (``merge_overlapping``), or, without it, a shared feature stays in the stronger one.
- Descriptors alone cannot tell a point from its repetition elsewhere in the scene: by
  default (``epipolar_gate``) the fundamental matrix of every image pair is estimated first
  (RANSAC on the mutual ratio-test matches read off the k-NN graph, colmap_multimatch.geometry)
  and the selection payoff is zero between features off each other's epipolar line and
  between images without a geometry. A multi-feature then agrees in appearance and in every
  pairwise epipolar constraint; the selection bounds can be loose (Lowe ratio 1.0).
- Exact ties between two features of one image are no ESS (the dynamics keep their ratio
  forever); the support keeps, per image, the feature with the largest share (ties: lower
  index), which is what any perturbation breaking the tie would select.
- The validation game is played in many small games: each multi-feature against
  ``validation_neighbors`` partners drawn at random among those sharing at least
  ``min_shared_images`` images with it; it survives if it is in the support of its own game.
  ``validation_neighbors=0`` plays the paper's single global game.
- Eq. 3 uses the scale in units of the focal length (S / f), so that cameras of different
  focal length agree; the variance of Eq. 8 is taken relative to the squared mean distance
  (scale-free) unless ``relative_variance`` is off.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import numba
import numpy as np

from .geometry import epipolar_gate, gate_neighbours, scan_neighbours
from .options import SelectionPayoff

logger = logging.getLogger(__name__)

# numba's default choice of threading layer finds the older TBB that open3d ships, warns and
# falls back; its own work queue is always there and enough for one caller thread.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"


# ----------------------------------------------------------------------- replicator dynamics


@dataclass(frozen=True)
class GameResult:
    """Outcome of a batch of games.

    Attributes
    ----------
    population : (B, n) float64
        Final populations (rows on the simplex over the valid strategies).
    support : (B, n) bool
        Strategies with a share above the support threshold.
    iterations : (B,) int64
        Iterations each game ran.
    """

    population: np.ndarray
    support: np.ndarray
    iterations: np.ndarray


def replicator_dynamics(payoff: np.ndarray, valid: np.ndarray | None = None, *,
                        max_iterations: int = 1000, tolerance: float = 1e-9,
                        support_threshold: float = 1e-4, perturbation: float = 0.0,
                        seed: int = 0, start: np.ndarray | None = None) -> GameResult:
    """Discrete replicator dynamics (Eq. 1) on a batch of symmetric games.

    x_i(t+1) = x_i(t) (Pi x(t))_i / (x(t)^T Pi x(t)), from the barycentre of the simplex (or a
    seeded multiplicative perturbation of it), until no share moves by more than
    ``tolerance`` or ``max_iterations``.

    Parameters
    ----------
    payoff : (B, n, n) or (n, n) array, non-negative
        Payoff matrices; games of different sizes are padded (see ``valid``).
    valid : (B, n) or (n,) bool, optional
        Strategies that exist in each game (padding False); all by default.
    perturbation : float
        Relative size of a uniform random perturbation of the starting barycentre.
    start : (B, n) or (n,) array, optional
        Starting population instead of the barycentre (normalised here; zero on padding).

    Returns
    -------
    GameResult (with the batch axis dropped for a single (n, n) game)
    """
    payoff = np.asarray(payoff, dtype=np.float64)
    single = payoff.ndim == 2
    if single:
        payoff = payoff[None]
    if payoff.ndim != 3 or payoff.shape[1] != payoff.shape[2]:
        raise ValueError(f"payoff must be (B, n, n) or (n, n), got {payoff.shape}")
    if np.any(payoff < 0):
        raise ValueError("payoff must be non-negative")
    batch, n = payoff.shape[:2]
    if valid is None:
        valid = np.ones((batch, n), bool)
    valid = np.asarray(valid, bool).reshape(batch, n)
    x = valid.astype(np.float64)
    if start is not None:
        x = np.where(valid, np.maximum(np.asarray(start, np.float64).reshape(batch, n), 0.0), 0.0)
    if perturbation > 0:
        rng = np.random.default_rng(seed)
        x *= 1.0 + perturbation * rng.uniform(-1.0, 1.0, x.shape)
    total = x.sum(axis=1, keepdims=True)
    x = np.divide(x, total, out=np.zeros_like(x), where=total > 0)
    iterations = _replicator_batch(np.ascontiguousarray(payoff), x, int(max_iterations),
                                   float(tolerance))
    support = (x > support_threshold) & valid
    if single:
        return GameResult(x[0], support[0], iterations[:1])
    return GameResult(x, support, iterations)


#: Share below which a strategy is extinct in the replicator dynamics.
_EXTINCT = 1e-15


@numba.njit(cache=True, parallel=True)
def _replicator_batch(payoff, x, max_iterations, tolerance):
    """Eq. 1 on every game of the batch, in place on x; each game stops on its own.

    A share below _EXTINCT is set to 0 and its strategy leaves the sums: from there it could
    not grow back above any support threshold within the iteration cap in practice, and
    dropping it makes the late iterations cost O(support^2) instead of O(n^2).
    """
    batch, n = x.shape
    iterations = np.zeros(batch, np.int64)
    for b in numba.prange(batch):
        fitness = np.empty(n)
        alive = np.empty(n, np.int64)
        count = 0
        for i in range(n):
            if x[b, i] > 0.0:
                alive[count] = i
                count += 1
        for it in range(max_iterations):
            mean = 0.0
            for ii in range(count):
                i = alive[ii]
                acc = 0.0
                for jj in range(count):
                    j = alive[jj]
                    acc += payoff[b, i, j] * x[b, j]
                fitness[i] = acc
                mean += x[b, i] * acc
            if mean <= 0.0:
                break  # an all-zero game stays where it is
            change = 0.0
            kept = 0
            for ii in range(count):
                i = alive[ii]
                new = x[b, i] * fitness[i] / mean
                change = max(change, abs(new - x[b, i]))
                if new < _EXTINCT:
                    new = 0.0
                else:
                    alive[kept] = i
                    kept += 1
                x[b, i] = new
            count = kept
            iterations[b] = it + 1
            if change <= tolerance:
                break
    return iterations


# ------------------------------------------------------------------ multi-feature selection


def gaussian_payoff(distance: np.ndarray, sigma: float) -> np.ndarray:
    """1 / (sigma sqrt(2 pi)) exp(-d^2 / (2 sigma^2)) (Eq. 2 and 5)."""
    return np.exp(-np.square(distance) / (2.0 * sigma * sigma)) / (sigma * math.sqrt(2 * math.pi))


def knn_radius_order(graph_distances: np.ndarray, k: int) -> np.ndarray:
    """Features from least to most dense by k-NN density d_k(x) = k / |B_k(x)|.

    |B_k(x)| grows with the distance to the k-th neighbour, so the order is by that distance,
    largest first (ties by index). Parameters: graph_distances (N, >= k) sorted rows.
    """
    k = max(1, min(k, graph_distances.shape[1]))
    radius = graph_distances[:, k - 1].astype(np.float64)
    radius = np.where(np.isfinite(radius), radius, np.finfo(np.float64).max)
    return np.lexsort((np.arange(radius.shape[0]), -radius))


def selection_hypotheses(queries: np.ndarray, graph_indices: np.ndarray, image_index: np.ndarray,
                         counts: np.ndarray, *, ratio: float, cap: int,
                         available: np.ndarray | None = None) -> np.ndarray:
    """Hypotheses of each selection game, as a padded (Q, n) array of features (-1 = none).

    The query itself and, from every image, its ceil(ratio * K_i) (at most ``cap``) closest
    features among the query's k nearest neighbours; ``available`` removes used features.
    """
    num_queries = queries.shape[0]
    candidates = np.concatenate([queries[:, None], graph_indices[queries]], axis=1)
    ok = candidates >= 0
    if available is not None:
        ok[:, 1:] &= available[np.where(candidates[:, 1:] >= 0, candidates[:, 1:], 0)]
    images = np.where(ok, image_index[np.where(ok, candidates, 0)], -1)
    per_image_cap = np.minimum(np.ceil(ratio * counts).astype(np.int64), cap)
    # Rank of each candidate among earlier candidates of the same image in its row.
    rank = np.zeros(candidates.shape, np.int64)
    for column in range(1, candidates.shape[1]):
        rank[:, column] = ((images[:, :column] == images[:, column:column + 1]) & ok[:, :column]
                           ).sum(axis=1)
    ok &= rank < per_image_cap[np.maximum(images, 0)]
    ok[:, 0] = True  # the query plays its own game
    width = int(ok.sum(axis=1).max()) if num_queries else 1
    out = np.full((num_queries, width), -1, np.int64)
    order = np.argsort(~ok, axis=1, kind="stable")
    packed = np.take_along_axis(np.where(ok, candidates, -1), order, axis=1)[:, :width]
    out[:, :packed.shape[1]] = packed
    return out


@numba.njit(cache=True, parallel=True)
def _ratio_matrix(hypotheses, distance, graph_indices, graph_distances, image_index,
                  num_images, chunks, sigma):
    """Lowe's ratio of every hypothesis pair of every game, from the k-NN graph.

    r(a -> b) = d(a, b) / e, with e the distance from a to its nearest neighbour in b's image
    other than b: its second nearest there if b is its nearest, its nearest if not. Where the
    k-NN list of a holds no (other) neighbour in b's image, e is the list's last distance, a
    lower bound of the true one: the ratio errs towards rejecting. Returns the larger of both
    directions; inf within an image and on padding. With ``sigma`` > 0 it returns the payoff
    exp(-r^2 / (2 sigma^2)) instead (0 within an image and on padding), in the same pass.
    """
    num_games, n = hypotheses.shape
    k = graph_indices.shape[1]
    out = np.full((num_games, n, n), np.inf)
    step = (num_games + chunks - 1) // chunks
    for chunk in numba.prange(chunks):
        first = np.full(num_images, -1, np.int64)  # per image: nearest neighbour of a
        first_d = np.zeros(num_images)
        second_d = np.full(num_images, np.inf)
        touched = np.empty(k, np.int64)
        for q in range(chunk * step, min((chunk + 1) * step, num_games)):
            for a in range(n):
                fa = hypotheses[q, a]
                if fa < 0:
                    continue
                count, last = scan_neighbours(graph_indices, graph_distances, image_index, fa,
                                              first, first_d, second_d, touched)
                for b in range(n):
                    fb = hypotheses[q, b]
                    if fb < 0 or image_index[fb] == image_index[fa]:
                        continue
                    image = image_index[fb]
                    if first[image] == fb:
                        bound = second_d[image] if second_d[image] < np.inf else last
                    elif first[image] >= 0:
                        bound = first_d[image]
                    else:
                        bound = last
                    out[q, a, b] = distance[q, a, b] / max(bound, 1e-12)
                for t in range(count):
                    first[touched[t]] = -1
                    second_d[touched[t]] = np.inf
        for q in range(chunk * step, min((chunk + 1) * step, num_games)):
            for a in range(n):
                if sigma > 0:
                    out[q, a, a] = 0.0
                for b in range(a + 1, n):
                    r = max(out[q, a, b], out[q, b, a])
                    if sigma > 0:
                        r = math.exp(-r * r / (2.0 * sigma * sigma)) if r < np.inf else 0.0
                    out[q, a, b] = r
                    out[q, b, a] = r
    return out


def play_selection_games(hypotheses: np.ndarray, descriptors: np.ndarray, image_index: np.ndarray,
                         *, sigma_a: float, max_iterations: int = 1000,
                         support_threshold: float = 1e-4, graph=None,
                         num_images: int | None = None, query_share: float = 0.0,
                         geometry=None, points: np.ndarray | None = None,
                         epipolar_max_error: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Selection games (Eq. 2) on padded hypothesis sets.

    Without ``graph`` the Gaussian is of the descriptor distance (Eq. 2 as printed). With a
    k-NN ``graph`` (``indices``, ``distances``) it is of Lowe's distance ratio of each pair
    (see :func:`_ratio_matrix`), without the normalising constant, which only rescales the
    game. With ``query_share`` > 0 the dynamics start from a population holding that share on
    the query (column 0) and the rest evenly on the other hypotheses: the ESS found is then
    the one in whose basin the query lies, the multi-feature of the query's point, rather
    than the most coherent clique anywhere among its hypotheses (0: the barycentre).
    With a :class:`~colmap_multimatch.geometry.PairGeometry` and the keypoint ``points``
    (pixels), the payoff is zero between features off each other's epipolar line by more
    than ``epipolar_max_error`` px and between images without a geometry (the epipolar
    gate, :func:`~colmap_multimatch.geometry.epipolar_gate`).

    Returns
    -------
    members : (Q, n) int64
        Features of each multi-feature (-1 padded): at most one per image (Theorem 1).
    cohesion : (Q,) float64
        x^T Pi x of each evolved population (how strongly its members agree).
    """
    valid = hypotheses >= 0
    safe = np.where(valid, hypotheses, 0)
    vectors = descriptors[safe].astype(np.float32, copy=False)  # (Q, n, D)
    gram = np.matmul(vectors, vectors.transpose(0, 2, 1))  # batched BLAS
    distance = np.sqrt(np.maximum(2.0 - 2.0 * gram, 0.0)).astype(np.float64)  # unit vectors
    images = np.where(valid, image_index[safe], -1)
    if graph is None:
        payoff = gaussian_payoff(distance, sigma_a)
        payoff[images[:, :, None] == images[:, None, :]] = 0.0  # same image, diagonal too
        payoff *= valid[:, :, None] & valid[:, None, :]
    else:  # zero within an image and on padding already
        payoff = _ratio_matrix(hypotheses.astype(np.int64), distance,
                               graph.indices, graph.distances, np.asarray(image_index, np.int64),
                               int(num_images if num_images is not None
                                   else image_index.max() + 1),
                               numba.get_num_threads(), float(sigma_a))
    if geometry is not None:
        epipolar_gate(payoff, hypotheses, image_index, points, geometry, epipolar_max_error)
    start = None
    if query_share > 0:
        others = np.maximum(valid[:, 1:].sum(axis=1, keepdims=True), 1)
        start = np.concatenate([np.full((valid.shape[0], 1), query_share),
                                np.where(valid[:, 1:], (1.0 - query_share) / others, 0.0)],
                               axis=1)
    result = replicator_dynamics(payoff, valid, max_iterations=max_iterations,
                                 support_threshold=support_threshold, start=start)
    support = one_per_image(result.population, result.support, images)
    fitness = np.matmul(payoff, result.population[:, :, None])[:, :, 0]
    cohesion = (result.population * fitness).sum(axis=1)
    members = np.where(support, hypotheses, -1)
    return members, cohesion


def one_per_image(population: np.ndarray, support: np.ndarray, images: np.ndarray) -> np.ndarray:
    """Support reduced to the strongest strategy of each image (ties: lower index)."""
    return _one_per_image(np.ascontiguousarray(population, np.float64),
                          np.ascontiguousarray(support, np.bool_),
                          np.ascontiguousarray(images, np.int64))


@numba.njit(cache=True)
def _one_per_image(population, support, images):
    batch, n = population.shape
    keep = support.copy()
    for b in range(batch):
        for i in range(n):
            if not keep[b, i]:
                continue
            for j in range(i + 1, n):
                if keep[b, j] and images[b, i] == images[b, j]:
                    if population[b, i] >= population[b, j]:
                        keep[b, j] = False
                    else:
                        keep[b, i] = False
                        break
    return keep


# ----------------------------------------------------------------- multi-feature validation


@numba.njit(cache=True)
def _variance_at(ka, kb, va, vb, n):
    """Eq. 8: variance and mean of L_i = |ka Pa_i - kb Pb_i| over the n shared images."""
    total = 0.0
    total_sq = 0.0
    for i in range(n):
        dx = ka * va[3 * i] - kb * vb[3 * i]
        dy = ka * va[3 * i + 1] - kb * vb[3 * i + 1]
        dz = ka * va[3 * i + 2] - kb * vb[3 * i + 2]
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        total += length
        total_sq += length * length
    mean = total / n
    return max(total_sq / n - mean * mean, 0.0), mean


@numba.njit(cache=True, parallel=True)
def _pair_variances(table, coords, scales, pairs, min_shared, relative, iterations, refine,
                    chunks):
    """sigma^2_ab (Eq. 4 via Eq. 6-8) for each pair of multi-features.

    table: (M, I) feature of each track in each image (-1); coords (N, 2) normalised image
    coordinates; scales (N,) scale / focal length. Returns (P,) variances, inf where fewer
    than ``min_shared`` images are shared or the fit is degenerate.
    """
    num_pairs = pairs.shape[0]
    num_images = table.shape[1]
    out = np.full(num_pairs, np.inf)
    step = (num_pairs + chunks - 1) // chunks
    for chunk in numba.prange(chunks):
        va = np.empty(3 * num_images)
        vb = np.empty(3 * num_images)
        for p in range(chunk * step, min((chunk + 1) * step, num_pairs)):
            _pair_variance(table, coords, scales, pairs, min_shared, relative, iterations,
                           refine, va, vb, num_images, out, p)
    return out


@numba.njit(cache=True)
def _pair_variance(table, coords, scales, pairs, min_shared, relative, iterations, refine,
                   va, vb, num_images, out, p):
    """One pair of :func:`_pair_variances`, written to out[p]."""
    inv_sqrt3 = 1.0 / math.sqrt(3.0)
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = pairs[p, 0], pairs[p, 1]
    n = 0
    for i in range(num_images):
        fa, fb = table[a, i], table[b, i]
        if fa >= 0 and fb >= 0:
            va[3 * n] = coords[fa, 0] / scales[fa]  # Eq. 6
            va[3 * n + 1] = coords[fa, 1] / scales[fa]
            va[3 * n + 2] = 1.0 / scales[fa]
            vb[3 * n] = coords[fb, 0] / scales[fb]
            vb[3 * n + 1] = coords[fb, 1] / scales[fb]
            vb[3 * n + 2] = 1.0 / scales[fb]
            n += 1
    if n < min_shared:
        return
    m = 3 * n
    saa = 0.0
    sbb = 0.0
    sab = 0.0
    for t in range(m):
        saa += va[t] * va[t]
        sbb += vb[t] * vb[t]
        sab += va[t] * vb[t]
    ka = math.sqrt(0.5)
    kb = math.sqrt(0.5)
    for _ in range(iterations):
        # Eq. 7: A = [[va' E va, -va' E vb], [-vb' E va, vb' E vb]], E = I - s s' / n,
        # s the sign vector of ka va - kb vb. It is scaled by 1/sqrt(3), so that
        # |s|^2 = n and E is a projection: with the literal +-1 entries E has the
        # eigenvalue -2 and A is indefinite (measured on exact synthetic tracks).
        sa = 0.0
        sb = 0.0
        for t in range(m):
            sign = inv_sqrt3 if ka * va[t] - kb * vb[t] >= 0 else -inv_sqrt3
            sa += sign * va[t]
            sb += sign * vb[t]
        a11 = saa - sa * sa / n
        a22 = sbb - sb * sb / n
        a12 = -(sab - sa * sb / n)
        # Eigenvector of the smallest eigenvalue of the symmetric 2x2 A.
        trace_half = 0.5 * (a11 + a22)
        det = a11 * a22 - a12 * a12
        smallest = trace_half - math.sqrt(max(trace_half * trace_half - det, 0.0))
        if abs(a12) > 1e-300:
            ex, ey = smallest - a22, a12
        elif a11 <= a22:
            ex, ey = 1.0, 0.0
        else:
            ex, ey = 0.0, 1.0
        norm = math.sqrt(ex * ex + ey * ey)
        if norm == 0.0:
            break
        ex /= norm
        ey /= norm
        if ex + ey < 0:
            ex, ey = -ex, -ey
        converged = abs(ex - ka) < 1e-12 and abs(ey - kb) < 1e-12
        ka, kb = ex, ey
        if converged:
            break
    if refine:
        # Polish the Eq. 7 estimate: golden-section search of the exact Eq. 8 variance
        # over k = (cos t, sin t) in a bracket around it (the sign approximation is
        # "a bit rough", as the paper says).
        centre = math.atan2(max(kb, 0.0), max(ka, 0.0)) if ka > 0 or kb > 0 else 0.25 * math.pi
        lo = max(1e-6, centre - 0.35)
        hi = min(0.5 * math.pi - 1e-6, centre + 0.35)
        x1 = hi - golden * (hi - lo)
        x2 = lo + golden * (hi - lo)
        f1 = _variance_at(math.cos(x1), math.sin(x1), va, vb, n)[0]
        f2 = _variance_at(math.cos(x2), math.sin(x2), va, vb, n)[0]
        for _ in range(40):
            if f1 <= f2:
                hi, x2, f2 = x2, x1, f1
                x1 = hi - golden * (hi - lo)
                f1 = _variance_at(math.cos(x1), math.sin(x1), va, vb, n)[0]
            else:
                lo, x1, f1 = x1, x2, f2
                x2 = lo + golden * (hi - lo)
                f2 = _variance_at(math.cos(x2), math.sin(x2), va, vb, n)[0]
        theta = 0.5 * (lo + hi)
        ka, kb = math.cos(theta), math.sin(theta)
    if ka <= 0.0 or kb <= 0.0:
        return  # no positive patch sizes explain the pair
    variance, mean = _variance_at(ka, kb, va, vb, n)
    if relative:
        variance = variance / (mean * mean) if mean > 0 else np.inf
    out[p] = variance


def multi_feature_variance(table: np.ndarray, coords: np.ndarray, scales: np.ndarray,
                           pairs: np.ndarray, *, min_shared: int = 3, relative: bool = True,
                           iterations: int = 20, refine: bool = True) -> np.ndarray:
    """Multi-feature variance sigma^2_ab (Eq. 4, 6-8) of pairs of multi-features.

    Parameters
    ----------
    table : (M, I) int
        Feature of multi-feature m in image i, -1 where none.
    coords : (N, 2) float
        Normalised image coordinates (U, V) of every feature (Eq. 3).
    scales : (N,) float
        Feature scale S, in units of the focal length.
    pairs : (P, 2) int
        Multi-feature pairs.
    min_shared : int
        Fewer shared images give inf (with two, any pair fits exactly: no evidence).
    relative : bool
        Divide by the squared mean distance (scale-free variance).
    iterations : int
        Sign-vector / eigenvector iterations of Eq. 7.
    refine : bool
        Polish the Eq. 7 estimate of (k_a, k_b) by a 1-D search of the exact Eq. 8 variance.

    Returns
    -------
    (P,) float64, inf where undefined.
    """
    pairs = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    if pairs.shape[0] == 0:
        return np.zeros(0)
    return _pair_variances(np.ascontiguousarray(table, dtype=np.int64),
                           np.ascontiguousarray(coords, dtype=np.float64),
                           np.ascontiguousarray(scales, dtype=np.float64), pairs,
                           int(min_shared), bool(relative), int(iterations), bool(refine),
                           numba.get_num_threads())


# ------------------------------------------------------------------------------ the matchers


def members_to_table(members: np.ndarray, image_index: np.ndarray, num_images: int) -> np.ndarray:
    """(M, n) padded member lists -> (M, I) table of the feature in each image (-1)."""
    table = np.full((members.shape[0], max(num_images, 1)), -1, np.int64)
    rows, cols = np.nonzero(members >= 0)
    feats = members[rows, cols]
    table[rows, image_index[feats]] = feats
    return table


def labels_to_members(labels: np.ndarray) -> np.ndarray:
    """Track labels (N,) -> (T, L) padded member lists (-1), track t in row t."""
    labels = np.asarray(labels)
    in_track = np.flatnonzero(labels >= 0)
    if in_track.size == 0:
        return np.zeros((0, 1), np.int64)
    order = in_track[np.argsort(labels[in_track], kind="stable")]
    lab = labels[order]
    num_tracks = int(lab.max()) + 1
    starts = np.searchsorted(lab, np.arange(num_tracks + 1))
    lengths = np.diff(starts)
    members = np.full((num_tracks, int(lengths.max())), -1, np.int64)
    column = np.arange(order.size) - np.repeat(starts[:-1], lengths)
    members[lab, column] = order
    return members


def disjoint_labels(members: np.ndarray, strength: np.ndarray, num_features: int,
                    min_length: int = 2) -> np.ndarray:
    """Labels from possibly overlapping multi-features: a feature stays in the strongest one.

    Multi-features are taken strongest first (ties: lower row); each keeps the features no
    stronger one has taken, and becomes a track if ``min_length`` of them remain.
    """
    labels = np.full(num_features, -1, np.int64)
    order = np.lexsort((np.arange(members.shape[0]), -np.asarray(strength, np.float64)))
    next_label = 0
    for m in order:
        row = members[m]
        row = row[row >= 0]
        free = row[labels[row] < 0]
        if free.size >= min_length:
            labels[free] = next_label
            next_label += 1
    return labels


def merged_labels(members: np.ndarray, strength: np.ndarray, image_index: np.ndarray,
                  num_images: int, gate=None) -> np.ndarray:
    """Labels from possibly overlapping multi-features: overlapping ones are joined.

    Multi-features are taken strongest first (ties: lower row); each joins the tracks of its
    features, as a pairwise pipeline chains its matches into tracks, as long as the joined
    track keeps at most one feature per image (QuickMatch's EC2): a member whose union would
    put two features of one image in a track is left out of it. Two multi-features sharing a
    feature see one point, so chaining them recovers tracks longer than one game's clique.
    With a ``gate`` (:class:`~colmap_multimatch.geometry.EpipolarGate`) a union must also
    keep every pair of the joined track within its images' epipolar geometry (EC3).
    """
    from .quickmatch import merge_edges

    num_features = image_index.shape[0]
    if num_features == 0 or members.shape[0] == 0:
        return np.full(num_features, -1, np.int64)
    order = np.lexsort((np.arange(members.shape[0]), -np.asarray(strength, np.float64)))
    rows = members[order]
    # A star of edges per multi-feature (first member to each other), in order of strength.
    first = np.take_along_axis(rows, np.argmax(rows >= 0, axis=1)[:, None], axis=1)
    child = np.repeat(first, rows.shape[1], axis=1).ravel()
    parent = rows.ravel()
    keep = (child >= 0) & (parent >= 0) & (child != parent)
    roots, size = merge_edges(child[keep], parent[keep], image_index, num_images=num_images,
                              gate=gate)
    in_track = size[roots] >= 2
    labels = np.full(num_features, -1, np.int64)
    _, labels[in_track] = np.unique(roots[in_track], return_inverse=True)
    return labels


def _cohesive(cohesion: np.ndarray, sizes: np.ndarray, options) -> np.ndarray:
    """Games whose evolved population agrees closely enough to be kept.

    For m members at mutual distance d (in the payoff's units), x^T Pi x = (1 - 1/m) payoff(d);
    the test inverts that into an effective distance and compares it with
    ``options.max_effective_distance``, or, for multi-features too short for the validation
    game (fewer than ``min_shared_images`` members), with
    ``options.max_effective_distance_short`` (without the epipolar gate nothing geometric
    checks those, and it should be the stricter). A bound of 0 keeps all.
    """
    short = sizes < options.min_shared_images
    bound = np.where(short, options.max_effective_distance_short,
                     options.max_effective_distance).astype(np.float64)
    m = np.maximum(sizes, 2).astype(np.float64)
    if options.payoff == SelectionPayoff.RATIO:
        pair = np.exp(-bound ** 2 / (2.0 * options.sigma_a ** 2))  # unnormalised, as played
    else:
        pair = gaussian_payoff(bound, options.sigma_a)
    return (cohesion >= (1.0 - 1.0 / m) * pair) | (bound <= 0)


def select_multi_features(descriptors: np.ndarray, image_index: np.ndarray, counts: np.ndarray,
                          graph, options, *, progress=None, gate=None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Multi-feature selection games (section III-A) for the least dense queries.

    With ``options.play_until_exhausted`` games are played in batches until every feature is
    in a multi-feature or has been a query: features taken by a multi-feature are not
    queried again, and with ``options.withdraw_matched`` they are no longer hypotheses of
    later batches either. Otherwise the ``options.num_queries`` least dense features
    each play one game on all features (the paper's setting).
    A ``gate`` (:class:`~colmap_multimatch.geometry.EpipolarGate`) puts the epipolar gate
    into every game's payoff (see :func:`play_selection_games`).

    Returns
    -------
    members : (M, n) int64, -1 padded; cohesion : (M,) float64
    """
    num_points = descriptors.shape[0]
    num_images = int(image_index.max()) + 1 if num_points else 1
    ratio_graph = graph if options.payoff == SelectionPayoff.RATIO else None
    order = knn_radius_order(graph.distances, options.density_neighbors)
    all_members, all_cohesion = [], []

    neighbour_lists = graph.indices
    if gate is not None:
        # A feature the gate keeps from the query has no payoff with it: it cannot be in the
        # query's multi-feature, so it does not enter the game (smaller, faster games).
        neighbour_lists, _ = gate_neighbours(graph.indices, graph.distances, image_index,
                                             gate.points, gate.geometry, gate.max_error,
                                             keep_without_geometry=False)

    def play(queries, available=None):
        hypotheses = selection_hypotheses(queries, neighbour_lists, image_index, counts,
                                          ratio=options.hypothesis_ratio,
                                          cap=options.max_hypotheses_per_image,
                                          available=available)
        return play_selection_games(
            hypotheses, descriptors, image_index, sigma_a=options.sigma_a,
            max_iterations=options.max_iterations, graph=ratio_graph, num_images=num_images,
            query_share=options.query_share,
            geometry=None if gate is None else gate.geometry,
            points=None if gate is None else gate.points,
            epipolar_max_error=3.0 if gate is None else gate.max_error)

    if not options.play_until_exhausted:
        order = order[:options.num_queries]
        for start in range(0, order.size, options.batch_size):
            queries = order[start:start + options.batch_size]
            members, cohesion = play(queries)
            all_members.append(members)
            all_cohesion.append(cohesion)
            if progress:
                progress(queries.size)
    else:
        available = np.ones(num_points, bool)  # not yet in a multi-feature
        untried = np.ones(num_points, bool)  # not yet a query
        while True:
            candidates = order[available[order] & untried[order]]
            if candidates.size == 0:
                break
            queries = candidates[:options.batch_size]
            untried[queries] = False
            members, cohesion = play(queries, available if options.withdraw_matched else None)
            sizes = (members >= 0).sum(axis=1)
            keep = (sizes >= 2) & _cohesive(cohesion, sizes, options)
            members, cohesion = members[keep], cohesion[keep]
            available[members[members >= 0]] = False
            all_members.append(members)
            all_cohesion.append(cohesion)
            if progress:
                progress(int(queries.size))
    if not all_members:
        return np.zeros((0, 1), np.int64), np.zeros(0)
    width = max(m.shape[1] for m in all_members)
    members = np.concatenate([np.pad(m, ((0, 0), (0, width - m.shape[1])), constant_values=-1)
                              for m in all_members])
    cohesion = np.concatenate(all_cohesion)
    keep = (members >= 0).sum(axis=1) >= 2
    return members[keep], cohesion[keep]


def validation_partners(table: np.ndarray, count: int, *, min_shared: int, seed: int = 0
                        ) -> np.ndarray:
    """(M, count) partners of each multi-feature in its validation game (-1 padded).

    Partners are drawn at random (seeded) among the multi-features sharing at least
    ``min_shared`` images with it. Random, not nearest: the scale-based payoff compares the
    distance between two 3D points across views, and for neighbouring points that distance
    drowns in the noise of the feature scales (measured: README, "game").
    """
    num_tracks, num_images = table.shape
    present = (table >= 0).astype(np.float32)
    rng = np.random.default_rng(seed)
    out = np.full((num_tracks, count), -1, np.int64)
    if num_tracks < 2 or count == 0:
        return out
    draws = min(num_tracks - 1, 4 * count)
    for start in range(0, num_tracks, 4096):
        rows = np.arange(start, min(start + 4096, num_tracks))
        candidates = rng.integers(0, num_tracks - 1, size=(rows.size, draws))
        candidates += candidates >= rows[:, None]  # never itself
        shared = np.einsum("ri,rci->rc", present[rows], present[candidates])
        ok = shared >= min_shared
        # Keep the first ``count`` distinct admissible draws.
        sorted_c = np.sort(np.where(ok, candidates, num_tracks), axis=1)
        dup = np.zeros_like(ok)
        dup[:, 1:] = sorted_c[:, 1:] == sorted_c[:, :-1]
        sorted_c = np.where(dup, num_tracks, sorted_c)
        sorted_c.sort(axis=1)
        chosen = sorted_c[:, :count]
        out[rows, :chosen.shape[1]] = np.where(chosen < num_tracks, chosen, -1)
    return out


def validate_multi_features(members: np.ndarray, image_index: np.ndarray, num_images: int,
                            coords: np.ndarray, scales: np.ndarray, options,
                            *, seed: int = 0, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """The multi-feature validation game (section III-B).

    Returns
    -------
    survives : (M,) bool
    strength : (M,) float64
        Share of the multi-feature in the population of its game (0 where it died).
    """
    num_tracks = members.shape[0]
    if num_tracks == 0:
        return np.zeros(0, bool), np.zeros(0)
    table = members_to_table(members, image_index, num_images)
    lengths = (table >= 0).sum(axis=1)
    can_validate = lengths >= options.min_shared_images
    if options.validation_neighbors <= 0:
        games = np.arange(num_tracks)[None, :]
    else:
        neighbors = validation_partners(table, options.validation_neighbors,
                                        min_shared=options.min_shared_images, seed=seed)
        games = np.concatenate([np.arange(num_tracks)[:, None], neighbors], axis=1)
    valid = games >= 0
    # Every pair of hypotheses inside every game, computed once.
    size = games.shape[1]
    ii, jj = np.triu_indices(size, k=1)
    a = games[:, ii]
    b = games[:, jj]
    ok = (a >= 0) & (b >= 0)
    lo, hi = np.minimum(a, b)[ok], np.maximum(a, b)[ok]
    keys = lo * num_tracks + hi
    unique_keys, inverse = np.unique(keys, return_inverse=True)
    pairs = np.stack([unique_keys // num_tracks, unique_keys % num_tracks], axis=1)
    variance = multi_feature_variance(table, coords, scales, pairs,
                                      min_shared=options.min_shared_images,
                                      relative=options.relative_variance)
    finite = np.isfinite(variance)
    # Eq. 5: a Gaussian of the variance itself, exp(-sigma_ab^2 / (2 sigma_b^2)).
    pair_payoff = np.zeros(variance.shape)
    pair_payoff[finite] = gaussian_payoff(np.sqrt(np.maximum(variance[finite], 0.0)),
                                          options.sigma_b)
    if progress:
        progress(1)
    survives = np.zeros(num_tracks, bool)
    strength = np.zeros(num_tracks)
    batch = max(1, int(options.batch_size * 64 // max(size, 1) ** 2) or 1)
    flat_values = np.zeros(ok.shape)
    flat_values[ok] = pair_payoff[inverse]
    for start in range(0, games.shape[0], batch):
        stop = min(start + batch, games.shape[0])
        payoff = np.zeros((stop - start, size, size))
        payoff[:, ii, jj] = flat_values[start:stop]
        payoff[:, jj, ii] = flat_values[start:stop]
        result = replicator_dynamics(payoff, valid[start:stop],
                                     max_iterations=options.max_iterations,
                                     support_threshold=1e-4)
        if options.validation_neighbors <= 0:
            survives = result.support[0] & can_validate
            strength = np.where(survives, result.population[0], 0.0)
            break
        anchor = np.arange(start, stop)
        alive = result.support[:, 0] & can_validate[anchor]
        # A game without any positive payoff is no evidence: it does not validate.
        alive &= payoff[:, 0, :].max(axis=1) > 0
        survives[anchor] = alive
        strength[anchor] = np.where(alive, result.population[:, 0], 0.0)
    if options.keep_short_tracks:
        short = ~can_validate
        survives |= short
        strength = np.where(short, np.maximum(strength, 1e-12), strength)
    return survives, strength
