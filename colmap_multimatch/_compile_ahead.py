"""On a first run, guided matching's kernels compiled in a second process.

numba compiles each kernel the first time a process calls it (and caches the machine code for
later runs), on one core, under a lock that lets one thread of a process compile at a time.
On a fresh install that is most of the first run, and guided matching's kernel
(:func:`colmap_multimatch.guided.match_guided_batch`, with the band search it inlines) is the
largest part of it, compiled last. So where numba's cache has no code for
that kernel, :func:`start` launches a second Python process (this module's :func:`main`,
imported from this very package's folder): it calls
:func:`colmap_multimatch.guided.match_guided` on a two-image problem of the very argument
types the matcher passes (SIFT as stored: uint8 rows), which compiles the kernel into the
shared cache while the matcher compiles and runs the stages before guided matching on the
other core. Before guided matching the matcher waits for it (:meth:`CompileAhead.wait`), and
numba then loads the kernel from the cache instead of compiling it. The kernel compiles once
per type of descriptor rows: uint8 (SIFT as stored) and float32 (learned descriptors such as
ALIKED), so a first ALIKED run after SIFT runs gets the head start too.

The second process is only a head start: if it fails, the matcher compiles the kernel
itself, as without it. It writes
nothing but numba's cache, it ends with the matcher (:meth:`CompileAhead.stop`, and on Linux
when the matcher's process dies), and Ctrl-C reaches it with the rest of the process group.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time

import numba

logger = logging.getLogger(__name__)

#: Longest wait for the second process before guided matching (it takes 15 to 25 s here);
#: past it the matcher stops it and compiles the kernel itself.
_MAX_WAIT_SECONDS = 300.0


#: The types of descriptor rows the matcher's kernels are called with.
ROW_DTYPES = ("uint8", "float32")


def _check_rows(rows_dtype: str) -> None:
    if rows_dtype not in ROW_DTYPES:
        raise ValueError(f"rows_dtype must be one of {ROW_DTYPES}, not {rows_dtype!r}")


def _takes_rows(signature, rows_dtype) -> bool:
    """Whether a compiled signature (a tuple of numba types) takes 2-D rows of the dtype."""
    return any(isinstance(kind, numba.types.Array) and kind.ndim == 2
               and str(kind.dtype) == rows_dtype for kind in signature)


def is_numba_cache_cold(kernels, rows_dtype: str | None = None) -> bool:
    """Whether numba's cache holds machine code for none of ``kernels`` (numba dispatchers
    with ``cache=True``) for their current source: a fresh install, or changed sources, where
    the first calls compile (the README gives the first run's time). With ``rows_dtype``
    ("uint8", "float32"), for none that takes descriptor rows of that type: a first run on
    learned descriptors after SIFT runs compiles the kernels that take the rows again.
    False where numba's cache cannot be read this way (nothing to warn about then)."""
    try:
        for kernel in kernels:
            signatures = [key[0] for key in kernel._cache._cache_file._load_index()]
            if any(rows_dtype is None or _takes_rows(signature, rows_dtype)
                   for signature in signatures):
                return False
        return True
    except Exception:  # numba's private cache API moved: say nothing rather than fail
        return False


def make_tiny_guided_problem(rows_dtype: str = "uint8") -> dict:
    """Arguments of :func:`colmap_multimatch.guided.match_guided` for two images of eight
    features each, typed as the matcher types them (points float64; uint8 rows with float32
    norms as :class:`~colmap_multimatch.features.UnitRows`, SIFT as stored, or with
    ``rows_dtype`` "float32" an array of float32 unit rows, a learned descriptor's; int64
    offsets, bool queries, int32 k-NN lists, a
    :class:`~colmap_multimatch.geometry.PairGeometry`)."""
    import numpy as np

    from .features import UnitRows
    from .geometry import PairGeometry
    from .neighbors import choose_index_dtype

    rng = np.random.default_rng(0)
    count = 16
    raw = rng.integers(0, 64, (count, 128)).astype(np.uint8)
    norms = np.linalg.norm(raw.astype(np.float32), axis=1, keepdims=True)
    skew = np.array([[0.0, -1.0, 0.5], [1.0, 0.0, -0.25], [-0.5, 0.25, 0.0]])
    geometry = PairGeometry(num_images=2, keys=np.array([1], np.int64),
                            fundamentals=skew[None].copy(), num_inliers=np.array([16], np.int64))
    neighbors = np.full((count, 4), -1, choose_index_dtype(count))
    _check_rows(rows_dtype)
    descriptors = UnitRows(raw, norms) if rows_dtype == "uint8" else (raw / norms).astype(
        np.float32)
    return dict(points=rng.uniform(0.0, 100.0, (count, 2)), descriptors=descriptors,
                offsets=np.array([0, 8, 16], np.int64), queries=np.ones(count, bool),
                geometry=geometry, max_error=4.0, max_ratio=0.8, neighbors=neighbors,
                max_listed=0, min_listed=-1, listed_on_band=True)


class CompileAhead:
    """The second process (see the module's docstring)."""

    def __init__(self, process: subprocess.Popen) -> None:
        self.process = process

    def wait(self) -> None:
        """Until the second process has ended (its kernel is then in numba's cache, or it
        failed and the caller compiles it), at most ``_MAX_WAIT_SECONDS``; a signal
        checkpoint every quarter second (the matcher defers signals around its stages)."""
        from . import _signals

        start = time.perf_counter()
        while self.process.poll() is None and time.perf_counter() - start < _MAX_WAIT_SECONDS:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=0.25)
            _signals.checkpoint()
        waited = time.perf_counter() - start
        self.stop()
        if self.process.returncode == 0:
            logger.info("guided matching's kernel compiled ahead (waited %.1f s for it)", waited)
        else:
            logger.info("guided matching's kernel not compiled ahead (status %s after %.1f s): "
                        "compiling it here", self.process.returncode, waited)

    def stop(self) -> None:
        """End the second process if it still runs, and reap it."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self.process.returncode not in (0, -signal.SIGTERM):
            logger.debug("compiling ahead ended with %s", self.process.returncode)


def start(rows_dtype: str = "uint8") -> CompileAhead | None:
    """Launch the second process where numba's cache holds no code for guided matching's
    kernel on descriptor rows of ``rows_dtype``; None where it does (or the process cannot
    start)."""
    from . import guided

    _check_rows(rows_dtype)
    if not is_numba_cache_cold(guided.KERNELS, rows_dtype):
        return None
    # This very package, first on the child's path: numba caches per source file, and the
    # working directory (first on the path of `python -m` or `-c`) may hold another copy
    # (a checkout installed with `pip install .`, run from the checkout).
    package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    source = guided.match_guided_batch.py_func.__code__.co_filename
    code = ("import sys; sys.path.insert(0, sys.argv[1]); "
            "from colmap_multimatch._compile_ahead import main; main(*sys.argv[2:])")
    try:
        process = subprocess.Popen([sys.executable, "-c", code, package_root, source,
                                    rows_dtype],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
    except OSError as error:
        logger.debug("compiling ahead not started: %s", error)
        return None
    return CompileAhead(process)


def _end_with_parent() -> None:
    """On Linux, SIGTERM when the process that started this one dies (however it dies)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except Exception:  # not Linux: the process ends when its compile does
        pass


def main(source: str | None = None, rows_dtype: str = "uint8") -> None:
    """Compile guided matching's kernel on descriptor rows of ``rows_dtype`` into numba's
    cache. ``source``: the file the matcher's kernel comes from; another copy of the package
    here (exit status 3) would fill another cache entry, so nothing is compiled then."""
    _end_with_parent()
    from . import guided

    if source is not None and guided.match_guided_batch.py_func.__code__.co_filename != source:
        sys.exit(3)
    guided.match_guided(**make_tiny_guided_problem(rows_dtype))



def list_method_kernels(method) -> list:
    """The numba kernels every run of ``method`` calls (geometry's with the epipolar gate):
    each module lists its own in ``KERNELS``."""
    from . import geometry, union_find, verification
    from .game import dynamics
    from .options import Method

    own = dynamics.KERNELS if method == Method.GAME else union_find.KERNELS
    return [*own, *geometry.KERNELS, *verification.KERNELS]


def find_descriptor_rows_dtype(features) -> str | None:
    """The type of descriptor rows guided matching's kernel gets from a FeatureSet:
    "uint8" for SIFT as stored, "float32" for unit rows (learned descriptors); None for any
    other (its kernel compiles as it is called)."""
    import numpy as np

    raw = getattr(features.descriptors, "raw", None)
    dtype = str(np.dtype(raw.dtype if raw is not None else features.descriptors.dtype))
    return dtype if dtype in ROW_DTYPES else None


#: How the first-run warning names the descriptor rows.
ROW_KINDS = {"uint8": "SIFT (uint8)", "float32": "float32 (learned)"}


def runs_guided_matching(options) -> bool:
    """Whether a run with these MultiMatchOptions calls guided matching's kernel."""
    effective = options.effective()
    return effective.geometry.epipolar_gate and effective.guided.enabled


def are_kernels_cold(options, rows: str | None) -> bool:
    """Whether this run compiles kernels: the method's (cold after an install), or guided
    matching's for descriptor rows of type ``rows`` (:func:`find_descriptor_rows_dtype`; cold
    also for a first ALIKED run after SIFT's)."""
    from . import guided

    return is_numba_cache_cold(list_method_kernels(options.method)) or (
        runs_guided_matching(options) and rows is not None
        and is_numba_cache_cold(guided.KERNELS, rows))


def should_compile_ahead(options, rows: str | None, client) -> bool:
    """Whether the run may compile guided matching's kernel in a second process: in this
    process (on Dask the workers compile), with guided matching on, over descriptor rows of
    a type it compiles for (``rows``, :func:`find_descriptor_rows_dtype`)."""
    return bool(options.compile_ahead and client is None and runs_guided_matching(options)
                and rows is not None)


if __name__ == "__main__":
    main()
