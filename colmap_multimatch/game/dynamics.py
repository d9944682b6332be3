"""Replicator dynamics (the game-theoretic paper's Eq. 1) and the Gaussian payoff (Eq. 2)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numba
import numpy as np

from .._deprecation import deprecated_aliases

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


def run_replicator_dynamics(payoff: np.ndarray, valid: np.ndarray | None = None, *,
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
    iterations = run_replicator_batch(np.ascontiguousarray(payoff), x, int(max_iterations),
                                      float(tolerance))
    support = (x > support_threshold) & valid
    if single:
        return GameResult(x[0], support[0], iterations[:1])
    return GameResult(x, support, iterations)


#: Share below which a strategy is extinct in the replicator dynamics.
_EXTINCT = 1e-15


@numba.njit(cache=True, parallel=True)
def run_replicator_batch(payoff, x, max_iterations, tolerance):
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


def compute_gaussian_payoff(distance: np.ndarray, sigma: float) -> np.ndarray:
    """1 / (sigma sqrt(2 pi)) exp(-d^2 / (2 sigma^2)) (Eq. 2 and 5)."""
    return np.exp(-np.square(distance) / (2.0 * sigma * sigma)) / (sigma * math.sqrt(2 * math.pi))


#: The numba kernels every game run calls (compiled ahead, warmed by the tests).
KERNELS = (run_replicator_batch,)


__getattr__ = deprecated_aliases(globals())
