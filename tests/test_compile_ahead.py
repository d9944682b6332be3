"""Guided matching's kernel compiled ahead in a second process on a first run
(colmap_multimatch._compile_ahead): the second process compiles the very signature the
matcher calls, fills numba's cache with it, and starts only where the cache lacks it."""

from __future__ import annotations

import os
import subprocess
import sys

import numba

from _helpers import make_synthetic_database, options
from colmap_multimatch import _compile_ahead, guided, match_database


def _recording_guided_batch(monkeypatch) -> list[tuple]:
    """Replace guided._guided_batch by a wrapper that records numba's types of each call's
    arguments and calls the kernel."""
    kernel = guided._guided_batch
    calls: list[tuple] = []

    def recorded(*args):
        calls.append(tuple(numba.typeof(a) for a in args))
        return kernel(*args)

    monkeypatch.setattr(guided, "_guided_batch", recorded)
    return calls


def test_the_tiny_problem_calls_the_kernel_with_the_matchers_argument_types(tmp_path,
                                                                             monkeypatch):
    """What the second process compiles is what the matcher loads: the same numba types,
    argument by argument (another type would compile another signature, and the head start
    would be lost)."""
    calls = _recording_guided_batch(monkeypatch)
    match_database(make_synthetic_database(tmp_path / "db.db").database_path, options())
    assert calls, "the run did no guided matching"
    pipeline = set(calls)
    assert len(pipeline) == 1
    calls.clear()
    a, b, _ = guided.guided_matches(**_compile_ahead.tiny_guided_problem())
    assert calls and set(calls) == pipeline
    assert a.size == b.size


_CHILD = """
import os, sys
from colmap_multimatch import _compile_ahead, guided
os.chdir(sys.argv[1])  # a folder with another colmap_multimatch: not the one to compile
stopped = _compile_ahead.start()
stopped.stop()  # at once: still importing, nothing compiled
print(stopped.process.returncode, _compile_ahead.numba_cache_cold([guided._guided_batch]))
ahead = _compile_ahead.start()
ahead.wait()
print(ahead.process.returncode, _compile_ahead.numba_cache_cold([guided._guided_batch]),
      _compile_ahead.start() is None)
"""


def test_the_second_process_fills_numbas_cache_and_starts_only_where_it_is_cold(tmp_path):
    """In an empty NUMBA_CACHE_DIR: a second process stopped at once is reaped and leaves the
    kernel cold; one waited for exits 0 with the kernel cached, and no third one starts. The
    matcher's working directory holds another copy of the package (as where a checkout is
    installed with `pip install .` and run from): the second process compiles the matcher's."""
    decoy = tmp_path / "checkout" / "colmap_multimatch"
    decoy.mkdir(parents=True)
    (decoy / "__init__.py").write_text("raise SystemExit(7)\n")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    child = subprocess.run([sys.executable, "-c", _CHILD, str(decoy.parent)], env=env,
                           capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert child.returncode == 0, child.stderr[-3000:]
    assert child.stdout.split() == [str(-15), "True", "0", "False", "True"]


def test_the_matcher_starts_it_only_where_the_options_allow(tmp_path, monkeypatch):
    """compile_ahead off, or guided matching off: no second process is asked for; on, one is
    asked for."""
    asked: list[bool] = []

    def start():
        asked.append(True)
        return None

    monkeypatch.setattr(_compile_ahead, "start", start)
    from colmap_multimatch import GeometryOptions

    for i, (opts, expected) in enumerate([
            (options(compile_ahead=False), 0),
            (options(geometry=GeometryOptions(guided_matching=False)), 0),
            (options(), 1)]):
        asked.clear()
        match_database(make_synthetic_database(tmp_path / f"{i}.db").database_path, opts)
        assert len(asked) == expected, opts
