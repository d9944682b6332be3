#!/usr/bin/env python
"""Accuracy of the tracks a method writes, without verification or mapping (fast sweeps).

Reads a features database (e.g. the benchmark's cache), runs ``match_features`` with the given
options and scores the tracks against the scene's ground truth: correct-track ratio (Eq. 9,
3 px), pairwise matches and correct matches, track lengths. For option sweeps, the full
benchmark (scripts/benchmark.py) measures registration and AUC.

    python scripts/track_accuracy.py --database cache/templeSparseRing/features.db \\
        --ground_truth ../shared/datasets/templeSparseRing/gt_colmap --method game \\
        --option Game.max_effective_distance=0.7
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import pycolmap

from colmap_multimatch.cli import options_from_dict
from colmap_multimatch.database import read_feature_set
from colmap_multimatch.evaluate import measure_track_accuracy
from colmap_multimatch.matcher import match_features


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--database", required=True, help="COLMAP database with features")
    parser.add_argument("--ground_truth", required=True, help="COLMAP model of the cameras")
    parser.add_argument("--method", default="game", choices=["quickmatch", "game"])
    parser.add_argument("--option", action="append", default=[],
                        help="matcher option as Section.name=value, e.g. Game.sigma_a=0.6")
    args = parser.parse_args(argv)
    options = options_from_dict(args.method, dict(item.split("=", 1) for item in args.option))
    options.progress = False
    features = read_feature_set(args.database)
    ground_truth = pycolmap.Reconstruction(args.ground_truth)
    start = time.perf_counter()
    labels = match_features(features, options)
    seconds = time.perf_counter() - start
    result = measure_track_accuracy(labels, features.image_index, features.keypoints[:, :2],
                                    features.image_names, ground_truth)
    lengths = np.bincount(labels[labels >= 0])
    lengths = lengths[lengths > 0]
    print(json.dumps({
        "method": args.method, "options": args.option, "seconds": round(seconds, 2),
        "tracks": result.num_tracks, "correct_track_ratio": round(result.correct_track_ratio, 4),
        "matches": result.num_matches, "correct_matches": result.num_correct_matches,
        "mean_track_length": round(float(lengths.mean()), 3) if lengths.size else 0.0,
        "tracks_of_3_or_more": int((lengths >= 3).sum())}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
