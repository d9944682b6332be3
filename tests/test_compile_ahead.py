"""Guided matching's kernel compiled ahead in a second process on a first run
(colmap_multimatch._compile_ahead): the second process compiles the very signature the
matcher calls, fills numba's cache with it, and starts only where the cache lacks it."""

from __future__ import annotations

import os
import subprocess
import sys

import numba
import pytest

from _helpers import as_learned_descriptors, make_synthetic_database, options
from colmap_multimatch import _compile_ahead, guided, match_database


def _recording_guided_batch(monkeypatch) -> list[tuple]:
    """Replace guided.match_guided_batch by a wrapper that records numba's types of each call's
    arguments and calls the kernel."""
    kernel = guided.match_guided_batch
    calls: list[tuple] = []

    def recorded(*args):
        calls.append(tuple(numba.typeof(a) for a in args))
        return kernel(*args)

    monkeypatch.setattr(guided, "match_guided_batch", recorded)
    return calls


@pytest.mark.parametrize("rows_dtype", ["uint8", "float32"])
def test_the_tiny_problem_calls_the_kernel_with_the_matchers_argument_types(tmp_path,
                                                                             monkeypatch,
                                                                             rows_dtype):
    """What the second process compiles is what the matcher loads: the same numba types,
    argument by argument (another type would compile another signature, and the head start
    would be lost), for SIFT's uint8 rows and for a learned descriptor's float32 rows; and
    the matcher asks for the second process with the type of its rows."""
    path = make_synthetic_database(tmp_path / "db.db").database_path
    if rows_dtype == "float32":
        as_learned_descriptors(path)
    calls = _recording_guided_batch(monkeypatch)
    asked: list[str] = []
    monkeypatch.setattr(_compile_ahead, "start", lambda rows: asked.append(rows))
    match_database(path, options())
    assert asked == [rows_dtype]
    assert calls, "the run did no guided matching"
    pipeline = set(calls)
    assert len(pipeline) == 1
    calls.clear()
    a, b, _ = guided.match_guided(**_compile_ahead.make_tiny_guided_problem(rows_dtype))
    assert calls and set(calls) == pipeline
    assert a.size == b.size
    other = "uint8" if rows_dtype == "float32" else "float32"
    calls.clear()
    guided.match_guided(**_compile_ahead.make_tiny_guided_problem(other))
    assert set(calls).isdisjoint(pipeline)


_CHILD = """
import os, sys
from colmap_multimatch import _compile_ahead, guided
os.chdir(sys.argv[1])  # a folder with another colmap_multimatch: not the one to compile
rows, other = sys.argv[2], sys.argv[3]
def cold(dtype=rows):
    return _compile_ahead.is_numba_cache_cold([guided.match_guided_batch], dtype)
stopped = _compile_ahead.start(rows)
stopped.stop()  # at once: still importing, nothing compiled
print(stopped.process.returncode, cold())
ahead = _compile_ahead.start(rows)
ahead.wait()
print(ahead.process.returncode, cold(), _compile_ahead.start(rows) is None, cold(other))
"""


@pytest.mark.parametrize("rows_dtype, other", [("uint8", "float32"), ("float32", "uint8")])
def test_the_second_process_fills_numbas_cache_and_starts_only_where_it_is_cold(tmp_path,
                                                                                rows_dtype,
                                                                                other):
    """In an empty NUMBA_CACHE_DIR: a second process stopped at once is reaped and leaves the
    kernel cold; one waited for exits 0 with the kernel cached for its type of rows (and
    only for it: the other type stays cold), and no third one starts. The matcher's working
    directory holds another copy of the package (as where a checkout is installed with `pip
    install .` and run from): the second process compiles the matcher's."""
    decoy = tmp_path / "checkout" / "colmap_multimatch"
    decoy.mkdir(parents=True)
    (decoy / "__init__.py").write_text("raise SystemExit(7)\n")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    child = subprocess.run([sys.executable, "-c", _CHILD, str(decoy.parent), rows_dtype, other],
                           env=env, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert child.returncode == 0, child.stderr[-3000:]
    assert child.stdout.split() == [str(-15), "True", "0", "False", "True", "True"]


def test_the_matcher_starts_it_only_where_the_options_allow(tmp_path, monkeypatch):
    """compile_ahead off, or guided matching off: no second process is asked for; on, one is
    asked for."""
    asked: list[bool] = []

    def start(rows):
        asked.append(True)
        return None

    monkeypatch.setattr(_compile_ahead, "start", start)
    from colmap_multimatch.options import GuidedMatchingOptions

    for i, (opts, expected) in enumerate([
            (options(compile_ahead=False), 0),
            (options(guided=GuidedMatchingOptions(enabled=False)), 0),
            (options(), 1)]):
        asked.clear()
        match_database(make_synthetic_database(tmp_path / f"{i}.db").database_path, opts)
        assert len(asked) == expected, opts
