"""car1_data.training.corruptions against hand computations and naive implementations; the
dataset applying them; car1 eval --corruptions end to end."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from car1_data.conventions import GRID_256, RADAR_ORDER, RADAR_POINT_COLUMNS
from car1_data.errors import Car1InputError
from car1_data.training.corruptions import (CAMERA_CRASH_DRAWS, CORRUPTIONS, FRAME_LOST_PROBABILITY, POINT_SHIFT_SIGMA_M,
                                            VELOCITY_NOISE_SIGMA_MS, Corruption, corruption_rng,
                                            low_light, motion_blur, parse_corruptions, parse_severities)
from car1_data.training.dataset import Car1Dataset
from car1_model.training.robustness import resilience

ROOT = Path(__file__).resolve().parents[1]
COL = {name: k for k, name in enumerate(RADAR_POINT_COLUMNS)}
TOKENS = [f"{k:032x}" for k in range(400)]


def _points(n: int, seed: int = 0) -> np.ndarray:
    """Radar points of all five sensors with distinct, recognisable rows."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, len(RADAR_POINT_COLUMNS))).astype(np.float32)
    points[:, COL["sensor"]] = np.arange(n) % len(RADAR_ORDER)
    points[:, COL["x"]] = np.arange(n)  # a row's identity
    return points


def _rows(points: np.ndarray) -> set[tuple]:
    return {tuple(r) for r in points.tolist()}


def test_names_and_severities_parse():
    assert parse_corruptions("all") == CORRUPTIONS and len(CORRUPTIONS) == 11
    assert parse_corruptions("radar,low_light") == ("low_light", "radar")
    with pytest.raises(Car1InputError, match="fog not known"):
        parse_corruptions("fog")
    assert parse_severities("3,1") == (1, 3)
    with pytest.raises(Car1InputError, match="--severities"):
        parse_severities("4")
    with pytest.raises(ValueError):
        Corruption("camera", 1)  # the whole modality is the model's (evaluate), not the loader's


def test_every_corruption_is_a_function_of_token_name_and_severity():
    points = _points(200)
    image = np.random.default_rng(1).integers(0, 256, (24, 40, 3), dtype=np.uint8)
    for name in [n for n in CORRUPTIONS if n not in ("camera", "radar")]:
        corruption = Corruption(name, 2)
        if corruption.is_camera:
            a, b = (corruption.image(image.copy(), TOKENS[0], 1, 6, 0.3) for _ in range(2))
            others = [corruption.image(image.copy(), t, 1, 6, 0.3) for t in TOKENS[1:20]]
        else:
            a, b = corruption.radar(points, TOKENS[0]), corruption.radar(points, TOKENS[0])
            others = [corruption.radar(points, t) for t in TOKENS[1:20]]
        np.testing.assert_array_equal(a, b, err_msg=name)
        assert any(o.shape != a.shape or not np.array_equal(o, a) for o in others), name  # tokens draw apart
        assert not np.array_equal(corruption_rng(name, 1, TOKENS[0]).random(4), corruption_rng(name, 2, TOKENS[0]).random(4))


def test_points_missing_spurious_and_lost_by_count():
    points = _points(200)
    for severity, fraction in zip((1, 2, 3), (0.25, 0.5, 0.75)):
        kept = Corruption("radar_points_missing", severity).radar(points, TOKENS[3])
        assert len(kept) == 200 - round(fraction * 200)
        assert np.all(np.diff(kept[:, COL["x"]]) > 0)  # a subset of the rows, in order
        assert _rows(kept) <= _rows(points)
    for severity, fraction in zip((1, 2, 3), (0.10, 0.25, 0.50)):
        out = Corruption("radar_spurious_points", severity).radar(points, TOKENS[3])
        np.testing.assert_array_equal(out[:200], points)
        extra = out[200:]
        assert len(extra) == round(fraction * 200)
        assert (extra[:, COL["x"]] >= GRID_256.x_range[0]).all() and (extra[:, COL["x"]] < GRID_256.x_range[1]).all()
        assert (extra[:, COL["y"]] >= GRID_256.y_range[0]).all() and (extra[:, COL["y"]] < GRID_256.y_range[1]).all()
        others = [c for c in range(len(RADAR_POINT_COLUMNS)) if c not in (COL["x"], COL["y"])]
        assert _rows(extra[:, others]) <= _rows(points[:, others])  # features from the sample's own points
    assert len(Corruption("radar_spurious_points", 3).radar(points[:0], TOKENS[0])) == 0
    for severity in (1, 2, 3):
        silent = set()
        for token in TOKENS[:50]:
            out = Corruption("radar_lost", severity).radar(points, token)
            lost = set(range(5)) - set(out[:, COL["sensor"]].astype(int).tolist())
            assert len(lost) == severity
            assert _rows(out) == _rows(points[~np.isin(points[:, COL["sensor"]], list(lost))])
            silent |= lost
        assert silent == set(range(5))  # every radar falls silent in some sample


def test_shift_and_velocity_noise_move_only_their_columns_by_sigma():
    points = _points(4000)
    for name, columns, sigmas in (("radar_point_shift", ("x", "y"), POINT_SHIFT_SIGMA_M),
                                  ("radar_velocity_noise", ("vx_comp", "vy_comp"), VELOCITY_NOISE_SIGMA_MS)):
        moved = [COL[c] for c in columns]
        for severity, sigma in zip((1, 2, 3), sigmas):
            out = Corruption(name, severity).radar(points, TOKENS[5])
            delta = out.astype(np.float64) - points
            still = [c for c in range(len(RADAR_POINT_COLUMNS)) if c not in moved]
            assert (delta[:, still] == 0).all()
            for c in moved:  # 4000 draws: the sample std within 4 %
                assert abs(delta[:, c].std() / sigma - 1) < 0.04 and abs(delta[:, c].mean()) < 0.1 * sigma


def test_crash_and_lost_frames_blacken_at_their_rates():
    image = np.full((8, 10, 3), 200, np.uint8)
    for severity in (1, 2, 3):
        crash = np.stack([Corruption("camera_crash", severity).black_cameras(t, 6) for t in TOKENS])
        draws = CAMERA_CRASH_DRAWS[severity - 1]
        assert (crash.sum(1) <= draws).all() and (crash.sum(1) >= 1).all()
        expect = 1 - (5 / 6) ** draws  # a view is among `draws` drawn with replacement
        assert abs(crash.mean() - expect) < 0.04, (severity, crash.mean(), expect)
        lost = np.stack([Corruption("frame_lost", severity).black_cameras(t, 6) for t in TOKENS])
        assert abs(lost.mean() - FRAME_LOST_PROBABILITY[severity - 1]) < 0.04
        # the image of a view follows its flag
        corruption = Corruption("camera_crash", severity)
        for cam in range(6):
            out = corruption.image(image.copy(), TOKENS[7], cam, 6, 0.3)
            assert (out == 0).all() if corruption.black_cameras(TOKENS[7], 6)[cam] else (out == 200).all()
    # more views dark at higher severity, on average
    means = [np.mean([Corruption("frame_lost", s).black_cameras(t, 6).mean() for t in TOKENS]) for s in (1, 2, 3)]
    assert means[0] < means[1] < means[2]


def _naive_motion_blur(image, radius, sigma, angle):
    """imagecorruptions' loop as written: np.roll, then the vacated edge filled from its neighbour."""
    width = 2 * radius + 1
    k = np.exp(-np.arange(width) ** 2 / (2 * sigma ** 2))
    k /= k.sum()
    point = (width * math.sin(math.radians(angle)), width * math.cos(math.radians(angle)))
    hyp = math.hypot(*point)
    out = np.zeros(image.shape, np.float64)
    for i in range(width):
        dy, dx = -math.ceil(i * point[0] / hyp - 0.5), -math.ceil(i * point[1] / hyp - 0.5)
        shifted = image.copy()
        if dx < 0:
            shifted = np.roll(shifted, image.shape[1] + dx, axis=1)
            shifted[:, dx:] = shifted[:, dx - 1:dx]
        elif dx > 0:
            shifted = np.roll(shifted, dx, axis=1)
            shifted[:, :dx] = shifted[:, dx:dx + 1]
        if dy < 0:
            shifted = np.roll(shifted, image.shape[0] + dy, axis=0)
            shifted[dy:, :] = shifted[dy - 1:dy, :]
        elif dy > 0:
            shifted = np.roll(shifted, dy, axis=0)
            shifted[:dy, :] = shifted[dy:dy + 1, :]
        out += k[i] * shifted
    return np.clip(out, 0, 255).astype(np.uint8)


def test_motion_blur_against_the_naive_loop_and_by_hand():
    image = np.random.default_rng(2).integers(0, 256, (30, 50, 3), dtype=np.uint8)
    for radius, sigma, angle in ((3, 1.5, 0.0), (5, 3.0, 30.0), (4, 2.0, -45.0), (6, 4.0, 12.5)):
        ours = motion_blur(image, radius, sigma, angle)
        naive = _naive_motion_blur(image.astype(np.float64), radius, sigma, angle)
        assert np.abs(ours.astype(int) - naive).max() <= 1  # float32 vs float64 sums, then truncation
    # by hand, angle 0: out[c] = sum_i w_i x[min(c + i, W - 1)], w_i ~ exp(-i^2 / 2 sigma^2), i = 0..2r
    row = np.zeros((1, 12, 3), np.uint8)
    row[0, 6] = 200
    out = motion_blur(row, 2, 1.0, 0.0)[0, :, 0]
    w = np.exp(-np.arange(5) ** 2 / 2.0)
    w /= w.sum()
    expect = np.zeros(12)
    expect[2:7] = 200 * w[::-1]  # column c sees the impulse at i = 6 - c
    np.testing.assert_array_equal(out, np.floor(expect + 1e-9).astype(np.uint8))
    # severities blur more: less of the image's fine structure is left
    c = Corruption("motion_blur", 1)
    detail = [np.abs(np.diff(Corruption("motion_blur", s).image(image.copy(), TOKENS[1], 0, 6, 1.0).astype(float), axis=1)).mean()
              for s in (1, 2, 3)]
    assert np.abs(np.diff(image.astype(float), axis=1)).mean() > detail[0] > detail[1] > detail[2], detail
    assert c.image(image.copy(), TOKENS[1], 0, 6, 1.0).shape == image.shape


def test_low_light_by_hand_and_darker_with_severity():
    image = np.random.default_rng(3).integers(10, 240, (20, 30, 3), dtype=np.uint8)
    # noise off (a huge Poisson peak, no Gaussian): exactly the stretch ((x - min) / (max - min))^2 * c
    quiet = low_light(image, 0.4, 1e12, 0.0, np.random.default_rng(0))
    x = image / 255.0
    expect = (((x - x.min()) / (x.max() - x.min())) ** 2 * 0.4 * 255).astype(np.uint8)
    assert np.abs(quiet.astype(int) - expect).max() <= 1
    brightness = [Corruption("low_light", s).image(image.copy(), TOKENS[2], 3, 6, 0.3).mean() for s in (1, 2, 3)]
    assert image.mean() > brightness[0] > brightness[1] > brightness[2]
    assert low_light(np.full((4, 4, 3), 9, np.uint8), 0.4, 120.0, 0.0, np.random.default_rng(0)).max() == 0  # flat: dark


def test_resilience_rate_by_hand():
    rates = resilience({"a": {"1": 40.0, "2": 20.0}, "b": {"1": 50.0, "2": 50.0}}, 50.0)
    assert rates["rr"] == {"a": pytest.approx(0.6), "b": pytest.approx(1.0)}
    assert rates["mRR"] == pytest.approx((0.8 + 0.4 + 1 + 1) / 4)


def test_the_dataset_corrupts_images_and_radar_before_the_encoding(train_cache):
    store = train_cache / "val.zarr"
    clean = Car1Dataset(store, sample_indices=range(2), image_dtype="uint8")
    for k in range(2):
        sample = clean[k]
        token = sample["token"]
        n = len(sample["radar_points"])
        assert n >= 8
        missing = Car1Dataset(store, sample_indices=range(2), image_dtype="uint8",
                              corruption=Corruption("radar_points_missing", 2))[k]
        assert len(missing["radar_points"]) == len(missing["radar_features"]) == n - round(0.5 * n)
        noisy = Car1Dataset(store, sample_indices=range(2), image_dtype="uint8",
                            corruption=Corruption("radar_velocity_noise", 3))[k]
        # features are the encoding of the corrupted points: feature 1, 2 = vx_comp, vy_comp
        np.testing.assert_array_equal(noisy["radar_features"][:, 1:3], noisy["radar_points"][:, [COL["vx_comp"], COL["vy_comp"]]])
        assert not np.array_equal(noisy["radar_features"][:, 1:3], sample["radar_features"][:, 1:3])
        np.testing.assert_array_equal(noisy["images"], sample["images"])  # a radar corruption leaves the images
        crash = Corruption("camera_crash", 3)
        crashed = Car1Dataset(store, sample_indices=range(2), image_dtype="uint8", corruption=crash)[k]
        black = crash.black_cameras(token, 6)
        for cam in range(6):
            assert (crashed["images"][cam] == 0).all() == bool(black[cam])
            if not black[cam]:
                np.testing.assert_array_equal(crashed["images"][cam], sample["images"][cam])
        np.testing.assert_array_equal(crashed["radar_points"], sample["radar_points"])
        # the device-warp path (stored images) is corrupted the same way
        stored = Car1Dataset(store, sample_indices=range(2), warp_images=False, corruption=crash)[k]["stored_images"]
        assert [(stored[c] == 0).all() for c in range(6)] == black.tolist()


def _threshold_at_median(checkpoint: Path, store: Path) -> None:
    """Shift a 1-step model's logit bias so that half of a sample's cells are vehicle: IoU > 0,
    and it depends on the inputs (a 1-step model predicts nothing at all)."""
    from car1_data.training.loader import collate
    from car1_model.training.checkpoints import load_checkpoint
    from car1_model.training.train import image_aug_for_input_scale

    data = torch.load(checkpoint, map_location="cpu", weights_only=True)
    model, _ = load_checkpoint(checkpoint)
    dataset = Car1Dataset(store, sample_indices=range(1), image_dtype="uint8",
                          image_aug=image_aug_for_input_scale(data["train_config"]["input_scale"]))
    with torch.no_grad():
        logits = model.eval()(collate([dataset[0]]))["logits_200"]
    key = [k for k, v in data["model"].items() if k.startswith("head.logits") and k.endswith("bias") and v.numel() == 1][-1]
    data["model"][key] -= logits.median()
    torch.save(data, checkpoint)


def test_eval_corruptions_end_to_end(train_cache, tmp_path):
    """A tiny fusion checkpoint, 2 samples, two corruptions and the radar dropped at
    severities 1 and 3: JSON, table, gallery; mRR from the JSON's own numbers."""
    from car1_model.training.train import train
    from tests.test_train import _config

    run = tmp_path / "run"
    train(_config(train_cache, run, mode="fusion", epochs=1, max_steps=1, limit_train=2))
    _threshold_at_median(run / "last.pt", train_cache / "val.zarr")
    out = tmp_path / "robust.json"
    done = subprocess.run([sys.executable, "-m", "cli", "eval", "--cache", str(train_cache / "val.zarr"), "--checkpoint",
                           str(run / "last.pt"), "--limit", "2", "--workers", "0", "--out", str(out), "--corruptions",
                           "radar_points_missing,camera_crash,radar", "--severities", "1,3"],
                          capture_output=True, text=True, timeout=600, env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1",
                                                                            "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads(out.read_text())
    assert set(results["robustness"]) == {"camera_crash", "radar_points_missing", "radar"}
    assert all(set(v) == {"1", "3"} for v in results["robustness"].values())
    assert results["robustness"]["radar"]["1"] == results["robustness"]["radar"]["3"]
    clean = results["robustness_clean"]
    assert clean > 0 and clean == results["iou_protocols"][results["label_protocol"]]["vis40"]
    every = [v / clean for by in results["robustness"].values() for v in by.values()]
    assert results["mRR"] == pytest.approx(sum(every) / len(every))
    assert "mRR" in done.stdout and "radar_points_missing" in done.stdout
    assert Path(results["robustness_gallery"]).stat().st_size > 1000
    # the radar dropped equals car1 eval --drop radar
    drop = subprocess.run([sys.executable, "-m", "cli", "eval", "--cache", str(train_cache / "val.zarr"), "--checkpoint",
                           str(run / "last.pt"), "--limit", "2", "--workers", "0", "--out", str(tmp_path / "d.json"),
                           "--drop", "radar"], capture_output=True, text=True, timeout=600,
                          env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert drop.returncode == 0, drop.stderr[-3000:]
    dropped = json.loads((tmp_path / "d.json").read_text())
    assert dropped["iou_protocols"][dropped["label_protocol"]]["vis40"] == pytest.approx(results["robustness"]["radar"]["1"])
    bad = subprocess.run([sys.executable, "-m", "cli", "eval", "--cache", str(train_cache / "val.zarr"), "--checkpoint",
                          str(run / "last.pt"), "--corruptions", "fog"], capture_output=True, text=True, timeout=600,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert bad.returncode == 2 and "fog not known" in bad.stderr and "Traceback" not in bad.stderr
