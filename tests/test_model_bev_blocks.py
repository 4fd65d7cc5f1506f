"""The authors' BEV blocks (santimontiel/bevradar) against naive references written with plain
functional ops from the modules' own parameters: the radar residual neck, the gated fusion
(also with one modality), the up-conv attention U-Net and the two-conv heads; smp's binary
Dice by hand. Small widths in float64, eval mode (BatchNorm with running statistics)."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from car1_data.conventions import GRID_200, GRID_256
from car1_model.network.config import FusionConfig, HeadConfig, RadarBevConfig, UNetConfig
from car1_model.network.fusion import build_fusion
from car1_model.network.heads import SegmentationHead
from car1_model.training.losses import smp_dice
from car1_model.network.radar_bev import build_radar_neck
from car1_model.network.unet import build_decoder


def randomise_norms(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Non-trivial BatchNorm statistics and affine parameters, float64, eval mode."""
    gen = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
    return module.double().eval()


def conv(x, m, padding=None):
    k = m.weight.shape[-1]
    return F.conv2d(x, m.weight, m.bias, padding=k // 2 if padding is None else padding)


def bn(x, m):
    shape = (1, -1, 1, 1)
    return (x - m.running_mean.view(shape)) / torch.sqrt(m.running_var.view(shape) + m.eps) * m.weight.view(shape) + m.bias.view(shape)


def gelu(x):
    return 0.5 * x * (1 + torch.erf(x / math.sqrt(2)))


def conv_bn(x, seq, act):
    """seq = (Conv2d, BatchNorm2d[, activation]) as built by ConvBnAct."""
    return act(bn(conv(x, seq[0]), seq[1]))


def double_relu(x, seq):
    return conv_bn(conv_bn(x, seq[0], torch.relu), seq[1], torch.relu)


def test_residual_neck_is_two_gelu_convs_plus_a_conv_bn_shortcut():
    neck = randomise_norms(build_radar_neck(6, RadarBevConfig(neck="residual", out_channels=5, kernel_size=7)), 1)
    assert all(m.bias is not None for m in neck.modules() if isinstance(m, torch.nn.Conv2d))  # as the authors'
    x = torch.randn(2, 6, 20, 20, dtype=torch.float64)
    main = conv_bn(conv_bn(x, neck.main[0], gelu), neck.main[1], gelu)
    expected = gelu(main + bn(conv(x, neck.shortcut[0]), neck.shortcut[1]))
    with torch.no_grad():
        torch.testing.assert_close(neck(x), expected, rtol=1e-10, atol=1e-10)


def test_gated_fusion_gates_each_modality_from_the_sum_then_squeeze_excitation():
    fusion = randomise_norms(build_fusion(3, 4, FusionConfig(kind="gated", channels=8, se_reduction=4)), 2)
    cam = torch.randn(2, 3, 12, 12, dtype=torch.float64)
    rad = torch.randn(2, 4, 12, 12, dtype=torch.float64)

    def se(x):
        pooled = x.mean((2, 3))  # (B, C), two bias-free maps through C // r
        hidden = torch.relu(pooled @ fusion.se.reduce.weight[:, :, 0, 0].T)
        return x * torch.sigmoid(hidden @ fusion.se.expand.weight[:, :, 0, 0].T)[:, :, None, None]

    def gate(x, seq):  # double conv3-BN-ReLU, then a sigmoid
        return torch.sigmoid(double_relu(x, seq[0]))

    fc, fr = double_relu(cam, fusion.camera), double_relu(rad, fusion.radar)
    total = fc + fr
    gc, gr = gate(total, fusion.camera_gate), gate(total, fusion.radar_gate)
    with torch.no_grad():
        out, weights = fusion(cam, rad)
        torch.testing.assert_close(out, se(fc * gc + fr * gr), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(weights, torch.stack([gc.mean(1), gr.mean(1)], 1), rtol=1e-10, atol=1e-10)
        assert bool((weights >= 0.5).all())  # the ReLU before the sigmoid
        # one modality: the sum over the modalities present is that modality alone
        alone, none = fusion(cam, None)
        torch.testing.assert_close(alone, se(fc * gate(fc, fusion.camera_gate)), rtol=1e-10, atol=1e-10)
        assert none is None
        radar_alone, _ = fusion(None, rad)
        torch.testing.assert_close(radar_alone, se(fr * gate(fr, fusion.radar_gate)), rtol=1e-10, atol=1e-10)


def test_up_conv_attention_unet_matches_the_authors_structure_by_hand():
    cfg = UNetConfig(kind="bevradar", channels=(4, 6, 8), out_channels=5)
    unet = randomise_norms(build_decoder(3, cfg), 3)
    with torch.no_grad():  # psi's bias: a non-zero start
        for gate in unet.gates:
            gate.psi[0].bias.fill_(0.3)
    x = torch.randn(1, 3, 16, 16, dtype=torch.float64)

    def attention(g, skip, block):  # W_g, W_x: 1x1 conv-BN; psi: 1x1 conv, sigmoid
        a = torch.relu(bn(conv(g, block.gate[0]), block.gate[1]) + bn(conv(skip, block.skip[0]), block.skip[1]))
        return skip * torch.sigmoid(conv(a, block.psi[0]))

    def up(t, block):  # 2x bilinear (align_corners=True), conv3-BN-ReLU
        return conv_bn(F.interpolate(t, scale_factor=2, mode="bilinear", align_corners=True), block.conv, torch.relu)

    x1 = double_relu(x, unet.down[0])
    x2 = double_relu(F.max_pool2d(x1, 2), unet.down[1])
    x3 = double_relu(F.max_pool2d(x2, 2), unet.down[2])
    d3 = up(x3, unet.ups[0])
    d3 = double_relu(torch.cat([attention(d3, x2, unet.gates[0]), d3], 1), unet.merge[0])
    d2 = up(d3, unet.ups[1])
    d2 = double_relu(torch.cat([attention(d2, x1, unet.gates[1]), d2], 1), unet.merge[1])
    expected = conv(d2, unet.project)
    with torch.no_grad():
        torch.testing.assert_close(unet(x), expected, rtol=1e-10, atol=1e-10)
    assert unet.out_channels == 5


def test_two_conv_head_resamples_to_the_200_grid_then_two_convs_and_a_logit():
    cfg = HeadConfig()
    head = randomise_norms(SegmentationHead(4, 6, cfg.prior_probability, convs=2), 4)
    assert head.logits[0][0].bias is None and head.logits[1][0].bias is None  # as the authors' classifier
    x = torch.randn(1, 4, 256, 256, dtype=torch.float64)
    # the authors' BEVGridTransform: output cell centres omin + step / 2, normalised over the input extent
    centres = torch.arange(GRID_200.size, dtype=torch.float64) * 0.5 + (-50.0 + 0.25)
    v = (centres + 51.2) / 102.4 * 2 - 1
    u, w = torch.meshgrid(v, v, indexing="ij")
    grid = torch.stack([w, u], -1)[None]
    resampled = F.grid_sample(x, grid, mode="bilinear", align_corners=False)
    hidden = conv_bn(conv_bn(resampled, head.logits[0], torch.relu), head.logits[1], torch.relu)
    expected = conv(hidden, head.logits[2])
    with torch.no_grad():
        out = head(x)
    assert out.shape == (1, 1, 200, 200) and GRID_256.size == 256
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)


def test_smp_dice_by_hand():
    """smp DiceLoss(mode="binary"): p = sigmoid, smooth 0, one score over the whole batch,
    loss 1 - 2I / (|P| + |T|), zero for a batch without a vehicle cell; ignored cells drop out."""
    logits = torch.tensor([[[[2.0, -1.0], [0.5, -3.0]]], [[[0.0, 1.0], [-2.0, 4.0]]]])
    target = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]], [[[0.0, 0.0], [0.0, 1.0]]]])
    valid = torch.ones_like(target)
    p = [1 / (1 + math.exp(-v)) for v in logits.flatten().tolist()]
    t = target.flatten().tolist()
    intersection = sum(a * b for a, b in zip(p, t))
    expected = 1 - 2 * intersection / (sum(p) + sum(t))
    assert abs(float(smp_dice(logits, target, valid)) - expected) < 1e-6
    # the last cell ignored: it leaves every sum
    valid[1, 0, 1, 1] = 0
    keep = [i for i in range(8) if i != 7]
    i2 = sum(p[i] * t[i] for i in keep)
    expected2 = 1 - 2 * i2 / (sum(p[i] for i in keep) + sum(t[i] for i in keep))
    assert abs(float(smp_dice(logits, target, valid)) - expected2) < 1e-6
    # no vehicle cell in the batch: smp sets the loss to 0
    assert float(smp_dice(logits, torch.zeros_like(target), torch.ones_like(target))) == 0.0
