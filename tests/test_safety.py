"""The user's database and workspace under kills, other programs' locks, a full disk and odd
input (issue 10). Real databases, real processes, real signals."""

from __future__ import annotations

import errno
import importlib.util
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import colmap_multimatch.database as cdb
from _helpers import (
    REPO,
    SAMPLE_SCENE,
    as_sets,
    exact_options,
    options,
    read_raw_pairs,
    read_table_dump,
    sha256,
    staged_leftovers,
)
from colmap_multimatch import DatabaseNotEmptyError, match_database
from colmap_multimatch.cli import main
from colmap_multimatch.reconstruct import NoModelError, reconstruct


def _integrity(path: Path) -> str:
    connection = sqlite3.connect(cdb.sqlite_uri(path, mode="ro"), uri=True)
    try:
        return connection.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        connection.close()


# --------------------------------------------------------------------------- kills


def test_fault_injection_short_form(tmp_path):
    """The CI form of scripts/fault_injection.py: six kills (SIGKILL, SIGTERM, SIGINT on
    the matcher and on reconstruct, at random moments); every check of every round holds.
    Its --work_dir need not exist yet."""
    spec = importlib.util.spec_from_file_location("fault_injection",
                                                  REPO / "scripts" / "fault_injection.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    output = tmp_path / "faults.json"
    status = module.main(["--kills", "6", "--seed", "1", "--work_dir", str(tmp_path / "new"),
                          "--output", str(output)])
    rounds = json.loads(output.read_text())["rounds"]
    assert len(rounds) == 6
    assert [r["failures"] for r in rounds if r["failures"]] == []
    assert status == 0
    assert {r["signal"] for r in rounds} == {"SIGKILL", "SIGTERM", "SIGINT"}


def _start_matcher(path: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "colmap_multimatch", "--log_level", "info", "matcher",
         "--database_path", str(path), "--no_progress", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_stage(child: subprocess.Popen, stage: str, timeout: float = 120) -> list[str]:
    """Read the child's log until it reports ``stage``; the lines read. Fails where the log
    ends or the timeout passes first (a renamed stage must not make the test vacuous)."""
    lines = []
    deadline = time.monotonic() + timeout
    for line in child.stderr:
        lines.append(line)
        if f"stage: {stage}" in line:
            return lines
        if time.monotonic() > deadline:
            break
    pytest.fail(f"the child never reported 'stage: {stage}':\n{''.join(lines)[-2000:]}")


@pytest.fixture
def slow_db(tmp_path):
    """A synthetic collection whose verification lasts a few seconds (about 250 pairs), so
    that a signal sent on its log line lands inside it even on a loaded machine."""
    from colmap_multimatch.synthetic import synthesize_collection

    return synthesize_collection(tmp_path / "slow" / "database.db", num_images=40,
                                 features_per_image=3000, images_per_scene=20,
                                 views_per_point=10, seed=5).database_path


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_verification_cleans_up_and_exits_128_plus_n(slow_db, signum):
    box_db = slow_db
    before = sha256(box_db)
    child = _start_matcher(box_db)
    lines = _wait_for_stage(child, "verification")
    assert any("stage: verification" in line for line in lines)
    assert staged_leftovers(box_db.parent)  # the run's staged copy and lock exist now
    child.send_signal(signum)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 128 + signum, err
    assert "interrupted" in err and "Traceback" not in err
    assert sha256(box_db) == before
    assert staged_leftovers(box_db.parent) == []


def test_a_killed_runs_leftovers_are_removed_by_the_next_run(box_db):
    child = _start_matcher(box_db)
    _wait_for_stage(child, "make_tracks")
    child.kill()
    child.communicate(timeout=60)
    left = staged_leftovers(box_db.parent)
    assert any(name.endswith(".tmp") for name in left), left  # SIGKILL cleans nothing
    assert _integrity(box_db) == "ok"
    match_database(box_db, options())
    assert staged_leftovers(box_db.parent) == []
    assert read_raw_pairs(box_db)


# --------------------------------------------------------------------------- other programs

_HOLDER = textwrap.dedent("""
    import sqlite3, sys, time
    path, mode, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    connection = sqlite3.connect(path, isolation_level=None)
    connection.execute(f"PRAGMA journal_mode = {mode}")
    if sys.argv[4] == "write":
        connection.execute("BEGIN IMMEDIATE")
        connection.execute("INSERT INTO cameras (model, width, height, params, "
                           "prior_focal_length) VALUES (1, 640, 480, zeroblob(32), 0)")
    else:
        connection.execute("BEGIN")
        connection.execute("SELECT COUNT(*) FROM images").fetchone()
    print("holding", flush=True)
    time.sleep(seconds)
    connection.execute("COMMIT")
    connection.close()
    print("done", flush=True)
""")


def _hold(path: Path, mode: str, seconds: float, kind: str) -> subprocess.Popen:
    child = subprocess.Popen([sys.executable, "-c", _HOLDER, str(path), mode, str(seconds), kind],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "holding"
    return child


def _cameras(path: Path) -> int:
    return read_table_dump(path)["cameras"].__len__()


@pytest.mark.parametrize("mode", ["wal", "delete"])
def test_a_write_transaction_that_commits_after_our_run_keeps_both_writes(synthetic, mode):
    path = synthetic.database_path
    cameras = _cameras(path)
    holder = _hold(path, mode, 4.0, "write")
    start = time.monotonic()
    summary = match_database(path, exact_options(busy_timeout=60))
    waited = time.monotonic() - start
    holder.communicate(timeout=60)
    assert holder.returncode == 0
    assert waited >= 3.0  # our commit waited for the other program's
    assert _cameras(path) == cameras + 1  # its write is there
    assert len(read_raw_pairs(path)) == summary.num_pairs_written > 0  # and ours
    assert _integrity(path) == "ok"
    assert staged_leftovers(path.parent) == []


@pytest.mark.parametrize("mode", ["wal", "delete"])
def test_a_lock_held_past_the_busy_timeout_is_a_clear_refusal(synthetic, mode):
    path = synthetic.database_path
    cameras = _cameras(path)
    holder = _hold(path, mode, 8.0, "write")
    with pytest.raises(cdb.DatabaseBusyError, match="locked by another program"):
        match_database(path, exact_options(busy_timeout=0.5))
    holder.communicate(timeout=60)
    assert holder.returncode == 0
    assert _cameras(path) == cameras + 1  # the other program's write is intact
    assert read_raw_pairs(path) == {}  # ours is not there, half or whole
    assert _integrity(path) == "ok"
    assert staged_leftovers(path.parent) == []


def test_a_wal_reader_holding_a_snapshot_does_not_stop_the_run(synthetic):
    path = synthetic.database_path
    reader = _hold(path, "wal", 3.0, "read")
    summary = match_database(path, exact_options())
    reader.communicate(timeout=60)
    assert reader.returncode == 0
    assert len(read_raw_pairs(path)) == summary.num_pairs_written > 0
    assert _integrity(path) == "ok"


def test_a_second_run_on_the_same_database_refuses_at_once(synthetic):
    path = synthetic.database_path
    before = sha256(path)
    with cdb.RunLock(path):
        with pytest.raises(cdb.DatabaseBusyError, match=f"process {os.getpid()}"):
            match_database(path, exact_options())
    assert sha256(path) == before
    match_database(path, exact_options())  # free again
    assert staged_leftovers(path.parent) == []


def test_matches_written_by_another_program_meanwhile_are_not_replaced(synthetic, monkeypatch):
    path = synthetic.database_path
    original = cdb.write_matches

    def and_meanwhile(*args, **kwargs):  # another program fills the database during our run
        other = sqlite3.connect(str(path))
        other.execute("INSERT INTO matches (pair_id, rows, cols, data) VALUES (?, 0, 2, NULL)",
                      (2147483649,))
        other.commit()
        other.close()
        return original(*args, **kwargs)

    monkeypatch.setattr(cdb, "write_matches", and_meanwhile)
    with pytest.raises(DatabaseNotEmptyError, match="while this run was matching"):
        match_database(path, exact_options())
    assert list(read_table_dump(path)["matches"]) == [(2147483649, 0, 2, None)]
    assert staged_leftovers(path.parent) == []


def test_images_changed_meanwhile_are_refused(synthetic, monkeypatch):
    path = synthetic.database_path
    original = cdb.write_matches

    def and_meanwhile(*args, **kwargs):
        other = sqlite3.connect(str(path))
        other.execute("UPDATE images SET name = 'renamed.png' WHERE image_id = 1")
        other.commit()
        other.close()
        return original(*args, **kwargs)

    monkeypatch.setattr(cdb, "write_matches", and_meanwhile)
    with pytest.raises(cdb.DatabaseChangedError, match="changed the images"):
        match_database(path, exact_options())
    assert read_raw_pairs(path) == {}
    assert "renamed.png" in cdb.read_image_names(path)


def test_a_failure_inside_the_commit_rolls_everything_back(synthetic, monkeypatch):
    path = synthetic.database_path
    match_database(path, exact_options(skip_geometric_verification=True, min_track_length=3))
    before, before_sha = read_table_dump(path), sha256(path)
    # The third table fails after the first two were replaced inside the transaction.
    monkeypatch.setattr(cdb.staging, "WRITTEN_TABLES",
                        ("matches", "two_view_geometries", "nothing"))
    with pytest.raises(sqlite3.OperationalError):
        match_database(path, exact_options(overwrite=True))
    assert read_table_dump(path) == before
    assert sha256(path) == before_sha
    assert staged_leftovers(path.parent) == []


def test_the_file_is_never_swapped(synthetic):
    """Hard links, the inode and the permissions other programs rely on stay."""
    path = synthetic.database_path
    os.chmod(path, 0o640)
    link = path.with_name("link.db")
    os.link(path, link)
    inode = path.stat().st_ino
    match_database(path, exact_options())
    assert path.stat().st_ino == inode
    assert (path.stat().st_mode & 0o777) == 0o640
    assert read_raw_pairs(path)
    assert as_sets(read_raw_pairs(link)) == as_sets(read_raw_pairs(path))


# --------------------------------------------------------------------------- disk full


@pytest.fixture
def small_disk(tmp_path):
    """A 6 MiB tmpfs (where the machine lets us mount one)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mount)],
                          capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _fill(folder: Path, leave_bytes: int) -> None:
    free = shutil.disk_usage(folder).free
    with open(folder / "filler", "wb") as f:
        f.write(b"\0" * max(free - leave_bytes, 0))


@pytest.mark.parametrize("leave", [100_000, 1_500_000], ids=["no-room-to-stage",
                                                            "no-room-for-matches"])
def test_a_full_disk_is_a_one_line_error_and_changes_nothing(box_db, small_disk, capsys, leave):
    path = small_disk / "database.db"
    shutil.copyfile(box_db, path)
    _fill(small_disk, leave)
    before = sha256(path)
    code = main(["matcher", "--database_path", str(path), "--no_progress"])
    err = capsys.readouterr().err
    assert code == 1
    assert len(err.strip().splitlines()) == 1 and "space" in err, err
    what = "staged copy" if leave < path.stat().st_size else "writing the matches"
    assert what in err, err
    assert sha256(path) == before
    assert sorted(p.name for p in small_disk.iterdir()) == ["database.db", "filler"]


def test_a_full_disk_at_the_commit_rolls_back(box_db, small_disk, monkeypatch):
    """The pre-flight estimate passed, but the disk fills before the commit: SQLite's
    rollback keeps the old rows."""
    path = small_disk / "database.db"
    shutil.copyfile(box_db, path)
    before = sha256(path)
    commit = cdb.StagedDatabase.commit

    def fill_then_commit(self, **kwargs):
        _fill(small_disk, 0)
        return commit(self, **kwargs)

    monkeypatch.setattr(cdb.StagedDatabase, "commit", fill_then_commit)
    with pytest.raises(OSError) as info:
        match_database(path, options())
    assert info.value.errno == errno.ENOSPC
    assert sha256(path) == before
    assert _integrity(path) == "ok"


# --------------------------------------------------------------------------- odd input


def test_bad_verification_options_are_refused_before_any_work(box_db, capsys):
    before = sha256(box_db)
    start = time.perf_counter()
    code = main(["matcher", "--database_path", str(box_db), "--no_progress",
                 "--TwoViewGeometry.max_error", "-1"])
    err = capsys.readouterr().err
    assert code == 1 and "max_error" in err and len(err.strip().splitlines()) == 1
    assert time.perf_counter() - start < 5  # before the matching, not after it
    assert sha256(box_db) == before


def test_images_without_a_camera_are_refused(synthetic):
    path = synthetic.database_path
    other = sqlite3.connect(str(path))
    other.execute("UPDATE images SET camera_id = 999 WHERE image_id = 1")
    other.commit()
    other.close()
    with pytest.raises(ValueError, match="camera is missing"):
        match_database(path, exact_options())


@pytest.mark.parametrize("argv, expected", [
    (["matcher", "--database_path", "{tmp}", "--no_progress"], "directory"),
    (["matcher", "--database_path", "{file}", "--no_progress", "--random_seed", "99999999999"],
     "random_seed"),
    (["reconstruct", "--image_path", "{scene}", "--workspace_path", "{file}"], "is a file"),
    (["reconstruct", "--image_path", "{file}", "--workspace_path", "{tmp}/ws"], "is a file"),
])
def test_every_failure_is_one_line_without_a_traceback(tmp_path, capsys, argv, expected):
    (tmp_path / "a_file").write_text("not a folder, not a database")
    values = {"tmp": str(tmp_path), "file": str(tmp_path / "a_file"),
              "scene": str(SAMPLE_SCENE / "images")}
    code = main([a.format(**values) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert expected in err


def test_ctrl_c_while_compare_starts_never_completes_the_run(tmp_path):
    """An interrupt while open3d loads used to become a swallowed ImportError."""
    workspace = tmp_path / "ws"
    child = subprocess.Popen(
        [sys.executable, "-m", "colmap_multimatch", "compare", "--image_path",
         str(SAMPLE_SCENE / "images"), "--workspace_path", str(workspace), "--no_progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.4)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=120)
    assert child.returncode in (130, -signal.SIGINT), err
    assert not (workspace / "report.json").exists()


# --------------------------------------------------------------------------- reconstruct


@pytest.fixture
def built_workspace(box_scene, tmp_path):
    images = shutil.copytree(box_scene / "images", tmp_path / "images")
    workspace = tmp_path / "workspace"
    report = reconstruct(images, workspace, options=options())
    assert report.models[0]["num_registered_images"] == 10
    return images, workspace


def _workspace_files(workspace: Path) -> dict[str, bytes]:
    return {str(p.relative_to(workspace)): p.read_bytes()
            for p in sorted(workspace.rglob("*")) if p.is_file()}


def test_a_failed_mapping_keeps_the_previous_model_and_report(built_workspace, monkeypatch):
    import colmap_multimatch.mapping as mapping

    images, workspace = built_workspace
    before = {k: v for k, v in _workspace_files(workspace).items() if not k.startswith("database")}

    def failing(*args, **kwargs):
        raise RuntimeError("the mapper failed")

    monkeypatch.setattr(mapping.pycolmap, "incremental_mapping", failing)
    with pytest.raises(RuntimeError, match="the mapper failed"):
        reconstruct(images, workspace, options=options(), redo=True)
    after = _workspace_files(workspace)
    for name in ("report.json", "sparse/0/points3D.bin", "sparse/0/images.bin"):
        assert after[name] == before[name]
    assert not [p.name for p in workspace.iterdir() if p.name.startswith(".")]


def test_no_model_keeps_the_previous_one_and_exits_1(built_workspace, monkeypatch, capsys):
    import colmap_multimatch.mapping as mapping

    images, workspace = built_workspace
    report_before = (workspace / "report.json").read_bytes()
    monkeypatch.setattr(mapping.pycolmap, "incremental_mapping", lambda *a, **k: {})
    with pytest.raises(NoModelError, match="previous model"):
        reconstruct(images, workspace, options=options(), redo=True)
    assert (workspace / "report.json").read_bytes() == report_before
    assert (workspace / "sparse" / "0" / "points3D.bin").exists()
    code = main(["reconstruct", "--image_path", str(images), "--workspace_path",
                 str(workspace), "--no_progress", "--redo"])
    assert code == 1 and "no model" in capsys.readouterr().err


def test_a_replaced_image_with_the_same_name_is_extracted_again(built_workspace):
    images, workspace = built_workspace
    names = sorted(p.name for p in images.iterdir())
    # Swap two images' content: same names, same set, other pixels.
    first, second = images / names[0], images / names[1]
    a, b = first.read_bytes(), second.read_bytes()
    first.write_bytes(b)
    second.write_bytes(a)
    report = reconstruct(images, workspace, options=options())
    assert "features" not in report.reused
    assert "changed content" in report.redone["features"]
    assert report.models[0]["num_registered_images"] == 10
    again = reconstruct(images, workspace, options=options())
    assert again.reused == ["features", "matches"]


def test_matches_made_with_other_options_are_made_again(built_workspace):
    images, workspace = built_workspace
    report = reconstruct(images, workspace, options=options(min_track_length=3))
    assert report.reused == ["features"]
    assert "min_track_length" in report.redone["matches"]
    recorded = json.loads((workspace / "report.json").read_text())
    assert recorded["options"]["matcher"]["min_track_length"] == 3
    assert json.loads((workspace / "state.json").read_text())["matches"]["options"][
        "matcher"]["min_track_length"] == 3


def test_two_reconstructs_on_one_workspace(built_workspace):
    from colmap_multimatch import workspace as ws

    images, workspace = built_workspace
    with ws.open_workspace(workspace):
        with pytest.raises(cdb.DatabaseBusyError, match="another colmap-multimatch run"):
            reconstruct(images, workspace, options=options())


def test_a_kill_between_the_two_renames_of_the_swap_is_mended(built_workspace):
    images, workspace = built_workspace
    points = (workspace / "sparse" / "0" / "points3D.bin").read_bytes()
    os.replace(workspace / "sparse", workspace / ".sparse.previous")  # as a kill leaves it
    report = reconstruct(images, workspace, options=options())
    assert report.reused == ["features", "matches"]
    assert (workspace / "sparse" / "0" / "points3D.bin").exists()
    assert not (workspace / ".sparse.previous").exists()
    assert len(points) > 0


@pytest.mark.parametrize("sql", [
    "UPDATE keypoints SET data = substr(data, 1, 100) WHERE image_id = 1",
    "UPDATE descriptors SET data = substr(data, 1, 100) WHERE image_id = 2",
    "UPDATE cameras SET params = substr(params, 1, 8)",
], ids=["short-keypoints", "short-descriptors", "short-camera-params"])
def test_a_malformed_database_is_a_one_line_error(box_db, capsys, sql):
    other = sqlite3.connect(str(box_db))
    other.execute(sql)
    other.commit()
    other.close()
    before = sha256(box_db)
    code = main(["matcher", "--database_path", str(box_db), "--no_progress"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "malformed" in err and len(err.splitlines()) == 1, err
    assert sha256(box_db) == before
    assert staged_leftovers(box_db.parent) == []


def test_mixed_image_sizes_say_so(box_scene, tmp_path):
    from PIL import Image

    images = shutil.copytree(box_scene / "images", tmp_path / "images")
    first = sorted(images.iterdir())[0]
    with Image.open(first) as image:
        image.resize((image.width // 2, image.height // 2)).save(first)
    with pytest.raises(ValueError, match="single_camera 0"):
        reconstruct(images, tmp_path / "ws", options=options())


_RMTREE_PROBE = r"""
import os, signal, shutil, sys
from pathlib import Path
from colmap_multimatch import _signals

tree = Path(sys.argv[1])
(tree / "a" / "b").mkdir(parents=True)
for folder in (tree, tree / "a", tree / "a" / "b"):
    (folder / "f.txt").write_text("x")
remove = _signals.rmtree if sys.argv[2] == "ours" else shutil.rmtree
real_close, fired = os.close, []


def close_then_signal(fd):  # a SIGTERM the instant a folder's descriptor is closed
    real_close(fd)
    if not fired:
        fired.append(fd)
        signal.raise_signal(signal.SIGTERM)


_signals.install()
os.close = close_then_signal
try:
    remove(tree)
    outcome = "finished"
except KeyboardInterrupt:
    outcome = "KeyboardInterrupt"
except OSError as error:
    outcome = f"OSError_{error.errno}"
os.close = real_close
print(outcome, tree.exists(), bool(fired))
"""


def test_a_signal_inside_rmtree_is_an_interrupt_after_it_not_a_bad_descriptor(tmp_path):
    """shutil.rmtree closes a folder's descriptor, then sets the flag its ``finally`` reads:
    a KeyboardInterrupt in between closes it twice, and EBADF replaces the interrupt (how
    ``reconstruct`` once exited 1, "Bad file descriptor", after a SIGTERM at its swap).
    _signals.rmtree defers the signal to its end: the tree is gone, then the interrupt."""
    def probe(remover: str) -> list[str]:
        result = subprocess.run([sys.executable, "-c", _RMTREE_PROBE,
                                 str(tmp_path / remover), remover],
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        return result.stdout.split()

    plain = probe("shutil")
    if plain[0] != "OSError_9":
        pytest.skip(f"this Python's shutil.rmtree keeps the interrupt ({plain})")
    assert plain[1:] == ["True", "True"]  # the race hit: part of the tree is left
    assert probe("ours") == ["KeyboardInterrupt", "False", "True"]


def test_temporary_directories_are_removed_on_any_exit(tmp_path):
    """_signals.temporary_directory: TemporaryDirectory's behaviour, its removal by
    _signals.rmtree (the mapping's scratch, Dask's scratch, the verification probe)."""
    from colmap_multimatch import _signals

    with _signals.temporary_directory(dir=tmp_path, prefix=".scratch-") as folder:
        (Path(folder) / "a").mkdir()
        (Path(folder) / "a" / "f.txt").write_text("x")
        assert Path(folder).parent == tmp_path and Path(folder).name.startswith(".scratch-")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(KeyboardInterrupt):
        with _signals.temporary_directory(dir=tmp_path) as folder:
            (Path(folder) / "f.txt").write_text("x")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
