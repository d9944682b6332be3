"""match_database(): the drop-in for ``pycolmap.match_exhaustive``; match_features(): the
same stages in memory.

    check -> lock -> snapshot -> read -> the stages of :mod:`colmap_multimatch.pipeline`
    -> write + COLMAP's geometric verification (snapshot) -> commit (the user's database)
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from . import _compile_ahead, _pages, _signals, cluster, pipeline
from . import database as db
from .features import FeatureSet
from .neighbors import limit_threads
from .options import MultiMatchOptions
from .tracks import histogram_track_lengths, recover_written_tracks

logger = logging.getLogger(__name__)


@dataclass
class MatchSummary:
    """What :func:`match_database` did."""

    num_images: int = 0
    num_images_without_features: int = 0
    images_without_features: list[str] = field(default_factory=list)
    num_features: int = 0
    num_tracks: int = 0
    num_features_in_tracks: int = 0
    track_length_histogram: dict[int, int] = field(default_factory=dict)
    num_pairs_written: int = 0
    num_matches_written: int = 0
    num_verified_pairs: int = 0
    num_inlier_matches: int = 0
    geometric_verification: bool = True
    #: Add mode: the images matched in this run (the rest kept their rows).
    num_images_added: int = 0
    images_added: list[str] = field(default_factory=list)
    #: Seconds per stage: read, each of the pipeline's (by function name), write,
    #: verification, total.
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def mean_track_length(self) -> float:
        return self.num_features_in_tracks / self.num_tracks if self.num_tracks else 0.0

    def todict(self) -> dict:
        out = asdict(self)
        out["mean_track_length"] = self.mean_track_length
        return out

    def summary(self) -> str:
        hist = ", ".join(f"{k}: {v}" for k, v in sorted(self.track_length_histogram.items()))
        lines = [
            f"images: {self.num_images} ({self.num_images_without_features} without features)"
            + (f", {self.num_images_added} added to the matched ones"
               if self.num_images_added else ""),
            f"features: {self.num_features}",
            f"tracks: {self.num_tracks} (mean length {self.mean_track_length:.2f}; "
            f"length histogram {{{hist}}})",
            f"pairs written: {self.num_pairs_written}, matches written: {self.num_matches_written}",
            (f"verified pairs: {self.num_verified_pairs}, inlier matches: {self.num_inlier_matches}"
             if self.geometric_verification else
             f"two-view geometries written without verification: {self.num_verified_pairs}"),
            "time: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items()),
        ]
        return "\n".join(lines)


def match_features(features: FeatureSet, options: MultiMatchOptions | None = None,
                   *, progress_bar=None, client=None) -> np.ndarray:
    """Tracks of a FeatureSet: (N,) int64 label per feature, -1 for none. No I/O.

    The stages of :data:`colmap_multimatch.pipeline.TRACK_STAGES`, with COLMAP's default
    ``min_num_inliers``; ``progress_bar(n)`` is called as the k-NN graph is built. The heavy
    stages run as Dask tasks on ``client`` if given, else on the cluster ``options.dask``
    names (or starts), else here.
    """
    options = options or MultiMatchOptions()
    options.check()
    with contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(cluster.connect(options.dask))
        run = pipeline.Run(features, options.effective(),
                           min_num_inliers=pipeline.min_num_inliers(), client=client,
                           progress=progress_bar)
        return pipeline.run_stages(run, pipeline.TRACK_STAGES).labels


#: pycolmap.FeatureMatchingOptions fields that mean the same here (MultiMatchOptions' name).
_COLMAP_MATCHING_FIELDS = ("num_threads", "skip_geometric_verification")


def _changed_fields(given: dict, default: dict, prefix: str = "") -> list[str]:
    """The dotted names of the fields of ``given`` (a pycolmap ``todict()``) that differ
    from ``default``'s."""
    changed = []
    for key, value in given.items():
        if isinstance(value, dict):
            changed += _changed_fields(value, default.get(key, {}), f"{prefix}{key}.")
        elif value != default.get(key):
            changed.append(f"{prefix}{key}")
    return changed


def from_colmap_options(options: MultiMatchOptions, matching_options=None, pairing_options=None,
                        device=None) -> MultiMatchOptions:
    """``options`` with what applies of ``pycolmap.match_exhaustive``'s own arguments, so that
    a call to it runs unchanged as a call to :func:`match_database`.

    Of ``matching_options`` (``pycolmap.FeatureMatchingOptions``) num_threads and
    skip_geometric_verification mean the same here and are taken; every other field, the
    ``pairing_options`` (``pycolmap.ExhaustivePairingOptions``) and a ``device`` tune
    COLMAP's pair-by-pair matcher, so where they differ from their defaults a warning
    names them as ignored. A num_threads set differently in both is a ValueError.
    """
    import pycolmap

    ignored = []
    if matching_options is not None:
        given = matching_options.todict()
        changed = _changed_fields(given, pycolmap.FeatureMatchingOptions().todict())
        updates = {}
        if "num_threads" in changed:
            if options.num_threads not in (-1, given["num_threads"]):
                raise ValueError(f"num_threads is {options.num_threads} in the options but "
                                 f"{given['num_threads']} in matching_options: set one")
            updates["num_threads"] = int(given["num_threads"])
        if "skip_geometric_verification" in changed:
            updates["skip_geometric_verification"] = bool(given["skip_geometric_verification"])
        options = dataclasses.replace(options, **updates)
        ignored += [f"matching_options.{name} (--SiftMatching.{name[5:]})"
                    if name.startswith("sift.") else
                    f"matching_options.{name} (--FeatureMatching.{name})"
                    for name in changed if name not in _COLMAP_MATCHING_FIELDS]
    if pairing_options is not None:
        ignored += [f"pairing_options.{name} (--ExhaustiveMatching.{name})"
                    for name in _changed_fields(pairing_options.todict(),
                                                pycolmap.ExhaustivePairingOptions().todict())]
    if device is not None and device not in (pycolmap.Device.auto, pycolmap.Device.cpu):
        ignored.append(f"device={device.name}")
    if ignored:
        logger.warning("ignored, as they tune COLMAP's pair-by-pair matcher (this one matches "
                       "all images at once on the CPU): %s", ", ".join(ignored))
    return options


def match_database(database_path: str | os.PathLike, options: MultiMatchOptions | None = None,
                   verification_options=None, *, matching_options=None, pairing_options=None,
                   device=None) -> MatchSummary:
    """Match all images of a COLMAP database at once and write the tracks back.

    The drop-in for ``pycolmap.match_exhaustive(database_path, ...)``: afterwards the
    database holds matches and two-view geometries for every image pair that shares a
    track, ready for ``pycolmap.incremental_mapping``.

    Parameters
    ----------
    database_path : path
        An existing COLMAP database with keypoints and descriptors.
    options : MultiMatchOptions
    verification_options : pycolmap.TwoViewGeometryOptions, optional
        COLMAP's geometric verification options (its defaults if None).
    matching_options, pairing_options, device : optional
        ``pycolmap.match_exhaustive``'s own, accepted as keywords so that its calls run
        unchanged: see :func:`from_colmap_options` (num_threads and
        skip_geometric_verification apply; the rest is ignored with a warning).

    Returns
    -------
    MatchSummary

    Raises
    ------
    FileNotFoundError
        The database does not exist (nothing is created).
    ValueError
        Bad options; no images or descriptors; mixed descriptor dimensions;
        :class:`~colmap_multimatch.database.DatabaseNotEmptyError` if it already holds
        matches and ``options.overwrite`` is False.
    """
    options = options or MultiMatchOptions()
    if not isinstance(options, MultiMatchOptions):
        raise TypeError(f"options must be a MultiMatchOptions, not {type(options).__name__}"
                        + (": pass pycolmap's as matching_options=..." if
                           type(options).__name__ == "FeatureMatchingOptions" else ""))
    options = from_colmap_options(options, matching_options, pairing_options, device)
    options.check()
    total_start = time.perf_counter()
    timings: dict[str, float] = {}
    db.check_verification_options(verification_options)
    path = db.check_writable(database_path, overwrite=options.overwrite,
                             busy_timeout=options.busy_timeout, add_images=options.add_images)
    if options.add_images and db.count_existing_matches(path) != (0, 0):
        return _match_added(path, options, verification_options, total_start, timings)

    # Everything from here on works on a private snapshot; its matches reach the user's
    # database in one SQLite transaction at the end (stage.commit): an error, a signal or a
    # kill anywhere before leaves the user's file as it was.
    with _pages.base_pages(), limit_threads(options.num_threads), \
            db.make_staged_copy(path, busy_timeout=options.busy_timeout) as stage, \
            cluster.connect(options.dask) as client, contextlib.ExitStack() as cleanup:
        features = _read(stage, path, options, timings)
        rows = _compile_ahead.find_descriptor_rows_dtype(features)
        if _compile_ahead.are_kernels_cold(options, rows):
            logger.warning("first run on %s descriptors since install: numba compiles the "
                           "matcher's kernels once (about half a minute); later runs load them "
                           "in under a second", _compile_ahead.ROW_KINDS.get(rows, "these"))
        # On a first run, guided matching's kernel compiles in a second process meanwhile.
        ahead = (_compile_ahead.start(rows)
                 if _compile_ahead.should_compile_ahead(options, rows, client) else None)
        if ahead is not None:
            cleanup.callback(ahead.stop)
        run = pipeline.Run(features, options.effective(),
                           min_num_inliers=pipeline.min_num_inliers(verification_options),
                           client=client, before_guided_matching=ahead and ahead.wait)
        del features  # the run frees the descriptors where no stage needs them
        pipeline.run_stages(run, pipeline.STAGES)
        timings.update(run.timings)
        features, pair_matches = run.features, run.pair_matches
        result = _write(stage, path, features, pair_matches, options, verification_options)
    timings["write"] = result.seconds_write
    timings["verification"] = result.seconds_verification
    timings["total"] = time.perf_counter() - total_start

    # The tracks the database holds: components of the written matches.
    return _summarize(features, recover_written_tracks(pair_matches, features.offsets), result,
                      options, timings)


def _summarize(features: FeatureSet, labels: np.ndarray, result, options: MultiMatchOptions,
               timings: dict, **added) -> MatchSummary:
    """The MatchSummary of a run: its tracks ``labels``, its WriteResult (None: nothing
    written) and timings; ``added`` the add mode's fields."""
    histogram = histogram_track_lengths(labels)
    return MatchSummary(
        num_images=features.num_images + len(features.skipped_images),
        num_images_without_features=len(features.skipped_images),
        images_without_features=list(features.skipped_images),
        num_features=features.num_features,
        num_tracks=sum(histogram.values()),
        num_features_in_tracks=int((labels >= 0).sum()),
        track_length_histogram=histogram,
        num_pairs_written=result.num_pairs_written if result else 0,
        num_matches_written=result.num_matches_written if result else 0,
        num_verified_pairs=result.num_verified_pairs if result else 0,
        num_inlier_matches=result.num_inlier_matches if result else 0,
        geometric_verification=not options.skip_geometric_verification,
        timings=timings, **added)


def _match_added(path, options: MultiMatchOptions, verification_options, total_start: float,
                 timings: dict) -> MatchSummary:
    """Add mode (:mod:`colmap_multimatch.adding`): the new images' matches inserted beside
    the old rows, which stay as they are; the same snapshot, verification and one
    transaction as a full run."""
    from . import adding

    with _pages.base_pages(), limit_threads(options.num_threads), \
            db.make_staged_copy(path, busy_timeout=options.busy_timeout) as stage, \
            cluster.connect(options.dask) as client:
        features = _read(stage, path, options, timings)
        with _signals.deferred():
            start = time.perf_counter()
            old_rows = _digest(stage.path)
            old_labels, new_images, old_pairs = db.read_written_tracks(stage.path, features,
                                                                       label=path)
            timings["read_tracks"] = time.perf_counter() - start
        added = [features.image_names[i] for i in np.flatnonzero(new_images)]
        logger.info("add mode: %d new images, %d matched ones", len(added),
                    features.num_images - len(added))
        if added:
            run = pipeline.Run(features, options.effective(),
                               min_num_inliers=pipeline.min_num_inliers(verification_options),
                               client=client)
            result = adding.add_images(features, old_labels, new_images, old_pairs,
                                       run.options,
                                       min_num_inliers=run.min_num_inliers, client=client,
                                       stage=run.stage)
            timings.update(result.timings)
            pair_matches, labels = result.pair_matches, result.labels
            db.clear_written_rows(stage.path)
            written = _write(stage, path, features, pair_matches, options,
                             verification_options, added_to=old_rows)
        else:
            logger.info("add mode: no new images (every image is in a match row): nothing "
                        "to do")
            pair_matches, labels, written = None, old_labels, None
    timings["write"] = written.seconds_write if written else 0.0
    timings["verification"] = written.seconds_verification if written else 0.0
    timings["total"] = time.perf_counter() - total_start
    return _summarize(features, labels, written, options, timings,
                      num_images_added=len(added), images_added=added)


def _digest(database_path) -> tuple:
    """:func:`~colmap_multimatch.database.digest_written_rows` of a staged copy."""
    import sqlite3

    connection = sqlite3.connect(str(database_path))
    try:
        return db.digest_written_rows(connection)
    finally:
        connection.close()


def _read(stage, path, options: MultiMatchOptions, timings: dict) -> FeatureSet:
    """The staged snapshot's FeatureSet (descriptors memory-mapped past half of
    ``max_memory_gb``), timed into ``timings["read"]``."""
    logger.info("stage: read")
    start = time.perf_counter()
    features = db.read_feature_set(stage.path, label=path,
                                   memmap_path=stage.path.with_suffix(".descriptors"),
                                   max_memory_bytes=int(options.max_memory_gb * 2**30))
    timings["read"] = time.perf_counter() - start
    logger.info("read %d features from %d images", features.num_features, features.num_images)
    return features


def _write(stage, path, features: FeatureSet, pair_matches, options: MultiMatchOptions,
           verification_options, *, added_to: tuple | None = None):
    """The matches into the snapshot, COLMAP's verification there, then the commit into
    the user's database (one transaction); the free space checked first."""
    # Room for the matches in the copy and, at the commit, in the original and its log.
    db.check_free_space(path.parent, 3 * 16 * pair_matches.num_matches + 2**22,
                        "writing the matches")
    logger.info("stage: write")
    result = db.write_matches(
        stage.path, features, pair_matches, overwrite=options.overwrite,
        skip_geometric_verification=options.skip_geometric_verification,
        verification_options=verification_options, num_threads=options.num_threads,
        random_seed=options.random_seed, progress=options.progress)
    logger.info("stage: commit")
    start = time.perf_counter()
    stage.commit(overwrite=options.overwrite, added_to=added_to)
    result.seconds_write += time.perf_counter() - start
    logger.info("stage: done")
    return result
