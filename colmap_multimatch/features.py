"""FeatureSet: every descriptor of a collection, stacked, with where it came from.

The database module fills it from a COLMAP database; the matchers only see its arrays.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numba
import numpy as np

logger = logging.getLogger(__name__)


class UnitRows:
    """Descriptors kept as COLMAP stores them (SIFT: uint8, 128 bytes a row instead of 512)
    with their L2 norms; rows come out as float32 unit vectors, the very values of
    normalising a float32 copy (the same conversion and division, row by row).

    Indexing with rows (an integer, a slice, an index array) gives those rows;
    ``np.asarray`` gives the whole (N, D) float32 array (made on demand: the game and the
    exact search take it); any other indexing works on that array.
    """

    dtype = np.dtype(np.float32)
    ndim = 2

    def __init__(self, raw: np.ndarray, norms: np.ndarray) -> None:
        self.raw = raw  # (N, D) as stored
        self.norms = norms  # (N, 1) float32, 1 where a row is all zeros

    @property
    def shape(self) -> tuple[int, int]:
        return self.raw.shape

    @property
    def nbytes(self) -> int:
        return self.raw.nbytes + self.norms.nbytes

    def __len__(self) -> int:
        return self.raw.shape[0]

    def rows(self, index) -> np.ndarray:
        block = np.asarray(self.raw[index], dtype=np.float32)
        block /= self.norms[index]
        return block

    def __getitem__(self, index):
        if isinstance(index, (slice, list, np.ndarray, int, np.integer)):
            return self.rows(index)
        return np.asarray(self)[index]

    def __array__(self, dtype=None, copy=None):
        full = self.rows(slice(None))
        return full if dtype is None else full.astype(dtype, copy=False)


@dataclass(frozen=True)
class FeatureSet:
    """All features of a collection of images.

    Attributes
    ----------
    descriptors : (N, D) float32, or UnitRows
        Descriptors, rows L2-normalised (SIFT uint8 rows have norm ~512; after
        normalisation descriptor distances lie in [0, sqrt(2)]). Read from a database,
        SIFT's uint8 rows stay uint8 (:class:`UnitRows`) and come out normalised.
    image_index : (N,) int32
        Index into ``image_ids`` of the image each feature belongs to.
    keypoint_index : (N,) int32
        Row of the feature in its image's keypoint table (the index COLMAP matches use).
    keypoints : (N, 4) float32
        x, y (pixels, COLMAP convention: origin at the top-left corner of the image),
        scale (pixels) and orientation (radians).
    offsets : (I + 1,) int64
        Features of image ``i`` are rows ``offsets[i]:offsets[i + 1]``.
    image_ids, camera_ids : (I,) int64
        COLMAP ids, sorted by image id (so image index order is COLMAP's pair order).
    image_names : list of str
    skipped_images : list of str
        Names of database images without keypoints or descriptors.
    normalized_coords : (N, 2) float64
        Keypoints in normalised camera coordinates (the camera model undone); the pixel
        coordinates where the cameras are unknown.
    focal_lengths : (I,) float64
        Mean focal length of each image's camera in pixels (1 where unknown).
    """

    descriptors: np.ndarray
    image_index: np.ndarray
    keypoint_index: np.ndarray
    keypoints: np.ndarray
    offsets: np.ndarray
    image_ids: np.ndarray
    camera_ids: np.ndarray
    image_names: list[str]
    skipped_images: list[str] = field(default_factory=list)
    normalized_coords: np.ndarray | None = None
    focal_lengths: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.normalized_coords is None:
            object.__setattr__(self, "normalized_coords",
                               self.keypoints[:, :2].astype(np.float64))
        if self.focal_lengths is None:
            object.__setattr__(self, "focal_lengths", np.ones(self.image_ids.shape[0]))

    @property
    def scales_normalized(self) -> np.ndarray:
        """(N,) keypoint scale in units of its camera's focal length."""
        return (self.keypoints[:, 2].astype(np.float64)
                / self.focal_lengths[self.image_index]).clip(min=1e-12)

    @property
    def num_features(self) -> int:
        return int(self.offsets[-1])

    @property
    def num_images(self) -> int:
        return int(self.image_ids.shape[0])

    def images(self, images: np.ndarray) -> tuple[FeatureSet, np.ndarray]:
        """The FeatureSet of some of the images (indices, increasing), and its rows in this
        one. Descriptors kept as stored stay so (their rows copied)."""
        images = np.asarray(images, np.int64)
        counts = np.diff(self.offsets)[images]
        rows = (np.repeat(self.offsets[images] - np.cumsum(np.r_[0, counts[:-1]]), counts)
                + np.arange(int(counts.sum())))
        descriptors = self.descriptors
        descriptors = (UnitRows(np.asarray(descriptors.raw[rows]), descriptors.norms[rows])
                       if isinstance(descriptors, UnitRows) else np.asarray(descriptors[rows]))
        subset = FeatureSet(
            descriptors=descriptors,
            image_index=np.repeat(np.arange(images.size, dtype=np.int32), counts),
            keypoint_index=self.keypoint_index[rows], keypoints=self.keypoints[rows],
            offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
            image_ids=self.image_ids[images], camera_ids=self.camera_ids[images],
            image_names=[self.image_names[i] for i in images],
            normalized_coords=self.normalized_coords[rows],
            focal_lengths=self.focal_lengths[images])
        return subset, rows

    @classmethod
    def from_arrays(cls, descriptors_per_image, keypoints_per_image=None, *, image_ids=None,
                    camera_ids=None, image_names=None, skipped_images=(),
                    normalized_coords_per_image=None, focal_lengths=None) -> FeatureSet:
        """Stack per-image arrays into a FeatureSet.

        Parameters
        ----------
        descriptors_per_image : sequence of (K_i, D) arrays
            Any real dtype; rows are L2-normalised here (all-zero rows stay zero).
        keypoints_per_image : sequence of (K_i, C) arrays, optional
            COLMAP keypoint rows: C = 2 (x, y), 4 (x, y, scale, orientation) or
            6 (x, y, a11, a12, a21, a22). Missing: zeros.
        """
        num_images = len(descriptors_per_image)
        dims = {np.asarray(d).shape[1] for d in descriptors_per_image if np.asarray(d).ndim == 2}
        if len(dims) > 1:
            raise ValueError(f"descriptors of mixed dimensions: {sorted(dims)}")
        counts = [len(d) for d in descriptors_per_image]
        if keypoints_per_image is not None and [len(k) for k in keypoints_per_image] != counts:
            raise ValueError("keypoints and descriptors differ in count")
        builder = cls.builder(counts, dims.pop() if dims else 128,
                              with_coords=normalized_coords_per_image is not None)
        for i in range(num_images):
            builder.add(i, descriptors_per_image[i],
                        None if keypoints_per_image is None else keypoints_per_image[i],
                        None if normalized_coords_per_image is None
                        else normalized_coords_per_image[i])
        return builder.build(image_ids=image_ids, camera_ids=camera_ids,
                             image_names=image_names, skipped_images=skipped_images,
                             focal_lengths=focal_lengths)

    @classmethod
    def builder(cls, counts, dim: int, *, memmap_path=None, max_memory_bytes: int = 0,
                with_coords: bool = True, raw_dtype=None) -> FeatureSetBuilder:
        """A :class:`FeatureSetBuilder` for images of ``counts`` features of ``dim``-D."""
        return FeatureSetBuilder(counts, dim, memmap_path=memmap_path,
                                 max_memory_bytes=max_memory_bytes, with_coords=with_coords,
                                 raw_dtype=raw_dtype)


class FeatureSetBuilder:
    """A FeatureSet filled image by image into arrays allocated once for the collection.

    The descriptors (the bulk: 4 D bytes per feature) go to a memory-mapped file at
    ``memmap_path`` when they would take more than half of ``max_memory_bytes`` (> 0);
    the page cache then holds what the machine has room for.
    """

    def __init__(self, counts, dim: int, *, memmap_path=None, max_memory_bytes: int = 0,
                 with_coords: bool = True, raw_dtype=None) -> None:
        counts = np.asarray(counts, dtype=np.int64)
        self.dim = int(dim)
        self.offsets = np.zeros(counts.size + 1, dtype=np.int64)
        np.cumsum(counts, out=self.offsets[1:])
        total = int(self.offsets[-1])
        # raw_dtype (uint8 for SIFT): rows kept as given, with their norms (UnitRows);
        # else float32 unit rows.
        dtype = np.dtype(raw_dtype if raw_dtype is not None else np.float32)
        size = total * self.dim * dtype.itemsize
        if max_memory_bytes > 0 and size > max_memory_bytes // 2 and memmap_path is not None:
            logger.info("descriptors (%.1f GiB) memory-mapped at %s", size / 2**30, memmap_path)
            self.values = np.lib.format.open_memmap(memmap_path, mode="w+", dtype=dtype,
                                                    shape=(total, self.dim))
        else:
            self.values = np.empty((total, self.dim), dtype=dtype)
        self.norms = np.ones((total, 1), np.float32) if raw_dtype is not None else None
        self.keypoints = np.zeros((total, 4), dtype=np.float32)
        self.normalized = np.empty((total, 2), dtype=np.float64) if with_coords else None

    @property
    def descriptors(self):
        return self.values if self.norms is None else UnitRows(self.values, self.norms)

    def add(self, index: int, descriptors, keypoints=None, normalized_coords=None) -> None:
        """Image ``index``'s rows: descriptors of any real dtype, L2-normalised here
        (all-zero rows stay zero); COLMAP keypoint rows (2, 4 or 6 columns; zeros if None);
        keypoints in normalised camera coordinates (the pixels if None)."""
        start, stop = self.offsets[index], self.offsets[index + 1]
        given = np.asarray(descriptors).reshape(-1, self.dim)
        if self.norms is not None and given.dtype == np.uint8:
            # Stored as given; the norms straight from the bytes (no float copy of the rows).
            self.values[start:stop] = given
            _uint8_row_norms(np.ascontiguousarray(given), self.norms[start:stop, 0])
        else:
            block = given.astype(np.float32)
            norms = np.linalg.norm(block, axis=1, keepdims=True)
            norms = np.where(norms > 0, norms, np.float32(1.0))
            if self.norms is None:
                block /= norms
                self.values[start:stop] = block
            else:
                self.values[start:stop] = given
                self.norms[start:stop] = norms
        if keypoints is not None:
            self.keypoints[start:stop] = keypoints_from_colmap(keypoints)
        if self.normalized is not None:
            self.normalized[start:stop] = (self.keypoints[start:stop, :2]
                                           if normalized_coords is None else
                                           np.asarray(normalized_coords,
                                                      np.float64).reshape(-1, 2))

    def build(self, *, image_ids=None, camera_ids=None, image_names=None, skipped_images=(),
              focal_lengths=None) -> FeatureSet:
        num_images = self.offsets.size - 1
        counts = np.diff(self.offsets)
        image_index = np.repeat(np.arange(num_images, dtype=np.int32), counts)
        keypoint_index = (np.arange(int(self.offsets[-1]), dtype=np.int64)
                          - np.repeat(self.offsets[:-1], counts)).astype(np.int32)
        ids = np.arange(1, num_images + 1) if image_ids is None else np.asarray(image_ids)
        return FeatureSet(
            descriptors=self.descriptors,
            image_index=image_index,
            keypoint_index=keypoint_index,
            keypoints=self.keypoints,
            offsets=self.offsets,
            image_ids=ids.astype(np.int64),
            camera_ids=(np.ones(num_images) if camera_ids is None
                        else np.asarray(camera_ids)).astype(np.int64),
            image_names=(list(image_names) if image_names is not None
                         else [f"image{i}" for i in range(num_images)]),
            skipped_images=list(skipped_images),
            normalized_coords=self.normalized,
            focal_lengths=None if focal_lengths is None else np.asarray(focal_lengths, np.float64),
        )


@numba.njit(cache=True)
def _uint8_row_norms(rows, out):
    """``out[i]``: the L2 norm of uint8 row i (1 for an all-zero row), exact in integers."""
    for i in range(rows.shape[0]):
        total = 0
        for j in range(rows.shape[1]):
            value = np.int64(rows[i, j])
            total += value * value
        out[i] = np.float32(math.sqrt(total)) if total > 0 else np.float32(1.0)


def keypoints_from_colmap(rows: np.ndarray) -> np.ndarray:
    """COLMAP keypoint rows to (K, 4) float32 x, y, scale, orientation.

    Follows COLMAP's FeatureKeypoint: for the affine shape A = [[a11, a12], [a21, a22]],
    scale = (|A e1| + |A e2|) / 2 and orientation = atan2(a21, a11).

    Parameters
    ----------
    rows : (K, 2), (K, 4) or (K, 6) array
    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] not in (2, 4, 6):
        raise ValueError(f"keypoints must have 2, 4 or 6 columns, got shape {rows.shape}")
    out = np.zeros((rows.shape[0], 4), dtype=np.float32)
    out[:, :2] = rows[:, :2]
    if rows.shape[1] == 4:
        out[:, 2:] = rows[:, 2:]
    elif rows.shape[1] == 6:
        a11, a12, a21, a22 = rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5]
        out[:, 2] = 0.5 * (np.hypot(a11, a21) + np.hypot(a12, a22))
        out[:, 3] = np.arctan2(a21, a11)
    else:
        out[:, 2] = 1.0
    return out
