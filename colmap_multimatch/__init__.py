"""colmap_multimatch: multi-image feature matching for COLMAP.

Matches all images of a COLMAP database at once (QuickMatch, or the game-theoretic matcher)
into tracks that hold at most one feature per image, and writes them back as COLMAP matches
and two-view geometries.

The public names load on first use (PEP 562): ``import colmap_multimatch`` itself loads
neither pycolmap nor numba, open3d or matplotlib, so the command line and
``colmap_multimatch.compare`` can still load open3d before pycolmap (loaded after it, open3d
and Pillow corrupt the heap when writing PLY or PNG files).
"""

from __future__ import annotations

import importlib

__version__ = "0.2.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    "DatabaseNotEmptyError": ".database",
    "FeatureSet": ".features",
    "Mapper": ".mapping",
    "global_mapping": ".mapping",
    "incremental_mapping": ".mapping",
    "map_database": ".mapping",
    "MatchSummary": ".matcher",
    "match_database": ".matcher",
    "match_features": ".matcher",
    "DaskOptions": ".options",
    "GameOptions": ".options",
    "ExtractionOptions": ".options",
    "GamePreset": ".options",
    "GeometryOptions": ".options",
    "GuidedMatchingOptions": ".options",
    "RematchingOptions": ".options",
    "TrackMergingOptions": ".options",
    "TrackVerificationOptions": ".options",
    "Method": ".options",
    "MultiMatchOptions": ".options",
    "NeighborBackend": ".options",
    "NeighborOptions": ".options",
    "QuickMatchOptions": ".options",
    "SelectionPayoff": ".options",
    "build_vocab_tree": ".vocab_tree",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
