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


# --------------------------------------------------------------------------- synthetic world

SYNTH_TEST_CONFIG = dict(seed=7, scenes=2, samples_per_scene=8, objects_per_scene=40, version="v1.0-trainval",
                         workers=1)


@pytest.fixture(scope="session")
def synth_world(tmp_path_factory):
    """A small synthetic nuScenes world (``car1 synth``: 2 scenes x 8 samples, 40 objects per
    scene, seed 7; scene-5002 is the val split), built once per session. Returns an object
    with ``dataroot`` (Path), ``version`` (str) and ``config`` (SynthConfig)."""
    from types import SimpleNamespace

    from car1_data.synth import SynthConfig, generate_world

    config = SynthConfig(**SYNTH_TEST_CONFIG)
    root = generate_world(tmp_path_factory.mktemp("synth") / "world", config)
    return SimpleNamespace(dataroot=root, version=config.version, config=config)


@pytest.fixture(scope="session")
def synth_nusc(synth_world):
    """nuscenes-devkit's NuScenes over ``synth_world``."""
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=synth_world.version, dataroot=str(synth_world.dataroot), verbose=False)
