"""Shared fixtures. The real nuScenes slice lives outside the repository (CC BY-NC-SA)."""
from __future__ import annotations

import importlib.util
import json
import os
from dataclasses import dataclass
from pathlib import Path

import pytest

# nuscenes-devkit is a test tool (the independent reference), absent on the numpy-2 stack
HAS_DEVKIT = importlib.util.find_spec("nuscenes") is not None
NO_DEVKIT = ("nuscenes-devkit is not installed (the numpy-2 stack): this test compares car1 with it; "
             "the README environment (pip install -e '.[test]') runs it")
requires_devkit = pytest.mark.skipif(not HAS_DEVKIT, reason=NO_DEVKIT)

# CAR1_NUSCENES_REAL=<dataroot> points the tests at another slice; a path that does not exist runs
# the suite as a fresh clone elsewhere would (no slice: only comparisons with real files skip)
REAL_DATAROOT = Path(os.environ.get("CAR1_NUSCENES_REAL")
                     or Path(__file__).resolve().parents[1] / ".." / "shared" / "nuscenes-real").resolve()
REAL_VERSION = "v1.0-mini"
NO_SLICE = (f"real nuScenes slice not found at {REAL_DATAROOT} (see ../shared/nuscenes-real/README.md; "
            "CAR1_NUSCENES_REAL names another)")


@pytest.fixture(scope="session")
def real_dataroot() -> Path:
    if not (REAL_DATAROOT / REAL_VERSION).is_dir():
        pytest.skip(f"{NO_SLICE}: this test is about the real slice itself")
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


# --------------------------------------------------------------------------- both sources


@dataclass(frozen=True)
class NuScenesSource:
    """A nuScenes dataroot the tests run on: ``real`` (the slice; its tests skip without it) or
    ``synth`` (``synth_world``: every machine has it)."""
    name: str
    dataroot: Path
    version: str
    split: str                         # a split that holds every scene, in this order:
    scenes: tuple[str, ...]
    samples_per_scene: tuple[int, ...]  # (facts: the slice's README; the synthetic world's config)
    last_scene_split: str              # a split that holds only scenes[-1]

    @property
    def annotations(self) -> int:
        """sample_annotation records, counted from the JSON file itself."""
        return len(json.loads((self.dataroot / self.version / "sample_annotation.json").read_text()))


SOURCES = ("real", "synth")


@pytest.fixture(scope="session")
def synth_source(synth_world) -> NuScenesSource:
    """``synth_world`` as a source: for the tests of car1's own machinery (resume, bad input,
    stores, the dataset, training), which hold on any dataroot and so run everywhere."""
    from car1_data.synth.build import scene_names

    config = synth_world.config
    return NuScenesSource("synth", synth_world.dataroot, synth_world.version, "all", tuple(scene_names(config)),
                          (config.samples_per_scene,) * config.scenes, "val")


@pytest.fixture(scope="session", params=SOURCES)
def source(request) -> NuScenesSource:
    """Each test that takes it runs twice: on the real slice (skipped when absent) and on the
    synthetic world (always)."""
    if request.param == "synth":
        return request.getfixturevalue("synth_source")
    return real_source("the real-slice variant; its [synth] variant runs the same test on the synthetic world")


def real_source(why: str) -> NuScenesSource:
    """The real slice as a source, or a skip saying ``why`` the test needs it."""
    if not (REAL_DATAROOT / REAL_VERSION).is_dir():
        pytest.skip(f"{NO_SLICE}: {why}")
    return NuScenesSource("real", REAL_DATAROOT, REAL_VERSION, "val", ("scene-0523", "scene-0916"), (40, 41), "mini_val")


@pytest.fixture(scope="session")
def source_nusc(source, request):
    """nuscenes-devkit's NuScenes over ``source``."""
    return request.getfixturevalue(f"{source.name}_nusc")


def prepare_train_cache(out: Path, dataroot: Path, version: str, train_split: str, val_split: str,
                        map_layers: str = "auto", limit: int = 6) -> Path:
    """train.zarr and val.zarr (``limit`` samples each, 1 radar sweep) of two splits with different
    scenes; the map layers where the dataroot has its map expansion (``map_layers`` auto)."""
    from car1_data.store.prepare import PrepareOptions, prepare

    for name, split in (("train", train_split), ("val", val_split)):
        prepare(PrepareOptions(dataroot=str(dataroot), version=version, split=split, out=str(out / "prepared"),
                               radar_sweeps=1, limit=limit, workers=1, progress=False, map=map_layers))
        os.rename(out / "prepared" / f"{split}.zarr", out / f"{name}.zarr")
    return out


@pytest.fixture(scope="session")
def train_cache(synth_world, tmp_path_factory) -> Path:
    """The cache of the training, evaluation and store tests: train.zarr (scene-5001) and
    val.zarr (scene-5002) of ``synth_world``, 6 samples each, 1 radar sweep, with the map layers
    of its map expansion."""
    return prepare_train_cache(tmp_path_factory.mktemp("cache"), synth_world.dataroot, synth_world.version,
                               "train", "val")


@pytest.fixture(scope="session")
def no_map_cache(synth_world, tmp_path_factory) -> Path:
    """train_cache's splits prepared with --map off (2 samples each): a store without map layers."""
    return prepare_train_cache(tmp_path_factory.mktemp("no_map_cache"), synth_world.dataroot, synth_world.version,
                               "train", "val", map_layers="off", limit=2)


@pytest.fixture(scope="session")
def source_train_cache(source, request, tmp_path_factory) -> Path:
    """``train_cache`` of ``source``: for the real slice its mini_val (scene-0916) and val (the
    first 6 samples: scene-0523) splits."""
    if source.name == "synth":
        return request.getfixturevalue("train_cache")
    return prepare_train_cache(tmp_path_factory.mktemp("real-cache"), source.dataroot, source.version,
                               source.last_scene_split, source.split)
