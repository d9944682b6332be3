#!/usr/bin/env python
"""How the whole matcher process grows with the collection, against COLMAP's matchers.

For each image count, a synthetic collection (colmap_multimatch.synthetic: scenes of
--images_per_scene images along trajectories, each 3D point in a handful of views, SIFT-like
descriptors with view-to-view noise, repeated structure, clutter) is written once into
--work_dir; then each matcher runs as a child process on its own copy, as a user runs it
(``python -m colmap_multimatch matcher``, seeded ``pycolmap.match_exhaustive``): wall time
from start to exit (COLMAP's verification included), peak memory, and the precision and
recall of the written and of the verified matches against the ground truth. The exhaustive
matcher runs only up to --exhaustive_max_images (its cost is quadratic), the vocab-tree
matcher (``vocabtreeN`` in --methods: pycolmap.match_vocabtree retrieving N images per
image) up to --vocabtree_max_images; its tree is trained on a second collection of
--vocab_tree_training_images images with seed --seed + 1 (other scenes, other descriptors).
With --mappers, each matched database is then mapped (``colmap-multimatch mapper --mapper
...``, a timed child process): registered images, AUC@5 against the collection's gt_colmap,
and matching + mapping end to end. Before the timed runs, each of our methods runs once
untimed on the smallest collection (at most 100 images): numba's compile after an install
(``first_runs`` in the JSON). At the end, the growth exponent of each matcher's time in the
number of features (least squares on log-log), from which a baseline's time at a size it
did not run is extrapolated.

    python scripts/scaling.py --num_images 100 300 1000 3000 --work_dir scaling_work
        [--methods quickmatch vocabtree50] [--mappers global]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pycolmap  # noqa: E402

from colmap_multimatch import database as cmdb  # noqa: E402
from colmap_multimatch.benchmarking import (  # noqa: E402
    count_cross_scene_pairs,
    is_baseline,
    map_copy,
    map_image_ids_to_names,
    match_copy,
    parse_output_file,
    parse_vocabtree_num_images,
    warm_up,
)
from colmap_multimatch.evaluate import compute_pose_auc, measure_relative_pose_errors  # noqa: E402
from colmap_multimatch.synthetic import (  # noqa: E402
    load_point_ids,
    measure_match_precision_recall,
    measure_pair_recall,
    measure_track_correctness,
    synthesize_collection,
)
from colmap_multimatch.vocab_tree import build_vocab_tree  # noqa: E402


def collection(work: Path, num_images: int, args, seed: int | None = None) -> Path:
    seed = args.seed if seed is None else seed
    folder = work / f"synthetic_{num_images}_{args.features_per_image}_{seed}"
    if args.repeated_share != 0.1 or args.repeated_spacing is not None:
        folder = folder.with_name(f"{folder.name}_repeated{args.repeated_share}"
                                  f"_{args.repeated_spacing}")
    database = folder / "database.db"
    if not database.exists():
        shutil.rmtree(folder, ignore_errors=True)
        synthesize_collection(folder / ".database.db.partial", num_images=num_images,
                              features_per_image=args.features_per_image,
                              images_per_scene=args.images_per_scene, seed=seed,
                              repeated_share=args.repeated_share,
                              repeated_spacing=args.repeated_spacing, progress=True)
        (folder / ".database.db.partial").rename(database)
    return database


def training_tree(work: Path, args) -> tuple[Path, dict]:
    """The vocab-tree baseline's tree, trained once on a second collection (seed + 1)."""
    source = collection(work, args.vocab_tree_training_images, args, seed=args.seed + 1)
    tree = source.parent / (f"vocab_tree_{args.num_visual_words}_"
                            f"{args.vocab_tree_descriptors_per_image}.bin")
    record = tree.with_suffix(".json")
    if not (tree.exists() and record.exists()):
        summary = build_vocab_tree([source], tree, num_visual_words=args.num_visual_words,
                                   max_descriptors_per_image=args.vocab_tree_descriptors_per_image,
                                   seed=args.seed + 1)
        record.write_text(json.dumps(vars(summary), indent=2))
    return tree, json.loads(record.read_text())


def run(method: str, source: Path, work: Path, point_ids: dict, options: dict,
        vocab_tree: Path | None = None, mappers=()) -> dict:
    folder = work / method
    database, seconds, peak, _ = match_copy(method, source, folder, options, vocab_tree)
    raw = cmdb.read_raw_matches(database)
    _, inliers = cmdb.read_verified_matches(database)
    precision, recall, written = measure_match_precision_recall(point_ids, raw)
    v_precision, v_recall, verified = measure_match_precision_recall(point_ids, inliers)
    row = {"method": method, "seconds": seconds, "peak_mib": peak, "matches_written": written,
           "precision_written": precision, "recall_written": recall,
           "inlier_matches": verified, "precision_verified": v_precision,
           "recall_verified": v_recall, "verified_pairs": len(inliers),
           "cross_scene_verified_pairs": count_cross_scene_pairs(map_image_ids_to_names(database),
                                                                 inliers),
           "mapping": {}}
    row["pair_recall_verified"], row["true_pairs"] = measure_pair_recall(point_ids, inliers)
    for kind, matches in (("written", raw), ("verified", inliers)):
        ratio, wrong_links, _ = measure_track_correctness(point_ids, matches)
        row[f"correct_track_ratio_{kind}"] = ratio
        row[f"wrong_links_{kind}"] = wrong_links
    if mappers:
        truth = pycolmap.Reconstruction(str(source.parent / "gt_colmap"))
    for mapper in mappers:
        models, seconds_mapping, peak_mapping = map_copy(database, source.parent,
                                                         folder / f"sparse_{mapper}", mapper)
        best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
        row["mapping"][mapper] = {
            "seconds": seconds_mapping, "peak_mib": peak_mapping,
            "seconds_end_to_end": seconds + seconds_mapping, "models": len(models),
            "registered": sum(m.num_reg_images() for m in models.values()),
            "largest_model": best.num_reg_images() if best else 0,
            "auc5_largest_model": compute_pose_auc(measure_relative_pose_errors(best, truth),
                                                   (5,))[5]}
    shutil.rmtree(folder)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--num_images", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--features_per_image", type=int, default=8000)
    parser.add_argument("--images_per_scene", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeated_share", type=float, default=0.1,
                        help="share of the 3D points that repeat another's descriptor")
    parser.add_argument("--repeated_spacing", type=float, default=None,
                        help="repeated points stand 1 to 3 times this far along the wall from "
                             "the point they copy (windows along a facade; the wall is 10 "
                             "away); default anywhere in the scene")
    parser.add_argument("--methods", nargs="+", default=["quickmatch"])
    parser.add_argument("--exhaustive_max_images", type=int, default=300)
    parser.add_argument("--vocabtree_max_images", type=int, default=300,
                        help="the vocabtreeN methods run up to this many images")
    parser.add_argument("--vocab_tree_training_images", type=int, default=100)
    parser.add_argument("--num_visual_words", type=int, default=4096)
    parser.add_argument("--vocab_tree_descriptors_per_image", type=int, default=2000,
                        help="the tree is trained on a seeded sample of each training image's "
                             "descriptors (-1: all)")
    parser.add_argument("--mappers", nargs="*", default=[], choices=["incremental", "global"],
                        help="map every matched database with these mappers (default none)")
    parser.add_argument("--work_dir", type=Path, default=Path("scaling_work"))
    parser.add_argument("--option", action="append", default=[],
                        help="matcher option as Section.name=value")
    parser.add_argument("--output", type=parse_output_file, default=None)
    parser.add_argument("--markdown", type=parse_output_file, default=None,
                        help="matching and mapping per size as a Markdown table")
    args = parser.parse_args(argv)
    options = dict(item.split("=", 1) for item in args.option)
    rows = []
    header = ("images", "features", "method", "process s", "peak MiB", "precision", "recall",
              "verified precision", "verified recall", "verified pair recall",
              "cross-scene pairs", "correct tracks (verified)", "wrong links (verified)")
    tree, tree_info = None, None
    if any(parse_vocabtree_num_images(m) is not None for m in args.methods):
        tree, tree_info = training_tree(args.work_dir, args)
        print(f"vocabulary tree: {tree_info['num_visual_words']} words from "
              f"{tree_info['num_images']} images of seed {args.seed + 1} "
              f"({tree_info['num_descriptors']} descriptors), built in "
              f"{tree_info['seconds']:.0f} s (not counted in matching)", flush=True)
    # numba's compile on the first run after an install, untimed, on a small collection
    smallest = min([*args.num_images, 100])
    first_runs = warm_up(collection(args.work_dir, smallest, args), args.methods, args.work_dir,
                         options, f"{smallest} images")
    print(" | ".join(header), flush=True)
    for n in args.num_images:
        source = collection(args.work_dir, n, args)
        point_ids = load_point_ids(source.parent)
        features = int(sum(len(v) for v in point_ids.values()))
        methods = [m for m in args.methods if not is_baseline(m)
                   or (parse_vocabtree_num_images(m) is not None
                       and n <= args.vocabtree_max_images)]
        if n <= args.exhaustive_max_images:
            methods.append("exhaustive")
        for method in methods:
            row = run(method, source, args.work_dir / f"run_{n}", point_ids, options, tree,
                      args.mappers)
            row.update(images=n, features=features)
            rows.append(row)
            mapped = "".join(f" | {mapper} mapping {m['seconds']:.1f} s, end to end "
                             f"{m['seconds_end_to_end']:.1f} s, {m['registered']} registered "
                             f"in {m['models']} models, AUC@5 {m['auc5_largest_model']:.1f}"
                             for mapper, m in row["mapping"].items())
            print(f"{n} | {features} | {method} | {row['seconds']:.1f} | {row['peak_mib']:.0f} | "
                  f"{row['precision_written']:.3f} | {row['recall_written']:.3f} | "
                  f"{row['precision_verified']:.3f} | {row['recall_verified']:.3f} | "
                  f"{row['pair_recall_verified']:.3f} of {row['true_pairs']} | "
                  f"{row['cross_scene_verified_pairs']} | "
                  f"{row['correct_track_ratio_verified']:.3f} | "
                  f"{row['wrong_links_verified']:.4f}{mapped}", flush=True)
    fits, fitted = {}, {}
    for method in {r["method"] for r in rows}:
        points = [(math.log(r["features"]), math.log(r["seconds"])) for r in rows
                  if r["method"] == method]
        if len(points) >= 2:
            x, y = np.array(points).T
            slope, intercept = np.polyfit(x, y, 1)
            fits[method] = float(slope)
            largest = max(r["features"] for r in rows)
            fitted[method] = (largest, math.exp(intercept + slope * math.log(largest)))
            print(f"{method}: time grows as (features)^{slope:.2f}; at {largest} features "
                  f"{fitted[method][1]:.0f} s (fitted)")
    table = markdown_table(rows, fitted)
    print(table)
    if args.output:
        results = {"rows": rows, "exponents": fits, "first_runs": first_runs,
                   "vocab_tree": tree_info}
        args.output.write_text(json.dumps(results, indent=2))
    if args.markdown:
        args.markdown.write_text(table)
    return 0


def markdown_table(rows: list[dict], fitted: dict) -> str:
    """One line per size, matcher and mapper: matching, mapping and end-to-end seconds, the
    verified matches' precision and image-pair recall, images registered and AUC@5; then,
    for a matcher that did not run at the largest size, its fitted matching time there."""
    header = ["images", "matcher", "mapper", "matching s", "mapping s", "end to end s",
              "verified precision", "verified pair recall", "registered", "AUC@5"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        base = [str(r["images"]), r["method"]]
        quality = [f"{r['precision_verified']:.3f}", f"{r['pair_recall_verified']:.3f}"]
        for mapper, m in (r["mapping"] or {"-": None}).items():
            if m is None:
                lines.append("| " + " | ".join(base + ["-", f"{r['seconds']:.1f}", "-", "-"]
                                                 + quality + ["-", "-"]) + " |")
                continue
            lines.append("| " + " | ".join(
                base + [mapper, f"{r['seconds']:.1f}", f"{m['seconds']:.1f}",
                        f"{m['seconds_end_to_end']:.1f}"] + quality
                + [f"{m['registered']}/{r['images']}", f"{m['auc5_largest_model']:.1f}"]) + " |")
    if rows:
        largest = max(r["images"] for r in rows)
        ran = {r["method"] for r in rows if r["images"] == largest}
        for method, (_, seconds) in sorted(fitted.items()):
            if method not in ran:
                lines.append(f"| {largest} | {method} | - | {seconds:.0f} (fitted) | - | - | "
                             "- | - | - | - |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
