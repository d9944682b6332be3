#!/usr/bin/env python
"""Add mode against a full run: images extracted into a matched database since, matched with
``--add_images``, beside the whole collection matched at once.

Each case: the collection's features; a copy without the new images, matched (the database a
user has, untimed); the new images brought back into it (their rows, as extracted since);
then, each a child process timed from start to exit as a user runs it, the full run (all
images on a fresh copy) and the add run. Reported: both times and their ratio, whether the
old pairs' rows are byte-identical, conflicted tracks over old and new matches, verified
pairs joining two scenes; then per case:

- ``mixed`` (the shared scenes as one collection, scripts/mixed_collection.py's, one camera
  per folder): the last --num_new images of --scene held out. Incremental mapping of the full
  run's database against mapping continued from the smaller database's model
  (``colmap-multimatch mapper --input_path``), both timed as child processes: the scene's
  registered images and AUC@5, and whether every image of the previous model stayed
  registered.
- ``synthetic`` (scripts/synthetic_collection.py; scenes of --images_per_scene images): the
  middle image of every scene held out, --synthetic_images in all. Ground truth: the image-pair
  recall over the new images' true pairs (15 shared points) and the precision of their
  verified matches, for the full and the add run.

    python scripts/add_images.py --datasets ../shared/datasets --work_dir add_work \
        [--cases mixed synthetic] [--synthetic_images 1020] [--reuse add.json] \
        --output add.json --markdown add.md
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import time
from pathlib import Path

import pycolmap

from colmap_multimatch import database as cmdb
from colmap_multimatch.benchmarking import (
    SCENES,
    build_mixed_collection,
    count_cross_scene_pairs,
    hold_out_images,
    map_copy,
    map_image_ids_to_names,
    match_copy,
    parse_output_file,
    restore_images,
    time_process,
    warm_up,
)
from colmap_multimatch.evaluate import measure_track_consistency, score_collection
from colmap_multimatch.synthetic import (
    load_point_ids,
    measure_match_precision_recall,
    measure_pair_recall,
    synthesize_collection,
)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2]
                        / "shared" / "datasets")
    parser.add_argument("--work_dir", type=Path, default=Path("add_work"))
    parser.add_argument("--cases", nargs="+", default=["mixed", "synthetic"],
                        choices=["mixed", "synthetic"])
    parser.add_argument("--scene", default="scan37", help="mixed: the scene that gains images")
    parser.add_argument("--num_new", type=int, default=10, help="mixed: images added")
    parser.add_argument("--synthetic_images", type=int, default=1020)
    parser.add_argument("--images_per_scene", type=int, default=51)
    parser.add_argument("--reuse", type=Path, default=None,
                        help="a previous run's --output JSON: its full runs (time and "
                             "database) and grown databases are reused where the work folder "
                             "still holds them; only the add runs (and mappings) run again")
    parser.add_argument("--output", type=parse_output_file, default=None)
    parser.add_argument("--markdown", type=parse_output_file, default=None)
    args = parser.parse_args(argv)
    args.previous = ({row["case"]: row for row in json.loads(args.reuse.read_text())["rows"]}
                     if args.reuse else {})
    pycolmap.logging.minloglevel = 2
    args.work_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    if "mixed" in args.cases:
        if args.datasets.is_dir():
            rows.append(run_mixed(args))
        else:
            print(f"datasets folder {args.datasets} not found: mixed case skipped",
                  file=sys.stderr)
    if "synthetic" in args.cases:
        rows.append(run_synthetic(args))
    table = markdown_table(rows)
    print(table)
    if args.output:
        args.output.write_text(json.dumps({"rows": rows}, indent=2, default=str))
    if args.markdown:
        args.markdown.write_text(table)
    return 0


def matcher_command(database: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "colmap_multimatch", "matcher", "--database_path",
            str(database), "--no_progress", *extra]


def read_rows(database: Path) -> dict[str, dict[int, tuple]]:
    """Every row of the matches and two_view_geometries tables, by pair id."""
    connection = sqlite3.connect(cmdb.sqlite_uri(database, mode="ro"), uri=True)
    try:
        return {table: {row[0]: row for row in connection.execute(f"SELECT * FROM {table}")}
                for table in ("matches", "two_view_geometries")}
    finally:
        connection.close()


def grow(features: Path, folder: Path, new: list[str]) -> tuple[Path, dict]:
    """The database a user has: ``features`` without ``new``, matched (untimed), then
    ``new`` extracted into it since; and its rows before the add run."""
    folder.mkdir(parents=True, exist_ok=True)
    base = folder / "matched.db"
    if base.exists():
        base.unlink()
    hold_out_images(features, base, new)
    time_process(matcher_command(base))
    grown = folder / "grown.db"
    grown.write_bytes(base.read_bytes())
    restore_images(grown, features, new)
    return grown, read_rows(grown)


def compare_runs(features: Path, work: Path, new: list[str], previous: dict | None = None
                 ) -> tuple[dict, Path, Path, Path]:
    """The full and the add run of one case, timed; the checks every case reports. With
    ``previous`` (the case's row of an earlier run) and its files in ``work``, its full run
    and grown database are reused."""
    full, grown = work / "full" / "database.db", work / "add" / "grown.db"
    if previous and full.exists() and grown.exists() and (work / "add" / "matched.db").exists():
        seconds_full, peak_full = previous["seconds_full"], previous["peak_mib_full"]
        before = read_rows(grown)
        print(f"full run and grown database reused ({seconds_full:.1f} s)", flush=True)
    else:
        previous = None
        full, seconds_full, peak_full, _ = match_copy("quickmatch", features, work / "full", {})
        grown, before = grow(features, work / "add", new)
    added = work / "add" / "database.db"
    added.write_bytes(grown.read_bytes())
    seconds_add, peak_add, _ = time_process(matcher_command(added, "--add_images"))
    after = read_rows(added)
    identical = all(after[t].get(pair) == row for t in before for pair, row in before[t].items())
    num_keypoints, _ = cmdb.read_verified_matches(added)
    consistency = measure_track_consistency(num_keypoints, cmdb.read_raw_matches(added))
    names = map_image_ids_to_names(added)
    _, inliers = cmdb.read_verified_matches(added)
    row = {"new_images": len(new), "seconds_full": seconds_full, "peak_mib_full": peak_full,
           "seconds_add": seconds_add, "peak_mib_add": peak_add,
           "time_ratio": seconds_add / seconds_full, "old_rows_identical": identical,
           "old_pairs": len(before["matches"]),
           "new_pairs": len(after["matches"]) - len(before["matches"]),
           "tracks": consistency.num_tracks,
           "conflicted_tracks": consistency.num_conflicted_tracks,
           "cross_scene_pairs": count_cross_scene_pairs(names, inliers),
           "full_run_reused": previous is not None}
    print(f"full run {seconds_full:.1f} s, add run {seconds_add:.1f} s "
          f"({row['time_ratio']:.3f}x); old rows identical: {identical}; "
          f"{row['conflicted_tracks']} conflicted of {row['tracks']} tracks", flush=True)
    return row, full, added, work / "add" / "matched.db"


def run_mixed(args) -> dict:
    features = build_mixed_collection(args.datasets, args.work_dir, SCENES)
    images = args.work_dir / "images"
    new = sorted(name for _, name in cmdb.read_image_ids_and_names(features)
                 if name.startswith(f"{args.scene}/"))[-args.num_new:]
    first = warm_up(features, ["quickmatch"], args.work_dir, {}, "the collection")
    row, full, added, matched = compare_runs(features, args.work_dir / "mixed", new,
                                             args.previous.get("mixed"))
    truths = {scene: pycolmap.Reconstruction(str(args.datasets / scene / "gt_colmap"))
              for scene in SCENES}
    models_full, seconds_map_full, _ = map_copy(full, images, full.parent / "sparse",
                                                "incremental")
    previous, _, _ = map_copy(matched, images, matched.parent / "sparse_before",
                              "incremental")
    continued = added.parent / "sparse"
    command = [sys.executable, "-m", "colmap_multimatch", "mapper", "--database_path",
               str(added), "--image_path", str(images), "--output_path", str(continued),
               "--input_path", str(matched.parent / "sparse_before"), "--mapper",
               "incremental", "--no_progress"]
    seconds_map_add, _, _ = time_process(command)
    models_add = {int(f.name): pycolmap.Reconstruction(str(f))
                  for f in sorted(continued.iterdir()) if f.name.isdigit()}
    held = set().union(*({m.images[i].name for i in m.reg_image_ids()}
                         for m in previous.values()))
    now = set().union(*({m.images[i].name for i in m.reg_image_ids()}
                        for m in models_add.values()))
    full_scores = score_collection(list(models_full.values()), truths)["scenes"][args.scene]
    add_scores = score_collection(list(models_add.values()), truths)["scenes"][args.scene]
    row.update({"case": "mixed", "first_run": first, "scene": args.scene,
                "seconds_mapping_full": seconds_map_full,
                "seconds_mapping_continued": seconds_map_add,
                "mapping_ratio": seconds_map_add / seconds_map_full,
                "old_images_still_registered": held <= now,
                "registered_full": full_scores["registered"],
                "registered_add": add_scores["registered"],
                "auc5_full": full_scores["auc"][5], "auc5_add": add_scores["auc"][5],
                "num_images": full_scores["num_images"]})
    print(f"mapping: full {seconds_map_full:.1f} s, continued {seconds_map_add:.1f} s; "
          f"{args.scene} registered {row['registered_full']} / {row['registered_add']}, "
          f"AUC@5 {row['auc5_full']:.1f} / {row['auc5_add']:.1f} (full / add)", flush=True)
    return row


def run_synthetic(args) -> dict:
    folder = args.work_dir / "synthetic"
    collection = folder / "collection" / "database.db"
    if not collection.exists():
        synthesize_collection(collection, num_images=args.synthetic_images,
                              images_per_scene=args.images_per_scene, seed=0)
    names = sorted(name for _, name in cmdb.read_image_ids_and_names(collection))
    scenes: dict[str, list[str]] = {}
    for name in names:
        scenes.setdefault(name.split("/", 1)[0], []).append(name)
    new = [members[len(members) // 2] for members in scenes.values()]
    row, full, added, _ = compare_runs(collection, folder, new, args.previous.get("synthetic"))
    point_ids = load_point_ids(collection.parent)
    ids = {name: i for i, name in cmdb.read_image_ids_and_names(collection)}
    new_ids = {ids[name] for name in new}
    row.update({"case": "synthetic", "num_images": len(names)})
    for key, database in (("full", full), ("add", added)):
        _, inliers = cmdb.read_verified_matches(database)
        of_new = {p: m for p, m in inliers.items() if set(p) & new_ids}
        precision, _, count = measure_match_precision_recall(point_ids, of_new)
        recall, true_pairs = measure_pair_recall(point_ids, of_new, images=new_ids)
        row.update({f"precision_{key}": precision, f"pair_recall_{key}": recall,
                    f"inliers_{key}": count, "true_new_pairs": true_pairs})
    print(f"synthetic: pair recall over the new images' pairs {row['pair_recall_full']:.3f} "
          f"(full) / {row['pair_recall_add']:.3f} (add), precision {row['precision_add']:.4f}",
          flush=True)
    return row


def markdown_table(rows: list[dict]) -> str:
    lines = ["| case | images (new) | full run s | add run s | ratio | old rows identical | "
             "conflicted tracks | quality, full / add |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["case"] == "mixed":
            quality = (f"{r['scene']} {r['registered_full']}/{r['registered_add']} of "
                       f"{r['num_images']} registered, AUC@5 {r['auc5_full']:.1f} / "
                       f"{r['auc5_add']:.1f}; mapping {r['seconds_mapping_full']:.1f} / "
                       f"{r['seconds_mapping_continued']:.1f} s "
                       f"({r['mapping_ratio']:.2f}x), old images kept: "
                       f"{r['old_images_still_registered']}")
        else:
            quality = (f"new pairs' recall {r['pair_recall_full']:.3f} / "
                       f"{r['pair_recall_add']:.3f} of {r['true_new_pairs']}, precision "
                       f"{r['precision_full']:.4f} / {r['precision_add']:.4f}")
        count = r.get("num_images", "")
        reused = " (reused)" if r.get("full_run_reused") else ""
        lines.append(f"| {r['case']} | {count} ({r['new_images']}) | {r['seconds_full']:.1f}"
                     f"{reused} | "
                     f"{r['seconds_add']:.1f} | {r['time_ratio']:.3f} | "
                     f"{r['old_rows_identical']} | {r['conflicted_tracks']} | {quality} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    start = time.perf_counter()
    status = main()
    print(f"done in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    sys.exit(status)
