"""car1_data: nuScenes reading, preparation into zarr stores, and the training data loader."""

__version__ = "0.1.0"
