#!/usr/bin/env python
"""Thin wrapper: `python scripts/compare.py ARGS` is `colmap-multimatch compare ARGS`."""

import sys

from colmap_multimatch.cli import main

if __name__ == "__main__":
    sys.exit(main(["compare", *sys.argv[1:]]))
