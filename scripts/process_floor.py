#!/usr/bin/env python
"""The matcher's process floor: what every `colmap-multimatch matcher` process pays before it
matches anything (the imports it needs and numba's first cached kernel), stage by stage.

    python scripts/process_floor.py            # one line of seconds per stage
    farm-bench ... -- python scripts/process_floor.py   # against a whole exhaustive run

The numba kernels must be cached already (run the matcher once): a first run compiles.
"""

import time

stamps = [("start", time.perf_counter())]


def stamp(name: str) -> None:
    stamps.append((name, time.perf_counter()))


import numpy as np  # noqa: E402

stamp("numpy")
import pycolmap  # noqa: E402, F401

stamp("pycolmap")
import numba  # noqa: E402, F401

stamp("numba")
import faiss  # noqa: E402, F401

stamp("faiss")
import scipy.sparse.csgraph  # noqa: E402, F401

stamp("scipy.sparse.csgraph")
import cv2  # noqa: E402, F401

stamp("cv2")
from colmap_multimatch import matcher  # noqa: E402, F401

stamp("colmap_multimatch.matcher")
from colmap_multimatch.union_find import find_root  # noqa: E402

find_root(np.arange(4, dtype=np.int64), 1)  # numba's registries, loaded by its first kernel
stamp("first cached kernel")
print(" ".join(f"{name} {t - stamps[i][1]:.3f}" for i, (name, t) in enumerate(stamps[1:])),
      f"total {stamps[-1][1] - stamps[0][1]:.3f}")
