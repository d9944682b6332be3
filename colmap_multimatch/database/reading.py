"""Reading a COLMAP database: the FeatureSet the matcher works on, and the tables a
benchmark or test inspects."""

from __future__ import annotations

import logging
import os

import numpy as np
import pycolmap

from .._deprecation import deprecated_aliases
from ..features import FeatureSet
from .connection import open_database, query_without_writing

logger = logging.getLogger(__name__)


def read_feature_set(database_path: str | os.PathLike, *, label: str | os.PathLike | None = None,
                     memmap_path: str | os.PathLike | None = None,
                     max_memory_bytes: int = 0) -> FeatureSet:
    """All keypoints and descriptors of a COLMAP database.

    ``label`` names the database in messages (the user's path when reading a staged copy).
    The images come in name order (``FeatureSet.image_ids`` gives their ids), so that the
    matches do not depend on how the extraction numbered them. The features are read image
    by image into arrays allocated once for the whole
    collection (never a list of per-image arrays and a stacked copy beside it). With
    ``max_memory_bytes`` > 0, descriptors that would take more than half of it go to a
    memory-mapped file at ``memmap_path`` instead (the caller removes it).

    Images without keypoints or descriptors (or with differing counts) are skipped with a
    warning and listed in ``FeatureSet.skipped_images``.

    Raises
    ------
    FileNotFoundError
        No such database file.
    ValueError
        No images, no descriptors anywhere, or descriptors of mixed dimensions.
    """
    name = str(label if label is not None else database_path)
    try:
        return _read_feature_set(database_path, name, memmap_path, max_memory_bytes)
    except (RuntimeError, ValueError) as error:
        if "Check failed" not in str(error):
            raise
        raise ValueError(f"{name!r} is malformed ({' '.join(str(error).split())}): extract its "
                         "features again (colmap feature_extractor)") from error


def _read_feature_set(database_path: str | os.PathLike, name: str, memmap_path,
                      max_memory_bytes: int) -> FeatureSet:
    with open_database(database_path) as database:
        # In name order, not id order: COLMAP's threaded extraction numbers the images as
        # they finish, and the matcher (the quantiser's sample, ties) follows the rows' order,
        # so the same images would otherwise match a little differently from run to run.
        images = sorted(database.read_all_images(), key=lambda image: image.name)
        if not images:
            raise ValueError(f"the database {name!r} holds no images: "
                             "run feature extraction first (colmap feature_extractor)")
        cameras = {camera.camera_id: camera for camera in database.read_all_cameras()}
        # First the counts (no feature is read): which images are kept, and the sizes.
        kept, counts, skipped = [], [], []
        for image in images:
            reason = None
            if not database.exists_descriptors(image.image_id):
                reason = "no descriptors"
            elif not database.exists_keypoints(image.image_id):
                reason = "no keypoints"
            else:
                num_descriptors = database.num_descriptors_for_image(image.image_id)
                num_keypoints = database.num_keypoints_for_image(image.image_id)
                if num_descriptors == 0:
                    reason = "no descriptors"
                elif num_keypoints != num_descriptors:
                    reason = f"{num_keypoints} keypoints but {num_descriptors} descriptors"
            if reason is not None:
                logger.warning("skipping image %r: %s", image.name, reason)
                skipped.append(image.name)
                continue
            kept.append(image)
            counts.append(num_descriptors)
        if not kept:
            raise ValueError(f"none of the {len(images)} images in {name!r} has "
                             "descriptors: run feature extraction first (colmap feature_extractor)")
        builder = None
        focal_lengths = []
        kinds = set()
        for index, image in enumerate(kept):
            stored = database.read_descriptors(image.image_id)
            kinds.add(stored.type)
            if len(kinds) > 1:
                raise ValueError(f"descriptors of mixed extractors in {name!r}: "
                                 f"{' and '.join(sorted(k.name for k in kinds))} (image "
                                 f"{image.name!r}); extract all images' features with one "
                                 "extractor")
            image_descriptors = to_descriptor_rows(stored)
            if builder is None:
                # SIFT's uint8 rows stay uint8 (a quarter of float32), normalised on use.
                builder = FeatureSet.builder(
                    counts, image_descriptors.shape[1], memmap_path=memmap_path,
                    max_memory_bytes=max_memory_bytes,
                    raw_dtype=np.uint8 if image_descriptors.dtype == np.uint8 else None)
            elif image_descriptors.shape[1] != builder.dim:
                _raise_mixed_dimensions(database, kept, name)
            elif builder.norms is not None and image_descriptors.dtype != np.uint8:
                raise ValueError(f"descriptors of mixed types in {name!r}: uint8 and "
                                 f"{image_descriptors.dtype} (image {image.name!r}); extract "
                                 "all images' features with one extractor")
            image_keypoints = np.asarray(database.read_keypoints(image.image_id))
            camera = cameras.get(image.camera_id)
            _check_keypoints(image_keypoints, camera, image.name, name)
            if camera is None:
                normalized = image_keypoints[:, :2].astype(np.float64)
                focal_lengths.append(1.0)
            else:
                normalized = np.asarray(camera.cam_from_img(
                    image_keypoints[:, :2].astype(np.float64)), dtype=np.float64)
                focal_lengths.append(float(camera.mean_focal_length()))
            builder.add(index, image_descriptors, image_keypoints, normalized)
    return builder.build(image_ids=[image.image_id for image in kept],
                         camera_ids=[image.camera_id for image in kept],
                         image_names=[image.name for image in kept], skipped_images=skipped,
                         focal_lengths=focal_lengths)


def _check_keypoints(keypoints: np.ndarray, camera, image: str, name: str) -> None:
    """ValueError naming the image if a keypoint is not finite or lies outside its camera's
    image (COLMAP's pixel coordinates: 0 to width, 0 to height; one pixel of slack)."""
    finite = np.isfinite(keypoints).all(axis=1)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{name!r}: image {image!r} has a keypoint that is not finite (row "
                         f"{row}: {keypoints[row].tolist()}): extract its features again")
    if camera is None or not len(keypoints):
        return
    x, y = keypoints[:, 0], keypoints[:, 1]
    outside = (x < -1) | (y < -1) | (x > camera.width + 1) | (y > camera.height + 1)
    if outside.any():
        row = int(np.flatnonzero(outside)[0])
        raise ValueError(f"{name!r}: image {image!r} has a keypoint at ({x[row]:g}, "
                         f"{y[row]:g}), outside its {camera.width} x {camera.height} image "
                         f"(row {row}): extract its features again, or fix its camera's size")


def to_descriptor_rows(descriptors: pycolmap.FeatureDescriptors) -> np.ndarray:
    """One image's descriptors as the matcher compares them. SIFT's uint8 rows as stored (and
    the rows of a database that records no extractor); learned descriptors (ALIKED, LoMa),
    which COLMAP stores as the bytes of their float32 rows, as those float32 rows: read as
    bytes, a 128-D ALIKED row would be 512 meaningless uint8 values."""
    if descriptors.type in (pycolmap.FeatureExtractorType.SIFT,
                            pycolmap.FeatureExtractorType.UNDEFINED):
        return np.asarray(descriptors.data)
    return np.asarray(descriptors.to_float().data)


def _raise_mixed_dimensions(database, kept, name: str):
    dims: dict[int, list[str]] = {}
    for image in kept:
        dim = int(to_descriptor_rows(database.read_descriptors(image.image_id)).shape[1])
        dims.setdefault(dim, []).append(image.name)
    found = "; ".join(f"{dim}-D in {len(names)} images (e.g. {names[0]!r})"
                      for dim, names in sorted(dims.items()))
    raise ValueError(f"descriptors of mixed dimensions in {name!r}: {found}")


def read_written_tracks(database_path: str | os.PathLike, features: FeatureSet, *,
                        label: str | os.PathLike | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tracks a matched database holds, for add mode: (N,) labels of ``features`` (the
    database's own FeatureSet), components of the ``matches`` table's rows (-1 for
    features in none); (I,) bool, the new images: those in no row of ``matches`` or
    ``two_view_geometries``; and (P, 2) the image indices of the pairs with matches.

    Raises
    ------
    ValueError
        A row refers to an image the database no longer holds (or holds without
        features), or to a keypoint past its image's count: the database changed since
        it was matched, and its matches no longer fit.
    """
    from ..tracks import label_match_components

    name = str(label if label is not None else database_path)
    index_of = {int(image_id): i for i, image_id in enumerate(features.image_ids)}
    counts = np.diff(features.offsets)
    matched = np.zeros(features.num_images, bool)
    firsts, seconds = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    pairs = []
    with open_database(database_path) as database:
        pair_ids, matches = database.read_all_matches()
    geometry_ids = [pair_id for (pair_id,) in query_without_writing(
        database_path, "SELECT pair_id FROM two_view_geometries")]
    for pair_id in geometry_ids:
        for image_id in pycolmap.pair_id_to_image_pair(pair_id):
            if int(image_id) in index_of:
                matched[index_of[int(image_id)]] = True
    for pair_id, pair in zip(pair_ids, matches):
        image_ids = [int(i) for i in pycolmap.pair_id_to_image_pair(pair_id)]
        missing = [i for i in image_ids if i not in index_of]
        if missing:
            raise ValueError(
                f"{name!r} holds matches of image id {missing[0]}, which it no longer holds "
                "(or holds without features): images were removed or re-extracted since it "
                "was matched, so its matches no longer fit; match it again with --overwrite")
        one, two = index_of[image_ids[0]], index_of[image_ids[1]]
        matched[[one, two]] = True
        pair = np.asarray(pair, np.int64).reshape(-1, 2)
        if not pair.size:
            continue
        if pair[:, 0].max() >= counts[one] or pair[:, 1].max() >= counts[two]:
            raise ValueError(
                f"{name!r}: the matches of images {features.image_names[one]!r} and "
                f"{features.image_names[two]!r} refer to keypoints those images no longer "
                "have: their features were extracted again since matching; match the "
                "database again with --overwrite")
        pairs.append((one, two))
        firsts.append(features.offsets[one] + pair[:, 0])
        seconds.append(features.offsets[two] + pair[:, 1])
    labels = label_match_components(np.concatenate(firsts), np.concatenate(seconds),
                                    features.num_features)
    return labels, ~matched, np.asarray(pairs, np.int64).reshape(-1, 2)


def count_existing_matches(database_path: str | os.PathLike) -> tuple[int, int]:
    """(rows in the matches table, rows in two_view_geometries), read without writing.

    Every row counts, empty ones too: COLMAP keys both tables by image pair, so a pair that
    has any row cannot be written again without replacing it.
    """
    ((pairs, geometries),) = query_without_writing(
        database_path,
        "SELECT (SELECT COUNT(*) FROM matches), (SELECT COUNT(*) FROM two_view_geometries)")
    return pairs, geometries


def read_image_names(database_path: str | os.PathLike) -> list[str]:
    """Names of the images of a database, read without writing to it."""
    return [name for (name,) in query_without_writing(database_path, "SELECT name FROM images")]


def read_image_ids_and_names(database_path: str | os.PathLike) -> list[tuple[int, str]]:
    """(image_id, name) of every image of a database, read without writing to it."""
    return [(int(i), name) for i, name in
            query_without_writing(database_path, "SELECT image_id, name FROM images")]


def read_verified_image_pairs(database_path: str | os.PathLike, min_num_inliers: int = 1
                              ) -> np.ndarray:
    """(P, 2) image ids of the pairs whose two-view geometry holds at least
    ``min_num_inliers`` inlier matches, read without writing to the database."""
    rows = query_without_writing(
        database_path, "SELECT pair_id FROM two_view_geometries WHERE rows >= "
        f"{max(1, int(min_num_inliers))}")
    pair_ids = np.array([pair_id for (pair_id,) in rows], dtype=np.int64)
    # COLMAP's pair id: image_id1 * kMaxNumImages + image_id2, kMaxNumImages = 2^31 - 1.
    second = pair_ids % 2147483647
    return np.stack([(pair_ids - second) // 2147483647, second], axis=1)


def read_raw_matches(database_path: str | os.PathLike) -> dict[tuple[int, int], np.ndarray]:
    """The matches table: {(image_id1, image_id2): (M, 2) keypoint indices}."""
    with open_database(database_path) as database:
        pair_ids, matches = database.read_all_matches()
        return {tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id)): np.asarray(m)
                for pair_id, m in zip(pair_ids, matches) if len(m)}


def read_verified_matches(database_path: str | os.PathLike
                          ) -> tuple[dict[int, int], dict[tuple[int, int], np.ndarray]]:
    """Keypoint counts per image id, and the inlier matches of every verified pair."""
    with open_database(database_path) as database:
        num_keypoints = {image.image_id: database.num_keypoints_for_image(image.image_id)
                         for image in database.read_all_images()}
        pair_ids, geometries = database.read_two_view_geometries()
        inliers = {}
        for pair_id, geometry in zip(pair_ids, geometries):
            matches = np.asarray(geometry.inlier_matches)
            if matches.size:
                inliers[tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))] = matches
    return num_keypoints, inliers


__getattr__ = deprecated_aliases(globals())
