"""COLMAP's C++ pipelines run in a worker thread, so that the main thread stays in Python
and a signal interrupts the wait at once."""

from __future__ import annotations

import threading


def run_in_thread(function, *, tick=None) -> None:
    """Run ``function`` in a daemon worker thread and wait for it, calling ``tick`` every
    half second; its exception is re-raised here. The main thread stays in Python, so a
    signal interrupts the wait at once (COLMAP's C++ in the main thread would delay it to
    the end of the pipeline)."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            function()
        except BaseException as error:  # re-raised in the caller's thread
            errors.append(error)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(timeout=0.5)
        if tick is not None:
            tick()
    if errors:
        raise errors[0]


def run_with_progress(function, *, total: int, desc: str, unit: str,
                      progress: bool = True) -> None:
    """Run a pycolmap pipeline call in a worker thread under a bar that shows elapsed time.

    COLMAP's pipelines take no callback. The database they write is not polled for a row
    count: pycolmap links its own copy of SQLite, and a second copy in the same process
    (Python's sqlite3) opening and closing the file while pycolmap writes it releases
    pycolmap's POSIX locks and can reset the shared WAL index under it (SQLite, "How To
    Corrupt An SQLite Database File", 2.2.1); measured here as a SIGBUS inside pycolmap's
    geometric verification.
    """
    from tqdm.auto import tqdm

    bar = tqdm(total=None, desc=f"{desc} ({total} {unit})", disable=not progress, leave=False,
               bar_format="{desc}: {elapsed}")
    try:
        run_in_thread(function, tick=bar.refresh)
    finally:
        bar.close()
