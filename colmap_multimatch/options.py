"""Typed options of colmap_multimatch.

Every option is a field of a keyword-only dataclass with ``check()``, ``todict()`` and
``summary()``, in the shape of pycolmap's own option classes. The command line builds its
flags from these fields (``--QuickMatch.rho_edge``, ``--Neighbors.backend``), as COLMAP
builds ``--SiftMatching.max_ratio`` from its option structs.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Any


class Method(str, enum.Enum):
    """Multi-image matching method."""

    QUICKMATCH = "quickmatch"

    def __str__(self) -> str:
        return self.value


class NeighborBackend(str, enum.Enum):
    """How the k-nearest-neighbour graph is searched (faiss underneath)."""

    AUTO = "auto"  # exact up to Neighbors.exact_max_features, IVF above
    EXACT = "exact"  # faiss IndexFlatL2: brute force, exact
    IVF = "ivf"  # faiss k-means cells, inverted-file self-join: approximate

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
    """The k-nearest-neighbour graph over all descriptors of the collection."""

    num_neighbors: int = _opt(30,
        "Neighbours per descriptor, across all images (QuickMatch section 4.4, point 5).")
    backend: NeighborBackend = _opt(NeighborBackend.AUTO,
        "exact: faiss brute force; ivf: approximate inverted-file self-join; auto: exact up to "
        "exact_max_features")
    exact_max_features: int = _opt(30_000,
        "With backend=auto, collections up to this many features are searched exactly.")
    ivf_lists_per_sqrt: float = _opt(3.0,
        "IVF: k-means cells per sqrt(number of features).")
    ivf_assignments: int = _opt(4, "IVF: cells each descriptor is listed in (the nprobe of "
                                "the self-join).")

    def check(self) -> None:
        _require(isinstance(self.num_neighbors, int) and self.num_neighbors >= 1,
                 "num_neighbors", self.num_neighbors, "an integer >= 1")
        _require(isinstance(self.backend, NeighborBackend), "backend", self.backend,
                 f"one of {[b.value for b in NeighborBackend]}")
        _require(self.exact_max_features >= 0, "exact_max_features", self.exact_max_features, ">= 0")
        _require(self.ivf_lists_per_sqrt > 0, "ivf_lists_per_sqrt", self.ivf_lists_per_sqrt, "> 0")
        _require(self.ivf_assignments >= 1, "ivf_assignments", self.ivf_assignments, ">= 1")


@dataclass(kw_only=True)
class QuickMatchOptions(_Options):
    """QuickMatch (Tron et al., ICCV 2017), section 4."""

    rho_den: float = _opt(0.25,
        "Kernel bandwidth ratio: sigma = rho_den * d_ik (Eq. 3-4). Paper: 0.25.")
    rho_edge: float = _opt(0.9,
        "Edge test EC1: d(x, x') <= rho_edge * min(mDist(C), mDist(C')). Chosen by measurement (README): the paper's 0.7 (Graffiti) loses the wide-baseline pairs of SfM scenes.")

    def check(self) -> None:
        _require(0 < self.rho_den < 1, "rho_den", self.rho_den, "in (0, 1)")
        _require(self.rho_edge > 0, "rho_edge", self.rho_edge, "> 0")


@dataclass(kw_only=True)
class MultiMatchOptions(_Options):
    """Options of :func:`colmap_multimatch.match_database`."""

    method: Method = _opt(Method.QUICKMATCH, "Multi-image matching method")
    neighbors: NeighborOptions = field(default_factory=NeighborOptions)
    quickmatch: QuickMatchOptions = field(default_factory=QuickMatchOptions)
    min_track_length: int = _opt(2,
        "Tracks shorter than this are dropped (2 keeps every pairwise match).")
    skip_geometric_verification: bool = _opt(False,
        "Write the track matches as two-view geometries directly, without COLMAP's RANSAC.")
    overwrite: bool = _opt(False,
        "Replace matches and two-view geometries already in the database.")
    num_threads: int = _opt(-1,
        "Threads for nearest-neighbour search and verification; -1 = all cores.")
    random_seed: int = _opt(0, "Seed of every random choice: IVF k-means, and COLMAP's RANSAC "
                            "unless the verification options seed it; same seed, same result")
    progress: bool = _opt(True,
        "Progress bars on the stages that take time.")

    def check(self) -> None:
        _require(isinstance(self.method, Method), "method", self.method,
                 f"one of {[m.value for m in Method]}")
        _require(self.min_track_length >= 2, "min_track_length", self.min_track_length, ">= 2")
        _require(self.num_threads == -1 or self.num_threads >= 1, "num_threads", self.num_threads,
                 "-1 (all cores) or >= 1")
        _require(self.random_seed >= 0, "random_seed", self.random_seed, ">= 0")
        self.neighbors.check()
        self.quickmatch.check()
