"""Metrics (definitions in the project's DESIGN notes), against ground-truth COLMAP models.

- Relative-pose AUC@T: over all image pairs of the ground truth, the error of a pair is
  max(relative rotation error, relative translation-direction error) in degrees, infinite
  where either image is unregistered; area under the recall curve up to T, in percent.
- Match precision: share of pairwise matches whose symmetric epipolar distance (the mean of
  the two point-to-epipolar-line distances) under the ground-truth fundamental matrix is
  below 3 px; correct matches: their number.
- Track consistency: a track is conflicted if it holds two features of one image; tracks of
  a pairwise matcher are the connected components of its verified match graph.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ._deprecation import deprecated_aliases
from .tracks import histogram_track_lengths, label_match_components


def _poses_by_name(reconstruction, prefix: str = "") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Posed images by name; with ``prefix``, only those named ``prefix...``, without it."""
    poses = {}
    for image in reconstruction.images.values():
        if image.has_pose and image.name.startswith(prefix):
            pose = image.cam_from_world()
            poses[image.name[len(prefix):]] = (np.asarray(pose.rotation.matrix()),
                                               np.asarray(pose.translation))
    return poses


def _angle_deg(cos: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def measure_relative_pose_errors(reconstruction, ground_truth, prefix: str = "") -> np.ndarray:
    """Errors (degrees) of all image pairs of ``ground_truth``; inf where unregistered.

    Parameters
    ----------
    reconstruction, ground_truth : pycolmap.Reconstruction
        Images are matched by name. ``reconstruction`` may be None (nothing registered).
    prefix : str
        The folder of the scene in a mixed collection (``"scan37/"``): the reconstruction's
        images named ``prefix + name`` are matched to the ground truth's ``name``.

    Returns
    -------
    (P,) float64, P = n (n - 1) / 2 for the n posed ground-truth images.
    """
    truth = _poses_by_name(ground_truth)
    estimate = _poses_by_name(reconstruction, prefix) if reconstruction is not None else {}
    names = sorted(truth)
    errors = []
    for a, b in itertools.combinations(names, 2):
        if a not in estimate or b not in estimate:
            errors.append(np.inf)
            continue
        rel = []
        for poses in (truth, estimate):
            (r1, t1), (r2, t2) = poses[a], poses[b]
            rotation = r2 @ r1.T
            translation = t2 - rotation @ t1
            rel.append((rotation, translation))
        (rg, tg), (re, te) = rel
        rotation_error = _angle_deg((np.trace(rg.T @ re) - 1.0) / 2.0)
        norm = np.linalg.norm(tg) * np.linalg.norm(te)
        translation_error = _angle_deg(np.dot(tg, te) / norm) if norm > 0 else 180.0
        errors.append(max(float(rotation_error), float(translation_error)))
    return np.asarray(errors, dtype=np.float64)


def compute_pose_auc(errors: np.ndarray, thresholds=(1, 3, 5, 10)) -> dict[int, float]:
    """Area under the recall-vs-error curve up to each threshold, in percent."""
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    out = {}
    if errors.size == 0:
        return {int(t): 0.0 for t in thresholds}
    recall = np.arange(1, errors.size + 1) / errors.size
    errors_c = np.r_[0.0, errors]
    recall_c = np.r_[0.0, recall]
    for t in thresholds:
        last = np.searchsorted(errors_c, t)
        x = np.r_[errors_c[:last], t]
        y = np.r_[recall_c[:last], recall_c[last - 1]]
        out[int(t)] = float(np.trapezoid(y, x) / t * 100.0)
    return out


def compute_best_model_auc(reconstructions, ground_truth, thresholds=(1, 3, 5, 10)) -> dict[int,
                                                                                            float]:
    """AUC of the model with the most registered images (None if there is none)."""
    best = max(reconstructions, key=lambda r: r.num_reg_images(), default=None)
    return compute_pose_auc(measure_relative_pose_errors(best, ground_truth), thresholds)


def score_collection(reconstructions, ground_truths: dict, thresholds=(1, 3, 5, 10)) -> dict:
    """A mixed collection scored scene by scene: ``ground_truths`` maps each scene's folder
    (``"scan37"``) to its own model (image names without the folder).

    Returns ``{"scenes": {scene: {"registered", "num_images", "auc"}}, "mixed_models": n}``:
    per scene the model holding most of its images (registered = its images there, AUC of
    all the scene's image pairs against that model), and how many models hold images of more
    than one scene.
    """
    models = list(reconstructions)
    scenes = {}
    for scene, truth in ground_truths.items():
        prefix = f"{scene}/"
        counts = [sum(1 for image in model.images.values()
                      if image.has_pose and image.name.startswith(prefix)) for model in models]
        best = models[int(np.argmax(counts))] if models and max(counts) > 0 else None
        scenes[scene] = {"registered": max(counts, default=0),
                         "num_images": sum(1 for image in truth.images.values()
                                           if image.has_pose),
                         "auc": compute_pose_auc(measure_relative_pose_errors(best, truth, prefix),
                                                 thresholds)}
    mixed = 0
    for model in models:
        folders = {image.name.split("/", 1)[0] for image in model.images.values()
                   if image.has_pose}
        mixed += len(folders) > 1
    return {"scenes": scenes, "mixed_models": mixed}


@dataclass
class TrackConsistency:
    num_tracks: int
    num_conflicted_tracks: int
    mean_track_length: float

    @property
    def conflicted_share(self) -> float:
        return self.num_conflicted_tracks / self.num_tracks if self.num_tracks else 0.0


def measure_track_consistency(num_keypoints: dict[int, int],
                              pair_matches: dict[tuple[int, int], np.ndarray], *,
                              labels: np.ndarray | None = None) -> TrackConsistency:
    """Tracks as connected components of a match graph, and how many are conflicted.

    Parameters
    ----------
    num_keypoints : {image_id: number of keypoints}
    pair_matches : {(image_id1, image_id2): (M, 2) keypoint indices}
    labels : (N,) int, optional
        Their :func:`label_components`, if already computed.
    """
    if labels is None:
        labels = label_components(num_keypoints, pair_matches)
    in_track = labels >= 0
    if not in_track.any():
        return TrackConsistency(0, 0, 0.0)
    image_ids = sorted(num_keypoints)
    image_of = np.repeat(np.arange(len(image_ids)), [num_keypoints[i] for i in image_ids])
    sizes = np.bincount(labels[in_track])
    distinct = np.unique(np.stack([labels[in_track], image_of[in_track]], axis=1), axis=0)
    images_per_track = np.bincount(distinct[:, 0], minlength=sizes.size)
    return TrackConsistency(int(sizes.size), int((sizes > images_per_track).sum()),
                            float(sizes.mean()))


def compute_ground_truth_fundamental(ground_truth, name1: str, name2: str) -> np.ndarray:
    """F with x2^T F x1 = 0 for pixel coordinates, from two posed ground-truth images."""
    image1 = ground_truth.find_image_with_name(name1)
    image2 = ground_truth.find_image_with_name(name2)
    k1 = np.asarray(ground_truth.cameras[image1.camera_id].calibration_matrix())
    k2 = np.asarray(ground_truth.cameras[image2.camera_id].calibration_matrix())
    p1, p2 = image1.cam_from_world(), image2.cam_from_world()
    r1, t1 = np.asarray(p1.rotation.matrix()), np.asarray(p1.translation)
    r2, t2 = np.asarray(p2.rotation.matrix()), np.asarray(p2.translation)
    rotation = r2 @ r1.T
    translation = t2 - rotation @ t1
    skew = np.array([[0, -translation[2], translation[1]],
                     [translation[2], 0, -translation[0]],
                     [-translation[1], translation[0], 0]])
    return np.linalg.inv(k2).T @ skew @ rotation @ np.linalg.inv(k1)


def measure_symmetric_epipolar_distance(fundamental: np.ndarray, points1: np.ndarray,
                                        points2: np.ndarray) -> np.ndarray:
    """(M,) mean of the distances of x2 to F x1 and of x1 to F^T x2, in pixels."""
    h1 = np.c_[points1, np.ones(len(points1))]
    h2 = np.c_[points2, np.ones(len(points2))]
    line2 = h1 @ fundamental.T
    line1 = h2 @ fundamental
    residual = np.abs(np.sum(h2 * line2, axis=1))
    d2 = residual / np.maximum(np.hypot(line2[:, 0], line2[:, 1]), 1e-12)
    d1 = residual / np.maximum(np.hypot(line1[:, 0], line1[:, 1]), 1e-12)
    return 0.5 * (d1 + d2)


def measure_track_epipolar_errors(labels: np.ndarray, image_index: np.ndarray,
                                  points: np.ndarray, image_names: list[str],
                                  ground_truth) -> tuple[np.ndarray, np.ndarray]:
    """Mean epipolar distance of every track (Eq. 9 of the game-theoretic paper).

    The error of a track is the mean, over all ordered pairs of its features in different
    images, of the distance of one feature to the epipolar line of the other under the
    ground-truth cameras (the mean of the symmetric distance over unordered pairs).

    Parameters
    ----------
    labels : (N,) int
        Track of every feature (-1 none).
    image_index : (N,) int
    points : (N, 2) float
        Pixel coordinates.
    image_names : list of str
        Name of each image index, matched to the ground truth by name.

    Returns
    -------
    errors : (T,) float64
        Per track, nan where no pair of its images is in the ground truth.
    pair_errors : (M,) float64
        Symmetric epipolar distance of every pairwise match the tracks induce.
    """
    from .tracks import tracks_to_pair_matches

    labels = np.asarray(labels)
    num_tracks = int(labels.max()) + 1 if labels.size and labels.max() >= 0 else 0
    feature = np.arange(labels.size)
    pairs = tracks_to_pair_matches(labels, image_index, feature, check=False)
    truth = {image.name for image in ground_truth.images.values() if image.has_pose}
    sums = np.zeros(num_tracks)
    counts = np.zeros(num_tracks)
    pair_errors = np.full(pairs.num_matches, np.nan)
    for p, (i1, i2, matches) in enumerate(pairs):
        if image_names[i1] not in truth or image_names[i2] not in truth:
            continue
        fundamental = compute_ground_truth_fundamental(ground_truth, image_names[i1],
                                                       image_names[i2])
        f1, f2 = matches[:, 0].astype(np.int64), matches[:, 1].astype(np.int64)
        distance = measure_symmetric_epipolar_distance(fundamental, points[f1], points[f2])
        pair_errors[pairs.offsets[p]:pairs.offsets[p + 1]] = distance
        np.add.at(sums, labels[f1], distance)
        np.add.at(counts, labels[f1], 1)
    with np.errstate(invalid="ignore"):
        errors = sums / counts
    return errors, pair_errors


@dataclass
class TrackAccuracy:
    num_tracks: int
    num_correct_tracks: int
    num_matches: int
    num_correct_matches: int
    threshold: float

    @property
    def correct_track_ratio(self) -> float:
        return self.num_correct_tracks / self.num_tracks if self.num_tracks else 0.0

    @property
    def match_precision(self) -> float:
        return self.num_correct_matches / self.num_matches if self.num_matches else 0.0


def measure_track_accuracy(labels, image_index, points, image_names, ground_truth,
                           threshold: float = 3.0) -> TrackAccuracy:
    """Correct-track ratio (Eq. 9 below ``threshold`` px) and match precision of tracks."""
    errors, pair_errors = measure_track_epipolar_errors(labels, image_index, points, image_names,
                                                        ground_truth)
    known = np.isfinite(errors)
    known_pairs = np.isfinite(pair_errors)
    return TrackAccuracy(int(known.sum()), int((errors[known] < threshold).sum()),
                         int(known_pairs.sum()), int((pair_errors[known_pairs] < threshold).sum()),
                         threshold)


def label_components(num_keypoints: dict[int, int],
                     pair_matches: dict[tuple[int, int], np.ndarray],
                     image_ids=None) -> np.ndarray:
    """Tracks of a pairwise matcher: connected components of its match graph.

    Returns (N,) labels over the features of all images, the images in the order of
    ``image_ids`` (default: by id; pass a FeatureSet's ``image_ids`` for its rows, which
    :func:`~colmap_multimatch.database.read_feature_set` gives in name order), keypoints
    as stored; -1 for features in no match. Matches of images not in ``image_ids`` (a
    FeatureSet's skipped images) are left out.
    """
    image_ids = sorted(num_keypoints) if image_ids is None else [int(i) for i in image_ids]
    offset, start = {}, 0
    for image_id in image_ids:
        offset[image_id] = start
        start += int(num_keypoints[image_id])
    rows, cols = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for (id1, id2), matches in pair_matches.items():
        if id1 not in offset or id2 not in offset:
            continue
        matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
        rows.append(matches[:, 0] + offset[id1])
        cols.append(matches[:, 1] + offset[id2])
    return label_match_components(np.concatenate(rows), np.concatenate(cols), start)


def measure_pairwise_match_accuracy(features, pair_matches: dict[tuple[int, int], np.ndarray],
                                    ground_truth, threshold: float = 3.0) -> tuple[int, int]:
    """(matches, correct matches) of pairwise matches under the ground-truth epipolar geometry.

    Parameters
    ----------
    features : FeatureSet
        Keypoints of the database the matches index into.
    pair_matches : {(image_id1, image_id2): (M, 2) keypoint indices}
    """
    index_of = {int(image_id): i for i, image_id in enumerate(features.image_ids)}
    truth = {image.name for image in ground_truth.images.values() if image.has_pose}
    total = correct = 0
    for (id1, id2), matches in pair_matches.items():
        i1, i2 = index_of.get(int(id1)), index_of.get(int(id2))
        if i1 is None or i2 is None:
            continue
        name1, name2 = features.image_names[i1], features.image_names[i2]
        if name1 not in truth or name2 not in truth:
            continue
        matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
        points1 = features.keypoints[features.offsets[i1] + matches[:, 0], :2]
        points2 = features.keypoints[features.offsets[i2] + matches[:, 1], :2]
        distance = measure_symmetric_epipolar_distance(
            compute_ground_truth_fundamental(ground_truth, name1, name2), points1, points2)
        total += len(matches)
        correct += int((distance < threshold).sum())
    return total, correct


def evaluate_matches(database_path, image_path, output_path, ground_truth=None, *,
                     features=None, mapping_options=None, progress: bool = False,
                     mapper="incremental", models=None, calibrate=False) -> dict:
    """One matcher's result on a matched database: the per-method row of ``compare`` and of
    ``scripts/benchmark.py`` (which adds only what needs a child process: time, memory).

    Runs pycolmap's incremental mapping into ``output_path`` and scores the database and
    the largest model (most registered images; the one model every figure below refers to).
    Every figure is defined once, here (docs/metrics.md):

    - ``pairs_written`` / ``matches_written``: image pairs with matches, and the matches, as
      the matcher wrote them (the ``matches`` table);
    - ``verified_pairs`` / ``inlier_matches``: what COLMAP's verification kept
      (``two_view_geometries``);
    - ``tracks``, ``conflicted_tracks``, ``conflicted_share``, ``mean_track_length``,
      ``track_length_histogram``: connected components of the inlier matches (the tracks the
      mapper sees), conflicted = two features of one image;
    - ``registered`` / ``images``, ``points3D``, ``model_mean_track_length``,
      ``reprojection_error``, ``observations_per_image``: of the largest model; ``models``:
      how many; ``seconds_mapping``;
    - with a ground truth: ``raw_precision`` (written matches within 3 px of the true
      epipolar lines) and ``correct_matches``, ``inlier_precision`` (the same of the inlier
      matches), ``correct_track_ratio`` (Eq. 9 of the game-theoretic paper on the written
      tracks: components of the written matches), ``verified_correct_track_ratio`` (the
      same of the tracks of the inlier matches, what the mapper uses), ``auc``
      {"1","3","5","10"} and ``pose_errors_deg`` (relative-pose errors of the largest model,
      see compute_pose_auc).

    ``features`` is the database's FeatureSet if already read. ``mapper`` names the mapper
    (mapping.Mapper: incremental, or global with ``mapping_options`` as its pipeline's and
    ``calibrate`` as mapping.global_mapping's);
    ``models`` = ({index: Reconstruction}, seconds) of a mapping already run (the benchmark
    maps in a child process) replaces the mapping here.

    Returns
    -------
    (row, model) : the figures (dict), and the largest pycolmap.Reconstruction (or None).
    """
    from . import database as db
    from .mapping import map_database, summarize_model

    num_keypoints, inliers = db.read_verified_matches(database_path)
    raw = db.read_raw_matches(database_path)
    verified_labels = label_components(num_keypoints, inliers)
    consistency = measure_track_consistency(num_keypoints, inliers, labels=verified_labels)
    histogram = histogram_track_lengths(verified_labels)
    row = {"pairs_written": len(raw),
           "matches_written": int(sum(len(m) for m in raw.values())),
           "verified_pairs": len(inliers),
           "inlier_matches": int(sum(len(m) for m in inliers.values())),
           "tracks": consistency.num_tracks,
           "conflicted_tracks": consistency.num_conflicted_tracks,
           "conflicted_share": consistency.conflicted_share,
           "mean_track_length": consistency.mean_track_length,
           "track_length_histogram": histogram}
    if models is not None:
        reconstructions, seconds = models
        models = sorted((summarize_model(index, rec, len(num_keypoints))
                         for index, rec in reconstructions.items()),
                        key=lambda s: (-s.num_registered_images, -s.num_points3D))
    else:
        reconstructions, models, seconds = map_database(
            database_path, image_path, output_path, mapper, options=mapping_options,
            calibrate=calibrate, progress=progress)
    best_model = models[0] if models else None
    best = reconstructions[best_model.index] if best_model else None
    row.update(models=len(models), seconds_mapping=seconds,
               registered=best_model.num_registered_images if best_model else 0,
               images=best_model.num_images if best_model else len(num_keypoints),
               points3D=best_model.num_points3D if best_model else 0,
               model_mean_track_length=best_model.mean_track_length if best_model else 0.0,
               reprojection_error=best_model.mean_reprojection_error if best_model else None,
               observations_per_image=(best_model.mean_observations_per_image
                                       if best_model else None),
               model_summaries=[m.todict() for m in models])
    if ground_truth is not None:
        if features is None:
            features = db.read_feature_set(database_path)
        written, correct = measure_pairwise_match_accuracy(features, raw, ground_truth)
        total_inliers, correct_inliers = measure_pairwise_match_accuracy(features, inliers,
                                                                         ground_truth)
        tracks, verified_tracks = (
            measure_track_accuracy(label_components(num_keypoints, matches, features.image_ids),
                                   features.image_index, features.keypoints[:, :2],
                                   features.image_names, ground_truth)
            for matches in (raw, inliers))
        errors = measure_relative_pose_errors(best, ground_truth)
        row.update(raw_precision=correct / written if written else 0.0,
                   correct_matches=correct,
                   inlier_precision=correct_inliers / total_inliers if total_inliers else 0.0,
                   correct_track_ratio=tracks.correct_track_ratio,
                   verified_correct_track_ratio=verified_tracks.correct_track_ratio,
                   auc={str(t): v for t, v in compute_pose_auc(errors).items()},
                   pose_errors_deg=[float(e) for e in errors])
    return row, best


__getattr__ = deprecated_aliases(globals())
