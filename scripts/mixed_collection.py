#!/usr/bin/env python
"""The shared scenes as one mixed collection against COLMAP's matchers, from features to model.

The collection is ``<work>/images/<scene>/<image>`` (links to the shared files), extracted
once with one camera per folder (``--ImageReader.single_camera_per_folder 1``, pycolmap's
CameraMode.PER_FOLDER; full-size images as scripts/benchmark.py). The matchers: ours
(quickmatch, game), ``exhaustive`` (pycolmap.match_exhaustive) and ``vocabtreeN``
(pycolmap.match_vocabtree retrieving N images per image; its tree trained on other images,
by default the shared castle-P19, which the collection leaves out: --vocab_tree_training).
Each of our methods runs once untimed first (numba's compile after an install:
``first_runs``). Each matcher then runs on its own copy as a user runs it (a child process,
whole wall time, peak memory); after it, each mapper of --mappers (``colmap-multimatch
mapper --mapper incremental|global``, also a child process timed from start to exit: each
connected component of the verified view graph alone, each folder keeping at least its
largest model). End to end = matching + mapping, from the one features database.
Reported: verified image pairs that join two scenes, models that mix scenes, and per scene
the images registered and the relative-pose AUC against its own gt_colmap (names prefixed by
the folder), beside the figures of the scene matched alone when --alone names a benchmark
JSON (scripts/benchmark.py --output).

    python scripts/mixed_collection.py --datasets ../shared/datasets --work_dir mixed_work \
        [--methods exhaustive vocabtree50 vocabtree20 quickmatch] [--mappers incremental global]
        [--alone benchmark.json] --output mixed.json --markdown mixed.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import pycolmap  # noqa: E402

from colmap_multimatch import database as cmdb  # noqa: E402
from colmap_multimatch.benchmarking import (  # noqa: E402
    SCENES,
    build_mixed_collection,
    build_scene_vocab_tree,
    count_cross_scene_pairs,
    map_copy,
    map_image_ids_to_names,
    match_copy,
    parse_output_file,
    parse_vocabtree_num_images,
    warm_up,
)
from colmap_multimatch.evaluate import score_collection  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2]
                        / "shared" / "datasets")
    parser.add_argument("--scenes", nargs="+", default=SCENES)
    parser.add_argument("--methods", nargs="+", default=["exhaustive", "vocabtree50",
                                                         "vocabtree20", "quickmatch"])
    parser.add_argument("--mappers", nargs="+", default=["incremental", "global"],
                        choices=["incremental", "global"])
    parser.add_argument("--vocab_tree", type=Path, default=None,
                        help="a tree for the vocabtreeN methods (default: trained here on "
                             "--vocab_tree_training)")
    parser.add_argument("--vocab_tree_training", nargs="+", default=["castle-P19"],
                        help="shared scenes the tree is trained on (not matched)")
    parser.add_argument("--num_visual_words", type=int, default=4096)
    parser.add_argument("--work_dir", type=Path, default=Path("mixed_work"))
    parser.add_argument("--alone", type=Path, default=None,
                        help="a scripts/benchmark.py JSON: the scenes' figures when alone")
    parser.add_argument("--option", action="append", default=[],
                        help="matcher option as Section.name=value, e.g. QuickMatch.max_hops=3")
    parser.add_argument("--output", type=parse_output_file, default=None)
    parser.add_argument("--markdown", type=parse_output_file, default=None,
                        help="the end-to-end table as Markdown (for the README)")
    args = parser.parse_args(argv)
    options = dict(item.split("=", 1) for item in args.option)
    if not args.datasets.is_dir():
        print(f"datasets folder {args.datasets} not found: nothing to do", file=sys.stderr)
        return 0
    pycolmap.logging.minloglevel = 2
    args.work_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    features = build_mixed_collection(args.datasets, args.work_dir, args.scenes)
    print(f"collection: {sum(1 for _ in (args.work_dir / 'images').rglob('*.*'))} images, "
          f"features ready in {time.perf_counter() - start:.0f} s", flush=True)
    tree, tree_info = args.vocab_tree, None
    if tree is None and any(parse_vocabtree_num_images(m) is not None for m in args.methods):
        tree, tree_info = build_scene_vocab_tree(args.datasets, args.work_dir,
                                                 args.vocab_tree_training,
                                        args.scenes, args.num_visual_words)
        print(f"vocabulary tree: {tree_info['num_visual_words']} words trained on "
              f"{', '.join(tree_info['scenes'])} ({tree_info['num_images']} images, "
              f"{tree_info['num_descriptors']} descriptors) in {tree_info['seconds']:.0f} s "
              "(not counted in matching)", flush=True)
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
        database, seconds, peak, _ = match_copy(method, features, folder, options, tree)
        _, inliers = cmdb.read_verified_matches(database)
        cross = count_cross_scene_pairs(map_image_ids_to_names(database), inliers)
        print(f"{method}: matching {seconds:.1f} s (peak {peak:.0f} MiB), {len(inliers)} "
              f"verified pairs of which {cross} join two scenes", flush=True)
        for mapper in args.mappers:
            models, seconds_mapping, peak_mapping = map_copy(
                database, args.work_dir / "images", folder / f"sparse_{mapper}", mapper)
            scores = score_collection(list(models.values()), truths)
            row = {"method": method, "mapper": mapper, "seconds_matching": seconds,
                   "peak_mib": peak, "seconds_mapping": seconds_mapping,
                   "peak_mib_mapping": peak_mapping,
                   "seconds_end_to_end": seconds + seconds_mapping,
                   "verified_pairs": len(inliers), "cross_scene_verified_pairs": cross,
                   "models": len(models), **scores}
            rows.append(row)
            print(f"  {mapper} mapping {seconds_mapping:.1f} s, end to end "
                  f"{row['seconds_end_to_end']:.1f} s, {scores['mixed_models']} models mix "
                  "scenes", flush=True)
            for name, s in scores["scenes"].items():
                ref = alone.get((name, method))
                note = (f" (alone: {ref['registered']} registered, AUC@5 {ref['auc']['5']:.1f})"
                        if ref else "")
                print(f"    {name}: {s['registered']}/{s['num_images']} registered, AUC@5 "
                      f"{s['auc'][5]:.1f}{note}", flush=True)
    table = markdown_table(rows)
    print(table)
    if args.output:
        results = {"rows": rows, "first_runs": first_runs, "vocab_tree": tree_info,
                   "vocab_tree_path": str(tree) if tree else None}
        args.output.write_text(json.dumps(results, indent=2, default=str))
    if args.markdown:
        args.markdown.write_text(table)
    return 0


def markdown_table(rows: list[dict]) -> str:
    """One line per matcher and mapper: times, the end-to-end ratio to exhaustive +
    incremental and to vocabtree50 + incremental (where they ran), and per scene the images
    registered / AUC@5."""
    base = {(r["method"], r["mapper"]): r["seconds_end_to_end"] for r in rows}
    references = [key for key in (("exhaustive", "incremental"), ("vocabtree50", "incremental"))
                  if key in base]
    scenes = list(rows[0]["scenes"]) if rows else []
    header = (["matcher", "mapper", "matching s", "mapping s", "end to end s"]
              + [f"/ {m} + {p}" for m, p in references]
              + ["cross-scene pairs", "mixed models"] + [f"{s} reg. / AUC@5" for s in scenes])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = [r["method"], r["mapper"], f"{r['seconds_matching']:.1f}",
                 f"{r['seconds_mapping']:.1f}", f"{r['seconds_end_to_end']:.1f}"]
        cells += [f"{r['seconds_end_to_end'] / base[key]:.2f}x" for key in references]
        cells += [str(r["cross_scene_verified_pairs"]), str(r["mixed_models"])]
        cells += [f"{r['scenes'][s]['registered']}/{r['scenes'][s]['num_images']} / "
                  f"{r['scenes'][s]['auc'][5]:.1f}" for s in scenes]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
