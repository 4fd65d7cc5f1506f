"""The dataset and loader on a store prepared from the synthetic world (``synth_source``):
stored masks reproduced and permuted exactly, geometry consistent with image content,
radar velocities rotated, seeding independent of workers, DistributedSampler, flat memory."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import simplejpeg
import torch

from car1_data.training.augment import ImageAugParams, denormalise_to_rgb, image_pixel_transform, warp_image
from car1_data.conventions import GRID_200, GRID_256, RADAR_FEATURE_NAMES, RADAR_POINT_COLUMNS
from car1_data.training.dataset import Car1Dataset
from car1_data.errors import Car1InputError
from car1_data.nuscenes.images import decode_scaled, scale_matrix
from car1_data.training.loader import collate, make_loader
from car1_data.nuscenes.radar_accumulate import encode_radar_features
from car1_data.store.layout import open_store

STORE_SAMPLES = 10
COL = {name: k for k, name in enumerate(RADAR_POINT_COLUMNS)}
FEAT = {name: k for k, name in enumerate(RADAR_FEATURE_NAMES)}


@pytest.fixture(scope="module")
def store(synth_source, tmp_path_factory) -> Path:
    from car1_data.store.prepare import PrepareOptions, prepare

    out = tmp_path_factory.mktemp("loader_store")
    (summary,) = prepare(PrepareOptions(dataroot=str(synth_source.dataroot), version=synth_source.version,
                                        split=synth_source.split, out=str(out), radar_sweeps=1, limit=STORE_SAMPLES,
                                        workers=2, progress=False))
    return Path(summary.path)


@pytest.fixture(scope="module")
def group(store):
    return open_store(store)


def stored_visibility(group, row: int, grid) -> np.ndarray:
    return np.asarray(group[f"bev/visibility_{grid.name}"][row])


def expected_labels(visibility_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """From a stored visibility map, written out independently of augment.py."""
    return (visibility_map >= 2).astype(np.float32), (visibility_map != 1).astype(np.float32)


# --------------------------------------------------------------------------- labels


def test_identity_rasterisation_reproduces_stored_masks(store, group) -> None:
    dataset = Car1Dataset(store)
    seen_ignored = 0
    for index in range(len(dataset)):
        row = int(dataset.rows[index])
        for grid in (GRID_200, GRID_256):
            target, valid = dataset.rasterise_labels(row, np.eye(4), grid)
            np.testing.assert_array_equal(target, np.asarray(group[f"bev/vehicle_{grid.name}"][row], dtype=np.float32))
            np.testing.assert_array_equal(valid, expected_labels(stored_visibility(group, row, grid))[1])
            seen_ignored += int((valid == 0).sum())
        sample = dataset[index]  # eval: identity M, labels read from the store
        np.testing.assert_array_equal(sample["target_200"][0], dataset.rasterise_labels(row, np.eye(4), GRID_200)[0])
    assert seen_ignored > 0  # the store has visibility-1 vehicles: the ignore mask is exercised


def _quarter_turn(k: int) -> np.ndarray:
    c, s = [1, 0, -1, 0][k % 4], [0, 1, 0, -1][k % 4]
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


SYMMETRIES = {
    "rot90": _quarter_turn(1), "rot180": _quarter_turn(2), "rot270": _quarter_turn(3),
    "flip_x": np.diag([-1.0, 1, 1, 1]), "flip_y": np.diag([1.0, -1, 1, 1]),
    "rot90_flip_x": _quarter_turn(1) @ np.diag([-1.0, 1, 1, 1]),
}


@pytest.mark.parametrize("name", list(SYMMETRIES))
def test_quarter_turns_and_flips_permute_stored_masks(store, group, name) -> None:
    """Grid cell centres are symmetric about the ego (c_k = -c_{n-1-k}), so M maps cell
    (i, j) onto another cell centre; the re-rasterised map is the stored one permuted."""
    M = SYMMETRIES[name]
    dataset = Car1Dataset(store)
    for row in dataset.rows[:4]:
        for grid in (GRID_200, GRID_256):
            n = grid.size
            i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
            # cell (i, j) has centre index coordinates (i - (n-1)/2, j - (n-1)/2); M maps them linearly
            a, b = i - (n - 1) / 2, j - (n - 1) / 2
            ni = (M[0, 0] * a + M[0, 1] * b + (n - 1) / 2).astype(int)
            nj = (M[1, 0] * a + M[1, 1] * b + (n - 1) / 2).astype(int)
            stored = stored_visibility(group, int(row), grid)
            permuted = np.zeros_like(stored)
            permuted[ni, nj] = stored[i, j]
            target, valid = dataset.rasterise_labels(int(row), M, grid)
            expected_target, expected_valid = expected_labels(permuted)
            np.testing.assert_array_equal(target, expected_target)
            np.testing.assert_array_equal(valid, expected_valid)
            assert target.sum() > 0


# --------------------------------------------------------------------------- geometry vs image content


def _network_points(sample: dict, cam: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """3D points in the augmented ref, built by casting rays through integer network pixels
    to random depths; returns (points (n, 3) in augmented ref, their network pixels (n, 2))."""
    h, w = sample["images"].shape[-2:]
    q = np.column_stack([rng.integers(0, w, 400), rng.integers(0, h, 400)]).astype(np.float64)
    AK = sample["image_transform"][cam].astype(np.float64) @ sample["intrinsics"][cam].astype(np.float64)
    rays = np.linalg.solve(AK, np.column_stack([q, np.ones(len(q))]).T).T
    p_cam = rays / rays[:, 2:] * rng.uniform(2, 40, (len(q), 1))
    p_ref = p_cam @ sample["cam_to_ref"][cam, :3, :3].astype(np.float64).T + sample["cam_to_ref"][cam, :3, 3]
    return p_ref, q


def _project(points_ref: np.ndarray, cam_to_ref: np.ndarray, K: np.ndarray) -> np.ndarray:
    ref_to_cam = np.linalg.inv(cam_to_ref)
    p_cam = points_ref @ ref_to_cam[:3, :3].T + ref_to_cam[:3, 3]
    pix = p_cam @ K.T
    return pix[:, :2] / pix[:, 2:]


def _colour_error(dataset: Car1Dataset, group, sample: dict, index: int, cam: int, seed: int,
                  K_for_stored: np.ndarray | None = None) -> float:
    """Mean |colour| difference between the network image at the augmented projection of 3D
    points and the stored image at their unaugmented projection."""
    row = int(dataset.rows[index])
    # the image as the loader decoded it: at M/8 of the stored size (the sample's K says which M)
    eighths = round(8 * float(sample["intrinsics"][cam][0, 0]) / dataset.tables.intrinsics[row, cam][0, 0])
    blob = group["camera/jpeg"][row, cam, : int(group["camera/jpeg_size"][row, cam])]
    stored = decode_scaled(blob.tobytes(), tuple(int(v) for v in group["camera/image_size"][row, cam]), eighths)
    p_aug, q = _network_points(sample, cam, np.random.default_rng(seed))
    # the net side: project with A·K and the augmented cam_to_ref (q by construction; checked)
    AK = sample["image_transform"][cam].astype(np.float64) @ sample["intrinsics"][cam].astype(np.float64)
    np.testing.assert_allclose(_project(p_aug, sample["cam_to_ref"][cam].astype(np.float64), AK), q, atol=2e-3)
    # the unaugmented side: undo M, project with K and the stored cam_to_ref
    M = sample["bev_transform"].astype(np.float64)
    p_ref = (np.linalg.inv(M) @ np.column_stack([p_aug, np.ones(len(p_aug))]).T).T[:, :3]
    K = scale_matrix(eighths / 8, eighths / 8) @ (dataset.tables.intrinsics[row, cam] if K_for_stored is None else K_for_stored)
    s = _project(p_ref, dataset.tables.cam_to_ref[row, cam], K).astype(np.float32)
    inside = (s[:, 0] >= 0) & (s[:, 0] <= stored.shape[1] - 1) & (s[:, 1] >= 0) & (s[:, 1] <= stored.shape[0] - 1)
    assert inside.sum() > 100
    colour_stored = cv2.remap(stored, s[inside, None, 0], s[inside, None, 1], cv2.INTER_LINEAR)[:, 0].astype(np.float64)
    net = denormalise_to_rgb(sample["images"][cam])
    qi = q[inside].astype(int)
    colour_net = net[qi[:, 1], qi[:, 0]]
    return float(np.abs(colour_net - colour_stored).mean())


COLOUR_TOLERANCE = 0.5  # mean |colour| difference, grey levels


def test_projection_with_AK_and_augmented_cameras_hits_the_same_colour(store, group) -> None:
    dataset = Car1Dataset(store, augment=True, seed=11)
    flips = set()
    for epoch, index in ((0, 0), (1, 3), (2, 7)):
        sample = dataset[(epoch, index)]
        for cam in range(6):
            flips.add(bool(sample["image_transform"][cam, 0, 0] < 0))
            error = _colour_error(dataset, group, sample, index, cam, seed=epoch * 10 + cam)
            assert error < COLOUR_TOLERANCE, (epoch, index, cam, error)  # measured ~0.01: same bilinear sample
    assert flips == {True, False}  # flipped and unflipped cameras both checked
    # the check can fail: a principal point 3 px off (a half-pixel convention slip is ~0.5 px) is
    # caught with a margin (measured 1.5-2.9 grey levels on the synthetic world's images)
    row = int(dataset.rows[0])
    K_shifted = dataset.tables.intrinsics[row, 1].copy()
    K_shifted[0, 2] += 3.0
    wrong = _colour_error(dataset, group, dataset[(0, 0)], 0, 1, seed=0, K_for_stored=K_shifted)
    assert wrong > 2 * COLOUR_TOLERANCE, wrong


def test_eval_image_is_the_fixed_resize_and_crop(store, group) -> None:
    dataset = Car1Dataset(store, augment=False)
    sample = dataset[2]
    row = int(dataset.rows[2])
    # A·K is the eval resize and crop of the original 1600x900 image with its own K, whatever the
    # store's scale and the loader's decode scale
    K_original = np.linalg.inv(scale_matrix(*group.attrs["car1"]["stored_image_scale"])) @ group["camera/intrinsics"][row]
    expected = image_pixel_transform(ImageAugParams(0.5475, (38, 172, 838, 492), False, 0.0), (1600, 900)) @ K_original
    AK = sample["image_transform"].astype(np.float64) @ sample["intrinsics"].astype(np.float64)
    np.testing.assert_allclose(AK, expected, rtol=1e-5, atol=1e-3)
    np.testing.assert_array_equal(sample["bev_transform"], np.eye(4, dtype=np.float32))
    assert sample["images"].shape == (6, 3, 320, 800)


def test_uint8_images_normalised_by_the_model_equal_the_float_images(store) -> None:
    from car1_model.network.image_backbone import normalise_images

    as_float = Car1Dataset(store, augment=True, seed=2)
    as_uint8 = Car1Dataset(store, augment=True, seed=2, image_dtype="uint8")
    for index in (0, 3):
        a, b = as_float[(1, index)], as_uint8[(1, index)]
        assert b["images"].dtype == np.uint8 and b["images"].shape == a["images"].shape
        np.testing.assert_allclose(normalise_images(torch.from_numpy(b["images"])).numpy(), a["images"], atol=2e-6)
        for key in ("image_transform", "cam_to_ref", "target_200", "valid_256", "radar_points"):
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(Car1InputError, match="image_dtype"):
        Car1Dataset(store, image_dtype="float16")


def test_device_warp_of_stored_images_equals_the_loader_warp(store, group) -> None:
    """warp_images=False ships the decoded stored JPEGs; finish_images (grid_sample with the
    same A) gives the loader's own network images within OpenCV's 1/32-pixel weight rounding."""
    from car1_data.conventions import IMAGENET_MEAN, IMAGENET_STD
    from car1_data.training.device_images import finish_images

    on_cpu = Car1Dataset(store, augment=True, seed=4, image_dtype="uint8")
    for_device = Car1Dataset(store, augment=True, seed=4, warp_images=False)
    samples = [for_device[(2, i)] for i in (0, 1)]
    row = int(for_device.rows[0])
    stored = samples[0]["stored_images"]
    # both formats ship 1000x563 for the train resize (up to 0.625 of 1600x900): 5/8 of the
    # original files, or prepare's 5/8 images whole
    assert "images" not in samples[0] and stored.shape == (6, 563, 1000, 3) and stored.dtype == np.uint8
    blob = np.asarray(group["camera/jpeg"][row, 3, : int(group["camera/jpeg_size"][row, 3])])
    reference = cv2.cvtColor(cv2.imdecode(blob, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    if reference.shape != stored[3].shape:  # the original file: libjpeg-turbo's 5/8 decode of it
        reference = simplejpeg.decode_jpeg(blob.tobytes(), "RGB", min_width=1000, min_height=563)
    np.testing.assert_array_equal(stored[3], reference)
    reference = collate([on_cpu[(2, i)] for i in (0, 1)])
    batch = collate(samples)
    for key in ("cam_to_ref", "target_200", "radar_points"):
        assert torch.equal(batch[key], reference[key]), key
    # the CPU path may decode a camera at another M/8 (its own resize), so A and K differ there; A·K does not
    torch.testing.assert_close(batch["image_transform"].double() @ batch["intrinsics"].double(),
                               reference["image_transform"].double() @ reference["intrinsics"].double(), rtol=1e-5, atol=1e-3)
    # the images: OpenCV's warp of the very images shipped, with the very A
    reference["images"] = torch.from_numpy(np.stack([
        [warp_image(s["stored_images"][cam], s["image_transform"][cam].astype(np.float64), (800, 320)).transpose(2, 0, 1)
         for cam in range(6)] for s in samples]))
    finished = finish_images(batch, (800, 320))
    assert "stored_images" not in finished and finished["images"].shape == (2, 6, 3, 320, 800)
    grey = finished["images"] * torch.tensor(IMAGENET_STD).view(3, 1, 1) * 255 + torch.tensor(IMAGENET_MEAN).view(3, 1, 1) * 255
    difference = (grey - reference["images"].float()).abs()
    assert float(difference.mean()) < 0.5 and float(difference.max()) < 6.0, (float(difference.mean()), float(difference.max()))
    # a wrong A is not within that: the flip of camera 0 undone
    wrong = dict(batch, image_transform=batch["image_transform"].clone())
    wrong["image_transform"][:, :, 0, 2] += 4.0  # four pixels to the right
    moved = finish_images(wrong, (800, 320))["images"] * torch.tensor(IMAGENET_STD).view(3, 1, 1) * 255
    assert float((moved + torch.tensor(IMAGENET_MEAN).view(3, 1, 1) * 255 - reference["images"].float()).abs().mean()) > 2.0


def test_batch_images_decoded_into_one_array_are_collated_without_a_copy(store) -> None:
    dataset = Car1Dataset(store, augment=True, seed=6, warp_images=False)
    keys = [(1, 0), (1, 4), (1, 2)]
    samples = dataset.__getitems__(keys)
    batch, reference = collate(samples), collate([dataset[k] for k in keys])
    assert np.shares_memory(batch["stored_images"].numpy(), samples[0]["stored_images"])
    for key, value in reference.items():
        assert (value == batch[key]) if key == "token" else torch.equal(value, batch[key]), key
    # rows of one array in another order are not taken for a stacked batch
    shuffled = [samples[1], samples[0], samples[2]]
    assert not np.shares_memory(collate(shuffled)["stored_images"].numpy(), samples[0]["stored_images"])
    assert torch.equal(collate(shuffled)["stored_images"][0], reference["stored_images"][1])


def test_decoder_gives_the_pixels_of_cv2_imdecode(store, group) -> None:
    """simplejpeg into a reused buffer vs OpenCV's decoder (both libjpeg-turbo, exact)."""
    dataset = Car1Dataset(store)
    for row in (0, 5):
        sizes = np.asarray(group["camera/jpeg_size"][row])
        blobs = np.asarray(group["camera/jpeg"][row])
        for cam in range(6):
            ours = dataset.decode_image(blobs[cam, : sizes[cam]], row, cam)
            reference = cv2.cvtColor(cv2.imdecode(blobs[cam, : sizes[cam]], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(ours, reference)
    broken = blobs[0, : sizes[0] // 3].copy()
    with pytest.raises(Car1InputError, match="cannot be decoded"):
        dataset.decode_image(broken, 5, 0)


# --------------------------------------------------------------------------- radar


def test_radar_rows_transformed_with_M_velocities_included(store, group) -> None:
    dataset = Car1Dataset(store, augment=True, seed=5, radar_filter="none")
    for index in range(3):
        sample = dataset[(0, index)]
        row = int(dataset.rows[index])
        count = int(group["radar/count"][row])
        raw = np.asarray(group["radar/points"][row, :count], dtype=np.float64)
        raw_features = encode_radar_features(raw.astype(np.float32)).astype(np.float64)  # before M
        M = sample["bev_transform"].astype(np.float64)
        points, features = sample["radar_points"], sample["radar_features"]
        assert len(points) == count > 0
        np.testing.assert_allclose(points[:, :3], raw[:, :3] @ M[:3, :3].T + M[:3, 3], atol=1e-3)
        for a, b in ((COL["vx_comp"], COL["vy_comp"]), (COL["vx"], COL["vy"])):
            np.testing.assert_allclose(points[:, [a, b]], raw[:, [a, b]] @ M[:2, :2].T, atol=1e-4)
        np.testing.assert_allclose(features[:, [FEAT["vx_comp"], FEAT["vy_comp"]]],
                                   raw_features[:, [FEAT["vx_comp"], FEAT["vy_comp"]]] @ M[:2, :2].T, atol=1e-4)
        np.testing.assert_array_equal(features[:, FEAT["rcs"]], raw_features[:, FEAT["rcs"]])
        np.testing.assert_array_equal(features[:, FEAT["vx_comp"]], points[:, COL["vx_comp"]])  # both copies agree
        np.testing.assert_array_equal(features[:, FEAT["vy_comp"]], points[:, COL["vy_comp"]])
        assert not np.allclose(M[:2, :2], np.eye(2))


def test_radar_filter_and_point_cap(store, group) -> None:
    unfiltered = Car1Dataset(store, radar_filter="none")
    devkit = Car1Dataset(store)  # CaR1's default: the devkit's keep-lists
    row = int(devkit.rows[0])
    points_all, features_all = unfiltered.radar(row, None)
    count = int(group["radar/count"][row])
    np.testing.assert_array_equal(points_all, np.asarray(group["radar/points"][row, :count]))
    np.testing.assert_array_equal(features_all, encode_radar_features(points_all))
    points_kept, _ = devkit.radar(row, None)
    expected = ((points_all[:, COL["invalid_state"]] == 0) & (points_all[:, COL["dyn_prop"]] <= 6)
                & (points_all[:, COL["ambig_state"]] == 3))
    np.testing.assert_array_equal(points_kept, points_all[expected])
    assert 0 < len(points_kept) < len(points_all)
    capped = Car1Dataset(store, radar_filter="none", max_radar_points=50)
    points_capped, _ = capped.radar(row, np.random.default_rng(0))
    assert len(points_capped) == 50 and np.isin(points_capped[:, 0], points_all[:, 0]).all()
    with pytest.raises(Car1InputError, match="radar_filter"):
        Car1Dataset(store, radar_filter="strict")


# --------------------------------------------------------------------------- seeding, loader


def _assert_batches_equal(first: list[dict], second: list[dict]) -> None:
    assert len(first) == len(second) > 0
    for a, b in zip(first, second):
        assert a["token"] == b["token"]
        for key, value in a.items():
            if key != "token":
                assert torch.equal(value, b[key]), key


def test_same_seed_epoch_index_same_batches_with_0_and_2_workers(store) -> None:
    dataset = Car1Dataset(store, augment=True, seed=7, sample_indices=range(6))
    batches = {}
    for workers in (0, 2):
        loader = make_loader(dataset, batch_size=3, num_workers=workers, seed=7)
        loader.set_epoch(1)
        batches[workers] = list(loader)
    _assert_batches_equal(batches[0], batches[2])
    batch = batches[0][0]
    assert batch["images"].shape == (3, 6, 3, 320, 800) and batch["images"].dtype == torch.float32
    assert batch["radar_offsets"].dtype == torch.int64 and int(batch["radar_offsets"][-1]) == len(batch["radar_points"])
    assert batch["target_256"].shape == (3, 1, 256, 256) and batch["cam_to_ref"].shape == (3, 6, 4, 4)
    # and the epoch matters: another epoch, other augmentations
    other = dataset[(2, 0)]
    assert not np.array_equal(other["bev_transform"], dataset[(1, 0)]["bev_transform"])


@pytest.mark.parametrize("warp_images", [True, False])
def test_thread_loader_gives_the_batches_of_the_in_process_loader(store, warp_images) -> None:
    """Threads share the dataset (scratch buffers are per thread): same batches, same order,
    over two epochs of a persistent pool; an epoch left early and a failing sample behave."""
    dataset = Car1Dataset(store, augment=True, seed=9, sample_indices=range(6), image_dtype="uint8",
                          warp_images=warp_images)
    reference = make_loader(dataset, batch_size=2, num_workers=0, seed=9)
    threaded = make_loader(dataset, batch_size=2, num_workers=3, seed=9, worker_type="thread")
    assert len(threaded) == len(reference) == 3
    for epoch in (1, 2):
        reference.set_epoch(epoch)
        threaded.set_epoch(epoch)
        _assert_batches_equal(list(reference), list(threaded))
    threaded.set_epoch(3)
    next(iter(threaded))  # left early: the next epoch starts clean
    threaded.set_epoch(1)
    reference.set_epoch(1)
    _assert_batches_equal(list(reference), list(threaded))
    threaded.close()
    broken = make_loader(Car1Dataset(store, sample_indices=range(4)), batch_size=2, num_workers=2, worker_type="thread")
    broken.dataset.tables.jpeg_size[broken.dataset.rows[3]] = 100  # this dataset's copy: a truncated JPEG in batch 2
    with pytest.raises(Car1InputError, match="cannot be decoded"):
        list(broken)
    with pytest.raises(Car1InputError, match="worker_type"):
        make_loader(dataset, batch_size=2, worker_type="fiber")


def test_a_thread_loader_collected_in_its_own_pool_thread_does_not_raise(store) -> None:
    """A failed batch's traceback can hold the last reference to the loader, so its __del__ may
    run in one of its pool's threads, which cannot join itself (seen under load as "Exception
    ignored in ThreadLoader.__del__ ... RuntimeError: cannot join current thread" after a
    one-line error); run there, it lets the threads finish instead."""
    loader = make_loader(Car1Dataset(store, sample_indices=range(4)), batch_size=2, num_workers=2, worker_type="thread")
    next(iter(loader))  # the pool is up
    pool = loader._pool
    pool.submit(loader.__del__).result()  # raised RuntimeError before
    assert loader._pool is None and pool._shutdown


def test_a_small_dev_shm_falls_back_to_loader_threads_with_a_warning(store, monkeypatch, capsys) -> None:
    """Worker processes hand batches over in /dev/shm: workers x (prefetch + 1) batches per
    process on the node. The need is the batch's bytes counted by hand (decoded stored images,
    what the GPU warp ships); with less free (a fake 64 MB, a container's default) the loader
    uses threads and says so in one line; with enough it keeps worker processes."""
    from car1_data.training import loader as loader_module
    from car1_data.training.loader import Car1Loader, ThreadLoader, shared_memory_need

    dataset = Car1Dataset(store, sample_indices=range(4), image_dtype="uint8", warp_images=False)
    sample = dataset[0]
    batch_bytes = 2 * (sample["stored_images"].nbytes + sum(sample[k].nbytes for k in (
        "intrinsics", "image_transform", "cam_to_ref", "bev_transform", "target_200", "valid_200", "target_256",
        "valid_256", "radar_points", "radar_features")))
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
    need = shared_memory_need(sample, 2, 4, 2, 8)
    assert need == 8 * (4 * 2 + 1) * batch_bytes and need > 64 * 2**20
    monkeypatch.setattr(loader_module, "shared_memory_free", lambda path="/dev/shm": 64 * 2**20)
    small = make_loader(dataset, batch_size=2, num_workers=4, seed=9)
    assert isinstance(small, ThreadLoader) and small.threads == 4
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "/dev/shm has 64 MiB free" in line and f"need ~{need / 2**20:.0f} MiB" in line and "--shm-size" in line
    monkeypatch.setattr(loader_module, "shared_memory_free", lambda path="/dev/shm": need)
    assert isinstance(make_loader(dataset, batch_size=2, num_workers=4, seed=9), Car1Loader)
    assert capsys.readouterr().err == ""
    small.close()


def test_distributed_sampler_shards_and_keeps_samples(store) -> None:
    dataset = Car1Dataset(store, augment=True, seed=3, sample_indices=range(8))
    single = make_loader(dataset, batch_size=2, num_workers=0, num_replicas=1, rank=0)
    ranks = [make_loader(dataset, batch_size=2, num_workers=0, num_replicas=2, rank=r) for r in (0, 1)]
    for loader in [single, *ranks]:
        loader.set_epoch(4)
    order = [key for key in single.sampler]
    shards = [[key for key in loader.sampler] for loader in ranks]
    assert sorted(order) == sorted(shards[0] + shards[1]) and not set(shards[0]) & set(shards[1])
    assert all(epoch == 4 for epoch, _ in order)
    # a rank's sample equals the same (epoch, index) loaded anywhere else
    rank_batch = next(iter(ranks[1]))
    _assert_batches_equal([rank_batch], [collate([dataset[key] for key in shards[1][:2]])])


def test_left_out_samples_are_not_indexed(store, tmp_path) -> None:
    import zarr

    copy = tmp_path / "val.zarr"
    shutil.copytree(store, copy)
    valid = zarr.open_array(str(copy / "sample" / "valid"), mode="r+")
    flags = np.asarray(valid[:])
    flags[3] = 0
    valid[:] = flags
    full, partial = Car1Dataset(store), Car1Dataset(copy)
    assert len(partial) == len(full) - 1
    assert full.token(3) not in [partial.token(k) for k in range(len(partial))]
    assert partial[3]["token"] == full.token(4)
    with pytest.raises(Car1InputError, match="sample_indices"):
        Car1Dataset(store, sample_indices=[len(full)])
    with pytest.raises(Car1InputError, match="not a zarr store"):
        Car1Dataset(tmp_path / "missing.zarr")


def _worker_rss_mb() -> list[float]:
    """Resident memory of this process's child processes (the loader's workers), MB."""
    children = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        children += (task / "children").read_text().split()
    sizes = []
    for pid in children:
        status = Path(f"/proc/{pid}/status").read_text()
        sizes.append(int(next(line for line in status.splitlines() if line.startswith("VmRSS")).split()[1]) / 1024)
    return sizes


def test_worker_memory_stays_flat_over_epochs(store) -> None:
    dataset = Car1Dataset(store, augment=True, sample_indices=range(6))
    loader = make_loader(dataset, batch_size=2, num_workers=2, persistent_workers=True)
    rss = []
    for epoch in range(5):
        loader.set_epoch(epoch)
        for _ in loader:
            pass
        rss.append(sum(_worker_rss_mb()))
    assert rss[0] > 0
    growth = rss[-1] - rss[1]  # after the first epoch's warm-up
    assert growth < 20, rss  # measured: about +6 MB from epoch 1 to 4 (allocator settling), 2 workers


# --------------------------------------------------------------------------- small arrays, batches


def test_collate_offsets_with_an_empty_sample() -> None:
    def fake(n_points: int, token: str) -> dict:
        sample = {"images": np.zeros((6, 3, 4, 8), np.float32), "intrinsics": np.zeros((6, 3, 3), np.float32),
                  "image_transform": np.zeros((6, 3, 3), np.float32), "cam_to_ref": np.zeros((6, 4, 4), np.float32),
                  "bev_transform": np.eye(4, dtype=np.float32), "token": token,
                  "radar_points": np.full((n_points, 20), n_points, np.float32),
                  "radar_features": np.zeros((n_points, 42), np.float32)}
        for size in (200, 256):
            sample[f"target_{size}"] = sample[f"valid_{size}"] = np.zeros((1, size, size), np.float32)
        return sample

    batch = collate([fake(3, "a"), fake(0, "b"), fake(5, "c")])
    assert batch["radar_offsets"].tolist() == [3, 3, 8]
    assert batch["radar_points"].shape == (8, 20) and batch["radar_features"].shape == (8, 42)
    assert batch["radar_points"][3:, 0].tolist() == [5.0] * 5 and batch["token"] == ["a", "b", "c"]
    assert batch["valid_256"].shape == (3, 1, 256, 256)


_FORK_AFTER_OPENCV = r"""
import sys
import cv2, numpy as np
from car1_data.training.dataset import Car1Dataset
from car1_data.training.loader import make_loader
image = np.random.default_rng(0).random((2000, 2000), dtype=np.float32)
cv2.GaussianBlur(image, (31, 31), 5)  # the parent's OpenCV thread pool now runs
threads = cv2.getNumThreads()
loader = make_loader(Car1Dataset(sys.argv[1]), 2, shuffle=False, num_workers=1, worker_type="process",
                     persistent_workers=False)
batch = next(iter(loader))
print("batch", len(batch["images"]), threads == cv2.getNumThreads())
"""


def test_process_workers_start_after_the_parent_used_opencv_threads(store, tmp_path):
    """Forked loader workers after the parent ran OpenCV's thread pool: each worker's
    cv2.setNumThreads(1) used to wait forever for the pool's threads, which a fork does not copy
    (`car1 eval` hung at its first batch with OpenCV 4.11 and 5.1); now the first batch arrives and
    the parent keeps its OpenCV threads."""
    import subprocess
    import sys

    script = tmp_path / "fork_after_opencv.py"
    script.write_text(_FORK_AFTER_OPENCV)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("OPENCV_FOR_THREADS_NUM", None)
    done = subprocess.run([sys.executable, str(script), str(store)], capture_output=True, text=True, timeout=180, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["batch", "2", "True"]
