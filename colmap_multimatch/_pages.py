"""Base pages for numpy's large arrays.

numpy asks the kernel for transparent huge pages (2 MiB) for every array of 4 MiB or more.
The matcher's large arrays are short-lived and written once or twice, and where a huge page
is slow to back (virtual machines; docs/experiments.md) they cost more than they give.
The matcher turns them off for its call, and in the workers of the local Dask cluster it
starts, unless ``NUMPY_MADVISE_HUGEPAGE`` names the user's choice.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator


def madvise_setter():
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # numpy < 2
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            return None
    return _set_madvise_hugepage


def use_base_pages() -> bool | None:
    """Turn numpy's huge-page advice off for this process, unless the user chose with
    ``NUMPY_MADVISE_HUGEPAGE``; returns the previous setting (None: left as it was)."""
    setter = madvise_setter()
    if setter is None or "NUMPY_MADVISE_HUGEPAGE" in os.environ:
        return None
    return bool(setter(False))


@contextlib.contextmanager
def base_pages() -> Iterator[None]:
    """:func:`use_base_pages` for the duration of the block, then the previous setting."""
    previous = use_base_pages()
    try:
        yield
    finally:
        if previous is not None:
            madvise_setter()(previous)
