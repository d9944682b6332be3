"""The heavy stages as Dask tasks (``dask.distributed``), or in this process.

:func:`connect` gives a ``distributed.Client`` (a local cluster of worker processes, or the
cluster a scheduler address names) or None; :func:`map_tasks` runs a pure function over a
sequence of argument tuples, on that client or here, and yields the results in order. The
stages that use it (``neighbors.build_ivf_graph``: one task per block of rows the quantiser
assigns to cells, then one per group of cells;
``geometry.estimate_pair_geometry`` and ``guided.match_guided``: one task per batch of
image pairs) compute exactly what they compute in-process, so the tracks do not depend on
where they ran.

What stays on this process: reading and writing the database, the tracks (QuickMatch's tree
is a union-find over the globally sorted edges; the game's selection reads the whole k-NN
graph), and COLMAP's own verification of the written pairs.
"""

from __future__ import annotations

import contextlib
import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator

from . import _pages, _signals
from ._deprecation import deprecated_aliases
from .options import DaskOptions

logger = logging.getLogger(__name__)


def _import_distributed():
    try:
        import distributed
    except ImportError as error:  # pragma: no cover - dask is in the test extra
        raise ValueError("the Dask options need dask.distributed: "
                         "pip install 'colmap-multimatch[dask]'") from error
    return distributed


@contextlib.contextmanager
def connect(options: DaskOptions | None):
    """A ``distributed.Client`` for ``options`` (None when Dask is off), closed on exit.

    ``num_workers`` starts a local cluster of that many single-threaded worker processes
    (each task's numba kernels and BLAS use the worker's cores) and stops it on exit;
    ``scheduler_address`` connects to a running cluster and leaves it running.
    """
    if options is None or not options.enabled:
        yield None
        return
    options.check()
    distributed = _import_distributed()
    if options.scheduler_address:
        try:
            client = distributed.Client(options.scheduler_address, timeout="30s")
        except OSError as error:
            raise ValueError(f"cannot reach the Dask scheduler at "
                             f"{options.scheduler_address!r} ({error}): start it "
                             "(dask scheduler) or check --Dask.scheduler_address") from error
        with client:
            yield client
        return
    # The workers' scratch space in a temporary folder of ours, removed on exit.
    with _signals.temporary_directory(prefix="colmap-multimatch-dask-") as scratch, \
            distributed.LocalCluster(n_workers=options.num_workers, threads_per_worker=1,
                                     processes=True, dashboard_address=":0",
                                     local_directory=scratch,
                                     silence_logs=logging.ERROR) as cluster, \
            distributed.Client(cluster) as client:
        client.run(_pages.use_base_pages)  # as the matcher's own process (_pages)
        logger.info("local Dask cluster: %d workers", options.num_workers)
        yield client


def count_workers(client) -> int:
    """Workers of the client's cluster (1 without a client)."""
    if client is None:
        return 1
    return max(1, len(client.scheduler_info().get("workers", {})))


def map_tasks(function: Callable, arguments: Iterable[tuple], client=None, *,
              window: int | None = None, threads: int = 1) -> Iterator:
    """``function(*args)`` for every tuple of ``arguments``, results in order.

    Without a client they run here: one by one, or with ``threads`` > 1 on a pool of that
    many threads (for a function that releases the GIL; at most ``window`` in flight,
    default twice the threads). With a client they are Dask tasks, at most ``window`` in
    flight (default: twice the workers). Either way the arguments are made and freed as the
    results come back rather than all held at once.
    """
    if client is None and threads <= 1:
        for args in arguments:
            yield function(*args)
            _signals.checkpoint()
        return
    if client is None:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads, thread_name_prefix="colmap-multimatch") as pool:
            yield from _windowed(lambda args: pool.submit(function, *args), arguments,
                                 window or 2 * threads)
        return
    import numpy as np

    def submit(args):
        # Arrays go as data of their own, not inside the task's description.
        args = [client.scatter(a, hash=False) if isinstance(a, np.ndarray) and a.nbytes
                > 2**16 else a for a in args]
        return client.submit(function, *args, pure=False)

    yield from _windowed(submit, arguments, window or 2 * count_workers(client))


def _windowed(submit: Callable, arguments: Iterable[tuple], window: int) -> Iterator:
    """The results of ``submit(args)``'s futures in order, at most ``window`` pending; those
    still pending are cancelled if the caller stops early (an error, a signal)."""
    pending: deque = deque()
    try:
        for args in arguments:
            pending.append(submit(args))
            if len(pending) >= window:
                yield pending.popleft().result()
                _signals.checkpoint()
        while pending:
            yield pending.popleft().result()
            _signals.checkpoint()
    finally:
        for future in pending:
            future.cancel()


__getattr__ = deprecated_aliases(globals())
