"""TEST FIXTURE, until prepared stores carry the map layers (issue 25's data side): a dataset
whose samples carry map_200 / map_256 derived deterministically from the sample itself. The
coordinator switches the map tests to real stored maps once stores hold them; nothing outside
tests/ uses this.
"""
from __future__ import annotations

import numpy as np

from car1_data.conventions import MAP_CLASSES
from car1_data.training.dataset import Car1Dataset


def fixture_map_layers(target: np.ndarray) -> np.ndarray:
    """TEST FIXTURE: six (n, n) uint8 layers from a (1, n, n) vehicle target: class c = the
    target moved c cells along j (class 0: its complement), so each layer follows the sample."""
    occupied = np.asarray(target[0]) > 0.5
    layers = [~occupied] + [np.roll(occupied, c, axis=1) for c in range(1, len(MAP_CLASSES))]
    return np.stack(layers).astype(np.uint8)


class FixtureMapDataset(Car1Dataset):
    """TEST FIXTURE until stores carry map layers: Car1Dataset whose samples carry map_200 /
    map_256 made by ``fixture_map_layers`` when a map protocol is asked for."""

    def __init__(self, *args, map_protocol=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.fixture_map_protocol = map_protocol

    def _sample(self, key, stored_out=None):
        sample = super()._sample(key, stored_out)
        if self.fixture_map_protocol is not None:
            for grid in ("200", "256"):
                sample[f"map_{grid}"] = fixture_map_layers(sample[f"target_{grid}"])
        return sample
