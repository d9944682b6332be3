"""From a folder of images to a reconstruction: features, our matcher, mapping, a report.

The workspace holds ``database.db``, ``sparse/N/`` models and ``report.json``. Work already
in the workspace (features, matches) is reused unless ``redo`` is asked for.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pycolmap

from . import database as db
from .matcher import MatchSummary, match_database
from .options import MultiMatchOptions

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm", ".webp"}


def list_images(image_path: str | os.PathLike) -> list[str]:
    """Names (relative paths) of the image files under a folder, sorted."""
    folder = Path(image_path)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {str(folder)!r} does not exist")
    names = sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if not names:
        raise ValueError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) in {str(folder)!r}")
    return names


def load_ground_truth(path: str | os.PathLike, image_names: list[str]) -> "pycolmap.Reconstruction":
    """A ground-truth COLMAP model whose image names match the folder's; ValueError if not."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"ground-truth model {str(path)!r} does not exist")
    try:
        model = pycolmap.Reconstruction(str(path))
    except Exception as error:
        raise ValueError(f"cannot read ground-truth model {str(path)!r}: {error}") from error
    names = {image.name for image in model.images.values()}
    common = names & set(image_names)
    if len(common) < 2:
        raise ValueError(f"ground-truth model {str(path)!r} shares {len(common)} image names with "
                         f"the image folder (it has e.g. {sorted(names)[:3]}, the folder "
                         f"{image_names[:3]}): it must describe the same images")
    return model


def extract_features(image_path: Path, database_path: Path, *, camera_model: str = "SIMPLE_RADIAL",
                     single_camera: bool = True, max_image_size: int = 3200,
                     max_num_features: int = 8192, peak_threshold: float | None = None,
                     num_threads: int = -1, progress: bool = True) -> None:
    """pycolmap SIFT extraction (CPU) into a new database, staged then renamed into place.

    ``max_image_size`` -1 keeps images at full size; ``peak_threshold`` None keeps SIFT's
    default (0.0067; lower finds more features).

    Raises ValueError, leaving ``database_path`` as it was, if some image cannot be read.
    """
    names = list_images(image_path)
    staged = database_path.with_name(f".{database_path.name}.extracting.tmp")
    db.remove_database_files(staged)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.num_threads = num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = max_num_features
    if peak_threshold is not None:
        extraction.sift.peak_threshold = peak_threshold
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO
    try:
        db.run_with_progress(
            lambda: pycolmap.extract_features(str(staged), str(image_path), camera_mode=mode,
                                              reader_options=reader,
                                              extraction_options=extraction,
                                              device=pycolmap.Device.cpu),
            total=len(names), desc="feature extraction", unit="images", progress=progress)
        unreadable = sorted(set(names) - set(db.image_names(staged)))
        if unreadable:
            shown = ", ".join(unreadable[:5]) + (" ..." if len(unreadable) > 5 else "")
            raise ValueError(f"{len(unreadable)} of {len(names)} images in {str(image_path)!r} "
                             f"could not be read: {shown}; fix or remove them and run again")
        db.checkpoint(staged)  # the rename below carries the file only, not its -wal
        os.replace(staged, database_path)
    finally:
        db.remove_database_files(staged)


@dataclass
class ReconstructReport:
    workspace_path: str
    num_images: int
    reused: list[str] = field(default_factory=list)
    match: dict = field(default_factory=dict)
    models: list[dict] = field(default_factory=list)
    auc: dict | None = None
    timings: dict[str, float] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    options: dict = field(default_factory=dict)

    def summary(self) -> str:
        lines = [f"workspace: {self.workspace_path}"]
        if self.reused:
            lines.append(f"reused from the workspace: {', '.join(self.reused)}")
        if self.match:
            lines.append(f"matcher: {self.match.get('num_tracks', '?')} tracks, "
                         f"{self.match.get('num_verified_pairs', '?')} verified pairs, "
                         f"{self.match.get('num_inlier_matches', '?')} inlier matches")
        if not self.models:
            lines.append("no model reconstructed")
        for model in self.models:
            lines.append(
                f"model {model['index']}: {model['num_registered_images']}/{self.num_images} images "
                f"registered, {model['num_points3D']} 3D points, mean track length "
                f"{model['mean_track_length']:.2f}, mean reprojection error "
                f"{model['mean_reprojection_error']:.3f} px")
        if self.auc is not None:
            lines.append("relative-pose AUC @1/3/5/10 deg: "
                         + " / ".join(f"{self.auc[t]:.1f}" for t in sorted(self.auc)))
        lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.timings.items()))
        return "\n".join(lines)


def reconstruct(image_path: str | os.PathLike, workspace_path: str | os.PathLike, *,
                options: MultiMatchOptions | None = None, verification_options=None,
                ground_truth: str | os.PathLike | None = None, camera_model: str = "SIMPLE_RADIAL",
                single_camera: bool = True, max_image_size: int = 3200,
                max_num_features: int = 8192, redo: bool = False) -> ReconstructReport:
    """Image folder -> features -> multi-image matching -> incremental mapping -> report."""
    from . import __version__
    from .evaluate import best_model_auc
    from .mapping import incremental_mapping

    options = options or MultiMatchOptions()
    options.check()
    image_path, workspace = Path(image_path), Path(workspace_path)
    names = list_images(image_path)
    truth = load_ground_truth(ground_truth, names) if ground_truth is not None else None
    workspace.mkdir(parents=True, exist_ok=True)
    database_path = workspace / "database.db"
    report = ReconstructReport(
        workspace_path=str(workspace), num_images=len(names),
        versions={"colmap_multimatch": __version__, "pycolmap": pycolmap.__version__,
                  "python": platform.python_version()},
        options={"matcher": options.todict(), "camera_model": camera_model,
                 "single_camera": single_camera, "max_image_size": max_image_size,
                 "max_num_features": max_num_features, "random_seed": options.random_seed})

    start = time.perf_counter()
    stale = database_path.exists() and set(db.image_names(database_path)) != set(names)
    if stale:
        logger.warning("the images in %s changed since %s was made: extracting again",
                       image_path, database_path)
    if redo or stale or not database_path.exists():
        extract_features(image_path, database_path, camera_model=camera_model,
                         single_camera=single_camera, max_image_size=max_image_size,
                         max_num_features=max_num_features, num_threads=options.num_threads,
                         progress=options.progress)
        matched = False
    else:
        report.reused.append("features")
        matched = db.existing_matches(database_path)[1] > 0
    report.timings["extraction"] = time.perf_counter() - start

    start = time.perf_counter()
    if matched:
        report.reused.append("matches")
    else:
        match_options = replace(options, overwrite=True)
        summary: MatchSummary = match_database(database_path, match_options,
                                               verification_options=verification_options)
        report.match = summary.todict()
    report.timings["matching"] = time.perf_counter() - start

    sparse = workspace / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    reconstructions, models, seconds = incremental_mapping(database_path, image_path, sparse,
                                                           progress=options.progress)
    report.timings["mapping"] = seconds
    report.models = [m.todict() for m in models]
    if truth is not None:
        report.auc = best_model_auc(list(reconstructions.values()), truth)
    (workspace / "report.json").write_text(json.dumps(
        {k: v for k, v in vars(report).items()}, indent=2, default=str))
    return report
