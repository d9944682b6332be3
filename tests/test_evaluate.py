"""colmap_multimatch.evaluate: pose AUC, relative pose errors, track consistency, epipolar
geometry, on known answers."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from _helpers import SAMPLE_SCENE
from colmap_multimatch.evaluate import (
    compute_best_model_auc,
    compute_ground_truth_fundamental,
    compute_pose_auc,
    label_components,
    measure_relative_pose_errors,
    measure_symmetric_epipolar_distance,
    measure_track_consistency,
)

GT = SAMPLE_SCENE / "gt_colmap"


@pytest.fixture
def ground_truth():
    return pycolmap.Reconstruction(str(GT))


# --------------------------------------------------------------------------- pose AUC


def test_pose_auc_extremes():
    assert compute_pose_auc(np.zeros(7)) == {1: pytest.approx(100.0), 3: pytest.approx(100.0),
                                             5: pytest.approx(100.0), 10: pytest.approx(100.0)}
    assert compute_pose_auc(np.full(5, np.inf)) == {1: 0.0, 3: 0.0, 5: 0.0, 10: 0.0}
    assert compute_pose_auc(np.array([]), thresholds=(5,)) == {5: 0.0}
    assert compute_pose_auc(np.full(3, 20.0), thresholds=(5, 10)) == {5: 0.0, 10: 0.0}


def test_pose_auc_hand_computed():
    # Recall curve through (0, 0), (1, 1/4), (3, 1/2), flat to the threshold (trapezoids
    # between sorted errors, as SuperGlue's evaluation): area up to 5 is
    # 1 * 1/8 + 2 * 3/8 + 2 * 1/2 = 1.875, i.e. 37.5 %; up to 2: 1/8 + 1 * 1/4 = 0.375 -> 18.75 %.
    errors = np.array([3.0, np.inf, 1.0, np.inf])  # order does not matter
    auc = compute_pose_auc(errors, thresholds=(2, 5))
    assert auc[5] == pytest.approx(37.5)
    assert auc[2] == pytest.approx(18.75)
    # A single error of 0.5 degrees: 0.5 * 1/2 + 0.5 * 1 = 0.75 of the unit square.
    assert compute_pose_auc(np.array([0.5]), thresholds=(1,))[1] == pytest.approx(75.0)


def test_pose_auc_is_monotone_in_errors():
    rng = np.random.default_rng(0)
    errors = rng.uniform(0, 12, 50)
    worse = errors + rng.uniform(0, 2, 50)
    a, b = compute_pose_auc(errors), compute_pose_auc(worse)
    for t in a:
        assert 0.0 <= b[t] <= a[t] <= 100.0


# --------------------------------------------------------------------------- relative poses


def test_relative_pose_errors_of_ground_truth_against_itself(ground_truth):
    errors = measure_relative_pose_errors(ground_truth, ground_truth)
    n = ground_truth.num_reg_images()
    assert n == 10 and errors.shape == (n * (n - 1) // 2,)
    assert np.all(errors < 1e-3)
    assert compute_pose_auc(errors)[1] == pytest.approx(100.0, abs=0.1)


def test_relative_pose_errors_of_nothing_are_infinite(ground_truth):
    errors = measure_relative_pose_errors(None, ground_truth)
    assert errors.shape == (45,) and np.isinf(errors).all()
    assert compute_best_model_auc([], ground_truth) == {1: 0.0, 3: 0.0, 5: 0.0, 10: 0.0}


def test_rotating_one_camera_by_two_degrees(ground_truth):
    """Turning camera X about its own centre by 2 degrees: every pair with X has error
    exactly 2 degrees (rotation error 2, translation-direction error <= 2), the rest 0."""
    estimate = pycolmap.Reconstruction(str(GT))
    image = next(im for im in estimate.images.values() if im.name == "0003.png")
    frame = estimate.frames[image.frame_id]
    pose = frame.rig_from_world
    rotation = np.asarray(pose.rotation.matrix()).copy()
    translation = np.asarray(pose.translation).copy()
    delta = Rotation.from_rotvec(np.radians(2.0) * np.array([0.3, -0.5, 0.8])
                                 / np.linalg.norm([0.3, -0.5, 0.8])).as_matrix()
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(delta @ rotation),
                                            delta @ translation)
    errors = measure_relative_pose_errors(estimate, ground_truth)
    names = sorted(im.name for im in ground_truth.images.values())
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    with_x = np.array(["0003.png" in pair for pair in pairs])
    np.testing.assert_allclose(errors[with_x], 2.0, atol=1e-3)
    np.testing.assert_allclose(errors[~with_x], 0.0, atol=1e-3)


def test_unregistered_image_counts_as_infinite(ground_truth):
    estimate = pycolmap.Reconstruction(str(GT))
    image = next(im for im in estimate.images.values() if im.name == "0005.png")
    estimate.deregister_frame(image.frame_id)
    errors = measure_relative_pose_errors(estimate, ground_truth)
    names = sorted(im.name for im in ground_truth.images.values())
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    with_x = np.array(["0005.png" in pair for pair in pairs])
    assert with_x.sum() == 9
    assert np.isinf(errors[with_x]).all() and np.all(errors[~with_x] < 1e-3)
    # AUC: 36 of 45 pairs perfect.
    assert compute_pose_auc(errors)[10] == pytest.approx(100.0 * 36 / 45, abs=0.05)
    assert compute_best_model_auc([estimate], ground_truth)[10] == pytest.approx(100.0 * 36 / 45,
                                                                                 abs=0.05)


# --------------------------------------------------------------------------- epipolar geometry


def test_symmetric_epipolar_distance_hand_computed():
    # R = I, t = (1, 0, 0), K = I: F = [t]x and the distance is |v1 - v2| in both images.
    fundamental = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    points1 = np.array([[10.0, 5.0], [0.0, 0.0]])
    points2 = np.array([[30.0, 8.0], [7.0, 0.0]])
    np.testing.assert_allclose(measure_symmetric_epipolar_distance(fundamental, points1, points2),
                               [3.0, 0.0], atol=1e-12)


def test_fundamental_from_ground_truth_satisfies_the_epipolar_constraint(ground_truth):
    image1 = ground_truth.find_image_with_name("0000.png")
    image2 = ground_truth.find_image_with_name("0004.png")
    fundamental = compute_ground_truth_fundamental(ground_truth, "0000.png", "0004.png")
    rng = np.random.default_rng(0)
    # 3D points in front of both cameras: near the scene centre (the box at the origin).
    points1, points2 = [], []
    for xyz in rng.uniform(-0.5, 0.5, (200, 3)):
        p1, p2 = image1.project_point(xyz), image2.project_point(xyz)
        if p1 is not None and p2 is not None:
            points1.append(p1)
            points2.append(p2)
    assert len(points1) > 100
    points1, points2 = np.array(points1), np.array(points2)
    distances = measure_symmetric_epipolar_distance(fundamental, points1, points2)
    assert distances.max() < 1e-6
    # Moving the second points off their epipolar lines by 4 px gives distance ~4 there.
    line2 = np.c_[points1, np.ones(len(points1))] @ fundamental.T
    normal = line2[:, :2] / np.linalg.norm(line2[:, :2], axis=1, keepdims=True)
    moved = measure_symmetric_epipolar_distance(fundamental, points1, points2 + 4.0 * normal)
    assert np.all(moved > 1.0)


# --------------------------------------------------------------------------- track consistency


def test_track_consistency_known_conflict():
    num_keypoints = {1: 3, 2: 3, 3: 3}
    pair_matches = {
        (1, 2): np.array([[0, 0], [1, 1]]),
        (2, 3): np.array([[0, 0]]),
        (1, 3): np.array([[0, 1]]),  # image 3 features 0 and 1 end up in one component
    }
    result = measure_track_consistency(num_keypoints, pair_matches)
    # Components: {1:0, 2:0, 3:0, 3:1} (conflicted) and {1:1, 2:1}.
    assert result.num_tracks == 2
    assert result.num_conflicted_tracks == 1
    assert result.mean_track_length == pytest.approx(3.0)
    assert result.conflicted_share == pytest.approx(0.5)


def test_track_consistency_without_conflict_and_empty():
    result = measure_track_consistency(
        {1: 2, 2: 2, 5: 4}, {(1, 2): np.array([[0, 1]]), (2, 5): np.array([[1, 3], [0, 0]])})
    # Components {1:0, 2:1, 5:3} and {2:0, 5:0}.
    assert (result.num_tracks, result.num_conflicted_tracks) == (2, 0)
    assert result.mean_track_length == pytest.approx(2.5)
    empty = measure_track_consistency({1: 5, 2: 5}, {})
    assert (empty.num_tracks, empty.num_conflicted_tracks, empty.conflicted_share) == (0, 0, 0.0)
    assert measure_track_consistency({}, {}).num_tracks == 0



def test_component_labels_follow_the_given_image_order():
    """By default the rows are the images by id; with ``image_ids`` (a FeatureSet's, which
    read_feature_set gives in name order) the images in that order, and matches of images
    left out of it are skipped."""
    num_keypoints = {1: 2, 2: 3, 7: 1}
    pairs = {(1, 2): np.array([[0, 2]]), (2, 7): np.array([[2, 0]]), (1, 7): np.array([[1, 0]])}
    by_id = label_components(num_keypoints, pairs)
    # rows: image 1 (0-1), image 2 (2-4), image 7 (5): one component {1:0, 1:1, 2:2, 7:0}
    assert by_id.tolist() == [0, 0, -1, -1, 0, 0]
    reordered = label_components(num_keypoints, pairs, image_ids=[7, 1, 2])
    # rows: image 7 (0), image 1 (1-2), image 2 (3-5)
    assert reordered.tolist() == [0, 0, 0, -1, -1, 0]
    assert label_components(num_keypoints, pairs, image_ids=[2, 7]).tolist() == [
        -1, -1, 0, 0]  # image 1 left out, with its matches


def test_collection_scores_score_each_scene_against_its_own_truth(box_scene):
    """A mixed collection's model: the sample scene's images under a folder prefix score as
    the scene itself; a model holding two folders counts as mixed."""
    import pycolmap

    from colmap_multimatch.evaluate import (
        compute_pose_auc,
        measure_relative_pose_errors,
        score_collection,
    )

    truth = pycolmap.Reconstruction(str(box_scene / "gt_colmap"))
    prefixed = pycolmap.Reconstruction(str(box_scene / "gt_colmap"))
    for image in prefixed.images.values():
        image.name = f"box/{image.name}"
    scores = score_collection([prefixed], {"box": truth})
    assert scores["scenes"]["box"]["registered"] == truth.num_reg_images()
    assert scores["scenes"]["box"]["auc"] == compute_pose_auc(measure_relative_pose_errors(truth,
                                                                                           truth))
    assert scores["scenes"]["box"]["auc"][5] > 99
    assert scores["mixed_models"] == 0
    some = sorted(prefixed.images)[:3]
    for image_id in some:
        prefixed.images[image_id].name = prefixed.images[image_id].name.replace("box/", "other/")
    mixed = score_collection([prefixed], {"box": truth})
    assert mixed["mixed_models"] == 1
    assert mixed["scenes"]["box"]["registered"] == truth.num_reg_images() - 3
    assert mixed["scenes"]["box"]["auc"][5] < scores["scenes"]["box"]["auc"][5]
