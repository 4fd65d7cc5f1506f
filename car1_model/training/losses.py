"""CaR1's loss: BCE + aux_weight * BCE(aux) + dice_weight * Dice, all over counted cells only.

``valid`` masks are 1 where a cell counts and 0 where it is ignored (visibility-1 vehicles);
every sum runs over counted cells. Computed in float32 whatever the autocast dtype.

The authors (modules/base.py) use ``nn.BCEWithLogitsLoss()`` for both BCE terms, the aux logits
compared with the same 200-grid target, and ``smp.losses.DiceLoss(mode="binary")``:
from_logits (p = exp(logsigmoid(x))), smooth 0, eps 1e-7 as a lower clamp of the denominator,
ONE score over the whole batch (sums over dims (0, 2) of (B, 1, H*W)), and the loss set to 0 when
the batch has no positive cell. car1 keeps its ignore mask on top (ignored cells drop out of
every sum, as smp's ignore_index does) and takes the aux target at the aux logits' grid.

The map layers (map tasks; the batch's ``map_200`` / ``map_256``, every cell counted: the map
has no ignored cells) take per class either BCE, averaged over the classes (the authors'
MultiBinaryBCELoss), or BEVFusion's sigmoid focal loss with gamma 2 and no alpha, summed over
the classes (its map head returns one loss per class and its trainer adds them), plus
``aux_weight`` x the same on the aux map head (the authors' 0.4). Multitask: vehicle + map.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from car1_model.network.config import LossConfig


def masked_bce(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean BCE-with-logits over counted cells (0 when none counts)."""
    valid = valid.float()
    loss = F.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")
    return (loss * valid).sum() / valid.sum().clamp(min=1.0)


def smp_dice(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """smp's binary DiceLoss over the counted cells of the whole batch: 1 - I / max((|P| + |T|) / 2, eps)
    with I = |P.T| (smp >= 0.4 writes I as (|P| + |T| - |P - T|_1) / 2, equal for 0/1 targets),
    and 0 when no counted cell is a vehicle (a device-side choice: no host read)."""
    valid = valid.float()
    prob = torch.sigmoid(logits.float()) * valid
    target = target.float() * valid
    intersection = (prob * target).sum()
    cardinality = (prob.sum() + target.sum()) / 2
    loss = 1.0 - intersection / cardinality.clamp(min=eps)
    return torch.where(target.sum() > 0, loss, torch.zeros_like(loss))


def masked_dice(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """car1 v1's soft Dice loss over the counted cells of the whole batch, 1 - (2|P.T| + eps)/(|P| + |T| + eps)."""
    valid = valid.float()
    prob = torch.sigmoid(logits.float()) * valid
    target = target.float() * valid
    intersection = (prob * target).sum()
    return 1.0 - (2.0 * intersection + eps) / (prob.sum() + target.sum() + eps)


def per_class_bce(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W): each class's mean BCE-with-logits over its cells, averaged over the classes."""
    loss = F.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")
    return loss.mean(dim=(0, 2, 3)).mean()


def per_class_focal(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """(B, C, H, W): each class's mean sigmoid focal loss (no alpha), summed over the classes."""
    logits, target = logits.float(), target.float()
    prob = torch.sigmoid(logits)
    p_t = prob * target + (1 - prob) * (1 - target)
    loss = F.binary_cross_entropy_with_logits(logits, target, reduction="none") * (1 - p_t) ** gamma
    return loss.mean(dim=(0, 2, 3)).sum()


MAP_LOSS_OF = {"bce": per_class_bce, "focal": per_class_focal}


def map_loss(outputs: dict[str, torch.Tensor], batch: dict, cfg: LossConfig = LossConfig()) -> dict[str, torch.Tensor]:
    """The map layers' parts (``map_bce`` or ``map_focal``, ``map_aux``) and their total
    ``map``. ``outputs``: map_logits (B,6,200,200), map_aux_logits at the 200 or 256 grid;
    ``batch``: map_200 and, for a 256-grid aux head, map_256."""
    loss_of = MAP_LOSS_OF[cfg.map_loss]
    main = loss_of(outputs["map_logits"], batch["map_200"])
    aux_logits = outputs["map_aux_logits"]
    aux = loss_of(aux_logits, batch["map_200" if aux_logits.shape[-1] == batch["map_200"].shape[-1] else "map_256"])
    return {f"map_{cfg.map_loss}": main, "map_aux": aux, "map": main + cfg.aux_weight * aux}


def task_loss(outputs: dict[str, torch.Tensor], batch: dict, cfg: LossConfig = LossConfig()) -> dict[str, torch.Tensor]:
    """The loss of whatever heads ``outputs`` holds: vehicle (car1_loss), map (map_loss) or both
    (multitask: their totals added); every part kept, ``total`` the sum."""
    parts: dict[str, torch.Tensor] = {}
    total = None
    if "logits_200" in outputs:
        parts.update(car1_loss(outputs, batch, cfg))
        total = parts.pop("total")
    if "map_logits" in outputs:
        parts.update(map_loss(outputs, batch, cfg))
        total = parts["map"] if total is None else total + parts["map"]
    if total is None:
        raise ValueError("outputs hold neither vehicle logits (logits_200) nor map logits (map_logits)")
    parts["total"] = total
    return parts


def car1_loss(outputs: dict[str, torch.Tensor], batch: dict, cfg: LossConfig = LossConfig()) -> dict[str, torch.Tensor]:
    """The vehicle loss: parts and their total. ``outputs``: logits_200 (B,1,200,200), aux_logits
    at the 200 grid (B,1,200,200) or the 256 grid (B,1,256,256); ``batch``: target_200 / valid_200
    and, for a 256-grid aux head, target_256 / valid_256."""
    dice_of = smp_dice if cfg.dice == "smp" else masked_dice
    bce = masked_bce(outputs["logits_200"], batch["target_200"], batch["valid_200"])
    dice = dice_of(outputs["logits_200"], batch["target_200"], batch["valid_200"])
    parts = {"bce": bce, "dice": dice}
    total = bce + cfg.dice_weight * dice
    if "aux_logits" in outputs:
        grid = "200" if outputs["aux_logits"].shape[-2:] == batch["target_200"].shape[-2:] else "256"
        aux = masked_bce(outputs["aux_logits"], batch[f"target_{grid}"], batch[f"valid_{grid}"])
        parts["aux_bce"] = aux
        total = total + cfg.aux_weight * aux
    parts["total"] = total
    return parts
