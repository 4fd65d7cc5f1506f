"""Vehicle IoU as the field reports it: intersection and union summed over the whole split.

Variants (of the labels in the batch, whichever label protocol made them: car1_data.labels)
--------
``vehicle``: target and valid as given (for the exact protocol: vehicles with visibility token
    >= 2, cells of visibility-1 vehicles that no visible vehicle covers ignored).
``vehicle_all``: target = every vehicle cell (target | ~valid), nothing ignored.
``ProtocolIoU`` holds both for every label protocol at once.
Distance bands are square bands on the 200 grid (max(|x|, |y|) of the cell centre, metres):
0-20, 20-35, 35-50, as BEVCar. Conditions come from the scene description: night, rain, and
day = neither.

Map layers (``MapIoU``), as BEVFusion's ``evaluate_map``: per class, true positives, false
positives and false negatives summed over the split at each threshold of ``MAP_THRESHOLDS``
(a cell is predicted where its probability >= the threshold), IoU = tp / (tp + fp + fn + 1e-7);
``mIoU@0.5`` = the mean over classes at 0.5 (the CaR1 authors' per-class
``BinaryJaccardIndex(threshold=0.5)``), ``mIoU@max`` = the mean over classes of each class's
best threshold, chosen on the evaluated split itself (BEVFusion's headline ``map/mean/iou@max``:
an optimistic figure, as the threshold is fitted to the data it scores). Every cell counts.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from car1_data.conventions import GRID_200, MAP_CLASSES

DISTANCE_BANDS: tuple[tuple[float, float], ...] = ((0.0, 20.0), (20.0, 35.0), (35.0, 50.0))
CONDITIONS: tuple[str, ...] = ("day", "night", "rain")
THRESHOLD = 0.5
# GaussianCaR reports the best of these thresholds; car1's headline stays 0.5, the others are shown
IOU_THRESHOLDS: tuple[float, ...] = (0.40, 0.45, 0.50)


def band_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}m"


def distance_band_masks(device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Band name -> (200, 200) bool mask of the cells whose centre falls in the band."""
    x, y = GRID_200.cell_centers()
    chebyshev = np.maximum(np.abs(x), np.abs(y))
    return {band_name(lo, hi): torch.as_tensor((chebyshev >= lo) & (chebyshev < hi), device=device)
            for lo, hi in DISTANCE_BANDS}


# The counters every VehicleIoU holds from the start, whether or not it saw a sample: ranks
# of a distributed evaluation then all hold the same names, in the same order, and can add
# their sums with one all-reduce (a rank given no samples contributes zeros).
FIXED_COUNTERS: tuple[str, ...] = ("vehicle", "vehicle_all") + tuple(f"vehicle@{band_name(lo, hi)}" for lo, hi in DISTANCE_BANDS)


def condition_of(night: bool, rain: bool) -> list[str]:
    """The condition subsets a sample belongs to."""
    out = []
    if night:
        out.append("night")
    if rain:
        out.append("rain")
    if not night and not rain:
        out.append("day")
    return out


@dataclass
class IoUCounter:
    intersection: float = 0.0
    union: float = 0.0

    def add(self, pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> None:
        pred, target, valid = pred.bool(), target.bool(), valid.bool()
        self.intersection += float((pred & target & valid).sum())
        self.union += float(((pred | target) & valid).sum())

    @property
    def iou(self) -> float:
        return self.intersection / self.union if self.union > 0 else float("nan")


@dataclass
class VehicleIoU:
    """Accumulates every protocol, band and condition over a split. The protocols and bands
    (``FIXED_COUNTERS``) exist from the start; a condition's counter appears with the first
    sample given that condition."""

    threshold: float = THRESHOLD
    counters: dict[str, IoUCounter] = field(default_factory=dict)
    _bands: dict[str, torch.Tensor] | None = None

    def __post_init__(self) -> None:
        for name in FIXED_COUNTERS:
            self._counter(name)

    def _counter(self, name: str) -> IoUCounter:
        return self.counters.setdefault(name, IoUCounter())

    def update(self, logits_200: torch.Tensor, target_200: torch.Tensor, valid_200: torch.Tensor,
               conditions: list[list[str]] | None = None) -> None:
        """logits/target/valid (B, 1, 200, 200); conditions per sample (see condition_of)."""
        if self._bands is None or next(iter(self._bands.values())).device != logits_200.device:
            self._bands = distance_band_masks(logits_200.device)
        pred = torch.sigmoid(logits_200.float()) > self.threshold
        target = target_200 > 0.5
        valid = valid_200 > 0.5
        all_target = target | ~valid  # ignored cells are exactly the visibility-1 vehicle cells
        everything = torch.ones_like(valid)
        for b in range(pred.shape[0]):
            p, t, v, ta = pred[b, 0], target[b, 0], valid[b, 0], all_target[b, 0]
            self._counter("vehicle").add(p, t, v)
            self._counter("vehicle_all").add(p, ta, everything[b, 0])
            for band, mask in self._bands.items():
                self._counter(f"vehicle@{band}").add(p, t, v & mask)
            for condition in (conditions[b] if conditions else []):
                self._counter(f"vehicle@{condition}").add(p, t, v)

    def merge_counts(self, other: dict[str, tuple[float, float]]) -> None:
        """Add (intersection, union) sums from elsewhere (other ranks)."""
        for name, (i, u) in other.items():
            counter = self._counter(name)
            counter.intersection += i
            counter.union += u

    def counts(self) -> dict[str, tuple[float, float]]:
        return {name: (c.intersection, c.union) for name, c in self.counters.items()}

    def results(self) -> dict[str, float]:
        """Name -> IoU in percent (nan where the union is empty)."""
        return {name: 100.0 * c.iou for name, c in sorted(self.counters.items())}


@dataclass
class ThresholdIoU:
    """The headline vehicle IoU (visibility >= 2, visibility-1 cells ignored) at several
    probability thresholds, each summed over the split: name ``"0.40"`` -> IoU in percent."""

    thresholds: tuple[float, ...] = IOU_THRESHOLDS
    counters: dict[float, IoUCounter] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.counters = {t: IoUCounter() for t in self.thresholds}

    def update(self, logits_200: torch.Tensor, target_200: torch.Tensor, valid_200: torch.Tensor) -> None:
        prob = torch.sigmoid(logits_200.float())  # the rule VehicleIoU applies at its threshold
        target, valid = target_200 > 0.5, valid_200 > 0.5
        for t, counter in self.counters.items():
            counter.add(prob > t, target, valid)

    def results(self) -> dict[str, float]:
        return {f"{t:.2f}": 100.0 * c.iou for t, c in self.counters.items()}


@dataclass
class ProtocolIoU:
    """IoU of every label protocol (car1_data.labels), each for vehicles of >= 40 % visibility
    ("vis40": the protocol's visibility-1 cells ignored) and for all vehicles ("all": nothing
    ignored), summed over the split, from a batch's ``target_200@NAME`` / ``valid_200@NAME``
    (the vis40 labels; "all" is target | ~valid of them, as for VehicleIoU)."""

    protocols: tuple[str, ...]
    threshold: float = THRESHOLD
    counters: dict[tuple[str, str], IoUCounter] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.counters = {(name, variant): IoUCounter() for name in self.protocols for variant in ("vis40", "all")}

    def update(self, logits_200: torch.Tensor, batch: dict) -> None:
        pred = torch.sigmoid(logits_200.float()) > self.threshold
        for name in self.protocols:
            target, valid = batch[f"target_200@{name}"] > 0.5, batch[f"valid_200@{name}"] > 0.5
            self.counters[name, "vis40"].add(pred, target, valid)
            self.counters[name, "all"].add(pred, target | ~valid, torch.ones_like(valid))

    def results(self) -> dict[str, dict[str, float]]:
        """protocol -> {"vis40": IoU %, "all": IoU %}."""
        return {name: {variant: 100.0 * self.counters[name, variant].iou for variant in ("vis40", "all")}
                for name in self.protocols}


def trivial_iou(target_200: np.ndarray, valid_200: np.ndarray, prediction: np.ndarray) -> float:
    """IoU (percent) of a fixed prediction map against stacked targets (N, 200, 200): a baseline."""
    pred = np.broadcast_to(prediction.astype(bool), target_200.shape)
    t, v = target_200.astype(bool), valid_200.astype(bool)
    union = ((pred | t) & v).sum()
    return 100.0 * float((pred & t & v).sum()) / float(union) if union else float("nan")


# BEVFusion's evaluate_map thresholds: 0.35, 0.40, ..., 0.65 (float32, as its torch.tensor)
MAP_THRESHOLDS: tuple[float, ...] = tuple(round(0.35 + 0.05 * k, 2) for k in range(7))
MAP_IOU_EPS = 1e-7  # BEVFusion's: an empty class scores 0, not nan
MAP_REGIONS: tuple[str, ...] = ("all",) + tuple(band_name(lo, hi) for lo, hi in DISTANCE_BANDS)


def map_ious(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """IoU (fraction) of summed counts, BEVFusion's formula."""
    return tp / (tp + fp + fn + MAP_IOU_EPS)


@dataclass
class MapIoU:
    """Map-layer IoU per class and threshold, summed over a split, on the whole grid and per
    distance band (module doc). Counts live on the logits' device (int64, no host read per
    batch) until :meth:`counts`; ranks add them with one all-reduce (:meth:`merge_counts`)."""

    classes: tuple[str, ...] = MAP_CLASSES
    thresholds: tuple[float, ...] = MAP_THRESHOLDS
    # (3, regions, classes, thresholds): tp, fp, fn; regions = MAP_REGIONS
    _counts: torch.Tensor | None = None
    _regions: torch.Tensor | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        return (3, len(MAP_REGIONS), len(self.classes), len(self.thresholds))

    def _ready(self, device: torch.device) -> None:
        if self._counts is None:
            self._counts = torch.zeros(self.shape, dtype=torch.int64, device=device)
        if self._regions is None or self._regions.device != device:
            bands = distance_band_masks(device)
            whole = torch.ones(GRID_200.shape, dtype=torch.bool, device=device)
            self._regions = torch.stack([whole, *bands.values()]).flatten(1).float()  # (R, H*W)
            self._counts = self._counts.to(device)

    def update(self, map_logits: torch.Tensor, map_200: torch.Tensor) -> None:
        """map_logits (B, C, 200, 200) logits, map_200 (B, C, 200, 200) 0/1."""
        self._ready(map_logits.device)
        prob = torch.sigmoid(map_logits.float()).flatten(2)  # (B, C, HW)
        target = (map_200 > 0.5).flatten(2)
        levels = torch.tensor(self.thresholds, dtype=torch.float32, device=prob.device).view(1, 1, -1, 1)
        pred = prob.unsqueeze(2) >= levels  # (B, C, T, HW)
        hit = pred & target.unsqueeze(2)
        # per region: cell counts as float32 matrix products (exact below 2**24 cells)
        tp = (hit.float() @ self._regions.T).sum(0)  # (C, T, R)
        predicted = (pred.float() @ self._regions.T).sum(0)
        positive = (target.float() @ self._regions.T).sum(0).unsqueeze(1)  # (C, 1, R)
        counts = torch.stack([tp, predicted - tp, positive - tp]).round().to(torch.int64)  # (3, C, T, R)
        self._counts += counts.permute(0, 3, 1, 2)

    def counts(self) -> np.ndarray:
        """(3, regions, classes, thresholds) int64: tp, fp, fn."""
        return np.zeros(self.shape, dtype=np.int64) if self._counts is None else self._counts.cpu().numpy()

    def merge_counts(self, other: np.ndarray) -> None:
        """Add counts from elsewhere (other ranks): an array like :meth:`counts`'."""
        self._ready(self._counts.device if self._counts is not None else torch.device("cpu"))
        self._counts += torch.as_tensor(np.asarray(other, dtype=np.int64), device=self._counts.device)

    def results(self) -> dict:
        """Percentages: ``map_iou[class][threshold]``, ``mIoU@0.5``, ``mIoU@max`` with each class's
        chosen threshold (``map_best_threshold``), ``map_iou_by_distance[band]`` (each class at 0.5
        and at its split-wide chosen threshold, and both means), ``map_thresholds``."""
        tp, fp, fn = self.counts().astype(np.float64)
        iou = 100.0 * map_ious(tp, fp, fn)  # (R, C, T)
        names = [f"{t:.2f}" for t in self.thresholds]
        at_half = names.index("0.50")
        best = iou[0].argmax(axis=1)  # per class, on the whole grid of this split
        classes = range(len(self.classes))
        by_distance = {}
        for r, region in enumerate(MAP_REGIONS[1:], start=1):
            half = {name: float(iou[r, c, at_half]) for c, name in enumerate(self.classes)}
            chosen = {name: float(iou[r, c, best[c]]) for c, name in enumerate(self.classes)}
            by_distance[region] = {"iou@0.5": half, "iou@max": chosen, "mIoU@0.5": float(np.mean(list(half.values()))),
                                   "mIoU@max": float(np.mean(list(chosen.values())))}
        return {
            "map_iou": {name: dict(zip(names, map(float, iou[0, c]))) for c, name in enumerate(self.classes)},
            "mIoU@0.5": float(iou[0, :, at_half].mean()),
            "mIoU@max": float(np.mean([iou[0, c, best[c]] for c in classes])),
            "map_best_threshold": {name: self.thresholds[best[c]] for c, name in enumerate(self.classes)},
            "map_iou_by_distance": by_distance,
            "map_thresholds": list(self.thresholds),
        }
