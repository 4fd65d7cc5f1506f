"""The CaR1 network (camera-radar BEV vehicle segmentation) in plain PyTorch + timm."""
from .car1 import CaR1, build_car1, count_parameters, load_checkpoint, save_checkpoint
from .config import MODES, PRESETS, CaR1Config, config_from_dict, config_to_dict, preset
from .losses import car1_loss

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
