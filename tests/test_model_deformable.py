"""Multi-scale deformable attention against a naive per-sample bilinear implementation."""
from __future__ import annotations

import math

import torch

from car1_model.network.deformable_attention import DeformableEncoder, MSDeformAttention, ms_deform_attn_sample, reference_points
from car1_model.network.config import DeformableConfig


def naive_bilinear(value: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """value (C, H, W) at normalised (x, y) in [0, 1] (0/1 = outer pixel edges), zero outside."""
    c, h, w = value.shape
    px, py = x * w - 0.5, y * h - 0.5  # pixel-centre coordinates
    x0, y0 = math.floor(px), math.floor(py)
    out = torch.zeros(c, dtype=value.dtype)
    for yy in (y0, y0 + 1):
        for xx in (x0, x0 + 1):
            if 0 <= xx < w and 0 <= yy < h:
                out += (1 - abs(px - xx)) * (1 - abs(py - yy)) * value[:, yy, xx]
    return out


def naive_sample(values, locations, weights):
    n, q, heads, levels, points, _ = locations.shape
    dh = values[0].shape[2]
    out = torch.zeros(n, q, heads * dh, dtype=values[0].dtype)
    for b in range(n):
        for i in range(q):
            for h in range(heads):
                acc = torch.zeros(dh, dtype=values[0].dtype)
                for lv in range(levels):
                    for p in range(points):
                        x, y = locations[b, i, h, lv, p].tolist()
                        acc += weights[b, i, h, lv, p] * naive_bilinear(values[lv][b, h], x, y)
                out[b, i, h * dh : (h + 1) * dh] = acc
    return out


def test_sampling_core_matches_naive_bilinear():
    gen = torch.Generator().manual_seed(0)
    shapes = [(6, 10), (3, 5), (2, 3)]
    n, q, heads, dh, points = 2, 7, 2, 3, 3
    values = [torch.randn(n, heads, dh, h, w, generator=gen, dtype=torch.float64) for h, w in shapes]
    # Locations spill past the borders so the zero padding is exercised too.
    locations = torch.rand(n, q, heads, len(shapes), points, 2, generator=gen, dtype=torch.float64) * 1.4 - 0.2
    weights = torch.rand(n, q, heads, len(shapes), points, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(ms_deform_attn_sample(values, locations, weights), naive_sample(values, locations, weights))


def test_module_offsets_are_pixels_of_each_level():
    """The module against the naive path: offsets in pixels of each level, softmax over all
    levels and points of a head, values split per level in order."""
    torch.manual_seed(0)
    shapes = [(4, 6), (2, 3)]
    c, heads, points = 8, 2, 2
    attn = MSDeformAttention(c, heads, len(shapes), points).double()
    with torch.no_grad():  # leave the symmetric init, so every parameter matters
        for p in attn.parameters():
            p.add_(0.3 * torch.randn_like(p))
    qn = sum(h * w for h, w in shapes)
    query, value = torch.randn(1, qn, c, dtype=torch.float64), torch.randn(1, qn, c, dtype=torch.float64)
    ref = reference_points(shapes, torch.device("cpu")).double().unsqueeze(0)
    with torch.no_grad():
        got = attn(query, value, ref, shapes)
        v = attn.value_proj(value)[0]
        values, start = [], 0
        for h, w in shapes:
            values.append(v[start : start + h * w].T.reshape(heads, c // heads, h, w).unsqueeze(0))
            start += h * w
        off = attn.sampling_offsets(query).view(1, qn, heads, len(shapes), points, 2).clone()
        for lv, (h, w) in enumerate(shapes):
            off[..., lv, :, 0] /= w
            off[..., lv, :, 1] /= h
        locations = ref.view(1, qn, 1, 1, 1, 2) + off
        weights = attn.attention_weights(query).view(1, qn, heads, -1).softmax(-1).view(1, qn, heads, len(shapes), points)
        expected = attn.output_proj(naive_sample(values, locations, weights))
    torch.testing.assert_close(got, expected)


def test_encoder_keeps_level_shapes_and_mixes_levels():
    torch.manual_seed(0)
    enc = DeformableEncoder(16, DeformableConfig(layers=1, heads=2, points=2, ffn_channels=32), levels=3)
    feats = [torch.randn(2, 16, 8, 20), torch.randn(2, 16, 4, 10), torch.randn(2, 16, 2, 5)]
    out = enc(feats)
    assert [o.shape for o in out] == [f.shape for f in feats]
    # Changing only the coarsest level changes the finest level's output: attention spans levels.
    feats2 = [feats[0], feats[1], feats[2] + 1.0]
    assert not torch.allclose(enc(feats2)[0], out[0])
