"""Multi-feature selection games (section III-A): hypotheses among a query's neighbors,
payoffs, the games played in batches, the evolved populations reduced to one feature per
image."""

from __future__ import annotations

import logging
import math

import numba
import numpy as np

from .._deprecation import deprecated_aliases
from ..geometry import EpipolarGate, build_epipolar_gate, gate_neighbors
from ..neighbors import NeighborGraph, scan_neighbors
from ..options import GameOptions, SelectionPayoff
from .dynamics import compute_gaussian_payoff, run_replicator_batch, run_replicator_dynamics  # noqa: F401

logger = logging.getLogger(__name__)


def order_by_knn_radius(graph_distances: np.ndarray, k: int) -> np.ndarray:
    """Features from least to most dense by k-NN density d_k(x) = k / |B_k(x)|.

    |B_k(x)| grows with the distance to the k-th neighbor, so the order is by that distance,
    largest first (ties by index). Parameters: graph_distances (N, >= k) sorted rows.
    """
    k = max(1, min(k, graph_distances.shape[1]))
    radius = graph_distances[:, k - 1].astype(np.float64)
    radius = np.where(np.isfinite(radius), radius, np.finfo(np.float64).max)
    return np.lexsort((np.arange(radius.shape[0]), -radius))


def make_selection_hypotheses(queries: np.ndarray, graph_indices: np.ndarray,
                              image_index: np.ndarray,
                         counts: np.ndarray, *, ratio: float, cap: int,
                         available: np.ndarray | None = None) -> np.ndarray:
    """Hypotheses of each selection game, as a padded (Q, n) array of features (-1 = none).

    The query itself and, from every image, its ceil(ratio * K_i) (at most ``cap``) closest
    features among the query's k nearest neighbors; ``available`` removes used features.
    """
    per_image_cap = np.minimum(np.ceil(ratio * np.asarray(counts)).astype(np.int64), cap)
    if available is None:
        available = np.ones(0, np.bool_)  # empty: every feature is available
    out, width = _hypotheses(np.ascontiguousarray(queries, np.int64),
                             np.ascontiguousarray(graph_indices),
                             np.ascontiguousarray(image_index, np.int64), per_image_cap,
                             np.ascontiguousarray(available, np.bool_))
    return out[:, :max(width, 1)]


@numba.njit(cache=True)
def _hypotheses(queries, graph_indices, image_index, per_image_cap, available):
    """Kernel of :func:`make_selection_hypotheses`: each row's query, then its listed neighbors
    in list order while their image has had fewer than its cap (the query counting for
    its own image); (Q, k + 1) padded with -1 and the widest row's length."""
    num_queries = queries.shape[0]
    k = graph_indices.shape[1]
    out = np.full((num_queries, k + 1), -1, np.int64)
    taken = np.zeros(per_image_cap.shape[0], np.int64)  # per image, in the current row
    touched = np.empty(k + 1, np.int64)
    check = available.shape[0] > 0
    width = 0
    for q in range(num_queries):
        query = queries[q]
        out[q, 0] = query
        count = 1
        num_touched = 1
        touched[0] = image_index[query]
        taken[image_index[query]] = 1
        for j in range(k):
            f = graph_indices[query, j]
            if f < 0 or (check and not available[f]):
                continue
            image = image_index[f]
            if taken[image] == 0:
                touched[num_touched] = image
                num_touched += 1
            taken[image] += 1  # counted even past the cap, as the rank of the later ones
            if taken[image] <= per_image_cap[image]:
                out[q, count] = f
                count += 1
        for t in range(num_touched):
            taken[touched[t]] = 0
        width = max(width, count)
    return out, width


@numba.njit(cache=True, parallel=True)
def compute_ratio_matrix(hypotheses, distance, graph_indices, graph_distances, image_index,
                         num_images, chunks, sigma):
    """Lowe's ratio of every hypothesis pair of every game, from the k-NN graph.

    r(a -> b) = d(a, b) / e, with e the distance from a to its nearest neighbor in b's image
    other than b: its second nearest there if b is its nearest, its nearest if not. Where the
    k-NN list of a holds no (other) neighbor in b's image, e is the list's last distance, a
    lower bound of the true one: the ratio errs towards rejecting. Returns the larger of both
    directions; inf within an image and on padding. With ``sigma`` > 0 it returns the payoff
    exp(-r^2 / (2 sigma^2)) instead (0 within an image and on padding), in the same pass.
    """
    num_games, n = hypotheses.shape
    k = graph_indices.shape[1]
    out = np.full((num_games, n, n), np.inf)
    step = (num_games + chunks - 1) // chunks
    for chunk in numba.prange(chunks):
        first = np.full(num_images, -1, np.int64)  # per image: nearest neighbor of a
        first_d = np.zeros(num_images)
        second_d = np.full(num_images, np.inf)
        touched = np.empty(k, np.int64)
        for q in range(chunk * step, min((chunk + 1) * step, num_games)):
            for a in range(n):
                fa = hypotheses[q, a]
                if fa < 0:
                    continue
                count, last = scan_neighbors(graph_indices, graph_distances, image_index, fa,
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


def compute_hypothesis_distances(descriptors, hypotheses: np.ndarray) -> np.ndarray:
    """(Q, n, n) float64: the distance between the unit descriptors of every two hypotheses
    of each game (0 on the diagonal and wherever one is padding, -1; an all-zero row is
    the zero vector, as :class:`~colmap_multimatch.features.UnitRows` gives it).

    ``descriptors`` are :class:`~colmap_multimatch.features.UnitRows` (the stored rows and
    their norms: the dot products of uint8 rows are exact integers, whatever the order of
    summation) or (N, D) unit rows."""
    raw = getattr(descriptors, "raw", None)
    if raw is not None:
        rows = np.asarray(raw)  # a memory map's plain view, no copy
        scale = 1.0 / np.asarray(descriptors.norms, np.float64).ravel()
    else:
        rows = np.ascontiguousarray(descriptors, dtype=np.float32)
        scale = np.ones(rows.shape[0])
    return _hypothesis_distances(rows, scale, np.ascontiguousarray(hypotheses, np.int64))


@numba.njit(cache=True, inline="always", fastmath=True)
def _row_dot(rows, i, j):
    """rows[i] . rows[j] summed in float64 (exact for uint8 rows, in any order)."""
    dot = 0.0
    for t in range(rows.shape[1]):
        dot += np.float64(rows[i, t]) * np.float64(rows[j, t])
    return dot


@numba.njit(cache=True, parallel=True, fastmath=True)
def _hypothesis_distances(rows, scale, hypotheses):
    """Kernel of :func:`compute_hypothesis_distances`, one game per iteration: the games' own
    distances (n^2 / 2 dot products each) in place of a gathered (Q, n, D) copy and a
    batched matrix product."""
    num_games, n = hypotheses.shape
    out = np.zeros((num_games, n, n))
    for q in numba.prange(num_games):
        squared = np.zeros(n)  # |x_a|^2 of the scaled rows: 1 up to rounding, 0 if all-zero
        for a in range(n):
            fa = hypotheses[q, a]
            if fa >= 0:
                squared[a] = _row_dot(rows, fa, fa) * scale[fa] * scale[fa]
        for a in range(n):
            fa = hypotheses[q, a]
            if fa < 0:
                continue
            for b in range(a + 1, n):
                fb = hypotheses[q, b]
                if fb < 0:
                    continue
                dot = _row_dot(rows, fa, fb) * scale[fa] * scale[fb]
                d = math.sqrt(max(squared[a] + squared[b] - 2.0 * dot, 0.0))
                out[q, a, b] = d
                out[q, b, a] = d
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
    (see :func:`compute_ratio_matrix`), without the normalising constant, which only rescales the
    game. With ``query_share`` > 0 the dynamics start from a population holding that share on
    the query (column 0) and the rest evenly on the other hypotheses: the ESS found is then
    the one in whose basin the query lies, the multi-feature of the query's point, rather
    than the most coherent clique anywhere among its hypotheses (0: the barycentre).
    With a :class:`~colmap_multimatch.geometry.PairGeometry` and the keypoint ``points``
    (pixels), the payoff is zero between features off each other's epipolar line by more
    than ``epipolar_max_error`` px and between images without a geometry (the epipolar
    gate, :func:`~colmap_multimatch.geometry.build_epipolar_gate`).

    Returns
    -------
    members : (Q, n) int64
        Features of each multi-feature (-1 padded): at most one per image (Theorem 1).
    cohesion : (Q,) float64
        x^T Pi x of each evolved population (how strongly its members agree).
    """
    valid = hypotheses >= 0
    safe = np.where(valid, hypotheses, 0)
    distance = compute_hypothesis_distances(descriptors, hypotheses)
    images = np.where(valid, image_index[safe], -1)
    if graph is None:
        payoff = compute_gaussian_payoff(distance, sigma_a)
        payoff[images[:, :, None] == images[:, None, :]] = 0.0  # same image, diagonal too
        payoff *= valid[:, :, None] & valid[:, None, :]
    else:  # zero within an image and on padding already
        payoff = compute_ratio_matrix(hypotheses.astype(np.int64), distance,
                                      graph.indices, graph.distances,
                                      np.asarray(image_index, np.int64),
                                      int(num_images if num_images is not None
                                          else image_index.max() + 1),
                                      numba.get_num_threads(), float(sigma_a))
    if geometry is not None:
        build_epipolar_gate(payoff, hypotheses, image_index, points, geometry, epipolar_max_error)
    start = None
    if query_share > 0:
        others = np.maximum(valid[:, 1:].sum(axis=1, keepdims=True), 1)
        start = np.concatenate([np.full((valid.shape[0], 1), query_share),
                                np.where(valid[:, 1:], (1.0 - query_share) / others, 0.0)],
                               axis=1)
    result = run_replicator_dynamics(payoff, valid, max_iterations=max_iterations,
                                     support_threshold=support_threshold, start=start)
    support = keep_one_per_image(result.population, result.support, images)
    fitness = np.matmul(payoff, result.population[:, :, None])[:, :, 0]
    cohesion = (result.population * fitness).sum(axis=1)
    members = np.where(support, hypotheses, -1)
    return members, cohesion


def keep_one_per_image(population: np.ndarray, support: np.ndarray,
                       images: np.ndarray) -> np.ndarray:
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


def _cohesive(cohesion: np.ndarray, sizes: np.ndarray, options: GameOptions) -> np.ndarray:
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
        pair = compute_gaussian_payoff(bound, options.sigma_a)
    return (cohesion >= (1.0 - 1.0 / m) * pair) | (bound <= 0)


def select_multi_features(descriptors: np.ndarray, image_index: np.ndarray, counts: np.ndarray,
                          graph: NeighborGraph, options: GameOptions, *, progress=None,
                          gate: EpipolarGate | None = None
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
    order = order_by_knn_radius(graph.distances, options.density_neighbors)
    all_members, all_cohesion = [], []

    neighbor_lists = graph.indices
    if gate is not None:
        # A feature the gate keeps from the query has no payoff with it: it cannot be in the
        # query's multi-feature, so it does not enter the game (smaller, faster games).
        neighbor_lists, _ = gate_neighbors(graph.indices, graph.distances, image_index,
                                             gate.points, gate.geometry, gate.max_error,
                                             keep_without_geometry=False)

    def play(queries, available=None):
        hypotheses = make_selection_hypotheses(queries, neighbor_lists, image_index, counts,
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


__getattr__ = deprecated_aliases(globals())
