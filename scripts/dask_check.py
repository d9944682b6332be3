#!/usr/bin/env python
"""The matcher on Dask against the matcher in one process: same matches, and the time.

For each database (the shared scenes' cached features, or any COLMAP database given), the
default matcher runs as a user runs it (a child process, whole wall time) three ways: in
this process's way (no Dask), on a local Dask cluster of 1 worker process, and of 2. The
written matches and two-view geometries are compared byte for byte (SHA-256 over the rows);
the scheduler overhead is the 1-worker time minus the in-process time (cluster start,
sending the partitions, collecting the results).

    python scripts/dask_check.py --datasets ../shared/datasets --cache_dir cache \
        [--database DB ...] [--repeats 2] [--runs in-process "dask 2 workers"] --output dask.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

from colmap_multimatch.benchmarking import (
    SCENES,
    build_matcher_command,
    extract,
    parse_output_file,
    time_process,
)
from colmap_multimatch.benchmarking import digest_matches as digest

RUNS = {"in-process": {}, "dask 1 worker": {"Dask.num_workers": 1},
        "dask 2 workers": {"Dask.num_workers": 2}}


def check(name: str, features: Path, work: Path, repeats: int, runs=tuple(RUNS)) -> dict:
    row: dict = {"scene": name}
    for run in runs:
        options = RUNS[run]
        seconds = []
        for _ in range(repeats):
            database = work / f"{name}.db"
            shutil.copy(features, database)
            wall, _, _ = time_process(build_matcher_command("quickmatch", database, options))
            seconds.append(wall)
        row[run] = {"seconds": statistics.median(seconds), "digest": digest(database)}
        print(f"  {name}: {run} {row[run]['seconds']:.2f} s", flush=True)
    row["same_matches"] = len({row[run]["digest"] for run in runs}) == 1
    seconds = {run: row[run]["seconds"] for run in runs}
    if {"in-process", "dask 1 worker"} <= seconds.keys():
        row["overhead_s"] = seconds["dask 1 worker"] - seconds["in-process"]
    if {"dask 1 worker", "dask 2 workers"} <= seconds.keys():
        row["speedup_2_vs_1"] = seconds["dask 1 worker"] / seconds["dask 2 workers"]
    return row


def _cell(row: dict, key: str, form: str) -> str:
    value = row.get(key)
    if isinstance(value, dict):
        value = value["seconds"]
    return "-" if value is None else format(value, form)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--datasets", type=Path, help="../shared/datasets (skipped if absent)")
    parser.add_argument("--cache_dir", type=Path, default=Path("cache"))
    parser.add_argument("--database", type=Path, action="append", default=[],
                        help="a COLMAP database with features (repeatable)")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--runs", nargs="+", choices=list(RUNS), default=list(RUNS),
                        help="which of the runs (at least two to compare; default all)")
    parser.add_argument("--output", type=parse_output_file)
    args = parser.parse_args(argv)
    inputs = []
    if args.datasets and args.datasets.is_dir():
        inputs += [(scene, extract(args.datasets / scene, args.cache_dir))
                   for scene in SCENES if (args.datasets / scene).is_dir()]
    inputs += [(path.parent.name or path.stem, path) for path in args.database]
    if not inputs:
        print("nothing to check: no --datasets folder and no --database", file=sys.stderr)
        return 0
    rows = []
    with tempfile.TemporaryDirectory(prefix="dask-check-") as work:
        for name, features in inputs:
            rows.append(check(name, features, Path(work), args.repeats, tuple(args.runs)))
    print("| database | in-process s | Dask 1 worker s | Dask 2 workers s | overhead s | "
          "2 vs 1 workers (x) | same matches |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['scene']} | {_cell(row, 'in-process', '.2f')} | "
              f"{_cell(row, 'dask 1 worker', '.2f')} | {_cell(row, 'dask 2 workers', '.2f')} | "
              f"{_cell(row, 'overhead_s', '+.2f')} | {_cell(row, 'speedup_2_vs_1', '.2f')} | "
              f"{'yes' if row['same_matches'] else 'NO'} |")
    if args.output:
        args.output.write_text(json.dumps(rows, indent=2))
    return 0 if all(row["same_matches"] for row in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
