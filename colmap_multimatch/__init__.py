"""colmap_multimatch: multi-image feature matching for COLMAP.

Matches all images of a COLMAP database at once (QuickMatch) into tracks that hold at most
one feature per image, and writes them back as COLMAP matches and two-view geometries.
"""

from .database import DatabaseNotEmptyError
from .features import FeatureSet
from .matcher import MatchSummary, match_database, match_features
from .options import (GameOptions, Method, MultiMatchOptions, NeighborBackend, NeighborOptions,
                      QuickMatchOptions)

__version__ = "0.1.0"

__all__ = [
    "DatabaseNotEmptyError",
    "FeatureSet",
    "GameOptions",
    "MatchSummary",
    "Method",
    "MultiMatchOptions",
    "NeighborBackend",
    "NeighborOptions",
    "QuickMatchOptions",
    "match_database",
    "match_features",
    "__version__",
]
