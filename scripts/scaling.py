#!/usr/bin/env python
"""How the whole matcher process grows with the collection, against the exhaustive matcher.

For each image count, a synthetic collection (colmap_multimatch.synthetic: scenes of
--images_per_scene images along trajectories, each 3D point in a handful of views, SIFT-like
descriptors with view-to-view noise, repeated structure, clutter) is written once into
--work_dir; then each matcher runs as a child process on its own copy, as a user runs it
(``python -m colmap_multimatch matcher``, seeded ``pycolmap.match_exhaustive``): wall time
from start to exit (COLMAP's verification included), peak memory, and the precision and
recall of the written and of the verified matches against the ground truth. The exhaustive
matcher runs only up to --exhaustive_max_images (its cost is quadratic). Before the timed
runs, each of our methods runs once untimed on the smallest collection (at most 100 images):
numba's compile after an install (``first_runs`` in the JSON). At the end, the growth
exponent of our time in the number of features (least squares on log-log).

    python scripts/scaling.py --num_images 100 300 1000 3000 --work_dir scaling_work
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchmark import cross_scene_pairs, image_names, match_copy, output_file, warm_up  # noqa: E402

from colmap_multimatch import database as cmdb  # noqa: E402
from colmap_multimatch.synthetic import (  # noqa: E402
    load_point_ids,
    match_precision_recall,
    synthesize_collection,
)


def collection(work: Path, num_images: int, args) -> Path:
    folder = work / f"synthetic_{num_images}_{args.features_per_image}_{args.seed}"
    database = folder / "database.db"
    if not database.exists():
        shutil.rmtree(folder, ignore_errors=True)
        synthesize_collection(folder / ".database.db.partial", num_images=num_images,
                              features_per_image=args.features_per_image,
                              images_per_scene=args.images_per_scene, seed=args.seed,
                              progress=True)
        (folder / ".database.db.partial").rename(database)
    return database


def run(method: str, source: Path, work: Path, point_ids: dict, options: dict) -> dict:
    folder = work / method
    database, seconds, peak, _ = match_copy(method, source, folder, options)
    raw = cmdb.read_raw_matches(database)
    _, inliers = cmdb.read_verified_matches(database)
    precision, recall, written = match_precision_recall(point_ids, raw)
    v_precision, v_recall, verified = match_precision_recall(point_ids, inliers)
    row = {"method": method, "seconds": seconds, "peak_mib": peak, "matches_written": written,
           "precision_written": precision, "recall_written": recall,
           "inlier_matches": verified, "precision_verified": v_precision,
           "recall_verified": v_recall, "verified_pairs": len(inliers),
           "cross_scene_verified_pairs": cross_scene_pairs(image_names(database), inliers)}
    shutil.rmtree(folder)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--num_images", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--features_per_image", type=int, default=8000)
    parser.add_argument("--images_per_scene", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", nargs="+", default=["quickmatch"])
    parser.add_argument("--exhaustive_max_images", type=int, default=300)
    parser.add_argument("--work_dir", type=Path, default=Path("scaling_work"))
    parser.add_argument("--option", action="append", default=[],
                        help="matcher option as Section.name=value")
    parser.add_argument("--output", type=output_file, default=None)
    args = parser.parse_args(argv)
    options = dict(item.split("=", 1) for item in args.option)
    rows = []
    header = ("images", "features", "method", "process s", "peak MiB", "precision", "recall",
              "verified precision", "verified recall", "cross-scene pairs")
    # numba's compile on the first run after an install, untimed, on a small collection
    smallest = min([*args.num_images, 100])
    first_runs = warm_up(collection(args.work_dir, smallest, args), args.methods, args.work_dir,
                         options, f"{smallest} images")
    print(" | ".join(header), flush=True)
    for n in args.num_images:
        source = collection(args.work_dir, n, args)
        point_ids = load_point_ids(source.parent)
        features = int(sum(len(v) for v in point_ids.values()))
        methods = list(args.methods)
        if n <= args.exhaustive_max_images:
            methods.append("exhaustive")
        for method in methods:
            row = run(method, source, args.work_dir / f"run_{n}", point_ids, options)
            row.update(images=n, features=features)
            rows.append(row)
            print(f"{n} | {features} | {method} | {row['seconds']:.1f} | {row['peak_mib']:.0f} | "
                  f"{row['precision_written']:.3f} | {row['recall_written']:.3f} | "
                  f"{row['precision_verified']:.3f} | {row['recall_verified']:.3f} | "
                  f"{row['cross_scene_verified_pairs']}", flush=True)
    fits = {}
    for method in {r["method"] for r in rows}:
        points = [(math.log(r["features"]), math.log(r["seconds"])) for r in rows
                  if r["method"] == method]
        if len(points) >= 2:
            x, y = np.array(points).T
            fits[method] = float(np.polyfit(x, y, 1)[0])
            print(f"{method}: time grows as (features)^{fits[method]:.2f}")
    if args.output:
        results = {"rows": rows, "exponents": fits, "first_runs": first_runs}
        args.output.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
