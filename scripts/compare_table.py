#!/usr/bin/env python
"""One Markdown table from the report.json of several `colmap-multimatch compare` workspaces.

    python scripts/compare_table.py WORKSPACE [WORKSPACE ...] > table.md

Each row is a method on a scene (the workspace's folder name); the columns are those of
`compare`'s own report.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from colmap_multimatch.compare import CompareReport


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("workspaces", nargs="+", type=Path)
    args = parser.parse_args(argv)
    lines = CompareReport.table_header("scene / method")
    for workspace in args.workspaces:
        report = json.loads((workspace / "report.json").read_text())
        lines += CompareReport.table_rows(report["results"], report["methods"],
                                          prefix=f"{workspace.name} / ")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
