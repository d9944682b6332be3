"""Incremental mapping of a matched database (pycolmap.incremental_mapping) and its summary."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import pycolmap

from .database import count_verified_pairs, open_database, run_in_thread

logger = logging.getLogger(__name__)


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


def collection_mapping_options(image_names) -> pycolmap.IncrementalPipelineOptions:
    """pycolmap's mapping options for a collection of several scenes, one folder each
    (``scene/image.jpg``): a model is kept from the size of the smallest folder up, not from
    COLMAP's 10 images (``min_model_size``), so that a scene of 8 images that is kept when
    reconstructed alone is kept inside the collection too. One folder: COLMAP's defaults."""
    options = pycolmap.IncrementalPipelineOptions()
    sizes: dict[str, int] = {}
    for name in image_names:
        folder = str(name).rsplit("/", 1)[0] if "/" in str(name) else ""
        sizes[folder] = sizes.get(folder, 0) + 1
    if len(sizes) > 1:
        options.min_model_size = max(2, min(options.min_model_size, min(sizes.values())))
    return options


def incremental_mapping(database_path: str | os.PathLike, image_path: str | os.PathLike,
                        output_path: str | os.PathLike,
                        options: pycolmap.IncrementalPipelineOptions | None = None,
                        *, progress: bool = True
                        ) -> tuple[dict[int, pycolmap.Reconstruction], list[ModelSummary], float]:
    """pycolmap's incremental mapper on a matched database, with a progress bar.

    Returns
    -------
    reconstructions : {index: pycolmap.Reconstruction}, written to ``output_path/<index>``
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
    options = options or pycolmap.IncrementalPipelineOptions()
    start = time.perf_counter()
    result: list = []
    with tqdm(total=num_images, desc="incremental mapping", unit="image",
              disable=not progress, leave=False) as bar:
        def next_image() -> None:
            bar.update(1)
        callbacks = ({"initial_image_pair_callback": lambda: bar.update(2),
                      "next_image_callback": next_image} if progress else {})
        # In a worker thread, so that Ctrl-C and SIGTERM reach the main thread at once (the
        # callbacks run in the worker, never raising into COLMAP).
        run_in_thread(lambda: result.append(pycolmap.incremental_mapping(
            str(database_path), str(image_path), str(output), options=options, **callbacks)))
    reconstructions = result[0]
    seconds = time.perf_counter() - start
    summaries = [summarize_model(index, rec, num_images) for index, rec in reconstructions.items()]
    summaries.sort(key=lambda s: (-s.num_registered_images, -s.num_points3D))
    return reconstructions, summaries, seconds
