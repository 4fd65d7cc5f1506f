"""Shared fixtures. The real nuScenes slice lives outside the repository (CC BY-NC-SA)."""
from __future__ import annotations

from pathlib import Path

import pytest

REAL_DATAROOT = (Path(__file__).resolve().parents[1] / ".." / "shared" / "nuscenes-real").resolve()
REAL_VERSION = "v1.0-mini"


@pytest.fixture(scope="session")
def real_dataroot() -> Path:
    if not (REAL_DATAROOT / REAL_VERSION).is_dir():
        pytest.skip(f"real nuScenes slice not found at {REAL_DATAROOT} (see ../shared/nuscenes-real/README.md)")
    return REAL_DATAROOT


@pytest.fixture(scope="session")
def real_nusc(real_dataroot):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=REAL_VERSION, dataroot=str(real_dataroot), verbose=False)
