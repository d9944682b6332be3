#!/usr/bin/env python
"""Stand-ins for scenes the defaults were not tuned on: subsets of the shared scenes' images.

    python scripts/heldout_scenes.py --datasets ../shared/datasets --output heldout
    python scripts/benchmark.py --datasets heldout --scenes $(ls heldout) --cache_dir heldout_cache

The defaults were chosen on the five shared scenes as they are. Taking every second or third
image of a scene widens its baselines and thins its view graph; taking a contiguous part of
a ring leaves an open arc; fewer images leave fewer views per point. Each variant is a folder
in the shared layout (``images/``, ``gt_colmap/``) that ``scripts/benchmark.py`` takes as it
takes the shared scenes: its images are symbolic links into the datasets folder (the data is
never copied) and its ground truth is the scene's own, cut to the images kept.
"""

import argparse
import sys
from pathlib import Path

# name: (scene, which of its images in name order)
VARIANTS = {
    "scan37-every2": ("scan37", slice(None, None, 2)),  # 25 views, twice the baseline
    "scan37-every3": ("scan37", slice(None, None, 3)),  # 17 views
    "scan37-first24": ("scan37", slice(0, 24)),  # an open part of the capture
    "fountain-P11-every2": ("fountain-P11", slice(None, None, 2)),  # 6 views of a facade
    "Herz-Jesus-P8-first5": ("Herz-Jesus-P8", slice(0, 5)),
    "templeSparseRing-every2": ("templeSparseRing", slice(None, None, 2)),  # 8 views, 45 deg
}


def _records(lines: list[str]) -> list[list[str]]:
    """images.txt's records: two lines each (the pose line, then the points line)."""
    body = [line for line in lines if not line.startswith("#")]
    return [body[i:i + 2] for i in range(0, len(body), 2)]


def make_variant(scene_dir: Path, keep: slice, out: Path) -> int:
    """Write one variant to ``out``; the number of images kept."""
    names = sorted(p.name for p in (scene_dir / "images").iterdir() if p.is_file())
    kept = set(names[keep])
    if out.exists():
        raise SystemExit(f"{out} exists: remove it or choose another --output")
    (out / "images").mkdir(parents=True)
    (out / "gt_colmap").mkdir()
    for name in sorted(kept):
        (out / "images" / name).symlink_to((scene_dir / "images" / name).resolve())
    gt = scene_dir / "gt_colmap"
    lines = (gt / "images.txt").read_text().splitlines()
    header = [line for line in lines if line.startswith("#")]
    records = [r for r in _records(lines) if r[0].split()[9] in kept]
    if len(records) != len(kept):
        raise SystemExit(f"{gt}: {len(kept)} images kept but {len(records)} poses found")
    cameras = {r[0].split()[8] for r in records}
    (out / "gt_colmap" / "images.txt").write_text(
        "\n".join(header + [line for r in records for line in r]) + "\n")
    (out / "gt_colmap" / "cameras.txt").write_text("\n".join(
        line for line in (gt / "cameras.txt").read_text().splitlines()
        if line.startswith("#") or line.split()[0] in cameras) + "\n")
    (out / "gt_colmap" / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n")
    return len(kept)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2]
                        / "shared" / "datasets")
    parser.add_argument("--output", type=Path, default=Path("heldout"))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args(argv)
    if not args.datasets.is_dir():
        print(f"datasets folder {args.datasets} not found: nothing to make", file=sys.stderr)
        return 0
    for name in args.variants:
        scene, keep = VARIANTS[name]
        if not (args.datasets / scene).is_dir():
            print(f"{scene} not in {args.datasets}: {name} skipped", file=sys.stderr)
            continue
        count = make_variant(args.datasets / scene, keep, args.output / name)
        print(f"{name}: {count} images of {scene}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
