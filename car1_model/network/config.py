"""One typed configuration for the whole CaR1 network, and its presets as data.

Every size of the network is a field here; blocks read only their own sub-config. The presets
are plain dictionaries turned into configs by :func:`preset`, so a preset can be written into a
checkpoint (``asdict``) and rebuilt from it (:func:`config_from_dict`):

- ``full``: the CaR1 authors' network (github santimontiel/bevradar, the code that scored 57.6),
  block by block: the dataclass defaults.
- ``tiny``: the same architecture at small widths (tests, the CPU demo).
- ``full_v1`` / ``tiny_v1``: car1's previous network (the paper's prose: voxel-averaged PTv3, a
  radar pyramid, softmax fusion, ...), which checkpoints written before ``schema`` 2 hold.
"""
from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any, Literal

from car1_data.conventions import GRID_200, GRID_256

Mode = Literal["fusion", "camera", "radar"]
MODES: tuple[str, ...] = ("fusion", "camera", "radar")
# What the network predicts: "vehicle" (the vehicle head and its aux head), "map" (the map
# layers' head and its aux head: car1_data.conventions.MAP_CLASSES), "multitask" (all four).
TASKS: tuple[str, ...] = ("vehicle", "map", "multitask")
MAP_LOSSES: tuple[str, ...] = ("bce", "focal")


NECKS: tuple[str, ...] = ("lssfpn", "fpn")
DEFORMABLE_KINDS: tuple[str, ...] = ("fpa", "detr")
VIEW_KINDS: tuple[str, ...] = ("lss", "projection")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} {value!r}: choose one of {', '.join(choices)}")


@dataclass(frozen=True)
class ImageBackboneConfig:
    """timm EfficientViT backbone (features at strides 8/16/32) plus a neck to ``fpn_channels``."""

    name: str = "efficientvit_l2"
    # The authors' (-3, -2, -1): the last three of the four feature levels, the same maps.
    out_indices: tuple[int, ...] = (1, 2, 3)
    # timm pretrained tag that image weights "auto" resolve to (car1_model.network.image_weights);
    # "" means auto gives random init. Full: CaR1's ImageNet start.
    pretrained: str = "efficientvit_l2.r384_in1k"
    # What the backbone is built with: "none" (random init) or a local weight file (a state dict
    # of the plain timm model, torch or .safetensors), e.g. resolve_image_weights(...).path.
    weights: str = "none"
    # "lssfpn": the authors' GeneralizedLSSFPN (upsample + concatenate, 1x1 then 3x3
    # conv-BN-ReLU), outputs at strides 8 and 16; "fpn": additive FPN, outputs at 8, 16, 32.
    neck: str = "lssfpn"
    fpn_channels: int = 256  # the neck's output channels

    def __post_init__(self) -> None:
        _check_choice("image.neck", self.neck, NECKS)


@dataclass(frozen=True)
class DeformableConfig:
    """Multi-scale deformable self-attention across the neck's levels (all of them).

    ``kind`` "fpa": the authors' FeaturePyramidAttention (bevradar layers/msda.py): ``layers``
    residual blocks x = x + dropout(MSDeformAttn(x)), no position or level embedding, no norm,
    no FFN (``ffn_channels`` unused). "detr": a Deformable-DETR encoder layer (sine position +
    level embedding, post-norm, FFN)."""

    kind: str = "fpa"
    layers: int = 2
    heads: int = 8
    points: int = 8
    ffn_channels: int = 1024
    dropout: float = 0.1  # mmcv MultiScaleDeformableAttention's default, which the authors keep

    def __post_init__(self) -> None:
        _check_choice("deformable.kind", self.kind, DEFORMABLE_KINDS)


@dataclass(frozen=True)
class ViewTransformConfig:
    """Stride-8 camera features to the 256 BEV grid; ``out_channels`` go to fusion.

    ``kind`` "lss": BEVFusion's LSSTransform as the authors configure it: a 1x1 depth net to
    the depth bins d_min, d_min + step, ... < d_max (118 for [1, 60) at 0.5 m) plus
    out_channels / z_bins context channels, softmax over depth, each frustum point summed into
    its cell of the grid x ``z_bins`` height bins over ``z_range`` (the authors: 1 over
    [-10, 10) m), nothing after it. "projection": voxel-centre projection into the images with
    ``z_bins`` height bins, features reduced to ``lift_channels`` first, a 3x3 conv to
    ``out_channels`` after.
    """

    kind: str = "lss"
    z_bins: int = 1
    z_range: tuple[float, float] = (-10.0, 10.0)
    depth_range: tuple[float, float] = (1.0, 60.0)
    depth_step: float = 0.5  # LSS only
    # Projection only: channels of the stride-8 features after the reduction that precedes
    # lifting; the lifted volume has lift_channels * z_bins channels once Z is folded in.
    lift_channels: int = 64
    out_channels: int = 80

    def __post_init__(self) -> None:
        _check_choice("view.kind", self.kind, VIEW_KINDS)
        if self.kind == "lss" and self.out_channels % self.z_bins:
            raise ValueError(f"view.out_channels {self.out_channels} must be a multiple of view.z_bins {self.z_bins} for LSS")

    @property
    def depth_bins(self) -> int:
        """Number of LSS depth bins: len(arange(d_min, d_max, step))."""
        d_min, d_max = self.depth_range
        return int(math.ceil((d_max - d_min) / self.depth_step - 1e-9))


@dataclass(frozen=True)
class PTv3Config:
    """Point Transformer V3 (pure PyTorch). Defaults are PTv3's "small" configuration."""

    in_channels: int = 42
    # Metres per cell edge of the sparse grid. The authors: 3.5 (ptv3_resconv.py); car1 v1: 0.4
    # (= GRID_256 cell).
    grid_size: float = 3.5
    # What PTv3's first level holds. "points": every radar point is a token, several points may
    # share a cell (the authors' network: Pointcept's grid_coord without GridSample; see ptv3.py
    # "Points that share a cell"). "voxel_mean": one token per occupied cell, the mean of its
    # points' features (car1 v1).
    tokens: str = "points"
    # Where the cells start. "batch_min": at the batch's smallest x, y, z (Pointcept's
    # coord - coord.min(0) over the concatenated batch, what the authors run); "grid": at
    # GRID_256's corner and z_min (car1 v1, independent of the other samples).
    grid_origin: str = "batch_min"
    z_min: float = -5.0  # lower edge of the cells in z for grid_origin "grid"
    orders: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")
    shuffle_orders: bool = True
    stem_kernel: int = 5
    cpe_kernel: int = 3
    enc_depths: tuple[int, ...] = (1, 1, 1, 1, 1)
    enc_channels: tuple[int, ...] = (32, 64, 128, 128, 256)
    enc_heads: tuple[int, ...] = (1, 2, 4, 8, 16)
    enc_patch_size: tuple[int, ...] = (64, 64, 64, 64, 64)
    dec_depths: tuple[int, ...] = (1, 1, 1, 1)
    dec_channels: tuple[int, ...] = (128, 64, 64, 64)
    dec_heads: tuple[int, ...] = (4, 4, 4, 8)
    dec_patch_size: tuple[int, ...] = (64, 64, 64, 64)
    mlp_ratio: float = 4.0
    drop_path: float = 0.3
    # The point BatchNorms (stem, pooling, unpooling projections): the authors' eps 1e-3 and
    # momentum 0.01 (layers/ptv3/model.py, Pointcept's), so the running statistics average about
    # 100 batches; car1 before issue 27 (and car1 v1): torch's 1e-5 and 0.1. Not in the state dict.
    bn_eps: float = 1e-3
    bn_momentum: float = 0.01

    def __post_init__(self) -> None:
        if not (self.bn_eps > 0 and 0 < self.bn_momentum <= 1):
            raise ValueError(f"ptv3.bn_eps {self.bn_eps} / bn_momentum {self.bn_momentum}: need eps > 0, 0 < momentum <= 1")
        if self.tokens not in ("points", "voxel_mean"):
            raise ValueError(f"ptv3.tokens {self.tokens!r}: choose points or voxel_mean")
        if self.grid_origin not in ("batch_min", "grid"):
            raise ValueError(f"ptv3.grid_origin {self.grid_origin!r}: choose batch_min or grid")

    @property
    def out_channels(self) -> int:
        return self.dec_channels[0]


@dataclass(frozen=True)
class RadarBevConfig:
    """Scatter of point features into the 256 grid, then the radar neck."""

    # "residual": one residual block of kernel_size convs (the authors' ptv3_resconv.py);
    # "pan": car1 v1's three-level pyramid aggregation network.
    neck: str = "residual"
    pyramid_channels: tuple[int, ...] = (128, 192, 256)  # pan: at 256, 128, 64 cells
    neck_channels: int = 128  # pan: width of the top-down / bottom-up paths
    kernel_size: int = 7
    out_channels: int = 256

    def __post_init__(self) -> None:
        _check_choice("radar_bev.neck", self.neck, ("residual", "pan"))


@dataclass(frozen=True)
class FusionConfig:
    # "gated": per-modality sigmoid gates from the sum of both (the authors' gated_fusion.py);
    # "softmax": car1 v1's per-cell softmax over the two modalities.
    kind: str = "gated"
    channels: int = 256
    weight_hidden: int = 64  # softmax only
    se_reduction: int = 16

    def __post_init__(self) -> None:
        _check_choice("fusion.kind", self.kind, ("gated", "softmax"))


@dataclass(frozen=True)
class UNetConfig:
    # "bevradar": the authors' attention_unet.py (learned up-convolutions, a 1x1 projection to
    # out_channels); "v1": car1 v1's (bilinear upsampling, output at channels[0]).
    kind: str = "bevradar"
    channels: tuple[int, ...] = (384, 512, 768)  # at 256, 128, 64 cells
    out_channels: int = 256  # bevradar only

    def __post_init__(self) -> None:
        _check_choice("unet.kind", self.kind, ("bevradar", "v1"))


@dataclass(frozen=True)
class HeadConfig:
    convs: int = 2  # 3x3 conv-BN-ReLU layers before the 1x1 logit conv (authors 2, v1 1)
    channels: int = 256
    aux_channels: int = 256
    # Where the aux head predicts: 200 (resampled like the main head and supervised with
    # target_200, as the authors) or 256 (the fused grid, target_256: car1 v1).
    aux_grid: int = 200
    # Initial vehicle probability of every cell (the logit layers' bias, RetinaNet-style):
    # about the share of vehicle cells in nuScenes BEV maps, so training does not spend its
    # first hundreds of steps pulling a 0.5 prior down to it.
    prior_probability: float = 0.02
    # Initial probability of each map class (MAP_CLASSES order) in the map heads' logit biases,
    # for the same reason: about each class's share of the cells within 50 m in nuScenes
    # (drivable area about 0.4 of them, thin or rare layers a few percent). Estimates, not
    # measured here (the real slice has no map expansion); only the first steps depend on them,
    # and a 0.5 start would spend them pulling stop lines (~1 %) down.
    map_prior_probability: tuple[float, ...] = (0.4, 0.02, 0.05, 0.01, 0.02, 0.03)

    def __post_init__(self) -> None:
        if not all(0.0 < p < 1.0 for p in self.map_prior_probability):
            raise ValueError(f"head.map_prior_probability {self.map_prior_probability}: each in (0, 1)")
        if self.aux_grid not in (200, 256):
            raise ValueError(f"head.aux_grid {self.aux_grid!r}: choose 200 or 256")
        if self.convs < 1:
            raise ValueError(f"head.convs {self.convs}: at least 1")


@dataclass(frozen=True)
class LossConfig:
    aux_weight: float = 0.4
    dice_weight: float = 1.0
    # "smp": segmentation_models_pytorch's binary DiceLoss (the authors': smooth 0, one score
    # over the whole batch, 0 when the batch has no vehicle cell); "smoothed": car1 v1's
    # 1 - (2I + 1) / (|P| + |T| + 1).
    dice: str = "smp"
    # The map layers' loss (map tasks): "bce", the CaR1 authors' MultiBinaryBCELoss (per-class
    # BCE averaged over the classes); "focal", BEVFusion's per-class sigmoid focal loss (gamma 2,
    # no alpha), summed over the classes as BEVFusion's trainer adds them. Either + aux_weight x
    # the same on the aux map head.
    map_loss: str = "bce"

    def __post_init__(self) -> None:
        _check_choice("loss.dice", self.dice, ("smp", "smoothed"))
        _check_choice("loss.map_loss", self.map_loss, MAP_LOSSES)


# Config dicts without "schema" (checkpoints of car1 before the authors' network became
# ``full``) describe car1 v1: :func:`config_from_dict` reads them onto ``full_v1``.
SCHEMA = 2
# Fields added within schema 2, with the value a network saved before them was built with: a
# checkpoint's config that lacks one is read with that value, so it rebuilds (and evaluates,
# and resumes) the network it was trained as. One entry per such field.
VALUES_BEFORE_THE_FIELD: dict[str, Any] = {
    "ptv3": {"bn_eps": 1e-5, "bn_momentum": 0.1},  # torch's BatchNorm defaults, until issue 27
    "task": "vehicle",  # a top-level field: its value itself (vehicle heads only, until issue 25)
}


@dataclass(frozen=True)
class CaR1Config:
    mode: str = "fusion"
    task: str = "vehicle"  # TASKS: which heads the network has
    image: ImageBackboneConfig = field(default_factory=ImageBackboneConfig)
    deformable: DeformableConfig = field(default_factory=DeformableConfig)
    view: ViewTransformConfig = field(default_factory=ViewTransformConfig)
    ptv3: PTv3Config = field(default_factory=PTv3Config)
    radar_bev: RadarBevConfig = field(default_factory=RadarBevConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    unet: UNetConfig = field(default_factory=UNetConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    schema: int = SCHEMA

    def __post_init__(self) -> None:
        if self.schema != SCHEMA:
            raise ValueError(f"config schema {self.schema} is not {SCHEMA}, the one this car1 reads")
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        _check_choice("task", self.task, TASKS)

    @property
    def uses_camera(self) -> bool:
        return self.mode in ("fusion", "camera")

    @property
    def uses_radar(self) -> bool:
        return self.mode in ("fusion", "radar")

    @property
    def predicts_vehicles(self) -> bool:
        return self.task in ("vehicle", "multitask")

    @property
    def predicts_map(self) -> bool:
        return self.task in ("map", "multitask")

    @property
    def head_grids(self) -> tuple[str, ...]:
        """Names of the BEV grids the heads predict on: the main heads' GRID_200 and the aux heads' own."""
        return (GRID_200.name,) if self.head.aux_grid == GRID_200.size else (GRID_200.name, GRID_256.name)


# --------------------------------------------------------------------------- presets (data)

def _deep_update(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        out[key] = _deep_update(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


# Same architecture as full, small widths: EfficientViT-B0 (the smallest member of the same timm
# family) instead of L2, narrow channels everywhere.
_TINY_WIDTHS: dict[str, Any] = {
    # No pretrained tiny backbone in the paper: auto image weights are random init.
    "image": {"name": "efficientvit_b0", "pretrained": "", "fpn_channels": 32},
    # No dropout in tiny: with full's 0.1, tests/test_sync_batchnorm.py's rank-0 PTv3 gradients
    # differ from its one-process reference by up to 4 % (0.5 % without). The draws are the same
    # (the camera gradients agree to 0.06 %): rounding differences are amplified on the radar side.
    "deformable": {"layers": 2, "heads": 2, "points": 2, "ffn_channels": 64, "dropout": 0.0},
    "view": {"lift_channels": 8, "out_channels": 16},
    "ptv3": {
        "enc_channels": (8, 16, 16, 32, 32),
        "enc_heads": (1, 1, 2, 2, 4),
        "enc_patch_size": (16, 16, 16, 16, 16),
        "dec_channels": (16, 16, 16, 16),
        "dec_heads": (1, 1, 2, 2),
        "dec_patch_size": (16, 16, 16, 16),
        "drop_path": 0.0,
    },
    # The radar neck at 8 channels: three 7x7 convs at 256x256 are what a tiny step costs most
    # (on CPU under bf16 autocast especially).
    "radar_bev": {"pyramid_channels": (8, 16, 24), "neck_channels": 8, "kernel_size": 7, "out_channels": 8},
    "fusion": {"channels": 16, "weight_hidden": 8, "se_reduction": 4},
    "unet": {"channels": (16, 24, 32), "out_channels": 16},
    "head": {"channels": 8, "aux_channels": 8},
}

# The camera blocks as the paper's prose describes them (car1's `full` before issue 18): an
# additive FPN with three levels, a Deformable-DETR encoder over them, voxel-centre projection
# with 8 height bins. Overrides for :func:`preset`, e.g. ``preset("full", **PROSE_CAMERA)``.
PROSE_CAMERA: dict[str, dict[str, Any]] = {
    "image": {"neck": "fpn"},
    "deformable": {"kind": "detr", "points": 4, "dropout": 0.0},
    "view": {"kind": "projection", "z_bins": 8, "z_range": (-3.0, 5.0), "out_channels": 256},
}


# car1 v1 (the paper's prose), written out in full so it stays put when the defaults move.
_V1_BLOCKS: dict[str, Any] = _deep_update({
    "image": {"fpn_channels": 256},
    "deformable": {"layers": 2, "heads": 8, "points": 4, "ffn_channels": 1024},
    "view": {"z_bins": 8, "z_range": (-3.0, 5.0), "depth_range": (1.0, 60.0), "lift_channels": 64, "out_channels": 256},
    "ptv3": {"grid_size": 0.4, "tokens": "voxel_mean", "grid_origin": "grid", "bn_eps": 1e-5, "bn_momentum": 0.1},
    "radar_bev": {"neck": "pan", "pyramid_channels": (128, 192, 256), "neck_channels": 128, "kernel_size": 7, "out_channels": 256},
    "fusion": {"kind": "softmax", "channels": 256, "weight_hidden": 64, "se_reduction": 16},
    "unet": {"kind": "v1", "channels": (384, 512, 768)},
    "head": {"convs": 1, "channels": 128, "aux_channels": 64, "aux_grid": 256},
    "loss": {"dice": "smoothed"},
}, PROSE_CAMERA)
_TINY_V1_WIDTHS: dict[str, Any] = {
    **{k: v for k, v in _TINY_WIDTHS.items() if k not in ("deformable", "view", "radar_bev", "unet")},
    "deformable": {"layers": 1, "heads": 2, "points": 2, "ffn_channels": 64},
    "view": {"z_bins": 4, "lift_channels": 8, "out_channels": 16},
    "radar_bev": {"pyramid_channels": (8, 16, 24), "neck_channels": 8, "kernel_size": 7, "out_channels": 16},
    "unet": {"channels": (16, 24, 32)},
}

PRESETS: dict[str, dict[str, Any]] = {
    # The authors' network: the dataclass defaults.
    "full": {},
    "tiny": _TINY_WIDTHS,
    "full_v1": _V1_BLOCKS,
    "tiny_v1": _deep_update(_V1_BLOCKS, _TINY_V1_WIDTHS),
}


def _merge(base: Any, overrides: dict[str, Any]) -> Any:
    """A copy of dataclass ``base`` with nested ``overrides`` applied (unknown keys raise)."""
    known = {f.name: f for f in fields(base)}
    values = {}
    for key, value in overrides.items():
        if key not in known:
            raise ValueError(f"unknown config field {key!r} for {type(base).__name__}")
        current = getattr(base, key)
        if is_dataclass(current) and isinstance(value, dict):
            values[key] = _merge(current, value)
        elif isinstance(current, tuple) and isinstance(value, list):
            values[key] = tuple(value)  # JSON round trips give lists
        else:
            values[key] = value
    return type(base)(**{**{k: getattr(base, k) for k in known}, **values})


def preset(name: str, **overrides: Any) -> CaR1Config:
    """The config of preset ``name`` (a key of ``PRESETS``), with optional nested overrides,
    e.g. ``preset("tiny", mode="camera", image={"weights": "ckpt.pth"})``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = _merge(CaR1Config(), copy.deepcopy(PRESETS[name]))
    return _merge(cfg, overrides) if overrides else cfg


def config_from_dict(data: dict[str, Any]) -> CaR1Config:
    """Inverse of ``dataclasses.asdict(config)`` (e.g. from a checkpoint). A dict without
    ``schema`` comes from car1 before schema 2: its fields are read onto ``full_v1``, so the
    fields it lacks take car1 v1's values and it rebuilds the network it was saved from. A
    schema-2 dict lacking a field of VALUES_BEFORE_THE_FIELD gets the value it was built with."""
    if "schema" not in data:
        return _merge(preset("full_v1"), data)
    data = copy.deepcopy(data)
    for block, before in VALUES_BEFORE_THE_FIELD.items():
        if not isinstance(before, dict):  # a top-level field
            data.setdefault(block, before)
            continue
        saved = data.setdefault(block, {})
        for name, value in before.items():
            saved.setdefault(name, value)
    return _merge(CaR1Config(), data)


def config_to_dict(config: CaR1Config) -> dict[str, Any]:
    return asdict(config)
