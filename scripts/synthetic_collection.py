#!/usr/bin/env python
"""Write a synthetic COLMAP collection with exact ground truth (colmap_multimatch.synthetic).

    python scripts/synthetic_collection.py --database_path synth/database.db --num_images 1000 \
        [--features_per_image 8000] [--images_per_scene 50] [--seed 0]

Beside the database: gt_colmap/ (every image's pose) and ground_truth.npz (the 3D point of
every keypoint). Cameras follow one trajectory per scene along a wall with relief, so each 3D
point is seen by about --views_per_point neighboring images; descriptors are SIFT-like uint8
with view-to-view noise, plus repeated-structure distractors and unmatched clutter.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from colmap_multimatch.synthetic import synthesize_collection


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--database_path", type=Path, required=True)
    parser.add_argument("--num_images", type=int, required=True)
    parser.add_argument("--features_per_image", type=int, default=8000)
    parser.add_argument("--images_per_scene", type=int, default=50)
    parser.add_argument("--views_per_point", type=float, default=6.0)
    parser.add_argument("--descriptor_noise", type=float, default=0.25)
    parser.add_argument("--repeated_share", type=float, default=0.1)
    parser.add_argument("--repeated_spacing", type=float, default=None,
                        help="repeated points stand 1 to 3 times this far along the wall from "
                             "the point they copy (windows along a facade); default anywhere")
    parser.add_argument("--clutter_share", type=float, default=0.15)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        collection = synthesize_collection(
            args.database_path, num_images=args.num_images,
            features_per_image=args.features_per_image, images_per_scene=args.images_per_scene,
            views_per_point=args.views_per_point, descriptor_noise=args.descriptor_noise,
            repeated_share=args.repeated_share, repeated_spacing=args.repeated_spacing,
            clutter_share=args.clutter_share,
            seed=args.seed, progress=True)
    except (ValueError, FileExistsError) as error:
        print(f"synthetic_collection: error: {error}", file=sys.stderr)
        return 1
    print(f"{collection.num_images} images in {collection.num_scenes} scenes, "
          f"{collection.num_features} features, {collection.num_points3D} 3D points, "
          f"written in {time.perf_counter() - start:.1f} s to {collection.database_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
