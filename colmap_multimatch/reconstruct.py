"""From a folder of images to a reconstruction: features, our matcher, mapping, a report.

The workspace holds ``database.db``, ``sparse/N/`` models and ``report.json``. Work already
in the workspace (features, matches) is reused unless ``redo`` is asked for.
"""

from __future__ import annotations

import contextlib
import logging
import os
import platform
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pycolmap

from . import database as db
from ._deprecation import deprecated_aliases
from .background import run_with_progress
from .matcher import MatchSummary, match_database
from .options import ExtractionOptions, MultiMatchOptions

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm", ".webp"}


def list_images(image_path: str | os.PathLike) -> list[str]:
    """Names (relative paths) of the image files under a folder, sorted."""
    folder = Path(image_path)
    if folder.is_file():
        raise NotADirectoryError(f"--image_path {str(folder)!r} is a file: name the folder "
                                 "that holds the images")
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {str(folder)!r} does not exist")
    names = sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if not names:
        raise ValueError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) in {str(folder)!r}")
    return names


def load_ground_truth(path: str | os.PathLike, image_names: list[str]) -> pycolmap.Reconstruction:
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


def make_extraction_options(extraction: ExtractionOptions, num_threads: int = -1) -> tuple:
    """pycolmap's (ImageReaderOptions, FeatureExtractionOptions) of ``extraction``, on the
    CPU."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = extraction.camera_model
    options = pycolmap.FeatureExtractionOptions()
    options.max_image_size = extraction.max_image_size
    options.num_threads = num_threads
    options.use_gpu = False
    options.sift.max_num_features = extraction.max_num_features
    options.sift.peak_threshold = extraction.peak_threshold
    return reader, options


def extract_features(image_path: Path, database_path: Path,
                     extraction: ExtractionOptions | None = None, *, num_threads: int = -1,
                     progress: bool = True, **legacy) -> None:
    """pycolmap SIFT extraction (CPU) into a new database, staged then renamed into place.

    ``extraction`` holds COLMAP's extraction options (:class:`ExtractionOptions`); 0.2's
    keyword arguments (``camera_model=``, ``max_image_size=``, ...) still work, with a
    DeprecationWarning.

    Raises ValueError, leaving ``database_path`` as it was, if some image cannot be read.
    """
    extraction = ExtractionOptions.from_legacy(extraction, legacy, "extract_features")
    extraction.check()
    names = list_images(image_path)
    database_path = Path(database_path)
    reader, options = make_extraction_options(extraction, num_threads)
    mode = extraction.camera_mode
    # The database's own run lock: one writer, and a dead run's staged file is removed.
    with db.RunLock(database_path) as lock:
        staged = lock.staged("extracting")
        run_with_progress(
            lambda: pycolmap.extract_features(str(staged), str(image_path), camera_mode=mode,
                                              reader_options=reader,
                                              extraction_options=options,
                                              device=pycolmap.Device.cpu),
            total=len(names), desc="feature extraction", unit="images", progress=progress)
        unreadable = sorted(set(names) - set(db.read_image_names(staged)))
        if unreadable:
            raise ValueError(_unreadable_message(image_path, names, unreadable,
                                                 extraction.camera_mode
                                                 == pycolmap.CameraMode.SINGLE))
        db.checkpoint(staged)  # the rename below carries the file only, not its -wal
        if database_path.exists():
            # Fold and close the old file's log first: a -wal left beside the new file (by a
            # killed reader) would otherwise be replayed into it.
            db.checkpoint(database_path)
        os.replace(staged, database_path)


def _unreadable_message(image_path: Path, names: list[str], unreadable: list[str],
                        single_camera: bool) -> str:
    """Why extraction skipped images: COLMAP's single camera refuses other image sizes."""
    shown = ", ".join(unreadable[:5]) + (" ..." if len(unreadable) > 5 else "")
    sizes = {}
    try:
        from PIL import Image

        for name in names:
            with contextlib.suppress(Exception), Image.open(Path(image_path) / name) as image:
                sizes[name] = image.size
    except ImportError:
        pass
    readable = [n for n in unreadable if n in sizes]
    if single_camera and readable and len(set(sizes.values())) > 1:
        kept = sorted({sizes[n] for n in names if n in sizes and n not in unreadable})
        return (f"{len(unreadable)} of {len(names)} images in {str(image_path)!r} differ in "
                f"size from the others (e.g. {readable[0]!r} is {sizes[readable[0]][0]}x"
                f"{sizes[readable[0]][1]}, the single camera {kept[0][0] if kept else '?'}x"
                f"{kept[0][1] if kept else '?'}): pass --ImageReader.single_camera 0 to give "
                "each image its own camera")
    return (f"{len(unreadable)} of {len(names)} images in {str(image_path)!r} could not be "
            f"read: {shown}; fix or remove them and run again")


@dataclass
class ReconstructReport:
    workspace_path: str
    num_images: int
    #: Images the folder gained since the last run: extracted, matched in add mode and
    #: registered into the previous model.
    added: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    #: What was redone, and why (changed images or options).
    redone: dict[str, str] = field(default_factory=dict)
    match: dict = field(default_factory=dict)
    models: list[dict] = field(default_factory=list)
    auc: dict | None = None
    timings: dict[str, float] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    options: dict = field(default_factory=dict)

    def summary(self) -> str:
        lines = [f"workspace: {self.workspace_path}"]
        if self.added:
            lines.append(f"added since the last run: {len(self.added)} images (e.g. "
                         f"{self.added[0]!r})")
        if self.reused:
            lines.append(f"reused from the workspace: {', '.join(self.reused)}")
        for what, why in self.redone.items():
            lines.append(f"{what} made again: {why}")
        if self.match:
            lines.append(f"matcher: {self.match.get('num_tracks', '?')} tracks, "
                         f"{self.match.get('num_verified_pairs', '?')} verified pairs, "
                         f"{self.match.get('num_inlier_matches', '?')} inlier matches")
        if not self.models:
            lines.append("no model reconstructed")
        for model in self.models:
            lines.append(
                f"model {model['index']}: {model['num_registered_images']}/{self.num_images} "
                f"images "
                f"registered, {model['num_points3D']} 3D points, mean track length "
                f"{model['mean_track_length']:.2f}, mean reprojection error "
                f"{model['mean_reprojection_error']:.3f} px")
        if self.auc is not None:
            lines.append("relative-pose AUC @1/3/5/10 deg: "
                         + " / ".join(f"{self.auc[t]:.1f}" for t in sorted(self.auc)))
        lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.timings.items()))
        return "\n".join(lines)


def ensure_features(lock: db.RunLock, image_path: Path, names: list[str], database_path: Path,
                    extraction: ExtractionOptions, state: dict, *, redo: bool,
                    num_threads: int = -1, progress: bool = True) -> tuple[dict, str | None]:
    """The workspace's features database, reused while what made it still holds (every
    image's size, mtime and SHA-256, the extraction options: ``state["features"]``), else
    extracted again. Returns the workspace state (after an extraction: the new record, the
    matches' gone) and why the features were made again (None: reused)."""
    from . import workspace as ws

    records = ws.record_images(image_path, names, state.get("features", {}).get("images"))
    existed = database_path.exists()
    why = ("--redo" if redo else ws.explain_stale_features(state, records, extraction.todict())
           if existed else f"no {database_path.name} in the workspace")
    if why is None:
        return state, None
    if existed:
        logger.warning("extracting features again: %s", why)
    logger.info("stage: extraction")
    extract_features(image_path, database_path, extraction, num_threads=num_threads,
                     progress=progress)
    # Recorded once the new database is in place (a failed extraction keeps the old).
    state = {"features": {"options": extraction.todict(), "images": records}}
    ws.write_state(lock.folder, state, lock)
    return state, why


def add_features(lock: db.RunLock, image_path: Path, added: list[str], database_path: Path,
                 extraction: ExtractionOptions, *, num_threads: int = -1,
                 progress: bool = True) -> None:
    """The images ``added`` extracted into the workspace's database beside its images: on a
    copy (SQLite's backup), renamed into place once complete, so that a failure or a kill
    leaves the database as it was."""
    reader, options = make_extraction_options(extraction, num_threads)
    staged = lock.staged("extracting")
    db.checkpoint(database_path)
    db.backup_database(database_path, staged)
    run_with_progress(
        lambda: pycolmap.extract_features(str(staged), str(image_path), image_names=added,
                                          camera_mode=extraction.camera_mode,
                                          reader_options=reader, extraction_options=options,
                                          device=pycolmap.Device.cpu),
        total=len(added), desc="feature extraction (added images)", unit="images",
        progress=progress)
    unreadable = sorted(set(added) - set(db.read_image_names(staged)))
    if unreadable:
        raise ValueError(_unreadable_message(image_path, added, unreadable,
                                             extraction.camera_mode == pycolmap.CameraMode.SINGLE))
    db.checkpoint(staged)
    os.replace(staged, database_path)


def record_matcher(options: MultiMatchOptions, verification_options) -> dict:
    """The options that make the matches, as the workspace records them (effective ones:
    presets applied; what does not change the matches left out)."""
    matcher = options.effective().todict()
    for key in ("overwrite", "add_images", "progress", "num_threads", "busy_timeout",
                "compile_ahead"):
        matcher.pop(key, None)
    verification = (verification_options or pycolmap.TwoViewGeometryOptions()).todict()
    return {"matcher": matcher, "verification": verification}


def reconstruct(image_path: str | os.PathLike, workspace_path: str | os.PathLike, *,
                options: MultiMatchOptions | None = None,
                extraction: ExtractionOptions | None = None, verification_options=None,
                ground_truth: str | os.PathLike | None = None, redo: bool = False,
                mapper="incremental", mapping: dict | None = None,
                **legacy) -> ReconstructReport:
    """Image folder -> features -> multi-image matching -> mapping -> report.

    ``mapper`` is mapping.Mapper: incremental (pycolmap.incremental_mapping, COLMAP's
    default) or global (pycolmap.global_mapping, after the view graph's calibration for
    cameras without a focal-length prior); ``mapping`` holds mapping.map_database's
    ``options`` and ``calibrate`` (the command line's --GlobalMapper.* flags).

    Features and matches already in the workspace are reused only when what made them still
    holds (the images' content, the extraction and matcher options; ``state.json``). A
    folder that only gained images keeps them: the new images are extracted into the
    database, matched in add mode (``MultiMatchOptions.add_images``) and, with the
    incremental mapper, registered into the previous model (the global mapper maps again). The
    model is mapped into a staging folder and replaces ``sparse/`` only on success: a failed
    mapping raises and keeps the previous model and report.

    Raises
    ------
    NoModelError
        No model could be reconstructed (the previous one, if any, is kept).
    """
    from . import __version__
    from . import workspace as ws
    from .evaluate import compute_best_model_auc
    from .mapping import Mapper, continue_incremental_mapping, map_database

    mapper = Mapper(mapper)
    options = options or MultiMatchOptions()
    options.check()
    extraction = ExtractionOptions.from_legacy(extraction, legacy, "reconstruct")
    extraction.check()
    db.check_verification_options(verification_options)
    image_path, workspace = Path(image_path), Path(workspace_path)
    names = list_images(image_path)
    truth = load_ground_truth(ground_truth, names) if ground_truth is not None else None
    record = record_matcher(options, verification_options)
    with ws.open_workspace(workspace) as lock:
        database_path = workspace / "database.db"
        sparse = workspace / "sparse"
        ws.recover(sparse)
        state = ws.read_state(workspace)
        report = ReconstructReport(
            workspace_path=str(workspace), num_images=len(names),
            versions={"colmap_multimatch": __version__, "pycolmap": pycolmap.__version__,
                      "python": platform.python_version()},
            options={"matcher": record["matcher"], "verification": record["verification"],
                     "extraction": extraction.todict(), "random_seed": options.random_seed,
                     "mapper": mapper.value})

        start = time.perf_counter()
        existed = database_path.exists()
        if existed and not redo and "matches" in state and not ws.explain_stale_matches(
                state, record):
            records = ws.record_images(image_path, names,
                                       state.get("features", {}).get("images"))
            report.added = ws.find_added_images(state, records, extraction.todict())
            if report.added:
                logger.info("stage: extraction of %d added images", len(report.added))
                add_features(lock, image_path, report.added, database_path, extraction,
                             num_threads=options.num_threads, progress=options.progress)
                state["features"] = {"options": extraction.todict(), "images": records}
                ws.write_state(workspace, state, lock)
                report.reused.append(f"features of {len(names) - len(report.added)} images")
        state, why = ensure_features(lock, image_path, names, database_path, extraction, state,
                                     redo=redo, num_threads=options.num_threads,
                                     progress=options.progress)
        if why is None and not report.added:
            report.reused.append("features")
        elif why is not None and existed:
            report.redone["features"] = why
        report.timings["extraction"] = time.perf_counter() - start

        start = time.perf_counter()
        why = "--redo" if redo else ws.explain_stale_matches(state, record)
        if why is None and report.added and db.count_existing_matches(database_path)[1] > 0:
            summary = match_database(database_path, replace(options, add_images=True,
                                                            overwrite=False),
                                     verification_options=verification_options)
            report.reused.append("matches of the old image pairs")
            report.match = summary.todict()
            state["matches"] = {"options": record, "summary": report.match}
            ws.write_state(workspace, state, lock)
        elif why is None and db.count_existing_matches(database_path)[1] > 0:
            report.reused.append("matches")
            report.match = state["matches"].get("summary", {})
        else:
            if "matches" in state:
                logger.warning("matching again: %s", why)
                report.redone["matches"] = why
            state.pop("matches", None)
            ws.write_state(workspace, state, lock)
            summary: MatchSummary = match_database(
                database_path, replace(options, overwrite=True, add_images=False),
                verification_options=verification_options)
            report.match = summary.todict()
            state["matches"] = {"options": record, "summary": report.match}
            ws.write_state(workspace, state, lock)
        report.timings["matching"] = time.perf_counter() - start
        if not report.match.get("num_verified_pairs", 1):
            raise NoModelError(
                f"COLMAP's verification kept no image pair of the {report.num_images} images "
                "(the matcher wrote " f"{report.match.get('num_pairs_written', 0)}): the images "
                "may not overlap, or have too few features (--SiftExtraction.max_num_features);"
                " the previous model, if any, is kept")

        staging = lock.staged("sparse")
        logger.info("stage: mapping")
        if report.added and mapper is Mapper.INCREMENTAL and sparse.is_dir():
            # The previous model continued: its images stay registered, the new join it.
            reconstructions, models, seconds = continue_incremental_mapping(
                database_path, image_path, staging, sparse, report.added,
                (mapping or {}).get("options"), progress=options.progress)
        else:
            reconstructions, models, seconds = map_database(
                database_path, image_path, staging, mapper, **(mapping or {}),
                progress=options.progress)
        report.timings["mapping"] = seconds
        report.models = [m.todict() for m in models]
        if not models:
            raise NoModelError(
                f"{mapper.value} mapping built no model from the "
                f"{report.match.get('num_verified_pairs', '?')} verified image pairs; the "
                f"previous model, if any, is kept in {str(sparse)!r}")
        if truth is not None:
            report.auc = compute_best_model_auc(list(reconstructions.values()), truth)
        logger.info("stage: swap")
        ws.swap_in(staging, sparse)
        ws.write_json_atomically(workspace / "report.json", vars(report),
                                 lock.staged("report.json"))
        logger.info("stage: done")
    return report


class NoModelError(RuntimeError):
    """No model was reconstructed; the workspace keeps its previous one."""


__getattr__ = deprecated_aliases(globals())
