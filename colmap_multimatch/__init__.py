"""colmap_multimatch: multi-image feature matching for COLMAP.

Matches all images of a COLMAP database at once (QuickMatch) into tracks that hold at most
one feature per image, and writes them back as COLMAP matches and two-view geometries.
"""

# open3d and Pillow must be loaded before pycolmap: loaded after it, writing PNG or PLY
# files later corrupts the heap (measured: "free(): invalid pointer" in zlib's deflateEnd,
# "corrupted size vs. prev_size" in Pillow's ImagingZipEncode). Neither is needed by the
# matcher itself, so a failure to load them is not an error; and where pycolmap is already
# loaded, they are left alone (compare then does without open3d).
import sys as _sys

OPEN3D_SAFE = "pycolmap" not in _sys.modules or "open3d" in _sys.modules
if "pycolmap" not in _sys.modules:
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError):  # e.g. the system's libusb-1.0 is missing
        pass
    try:
        import PIL.Image  # noqa: F401
    except ImportError:
        pass

from .database import DatabaseNotEmptyError
from .features import FeatureSet
from .matcher import MatchSummary, match_database, match_features
from .options import (GameOptions, GamePreset, GeometryOptions, Method, MultiMatchOptions,
                      NeighborBackend, NeighborOptions, QuickMatchOptions, SelectionPayoff)

__version__ = "0.1.0"

__all__ = [
    "DatabaseNotEmptyError",
    "FeatureSet",
    "GameOptions",
    "GamePreset",
    "GeometryOptions",
    "MatchSummary",
    "Method",
    "MultiMatchOptions",
    "NeighborBackend",
    "NeighborOptions",
    "QuickMatchOptions",
    "SelectionPayoff",
    "match_database",
    "match_features",
    "__version__",
]
