"""The matching pipeline: its stages, in the order they run, over one options object.

    FeatureSet
      -> build_neighbor_graph        k nearest descriptors across all images
      -> estimate_view_graph         two-view geometries from the graph (the epipolar gate)
      -> make_tracks                 QuickMatch, or the selection and validation games
      -> complete_tracks             view graph completed from the tracks, guided matching,
                                     track merging, twin keypoints
      -> verify_tracks               each feature confirmed by two crossing epipolar lines
                                     (a third view) or by its descriptor (EC1)
      -> rematch_crowded_components  parts of the view graph crowded by other scenes' rows,
                                     matched again on their own
      -> select_pair_matches         the pairwise matches written: within the gate, at least
                                     COLMAP's min_num_inliers per pair, each image's
                                     strongest pairs
      -> PairMatches

Every stage is a function of a :class:`Run`, which holds what the stages share (the
features, the options, the Dask client, the state made so far) and drops what no later
stage needs. :func:`run_stages` runs a list of them; each one inside :meth:`Run.stage`:
logged, timed, signals deferred to its end. :func:`colmap_multimatch.match_features` runs
:data:`TRACK_STAGES`; :func:`colmap_multimatch.match_database` runs :data:`STAGES` between
reading the database and writing it back.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from . import _signals, game, geometry, verification
from .features import FeatureSet
from .guided import extend_tracks_by_guided_matching
from .merging import join_tracks, merge_tracks
from .neighbors import NeighborGraph, build_knn_graph
from .options import Method, MultiMatchOptions
from .quickmatch import quickmatch
from .tracks import (
    PairMatches,
    check_tracks,
    drop_short_tracks,
    drop_twin_duplicates,
    feature_pairs_to_pair_matches,
    list_track_feature_pairs,
    select_strongest_pairs,
)

logger = logging.getLogger(__name__)


def min_num_inliers(verification_options=None) -> int:
    """COLMAP's ``TwoViewGeometryOptions.min_num_inliers`` (its default if None): a pair
    with fewer matches is not verified, so neither written nor given a geometry here."""
    import pycolmap

    return int((verification_options or pycolmap.TwoViewGeometryOptions()).min_num_inliers)


@dataclass
class Run:
    """One run of the pipeline: its inputs, and what the stages made so far.

    ``options`` are the effective ones (:meth:`MultiMatchOptions.effective`). A stage
    reads the fields it needs and sets the ones it makes; ``graph`` is dropped once the
    tracks are made, ``neighbors`` (the graph's k-NN lists) after the last stage that
    reads them.
    """

    features: FeatureSet
    options: MultiMatchOptions
    #: COLMAP's minimum of verified matches per pair (:func:`min_num_inliers`).
    min_num_inliers: int
    #: A dask.distributed Client for the heavy stages, or None (in this process).
    client: object = None
    #: Called with the number of images done while the k-NN graph is built.
    progress: Callable[[int], None] | None = None
    #: Called before guided matching (waits for its kernel compiled ahead).
    before_guided_matching: Callable[[], None] | None = None
    graph: NeighborGraph | None = None
    gate: geometry.EpipolarGate | None = None
    labels: np.ndarray | None = None
    neighbors: np.ndarray | None = None
    #: The k-NN graph's distinctiveness of every feature, kept for verify_tracks.
    distinctiveness: np.ndarray | None = None
    pair_matches: PairMatches | None = None
    #: Seconds per stage, in the order they ran.
    timings: dict[str, float] = field(default_factory=dict)

    @contextlib.contextmanager
    def stage(self, name: str):
        """Log the stage's start, time it into ``timings[name]`` and defer signals to its
        end (numba's and OpenCV's stages must not be interrupted midway)."""
        logger.info("stage: %s", name)
        start = time.perf_counter()
        try:
            with _signals.deferred():
                yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - start

    @property
    def keeps_neighbor_lists(self) -> bool:
        """Whether a stage after the tracks reads the k-NN lists: guided matching, track
        merging and re-matching crowded components (all with the epipolar gate)."""
        o = self.options
        return o.geometry.epipolar_gate and (o.guided.enabled or o.merging.enabled
                                             or o.rematching.outside_share < 1)

    @property
    def verifies_tracks(self) -> bool:
        """Whether :func:`verify_tracks` runs (it reads the descriptors)."""
        return self.options.geometry.epipolar_gate and self.options.verification.enabled


def build_neighbor_graph(run: Run) -> None:
    """``run.graph``: the k-NN graph of all descriptors (:func:`~.neighbors.build_knn_graph`).
    Where no later stage needs the descriptors (QuickMatch without the k-NN lists after the
    tracks), they are freed: the bulk of the features' memory."""
    from tqdm.auto import tqdm

    features, options = run.features, run.options
    with tqdm(total=features.num_images + 1, desc="nearest neighbors", unit="image",
              disable=not options.progress, leave=False) as bar:
        def progress(n=1):
            bar.update(n)
            if run.progress is not None:
                run.progress(n)
            _signals.checkpoint()

        run.graph = build_knn_graph(features.descriptors, features.offsets, options.neighbors,
                                    seed=options.random_seed, progress=progress, client=run.client)
    if (options.method == Method.QUICKMATCH and not run.keeps_neighbor_lists
            and not run.verifies_tracks):
        run.features = dataclasses.replace(features, descriptors=np.zeros(
            (0, features.descriptors.shape[1]), np.float32))


def estimate_view_graph(run: Run) -> None:
    """``run.gate``: the two-view geometries RANSAC finds on the graph's putative matches
    (:func:`~.geometry.estimate_view_graph`); None without ``Geometry.epipolar_gate``."""
    if run.options.geometry.epipolar_gate:
        run.gate = geometry.estimate_view_graph(run.features, run.graph, run.options.geometry,
                                                num_threads=run.options.num_threads,
                                                client=run.client)


def make_tracks(run: Run) -> None:
    """``run.labels``: QuickMatch's tracks or the games' (``options.method``), tracks shorter
    than ``min_track_length`` dropped. The k-NN graph is freed; its lists stay in
    ``run.neighbors`` where a later stage reads them."""
    from tqdm.auto import tqdm

    features, options, graph, gate = run.features, run.options, run.graph, run.gate
    if options.method == Method.QUICKMATCH:
        labels = quickmatch(graph, features.image_index, num_images=features.num_images,
                            options=options.quickmatch, gate=gate)
    elif options.method == Method.GAME:
        game_options = options.game
        counts = np.diff(features.offsets)
        total = (features.num_features if game_options.play_until_exhausted
                 else min(game_options.num_queries, features.num_features))
        with tqdm(total=total, desc="selection games", unit="query",
                  disable=not options.progress, leave=False) as bar:
            members, strength = game.select_multi_features(
                features.descriptors, features.image_index, counts, graph, game_options,
                progress=_signals.checked(bar.update), gate=gate)
        survives, strength = game.validate_multi_features(
            members, features.image_index, features.num_images, features.normalized_coords,
            features.scales_normalized, game_options, seed=options.random_seed)
        if game_options.merge_overlapping:
            labels = game.merge_labels(members[survives], strength[survives],
                                       features.image_index, features.num_images, gate=gate)
        else:
            labels = game.make_disjoint_labels(members[survives], strength[survives],
                                               features.num_features, min_length=2)
    else:  # pragma: no cover - check() rejects other values
        raise ValueError(f"unknown method {options.method!r}")
    run.labels = drop_short_tracks(labels, options.min_track_length)
    check_tracks(run.labels, features.image_index)
    run.neighbors = graph.indices if run.keeps_neighbor_lists else None
    run.distinctiveness = graph.distinctiveness if run.verifies_tracks else None
    run.graph = None


def complete_tracks(run: Run) -> None:
    """With the epipolar gate: the view graph completed with the geometries the tracks
    give (:func:`~.geometry.complete_view_graph`), then the tracks extended by guided
    matching where the k-NN lists show a feature was not compared with an image
    (``GuidedMatching.enabled``), tracks of one point joined (``TrackMerging.enabled``)
    and a keypoint's twins in two tracks joined (``twin_keypoints``)."""
    if run.gate is None:
        return
    features, options, labels = run.features, run.options, run.labels
    first, second = list_track_feature_pairs(labels, features.image_index)
    gate = geometry.complete_view_graph(run.gate, first, second, features.image_index,
                                        options.geometry, min_num_inliers=run.min_num_inliers,
                                        num_threads=options.num_threads, client=run.client)
    if options.guided.enabled:
        if run.before_guided_matching is not None:
            run.before_guided_matching()
        labels = extend_tracks_by_guided_matching(features, labels, gate, options,
                                                  run.neighbors, run.client)
    if options.merging.enabled and run.neighbors is not None:
        labels = merge_tracks(features, labels, gate, run.neighbors, options)
    if options.twin_keypoints:
        labels, (a, b) = drop_twin_duplicates(labels, features.keypoints, features.image_index,
                                              options.min_track_length)
        if a.size:  # what else the shorter tracks saw joins the longer, under EC2 and EC3
            labels = drop_short_tracks(join_tracks(features, labels, a, b, gate, options),
                                       options.min_track_length)
    run.labels, run.gate = labels, gate


def verify_tracks(run: Run) -> None:
    """With the epipolar gate and ``TrackVerification.enabled``: every feature of a track
    stays only where two of the track's other features put it on epipolar lines that cross
    at ``min_angle`` or more (a third view), or its descriptor passes EC1 towards one of
    them (:func:`~.verification.verify_tracks`); then, with ``transfer_max_error``, every
    feature of a track of 3 or more where its strongest pair's point projects
    (:func:`~.verification.check_transfer`); a track they take more than
    ``max_removed_share`` of its features from is dropped whole
    (:func:`~.verification.drop_shrunk_tracks`)."""
    if not run.verifies_tracks or run.gate is None:
        return
    options = run.options.verification
    rho_edge = options.rho_edge if options.rho_edge >= 0 else run.options.quickmatch.rho_edge
    before = run.labels
    run.labels = verification.verify_tracks(
        run.labels, run.features.image_index, run.gate, run.features.descriptors,
        run.distinctiveness, min_angle=options.min_angle, rho_edge=rho_edge,
        min_track_length=run.options.min_track_length)
    if options.transfer_max_error > 0:
        run.labels = verification.check_transfer(
            run.labels, run.features.image_index, run.gate,
            max_error=options.transfer_max_error,
            min_track_length=run.options.min_track_length)
    if options.max_removed_share < 1:
        run.labels = verification.drop_shrunk_tracks(before, run.labels,
                                                     options.max_removed_share)
    run.distinctiveness = None


#: The head of a k-NN list whose share outside its component says it is crowded.
CROWDING_NEIGHBORS = 5


def find_crowded_components(view_graph: geometry.PairGeometry, neighbors: np.ndarray,
                            image_index: np.ndarray, max_share: float) -> tuple:
    """The view graph's connected component of every image (images joined by a two-view
    geometry), and the components of two or more images, not all, where more than
    ``max_share`` of their features' CROWDING_NEIGHBORS nearest neighbors lie outside.

    The head of the list, not all of it: in a collection of well separated scenes the tail
    of every list lies in the other scenes, which harms nothing; where other scenes'
    descriptors come before a feature's true matches they are lost."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    num_images = view_graph.num_images
    low, high = np.divmod(view_graph.keys, num_images)
    _, component = connected_components(
        coo_matrix((np.ones(low.size), (low, high)), shape=(num_images, num_images)),
        directed=False)
    of_feature = component[image_index]
    outside = np.zeros(int(component.max()) + 1)
    listed = np.zeros_like(outside)
    for start in range(0, neighbors.shape[0], 1 << 18):  # bounded scratch memory
        rows = neighbors[start:start + (1 << 18), :CROWDING_NEIGHBORS]
        mine = of_feature[start:start + (1 << 18)]
        valid = rows >= 0
        away = valid & (of_feature[np.where(valid, rows, 0)] != mine[:, None])
        outside += np.bincount(mine, away.sum(axis=1), minlength=outside.size)
        listed += np.bincount(mine, valid.sum(axis=1), minlength=outside.size)
    sizes = np.bincount(component)
    crowded = (sizes >= 2) & (sizes < num_images) & (outside > max_share * listed)
    return component, np.flatnonzero(crowded)


def rematch_crowded_components(run: Run) -> None:
    """Every crowded component of the view graph (``Rematching.outside_share``,
    :func:`find_crowded_components`) matched again on its own: the stages up to
    :func:`complete_tracks` run on its images as if they were the whole collection, and
    their tracks and geometries replace the component's. In a collection of unrelated
    scenes each scene's k-NN lists are mostly the other scenes' descriptors: its weak
    image pairs then find too few putative matches for a geometry, which matched alone
    they have. The k-NN lists are freed."""
    neighbors, run.neighbors = run.neighbors, None
    features, options, gate = run.features, run.options, run.gate
    if (gate is None or neighbors is None or options.rematching.outside_share >= 1
            or features.num_images < 3):  # a crowded component has 2 images, not all
        return
    component, crowded = find_crowded_components(gate.geometry, neighbors,
                                                 features.image_index,
                                                 options.rematching.outside_share)
    logger.info("view graph: %d components of two or more images, %d crowded (matched again "
                "on their own)", int((np.bincount(component) >= 2).sum()), crowded.size)
    if not crowded.size:
        return
    del neighbors
    num_images = features.num_images
    old = gate.geometry
    kept = ~np.isin(component[old.keys // num_images], crowded)
    joined = old.subset(kept)
    labels = run.labels.copy()
    next_label = int(labels.max()) + 1
    for c in crowded:
        images = np.flatnonzero(component == c)
        subset, rows = features.images(images)
        alone = Run(subset, options, min_num_inliers=run.min_num_inliers, client=run.client)
        run_stages(alone, TRACK_STAGES[:-1])
        labels[rows] = np.where(alone.labels >= 0, alone.labels + next_label, -1)
        next_label += int(alone.labels.max()) + 1
        found_pairs = alone.gate.geometry
        low, high = np.divmod(found_pairs.keys, subset.num_images)
        joined = joined.joined(geometry.PairGeometry.from_pairs(
            num_images, np.c_[images[low], images[high]], found_pairs.fundamentals,
            found_pairs.num_inliers))
        _signals.checkpoint()
    run.labels = drop_short_tracks(labels, options.min_track_length)
    run.gate = geometry.EpipolarGate(gate.points, joined, gate.max_error)


def select_pair_matches(run: Run) -> None:
    """``run.pair_matches``: the tracks' feature pairs that COLMAP's verification can keep
    (within their pair's geometry, with the gate), image pairs with at least
    ``min_num_inliers`` of them (1 without the gate), then each image's
    ``max_pairs_per_image`` strongest pairs and a maximum spanning forest
    (:func:`~.tracks.select_strongest_pairs`)."""
    features = run.features
    first, second = list_track_feature_pairs(run.labels, features.image_index)
    if run.gate is not None:
        admitted = run.gate.admits(first, second, features.image_index)
        first, second = first[admitted], second[admitted]
    pair_matches = feature_pairs_to_pair_matches(
        first, second, features.image_index, features.keypoint_index,
        min_matches=1 if run.gate is None else run.min_num_inliers)
    run.pair_matches = select_strongest_pairs(pair_matches, features.num_images,
                                              run.options.max_pairs_per_image)


Stage = Callable[[Run], None]
#: The stages from features to tracks.
TRACK_STAGES: tuple[Stage, ...] = (build_neighbor_graph, estimate_view_graph, make_tracks,
                                   complete_tracks, verify_tracks,
                                   rematch_crowded_components)
#: Every stage, features to the pairwise matches written.
STAGES: tuple[Stage, ...] = (*TRACK_STAGES, select_pair_matches)


def stage_name(stage: Stage) -> str:
    """The name a stage is logged and timed under: its function's."""
    return stage.__name__


def run_stages(run: Run, stages: Sequence[Stage] = STAGES) -> Run:
    """Run ``stages`` in order on ``run``, each inside :meth:`Run.stage`."""
    for stage in stages:
        with run.stage(stage_name(stage)):
            stage(run)
    return run
