#!/usr/bin/env python
"""Benchmark colmap_multimatch against pycolmap.match_exhaustive on real scenes, in one run.

For every scene: SIFT features once (cached), then for each method its own copy of that
features database, matched by a child process exactly as a user runs it (``python -c
"pycolmap.match_exhaustive(db)"``, ``python -m colmap_multimatch matcher --database_path db``):
the wall time of that whole process from start to exit (imports, JIT loading, reading,
matching, writing, COLMAP's verification) and its peak memory; pairs written and verified,
raw precision of the written matches, conflicted tracks of the verified match graph; then
pycolmap.incremental_mapping and, against the scene's gt_colmap, relative-pose AUC. At the
end, the import times and which of issue 9's figures hold. With ``--repeats N`` every
matcher runs N times per scene, the methods in turn, and the times are medians (the ratios
paired run by run).

    python scripts/benchmark.py --datasets ../shared/datasets --scenes fountain-P11 Herz-Jesus-P8
        [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import pycolmap

from colmap_multimatch.benchmarking import (
    BENCHMARK_SCENES,
    build_scene_vocab_tree,
    compute_paired_ratio,
    extract,
    format_first_runs,
    is_baseline,
    map_copy,
    match_copy,
    parse_output_file,
    parse_stage_seconds,
    parse_vocabtree_num_images,
    time_process,
    warm_up,
)
from colmap_multimatch.evaluate import (
    compute_pose_auc,
    evaluate_matches,
    measure_relative_pose_errors,
)


def run_scene(methods: list[str], features: Path, work: Path, image_path: Path, ground_truth,
              options: dict, repeats: int = 1, vocab_tree: Path | None = None,
              mappers=("incremental",)) -> list[dict]:
    """Each method's row for one scene. The matchers run ``repeats`` times in turn (A B C A B
    C ...), each run on a fresh copy, so that a drift of the machine's speed falls on all of
    them alike; a row's times are the medians over its runs and its ratio to the first
    method the median of the ratios run by run (paired). The matches of the last run (the
    same every run: every matcher is seeded) are mapped by each of ``mappers`` (a timed child
    process each) and evaluated; the row's model figures are the first mapper's, and
    ``mapping`` holds every mapper's seconds, registered images, AUC@5 and matching +
    mapping end to end."""
    runs: dict[str, list[dict]] = {method: [] for method in methods}
    for _ in range(repeats):
        for method in methods:
            database, seconds, peak_mib, stdout = match_copy(method, features, work / method,
                                                             options, vocab_tree)
            stages = parse_stage_seconds(stdout)
            runs[method].append({"database": database, "seconds": seconds, "peak": peak_mib,
                                 "stages": stages,
                                 "verification_share": (stages["verification"] / seconds
                                                        if "verification" in stages
                                                        else None)})
    reference = [run["seconds"] for run in runs[methods[0]]]
    rows = []
    for method in methods:
        own = runs[method]
        # Everything but the time and memory: the same evaluation as `compare` (evaluate.py).
        seconds_matching = statistics.median(r["seconds"] for r in own)
        mapping = {}
        for mapper in mappers:
            models, seconds_mapping, _ = map_copy(own[-1]["database"], image_path,
                                                  work / method / f"sparse_{mapper}", mapper)
            if not mapping:
                # Everything but the time and memory: the same evaluation as `compare`.
                row, best = evaluate_matches(own[-1]["database"], image_path, None, ground_truth,
                                             models=(models, seconds_mapping))
            else:
                best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
            errors = measure_relative_pose_errors(best, ground_truth)
            mapping[mapper] = {"seconds": seconds_mapping,
                               "seconds_end_to_end": seconds_matching + seconds_mapping,
                               "registered": best.num_reg_images() if best else 0,
                               "auc5": compute_pose_auc(errors, (5,))[5]}
        row["mapping"] = mapping
        shares = [run["verification_share"] for run in own]
        stages = {name: statistics.median(run["stages"][name] for run in own)
                  for name in own[0]["stages"]}
        row.update(method=method, seconds_process=seconds_matching,
                   seconds_runs=[run["seconds"] for run in own],
                   seconds_verification=stages.get("verification"), stage_seconds=stages,
                   verification_share=(statistics.median(shares) if None not in shares
                                       else None),
                   time_ratio_to_first=compute_paired_ratio([run["seconds"] for run in own],
                                                            reference),
                   peak_memory_mib=max(run["peak"] for run in own))
        rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2]
                        / "shared" / "datasets")
    parser.add_argument("--scenes", nargs="+", default=BENCHMARK_SCENES)
    parser.add_argument("--methods", nargs="+",
                        default=["exhaustive", "quickmatch", "game"])
    parser.add_argument("--work_dir", type=Path, default=Path("benchmark_work"))
    parser.add_argument("--cache_dir", type=Path, default=None,
                        help="where features databases are kept between runs (default: work_dir)")
    parser.add_argument("--sift_peak_threshold", type=float, default=None,
                        help="SIFT peak threshold of the extraction (default pycolmap's, "
                             "0.0067; lower = more features); use its own --cache_dir")
    parser.add_argument("--option", action="append", default=[],
                        help="matcher option as Section.name=value, e.g. QuickMatch.rho_edge=0.8")
    parser.add_argument("--mappers", nargs="+", default=["incremental"],
                        choices=["incremental", "global"],
                        help="mappers run after every matcher (the table's model figures are "
                             "the first's)")
    parser.add_argument("--vocab_tree", type=Path, default=None,
                        help="the tree of the vocabtreeN methods (scripts/build_vocab_tree.py); "
                             "default: trained on --vocab_tree_training into the cache")
    parser.add_argument("--vocab_tree_training", nargs="+", default=["castle-P19"],
                        help="shared scenes the default tree is trained on (never benchmarked: "
                             "with vocabtreeN methods, leave them out of --scenes)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs of every matcher per scene, in turn; the table gives medians")
    parser.add_argument("--output", type=parse_output_file, default=None,
                        help="write results as JSON here")
    parser.add_argument("--markdown", type=parse_output_file, default=None,
                        help="write the results table as Markdown here (for the README)")
    args = parser.parse_args(argv)
    if not args.datasets.is_dir():
        print(f"datasets folder {args.datasets} not found: nothing to benchmark", file=sys.stderr)
        return 0
    pycolmap.logging.minloglevel = 2
    options = dict(item.split("=", 1) for item in args.option)
    results = []
    tree = args.vocab_tree
    if tree is None and any(parse_vocabtree_num_images(m) is not None for m in args.methods):
        tree, info = build_scene_vocab_tree(args.datasets, args.cache_dir or args.work_dir,
                                            args.vocab_tree_training, args.scenes,
                                            peak_threshold=args.sift_peak_threshold)
        print(f"vocabulary tree: {info['num_visual_words']} words trained on "
              f"{', '.join(info['scenes'])} ({info['num_images']} images, "
              f"{info['num_descriptors']} descriptors) in {info['seconds']:.0f} s "
              "(not counted in matching)", flush=True)
    first_runs = warm_up(extract(args.datasets / args.scenes[0], args.cache_dir or args.work_dir,
                                 args.sift_peak_threshold),
                         args.methods, args.work_dir, options, args.scenes[0])
    print(ROW.format(*COLUMNS))
    for scene in args.scenes:
        scene_dir = args.datasets / scene
        features = extract(scene_dir, args.cache_dir or args.work_dir, args.sift_peak_threshold)
        ground_truth = pycolmap.Reconstruction(str(scene_dir / "gt_colmap"))
        for row in run_scene(args.methods, features, args.work_dir / scene,
                             scene_dir / "images", ground_truth, options, args.repeats,
                             tree, args.mappers):
            row["scene"] = scene
            results.append(row)
            print(ROW.format(*cells(row)), flush=True)
    imports = import_seconds()
    print(f"import (median of 5 processes): pycolmap {imports['pycolmap']:.2f} s, "
          f"colmap_multimatch {imports['colmap_multimatch']:.2f} s, its matcher "
          f"{imports['matcher']:.2f} s")
    verdicts = criteria(results, imports)
    for line in verdicts:
        print(line)
    if args.output:
        args.output.write_text(json.dumps({"results": results, "imports": imports,
                                           "first_runs": first_runs, "criteria": verdicts},
                                          indent=2))
    if args.markdown:
        args.markdown.write_text(markdown_table(results, imports) + format_first_runs(first_runs))
    return 0


COLUMNS = ["scene", "method", "process s", "ratio", "verif %", "peak MiB", "pairs written",
           "verified", "matches written", "raw precision", "inlier matches", "conflicted",
           "registered", "AUC@5", "correct tracks written", "correct tracks verified"]
ROW = ("{:18s} {:10s} {:>9s} {:>5s} {:>7s} {:>8s} {:>13s} {:>8s} {:>15s} {:>13s} {:>14s} "
       "{:>10s} {:>10s} {:>6s} {:>22s} {:>23s}")


def cells(r: dict) -> list[str]:
    share = (f"{100 * r['verification_share']:.0f}"
             if r["verification_share"] is not None else "-")
    return [r["scene"], r["method"], f"{r['seconds_process']:.2f}",
            f"{r['time_ratio_to_first']:.2f}", share, f"{r['peak_memory_mib']:.0f}",
            str(r["pairs_written"]),
            f"{r['verified_pairs']} "
            f"({100 * r['verified_pairs'] / max(r['pairs_written'], 1):.0f}%)",
            str(r["matches_written"]), f"{r['raw_precision']:.3f}", str(r["inlier_matches"]),
            str(r["conflicted_tracks"]), f"{r['registered']}/{r['images']}",
            f"{r['auc']['5']:.1f}", f"{r['correct_track_ratio']:.3f}",
            f"{r['verified_correct_track_ratio']:.3f}"]


def import_seconds(runs: int = 5) -> dict[str, float]:
    """Median whole-process seconds of ``python -c "import X"``."""
    out = {}
    for name, statement in [("pycolmap", "import pycolmap"),
                            ("colmap_multimatch", "import colmap_multimatch"),
                            ("matcher", "from colmap_multimatch import match_database")]:
        times = sorted(time_process([sys.executable, "-c", statement])[0] for _ in range(runs))
        out[name] = times[runs // 2]
    return out


#: Issue 9's figures for the default: whole-process time limit (ratio to the exhaustive
#: matcher) per scene, 1.0 elsewhere; the game's time counts on fountain-P11 only.
TIME_LIMITS = {"fountain-P11": 0.5, "scan37": 0.5}
AUC_MARGIN = {"templeSparseRing": 20.0}


def criteria(results: list[dict], imports: dict[str, float]) -> list[str]:
    """One line per method and scene: which of the figures hold, against the exhaustive row."""
    lines = []
    by_scene: dict[str, dict[str, dict]] = {}
    for r in results:
        by_scene.setdefault(r["scene"], {})[r["method"]] = r
    for scene, rows in by_scene.items():
        reference = rows.get("exhaustive")
        if reference is None:
            continue
        for method, r in rows.items():
            if is_baseline(method):
                continue
            auc, ref_auc = r["auc"]["5"], reference["auc"]["5"]
            margin = AUC_MARGIN.get(scene, -0.5)
            ratio = compute_paired_ratio(r["seconds_runs"], reference["seconds_runs"])
            share = r["verification_share"] or 0.0
            verified = r["verified_pairs"] / max(r["pairs_written"], 1)
            checks = {
                "registered": r["registered"] >= reference["registered"],
                f"AUC@5 >= exhaustive{margin:+.1f}": auc >= ref_auc + margin,
                "raw precision": r["raw_precision"] >= reference["raw_precision"],
                "no conflicted track": r["conflicted_tracks"] == 0,
                ">= 80% of written pairs verify": verified >= 0.8,
            }
            if method == "game":  # the game's time: fountain-P11 only, <= 1.0x
                if scene == "fountain-P11":
                    checks["time <= 1.0x"] = ratio <= 1.0
            else:
                limit = TIME_LIMITS.get(scene, 1.0)
                checks[f"time <= {limit}x"] = ratio <= limit
                checks["verification <= 25%"] = share <= 0.25
            failed = [name for name, ok in checks.items() if not ok]
            lines.append(f"{scene} {method}: time {ratio:.2f}x, verification {100 * share:.0f}%, "
                         f"{100 * verified:.0f}% of pairs verify; "
                         + ("all hold" if not failed else "NOT: " + ", ".join(failed)))
    extra = imports["colmap_multimatch"] - imports["pycolmap"]
    lines.append(f"import colmap_multimatch - import pycolmap = {extra:+.2f} s "
                 f"({'holds' if extra <= 0.5 else 'NOT'} <= 0.5 s)")
    return lines


def markdown_table(results: list[dict], imports: dict[str, float]) -> str:
    header = ["scene", "method", "whole process s", "ratio to the first method",
              "verification %",
              "peak MiB", "pairs written", "verified pairs", "matches written",
              "raw precision", "inlier matches", "conflicted tracks", "registered", "AUC@5",
              "correct-track ratio (written)", "correct-track ratio (verified)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in results:
        lines.append("| " + " | ".join(cells(r)) + " |")
    lines.append("")
    if any(len(r.get("mapping", {})) > 1 or "vocabtree" in r["method"] for r in results):
        lines += mapping_lines(results) + [""]
    lines.append(f"Import, median of 5 processes: `import pycolmap` {imports['pycolmap']:.2f} s, "
                 f"`import colmap_multimatch` {imports['colmap_multimatch']:.2f} s, "
                 f"`from colmap_multimatch import match_database` {imports['matcher']:.2f} s.")
    return "\n".join(lines) + "\n"


def mapping_lines(results: list[dict]) -> list[str]:
    """Matching + mapping per scene, matcher and mapper (whole processes each), with the
    ratio to the exhaustive matcher + incremental mapping of the same scene."""
    lines = ["| scene | matcher | mapper | matching s | mapping s | end to end s | "
             "/ exhaustive + incremental | registered | AUC@5 |", "|" + "---|" * 9]
    base = {r["scene"]: r["mapping"]["incremental"]["seconds_end_to_end"] for r in results
            if r["method"] == "exhaustive" and "incremental" in r.get("mapping", {})}
    for r in results:
        for mapper, m in r.get("mapping", {}).items():
            ratio = (f"{m['seconds_end_to_end'] / base[r['scene']]:.2f}x"
                     if r["scene"] in base else "-")
            lines.append(f"| {r['scene']} | {r['method']} | {mapper} | "
                         f"{r['seconds_process']:.2f} | {m['seconds']:.2f} | "
                         f"{m['seconds_end_to_end']:.2f} | {ratio} | "
                         f"{m['registered']}/{r['images']} | {m['auc5']:.1f} |")
    return lines


if __name__ == "__main__":
    sys.exit(main())
