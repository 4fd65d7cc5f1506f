"""CaR1's loss: BCE + aux_weight * BCE(aux) + dice_weight * Dice, all over counted cells only.

``valid`` masks are 1 where a cell counts and 0 where it is ignored (visibility-1 vehicles);
every sum runs over counted cells. Computed in float32 whatever the autocast dtype.

The authors (modules/base.py) use ``nn.BCEWithLogitsLoss()`` for both BCE terms, the aux logits
compared with the same 200-grid target, and ``smp.losses.DiceLoss(mode="binary")``:
from_logits (p = exp(logsigmoid(x))), smooth 0, eps 1e-7 as a lower clamp of the denominator,
ONE score over the whole batch (sums over dims (0, 2) of (B, 1, H*W)), and the loss set to 0 when
the batch has no positive cell. car1 keeps its ignore mask on top (ignored cells drop out of
every sum, as smp's ignore_index does) and takes the aux target at the aux logits' grid.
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


def car1_loss(outputs: dict[str, torch.Tensor], batch: dict, cfg: LossConfig = LossConfig()) -> dict[str, torch.Tensor]:
    """Loss parts and their total. ``outputs``: logits_200 (B,1,200,200), aux_logits at the 200
    grid (B,1,200,200) or the 256 grid (B,1,256,256); ``batch``: target_200 / valid_200 and, for a
    256-grid aux head, target_256 / valid_256."""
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
