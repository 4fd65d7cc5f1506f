"""LSS lifting (car1_model/network/lss.py) against naive references: the splat against a materialised
outer product summed point by point (forward and gradients, float64), the frustum against a
float64 numpy projection back into the images, the cells against the conventions module, the
whole transform against a numpy lift-splat; and the authors' neck and self-attention blocks."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from car1_data.conventions import GRID_256
from car1_model.network import lss
from car1_model.network.config import DeformableConfig, ViewTransformConfig, preset
from car1_model.network.deformable_attention import FeaturePyramidAttention, MSDeformAttention, reference_points
from car1_model.network.image_backbone import LSSFPN
from car1_model.network.lss import LSSTransform, cell_index, feature_pixel_centres, frustum_points, frustum_rays, splat
from car1_model.network.synthetic import synthetic_batch

pytestmark = pytest.mark.usefixtures("one_thread")

IMAGE = (32, 96)  # stride-8 features: 4 x 12
FEATURES = (4, 12)
LSS = ViewTransformConfig()  # the authors' LSS: 118 bins over [1, 60), one z bin over [-10, 10)


def naive_splat(depth_probs, context, cells, n_cells):
    """The outer product held whole, then one (depth, pixel) row at a time into its cell."""
    outer = depth_probs[:, :, None] * context[None]  # (D, P, C)
    rows = []
    for cell in range(n_cells):
        row = context.new_zeros(context.shape[1])
        for d, p in zip(*np.nonzero((cells == cell).numpy())):
            row = row + outer[d, p]
        rows.append(row)
    return torch.stack(rows)


def test_splat_equals_the_materialised_outer_product_forward_and_gradients():
    gen = torch.Generator().manual_seed(0)
    d, p, c, n_cells = 7, 13, 5, 9
    probs = torch.rand(d, p, generator=gen, dtype=torch.float64).softmax(0).requires_grad_()
    context = torch.randn(p, c, generator=gen, dtype=torch.float64, requires_grad=True)
    cells = torch.randint(0, n_cells + 1, (d, p), generator=gen)  # n_cells = dropped
    cells[0, :3] = 4  # several points of one pixel and of several pixels in one cell
    assert (cells == n_cells).any()
    upstream = torch.randn(n_cells, c, generator=gen, dtype=torch.float64)
    expected = naive_splat(probs, context, cells, n_cells)
    expected_grads = torch.autograd.grad((expected * upstream).sum(), (probs, context))
    assert lss.depth_chunk(p, c) >= d and lss.depth_chunk(24_000, 80) == 1  # small maps: every bin at once
    for chunk in (1, 3, d):
        got = splat(probs, context, cells, n_cells, chunk=chunk)
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
        grads = torch.autograd.grad((got * upstream).sum(), (probs, context))
        for g, e in zip(grads, expected_grads):
            torch.testing.assert_close(g, e, rtol=1e-12, atol=1e-12)


def augmented_batch() -> dict:
    """The synthetic rig with a rotated, zoomed, shifted image transform per camera and a BEV
    augmentation (rotation, scale, translation) in cam_to_ref."""
    batch = synthetic_batch(1, IMAGE, 0)
    for cam in range(6):
        angle = math.radians(3.0 * (cam - 2))
        zoom = 0.9 + 0.04 * cam
        rot = np.array([[math.cos(angle), -math.sin(angle), 4.0 - cam], [math.sin(angle), math.cos(angle), 1.5], [0, 0, 1]])
        a = np.diag([zoom, zoom, 1.0]) @ rot @ batch["image_transform"][0, cam].double().numpy()
        batch["image_transform"][0, cam] = torch.from_numpy(a).float()
    yaw, scale = math.radians(20.0), 1.05
    bev = np.eye(4)
    bev[:3, :3] = scale * np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    bev[:3, 3] = [0.4, -0.3, 0.1]
    batch["cam_to_ref"] = torch.from_numpy(bev).float() @ batch["cam_to_ref"]
    return batch


def numpy_lift_points(batch: dict, cam: int) -> np.ndarray:
    """(D, Hf * Wf, 3) float64 frustum points of camera ``cam``: feature pixel centres taken
    back through A·K to the camera frame at each depth, then to ref."""
    stride = IMAGE[0] // FEATURES[0]
    rows, cols = np.meshgrid(np.arange(FEATURES[0]), np.arange(FEATURES[1]), indexing="ij")
    uv1 = np.stack([(cols + 0.5) * stride - 0.5, (rows + 0.5) * stride - 0.5, np.ones_like(rows, dtype=float)], -1).reshape(-1, 3)
    m = batch["image_transform"][0, cam].double().numpy() @ batch["intrinsics"][0, cam].double().numpy()
    rays = uv1 @ np.linalg.inv(m).T
    rays = rays / rays[:, 2:3]
    depths = np.arange(1.0, 60.0, 0.5)
    cam_pts = depths[:, None, None] * rays[None]
    cam_to_ref = batch["cam_to_ref"][0, cam].double().numpy()
    return cam_pts @ cam_to_ref[:3, :3].T + cam_to_ref[:3, 3]


def test_frustum_points_project_back_onto_feature_pixel_centres_at_their_depth():
    batch = augmented_batch()
    origin, direction = frustum_rays(batch["intrinsics"], batch["image_transform"], batch["cam_to_ref"], IMAGE, FEATURES)
    depths = lss.depth_values(LSS, torch.device("cpu"))
    assert LSS.depth_bins == 118 and float(depths[0]) == 1.0 and float(depths[-1]) == 59.5
    stride = IMAGE[0] // FEATURES[0]
    for cam in range(6):
        points = frustum_points(origin[0, cam], direction[0, cam], depths).numpy()  # (D, P, 3)
        # forward projection with the inverse pose and A·K (the projection lifting's direction)
        ref_to_cam = np.linalg.inv(batch["cam_to_ref"][0, cam].double().numpy())
        in_cam = points @ ref_to_cam[:3, :3].T + ref_to_cam[:3, 3]
        uvw = in_cam @ (batch["image_transform"][0, cam].double().numpy() @ batch["intrinsics"][0, cam].double().numpy()).T
        u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
        rows, cols = np.divmod(np.arange(FEATURES[0] * FEATURES[1]), FEATURES[1])
        np.testing.assert_allclose(u, np.broadcast_to((cols + 0.5) * stride - 0.5, u.shape), atol=1e-9)
        np.testing.assert_allclose(v, np.broadcast_to((rows + 0.5) * stride - 0.5, v.shape), atol=1e-9)
        np.testing.assert_allclose(in_cam[..., 2], np.broadcast_to(depths.numpy()[:, None], u.shape), atol=1e-9)
        np.testing.assert_allclose(points, numpy_lift_points(batch, cam), atol=1e-9)


def test_a_hand_placed_camera_lifts_its_optical_axis_into_the_cells_ahead():
    """Camera at (1.5, 0, 1.25) looking along +x, principal point on feature pixel (1, 5): the
    point at depth d is (1.5 + d, 0, 1.25), in cell i = floor((1.5 + d + 51.2) / 0.4), j = 128."""
    k = torch.tensor([[100.0, 0.0, 5 * 8 + 3.5], [0.0, 100.0, 1 * 8 + 3.5], [0.0, 0.0, 1.0]]).expand(1, 1, 3, 3)
    cam_to_ref = torch.eye(4)
    cam_to_ref[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # x_ref = z_cam
    cam_to_ref[:3, 3] = torch.tensor([1.5, 0.0, 1.25])
    origin, direction = frustum_rays(k, torch.eye(3).expand(1, 1, 3, 3), cam_to_ref.expand(1, 1, 4, 4), IMAGE, FEATURES)
    depths = lss.depth_values(LSS, torch.device("cpu"))
    points = frustum_points(origin[0, 0], direction[0, 0], depths)[:, 1 * FEATURES[1] + 5]
    expected = torch.stack([1.5 + depths, torch.zeros_like(depths), torch.full_like(depths, 1.25)], -1)
    torch.testing.assert_close(points, expected, rtol=0, atol=1e-12)
    cells = cell_index(points, GRID_256, LSS.z_range, LSS.z_bins)
    i = np.floor((1.5 + depths.numpy() + 51.2) / 0.4).astype(int)
    expected_cells = np.where(i < 256, i * 256 + 128, 256 * 256)  # beyond x = 51.2 m: dropped
    assert np.array_equal(cells.numpy(), expected_cells) and (expected_cells == 256 * 256).sum() == 20  # d = 50.0 .. 59.5


def test_cells_match_the_conventions_and_drop_what_lies_outside():
    gen = np.random.default_rng(0)
    xy = gen.uniform(-53.0, 53.0, size=(4000, 2))
    edges = GRID_256.x0 + GRID_256.resolution * gen.integers(-2, 259, size=(600, 2)).astype(float)
    # just below the lower edges: BEVFusion's truncation towards zero would keep these in cell 0
    below = np.stack([np.full(50, GRID_256.x0 - 0.2), gen.uniform(-50, 50, 50)], 1)
    xy = np.concatenate([xy, edges, below])
    z = np.concatenate([gen.uniform(-12.0, 12.0, len(xy) - 100), np.full(50, -10.0), np.full(50, 10.0)])
    gen.shuffle(z)
    points = np.concatenate([xy, z[:, None]], 1)
    got = cell_index(torch.from_numpy(points), GRID_256, (-10.0, 10.0), 1).numpy()
    i, j, inside = GRID_256.metric_to_index(points[:, 0], points[:, 1])
    inside &= (z >= -10.0) & (z < 10.0)
    expected = np.where(inside, i * 256 + j, 256 * 256)
    assert np.array_equal(got, expected)
    assert (got[4600:4650] == 256 * 256).all()
    assert (~inside).sum() > 500 and inside.sum() > 2000
    # several z bins: k * 256^2 + i * 256 + j
    got4 = cell_index(torch.from_numpy(points), GRID_256, (-10.0, 10.0), 4).numpy()
    kz = np.floor((z + 10.0) / 5.0).astype(int)
    assert np.array_equal(got4, np.where(inside, (kz * 256 + i) * 256 + j, 4 * 256 * 256))


def numpy_lss(batch: dict, depth_logits: np.ndarray, context: np.ndarray) -> np.ndarray:
    """Independent lift-splat: numpy float64 frustum, conventions cells, the outer product held
    whole and summed with np.add.at. depth_logits (N_cam, D, Hf, Wf), context (N_cam, C, Hf, Wf)."""
    c = context.shape[1]
    out = np.zeros((256 * 256 + 1, c))
    for cam in range(6):
        points = numpy_lift_points(batch, cam).reshape(-1, 3)  # (D * P, 3)
        i, j, inside = GRID_256.metric_to_index(points[:, 0], points[:, 1])
        inside &= (points[:, 2] >= -10.0) & (points[:, 2] < 10.0)
        cells = np.where(inside, i * 256 + j, 256 * 256)
        logits = depth_logits[cam].reshape(LSS.depth_bins, -1)
        probs = np.exp(logits - logits.max(0)) / np.exp(logits - logits.max(0)).sum(0)
        outer = probs[:, :, None] * context[cam].reshape(c, -1).T[None]  # (D, P, C)
        np.add.at(out, cells, outer.reshape(-1, c))
    return out[:-1].reshape(256, 256, c).transpose(2, 0, 1)


def test_lss_transform_equals_a_numpy_lift_splat():
    batch = augmented_batch()
    torch.manual_seed(0)
    cfg = ViewTransformConfig(out_channels=3)
    module = LSSTransform(5, cfg).double()
    features = torch.randn(6, 5, *FEATURES, dtype=torch.float64)
    with torch.no_grad():
        got = module(features, batch["intrinsics"], batch["image_transform"], batch["cam_to_ref"], IMAGE)
        logits = module.depth_net(features).numpy()
    assert got.shape == (1, 3, 256, 256) and got.dtype == torch.float64
    expected = numpy_lss(batch, logits[:, : cfg.depth_bins], logits[:, cfg.depth_bins :])
    np.testing.assert_allclose(got[0].numpy(), expected, rtol=1e-9, atol=1e-12)
    # points beyond the grid are dropped: the kept mass is less than one per pixel
    ones = np.ones_like(logits[:, cfg.depth_bins :][:, :1])
    mass = numpy_lss(batch, logits[:, : cfg.depth_bins], ones).sum()
    assert 0.2 * 6 * 48 < mass < 0.99 * 6 * 48


def test_lss_batches_samples_apart_and_reads_every_parameter():
    """Two samples with different cameras give each its own map (no mixing through the flat
    cell index), and a backward reaches the depth net."""
    b1, b2 = augmented_batch(), synthetic_batch(1, IMAGE, 0)
    both = {k: torch.cat([b1[k], b2[k]]) for k in ("intrinsics", "image_transform", "cam_to_ref")}
    torch.manual_seed(0)
    module = LSSTransform(4, ViewTransformConfig(out_channels=2))
    features = torch.randn(12, 4, *FEATURES)
    joint = module(features, both["intrinsics"], both["image_transform"], both["cam_to_ref"], IMAGE)
    for s, single in enumerate((b1, b2)):
        alone = module(features[6 * s : 6 * s + 6], single["intrinsics"], single["image_transform"], single["cam_to_ref"], IMAGE)
        torch.testing.assert_close(joint[s : s + 1], alone, rtol=1e-5, atol=1e-6)
    joint.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def test_lss_geometry_and_splat_run_in_float32_under_autocast(monkeypatch):
    seen = []
    original = lss.splat

    def recording(depth_probs, context, cells, n_cells, **kwargs):
        seen.append((depth_probs.dtype, context.dtype, torch.is_autocast_enabled("cpu")))
        return original(depth_probs, context, cells, n_cells, **kwargs)

    monkeypatch.setattr(lss, "splat", recording)
    batch = synthetic_batch(1, IMAGE, 0)
    torch.manual_seed(0)
    module = LSSTransform(8, ViewTransformConfig(out_channels=4)).eval()
    features = torch.randn(6, 8, *FEATURES)
    with torch.no_grad():
        fp32 = module(features, batch["intrinsics"], batch["image_transform"], batch["cam_to_ref"], IMAGE)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            amp = module(features, batch["intrinsics"], batch["image_transform"], batch["cam_to_ref"], IMAGE)
    assert seen[1] == (torch.float32, torch.float32, False)
    error = float((amp.float() - fp32).norm() / fp32.norm())
    assert error < 0.02, error


# --------------------------------------------------------------------------- the authors' neck and attention


def test_lssfpn_concatenates_upsampled_coarse_after_fine_and_mixes_1x1_then_3x3():
    """Against the authors' recipe written out with functional ops (eval-mode BatchNorm)."""
    torch.manual_seed(0)
    neck = LSSFPN([6, 10, 14], 8).eval()
    with torch.no_grad():
        for m in neck.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2.0)
                m.weight.normal_()
                m.bias.normal_()
    feats = [torch.randn(2, 6, 8, 20), torch.randn(2, 10, 4, 10), torch.randn(2, 14, 2, 5)]

    def conv_bn_relu(block, x):
        conv, bn = block[0], block[1]
        x = F.conv2d(x, conv.weight, None, padding=conv.padding)
        return F.relu(F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps))

    def step(level, fine, coarse):
        up = F.interpolate(coarse, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        return conv_bn_relu(neck.smooth[level], conv_bn_relu(neck.lateral[level], torch.cat([fine, up], 1)))

    with torch.no_grad():
        got = neck(feats)
        level1 = step(1, feats[1], feats[2])
        level0 = step(0, feats[0], level1)
    assert [g.shape for g in got] == [(2, 8, 8, 20), (2, 8, 4, 10)]
    torch.testing.assert_close(got[0], level0)
    torch.testing.assert_close(got[1], level1)
    # parameters: 1x1 convs over (6 + 8) and (10 + 14) inputs, two 3x3, no conv bias, BN affine
    assert sum(p.numel() for p in neck.parameters()) == (14 * 8 + 24 * 8 + 2 * 9 * 8 * 8) + 4 * 2 * 8


def test_full_lssfpn_has_the_authors_counts_and_mmcv_init():
    torch.manual_seed(0)
    neck = LSSFPN([128, 256, 512], 256)
    assert sum(p.numel() for p in neck.parameters()) == 1_476_608
    for conv in (neck.lateral[0][0], neck.lateral[1][0], neck.smooth[0][0]):  # Kaiming normal, fan_out, ReLU
        fan_out = conv.out_channels * conv.kernel_size[0] * conv.kernel_size[1]
        assert abs(float(conv.weight.detach().std()) / math.sqrt(2.0 / fan_out) - 1.0) < 0.02
        assert conv.bias is None


def test_fpa_is_residual_deformable_attention_only():
    torch.manual_seed(0)
    cfg = DeformableConfig(kind="fpa", layers=2, heads=2, points=3)
    fpa = FeaturePyramidAttention(8, cfg, levels=2).eval()
    assert {name.split(".")[0] for name, _ in fpa.named_parameters()} == {"blocks"}  # no embeddings, norms, FFN
    with torch.no_grad():
        for p in fpa.parameters():
            p.add_(0.2 * torch.randn_like(p))
    feats = [torch.randn(2, 8, 4, 6), torch.randn(2, 8, 2, 3)]
    shapes = [(4, 6), (2, 3)]
    with torch.no_grad():
        got = fpa(feats)
        x = torch.cat([f.flatten(2).transpose(1, 2) for f in feats], 1)
        ref = reference_points(shapes, torch.device("cpu")).unsqueeze(0).expand(2, -1, -1)
        for block in fpa.blocks:
            x = x + block(x, x, ref, shapes)
    torch.testing.assert_close(got[0], x[:, :24].transpose(1, 2).reshape(2, 8, 4, 6))
    torch.testing.assert_close(got[1], x[:, 24:].transpose(1, 2).reshape(2, 8, 2, 3))
    # the stride-8 level (the one LSS lifts) reads the stride-16 level
    with torch.no_grad():
        assert not torch.allclose(fpa([feats[0], feats[1] + 1.0])[0], got[0])
    # dropout (mmcv's 0.1) on the attention output in training only
    fpa.train()
    torch.manual_seed(1)
    with torch.no_grad():
        assert not torch.allclose(fpa(feats)[0], got[0])


def test_full_fpa_block_has_the_authors_parameter_count():
    cfg = preset("full").deformable
    assert (cfg.kind, cfg.layers, cfg.heads, cfg.points, cfg.dropout) == ("fpa", 2, 8, 8, 0.1)
    block = MSDeformAttention(256, cfg.heads, 2, cfg.points)
    assert sum(p.numel() for p in block.parameters()) == 230_272
