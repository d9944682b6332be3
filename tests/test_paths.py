"""Databases and workspaces whose names hold characters SQLite URIs give a meaning to."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys

import pytest

from _helpers import copy_database, exact_options, read_raw_pairs, sha256
from colmap_multimatch import DatabaseNotEmptyError, match_database
from colmap_multimatch.database import sqlite_uri

#: File names that a URI built by hand would misread: a fragment, an escape, a query,
#: spaces, non-ASCII, a name near the file system's 255-byte limit.
NAMES = ["scene#1.db", "q%41.db", "what?mode=ro&x.db", "a b ü 漢字.db", "x" * 240 + ".db"]


@pytest.mark.parametrize("name", NAMES)
def test_sqlite_uri_names_the_file_itself(tmp_path, name):
    path = tmp_path / name
    connection = sqlite3.connect(sqlite_uri(path), uri=True)
    connection.execute("CREATE TABLE t (x)")
    connection.close()
    assert os.listdir(tmp_path) == [name]
    connection = sqlite3.connect(sqlite_uri(path, mode="ro"), uri=True)
    try:
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            connection.execute("INSERT INTO t VALUES (1)")
    finally:
        connection.close()


@pytest.mark.parametrize("name", NAMES[:4])
def test_match_database_with_such_a_name_and_folder(synthetic, tmp_path, name):
    folder = tmp_path / "folder #2 %41"
    folder.mkdir()
    path = copy_database(synthetic.database_path, folder / name)
    summary = match_database(path, exact_options())
    assert summary.num_verified_pairs > 0
    assert sorted(os.listdir(folder)) == [name]  # nothing beside it (no "scene", no "qA.db")
    before = sha256(path)
    with pytest.raises(DatabaseNotEmptyError, match="--overwrite"):
        match_database(path, exact_options())
    assert sha256(path) == before and sorted(os.listdir(folder)) == [name]
    assert read_raw_pairs(path)  # the matches are in the file named, not another one


def test_the_command_line_with_such_a_name(synthetic, tmp_path):
    path = copy_database(synthetic.database_path, tmp_path / "q%41 #ü.db")
    result = subprocess.run([sys.executable, "-m", "colmap_multimatch", "matcher",
                             "--database_path", str(path), "--no_progress",
                             "--Neighbors.backend", "exact"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "verified pairs" in result.stdout
    assert sorted(os.listdir(tmp_path)) == sorted([path.name, "synthetic.db"])
    assert read_raw_pairs(path)
