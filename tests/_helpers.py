"""Shared helpers of the test suite: paths, options, invariant checks, synthetic databases.

Imported by the test modules as ``from _helpers import ...`` (pytest puts this folder on
``sys.path``, the folder having no ``__init__.py``).
"""

from __future__ import annotations

import hashlib
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from colmap_multimatch import FeatureSet, MultiMatchOptions, NeighborBackend, NeighborOptions
from colmap_multimatch.database import sqlite_uri
from colmap_multimatch.evaluate import measure_symmetric_epipolar_distance
from colmap_multimatch.geometry import PairGeometry

#: The seed of the property-based tests (tests/test_properties.py).
HYPOTHESIS_SEED = 20261225
TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
SAMPLE_SCENE = REPO / "sample_scenes" / "box"
SHARED_DATASETS = TESTS.parents[1] / "shared" / "datasets"

#: COLMAP's pair id: image_id1 * MAX_NUM_IMAGES + image_id2 with image_id1 < image_id2.
MAX_NUM_IMAGES = 2147483647


# --------------------------------------------------------------------------- options


def options(**kwargs) -> MultiMatchOptions:
    """MultiMatchOptions for tests: no progress bars, two threads (the machine is shared)."""
    kwargs.setdefault("progress", False)
    kwargs.setdefault("num_threads", 2)
    return MultiMatchOptions(**kwargs)


def exact_options(**kwargs) -> MultiMatchOptions:
    """As :func:`options`, with the exact nearest-neighbor backend."""
    kwargs.setdefault("neighbors", NeighborOptions(backend=NeighborBackend.EXACT))
    return options(**kwargs)


# --------------------------------------------------------------------------- files


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def staged_leftovers(folder: Path) -> list[str]:
    """Files a run keeps beside a database while it works: its run lock
    (``.<name>.multimatch.lock``) and staged copy (``.<name>.multimatch-<pid>.tmp*``)."""
    return sorted(p.name for p in Path(folder).iterdir() if ".multimatch" in p.name)


def copy_database(source: Path, target: Path) -> Path:
    """A consistent copy of a (closed) COLMAP database, via SQLite's backup API."""
    target = Path(target)
    src = sqlite3.connect(str(source))
    dst = sqlite3.connect(str(target))
    try:
        src.backup(dst)
    finally:
        src.close()
        dst.close()
    return target


# --------------------------------------------------------------------------- raw tables


def _connect_ro(database_path: Path) -> sqlite3.Connection:
    return sqlite3.connect(sqlite_uri(database_path, mode="ro"), uri=True)


def read_table_dump(database_path: Path) -> dict[str, list[tuple]]:
    """Every row of every table, for "the database content is unchanged" comparisons."""
    connection = _connect_ro(database_path)
    try:
        tables = [row[0] for row in connection.execute(
            "SELECT name FROM sqlite_master WHERE type='table' ORDER BY name")]
        return {t: sorted(connection.execute(f"SELECT * FROM {t}").fetchall(), key=repr)
                for t in tables}
    finally:
        connection.close()


def read_raw_pairs(database_path: Path, table: str = "matches"
                   ) -> dict[tuple[int, int], np.ndarray]:
    """{(image_id1, image_id2): (M, 2) uint32} exactly as stored (no pycolmap swapping)."""
    connection = _connect_ro(database_path)
    try:
        rows = connection.execute(f"SELECT pair_id, rows, cols, data FROM {table}").fetchall()
    finally:
        connection.close()
    out = {}
    for pair_id, num_rows, num_cols, data in rows:
        id1, id2 = divmod(int(pair_id), MAX_NUM_IMAGES)
        assert (id1, id2) not in out
        matches = (np.frombuffer(data, dtype=np.uint32).reshape(num_rows, num_cols)
                   if data is not None and num_rows else np.zeros((0, 2), np.uint32))
        out[(id1, id2)] = matches
    return out


def read_two_view_configs(database_path: Path) -> dict[tuple[int, int], int]:
    connection = _connect_ro(database_path)
    try:
        rows = connection.execute("SELECT pair_id, config FROM two_view_geometries").fetchall()
    finally:
        connection.close()
    return {divmod(int(pair_id), MAX_NUM_IMAGES): int(config) for pair_id, config in rows}


def keypoint_counts(database_path: Path) -> dict[int, int]:
    """{image_id: number of keypoints} of every image (0 where none are stored)."""
    connection = _connect_ro(database_path)
    try:
        images = [row[0] for row in connection.execute("SELECT image_id FROM images")]
        counts = dict(connection.execute("SELECT image_id, rows FROM keypoints").fetchall())
    finally:
        connection.close()
    return {int(i): int(counts.get(i, 0)) for i in images}


# --------------------------------------------------------------------------- invariants


def assert_track_invariants(labels, image_index, *, min_length: int = 2) -> int:
    """Labels of a matcher: -1..T-1, every label used, tracks of >= min_length features,
    at most one feature per image per track. Returns T."""
    labels = np.asarray(labels)
    image_index = np.asarray(image_index)
    assert labels.shape == image_index.shape
    assert np.issubdtype(labels.dtype, np.integer), labels.dtype
    if labels.size == 0:
        return 0
    assert labels.min() >= -1, labels.min()
    used = np.unique(labels[labels >= 0])
    num_tracks = int(used.size)
    assert np.array_equal(used, np.arange(num_tracks)), "labels are not exactly 0..T-1"
    in_track = labels >= 0
    key = labels[in_track].astype(np.int64) * (int(image_index.max()) + 1) + image_index[in_track]
    assert np.unique(key).size == key.size, "a track holds two features of one image"
    if num_tracks:
        lengths = np.bincount(labels[in_track], minlength=num_tracks)
        assert lengths.min() >= min_length, lengths.min()
    return num_tracks


def assert_written_matches_valid(database_path: Path, table: str = "matches"
                                 ) -> dict[tuple[int, int], np.ndarray]:
    """Rows of ``table``: one per unordered image pair, COLMAP orientation (id1 < id2),
    keypoint indices within the keypoint counts, every keypoint matched at most once per pair
    (what disjoint tracks with one feature per image induce). Returns the raw pairs."""
    raw = read_raw_pairs(database_path, table)
    counts = keypoint_counts(database_path)
    unordered = {frozenset(pair) for pair in raw}
    assert len(unordered) == len(raw), "a pair is stored as both (a, b) and (b, a)"
    for (id1, id2), matches in raw.items():
        assert id1 < id2, (id1, id2)
        assert id1 in counts and id2 in counts, (id1, id2)
        assert matches.ndim == 2 and matches.shape[1] == 2
        assert (matches[:, 0] < counts[id1]).all(), (id1, id2)
        assert (matches[:, 1] < counts[id2]).all(), (id1, id2)
        assert np.unique(matches[:, 0]).size == len(matches), f"keypoint matched twice {id1}"
        assert np.unique(matches[:, 1]).size == len(matches), f"keypoint matched twice {id2}"
    return raw


def expected_pair_matches(labels, features) -> dict[tuple[int, int], set[tuple[int, int]]]:
    """Brute-force reference: every pair of features of one track, keyed by COLMAP ids
    (smaller id first) and as a set of (keypoint in id1, keypoint in id2)."""
    labels = np.asarray(labels)
    out: dict[tuple[int, int], set[tuple[int, int]]] = {}
    for track in np.unique(labels[labels >= 0]):
        members = np.flatnonzero(labels == track)
        for a in members:
            for b in members:
                ia, ib = int(features.image_index[a]), int(features.image_index[b])
                ida, idb = int(features.image_ids[ia]), int(features.image_ids[ib])
                if ida < idb:
                    out.setdefault((ida, idb), set()).add(
                        (int(features.keypoint_index[a]), int(features.keypoint_index[b])))
    return out


def as_sets(raw: dict[tuple[int, int], np.ndarray]) -> dict[tuple[int, int], set]:
    return {pair: {tuple(int(v) for v in row) for row in m} for pair, m in raw.items() if len(m)}


# --------------------------------------------------------------------------- synthetic data


def synthesize(database_path: Path, *, num_frames: int = 6, num_points3D: int = 120,
               num_points2D_without_point3D: int = 10, prior_focal_length: bool = False,
               seed: int = 0) -> pycolmap.Reconstruction:
    """pycolmap.synthesize_dataset into a new database: one rig, one camera, 640x480."""
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 1
    o.num_cameras_per_rig = 1
    o.num_frames_per_rig = num_frames
    o.num_points3D = num_points3D
    o.num_points2D_without_point3D = num_points2D_without_point3D
    o.track_length = -1  # every point observed (and written) in every image
    o.camera_width, o.camera_height = 640, 480
    o.camera_model_id = pycolmap.CameraModelId.SIMPLE_RADIAL
    o.camera_params = [600.0, 320.0, 240.0, 0.0]
    o.camera_has_prior_focal_length = prior_focal_length
    pycolmap.set_random_seed(seed)
    database = pycolmap.Database.open(str(database_path))
    try:
        return pycolmap.synthesize_dataset(o, database)
    finally:
        database.close()


def point3D_ids(image: pycolmap.Image) -> np.ndarray:
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], np.int64)


@dataclass
class SyntheticScene:
    database_path: Path
    reconstruction: pycolmap.Reconstruction
    #: image id -> true 3D point id of every keypoint row in the database (-1: outlier).
    point_ids: dict[int, np.ndarray]

    def labels_of(self, features) -> np.ndarray:
        """True 3D point id of every feature of a FeatureSet read from this database."""
        return np.concatenate([self.point_ids[int(i)][features.keypoint_index[
            features.image_index == k]] for k, i in enumerate(features.image_ids)]
            + [np.zeros(0, np.int64)])


def make_synthetic_database(database_path: Path, *, num_frames: int = 6, num_points3D: int = 120,
                            noise: float = 25.0, keep_fraction: float = 0.75,
                            extra_outliers: int = 15, prior_focal_length: bool = False,
                            seed: int = 0) -> SyntheticScene:
    """A database with exact ground truth: synthesize, then per image drop some observations,
    add Gaussian noise to every descriptor (uint8 levels), append random outlier features;
    matches and two-view geometries of the synthesis are removed."""
    database_path = Path(database_path)
    reconstruction = synthesize(database_path, num_frames=num_frames, num_points3D=num_points3D,
                                prior_focal_length=prior_focal_length, seed=seed)
    rng = np.random.default_rng(seed)
    point_ids = {}
    database = pycolmap.Database.open(str(database_path))
    try:
        images = sorted(reconstruction.images.values(), key=lambda im: im.image_id)
        descriptors = {im.image_id: np.asarray(database.read_descriptors(im.image_id).data)
                       for im in images}
        keypoints = {im.image_id: np.asarray(database.read_keypoints(im.image_id))
                     for im in images}
        database.clear_matches()
        database.clear_two_view_geometries()
        database.clear_keypoints()
        database.clear_descriptors()
        for im in images:
            ids = point3D_ids(im)
            keep = (rng.random(ids.size) < keep_fraction) | (ids < 0)
            d = descriptors[im.image_id][keep].astype(np.float64)
            d = np.clip(np.rint(d + rng.normal(0.0, noise, d.shape)), 0, 255).astype(np.uint8)
            k = keypoints[im.image_id][keep].astype(np.float32)
            extra_k = np.zeros((extra_outliers, k.shape[1]), np.float32)
            extra_k[:, 0] = rng.uniform(0, 640, extra_outliers)
            extra_k[:, 1] = rng.uniform(0, 480, extra_outliers)
            if k.shape[1] == 6:
                extra_k[:, 2] = extra_k[:, 5] = 1.0
            extra_d = rng.integers(0, 256, (extra_outliers, d.shape[1])).astype(np.uint8)
            database.write_keypoints(im.image_id, np.ascontiguousarray(np.vstack([k, extra_k])))
            database.write_descriptors(im.image_id, pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(np.vstack([d, extra_d]))))
            point_ids[im.image_id] = np.r_[ids[keep], np.full(extra_outliers, -1, np.int64)]
    finally:
        database.close()
    return SyntheticScene(database_path, reconstruction, point_ids)


def track_precision_recall(labels: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Precision: share of tracks whose features all observe one 3D point (an outlier,
    truth -1, makes its track wrong). Recall: share of the pairs of observations of one
    3D point that end up in one track."""
    labels, truth = np.asarray(labels), np.asarray(truth)
    tracks = np.unique(labels[labels >= 0])
    pure = 0
    for t in tracks:
        ids = truth[labels == t]
        pure += int(ids[0] >= 0 and (ids == ids[0]).all())
    precision = pure / tracks.size if tracks.size else 0.0
    recovered = total = 0
    for point in np.unique(truth[truth >= 0]):
        members = labels[truth == point]
        total += members.size * (members.size - 1) // 2
        _, counts = np.unique(members[members >= 0], return_counts=True)
        recovered += int((counts * (counts - 1) // 2).sum())
    recall = recovered / total if total else 0.0
    return precision, recall



def verified_pairs(database: pycolmap.Database) -> int:
    """Image pairs whose two-view geometry holds inlier matches."""
    return sum(1 for g in database.read_two_view_geometries()[1] if len(g.inlier_matches))


def assert_summary_agrees_with_database(summary, database_path: Path, raw: dict,
                                        num_images: int, num_features: int) -> None:
    """A MatchSummary's counts against what the database holds afterwards."""
    database = pycolmap.Database.open(str(database_path))
    try:
        assert summary.num_images == database.num_images() == num_images
        assert summary.num_features == database.num_descriptors() == num_features
        assert summary.num_pairs_written == database.num_matched_image_pairs() == len(raw)
        assert summary.num_matches_written == database.num_matches()
        assert summary.num_verified_pairs == verified_pairs(database)
        assert summary.num_inlier_matches == database.num_inlier_matches()
    finally:
        database.close()


def two_views(rng, n, R=None, t=None):
    """n points in front of two 500 px cameras (640 x 480), the second at R, t (default: a
    turn of 0.15 rad and a step mostly sideways), and the true F of view 0 -> 1."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(4, 6, n)]
    if R is None:
        angle = 0.15
        R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                      [-np.sin(angle), 0, np.cos(angle)]])
    if t is None:
        t = np.array([-0.8, 0.05, 0.1])
    x0 = X @ K.T
    x1 = (X @ R.T + t) @ K.T
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ tx @ R @ Kinv
    return x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:], F / np.linalg.norm(F)


def huge_page_advice() -> bool:
    """numpy's huge-page advice for large arrays in this process (colmap_multimatch._pages)."""
    from colmap_multimatch import _pages

    setter = _pages.madvise_setter()
    previous = setter(False)
    setter(previous)
    return bool(previous)


def as_learned_descriptors(path, kind=None, images=None):
    """Rewrite the database's descriptors (of ``images``, all if None) as a learned
    extractor's (``kind``, ALIKED_N32 if None): float32 unit rows, which COLMAP stores as
    their bytes (4 per value). The unit rows per image, as written."""
    kind = pycolmap.FeatureExtractorType.ALIKED_N32 if kind is None else kind
    database = pycolmap.Database.open(str(path))
    written = {}
    try:
        stored = {image.image_id: database.read_descriptors(image.image_id)
                  for image in database.read_all_images()}
        database.clear_descriptors()
        for image_id, descriptors in stored.items():
            if images is None or image_id in images:
                rows = np.asarray(descriptors.data, np.float32)
                rows /= np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)
                descriptors = pycolmap.FeatureDescriptors.from_float(
                    pycolmap.FeatureDescriptorsFloat(kind, np.ascontiguousarray(rows)))
                written[image_id] = rows
            database.write_descriptors(image_id, descriptors)
    finally:
        database.close()
    return written


def random_unit(rng, n, dim=32):
    x = rng.random((n, dim)).astype(np.float32)  # non-negative, like SIFT
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def clustered(rng, num_images=6, num_clusters=60, dim=32, noise=0.02):
    """Per image one noisy copy of every cluster centre (shuffled), as unit rows."""
    centres = random_unit(rng, num_clusters, dim)
    per_image = []
    for _ in range(num_images):
        x = centres[rng.permutation(num_clusters)] + rng.normal(0, noise, (num_clusters, dim))
        per_image.append(x.astype(np.float32))
    return FeatureSet.from_arrays(per_image)


def stored_rows(raw):
    """uint8 rows as the database reader keeps them (UnitRows: the values and their norms)."""
    builder = FeatureSet.builder([raw.shape[0]], raw.shape[1], raw_dtype=np.uint8)
    builder.add(0, raw)
    return builder.descriptors


def quantised(descriptors):
    """Float rows as uint8 values over their range, as SIFT's are stored."""
    x = np.asarray(descriptors, np.float64)
    return np.round((x - x.min()) / (x.max() - x.min()) * 255).astype(np.uint8)


def gate_of_two_views(rng, n=60):
    """Two views of n points (image 0, image 1) and a third, unrelated image 2 of n points;
    the true geometry of (0, 1) only."""
    from colmap_multimatch.geometry import EpipolarGate

    p0, p1, F = two_views(rng, n)
    p2 = rng.uniform([0, 0], [640, 480], (n, 2))
    points = np.vstack([p0, p1, p2])
    image_index = np.repeat(np.arange(3), n)
    geometry = PairGeometry.from_pairs(3, [(0, 1)], [F], [n])
    # The view-1 point farthest from feature 0's epipolar line: its wrong match.
    wrong = n + int(np.argmax(measure_symmetric_epipolar_distance(F, np.repeat(p0[:1], n, 0), p1)))
    return points, image_index, EpipolarGate(points, geometry, 3.0), wrong
