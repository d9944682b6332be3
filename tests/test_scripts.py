"""The measuring scripts: heldout_scenes.py's variants hold the kept images (links, not
copies) and the scene's ground truth cut to them, readable by pycolmap as the benchmark reads
it; the benchmark scripts make their result files' folders before they run."""

import subprocess
import sys

import numpy as np
import pycolmap

from _helpers import REPO

SCRIPT = REPO / "scripts" / "heldout_scenes.py"


def _scene(root, num_images: int):
    """A scene in the shared layout: images/ and a gt_colmap text model, one camera per
    image."""
    scene = root / "scan37"
    (scene / "images").mkdir(parents=True)
    (scene / "gt_colmap").mkdir()
    reconstruction = pycolmap.Reconstruction()
    for i in range(1, num_images + 1):
        name = f"{i - 1:06d}.jpg"
        (scene / "images" / name).write_bytes(bytes([i]))
        reconstruction.add_camera_with_trivial_rig(pycolmap.Camera(
            camera_id=i, model="PINHOLE", width=100, height=80, params=[90.0 + i, 90, 50, 40]))
        image = pycolmap.Image(image_id=i, name=name, camera_id=i)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([float(i), 0.0, 0.0]))
        reconstruction.add_image_with_trivial_frame(image, pose)
    reconstruction.write_text(str(scene / "gt_colmap"))
    return scene


def test_a_variant_keeps_every_third_image_with_its_pose_and_camera(tmp_path):
    scene = _scene(tmp_path / "datasets", 7)  # the last image kept
    out = tmp_path / "heldout"
    result = subprocess.run([sys.executable, str(SCRIPT), "--datasets", str(scene.parent),
                             "--output", str(out), "--variants", "scan37-every3"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "scan37-every3: 3 images of scan37" in result.stdout
    variant = out / "scan37-every3"
    kept = ["000000.jpg", "000003.jpg", "000006.jpg"]
    links = sorted((variant / "images").iterdir())
    assert [p.name for p in links] == kept
    assert all(p.is_symlink() and p.resolve() == (scene / "images" / p.name).resolve()
               for p in links)
    original = pycolmap.Reconstruction(str(scene / "gt_colmap"))
    cut = pycolmap.Reconstruction(str(variant / "gt_colmap"))
    assert sorted(image.name for image in cut.images.values()) == kept
    assert sorted(cut.cameras) == [1, 4, 7]
    for image_id, image in cut.images.items():
        assert image.name == original.images[image_id].name
        assert np.allclose(image.cam_from_world().translation,
                           original.images[image_id].cam_from_world().translation)
        assert cut.cameras[image.camera_id].params.tolist() == \
            original.cameras[image.camera_id].params.tolist()


def test_an_existing_variant_is_not_overwritten_and_a_missing_scene_is_skipped(tmp_path):
    scene = _scene(tmp_path / "datasets", 4)
    out = tmp_path / "heldout"
    (out / "scan37-every2").mkdir(parents=True)
    result = subprocess.run([sys.executable, str(SCRIPT), "--datasets", str(scene.parent),
                             "--output", str(out), "--variants", "scan37-every2",
                             "fountain-P11-every2"], capture_output=True, text=True)
    assert result.returncode != 0
    assert "exists" in result.stderr
    assert list((out / "scan37-every2").iterdir()) == []
    result = subprocess.run([sys.executable, str(SCRIPT), "--datasets", str(scene.parent),
                             "--output", str(out), "--variants", "fountain-P11-every2"],
                            capture_output=True, text=True)
    assert result.returncode == 0
    assert "fountain-P11 not in" in result.stderr
    assert not (out / "fountain-P11-every2").exists()


def test_the_scripts_make_the_folder_of_their_results_file_before_they_run(tmp_path):
    """benchmark.py (and scaling.py, mixed_collection.py, dask_check.py, which take its
    argparse type) makes --output's and --markdown's folder when it parses them, so a
    missing folder cannot lose a long run's results when they are written at the end."""
    output, markdown = tmp_path / "a" / "b" / "r.json", tmp_path / "c" / "t.md"
    result = subprocess.run([sys.executable, str(REPO / "scripts" / "benchmark.py"),
                             "--datasets", str(tmp_path / "no-datasets"), "--output",
                             str(output), "--markdown", str(markdown)],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "nothing to benchmark" in result.stderr
    assert output.parent.is_dir() and markdown.parent.is_dir()
    for script in ("scaling.py", "mixed_collection.py", "dask_check.py"):
        assert "type=parse_output_file" in (REPO / "scripts" / script).read_text()
