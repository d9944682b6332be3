#!/usr/bin/env python
"""Train COLMAP's vocabulary tree on the SIFT features of some databases (the vocab-tree baseline).

    python scripts/build_vocab_tree.py DB [DB ...] --output TREE [--num_visual_words 4096]
        [--max_descriptors_per_image -1] [--seed 0]

Train on other images than the ones the tree will match, as a tree a user downloads would
be. The tree is what ``pycolmap.match_vocabtree`` takes as ``VocabTreePairingOptions.
vocab_tree_path`` (``colmap vocab_tree_matcher --VocabTreeMatching.vocab_tree_path TREE``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from colmap_multimatch.vocab_tree import build_vocab_tree


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("databases", type=Path, nargs="+", help="SIFT features databases")
    parser.add_argument("--output", type=Path, required=True, help="the tree file to write")
    parser.add_argument("--num_visual_words", type=int, default=4096)
    parser.add_argument("--max_descriptors_per_image", type=int, default=-1,
                        help="a seeded sample of each image's descriptors (-1: all)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        summary = build_vocab_tree(args.databases, args.output,
                                   num_visual_words=args.num_visual_words,
                                   max_descriptors_per_image=args.max_descriptors_per_image,
                                   seed=args.seed)
    except (ValueError, FileNotFoundError) as error:
        print(f"build_vocab_tree: error: {error}", file=sys.stderr)
        return 1
    print(summary.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
