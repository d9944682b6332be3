"""Reconstruction-quality comparison of matchers on the same features.

Features are extracted once; every method works on its own copy of that database (so all see
the same keypoints), matches, verifies and maps; the report puts the figures side by side,
with ground-truth metrics when a ground-truth model is given. Outputs in the workspace:
report.json, report.md, auc.png, track_lengths.png and <method>/points.ply.
"""

from __future__ import annotations

import sys

# open3d and Pillow must be loaded before pycolmap: loaded after it, writing PNG or PLY files
# later corrupts the heap (measured: "free(): invalid pointer" in zlib's deflateEnd,
# "corrupted size vs. prev_size" in Pillow's ImagingZipEncode). Where pycolmap is already
# loaded they are left alone and compare does without open3d.
OPEN3D_SAFE = "pycolmap" not in sys.modules or "open3d" in sys.modules
if "pycolmap" not in sys.modules:
    from . import _signals

    try:
        import open3d  # noqa: F401
    except (ImportError, OSError):  # e.g. the system's libusb-1.0 is missing: _open3d() says
        if _signals.received() is not None:  # Ctrl-C while it loaded, not a missing library
            raise KeyboardInterrupt from None
    try:
        import PIL.Image  # noqa: F401
    except ImportError:
        if _signals.received() is not None:
            raise KeyboardInterrupt from None

import contextlib
import dataclasses
import functools
import json
import logging
import os
import platform
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from . import _signals
from . import database as db
from . import workspace as ws
from .evaluate import evaluate_matches
from .matcher import match_database
from .options import ExtractionOptions, Method, MultiMatchOptions
from .reconstruct import ensure_features, list_images, load_ground_truth

logger = logging.getLogger(__name__)

METHODS = ("exhaustive", "quickmatch", "game")


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C++ writes to stdout (pycolmap.compare_reconstructions prints its summary)."""
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


@dataclass
class CompareReport:
    workspace_path: str
    methods: list[str]
    results: dict[str, dict] = field(default_factory=dict)
    cloud_distances: dict[str, float] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    options: dict = field(default_factory=dict)

    #: (column header, result key, format) of the comparison table.
    COLUMNS = [("match+verif s", "seconds_matching", ".2f"),
               ("mapping s", "seconds_mapping", ".2f"),
               ("verified pairs", "verified_pairs", "d"), ("inliers", "inlier_matches", "d"),
               ("tracks", "tracks", "d"), ("mean track", "mean_track_length", ".2f"),
               ("conflicted", "conflicted_share", ".3f"), ("registered", "registered", "d"),
               ("points", "points3D", "d"), ("reproj px", "reprojection_error", ".3f"),
               ("obs/image", "observations_per_image", ".0f"), ("AUC@1", "auc1", ".1f"),
               ("AUC@3", "auc3", ".1f"), ("AUC@5", "auc5", ".1f"), ("AUC@10", "auc10", ".1f"),
               ("rot err deg", "rotation_error_deg", ".3f"), ("center err", "center_error", ".4f"),
               ("raw precision", "raw_precision", ".3f"),
               ("inlier precision", "inlier_precision", ".3f"),
               ("track ratio", "correct_track_ratio", ".3f")]

    @classmethod
    def table_rows(cls, results: dict[str, dict], methods, prefix: str = "") -> list[str]:
        rows = []
        for method in methods:
            row = dict(results[method])
            for threshold, value in row.get("auc", {}).items():
                row.setdefault(f"auc{threshold}", value)
            cells = [("–" if row.get(key) is None else format(row[key], spec))
                     for _, key, spec in cls.COLUMNS]
            rows.append(f"| {prefix}{method} | " + " | ".join(cells) + " |")
        return rows

    @classmethod
    def table_header(cls, first: str = "method") -> list[str]:
        return [f"| {first} | " + " | ".join(c for c, _, _ in cls.COLUMNS) + " |",
                "|" + "---|" * (len(cls.COLUMNS) + 1)]

    def table(self) -> str:
        return "\n".join(self.table_header() + self.table_rows(self.results, self.methods))

    def summary(self) -> str:
        out = [self.table()]
        if self.cloud_distances:
            out.append("cloud-to-cloud mean distance (aligned, ground-truth units): " + ", ".join(
                f"{k} {v:.4f}" for k, v in self.cloud_distances.items()))
        out.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.timings.items()))
        return "\n".join(out)


def _match(method: str, database_path: Path, options: MultiMatchOptions, verification_options):
    if method == "exhaustive":
        pycolmap.match_exhaustive(str(database_path), verification_options=verification_options)
    else:
        match_options = dataclasses.replace(options, method=Method(method), overwrite=True)
        match_database(database_path, match_options, verification_options=verification_options)


def _aligned_points(reconstruction, ground_truth) -> np.ndarray | None:
    points = np.array([p.xyz for p in reconstruction.points3D.values()]).reshape(-1, 3)
    if ground_truth is None:
        return points
    with _quiet_stdout():
        sim = pycolmap.align_reconstructions_via_proj_centers(reconstruction, ground_truth, 0.1)
    if sim is None:
        return None
    matrix = np.asarray(sim.matrix())
    return points @ matrix[:, :3].T + matrix[:, 3]


def compare(image_path: str | os.PathLike, workspace_path: str | os.PathLike, *,
            methods=METHODS, ground_truth: str | os.PathLike | None = None,
            options: MultiMatchOptions | None = None,
            extraction: ExtractionOptions | None = None, verification_options=None,
            redo: bool = False, mapper="incremental", mapping: dict | None = None,
            **legacy) -> CompareReport:
    """Extract once, then match, verify and map with every method; report side by side.
    ``mapper``: mapping.Mapper (incremental, COLMAP's default, or global); ``mapping``:
    mapping.map_database's ``options`` and ``calibrate``."""
    from . import __version__
    from .mapping import Mapper

    mapper = Mapper(mapper)

    total_start = time.perf_counter()
    # matplotlib takes ~0.4 s to import: load it while the methods run, not after them.
    threading.Thread(target=_import_plotting, daemon=True).start()
    options = options or MultiMatchOptions()
    options.check()
    extraction = ExtractionOptions.from_legacy(extraction, legacy, "compare")
    extraction.check()
    methods = list(methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(f"methods={methods!r} is invalid: choose from {list(METHODS)}")
    image_path, workspace = Path(image_path), Path(workspace_path)
    names = list_images(image_path)
    truth = load_ground_truth(ground_truth, names) if ground_truth is not None else None
    db.check_verification_options(verification_options)
    verification_options = verification_options or pycolmap.TwoViewGeometryOptions()
    if verification_options.ransac.random_seed == -1:
        verification_options = pycolmap.TwoViewGeometryOptions(verification_options.todict())
        verification_options.ransac.random_seed = options.random_seed
    report = CompareReport(
        workspace_path=str(workspace), methods=methods,
        versions={"colmap_multimatch": __version__, "pycolmap": pycolmap.__version__,
                  "python": platform.python_version()},
        options={"matcher": options.effective().todict(),
                 "verification": verification_options.todict(),
                 "extraction": extraction.todict(), "random_seed": options.random_seed,
                 "mapper": mapper.value,
                 "ground_truth": str(ground_truth) if ground_truth else None})

    with ws.open_workspace(workspace) as lock:
        _compare_in(lock, report, image_path, workspace, names, truth, methods, options,
                    verification_options, extraction, redo=redo, total_start=total_start,
                    mapper=mapper, mapping=mapping or {})
    return report


def _compare_in(lock, report, image_path, workspace, names, truth, methods, options,
                verification_options, extraction, *, redo, total_start, mapper,
                mapping) -> None:
    """compare()'s work, in the workspace it has locked."""
    features_path = workspace / "features.db"
    start = time.perf_counter()
    ensure_features(lock, image_path, names, features_path, extraction,
                    ws.read_state(workspace), redo=redo, num_threads=options.num_threads,
                    progress=options.progress)
    report.timings["extraction"] = time.perf_counter() - start
    feature_set = None

    clouds = {}
    for method in methods:
        folder = workspace / method
        _signals.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        database_path = folder / "database.db"
        shutil.copyfile(features_path, database_path)
        if feature_set is None and truth is not None:  # only the ground-truth figures use it
            # From a copy: opening a database with pycolmap writes to it.
            feature_set = db.read_feature_set(database_path)
        start = time.perf_counter()
        _match(method, database_path, options, verification_options)
        seconds_matching = time.perf_counter() - start
        row, best = evaluate_matches(database_path, image_path, folder / "sparse", truth,
                                     features=feature_set, mapper=mapper,
                                     mapping_options=mapping.get("options"),
                                     calibrate=mapping.get("calibrate", False),
                                     progress=options.progress)
        row["seconds_matching"] = seconds_matching
        if truth is not None:
            for threshold in ("1", "3", "5", "10"):
                row[f"auc{threshold}"] = row["auc"][threshold]
            if best is not None:
                with _quiet_stdout():
                    comparison = pycolmap.compare_reconstructions(
                        best, truth, alignment_error="proj_center")
                if comparison:
                    row["rotation_error_deg"] = float(np.mean(
                        [e.rotation_error_deg for e in comparison["errors"]]))
                    row["center_error"] = float(np.mean(
                        [e.proj_center_error for e in comparison["errors"]]))
        if best is not None:
            points = _aligned_points(best, truth)
            if points is not None and len(points):
                clouds[method] = points
                _write_ply(folder / "points.ply", points)
        report.results[method] = row
    report.cloud_distances = _cloud_distances(clouds)
    _plots(report, workspace, truth is not None)
    report.timings["total"] = time.perf_counter() - total_start
    parts = report.timings["extraction"] + sum(
        r["seconds_matching"] + r["seconds_mapping"] for r in report.results.values())
    report.timings["overhead"] = report.timings["total"] - parts
    (workspace / "report.json").write_text(json.dumps(vars(report), indent=2, default=str))
    (workspace / "report.md").write_text(
        f"# Matcher comparison\n\nImages: `{image_path}` ({len(names)}); ground truth: "
        f"`{report.options['ground_truth']}`\n\n{report.summary()}\n\n"
        + ("![AUC](auc.png)\n\n" if truth is not None else "")
        + "![track lengths](track_lengths.png)\n")


@functools.cache  # one load attempt, one warning per process
def _open3d():
    """open3d, or None with a warning where it cannot load (it needs libusb-1.0 from the OS)
    or cannot load safely (pycolmap was imported before colmap_multimatch.compare)."""
    if not OPEN3D_SAFE:
        logger.warning("pycolmap was imported before colmap_multimatch.compare, so open3d is "
                       "not loaded (it would corrupt the heap): PLY files are written without "
                       "it and cloud distances use scipy; import colmap_multimatch.compare "
                       "first to use open3d")
        return None
    try:
        import open3d
    except (ImportError, OSError) as error:
        logger.warning("open3d cannot be loaded (%s): PLY files are written without it and "
                       "cloud-to-cloud distances are skipped; on Debian/Ubuntu: "
                       "apt-get install libusb-1.0-0", error)
        return None
    return open3d


def _write_ply(path: Path, points: np.ndarray) -> None:
    o3d = _open3d()
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        o3d.io.write_point_cloud(str(path), cloud)
        return
    with open(path, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty double x\n"
                "property double y\nproperty double z\nend_header\n")
        np.savetxt(f, points, fmt="%.9g")


def _cloud_distances(clouds: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean open3d cloud-to-cloud distance of every method's cloud to every other's."""
    if len(clouds) < 2:
        return {}
    names = list(clouds)
    o3d = _open3d()
    if o3d is None:  # the same nearest-neighbor distance, from scipy
        from scipy.spatial import cKDTree

        trees = {n: cKDTree(clouds[n]) for n in names}
        return {f"{a}->{b}": float(trees[b].query(clouds[a])[0].mean())
                for a in names for b in names if a != b}
    o3d_clouds = {n: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(clouds[n]))
                  for n in names}
    out = {}
    for a in names:
        for b in names:
            if a != b:
                distance = np.asarray(o3d_clouds[a].compute_point_cloud_distance(o3d_clouds[b]))
                out[f"{a}->{b}"] = float(distance.mean()) if distance.size else float("nan")
    return out


def _save_png(figure, path: Path) -> None:
    """Write a matplotlib figure as PNG without Pillow.

    Pillow's PNG encoder corrupts the heap when pycolmap was loaded before it (its bundled
    zlib resolves to pycolmap's symbols; measured: "corrupted size vs. prev_size" aborts in
    ImagingZipEncode). The Agg canvas and the standard library's zlib do not meet that.
    """
    import struct
    import zlib

    figure.canvas.draw()
    rgba = np.asarray(figure.canvas.buffer_rgba())
    height, width = rgba.shape[:2]
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rgba.reshape(height, -1)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    header = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)  # 8-bit RGBA
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
                + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(b"IEND", b""))


def _import_plotting() -> None:
    with contextlib.suppress(Exception):
        import matplotlib.backends.backend_agg  # noqa: F401
        import matplotlib.figure  # noqa: F401


def _plots(report: CompareReport, workspace: Path, with_truth: bool) -> None:
    # The object-oriented API on an Agg canvas: no pyplot state machine, no GUI backend.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def new_figure():
        figure = Figure(figsize=(6, 4), dpi=100)
        FigureCanvasAgg(figure)
        figure.subplots_adjust(left=0.12, right=0.97, bottom=0.13, top=0.96)
        return figure, figure.add_subplot()

    if with_truth:
        figure, axes = new_figure()
        thresholds = np.linspace(0, 10, 101)
        for method in report.methods:
            errors = np.asarray(report.results[method].get("pose_errors_deg", []), float)
            recall = [(errors <= t).mean() * 100 if errors.size else 0 for t in thresholds]
            auc5 = report.results[method].get("auc5", 0.0)
            axes.plot(thresholds, recall, label=f"{method} (AUC@5 {auc5:.1f})")
        axes.set_xlabel("relative pose error (deg)")
        axes.set_ylabel("image pairs below (%)")
        axes.legend()
        _save_png(figure, workspace / "auc.png")
    figure, axes = new_figure()
    for method in report.methods:
        histogram = report.results[method]["track_length_histogram"]
        if histogram:
            lengths = sorted(histogram)
            axes.plot(lengths, [histogram[k] for k in lengths], marker="o", label=method)
    axes.set_xlabel("track length (verified matches)")
    axes.set_ylabel("tracks")
    axes.set_yscale("log")
    axes.legend()
    _save_png(figure, workspace / "track_lengths.png")
