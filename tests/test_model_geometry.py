"""Projection lifting (view.kind "projection") geometry and grid alignment of the network against the
conventions module (LSS: tests/test_model_lss.py)."""
from __future__ import annotations

import numpy as np
import torch

from car1_data.conventions import CAMERA_ORDER, GRID_200, GRID_256
from car1_model.network.config import ViewTransformConfig
from car1_model.network.geometry import bev_cell_centres, bev_cell_index, z_bin_centres
from car1_model.network.heads import GridResample
from car1_model.network.synthetic import synthetic_batch
from car1_model.network.view_transform import ViewTransform
from test_model_car1 import one_torch_thread  # noqa: F401  (autouse: one torch thread on the shared cores)

IMAGE = (64, 160)  # stride-8 features: 8 x 20
STRIDE = 8
CFG = ViewTransformConfig(kind="projection", z_bins=4, z_range=(-3.0, 5.0), lift_channels=1, out_channels=4)
FRONT, FRONT_LEFT = CAMERA_ORDER.index("CAM_FRONT"), CAMERA_ORDER.index("CAM_FRONT_LEFT")


def project(batch: dict, cam: int, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference projection in float64: (u, v, depth) of (N, 3) ref points in camera ``cam``."""
    ref_to_cam = np.linalg.inv(batch["cam_to_ref"][0, cam].double().numpy())
    pixel = batch["image_transform"][0, cam].double().numpy() @ batch["intrinsics"][0, cam].double().numpy()
    p = xyz @ ref_to_cam[:3, :3].T + ref_to_cam[:3, 3]
    uvw = p @ pixel.T
    return uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2], p[:, 2]


def visible(u, v, depth) -> np.ndarray:
    h, w = IMAGE
    return (depth >= 1) & (depth <= 60) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)


def voxel(i: int, j: int, k: int) -> np.ndarray:
    x, y = GRID_256.index_to_metric(i, j)
    return np.array([[float(x), float(y), float(z_bin_centres(CFG.z_range, CFG.z_bins)[k])]])


def aim_at_feature_pixel(batch: dict, cam: int, point: np.ndarray) -> tuple[int, int]:
    """Shift camera ``cam``'s image transform A so ``point`` projects exactly onto the centre of a
    stride-8 feature pixel; returns that feature pixel (row, col)."""
    u, v, _ = project(batch, cam, point)
    row, col = int((v[0] + 0.5) // STRIDE), int((u[0] + 0.5) // STRIDE)
    shift = np.eye(3)
    shift[0, 2] = col * STRIDE + (STRIDE - 1) / 2 - u[0]
    shift[1, 2] = row * STRIDE + (STRIDE - 1) / 2 - v[0]
    a = shift @ batch["image_transform"][0, cam].double().numpy()
    batch["image_transform"][0, cam] = torch.from_numpy(a).float()
    return row, col


def lift(batch: dict, features: torch.Tensor) -> torch.Tensor:
    vt = ViewTransform(1, CFG)
    with torch.no_grad():
        out = vt.lift(features, batch["intrinsics"], batch["image_transform"], batch["cam_to_ref"], IMAGE)
    return out.view(CFG.z_bins, GRID_256.size, GRID_256.size)


def all_voxels() -> np.ndarray:
    x, y = GRID_256.cell_centers()
    z = z_bin_centres(CFG.z_range, CFG.z_bins).double().numpy()
    s = GRID_256.size
    return np.stack(
        [np.broadcast_to(x, (CFG.z_bins, s, s)), np.broadcast_to(y, (CFG.z_bins, s, s)), np.broadcast_to(z[:, None, None], (CFG.z_bins, s, s))],
        -1,
    ).reshape(-1, 3)


def test_feature_at_projection_lands_in_its_cell_and_only_on_its_ray():
    batch = synthetic_batch(1, IMAGE, 0)
    i, j, k = 178, 128, 1  # 20.2 m ahead, 0.2 m left, z = 0: only CAM_FRONT sees it
    point = voxel(i, j, k)
    seen_by = [c for c in range(6) if visible(*project(batch, c, point))[0]]
    assert seen_by == [FRONT]
    row, col = aim_at_feature_pixel(batch, FRONT, point)
    features = torch.zeros(1, 6, 1, IMAGE[0] // STRIDE, IMAGE[1] // STRIDE)
    features[0, FRONT, 0, row, col] = 1.0
    volume = lift(batch, features)
    # The full feature arrives, undiluted by the five cameras that do not see the voxel.
    assert abs(float(volume[k, i, j]) - 1.0) < 1e-3
    # Every voxel that received anything projects into that feature pixel's bilinear footprint.
    lit = volume.flatten() > 1e-6
    u, v, depth = project(batch, FRONT, all_voxels()[lit.numpy()])
    centre_u, centre_v = col * STRIDE + 3.5, row * STRIDE + 3.5
    assert lit.sum() > 1  # a ray, not a point: depth is ambiguous for one camera
    assert (np.abs(u - centre_u) < STRIDE + 1e-3).all() and (np.abs(v - centre_v) < STRIDE + 1e-3).all()
    assert ((depth >= 1) & (depth <= 60)).all()


def test_two_cameras_triangulate_the_voxel():
    batch = synthetic_batch(1, IMAGE, 0)
    i, j, k = 161, 144, 1  # 13.4 m ahead, 6.6 m left: in the CAM_FRONT / CAM_FRONT_LEFT overlap
    point = voxel(i, j, k)
    # Move the two cameras apart (the synthetic rig shares one centre): rays cross at ~38 deg.
    batch["cam_to_ref"][0, FRONT, :2, 3] = torch.tensor([1.5, 1.0])
    batch["cam_to_ref"][0, FRONT_LEFT, :2, 3] = torch.tensor([8.0, -4.0])
    assert [c for c in range(6) if visible(*project(batch, c, point))[0]] == [FRONT_LEFT, FRONT]
    features = torch.zeros(1, 6, 1, IMAGE[0] // STRIDE, IMAGE[1] // STRIDE)
    for cam in (FRONT, FRONT_LEFT):
        row, col = aim_at_feature_pixel(batch, cam, point)
        features[0, cam, 0, row, col] = 1.0
    volume = lift(batch, features)
    flat = int(volume.flatten().argmax())
    assert np.unravel_index(flat, volume.shape) == (k, i, j)
    assert abs(float(volume[k, i, j]) - 1.0) < 1e-3
    # Where both cameras see a voxel, more than one half means both rays contribute: that
    # happens only around the crossing, while each ray alone is lit for tens of metres.
    xyz, values = all_voxels(), volume.flatten().numpy()
    seen_by_both = visible(*project(batch, FRONT, xyz)) & visible(*project(batch, FRONT_LEFT, xyz))
    crossing = seen_by_both & (values > 0.5 + 1e-3)
    assert np.linalg.norm(xyz[crossing] - point, axis=1).max() < 3.0
    one_ray = seen_by_both & (values > 1e-6) & ~crossing
    assert np.linalg.norm(xyz[one_ray] - point, axis=1).max() > 10.0


def test_lifting_is_the_mean_over_seeing_cameras():
    """Constant features per camera against a float64 numpy visibility reference: checks the
    depth limits, the image bounds, the inverse of cam_to_ref and the averaging."""
    batch = synthetic_batch(1, IMAGE, 0)
    # A non-trivial image transform (a 0.9 zoom about a shifted centre) on every camera.
    zoom = torch.tensor([[0.9, 0.0, 9.0], [0.0, 0.9, 2.0], [0.0, 0.0, 1.0]])
    batch["image_transform"] = zoom @ batch["image_transform"]
    values = torch.arange(1.0, 7.0)
    features = values.view(1, 6, 1, 1, 1).expand(1, 6, 1, IMAGE[0] // STRIDE, IMAGE[1] // STRIDE).contiguous()
    volume = lift(batch, features).flatten().numpy()
    xyz = all_voxels()
    total, count = np.zeros(len(xyz)), np.zeros(len(xyz))
    for cam in range(6):
        seen = visible(*project(batch, cam, xyz))
        total += seen * float(values[cam])
        count += seen
    expected = total / np.maximum(count, 1)
    assert count.max() == 2 and (count == 0).any() and (count == 1).any()
    mismatch = np.abs(volume - expected) > 1e-4
    # Only voxels within float32 rounding of an image edge or depth limit may differ.
    assert mismatch.mean() < 1e-4, mismatch.sum()


def test_head_resampling_reads_200_grid_cell_centres():
    # Bilinear sampling of a linear field is exact: sampling the 256 grid's cell-centre x and y
    # must return exactly the 200 grid's cell-centre x and y.
    field = bev_cell_centres(GRID_256).permute(2, 0, 1).unsqueeze(0)  # (1, 2, 256, 256)
    got = GridResample(GRID_256, GRID_200)(field)[0]
    expected = bev_cell_centres(GRID_200).permute(2, 0, 1)
    torch.testing.assert_close(got, expected, rtol=0, atol=2e-5)


def test_radar_cell_index_matches_conventions():
    gen = np.random.default_rng(0)
    xy = gen.uniform(-60, 60, size=(5000, 2))
    edges = GRID_256.x0 + GRID_256.resolution * gen.integers(-3, 260, size=(500, 2))  # exactly on cell edges
    xy = np.concatenate([xy, edges])
    i, j, inside = bev_cell_index(GRID_256, torch.from_numpy(xy))
    ri, rj, rinside = GRID_256.metric_to_index(xy[:, 0], xy[:, 1])
    assert np.array_equal(inside.numpy(), rinside)
    assert np.array_equal(i.numpy()[rinside], ri[rinside]) and np.array_equal(j.numpy()[rinside], rj[rinside])
