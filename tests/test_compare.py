"""`compare`: the same features through several matchers, reported side by side."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from _helpers import verified_pairs
from colmap_multimatch.cli import main
from colmap_multimatch.compare import compare
from colmap_multimatch.evaluate import compute_pose_auc, measure_relative_pose_errors


@pytest.fixture(scope="module")
def compared(box_scene, tmp_path_factory):
    # A workspace whose name an SQLite URI built by hand would misread.
    workspace = tmp_path_factory.mktemp("compare") / "compare #1 %41 ü"
    report = compare(box_scene / "images", workspace, methods=["exhaustive", "quickmatch"],
                     ground_truth=box_scene / "gt_colmap")
    return workspace, report


def test_report_files_hold_the_figures(compared, box_scene):
    workspace, report = compared
    for name in ("report.json", "report.md", "auc.png", "track_lengths.png",
                 "exhaustive/points.ply", "quickmatch/points.ply"):
        assert (workspace / name).is_file(), name
    data = json.loads((workspace / "report.json").read_text())
    assert data["methods"] == ["exhaustive", "quickmatch"]
    assert data["versions"]["pycolmap"] == pycolmap.__version__
    assert data["options"]["random_seed"] == 0
    truth = pycolmap.Reconstruction(str(box_scene / "gt_colmap"))
    for method in data["methods"]:
        row = data["results"][method]
        # Against a direct computation from what the method left in the workspace.
        model = pycolmap.Reconstruction(str(workspace / method / "sparse" / "0"))
        assert row["registered"] == model.num_reg_images() == 10
        assert row["points3D"] == model.num_points3D()
        auc = compute_pose_auc(measure_relative_pose_errors(model, truth))
        assert row["auc5"] == pytest.approx(auc[5])
        database = pycolmap.Database.open(str(workspace / method / "database.db"))
        try:
            assert row["verified_pairs"] == verified_pairs(database)
            assert row["inlier_matches"] == database.num_inlier_matches()
            assert row["matches_written"] == database.num_matches()
        finally:
            database.close()
        assert row["models"] == len(row["model_summaries"]) >= 1
        assert 0.8 <= row["correct_track_ratio"] <= 1.0
        assert 0.9 <= row["inlier_precision"] <= 1.0 and 0.5 <= row["raw_precision"] <= 1.0
        assert row["raw_precision"] == row["correct_matches"] / row["matches_written"]
    # Our tracks are consistent by construction; what we write is what COLMAP keeps (the
    # exhaustive matcher writes its outliers too).
    ours, theirs = data["results"]["quickmatch"], data["results"]["exhaustive"]
    assert ours["conflicted_share"] == 0.0
    assert ours["raw_precision"] >= theirs["raw_precision"]
    assert ours["correct_track_ratio"] >= max(theirs["correct_track_ratio"], 0.9)
    assert set(data["cloud_distances"]) == {"exhaustive->quickmatch", "quickmatch->exhaustive"}
    assert all(np.isfinite(v) and v >= 0 for v in data["cloud_distances"].values())
    assert "| quickmatch |" in (workspace / "report.md").read_text()


def _own_copy(compared, tmp_path) -> Path:
    """A copy of the compared workspace for a test that runs compare in it again."""
    workspace = tmp_path / "workspace"
    shutil.copytree(compared[0], workspace)
    return workspace


def test_compare_reuses_the_features(compared, box_scene, tmp_path):
    workspace = _own_copy(compared, tmp_path)
    features = workspace / "features.db"
    before = features.stat().st_mtime_ns  # extraction would write a new file
    report = compare(box_scene / "images", workspace, methods=["quickmatch"])
    assert features.stat().st_mtime_ns == before
    assert report.results["quickmatch"]["registered"] == 10
    assert "auc5" not in report.results["quickmatch"]  # no ground truth this time


def test_bad_ground_truth_and_methods_leave_the_workspace_usable(compared, box_scene, tmp_path):
    workspace = _own_copy(compared, tmp_path)
    wrong = tmp_path / "gt"
    shutil.copytree(box_scene / "gt_colmap", wrong)
    text = (wrong / "images.txt").read_text().replace(".png", ".jpg")
    (wrong / "images.txt").write_text(text)
    with pytest.raises(ValueError, match="image names"):
        compare(box_scene / "images", workspace, methods=["quickmatch"], ground_truth=wrong)
    with pytest.raises(ValueError, match="methods"):
        compare(box_scene / "images", workspace, methods=["pairwise"])
    assert (workspace / "report.json").is_file()  # still the earlier, complete report
    assert main(["compare", "--image_path", str(box_scene / "images"), "--workspace_path",
                 str(workspace), "--methods", "quickmatch", "--ground_truth", str(wrong),
                 "--no_progress"]) == 1
