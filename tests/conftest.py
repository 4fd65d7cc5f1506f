"""Shared fixtures. The real nuScenes slice lives outside the repository (CC BY-NC-SA)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

# nuscenes-devkit is a test tool (the independent reference), absent on the numpy-2 stack
HAS_DEVKIT = importlib.util.find_spec("nuscenes") is not None
NO_DEVKIT = ("nuscenes-devkit is not installed (the numpy-2 stack): this test compares car1 with it; "
             "the README environment (pip install -e '.[test]') runs it")
requires_devkit = pytest.mark.skipif(not HAS_DEVKIT, reason=NO_DEVKIT)

REAL_DATAROOT = (Path(__file__).resolve().parents[1] / ".." / "shared" / "nuscenes-real").resolve()
REAL_VERSION = "v1.0-mini"


@pytest.fixture(scope="session")
def real_dataroot() -> Path:
    if not (REAL_DATAROOT / REAL_VERSION).is_dir():
        pytest.skip(f"real nuScenes slice not found at {REAL_DATAROOT} (see ../shared/nuscenes-real/README.md)")
    return REAL_DATAROOT


@pytest.fixture(scope="session")
def real_nusc(real_dataroot):
    if not HAS_DEVKIT:
        pytest.skip(NO_DEVKIT)
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=REAL_VERSION, dataroot=str(real_dataroot), verbose=False)


@pytest.fixture
def one_thread():
    """One torch thread: CPU training is bit-reproducible here only then (with 2 threads two
    identical runs differ), so every exactness test of training pins it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def train_cache(real_dataroot, tmp_path_factory) -> Path:
    """A cache for training tests: train.zarr and val.zarr, 6 real samples each (the
    mini_val and val splits of the slice: two different scenes), 1 radar sweep."""
    import os

    from car1_data.store.prepare import PrepareOptions, prepare

    out = tmp_path_factory.mktemp("cache")
    for split in ("mini_val", "val"):
        prepare(PrepareOptions(dataroot=str(real_dataroot), version=REAL_VERSION, split=split, out=str(out),
                               radar_sweeps=1, limit=6, workers=1, progress=False))
    os.rename(out / "mini_val.zarr", out / "train.zarr")
    return out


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
    if not HAS_DEVKIT:
        pytest.skip(NO_DEVKIT)
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=synth_world.version, dataroot=str(synth_world.dataroot), verbose=False)
