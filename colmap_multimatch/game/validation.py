"""The validation game (section III-B): scale-based geometric payoffs between multi-features
(Eq. 5-8), partners, and the survivors."""

from __future__ import annotations

import logging
import math

import numba
import numpy as np

from .._deprecation import deprecated_aliases
from ..options import GameOptions
from .dynamics import compute_gaussian_payoff, run_replicator_dynamics

logger = logging.getLogger(__name__)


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
        for _ in range(24):  # the 0.7 rad bracket down to 1e-5 rad: the variance is
            # quadratic at its minimum (40 steps, 3e-9 rad, took 1.4x as long; see
            # docs/experiments.md, "The game's selection distances and validation refinement")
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


def compute_multi_feature_variance(table: np.ndarray, coords: np.ndarray, scales: np.ndarray,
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


def members_to_table(members: np.ndarray, image_index: np.ndarray, num_images: int) -> np.ndarray:
    """(M, n) padded member lists -> (M, I) table of the feature in each image (-1)."""
    table = np.full((members.shape[0], max(num_images, 1)), -1, np.int64)
    rows, cols = np.nonzero(members >= 0)
    feats = members[rows, cols]
    table[rows, image_index[feats]] = feats
    return table


def find_validation_partners(table: np.ndarray, count: int, *, min_shared: int, seed: int = 0
                             ) -> np.ndarray:
    """(M, count) partners of each multi-feature in its validation game (-1 padded).

    Partners are drawn at random (seeded) among the multi-features sharing at least
    ``min_shared`` images with it. Random, not nearest: the scale-based payoff compares the
    distance between two 3D points across views, and for neighboring points that distance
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
                            coords: np.ndarray, scales: np.ndarray, options: GameOptions,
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
        neighbors = find_validation_partners(table, options.validation_neighbors,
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
    variance = compute_multi_feature_variance(table, coords, scales, pairs,
                                              min_shared=options.min_shared_images,
                                              relative=options.relative_variance)
    finite = np.isfinite(variance)
    # Eq. 5: a Gaussian of the variance itself, exp(-sigma_ab^2 / (2 sigma_b^2)).
    pair_payoff = np.zeros(variance.shape)
    pair_payoff[finite] = compute_gaussian_payoff(np.sqrt(np.maximum(variance[finite], 0.0)),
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
        result = run_replicator_dynamics(payoff, valid[start:stop],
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


__getattr__ = deprecated_aliases(globals())
