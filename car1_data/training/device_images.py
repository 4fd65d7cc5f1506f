"""The image warp on the training device: what the loader leaves undone when it ships the
decoded stored images (``Car1Dataset(warp_images=False)``) instead of network inputs.

On a GPU machine the CPU cores are the scarce resource of a camera loader: decoding the six
JPEGs is the unavoidable part, the warp (resize, crop, flip, rotation: one matrix A per
image) and the normalisation are not, and they cost a GPU almost nothing. Here they run as
one ``grid_sample`` per batch, with the very A the loader drew, so the network sees the
images the CPU path makes (bilinear, black outside the image; equal to cv2.warpAffine's
output within OpenCV's 1/32-pixel weight rounding; tested).

Pixel convention as everywhere in car1: integer pixel coordinates are pixel centres, so a
stored image of width W covers u in [-0.5, W - 0.5), grid_sample's [-1, 1) with
align_corners=False.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from car1_data.conventions import IMAGENET_MEAN, IMAGENET_STD


def imagenet_normalise(images: torch.Tensor) -> torch.Tensor:
    """RGB values in 0..255 (any dtype, channels at dim -3) -> float32 ImageNet-normalised."""
    # constants filled on the device: a tensor of host values would be a synchronising copy per batch
    mean = torch.stack([torch.full((), m, device=images.device) for m in IMAGENET_MEAN]).view(3, 1, 1) * 255.0
    scale = 1.0 / (torch.stack([torch.full((), s, device=images.device) for s in IMAGENET_STD]).view(3, 1, 1) * 255.0)
    return (images.float() - mean) * scale


def warp_stored_images(stored: torch.Tensor, image_transform: torch.Tensor, final_size: tuple[int, int]) -> torch.Tensor:
    """(B, N, Hs, Ws, 3) uint8 RGB stored images and their A (B, N, 3, 3), stored pixel ->
    network pixel, to (B, N, 3, H, W) float32 ImageNet-normalised network inputs of
    ``final_size`` = (W, H)."""
    b, n, hs, ws, _ = stored.shape
    width, height = final_size
    source = stored.flatten(0, 1).permute(0, 3, 1, 2).float()  # (BN, 3, Hs, Ws)
    # network pixel -> stored pixel (inv_ex: inv would read its error flag on the host every batch)
    inverse = torch.linalg.inv_ex(image_transform.flatten(0, 1).double()).inverse.float()
    v, u = torch.meshgrid(torch.arange(height, device=stored.device, dtype=torch.float32),
                          torch.arange(width, device=stored.device, dtype=torch.float32), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], -1).view(1, -1, 3)  # (1, H*W, 3)
    at = pixels @ inverse.transpose(1, 2)  # (BN, H*W, 3); A is affine, so the last column stays 1
    gx = (at[..., 0] + 0.5) * (2.0 / ws) - 1.0
    gy = (at[..., 1] + 0.5) * (2.0 / hs) - 1.0
    grid = torch.stack([gx, gy], -1).view(b * n, height, width, 2)
    out = F.grid_sample(source, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return imagenet_normalise(out).view(b, n, 3, height, width)


def finish_images(batch: dict[str, Any], final_size: tuple[int, int]) -> dict[str, Any]:
    """A batch with ``stored_images`` (already on its device) gets ``images`` (warped,
    normalised) in their place; any other batch is returned as it is."""
    if "stored_images" not in batch:
        return batch
    out = {k: v for k, v in batch.items() if k != "stored_images"}
    out["images"] = warp_stored_images(batch["stored_images"], batch["image_transform"], final_size)
    return out
