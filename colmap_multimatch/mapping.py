"""Mapping of a matched database: pycolmap's incremental mapper or its global mapper (GLOMAP),
and the models' summaries."""

from __future__ import annotations

import contextlib
import enum
import logging
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from . import _signals
from ._deprecation import deprecated_aliases
from .background import run_in_thread
from .database import (
    count_verified_pairs,
    make_staged_copy,
    open_database,
    read_image_ids_and_names,
    read_verified_image_pairs,
)

logger = logging.getLogger(__name__)


class Mapper(str, enum.Enum):
    """Which of COLMAP's mappers builds the model (COLMAP's ``--mapper`` values)."""

    INCREMENTAL = "incremental"  #: pycolmap.incremental_mapping: image by image, bundle adjusted
    GLOBAL = "global"  #: pycolmap.global_mapping (GLOMAP): rotation averaging, then positions


@dataclass
class ModelSummary:
    """Figures of one reconstructed model."""

    index: int
    num_registered_images: int
    num_images: int
    num_points3D: int
    mean_track_length: float
    mean_reprojection_error: float
    mean_observations_per_image: float

    def todict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        return (f"model {self.index}: {self.num_registered_images}/{self.num_images} images "
                f"registered, {self.num_points3D} 3D points, mean track length "
                f"{self.mean_track_length:.2f}, mean reprojection error "
                f"{self.mean_reprojection_error:.3f} px, "
                f"{self.mean_observations_per_image:.1f} observations per image")


def summarize_model(index: int, reconstruction: pycolmap.Reconstruction,
                    num_images: int) -> ModelSummary:
    return ModelSummary(
        index=index,
        num_registered_images=reconstruction.num_reg_images(),
        num_images=num_images,
        num_points3D=reconstruction.num_points3D(),
        mean_track_length=float(reconstruction.compute_mean_track_length()),
        mean_reprojection_error=float(reconstruction.compute_mean_reprojection_error()),
        mean_observations_per_image=float(reconstruction.compute_mean_observations_per_reg_image()),
    )


def find_folder(name: str) -> str:
    """The folder of an image name (``scene/image.jpg`` -> ``scene``; no folder: "")."""
    return name.rsplit("/", 1)[0] if "/" in name else ""


def find_view_graph_components(database_path: str | os.PathLike, min_num_matches: int
                               ) -> list[list[str]]:
    """Image names of each connected component of the verified view graph, largest first.

    An edge is an image pair with at least ``min_num_matches`` inlier matches, as the
    mapper's database cache loads them; images of no such pair are left out. Read without
    writing to the database.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    images = read_image_ids_and_names(database_path)
    pairs = read_verified_image_pairs(database_path, min_num_matches)
    if not images or not len(pairs):
        return []
    ids = np.array([image_id for image_id, _ in images], dtype=np.int64)
    names = [name for _, name in images]
    order = np.argsort(ids)
    first, second = pairs[:, 0], pairs[:, 1]
    rows = order[np.searchsorted(ids, first, sorter=order)]
    cols = order[np.searchsorted(ids, second, sorter=order)]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    _, labels = connected_components(graph, directed=False)
    degree = np.bincount(np.concatenate([rows, cols]), minlength=len(ids))
    components: dict[int, list[str]] = {}
    for index in np.flatnonzero(degree):
        components.setdefault(int(labels[index]), []).append(names[index])
    return sorted((sorted(c) for c in components.values()), key=lambda c: (-len(c), c[0]))


def select_kept_models(models: list[list[str]], num_images: int, min_model_size: int) -> list[int]:
    """Which models of a collection to keep: COLMAP's rule over the whole collection (a model
    of at least ``min(min_model_size, 0.8 * num_images)`` registered images), and besides it
    each folder's largest model (most registered images of that folder), as COLMAP keeps a
    scene's first model when the scene is mapped alone, whatever its size.

    ``models`` holds each model's registered image names, largest model first. Returns the
    kept models' positions, in order.
    """
    threshold = min(min_model_size, 0.8 * num_images)
    keep = {i for i, names in enumerate(models) if len(names) >= threshold}
    best: dict[str, tuple[int, int]] = {}
    for i, names in enumerate(models):
        for folder, count in Counter(find_folder(n) for n in names).items():
            if count > best.get(folder, (0, -1))[0]:
                best[folder] = (count, i)
    keep.update(i for _, i in best.values())
    return sorted(keep)


def write_kept_models(models: list[pycolmap.Reconstruction], output: Path, num_images: int,
                      min_model_size: int) -> dict[int, pycolmap.Reconstruction]:
    """The models that register an image, largest first, those :func:`select_kept_models`
    keeps written to ``output/<index>``: {index: model}."""
    models = [m for m in models if m.num_reg_images()]
    models.sort(key=lambda m: (-m.num_reg_images(), -m.num_points3D()))
    registered = [sorted(m.images[i].name for i in m.reg_image_ids()) for m in models]
    kept = select_kept_models(registered, num_images, min_model_size)
    logger.info("%d models; kept %d", len(models), len(kept))
    reconstructions = {}
    for index, position in enumerate(kept):
        folder = output / str(index)
        folder.mkdir(parents=True, exist_ok=True)
        models[position].write(str(folder))
        reconstructions[index] = models[position]
    return reconstructions


def incremental_mapping(database_path: str | os.PathLike, image_path: str | os.PathLike,
                        output_path: str | os.PathLike,
                        options: pycolmap.IncrementalPipelineOptions | None = None,
                        *, progress: bool = True
                        ) -> tuple[dict[int, pycolmap.Reconstruction], list[ModelSummary], float]:
    """pycolmap's incremental mapper on a matched database, with a progress bar; ``options``
    default :func:`make_default_incremental_options`.

    When the verified view graph falls apart into several connected components (a folder
    of unrelated scenes), each component is mapped on its own, as if it were the whole
    database (``IncrementalPipelineOptions.image_names``): no component waits on another's
    bundle adjustments, and COLMAP's model-size rule does not discard a small scene's only
    model because a larger scene shares the folder. The models kept are ``select_kept_models``'s.
    One component, ``image_names`` given, or ``multiple_models`` off: COLMAP's own run.

    Returns
    -------
    reconstructions : {index: pycolmap.Reconstruction}, written to ``output_path/<index>``,
        index 0 the largest
    summaries : list of ModelSummary, largest model first
    seconds : float
    """
    from tqdm.auto import tqdm

    with open_database(database_path) as database:
        num_images = database.num_images()
        num_verified = count_verified_pairs(database)
    if num_verified == 0:
        raise ValueError(f"{str(database_path)!r} has no two-view geometries: run the matcher "
                         "first (colmap-multimatch matcher --database_path ...)")
    output = Path(output_path)
    output.mkdir(parents=True, exist_ok=True)
    options = options or make_default_incremental_options()
    components = ([] if options.image_names or not options.multiple_models else
                  [c for c in find_view_graph_components(database_path, options.min_num_matches)
                   if len(c) >= 2])
    start = time.perf_counter()
    with tqdm(total=num_images, desc="incremental mapping", unit="image",
              disable=not progress, leave=False) as bar:
        callbacks = ({"initial_image_pair_callback": lambda: bar.update(2),
                      "next_image_callback": lambda: bar.update(1)} if progress else {})
        if len(components) <= 1:
            reconstructions = _map(database_path, image_path, output, options, callbacks)
        else:
            reconstructions = _map_components(database_path, image_path, output, options,
                                              callbacks, components, num_images)
    seconds = time.perf_counter() - start
    summaries = [summarize_model(index, rec, num_images) for index, rec in reconstructions.items()]
    summaries.sort(key=lambda s: (-s.num_registered_images, -s.num_points3D))
    return reconstructions, summaries, seconds


def _map(database_path, image_path, output: Path, options, callbacks, input_path=""
         ) -> dict[int, pycolmap.Reconstruction]:
    result: list = []
    # In a worker thread, so that Ctrl-C and SIGTERM reach the main thread at once (the
    # callbacks run in the worker, never raising into COLMAP).
    run_in_thread(lambda: result.append(pycolmap.incremental_mapping(
        str(database_path), str(image_path), str(output), options=options,
        input_path=str(input_path), **callbacks)))
    return result[0]


def _map_components(database_path, image_path, output: Path, options, callbacks,
                    components: list[list[str]], num_images: int
                    ) -> dict[int, pycolmap.Reconstruction]:
    """Each component mapped alone into a hidden folder of ``output`` (removed on any exit),
    then the kept models written to ``output/<index>``, largest first."""
    models: list[pycolmap.Reconstruction] = []
    with _signals.temporary_directory(dir=output, prefix=".components-") as scratch:
        for k, names in enumerate(components):
            component_options = pycolmap.IncrementalPipelineOptions(options.todict())
            component_options.image_names = names
            folder = Path(scratch) / str(k)
            folder.mkdir()
            start = time.perf_counter()
            models.extend(_map(database_path, image_path, folder, component_options,
                               callbacks).values())
            logger.info("view-graph component %d (%d images): mapped in %.1f s", k, len(names),
                        time.perf_counter() - start)
            _signals.rmtree(folder)  # written by pycolmap; only the returned models are kept
    logger.info("mapped %d view-graph components", len(components))
    return write_kept_models(models, output, num_images, options.min_model_size)


def continue_incremental_mapping(database_path: str | os.PathLike,
                                 image_path: str | os.PathLike, output_path: str | os.PathLike,
                                 previous_path: str | os.PathLike,
                                 new_images: list[str] | None = None,
                                 options: pycolmap.IncrementalPipelineOptions | None = None,
                                 *, progress: bool = True
                                 ) -> tuple[dict[int, pycolmap.Reconstruction],
                                            list[ModelSummary], float]:
    """The models of ``previous_path`` (``sparse/N``) continued with ``new_images``: each
    connected component of the verified view graph that holds a new image is mapped from
    the previous model of its images (``pycolmap.incremental_mapping``'s ``input_path``:
    its registered images stay, the new ones are registered into it), or from scratch if it
    has none; a previous model whose component gained no image is kept as it is. Written to
    ``output_path/<index>``, largest first, as :func:`incremental_mapping`'s. ``new_images``
    None: the database's images that no previous model holds."""
    options = options or make_default_incremental_options()
    output = Path(output_path)
    output.mkdir(parents=True, exist_ok=True)
    previous = []
    for folder in sorted(Path(previous_path).iterdir()) if Path(previous_path).is_dir() else []:
        if folder.is_dir() and ((folder / "images.bin").exists()
                                or (folder / "images.txt").exists()):
            model = pycolmap.Reconstruction(str(folder))
            previous.append((folder, model, {model.images[i].name for i in model.reg_image_ids()}))
    components = [set(c) for c in find_view_graph_components(database_path,
                                                             options.min_num_matches)]
    if new_images is None:
        held = set().union(*(names for _, _, names in previous))
        new_images = [name for _, name in read_image_ids_and_names(database_path)
                      if name not in held]
    added = set(new_images)
    with open_database(database_path) as database:
        num_images = database.num_images()
    models: list[pycolmap.Reconstruction] = []
    used = set()
    start = time.perf_counter()
    with _signals.temporary_directory(dir=output, prefix=".components-") as scratch:
        for k, component in enumerate(components):
            if not component & added:
                continue
            sources = [i for i, (_, _, names) in enumerate(previous) if names & component]
            source = max(sources, key=lambda i: len(previous[i][2] & component), default=None)
            component_options = pycolmap.IncrementalPipelineOptions(options.todict())
            component_options.image_names = sorted(component)
            folder = Path(scratch) / str(k)
            folder.mkdir()
            models.extend(_map(database_path, image_path, folder, component_options, {},
                               input_path=previous[source][0] if source is not None else "")
                          .values())
            if source is not None:
                used.add(source)
            logger.info("view-graph component %d (%d images, %d new): mapped %s in %.1f s", k,
                        len(component), len(component & added),
                        "on from its model" if source is not None else "from scratch",
                        time.perf_counter() - start)
            _signals.rmtree(folder)
    models += [model for i, (_, model, _) in enumerate(previous) if i not in used]
    seconds = time.perf_counter() - start
    reconstructions = write_kept_models(models, output, num_images, options.min_model_size)
    summaries = [summarize_model(index, rec, num_images) for index, rec in reconstructions.items()]
    summaries.sort(key=lambda s: (-s.num_registered_images, -s.num_points3D))
    return reconstructions, summaries, seconds


def find_cameras_without_focal_prior(database_path: str | os.PathLike) -> list[int]:
    """Ids of the database's cameras whose focal length is no prior (no EXIF focal length,
    no calibration given): the global mapper then needs the view graph's calibration."""
    with open_database(database_path) as database:
        return sorted(camera.camera_id for camera in database.read_all_cameras()
                      if not camera.has_prior_focal_length)


#: The bound on a camera's extra (distortion) parameters above which COLMAP calls the camera
#: bogus: its images are no longer registered and the triangulator skips them (COLMAP's
#: ``max_extra_param``, 1 by default). The bound is on the parameter in normalised
#: coordinates, where a radial term's pull at the image corner scales with (size / focal)^2:
#: with a long focal length (a narrow field of view) the term is weakly held by the data and
#: drifts past 1 while the corner moves by a few pixels, and COLMAP's bound then ends the model
#: (incremental) or fails it in retriangulation (global). Both mappers take this bound, ten
#: times COLMAP's; the focal-length ratio bounds stay COLMAP's. Chosen by measurement
#: (docs/mapping.md).
MAX_EXTRA_PARAM = 10.0

#: IncrementalPipelineOptions fields the command line leaves out (paths, lists, sets, the GPU
#: index); the pipeline's other numbers and switches are its --Mapper.NAME flags (COLMAP's).
INCREMENTAL_SKIPPED = ("image_path", "snapshot_path", "image_names", "constant_rigs",
                       "constant_cameras", "ba_gpu_index")


def make_default_incremental_options() -> pycolmap.IncrementalPipelineOptions:
    """pycolmap's IncrementalPipelineOptions with this package's defaults: seeded
    (random_seed 0, as the matcher and the global mapper are) and :data:`MAX_EXTRA_PARAM`
    (the pipeline passes its bound to its mapper and triangulator)."""
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0
    options.max_extra_param = MAX_EXTRA_PARAM
    return options


#: GlobalPipelineOptions fields the command line takes as --GlobalMapper.NAME (the pipeline's,
#: then its mapper's scalar fields; the mapper's seed and threads are the pipeline's).
GLOBAL_PIPELINE_FIELDS = ("min_num_matches", "min_model_size", "multiple_models",
                          "random_seed", "num_threads", "decompose_relative_pose",
                          "ignore_watermarks")
GLOBAL_MAPPER_SKIPPED = ("num_threads", "random_seed", "image_path", "ba_gpu_index")


#: The global mapper's track selection: before global positioning and bundle adjustment,
#: tracks are kept until every image has this many (GLOMAP's
#: ``track_required_tracks_per_view``; COLMAP's default keeps all). Retriangulation then
#: brings every correspondence back, so the model keeps its points. Chosen by measurement
#: (docs/mapping.md).
GLOBAL_REQUIRED_TRACKS_PER_VIEW = 50


def make_default_global_options() -> pycolmap.GlobalPipelineOptions:
    """pycolmap's GlobalPipelineOptions with this package's defaults: seeded (random_seed 0,
    as the matcher is), so that one database maps to one model, and
    :data:`GLOBAL_REQUIRED_TRACKS_PER_VIEW` tracks per image selected for positioning and
    bundle adjustment, and its retriangulation's bound on extra parameters
    :data:`MAX_EXTRA_PARAM`."""
    options = pycolmap.GlobalPipelineOptions()
    options.random_seed = 0
    options.mapper.track_required_tracks_per_view = GLOBAL_REQUIRED_TRACKS_PER_VIEW
    options.mapper.retriangulation.max_extra_param = MAX_EXTRA_PARAM
    return options


def global_mapping(database_path: str | os.PathLike, image_path: str | os.PathLike,
                   output_path: str | os.PathLike,
                   options: pycolmap.GlobalPipelineOptions | None = None, *,
                   calibrate: bool | None = False, progress: bool = True
                   ) -> tuple[dict[int, pycolmap.Reconstruction], list[ModelSummary], float]:
    """pycolmap's global mapper (GLOMAP) on a matched database; returns as
    :func:`incremental_mapping` does, its models kept by the same rule (:func:`select_kept_models`).

    The global mapper starts from each camera's focal length (the prior, or COLMAP's guess
    from the image size) and refines it in bundle adjustment. COLMAP advises its view-graph
    calibration first for cameras without a focal-length prior
    (``pycolmap.calibrate_view_graph``: focal lengths from the fundamental matrices, the
    two-view geometries upgraded to calibrated ones); it writes to the database, so it runs on
    a snapshot (SQLite's backup API, under the run lock, removed on every exit) and the
    user's database is only read. ``calibrate``: False (default: measured to lose images on
    wide-baseline scenes, docs/mapping.md) never, True always, None when some camera has no
    prior (:func:`find_cameras_without_focal_prior`). ``progress`` is accepted for symmetry; the
    global mapper reports no progress.
    """
    del progress  # pycolmap.global_mapping has no per-image callback
    with open_database(database_path) as database:
        num_images = database.num_images()
        num_verified = count_verified_pairs(database)
    if num_verified == 0:
        raise ValueError(f"{str(database_path)!r} has no two-view geometries: run the matcher "
                         "first (colmap-multimatch matcher --database_path ...)")
    output = Path(output_path)
    output.mkdir(parents=True, exist_ok=True)
    options = options or make_default_global_options()
    options.mapper.random_seed = options.random_seed
    options.mapper.num_threads = options.num_threads
    if calibrate is None:
        calibrate = bool(find_cameras_without_focal_prior(database_path))
    start = time.perf_counter()
    with contextlib.ExitStack() as stack:
        source = Path(database_path)
        if calibrate:
            source = stack.enter_context(make_staged_copy(source)).path
            calibration = pycolmap.ViewGraphCalibrationOptions()
            if options.random_seed >= 0:
                calibration.random_seed = options.random_seed
            ok: list = []
            run_in_thread(lambda: ok.append(pycolmap.calibrate_view_graph(str(source),
                                                                          calibration)))
            logger.info("view-graph calibration %s in %.1f s",
                        "done" if ok[0] else "failed (focal lengths kept)",
                        time.perf_counter() - start)
        scratch = stack.enter_context(_signals.temporary_directory(dir=output,
                                                                  prefix=".global-"))
        result: list = []
        run_in_thread(lambda: result.append(pycolmap.global_mapping(
            str(source), str(image_path), scratch, options=options)))
        reconstructions = write_kept_models(list(result[0].values()), output, num_images,
                                            options.min_model_size)
    seconds = time.perf_counter() - start
    summaries = [summarize_model(index, rec, num_images) for index, rec in reconstructions.items()]
    summaries.sort(key=lambda s: (-s.num_registered_images, -s.num_points3D))
    return reconstructions, summaries, seconds


def map_database(database_path: str | os.PathLike, image_path: str | os.PathLike,
                 output_path: str | os.PathLike, mapper: Mapper | str = Mapper.INCREMENTAL, *,
                 options=None, calibrate: bool | None = False, progress: bool = True
                 ) -> tuple[dict[int, pycolmap.Reconstruction], list[ModelSummary], float]:
    """:func:`incremental_mapping` (``options``: IncrementalPipelineOptions) or
    :func:`global_mapping` (``options``: GlobalPipelineOptions, default
    :func:`make_default_global_options`; ``calibrate`` as there)."""
    mapper = Mapper(mapper)
    if mapper is Mapper.INCREMENTAL:
        return incremental_mapping(database_path, image_path, output_path, options,
                                   progress=progress)
    return global_mapping(database_path, image_path, output_path, options,
                          calibrate=calibrate, progress=progress)


__getattr__ = deprecated_aliases(globals())
