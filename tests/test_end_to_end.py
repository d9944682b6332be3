"""End to end on the bundled sample scene (real SIFT on rendered images, known cameras):
reconstruct() from the image folder, its report against a direct recomputation, reuse of the
workspace; match_database on the extracted database against the database contents."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from _helpers import (
    assert_summary_agrees_with_database,
    assert_written_matches_valid,
    copy_database,
    keypoint_counts,
    options,
    read_raw_pairs,
    read_two_view_configs,
    staged_leftovers,
    verified_pairs,
)
from colmap_multimatch import QuickMatchOptions, match_database
from colmap_multimatch.database import read_verified_matches
from colmap_multimatch.evaluate import (
    compute_pose_auc,
    measure_relative_pose_errors,
    measure_track_consistency,
)
from colmap_multimatch.reconstruct import list_images, load_ground_truth, reconstruct


@pytest.fixture(scope="module")
def reconstructed(box_scene, tmp_path_factory):
    """One full run: extraction, matcher, verification, mapping, report (once per module),
    in an image folder and a workspace whose names SQLite URIs would misread."""
    root = tmp_path_factory.mktemp("box_e2e")
    workspace = root / "work space #1 %41 ü"
    images = shutil.copytree(box_scene / "images", root / "images ?mode=ro #2")
    report = reconstruct(images, workspace, options=options(),
                         ground_truth=box_scene / "gt_colmap")
    return workspace, report, json.loads((workspace / "report.json").read_text())


def load_models(workspace):
    return {int(p.name): pycolmap.Reconstruction(str(p))
            for p in sorted((workspace / "sparse").iterdir()) if p.is_dir()}


def test_every_image_is_registered(reconstructed, box_scene):
    workspace, report, saved = reconstructed
    names = list_images(box_scene / "images")
    assert len(names) == 10 and report.num_images == 10 and saved["num_images"] == 10
    models = load_models(workspace)
    assert models, "no model written"
    best = max(models.values(), key=lambda r: r.num_reg_images())
    assert best.num_reg_images() == 10
    assert {im.name for im in best.images.values() if im.has_pose} == set(names)
    assert report.models[0]["num_registered_images"] == 10


def test_report_agrees_with_the_written_model_and_database(reconstructed, box_scene):
    workspace, report, saved = reconstructed
    models = load_models(workspace)
    assert len(saved["models"]) == len(models)
    for entry in saved["models"]:
        model = models[entry["index"]]
        assert entry["num_registered_images"] == model.num_reg_images()
        assert entry["num_points3D"] == model.num_points3D()
        assert entry["mean_track_length"] == pytest.approx(model.compute_mean_track_length())
        assert entry["mean_reprojection_error"] == pytest.approx(
            model.compute_mean_reprojection_error(), rel=1e-6)
    # Largest model first.
    sizes = [m["num_registered_images"] for m in saved["models"]]
    assert sizes == sorted(sizes, reverse=True)

    database_path = workspace / "database.db"
    database = pycolmap.Database.open(str(database_path))
    try:
        match = saved["match"]
        assert match["num_images"] == database.num_images() == 10
        assert match["num_features"] == database.num_descriptors()
        assert match["num_pairs_written"] == database.num_matched_image_pairs()
        assert match["num_matches_written"] == database.num_matches()
        assert match["num_verified_pairs"] == verified_pairs(database)
        assert match["num_inlier_matches"] == database.num_inlier_matches()
    finally:
        database.close()
    assert saved["reused"] == [] and report.reused == []
    assert set(saved["timings"]) >= {"extraction", "matching", "mapping"}
    assert saved["versions"]["pycolmap"] == pycolmap.__version__
    assert_written_matches_valid(database_path)
    assert staged_leftovers(workspace) == []
    assert not [p.name for p in workspace.iterdir() if p.name.endswith(".tmp")]


def test_report_auc_agrees_with_a_recomputation(reconstructed, box_scene):
    workspace, report, saved = reconstructed
    truth = pycolmap.Reconstruction(str(box_scene / "gt_colmap"))
    models = load_models(workspace)
    best = max(models.values(), key=lambda r: r.num_reg_images())
    errors = measure_relative_pose_errors(best, truth)
    assert errors.shape == (45,) and np.isfinite(errors).all()
    recomputed = compute_pose_auc(errors)
    assert saved["auc"] is not None and report.auc is not None
    assert {int(k): v for k, v in saved["auc"].items()} == pytest.approx(recomputed, abs=1e-6)
    assert report.auc == pytest.approx(recomputed, abs=1e-6)
    # A good reconstruction of an easy scene: most pairs within a few degrees.
    assert np.median(errors) < 2.0
    assert recomputed[10] >= 80.0


def test_rerun_reuses_features_and_matches(reconstructed, box_scene, tmp_path):
    workspace, _, saved = reconstructed
    copy = shutil.copytree(workspace, tmp_path / "workspace")
    before = {t: read_raw_pairs(copy / "database.db", t) for t in ("matches",
                                                                   "two_view_geometries")}
    # compile_ahead changes how the kernels compile, not the matches: no reason to redo them.
    report = reconstruct(box_scene / "images", copy, options=options(compile_ahead=False))
    assert report.reused == ["features", "matches"]
    rewritten = json.loads((copy / "report.json").read_text())
    assert rewritten["reused"] == ["features", "matches"]
    for table, rows in before.items():
        after = read_raw_pairs(copy / "database.db", table)
        assert after.keys() == rows.keys()
        assert all(np.array_equal(after[p], rows[p]) for p in rows)
    assert report.models[0]["num_registered_images"] == 10
    assert report.auc is None  # no ground truth asked for this time
    models = load_models(copy)
    assert max(m.num_reg_images() for m in models.values()) == 10


def test_ground_truth_must_describe_the_same_images(box_scene, tmp_path):
    with pytest.raises(FileNotFoundError):
        load_ground_truth(tmp_path / "nope", ["a.png"])
    with pytest.raises(ValueError):
        load_ground_truth(box_scene / "gt_colmap", ["a.png", "b.png"])
    with pytest.raises(FileNotFoundError):
        list_images(tmp_path / "nope")
    with pytest.raises(ValueError):
        list_images(tmp_path)  # a folder without images


def test_reconstruct_checks_the_ground_truth_before_any_work(box_scene, tmp_path):
    other = tmp_path / "other_gt"
    other.mkdir()
    (other / "cameras.txt").write_text("1 PINHOLE 640 480 560 560 320 240\n")
    (other / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 1 0 0 1 b.png\n\n")
    (other / "points3D.txt").write_text("")
    workspace = tmp_path / "workspace"
    with pytest.raises(ValueError) as info:
        reconstruct(box_scene / "images", workspace, options=options(), ground_truth=other)
    assert str(other) in str(info.value) and "a.png" in str(info.value)
    assert not workspace.exists()
    with pytest.raises(ValueError, match="rho_edge"):
        reconstruct(box_scene / "images", workspace,
                    options=options(quickmatch=QuickMatchOptions(rho_edge=-1.0)))
    assert not workspace.exists()


def test_match_database_on_extracted_features(box_db):
    summary = match_database(box_db, options())
    raw = assert_written_matches_valid(box_db)
    assert_summary_agrees_with_database(summary, box_db, raw, 10, summary.num_features)
    hist = summary.track_length_histogram
    assert summary.num_tracks == sum(hist.values()) > 0
    # Tracks are the components of the written matches: connected (at least k - 1 matches
    # each), at most complete (the gate may leave pairs of a track out).
    assert (sum(v * (k - 1) for k, v in hist.items()) <= summary.num_matches_written
            <= sum(v * k * (k - 1) // 2 for k, v in hist.items()))
    # All 45 pairs of this small ring see each other; most survive verification.
    assert summary.num_verified_pairs >= 30
    assert summary.num_inlier_matches > 1000
    counts = keypoint_counts(box_db)
    consistency = measure_track_consistency(counts, raw)
    assert consistency.num_tracks == summary.num_tracks
    assert consistency.num_conflicted_tracks == 0
    _, verified = read_verified_matches(box_db)
    assert measure_track_consistency(counts, verified).num_conflicted_tracks == 0
    assert sum(len(m) for m in verified.values()) == summary.num_inlier_matches
    configs = read_two_view_configs(box_db)
    assert set(configs) <= set(raw)
    assert staged_leftovers(box_db.parent) == []


def _twins_in_two_written_tracks(database_path: Path) -> int:
    """Keypoints (one image, one x and y) whose features lie in two written tracks."""
    from colmap_multimatch.database import read_feature_set
    from colmap_multimatch.evaluate import label_components
    from colmap_multimatch.tracks import group_twins

    features = read_feature_set(database_path)
    # component_labels' feature order: the images in the FeatureSet's order (by name since
    # 65f9c0b; COLMAP's extraction may number them otherwise), keypoints as stored.
    assert np.array_equal(features.keypoint_index, np.concatenate(
        [np.arange(n) for n in np.diff(features.offsets)]))
    labels = label_components(keypoint_counts(database_path), read_raw_pairs(database_path),
                              features.image_ids)
    assert labels.shape == (features.num_features,)
    members, starts = group_twins(features.keypoints, features.image_index)
    count = 0
    for a, b in zip(starts[:-1], starts[1:]):
        tracks = labels[members[a:b]]
        count += np.unique(tracks[tracks >= 0]).size >= 2
    return count


def test_a_keypoints_twins_stay_in_one_written_track(box_features_db, tmp_path):
    """SIFT gives a keypoint a descriptor per dominant orientation: the sample scene has such
    twins in two tracks unless twin_keypoints keeps only the longer track's; what else
    the shorter track saw joins it, so about as many matches are written."""
    counts, written = {}, {}
    for twins in (False, True):
        database = copy_database(box_features_db, tmp_path / f"twins_{twins}.db")
        written[twins] = match_database(database, options(twin_keypoints=twins)
                                        ).num_matches_written
        assert_written_matches_valid(database)
        counts[twins] = _twins_in_two_written_tracks(database)
    assert counts[False] > 10
    assert counts[True] == 0
    assert written[True] >= 0.9 * written[False]


def test_an_unreadable_image_is_a_clear_error_and_leaves_the_workspace_usable(box_scene, tmp_path):
    images = shutil.copytree(box_scene / "images", tmp_path / "images")
    workspace = tmp_path / "workspace"
    report = reconstruct(images, workspace, options=options())
    assert report.models[0]["num_registered_images"] == 10
    before = (workspace / "database.db").read_bytes()
    (images / "broken.png").write_bytes(b"this is not a PNG file")
    with pytest.raises(ValueError, match="broken.png"):
        reconstruct(images, workspace, options=options(), redo=True)
    # The workspace keeps its complete database, and no staged file is left behind.
    assert (workspace / "database.db").read_bytes() == before
    assert not [p.name for p in workspace.iterdir() if p.name.startswith(".")]
    (images / "broken.png").unlink()
    assert reconstruct(images, workspace, options=options()).reused == ["features", "matches"]


def test_game_method_reconstructs_the_sample_scene(box_db, box_scene, tmp_path):
    """The game method's defaults are SfM-usable: on the sample scene (views 20 degrees apart
    on an arc) every image registers and the relative poses are accurate."""
    from colmap_multimatch import Method
    from colmap_multimatch.mapping import incremental_mapping

    match_database(box_db, options(method=Method.GAME))
    _, inliers = read_verified_matches(box_db)
    assert measure_track_consistency(keypoint_counts(box_db), inliers).num_conflicted_tracks == 0
    reconstructions, models, _ = incremental_mapping(box_db, box_scene / "images",
                                                     tmp_path / "sparse", progress=False)
    assert models and models[0].num_registered_images == 10
    best = max(reconstructions.values(), key=lambda r: r.num_reg_images())
    errors = measure_relative_pose_errors(best,
                                          pycolmap.Reconstruction(str(box_scene / "gt_colmap")))
    assert compute_pose_auc(errors)[5] > 80.0


def test_kept_models_are_colmaps_rule_plus_each_folders_largest():
    from colmap_multimatch.mapping import select_kept_models

    big = [f"a/{i}" for i in range(12)]
    # One folder: COLMAP's rule (>= min(10, 0.8 N)); the largest model is kept whatever its size.
    assert select_kept_models([big, big[:3]], 40, 10) == [0]
    assert select_kept_models([big[:4], big[4:7]], 40, 10) == [0]
    assert select_kept_models([big, big[:10], big[:9]], 40, 10) == [0, 1]
    # Small collections: 0.8 N below min_model_size.
    assert select_kept_models([big[:6], big[6:11]], 6, 10) == [0, 1]
    # Several folders: each keeps its largest model; the second-largest of b is dropped.
    b = [f"b/{i}" for i in range(5)]
    assert select_kept_models([big, b[:3], b[3:], ["c/0", "c/1"]], 40, 10) == [0, 1, 3]
    # A model counts for the folder it holds most images of.
    mixed = big[:2] + b
    assert select_kept_models([big, mixed], 40, 10) == [0, 1]


def _split_box(database: Path, images: Path, tmp_path: Path, *, folders: bool) -> Path:
    """The matched sample scene cut into two unrelated halves (no geometry between images
    1-5 and 6-10), the halves in folders a/ and b/ if ``folders``."""
    import sqlite3

    from colmap_multimatch.database import read_image_ids_and_names

    halves = {i: "a" if k < 5 else "b"
              for k, (i, _) in enumerate(sorted(read_image_ids_and_names(database),
                                                key=lambda item: item[1]))}
    linked = tmp_path / "linked"
    with sqlite3.connect(database) as connection:
        for pair_id, in connection.execute("SELECT pair_id FROM two_view_geometries").fetchall():
            first, second = pycolmap.pair_id_to_image_pair(pair_id)
            if halves[first] != halves[second]:
                connection.execute("DELETE FROM two_view_geometries WHERE pair_id = ?",
                                   (pair_id,))
        for image_id, name in connection.execute("SELECT image_id, name FROM images").fetchall():
            new = f"{halves[image_id]}/{name}" if folders else name
            connection.execute("UPDATE images SET name = ? WHERE image_id = ?", (new, image_id))
            (linked / new).parent.mkdir(parents=True, exist_ok=True)
            (linked / new).symlink_to((images / name).resolve())
    return linked


@pytest.mark.parametrize("folders", [True, False])
def test_unrelated_components_are_mapped_alone_and_each_folder_keeps_its_model(
        box_db, box_scene, tmp_path, folders):
    """Two view-graph components of 5 images: each is mapped on its own; in folders a/ and b/
    each folder keeps its model (COLMAP alone keeps a scene's only model), in one folder the
    second 5-image model falls under COLMAP's min(10, 0.8 * 10) and is dropped."""
    from colmap_multimatch.mapping import find_view_graph_components, incremental_mapping

    match_database(box_db, options())
    images = _split_box(box_db, box_scene / "images", tmp_path, folders=folders)
    components = find_view_graph_components(box_db, 15)
    assert [len(c) for c in components] == [5, 5]
    assert len({n.split("/")[0] for n in components[0]}) == 1 or not folders
    output = tmp_path / "sparse"
    reconstructions, models, _ = incremental_mapping(box_db, images, output, progress=False)
    registered = [sorted(reconstructions[m.index].images[i].name
                         for i in reconstructions[m.index].reg_image_ids()) for m in models]
    assert len(models) == (2 if folders else 1)
    assert all(len(names) == 5 for names in registered)
    if folders:
        assert sorted({n.split("/")[0] for n in names}.pop() for names in registered) == ["a", "b"]
    assert sorted(p.name for p in output.iterdir()) == [str(i) for i in range(len(models))]
    for index in reconstructions:
        assert pycolmap.Reconstruction(str(output / str(index))).num_reg_images() == 5

