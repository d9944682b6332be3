#!/usr/bin/env python
"""Benchmark colmap_multimatch against pycolmap.match_exhaustive on real scenes, in one run.

For every scene: SIFT features once (cached), then for each method its own copy of that
features database: matching + verification wall time and peak memory (each in a child
process), verified pairs, inlier matches, conflicted tracks of the verified match graph; then
pycolmap.incremental_mapping and, against the scene's gt_colmap, relative-pose AUC.

    python scripts/benchmark.py --datasets ../shared/datasets --scenes fountain-P11 Herz-Jesus-P8
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

from colmap_multimatch import database as cmdb  # noqa: I001  (before pycolmap: README)
import pycolmap
from colmap_multimatch.evaluate import (best_model_auc, component_labels, track_accuracy,
                                       track_consistency)
from colmap_multimatch.mapping import incremental_mapping
from colmap_multimatch.reconstruct import extract_features

SCENES = ["fountain-P11", "Herz-Jesus-P8", "templeSparseRing", "dinoSparseRing"]

_CHILD = textwrap.dedent("""
    import json, resource, sys, time
    method, database, options = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    import colmap_multimatch  # before pycolmap (see the README's Python API)
    import pycolmap
    start = time.perf_counter()
    if method == "exhaustive":
        pycolmap.match_exhaustive(database)
    else:
        from colmap_multimatch.cli import options_from_dict
        from colmap_multimatch import match_database
        match_database(database, options_from_dict(method, options))
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print("RESULT " + json.dumps({"seconds": seconds, "peak_mib": peak}))
""")


def extract(scene_dir: Path, cache: Path, peak_threshold: float | None = None) -> Path:
    """SIFT features of a scene (pycolmap's defaults: full size, one camera), cached."""
    features = cache / scene_dir.name / "features.db"
    if not features.exists():
        features.parent.mkdir(parents=True, exist_ok=True)
        extract_features(scene_dir / "images", features, max_image_size=-1,
                         peak_threshold=peak_threshold, progress=False)
    return features


def accuracy(labels, feature_set, ground_truth) -> dict:
    result = track_accuracy(labels, feature_set.image_index, feature_set.keypoints[:, :2],
                            feature_set.image_names, ground_truth)
    return {"tracks": result.num_tracks, "correct_track_ratio": result.correct_track_ratio,
            "matches": result.num_matches, "correct_matches": result.num_correct_matches,
            "match_precision": result.match_precision}


def run_method(method: str, features: Path, work: Path, image_path: Path, ground_truth,
               options: dict) -> dict:
    run_dir = work / method
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    database = run_dir / "database.db"
    shutil.copyfile(features, database)
    child = subprocess.run([sys.executable, "-c", _CHILD, method, str(database), json.dumps(options)],
                           capture_output=True, text=True)
    if child.returncode != 0:
        raise RuntimeError(f"{method} failed:\n{child.stderr[-3000:]}")
    timing = json.loads(next(line[7:] for line in child.stdout.splitlines()
                             if line.startswith("RESULT ")))
    num_keypoints, inliers = cmdb.read_verified_matches(database)
    consistency = track_consistency(num_keypoints, inliers)
    feature_set = cmdb.read_feature_set(database)
    # Tracks as written (for a pairwise matcher: components of its raw matches) and as left
    # by COLMAP's verification (components of the inlier matches), against the ground truth.
    raw = accuracy(component_labels(num_keypoints, cmdb.read_raw_matches(database)),
                   feature_set, ground_truth)
    verified = accuracy(component_labels(num_keypoints, inliers), feature_set, ground_truth)
    reconstructions, models, mapping_seconds = incremental_mapping(
        database, image_path, run_dir / "sparse", progress=False)
    auc = best_model_auc(list(reconstructions.values()), ground_truth)
    best = models[0] if models else None
    return {
        "method": method,
        "seconds_matching_verification": timing["seconds"],
        "peak_memory_mib": timing["peak_mib"],
        "verified_pairs": len(inliers),
        "inlier_matches": int(sum(len(m) for m in inliers.values())),
        "tracks": consistency.num_tracks,
        "conflicted_tracks": consistency.num_conflicted_tracks,
        "models": len(models),
        "registered": best.num_registered_images if best else 0,
        "images": best.num_images if best else len(num_keypoints),
        "points3D": best.num_points3D if best else 0,
        "mean_track_length": best.mean_track_length if best else 0.0,
        "reprojection_error": best.mean_reprojection_error if best else 0.0,
        "mapping_seconds": mapping_seconds,
        "auc": {str(t): value for t, value in auc.items()},
        "raw_tracks": raw,
        "verified_tracks": verified,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2]
                        / "shared" / "datasets")
    parser.add_argument("--scenes", nargs="+", default=SCENES)
    parser.add_argument("--methods", nargs="+",
                        default=["exhaustive", "quickmatch", "game", "hybrid"])
    parser.add_argument("--work_dir", type=Path, default=Path("benchmark_work"))
    parser.add_argument("--cache_dir", type=Path, default=None,
                        help="where features databases are kept between runs (default: work_dir)")
    parser.add_argument("--sift_peak_threshold", type=float, default=None,
                        help="SIFT peak threshold of the extraction (default pycolmap's, "
                             "0.0067; lower = more features); use its own --cache_dir")
    parser.add_argument("--option", action="append", default=[],
                        help="matcher option as Section.name=value, e.g. QuickMatch.rho_edge=0.8")
    parser.add_argument("--output", type=Path, default=None, help="write results as JSON here")
    parser.add_argument("--markdown", type=Path, default=None,
                        help="write the results table as Markdown here (for the README)")
    args = parser.parse_args(argv)
    if not args.datasets.is_dir():
        print(f"datasets folder {args.datasets} not found: nothing to benchmark", file=sys.stderr)
        return 0
    pycolmap.logging.minloglevel = 2
    options = dict(item.split("=", 1) for item in args.option)
    results = []
    header = (f"{'scene':18s} {'method':11s} {'match+verif s':>13s} {'ratio':>6s} {'peak MiB':>8s} "
              f"{'pairs':>6s} {'inliers':>8s} {'tracks':>7s} {'conflicted':>10s} {'reg':>6s} "
              f"{'points':>7s} {'trk len':>7s} {'reproj':>6s} {'AUC@5':>6s} {'raw ctr':>7s} "
              f"{'raw ok':>7s} {'ver ctr':>7s} {'ver ok':>7s}")
    print(header)
    for scene in args.scenes:
        scene_dir = args.datasets / scene
        features = extract(scene_dir, args.cache_dir or args.work_dir, args.sift_peak_threshold)
        ground_truth = pycolmap.Reconstruction(str(scene_dir / "gt_colmap"))
        reference = None
        for method in args.methods:
            row = run_method(method, features, args.work_dir / scene, scene_dir / "images",
                             ground_truth, options)
            row["scene"] = scene
            reference = reference or row["seconds_matching_verification"]
            row["time_ratio_to_first"] = row["seconds_matching_verification"] / reference
            results.append(row)
            print(f"{scene:18s} {method:11s} {row['seconds_matching_verification']:13.2f} "
                  f"{row['time_ratio_to_first']:6.2f} {row['peak_memory_mib']:8.0f} "
                  f"{row['verified_pairs']:6d} {row['inlier_matches']:8d} {row['tracks']:7d} "
                  f"{row['conflicted_tracks']:10d} {row['registered']:>2d}/{row['images']:<3d} "
                  f"{row['points3D']:7d} {row['mean_track_length']:7.2f} "
                  f"{row['reprojection_error']:6.3f} {row['auc']['5']:6.1f} "
                  f"{row['raw_tracks']['correct_track_ratio']:7.3f} "
                  f"{row['raw_tracks']['correct_matches']:7d} "
                  f"{row['verified_tracks']['correct_track_ratio']:7.3f} "
                  f"{row['verified_tracks']['correct_matches']:7d}", flush=True)
    if args.output:
        args.output.write_text(json.dumps(results, indent=2))
    if args.markdown:
        args.markdown.write_text(markdown_table(results))
    return 0


def markdown_table(results: list[dict]) -> str:
    lines = ["| scene | method | match + verification s | time ratio | peak MiB | verified pairs | "
             "inlier matches | tracks | conflicted tracks | registered | 3D points | "
             "mean track length | reprojection error px | AUC@5 | correct-track ratio (written / "
             "verified) | correct matches (written / verified) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(
            f"| {r['scene']} | {r['method']} | {r['seconds_matching_verification']:.2f} | "
            f"{r['time_ratio_to_first']:.2f} | {r['peak_memory_mib']:.0f} | {r['verified_pairs']} | "
            f"{r['inlier_matches']} | {r['tracks']} | {r['conflicted_tracks']} | "
            f"{r['registered']}/{r['images']} | {r['points3D']} | {r['mean_track_length']:.2f} | "
            f"{r['reprojection_error']:.3f} | {r['auc']['5']:.1f} | "
            f"{r['raw_tracks']['correct_track_ratio']:.3f} / "
            f"{r['verified_tracks']['correct_track_ratio']:.3f} | "
            f"{r['raw_tracks']['correct_matches']} / {r['verified_tracks']['correct_matches']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
