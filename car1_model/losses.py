"""CaR1's loss: BCE + aux_weight * BCE(aux) + dice_weight * Dice, all over counted cells only.

``valid`` masks are 1 where a cell counts and 0 where it is ignored (visibility-1 vehicles);
every sum runs over counted cells. Computed in float32 whatever the autocast dtype.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import LossConfig


def masked_bce(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean BCE-with-logits over counted cells (0 when none counts)."""
    valid = valid.float()
    loss = F.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")
    return (loss * valid).sum() / valid.sum().clamp(min=1.0)


def masked_dice(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """Soft Dice loss over the counted cells of the whole batch, 1 - (2|P.T| + eps)/(|P| + |T| + eps)."""
    valid = valid.float()
    prob = torch.sigmoid(logits.float()) * valid
    target = target.float() * valid
    intersection = (prob * target).sum()
    return 1.0 - (2.0 * intersection + eps) / (prob.sum() + target.sum() + eps)


def car1_loss(outputs: dict[str, torch.Tensor], batch: dict, cfg: LossConfig = LossConfig()) -> dict[str, torch.Tensor]:
    """Loss parts and their total. ``outputs``: logits_200 (B,1,200,200), aux_logits (B,1,256,256);
    ``batch``: target_200 / valid_200 and target_256 / valid_256."""
    bce = masked_bce(outputs["logits_200"], batch["target_200"], batch["valid_200"])
    dice = masked_dice(outputs["logits_200"], batch["target_200"], batch["valid_200"])
    parts = {"bce": bce, "dice": dice}
    total = bce + cfg.dice_weight * dice
    if "aux_logits" in outputs:
        aux = masked_bce(outputs["aux_logits"], batch["target_256"], batch["valid_256"])
        parts["aux_bce"] = aux
        total = total + cfg.aux_weight * aux
    parts["total"] = total
    return parts
