#!/usr/bin/env python
"""All scenes of ../shared/datasets as one mixed collection, against the exhaustive matcher.

The collection is ``<work>/images/<scene>/<image>`` (links to the shared files), extracted
once with one camera per folder (``--ImageReader.single_camera_per_folder 1``, pycolmap's
CameraMode.PER_FOLDER; full-size images as scripts/benchmark.py). Each of our methods runs
once untimed first (numba's compile after an install: ``first_runs``). Each matcher then runs on
its own copy as a user runs it (a child process, whole wall time, peak memory), followed by
pycolmap's incremental mapping (timed; as ``reconstruct`` maps: each connected component
of the verified view graph alone, each folder keeping at least its largest model,
mapping.incremental_mapping).
Reported: verified image pairs that join two scenes, models that mix scenes, and per scene
the images registered and the relative-pose AUC against its own gt_colmap (names prefixed by
the folder), beside the figures of the scene matched alone when --alone names a benchmark
JSON (scripts/benchmark.py --output).

    python scripts/mixed_collection.py --datasets ../shared/datasets --work_dir mixed_work \
        --alone benchmark.json --output mixed.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pycolmap  # noqa: E402
from benchmark import SCENES, cross_scene_pairs, image_names, match_copy, output_file, warm_up  # noqa: E402

from colmap_multimatch import database as cmdb  # noqa: E402
from colmap_multimatch.evaluate import collection_scores  # noqa: E402
from colmap_multimatch.mapping import incremental_mapping  # noqa: E402
from colmap_multimatch.options import ExtractionOptions  # noqa: E402
from colmap_multimatch.reconstruct import IMAGE_EXTENSIONS, extract_features  # noqa: E402


def build(datasets: Path, work: Path, scenes: list[str]) -> Path:
    images = work / "images"
    for scene in scenes:
        target = images / scene
        target.mkdir(parents=True, exist_ok=True)
        for source in sorted((datasets / scene / "images").iterdir()):
            link = target / source.name
            if source.suffix.lower() in IMAGE_EXTENSIONS and not link.exists():
                link.symlink_to(source.resolve())
    features = work / "features.db"
    if not features.exists():
        extract_features(images, features, ExtractionOptions(max_image_size=-1,
                                                             single_camera_per_folder=True),
                         progress=False)
    return features


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2]
                        / "shared" / "datasets")
    parser.add_argument("--scenes", nargs="+", default=SCENES)
    parser.add_argument("--methods", nargs="+", default=["exhaustive", "quickmatch"])
    parser.add_argument("--work_dir", type=Path, default=Path("mixed_work"))
    parser.add_argument("--alone", type=Path, default=None,
                        help="a scripts/benchmark.py JSON: the scenes' figures when alone")
    parser.add_argument("--option", action="append", default=[],
                        help="matcher option as Section.name=value, e.g. QuickMatch.max_hops=3")
    parser.add_argument("--output", type=output_file, default=None)
    args = parser.parse_args(argv)
    options = dict(item.split("=", 1) for item in args.option)
    if not args.datasets.is_dir():
        print(f"datasets folder {args.datasets} not found: nothing to do", file=sys.stderr)
        return 0
    pycolmap.logging.minloglevel = 2
    args.work_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    features = build(args.datasets, args.work_dir, args.scenes)
    print(f"collection: {sum(1 for _ in (args.work_dir / 'images').rglob('*.*'))} images, "
          f"features ready in {time.perf_counter() - start:.0f} s", flush=True)
    truths = {scene: pycolmap.Reconstruction(str(args.datasets / scene / "gt_colmap"))
              for scene in args.scenes}
    alone = {}
    if args.alone and args.alone.exists():
        for row in json.loads(args.alone.read_text())["results"]:
            alone[(row["scene"], row["method"])] = row
    first_runs = warm_up(features, args.methods, args.work_dir, options, "the collection")
    rows = []
    for method in args.methods:
        folder = args.work_dir / method
        database, seconds, peak, _ = match_copy(method, features, folder, options)
        _, inliers = cmdb.read_verified_matches(database)
        names = image_names(database)
        cross = cross_scene_pairs(names, inliers)
        reconstructions, _, seconds_mapping = incremental_mapping(
            database, args.work_dir / "images", folder / "sparse", progress=False)
        scores = collection_scores(list(reconstructions.values()), truths)
        row = {"method": method, "seconds_matching": seconds, "peak_mib": peak,
               "seconds_mapping": seconds_mapping, "verified_pairs": len(inliers),
               "cross_scene_verified_pairs": cross, **scores}
        rows.append(row)
        print(f"{method}: matching {seconds:.1f} s (peak {peak:.0f} MiB), mapping "
              f"{seconds_mapping:.1f} s, {len(inliers)} verified pairs of which {cross} join "
              f"two scenes, {scores['mixed_models']} models mix scenes", flush=True)
        for name, s in scores["scenes"].items():
            ref = alone.get((name, method))
            note = (f" (alone: {ref['registered']} registered, AUC@5 {ref['auc']['5']:.1f})"
                    if ref else "")
            print(f"  {name}: {s['registered']}/{s['num_images']} registered, AUC@5 "
                  f"{s['auc'][5]:.1f}{note}", flush=True)
    if len(rows) >= 2 and rows[0]["method"] == "exhaustive":
        base = rows[0]
        for row in rows[1:]:
            print(f"{row['method']} / exhaustive: matching "
                  f"{row['seconds_matching'] / base['seconds_matching']:.2f}x, mapping "
                  f"{row['seconds_mapping'] / base['seconds_mapping']:.2f}x")
    if args.output:
        results = {"rows": rows, "first_runs": first_runs}
        args.output.write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
