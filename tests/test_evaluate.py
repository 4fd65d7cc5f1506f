"""car1 eval: IoU at thresholds 0.40 / 0.45 / 0.50 against a naive computation, and --timing."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from car1_model.training.metrics import IOU_THRESHOLDS, ThresholdIoU, VehicleIoU


def _naive_iou(probs: list[np.ndarray], targets: list[np.ndarray], valids: list[np.ndarray], t: float) -> float:
    """Percent, by hand in numpy (float64 probabilities): cells counted per sample, then summed."""
    inter = union = 0
    for p, g, v in zip(probs, targets, valids):
        predicted, vehicle, counted = p > t, g > 0.5, v > 0.5
        inter += int(np.count_nonzero(predicted & vehicle & counted))
        union += int(np.count_nonzero((predicted | vehicle) & counted))
    return 100.0 * inter / union if union else float("nan")


def test_threshold_iou_equals_a_naive_count():
    gen = torch.Generator().manual_seed(0)
    metric, headline = ThresholdIoU(), VehicleIoU()
    probs, targets, valids = [], [], []
    for _ in range(2):
        # probabilities spread over 0.3..0.6, so each threshold keeps a different set of cells
        prob = 0.3 + 0.3 * torch.rand(1, 1, 200, 200, generator=gen, dtype=torch.float64)
        logits = torch.log(prob / (1 - prob)).float()
        target = (torch.rand(1, 1, 200, 200, generator=gen) > 0.7).float()
        valid = (torch.rand(1, 1, 200, 200, generator=gen) > 0.1).float()
        metric.update(logits, target, valid)
        headline.update(logits, target, valid)
        probs.append(torch.sigmoid(logits.double()).numpy()[0, 0])  # the probabilities the metric thresholds
        targets.append(target.numpy()[0, 0])
        valids.append(valid.numpy()[0, 0])
    results = metric.results()
    assert list(results) == ["0.40", "0.45", "0.50"] and IOU_THRESHOLDS[-1] == headline.threshold
    for t in IOU_THRESHOLDS:
        assert results[f"{t:.2f}"] == pytest.approx(_naive_iou(probs, targets, valids, t), abs=1e-3)
    assert results["0.50"] == pytest.approx(headline.results()["vehicle"], rel=1e-12)
    assert results["0.40"] != results["0.45"] != results["0.50"]


def test_eval_and_training_share_the_cuda_kernel_settings(monkeypatch):
    """What use_fast_cuda_kernels decides (CUDA itself is not here): on a CUDA device cuDNN
    autotuning and channels_last dense BEV weights, on the CPU nothing. car1 eval calls it
    (train does too), so --timing times the trained kernels."""
    from car1_model import build_car1
    from car1_model.training.train import use_fast_cuda_kernels

    model = build_car1("tiny", mode="fusion")
    convs = [m.weight for block in model.dense_bev_modules() for m in block.modules() if isinstance(m, torch.nn.Conv2d)
             and m.kernel_size != (1, 1)]
    assert convs and not any(w.is_contiguous(memory_format=torch.channels_last) for w in convs)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    assert use_fast_cuda_kernels(model, torch.device("cpu")) is False and torch.backends.cudnn.benchmark is False
    assert not any(w.is_contiguous(memory_format=torch.channels_last) for w in convs)
    assert use_fast_cuda_kernels(model, torch.device("cuda", 0)) is True and torch.backends.cudnn.benchmark is True
    convs = [m.weight for block in model.dense_bev_modules() for m in block.modules() if isinstance(m, torch.nn.Conv2d)
             and m.kernel_size != (1, 1)]
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in convs)


def test_eval_reports_thresholds_and_timing(train_cache, tmp_path, monkeypatch):
    """car1 eval --timing on tiny (CPU, 1 sample): the JSON holds the three IoUs (recomputed
    here from the model's own outputs) and sane timing fields; the table shows both. The
    model it evaluates went through use_fast_cuda_kernels (a no-op on the CPU)."""
    from typer.testing import CliRunner

    from car1_model.training import evaluate as evaluate_module

    from car1_model import build_car1, save_checkpoint
    from car1_model.training.train import build_loader, to_device
    from cli.main import app

    torch.manual_seed(0)
    model = build_car1("tiny", mode="fusion").eval()
    with torch.no_grad():  # probabilities around 0.45: the three thresholds differ
        model.head.logits[-1].bias.fill_(math.log(0.45 / 0.55))
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(model, checkpoint, train_config={"preset": "tiny", "input_scale": 0.2, "radar_filter": "devkit"})
    out = tmp_path / "eval.json"
    settings = []
    real_settings = evaluate_module.use_fast_cuda_kernels
    monkeypatch.setattr(evaluate_module, "use_fast_cuda_kernels",
                        lambda m, dev: settings.append((type(m).__name__, dev)) or real_settings(m, dev))
    result = CliRunner().invoke(app, ["eval", "--cache", str(train_cache / "val.zarr"), "--checkpoint", str(checkpoint),
                                      "--out", str(out), "--workers", "0", "--limit", "1", "--device", "cpu",
                                      "--timing", "--timing-samples", "2", "--timing-warmup", "1"])
    assert result.exit_code == 0, result.output
    results = json.loads(out.read_text())
    loader = build_loader(train_cache / "val.zarr", augment=False, batch_size=1, shuffle=False, drop_last=False,
                          workers=0, seed=0, radar_filter="devkit", input_scale=0.2, limit=1)
    probs, targets, valids = [], [], []
    with torch.no_grad():
        for batch in loader:
            batch = to_device(batch, torch.device("cpu"))
            probs.append(torch.sigmoid(model(batch)["logits_200"].double()).numpy()[0, 0])
            targets.append(batch["target_200"].numpy()[0, 0])
            valids.append(batch["valid_200"].numpy()[0, 0])
    at = results["iou_at_threshold"]
    assert list(at) == ["0.40", "0.45", "0.50"]
    assert at["0.50"] == results["iou"]["vehicle"]  # 0.5 stays the headline
    for t in IOU_THRESHOLDS:
        expected = _naive_iou(probs, targets, valids, t)
        assert (math.isnan(expected) and math.isnan(at[f"{t:.2f}"])) or at[f"{t:.2f}"] == pytest.approx(expected, abs=0.05)
    assert at["0.40"] > 0  # the bias makes the low threshold predict vehicles: a real comparison
    timing = results["timing"]
    assert timing["samples"] == 2 and timing["warmup"] == 1 and timing["batch_size"] == 1 and timing["amp"] == "off"
    assert 0 < timing["ms_per_sample_median"] and 0 < timing["ms_per_sample"] < 600_000
    assert timing["fps"] == pytest.approx(1000.0 / timing["ms_per_sample"])
    assert "CPU" in timing["device"] and timing["image_size"] == [64, 160]
    assert "vehicle at threshold 0.40 / 0.45 / 0.50" in result.output and "ms/sample" in result.output
    assert settings == [("CaR1", torch.device("cpu"))]
    bad = CliRunner().invoke(app, ["eval", "--cache", str(train_cache / "val.zarr"), "--checkpoint", str(checkpoint),
                                   "--out", str(tmp_path / "bad.json"), "--timing", "--timing-samples", "0"])
    assert bad.exit_code == 2 and "--timing-samples 0" in bad.output
    assert not Path(tmp_path / "bad.json").exists()


def test_protocol_iou_equals_a_naive_count():
    """ProtocolIoU: vis40 counts only valid cells, all counts the ignored cells as vehicles."""
    from car1_model.training.metrics import ProtocolIoU

    gen = torch.Generator().manual_seed(1)
    metric = ProtocolIoU(("exact", "simplebev"))
    probs, labels = [], {"exact": ([], []), "simplebev": ([], [])}
    for _ in range(2):
        logits = torch.randn(1, 1, 200, 200, generator=gen)
        batch = {}
        for name in ("exact", "simplebev"):
            valid = (torch.rand(1, 1, 200, 200, generator=gen) > 0.2).float()
            target = (torch.rand(1, 1, 200, 200, generator=gen) > 0.7).float() * valid  # ignored cells: target 0
            batch[f"target_200@{name}"], batch[f"valid_200@{name}"] = target, valid
            labels[name][0].append(target.numpy()[0, 0])
            labels[name][1].append(valid.numpy()[0, 0])
        metric.update(logits, batch)
        probs.append(torch.sigmoid(logits.double()).numpy()[0, 0])
    results = metric.results()
    for name, (targets, valids) in labels.items():
        assert results[name]["vis40"] == pytest.approx(_naive_iou(probs, targets, valids, 0.5), abs=1e-9)
        every = [np.maximum(t, 1 - v) for t, v in zip(targets, valids)]
        assert results[name]["all"] == pytest.approx(_naive_iou(probs, every, [np.ones_like(v) for v in valids], 0.5), abs=1e-9)
    assert results["exact"]["vis40"] != results["simplebev"]["vis40"]


def test_skip_scene_start_leaves_out_the_first_two_samples_of_every_scene(source_train_cache, source_nusc):
    """--skip-scene-start 2 keeps what the CaR1 authors' loader evaluates: every sample but the
    first two of its scene (counted along the devkit's prev links), on both scenes of the cache."""
    from car1_data.store.layout import StoreTables
    from car1_model.training.evaluate import positions_after_scene_start

    def scene_position(token: str) -> int:
        k, sample = 0, source_nusc.get("sample", token)
        while sample["prev"]:
            k, sample = k + 1, source_nusc.get("sample", sample["prev"])
        return k

    scenes = set()
    for split in ("train", "val"):  # two scenes, 6 samples each
        store = source_train_cache / f"{split}.zarr"
        tokens = [t.decode() for t in StoreTables.read(store).tokens]
        scenes.add(source_nusc.get("sample", tokens[0])["scene_token"])
        kept = positions_after_scene_start(store, 2)
        assert [tokens[p] for p in kept] == [t for t in tokens if scene_position(t) >= 2]
        assert len(kept) == len(tokens) - 2 and positions_after_scene_start(store, 0) == list(range(len(tokens)))
    assert len(scenes) == 2
