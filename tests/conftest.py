"""Fixtures shared by the test modules.

The heavy ones (SIFT extraction of the bundled sample scene) are session-scoped so that they
run once per test session; tests copy what they modify into their own ``tmp_path``.
"""

from __future__ import annotations

import os
from pathlib import Path

import colmap_multimatch.compare  # noqa: F401, I001  (loads open3d before pycolmap)
import pycolmap
import pytest
from hypothesis import settings

from _helpers import HYPOTHESIS_SEED, SAMPLE_SCENE, copy_database, make_synthetic_database

pycolmap.logging.minloglevel = 2  # COLMAP's INFO chatter off

# Property-based tests: a small fixed budget in CI, many cases with HYPOTHESIS_PROFILE=long;
# no example database is kept (nothing left in the checkout).
settings.register_profile("ci", max_examples=12, deadline=None, database=None)
settings.register_profile("long", max_examples=300, deadline=None, database=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_report_header(config):
    return (f"hypothesis: profile {settings._current_profile}, "
            f"{settings().max_examples} cases per property, seed {HYPOTHESIS_SEED}")


@pytest.fixture(scope="session")
def box_scene() -> Path:
    if not (SAMPLE_SCENE / "images").is_dir():
        pytest.fail(f"the bundled sample scene is missing: {SAMPLE_SCENE}")
    return SAMPLE_SCENE


@pytest.fixture(scope="session")
def box_features_db(box_scene, tmp_path_factory) -> Path:
    """SIFT features of the sample scene (extracted once per session), no matches."""
    from colmap_multimatch.reconstruct import extract_features

    path = tmp_path_factory.mktemp("box_features") / "database.db"
    extract_features(box_scene / "images", path, progress=False, num_threads=2)
    return path


@pytest.fixture
def box_db(box_features_db, tmp_path) -> Path:
    """A private copy of the sample scene's feature database."""
    return copy_database(box_features_db, tmp_path / "database.db")


@pytest.fixture
def synthetic(tmp_path):
    """A small synthetic database with exact ground truth and no matches."""
    return make_synthetic_database(tmp_path / "synthetic.db")
