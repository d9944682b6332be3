#!/usr/bin/env python
"""How matching time grows with the number of images, on synthetic scenes.

pycolmap.synthesize_dataset writes a database of N images of one rigid scene (descriptors of
all views of a 3D point identical: noise is added here); every method matches it (no I/O in
the timed part, no verification) and the time is printed per method and image count.

    python scripts/scaling.py --num_images 10 20 30 40 50
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from colmap_multimatch import Method, MultiMatchOptions, match_features
from colmap_multimatch.database import read_feature_set


def synthetic_features(folder: Path, num_images: int, num_points: int, noise: float, seed: int):
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = num_images
    options.num_points3D = num_points
    options.num_points2D_without_point3D = num_points // 10
    path = folder / f"synthetic_{num_images}.db"
    database = pycolmap.Database.open(str(path))
    pycolmap.synthesize_dataset(options, database)
    database.close()
    features = read_feature_set(path)
    rng = np.random.default_rng(seed)
    noisy = features.descriptors + rng.normal(0, noise, features.descriptors.shape)
    noisy = np.clip(noisy, 0, None).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    object.__setattr__(features, "descriptors", noisy)
    return features


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--num_images", type=int, nargs="+", default=[10, 20, 30, 40, 50])
    parser.add_argument("--num_points", type=int, default=1000)
    parser.add_argument("--noise", type=float, default=0.05)
    parser.add_argument("--methods", nargs="+", default=["quickmatch", "game"])
    args = parser.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    print(f"{'images':>6s} {'features':>8s} " + " ".join(f"{m + ' s':>12s}" for m in args.methods))
    with tempfile.TemporaryDirectory() as folder:
        for n in args.num_images:
            features = synthetic_features(Path(folder), n, args.num_points, args.noise, seed=n)
            times = []
            for method in args.methods:
                options = MultiMatchOptions(method=Method(method), progress=False)
                start = time.perf_counter()
                match_features(features, options)
                times.append(time.perf_counter() - start)
            print(f"{n:6d} {features.num_features:8d} " + " ".join(f"{t:12.2f}" for t in times),
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
