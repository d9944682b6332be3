"""Typed options of colmap_multimatch.

Every option is a field of a keyword-only dataclass with ``check()``, ``todict()`` and
``summary()``, in the shape of pycolmap's own option classes. The command line builds its
flags from these fields (``--QuickMatch.rho_edge``, ``--Neighbors.backend``), as COLMAP
builds ``--SiftMatching.max_ratio`` from its option structs.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from dataclasses import dataclass, field
from typing import Any

from ._deprecation import deprecated_aliases


class Method(str, enum.Enum):
    """Multi-image matching method."""

    QUICKMATCH = "quickmatch"
    GAME = "game"  # multi-feature selection games, then the validation game

    @classmethod
    def _missing_(cls, value):
        if value == "hybrid":
            raise ValueError("method 'hybrid' was removed in 0.2: it lost to both QuickMatch "
                             "and the game on every measured axis (docs/experiments.md); use "
                             "'quickmatch' (default) or 'game'")
        return None

    def __str__(self) -> str:
        return self.value


class NeighborBackend(str, enum.Enum):
    """How the k-nearest-neighbor graph is searched (faiss underneath)."""

    AUTO = "auto"  # exact up to Neighbors.exact_max_features, IVF above
    EXACT = "exact"  # faiss IndexFlatL2: brute force, exact
    IVF = "ivf"  # faiss k-means cells, inverted-file self-join: approximate

    def __str__(self) -> str:
        return self.value


class SelectionPayoff(str, enum.Enum):
    """What the Gaussian of the selection game's payoff (Eq. 2) is taken of."""

    RATIO = "ratio"  # Lowe's distance ratio in the other feature's image (the "SIFT distance")
    DISTANCE = "distance"  # the normalised descriptor distance itself (Eq. 2 as printed)

    def __str__(self) -> str:
        return self.value


class GamePreset(str, enum.Enum):
    """Which setting of the game-theoretic matcher the options start from."""

    SFM = "sfm"  # the fields as set: defaults chosen by measurement for SfM (README)
    PAPER = "paper"  # the paper's setting (section III, Table I), see GameOptions.PAPER

    def __str__(self) -> str:
        return self.value


class _Options:
    """Shared behaviour of the option dataclasses."""

    def todict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, _Options):
                value = value.todict()
            elif isinstance(value, enum.Enum):
                value = value.value
            out[f.name] = value
        return out

    def summary(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.todict().items())})"

    def check(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


def _opt(default, help: str):
    """A dataclass field with its help text (shown by ``colmap-multimatch ... --help``)."""
    return field(default=default, metadata={"help": help})


def _require(condition: bool, name: str, value: Any, allowed: str) -> None:
    if not condition:
        raise ValueError(f"{name}={value!r} is invalid: it must be {allowed}")


@dataclass(kw_only=True)
class NeighborOptions(_Options):
    """The k-nearest-neighbor graph over all descriptors of the collection."""

    num_neighbors: int = _opt(30,
        "Neighbors per descriptor, across all images (QuickMatch section 4.4, point 5).")
    backend: NeighborBackend = _opt(NeighborBackend.AUTO,
        "exact: faiss brute force; ivf: approximate inverted-file self-join; auto: exact up to "
        "exact_max_features")
    exact_max_features: int = _opt(30_000,
        "With backend=auto, collections up to this many features are searched exactly (the "
        "same graph whatever the seed or the collection around them), larger ones by the "
        "inverted file.")
    ivf_lists_per_sqrt: float = _opt(3.0,
        "IVF: k-means cells per sqrt(number of features).")
    ivf_assignments: int = _opt(4, "IVF: cells each descriptor is listed in (the nprobe of "
                                "the self-join).")
    ivf_reverse_edges: bool = _opt(False, "IVF: add every found edge q -> b to b's list as "
                                   "well (b -> q) where it is among b's nearest (no distance "
                                   "computed again): more of the exact graph's mutual "
                                   "nearest neighbors, and more matches to verify.")

    def check(self) -> None:
        _require(isinstance(self.num_neighbors, int) and self.num_neighbors >= 1,
                 "num_neighbors", self.num_neighbors, "an integer >= 1")
        _require(isinstance(self.backend, NeighborBackend), "backend", self.backend,
                 f"one of {[b.value for b in NeighborBackend]}")
        _require(self.exact_max_features >= 0, "exact_max_features", self.exact_max_features,
                 ">= 0")
        _require(self.ivf_lists_per_sqrt > 0, "ivf_lists_per_sqrt", self.ivf_lists_per_sqrt, "> 0")
        _require(self.ivf_assignments >= 1, "ivf_assignments", self.ivf_assignments, ">= 1")


@dataclass(kw_only=True)
class QuickMatchOptions(_Options):
    """QuickMatch (Tron et al., ICCV 2017), section 4."""

    rho_den: float = _opt(0.25,
        "Kernel bandwidth ratio: sigma = rho_den * d_ik (Eq. 3-4). Paper: 0.25.")
    rho_edge: float = _opt(0.9,
        "Edge test EC1: d(x, x') <= rho_edge * min(mDist(C), mDist(C')). Chosen by "
        "measurement (README): the paper's 0.7 (Graffiti) loses the wide-baseline pairs of "
        "SfM scenes.")
    complete_tracks: bool = _opt(True,
        "With the epipolar gate: after the tree is broken, merge the view graph's putative "
        "matches that lie within their pair's geometry (RANSAC-verified, ratio test), nearest "
        "first, under EC2 and EC3 but not EC1: the matches wide baselines or repeated texture "
        "cut from the tree. 0 = the tree's clusters alone.")
    max_hops: int = _opt(4,
        "With the epipolar gate: two images of one track whose pair has no geometry must be at "
        "most this many image pairs with a geometry apart in the view graph (2: they share a "
        "neighbor), so that a repeated texture does not chain distant places into one track "
        "(whose pairs then fail RANSAC). 0 = no limit.")

    def check(self) -> None:
        _require(0 < self.rho_den < 1, "rho_den", self.rho_den, "in (0, 1)")
        _require(self.rho_edge > 0, "rho_edge", self.rho_edge, "> 0")
        _require(isinstance(self.max_hops, int) and self.max_hops >= 0, "max_hops",
                 self.max_hops, "an integer >= 0")


@dataclass(kw_only=True)
class GeometryOptions(_Options):
    """Two-view geometry of the view graph and the epipolar gate (both methods).

    Before matching, the fundamental matrix of every image pair is estimated by RANSAC on
    the putative matches read off the k-NN graph. With the gate on, a track never holds two
    features that break their images' geometry, and only image pairs with a geometry get
    matches: what is written is what COLMAP's verification keeps.
    """

    epipolar_gate: bool = _opt(True, "Keep every track within the two-view geometries: two "
                               "features of one track are at most epipolar_max_error px from "
                               "each other's epipolar line wherever their images have a "
                               "geometry, and image pairs without one get no matches (their "
                               "tracks may still pass through both); 0 = descriptors only (the "
                               "papers' matchers).")
    epipolar_max_error: float = _opt(3.0, "Largest symmetric epipolar distance, in pixels, of "
                                     "two features in one track.")
    max_ratio: float = _opt(0.9, "Putative matches the geometries are estimated from: "
                            "cross-image mutual nearest neighbors below this Lowe ratio "
                            "(looser than COLMAP's 0.8: only RANSAC sees them; wide-baseline "
                            "pairs keep enough inliers).")
    max_error: float = _opt(1.5, "RANSAC inlier threshold of the geometries, in pixels.")
    min_num_inliers: int = _opt(20, "An image pair gets a geometry only with at least this "
                                "many RANSAC inliers (below it, fits to repeated structure are "
                                "common).")
    max_iterations: int = _opt(2000, "RANSAC iterations per image pair at most (pairs that "
                               "share no scene run to the cap).")
    def check(self) -> None:
        _require(self.epipolar_max_error > 0, "epipolar_max_error", self.epipolar_max_error, "> 0")
        _require(0 < self.max_ratio <= 1, "max_ratio", self.max_ratio, "in (0, 1]")
        _require(self.max_error > 0, "max_error", self.max_error, "> 0")
        _require(self.min_num_inliers >= 8, "min_num_inliers", self.min_num_inliers,
                 ">= 8 (the 8-point fundamental matrix)")
        _require(self.max_iterations >= 1, "max_iterations", self.max_iterations, ">= 1")


@dataclass(kw_only=True)
class GuidedMatchingOptions(_Options):
    """Guided matching: after the tracks, the features no track took matched along the
    epipolar lines of the image pairs with a geometry (COLMAP's ``guided_matching``), and
    the tracks extended with those matches. Needs the epipolar gate."""

    enabled: bool = _opt(True, "Match the features in no track along the epipolar lines of "
                         "every image pair with a geometry (mutual nearest descriptor within "
                         "Geometry.epipolar_max_error, max_ratio) and extend the tracks with "
                         "those matches.")
    new_tracks: bool = _opt(True, "Guided matches of two features in no track make new "
                            "tracks; 0 = guided matches only extend tracks.")
    max_listed: int = _opt(0, "Look for a feature's match in another image only where its k "
                           "nearest neighbors hold at most this many features of that image "
                           "(0: only where the k-NN graph never compared the two; 1: also "
                           "where one look-alike there may have crowded the true match out "
                           "of the list); -1 = everywhere.")
    extend_max_listed: int = _opt(0, "A second pass over the features still in no track, "
                                  "into the images where their k-NN lists hold more than "
                                  "max_listed but at most this many features; what it finds "
                                  "only extends tracks. -1 = every image; at most max_listed: "
                                  "no second pass.")
    listed_on_band: bool = _opt(False, "Also look where one of the features listed there lies "
                                "within the feature's epipolar band (a candidate the geometry "
                                "admits that the tracks did not take).")
    max_num_pairs: int = _opt(8, "Search only the image pairs among the max_num_pairs with "
                              "the most RANSAC inliers of either of their images (the cost "
                              "grows with the images, not with a dense view graph's pairs); "
                              "-1 = all pairs.")
    max_ratio: float = _opt(0.8, "Lowe ratio: nearest to second nearest descriptor distance "
                            "among the features within the epipolar band.")

    def check(self) -> None:
        _require(self.max_listed >= -1, "max_listed", self.max_listed, ">= -1")
        _require(self.extend_max_listed >= -1, "extend_max_listed", self.extend_max_listed,
                 ">= -1")
        _require(self.max_num_pairs >= -1, "max_num_pairs", self.max_num_pairs, ">= -1")
        _require(0 < self.max_ratio <= 1, "max_ratio", self.max_ratio, "in (0, 1]")


@dataclass(kw_only=True)
class TrackMergingOptions(_Options):
    """Track merging: two tracks of one 3D point that the clustering or guided matching
    left apart, joined along a k-NN edge within a two-view geometry. Needs the epipolar
    gate."""

    enabled: bool = _opt(True, "Join two tracks that a k-NN edge (one feature among the "
                         "other's num_neighbors nearest descriptors) within a geometry links, "
                         "where the union keeps one feature per image and min_agreement of "
                         "its cross pairs agree with the geometries.")
    singletons: bool = _opt(True, "Also join a feature in no track to a track by the same "
                            "test (never two such features into a new track); 0 = tracks "
                            "only.")
    num_neighbors: int = _opt(5, "The head of each feature's k-NN list whose edges are the "
                              "candidates (at most Neighbors.num_neighbors).")
    min_agreement: float = _opt(0.5, "The share of the two tracks' cross pairs with a "
                                "geometry that must agree with it (1 = all, as the "
                                "clustering's EC3).")
    max_ratio: float = _opt(0.8, "Lowe's ratio test both ways on the k-NN lists: an edge a-b "
                            "is a candidate only where b is nearer to a than this ratio times "
                            "any other feature of b's image in a's list, and a to b likewise "
                            "(1 = no test).")

    def check(self) -> None:
        _require(0 < self.min_agreement <= 1, "min_agreement", self.min_agreement,
                 "in (0, 1]")
        _require(0 < self.max_ratio <= 1, "max_ratio", self.max_ratio, "in (0, 1]")
        _require(self.num_neighbors >= 1, "num_neighbors", self.num_neighbors, ">= 1")


@dataclass(kw_only=True)
class RematchingOptions(_Options):
    """Re-matching crowded components: a part of the view graph whose k-NN lists other
    scenes' descriptors crowd is matched again on its own. Needs the epipolar gate."""

    outside_share: float = _opt(0.5, "A component of the view graph (images joined by "
                                "two-view geometries) where more than this share of its "
                                "features' 5 nearest neighbors lie outside it is matched "
                                "again on its own, as if it were the collection; 1 = never.")

    def check(self) -> None:
        _require(0 <= self.outside_share <= 1, "outside_share", self.outside_share,
                 "in [0, 1]")


@dataclass(kw_only=True)
class TrackVerificationOptions(_Options):
    """Every feature of a track, after the completion stages, confirmed by more than two
    views or by its descriptor. Needs the epipolar gate."""

    enabled: bool = _opt(True, "Keep a feature in its track only if two of the track's other "
                         "features, in images with a geometry to its own, give epipolar "
                         "lines through it that cross at min_angle or more (it is where a "
                         "third view puts the point), or if its descriptor is distinctive "
                         "towards one of them (EC1 with rho_edge). A feature joined along "
                         "a single epipolar line, as repeated structure is, leaves the "
                         "track.")
    min_angle: float = _opt(10.0, "Smallest angle, in degrees, between two epipolar lines "
                            "that confirm a feature (parallel lines do not fix a point).")
    rho_edge: float = _opt(0.8, "EC1 bound of the descriptor test: distance to another "
                           "feature of the track at most rho_edge times the smaller of "
                           "their distinctiveness; < 0 = QuickMatch's rho_edge, 0 = no "
                           "descriptor test (the epipolar lines alone confirm).")
    transfer_max_error: float = _opt(8.0, "Point transfer through a third view: each track of "
                                     "3 or more is triangulated from its strongest image pair "
                                     "(projective frame of its F), every other image's camera "
                                     "resected from the tracks it shares with that pair, and a "
                                     "feature farther than this many pixels from its point's "
                                     "projection leaves the track (a repetition along the "
                                     "epipolar line of cameras in a row); 0 = off.")
    max_removed_share: float = _opt(0.25, "A track that these checks take more than this "
                                    "share of its features from is dropped whole: what "
                                    "remains of a track that joined two points is as often "
                                    "wrong as right; 1 = keep what remains.")

    def check(self) -> None:
        _require(0 <= self.min_angle <= 90, "min_angle", self.min_angle, "in [0, 90]")
        _require(self.transfer_max_error >= 0, "transfer_max_error", self.transfer_max_error,
                 ">= 0")
        _require(math.isfinite(self.rho_edge), "rho_edge", self.rho_edge, "finite")
        _require(0 <= self.max_removed_share <= 1, "max_removed_share",
                 self.max_removed_share, "in [0, 1]")


@dataclass(kw_only=True)
class GameOptions(_Options):
    """The game-theoretic matcher (Cosmo et al.), sections III-A and III-B.

    Descriptor distances are between L2-normalised descriptors (in [0, sqrt 2]). The paper's
    setting is one option away: ``preset="paper"`` (``--Game.preset paper``) replaces the
    fields in :attr:`PAPER` by the paper's values (see :meth:`effective`).
    """

    #: The paper's setting: N = 2000 games on the least dense queries, each from the
    #: barycentre, over p = 20% of every image's features, Eq. 2 on the descriptor distance,
    #: every multi-feature kept, one global validation game, validated multi-features only,
    #: disjoint tracks. Its sigma_a = 1 and sigma_b = 0.7 (Table I) are for a descriptor
    #: scaling it does not state; here sigma_a = 0.15 on unit descriptors and sigma_b = 0.1 on
    #: the relative variance, the values measured for those payoffs (README).
    PAPER = {"payoff": SelectionPayoff.DISTANCE, "num_queries": 2000, "play_until_exhausted": False,
             "query_share": 0.0, "max_hypotheses_per_image": 1_000_000, "sigma_a": 0.15,
             "max_effective_distance": 0.0, "max_effective_distance_short": 0.0,
             "sigma_b": 0.1, "validation_neighbors": 0,
             "relative_variance": True, "keep_short_tracks": False,
             "merge_overlapping": False, "density_neighbors": 10, "hypothesis_ratio": 0.2}

    preset: GamePreset = _opt(GamePreset.SFM, "'sfm' = the options as set; 'paper' = the "
                              "paper's setting in place of the fields it fixes (N = 2000 games "
                              "from the barycentre, Eq. 2 on the descriptor distance, one "
                              "global validation game, disjoint tracks, no epipolar gate; "
                              "sigma_a = 0.15, sigma_b = 0.1 in our units for the paper's 1 "
                              "and 0.7).")

    density_neighbors: int = _opt(10, "k of the k-NN density d_k(x) = k / |B_k(x)| (paper: 10).")
    num_queries: int = _opt(2000, "Selection games played on the N least dense descriptors "
                            "(paper: 2000); ignored with play_until_exhausted.")
    play_until_exhausted: bool = _opt(True, "Keep playing selection games, least dense first, "
                                      "until every feature is in a multi-feature or has been a "
                                      "query (2000 tracks are too few for SfM).")
    withdraw_matched: bool = _opt(True, "With play_until_exhausted: features taken by a "
                                  "multi-feature stop being hypotheses of later games (the "
                                  "fragments it leaves are joined by track merging); 0 = every "
                                  "game sees every feature, as in the paper, and overlaps are "
                                  "resolved at the end.")
    hypothesis_ratio: float = _opt(0.2, "Share p of each image's features closest to the query "
                                   "that enter its game (paper: 20%), among the k-NN graph's "
                                   "neighbors of the query.")
    max_hypotheses_per_image: int = _opt(3, "Cap on the hypotheses of one image per game.")
    query_share: float = _opt(0.5, "Share of the query in the selection game's starting "
                              "population (the rest even on the other hypotheses), so that "
                              "the ESS found is the query's own multi-feature; 0 = the "
                              "barycentre (paper).")
    payoff: SelectionPayoff = _opt(SelectionPayoff.RATIO,
        "What the selection payoff's Gaussian (Eq. 2) is of: 'ratio' = Lowe's distance ratio "
        "of the pair (d(f, g) over the distance from f to the nearest other feature of g's "
        "image, the stricter of both directions), 'distance' = the descriptor distance.")
    sigma_a: float = _opt(0.9, "Selection payoff width (Eq. 2), in the payoff's units: "
                          "distance ratio, or normalised descriptor distance (paper: 1 in "
                          "its units).")
    max_effective_distance: float = _opt(1.0, "Keep a selection game's multi-feature only if "
                                         "its members agree as if at most this far apart, in "
                                         "the payoff's units (from x^T Pi x; a Lowe ratio with "
                                         "the ratio payoff, COLMAP's max_ratio is 0.8); 0 "
                                         "keeps all.")
    max_effective_distance_short: float = _opt(1.0, "The same bound for multi-features too "
                                               "short for the validation game (fewer than "
                                               "min_shared_images members); without the "
                                               "epipolar gate nothing geometric checks them: "
                                               "then stricter (0.6).")
    sigma_b: float = _opt(0.1, "Geometric payoff width (Eq. 5), on the relative "
                          "multi-feature variance (paper: 0.7 in its units).")
    validation_neighbors: int = _opt(8, "Each multi-feature plays its validation game against "
                                     "this many partners drawn at random among those sharing "
                                     "min_shared_images images with it; 0 plays one global "
                                     "game (the paper).")
    min_shared_images: int = _opt(3, "Images two multi-features must share for a geometric "
                                  "payoff (with two, every pair fits exactly).")
    relative_variance: bool = _opt(True, "Eq. 8 variance divided by the squared mean distance "
                                   "(scale-free); 0 = the raw variance.")
    merge_overlapping: bool = _opt(True, "Join surviving multi-features that share a feature "
                                   "into one track (at most one feature per image), as "
                                   "pairwise matches chain into tracks; 0 = a shared feature "
                                   "stays in the stronger multi-feature only.")
    keep_short_tracks: bool = _opt(True, "Keep multi-features too short to be validated "
                                   "(fewer than min_shared_images features); COLMAP's "
                                   "verification still checks them.")
    max_iterations: int = _opt(200, "Replicator dynamics iteration cap.")
    batch_size: int = _opt(4096, "Games played at once.")

    def check(self) -> None:
        _require(isinstance(self.preset, GamePreset), "preset", self.preset,
                 f"one of {[p.value for p in GamePreset]}")
        _require(self.density_neighbors >= 1, "density_neighbors", self.density_neighbors, ">= 1")
        _require(self.num_queries >= 1, "num_queries", self.num_queries, ">= 1")
        _require(0 < self.hypothesis_ratio <= 1, "hypothesis_ratio", self.hypothesis_ratio,
                 "in (0, 1]")
        _require(self.max_hypotheses_per_image >= 1, "max_hypotheses_per_image",
                 self.max_hypotheses_per_image, ">= 1")
        _require(isinstance(self.payoff, SelectionPayoff), "payoff", self.payoff,
                 f"one of {[p.value for p in SelectionPayoff]}")
        _require(0 <= self.query_share < 1, "query_share", self.query_share, "in [0, 1)")
        _require(self.sigma_a > 0, "sigma_a", self.sigma_a, "> 0")
        _require(self.max_effective_distance >= 0, "max_effective_distance",
                 self.max_effective_distance, ">= 0")
        _require(self.max_effective_distance_short >= 0, "max_effective_distance_short",
                 self.max_effective_distance_short, ">= 0")
        _require(self.sigma_b > 0, "sigma_b", self.sigma_b, "> 0")
        _require(self.validation_neighbors >= 0, "validation_neighbors",
                 self.validation_neighbors, ">= 0")
        _require(self.min_shared_images >= 2, "min_shared_images", self.min_shared_images, ">= 2")
        _require(self.max_iterations >= 1, "max_iterations", self.max_iterations, ">= 1")
        _require(self.batch_size >= 1, "batch_size", self.batch_size, ">= 1")

    def effective(self) -> GameOptions:
        """The options the matcher plays with: these, or with ``preset="paper"`` the paper's."""
        if self.preset != GamePreset.PAPER:
            return self
        return dataclasses.replace(self, **self.PAPER)


@dataclass(kw_only=True)
class DaskOptions(_Options):
    """Where the heavy stages run: in this process (the default), or as Dask tasks
    (``dask.distributed``) on a local cluster or on the cluster a scheduler address names.
    Dask runs the IVF k-NN graph (one task per group of quantiser cells), the two-view
    geometries and guided matching (one task per batch of image pairs); the tracks are the
    same as in-process."""

    scheduler_address: str = _opt("", "Address of a running Dask scheduler "
                                  "(tcp://host:8786): the heavy stages run on its workers.")
    num_workers: int = _opt(0, "Start a local Dask cluster of this many worker processes "
                            "for the heavy stages; 0 = no Dask (run in this process).")

    @property
    def enabled(self) -> bool:
        return bool(self.scheduler_address) or self.num_workers > 0

    def check(self) -> None:
        _require(isinstance(self.num_workers, int) and self.num_workers >= 0, "num_workers",
                 self.num_workers, "an integer >= 0")
        _require(not (self.scheduler_address and self.num_workers), "num_workers",
                 self.num_workers, "0 when scheduler_address names a cluster (one or the other)")


def _flag(default, flag: str, help: str):
    """A field with COLMAP's own flag name (``ImageReader.camera_model``) and help text."""
    return field(default=default, metadata={"help": help, "flag": flag})


@dataclass(kw_only=True)
class ExtractionOptions(_Options):
    """SIFT feature extraction for ``reconstruct`` and ``compare`` (pycolmap, CPU). The
    command line's flags are COLMAP's (``--ImageReader.camera_model``)."""

    camera_model: str = _flag("SIMPLE_RADIAL", "ImageReader.camera_model",
                              "COLMAP camera model of the cameras made for the images.")
    single_camera: bool = _flag(True, "ImageReader.single_camera",
                                "One camera shared by all images (they must share one size).")
    single_camera_per_folder: bool = _flag(False, "ImageReader.single_camera_per_folder",
                                           "One camera per folder of images (a mixed "
                                           "collection: images/<scene>/...); wins over "
                                           "single_camera.")
    max_image_size: int = _flag(3200, "FeatureExtraction.max_image_size",
                                "Images are downscaled to at most this size; -1 = full size.")
    max_num_features: int = _flag(8192, "SiftExtraction.max_num_features",
                                  "SIFT features per image at most.")
    peak_threshold: float = _flag(0.02 / 3, "SiftExtraction.peak_threshold",
                                  "SIFT's peak threshold (lower finds more features).")

    def check(self) -> None:
        import pycolmap

        models = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
        _require(self.camera_model in models, "camera_model", self.camera_model,
                 f"one of {models}")
        _require(self.max_image_size == -1 or self.max_image_size > 0, "max_image_size",
                 self.max_image_size, "-1 (full size) or > 0")
        _require(self.max_num_features >= 1, "max_num_features", self.max_num_features, ">= 1")
        _require(self.peak_threshold > 0, "peak_threshold", self.peak_threshold, "> 0")

    @property
    def camera_mode(self):
        import pycolmap

        if self.single_camera_per_folder:
            return pycolmap.CameraMode.PER_FOLDER
        return pycolmap.CameraMode.SINGLE if self.single_camera else pycolmap.CameraMode.AUTO

    @classmethod
    def from_legacy(cls, base: ExtractionOptions | None, legacy: dict,
                    caller: str) -> ExtractionOptions:
        """``base`` with 0.2's keyword arguments (camera_model=..., ...) applied, warning
        that they move into ExtractionOptions."""
        import warnings

        options = dataclasses.replace(base) if base is not None else cls()
        unknown = [k for k in legacy if k not in {f.name for f in dataclasses.fields(cls)}]
        if unknown:
            raise TypeError(f"{caller}() got unexpected keyword argument(s) {unknown}")
        legacy = {k: v for k, v in legacy.items() if v is not None}
        if legacy:
            warnings.warn(f"{caller}({', '.join(f'{k}=' for k in legacy)}) is deprecated: pass "
                          f"extraction=ExtractionOptions(...)", DeprecationWarning, stacklevel=3)
            options = dataclasses.replace(options, **legacy)
        return options


@dataclass(kw_only=True)
class MultiMatchOptions(_Options):
    """Options of :func:`colmap_multimatch.match_database`."""

    method: Method = _opt(Method.QUICKMATCH, "Multi-image matching method")
    neighbors: NeighborOptions = field(default_factory=NeighborOptions)
    geometry: GeometryOptions = field(default_factory=GeometryOptions)
    guided: GuidedMatchingOptions = field(default_factory=GuidedMatchingOptions)
    merging: TrackMergingOptions = field(default_factory=TrackMergingOptions)
    rematching: RematchingOptions = field(default_factory=RematchingOptions)
    verification: TrackVerificationOptions = field(default_factory=TrackVerificationOptions)
    quickmatch: QuickMatchOptions = field(default_factory=QuickMatchOptions)
    game: GameOptions = field(default_factory=GameOptions)
    dask: DaskOptions = field(default_factory=DaskOptions)
    min_track_length: int = _opt(2,
        "Tracks shorter than this are dropped (2 keeps every pairwise match).")
    twin_keypoints: bool = _opt(True,
        "One observation per keypoint: SIFT gives a keypoint a descriptor per dominant "
        "orientation, and where these twins lie in different tracks, only the longest track "
        "keeps its twin (the mapper would triangulate the point once per track from the "
        "same pixels); what else the shorter tracks saw joins the longest under EC2 and EC3.")
    max_pairs_per_image: int = _opt(15,
        "Matches are written for each image's max_pairs_per_image image pairs with the most "
        "track matches, and a maximum spanning forest of the pairs, so that no set of images "
        "comes apart: a dense capture's tracks join nearly every two images, whose "
        "verification then grows with their square; 0 = every pair the tracks join.")
    skip_geometric_verification: bool = _opt(False,
        "Write the track matches as two-view geometries directly, without COLMAP's RANSAC.")
    overwrite: bool = _opt(False,
        "Replace matches and two-view geometries already in the database.")
    add_images: bool = _opt(False,
        "Add mode, for a matched database that has gained images (images in no match row): "
        "match the new images against all and among themselves, extending the tracks it "
        "holds; the old pairs' rows are kept as they are.")
    num_threads: int = _opt(-1,
        "Threads of every stage (numba's kernels, faiss, BLAS, the pair geometries, "
        "COLMAP's verification); -1 = all cores.")
    busy_timeout: float = _opt(60.0, "Seconds to wait for another program's lock on the "
                               "database (COLMAP's GUI, a pipeline still writing) before "
                               "refusing; nothing is written then.")
    max_memory_gb: float = _opt(0.0, "Memory budget (GiB): descriptors that would take more "
                                "than half of it are memory-mapped to a file beside the "
                                "database (removed at exit); 0 = no budget, all in memory.")
    random_seed: int = _opt(0, "Seed of every random choice: IVF k-means, and COLMAP's RANSAC "
                            "unless the verification options seed it; same seed, same result")
    progress: bool = _opt(True,
        "Progress bars on the stages that take time.")
    compile_ahead: bool = _opt(True,
        "On a first run (numba's cache without guided matching's kernel), compile that "
        "kernel in a second process while this one compiles and runs the stages before it "
        "(later runs load the cache and start no process).")

    def check(self) -> None:
        _require(isinstance(self.method, Method), "method", self.method,
                 f"one of {[m.value for m in Method]}")
        _require(self.min_track_length >= 2, "min_track_length", self.min_track_length, ">= 2")
        _require(isinstance(self.max_pairs_per_image, int) and self.max_pairs_per_image >= 0,
                 "max_pairs_per_image", self.max_pairs_per_image, "an integer >= 0")
        _require(self.num_threads == -1 or self.num_threads >= 1, "num_threads", self.num_threads,
                 "-1 (all cores) or >= 1")
        _require(isinstance(self.num_threads, int) and self.num_threads < 2**15, "num_threads",
                 self.num_threads, "below 32768")
        _require(isinstance(self.random_seed, int) and 0 <= self.random_seed < 2**31,
                 "random_seed", self.random_seed, "an integer in [0, 2^31) (COLMAP's int)")
        _require(self.max_memory_gb >= 0, "max_memory_gb", self.max_memory_gb, ">= 0 GiB")
        _require(self.busy_timeout >= 0, "busy_timeout", self.busy_timeout, ">= 0 seconds")
        _require(not (self.add_images and self.overwrite), "add_images", self.add_images,
                 "off with overwrite (overwrite matches everything again; add_images keeps "
                 "the old matches)")
        self.neighbors.check()
        self.geometry.check()
        self.guided.check()
        self.merging.check()
        self.rematching.check()
        self.verification.check()
        self.quickmatch.check()
        self.game.check()
        self.dask.check()

    @property
    def track_max_hops(self) -> int:
        """The view-graph reach of a track that guided matching, track merging or the twins
        extend or join: QuickMatch's ``max_hops``; none (0) for the game."""
        return self.quickmatch.max_hops if self.method == Method.QUICKMATCH else 0

    def effective(self) -> MultiMatchOptions:
        """The options the matcher runs with: the game's preset applied (the paper's setting
        has no epipolar gate)."""
        game = self.game.effective()
        geometry = self.geometry
        if self.method == Method.GAME and self.game.preset == GamePreset.PAPER:
            geometry = dataclasses.replace(geometry, epipolar_gate=False)
        return dataclasses.replace(self, game=game, geometry=geometry)


#: Option sections: the command line's and options_from_dict's name -> field of
#: MultiMatchOptions (``--QuickMatch.rho_edge`` sets ``options.quickmatch.rho_edge``).
SECTIONS = {"Neighbors": "neighbors", "Geometry": "geometry",
            "GuidedMatching": "guided", "TrackMerging": "merging", "Rematching": "rematching",
            "TrackVerification": "verification", "QuickMatch": "quickmatch", "Game": "game",
            "Dask": "dask"}
#: Flags that moved, still accepted with a deprecation warning: new key -> old flags
#: (0.1's Game -> Geometry; 0.3's Geometry -> GuidedMatching, TrackMerging, Rematching).
MOVED_FLAGS = {"geometry.epipolar_gate": ["--Game.epipolar_gate"],
               "geometry.epipolar_max_error": ["--Game.epipolar_max_error"],
               "geometry.max_ratio": ["--Game.geometry_max_ratio"],
               "geometry.max_error": ["--Game.geometry_max_error"],
               "geometry.min_num_inliers": ["--Game.geometry_min_num_inliers"],
               "guided.enabled": ["--Geometry.guided_matching"],
               "guided.new_tracks": ["--Geometry.guided_new_tracks"],
               "guided.max_listed": ["--Geometry.guided_max_listed"],
               "guided.extend_max_listed": ["--Geometry.guided_extend_max_listed"],
               "guided.listed_on_band": ["--Geometry.guided_listed_on_band"],
               "guided.max_num_pairs": ["--Geometry.guided_max_num_pairs"],
               "guided.max_ratio": ["--Geometry.guided_max_ratio"],
               "merging.enabled": ["--Geometry.merge_tracks"],
               "merging.singletons": ["--Geometry.merge_singletons"],
               "merging.num_neighbors": ["--Geometry.merge_num_neighbors"],
               "merging.min_agreement": ["--Geometry.merge_min_agreement"],
               "merging.max_ratio": ["--Geometry.merge_max_ratio"],
               "rematching.outside_share": ["--Geometry.rematch_outside_share"]}


def parse_bool(text) -> bool:
    """1/0, true/false, yes/no, on/off (COLMAP's command line takes 1/0)."""
    import argparse

    if isinstance(text, bool):
        return text
    lowered = str(text).strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected 1/0 or true/false, got {text!r}")


def coerce(current, value):
    """``value`` (a string from a command line or a file) as the type of ``current``; a
    pycolmap (pybind11) enum by its member's name, as COLMAP's flags give it."""
    if isinstance(current, bool):
        return parse_bool(value)
    members = getattr(type(current), "__members__", None)
    if members is not None and not isinstance(current, enum.Enum) and isinstance(value, str):
        return members[value]
    return type(current)(value)


def check_preset_conflicts(game: GameOptions, explicit: set[str]) -> None:
    """ValueError if explicitly set Game fields are ones ``preset=paper`` fixes: the preset
    would silently replace them."""
    if game.preset != GamePreset.PAPER:
        return
    fixed = sorted(name for name in explicit if name in GameOptions.PAPER)
    if fixed:
        shown = ", ".join(f"--Game.{name}" for name in fixed)
        raise ValueError(f"{shown} conflict(s) with --Game.preset paper, which fixes "
                         f"{'it' if len(fixed) == 1 else 'them'} to the paper's value: drop "
                         "one of the two (--Game.preset sfm keeps your values)")


def options_from_dict(method: str, values: dict) -> MultiMatchOptions:
    """MultiMatchOptions from ``{"Section.name" or "name": value}`` (strings allowed), as
    the command line reads them; 0.1's moved names are accepted."""
    options = MultiMatchOptions(method=Method(method))
    moved = {flag[2:]: new for new, flags in MOVED_FLAGS.items() for flag in flags}
    explicit_game = set()
    for key, value in values.items():
        if key in moved:  # an old name
            section, name = moved[key].split(".")
            new_key = f"{next(k for k, v in SECTIONS.items() if v == section)}.{name}"
            logging.getLogger("colmap_multimatch").warning(
                "matcher option %s is deprecated: use %s", key, new_key)
            key = new_key
        section, _, name = key.rpartition(".")
        if section and section not in SECTIONS:
            raise ValueError(f"unknown matcher option {key!r}: sections are {sorted(SECTIONS)}")
        target = getattr(options, SECTIONS[section]) if section else options
        if not hasattr(target, name) or dataclasses.is_dataclass(getattr(target, name)):
            raise ValueError(f"unknown matcher option {key!r}")
        setattr(target, name, coerce(getattr(target, name), value))
        if section == "Game":
            explicit_game.add(name)
    options.check()
    check_preset_conflicts(options.game, explicit_game)
    return options


__getattr__ = deprecated_aliases(globals())
