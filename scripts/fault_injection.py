#!/usr/bin/env python
"""Kill colmap-multimatch at random moments and check that nothing is lost.

On the bundled sample scene, each round starts one command as a user would (``python -m
colmap_multimatch matcher`` on a copy of a features database, or ``reconstruct --redo`` on a
workspace that is empty or holds a previous model), waits until the command's log reaches
the round's stage (start-up, read, the pipeline's build_neighbor_graph, make_tracks and
complete_tracks, write, verification, commit; extraction, mapping, swap), then a random
delay more, sends SIGKILL, SIGTERM or SIGINT, and checks:

- ``PRAGMA integrity_check`` is ok;
- the database is byte-identical to before, or completely matched (as many matches and
  two-view geometries as an uninterrupted run with the same seed);
- for reconstruct, ``sparse/`` holds either the previous model or a complete new one;
- a rerun succeeds, and after it no staged or temporary file is left.

Each round's database and workspace lie in a folder whose name holds ``#``, ``%`` and
non-ASCII characters (``ROUND``), which a hand-built SQLite URI would misread.

    python scripts/fault_injection.py --kills 36            # the full suite (README)
    python scripts/fault_injection.py --kills 6 --seed 1    # the short form CI runs

Exit status 0 when every check of every round holds; the counts per stage and signal are
printed (and written as JSON with --output).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

from colmap_multimatch.database import sqlite_uri

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "sample_scenes" / "box"
SIGNALS = [signal.SIGKILL, signal.SIGTERM, signal.SIGINT]
STAGES = {"matcher": ["start-up", "read", "build_neighbor_graph", "make_tracks",
                      "complete_tracks", "write", "verification", "commit"],
          "reconstruct": ["start-up", "extraction", "make_tracks", "verification", "mapping",
                          "swap"]}
#: The folder of each round: characters that SQLite URIs give a meaning to.
ROUND = "round #1 %41 ü"


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def db_state(path: Path) -> tuple[str, int, int]:
    connection = sqlite3.connect(sqlite_uri(path, mode="ro"), uri=True)
    try:
        check = connection.execute("PRAGMA integrity_check").fetchone()[0]
        matches = connection.execute("SELECT COUNT(*) FROM matches").fetchone()[0]
        geometries = connection.execute("SELECT COUNT(*) FROM two_view_geometries").fetchone()[0]
    finally:
        connection.close()
    return check, matches, geometries


def leftovers(folder: Path) -> list[str]:
    """Files a run may leave: ours (.multimatch*, .previous, staged) and SQLite's."""
    found = []
    for path in folder.rglob("*"):
        name = path.name
        if (".multimatch" in name or name.endswith((".previous", ".tmp", "-wal", "-shm",
                                                    "-journal"))):
            found.append(str(path.relative_to(folder)))
    return sorted(found)


def command(kind: str, target: Path) -> list[str]:
    base = [sys.executable, "-m", "colmap_multimatch", "--log_level", "info"]
    if kind == "matcher":
        return base + ["matcher", "--database_path", str(target), "--no_progress",
                       "--overwrite", "1"]
    return base + ["reconstruct", "--image_path", str(SCENE / "images"), "--workspace_path",
                   str(target), "--no_progress", "--redo"]


def run(argv: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def last_stage(stderr: str) -> str:
    stages = re.findall(r"stage: (\w+)", stderr)
    return stages[-1] if stages else "start-up"


def prepare(work: Path) -> dict:
    """A features database, a reference matched copy and a reference workspace."""
    import pycolmap

    from colmap_multimatch.reconstruct import extract_features

    pycolmap.logging.minloglevel = 2

    features = work / "features.db"
    extract_features(SCENE / "images", features, progress=False)
    reference = work / "reference.db"
    shutil.copyfile(features, reference)
    start = time.perf_counter()
    done = run(command("matcher", reference))
    seconds_matcher = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"the uninterrupted matcher failed:\n{done.stderr[-2000:]}")
    workspace = work / "reference_workspace"
    start = time.perf_counter()
    done = run(command("reconstruct", workspace))
    seconds_reconstruct = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"the uninterrupted reconstruct failed:\n{done.stderr[-2000:]}")
    return {"features": features, "matched": db_state(reference)[1:],
            "workspace_matched": db_state(workspace / "database.db")[1:],
            "seconds": {"matcher": seconds_matcher, "reconstruct": seconds_reconstruct},
            "workspace": workspace}


def one_round(kind: str, target_stage: str, signum: int, delay: float, work: Path, ref: dict,
              previous_model: bool) -> dict:
    failures = []
    if kind == "matcher":
        target = work / ROUND / "scene #1 %41.db"
        target.parent.mkdir(parents=True)
        shutil.copyfile(ref["features"], target)
        before = sha256(target)
    else:
        target = work / ROUND / "workspace"
        if previous_model:
            shutil.copytree(ref["workspace"], target)
            old_points = (target / "sparse" / "0" / "points3D.bin").read_bytes()
        else:
            target.mkdir(parents=True)
    child = subprocess.Popen(command(kind, target), stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines: list[str] = []
    reached = threading.Event()

    def read() -> None:
        for line in child.stderr:
            lines.append(line)
            if target_stage != "start-up" and f"stage: {target_stage}" in line:
                reached.set()
        reached.set()  # the process ended first

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if target_stage != "start-up":
        reached.wait(timeout=300)
    time.sleep(delay)
    child.send_signal(signum)
    try:
        child.wait(timeout=300)
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()
        failures.append("did not exit within 300 s of the signal")
    reader.join(timeout=10)
    stderr = "".join(lines)
    stage = last_stage(stderr)
    finished = child.returncode == 0
    expected = {signal.SIGKILL: -9, signal.SIGTERM: 143, signal.SIGINT: 130}[signum]
    # After "stage: done" the interpreter may be exiting, with the default handlers back;
    # before it has printed anything it may not have installed ours yet (Python's own
    # start-up): the default action, which a shell reports as 128 + the signal too.
    default_action = stage == "done" or (stage == "start-up" and not stderr.strip())
    allowed = {expected, -int(signum)} if default_action else {expected}
    if not finished and child.returncode not in allowed:
        last = stderr.strip().splitlines()[-1:] or ["(nothing on stderr)"]
        failures.append(f"exit status {child.returncode}, expected {expected} or 0; "
                        f"its last line: {last[0][-300:]}")
    if not finished and signum != signal.SIGKILL and "Traceback" in stderr:
        failures.append("a traceback on the interrupt")

    database = target if kind == "matcher" else target / "database.db"
    outcome = "unchanged"
    if database.exists():
        check, matches, geometries = db_state(database)
        if check != "ok":
            failures.append(f"integrity_check: {check}")
        if kind == "matcher" and sha256(database) != before:
            if (matches, geometries) == tuple(ref["matched"]):
                outcome = "completely matched"
            else:
                failures.append(f"changed but not completely matched: {matches} pairs, "
                                f"{geometries} geometries (expected {ref['matched']})")
                outcome = "damaged"
        elif kind == "reconstruct" and matches != geometries:
            # reconstruct --redo extracts again (SIFT's threads may change a few features, so
            # the pair count can differ by one from the reference): complete means every
            # matched pair has its two-view geometry, as the one write-back transaction makes.
            failures.append(f"workspace database half-matched: {matches} matched pairs, "
                            f"{geometries} two-view geometries")
    if kind == "reconstruct":
        sparse = target / "sparse"
        if sparse.exists():
            points = sparse / "0" / "points3D.bin"
            if not points.exists():
                failures.append("sparse/ without a complete model")
            elif previous_model and points.read_bytes() == old_points:
                outcome = "previous model kept"
            else:
                outcome = "new model"
        elif previous_model:
            failures.append("the previous model was lost")
        else:
            outcome = "no model yet"
    rerun = run(command(kind, target))
    if rerun.returncode != 0:
        failures.append(f"rerun failed: {rerun.stderr.strip().splitlines()[-1:]}")
    left = leftovers(target.parent)
    if left:
        failures.append(f"left after the rerun: {left}")
    shutil.rmtree(work / ROUND)
    return {"command": kind, "signal": signal.Signals(signum).name, "delay": round(delay, 2),
            "target": target_stage, "stage": stage, "finished_before_signal": finished,
            "outcome": outcome,
            "previous_model": previous_model, "failures": failures}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--kills", type=int, default=36)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work_dir", type=Path, default=None,
                        help="where the throwaway folder is made (default: the system's "
                             "temporary folder; made if missing)")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.work_dir is not None:
        args.work_dir.mkdir(parents=True, exist_ok=True)
    if args.output is not None:  # before the run, not after it
        args.output.parent.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="fault-injection-", dir=args.work_dir) as folder:
        work = Path(folder)
        ref = prepare(work)
        print(f"uninterrupted: matcher {ref['seconds']['matcher']:.1f} s, reconstruct "
              f"{ref['seconds']['reconstruct']:.1f} s; {ref['matched'][0]} matched pairs")
        rounds = []
        order = {kind: [] for kind in STAGES}  # each stage once per cycle, in random order
        for k in range(args.kills):
            kind = "matcher" if k % 2 == 0 else "reconstruct"
            if not order[kind]:
                order[kind] = rng.sample(STAGES[kind], len(STAGES[kind]))
            target_stage = order[kind].pop()
            signum = SIGNALS[(k // 2) % len(SIGNALS)]
            delay = rng.uniform(0.0, 0.6 if target_stage == "start-up" else 0.3)
            result = one_round(kind, target_stage, signum, delay, work, ref,
                               previous_model=(k // 2) % 2 == 1)
            rounds.append(result)
            mark = "FAIL " + "; ".join(result["failures"]) if result["failures"] else "ok"
            print(f"{k + 1:3d} {kind:11s} {result['signal']:7s} {delay:4.2f} s after "
                  f"{target_stage:12s} [last logged: {result['stage']}] -> "
                  f"{result['outcome']}: {mark}", flush=True)
    counts = Counter((r["stage"], r["signal"]) for r in rounds)
    print("\nkills per stage and signal:")
    for (stage, name), n in sorted(counts.items()):
        print(f"  {stage:13s} {name:7s} {n}")
    failed = [r for r in rounds if r["failures"]]
    print(f"\n{len(rounds)} kills, {len(failed)} with a failed check")
    if args.output:
        args.output.write_text(json.dumps({"rounds": rounds, "reference": {
            "seconds": ref["seconds"], "matched": ref["matched"]}}, indent=2))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
