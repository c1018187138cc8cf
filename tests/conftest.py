"""Shared test fixtures: paths to the repository and to the real-data fixtures in ``tests/fixtures``
(a real Argoverse 2 log, the published geographic split; sources and licences in
``tests/fixtures/README.md``), the real log copied into the TbV layout, and the paper's
numbers in ``reports/paper``."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
REAL_AV2_ROOT = FIXTURES / "av2" / "sensor"
REAL_AV2_LOG = REAL_AV2_ROOT / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
LILJA_AV2 = FIXTURES / "splits" / "lilja_geo" / "argoverse2"
PAPER_RESULTS = REPO / "reports" / "paper" / "m3tr_results.yaml"
#: The id the real log gets in the TbV layout: TbV's form (32 letters or digits, season, year),
#: none of TbV's own logs.
TBV_FIXTURE_ID = "m3trFixture7fab23507eaf3b7ea39d6__Summer_2020"

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def real_av2_log() -> Path:
    """The real Argoverse 2 log of ``tests/fixtures`` (part of the repository: never skipped)."""
    assert REAL_AV2_LOG.is_dir(), f"real AV2 log fixture missing: {REAL_AV2_LOG}"
    return REAL_AV2_LOG


@pytest.fixture(scope="session")
def lilja_av2_dir() -> Path:
    """The published geographic AV2 split files of ``tests/fixtures``."""
    assert LILJA_AV2.is_dir(), f"published AV2 split fixture missing: {LILJA_AV2}"
    return LILJA_AV2


@pytest.fixture(scope="session")
def tbv_log(real_av2_log, tmp_path_factory) -> Path:
    """The real AV2 log copied into the TbV layout, ``{root}/{log_id}/`` under a TbV-style id:
    its map files renamed for that id, without the object annotations TbV does not have."""
    log_dir = tmp_path_factory.mktemp("tbv") / TBV_FIXTURE_ID
    shutil.copytree(real_av2_log, log_dir, ignore=shutil.ignore_patterns("annotations.feather"))
    for path in (log_dir / "map").iterdir():
        path.rename(path.with_name(path.name.replace(real_av2_log.name, TBV_FIXTURE_ID)))
    return log_dir
