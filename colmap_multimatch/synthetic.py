"""Synthetic collections with exact ground truth, at the scale a multi-image matcher is for.

:func:`synthesize_collection` writes a COLMAP database of ``num_images`` images laid out as
real captures are: several unrelated scenes (a camera trajectory each, sideways along a wall
with relief), so that each 3D point is seen by a handful of neighboring images (about
``views_per_point``), not by all of them as in ``pycolmap.synthesize_dataset``. Per image:

- the projections of the visible 3D points (pixel noise ``keypoint_noise``), with SIFT-like
  uint8 descriptors: every point has a base descriptor (non-negative, L2 norm 512 as COLMAP
  stores SIFT), and each view adds Gaussian noise that grows with the view's distance along
  the trajectory from the point's central view (``descriptor_noise``, relative to the mean
  component);
- repeated structure: a share ``repeated_share`` of the points copy another point's base
  descriptor (a window, a tile) at another place of the same scene, which descriptors alone
  cannot tell apart; with ``repeated_spacing`` the copy stands that far (1 to 3 times, in
  scene units; the wall is 10 away) along the wall from the point it copies, at the same
  height and depth: windows repeated along a facade, on the epipolar lines of cameras that
  move along it;
- clutter: a share ``clutter_share`` of the features are unmatched (random descriptors at
  random places).

The ground truth goes beside the database: ``gt_colmap/`` (a COLMAP text model with every
image's pose, readable by ``pycolmap.Reconstruction``) and ``ground_truth.npz`` (for every
image id, the 3D point id of each keypoint row, -1 for clutter).
:func:`measure_match_precision_recall` scores written matches against it.
``scripts/synthetic_collection.py`` is the command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._deprecation import deprecated_aliases

WIDTH, HEIGHT, FOCAL = 1024, 768, 800.0


@dataclass
class SyntheticCollection:
    database_path: Path
    ground_truth_path: Path  # gt_colmap/
    num_images: int
    num_scenes: int
    num_points3D: int
    num_features: int
    #: image id -> 3D point id of every keypoint row (-1: clutter)
    point_ids: dict[int, np.ndarray]


def _rotation_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _quaternion(rotation: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (COLMAP's order)."""
    m = rotation

    def part(a: float, b: float, c: float) -> float:
        return math.sqrt(max(0.0, 1.0 + a + b + c)) / 2.0

    w = part(m[0, 0], m[1, 1], m[2, 2])
    x = math.copysign(part(m[0, 0], -m[1, 1], -m[2, 2]), m[2, 1] - m[1, 2])
    y = math.copysign(part(-m[0, 0], m[1, 1], -m[2, 2]), m[0, 2] - m[2, 0])
    z = math.copysign(part(-m[0, 0], -m[1, 1], m[2, 2]), m[1, 0] - m[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _base_descriptors(rng: np.random.Generator, count: int, dim: int = 128) -> np.ndarray:
    """SIFT-like: non-negative, peaky, L2 norm 512 (float; quantised per view)."""
    d = np.abs(rng.standard_normal((count, dim))) ** 2
    return 512.0 * d / np.linalg.norm(d, axis=1, keepdims=True)


def synthesize_collection(database_path: str | Path, *, num_images: int,
                          features_per_image: int = 8000, images_per_scene: int = 50,
                          views_per_point: float = 6.0, descriptor_noise: float = 0.25,
                          repeated_share: float = 0.1, repeated_spacing: float | None = None,
                          clutter_share: float = 0.15, keypoint_noise: float = 0.5, seed: int = 0,
                          progress: bool = False) -> SyntheticCollection:
    """Write a synthetic collection (see the module docstring); the database must not exist."""
    import pycolmap
    from tqdm.auto import tqdm

    database_path = Path(database_path)
    if database_path.exists():
        raise FileExistsError(f"{str(database_path)!r} exists: name a new database file")
    if num_images < 2 or features_per_image < 10:
        raise ValueError("num_images must be >= 2 and features_per_image >= 10")
    rng = np.random.default_rng(seed)
    depth = 10.0
    half_w, half_h = WIDTH / 2 / FOCAL * depth, HEIGHT / 2 / FOCAL * depth  # wall seen, at depth
    step = 2 * half_w / views_per_point  # camera spacing: each point in ~views_per_point views
    visible = features_per_image * (1 - clutter_share)
    density = visible / (4 * half_w * half_h)  # points per unit area of wall

    sizes = [images_per_scene] * (num_images // images_per_scene)
    if num_images % images_per_scene:
        sizes.append(num_images % images_per_scene)
    point_ids: dict[int, np.ndarray] = {}
    poses = []  # (image_id, name, R, t)
    next_point = 0
    total_features = 0
    database_path.parent.mkdir(parents=True, exist_ok=True)
    database = pycolmap.Database.open(str(database_path))
    bar = tqdm(total=num_images, desc="synthesizing", unit="image", disable=not progress)
    try:
        camera = pycolmap.Camera.create_from_model_id(
            1, pycolmap.CameraModelId.SIMPLE_RADIAL, FOCAL, WIDTH, HEIGHT)
        camera.params = [FOCAL, WIDTH / 2, HEIGHT / 2, 0.0]
        camera_id = database.write_camera(camera)
        for scene, size in enumerate(sizes):
            length = (size - 1) * step
            # The wall: x along the trajectory, y up, z = depth plus relief.
            x0, x1 = -half_w * 1.2, length + half_w * 1.2
            count = rng.poisson(density * (x1 - x0) * 2 * half_h * 1.2)
            points = np.column_stack([rng.uniform(x0, x1, count),
                                      rng.uniform(-half_h * 1.2, half_h * 1.2, count),
                                      depth + rng.uniform(-2.0, 2.0, count)])
            base = _base_descriptors(rng, count)
            repeated = np.flatnonzero(rng.random(count) < repeated_share)
            source = rng.integers(0, count, repeated.size)
            base[repeated] = base[source]
            if repeated_spacing is not None:
                shift = repeated_spacing * rng.choice([-3, -2, -1, 1, 2, 3], repeated.size)
                points[repeated] = points[source] + np.c_[shift, np.zeros((repeated.size, 2))]
            ids = np.arange(next_point, next_point + count)
            next_point += count
            centre_view = points[:, 0] / step  # the view the point is most frontal in
            for k in range(size):
                # A gently winding path: position along x, a little height and yaw jitter.
                centre = np.array([k * step, rng.normal(0, 0.1), rng.normal(0, 0.2)])
                rotation = _rotation_y(rng.normal(0, 0.03))  # cam_from_world
                translation = -rotation @ centre
                cam = points @ rotation.T + translation
                uv = FOCAL * cam[:, :2] / cam[:, 2:3] + [WIDTH / 2, HEIGHT / 2]
                seen = ((cam[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH)
                        & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT))
                seen_idx = np.flatnonzero(seen)
                far = np.abs(centre_view[seen_idx] - k)
                sigma = descriptor_noise * (512 / math.sqrt(128)) * (1 + 0.15 * far)
                d = base[seen_idx] + rng.standard_normal((seen_idx.size, 128)) * sigma[:, None]
                xy = np.clip(uv[seen_idx] + rng.normal(0, keypoint_noise, (seen_idx.size, 2)),
                             0, [WIDTH, HEIGHT])
                num_clutter = int(round(seen_idx.size * clutter_share / (1 - clutter_share)))
                d = np.vstack([d, _base_descriptors(rng, num_clutter)])
                xy = np.vstack([xy, np.column_stack([rng.uniform(0, WIDTH, num_clutter),
                                                     rng.uniform(0, HEIGHT, num_clutter)])])
                truth = np.r_[ids[seen_idx], np.full(num_clutter, -1, np.int64)]
                order = rng.permutation(truth.size)
                d, xy, truth = d[order], xy[order], truth[order]
                keypoints = np.zeros((truth.size, 4), np.float32)
                keypoints[:, :2] = xy
                keypoints[:, 2] = rng.uniform(1.5, 6.0, truth.size)  # scale
                keypoints[:, 3] = rng.uniform(-math.pi, math.pi, truth.size)  # orientation
                name = f"scene{scene:03d}/img{k:05d}.jpg"
                image_id = database.write_image(pycolmap.Image(name=name, camera_id=camera_id))
                database.write_keypoints(image_id, keypoints)
                database.write_descriptors(image_id, pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT,
                    np.ascontiguousarray(np.clip(np.rint(d), 0, 255).astype(np.uint8))))
                point_ids[image_id] = truth
                poses.append((image_id, name, rotation, translation))
                total_features += truth.size
                bar.update(1)
    finally:
        bar.close()
        database.close()

    gt = database_path.parent / "gt_colmap"
    gt.mkdir(exist_ok=True)
    (gt / "cameras.txt").write_text(f"1 SIMPLE_RADIAL {WIDTH} {HEIGHT} {FOCAL} {WIDTH / 2} "
                                    f"{HEIGHT / 2} 0\n")
    lines = []
    for image_id, name, rotation, translation in poses:
        q = _quaternion(rotation)
        lines.append(f"{image_id} {' '.join(map(str, q))} {' '.join(map(str, translation))} "
                     f"1 {name}\n\n")
    (gt / "images.txt").write_text("".join(lines))
    (gt / "points3D.txt").write_text("")
    np.savez_compressed(database_path.parent / "ground_truth.npz",
                        image_ids=np.array(list(point_ids), np.int64),
                        **{f"image_{i}": v for i, v in point_ids.items()})
    return SyntheticCollection(database_path, gt, num_images, len(sizes), next_point,
                               total_features, point_ids)


def load_point_ids(folder: str | Path) -> dict[int, np.ndarray]:
    """The ``ground_truth.npz`` beside a synthesized database: image id -> point ids."""
    data = np.load(Path(folder) / "ground_truth.npz")
    return {int(i): data[f"image_{int(i)}"] for i in data["image_ids"]}


def measure_match_precision_recall(point_ids: dict[int, np.ndarray],
                                   pair_matches: dict[tuple[int, int], np.ndarray]
                                   ) -> tuple[float, float, int]:
    """Precision and recall of pairwise matches ``{(image_id1, image_id2): (M, 2) keypoint
    indices}`` against the ground truth, and the number of matches. Recall counts the true
    correspondences of every image pair that shares a 3D point."""
    correct = total = 0
    for (i1, i2), matches in pair_matches.items():
        m = np.asarray(matches)
        if not m.size:
            continue
        a, b = point_ids[i1][m[:, 0]], point_ids[i2][m[:, 1]]
        correct += int(((a == b) & (a >= 0)).sum())
        total += len(m)
    # True correspondences: per 3D point, pairs of the images observing it.
    observed = np.concatenate([ids[ids >= 0] for ids in point_ids.values()])
    _, views = np.unique(observed, return_counts=True)
    possible = int((views * (views - 1) // 2).sum())
    precision = correct / total if total else 0.0
    recall = correct / possible if possible else 0.0
    return precision, recall, total


def measure_track_correctness(point_ids: dict[int, np.ndarray],
                              pair_matches: dict[tuple[int, int], np.ndarray]
                              ) -> tuple[float, float, int]:
    """The tracks of pairwise matches (connected components of the match graph) against the
    ground truth: the share of tracks whose features all see one 3D point (the correct-track
    ratio), the share of matches that join two different 3D points or clutter (wrong links),
    and the number of tracks."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ids = sorted(point_ids)
    offset = dict(zip(ids, np.cumsum([0] + [len(point_ids[i]) for i in ids[:-1]])))
    truth = np.concatenate([point_ids[i] for i in ids]) if ids else np.zeros(0, np.int64)
    rows, cols = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for (i1, i2), matches in pair_matches.items():
        m = np.asarray(matches, np.int64).reshape(-1, 2)
        rows.append(m[:, 0] + offset[i1])
        cols.append(m[:, 1] + offset[i2])
    a, b = np.concatenate(rows), np.concatenate(cols)
    if not a.size:
        return 0.0, 0.0, 0
    wrong_links = float(np.mean((truth[a] != truth[b]) | (truth[a] < 0)))
    _, label = connected_components(coo_matrix((np.ones(a.size), (a, b)),
                                               shape=(truth.size, truth.size)), directed=False)
    members = np.unique(np.r_[a, b])
    order = np.argsort(label[members], kind="stable")
    label, point = label[members][order], truth[members][order]
    starts = np.flatnonzero(np.r_[True, label[1:] != label[:-1]])
    lowest, highest = np.minimum.reduceat(point, starts), np.maximum.reduceat(point, starts)
    correct = (lowest == highest) & (lowest >= 0)
    return float(correct.mean()), wrong_links, int(starts.size)


def measure_pair_recall(point_ids: dict[int, np.ndarray], pairs, min_shared: int = 15,
                        images=None) -> tuple[float, int]:
    """Share of the image pairs that see at least ``min_shared`` common 3D points (COLMAP's
    default minimum of inliers) found among ``pairs`` (``(image_id1, image_id2)``, either
    order: e.g. the verified pairs); and how many such true pairs there are. With
    ``images`` (image ids), only the true pairs with one of them count."""
    from scipy.sparse import csr_matrix

    ids = sorted(point_ids)
    rows, cols = [], []
    for row, image_id in enumerate(ids):
        seen = np.unique(point_ids[image_id][point_ids[image_id] >= 0])
        rows.append(np.full(len(seen), row))
        cols.append(seen)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    incidence = csr_matrix((np.ones(len(rows), dtype=np.int32), (rows, cols)),
                           shape=(len(ids), int(cols.max()) + 1 if len(cols) else 1))
    shared = (incidence @ incidence.T).tocoo()
    keep = (shared.row < shared.col) & (shared.data >= min_shared)
    true = {(ids[a], ids[b]) for a, b in zip(shared.row[keep], shared.col[keep])}
    if images is not None:
        images = set(images)
        true = {pair for pair in true if pair[0] in images or pair[1] in images}
    found = {(min(a, b), max(a, b)) for a, b in pairs}
    return (len(true & found) / len(true) if true else 0.0), len(true)


__getattr__ = deprecated_aliases(globals())
