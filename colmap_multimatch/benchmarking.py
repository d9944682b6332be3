"""What the benchmark scripts share: COLMAP's matchers and ours run as a user runs them
(child processes timed from start to exit, their peak memory), the mappers after them, the
shared scenes' features, and the figures the scripts report across scenes.

    features database -> match_copy (a matcher on a copy) -> map_copy (a mapper on it)
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pycolmap

from ._deprecation import deprecated_aliases
from .database import backup_database, read_image_ids_and_names, sqlite_uri
from .options import ExtractionOptions
from .reconstruct import IMAGE_EXTENSIONS, extract_features
from .vocab_tree import build_vocab_tree

SCENES = ["fountain-P11", "Herz-Jesus-P8", "templeSparseRing", "dinoSparseRing", "scan37"]
#: The scenes benchmark.py runs by default: SCENES and castle-P19's repeated windows.
BENCHMARK_SCENES = [*SCENES, "castle-P19"]


#: The exhaustive matcher as a user runs it, RANSAC seeded as ours is (random_seed 0).
_EXHAUSTIVE = ("import sys, pycolmap\n"
               "pycolmap.logging.minloglevel = 2\n"
               "options = pycolmap.TwoViewGeometryOptions()\n"
               "options.ransac.random_seed = 0\n"
               "pycolmap.match_exhaustive(sys.argv[1], verification_options=options)\n")


#: COLMAP's vocab-tree matcher as a user runs it (``colmap vocab_tree_matcher``): argv is the
#: database, the tree (scripts/build_vocab_tree.py) and VocabTreePairingOptions.num_images.
_VOCABTREE = ("import sys, pycolmap\n"
              "pycolmap.logging.minloglevel = 2\n"
              "options = pycolmap.TwoViewGeometryOptions()\n"
              "options.ransac.random_seed = 0\n"
              "pairing = pycolmap.VocabTreePairingOptions()\n"
              "pairing.vocab_tree_path = sys.argv[2]\n"
              "pairing.num_images = int(sys.argv[3])\n"
              "pycolmap.match_vocabtree(sys.argv[1], pairing_options=pairing,\n"
              "                         verification_options=options)\n")


#: ``vocabtree`` (COLMAP's default, 100 retrieved images per image) or ``vocabtreeN``.
_VOCABTREE_METHOD = re.compile(r"vocabtree(\d*)$")


BASELINES = ("exhaustive",)


def is_baseline(method: str) -> bool:
    """COLMAP's own matchers (exhaustive, vocabtree[N]), as opposed to ours."""
    return method in BASELINES or _VOCABTREE_METHOD.match(method) is not None


def parse_vocabtree_num_images(method: str) -> int | None:
    """VocabTreePairingOptions.num_images of a ``vocabtree[N]`` method (None: not one)."""
    found = _VOCABTREE_METHOD.match(method)
    if found is None:
        return None
    return int(found.group(1)) if found.group(1) else \
        pycolmap.VocabTreePairingOptions().num_images


#: Runs a command's Python code and reports the process's own peak memory (VmHWM: the high
#: water mark of this program's address space, not of the forked benchmark before exec).
_PEAK = ("import atexit, runpy, sys\n"
         "def peak():\n"
         "    with open('/proc/self/status') as status:\n"
         "        line = next(l for l in status if l.startswith('VmHWM'))\n"
         "    sys.stderr.write('PEAK_KIB ' + line.split()[1] + '\\n')\n"
         "atexit.register(peak)\n"
         "kind, target = sys.argv[1], sys.argv[2]\n"
         "sys.argv = [target] + sys.argv[3:]\n"
         "if kind == '-m':\n"
         "    runpy.run_module(target, run_name='__main__', alter_sys=True)\n"
         "else:\n"
         "    exec(compile(target, '<command>', 'exec'), {'__name__': '__main__'})\n")


def time_process(command: list[str], *, check: bool = True) -> tuple[float, float, str]:
    """Wall seconds from start to exit, peak memory (MiB) and stdout of one child process:
    what the user waits for, imports and JIT loading included. ``command`` is
    ``[python, "-m", module, args...]`` or ``[python, "-c", code, args...]``. A failed
    process raises RuntimeError with its stderr, unless ``check`` is False."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        child = subprocess.run([command[0], "-c", _PEAK, *command[1:]], stdout=out, stderr=err,
                               text=True)
        seconds = time.perf_counter() - start
        out.seek(0)
        err.seek(0)
        errors = err.read()
        if child.returncode != 0 and check:
            raise RuntimeError(f"{' '.join(command[:5])} failed:\n{errors[-3000:]}")
        peaks = re.findall(r"PEAK_KIB (\d+)", errors)
        return seconds, (int(peaks[-1]) / 1024.0 if peaks else float("nan")), out.read()


def build_matcher_command(method: str, database: Path, options: dict,
                          vocab_tree: Path | None = None) -> list[str]:
    if method == "exhaustive":
        return [sys.executable, "-c", _EXHAUSTIVE, str(database)]
    num_images = parse_vocabtree_num_images(method)
    if num_images is not None:
        if vocab_tree is None:
            raise ValueError(f"method {method} needs a vocabulary tree (--vocab_tree, or "
                             "scripts/build_vocab_tree.py)")
        return [sys.executable, "-c", _VOCABTREE, str(database), str(vocab_tree),
                str(num_images)]
    flags = [item for key, value in options.items() for item in (f"--{key}", str(value))]
    return [sys.executable, "-m", "colmap_multimatch", "matcher", "--database_path",
            str(database), "--no_progress", "--method", method, *flags]


def parse_output_file(value: str) -> Path:
    """An argparse type for a file a script writes when it ends: its folder is made now, so
    that a missing folder cannot lose a long run's results at the last step."""
    path = Path(value)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def extract(scene_dir: Path, cache: Path, peak_threshold: float | None = None) -> Path:
    """SIFT features of a scene (pycolmap's defaults: full size, one camera), cached."""
    features = cache / scene_dir.name / "features.db"
    if not features.exists():
        features.parent.mkdir(parents=True, exist_ok=True)
        extraction = ExtractionOptions(max_image_size=-1)
        if peak_threshold is not None:
            extraction.peak_threshold = peak_threshold
        extract_features(scene_dir / "images", features, extraction, progress=False)
    return features


def parse_stage_seconds(stdout: str) -> dict[str, float]:
    """The matcher's own per-stage seconds from its summary's ``time:`` line."""
    line = next((line for line in stdout.splitlines() if line.startswith("time: ")), "")
    return {name: float(value) for name, value in re.findall(r"(\w+) ([0-9.]+) s", line)}


def warm_up(features: Path, methods: list[str], work_dir: Path, options: dict,
            label: str) -> dict:
    """Run each of our methods once on a copy of ``features``, untimed in the results: numba
    compiles its kernels on the first run after an install or a code change and caches them;
    the timed runs are what a user waits for from then on. Returns the first runs' seconds
    (the compile cost, reported beside the results) under ``"scene": label``."""
    first = {"scene": label}
    for method in methods:
        if is_baseline(method):
            continue
        folder = work_dir / "warm_up" / method
        first[method] = match_copy(method, features, folder, options)[1]
        shutil.rmtree(folder)
        print(f"first run of {method} on {label} (numba compiling or loading its cache): "
              f"{first[method]:.1f} s", flush=True)
    return first


def format_first_runs(first: dict) -> str:
    runs = ", ".join(f"{m} {s:.1f} s" for m, s in first.items() if m != "scene")
    return (f"\nFirst run on {first['scene']} before the table's (numba compiles its kernels "
            f"once per install and caches them; an already warm cache loads in about a "
            f"second): {runs}.\n")


def match_copy(method: str, features: Path, folder: Path, options: dict,
               vocab_tree: Path | None = None) -> tuple[Path, float, float, str]:
    """A matcher run as a user runs it, on a fresh copy of ``features`` in an emptied
    ``folder``: (the copy, wall seconds, peak MiB, stdout) of :func:`time_process`."""
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    database = folder / "database.db"
    shutil.copyfile(features, database)
    return (database, *time_process(build_matcher_command(method, database, options, vocab_tree)))


def map_copy(database: Path, image_path: Path, output: Path, mapper: str
             ) -> tuple[dict, float, float]:
    """``colmap-multimatch mapper --mapper MAPPER`` on a matched database as a user runs it
    (a child process, timed from start to exit; the same mapper after every matcher): the
    models read back ({index: pycolmap.Reconstruction}; none when it built none, exit 1),
    wall seconds and peak MiB."""
    shutil.rmtree(output, ignore_errors=True)
    command = [sys.executable, "-m", "colmap_multimatch", "mapper", "--database_path",
               str(database), "--image_path", str(image_path), "--output_path", str(output),
               "--mapper", mapper, "--no_progress"]
    seconds, peak, _ = time_process(command, check=False)
    models = ({int(folder.name): pycolmap.Reconstruction(str(folder))
               for folder in sorted(output.iterdir()) if folder.name.isdigit()}
              if output.is_dir() else {})
    return models, seconds, peak


def map_image_ids_to_names(database: Path) -> dict[int, str]:
    """{image id: name} of a database, read without writing to it."""
    return dict(read_image_ids_and_names(database))


def count_cross_scene_pairs(names: dict[int, str], pairs) -> int:
    """Image pairs ``(id1, id2)`` whose images lie in different scenes (the names' folders)."""
    scene = {i: name.split("/", 1)[0] for i, name in names.items()}
    return sum(1 for i1, i2 in pairs if scene[i1] != scene[i2])


def compute_paired_ratio(seconds: list[float], reference: list[float]) -> float:
    """Median of the run-by-run ratios of two methods' times (runs taken in turn)."""
    return statistics.median(a / b for a, b in zip(seconds, reference))


def digest_matches(database: Path,
                   tables: tuple[str, ...] = ("matches", "two_view_geometries")) -> str:
    """SHA-256 of a database's ``tables`` (the matches, and the two-view geometries COLMAP's
    verification wrote), rows in pair order: equal digests, the same matches."""
    columns = {"matches": "pair_id, rows, cols, data",
               "two_view_geometries": "pair_id, rows, cols, data, config"}
    sha = hashlib.sha256()
    connection = sqlite3.connect(sqlite_uri(database, mode="ro"), uri=True)
    try:
        for table in tables:
            for row in connection.execute(f"SELECT {columns[table]} FROM {table} "
                                          "ORDER BY pair_id"):
                sha.update(repr(row).encode())
    finally:
        connection.close()
    return sha.hexdigest()


def build_mixed_collection(datasets: Path, work: Path, scenes: list[str]) -> Path:
    """The shared ``scenes`` as one image folder, ``work/images/<scene>/`` (links to the
    datasets' images), and its SIFT features database ``work/features.db`` (one camera per
    folder, full size), extracted once."""
    images = work / "images"
    for scene in scenes:
        target = images / scene
        target.mkdir(parents=True, exist_ok=True)
        for source in sorted((datasets / scene / "images").iterdir()):
            link = target / source.name
            if source.suffix.lower() in IMAGE_EXTENSIONS and not link.exists():
                link.symlink_to(source.resolve())
    features = work / "features.db"
    if not features.exists():
        extract_features(images, features, ExtractionOptions(max_image_size=-1,
                                                             single_camera_per_folder=True),
                         progress=False)
    return features


def build_scene_vocab_tree(datasets: Path, work: Path, scenes: list[str], matched: list[str],
                           num_visual_words: int = 4096, peak_threshold: float | None = None
                           ) -> tuple[Path, dict]:
    """The vocab-tree baseline's tree, trained on the shared ``scenes`` (never one of
    ``matched``: SystemExit), built once into ``work``; and what it was trained on (images,
    descriptors, words, seconds)."""
    overlap = sorted(set(scenes) & set(matched))
    if overlap:
        raise SystemExit(f"--vocab_tree_training {overlap} is also matched: train the tree on "
                         "other images, as a downloaded tree would be")
    tree = work / f"vocab_tree_{'_'.join(scenes)}_{num_visual_words}.bin"
    record = tree.with_suffix(".json")
    if tree.exists() and record.exists():
        return tree, json.loads(record.read_text())
    databases = [extract(datasets / scene, work / "training", peak_threshold)
                 for scene in scenes]
    summary = build_vocab_tree(databases, tree, num_visual_words=num_visual_words)
    info = {**vars(summary), "scenes": scenes}
    record.write_text(json.dumps(info, indent=2))
    return tree, info


#: The tables that hold an image's own rows (COLMAP 3.12+: its frame's as well).
_IMAGE_TABLES = ("keypoints", "descriptors", "images")


def hold_out_images(source: Path, target: Path, names: list[str]) -> None:
    """A copy of the features database ``source`` at ``target`` without the images
    ``names`` (their rows, frames and features), for add mode's benchmark and tests: match
    the copy, then :func:`restore_images` brings the held-out images back as if extracted
    since."""
    backup_database(Path(source), Path(target))
    target_connection = sqlite3.connect(str(target))
    try:
        with target_connection:
            ids = _image_ids(target_connection, names)
            marks = ",".join("?" * len(ids))
            frames = [row[0] for row in target_connection.execute(
                f"SELECT frame_id FROM frame_data WHERE sensor_type = 0 AND data_id IN ({marks})",
                ids)]
            target_connection.execute(
                f"DELETE FROM frame_data WHERE sensor_type = 0 AND data_id IN ({marks})", ids)
            target_connection.execute(
                f"DELETE FROM frames WHERE frame_id IN ({','.join('?' * len(frames))})", frames)
            for table in _IMAGE_TABLES:
                target_connection.execute(f"DELETE FROM {table} WHERE image_id IN ({marks})", ids)
    finally:
        target_connection.close()


def restore_images(target: Path, source: Path, names: list[str]) -> None:
    """The images ``names`` of ``source`` back into ``target`` (made by
    :func:`hold_out_images`), with their ids, frames and features, in one transaction."""
    connection = sqlite3.connect(str(target))
    try:
        connection.execute("ATTACH DATABASE ? AS source", (sqlite_uri(Path(source), mode="ro"),))
        with connection:
            ids = _image_ids(connection, names, schema="source")
            marks = ",".join("?" * len(ids))
            frames = [row[0] for row in connection.execute(
                "SELECT frame_id FROM source.frame_data WHERE sensor_type = 0 AND data_id "
                f"IN ({marks})", ids)]
            frame_marks = ",".join("?" * len(frames))
            connection.execute(f"INSERT INTO main.frames SELECT * FROM source.frames WHERE "
                               f"frame_id IN ({frame_marks})", frames)
            connection.execute(f"INSERT INTO main.frame_data SELECT * FROM source.frame_data "
                               f"WHERE frame_id IN ({frame_marks})", frames)
            for table in reversed(_IMAGE_TABLES):
                connection.execute(f"INSERT INTO main.{table} SELECT * FROM source.{table} "
                                   f"WHERE image_id IN ({marks})", ids)
    finally:
        connection.close()


def _image_ids(connection, names: list[str], schema: str = "main") -> list[int]:
    found = dict(connection.execute(f"SELECT name, image_id FROM {schema}.images"))
    missing = [name for name in names if name not in found]
    if missing:
        raise ValueError(f"no image named {missing[0]!r} in the database")
    return [int(found[name]) for name in names]


__getattr__ = deprecated_aliases(globals())
