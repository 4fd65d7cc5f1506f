"""``car1 prepare --image-format original|jpeg`` and the loader's DCT-scaled decode.

References: a hand computation (a linear ramp averaged over any symmetric footprint is its
value at the footprint's centre), OpenCV's INTER_AREA resize, the dataroot's own files and
the devkit's intrinsics and box corners, and, between the two formats, each other.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import simplejpeg

from car1_data.training.augment import decode_eighths, image_pixel_transform
from car1_data.conventions import CAMERA_ORDER
from car1_data.nuscenes.images import (
    SIMD_EIGHTHS,
    covering_eighths,
    dct_eighths,
    decode_scaled,
    scale_matrix,
    stored_image_size,
    stored_jpeg,
)
from tests.conftest import real_source

W, H = 1600, 900
SAMPLES = 3


def _grey_jpeg(values: np.ndarray) -> bytes:
    image = np.repeat(np.clip(np.round(values), 0, 255).astype(np.uint8)[..., None], 3, axis=-1)
    return simplejpeg.encode_jpeg(image, quality=100, colorspace="RGB", colorsubsampling="420")


PERIOD = 97.3  # px: many periods across the image, no alignment with the 8-px blocks


@pytest.mark.parametrize("eighths", [4, 5, 6, 7])
def test_dct_scaled_decode_is_the_edge_aligned_scaling_by_m_over_8(eighths):
    """Decoded pixel centre j sits at original u = (j + 0.5) * 8/M - 0.5 (edges on edges), in
    both axes, with ceil(size * M/8) pixels: 1000x563 at 5/8, the last row a half row whose
    centre is the original's bottom edge and whose value is the original's bottom row.

    Measured by the phase of a sinusoid (period 97.3 px, amplitude 100): the footprint of a
    decoded pixel barely attenuates it, so its phase gives the pixel's position (a linear ramp
    would do too, were its integer rounding not biased against the 8-px blocks)."""
    s = eighths / 8
    for axis in ("u", "v"):
        n = W if axis == "u" else H
        profile = 128 + 100 * np.sin(2 * np.pi * np.arange(n) / PERIOD)
        values = np.broadcast_to(profile[None, :] if axis == "u" else profile[:, None], (H, W))
        image = decode_scaled(_grey_jpeg(values), (W, H), eighths)[..., 1].astype(np.float64)
        assert image.shape == (math.ceil(H * s), math.ceil(W * s))
        line = image[:-1, :-1].mean(axis=0 if axis == "u" else 1)  # the half row checked below
        hypothesis = np.linalg.solve(scale_matrix(s, s), np.stack([np.arange(len(line))] * 2 + [np.ones(len(line))]))[0]
        t = 2 * np.pi * hypothesis / PERIOD
        (a, b, c), *_ = np.linalg.lstsq(np.stack([np.sin(t), np.cos(t), np.ones_like(t)], 1), line, rcond=None)
        shift_px = np.arctan2(b, a) * PERIOD / (2 * np.pi)  # where the decoded pixels really are, minus the hypothesis
        assert abs(shift_px) < 0.02, (axis, shift_px)  # measured ~0.002; corner-aligned would be 0.5 * (8/M - 1) = 0.3 at 5/8
        assert np.hypot(a, b) == pytest.approx(100, abs=0.5)
        if axis == "v" and H * eighths % 8:
            # the half row: original rows past 899 are the encoder's copies of row 899
            assert np.abs(image[-1] - np.round(profile[-1])).max() <= 2.0


def test_stored_sizes_and_decode_scales():
    assert stored_image_size(W, H, 0.625) == (1000, 563)  # 562.5 rounded up, as libjpeg-turbo returns
    assert stored_image_size(W, H, 0.5) == (800, 450)
    assert stored_image_size(W, H, 0.6) == (960, 540)  # not a multiple of 1/8: resized
    assert dct_eighths(0.625) == 5 and dct_eighths(0.6) is None and dct_eighths(1.0) == 8
    assert [covering_eighths(x) for x in (0.1, 0.125, 0.47, 0.5, 0.5475, 0.625, 0.7, 1.0, 1.3)] == [1, 1, 4, 4, 5, 5, 6, 8, 8]
    # the CPU warp's choice: libjpeg-turbo's SIMD scales only (its 5/8..7/8 decode slower than the full size)
    assert [covering_eighths(x, SIMD_EIGHTHS) for x in (0.1, 0.2, 0.47, 0.5, 0.5475, 0.625, 0.8)] == [1, 2, 4, 4, 8, 8, 8]
    assert decode_eighths(0.47, (1.0, 1.0), fastest=True) == 4 and decode_eighths(0.47, (0.625, 0.625), fastest=True) == 8
    assert decode_eighths(0.625, (1.0, 1.0)) == 5 and decode_eighths(0.5475, (0.625, 0.625)) == 8


def _textured_jpeg(path: Path) -> None:
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 60, (H, W, 3)).astype(np.float32)
    image = np.clip(cv2.GaussianBlur(noise, (0, 0), 6) * 8 + 128, 0, 255).astype(np.uint8)
    path.write_bytes(simplejpeg.encode_jpeg(image, quality=95, colorsubsampling="420"))


@pytest.mark.parametrize("scale", [0.625, 0.6, 0.3])
def test_jpeg_format_equals_an_area_resize_at_the_exact_scale(tmp_path, scale):
    """The stored image (DCT-scaled decode, or decode + resize) against cv2.INTER_AREA of the
    full decode to the same exact scale; the matrix returned is that scale."""
    path = tmp_path / "cam.jpg"
    _textured_jpeg(path)
    blob, size, original_to_stored = stored_jpeg(str(path), (W, H), "jpeg", scale, 95)
    stored = simplejpeg.decode_jpeg(blob.tobytes(), "RGB")
    assert (stored.shape[1], stored.shape[0]) == size == stored_image_size(W, H, scale)
    full = simplejpeg.decode_jpeg(path.read_bytes(), "RGB")
    if dct_eighths(scale):  # exact 5/8 needs whole pixels: compare the top 896 rows (560 stored rows)
        rows = H - H % 8
        reference = cv2.resize(full[:rows], (size[0], rows * dct_eighths(scale) // 8), interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(original_to_stored, scale_matrix(scale, scale))
    else:
        reference = cv2.resize(full, size, interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(original_to_stored, scale_matrix(size[0] / W, size[1] / H))
    psnr = cv2.PSNR(np.ascontiguousarray(stored[: reference.shape[0]]), reference)
    assert psnr > 33, psnr
    # the check can fail: the same comparison one stored pixel off is far worse
    assert cv2.PSNR(np.ascontiguousarray(stored[: reference.shape[0]]), np.roll(reference, 1, axis=1)) < psnr - 4
    original, _, identity = stored_jpeg(str(path), (W, H), "original", scale, 95)
    assert original.tobytes() == path.read_bytes() and np.array_equal(identity, np.eye(3))


# --------------------------------------------------------------------------- stores of both formats


def _format_stores(source, tmp_path_factory) -> dict[str, Path]:
    from car1_data.store.prepare import PrepareOptions, prepare

    out = tmp_path_factory.mktemp("image_format")
    stores = {}
    for image_format in ("original", "jpeg"):
        (summary,) = prepare(PrepareOptions(dataroot=str(source.dataroot), version=source.version, split=source.split,
                                            out=str(out / image_format), limit=SAMPLES, radar_sweeps=1, workers=1,
                                            progress=False, image_format=image_format))
        stores[image_format] = Path(summary.path)
    return stores


@pytest.fixture(scope="module")
def format_stores(source, tmp_path_factory) -> dict[str, Path]:
    return _format_stores(source, tmp_path_factory)


@pytest.fixture(scope="module")
def real_format_stores(tmp_path_factory) -> dict[str, Path]:
    source = real_source("the test needs real image texture: on the synthetic world's smoother images a one-pixel shift "
                         "moves the pixels by less than twice what re-encoding does (measured 1.5 vs 1.1 grey levels)")
    return _format_stores(source, tmp_path_factory)


def test_stores_hold_the_files_or_5_8_images_with_their_intrinsics(format_stores, source_nusc):
    import zarr

    from car1_data.store.layout import decode_token, read_car1_attrs

    expected = {"original": ([1600, 900], [1.0, 1.0]), "jpeg": ([1000, 563], [0.625, 0.625])}
    for image_format, store in format_stores.items():
        meta = read_car1_attrs(store)
        assert (meta["image_format"], meta["image_size"], meta["stored_image_scale"]) == (image_format, *expected[image_format])
        group = zarr.open_group(str(store), mode="r")
        S = scale_matrix(*meta["stored_image_scale"])
        for row in range(SAMPLES):
            record = source_nusc.get("sample", decode_token(group["sample/token"][row]))
            for cam, channel in enumerate(CAMERA_ORDER):
                sd = source_nusc.get("sample_data", record["data"][channel])
                K = np.array(source_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"])
                np.testing.assert_allclose(group["camera/intrinsics"][row, cam], S @ K, rtol=1e-12)
                blob = group["camera/jpeg"][row, cam, : group["camera/jpeg_size"][row, cam]]
                if image_format == "original":  # the file itself, byte for byte
                    assert blob.tobytes() == (Path(source_nusc.dataroot) / sd["filename"]).read_bytes()
                else:
                    assert simplejpeg.decode_jpeg_header(blob.tobytes())[:2] == (563, 1000)


def _box_corners_ref(group, row: int) -> np.ndarray:
    """(n, 8, 3) corners of a store row's boxes in ref, from centre, (w, l, h) and yaw by hand."""
    count = int(group["boxes/count"][row])
    centre = group["boxes/center"][row, :count].astype(np.float64)
    w, l, h = group["boxes/size"][row, :count].astype(np.float64).T
    yaw = group["boxes/yaw"][row, :count].astype(np.float64)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) / 2
    local = signs[None] * np.stack([l, w, h], -1)[:, None, :]  # x along the heading
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + centre[:, None, :]


def _project(points: np.ndarray, cam_to_ref: np.ndarray, AK: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref_to_cam = np.linalg.inv(cam_to_ref)
    p = points @ ref_to_cam[:3, :3].T + ref_to_cam[:3, 3]
    pix = p @ AK.T
    return pix[:, :2] / pix[:, 2:], p[:, 2]


def test_box_corners_project_through_AK_to_the_same_pixels_in_both_formats(format_stores):
    """Same draws, different stored images, decode scales and A: A·K maps a box corner to the
    same network pixel in both formats and both image paths, and to where the augmentation
    puts the corner's pixel in the original 1600x900 image (K of the original, A of an
    unscaled 1600x900 image)."""
    import zarr

    from car1_data.training.dataset import Car1Dataset

    datasets = {(fmt, warp): Car1Dataset(format_stores[fmt], augment=True, seed=5, warp_images=warp)
                for fmt, warp in (("original", True), ("original", False), ("jpeg", True))}
    group = zarr.open_group(str(format_stores["original"]), mode="r")
    checked = 0
    for epoch, index in ((0, 0), (2, 2)):
        samples = {key: d[(epoch, index)] for key, d in datasets.items()}
        first = samples["original", True]
        M = first["bev_transform"].astype(np.float64)
        corners = _box_corners_ref(group, int(datasets["original", True].rows[index])).reshape(-1, 3)
        moved = corners @ M[:3, :3].T + M[:3, 3]
        for cam in range(len(CAMERA_ORDER)):
            params_A = image_pixel_transform(_params_of(datasets["original", True], epoch, index, cam), (W, H),
                                             image_scale=(1.0, 1.0))
            K_original = group["camera/intrinsics"][int(datasets["original", True].rows[index]), cam]
            reference, depth = _project(moved, first["cam_to_ref"][cam].astype(np.float64), params_A @ K_original)
            front = depth > 1.0
            for key, sample in samples.items():
                AK = sample["image_transform"][cam].astype(np.float64) @ sample["intrinsics"][cam].astype(np.float64)
                ours, _ = _project(moved, sample["cam_to_ref"][cam].astype(np.float64), AK)
                assert np.abs(ours - reference)[front].max() < 0.5, (key, cam)  # float32 A, K: ~1e-3 px
            checked += int(front.sum())
    assert checked > 100
    # K (and, where the decode scales differ, A) differ between the formats while A·K agrees
    assert np.abs(samples["original", True]["intrinsics"] - samples["jpeg", True]["intrinsics"]).max() > 10


def _params_of(dataset, epoch: int, index: int, cam: int):
    """The image augmentation the dataset drew for (epoch, index, cam), drawn again in the
    dataset's documented order (BEV first, then cameras in CAMERA_ORDER)."""
    from car1_data.training.augment import sample_bev_augmentation, sample_image_augmentation

    rng = dataset.rng(index, epoch)
    sample_bev_augmentation(rng, dataset.bev_aug)
    params = [sample_image_augmentation(rng, dataset.image_aug) for _ in CAMERA_ORDER]
    return params[cam]


def test_network_images_agree_between_formats(real_format_stores):
    """Pixel statistics of the network images: the original files decoded at the smallest
    covering M/8 vs prepare's 5/8 re-encoded images, eval and train draws, the CPU warp and
    the device warp (grid_sample)."""
    import torch

    from car1_data.training.dataset import Car1Dataset
    from car1_data.training.device_images import finish_images
    from car1_data.training.loader import collate

    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1) * 255
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1) * 255
    for augment in (False, True):
        images = {}
        for fmt, store in real_format_stores.items():
            cpu = Car1Dataset(store, augment=augment, seed=8, image_dtype="uint8")
            images[fmt, "cpu"] = np.stack([cpu[(1, i)]["images"] for i in range(2)]).astype(np.float64)
        if augment:  # the device warp of the original files, decoded at 5/8
            device = Car1Dataset(real_format_stores["original"], augment=True, seed=8, warp_images=False)
            batch = finish_images(collate([device[(1, i)] for i in range(2)]), device.image_aug.final_size)
            images["original", "device"] = (batch["images"] * std + mean).numpy().astype(np.float64)
        reference = images["jpeg", "cpu"]
        for key, image in images.items():
            channel_mean = (image - reference).mean(axis=(0, 1, 3, 4))
            difference = np.abs(image - reference).mean()
            assert np.abs(channel_mean).max() < 0.5, (augment, key, channel_mean)  # measured <= 0.07
            assert np.abs(image.std() / reference.std() - 1) < 0.01, (augment, key)  # measured <= 0.002
            assert difference < 2.5, (augment, key, difference)  # measured ~1.1 grey levels: q95 re-encoding, other decode scales
        # the check can fail: a one-pixel shift of the same images moves them by more than that
        shifted = np.roll(reference, 1, axis=-1)
        assert np.abs(shifted - reference).mean() > 2 * np.abs(images["original", "cpu"] - reference).mean()


def test_unknown_image_format_is_one_clear_line():
    from car1_data.errors import Car1InputError
    from car1_data.store.prepare import PrepareOptions

    with pytest.raises(Car1InputError, match=r"^--image-format png: choose original or jpeg$"):
        PrepareOptions(dataroot="d", version="v", split="val", out="o", image_format="png").validate()
    # the format is a content option: a store made with the other one is not resumed as if it were the same
    a = PrepareOptions(dataroot="d", version="v", split="val", out="o", image_format="original")
    b = PrepareOptions(dataroot="d", version="v", split="val", out="o", image_format="jpeg")
    assert a.content_options()["image_format"] == "original" and a.options_hash() != b.options_hash()
