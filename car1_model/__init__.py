"""The CaR1 network (camera-radar BEV vehicle segmentation) in plain PyTorch + timm.

Two stages: :mod:`car1_model.network` (the blocks, ``CaR1``, presets, image weights) and
:mod:`car1_model.training` (train, evaluate, losses, metrics, run folder, checkpoints, DDP);
training imports the network, never the other way round."""
from .network.car1 import CaR1, build_car1, count_parameters
from .network.config import MODES, PRESETS, CaR1Config, config_from_dict, config_to_dict, preset
from .training.checkpoints import load_checkpoint, save_checkpoint
from .training.losses import car1_loss

__all__ = [
    "CaR1",
    "CaR1Config",
    "MODES",
    "PRESETS",
    "build_car1",
    "car1_loss",
    "config_from_dict",
    "config_to_dict",
    "count_parameters",
    "load_checkpoint",
    "preset",
    "save_checkpoint",
]
