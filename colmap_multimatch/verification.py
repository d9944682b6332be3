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
are dropped. Then :func:`check_transfer` tests what crossing lines cannot, cameras in a row:
each feature of a track of 3 or more must lie where the point its strongest image pair
triangulates projects into its image (comment above :func:`check_transfer`). Last,
:func:`drop_shrunk_tracks` drops a track the two took more than a share of its features
from: what they keep agrees with the track's reference features, and where those are
themselves a mix of two points, so is the rest.

    tracks + view graph + descriptors -> verify_tracks -> check_transfer
        -> drop_shrunk_tracks -> tracks
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .geometry import EpipolarGate, find_pair_row, measure_pair_epipolar_distance
from .neighbors import compute_unit_distance2, split_stored_rows
from .tracks import check_tracks, count_track_lengths, drop_short_tracks, keep_tracks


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


def sort_track_members(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(order, starts), int64: the features in a track, by label (stable), and the bounds of
    each track's run, track t being ``order[starts[t]:starts[t + 1]]``."""
    member = np.flatnonzero(labels >= 0)
    if not member.size:
        return member.astype(np.int64), np.zeros(1, np.int64)
    order = member[np.argsort(labels[member], kind="stable")].astype(np.int64)
    sorted_labels = labels[order]
    starts = np.flatnonzero(np.r_[True, sorted_labels[1:] != sorted_labels[:-1],
                                  True]).astype(np.int64)
    return order, starts


# --- Point transfer through a third view -------------------------------------------------
#
# Cameras on one line (a trajectory along a facade) make every epipolar line of a point
# coincide: the crossing test above cannot confirm or reject a feature there, and a window
# repeated along the facade lies on the very line of the window it copies. The point a pair
# of views triangulates still projects to one place on that line in a third view. In the
# projective frame of a reference pair (its fundamental matrix, P_a = [I | 0],
# P_b = [[e_b]x F | e_b]) the track's point is triangulated; the third image's camera in that
# frame is resected (DLT, RANSAC) from every track the three images share; a feature
# farther than ``transfer_max_error`` pixels from its point's projection leaves the track.
# No calibration is needed: the frame is projective and the error is measured in pixels.


@numba.njit(cache=True)
def _normalizer(points):
    """(cx, cy, s): the centroid of an image's keypoints and their RMS distance / sqrt 2."""
    cx = 0.0
    cy = 0.0
    n = points.shape[0]
    for i in range(n):
        cx += points[i, 0]
        cy += points[i, 1]
    cx /= max(n, 1)
    cy /= max(n, 1)
    total = 0.0
    for i in range(n):
        total += (points[i, 0] - cx) ** 2 + (points[i, 1] - cy) ** 2
    s = math.sqrt(total / max(n, 1) / 2.0)
    return cx, cy, max(s, 1e-9)


@numba.njit(cache=True)
def image_normalizers(points, image_index, num_images):
    """(I, 3): each image's (cx, cy, s), normalised coordinates being (x - cx) / s."""
    out = np.zeros((num_images, 3))
    out[:, 2] = 1.0
    order = np.argsort(image_index, kind="mergesort")
    begin = 0
    while begin < order.shape[0]:
        image = image_index[order[begin]]
        end = begin
        while end < order.shape[0] and image_index[order[end]] == image:
            end += 1
        cx, cy, s = _normalizer(points[order[begin:end]])
        out[image, 0], out[image, 1], out[image, 2] = cx, cy, s
        begin = end
    return out


@numba.njit(cache=True)
def _denormalising(norm):
    """T^-1 of an image's normaliser (normalised -> pixels)."""
    t = np.eye(3)
    t[0, 0] = norm[2]
    t[1, 1] = norm[2]
    t[0, 2] = norm[0]
    t[1, 2] = norm[1]
    return t


@numba.njit(cache=True)
def reference_cameras(fundamental, norm_a, norm_b):
    """(P_a, P_b), 3 x 4, of the normalised projective frame of an image pair whose F maps
    image a's pixels to lines in image b."""
    f = _denormalising(norm_b).T @ fundamental @ _denormalising(norm_a)
    f = f / max(np.sqrt((f * f).sum()), 1e-300)
    u, _, _ = np.linalg.svd(f)
    e = u[:, 2].copy()  # F^T e = 0: the epipole in image b
    ex = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
    p_a = np.zeros((3, 4))
    p_a[0, 0] = p_a[1, 1] = p_a[2, 2] = 1.0
    p_b = np.zeros((3, 4))
    p_b[:, :3] = ex @ f
    p_b[:, 3] = e
    return p_a, p_b


@numba.njit(cache=True)
def triangulate(p_a, p_b, xa, ya, xb, yb):
    """The homogeneous point (4,), unit norm, of two normalised observations (DLT)."""
    a = np.empty((4, 4))
    for c in range(4):
        a[0, c] = xa * p_a[2, c] - p_a[0, c]
        a[1, c] = ya * p_a[2, c] - p_a[1, c]
        a[2, c] = xb * p_b[2, c] - p_b[0, c]
        a[3, c] = yb * p_b[2, c] - p_b[1, c]
    _, _, vt = np.linalg.svd(a)
    return vt[3].copy()


@numba.njit(cache=True)
def resect(points3d, xy, rows):
    """The camera (3, 4) of the DLT through the correspondences ``rows``: the least
    eigenvector of A^T A (12 x 12, summed row by row: no 2n x 2n factor for many rows)."""
    ata = np.zeros((12, 12))
    r1 = np.zeros(12)
    r2 = np.zeros(12)
    for k in range(rows.shape[0]):
        r = rows[k]
        x, y = xy[r, 0], xy[r, 1]
        for c in range(4):
            value = points3d[r, c]
            r1[c] = 0.0
            r1[4 + c] = -value
            r1[8 + c] = y * value
            r2[c] = value
            r2[4 + c] = 0.0
            r2[8 + c] = -x * value
        for i in range(12):
            for j in range(12):
                ata[i, j] += r1[i] * r1[j] + r2[i] * r2[j]
    _, vectors = np.linalg.eigh(ata)
    return np.ascontiguousarray(vectors[:, 0]).reshape(3, 4)


@numba.njit(cache=True)
def reprojection_errors(camera, points3d, xy):
    """(n,) distances, in normalised units, of the projections to the observations."""
    out = np.empty(points3d.shape[0])
    for r in range(points3d.shape[0]):
        u = 0.0
        v = 0.0
        w = 0.0
        for c in range(4):
            u += camera[0, c] * points3d[r, c]
            v += camera[1, c] * points3d[r, c]
            w += camera[2, c] * points3d[r, c]
        if abs(w) < 1e-12:
            out[r] = np.inf
        else:
            out[r] = math.hypot(u / w - xy[r, 0], v / w - xy[r, 1])
    return out


#: Correspondences a third view's camera is resected from at least (6 fix the DLT).
MIN_RESECTION_POINTS = 12
#: RANSAC samples per third view at most (adaptive below, confidence 0.999).
MAX_RESECTION_TRIALS = 200


@numba.njit(cache=True)
def resect_robustly(points3d, xy, threshold, seed):
    """RANSAC over 6-point DLT resections, refitted on the inliers: per-correspondence
    errors (normalised units) to the final camera. Seeded: the same errors every run.
    Raises nothing: an exception in a numba prange body was seen to end the loop silently,
    leaving later runs untested."""
    n = points3d.shape[0]
    state = np.uint64(seed) * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
    best = np.zeros(0, np.int64)
    best_count = -1
    trials = MAX_RESECTION_TRIALS
    t = 0
    sample = np.empty(6, np.int64)
    while t < trials:
        t += 1
        k = 0
        while k < 6:
            state = state * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
            candidate = np.int64((state >> np.uint64(33)) % np.uint64(n))
            fresh = True
            for j in range(k):
                if sample[j] == candidate:
                    fresh = False
            if fresh:
                sample[k] = candidate
                k += 1
        errors = reprojection_errors(resect(points3d, xy, sample), points3d, xy)
        inliers = np.flatnonzero(errors <= threshold)
        if inliers.shape[0] > best_count:
            best_count = inliers.shape[0]
            best = inliers
            share = best_count / n
            miss = 1.0 - share ** 6
            if miss <= 1e-12:
                trials = t
            elif miss < 1.0 - 1e-12:  # else (a share too small to be sampled) run to the cap
                trials = min(MAX_RESECTION_TRIALS,
                             int(math.ceil(math.log(0.001) / math.log(miss))))
    if best_count < 6:
        return np.full(n, np.inf)
    camera = resect(points3d, xy, best)
    errors = reprojection_errors(camera, points3d, xy)
    refit = np.flatnonzero(errors <= threshold)  # once more on the refitted camera's inliers
    if refit.shape[0] >= 6:
        errors = reprojection_errors(resect(points3d, xy, refit), points3d, xy)
    return errors


@numba.njit(cache=True)
def choose_reference_pairs(order, starts, image_index, points, keys, fundamentals,
                           num_inliers, num_images, max_error):
    """(T, 3): per track of 3 or more features the reference pair (row, feature in the lower
    image, feature in the higher): of its features' image pairs with a geometry that admits
    them, the one with the most RANSAC inliers; row -1 where none (or a shorter track)."""
    out = np.full((starts.shape[0] - 1, 3), -1, np.int64)
    for t in range(starts.shape[0] - 1):
        begin, end = starts[t], starts[t + 1]
        if end - begin < 3:
            continue
        best = -1
        for i in range(begin, end):
            f = order[i]
            for j in range(i + 1, end):
                g = order[j]
                image_f, image_g = image_index[f], image_index[g]
                row = find_pair_row(keys, num_images, image_f, image_g)
                if row < 0 or (best >= 0 and num_inliers[row] <= best):
                    continue
                if measure_pair_epipolar_distance(points, fundamentals, row, f, g, image_f,
                                                  image_g) > max_error:
                    continue
                best = num_inliers[row]
                out[t, 0] = row
                if image_f < image_g:
                    out[t, 1], out[t, 2] = f, g
                else:
                    out[t, 1], out[t, 2] = g, f
    return out


@numba.njit(cache=True)
def _group_errors(begin, end, entry_track, entry_feature, references, image_index, points,
                  normalizers, fundamentals, threshold_px):
    """One (reference pair, image) run of :func:`transfer_errors`: its entries' pixel
    errors and the share within ``threshold_px``."""
    n = end - begin
    track0 = entry_track[begin]
    row = references[track0, 0]
    image_a = image_index[references[track0, 1]]
    image_b = image_index[references[track0, 2]]
    image_c = image_index[entry_feature[begin]]
    norm_a, norm_b, norm_c = normalizers[image_a], normalizers[image_b], normalizers[image_c]
    p_a, p_b = reference_cameras(fundamentals[row], norm_a, norm_b)
    points3d = np.empty((n, 4))
    xy = np.empty((n, 2))
    for k in range(n):
        t = entry_track[begin + k]
        fa, fb = references[t, 1], references[t, 2]
        points3d[k] = triangulate(
            p_a, p_b, (points[fa, 0] - norm_a[0]) / norm_a[2],
            (points[fa, 1] - norm_a[1]) / norm_a[2], (points[fb, 0] - norm_b[0]) / norm_b[2],
            (points[fb, 1] - norm_b[1]) / norm_b[2])
        h = entry_feature[begin + k]
        xy[k, 0] = (points[h, 0] - norm_c[0]) / norm_c[2]
        xy[k, 1] = (points[h, 1] - norm_c[1]) / norm_c[2]
    errors = resect_robustly(points3d, xy, threshold_px / norm_c[2], row * 7919 + image_c)
    errors *= norm_c[2]
    return errors, np.mean(errors <= threshold_px)


@numba.njit(cache=True, parallel=True)
def transfer_errors(group_starts, entry_track, entry_feature, references, image_index,
                    points, normalizers, fundamentals, threshold_px, min_share):
    """(E,) pixel distance of each entry's feature to where its track's reference pair puts
    the point in the entry's image; NaN where that image's camera was not resected (fewer
    than :data:`MIN_RESECTION_POINTS` shared tracks) or fits under ``min_share`` of them
    within ``threshold_px`` (a frame not trusted). Entries are sorted by (reference row,
    image); ``group_starts`` bounds the runs."""
    out = np.full(entry_track.shape[0], np.nan)
    for g in numba.prange(group_starts.shape[0] - 1):
        begin, end = group_starts[g], group_starts[g + 1]
        if end - begin >= MIN_RESECTION_POINTS:
            errors, share = _group_errors(begin, end, entry_track, entry_feature, references,
                                          image_index, points, normalizers, fundamentals,
                                          threshold_px)
            if share >= min_share:
                out[begin:end] = errors
    return out


#: The kernels every run with the gate calls, compiled ahead on a first run.
KERNELS = [confirmed_features, choose_reference_pairs, transfer_errors, image_normalizers]


def check_transfer(labels: np.ndarray, image_index: np.ndarray, gate: EpipolarGate, *,
                   max_error: float, min_share: float = 0.8,
                   min_track_length: int = 2) -> np.ndarray:
    """``labels`` with the features of tracks of 3 or more that their reference pair's point
    does not project onto (farther than ``max_error`` pixels, in an image resected from at
    least :data:`MIN_RESECTION_POINTS` shared tracks, ``min_share`` of them within
    ``max_error``) left out, and tracks shorter than ``min_track_length`` dropped (module
    comment above)."""
    labels = np.asarray(labels)
    image_index = np.asarray(image_index, np.int64)
    order, starts = sort_track_members(labels)
    if not order.size or gate.geometry.num_pairs == 0:
        return labels.copy()
    geometry = gate.geometry
    points = np.asarray(gate.points, np.float64)
    references = choose_reference_pairs(order, starts, image_index, points, geometry.keys,
                                        geometry.fundamentals, geometry.num_inliers,
                                        np.int64(geometry.num_images), float(gate.max_error))
    track_of = np.repeat(np.arange(starts.size - 1), np.diff(starts))
    has_reference = references[track_of, 0] >= 0
    is_reference = (order == references[track_of, 1]) | (order == references[track_of, 2])
    entries = np.flatnonzero(has_reference & ~is_reference)
    entry_track = track_of[entries]
    entry_feature = order[entries]
    key = references[entry_track, 0] * geometry.num_images + image_index[entry_feature]
    sort = np.argsort(key, kind="stable")
    entry_track, entry_feature, key = entry_track[sort], entry_feature[sort], key[sort]
    group_starts = (np.flatnonzero(np.r_[True, key[1:] != key[:-1], True]).astype(np.int64)
                    if key.size else np.zeros(1, np.int64))
    normalizers = image_normalizers(points, image_index, np.int64(geometry.num_images))
    errors = transfer_errors(group_starts, entry_track, entry_feature, references,
                             image_index, points, normalizers, geometry.fundamentals,
                             float(max_error), float(min_share))
    verified = labels.copy()
    verified[entry_feature[errors > max_error]] = -1
    verified = drop_short_tracks(verified, min_track_length)
    check_tracks(verified, image_index)
    return verified


def drop_shrunk_tracks(before: np.ndarray, after: np.ndarray, max_removed_share: float
                       ) -> np.ndarray:
    """``after`` (labels whose tracks are parts of ``before``'s: features left out, tracks
    dropped) without the tracks that lost more than ``max_removed_share`` of their
    ``before`` features, renumbered 0..T-1 in order.

    A check that takes a quarter of a track's features has found two points in it, and
    keeps those that agree with its reference: where that reference is itself a mix, the
    rest is as often wrong as right."""
    before, after = np.asarray(before), np.asarray(after)
    if not (after >= 0).any():
        return after.copy()
    lengths_before = count_track_lengths(before)
    lengths_after = count_track_lengths(after)
    # Each track of after and the track of before it came from (any of its features').
    members = np.flatnonzero(after >= 0)
    source = np.full(lengths_after.size, -1, np.int64)
    source[after[members]] = before[members]
    if (source < 0).any() or (before[members] != source[after[members]]).any():
        raise ValueError("after's tracks must each lie inside one of before's")
    removed = 1.0 - lengths_after / lengths_before[source]
    return keep_tracks(after, removed <= max_removed_share + 1e-12)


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
    order, starts = sort_track_members(labels)
    if not order.size:
        return labels.copy()
    use_descriptors = (descriptors is not None and distinctiveness is not None
                       and len(descriptors) == labels.size and rho_edge > 0)
    if use_descriptors:
        raw, norms = split_stored_rows(descriptors)
        distinct = np.asarray(distinctiveness, np.float64)
    else:
        raw, norms = np.zeros((1, 1), np.uint8), np.ones(1)
        distinct = np.zeros(1)
    geometry = gate.geometry
    keep = confirmed_features(order, starts, image_index,
                              np.asarray(gate.points, np.float64), geometry.keys,
                              geometry.fundamentals, np.int64(geometry.num_images),
                              float(gate.max_error), raw, norms, distinct,
                              float(rho_edge if use_descriptors else -1.0),
                              math.sin(math.radians(min_angle)))
    verified = np.where(keep, labels, -1)
    verified = drop_short_tracks(verified, min_track_length)
    check_tracks(verified, image_index)
    return verified
