"""numba's first kernel call in a process loads its typing and lowering registries (about
0.45 s: numba's array modules, scipy.linalg for its BLAS), whatever the kernel. A thread
makes that call while the main thread copies, reads and searches (SQLite's backup and
faiss release the GIL), so that the matcher's first kernel finds them loaded."""

from __future__ import annotations

import threading

import numba


@numba.njit(cache=True)
def _touch(x):
    return x + 1


def _load() -> None:
    try:
        _touch(1)
    except Exception:  # only a head start: the first real kernel call loads them anyway
        pass


def start() -> threading.Thread:
    """Start loading numba's registries in a daemon thread; join it or not."""
    thread = threading.Thread(target=_load, name="numba-warm-up", daemon=True)
    thread.start()
    return thread
