"""The nuScenes tables of a synthetic world: shared records (sensor, category, attribute,
visibility), per-scene records, and writing them with the real schema."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from car1_data.synth import catalog
from car1_data.synth.rig import SENSOR_CHANNELS

TABLE_NAMES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
               "scene", "sample", "sample_data", "sample_annotation", "map")
SPLITS_FILE = "splits.json"


def fixed_token(*parts: str) -> str:
    """A stable token for records every world shares (sensors, categories, attributes)."""
    return hashlib.md5("car1-synth/".encode() + "/".join(parts).encode()).hexdigest()


class Tokens:
    """Random 32-hex tokens from a scene's generator (deterministic for a seed)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def __call__(self) -> str:
        return self.rng.bytes(16).hex()

    def many(self, n: int) -> list[str]:
        """``n`` tokens in one draw (map nodes come by the thousand)."""
        h = self.rng.bytes(16 * n).hex()
        return [h[32 * i: 32 * (i + 1)] for i in range(n)]


def sensor_records() -> list[dict]:
    return [{"token": fixed_token("sensor", ch), "channel": ch, "modality": mod} for ch, mod in SENSOR_CHANNELS]


def category_records() -> list[dict]:
    return [{"token": fixed_token("category", name), "name": name, "description": desc}
            for name, desc in catalog.CATEGORY_DESCRIPTIONS.items()]


def attribute_records() -> list[dict]:
    return [{"token": fixed_token("attribute", name), "name": name, "description": desc}
            for name, desc in catalog.ATTRIBUTE_DESCRIPTIONS.items()]


def visibility_records() -> list[dict]:
    return [{"description": desc, "token": tok, "level": level} for tok, level, desc in catalog.VISIBILITY_LEVELS]


def link_chain(records: list[dict]) -> None:
    """Set prev/next of records already in chain order."""
    for i, r in enumerate(records):
        r["prev"] = records[i - 1]["token"] if i > 0 else ""
        r["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""


def write_json(path: Path, records) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(records, f, indent=0, separators=(",", ":"))
    os.replace(tmp, path)


def write_tables(version_dir: Path, tables: dict[str, list[dict]], splits: dict[str, list[str]]) -> None:
    version_dir.mkdir(parents=True, exist_ok=True)
    for name in TABLE_NAMES:
        write_json(version_dir / f"{name}.json", tables[name])
    write_json(version_dir / SPLITS_FILE, splits)
