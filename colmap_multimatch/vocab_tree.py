"""COLMAP's vocabulary tree (``pycolmap.VisualIndex``) built from SIFT features databases: the
index ``pycolmap.match_vocabtree`` (``colmap vocab_tree_matcher``) retrieves image pairs with.

Train it on other images than those it will match, as a downloaded tree would be.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .database import open_database

logger = logging.getLogger(__name__)

#: COLMAP's SIFT descriptors: 128 dimensions, written as uint8 (values 0..255 of 512 * the
#: unit-length float descriptor).
SIFT_DIM = 128


@dataclass
class VocabTreeSummary:
    """What a built tree was trained on."""

    path: str
    databases: list[str]
    num_images: int
    num_descriptors: int
    num_visual_words: int
    seconds: float

    def summary(self) -> str:
        return (f"vocabulary tree {self.path}: {self.num_visual_words} visual words from "
                f"{self.num_descriptors} descriptors of {self.num_images} images, built in "
                f"{self.seconds:.1f} s")


def read_sift_rows(database_paths: list[str | os.PathLike], *,
                   max_descriptors_per_image: int = -1, seed: int = 0) -> tuple[np.ndarray, int]:
    """All SIFT descriptor rows of the databases' images as float32 (COLMAP's uint8 values),
    at most ``max_descriptors_per_image`` of each image (a seeded sample; -1: all); and the
    number of images read. ValueError for descriptors that are not 128-D SIFT rows."""
    rng = np.random.default_rng(seed)
    blocks, num_images = [], 0
    for path in database_paths:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"features database {str(path)!r} does not exist")
        with open_database(path) as database:
            for image in sorted(database.read_all_images(), key=lambda i: i.name):
                descriptors = database.read_descriptors(image.image_id)
                rows = np.asarray(descriptors.data)
                if not len(rows):
                    continue
                if descriptors.type not in (pycolmap.FeatureExtractorType.SIFT,
                                            pycolmap.FeatureExtractorType.UNDEFINED) or \
                        rows.shape[1] != SIFT_DIM:
                    raise ValueError(f"{str(path)!r}, image {image.name!r}: descriptors of type "
                                     f"{descriptors.type.name} with {rows.shape[1]} columns; a "
                                     "vocabulary tree here is built from 128-D SIFT rows")
                if 0 < max_descriptors_per_image < len(rows):
                    rows = rows[np.sort(rng.choice(len(rows), max_descriptors_per_image,
                                                   replace=False))]
                blocks.append(rows.astype(np.float32))
                num_images += 1
    if not blocks:
        raise ValueError("the databases hold no descriptors to train a vocabulary tree on")
    return np.concatenate(blocks), num_images


def build_vocab_tree(database_paths: list[str | os.PathLike], output_path: str | os.PathLike,
                     *, num_visual_words: int = 4096, max_descriptors_per_image: int = -1,
                     num_threads: int = -1, seed: int = 0) -> VocabTreeSummary:
    """Train a vocabulary tree of ``num_visual_words`` words on the SIFT descriptors of the
    databases' images (``pycolmap.VisualIndex.create(128, 64)``, then ``build``) and write it
    to ``output_path``: first to a hidden file beside it, renamed into place when complete,
    so that an interrupted build leaves no tree that ``match_vocabtree`` would half-read."""
    start = time.perf_counter()
    output = Path(output_path)
    rows, num_images = read_sift_rows(database_paths,
                                      max_descriptors_per_image=max_descriptors_per_image,
                                      seed=seed)
    if len(rows) < num_visual_words:
        raise ValueError(f"{len(rows)} descriptors cannot train {num_visual_words} visual words:"
                         " use more images or fewer words (--num_visual_words)")
    index = pycolmap.VisualIndex.create(SIFT_DIM, 64)
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words = num_visual_words
    options.num_threads = num_threads
    # Typed as SIFT: an index without the type refuses the queries of match_vocabtree.
    index.build(options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT,
                                                          rows))
    output.parent.mkdir(parents=True, exist_ok=True)
    partial = output.with_name(f".{output.name}.partial")
    try:
        index.write(str(partial))
        os.replace(partial, output)
    finally:
        if partial.exists():
            partial.unlink()
    summary = VocabTreeSummary(path=str(output), databases=[str(p) for p in database_paths],
                               num_images=num_images, num_descriptors=len(rows),
                               num_visual_words=num_visual_words,
                               seconds=time.perf_counter() - start)
    logger.info(summary.summary())
    return summary
