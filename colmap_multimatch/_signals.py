"""Signals as exceptions: SIGINT, SIGTERM and SIGHUP raise KeyboardInterrupt in the main
thread, so every ``finally`` and context manager runs (staged copies removed, locks
released, SQLite transactions rolled back) and the command exits 128 + the signal.

After the first signal, later ones are only recorded: a second Ctrl-C cannot cut the
clean-up short (SIGKILL still can; the next run then removes what was left).

Inside :func:`deferred` (the numba and OpenCV stages) a signal is only recorded and raised
at the next :func:`checkpoint` (progress callbacks, stage ends): a KeyboardInterrupt raised
while numba boxes a kernel's results corrupts the heap (measured: a SIGSEGV in about one in
twenty interrupts during matching).
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import tempfile

#: The signals received so far, in order (the first decides the exit status).
received_signals: list[int] = []
HANDLED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _record(signum, frame) -> None:
    received_signals.append(signum)


_state = {"deferring": 0, "raised": False}


def _interrupt(signum, frame) -> None:
    received_signals.append(signum)
    for other in HANDLED:
        signal.signal(other, _record)
    if not _state["deferring"]:
        _state["raised"] = True
        raise KeyboardInterrupt(signal.Signals(signum).name)


def checkpoint() -> None:
    """Raise the KeyboardInterrupt of a signal received while deferred (once)."""
    if received_signals and not _state["raised"]:
        _state["raised"] = True
        raise KeyboardInterrupt(signal.Signals(received_signals[0]).name)


@contextlib.contextmanager
def deferred():
    """Signals are recorded, and raised at a checkpoint or at the end of the block."""
    _state["deferring"] += 1
    try:
        yield
    finally:
        _state["deferring"] -= 1
    checkpoint()


def rmtree(path, ignore_errors: bool = False) -> None:
    """:func:`shutil.rmtree` with signals deferred to its end. Its fd-based walk closes each
    folder's descriptor and then sets a flag; a KeyboardInterrupt between the two makes its
    ``finally`` close the descriptor again, and the OSError (EBADF, "Bad file descriptor")
    replaces the interrupt (measured: ``reconstruct`` exiting 1 after a SIGTERM at its swap)."""
    with deferred():
        shutil.rmtree(path, ignore_errors=ignore_errors)


@contextlib.contextmanager
def temporary_directory(**kwargs):
    """:class:`tempfile.TemporaryDirectory` (same arguments) removed by :func:`rmtree`: its
    own clean-up is a plain ``shutil.rmtree``."""
    folder = tempfile.mkdtemp(**kwargs)
    try:
        yield folder
    finally:
        rmtree(folder, ignore_errors=True)


def install() -> None:
    """Route the signals to KeyboardInterrupt (main thread of the main interpreter only)."""
    for signum in HANDLED:
        signal.signal(signum, _interrupt)


def settle() -> None:
    """The work is done (or cleaned up): a later signal is only recorded, so that neither
    the exit status nor the output changes in the last milliseconds before the exit."""
    for signum in HANDLED:
        signal.signal(signum, _record)


def received() -> int | None:
    """The first signal received, or None."""
    return received_signals[0] if received_signals else None


def exit_status(default: int = 130) -> int:
    signum = received()
    return 128 + int(signum) if signum is not None else default


def checked(update):
    """A progress callback ``update(n)`` that is also a :func:`checkpoint`."""
    def call(n=1):
        update(n)
        checkpoint()
    return call
