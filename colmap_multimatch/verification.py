"""Track verification: every feature of a track confirmed by more than two views.

Two-view epipolar geometry cannot tell a point from its repetition along the epipolar line:
two identical windows of one facade, seen by cameras moving along it, lie on the same
epipolar lines. A track's core (QuickMatch's tree, whose edges pass EC1) is distinctive in
descriptor space; the completion stages (the view graph's putative matches, guided matching,
track merging) join features under EC2 and EC3 alone, and there a repeated element can
enter. A feature stays in its track if

- two other features of the track, in images with a geometry to its image, put it on two
  epipolar lines that cross at ``min_angle`` or more: a third view fixes the point where
  two epipolar lines meet, which repetition along one line does not fake (the point
  transfer of three views); or
- its descriptor passes EC1 towards another feature of the track: the distance at most
  ``rho_edge`` times the smaller of their distinctiveness (the distance to the nearest
  other descriptor of their own images), which a repeated element within the image fails.

A feature that is neither leaves the track; tracks left shorter than ``min_track_length``
are dropped.

    tracks + view graph + descriptors -> verify_tracks -> tracks
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .geometry import EpipolarGate, find_pair_row, measure_pair_epipolar_distance
from .neighbors import compute_unit_distance2, split_stored_rows
from .tracks import check_tracks, drop_short_tracks


@numba.njit(cache=True)
def _line_normal(points, fundamentals, row, f, g, image_f, image_g):
    """Unit normal (a, b) of the epipolar line of feature g in the image of feature f."""
    fm = fundamentals[row]
    x, y = points[g, 0], points[g, 1]
    if image_g < image_f:  # F maps the lower image's points to lines in the higher
        a = fm[0, 0] * x + fm[0, 1] * y + fm[0, 2]
        b = fm[1, 0] * x + fm[1, 1] * y + fm[1, 2]
    else:
        a = fm[0, 0] * x + fm[1, 0] * y + fm[2, 0]
        b = fm[0, 1] * x + fm[1, 1] * y + fm[2, 1]
    norm = max(math.hypot(a, b), 1e-300)
    return a / norm, b / norm


@numba.njit(cache=True, parallel=True)
def confirmed_features(order, starts, image_index, points, keys, fundamentals, num_images,
                       max_error, raw, norms, distinctiveness, rho_edge, min_sin):
    """(N,) bool: the features of the tracks (``order[starts[t]:starts[t + 1]]`` the
    members of track t) that two crossing epipolar lines or EC1 confirm (module doc)."""
    keep = np.zeros(image_index.shape[0], np.bool_)
    for t in numba.prange(starts.shape[0] - 1):
        begin, end = starts[t], starts[t + 1]
        normals = np.empty((end - begin, 2))
        for i in range(begin, end):
            f = order[i]
            image_f = image_index[f]
            confirmed = False
            count = 0
            for j in range(begin, end):
                g = order[j]
                if g == f:
                    continue
                image_g = image_index[g]
                row = find_pair_row(keys, num_images, image_f, image_g)
                if row >= 0 and measure_pair_epipolar_distance(
                        points, fundamentals, row, f, g, image_f, image_g) <= max_error:
                    a, b = _line_normal(points, fundamentals, row, f, g, image_f, image_g)
                    for c in range(count):
                        if abs(a * normals[c, 1] - b * normals[c, 0]) >= min_sin:
                            confirmed = True
                            break
                    normals[count, 0] = a
                    normals[count, 1] = b
                    count += 1
                if confirmed:
                    break
            if not confirmed and rho_edge > 0:
                for j in range(begin, end):
                    g = order[j]
                    if g == f:
                        continue
                    bound = rho_edge * min(distinctiveness[f], distinctiveness[g])
                    if math.sqrt(compute_unit_distance2(raw, norms, f, raw, norms, g)) <= bound:
                        confirmed = True
                        break
            keep[f] = confirmed
    return keep


#: The kernels every run with the gate calls, compiled ahead on a first run.
KERNELS = [confirmed_features]


def verify_tracks(labels: np.ndarray, image_index: np.ndarray, gate: EpipolarGate,
                  descriptors, distinctiveness: np.ndarray | None, *, min_angle: float,
                  rho_edge: float, min_track_length: int = 2) -> np.ndarray:
    """``labels`` with the features that neither two crossing epipolar lines nor EC1
    confirm left out (-1), and tracks shorter than ``min_track_length`` dropped.

    ``descriptors`` is the FeatureSet's :class:`~colmap_multimatch.features.UnitRows` and
    ``distinctiveness`` the k-NN graph's; without them (or with ``rho_edge`` <= 0) only the
    epipolar lines confirm."""
    labels = np.asarray(labels)
    image_index = np.asarray(image_index, np.int64)
    member = np.flatnonzero(labels >= 0)
    if not member.size:
        return labels.copy()
    order = member[np.argsort(labels[member], kind="stable")]
    sorted_labels = labels[order]
    starts = np.flatnonzero(np.r_[True, sorted_labels[1:] != sorted_labels[:-1],
                                  True]).astype(np.int64)
    use_descriptors = (descriptors is not None and distinctiveness is not None
                       and len(descriptors) == labels.size and rho_edge > 0)
    if use_descriptors:
        raw, norms = split_stored_rows(descriptors)
        distinct = np.asarray(distinctiveness, np.float64)
    else:
        raw, norms = np.zeros((1, 1), np.uint8), np.ones(1)
        distinct = np.zeros(1)
    geometry = gate.geometry
    keep = confirmed_features(order.astype(np.int64), starts, image_index,
                              np.asarray(gate.points, np.float64), geometry.keys,
                              geometry.fundamentals, np.int64(geometry.num_images),
                              float(gate.max_error), raw, norms, distinct,
                              float(rho_edge if use_descriptors else -1.0),
                              math.sin(math.radians(min_angle)))
    verified = np.where(keep, labels, -1)
    verified = drop_short_tracks(verified, min_track_length)
    check_tracks(verified, image_index)
    return verified
