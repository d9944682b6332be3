"""verify_tracks: a feature stays where a third view or its descriptor confirms it."""

from __future__ import annotations

import numpy as np

from colmap_multimatch.geometry import EpipolarGate, PairGeometry
from colmap_multimatch.verification import MIN_RESECTION_POINTS, check_transfer, verify_tracks


def _camera(centre, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    k = np.array([[500.0, 0, 0], [0, 500.0, 0], [0, 0, 1]])
    return k @ np.c_[rotation, -rotation @ np.asarray(centre, float)]


def _fundamental(p1, p2):
    """F with x2^T F x1 = 0 for the cameras p1, p2."""
    centre = np.linalg.svd(p1)[2][-1]
    epipole = p2 @ centre
    cross = np.array([[0, -epipole[2], epipole[1]], [epipole[2], 0, -epipole[0]],
                      [-epipole[1], epipole[0], 0]])
    return cross @ p2 @ np.linalg.pinv(p1)


def _project(p, x):
    h = p @ np.r_[x, 1.0]
    return h[:2] / h[2]


#: Three cameras around the scene (not on one line): their epipolar lines cross.
CAMERAS = [_camera([-2, 0, 0], -0.2), _camera([2, 0, 0], 0.2), _camera([0, 1.5, -1], 0.0)]


def _gate(points, max_error=2.0):
    keys, fundamentals = [], []
    for i in range(3):
        for j in range(i + 1, 3):
            keys.append(i * 3 + j)
            fundamentals.append(_fundamental(CAMERAS[i], CAMERAS[j]))
    geometry = PairGeometry(3, np.array(keys, np.int64), np.array(fundamentals),
                            np.full(3, 100, np.int64))
    return EpipolarGate(np.asarray(points, np.float64), geometry, max_error)


def _unit(rows):
    rows = np.asarray(rows, np.float32)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def test_a_third_view_confirms_and_a_repetition_along_one_line_leaves():
    rng = np.random.default_rng(0)
    point, other = np.array([0.3, 0.2, 6.0]), np.array([-0.5, -0.4, 7.0])
    # Track 0: one point in all three images. Track 1: image 0's feature of another point,
    # and in image 1 a feature on its epipolar line but of a different depth (what a
    # repeated window gives), in no third image: only its descriptor could confirm it,
    # and the descriptors are as alike as any two features of the scene.
    x0, x1, x2 = (_project(p, point) for p in CAMERAS)
    y0 = _project(CAMERAS[0], other)
    y1 = _project(CAMERAS[1], other * 1.3)  # on y0's epipolar line (the same ray)
    points = np.array([x0, x1, x2, y0, y1])
    image_index = np.array([0, 1, 2, 0, 1])
    labels = np.array([0, 0, 0, 1, 1])
    descriptors = _unit(rng.random((5, 16)))
    distinctiveness = np.full(5, 0.01)  # every feature has a near twin in its own image
    gate = _gate(points)
    assert gate.admits(np.array([3]), np.array([4]), image_index)[0]  # two views agree
    verified = verify_tracks(labels, image_index, gate, descriptors, distinctiveness,
                             min_angle=10.0, rho_edge=0.9)
    assert verified.tolist() == [0, 0, 0, -1, -1]
    # With distinctive descriptors (no twin near them in their images), EC1 keeps it.
    kept = verify_tracks(labels, image_index, gate, descriptors, np.full(5, 10.0),
                         min_angle=10.0, rho_edge=0.9)
    assert kept.tolist() == [0, 0, 0, 1, 1]
    # Lines that cross at less than min_angle do not confirm.
    strict = verify_tracks(labels, image_index, gate, descriptors, distinctiveness,
                           min_angle=89.0, rho_edge=0.9)
    assert (strict[:3] == -1).sum() >= 1


def test_a_feature_that_disagrees_with_a_third_view_leaves_its_track():
    rng = np.random.default_rng(1)
    point = np.array([0.1, -0.3, 5.0])
    x0, x1, x2 = (_project(p, point) for p in CAMERAS)
    wrong = x2 + np.array([40.0, 25.0])  # off both epipolar lines in image 2
    points = np.array([x0, x1, wrong])
    labels = np.array([0, 0, 0])
    image_index = np.array([0, 1, 2])
    descriptors = _unit(rng.random((3, 16)))
    verified = verify_tracks(labels, image_index, _gate(points), descriptors,
                             np.full(3, 0.01), min_angle=10.0, rho_edge=0.9)
    assert verified[2] == -1  # the feature image 2 added is out
    assert (verified == -1).all()  # and the pair left behind has no third view either


def test_without_descriptors_only_the_lines_confirm():
    point = np.array([0.0, 0.0, 4.0])
    points = np.array([_project(p, point) for p in CAMERAS])
    labels, image_index = np.array([0, 0, 0]), np.array([0, 1, 2])
    verified = verify_tracks(labels, image_index, _gate(points), None, None,
                             min_angle=10.0, rho_edge=0.9)
    assert verified.tolist() == [0, 0, 0]
    two = verify_tracks(np.array([0, 0, -1]), image_index, _gate(points), None, None,
                        min_angle=10.0, rho_edge=0.9)
    assert two.tolist() == [-1, -1, -1]


def _row_of_cameras(num_images):
    """Cameras in a row along x, looking at a wall 10 ahead (every epipolar line is
    horizontal: the crossing test cannot decide there)."""
    k = np.array([[800.0, 0, 512], [0, 800.0, 384], [0, 0, 1]])
    return [k @ np.c_[np.eye(3), -np.array([2.0 * i, 0.0, 0.0])] for i in range(num_images)]


def _row_gate(cameras, points):
    n = len(cameras)
    keys, fundamentals = [], []
    for i in range(n):
        for j in range(i + 1, n):
            keys.append(i * n + j)
            fundamentals.append(_fundamental(cameras[i], cameras[j]))
    geometry = PairGeometry(n, np.array(keys, np.int64), np.array(fundamentals),
                            np.arange(len(keys), 0, -1).astype(np.int64) + 100)
    return EpipolarGate(np.asarray(points, np.float64), geometry, 3.0)


def test_point_transfer_takes_a_repetition_along_the_line_out_of_its_track():
    rng = np.random.default_rng(2)
    cameras = _row_of_cameras(3)
    # 60 points seen by all three cameras, each a track of three features.
    world = np.c_[rng.uniform(-2, 6, 60), rng.uniform(-3, 3, 60), rng.uniform(8, 12, 60)]
    points, image_index, labels = [], [], []
    for t, x in enumerate(world):
        for i, p in enumerate(cameras):
            points.append(_project(p, x) + rng.normal(0, 0.3, 2))
            image_index.append(i)
            labels.append(t)
    # Track 0's feature in image 2 is replaced by its window's copy 1.5 along the wall:
    # the same epipolar line (y unchanged), 120 px along it.
    copy = world[0] + np.array([1.5, 0.0, 0.0])
    points[2] = _project(cameras[2], copy)
    points, image_index, labels = np.array(points), np.array(image_index), np.array(labels)
    gate = _row_gate(cameras, points)
    assert gate.admits(np.array([0, 1]), np.array([2, 2]), image_index).all()  # two views agree
    checked = check_transfer(labels, image_index, gate, max_error=8.0)
    assert checked[2] == -1  # the copy is out
    assert (checked[:2] == 0).all()  # the point's two features stay a track
    assert (checked[3:] == labels[3:]).all()  # every other track is whole
    # Off, or with too few shared tracks to resect the third camera, nothing changes.
    few = labels.copy()
    few[3 * 9:] = -1  # 9 tracks left: fewer than MIN_RESECTION_POINTS
    assert MIN_RESECTION_POINTS > 9
    assert (check_transfer(few, image_index, gate, max_error=8.0) == few).all()


def test_point_transfer_keeps_every_right_feature_of_a_noisy_scene():
    rng = np.random.default_rng(3)
    cameras = _row_of_cameras(5)
    world = np.c_[rng.uniform(0, 8, 200), rng.uniform(-3, 3, 200), rng.uniform(8, 12, 200)]
    points, image_index, labels = [], [], []
    for t, x in enumerate(world):
        for i in rng.choice(5, size=rng.integers(3, 6), replace=False):
            points.append(_project(cameras[i], x) + rng.normal(0, 0.5, 2))
            image_index.append(i)
            labels.append(t)
    points, image_index, labels = np.array(points), np.array(image_index), np.array(labels)
    checked = check_transfer(labels, image_index, _row_gate(cameras, points), max_error=8.0)
    assert (checked == labels).mean() > 0.995


def test_a_track_that_lost_more_than_the_share_is_dropped_whole():
    """drop_shrunk_tracks: a track keeps what the checks left it while they took at most the
    share of its features; past it the whole track goes, and the rest are renumbered."""
    from colmap_multimatch.verification import drop_shrunk_tracks

    before = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, -1, 3, 3])
    # Track 0 loses 1 of 4, track 1 loses 2 of 4, track 2 none, track 3 is dropped.
    after = np.array([0, 0, 0, -1, 1, -1, 1, -1, 2, 2, 2, -1, -1, -1])
    assert drop_shrunk_tracks(before, after, 0.25).tolist() == [
        0, 0, 0, -1, -1, -1, -1, -1, 1, 1, 1, -1, -1, -1]
    assert drop_shrunk_tracks(before, after, 0.5).tolist() == after.tolist()
    assert drop_shrunk_tracks(before, after, 0.0).tolist() == [
        -1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, -1, -1, -1]
    # A track of after that is not inside one of before's is refused.
    with np.testing.assert_raises(ValueError):
        drop_shrunk_tracks(before, np.array([0] * 5 + [-1] * 9), 0.25)
