#!/usr/bin/env python
"""Thin wrapper: `python scripts/reconstruct.py ARGS` is `colmap-multimatch reconstruct ARGS`."""

import sys

from colmap_multimatch.cli import main

if __name__ == "__main__":
    sys.exit(main(["reconstruct", *sys.argv[1:]]))
