"""Shared test fixtures: paths to the repository and to the read-only ``../shared`` material."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REAL_AV2_LOG = SHARED / "data" / "av2" / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
LILJA_AV2 = SHARED / "data" / "splits" / "lilja_geo" / "argoverse2"
PAPER_RESULTS = SHARED / "paper" / "m3tr_results.yaml"

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def real_av2_log() -> Path:
    """The real Argoverse 2 log beside the project; tests using it skip where it is absent."""
    if not REAL_AV2_LOG.is_dir():
        pytest.skip(f"real AV2 log not available at {REAL_AV2_LOG} (../shared is absent)")
    return REAL_AV2_LOG


@pytest.fixture(scope="session")
def lilja_av2_dir() -> Path:
    """The published geographic AV2 split files; tests using them skip where absent."""
    if not LILJA_AV2.is_dir():
        pytest.skip(f"published AV2 geographic split not available at {LILJA_AV2}")
    return LILJA_AV2
